//! The adaptation phase (paper Algorithm 2): for a new object, repeatedly choose an
//! experiment, execute it in the environment, and update the belief about the object.
//!
//! ```text
//! reset the environment (a new object); record step 0 (prior belief, task metric)
//! for step = 1..=budget:
//!     candidates ← environment's random action sampler
//!     action     ← argmax information gain (optionally refined)  |  a uniform random candidate
//!     y          ← execute(action)
//!     learner.observe((X, action, y))        — warm: one IBIS update, or VI from the last q,
//!                                              or a few Adam steps on the baseline's weights
//!     record (action, y, gain, posterior mean/var, task metric)
//! ```
//!
//! **Learners** ([`Learner`]): [`LatentLearner`] infers the new object's latent with θ frozen,
//! by SMC (IBIS, incremental: one `update` per observation) or by VI (warm-started from the
//! previous q); the no-latent baseline [`crate::baseline::EnsembleLearner`] fine-tunes a deep
//! ensemble's weights instead. A learner exposes its [`Belief`]; information-gain acquisition
//! asks it about the latent (Eq. 3) or, for the baseline, about the ensemble member (BALD).
//! A single-member model (the M = 1 ablation) is just a latent model with one member.
//!
//! **Reproducibility.** Every random number comes from a ChaCha8 stream keyed by
//! `(seed, step, purpose)`: the environment's reset, candidate sampler and execution noise, the
//! random choice, the learner's update and belief draws, the metric. Two runs with the same
//! seed are bit-identical for any rayon thread count, and runs with different strategies but one
//! seed see the same object, the same candidate sets and the same execution noise at every step
//! (common random numbers across strategies).

use crate::acquisition::{AcquisitionError, Belief, EntropySettings, InformationGain, thin};
use crate::adapt::{AdaptError, SmcSettings, ViSettings, adapt_vi, particles_of};
use crate::design::{ContinuousActions, DesignError, RefineSettings, choose, choose_refined};
use crate::engine::RunError;
use crate::ensemble_target::EnsembleTarget;
use crate::predictive::WeightedLatents;
use crate::smc::{DiagonalGaussian, Ibis, SmcError, SmcState, particle_rng};
use crate::train::TrainError;
use ofm_dsl::distributions::{DiagNormal, Draw};
use ofm_dsl::model::{BuildError, DataError, Model, Transition};
use ofm_dsl::network::Network;
use ofm_dsl::outcome::Likelihood;
use rand::rngs::ChaCha8Rng;
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};
use std::fmt;

/// A user metric's failure.
pub type MetricError = Box<dyn std::error::Error + Send + Sync>;

/// Why the adaptation loop (or a learner) failed.
#[derive(Debug, thiserror::Error)]
pub enum ActiveError {
    /// Scoring or belief construction failed.
    #[error(transparent)]
    Acquisition(#[from] AcquisitionError),
    /// Experiment design failed.
    #[error(transparent)]
    Design(#[from] DesignError),
    /// VI adaptation failed.
    #[error(transparent)]
    Adapt(#[from] AdaptError),
    /// SMC failed.
    #[error("SMC: {0}")]
    Smc(#[from] SmcError),
    /// An observed transition does not fit the model.
    #[error("observation: {0}")]
    Data(#[from] DataError),
    /// The fine-tuning engine could not be set up.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// A fine-tuning run failed.
    #[error("fine-tuning: {0}")]
    Run(#[from] RunError),
    /// Updating the model failed.
    #[error("model: {0}")]
    Model(#[from] BuildError),
    /// The environment offered no candidates.
    #[error("step {step}: the environment offered no candidate actions")]
    NoCandidates {
        /// Step.
        step: usize,
    },
    /// The environment returned a NaN or infinite outcome.
    #[error("step {step}: the environment returned outcome {value}")]
    NonFiniteOutcome {
        /// Step.
        step: usize,
        /// The outcome.
        value: f64,
    },
    /// The environment's new object is not the learner's.
    #[error("the environment's new object is {environment}, the learner's {learner}")]
    ObjectMismatch {
        /// The environment's id.
        environment: usize,
        /// The learner's id.
        learner: usize,
    },
    /// A latent learner was given a model without latents.
    #[error("latent inference needs a model with latents (this one has none)")]
    NeedsLatents,
    /// The task metric failed.
    #[error("step {step}: task metric: {message}")]
    Metric {
        /// Step.
        step: usize,
        /// The metric's error message.
        message: String,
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

/// The world the new object lives in: it samples candidate actions, turns an action into the
/// transition the model sees, and executes it.
pub trait Environment {
    /// An action (e.g. a throw's angle and spin, or a block placement).
    type Action: Clone + fmt::Debug + Send + Sync;
    /// Starts an episode with a new object (drawn from `rng`).
    fn reset(&mut self, rng: &mut ChaCha8Rng);
    /// `n` random candidate actions.
    fn candidates(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Self::Action>;
    /// The transition the model sees for `action`, outcome unset (0).
    fn transition(&self, action: &Self::Action) -> Transition;
    /// Executes `action` and returns the outcome (raw units; 0/1 for binary outcomes).
    fn execute(&mut self, action: &Self::Action, rng: &mut ChaCha8Rng) -> f64;
    /// The id the new object has in transitions.
    fn new_object(&self) -> usize;
}

/// A summary of the belief about the new object's latent.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PosteriorSummary {
    /// Posterior mean (empty for a model without latents).
    pub mean: Vec<f64>,
    /// Posterior marginal variances.
    pub variance: Vec<f64>,
    /// Effective sample size of SMC particles (`None` for VI and the baseline).
    pub ess: Option<f64>,
}

/// What the adaptation loop needs of an inference method.
pub trait Learner {
    /// The model's network.
    type Net: Network;
    /// The model's likelihood.
    type Lik: Likelihood;
    /// The id of the object being adapted to.
    fn new_object(&self) -> usize;
    /// Observations absorbed so far.
    fn n_observed(&self) -> usize;
    /// Absorbs one more observation (warm: never refits from scratch). `seed` keys any
    /// randomness the update needs.
    fn observe(&mut self, t: &Transition, seed: u64) -> Result<(), ActiveError>;
    /// The current belief; `seed` keys any sampling (VI draws, particle thinning).
    fn belief(&self, seed: u64) -> Result<Belief<'_, Self::Net, Self::Lik>, ActiveError>;
    /// Posterior mean and variance of the latent.
    fn summary(&self) -> Result<PosteriorSummary, ActiveError>;
}

/// How a [`LatentLearner`] infers the latent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatentInference {
    /// Variational inference, warm-started from the previous q at every update.
    Vi {
        /// Optimisation settings of each update (the run seed is set per update).
        settings: ViSettings,
        /// Samples of q that represent the belief for acquisition.
        samples: usize,
    },
    /// SMC (IBIS), one incremental update per observation.
    Smc(SmcSettings),
}

impl LatentInference {
    /// VI with `steps` + `steps/2` annealed Adam steps per update and 128 belief samples:
    /// cheaper than [`ViSettings::default`] because every update starts from the last q.
    pub fn vi(steps: usize) -> Self {
        LatentInference::Vi {
            settings: ViSettings {
                steps,
                anneal_steps: steps / 2,
                ..ViSettings::default()
            },
            samples: 128,
        }
    }
    /// SMC with the default settings and `particles` particles.
    pub fn smc(particles: usize) -> Self {
        LatentInference::Smc(SmcSettings {
            particles,
            ..SmcSettings::default()
        })
    }
}

#[derive(Debug)]
enum LatentState<'a, N, L> {
    Vi {
        settings: ViSettings,
        samples: usize,
        data: Vec<Transition>,
        q: DiagNormal,
    },
    Smc {
        ibis: Ibis<DiagonalGaussian>,
        target: EnsembleTarget<'a, N, L>,
        state: Box<SmcState>,
    },
}

/// Infers a new object's latent under a trained, frozen model (VI or SMC).
#[derive(Debug)]
pub struct LatentLearner<'a, N, L> {
    model: &'a Model<N, L>,
    new_object: usize,
    max_points: usize,
    state: LatentState<'a, N, L>,
}

impl<'a, N: Network, L: Likelihood> LatentLearner<'a, N, L> {
    /// A learner for object `new_object` starting from the prior; `seed` keys SMC's streams.
    /// Beliefs are thinned to at most 256 weighted points for acquisition
    /// ([`LatentLearner::max_points`]).
    pub fn new(
        model: &'a Model<N, L>,
        new_object: usize,
        inference: LatentInference,
        seed: u64,
    ) -> Result<Self, ActiveError> {
        if model.latent_dim() == 0 {
            return Err(ActiveError::NeedsLatents);
        }
        let state = match inference {
            LatentInference::Vi { settings, samples } => {
                if samples == 0 {
                    return Err(ActiveError::Setting {
                        name: "samples",
                        value: 0.0,
                        reason: "at least one",
                    });
                }
                LatentState::Vi {
                    settings,
                    samples,
                    data: Vec::new(),
                    q: model.prior().clone(),
                }
            }
            LatentInference::Smc(settings) => {
                let target = EnsembleTarget::new(model, &[], new_object)?;
                let ibis = settings.engine(model)?;
                let state = Box::new(ibis.init(&target, seed)?);
                LatentState::Smc {
                    ibis,
                    target,
                    state,
                }
            }
        };
        Ok(LatentLearner {
            model,
            new_object,
            max_points: 256,
            state,
        })
    }

    /// Caps the number of weighted points a belief holds (SMC clouds are thinned by seeded
    /// systematic resampling beyond it); default 256.
    pub fn max_points(mut self, max_points: usize) -> Result<Self, ActiveError> {
        if max_points == 0 {
            return Err(ActiveError::Setting {
                name: "max_points",
                value: 0.0,
                reason: "at least one",
            });
        }
        self.max_points = max_points;
        Ok(self)
    }

    /// The model.
    pub fn model(&self) -> &'a Model<N, L> {
        self.model
    }

    /// The SMC state (None for VI).
    pub fn smc_state(&self) -> Option<&SmcState> {
        match &self.state {
            LatentState::Smc { state, .. } => Some(state),
            LatentState::Vi { .. } => None,
        }
    }

    /// The current q (None for SMC).
    pub fn q(&self) -> Option<&DiagNormal> {
        match &self.state {
            LatentState::Vi { q, .. } => Some(q),
            LatentState::Smc { .. } => None,
        }
    }

    fn points(&self, seed: u64) -> Result<WeightedLatents, ActiveError> {
        match &self.state {
            LatentState::Vi { q, samples, .. } => {
                let mut rng = particle_rng(seed, 0, 0, 0);
                let n = (*samples).min(self.max_points);
                let points: Vec<f64> = (0..n).flat_map(|_| q.draw(&mut rng)).collect();
                Ok(WeightedLatents::uniform(q.dim(), points))
            }
            LatentState::Smc { state, .. } => {
                Ok(thin(&particles_of(state)?, self.max_points, seed)?)
            }
        }
    }
}

impl<N: Network, L: Likelihood> Learner for LatentLearner<'_, N, L> {
    type Net = N;
    type Lik = L;

    fn new_object(&self) -> usize {
        self.new_object
    }

    fn n_observed(&self) -> usize {
        match &self.state {
            LatentState::Vi { data, .. } => data.len(),
            LatentState::Smc { state, .. } => state.n_absorbed(),
        }
    }

    fn observe(&mut self, t: &Transition, seed: u64) -> Result<(), ActiveError> {
        let (model, new_object) = (self.model, self.new_object);
        match &mut self.state {
            LatentState::Vi {
                settings, data, q, ..
            } => {
                data.push(t.clone());
                let mut s = settings.clone();
                s.config.seed = seed;
                match adapt_vi(model, data, new_object, &s, Some(q)) {
                    Ok((fitted, _)) => *q = fitted,
                    Err(e) => {
                        data.pop();
                        return Err(e.into());
                    }
                }
            }
            LatentState::Smc {
                ibis,
                target,
                state,
            } => {
                // A target that could not absorb the observation would be out of step with the
                // state, so validate by pushing onto a copy first.
                let mut next = target.clone();
                next.push(t, new_object)?;
                ibis.update(state, &next)?;
                *target = next;
            }
        }
        Ok(())
    }

    fn belief(&self, seed: u64) -> Result<Belief<'_, N, L>, ActiveError> {
        Ok(Belief::latent(
            self.model,
            self.new_object,
            self.points(seed)?,
        )?)
    }

    fn summary(&self) -> Result<PosteriorSummary, ActiveError> {
        Ok(match &self.state {
            LatentState::Vi { q, .. } => PosteriorSummary {
                mean: q.mean().to_vec(),
                variance: q.variance(),
                ess: None,
            },
            LatentState::Smc { state, .. } => {
                let w = particles_of(state)?;
                PosteriorSummary {
                    mean: w.mean(),
                    variance: w.variance(),
                    ess: Some(w.ess()),
                }
            }
        })
    }
}

/// How experiments are chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// Maximise information gain over the candidates (Eq. 3, or BALD for the baseline).
    #[default]
    InformationGain,
    /// A uniformly random candidate.
    Random,
}

/// Adaptation-loop settings. Defaults: 20 acquisitions, 100 candidates per step,
/// information-gain acquisition, 256 Monte Carlo draws, no refinement, seed 0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopSettings {
    /// Number of acquisitions.
    pub budget: usize,
    /// Candidates sampled per step.
    pub candidates: usize,
    /// Acquisition strategy.
    pub strategy: Strategy,
    /// Entropy estimation for Gaussian outcomes.
    pub entropy: EntropySettings,
    /// Gradient refinement (used by [`AdaptationLoop::run_refined`]).
    pub refine: Option<RefineSettings>,
    /// The run's seed.
    pub seed: u64,
}

impl Default for LoopSettings {
    fn default() -> Self {
        LoopSettings {
            budget: 20,
            candidates: 100,
            strategy: Strategy::InformationGain,
            entropy: EntropySettings::default(),
            refine: None,
            seed: 0,
        }
    }
}

/// One step of the loop; step 0 is the state before any data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord<A> {
    /// Step (0 = before any acquisition).
    pub step: usize,
    /// The action executed (None at step 0).
    pub action: Option<A>,
    /// Its outcome.
    pub outcome: Option<f64>,
    /// Its information gain when chosen (information-gain strategy only).
    pub gain: Option<InformationGain>,
    /// Whether gradient refinement produced the action.
    pub refined: bool,
    /// The belief after the step's observation.
    pub posterior: PosteriorSummary,
    /// The task metric after the step, if a metric was given.
    pub metric: Option<f64>,
}

/// The result of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopReport<A> {
    /// One record per step, step 0 first.
    pub records: Vec<StepRecord<A>>,
    /// The transitions observed, in order.
    pub data: Vec<Transition>,
}

type MetricFn<'m, E, N, L> =
    Box<dyn FnMut(&mut E, &Belief<'_, N, L>, &mut ChaCha8Rng) -> Result<f64, MetricError> + 'm>;

/// Stream purposes of the loop (the third word of a [`particle_rng`] key).
mod purpose {
    pub const RESET: u64 = 1_000;
    pub const CANDIDATES: u64 = 1_001;
    pub const CHOICE: u64 = 1_002;
    pub const EXECUTE: u64 = 1_003;
    pub const UPDATE: u64 = 1_004;
    pub const BELIEF: u64 = 1_005;
    pub const PLAN: u64 = 1_006;
    pub const METRIC: u64 = 1_007;
    pub const METRIC_BELIEF: u64 = 1_008;
}

fn stream(seed: u64, step: usize, purpose: u64) -> ChaCha8Rng {
    particle_rng(seed, step as u64, purpose, 0)
}

fn stream_seed(seed: u64, step: usize, purpose: u64) -> u64 {
    stream(seed, step, purpose).next_u64()
}

/// The adaptation loop (Algorithm 2), with an optional task metric evaluated after every step.
pub struct AdaptationLoop<'m, E, N, L> {
    settings: LoopSettings,
    metric: Option<MetricFn<'m, E, N, L>>,
}

impl<E, N, L> fmt::Debug for AdaptationLoop<'_, E, N, L> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("AdaptationLoop")
            .field("settings", &self.settings)
            .field("metric", &self.metric.is_some())
            .finish()
    }
}

impl<'m, E: Environment, N: Network, L: Likelihood> AdaptationLoop<'m, E, N, L> {
    /// A loop with these settings and no metric.
    pub fn new(settings: LoopSettings) -> Self {
        AdaptationLoop {
            settings,
            metric: None,
        }
    }

    /// A task metric evaluated after every step (and at step 0): it sees the environment, the
    /// learner's current belief and its own random stream (e.g. plan under the belief and
    /// execute the plan to measure regret or RMSE).
    #[must_use]
    pub fn metric<F>(mut self, f: F) -> Self
    where
        F: FnMut(&mut E, &Belief<'_, N, L>, &mut ChaCha8Rng) -> Result<f64, MetricError> + 'm,
    {
        self.metric = Some(Box::new(f));
        self
    }

    /// The settings.
    pub fn settings(&self) -> &LoopSettings {
        &self.settings
    }

    /// Runs the loop: candidates are scored as they are (no refinement).
    pub fn run<Lr>(
        &mut self,
        env: &mut E,
        learner: &mut Lr,
    ) -> Result<LoopReport<E::Action>, ActiveError>
    where
        Lr: Learner<Net = N, Lik = L>,
    {
        let entropy = self.settings.entropy.clone();
        self.run_with(env, learner, |env, belief, cands, plan| {
            Ok(choose(
                belief,
                cands,
                |a| env.transition(a),
                plan,
                &entropy,
            )?)
        })
    }

    /// Runs the loop with gradient refinement of the best candidates (`settings.refine`, or
    /// the default [`RefineSettings`] when unset).
    pub fn run_refined<Lr>(
        &mut self,
        env: &mut E,
        learner: &mut Lr,
    ) -> Result<LoopReport<<E as Environment>::Action>, ActiveError>
    where
        Lr: Learner<Net = N, Lik = L>,
        E: ContinuousActions<Action = <E as Environment>::Action> + Sync,
    {
        let entropy = self.settings.entropy.clone();
        let refine = self.settings.refine.clone().unwrap_or_default();
        self.run_with(env, learner, |env, belief, cands, plan| {
            Ok(choose_refined(
                env,
                belief,
                cands,
                |a| Environment::transition(env, a),
                plan,
                &entropy,
                &refine,
            )?)
        })
    }

    fn evaluate_metric<Lr: Learner<Net = N, Lik = L>>(
        &mut self,
        env: &mut E,
        learner: &Lr,
        step: usize,
    ) -> Result<Option<f64>, ActiveError> {
        let seed = self.settings.seed;
        let Some(metric) = self.metric.as_mut() else {
            return Ok(None);
        };
        let belief = learner.belief(stream_seed(seed, step, purpose::METRIC_BELIEF))?;
        let mut rng = stream(seed, step, purpose::METRIC);
        metric(env, &belief, &mut rng)
            .map(Some)
            .map_err(|e| ActiveError::Metric {
                step,
                message: e.to_string(),
            })
    }

    fn run_with<Lr, D>(
        &mut self,
        env: &mut E,
        learner: &mut Lr,
        design: D,
    ) -> Result<LoopReport<E::Action>, ActiveError>
    where
        Lr: Learner<Net = N, Lik = L>,
        D: Fn(
            &E,
            &Belief<'_, N, L>,
            &[E::Action],
            &crate::acquisition::McPlan,
        ) -> Result<crate::design::Choice<E::Action>, ActiveError>,
    {
        let seed = self.settings.seed;
        if self.settings.candidates == 0 {
            return Err(ActiveError::Setting {
                name: "candidates",
                value: 0.0,
                reason: "at least one",
            });
        }
        env.reset(&mut stream(seed, 0, purpose::RESET));
        if env.new_object() != learner.new_object() {
            return Err(ActiveError::ObjectMismatch {
                environment: env.new_object(),
                learner: learner.new_object(),
            });
        }
        let mut records = Vec::with_capacity(self.settings.budget + 1);
        let mut data = Vec::with_capacity(self.settings.budget);
        records.push(StepRecord {
            step: 0,
            action: None,
            outcome: None,
            gain: None,
            refined: false,
            posterior: learner.summary()?,
            metric: self.evaluate_metric(env, learner, 0)?,
        });
        for step in 1..=self.settings.budget {
            let candidates = env.candidates(
                self.settings.candidates,
                &mut stream(seed, step, purpose::CANDIDATES),
            );
            if candidates.is_empty() {
                return Err(ActiveError::NoCandidates { step });
            }
            let (action, gain, refined) = match self.settings.strategy {
                Strategy::Random => {
                    let i = stream(seed, step, purpose::CHOICE).random_range(0..candidates.len());
                    (candidates[i].clone(), None, false)
                }
                Strategy::InformationGain => {
                    let belief = learner.belief(stream_seed(seed, step, purpose::BELIEF))?;
                    let plan = belief.mc_plan(
                        self.settings.entropy.mc_draws,
                        stream_seed(seed, step, purpose::PLAN),
                    )?;
                    let choice = design(env, &belief, &candidates, &plan)?;
                    (choice.action, Some(choice.gain), choice.refined)
                }
            };
            let mut t = env.transition(&action);
            let y = env.execute(&action, &mut stream(seed, step, purpose::EXECUTE));
            if !y.is_finite() {
                return Err(ActiveError::NonFiniteOutcome { step, value: y });
            }
            t.outcome = y;
            learner.observe(&t, stream_seed(seed, step, purpose::UPDATE))?;
            data.push(t);
            records.push(StepRecord {
                step,
                action: Some(action),
                outcome: Some(y),
                gain,
                refined,
                posterior: learner.summary()?,
                metric: self.evaluate_metric(env, learner, step)?,
            });
        }
        Ok(LoopReport { records, data })
    }
}
