//! `ofm reproduce`: the paper's experiments end to end — training phase per domain (cached),
//! then the adaptation/testing runs of Figures 2 and 3, written as JSON/CSV, SVG figures and a
//! `summary.md` that says which of the paper's claims held.
//!
//! Every run is a pure function of the master seed, its domain and its index: the new object
//! (ball or block), the candidate experiments and the task are shared by all strategies of a
//! run (a paired comparison), and each learner's randomness is keyed by the run and strategy.
//! `--shard K/N` computes the runs whose index in the canonical job list is ≡ K−1 (mod N);
//! `--merge` concatenates shard results into exactly what one machine would have produced.

pub mod config;
pub mod report;
pub mod results;

use config::{ReproduceConfig, StackingSetup, ThrowingSetup};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use ofm_domains::stacking::env::{OverhangTask, StackingEnv};
use ofm_domains::stacking::{self, BlockDistribution, StackingConfig, StackingDataset};
use ofm_domains::throwing::env::{GoalTask, ThrowingEnv};
use ofm_domains::throwing::{self, HiddenProperties, ThrowDataset, ThrowSimulator};
use ofm_dsl::model::{Model, Transition};
use ofm_dsl::network::{GraphNet, Mlp, Network};
use ofm_dsl::outcome::{Bernoulli, Gaussian, Likelihood};
use ofm_inference::active::{
    AdaptationLoop, Environment, LatentInference, LatentLearner, Learner, LoopReport, LoopSettings,
    Strategy as LoopStrategy,
};
use ofm_inference::baseline::{EnsembleLearner, FineTuneSettings};
use ofm_inference::engine::{ProgressBarObserver, Runner};
use ofm_inference::optim::Adam;
use ofm_inference::train::{TrainConfig, TrainEngine};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use rayon::prelude::*;
use results::{Figure, Results, RunResult, Strategy};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which domains to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DomainChoice {
    /// Throwing only (Figure 2 right).
    Throwing,
    /// Stacking only (Figure 2 left, Figure 3).
    Stacking,
    /// Both.
    All,
}

/// `ofm reproduce` options.
#[derive(Clone, Debug, clap::Args)]
pub struct ReproduceArgs {
    /// Domains to run.
    #[arg(long, value_enum, default_value = "all")]
    pub domain: DomainChoice,
    /// Adaptation/testing runs per strategy (at most 10 000).
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// A reduced configuration that still shows the effects (≤ 10 minutes here).
    #[arg(long)]
    pub quick: bool,
    /// A tiny configuration for tests (seconds; shows nothing).
    #[arg(long, hide = true)]
    pub tiny: bool,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (default: all cores; at most 1024).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Output directory.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// Run only the K-th of N disjoint slices of the runs, as "K/N".
    #[arg(long, value_parser = parse_shard)]
    pub shard: Option<(usize, usize)>,
    /// Merge the results of these shard output directories into --out (runs nothing).
    #[arg(long, num_args = 1..)]
    pub merge: Vec<PathBuf>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (k, n) = s
        .split_once('/')
        .ok_or_else(|| format!("shard must be K/N, got {s:?}"))?;
    let k: usize = k
        .trim()
        .parse()
        .map_err(|_| format!("bad shard index {k:?}"))?;
    let n: usize = n
        .trim()
        .parse()
        .map_err(|_| format!("bad shard count {n:?}"))?;
    if n == 0 || k == 0 || k > n {
        return Err(format!("shard {k}/{n}: need 1 ≤ K ≤ N"));
    }
    Ok((k, n))
}

/// Why a reproduction failed.
#[derive(Debug, thiserror::Error)]
pub enum ReproduceError {
    /// Reading or writing files.
    #[error("{path}: {message}")]
    Io {
        /// File.
        path: PathBuf,
        /// What happened.
        message: String,
    },
    /// Shards to merge disagree.
    #[error("cannot merge: {0}")]
    Merge(String),
    /// An experiment failed.
    #[error("{0}")]
    Experiment(String),
    /// A command-line option has an invalid value.
    #[error("option --{option}: {reason}")]
    Usage {
        /// The option's long name.
        option: &'static str,
        /// Why the value is invalid.
        reason: String,
    },
}

/// The most `--runs` accepted: the job list is allocated up front (the paper uses 20).
pub const MAX_RUNS: usize = 10_000;
/// The most `--threads` accepted: every one is an OS thread with its own stack, and results do
/// not depend on the count.
pub const MAX_THREADS: usize = 1024;

/// Refuses `--runs` and `--threads` beyond [`MAX_RUNS`] and [`MAX_THREADS`].
fn check_counts(args: &ReproduceArgs) -> Result<(), ReproduceError> {
    let too_many = |option, v: usize, max| ReproduceError::Usage {
        option,
        reason: format!("{v} is more than the {max} supported"),
    };
    if args.runs > MAX_RUNS {
        return Err(too_many("runs", args.runs, MAX_RUNS));
    }
    match args.threads {
        Some(t) if t > MAX_THREADS => Err(too_many("threads", t, MAX_THREADS)),
        _ => Ok(()),
    }
}

fn experiment<E: std::fmt::Display>(context: &str) -> impl FnOnce(E) -> ReproduceError + '_ {
    move |e| ReproduceError::Experiment(format!("{context}: {e}"))
}

/// What a reproduction wrote.
#[derive(Clone, Debug, Serialize)]
pub struct ReproduceSummary {
    /// Output directory.
    pub out: PathBuf,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Runs in the results.
    pub runs: usize,
    /// Wall time (s).
    pub seconds: f64,
}

/// Runs (or merges) a reproduction.
pub fn run(args: &ReproduceArgs) -> Result<ReproduceSummary, ReproduceError> {
    let start = Instant::now();
    check_counts(args)?;
    let work = || -> Result<Results, ReproduceError> {
        if !args.merge.is_empty() {
            return merge(&args.merge);
        }
        let config = if args.tiny {
            ReproduceConfig::tiny(args.runs, args.seed)
        } else if args.quick {
            ReproduceConfig::quick(args.runs, args.seed)
        } else {
            ReproduceConfig::full(args.runs, args.seed)
        };
        compute(&config, args)
    };
    let results = match args.threads {
        Some(t) => rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .map_err(experiment("thread pool"))?
            .install(work)?,
        None => work()?,
    };
    std::fs::create_dir_all(&args.out).map_err(|e| ReproduceError::Io {
        path: args.out.clone(),
        message: e.to_string(),
    })?;
    let files = report::write_outputs(&results, &args.out).map_err(|e| ReproduceError::Io {
        path: args.out.clone(),
        message: e.to_string(),
    })?;
    Ok(ReproduceSummary {
        out: args.out.clone(),
        files,
        runs: results.runs.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

fn merge(dirs: &[PathBuf]) -> Result<Results, ReproduceError> {
    let mut merged: Option<Results> = None;
    for dir in dirs {
        let path = dir.join("runs.json");
        let text = std::fs::read_to_string(&path).map_err(|e| ReproduceError::Io {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let part: Results = serde_json::from_str(&text).map_err(|e| ReproduceError::Io {
            path: path.clone(),
            message: e.to_string(),
        })?;
        match &mut merged {
            None => merged = Some(part),
            Some(m) => {
                if m.config != part.config {
                    return Err(ReproduceError::Merge(format!(
                        "{} was produced with another configuration",
                        path.display()
                    )));
                }
                m.runs.extend(part.runs);
            }
        }
    }
    let mut merged = merged.ok_or_else(|| ReproduceError::Merge("no directories".into()))?;
    merged.sort();
    let before = merged.runs.len();
    merged
        .runs
        .dedup_by(|a, b| (a.figure, a.strategy, a.run) == (b.figure, b.strategy, b.run));
    if merged.runs.len() != before {
        return Err(ReproduceError::Merge(
            "two shards contain the same run".into(),
        ));
    }
    Ok(merged)
}

/// The computations, in canonical order (Figure 3's ensemble curve reuses Figure 2's
/// information-gain runs, which are the same computation).
fn jobs(config: &ReproduceConfig, domain: DomainChoice) -> Vec<(Domain, Strategy, usize)> {
    let mut out = Vec::new();
    if domain != DomainChoice::Stacking {
        for s in [
            Strategy::InformationGain,
            Strategy::Random,
            Strategy::NoLatentBaseline,
        ] {
            out.extend((0..config.runs).map(|r| (Domain::Throwing, s, r)));
        }
    }
    if domain != DomainChoice::Throwing {
        for s in [
            Strategy::InformationGain,
            Strategy::Random,
            Strategy::NoLatentBaseline,
            Strategy::SingleNetwork,
        ] {
            out.extend((0..config.runs).map(|r| (Domain::Stacking, s, r)));
        }
    }
    out
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Domain {
    Throwing,
    Stacking,
}

/// A seed derived from the master seed and labels (SplitMix64 steps).
fn derive(seed: u64, labels: &[u64]) -> u64 {
    let mut x = seed ^ 0x6F66_6D00_0000_0000;
    for &l in labels {
        x = x.wrapping_add(l).wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x = z ^ (z >> 31);
    }
    x
}

fn compute(config: &ReproduceConfig, args: &ReproduceArgs) -> Result<Results, ReproduceError> {
    let cache = args.out.join("cache");
    let all = jobs(config, args.domain);
    let mine: Vec<(Domain, Strategy, usize)> = all
        .iter()
        .enumerate()
        .filter(|(i, _)| args.shard.is_none_or(|(k, n)| i % n == k - 1))
        .map(|(_, j)| *j)
        .collect();
    let throwing = if mine.iter().any(|j| j.0 == Domain::Throwing) {
        Some(train_throwing(
            &config.throwing,
            config.seed,
            &cache,
            !args.quiet,
        )?)
    } else {
        None
    };
    let stacking = if mine.iter().any(|j| j.0 == Domain::Stacking) {
        Some(train_stacking(
            &config.stacking,
            config.seed,
            &cache,
            !args.quiet,
        )?)
    } else {
        None
    };
    let bar = progress(!args.quiet, mine.len() as u64, "adaptation runs");
    let outcomes: Vec<Result<Vec<RunResult>, ReproduceError>> = mine
        .par_iter()
        .map(|&(domain, strategy, run)| {
            let r = match domain {
                Domain::Throwing => {
                    throwing_run(throwing.as_ref().expect("trained"), config, strategy, run)
                        .map(|r| vec![r])
                }
                Domain::Stacking => {
                    let r =
                        stacking_run(stacking.as_ref().expect("trained"), config, strategy, run)?;
                    let mut v = vec![r.clone()];
                    if strategy == Strategy::InformationGain {
                        v.push(RunResult {
                            figure: Figure::Fig3,
                            ..r
                        });
                    }
                    Ok(v)
                }
            };
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    let mut runs = Vec::new();
    for o in outcomes {
        runs.extend(o?);
    }
    let mut results = Results {
        config: serde_json::json!({
            "config": config,
            "domain": format!("{:?}", args.domain).to_lowercase(),
        }),
        runs,
    };
    results.sort();
    Ok(results)
}

fn progress(show: bool, len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(
        Some(len),
        if show {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        },
    );
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:>20} [{bar:30}] {pos}/{len} {elapsed_precise} (eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// FNV-1a, 64 bits.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// This build's identity in cache keys: the package version and a fingerprint of the running
/// executable, so that a training phase cached by another build (another release, or the same
/// one with changed code) is recomputed rather than reused. If the executable cannot be read,
/// the version alone.
fn build_identity() -> &'static str {
    static IDENTITY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    IDENTITY.get_or_init(|| {
        let version = env!("CARGO_PKG_VERSION");
        match std::env::current_exe().and_then(std::fs::read) {
            Ok(bytes) => format!("{version}+{:016x}", fnv1a(&bytes)),
            Err(_) => version.to_string(),
        }
    })
}

/// The cache file name of a training configuration: FNV-1a of its JSON, seed and `build`.
fn cache_key(tag: &str, json: &serde_json::Value, seed: u64, build: &str) -> String {
    let h = fnv1a(format!("{tag}|{json}|{seed}|{build}|v1").as_bytes());
    format!("{tag}-{h:016x}.json")
}

/// The value cached under (`tag`, `key`, `seed`) in `cache`, or `build()`'s result, saved there.
/// An unreadable cache file is rebuilt rather than trusted.
fn cached<T: Serialize + serde::de::DeserializeOwned>(
    cache: &Path,
    tag: &str,
    key: &serde_json::Value,
    seed: u64,
    build: impl FnOnce() -> Result<T, ReproduceError>,
) -> Result<T, ReproduceError> {
    let path = cache.join(cache_key(tag, key, seed, build_identity()));
    if let Some(value) = std::fs::read_to_string(&path)
        .ok()
        .and_then(|text| serde_json::from_str(&text).ok())
    {
        return Ok(value);
    }
    let value = build()?;
    save_cached(&path, &value)?;
    Ok(value)
}

fn save_cached<T: Serialize>(path: &Path, value: &T) -> Result<(), ReproduceError> {
    let io = |e: std::io::Error| ReproduceError::Io {
        path: path.to_owned(),
        message: e.to_string(),
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let text = serde_json::to_string(value).map_err(experiment("cache"))?;
    ofm_dsl::io::write_atomic(path, text.as_bytes()).map_err(io)
}

fn fit<N: Network, L: Likelihood>(
    model: Model<N, L>,
    data: &[Transition],
    n_objects: usize,
    config: TrainConfig,
    steps: u64,
    show: bool,
    what: &str,
) -> Result<Model<N, L>, ReproduceError> {
    let engine = TrainEngine::new(&model, data, n_objects, config).map_err(experiment(what))?;
    let mut runner = Runner::new(&engine).max_steps(steps);
    if show {
        eprintln!("training {what}");
        runner = runner.observer(Box::new(ProgressBarObserver::new()));
    }
    let report = runner.run(engine.init_state()).map_err(experiment(what))?;
    Ok(engine.finish(&report.state))
}

/// The trained throwing models.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ThrowingModels {
    /// The latent model.
    pub latent: Model<Mlp, Gaussian>,
    /// The no-latent ensemble.
    pub plain: Model<Mlp, Gaussian>,
}

fn train_config(batch: usize, samples: usize, seed: u64) -> TrainConfig {
    TrainConfig {
        batch_size: batch,
        latent_samples: samples,
        theta_optimizer: Adam::with_lr(2e-3).expect("valid"),
        latent_optimizer: Adam::with_lr(2e-2).expect("valid"),
        seed,
        ..TrainConfig::default()
    }
}

fn train_throwing(
    s: &ThrowingSetup,
    seed: u64,
    cache: &Path,
    show: bool,
) -> Result<ThrowingModels, ReproduceError> {
    // Only what the training phase depends on keys the cache.
    let key = serde_json::json!([
        s.balls,
        s.throws_per_ball,
        s.members,
        s.train_steps,
        s.batch_size,
        s.latent_samples
    ]);
    cached(cache, "throwing", &key, seed, || {
        build_throwing(s, seed, show)
    })
}

fn build_throwing(
    s: &ThrowingSetup,
    seed: u64,
    show: bool,
) -> Result<ThrowingModels, ReproduceError> {
    let sim = ThrowSimulator::default();
    if show {
        eprintln!(
            "simulating {} throws of {} balls",
            s.balls * s.throws_per_ball,
            s.balls
        );
    }
    let ds = ThrowDataset::generate(
        &sim,
        HiddenProperties::CodeVersion,
        s.balls,
        s.throws_per_ball,
        0.0,
        derive(seed, &[1, 0]),
    )
    .map_err(experiment("throwing data"))?;
    let data = throwing::model::transitions(&ds);
    let norm = throwing::model::normalisation(&data);
    let mut latent = throwing::model::throwing_model(s.members, derive(seed, &[1, 1]))
        .map_err(experiment("throwing model"))?;
    latent
        .set_normalisation(norm.clone())
        .map_err(experiment("normalisation"))?;
    let mut plain = throwing::model::no_latent_model(s.members, derive(seed, &[1, 2]))
        .map_err(experiment("throwing model"))?;
    plain
        .set_normalisation(norm)
        .map_err(experiment("normalisation"))?;
    let cfg = train_config(s.batch_size, s.latent_samples, derive(seed, &[1, 3]));
    let latent = fit(
        latent,
        &data,
        s.balls,
        cfg.clone(),
        s.train_steps,
        show,
        "throwing (latent)",
    )?;
    let plain = fit(
        plain,
        &data,
        s.balls,
        TrainConfig {
            latent_samples: 1,
            ..cfg
        },
        s.train_steps,
        show,
        "throwing (no latent)",
    )?;
    Ok(ThrowingModels { latent, plain })
}

/// The trained stacking models and the training blocks.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StackingModels {
    /// The training blocks (ground truth; the environment's known blocks).
    pub blocks: stacking::BlockSet,
    /// The latent ensemble.
    pub latent: Model<GraphNet, Bernoulli>,
    /// The no-latent ensemble.
    pub plain: Model<GraphNet, Bernoulli>,
    /// The latent model with a single network.
    pub single: Model<GraphNet, Bernoulli>,
}

fn train_stacking(
    s: &StackingSetup,
    seed: u64,
    cache: &Path,
    show: bool,
) -> Result<StackingModels, ReproduceError> {
    let key = serde_json::json!([
        s.blocks,
        s.towers,
        s.members,
        s.train_steps,
        s.batch_size,
        s.latent_samples
    ]);
    cached(cache, "stacking", &key, seed, || {
        build_stacking(s, seed, show)
    })
}

fn build_stacking(
    s: &StackingSetup,
    seed: u64,
    show: bool,
) -> Result<StackingModels, ReproduceError> {
    let ds = StackingDataset::generate(
        &StackingConfig {
            n_blocks: s.blocks,
            n_towers: s.towers,
            ..StackingConfig::default()
        },
        derive(seed, &[2, 0]),
    )
    .map_err(experiment("stacking data"))?;
    let data = stacking::model::transitions(&ds);
    let norm = stacking::model::normalisation(&data);
    let build = |latent: bool, members: usize, tag: u64| {
        let m = if latent {
            stacking::model::stacking_model(members, derive(seed, &[2, tag]))
        } else {
            stacking::model::no_latent_model(members, derive(seed, &[2, tag]))
        };
        let mut m = m.map_err(experiment("stacking model"))?;
        m.set_normalisation(norm.clone())
            .map_err(experiment("normalisation"))?;
        Ok::<_, ReproduceError>(m)
    };
    let cfg = train_config(s.batch_size, s.latent_samples, derive(seed, &[2, 9]));
    let latent = fit(
        build(true, s.members, 1)?,
        &data,
        s.blocks,
        cfg.clone(),
        s.train_steps,
        show,
        "stacking (latent)",
    )?;
    let plain = fit(
        build(false, s.members, 2)?,
        &data,
        s.blocks,
        TrainConfig {
            latent_samples: 1,
            ..cfg.clone()
        },
        s.train_steps,
        show,
        "stacking (no latent)",
    )?;
    let single = fit(
        build(true, 1, 3)?,
        &data,
        s.blocks,
        cfg,
        s.train_steps,
        show,
        "stacking (single network)",
    )?;
    Ok(StackingModels {
        blocks: ds.blocks.clone(),
        latent,
        plain,
        single,
    })
}

fn loop_settings(
    config: &ReproduceConfig,
    candidates: usize,
    strategy: Strategy,
    seed: u64,
) -> LoopSettings {
    LoopSettings {
        budget: config.budget,
        candidates,
        strategy: if strategy == Strategy::Random {
            LoopStrategy::Random
        } else {
            LoopStrategy::InformationGain
        },
        seed,
        ..LoopSettings::default()
    }
}

fn to_result<A: Serialize>(
    figure: Figure,
    strategy: Strategy,
    run: usize,
    seed: u64,
    report: LoopReport<A>,
) -> Result<RunResult, ReproduceError> {
    let values = report
        .records
        .iter()
        .map(|r| {
            r.metric
                .ok_or_else(|| ReproduceError::Experiment("missing metric".into()))
        })
        .collect::<Result<Vec<f64>, _>>()?;
    let actions = report
        .records
        .iter()
        .filter_map(|r| r.action.as_ref())
        .map(|a| serde_json::to_value(a).map_err(experiment("action")))
        .collect::<Result<_, _>>()?;
    let outcomes = report.records.iter().filter_map(|r| r.outcome).collect();
    Ok(RunResult {
        figure,
        strategy,
        run,
        seed,
        metric: figure.metric().to_string(),
        values,
        actions,
        outcomes,
        falls: Vec::new(),
        executions: 0,
    })
}

fn run_loop<E, Lr>(
    settings: LoopSettings,
    env: &mut E,
    learner: &mut Lr,
    metric: impl FnMut(
        &mut E,
        &ofm_inference::acquisition::Belief<'_, Lr::Net, Lr::Lik>,
        &mut ChaCha8Rng,
    ) -> Result<f64, ofm_inference::active::MetricError>,
) -> Result<LoopReport<E::Action>, ReproduceError>
where
    E: Environment,
    Lr: Learner,
{
    AdaptationLoop::new(settings)
        .metric(metric)
        .run(env, learner)
        .map_err(experiment("adaptation loop"))
}

fn throwing_run(
    models: &ThrowingModels,
    config: &ReproduceConfig,
    strategy: Strategy,
    run: usize,
) -> Result<RunResult, ReproduceError> {
    let s = &config.throwing;
    let run_seed = derive(config.seed, &[10, run as u64]);
    let learner_seed = derive(run_seed, &[strategy as u64]);
    let new_object = s.balls;
    let mut env = ThrowingEnv::new(HiddenProperties::CodeVersion, new_object, 0.0);
    let settings = loop_settings(config, s.candidates, strategy, run_seed);
    let mut task: Option<GoalTask> = None;
    let mut metric = |env: &mut ThrowingEnv,
                      belief: &ofm_inference::acquisition::Belief<'_, Mlp, Gaussian>,
                      _: &mut ChaCha8Rng| {
        let task = task.get_or_insert_with(|| {
            GoalTask::sample(
                env,
                s.goals,
                s.plan_candidates,
                &mut ChaCha8Rng::seed_from_u64(derive(run_seed, &[77])),
            )
        });
        task.rmse(env, belief)
    };
    let report = match strategy {
        Strategy::NoLatentBaseline => {
            let mut learner = EnsembleLearner::new(
                models.plain.clone(),
                new_object,
                FineTuneSettings::default(),
            )
            .map_err(experiment("baseline"))?;
            run_loop(settings, &mut env, &mut learner, &mut metric)?
        }
        _ => {
            let mut learner = LatentLearner::new(
                &models.latent,
                new_object,
                LatentInference::smc(s.particles),
                learner_seed,
            )
            .and_then(|l| l.max_points(s.belief_points))
            .map_err(experiment("learner"))?;
            run_loop(settings, &mut env, &mut learner, &mut metric)?
        }
    };
    to_result(Figure::Fig2Throwing, strategy, run, run_seed, report)
}

fn stacking_run(
    models: &StackingModels,
    config: &ReproduceConfig,
    strategy: Strategy,
    run: usize,
) -> Result<RunResult, ReproduceError> {
    let s = &config.stacking;
    let run_seed = derive(config.seed, &[20, run as u64]);
    let learner_seed = derive(run_seed, &[strategy as u64]);
    let mut env = StackingEnv::new(models.blocks.clone(), BlockDistribution::default(), 0.003);
    let new_object = env.new_object();
    let settings = loop_settings(config, s.candidates, strategy, run_seed);
    let mut pick = ChaCha8Rng::seed_from_u64(derive(run_seed, &[78]));
    let bases: Vec<usize> = (0..s.bases)
        .map(|_| rand::RngExt::random_range(&mut pick, 0..s.blocks))
        .collect();
    let task = OverhangTask {
        bases,
        grid: s.grid,
        executions: s.executions,
    };
    // The metric is the mean regret; the falls among the executed test towers are recorded
    // beside it (a regret of 1 is not a fall: a cautious plan that stands flush has regret 1).
    let mut falls: Vec<usize> = Vec::with_capacity(config.budget + 1);
    let mut executions = 0;
    let metric = |env: &mut StackingEnv,
                  belief: &ofm_inference::acquisition::Belief<'_, GraphNet, Bernoulli>,
                  rng: &mut ChaCha8Rng| {
        let out = task.evaluate(env, belief, rng)?;
        falls.push(out.falls);
        executions = out.executions;
        Ok(out.regret)
    };
    let latent_learner = |model| {
        LatentLearner::new(
            model,
            new_object,
            LatentInference::smc(s.particles),
            learner_seed,
        )
        .and_then(|l| l.max_points(s.belief_points))
        .map_err(experiment("learner"))
    };
    let report = match strategy {
        Strategy::NoLatentBaseline => {
            let mut learner = EnsembleLearner::new(
                models.plain.clone(),
                new_object,
                FineTuneSettings::default(),
            )
            .map_err(experiment("baseline"))?;
            run_loop(settings, &mut env, &mut learner, metric)?
        }
        Strategy::SingleNetwork => {
            let mut learner = latent_learner(&models.single)?;
            run_loop(settings, &mut env, &mut learner, metric)?
        }
        _ => {
            let mut learner = latent_learner(&models.latent)?;
            run_loop(settings, &mut env, &mut learner, metric)?
        }
    };
    let figure = if strategy == Strategy::SingleNetwork {
        Figure::Fig3
    } else {
        Figure::Fig2Stacking
    };
    let mut result = to_result(figure, strategy, run, run_seed, report)?;
    if falls.len() != result.values.len() {
        return Err(ReproduceError::Experiment(format!(
            "stacking run {run}: {} fall records for {} metric values",
            falls.len(),
            result.values.len()
        )));
    }
    result.falls = falls;
    result.executions = executions;
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_keys_separate_builds_settings_and_seeds() {
        let settings = serde_json::json!({"epochs": 3});
        let key = cache_key("throwing", &settings, 1, "0.1.0+00ab");
        assert!(key.starts_with("throwing-") && key.ends_with(".json"));
        assert_eq!(key, cache_key("throwing", &settings, 1, "0.1.0+00ab"));
        assert_ne!(key, cache_key("throwing", &settings, 1, "0.1.0+00ac"));
        assert_ne!(key, cache_key("throwing", &settings, 2, "0.1.0+00ab"));
        let longer = serde_json::json!({"epochs": 4});
        assert_ne!(key, cache_key("throwing", &longer, 1, "0.1.0+00ab"));
    }

    /// The identity changes with every byte of the executable, not only with the version.
    #[test]
    fn build_identity_fingerprints_the_executable() {
        let exe = std::fs::read(std::env::current_exe().unwrap()).unwrap();
        let expected = format!("{}+{:016x}", env!("CARGO_PKG_VERSION"), fnv1a(&exe));
        assert_eq!(build_identity(), expected);
        assert_ne!(fnv1a(b"ofm"), fnv1a(b"ofn"));
    }

    /// A run whose metric could not be evaluated at some step (NaN, written as `null`) merges.
    #[test]
    fn merge_reads_back_nan_entries() {
        let shard = |run: usize, values: Vec<f64>| Results {
            config: serde_json::json!({"runs": 2}),
            runs: vec![RunResult {
                figure: Figure::Fig2Throwing,
                strategy: Strategy::Random,
                run,
                seed: run as u64,
                metric: "rmse".to_owned(),
                values,
                actions: vec![],
                outcomes: vec![],
                falls: vec![],
                executions: 0,
            }],
        };
        let root = std::env::temp_dir().join(format!("ofm-merge-nan-{}", std::process::id()));
        let dirs = [root.join("b"), root.join("a")];
        for (dir, results) in dirs
            .iter()
            .zip([shard(1, vec![0.5, 0.25]), shard(0, vec![1.0, f64::NAN])])
        {
            std::fs::create_dir_all(dir).unwrap();
            let text = serde_json::to_string_pretty(&results).unwrap();
            std::fs::write(dir.join("runs.json"), text).unwrap();
        }
        let merged = merge(&dirs);
        std::fs::remove_dir_all(&root).unwrap();
        let merged = merged.unwrap();
        let runs: Vec<usize> = merged.runs.iter().map(|r| r.run).collect();
        assert_eq!(runs, [0, 1]);
        assert_eq!(merged.runs[0].values[0], 1.0);
        assert!(merged.runs[0].values[1].is_nan());
        assert_eq!(merged.runs[1].values, [0.5, 0.25]);
    }
}
