//! Errors of the throwing domain.

use std::path::PathBuf;

/// Everything that can go wrong when configuring a throw, simulating it, or loading a data set.
///
/// Every variant carries the offending value so that a caller can report it without re-deriving
/// it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ThrowError {
    /// The release angle lies outside `[0, π/2]` (or is not finite).
    #[error("release angle {angle} rad is outside [0, π/2]")]
    AngleOutOfRange {
        /// The rejected angle, in radians.
        angle: f64,
    },
    /// The spin is not a finite number.
    #[error("spin {spin} rad/s is not finite")]
    NonFiniteSpin {
        /// The rejected spin, in rad/s.
        spin: f64,
    },
    /// The ball radius is zero, negative or not finite.
    #[error("ball radius {radius} m must be positive and finite")]
    InvalidRadius {
        /// The rejected radius, in metres.
        radius: f64,
    },
    /// The linear drag coefficient is negative or not finite.
    #[error("ball drag {drag} 1/s must be non-negative and finite")]
    InvalidDrag {
        /// The rejected drag coefficient.
        drag: f64,
    },
    /// The rolling-resistance coefficient is negative or not finite.
    #[error("rolling resistance {rolling} m must be non-negative and finite")]
    InvalidRolling {
        /// The rejected rolling-resistance coefficient, in metres.
        rolling: f64,
    },
    /// The standard deviation of the outcome noise is negative or not finite.
    #[error("outcome noise standard deviation {noise_sd} m must be non-negative and finite")]
    InvalidNoise {
        /// The rejected standard deviation, in metres.
        noise_sd: f64,
    },
    /// A simulator setting is out of its valid range.
    #[error("simulator setting `{name}` = {value} is invalid: {reason}")]
    InvalidSetting {
        /// The builder method / field name of the setting.
        name: &'static str,
        /// The rejected value.
        value: f64,
        /// What the value must satisfy.
        reason: &'static str,
    },
    /// The ball reached a non-finite state (a physics blow-up); the step at which it happened.
    #[error("the simulation diverged at step {step} (non-finite ball state)")]
    Diverged {
        /// The 1-based step index at which the state became non-finite.
        step: usize,
    },
    /// Reading or writing a data-set file failed.
    #[error("cannot access throwing data set {path:?}: {source}")]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A data-set file is not valid JSON of the expected shape.
    #[error("throwing data set {path:?} is not valid JSON: {source}")]
    Json {
        /// The file involved.
        path: PathBuf,
        /// The underlying parse error.
        #[source]
        source: serde_json::Error,
    },
    /// A ball of a data set is invalid.
    #[error("throwing data set is invalid: ball {index}: {source}")]
    InvalidBall {
        /// Index of the offending ball.
        index: usize,
        /// Why it is invalid.
        #[source]
        source: Box<ThrowError>,
    },
    /// A throw record of a data set is invalid.
    #[error("throwing data set is invalid: throw record {record}: {reason}")]
    InvalidRecord {
        /// Index of the offending throw record.
        record: usize,
        /// What is wrong with it.
        reason: String,
    },
}
