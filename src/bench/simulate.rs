//! Throughput of the throwing simulator: wall-clock time per simulated throw.

use std::hint::black_box;
use std::time::Instant;

use ofm_domains::throwing::{Ball, HiddenProperties, Throw, ThrowError, ThrowSimulator};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use serde_json::{Value, json};

/// Timed passes over the throws; the median pass is reported.
const PASSES: usize = 3;

/// Simulates every throw once; returns (seconds, total steps, sum of distances).
fn pass(sim: &ThrowSimulator, inputs: &[(Ball, Throw)]) -> Result<(f64, usize, f64), ThrowError> {
    let start = Instant::now();
    let (mut steps, mut distance_sum) = (0, 0.0);
    for (ball, throw) in inputs {
        let outcome = sim.simulate(black_box(ball), black_box(throw))?;
        steps += outcome.steps;
        distance_sum += outcome.distance;
    }
    Ok((start.elapsed().as_secs_f64(), steps, distance_sum))
}

/// Single-threaded time per throw over `n` throws of random default-setting balls
/// ([`HiddenProperties::CodeVersion`]) with random throws, all drawn from `seed` beforehand:
/// `{"ms_per_throw": x, "throws": n, "threads": 1, "seed", "passes", "steps_per_throw",
/// "us_per_step", "mean_distance"}`.
///
/// After a warm-up over the first few throws, the `n` throws are simulated `PASSES` times
/// on the calling thread and the median pass is reported (the simulator is deterministic, so
/// every pass does identical work). The averages are `null` when `n` is 0, and an `"error"`
/// field replaces them if a simulation fails.
#[must_use]
pub fn bench_simulate(n: usize, seed: u64) -> Value {
    let sim = ThrowSimulator::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let inputs: Vec<(Ball, Throw)> = (0..n)
        .map(|_| {
            let ball = HiddenProperties::CodeVersion.sample_ball(&mut rng);
            (ball, Throw::random(&mut rng))
        })
        .collect();
    let result = pass(&sim, &inputs[..n.min(20)]).and_then(|_| {
        let mut passes = (0..PASSES)
            .map(|_| pass(&sim, &inputs))
            .collect::<Result<Vec<_>, _>>()?;
        passes.sort_by(|a, b| a.0.total_cmp(&b.0));
        Ok(passes[PASSES / 2])
    });
    let (seconds, steps, distance_sum) = match result {
        Ok(median) => median,
        Err(error) => {
            return json!({
                "ms_per_throw": null, "throws": n, "threads": 1, "seed": seed,
                "error": error.to_string(),
            });
        }
    };
    let per_throw = |total: f64| (n > 0).then(|| total / n as f64);
    json!({
        "ms_per_throw": per_throw(seconds * 1e3),
        "throws": n,
        "threads": 1,
        "seed": seed,
        "passes": PASSES,
        "steps_per_throw": per_throw(steps as f64),
        "us_per_step": (steps > 0).then(|| seconds * 1e6 / steps as f64),
        "mean_distance": per_throw(distance_sum),
    })
}
