//! Sequential Monte Carlo over one object's latent (Chopin's design).
//!
//! The pieces are kept apart as in the `particles` library:
//!
//! - a **Feynman–Kac model** ([`FeynmanKac`]): the initial draw `M_0` with its importance weight,
//!   the log-potential `log G_t` of each step, and the distribution `π_t` the particles target
//!   after step `t` (which the MCMC move after step `t` leaves invariant). Two models ship:
//!   [`ibis::IbisModel`] (one observation per step, Chopin 2002) and
//!   [`tempering::TemperingModel`] (likelihood exponents `λ_0 = 0 < … < λ_T = 1`);
//! - the **driver** ([`initialise`], [`step`]): reweight, ESS-triggered resampling, moves;
//! - **resampling schemes** as pure functions ([`resampling`]);
//! - an **immutable weights value** ([`Weights`]);
//! - **MCMC moves** ([`moves`]): random-walk Metropolis and MALA, exact for `π_t`;
//! - **summaries** ([`summary`]): weighted mean, covariance, quantiles.
//!
//! The engines a user drives are [`Ibis`] (adapt as observations arrive) and
//! [`AdaptiveTempering`] (fit a batch of observations at once). Both estimate the log-evidence
//! `log ∫ p̃(z) Π_t p(y_t | z) dz`, where `p̃` is the target's [`LatentTarget::log_prior`] as
//! written (so an unnormalised prior shifts the estimate by its log normaliser).
//!
//! **Determinism.** Every random number is drawn from a ChaCha8 stream keyed by
//! `(seed, step, purpose, particle)` ([`particle_rng`]); reductions run in particle order. A run is
//! therefore bit-identical for any rayon thread count, and the state's "RNG state" is just its
//! seed and step counter, which makes checkpoints small and exact.

use std::ops::Range;

use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::target::{LatentTarget, log_prior_and_grad};
use ofm_dsl::network::LATENT_CHUNK;

pub mod ibis;
pub mod moves;
pub mod resampling;
pub mod summary;
pub mod tempering;
pub mod weights;

pub use ibis::{Ibis, IbisModel, SmcHistory, SmcState, UpdateRecord};
pub use moves::{MoveConfig, MoveKernel, MoveReport, ProposalShape, apply_moves};
pub use resampling::Resampling;
pub use tempering::{
    AdaptiveTempering, StageRecord, TemperingModel, TemperingOutput, TemperingState,
};
pub use weights::Weights;

/// Errors of the SMC engines. Every variant carries the offending values.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SmcError {
    /// No particles (or no weights) were given.
    #[error("empty particle set")]
    Empty,
    /// Every log-weight is `−∞`: no particle is compatible with the data.
    #[error("all {n_particles} log-weights are -inf: the particle system is degenerate")]
    Degenerate {
        /// Number of particles.
        n_particles: usize,
    },
    /// A log-weight is `NaN` or `+∞`.
    #[error("log-weight {index} is {value}")]
    InvalidLogWeight {
        /// Particle index.
        index: usize,
        /// The offending log-weight.
        value: f64,
    },
    /// A resampling weight is negative or not finite.
    #[error("weight {index} is {value}; weights must be finite and non-negative")]
    InvalidWeight {
        /// Particle index.
        index: usize,
        /// The offending weight.
        value: f64,
    },
    /// All resampling weights are zero (or their sum overflows).
    #[error("the {n_particles} weights sum to zero or overflow")]
    ZeroTotalWeight {
        /// Number of weights.
        n_particles: usize,
    },
    /// Dimensions disagree (latent dimension, particle buffer, initial distribution).
    #[error("{what}: expected {expected}, found {found}")]
    DimensionMismatch {
        /// Which quantity disagrees.
        what: &'static str,
        /// The expected size.
        expected: usize,
        /// The size found.
        found: usize,
    },
    /// A configuration value is out of its range.
    #[error("invalid {parameter} = {value}: {reason}")]
    InvalidConfig {
        /// Parameter name.
        parameter: &'static str,
        /// The offending value.
        value: f64,
        /// The valid range.
        reason: &'static str,
    },
    /// The state has already absorbed every observation the target holds.
    #[error("no new observation: {absorbed} absorbed, {available} available")]
    NoNewObservation {
        /// Observations absorbed by the state.
        absorbed: usize,
        /// Observations the target holds.
        available: usize,
    },
    /// More observations were requested than the target holds.
    #[error("{requested} observations requested, the target holds {available}")]
    NotEnoughObservations {
        /// Observations requested.
        requested: usize,
        /// Observations the target holds.
        available: usize,
    },
    /// The target returned a `NaN` or `+∞` log-likelihood.
    #[error("log-likelihood of observations {observations:?} at particle {particle} is {value}")]
    NonFiniteLikelihood {
        /// The observation range evaluated.
        observations: Range<usize>,
        /// Particle index.
        particle: usize,
        /// The offending value.
        value: f64,
    },
    /// The target returned a `NaN` or `+∞` log-prior (or log-posterior).
    #[error("log-density at particle {particle} is {value}")]
    NonFiniteDensity {
        /// Particle index.
        particle: usize,
        /// The offending value.
        value: f64,
    },
    /// A gradient coordinate is not finite where the density is finite.
    #[error("gradient coordinate {coordinate} at particle {particle} is {value}")]
    NonFiniteGradient {
        /// Particle index.
        particle: usize,
        /// Coordinate.
        coordinate: usize,
        /// The offending value.
        value: f64,
    },
    /// A cloud's cached log-likelihoods cover a different set of observations than the density
    /// a move targets.
    #[error("cloud caches {cloud} observations, the move targets {density}")]
    CacheMismatch {
        /// Observations cached by the cloud.
        cloud: usize,
        /// Observations of the move's target density.
        density: usize,
    },
    /// A quantile probability outside `[0, 1]`.
    #[error("quantile probability {value} is outside [0, 1]")]
    InvalidProbability {
        /// The offending probability.
        value: f64,
    },
    /// A coordinate index beyond the latent dimension.
    #[error("coordinate {coordinate} out of range for dimension {dim}")]
    CoordinateOutOfRange {
        /// Coordinate requested.
        coordinate: usize,
        /// Latent dimension.
        dim: usize,
    },
    /// Tempering has already reached `λ = 1`.
    #[error("tempering is complete (lambda = 1 after {stages} stages)")]
    TemperingComplete {
        /// Stages run.
        stages: usize,
    },
    /// Tempering hit its stage limit before reaching `λ = 1`.
    #[error("tempering stalled at lambda = {lambda} after {stages} stages")]
    TemperingStalled {
        /// Stages run.
        stages: usize,
        /// Exponent reached.
        lambda: f64,
    },
}

/// Purposes of the random streams, the third component of a stream key.
pub mod stream {
    /// Initial draws `M_0`, one stream per particle.
    pub const INITIAL: u64 = 0;
    /// Resampling, one stream per step (particle index 0).
    pub const RESAMPLE: u64 = 1;
    /// MCMC sweep `k` of a step uses purpose `MOVE + k`, one stream per particle.
    pub const MOVE: u64 = 2;
}

/// The random stream keyed by `(seed, step, purpose, particle)`.
///
/// The four words form the 256-bit ChaCha8 key, so distinct keys give independent streams and
/// no stream depends on how many numbers another consumed.
pub fn particle_rng(seed: u64, step: u64, purpose: u64, particle: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&step.to_le_bytes());
    key[16..24].copy_from_slice(&purpose.to_le_bytes());
    key[24..].copy_from_slice(&particle.to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

/// Serde for `f64` vectors that may hold `±∞` or `NaN` (JSON has no literal for them): finite
/// values as numbers, the others as the strings `"-inf"`, `"inf"`, `"nan"`.
pub(crate) mod serde_f64s {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Number(f64),
        Special(String),
    }

    pub(crate) fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(v.iter().map(|&x| {
            if x.is_finite() {
                Repr::Number(x)
            } else if x.is_nan() {
                Repr::Special("nan".into())
            } else if x > 0.0 {
                Repr::Special("inf".into())
            } else {
                Repr::Special("-inf".into())
            }
        }))
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        let raw = Vec::<Repr>::deserialize(d)?;
        raw.into_iter()
            .map(|r| match r {
                Repr::Number(x) => Ok(x),
                Repr::Special(s) => match s.as_str() {
                    "-inf" => Ok(f64::NEG_INFINITY),
                    "inf" => Ok(f64::INFINITY),
                    "nan" => Ok(f64::NAN),
                    other => Err(serde::de::Error::custom(format!(
                        "expected a number, \"-inf\", \"inf\" or \"nan\", found {other:?}"
                    ))),
                },
            })
            .collect()
    }
}

/// The initial distribution `M_0` of the particles (usually the prior).
pub trait InitialDistribution: Sync {
    /// Dimension of a draw.
    fn dim(&self) -> usize;
    /// Draw one particle into `z` (`dim` wide).
    fn sample(&self, rng: &mut ChaCha8Rng, z: &mut [f64]);
    /// Normalised log-density at `z`; the initial importance weight is
    /// `log p̃(z) − log m_0(z)`.
    fn log_density(&self, z: &[f64]) -> f64;
}

/// A Gaussian with diagonal covariance, `N(mean, diag(sd²))`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiagonalGaussian {
    mean: Vec<f64>,
    sd: Vec<f64>,
}

impl DiagonalGaussian {
    /// `N(mean, diag(sd²))`.
    ///
    /// # Errors
    /// [`SmcError::DimensionMismatch`] if the lengths differ or are zero,
    /// [`SmcError::InvalidConfig`] for a non-finite mean or a non-positive / non-finite sd.
    pub fn new(mean: Vec<f64>, sd: Vec<f64>) -> Result<Self, SmcError> {
        if mean.len() != sd.len() || mean.is_empty() {
            return Err(SmcError::DimensionMismatch {
                what: "standard deviations of the diagonal Gaussian",
                expected: mean.len(),
                found: sd.len(),
            });
        }
        if let Some(&m) = mean.iter().find(|m| !m.is_finite()) {
            return Err(SmcError::InvalidConfig {
                parameter: "mean",
                value: m,
                reason: "must be finite",
            });
        }
        if let Some(&s) = sd.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(SmcError::InvalidConfig {
                parameter: "sd",
                value: s,
                reason: "must be finite and positive",
            });
        }
        Ok(Self { mean, sd })
    }

    /// The standard normal `N(0, I_dim)`, ofm's default latent prior.
    pub fn standard(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            sd: vec![1.0; dim],
        }
    }

    /// Means.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Standard deviations.
    pub fn sd(&self) -> &[f64] {
        &self.sd
    }
}

impl InitialDistribution for DiagonalGaussian {
    fn dim(&self) -> usize {
        self.mean.len()
    }

    fn sample(&self, rng: &mut ChaCha8Rng, z: &mut [f64]) {
        for ((zi, m), s) in z.iter_mut().zip(&self.mean).zip(&self.sd) {
            let e: f64 = StandardNormal.sample(rng);
            *zi = m + s * e;
        }
    }

    fn log_density(&self, z: &[f64]) -> f64 {
        const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;
        z.iter()
            .zip(&self.mean)
            .zip(&self.sd)
            .map(|((zi, m), s)| {
                let u = (zi - m) / s;
                -0.5 * u * u - s.ln() - HALF_LN_2PI
            })
            .sum()
    }
}

/// Particles (row-major, `dim` wide) with their cached log-prior and log-likelihood.
///
/// `log_likelihood()[p] = Σ_{t < n_observations} log p(y_t | z_p)`: the cache lets reweighting and
/// MH acceptance reuse what was already computed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cloud {
    dim: usize,
    n_observations: usize,
    particles: Vec<f64>,
    #[serde(with = "serde_f64s")]
    log_prior: Vec<f64>,
    #[serde(with = "serde_f64s")]
    log_lik: Vec<f64>,
}

/// Particles per cell of the [`locality_order`]: the network grid pass's run
/// ([`LATENT_CHUNK`]), over which it skips the ReLUs that keep their sign.
const RUN: usize = LATENT_CHUNK;

/// Particles per call of [`LatentTarget::log_likelihood_batch`]: whole runs, so that each call's
/// runs are cells of the order; several, so that a call's setup (per network member, the
/// parameters' conversion and the terms that depend on the observations alone) is shared by
/// them. Fixed, so that results never depend on the thread count.
const BATCH: usize = RUNS_PER_BATCH * RUN;
const RUNS_PER_BATCH: usize = 4;

/// `out[p] = Σ_{t ∈ range} log p(y_t | z_p)` for every particle, in parallel chunks, checked.
pub(crate) fn batch_log_likelihood<T: LatentTarget + ?Sized>(
    target: &T,
    particles: &[f64],
    dim: usize,
    range: Range<usize>,
    out: &mut [f64],
) -> Result<(), SmcError> {
    chunked_log_likelihood(target, particles, dim, range.clone(), out);
    check_likelihoods(out, range)
}

/// `out[p] = Σ_{t ∈ range} log p(y_t | z_p)` for every particle, unchecked: the particles in
/// [`locality_order`], [`BATCH`] per call, in parallel.
pub(crate) fn chunked_log_likelihood<T: LatentTarget + ?Sized>(
    target: &T,
    particles: &[f64],
    dim: usize,
    range: Range<usize>,
    out: &mut [f64],
) {
    let order = locality_order(particles, dim);
    let mut gathered = Vec::with_capacity(particles.len());
    for &p in &order {
        gathered.extend_from_slice(&particles[p * dim..(p + 1) * dim]);
    }
    let mut values = vec![0.0; order.len()];
    gathered
        .par_chunks(BATCH * dim)
        .zip(values.par_chunks_mut(BATCH))
        .for_each(|(p, o)| target.log_likelihood_batch(p, range.clone(), o));
    for (&p, &v) in order.iter().zip(&values) {
        out[p] = v;
    }
}

/// The particles (rows of `particles`, `dim` wide) ordered so that each run of [`RUN`] holds
/// nearby ones: a k-d split, each cell halved at a multiple of `RUN` along its widest
/// coordinate, ties by index. A network target's batched pass skips the work its ReLUs do not
/// vary within a run, and a compact run leaves most of them fixed. The order is a function
/// of the particles alone, so results stay independent of the thread count.
pub(crate) fn locality_order(particles: &[f64], dim: usize) -> Vec<usize> {
    fn split(order: &mut [usize], particles: &[f64], dim: usize) {
        if order.len() <= RUN {
            return;
        }
        let coordinate = |p: usize, axis: usize| particles[p * dim + axis];
        let spread = |axis: usize| {
            let (lo, hi) = order
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &p| {
                    (lo.min(coordinate(p, axis)), hi.max(coordinate(p, axis)))
                });
            hi - lo
        };
        let axis = (0..dim)
            .map(|axis| (axis, spread(axis)))
            .fold((0, f64::NEG_INFINITY), |best, (axis, s)| {
                if s > best.1 { (axis, s) } else { best }
            })
            .0;
        let mid = (order.len() / 2).div_ceil(RUN) * RUN;
        order.select_nth_unstable_by(mid, |&a, &b| {
            coordinate(a, axis)
                .total_cmp(&coordinate(b, axis))
                .then(a.cmp(&b))
        });
        let (left, right) = order.split_at_mut(mid);
        rayon::join(
            || split(left, particles, dim),
            || split(right, particles, dim),
        );
    }
    let mut order: Vec<usize> = (0..particles.len().checked_div(dim).unwrap_or(0)).collect();
    split(&mut order, particles, dim);
    order
}

pub(crate) fn check_likelihoods(values: &[f64], range: Range<usize>) -> Result<(), SmcError> {
    match values
        .iter()
        .position(|v| v.is_nan() || *v == f64::INFINITY)
    {
        Some(particle) => Err(SmcError::NonFiniteLikelihood {
            observations: range,
            particle,
            value: values[particle],
        }),
        None => Ok(()),
    }
}

/// `log p(z_p)` for every particle, in parallel, checked.
pub(crate) fn batch_log_prior<T: LatentTarget + ?Sized>(
    target: &T,
    particles: &[f64],
    dim: usize,
) -> Result<Vec<f64>, SmcError> {
    let out: Vec<f64> = particles
        .par_chunks(dim)
        .map(|z| target.log_prior::<f64>(z))
        .collect();
    match out.iter().position(|v| v.is_nan() || *v == f64::INFINITY) {
        Some(particle) => Err(SmcError::NonFiniteDensity {
            particle,
            value: out[particle],
        }),
        None => Ok(out),
    }
}

impl Cloud {
    /// A cloud of the given particles with caches computed from `target` over observations
    /// `0..n_observations`.
    ///
    /// # Errors
    /// [`SmcError::DimensionMismatch`] for a zero dimension or a buffer that is not a whole number
    /// of rows, [`SmcError::Empty`], [`SmcError::NotEnoughObservations`], and the non-finite
    /// density errors of the target.
    pub fn from_particles<T: LatentTarget + ?Sized>(
        target: &T,
        particles: Vec<f64>,
        n_observations: usize,
    ) -> Result<Self, SmcError> {
        let dim = target.dim();
        if dim == 0 || !particles.len().is_multiple_of(dim) {
            return Err(SmcError::DimensionMismatch {
                what: "particle buffer length (a multiple of the latent dimension)",
                expected: dim.max(1) * particles.len().div_ceil(dim.max(1)),
                found: particles.len(),
            });
        }
        if particles.is_empty() {
            return Err(SmcError::Empty);
        }
        if n_observations > target.n_observations() {
            return Err(SmcError::NotEnoughObservations {
                requested: n_observations,
                available: target.n_observations(),
            });
        }
        let log_prior = batch_log_prior(target, &particles, dim)?;
        let mut log_lik = vec![0.0; particles.len() / dim];
        batch_log_likelihood(target, &particles, dim, 0..n_observations, &mut log_lik)?;
        Ok(Self {
            dim,
            n_observations,
            particles,
            log_prior,
            log_lik,
        })
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.log_prior.len()
    }

    /// Whether the cloud has no particle (never, for clouds built by this crate).
    pub fn is_empty(&self) -> bool {
        self.log_prior.is_empty()
    }

    /// Latent dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of observations the cached log-likelihoods cover (`0..n`).
    pub fn n_observations(&self) -> usize {
        self.n_observations
    }

    /// Row-major particle positions.
    pub fn particles(&self) -> &[f64] {
        &self.particles
    }

    /// Particle `p`.
    pub fn particle(&self, p: usize) -> &[f64] {
        &self.particles[p * self.dim..(p + 1) * self.dim]
    }

    /// Cached `log p(z_p)`.
    pub fn log_prior(&self) -> &[f64] {
        &self.log_prior
    }

    /// Cached `Σ_{t < n_observations} log p(y_t | z_p)`.
    pub fn log_likelihood(&self) -> &[f64] {
        &self.log_lik
    }

    /// The cloud of the particles `ancestors[k]`, caches included.
    pub fn resampled(&self, ancestors: &[usize]) -> Self {
        let d = self.dim;
        let mut particles = Vec::with_capacity(ancestors.len() * d);
        for &a in ancestors {
            particles.extend_from_slice(&self.particles[a * d..(a + 1) * d]);
        }
        Self {
            dim: d,
            n_observations: self.n_observations,
            particles,
            log_prior: ancestors.iter().map(|&a| self.log_prior[a]).collect(),
            log_lik: ancestors.iter().map(|&a| self.log_lik[a]).collect(),
        }
    }

    /// Add observation `n_observations`'s log-likelihoods to the cache.
    pub(crate) fn absorb(&mut self, log_lik_t: &[f64]) {
        for (c, l) in self.log_lik.iter_mut().zip(log_lik_t) {
            *c += l;
        }
        self.n_observations += 1;
    }

    pub(crate) fn set(&mut self, p: usize, z: &[f64], log_prior: f64, log_lik: f64) {
        self.particles[p * self.dim..(p + 1) * self.dim].copy_from_slice(z);
        self.log_prior[p] = log_prior;
        self.log_lik[p] = log_lik;
    }
}

/// `log π_β(z) = log p(z) + β Σ_{t<n} log p(y_t | z)`: the tempered posterior a move targets.
///
/// `β = 1` with `n` observations is IBIS's `π_n`; `n` = all observations with `β = λ` is
/// tempering's `π_λ`.
pub struct TemperedPosterior<'a, T: ?Sized> {
    target: &'a T,
    n_observations: usize,
    beta: f64,
}

impl<T: ?Sized> Clone for TemperedPosterior<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T: ?Sized> Copy for TemperedPosterior<'_, T> {}

impl<T: ?Sized> std::fmt::Debug for TemperedPosterior<'_, T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TemperedPosterior")
            .field("n_observations", &self.n_observations)
            .field("beta", &self.beta)
            .finish_non_exhaustive()
    }
}

/// `(log p(z), Σ log p(y_t | z), ∇ log π_β(z))`.
pub(crate) type PartsAndGrad = (f64, f64, Vec<f64>);

/// `lp + β·ll`, with a zero prior dominating and `0·(−∞) = 0` at `β = 0`.
#[inline]
pub(crate) fn tempered(log_prior: f64, log_lik: f64, beta: f64) -> f64 {
    if log_prior == f64::NEG_INFINITY {
        f64::NEG_INFINITY
    } else if beta == 0.0 {
        log_prior
    } else {
        log_prior + beta * log_lik
    }
}

impl<'a, T: LatentTarget + ?Sized> TemperedPosterior<'a, T> {
    /// `p(z) [Π_{t<n} p(y_t | z)]^β`.
    ///
    /// # Errors
    /// [`SmcError::NotEnoughObservations`] if `n_observations` exceeds the target's,
    /// [`SmcError::InvalidConfig`] unless `0 ≤ β ≤ 1`.
    pub fn new(target: &'a T, n_observations: usize, beta: f64) -> Result<Self, SmcError> {
        if n_observations > target.n_observations() {
            return Err(SmcError::NotEnoughObservations {
                requested: n_observations,
                available: target.n_observations(),
            });
        }
        if !(0.0..=1.0).contains(&beta) {
            return Err(SmcError::InvalidConfig {
                parameter: "beta",
                value: beta,
                reason: "the likelihood exponent must lie in [0, 1]",
            });
        }
        Ok(Self {
            target,
            n_observations,
            beta,
        })
    }

    /// The target.
    pub fn target(&self) -> &'a T {
        self.target
    }

    /// Observations `0..n` in the likelihood.
    pub fn n_observations(&self) -> usize {
        self.n_observations
    }

    /// Likelihood exponent β.
    pub fn beta(&self) -> f64 {
        self.beta
    }

    /// `log π_β` from cached parts.
    pub fn combine(&self, log_prior: f64, log_lik: f64) -> f64 {
        tempered(log_prior, log_lik, self.beta)
    }

    /// `log π_β(z)` (up to the normalising constant).
    pub fn log_density(&self, z: &[f64]) -> f64 {
        let lp = self.target.log_prior::<f64>(z);
        let mut ll = [0.0];
        self.target
            .log_likelihood_batch(z, 0..self.n_observations, &mut ll);
        self.combine(lp, ll[0])
    }

    /// `(log p(z), Σ log p(y_t | z), ∇ log π_β(z))` for MALA, particle `p` naming errors.
    ///
    /// A point of zero density gets `(−∞, −∞, 0)`: MH rejects it before the gradient matters.
    pub(crate) fn parts_and_grad(
        &self,
        z: &[f64],
        particle: usize,
    ) -> Result<PartsAndGrad, SmcError> {
        let (post, grad_post) = self.target.log_posterior_and_grad(z, self.n_observations);
        let (lp, grad) = if self.beta == 1.0 {
            (self.target.log_prior::<f64>(z), grad_post)
        } else {
            let (lp, grad_prior) = log_prior_and_grad(self.target, z);
            let g = grad_prior
                .iter()
                .zip(&grad_post)
                .map(|(gp, gq)| gp + self.beta * (gq - gp))
                .collect();
            (lp, g)
        };
        for v in [lp, post] {
            if v.is_nan() || v == f64::INFINITY {
                return Err(SmcError::NonFiniteDensity { particle, value: v });
            }
        }
        if lp == f64::NEG_INFINITY || post == f64::NEG_INFINITY {
            return Ok((lp, f64::NEG_INFINITY, vec![0.0; z.len()]));
        }
        if let Some((coordinate, &value)) = grad.iter().enumerate().find(|(_, g)| !g.is_finite()) {
            return Err(SmcError::NonFiniteGradient {
                particle,
                coordinate,
                value,
            });
        }
        Ok((lp, post - lp, grad))
    }
}

/// A Feynman–Kac model of an SMC sampler over a static latent.
///
/// Step 0 draws the particles from `M_0` with log-weights `log G_0`; step `t ≥ 1` multiplies the
/// weights by `G_t`. After step `t` the weighted particles target [`FeynmanKac::invariant`]`(t)`,
/// and the MCMC move applied after a resampling at step `t` leaves that distribution invariant.
pub trait FeynmanKac: Sync {
    /// The latent target the model is built on.
    type Target: LatentTarget;

    /// The target.
    fn target(&self) -> &Self::Target;

    /// `M_0`: draw one initial particle into `z`.
    fn sample_initial(&self, rng: &mut ChaCha8Rng, z: &mut [f64]);

    /// `log G_0(z)`, the initial importance weight given the particle's `log p̃(z)`.
    fn log_initial_weight(&self, z: &[f64], log_prior: f64) -> f64;

    /// Observations `0..n` whose log-likelihood the initial cloud caches.
    fn initial_observations(&self) -> usize;

    /// `out[p] = log G_t(z_p)` for step `t ≥ 1`. May extend the cloud's cache (IBIS adds
    /// observation `t − 1`), so that it describes `π_t` afterwards.
    ///
    /// # Errors
    /// Invalid steps and non-finite likelihoods.
    fn log_potential(&self, t: usize, cloud: &mut Cloud, out: &mut [f64]) -> Result<(), SmcError>;

    /// `π_t`, the distribution targeted after step `t`.
    ///
    /// # Errors
    /// If `t` is not a step of the model.
    fn invariant(&self, t: usize) -> Result<TemperedPosterior<'_, Self::Target>, SmcError>;
}

/// `log G_0 = log p̃(z) − log m_0(z)` for an initial distribution `m_0`.
pub(crate) fn importance_log_weight<Q: InitialDistribution + ?Sized>(
    initial: &Q,
    z: &[f64],
    log_prior: f64,
) -> f64 {
    if log_prior == f64::NEG_INFINITY {
        f64::NEG_INFINITY
    } else {
        log_prior - initial.log_density(z)
    }
}

/// Step 0 of any Feynman–Kac model: `n` particles from `M_0` (particle `p` from stream
/// `(seed, 0, INITIAL, p)`), their caches, and their log-weights `log G_0`.
///
/// # Errors
/// [`SmcError::Empty`] for `n = 0`, [`SmcError::DimensionMismatch`] for a zero-dimensional
/// target, and the target's non-finite density errors.
pub fn initialise<M: FeynmanKac>(
    model: &M,
    n: usize,
    seed: u64,
) -> Result<(Cloud, Vec<f64>), SmcError> {
    let target = model.target();
    let d = target.dim();
    if d == 0 {
        return Err(SmcError::DimensionMismatch {
            what: "latent dimension",
            expected: 1,
            found: 0,
        });
    }
    if n == 0 {
        return Err(SmcError::Empty);
    }
    let mut particles = vec![0.0; n * d];
    particles.par_chunks_mut(d).enumerate().for_each(|(p, z)| {
        let mut rng = particle_rng(seed, 0, stream::INITIAL, p as u64);
        model.sample_initial(&mut rng, z);
    });
    let cloud = Cloud::from_particles(target, particles, model.initial_observations())?;
    let log_weights: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|p| model.log_initial_weight(cloud.particle(p), cloud.log_prior[p]))
        .collect();
    if let Some(index) = log_weights
        .iter()
        .position(|v| v.is_nan() || *v == f64::INFINITY)
    {
        return Err(SmcError::InvalidLogWeight {
            index,
            value: log_weights[index],
        });
    }
    Ok((cloud, log_weights))
}

/// When the driver resamples.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum ResampleWhen {
    /// At every step (tempering).
    Always,
    /// When `ESS < fraction · N` (IBIS; 0.5 by default).
    EssBelow(f64),
}

/// What one driver step did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// The step `t`.
    pub step: usize,
    /// ESS after reweighting, before any resampling.
    pub ess: f64,
    /// Whether the particles were resampled (and moved).
    pub resampled: bool,
    /// Mean MH acceptance rate of the moves, if any were made.
    pub acceptance: Option<f64>,
    /// `log Σ_i W_i^{t−1} G_t(z_i)`, this step's factor of the evidence estimate.
    pub log_evidence_increment: f64,
    /// The move scale after adaptation.
    pub move_scale: f64,
}

/// Step `t ≥ 1` of any Feynman–Kac model: reweight by `G_t`, resample when `when` says so, and
/// then apply `moves` (invariant for `π_t`; proposals shaped by the weighted cloud before
/// resampling). Resampling uses stream `(seed, t, RESAMPLE, 0)`, moves `(seed, t, MOVE + k, p)`.
///
/// The step is atomic: on error, `cloud`, `log_weights` and `move_scale` are left unchanged.
///
/// # Errors
/// [`SmcError::Degenerate`] if every particle gets weight zero; the model's and the target's
/// errors.
pub fn step<M: FeynmanKac>(
    model: &M,
    t: usize,
    cloud: &mut Cloud,
    log_weights: &mut Vec<f64>,
    when: ResampleWhen,
    resampling: Resampling,
    moves: &MoveConfig,
    move_scale: &mut f64,
    seed: u64,
) -> Result<StepRecord, SmcError> {
    let previous = Weights::from_log_weights(log_weights.clone())?;
    let mut next_cloud = cloud.clone();
    let mut potential = vec![0.0; cloud.len()];
    model.log_potential(t, &mut next_cloud, &mut potential)?;
    let new_lw: Vec<f64> = log_weights
        .iter()
        .zip(&potential)
        .map(|(lw, g)| lw + g)
        .collect();
    let weights = Weights::from_log_weights(new_lw)?;
    let increment = weights.log_sum() - previous.log_sum();
    let ess = weights.ess();
    let resample = match when {
        ResampleWhen::Always => true,
        ResampleWhen::EssBelow(fraction) => ess < fraction * weights.len() as f64,
    };
    let mut scale = *move_scale;
    let mut acceptance = None;
    let final_lw = if resample {
        let shape = ProposalShape::from_weighted(
            next_cloud.particles(),
            next_cloud.dim(),
            weights.normalised(),
        )?;
        let mut rng = particle_rng(seed, t as u64, stream::RESAMPLE, 0);
        let ancestors = resampling.resample(weights.normalised(), weights.len(), &mut rng)?;
        next_cloud = next_cloud.resampled(&ancestors);
        if moves.n_moves > 0 {
            let density = model.invariant(t)?;
            let report = apply_moves(
                &density,
                &mut next_cloud,
                &shape,
                moves,
                &mut scale,
                seed,
                t as u64,
            )?;
            acceptance = report.mean_acceptance();
        }
        vec![0.0; weights.len()]
    } else {
        weights.log_weights().to_vec()
    };
    *cloud = next_cloud;
    *log_weights = final_lw;
    *move_scale = scale;
    Ok(StepRecord {
        step: t,
        ess,
        resampled: resample,
        acceptance,
        log_evidence_increment: increment,
        move_scale: scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The locality order is a permutation whose runs of `RUN` are whole k-d cells, and
    /// compact: on 1000 uniform points of the unit square the runs' bounding boxes do not
    /// overlap (a run straddling two cells would overlap its neighbours'), and each is a small
    /// part of the square (a cell of 64 points has about 1/16 of the area, so well under 1/4;
    /// index order would give every run nearly the whole square).
    #[test]
    fn locality_order_is_a_permutation_into_compact_full_runs() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 1000;
        let points: Vec<f64> = (0..2 * n)
            .map(|_| rand::RngExt::random::<f64>(&mut rng))
            .collect();
        let order = locality_order(&points, 2);
        let mut sorted = order.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..n).collect::<Vec<_>>());
        let range = |run: &[usize], axis: usize| {
            let values = run.iter().map(|&p| points[2 * p + axis]);
            let lo = values.clone().fold(f64::INFINITY, f64::min);
            (lo, values.fold(f64::NEG_INFINITY, f64::max))
        };
        let area = |run: &[usize]| {
            let ((x0, x1), (y0, y1)) = (range(run, 0), range(run, 1));
            (x1 - x0) * (y1 - y0)
        };
        let runs: Vec<&[usize]> = order.chunks(RUN).collect();
        for (i, run) in runs.iter().enumerate() {
            assert!(
                area(run) < 0.25,
                "run {i} spans {:.3} of the square",
                area(run)
            );
            for (j, other) in runs.iter().enumerate().skip(i + 1) {
                let apart = (0..2).any(|axis| {
                    let (a, b) = (range(run, axis), range(other, axis));
                    a.1 < b.0 || b.1 < a.0
                });
                assert!(apart, "runs {i} and {j} overlap");
            }
        }
        assert!(area(&(0..RUN).collect::<Vec<_>>()) > 0.8);
        // The same particles give the same order; no particles, none.
        assert_eq!(locality_order(&points, 2), order);
        assert!(locality_order(&[], 2).is_empty());
    }

    #[test]
    fn streams_differ_by_every_key_component() {
        use rand::Rng;
        let draw = |s, t, p, i| particle_rng(s, t, p, i).next_u64();
        let base = draw(1, 2, 3, 4);
        assert_ne!(base, draw(0, 2, 3, 4));
        assert_ne!(base, draw(1, 0, 3, 4));
        assert_ne!(base, draw(1, 2, 0, 4));
        assert_ne!(base, draw(1, 2, 3, 0));
        assert_eq!(base, draw(1, 2, 3, 4));
    }

    #[test]
    fn special_floats_survive_json() {
        #[derive(Serialize, Deserialize)]
        struct W(#[serde(with = "serde_f64s")] Vec<f64>);
        let json = serde_json::to_string(&W(vec![1.5, f64::NEG_INFINITY, f64::INFINITY])).unwrap();
        assert_eq!(json, r#"[1.5,"-inf","inf"]"#);
        let back: W = serde_json::from_str(&json).unwrap();
        assert_eq!(back.0, vec![1.5, f64::NEG_INFINITY, f64::INFINITY]);
        assert!(serde_json::from_str::<W>(r#"["x"]"#).is_err());
    }

    #[test]
    fn diagonal_gaussian_validates_and_normalises() {
        assert!(matches!(
            DiagonalGaussian::new(vec![0.0], vec![0.0]),
            Err(SmcError::InvalidConfig {
                parameter: "sd",
                ..
            })
        ));
        assert!(matches!(
            DiagonalGaussian::new(vec![0.0, 1.0], vec![1.0]),
            Err(SmcError::DimensionMismatch { .. })
        ));
        // N(1, 2²) at 3: −½ − ln 2 − ½ ln 2π.
        let g = DiagonalGaussian::new(vec![1.0], vec![2.0]).unwrap();
        let exact = -0.5 - 2f64.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((g.log_density(&[3.0]) - exact).abs() < 1e-14);
    }
}
