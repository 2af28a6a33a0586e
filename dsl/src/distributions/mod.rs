//! Distributions as small capability traits, with log-densities generic over the scalar.
//!
//! Each distribution is a validated value ([`DiagNormal::new`] returns an error naming the bad
//! parameter). Capabilities are separate traits — [`Draw`] (with an explicit RNG), [`Entropy`],
//! [`KlDivergence`] — and log-densities are generic over [`Scalar`](crate::scalar::Scalar) so the same code gives values
//! (`f64`) and exact derivatives (num-dual).

mod bernoulli;
mod normal;

pub(crate) use bernoulli::bernoulli_entropy as bernoulli_entropy_pub;
pub use bernoulli::{Bernoulli, bernoulli_logit_log_prob};
pub use normal::{DiagNormal, kl_diag_normal, kl_normal_term, normal_log_density};

use rand::Rng;

/// Invalid distribution parameters.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DistributionError {
    /// A scale (standard deviation) is not positive and finite.
    #[error("scale {index} is {value}; scales must be positive and finite")]
    BadScale {
        /// Which coordinate.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// A location is not finite.
    #[error("mean {index} is {value}; means must be finite")]
    BadMean {
        /// Which coordinate.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// Mean and scale vectors differ in length.
    #[error("mean has {mean} entries but scale has {scale}")]
    LengthMismatch {
        /// Length of the mean.
        mean: usize,
        /// Length of the scale.
        scale: usize,
    },
    /// Two distributions of different dimension were combined.
    #[error("dimension mismatch: {left} vs {right}")]
    DimensionMismatch {
        /// Left operand's dimension.
        left: usize,
        /// Right operand's dimension.
        right: usize,
    },
    /// A probability is outside [0, 1] or a logit is NaN.
    #[error("probability parameter {value} is invalid")]
    BadProbability {
        /// The offending value.
        value: f64,
    },
}

/// Draws values with an explicit RNG.
pub trait Draw {
    /// What a draw yields.
    type Value;
    /// One draw.
    fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> Self::Value;
}

/// Differential (or Shannon, for discrete) entropy in nats.
pub trait Entropy {
    /// The entropy.
    fn entropy(&self) -> f64;
}

/// Analytic Kullback–Leibler divergence KL(self ‖ other) in nats.
pub trait KlDivergence<Rhs = Self> {
    /// KL(self ‖ other).
    fn kl(&self, other: &Rhs) -> Result<f64, DistributionError>;
}

/// Shared property checks applied to every distribution implementation (the rv pattern).
#[cfg(test)]
pub(crate) mod laws {
    use super::*;

    /// KL of a distribution with itself is zero; KL is non-negative against a perturbed copy.
    pub fn kl_laws<T: KlDivergence>(d: &T, other: &T) {
        assert!(d.kl(d).unwrap().abs() < 1e-12);
        assert!(d.kl(other).unwrap() >= -1e-12);
    }

    /// Monte-Carlo mean of −log p over draws equals the entropy, within 4 standard errors.
    pub fn entropy_matches_draws<T, F>(d: &T, log_p: F, draws: usize)
    where
        T: Draw + Entropy,
        F: Fn(&T::Value) -> f64,
    {
        use rand::SeedableRng;
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(11);
        let vals: Vec<f64> = (0..draws).map(|_| -log_p(&d.draw(&mut rng))).collect();
        let mean = vals.iter().sum::<f64>() / draws as f64;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (draws as f64 - 1.0);
        let se = (var / draws as f64).sqrt();
        assert!(
            (mean - d.entropy()).abs() < 4.0 * se + 1e-12,
            "MC entropy {mean} ± {se} vs exact {}",
            d.entropy()
        );
    }
}
