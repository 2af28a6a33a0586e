//! `ofm bench smc-update`: one SMC update under the throwing ensemble.

use super::median_time;
use super::peak::Workload;
use super::train::{synthetic_throws, throwing_model};
use ofm_inference::ensemble_target::EnsembleTarget;
use ofm_inference::smc::{DiagonalGaussian, Ibis, MoveConfig};
use serde_json::{Value, json};

/// `{"ms_per_update": …}`: 1000 particles, the 10-member throwing ensemble, 20 past
/// observations; the update reweights by the 21st, resamples (forced, threshold 1) and applies
/// one random-walk MH move whose target is prior × likelihood of all 21 observations; with the
/// update's `f32` floor measured around it (`times_f32_floor`, see
/// [`Workload::timed_against_f32_floor`](super::peak::Workload::timed_against_f32_floor)).
pub fn bench_smc_update() -> Value {
    let model = throwing_model();
    let mut data = synthetic_throws(21, 1, 2);
    for t in &mut data {
        t.objects = vec![0];
    }
    let target = EnsembleTarget::new(&model, &data, 0).expect("valid data");
    let ibis = Ibis::new(DiagonalGaussian::standard(2))
        .particles(1000)
        .ess_threshold(1.0)
        .moves(MoveConfig::random_walk().with_moves(1));
    let mut state = ibis.init(&target, 3).expect("valid engine");
    for _ in 0..20 {
        ibis.update(&mut state, &target).expect("update");
    }
    let after_20 = state.clone();
    let mut report = Workload::SmcUpdate.timed_against_f32_floor("ms_per_update", || {
        // On a worker of the pool, as the `ofm` commands run.
        rayon::scope(|_| {
            median_time(|| {
                let mut s = after_20.clone();
                ibis.update(&mut s, &target).expect("update");
                std::hint::black_box(&s);
            })
        }) * 1e3
    });
    report["particles"] = json!(1000);
    report["members"] = json!(10);
    report["history"] = json!(20);
    report["threads"] = json!(rayon::current_num_threads());
    report
}
