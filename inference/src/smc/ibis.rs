//! Sequential adaptation: iterated batch importance sampling (IBIS, Chopin 2002).
//!
//! Particles start from the prior (more generally an initial distribution `m_0`, with importance
//! weights `p̃/m_0`). Each [`Ibis::update`] absorbs the next observation `t`: the weights are
//! multiplied by `p(y_t | z)`; if the ESS falls below `threshold · N` the particles are resampled
//! and rejuvenated by MCMC moves whose target is the *whole* posterior
//! `p(z) Π_{s ≤ t} p(y_s | z)`. The log-evidence estimate
//! `log Ẑ_t = log Ẑ_0 + Σ_{s ≤ t} log Σ_i W_i^{s−1} p(y_s | z_i)` is the log of an unbiased estimate
//! of `∫ p̃(z) Π_{s ≤ t} p(y_s | z) dz`.
//!
//! ```
//! use ofm_dsl::scalar::Scalar;
//! use ofm_inference::smc::{DiagonalGaussian, Ibis};
//! use ofm_inference::target::LatentTarget;
//!
//! /// z ~ N(0, 1), y_t ~ N(z, 1): after y = [1, 1] the posterior is N(2/3, 1/3).
//! struct Normal;
//! impl LatentTarget for Normal {
//!     fn dim(&self) -> usize { 1 }
//!     fn n_observations(&self) -> usize { 2 }
//!     fn log_prior<D: Scalar>(&self, z: &[D]) -> D { z[0] * z[0] * -0.5 }
//!     fn log_likelihood<D: Scalar>(&self, z: &[D], _t: usize) -> D {
//!         (z[0] - 1.0) * (z[0] - 1.0) * -0.5
//!     }
//! }
//!
//! let ibis = Ibis::new(DiagonalGaussian::standard(1)).particles(2000);
//! let mut state = ibis.init(&Normal, 7)?;
//! ibis.update_all(&mut state, &Normal)?;
//! let mean = state.mean()?[0];
//! assert!((mean - 2.0 / 3.0).abs() < 0.05);
//! # Ok::<(), ofm_inference::smc::SmcError>(())
//! ```

use serde::{Deserialize, Serialize};

use super::{
    Cloud, DiagonalGaussian, FeynmanKac, InitialDistribution, MoveConfig, ResampleWhen, Resampling,
    SmcError, TemperedPosterior, Weights, batch_log_likelihood, importance_log_weight, initialise,
    serde_f64s, step, summary,
};
use crate::target::LatentTarget;
use rand::rngs::ChaCha8Rng;

/// The Feynman–Kac model of IBIS: step `t ≥ 1` absorbs observation `t − 1`,
/// `G_t(z) = p(y_{t−1} | z)`, and `π_t ∝ p(z) Π_{s < t} p(y_s | z)`.
#[derive(Debug)]
pub struct IbisModel<'a, T, Q> {
    target: &'a T,
    initial: &'a Q,
}

impl<'a, T: LatentTarget, Q: InitialDistribution> IbisModel<'a, T, Q> {
    /// The model of `target` with initial distribution `initial`.
    pub fn new(target: &'a T, initial: &'a Q) -> Self {
        Self { target, initial }
    }
}

impl<T: LatentTarget, Q: InitialDistribution> FeynmanKac for IbisModel<'_, T, Q> {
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
        0
    }

    fn log_potential(&self, t: usize, cloud: &mut Cloud, out: &mut [f64]) -> Result<(), SmcError> {
        let obs = t.wrapping_sub(1);
        if t == 0 || cloud.n_observations() != obs {
            return Err(SmcError::CacheMismatch {
                cloud: cloud.n_observations(),
                density: obs,
            });
        }
        if obs >= self.target.n_observations() {
            return Err(SmcError::NoNewObservation {
                absorbed: obs,
                available: self.target.n_observations(),
            });
        }
        batch_log_likelihood(
            self.target,
            cloud.particles(),
            cloud.dim(),
            obs..obs + 1,
            out,
        )?;
        cloud.absorb(out);
        Ok(())
    }

    fn invariant(&self, t: usize) -> Result<TemperedPosterior<'_, T>, SmcError> {
        TemperedPosterior::new(self.target, t, 1.0)
    }
}

/// The IBIS engine's configuration (the initial distribution and tuning); the run itself lives in
/// an [`SmcState`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ibis<Q = DiagonalGaussian> {
    initial: Q,
    n_particles: usize,
    ess_threshold: f64,
    resampling: Resampling,
    moves: MoveConfig,
}

/// Per-update history of a run, one entry per absorbed observation.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SmcHistory {
    /// ESS after reweighting by each observation (before resampling).
    pub ess: Vec<f64>,
    /// Whether each update resampled and moved.
    pub resampled: Vec<bool>,
    /// Mean MH acceptance of each update's moves (`None` without moves).
    pub acceptance: Vec<Option<f64>>,
    /// The log-evidence estimate after each update.
    pub log_evidence: Vec<f64>,
}

/// A checkpointable IBIS run.
///
/// Randomness is keyed by `(seed, step, purpose, particle)` (see the [module docs](super)), so
/// the seed and the number of absorbed observations are the complete RNG state: a state saved
/// with serde and restored continues bit-identically.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SmcState {
    cloud: Cloud,
    #[serde(with = "serde_f64s")]
    log_weights: Vec<f64>,
    log_evidence: f64,
    seed: u64,
    move_scale: f64,
    history: SmcHistory,
}

/// What one [`Ibis::update`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpdateRecord {
    /// Index of the observation absorbed.
    pub observation: usize,
    /// ESS after reweighting, before any resampling.
    pub ess: f64,
    /// Whether the particles were resampled and moved.
    pub resampled: bool,
    /// Mean MH acceptance of the moves, if any.
    pub acceptance: Option<f64>,
    /// `log Σ_i W_i p(y_t | z_i)`.
    pub log_evidence_increment: f64,
    /// The log-evidence estimate after this update.
    pub log_evidence: f64,
    /// The move scale after adaptation.
    pub move_scale: f64,
}

impl<Q: InitialDistribution> Ibis<Q> {
    /// IBIS from `initial` (normally the prior) with the defaults: 1000 particles, resampling
    /// when ESS < 0.5·N, systematic resampling, one random-walk sweep per resampling.
    pub fn new(initial: Q) -> Self {
        Self {
            initial,
            n_particles: 1000,
            ess_threshold: 0.5,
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

    /// Resample when `ESS < threshold · N` (default 0.5; 1 resamples at every step, 0 never).
    #[must_use]
    pub fn ess_threshold(mut self, threshold: f64) -> Self {
        self.ess_threshold = threshold;
        self
    }

    /// Resampling scheme (default systematic).
    #[must_use]
    pub fn resampling(mut self, scheme: Resampling) -> Self {
        self.resampling = scheme;
        self
    }

    /// Rejuvenation moves (default: one random-walk sweep).
    #[must_use]
    pub fn moves(mut self, moves: MoveConfig) -> Self {
        self.moves = moves;
        self
    }

    /// The initial distribution.
    pub fn initial(&self) -> &Q {
        &self.initial
    }

    fn validate<T: LatentTarget>(&self, target: &T) -> Result<(), SmcError> {
        if self.initial.dim() != target.dim() {
            return Err(SmcError::DimensionMismatch {
                what: "initial distribution dimension",
                expected: target.dim(),
                found: self.initial.dim(),
            });
        }
        if !(0.0..=1.0).contains(&self.ess_threshold) {
            return Err(SmcError::InvalidConfig {
                parameter: "ess_threshold",
                value: self.ess_threshold,
                reason: "must lie in [0, 1]",
            });
        }
        self.moves.validate()
    }

    /// Draw the initial particles (no observation absorbed yet).
    ///
    /// # Errors
    /// Configuration and dimension errors; non-finite prior values; [`SmcError::Degenerate`] if
    /// the prior is zero at every draw.
    pub fn init<T: LatentTarget>(&self, target: &T, seed: u64) -> Result<SmcState, SmcError> {
        self.validate(target)?;
        let model = IbisModel::new(target, &self.initial);
        let (cloud, log_weights) = initialise(&model, self.n_particles, seed)?;
        let log_evidence = Weights::from_log_weights(log_weights.clone())?.log_mean();
        Ok(SmcState {
            move_scale: self.moves.initial_scale(cloud.dim()),
            cloud,
            log_weights,
            log_evidence,
            seed,
            history: SmcHistory::default(),
        })
    }

    /// Absorb the next observation of `target` (index `state.n_absorbed()`).
    ///
    /// The target carries the observations, so it may grow between calls (a new experiment
    /// appended). On error the state is unchanged.
    ///
    /// # Errors
    /// [`SmcError::NoNewObservation`] when the state has absorbed everything,
    /// [`SmcError::DimensionMismatch`] for a target of another dimension,
    /// [`SmcError::Degenerate`] if the observation has zero likelihood at every particle, and
    /// the target's non-finite value errors.
    pub fn update<T: LatentTarget>(
        &self,
        state: &mut SmcState,
        target: &T,
    ) -> Result<UpdateRecord, SmcError> {
        self.validate(target)?;
        if target.dim() != state.cloud.dim() {
            return Err(SmcError::DimensionMismatch {
                what: "target dimension vs state",
                expected: state.cloud.dim(),
                found: target.dim(),
            });
        }
        let observation = state.n_absorbed();
        if observation >= target.n_observations() {
            return Err(SmcError::NoNewObservation {
                absorbed: observation,
                available: target.n_observations(),
            });
        }
        let model = IbisModel::new(target, &self.initial);
        let record = step(
            &model,
            observation + 1,
            &mut state.cloud,
            &mut state.log_weights,
            ResampleWhen::EssBelow(self.ess_threshold),
            self.resampling,
            &self.moves,
            &mut state.move_scale,
            state.seed,
        )?;
        state.log_evidence += record.log_evidence_increment;
        let h = &mut state.history;
        h.ess.push(record.ess);
        h.resampled.push(record.resampled);
        h.acceptance.push(record.acceptance);
        h.log_evidence.push(state.log_evidence);
        Ok(UpdateRecord {
            observation,
            ess: record.ess,
            resampled: record.resampled,
            acceptance: record.acceptance,
            log_evidence_increment: record.log_evidence_increment,
            log_evidence: state.log_evidence,
            move_scale: record.move_scale,
        })
    }

    /// Absorb every observation of `target` not yet absorbed.
    ///
    /// # Errors
    /// As [`Ibis::update`]; the state keeps the updates completed before the error.
    pub fn update_all<T: LatentTarget>(
        &self,
        state: &mut SmcState,
        target: &T,
    ) -> Result<Vec<UpdateRecord>, SmcError> {
        self.update_all_observed(state, target, |_, _| {})
    }

    /// [`update_all`](Ibis::update_all), calling `observe` with the state and the record after
    /// every update (e.g. to report progress).
    ///
    /// # Errors
    /// As [`Ibis::update`]; the state keeps the updates completed before the error.
    pub fn update_all_observed<T: LatentTarget>(
        &self,
        state: &mut SmcState,
        target: &T,
        mut observe: impl FnMut(&SmcState, &UpdateRecord),
    ) -> Result<Vec<UpdateRecord>, SmcError> {
        let mut records = Vec::new();
        while state.n_absorbed() < target.n_observations() {
            let record = self.update(state, target)?;
            observe(state, &record);
            records.push(record);
        }
        Ok(records)
    }
}

impl SmcState {
    /// The particles with their caches.
    pub fn cloud(&self) -> &Cloud {
        &self.cloud
    }

    /// Row-major particle positions.
    pub fn particles(&self) -> &[f64] {
        self.cloud.particles()
    }

    /// Log-weights (all 0 right after a resampling).
    pub fn log_weights(&self) -> &[f64] {
        &self.log_weights
    }

    /// The normalised weights.
    ///
    /// # Errors
    /// Never for a state produced by [`Ibis`]; a hand-edited state may be degenerate.
    pub fn weights(&self) -> Result<Weights, SmcError> {
        Weights::from_log_weights(self.log_weights.clone())
    }

    /// Estimate of `log ∫ p̃(z) Π_{t < n} p(y_t | z) dz` over the absorbed observations.
    pub fn log_evidence(&self) -> f64 {
        self.log_evidence
    }

    /// Number of observations absorbed (the step counter).
    pub fn n_absorbed(&self) -> usize {
        self.cloud.n_observations()
    }

    /// The seed all streams are keyed by.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The adapted move scale.
    pub fn move_scale(&self) -> f64 {
        self.move_scale
    }

    /// Histories of ESS, resampling, acceptance and evidence.
    pub fn history(&self) -> &SmcHistory {
        &self.history
    }

    /// Weighted posterior mean.
    ///
    /// # Errors
    /// As [`SmcState::weights`].
    pub fn mean(&self) -> Result<Vec<f64>, SmcError> {
        summary::weighted_mean(self.particles(), self.cloud.dim(), &self.weights()?)
    }

    /// Weighted posterior covariance (row-major `d × d`).
    ///
    /// # Errors
    /// As [`SmcState::weights`].
    pub fn covariance(&self) -> Result<Vec<f64>, SmcError> {
        summary::weighted_covariance(self.particles(), self.cloud.dim(), &self.weights()?)
    }

    /// Weighted quantiles of one coordinate.
    ///
    /// # Errors
    /// As [`summary::weighted_quantiles`].
    pub fn quantiles(
        &self,
        coordinate: usize,
        probabilities: &[f64],
    ) -> Result<Vec<f64>, SmcError> {
        summary::weighted_quantiles(
            self.particles(),
            self.cloud.dim(),
            &self.weights()?,
            coordinate,
            probabilities,
        )
    }
}
