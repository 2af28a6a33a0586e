//! `ofm bench peak`: this machine's measured f64 and f32 multiply–add throughput, and the
//! arithmetic floor it puts under `bench train-step` and `bench smc-update`.
//!
//! The floor is the benchmarked computation's multiply–add count divided by the measured peak of
//! all threads: no implementation of the same arithmetic in that precision can be faster on this
//! machine. For the SMC update it is given both for the plain computation (every forward pass in
//! full, f64) and for the dense latent-grid pass in f32. The pass ofm runs also skips the ReLUs
//! that keep their sign over a chunk of nearby particles, work that depends on the particles, so
//! the update can run below that floor: there the ratio compares with the dense pass.

use super::train::throwing_model;
use ofm_dsl::network::Network;
use serde_json::{Value, json};
use std::time::Instant;

/// Independent accumulator chains: enough to cover the FMA latency × ports of current cores,
/// and few enough to stay in registers (12 vectors of the 16 AVX2 has).
const CHAINS: usize = 12;

/// `iters` rounds of `CHAINS` independent f64 and f32 vector multiply–adds in the widest
/// vectors of this CPU, by pulp's run-time dispatch (as the kernels are): one vector per chain,
/// so that the chains stay in registers on AVX2's 16 as on AVX-512's 32.
struct FmaChains {
    iters: u64,
    x: f64,
    f32: bool,
}

impl pulp::WithSimd for FmaChains {
    /// A value that depends on every chain (so that none is optimised away) and the lanes per
    /// vector.
    type Output = (f64, u64);

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> (f64, u64) {
        if self.f32 {
            let (b, c) = (simd.splat_f32s(self.x as f32), simd.splat_f32s(0.999));
            let mut acc = [simd.splat_f32s(0.0); CHAINS];
            for _ in 0..self.iters {
                for a in acc.iter_mut() {
                    *a = simd.mul_add_f32s(*a, b, c);
                }
            }
            let sum = acc.iter().map(|&a| simd.reduce_sum_f32s(a) as f64).sum();
            (sum, S::F32_LANES as u64)
        } else {
            let (b, c) = (simd.splat_f64s(self.x), simd.splat_f64s(0.999));
            let mut acc = [simd.splat_f64s(0.0); CHAINS];
            for _ in 0..self.iters {
                for a in acc.iter_mut() {
                    *a = simd.mul_add_f64s(*a, b, c);
                }
            }
            let sum = acc.iter().map(|&a| simd.reduce_sum_f64s(a)).sum();
            (sum, S::F64_LANES as u64)
        }
    }
}

/// FLOP/s (2 per FMA, in GFLOP/s) of one run of [`FmaChains`].
fn fma_rate(iters: u64, f32: bool) -> f64 {
    let t = Instant::now();
    let (value, lanes) = pulp::Arch::new().dispatch(FmaChains {
        iters,
        x: std::hint::black_box(0.5),
        f32,
    });
    std::hint::black_box(value);
    (iters * CHAINS as u64 * lanes * 2) as f64 / t.elapsed().as_secs_f64() * 1e-9
}

/// Sustained f64 and f32 FLOP/s (2 per FMA) of one thread, each the median of 5 runs of ~0.1 s.
fn gflops_per_thread() -> (f64, f64) {
    let iters = 20_000_000u64;
    let median = |run: &dyn Fn() -> f64| {
        let mut rates: Vec<f64> = (0..5).map(|_| run()).collect();
        rates.sort_by(f64::total_cmp);
        rates[2]
    };
    let f64_rate = median(&|| fma_rate(iters, false));
    let f32_rate = median(&|| fma_rate(iters, true));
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

/// Multiply–adds per (particle, observation) pair of the dense latent-grid pass: only the
/// weights on the previous hidden layer are per pair (the first layer's and the latent columns'
/// terms are computed once per observation or per particle). The pass SMC runs also skips the
/// first layer's ReLUs that keep their sign over a chunk of particles, which this count, fixed
/// by the network's shape, does not see: the update can run under the floor it implies.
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

/// Multiply–add rates (GFLOP/s) measured on this machine now.
#[derive(Clone, Copy, Debug)]
pub struct Peak {
    pub per_thread: f64,
    pub per_thread_f32: f64,
    pub all_threads: f64,
    pub all_threads_f32: f64,
}

impl Peak {
    /// Measures one thread, then every thread of the pool at once (so that shared clocks and
    /// caches are loaded as in the benchmarks); about a second.
    pub fn measure() -> Self {
        let (per_thread, per_thread_f32) = gflops_per_thread();
        let rates = rayon::broadcast(|_| gflops_per_thread());
        Peak {
            per_thread,
            per_thread_f32,
            all_threads: rates.iter().map(|r| r.0).sum(),
            all_threads_f32: rates.iter().map(|r| r.1).sum(),
        }
    }
}

/// FLOPs (2 per multiply–add) of `bench train-step`'s step: a forward pass, the weight gradient
/// and the input gradient (each one multiply–add per weight) for 10 members × 16 data × 10
/// latent samples.
fn train_step_flops() -> f64 {
    (2 * 3 * macs_per_forward() * 10 * 16 * 10) as f64
}

/// FLOPs of `bench smc-update`'s update in the dense latent-grid pass: 1000 particles × 10
/// members × (1 new observation + a move over all 21).
fn smc_update_grid_flops() -> f64 {
    (2 * macs_per_grid_pair() * 1000 * 10 * (1 + 21)) as f64
}

/// The time (ms) of `flops` at `gflops`.
fn floor_ms(flops: f64, gflops: f64) -> f64 {
    flops / (gflops * 1e9) * 1e3
}

/// An engine benchmark that reports its arithmetic floor.
#[derive(Clone, Copy, Debug)]
pub enum Workload {
    TrainStep,
    SmcUpdate,
}

impl Workload {
    /// FLOPs of the computation as ofm runs it (for the SMC update, as if no ReLU were skipped).
    fn flops(self) -> f64 {
        match self {
            Workload::TrainStep => train_step_flops(),
            Workload::SmcUpdate => smc_update_grid_flops(),
        }
    }

    /// Runs `timed` (which returns its ms, reported under `key`) between two measurements of
    /// this machine's `f32` peak, and reports the time against the floor the workload's FLOPs
    /// put under it at their mean: a figure that moves less than the milliseconds with this
    /// virtual machine's speed (the peak loop does not feel every slowdown the benchmarks do).
    pub fn timed_against_f32_floor(self, key: &str, timed: impl FnOnce() -> f64) -> Value {
        let before = Peak::measure().all_threads_f32;
        let ms = timed();
        let after = Peak::measure().all_threads_f32;
        let floor = floor_ms(self.flops(), (before + after) / 2.0);
        let mut report = json!({
            "f32_floor_ms": floor,
            "times_f32_floor": ms / floor,
            "gflops_f32_all_threads_before": before,
            "gflops_f32_all_threads_after": after,
        });
        report[key] = json!(ms);
        report
    }
}

/// `{"gflops_per_thread", "gflops_all_threads", "train_step_floor_ms", "smc_update_floor_ms", …}`.
pub fn bench_peak() -> Value {
    let peak = Peak::measure();
    let forward = macs_per_forward();
    let grid_pair = macs_per_grid_pair();
    let train_flops = train_step_flops();
    // The plain SMC update: every forward pass in full.
    let smc_flops = (2 * forward * 1000 * 10 * (1 + 21)) as f64;
    let smc_grid_flops = smc_update_grid_flops();
    json!({
        "gflops_per_thread": peak.per_thread,
        "gflops_all_threads": peak.all_threads,
        "gflops_f32_per_thread": peak.per_thread_f32,
        "gflops_f32_all_threads": peak.all_threads_f32,
        "threads": rayon::current_num_threads(),
        "throwing_forward_macs": forward,
        "train_step_mflop": train_flops * 1e-6,
        "train_step_floor_ms": floor_ms(train_flops, peak.all_threads),
        // The throwing model program trains in f32 (`Mlp::gradient_precision`).
        "train_step_f32_floor_ms": floor_ms(train_flops, peak.all_threads_f32),
        "smc_update_mflop": smc_flops * 1e-6,
        "smc_update_floor_ms": floor_ms(smc_flops, peak.all_threads),
        "smc_grid_pair_macs": grid_pair,
        "smc_update_grid_mflop": smc_grid_flops * 1e-6,
        "smc_update_grid_f32_floor_ms": floor_ms(smc_grid_flops, peak.all_threads_f32),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The FLOP counts behind the floors: the step (1348 multiply–adds per forward pass,
    /// three passes' worth per sample, 1600 samples) and the grid pass's 1152 per pair over
    /// 220,000 pairs.
    #[test]
    fn floors_count_the_benchmarked_arithmetic() {
        assert_eq!(macs_per_forward(), 1348);
        assert_eq!(macs_per_grid_pair(), 1152);
        assert_eq!(Workload::TrainStep.flops(), 12_940_800.0);
        assert_eq!(Workload::SmcUpdate.flops(), 506_880_000.0);
        assert_eq!(floor_ms(1e9, 100.0), 10.0);
    }
}
