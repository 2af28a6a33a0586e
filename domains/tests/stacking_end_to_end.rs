//! End-to-end at reduced size: train the stacking model program on 40 blocks × 1600 towers; on
//! held-out towers of the same blocks its stability accuracy clearly beats the same ensemble
//! without latents (which cannot know the hidden centres of mass).
//!
//! (With 10 blocks × 200 training towers — about 270 labelled subtowers for a ~20k-parameter
//! network — neither model had learnt the geometry: latent 0.76 vs no-latent 0.75 held-out
//! accuracy. With 10 blocks × 1000 towers both learn it, but 10 blocks are told apart by their
//! dimensions, so the no-latent network stores each one's centre of mass in its weights
//! (0.888 vs 0.873). Many blocks are needed for the comparison to be about the latents.)

use ofm_domains::stacking::model::{self, no_latent_model, stacking_model};
use ofm_domains::stacking::{StackingConfig, StackingDataset};
use ofm_dsl::prelude::*;
use ofm_inference::optim::Adam;
use ofm_inference::predictive::{WeightedLatents, predictive};
use ofm_inference::train::{TrainConfig, train};

fn accuracy<N: Network, L: Likelihood>(m: &Model<N, L>, held_out: &[Transition]) -> f64 {
    let d = m.latent_dim();
    let correct = held_out
        .iter()
        .filter(|t| {
            // Every object is a training block: the predictive uses its own posterior; the
            // "new object" slot is unused (id usize::MAX), so only posterior means enter.
            let mix = predictive(m, t, usize::MAX, &WeightedLatents::uniform(d, vec![0.0; d]))
                .expect("held-out towers use training blocks");
            (mix.prob() > 0.5) == (t.outcome == 1.0)
        })
        .count();
    correct as f64 / held_out.len() as f64
}

#[test]
fn latent_model_beats_no_latent_model_on_held_out_towers() {
    let config = StackingConfig {
        n_blocks: 40,
        n_towers: 2000,
        ..StackingConfig::default()
    };
    let ds = StackingDataset::generate(&config, 4).unwrap();
    let all = model::transitions(&ds);
    // Towers 0..1600 train, 1600..2000 are held out (same blocks, new towers).
    let (train_data, held_out): (Vec<_>, Vec<_>) =
        ds.data.iter().zip(all).partition(|(d, _)| d.tower < 1600);
    let train_data: Vec<Transition> = train_data.into_iter().map(|(_, t)| t).collect();
    let held_out: Vec<Transition> = held_out.into_iter().map(|(_, t)| t).collect();
    let norm = model::normalisation(&train_data);
    let cfg = TrainConfig {
        batch_size: 32,
        latent_samples: 4,
        theta_optimizer: Adam::with_lr(2e-3).unwrap(),
        latent_optimizer: Adam::with_lr(3e-2).unwrap(),
        seed: 1,
        ..TrainConfig::default()
    };
    let mut with = stacking_model(3, 2).unwrap();
    with.set_normalisation(norm.clone()).unwrap();
    let with = train(&with, &train_data, 40, cfg.clone(), 2000).unwrap();
    let mut without = no_latent_model(3, 2).unwrap();
    without.set_normalisation(norm).unwrap();
    let without = train(&without, &train_data, 40, cfg, 2000).unwrap();
    let (a_with, a_without) = (accuracy(&with, &held_out), accuracy(&without, &held_out));
    let base = held_out.iter().filter(|t| t.outcome == 1.0).count() as f64 / held_out.len() as f64;
    eprintln!(
        "held-out accuracy: latent {a_with:.3}, no latent {a_without:.3}, base rate {base:.3}"
    );
    // Fixed seeds; on ~500 held-out subtowers one accuracy has a standard error of about 0.02,
    // so a 0.05 gap is well beyond sampling noise of the held-out set.
    assert!(
        a_with >= a_without + 0.05,
        "latent {a_with} vs no-latent {a_without}"
    );
    // Measured 0.871 vs 0.762 (base rate 0.386): the margins leave room for rounding changes
    // in the network kernels, not for a model that ignores its latents.
    assert!(
        a_with >= 0.83,
        "latent accuracy {a_with} (base rate {base})"
    );
}
