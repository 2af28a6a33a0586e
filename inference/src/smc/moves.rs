//! MCMC moves that leave a tempered posterior `π_β ∝ p(z) L(z)^β` invariant.
//!
//! Two Metropolis–Hastings kernels, both preconditioned by a [`ProposalShape`] `Σ = L Lᵀ` (in SMC,
//! the weighted covariance of the particle cloud before resampling):
//!
//! - **random walk**: `z' = z + s L ξ`, `ξ ~ N(0, I)`, accepted with probability
//!   `min(1, π(z')/π(z))`;
//! - **MALA**: `z' = z + (h²/2) Σ ∇log π(z) + h L ξ`, accepted with the Hastings ratio of the
//!   Langevin proposal in both directions. Gradients come from
//!   [`LatentTarget::log_posterior_and_grad`] (num-dual forward mode by default).
//!
//! Both target the *full* `π_β`: prior × likelihood of every observation in it (the original
//! research code forgot the prior; see DESIGN §7).
//!
//! **Scale adaptation.** Within one sweep over the particles the scale (`s` or `h`) is fixed, so
//! each sweep is an exact MH kernel. Between sweeps (and hence between SMC steps, since the scale
//! lives in the engine state) it moves toward the target acceptance rate `a*` by
//! `scale ← clamp(scale · exp(â − a*), 1e-4, 1e2)`, where `â` is the sweep's mean acceptance over
//! the particles: a sweep that accepts everything grows the scale by `e^{1 − a*}`, one that
//! accepts nothing shrinks it by `e^{−a*}`. Defaults: `a* = 0.3` for the random walk (between the
//! 1-d optimum 0.44 and the high-d 0.234, for ofm's `d ≤ ~15`), `a* = 0.574` for MALA (its
//! high-d optimum).

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::summary::mean_and_covariance;
use super::{
    Cloud, PartsAndGrad, SmcError, TemperedPosterior, batch_log_prior, chunked_log_likelihood,
    particle_rng, stream,
};
use crate::target::LatentTarget;

/// Smallest and largest scale the adaptation may reach.
const SCALE_BOUNDS: (f64, f64) = (1e-4, 1e2);

/// The MH kernel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum MoveKernel {
    /// Gaussian random-walk Metropolis (the default).
    #[default]
    RandomWalk,
    /// Metropolis-adjusted Langevin algorithm.
    Mala,
}

/// Which kernel, how many sweeps, and how to adapt its scale.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MoveConfig {
    /// The kernel.
    pub kernel: MoveKernel,
    /// Sweeps over all particles after each resampling (default 1).
    pub n_moves: usize,
    /// Acceptance rate the scale adapts toward (default 0.3 random walk, 0.574 MALA).
    pub target_acceptance: f64,
    /// Whether to adapt the scale between sweeps (default true).
    pub adapt: bool,
}

impl Default for MoveConfig {
    fn default() -> Self {
        Self::random_walk()
    }
}

impl MoveConfig {
    /// Random-walk Metropolis: one sweep, adapting toward acceptance 0.3.
    pub fn random_walk() -> Self {
        Self {
            kernel: MoveKernel::RandomWalk,
            n_moves: 1,
            target_acceptance: 0.3,
            adapt: true,
        }
    }

    /// MALA: one sweep, adapting toward acceptance 0.574.
    pub fn mala() -> Self {
        Self {
            kernel: MoveKernel::Mala,
            n_moves: 1,
            target_acceptance: 0.574,
            adapt: true,
        }
    }

    /// Set the number of sweeps.
    #[must_use]
    pub fn with_moves(mut self, n_moves: usize) -> Self {
        self.n_moves = n_moves;
        self
    }

    /// Set the target acceptance rate.
    #[must_use]
    pub fn with_target_acceptance(mut self, rate: f64) -> Self {
        self.target_acceptance = rate;
        self
    }

    /// Keep the scale fixed.
    #[must_use]
    pub fn without_adaptation(mut self) -> Self {
        self.adapt = false;
        self
    }

    /// The starting scale for dimension `d`, relative to the proposal shape: `2.38/√d` for the
    /// random walk, `1.65 · d^{−1/6}` for MALA (the optimal-scaling constants for Gaussian
    /// targets when the shape is the target's covariance).
    pub fn initial_scale(&self, dim: usize) -> f64 {
        let d = dim.max(1) as f64;
        match self.kernel {
            MoveKernel::RandomWalk => 2.38 / d.sqrt(),
            MoveKernel::Mala => 1.65 * d.powf(-1.0 / 6.0),
        }
    }

    /// The adaptation rule: `clamp(scale · exp(acceptance − target), 1e-4, 1e2)`.
    pub fn adapted_scale(&self, scale: f64, acceptance: f64) -> f64 {
        if !self.adapt {
            return scale;
        }
        (scale * (acceptance - self.target_acceptance).exp()).clamp(SCALE_BOUNDS.0, SCALE_BOUNDS.1)
    }

    /// Check the target acceptance lies in `(0, 1)`.
    ///
    /// # Errors
    /// [`SmcError::InvalidConfig`].
    pub fn validate(&self) -> Result<(), SmcError> {
        if !(self.target_acceptance > 0.0 && self.target_acceptance < 1.0) {
            return Err(SmcError::InvalidConfig {
                parameter: "target_acceptance",
                value: self.target_acceptance,
                reason: "must lie in (0, 1)",
            });
        }
        Ok(())
    }
}

/// The proposal covariance `Σ = L Lᵀ`, kept as its lower Cholesky factor `L` (row-major).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProposalShape {
    dim: usize,
    chol: Vec<f64>,
}

/// Lower Cholesky factor of a symmetric `d × d` matrix, or `None` if it is not positive definite.
fn cholesky(a: &[f64], d: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..=i {
            let mut s = a[i * d + j];
            for k in 0..j {
                s -= l[i * d + k] * l[j * d + k];
            }
            if i == j {
                if !(s > 0.0 && s.is_finite()) {
                    return None;
                }
                l[i * d + i] = s.sqrt();
            } else {
                l[i * d + j] = s / l[j * d + j];
            }
        }
    }
    Some(l)
}

impl ProposalShape {
    /// `Σ = I`.
    pub fn identity(dim: usize) -> Self {
        let mut chol = vec![0.0; dim * dim];
        for i in 0..dim {
            chol[i * dim + i] = 1.0;
        }
        Self { dim, chol }
    }

    /// The Cholesky factor of `covariance` (row-major `d × d`).
    ///
    /// A cloud that has collapsed onto a few points has a singular covariance: jitter
    /// `ε·(tr Σ/d)·I` is added with `ε` growing from 1e-10 to 1 until the factorisation succeeds,
    /// and a covariance with no spread at all (or non-finite entries) gives `Σ = I`, so the move
    /// can still escape.
    ///
    /// # Errors
    /// [`SmcError::DimensionMismatch`] if `covariance` is not `dim × dim`.
    pub fn from_covariance(covariance: &[f64], dim: usize) -> Result<Self, SmcError> {
        if covariance.len() != dim * dim {
            return Err(SmcError::DimensionMismatch {
                what: "covariance entries",
                expected: dim * dim,
                found: covariance.len(),
            });
        }
        let trace: f64 = (0..dim).map(|i| covariance[i * dim + i]).sum();
        let level = trace / dim.max(1) as f64;
        if !(level > 0.0 && level.is_finite()) || covariance.iter().any(|c| !c.is_finite()) {
            return Ok(Self::identity(dim));
        }
        for eps in [0.0, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2, 1.0] {
            let mut a = covariance.to_vec();
            for i in 0..dim {
                a[i * dim + i] += eps * level;
            }
            if let Some(chol) = cholesky(&a, dim) {
                return Ok(Self { dim, chol });
            }
        }
        Ok(Self::identity(dim))
    }

    /// The shape of a weighted cloud: its plug-in covariance `Σ_i W_i (z_i − μ)(z_i − μ)ᵀ`.
    ///
    /// # Errors
    /// [`SmcError::DimensionMismatch`] if `particles` does not hold `weights.len()` rows of `dim`.
    pub fn from_weighted(particles: &[f64], dim: usize, weights: &[f64]) -> Result<Self, SmcError> {
        let (_, cov) = mean_and_covariance(particles, dim, weights)?;
        Self::from_covariance(&cov, dim)
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The lower Cholesky factor `L`, row-major.
    pub fn cholesky(&self) -> &[f64] {
        &self.chol
    }

    /// `L x`.
    fn apply(&self, x: &[f64]) -> Vec<f64> {
        let mut out = x.to_vec();
        self.apply_in_place(&mut out);
        out
    }

    /// `x ← L x`: row `i` reads only `x[..=i]`, so going up from the last row leaves every
    /// input unread until it is overwritten.
    fn apply_in_place(&self, x: &mut [f64]) {
        let d = self.dim;
        for i in (0..d).rev() {
            x[i] = (0..=i).map(|k| self.chol[i * d + k] * x[k]).sum();
        }
    }

    /// `L⁻¹ r` by forward substitution.
    fn solve(&self, r: &[f64]) -> Vec<f64> {
        let d = self.dim;
        let mut w = vec![0.0; d];
        for i in 0..d {
            let s: f64 = (0..i).map(|k| self.chol[i * d + k] * w[k]).sum();
            w[i] = (r[i] - s) / self.chol[i * d + i];
        }
        w
    }

    /// `Σ g = L (Lᵀ g)`.
    fn covariance_times(&self, g: &[f64]) -> Vec<f64> {
        let d = self.dim;
        let lt_g: Vec<f64> = (0..d)
            .map(|k| (k..d).map(|i| self.chol[i * d + k] * g[i]).sum())
            .collect();
        self.apply(&lt_g)
    }
}

/// What a sequence of sweeps did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MoveReport {
    /// Acceptance rate of each sweep (fraction of particles that moved).
    pub acceptance: Vec<f64>,
    /// The scale each sweep used.
    pub scales: Vec<f64>,
    /// The scale after the last adaptation.
    pub final_scale: f64,
}

impl MoveReport {
    /// Mean acceptance over the sweeps, `None` if there were none.
    pub fn mean_acceptance(&self) -> Option<f64> {
        if self.acceptance.is_empty() {
            None
        } else {
            Some(self.acceptance.iter().sum::<f64>() / self.acceptance.len() as f64)
        }
    }
}

/// Apply `config.n_moves` MH sweeps targeting `density` to every particle of `cloud`, in
/// parallel. Particle `p` in sweep `k` draws from stream `(seed, step, MOVE + k, p)`; `scale` is
/// used and adapted as described in the [module docs](self).
///
/// # Errors
/// [`SmcError::CacheMismatch`] if the cloud's caches cover other observations than `density`,
/// [`SmcError::DimensionMismatch`] for a shape of another dimension, configuration errors, and
/// non-finite values from the target. On error the cloud may hold the sweeps completed so far.
pub fn apply_moves<T: LatentTarget + ?Sized>(
    density: &TemperedPosterior<'_, T>,
    cloud: &mut Cloud,
    shape: &ProposalShape,
    config: &MoveConfig,
    scale: &mut f64,
    seed: u64,
    step: u64,
) -> Result<MoveReport, SmcError> {
    config.validate()?;
    if cloud.n_observations() != density.n_observations() {
        return Err(SmcError::CacheMismatch {
            cloud: cloud.n_observations(),
            density: density.n_observations(),
        });
    }
    if shape.dim() != cloud.dim() || density.target().dim() != cloud.dim() {
        return Err(SmcError::DimensionMismatch {
            what: "proposal shape / target dimension",
            expected: cloud.dim(),
            found: shape.dim(),
        });
    }
    if !(scale.is_finite() && *scale > 0.0) {
        return Err(SmcError::InvalidConfig {
            parameter: "move scale",
            value: *scale,
            reason: "must be finite and positive",
        });
    }
    let mut report = MoveReport {
        acceptance: Vec::with_capacity(config.n_moves),
        scales: Vec::with_capacity(config.n_moves),
        final_scale: *scale,
    };
    let mut gradients = if config.kernel == MoveKernel::Mala && config.n_moves > 0 {
        refresh_gradients(density, cloud)?
    } else {
        Vec::new()
    };
    for sweep in 0..config.n_moves {
        let purpose = stream::MOVE + sweep as u64;
        let accepted = match config.kernel {
            MoveKernel::RandomWalk => {
                random_walk_sweep(density, cloud, shape, *scale, seed, step, purpose)?
            }
            MoveKernel::Mala => mala_sweep(
                density,
                cloud,
                &mut gradients,
                shape,
                *scale,
                seed,
                step,
                purpose,
            )?,
        };
        let rate = accepted as f64 / cloud.len() as f64;
        report.acceptance.push(rate);
        report.scales.push(*scale);
        *scale = config.adapted_scale(*scale, rate);
    }
    report.final_scale = *scale;
    Ok(report)
}

/// One random-walk sweep: proposals for all particles, one batched density evaluation, then
/// accept/reject. Returns the number accepted.
fn random_walk_sweep<T: LatentTarget + ?Sized>(
    density: &TemperedPosterior<'_, T>,
    cloud: &mut Cloud,
    shape: &ProposalShape,
    scale: f64,
    seed: u64,
    step: u64,
    purpose: u64,
) -> Result<usize, SmcError> {
    let d = cloud.dim();
    let n = cloud.len();
    // Filled in place, one particle's row at a time, rather than through three small vectors
    // per particle.
    let mut proposals = vec![0.0; n * d];
    let mut log_us = vec![0.0; n];
    proposals
        .par_chunks_mut(d.max(1))
        .zip(log_us.par_iter_mut())
        .enumerate()
        .for_each(|(p, (proposal, log_u))| {
            let mut rng = particle_rng(seed, step, purpose, p as u64);
            for xi in proposal.iter_mut() {
                *xi = StandardNormal.sample(&mut rng);
            }
            *log_u = rng.random::<f64>().ln();
            shape.apply_in_place(proposal);
            for (offset, &z) in proposal.iter_mut().zip(cloud.particle(p)) {
                *offset = z + scale * *offset;
            }
        });
    let log_prior = batch_log_prior(density.target(), &proposals, d)?;
    let mut log_lik = vec![0.0; n];
    // A proposal outside the prior's support is rejected whatever its likelihood says, so only
    // the likelihoods of proposals with positive prior density are checked.
    let range = 0..density.n_observations();
    chunked_log_likelihood(density.target(), &proposals, d, range.clone(), &mut log_lik);
    let mut accepted = 0;
    for p in 0..n {
        let (lp, ll) = (log_prior[p], log_lik[p]);
        if lp == f64::NEG_INFINITY {
            continue;
        }
        if ll.is_nan() || ll == f64::INFINITY {
            return Err(SmcError::NonFiniteLikelihood {
                observations: range,
                particle: p,
                value: ll,
            });
        }
        let log_alpha = density.combine(lp, ll)
            - density.combine(cloud.log_prior()[p], cloud.log_likelihood()[p]);
        // NaN (both densities zero) compares false: rejected.
        if log_us[p] < log_alpha {
            cloud.set(p, &proposals[p * d..(p + 1) * d], lp, ll);
            accepted += 1;
        }
    }
    Ok(accepted)
}

/// Values and gradients at the current particles, refreshing the caches with the values
/// computed alongside the gradients so that MALA's ratio uses one consistent evaluation.
fn refresh_gradients<T: LatentTarget + ?Sized>(
    density: &TemperedPosterior<'_, T>,
    cloud: &mut Cloud,
) -> Result<Vec<Vec<f64>>, SmcError> {
    let n = cloud.len();
    let evals: Vec<Result<PartsAndGrad, SmcError>> = (0..n)
        .into_par_iter()
        .map(|p| density.parts_and_grad(cloud.particle(p), p))
        .collect();
    let mut grads = Vec::with_capacity(n);
    for (p, e) in evals.into_iter().enumerate() {
        let (lp, ll, g) = e?;
        let z = cloud.particle(p).to_vec();
        cloud.set(p, &z, lp, ll);
        grads.push(g);
    }
    Ok(grads)
}

/// One preconditioned MALA sweep. Returns the number accepted.
fn mala_sweep<T: LatentTarget + ?Sized>(
    density: &TemperedPosterior<'_, T>,
    cloud: &mut Cloud,
    grads: &mut [Vec<f64>],
    shape: &ProposalShape,
    h: f64,
    seed: u64,
    step: u64,
    purpose: u64,
) -> Result<usize, SmcError> {
    let d = cloud.dim();
    let n = cloud.len();
    let half_h2 = 0.5 * h * h;
    type Outcome = Option<(Vec<f64>, f64, f64, Vec<f64>)>;
    let outcomes: Vec<Result<Outcome, SmcError>> = (0..n)
        .into_par_iter()
        .map(|p| {
            let mut rng = particle_rng(seed, step, purpose, p as u64);
            let xi: Vec<f64> = (0..d).map(|_| StandardNormal.sample(&mut rng)).collect();
            let log_u = rng.random::<f64>().ln();
            let z = cloud.particle(p);
            let drift = shape.covariance_times(&grads[p]);
            let noise = shape.apply(&xi);
            let proposal: Vec<f64> = (0..d)
                .map(|i| z[i] + half_h2 * drift[i] + h * noise[i])
                .collect();
            let (lp, ll, g) = density.parts_and_grad(&proposal, p)?;
            let new = density.combine(lp, ll);
            if new == f64::NEG_INFINITY {
                return Ok(None);
            }
            let old = density.combine(cloud.log_prior()[p], cloud.log_likelihood()[p]);
            // log q(z'|z) = −|ξ|²/2 (z' − mean(z) = h L ξ); the reverse move needs
            // |L⁻¹(z − z' − (h²/2) Σ ∇log π(z'))|² / h².
            let back_drift = shape.covariance_times(&g);
            let r: Vec<f64> = (0..d)
                .map(|i| (z[i] - proposal[i] - half_h2 * back_drift[i]) / h)
                .collect();
            let w = shape.solve(&r);
            let log_q_forward = -0.5 * xi.iter().map(|x| x * x).sum::<f64>();
            let log_q_backward = -0.5 * w.iter().map(|x| x * x).sum::<f64>();
            let log_alpha = new - old + log_q_backward - log_q_forward;
            Ok((log_u < log_alpha).then_some((proposal, lp, ll, g)))
        })
        .collect();
    let mut accepted = 0;
    for (p, outcome) in outcomes.into_iter().enumerate() {
        if let Some((z, lp, ll, g)) = outcome? {
            cloud.set(p, &z, lp, ll);
            grads[p] = g;
            accepted += 1;
        }
    }
    Ok(accepted)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_reconstructs_and_solves() {
        let cov = [4.0, 2.0, 0.6, 2.0, 2.0, 0.5, 0.6, 0.5, 3.0];
        let s = ProposalShape::from_covariance(&cov, 3).unwrap();
        let l = s.cholesky();
        for i in 0..3 {
            for j in 0..3 {
                let v: f64 = (0..3).map(|k| l[i * 3 + k] * l[j * 3 + k]).sum();
                assert!((v - cov[i * 3 + j]).abs() < 1e-12);
            }
        }
        let x = [0.3, -1.2, 2.0];
        let back = s.solve(&s.apply(&x));
        for (a, b) in back.iter().zip(&x) {
            assert!((a - b).abs() < 1e-12);
        }
        let g = [1.0, 2.0, -1.0];
        let sg = s.covariance_times(&g);
        for i in 0..3 {
            let v: f64 = (0..3).map(|j| cov[i * 3 + j] * g[j]).sum();
            assert!((sg[i] - v).abs() < 1e-12);
        }
    }

    #[test]
    fn singular_and_empty_covariances_still_give_a_shape() {
        // Rank one: jitter makes it factorisable.
        let s = ProposalShape::from_covariance(&[1.0, 1.0, 1.0, 1.0], 2).unwrap();
        assert!(s.cholesky()[3] > 0.0);
        // No spread: the identity.
        let s = ProposalShape::from_covariance(&[0.0; 4], 2).unwrap();
        assert_eq!(s, ProposalShape::identity(2));
    }

    #[test]
    fn adaptation_moves_toward_the_target_rate() {
        let c = MoveConfig::random_walk();
        assert!(c.adapted_scale(1.0, 0.9) > 1.0);
        assert!(c.adapted_scale(1.0, 0.0) < 1.0);
        assert_eq!(c.adapted_scale(1.0, 0.3), 1.0);
        assert_eq!(c.adapted_scale(1e-4, 0.0), 1e-4);
        assert_eq!(c.without_adaptation().adapted_scale(1.0, 0.0), 1.0);
        assert!(
            MoveConfig::mala()
                .with_target_acceptance(1.0)
                .validate()
                .is_err()
        );
    }
}
