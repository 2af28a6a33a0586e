//! The conjugate linear-Gaussian model y_t = a_t · z + ε_t, z ~ N(0, I_d), ε_t ~ N(0, s²),
//! expressed through the DSL: a user-defined parameter-free network μ = a · z and a Gaussian
//! outcome with fixed scale. Shared by `examples/conjugate.rs` and the oracle tests.

use ofm::dsl::prelude::*;
use ofm::inference::exact::LinearGaussian;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// μ = a · z: the action is the transition's global features, z the object's latent.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct DotProduct {
    pub dim: usize,
}

impl Network for DotProduct {
    fn io(&self) -> IoDims {
        IoDims {
            globals: self.dim,
            object_features: 0,
            latent: self.dim,
            objects: ObjectCount::Exactly(1),
            outputs: 1,
        }
    }
    fn layout(&self) -> ParamLayout {
        ParamLayout::default()
    }
    fn init<R: rand::Rng + ?Sized>(&self, _: &mut R) -> Vec<f64> {
        Vec::new()
    }
    fn forward<D: Scalar>(&self, _: &[D], s: &Sample<'_, D>) -> Vec<D> {
        let mut mu = D::zero();
        for i in 0..self.dim {
            mu += s.globals[i] * s.latents[i];
        }
        vec![mu]
    }
}

/// The model, declared with the builder.
pub fn model(dim: usize, sigma: f64) -> Result<Model<DotProduct, Gaussian>, BuildError> {
    let names: Vec<String> = (0..dim).map(|i| format!("a{i}")).collect();
    let names: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
    Model::builder()
        .objects(Latents::per_object(dim))
        .observed(Features::new(&names))
        .dynamics(Ensemble::of(1, DotProduct { dim }))
        .outcome(Gaussian::fixed(sigma))
        .build()
}

/// The problem's data as transitions of object 0.
pub fn transitions(p: &LinearGaussian) -> Vec<Transition> {
    p.actions
        .iter()
        .zip(&p.outcomes)
        .map(|(a, &y)| Transition {
            objects: vec![0],
            object_features: vec![],
            globals: a.clone(),
            outcome: y,
        })
        .collect()
}

/// A random problem: correlated actions (so mean-field VI's variances differ from the
/// marginals), z drawn from the prior.
pub fn generate(dim: usize, n: usize, sigma: f64, seed: u64) -> LinearGaussian {
    let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(seed);
    let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
    let z: Vec<f64> = (0..dim).map(|_| normal()).collect();
    let mut actions = Vec::with_capacity(n);
    let mut outcomes = Vec::with_capacity(n);
    for _ in 0..n {
        let common = normal();
        let a: Vec<f64> = (0..dim).map(|_| 0.6 * common + 0.8 * normal()).collect();
        let y = a.iter().zip(&z).map(|(a, z)| a * z).sum::<f64>() + sigma * normal();
        actions.push(a);
        outcomes.push(y);
    }
    LinearGaussian {
        sigma,
        actions,
        outcomes,
    }
}
