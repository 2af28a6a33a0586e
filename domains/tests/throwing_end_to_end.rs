//! End-to-end at reduced size: train the throwing model program on 10 balls × 50 throws, then
//! adapt to a new ball; the RMSE of predictions on held-out throws of the new ball falls as
//! throws are added.

use ofm_domains::throwing::env::{ThrowingEnv, prediction_rmse};
use ofm_domains::throwing::model::{normalisation, throwing_model, transitions};
use ofm_domains::throwing::{HiddenProperties, Throw, ThrowDataset, ThrowSimulator};
use ofm_inference::active::{
    AdaptationLoop, Environment, LatentInference, LatentLearner, LoopSettings, Strategy,
};
use ofm_inference::optim::Adam;
use ofm_inference::train::{TrainConfig, train};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;

#[test]
fn rmse_on_held_out_throws_falls_as_throws_are_added() {
    let sim = ThrowSimulator::default();
    let ds = ThrowDataset::generate(&sim, HiddenProperties::CodeVersion, 10, 50, 0.0, 3).unwrap();
    let data = transitions(&ds);
    let mut model = throwing_model(5, 1).unwrap();
    model.set_normalisation(normalisation(&data)).unwrap();
    let cfg = TrainConfig {
        theta_optimizer: Adam::with_lr(3e-3).unwrap(),
        latent_optimizer: Adam::with_lr(3e-2).unwrap(),
        latent_samples: 4,
        seed: 2,
        ..TrainConfig::default()
    };
    let model = train(&model, &data, 10, cfg, 2500).unwrap();

    let mut env = ThrowingEnv::new(HiddenProperties::CodeVersion, 10, 0.0);
    let settings = LoopSettings {
        budget: 8,
        candidates: 10,
        strategy: Strategy::Random,
        seed: 11,
        ..LoopSettings::default()
    };
    // The loop resets the environment with its own stream; the held-out throws are drawn at
    // the first metric call, i.e. for the ball of this episode.
    let mut held_out: Vec<(Throw, f64)> = Vec::new();
    let mut learner = LatentLearner::new(&model, 10, LatentInference::smc(400), 5)
        .unwrap()
        .max_points(64)
        .unwrap();
    let report = AdaptationLoop::new(settings)
        .metric(|env: &mut ThrowingEnv, belief, _| {
            if held_out.is_empty() {
                let mut rng = ChaCha8Rng::seed_from_u64(99);
                held_out = env
                    .candidates(30, &mut rng)
                    .into_iter()
                    .map(|t| (t, env.distance(&t)))
                    .collect();
            }
            prediction_rmse(env, belief, &held_out)
        })
        .run(&mut env, &mut learner)
        .unwrap();
    let rmse: Vec<f64> = report.records.iter().map(|r| r.metric.unwrap()).collect();
    eprintln!("held-out RMSE by step: {rmse:?}");
    // Measured with these seeds: 0.125 m under the prior, 0.014 m after 4 throws, 0.011 m after
    // 8. Require at least a halving by step 8, and no rise (beyond 20 %) after step 4.
    assert!(rmse[8] < 0.5 * rmse[0], "{rmse:?}");
    assert!(rmse[8] <= rmse[4] * 1.2, "{rmse:?}");
}
