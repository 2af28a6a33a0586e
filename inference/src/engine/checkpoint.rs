//! Checkpoints: the runner's complete state as JSON, written atomically, read back exactly.
//!
//! A [`Checkpoint`] holds the engine state plus the runner's bookkeeping (step and attempt
//! counters, rejections so far, validation/early-stopping state including the best engine
//! state). Resuming from it continues exactly as the uninterrupted run would have.
//!
//! Exactness relies on serde_json's `float_roundtrip` feature (enabled in the workspace
//! manifest): serde_json always writes an `f64` as its shortest round-trip decimal, but
//! without that feature its parser misreads roughly one double in ten by an ulp, and a resumed
//! run would drift from the uninterrupted one. The tests below pin this.

use std::fs::{self, File};
use std::io::{self, Write as _};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use thiserror::Error;

use super::runner::{BestValidation, Rejection};

/// Version of the checkpoint layout written by this crate.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// Why a checkpoint could not be written or read.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// Reading or writing the file failed.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The checkpoint (or temporary) file involved.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
    /// The state could not be serialised.
    #[error("checkpoint: cannot serialise state: {source}")]
    Encode {
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
    /// The state serialises to something that does not deserialise back (typically a NaN
    /// or infinite float, which JSON writes as `null`); refused so that no unloadable
    /// checkpoint is ever written.
    #[error("checkpoint: state would not load back: {source}")]
    NotRestorable {
        /// The deserialisation error on the freshly serialised state.
        #[source]
        source: serde_json::Error,
    },
    /// The text is not valid JSON.
    #[error("checkpoint: invalid JSON: {source}")]
    Syntax {
        /// The parser's error (with line and column).
        #[source]
        source: serde_json::Error,
    },
    /// Valid JSON that does not match the checkpoint layout or the engine's state type.
    #[error("checkpoint: does not match the expected layout: {source}")]
    Decode {
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
    /// Written by an incompatible version of this crate.
    #[error("checkpoint: format {found}, this build reads format {expected}")]
    Format {
        /// Format number found in the file.
        found: u64,
        /// Format number this build reads.
        expected: u32,
    },
}

/// Validation bookkeeping carried across checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EarlyStoppingState<S> {
    /// Best (lowest) finite validation metric so far and the step it was measured at.
    pub best: Option<BestValidation>,
    /// Engine state at [`EarlyStoppingState::best`]; kept only when the runner restores the
    /// best state at the end.
    pub best_state: Option<S>,
    /// Validations since the best one (the early-stopping patience counter).
    pub bad_validations: u64,
}

impl<S> Default for EarlyStoppingState<S> {
    fn default() -> Self {
        Self {
            best: None,
            best_state: None,
            bad_validations: 0,
        }
    }
}

/// The runner's complete state at the end of an accepted step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint<S> {
    /// Layout version, [`CHECKPOINT_FORMAT`] when written by this build.
    pub format: u32,
    /// Accepted steps so far.
    pub step: u64,
    /// Step attempts so far (accepted + rejected).
    pub attempts: u64,
    /// Rejected attempts since the last accepted step.
    pub consecutive_rejections: u64,
    /// Every rejected attempt so far.
    pub rejections: Vec<Rejection>,
    /// Validation and early-stopping bookkeeping.
    pub validation: EarlyStoppingState<S>,
    /// The engine state.
    pub state: S,
}

impl<S> Checkpoint<S> {
    /// The checkpoint of a run that has not started: step 0, no history.
    pub fn new(state: S) -> Self {
        Self {
            format: CHECKPOINT_FORMAT,
            step: 0,
            attempts: 0,
            consecutive_rejections: 0,
            rejections: Vec::new(),
            validation: EarlyStoppingState::default(),
            state,
        }
    }
}

impl<S: Serialize + DeserializeOwned> Checkpoint<S> {
    /// Serialise to JSON text.
    ///
    /// # Errors
    /// [`CheckpointError::Encode`] if the state cannot be serialised;
    /// [`CheckpointError::NotRestorable`] if it would not deserialise back (e.g. it holds NaN).
    pub fn to_json(&self) -> Result<String, CheckpointError> {
        let value =
            serde_json::to_value(self).map_err(|source| CheckpointError::Encode { source })?;
        // Decoding from the in-memory tree is exact, so this only catches lossy encodings
        // (non-finite floats become null), at the cost of one extra pass per checkpoint.
        Checkpoint::<S>::deserialize(&value)
            .map_err(|source| CheckpointError::NotRestorable { source })?;
        serde_json::to_string(&value).map_err(|source| CheckpointError::Encode { source })
    }

    /// Parse JSON text written by [`Checkpoint::to_json`]; floats are restored bit-exactly.
    ///
    /// # Errors
    /// [`CheckpointError::Syntax`] for malformed JSON, [`CheckpointError::Format`] for
    /// another layout version, [`CheckpointError::Decode`] if the content does not match.
    pub fn from_json(text: &str) -> Result<Self, CheckpointError> {
        let value: Value =
            serde_json::from_str(text).map_err(|source| CheckpointError::Syntax { source })?;
        if let Some(found) = value.get("format").and_then(Value::as_u64)
            && found != u64::from(CHECKPOINT_FORMAT)
        {
            return Err(CheckpointError::Format {
                found,
                expected: CHECKPOINT_FORMAT,
            });
        }
        serde_json::from_value(value).map_err(|source| CheckpointError::Decode { source })
    }

    /// Write to `path` atomically: a temporary file in the same directory is written,
    /// fsynced and renamed over `path`, so a crash leaves either the old or the new
    /// checkpoint, never a torn one.
    ///
    /// # Errors
    /// As [`Checkpoint::to_json`], or [`CheckpointError::Io`].
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), CheckpointError> {
        let text = self.to_json()?;
        write_atomic(path.as_ref(), text.as_bytes())
    }

    /// Read a checkpoint written by [`Checkpoint::save`].
    ///
    /// # Errors
    /// [`CheckpointError::Io`] if the file cannot be read, otherwise as
    /// [`Checkpoint::from_json`].
    pub fn load(path: impl AsRef<Path>) -> Result<Self, CheckpointError> {
        let path = path.as_ref();
        let text = fs::read_to_string(path).map_err(|source| CheckpointError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text)
    }
}

/// Distinguishes temporary files of concurrent saves within one process.
static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let io_err = |p: &Path| {
        let p = p.to_path_buf();
        move |source| CheckpointError::Io { path: p, source }
    };
    let name = path.file_name().ok_or_else(|| {
        io_err(path)(io::Error::new(
            io::ErrorKind::InvalidInput,
            "checkpoint path has no file name",
        ))
    })?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let tmp = dir.join(format!(
        ".{}.tmp.{}.{}",
        name.to_string_lossy(),
        std::process::id(),
        TMP_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let written = (|| {
        let mut file = File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()
    })();
    if let Err(source) = written {
        let _ = fs::remove_file(&tmp);
        return Err(io_err(&tmp)(source));
    }
    if let Err(source) = fs::rename(&tmp, path) {
        let _ = fs::remove_file(&tmp);
        return Err(io_err(path)(source));
    }
    // Persist the rename itself; not every platform can open a directory, and the data is
    // already safe in the file, so a failure here is not worth failing the run for.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn floats_roundtrip_bit_exactly() {
        // Without serde_json's `float_roundtrip` feature ~23% of random bit patterns (and
        // ~10% of uniform draws in [0, 1)) come back one ulp off (measured on 2e6 draws); with
        // it, none may.
        let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(9);
        let xs: Vec<f64> = (0..20_000)
            .map(|_| f64::from_bits(rng.next_u64()))
            .filter(|x| x.is_finite())
            .chain([
                0.0,
                -0.0,
                f64::MIN_POSITIVE,
                5e-324,
                f64::MAX,
                -f64::MAX,
                0.1,
            ])
            .collect();
        let ck = Checkpoint::new(xs.clone());
        let back: Checkpoint<Vec<f64>> = Checkpoint::from_json(&ck.to_json().unwrap()).unwrap();
        assert_eq!(back.state.len(), xs.len());
        for (a, b) in xs.iter().zip(&back.state) {
            assert_eq!(a.to_bits(), b.to_bits(), "{a:e} came back as {b:e}");
        }
    }

    #[test]
    fn malformed_text_is_a_syntax_error() {
        for bad in ["", "{\"format\":1,", "[1] 2", "{\"state\": 1e400}"] {
            let err = Checkpoint::<f64>::from_json(bad).unwrap_err();
            assert!(
                matches!(err, CheckpointError::Syntax { .. }),
                "{bad:?}: {err}"
            );
        }
    }

    #[test]
    fn refuses_to_write_an_unloadable_state() {
        let ck = Checkpoint::new(vec![1.0, f64::NAN]);
        assert!(matches!(
            ck.to_json(),
            Err(CheckpointError::NotRestorable { .. })
        ));
    }

    #[test]
    fn rejects_other_format_versions_and_wrong_types() {
        let mut ck = Checkpoint::new(3u32);
        ck.format = 99;
        let text = serde_json::to_string(&ck).unwrap();
        assert!(matches!(
            Checkpoint::<u32>::from_json(&text),
            Err(CheckpointError::Format { found: 99, .. })
        ));
        let text = Checkpoint::new("text".to_owned()).to_json().unwrap();
        assert!(matches!(
            Checkpoint::<u32>::from_json(&text),
            Err(CheckpointError::Decode { .. })
        ));
    }

    #[test]
    fn save_is_atomic_and_leaves_no_temporary_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.json");
        Checkpoint::new(vec![1.0, 2.0]).save(&path).unwrap();
        Checkpoint::new(vec![3.0]).save(&path).unwrap();
        let back: Checkpoint<Vec<f64>> = Checkpoint::load(&path).unwrap();
        assert_eq!(back.state, vec![3.0]);
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("run.json")]);
        let missing = Checkpoint::<u32>::load(dir.path().join("nope.json")).unwrap_err();
        assert!(matches!(missing, CheckpointError::Io { .. }), "{missing}");
    }
}
