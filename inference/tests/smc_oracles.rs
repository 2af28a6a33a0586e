//! SMC against exact answers: a conjugate linear-Gaussian model (closed-form posterior and
//! evidence), a Bernoulli-logit model with a 1-d latent (quadrature), resampling unbiasedness,
//! MCMC invariance, determinism across thread counts, and checkpointing.
//!
//! Every test uses fixed seeds; each tolerance is stated where it is used, with its reason.

use ofm_dsl::scalar::{Scalar, log_sigmoid};
use ofm_inference::smc::{
    AdaptiveTempering, Cloud, DiagonalGaussian, Ibis, MoveConfig, ProposalShape, Resampling,
    SmcError, SmcState, TemperedPosterior, Weights, apply_moves, summary,
};
use ofm_inference::target::LatentTarget;
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

// ---------------------------------------------------------------------------------------------
// Linear-Gaussian oracle: z ~ N(0, I_2), y_t = a_tᵀ z + ε_t, ε_t ~ N(0, s²).
// ---------------------------------------------------------------------------------------------

struct LinearGaussian {
    a: Vec<[f64; 2]>,
    y: Vec<f64>,
    s: f64,
    /// Observations visible to the engines (lets a test reveal data one at a time).
    visible: usize,
}

impl LinearGaussian {
    fn generate(n: usize, s: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let z = [normal(), normal()];
        let mut a = Vec::new();
        let mut y = Vec::new();
        for _ in 0..n {
            let at = [normal(), normal()];
            y.push(at[0] * z[0] + at[1] * z[1] + s * normal());
            a.push(at);
        }
        Self {
            a,
            y,
            s,
            visible: n,
        }
    }

    /// Exact posterior mean and covariance given the first `n` observations: precision
    /// `I + AᵀA/s²`, mean `P⁻¹ Aᵀ y / s²`.
    fn posterior(&self, n: usize) -> ([f64; 2], [[f64; 2]; 2]) {
        let s2 = self.s * self.s;
        let mut p = [[1.0, 0.0], [0.0, 1.0]];
        let mut b = [0.0, 0.0];
        for t in 0..n {
            let at = self.a[t];
            for i in 0..2 {
                for j in 0..2 {
                    p[i][j] += at[i] * at[j] / s2;
                }
                b[i] += at[i] * self.y[t] / s2;
            }
        }
        let det = p[0][0] * p[1][1] - p[0][1] * p[1][0];
        let cov = [
            [p[1][1] / det, -p[0][1] / det],
            [-p[1][0] / det, p[0][0] / det],
        ];
        let mean = [
            cov[0][0] * b[0] + cov[0][1] * b[1],
            cov[1][0] * b[0] + cov[1][1] * b[1],
        ];
        (mean, cov)
    }

    /// Exact `log p(y_0..n)` by the Kalman prediction-error decomposition.
    fn log_evidence(&self, n: usize) -> f64 {
        let mut m = [0.0, 0.0];
        let mut c = [[1.0, 0.0], [0.0, 1.0]];
        let mut total = 0.0;
        for t in 0..n {
            let at = self.a[t];
            let ca = [
                c[0][0] * at[0] + c[0][1] * at[1],
                c[1][0] * at[0] + c[1][1] * at[1],
            ];
            let v = at[0] * ca[0] + at[1] * ca[1] + self.s * self.s;
            let e = self.y[t] - (at[0] * m[0] + at[1] * m[1]);
            total += -0.5 * e * e / v - 0.5 * v.ln() - HALF_LN_2PI;
            let k = [ca[0] / v, ca[1] / v];
            m = [m[0] + k[0] * e, m[1] + k[1] * e];
            for i in 0..2 {
                for j in 0..2 {
                    c[i][j] -= k[i] * ca[j];
                }
            }
        }
        total
    }
}

impl LatentTarget for LinearGaussian {
    fn dim(&self) -> usize {
        2
    }
    fn n_observations(&self) -> usize {
        self.visible
    }
    fn log_prior<D: Scalar>(&self, z: &[D]) -> D {
        (z[0] * z[0] + z[1] * z[1]) * -0.5 - 2.0 * HALF_LN_2PI
    }
    fn log_likelihood<D: Scalar>(&self, z: &[D], t: usize) -> D {
        let r = (z[0] * self.a[t][0] + z[1] * self.a[t][1] - self.y[t]) / self.s;
        r * r * -0.5 - self.s.ln() - HALF_LN_2PI
    }
}

/// Exact posterior draws (mean + L ε).
fn exact_draws(mean: [f64; 2], cov: [[f64; 2]; 2], n: usize, seed: u64) -> Vec<f64> {
    let l00 = cov[0][0].sqrt();
    let l10 = cov[1][0] / l00;
    let l11 = (cov[1][1] - l10 * l10).sqrt();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(2 * n);
    for _ in 0..n {
        let e0: f64 = StandardNormal.sample(&mut rng);
        let e1: f64 = StandardNormal.sample(&mut rng);
        out.push(mean[0] + l00 * e0);
        out.push(mean[1] + l10 * e0 + l11 * e1);
    }
    out
}

/// Asserts weighted moments against exact ones.
///
/// Means: within 3 posterior s.d./√ESS (the i.i.d. standard error at the weights' ESS).
/// Variances: relative error within 4·√(2/ESS) (the relative s.d. of a Gaussian sample variance
/// is √(2/n)).
///
/// These i.i.d. errors only describe an SMC population whose moves mix well. Calibrated over
/// 20–30 seeds at N = 2000 (the configurations used below): the standardised mean error had
/// s.d. 0.7–0.9 and the relative variance error s.d. 0.026–0.040, so these tolerances sit at
/// ≥ 3.3 observed s.d. With IBIS's default of a single random-walk sweep per resampling the
/// standardised mean error had s.d. 3.7 instead (duplicates that one sweep leaves unmoved), so
/// the tests use 2–3 sweeps.
fn assert_moments(
    label: &str,
    particles: &[f64],
    weights: &Weights,
    mean: &[f64],
    var: &[f64],
    ess: f64,
) {
    let d = mean.len();
    let m = summary::weighted_mean(particles, d, weights).unwrap();
    let v = summary::weighted_variance(particles, d, weights).unwrap();
    for i in 0..d {
        let tol_m = 3.0 * var[i].sqrt() / ess.sqrt();
        assert!(
            (m[i] - mean[i]).abs() < tol_m,
            "{label}: mean[{i}] {} vs exact {} (tol {tol_m})",
            m[i],
            mean[i]
        );
        let tol_v = 4.0 * (2.0 / ess).sqrt();
        assert!(
            (v[i] / var[i] - 1.0).abs() < tol_v,
            "{label}: var[{i}] {} vs exact {} (rel tol {tol_v})",
            v[i],
            var[i]
        );
    }
}

/// Asserts `mean(log Ẑ)` over independent runs against the exact log-evidence.
///
/// `log Ẑ` is the log of an unbiased estimator, so `E log Ẑ ≈ log Z − Var/2`; the tolerance is
/// 4 standard errors of the mean of the runs plus that bias, and the spread itself must be small
/// (s.d. < 0.25) so that a noisy estimator cannot pass by being vague.
fn assert_evidence(label: &str, estimates: &[f64], exact: f64) {
    let r = estimates.len() as f64;
    let mean = estimates.iter().sum::<f64>() / r;
    let var = estimates.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (r - 1.0);
    let tol = 4.0 * (var / r).sqrt() + 0.5 * var + 1e-3;
    assert!(
        (mean - exact).abs() < tol,
        "{label}: mean log Z {mean} vs exact {exact} (tol {tol}, runs {estimates:?})"
    );
    assert!(var.sqrt() < 0.25, "{label}: log Z spread {}", var.sqrt());
}

fn diag(cov: [[f64; 2]; 2]) -> [f64; 2] {
    [cov[0][0], cov[1][1]]
}

#[test]
fn ibis_recovers_conjugate_posterior_and_evidence() {
    let target = LinearGaussian::generate(20, 0.5, 11);
    let (mean, cov) = target.posterior(20);
    let moves = MoveConfig::random_walk().with_moves(3);
    let ibis = Ibis::new(DiagonalGaussian::standard(2))
        .particles(2000)
        .moves(moves);
    let mut state = ibis.init(&target, 1).unwrap();
    let records = ibis.update_all(&mut state, &target).unwrap();
    assert_eq!(records.len(), 20);
    assert_eq!(state.n_absorbed(), 20);
    assert!(state.history().resampled.iter().any(|&r| r));
    let w = state.weights().unwrap();
    assert_moments(
        "IBIS linear-Gaussian",
        state.particles(),
        &w,
        &mean,
        &diag(cov),
        w.ess(),
    );
    // The evidence after every prefix of the data, from the one run above: each prefix
    // estimate must be within 0.5 nats (a loose single-run sanity bound; the repeated-run test
    // below is the precise one).
    for (t, le) in state.history().log_evidence.iter().enumerate() {
        let exact = target.log_evidence(t + 1);
        assert!((le - exact).abs() < 0.5, "prefix {t}: {le} vs {exact}");
    }

    let estimates: Vec<f64> = (0..8)
        .map(|seed| {
            let ibis = Ibis::new(DiagonalGaussian::standard(2))
                .particles(1000)
                .moves(moves);
            let mut s = ibis.init(&target, 100 + seed).unwrap();
            ibis.update_all(&mut s, &target).unwrap();
            s.log_evidence()
        })
        .collect();
    assert_evidence("IBIS linear-Gaussian", &estimates, target.log_evidence(20));
}

#[test]
fn tempering_recovers_conjugate_posterior_and_evidence() {
    let target = LinearGaussian::generate(20, 0.5, 11);
    let (mean, cov) = target.posterior(20);
    let moves = MoveConfig::random_walk().with_moves(3);
    let tempering = AdaptiveTempering::new(DiagonalGaussian::standard(2))
        .particles(2000)
        .moves(moves);
    let out = tempering.run(&target, 2).unwrap();
    assert_eq!(out.state.lambda(), 1.0);
    let lambdas = out.state.lambdas();
    assert!(lambdas.windows(2).all(|w| w[1] > w[0]), "{lambdas:?}");
    // Every stage but the last was chosen to put the ESS at half the particles.
    for s in &out.stages[..out.stages.len() - 1] {
        assert!(
            (s.ess / 2000.0 - 0.5).abs() < 1e-6,
            "stage {}: ESS {}",
            s.stage,
            s.ess
        );
    }
    let w = out.state.weights().unwrap();
    // After the final resampling the weights are uniform; the particles' ESS is taken as N/2,
    // the ESS before that resampling, for the tolerance.
    assert_moments(
        "tempering linear-Gaussian",
        out.state.particles(),
        &w,
        &mean,
        &diag(cov),
        1000.0,
    );
    let estimates: Vec<f64> = (0..8)
        .map(|seed| {
            AdaptiveTempering::new(DiagonalGaussian::standard(2))
                .particles(1000)
                .moves(moves)
                .run(&target, 200 + seed)
                .unwrap()
                .state
                .log_evidence()
        })
        .collect();
    assert_evidence(
        "tempering linear-Gaussian",
        &estimates,
        target.log_evidence(20),
    );
}

// ---------------------------------------------------------------------------------------------
// Bernoulli-logit oracle: z ~ N(0, 1.5²), y_t ~ Bernoulli(σ(x_t z)).
// ---------------------------------------------------------------------------------------------

struct Logit {
    x: Vec<f64>,
    y: Vec<bool>,
}

const LOGIT_PRIOR_SD: f64 = 1.5;

impl Logit {
    fn generate(n: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let z = 1.2;
        let mut x = Vec::new();
        let mut y = Vec::new();
        for i in 0..n {
            let xi = -2.0 + 4.0 * (i as f64 + 0.5) / n as f64;
            let p = 1.0 / (1.0 + (-xi * z).exp());
            let u: f64 = rand::RngExt::random(&mut rng);
            x.push(xi);
            y.push(u < p);
        }
        Self { x, y }
    }

    /// Posterior mean, variance and log-evidence by the trapezoid rule on [−12, 12] with 24 001
    /// nodes (the integrand is smooth and negligible beyond ±8 prior s.d.; the rule's error is
    /// far below 1e-8).
    fn quadrature(&self) -> (f64, f64, f64) {
        let (lo, hi, n) = (-12.0, 12.0, 24_001);
        let h = (hi - lo) / (n - 1) as f64;
        let logs: Vec<f64> = (0..n)
            .map(|k| {
                let z = lo + h * k as f64;
                self.log_prior(&[z])
                    + (0..self.y.len())
                        .map(|t| self.log_likelihood(&[z], t))
                        .sum::<f64>()
            })
            .collect();
        let max = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (mut z0, mut z1, mut z2) = (0.0, 0.0, 0.0);
        for (k, l) in logs.iter().enumerate() {
            let wk = if k == 0 || k == n - 1 { 0.5 } else { 1.0 };
            let z = lo + h * k as f64;
            let f = wk * (l - max).exp();
            z0 += f;
            z1 += f * z;
            z2 += f * z * z;
        }
        let mean = z1 / z0;
        (mean, z2 / z0 - mean * mean, max + (h * z0).ln())
    }
}

impl LatentTarget for Logit {
    fn dim(&self) -> usize {
        1
    }
    fn n_observations(&self) -> usize {
        self.y.len()
    }
    fn log_prior<D: Scalar>(&self, z: &[D]) -> D {
        let u = z[0] / LOGIT_PRIOR_SD;
        u * u * -0.5 - LOGIT_PRIOR_SD.ln() - HALF_LN_2PI
    }
    fn log_likelihood<D: Scalar>(&self, z: &[D], t: usize) -> D {
        let logit = z[0] * self.x[t];
        if self.y[t] {
            log_sigmoid(logit)
        } else {
            log_sigmoid(-logit)
        }
    }
}

#[test]
fn ibis_with_mala_and_tempering_match_logit_quadrature() {
    let target = Logit::generate(40, 5);
    let (mean, var, log_z) = target.quadrature();
    let prior = DiagonalGaussian::new(vec![0.0], vec![LOGIT_PRIOR_SD]).unwrap();

    let ibis = Ibis::new(prior.clone())
        .particles(2000)
        .moves(MoveConfig::mala().with_moves(2));
    let mut ibis_z = Vec::new();
    for seed in 0..6 {
        let mut state = ibis.init(&target, 300 + seed).unwrap();
        ibis.update_all(&mut state, &target).unwrap();
        if seed == 0 {
            let w = state.weights().unwrap();
            assert_moments(
                "IBIS-MALA logit",
                state.particles(),
                &w,
                &[mean],
                &[var],
                w.ess(),
            );
            let acc: Vec<f64> = state
                .history()
                .acceptance
                .iter()
                .flatten()
                .copied()
                .collect();
            assert!(!acc.is_empty());
            // Adaptation keeps MALA moving: every acceptance rate well away from 0.
            assert!(acc.iter().all(|&a| a > 0.2), "{acc:?}");
        }
        ibis_z.push(state.log_evidence());
    }
    assert_evidence("IBIS-MALA logit", &ibis_z, log_z);

    let tempering = AdaptiveTempering::new(prior)
        .particles(2000)
        .moves(MoveConfig::random_walk().with_moves(3))
        .resampling(Resampling::Residual);
    let mut temp_z = Vec::new();
    for seed in 0..6 {
        let out = tempering.run(&target, 400 + seed).unwrap();
        if seed == 0 {
            let w = out.state.weights().unwrap();
            assert_moments(
                "tempering logit",
                out.state.particles(),
                &w,
                &[mean],
                &[var],
                1000.0,
            );
        }
        temp_z.push(out.state.log_evidence());
    }
    assert_evidence("tempering logit", &temp_z, log_z);
}

// ---------------------------------------------------------------------------------------------
// Resampling unbiasedness.
// ---------------------------------------------------------------------------------------------

/// Offspring counts `N_i` averaged over many repetitions must equal `m W_i`. The tolerance is 5
/// standard errors `σ_i/√R` with each scheme's offspring variance: multinomial
/// `m W_i (1 − W_i)` (binomial marginal); stratified at most that (its strata can only reduce
/// it), so the multinomial value is used; systematic `f (1 − f)` with `f` the fractional part of
/// `m W_i` (the count is ⌊m W_i⌋ or ⌈m W_i⌉); residual `r (1 − r/R')` from the binomial marginal
/// of the `R'` multinomial residual draws with expected count `r = frac(m W_i)`.
#[test]
fn every_resampling_scheme_is_unbiased() {
    let raw = [0.31, 0.0, 0.07, 0.22, 0.005, 0.18, 0.215];
    let total: f64 = raw.iter().sum();
    let w: Vec<f64> = raw.iter().map(|x| x / total).collect();
    let reps = 20_000;
    for (scheme, m) in [
        (Resampling::Multinomial, 7),
        (Resampling::Systematic, 7),
        (Resampling::Stratified, 7),
        (Resampling::Residual, 7),
        (Resampling::Multinomial, 12),
        (Resampling::Systematic, 12),
        (Resampling::Stratified, 12),
        (Resampling::Residual, 12),
    ] {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let mut counts = vec![0.0; w.len()];
        for _ in 0..reps {
            let a = scheme.resample(&w, m, &mut rng).unwrap();
            assert_eq!(a.len(), m);
            for i in a {
                counts[i] += 1.0;
            }
        }
        let mf = m as f64;
        let residual_draws: f64 = w.iter().map(|wi| (mf * wi).fract()).sum::<f64>().round();
        for (i, wi) in w.iter().enumerate() {
            let expected = mf * wi;
            let f = expected.fract();
            let var = match scheme {
                Resampling::Multinomial | Resampling::Stratified => mf * wi * (1.0 - wi),
                Resampling::Systematic => f * (1.0 - f),
                Resampling::Residual => f * (1.0 - f / residual_draws.max(1.0)),
            };
            let mean = counts[i] / reps as f64;
            let tol = 5.0 * (var / reps as f64).sqrt() + 1e-12;
            assert!(
                (mean - expected).abs() <= tol,
                "{scheme:?} m={m}: particle {i} mean count {mean} vs {expected} (tol {tol})"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Weights.
// ---------------------------------------------------------------------------------------------

#[test]
fn weights_are_stable_for_huge_log_weights() {
    // e^{1e5} overflows by far; only the differences matter. 1e5 + 1 is exact in f64.
    let w = Weights::from_log_weights(vec![1e5, 1e5 + 1.0, -1e5, f64::NEG_INFINITY]).unwrap();
    let e = 1f64.exp();
    let exact = [1.0 / (1.0 + e), e / (1.0 + e), 0.0, 0.0];
    for (a, b) in w.normalised().iter().zip(&exact) {
        assert!((a - b).abs() < 1e-15, "{:?}", w.normalised());
    }
    assert!((w.ess() - 1.0 / (exact[0] * exact[0] + exact[1] * exact[1])).abs() < 1e-12);
    assert!((w.log_mean() - (1e5 + (1.0 + e).ln() - 4f64.ln())).abs() < 1e-10);
    // Far below exp's range as well (1e10 − 1 is exact in f64).
    let shifted = Weights::from_log_weights(vec![-1e10, -1e10 + 1.0]).unwrap();
    assert!((shifted.normalised()[1] - e / (1.0 + e)).abs() < 1e-15);
    assert!(matches!(
        Weights::from_log_weights(vec![0.0, f64::NAN]),
        Err(SmcError::InvalidLogWeight { index: 1, .. })
    ));
    assert_eq!(
        Weights::from_log_weights(vec![f64::NEG_INFINITY; 2]),
        Err(SmcError::Degenerate { n_particles: 2 })
    );
}

// ---------------------------------------------------------------------------------------------
// MCMC invariance.
// ---------------------------------------------------------------------------------------------

/// Exact posterior draws pushed through many sweeps must keep the posterior's moments: the
/// particles stay i.i.d. draws of π (independent streams, fixed scale), so the tolerances are
/// the i.i.d. ones at N = 4000: means within 4 s.d./√N, variances within 4·√(2/N) relative.
/// The same check applied to a kernel with the wrong target (β = 0.3 instead of 1) must fail,
/// which shows the check has the power to catch a kernel that is not π-invariant — for instance
/// one whose target forgets the prior or the Hastings correction.
#[test]
fn random_walk_and_mala_leave_the_posterior_invariant() {
    // Three observations: the prior still matters, so a kernel missing it would be caught.
    let target = LinearGaussian::generate(3, 0.8, 21);
    let (mean, cov) = target.posterior(3);
    let n = 4000;
    let var = diag(cov);
    let check = |particles: &[f64]| -> bool {
        let w = Weights::uniform(n).unwrap();
        let m = summary::weighted_mean(particles, 2, &w).unwrap();
        let v = summary::weighted_variance(particles, 2, &w).unwrap();
        (0..2).all(|i| {
            (m[i] - mean[i]).abs() < 4.0 * (var[i] / n as f64).sqrt()
                && (v[i] / var[i] - 1.0).abs() < 4.0 * (2.0 / n as f64).sqrt()
        })
    };
    let start = exact_draws(mean, cov, n, 7);
    assert!(check(&start), "exact draws must pass their own check");
    let shape =
        ProposalShape::from_weighted(&start, 2, Weights::uniform(n).unwrap().normalised()).unwrap();
    let density = TemperedPosterior::new(&target, 3, 1.0).unwrap();
    for (config, label) in [
        (MoveConfig::random_walk(), "random walk"),
        (MoveConfig::mala(), "MALA"),
    ] {
        // Large steps (1.5× the optimal scales) so that a wrong Hastings ratio would show.
        let config = config.with_moves(15).without_adaptation();
        let mut scale = 1.5 * config.initial_scale(2);
        let mut cloud = Cloud::from_particles(&target, start.clone(), 3).unwrap();
        let report = apply_moves(&density, &mut cloud, &shape, &config, &mut scale, 9, 1).unwrap();
        let acc = report.mean_acceptance().unwrap();
        assert!(acc > 0.15 && acc < 0.95, "{label}: acceptance {acc}");
        assert!(check(cloud.particles()), "{label}: moments moved");
        // Caches stay consistent with the particles.
        for p in (0..n).step_by(397) {
            let z = cloud.particle(p);
            let exact = density.log_density(z);
            let cached = density.combine(cloud.log_prior()[p], cloud.log_likelihood()[p]);
            assert!(
                (exact - cached).abs() < 1e-9,
                "{label}: cache {cached} vs {exact}"
            );
        }

        let wrong = TemperedPosterior::new(&target, 3, 0.3).unwrap();
        let mut cloud = Cloud::from_particles(&target, start.clone(), 3).unwrap();
        let mut scale = 1.5 * config.initial_scale(2);
        apply_moves(&wrong, &mut cloud, &shape, &config, &mut scale, 9, 1).unwrap();
        assert!(
            !check(cloud.particles()),
            "{label}: the check cannot see a wrong target"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Determinism, checkpoints, errors.
// ---------------------------------------------------------------------------------------------

fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn results_are_bit_identical_for_one_and_two_threads() {
    let target = LinearGaussian::generate(12, 0.5, 31);
    let ibis = Ibis::new(DiagonalGaussian::standard(2))
        .particles(300)
        .moves(MoveConfig::mala().with_moves(2));
    let run_ibis = || {
        let mut s = ibis.init(&target, 5).unwrap();
        ibis.update_all(&mut s, &target).unwrap();
        s
    };
    let one = in_pool(1, run_ibis);
    let two = in_pool(2, run_ibis);
    assert_eq!(one, two);
    assert_eq!(
        serde_json::to_string(&one).unwrap(),
        serde_json::to_string(&two).unwrap()
    );

    let tempering = AdaptiveTempering::new(DiagonalGaussian::standard(2))
        .particles(300)
        .resampling(Resampling::Stratified);
    let t1 = in_pool(1, || tempering.run(&target, 6).unwrap());
    let t2 = in_pool(2, || tempering.run(&target, 6).unwrap());
    assert_eq!(t1, t2);
}

#[test]
fn a_checkpointed_state_continues_identically() {
    let mut target = LinearGaussian::generate(10, 0.5, 41);
    let ibis = Ibis::new(DiagonalGaussian::standard(2)).particles(300);
    // Reveal 6 observations, checkpoint, reveal the rest.
    target.visible = 6;
    let mut state = ibis.init(&target, 8).unwrap();
    ibis.update_all(&mut state, &target).unwrap();
    assert_eq!(
        ibis.update(&mut state, &target),
        Err(SmcError::NoNewObservation {
            absorbed: 6,
            available: 6
        })
    );
    let json = serde_json::to_string(&state).unwrap();
    let mut restored: SmcState = serde_json::from_str(&json).unwrap();
    assert_eq!(restored, state);
    target.visible = 10;
    ibis.update_all(&mut state, &target).unwrap();
    ibis.update_all(&mut restored, &target).unwrap();
    assert_eq!(restored, state);
    assert_eq!(state.history().ess.len(), 10);
}

/// A target whose observation 1 is impossible everywhere.
struct Impossible;

impl LatentTarget for Impossible {
    fn dim(&self) -> usize {
        1
    }
    fn n_observations(&self) -> usize {
        2
    }
    fn log_prior<D: Scalar>(&self, z: &[D]) -> D {
        z[0] * z[0] * -0.5
    }
    fn log_likelihood<D: Scalar>(&self, z: &[D], t: usize) -> D {
        if t == 1 {
            D::from(f64::NEG_INFINITY)
        } else {
            z[0] * 0.0
        }
    }
}

#[test]
fn a_degenerate_update_is_an_error_and_leaves_the_state_alone() {
    let ibis = Ibis::new(DiagonalGaussian::standard(1)).particles(50);
    let mut state = ibis.init(&Impossible, 3).unwrap();
    ibis.update(&mut state, &Impossible).unwrap();
    let before = state.clone();
    assert_eq!(
        ibis.update(&mut state, &Impossible),
        Err(SmcError::Degenerate { n_particles: 50 })
    );
    assert_eq!(state, before);
    assert!(matches!(
        Ibis::new(DiagonalGaussian::standard(2)).init(&Impossible, 0),
        Err(SmcError::DimensionMismatch { .. })
    ));
}
