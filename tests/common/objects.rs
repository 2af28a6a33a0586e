//! A known model with distinct objects: object k has a hidden c_k, and
//! y = c_k·sin(2a) + 0.5·a + ε, ε ~ N(0, 0.1²), for actions a ~ U(−1, 1).

use ofm::dsl::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// The hidden properties of the objects.
pub fn hidden(n_objects: usize) -> Vec<f64> {
    (0..n_objects)
        .map(|k| -1.5 + 3.0 * k as f64 / (n_objects - 1) as f64)
        .collect()
}

/// `per_object` transitions for each object.
pub fn data(n_objects: usize, per_object: usize, seed: u64) -> Vec<Transition> {
    let c = hidden(n_objects);
    let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for _ in 0..per_object {
        for (k, &ck) in c.iter().enumerate() {
            let a: f64 = rng.random_range(-1.0..1.0);
            let e: f64 = StandardNormal.sample(&mut rng);
            out.push(Transition {
                objects: vec![k],
                object_features: vec![],
                globals: vec![a],
                outcome: ck * (2.0 * a).sin() + 0.5 * a + 0.1 * e,
            });
        }
    }
    out
}

/// An MLP ensemble model of it with `latent_dim` latents (0: no latents).
pub fn model(latent_dim: usize, members: usize, seed: u64) -> Model<Mlp, Gaussian> {
    Model::builder()
        .objects(Latents::per_object(latent_dim))
        .observed(Features::new(&["a"]))
        .dynamics(Ensemble::of(
            members,
            Mlp::new([32, 32]).tanh().reinject_latents(),
        ))
        .outcome(Gaussian::heteroscedastic().min_scale(0.01))
        .seed(seed)
        .build()
        .expect("valid model")
}
