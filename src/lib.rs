//! **ofm** — object-factored latent-variable models: declare a model of objects whose
//! properties cannot be seen, train it, adapt it to a new object by choosing informative
//! experiments, and plan under its posterior.
//!
//! This facade re-exports the member crates:
//!
//! * [`dsl`] — scalar-generic distributions, networks with exact gradients, the model builder;
//! * [`inference`] — training (ensemble + latent VI), VI and SMC adaptation, predictive,
//!   acquisition and planning engines;
//! * [`domains`] — the paper's throwing and stacking domains (simulators, model programs, tasks).
//!
//! ```
//! use ofm::dsl::prelude::*;
//!
//! let model = Model::builder()
//!     .objects(Latents::per_object(3))
//!     .observed(Features::per_object(&["dx", "dy", "dz", "x", "y", "z"])
//!         .objects(ObjectCount::Between { min: 2, max: 5 }))
//!     .dynamics(Ensemble::of(7, GraphNet::above_to_below(64).rounds(1)))
//!     .outcome(Bernoulli::logits())
//!     .build()?;
//! assert_eq!(model.n_members(), 7);
//! # Ok::<(), ofm::dsl::model::BuildError>(())
//! ```

pub use ofm_domains as domains;
pub use ofm_dsl as dsl;
pub use ofm_inference as inference;

pub mod bench;
pub mod byod;
pub mod reproduce;

/// The tutorial in `docs/tutorial.md`, compiled and run as doctests.
#[cfg(doctest)]
#[doc = include_str!("../docs/tutorial.md")]
pub struct TutorialDoctests;
