//! Resampling schemes as pure functions: weights and an RNG in, ancestor indices out.
//!
//! Each scheme draws `m` ancestors so that particle `i` is chosen `N_i` times with
//! `E[N_i] = m·W_i` (unbiasedness). They differ in the variance of `N_i`: multinomial is the
//! largest (`m W_i (1 − W_i)`); stratified and residual are never larger; systematic gives each
//! particle `⌊m W_i⌋` or `⌈m W_i⌉` copies. All run in `O(N + m)`: the inverse-CDF schemes walk the
//! cumulative weights once against sorted uniforms.
//!
//! Weights need not sum exactly to 1 (they are rescaled by their sum), but must be finite and
//! non-negative with a positive sum. A particle of weight zero is never chosen.

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use super::SmcError;

/// The choice of resampling scheme.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Resampling {
    /// `m` independent draws from the weights.
    Multinomial,
    /// One uniform shared by `m` evenly spaced points (lowest variance in practice; the default).
    #[default]
    Systematic,
    /// One uniform per stratum `[i/m, (i+1)/m)`.
    Stratified,
    /// `⌊m W_i⌋` deterministic copies, the remainder multinomial on the residual weights.
    Residual,
}

impl Resampling {
    /// Draw `m` ancestor indices with this scheme.
    ///
    /// # Errors
    /// As [`multinomial`].
    pub fn resample<R: Rng + ?Sized>(
        self,
        weights: &[f64],
        m: usize,
        rng: &mut R,
    ) -> Result<Vec<usize>, SmcError> {
        match self {
            Self::Multinomial => multinomial(weights, m, rng),
            Self::Systematic => systematic(weights, m, rng),
            Self::Stratified => stratified(weights, m, rng),
            Self::Residual => residual(weights, m, rng),
        }
    }
}

/// Checks the weights and returns their sum and the index of the last positive weight.
fn validate(weights: &[f64]) -> Result<(f64, usize), SmcError> {
    if weights.is_empty() {
        return Err(SmcError::Empty);
    }
    let mut total = 0.0;
    let mut last_positive = None;
    for (index, &value) in weights.iter().enumerate() {
        if !(value.is_finite() && value >= 0.0) {
            return Err(SmcError::InvalidWeight { index, value });
        }
        if value > 0.0 {
            last_positive = Some(index);
        }
        total += value;
    }
    match last_positive {
        Some(last) if total.is_finite() => Ok((total, last)),
        _ => Err(SmcError::ZeroTotalWeight {
            n_particles: weights.len(),
        }),
    }
}

/// Inverse CDF of the weights at the sorted points `u_k · total`, `u_k ∈ [0, 1)`.
///
/// Stops the walk at the last positive weight, so that a point rounded up to `total` still lands
/// on a particle of positive weight.
fn inverse_cdf(
    sorted_u: impl Iterator<Item = f64>,
    weights: &[f64],
    total: f64,
    last_positive: usize,
    out: &mut Vec<usize>,
) {
    let mut j = 0;
    let mut cumulative = weights[0];
    for u in sorted_u {
        let target = u * total;
        while cumulative <= target && j < last_positive {
            j += 1;
            cumulative += weights[j];
        }
        out.push(j);
    }
}

/// Multinomial resampling: `m` i.i.d. draws from the weights.
///
/// Sorted uniforms come from normalised cumulative sums of `m + 1` standard exponentials (the
/// uniform order statistics), so no sort is needed.
///
/// # Errors
/// [`SmcError::Empty`] for no weights, [`SmcError::InvalidWeight`] for a negative or non-finite
/// weight, [`SmcError::ZeroTotalWeight`] when all are zero.
pub fn multinomial<R: Rng + ?Sized>(
    weights: &[f64],
    m: usize,
    rng: &mut R,
) -> Result<Vec<usize>, SmcError> {
    let (total, last) = validate(weights)?;
    let mut out = Vec::with_capacity(m);
    multinomial_into(weights, total, last, m, rng, &mut out);
    Ok(out)
}

fn multinomial_into<R: Rng + ?Sized>(
    weights: &[f64],
    total: f64,
    last: usize,
    m: usize,
    rng: &mut R,
    out: &mut Vec<usize>,
) {
    // 1 − U ∈ (0, 1], so every exponential is finite and non-negative.
    let mut exp = || -(1.0 - rng.random::<f64>()).ln();
    let mut partial = Vec::with_capacity(m);
    let mut acc = 0.0;
    for _ in 0..m {
        acc += exp();
        partial.push(acc);
    }
    let norm = acc + exp();
    inverse_cdf(
        partial.into_iter().map(|s| s / norm),
        weights,
        total,
        last,
        out,
    );
}

/// Systematic resampling: the points `(k + U)/m`, `k = 0..m`, for one uniform `U`.
///
/// # Errors
/// As [`multinomial`].
pub fn systematic<R: Rng + ?Sized>(
    weights: &[f64],
    m: usize,
    rng: &mut R,
) -> Result<Vec<usize>, SmcError> {
    let (total, last) = validate(weights)?;
    let u: f64 = rng.random();
    let mut out = Vec::with_capacity(m);
    let mf = m as f64;
    inverse_cdf(
        (0..m).map(|k| (k as f64 + u) / mf),
        weights,
        total,
        last,
        &mut out,
    );
    Ok(out)
}

/// Stratified resampling: the points `(k + U_k)/m` with independent uniforms `U_k`.
///
/// # Errors
/// As [`multinomial`].
pub fn stratified<R: Rng + ?Sized>(
    weights: &[f64],
    m: usize,
    rng: &mut R,
) -> Result<Vec<usize>, SmcError> {
    let (total, last) = validate(weights)?;
    let mut out = Vec::with_capacity(m);
    let mf = m as f64;
    let points: Vec<f64> = (0..m)
        .map(|k| (k as f64 + rng.random::<f64>()) / mf)
        .collect();
    inverse_cdf(points.into_iter(), weights, total, last, &mut out);
    Ok(out)
}

/// Residual resampling: `⌊m W_i⌋` copies of each particle, then multinomial draws for the
/// remaining `m − Σ ⌊m W_i⌋` on the residual weights `m W_i − ⌊m W_i⌋`.
///
/// The deterministic copies come first in the output, in particle order.
///
/// # Errors
/// As [`multinomial`].
pub fn residual<R: Rng + ?Sized>(
    weights: &[f64],
    m: usize,
    rng: &mut R,
) -> Result<Vec<usize>, SmcError> {
    let (total, _) = validate(weights)?;
    let mf = m as f64;
    let mut out = Vec::with_capacity(m);
    let mut residuals = Vec::with_capacity(weights.len());
    for (i, &w) in weights.iter().enumerate() {
        let expected = mf * (w / total);
        let copies = expected.floor();
        // `copies ≤ m` because W_i ≤ 1; the cast cannot truncate a meaningful value.
        for _ in 0..(copies as usize) {
            out.push(i);
        }
        residuals.push((expected - copies).max(0.0));
    }
    // Rounding could in principle push the deterministic copies one past m.
    out.truncate(m);
    let remaining = m - out.len();
    if remaining > 0 {
        match validate(&residuals) {
            Ok((r_total, r_last)) => {
                multinomial_into(&residuals, r_total, r_last, remaining, rng, &mut out);
            }
            // All residuals rounded to zero although copies are missing: draw the rest from the
            // weights themselves, which keeps every draw on a positive-weight particle.
            Err(_) => {
                let (total, last) = validate(weights)?;
                multinomial_into(weights, total, last, remaining, rng, &mut out);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::ChaCha8Rng;

    const ALL: [Resampling; 4] = [
        Resampling::Multinomial,
        Resampling::Systematic,
        Resampling::Stratified,
        Resampling::Residual,
    ];

    #[test]
    fn zero_weight_particles_are_never_chosen() {
        // Zero weights at both ends and in the middle, including after the last positive weight
        // (the place where a rounded-up point would land without the guard).
        let w = [0.0, 0.3, 0.0, 0.7, 0.0, 0.0];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for scheme in ALL {
            for _ in 0..200 {
                let a = scheme.resample(&w, 17, &mut rng).unwrap();
                assert_eq!(a.len(), 17);
                assert!(a.iter().all(|&i| i == 1 || i == 3), "{scheme:?}: {a:?}");
            }
        }
    }

    #[test]
    fn systematic_gives_floor_or_ceil_copies() {
        let w = [0.05, 0.13, 0.42, 0.4];
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..500 {
            let a = systematic(&w, 10, &mut rng).unwrap();
            for (i, wi) in w.iter().enumerate() {
                let c = a.iter().filter(|&&j| j == i).count() as f64;
                let e = 10.0 * wi;
                assert!(c == e.floor() || c == e.ceil(), "particle {i}: {c} vs {e}");
            }
        }
    }

    #[test]
    fn residual_keeps_the_deterministic_copies() {
        let w = [0.26, 0.5, 0.24];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100 {
            let a = residual(&w, 10, &mut rng).unwrap();
            assert_eq!(&a[..9], &[0, 0, 1, 1, 1, 1, 1, 2, 2]);
            assert_eq!(a.len(), 10);
        }
    }

    #[test]
    fn invalid_weights_are_rejected() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for scheme in ALL {
            assert_eq!(scheme.resample(&[], 3, &mut rng), Err(SmcError::Empty));
            assert_eq!(
                scheme.resample(&[0.5, -0.1], 3, &mut rng),
                Err(SmcError::InvalidWeight {
                    index: 1,
                    value: -0.1
                })
            );
            assert_eq!(
                scheme.resample(&[0.0, 0.0], 3, &mut rng),
                Err(SmcError::ZeroTotalWeight { n_particles: 2 })
            );
            assert!(matches!(
                scheme.resample(&[f64::NAN], 3, &mut rng),
                Err(SmcError::InvalidWeight { index: 0, .. })
            ));
        }
    }

    #[test]
    fn unnormalised_weights_are_rescaled() {
        // Weights 2:6 are the normalised 0.25:0.75; systematic must give exactly 1 and 3 copies.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let a = systematic(&[2.0, 6.0], 4, &mut rng).unwrap();
        assert_eq!(a, vec![0, 1, 1, 1]);
    }
}
