//! The training phase: recovers object structure, beats a no-latent ensemble, is deterministic
//! across thread counts, and resumes from checkpoints exactly.

mod common;

use common::objects;
use ofm::dsl::model::Normalisation;
use ofm::dsl::prelude::*;
use ofm::inference::engine::Runner;
use ofm::inference::optim::Adam;
use ofm::inference::train::{Schedule, TrainConfig, TrainEngine, TrainState};

const OBJECTS: usize = 8;

fn config(seed: u64) -> TrainConfig {
    TrainConfig {
        batch_size: 32,
        latent_samples: 4,
        theta_optimizer: Adam::with_lr(3e-3).unwrap(),
        latent_optimizer: Adam::with_lr(3e-2).unwrap(),
        seed,
        ..TrainConfig::default()
    }
}

fn fitted(latent_dim: usize, steps: u64) -> (f64, Model<Mlp, Gaussian>) {
    let train = objects::data(OBJECTS, 40, 1);
    let held_out = objects::data(OBJECTS, 10, 2);
    let mut model = objects::model(latent_dim, 3, 5);
    model
        .set_normalisation(Normalisation::fit(&train, 1, 0, true))
        .unwrap();
    let engine = TrainEngine::new(&model, &train, OBJECTS, config(9))
        .unwrap()
        .with_validation(&held_out)
        .unwrap();
    let report = Runner::new(&engine)
        .max_steps(steps)
        .validate_every(steps)
        .run(engine.init_state())
        .unwrap();
    let nlpd = engine.validation_nlpd(&report.state).unwrap();
    (nlpd, engine.finish(&report.state))
}

#[test]
fn training_separates_objects_and_beats_a_no_latent_ensemble() {
    let (nlpd_latent, model) = fitted(1, 1500);
    let (nlpd_plain, plain) = fitted(0, 1500);
    assert_eq!(plain.latent_dim(), 0);
    // Distinct objects get distinguishable posteriors: every pair's means differ by more than
    // two posterior s.d.s (a 1-d latent may encode c_k by any injective map, so no sign or
    // monotonicity is asked for).
    let q = model.posteriors();
    for i in 0..OBJECTS {
        for j in i + 1..OBJECTS {
            let gap = (q[i].mean()[0] - q[j].mean()[0]).abs();
            let spread = q[i].std()[0].max(q[j].std()[0]);
            assert!(
                gap > 2.0 * spread,
                "objects {i}, {j}: {:?} vs {:?}",
                q[i],
                q[j]
            );
        }
    }
    // The no-latent ensemble cannot explain the per-object amplitude (y's spread at a given
    // action is ~0.9 vs noise 0.1), so its held-out density is far worse.
    assert!(
        nlpd_latent < nlpd_plain - 0.5,
        "held-out NLPD with latents {nlpd_latent}, without {nlpd_plain}"
    );
}

fn run_steps(schedule: Schedule, steps: u64) -> TrainState {
    let train = objects::data(OBJECTS, 10, 1);
    let model = objects::model(1, 3, 5);
    let engine = TrainEngine::new(
        &model,
        &train,
        OBJECTS,
        TrainConfig {
            schedule,
            ..config(4)
        },
    )
    .unwrap();
    Runner::new(&engine)
        .max_steps(steps)
        .run(engine.init_state())
        .unwrap()
        .state
}

#[test]
fn training_is_bit_identical_for_one_and_two_threads() {
    for schedule in [Schedule::Joint, Schedule::BlockCoordinate] {
        let pool = |k| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(k)
                .build()
                .unwrap()
        };
        let one = pool(1).install(|| run_steps(schedule, 60));
        let two = pool(2).install(|| run_steps(schedule, 60));
        assert_eq!(one, two, "{schedule:?}");
        assert_eq!(one.step, 60);
    }
}

#[test]
fn the_two_schedules_differ_and_both_lower_the_loss() {
    let joint = run_steps(Schedule::Joint, 200);
    let block = run_steps(Schedule::BlockCoordinate, 200);
    assert_ne!(joint.members, block.members);
    let train = objects::data(OBJECTS, 10, 1);
    let model = objects::model(1, 3, 5);
    let engine = TrainEngine::new(&model, &train, OBJECTS, config(4))
        .unwrap()
        .with_validation(&train)
        .unwrap();
    let start = engine.validation_nlpd(&engine.init_state()).unwrap();
    for s in [&joint, &block] {
        let end = engine.validation_nlpd(s).unwrap();
        assert!(end < start - 0.3, "NLPD {start} -> {end}");
    }
}

#[test]
fn checkpoint_resume_equals_an_uninterrupted_run() {
    let train = objects::data(OBJECTS, 10, 1);
    let model = objects::model(1, 3, 5);
    let engine = TrainEngine::new(&model, &train, OBJECTS, config(4)).unwrap();
    let dir = std::env::temp_dir().join(format!("ofm-train-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("train.json");
    let straight = Runner::new(&engine)
        .max_steps(50)
        .run(engine.init_state())
        .unwrap()
        .state;
    // Interrupted at 20 (the checkpoint written at the end of that run), then resumed to 50.
    Runner::new(&engine)
        .max_steps(20)
        .checkpoint(&path, 10)
        .run(engine.init_state())
        .unwrap();
    let resumed = Runner::new(&engine)
        .max_steps(50)
        .resume(&path)
        .unwrap()
        .state;
    engine.check_state(&resumed).unwrap();
    assert_eq!(resumed, straight);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_non_finite_loss_is_rejected_and_names_the_member() {
    let mut train = objects::data(OBJECTS, 5, 1);
    // An outcome so large that the Gaussian NLL overflows to +inf in f64.
    train[3].outcome = 1e300;
    let model = objects::model(1, 2, 5);
    let engine = TrainEngine::new(&model, &train, OBJECTS, config(4)).unwrap();
    let before = engine.init_state();
    let err = Runner::new(&engine)
        .max_steps(200)
        .max_rejections(3)
        .run(before.clone())
        .unwrap_err();
    let text = err.to_string();
    assert!(text.contains("member"), "{text}");
}
