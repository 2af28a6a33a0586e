//! Planning: choose the action that maximises expected reward under the posterior predictive.
//!
//! The reward `r(y, X, a)` is a function of the outcome and of the observed state and action,
//! written once over the scalar ([`Reward`]) so that it can be differentiated with respect to
//! continuous action coordinates. Its expectation under the predictive mixture is computed
//! component by component, never from averaged network outputs:
//!
//! ```text
//! E[R] = Σ_c w_c E_c[r(y, X, a)]
//! ```
//!
//! * Bernoulli outcomes: `E[R] = p̄ r(1) + (1 − p̄) r(0)` with `p̄` the mixture's `P(y = 1)` —
//!   the stacking task's `R = −1·(1 − p̄) + r·p̄` is the reward `r(1) = overhang`, `r(0) = −1`;
//! * Gaussian outcomes: Gauss–Hermite quadrature per component ([`GaussHermite`]; exact for
//!   rewards polynomial in y of degree < 2n), or the closed form for quadratic rewards
//!   `r = c − w (y − g)²`: `E[r] = c − w (σ² + (μ − g)²)` ([`Reward::quadratic`]).
//!
//! [`plan`] scores a candidate set (in parallel) and [`plan_refined`] also refines the best few
//! by projected gradient ascent with num-dual forward mode.

use crate::acquisition::{AcquisitionError, Belief, Component, GenericTransition, GroupedMixture};
use crate::design::{
    Ascent, ContinuousActions, DesignError, RefineSettings, argmax, projected_ascent, refine_best,
};
use crate::target::GenericObjective;
use nalgebra::{DMatrix, SymmetricEigen};
use ofm_dsl::model::Transition;
use ofm_dsl::network::Network;
use ofm_dsl::outcome::Likelihood;
use ofm_dsl::scalar::Scalar;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// A reward `r(y, X, a)`, generic over the scalar. `t` carries the observed state and action as
/// the transition's features (raw units), so refinement differentiates through both.
pub trait Reward: Sync {
    /// The reward for outcome `y` in transition `t`.
    fn reward<D: Scalar>(&self, y: D, t: &GenericTransition<D>) -> D;

    /// If the reward is `offset − weight · (y − goal)²` for this transition, its coefficients;
    /// Gaussian expectations then use the closed form. Default: not quadratic.
    fn quadratic<D: Scalar>(&self, _t: &GenericTransition<D>) -> Option<QuadraticReward<D>> {
        None
    }
}

/// The coefficients of `r(y) = offset − weight · (y − goal)²`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QuadraticReward<D> {
    /// Constant term.
    pub offset: D,
    /// Weight of the squared miss.
    pub weight: D,
    /// The goal.
    pub goal: D,
}

/// Gauss–Hermite quadrature for expectations under a normal distribution:
/// `E[f(μ + σ Z)] ≈ Σ_j w_j f(μ + σ x_j)`, `Z ~ N(0, 1)`, exact for polynomials of degree
/// `< 2n`. Nodes and weights come from the eigen-decomposition of the Jacobi matrix of the
/// probabilists' Hermite polynomials (Golub–Welsch).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GaussHermite {
    nodes: Vec<f64>,
    weights: Vec<f64>,
}

impl GaussHermite {
    /// The `n`-point rule (`1 ≤ n ≤ 200`).
    pub fn new(n: usize) -> Result<Self, DesignError> {
        if !(1..=200).contains(&n) {
            return Err(DesignError::Setting {
                name: "quadrature_nodes",
                value: n as f64,
                reason: "between 1 and 200",
            });
        }
        // x He_k = He_{k+1} + k He_{k−1}: symmetric tridiagonal with off-diagonal √k.
        let j = DMatrix::from_fn(n, n, |r, c| {
            if r + 1 == c || c + 1 == r {
                (r.max(c) as f64).sqrt()
            } else {
                0.0
            }
        });
        let eig = SymmetricEigen::new(j);
        let mut pairs: Vec<(f64, f64)> = (0..n)
            .map(|i| (eig.eigenvalues[i], eig.eigenvectors[(0, i)].powi(2)))
            .collect();
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let total: f64 = pairs.iter().map(|p| p.1).sum();
        Ok(GaussHermite {
            nodes: pairs.iter().map(|p| p.0).collect(),
            weights: pairs.iter().map(|p| p.1 / total).collect(),
        })
    }
    /// Nodes x_j (standard-normal scale), ascending.
    pub fn nodes(&self) -> &[f64] {
        &self.nodes
    }
    /// Weights w_j (sum to 1).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    /// `E[f(Y)]` for `Y ~ N(mean, std²)`.
    pub fn expect<D: Scalar>(&self, mean: D, std: D, f: impl Fn(D) -> D) -> D {
        self.nodes
            .iter()
            .zip(&self.weights)
            .fold(D::zero(), |acc, (&x, &w)| acc + f(mean + std * x) * w)
    }
}

/// Planning settings. Defaults: 20 quadrature nodes, no refinement.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanSettings {
    /// Gauss–Hermite nodes for Gaussian outcomes with non-quadratic rewards.
    pub quadrature_nodes: usize,
    /// Gradient refinement of the best candidates.
    pub refine: Option<RefineSettings>,
}

impl Default for PlanSettings {
    fn default() -> Self {
        PlanSettings {
            quadrature_nodes: 20,
            refine: None,
        }
    }
}

/// `E[r(y, t)]` under a predictive mixture, over any scalar.
pub fn expected_reward_of<D: Scalar, R: Reward>(
    mix: &GroupedMixture<D>,
    t: &GenericTransition<D>,
    reward: &R,
    quadrature: &GaussHermite,
) -> D {
    let weight = |g: usize, k: usize| mix.group_weights()[g] * mix.within_weights()[k];
    if mix.is_bernoulli() {
        let mut p = D::zero();
        for g in 0..mix.n_groups() {
            for k in 0..mix.n_within() {
                if let Component::Bernoulli { log_p, .. } = *mix.component(g, k) {
                    p += log_p.exp() * weight(g, k);
                }
            }
        }
        let (r1, r0) = (reward.reward(D::one(), t), reward.reward(D::zero(), t));
        return r1 * p + r0 * (-p + 1.0);
    }
    let quadratic = reward.quadratic(t);
    let mut total = D::zero();
    for g in 0..mix.n_groups() {
        for k in 0..mix.n_within() {
            let w = weight(g, k);
            if w == 0.0 {
                continue;
            }
            if let Component::Gaussian { mean, std } = *mix.component(g, k) {
                let e = match quadratic {
                    Some(q) => {
                        let miss = mean - q.goal;
                        q.offset - q.weight * (std * std + miss * miss)
                    }
                    None => quadrature.expect(mean, std, |y| reward.reward(y, t)),
                };
                total += e * w;
            }
        }
    }
    total
}

/// `E[r]` for one candidate transition under the belief's predictive.
pub fn expected_reward<N: Network, L: Likelihood, R: Reward>(
    belief: &Belief<'_, N, L>,
    t: &Transition,
    reward: &R,
    quadrature: &GaussHermite,
) -> Result<f64, AcquisitionError> {
    let mix = belief.grouped(t)?;
    Ok(expected_reward_of(
        &mix,
        &GenericTransition::of(t),
        reward,
        quadrature,
    ))
}

/// Expected rewards of every candidate transition, in parallel (thread-count independent).
pub fn score_plans<N: Network, L: Likelihood, R: Reward>(
    belief: &Belief<'_, N, L>,
    candidates: &[Transition],
    reward: &R,
    quadrature: &GaussHermite,
) -> Result<Vec<f64>, AcquisitionError> {
    candidates
        .par_iter()
        .map(|t| expected_reward(belief, t, reward, quadrature))
        .collect()
}

/// A planned action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan<A> {
    /// The candidate it came from.
    pub index: usize,
    /// The action.
    pub action: A,
    /// Its expected reward.
    pub expected_reward: f64,
    /// Whether gradient refinement produced it.
    pub refined: bool,
    /// Every candidate's expected reward, in candidate order.
    pub scores: Vec<f64>,
}

/// The candidate with the largest expected reward (the first on ties).
pub fn plan<N, L, R, A, F>(
    belief: &Belief<'_, N, L>,
    candidates: &[A],
    transition: F,
    reward: &R,
    settings: &PlanSettings,
) -> Result<Plan<A>, DesignError>
where
    N: Network,
    L: Likelihood,
    R: Reward,
    A: Clone,
    F: Fn(&A) -> Transition,
{
    let quadrature = GaussHermite::new(settings.quadrature_nodes)?;
    let ts: Vec<Transition> = candidates.iter().map(transition).collect();
    let scores = score_plans(belief, &ts, reward, &quadrature)?;
    let index = argmax(scores.iter().copied()).ok_or(DesignError::NoCandidates)?;
    Ok(Plan {
        index,
        action: candidates[index].clone(),
        expected_reward: scores[index],
        refined: false,
        scores,
    })
}

/// Expected reward of an action as a function of its continuous coordinates.
struct RewardObjective<'b, 'a, C: ContinuousActions, N, L, R> {
    space: &'b C,
    like: &'b C::Action,
    belief: &'b Belief<'a, N, L>,
    reward: &'b R,
    quadrature: &'b GaussHermite,
}

impl<C: ContinuousActions, N: Network, L: Likelihood, R: Reward> GenericObjective
    for RewardObjective<'_, '_, C, N, L, R>
{
    fn eval<D: Scalar>(&self, x: &[D]) -> D {
        let t = self.space.generic_transition(self.like, x);
        match self.belief.grouped_generic(&t) {
            Ok(mix) => expected_reward_of(&mix, &t, self.reward, self.quadrature),
            Err(_) => D::from(f64::NAN),
        }
    }
}

/// Refines one action's expected reward by projected gradient ascent.
pub fn refine_plan<C, N, L, R>(
    space: &C,
    belief: &Belief<'_, N, L>,
    action: &C::Action,
    reward: &R,
    quadrature: &GaussHermite,
    settings: &RefineSettings,
) -> Result<(C::Action, Ascent), DesignError>
where
    C: ContinuousActions,
    N: Network,
    L: Likelihood,
    R: Reward,
{
    let x0 = space.action_vector(action);
    if x0.len() != space.action_dim() {
        return Err(DesignError::Dimension {
            what: "action vector",
            expected: space.action_dim(),
            found: x0.len(),
        });
    }
    belief.grouped_generic(&space.generic_transition::<f64>(action, &x0))?;
    let (lo, hi) = space.action_bounds();
    let objective = RewardObjective {
        space,
        like: action,
        belief,
        reward,
        quadrature,
    };
    let ascent = projected_ascent(&objective, &x0, &lo, &hi, settings)?;
    Ok((space.action_from_vector(action, &ascent.x), ascent))
}

/// As [`plan`], then refines the best `settings.refine.top` candidates (if refinement is set)
/// and returns the best action found, rescored by the same expectation as the candidates.
pub fn plan_refined<C, N, L, R, F>(
    space: &C,
    belief: &Belief<'_, N, L>,
    candidates: &[C::Action],
    transition: F,
    reward: &R,
    settings: &PlanSettings,
) -> Result<Plan<C::Action>, DesignError>
where
    C: ContinuousActions + Sync,
    C::Action: Send + Sync,
    N: Network,
    L: Likelihood,
    R: Reward,
    F: Fn(&C::Action) -> Transition + Sync,
{
    let mut best = plan(belief, candidates, &transition, reward, settings)?;
    let Some(refine) = &settings.refine else {
        return Ok(best);
    };
    let quadrature = GaussHermite::new(settings.quadrature_nodes)?;
    let refined = refine_best(&best.scores, refine.top, |i| {
        let (action, _) = refine_plan(space, belief, &candidates[i], reward, &quadrature, refine)?;
        let value = expected_reward(belief, &transition(&action), reward, &quadrature)?;
        Ok::<_, DesignError>((action, value))
    })?;
    for (i, action, value) in refined {
        if value > best.expected_reward {
            best.index = i;
            best.action = action;
            best.expected_reward = value;
            best.refined = true;
        }
    }
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gauss_hermite_integrates_normal_moments_exactly() {
        // E[Z^k] = (k − 1)!! for even k, 0 for odd k; n = 5 is exact up to degree 9.
        let gh = GaussHermite::new(5).unwrap();
        let moments = [1.0, 0.0, 1.0, 0.0, 3.0, 0.0, 15.0, 0.0, 105.0, 0.0];
        for (k, &m) in moments.iter().enumerate() {
            let e = gh.expect(0.0, 1.0, |z: f64| z.powi(k as i32));
            // Eigen-decomposition accuracy ~1e-14 relative, times the moment's size.
            assert!((e - m).abs() < 1e-12 * m.max(1.0), "k = {k}: {e} vs {m}");
        }
        // Shifted and scaled: E[Y²] = μ² + σ² for Y ~ N(2, 3²).
        let e = gh.expect(2.0, 3.0, |y: f64| y * y);
        assert!((e - 13.0).abs() < 1e-12);
        // One node: the mean.
        let gh1 = GaussHermite::new(1).unwrap();
        assert_eq!(gh1.nodes(), &[0.0]);
        assert!(GaussHermite::new(0).is_err());
    }
}
