//! A toy adaptation problem where only some actions are informative: the linear-Gaussian model
//! y = a · z + ε (the conjugate fixture's DotProduct network, one member), with candidate
//! actions that are mostly tiny (|a| = 0.05, nearly no information about z) and occasionally
//! large (|a| = 1.5). Random acquisition mostly wastes its experiments; information gain
//! picks the large ones.

use ofm::dsl::prelude::*;
use ofm::inference::acquisition::GenericTransition;
use ofm::inference::active::Environment;
use ofm::inference::design::ContinuousActions;
use rand::RngExt;
use rand::rngs::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The environment: a hidden z ~ N(0, I₂) drawn at reset, outcomes a · z + σ ε.
#[derive(Clone, Debug)]
pub struct ToyEnv {
    /// The hidden latent of the current object.
    pub z: [f64; 2],
    /// Outcome noise.
    pub sigma: f64,
    /// Probability that a candidate is informative.
    pub informative: f64,
}

impl ToyEnv {
    pub fn new(sigma: f64, informative: f64) -> Self {
        ToyEnv {
            z: [0.0, 0.0],
            sigma,
            informative,
        }
    }
}

impl Environment for ToyEnv {
    type Action = [f64; 2];

    fn reset(&mut self, rng: &mut ChaCha8Rng) {
        self.z = [StandardNormal.sample(rng), StandardNormal.sample(rng)];
    }

    fn candidates(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<[f64; 2]> {
        (0..n)
            .map(|_| {
                let r = if rng.random::<f64>() < self.informative {
                    1.5
                } else {
                    0.05
                };
                let angle = rng.random::<f64>() * std::f64::consts::TAU;
                [r * angle.cos(), r * angle.sin()]
            })
            .collect()
    }

    fn transition(&self, a: &[f64; 2]) -> Transition {
        Transition {
            objects: vec![0],
            object_features: vec![],
            globals: a.to_vec(),
            outcome: 0.0,
        }
    }

    fn execute(&mut self, a: &[f64; 2], rng: &mut ChaCha8Rng) -> f64 {
        let e: f64 = StandardNormal.sample(rng);
        a[0] * self.z[0] + a[1] * self.z[1] + self.sigma * e
    }

    fn new_object(&self) -> usize {
        0
    }
}

/// Actions may be refined anywhere in [−1.5, 1.5]².
impl ContinuousActions for ToyEnv {
    type Action = [f64; 2];
    fn action_dim(&self) -> usize {
        2
    }
    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![-1.5, -1.5], vec![1.5, 1.5])
    }
    fn action_vector(&self, a: &[f64; 2]) -> Vec<f64> {
        a.to_vec()
    }
    fn action_from_vector(&self, _: &[f64; 2], x: &[f64]) -> [f64; 2] {
        [x[0], x[1]]
    }
    fn generic_transition<D: Scalar>(&self, _: &[f64; 2], x: &[D]) -> GenericTransition<D> {
        GenericTransition {
            objects: vec![0],
            object_features: vec![],
            globals: x.to_vec(),
        }
    }
}
