//! `ofm bench peak`: this machine's measured f64 multiply–add throughput, and the arithmetic
//! floor it puts under `bench train-step` and `bench smc-update`.
//!
//! The floor is the benchmarked computation's multiply–add count divided by the measured peak of
//! all threads: no implementation of the same arithmetic in f64 can be faster on this machine.

use super::train::throwing_model;
use ofm_dsl::network::Network;
use serde_json::{Value, json};
use std::time::Instant;

/// Independent accumulator chains: enough to cover the FMA latency × ports of current cores.
const CHAINS: usize = 12;

/// `iters` rounds of `CHAINS × 8` independent fused multiply–adds; returns a value that depends
/// on all of them so that none is optimised away.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn fma_chains(iters: u64, x: f64) -> f64 {
    let mut acc = [[0.0f64; 8]; CHAINS];
    let b = [x; 8];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            for l in 0..8 {
                a[l] = a[l].mul_add(b[l], 0.999);
            }
        }
    }
    acc.iter().flatten().sum()
}

/// Sustained f64 FLOP/s (2 per FMA) of one thread, the median of 5 runs of ~0.1 s.
fn gflops_per_thread() -> f64 {
    let iters = 20_000_000u64;
    let mut rates: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(fma_chains(iters, std::hint::black_box(0.5)));
            (iters * CHAINS as u64 * 8 * 2) as f64 / t.elapsed().as_secs_f64() * 1e-9
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    rates[2]
}

/// Multiply–adds of one forward pass of the throwing network for one sample: the sum of its
/// weight-matrix sizes.
fn macs_per_forward() -> usize {
    throwing_model()
        .net()
        .layout()
        .blocks
        .iter()
        .filter(|b| b.name.ends_with(".weight"))
        .map(|b| b.shape.0 * b.shape.1)
        .sum()
}

/// `{"gflops_per_thread", "gflops_all_threads", "train_step_floor_ms", "smc_update_floor_ms", …}`.
pub fn bench_peak() -> Value {
    let per_thread = gflops_per_thread();
    let threads = rayon::current_num_threads();
    // Every thread of the pool at once, so that shared clocks and caches are loaded as in the
    // benchmarks.
    let all: f64 = rayon::broadcast(|_| gflops_per_thread()).iter().sum();
    let forward = macs_per_forward();
    // A training sample costs a forward pass, the weight gradient and the input gradient
    // (each one multiply–add per weight); the step has 10 members × 16 data × 10 latent samples.
    let train_flops = (2 * 3 * forward * 10 * 16 * 10) as f64;
    // The SMC update: 1000 particles × 10 members × (1 new observation + a move over all 21).
    let smc_flops = (2 * forward * 1000 * 10 * (1 + 21)) as f64;
    json!({
        "gflops_per_thread": per_thread,
        "gflops_all_threads": all,
        "threads": threads,
        "throwing_forward_macs": forward,
        "train_step_mflop": train_flops * 1e-6,
        "train_step_floor_ms": train_flops / (all * 1e9) * 1e3,
        "smc_update_mflop": smc_flops * 1e-6,
        "smc_update_floor_ms": smc_flops / (all * 1e9) * 1e3,
    })
}
