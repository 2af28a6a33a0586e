//! Weighted summaries of a particle cloud: mean, (co)variance, quantiles.
//!
//! All take row-major particles (`dim` wide) and a [`Weights`] value, and return the plug-in
//! estimates of the weighted empirical distribution `Σ_i W_i δ_{z_i}` — the quantities an SMC
//! estimator actually returns (no small-sample correction, which has no standard meaning for
//! unequal weights).

use super::{SmcError, Weights};

fn check_rows(particles: &[f64], dim: usize, n: usize) -> Result<(), SmcError> {
    if dim == 0 || particles.len() != n * dim {
        return Err(SmcError::DimensionMismatch {
            what: "particle buffer length (weights × dimension)",
            expected: n * dim.max(1),
            found: particles.len(),
        });
    }
    Ok(())
}

/// Weighted mean and plug-in covariance (row-major `d × d`) for normalised weights `w`.
pub(crate) fn mean_and_covariance(
    particles: &[f64],
    dim: usize,
    w: &[f64],
) -> Result<(Vec<f64>, Vec<f64>), SmcError> {
    check_rows(particles, dim, w.len())?;
    let mut mean = vec![0.0; dim];
    for (z, wi) in particles.chunks_exact(dim).zip(w) {
        for (m, x) in mean.iter_mut().zip(z) {
            *m += wi * x;
        }
    }
    let mut cov = vec![0.0; dim * dim];
    for (z, &wi) in particles.chunks_exact(dim).zip(w) {
        if wi == 0.0 {
            continue;
        }
        for i in 0..dim {
            let di = z[i] - mean[i];
            for j in 0..=i {
                cov[i * dim + j] += wi * di * (z[j] - mean[j]);
            }
        }
    }
    for i in 0..dim {
        for j in 0..i {
            cov[j * dim + i] = cov[i * dim + j];
        }
    }
    Ok((mean, cov))
}

/// `Σ_i W_i z_i`.
///
/// # Errors
/// [`SmcError::DimensionMismatch`] unless `particles` holds `weights.len()` rows of `dim ≥ 1`.
pub fn weighted_mean(
    particles: &[f64],
    dim: usize,
    weights: &Weights,
) -> Result<Vec<f64>, SmcError> {
    mean_and_covariance(particles, dim, weights.normalised()).map(|(m, _)| m)
}

/// `Σ_i W_i (z_i − μ)(z_i − μ)ᵀ`, row-major `d × d`.
///
/// # Errors
/// As [`weighted_mean`].
pub fn weighted_covariance(
    particles: &[f64],
    dim: usize,
    weights: &Weights,
) -> Result<Vec<f64>, SmcError> {
    mean_and_covariance(particles, dim, weights.normalised()).map(|(_, c)| c)
}

/// The diagonal of [`weighted_covariance`].
///
/// # Errors
/// As [`weighted_mean`].
pub fn weighted_variance(
    particles: &[f64],
    dim: usize,
    weights: &Weights,
) -> Result<Vec<f64>, SmcError> {
    let c = weighted_covariance(particles, dim, weights)?;
    Ok((0..dim).map(|i| c[i * dim + i]).collect())
}

/// Quantiles of coordinate `coordinate`: for each `q`, the smallest particle value `x` (among
/// particles of positive weight) whose weighted empirical CDF `Σ_{z_i ≤ x} W_i` reaches `q`
/// (less 1e-12 of slack for the rounding of the cumulative sum).
///
/// ```
/// use ofm_inference::smc::{Weights, summary::weighted_quantiles};
/// let w = Weights::from_log_weights(vec![0.0, 0.0, 2f64.ln()]).unwrap(); // 1/4, 1/4, 1/2
/// let q = weighted_quantiles(&[3.0, 1.0, 2.0], 1, &w, 0, &[0.0, 0.25, 0.5, 0.75, 1.0]).unwrap();
/// assert_eq!(q, vec![1.0, 1.0, 2.0, 2.0, 3.0]);
/// ```
///
/// # Errors
/// As [`weighted_mean`], plus [`SmcError::CoordinateOutOfRange`] and
/// [`SmcError::InvalidProbability`].
pub fn weighted_quantiles(
    particles: &[f64],
    dim: usize,
    weights: &Weights,
    coordinate: usize,
    probabilities: &[f64],
) -> Result<Vec<f64>, SmcError> {
    check_rows(particles, dim, weights.len())?;
    if coordinate >= dim {
        return Err(SmcError::CoordinateOutOfRange { coordinate, dim });
    }
    if let Some(&value) = probabilities.iter().find(|q| !(0.0..=1.0).contains(*q)) {
        return Err(SmcError::InvalidProbability { value });
    }
    let mut pairs: Vec<(f64, f64)> = particles
        .chunks_exact(dim)
        .zip(weights.normalised())
        .filter(|(_, w)| **w > 0.0)
        .map(|(z, &w)| (z[coordinate], w))
        .collect();
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut cumulative = Vec::with_capacity(pairs.len());
    let mut acc = 0.0;
    for &(_, w) in &pairs {
        acc += w;
        cumulative.push(acc);
    }
    Ok(probabilities
        .iter()
        .map(|&q| {
            let k = cumulative.partition_point(|&c| c < q - 1e-12);
            pairs[k.min(pairs.len() - 1)].0
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_moments_match_hand_computation() {
        // Points (0,0), (2,0), (0,4) with weights 1/2, 1/4, 1/4.
        let w = Weights::from_log_weights(vec![2f64.ln(), 0.0, 0.0]).unwrap();
        let z = [0.0, 0.0, 2.0, 0.0, 0.0, 4.0];
        let m = weighted_mean(&z, 2, &w).unwrap();
        assert!((m[0] - 0.5).abs() < 1e-15 && (m[1] - 1.0).abs() < 1e-15);
        let c = weighted_covariance(&z, 2, &w).unwrap();
        // Var x = E x² − (E x)² = 1 − 0.25; Var y = 4 − 1; Cov = E xy − 0.5 = −0.5.
        let exact = [0.75, -0.5, -0.5, 3.0];
        for (a, b) in c.iter().zip(&exact) {
            assert!((a - b).abs() < 1e-14, "{c:?}");
        }
        assert_eq!(weighted_variance(&z, 2, &w).unwrap().len(), 2);
    }

    #[test]
    fn quantiles_skip_zero_weights_and_validate() {
        let w = Weights::from_log_weights(vec![f64::NEG_INFINITY, 0.0, 0.0]).unwrap();
        let q = weighted_quantiles(&[-100.0, 1.0, 2.0], 1, &w, 0, &[0.0, 0.5, 1.0]).unwrap();
        assert_eq!(q, vec![1.0, 1.0, 2.0]);
        assert_eq!(
            weighted_quantiles(&[1.0, 2.0, 3.0], 1, &w, 0, &[1.5]),
            Err(SmcError::InvalidProbability { value: 1.5 })
        );
        assert_eq!(
            weighted_quantiles(&[1.0, 2.0, 3.0], 1, &w, 1, &[0.5]),
            Err(SmcError::CoordinateOutOfRange {
                coordinate: 1,
                dim: 1
            })
        );
        assert!(matches!(
            weighted_mean(&[1.0, 2.0], 1, &w),
            Err(SmcError::DimensionMismatch { .. })
        ));
    }
}
