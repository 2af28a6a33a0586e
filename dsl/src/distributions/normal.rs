use super::{DistributionError, Draw, Entropy, KlDivergence};
use crate::scalar::Scalar;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// log N(x; mean, std²), generic over the scalar.
#[inline]
pub fn normal_log_density<D: Scalar>(x: D, mean: D, std: D) -> D {
    let u = (x - mean) / std;
    -(u * u) * 0.5 - std.ln() - 0.5 * LN_2PI
}

/// KL(N(μ, diag e^{2ρ}) ‖ prior) for a diagonal-Gaussian q with log-scales ρ, generic over the
/// scalar (so its gradient w.r.t. (μ, ρ) comes from num-dual).
pub fn kl_diag_normal<D: Scalar>(mean: &[D], log_std: &[D], prior: &DiagNormal) -> D {
    let mut kl = D::zero();
    for i in 0..mean.len() {
        kl += kl_normal_term(mean[i], log_std[i], prior.mean[i], prior.std[i]);
    }
    kl
}

/// One coordinate's term of [`kl_diag_normal`]: KL(N(μ, e^{2ρ}) ‖ N(m₀, s₀²)), generic over the
/// scalar. The KL of a diagonal Gaussian is the sum of these, so each coordinate's gradient
/// needs only its own term.
#[inline]
pub fn kl_normal_term<D: Scalar>(mean: D, log_std: D, prior_mean: f64, prior_std: f64) -> D {
    let var_ratio = (log_std * 2.0).exp() / (prior_std * prior_std);
    let d = (mean - prior_mean) / prior_std;
    (var_ratio + d * d - 1.0 - var_ratio.ln()) * 0.5
}

/// A Gaussian with diagonal covariance: the prior p(z) and the variational posteriors q(z).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawDiagNormal")]
pub struct DiagNormal {
    mean: Vec<f64>,
    std: Vec<f64>,
}

#[derive(Deserialize)]
struct RawDiagNormal {
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl TryFrom<RawDiagNormal> for DiagNormal {
    type Error = DistributionError;
    fn try_from(raw: RawDiagNormal) -> Result<Self, Self::Error> {
        DiagNormal::new(raw.mean, raw.std)
    }
}

impl DiagNormal {
    /// N(mean, diag std²). Errors name the first non-finite mean or non-positive scale.
    pub fn new(mean: Vec<f64>, std: Vec<f64>) -> Result<Self, DistributionError> {
        if mean.len() != std.len() {
            return Err(DistributionError::LengthMismatch {
                mean: mean.len(),
                scale: std.len(),
            });
        }
        if let Some((index, &value)) = mean.iter().enumerate().find(|(_, m)| !m.is_finite()) {
            return Err(DistributionError::BadMean { index, value });
        }
        if let Some((index, &value)) = std
            .iter()
            .enumerate()
            .find(|(_, s)| !(s.is_finite() && **s > 0.0))
        {
            return Err(DistributionError::BadScale { index, value });
        }
        Ok(DiagNormal { mean, std })
    }

    /// N(0, I) in `dim` dimensions.
    pub fn standard(dim: usize) -> Self {
        DiagNormal {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }
    /// Means.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }
    /// Standard deviations.
    pub fn std(&self) -> &[f64] {
        &self.std
    }
    /// Variances.
    pub fn variance(&self) -> Vec<f64> {
        self.std.iter().map(|s| s * s).collect()
    }

    /// Joint log-density at `x`, generic over the scalar.
    pub fn log_density<D: Scalar>(&self, x: &[D]) -> D {
        x.iter()
            .zip(self.mean.iter().zip(&self.std))
            .fold(D::zero(), |acc, (&xi, (&m, &s))| {
                acc + normal_log_density(xi, D::from(m), D::from(s))
            })
    }

    /// Writes `mean + std ⊙ ε` into `out` for standard-normal `eps` (the reparameterisation).
    pub fn transform(&self, eps: &[f64], out: &mut [f64]) {
        for i in 0..self.dim() {
            out[i] = self.mean[i] + self.std[i] * eps[i];
        }
    }
}

impl Draw for DiagNormal {
    type Value = Vec<f64>;
    fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        self.mean
            .iter()
            .zip(&self.std)
            .map(|(m, s)| {
                let e: f64 = StandardNormal.sample(rng);
                m + s * e
            })
            .collect()
    }
}

impl Entropy for DiagNormal {
    fn entropy(&self) -> f64 {
        self.std.iter().map(|s| 0.5 * (1.0 + LN_2PI) + s.ln()).sum()
    }
}

impl KlDivergence for DiagNormal {
    fn kl(&self, other: &DiagNormal) -> Result<f64, DistributionError> {
        if self.dim() != other.dim() {
            return Err(DistributionError::DimensionMismatch {
                left: self.dim(),
                right: other.dim(),
            });
        }
        let log_std: Vec<f64> = self.std.iter().map(|s| s.ln()).collect();
        Ok(kl_diag_normal(&self.mean, &log_std, other))
    }
}

#[cfg(test)]
mod tests {
    use super::super::laws;
    use super::*;
    use crate::scalar::Dual64;

    #[test]
    fn constructor_names_the_bad_parameter() {
        assert_eq!(
            DiagNormal::new(vec![0.0, 1.0], vec![1.0, -2.0]),
            Err(DistributionError::BadScale {
                index: 1,
                value: -2.0
            })
        );
        assert!(matches!(
            DiagNormal::new(vec![f64::NAN], vec![1.0]),
            Err(DistributionError::BadMean { index: 0, .. })
        ));
        assert_eq!(
            DiagNormal::new(vec![0.0], vec![]),
            Err(DistributionError::LengthMismatch { mean: 1, scale: 0 })
        );
    }

    #[test]
    fn deserialising_validates() {
        let bad = r#"{"mean":[0.0],"std":[0.0]}"#;
        assert!(serde_json::from_str::<DiagNormal>(bad).is_err());
        let good = DiagNormal::new(vec![0.5, -1.0], vec![0.3, 2.0]).unwrap();
        let back: DiagNormal =
            serde_json::from_str(&serde_json::to_string(&good).unwrap()).unwrap();
        assert_eq!(good, back);
    }

    #[test]
    fn log_density_matches_closed_form_and_gradient() {
        let d = DiagNormal::new(vec![1.0], vec![2.0]).unwrap();
        let x = 0.3;
        let exact = -0.5 * ((x - 1.0) / 2.0f64).powi(2) - 2f64.ln() - 0.5 * LN_2PI;
        assert!((d.log_density(&[x]) - exact).abs() < 1e-14);
        let g = d.log_density(&[Dual64::new(x, 1.0)]);
        assert!((g.eps - (-(x - 1.0) / 4.0)).abs() < 1e-14);
    }

    #[test]
    fn kl_laws_hold() {
        let a = DiagNormal::new(vec![0.1, -0.4], vec![0.7, 1.3]).unwrap();
        let b = DiagNormal::new(vec![0.5, 0.2], vec![1.1, 0.4]).unwrap();
        laws::kl_laws(&a, &b);
        // closed form in 1-d: ln(s1/s0) + (s0² + (m0−m1)²)/(2 s1²) − ½
        let p = DiagNormal::new(vec![0.3], vec![0.5]).unwrap();
        let q = DiagNormal::new(vec![-0.2], vec![1.5]).unwrap();
        let exact = (1.5f64 / 0.5).ln() + (0.25 + 0.25) / (2.0 * 2.25) - 0.5;
        assert!((p.kl(&q).unwrap() - exact).abs() < 1e-14);
        assert!(p.kl(&a).is_err());
    }

    #[test]
    fn entropy_matches_draws() {
        let d = DiagNormal::new(vec![0.1, -0.4], vec![0.7, 1.3]).unwrap();
        laws::entropy_matches_draws(&d, |x| d.log_density(x), 20_000);
    }
}
