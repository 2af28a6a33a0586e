//! Closed-form posteriors used as oracles (tests, the `conjugate` example) and as baselines.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// The conjugate linear-Gaussian model y_t = a_tᵀ z + ε_t, z ~ N(0, I_d), ε_t ~ N(0, σ²).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinearGaussian {
    /// Noise scale σ.
    pub sigma: f64,
    /// Actions a_t (each of length d).
    pub actions: Vec<Vec<f64>>,
    /// Outcomes y_t.
    pub outcomes: Vec<f64>,
}

/// The exact posterior N(mean, cov) and log-evidence of a [`LinearGaussian`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExactPosterior {
    /// Posterior mean.
    pub mean: Vec<f64>,
    /// Posterior covariance, row-major d × d.
    pub cov: Vec<f64>,
    /// Posterior precision Λ = I + AᵀA/σ², row-major.
    pub precision: Vec<f64>,
    /// log p(y_1..T).
    pub log_evidence: f64,
}

impl ExactPosterior {
    /// Marginal variances diag(Λ⁻¹).
    pub fn marginal_variance(&self) -> Vec<f64> {
        let d = self.mean.len();
        (0..d).map(|i| self.cov[i * d + i]).collect()
    }
    /// 1/Λ_ii: what mean-field VI recovers as its variances.
    pub fn mean_field_variance(&self) -> Vec<f64> {
        let d = self.mean.len();
        (0..d).map(|i| 1.0 / self.precision[i * d + i]).collect()
    }
}

impl LinearGaussian {
    /// Latent dimension (0 with no actions).
    pub fn dim(&self) -> usize {
        self.actions.first().map_or(0, |a| a.len())
    }

    /// The exact posterior and log-evidence.
    pub fn posterior(&self) -> ExactPosterior {
        let d = self.dim();
        let n = self.outcomes.len();
        let a = DMatrix::from_fn(n, d, |t, j| self.actions[t][j]);
        let y = DVector::from_vec(self.outcomes.clone());
        let s2 = self.sigma * self.sigma;
        let precision = DMatrix::identity(d, d) + a.transpose() * &a / s2;
        let cov = precision
            .clone()
            .cholesky()
            .expect("I + AᵀA/σ² is positive definite")
            .inverse();
        let mean = &cov * a.transpose() * &y / s2;
        // y ~ N(0, AAᵀ + σ²I).
        let marginal = &a * a.transpose() + DMatrix::identity(n, n) * s2;
        let chol = marginal.cholesky().expect("AAᵀ + σ²I is positive definite");
        let log_det: f64 = 2.0 * chol.l().diagonal().iter().map(|v| v.ln()).sum::<f64>();
        let quad = y.dot(&chol.solve(&y));
        let log_evidence = -0.5 * (quad + log_det + n as f64 * (2.0 * std::f64::consts::PI).ln());
        let row_major = |m: &DMatrix<f64>| -> Vec<f64> {
            (0..d)
                .flat_map(|i| (0..d).map(move |j| (i, j)))
                .map(|(i, j)| m[(i, j)])
                .collect()
        };
        ExactPosterior {
            mean: mean.iter().copied().collect(),
            cov: row_major(&cov),
            precision: row_major(&precision),
            log_evidence,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_dimensional_closed_form() {
        // z ~ N(0,1), y = 2z + ε, σ = 0.5, one datum y = 1: precision 1 + 4/0.25 = 17.
        let m = LinearGaussian {
            sigma: 0.5,
            actions: vec![vec![2.0]],
            outcomes: vec![1.0],
        };
        let p = m.posterior();
        assert!((p.precision[0] - 17.0).abs() < 1e-12);
        assert!((p.mean[0] - (2.0 / 0.25) / 17.0).abs() < 1e-12);
        // y ~ N(0, 4 + 0.25)
        let v: f64 = 4.25;
        let exact = -0.5 * (1.0 / v + v.ln() + (2.0 * std::f64::consts::PI).ln());
        assert!((p.log_evidence - exact).abs() < 1e-12);
    }
}
