//! The model: latents per object with a prior, observed features, a dynamics ensemble, an outcome
//! likelihood — declared with [`Model::builder`], validated at [`ModelBuilder::build`].

mod builder;
mod data;
mod normalise;
mod persist;

pub use builder::{BuildError, DynamicsSpec, Features, Latents, ModelBuilder, Prior};
pub use data::{DataError, Transition};
pub use normalise::{Affine, Normalisation};
pub use persist::ModelFileError;

use crate::distributions::DiagNormal;
use crate::network::architecture::Architecture;
use crate::network::ensemble::Ensemble;
use crate::network::{Batch, IoDims, Network};
use crate::outcome::{Conditional, Likelihood, Outcome};
use serde::{Deserialize, Serialize};

/// A validated object-factored model: engines consume it, training fills in its weights and
/// per-object posteriors, and it saves and loads as JSON.
///
/// `N` is the network (a built-in [`Architecture`] or one of its variants, or a user network);
/// `L` the outcome likelihood.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound(
    serialize = "N: Serialize, L: Serialize",
    deserialize = "N: Deserialize<'de>, L: Deserialize<'de>"
))]
pub struct Model<N = Architecture, L = Outcome> {
    latent_dim: usize,
    prior: DiagNormal,
    features: Features,
    outcome: L,
    ensemble: Ensemble<N>,
    normalisation: Normalisation,
    posteriors: Vec<DiagNormal>,
    seed: u64,
}

impl Model {
    /// Starts declaring a model; see [`ModelBuilder`] for the defaults.
    pub fn builder() -> ModelBuilder<Architecture, Outcome> {
        ModelBuilder::new()
    }
}

impl<N: Network, L: Likelihood> Model<N, L> {
    /// Latent dimension per object (0 for a model without latents).
    pub fn latent_dim(&self) -> usize {
        self.latent_dim
    }
    /// The prior p(z).
    pub fn prior(&self) -> &DiagNormal {
        &self.prior
    }
    /// The observed features.
    pub fn features(&self) -> &Features {
        &self.features
    }
    /// The outcome likelihood.
    pub fn outcome(&self) -> &L {
        &self.outcome
    }
    /// The (bound) network architecture shared by all members.
    pub fn net(&self) -> &N {
        &self.ensemble.net
    }
    /// The ensemble: the architecture and each member's parameters.
    pub fn ensemble(&self) -> &Ensemble<N> {
        &self.ensemble
    }
    /// Number of ensemble members M.
    pub fn n_members(&self) -> usize {
        self.ensemble.members.len()
    }
    /// Member `m`'s parameters.
    pub fn member_params(&self, m: usize) -> &[f64] {
        &self.ensemble.members[m]
    }
    /// All members' parameters, mutable (engines update them in place).
    pub fn member_params_mut(&mut self) -> &mut [Vec<f64>] {
        &mut self.ensemble.members
    }
    /// The network's input/output sizes.
    pub fn io(&self) -> IoDims {
        self.ensemble.net.io()
    }
    /// Normalisation of inputs and outcome.
    pub fn normalisation(&self) -> &Normalisation {
        &self.normalisation
    }
    /// Replaces the normalisation (e.g. with statistics fitted to training data).
    pub fn set_normalisation(&mut self, n: Normalisation) -> Result<(), BuildError> {
        builder::check_normalisation(&n, &self.io(), self.outcome.is_continuous())?;
        self.normalisation = n;
        Ok(())
    }
    /// The seed the ensemble was initialised from.
    pub fn seed(&self) -> u64 {
        self.seed
    }
    /// The per-training-object posteriors q(z_k), indexed by object id.
    pub fn posteriors(&self) -> &[DiagNormal] {
        &self.posteriors
    }
    /// Sets the per-object posteriors; each must have the latent dimension.
    pub fn set_posteriors(&mut self, posteriors: Vec<DiagNormal>) -> Result<(), BuildError> {
        if let Some((object, q)) = posteriors
            .iter()
            .enumerate()
            .find(|(_, q)| q.dim() != self.latent_dim)
        {
            return Err(BuildError::PosteriorDimension {
                object,
                found: q.dim(),
                expected: self.latent_dim,
            });
        }
        self.posteriors = posteriors;
        Ok(())
    }

    /// The same model with other member parameters (checked for length).
    pub fn with_members(mut self, members: Vec<Vec<f64>>) -> Result<Self, BuildError> {
        let n = self.ensemble.net.n_params();
        if let Some((member, p)) = members.iter().enumerate().find(|(_, p)| p.len() != n) {
            return Err(BuildError::ParamCount {
                member,
                found: p.len(),
                expected: n,
            });
        }
        if members.is_empty() {
            return Err(BuildError::EmptyEnsemble);
        }
        self.ensemble.members = members;
        Ok(self)
    }

    /// Checks that a transition fits the model: widths, object count, known ids (when
    /// `known_objects` is given), finite values, a valid outcome. `index` names it in errors.
    pub fn check_transition(
        &self,
        index: usize,
        t: &Transition,
        known_objects: Option<usize>,
    ) -> Result<(), DataError> {
        let io = self.io();
        let k = t.objects.len();
        if !io.objects.admits(k) {
            return Err(DataError::ObjectCount {
                index,
                found: k,
                admitted: format!("{:?}", io.objects),
            });
        }
        if t.globals.len() != io.globals {
            return Err(DataError::Width {
                index,
                field: "globals",
                found: t.globals.len(),
                expected: io.globals,
            });
        }
        if t.object_features.len() != k * io.object_features {
            return Err(DataError::Width {
                index,
                field: "object_features",
                found: t.object_features.len(),
                expected: k * io.object_features,
            });
        }
        if let Some(known) = known_objects
            && let Some(&id) = t.objects.iter().find(|&&id| id >= known)
        {
            return Err(DataError::UnknownObject { index, id, known });
        }
        for (field, values) in [
            ("globals", &t.globals),
            ("object_features", &t.object_features),
        ] {
            if let Some((position, &value)) =
                values.iter().enumerate().find(|(_, v)| !v.is_finite())
            {
                return Err(DataError::NotFinite {
                    index,
                    field,
                    position,
                    value,
                });
            }
        }
        self.outcome
            .check_outcome(t.outcome)
            .map_err(|source| DataError::Outcome { index, source })
    }

    /// Appends transition `t` with the given latents (`objects × latent_dim`, network units) to
    /// `batch`, normalising its features.
    pub fn push_sample(&self, batch: &mut Batch, t: &Transition, latents: &[f64]) {
        let mut g = Vec::with_capacity(t.globals.len());
        self.normalisation.globals.apply_rows(&t.globals, &mut g);
        let mut o = Vec::with_capacity(t.object_features.len());
        self.normalisation
            .objects
            .apply_rows(&t.object_features, &mut o);
        batch.push_objects(&g, &o, latents, t.objects.len());
    }

    /// An empty batch sized for this model.
    pub fn batch(&self) -> Batch {
        Batch::for_dims(&self.io())
    }

    /// The outcome in network units.
    pub fn outcome_to_model(&self, y: f64) -> f64 {
        if self.outcome.is_continuous() {
            self.normalisation.outcome_to_model(y)
        } else {
            y
        }
    }

    /// log p(y | X, a, z, θ_m) in raw outcome units, from network outputs.
    pub fn log_likelihood_from_outputs(&self, outputs: &[f64], y: f64) -> f64 {
        let lp = self
            .outcome
            .log_likelihood::<f64>(outputs, self.outcome_to_model(y));
        if self.outcome.is_continuous() {
            lp - self.normalisation.log_outcome_scale()
        } else {
            lp
        }
    }

    /// The conditional distribution of y (raw units) from network outputs.
    pub fn conditional_from_outputs(&self, outputs: &[f64]) -> Conditional {
        let c = self.outcome.conditional(outputs);
        if self.outcome.is_continuous() {
            c.affine(
                self.normalisation.outcome.shift[0],
                self.normalisation.outcome.scale[0],
            )
        } else {
            c
        }
    }

    /// Network outputs of member `m` for one transition and latents.
    pub fn outputs(&self, m: usize, t: &Transition, latents: &[f64]) -> Vec<f64> {
        let mut batch = self.batch();
        self.push_sample(&mut batch, t, latents);
        let mut out = Vec::new();
        self.ensemble
            .net
            .forward_batch(&self.ensemble.members[m], &batch, &mut out);
        out
    }

    /// The conditional p(y | X, a, z, θ_m) for one member, transition and latents.
    pub fn conditional(&self, m: usize, t: &Transition, latents: &[f64]) -> Conditional {
        self.conditional_from_outputs(&self.outputs(m, t, latents))
    }
}
