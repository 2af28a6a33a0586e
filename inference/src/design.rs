//! Experiment design: score a candidate set by information gain, pick the best, optionally
//! refine the best few by gradient ascent on their continuous coordinates, and choose batches
//! greedily.
//!
//! **Refinement.** An environment that can express its action as a vector implements
//! [`ContinuousActions`]: it maps an action vector, generic over the scalar, to the
//! transition's features. The information objective is then a differentiable function of the
//! action — the network's generic forward pass, the likelihood's generic log-density and the
//! Monte Carlo estimator with its draws held fixed (common random numbers, a [`McPlan`]) — and
//! num-dual forward mode gives its gradient ([`value_and_gradient`]). [`projected_ascent`]
//! climbs it inside the action box with a backtracking step, accepting only steps that
//! increase the objective, so a refined action never scores below its starting point on the
//! fixed draws.
//!
//! **Batches.** [`select_batch`] picks k points greedily, conditioning the belief on the
//! *fantasised* outcome of each pick before scoring the next (the "believer" heuristic): the
//! predictive mean for Gaussian outcomes, the more probable label for Bernoulli outcomes.
//! Conditioning reweights the hypotheses by their likelihood of that outcome, so a candidate
//! whose information duplicates an earlier pick loses most of its score. (Conditioning on the
//! expected *reweighting* instead would change nothing: the posterior is a martingale.)

use crate::acquisition::{
    AcquisitionError, Belief, EntropySettings, GenericTransition, InformationGain, McPlan,
    information_objective,
};
use crate::target::{GenericObjective, value_and_gradient};
use ofm_dsl::model::Transition;
use ofm_dsl::network::Network;
use ofm_dsl::outcome::{Conditional, Likelihood};
use ofm_dsl::scalar::Scalar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Why a design or planning step failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DesignError {
    /// Computing a score failed.
    #[error(transparent)]
    Acquisition(#[from] AcquisitionError),
    /// No candidates to choose from.
    #[error("no candidate actions")]
    NoCandidates,
    /// An action box coordinate is not a finite interval with lower < upper.
    #[error("action coordinate {coordinate} has bounds [{lower}, {upper}]")]
    Bounds {
        /// Coordinate.
        coordinate: usize,
        /// Lower bound.
        lower: f64,
        /// Upper bound.
        upper: f64,
    },
    /// A vector has the wrong length.
    #[error("{what}: expected {expected} coordinates, found {found}")]
    Dimension {
        /// Which vector.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Length found.
        found: usize,
    },
    /// The objective is not finite at the starting point.
    #[error("objective is {value} at the starting action {x:?}")]
    NonFiniteObjective {
        /// Objective value.
        value: f64,
        /// Starting point.
        x: Vec<f64>,
    },
    /// A setting is out of range.
    #[error("invalid setting {name} = {value}: {reason}")]
    Setting {
        /// Setting.
        name: &'static str,
        /// Value.
        value: f64,
        /// Valid range.
        reason: &'static str,
    },
}

/// An environment whose actions have continuous coordinates (some or all), for gradient
/// refinement. `generic_transition(like, action_vector(like))` must have the features of the
/// environment's transition for `like`; coordinates not in the vector (e.g. which block to
/// pick) are taken from `like`.
pub trait ContinuousActions {
    /// The action type.
    type Action: Clone;
    /// Number of continuous coordinates.
    fn action_dim(&self) -> usize;
    /// The box `[lower, upper]` the coordinates live in (finite, lower < upper).
    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>);
    /// The continuous coordinates of an action.
    fn action_vector(&self, action: &Self::Action) -> Vec<f64>;
    /// The action with coordinates `x` and every other part taken from `like`.
    fn action_from_vector(&self, like: &Self::Action, x: &[f64]) -> Self::Action;
    /// The transition features of the action with coordinates `x` (other parts from `like`),
    /// over any scalar.
    fn generic_transition<D: Scalar>(&self, like: &Self::Action, x: &[D]) -> GenericTransition<D>;
}

/// Gradient refinement settings. Defaults: refine the 3 best candidates, at most 20 gradient
/// evaluations each, first step 0.1 of the box width (in the gradient's direction), halved on
/// every failed step down to 10⁻³, doubled (up to 0.5) after a success.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineSettings {
    /// Candidates to refine (the best by score).
    pub top: usize,
    /// Gradient evaluations per refinement.
    pub steps: usize,
    /// First step length, as a fraction of the box width.
    pub initial_step: f64,
    /// Stop when the step falls below this fraction of the box width.
    pub min_step: f64,
}

impl Default for RefineSettings {
    fn default() -> Self {
        RefineSettings {
            top: 3,
            steps: 20,
            initial_step: 0.1,
            min_step: 1e-3,
        }
    }
}

impl RefineSettings {
    fn validate(&self) -> Result<(), DesignError> {
        let checks = [
            ("initial_step", self.initial_step),
            ("min_step", self.min_step),
        ];
        for (name, value) in checks {
            if !(value > 0.0 && value.is_finite()) {
                return Err(DesignError::Setting {
                    name,
                    value,
                    reason: "positive and finite",
                });
            }
        }
        Ok(())
    }
}

/// Scores every candidate transition (in parallel; each score depends only on its candidate,
/// so the result does not depend on the thread count).
pub fn score_candidates<N: Network, L: Likelihood>(
    belief: &Belief<'_, N, L>,
    candidates: &[Transition],
    plan: &McPlan,
    entropy: &EntropySettings,
) -> Result<Vec<InformationGain>, AcquisitionError> {
    candidates
        .par_iter()
        .map(|t| belief.information(t, plan, entropy))
        .collect()
}

/// Index of the largest value (the first on ties; NaN never wins), `None` if empty or all NaN.
pub fn argmax(values: impl IntoIterator<Item = f64>) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (i, v) in values.into_iter().enumerate() {
        if v.is_nan() {
            continue;
        }
        if best.is_none_or(|(_, b)| v > b) {
            best = Some((i, v));
        }
    }
    best.map(|(i, _)| i)
}

/// The result of [`projected_ascent`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ascent {
    /// Final point.
    pub x: Vec<f64>,
    /// Objective there (f64 evaluation).
    pub value: f64,
    /// Objective at the starting point.
    pub initial_value: f64,
    /// Steps accepted.
    pub accepted: usize,
    /// Objective evaluations (gradient evaluations count once).
    pub evaluations: usize,
}

fn check_box(lo: &[f64], hi: &[f64], dim: usize) -> Result<(), DesignError> {
    for (what, v) in [("lower bounds", lo), ("upper bounds", hi)] {
        if v.len() != dim {
            return Err(DesignError::Dimension {
                what,
                expected: dim,
                found: v.len(),
            });
        }
    }
    for (coordinate, (&lower, &upper)) in lo.iter().zip(hi).enumerate() {
        if !(lower.is_finite() && upper.is_finite() && lower < upper) {
            return Err(DesignError::Bounds {
                coordinate,
                lower,
                upper,
            });
        }
    }
    Ok(())
}

/// Maximises `f` over the box `[lo, hi]` from `x0` (clipped into the box): steps along the
/// gradient (num-dual forward mode) scaled by the box widths, projected back into the box,
/// accepted only if the objective increases; a rejected step halves the step length, an
/// accepted one doubles it (capped at half the box). Deterministic.
pub fn projected_ascent<F: GenericObjective + ?Sized>(
    f: &F,
    x0: &[f64],
    lo: &[f64],
    hi: &[f64],
    settings: &RefineSettings,
) -> Result<Ascent, DesignError> {
    settings.validate()?;
    check_box(lo, hi, x0.len())?;
    let clip = |x: &mut [f64]| {
        for ((v, &l), &h) in x.iter_mut().zip(lo).zip(hi) {
            *v = v.clamp(l, h);
        }
    };
    let mut x = x0.to_vec();
    clip(&mut x);
    let mut value = f.eval::<f64>(&x);
    if !value.is_finite() {
        return Err(DesignError::NonFiniteObjective { value, x });
    }
    let initial_value = value;
    let width: Vec<f64> = lo.iter().zip(hi).map(|(l, h)| h - l).collect();
    let mut step = settings.initial_step;
    let (mut accepted, mut evaluations) = (0, 1);
    'outer: for _ in 0..settings.steps {
        let (_, grad) = value_and_gradient(f, &x);
        evaluations += 1;
        // Ascent direction in box-scaled coordinates u = (x − lo)/width: ∂f/∂u = g ⊙ width.
        let gu: Vec<f64> = grad.iter().zip(&width).map(|(g, w)| g * w).collect();
        let norm = gu.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm > 0.0 && norm.is_finite()) {
            break;
        }
        loop {
            let mut trial: Vec<f64> = x
                .iter()
                .zip(&gu)
                .zip(&width)
                .map(|((xi, g), w)| xi + step * w * g / norm)
                .collect();
            clip(&mut trial);
            let v = f.eval::<f64>(&trial);
            evaluations += 1;
            if v > value {
                x = trial;
                value = v;
                accepted += 1;
                step = (step * 2.0).min(0.5);
                break;
            }
            step *= 0.5;
            if step < settings.min_step {
                break 'outer;
            }
        }
    }
    Ok(Ascent {
        x,
        value,
        initial_value,
        accepted,
        evaluations,
    })
}

/// The information objective of one action as a function of its continuous coordinates.
struct GainObjective<'b, 'a, C: ContinuousActions, N, L> {
    space: &'b C,
    like: &'b C::Action,
    belief: &'b Belief<'a, N, L>,
    plan: &'b McPlan,
}

impl<C: ContinuousActions, N: Network, L: Likelihood> GenericObjective
    for GainObjective<'_, '_, C, N, L>
{
    fn eval<D: Scalar>(&self, x: &[D]) -> D {
        let t = self.space.generic_transition(self.like, x);
        match self
            .belief
            .grouped_generic(&t)
            .and_then(|m| information_objective(&m, self.plan))
        {
            Ok(v) => v,
            // Reported as NaN, which the ascent never accepts; the starting point is checked
            // with full errors by the caller.
            Err(_) => D::from(f64::NAN),
        }
    }
}

/// A refined action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Refined<A> {
    /// The refined action.
    pub action: A,
    /// The ascent's trace summary (objective = unclamped information on the fixed draws).
    pub ascent: Ascent,
}

/// Refines `action` by projected gradient ascent of its information on the fixed draws `plan`.
pub fn refine_action<C: ContinuousActions, N: Network, L: Likelihood>(
    space: &C,
    belief: &Belief<'_, N, L>,
    action: &C::Action,
    plan: &McPlan,
    settings: &RefineSettings,
) -> Result<Refined<C::Action>, DesignError> {
    let x0 = space.action_vector(action);
    if x0.len() != space.action_dim() {
        return Err(DesignError::Dimension {
            what: "action vector",
            expected: space.action_dim(),
            found: x0.len(),
        });
    }
    // Full errors at the start (the objective itself can only report NaN).
    let t0 = space.generic_transition::<f64>(action, &x0);
    information_objective(&belief.grouped_generic(&t0)?, plan)?;
    let (lo, hi) = space.action_bounds();
    let objective = GainObjective {
        space,
        like: action,
        belief,
        plan,
    };
    let ascent = projected_ascent(&objective, &x0, &lo, &hi, settings)?;
    Ok(Refined {
        action: space.action_from_vector(action, &ascent.x),
        ascent,
    })
}

/// The chosen experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Choice<A> {
    /// The candidate it came from.
    pub index: usize,
    /// The action (refined, if `refined`).
    pub action: A,
    /// Its information gain.
    pub gain: InformationGain,
    /// Whether gradient refinement produced the action.
    pub refined: bool,
    /// Every candidate's score, in candidate order.
    pub scores: Vec<InformationGain>,
}

/// Scores `candidates` and returns the one with the largest estimated information gain (the
/// first on ties).
pub fn choose<N: Network, L: Likelihood, A: Clone, F: Fn(&A) -> Transition>(
    belief: &Belief<'_, N, L>,
    candidates: &[A],
    transition: F,
    plan: &McPlan,
    entropy: &EntropySettings,
) -> Result<Choice<A>, DesignError> {
    let ts: Vec<Transition> = candidates.iter().map(&transition).collect();
    let scores = score_candidates(belief, &ts, plan, entropy)?;
    let index = argmax(scores.iter().map(|s| s.estimate)).ok_or(DesignError::NoCandidates)?;
    Ok(Choice {
        index,
        action: candidates[index].clone(),
        gain: scores[index],
        refined: false,
        scores,
    })
}

/// As [`choose`], then refines the `settings.top` best candidates by gradient ascent and
/// returns the best of the refined actions and the unrefined winner, each rescored by the
/// same estimator as the candidates.
pub fn choose_refined<C, N, L, F>(
    space: &C,
    belief: &Belief<'_, N, L>,
    candidates: &[C::Action],
    transition: F,
    plan: &McPlan,
    entropy: &EntropySettings,
    settings: &RefineSettings,
) -> Result<Choice<C::Action>, DesignError>
where
    C: ContinuousActions + Sync,
    C::Action: Sync + Send,
    N: Network,
    L: Likelihood,
    F: Fn(&C::Action) -> Transition + Sync,
{
    let mut choice = choose(belief, candidates, &transition, plan, entropy)?;
    let estimates: Vec<f64> = choice.scores.iter().map(|s| s.estimate).collect();
    let refined = refine_best(&estimates, settings.top, |i| {
        let r = refine_action(space, belief, &candidates[i], plan, settings)?;
        let gain = belief.information(&transition(&r.action), plan, entropy)?;
        Ok::<_, DesignError>((r.action, gain))
    })?;
    for (i, action, gain) in refined {
        if gain.estimate > choice.gain.estimate {
            choice.index = i;
            choice.action = action;
            choice.gain = gain;
            choice.refined = true;
        }
    }
    Ok(choice)
}

/// Runs `refine` on the indices of the `top` best `scores` (best first, ties by index so the
/// order is deterministic), in parallel, and returns `(index, refined action, its value)` in
/// that order — the shared second stage of [`choose_refined`] and
/// [`plan_refined`](crate::planning::plan_refined).
pub(crate) fn refine_best<A, V, E, F>(
    scores: &[f64],
    top: usize,
    refine: F,
) -> Result<Vec<(usize, A, V)>, E>
where
    A: Send,
    V: Send,
    E: Send,
    F: Fn(usize) -> Result<(A, V), E> + Sync,
{
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(top);
    order
        .into_par_iter()
        .map(|i| refine(i).map(|(action, value)| (i, action, value)))
        .collect()
}

/// The outcome assumed for a pick in greedy batch design: the predictive mean for Gaussian
/// outcomes, the more probable label for Bernoulli outcomes.
fn fantasy<N: Network, L: Likelihood>(
    belief: &Belief<'_, N, L>,
    t: &Transition,
) -> Result<f64, AcquisitionError> {
    let p = belief.predictive(t)?;
    Ok(match p.components.first() {
        Some(Conditional::Bernoulli { .. }) => {
            if p.prob() >= 0.5 {
                1.0
            } else {
                0.0
            }
        }
        _ => p.mean(),
    })
}

/// Greedy batch of `k` distinct candidates (fewer if there are fewer candidates): each pick
/// maximises information under the belief conditioned on the fantasised outcomes of the
/// earlier picks (see the [module docs](self)). Pick `j` uses Monte Carlo draws seeded
/// `seed + j` (a conditioned belief has new weights, so new draws). Returns `(index, gain)` per
/// pick, the gain as scored when it was picked.
pub fn select_batch<N: Network, L: Likelihood>(
    belief: &Belief<'_, N, L>,
    candidates: &[Transition],
    k: usize,
    entropy: &EntropySettings,
    seed: u64,
) -> Result<Vec<(usize, InformationGain)>, DesignError> {
    if candidates.is_empty() {
        return Err(DesignError::NoCandidates);
    }
    let mut current = belief.clone();
    let mut chosen: Vec<(usize, InformationGain)> = Vec::with_capacity(k);
    for j in 0..k.min(candidates.len()) {
        let plan = current.mc_plan(entropy.mc_draws, seed.wrapping_add(j as u64))?;
        let scores = score_candidates(&current, candidates, &plan, entropy)?;
        let index = argmax(scores.iter().enumerate().map(|(i, s)| {
            if chosen.iter().any(|(c, _)| *c == i) {
                f64::NAN
            } else {
                s.estimate
            }
        }))
        .ok_or(DesignError::NoCandidates)?;
        chosen.push((index, scores[index]));
        let y = fantasy(&current, &candidates[index])?;
        current = current.conditioned(&candidates[index], y)?;
    }
    Ok(chosen)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f(x) = −(x₀ − 0.3)² − 2(x₁ + 0.7)²: the ascent reaches the interior maximum, and a
    /// maximum outside the box is met at the boundary.
    struct Bowl {
        centre: [f64; 2],
    }
    impl GenericObjective for Bowl {
        fn eval<D: Scalar>(&self, x: &[D]) -> D {
            let a = x[0] - self.centre[0];
            let b = x[1] - self.centre[1];
            -(a * a) - b * b * 2.0
        }
    }

    #[test]
    fn ascent_finds_interior_and_boundary_maxima_and_never_decreases() {
        let s = RefineSettings {
            steps: 200,
            min_step: 1e-9,
            ..RefineSettings::default()
        };
        let r = projected_ascent(
            &Bowl {
                centre: [0.3, -0.7],
            },
            &[0.9, 0.9],
            &[-1.0, -1.0],
            &[1.0, 1.0],
            &s,
        )
        .unwrap();
        // Backtracking to a step of 1e-9 of the width: the maximiser is found to ~1e-4.
        assert!(
            (r.x[0] - 0.3).abs() < 1e-3 && (r.x[1] + 0.7).abs() < 1e-3,
            "{:?}",
            r.x
        );
        assert!(r.value >= r.initial_value);
        let r = projected_ascent(
            &Bowl { centre: [3.0, 0.0] },
            &[0.0, 0.5],
            &[-1.0, -1.0],
            &[1.0, 1.0],
            &s,
        )
        .unwrap();
        assert_eq!(r.x[0], 1.0);
        assert!(r.x[1].abs() < 1e-3);
    }

    #[test]
    fn bad_boxes_are_errors() {
        let s = RefineSettings::default();
        let bowl = Bowl { centre: [0.0, 0.0] };
        assert_eq!(
            projected_ascent(&bowl, &[0.0, 0.0], &[0.0, 1.0], &[1.0, 1.0], &s).unwrap_err(),
            DesignError::Bounds {
                coordinate: 1,
                lower: 1.0,
                upper: 1.0
            }
        );
        assert!(matches!(
            projected_ascent(&bowl, &[0.0], &[0.0, 1.0], &[1.0, 2.0], &s),
            Err(DesignError::Dimension { .. })
        ));
    }

    #[test]
    fn argmax_prefers_the_first_and_skips_nan() {
        assert_eq!(argmax([1.0, 3.0, 3.0, f64::NAN]), Some(1));
        assert_eq!(argmax([f64::NAN, 0.0]), Some(1));
        assert_eq!(argmax(Vec::<f64>::new()), None);
    }
}
