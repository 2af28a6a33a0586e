//! The adaptation loop end to end on the toy problem of `common/toy.rs` (only some actions are
//! informative): information gain against random acquisition, SMC and VI learners against the
//! exact conjugate posterior, the no-latent baseline, the single-member case, gradient
//! refinement, and bit-identical runs for one and two threads.
//!
//! Every test uses fixed seeds; each tolerance is stated where it is used, with its reason.

mod common;

use common::{conjugate, toy::ToyEnv};
use ofm::dsl::prelude::*;
use ofm::inference::acquisition::{Belief, EntropySettings};
use ofm::inference::active::{
    AdaptationLoop, Environment, LatentInference, LatentLearner, Learner, LoopReport, LoopSettings,
    Strategy,
};
use ofm::inference::baseline::{EnsembleLearner, FineTuneSettings};
use ofm::inference::design::RefineSettings;
use ofm::inference::exact::LinearGaussian;

const SIGMA: f64 = 0.3;

fn settings(strategy: Strategy, seed: u64, budget: usize) -> LoopSettings {
    LoopSettings {
        budget,
        candidates: 20,
        strategy,
        entropy: EntropySettings {
            mc_draws: 64,
            pairwise_limit: 0,
        },
        refine: None,
        seed,
    }
}

/// The exact posterior of the toy model given the loop's data.
fn exact_posterior(report: &LoopReport<[f64; 2]>) -> ofm::inference::exact::ExactPosterior {
    LinearGaussian {
        sigma: SIGMA,
        actions: report.data.iter().map(|t| t.globals.clone()).collect(),
        outcomes: report.data.iter().map(|t| t.outcome).collect(),
    }
    .posterior()
}

/// One SMC run on the toy problem; the metric is the squared error of the belief's mean.
fn smc_run(strategy: Strategy, seed: u64, budget: usize) -> LoopReport<[f64; 2]> {
    let model = conjugate::model(2, SIGMA).unwrap();
    let mut env = ToyEnv::new(SIGMA, 0.15);
    let mut learner =
        LatentLearner::new(&model, 0, LatentInference::smc(400), seed + 1000).unwrap();
    AdaptationLoop::new(settings(strategy, seed, budget))
        .metric(|env: &mut ToyEnv, belief: &Belief<'_, _, _>, _rng| {
            let m = belief.latent_mean();
            Ok((m[0] - env.z[0]).powi(2) + (m[1] - env.z[1]).powi(2))
        })
        .run(&mut env, &mut learner)
        .unwrap()
}

#[test]
fn information_gain_reaches_the_accuracy_in_fewer_steps_than_random() {
    // Accuracy: the mean over 8 objects of the squared error of the posterior mean, below
    // 0.06. An informative action (|a| = 1.5, σ = 0.3) has precision 25 along a, so the
    // Bayes risk after k informative steps in spread directions is ≈ 0.16/k: information gain
    // (20 candidates per step, almost surely one informative) should get there in a few
    // steps; random acquisition (15 % informative) needs ~3 informative steps, ~20 on average,
    // and should not get there within the budget of 12. Measured: IG below 0.06 from step 4,
    // random still at 0.47 after step 12.
    let budget = 12;
    let seeds = 8;
    let mut curves = [vec![0.0; budget + 1], vec![0.0; budget + 1]];
    for seed in 0..seeds {
        let a = smc_run(Strategy::InformationGain, seed, budget);
        let b = smc_run(Strategy::Random, seed, budget);
        // Common random numbers across strategies: the same object and step-0 belief.
        assert_eq!(a.records[0], b.records[0]);
        // Information-gain steps report their score; random ones do not.
        assert!(a.records[1..].iter().all(|r| r.gain.is_some()));
        assert!(b.records[1..].iter().all(|r| r.gain.is_none()));
        for (curve, r) in curves.iter_mut().zip([&a, &b]) {
            for (c, rec) in curve.iter_mut().zip(&r.records) {
                *c += rec.metric.unwrap() / seeds as f64;
            }
        }
    }
    let reached = |c: &[f64]| c.iter().position(|&e| e < 0.06).unwrap_or(budget + 1);
    let (ig, random) = (reached(&curves[0]), reached(&curves[1]));
    assert!(
        ig <= 5 && ig < random,
        "IG reached at {ig}, random at {random}"
    );
}

#[test]
fn smc_and_warm_vi_learners_track_the_exact_posterior() {
    // SMC: IBIS with one update per acquisition; the belief after 8 steps against the exact
    // posterior of the data the loop collected. 400 particles with resample-move: allow 4
    // Monte Carlo standard errors with an effective sample size of N/4 (the conjugate oracle's
    // calibration).
    let r = smc_run(Strategy::InformationGain, 3, 8);
    let exact = exact_posterior(&r);
    let post = &r.records.last().unwrap().posterior;
    let var = exact.marginal_variance();
    for i in 0..2 {
        let se = (var[i] / 100.0).sqrt();
        assert!(
            (post.mean[i] - exact.mean[i]).abs() < 4.0 * se,
            "{post:?} vs {exact:?}"
        );
        assert!((post.variance[i] / var[i] - 1.0).abs() < 4.0 * (2.0f64 / 100.0).sqrt());
    }
    assert!(post.ess.is_some());
    // VI: each update warm-starts from the last q (100 + 50 Adam steps, not a refit from the
    // prior). Mean-field VI has the exact mean and variances 1/Λ_ii; over loop seeds 0..6 the
    // optimiser's residual error was measured below 0.08 s.d. on the means and 7 % on the
    // variances: allow 0.25 s.d. and 20 %.
    let model = conjugate::model(2, SIGMA).unwrap();
    let mut env = ToyEnv::new(SIGMA, 0.15);
    let mut learner = LatentLearner::new(&model, 0, LatentInference::vi(100), 0).unwrap();
    let r = AdaptationLoop::new(settings(Strategy::InformationGain, 3, 8))
        .run(&mut env, &mut learner)
        .unwrap();
    let exact = exact_posterior(&r);
    let q = learner.q().unwrap();
    let mf = exact.mean_field_variance();
    for i in 0..2 {
        assert!(
            (q.mean()[i] - exact.mean[i]).abs() < 0.25 * mf[i].sqrt(),
            "{q:?} vs {exact:?}"
        );
        assert!(
            (q.variance()[i] / mf[i] - 1.0).abs() < 0.2,
            "{q:?} vs {mf:?}"
        );
    }
    assert_eq!(learner.n_observed(), 8);
    // The prior is the step-0 belief.
    assert_eq!(r.records[0].posterior.mean, vec![0.0, 0.0]);
}

type Baseline = Model<Mlp, Gaussian>;

fn baseline_model(members: usize) -> Baseline {
    Model::builder()
        .objects(Latents::none())
        .observed(Features::new(&["a0", "a1"]))
        .dynamics(Ensemble::of(members, Mlp::new([8]).tanh()))
        .outcome(Gaussian::fixed(SIGMA))
        .seed(5)
        .build()
        .unwrap()
}

fn baseline_run(members: usize, seed: u64) -> (LoopReport<[f64; 2]>, Baseline, Baseline) {
    let model = baseline_model(members);
    let mut env = ToyEnv::new(SIGMA, 0.15);
    let mut learner = EnsembleLearner::new(model.clone(), 0, FineTuneSettings::default()).unwrap();
    let r = AdaptationLoop::new(settings(Strategy::InformationGain, seed, 4))
        .run(&mut env, &mut learner)
        .unwrap();
    (r, model, learner.model().clone())
}

/// Mean negative log predictive density of `data` under a model's ensemble mixture.
fn nlpd(model: &Baseline, data: &[Transition]) -> f64 {
    let belief = Belief::ensemble(model, 0).unwrap();
    data.iter()
        .map(|t| -belief.predictive(t).unwrap().log_density(t.outcome))
        .sum::<f64>()
        / data.len() as f64
}

#[test]
fn the_no_latent_baseline_has_no_latents_and_fine_tunes_weights_only() {
    let (r, before, after) = baseline_run(3, 2);
    // Saved and reloaded, the model still has zero latent dimensions.
    for m in [&before, &after] {
        let json = m.to_json();
        assert!(json.contains("\"latent_dim\":0"), "{json}");
        let loaded = Baseline::from_json(&json).unwrap();
        assert_eq!(loaded.latent_dim(), 0);
        assert_eq!(loaded.prior().dim(), 0);
        assert_eq!(&loaded, m);
    }
    // Fine-tuning changed every member's weights and nothing else.
    for k in 0..3 {
        assert_ne!(before.member_params(k), after.member_params(k));
    }
    let members: Vec<Vec<f64>> = (0..3).map(|k| before.member_params(k).to_vec()).collect();
    assert_eq!(after.clone().with_members(members).unwrap(), before);
    // It learned from the new object's data.
    assert!(nlpd(&after, &r.data) < nlpd(&before, &r.data));
    // It acquires by ensemble disagreement, which is positive for distinct members, and reports
    // no latent posterior.
    for rec in &r.records[1..] {
        assert!(rec.gain.unwrap().estimate > 0.0);
        assert!(rec.posterior.mean.is_empty() && rec.posterior.ess.is_none());
    }
    // A latent model is refused.
    let latent = conjugate::model(2, SIGMA).unwrap();
    assert!(EnsembleLearner::new(latent, 0, FineTuneSettings::default()).is_err());
}

#[test]
fn single_member_models_run_through_the_loop() {
    // The no-latent baseline with one member: no disagreement, every score exactly 0 (not NaN),
    // and the loop still runs.
    let (r, _, _) = baseline_run(1, 4);
    assert_eq!(r.records.len(), 5);
    for rec in &r.records[1..] {
        let g = rec.gain.unwrap();
        assert_eq!((g.estimate, g.upper), (0.0, 0.0));
    }
    // A latent model with one member (the M = 1 ablation) is the toy model itself: its scores
    // are positive and finite (checked in the other tests); here, with a Bernoulli head.
    let model = Model::builder()
        .objects(Latents::per_object(2))
        .observed(Features::new(&["a0", "a1"]))
        .dynamics(Ensemble::of(1, conjugate::DotProduct { dim: 2 }))
        .outcome(Bernoulli::logits())
        .build()
        .unwrap();
    let mut env = BinaryToy(ToyEnv::new(SIGMA, 0.5));
    let mut learner = LatentLearner::new(&model, 0, LatentInference::smc(200), 1).unwrap();
    let r = AdaptationLoop::new(settings(Strategy::InformationGain, 1, 4))
        .run(&mut env, &mut learner)
        .unwrap();
    for rec in &r.records[1..] {
        let g = rec.gain.unwrap();
        assert!(g.estimate > 0.0 && g.estimate.is_finite());
        assert_eq!(g.std_error, 0.0);
        assert!(rec.outcome == Some(0.0) || rec.outcome == Some(1.0));
    }
}

/// The toy problem with a binary outcome: y = 1 iff a · z + σ ε > 0.
#[derive(Clone, Debug)]
struct BinaryToy(ToyEnv);

impl Environment for BinaryToy {
    type Action = [f64; 2];
    fn reset(&mut self, rng: &mut rand::rngs::ChaCha8Rng) {
        self.0.reset(rng)
    }
    fn candidates(&self, n: usize, rng: &mut rand::rngs::ChaCha8Rng) -> Vec<[f64; 2]> {
        self.0.candidates(n, rng)
    }
    fn transition(&self, a: &[f64; 2]) -> Transition {
        Environment::transition(&self.0, a)
    }
    fn execute(&mut self, a: &[f64; 2], rng: &mut rand::rngs::ChaCha8Rng) -> f64 {
        if self.0.execute(a, rng) > 0.0 {
            1.0
        } else {
            0.0
        }
    }
    fn new_object(&self) -> usize {
        0
    }
}

#[test]
fn gradient_refinement_in_the_loop_improves_on_the_candidates() {
    let model = conjugate::model(2, SIGMA).unwrap();
    let mut env = ToyEnv::new(SIGMA, 0.15);
    let mut learner = LatentLearner::new(&model, 0, LatentInference::smc(300), 2).unwrap();
    let mut s = settings(Strategy::InformationGain, 2, 3);
    s.refine = Some(RefineSettings {
        top: 2,
        steps: 8,
        ..RefineSettings::default()
    });
    let refined = AdaptationLoop::new(s)
        .run_refined(&mut env, &mut learner)
        .unwrap();
    // The best candidate is at most |a| = 1.5 inside the box [−1.5, 1.5]²; the box's corners
    // carry more information, so refinement always finds a better action.
    for rec in &refined.records[1..] {
        assert!(rec.refined);
        let a = rec.action.unwrap();
        assert!(a[0].hypot(a[1]) > 1.5, "{a:?}");
    }
}

fn run_everything() -> String {
    let model = conjugate::model(2, SIGMA).unwrap();
    let smc = smc_run(Strategy::InformationGain, 6, 4);
    let mut env = ToyEnv::new(SIGMA, 0.15);
    let mut vi = LatentLearner::new(&model, 0, LatentInference::vi(40), 0).unwrap();
    let vi = AdaptationLoop::new(settings(Strategy::Random, 6, 3))
        .run(&mut env, &mut vi)
        .unwrap();
    let mut s = settings(Strategy::InformationGain, 6, 2);
    s.refine = Some(RefineSettings {
        top: 2,
        steps: 4,
        ..RefineSettings::default()
    });
    let mut learner = LatentLearner::new(&model, 0, LatentInference::smc(300), 6).unwrap();
    let refined = AdaptationLoop::new(s)
        .run_refined(&mut env, &mut learner)
        .unwrap();
    let (baseline, _, tuned) = baseline_run(3, 6);
    serde_json::to_string(&(smc, vi, refined, baseline, tuned.to_json())).unwrap()
}

#[test]
fn the_adaptation_loop_is_bit_identical_for_one_and_two_threads() {
    let pool = |k| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(k)
            .build()
            .unwrap()
    };
    let one = pool(1).install(run_everything);
    let two = pool(2).install(run_everything);
    assert!(one == two, "runs differ between 1 and 2 threads");
    // And the same seed reproduces the run.
    assert!(one == pool(2).install(run_everything));
}
