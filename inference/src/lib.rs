//! **ofm-inference** — the engines that infer object-factored models.
//!
//! * [`train`]: the training phase (deep-ensemble maximum likelihood for θ, mean-field VI for
//!   every object's q(z)), with the correct minibatch ELBO, joint or block-coordinate;
//! * [`adapt`]: a new object's latent with θ frozen, by VI or by SMC ([`smc`], Chopin's IBIS and
//!   adaptive tempering over an [`ensemble_target::EnsembleTarget`]);
//! * [`predictive`]: the posterior predictive as a true mixture over members × latents;
//! * [`acquisition`], [`design`], [`planning`], [`active`], [`baseline`]: information gain,
//!   experiment design, planning under the posterior, the adaptation loop and the no-latent
//!   baseline;
//! * [`engine`]: the argmin-style framework every iterative engine runs in (state + step, one
//!   runner with termination, early stopping, observers, checkpoints); [`optim`]: Adam and SGD.
//!
//! Adapting to a new object of a conjugate model, by VI and by SMC, against the exact posterior:
//!
//! ```
//! use ofm_dsl::prelude::*;
//! use ofm_inference::adapt::{adapt_smc, adapt_vi, particles_of, SmcSettings, ViSettings};
//!
//! #[derive(Clone, Debug)]
//! struct Dot; // μ = a · z
//! impl Network for Dot {
//!     fn io(&self) -> IoDims {
//!         IoDims { globals: 1, object_features: 0, latent: 1,
//!                  objects: ObjectCount::Exactly(1), outputs: 1 }
//!     }
//!     fn layout(&self) -> ParamLayout { ParamLayout::default() }
//!     fn init<R: rand::Rng + ?Sized>(&self, _: &mut R) -> Vec<f64> { Vec::new() }
//!     fn forward<D: Scalar>(&self, _: &[D], s: &Sample<'_, D>) -> Vec<D> {
//!         vec![s.globals[0] * s.latents[0]]
//!     }
//! }
//! let model = Model::builder()
//!     .objects(Latents::per_object(1))
//!     .observed(Features::new(&["a"]))
//!     .dynamics(Ensemble::of(1, Dot))
//!     .outcome(Gaussian::fixed(1.0))
//!     .build()?;
//! // One observation y = 2 at a = 1: the posterior is N(1, 1/2).
//! let data = [Transition { objects: vec![0], object_features: vec![], globals: vec![1.0],
//!                          outcome: 2.0 }];
//! let (q, _) = adapt_vi(&model, &data, 0, &ViSettings::default(), None)?;
//! assert!((q.mean()[0] - 1.0).abs() < 0.03 && (q.variance()[0] - 0.5).abs() < 0.05);
//! let smc = adapt_smc(&model, &data, 0, &SmcSettings::default(), 1)?;
//! let p = particles_of(&smc)?;
//! assert!((p.mean()[0] - 1.0).abs() < 0.1);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod acquisition;
pub mod active;
pub mod adapt;
pub mod baseline;
pub mod design;
pub mod engine;
pub mod ensemble_target;
pub mod exact;
pub mod optim;
pub mod planning;
pub mod predictive;
pub mod rng;
pub mod smc;
pub mod target;
pub mod train;
