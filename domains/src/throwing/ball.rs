//! Balls, their hidden properties, and throws.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_8};

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use super::ThrowError;

/// Default ball radius (m), the radius of every ball in the code-version setting.
pub const DEFAULT_RADIUS: f64 = 0.025;
/// Default linear drag coefficient (1/s), the fixed drag of the paper-text setting.
pub const DEFAULT_DRAG: f64 = 1.0;
/// Default rolling-resistance coefficient (m), the middle of the sampled range.
pub const DEFAULT_ROLLING: f64 = 5.5e-4;

/// Lowest release angle of random throws (π/8 rad).
pub const MIN_THROW_ANGLE: f64 = FRAC_PI_8;
/// Highest release angle of random throws (3π/8 rad).
pub const MAX_THROW_ANGLE: f64 = 3.0 * FRAC_PI_8;
/// Largest spin magnitude of random throws (rad/s).
pub const MAX_THROW_SPIN: f64 = 10.0;

/// A ball: the physical properties that differ from ball to ball.
///
/// Mass (1 kg) and the materials are shared by all balls and live in
/// [`ThrowSimulator`](super::ThrowSimulator). Fields are public for reading; build balls with
/// [`Ball::new`], which validates them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ball {
    /// Radius (m), positive.
    pub radius: f64,
    /// Linear drag coefficient d (1/s), non-negative: the drag force is `−m·v·d·(1 + ‖v‖)`.
    pub drag: f64,
    /// Rolling-resistance coefficient μ_roll (m, as in Bullet), non-negative: while touching a
    /// surface the ball feels a torque of magnitude `μ_roll·N` against its rolling spin.
    pub rolling: f64,
}

impl Ball {
    /// A validated ball.
    ///
    /// # Errors
    /// [`ThrowError::InvalidRadius`] unless `radius` is positive and finite,
    /// [`ThrowError::InvalidDrag`] / [`ThrowError::InvalidRolling`] unless the coefficients are
    /// non-negative and finite.
    pub fn new(radius: f64, drag: f64, rolling: f64) -> Result<Self, ThrowError> {
        let ball = Self {
            radius,
            drag,
            rolling,
        };
        ball.validate()?;
        Ok(ball)
    }

    /// Checks the invariants [`Ball::new`] enforces (useful after deserialising).
    ///
    /// # Errors
    /// As [`Ball::new`].
    pub fn validate(&self) -> Result<(), ThrowError> {
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(ThrowError::InvalidRadius {
                radius: self.radius,
            });
        }
        if !(self.drag.is_finite() && self.drag >= 0.0) {
            return Err(ThrowError::InvalidDrag { drag: self.drag });
        }
        if !(self.rolling.is_finite() && self.rolling >= 0.0) {
            return Err(ThrowError::InvalidRolling {
                rolling: self.rolling,
            });
        }
        Ok(())
    }
}

impl Default for Ball {
    /// Radius 0.025 m, drag 1.0, rolling resistance 5.5e-4 m (the middle of the sampled range).
    fn default() -> Self {
        Self {
            radius: DEFAULT_RADIUS,
            drag: DEFAULT_DRAG,
            rolling: DEFAULT_ROLLING,
        }
    }
}

/// One throw: the action of the throwing domain.
///
/// **Spin sign convention: positive spin is topspin**, the sense in which a ball moving
/// towards +x rolls forward along the ground; its angular velocity is `(0, 0, −spin)` in the
/// simulator's y-up frame, where the throw goes towards +x. Negative spin is backspin. (The
/// sampled range is symmetric, so the convention only matters for reading single throws.)
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Throw {
    /// Release angle above the horizontal (rad), in `[0, π/2]`.
    pub angle: f64,
    /// Spin about the horizontal axis perpendicular to the throw (rad/s); positive = topspin.
    pub spin: f64,
}

impl Throw {
    /// A validated throw.
    ///
    /// # Errors
    /// [`ThrowError::AngleOutOfRange`] unless `0 ≤ angle ≤ π/2`, [`ThrowError::NonFiniteSpin`]
    /// unless `spin` is finite.
    pub fn new(angle: f64, spin: f64) -> Result<Self, ThrowError> {
        let throw = Self { angle, spin };
        throw.validate()?;
        Ok(throw)
    }

    /// Checks the invariants [`Throw::new`] enforces.
    ///
    /// # Errors
    /// As [`Throw::new`].
    pub fn validate(&self) -> Result<(), ThrowError> {
        // `contains` is false for NaN, so NaN angles are rejected too.
        if !(0.0..=FRAC_PI_2).contains(&self.angle) {
            return Err(ThrowError::AngleOutOfRange { angle: self.angle });
        }
        if !self.spin.is_finite() {
            return Err(ThrowError::NonFiniteSpin { spin: self.spin });
        }
        Ok(())
    }

    /// A random throw: angle ~ U(π/8, 3π/8), spin ~ U(−10, 10) rad/s, angle drawn first.
    pub fn random<R: Rng + ?Sized>(rng: &mut R) -> Self {
        let angle = rng.random_range(MIN_THROW_ANGLE..MAX_THROW_ANGLE);
        let spin = rng.random_range(-MAX_THROW_SPIN..MAX_THROW_SPIN);
        Self { angle, spin }
    }
}

/// Which ball properties are hidden (latent) and how they are distributed.
///
/// The paper's text names radius and rolling resistance; the original code's final version —
/// the one its throwing results came from — hid linear drag and rolling resistance with the
/// radius fixed. The code's version is the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum HiddenProperties {
    /// drag d ~ U(0.5, 1.5), μ_roll ~ U(1e-4, 1e-3) m, radius fixed at 0.025 m.
    #[default]
    CodeVersion,
    /// radius ~ U(0.02, 0.06) m, μ_roll ~ U(1e-4, 1e-3) m, drag fixed at 1.0.
    PaperText,
}

impl HiddenProperties {
    /// Range of the linear drag coefficient, `(low, high)`; equal ends mean fixed.
    #[must_use]
    pub fn drag_range(self) -> (f64, f64) {
        match self {
            Self::CodeVersion => (0.5, 1.5),
            Self::PaperText => (DEFAULT_DRAG, DEFAULT_DRAG),
        }
    }

    /// Range of the radius (m), `(low, high)`; equal ends mean fixed.
    #[must_use]
    pub fn radius_range(self) -> (f64, f64) {
        match self {
            Self::CodeVersion => (DEFAULT_RADIUS, DEFAULT_RADIUS),
            Self::PaperText => (0.02, 0.06),
        }
    }

    /// Range of the rolling-resistance coefficient (m), `(low, high)`.
    #[must_use]
    pub fn rolling_range(self) -> (f64, f64) {
        (1e-4, 1e-3)
    }

    /// Draws one ball. The draws are made in a fixed order (radius, drag, rolling) and a fixed
    /// property consumes no randomness, so a seed gives the same balls on every platform.
    pub fn sample_ball<R: Rng + ?Sized>(self, rng: &mut R) -> Ball {
        let draw = |rng: &mut R, (low, high): (f64, f64)| {
            if low == high {
                low
            } else {
                rng.random_range(low..high)
            }
        };
        let radius = draw(rng, self.radius_range());
        let drag = draw(rng, self.drag_range());
        let rolling = draw(rng, self.rolling_range());
        Ball {
            radius,
            drag,
            rolling,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::ChaCha8Rng;

    #[test]
    fn ball_constructor_rejects_bad_values() {
        assert!(matches!(
            Ball::new(0.0, 1.0, 1e-4),
            Err(ThrowError::InvalidRadius { radius }) if radius == 0.0
        ));
        assert!(matches!(
            Ball::new(f64::NAN, 1.0, 1e-4),
            Err(ThrowError::InvalidRadius { .. })
        ));
        assert!(matches!(
            Ball::new(0.02, -0.1, 1e-4),
            Err(ThrowError::InvalidDrag { drag }) if drag == -0.1
        ));
        assert!(matches!(
            Ball::new(0.02, 1.0, -1e-4),
            Err(ThrowError::InvalidRolling { rolling }) if rolling == -1e-4
        ));
        assert!(matches!(
            Ball::new(0.02, f64::INFINITY, 1e-4),
            Err(ThrowError::InvalidDrag { .. })
        ));
        assert!(Ball::new(0.02, 0.0, 0.0).is_ok());
    }

    #[test]
    fn throw_constructor_checks_angle_and_spin() {
        assert!(Throw::new(0.0, 0.0).is_ok());
        assert!(Throw::new(FRAC_PI_2, -10.0).is_ok());
        assert!(matches!(
            Throw::new(-1e-9, 0.0),
            Err(ThrowError::AngleOutOfRange { .. })
        ));
        assert!(matches!(
            Throw::new(FRAC_PI_2 + 1e-9, 0.0),
            Err(ThrowError::AngleOutOfRange { .. })
        ));
        assert!(matches!(
            Throw::new(f64::NAN, 0.0),
            Err(ThrowError::AngleOutOfRange { .. })
        ));
        assert!(matches!(
            Throw::new(0.5, f64::NAN),
            Err(ThrowError::NonFiniteSpin { .. })
        ));
    }

    #[test]
    fn sampled_balls_and_throws_respect_their_ranges() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for setting in [HiddenProperties::CodeVersion, HiddenProperties::PaperText] {
            for _ in 0..500 {
                let ball = setting.sample_ball(&mut rng);
                ball.validate().unwrap();
                for ((low, high), value) in [
                    (setting.radius_range(), ball.radius),
                    (setting.drag_range(), ball.drag),
                    (setting.rolling_range(), ball.rolling),
                ] {
                    assert!(
                        (low..=high).contains(&value),
                        "{setting:?}: {value} outside [{low}, {high}]"
                    );
                }
            }
        }
        let code = HiddenProperties::CodeVersion.sample_ball(&mut rng);
        assert_eq!(code.radius, DEFAULT_RADIUS);
        let paper = HiddenProperties::PaperText.sample_ball(&mut rng);
        assert_eq!(paper.drag, DEFAULT_DRAG);
        for _ in 0..500 {
            let throw = Throw::random(&mut rng);
            throw.validate().unwrap();
            assert!((MIN_THROW_ANGLE..MAX_THROW_ANGLE).contains(&throw.angle));
            assert!(throw.spin.abs() < MAX_THROW_SPIN);
        }
    }

    #[test]
    fn sampling_is_reproducible_from_a_seed() {
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (
                HiddenProperties::CodeVersion.sample_ball(&mut rng),
                Throw::random(&mut rng),
            )
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
    }
}
