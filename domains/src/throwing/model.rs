//! The throwing model program (DESIGN §5.1): each ball has a 2-d latent, the network observes
//! only the action (angle, spin), z-scored from the data, and predicts the distance with a
//! Gaussian head σ = 0.1 + e^s in normalised units.

use super::{ThrowDataset, ThrowRecord};
use ofm_dsl::model::{BuildError, Normalisation};
use ofm_dsl::prelude::*;

/// Names of the observed (action) features.
pub const ACTION_FEATURES: [&str; 2] = ["angle", "spin"];

/// The paper's throwing model: `members` MLPs 16 → 64 (ReLU) with the 2-d latent re-injected
/// before every layer, Gaussian outcome σ = 0.1 + e^s. The paper uses 10 members.
///
/// Every batched pass runs in `f32` ([`Precision::F32`]), as the JAX reference does: twice
/// the multiply–add rate, with errors ~1e-7 relative, far below the model's noise of ≥ 0.1
/// normalised units. Parameters, optimiser state and accumulated gradients stay `f64`.
pub fn throwing_model(members: usize, seed: u64) -> Result<Model<Mlp, Gaussian>, BuildError> {
    model_with_latents(2, members, seed)
}

/// The same architecture without latents: the no-latent deep-ensemble baseline.
pub fn no_latent_model(members: usize, seed: u64) -> Result<Model<Mlp, Gaussian>, BuildError> {
    model_with_latents(0, members, seed)
}

fn model_with_latents(
    latent: usize,
    members: usize,
    seed: u64,
) -> Result<Model<Mlp, Gaussian>, BuildError> {
    let net = Mlp::new([16, 64])
        .relu()
        .forward_precision(Precision::F32)
        .gradient_precision(Precision::F32);
    Model::builder()
        .objects(Latents::per_object(latent))
        .observed(Features::new(&ACTION_FEATURES))
        .dynamics(Ensemble::of(
            members,
            if latent > 0 {
                net.reinject_latents()
            } else {
                net
            },
        ))
        .outcome(Gaussian::heteroscedastic().min_scale(0.1))
        .seed(seed)
        .build()
}

/// One throw of ball `object` as a transition.
pub fn transition(object: usize, angle: f64, spin: f64, distance: f64) -> Transition {
    Transition {
        objects: vec![object],
        object_features: vec![],
        globals: vec![angle, spin],
        outcome: distance,
    }
}

/// A record as a transition of its ball.
pub fn record_transition(r: &ThrowRecord) -> Transition {
    transition(r.ball, r.angle, r.spin, r.distance)
}

/// All throws of a data set, objects numbered by ball index.
pub fn transitions(data: &ThrowDataset) -> Vec<Transition> {
    data.throws.iter().map(record_transition).collect()
}

/// Z-scores of the actions and the distance, computed from `data`.
pub fn normalisation(data: &[Transition]) -> Normalisation {
    Normalisation::fit(data, ACTION_FEATURES.len(), 0, true)
}
