//! Acquisition, design and planning against exact answers.
//!
//! * Gaussian information gain on a linear-Gaussian model with posterior N(m, Σ): the exact value
//!   is ½·log(1 + aᵀΣa/σ²). The posterior is represented by a Gauss–Hermite product rule —
//!   weighted points whose mixture predictive equals the continuous one to quadrature accuracy —
//!   so the only error left is the estimator's own.
//! * Bernoulli information gain and ensemble-disagreement BALD against brute-force enumeration
//!   over a discrete latent and the members.
//! * Weighted particles against the equivalent equally weighted (repeated) set.
//! * Design: gradient refinement finds the best corner of the action box; greedy batches avoid
//!   duplicates. Planning: closed-form quadratic rewards, quadrature, Bernoulli rewards and the
//!   refined optimum of a quadratic task.
//!
//! Every test uses fixed seeds; each tolerance is stated where it is used, with its reason.

use ofm_dsl::prelude::*;
use ofm_dsl::scalar::sigmoid;
use ofm_inference::acquisition::{
    Belief, BoundKind, Component, EntropySettings, GenericTransition, GroupedMixture,
    InformationTarget, McPlan, ensemble_disagreement, information_gain, latent_information_gain,
    mixture_entropy,
};
use ofm_inference::design::{
    ContinuousActions, RefineSettings, choose, choose_refined, refine_action, select_batch,
};
use ofm_inference::planning::{
    GaussHermite, PlanSettings, QuadraticReward, Reward, expected_reward, plan, plan_refined,
};
use ofm_inference::predictive::{Mixture, WeightedLatents};

// ---------------------------------------------------------------------------------------------
// Networks
// ---------------------------------------------------------------------------------------------

/// μ = c · (a · z): the action is the transition's globals; `c` is the one parameter
/// (initialised to 1, so one member is the conjugate linear-Gaussian model).
#[derive(Clone, Debug)]
struct ScaledDot {
    dim: usize,
}

impl Network for ScaledDot {
    fn io(&self) -> IoDims {
        IoDims {
            globals: self.dim,
            object_features: 0,
            latent: self.dim,
            objects: ObjectCount::Exactly(1),
            outputs: 1,
        }
    }
    fn layout(&self) -> ParamLayout {
        let mut l = ParamLayout::default();
        l.push("c", 1, 1);
        l
    }
    fn init<R: rand::Rng + ?Sized>(&self, _: &mut R) -> Vec<f64> {
        vec![1.0]
    }
    fn forward<D: Scalar>(&self, p: &[D], s: &Sample<'_, D>) -> Vec<D> {
        let mut mu = D::zero();
        for i in 0..self.dim {
            mu += s.globals[i] * s.latents[i];
        }
        vec![mu * p[0]]
    }
}

/// logit = Σ_i w_i a_i z_i + b with a latent, Σ_i w_i a_i + b without.
#[derive(Clone, Debug)]
struct Logistic {
    dim: usize,
    latent: bool,
}

impl Network for Logistic {
    fn io(&self) -> IoDims {
        IoDims {
            globals: self.dim,
            object_features: 0,
            latent: if self.latent { self.dim } else { 0 },
            objects: ObjectCount::Exactly(1),
            outputs: 1,
        }
    }
    fn layout(&self) -> ParamLayout {
        let mut l = ParamLayout::default();
        l.push("w", self.dim, 1);
        l.push("b", 1, 1);
        l
    }
    fn init<R: rand::Rng + ?Sized>(&self, _: &mut R) -> Vec<f64> {
        vec![1.0; self.dim + 1]
    }
    fn forward<D: Scalar>(&self, p: &[D], s: &Sample<'_, D>) -> Vec<D> {
        let mut logit = p[self.dim];
        for i in 0..self.dim {
            let z = if self.latent { s.latents[i] } else { D::one() };
            logit += p[i] * s.globals[i] * z;
        }
        vec![logit]
    }
}

fn names(dim: usize) -> Vec<String> {
    (0..dim).map(|i| format!("a{i}")).collect()
}

fn gaussian_model(members: Vec<Vec<f64>>, sigma: f64) -> Model<ScaledDot, Gaussian> {
    let n = names(2);
    let n: Vec<&str> = n.iter().map(String::as_str).collect();
    Model::builder()
        .objects(Latents::per_object(2))
        .observed(Features::new(&n))
        .dynamics(Ensemble::of(members.len(), ScaledDot { dim: 2 }))
        .outcome(Gaussian::fixed(sigma))
        .build()
        .unwrap()
        .with_members(members)
        .unwrap()
}

fn logistic_model(members: Vec<Vec<f64>>, latent: bool) -> Model<Logistic, Bernoulli> {
    let n = names(2);
    let n: Vec<&str> = n.iter().map(String::as_str).collect();
    Model::builder()
        .objects(if latent {
            Latents::per_object(2)
        } else {
            Latents::none()
        })
        .observed(Features::new(&n))
        .dynamics(Ensemble::of(members.len(), Logistic { dim: 2, latent }))
        .outcome(Bernoulli::logits())
        .build()
        .unwrap()
        .with_members(members)
        .unwrap()
}

fn candidate(a: [f64; 2]) -> Transition {
    Transition {
        objects: vec![0],
        object_features: vec![],
        globals: a.to_vec(),
        outcome: 0.0,
    }
}

/// The Gauss–Hermite product rule for N(mean, L Lᵀ) with `n` nodes per dimension, as weighted
/// points. It integrates polynomials of degree < 2n in z exactly.
fn gh_points(mean: [f64; 2], chol: [[f64; 2]; 2], n: usize) -> WeightedLatents {
    let gh = GaussHermite::new(n).unwrap();
    let mut points = Vec::new();
    let mut weights = Vec::new();
    for (i, &xi) in gh.nodes().iter().enumerate() {
        for (j, &xj) in gh.nodes().iter().enumerate() {
            points.push(mean[0] + chol[0][0] * xi);
            points.push(mean[1] + chol[1][0] * xi + chol[1][1] * xj);
            weights.push(gh.weights()[i] * gh.weights()[j]);
        }
    }
    WeightedLatents {
        dim: 2,
        points,
        weights,
    }
}

/// Σ = [[0.5, 0.3], [0.3, 0.4]] and its Cholesky factor.
const SIGMA: [[f64; 2]; 2] = [[0.5, 0.3], [0.3, 0.4]];
fn chol() -> [[f64; 2]; 2] {
    let l00 = SIGMA[0][0].sqrt();
    let l10 = SIGMA[1][0] / l00;
    let l11 = (SIGMA[1][1] - l10 * l10).sqrt();
    [[l00, 0.0], [l10, l11]]
}
fn quad_form(a: [f64; 2]) -> f64 {
    a[0] * a[0] * SIGMA[0][0] + 2.0 * a[0] * a[1] * SIGMA[0][1] + a[1] * a[1] * SIGMA[1][1]
}

/// ∫ f(y) dy by the trapezoid rule on [lo, hi] with n intervals.
fn integrate(f: impl Fn(f64) -> f64, lo: f64, hi: f64, n: usize) -> f64 {
    let h = (hi - lo) / n as f64;
    let mut s = 0.5 * (f(lo) + f(hi));
    for i in 1..n {
        s += f(lo + i as f64 * h);
    }
    s * h
}

/// Entropy of a Gaussian mixture by numerical integration over ±12 component scales (the
/// trapezoid rule on a smooth, rapidly decaying integrand: error far below 1e-8 at this
/// resolution).
fn numeric_entropy(m: &Mixture) -> f64 {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for c in &m.components {
        let s = c.variance().sqrt();
        lo = lo.min(c.mean() - 12.0 * s);
        hi = hi.max(c.mean() + 12.0 * s);
    }
    integrate(
        |y| {
            let lp = m.log_density(y);
            -lp.exp() * lp
        },
        lo,
        hi,
        20_000,
    )
}

// ---------------------------------------------------------------------------------------------
// Information gain
// ---------------------------------------------------------------------------------------------

#[test]
fn gaussian_information_gain_matches_the_linear_gaussian_closed_form() {
    let sigma = 0.5;
    let model = gaussian_model(vec![vec![1.0]], sigma);
    let mean = [0.2, -0.4];
    // 30 nodes per dimension: the quadrature mixture's information is within 1e-5 of the
    // continuous one even at aᵀΣa/σ² = 14 (a = (2, 1)); 900 points, all pairwise.
    let latents = gh_points(mean, chol(), 30);
    let settings = EntropySettings {
        mc_draws: 2000,
        pairwise_limit: 1000,
    };
    for (i, a) in [[1.0, 0.0], [0.3, -0.8], [2.0, 1.0], [0.05, 0.02]]
        .into_iter()
        .enumerate()
    {
        let exact = 0.5 * (1.0 + quad_form(a) / (sigma * sigma)).ln();
        let t = candidate(a);
        let ig =
            latent_information_gain(&model, &t, 0, &latents, &settings, 11 + i as u64).unwrap();
        // The Monte Carlo estimate is unbiased: within 4 reported standard errors (the
        // reported error is the conservative i.i.d. one).
        assert!(
            (ig.estimate - exact).abs() < 4.0 * ig.std_error + 1e-12,
            "a = {a:?}: {} ± {} vs exact {exact}",
            ig.estimate,
            ig.std_error
        );
        // 2000 draws: standard errors 0.002–0.017 were measured over these actions.
        assert!(ig.std_error < 0.025, "{ig:?}");
        assert_eq!(ig.bounds, BoundKind::Pairwise);
        // The bounds hold for the quadrature mixture, whose information equals the exact value
        // to < 1e-5 (checked here against numerical integration).
        let belief = Belief::latent(&model, 0, latents.clone()).unwrap();
        let mix = belief.grouped(&t).unwrap();
        let h_given_z = 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln()) + sigma.ln();
        let mixture_ig = numeric_entropy(&mix.marginal()) - h_given_z;
        assert!((mixture_ig - exact).abs() < 1e-5, "{mixture_ig} vs {exact}");
        assert!(
            ig.lower <= mixture_ig + 1e-9 && mixture_ig <= ig.upper + 1e-9,
            "bounds [{}, {}] vs {mixture_ig}",
            ig.lower,
            ig.upper
        );
        // A wrong factor ½ (the original code's defect) would be far outside the error.
        assert!((ig.estimate - 0.5 * exact).abs() > 4.0 * ig.std_error || exact < 0.01);
    }
}

#[test]
fn the_reported_standard_error_is_calibrated() {
    // Over 100 seeds of 200 draws, the spread of the estimates is what the estimator reports:
    // measured ratios (mean reported error / empirical sd) 0.99 and 1.17 — calibrated to
    // slightly conservative, as merging strata in pairs should be. Accept 0.85–1.4 (the sd of
    // 100 estimates has ~7 % relative error). The mean is unbiased for the quadrature mixture (16 nodes per dimension
    // are exact to < 1e-5 at these actions): within 4 standard errors of the mean.
    let sigma = 0.5;
    let model = gaussian_model(vec![vec![1.0]], sigma);
    let latents = gh_points([0.2, -0.4], chol(), 16);
    let settings = EntropySettings {
        mc_draws: 200,
        pairwise_limit: 0,
    };
    for a in [[1.0, 0.0], [0.3, -0.8]] {
        let exact = 0.5 * (1.0 + quad_form(a) / (sigma * sigma)).ln();
        let (mut est, mut se) = (Vec::new(), Vec::new());
        for seed in 0..100 {
            let ig = latent_information_gain(&model, &candidate(a), 0, &latents, &settings, seed)
                .unwrap();
            assert_eq!(ig.bounds, BoundKind::MomentMatched);
            est.push(ig.raw);
            se.push(ig.std_error);
        }
        let n = est.len() as f64;
        let mean = est.iter().sum::<f64>() / n;
        let sd = (est.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let ratio = se.iter().sum::<f64>() / n / sd;
        assert!((0.85..1.4).contains(&ratio), "a = {a:?}: ratio {ratio}");
        assert!(
            (mean - exact).abs() < 4.0 * sd / n.sqrt(),
            "{mean} vs {exact}"
        );
    }
}

#[test]
fn gaussian_information_gain_marginalises_the_ensemble() {
    // Two members μ = c·a·z with c = 1 and 1.6. The truth is computed by numerical integration
    // of both mixture entropies: I = H[p(y)] − Σ_g W_g H[p(y | z_g)], p(y | z_g) the members'
    // mixture.
    let model = gaussian_model(vec![vec![1.0], vec![1.6]], 0.4);
    let latents = gh_points([0.1, 0.3], chol(), 6);
    let belief = Belief::latent(&model, 0, latents.clone()).unwrap();
    let t = candidate([0.9, -0.5]);
    let mix = belief.grouped(&t).unwrap();
    assert_eq!((mix.n_groups(), mix.n_within()), (36, 2));
    let mut conditional = 0.0;
    for g in 0..mix.n_groups() {
        conditional += mix.group_weights()[g] * numeric_entropy(&mix.group(g));
    }
    let truth = numeric_entropy(&mix.marginal()) - conditional;
    let settings = EntropySettings {
        mc_draws: 4000,
        pairwise_limit: 400,
    };
    let plan = belief.mc_plan(settings.mc_draws, 5).unwrap();
    let ig = information_gain(&mix, &plan, &settings).unwrap();
    // Unbiased estimator: within 4 standard errors; bounds are deterministic.
    assert!(
        (ig.estimate - truth).abs() < 4.0 * ig.std_error,
        "{} ± {} vs {truth}",
        ig.estimate,
        ig.std_error
    );
    assert!(
        ig.lower <= truth + 1e-9 && truth <= ig.upper + 1e-9,
        "{ig:?} vs {truth}"
    );
    // The bounds are informative, not just [0, ∞).
    assert!(
        ig.lower > 0.3 * truth && ig.upper < 3.0 * truth,
        "{ig:?} vs {truth}"
    );
}

/// Brute-force I(y; g) for binary outcomes: Σ_g W_g Σ_y p(y|g) ln(p(y|g)/p(y)).
fn brute_force(p_given: &[f64], w: &[f64]) -> f64 {
    let p1: f64 = p_given.iter().zip(w).map(|(p, w)| p * w).sum();
    let mut i = 0.0;
    for (p, w) in p_given.iter().zip(w) {
        for (py_g, py) in [(*p, p1), (1.0 - p, 1.0 - p1)] {
            if py_g > 0.0 {
                i += w * py_g * (py_g / py).ln();
            }
        }
    }
    i
}

fn logistic_members() -> Vec<Vec<f64>> {
    vec![
        vec![1.5, -0.7, 0.2],
        vec![0.4, 1.1, -0.5],
        vec![2.2, 0.3, 0.9],
    ]
}

fn discrete_latent() -> WeightedLatents {
    WeightedLatents {
        dim: 2,
        points: vec![-1.0, 0.5, 0.3, 0.3, 1.2, -0.8, 0.0, 2.0, -1.7, -1.1],
        weights: vec![0.1, 0.35, 0.2, 0.15, 0.2],
    }
}

#[test]
fn bernoulli_information_gain_matches_brute_force_enumeration() {
    let members = logistic_members();
    let model = logistic_model(members.clone(), true);
    let latents = discrete_latent();
    for a in [[0.8, -1.3], [0.0, 0.0], [2.5, 0.4]] {
        let t = candidate(a);
        let logit = |m: &[f64], z: &[f64]| m[0] * a[0] * z[0] + m[1] * a[1] * z[1] + m[2];
        // Eq. 3: groups are latent points, each predicting the members' mean probability.
        let p_given: Vec<f64> = (0..latents.len())
            .map(|s| {
                members
                    .iter()
                    .map(|m| sigmoid(logit(m, latents.point(s))))
                    .sum::<f64>()
                    / 3.0
            })
            .collect();
        let exact = brute_force(&p_given, &latents.weights);
        let ig = latent_information_gain(&model, &t, 0, &latents, &EntropySettings::default(), 0)
            .unwrap();
        // Closed form in both: agreement to rounding.
        assert!(
            (ig.estimate - exact).abs() < 1e-12,
            "{a:?}: {} vs {exact}",
            ig.estimate
        );
        assert_eq!(ig.std_error, 0.0);
        assert_eq!((ig.lower, ig.upper), (ig.estimate, ig.estimate));
        // BALD over members with the latent marginalised.
        let p_member: Vec<f64> = members
            .iter()
            .map(|m| {
                (0..latents.len())
                    .map(|s| latents.weights[s] * sigmoid(logit(m, latents.point(s))))
                    .sum()
            })
            .collect();
        let exact_bald = brute_force(&p_member, &[1.0 / 3.0; 3]);
        let belief = Belief::latent(&model, 0, latents.clone())
            .unwrap()
            .with_target(InformationTarget::Members);
        let plan = belief.mc_plan(8, 0).unwrap();
        let bald = belief
            .information(&t, &plan, &EntropySettings::default())
            .unwrap();
        assert!((bald.estimate - exact_bald).abs() < 1e-12);
    }
    // a = 0: the outcome does not depend on z, so no information about it.
    let ig0 = latent_information_gain(
        &model,
        &candidate([0.0, 0.0]),
        0,
        &latents,
        &EntropySettings::default(),
        0,
    )
    .unwrap();
    assert!(ig0.estimate < 1e-15);
}

#[test]
fn ensemble_disagreement_of_a_latent_free_model_is_bald() {
    let members = logistic_members();
    let model = logistic_model(members.clone(), false);
    assert_eq!(model.latent_dim(), 0);
    let a = [0.7, -1.2];
    let p: Vec<f64> = members
        .iter()
        .map(|m| sigmoid(m[0] * a[0] + m[1] * a[1] + m[2]))
        .collect();
    let h = |p: f64| -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
    let mean_p = p.iter().sum::<f64>() / 3.0;
    let exact = h(mean_p) - p.iter().map(|&p| h(p)).sum::<f64>() / 3.0;
    let bald =
        ensemble_disagreement(&model, &candidate(a), 0, &EntropySettings::default(), 0).unwrap();
    assert!(
        (bald.estimate - exact).abs() < 1e-12,
        "{} vs {exact}",
        bald.estimate
    );
    assert!(exact > 0.01);
    // One member: no disagreement, exactly zero (not NaN).
    let single = logistic_model(vec![members[0].clone()], false);
    let b1 =
        ensemble_disagreement(&single, &candidate(a), 0, &EntropySettings::default(), 0).unwrap();
    assert_eq!(b1.estimate, 0.0);
    // A latent model is refused (its disagreement BALD needs an explicit target).
    assert!(
        ensemble_disagreement(
            &logistic_model(members, true),
            &candidate(a),
            0,
            &EntropySettings::default(),
            0
        )
        .is_err()
    );
}

#[test]
fn weighted_particles_equal_the_equivalent_resampled_set() {
    // Dyadic weights, so the repeated set's cumulative weights hit the same breakpoints exactly.
    let points = vec![0.0, 0.0, 1.5, 0.5, -1.0, 1.0, 2.0, -1.5];
    let weighted = WeightedLatents {
        dim: 2,
        points: points.clone(),
        weights: vec![0.75, 0.125, 0.0625, 0.0625],
    };
    let mut repeated_points = Vec::new();
    for (i, copies) in [12, 2, 1, 1].into_iter().enumerate() {
        for _ in 0..copies {
            repeated_points.extend_from_slice(&points[2 * i..2 * i + 2]);
        }
    }
    let repeated = WeightedLatents::uniform(2, repeated_points);
    let settings = EntropySettings {
        mc_draws: 300,
        pairwise_limit: 400,
    };
    let t = candidate([1.1, -0.6]);
    // Gaussian, two members: Monte Carlo estimate, error and bounds all agree to rounding.
    let g = gaussian_model(vec![vec![1.0], vec![0.7]], 0.3);
    let a = latent_information_gain(&g, &t, 0, &weighted, &settings, 9).unwrap();
    let b = latent_information_gain(&g, &t, 0, &repeated, &settings, 9).unwrap();
    for (x, y) in [
        (a.estimate, b.estimate),
        (a.std_error, b.std_error),
        (a.lower, b.lower),
        (a.upper, b.upper),
    ] {
        assert!((x - y).abs() < 1e-12, "{a:?} vs {b:?}");
    }
    assert!(a.estimate > 0.1);
    // Ignoring the weights (the original code's particle BALD) gives another value.
    let unweighted = WeightedLatents::uniform(2, points);
    let c = latent_information_gain(&g, &t, 0, &unweighted, &settings, 9).unwrap();
    assert!((c.estimate - a.estimate).abs() > 4.0 * (a.std_error + c.std_error));
    // Bernoulli: exact values agree to rounding.
    let l = logistic_model(logistic_members(), true);
    let a = latent_information_gain(&l, &t, 0, &weighted, &settings, 0).unwrap();
    let b = latent_information_gain(&l, &t, 0, &repeated, &settings, 0).unwrap();
    assert!((a.estimate - b.estimate).abs() < 1e-14);
}

#[test]
fn negative_monte_carlo_estimates_are_clamped_and_flagged() {
    // Two hypotheses whose predictions differ by 10⁻³ standard deviations: I ≈ 1.25·10⁻⁷,
    // far below the noise of 32 draws, so about half the raw estimates are negative.
    let comps = vec![
        Component::Gaussian {
            mean: 0.0,
            std: 1.0,
        },
        Component::Gaussian {
            mean: 1e-3,
            std: 1.0,
        },
    ];
    let mix = GroupedMixture::new(&[0.5, 0.5], &[1.0], comps).unwrap();
    let settings = EntropySettings::default();
    let mut clamped = 0;
    for seed in 0..20 {
        let plan = McPlan::for_mixture(&mix, 32, seed).unwrap();
        let ig = information_gain(&mix, &plan, &settings).unwrap();
        assert!(ig.estimate >= 0.0 && ig.lower >= 0.0);
        assert_eq!(ig.clamped, ig.raw < 0.0);
        assert_eq!(ig.estimate, ig.raw.max(0.0));
        // The bounds are deterministic and tight here: both near 1.25e-7.
        assert!(ig.upper < 1e-6);
        clamped += ig.clamped as usize;
    }
    assert!(clamped > 0 && clamped < 20, "{clamped} of 20 clamped");
}

#[test]
fn mixture_entropy_estimate_and_bounds_bracket_the_integral() {
    let m = Mixture {
        components: vec![
            Conditional::Gaussian {
                mean: -1.0,
                std: 0.5,
            },
            Conditional::Gaussian {
                mean: 1.5,
                std: 1.0,
            },
            Conditional::Gaussian {
                mean: 0.2,
                std: 0.3,
            },
        ],
        weights: vec![0.3, 0.5, 0.2],
    };
    let truth = numeric_entropy(&m);
    let e = mixture_entropy(&m, &EntropySettings::default(), 3).unwrap();
    assert!(
        (e.estimate - truth).abs() < 4.0 * e.std_error,
        "{e:?} vs {truth}"
    );
    assert!(e.lower <= truth && truth <= e.upper, "{e:?} vs {truth}");
    let b = Mixture {
        components: vec![
            Conditional::Bernoulli { p: 0.2 },
            Conditional::Bernoulli { p: 0.9 },
        ],
        weights: vec![0.5, 0.5],
    };
    let h = mixture_entropy(&b, &EntropySettings::default(), 0).unwrap();
    let p: f64 = 0.55;
    assert!((h.estimate + p * p.ln() + (1.0 - p) * (1.0 - p).ln()).abs() < 1e-15);
}

// ---------------------------------------------------------------------------------------------
// Design
// ---------------------------------------------------------------------------------------------

/// Actions are the transition's globals, in the box [−1, 1]².
#[derive(Debug)]
struct Box2;

impl ContinuousActions for Box2 {
    type Action = [f64; 2];
    fn action_dim(&self) -> usize {
        2
    }
    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![-1.0, -1.0], vec![1.0, 1.0])
    }
    fn action_vector(&self, a: &[f64; 2]) -> Vec<f64> {
        a.to_vec()
    }
    fn action_from_vector(&self, _: &[f64; 2], x: &[f64]) -> [f64; 2] {
        [x[0], x[1]]
    }
    fn generic_transition<D: Scalar>(&self, _: &[f64; 2], x: &[D]) -> GenericTransition<D> {
        GenericTransition {
            objects: vec![0],
            object_features: vec![],
            globals: x.to_vec(),
        }
    }
}

#[test]
fn refinement_climbs_the_common_random_number_objective_to_the_best_corner() {
    let sigma = 0.5;
    let model = gaussian_model(vec![vec![1.0]], sigma);
    let belief = Belief::latent(&model, 0, gh_points([0.0, 0.0], chol(), 10)).unwrap();
    let plan = belief.mc_plan(400, 2).unwrap();
    let exact = |a: [f64; 2]| 0.5 * (1.0 + quad_form(a) / (sigma * sigma)).ln();
    // aᵀΣa is largest at ±(1, 1) (1.5, against 0.3 at ±(1, −1)).
    let best = exact([1.0, 1.0]);
    let settings = RefineSettings {
        steps: 60,
        ..RefineSettings::default()
    };
    let r = refine_action(&Box2, &belief, &[0.2, 0.1], &plan, &settings).unwrap();
    assert!(r.ascent.value > r.ascent.initial_value && r.ascent.accepted > 0);
    // The fixed-draw objective is a smooth approximation of the exact one; its maximiser on
    // the box is the same corner (the gradient points outwards everywhere).
    assert!(
        (r.action[0] - 1.0).abs() < 1e-2 && (r.action[1] - 1.0).abs() < 1e-2,
        "{:?}",
        r.action
    );
    assert!(exact(r.action) > 0.99 * best);
    // The whole pipeline: random candidates in the interior, refined beyond the best of them.
    let cands: Vec<[f64; 2]> = vec![[0.3, 0.1], [-0.2, 0.4], [0.1, -0.5], [0.45, 0.35]];
    let entropy = EntropySettings {
        mc_draws: 400,
        pairwise_limit: 0,
    };
    let plain = choose(&belief, &cands, |a| candidate(*a), &plan, &entropy).unwrap();
    assert_eq!(plain.index, 3);
    let refined = choose_refined(
        &Box2,
        &belief,
        &cands,
        |a| candidate(*a),
        &plan,
        &entropy,
        &settings,
    )
    .unwrap();
    assert!(refined.refined && refined.gain.estimate > plain.gain.estimate);
    assert!(exact(refined.action) > 0.99 * best);
}

#[test]
fn greedy_batches_condition_on_fantasised_outcomes() {
    // Prior N(0, I); a₁ = a₂ = (1, 0) measure z₁, a₃ = (0, 0.9) measures z₂ slightly less well.
    let model = gaussian_model(vec![vec![1.0]], 0.5);
    let identity = [[1.0, 0.0], [0.0, 1.0]];
    let belief = Belief::latent(&model, 0, gh_points([0.0, 0.0], identity, 16)).unwrap();
    let cands = vec![
        candidate([1.0, 0.0]),
        candidate([1.0, 0.0]),
        candidate([0.0, 0.9]),
        candidate([0.05, 0.05]),
    ];
    let entropy = EntropySettings::default();
    let batch = select_batch(&belief, &cands, 2, &entropy, 4).unwrap();
    // Alone, a₁ and a₂ tie and beat a₃ (½ ln 5 against ½ ln 4.24); after fantasising a₁'s
    // outcome, z₁ is known to variance 0.2 and a duplicate is worth only ½ ln 1.8 — so a₃.
    assert_eq!(batch.iter().map(|b| b.0).collect::<Vec<_>>(), vec![0, 2]);
    let plan = belief.mc_plan(entropy.mc_draws, 4).unwrap();
    let alone = belief.information(&cands[1], &plan, &entropy).unwrap();
    assert!(alone.estimate > batch[1].1.estimate);
    // Bernoulli outcomes fantasise the more probable label.
    let l = logistic_model(logistic_members(), true);
    let lb = Belief::latent(&l, 0, discrete_latent()).unwrap();
    let b = select_batch(&lb, &cands, 3, &entropy, 0).unwrap();
    assert_eq!(b.len(), 3);
    let mut picked: Vec<usize> = b.iter().map(|x| x.0).collect();
    picked.sort_unstable();
    picked.dedup();
    assert_eq!(picked.len(), 3, "distinct picks");
}

// ---------------------------------------------------------------------------------------------
// Planning
// ---------------------------------------------------------------------------------------------

/// r = −(y − goal)², optionally declared quadratic.
struct Miss {
    goal: f64,
    declare: bool,
}

impl Reward for Miss {
    fn reward<D: Scalar>(&self, y: D, _t: &GenericTransition<D>) -> D {
        let m = y - self.goal;
        -(m * m)
    }
    fn quadratic<D: Scalar>(&self, _t: &GenericTransition<D>) -> Option<QuadraticReward<D>> {
        self.declare.then(|| QuadraticReward {
            offset: D::zero(),
            weight: D::one(),
            goal: D::from(self.goal),
        })
    }
}

/// r(y) = y⁴ (to check quadrature exactness on a non-quadratic reward).
struct Quartic;
impl Reward for Quartic {
    fn reward<D: Scalar>(&self, y: D, _t: &GenericTransition<D>) -> D {
        y.powi(4)
    }
}

/// Stacking-style: r(1) = the first action coordinate (an "overhang"), r(0) = −1.
struct Overhang;
impl Reward for Overhang {
    fn reward<D: Scalar>(&self, y: D, t: &GenericTransition<D>) -> D {
        if y.re() >= 0.5 {
            t.globals[0]
        } else {
            D::from(-1.0)
        }
    }
}

#[test]
fn expected_rewards_use_closed_forms_and_exact_quadrature() {
    let sigma = 0.3;
    let model = gaussian_model(vec![vec![1.0], vec![1.3]], sigma);
    let belief = Belief::latent(&model, 0, gh_points([0.4, -0.2], chol(), 5)).unwrap();
    let t = candidate([0.8, 0.5]);
    let gh = GaussHermite::new(20).unwrap();
    let closed = expected_reward(
        &belief,
        &t,
        &Miss {
            goal: 0.7,
            declare: true,
        },
        &gh,
    )
    .unwrap();
    let quad = expected_reward(
        &belief,
        &t,
        &Miss {
            goal: 0.7,
            declare: false,
        },
        &gh,
    )
    .unwrap();
    // Quadrature is exact for a quadratic: agreement to rounding.
    assert!((closed - quad).abs() < 1e-12, "{closed} vs {quad}");
    // Against the mixture's moments: E[(y − g)²] = Var + (E y − g)².
    let p = belief.predictive(&t).unwrap();
    assert!((closed + p.variance() + (p.mean() - 0.7).powi(2)).abs() < 1e-12);
    // y⁴ per component: μ⁴ + 6μ²σ² + 3σ⁴, exact with 20 nodes.
    let quartic = expected_reward(&belief, &t, &Quartic, &gh).unwrap();
    let moment: f64 = p
        .components
        .iter()
        .zip(&p.weights)
        .map(|(c, w)| {
            let (m, v) = (c.mean(), c.variance());
            w * (m.powi(4) + 6.0 * m * m * v + 3.0 * v * v)
        })
        .sum();
    assert!((quartic - moment).abs() < 1e-12 * moment.abs().max(1.0));
    // Bernoulli: E[R] = p̄·r(1) + (1 − p̄)·r(0).
    let l = logistic_model(logistic_members(), true);
    let lb = Belief::latent(&l, 0, discrete_latent()).unwrap();
    let t = candidate([0.35, -0.9]);
    let p = lb.predictive(&t).unwrap().prob();
    let e = expected_reward(&lb, &t, &Overhang, &gh).unwrap();
    assert!((e - (p * 0.35 - (1.0 - p))).abs() < 1e-14);
}

#[test]
fn planning_picks_and_refines_the_action_of_least_expected_miss() {
    // y = a·z + ε with z ~ N(m, Σ): E[(y − g)²] = σ² + aᵀΣa + (aᵀm − g)², minimised at
    // a* = g (Σ + m mᵀ)⁻¹ m (inside the box for these numbers).
    let sigma = 0.2;
    let model = gaussian_model(vec![vec![1.0]], sigma);
    let m = [1.0, 0.5];
    let belief = Belief::latent(&model, 0, gh_points(m, chol(), 8)).unwrap();
    let goal = 0.6;
    let reward = Miss {
        goal,
        declare: false,
    };
    let s = [
        [SIGMA[0][0] + m[0] * m[0], SIGMA[0][1] + m[0] * m[1]],
        [SIGMA[1][0] + m[1] * m[0], SIGMA[1][1] + m[1] * m[1]],
    ];
    let det = s[0][0] * s[1][1] - s[0][1] * s[1][0];
    let a_star = [
        goal * (s[1][1] * m[0] - s[0][1] * m[1]) / det,
        goal * (-s[1][0] * m[0] + s[0][0] * m[1]) / det,
    ];
    assert!(a_star.iter().all(|v| v.abs() < 1.0));
    let value = |a: [f64; 2]| {
        let mean = a[0] * m[0] + a[1] * m[1];
        -(sigma * sigma + quad_form(a) + (mean - goal).powi(2))
    };
    let cands: Vec<[f64; 2]> = vec![[0.9, 0.9], [0.1, 0.1], [0.5, -0.3], [-0.4, 0.2]];
    let p = plan(
        &belief,
        &cands,
        |a| candidate(*a),
        &reward,
        &PlanSettings::default(),
    )
    .unwrap();
    let best = (0..cands.len())
        .max_by(|&i, &j| value(cands[i]).total_cmp(&value(cands[j])))
        .unwrap();
    assert_eq!(p.index, best);
    // Quadrature over 8² Gauss–Hermite points is exact for this quadratic in z.
    assert!((p.expected_reward - value(cands[best])).abs() < 1e-10);
    let settings = PlanSettings {
        refine: Some(RefineSettings {
            steps: 200,
            min_step: 1e-9,
            top: 2,
            ..RefineSettings::default()
        }),
        ..PlanSettings::default()
    };
    let r = plan_refined(
        &Box2,
        &belief,
        &cands,
        |a| candidate(*a),
        &reward,
        &settings,
    )
    .unwrap();
    assert!(r.refined);
    // Ascent with backtracking to 1e-9 of the box: the optimum value to 1e-6.
    assert!(
        (r.expected_reward - value(a_star)).abs() < 1e-6,
        "{} vs {} at {:?} (a* = {a_star:?})",
        r.expected_reward,
        value(a_star),
        r.action
    );
}
