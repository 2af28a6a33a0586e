//! The files the commands write: the trained-model file and the posterior file of an adapted
//! object. Both are JSON with a format tag and a version, written atomically (temporary file,
//! then rename), and fully validated on load.
//!
//! **Model file** (`ofm train --out`):
//!
//! ```text
//! {
//!   "format": "ofm-byod-model", "version": 1,
//!   "spec": { …the specification… },
//!   "objects": ["ball-0", "ball-1", …],      // id of training object k at index k
//!   "training": { …the summary train printed… },
//!   "model": { "format": "ofm-model", "version": 1, "model": { …weights, normalisation,
//!              per-object posteriors… } }
//! }
//! ```
//!
//! On load the model is checked against its own specification (architecture, features,
//! latents, outcome, ensemble size, normalisation) and the id table against the model's
//! posteriors, so a model file edited or assembled from another specification is an error.
//!
//! **Posterior file** (`ofm adapt --out`): the new object's id, the adaptation method, the
//! posterior — a diagonal Gaussian `{"mean", "std"}` (VI) or weighted particles
//! `{"points": [[…], …], "weights": […]}` (SMC) — a summary, and the fingerprint of the model
//! it was inferred with (FNV-1a of the model's canonical JSON), so that a posterior is never
//! used with another model.

use super::data::IdMap;
use super::json::StrictValue;
use super::spec::Spec;
use super::{ByodError, decode, parse_json, read_bytes, typed};
use ofm_dsl::distributions::DiagNormal;
use ofm_dsl::model::{Model, ModelFileError, Normalisation};
use ofm_dsl::network::architecture::Architecture;
use ofm_inference::predictive::WeightedLatents;
use serde::{Deserialize, Serialize};
use std::path::Path;

const MODEL_FORMAT: &str = "ofm-byod-model";
const POSTERIOR_FORMAT: &str = "ofm-posterior";
const VERSION: u32 = 1;

/// A trained model with its specification and the table of training-object ids.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainedModel {
    /// The specification it was trained from.
    pub spec: Spec,
    /// Object ids; training object `k` (the model's posterior `k`) has id `objects[k]`.
    pub objects: Vec<String>,
    /// The trained model.
    pub model: Model,
    /// The training summary (as printed by `train`), if any.
    pub training: Option<serde_json::Value>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelIn {
    #[allow(dead_code)]
    format: String,
    #[allow(dead_code)]
    version: u32,
    spec: Spec,
    objects: Vec<String>,
    #[serde(default)]
    training: Option<serde_json::Value>,
    model: serde_json::Value,
}

/// Checks the `format` and `version` fields first, so that a file of another kind is named as
/// such rather than as a list of unknown fields.
fn check_header(value: &StrictValue, path: &Path, format: &str) -> Result<(), ByodError> {
    let StrictValue::Object(entries) = value else {
        return Err(ByodError::field(
            path,
            None,
            "(document)",
            format!("expected a JSON object, found {}", value.kind()),
        ));
    };
    let get = |k: &str| entries.iter().find(|(key, _)| key == k).map(|(_, v)| v);
    match get("format") {
        Some(StrictValue::String(f)) if f == format => {}
        Some(StrictValue::String(f)) => {
            return Err(ByodError::Mismatch {
                path: path.to_owned(),
                field: "format".into(),
                expected: format!("{format:?}"),
                found: format!("{f:?}"),
            });
        }
        _ => {
            return Err(ByodError::field(
                path,
                None,
                "format",
                format!("missing or not a string (expected {format:?})"),
            ));
        }
    }
    match get("version") {
        Some(StrictValue::Number(n)) if n.as_u64() == Some(u64::from(VERSION)) => Ok(()),
        Some(v) => Err(ByodError::Mismatch {
            path: path.to_owned(),
            field: "version".into(),
            expected: VERSION.to_string(),
            found: match v {
                StrictValue::Number(n) => n.to_string(),
                other => other.kind().to_owned(),
            },
        }),
        None => Err(ByodError::field(path, None, "version", "missing")),
    }
}

/// Re-roots the field of a specification error under `prefix` (the spec inside a model file).
fn under(prefix: &str, e: ByodError) -> ByodError {
    match e {
        ByodError::Field {
            path,
            line,
            field,
            reason,
        } => ByodError::Field {
            path,
            line,
            field: format!("{prefix}.{field}"),
            reason,
        },
        ByodError::Build {
            path,
            field,
            source,
        } => ByodError::Build {
            path,
            field: format!("{prefix}.{field}"),
            source,
        },
        other => other,
    }
}

/// Checks an object id the way data files do.
pub(crate) fn check_object_id(path: &Path, field: &str, id: &str) -> Result<(), ByodError> {
    if id.is_empty() || id.trim() != id || id.chars().any(|c| c.is_control() || c == ';') {
        return Err(ByodError::field(
            path,
            None,
            field,
            format!(
                "{id:?} is not a valid object id (non-empty, no surrounding white space, \
                 control characters or ';')"
            ),
        ));
    }
    Ok(())
}

/// FNV-1a (64-bit) of `bytes` as 16 hex digits: stable across platforms and Rust versions.
pub fn fingerprint(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

impl TrainedModel {
    /// The fingerprint of the model (weights, normalisation, posteriors, architecture).
    pub fn fingerprint(&self) -> String {
        fingerprint(self.model.to_json().as_bytes())
    }

    /// The index of a training object's id.
    pub fn index_of(&self, id: &str) -> Option<usize> {
        self.objects.iter().position(|o| o == id)
    }

    /// The id map of the training objects.
    pub fn ids(&self) -> IdMap {
        IdMap::training(&self.objects)
    }

    /// The file's JSON: a readable header and specification, the model compact.
    pub fn to_json(&self) -> String {
        fn s<T: Serialize + ?Sized>(v: &T) -> String {
            serde_json::to_string(v).expect("plain data serialises")
        }
        format!(
            "{{\n  \"format\": {},\n  \"version\": {VERSION},\n  \"spec\": {},\n  \"objects\": {},\n  \"training\": {},\n  \"model\": {}\n}}\n",
            s(MODEL_FORMAT),
            self.spec.to_json_pretty().replace('\n', "\n  "),
            s(&self.objects),
            s(&self.training),
            self.model.to_json()
        )
    }

    /// Writes the file atomically.
    pub fn save(&self, path: &Path) -> Result<(), ByodError> {
        ofm_dsl::io::write_atomic(path, self.to_json().as_bytes())
            .map_err(|e| ByodError::io(path, e))
    }

    /// Reads and validates a model file.
    pub fn load(path: &Path) -> Result<Self, ByodError> {
        Self::from_bytes(&read_bytes(path)?, path)
    }

    /// Parses and validates a model file; `origin` names it in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self, ByodError> {
        let value = parse_json(decode(bytes, origin)?, origin)?;
        check_header(&value, origin, MODEL_FORMAT)?;
        let raw: ModelIn = typed(&value, origin)?;
        raw.spec.validate(origin).map_err(|e| under("spec", e))?;
        // The architecture is compared with the specification's before the model is
        // validated: validation sizes the network, which must not be attempted for dimensions
        // the specification's limits have not vetted.
        let declared = raw
            .spec
            .build_members(origin, raw.spec.seed, 1)
            .map_err(|e| under("spec", e))?;
        let net: Architecture = raw
            .model
            .get("model")
            .and_then(|m| m.get("ensemble"))
            .and_then(|e| e.get("net"))
            .ok_or_else(|| ByodError::field(origin, None, "model.model.ensemble.net", "missing"))
            .and_then(|v| {
                serde_json::from_value(v.clone()).map_err(|e| {
                    ByodError::field(origin, None, "model.model.ensemble.net", e.to_string())
                })
            })?;
        if &net != declared.net() {
            return Err(ByodError::Mismatch {
                path: origin.to_owned(),
                field: "model.ensemble.net".into(),
                expected: format!("{:?} (from the file's spec)", declared.net()),
                found: format!("{net:?}"),
            });
        }
        let model = Model::from_json(&raw.model.to_string()).map_err(|e| {
            let reason = match e {
                ModelFileError::Parse { message, .. } => format!("not a valid model: {message}"),
                ModelFileError::Format {
                    format, version, ..
                } => format!("model format {format:?} version {version} is not supported"),
                ModelFileError::Invalid { source, .. } => {
                    format!("inconsistent model: {source}")
                }
                ModelFileError::Io { source, .. } => source.to_string(),
            };
            ByodError::field(origin, None, "model", reason)
        })?;
        let tm = TrainedModel {
            spec: raw.spec,
            objects: raw.objects,
            model,
            training: raw.training,
        };
        tm.check_consistency(origin, &declared)?;
        Ok(tm)
    }

    /// The model must be the one its specification declares, and the id table must have one
    /// distinct id per posterior.
    fn check_consistency(&self, origin: &Path, declared: &Model) -> Result<(), ByodError> {
        let m = &self.model;
        let mismatch = |field: &str, expected: String, found: String| ByodError::Mismatch {
            path: origin.to_owned(),
            field: field.to_owned(),
            expected: format!("{expected} (from the file's spec)"),
            found,
        };
        if m.latent_dim() != declared.latent_dim() {
            return Err(mismatch(
                "model.latent_dim",
                declared.latent_dim().to_string(),
                m.latent_dim().to_string(),
            ));
        }
        if m.prior() != declared.prior() {
            return Err(mismatch(
                "model.prior",
                format!("{:?}", declared.prior()),
                format!("{:?}", m.prior()),
            ));
        }
        if m.features() != declared.features() {
            return Err(mismatch(
                "model.features",
                format!("{:?}", declared.features()),
                format!("{:?}", m.features()),
            ));
        }
        if m.outcome() != declared.outcome() {
            return Err(mismatch(
                "model.outcome",
                format!("{:?}", declared.outcome()),
                format!("{:?}", m.outcome()),
            ));
        }
        if m.net() != declared.net() {
            return Err(mismatch(
                "model.ensemble.net",
                format!("{:?}", declared.net()),
                format!("{:?}", m.net()),
            ));
        }
        if m.n_members() != self.spec.ensemble {
            return Err(mismatch(
                "model.ensemble.members",
                format!("{} members", self.spec.ensemble),
                format!("{} members", m.n_members()),
            ));
        }
        if !self.spec.normalise {
            let io = m.io();
            let identity = Normalisation::identity(io.globals, io.object_features);
            if m.normalisation() != &identity {
                return Err(mismatch(
                    "model.normalisation",
                    "the identity (the spec has \"normalise\": false)".into(),
                    "fitted statistics".into(),
                ));
            }
        }
        if self.objects.len() != m.posteriors().len() {
            return Err(ByodError::Mismatch {
                path: origin.to_owned(),
                field: "objects".into(),
                expected: format!(
                    "{} ids, one per posterior of the model",
                    m.posteriors().len()
                ),
                found: format!("{} ids", self.objects.len()),
            });
        }
        let mut seen = std::collections::HashSet::new();
        for (i, id) in self.objects.iter().enumerate() {
            let field = format!("objects[{i}]");
            check_object_id(origin, &field, id)?;
            if !seen.insert(id.as_str()) {
                return Err(ByodError::field(
                    origin,
                    None,
                    field,
                    format!("id {id:?} appears twice"),
                ));
            }
        }
        Ok(())
    }
}

/// How an object's latent was inferred.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum AdaptMethod {
    /// Variational inference: a diagonal Gaussian q(z).
    Vi,
    /// Sequential Monte Carlo: weighted particles.
    Smc,
}

/// An adapted object's latent posterior.
#[derive(Clone, Debug, PartialEq)]
pub enum Posterior {
    /// q(z) = N(mean, diag std²) (VI).
    Gaussian(DiagNormal),
    /// Weighted particles (SMC), weights normalised.
    Particles(WeightedLatents),
}

impl Posterior {
    /// The latent dimension.
    pub fn dim(&self) -> usize {
        match self {
            Posterior::Gaussian(q) => q.dim(),
            Posterior::Particles(p) => p.dim,
        }
    }
    /// The method that produces this kind of posterior.
    pub fn method(&self) -> AdaptMethod {
        match self {
            Posterior::Gaussian(_) => AdaptMethod::Vi,
            Posterior::Particles(_) => AdaptMethod::Smc,
        }
    }
}

/// A posterior file: the new object's posterior, tied to the model it was inferred with.
#[derive(Clone, Debug, PartialEq)]
pub struct PosteriorFile {
    /// [`TrainedModel::fingerprint`] of the model.
    pub model_fingerprint: String,
    /// The new object's id.
    pub object: String,
    /// Transitions it was inferred from.
    pub transitions: usize,
    /// The posterior.
    pub posterior: Posterior,
    /// A summary (mean, s.d., and for SMC the ESS and log-evidence).
    pub summary: serde_json::Value,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PosteriorBody {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    mean: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    std: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    points: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    weights: Option<Vec<f64>>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PosteriorDoc {
    format: String,
    version: u32,
    model_fingerprint: String,
    object: String,
    latent_dim: usize,
    method: AdaptMethod,
    transitions: usize,
    posterior: PosteriorBody,
    #[serde(default)]
    summary: serde_json::Value,
}

impl PosteriorFile {
    /// The file's JSON.
    pub fn to_json(&self) -> String {
        let body = match &self.posterior {
            Posterior::Gaussian(q) => PosteriorBody {
                mean: Some(q.mean().to_vec()),
                std: Some(q.std().to_vec()),
                points: None,
                weights: None,
            },
            Posterior::Particles(p) => PosteriorBody {
                mean: None,
                std: None,
                points: Some(
                    (0..p.len())
                        .map(|i| p.points[i * p.dim..(i + 1) * p.dim].to_vec())
                        .collect(),
                ),
                weights: Some(p.weights.clone()),
            },
        };
        let doc = PosteriorDoc {
            format: POSTERIOR_FORMAT.into(),
            version: VERSION,
            model_fingerprint: self.model_fingerprint.clone(),
            object: self.object.clone(),
            latent_dim: self.posterior.dim(),
            method: self.posterior.method(),
            transitions: self.transitions,
            posterior: body,
            summary: self.summary.clone(),
        };
        let mut s = serde_json::to_string(&doc).expect("posteriors serialise");
        s.push('\n');
        s
    }

    /// Writes the file atomically.
    pub fn save(&self, path: &Path) -> Result<(), ByodError> {
        ofm_dsl::io::write_atomic(path, self.to_json().as_bytes())
            .map_err(|e| ByodError::io(path, e))
    }

    /// Reads and validates a posterior file (on its own; see [`PosteriorFile::check_model`]).
    pub fn load(path: &Path) -> Result<Self, ByodError> {
        Self::from_bytes(&read_bytes(path)?, path)
    }

    /// Parses and validates a posterior file; `origin` names it in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self, ByodError> {
        let value = parse_json(decode(bytes, origin)?, origin)?;
        check_header(&value, origin, POSTERIOR_FORMAT)?;
        let doc: PosteriorDoc = typed(&value, origin)?;
        check_object_id(origin, "object", &doc.object)?;
        let field = |f: &str, r: String| ByodError::field(origin, None, f, r);
        let forbid = |f: &str, set: bool| -> Result<(), ByodError> {
            if set {
                Err(field(
                    &format!("posterior.{f}"),
                    format!("not part of a {:?} posterior", doc.method),
                ))
            } else {
                Ok(())
            }
        };
        let b = doc.posterior;
        let d = doc.latent_dim;
        let posterior = match doc.method {
            AdaptMethod::Vi => {
                forbid("points", b.points.is_some())?;
                forbid("weights", b.weights.is_some())?;
                let mean = b
                    .mean
                    .ok_or_else(|| field("posterior.mean", "missing".into()))?;
                let std = b
                    .std
                    .ok_or_else(|| field("posterior.std", "missing".into()))?;
                for (name, v) in [("mean", &mean), ("std", &std)] {
                    if v.len() != d {
                        return Err(field(
                            &format!("posterior.{name}"),
                            format!("{} values, latent_dim is {d}", v.len()),
                        ));
                    }
                }
                let q =
                    DiagNormal::new(mean, std).map_err(|e| field("posterior", e.to_string()))?;
                Posterior::Gaussian(q)
            }
            AdaptMethod::Smc => {
                forbid("mean", b.mean.is_some())?;
                forbid("std", b.std.is_some())?;
                let points = b
                    .points
                    .ok_or_else(|| field("posterior.points", "missing".into()))?;
                let weights = b
                    .weights
                    .ok_or_else(|| field("posterior.weights", "missing".into()))?;
                if points.is_empty() {
                    return Err(field("posterior.points", "no particles".into()));
                }
                if weights.len() != points.len() {
                    return Err(field(
                        "posterior.weights",
                        format!("{} weights for {} points", weights.len(), points.len()),
                    ));
                }
                // Lengths first: `latent_dim` is not trusted to size anything.
                for (i, p) in points.iter().enumerate() {
                    if p.len() != d {
                        return Err(field(
                            &format!("posterior.points[{i}]"),
                            format!("{} values, latent_dim is {d}", p.len()),
                        ));
                    }
                }
                let flat: Vec<f64> = points.concat();
                if let Some((i, w)) = weights
                    .iter()
                    .enumerate()
                    .find(|(_, w)| !(w.is_finite() && **w >= 0.0))
                {
                    return Err(field(
                        &format!("posterior.weights[{i}]"),
                        format!("{w}; weights must be finite and non-negative"),
                    ));
                }
                let total: f64 = weights.iter().sum();
                if !(total > 0.0 && total.is_finite()) {
                    return Err(field(
                        "posterior.weights",
                        format!("the weights sum to {total}"),
                    ));
                }
                Posterior::Particles(WeightedLatents {
                    dim: d,
                    points: flat,
                    weights: weights.iter().map(|w| w / total).collect(),
                })
            }
        };
        Ok(PosteriorFile {
            model_fingerprint: doc.model_fingerprint,
            object: doc.object,
            transitions: doc.transitions,
            posterior,
            summary: doc.summary,
        })
    }

    /// Errors unless this posterior was inferred with `model` (same fingerprint, its latent
    /// dimension, an object that is not a training object).
    pub fn check_model(&self, model: &TrainedModel, origin: &Path) -> Result<(), ByodError> {
        let fp = model.fingerprint();
        if self.model_fingerprint != fp {
            return Err(ByodError::Mismatch {
                path: origin.to_owned(),
                field: "model_fingerprint".into(),
                expected: format!("{fp} (the model given)"),
                found: format!(
                    "{}: the posterior was inferred with another model",
                    self.model_fingerprint
                ),
            });
        }
        if self.posterior.dim() != model.model.latent_dim() {
            return Err(ByodError::Mismatch {
                path: origin.to_owned(),
                field: "latent_dim".into(),
                expected: model.model.latent_dim().to_string(),
                found: self.posterior.dim().to_string(),
            });
        }
        if model.index_of(&self.object).is_some() {
            return Err(ByodError::field(
                origin,
                None,
                "object",
                format!(
                    "{:?} is a training object of the model, not a new one",
                    self.object
                ),
            ));
        }
        Ok(())
    }
}
