//! The second layer of a latent-grid pass with the first layer's settled ReLUs folded away.
//!
//! At one context and over a chunk of latents `z_p`, row `j` of the first layer's
//! pre-activation is `c_j + (V₀ z_p)_j`: a context term plus a latent term. Where it is
//! non-positive for every latent of the chunk, the ReLU output is exactly zero and column `j`
//! of the second layer's weights adds nothing. Where it is positive for every latent, the ReLU
//! is the identity, so that column adds `W_j (c_j + V₀ⱼ z_p)`, affine in `z_p`: its constant
//! joins the second layer's bias and its slope joins the second layer's own latent weights `V₁`.
//! Only the rows whose sign changes within the chunk need a product per pair, so the second
//! layer's inner dimension shrinks from the first layer's width to
//! `latent dimension + rows that change sign`:
//!
//! ```text
//! W·h₀ + V₁z + c₁ = W_mixed·h₀_mixed + (V₁ + W_on·V₀_on)·z + (c₁ + W_on·c₀_on)
//! ```
//!
//! A chunk of nearby latents (an SMC cloud in locality order) leaves most rows settled. The
//! comparisons round monotonically, so a row classed as settled is settled in `T` as well: the
//! result differs from the dense product only by the rounding of the regrouped sums.

use super::aligned::Aligned;
use super::kernel::{Real, wide_vectors};
use multiversion::multiversion;
use std::iter::Zip;
use std::slice::ChunksExact;

/// The first two layers' weights, row-major with their input widths as strides.
pub(crate) struct TwoLayers<'a, T> {
    /// The first layer's weights, `m₀ × first_stride`.
    pub first: &'a [T],
    pub first_stride: usize,
    /// The column of the first layer's latent block.
    pub first_latent_col: usize,
    /// The second layer's weights, `m₁ × second_stride`; its first `m₀` columns read the first
    /// layer.
    pub second: &'a [T],
    pub second_stride: usize,
    /// The column of the second layer's re-injected latent block, if it reads latents.
    pub second_latent_col: Option<usize>,
    /// `m₀` and `m₁`.
    pub widths: (usize, usize),
}

/// Whether a block of the grid pass has been registered in this run of latents.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
enum BlockState {
    #[default]
    Unregistered,
    /// A latent term is NaN: the dense product then keeps ReLU's treatment of it.
    Dense,
    Ready,
}

/// One block of varying slots: the latent weights of both layers, summed over the slots once
/// per pass, and the first layer's row ranges over the run. The buffers outlive a pass, so
/// that registering a block allocates nothing.
#[derive(Debug, Default)]
struct BlockWeights<T> {
    state: BlockState,
    /// Whether `first` and `second` hold this pass's sums.
    summed: bool,
    /// `V₀`, row-major `m₀ × d`.
    first: Vec<T>,
    /// `V₁` by columns, `d × m₁` (zero where the second layer reads no latents).
    second: Vec<T>,
    /// Each first-layer row's least and greatest latent term over the run.
    range: Vec<(T, T)>,
}

/// The buffers and the per-context product of the folded second layer.
#[derive(Debug, Default)]
pub(crate) struct FoldedSecondLayer<T> {
    /// The second layer's weights on the first layer by columns, `m₀ × m₁`.
    columns: Vec<T>,
    /// Per block of the grid pass, its weights once registered.
    blocks: Vec<BlockWeights<T>>,
    /// The folded weights by columns, `k × m₁`: `d` latent columns, then the mixed rows'.
    weights: Aligned<T>,
    /// The folded bias, `m₁`.
    bias: Vec<T>,
    /// The folded inputs, `k × stride`: the latents, then the mixed rows' ReLU outputs; the
    /// columns from `n_z` on stay zero.
    inputs: Aligned<T>,
    mixed: Vec<usize>,
    on: Vec<usize>,
    /// The first layer's width.
    m0: usize,
    d: usize,
    n_z: usize,
    stride: usize,
}

impl<T: Real> FoldedSecondLayer<T> {
    /// Starts a grid pass: the second layer's weights on the first, by columns.
    pub fn start(&mut self, layers: &TwoLayers<'_, T>) {
        let (m0, m1) = layers.widths;
        self.m0 = m0;
        // Every element is written by the transpose.
        self.columns.resize(m0 * m1, T::ZERO);
        transpose_rows(
            layers.second,
            layers.second_stride,
            (m1, m0),
            &mut self.columns,
        );
        self.blocks.iter_mut().for_each(|b| b.summed = false);
    }

    /// Starts a run of the pass's latents: `d × n_z` (feature-major), whose folded inputs'
    /// rows are `stride ≥ n_z` apart. Every block is registered afresh.
    pub fn start_run(&mut self, latents: &[T], (d, n_z, stride): (usize, usize, usize)) {
        self.blocks
            .iter_mut()
            .for_each(|b| b.state = BlockState::Unregistered);
        // The latent rows are written here and the mixed rows' first `n_z` columns by `plan`;
        // only the padding past them must read zero.
        self.inputs.resize_for_overwrite((d + self.m0) * stride);
        for row in self.inputs.chunks_exact_mut(stride) {
            row[n_z..].fill(T::ZERO);
        }
        for (row, latent) in self
            .inputs
            .chunks_exact_mut(stride)
            .zip(latents.chunks_exact(n_z))
        {
            row[..n_z].copy_from_slice(latent);
        }
        (self.d, self.n_z, self.stride) = (d, n_z, stride);
    }

    /// Registers, once per run, the block of the grid pass whose contexts vary `slots`, with
    /// its first-layer latent terms over the run `latent_terms` (`m₀ × n_z`).
    pub fn register_block(
        &mut self,
        layers: &TwoLayers<'_, T>,
        block: usize,
        slots: &[usize],
        latent_terms: &[T],
    ) {
        if self.blocks.len() <= block {
            self.blocks.resize_with(block + 1, BlockWeights::default);
        }
        let ((m0, m1), d, n_z) = (layers.widths, self.d, self.n_z);
        let weights = &mut self.blocks[block];
        if weights.state != BlockState::Unregistered {
            return;
        }
        weights.range.clear();
        if !row_ranges(&latent_terms[..m0 * n_z], n_z, &mut weights.range) {
            weights.state = BlockState::Dense;
            return;
        }
        weights.state = BlockState::Ready;
        if weights.summed {
            return;
        }
        weights.summed = true;
        weights.first.clear();
        weights.first.resize(m0 * d, T::ZERO);
        weights.second.clear();
        weights.second.resize(d * m1, T::ZERO);
        for &slot in slots {
            for (j, v) in weights.first.chunks_exact_mut(d).enumerate() {
                let w =
                    &layers.first[j * layers.first_stride + layers.first_latent_col + slot * d..];
                v.iter_mut().zip(w).for_each(|(v, &w)| *v += w);
            }
            if let Some(col) = layers.second_latent_col {
                for (c, v) in weights.second.chunks_exact_mut(m1).enumerate() {
                    for (i, v) in v.iter_mut().enumerate() {
                        *v += layers.second[i * layers.second_stride + col + slot * d + c];
                    }
                }
            }
        }
    }

    /// Classifies the first layer's rows at one context and, when folding shrinks the
    /// product, fills the folded weights, bias and inputs and returns the inner dimension
    /// `k`; `None` when the dense product is no longer. `context` (`m₀`) and
    /// `second_context` (`m₁`) are the two layers' context terms (bias included),
    /// `latent_terms` the block's first-layer latent terms (`m₀ × n_z`).
    pub fn plan(
        &mut self,
        layers: &TwoLayers<'_, T>,
        block: usize,
        (context, second_context): (&[T], &[T]),
        latent_terms: &[T],
    ) -> Option<usize> {
        let ((m0, m1), d, n_z) = (layers.widths, self.d, self.n_z);
        let weights = self
            .blocks
            .get(block)
            .filter(|b| b.state == BlockState::Ready)?;
        // Branch-free: which class a row falls in is as good as random. The lists keep their
        // length (every slot written before it is counted), so that no call refills them.
        if self.mixed.len() < m0 {
            self.mixed.resize(m0, 0);
            self.on.resize(m0, 0);
        }
        let (mut n_mixed, mut n_on) = (0, 0);
        // Local slices: through `self` every store to a list would reload both lists' pointers.
        let (mixed, on) = (&mut self.mixed[..m0], &mut self.on[..m0]);
        for ((j, &(lo, hi)), &c) in weights.range.iter().enumerate().zip(context) {
            // Zero for the whole chunk where the greatest pre-activation is not positive
            // (NaN included, as ReLU treats it).
            let (some, all) = (c + hi > T::ZERO, c + lo > T::ZERO);
            mixed[n_mixed] = j;
            on[n_on] = j;
            n_mixed += usize::from(some && !all);
            n_on += usize::from(some && all);
        }
        let (on, mixed) = (&self.on[..n_on], &self.mixed[..n_mixed]);
        let k = d + mixed.len();
        if k >= m0 {
            return None;
        }
        // Every element is written below.
        self.weights.resize_for_overwrite(k * m1);
        self.bias.resize(m1, T::ZERO);
        copy_run(&mut self.bias, &second_context[..m1]);
        fold_weights(
            (&self.columns, m1),
            weights,
            d,
            (on, mixed),
            context,
            (&mut self.weights, &mut self.bias),
        );
        let rows = self.inputs[d * self.stride..].chunks_exact_mut(self.stride);
        for (row, &j) in rows.zip(mixed) {
            relu_row(
                context[j],
                &latent_terms[j * n_z..(j + 1) * n_z],
                &mut row[..n_z],
            );
        }
        Some(k)
    }

    /// The folded weights (`m₁ × k`, stored by columns), bias (`m₁`) and inputs (`k × stride`)
    /// of the last [`plan`](Self::plan).
    pub fn product(&self, k: usize) -> (&[T], &[T], &[T]) {
        (&self.weights, &self.bias, &self.inputs[..k * self.stride])
    }
}

/// `columns[j·rows + i] = matrix[i·stride + j]` for `i < rows`, `j < cols`, through a tile of
/// sixteen rows by sixteen columns: contiguous loads of each row's run, contiguous stores of
/// each column's.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn transpose_rows<T: Real>(
    matrix: &[T],
    stride: usize,
    (rows, cols): (usize, usize),
    columns: &mut [T],
) {
    const TILE: usize = 16;
    let mut tile = [[T::ZERO; TILE]; TILE];
    for i0 in (0..rows).step_by(TILE) {
        let height = TILE.min(rows - i0);
        for j0 in (0..cols).step_by(TILE) {
            let width = TILE.min(cols - j0);
            for (r, tile_row) in tile.iter_mut().enumerate().take(height) {
                let start = (i0 + r) * stride + j0;
                let run = &matrix[start..start + width];
                // A whole run as one fixed-size copy: a run this short is not worth a call to
                // `memcpy`, which the element loop below would become.
                if let Ok(run) = <&[T; TILE]>::try_from(run) {
                    *tile_row = *run;
                } else {
                    tile_row.iter_mut().zip(run).for_each(|(t, &v)| *t = v);
                }
            }
            for c in 0..width {
                let start = (j0 + c) * rows + i0;
                let column = &mut columns[start..start + height];
                if let Ok(column) = <&mut [T; TILE]>::try_from(&mut *column) {
                    *column = std::array::from_fn(|r| tile[r][c]);
                } else {
                    for (r, out) in column.iter_mut().enumerate() {
                        *out = tile[r][c];
                    }
                }
            }
        }
    }
}

/// Each row's least and greatest value (`rows × n` row-major) into `out`; `false` if a row holds
/// a NaN.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn row_ranges<T: Real>(values: &[T], n: usize, out: &mut Vec<(T, T)>) -> bool {
    // One AVX-512 vector of `f32`.
    const LANES: usize = 16;
    for row in values.chunks_exact(n) {
        // Sixteen running extremes and sums, so that the loop vectorises.
        let (mut lo, mut hi, mut sum) = ([row[0]; LANES], [row[0]; LANES], [T::ZERO; LANES]);
        let (body, tail) = row.split_at(n - n % LANES);
        for block in body.chunks_exact(LANES) {
            for l in 0..LANES {
                let v = block[l];
                lo[l] = if v < lo[l] { v } else { lo[l] };
                hi[l] = if v > hi[l] { v } else { hi[l] };
                sum[l] += v;
            }
        }
        for (l, &v) in tail.iter().enumerate() {
            lo[l] = if v < lo[l] { v } else { lo[l] };
            hi[l] = if v > hi[l] { v } else { hi[l] };
            sum[l] += v;
        }
        let lo = lo.iter().fold(lo[0], |a, &v| if v < a { v } else { a });
        let hi = hi.iter().fold(hi[0], |a, &v| if v > a { v } else { a });
        let sum = sum.iter().fold(T::ZERO, |a, &v| a + v);
        // A NaN makes the sum NaN (as does +∞ with −∞, which merely forgoes the fold).
        if sum.partial_cmp(&sum).is_none() {
            return false;
        }
        out.push((lo, hi));
    }
    true
}

/// The folded weights (`d` latent columns, then the mixed rows' columns; `m₁` each) and the
/// folded bias (holding the second layer's context term on entry); `context[j]` is the
/// first layer's context term of row `j`.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn fold_weights<T: Real>(
    (columns, m1): (&[T], usize),
    block: &BlockWeights<T>,
    d: usize,
    (on, mixed): (&[usize], &[usize]),
    context: &[T],
    (weights, bias): (&mut [T], &mut [T]),
) {
    let column = |j: usize| &columns[j * m1..(j + 1) * m1];
    for (c, folded) in weights[..d * m1].chunks_exact_mut(m1).enumerate() {
        copy_run(folded, &block.second[c * m1..(c + 1) * m1]);
        add_columns(columns, m1, on, |j| block.first[j * d + c], folded);
    }
    for (folded, &j) in weights[d * m1..].chunks_exact_mut(m1).zip(mixed) {
        copy_run(folded, column(j));
    }
    add_columns(columns, m1, on, |j| context[j], &mut bias[..m1]);
}

/// `dst ← src` (equal lengths: a column of the second layer, a few dozen values) as fixed-size
/// blocks, which compile to vector moves in place of the call to `memcpy` that
/// `copy_from_slice` makes (profiles of the SMC update showed the calls at 2–3 %).
#[inline(always)]
fn copy_run<T: Copy>(dst: &mut [T], src: &[T]) {
    const BLOCK: usize = 16;
    let (blocks, tail) = dst.as_chunks_mut::<BLOCK>();
    let (from, from_tail) = src.as_chunks::<BLOCK>();
    for (d, s) in blocks.iter_mut().zip(from) {
        *d = *s;
    }
    for (d, s) in tail.iter_mut().zip(from_tail) {
        *d = *s;
    }
}

/// `target += Σ_{j ∈ rows} scale(j) · column j` (columns `m₁` long), a block of the target
/// at a time held in registers across the columns.
#[inline(always)]
fn add_columns<T: Real>(
    columns: &[T],
    m1: usize,
    rows: &[usize],
    scale: impl Fn(usize) -> T,
    target: &mut [T],
) {
    const BLOCK: usize = 64;
    for (b, target) in target.chunks_mut(BLOCK).enumerate() {
        let start = b * BLOCK;
        if let Ok(target) = <&mut [T; BLOCK]>::try_from(&mut *target) {
            let mut sum = *target;
            for &j in rows {
                let (v, column) = (scale(j), &columns[j * m1 + start..j * m1 + start + BLOCK]);
                for (s, &w) in sum.iter_mut().zip(column) {
                    *s += w * v;
                }
            }
            *target = sum;
        } else {
            for &j in rows {
                let (v, column) = (scale(j), &columns[j * m1 + start..]);
                for (s, &w) in target.iter_mut().zip(column) {
                    *s += w * v;
                }
            }
        }
    }
}

/// `row[p] = max(c + latent[p], 0)` (zero for NaN, as the grid pass's ReLU).
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn relu_row<T: Real>(c: T, latent: &[T], row: &mut [T]) {
    for (v, &dv) in row.iter_mut().zip(latent) {
        let pre = c + dv;
        *v = if pre > T::ZERO { pre } else { T::ZERO };
    }
}

/// The folded second layer (ReLU) and an output layer of at most [`FUSED_OUTPUTS`] rows in one
/// pass, the hidden layer never leaving registers:
/// `out[o][p] = Σ_i W₂[o][i] · ReLU(bias[i] + Σ_q W[i][q] · inputs[q][p])` for `p < n`, where
/// `W` is `m₁ × k` stored by columns, `W₂` row-major with row stride `w2_stride`, and `n` a
/// multiple of [`PAD`]; `out` is `outputs × n`.
pub(crate) struct FusedOutput<'a, T> {
    pub m1: usize,
    pub n: usize,
    pub k: usize,
    pub weights: &'a [T],
    pub bias: &'a [T],
    pub inputs: &'a [T],
    pub w2: &'a [T],
    pub w2_stride: usize,
    pub outputs: usize,
    pub out: &'a mut [T],
}

/// The most output rows [`FusedOutput`] keeps in registers.
pub(crate) const FUSED_OUTPUTS: usize = 2;
/// The column multiple [`FusedOutput`] needs: every instruction set's vector width divides it.
pub(crate) const PAD: usize = 16;
/// Hidden rows per register block.
const ROWS: usize = 4;
/// Vectors of columns per block with 32 vector registers: 4 × 4 hidden accumulators, 2 × 4
/// output accumulators, the inputs' four vectors and a broadcast weight.
const VECTORS: usize = 4;
/// Vectors of columns per block with 16 (AVX2): 8 + 4 + 2 + 1. Four vectors there spilled the
/// accumulators to the stack in the inner loop (measured on a Zen 3 machine).
const VECTORS_NARROW: usize = 2;

/// The inner dimension's terms of a [`FusedOutput`]: at each `q`, the inputs' row and the
/// weights' column, as slices of known length, so that the bounds a block reads them at stay
/// the same for every `q` and are checked once, before its loop. Made once per product and
/// cloned per block, since counting the chunks is a division.
type Terms<'a, T> = Zip<ChunksExact<'a, T>, ChunksExact<'a, T>>;

impl<'a, T: Real> FusedOutput<'a, T> {
    /// Runs on the best instruction set of this CPU.
    pub fn run(self) {
        assert!(
            (1..=FUSED_OUTPUTS).contains(&self.outputs) && self.n.is_multiple_of(PAD),
            "FusedOutput: {} outputs, {} columns",
            self.outputs,
            self.n
        );
        assert!(
            self.weights.len() >= self.k * self.m1
                && self.bias.len() >= self.m1
                && self.inputs.len() >= self.k * self.n
                && self.out.len() >= self.outputs * self.n
                && (self.m1 == 0 || self.w2.len() >= (self.outputs - 1) * self.w2_stride + self.m1),
            "FusedOutput: operands short of their shapes"
        );
        pulp::Arch::new().dispatch(self);
    }

    #[inline(always)]
    fn columns<S: pulp::Simd, const O: usize>(&mut self, simd: S) {
        if const { wide_vectors::<T::Vector<S>>() } {
            self.columns_by::<S, O, VECTORS>(simd);
        } else {
            self.columns_by::<S, O, VECTORS_NARROW>(simd);
        }
    }

    /// Every column, in blocks of at most `NV` vectors.
    #[inline(always)]
    fn columns_by<S: pulp::Simd, const O: usize, const NV: usize>(&mut self, simd: S) {
        let lanes = T::lanes::<S>();
        let (inputs, weights) = (self.inputs, self.weights);
        // (An empty operand yields no terms, and then no block reads them.)
        let terms = inputs[..self.k * self.n]
            .chunks_exact(self.n.max(1))
            .zip(weights[..self.k * self.m1].chunks_exact(self.m1.max(1)));
        let mut c0 = 0;
        while c0 < self.n {
            let vectors = NV.min((self.n - c0) / lanes);
            match vectors {
                1 => self.block::<S, O, 1>(simd, &terms, c0),
                2 => self.block::<S, O, 2>(simd, &terms, c0),
                3 => self.block::<S, O, 3>(simd, &terms, c0),
                _ => self.block::<S, O, NV>(simd, &terms, c0),
            }
            c0 += vectors * lanes;
        }
    }

    /// Columns `c0..c0 + NV·lanes` of every output row.
    #[inline(always)]
    fn block<S: pulp::Simd, const O: usize, const NV: usize>(
        &mut self,
        simd: S,
        terms: &Terms<'a, T>,
        c0: usize,
    ) {
        let zero = T::splat(simd, T::ZERO);
        let mut out = [[zero; NV]; O];
        // The bias and the output weights in fixed-size blocks of hidden rows, taken once, so
        // that no block checks their bounds.
        let (m1, stride) = (self.m1, self.w2_stride);
        let (bias_blocks, bias_rest) = self.bias[..m1].as_chunks::<ROWS>();
        // (`run` asserts the output rows' lengths where there are hidden rows.)
        let w2_rows: [&[T]; O] =
            std::array::from_fn(|o| self.w2.get(o * stride..o * stride + m1).unwrap_or_default());
        let w2_blocks: [&[[T; ROWS]]; O] = std::array::from_fn(|o| w2_rows[o].as_chunks().0);
        for (i, bias) in bias_blocks.iter().enumerate() {
            let w2 = std::array::from_fn(|o| &w2_blocks[o][i]);
            self.rows::<S, O, NV, ROWS>(simd, terms, (c0, i * ROWS), (bias, w2), &mut out);
        }
        let i0 = bias_blocks.len() * ROWS;
        for (r, bias) in bias_rest.iter().enumerate() {
            let i = i0 + r;
            let w2 = std::array::from_fn(|o| std::array::from_ref(&w2_rows[o][i]));
            let bias = std::array::from_ref(bias);
            self.rows::<S, O, NV, 1>(simd, terms, (c0, i), (bias, w2), &mut out);
        }
        let width = NV * T::lanes::<S>();
        for (o, acc) in out.iter().enumerate() {
            let start = o * self.n + c0;
            let (v, _) = T::vectors_mut::<S>(&mut self.out[start..start + width]);
            v.copy_from_slice(acc);
        }
    }

    /// Hidden rows `i0..i0 + M` at columns `c0..`, with their `bias` and output weights `w2`,
    /// added into the output accumulators.
    #[inline(always)]
    fn rows<S: pulp::Simd, const O: usize, const NV: usize, const M: usize>(
        &self,
        simd: S,
        terms: &Terms<'a, T>,
        (c0, i0): (usize, usize),
        (bias, w2): (&[T; M], [&[T; M]; O]),
        out: &mut [[T::Vector<S>; NV]; O],
    ) {
        let width = NV * T::lanes::<S>();
        let mut acc = [[T::splat(simd, T::ZERO); NV]; M];
        for (acc_r, &b) in acc.iter_mut().zip(bias) {
            *acc_r = [T::splat(simd, b); NV];
        }
        for (row, column) in terms.clone() {
            let (row, _) = T::vectors::<S>(&row[c0..c0 + width]);
            let row: &[T::Vector<S>; NV] = row.try_into().expect("NV vectors");
            let column: &[T; M] = fixed(&column[i0..]);
            for (acc_r, &w) in acc.iter_mut().zip(column) {
                let w = T::splat(simd, w);
                for (a, &x) in acc_r.iter_mut().zip(row) {
                    *a = T::fma(simd, w, x, *a);
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            // A loop rather than `map`, whose closure would not inherit the target features.
            let mut hidden = *acc_r;
            for h in &mut hidden {
                *h = T::relu_v(simd, *h);
            }
            for (out_o, w2_o) in out.iter_mut().zip(&w2) {
                let w = T::splat(simd, w2_o[r]);
                for (y, &h) in out_o.iter_mut().zip(&hidden) {
                    *y = T::fma(simd, w, h, *y);
                }
            }
        }
    }
}

/// The first `N` elements of `x` as an array.
#[inline(always)]
fn fixed<T, const N: usize>(x: &[T]) -> &[T; N] {
    x[..N].try_into().expect("N elements")
}

impl<T: Real> pulp::WithSimd for FusedOutput<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(mut self, simd: S) {
        match self.outputs {
            1 => self.columns::<S, 1>(simd),
            _ => self.columns::<S, 2>(simd),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::blocked::{self, Epilogue};
    use crate::network::kernel::Strided;
    use rand::{RngExt, SeedableRng, rngs::StdRng};

    /// The folded second layer, through the blocked product and through the fused output
    /// layer, against the dense layers on a chunk of nearby latents whose first-layer rows are
    /// by construction four settled at zero, four settled positive and four changing sign.
    fn folded_equals_dense<T: Real>(tol: f64) {
        let mut r = StdRng::seed_from_u64(7);
        let (m0, m1, d, n_z, outputs) = (12, 9, 2, 37, 2);
        let (first_stride, second_stride) = (3 + d, m0 + d);
        let mut uniform =
            |n: usize| -> Vec<f64> { (0..n).map(|_| r.random_range(-1.0..1.0)).collect() };
        let first = uniform(m0 * first_stride);
        let second = uniform(m1 * second_stride);
        let w2 = uniform(outputs * (m1 + d));
        let centre = [0.3, -0.2];
        let latents: Vec<f64> = uniform(d * n_z)
            .iter()
            .enumerate()
            .map(|(i, u)| centre[i / n_z] + 0.05 * u)
            .collect();
        let v0 = |j: usize, z: &[f64]| {
            (0..d)
                .map(|c| first[j * first_stride + 3 + c] * z[c])
                .sum::<f64>()
        };
        let z_of = |p: usize| [latents[p], latents[n_z + p]];
        let latent_terms: Vec<f64> = (0..m0)
            .flat_map(|j| (0..n_z).map(move |p| (j, p)))
            .map(|(j, p)| v0(j, &z_of(p)))
            .collect();
        // Rows 0–3 far below zero, 4–7 far above, 8–11 crossing zero at the centre.
        let context: Vec<f64> = (0..m0)
            .map(|j| match j / 4 {
                0 => -5.0,
                1 => 5.0,
                _ => -v0(j, &centre),
            })
            .collect();
        let second_context = uniform(m1);
        let cast = |v: &[f64]| v.iter().map(|&x| T::from_f64(x)).collect::<Vec<T>>();
        let (first_t, second_t, w2_t) = (cast(&first), cast(&second), cast(&w2));
        let layers = TwoLayers {
            first: &first_t,
            first_stride,
            first_latent_col: 3,
            second: &second_t,
            second_stride,
            second_latent_col: Some(m0),
            widths: (m0, m1),
        };
        // The dense reference in f64 from the T-rounded weights.
        let back = |v: &[T]| v.iter().map(|x| x.to_f64()).collect::<Vec<f64>>();
        let (first_r, second_r, w2_r) = (back(&first_t), back(&second_t), back(&w2_t));
        let hidden = |p: usize| -> Vec<f64> {
            let z = z_of(p);
            let h0: Vec<f64> = (0..m0)
                .map(|j| {
                    let pre = context[j]
                        + (0..d)
                            .map(|c| first_r[j * first_stride + 3 + c] * z[c])
                            .sum::<f64>();
                    pre.max(0.0)
                })
                .collect();
            (0..m1)
                .map(|i| {
                    let w = &second_r[i * second_stride..];
                    let pre = second_context[i]
                        + (0..m0).map(|j| w[j] * h0[j]).sum::<f64>()
                        + (0..d).map(|c| w[m0 + c] * z[c]).sum::<f64>();
                    pre.max(0.0)
                })
                .collect()
        };
        let close = |got: f64, want: f64, what: &str| {
            assert!(
                (got - want).abs() <= tol * want.abs().max(1.0),
                "{what}: {got} vs {want}"
            );
        };
        for stride in [n_z, n_z.next_multiple_of(PAD)] {
            let mut fold = FoldedSecondLayer::<T>::default();
            fold.start(&layers);
            fold.start_run(&cast(&latents), (d, n_z, stride));
            fold.register_block(&layers, 0, &[0], &cast(&latent_terms));
            let k = fold
                .plan(
                    &layers,
                    0,
                    (&cast(&context), &cast(&second_context)),
                    &cast(&latent_terms),
                )
                .expect("four mixed rows fold");
            assert_eq!(k, d + 4, "the mixed rows are exactly rows 8–11");
            let (w, bias, inputs) = fold.product(k);
            if stride == n_z {
                let mut h1 = vec![T::ZERO; m1 * n_z];
                blocked::gemm(
                    m1,
                    n_z,
                    k,
                    Strided::transposed(w, m1),
                    inputs,
                    &mut h1,
                    false,
                    Epilogue::Bias { bias, relu: true },
                );
                for p in 0..n_z {
                    let want = hidden(p);
                    for i in 0..m1 {
                        close(
                            h1[i * n_z + p].to_f64(),
                            want[i],
                            &format!("hidden {i} at {p}"),
                        );
                    }
                }
            } else {
                let check = |out: &[T]| {
                    for p in 0..n_z {
                        let h = hidden(p);
                        for o in 0..outputs {
                            let want: f64 = (0..m1).map(|i| w2_r[o * (m1 + d) + i] * h[i]).sum();
                            close(
                                out[o * stride + p].to_f64(),
                                want,
                                &format!("output {o} at {p}"),
                            );
                        }
                    }
                };
                // The operands, with an output buffer to be given.
                let fused = |out: &'static mut [T]| FusedOutput {
                    m1,
                    n: stride,
                    k,
                    weights: w,
                    bias,
                    inputs,
                    w2: &w2_t,
                    w2_stride: m1 + d,
                    outputs,
                    out,
                };
                let mut out = vec![T::ZERO; outputs * stride];
                FusedOutput {
                    out: &mut out,
                    ..fused(&mut [])
                }
                .run();
                check(&out);
                // Each instruction set's register blocks (four or two vectors of columns, or
                // scalars), not only this machine's best.
                struct OnSimd<'a, T> {
                    fused: FusedOutput<'a, T>,
                    check: &'a dyn Fn(&[T]),
                }
                impl<T: Real> pulp::WithSimd for OnSimd<'_, T> {
                    type Output = ();
                    fn with_simd<S: pulp::Simd>(self, simd: S) {
                        let mut out = vec![T::ZERO; self.fused.outputs * self.fused.n];
                        FusedOutput {
                            out: &mut out,
                            ..self.fused
                        }
                        .with_simd(simd);
                        (self.check)(&out);
                    }
                }
                blocked::tests::on_every_instruction_set(|| OnSimd {
                    fused: fused(&mut []),
                    check: &check,
                });
            }
        }
        // A NaN latent term leaves the block to the dense product.
        let mut fold = FoldedSecondLayer::<T>::default();
        fold.start(&layers);
        fold.start_run(&cast(&latents), (d, n_z, n_z));
        let mut poisoned = cast(&latent_terms);
        poisoned[5] = T::from_f64(f64::NAN);
        fold.register_block(&layers, 0, &[0], &poisoned);
        assert!(
            fold.plan(
                &layers,
                0,
                (&cast(&context), &cast(&second_context)),
                &poisoned
            )
            .is_none()
        );
    }

    /// f64: the same sums regrouped (≈ 1e-15 relative).
    #[test]
    fn folded_equals_dense_f64() {
        folded_equals_dense::<f64>(1e-12);
    }

    /// f32: every value rounds at 6e-8; a dozen terms per sum.
    #[test]
    fn folded_equals_dense_f32() {
        folded_equals_dense::<f32>(1e-5);
    }

    /// The blocked helpers on widths that leave partial blocks (20 × 19 = (16 + 4) × (16 + 3)
    /// to transpose, 70 = 64 + 6 to accumulate) against their plain loops, exactly: each sum
    /// adds the same terms in the same order.
    #[test]
    fn blocked_helpers_equal_their_plain_loops() {
        let mut r = StdRng::seed_from_u64(11);
        let (rows, cols, stride) = (20, 19, 23);
        let matrix: Vec<f64> = (0..rows * stride).map(|_| r.random()).collect();
        let mut columns = vec![0.0; rows * cols];
        transpose_rows(&matrix, stride, (rows, cols), &mut columns);
        for i in 0..rows {
            for j in 0..cols {
                assert_eq!(columns[j * rows + i], matrix[i * stride + j]);
            }
        }
        let m1 = 70;
        let columns: Vec<f64> = (0..4 * m1).map(|_| r.random_range(-1.0..1.0)).collect();
        let scale = |j: usize| 0.5 + j as f64;
        let start: Vec<f64> = (0..m1).map(|i| i as f64).collect();
        let mut blocked = start.clone();
        add_columns(&columns, m1, &[3, 0, 2], scale, &mut blocked);
        for (i, (&got, &s)) in blocked.iter().zip(&start).enumerate() {
            let mut want = s;
            for j in [3, 0, 2] {
                want += columns[j * m1 + i] * scale(j);
            }
            assert_eq!(got, want, "row {i}");
        }
    }
}
