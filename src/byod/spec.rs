//! The model specification file: JSON mapping one to one onto [`Model::builder`].
//!
//! ```json
//! {
//!   "latents":  { "dim": 2 },
//!   "features": { "transition": ["angle", "spin"], "objects": { "exactly": 1 } },
//!   "network":  { "kind": "mlp", "hidden": [16, 64], "activation": "relu",
//!                 "reinject_latents": true },
//!   "ensemble": 10,
//!   "outcome":  { "likelihood": "gaussian", "scale": "heteroscedastic", "min_scale": 0.1 },
//!   "normalise": true,
//!   "seed": 0
//! }
//! ```
//!
//! | field | builder call | default |
//! |---|---|---|
//! | `latents.dim`, `latents.prior.{mean,std}` | `.objects(Latents::per_object(dim).prior(…))` | prior N(0, I) |
//! | `features.transition` (names) | `Features::with_globals` | none |
//! | `features.object` (names) | `Features::per_object` | none |
//! | `features.objects.{exactly \| min, max}` | `Features::objects(ObjectCount)` | exactly 1 |
//! | `network.kind = "mlp"`: `hidden`, `activation`, `reinject_latents`, `forward_precision`, `gradient_precision` | `Mlp::new(hidden)…` | relu, false, f64, f64 |
//! | `network.kind = "graph"`: `width`, `rounds`, `relation`, `message_layers` or `message_widths`, `update_widths`, `readout_widths`, `activation` | `GraphNet::new(width)…` | 1 round, above_to_below, 3 message layers, relu |
//! | `ensemble` | `Ensemble::of(ensemble, net)` | required |
//! | `outcome.likelihood = "gaussian"`: `scale` = `"heteroscedastic"` (`min_scale`) or `"fixed"` (`sigma`) | `Gaussian::heteroscedastic().min_scale(…)` / `Gaussian::fixed(…)` | heteroscedastic, 0.1 |
//! | `outcome.likelihood = "bernoulli"` | `Bernoulli::logits()` | |
//! | `normalise` | z-scores fitted to the training data (`Normalisation::fit`) | true |
//! | `seed` | `.seed(seed)` (and the default training seed) | 0 |
//!
//! ```
//! use ofm::byod::Spec;
//! use ofm::dsl::network::Network;
//! use std::path::Path;
//!
//! let text = br#"{"latents": {"dim": 2}, "features": {"transition": ["angle", "spin"]},
//!     "network": {"kind": "mlp", "hidden": [16, 64], "reinject_latents": true},
//!     "ensemble": 10, "outcome": {"likelihood": "gaussian"}}"#;
//! let spec = Spec::from_bytes(text, Path::new("spec.json"))?;
//! let model = spec.build(Path::new("spec.json"))?;
//! assert_eq!(model.n_members(), 10);
//! assert_eq!(model.net().n_params(), (4 * 16 + 16) + (18 * 64 + 64) + (66 * 2 + 2));
//!
//! let typo = br#"{"latents": {"dim": 2}, "network": {"kind": "mlp", "hiden": [8]},
//!     "ensemble": 1, "outcome": {"likelihood": "bernoulli"}}"#;
//! let err = Spec::from_bytes(typo, Path::new("spec.json")).unwrap_err();
//! assert!(err.to_string().starts_with(
//!     "spec.json: field \"network.hiden\": unknown field `hiden`"), "{err}");
//! # Ok::<(), ofm::byod::ByodError>(())
//! ```
//!
//! Unknown fields are errors; so are options of another kind (e.g. `width` on an MLP).
//! Scales (`min_scale`, `sigma`) are in the network's units, i.e. of the z-scored outcome when
//! `normalise` is on.

use super::{ByodError, decode, parse_json, read_bytes, typed};
use ofm_dsl::model::{BuildError, Features, Latents, Model, Prior};
use ofm_dsl::network::Precision;
use ofm_dsl::network::activation::Activation;
use ofm_dsl::network::architecture::Architecture;
use ofm_dsl::network::ensemble::Ensemble;
use ofm_dsl::network::graph::{GraphNet, Relation};
use ofm_dsl::network::mlp::Mlp;
use ofm_dsl::network::{BindError, IoDims, Network, ObjectCount};
use ofm_dsl::outcome::{Bernoulli, Gaussian, Likelihood, Outcome, OutcomeError};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Largest latent dimension accepted.
pub const MAX_LATENT_DIM: usize = 1024;
/// Largest number of feature names of each kind.
pub const MAX_FEATURES: usize = 4096;
/// Largest ensemble.
pub const MAX_MEMBERS: usize = 1000;
/// Largest layer width.
pub const MAX_WIDTH: usize = 65_536;
/// Most layers in one chain (MLP hidden layers, message, update or readout layers) and most
/// message-passing rounds.
pub const MAX_LAYERS: usize = 64;
/// Largest fixed object count of an MLP.
pub const MAX_OBJECTS: usize = 1024;
/// Largest total number of network parameters over the ensemble (each an f64): bounds the
/// memory a specification can ask for.
pub const MAX_TOTAL_PARAMS: usize = 50_000_000;

/// Keys of a data line that cannot be feature names.
pub const RESERVED_NAMES: [&str; 3] = ["objects", "outcome", "id"];

/// A model specification (see the [module docs](self) for the mapping onto the builder).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// Latent dimension and prior.
    pub latents: LatentsSpec,
    /// Observed features and object count.
    #[serde(default)]
    pub features: FeaturesSpec,
    /// The network architecture.
    pub network: NetworkSpec,
    /// Ensemble members M.
    pub ensemble: usize,
    /// The outcome likelihood.
    pub outcome: OutcomeSpec,
    /// Z-score inputs (and a continuous outcome) with statistics of the training data.
    #[serde(default = "yes")]
    pub normalise: bool,
    /// Initialisation seed (also the default training seed).
    #[serde(default)]
    pub seed: u64,
}

fn yes() -> bool {
    true
}

/// `latents`: the per-object latent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatentsSpec {
    /// Dimension per object (0: a plain deep ensemble without latents).
    pub dim: usize,
    /// A diagonal Gaussian prior; absent means N(0, I).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior: Option<PriorSpec>,
}

/// `latents.prior`: N(mean, diag std²).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorSpec {
    /// Means, one per latent dimension.
    pub mean: Vec<f64>,
    /// Standard deviations (positive), one per latent dimension.
    pub std: Vec<f64>,
}

/// `features`: what the network observes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeaturesSpec {
    /// Names of the per-transition features (e.g. the action).
    #[serde(default)]
    pub transition: Vec<String>,
    /// Names of the per-object features.
    #[serde(default)]
    pub object: Vec<String>,
    /// How many objects a transition involves.
    #[serde(default)]
    pub objects: ObjectsSpec,
}

/// `features.objects`: `{"exactly": k}` or `{"min": a, "max": b}` (either bound optional:
/// min defaults to 1, max to unbounded). Absent: exactly 1.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectsSpec {
    /// A fixed count.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exactly: Option<usize>,
    /// The fewest objects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<usize>,
    /// The most objects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<usize>,
}

/// Which built-in network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NetworkKind {
    /// A multilayer perceptron over a fixed number of objects.
    Mlp,
    /// A message-passing network over any number of objects.
    Graph,
}

/// `network`: the architecture and its options (those of the other kind are errors).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkSpec {
    /// `"mlp"` or `"graph"`.
    pub kind: NetworkKind,
    /// MLP: hidden-layer widths (`[]` for a linear model). Required for an MLP.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hidden: Option<Vec<usize>>,
    /// MLP: concatenate the latents to the input of every layer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reinject_latents: Option<bool>,
    /// MLP: precision of forward-only passes, `f64` (default) or `f32` (about twice as fast).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub forward_precision: Option<Precision>,
    /// MLP: precision of passes with gradients (training, VI, MALA), `f64` (default, exact
    /// adjoint) or `f32` (about twice as fast; gradients are accumulated in `f64`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gradient_precision: Option<Precision>,
    /// Graph: the width of every layer. Required for a graph network.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<usize>,
    /// Graph: message-passing rounds (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rounds: Option<usize>,
    /// Graph: which ordered pairs exchange messages (default `above_to_below`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relation: Option<Relation>,
    /// Graph: number of message layers, each `width` wide (default 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message_layers: Option<usize>,
    /// Graph: explicit message-layer widths (instead of `message_layers`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message_widths: Option<Vec<usize>>,
    /// Graph: update-layer widths (default `[width]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub update_widths: Option<Vec<usize>>,
    /// Graph: readout hidden-layer widths (default `[width]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub readout_widths: Option<Vec<usize>>,
    /// Hidden-layer activation (default `relu`): identity, relu, tanh, softplus, sigmoid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub activation: Option<Activation>,
}

/// Which outcome likelihood.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LikelihoodKind {
    /// A real-valued outcome.
    Gaussian,
    /// A 0/1 outcome.
    Bernoulli,
}

/// How a Gaussian outcome's scale is modelled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleKind {
    /// σ = min_scale + e^s, s a second network output.
    Heteroscedastic,
    /// σ fixed.
    Fixed,
}

/// `outcome`: the likelihood and its options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutcomeSpec {
    /// `"gaussian"` or `"bernoulli"`.
    pub likelihood: LikelihoodKind,
    /// Gaussian: `"heteroscedastic"` (default) or `"fixed"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<ScaleKind>,
    /// Heteroscedastic Gaussian: floor on σ (default 0.1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_scale: Option<f64>,
    /// Fixed Gaussian: σ (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<f64>,
}

impl Spec {
    /// Reads and validates a specification file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ByodError> {
        let path = path.as_ref();
        Self::from_bytes(&read_bytes(path)?, path)
    }

    /// Parses and validates a specification; `origin` names it in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self, ByodError> {
        let text = decode(bytes, origin)?;
        let value = parse_json(text, origin)?;
        let spec: Spec = typed(&value, origin)?;
        spec.validate(origin)?;
        Ok(spec)
    }

    /// The specification as pretty JSON.
    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).expect("specs serialise")
    }

    /// How many objects a transition involves.
    pub fn object_count(&self, origin: &Path) -> Result<ObjectCount, ByodError> {
        let o = &self.features.objects;
        let field = |f: &str, reason: String| ByodError::field(origin, None, f, reason);
        match (o.exactly, o.min, o.max) {
            (Some(_), Some(_), _) | (Some(_), _, Some(_)) => Err(field(
                "features.objects",
                "give either \"exactly\" or \"min\"/\"max\", not both".into(),
            )),
            (Some(k), None, None) => Ok(ObjectCount::Exactly(k)),
            (None, None, None) => Ok(ObjectCount::Exactly(1)),
            (None, min, max) => {
                let min = min.unwrap_or(1);
                let max = max.unwrap_or(usize::MAX);
                if min == max {
                    Ok(ObjectCount::Exactly(min))
                } else {
                    Ok(ObjectCount::Between { min, max })
                }
            }
        }
    }

    /// The builder's network.
    pub fn architecture(&self, origin: &Path) -> Result<Architecture, ByodError> {
        let n = &self.network;
        let not_for = |name: &str, set: bool| -> Result<(), ByodError> {
            if set {
                Err(ByodError::field(
                    origin,
                    None,
                    format!("network.{name}"),
                    format!("not an option of {} network", kind_name(n.kind)),
                ))
            } else {
                Ok(())
            }
        };
        let activation = n.activation.unwrap_or(Activation::Relu);
        match n.kind {
            NetworkKind::Mlp => {
                not_for("width", n.width.is_some())?;
                not_for("rounds", n.rounds.is_some())?;
                not_for("relation", n.relation.is_some())?;
                not_for("message_layers", n.message_layers.is_some())?;
                not_for("message_widths", n.message_widths.is_some())?;
                not_for("update_widths", n.update_widths.is_some())?;
                not_for("readout_widths", n.readout_widths.is_some())?;
                let hidden = n.hidden.as_ref().ok_or_else(|| {
                    ByodError::field(
                        origin,
                        None,
                        "network.hidden",
                        "required for an mlp network (use [] for a single linear layer)",
                    )
                })?;
                check_widths(origin, "network.hidden", hidden)?;
                let mut mlp = Mlp::new(hidden.iter().copied())
                    .activation(activation)
                    .forward_precision(n.forward_precision.unwrap_or_default())
                    .gradient_precision(n.gradient_precision.unwrap_or_default());
                if n.reinject_latents.unwrap_or(false) {
                    mlp = mlp.reinject_latents();
                }
                Ok(mlp.into())
            }
            NetworkKind::Graph => {
                not_for("hidden", n.hidden.is_some())?;
                not_for("reinject_latents", n.reinject_latents.is_some())?;
                not_for("forward_precision", n.forward_precision.is_some())?;
                not_for("gradient_precision", n.gradient_precision.is_some())?;
                let width = n.width.ok_or_else(|| {
                    ByodError::field(
                        origin,
                        None,
                        "network.width",
                        "required for a graph network",
                    )
                })?;
                check_widths(origin, "network.width", &[width])?;
                let mut g = GraphNet::new(width).activation(activation);
                if let Some(r) = n.rounds {
                    if r > MAX_LAYERS {
                        return Err(ByodError::field(
                            origin,
                            None,
                            "network.rounds",
                            format!("{r} rounds; at most {MAX_LAYERS} are supported"),
                        ));
                    }
                    g = g.rounds(r);
                }
                if let Some(rel) = n.relation {
                    g = g.relation(rel);
                }
                match (n.message_layers, &n.message_widths) {
                    (Some(_), Some(_)) => {
                        return Err(ByodError::field(
                            origin,
                            None,
                            "network.message_widths",
                            "give either message_layers or message_widths, not both",
                        ));
                    }
                    (Some(l), None) => {
                        if l == 0 || l > MAX_LAYERS {
                            return Err(ByodError::field(
                                origin,
                                None,
                                "network.message_layers",
                                format!("{l} layers; between 1 and {MAX_LAYERS} are supported"),
                            ));
                        }
                        g = g.message_layers(l);
                    }
                    (None, Some(w)) => {
                        check_chain(origin, "network.message_widths", w)?;
                        g = g.message_widths(w.iter().copied());
                    }
                    (None, None) => {}
                }
                if let Some(w) = &n.update_widths {
                    check_chain(origin, "network.update_widths", w)?;
                    g = g.update_widths(w.iter().copied());
                }
                if let Some(w) = &n.readout_widths {
                    check_widths(origin, "network.readout_widths", w)?;
                    g = g.readout_widths(w.iter().copied());
                }
                Ok(g.into())
            }
        }
    }

    /// The builder's outcome head.
    pub fn likelihood(&self, origin: &Path) -> Result<Outcome, ByodError> {
        let o = &self.outcome;
        let not_for = |name: &str, set: bool, what: &str| -> Result<(), ByodError> {
            if set {
                Err(ByodError::field(
                    origin,
                    None,
                    format!("outcome.{name}"),
                    format!("not an option of {what}"),
                ))
            } else {
                Ok(())
            }
        };
        match o.likelihood {
            LikelihoodKind::Bernoulli => {
                not_for("scale", o.scale.is_some(), "a bernoulli outcome")?;
                not_for("min_scale", o.min_scale.is_some(), "a bernoulli outcome")?;
                not_for("sigma", o.sigma.is_some(), "a bernoulli outcome")?;
                Ok(Bernoulli::logits().into())
            }
            LikelihoodKind::Gaussian => match o.scale.unwrap_or(ScaleKind::Heteroscedastic) {
                ScaleKind::Heteroscedastic => {
                    not_for("sigma", o.sigma.is_some(), "a heteroscedastic gaussian")?;
                    let min = o.min_scale.unwrap_or(0.1);
                    Ok(Gaussian::heteroscedastic().min_scale(min).into())
                }
                ScaleKind::Fixed => {
                    not_for("min_scale", o.min_scale.is_some(), "a fixed-scale gaussian")?;
                    let sigma = o.sigma.ok_or_else(|| {
                        ByodError::field(
                            origin,
                            None,
                            "outcome.sigma",
                            "required for a fixed-scale gaussian",
                        )
                    })?;
                    Ok(Gaussian::fixed(sigma).into())
                }
            },
        }
    }

    /// Whether the outcome is 0/1.
    pub fn is_binary(&self) -> bool {
        self.outcome.likelihood == LikelihoodKind::Bernoulli
    }

    /// Checks the specification with the builder's own validation (on a one-member probe, so
    /// that a large ensemble is not allocated just to be checked), after the limits above.
    pub fn validate(&self, origin: &Path) -> Result<(), ByodError> {
        self.build_members(origin, self.seed, self.ensemble.min(1))
            .map(|_| ())
    }

    /// The model this specification declares (identity normalisation; weights initialised from
    /// `seed`). Every error names the field responsible.
    pub fn build(&self, origin: &Path) -> Result<Model, ByodError> {
        self.build_with_seed(origin, self.seed)
    }

    /// As [`Spec::build`] with another initialisation seed.
    pub fn build_with_seed(&self, origin: &Path, seed: u64) -> Result<Model, ByodError> {
        self.build_members(origin, seed, self.ensemble)
    }

    /// As [`Spec::build`] with another seed and ensemble size (a one-member probe checks a
    /// specification, or a model's structure, cheaply).
    pub(crate) fn build_members(
        &self,
        origin: &Path,
        seed: u64,
        members: usize,
    ) -> Result<Model, ByodError> {
        let (arch, outcome, features) = self.bound_architecture(origin)?;
        let prior = match &self.latents.prior {
            None => Prior::standard(),
            Some(p) => Prior::diagonal(p.mean.clone(), p.std.clone()),
        };
        Model::builder()
            .objects(Latents::per_object(self.latents.dim).prior(prior))
            .observed(features)
            .dynamics(Ensemble::of(members, arch))
            .outcome(outcome)
            .seed(seed)
            .build()
            .map_err(|e| build_error(origin, self, e))
    }

    /// The unbound architecture, outcome and features, after checking the limits, the data
    /// format's rules for names and the ensemble's parameter count (by binding a copy of the
    /// network). The builder checks the rest.
    fn bound_architecture(
        &self,
        origin: &Path,
    ) -> Result<(Architecture, Outcome, Features), ByodError> {
        let field = |f: &str, reason: String| ByodError::field(origin, None, f, reason);
        if self.latents.dim > MAX_LATENT_DIM {
            return Err(field(
                "latents.dim",
                format!(
                    "{}; at most {MAX_LATENT_DIM} is supported",
                    self.latents.dim
                ),
            ));
        }
        if self.ensemble > MAX_MEMBERS {
            return Err(field(
                "ensemble",
                format!(
                    "{} members; at most {MAX_MEMBERS} are supported",
                    self.ensemble
                ),
            ));
        }
        for (list, names) in [
            ("features.transition", &self.features.transition),
            ("features.object", &self.features.object),
        ] {
            if names.len() > MAX_FEATURES {
                return Err(field(
                    list,
                    format!("{} names; at most {MAX_FEATURES}", names.len()),
                ));
            }
            for (i, name) in names.iter().enumerate() {
                check_name(origin, &format!("{list}[{i}]"), name)?;
            }
        }
        let objects = self.object_count(origin)?;
        if let ObjectCount::Exactly(k) = objects
            && k > MAX_OBJECTS
        {
            return Err(field(
                "features.objects.exactly",
                format!("{k} objects; at most {MAX_OBJECTS} are supported"),
            ));
        }
        let arch = self.architecture(origin)?;
        let outcome = self.likelihood(origin)?;
        let features = Features {
            globals: self.features.transition.clone(),
            per_object: self.features.object.clone(),
            objects,
        };
        // Bind a copy to count parameters before the builder allocates M copies of them. A
        // binding error is left for the builder, whose error is mapped onto the field.
        let io = IoDims {
            globals: features.globals.len(),
            object_features: features.per_object.len(),
            latent: self.latents.dim,
            objects,
            outputs: outcome.n_outputs(),
        };
        let mut probe = arch.clone();
        match probe.bind(&io) {
            Ok(()) => {
                let total = probe.n_params().saturating_mul(self.ensemble);
                if total > MAX_TOTAL_PARAMS {
                    return Err(field(
                        "network",
                        format!(
                            "{} members × {} parameters = {total}; at most {MAX_TOTAL_PARAMS} are supported",
                            self.ensemble,
                            probe.n_params()
                        ),
                    ));
                }
            }
            Err(BindError::ObjectCount { .. })
                if self.network.kind == NetworkKind::Mlp
                    && matches!(objects, ObjectCount::Between { min, max } if min >= 1 && min <= max) =>
            {
                return Err(field(
                    "network.kind",
                    format!(
                        "an mlp network needs a fixed object count, the spec has {}; set \
                         features.objects.exactly or use a graph network",
                        count_name(objects)
                    ),
                ));
            }
            // Any other binding error is reported by the builder, after its own checks.
            Err(_) => {}
        }
        Ok((arch, outcome, features))
    }
}

fn kind_name(kind: NetworkKind) -> &'static str {
    match kind {
        NetworkKind::Mlp => "an mlp",
        NetworkKind::Graph => "a graph",
    }
}

/// An object count in words.
pub fn count_name(c: ObjectCount) -> String {
    match c {
        ObjectCount::Exactly(k) => format!("exactly {k}"),
        ObjectCount::Between {
            min,
            max: usize::MAX,
        } => format!("at least {min}"),
        ObjectCount::Between { min, max } => format!("between {min} and {max}"),
    }
}

fn check_widths(origin: &Path, field: &str, widths: &[usize]) -> Result<(), ByodError> {
    if widths.len() > MAX_LAYERS {
        return Err(ByodError::field(
            origin,
            None,
            field,
            format!(
                "{} layers; at most {MAX_LAYERS} are supported",
                widths.len()
            ),
        ));
    }
    for (i, &w) in widths.iter().enumerate() {
        let at = if widths.len() == 1 && !field.ends_with('s') && !field.ends_with("hidden") {
            field.to_owned()
        } else {
            format!("{field}[{i}]")
        };
        if w == 0 || w > MAX_WIDTH {
            return Err(ByodError::field(
                origin,
                None,
                at,
                format!("width {w}; widths must be between 1 and {MAX_WIDTH}"),
            ));
        }
    }
    Ok(())
}

fn check_chain(origin: &Path, field: &str, widths: &[usize]) -> Result<(), ByodError> {
    if widths.is_empty() {
        return Err(ByodError::field(
            origin,
            None,
            field,
            "needs at least one layer",
        ));
    }
    check_widths(origin, field, widths)
}

fn check_name(origin: &Path, field: &str, name: &str) -> Result<(), ByodError> {
    let reason = if name.trim().is_empty() {
        Some("feature names must not be empty".to_owned())
    } else if name.trim() != name {
        Some(format!("{name:?} has surrounding white space"))
    } else if RESERVED_NAMES.contains(&name) {
        Some(format!(
            "{name:?} is reserved by the data format ({:?})",
            RESERVED_NAMES
        ))
    } else if name
        .chars()
        .any(|c| c.is_control() || matches!(c, ',' | ';' | '"'))
    {
        Some(format!(
            "{name:?} contains a control character, ',', ';' or '\"' (which CSV files use)"
        ))
    } else {
        None
    };
    match reason {
        Some(r) => Err(ByodError::field(origin, None, field, r)),
        None => Ok(()),
    }
}

/// Names the field a builder error comes from.
fn build_error(origin: &Path, spec: &Spec, e: BuildError) -> ByodError {
    let field = match &e {
        BuildError::PriorDimension { .. } | BuildError::Prior(_) => "latents.prior".to_owned(),
        BuildError::Outcome(OutcomeError::BadParameter { name, .. }) => format!("outcome.{name}"),
        BuildError::Outcome(_) | BuildError::OutcomeWidth { .. } => "outcome".to_owned(),
        BuildError::Network(_) => "network".to_owned(),
        BuildError::EmptyEnsemble => "ensemble".to_owned(),
        BuildError::FeatureName { name } => {
            // A repeated name: point at its second occurrence.
            let all: Vec<(String, &String)> = spec
                .features
                .transition
                .iter()
                .enumerate()
                .map(|(i, n)| (format!("features.transition[{i}]"), n))
                .chain(
                    spec.features
                        .object
                        .iter()
                        .enumerate()
                        .map(|(i, n)| (format!("features.object[{i}]"), n)),
                )
                .collect();
            all.iter()
                .filter(|(_, n)| *n == name)
                .nth(1)
                .or_else(|| all.iter().find(|(_, n)| *n == name))
                .map(|(f, _)| f.clone())
                .unwrap_or_else(|| "features".to_owned())
        }
        BuildError::ObjectCount(_) => "features.objects".to_owned(),
        BuildError::Normalisation(_) => "normalise".to_owned(),
        BuildError::Missing(what) => (*what).to_owned(),
        BuildError::PosteriorDimension { .. } | BuildError::ParamCount { .. } => "model".to_owned(),
    };
    ByodError::Build {
        path: origin.to_owned(),
        field,
        source: e,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Spec, ByodError> {
        Spec::from_bytes(text.as_bytes(), Path::new("spec.json"))
    }

    fn field_of(e: &ByodError) -> String {
        match e {
            ByodError::Field { field, .. } | ByodError::Build { field, .. } => field.clone(),
            other => panic!("not a field error: {other}"),
        }
    }

    const THROWING: &str = r#"{
        "latents": {"dim": 2},
        "features": {"transition": ["angle", "spin"]},
        "network": {"kind": "mlp", "hidden": [16, 64], "reinject_latents": true},
        "ensemble": 3,
        "outcome": {"likelihood": "gaussian", "min_scale": 0.1}
    }"#;

    #[test]
    fn a_throwing_spec_builds_the_throwing_model() {
        let spec = parse(THROWING).unwrap();
        let model = spec.build(Path::new("spec.json")).unwrap();
        assert_eq!(model.n_members(), 3);
        assert_eq!(
            model.net().n_params(),
            4 * 16 + 16 + 18 * 64 + 64 + 66 * 2 + 2
        );
        // The round trip through JSON is the identity.
        let again = parse(&spec.to_json_pretty()).unwrap();
        assert_eq!(again, spec);
        let precisions = |net: &Architecture| match net {
            Architecture::Mlp(mlp) => (mlp.precision(), mlp.precision_of_gradients()),
            other => panic!("not an MLP: {other:?}"),
        };
        assert_eq!(precisions(model.net()), (Precision::F64, Precision::F64));
        let single = parse(&THROWING.replace(
            "\"reinject_latents\": true",
            "\"reinject_latents\": true, \"forward_precision\": \"f32\"",
        ))
        .unwrap();
        let model = single.build(Path::new("spec.json")).unwrap();
        assert_eq!(precisions(model.net()), (Precision::F32, Precision::F64));
        let both = parse(&THROWING.replace(
            "\"reinject_latents\": true",
            "\"reinject_latents\": true, \"gradient_precision\": \"f32\"",
        ))
        .unwrap();
        let model = both.build(Path::new("spec.json")).unwrap();
        assert_eq!(precisions(model.net()), (Precision::F64, Precision::F32));
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (
                THROWING.replace("\"hidden\": [16, 64]", "\"hidden\": [16, 0]"),
                "network.hidden[1]",
            ),
            (THROWING.replace("\"hidden\"", "\"hiden\""), "network.hiden"),
            (
                THROWING.replace("\"min_scale\": 0.1", "\"min_scale\": -1"),
                "outcome.min_scale",
            ),
            (
                THROWING.replace("\"min_scale\": 0.1", "\"sigma\": 1"),
                "outcome.sigma",
            ),
            (
                THROWING.replace("\"ensemble\": 3", "\"ensemble\": 0"),
                "ensemble",
            ),
            (
                THROWING.replace("\"spin\"]", "\"angle\"]"),
                "features.transition[1]",
            ),
            (
                THROWING.replace("\"spin\"]", "\"outcome\"]"),
                "features.transition[1]",
            ),
            (
                THROWING.replace(
                    "{\"dim\": 2}",
                    "{\"dim\": 2, \"prior\": {\"mean\": [0, 0], \"std\": [1, -1]}}",
                ),
                "latents.prior",
            ),
            (
                THROWING.replace(
                    "{\"dim\": 2}",
                    "{\"dim\": 2, \"prior\": {\"mean\": [0], \"std\": [1]}}",
                ),
                "latents.prior",
            ),
            (
                THROWING.replace("\"reinject_latents\": true", "\"width\": 8"),
                "network.width",
            ),
            (
                THROWING.replace(
                    "[\"angle\", \"spin\"]}",
                    "[\"angle\", \"spin\"], \"objects\": {\"min\": 2, \"max\": 5}}",
                ),
                "network.kind",
            ),
            (
                THROWING.replace("\"hidden\": [16, 64]", "\"hidden\": [60000, 60000]"),
                "network",
            ),
            (THROWING.replace("\"dim\": 2", "\"dim\": -2"), "latents.dim"),
            (
                THROWING.replace(
                    "\"reinject_latents\": true",
                    "\"forward_precision\": \"f16\"",
                ),
                "network.forward_precision",
            ),
        ];
        for (text, field) in cases {
            let e = parse(&text).unwrap_err();
            assert_eq!(field_of(&e), field, "{e}");
            assert!(e.to_string().starts_with("spec.json: field"), "{e}");
        }
    }

    #[test]
    fn a_graph_spec_maps_every_option() {
        let text = r#"{
            "latents": {"dim": 3},
            "features": {"object": ["dx", "dy", "dz", "x", "y", "z"],
                         "objects": {"min": 2, "max": 5}},
            "network": {"kind": "graph", "width": 8, "rounds": 2, "relation": "all_pairs",
                        "message_layers": 2, "update_widths": [8], "readout_widths": [4],
                        "activation": "tanh"},
            "ensemble": 2,
            "outcome": {"likelihood": "bernoulli"},
            "normalise": false,
            "seed": 7
        }"#;
        let spec = parse(text).unwrap();
        let model = spec.build(Path::new("s")).unwrap();
        let expected = GraphNet::new(8)
            .rounds(2)
            .relation(Relation::AllPairs)
            .message_layers(2)
            .update_widths([8])
            .readout_widths([4])
            .activation(Activation::Tanh);
        let mut expected: Architecture = expected.into();
        expected.bind(&model.io()).unwrap();
        assert_eq!(model.net(), &expected);
        assert_eq!(model.seed(), 7);
        assert_eq!(model.io().objects, ObjectCount::Between { min: 2, max: 5 });
        let e = parse(&text.replace(
            "\"message_layers\": 2",
            "\"message_layers\": 2, \"message_widths\": [3]",
        ))
        .unwrap_err();
        assert_eq!(field_of(&e), "network.message_widths");
        let e = parse(&text.replace(
            "\"likelihood\": \"bernoulli\"",
            "\"likelihood\": \"bernoulli\", \"sigma\": 1",
        ))
        .unwrap_err();
        assert_eq!(field_of(&e), "outcome.sigma");
    }
}
