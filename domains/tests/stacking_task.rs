//! The overhang task's bookkeeping: falls are counted from the executed towers, not inferred
//! from the regret (a tower that stands flush with its base also has regret ≈ 1).

use ofm_domains::stacking::env::{OverhangTask, StackingEnv};
use ofm_domains::stacking::model::{self, stacking_model};
use ofm_domains::stacking::overhang::{execute_overhang, optimal_overhang};
use ofm_domains::stacking::{Block, BlockDistribution, BlockSet, StackingConfig, StackingDataset};
use ofm_inference::acquisition::Belief;
use ofm_inference::active::Environment;
use ofm_inference::optim::Adam;
use ofm_inference::predictive::WeightedLatents;
use ofm_inference::train::{TrainConfig, train};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;

fn blocks() -> BlockSet {
    BlockSet::new(vec![
        Block::new([0.10, 0.10, 0.05], 0.5, [0.0, 0.0, 0.0]).unwrap(),
        Block::new([0.12, 0.08, 0.06], 0.3, [0.01, -0.005, 0.0]).unwrap(),
    ])
}

/// Regression: the cautious plan (top block flush with the base's edge, overhang 0) stands in
/// every noisy execution, yet its regret is ≈ 1 and often ≥ 0.999 — the threshold the
/// Figure 3 claim used to count falls.
#[test]
fn flush_placement_stands_with_regret_one() {
    let bottom = blocks().blocks()[0];
    // COM 3 cm towards −x: R* = 0.05 + 0.03 = 0.08 m.
    let top = Block::new([0.10, 0.10, 0.05], 0.5, [-0.03, 0.0, 0.0]).unwrap();
    let (r_star, _) = optimal_overhang(&bottom, &top).unwrap();
    assert!((r_star - 0.08).abs() < 1e-12);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut at_least_0999 = 0;
    for _ in 0..200 {
        let out = execute_overhang(&bottom, &top, [0.0, 0.0], 0.003, &mut rng).unwrap();
        // Top COM 5 cm inside the edge; the noise (4.2 mm relative s.d.) cannot topple it.
        assert!(out.stood);
        // Achieved overhang is the noise alone: |achieved| < 5 s.d. ⇒ |regret − 1| < 0.27.
        assert!((out.regret - 1.0).abs() < 0.27, "{}", out.regret);
        at_least_0999 += usize::from(out.regret >= 0.999);
    }
    // About half the executions end with a non-positive overhang (regret ≥ 1).
    assert!((70..=130).contains(&at_least_0999), "{at_least_0999}");
}

/// `evaluate` plans once per base and counts exactly the executions that fell; its regret is
/// the mean of the executions' regrets (replayed here with the same stream).
#[test]
fn evaluate_counts_the_executions_that_fell() {
    // A briefly trained model, so that its plans are neither all reckless nor all cautious.
    let ds = StackingDataset::generate(
        &StackingConfig {
            n_blocks: 6,
            n_towers: 150,
            ..StackingConfig::default()
        },
        2,
    )
    .unwrap();
    let data = model::transitions(&ds);
    let mut untrained = stacking_model(2, 5).unwrap();
    untrained
        .set_normalisation(model::normalisation(&data))
        .unwrap();
    let cfg = TrainConfig {
        latent_samples: 2,
        theta_optimizer: Adam::with_lr(3e-3).unwrap(),
        latent_optimizer: Adam::with_lr(3e-2).unwrap(),
        seed: 4,
        ..TrainConfig::default()
    };
    let model = train(&untrained, &data, 6, cfg, 300).unwrap();
    let mut env = StackingEnv::new(ds.blocks.clone(), BlockDistribution::default(), 0.003);
    let task = OverhangTask {
        bases: vec![0, 1],
        grid: (12, 1),
        executions: 7,
    };
    let mut totals = (0, 0);
    for seed in 0..20u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        env.set_new_block(Block::sample(&BlockDistribution::default(), &mut rng));
        let belief = Belief::latent(
            &model,
            env.new_object(),
            WeightedLatents::uniform(3, vec![0.0; 3]),
        )
        .unwrap();
        let out = task
            .evaluate(&env, &belief, &mut ChaCha8Rng::seed_from_u64(100 + seed))
            .unwrap();
        assert_eq!(out.executions, 14);
        let mut replay = ChaCha8Rng::seed_from_u64(100 + seed);
        let (mut falls, mut regret) = (0, 0.0);
        for &base in &task.bases {
            let plan = task.plan(&env, &belief, base).unwrap();
            for _ in 0..task.executions {
                let o = execute_overhang(
                    &env.training().blocks()[base],
                    env.new_block(),
                    plan.offset,
                    0.003,
                    &mut replay,
                )
                .unwrap();
                falls += usize::from(!o.stood);
                regret += o.regret;
            }
        }
        assert_eq!(out.falls, falls);
        assert!((out.regret - regret / 14.0).abs() < 1e-12);
        assert_eq!(
            task.regret(&env, &belief, &mut ChaCha8Rng::seed_from_u64(100 + seed))
                .unwrap(),
            out.regret
        );
        totals.0 += falls;
        totals.1 += 14;
    }
    // The plans must both fall and stand somewhere for the count to be exercised.
    assert!(totals.0 > 0 && totals.0 < totals.1, "{totals:?}");
}
