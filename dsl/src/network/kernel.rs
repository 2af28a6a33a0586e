//! Small dense matrix kernels for the batched layers.
//!
//! The products are the register-blocked kernels of [`blocked`](super::blocked), vectorised by
//! `pulp` with run-time dispatch; the elementwise passes are safe Rust that LLVM vectorises,
//! compiled once per instruction set by [`multiversion`] and picked at run time. Nothing here
//! is `unsafe`.
//!
//! Everything is generic over [`Real`]: `f64` by default, and `f32` for the passes of networks
//! that opt into it (see [`Precision`](super::Precision)), which halves the work per
//! multiply–add.
//!
//! All matrices are row-major. Batched activations are stored *feature-major* (`features × n`,
//! one row per feature, one column per sample/node/edge) so that the long batch dimension is the
//! contiguous, vectorised one.

use super::activation::Activation;
use super::aligned::Aligned;
use super::blocked::Epilogue;
use multiversion::multiversion;
use pulp::Simd;
use std::cell::Cell;
use std::fmt::Debug;
use std::ops::{Add, AddAssign, Mul, MulAssign};
use std::thread::LocalKey;

/// A floating-point type the batched kernels run in (`f64` or `f32`).
pub(crate) trait Real:
    Copy
    + Default
    + Debug
    + PartialOrd
    + Add<Output = Self>
    + AddAssign
    + Mul<Output = Self>
    + MulAssign
    + Send
    + Sync
    + 'static
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// The nearest value of this type.
    fn from_f64(v: f64) -> Self;
    /// The exact `f64` value.
    fn to_f64(self) -> f64;
    /// `self · a + b` with one rounding (an FMA instruction where the CPU has one; a correctly
    /// rounded software FMA otherwise, so every machine gets the same bits).
    fn mul_add(self, a: Self, b: Self) -> Self;
    /// A vector of this type for the instruction set `S`.
    type Vector<S: Simd>: Copy;
    /// `S`'s vector lanes of this type.
    fn lanes<S: Simd>() -> usize;
    /// Every lane `x`.
    fn splat<S: Simd>(simd: S, x: Self) -> Self::Vector<S>;
    /// `a·b + c` lane by lane with one rounding.
    fn fma<S: Simd>(
        simd: S,
        a: Self::Vector<S>,
        b: Self::Vector<S>,
        c: Self::Vector<S>,
    ) -> Self::Vector<S>;
    /// `a + b` lane by lane.
    fn add_v<S: Simd>(simd: S, a: Self::Vector<S>, b: Self::Vector<S>) -> Self::Vector<S>;
    /// `a` where `mask > 0`, else 0, lane by lane (ReLU's adjoint when `mask` is the layer's
    /// output; ReLU itself is [`relu_v`](Real::relu_v)).
    fn where_positive<S: Simd>(
        simd: S,
        mask: Self::Vector<S>,
        a: Self::Vector<S>,
    ) -> Self::Vector<S>;
    /// ReLU lane by lane: `max(a, 0)`, and 0 where `a` is NaN, as
    /// [`where_positive`](Real::where_positive)`(a, a)` gives, in one instruction instead of
    /// three (x86's `max` returns its second operand when either is NaN).
    fn relu_v<S: Simd>(simd: S, a: Self::Vector<S>) -> Self::Vector<S>;
    /// `a` where `mask > 0`, else `b`, lane by lane.
    fn select_positive<S: Simd>(
        simd: S,
        mask: Self::Vector<S>,
        a: Self::Vector<S>,
        b: Self::Vector<S>,
    ) -> Self::Vector<S>;
    /// `v` with lane `j` moved to lane `(j + amount) mod lanes`.
    fn rotate_up<S: Simd>(simd: S, v: Self::Vector<S>, amount: usize) -> Self::Vector<S>;
    /// The sum of the lanes (in `S`'s fixed order).
    fn lane_sum<S: Simd>(simd: S, v: Self::Vector<S>) -> Self;
    /// The first `x.len()` (fewer than `lanes`) lanes loaded from `x`, the rest 0.
    fn load_partial<S: Simd>(simd: S, x: &[Self]) -> Self::Vector<S>;
    /// The first `x.len()` (fewer than `lanes`) lanes of `v` stored into `x`.
    fn store_partial<S: Simd>(simd: S, x: &mut [Self], v: Self::Vector<S>);
    /// The whole vectors at the front of `x` and the remaining elements.
    fn vectors<S: Simd>(x: &[Self]) -> (&[Self::Vector<S>], &[Self]);
    /// [`vectors`](Real::vectors) of a mutable slice.
    fn vectors_mut<S: Simd>(x: &mut [Self]) -> (&mut [Self::Vector<S>], &mut [Self]);
    /// This thread's buffer of this type for the transposed panels of
    /// [`gemm_abt`](super::blocked::gemm_abt), reused from call to call (take it, give it
    /// back); empty until first given back, its contents unspecified.
    fn panel_buffer() -> &'static LocalKey<Cell<Aligned<Self>>>;
    /// [`blocked::gemm`](super::blocked::gemm) in this type. As a method of each float type it
    /// is compiled once, in this crate: a generic function is compiled again in every crate
    /// that instantiates generic code reaching it (an engine generic over its `Network`, in a
    /// test), and the blocked kernels, one per instruction set, made each such build minutes
    /// longer.
    fn gemm(
        m: usize,
        n: usize,
        k: usize,
        a: Strided<'_, Self>,
        b: &[Self],
        c: &mut [Self],
        accumulate: bool,
        epilogue: Epilogue<'_, Self>,
    );
    /// [`blocked::gemm_abt`](super::blocked::gemm_abt) in this type, compiled once here like
    /// [`gemm`](Real::gemm).
    fn gemm_abt(m: usize, n: usize, k: usize, a: &[Self], b: &[Self], c: &mut [Self], ldc: usize);
}

/// Whether vectors of type `V` are 512-bit: AVX-512, with 32 vector registers, against the 16 of
/// AVX2 (and the scalar fallback's). A register block sized for 32 spills to the stack on 16, so
/// a kernel sizes its blocks by this, as a constant (`const { wide_vectors::<T::Vector<S>>() }`)
/// so that only the side its instruction set takes is compiled.
pub(crate) const fn wide_vectors<V>() -> bool {
    size_of::<V>() >= 64
}

/// `Real` for a float type, with the names of pulp's vector operations on it.
macro_rules! impl_real {
    ($t:ty, $v:ident, $lanes:ident, $splat:ident, $fma:ident, $add:ident,
     $greater:ident, $select:ident, $max:ident, $rotate:ident, $sum:ident, $split:ident,
     $split_mut:ident, $load_partial:ident, $store_partial:ident) => {
        impl Real for $t {
            const ZERO: $t = 0.0;
            const ONE: $t = 1.0;
            type Vector<S: Simd> = S::$v;
            #[inline(always)]
            fn lanes<S: Simd>() -> usize {
                S::$lanes
            }
            #[inline(always)]
            fn splat<S: Simd>(simd: S, x: $t) -> S::$v {
                simd.$splat(x)
            }
            #[inline(always)]
            fn fma<S: Simd>(simd: S, a: S::$v, b: S::$v, c: S::$v) -> S::$v {
                simd.$fma(a, b, c)
            }
            #[inline(always)]
            fn add_v<S: Simd>(simd: S, a: S::$v, b: S::$v) -> S::$v {
                simd.$add(a, b)
            }
            #[inline(always)]
            fn where_positive<S: Simd>(simd: S, mask: S::$v, a: S::$v) -> S::$v {
                let zero = simd.$splat(0.0);
                simd.$select(simd.$greater(mask, zero), a, zero)
            }
            #[inline(always)]
            fn relu_v<S: Simd>(simd: S, a: S::$v) -> S::$v {
                simd.$max(a, simd.$splat(0.0))
            }
            #[inline(always)]
            fn select_positive<S: Simd>(simd: S, mask: S::$v, a: S::$v, b: S::$v) -> S::$v {
                simd.$select(simd.$greater(mask, simd.$splat(0.0)), a, b)
            }
            #[inline(always)]
            fn rotate_up<S: Simd>(simd: S, v: S::$v, amount: usize) -> S::$v {
                simd.$rotate(v, amount)
            }
            #[inline(always)]
            fn lane_sum<S: Simd>(simd: S, v: S::$v) -> $t {
                simd.$sum(v)
            }
            #[inline(always)]
            fn load_partial<S: Simd>(simd: S, x: &[$t]) -> S::$v {
                simd.$load_partial(x)
            }
            #[inline(always)]
            fn store_partial<S: Simd>(simd: S, x: &mut [$t], v: S::$v) {
                simd.$store_partial(x, v)
            }
            #[inline(always)]
            fn vectors<S: Simd>(x: &[$t]) -> (&[S::$v], &[$t]) {
                S::$split(x)
            }
            #[inline(always)]
            fn vectors_mut<S: Simd>(x: &mut [$t]) -> (&mut [S::$v], &mut [$t]) {
                S::$split_mut(x)
            }
            fn panel_buffer() -> &'static LocalKey<Cell<Aligned<$t>>> {
                thread_local! {
                    static PANEL: Cell<Aligned<$t>> = const { Cell::new(Aligned::new()) };
                }
                &PANEL
            }
            fn gemm(
                m: usize,
                n: usize,
                k: usize,
                a: Strided<'_, $t>,
                b: &[$t],
                c: &mut [$t],
                accumulate: bool,
                epilogue: Epilogue<'_, $t>,
            ) {
                super::blocked::gemm_in(m, n, k, a, b, c, accumulate, epilogue)
            }
            fn gemm_abt(
                m: usize,
                n: usize,
                k: usize,
                a: &[$t],
                b: &[$t],
                c: &mut [$t],
                ldc: usize,
            ) {
                super::blocked::gemm_abt_in(m, n, k, a, b, c, ldc)
            }
            fn from_f64(v: f64) -> $t {
                v as $t
            }
            fn to_f64(self) -> f64 {
                f64::from(self)
            }
            fn mul_add(self, a: $t, b: $t) -> $t {
                <$t>::mul_add(self, a, b)
            }
        }
    };
}

impl_real!(
    f64,
    f64s,
    F64_LANES,
    splat_f64s,
    mul_add_f64s,
    add_f64s,
    greater_than_f64s,
    select_f64s,
    max_f64s,
    rotate_right_f64s,
    reduce_sum_f64s,
    as_simd_f64s,
    as_mut_simd_f64s,
    partial_load_f64s,
    partial_store_f64s
);
impl_real!(
    f32,
    f32s,
    F32_LANES,
    splat_f32s,
    mul_add_f32s,
    add_f32s,
    greater_than_f32s,
    select_f32s,
    max_f32s,
    rotate_right_f32s,
    reduce_sum_f32s,
    as_simd_f32s,
    as_mut_simd_f32s,
    partial_load_f32s,
    partial_store_f32s
);

/// A matrix operand `A` as the caller holds it: row-major, or the transpose of a row-major
/// matrix (which [`blocked::gemm`](super::blocked::gemm) copies block by block before its
/// product, so that its loops read it in order).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Strided<'a, T = f64> {
    /// Element `(i, p)` at `data[i·ld + p]`.
    Rows { data: &'a [T], ld: usize },
    /// Element `(i, p)` at `data[p·ld + i]`: the transpose of a row-major `data`.
    Columns { data: &'a [T], ld: usize },
}

impl<'a, T> Strided<'a, T> {
    /// A row-major matrix with row stride `ld`.
    pub fn rows(data: &'a [T], ld: usize) -> Self {
        Strided::Rows { data, ld }
    }
    /// The transpose of a row-major matrix with row stride `ld`, without the caller transposing
    /// it.
    pub fn transposed(data: &'a [T], ld: usize) -> Self {
        Strided::Columns { data, ld }
    }
    /// Whether element `(m − 1, k − 1)` (and so every element of an `m × k` matrix) lies in
    /// the underlying slice.
    pub fn holds(&self, m: usize, k: usize) -> bool {
        match *self {
            Strided::Rows { data, ld } => data.len() > (m - 1) * ld + (k - 1),
            Strided::Columns { data, ld } => data.len() > (k - 1) * ld + (m - 1),
        }
    }
}

/// `C = A·B` (or `C += A·B` when `accumulate`), with `A` `m × k` (row stride `lda`),
/// `B` `k × n` and `C` `m × n` both contiguous.
pub(crate) fn gemm<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    lda: usize,
    b: &[T],
    c: &mut [T],
    accumulate: bool,
) {
    assert!(lda >= k, "row stride {lda} < k {k}");
    let a = Strided::rows(a, lda);
    super::blocked::gemm(m, n, k, a, b, c, accumulate, Epilogue::Store);
}

/// One dense layer on a batch: `Y = act(W·X + b·1ᵀ)` with `W` `m × k` (contiguous), `X`
/// `k × n` and `Y` `m × n`, and — when `derivs` is given — the activation's derivative at each
/// pre-activation (`m × n`), which the adjoint pass consumes. A forward-only pass leaves
/// `derivs` out and skips that work.
pub(crate) fn affine_act<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    w: &[T],
    bias: &[T],
    x: &[T],
    act: Activation,
    y: &mut [T],
    derivs: Option<&mut [T]>,
) {
    let y = &mut y[..m * n];
    let bias = &bias[..m];
    let w = Strided::rows(w, k);
    // The bias is added after the product (one rounded addition) and ReLU applied as each
    // block is stored; smooth activations take a separate pass.
    let relu = act == Activation::Relu;
    super::blocked::gemm(m, n, k, w, x, y, false, Epilogue::Bias { bias, relu });
    match derivs {
        // ReLU is idempotent and its mask [pre > 0] equals [relu(pre) > 0], so the pass may
        // see the activated values.
        Some(d) => activate_with_derivative(act, y, &mut d[..m * n]),
        None if act.is_smooth() => activate(act, y),
        None => {}
    }
}

pub(crate) use super::blocked::gemm_abt;

/// `dst[c][r] = src[r * lds + c]` for an `rows × cols` block of `src`; `dst` is `cols × rows`.
pub(crate) fn transpose(rows: usize, cols: usize, src: &[f64], lds: usize, dst: &mut [f64]) {
    transpose_convert(rows, cols, src, lds, dst);
}

/// [`transpose`] between element types (rounding to the nearest value of the destination's).
///
/// The shapes the batched layers transpose have one short side (a few features or outputs
/// against a long batch), so those get loops whose interleaved loads or stores vectorise.
pub(crate) fn transpose_convert<S: Real, T: Real>(
    rows: usize,
    cols: usize,
    src: &[S],
    lds: usize,
    dst: &mut [T],
) {
    if rows == 0 || cols == 0 {
        return;
    }
    let dst = &mut dst[..rows * cols];
    match (rows, cols) {
        (1, _) => few_rows::<S, T, 1>(cols, src, lds, dst),
        (2, _) => few_rows::<S, T, 2>(cols, src, lds, dst),
        (_, 1) => few_cols::<S, T, 1>(rows, src, lds, dst),
        (_, 2) => few_cols::<S, T, 2>(rows, src, lds, dst),
        (_, 4) => few_cols::<S, T, 4>(rows, src, lds, dst),
        _ => {
            for r in 0..rows {
                let s = &src[r * lds..r * lds + cols];
                for (c, &v) in s.iter().enumerate() {
                    dst[c * rows + r] = T::from_f64(v.to_f64());
                }
            }
        }
    }
}

/// [`transpose_convert`] of `R` rows: each destination row gathers one column of the `R` source
/// rows.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn few_rows<S: Real, T: Real, const R: usize>(cols: usize, src: &[S], lds: usize, dst: &mut [T]) {
    let convert = |v: S| T::from_f64(v.to_f64());
    let line = |r: usize| &src[r * lds..r * lds + cols];
    let (outs, _) = dst.as_chunks_mut::<R>();
    // Zipped iterators rather than `line[c]`: with indices LLVM kept a bounds-checked scalar
    // tail of a whole vector's worth of columns, which for the 64 columns of a grid run was
    // half the loop.
    match R {
        1 => {
            for (out, &a) in outs.iter_mut().zip(line(0)) {
                out[0] = convert(a);
            }
        }
        2 => {
            for ((out, &a), &b) in outs.iter_mut().zip(line(0)).zip(line(1)) {
                out[0] = convert(a);
                out[1] = convert(b);
            }
        }
        _ => {
            for (r, line) in (0..R).map(|r| (r, line(r))) {
                for (out, &v) in outs.iter_mut().zip(line) {
                    out[r] = convert(v);
                }
            }
        }
    }
}

/// [`transpose_convert`] of `C` columns: each destination row is a stride-`lds` column.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn few_cols<S: Real, T: Real, const C: usize>(rows: usize, src: &[S], lds: usize, dst: &mut [T]) {
    for (c, out) in dst.chunks_exact_mut(rows).enumerate() {
        if lds == C {
            let (lines, _) = src[..rows * C].as_chunks::<C>();
            for (o, line) in out.iter_mut().zip(lines) {
                *o = T::from_f64(line[c].to_f64());
            }
        } else {
            for (o, line) in out.iter_mut().zip(src.chunks(lds)) {
                *o = T::from_f64(line[c].to_f64());
            }
        }
    }
}

/// `dst ← src` rounded to f32 (the parameters of a network whose passes run in f32); compiled
/// per instruction set, since the conversion runs once per batched call.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn round_to_f32(src: &[f64], dst: &mut Vec<f32>) {
    dst.clear();
    dst.extend(src.iter().map(|&s| s as f32));
}

/// `c ← max(c, 0)`, with the same comparison as `Activation::apply`.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn relu<T: Real>(c: &mut [T]) {
    for v in c.iter_mut() {
        *v = if *v > T::ZERO { *v } else { T::ZERO };
    }
}

/// [`relu`] that also writes the derivative mask `[c > 0]` into `d`.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn relu_with_mask<T: Real>(c: &mut [T], d: &mut [T]) {
    for (v, dv) in c.iter_mut().zip(d.iter_mut()) {
        let pos = *v > T::ZERO;
        *v = if pos { *v } else { T::ZERO };
        *dv = if pos { T::ONE } else { T::ZERO };
    }
}

/// A latent-grid layer without a per-pair product (the first) at one context:
/// `y[i][p] ← c[i·stride] + d[i][p]`, then ReLU when `relu`, where `c` is `context` and `d` is
/// `latent` (`m × n_z`).
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn grid_terms<T: Real>(
    (m, n_z): (usize, usize),
    y: &mut [T],
    (context, stride): (&[T], usize),
    latent: &[T],
    relu: bool,
) {
    for i in 0..m {
        let c = context[i * stride];
        let y_i = &mut y[i * n_z..(i + 1) * n_z];
        for (v, &dv) in y_i.iter_mut().zip(&latent[i * n_z..(i + 1) * n_z]) {
            let pre = c + dv;
            *v = if !relu || pre > T::ZERO { pre } else { T::ZERO };
        }
    }
}

/// The activation in place; the smooth ones evaluate the `f64` function and round (exact for
/// `f64`). ReLU is one branch-free, vectorised pass.
pub(crate) fn activate<T: Real>(act: Activation, y: &mut [T]) {
    match act {
        Activation::Identity => {}
        Activation::Relu => relu(y),
        smooth => y
            .iter_mut()
            .for_each(|v| *v = T::from_f64(smooth.apply(v.to_f64()))),
    }
}

/// The activation in place with its derivative in `d` (behind [`Activation::apply_batch`]).
pub(crate) fn activate_with_derivative<T: Real>(act: Activation, y: &mut [T], d: &mut [T]) {
    match act {
        Activation::Identity => d.fill(T::ONE),
        Activation::Relu => relu_with_mask(y, d),
        smooth => {
            for (v, dv) in y.iter_mut().zip(d.iter_mut()) {
                let (value, slope) = smooth.value_and_derivative(v.to_f64());
                (*v, *dv) = (T::from_f64(value), T::from_f64(slope));
            }
        }
    }
}

/// `out[r] += Σ_c z[r][c]` for a `out.len() × n` matrix `z` — the bias gradient. Each row is
/// summed in four vector accumulators (vector `q` into accumulator `q mod 4`), those and their
/// lanes in a fixed order, then the leftover columns in order.
pub(crate) fn add_row_sums<T: Real>(z: &[T], n: usize, out: &mut [T]) {
    struct RowSums<'a, T> {
        z: &'a [T],
        n: usize,
        out: &'a mut [T],
    }
    impl<T: Real> pulp::WithSimd for RowSums<'_, T> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: Simd>(self, simd: S) {
            let RowSums { z, n, out } = self;
            for (row, o) in z.chunks_exact(n).zip(out.iter_mut()) {
                let (vectors, rest) = T::vectors::<S>(row);
                // Four chains, so that the additions' latency overlaps.
                let mut acc = [T::splat(simd, T::ZERO); 4];
                let mut quads = vectors.chunks_exact(4);
                for q in &mut quads {
                    for (a, &v) in acc.iter_mut().zip(q) {
                        *a = T::add_v(simd, *a, v);
                    }
                }
                for (a, &v) in acc.iter_mut().zip(quads.remainder()) {
                    *a = T::add_v(simd, *a, v);
                }
                let pairs = [
                    T::add_v(simd, acc[0], acc[2]),
                    T::add_v(simd, acc[1], acc[3]),
                ];
                let mut s = T::lane_sum(simd, T::add_v(simd, pairs[0], pairs[1]));
                for &v in rest {
                    s += v;
                }
                *o += s;
            }
        }
    }
    if n == 0 {
        return;
    }
    pulp::Arch::new().dispatch(RowSums { z, n, out });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn naive(m: usize, n: usize, k: usize, a: &[f64], lda: usize, b: &[f64]) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    c[i * n + j] += a[i * lda + p] * b[p * n + j];
                }
            }
        }
        c
    }

    fn rand_vec(rng: &mut rand::rngs::ChaCha8Rng, len: usize) -> Vec<f64> {
        (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// `relu_v` against `where_positive(a, a)` bit for bit on every instruction set, at the
    /// values where a `max` could differ: NaNs of both signs, both zeros, infinities and
    /// subnormals.
    #[test]
    fn relu_v_is_where_positive_of_itself() {
        struct Check;
        impl pulp::WithSimd for Check {
            type Output = ();
            fn with_simd<S: Simd>(self, simd: S) {
                fn run<T: Real, S: Simd>(simd: S, specials: &[f64]) {
                    let lanes = T::lanes::<S>();
                    let values: Vec<T> = specials
                        .iter()
                        .cycle()
                        .take(specials.len() * lanes)
                        .map(|&v| T::from_f64(v))
                        .collect();
                    for (i, chunk) in values.chunks_exact(lanes).enumerate() {
                        // A different lane for each value in turn.
                        let chunk: Vec<T> = (0..lanes).map(|l| chunk[(l + i) % lanes]).collect();
                        let v = T::vectors::<S>(&chunk).0[0];
                        let (mut got, mut want) = (vec![T::ZERO; lanes], vec![T::ZERO; lanes]);
                        T::vectors_mut::<S>(&mut got).0[0] = T::relu_v(simd, v);
                        T::vectors_mut::<S>(&mut want).0[0] = T::where_positive(simd, v, v);
                        for ((g, w), x) in got.iter().zip(&want).zip(&chunk) {
                            assert!(
                                g.to_f64().to_bits() == w.to_f64().to_bits(),
                                "relu_v({x:?}) = {g:?}, where_positive gives {w:?}"
                            );
                        }
                    }
                }
                let specials = [
                    f64::NAN,
                    -f64::NAN,
                    0.0,
                    -0.0,
                    1.5,
                    -1.5,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::MIN_POSITIVE / 4.0,
                    -f64::MIN_POSITIVE / 4.0,
                    1e-40,
                    -1e-40,
                ];
                run::<f64, S>(simd, &specials);
                run::<f32, S>(simd, &specials);
            }
        }
        crate::network::blocked::tests::on_every_instruction_set(|| Check);
    }

    /// The fused bias + activation pass gives the generic activation of the pre-activation,
    /// and the forward-only variant the same values as the one that keeps derivatives.
    #[test]
    fn affine_act_matches_the_generic_activation() {
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(6);
        let (m, n, k) = (5, 19, 4);
        let w = rand_vec(&mut rng, m * k);
        let bias = rand_vec(&mut rng, m);
        let x = rand_vec(&mut rng, k * n);
        let mut pre = naive(m, n, k, &w, k, &x);
        for i in 0..m {
            for c in 0..n {
                pre[i * n + c] += bias[i];
            }
        }
        for act in [
            Activation::Identity,
            Activation::Relu,
            Activation::Tanh,
            Activation::Softplus,
            Activation::Sigmoid,
        ] {
            let (mut y, mut d) = (vec![0.0; m * n], vec![0.0; m * n]);
            affine_act(m, n, k, &w, &bias, &x, act, &mut y, Some(&mut d));
            let mut y_only = vec![0.0; m * n];
            affine_act(m, n, k, &w, &bias, &x, act, &mut y_only, None);
            assert_eq!(y, y_only, "{act:?}");
            for i in 0..m * n {
                let (v, dv) = act.value_and_derivative(pre[i]);
                // The pre-activations differ from the naive sum by rounding only (≪ 1e-13).
                assert!(
                    (y[i] - v).abs() < 1e-13 && (d[i] - dv).abs() < 1e-13,
                    "{act:?}"
                );
            }
        }
    }

    #[test]
    fn transpose_and_row_sums() {
        let src = [1.0, 2.0, 3.0, 9.0, 4.0, 5.0, 6.0, 9.0];
        let mut dst = [0.0; 6];
        transpose(2, 3, &src, 4, &mut dst);
        assert_eq!(dst, [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
        let mut sums = [1.0, 1.0];
        add_row_sums(
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0],
            5,
            &mut sums,
        );
        assert_eq!(sums, [16.0, 41.0]);
    }

    /// Every shape path (few rows, few columns, general), with a padded and an exact leading
    /// dimension, agrees with the definition `dst[c·rows + r] = src[r·lds + c]`, converting
    /// to f32 on the way.
    #[test]
    fn transpose_convert_every_shape_path() {
        for (rows, cols) in [
            (1, 5),
            (2, 7),
            (2, 1),
            (3, 1),
            (5, 2),
            (6, 4),
            (3, 3),
            (9, 5),
        ] {
            for pad in [0, 3] {
                let lds = cols + pad;
                let src: Vec<f64> = (0..rows * lds).map(|i| i as f64 * 0.37 - 1.1).collect();
                let mut dst = vec![f32::NAN; rows * cols + 2];
                transpose_convert(rows, cols, &src, lds, &mut dst);
                for r in 0..rows {
                    for c in 0..cols {
                        assert_eq!(dst[c * rows + r], src[r * lds + c] as f32, "{rows}×{cols}");
                    }
                }
                // Nothing beyond the transposed block is written.
                assert!(dst[rows * cols..].iter().all(|v| v.is_nan()));
            }
        }
    }
}
