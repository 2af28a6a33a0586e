//! The dense (fully connected) layer `y = W x + b`, and stacks of them.
//!
//! Parameters live in the network's flat vector: `W` (`outputs × inputs`, row-major) followed by
//! `b` (`outputs`). The batched paths use a *feature-major* layout: a batch of `n` vectors of
//! width `d` is a `d × n` row-major matrix (row = feature, column = sample), so every layer is
//! one matrix product whose long, contiguous dimension is the batch.

use super::activation::Activation;
use super::aligned::Aligned;
use super::blocked::{self, Epilogue};
use super::kernel::{self, Real};
use crate::scalar::Scalar;
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

/// A dense layer's shape; its parameters are a slice of length [`n_params`](Dense::n_params).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dense {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
}

impl Dense {
    /// A layer mapping `inputs` to `outputs` values.
    pub fn new(inputs: usize, outputs: usize) -> Self {
        Dense { inputs, outputs }
    }

    /// `outputs × inputs` weights plus `outputs` biases.
    pub fn n_params(&self) -> usize {
        self.outputs * (self.inputs + 1)
    }

    /// The weight block (row-major `outputs × inputs`) of the layer's parameter slice.
    pub fn weights<'a, T>(&self, params: &'a [T]) -> &'a [T] {
        &params[..self.outputs * self.inputs]
    }

    /// The bias block of the layer's parameter slice.
    pub fn bias<'a, T>(&self, params: &'a [T]) -> &'a [T] {
        &params[self.outputs * self.inputs..self.n_params()]
    }

    /// Fills `params` (length [`n_params`](Dense::n_params)) with a fresh initialisation:
    /// weights uniform on `±gain·√(3/inputs)` — He/Kaiming-uniform, i.e. variance
    /// `gain²/inputs`, with `gain` = [`Activation::gain`] of the activation that follows (use 1
    /// for a linear output layer) — and zero biases. A layer with no inputs gets zero weights.
    pub fn init<R: Rng + ?Sized>(&self, gain: f64, rng: &mut R, params: &mut [f64]) {
        let (w, b) = params[..self.n_params()].split_at_mut(self.outputs * self.inputs);
        if self.inputs > 0 {
            let bound = gain * (3.0 / self.inputs as f64).sqrt();
            for v in w.iter_mut() {
                *v = rng.random_range(-bound..=bound);
            }
        }
        b.fill(0.0);
    }

    /// `W x + b` for one input vector, over any scalar.
    pub fn forward<D: Scalar>(&self, params: &[D], x: &[D]) -> Vec<D> {
        let mut y = Vec::with_capacity(self.outputs);
        self.forward_into(params, x, &mut y);
        y
    }

    /// `W x + b` appended to `y`, over any scalar.
    pub fn forward_into<D: Scalar>(&self, params: &[D], x: &[D], y: &mut Vec<D>) {
        debug_assert_eq!(x.len(), self.inputs);
        let w = self.weights(params);
        let b = self.bias(params);
        for j in 0..self.outputs {
            let row = &w[j * self.inputs..(j + 1) * self.inputs];
            let mut acc = b[j];
            for (&wk, &xk) in row.iter().zip(x) {
                acc += wk * xk;
            }
            y.push(acc);
        }
    }

    /// Batched forward: `y = W x + b·1ᵀ` with `x` `inputs × n` and `y` `outputs × n`
    /// (feature-major, see the module docs).
    pub fn forward_batch(&self, params: &[f64], n: usize, x: &[f64], y: &mut [f64]) {
        kernel::affine_act(
            self.outputs,
            n,
            self.inputs,
            self.weights(params),
            self.bias(params),
            x,
            Activation::Identity,
            y,
            None,
        );
    }

    /// Batched adjoint for the batch `x` (`inputs × n`) and output cotangent `dz`
    /// (`outputs × n`): if `dparams` (this layer's slice) is given, adds `dz·xᵀ` to its weight
    /// gradient and the row sums of `dz` to its bias gradient, and, if `dx` is given, writes
    /// (or adds, when `accumulate_dx`) `Wᵀ·dz` into it (`inputs × n`).
    pub(crate) fn backward_batch<T: Real>(
        &self,
        params: &[T],
        n: usize,
        x: &[T],
        dz: &[T],
        dparams: Option<&mut [T]>,
        dx: Option<&mut [T]>,
        accumulate_dx: bool,
        dx_epilogue: Epilogue<'_, T>,
    ) {
        let (din, dout) = (self.inputs, self.outputs);
        if let Some(dparams) = dparams {
            let (dw, db) = dparams[..self.n_params()].split_at_mut(dout * din);
            kernel::gemm_abt(dout, din, n, &dz[..dout * n], &x[..din * n], dw, din);
            kernel::add_row_sums(&dz[..dout * n], n, db);
        }
        if let Some(dx) = dx {
            let wt = kernel::Strided::transposed(self.weights(params), din);
            blocked::gemm(din, n, dout, wt, dz, dx, accumulate_dx, dx_epilogue);
        }
    }
}

/// One layer of a [`Stack`]: its shape, where its parameters start, and its activation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Layer {
    pub dense: Dense,
    pub offset: usize,
    pub act: Activation,
}

impl Layer {
    /// This layer's slice of the network's flat parameters.
    pub(crate) fn params<'a, T>(&self, all: &'a [T]) -> &'a [T] {
        &all[self.offset..self.offset + self.dense.n_params()]
    }
}

/// Buffers of one batched pass through a stack of layers in `T` (`f64` unless a forward-only
/// pass runs in `f32`), kept for the adjoint and reused between calls.
#[derive(Clone, Debug, Default)]
pub(crate) struct Tape<T = f64> {
    /// `xs[l]` is layer `l`'s input (`inputs × n`); `xs[L]` is the stack's output.
    xs: Vec<Aligned<T>>,
    /// `ds[l]` is the derivative of layer `l`'s activation at its pre-activation.
    ds: Vec<Aligned<T>>,
    g: Aligned<T>,
    gx: Aligned<T>,
    n: usize,
}

impl<T: Real> Tape<T> {
    /// Sizes the tape for `layers` over `n` columns and returns the input buffer
    /// (`rows × n`, contents unspecified) for the caller to fill.
    pub fn input(&mut self, layers: &[Layer], rows: usize, n: usize) -> &mut [T] {
        let count = layers.len() + 1;
        if self.xs.len() < count {
            self.xs.resize_with(count, Aligned::default);
        }
        if self.ds.len() < layers.len() {
            self.ds.resize_with(layers.len(), Aligned::default);
        }
        self.n = n;
        let x = &mut self.xs[0];
        x.resize_for_overwrite(rows * n);
        &mut x[..rows * n]
    }

    /// The stack's output after [`Stack::forward`] (`outputs × n`).
    pub fn output<'a>(&'a self, layers: &[Layer]) -> &'a [T] {
        &self.xs[layers.len()]
    }
}

/// Batched forward and adjoint passes through a sequence of layers. Every layer after the
/// first may see `extra` rows appended to its input (latent re-injection).
pub(crate) struct Stack<'a> {
    pub layers: &'a [Layer],
    pub extra_rows: usize,
}

impl Stack<'_> {
    /// Runs the stack on the input already in `tape` (see [`Tape::input`]); `extra` is
    /// `extra_rows × n` (empty when `extra_rows == 0`). With `for_adjoint` the activations'
    /// derivatives are kept for [`backward`](Stack::backward); a forward-only pass skips them.
    pub fn forward<T: Real>(
        &self,
        params: &[T],
        extra: &[T],
        tape: &mut Tape<T>,
        for_adjoint: bool,
    ) {
        let n = tape.n;
        let last = self.layers.len();
        for (l, layer) in self.layers.iter().enumerate() {
            let (out_w, in_w) = (layer.dense.outputs, layer.dense.inputs);
            let (head, tail) = tape.xs.split_at_mut(l + 1);
            let x = &head[l][..in_w * n];
            let y = &mut tail[0];
            let extra_here = if l + 1 < last { self.extra_rows } else { 0 };
            y.resize_for_overwrite((out_w + extra_here) * n);
            let (y_main, y_extra) = y.split_at_mut(out_w * n);
            let d = &mut tape.ds[l];
            // The adjoint of ReLU needs only the layer's output, so only smooth activations
            // keep their derivatives.
            let keep = for_adjoint && layer.act.is_smooth();
            d.resize(if keep { out_w * n } else { 0 }, T::ZERO);
            let lp = layer.params(params);
            kernel::affine_act(
                out_w,
                n,
                in_w,
                layer.dense.weights(lp),
                layer.dense.bias(lp),
                x,
                layer.act,
                y_main,
                keep.then_some(&mut d[..]),
            );
            y_extra.copy_from_slice(&extra[..extra_here * n]);
        }
    }

    /// Adjoint of [`forward`](Stack::forward) for the output cotangent `dout`
    /// (`outputs × n`): adds parameter gradients into `dparams` (the whole flat vector) if
    /// given, writes (or adds, when `accumulate_dx`) the input cotangent into `dx` if given,
    /// and adds the cotangent of the `extra` rows into `dextra`.
    pub fn backward<T: Real>(
        &self,
        params: &[T],
        tape: &mut Tape<T>,
        dout: &[T],
        mut dparams: Option<&mut [T]>,
        dx: Option<&mut [T]>,
        accumulate_dx: bool,
        dextra: &mut [T],
    ) {
        let n = tape.n;
        let Tape { xs, ds, g, gx, .. } = tape;
        if self.layers.is_empty() {
            if let Some(dx) = dx {
                let dx = &mut dx[..dout.len()];
                if accumulate_dx {
                    dx.iter_mut().zip(dout).for_each(|(a, &b)| *a += b);
                } else {
                    dx.copy_from_slice(dout);
                }
            }
            return;
        }
        g.clear();
        g.extend_from_slice(dout);
        let mut dx = dx;
        // Whether `g` already holds the cotangent through layer l's activation: the product
        // that produced it applies a ReLU's adjoint while storing.
        let mut through_activation = false;
        for (l, layer) in self.layers.iter().enumerate().rev() {
            let (out_w, in_w) = (layer.dense.outputs, layer.dense.inputs);
            let g_main = &mut g[..out_w * n];
            match layer.act {
                _ if through_activation => {}
                Activation::Identity => {}
                Activation::Relu => {
                    for (a, &y) in g_main.iter_mut().zip(&xs[l + 1][..out_w * n]) {
                        if y <= T::ZERO {
                            *a = T::ZERO;
                        }
                    }
                }
                _ => g_main
                    .iter_mut()
                    .zip(&ds[l][..out_w * n])
                    .for_each(|(a, &b)| *a *= b),
            }
            let range = layer.offset..layer.offset + layer.dense.n_params();
            if l > 0 {
                gx.resize_for_overwrite(in_w * n);
                let prev = in_w - self.extra_rows;
                // Layer l's input is layer l − 1's output (then the extra rows).
                let below_is_relu = self.layers[l - 1].act == Activation::Relu;
                let epilogue = if below_is_relu {
                    Epilogue::PositiveMask {
                        mask: &xs[l],
                        rows: prev,
                    }
                } else {
                    Epilogue::Store
                };
                layer.dense.backward_batch(
                    layer.params(params),
                    n,
                    &xs[l],
                    g,
                    dparams.as_deref_mut().map(|d| &mut d[range]),
                    Some(gx),
                    false,
                    epilogue,
                );
                through_activation = below_is_relu;
                for (a, &b) in dextra[..self.extra_rows * n]
                    .iter_mut()
                    .zip(&gx[prev * n..in_w * n])
                {
                    *a += b;
                }
                gx.truncate(prev * n);
                std::mem::swap(g, gx);
            } else {
                layer.dense.backward_batch(
                    layer.params(params),
                    n,
                    &xs[0],
                    g,
                    dparams.as_deref_mut().map(|d| &mut d[range]),
                    dx.as_deref_mut(),
                    accumulate_dx,
                    Epilogue::Store,
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scalar::DualSVec64;
    use rand::SeedableRng;
    use rand::rngs::ChaCha8Rng;

    fn rand_vec(rng: &mut ChaCha8Rng, len: usize) -> Vec<f64> {
        (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn init_is_he_uniform_with_zero_bias() {
        let d = Dense::new(50, 40);
        let mut p = vec![f64::NAN; d.n_params()];
        d.init(
            std::f64::consts::SQRT_2,
            &mut ChaCha8Rng::seed_from_u64(3),
            &mut p,
        );
        let bound = (6.0f64 / 50.0).sqrt();
        assert!(d.weights(&p).iter().all(|w| w.abs() <= bound));
        assert!(d.bias(&p).iter().all(|&b| b == 0.0));
        // 2000 draws of U(±b): the sample variance is b²/3 = 2/50 within a few percent
        // (its relative standard error is ≈ √(0.8/2000) ≈ 2 %, so 10 % is a 5σ band).
        let var = d.weights(&p).iter().map(|w| w * w).sum::<f64>() / 2000.0;
        assert!((var / (2.0 / 50.0) - 1.0).abs() < 0.1, "variance {var}");
    }

    /// The batched forward equals the generic forward column by column, and the adjoint
    /// equals forward-mode derivatives over every weight, bias and input.
    #[test]
    fn batched_forward_and_adjoint_are_exact() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let d = Dense::new(5, 3);
        let n = 7;
        let p = rand_vec(&mut rng, d.n_params());
        let x = rand_vec(&mut rng, d.inputs * n);
        let dz = rand_vec(&mut rng, d.outputs * n);
        let mut y = vec![0.0; d.outputs * n];
        d.forward_batch(&p, n, &x, &mut y);
        let mut dp = vec![0.0; d.n_params()];
        let mut dx = vec![0.0; d.inputs * n];
        d.backward_batch(
            &p,
            n,
            &x,
            &dz,
            Some(&mut dp),
            Some(&mut dx),
            false,
            Epilogue::Store,
        );

        type D = DualSVec64<1>;
        let col = |m: &[f64], rows: usize, c: usize| -> Vec<f64> {
            (0..rows).map(|r| m[r * n + c]).collect()
        };
        let mut want_dp = vec![0.0; d.n_params()];
        for c in 0..n {
            let xc = col(&x, d.inputs, c);
            let yc = d.forward(&p, &xc);
            for j in 0..d.outputs {
                // Same products summed in a different order: agreement to 1e-14.
                assert!((yc[j] - y[j * n + c]).abs() < 1e-14);
            }
            let dzc = col(&dz, d.outputs, c);
            let xd: Vec<D> = xc.iter().map(|&v| D::from_re(v)).collect();
            for q in 0..d.n_params() {
                let pd: Vec<D> = p
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| {
                        let v = D::from_re(v);
                        if i == q { v.derivative(0) } else { v }
                    })
                    .collect();
                let yd = d.forward(&pd, &xd);
                want_dp[q] += yd
                    .iter()
                    .zip(&dzc)
                    .map(|(y, w)| y.eps.0.map_or(0.0, |e| e[0]) * w)
                    .sum::<f64>();
            }
            let pd: Vec<D> = p.iter().map(|&v| D::from_re(v)).collect();
            for k in 0..d.inputs {
                let xk: Vec<D> = xd
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| if i == k { v.derivative(0) } else { v })
                    .collect();
                let yd = d.forward(&pd, &xk);
                let want: f64 = yd
                    .iter()
                    .zip(&dzc)
                    .map(|(y, w)| y.eps.0.map_or(0.0, |e| e[0]) * w)
                    .sum();
                assert!((dx[k * n + c] - want).abs() < 1e-14);
            }
        }
        for q in 0..d.n_params() {
            // Sums of 7 products of O(1) numbers: 1e-13 absolute is ~100 ulps.
            assert!((dp[q] - want_dp[q]).abs() < 1e-13, "param {q}");
        }
    }
}
