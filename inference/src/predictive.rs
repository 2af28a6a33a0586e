//! The posterior predictive as a true mixture over ensemble members × latent samples or
//! weighted particles: p(y | X, a, D) ≈ Σ_m Σ_s w_s p(y | X, a, z_s, θ_m) / M.
//!
//! (Averaging raw network outputs — means and log-scales — is not a mixture; ofm never does it.)

use ofm_dsl::model::{DataError, Model, Transition};
use ofm_dsl::network::Network;
use ofm_dsl::outcome::{Conditional, Likelihood};
use ofm_dsl::scalar::log_sum_exp;
use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, Normal};

/// The most CDF evaluations of [`Mixture::quantile`], a safety net: a Newton step is taken
/// only if it at least halves the step before it, and a bisection halves the bracket, so the
/// search ends long before (in the tests: 3 for a Gaussian, 5–17 for 2560 components, at most
/// 36 where the CDF is flat at q; bisection alone takes 34).
const QUANTILE_EVALUATIONS: usize = 200;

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
    /// The q-quantile (q ∈ (0, 1)): the least y with P(Y ≤ y) ≥ q, to within 1e-10 of the
    /// width of every component's mean ± 12 s.d.; 0 or 1 for binary outcomes.
    ///
    /// For continuous outcomes, Newton's method on the CDF from the quantile of a Gaussian with
    /// the mixture's mean and variance, inside a bracket (that interval at first) that each
    /// evaluation narrows. A Newton step that would leave the bracket or not halve
    /// the step before it is replaced by bisection (a mixture's CDF can be flat between its
    /// modes). Where Newton settles, the CDF is evaluated a tolerance either side: if it
    /// crosses q there, that is the quantile; if not (a flat stretch at q), bisection finds
    /// the stretch's left end. Near-Gaussian mixtures take a handful of evaluations where
    /// bisection alone takes 34.
    pub fn quantile(&self, q: f64) -> f64 {
        self.quantile_and_evaluations(q).0
    }

    /// [`quantile`](Mixture::quantile) and the number of CDF evaluations it took.
    fn quantile_and_evaluations(&self, q: f64) -> (f64, usize) {
        if let Some(Conditional::Bernoulli { .. }) = self.components.first() {
            return (if self.cdf(0.0) >= q { 0.0 } else { 1.0 }, 1);
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for c in &self.components {
            let s = c.variance().sqrt();
            lo = lo.min(c.mean() - 12.0 * s);
            hi = hi.max(c.mean() + 12.0 * s);
        }
        if !(lo.is_finite() && hi.is_finite()) {
            return (f64::NAN, 0);
        }
        let tol = 1e-10 * (hi - lo).max(1e-300);
        let mut b = Bracket {
            lo,
            hi,
            evaluations: 0,
        };
        let gaussian = self.mean() + self.variance().sqrt() * Normal::standard().inverse_cdf(q);
        let mut x = if gaussian > lo && gaussian < hi {
            gaussian
        } else {
            0.5 * (lo + hi)
        };
        let mut last_step = hi - lo;
        while b.width() > tol && b.evaluations < QUANTILE_EVALUATIONS {
            let (cdf, density) = b.narrow(self, x, q);
            let newton = x - (cdf - q) / density;
            let step = (newton - x).abs();
            if step <= tol {
                // Settled: the quantile if the CDF crosses q within a tolerance of it.
                b.narrow(self, newton - tol, q);
                b.narrow(self, newton + tol, q);
                if b.width() <= 2.0 * tol {
                    return (newton, b.evaluations);
                }
                break;
            }
            let next = if newton > b.lo && newton < b.hi && step <= 0.5 * last_step {
                newton
            } else {
                b.middle()
            };
            last_step = (next - x).abs();
            x = next;
        }
        while b.width() > tol && b.evaluations < QUANTILE_EVALUATIONS {
            b.narrow(self, b.middle(), q);
        }
        (b.middle(), b.evaluations)
    }

    /// P(Y ≤ y) and the density at `y`, in one pass over the components.
    fn cdf_and_density(&self, y: f64) -> (f64, f64) {
        let (mut cdf, mut density) = (0.0, 0.0);
        for (c, w) in self.components.iter().zip(&self.weights) {
            cdf += w * c.cdf(y);
            density += w * c.log_density(y).exp();
        }
        (cdf, density)
    }
    /// P(y = 1) for a binary outcome (the mixture mean).
    pub fn prob(&self) -> f64 {
        self.mean()
    }
}

/// The search interval of [`Mixture::quantile`]: P(Y ≤ lo) < q ≤ P(Y ≤ hi).
struct Bracket {
    lo: f64,
    hi: f64,
    evaluations: usize,
}

impl Bracket {
    fn width(&self) -> f64 {
        self.hi - self.lo
    }

    fn middle(&self) -> f64 {
        0.5 * (self.lo + self.hi)
    }

    /// Evaluates the CDF and density at `x` and moves the end of the bracket on x's side.
    fn narrow(&mut self, mixture: &Mixture, x: f64, q: f64) -> (f64, f64) {
        self.evaluations += 1;
        let (cdf, density) = mixture.cdf_and_density(x);
        if cdf < q {
            self.lo = self.lo.max(x);
        } else {
            self.hi = self.hi.min(x);
        }
        (cdf, density)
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

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussians(parts: &[(f64, f64, f64)]) -> Mixture {
        let total: f64 = parts.iter().map(|p| p.2).sum();
        Mixture {
            components: parts
                .iter()
                .map(|&(mean, std, _)| Conditional::Gaussian { mean, std })
                .collect(),
            weights: parts.iter().map(|p| p.2 / total).collect(),
        }
    }

    /// The reference: plain bisection on the CDF over the same bracket to 1e-12 of its width.
    fn bisection(m: &Mixture, q: f64) -> (f64, f64) {
        let lo = m
            .components
            .iter()
            .map(|c| c.mean() - 12.0 * c.variance().sqrt());
        let hi = m
            .components
            .iter()
            .map(|c| c.mean() + 12.0 * c.variance().sqrt());
        let (mut lo, mut hi) = (
            lo.fold(f64::INFINITY, f64::min),
            hi.fold(f64::MIN, f64::max),
        );
        let width = hi - lo;
        while hi - lo > 1e-12 * width {
            let mid = 0.5 * (lo + hi);
            if m.cdf(mid) < q {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        (0.5 * (lo + hi), width)
    }

    const LEVELS: [f64; 9] = [1e-6, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 1.0 - 1e-6];

    /// One Gaussian: its closed-form quantile, in a few evaluations (the start is exact up to
    /// the inverse CDF's own error).
    #[test]
    fn a_gaussians_quantiles_are_its_closed_form_ones() {
        let m = gaussians(&[(1.5, 0.3, 1.0)]);
        for q in LEVELS {
            let (x, evaluations) = m.quantile_and_evaluations(q);
            let exact = 1.5 + 0.3 * Normal::standard().inverse_cdf(q);
            // 1e-10 of the bracket (7.2 wide) bounds the last step; the error is far smaller.
            assert!((x - exact).abs() < 1e-9, "q {q}: {x} vs {exact}");
            assert!(evaluations <= 4, "q {q}: {evaluations} evaluations");
        }
    }

    /// Mixtures whose CDF is flat between modes, whose scales differ by 10⁴, or whose
    /// components all but coincide: the quantiles of bisection, to 1e-10 of the bracket's
    /// width (the tolerance both searches share), and far fewer evaluations than the cap.
    #[test]
    fn mixture_quantiles_equal_bisections() {
        let cases = [
            gaussians(&[(-5.0, 0.1, 0.5), (5.0, 0.1, 0.5)]),
            gaussians(&[(-5.0, 0.1, 0.3), (0.0, 0.01, 0.2), (40.0, 1.0, 0.5)]),
            gaussians(&[(0.0, 1e-3, 0.9), (0.0, 10.0, 0.1)]),
            gaussians(&[(0.3, 0.2, 0.25), (0.31, 0.21, 0.25), (0.29, 0.19, 0.5)]),
            gaussians(
                &(0..2560)
                    .map(|i| {
                        let u = (i as f64 * 0.618_034).fract();
                        (u - 0.5, 0.05 + 0.1 * u, 1.0 + u)
                    })
                    .collect::<Vec<_>>(),
            ),
        ];
        for (case, m) in cases.iter().enumerate() {
            for q in LEVELS {
                let (x, evaluations) = m.quantile_and_evaluations(q);
                let (want, width) = bisection(m, q);
                assert!(
                    (x - want).abs() <= 2e-10 * width,
                    "case {case} q {q}: {x} vs {want}"
                );
                assert!(
                    evaluations < 60,
                    "case {case} q {q}: {evaluations} evaluations"
                );
            }
        }
    }

    #[test]
    fn binary_quantiles_are_zero_or_one() {
        let m = Mixture {
            components: vec![
                Conditional::Bernoulli { p: 0.2 },
                Conditional::Bernoulli { p: 0.6 },
            ],
            weights: vec![0.5, 0.5],
        };
        // P(y = 0) = 0.6.
        assert_eq!(m.quantile(0.5), 0.0);
        assert_eq!(m.quantile(0.7), 1.0);
    }
}
