//! `ofm bench …`: release-mode benchmarks printing JSON. Each figure is the median of repeated
//! runs after a warm-up.

pub mod grad;
pub mod peak;
pub mod simulate;
pub mod smc;
pub mod stability;
pub mod train;

use std::time::{Duration, Instant};

/// Median wall time (s) of `f` over batches filling ≥ 30 ms each, 11 batches after a warm-up.
pub fn median_time(mut f: impl FnMut()) -> f64 {
    let warm = Instant::now();
    let mut calls = 0u64;
    while warm.elapsed() < Duration::from_millis(100) || calls < 3 {
        f();
        calls += 1;
    }
    let per_call = warm.elapsed().as_secs_f64() / calls as f64;
    let reps = ((0.03 / per_call).ceil() as u64).max(1);
    let mut times: Vec<f64> = (0..11)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                f();
            }
            t.elapsed().as_secs_f64() / reps as f64
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[5]
}
