use super::{DistributionError, Draw, Entropy, KlDivergence};
use crate::scalar::{Scalar, log_sigmoid, sigmoid};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

/// log p(y | logit) for y ∈ {0, 1} under Bernoulli(σ(logit)), stable, generic over the scalar.
#[inline]
pub fn bernoulli_logit_log_prob<D: Scalar>(logit: D, y: bool) -> D {
    if y {
        log_sigmoid(logit)
    } else {
        log_sigmoid(-logit)
    }
}

/// A Bernoulli distribution parameterised by its logit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bernoulli {
    logit: f64,
}

impl Bernoulli {
    /// Bernoulli(σ(logit)); ±∞ logits are allowed (certain outcomes), NaN is not.
    pub fn from_logit(logit: f64) -> Result<Self, DistributionError> {
        if logit.is_nan() {
            return Err(DistributionError::BadProbability { value: logit });
        }
        Ok(Bernoulli { logit })
    }

    /// Bernoulli(p) for p ∈ [0, 1].
    pub fn from_prob(p: f64) -> Result<Self, DistributionError> {
        if !(0.0..=1.0).contains(&p) {
            return Err(DistributionError::BadProbability { value: p });
        }
        Ok(Bernoulli {
            logit: p.ln() - (-p).ln_1p(),
        })
    }

    /// The logit.
    pub fn logit(&self) -> f64 {
        self.logit
    }
    /// P(y = 1).
    pub fn prob(&self) -> f64 {
        sigmoid(self.logit)
    }
    /// log P(y).
    pub fn log_prob(&self, y: bool) -> f64 {
        bernoulli_logit_log_prob(self.logit, y)
    }
}

impl Draw for Bernoulli {
    type Value = bool;
    fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> bool {
        rng.random::<f64>() < self.prob()
    }
}

/// Entropy of Bernoulli(p) in nats, exact and stable in p (0 at p ∈ {0, 1}).
pub(crate) fn bernoulli_entropy(p: f64) -> f64 {
    let term = |q: f64| if q > 0.0 { -q * q.ln() } else { 0.0 };
    term(p) + term(1.0 - p)
}

impl Entropy for Bernoulli {
    fn entropy(&self) -> f64 {
        // Written via logits to stay exact for |logit| large where p rounds to 0 or 1.
        let l = self.logit;
        if l.is_infinite() {
            return 0.0;
        }
        let p = self.prob();
        -(p * log_sigmoid(l) + (1.0 - p) * log_sigmoid(-l))
    }
}

impl KlDivergence for Bernoulli {
    fn kl(&self, other: &Bernoulli) -> Result<f64, DistributionError> {
        let p = self.prob();
        let mut kl = 0.0;
        if p > 0.0 {
            kl += p * (log_sigmoid(self.logit) - log_sigmoid(other.logit));
        }
        if p < 1.0 {
            kl += (1.0 - p) * (log_sigmoid(-self.logit) - log_sigmoid(-other.logit));
        }
        Ok(kl)
    }
}

#[cfg(test)]
mod tests {
    use super::super::laws;
    use super::*;

    #[test]
    fn log_prob_is_stable() {
        assert!((bernoulli_logit_log_prob(800.0f64, true)).abs() < 1e-300);
        assert!((bernoulli_logit_log_prob(800.0f64, false) + 800.0).abs() < 1e-9);
        let b = Bernoulli::from_prob(0.25).unwrap();
        assert!((b.log_prob(true) - 0.25f64.ln()).abs() < 1e-14);
        assert!((b.log_prob(false) - 0.75f64.ln()).abs() < 1e-14);
    }

    #[test]
    fn validation() {
        assert!(Bernoulli::from_prob(1.5).is_err());
        assert!(Bernoulli::from_logit(f64::NAN).is_err());
        assert_eq!(Bernoulli::from_logit(f64::INFINITY).unwrap().entropy(), 0.0);
    }

    #[test]
    fn entropy_and_kl_laws() {
        let b = Bernoulli::from_logit(0.7).unwrap();
        assert!((b.entropy() - bernoulli_entropy(b.prob())).abs() < 1e-14);
        laws::entropy_matches_draws(&b, |&y| b.log_prob(y), 20_000);
        laws::kl_laws(&b, &Bernoulli::from_logit(-1.2).unwrap());
    }
}
