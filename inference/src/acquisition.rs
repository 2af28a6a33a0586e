//! Information gain about a new object's latent (paper Eq. 3) and the ensemble-disagreement
//! BALD of a model without latents.
//!
//! For a candidate experiment (X, a) the posterior predictive is a mixture over *hypotheses*
//! `g` (the points of the latent posterior, VI samples or weighted SMC particles) and, inside
//! each hypothesis, over *ensemble members* `k`:
//!
//! ```text
//! p(y | X, a, D) = Σ_g W_g Σ_k v_k p(y | X, a, z_g, θ_k)
//! ```
//!
//! and the information gain is the mutual information between y and the hypothesis index,
//!
//! ```text
//! I(z'; y | a, X, D) = H[p(y | a, X, D)] − Σ_g W_g H[Σ_k v_k p(y | a, X, z_g, θ_k)],
//! ```
//!
//! both terms marginalising the ensemble (a [`GroupedMixture`] with hypotheses as groups and
//! members within). Swapping the roles — members as groups, latent points within — gives the
//! ensemble-disagreement BALD `I(y; θ) = H[mean_m p_m] − mean_m H[p_m]` that the no-latent
//! baseline acquires by ([`InformationTarget::Members`]).
//!
//! **Estimators.** Bernoulli outcomes: both entropies in closed form, from log-probabilities
//! with log-sum-exp ([`GainMethod::Exact`]). Gaussian outcomes: the mixture entropy has no
//! closed form, so [`information_gain`] returns
//!
//! * a Monte Carlo estimate with its standard error: draws `(g, k, y)` from the joint
//!   (groups stratified, `y = μ_gk + σ_gk ε`), averaging `log p(y | g) − log p(y)`, an unbiased
//!   estimate of the mutual information given exact log-densities. The reported standard error
//!   accounts for the stratification by merging adjacent strata in pairs (conservative: the
//!   true strata are finer). The draws are a [`McPlan`] fixed per belief (common random
//!   numbers), so differences between candidates are not swamped by independent noise and the
//!   estimate is a smooth function of the action (gradient refinement in [`crate::design`]).
//!   A negative estimate (noise around a true value near 0; the mutual information is never
//!   negative) is clamped at 0 and flagged in [`InformationGain::clamped`], with the unclamped
//!   value kept in [`InformationGain::raw`];
//! * deterministic bounds: Kolchinsky & Tracey (2017) pairwise-distance bounds on each mixture
//!   entropy — the Bhattacharyya distance gives a lower bound, the KL divergence an upper bound
//!   (further capped by the moment-matched Gaussian, the maximum-entropy density of that
//!   variance) — combined as `lower = H_lo[p(y)] − Σ W_g H_up[p(y|g)]` and
//!   `upper = H_up[p(y)] − Σ W_g H_lo[p(y|g)]`. Pairwise bounds cost `O(n²)` in the number of
//!   components; above [`EntropySettings::pairwise_limit`] the marginal uses the `O(n)` bounds
//!   `Σ w_i H_i ≤ H ≤ H_Gauss` instead ([`BoundKind::MomentMatched`]).
//!
//! The moment-matched Gaussian alone (only an upper bound) is never used as the estimate. With
//! weighted particles the weights enter everywhere; a weighted set and the equally weighted set
//! that repeats each point in proportion to its weight give the same value.
//!
//! Everything is in raw outcome units (the information is invariant to the model's affine
//! outcome normalisation anyway).
//!
//! ```
//! use ofm_inference::acquisition::{
//!     Component, EntropySettings, GroupedMixture, McPlan, information_gain,
//! };
//!
//! // Two equally likely hypotheses about an object predict P(y = 1) = 0.9 and 0.1: observing
//! // y is worth I = H(½) − H(0.9) nats about which one is true.
//! let b = |p: f64| Component::Bernoulli { log_p: p.ln(), log_q: (1.0 - p).ln() };
//! let mix = GroupedMixture::new(&[0.5, 0.5], &[1.0], vec![b(0.9), b(0.1)])?;
//! let plan = McPlan::for_mixture(&mix, 1, 0)?; // unused for binary outcomes
//! let ig = information_gain(&mix, &plan, &EntropySettings::default())?;
//! let h = |p: f64| -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
//! assert!((ig.estimate - (2f64.ln() - h(0.9))).abs() < 1e-15);
//! assert_eq!((ig.lower, ig.upper, ig.std_error), (ig.estimate, ig.estimate, 0.0));
//!
//! // Gaussian outcomes: a Monte Carlo estimate with its standard error, and bounds.
//! let g = |mean: f64| Component::Gaussian { mean, std: 1.0 };
//! let mix = GroupedMixture::new(&[0.5, 0.5], &[1.0], vec![g(-1.0), g(1.0)])?;
//! let plan = McPlan::for_mixture(&mix, 4000, 7)?;
//! let ig = information_gain(&mix, &plan, &EntropySettings::default())?;
//! assert!(ig.lower <= ig.upper && ig.upper <= 2f64.ln());
//! assert!(ig.std_error < 0.01);
//! # Ok::<(), ofm_inference::acquisition::AcquisitionError>(())
//! ```

use crate::predictive::{Mixture, WeightedLatents, fixed_latents};
use crate::smc::Weights;
use crate::smc::resampling::systematic;
use ofm_dsl::distributions::normal_log_density;
use ofm_dsl::model::{DataError, Model, Normalisation, Transition};
use ofm_dsl::network::{Network, Sample};
use ofm_dsl::outcome::{Conditional, Likelihood};
use ofm_dsl::scalar::{Scalar, log_sum_exp, log_sum_exp_generic};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// Why an acquisition quantity could not be computed. Variants carry the offending values.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum AcquisitionError {
    /// Nothing to work on (no components, no points, no candidates).
    #[error("empty {what}")]
    Empty {
        /// What is empty.
        what: &'static str,
    },
    /// A weight is negative or not finite, or all weights are zero.
    #[error("{what} weight {index} is {value}")]
    BadWeight {
        /// Which weights.
        what: &'static str,
        /// Index of the offending weight (the count when all are zero).
        index: usize,
        /// The value (the sum when all are zero).
        value: f64,
    },
    /// Sizes disagree.
    #[error("{what}: expected {expected}, found {found}")]
    Shape {
        /// What disagrees.
        what: &'static str,
        /// Expected size.
        expected: usize,
        /// Size found.
        found: usize,
    },
    /// A mixture mixes Gaussian and Bernoulli components.
    #[error("component {index} is {found}, the mixture's first is {expected}")]
    MixedKinds {
        /// Offending component.
        index: usize,
        /// The first component's kind.
        expected: &'static str,
        /// This component's kind.
        found: &'static str,
    },
    /// The latent points do not have the model's latent dimension.
    #[error("latent points have dimension {found}, the model {expected}")]
    LatentDimension {
        /// The model's latent dimension.
        expected: usize,
        /// The points' dimension.
        found: usize,
    },
    /// An ensemble (member-disagreement) belief was asked of a model with latents.
    #[error("the model has {latent_dim} latent dimensions; an ensemble belief needs none")]
    NotLatentFree {
        /// The model's latent dimension.
        latent_dim: usize,
    },
    /// The candidate transition does not fit the model.
    #[error("candidate transition: {0}")]
    Data(DataError),
    /// A transition names an object other than the new one that has no trained posterior.
    #[error("object {id} has no posterior (the model has {known}) and is not the new object")]
    UnknownObject {
        /// The id.
        id: usize,
        /// Number of objects with posteriors.
        known: usize,
    },
    /// A predictive component is not finite (a network output or a scale).
    #[error("component (group {group}, within {within}) has {what} = {value}")]
    NonFinite {
        /// Group index.
        group: usize,
        /// Index within the group.
        within: usize,
        /// Which parameter.
        what: &'static str,
        /// The value.
        value: f64,
    },
    /// The likelihood's conditional is Gaussian but its log-density is not a Gaussian in y.
    #[error("the likelihood declares N({mean}, {std}²) but its log-density is not Gaussian in y")]
    NotGaussian {
        /// Declared mean.
        mean: f64,
        /// Declared standard deviation.
        std: f64,
    },
    /// Conditioning on an outcome left every hypothesis with zero weight.
    #[error("no hypothesis has positive likelihood for the outcome {outcome}")]
    Degenerate {
        /// The outcome conditioned on.
        outcome: f64,
    },
    /// A Monte Carlo plan drawn for another mixture shape.
    #[error("plan drawn for {plan_groups}×{plan_within} components, mixture is {groups}×{within}")]
    PlanMismatch {
        /// Groups of the plan.
        plan_groups: usize,
        /// Within-group components of the plan.
        plan_within: usize,
        /// Groups of the mixture.
        groups: usize,
        /// Within-group components of the mixture.
        within: usize,
    },
    /// A setting is out of range.
    #[error("invalid setting {name} = {value}: {reason}")]
    Setting {
        /// Setting.
        name: &'static str,
        /// Value.
        value: f64,
        /// Valid range.
        reason: &'static str,
    },
}

/// One predictive component over any scalar: a Gaussian, or a Bernoulli kept as the two
/// log-probabilities (stable at extreme logits).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Component<D = f64> {
    /// N(mean, std²), raw outcome units.
    Gaussian {
        /// Mean.
        mean: D,
        /// Standard deviation.
        std: D,
    },
    /// Bernoulli with `log P(y = 1) = log_p`, `log P(y = 0) = log_q`.
    Bernoulli {
        /// log P(y = 1).
        log_p: D,
        /// log P(y = 0).
        log_q: D,
    },
}

impl<D: Scalar> Component<D> {
    fn kind(&self) -> &'static str {
        match self {
            Component::Gaussian { .. } => "Gaussian",
            Component::Bernoulli { .. } => "Bernoulli",
        }
    }

    /// log p(y).
    pub fn log_density(&self, y: D) -> D {
        match *self {
            Component::Gaussian { mean, std } => normal_log_density(y, mean, std),
            Component::Bernoulli { log_p, log_q } => {
                if y.re() >= 0.5 {
                    log_p
                } else {
                    log_q
                }
            }
        }
    }
}

impl Component<f64> {
    /// From an outcome conditional.
    pub fn from_conditional(c: &Conditional) -> Self {
        match *c {
            Conditional::Gaussian { mean, std } => Component::Gaussian { mean, std },
            Conditional::Bernoulli { p } => Component::Bernoulli {
                log_p: p.ln(),
                log_q: (-p).ln_1p(),
            },
        }
    }

    /// As an outcome conditional.
    pub fn to_conditional(&self) -> Conditional {
        match *self {
            Component::Gaussian { mean, std } => Conditional::Gaussian { mean, std },
            Component::Bernoulli { log_p, .. } => Conditional::Bernoulli { p: log_p.exp() },
        }
    }
}

/// `x ln x` from `ln x`, with `0 ln 0 = 0`.
fn xlogx<D: Scalar>(lx: D) -> D {
    if lx.re() == f64::NEG_INFINITY {
        D::zero()
    } else {
        lx.exp() * lx
    }
}

/// Entropy of a Bernoulli from its two log-probabilities.
fn bernoulli_entropy<D: Scalar>(log_p: D, log_q: D) -> D {
    -(xlogx(log_p) + xlogx(log_q))
}

/// Differential entropy of N(·, std²).
fn gaussian_entropy(std: f64) -> f64 {
    0.5 * (1.0 + LN_2PI) + std.ln()
}

/// Which variable the information is about.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InformationTarget {
    /// The new object's latent (Eq. 3): groups are latent points, members mixed within.
    #[default]
    Latent,
    /// The ensemble member (BALD over θ): groups are members, latent points mixed within.
    Members,
}

/// Validates weights and returns them normalised.
fn normalised(what: &'static str, w: &[f64]) -> Result<Vec<f64>, AcquisitionError> {
    if w.is_empty() {
        return Err(AcquisitionError::Empty { what });
    }
    if let Some((index, &value)) = w
        .iter()
        .enumerate()
        .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
    {
        return Err(AcquisitionError::BadWeight { what, index, value });
    }
    let sum: f64 = w.iter().sum();
    if !(sum > 0.0 && sum.is_finite()) {
        return Err(AcquisitionError::BadWeight {
            what,
            index: w.len(),
            value: sum,
        });
    }
    Ok(w.iter().map(|v| v / sum).collect())
}

/// A predictive mixture organised by hypothesis: component `(g, k)` has weight `W_g · v_k`.
///
/// The information quantities are about the group index `g`.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupedMixture<D = f64> {
    group_weights: Vec<f64>,
    within_weights: Vec<f64>,
    components: Vec<Component<D>>,
}

impl<D: Scalar> GroupedMixture<D> {
    /// A mixture of `group_weights.len() × within_weights.len()` components, row-major by
    /// group. Weights must be finite and non-negative with a positive sum (they are
    /// normalised); all components must be of one kind.
    pub fn new(
        group_weights: &[f64],
        within_weights: &[f64],
        components: Vec<Component<D>>,
    ) -> Result<Self, AcquisitionError> {
        let group_weights = normalised("group", group_weights)?;
        let within_weights = normalised("within-group", within_weights)?;
        let n = group_weights.len() * within_weights.len();
        if components.len() != n {
            return Err(AcquisitionError::Shape {
                what: "components (groups × within)",
                expected: n,
                found: components.len(),
            });
        }
        let first = components[0].kind();
        if let Some((index, c)) = components
            .iter()
            .enumerate()
            .find(|(_, c)| c.kind() != first)
        {
            return Err(AcquisitionError::MixedKinds {
                index,
                expected: first,
                found: c.kind(),
            });
        }
        for (i, c) in components.iter().enumerate() {
            let (what, value) = match *c {
                Component::Gaussian { mean, std } => {
                    if !mean.re().is_finite() {
                        ("mean", mean.re())
                    } else if !(std.re() > 0.0 && std.re().is_finite()) {
                        ("std", std.re())
                    } else {
                        continue;
                    }
                }
                Component::Bernoulli { log_p, log_q } => {
                    if log_p.re().is_nan() || log_p.re() > 0.0 {
                        ("log_p", log_p.re())
                    } else if log_q.re().is_nan() || log_q.re() > 0.0 {
                        ("log_q", log_q.re())
                    } else {
                        continue;
                    }
                }
            };
            return Err(AcquisitionError::NonFinite {
                group: i / within_weights.len(),
                within: i % within_weights.len(),
                what,
                value,
            });
        }
        Ok(GroupedMixture {
            group_weights,
            within_weights,
            components,
        })
    }

    /// Number of groups (hypotheses).
    pub fn n_groups(&self) -> usize {
        self.group_weights.len()
    }
    /// Components per group.
    pub fn n_within(&self) -> usize {
        self.within_weights.len()
    }
    /// Normalised group weights W_g.
    pub fn group_weights(&self) -> &[f64] {
        &self.group_weights
    }
    /// Normalised within-group weights v_k.
    pub fn within_weights(&self) -> &[f64] {
        &self.within_weights
    }
    /// Component `(g, k)`.
    pub fn component(&self, g: usize, k: usize) -> &Component<D> {
        &self.components[g * self.n_within() + k]
    }
    /// All components, row-major by group.
    pub fn components(&self) -> &[Component<D>] {
        &self.components
    }
    /// Whether the outcome is binary.
    pub fn is_bernoulli(&self) -> bool {
        matches!(self.components[0], Component::Bernoulli { .. })
    }

    /// log p(y | g) for every group.
    pub fn group_log_densities(&self, y: D) -> Vec<D> {
        let k_n = self.n_within();
        (0..self.n_groups())
            .map(|g| {
                let terms: Vec<D> = (0..k_n)
                    .filter(|&k| self.within_weights[k] > 0.0)
                    .map(|k| self.component(g, k).log_density(y) + self.within_weights[k].ln())
                    .collect();
                log_sum_exp_generic(&terms)
            })
            .collect()
    }
}

impl GroupedMixture<f64> {
    /// The flat mixture Σ_g Σ_k W_g v_k p_gk.
    pub fn marginal(&self) -> Mixture {
        let k_n = self.n_within();
        let mut weights = Vec::with_capacity(self.components.len());
        for g in 0..self.n_groups() {
            for k in 0..k_n {
                weights.push(self.group_weights[g] * self.within_weights[k]);
            }
        }
        Mixture {
            components: self.components.iter().map(|c| c.to_conditional()).collect(),
            weights,
        }
    }

    /// Group `g`'s mixture Σ_k v_k p_gk.
    pub fn group(&self, g: usize) -> Mixture {
        let k_n = self.n_within();
        Mixture {
            components: self.components[g * k_n..(g + 1) * k_n]
                .iter()
                .map(|c| c.to_conditional())
                .collect(),
            weights: self.within_weights.clone(),
        }
    }
}

/// How mixture entropies of Gaussian outcomes are estimated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EntropySettings {
    /// Monte Carlo draws per estimate (default 256).
    pub mc_draws: usize,
    /// Largest number of marginal components for which the O(n²) pairwise bounds are computed
    /// (default 400); larger mixtures get the O(n) moment-matched / concavity bounds.
    pub pairwise_limit: usize,
}

impl Default for EntropySettings {
    fn default() -> Self {
        EntropySettings {
            mc_draws: 256,
            pairwise_limit: 400,
        }
    }
}

/// How an information value was computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainMethod {
    /// Closed form (Bernoulli outcomes, or a single hypothesis).
    Exact,
    /// Monte Carlo over the given number of draws.
    MonteCarlo {
        /// Draws.
        draws: usize,
    },
}

/// Which bounds accompany a value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoundKind {
    /// The value is exact; `lower = upper = estimate`.
    Exact,
    /// Kolchinsky–Tracey pairwise bounds (Bhattacharyya lower, KL upper) on every entropy.
    Pairwise,
    /// The marginal entropy had more than the pairwise limit of components and got the O(n)
    /// bounds (concavity lower, moment-matched Gaussian upper); each group's entropy got the
    /// pairwise bounds if it had at most the limit of components, else the O(n) ones too.
    MomentMatched,
}

/// An information value (nats) with its error.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct InformationGain {
    /// The estimate, clamped at 0.
    pub estimate: f64,
    /// The estimate before clamping (negative only through Monte Carlo noise or rounding).
    pub raw: f64,
    /// Standard error of the Monte Carlo estimate (0 when exact).
    pub std_error: f64,
    /// A deterministic lower bound (≥ 0).
    pub lower: f64,
    /// A deterministic upper bound.
    pub upper: f64,
    /// Whether a negative raw value was clamped to 0.
    pub clamped: bool,
    /// How the estimate was computed.
    pub method: GainMethod,
    /// Which bounds were used.
    pub bounds: BoundKind,
}

impl InformationGain {
    fn exact(raw: f64) -> Self {
        let estimate = raw.max(0.0);
        InformationGain {
            estimate,
            raw,
            std_error: 0.0,
            lower: estimate,
            upper: estimate,
            clamped: raw < 0.0,
            method: GainMethod::Exact,
            bounds: BoundKind::Exact,
        }
    }
}

/// An entropy value (nats) with its error.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EntropyEstimate {
    /// The estimate.
    pub estimate: f64,
    /// Standard error (0 when exact).
    pub std_error: f64,
    /// Lower bound.
    pub lower: f64,
    /// Upper bound.
    pub upper: f64,
    /// How the estimate was computed.
    pub method: GainMethod,
    /// Which bounds were used.
    pub bounds: BoundKind,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
struct McDraw {
    group: usize,
    within: usize,
    eps: f64,
}

/// Fixed Monte Carlo draws (common random numbers) for one belief: which component each draw
/// comes from, and its standard-normal noise. Groups are stratified: draw `i` takes its group
/// from the inverse CDF at `(i + U_i)/n`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct McPlan {
    n_groups: usize,
    n_within: usize,
    draws: Vec<McDraw>,
}

/// The first index whose cumulative weight exceeds `u`, never a zero-weight index.
fn inverse_cdf(cumulative: &[f64], weights: &[f64], u: f64) -> usize {
    let i = cumulative.partition_point(|&c| c <= u);
    if i < weights.len() && weights[i] > 0.0 {
        return i;
    }
    // Rounding at the top end: the last positive weight.
    weights
        .iter()
        .rposition(|&w| w > 0.0)
        .expect("weights validated positive")
}

fn cumulative(w: &[f64]) -> Vec<f64> {
    let mut acc = 0.0;
    w.iter()
        .map(|v| {
            acc += v;
            acc
        })
        .collect()
}

impl McPlan {
    /// `n` draws for a mixture with these group and within-group weights, from `seed`.
    pub fn new(
        group_weights: &[f64],
        within_weights: &[f64],
        n: usize,
        seed: u64,
    ) -> Result<Self, AcquisitionError> {
        if n == 0 {
            return Err(AcquisitionError::Setting {
                name: "mc_draws",
                value: 0.0,
                reason: "at least one draw",
            });
        }
        let gw = normalised("group", group_weights)?;
        let ww = normalised("within-group", within_weights)?;
        let (gc, wc) = (cumulative(&gw), cumulative(&ww));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let draws = (0..n)
            .map(|i| {
                let u = (i as f64 + rng.random::<f64>()) / n as f64;
                let v: f64 = rng.random();
                let eps: f64 = StandardNormal.sample(&mut rng);
                McDraw {
                    group: inverse_cdf(&gc, &gw, u),
                    within: inverse_cdf(&wc, &ww, v),
                    eps,
                }
            })
            .collect();
        Ok(McPlan {
            n_groups: gw.len(),
            n_within: ww.len(),
            draws,
        })
    }

    /// A plan for `mix`'s weights.
    pub fn for_mixture<D: Scalar>(
        mix: &GroupedMixture<D>,
        n: usize,
        seed: u64,
    ) -> Result<Self, AcquisitionError> {
        Self::new(mix.group_weights(), mix.within_weights(), n, seed)
    }

    /// Number of draws.
    pub fn len(&self) -> usize {
        self.draws.len()
    }
    /// Whether there are no draws (never, for plans built by [`McPlan::new`]).
    pub fn is_empty(&self) -> bool {
        self.draws.is_empty()
    }

    fn check<D: Scalar>(&self, mix: &GroupedMixture<D>) -> Result<(), AcquisitionError> {
        if self.n_groups != mix.n_groups() || self.n_within != mix.n_within() {
            return Err(AcquisitionError::PlanMismatch {
                plan_groups: self.n_groups,
                plan_within: self.n_within,
                groups: mix.n_groups(),
                within: mix.n_within(),
            });
        }
        Ok(())
    }
}

/// Standard error of the mean of stratified draws (draw `i` from stratum `[i/n, (i+1)/n)`):
/// adjacent strata are merged in pairs, each pair giving the unbiased variance estimate
/// `(d_a − d_b)²/2` of its stratum, so `Var(mean) ≈ Σ_pairs (d_a − d_b)² / n²`. This is
/// conservative (the true strata are finer than the merged ones) and reduces to the i.i.d.
/// error when the ordering of groups carries no structure. An odd last draw is covered by
/// rescaling to all `n` draws. Infinite for fewer than two draws.
fn stratified_std_error(values: &[f64]) -> f64 {
    let n = values.len();
    let pairs = n / 2;
    if pairs == 0 {
        return f64::INFINITY;
    }
    let sum_sq: f64 = values.chunks_exact(2).map(|p| (p[0] - p[1]).powi(2)).sum();
    let nf = n as f64;
    (sum_sq * nf / (2 * pairs) as f64).sqrt() / nf
}

/// Exact information about the group for Bernoulli components (log-sum-exp throughout).
fn bernoulli_information<D: Scalar>(mix: &GroupedMixture<D>) -> D {
    let k_n = mix.n_within();
    let ln_v: Vec<(usize, f64)> = (0..k_n)
        .filter(|&k| mix.within_weights[k] > 0.0)
        .map(|k| (k, mix.within_weights[k].ln()))
        .collect();
    let mut conditional = D::zero();
    let mut marg_p = Vec::with_capacity(mix.n_groups());
    let mut marg_q = Vec::with_capacity(mix.n_groups());
    for g in 0..mix.n_groups() {
        let w = mix.group_weights[g];
        if w == 0.0 {
            continue;
        }
        let mut tp = Vec::with_capacity(ln_v.len());
        let mut tq = Vec::with_capacity(ln_v.len());
        for &(k, lv) in &ln_v {
            if let Component::Bernoulli { log_p, log_q } = *mix.component(g, k) {
                tp.push(log_p + lv);
                tq.push(log_q + lv);
            }
        }
        let (lp, lq) = (log_sum_exp_generic(&tp), log_sum_exp_generic(&tq));
        conditional += bernoulli_entropy(lp, lq) * w;
        marg_p.push(lp + w.ln());
        marg_q.push(lq + w.ln());
    }
    let marginal = bernoulli_entropy(log_sum_exp_generic(&marg_p), log_sum_exp_generic(&marg_q));
    marginal - conditional
}

/// The per-draw Monte Carlo terms `log p(y | g) − log p(y)` for Gaussian components, and their
/// mean (the estimate, differentiable over the scalar).
fn gaussian_information_terms<D: Scalar>(mix: &GroupedMixture<D>, plan: &McPlan) -> (D, Vec<f64>) {
    let k_n = mix.n_within();
    // Active components in group-major order, with the constant part of each log-term.
    let mut means = Vec::new();
    let mut stds = Vec::new();
    let mut inv_std = Vec::new();
    let mut consts = Vec::new();
    let mut group_range = vec![0..0; mix.n_groups()];
    let mut position = vec![usize::MAX; mix.components.len()];
    for g in 0..mix.n_groups() {
        let start = means.len();
        let w = mix.group_weights[g];
        for k in 0..k_n {
            let v = mix.within_weights[k];
            if w == 0.0 || v == 0.0 {
                continue;
            }
            if let Component::Gaussian { mean, std } = *mix.component(g, k) {
                position[g * k_n + k] = means.len();
                means.push(mean);
                stds.push(std);
                inv_std.push(std.recip());
                consts.push(-std.ln() + (w.ln() + v.ln() - 0.5 * LN_2PI));
            }
        }
        group_range[g] = start..means.len();
    }
    let mut terms: Vec<D> = Vec::with_capacity(means.len());
    let mut values = Vec::with_capacity(plan.len());
    let mut total = D::zero();
    for d in &plan.draws {
        let i = position[d.group * k_n + d.within];
        let y = means[i] + stds[i] * d.eps;
        terms.clear();
        for j in 0..means.len() {
            let u = (y - means[j]) * inv_std[j];
            terms.push(consts[j] - u * u * 0.5);
        }
        let log_p = log_sum_exp_generic(&terms);
        let log_pg = log_sum_exp_generic(&terms[group_range[d.group].clone()])
            - mix.group_weights[d.group].ln();
        let value = log_pg - log_p;
        values.push(value.re());
        total += value;
    }
    (total / plan.len() as f64, values)
}

/// The information about the group as a differentiable function of the components: exact for
/// Bernoulli, the (unclamped) common-random-number Monte Carlo mean for Gaussian.
pub fn information_objective<D: Scalar>(
    mix: &GroupedMixture<D>,
    plan: &McPlan,
) -> Result<D, AcquisitionError> {
    plan.check(mix)?;
    if mix.n_groups() == 1 {
        return Ok(D::zero());
    }
    Ok(if mix.is_bernoulli() {
        bernoulli_information(mix)
    } else {
        gaussian_information_terms(mix, plan).0
    })
}

fn kl_gauss(m1: f64, s1: f64, m2: f64, s2: f64) -> f64 {
    (s2 / s1).ln() + (s1 * s1 + (m1 - m2).powi(2)) / (2.0 * s2 * s2) - 0.5
}

fn bhattacharyya_gauss(m1: f64, s1: f64, m2: f64, s2: f64) -> f64 {
    let v = s1 * s1 + s2 * s2;
    (m1 - m2).powi(2) / (4.0 * v) + 0.5 * (v / (2.0 * s1 * s2)).ln()
}

/// Kolchinsky–Tracey estimate `Σ w_i H_i − Σ_i w_i ln Σ_j w_j e^{−D_ij}` for distance `dist`.
fn pairwise_entropy(c: &[(f64, f64, f64)], dist: fn(f64, f64, f64, f64) -> f64) -> f64 {
    let base: f64 = c.iter().map(|&(w, _, s)| w * gaussian_entropy(s)).sum();
    let mut row = Vec::with_capacity(c.len());
    let mut penalty = 0.0;
    for &(wi, mi, si) in c {
        row.clear();
        row.extend(c.iter().map(|&(wj, mj, sj)| wj.ln() - dist(mi, si, mj, sj)));
        penalty += wi * log_sum_exp(&row);
    }
    base - penalty
}

/// Entropy of the moment-matched Gaussian (an upper bound on the mixture's entropy).
fn moment_matched_entropy(c: &[(f64, f64, f64)]) -> f64 {
    let mean: f64 = c.iter().map(|&(w, m, _)| w * m).sum();
    let var: f64 = c
        .iter()
        .map(|&(w, m, s)| w * (s * s + (m - mean).powi(2)))
        .sum();
    gaussian_entropy(var.sqrt())
}

/// (lower, upper, pairwise?) bounds on the entropy of a Gaussian mixture `(w, μ, σ)` with
/// positive weights summing to 1.
fn entropy_bounds(c: &[(f64, f64, f64)], pairwise_limit: usize) -> (f64, f64, bool) {
    if c.len() == 1 {
        let h = gaussian_entropy(c[0].2);
        return (h, h, true);
    }
    let mm = moment_matched_entropy(c);
    if c.len() <= pairwise_limit {
        let lower = pairwise_entropy(c, bhattacharyya_gauss);
        let upper = pairwise_entropy(c, kl_gauss).min(mm);
        (lower, upper.max(lower), true)
    } else {
        let lower: f64 = c.iter().map(|&(w, _, s)| w * gaussian_entropy(s)).sum();
        (lower, mm.max(lower), false)
    }
}

fn gaussian_triples(mix: &GroupedMixture, groups: std::ops::Range<usize>) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    for g in groups {
        let w = mix.group_weights[g];
        for k in 0..mix.n_within() {
            let v = mix.within_weights[k];
            if let Component::Gaussian { mean, std } = *mix.component(g, k)
                && w * v > 0.0
            {
                out.push((w * v, mean, std));
            }
        }
    }
    out
}

/// Information about the group index, `I(y; g) = H[Σ_g W_g p_g] − Σ_g W_g H[p_g]`, with `plan`
/// supplying the Monte Carlo draws for Gaussian components (see the [module docs](self)).
pub fn information_gain(
    mix: &GroupedMixture,
    plan: &McPlan,
    settings: &EntropySettings,
) -> Result<InformationGain, AcquisitionError> {
    plan.check(mix)?;
    if mix.n_groups() == 1 {
        // One hypothesis: y carries no information about it.
        return Ok(InformationGain::exact(0.0));
    }
    if mix.is_bernoulli() {
        return Ok(InformationGain::exact(bernoulli_information(mix)));
    }
    let (mean, values) = gaussian_information_terms(mix, plan);
    let std_error = stratified_std_error(&values);
    let all = gaussian_triples(mix, 0..mix.n_groups());
    let (m_lo, m_up, m_pair) = entropy_bounds(&all, settings.pairwise_limit);
    let (mut c_lo, mut c_up) = (0.0, 0.0);
    for g in 0..mix.n_groups() {
        let w = mix.group_weights[g];
        if w == 0.0 {
            continue;
        }
        let mut c = gaussian_triples(mix, g..g + 1);
        c.iter_mut().for_each(|t| t.0 /= w);
        let (lo, up, _) = entropy_bounds(&c, settings.pairwise_limit);
        c_lo += w * lo;
        c_up += w * up;
    }
    let estimate = mean.max(0.0);
    Ok(InformationGain {
        estimate,
        raw: mean,
        std_error,
        lower: (m_lo - c_up).max(0.0),
        upper: (m_up - c_lo).max(0.0),
        clamped: mean < 0.0,
        method: GainMethod::MonteCarlo {
            draws: values.len(),
        },
        bounds: if m_pair {
            BoundKind::Pairwise
        } else {
            BoundKind::MomentMatched
        },
    })
}

/// The entropy of a flat mixture: exact for Bernoulli components; for Gaussian components a
/// Monte Carlo estimate (`draws` stratified draws, `−log p(y)` averaged) with its standard
/// error and the bounds of the [module docs](self).
pub fn mixture_entropy(
    mixture: &Mixture,
    settings: &EntropySettings,
    seed: u64,
) -> Result<EntropyEstimate, AcquisitionError> {
    let comps: Vec<Component> = mixture
        .components
        .iter()
        .map(Component::from_conditional)
        .collect();
    let mix = GroupedMixture::new(&mixture.weights, &[1.0], comps)?;
    if mix.is_bernoulli() {
        let lp: Vec<f64> = (0..mix.n_groups())
            .filter(|&g| mix.group_weights[g] > 0.0)
            .map(|g| match *mix.component(g, 0) {
                Component::Bernoulli { log_p, .. } => log_p + mix.group_weights[g].ln(),
                Component::Gaussian { .. } => unreachable!("kinds checked"),
            })
            .collect();
        let lq: Vec<f64> = (0..mix.n_groups())
            .filter(|&g| mix.group_weights[g] > 0.0)
            .map(|g| match *mix.component(g, 0) {
                Component::Bernoulli { log_q, .. } => log_q + mix.group_weights[g].ln(),
                Component::Gaussian { .. } => unreachable!("kinds checked"),
            })
            .collect();
        let h = bernoulli_entropy(log_sum_exp(&lp), log_sum_exp(&lq));
        return Ok(EntropyEstimate {
            estimate: h,
            std_error: 0.0,
            lower: h,
            upper: h,
            method: GainMethod::Exact,
            bounds: BoundKind::Exact,
        });
    }
    let plan = McPlan::for_mixture(&mix, settings.mc_draws, seed)?;
    let c = gaussian_triples(&mix, 0..mix.n_groups());
    let values: Vec<f64> = plan
        .draws
        .iter()
        .map(|d| {
            let (mean, std) = match *mix.component(d.group, 0) {
                Component::Gaussian { mean, std } => (mean, std),
                Component::Bernoulli { .. } => unreachable!("kinds checked"),
            };
            let y = mean + std * d.eps;
            let terms: Vec<f64> = c
                .iter()
                .map(|&(w, m, s)| w.ln() + normal_log_density(y, m, s))
                .collect();
            -log_sum_exp(&terms)
        })
        .collect();
    let estimate = values.iter().sum::<f64>() / values.len() as f64;
    let std_error = stratified_std_error(&values);
    let (lower, upper, pair) = entropy_bounds(&c, settings.pairwise_limit);
    Ok(EntropyEstimate {
        estimate,
        std_error,
        lower,
        upper,
        method: GainMethod::MonteCarlo {
            draws: values.len(),
        },
        bounds: if pair {
            BoundKind::Pairwise
        } else {
            BoundKind::MomentMatched
        },
    })
}

/// A transition over any scalar: what an environment's differentiable action map produces
/// (raw units, like [`Transition`]; the outcome is not part of it).
#[derive(Clone, Debug, PartialEq)]
pub struct GenericTransition<D> {
    /// Object ids, in the network's order.
    pub objects: Vec<usize>,
    /// Per-object observed features, row-major.
    pub object_features: Vec<D>,
    /// Per-transition features (e.g. the action).
    pub globals: Vec<D>,
}

impl GenericTransition<f64> {
    /// The features of a transition.
    pub fn of(t: &Transition) -> Self {
        GenericTransition {
            objects: t.objects.clone(),
            object_features: t.object_features.clone(),
            globals: t.globals.clone(),
        }
    }
}

impl<D: Scalar> GenericTransition<D> {
    /// The real parts as a [`Transition`] with the given outcome.
    pub fn to_transition(&self, outcome: f64) -> Transition {
        Transition {
            objects: self.objects.clone(),
            object_features: self.object_features.iter().map(|v| v.re()).collect(),
            globals: self.globals.iter().map(|v| v.re()).collect(),
            outcome,
        }
    }
}

/// `(v − shift)/scale` over any scalar, the map repeating over rows.
fn normalise_rows<D: Scalar>(a: &ofm_dsl::model::Affine, x: &[D]) -> Vec<D> {
    let w = a.len();
    x.iter()
        .enumerate()
        .map(|(i, &v)| (v - a.shift[i % w]) / a.scale[i % w])
        .collect()
}

/// The predictive component from network outputs, over any scalar, in raw outcome units.
///
/// The likelihood's f64 conditional says which family it is. A Gaussian's mean and scale are
/// then recovered *as functions of the outputs* from three values of the generic log-density,
/// `ℓ(c ± h)` and `ℓ(c)` at the declared mean `c` and scale `h` (a Gaussian log-density is a
/// quadratic in y, so the recovery is exact and well conditioned); a Bernoulli's two
/// log-probabilities are `ℓ(1)` and `ℓ(0)`. This is how derivatives w.r.t. the action flow
/// through any [`Likelihood`], which only exposes its log-density generically.
pub fn component_from_outputs<D: Scalar, L: Likelihood>(
    likelihood: &L,
    normalisation: &Normalisation,
    outputs: &[D],
) -> Result<Component<D>, AcquisitionError> {
    let re: Vec<f64> = outputs.iter().map(|o| o.re()).collect();
    match likelihood.conditional(&re) {
        Conditional::Bernoulli { .. } => Ok(Component::Bernoulli {
            log_p: likelihood.log_likelihood(outputs, 1.0),
            log_q: likelihood.log_likelihood(outputs, 0.0),
        }),
        Conditional::Gaussian { mean: c, std: h } => {
            if !(c.is_finite() && h.is_finite() && h > 0.0) {
                return Err(AcquisitionError::NonFinite {
                    group: 0,
                    within: 0,
                    what: if c.is_finite() { "std" } else { "mean" },
                    value: if c.is_finite() { h } else { c },
                });
            }
            let l_plus = likelihood.log_likelihood(outputs, c + h);
            let l_mid = likelihood.log_likelihood(outputs, c);
            let l_minus = likelihood.log_likelihood(outputs, c - h);
            // ℓ(c+h) + ℓ(c−h) − 2ℓ(c) = −h²/σ²,  ℓ(c+h) − ℓ(c−h) = 2h(μ − c)/σ².
            let curvature = l_plus + l_minus - l_mid * 2.0;
            let var = -curvature.recip() * (h * h);
            let std = var.sqrt();
            let mean = (l_plus - l_minus) * var / (2.0 * h) + c;
            let ok = (mean.re() - c).abs() <= 1e-6 * h && (std.re() - h).abs() <= 1e-6 * h;
            if !ok {
                return Err(AcquisitionError::NotGaussian { mean: c, std: h });
            }
            let (shift, scale) = if likelihood.is_continuous() {
                (
                    normalisation.outcome.shift[0],
                    normalisation.outcome.scale[0],
                )
            } else {
                (0.0, 1.0)
            };
            Ok(Component::Gaussian {
                mean: mean * scale + shift,
                std: std * scale.abs(),
            })
        }
    }
}

/// The current belief about a new object, as the acquisition and planning engines see it: a
/// trained (frozen) model, the new object's latent posterior as weighted points, member
/// weights, and which variable information is sought about.
#[derive(Clone, Debug)]
pub struct Belief<'a, N, L> {
    model: &'a Model<N, L>,
    new_object: usize,
    latents: WeightedLatents,
    member_weights: Vec<f64>,
    target: InformationTarget,
}

impl<'a, N: Network, L: Likelihood> Belief<'a, N, L> {
    /// A latent posterior (VI samples, or SMC particles with their weights) for `new_object`;
    /// information is about its latent (Eq. 3).
    pub fn latent(
        model: &'a Model<N, L>,
        new_object: usize,
        latents: WeightedLatents,
    ) -> Result<Self, AcquisitionError> {
        if latents.dim != model.latent_dim() {
            return Err(AcquisitionError::LatentDimension {
                expected: model.latent_dim(),
                found: latents.dim,
            });
        }
        if latents.points.len() != latents.len() * latents.dim {
            return Err(AcquisitionError::Shape {
                what: "latent points (weights × dim)",
                expected: latents.len() * latents.dim,
                found: latents.points.len(),
            });
        }
        if let Some((index, &value)) = latents
            .points
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(AcquisitionError::NonFinite {
                group: index / latents.dim.max(1),
                within: index % latents.dim.max(1),
                what: "latent point",
                value,
            });
        }
        let weights = normalised("latent point", &latents.weights)?;
        let m = model.n_members();
        Ok(Belief {
            model,
            new_object,
            latents: WeightedLatents { weights, ..latents },
            member_weights: vec![1.0 / m as f64; m],
            target: InformationTarget::Latent,
        })
    }

    /// A model without latents (the no-latent baseline): one zero-dimensional point, information
    /// about the ensemble member (BALD by ensemble disagreement).
    pub fn ensemble(model: &'a Model<N, L>, new_object: usize) -> Result<Self, AcquisitionError> {
        if model.latent_dim() != 0 {
            return Err(AcquisitionError::NotLatentFree {
                latent_dim: model.latent_dim(),
            });
        }
        let b = Self::latent(model, new_object, WeightedLatents::uniform(0, Vec::new()))?;
        Ok(b.with_target(InformationTarget::Members))
    }

    /// The same belief with information sought about `target`.
    #[must_use]
    pub fn with_target(mut self, target: InformationTarget) -> Self {
        self.target = target;
        self
    }

    /// The same belief with other member weights (validated, normalised).
    pub fn with_member_weights(mut self, weights: &[f64]) -> Result<Self, AcquisitionError> {
        if weights.len() != self.model.n_members() {
            return Err(AcquisitionError::Shape {
                what: "member weights",
                expected: self.model.n_members(),
                found: weights.len(),
            });
        }
        self.member_weights = normalised("member", weights)?;
        Ok(self)
    }

    /// The model.
    pub fn model(&self) -> &'a Model<N, L> {
        self.model
    }
    /// The new object's id.
    pub fn new_object(&self) -> usize {
        self.new_object
    }
    /// The latent points and their weights.
    pub fn latents(&self) -> &WeightedLatents {
        &self.latents
    }
    /// The member weights.
    pub fn member_weights(&self) -> &[f64] {
        &self.member_weights
    }
    /// Which variable information is about.
    pub fn target(&self) -> InformationTarget {
        self.target
    }
    /// Weighted posterior mean of the latent (empty without latents).
    pub fn latent_mean(&self) -> Vec<f64> {
        self.latents.mean()
    }
    /// Weighted posterior marginal variances of the latent.
    pub fn latent_variance(&self) -> Vec<f64> {
        self.latents.variance()
    }

    /// Group and within-group weights, by target.
    fn layout(&self) -> (&[f64], &[f64]) {
        match self.target {
            InformationTarget::Latent => (&self.latents.weights, &self.member_weights),
            InformationTarget::Members => (&self.member_weights, &self.latents.weights),
        }
    }

    /// Monte Carlo draws for this belief's mixture shape (shared by all candidates).
    pub fn mc_plan(&self, draws: usize, seed: u64) -> Result<McPlan, AcquisitionError> {
        let (g, w) = self.layout();
        McPlan::new(g, w, draws, seed)
    }

    /// The latents of every object of a transition for point `s` (empty without latents, where
    /// other objects need no posterior).
    fn point_latents(&self, t: &Transition, s: usize) -> Vec<f64> {
        if self.model.latent_dim() == 0 {
            Vec::new()
        } else {
            fixed_latents(self.model, t, self.new_object, self.latents.point(s))
        }
    }

    fn check_objects(&self, objects: &[usize]) -> Result<(), AcquisitionError> {
        if self.model.latent_dim() == 0 {
            return Ok(());
        }
        let known = self.model.posteriors().len();
        match objects
            .iter()
            .find(|&&id| id != self.new_object && id >= known)
        {
            Some(&id) => Err(AcquisitionError::UnknownObject { id, known }),
            None => Ok(()),
        }
    }

    fn check(&self, t: &Transition) -> Result<(), AcquisitionError> {
        match self.model.check_transition(0, t, None) {
            // The outcome of a candidate is not yet known; its value is irrelevant here.
            Ok(()) | Err(DataError::Outcome { .. }) => {}
            Err(e) => return Err(AcquisitionError::Data(e)),
        }
        self.check_objects(&t.objects)
    }

    fn assemble<D: Scalar>(
        &self,
        comps: Vec<Component<D>>,
    ) -> Result<GroupedMixture<D>, AcquisitionError> {
        // `comps` is member-major (m * S + s); reorder for the target.
        let (s_n, m_n) = (self.latents.len(), self.model.n_members());
        let ordered = match self.target {
            InformationTarget::Members => comps,
            InformationTarget::Latent => {
                let mut out = Vec::with_capacity(comps.len());
                for s in 0..s_n {
                    for m in 0..m_n {
                        out.push(comps[m * s_n + s]);
                    }
                }
                out
            }
        };
        let (g, w) = self.layout();
        GroupedMixture::new(g, w, ordered)
    }

    /// The grouped predictive mixture for a candidate transition (its outcome is ignored).
    pub fn grouped(&self, t: &Transition) -> Result<GroupedMixture, AcquisitionError> {
        self.check(t)?;
        let mut batch = self.model.batch();
        for s in 0..self.latents.len() {
            let z = self.point_latents(t, s);
            self.model.push_sample(&mut batch, t, &z);
        }
        let n_out = self.model.io().outputs;
        let mut out = Vec::new();
        let mut comps = Vec::with_capacity(self.model.n_members() * self.latents.len());
        for m in 0..self.model.n_members() {
            self.model
                .net()
                .forward_batch(self.model.member_params(m), &batch, &mut out);
            for (s, o) in out.chunks_exact(n_out).enumerate() {
                let c = component_from_outputs(self.model.outcome(), self.model.normalisation(), o)
                    .map_err(|e| locate(e, m, s))?;
                comps.push(c);
            }
        }
        self.assemble(comps)
    }

    /// The grouped predictive mixture over any scalar, for a transition whose features are
    /// functions of the action (gradient refinement). The network's generic forward pass is used.
    pub fn grouped_generic<D: Scalar>(
        &self,
        t: &GenericTransition<D>,
    ) -> Result<GroupedMixture<D>, AcquisitionError> {
        let probe = t.to_transition(0.0);
        self.check(&probe)?;
        let norm = self.model.normalisation();
        let globals = normalise_rows(&norm.globals, &t.globals);
        let features = normalise_rows(&norm.objects, &t.object_features);
        let latents: Vec<Vec<D>> = (0..self.latents.len())
            .map(|s| {
                self.point_latents(&probe, s)
                    .into_iter()
                    .map(D::from)
                    .collect()
            })
            .collect();
        let mut comps = Vec::with_capacity(self.model.n_members() * self.latents.len());
        for m in 0..self.model.n_members() {
            let params: Vec<D> = self
                .model
                .member_params(m)
                .iter()
                .map(|&p| D::from(p))
                .collect();
            for (s, z) in latents.iter().enumerate() {
                let sample = Sample {
                    globals: &globals,
                    objects: &features,
                    latents: z,
                    n_objects: t.objects.len(),
                };
                let out = self.model.net().forward(&params, &sample);
                let c = component_from_outputs(self.model.outcome(), norm, &out)
                    .map_err(|e| locate(e, m, s))?;
                comps.push(c);
            }
        }
        self.assemble(comps)
    }

    /// The posterior predictive mixture for a transition.
    pub fn predictive(&self, t: &Transition) -> Result<Mixture, AcquisitionError> {
        Ok(self.grouped(t)?.marginal())
    }

    /// The information a candidate transition's outcome carries about the belief's target.
    pub fn information(
        &self,
        t: &Transition,
        plan: &McPlan,
        settings: &EntropySettings,
    ) -> Result<InformationGain, AcquisitionError> {
        information_gain(&self.grouped(t)?, plan, settings)
    }

    /// The belief after observing outcome `y` of transition `t`: the target's hypotheses are
    /// reweighted by their likelihood (latent points by the ensemble-marginal likelihood, as SMC
    /// does; members by the latent-marginal likelihood). Used to condition on fantasised
    /// outcomes in greedy batch design.
    pub fn conditioned(&self, t: &Transition, y: f64) -> Result<Self, AcquisitionError> {
        let mix = self.grouped(t)?;
        let (g_w, _) = self.layout();
        let log_w: Vec<f64> = mix
            .group_log_densities(y)
            .iter()
            .zip(g_w)
            .map(|(l, w)| {
                if *w > 0.0 {
                    l + w.ln()
                } else {
                    f64::NEG_INFINITY
                }
            })
            .collect();
        let w = Weights::from_log_weights(log_w)
            .map_err(|_| AcquisitionError::Degenerate { outcome: y })?;
        let mut next = self.clone();
        match self.target {
            InformationTarget::Latent => next.latents.weights = w.normalised().to_vec(),
            InformationTarget::Members => next.member_weights = w.normalised().to_vec(),
        }
        Ok(next)
    }
}

/// Names the member and point of a component error.
fn locate(e: AcquisitionError, member: usize, point: usize) -> AcquisitionError {
    match e {
        AcquisitionError::NonFinite { what, value, .. } => AcquisitionError::NonFinite {
            group: member,
            within: point,
            what,
            value,
        },
        other => other,
    }
}

/// Eq. 3 for one candidate: the information about `new_object`'s latent, whose posterior is
/// `latents`, with the ensemble marginalised. `seed` fixes the Monte Carlo draws.
pub fn latent_information_gain<N: Network, L: Likelihood>(
    model: &Model<N, L>,
    t: &Transition,
    new_object: usize,
    latents: &WeightedLatents,
    settings: &EntropySettings,
    seed: u64,
) -> Result<InformationGain, AcquisitionError> {
    let belief = Belief::latent(model, new_object, latents.clone())?;
    let plan = belief.mc_plan(settings.mc_draws, seed)?;
    belief.information(t, &plan, settings)
}

/// Ensemble-disagreement BALD of a model without latents,
/// `I(y; member) = H[mean_m p_m] − mean_m H[p_m]`.
pub fn ensemble_disagreement<N: Network, L: Likelihood>(
    model: &Model<N, L>,
    t: &Transition,
    new_object: usize,
    settings: &EntropySettings,
    seed: u64,
) -> Result<InformationGain, AcquisitionError> {
    let belief = Belief::ensemble(model, new_object)?;
    let plan = belief.mc_plan(settings.mc_draws, seed)?;
    belief.information(t, &plan, settings)
}

/// At most `max_points` weighted points representing `latents`: unchanged if it is small
/// enough, else a systematic resample (seeded) with repeated points merged into one point of
/// proportional weight. Keeps acquisition cost bounded for large particle clouds.
pub fn thin(
    latents: &WeightedLatents,
    max_points: usize,
    seed: u64,
) -> Result<WeightedLatents, AcquisitionError> {
    if max_points == 0 {
        return Err(AcquisitionError::Setting {
            name: "max_points",
            value: 0.0,
            reason: "at least one point",
        });
    }
    if latents.len() <= max_points {
        return Ok(latents.clone());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut ancestors = systematic(&latents.weights, max_points, &mut rng).map_err(|_| {
        AcquisitionError::BadWeight {
            what: "latent point",
            index: latents.len(),
            value: latents.weights.iter().sum(),
        }
    })?;
    ancestors.sort_unstable();
    let mut points = Vec::new();
    let mut weights: Vec<f64> = Vec::new();
    let mut last = usize::MAX;
    for a in ancestors {
        if a == last {
            *weights.last_mut().expect("pushed") += 1.0 / max_points as f64;
        } else {
            points.extend_from_slice(latents.point(a));
            weights.push(1.0 / max_points as f64);
            last = a;
        }
    }
    Ok(WeightedLatents {
        dim: latents.dim,
        points,
        weights,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gauss(mean: f64, std: f64) -> Component {
        Component::Gaussian { mean, std }
    }

    #[test]
    fn one_group_carries_no_information() {
        let mix = GroupedMixture::new(&[1.0], &[0.5, 0.5], vec![gauss(0.0, 1.0), gauss(3.0, 1.0)])
            .unwrap();
        let plan = McPlan::for_mixture(&mix, 16, 0).unwrap();
        let ig = information_gain(&mix, &plan, &EntropySettings::default()).unwrap();
        assert_eq!(ig.estimate, 0.0);
        assert_eq!(ig.upper, 0.0);
        assert_eq!(information_objective(&mix, &plan).unwrap(), 0.0);
    }

    #[test]
    fn kl_and_bhattacharyya_vanish_on_identical_gaussians_and_match_closed_forms() {
        assert!(kl_gauss(1.0, 2.0, 1.0, 2.0).abs() < 1e-15);
        assert!(bhattacharyya_gauss(1.0, 2.0, 1.0, 2.0).abs() < 1e-15);
        // KL(N(0,1) ‖ N(1,2²)) = ln 2 + (1 + 1)/8 − ½.
        assert!((kl_gauss(0.0, 1.0, 1.0, 2.0) - (2f64.ln() + 0.25 - 0.5)).abs() < 1e-15);
        // D_B(N(0,1), N(2,1)) = 4/(4·2) = ½.
        assert!((bhattacharyya_gauss(0.0, 1.0, 2.0, 1.0) - 0.5).abs() < 1e-15);
    }

    #[test]
    fn pairwise_bounds_are_exact_for_far_apart_and_for_coincident_components() {
        // Coincident: the mixture is the component.
        let c = [(0.5, 0.0, 1.0), (0.5, 0.0, 1.0)];
        let (lo, up, _) = entropy_bounds(&c, 10);
        assert!((lo - gaussian_entropy(1.0)).abs() < 1e-12);
        assert!((up - gaussian_entropy(1.0)).abs() < 1e-12);
        // Far apart: H = H(component) + ln 2 (no overlap).
        let c = [(0.5, -100.0, 1.0), (0.5, 100.0, 1.0)];
        let (lo, up, _) = entropy_bounds(&c, 10);
        let h = gaussian_entropy(1.0) + 2f64.ln();
        assert!(
            (lo - h).abs() < 1e-12 && (up - h).abs() < 1e-12,
            "{lo} {up} {h}"
        );
    }

    #[test]
    fn bernoulli_information_is_stable_at_extreme_logits() {
        // Two hypotheses predicting y = 1 with log-probabilities −1e-30 and −80: the outcome
        // identifies the hypothesis, so I = H(½) = ln 2 up to e^{-80}.
        let comps = vec![
            Component::Bernoulli {
                log_p: -1e-30,
                log_q: -69.0776,
            },
            Component::Bernoulli {
                log_p: -80.0,
                log_q: -1.8e-35,
            },
        ];
        let mix = GroupedMixture::new(&[0.5, 0.5], &[1.0], comps).unwrap();
        let plan = McPlan::for_mixture(&mix, 1, 0).unwrap();
        let ig = information_gain(&mix, &plan, &EntropySettings::default()).unwrap();
        assert!((ig.estimate - 2f64.ln()).abs() < 1e-12, "{}", ig.estimate);
        assert!(ig.estimate.is_finite());
    }

    #[test]
    fn invalid_inputs_are_errors_naming_the_values() {
        assert_eq!(
            GroupedMixture::new(&[1.0, -0.5], &[1.0], vec![gauss(0.0, 1.0); 2]).unwrap_err(),
            AcquisitionError::BadWeight {
                what: "group",
                index: 1,
                value: -0.5
            }
        );
        assert!(matches!(
            GroupedMixture::new(
                &[0.5, 0.5],
                &[1.0],
                vec![
                    gauss(0.0, 1.0),
                    Component::Bernoulli {
                        log_p: -1.0,
                        log_q: -0.5
                    }
                ]
            ),
            Err(AcquisitionError::MixedKinds { index: 1, .. })
        ));
        assert!(matches!(
            GroupedMixture::new(&[1.0], &[1.0], vec![gauss(0.0, 0.0)]),
            Err(AcquisitionError::NonFinite { what: "std", .. })
        ));
        let mix = GroupedMixture::new(&[0.5, 0.5], &[1.0], vec![gauss(0.0, 1.0); 2]).unwrap();
        let plan = McPlan::new(&[1.0], &[1.0], 4, 0).unwrap();
        assert!(matches!(
            information_gain(&mix, &plan, &EntropySettings::default()),
            Err(AcquisitionError::PlanMismatch { .. })
        ));
    }

    #[test]
    fn thinning_keeps_small_sets_and_merges_duplicates() {
        let w = WeightedLatents {
            dim: 1,
            points: vec![0.0, 1.0, 2.0, 3.0],
            weights: vec![0.7, 0.1, 0.1, 0.1],
        };
        assert_eq!(thin(&w, 4, 0).unwrap(), w);
        let t = thin(&w, 2, 3).unwrap();
        assert!(t.len() <= 2);
        assert!((t.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        // Systematic resampling with m = 2 always keeps the point of weight 0.7.
        assert!(t.points.contains(&0.0));
    }
}
