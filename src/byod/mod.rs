//! **Bring your own data**: model specification files, data files and the `train`, `adapt`,
//! `suggest` and `predict` commands, so that ofm can be used on one's own robot data without
//! writing Rust. The tutorial is `docs/byod.md`; example files are in `docs/byod/`.
//!
//! * [`spec`] — the model specification (JSON), one to one with
//!   [`Model::builder`](ofm_dsl::model::Model::builder), validated with errors naming the field;
//! * [`data`] — transitions as JSON Lines or CSV, objects named by string ids;
//! * [`files`] — the trained-model file (spec + model + id table) and the posterior file of an
//!   adapted object;
//! * [`commands`] — the four commands as clap argument structs and `run_*` functions.
//!
//! Every error names the file, the line (where there is one) and the field.

pub mod commands;
pub mod data;
pub mod files;
mod json;
pub mod spec;

pub use commands::{
    AdaptArgs, ByodCommand, PredictArgs, SuggestArgs, TrainArgs, run_adapt, run_command,
    run_predict, run_suggest, run_train,
};
pub use data::{DataFormat, Dataset, OutcomeRule, Row, Schema};
pub use files::{AdaptMethod, Posterior, PosteriorFile, TrainedModel};
pub use spec::Spec;

use ofm_dsl::model::BuildError;
use ofm_inference::acquisition::AcquisitionError;
use ofm_inference::adapt::AdaptError;
use ofm_inference::engine::RunError;
use ofm_inference::smc::SmcError;
use ofm_inference::train::TrainError;
use std::path::PathBuf;

/// Why a command failed. File errors name the file, the 1-based line where the file has lines
/// (data files; JSON syntax errors) and the field.
#[derive(Debug, thiserror::Error)]
pub enum ByodError {
    /// A file could not be read or written.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file is not UTF-8 text.
    #[error("{}:{line}: not valid UTF-8 text", .path.display())]
    Encoding {
        /// The file.
        path: PathBuf,
        /// The first line with an invalid byte.
        line: usize,
    },
    /// Malformed text: a JSON syntax error (including a key given twice), or a malformed CSV
    /// row.
    #[error("{}:{line}:{column}: {message}", .path.display())]
    Syntax {
        /// The file.
        path: PathBuf,
        /// Line (1-based).
        line: usize,
        /// Column (1-based; 0 when unknown).
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// A field is missing, unknown, of the wrong type or has an invalid value.
    #[error("{}{}: field \"{field}\": {reason}", .path.display(), line_suffix(*.line))]
    Field {
        /// The file.
        path: PathBuf,
        /// The line, for files with one record per line.
        line: Option<usize>,
        /// The field's path, e.g. `network.hidden[1]` or `objects[0].dx`.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// The model builder rejected the specification.
    #[error("{}: field \"{field}\": {source}", .path.display())]
    Build {
        /// The specification (or model) file.
        path: PathBuf,
        /// The field responsible.
        field: String,
        /// The builder's error.
        source: BuildError,
    },
    /// Two files that must belong together do not (a posterior from another model, a model
    /// inconsistent with its own specification).
    #[error("{}: field \"{field}\": expected {expected}, found {found}", .path.display())]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The field that disagrees.
        field: String,
        /// What the other file (or the specification) says.
        expected: String,
        /// What this file says.
        found: String,
    },
    /// A candidate or prediction could not be evaluated.
    #[error("{}:{line}: {source}", .path.display())]
    Acquisition {
        /// The data file.
        path: PathBuf,
        /// The line of the transition.
        line: usize,
        /// Why.
        source: AcquisitionError,
    },
    /// A prediction produced a non-finite value (the model's weights are degenerate for it).
    #[error("{}:{line}: the predictive {what} is {value}", .path.display())]
    NonFinitePrediction {
        /// The data file.
        path: PathBuf,
        /// The line of the transition.
        line: usize,
        /// Which quantity.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// The training engine could not be set up.
    #[error("training: {0}")]
    Train(#[from] TrainError),
    /// The training run failed.
    #[error("training run: {0}")]
    Run(#[from] RunError),
    /// Adaptation failed.
    #[error("adaptation: {0}")]
    Adapt(#[from] AdaptError),
    /// The particle system failed.
    #[error("SMC: {0}")]
    Smc(#[from] SmcError),
    /// A command-line option has an invalid value.
    #[error("option --{option}: {reason}")]
    Usage {
        /// The option's long name.
        option: &'static str,
        /// Why the value is invalid.
        reason: String,
    },
}

fn line_suffix(line: Option<usize>) -> String {
    line.map(|l| format!(":{l}")).unwrap_or_default()
}

impl ByodError {
    pub(crate) fn field(
        path: &std::path::Path,
        line: Option<usize>,
        field: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        ByodError::Field {
            path: path.to_owned(),
            line,
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        ByodError::Io {
            path: path.to_owned(),
            source,
        }
    }
}

/// Reads a file's bytes, naming it in the error.
pub(crate) fn read_bytes(path: &std::path::Path) -> Result<Vec<u8>, ByodError> {
    std::fs::read(path).map_err(|e| ByodError::io(path, e))
}

/// Decodes UTF-8 text (a leading byte-order mark is dropped), naming the first bad line.
pub(crate) fn decode<'a>(bytes: &'a [u8], path: &std::path::Path) -> Result<&'a str, ByodError> {
    match std::str::from_utf8(bytes) {
        Ok(text) => Ok(text.strip_prefix('\u{feff}').unwrap_or(text)),
        Err(e) => Err(ByodError::Encoding {
            path: path.to_owned(),
            line: 1 + bytes[..e.valid_up_to()]
                .iter()
                .filter(|&&b| b == b'\n')
                .count(),
        }),
    }
}

/// Parses a JSON document strictly, turning syntax errors into [`ByodError::Syntax`].
pub(crate) fn parse_json(
    text: &str,
    path: &std::path::Path,
) -> Result<json::StrictValue, ByodError> {
    json::parse(text).map_err(|e| ByodError::Syntax {
        path: path.to_owned(),
        line: e.line,
        column: e.column,
        message: e.message,
    })
}

/// Deserialises a typed document from a strict value, naming the offending field.
pub(crate) fn typed<T: serde::de::DeserializeOwned>(
    value: &json::StrictValue,
    path: &std::path::Path,
) -> Result<T, ByodError> {
    json::from_strict(value).map_err(|e| {
        let field = match e.path() {
            "" => "(document)".to_owned(),
            p => p.to_owned(),
        };
        ByodError::field(path, None, field, e.message)
    })
}
