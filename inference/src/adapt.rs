//! Inferring a *new* object's latent with θ frozen: by VI (fit q(z) with the training engine,
//! only this object trainable) or by SMC (IBIS over the ensemble-marginal target).

use crate::engine::{RunError, Runner};
use crate::ensemble_target::EnsembleTarget;
use crate::predictive::WeightedLatents;
use crate::smc::{DiagonalGaussian, Ibis, MoveConfig, SmcError, SmcState};
use crate::train::{TrainConfig, TrainEngine, TrainError, TrainState};
use indicatif::{ProgressBar, ProgressStyle};
use ofm_dsl::distributions::DiagNormal;
use ofm_dsl::model::{DataError, Model, Transition};
use ofm_dsl::network::Network;
use ofm_dsl::outcome::Likelihood;
use serde::{Deserialize, Serialize};

/// Why adaptation failed.
#[derive(Debug, thiserror::Error)]
pub enum AdaptError {
    /// A transition does not fit the model.
    #[error("adaptation data: {0}")]
    Data(#[from] DataError),
    /// The VI engine could not be set up.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// The VI run failed.
    #[error("VI run: {0}")]
    Run(#[from] RunError),
    /// The SMC engine failed.
    #[error("SMC: {0}")]
    Smc(#[from] SmcError),
}

/// VI adaptation settings. Defaults: 300 full-batch Adam steps (lr 0.03) with 16 latent
/// samples, then 150 steps at a tenth of the rate: the stochastic gradient's stationary noise
/// scales with the rate, so the annealed phase brings q's parameters close to the optimum.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViSettings {
    /// Optimisation steps per fit at the configured rate.
    pub steps: usize,
    /// Further steps at `anneal_factor` × the rate.
    pub anneal_steps: usize,
    /// Rate multiplier of the annealed phase.
    pub anneal_factor: f64,
    /// The engine's settings (θ is frozen regardless of `train_theta`).
    pub config: TrainConfig,
    /// Show a progress bar per phase on stderr (hidden when stderr is not a terminal).
    /// Display only: not serialised, no effect on the result.
    #[serde(default, skip_serializing)]
    pub progress: bool,
}

impl Default for ViSettings {
    fn default() -> Self {
        ViSettings {
            steps: 300,
            anneal_steps: 150,
            anneal_factor: 0.1,
            config: TrainConfig {
                batch_size: usize::MAX,
                latent_samples: 16,
                latent_optimizer: crate::optim::Adam::with_lr(0.03).expect("valid lr"),
                train_theta: false,
                ..TrainConfig::default()
            },
            progress: false,
        }
    }
}

/// Fits q(z) of object `new_object` from `data` with θ frozen, starting from `warm` if given
/// (else from the prior mean with the configured initial scale). Returns q and the final state.
pub fn adapt_vi<N: Network, L: Likelihood>(
    model: &Model<N, L>,
    data: &[Transition],
    new_object: usize,
    settings: &ViSettings,
    warm: Option<&DiagNormal>,
) -> Result<(DiagNormal, TrainState), AdaptError> {
    let mut config = settings.config.clone();
    config.batch_size = config.batch_size.min(data.len()).max(1);
    let engine = TrainEngine::adaptation(model, data, new_object, config)?;
    let mut state = engine.init_state();
    if let Some(q) = warm {
        state.set_posterior(new_object, q);
    }
    let mut state = Runner::new(&engine)
        .max_steps(settings.steps as u64)
        .progress(settings.progress)
        .run(state)?
        .state;
    if settings.anneal_steps > 0 {
        let mut annealed = config_with_rate(&engine, settings.anneal_factor)?;
        annealed.batch_size = engine.config().batch_size;
        // Its members' noise buffers hold a draw per data point and sample: freed before the
        // annealed engine allocates its own.
        drop(engine);
        let slow = TrainEngine::adaptation(model, data, new_object, annealed)?;
        state = Runner::new(&slow)
            .max_steps(settings.anneal_steps as u64)
            .progress(settings.progress)
            .run(state)?
            .state;
    }
    let q = state.posterior(new_object, model.latent_dim());
    Ok((q, state))
}

fn config_with_rate<N: Network, L: Likelihood>(
    engine: &TrainEngine<'_, N, L>,
    factor: f64,
) -> Result<TrainConfig, AdaptError> {
    let mut c = engine.config().clone();
    let a = c.latent_optimizer;
    c.latent_optimizer = crate::optim::Adam::new(a.lr() * factor, a.beta1(), a.beta2(), a.eps())
        .map_err(|e| TrainError::Config {
            name: "anneal_factor",
            reason: e.to_string(),
        })?;
    Ok(c)
}

/// SMC adaptation settings. Defaults: 1000 particles, ESS threshold 0.5, systematic
/// resampling, three random-walk sweeps per resampling (one sweep leaves most duplicates
/// unmoved and inflates the error ~3.7× in the oracle calibration).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SmcSettings {
    /// Particles.
    pub particles: usize,
    /// Resample when ESS < threshold · N.
    pub ess_threshold: f64,
    /// MCMC sweeps after each resampling.
    pub moves: usize,
    /// Show a progress bar over the observations on stderr (hidden when stderr is not a
    /// terminal). Display only: not serialised, no effect on the result.
    #[serde(default, skip_serializing)]
    pub progress: bool,
}

impl Default for SmcSettings {
    fn default() -> Self {
        SmcSettings {
            particles: 1000,
            ess_threshold: 0.5,
            moves: 3,
            progress: false,
        }
    }
}

impl SmcSettings {
    /// The IBIS engine for a model's prior.
    pub fn engine<N: Network, L: Likelihood>(
        &self,
        model: &Model<N, L>,
    ) -> Result<Ibis<DiagonalGaussian>, SmcError> {
        let prior = model.prior();
        Ok(Ibis::new(DiagonalGaussian::new(
            prior.mean().to_vec(),
            prior.std().to_vec(),
        )?)
        .particles(self.particles)
        .ess_threshold(self.ess_threshold)
        .moves(MoveConfig::random_walk().with_moves(self.moves)))
    }
}

/// Runs IBIS over all of `data` for object `new_object`; returns the final SMC state.
pub fn adapt_smc<N: Network, L: Likelihood>(
    model: &Model<N, L>,
    data: &[Transition],
    new_object: usize,
    settings: &SmcSettings,
    seed: u64,
) -> Result<SmcState, AdaptError> {
    let target = EnsembleTarget::new(model, data, new_object)?;
    let ibis = settings.engine(model)?;
    let mut state = ibis.init(&target, seed)?;
    let bar = if settings.progress {
        ProgressBar::new(data.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    // The template is a constant known to parse; keep the default style rather than panic.
    if let Ok(style) =
        ProgressStyle::with_template("{bar:30} {pos}/{len} observations [{elapsed_precise}] {msg}")
    {
        bar.set_style(style);
    }
    let mut resamplings = 0;
    let run = ibis.update_all_observed(&mut state, &target, |state, record| {
        resamplings += usize::from(record.resampled);
        bar.set_position(state.n_absorbed() as u64);
        bar.set_message(format!("ess={:.0} resamplings={resamplings}", record.ess));
    });
    if let Err(e) = run {
        bar.abandon_with_message(e.to_string());
        return Err(e.into());
    }
    bar.finish();
    Ok(state)
}

/// The weighted particles of an SMC state.
pub fn particles_of(state: &SmcState) -> Result<WeightedLatents, SmcError> {
    let w = state.weights()?;
    Ok(WeightedLatents {
        dim: state.cloud().dim(),
        points: state.particles().to_vec(),
        weights: w.normalised().to_vec(),
    })
}
