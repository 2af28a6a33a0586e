//! Transitions: what was observed, what was done, what happened, and which objects took part.

use serde::{Deserialize, Serialize};

/// One datum (X_t, a_t, y_t, objects_t).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Which objects took part, in the network's order (for towers: bottom to top). Indices into
    /// the set of objects being modelled (training objects, or the one new object).
    pub objects: Vec<usize>,
    /// Observed features of each object, row-major `objects.len() × per-object features`, in raw
    /// units (the model normalises).
    pub object_features: Vec<f64>,
    /// Per-transition features (e.g. the action), raw units.
    pub globals: Vec<f64>,
    /// The outcome y, raw units (0/1 for binary outcomes).
    pub outcome: f64,
}

/// A transition that does not fit the model.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DataError {
    /// Wrong number of global features.
    #[error("transition {index}: {field} has {found} values, the model expects {expected}")]
    Width {
        /// Transition index.
        index: usize,
        /// Field name.
        field: &'static str,
        /// Values found.
        found: usize,
        /// Values expected.
        expected: usize,
    },
    /// The number of objects is not admitted by the model.
    #[error("transition {index}: {found} objects, the model admits {admitted}")]
    ObjectCount {
        /// Transition index.
        index: usize,
        /// Objects found.
        found: usize,
        /// What the model admits, in words.
        admitted: String,
    },
    /// An object id outside the known objects.
    #[error("transition {index}: unknown object id {id} (there are {known} objects)")]
    UnknownObject {
        /// Transition index.
        index: usize,
        /// The id.
        id: usize,
        /// How many objects exist.
        known: usize,
    },
    /// A NaN or infinite value.
    #[error("transition {index}: {field}[{position}] is {value}")]
    NotFinite {
        /// Transition index.
        index: usize,
        /// Field name.
        field: &'static str,
        /// Position in the field.
        position: usize,
        /// The value.
        value: f64,
    },
    /// The outcome is invalid for the likelihood.
    #[error("transition {index}: {source}")]
    Outcome {
        /// Transition index.
        index: usize,
        /// Why.
        source: crate::outcome::OutcomeError,
    },
}
