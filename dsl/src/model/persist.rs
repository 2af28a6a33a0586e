//! Saving and loading models as JSON, with validation on load.

use super::{BuildError, Model};
use crate::network::Network;
use crate::outcome::Likelihood;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const FORMAT: &str = "ofm-model";
const VERSION: u32 = 1;

/// Why a model file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    /// Reading or writing failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not valid JSON, or not a model of this type.
    #[error("{path}: not a valid model file: {message}")]
    Parse {
        /// The file (or `<string>`).
        path: PathBuf,
        /// serde's message, with line and column.
        message: String,
    },
    /// A different format or version.
    #[error("{path}: format {format:?} version {version}, expected {FORMAT:?} version {VERSION}")]
    Format {
        /// The file.
        path: PathBuf,
        /// Format found.
        format: String,
        /// Version found.
        version: u32,
    },
    /// Parsed, but internally inconsistent (e.g. weights of the wrong length).
    #[error("{path}: inconsistent model: {source}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: BuildError,
    },
}

#[derive(Serialize)]
struct FileOut<'a, T> {
    format: &'static str,
    version: u32,
    model: &'a T,
}

#[derive(Deserialize)]
struct FileIn<T> {
    format: String,
    version: u32,
    model: T,
}

#[derive(Deserialize)]
struct Header {
    format: String,
    version: u32,
}

impl<N, L> Model<N, L>
where
    N: Network + Serialize + DeserializeOwned,
    L: Likelihood + Serialize + DeserializeOwned,
{
    /// The model as a JSON document (format tag, version, model). Floats round-trip exactly.
    pub fn to_json(&self) -> String {
        serde_json::to_string(&FileOut {
            format: FORMAT,
            version: VERSION,
            model: self,
        })
        .expect("models serialise")
    }

    /// Parses and validates a JSON model document.
    pub fn from_json(text: &str) -> Result<Self, ModelFileError> {
        Self::from_json_at(text, Path::new("<string>"))
    }

    fn from_json_at(text: &str, path: &Path) -> Result<Self, ModelFileError> {
        let parse = |e: serde_json::Error| ModelFileError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        };
        let header: Header = serde_json::from_str(text).map_err(parse)?;
        if header.format != FORMAT || header.version != VERSION {
            return Err(ModelFileError::Format {
                path: path.to_owned(),
                format: header.format,
                version: header.version,
            });
        }
        let file: FileIn<Model<N, L>> = serde_json::from_str(text).map_err(parse)?;
        let _ = (file.format, file.version);
        file.model
            .validated()
            .map_err(|source| ModelFileError::Invalid {
                path: path.to_owned(),
                source,
            })
    }

    /// Writes the model atomically (temporary file in the same directory, then rename), so an
    /// interrupted save never leaves a half-written model.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), ModelFileError> {
        let path = path.as_ref();
        crate::io::write_atomic(path, self.to_json().as_bytes()).map_err(|source| {
            ModelFileError::Io {
                path: path.to_owned(),
                source,
            }
        })
    }

    /// Reads and validates a model file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ModelFileError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ModelFileError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_json_at(&text, path)
    }

    /// Re-checks every invariant the builder established (used after deserialising).
    fn validated(self) -> Result<Self, BuildError> {
        let mut net = self.ensemble.net.clone();
        let io = net.io();
        net.bind(&io).map_err(BuildError::Network)?;
        if self.prior.dim() != self.latent_dim || io.latent != self.latent_dim {
            return Err(BuildError::PriorDimension {
                prior: self.prior.dim(),
                latent: self.latent_dim,
            });
        }
        if io.outputs != self.outcome.n_outputs() {
            return Err(BuildError::OutcomeWidth {
                likelihood_needs: self.outcome.n_outputs(),
                network_gives: io.outputs,
            });
        }
        if io.globals != self.features.globals.len()
            || io.object_features != self.features.per_object.len()
        {
            return Err(BuildError::Network(crate::network::BindError::Mismatch {
                what: "features",
                network: io.globals + io.object_features,
                model: self.features.globals.len() + self.features.per_object.len(),
            }));
        }
        self.outcome.validate()?;
        super::builder::check_normalisation(
            &self.normalisation,
            &io,
            self.outcome.is_continuous(),
        )?;
        let members = self.ensemble.members.clone();
        if let Some((member, _)) = members
            .iter()
            .enumerate()
            .find(|(_, p)| p.iter().any(|v| !v.is_finite()))
        {
            return Err(BuildError::Normalisation(format!(
                "member {member} has non-finite parameters"
            )));
        }
        let posteriors = self.posteriors.clone();
        let mut model = self.with_members(members)?;
        model.set_posteriors(posteriors)?;
        Ok(model)
    }
}
