//! Small dense matrix kernels for the batched layers.
//!
//! The products go to `matrixmultiply` (runtime AVX2/FMA/AVX-512 dispatch) through two audited
//! unsafe calls (its `dgemm` and `sgemm`); the elementwise passes are safe Rust that LLVM
//! vectorises, compiled once per instruction set by [`multiversion`] and picked at run time.
//!
//! Everything is generic over [`Real`]: `f64` for every pass with gradients, and `f32` for
//! forward passes of networks that opt into it (see
//! [`Precision`](super::Precision)), which halves the work per multiply–add.
//!
//! All matrices are row-major. Batched activations are stored *feature-major* (`features × n`,
//! one row per feature, one column per sample/node/edge) so that the long batch dimension is the
//! contiguous, vectorised one.

use super::activation::Activation;
use multiversion::multiversion;
use std::fmt::Debug;
use std::ops::{Add, AddAssign};

/// A floating-point type the batched kernels run in (`f64` or `f32`).
pub(crate) trait Real:
    Copy + Default + Debug + PartialOrd + Add<Output = Self> + AddAssign + Send + Sync + 'static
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
    /// `C ← A·B + β·C` with β = 1 when `accumulate`, else 0, on matrixmultiply's kernels.
    fn packed_gemm(
        dims: (usize, usize, usize),
        a: (&[Self], isize, isize),
        b: (&[Self], isize, isize),
        accumulate: bool,
        c: (&mut [Self], isize, isize),
    );
}

/// Checks that every element a `C ← A·B + β·C` of these shapes and strides reads or writes lies
/// inside its slice, with overflow-checked index arithmetic.
fn check_operands<T>(
    (m, k, n): (usize, usize, usize),
    (a, rsa, csa): (&[T], isize, isize),
    (b, rsb, csb): (&[T], isize, isize),
    (c, rsc, csc): (&[T], isize, isize),
) {
    // The largest index a rows × cols operand touches, plus one.
    let extent = |rows: usize, cols: usize, rs: isize, cs: isize| -> usize {
        let far = |count: usize, stride: isize| {
            (count - 1)
                .checked_mul(usize::try_from(stride).expect("positive stride"))
                .expect("operand extent overflows")
        };
        far(rows, rs)
            .checked_add(far(cols, cs))
            .and_then(|e| e.checked_add(1))
            .expect("operand extent overflows")
    };
    assert!(m > 0 && k > 0 && n > 0);
    assert!([rsa, csa, rsb, csb, rsc, csc].iter().all(|&s| s >= 1));
    assert!(a.len() >= extent(m, k, rsa, csa), "A too short");
    assert!(b.len() >= extent(k, n, rsb, csb), "B too short");
    assert!(c.len() >= extent(m, n, rsc, csc), "C too short");
}

/// `Real` for a float type whose packed product is `matrixmultiply::$gemm`.
macro_rules! impl_real {
    ($t:ty, $gemm:ident) => {
        impl Real for $t {
            const ZERO: $t = 0.0;
            const ONE: $t = 1.0;
            fn from_f64(v: f64) -> $t {
                v as $t
            }
            fn to_f64(self) -> f64 {
                f64::from(self)
            }
            fn mul_add(self, a: $t, b: $t) -> $t {
                <$t>::mul_add(self, a, b)
            }
            /// One of the workspace's two unsafe calls (`dgemm` and `sgemm`, written once here).
            #[allow(unsafe_code)]
            fn packed_gemm(
                (m, k, n): (usize, usize, usize),
                (a, rsa, csa): (&[$t], isize, isize),
                (b, rsb, csb): (&[$t], isize, isize),
                accumulate: bool,
                (c, rsc, csc): (&mut [$t], isize, isize),
            ) {
                check_operands((m, k, n), (a, rsa, csa), (b, rsb, csb), (c, rsc, csc));
                // SAFETY: `check_operands` bounds every element matrixmultiply reads (A: m × k,
                // B: k × n) or writes (C: m × n) by the lengths of the borrowed slices; C is
                // borrowed mutably, so it aliases neither A nor B.
                unsafe {
                    matrixmultiply::$gemm(
                        m,
                        k,
                        n,
                        1.0,
                        a.as_ptr(),
                        rsa,
                        csa,
                        b.as_ptr(),
                        rsb,
                        csb,
                        if accumulate { 1.0 } else { 0.0 },
                        c.as_mut_ptr(),
                        rsc,
                        csc,
                    );
                }
            }
        }
    };
}

impl_real!(f64, dgemm);
impl_real!(f32, sgemm);

/// A matrix operand read through (row, column) strides: element `(i, p)` is `data[i·rs + p·cs]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Strided<'a, T = f64> {
    data: &'a [T],
    rs: usize,
    cs: usize,
}

impl<'a, T> Strided<'a, T> {
    /// A row-major matrix with row stride `ld`.
    pub fn rows(data: &'a [T], ld: usize) -> Self {
        Strided {
            data,
            rs: ld,
            cs: 1,
        }
    }
    /// The transpose of a row-major matrix with row stride `ld`, read in place.
    pub fn transposed(data: &'a [T], ld: usize) -> Self {
        Strided {
            data,
            rs: 1,
            cs: ld,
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
    gemm_strided(m, n, k, Strided::rows(a, lda), b, c, accumulate);
}

/// `C = A·B` (or `C += A·B` when `accumulate`) for a strided `A` (`m × k`) — e.g. the transpose
/// of a weight matrix in the adjoint `dX = Wᵀ·dZ`, which the packing GEMM reads in place.
///
/// Runs on `matrixmultiply`'s packed kernels, which select AVX2/FMA (or AVX-512 where
/// available) at run time.
pub(crate) fn gemm_strided<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'_, T>,
    b: &[T],
    c: &mut [T],
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let c = &mut c[..m * n];
    if k == 0 {
        if !accumulate {
            c.fill(T::ZERO);
        }
        return;
    }
    let b = &b[..k * n];
    let stride = |s: usize| isize::try_from(s).expect("stride fits isize");
    T::packed_gemm(
        (m, k, n),
        (a.data, stride(a.rs), stride(a.cs)),
        (b, stride(n), 1),
        accumulate,
        (c, stride(n), 1),
    );
}

/// Columns of C one register block of [`gemm_few_rows`] produces: four 512-bit vectors of `f32`
/// per row, so that two rows give eight independent multiply–add chains (enough to hide the
/// FMA latency on both ports).
const FEW_ROWS_LANES: usize = 64;

/// `C = A·B` for an `A` of at most four rows (`m × k`, row stride `lda`), `B` `k × n` and `C`
/// `m × n` contiguous — e.g. an output layer of two units, for which a packed kernel's 16-row
/// tiles would be mostly padding. Each block of 16 columns of `C` is accumulated in registers
/// over the whole of `k`, in order `p = 0, 1, …` with fused multiply–adds; the last partial
/// block likewise.
pub(crate) fn gemm_few_rows<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    lda: usize,
    b: &[T],
    c: &mut [T],
) {
    assert!(
        m <= 4 && lda >= k,
        "gemm_few_rows: {m} rows, row stride {lda} < k {k}"
    );
    if m == 0 || n == 0 {
        return;
    }
    let (a, b, c) = (&a[..(m - 1) * lda + k], &b[..k * n], &mut c[..m * n]);
    match m {
        1 => few_rows::<T, 1>(n, k, a, lda, b, c),
        2 => few_rows::<T, 2>(n, k, a, lda, b, c),
        3 => few_rows::<T, 3>(n, k, a, lda, b, c),
        _ => few_rows::<T, 4>(n, k, a, lda, b, c),
    }
}

#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn few_rows<T: Real, const M: usize>(
    n: usize,
    k: usize,
    a: &[T],
    lda: usize,
    b: &[T],
    c: &mut [T],
) {
    const L: usize = FEW_ROWS_LANES;
    let mut c0 = 0;
    while c0 + L <= n {
        let mut acc = [[T::ZERO; L]; M];
        for p in 0..k {
            let row: &[T; L] = b[p * n + c0..p * n + c0 + L]
                .try_into()
                .expect("block of L columns");
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let w = a[i * lda + p];
                for (v, &x) in acc_i.iter_mut().zip(row) {
                    *v = w.mul_add(x, *v);
                }
            }
        }
        for (i, acc_i) in acc.iter().enumerate() {
            c[i * n + c0..i * n + c0 + L].copy_from_slice(acc_i);
        }
        c0 += L;
    }
    let rest = n - c0;
    if rest > 0 {
        let mut acc = [[T::ZERO; L]; M];
        for p in 0..k {
            let row = &b[p * n + c0..p * n + n];
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let w = a[i * lda + p];
                for (v, &x) in acc_i.iter_mut().zip(row) {
                    *v = w.mul_add(x, *v);
                }
            }
        }
        for (i, acc_i) in acc.iter().enumerate() {
            c[i * n + c0..i * n + n].copy_from_slice(&acc_i[..rest]);
        }
    }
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
    gemm(m, n, k, w, k, x, y, false);
    // The bias is added after the product, in the same pass as the activation: one rounded
    // addition, exactly as when the product is accumulated onto bias-filled rows.
    match (act, derivs) {
        (Activation::Relu, Some(d)) => bias_relu_with_mask(&bias[..m], n, y, &mut d[..m * n]),
        (Activation::Relu, None) => bias_relu(&bias[..m], n, y),
        (act, derivs) => {
            add_to_rows(&bias[..m], n, y);
            match derivs {
                Some(d) => activate_with_derivative(act, y, &mut d[..m * n]),
                None => activate(act, y),
            }
        }
    }
}

/// `C += A·Bᵀ` with `A` `m × k`, `B` `n × k` (both contiguous) and `C` `m × n` with row stride
/// `ldc` — the weight-gradient product `dW += dZ·Xᵀ`, reducing over the batch.
pub(crate) fn gemm_abt(
    m: usize,
    n: usize,
    k: usize,
    a: &[f64],
    b: &[f64],
    c: &mut [f64],
    ldc: usize,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(ldc >= n, "row stride {ldc} < n {n}");
    let a = &a[..m * k];
    let b = &b[..n * k];
    let c = &mut c[..(m - 1) * ldc + n];
    let stride = |s: usize| isize::try_from(s).expect("stride fits isize");
    // Bᵀ is B read with row stride 1 and column stride k.
    f64::packed_gemm(
        (m, k, n),
        (a, stride(k), 1),
        (b, 1, stride(k)),
        true,
        (c, stride(ldc), 1),
    );
}

/// `dst[c][r] = src[r * lds + c]` for an `rows × cols` block of `src`; `dst` is `cols × rows`.
pub(crate) fn transpose(rows: usize, cols: usize, src: &[f64], lds: usize, dst: &mut [f64]) {
    transpose_convert(rows, cols, src, lds, dst);
}

/// [`transpose`] between element types (rounding to the nearest value of the destination's).
pub(crate) fn transpose_convert<S: Real, T: Real>(
    rows: usize,
    cols: usize,
    src: &[S],
    lds: usize,
    dst: &mut [T],
) {
    for r in 0..rows {
        let s = &src[r * lds..r * lds + cols];
        for (c, &v) in s.iter().enumerate() {
            dst[c * rows + r] = T::from_f64(v.to_f64());
        }
    }
}

/// Adds each row's bias entry to the `bias.len() × n` matrix `c`.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn add_to_rows<T: Real>(bias: &[T], n: usize, c: &mut [T]) {
    if n == 0 {
        return;
    }
    for (row, &b) in c.chunks_exact_mut(n).zip(bias) {
        row.iter_mut().for_each(|v| *v += b);
    }
}

/// `c ← max(c + b, 0)` row by row, with the same comparison as `Activation::apply`.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn bias_relu<T: Real>(bias: &[T], n: usize, c: &mut [T]) {
    if n == 0 {
        return;
    }
    for (row, &b) in c.chunks_exact_mut(n).zip(bias) {
        for v in row.iter_mut() {
            let pre = *v + b;
            *v = if pre > T::ZERO { pre } else { T::ZERO };
        }
    }
}

/// [`bias_relu`] that also writes the derivative mask `[c + b > 0]` into `d`.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn bias_relu_with_mask<T: Real>(bias: &[T], n: usize, c: &mut [T], d: &mut [T]) {
    if n == 0 {
        return;
    }
    for ((row, drow), &b) in c.chunks_exact_mut(n).zip(d.chunks_exact_mut(n)).zip(bias) {
        for (v, dv) in row.iter_mut().zip(drow.iter_mut()) {
            let pre = *v + b;
            let pos = pre > T::ZERO;
            *v = if pos { pre } else { T::ZERO };
            *dv = if pos { T::ONE } else { T::ZERO };
        }
    }
}

/// Adds a latent-grid layer's context and latent terms to its per-pair product `y`
/// (`m × n_t·n_z`, column `t·n_z + p`), then applies ReLU when `relu`:
/// `y[i][t·n_z + p] ← y[i][t·n_z + p] + (c[i][t] + d_t[i][p])`, where `c` is `m × n_t` and
/// `d_t` is block `latent_of[t]` (`m × n_z`) of `latent_terms`.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn add_grid_terms<T: Real>(
    (m, n_t, n_z): (usize, usize, usize),
    y: &mut [T],
    context_terms: &[T],
    latent_terms: &[T],
    latent_of: &[usize],
    relu: bool,
) {
    let n = n_t * n_z;
    for i in 0..m {
        let y_i = &mut y[i * n..(i + 1) * n];
        for ((t, y_it), &b) in y_i.chunks_exact_mut(n_z).enumerate().zip(latent_of) {
            let c = context_terms[i * n_t + t];
            let d = &latent_terms[(b * m + i) * n_z..(b * m + i + 1) * n_z];
            if relu {
                for (v, &dv) in y_it.iter_mut().zip(d) {
                    let pre = *v + (c + dv);
                    *v = if pre > T::ZERO { pre } else { T::ZERO };
                }
            } else {
                for (v, &dv) in y_it.iter_mut().zip(d) {
                    *v += c + dv;
                }
            }
        }
    }
}

/// The activation in place; the smooth ones evaluate the `f64` function and round (exact for
/// `f64`). ReLU is one branch-free, vectorised pass.
pub(crate) fn activate<T: Real>(act: Activation, y: &mut [T]) {
    match act {
        Activation::Identity => {}
        Activation::Relu => bias_relu(&[T::ZERO], y.len(), y),
        smooth => y
            .iter_mut()
            .for_each(|v| *v = T::from_f64(smooth.apply(v.to_f64()))),
    }
}

/// The activation in place with its derivative in `d` (behind [`Activation::apply_batch`]).
pub(crate) fn activate_with_derivative<T: Real>(act: Activation, y: &mut [T], d: &mut [T]) {
    match act {
        Activation::Identity => d.fill(T::ONE),
        Activation::Relu => bias_relu_with_mask(&[T::ZERO], y.len(), y, d),
        smooth => {
            for (v, dv) in y.iter_mut().zip(d.iter_mut()) {
                let (value, slope) = smooth.value_and_derivative(v.to_f64());
                (*v, *dv) = (T::from_f64(value), T::from_f64(slope));
            }
        }
    }
}

/// `out[r] += Σ_c z[r][c]` for a `out.len() × n` matrix `z` — the bias gradient.
pub(crate) fn add_row_sums(z: &[f64], n: usize, out: &mut [f64]) {
    if n == 0 {
        return;
    }
    for (row, o) in z.chunks_exact(n).zip(out.iter_mut()) {
        let mut acc = [0.0f64; 4];
        let mut chunks = row.chunks_exact(4);
        for ch in &mut chunks {
            for l in 0..4 {
                acc[l] += ch[l];
            }
        }
        let mut s = (acc[0] + acc[2]) + (acc[1] + acc[3]);
        for &v in chunks.remainder() {
            s += v;
        }
        *o += s;
    }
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

    /// A random `m × k` A (row stride `lda`), a random `k × n` B, and their naive product.
    fn random_product(
        rng: &mut rand::rngs::ChaCha8Rng,
        (m, n, k): (usize, usize, usize),
        lda: usize,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let a = rand_vec(rng, m * lda);
        let b = rand_vec(rng, k * n);
        let want = naive(m, n, k, &a, lda, &b);
        (a, b, want)
    }

    #[test]
    fn gemm_matches_naive_on_ragged_shapes() {
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(1);
        for &(m, n, k) in &[
            (1, 1, 1),
            (5, 13, 3),
            (4, 8, 7),
            (7, 21, 18),
            (3, 2, 0),
            (9, 4, 5),
            (6, 7, 5),
            (2, 6, 3),
        ] {
            let lda = k + 2;
            let (a, b, want) = random_product(&mut rng, (m, n, k), lda);
            let mut c = rand_vec(&mut rng, m * n);
            let c0 = c.clone();
            gemm(m, n, k, &a, lda, &b, &mut c, true);
            for i in 0..m * n {
                // Sums of ≤ 18 products of numbers in [-1, 1]: rounding error ≪ 1e-13.
                assert!((c[i] - c0[i] - want[i]).abs() < 1e-13);
            }
            gemm(m, n, k, &a, lda, &b, &mut c, false);
            for i in 0..m * n {
                assert!((c[i] - want[i]).abs() < 1e-13);
            }
        }
    }

    #[test]
    fn few_rows_matches_naive_in_both_precisions() {
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(3);
        for &(m, n, k) in &[
            (1, 1, 1),
            (2, 64, 66),
            (2, 1344, 64),
            (3, 70, 5),
            (4, 129, 17),
        ] {
            let lda = k + 3;
            let (a, b, want) = random_product(&mut rng, (m, n, k), lda);
            let mut c = vec![f64::NAN; m * n];
            gemm_few_rows(m, n, k, &a, lda, &b, &mut c);
            for i in 0..m * n {
                // ≤ 66 products of numbers in [-1, 1]: rounding differences ≪ 1e-12.
                assert!((c[i] - want[i]).abs() < 1e-12, "{m}×{n}×{k} at {i}");
            }
            let a32: Vec<f32> = a.iter().map(|&v| v as f32).collect();
            let b32: Vec<f32> = b.iter().map(|&v| v as f32).collect();
            let mut c32 = vec![f32::NAN; m * n];
            gemm_few_rows(m, n, k, &a32, lda, &b32, &mut c32);
            for i in 0..m * n {
                // f32 inputs and sums: 66 terms × 6e-8 relative rounding each < 1e-5.
                assert!(
                    (f64::from(c32[i]) - want[i]).abs() < 1e-5,
                    "f32 {m}×{n}×{k} at {i}"
                );
            }
        }
    }

    #[test]
    fn gemm_abt_matches_naive() {
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(2);
        for &(m, n, k) in &[(1, 1, 1), (5, 3, 13), (4, 2, 8), (7, 5, 161)] {
            let ldc = n + 1;
            let a = rand_vec(&mut rng, m * k);
            let b = rand_vec(&mut rng, n * k);
            let mut c = rand_vec(&mut rng, m * ldc);
            let c0 = c.clone();
            gemm_abt(m, n, k, &a, &b, &mut c, ldc);
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = (0..k).map(|p| a[i * k + p] * b[j * k + p]).sum();
                    // ≤ 161 terms of magnitude ≤ 1: differences in summation order ≪ 1e-12.
                    assert!((c[i * ldc + j] - c0[i * ldc + j] - want).abs() < 1e-12);
                }
                // The padding column is untouched.
                assert_eq!(c[i * ldc + n], c0[i * ldc + n]);
            }
        }
    }

    #[test]
    fn transposed_operand_is_read_in_place() {
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(5);
        for &(m, n, k) in &[(1, 1, 1), (18, 160, 64), (3, 7, 5), (66, 9, 2)] {
            // W is k × m row-major; the product uses Wᵀ (m × k) without copying it.
            let w = rand_vec(&mut rng, k * m);
            let b = rand_vec(&mut rng, k * n);
            let mut wt = vec![0.0; m * k];
            transpose(k, m, &w, m, &mut wt);
            let want = naive(m, n, k, &wt, k, &b);
            let mut c = vec![f64::NAN; m * n];
            gemm_strided(m, n, k, Strided::transposed(&w, m), &b, &mut c, false);
            for i in 0..m * n {
                // ≤ 64 products of numbers in [-1, 1]: rounding differences ≪ 1e-12.
                assert!((c[i] - want[i]).abs() < 1e-12, "{m}×{n}×{k} at {i}");
            }
        }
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
}
