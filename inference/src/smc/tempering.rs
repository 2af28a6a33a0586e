//! An SMC sampler with adaptive tempering, for fitting a batch of observations at once.
//!
//! The targets are `π_λ ∝ p(z) L(z)^λ` with `L(z) = Π_t p(y_t | z)` over all observations and
//! `λ_0 = 0 < λ_1 < … < λ_T = 1`. Each next exponent is chosen so that the conditional ESS of
//! the incremental weights `L(z_i)^{δ}` (Zhou, Johansen & Aston 2016),
//!
//! `CESS(δ) = N (Σ_i W_i L_i^δ)² / Σ_i W_i L_i^{2δ}`,
//!
//! equals `ess_fraction · N` (default 0.5·N). With uniform current weights — always the case
//! after the first stage, since every stage resamples — this is the plain ESS of the incremental
//! weights. The root is found by bisection on the bracket `[min_increment, 1 − λ]`: if even the
//! full remaining step keeps `CESS` above target, the step goes straight to `λ = 1`; if even the
//! minimum increment drops below target, the minimum increment is taken (so the run always
//! progresses, at the price of a lower ESS). Each stage then resamples and applies MCMC moves
//! invariant for `π_{λ_t}`. The log-evidence estimate is
//! `log Ẑ = log Ẑ_0 + Σ_t log Σ_i W_i^{t−1} L(z_i)^{λ_t − λ_{t−1}}`.

use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{
    Cloud, DiagonalGaussian, FeynmanKac, InitialDistribution, MoveConfig, ResampleWhen, Resampling,
    SmcError, TemperedPosterior, Weights, importance_log_weight, initialise, serde_f64s, step,
    summary,
};
use crate::target::LatentTarget;
use ofm_dsl::scalar::log_sum_exp;

/// The Feynman–Kac model of tempering for a fixed exponent schedule `lambdas` (`λ_0 = 0`):
/// `G_t(z) = L(z)^{λ_t − λ_{t−1}}`, `π_t ∝ p(z) L(z)^{λ_t}`. The cloud caches `log L` over all
/// observations.
#[derive(Debug)]
pub struct TemperingModel<'a, T, Q> {
    target: &'a T,
    initial: &'a Q,
    lambdas: &'a [f64],
}

impl<'a, T: LatentTarget, Q: InitialDistribution> TemperingModel<'a, T, Q> {
    /// The model for `target`, `initial` and the schedule `lambdas` (starting at 0).
    pub fn new(target: &'a T, initial: &'a Q, lambdas: &'a [f64]) -> Self {
        Self {
            target,
            initial,
            lambdas,
        }
    }

    fn lambda(&self, t: usize) -> Result<f64, SmcError> {
        self.lambdas.get(t).copied().ok_or(SmcError::InvalidConfig {
            parameter: "tempering step",
            value: t as f64,
            reason: "beyond the exponent schedule",
        })
    }
}

impl<T: LatentTarget, Q: InitialDistribution> FeynmanKac for TemperingModel<'_, T, Q> {
    type Target = T;

    fn target(&self) -> &T {
        self.target
    }

    fn sample_initial(&self, rng: &mut ChaCha8Rng, z: &mut [f64]) {
        self.initial.sample(rng, z);
    }

    fn log_initial_weight(&self, z: &[f64], log_prior: f64) -> f64 {
        importance_log_weight(self.initial, z, log_prior)
    }

    fn initial_observations(&self) -> usize {
        self.target.n_observations()
    }

    fn log_potential(&self, t: usize, cloud: &mut Cloud, out: &mut [f64]) -> Result<(), SmcError> {
        if t == 0 {
            return Err(SmcError::InvalidConfig {
                parameter: "tempering step",
                value: 0.0,
                reason: "potentials start at step 1",
            });
        }
        let delta = self.lambda(t)? - self.lambda(t - 1)?;
        for (o, &ll) in out.iter_mut().zip(cloud.log_likelihood()) {
            *o = tempered_increment(delta, ll);
        }
        Ok(())
    }

    fn invariant(&self, t: usize) -> Result<TemperedPosterior<'_, T>, SmcError> {
        TemperedPosterior::new(self.target, self.target.n_observations(), self.lambda(t)?)
    }
}

/// `δ · log L` with `0 · (−∞) = 0`.
fn tempered_increment(delta: f64, log_lik: f64) -> f64 {
    if delta == 0.0 { 0.0 } else { delta * log_lik }
}

/// The tempering engine's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdaptiveTempering<Q = DiagonalGaussian> {
    initial: Q,
    n_particles: usize,
    ess_fraction: f64,
    min_increment: f64,
    max_stages: usize,
    resampling: Resampling,
    moves: MoveConfig,
}

/// A checkpointable tempering run (the seed and stage counter are its complete RNG state).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TemperingState {
    cloud: Cloud,
    #[serde(with = "serde_f64s")]
    log_weights: Vec<f64>,
    lambdas: Vec<f64>,
    log_evidence: f64,
    seed: u64,
    move_scale: f64,
}

/// What one tempering stage did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    /// Stage index `t ≥ 1`.
    pub stage: usize,
    /// The exponent reached, `λ_t`.
    pub lambda: f64,
    /// `λ_t − λ_{t−1}`.
    pub increment: f64,
    /// ESS after reweighting, before resampling.
    pub ess: f64,
    /// Mean MH acceptance of the stage's moves, if any.
    pub acceptance: Option<f64>,
    /// `log Σ_i W_i L(z_i)^{λ_t − λ_{t−1}}`.
    pub log_evidence_increment: f64,
    /// The log-evidence estimate so far.
    pub log_evidence: f64,
    /// The move scale after adaptation.
    pub move_scale: f64,
}

/// A finished tempering run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TemperingOutput {
    /// The final state (`λ = 1`).
    pub state: TemperingState,
    /// One record per stage.
    pub stages: Vec<StageRecord>,
}

/// `log CESS(δ)/N` for log-weights `lw` (any normalisation) and log-likelihoods `ll`.
fn log_cess_fraction(lw: &[f64], ll: &[f64], delta: f64) -> f64 {
    let lse_w = log_sum_exp(lw);
    let once: Vec<f64> = lw
        .iter()
        .zip(ll)
        .map(|(w, l)| w - lse_w + tempered_increment(delta, *l))
        .collect();
    let twice: Vec<f64> = lw
        .iter()
        .zip(ll)
        .map(|(w, l)| w - lse_w + tempered_increment(2.0 * delta, *l))
        .collect();
    let v = 2.0 * log_sum_exp(&once) - log_sum_exp(&twice);
    // All incremental weights zero: no information, treat as total collapse.
    if v.is_nan() { f64::NEG_INFINITY } else { v }
}

/// The next increment by guarded bisection (see the [module docs](self)).
fn next_increment(lw: &[f64], ll: &[f64], lambda: f64, fraction: f64, min_increment: f64) -> f64 {
    let remaining = 1.0 - lambda;
    let goal = fraction.ln();
    if log_cess_fraction(lw, ll, remaining) >= goal {
        return remaining;
    }
    let mut lo = min_increment.min(remaining);
    if log_cess_fraction(lw, ll, lo) <= goal {
        return lo;
    }
    let mut hi = remaining;
    // 100 halvings take any bracket in (0, 1] below f64 resolution.
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if log_cess_fraction(lw, ll, mid) >= goal {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    // `lo` keeps CESS at or above target.
    lo
}

impl<Q: InitialDistribution> AdaptiveTempering<Q> {
    /// Tempering from `initial` (normally the prior) with the defaults: 1000 particles, target
    /// CESS 0.5·N, minimum increment 1e-6, at most 100 000 stages, systematic resampling, one
    /// random-walk sweep per stage.
    pub fn new(initial: Q) -> Self {
        Self {
            initial,
            n_particles: 1000,
            ess_fraction: 0.5,
            min_increment: 1e-6,
            max_stages: 100_000,
            resampling: Resampling::Systematic,
            moves: MoveConfig::random_walk(),
        }
    }

    /// Number of particles (default 1000).
    #[must_use]
    pub fn particles(mut self, n: usize) -> Self {
        self.n_particles = n;
        self
    }

    /// Target conditional ESS fraction of each stage (default 0.5).
    #[must_use]
    pub fn ess_fraction(mut self, fraction: f64) -> Self {
        self.ess_fraction = fraction;
        self
    }

    /// Smallest exponent increment (default 1e-6).
    #[must_use]
    pub fn min_increment(mut self, increment: f64) -> Self {
        self.min_increment = increment;
        self
    }

    /// Stage limit (default 100 000); exceeding it is [`SmcError::TemperingStalled`].
    #[must_use]
    pub fn max_stages(mut self, stages: usize) -> Self {
        self.max_stages = stages;
        self
    }

    /// Resampling scheme (default systematic).
    #[must_use]
    pub fn resampling(mut self, scheme: Resampling) -> Self {
        self.resampling = scheme;
        self
    }

    /// Moves after each stage's resampling (default: one random-walk sweep).
    #[must_use]
    pub fn moves(mut self, moves: MoveConfig) -> Self {
        self.moves = moves;
        self
    }

    fn validate<T: LatentTarget>(&self, target: &T) -> Result<(), SmcError> {
        if self.initial.dim() != target.dim() {
            return Err(SmcError::DimensionMismatch {
                what: "initial distribution dimension",
                expected: target.dim(),
                found: self.initial.dim(),
            });
        }
        if !(self.ess_fraction > 0.0 && self.ess_fraction < 1.0) {
            return Err(SmcError::InvalidConfig {
                parameter: "ess_fraction",
                value: self.ess_fraction,
                reason: "must lie in (0, 1)",
            });
        }
        if !(self.min_increment > 0.0 && self.min_increment <= 1.0) {
            return Err(SmcError::InvalidConfig {
                parameter: "min_increment",
                value: self.min_increment,
                reason: "must lie in (0, 1]",
            });
        }
        self.moves.validate()
    }

    /// Draw the initial particles (`λ = 0`) and cache their full-data log-likelihoods.
    ///
    /// # Errors
    /// Configuration and dimension errors, the target's non-finite values,
    /// [`SmcError::Degenerate`].
    pub fn init<T: LatentTarget>(&self, target: &T, seed: u64) -> Result<TemperingState, SmcError> {
        self.validate(target)?;
        let lambdas = [0.0];
        let model = TemperingModel::new(target, &self.initial, &lambdas);
        let (cloud, log_weights) = initialise(&model, self.n_particles, seed)?;
        let log_evidence = Weights::from_log_weights(log_weights.clone())?.log_mean();
        Ok(TemperingState {
            move_scale: self.moves.initial_scale(cloud.dim()),
            cloud,
            log_weights,
            lambdas: vec![0.0],
            log_evidence,
            seed,
        })
    }

    /// Run one stage: choose `λ_t`, reweight, resample, move.
    ///
    /// # Errors
    /// [`SmcError::TemperingComplete`] at `λ = 1`, [`SmcError::TemperingStalled`] past the stage
    /// limit, [`SmcError::CacheMismatch`]/[`SmcError::DimensionMismatch`] for a state from
    /// another target, and the driver's errors. On error the state is unchanged.
    pub fn step<T: LatentTarget>(
        &self,
        state: &mut TemperingState,
        target: &T,
    ) -> Result<StageRecord, SmcError> {
        self.validate(target)?;
        let stages = state.lambdas.len() - 1;
        if state.is_complete() {
            return Err(SmcError::TemperingComplete { stages });
        }
        if stages >= self.max_stages {
            return Err(SmcError::TemperingStalled {
                stages,
                lambda: state.lambda(),
            });
        }
        if state.cloud.n_observations() != target.n_observations() {
            return Err(SmcError::CacheMismatch {
                cloud: state.cloud.n_observations(),
                density: target.n_observations(),
            });
        }
        if state.cloud.dim() != target.dim() {
            return Err(SmcError::DimensionMismatch {
                what: "target dimension vs state",
                expected: state.cloud.dim(),
                found: target.dim(),
            });
        }
        let lambda = state.lambda();
        let delta = next_increment(
            &state.log_weights,
            state.cloud.log_likelihood(),
            lambda,
            self.ess_fraction,
            self.min_increment,
        );
        let next = if delta >= 1.0 - lambda {
            1.0
        } else {
            lambda + delta
        };
        let mut lambdas = state.lambdas.clone();
        lambdas.push(next);
        let t = lambdas.len() - 1;
        let model = TemperingModel::new(target, &self.initial, &lambdas);
        let record = step(
            &model,
            t,
            &mut state.cloud,
            &mut state.log_weights,
            ResampleWhen::Always,
            self.resampling,
            &self.moves,
            &mut state.move_scale,
            state.seed,
        )?;
        state.lambdas = lambdas;
        state.log_evidence += record.log_evidence_increment;
        Ok(StageRecord {
            stage: t,
            lambda: next,
            increment: next - lambda,
            ess: record.ess,
            acceptance: record.acceptance,
            log_evidence_increment: record.log_evidence_increment,
            log_evidence: state.log_evidence,
            move_scale: record.move_scale,
        })
    }

    /// Initialise and run stages until `λ = 1`.
    ///
    /// # Errors
    /// As [`AdaptiveTempering::init`] and [`AdaptiveTempering::step`].
    pub fn run<T: LatentTarget>(&self, target: &T, seed: u64) -> Result<TemperingOutput, SmcError> {
        let mut state = self.init(target, seed)?;
        let mut stages = Vec::new();
        while !state.is_complete() {
            stages.push(self.step(&mut state, target)?);
        }
        Ok(TemperingOutput { state, stages })
    }
}

impl TemperingState {
    /// The current exponent `λ`.
    pub fn lambda(&self) -> f64 {
        self.lambdas.last().copied().unwrap_or(0.0)
    }

    /// The exponent schedule so far (`λ_0 = 0` first).
    pub fn lambdas(&self) -> &[f64] {
        &self.lambdas
    }

    /// Whether `λ = 1` has been reached.
    pub fn is_complete(&self) -> bool {
        self.lambda() >= 1.0
    }

    /// The particles with their caches (`log L` over all observations).
    pub fn cloud(&self) -> &Cloud {
        &self.cloud
    }

    /// Row-major particle positions.
    pub fn particles(&self) -> &[f64] {
        self.cloud.particles()
    }

    /// Log-weights.
    pub fn log_weights(&self) -> &[f64] {
        &self.log_weights
    }

    /// The normalised weights.
    ///
    /// # Errors
    /// Never for a state produced by [`AdaptiveTempering`].
    pub fn weights(&self) -> Result<Weights, SmcError> {
        Weights::from_log_weights(self.log_weights.clone())
    }

    /// Estimate of `log ∫ p̃(z) L(z)^λ dz` at the current `λ` (the log-evidence at `λ = 1`).
    pub fn log_evidence(&self) -> f64 {
        self.log_evidence
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The adapted move scale.
    pub fn move_scale(&self) -> f64 {
        self.move_scale
    }

    /// Weighted mean.
    ///
    /// # Errors
    /// As [`TemperingState::weights`].
    pub fn mean(&self) -> Result<Vec<f64>, SmcError> {
        summary::weighted_mean(self.particles(), self.cloud.dim(), &self.weights()?)
    }

    /// Weighted covariance (row-major `d × d`).
    ///
    /// # Errors
    /// As [`TemperingState::weights`].
    pub fn covariance(&self) -> Result<Vec<f64>, SmcError> {
        summary::weighted_covariance(self.particles(), self.cloud.dim(), &self.weights()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn increment_hits_the_target_cess() {
        // Uniform weights, log L spread over [−50, 0]: the chosen δ gives CESS = N/2 closely.
        let n = 200;
        let lw = vec![0.0; n];
        let ll: Vec<f64> = (0..n).map(|i| -50.0 * i as f64 / n as f64).collect();
        let d = next_increment(&lw, &ll, 0.0, 0.5, 1e-6);
        assert!(d > 1e-6 && d < 1.0);
        assert!((log_cess_fraction(&lw, &ll, d) - 0.5f64.ln()).abs() < 1e-9);
    }

    #[test]
    fn increment_is_clipped_and_guarded() {
        let lw = vec![0.0; 4];
        // A flat likelihood: CESS stays N, so the whole remaining step is taken.
        assert_eq!(next_increment(&lw, &[-3.0; 4], 0.25, 0.5, 1e-6), 0.75);
        // One particle infinitely better: even the minimum increment collapses the ESS.
        let ll = [0.0, -1e12, -1e12, -1e12];
        assert_eq!(next_increment(&lw, &ll, 0.0, 0.5, 1e-6), 1e-6);
        // Zero likelihood everywhere but one particle, at δ > 0.
        let ll = [0.0, f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        assert_eq!(next_increment(&lw, &ll, 0.0, 0.5, 1e-3), 1e-3);
    }
}
