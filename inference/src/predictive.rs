//! The posterior predictive as a true mixture over ensemble members × latent samples or
//! weighted particles: p(y | X, a, D) ≈ Σ_m Σ_s w_s p(y | X, a, z_s, θ_m) / M.
//!
//! (Averaging raw network outputs — means and log-scales — is not a mixture; ofm never does it.)

use ofm_dsl::model::{DataError, Model, Transition};
use ofm_dsl::network::Network;
use ofm_dsl::outcome::{Conditional, Likelihood};
use ofm_dsl::scalar::log_sum_exp;
use serde::{Deserialize, Serialize};

/// Weighted latent values of one object: `points` row-major `len × dim`, normalised `weights`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WeightedLatents {
    /// Latent dimension.
    pub dim: usize,
    /// Row-major points.
    pub points: Vec<f64>,
    /// Normalised weights, one per point.
    pub weights: Vec<f64>,
}

impl WeightedLatents {
    /// Equally weighted points.
    pub fn uniform(dim: usize, points: Vec<f64>) -> Self {
        let n = points.len().checked_div(dim).unwrap_or(1);
        WeightedLatents {
            dim,
            points,
            weights: vec![1.0 / n as f64; n],
        }
    }
    /// Number of points.
    pub fn len(&self) -> usize {
        self.weights.len()
    }
    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.weights.is_empty()
    }
    /// Point `i`.
    pub fn point(&self, i: usize) -> &[f64] {
        &self.points[i * self.dim..(i + 1) * self.dim]
    }
    /// Weighted mean.
    pub fn mean(&self) -> Vec<f64> {
        let mut m = vec![0.0; self.dim];
        for i in 0..self.len() {
            for (j, v) in self.point(i).iter().enumerate() {
                m[j] += self.weights[i] * v;
            }
        }
        m
    }
    /// Weighted marginal variances.
    pub fn variance(&self) -> Vec<f64> {
        let m = self.mean();
        let mut v = vec![0.0; self.dim];
        for i in 0..self.len() {
            for (j, x) in self.point(i).iter().enumerate() {
                v[j] += self.weights[i] * (x - m[j]).powi(2);
            }
        }
        v
    }
    /// Effective sample size 1/Σw².
    pub fn ess(&self) -> f64 {
        1.0 / self.weights.iter().map(|w| w * w).sum::<f64>()
    }
}

/// A finite mixture of outcome conditionals with normalised weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mixture {
    /// Components.
    pub components: Vec<Conditional>,
    /// Normalised weights.
    pub weights: Vec<f64>,
}

impl Mixture {
    /// E\[y\].
    pub fn mean(&self) -> f64 {
        self.components
            .iter()
            .zip(&self.weights)
            .map(|(c, w)| w * c.mean())
            .sum()
    }
    /// Var\[y\] by the law of total variance.
    pub fn variance(&self) -> f64 {
        let mean = self.mean();
        self.components
            .iter()
            .zip(&self.weights)
            .map(|(c, w)| w * (c.variance() + (c.mean() - mean).powi(2)))
            .sum()
    }
    /// log p(y), stable.
    pub fn log_density(&self, y: f64) -> f64 {
        let terms: Vec<f64> = self
            .components
            .iter()
            .zip(&self.weights)
            .filter(|(_, w)| **w > 0.0)
            .map(|(c, w)| w.ln() + c.log_density(y))
            .collect();
        log_sum_exp(&terms)
    }
    /// P(Y ≤ y).
    pub fn cdf(&self, y: f64) -> f64 {
        self.components
            .iter()
            .zip(&self.weights)
            .map(|(c, w)| w * c.cdf(y))
            .sum()
    }
    /// The q-quantile (q ∈ (0, 1)): bisection on the CDF to 1e-10 of the bracket for continuous
    /// outcomes; 0 or 1 for binary ones.
    pub fn quantile(&self, q: f64) -> f64 {
        if let Some(Conditional::Bernoulli { .. }) = self.components.first() {
            return if self.cdf(0.0) >= q { 0.0 } else { 1.0 };
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for c in &self.components {
            let s = c.variance().sqrt();
            lo = lo.min(c.mean() - 12.0 * s);
            hi = hi.max(c.mean() + 12.0 * s);
        }
        if !(lo.is_finite() && hi.is_finite()) {
            return f64::NAN;
        }
        let tol = 1e-10 * (hi - lo).max(1e-300);
        while hi - lo > tol {
            let mid = 0.5 * (lo + hi);
            if self.cdf(mid) < q {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }
    /// P(y = 1) for a binary outcome (the mixture mean).
    pub fn prob(&self) -> f64 {
        self.mean()
    }
}

/// Latent values for the objects of a transition other than the one being adapted: their
/// posterior means (others fixed; DESIGN §4 allows fixed or marginalised).
///
/// # Panics
/// If an id other than `new_object` has no posterior in the model; [`predictive`] checks this
/// and returns an error instead.
pub fn fixed_latents<N: Network, L: Likelihood>(
    model: &Model<N, L>,
    t: &Transition,
    new_object: usize,
    z_new: &[f64],
) -> Vec<f64> {
    let d = model.latent_dim();
    let mut z = Vec::with_capacity(t.objects.len() * d);
    for &id in &t.objects {
        if id == new_object {
            z.extend_from_slice(z_new);
        } else {
            z.extend_from_slice(model.posteriors()[id].mean());
        }
    }
    z
}

/// The posterior predictive for transition `t`, with the new object's latent distributed as
/// `latents` and any other object at its posterior mean.
///
/// `new_object` is the id the new object has in `t.objects`. Every (member, point) pair is one
/// component with weight w_s / M. Errors if the transition does not fit the model or names an
/// object that is neither `new_object` nor a training object with a posterior.
pub fn predictive<N: Network, L: Likelihood>(
    model: &Model<N, L>,
    t: &Transition,
    new_object: usize,
    latents: &WeightedLatents,
) -> Result<Mixture, DataError> {
    let known = model.posteriors().len();
    model.check_transition(0, t, None)?;
    if let Some(&id) = t
        .objects
        .iter()
        .find(|&&id| id != new_object && id >= known)
    {
        return Err(DataError::UnknownObject {
            index: 0,
            id,
            known,
        });
    }
    let m = model.n_members();
    let mut batch = model.batch();
    for s in 0..latents.len() {
        let z = fixed_latents(model, t, new_object, latents.point(s));
        model.push_sample(&mut batch, t, &z);
    }
    let n_out = model.io().outputs;
    let mut out = Vec::new();
    let mut components = Vec::with_capacity(m * latents.len());
    let mut weights = Vec::with_capacity(m * latents.len());
    for member in 0..m {
        model
            .net()
            .forward_batch(model.member_params(member), &batch, &mut out);
        for s in 0..latents.len() {
            components.push(model.conditional_from_outputs(&out[s * n_out..(s + 1) * n_out]));
            weights.push(latents.weights[s] / m as f64);
        }
    }
    Ok(Mixture {
        components,
        weights,
    })
}
