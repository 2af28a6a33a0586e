//! Outcome likelihoods p(y | network outputs): the heads that turn a network's outputs into a
//! distribution over the observed outcome.
//!
//! Built in: a Gaussian with heteroscedastic scale σ = min_scale + e^s (two outputs: μ, s) or a
//! fixed scale (one output: μ), and a Bernoulli on logits (one output). A user likelihood
//! implements [`Likelihood`] with one generic log-density.

use crate::distributions::{
    Bernoulli as BernoulliDist, bernoulli_logit_log_prob, normal_log_density,
};
use crate::scalar::{
    Dual64, Scalar, exp_vectorisable, exp_vectorisable_f32, ln_vectorisable_f32, sigmoid, sum_ln,
};
use multiversion::multiversion;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::fmt::Debug;

/// An outcome that a likelihood cannot take.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum OutcomeError {
    /// The outcome is NaN or infinite.
    #[error("outcome {value} is not finite")]
    NotFinite {
        /// The offending value.
        value: f64,
    },
    /// A binary outcome is neither 0 nor 1.
    #[error("binary outcome must be 0 or 1, got {value}")]
    NotBinary {
        /// The offending value.
        value: f64,
    },
    /// Invalid likelihood configuration (e.g. a non-positive scale).
    #[error("invalid likelihood parameter {name} = {value}")]
    BadParameter {
        /// Parameter name.
        name: &'static str,
        /// The offending value.
        value: f64,
    },
}

/// The conditional distribution of y for one network output (one member, one latent value).
/// Predictive mixtures, entropies and acquisition functions are built from these.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Conditional {
    /// N(mean, std²).
    Gaussian {
        /// Mean.
        mean: f64,
        /// Standard deviation.
        std: f64,
    },
    /// Bernoulli(p) on {0, 1}.
    Bernoulli {
        /// P(y = 1).
        p: f64,
    },
}

impl Conditional {
    /// log p(y).
    pub fn log_density(&self, y: f64) -> f64 {
        match *self {
            Conditional::Gaussian { mean, std } => normal_log_density(y, mean, std),
            Conditional::Bernoulli { p } => {
                if y >= 0.5 {
                    p.ln()
                } else {
                    (-p).ln_1p()
                }
            }
        }
    }
    /// E\[y\].
    pub fn mean(&self) -> f64 {
        match *self {
            Conditional::Gaussian { mean, .. } => mean,
            Conditional::Bernoulli { p } => p,
        }
    }
    /// Var\[y\].
    pub fn variance(&self) -> f64 {
        match *self {
            Conditional::Gaussian { std, .. } => std * std,
            Conditional::Bernoulli { p } => p * (1.0 - p),
        }
    }
    /// P(Y ≤ y).
    pub fn cdf(&self, y: f64) -> f64 {
        match *self {
            Conditional::Gaussian { mean, std } => {
                0.5 * statrs::function::erf::erfc(-(y - mean) / (std * std::f64::consts::SQRT_2))
            }
            Conditional::Bernoulli { p } => {
                if y < 0.0 {
                    0.0
                } else if y < 1.0 {
                    1.0 - p
                } else {
                    1.0
                }
            }
        }
    }
    /// Entropy in nats (differential for the Gaussian).
    pub fn entropy(&self) -> f64 {
        match *self {
            Conditional::Gaussian { std, .. } => {
                0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln()) + std.ln()
            }
            Conditional::Bernoulli { p } => crate::distributions::bernoulli_entropy_pub(p),
        }
    }
    /// One draw.
    pub fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        match *self {
            Conditional::Gaussian { mean, std } => {
                let e: f64 = StandardNormal.sample(rng);
                mean + std * e
            }
            Conditional::Bernoulli { p } => {
                let b = BernoulliDist::from_prob(p.clamp(0.0, 1.0)).expect("clamped probability");
                use crate::distributions::Draw;
                if b.draw(rng) { 1.0 } else { 0.0 }
            }
        }
    }
    /// The distribution of `shift + scale·y` (un-normalising a Gaussian outcome); Bernoulli
    /// outcomes are never rescaled.
    pub fn affine(&self, shift: f64, scale: f64) -> Conditional {
        match *self {
            Conditional::Gaussian { mean, std } => Conditional::Gaussian {
                mean: shift + scale * mean,
                std: scale.abs() * std,
            },
            b => b,
        }
    }
}

/// An outcome likelihood: how many network outputs it reads and a generic log-density.
pub trait Likelihood: Clone + Debug + Send + Sync {
    /// Network outputs this head consumes.
    fn n_outputs(&self) -> usize;
    /// log p(y | outputs), generic over the scalar (y in the model's normalised units).
    fn log_likelihood<D: Scalar>(&self, outputs: &[D], y: f64) -> D;
    /// Whether `y` is a valid outcome.
    fn check_outcome(&self, y: f64) -> Result<(), OutcomeError>;
    /// The conditional distribution of y given these outputs.
    fn conditional(&self, outputs: &[f64]) -> Conditional;
    /// Whether outcomes are continuous (and so may be z-scored).
    fn is_continuous(&self) -> bool;
    /// Checks the head's own parameters (called by the model builder).
    fn validate(&self) -> Result<(), OutcomeError> {
        Ok(())
    }
    /// `log[(1/M) Σ_m p(y | outputs_m)]` — the ensemble-marginal log-likelihood — for the outputs
    /// of `M = outputs.len() / n_outputs` members, row-major. The default takes the log-sum-exp
    /// of [`log_likelihood`](Likelihood::log_likelihood) in one pass.
    fn log_mean_likelihood(&self, outputs: &[f64], y: f64) -> f64 {
        let mut mixture = LogMeanExp::default();
        for o in outputs.chunks_exact(self.n_outputs().max(1)) {
            mixture.add(self.log_likelihood::<f64>(o, y), 1.0);
        }
        mixture.value()
    }
    /// [`log_mean_likelihood`](Likelihood::log_mean_likelihood) for many rows at once: `out[r]`
    /// for outcome `ys[r]`, where `members[m]` holds member m's outputs *output-major*
    /// (`n_outputs × rows`: output `j` of row `r` at `j·rows + r`, as
    /// [`Network::forward_latent_grid`](crate::network::Network::forward_latent_grid) writes
    /// them). The default loops over rows; the Gaussian head runs vectorised passes over
    /// blocks of rows.
    fn log_mean_likelihood_rows(&self, members: &[&[f64]], ys: &[f64], out: &mut [f64]) {
        let (k, rows) = (self.n_outputs().max(1), ys.len());
        let mut pair = vec![0.0; members.len() * k];
        for (r, (o, &y)) in out.iter_mut().zip(ys).enumerate() {
            for (dst, member) in pair.chunks_exact_mut(k).zip(members) {
                for (j, v) in dst.iter_mut().enumerate() {
                    *v = member[j * rows + r];
                }
            }
            *o = self.log_mean_likelihood(&pair, y);
        }
    }
    /// [`log_mean_likelihood_rows`](Likelihood::log_mean_likelihood_rows) over members'
    /// outputs in `f32`, as a network whose forward passes run in `f32` gives them
    /// ([`Network::forward_latent_grid_f32`](crate::network::Network::forward_latent_grid_f32)).
    /// The default widens them to `f64` and calls the `f64` version; the Gaussian head computes
    /// in `f32` (about half the vector work), to within 2e-6 relative of the `f64` mixture of
    /// the same outputs (its test's tolerance; the error it sees is nearer 3e-8).
    fn log_mean_likelihood_rows_f32(&self, members: &[&[f32]], ys: &[f64], out: &mut [f64]) {
        let wide: Vec<Vec<f64>> = members
            .iter()
            .map(|m| m.iter().map(|&v| f64::from(v)).collect())
            .collect();
        let views: Vec<&[f64]> = wide.iter().map(Vec::as_slice).collect();
        self.log_mean_likelihood_rows(&views, ys, out);
    }
    /// `Σ_r log p(ys[r] | outputs_r)` over `ys.len()` rows of outputs (row-major,
    /// `rows × n_outputs`), with row r's gradient w.r.t. its outputs written into the same
    /// place of `grads`. The default loops over
    /// [`log_likelihood_and_grad`](Likelihood::log_likelihood_and_grad); the Gaussian head runs
    /// vectorised passes.
    fn log_likelihood_and_grad_rows(&self, outputs: &[f64], ys: &[f64], grads: &mut [f64]) -> f64 {
        let k = self.n_outputs();
        if k == 0 {
            return ys.iter().map(|&y| self.log_likelihood::<f64>(&[], y)).sum();
        }
        outputs
            .chunks_exact(k)
            .zip(grads.chunks_exact_mut(k))
            .zip(ys)
            .map(|((o, g), &y)| self.log_likelihood_and_grad(o, y, g))
            .sum()
    }
    /// log p(y | outputs) and its gradient w.r.t. the outputs (written into `grad`).
    /// The default uses one forward-mode pass per output.
    fn log_likelihood_and_grad(&self, outputs: &[f64], y: f64, grad: &mut [f64]) -> f64 {
        let mut duals: Vec<Dual64> = outputs.iter().map(|&o| Dual64::from(o)).collect();
        let mut value = 0.0;
        for j in 0..outputs.len() {
            duals[j].eps = 1.0;
            let lp = self.log_likelihood(&duals, y);
            value = lp.re;
            grad[j] = lp.eps;
            duals[j].eps = 0.0;
        }
        if outputs.is_empty() {
            value = self.log_likelihood::<f64>(outputs, y);
        }
        value
    }
}

/// How a Gaussian outcome's scale is set.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GaussianScale {
    /// σ = min_scale + e^s with s the network's second output.
    Heteroscedastic {
        /// Floor on σ (normalised units).
        min_scale: f64,
    },
    /// σ fixed; the network outputs only μ.
    Fixed {
        /// The scale.
        sigma: f64,
    },
}

/// A Gaussian outcome head. Build with [`Gaussian::heteroscedastic`] or [`Gaussian::fixed`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gaussian {
    /// The scale model.
    pub scale: GaussianScale,
}

impl Gaussian {
    /// y ~ N(μ, (min_scale + e^s)²); default min_scale 0.1 (the paper's throwing head).
    pub fn heteroscedastic() -> Self {
        Gaussian {
            scale: GaussianScale::Heteroscedastic { min_scale: 0.1 },
        }
    }
    /// Sets the floor on σ.
    #[must_use]
    pub fn min_scale(self, min_scale: f64) -> Self {
        Gaussian {
            scale: GaussianScale::Heteroscedastic { min_scale },
        }
    }
    /// y ~ N(μ, σ²) with σ fixed.
    pub fn fixed(sigma: f64) -> Self {
        Gaussian {
            scale: GaussianScale::Fixed { sigma },
        }
    }
    /// Checks the scale parameters.
    pub fn validate(&self) -> Result<(), OutcomeError> {
        match self.scale {
            GaussianScale::Heteroscedastic { min_scale }
                if !(min_scale >= 0.0 && min_scale.is_finite()) =>
            {
                Err(OutcomeError::BadParameter {
                    name: "min_scale",
                    value: min_scale,
                })
            }
            GaussianScale::Fixed { sigma } if !(sigma > 0.0 && sigma.is_finite()) => {
                Err(OutcomeError::BadParameter {
                    name: "sigma",
                    value: sigma,
                })
            }
            _ => Ok(()),
        }
    }
    fn sigma<D: Scalar>(&self, outputs: &[D]) -> D {
        match self.scale {
            GaussianScale::Heteroscedastic { min_scale } => outputs[1].exp() + min_scale,
            GaussianScale::Fixed { sigma } => D::from(sigma),
        }
    }
}

/// A Bernoulli outcome on the network's single output, read as a logit.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Bernoulli;

impl Bernoulli {
    /// y ~ Bernoulli(σ(output)).
    pub fn logits() -> Self {
        Bernoulli
    }
}

/// Rows per block of [`gaussian_mixture_rows`].
const MIXTURE_BLOCK: usize = 16;

/// Rows of `(μ, s)` pairs (at most `B`) as a block of `μ` and one of `s`, zero past the rows
/// given. A whole block copies with fixed indices, which vectorise.
#[inline(always)]
fn split_pairs<const B: usize>(rows: &[f64]) -> ([f64; B], [f64; B]) {
    let (mut mean, mut log_scale) = ([0.0; B], [0.0; B]);
    let (pairs, _) = rows.as_chunks::<2>();
    if let Ok(whole) = <&[[f64; 2]; B]>::try_from(pairs) {
        for l in 0..B {
            (mean[l], log_scale[l]) = (whole[l][0], whole[l][1]);
        }
    } else {
        for (l, pair) in pairs.iter().enumerate() {
            (mean[l], log_scale[l]) = (pair[0], pair[1]);
        }
    }
    (mean, log_scale)
}

/// `Σ_r [−½u_r² − ln σ_r]` and each row's gradient for the heteroscedastic head (rows of
/// `(μ, s)`, `σ = min_scale + e^s`), in blocks: compiled per instruction set, since the fused
/// multiply–adds of [`exp_vectorisable`] are a library call on the baseline target.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn heteroscedastic_rows(min_scale: f64, outputs: &[f64], ys: &[f64], grads: &mut [f64]) -> f64 {
    const BLOCK: usize = 16;
    let mut total = 0.0;
    let blocks = outputs.chunks(2 * BLOCK).zip(grads.chunks_mut(2 * BLOCK));
    for ((o, g), ys) in blocks.zip(ys.chunks(BLOCK)) {
        // Fixed-size blocks (the last padded with rows that add nothing), so that
        // the arithmetic loop has no bounds checks and vectorises.
        let (mean, log_scale) = split_pairs::<BLOCK>(o);
        let mut y = [0.0; BLOCK];
        y[..ys.len()].copy_from_slice(ys);
        let (mut d_mean, mut d_log_scale) = ([0.0; BLOCK], [0.0; BLOCK]);
        let (mut squares, mut sigmas) = ([0.0; BLOCK], [0.0; BLOCK]);
        for r in 0..BLOCK {
            let e = exp_vectorisable(log_scale[r]);
            let sigma = e + min_scale;
            let inv = 1.0 / sigma;
            let u = (y[r] - mean[r]) * inv;
            d_mean[r] = u * inv;
            // d/ds of −½u² − ln σ with dσ/ds = e^s.
            d_log_scale[r] = (u * u - 1.0) * inv * e;
            squares[r] = u * u;
            sigmas[r] = sigma;
        }
        for r in 0..ys.len() {
            g[2 * r] = d_mean[r];
            g[2 * r + 1] = d_log_scale[r];
        }
        let valid = ys.len();
        total += -0.5 * squares[..valid].iter().sum::<f64>() - sum_ln(&sigmas[..valid]);
    }
    total
}

/// The element types the vectorised mixture runs in: `f64`, and `f32` for the outputs of a
/// network whose forward passes run in `f32` (whose outputs carry `f32`'s rounding already).
trait MixtureFloat:
    Copy
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
{
    const ZERO: Self;
    const ONE: Self;
    const NEG_HALF: Self;
    const NEG_INFINITY: Self;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    /// `e^x` in straight-line code that vectorises.
    fn exp_v(self) -> Self;
    /// `ln x`, widened to `f64`: libm's in `f64`, vectorised in `f32`.
    fn ln_f64(self) -> f64;
}

impl MixtureFloat for f64 {
    const ZERO: f64 = 0.0;
    const ONE: f64 = 1.0;
    const NEG_HALF: f64 = -0.5;
    const NEG_INFINITY: f64 = f64::NEG_INFINITY;
    fn from_f64(x: f64) -> f64 {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn exp_v(self) -> f64 {
        exp_vectorisable(self)
    }
    fn ln_f64(self) -> f64 {
        self.ln()
    }
}

impl MixtureFloat for f32 {
    const ZERO: f32 = 0.0;
    const ONE: f32 = 1.0;
    const NEG_HALF: f32 = -0.5;
    const NEG_INFINITY: f32 = f32::NEG_INFINITY;
    fn from_f64(x: f64) -> f32 {
        x as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    #[inline(always)]
    fn exp_v(self) -> f32 {
        exp_vectorisable_f32(self)
    }
    #[inline(always)]
    fn ln_f64(self) -> f64 {
        f64::from(ln_vectorisable_f32(self))
    }
}

/// [`Gaussian::log_mean_likelihood_rows`] in `T`: per block of rows, one pass per member
/// computes `q_m = −½((y − μ_m)/σ_m)²`, `1/σ_m` and the running maximum of `q`; a second adds
/// `e^{q_m − max}/σ_m`; then each row's logarithm (in `T`, widened). All run over
/// fixed-size blocks (the last padded with rows whose results are dropped), so that they
/// vectorise without tails or bounds checks.
#[multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn gaussian_mixture_rows<T: MixtureFloat>(
    scale: GaussianScale,
    members: &[&[T]],
    ys: &[f64],
    out: &mut [f64],
) {
    const B: usize = MIXTURE_BLOCK;
    let rows = ys.len();
    let log_norm = (members.len() as f64).ln() + 0.5 * (2.0 * std::f64::consts::PI).ln();
    let mut q = vec![[T::ZERO; B]; members.len()];
    let mut inv_sigma = vec![[T::ZERO; B]; members.len()];
    // A block of rows of one output, zero past the rows given: whole blocks copy with fixed
    // indices, which vectorise.
    let block_of = |values: &[T]| -> [T; B] {
        <[T; B]>::try_from(values).unwrap_or_else(|_| {
            let mut block = [T::ZERO; B];
            block[..values.len()].copy_from_slice(values);
            block
        })
    };
    let (min_scale, fixed) = match scale {
        GaussianScale::Heteroscedastic { min_scale } => (T::from_f64(min_scale), None),
        GaussianScale::Fixed { sigma } => (T::ZERO, Some(T::from_f64(sigma))),
    };
    for (block, (ys, out)) in ys.chunks(B).zip(out.chunks_mut(B)).enumerate() {
        let (start, len) = (block * B, ys.len());
        let mut y = [T::ZERO; B];
        for (y, &v) in y.iter_mut().zip(ys) {
            *y = T::from_f64(v);
        }
        let mut shift = [T::NEG_INFINITY; B];
        for ((member, q_m), w_m) in members.iter().zip(&mut q).zip(&mut inv_sigma) {
            let mean = block_of(&member[start..start + len]);
            let mut sigma = [T::ONE; B];
            match fixed {
                None => {
                    let log_scale = block_of(&member[rows + start..rows + start + len]);
                    for l in 0..B {
                        sigma[l] = log_scale[l].exp_v() + min_scale;
                    }
                }
                Some(fixed) => sigma = [fixed; B],
            }
            for l in 0..B {
                // One division per term: u by the reciprocal.
                let inv = T::ONE / sigma[l];
                let u = (y[l] - mean[l]) * inv;
                q_m[l] = T::NEG_HALF * u * u;
                w_m[l] = inv;
                shift[l] = if q_m[l] > shift[l] { q_m[l] } else { shift[l] };
            }
        }
        let mut sum = [T::ZERO; B];
        for (q_m, w_m) in q.iter().zip(&inv_sigma) {
            for l in 0..B {
                // A zero-density member adds nothing (and −∞ − −∞ would be NaN).
                let term = w_m[l] * (q_m[l] - shift[l]).exp_v();
                sum[l] = sum[l]
                    + if q_m[l] == T::NEG_INFINITY {
                        T::ZERO
                    } else {
                        term
                    };
            }
        }
        let mut ln_sum = [0.0; B];
        for l in 0..B {
            ln_sum[l] = sum[l].ln_f64();
        }
        for (l, out) in out.iter_mut().enumerate().take(len) {
            let shift = shift[l].to_f64();
            *out = if shift == f64::NEG_INFINITY && !ln_sum[l].is_nan() {
                f64::NEG_INFINITY
            } else {
                shift + ln_sum[l] - log_norm
            };
        }
    }
}

/// `ln[(1/M) Σ_m c_m e^{x_m}]` accumulated in one pass (the running maximum of `x` is the
/// shift that keeps the sum in range; it changes rarely, so each term costs about one
/// exponential).
#[derive(Clone, Copy, Debug)]
struct LogMeanExp {
    shift: f64,
    sum: f64,
    count: usize,
}

impl Default for LogMeanExp {
    fn default() -> Self {
        LogMeanExp {
            shift: f64::NEG_INFINITY,
            sum: 0.0,
            count: 0,
        }
    }
}

impl LogMeanExp {
    /// Adds the term `scale · e^x` (`scale > 0`).
    fn add(&mut self, x: f64, scale: f64) {
        self.count += 1;
        if x > self.shift {
            self.sum = self.sum * (self.shift - x).exp() + scale;
            self.shift = x;
        } else if x == f64::NEG_INFINITY {
            // A zero term; with `shift` also −∞ the subtraction below would give NaN.
        } else {
            // NaN lands here and makes the sum NaN, as it should.
            self.sum += scale * (x - self.shift).exp();
        }
    }
    /// The value; −∞ when every term is zero (or there are none).
    fn value(&self) -> f64 {
        if self.shift == f64::NEG_INFINITY && !self.sum.is_nan() {
            return f64::NEG_INFINITY;
        }
        self.shift + self.sum.ln() - (self.count as f64).ln()
    }
}

impl Likelihood for Gaussian {
    fn n_outputs(&self) -> usize {
        match self.scale {
            GaussianScale::Heteroscedastic { .. } => 2,
            GaussianScale::Fixed { .. } => 1,
        }
    }
    fn log_likelihood<D: Scalar>(&self, outputs: &[D], y: f64) -> D {
        normal_log_density(D::from(y), outputs[0], self.sigma(outputs))
    }
    fn check_outcome(&self, y: f64) -> Result<(), OutcomeError> {
        if y.is_finite() {
            Ok(())
        } else {
            Err(OutcomeError::NotFinite { value: y })
        }
    }
    fn conditional(&self, outputs: &[f64]) -> Conditional {
        Conditional::Gaussian {
            mean: outputs[0],
            std: self.sigma(outputs),
        }
    }
    fn is_continuous(&self) -> bool {
        true
    }
    fn validate(&self) -> Result<(), OutcomeError> {
        Gaussian::validate(self)
    }
    /// With `q_m = −½((y − μ_m)/σ_m)²`, the mixture is `ln Σ_m e^{q_m}/σ_m − ln M − ½ ln 2π`:
    /// scaling each term by `1/σ_m` instead of adding `−ln σ_m` saves a logarithm per member.
    fn log_mean_likelihood(&self, outputs: &[f64], y: f64) -> f64 {
        let mut mixture = LogMeanExp::default();
        for o in outputs.chunks_exact(self.n_outputs()) {
            let sigma = self.sigma(o);
            let u = (y - o[0]) / sigma;
            mixture.add(-0.5 * u * u, sigma.recip());
        }
        mixture.value() - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }
    /// The same mixture as [`log_mean_likelihood`](Likelihood::log_mean_likelihood), shifted by
    /// each row's largest `q_m` (rather than a running one), with a vectorisable exponential.
    fn log_mean_likelihood_rows(&self, members: &[&[f64]], ys: &[f64], out: &mut [f64]) {
        gaussian_mixture_rows(self.scale, members, ys, out);
    }
    /// The same mixture in `f32`, its exponentials and logarithms within 1 ulp of `f32`'s
    /// correctly rounded ones.
    fn log_mean_likelihood_rows_f32(&self, members: &[&[f32]], ys: &[f64], out: &mut [f64]) {
        gaussian_mixture_rows(self.scale, members, ys, out);
    }
    /// Blocks of rows in straight-line code: `e^s` by a polynomial exponential that vectorises
    /// (within 1 ulp of libm's) and `Σ ln σ` as the logarithm of each block's product of
    /// mantissas plus its exponents (one logarithm per block instead of one per row).
    fn log_likelihood_and_grad_rows(&self, outputs: &[f64], ys: &[f64], grads: &mut [f64]) -> f64 {
        let rows = ys.len();
        let k = self.n_outputs();
        let (outputs, grads) = (&outputs[..rows * k], &mut grads[..rows * k]);
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        match self.scale {
            GaussianScale::Fixed { sigma } => {
                let inv = sigma.recip();
                let mut squares = 0.0;
                for ((&mean, g), &y) in outputs.iter().zip(grads.iter_mut()).zip(ys) {
                    let u = (y - mean) * inv;
                    *g = u * inv;
                    squares += u * u;
                }
                -0.5 * squares - rows as f64 * (sigma.ln() + half_ln_2pi)
            }
            GaussianScale::Heteroscedastic { min_scale } => {
                heteroscedastic_rows(min_scale, outputs, ys, grads) - rows as f64 * half_ln_2pi
            }
        }
    }
    fn log_likelihood_and_grad(&self, outputs: &[f64], y: f64, grad: &mut [f64]) -> f64 {
        let sigma = self.sigma(outputs);
        let u = (y - outputs[0]) / sigma;
        grad[0] = u / sigma;
        if let GaussianScale::Heteroscedastic { .. } = self.scale {
            // d/ds of −½u² − ln σ with dσ/ds = e^s = σ − min_scale.
            grad[1] = (u * u - 1.0) / sigma * (sigma - self.min_scale_value());
        }
        normal_log_density(y, outputs[0], sigma)
    }
}

impl Gaussian {
    fn min_scale_value(&self) -> f64 {
        match self.scale {
            GaussianScale::Heteroscedastic { min_scale } => min_scale,
            GaussianScale::Fixed { .. } => 0.0,
        }
    }
}

impl Likelihood for Bernoulli {
    fn n_outputs(&self) -> usize {
        1
    }
    fn log_likelihood<D: Scalar>(&self, outputs: &[D], y: f64) -> D {
        bernoulli_logit_log_prob(outputs[0], y >= 0.5)
    }
    fn check_outcome(&self, y: f64) -> Result<(), OutcomeError> {
        if y == 0.0 || y == 1.0 {
            Ok(())
        } else {
            Err(OutcomeError::NotBinary { value: y })
        }
    }
    fn conditional(&self, outputs: &[f64]) -> Conditional {
        Conditional::Bernoulli {
            p: sigmoid(outputs[0]),
        }
    }
    fn is_continuous(&self) -> bool {
        false
    }
    fn log_likelihood_and_grad(&self, outputs: &[f64], y: f64, grad: &mut [f64]) -> f64 {
        let p = sigmoid(outputs[0]);
        grad[0] = if y >= 0.5 { 1.0 - p } else { -p };
        bernoulli_logit_log_prob(outputs[0], y >= 0.5)
    }
}

/// The built-in outcome heads, as one serialisable type.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "likelihood", rename_all = "snake_case")]
pub enum Outcome {
    /// A Gaussian head.
    Gaussian(Gaussian),
    /// A Bernoulli-on-logits head.
    Bernoulli(Bernoulli),
}

impl From<Gaussian> for Outcome {
    fn from(g: Gaussian) -> Self {
        Outcome::Gaussian(g)
    }
}
impl From<Bernoulli> for Outcome {
    fn from(b: Bernoulli) -> Self {
        Outcome::Bernoulli(b)
    }
}

macro_rules! dispatch {
    ($self:ident, $l:ident => $e:expr) => {
        match $self {
            Outcome::Gaussian($l) => $e,
            Outcome::Bernoulli($l) => $e,
        }
    };
}

impl Likelihood for Outcome {
    fn n_outputs(&self) -> usize {
        dispatch!(self, l => l.n_outputs())
    }
    fn log_likelihood<D: Scalar>(&self, outputs: &[D], y: f64) -> D {
        dispatch!(self, l => l.log_likelihood(outputs, y))
    }
    fn check_outcome(&self, y: f64) -> Result<(), OutcomeError> {
        dispatch!(self, l => l.check_outcome(y))
    }
    fn conditional(&self, outputs: &[f64]) -> Conditional {
        dispatch!(self, l => l.conditional(outputs))
    }
    fn is_continuous(&self) -> bool {
        dispatch!(self, l => l.is_continuous())
    }
    fn validate(&self) -> Result<(), OutcomeError> {
        dispatch!(self, l => Likelihood::validate(l))
    }
    fn log_mean_likelihood(&self, outputs: &[f64], y: f64) -> f64 {
        dispatch!(self, l => l.log_mean_likelihood(outputs, y))
    }
    fn log_mean_likelihood_rows(&self, members: &[&[f64]], ys: &[f64], out: &mut [f64]) {
        dispatch!(self, l => l.log_mean_likelihood_rows(members, ys, out))
    }
    fn log_mean_likelihood_rows_f32(&self, members: &[&[f32]], ys: &[f64], out: &mut [f64]) {
        dispatch!(self, l => l.log_mean_likelihood_rows_f32(members, ys, out))
    }
    fn log_likelihood_and_grad_rows(&self, outputs: &[f64], ys: &[f64], grads: &mut [f64]) -> f64 {
        dispatch!(self, l => l.log_likelihood_and_grad_rows(outputs, ys, grads))
    }
    fn log_likelihood_and_grad(&self, outputs: &[f64], y: f64, grad: &mut [f64]) -> f64 {
        dispatch!(self, l => l.log_likelihood_and_grad(outputs, y, grad))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One head of each kind (and scale model).
    fn every_head() -> [Outcome; 3] {
        [
            Outcome::from(Gaussian::heteroscedastic()),
            Outcome::from(Gaussian::fixed(0.3)),
            Outcome::from(Bernoulli::logits()),
        ]
    }

    /// The one-pass ensemble mixture equals the log-sum-exp of the members' log-likelihoods,
    /// and the Gaussian's logarithm-saving form equals the default.
    #[test]
    fn log_mean_likelihood_is_the_mixture() {
        for head in every_head() {
            let k = head.n_outputs();
            // Members far apart, so the shift changes and some terms are ≪ the largest.
            let outputs: Vec<f64> = (0..5 * k)
                .map(|i| ((i * 7919) % 13) as f64 * 0.7 - 4.0)
                .collect();
            for y in [0.0, 1.0, 2.5] {
                if head.check_outcome(y).is_err() {
                    continue;
                }
                let lps: Vec<f64> = outputs
                    .chunks_exact(k)
                    .map(|o| head.log_likelihood::<f64>(o, y))
                    .collect();
                let want = crate::scalar::log_sum_exp(&lps) - 5f64.ln();
                let got = head.log_mean_likelihood(&outputs, y);
                // Terms summed in another order, scaled instead of shifted: ≈ 1e-15 relative.
                assert!(
                    (got - want).abs() < 1e-12 * want.abs().max(1.0),
                    "{head:?} {y}: {got} vs {want}"
                );
            }
        }
        // Zero-density members contribute nothing; all zero gives −∞; NaN propagates.
        let g = Gaussian::fixed(1.0);
        assert_eq!(
            g.log_mean_likelihood(&[f64::INFINITY], 0.0),
            f64::NEG_INFINITY
        );
        let one = g.log_mean_likelihood(&[0.0], 0.0);
        let two = g.log_mean_likelihood(&[0.0, f64::INFINITY], 0.0);
        assert!((two - (one - 2f64.ln())).abs() < 1e-15);
        assert!(g.log_mean_likelihood(&[f64::NAN, 0.0], 0.0).is_nan());
    }

    /// Four members' outputs (row-major, `rows × k`) over 150 rows, residuals up to a few
    /// scales, with a zero-density member in row 5, an all-zero row 9 and a NaN in row 17; and
    /// outcomes in {0, 1}.
    fn mixture_case(k: usize) -> (Vec<Vec<f64>>, Vec<f64>) {
        let rows = 150;
        let mut members: Vec<Vec<f64>> = (0..4)
            .map(|m| {
                (0..rows * k)
                    .map(|i| (((i + 31 * m) * 7919) % 23) as f64 * 0.3 - 3.0)
                    .collect()
            })
            .collect();
        members[1][5 * k] = f64::INFINITY;
        for member in &mut members {
            member[9 * k] = f64::INFINITY;
        }
        members[2][17 * k] = f64::NAN;
        (members, (0..rows).map(|r| (r % 2) as f64).collect())
    }

    /// A member's outputs output-major (`k × rows`), as the grid pass writes them.
    fn output_major<T: Copy>(member: &[T], k: usize) -> Vec<T> {
        (0..k)
            .flat_map(|j| member.iter().skip(j).step_by(k))
            .copied()
            .collect()
    }

    /// The batched mixture equals the per-row one for every head, over several blocks of rows,
    /// including rows with a zero-density member, an all-zero row and a NaN row.
    #[test]
    fn log_mean_likelihood_rows_equals_per_row() {
        for head in every_head() {
            let k = head.n_outputs();
            let (members, ys) = mixture_case(k);
            let rows = ys.len();
            let by_output: Vec<Vec<f64>> = members.iter().map(|m| output_major(m, k)).collect();
            let views: Vec<&[f64]> = by_output.iter().map(Vec::as_slice).collect();
            let mut got = vec![0.0; rows];
            head.log_mean_likelihood_rows(&views, &ys, &mut got);
            for r in 0..rows {
                let pair: Vec<f64> = members
                    .iter()
                    .flat_map(|m| m[r * k..(r + 1) * k].to_vec())
                    .collect();
                let want = head.log_mean_likelihood(&pair, ys[r]);
                // Shifted by the row maximum instead of a running one, and a 1-ulp exponential:
                // ≈ 1e-15 relative.
                let close = (got[r] - want).abs() <= 1e-12 * want.abs().max(1.0);
                assert!(
                    close || got[r] == want || (got[r].is_nan() && want.is_nan()),
                    "{head:?} row {r}: {} vs {want}",
                    got[r]
                );
            }
        }
    }

    /// The mixture over `f32` outputs equals the `f64` mixture of the same (widened) outputs:
    /// exactly for the heads that widen them (the default), and within `f32`'s rounding for the
    /// Gaussian head, which computes in `f32`; the zero-density, all-zero and NaN rows as in
    /// `f64`.
    #[test]
    fn log_mean_likelihood_rows_f32_equals_the_f64_mixture() {
        for head in every_head() {
            let k = head.n_outputs();
            let (members, ys) = mixture_case(k);
            let rows = ys.len();
            // Output-major values on an f32 grid, so that both versions see the same inputs.
            let members: Vec<Vec<f32>> = members
                .iter()
                .map(|m| output_major(m, k).iter().map(|&v| v as f32).collect())
                .collect();
            let wide: Vec<Vec<f64>> = members
                .iter()
                .map(|m| m.iter().map(|&v| f64::from(v)).collect())
                .collect();
            let (narrow, wide): (Vec<&[f32]>, Vec<&[f64]>) = (
                members.iter().map(Vec::as_slice).collect(),
                wide.iter().map(Vec::as_slice).collect(),
            );
            let (mut got, mut want) = (vec![0.0; rows], vec![0.0; rows]);
            head.log_mean_likelihood_rows_f32(&narrow, &ys, &mut got);
            head.log_mean_likelihood_rows(&wide, &ys, &mut want);
            let in_f32 = matches!(head, Outcome::Gaussian(_));
            for (r, (&g, &w)) in got.iter().zip(&want).enumerate() {
                // In f32: y rounded to f32 (3e-8 relative), then ~10 roundings of 6e-8 in q,
                // 1/σ and the two 1-ulp exponentials, on log-densities of magnitude ≲ 100.
                let tol = if in_f32 { 2e-6 * w.abs().max(1.0) } else { 0.0 };
                assert!(
                    (g - w).abs() <= tol || g == w || (g.is_nan() && w.is_nan()),
                    "{head:?} row {r}: {g} vs {w}"
                );
            }
            if in_f32 {
                assert!(want[5].is_finite() && want[9] == f64::NEG_INFINITY && want[17].is_nan());
            }
        }
    }

    /// The hand-written gradients equal forward mode (the trait's default) for every head.
    #[test]
    fn analytic_gradients_match_forward_mode() {
        #[derive(Clone, Debug)]
        struct ViaDefault<L>(L);
        impl<L: Likelihood> Likelihood for ViaDefault<L> {
            fn n_outputs(&self) -> usize {
                self.0.n_outputs()
            }
            fn log_likelihood<D: Scalar>(&self, o: &[D], y: f64) -> D {
                self.0.log_likelihood(o, y)
            }
            fn check_outcome(&self, y: f64) -> Result<(), OutcomeError> {
                self.0.check_outcome(y)
            }
            fn conditional(&self, o: &[f64]) -> Conditional {
                self.0.conditional(o)
            }
            fn is_continuous(&self) -> bool {
                self.0.is_continuous()
            }
        }
        let heads: Vec<(Outcome, Vec<f64>, f64)> = vec![
            (Gaussian::heteroscedastic().into(), vec![0.3, -0.7], 1.1),
            (Gaussian::fixed(0.4).into(), vec![0.3], -0.2),
            (Bernoulli::logits().into(), vec![1.7], 1.0),
            (Bernoulli::logits().into(), vec![-0.4], 0.0),
        ];
        for (head, out, y) in heads {
            let mut g1 = vec![0.0; out.len()];
            let mut g2 = vec![0.0; out.len()];
            let v1 = head.log_likelihood_and_grad(&out, y, &mut g1);
            let v2 = ViaDefault(head).log_likelihood_and_grad(&out, y, &mut g2);
            assert!((v1 - v2).abs() < 1e-14);
            for (a, b) in g1.iter().zip(&g2) {
                assert!((a - b).abs() < 1e-13, "{head:?}: {a} vs {b}");
            }
        }
    }

    /// The rows form equals the per-row form for every head, over whole and partial blocks,
    /// with log-scales far from 0.
    #[test]
    fn log_likelihood_and_grad_rows_equals_per_row() {
        for head in every_head() {
            let k = head.n_outputs();
            for rows in [1usize, 16, 37] {
                let outputs: Vec<f64> = (0..rows * k)
                    .map(|i| ((i * 7919) % 29) as f64 * 0.5 - 7.0)
                    .collect();
                let ys: Vec<f64> = (0..rows).map(|r| (r % 2) as f64).collect();
                let mut want_g = vec![0.0; rows * k];
                let mut want = 0.0;
                for r in 0..rows {
                    want += head.log_likelihood_and_grad(
                        &outputs[r * k..(r + 1) * k],
                        ys[r],
                        &mut want_g[r * k..(r + 1) * k],
                    );
                }
                let mut got_g = vec![f64::NAN; rows * k];
                let got = head.log_likelihood_and_grad_rows(&outputs, &ys, &mut got_g);
                // e^s within 1 ulp of libm, Σ ln σ regrouped: ~1e-15 relative.
                assert!(
                    (got - want).abs() < 1e-12 * want.abs().max(1.0),
                    "{head:?} {rows}: {got} vs {want}"
                );
                for (a, b) in got_g.iter().zip(&want_g) {
                    assert!(
                        (a - b).abs() < 1e-12 * b.abs().max(1.0),
                        "{head:?}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn heads_validate() {
        assert!(Gaussian::fixed(0.0).validate().is_err());
        assert!(
            Gaussian::heteroscedastic()
                .min_scale(-1.0)
                .validate()
                .is_err()
        );
        assert!(Bernoulli.check_outcome(0.5).is_err());
        assert!(Gaussian::fixed(1.0).check_outcome(f64::NAN).is_err());
    }

    #[test]
    fn conditional_moments_and_cdf() {
        let g = Conditional::Gaussian {
            mean: 1.0,
            std: 2.0,
        };
        assert!((g.cdf(1.0) - 0.5).abs() < 1e-15);
        // statrs 0.19's erfc is accurate to ~1e-11 here (measured 1.4e-11).
        assert!(
            (g.cdf(3.0) - 0.841_344_746_068_542_9).abs() < 1e-10,
            "{}",
            g.cdf(3.0)
        );
        let b = Conditional::Bernoulli { p: 0.3 };
        assert!((b.variance() - 0.21).abs() < 1e-15);
        assert!((b.log_density(1.0) - 0.3f64.ln()).abs() < 1e-15);
        assert_eq!(
            g.affine(2.0, 3.0),
            Conditional::Gaussian {
                mean: 5.0,
                std: 6.0
            }
        );
    }
}
