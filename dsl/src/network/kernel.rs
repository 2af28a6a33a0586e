//! Small dense matrix kernels for the batched layers, in safe Rust.
//!
//! The workspace forbids `unsafe`, so `matrixmultiply::dgemm` (an `unsafe fn`) cannot be called
//! and no runtime CPU-feature dispatch is possible: these kernels are written so that LLVM
//! vectorises them for the baseline target (SSE2 on x86-64) — fixed-size register tiles of
//! independent accumulators, contiguous inner loops and bounds checks hoisted out of them.
//!
//! All matrices are row-major. Batched activations are stored *feature-major* (`features × n`,
//! one row per feature, one column per sample/node/edge) so that the long batch dimension is the
//! contiguous, vectorised one.

use std::cell::Cell;

// Tile shapes were chosen by timing the networks' products (n = 160 … 640 columns) on the
// development machine under SSE2 codegen. `A` is packed first, each element stored twice
// (`[a, a]`), so that the tile loop broadcasts it with one aligned load instead of a
// load-and-shuffle; 4 × 4 tiles then keep their 8 accumulators, the `B` row and the broadcasts in
// the 16 XMM registers (≈ 7 GMAC/s on 64 × 64 × 640, against ≈ 6 unpacked).

/// Rows of the register tile of [`gemm`].
const MR: usize = 4;
/// Columns of the register tile of [`gemm`].
const NR: usize = 4;

thread_local! {
    /// Packing buffer of [`gemm`], reused between calls.
    static PACK: Cell<Vec<[f64; 2]>> = const { Cell::new(Vec::new()) };
}

/// `C = A·B` (or `C += A·B` when `accumulate`), with `A` `m × k` (row stride `lda`),
/// `B` `k × n` and `C` `m × n` both contiguous.
pub(crate) fn gemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f64],
    lda: usize,
    b: &[f64],
    c: &mut [f64],
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let b = &b[..k * n];
    let c = &mut c[..m * n];
    if k == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return;
    }
    let mut pack = PACK.take();
    let mut i = 0;
    while i < m {
        let mr = (m - i).min(MR);
        let c_rows = &mut c[i * n..(i + mr) * n];
        match mr {
            4 => row_block::<4>(n, k, a, lda, i, b, c_rows, accumulate, &mut pack),
            3 => row_block::<3>(n, k, a, lda, i, b, c_rows, accumulate, &mut pack),
            2 => row_block::<2>(n, k, a, lda, i, b, c_rows, accumulate, &mut pack),
            _ => row_block::<1>(n, k, a, lda, i, b, c_rows, accumulate, &mut pack),
        }
        i += mr;
    }
    PACK.set(pack);
}

/// Rows `i..i + R` of `C`: packs them of `A` (`pack[p·R + r] = [a, a]`) and runs the tiles.
#[inline(always)]
fn row_block<const R: usize>(
    n: usize,
    k: usize,
    a: &[f64],
    lda: usize,
    i: usize,
    b: &[f64],
    c_rows: &mut [f64],
    accumulate: bool,
    pack: &mut Vec<[f64; 2]>,
) {
    let a_rows: [&[f64]; R] = std::array::from_fn(|r| &a[(i + r) * lda..(i + r) * lda + k]);
    pack.clear();
    for p in 0..k {
        for row in &a_rows {
            pack.push([row[p]; 2]);
        }
    }
    let mut j = 0;
    while j + NR <= n {
        tile::<R, NR>(n, k, pack, b, j, c_rows, accumulate);
        j += NR;
    }
    if j + 2 <= n {
        tile::<R, 2>(n, k, pack, b, j, c_rows, accumulate);
        j += 2;
    }
    if j < n {
        tile::<R, 1>(n, k, pack, b, j, c_rows, accumulate);
    }
}

#[inline(always)]
fn tile<const R: usize, const C: usize>(
    n: usize,
    k: usize,
    pack: &[[f64; 2]],
    b: &[f64],
    j: usize,
    c_rows: &mut [f64],
    accumulate: bool,
) {
    let mut acc = [[0.0f64; C]; R];
    let pack = &pack[..k * R];
    for (ap, b_row) in pack.chunks_exact(R).zip(b[j..].chunks(n)) {
        let b_row: &[f64; C] = b_row[..C].try_into().expect("tile width");
        for r in 0..R {
            let a2 = ap[r];
            for l in 0..C {
                acc[r][l] += a2[l % 2] * b_row[l];
            }
        }
    }
    for r in 0..R {
        let c_row = &mut c_rows[r * n + j..r * n + j + C];
        if accumulate {
            for l in 0..C {
                c_row[l] += acc[r][l];
            }
        } else {
            c_row.copy_from_slice(&acc[r]);
        }
    }
}

/// Lanes of the vectorised reduction of [`gemm_abt`]: 4 SSE2 accumulators per dot product.
/// (Tiles of several rows of `A` or `B` timed slower: LLVM's SLP vectoriser then pairs
/// accumulators across rows, which costs a shuffle per product, instead of along `k`.)
const TL: usize = 8;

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
    for i in 0..m {
        let a_row = &a[i * k..(i + 1) * k];
        let c_row = &mut c[i * ldc..i * ldc + n];
        for (j, cv) in c_row.iter_mut().enumerate() {
            *cv += dot(a_row, &b[j * k..(j + 1) * k]);
        }
    }
}

/// `Σ a_p b_p` with [`TL`] independent partial sums.
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; TL];
    let mut ca = a.chunks_exact(TL);
    let mut cb = b.chunks_exact(TL);
    for (x, y) in (&mut ca).zip(&mut cb) {
        let x: &[f64; TL] = x.try_into().expect("lane width");
        let y: &[f64; TL] = y.try_into().expect("lane width");
        for l in 0..TL {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]));
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        s += x * y;
    }
    s
}

/// `dst[c][r] = src[r * lds + c]` for an `rows × cols` block of `src`; `dst` is `cols × rows`.
pub(crate) fn transpose(rows: usize, cols: usize, src: &[f64], lds: usize, dst: &mut [f64]) {
    for r in 0..rows {
        let s = &src[r * lds..r * lds + cols];
        for (c, &v) in s.iter().enumerate() {
            dst[c * rows + r] = v;
        }
    }
}

/// Sets every row of the `bias.len() × n` matrix `c` to its bias entry.
pub(crate) fn fill_rows(bias: &[f64], n: usize, c: &mut [f64]) {
    if n == 0 {
        return;
    }
    for (row, &b) in c.chunks_exact_mut(n).zip(bias) {
        row.fill(b);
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
            let a = rand_vec(&mut rng, m * lda);
            let b = rand_vec(&mut rng, k * n);
            let want = naive(m, n, k, &a, lda, &b);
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
