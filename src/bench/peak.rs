//! `ofm bench peak`: this machine's measured f64 and f32 multiply–add throughput, and the
//! arithmetic floor it puts under `bench train-step` and `bench smc-update`.
//!
//! The floor is the benchmarked computation's multiply–add count divided by the measured peak of
//! all threads: no implementation of the same arithmetic in that precision can be faster on this
//! machine. For the SMC update it is given both for the plain computation (every forward pass in
//! full, f64) and for the one ofm runs (the latent-grid pass in f32).

use super::train::throwing_model;
use ofm_dsl::network::Network;
use serde_json::{Value, json};
use std::time::Instant;

/// Independent accumulator chains: enough to cover the FMA latency × ports of current cores.
const CHAINS: usize = 12;

/// `iters` rounds of `CHAINS × 8` independent f64 fused multiply–adds (one 512-bit vector per
/// chain); returns a value that depends on all of them so that none is optimised away.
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

/// [`fma_chains`] in f32: 16 lanes per vector.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn fma_chains_f32(iters: u64, x: f32) -> f32 {
    let mut acc = [[0.0f32; 16]; CHAINS];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.map(|v| v.mul_add(x, 0.999));
        }
    }
    acc.iter().flatten().sum()
}

/// Sustained f64 and f32 FLOP/s (2 per FMA) of one thread, each the median of 5 runs of ~0.1 s.
fn gflops_per_thread() -> (f64, f64) {
    let iters = 20_000_000u64;
    let median = |run: &dyn Fn() -> f64| {
        let mut rates: Vec<f64> = (0..5).map(|_| run()).collect();
        rates.sort_by(f64::total_cmp);
        rates[2]
    };
    let f64_rate = median(&|| {
        let t = Instant::now();
        std::hint::black_box(fma_chains(iters, std::hint::black_box(0.5)));
        (iters * CHAINS as u64 * 8 * 2) as f64 / t.elapsed().as_secs_f64() * 1e-9
    });
    let f32_rate = median(&|| {
        let t = Instant::now();
        std::hint::black_box(fma_chains_f32(iters, std::hint::black_box(0.5)));
        (iters * CHAINS as u64 * 16 * 2) as f64 / t.elapsed().as_secs_f64() * 1e-9
    });
    (f64_rate, f32_rate)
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

/// Multiply–adds per (particle, observation) pair of the latent-grid pass that SMC runs: only
/// the weights on the previous hidden layer are per pair (the first layer's and the latent
/// columns' terms are computed once per observation or per particle).
fn macs_per_grid_pair() -> usize {
    let model = throwing_model();
    let widths: Vec<usize> = model
        .net()
        .hidden()
        .iter()
        .copied()
        .chain([model.net().io().outputs])
        .collect();
    widths.windows(2).map(|w| w[0] * w[1]).sum()
}

/// `{"gflops_per_thread", "gflops_all_threads", "train_step_floor_ms", "smc_update_floor_ms", …}`.
pub fn bench_peak() -> Value {
    let (per_thread, per_thread_f32) = gflops_per_thread();
    let threads = rayon::current_num_threads();
    // Every thread of the pool at once, so that shared clocks and caches are loaded as in the
    // benchmarks.
    let rates = rayon::broadcast(|_| gflops_per_thread());
    let all: f64 = rates.iter().map(|r| r.0).sum();
    let all_f32: f64 = rates.iter().map(|r| r.1).sum();
    let forward = macs_per_forward();
    let grid_pair = macs_per_grid_pair();
    // A training sample costs a forward pass, the weight gradient and the input gradient
    // (each one multiply–add per weight); the step has 10 members × 16 data × 10 latent samples.
    let train_flops = (2 * 3 * forward * 10 * 16 * 10) as f64;
    // The SMC update: 1000 particles × 10 members × (1 new observation + a move over all 21).
    let smc_flops = (2 * forward * 1000 * 10 * (1 + 21)) as f64;
    // The same update as ofm computes it (the grid pass, in f32 for the throwing program).
    let smc_grid_flops = (2 * grid_pair * 1000 * 10 * (1 + 21)) as f64;
    json!({
        "gflops_per_thread": per_thread,
        "gflops_all_threads": all,
        "gflops_f32_per_thread": per_thread_f32,
        "gflops_f32_all_threads": all_f32,
        "threads": threads,
        "throwing_forward_macs": forward,
        "train_step_mflop": train_flops * 1e-6,
        "train_step_floor_ms": train_flops / (all * 1e9) * 1e3,
        // The throwing model program trains in f32 (`Mlp::gradient_precision`).
        "train_step_f32_floor_ms": train_flops / (all_f32 * 1e9) * 1e3,
        "smc_update_mflop": smc_flops * 1e-6,
        "smc_update_floor_ms": smc_flops / (all * 1e9) * 1e3,
        "smc_grid_pair_macs": grid_pair,
        "smc_update_grid_mflop": smc_grid_flops * 1e-6,
        "smc_update_grid_f32_floor_ms": smc_grid_flops / (all_f32 * 1e9) * 1e3,
    })
}
