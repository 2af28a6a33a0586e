//! Throughput of the stacking stability checks: the closed form and the rapier3d simulation.

use std::hint::black_box;
use std::time::{Duration, Instant};

use ofm_domains::stacking::rapier_check::{RapierConfig, simulate};
use ofm_domains::stacking::{
    BlockDistribution, BlockSet, Tower, TowerConfig, analyze, sample_tower,
};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use serde_json::{Value, json};

/// Towers in the benchmark pool (random 2–5-block towers of DESIGN §5.2, not filtered).
const POOL: usize = 256;

/// Runs `f` over the pool, cycling, until at least `budget` has elapsed; returns calls per
/// second.
fn rate(pool: &[Tower], budget: Duration, mut f: impl FnMut(&Tower)) -> f64 {
    let start = Instant::now();
    let mut calls = 0usize;
    while start.elapsed() < budget || calls < pool.len() {
        f(&pool[calls % pool.len()]);
        calls += 1;
    }
    calls as f64 / start.elapsed().as_secs_f64()
}

/// Single-threaded checks per second on random towers drawn from `seed`:
/// `{"closed_form_checks_per_s": x, "rapier_checks_per_s": y}`.
///
/// A rapier check is one full [`simulate`] with default settings (1/240 s steps, 4 substeps,
/// up to 1.5 s, stopping at the detected fall), so its rate depends on the share of stable
/// towers (~15 % of this distribution), which run the whole duration.
pub fn bench_stability(seed: u64) -> Value {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pool: Vec<Tower> = match BlockSet::sample(50, &BlockDistribution::default(), &mut rng) {
        Ok(set) => (0..POOL)
            .filter_map(|_| sample_tower(&set, &TowerConfig::default(), &mut rng).ok())
            .map(|(_, t)| t)
            .collect(),
        Err(_) => Vec::new(),
    };
    if pool.is_empty() {
        return json!({"closed_form_checks_per_s": null, "rapier_checks_per_s": null});
    }
    let closed = rate(&pool, Duration::from_millis(300), |t| {
        black_box(analyze(black_box(t)));
    });
    let cfg = RapierConfig::default();
    let rapier = rate(&pool, Duration::from_secs(1), |t| {
        // Default settings are valid and nominal towers cannot diverge; a failure would only
        // make this one call cheaper, so it is not treated specially.
        let _ = black_box(simulate(black_box(t), &cfg));
    });
    json!({"closed_form_checks_per_s": closed, "rapier_checks_per_s": rapier})
}
