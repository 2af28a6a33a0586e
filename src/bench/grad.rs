//! `ofm bench-grad`: wall-clock cost of one full gradient pass (batched forward + adjoint with
//! respect to parameters and inputs) of the two built-in networks of the paper.

use ofm_dsl::network::{Batch, BatchGrads, GraphNet, IoDims, Mlp, Network, ObjectCount};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use std::hint::black_box;
use std::time::{Duration, Instant};

/// Throwing-network batch: 10 members × 16 transitions, as in one training step.
const THROWING_BATCH: usize = 160;
/// Stacking-network batch: towers of 5 blocks.
const STACKING_TOWERS: usize = 64;
/// Timed runs; the median is reported.
const RUNS: usize = 11;
/// Minimum duration of one timed run (calls are repeated until it is reached).
const RUN_TIME: Duration = Duration::from_millis(30);

/// Median microseconds per sample of `vjp_batch` (forward, cotangent, adjoint over parameters
/// and inputs) for the throwing MLP (16 → 64, latents re-injected, 2 globals, 2-d latent,
/// batch 160) and the stacking graph network (width 64, one round, 5-block towers, batch 64),
/// as `{"throwing_mlp_us_per_sample": x, "stacking_gnn_us_per_sample": y}`.
pub fn bench_grad() -> serde_json::Value {
    let mut rng = ChaCha8Rng::seed_from_u64(0);

    let mut throwing = Mlp::new([16, 64]).relu().reinject_latents();
    throwing
        .bind(&IoDims {
            globals: 2,
            object_features: 0,
            latent: 2,
            objects: ObjectCount::Exactly(1),
            outputs: 2,
        })
        .expect("the throwing network binds");
    let mut batch = Batch::for_dims(&throwing.io());
    for _ in 0..THROWING_BATCH {
        let g = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
        let l = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
        batch.push(&g, &[], &l);
    }
    let throwing_us = us_per_sample(&throwing, &batch, &mut rng);

    let mut stacking = GraphNet::above_to_below(64).rounds(1);
    stacking
        .bind(&IoDims {
            globals: 0,
            object_features: 6,
            latent: 3,
            objects: ObjectCount::Between { min: 2, max: 5 },
            outputs: 1,
        })
        .expect("the stacking network binds");
    let mut batch = Batch::for_dims(&stacking.io());
    for _ in 0..STACKING_TOWERS {
        let o: Vec<f64> = (0..5 * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let l: Vec<f64> = (0..5 * 3).map(|_| rng.random_range(-2.0..2.0)).collect();
        batch.push(&[], &o, &l);
    }
    let stacking_us = us_per_sample(&stacking, &batch, &mut rng);

    serde_json::json!({
        "throwing_mlp_us_per_sample": throwing_us,
        "stacking_gnn_us_per_sample": stacking_us,
    })
}

/// Median over [`RUNS`] timed runs (after a warm-up run) of the time per sample of one
/// `vjp_batch` call with a squared-error cotangent (`dL/dy = y`).
fn us_per_sample<N: Network>(net: &N, batch: &Batch, rng: &mut ChaCha8Rng) -> f64 {
    let params = net.init(rng);
    let mut grads = BatchGrads::zeros(params.len(), batch);
    let call = |grads: &mut BatchGrads| {
        net.vjp_batch(
            black_box(&params),
            black_box(batch),
            |y, d| d.copy_from_slice(y),
            grads,
        );
        black_box(&grads.params);
    };
    let mut times = Vec::with_capacity(RUNS);
    for run in 0..=RUNS {
        let start = Instant::now();
        let mut calls = 0u32;
        while start.elapsed() < RUN_TIME {
            call(&mut grads);
            calls += 1;
        }
        if run > 0 {
            let per_call = start.elapsed().as_secs_f64() / f64::from(calls);
            times.push(per_call * 1e6 / batch.len() as f64);
        }
    }
    times.sort_by(f64::total_cmp);
    times[RUNS / 2]
}
