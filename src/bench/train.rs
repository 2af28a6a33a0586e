//! `ofm bench train-step`: one joint training step of the throwing model.

use super::median_time;
use super::peak::Workload;
use ofm_dsl::prelude::*;
use ofm_inference::engine::Engine;
use ofm_inference::train::{TrainConfig, TrainEngine};
use rand::{RngExt, SeedableRng};
use serde_json::{Value, json};

/// The shipped throwing model program of DESIGN §5.1 with the paper's 10 members: MLP 16 → 64
/// with ReLU, the 2-d latent re-injected before every layer, 2 observed inputs, Gaussian head
/// σ = 0.1 + e^s.
pub fn throwing_model() -> Model<Mlp, Gaussian> {
    ofm_domains::throwing::model::throwing_model(10, 0).expect("the throwing model is valid")
}

/// 1000 random transitions over 20 objects (values do not affect the timing).
pub fn synthetic_throws(n: usize, objects: usize, seed: u64) -> Vec<Transition> {
    let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| Transition {
            objects: vec![i % objects],
            object_features: vec![],
            globals: vec![rng.random_range(-1.7..1.7), rng.random_range(-1.7..1.7)],
            outcome: rng.random_range(-2.0..2.0),
        })
        .collect()
}

/// `{"ms_per_step": …}` for exactly the step: 10 members × batch 16 × 10 latent samples,
/// 20 objects, 1000 data points, Adam on θ and on q(Z), run on a worker of the global rayon pool
/// as [`Runner`](ofm_inference::engine::Runner) runs its steps; with the
/// step's `f32` floor measured around it (`times_f32_floor`, see
/// [`Workload::timed_against_f32_floor`]).
pub fn bench_train_step() -> Value {
    let model = throwing_model();
    let data = synthetic_throws(1000, 20, 1);
    let engine = TrainEngine::new(&model, &data, 20, TrainConfig::default()).expect("valid engine");
    let mut state = engine.init_state();
    let mut report = Workload::TrainStep.timed_against_f32_floor("ms_per_step", || {
        // On a worker of the pool, as `Runner` runs its steps (see `Runner::run_from_checkpoint`).
        rayon::scope(|_| {
            median_time(|| {
                engine.step(&mut state).expect("finite step");
            })
        }) * 1e3
    });
    report["members"] = json!(10);
    report["batch_per_member"] = json!(16);
    report["latent_samples"] = json!(10);
    report["threads"] = json!(rayon::current_num_threads());
    report
}
