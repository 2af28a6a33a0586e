//! **ofm-dsl** — the model language of ofm: scalar-generic distributions, networks with exact
//! gradients, and the builder that declares an object-factored latent-variable model.
//!
//! A model has one latent vector z⁽ᵏ⁾ per object with a prior, observed features, a deep
//! ensemble of networks for the global dynamics θ, and an outcome likelihood. `build()` checks
//! that every dimension agrees:
//!
//! ```
//! use ofm_dsl::prelude::*;
//!
//! // The throwing model: a 2-d latent per ball, the network sees the action (angle, spin),
//! // ten MLPs 16 → 64 with the latent re-injected before every layer, Gaussian outcome with
//! // σ = 0.1 + e^s.
//! let model = Model::builder()
//!     .objects(Latents::per_object(2).prior(Prior::standard()))
//!     .observed(Features::new(&["angle", "spin"]))
//!     .dynamics(Ensemble::of(10, Mlp::new([16, 64]).relu().reinject_latents()))
//!     .outcome(Gaussian::heteroscedastic().min_scale(0.1))
//!     .build()?;
//! assert_eq!(model.n_members(), 10);
//! assert_eq!(model.net().n_params(), 4 * 16 + 16 + 18 * 64 + 64 + 66 * 2 + 2);
//!
//! // A mismatch is an error naming it: a Gaussian head reads two outputs.
//! #[derive(Clone, Debug)]
//! struct Linear; // a user network: μ = a · z, one output
//! impl Network for Linear {
//!     fn io(&self) -> IoDims {
//!         IoDims { globals: 2, object_features: 0, latent: 2,
//!                  objects: ObjectCount::Exactly(1), outputs: 1 }
//!     }
//!     fn layout(&self) -> ParamLayout { ParamLayout::default() }
//!     fn init<R: rand::Rng + ?Sized>(&self, _: &mut R) -> Vec<f64> { Vec::new() }
//!     fn forward<D: Scalar>(&self, _: &[D], s: &Sample<'_, D>) -> Vec<D> {
//!         vec![s.globals[0] * s.latents[0] + s.globals[1] * s.latents[1]]
//!     }
//! }
//! let err = Model::builder()
//!     .objects(Latents::per_object(2))
//!     .observed(Features::new(&["a1", "a2"]))
//!     .dynamics(Ensemble::of(1, Linear))
//!     .outcome(Gaussian::heteroscedastic())
//!     .build()
//!     .unwrap_err();
//! assert_eq!(err, BuildError::OutcomeWidth { likelihood_needs: 2, network_gives: 1 });
//! # Ok::<(), ofm_dsl::model::BuildError>(())
//! ```

pub mod distributions;
pub mod io;
pub mod model;
pub mod network;
pub mod outcome;
pub mod scalar;

/// The names a model declaration needs.
pub mod prelude {
    pub use crate::distributions::{DiagNormal, Draw, Entropy, KlDivergence};
    pub use crate::model::{
        BuildError, Features, Latents, Model, ModelBuilder, Normalisation, Prior, Transition,
    };
    pub use crate::network::architecture::Architecture;
    pub use crate::network::ensemble::Ensemble;
    pub use crate::network::graph::{GraphNet, Relation};
    pub use crate::network::mlp::Mlp;
    pub use crate::network::{
        Batch, BatchGrads, IoDims, LatentGrid, Network, ObjectCount, ParamLayout, Precision, Sample,
    };
    pub use crate::outcome::{Bernoulli, Conditional, Gaussian, Likelihood, Outcome};
    pub use crate::scalar::Scalar;
}
