//! The engine framework, shaped like argmin: an engine is a state plus one `step`; a single
//! [`Runner`] owns the loop, termination, validation and early stopping, rejection of bad
//! steps, observers and checkpoints.
//!
//! An engine keeps *everything* that evolves — parameters, optimiser moments, its
//! [`EngineRng`](crate::rng::EngineRng) — in [`Engine::State`], and keeps its configuration
//! and data in `self`. That split is what makes a run resumable: the runner serialises the
//! state (with its own bookkeeping) and a resumed run continues bit-for-bit.
//!
//! ```
//! use ofm_inference::engine::{Engine, Runner, StepError, Telemetry, Termination};
//! use serde::{Deserialize, Serialize};
//!
//! /// Gradient descent on f(x) = x².
//! struct Descent { lr: f64 }
//! #[derive(Clone, Serialize, Deserialize)]
//! struct X(f64);
//! #[derive(Clone)]
//! struct Loss(f64);
//! impl Telemetry for Loss {
//!     fn fields(&self) -> Vec<(&'static str, f64)> { vec![("loss", self.0)] }
//! }
//! impl Engine for Descent {
//!     type State = X;
//!     type Record = Loss;
//!     fn step(&self, x: &mut X) -> Result<Loss, StepError> {
//!         x.0 -= self.lr * 2.0 * x.0;
//!         Ok(Loss(x.0 * x.0))
//!     }
//! }
//!
//! let report = Runner::new(Descent { lr: 0.25 }).max_steps(10).run(X(1.0)).unwrap();
//! assert_eq!(report.termination, Termination::MaxSteps);
//! assert_eq!(report.state.0, 0.5f64.powi(10)); // x halves every step
//! ```

pub mod checkpoint;
pub mod observer;
pub mod runner;

pub use checkpoint::{Checkpoint, CheckpointError, EarlyStoppingState};
pub use observer::{
    CsvWriter, JsonLinesWriter, MemoryTrace, Observer, ObserverError, ProgressBarObserver, RunEnd,
    RunStart, TraceEvent, ValidationEvent,
};
pub use runner::{
    BestValidation, ConfigError, Rejection, RunError, RunReport, Runner, Termination,
};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// One iterative algorithm: immutable configuration and data in `self`, everything that
/// changes in [`Engine::State`].
pub trait Engine {
    /// Everything that evolves, including the engine's RNG; serialised into checkpoints.
    type State: Clone + Serialize + DeserializeOwned;
    /// What one step reports (losses, ESS, …), passed to observers.
    type Record: Telemetry + Clone;

    /// Advance one step. A non-finite loss/gradient must not be applied: return
    /// `Err(StepError::NonFinite { what, value })` naming the member/object (e.g.
    /// `"member 3"`, `"object 7"`) with the state's RNG advanced but parameters untouched,
    /// so that the retried step draws fresh randomness.
    ///
    /// # Errors
    /// [`StepError::NonFinite`] / [`StepError::Invalid`] reject this step (the runner retries,
    /// up to its rejection limit); [`StepError::Fatal`] ends the run.
    fn step(&self, state: &mut Self::State) -> Result<Self::Record, StepError>;

    /// Validation metric for early stopping (lower is better); `None` if not available.
    fn validate(&self, _state: &Self::State) -> Option<f64> {
        None
    }

    /// Whether the engine has nothing left to do (e.g. all observations assimilated); the
    /// runner then stops with [`Termination::EngineDone`]. Checked before every step.
    fn is_done(&self, _state: &Self::State) -> bool {
        false
    }
}

impl<E: Engine + ?Sized> Engine for &E {
    type State = E::State;
    type Record = E::Record;
    fn step(&self, state: &mut Self::State) -> Result<Self::Record, StepError> {
        (**self).step(state)
    }
    fn validate(&self, state: &Self::State) -> Option<f64> {
        (**self).validate(state)
    }
    fn is_done(&self, state: &Self::State) -> bool {
        (**self).is_done(state)
    }
}

/// Named scalar telemetry of a step record, for traces, CSV and progress display.
///
/// Return the same names in the same order on every step: tabular writers take their columns
/// from the first record and reject records whose names differ.
pub trait Telemetry {
    /// `(name, value)` pairs.
    fn fields(&self) -> Vec<(&'static str, f64)>;
}

/// Why a step was not applied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Error)]
pub enum StepError {
    /// A loss, gradient or weight was NaN or infinite; the step is rejected.
    #[error("non-finite value {value} in {what}")]
    NonFinite {
        /// What produced it, e.g. `"member 3"`, `"object 7"`, `"member 3 gradient[12]"`.
        what: String,
        /// The offending value (NaN or ±∞).
        #[serde(with = "nonfinite_f64")]
        value: f64,
    },
    /// Another recoverable problem with this step (e.g. a proposal outside the support);
    /// the step is rejected.
    #[error("invalid step in {what}: {reason}")]
    Invalid {
        /// What was involved.
        what: String,
        /// Why the step is invalid.
        reason: String,
    },
    /// An unrecoverable problem: the run ends with [`RunError::Fatal`].
    #[error("fatal: {reason}")]
    Fatal {
        /// What went wrong.
        reason: String,
    },
}

impl StepError {
    /// Shorthand for [`StepError::NonFinite`].
    #[must_use]
    pub fn non_finite(what: impl Into<String>, value: f64) -> Self {
        Self::NonFinite {
            what: what.into(),
            value,
        }
    }

    /// Whether the runner may retry (everything but [`StepError::Fatal`]).
    #[must_use]
    pub fn is_recoverable(&self) -> bool {
        !matches!(self, Self::Fatal { .. })
    }
}

/// Serde for floats that may be non-finite: JSON has no NaN/∞, so those are written as the
/// strings `"NaN"`, `"inf"`, `"-inf"` and finite values as numbers.
pub(crate) mod nonfinite_f64 {
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub(crate) fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_str(label(*v))
        }
    }

    /// The string written for a non-finite value.
    pub(crate) fn label(v: f64) -> &'static str {
        if v.is_nan() {
            "NaN"
        } else if v > 0.0 {
            "inf"
        } else {
            "-inf"
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Num(f64),
        Text(String),
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Repr::deserialize(d)? {
            Repr::Num(v) => Ok(v),
            Repr::Text(t) => match t.as_str() {
                "NaN" => Ok(f64::NAN),
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                other => Err(D::Error::custom(format!(
                    "expected a number, \"NaN\", \"inf\" or \"-inf\", got {other:?}"
                ))),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_error_with_nan_roundtrips_through_json() {
        for value in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1.5] {
            let e = StepError::non_finite("member 3", value);
            let json = serde_json::to_string(&e).unwrap();
            let back: StepError = serde_json::from_str(&json).unwrap();
            match back {
                StepError::NonFinite { what, value: v } => {
                    assert_eq!(what, "member 3");
                    assert_eq!(v.to_bits(), value.to_bits(), "{json}");
                }
                other => panic!("wrong variant {other:?}"),
            }
        }
        let err = serde_json::from_str::<StepError>(r#"{"NonFinite":{"what":"x","value":"nope"}}"#)
            .unwrap_err();
        assert!(err.to_string().contains("nope"), "{err}");
    }

    #[test]
    fn display_names_what_and_value() {
        let e = StepError::non_finite("object 7", f64::NAN);
        assert_eq!(e.to_string(), "non-finite value NaN in object 7");
        assert!(e.is_recoverable());
        assert!(!StepError::Fatal { reason: "x".into() }.is_recoverable());
    }
}
