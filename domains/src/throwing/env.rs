//! The throwing environment of the adaptation loop, and the goal-distance task.
//!
//! An episode is a new ball drawn from the hidden-property setting. Experiments are random
//! throws; the task is to land the ball at a goal distance, choosing the throw that minimises
//! the expected squared miss under the posterior predictive, E\[(y − g)²\] = Var\[y\] + (E\[y\] − g)².

use super::model::transition;
use super::{Ball, HiddenProperties, Throw, ThrowSimulator};
use ofm_dsl::model::Transition;
use ofm_dsl::network::Network;
use ofm_dsl::outcome::Likelihood;
use ofm_inference::acquisition::Belief;
use ofm_inference::active::{Environment, MetricError};
use rand::rngs::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A new ball to adapt to, thrown in the simulator.
#[derive(Clone, Debug)]
pub struct ThrowingEnv {
    sim: ThrowSimulator,
    setting: HiddenProperties,
    ball: Ball,
    new_object: usize,
    noise_sd: f64,
}

impl ThrowingEnv {
    /// An environment whose balls come from `setting`; the new ball has id `new_object` in
    /// transitions (use the number of training balls). Outcome noise s.d. `noise_sd` (m).
    pub fn new(setting: HiddenProperties, new_object: usize, noise_sd: f64) -> Self {
        ThrowingEnv {
            sim: ThrowSimulator::default(),
            setting,
            ball: Ball::default(),
            new_object,
            noise_sd,
        }
    }

    /// The current ball (its hidden properties are the ground truth).
    pub fn ball(&self) -> &Ball {
        &self.ball
    }

    /// Sets the ball (instead of drawing one at reset).
    pub fn set_ball(&mut self, ball: Ball) {
        self.ball = ball;
    }

    /// The simulator.
    pub fn simulator(&self) -> &ThrowSimulator {
        &self.sim
    }

    /// The noiseless distance of `throw` with the current ball.
    pub fn distance(&self, throw: &Throw) -> f64 {
        self.sim
            .simulate(&self.ball, throw)
            .map(|o| o.distance)
            .unwrap_or(f64::NAN)
    }
}

impl Environment for ThrowingEnv {
    type Action = Throw;

    fn reset(&mut self, rng: &mut ChaCha8Rng) {
        self.ball = self.setting.sample_ball(rng);
    }

    fn candidates(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Throw> {
        (0..n).map(|_| Throw::random(rng)).collect()
    }

    fn transition(&self, a: &Throw) -> Transition {
        transition(self.new_object, a.angle, a.spin, 0.0)
    }

    fn execute(&mut self, a: &Throw, rng: &mut ChaCha8Rng) -> f64 {
        let e: f64 = StandardNormal.sample(rng);
        self.distance(a) + self.noise_sd * e
    }

    fn new_object(&self) -> usize {
        self.new_object
    }
}

/// The goal task of one ball: goals drawn from the outcome distribution of random throws of
/// that ball, and the candidate throws the planner chooses among.
#[derive(Clone, Debug)]
pub struct GoalTask {
    /// Goal distances (m).
    pub goals: Vec<f64>,
    /// Candidate throws.
    pub candidates: Vec<Throw>,
}

impl GoalTask {
    /// `n_goals` goals (outcomes of random throws of the environment's ball) and
    /// `n_candidates` random candidate throws.
    pub fn sample(
        env: &ThrowingEnv,
        n_goals: usize,
        n_candidates: usize,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let goals = (0..n_goals)
            .map(|_| env.distance(&Throw::random(rng)))
            .filter(|g| g.is_finite())
            .collect();
        let candidates = (0..n_candidates).map(|_| Throw::random(rng)).collect();
        GoalTask { goals, candidates }
    }

    /// For each goal, the candidate minimising the expected squared miss under `belief`.
    pub fn plan<N: Network, L: Likelihood>(
        &self,
        env: &ThrowingEnv,
        belief: &Belief<'_, N, L>,
    ) -> Result<Vec<Throw>, MetricError> {
        // The predictive moments do not depend on the goal: one pass over the candidates.
        let moments: Vec<(f64, f64)> = self
            .candidates
            .iter()
            .map(|c| {
                let mix = belief.predictive(&env.transition(c))?;
                Ok((mix.mean(), mix.variance()))
            })
            .collect::<Result<_, MetricError>>()?;
        Ok(self
            .goals
            .iter()
            .map(|&g| {
                let best = moments
                    .iter()
                    .enumerate()
                    .map(|(i, &(m, v))| (i, v + (m - g) * (m - g)))
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map_or(0, |(i, _)| i);
                self.candidates[best]
            })
            .collect())
    }

    /// RMSE between the goals and the distances the planned throws achieve (noiseless).
    pub fn rmse<N: Network, L: Likelihood>(
        &self,
        env: &ThrowingEnv,
        belief: &Belief<'_, N, L>,
    ) -> Result<f64, MetricError> {
        let plans = self.plan(env, belief)?;
        let sq: f64 = plans
            .iter()
            .zip(&self.goals)
            .map(|(t, g)| (env.distance(t) - g).powi(2))
            .sum();
        Ok((sq / self.goals.len().max(1) as f64).sqrt())
    }
}

/// RMSE of the posterior predictive mean against held-out throws `(throw, distance)`.
pub fn prediction_rmse<N: Network, L: Likelihood>(
    env: &ThrowingEnv,
    belief: &Belief<'_, N, L>,
    held_out: &[(Throw, f64)],
) -> Result<f64, MetricError> {
    let mut sq = 0.0;
    for (t, y) in held_out {
        let mix = belief.predictive(&env.transition(t))?;
        sq += (mix.mean() - y).powi(2);
    }
    Ok((sq / held_out.len().max(1) as f64).sqrt())
}
