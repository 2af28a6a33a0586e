//! Oracle tests of VI and SMC adaptation on conjugate models declared through the DSL: the
//! linear-Gaussian model (closed-form posterior and evidence) and a Bernoulli-logit model with a
//! 1-d latent (numerical quadrature).

mod common;

use common::conjugate;
use ofm::dsl::prelude::*;
use ofm::inference::adapt::{SmcSettings, ViSettings, adapt_smc, adapt_vi, particles_of};
use ofm::inference::exact::LinearGaussian;

fn problem() -> LinearGaussian {
    conjugate::generate(2, 20, 0.5, 7)
}

/// The exact ELBO of q = N(m, diag s²) for the linear-Gaussian model.
fn exact_elbo(p: &LinearGaussian, q: &DiagNormal) -> f64 {
    let s2 = p.sigma * p.sigma;
    let mut e = 0.0;
    for (a, &y) in p.actions.iter().zip(&p.outcomes) {
        let mean: f64 = a.iter().zip(q.mean()).map(|(a, m)| a * m).sum();
        let var: f64 = a.iter().zip(q.variance()).map(|(a, v)| a * a * v).sum();
        e += -0.5 * ((y - mean).powi(2) + var) / s2 - 0.5 * (2.0 * std::f64::consts::PI * s2).ln();
    }
    e - q.kl(&DiagNormal::standard(q.dim())).unwrap()
}

#[test]
fn vi_recovers_the_mean_field_optimum_and_its_elbo_bounds_the_evidence() {
    let p = problem();
    let exact = p.posterior();
    let model = conjugate::model(2, p.sigma).unwrap();
    let data = conjugate::transitions(&p);
    let settings = ViSettings {
        steps: 2000,
        anneal_steps: 1000,
        ..ViSettings::default()
    };
    let (q, _) = adapt_vi(&model, &data, 0, &settings, None).unwrap();
    let sd = exact.marginal_variance();
    let mf = exact.mean_field_variance();
    for i in 0..2 {
        // Mean-field VI has the exact mean; the only error is the stochastic optimiser's
        // residual noise after annealing, measured at < 0.05 s.d. over seeds 0..3: allow 0.15.
        assert!(
            (q.mean()[i] - exact.mean[i]).abs() < 0.15 * sd[i].sqrt(),
            "mean {i}: {} vs {}",
            q.mean()[i],
            exact.mean[i]
        );
        // Variances 1/Λ_ii (smaller than the marginals: the actions correlate); 10 % allows
        // for the same optimiser noise on log σ.
        assert!(
            (q.variance()[i] / mf[i] - 1.0).abs() < 0.1,
            "var {i}: {} vs {}",
            q.variance()[i],
            mf[i]
        );
        assert!(mf[i] < sd[i]);
    }
    let elbo = exact_elbo(&p, &q);
    assert!(
        elbo <= exact.log_evidence,
        "ELBO {elbo} > log Z {}",
        exact.log_evidence
    );
    // The mean-field gap is KL(q* ‖ p(z|y)) = ½ log(Π Λ_ii / det Λ) at the optimum.
    let d = 2;
    let det = exact.precision[0] * exact.precision[3] - exact.precision[1] * exact.precision[2];
    let gap = 0.5 * ((0..d).map(|i| exact.precision[i * d + i]).product::<f64>() / det).ln();
    assert!(
        (exact.log_evidence - elbo - gap).abs() < 0.02,
        "gap {} vs optimum {gap}",
        exact.log_evidence - elbo
    );
}

#[test]
fn smc_matches_the_exact_posterior_and_evidence() {
    let p = problem();
    let exact = p.posterior();
    let model = conjugate::model(2, p.sigma).unwrap();
    let data = conjugate::transitions(&p);
    let settings = SmcSettings {
        particles: 2000,
        ..SmcSettings::default()
    };
    let mut log_z = Vec::new();
    for seed in 0..5 {
        let state = adapt_smc(&model, &data, 0, &settings, seed).unwrap();
        let w = particles_of(&state).unwrap();
        // Effective sample size taken as N/4: with three random-walk sweeps per resampling the
        // SMC error was measured at ~0.9× the i.i.d. figure, so N/4 leaves a margin of 2×.
        let ess = settings.particles as f64 / 4.0;
        let (m, v) = (w.mean(), w.variance());
        let marg = exact.marginal_variance();
        for i in 0..2 {
            let sd = marg[i].sqrt();
            assert!(
                (m[i] - exact.mean[i]).abs() < 3.0 * sd / ess.sqrt(),
                "seed {seed} mean {i}: {} vs {}",
                m[i],
                exact.mean[i]
            );
            // Sample variance has relative s.d. √(2/ESS); allow 4 of them.
            assert!(
                (v[i] / marg[i] - 1.0).abs() < 4.0 * (2.0 / ess).sqrt(),
                "seed {seed} var {i}: {} vs {}",
                v[i],
                marg[i]
            );
        }
        log_z.push(state.log_evidence());
    }
    let n = log_z.len() as f64;
    let mean = log_z.iter().sum::<f64>() / n;
    let sd = (log_z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    // Within 4 standard errors of the mean of 5 runs, plus 0.02 for the small downward bias of
    // log Ẑ (−Var/2, Var ≈ 0.04 measured).
    assert!(
        (mean - exact.log_evidence).abs() < 4.0 * sd / n.sqrt() + 0.02,
        "log Z {mean} ± {sd} vs {}",
        exact.log_evidence
    );
}

/// logit p(y = 1) = a · z with a 1-d latent.
#[derive(Clone, Debug)]
struct Logit;

impl Network for Logit {
    fn io(&self) -> IoDims {
        IoDims {
            globals: 1,
            object_features: 0,
            latent: 1,
            objects: ObjectCount::Exactly(1),
            outputs: 1,
        }
    }
    fn layout(&self) -> ParamLayout {
        ParamLayout::default()
    }
    fn init<R: rand::Rng + ?Sized>(&self, _: &mut R) -> Vec<f64> {
        Vec::new()
    }
    fn forward<D: Scalar>(&self, _: &[D], s: &Sample<'_, D>) -> Vec<D> {
        vec![s.globals[0] * s.latents[0]]
    }
}

#[test]
fn smc_matches_quadrature_on_a_bernoulli_logit_model() {
    let model = Model::builder()
        .objects(Latents::per_object(1))
        .observed(Features::new(&["a"]))
        .dynamics(Ensemble::of(1, Logit))
        .outcome(Bernoulli::logits())
        .build()
        .unwrap();
    let actions = [
        1.5, -0.7, 2.0, 0.4, -1.8, 1.1, 0.9, -2.5, 1.7, 0.2, 1.3, -0.3,
    ];
    let z_true: f64 = 0.8;
    let outcomes: Vec<f64> = actions
        .iter()
        .enumerate()
        .map(|(i, a): (usize, &f64)| {
            if (i as f64 * 0.37).fract() < 1.0 / (1.0 + (-*a * z_true).exp()) {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    let data: Vec<Transition> = actions
        .iter()
        .zip(&outcomes)
        .map(|(&a, &y)| Transition {
            objects: vec![0],
            object_features: vec![],
            globals: vec![a],
            outcome: y,
        })
        .collect();
    // Quadrature on [−10, 10] with 20 001 nodes (trapezoid; the integrand is smooth and
    // negligible at the ends).
    let log_joint = |z: f64| {
        let mut lp = -0.5 * z * z - 0.5 * (2.0 * std::f64::consts::PI).ln();
        for (a, y) in actions.iter().zip(&outcomes) {
            let p = 1.0 / (1.0 + (-a * z).exp());
            lp += if *y == 1.0 { p.ln() } else { (1.0 - p).ln() };
        }
        lp
    };
    let (n, lo, hi) = (20_001, -10.0, 10.0);
    let h = (hi - lo) / (n - 1) as f64;
    let (mut z0, mut z1, mut z2) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let z = lo + i as f64 * h;
        let w = if i == 0 || i == n - 1 { 0.5 } else { 1.0 } * h * log_joint(z).exp();
        z0 += w;
        z1 += w * z;
        z2 += w * z * z;
    }
    let (mean, var, log_z) = (z1 / z0, z2 / z0 - (z1 / z0).powi(2), z0.ln());
    let settings = SmcSettings {
        particles: 2000,
        ..SmcSettings::default()
    };
    let state = adapt_smc(&model, &data, 0, &settings, 3).unwrap();
    let w = particles_of(&state).unwrap();
    let ess = settings.particles as f64 / 4.0;
    assert!(
        (w.mean()[0] - mean).abs() < 3.0 * var.sqrt() / ess.sqrt(),
        "{} vs {mean}",
        w.mean()[0]
    );
    assert!((w.variance()[0] / var - 1.0).abs() < 4.0 * (2.0 / ess).sqrt());
    // One run's log Ẑ has s.d. ≈ 0.03 here (the SMC helper's calibration): allow 0.15.
    assert!(
        (state.log_evidence() - log_z).abs() < 0.15,
        "{} vs {log_z}",
        state.log_evidence()
    );
}

#[test]
fn vi_and_smc_are_bit_identical_for_one_and_two_threads() {
    let p = problem();
    let model = conjugate::model(2, p.sigma).unwrap();
    let data = conjugate::transitions(&p);
    let run = |progress: bool| {
        let vi = ViSettings {
            progress,
            ..ViSettings::default()
        };
        let smc = SmcSettings {
            progress,
            ..SmcSettings::default()
        };
        let (q, _) = adapt_vi(&model, &data, 0, &vi, None).unwrap();
        let s = adapt_smc(&model, &data, 0, &smc, 11).unwrap();
        (q, serde_json::to_string(&s).unwrap())
    };
    let pool = |k| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(k)
            .build()
            .unwrap()
    };
    let one = pool(1).install(|| run(false));
    let two = pool(2).install(|| run(false));
    assert_eq!(one, two);
    // The progress bars only display.
    assert_eq!(pool(2).install(|| run(true)), one);
}

#[test]
fn predictive_mixture_matches_the_exact_predictive_and_rejects_unknown_objects() {
    use ofm::inference::predictive::predictive;
    let p = problem();
    let exact = p.posterior();
    let model = conjugate::model(2, p.sigma).unwrap();
    let data = conjugate::transitions(&p);
    let state = adapt_smc(&model, &data, 0, &SmcSettings::default(), 4).unwrap();
    let w = particles_of(&state).unwrap();
    let a = [0.7, -1.2];
    let t = Transition {
        objects: vec![0],
        object_features: vec![],
        globals: a.to_vec(),
        outcome: 0.0,
    };
    let mix = predictive(&model, &t, 0, &w).unwrap();
    // y | D ~ N(aᵀm, aᵀΣa + σ²).
    let mean: f64 = a.iter().zip(&exact.mean).map(|(a, m)| a * m).sum();
    let var = (0..2)
        .flat_map(|i| (0..2).map(move |j| (i, j)))
        .map(|(i, j)| a[i] * exact.cov[i * 2 + j] * a[j])
        .sum::<f64>()
        + p.sigma * p.sigma;
    // Particle error of the mean ≈ sd(aᵀz)/√(N/4) ≈ 0.01 here; allow 0.03, and 10 % on the
    // variance (dominated by σ²).
    assert!((mix.mean() - mean).abs() < 0.03, "{} vs {mean}", mix.mean());
    assert!((mix.variance() / var - 1.0).abs() < 0.1);
    let median = mix.quantile(0.5);
    assert!((median - mean).abs() < 0.03);
    assert!((mix.cdf(median) - 0.5).abs() < 1e-6);
    let exact_lpd = -0.5 * ((1.0 - mean).powi(2) / var + (2.0 * std::f64::consts::PI * var).ln());
    assert!((mix.log_density(1.0) - exact_lpd).abs() < 0.05);
    // Object 3 is neither the new object nor a training object with a posterior.
    let unknown = Transition {
        objects: vec![3],
        ..t
    };
    assert!(predictive(&model, &unknown, 0, &w).is_err());
}
