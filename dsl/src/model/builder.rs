use super::{Model, Normalisation};
use crate::distributions::{DiagNormal, DistributionError};
use crate::network::ensemble::Ensemble;
use crate::network::{BindError, IoDims, Network, ObjectCount};
use crate::outcome::{Likelihood, OutcomeError};
use serde::{Deserialize, Serialize};
use std::marker::PhantomData;

/// Why a model declaration is invalid. Each kind of mismatch has its own variant.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BuildError {
    /// A required part was not declared.
    #[error("the model has no {0}: call .{0}(…) on the builder")]
    Missing(&'static str),
    /// The prior's dimension differs from the latent dimension.
    #[error("the prior has dimension {prior}, the latents {latent}")]
    PriorDimension {
        /// Prior dimension.
        prior: usize,
        /// Latent dimension.
        latent: usize,
    },
    /// The prior's parameters are invalid.
    #[error("invalid prior: {0}")]
    Prior(#[from] DistributionError),
    /// The network produces a different number of outputs than the likelihood reads.
    #[error(
        "the outcome likelihood reads {likelihood_needs} network outputs, the network gives {network_gives}"
    )]
    OutcomeWidth {
        /// Outputs the likelihood needs.
        likelihood_needs: usize,
        /// Outputs the network produces.
        network_gives: usize,
    },
    /// The network's inputs disagree with the features or latents.
    #[error("network does not fit the model: {0}")]
    Network(BindError),
    /// The outcome head's parameters are invalid.
    #[error("invalid outcome head: {0}")]
    Outcome(#[from] OutcomeError),
    /// Zero ensemble members.
    #[error("an ensemble needs at least one member")]
    EmptyEnsemble,
    /// A feature name is empty or repeated.
    #[error("feature name {name:?} is empty or repeated")]
    FeatureName {
        /// The name.
        name: String,
    },
    /// Inadmissible object counts (e.g. min > max, or no objects while latents are declared).
    #[error("invalid object count {0:?}")]
    ObjectCount(ObjectCount),
    /// A posterior's dimension differs from the latent dimension.
    #[error("posterior of object {object} has dimension {found}, expected {expected}")]
    PosteriorDimension {
        /// Object id.
        object: usize,
        /// Found.
        found: usize,
        /// Expected.
        expected: usize,
    },
    /// A member's parameter vector has the wrong length.
    #[error("member {member} has {found} parameters, the architecture has {expected}")]
    ParamCount {
        /// Member index.
        member: usize,
        /// Found.
        found: usize,
        /// Expected.
        expected: usize,
    },
    /// A normalisation whose widths or values do not fit.
    #[error("invalid normalisation: {0}")]
    Normalisation(String),
}

/// A latent prior: standard normal of the latent dimension, or a given diagonal Gaussian.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Prior {
    /// N(0, I).
    Standard,
    /// N(mean, diag std²).
    Diagonal {
        /// Means.
        mean: Vec<f64>,
        /// Standard deviations.
        std: Vec<f64>,
    },
}

impl Prior {
    /// N(0, I) in the latent dimension.
    pub fn standard() -> Self {
        Prior::Standard
    }
    /// N(mean, diag std²); validated at build.
    pub fn diagonal(mean: Vec<f64>, std: Vec<f64>) -> Self {
        Prior::Diagonal { mean, std }
    }
    fn resolve(&self, dim: usize) -> Result<DiagNormal, BuildError> {
        match self {
            Prior::Standard => Ok(DiagNormal::standard(dim)),
            Prior::Diagonal { mean, std } => {
                let d = DiagNormal::new(mean.clone(), std.clone())?;
                if d.dim() != dim {
                    return Err(BuildError::PriorDimension {
                        prior: d.dim(),
                        latent: dim,
                    });
                }
                Ok(d)
            }
        }
    }
}

/// One latent vector per object, with its prior. Default prior: N(0, I).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[must_use]
pub struct Latents {
    /// Dimension per object.
    pub dim: usize,
    /// The prior.
    pub prior: Prior,
}

impl Latents {
    /// z⁽ᵏ⁾ ∈ R^dim for every object, prior N(0, I).
    pub fn per_object(dim: usize) -> Self {
        Latents {
            dim,
            prior: Prior::Standard,
        }
    }
    /// No latents: a plain deep ensemble (the paper's no-latent baseline).
    pub fn none() -> Self {
        Latents::per_object(0)
    }
    /// Sets the prior.
    pub fn prior(self, prior: Prior) -> Self {
        Latents { prior, ..self }
    }
}

/// What the network observes: named per-transition features (e.g. the action) and named
/// per-object features, and how many objects a transition involves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[must_use]
pub struct Features {
    /// Per-transition feature names.
    pub globals: Vec<String>,
    /// Per-object feature names.
    pub per_object: Vec<String>,
    /// Objects per transition. Default: exactly 1 for [`Features::new`], 1 or more for
    /// [`Features::per_object`].
    pub objects: ObjectCount,
}

impl Features {
    /// Per-transition features only; each transition involves exactly one object.
    pub fn new(globals: &[&str]) -> Self {
        Features {
            globals: globals.iter().map(|s| s.to_string()).collect(),
            per_object: Vec::new(),
            objects: ObjectCount::Exactly(1),
        }
    }
    /// Per-object features only; a transition involves one or more objects.
    pub fn per_object(names: &[&str]) -> Self {
        Features {
            globals: Vec::new(),
            per_object: names.iter().map(|s| s.to_string()).collect(),
            objects: ObjectCount::Between {
                min: 1,
                max: usize::MAX,
            },
        }
    }
    /// Adds per-transition features.
    pub fn with_globals(mut self, globals: &[&str]) -> Self {
        self.globals = globals.iter().map(|s| s.to_string()).collect();
        self
    }
    /// Sets how many objects a transition involves.
    pub fn objects(self, objects: ObjectCount) -> Self {
        Features { objects, ..self }
    }
}

/// An ensemble of `members` networks of one architecture, before binding to the model.
#[derive(Clone, Debug, PartialEq)]
#[must_use]
pub struct DynamicsSpec<N> {
    /// Members M.
    pub members: usize,
    /// The architecture.
    pub net: N,
}

impl<N: Network> Ensemble<N> {
    /// Declares an ensemble of `members` independently initialised copies of `net`.
    pub fn of(members: usize, net: N) -> DynamicsSpec<N> {
        DynamicsSpec { members, net }
    }
}

/// Declares a [`Model`]. Required: latents, observed features, dynamics, outcome.
/// Defaults: initialisation seed 0, identity normalisation (training fits z-scores).
#[derive(Clone, Debug)]
#[must_use]
pub struct ModelBuilder<N, L> {
    latents: Option<Latents>,
    features: Option<Features>,
    dynamics: Option<DynamicsSpec<N>>,
    outcome: Option<L>,
    normalisation: Option<Normalisation>,
    seed: u64,
    _marker: PhantomData<(N, L)>,
}

impl<N: Network, L: Likelihood> Default for ModelBuilder<N, L> {
    fn default() -> Self {
        Self::new()
    }
}

impl<N: Network, L: Likelihood> ModelBuilder<N, L> {
    /// An empty declaration.
    pub fn new() -> Self {
        ModelBuilder {
            latents: None,
            features: None,
            dynamics: None,
            outcome: None,
            normalisation: None,
            seed: 0,
            _marker: PhantomData,
        }
    }
    /// Per-object latents and their prior.
    pub fn objects(self, latents: Latents) -> Self {
        ModelBuilder {
            latents: Some(latents),
            ..self
        }
    }
    /// What the network observes.
    pub fn observed(self, features: Features) -> Self {
        ModelBuilder {
            features: Some(features),
            ..self
        }
    }
    /// The dynamics ensemble (any network type).
    pub fn dynamics<M: Network>(self, dynamics: DynamicsSpec<M>) -> ModelBuilder<M, L> {
        ModelBuilder {
            latents: self.latents,
            features: self.features,
            dynamics: Some(dynamics),
            outcome: self.outcome,
            normalisation: self.normalisation,
            seed: self.seed,
            _marker: PhantomData,
        }
    }
    /// The outcome likelihood (any likelihood type).
    pub fn outcome<M: Likelihood>(self, outcome: M) -> ModelBuilder<N, M> {
        ModelBuilder {
            latents: self.latents,
            features: self.features,
            dynamics: self.dynamics,
            outcome: Some(outcome),
            normalisation: self.normalisation,
            seed: self.seed,
            _marker: PhantomData,
        }
    }
    /// A fixed normalisation (default: identity until training fits one).
    pub fn normalisation(self, normalisation: Normalisation) -> Self {
        ModelBuilder {
            normalisation: Some(normalisation),
            ..self
        }
    }
    /// Seed for the members' initialisation streams (default 0).
    pub fn seed(self, seed: u64) -> Self {
        ModelBuilder { seed, ..self }
    }

    /// Checks every dimension and returns the model, or the first mismatch.
    pub fn build(self) -> Result<Model<N, L>, BuildError> {
        let latents = self.latents.ok_or(BuildError::Missing("objects"))?;
        let features = self.features.ok_or(BuildError::Missing("observed"))?;
        let dynamics = self.dynamics.ok_or(BuildError::Missing("dynamics"))?;
        let outcome = self.outcome.ok_or(BuildError::Missing("outcome"))?;
        outcome.validate()?;
        let prior = latents.prior.resolve(latents.dim)?;
        let mut seen = std::collections::HashSet::new();
        for name in features.globals.iter().chain(&features.per_object) {
            if name.trim().is_empty() || !seen.insert(name.as_str()) {
                return Err(BuildError::FeatureName { name: name.clone() });
            }
        }
        let objects_ok = match features.objects {
            ObjectCount::Exactly(k) => k >= 1,
            ObjectCount::Between { min, max } => min >= 1 && min <= max,
        };
        if !objects_ok {
            return Err(BuildError::ObjectCount(features.objects));
        }
        if dynamics.members == 0 {
            return Err(BuildError::EmptyEnsemble);
        }
        let io = IoDims {
            globals: features.globals.len(),
            object_features: features.per_object.len(),
            latent: latents.dim,
            objects: features.objects,
            outputs: outcome.n_outputs(),
        };
        let mut net = dynamics.net;
        net.bind(&io).map_err(|e| match e {
            BindError::Mismatch {
                what: "outputs",
                network,
                model,
            } => BuildError::OutcomeWidth {
                likelihood_needs: model,
                network_gives: network,
            },
            other => BuildError::Network(other),
        })?;
        let normalisation = self
            .normalisation
            .unwrap_or_else(|| Normalisation::identity(io.globals, io.object_features));
        check_normalisation(&normalisation, &io, outcome.is_continuous())?;
        let ensemble = Ensemble::init(net, dynamics.members, self.seed);
        Ok(Model {
            latent_dim: latents.dim,
            prior,
            features,
            outcome,
            ensemble,
            normalisation,
            posteriors: Vec::new(),
            seed: self.seed,
        })
    }
}

pub(crate) fn check_normalisation(
    n: &Normalisation,
    io: &IoDims,
    continuous: bool,
) -> Result<(), BuildError> {
    let widths = [
        ("globals", n.globals.len(), io.globals),
        ("objects", n.objects.len(), io.object_features),
        ("outcome", n.outcome.len(), 1),
    ];
    for (what, found, expected) in widths {
        if found != expected {
            return Err(BuildError::Normalisation(format!(
                "{what} has width {found}, expected {expected}"
            )));
        }
    }
    for (what, a) in [
        ("globals", &n.globals),
        ("objects", &n.objects),
        ("outcome", &n.outcome),
    ] {
        if !a.is_valid() {
            return Err(BuildError::Normalisation(format!(
                "{what} has a non-finite shift or a non-positive scale"
            )));
        }
    }
    if !continuous && (n.outcome.shift[0] != 0.0 || n.outcome.scale[0] != 1.0) {
        return Err(BuildError::Normalisation(
            "a binary outcome cannot be rescaled".into(),
        ));
    }
    Ok(())
}
