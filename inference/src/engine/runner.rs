//! The one loop every engine runs in.

use core::fmt;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::checkpoint::{Checkpoint, CheckpointError};
use super::observer::{
    Observer, ObserverError, ProgressBarObserver, RunEnd, RunStart, ValidationEvent,
};
use super::{Engine, StepError};

/// Why a run ended normally.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Termination {
    /// `max_steps` accepted steps were taken.
    MaxSteps,
    /// The validation metric failed to improve for `patience` validations in a row.
    EarlyStopped {
        /// Step of the best validation (whose state is returned when restoring).
        best_step: u64,
    },
    /// [`Engine::is_done`] returned true.
    EngineDone,
}

/// The best validation so far.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BestValidation {
    /// Accepted-step count at which it was measured.
    pub step: u64,
    /// The metric (finite; lower is better).
    pub metric: f64,
}

/// One rejected step attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rejection {
    /// The step number that was being attempted (1-based, as passed to `on_step`).
    pub step: u64,
    /// The attempt number over the whole run (1-based, accepted and rejected attempts).
    pub attempt: u64,
    /// Why the engine rejected it.
    pub error: StepError,
}

impl Rejection {
    /// What the rejection names: the `what` of [`StepError::NonFinite`] /
    /// [`StepError::Invalid`], or `"fatal"`.
    #[must_use]
    pub fn what(&self) -> &str {
        match &self.error {
            StepError::NonFinite { what, .. } | StepError::Invalid { what, .. } => what,
            StepError::Fatal { .. } => "fatal",
        }
    }
}

/// Invalid runner settings, reported by `run` before any step.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    /// Early-stopping patience must be at least 1.
    #[error("early-stopping patience must be >= 1, got {patience}")]
    Patience {
        /// The rejected value.
        patience: u64,
    },
    /// Early-stopping `min_delta` must be finite and non-negative.
    #[error("early-stopping min_delta must be finite and >= 0, got {min_delta}")]
    MinDelta {
        /// The rejected value.
        min_delta: f64,
    },
    /// The checkpoint interval must be at least 1 step.
    #[error("checkpoint interval must be >= 1 step, got {every}")]
    CheckpointEvery {
        /// The rejected value.
        every: u64,
    },
    /// Early stopping was asked for but validation is switched off.
    #[error("early stopping needs validation, but validate_every is 0")]
    NoValidation,
}

/// Why a run failed.
#[derive(Debug, Error)]
pub enum RunError {
    /// The runner was misconfigured.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// More consecutive rejected attempts than `max_rejections`.
    #[error(
        "gave up on step {step} after {consecutive} consecutive rejected attempts; last: {last}"
    )]
    TooManyRejections {
        /// The step that could not be taken.
        step: u64,
        /// Consecutive rejections when giving up.
        consecutive: u64,
        /// The last rejection's reason.
        last: StepError,
    },
    /// The engine reported [`StepError::Fatal`].
    #[error("engine failed on step {step}: {reason}")]
    Fatal {
        /// The step being attempted.
        step: u64,
        /// The engine's reason.
        reason: String,
    },
    /// An observer failed (e.g. a CSV file could not be written).
    #[error("observer failed at step {step}: {source}")]
    Observer {
        /// Accepted steps when it failed.
        step: u64,
        /// The observer's error.
        #[source]
        source: ObserverError,
    },
    /// A checkpoint could not be written or read.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
}

/// The outcome of a successful run.
#[derive(Debug, Clone)]
pub struct RunReport<S, R> {
    /// The final engine state, or the best-validated one when early stopping restored it
    /// (see [`RunReport::restored_best`]).
    pub state: S,
    /// Why the run stopped.
    pub termination: Termination,
    /// Accepted steps, counted from the start of the original run (not of a resume).
    pub steps: u64,
    /// Attempts (accepted + rejected), counted likewise.
    pub attempts: u64,
    /// Best finite validation metric, if the engine validated.
    pub best: Option<BestValidation>,
    /// Whether [`RunReport::state`] is the best-validated state rather than the last one.
    pub restored_best: bool,
    /// Every rejected attempt, in order, including those before a resume.
    pub rejections: Vec<Rejection>,
    /// Step records, if [`Runner::keep_trace`] was set; only the steps of this invocation
    /// (records are not checkpointed).
    pub trace: Vec<R>,
}

impl<S, R> RunReport<S, R> {
    /// Number of rejected attempts.
    #[must_use]
    pub fn rejected(&self) -> usize {
        self.rejections.len()
    }

    /// Rejected attempts counted by what they name (e.g. `"member 3" → 2`).
    #[must_use]
    pub fn rejection_counts(&self) -> BTreeMap<String, usize> {
        let mut counts = BTreeMap::new();
        for r in &self.rejections {
            *counts.entry(r.what().to_owned()).or_insert(0) += 1;
        }
        counts
    }
}

#[derive(Debug, Clone, Copy)]
struct EarlyStopping {
    patience: u64,
    min_delta: f64,
}

/// Runs an [`Engine`]: the loop, termination, validation, early stopping, rejected steps,
/// observers and checkpoints.
///
/// Defaults: `max_steps = 1000`, `validate_every = 1` (only used if the engine validates),
/// no early stopping, `restore_best = true` (only used with early stopping),
/// `max_rejections = 10`, no observers, no progress bar, no checkpoints, no trace.
#[must_use = "a Runner does nothing until `run` or `resume` is called"]
pub struct Runner<E: Engine> {
    engine: E,
    max_steps: u64,
    validate_every: u64,
    early_stopping: Option<EarlyStopping>,
    restore_best: bool,
    max_rejections: u64,
    observers: Vec<Box<dyn Observer<E::Record> + Send>>,
    checkpoint: Option<(PathBuf, u64)>,
    keep_trace: bool,
    progress: bool,
}

impl<E: Engine> fmt::Debug for Runner<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Runner")
            .field("max_steps", &self.max_steps)
            .field("validate_every", &self.validate_every)
            .field("early_stopping", &self.early_stopping)
            .field("restore_best", &self.restore_best)
            .field("max_rejections", &self.max_rejections)
            .field("observers", &self.observers.len())
            .field("checkpoint", &self.checkpoint)
            .field("keep_trace", &self.keep_trace)
            .field("progress", &self.progress)
            .finish_non_exhaustive()
    }
}

impl<E: Engine> Runner<E> {
    /// A runner with the defaults listed on [`Runner`].
    pub fn new(engine: E) -> Self {
        Self {
            engine,
            max_steps: 1000,
            validate_every: 1,
            early_stopping: None,
            restore_best: true,
            max_rejections: 10,
            observers: Vec::new(),
            checkpoint: None,
            keep_trace: false,
            progress: false,
        }
    }

    /// Stop after this many accepted steps in total (a resumed run counts the steps before
    /// the checkpoint). Default 1000.
    pub fn max_steps(mut self, n: u64) -> Self {
        self.max_steps = n;
        self
    }

    /// Call [`Engine::validate`] after every `k`-th accepted step; 0 disables validation.
    /// Default 1.
    pub fn validate_every(mut self, k: u64) -> Self {
        self.validate_every = k;
        self
    }

    /// Stop when `patience` validations in a row fail to beat the best metric by more than
    /// `min_delta`; the best state is then returned (see [`Runner::restore_best`]).
    /// Non-finite metrics never count as improvements. Default: off.
    pub fn early_stopping(mut self, patience: u64, min_delta: f64) -> Self {
        self.early_stopping = Some(EarlyStopping {
            patience,
            min_delta,
        });
        self
    }

    /// With early stopping, return the best-validated state rather than the last one,
    /// whatever the termination. Costs one state clone per improvement. Default true.
    pub fn restore_best(mut self, restore: bool) -> Self {
        self.restore_best = restore;
        self
    }

    /// Give up with [`RunError::TooManyRejections`] when more than `r` consecutive attempts
    /// are rejected (`r = 0`: the first rejection fails the run). Default 10.
    pub fn max_rejections(mut self, r: u64) -> Self {
        self.max_rejections = r;
        self
    }

    /// Add an observer; observers are called in the order added.
    pub fn observer(mut self, observer: Box<dyn Observer<E::Record> + Send>) -> Self {
        self.observers.push(observer);
        self
    }

    /// Show a progress bar on stderr (a [`ProgressBarObserver`], run before the other
    /// observers). Default false.
    pub fn progress(mut self, show: bool) -> Self {
        self.progress = show;
        self
    }

    /// Write a [`Checkpoint`] to `path` after every `every`-th accepted step and when the
    /// run ends normally. Default: no checkpoints.
    pub fn checkpoint(mut self, path: impl AsRef<Path>, every: u64) -> Self {
        self.checkpoint = Some((path.as_ref().to_path_buf(), every));
        self
    }

    /// Keep every step record in [`RunReport::trace`]. Default false.
    pub fn keep_trace(mut self, keep: bool) -> Self {
        self.keep_trace = keep;
        self
    }

    /// The engine being run.
    pub fn engine(&self) -> &E {
        &self.engine
    }

    /// Run from `state` (step 0).
    ///
    /// # Errors
    /// See [`RunError`].
    pub fn run(self, state: E::State) -> Result<RunReport<E::State, E::Record>, RunError>
    where
        E: Send,
        E::State: Send,
        E::Record: Send,
    {
        self.run_from_checkpoint(Checkpoint::new(state))
    }

    /// Continue the run saved at `path`. With the same engine and settings the result is
    /// identical to a run that was never interrupted.
    ///
    /// # Errors
    /// [`RunError::Checkpoint`] if the file cannot be read; otherwise as [`Runner::run`].
    pub fn resume(self, path: impl AsRef<Path>) -> Result<RunReport<E::State, E::Record>, RunError>
    where
        E: Send,
        E::State: Send,
        E::Record: Send,
    {
        let checkpoint = Checkpoint::load(path)?;
        self.run_from_checkpoint(checkpoint)
    }

    /// Continue from an in-memory checkpoint.
    ///
    /// If early stopping with restoring is on but the checkpoint carries no best state
    /// (it was written without early stopping), validation bookkeeping starts afresh.
    ///
    /// The loop runs on a worker of the current rayon pool (the global one, unless called from
    /// inside another), so that the engine's parallel regions fork from inside the pool: from
    /// any other thread, every region would be handed over to the pool while the calling
    /// thread sleeps and is woken again, which costs a short step (e.g. one of
    /// `ofm bench train-step`) a noticeable share of its time.
    ///
    /// # Errors
    /// See [`RunError`].
    pub fn run_from_checkpoint(
        self,
        ck: Checkpoint<E::State>,
    ) -> Result<RunReport<E::State, E::Record>, RunError>
    where
        E: Send,
        E::State: Send,
        E::Record: Send,
    {
        rayon::scope(|_| self.run_on_this_thread(ck))
    }

    fn run_on_this_thread(
        mut self,
        mut ck: Checkpoint<E::State>,
    ) -> Result<RunReport<E::State, E::Record>, RunError> {
        self.check_config()?;
        let restoring = self.early_stopping.is_some() && self.restore_best;
        if restoring && ck.validation.best.is_some() && ck.validation.best_state.is_none() {
            ck.validation = Default::default();
        }
        if !restoring {
            ck.validation.best_state = None;
        }
        if self.progress {
            self.observers
                .insert(0, Box::new(ProgressBarObserver::new()));
        }
        let mut trace = Vec::new();
        let start = RunStart {
            start_step: ck.step,
            max_steps: self.max_steps,
            resumed: ck.attempts > 0,
        };
        let outcome = match notify(&mut self.observers, |o| o.on_start(&start)) {
            Err(source) => Err(RunError::Observer {
                step: ck.step,
                source,
            }),
            Ok(()) => self.drive(&mut ck, &mut trace),
        };
        // A final checkpoint lets a finished run be extended with a larger max_steps.
        let outcome = outcome.and_then(|t| {
            if let Some((path, every)) = &self.checkpoint
                && ck.step % every != 0
            {
                ck.save(path)?;
            }
            Ok(t)
        });
        let end = RunEnd {
            steps: ck.step,
            attempts: ck.attempts,
            rejected: ck.rejections.len(),
            outcome: outcome.as_ref(),
        };
        let ended = notify(&mut self.observers, |o| o.on_end(&end));
        let termination = outcome?;
        ended.map_err(|source| RunError::Observer {
            step: ck.step,
            source,
        })?;
        let (state, restored_best) = match ck.validation.best_state {
            Some(best) if restoring => (best, true),
            _ => (ck.state, false),
        };
        Ok(RunReport {
            state,
            termination,
            steps: ck.step,
            attempts: ck.attempts,
            best: ck.validation.best,
            restored_best,
            rejections: ck.rejections,
            trace,
        })
    }

    fn check_config(&self) -> Result<(), ConfigError> {
        if let Some(es) = self.early_stopping {
            if es.patience == 0 {
                return Err(ConfigError::Patience {
                    patience: es.patience,
                });
            }
            if !(es.min_delta.is_finite() && es.min_delta >= 0.0) {
                return Err(ConfigError::MinDelta {
                    min_delta: es.min_delta,
                });
            }
            if self.validate_every == 0 {
                return Err(ConfigError::NoValidation);
            }
        }
        if let Some((_, every)) = &self.checkpoint
            && *every == 0
        {
            return Err(ConfigError::CheckpointEvery { every: *every });
        }
        Ok(())
    }

    /// The loop proper. Termination is checked before each attempt, so a checkpoint taken
    /// after the deciding step resumes into the same termination without another step.
    fn drive(
        &mut self,
        ck: &mut Checkpoint<E::State>,
        trace: &mut Vec<E::Record>,
    ) -> Result<Termination, RunError> {
        loop {
            if let (Some(es), Some(best)) = (self.early_stopping, ck.validation.best)
                && ck.validation.bad_validations >= es.patience
            {
                return Ok(Termination::EarlyStopped {
                    best_step: best.step,
                });
            }
            if ck.step >= self.max_steps {
                return Ok(Termination::MaxSteps);
            }
            if self.engine.is_done(&ck.state) {
                return Ok(Termination::EngineDone);
            }
            ck.attempts += 1;
            let record = match self.engine.step(&mut ck.state) {
                Ok(record) => record,
                Err(StepError::Fatal { reason }) => {
                    return Err(RunError::Fatal {
                        step: ck.step + 1,
                        reason,
                    });
                }
                Err(error) => {
                    ck.consecutive_rejections += 1;
                    let rejection = Rejection {
                        step: ck.step + 1,
                        attempt: ck.attempts,
                        error,
                    };
                    let notified = notify(&mut self.observers, |o| o.on_rejection(&rejection));
                    let last = rejection.error.clone();
                    ck.rejections.push(rejection);
                    notified.map_err(|source| RunError::Observer {
                        step: ck.step,
                        source,
                    })?;
                    if ck.consecutive_rejections > self.max_rejections {
                        return Err(RunError::TooManyRejections {
                            step: ck.step + 1,
                            consecutive: ck.consecutive_rejections,
                            last,
                        });
                    }
                    continue;
                }
            };
            ck.step += 1;
            ck.consecutive_rejections = 0;
            let step = ck.step;
            let observer_err = |source| RunError::Observer { step, source };
            notify(&mut self.observers, |o| o.on_step(step, &record)).map_err(observer_err)?;
            if self.keep_trace {
                trace.push(record);
            }
            if self.validate_every > 0
                && step % self.validate_every == 0
                && let Some(metric) = self.engine.validate(&ck.state)
            {
                let event = self.record_validation(ck, metric);
                notify(&mut self.observers, |o| o.on_validation(&event)).map_err(observer_err)?;
            }
            if let Some((path, every)) = &self.checkpoint
                && step % every == 0
            {
                ck.save(path)?;
            }
        }
    }

    /// Update best/patience bookkeeping for a validation at the current step.
    fn record_validation(&self, ck: &mut Checkpoint<E::State>, metric: f64) -> ValidationEvent {
        let min_delta = self.early_stopping.map_or(0.0, |es| es.min_delta);
        let v = &mut ck.validation;
        let improved =
            metric.is_finite() && v.best.is_none_or(|best| metric < best.metric - min_delta);
        if improved {
            v.best = Some(BestValidation {
                step: ck.step,
                metric,
            });
            v.bad_validations = 0;
            if self.early_stopping.is_some() && self.restore_best {
                v.best_state = Some(ck.state.clone());
            }
        } else if v.best.is_some() {
            // Patience counts validations since the best one; with no best yet (only
            // non-finite metrics so far) there is nothing to be patient about.
            v.bad_validations += 1;
        }
        ValidationEvent {
            step: ck.step,
            metric,
            improved,
            best: v.best,
            bad_validations: v.bad_validations,
        }
    }
}

/// Call `f` on every observer, stopping at the first error.
fn notify<R>(
    observers: &mut [Box<dyn Observer<R> + Send>],
    mut f: impl FnMut(&mut dyn Observer<R>) -> Result<(), ObserverError>,
) -> Result<(), ObserverError> {
    for o in observers {
        f(o.as_mut())?;
    }
    Ok(())
}
