//! Register-blocked products of small matrices, vectorised by [`pulp`] with run-time dispatch
//! (AVX-512, AVX2+FMA, or scalar) and no packing.
//!
//! A training step multiplies matrices of a few dozen rows by a few hundred columns (a member's
//! minibatch × latent samples). At that size copying the operands into panels, as a packing
//! GEMM does, costs about as much as the product, so these kernels read the operands where they
//! lie (only a B too large for L2, reused by many row blocks, is copied panel by panel, and the
//! weight gradient transposes its B a vector of rows at a time, in registers) and keep every
//! partial sum of a block in registers.

use super::kernel::{Real, Strided, wide_vectors};
use pulp::{Arch, Simd, WithSimd};
use std::marker::PhantomData;
use std::ops::Range;

/// Rows of `C` one register block of [`gemm`] holds.
const ROWS: usize = 4;
/// Vectors of columns per row of one block of [`gemm`] with 32 vector registers (AVX-512):
/// 4 × 4 = 16 accumulators, enough independent chains to hide the FMA latency on two ports
/// while leaving registers for the operands.
const VECTORS: usize = 4;
/// Vectors of columns per row of one block with 16 (AVX2): 4 × 3 accumulators, B's three
/// vectors and a broadcast fill the sixteen registers. On a Zen 3 machine 4 × 4 kept six of
/// its accumulators on the stack in the inner loop; BLIS's 6 × 2 for Haswell fits as well but
/// ran 3.5 % more instructions per training step.
const VECTORS_NARROW: usize = 3;
/// Size of B up to which [`gemm`] runs each row block across all of C's columns, re-reading B
/// (from L2 once it outgrows L1) for every row block. Above it the columns go in panels, each
/// copied to a contiguous buffer when at least eight row blocks reuse it, as packing GEMMs do.
/// Panels cost a block's setup (A's rows, the column loop) once per panel and row block: for
/// the throwing network's 64 × 18 layer on a batch of 160 (B of 11.5 kB in `f32`) that made the
/// product 1.4–1.6 × as slow. On a Zen 3 machine (512 kB of L2) row blocks outermost were still
/// faster with B of 64 and 128 kB, and 1.4–1.5 × as slow with B of 512 kB.
const ROW_BLOCKS_OUTER_BYTES: usize = 128 * 1024;
/// Inner dimensions up to which [`gemm`] keeps B's rows of a column block in registers and
/// computes C a row at a time under them ([`Product::b_in_registers`]).
const B_IN_REGISTERS_MAX_K: usize = 4;

/// What [`gemm`] does with each element of `A·B (+ C)`: the elementwise pass that would
/// otherwise follow the product, applied to each register block's accumulators just before
/// they are stored.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Epilogue<'a, T> {
    /// Store it.
    Store,
    /// Add `bias[i]` to row `i` (one rounded addition after the product), then apply ReLU
    /// (`x > 0 ? x : 0`) when `relu`.
    Bias { bias: &'a [T], relu: bool },
    /// Zero element `(i, j)` of the first `rows` rows where `mask[i·n + j]` is not positive:
    /// the adjoint of a ReLU whose output is `mask`. Later rows are stored as they are.
    PositiveMask { mask: &'a [T], rows: usize },
    /// Add `context[i·stride] + latent[i·n + j]` to element `(i, j)` (the context and latent
    /// terms of a latent-grid layer, summed first), then apply ReLU when `relu`.
    Grid {
        context: &'a [T],
        stride: usize,
        latent: &'a [T],
        relu: bool,
    },
}

impl<T: Real> Epilogue<'_, T> {
    /// The epilogue of element `(i, j)` of an `n`-column `C`.
    fn scalar(&self, n: usize, i: usize, j: usize, x: T) -> T {
        let positive = |x: T, keep: T| if keep > T::ZERO { x } else { T::ZERO };
        match *self {
            Epilogue::Store => x,
            Epilogue::Bias { bias, relu } => {
                let x = x + bias[i];
                if relu { positive(x, x) } else { x }
            }
            Epilogue::PositiveMask { mask, rows } if i < rows => positive(x, mask[i * n + j]),
            Epilogue::PositiveMask { .. } => x,
            Epilogue::Grid {
                context,
                stride,
                latent,
                relu,
            } => {
                let x = x + (context[i * stride] + latent[i * n + j]);
                if relu { positive(x, x) } else { x }
            }
        }
    }
}

/// An [`Epilogue`] resolved to one variant, so that [`gemm`] is compiled once per variant and
/// applies it to the accumulators in registers, with no branch per vector.
trait Finish<T: Real>: Copy {
    /// The epilogue of `NV` whole vectors of row `i`, columns `c0..`, of an `n`-column `C`.
    fn vectors<S: Simd, const NV: usize>(
        self,
        simd: S,
        n: usize,
        i: usize,
        c0: usize,
        v: &mut [T::Vector<S>; NV],
    );
    /// The epilogue of row `i`, columns `c0..end` (fewer than a vector), of an `n`-column `C`;
    /// the lanes past `end` are ignored.
    fn partial<S: Simd>(
        self,
        simd: S,
        n: usize,
        i: usize,
        c0: usize,
        end: usize,
        v: T::Vector<S>,
    ) -> T::Vector<S>;
}

/// [`Epilogue::Store`].
#[derive(Clone, Copy)]
struct Stored;

impl<T: Real> Finish<T> for Stored {
    #[inline(always)]
    fn vectors<S: Simd, const NV: usize>(
        self,
        _: S,
        _: usize,
        _: usize,
        _: usize,
        _: &mut [T::Vector<S>; NV],
    ) {
    }
    #[inline(always)]
    fn partial<S: Simd>(
        self,
        _: S,
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        v: T::Vector<S>,
    ) -> T::Vector<S> {
        v
    }
}

/// [`Epilogue::Bias`] with `relu = RELU`.
#[derive(Clone, Copy)]
struct Biased<'a, T, const RELU: bool> {
    bias: &'a [T],
}

impl<T: Real, const RELU: bool> Finish<T> for Biased<'_, T, RELU> {
    #[inline(always)]
    fn vectors<S: Simd, const NV: usize>(
        self,
        simd: S,
        _: usize,
        i: usize,
        _: usize,
        v: &mut [T::Vector<S>; NV],
    ) {
        let b = T::splat(simd, self.bias[i]);
        for x in v.iter_mut() {
            *x = T::add_v(simd, *x, b);
            if RELU {
                *x = T::relu_v(simd, *x);
            }
        }
    }
    #[inline(always)]
    fn partial<S: Simd>(
        self,
        simd: S,
        n: usize,
        i: usize,
        c0: usize,
        _: usize,
        v: T::Vector<S>,
    ) -> T::Vector<S> {
        let mut v = [v];
        self.vectors::<S, 1>(simd, n, i, c0, &mut v);
        v[0]
    }
}

/// [`Epilogue::PositiveMask`].
#[derive(Clone, Copy)]
struct Masked<'a, T> {
    mask: &'a [T],
    rows: usize,
}

impl<T: Real> Finish<T> for Masked<'_, T> {
    #[inline(always)]
    fn vectors<S: Simd, const NV: usize>(
        self,
        simd: S,
        n: usize,
        i: usize,
        c0: usize,
        v: &mut [T::Vector<S>; NV],
    ) {
        if i < self.rows {
            let start = i * n + c0;
            let (m, _) = T::vectors::<S>(&self.mask[start..start + NV * T::lanes::<S>()]);
            for (x, &m) in v.iter_mut().zip(m) {
                *x = T::where_positive(simd, m, *x);
            }
        }
    }
    #[inline(always)]
    fn partial<S: Simd>(
        self,
        simd: S,
        n: usize,
        i: usize,
        c0: usize,
        end: usize,
        v: T::Vector<S>,
    ) -> T::Vector<S> {
        if i < self.rows {
            let m = T::load_partial(simd, &self.mask[i * n + c0..i * n + end]);
            T::where_positive(simd, m, v)
        } else {
            v
        }
    }
}

/// [`Epilogue::Grid`] with `relu = RELU`.
#[derive(Clone, Copy)]
struct Gridded<'a, T, const RELU: bool> {
    context: &'a [T],
    stride: usize,
    latent: &'a [T],
}

impl<T: Real, const RELU: bool> Finish<T> for Gridded<'_, T, RELU> {
    #[inline(always)]
    fn vectors<S: Simd, const NV: usize>(
        self,
        simd: S,
        n: usize,
        i: usize,
        c0: usize,
        v: &mut [T::Vector<S>; NV],
    ) {
        let context = T::splat(simd, self.context[i * self.stride]);
        let start = i * n + c0;
        let (d, _) = T::vectors::<S>(&self.latent[start..start + NV * T::lanes::<S>()]);
        for (x, &d) in v.iter_mut().zip(d) {
            // The two terms are summed first, as in the scalar form.
            *x = T::add_v(simd, *x, T::add_v(simd, context, d));
            if RELU {
                *x = T::relu_v(simd, *x);
            }
        }
    }
    #[inline(always)]
    fn partial<S: Simd>(
        self,
        simd: S,
        n: usize,
        i: usize,
        c0: usize,
        end: usize,
        v: T::Vector<S>,
    ) -> T::Vector<S> {
        let context = T::splat(simd, self.context[i * self.stride]);
        let d = T::load_partial(simd, &self.latent[i * n + c0..i * n + end]);
        let v = T::add_v(simd, v, T::add_v(simd, context, d));
        if RELU { T::relu_v(simd, v) } else { v }
    }
}

/// `C = A·B` (or `C += A·B` when `accumulate`) for a strided `A` (`m × k`) and contiguous `B`
/// (`k × n`) and `C` (`m × n`), each element passed through `epilogue` on its way to `C`.
///
/// Each element is accumulated over `p = 0, 1, …, k − 1` in order with fused multiply–adds
/// (starting from `C` when accumulating), whatever the vector width, so every machine gets the
/// same bits.
pub(crate) fn gemm<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'_, T>,
    b: &[T],
    c: &mut [T],
    accumulate: bool,
    epilogue: Epilogue<'_, T>,
) {
    T::gemm(m, n, k, a, b, c, accumulate, epilogue)
}

/// [`gemm`]'s body, which [`Real::gemm`] compiles for each float type.
pub(super) fn gemm_in<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'_, T>,
    b: &[T],
    c: &mut [T],
    accumulate: bool,
    epilogue: Epilogue<'_, T>,
) {
    if m == 0 || n == 0 {
        return;
    }
    let c = &mut c[..m * n];
    match epilogue {
        Epilogue::Store => {}
        Epilogue::Bias { bias, .. } => assert!(bias.len() >= m, "blocked::gemm: bias < {m}"),
        Epilogue::PositiveMask { mask, rows } => {
            assert!(
                mask.len() >= rows.min(m) * n,
                "blocked::gemm: mask < {rows} rows"
            )
        }
        Epilogue::Grid {
            context,
            stride,
            latent,
            ..
        } => assert!(
            context.len() > (m - 1) * stride && latent.len() >= m * n,
            "blocked::gemm: grid terms short of {m} × {n}"
        ),
    }
    if k == 0 {
        if !accumulate {
            c.fill(T::ZERO);
        }
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = epilogue.scalar(n, i, j, c[i * n + j]);
            }
        }
        return;
    }
    let b = &b[..k * n];
    assert!(a.holds(m, k), "blocked::gemm: A shorter than {m} × {k}");
    let product = Product {
        m,
        n,
        k,
        a,
        b,
        c,
        accumulate,
        epilogue,
    };
    // Two kernels, each compiled in its own function: inlined into one, the row blocks'
    // loops ran 1.1–1.4 × the instructions.
    if k <= B_IN_REGISTERS_MAX_K {
        product.launch::<BInRegisters>(Dispatch);
    } else {
        product.launch::<RowBlocks>(Dispatch);
    }
}

struct Product<'a, T> {
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'a, T>,
    b: &'a [T],
    c: &'a mut [T],
    accumulate: bool,
    epilogue: Epilogue<'a, T>,
}

/// How a [`Product`] runs once its epilogue is resolved to a [`Finish`].
trait Kernel {
    fn run<T: Real, S: Simd, F: Finish<T>>(product: Product<'_, T>, simd: S, finish: F);
}

/// Register blocks of [`ROWS`] rows ([`Product::run_by`]).
struct RowBlocks;

impl Kernel for RowBlocks {
    #[inline(always)]
    fn run<T: Real, S: Simd, F: Finish<T>>(product: Product<'_, T>, simd: S, finish: F) {
        if const { wide_vectors::<T::Vector<S>>() } {
            product.run_by::<S, F, VECTORS>(simd, finish);
        } else {
            product.run_by::<S, F, VECTORS_NARROW>(simd, finish);
        }
    }
}

/// B's rows in registers ([`Product::b_in_registers`]).
struct BInRegisters;

impl Kernel for BInRegisters {
    #[inline(always)]
    fn run<T: Real, S: Simd, F: Finish<T>>(product: Product<'_, T>, simd: S, finish: F) {
        // With AVX2's 16 registers, three or four rows of B take two vectors of columns each.
        if const { wide_vectors::<T::Vector<S>>() } {
            match product.k {
                1 => product.b_in_registers::<S, F, 1, VECTORS>(simd, finish),
                2 => product.b_in_registers::<S, F, 2, VECTORS>(simd, finish),
                3 => product.b_in_registers::<S, F, 3, VECTORS>(simd, finish),
                4 => product.b_in_registers::<S, F, 4, VECTORS>(simd, finish),
                k => unreachable!("B in registers for {k} terms"),
            }
            return;
        }
        match product.k {
            1 => product.b_in_registers::<S, F, 1, VECTORS_NARROW>(simd, finish),
            2 => product.b_in_registers::<S, F, 2, VECTORS_NARROW>(simd, finish),
            3 => product.b_in_registers::<S, F, 3, 2>(simd, finish),
            4 => product.b_in_registers::<S, F, 4, 2>(simd, finish),
            k => unreachable!("B in registers for {k} terms"),
        }
    }
}

/// Runs a vectorised function on some instruction set.
trait Launch {
    fn launch<W: WithSimd<Output = ()>>(self, work: W);
}

/// Pulp's run-time dispatch to the best instruction set of the machine.
struct Dispatch;

impl Launch for Dispatch {
    fn launch<W: WithSimd<Output = ()>>(self, work: W) {
        Arch::new().dispatch(work);
    }
}

/// The instruction set `S`, for tests of every path.
///
/// Outside the tests module so that its launches are compiled where [`Dispatch`]'s are: pulp's
/// target-feature functions are copied into every codegen unit that calls them, and called from
/// the tests module too each kernel was compiled twice (55 AVX2 instances in the test build
/// against the library's 26).
#[cfg(test)]
struct On<S>(S);

#[cfg(test)]
impl<S: Simd> Launch for On<S> {
    fn launch<W: WithSimd<Output = ()>>(self, work: W) {
        Simd::vectorize(self.0, work);
    }
}

/// A [`Product`] whose epilogue is resolved to `F`, to be run by the kernel `By`.
struct Resolved<'a, T, F, By> {
    product: Product<'a, T>,
    finish: F,
    kernel: PhantomData<By>,
}

impl<T: Real, F: Finish<T>, By: Kernel> WithSimd for Resolved<'_, T, F, By> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        By::run(self.product, simd, self.finish);
    }
}

impl<T: Real> Product<'_, T> {
    /// Runs the product by `By` with its epilogue resolved, through `launch`. Each (kernel,
    /// epilogue) pair is a dispatch of its own, and so a function of its own for each
    /// instruction set: with the epilogue resolved inside one dispatch, every epilogue's kernel
    /// was inlined into one function per float type and instruction set, and LLVM took 497 s
    /// (540 s of CPU) over the release build of `ofm-dsl` on a 2-core Zen 1 machine, against
    /// 281 s (308 s) this way.
    fn launch<By: Kernel>(self, launch: impl Launch) {
        fn by<T: Real, F: Finish<T>, By: Kernel>(
            product: Product<'_, T>,
            finish: F,
            launch: impl Launch,
        ) {
            launch.launch(Resolved {
                product,
                finish,
                kernel: PhantomData::<By>,
            });
        }
        match self.epilogue {
            Epilogue::Store => by::<T, _, By>(self, Stored, launch),
            Epilogue::Bias { bias, relu: false } => {
                by::<T, _, By>(self, Biased::<T, false> { bias }, launch)
            }
            Epilogue::Bias { bias, relu: true } => {
                by::<T, _, By>(self, Biased::<T, true> { bias }, launch)
            }
            Epilogue::PositiveMask { mask, rows } => {
                by::<T, _, By>(self, Masked { mask, rows }, launch)
            }
            Epilogue::Grid {
                context,
                stride,
                latent,
                relu: true,
            } => by::<T, _, By>(
                self,
                Gridded::<T, true> {
                    context,
                    stride,
                    latent,
                },
                launch,
            ),
            Epilogue::Grid {
                context,
                stride,
                latent,
                relu: false,
            } => by::<T, _, By>(
                self,
                Gridded::<T, false> {
                    context,
                    stride,
                    latent,
                },
                launch,
            ),
        }
    }

    /// The product in blocks of [`ROWS`] rows by `NV` vectors of columns.
    #[inline(always)]
    fn run_by<S: Simd, F: Finish<T>, const NV: usize>(self, simd: S, finish: F) {
        let Product {
            m,
            n,
            k,
            a,
            b,
            c,
            accumulate,
            ..
        } = self;
        // A transposed A's elements of one row block at one `p` are adjacent; copied once,
        // block after block, they are read in order with no bounds check per `p` and column
        // block.
        let packed_a: Vec<T> = match a {
            Strided::Rows { .. } => Vec::new(),
            Strided::Columns { data, ld } => {
                let mut packed = Vec::with_capacity(m * k);
                for i0 in (0..m).step_by(ROWS) {
                    let rows = ROWS.min(m - i0);
                    for p in 0..k {
                        let elements = &data[p * ld + i0..p * ld + i0 + rows];
                        // A whole block's elements as an array, so that they are copied in
                        // registers: a slice of run-time length is copied by a call to memmove.
                        match <&[T; ROWS]>::try_from(elements) {
                            Ok(whole) => packed.extend_from_slice(whole),
                            Err(_) => packed.extend_from_slice(elements),
                        }
                    }
                }
                packed
            }
        };
        // Row blocks outermost while B stays in L2 (one panel of all the columns); beyond, panels
        // of columns outermost, so that a panel of B (k × one block) stays in L1 while every row
        // block of C uses it.
        let panel = if k * n * size_of::<T>() <= ROW_BLOCKS_OUTER_BYTES {
            n
        } else {
            NV * T::lanes::<S>()
        };
        // A tall, wide B spreads a panel over many pages; when enough row blocks reuse it, the
        // panel is first copied to a contiguous buffer, as packing GEMMs do.
        let pack = panel < n && m >= 8 * ROWS;
        let mut packed = Vec::new();
        for c0 in (0..n).step_by(panel) {
            let columns = c0..(c0 + panel).min(n);
            let (b, ldb, b_shift) = if pack {
                packed.clear();
                for p in 0..k {
                    packed.extend_from_slice(&b[p * n + columns.start..p * n + columns.end]);
                }
                (&packed[..], columns.len(), c0)
            } else {
                (b, n, 0)
            };
            for (block, c_rows) in c.chunks_mut(ROWS * n).enumerate() {
                let i0 = block * ROWS;
                let rows = RowBlock {
                    i0,
                    n,
                    k,
                    b,
                    ldb,
                    b_shift,
                    accumulate,
                    finish,
                };
                let a = match a {
                    Strided::Rows { data, ld } => BlockOfA::Rows { data, ld },
                    Strided::Columns { .. } => BlockOfA::Packed(&packed_a[i0 * k..]),
                };
                let columns = columns.clone();
                match m - i0 {
                    1 => rows.run::<S, 1, NV>(simd, a, columns, c_rows),
                    2 => rows.run::<S, 2, NV>(simd, a, columns, c_rows),
                    3 => rows.run::<S, 3, NV>(simd, a, columns, c_rows),
                    _ => rows.run::<S, ROWS, NV>(simd, a, columns, c_rows),
                }
            }
        }
    }
}

impl<T: Real> Product<'_, T> {
    /// The product with `K = k`, a block of `NB` vectors of columns at a time: the block's `K`
    /// rows of B are loaded once and every row of C is computed under them, each element
    /// summed over `p` in order as in the register blocks. With so few terms a register
    /// block's setup (A's rows, B's rows, the loop over `p`) cost more than its multiply–adds:
    /// in `f32` on a Zen 3 machine the throwing network's 66 × 160 adjoint over two terms took
    /// 31.3 k instructions and 2.1–2.5 µs in register blocks (its `f32` floor is 0.45 µs), and
    /// takes 20.1 k and 1.4–1.6 µs this way, the rest going on its 42 kB of mask and of C,
    /// beyond L1; the 16 × 160 first layer over four terms, 0.6–0.7 against 0.4 µs.
    #[inline(always)]
    fn b_in_registers<S: Simd, F: Finish<T>, const K: usize, const NB: usize>(
        self,
        simd: S,
        finish: F,
    ) {
        let m = self.m;
        // A's `K` elements of row `i`, through slices whose bounds are checked here.
        match self.a {
            Strided::Rows { data, ld } => {
                self.b_in_registers_with::<S, F, K, NB>(simd, finish, |i| {
                    let row = &data[i * ld..][..K];
                    std::array::from_fn(|p| row[p])
                })
            }
            Strided::Columns { data, ld } => {
                let columns: [&[T]; K] = std::array::from_fn(|p| &data[p * ld..][..m]);
                self.b_in_registers_with::<S, F, K, NB>(simd, finish, |i| {
                    std::array::from_fn(|p| columns[p][i])
                })
            }
        }
    }

    /// [`b_in_registers`](Product::b_in_registers) with `a_at(i)` row `i`'s elements of A.
    #[inline(always)]
    fn b_in_registers_with<S: Simd, F: Finish<T>, const K: usize, const NB: usize>(
        self,
        simd: S,
        finish: F,
        a_at: impl Fn(usize) -> [T; K] + Copy,
    ) {
        let lanes = T::lanes::<S>();
        let (n, mut c0) = (self.n, 0);
        let Product {
            m,
            b,
            c,
            accumulate,
            ..
        } = self;
        let columns = ColumnsOfB {
            m,
            n,
            b,
            accumulate,
            finish,
        };
        while c0 + NB * lanes <= n {
            columns.vectors::<S, K, NB>(simd, c0, c, a_at);
            c0 += NB * lanes;
        }
        if NB > 2 && c0 + 2 * lanes <= n {
            columns.vectors::<S, K, 2>(simd, c0, c, a_at);
            c0 += 2 * lanes;
        }
        if NB > 1 && c0 + lanes <= n {
            columns.vectors::<S, K, 1>(simd, c0, c, a_at);
            c0 += lanes;
        }
        if c0 < n {
            columns.partial::<S, K>(simd, c0, c, a_at);
        }
    }
}

/// A column block of a [`Product`] with few terms, its rows of B held in registers.
#[derive(Clone, Copy)]
struct ColumnsOfB<'a, T, F> {
    m: usize,
    n: usize,
    b: &'a [T],
    accumulate: bool,
    finish: F,
}

impl<T: Real, F: Finish<T>> ColumnsOfB<'_, T, F> {
    /// Columns `c0..c0 + NV·lanes` of every row of C.
    #[inline(always)]
    fn vectors<S: Simd, const K: usize, const NV: usize>(
        self,
        simd: S,
        c0: usize,
        c: &mut [T],
        a_at: impl Fn(usize) -> [T; K],
    ) {
        let ColumnsOfB {
            m,
            n,
            b,
            accumulate,
            finish,
        } = self;
        let width = NV * T::lanes::<S>();
        let rows_of_b: [[T::Vector<S>; NV]; K] = std::array::from_fn(|p| {
            let (row, _) = T::vectors::<S>(&b[p * n + c0..p * n + c0 + width]);
            *<&[T::Vector<S>; NV]>::try_from(row).expect("NV vectors")
        });
        let zero = T::splat(simd, T::ZERO);
        for i in 0..m {
            let (v, _) = T::vectors_mut::<S>(&mut c[i * n + c0..i * n + c0 + width]);
            let v: &mut [T::Vector<S>; NV] = v.try_into().expect("NV vectors");
            let mut acc = if accumulate { *v } else { [zero; NV] };
            for (&a_ip, row) in a_at(i).iter().zip(&rows_of_b) {
                let w = T::splat(simd, a_ip);
                for (x, &y) in acc.iter_mut().zip(row) {
                    *x = T::fma(simd, w, y, *x);
                }
            }
            finish.vectors::<S, NV>(simd, n, i, c0, &mut acc);
            *v = acc;
        }
    }

    /// The last columns `c0..` (fewer than a vector) of every row of C, in partial vectors.
    #[inline(always)]
    fn partial<S: Simd, const K: usize>(
        self,
        simd: S,
        c0: usize,
        c: &mut [T],
        a_at: impl Fn(usize) -> [T; K],
    ) {
        let ColumnsOfB {
            m,
            n,
            b,
            accumulate,
            finish,
        } = self;
        let rows_of_b: [T::Vector<S>; K] =
            std::array::from_fn(|p| T::load_partial(simd, &b[p * n + c0..(p + 1) * n]));
        for i in 0..m {
            let row = &mut c[i * n + c0..(i + 1) * n];
            let mut acc = if accumulate {
                T::load_partial(simd, row)
            } else {
                T::splat(simd, T::ZERO)
            };
            for (&a_ip, &y) in a_at(i).iter().zip(&rows_of_b) {
                acc = T::fma(simd, T::splat(simd, a_ip), y, acc);
            }
            let acc = finish.partial(simd, n, i, c0, n, acc);
            T::store_partial(simd, row, acc);
        }
    }
}

/// `acc[i] += a_p[i] · row[..NV·lanes]` for each of the `M` rows: one term of a
/// [`RowBlock`]'s product. A function rather than a closure, which would not inherit the
/// target features of the kernel it is called from.
#[inline(always)]
fn add_term<T: Real, S: Simd, const M: usize, const NV: usize>(
    simd: S,
    acc: &mut [[T::Vector<S>; NV]; M],
    row: &[T],
    a_p: [T; M],
) {
    let (row, _) = T::vectors::<S>(&row[..NV * T::lanes::<S>()]);
    let row: &[T::Vector<S>; NV] = row.try_into().expect("NV vectors");
    for (acc_i, &a_ip) in acc.iter_mut().zip(&a_p) {
        let w = T::splat(simd, a_ip);
        for (v, &x) in acc_i.iter_mut().zip(row) {
            *v = T::fma(simd, w, x, *v);
        }
    }
}

/// Where a row block of a [`Product`] reads its rows of `A`.
#[derive(Clone, Copy)]
enum BlockOfA<'a, T> {
    /// In place: element `(i, p)` at `data[i·ld + p]`, `i` from the product's first row.
    Rows { data: &'a [T], ld: usize },
    /// Copied: the block's elements at `p = 0, 1, …` one after another, `M` at a time.
    Packed(&'a [T]),
}

/// Rows `i0..i0 + M` of a [`Product`], finished by `F`.
#[derive(Clone, Copy)]
struct RowBlock<'a, T, F> {
    i0: usize,
    n: usize,
    k: usize,
    /// B with row stride `ldb`, its column `j − b_shift` holding column `j` of the product.
    b: &'a [T],
    ldb: usize,
    b_shift: usize,
    accumulate: bool,
    finish: F,
}

impl<T: Real, F: Finish<T>> RowBlock<'_, T, F> {
    /// Writes `columns` of the block's `M` rows of `C` into `c` (those rows), in blocks of
    /// `NV` vectors.
    #[inline(always)]
    fn run<S: Simd, const M: usize, const NV: usize>(
        self,
        simd: S,
        a: BlockOfA<'_, T>,
        columns: Range<usize>,
        c: &mut [T],
    ) {
        // The block's `M` elements of A at each `p` come through slices of known length taken
        // here, so that the loops over `p` index them without a bounds check.
        match a {
            BlockOfA::Rows { data, ld } => {
                let rows: [&[T]; M] =
                    std::array::from_fn(|i| &data[(self.i0 + i) * ld..][..self.k]);
                let a_terms = (0..self.k).map(|p| std::array::from_fn(|i| rows[i][p]));
                self.columns::<S, M, NV>(simd, columns, c, a_terms);
            }
            BlockOfA::Packed(panel) => {
                let (at_p, _) = panel[..M * self.k].as_chunks::<M>();
                assert_eq!(at_p.len(), self.k);
                self.columns::<S, M, NV>(simd, columns, c, at_p.iter().copied());
            }
        }
    }

    /// [`run`](RowBlock::run) with `a_terms` the block's elements of A at `p = 0, 1, …, k − 1`
    /// in turn.
    #[inline(always)]
    fn columns<S: Simd, const M: usize, const NV: usize>(
        self,
        simd: S,
        columns: Range<usize>,
        c: &mut [T],
        a_terms: impl Iterator<Item = [T; M]> + Clone,
    ) {
        let lanes = T::lanes::<S>();
        let (mut c0, end) = (columns.start, columns.end);
        // Blocks of `NV` vectors, then of two and one (so that a narrow remainder still keeps
        // several multiply–add chains going), then a partial vector.
        while c0 + NV * lanes <= end {
            self.vectors::<S, M, NV>(simd, c0, c, a_terms.clone());
            c0 += NV * lanes;
        }
        if c0 + 2 * lanes <= end {
            self.vectors::<S, M, 2>(simd, c0, c, a_terms.clone());
            c0 += 2 * lanes;
        }
        if c0 + lanes <= end {
            self.vectors::<S, M, 1>(simd, c0, c, a_terms.clone());
            c0 += lanes;
        }
        if c0 < end {
            self.partial::<S, M>(simd, c0..end, c, a_terms);
        }
    }

    /// Columns `c0..c0 + NV·lanes` of the block's `M` rows of `C` into `c` (those rows).
    #[inline(always)]
    fn vectors<S: Simd, const M: usize, const NV: usize>(
        self,
        simd: S,
        c0: usize,
        c: &mut [T],
        a_terms: impl Iterator<Item = [T; M]>,
    ) {
        let RowBlock {
            i0,
            n,
            k,
            b,
            ldb,
            b_shift,
            accumulate,
            finish,
        } = self;
        let width = NV * T::lanes::<S>();
        let zero = T::splat(simd, T::ZERO);
        let mut acc = [[zero; NV]; M];
        if accumulate {
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let (v, _) = T::vectors::<S>(&c[i * n + c0..i * n + c0 + width]);
                // A fixed-size copy, so that the accumulators stay in registers.
                let v: &[T::Vector<S>; NV] = v.try_into().expect("NV vectors");
                *acc_i = *v;
            }
        }
        // B's rows at these columns one stride apart: all but the last as exact chunks of a
        // stride, the last on its own (it may end short of a stride), and A's terms as an
        // iterator, so that the loop takes each without recomputing and checking its bounds.
        if k > 0 {
            assert!(width <= ldb, "a block wider than B's rows");
            let start = c0 - b_shift;
            let (whole, last) = b[start..].split_at((k - 1) * ldb);
            let mut a_terms = a_terms;
            for (row, a_p) in whole.chunks_exact(ldb).zip(a_terms.by_ref()) {
                add_term::<T, S, M, NV>(simd, &mut acc, row, a_p);
            }
            if let Some(a_p) = a_terms.next() {
                add_term::<T, S, M, NV>(simd, &mut acc, last, a_p);
            }
        }
        for (i, acc_i) in acc.iter_mut().enumerate() {
            finish.vectors::<S, NV>(simd, n, i0 + i, c0, acc_i);
            let (v, _) = T::vectors_mut::<S>(&mut c[i * n + c0..i * n + c0 + width]);
            let v: &mut [T::Vector<S>; NV] = v.try_into().expect("NV vectors");
            *v = *acc_i;
        }
    }

    /// The last `columns` (fewer than a vector) of the block's `M` rows, in partial vectors
    /// (the lanes past the end are zero and not stored).
    #[inline(always)]
    fn partial<S: Simd, const M: usize>(
        self,
        simd: S,
        columns: Range<usize>,
        c: &mut [T],
        a_terms: impl Iterator<Item = [T; M]>,
    ) {
        let RowBlock {
            i0,
            n,
            k,
            b,
            ldb,
            b_shift,
            accumulate,
            finish,
        } = self;
        let (c0, end) = (columns.start, columns.end);
        let mut acc = [T::splat(simd, T::ZERO); M];
        if accumulate {
            for (i, v) in acc.iter_mut().enumerate() {
                *v = T::load_partial(simd, &c[i * n + c0..i * n + end]);
            }
        }
        for (p, a_p) in a_terms.take(k).enumerate() {
            let start = p * ldb + c0 - b_shift;
            let x = T::load_partial(simd, &b[start..start + (end - c0)]);
            for (v, &a_ip) in acc.iter_mut().zip(&a_p) {
                *v = T::fma(simd, T::splat(simd, a_ip), x, *v);
            }
        }
        for (i, &v) in acc.iter().enumerate() {
            let v = finish.partial(simd, n, i0 + i, c0, end, v);
            T::store_partial(simd, &mut c[i * n + c0..i * n + end], v);
        }
    }
}

/// `C += A·Bᵀ` with `A` `m × k`, `B` `n × k` (both contiguous) and `C` `m × n` with row stride
/// `ldc`: sums over `k` (the batch, in the weight gradient `dW += dZ·Xᵀ`).
///
/// With at least [`OUTER_MIN_ROWS`] rows, the columns that fill whole vectors are outer
/// products: B is transposed a lanes × lanes block at a time in registers, and each element
/// accumulates from `C` over `p = 0, 1, …` in order with fused multiply–adds, the vectors
/// running across columns (two vectors of columns per block where there are 16 vector
/// registers, as with AVX2, so that a broadcast of A serves two multiply–adds). The remaining
/// columns (all of them, for fewer rows) are dot products, sixteen at a time (4 × 4, 8 × 2 for
/// one or two columns, or 2 × 8 and 1 × 16 for the last rows; twelve with AVX2's 16 vector
/// registers: 4 × 3, 6 × 2, 2 × 6 and 1 × 12): lane `l` sums the terms `p ≡ l` (mod lanes) in
/// order, the lanes are added in a fixed tree, and the sum is added to `C`. Results are
/// deterministic on a machine but may differ in rounding between vector widths.
pub(crate) fn gemm_abt<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    b: &[T],
    c: &mut [T],
    ldc: usize,
) {
    T::gemm_abt(m, n, k, a, b, c, ldc)
}

/// [`gemm_abt`]'s body, which [`Real::gemm_abt`] compiles for each float type.
pub(super) fn gemm_abt_in<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    b: &[T],
    c: &mut [T],
    ldc: usize,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(ldc >= n, "row stride {ldc} < n {n}");
    Arch::new().dispatch(Dots {
        m,
        n,
        k,
        a: &a[..m * k],
        b: &b[..n * k],
        c: &mut c[..(m - 1) * ldc + n],
        ldc,
    });
}

struct Dots<'a, T> {
    m: usize,
    n: usize,
    k: usize,
    a: &'a [T],
    b: &'a [T],
    c: &'a mut [T],
    ldc: usize,
}

/// Dot products one block of [`gemm_abt`] holds.
const DOTS: usize = 16;

/// Rows from which [`gemm_abt`] transposes B for outer products: a transposed block serves
/// every row, and for few rows its shuffles would cost about as much as the dot products'
/// reductions they replace.
const OUTER_MIN_ROWS: usize = 8;

/// Most elements of the buffer holding a transposed panel of B, one or two vectors of columns
/// by as many terms as fit: 16 KiB of `f32`, within L1 beside A's rows.
const PANEL_ELEMENTS: usize = 4096;

impl<T: Real> WithSimd for Dots<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(mut self, simd: S) {
        let tree = LaneTree::new(simd);
        let lanes = T::lanes::<S>();
        let wide = if self.m >= OUTER_MIN_ROWS && lanes.is_power_of_two() && lanes <= DOTS {
            self.n / lanes * lanes
        } else {
            0
        };
        if wide > 0 {
            // Two vectors of columns per block where there are 16 vector registers (AVX2), so
            // that each broadcast of A serves two multiply–adds; with one, broadcasts and
            // multiply–adds came one for one.
            let pairs = if const { wide_vectors::<T::Vector<S>>() } {
                0
            } else {
                wide / (2 * lanes)
            };
            let width = if pairs > 0 { 2 * lanes } else { lanes };
            // Reused (`Real::panel_buffer`): allocated and zeroed at every call, the panel took
            // 2.4 % of a training step's instructions, and it is overwritten before it is read.
            let mut panel = T::panel_buffer().take();
            panel.resize_for_overwrite(self.k.min(PANEL_ELEMENTS / width) * width);
            for pair in 0..pairs {
                self.outer_panel::<S, 2>(simd, &tree, pair * 2 * lanes, &mut panel);
            }
            for j0 in (pairs * 2 * lanes..wide).step_by(lanes) {
                self.outer_panel::<S, 1>(simd, &tree, j0, &mut panel);
            }
            T::panel_buffer().set(panel);
        }
        if wide == self.n {
            return;
        }
        let mut i0 = 0;
        while i0 < self.m {
            let shape = (self.m - i0, self.n - wide);
            // Sixteen accumulators with 32 vector registers, twelve with 16 (AVX2), where
            // sixteen spilled to the stack in the inner loop.
            i0 += if const { wide_vectors::<T::Vector<S>>() } {
                match shape {
                    (1, _) => self.rows::<S, 1, 16>(simd, &tree, i0, wide),
                    (8.., 1 | 2) => self.rows::<S, 8, 2>(simd, &tree, i0, wide),
                    (2 | 3, _) => self.rows::<S, 2, 8>(simd, &tree, i0, wide),
                    _ => self.rows::<S, 4, 4>(simd, &tree, i0, wide),
                }
            } else {
                match shape {
                    (1, _) => self.rows::<S, 1, 12>(simd, &tree, i0, wide),
                    (6.., 1 | 2) => self.rows::<S, 6, 2>(simd, &tree, i0, wide),
                    (2 | 3, _) => self.rows::<S, 2, 6>(simd, &tree, i0, wide),
                    _ => self.rows::<S, 4, 3>(simd, &tree, i0, wide),
                }
            };
        }
    }
}

impl<T: Real> Dots<'_, T> {
    /// Columns `j0..j0 + NV·lanes` of `C` by outer products, over chunks of the terms whose
    /// transposed B fits the panel buffer.
    #[inline(always)]
    fn outer_panel<S: Simd, const NV: usize>(
        &mut self,
        simd: S,
        tree: &LaneTree<T, S>,
        j0: usize,
        panel: &mut [T],
    ) {
        let Dots { m, k, b, .. } = *self;
        let lanes = T::lanes::<S>();
        let width = NV * lanes;
        let chunk = panel.len() / width;
        for p0 in (0..k).step_by(chunk) {
            let terms = chunk.min(k - p0);
            // Row `q` of the panel is column `p0 + q` of B's rows `j0..j0 + NV·lanes`.
            let whole = terms / lanes * lanes;
            for q0 in (0..whole).step_by(lanes) {
                for block in 0..NV {
                    let mut v = [T::splat(simd, T::ZERO); DOTS];
                    for (r, v) in v.iter_mut().enumerate().take(lanes) {
                        let start = (j0 + block * lanes + r) * k + p0 + q0;
                        *v = T::vectors::<S>(&b[start..start + lanes]).0[0];
                    }
                    tree.transpose(simd, &mut v);
                    for (q, v) in v.iter().enumerate().take(lanes) {
                        let start = (q0 + q) * width + block * lanes;
                        T::vectors_mut::<S>(&mut panel[start..start + lanes]).0[0] = *v;
                    }
                }
            }
            for q in whole..terms {
                for r in 0..width {
                    panel[q * width + r] = b[(j0 + r) * k + p0 + q];
                }
            }
            let panel = &panel[..terms * width];
            let wide_registers = const { wide_vectors::<T::Vector<S>>() };
            let mut i0 = 0;
            while i0 < m {
                // At most twelve accumulators with 16 vector registers (AVX2), where sixteen
                // spilled to the stack in the inner loop.
                i0 += match (m - i0, NV) {
                    (16.., 1) if wide_registers => {
                        self.outer_rows::<S, 16, NV>(simd, i0, j0, p0, panel)
                    }
                    (12.., 1) if !wide_registers => {
                        self.outer_rows::<S, 12, NV>(simd, i0, j0, p0, panel)
                    }
                    (6.., 2) => self.outer_rows::<S, 6, NV>(simd, i0, j0, p0, panel),
                    (8.., 1) => self.outer_rows::<S, 8, NV>(simd, i0, j0, p0, panel),
                    (4.., _) => self.outer_rows::<S, 4, NV>(simd, i0, j0, p0, panel),
                    (2.., _) => self.outer_rows::<S, 2, NV>(simd, i0, j0, p0, panel),
                    _ => self.outer_rows::<S, 1, NV>(simd, i0, j0, p0, panel),
                };
            }
        }
    }

    /// Rows `i0..i0 + R` of the panel's columns `j0..j0 + NV·lanes`, accumulated over its terms
    /// `p0..`; returns `R`.
    #[inline(always)]
    fn outer_rows<S: Simd, const R: usize, const NV: usize>(
        &mut self,
        simd: S,
        i0: usize,
        j0: usize,
        p0: usize,
        panel: &[T],
    ) -> usize {
        let Dots { k, a, ldc, .. } = *self;
        let width = NV * T::lanes::<S>();
        let mut acc = [[T::splat(simd, T::ZERO); NV]; R];
        for (i, acc_i) in acc.iter_mut().enumerate() {
            let start = (i0 + i) * ldc + j0;
            let (v, _) = T::vectors::<S>(&self.c[start..start + width]);
            *acc_i = *<&[T::Vector<S>; NV]>::try_from(v).expect("NV vectors");
        }
        let (columns, _) = T::vectors::<S>(panel);
        let (columns, _) = columns.as_chunks::<NV>();
        let terms = columns.len();
        let a_rows: [&[T]; R] = std::array::from_fn(|i| {
            let start = (i0 + i) * k + p0;
            &a[start..start + terms]
        });
        for (q, x) in columns.iter().enumerate() {
            for (acc_i, row) in acc.iter_mut().zip(&a_rows) {
                let w = T::splat(simd, row[q]);
                for (v, &x) in acc_i.iter_mut().zip(x) {
                    *v = T::fma(simd, w, x, *v);
                }
            }
        }
        for (i, acc_i) in acc.iter().enumerate() {
            let start = (i0 + i) * ldc + j0;
            let (v, _) = T::vectors_mut::<S>(&mut self.c[start..start + width]);
            *<&mut [T::Vector<S>; NV]>::try_from(v).expect("NV vectors") = *acc_i;
        }
        R
    }

    /// Rows `i0..i0 + MR` of `C` by dot products, `NR` columns at a time from column `j_start`
    /// (`MR · NR` ≤ [`DOTS`]); returns `MR`.
    #[inline(always)]
    fn rows<S: Simd, const MR: usize, const NR: usize>(
        &mut self,
        simd: S,
        tree: &LaneTree<T, S>,
        i0: usize,
        j_start: usize,
    ) -> usize {
        let Dots { n, k, a, b, .. } = *self;
        let lanes = T::lanes::<S>();
        let whole = k / lanes;
        let zero = T::splat(simd, T::ZERO);
        let av: [&[T::Vector<S>]; MR] =
            std::array::from_fn(|i| T::vectors::<S>(&a[(i0 + i) * k..(i0 + i + 1) * k]).0);
        for j0 in (j_start..n).step_by(NR) {
            // A partial block repeats its last column and stores only the valid ones.
            let rj: [usize; NR] = std::array::from_fn(|j| (j0 + j).min(n - 1));
            let bv: [&[T::Vector<S>]; NR] =
                std::array::from_fn(|j| T::vectors::<S>(&b[rj[j] * k..rj[j] * k + k]).0);
            let mut acc = [[zero; NR]; MR];
            for q in 0..whole {
                // The narrower side's vectors stay in registers while the other side's pass
                // one at a time: 12 accumulators + min(MR, NR) + 1 fit AVX2's 16 registers,
                // where holding both sides (2 × 6: 12 + 2 + 6) spilled four accumulators to
                // the stack in the loop. Each accumulator still takes one multiply–add per `q`.
                if MR <= NR {
                    let x: [T::Vector<S>; MR] = std::array::from_fn(|i| av[i][q]);
                    for (j, y) in bv.iter().enumerate() {
                        let y = y[q];
                        for (acc_i, &x) in acc.iter_mut().zip(&x) {
                            acc_i[j] = T::fma(simd, x, y, acc_i[j]);
                        }
                    }
                } else {
                    let y: [T::Vector<S>; NR] = std::array::from_fn(|j| bv[j][q]);
                    for (acc_i, x) in acc.iter_mut().zip(&av) {
                        let x = x[q];
                        for (v, &y) in acc_i.iter_mut().zip(&y) {
                            *v = T::fma(simd, x, y, *v);
                        }
                    }
                }
            }
            let mut flat = [zero; DOTS];
            for (t, f) in flat.iter_mut().enumerate().take(MR * NR) {
                *f = acc[t / NR][t % NR];
            }
            let mut sums = tree.sums(simd, flat);
            // The terms past the whole vectors, in order after them (none for a batch of 160).
            let tail = whole * lanes..k;
            if !tail.is_empty() {
                for (t, s) in sums.iter_mut().enumerate().take(MR * NR) {
                    let (row, col) = (i0 + t / NR, rj[t % NR]);
                    let a_tail = &a[row * k + tail.start..row * k + k];
                    let b_tail = &b[col * k + tail.start..col * k + k];
                    for (&x, &y) in a_tail.iter().zip(b_tail) {
                        *s = x.mul_add(y, *s);
                    }
                }
            }
            for i in 0..MR {
                let c_row = &mut self.c[(i0 + i) * self.ldc + j0..];
                for (c, &s) in c_row.iter_mut().zip(&sums[i * NR..]).take(NR.min(n - j0)) {
                    *c += s;
                }
            }
        }
        MR
    }
}

/// Lane exchanges over [`DOTS`] vectors by levels of rotations and selections: the lane sums
/// of sixteen vectors by a transposing tree (each level adds the upper half of every vector's
/// unsummed span onto its lower half and merges each pair of vectors into one, so sixteen sums
/// cost fifteen merges instead of sixteen horizontal reductions), and a lanes × lanes block
/// transpose. For AVX2's `f32` vectors both run as shuffles with immediate operands
/// ([`avx2_f32`]): in `f32` on a Zen 3 machine that took the weight gradient of the throwing
/// network's 64 × 18 layer from 98.3 k to 85.7 k instructions per call, and its 2 × 66 and
/// 16 × 4 ones (all dot products) from 15.5 k to 12.9 k and from 9.0 k to 7.4 k.
struct LaneTree<T: Real, S: Simd> {
    /// `keep_first[l]` is positive in the lanes that level `l` takes from the first vector
    /// of a pair (`j mod 2h < h` for the level's half-span `h`), negative elsewhere.
    keep_first: [T::Vector<S>; 4],
}

impl<T: Real, S: Simd> LaneTree<T, S> {
    #[inline(always)]
    fn new(simd: S) -> Self {
        let lanes = T::lanes::<S>();
        let keep_first = std::array::from_fn(|level| {
            let half = (lanes >> (level + 1)).max(1);
            let pattern: [T; DOTS] = std::array::from_fn(|j| {
                T::from_f64(if j % (2 * half) < half { 1.0 } else { -1.0 })
            });
            match T::vectors::<S>(&pattern[..lanes.min(DOTS)]).0 {
                [v, ..] => *v,
                [] => T::splat(simd, T::ONE),
            }
        });
        LaneTree { keep_first }
    }

    /// `v[..lanes]` transposed as a lanes × lanes block whose row `r` is `v[r]` (lanes a power
    /// of two): level `l` swaps bit `h = lanes >> (l + 1)` between row and lane, exchanging the
    /// off-diagonal halves of every pair of rows `h` apart — `lanes · log2(lanes)` rotations
    /// and selections for the block, where loading each column would be a gather.
    #[inline(always)]
    fn transpose(&self, simd: S, v: &mut [T::Vector<S>; DOTS]) {
        #[cfg(target_arch = "x86_64")]
        if avx2_f32::transpose(simd, v) {
            return;
        }
        self.transpose_by_rotations(simd, v);
    }

    /// [`transpose`](LaneTree::transpose) by the generic rotations and selections.
    #[inline(always)]
    fn transpose_by_rotations(&self, simd: S, v: &mut [T::Vector<S>; DOTS]) {
        let lanes = T::lanes::<S>();
        debug_assert!(lanes.is_power_of_two() && lanes <= DOTS);
        for (level, &keep_first) in self.keep_first.iter().enumerate() {
            let half = lanes >> (level + 1);
            if half == 0 {
                break;
            }
            // The rows with bit h clear, in runs of h.
            for run in (0..lanes).step_by(2 * half) {
                for r in run..run + half {
                    let (x, y) = (v[r], v[r + half]);
                    // Row r keeps its lanes with bit h clear and takes row r + h's from h
                    // lanes down; row r + h takes row r's lanes with bit h set, h lanes up.
                    v[r] = T::select_positive(simd, keep_first, x, T::rotate_up(simd, y, half));
                    v[r + half] = T::select_positive(
                        simd,
                        keep_first,
                        T::rotate_up(simd, x, lanes - half),
                        y,
                    );
                }
            }
        }
    }

    /// Level `level` (half-span `lanes >> (level + 1)`) on `v`, pairs `(2s, 2s + 1)` into `s`.
    #[inline(always)]
    fn merge<const H: usize>(
        &self,
        simd: S,
        level: usize,
        v: &[T::Vector<S>],
    ) -> [T::Vector<S>; H] {
        #[cfg(target_arch = "x86_64")]
        if let Some(merged) = avx2_f32::merge(simd, level, v) {
            return merged;
        }
        self.merge_by_rotations(simd, level, v)
    }

    /// [`merge`](LaneTree::merge) by the generic rotations and selections.
    #[inline(always)]
    fn merge_by_rotations<const H: usize>(
        &self,
        simd: S,
        level: usize,
        v: &[T::Vector<S>],
    ) -> [T::Vector<S>; H] {
        let mut merged = [v[0]; H];
        let lanes = T::lanes::<S>();
        let half = lanes >> (level + 1);
        // A loop, not `array::from_fn`: a closure would be compiled without the instruction
        // set's target features.
        for (s, m) in merged.iter_mut().enumerate() {
            let (x, y) = (v[2 * s], v[2 * s + 1]);
            // Lane j + half of x onto lane j, lane j − half of y onto lane j.
            let x = T::add_v(simd, x, T::rotate_up(simd, x, lanes - half));
            let y = T::add_v(simd, y, T::rotate_up(simd, y, half));
            *m = T::select_positive(simd, self.keep_first[level], x, y);
        }
        merged
    }

    #[inline(always)]
    fn sums(&self, simd: S, v: [T::Vector<S>; DOTS]) -> [T; DOTS] {
        let lanes = T::lanes::<S>();
        if !matches!(lanes, 2 | 4 | 8 | 16) {
            let mut sums = [T::ZERO; DOTS];
            for (s, &x) in sums.iter_mut().zip(&v) {
                *s = T::lane_sum(simd, x);
            }
            return sums;
        }
        // After log2(lanes) levels, vector g holds the sums of inputs lanes·g + r, input
        // r at lane bitreverse(r) (each level interleaves the halves of a pair).
        let mut out = [T::ZERO; DOTS];
        let mut put = |vs: &[T::Vector<S>]| {
            for (chunk, x) in out.chunks_exact_mut(lanes).zip(vs) {
                T::vectors_mut::<S>(chunk).0[0] = *x;
            }
        };
        let l1: [T::Vector<S>; 8] = self.merge(simd, 0, &v);
        if lanes == 2 {
            put(&l1);
        } else {
            let l2: [T::Vector<S>; 4] = self.merge(simd, 1, &l1);
            if lanes == 4 {
                put(&l2);
            } else {
                let l3: [T::Vector<S>; 2] = self.merge(simd, 2, &l2);
                if lanes == 8 {
                    put(&l3);
                } else {
                    let l4: [T::Vector<S>; 1] = self.merge(simd, 3, &l3);
                    put(&l4);
                }
            }
        }
        // Constant tables, so that the permutation compiles to moves (computed indices became
        // a gather as slow as the whole reduction).
        let order = match lanes {
            2 => &const { bit_reversed_lanes(2) },
            4 => &const { bit_reversed_lanes(4) },
            8 => &const { bit_reversed_lanes(8) },
            _ => &const { bit_reversed_lanes(16) },
        };
        let mut sums = [T::ZERO; DOTS];
        for (s, &t) in sums.iter_mut().zip(order) {
            *s = out[t];
        }
        sums
    }
}

/// [`LaneTree`]'s transpose and merges for AVX2's 8-lane `f32` vectors by shuffles with
/// immediate operands. pulp's rotation by a run-time amount is a byte shuffle of both halves,
/// about eight instructions, and the generic tree spends two rotations and a selection per
/// merge; these move each lane to the same place, and each merged lane is the sum of the same
/// two lanes, so the results are the same bit for bit.
#[cfg(target_arch = "x86_64")]
mod avx2_f32 {
    use pulp::x86::V3;
    use pulp::{cast, f32x8};
    use std::any::Any;
    use std::arch::x86_64::__m256;

    /// `simd` as AVX2, when it is.
    #[inline(always)]
    fn v3<S: 'static>(simd: &S) -> Option<V3> {
        (simd as &dyn Any).downcast_ref::<V3>().copied()
    }

    /// Transposes `v[..8]` as an 8 × 8 block (row `r` is `v[r]`) when `S` is AVX2 and `V`
    /// its `f32` vector; returns whether it did.
    #[inline(always)]
    pub(super) fn transpose<S: 'static, V: 'static, const N: usize>(
        simd: S,
        v: &mut [V; N],
    ) -> bool {
        let (Some(simd), Some(v)) = (v3(&simd), (v as &mut dyn Any).downcast_mut::<[f32x8; N]>())
        else {
            return false;
        };
        let avx = simd.avx;
        let r: [__m256; 8] = [
            cast(v[0]),
            cast(v[1]),
            cast(v[2]),
            cast(v[3]),
            cast(v[4]),
            cast(v[5]),
            cast(v[6]),
            cast(v[7]),
        ];
        // Pairs of rows interleaved, then pairs of pairs, then the 128-bit halves exchanged.
        let t = [
            avx._mm256_unpacklo_ps(r[0], r[1]),
            avx._mm256_unpackhi_ps(r[0], r[1]),
            avx._mm256_unpacklo_ps(r[2], r[3]),
            avx._mm256_unpackhi_ps(r[2], r[3]),
            avx._mm256_unpacklo_ps(r[4], r[5]),
            avx._mm256_unpackhi_ps(r[4], r[5]),
            avx._mm256_unpacklo_ps(r[6], r[7]),
            avx._mm256_unpackhi_ps(r[6], r[7]),
        ];
        let q = [
            avx._mm256_shuffle_ps::<0x44>(t[0], t[2]),
            avx._mm256_shuffle_ps::<0xEE>(t[0], t[2]),
            avx._mm256_shuffle_ps::<0x44>(t[1], t[3]),
            avx._mm256_shuffle_ps::<0xEE>(t[1], t[3]),
            avx._mm256_shuffle_ps::<0x44>(t[4], t[6]),
            avx._mm256_shuffle_ps::<0xEE>(t[4], t[6]),
            avx._mm256_shuffle_ps::<0x44>(t[5], t[7]),
            avx._mm256_shuffle_ps::<0xEE>(t[5], t[7]),
        ];
        v[0] = cast(avx._mm256_permute2f128_ps::<0x20>(q[0], q[4]));
        v[1] = cast(avx._mm256_permute2f128_ps::<0x20>(q[1], q[5]));
        v[2] = cast(avx._mm256_permute2f128_ps::<0x20>(q[2], q[6]));
        v[3] = cast(avx._mm256_permute2f128_ps::<0x20>(q[3], q[7]));
        v[4] = cast(avx._mm256_permute2f128_ps::<0x31>(q[0], q[4]));
        v[5] = cast(avx._mm256_permute2f128_ps::<0x31>(q[1], q[5]));
        v[6] = cast(avx._mm256_permute2f128_ps::<0x31>(q[2], q[6]));
        v[7] = cast(avx._mm256_permute2f128_ps::<0x31>(q[3], q[7]));
        true
    }

    /// [`LaneTree::merge`](super::LaneTree::merge) at `level` (half-span `4 >> level`) of
    /// `v`'s pairs when `S` is AVX2 and `V` its `f32` vector, else `None`. Lane `j` of a
    /// merged pair `(x, y)` is `x[j] + x[j + h]` where `j mod 2h < h`, else `y[j − h] + y[j]`.
    #[inline(always)]
    pub(super) fn merge<S: 'static, V: 'static + Copy, const H: usize>(
        simd: S,
        level: usize,
        v: &[V],
    ) -> Option<[V; H]> {
        let simd = v3(&simd)?;
        let mut result = [v[0]; H];
        let merged = (&mut result as &mut dyn Any).downcast_mut::<[f32x8; H]>()?;
        let avx = simd.avx;
        // A loop, not `array::from_fn`: a closure would be compiled without the instruction
        // set's target features.
        for (s, m) in merged.iter_mut().enumerate() {
            let (Some(&x), Some(&y)) = (
                (&v[2 * s] as &dyn Any).downcast_ref::<f32x8>(),
                (&v[2 * s + 1] as &dyn Any).downcast_ref::<f32x8>(),
            ) else {
                return None;
            };
            let (x, y): (__m256, __m256) = (cast(x), cast(y));
            let (first, second) = match level {
                // [x_lo, y_lo] + [x_hi, y_hi].
                0 => (
                    avx._mm256_permute2f128_ps::<0x20>(x, y),
                    avx._mm256_permute2f128_ps::<0x31>(x, y),
                ),
                // [x0 x1 y2 y3] + [x2 x3 y0 y1] in each half.
                1 => (
                    avx._mm256_shuffle_ps::<0xE4>(x, y),
                    avx._mm256_shuffle_ps::<0x4E>(x, y),
                ),
                // [x0 y1 x2 y3] + [x1 y0 x3 y2] in each half.
                _ => (
                    avx._mm256_blend_ps::<0xAA>(x, y),
                    avx._mm256_permute_ps::<0xB1>(avx._mm256_blend_ps::<0x55>(x, y)),
                ),
            };
            *m = cast(avx._mm256_add_ps(first, second));
        }
        Some(result)
    }
}

/// Where [`LaneTree::sums`] finds sum `t` among the tree's outputs for vectors of `lanes` lanes
/// (a power of two from 2 to 16): within each group of `lanes` sums, at the bit-reversed
/// position.
const fn bit_reversed_lanes(lanes: usize) -> [usize; DOTS] {
    let bits = lanes.trailing_zeros();
    let mut order = [0; DOTS];
    let mut t = 0;
    while t < DOTS {
        let r = t % lanes;
        order[t] = t - r + (r.reverse_bits() >> (usize::BITS - bits));
        t += 1;
    }
    order
}

#[cfg(test)]
pub(super) mod tests {
    use super::super::aligned::Aligned;
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn rand_vec(rng: &mut rand::rngs::ChaCha8Rng, len: usize) -> Vec<f64> {
        (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// `A·B` for `A` read through (row, column) strides.
    fn naive(
        m: usize,
        n: usize,
        k: usize,
        a: &[f64],
        (rs, cs): (usize, usize),
        b: &[f64],
    ) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    c[i * n + j] += a[i * rs + p * cs] * b[p * n + j];
                }
            }
        }
        c
    }

    fn to_f32(v: &[f64]) -> Vec<f32> {
        v.iter().map(|&x| x as f32).collect()
    }

    /// [`gemm`] with no epilogue on the instruction set `simd`.
    fn gemm_on<T: Real, S: Simd>(
        simd: S,
        m: usize,
        n: usize,
        k: usize,
        a: Strided<'_, T>,
        b: &[T],
        c: &mut [T],
        accumulate: bool,
    ) {
        if k == 0 {
            // Handled before the dispatch.
            return gemm(m, n, k, a, b, c, accumulate, Epilogue::Store);
        }
        assert!(a.holds(m, k));
        let product = Product {
            m,
            n,
            k,
            a,
            b: &b[..k * n],
            c: &mut c[..m * n],
            accumulate,
            epilogue: Epilogue::Store,
        };
        if k <= B_IN_REGISTERS_MAX_K {
            product.launch::<BInRegisters>(On(simd));
        } else {
            product.launch::<RowBlocks>(On(simd));
        }
    }

    /// Every path of the kernels (B's rows in registers for one to four terms; whole blocks,
    /// single vectors, scalar columns, 1–4 rows, row blocks outermost and panels of columns,
    /// packed or not), plain and transposed `A`,
    /// accumulating or not, in both precisions, on every instruction set (and so with each
    /// register block).
    #[test]
    fn gemm_matches_naive() {
        struct Check;
        impl WithSimd for Check {
            type Output = ();
            fn with_simd<S: Simd>(self, simd: S) {
                let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(11);
                for &(m, n, k) in &[
                    (1, 1, 1),
                    // B's rows in registers: one to four terms, whole blocks, pairs, single
                    // vectors and partial ones.
                    (66, 160, 2),
                    (16, 160, 4),
                    (3, 45, 1),
                    (9, 61, 3),
                    (5, 7, 4),
                    (64, 160, 18),
                    (18, 160, 64),
                    (2, 160, 66),
                    (5, 77, 3),
                    (7, 9, 5),
                    (3, 129, 17),
                    (6, 40, 0),
                    (37, 300, 40),
                    // B over `ROW_BLOCKS_OUTER_BYTES` in f64 (not in f32): panels of columns,
                    // copied for 33 rows, read in place for 9.
                    (33, 520, 40),
                    (9, 600, 30),
                ] {
                    // Row-major with a row stride past k, and transposed with one past m.
                    for (rs, cs) in [(k + 1, 1), (1, m + 1)] {
                        fn strided<T>(a: &[T], (rs, cs): (usize, usize)) -> Strided<'_, T> {
                            if cs == 1 {
                                Strided::rows(a, rs)
                            } else {
                                Strided::transposed(a, cs)
                            }
                        }
                        let a = rand_vec(&mut rng, (m + 1) * (k + 1));
                        let b = rand_vec(&mut rng, k * n);
                        let want = naive(m, n, k, &a, (rs, cs), &b);
                        let c0 = rand_vec(&mut rng, m * n);
                        for accumulate in [false, true] {
                            let mut c = c0.clone();
                            gemm_on(simd, m, n, k, strided(&a, (rs, cs)), &b, &mut c, accumulate);
                            let mut c32 = to_f32(&c0);
                            let a32 = to_f32(&a);
                            let a32 = strided(&a32, (rs, cs));
                            let b32 = to_f32(&b);
                            gemm_on(simd, m, n, k, a32, &b32, &mut c32, accumulate);
                            for i in 0..m * n {
                                let w = want[i] + if accumulate { c0[i] } else { 0.0 };
                                // ≤ 66 products of numbers in [-1, 1]: f64 rounding ≪ 1e-12; f32
                                // inputs and sums, 67 terms × 6e-8 relative each < 1e-5.
                                assert!((c[i] - w).abs() < 1e-12, "{m}×{n}×{k} at {i}");
                                assert!(
                                    (f64::from(c32[i]) - w).abs() < 1e-5,
                                    "f32 {m}×{n}×{k} at {i}"
                                );
                            }
                        }
                    }
                }
            }
        }
        on_every_instruction_set(|| Check);
    }

    /// Sums are in order `p = 0, 1, …` with one rounding per term, whatever the column's path.
    #[test]
    fn gemm_sums_in_order_with_fused_multiply_adds() {
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(12);
        // Register blocks (9 terms) and B's rows in registers (2 terms).
        for (m, n, k) in [(3, 70, 9), (5, 70, 2)] {
            let a = rand_vec(&mut rng, m * k);
            let b = rand_vec(&mut rng, k * n);
            let mut c = vec![0.0; m * n];
            gemm(
                m,
                n,
                k,
                Strided::rows(&a, k),
                &b,
                &mut c,
                false,
                Epilogue::Store,
            );
            for i in 0..m {
                for j in 0..n {
                    let want = (0..k).fold(0.0, |s, p| a[i * k + p].mul_add(b[p * n + j], s));
                    assert_eq!(c[i * n + j].to_bits(), want.to_bits());
                }
            }
        }
    }

    /// The epilogues equal the elementwise pass after a plain product, bit for bit, on every
    /// path of the kernel (whole blocks, single vectors, partial vectors), in both precisions.
    #[test]
    fn epilogues_equal_the_separate_pass() {
        fn check<T: Real>(to: impl Fn(f64) -> T) {
            let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(14);
            // Register blocks (5 terms) and B's rows in registers (3 terms).
            for (m, n, k) in [(7, 150, 5), (7, 150, 3)] {
                let conv = |v: Vec<f64>| v.into_iter().map(&to).collect::<Vec<T>>();
                let a = conv(rand_vec(&mut rng, m * k));
                let b = conv(rand_vec(&mut rng, k * n));
                let bias = conv(rand_vec(&mut rng, m));
                let mask = conv(rand_vec(&mut rng, m * n));
                let a = Strided::rows(&a, k);
                let mut plain = vec![T::ZERO; m * n];
                gemm(m, n, k, a, &b, &mut plain, false, Epilogue::Store);
                let relu_if =
                    |relu: bool, pre: T| if !relu || pre > T::ZERO { pre } else { T::ZERO };
                let same = |got: &[T], want: &dyn Fn(usize) -> T, what: &str| {
                    for (i, g) in got.iter().enumerate() {
                        assert_eq!(
                            g.to_f64().to_bits(),
                            want(i).to_f64().to_bits(),
                            "{what} at {i}"
                        );
                    }
                };
                for relu in [false, true] {
                    let mut c = vec![T::ZERO; m * n];
                    let epilogue = Epilogue::Bias { bias: &bias, relu };
                    gemm(m, n, k, a, &b, &mut c, false, epilogue);
                    same(&c, &|i| relu_if(relu, plain[i] + bias[i / n]), "bias");
                    let context = conv(rand_vec(&mut rng, 3 * m));
                    let latent = conv(rand_vec(&mut rng, m * n));
                    let grid = Epilogue::Grid {
                        context: &context[1..],
                        stride: 3,
                        latent: &latent,
                        relu,
                    };
                    gemm(m, n, k, a, &b, &mut c, false, grid);
                    let want =
                        |i: usize| relu_if(relu, plain[i] + (context[1 + 3 * (i / n)] + latent[i]));
                    same(&c, &want, "grid");
                }
                let rows = 5;
                let mut c = vec![T::ZERO; m * n];
                let epilogue = Epilogue::PositiveMask { mask: &mask, rows };
                gemm(m, n, k, a, &b, &mut c, false, epilogue);
                let keep = |i: usize| i / n >= rows || mask[i] > T::ZERO;
                same(&c, &|i| if keep(i) { plain[i] } else { T::ZERO }, "mask");
            }
        }
        check(|x| x);
        check(|x| x as f32);
    }

    /// Runs `check()` on the scalar fallback and on each x86 instruction set this machine has.
    pub(in crate::network) fn on_every_instruction_set<W: WithSimd<Output = ()>>(
        check: impl Fn() -> W,
    ) {
        Simd::vectorize(pulp::Scalar::new(), check());
        #[cfg(target_arch = "x86_64")]
        {
            if let Some(simd) = pulp::x86::V3::try_new() {
                Simd::vectorize(simd, check());
            }
            if let Some(simd) = pulp::x86::V4::try_new() {
                Simd::vectorize(simd, check());
            }
        }
    }

    /// The lane-sum tree and the block transpose on every instruction set this machine has
    /// (lane counts 1 to 16 in the two precisions), against a plain sum of each vector's lanes
    /// and an element-by-element transpose.
    #[test]
    fn lane_networks_match_plain_results_on_every_instruction_set() {
        struct Check;
        impl WithSimd for Check {
            type Output = ();
            fn with_simd<S: Simd>(self, simd: S) {
                fn run<T: Real, S: Simd>(simd: S) {
                    let lanes = T::lanes::<S>();
                    // Small integers: every order of summation gives the exact sum.
                    let values: Vec<T> = (0..DOTS * lanes)
                        .map(|i| T::from_f64(((i * 37) % 101) as f64 - 50.0))
                        .collect();
                    let v: [T::Vector<S>; DOTS] =
                        std::array::from_fn(|t| T::vectors::<S>(&values[t * lanes..]).0[0]);
                    let sums = LaneTree::<T, S>::new(simd).sums(simd, v);
                    for (t, got) in sums.iter().enumerate() {
                        let want: f64 = values[t * lanes..(t + 1) * lanes]
                            .iter()
                            .map(|x| x.to_f64())
                            .sum();
                        assert_eq!(got.to_f64(), want, "vector {t} of {lanes} lanes");
                    }
                    let mut block = v;
                    LaneTree::<T, S>::new(simd).transpose(simd, &mut block);
                    let mut out = vec![T::ZERO; DOTS * lanes];
                    for (row, x) in out.chunks_exact_mut(lanes).zip(&block) {
                        T::vectors_mut::<S>(row).0[0] = *x;
                    }
                    for r in 0..lanes {
                        for c in 0..lanes {
                            assert_eq!(
                                out[r * lanes + c].to_f64(),
                                values[c * lanes + r].to_f64(),
                                "({r}, {c}) of a {lanes}-lane block"
                            );
                        }
                    }
                }
                run::<f32, S>(simd);
                run::<f64, S>(simd);
                same_bits_as_rotations::<f32, S>(simd);
                same_bits_as_rotations::<f64, S>(simd);
            }
        }
        on_every_instruction_set(|| Check);
        Arch::new().dispatch(Check);
    }

    /// The tree's transpose and merges (shuffles with immediates on AVX2 in `f32`) equal the
    /// generic rotations and selections bit for bit, on values whose sums round.
    fn same_bits_as_rotations<T: Real, S: Simd>(simd: S) {
        let lanes = T::lanes::<S>();
        if !matches!(lanes, 2 | 4 | 8 | 16) {
            return;
        }
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(15);
        let values: Vec<T> = rand_vec(&mut rng, DOTS * lanes)
            .into_iter()
            .map(|x| T::from_f64(x * 1e3))
            .collect();
        let v: [T::Vector<S>; DOTS] =
            std::array::from_fn(|t| T::vectors::<S>(&values[t * lanes..]).0[0]);
        let bits = |vs: &[T::Vector<S>]| -> Vec<u64> {
            let mut out = vec![T::ZERO; vs.len() * lanes];
            for (row, x) in out.chunks_exact_mut(lanes).zip(vs) {
                T::vectors_mut::<S>(row).0[0] = *x;
            }
            out.iter().map(|x| x.to_f64().to_bits()).collect()
        };
        let tree = LaneTree::<T, S>::new(simd);
        let (mut fast, mut generic) = (v, v);
        tree.transpose(simd, &mut fast);
        tree.transpose_by_rotations(simd, &mut generic);
        assert_eq!(bits(&fast), bits(&generic), "transpose, {lanes} lanes");
        for level in 0..lanes.trailing_zeros() as usize {
            let fast: [T::Vector<S>; 8] = tree.merge(simd, level, &v);
            let generic: [T::Vector<S>; 8] = tree.merge_by_rotations(simd, level, &v);
            assert_eq!(bits(&fast), bits(&generic), "merge {level}, {lanes} lanes");
        }
    }

    /// Fills this thread's panel buffers with NaN, so that a product reading an element of its
    /// panel that it did not write gives NaN.
    fn poison_panels() {
        let mut f32s = Aligned::new();
        f32s.resize(PANEL_ELEMENTS, f32::NAN);
        f32::panel_buffer().set(f32s);
        let mut f64s = Aligned::new();
        f64s.resize(PANEL_ELEMENTS, f64::NAN);
        f64::panel_buffer().set(f64s);
    }

    /// `gemm_abt` through one instruction set (the function itself takes the best).
    fn gemm_abt_with<T: Real, S: Simd>(
        simd: S,
        m: usize,
        n: usize,
        k: usize,
        a: &[T],
        b: &[T],
        c: &mut [T],
        ldc: usize,
    ) {
        let c = &mut c[..(m - 1) * ldc + n];
        Simd::vectorize(
            simd,
            Dots {
                m,
                n,
                k,
                a,
                b,
                c,
                ldc,
            },
        );
    }

    /// Every path of `gemm_abt` (outer products over whole vectors of columns with each row-block
    /// size, chunks of terms past the panel buffer and a partial block of terms; dot products for
    /// the remaining columns and for few rows) on every instruction set, in both precisions,
    /// against a sum in `f64`.
    #[test]
    fn gemm_abt_matches_naive() {
        struct Check;
        impl WithSimd for Check {
            type Output = ();
            fn with_simd<S: Simd>(self, simd: S) {
                let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(13);
                for &(m, n, k) in &[
                    (1, 1, 1),
                    (64, 18, 160),
                    (2, 66, 160),
                    (5, 3, 13),
                    (7, 5, 161),
                    (37, 33, 300),
                    (15, 16, 1100),
                    (8, 40, 19),
                ] {
                    let ldc = n + 1;
                    let a = rand_vec(&mut rng, m * k);
                    let b = rand_vec(&mut rng, n * k);
                    let c0 = rand_vec(&mut rng, m * ldc);
                    let mut c = c0.clone();
                    poison_panels();
                    gemm_abt_with(simd, m, n, k, &a, &b, &mut c, ldc);
                    let mut c32 = to_f32(&c0);
                    gemm_abt_with(simd, m, n, k, &to_f32(&a), &to_f32(&b), &mut c32, ldc);
                    for i in 0..m {
                        for j in 0..n {
                            let terms = (0..k).map(|p| a[i * k + p] * b[j * k + p]);
                            let want: f64 = terms.clone().sum();
                            let scale: f64 =
                                terms.map(f64::abs).sum::<f64>() + c0[i * ldc + j].abs();
                            // Any order of k + 1 additions with one rounding each errs by at
                            // most (k + 1)·u of the sum of magnitudes; the f32 inputs add two
                            // roundings per term (and C's own), so (k + 4)·u bounds both.
                            let got = c[i * ldc + j] - c0[i * ldc + j];
                            let bound = (k + 4) as f64 * f64::EPSILON * scale;
                            assert!((got - want).abs() <= bound, "{m}×{n}×{k} ({i}, {j})");
                            let c0_32 = f64::from(c0[i * ldc + j] as f32);
                            let got32 = f64::from(c32[i * ldc + j]) - c0_32;
                            let bound32 = (k + 4) as f64 * f64::from(f32::EPSILON) * scale;
                            assert!(
                                (got32 - want).abs() <= bound32,
                                "f32 {m}×{n}×{k} ({i}, {j})"
                            );
                        }
                        // The padding column is untouched.
                        assert_eq!(c[i * ldc + n], c0[i * ldc + n]);
                        assert_eq!(c32[i * ldc + n], c0[i * ldc + n] as f32);
                    }
                }
            }
        }
        on_every_instruction_set(|| Check);
    }
}
