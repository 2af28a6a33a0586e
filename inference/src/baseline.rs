//! The paper's baselines.
//!
//! * **No-latent deep ensemble** ([`EnsembleLearner`]): a [`Model`] declared with
//!   [`Latents::none()`](ofm_dsl::model::Latents::none), trained on the training data as a
//!   plain deep ensemble, then adapted to a new object by *updating its weights*: after every
//!   new datum, a few Adam steps on all of the object's data so far, warm-started from the
//!   current weights (and optimiser moments). Nothing else of the model changes — it has no
//!   latents to train, so its saved form has zero latent dimensions and fine-tuning touches
//!   only the members' parameters. It acquires by ensemble-disagreement BALD,
//!   `I(y; member) = H[mean_m p_m] − mean_m H[p_m]` ([`Belief::ensemble`]), from the same
//!   [`AdaptationLoop`](crate::active::AdaptationLoop) as the latent learners.
//! * **Single network** (the M = 1 ablation): a latent model with one member, used with
//!   [`LatentLearner`](crate::active::LatentLearner) — nothing special is needed; information
//!   gain is then the mutual information between y and the latent under one network.

use crate::acquisition::Belief;
use crate::active::{ActiveError, Learner, PosteriorSummary};
use crate::engine::Runner;
use crate::optim::{Adam, AdamState};
use crate::train::{TrainConfig, TrainEngine};
use ofm_dsl::model::{Model, Transition};
use ofm_dsl::network::Network;
use ofm_dsl::outcome::Likelihood;
use serde::{Deserialize, Serialize};

/// Fine-tuning settings of the no-latent baseline. Defaults: 20 full-batch Adam steps
/// (lr 10⁻³) per new datum, optimiser moments carried over between updates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FineTuneSettings {
    /// Adam steps after each new datum.
    pub steps_per_datum: usize,
    /// Training-engine settings (`train_theta` is forced on; the batch is capped at the data
    /// size; one "latent sample" since there are no latents).
    pub config: TrainConfig,
    /// Whether Adam's moments carry over from one update to the next (else each update starts
    /// a fresh optimiser at the current weights).
    pub keep_optimizer_state: bool,
}

impl Default for FineTuneSettings {
    fn default() -> Self {
        FineTuneSettings {
            steps_per_datum: 20,
            config: TrainConfig {
                batch_size: usize::MAX,
                latent_samples: 1,
                theta_optimizer: Adam::with_lr(1e-3).expect("valid lr"),
                train_theta: true,
                ..TrainConfig::default()
            },
            keep_optimizer_state: true,
        }
    }
}

/// The no-latent deep-ensemble baseline, adapted by fine-tuning its weights.
#[derive(Clone, Debug)]
pub struct EnsembleLearner<N, L> {
    model: Model<N, L>,
    new_object: usize,
    data: Vec<Transition>,
    settings: FineTuneSettings,
    theta_opt: Option<Vec<AdamState>>,
}

impl<N: Network, L: Likelihood> EnsembleLearner<N, L> {
    /// The baseline for object `new_object`, starting from `model`'s trained weights. The
    /// model must have no latents.
    pub fn new(
        model: Model<N, L>,
        new_object: usize,
        settings: FineTuneSettings,
    ) -> Result<Self, ActiveError> {
        if model.latent_dim() != 0 {
            return Err(crate::acquisition::AcquisitionError::NotLatentFree {
                latent_dim: model.latent_dim(),
            }
            .into());
        }
        if settings.steps_per_datum == 0 {
            return Err(ActiveError::Setting {
                name: "steps_per_datum",
                value: 0.0,
                reason: "at least one step",
            });
        }
        Ok(EnsembleLearner {
            model,
            new_object,
            data: Vec::new(),
            settings,
            theta_opt: None,
        })
    }

    /// The current (fine-tuned) model.
    pub fn model(&self) -> &Model<N, L> {
        &self.model
    }

    /// The new object's data so far.
    pub fn data(&self) -> &[Transition] {
        &self.data
    }

    /// `steps_per_datum` Adam steps on all data so far, from the current weights.
    fn fine_tune(&mut self, seed: u64) -> Result<(), ActiveError> {
        let n_objects = self
            .data
            .iter()
            .flat_map(|t| t.objects.iter().copied())
            .max()
            .map_or(1, |m| m + 1);
        let mut config = self.settings.config.clone();
        config.train_theta = true;
        config.batch_size = config.batch_size.min(self.data.len()).max(1);
        config.latent_samples = config.latent_samples.max(1);
        config.seed = seed;
        let engine = TrainEngine::new(&self.model, &self.data, n_objects, config)?;
        let mut state = engine.init_state();
        if self.settings.keep_optimizer_state
            && let Some(opt) = &self.theta_opt
        {
            state.theta_opt = opt.clone();
        }
        let state = Runner::new(&engine)
            .max_steps(self.settings.steps_per_datum as u64)
            .validate_every(0)
            .run(state)?
            .state;
        self.theta_opt = Some(state.theta_opt);
        // Only the weights change: the rest of the model (no latents, prior, normalisation,
        // posteriors) is kept as it was.
        self.model = self.model.clone().with_members(state.members)?;
        Ok(())
    }
}

impl<N: Network, L: Likelihood> Learner for EnsembleLearner<N, L> {
    type Net = N;
    type Lik = L;

    fn new_object(&self) -> usize {
        self.new_object
    }

    fn n_observed(&self) -> usize {
        self.data.len()
    }

    fn observe(&mut self, t: &Transition, seed: u64) -> Result<(), ActiveError> {
        self.data.push(t.clone());
        if let Err(e) = self.fine_tune(seed) {
            self.data.pop();
            return Err(e);
        }
        Ok(())
    }

    fn belief(&self, _seed: u64) -> Result<Belief<'_, N, L>, ActiveError> {
        Ok(Belief::ensemble(&self.model, self.new_object)?)
    }

    fn summary(&self) -> Result<PosteriorSummary, ActiveError> {
        Ok(PosteriorSummary::default())
    }
}
