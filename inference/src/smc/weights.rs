//! An immutable set of importance weights, normalised once and stably.

use serde::{Deserialize, Serialize};

use super::SmcError;

/// Importance weights of a particle cloud, built from log-weights.
///
/// Everything is computed once, at construction, by log-sum-exp: the normalised weights
/// `W_i = e^{lw_i} / Σ_j e^{lw_j}`, the effective sample size `ESS = 1 / Σ_i W_i²` and
/// `log Σ_i e^{lw_i}`. A log-weight of `−∞` (a particle of zero weight) is allowed; a `NaN` or `+∞`
/// log-weight, or all log-weights `−∞`, is an error, because no normalisation exists.
///
/// ```
/// use ofm_inference::smc::Weights;
/// // Log-weights far beyond exp's range are fine: only differences matter.
/// let w = Weights::from_log_weights(vec![1000.0, 1000.0, f64::NEG_INFINITY, 1000.0 + 2f64.ln()])
///     .unwrap();
/// for (w, exact) in w.normalised().iter().zip([0.25, 0.25, 0.0, 0.5]) {
///     assert!((w - exact).abs() < 1e-12); // 1000 + ln 2 is itself rounded at ~1e-13
/// }
/// assert!((w.ess() - 1.0 / (0.0625 + 0.0625 + 0.25)).abs() < 1e-12);
/// assert!((w.log_mean() - (1000.0 + 1f64.ln())).abs() < 1e-12); // log (1/4)(1+1+0+2)e^1000
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    #[serde(with = "super::serde_f64s")]
    log_weights: Vec<f64>,
    normalised: Vec<f64>,
    log_sum: f64,
    ess: f64,
}

impl Weights {
    /// Normalise `log_weights`.
    ///
    /// # Errors
    /// [`SmcError::Empty`] for no weights, [`SmcError::InvalidLogWeight`] for a `NaN` or `+∞`
    /// entry, [`SmcError::Degenerate`] when every entry is `−∞`.
    pub fn from_log_weights(log_weights: Vec<f64>) -> Result<Self, SmcError> {
        if log_weights.is_empty() {
            return Err(SmcError::Empty);
        }
        if let Some((index, &value)) = log_weights
            .iter()
            .enumerate()
            .find(|(_, v)| v.is_nan() || **v == f64::INFINITY)
        {
            return Err(SmcError::InvalidLogWeight { index, value });
        }
        let max = log_weights
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        if max == f64::NEG_INFINITY {
            return Err(SmcError::Degenerate {
                n_particles: log_weights.len(),
            });
        }
        let mut normalised: Vec<f64> = log_weights.iter().map(|&lw| (lw - max).exp()).collect();
        // The maximal entry contributes exactly 1, so the sum is in [1, N]: no overflow, no
        // underflow, whatever the magnitude of the log-weights.
        let sum: f64 = normalised.iter().sum();
        normalised.iter_mut().for_each(|w| *w /= sum);
        let ess = 1.0 / normalised.iter().map(|w| w * w).sum::<f64>();
        Ok(Self {
            log_weights,
            normalised,
            log_sum: max + sum.ln(),
            ess,
        })
    }

    /// `n` equal weights (log-weights all 0).
    ///
    /// # Errors
    /// [`SmcError::Empty`] for `n = 0`.
    pub fn uniform(n: usize) -> Result<Self, SmcError> {
        Self::from_log_weights(vec![0.0; n])
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.log_weights.len()
    }

    /// Always false: a `Weights` value holds at least one particle.
    pub fn is_empty(&self) -> bool {
        self.log_weights.is_empty()
    }

    /// The log-weights it was built from.
    pub fn log_weights(&self) -> &[f64] {
        &self.log_weights
    }

    /// Normalised weights `W_i`, summing to 1 (up to rounding).
    pub fn normalised(&self) -> &[f64] {
        &self.normalised
    }

    /// Effective sample size `1 / Σ W_i²`, in `[1, N]`.
    pub fn ess(&self) -> f64 {
        self.ess
    }

    /// `ESS / N`, in `(0, 1]`.
    pub fn ess_fraction(&self) -> f64 {
        self.ess / self.len() as f64
    }

    /// `log Σ_i e^{lw_i}`.
    pub fn log_sum(&self) -> f64 {
        self.log_sum
    }

    /// `log (1/N) Σ_i e^{lw_i}`: with importance log-weights, the log of the usual unbiased
    /// estimate of the normalising-constant ratio.
    pub fn log_mean(&self) -> f64 {
        self.log_sum - (self.len() as f64).ln()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huge_and_tiny_log_weights_normalise_exactly() {
        // −1e6 + 1 is exact in f64, so only the normalisation itself can lose accuracy.
        let w = Weights::from_log_weights(vec![-1e6, -1e6 + 1.0]).unwrap();
        let e = 1f64.exp();
        assert!((w.normalised()[0] - 1.0 / (1.0 + e)).abs() < 1e-15);
        assert!((w.normalised()[1] - e / (1.0 + e)).abs() < 1e-15);
        assert!((w.log_sum() - (-1e6 + (1.0 + e).ln())).abs() < 1e-9);
        let w = Weights::from_log_weights(vec![7e307, 7e307]).unwrap();
        assert_eq!(w.normalised(), &[0.5, 0.5]);
        assert_eq!(w.ess(), 2.0);
    }

    #[test]
    fn invalid_log_weights_are_errors_with_their_index() {
        assert!(matches!(
            Weights::from_log_weights(vec![0.0, f64::NAN]),
            Err(SmcError::InvalidLogWeight { index: 1, value }) if value.is_nan()
        ));
        assert!(matches!(
            Weights::from_log_weights(vec![f64::INFINITY]),
            Err(SmcError::InvalidLogWeight { index: 0, .. })
        ));
        assert_eq!(
            Weights::from_log_weights(vec![f64::NEG_INFINITY; 3]),
            Err(SmcError::Degenerate { n_particles: 3 })
        );
        assert_eq!(Weights::from_log_weights(vec![]), Err(SmcError::Empty));
    }

    #[test]
    fn single_survivor_has_ess_one() {
        let w = Weights::from_log_weights(vec![f64::NEG_INFINITY, 5.0, f64::NEG_INFINITY]).unwrap();
        assert_eq!(w.normalised(), &[0.0, 1.0, 0.0]);
        assert_eq!(w.ess(), 1.0);
        assert!((w.log_mean() - (5.0 - 3f64.ln())).abs() < 1e-12);
    }
}
