//! The `train`, `adapt`, `suggest` and `predict` commands: clap argument structs and `run_*`
//! functions. `train` and `adapt` return a JSON summary (and write a file); `suggest` and
//! `predict` write JSON Lines to the writer they are given. Progress goes to stderr only
//! (`train`'s, `adapt`'s, `suggest`'s and `predict`'s progress bars, off with `--quiet`, hidden
//! when stderr is not a terminal).

use super::ByodError;
use super::data::{Dataset, IdMap, OutcomeRule, Row, Schema};
use super::files::{AdaptMethod, Posterior, PosteriorFile, TrainedModel};
use super::spec::Spec;
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use ofm_dsl::distributions::Draw;
use ofm_dsl::model::{DataError, Model, Normalisation, Transition};
use ofm_dsl::network::{Network, member_rng};
use ofm_dsl::outcome::Likelihood;
use ofm_inference::acquisition::{Belief, EntropySettings, GainMethod, InformationGain, thin};
use ofm_inference::adapt::{
    AdaptError, SmcSettings, ViSettings, adapt_smc, adapt_vi, particles_of,
};
use ofm_inference::engine::{Runner, Termination};
use ofm_inference::optim::Adam;
use ofm_inference::predictive::{Mixture, WeightedLatents};
use ofm_inference::train::{Schedule, TrainConfig, TrainEngine, TrainError, TrainRecord};
use rand::RngExt;
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rayon::prelude::*;
use serde_json::{Value, json};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The four bring-your-own-data commands, for `#[command(flatten)]` into a CLI's subcommands.
#[derive(Clone, Debug, PartialEq, Subcommand)]
pub enum ByodCommand {
    /// Train a model from a specification and a data file; writes a model file and prints a
    /// JSON summary.
    Train(TrainArgs),
    /// Infer a new object's latent from its transitions; writes a posterior file and prints a
    /// JSON summary.
    Adapt(AdaptArgs),
    /// Rank candidate experiments on a new object by information gain; prints JSON Lines.
    Suggest(SuggestArgs),
    /// Posterior predictive (mean, s.d., quantiles, log density) per transition; prints JSON
    /// Lines.
    Predict(PredictArgs),
}

/// Runs a command, writing its output (one JSON summary line for `train` and `adapt`, JSON
/// Lines for `suggest` and `predict`) to `out`.
pub fn run_command(command: &ByodCommand, out: &mut dyn Write) -> Result<(), ByodError> {
    let stdout = Path::new("<stdout>");
    match command {
        ByodCommand::Train(a) => {
            let v = run_train(a)?;
            writeln!(out, "{v}").map_err(|e| ByodError::io(stdout, e))
        }
        ByodCommand::Adapt(a) => {
            let v = run_adapt(a)?;
            writeln!(out, "{v}").map_err(|e| ByodError::io(stdout, e))
        }
        ByodCommand::Suggest(a) => run_suggest(a, out),
        ByodCommand::Predict(a) => run_predict(a, out),
    }
}

fn write_lines(out: &mut dyn Write, lines: &[Value]) -> Result<(), ByodError> {
    let stdout = Path::new("<stdout>");
    for l in lines {
        writeln!(out, "{l}").map_err(|e| ByodError::io(stdout, e))?;
    }
    out.flush().map_err(|e| ByodError::io(stdout, e))
}

// ---------------------------------------------------------------------------------------
// Errors located in data files

/// A [`DataError`] of transition `index` of `rows`, named by file and line.
fn data_error(path: &Path, rows: &[&Row], e: DataError) -> ByodError {
    let (index, field, reason) = match &e {
        DataError::Width {
            index,
            field,
            found,
            expected,
        } => (
            *index,
            (*field).to_owned(),
            format!("{found} values, the model expects {expected}"),
        ),
        DataError::ObjectCount {
            index,
            found,
            admitted,
        } => (
            *index,
            "objects".to_owned(),
            format!("{found} objects, the model admits {admitted}"),
        ),
        DataError::UnknownObject { index, id, known } => (
            *index,
            "objects".to_owned(),
            format!("object index {id} is not among the {known} objects"),
        ),
        DataError::NotFinite {
            index,
            field,
            position,
            value,
        } => (
            *index,
            format!("{field}[{position}]"),
            format!("{value} is not finite"),
        ),
        DataError::Outcome { index, source } => (*index, "outcome".to_owned(), source.to_string()),
    };
    ByodError::field(path, rows.get(index).map(|r| r.line), field, reason)
}

fn check_all(
    model: &Model,
    path: &Path,
    rows: &[&Row],
    ts: &[Transition],
    known: usize,
) -> Result<(), ByodError> {
    for (i, t) in ts.iter().enumerate() {
        model
            .check_transition(i, t, Some(known))
            .map_err(|e| data_error(path, rows, e))?;
        let values = model.net().tape_values(t.objects.len());
        if values > limits::SAMPLE_VALUES {
            return Err(ByodError::field(
                path,
                rows.get(i).map(|r| r.line),
                "objects",
                format!(
                    "{} objects: one sample's pass through the network holds {values} values, \
                     more than the {} supported",
                    t.objects.len(),
                    limits::SAMPLE_VALUES
                ),
            ));
        }
    }
    Ok(())
}

/// Checks that one pass over `samples` samples (`what`) of the largest transition of `ts`
/// stays within [`limits::PASS_VALUES`]; `option` and `lower` say what to reduce.
fn pass_values(
    model: &Model,
    ts: &[Transition],
    samples: usize,
    what: &str,
    (option, lower): (&'static str, &str),
) -> Result<(), ByodError> {
    let largest = ts.iter().map(|t| t.objects.len()).max().unwrap_or(0);
    let values = model.net().tape_values(largest).saturating_mul(samples);
    if values > limits::PASS_VALUES {
        let each = if largest == 1 { "" } else { "s" };
        return Err(ByodError::Usage {
            option,
            reason: format!(
                "a pass over {what} (up to {largest} object{each} each) holds {values} values, \
                 more than the {} supported; lower {lower}",
                limits::PASS_VALUES
            ),
        });
    }
    Ok(())
}

fn positive(option: &'static str, v: usize) -> Result<usize, ByodError> {
    if v == 0 {
        Err(ByodError::Usage {
            option,
            reason: "must be at least 1".into(),
        })
    } else {
        Ok(v)
    }
}

/// The largest sizes the count options accept.
///
/// Each sizes buffers that are allocated at once. Far beyond the paper's settings (10 latent
/// samples per transition, 1000 particles, 256 draws) an allocation would fail, which aborts
/// the process; the commands refuse such values with an error instead. The count bounds are
/// at least three orders of magnitude above the defaults; [`PASS_VALUES`](limits::PASS_VALUES)
/// is about 200 × the stacking model's default training pass (16 transitions × 10 latent
/// samples of 5-object towers: 681 280 values) and 4900 × the throwing model's.
pub mod limits {
    /// SMC particle coordinates: --particles × the latent dimension.
    pub const PARTICLE_VALUES: usize = 1 << 25;
    /// `suggest --samples` and `predict --samples`: latent draws per posterior or transition.
    pub const POSTERIOR_DRAWS: usize = 1 << 20;
    /// `suggest --mc-draws`: Monte Carlo draws per information-gain estimate.
    pub const MC_DRAWS: usize = 1 << 24;
    /// Values one sample's pass through the network stores
    /// ([`Architecture::tape_values`](ofm_dsl::network::Architecture::tape_values)): a graph
    /// network's grow with the square of a transition's objects.
    pub const SAMPLE_VALUES: usize = 1 << 24;
    /// Values one pass stores over all its samples (a member's minibatch × latent samples in
    /// training, the new object's transitions × latent samples in VI, the posterior points of
    /// a prediction or an information-gain estimate): 1 GiB in `f64`.
    pub const PASS_VALUES: usize = 1 << 27;
}

/// `v` if it lies in 1..=`max`.
fn count(option: &'static str, v: usize, max: usize) -> Result<usize, ByodError> {
    positive(option, v)?;
    if v > max {
        return Err(ByodError::Usage {
            option,
            reason: format!("{v} is more than the {max} supported"),
        });
    }
    Ok(v)
}

/// Checks that `particles` × `dim` stay within [`limits::PARTICLE_VALUES`].
fn particle_values(particles: usize, dim: usize) -> Result<(), ByodError> {
    match particles.checked_mul(dim) {
        Some(n) if n <= limits::PARTICLE_VALUES => Ok(()),
        _ => Err(ByodError::Usage {
            option: "particles",
            reason: format!(
                "{particles} particles × {dim} latent dimensions is more than the {} particle \
                 coordinates supported",
                limits::PARTICLE_VALUES
            ),
        }),
    }
}

fn adam(option: &'static str, lr: f64) -> Result<Adam, ByodError> {
    Adam::with_lr(lr).map_err(|e| ByodError::Usage {
        option,
        reason: e.to_string(),
    })
}

// ---------------------------------------------------------------------------------------
// train

/// How θ and q(Z) are updated within a training step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ScheduleArg {
    /// Both from one pass at the current state (the joint ELBO).
    Joint,
    /// θ first, then q with the updated θ (Algorithm 1's block-coordinate form).
    BlockCoordinate,
}

/// `ofm train`.
#[derive(Clone, Debug, PartialEq, Args)]
pub struct TrainArgs {
    /// Model specification (JSON).
    #[arg(long)]
    pub spec: PathBuf,
    /// Training data (.jsonl, .ndjson or .csv).
    #[arg(long)]
    pub data: PathBuf,
    /// Model file to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Passes over the training data (each step, every member sees one minibatch).
    #[arg(long, default_value_t = 50)]
    pub epochs: usize,
    /// Optimisation steps; overrides --epochs.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed of the initialisation, validation split, data orders and noise [default: the
    /// spec's seed].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Fraction of the transitions held out for early stopping on the validation negative log
    /// predictive density (0: no validation; the final state is kept).
    #[arg(long, default_value_t = 0.0)]
    pub val_frac: f64,
    /// Validations without improvement before stopping (with --val-frac).
    #[arg(long, default_value_t = 10)]
    pub patience: u64,
    /// Steps between validations [default: one epoch].
    #[arg(long)]
    pub validate_every: Option<u64>,
    /// Minibatch size per member.
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Reparameterised latent samples per transition.
    #[arg(long, default_value_t = 10)]
    pub latent_samples: usize,
    /// Adam learning rate of the networks.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Adam learning rate of the latent posteriors q(z).
    #[arg(long, default_value_t = 1e-2)]
    pub latent_lr: f64,
    /// Update schedule.
    #[arg(long, value_enum, default_value_t = ScheduleArg::Joint)]
    pub schedule: ScheduleArg,
    /// No progress bar on stderr.
    #[arg(long)]
    pub quiet: bool,
}

impl TrainArgs {
    /// The command-line defaults for these files.
    pub fn new(
        spec: impl Into<PathBuf>,
        data: impl Into<PathBuf>,
        out: impl Into<PathBuf>,
    ) -> Self {
        TrainArgs {
            spec: spec.into(),
            data: data.into(),
            out: out.into(),
            epochs: 50,
            steps: None,
            seed: None,
            val_frac: 0.0,
            patience: 10,
            validate_every: None,
            batch_size: 16,
            latent_samples: 10,
            lr: 1e-3,
            latent_lr: 1e-2,
            schedule: ScheduleArg::Joint,
            quiet: false,
        }
    }
}

/// A seeded split of `0..n` into (training, validation) index lists, both ascending.
fn split(n: usize, n_val: usize, seed: u64) -> (Vec<usize>, Vec<usize>) {
    // A stream of its own, so the split does not shift the engine's streams.
    let mut rng = member_rng(seed, 0x5350_4c49_5400_0000);
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = rng.random_range(0..=i);
        order.swap(i, j);
    }
    let mut val = order[..n_val].to_vec();
    let mut train = order[n_val..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
}

fn losses(r: &TrainRecord) -> Value {
    json!({"loss_theta": r.loss_theta, "loss_z": r.loss_z, "kl": r.kl})
}

/// Trains a model from `args.spec` and `args.data`, writes the model file `args.out`
/// (specification, weights, normalisation, per-object posteriors, id table) atomically and
/// returns the training summary: steps, first/last/mean-of-last losses, best validation,
/// termination and wall time.
pub fn run_train(args: &TrainArgs) -> Result<Value, ByodError> {
    let spec = Spec::load(&args.spec)?;
    let schema = Schema::of(&spec, &args.spec)?;
    let data = Dataset::load(&args.data, &schema, OutcomeRule::Required)?;
    data.require_rows()?;
    if !(args.val_frac.is_finite() && (0.0..1.0).contains(&args.val_frac)) {
        return Err(ByodError::Usage {
            option: "val-frac",
            reason: format!("{} is not in [0, 1)", args.val_frac),
        });
    }
    let batch_size = positive("batch-size", args.batch_size)?;
    let latent_samples = positive("latent-samples", args.latent_samples)?;
    if args.patience == 0 {
        return Err(ByodError::Usage {
            option: "patience",
            reason: "must be at least 1".into(),
        });
    }
    let theta_optimizer = adam("lr", args.lr)?;
    let latent_optimizer = adam("latent-lr", args.latent_lr)?;
    let seed = args.seed.unwrap_or(spec.seed);

    let table = data.ids_in_order();
    let all = data.transitions(&IdMap::training(&table))?;
    let n = all.len();
    let n_val = if args.val_frac > 0.0 {
        if n < 2 {
            return Err(ByodError::Usage {
                option: "val-frac",
                reason: format!("{n} transition cannot be split into training and validation"),
            });
        }
        ((args.val_frac * n as f64).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    let (train_idx, val_idx) = split(n, n_val, seed);
    let train: Vec<Transition> = train_idx.iter().map(|&i| all[i].clone()).collect();
    let val: Vec<Transition> = val_idx.iter().map(|&i| all[i].clone()).collect();
    let train_rows: Vec<&Row> = train_idx.iter().map(|&i| &data.rows[i]).collect();
    let batch = batch_size.min(train.len());
    let val_rows: Vec<&Row> = val_idx.iter().map(|&i| &data.rows[i]).collect();

    let mut model = spec.build_with_seed(&args.spec, seed)?;
    check_all(&model, &data.path, &train_rows, &train, table.len())?;
    check_all(&model, &data.path, &val_rows, &val, table.len())?;
    pass_values(
        &model,
        &train,
        batch.saturating_mul(latent_samples),
        &format!("{batch} transitions × {latent_samples} latent samples"),
        ("latent-samples", "--batch-size or --latent-samples"),
    )?;
    if spec.normalise {
        let io = model.io();
        let norm = Normalisation::fit(
            &train,
            io.globals,
            io.object_features,
            model.outcome().is_continuous(),
        );
        model
            .set_normalisation(norm)
            .map_err(|source| ByodError::Build {
                path: args.spec.clone(),
                field: "normalise".into(),
                source,
            })?;
    }
    let config = TrainConfig {
        batch_size,
        latent_samples,
        schedule: match args.schedule {
            ScheduleArg::Joint => Schedule::Joint,
            ScheduleArg::BlockCoordinate => Schedule::BlockCoordinate,
        },
        theta_optimizer,
        latent_optimizer,
        seed,
        ..TrainConfig::default()
    };
    let locate = |e: TrainError| match e {
        TrainError::Data(d) => data_error(&data.path, &train_rows, d),
        TrainError::ValidationData(d) => data_error(&data.path, &val_rows, d),
        other => ByodError::Train(other),
    };
    let mut engine = TrainEngine::new(&model, &train, table.len(), config).map_err(locate)?;
    if n_val > 0 {
        engine = engine.with_validation(&val).map_err(locate)?;
    }
    let steps_per_epoch = train.len().div_ceil(batch_size.min(train.len())) as u64;
    let steps = match args.steps {
        Some(s) => s,
        None => steps_per_epoch.saturating_mul(args.epochs as u64),
    };
    if steps == 0 {
        return Err(ByodError::Usage {
            option: if args.steps.is_some() {
                "steps"
            } else {
                "epochs"
            },
            reason: "training needs at least one step".into(),
        });
    }
    let validate_every = args.validate_every.unwrap_or(steps_per_epoch);
    if n_val > 0 && validate_every == 0 {
        return Err(ByodError::Usage {
            option: "validate-every",
            reason: "must be at least 1".into(),
        });
    }
    let mut runner = Runner::new(&engine)
        .max_steps(steps)
        .progress(!args.quiet)
        .keep_trace(true);
    runner = if n_val > 0 {
        runner
            .validate_every(validate_every)
            .early_stopping(args.patience, 0.0)
            .restore_best(true)
    } else {
        runner.validate_every(0)
    };
    let started = std::time::Instant::now();
    let report = runner.run(engine.init_state())?;
    let seconds = started.elapsed().as_secs_f64();
    let trained = engine.finish(&report.state);

    let trace = &report.trace;
    let window = trace.len().min(10);
    let tail = &trace[trace.len() - window..];
    let mean = |f: fn(&TrainRecord) -> f64| tail.iter().map(f).sum::<f64>() / window.max(1) as f64;
    let summary = json!({
        "steps": report.steps,
        "epochs": report.steps as f64 * (batch_size.min(train.len())) as f64 / train.len() as f64,
        "termination": match report.termination {
            Termination::MaxSteps => "max_steps",
            Termination::EarlyStopped { .. } => "early_stopped",
            Termination::EngineDone => "engine_done",
        },
        "first": trace.first().map(losses),
        "last": trace.last().map(losses),
        "last_mean": {
            "window": window,
            "loss_theta": mean(|r| r.loss_theta),
            "loss_z": mean(|r| r.loss_z),
            "kl": mean(|r| r.kl),
        },
        "best_validation": report.best.map(|b| json!({"step": b.step, "nlpd": b.metric})),
        "restored_best": report.restored_best,
        "rejected_steps": report.rejected(),
        "objects": table.len(),
        "transitions": {"train": train.len(), "validation": val.len()},
        "seed": seed,
        "seconds": seconds,
    });
    let tm = TrainedModel {
        spec,
        objects: table,
        model: trained,
        training: Some(summary.clone()),
    };
    tm.save(&args.out)?;
    let mut out = summary;
    out["model"] = json!(args.out.display().to_string());
    out["fingerprint"] = json!(tm.fingerprint());
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// adapt

/// `ofm adapt`.
#[derive(Clone, Debug, PartialEq, Args)]
pub struct AdaptArgs {
    /// Model file written by `ofm train`.
    #[arg(long)]
    pub model: PathBuf,
    /// The new object's transitions (every line involves it; other ids are training objects).
    #[arg(long)]
    pub data: PathBuf,
    /// Posterior file to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Inference method.
    #[arg(long, value_enum, default_value_t = AdaptMethod::Smc)]
    pub method: AdaptMethod,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// SMC: particles [default: 1000].
    #[arg(long)]
    pub particles: Option<usize>,
    /// SMC: random-walk sweeps after each resampling [default: 3].
    #[arg(long)]
    pub moves: Option<usize>,
    /// SMC: resample when ESS < threshold × particles [default: 0.5].
    #[arg(long)]
    pub ess_threshold: Option<f64>,
    /// VI: full-batch Adam steps [default: 300], followed by --anneal-steps at a tenth of the
    /// rate.
    #[arg(long)]
    pub steps: Option<usize>,
    /// VI: annealed steps [default: 150].
    #[arg(long)]
    pub anneal_steps: Option<usize>,
    /// VI: Adam learning rate of q(z) [default: 0.03].
    #[arg(long)]
    pub lr: Option<f64>,
    /// VI: latent samples per transition [default: 16].
    #[arg(long)]
    pub latent_samples: Option<usize>,
    /// No progress bar on stderr.
    #[arg(long)]
    pub quiet: bool,
}

impl AdaptArgs {
    /// The command-line defaults for these files and method.
    pub fn new(
        model: impl Into<PathBuf>,
        data: impl Into<PathBuf>,
        out: impl Into<PathBuf>,
        method: AdaptMethod,
    ) -> Self {
        AdaptArgs {
            model: model.into(),
            data: data.into(),
            out: out.into(),
            method,
            seed: 0,
            particles: None,
            moves: None,
            ess_threshold: None,
            steps: None,
            anneal_steps: None,
            lr: None,
            latent_samples: None,
            quiet: false,
        }
    }
}

fn weighted_summary(w: &WeightedLatents) -> (Vec<f64>, Vec<f64>) {
    (w.mean(), w.variance().iter().map(|v| v.sqrt()).collect())
}

/// Infers the new object's latent from `args.data` with the model frozen, writes the
/// posterior file `args.out` and returns a summary (object, method, posterior mean and s.d.;
/// for SMC also the ESS, log-evidence and number of resamplings).
pub fn run_adapt(args: &AdaptArgs) -> Result<Value, ByodError> {
    let tm = TrainedModel::load(&args.model)?;
    if tm.model.latent_dim() == 0 {
        return Err(ByodError::field(
            &args.model,
            None,
            "spec.latents.dim",
            "the model has no latents: there is nothing to adapt",
        ));
    }
    let wrong = |option: &'static str, set: bool, method: &str| -> Result<(), ByodError> {
        if set {
            Err(ByodError::Usage {
                option,
                reason: format!("applies to --method {method}"),
            })
        } else {
            Ok(())
        }
    };
    match args.method {
        AdaptMethod::Vi => {
            wrong("particles", args.particles.is_some(), "smc")?;
            wrong("moves", args.moves.is_some(), "smc")?;
            wrong("ess-threshold", args.ess_threshold.is_some(), "smc")?;
        }
        AdaptMethod::Smc => {
            wrong("steps", args.steps.is_some(), "vi")?;
            wrong("anneal-steps", args.anneal_steps.is_some(), "vi")?;
            wrong("lr", args.lr.is_some(), "vi")?;
            wrong("latent-samples", args.latent_samples.is_some(), "vi")?;
        }
    }
    let schema = Schema::of(&tm.spec, &args.model)?;
    let data = Dataset::load(&args.data, &schema, OutcomeRule::Required)?;
    data.require_rows()?;
    let new_id = data.new_object(&tm.objects)?;
    let ids = IdMap::with_new(&tm.objects, &new_id);
    let new_index = tm.objects.len();
    let ts = data.transitions(&ids)?;
    let rows: Vec<&Row> = data.rows.iter().collect();
    check_all(&tm.model, &data.path, &rows, &ts, new_index + 1)?;
    let locate = |e: AdaptError| match e {
        AdaptError::Data(d) => data_error(&data.path, &rows, d),
        AdaptError::Train(TrainError::Data(d)) => data_error(&data.path, &rows, d),
        other => ByodError::Adapt(other),
    };
    let (posterior, summary) = match args.method {
        AdaptMethod::Vi => {
            let mut settings = ViSettings::default();
            if let Some(s) = args.steps {
                settings.steps = s;
            }
            if let Some(s) = args.anneal_steps {
                settings.anneal_steps = s;
            }
            if let Some(lr) = args.lr {
                settings.config.latent_optimizer = adam("lr", lr)?;
            }
            if let Some(s) = args.latent_samples {
                settings.config.latent_samples = positive("latent-samples", s)?;
            }
            // Full-batch: every transition in each pass.
            let samples = settings.config.latent_samples;
            pass_values(
                &tm.model,
                &ts,
                ts.len().saturating_mul(samples),
                &format!("{} transitions × {samples} latent samples", ts.len()),
                ("latent-samples", "--latent-samples"),
            )?;
            if settings.steps + settings.anneal_steps == 0 {
                return Err(ByodError::Usage {
                    option: "steps",
                    reason: "VI needs at least one step".into(),
                });
            }
            settings.config.seed = args.seed;
            settings.progress = !args.quiet;
            let (q, _) = adapt_vi(&tm.model, &ts, new_index, &settings, None).map_err(locate)?;
            let summary = json!({
                "mean": q.mean(),
                "std": q.std(),
                "steps": settings.steps,
                "anneal_steps": settings.anneal_steps,
            });
            (Posterior::Gaussian(q), summary)
        }
        AdaptMethod::Smc => {
            let mut settings = SmcSettings::default();
            if let Some(p) = args.particles {
                settings.particles = positive("particles", p)?;
            }
            particle_values(settings.particles, tm.model.latent_dim())?;
            if let Some(m) = args.moves {
                settings.moves = m;
            }
            if let Some(t) = args.ess_threshold {
                settings.ess_threshold = t;
            }
            settings.progress = !args.quiet;
            let state =
                adapt_smc(&tm.model, &ts, new_index, &settings, args.seed).map_err(locate)?;
            let w = particles_of(&state)?;
            let (mean, std) = weighted_summary(&w);
            let summary = json!({
                "mean": mean,
                "std": std,
                "ess": w.ess(),
                "log_evidence": state.log_evidence(),
                "particles": w.len(),
                "resamplings": state.history().resampled.iter().filter(|r| **r).count(),
            });
            (Posterior::Particles(w), summary)
        }
    };
    let file = PosteriorFile {
        model_fingerprint: tm.fingerprint(),
        object: new_id.clone(),
        transitions: ts.len(),
        posterior,
        summary: summary.clone(),
    };
    file.save(&args.out)?;
    let mut out = json!({
        "object": new_id,
        "method": args.method,
        "transitions": ts.len(),
        "posterior": args.out.display().to_string(),
    });
    if let (Value::Object(o), Value::Object(s)) = (&mut out, summary) {
        o.extend(s);
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// suggest

/// `ofm suggest`.
#[derive(Clone, Debug, PartialEq, Args)]
pub struct SuggestArgs {
    /// Model file written by `ofm train`.
    #[arg(long)]
    pub model: PathBuf,
    /// Posterior file of the new object, written by `ofm adapt`.
    #[arg(long)]
    pub posterior: PathBuf,
    /// Candidate experiments: a data file whose outcomes are left out (any given are ignored);
    /// every line involves the new object.
    #[arg(long)]
    pub candidates: PathBuf,
    /// How many of the best candidates to print.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Latent draws representing a VI posterior [default: 64]; refused for an SMC posterior.
    #[arg(long)]
    pub samples: Option<usize>,
    /// Most particles of an SMC posterior used (systematic resampling beyond that) [default:
    /// 256]; refused for a VI posterior.
    #[arg(long)]
    pub max_points: Option<usize>,
    /// Monte Carlo draws per information-gain estimate (Gaussian outcomes).
    #[arg(long, default_value_t = 256)]
    pub mc_draws: usize,
    /// Seed of the latent draws and the Monte Carlo plan.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// No progress bar on stderr.
    #[arg(long)]
    pub quiet: bool,
}

impl SuggestArgs {
    /// The command-line defaults for these files.
    pub fn new(
        model: impl Into<PathBuf>,
        posterior: impl Into<PathBuf>,
        candidates: impl Into<PathBuf>,
    ) -> Self {
        SuggestArgs {
            model: model.into(),
            posterior: posterior.into(),
            candidates: candidates.into(),
            k: 10,
            samples: None,
            max_points: None,
            mc_draws: 256,
            seed: 0,
            quiet: false,
        }
    }
}

/// One ranked candidate.
#[derive(Clone, Debug, PartialEq)]
pub struct Suggestion {
    /// 1-based rank.
    pub rank: usize,
    /// 0-based index of the candidate in its file.
    pub index: usize,
    /// Its line in the file.
    pub line: usize,
    /// Its object ids.
    pub objects: Vec<String>,
    /// The information gain about the new object's latent (nats) with its error.
    pub gain: InformationGain,
}

impl Suggestion {
    /// The JSON line printed for it.
    pub fn to_json(&self) -> Value {
        let g = &self.gain;
        json!({
            "rank": self.rank,
            "index": self.index,
            "line": self.line,
            "objects": self.objects,
            "score": g.estimate,
            "std_error": g.std_error,
            "lower": g.lower,
            "upper": g.upper,
            "method": match g.method {
                GainMethod::Exact => "exact",
                GainMethod::MonteCarlo { .. } => "monte_carlo",
            },
        })
    }
}

/// The posterior as weighted latent points: `samples` draws of a Gaussian (seeded), or at most
/// `max_points` particles.
fn posterior_points(
    posterior: &Posterior,
    samples: usize,
    max_points: usize,
    seed: u64,
    path: &Path,
) -> Result<WeightedLatents, ByodError> {
    match posterior {
        Posterior::Gaussian(q) => {
            let samples = count("samples", samples, limits::POSTERIOR_DRAWS)?;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let points: Vec<f64> = (0..samples).flat_map(|_| q.draw(&mut rng)).collect();
            Ok(WeightedLatents::uniform(q.dim(), points))
        }
        Posterior::Particles(p) => {
            let max_points = positive("max-points", max_points)?;
            thin(p, max_points, seed)
                .map_err(|e| ByodError::field(path, None, "posterior", e.to_string()))
        }
    }
}

/// Latent draws representing a VI posterior, by default (`suggest` and `predict`).
const DEFAULT_SAMPLES: usize = 64;
/// Most particles of an SMC posterior used, by default (`suggest` and `predict`).
const DEFAULT_MAX_POINTS: usize = 256;

/// `suggest`'s `--samples` and `--max-points` with their defaults; each applies to one kind of
/// posterior, so the other is refused rather than ignored.
fn point_options(
    posterior: &Posterior,
    samples: Option<usize>,
    max_points: Option<usize>,
) -> Result<(usize, usize), ByodError> {
    match (posterior, samples, max_points) {
        (Posterior::Gaussian(_), _, Some(_)) => Err(ByodError::Usage {
            option: "max-points",
            reason: "applies to an SMC posterior; this one is a VI Gaussian, represented by \
                     --samples draws"
                .into(),
        }),
        (Posterior::Particles(_), Some(_), _) => Err(ByodError::Usage {
            option: "samples",
            reason: "applies to a VI posterior; this one is SMC particles, thinned to at most \
                     --max-points"
                .into(),
        }),
        _ => Ok((
            samples.unwrap_or(DEFAULT_SAMPLES),
            max_points.unwrap_or(DEFAULT_MAX_POINTS),
        )),
    }
}

/// Ranks the candidates of `args.candidates` by information gain about the posterior's object,
/// best first (ties by file order); all of them, not only the top k.
pub fn suggest(args: &SuggestArgs) -> Result<Vec<Suggestion>, ByodError> {
    let tm = TrainedModel::load(&args.model)?;
    let pf = PosteriorFile::load(&args.posterior)?;
    pf.check_model(&tm, &args.posterior)?;
    let schema = Schema::of(&tm.spec, &args.model)?;
    let data = Dataset::load(&args.candidates, &schema, OutcomeRule::Optional)?;
    data.require_rows()?;
    data.require_object(&pf.object)?;
    let ids = IdMap::with_new(&tm.objects, &pf.object);
    let new_index = tm.objects.len();
    let ts = data.transitions(&ids)?;
    let rows: Vec<&Row> = data.rows.iter().collect();
    check_all(&tm.model, &data.path, &rows, &ts, new_index + 1)?;
    let mc_draws = count("mc-draws", args.mc_draws, limits::MC_DRAWS)?;
    let (samples, max_points) = point_options(&pf.posterior, args.samples, args.max_points)?;
    let latents = posterior_points(
        &pf.posterior,
        samples,
        max_points,
        args.seed,
        &args.posterior,
    )?;
    let option = match pf.posterior {
        Posterior::Gaussian(_) => ("samples", "--samples"),
        Posterior::Particles(_) => ("max-points", "--max-points"),
    };
    let what = format!("{} posterior points", latents.len());
    pass_values(&tm.model, &ts, latents.len(), &what, option)?;
    let belief = Belief::latent(&tm.model, new_index, latents)
        .map_err(|e| ByodError::field(&args.posterior, None, "posterior", e.to_string()))?;
    let plan = belief
        .mc_plan(mc_draws, args.seed)
        .map_err(|e| ByodError::Usage {
            option: "mc-draws",
            reason: e.to_string(),
        })?;
    let settings = EntropySettings {
        mc_draws,
        ..EntropySettings::default()
    };
    // Each candidate's gain depends on it alone, so they are scored in parallel with the same
    // results for any thread count; the first error in file order is the one reported.
    let bar = progress_bar(ts.len(), "candidates", args.quiet);
    let gains: Vec<_> = ts
        .par_iter()
        .map(|t| {
            let gain = belief.information(t, &plan, &settings);
            bar.inc(1);
            gain
        })
        .collect();
    bar.finish_and_clear();
    let mut ranked = Vec::with_capacity(ts.len());
    for (i, (gain, row)) in gains.into_iter().zip(&data.rows).enumerate() {
        let gain = gain.map_err(|source| ByodError::Acquisition {
            path: data.path.clone(),
            line: row.line,
            source,
        })?;
        ranked.push(Suggestion {
            rank: 0,
            index: i,
            line: row.line,
            objects: row.ids.clone(),
            gain,
        });
    }
    ranked.sort_by(|a, b| {
        b.gain
            .estimate
            .total_cmp(&a.gain.estimate)
            .then(a.index.cmp(&b.index))
    });
    for (r, s) in ranked.iter_mut().enumerate() {
        s.rank = r + 1;
    }
    Ok(ranked)
}

/// A progress bar on stderr over `len` `items` (hidden with `quiet`; indicatif hides it too
/// when stderr is not a terminal).
fn progress_bar(len: usize, items: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len as u64);
    let template = format!("{{bar:30}} {{pos}}/{{len}} {items} [{{elapsed_precise}}, eta {{eta}}]");
    // The template's placeholders are fixed; keep the default style rather than panic.
    if let Ok(style) = ProgressStyle::with_template(&template) {
        bar.set_style(style);
    }
    bar
}

/// Writes the top `args.k` candidates as JSON Lines (rank, index, line, objects, score —
/// the information gain in nats — its standard error and bounds, method).
pub fn run_suggest(args: &SuggestArgs, out: &mut dyn Write) -> Result<(), ByodError> {
    let k = positive("k", args.k)?;
    let ranked = suggest(args)?;
    let lines: Vec<Value> = ranked.iter().take(k).map(Suggestion::to_json).collect();
    write_lines(out, &lines)
}

// ---------------------------------------------------------------------------------------
// predict

/// `ofm predict`.
#[derive(Clone, Debug, PartialEq, Args)]
pub struct PredictArgs {
    /// Model file written by `ofm train`.
    #[arg(long)]
    pub model: PathBuf,
    /// Posterior file of a new object (written by `ofm adapt`); without it every transition
    /// must involve training objects only.
    #[arg(long)]
    pub posterior: Option<PathBuf>,
    /// Transitions to predict (outcomes optional: given ones get a log density).
    #[arg(long)]
    pub data: PathBuf,
    /// Joint latent draws per transition (each training object from its q(z), a VI posterior
    /// from its Gaussian).
    #[arg(long, default_value_t = DEFAULT_SAMPLES)]
    pub samples: usize,
    /// Most particles of an SMC posterior used (systematic resampling beyond that).
    #[arg(long, default_value_t = DEFAULT_MAX_POINTS)]
    pub max_points: usize,
    /// Seed of the latent draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// No progress bar on stderr.
    #[arg(long)]
    pub quiet: bool,
}

impl PredictArgs {
    /// The command-line defaults for these files.
    pub fn new(model: impl Into<PathBuf>, data: impl Into<PathBuf>) -> Self {
        PredictArgs {
            model: model.into(),
            posterior: None,
            data: data.into(),
            samples: DEFAULT_SAMPLES,
            max_points: DEFAULT_MAX_POINTS,
            seed: 0,
            quiet: false,
        }
    }
}

/// The quantile levels reported.
pub const QUANTILES: [f64; 5] = [0.05, 0.25, 0.5, 0.75, 0.95];

/// The posterior predictive of one transition.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// 0-based index of the transition in its file.
    pub index: usize,
    /// Its line.
    pub line: usize,
    /// Predictive mean (P(y = 1) for a binary outcome).
    pub mean: f64,
    /// Predictive standard deviation.
    pub sd: f64,
    /// Quantiles at [`QUANTILES`].
    pub quantiles: [f64; 5],
    /// The given outcome and its log predictive density.
    pub observed: Option<(f64, f64)>,
}

impl Prediction {
    /// The JSON line printed for it.
    pub fn to_json(&self) -> Value {
        let mut v = json!({
            "index": self.index,
            "line": self.line,
            "mean": self.mean,
            "sd": self.sd,
            "quantiles": {
                "q05": self.quantiles[0],
                "q25": self.quantiles[1],
                "q50": self.quantiles[2],
                "q75": self.quantiles[3],
                "q95": self.quantiles[4],
            },
        });
        if let Some((y, lp)) = self.observed {
            v["outcome"] = json!(y);
            v["log_density"] = json!(lp);
        }
        v
    }
}

/// The predictive mixture of `t`: every (member, slot) pair is a component of weight
/// `w_slot / M`. Slot `s` gives the new object (index `new_index`, if any) the point `s` of
/// `new_points`, and every training object a fresh draw from its q(z); transitions without the
/// new object use `samples` equally weighted slots.
fn mixture(
    model: &Model,
    t: &Transition,
    new_points: Option<(usize, &WeightedLatents)>,
    samples: usize,
    rng: &mut ChaCha8Rng,
) -> Mixture {
    let d = model.latent_dim();
    let involved = new_points.filter(|(k, _)| t.objects.contains(k));
    let (slots, weights): (usize, Vec<f64>) = match involved {
        Some((_, w)) => (w.len(), w.weights.clone()),
        None => (samples, vec![1.0 / samples as f64; samples]),
    };
    let mut batch = model.batch();
    let mut z = Vec::with_capacity(t.objects.len() * d);
    for s in 0..slots {
        z.clear();
        for &k in &t.objects {
            match involved {
                Some((new, w)) if k == new => z.extend_from_slice(w.point(s)),
                _ => z.extend(model.posteriors()[k].draw(rng)),
            }
        }
        model.push_sample(&mut batch, t, &z);
    }
    let m = model.n_members();
    let n_out = model.io().outputs;
    let mut out = Vec::new();
    let mut components = Vec::with_capacity(m * slots);
    let mut mix_w = Vec::with_capacity(m * slots);
    for member in 0..m {
        model
            .net()
            .forward_batch(model.member_params(member), &batch, &mut out);
        for (s, o) in out.chunks_exact(n_out).enumerate() {
            components.push(model.conditional_from_outputs(o));
            mix_w.push(weights[s] / m as f64);
        }
    }
    Mixture {
        components,
        weights: mix_w,
    }
}

/// The posterior predictive of every transition of `args.data`.
pub fn predict(args: &PredictArgs) -> Result<Vec<Prediction>, ByodError> {
    let tm = TrainedModel::load(&args.model)?;
    let pf = match &args.posterior {
        Some(p) => {
            let pf = PosteriorFile::load(p)?;
            pf.check_model(&tm, p)?;
            Some((pf, p))
        }
        None => None,
    };
    let schema = Schema::of(&tm.spec, &args.model)?;
    let data = Dataset::load(&args.data, &schema, OutcomeRule::Optional)?;
    data.require_rows()?;
    let samples = count("samples", args.samples, limits::POSTERIOR_DRAWS)?;
    let ids = match &pf {
        Some((pf, _)) => IdMap::with_new(&tm.objects, &pf.object),
        None => IdMap::training(&tm.objects),
    };
    let ts = data.transitions(&ids)?;
    let rows: Vec<&Row> = data.rows.iter().collect();
    let known = tm.objects.len() + usize::from(pf.is_some());
    check_all(&tm.model, &data.path, &rows, &ts, known)?;
    let points = match &pf {
        Some((pf, path)) => Some(posterior_points(
            &pf.posterior,
            samples,
            args.max_points,
            args.seed,
            path,
        )?),
        None => None,
    };
    let draws = points.as_ref().map_or(samples, |w| w.len().max(samples));
    pass_values(
        &tm.model,
        &ts,
        draws,
        &format!("{draws} latent draws"),
        ("samples", "--samples or --max-points"),
    )?;
    let new_points = points.as_ref().map(|w| (tm.objects.len(), w));
    // Each transition draws from a stream of its own, so they are predicted in parallel with
    // the same results for any thread count; the first error in file order is the one
    // reported.
    let bar = progress_bar(ts.len(), "transitions", args.quiet);
    let predictions: Vec<Result<Prediction, ByodError>> = ts
        .par_iter()
        .zip(&data.rows)
        .enumerate()
        .map(|(i, (t, row))| {
            let mut rng = member_rng(args.seed, i as u64);
            let mix = mixture(&tm.model, t, new_points, samples, &mut rng);
            let prediction = summarise(i, row, &mix, &data.path);
            bar.inc(1);
            prediction
        })
        .collect();
    bar.finish_and_clear();
    predictions.into_iter().collect()
}

/// The prediction reported for transition `index` (file line `row.line`) from its mixture,
/// or which of its values is not finite.
fn summarise(index: usize, row: &Row, mix: &Mixture, path: &Path) -> Result<Prediction, ByodError> {
    let non_finite = |what: &'static str, value: f64| ByodError::NonFinitePrediction {
        path: path.to_path_buf(),
        line: row.line,
        what,
        value,
    };
    if let Some(c) = mix
        .components
        .iter()
        .find(|c| !(c.mean().is_finite() && c.variance().is_finite()))
    {
        return Err(non_finite("component mean", c.mean()));
    }
    let mean = mix.mean();
    let sd = mix.variance().sqrt();
    if !(mean.is_finite() && sd.is_finite()) {
        return Err(non_finite(
            "mean or s.d.",
            if mean.is_finite() { sd } else { mean },
        ));
    }
    Ok(Prediction {
        index,
        line: row.line,
        mean,
        sd,
        quantiles: QUANTILES.map(|q| mix.quantile(q)),
        observed: row.outcome.map(|y| (y, mix.log_density(y))),
    })
}

/// Writes one JSON line per transition of `args.data`: index, line, mean, sd, quantiles
/// (q05 … q95) and, when the outcome is given, the outcome and its log predictive density.
pub fn run_predict(args: &PredictArgs, out: &mut dyn Write) -> Result<(), ByodError> {
    let lines: Vec<Value> = predict(args)?.iter().map(Prediction::to_json).collect();
    write_lines(out, &lines)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(subcommand)]
        command: ByodCommand,
    }

    #[test]
    fn count_options_are_refused_beyond_their_limits() {
        let option = |r: Result<usize, ByodError>| match r {
            Err(ByodError::Usage { option, .. }) => Some(option),
            _ => None,
        };
        assert_eq!(count("mc-draws", 7, 7).unwrap(), 7);
        assert_eq!(option(count("mc-draws", 8, 7)), Some("mc-draws"));
        assert_eq!(option(count("mc-draws", 0, 7)), Some("mc-draws"));
        let values = limits::PARTICLE_VALUES;
        assert!(particle_values(values / 2, 2).is_ok());
        assert!(particle_values(values / 2 + 1, 2).is_err());
        assert!(particle_values(usize::MAX, 2).is_err());
        // The throwing model stores 170 values per sample (see `Mlp::tape_values`).
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/byod/throwing/spec.json");
        let model = Spec::load(&root)
            .unwrap()
            .build_with_seed(&root, 0)
            .unwrap();
        let most = limits::PASS_VALUES / 170;
        let pass = |samples| pass_values(&model, &[], samples, "x", ("latent-samples", "y"));
        assert!(pass(most).is_ok());
        assert!(matches!(
            pass(most + 1),
            Err(ByodError::Usage {
                option: "latent-samples",
                ..
            })
        ));
        assert!(pass(usize::MAX).is_err(), "saturates rather than wraps");
    }

    #[test]
    fn constructors_equal_the_command_line_defaults() {
        let parse = |args: &[&str]| Cli::try_parse_from(args).unwrap().command;
        assert_eq!(
            parse(&["ofm", "train", "--spec", "s", "--data", "d", "--out", "o"]),
            ByodCommand::Train(TrainArgs::new("s", "d", "o"))
        );
        assert_eq!(
            parse(&["ofm", "adapt", "--model", "m", "--data", "d", "--out", "o"]),
            ByodCommand::Adapt(AdaptArgs::new("m", "d", "o", AdaptMethod::Smc))
        );
        assert_eq!(
            parse(&[
                "ofm",
                "suggest",
                "--model",
                "m",
                "--posterior",
                "p",
                "--candidates",
                "c"
            ]),
            ByodCommand::Suggest(SuggestArgs::new("m", "p", "c"))
        );
        assert_eq!(
            parse(&["ofm", "predict", "--model", "m", "--data", "d"]),
            ByodCommand::Predict(PredictArgs::new("m", "d"))
        );
    }

    #[test]
    fn the_validation_split_is_a_seeded_partition() {
        let (t, v) = split(10, 3, 4);
        assert_eq!(v.len(), 3);
        let mut all: Vec<usize> = t.iter().chain(&v).copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
        assert_eq!(split(10, 3, 4), (t, v));
        assert_ne!(split(10, 3, 4).1, split(10, 3, 5).1);
    }
}
