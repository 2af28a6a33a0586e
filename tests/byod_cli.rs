//! Bring-your-own-data commands end to end: `train`, `adapt`, `suggest` and `predict` on the
//! tutorial's files (docs/byod: a throwing-like MLP with action features and one object per
//! transition; a stacking-like graph network over 2–5 objects with per-object features and a
//! Bernoulli outcome), on generated data with a known answer, through the `ofm` binary, and
//! against inconsistent files.

use ofm::byod::commands::{Prediction, Suggestion, limits, predict, suggest};
use ofm::byod::{
    AdaptArgs, AdaptMethod, ByodCommand, ByodError, Posterior, PosteriorFile, PredictArgs,
    SuggestArgs, TrainArgs, TrainedModel, run_adapt, run_command, run_predict, run_suggest,
    run_train,
};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn docs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/byod")
}

/// A fresh directory under the system temp dir, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("ofm-byod-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
    fn join(&self, f: &str) -> PathBuf {
        self.0.join(f)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn lines(out: &[u8]) -> Vec<Value> {
    std::str::from_utf8(out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn check_prediction_line(v: &Value) {
    let q: Vec<f64> = ["q05", "q25", "q50", "q75", "q95"]
        .iter()
        .map(|k| f(&v["quantiles"][k]))
        .collect();
    assert!(
        q.windows(2).all(|w| w[0] <= w[1]),
        "quantiles not ordered: {v}"
    );
    assert!(f(&v["sd"]) >= 0.0 && f(&v["mean"]).is_finite(), "{v}");
}

/// Expects a field error and returns (file name, line, field).
fn located(e: &ByodError) -> (String, Option<usize>, String) {
    let name = |p: &Path| p.file_name().unwrap().to_string_lossy().into_owned();
    match e {
        ByodError::Field {
            path, line, field, ..
        } => (name(path), *line, field.clone()),
        ByodError::Mismatch { path, field, .. } => (name(path), None, field.clone()),
        other => panic!("not a located error: {other}"),
    }
}

#[test]
fn throwing_files_round_trip_every_command() {
    let tmp = TempDir::new("throwing");
    let dir = docs().join("throwing");
    let model_path = tmp.join("model.json");
    let mut train = TrainArgs::new(dir.join("spec.json"), dir.join("train.jsonl"), &model_path);
    train.steps = Some(60);
    train.latent_samples = 2;
    train.val_frac = 0.2;
    train.validate_every = Some(10);
    train.patience = 2;
    train.quiet = true;
    let summary = run_train(&train).unwrap();
    assert_eq!(summary["objects"], 8);
    assert_eq!(summary["transitions"]["train"], 160);
    assert_eq!(summary["transitions"]["validation"], 40);
    let steps = summary["steps"].as_u64().unwrap();
    assert!((1..=60).contains(&steps), "{summary}");
    assert!(
        f(&summary["best_validation"]["nlpd"]).is_finite(),
        "{summary}"
    );
    assert!(f(&summary["last"]["loss_theta"]).is_finite(), "{summary}");
    assert_eq!(summary["restored_best"], true, "{summary}");

    let tm = TrainedModel::load(&model_path).unwrap();
    let ids: Vec<String> = (0..8).map(|k| format!("ball-{k}")).collect();
    assert_eq!(tm.objects, ids, "ids in order of first appearance");
    assert_eq!(tm.model.posteriors().len(), 8);
    assert_eq!(tm.model.n_members(), 10);
    assert_eq!(summary["fingerprint"], tm.fingerprint().as_str());
    // The fingerprint survives a save/load round trip (posteriors refer to it).
    let copy = tmp.join("copy.json");
    tm.save(&copy).unwrap();
    assert_eq!(TrainedModel::load(&copy).unwrap(), tm);
    assert_eq!(
        TrainedModel::load(&copy).unwrap().fingerprint(),
        tm.fingerprint()
    );

    // Adapt by VI and by SMC.
    let vi_path = tmp.join("vi.json");
    let mut vi = AdaptArgs::new(
        &model_path,
        dir.join("new_ball.jsonl"),
        &vi_path,
        AdaptMethod::Vi,
    );
    vi.steps = Some(60);
    vi.anneal_steps = Some(20);
    let s = run_adapt(&vi).unwrap();
    assert_eq!(s["object"], "red-ball");
    assert_eq!(s["transitions"], 6);
    assert_eq!(s["method"], "vi");
    let pf = PosteriorFile::load(&vi_path).unwrap();
    assert!(matches!(pf.posterior, Posterior::Gaussian(ref q) if q.dim() == 2));

    let smc_path = tmp.join("smc.json");
    let mut smc = AdaptArgs::new(
        &model_path,
        dir.join("new_ball.jsonl"),
        &smc_path,
        AdaptMethod::Smc,
    );
    smc.particles = Some(200);
    let s = run_adapt(&smc).unwrap();
    assert_eq!(s["particles"], 200);
    assert!(
        f(&s["ess"]) > 1.0 && f(&s["log_evidence"]).is_finite(),
        "{s}"
    );
    let pf = PosteriorFile::load(&smc_path).unwrap();
    let Posterior::Particles(w) = &pf.posterior else {
        panic!("SMC wrote a Gaussian")
    };
    assert!((w.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    assert_eq!(pf.model_fingerprint, tm.fingerprint());
    // An option of the other method is refused rather than ignored.
    let mut bad = smc.clone();
    bad.steps = Some(3);
    assert!(matches!(
        run_adapt(&bad),
        Err(ByodError::Usage {
            option: "steps",
            ..
        })
    ));

    // Sizes whose buffers could not be allocated are refused up front, naming the option.
    let refused = |r: Result<Value, ByodError>| match r {
        Err(ByodError::Usage { option, .. }) => option,
        other => panic!("expected a usage error, got {other:?}"),
    };
    let mut huge = smc.clone();
    huge.particles = Some(limits::PARTICLE_VALUES / 2 + 1);
    assert_eq!(refused(run_adapt(&huge)), "particles");
    let mut huge = vi.clone();
    huge.latent_samples = Some(limits::PASS_VALUES / 6 + 1);
    assert_eq!(refused(run_adapt(&huge)), "latent-samples");
    let mut huge = train.clone();
    huge.latent_samples = usize::MAX;
    assert_eq!(refused(run_train(&huge)), "latent-samples");

    // Suggest: the top k, best first, each the best of the rest.
    let mut sg = SuggestArgs::new(&model_path, &smc_path, dir.join("candidates.csv"));
    sg.k = 5;
    sg.mc_draws = 64;
    sg.max_points = Some(64);
    let mut out = Vec::new();
    run_suggest(&sg, &mut out).unwrap();
    let top = lines(&out);
    assert_eq!(top.len(), 5);
    let all: Vec<Suggestion> = suggest(&sg).unwrap();
    assert_eq!(all.len(), 40);
    // The candidates are scored in parallel: one thread ranks them the same, bit for bit.
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    assert_eq!(one_thread.install(|| suggest(&sg)).unwrap(), all);
    for (r, v) in top.iter().enumerate() {
        assert_eq!(v["rank"], r + 1);
        assert_eq!(v["method"], "monte_carlo");
        assert!(f(&v["std_error"]) > 0.0, "{v}");
        assert!(f(&v["lower"]) <= f(&v["upper"]), "{v}");
        let i = v["index"].as_u64().unwrap() as usize;
        assert_eq!(v["line"], i + 2, "header is line 1");
        assert!(all[r..].iter().all(|s| s.gain.estimate <= f(&v["score"])));
    }
    // The same with the VI posterior.
    let mut sg_vi = sg.clone();
    sg_vi.posterior = vi_path.clone();
    sg_vi.samples = Some(16);
    let suggest_refused = |args: &SuggestArgs| match suggest(args) {
        Err(ByodError::Usage { option, .. }) => option,
        other => panic!("expected a usage error, got {other:?}"),
    };
    // Each point option applies to one kind of posterior; the other is refused, not ignored.
    assert_eq!(suggest_refused(&sg_vi), "max-points");
    sg_vi.max_points = None;
    assert_eq!(suggest(&sg_vi).unwrap().len(), 40);
    let mut both = sg.clone();
    both.samples = Some(16);
    assert_eq!(suggest_refused(&both), "samples");
    let mut huge = sg_vi.clone();
    huge.samples = Some(limits::POSTERIOR_DRAWS + 1);
    assert_eq!(suggest_refused(&huge), "samples");
    let mut huge = sg.clone();
    huge.mc_draws = limits::MC_DRAWS + 1;
    assert_eq!(suggest_refused(&huge), "mc-draws");

    // Predict the held-out throws of the new ball (outcomes given: log densities).
    let mut pr = PredictArgs::new(&model_path, dir.join("test.csv"));
    pr.posterior = Some(smc_path.clone());
    pr.max_points = 64;
    let mut out = Vec::new();
    run_predict(&pr, &mut out).unwrap();
    let preds = lines(&out);
    assert_eq!(preds.len(), 10);
    // The transitions are predicted in parallel: one thread gives the same bits.
    let all = predict(&pr).unwrap();
    assert_eq!(one_thread.install(|| predict(&pr)).unwrap(), all);
    for (i, v) in preds.iter().enumerate() {
        assert_eq!(v["index"], i);
        assert_eq!(v["line"], i + 2);
        check_prediction_line(v);
        assert!(f(&v["log_density"]).is_finite(), "{v}");
    }
    let mut huge = pr.clone();
    huge.samples = limits::POSTERIOR_DRAWS + 1;
    assert!(matches!(
        predict(&huge),
        Err(ByodError::Usage {
            option: "samples",
            ..
        })
    ));
    // Without a posterior the new ball is an unknown object: named by file, line and field.
    let e = predict(&PredictArgs::new(&model_path, dir.join("test.csv"))).unwrap_err();
    assert_eq!(
        located(&e),
        ("test.csv".into(), Some(2), "objects[0]".into())
    );
    // Training objects need no posterior.
    let known = tmp.join("known.jsonl");
    let head: String = std::fs::read_to_string(dir.join("train.jsonl"))
        .unwrap()
        .lines()
        .take(3)
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&known, head).unwrap();
    let p: Vec<Prediction> = predict(&PredictArgs::new(&model_path, &known)).unwrap();
    assert_eq!(p.len(), 3);
    assert!(
        p.iter()
            .all(|p| p.observed.is_some_and(|(_, lp)| lp.is_finite()))
    );

    // A posterior used with another model is refused.
    let other = tmp.join("other.json");
    let mut t2 = train.clone();
    t2.out = other.clone();
    t2.seed = Some(1);
    t2.steps = Some(2);
    t2.val_frac = 0.0;
    run_train(&t2).unwrap();
    let mut wrong = sg.clone();
    wrong.model = other;
    let e = suggest(&wrong).unwrap_err();
    assert_eq!(
        located(&e),
        ("smc.json".into(), None, "model_fingerprint".into())
    );
}

#[test]
fn stacking_files_round_trip_every_command() {
    let tmp = TempDir::new("stacking");
    let dir = docs().join("stacking");
    let model_path = tmp.join("model.json");
    let mut train = TrainArgs::new(dir.join("spec.json"), dir.join("towers.csv"), &model_path);
    train.steps = Some(20);
    train.latent_samples = 2;
    train.quiet = true;
    let summary = run_train(&train).unwrap();
    assert_eq!(summary["objects"], 16);
    assert_eq!(summary["transitions"]["train"], 342);
    assert_eq!(summary["steps"], 20);
    assert!(summary["best_validation"].is_null());
    let tm = TrainedModel::load(&model_path).unwrap();
    assert_eq!(tm.objects[0], "block-14", "first id of the file first");
    // A binary outcome is not rescaled; the per-object features are.
    assert_eq!(tm.model.normalisation().outcome.scale, vec![1.0]);
    assert!(
        tm.model
            .normalisation()
            .objects
            .scale
            .iter()
            .all(|s| *s != 1.0)
    );

    let post = tmp.join("post.json");
    let mut smc = AdaptArgs::new(
        &model_path,
        dir.join("new_block.jsonl"),
        &post,
        AdaptMethod::Smc,
    );
    smc.particles = Some(128);
    let s = run_adapt(&smc).unwrap();
    assert_eq!(s["object"], "new-block");
    assert_eq!(s["transitions"], 8);

    let mut sg = SuggestArgs::new(&model_path, &post, dir.join("candidates.jsonl"));
    sg.k = 3;
    sg.max_points = Some(32);
    let mut out = Vec::new();
    run_suggest(&sg, &mut out).unwrap();
    let top = lines(&out);
    assert_eq!(top.len(), 3);
    for v in &top {
        // Bernoulli outcomes: both entropies in closed form.
        assert_eq!(v["method"], "exact");
        assert_eq!(f(&v["std_error"]), 0.0);
        assert_eq!(f(&v["lower"]), f(&v["score"]));
        // I(z; y) ≤ H(y) ≤ ln 2 for a binary outcome.
        assert!((0.0..=2f64.ln() + 1e-12).contains(&f(&v["score"])), "{v}");
        assert_eq!(v["line"], v["index"].as_u64().unwrap() + 1);
    }

    let mut pr = PredictArgs::new(&model_path, dir.join("candidates.jsonl"));
    pr.posterior = Some(post.clone());
    pr.max_points = 32;
    let p = predict(&pr).unwrap();
    assert_eq!(p.len(), 30);
    for x in &p {
        assert!((0.0..=1.0).contains(&x.mean));
        assert!(x.observed.is_none(), "candidates have no outcomes");
        assert!(x.quantiles.iter().all(|q| *q == 0.0 || *q == 1.0));
        // For a 0/1 outcome sd² = p(1 − p).
        assert!((x.sd * x.sd - x.mean * (1.0 - x.mean)).abs() < 1e-12);
    }
    // Training towers need no posterior; their log densities are log-probabilities.
    let mut pr = PredictArgs::new(&model_path, dir.join("towers.csv"));
    pr.samples = 4;
    let p = predict(&pr).unwrap();
    assert_eq!(p.len(), 342);
    assert!(
        p.iter()
            .all(|x| x.observed.is_some_and(|(_, lp)| lp <= 0.0))
    );
}

/// Objects `obj-k` with hidden amplitude c_k; y = c · sin(2·angle) + 0.2·spin + N(0, 0.05²).
fn amplitude_data(rows: &mut String, id: &str, c: f64, n: usize, rng: &mut ChaCha8Rng, csv: bool) {
    for _ in 0..n {
        let angle: f64 = rng.random_range(0.0..1.5);
        let spin: f64 = rng.random_range(-1.0..1.0);
        let e: f64 = rng.sample(StandardNormal);
        let y = c * (2.0 * angle).sin() + 0.2 * spin + 0.05 * e;
        if csv {
            writeln!(rows, "{id},{angle},{spin},{y}").unwrap();
        } else {
            writeln!(
                rows,
                "{{\"objects\": [\"{id}\"], \"angle\": {angle}, \"spin\": {spin}, \"outcome\": {y}}}"
            )
            .unwrap();
        }
    }
}

fn rmse_to_truth(preds: &[Prediction], truth: &[f64]) -> f64 {
    (preds
        .iter()
        .zip(truth)
        .map(|(p, t)| (p.mean - t).powi(2))
        .sum::<f64>()
        / truth.len() as f64)
        .sqrt()
}

#[test]
fn generated_data_with_hidden_amplitudes_is_learnt_and_a_new_object_adapted() {
    let tmp = TempDir::new("amplitudes");
    let spec = r#"{
        "latents": {"dim": 1},
        "features": {"transition": ["angle", "spin"]},
        "network": {"kind": "mlp", "hidden": [32], "activation": "tanh", "reinject_latents": true},
        "ensemble": 3,
        "outcome": {"likelihood": "gaussian", "min_scale": 0.02},
        "seed": 3
    }"#;
    std::fs::write(tmp.join("spec.json"), spec).unwrap();
    let amplitudes = [-1.5, -0.9, -0.3, 0.3, 0.9, 1.5];
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut train = String::from("objects,angle,spin,outcome\n");
    for (k, &c) in amplitudes.iter().enumerate() {
        amplitude_data(&mut train, &format!("obj-{k}"), c, 40, &mut rng, true);
    }
    std::fs::write(tmp.join("train.csv"), train).unwrap();
    let mut args = TrainArgs::new(
        tmp.join("spec.json"),
        tmp.join("train.csv"),
        tmp.join("m.json"),
    );
    args.steps = Some(1500);
    args.batch_size = 32;
    args.latent_samples = 4;
    args.lr = 3e-3;
    args.latent_lr = 3e-2;
    args.quiet = true;
    run_train(&args).unwrap();

    // Held-out throws of the training objects, predicted from their q(z): noiseless truth.
    let mut held = String::new();
    let mut truth = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for (k, &c) in amplitudes.iter().enumerate() {
        for _ in 0..10 {
            let angle: f64 = rng.random_range(0.0..1.5);
            let spin: f64 = rng.random_range(-1.0..1.0);
            truth.push(c * (2.0 * angle).sin() + 0.2 * spin);
            writeln!(
                held,
                "{{\"objects\": [\"obj-{k}\"], \"angle\": {angle}, \"spin\": {spin}}}"
            )
            .unwrap();
        }
    }
    std::fs::write(tmp.join("held.jsonl"), held).unwrap();
    let preds = predict(&PredictArgs::new(
        tmp.join("m.json"),
        tmp.join("held.jsonl"),
    ))
    .unwrap();
    let rmse = rmse_to_truth(&preds, &truth);
    // The outcome's spread across objects at a given action is ~0.8 (a model ignoring the
    // objects cannot do better than that); noise s.d. is 0.05. Measured 0.073; 0.15 requires
    // the latents to separate the objects.
    assert!(rmse < 0.15, "held-out RMSE {rmse}");

    // A new object with amplitude 1.2, adapted from 12 throws by VI and by SMC.
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let mut new = String::new();
    amplitude_data(&mut new, "fresh", 1.2, 12, &mut rng, false);
    std::fs::write(tmp.join("new.jsonl"), new).unwrap();
    let mut test = String::new();
    let mut truth = Vec::new();
    for _ in 0..20 {
        let angle: f64 = rng.random_range(0.0..1.5);
        let spin: f64 = rng.random_range(-1.0..1.0);
        truth.push(1.2 * (2.0 * angle).sin() + 0.2 * spin);
        writeln!(
            test,
            "{{\"objects\": [\"fresh\"], \"angle\": {angle}, \"spin\": {spin}}}"
        )
        .unwrap();
    }
    std::fs::write(tmp.join("test.jsonl"), test).unwrap();
    let mut adapted = Vec::new();
    for method in [AdaptMethod::Vi, AdaptMethod::Smc] {
        let post = tmp.join("post.json");
        let mut a = AdaptArgs::new(tmp.join("m.json"), tmp.join("new.jsonl"), &post, method);
        if method == AdaptMethod::Smc {
            a.particles = Some(400);
        }
        run_adapt(&a).unwrap();
        let mut p = PredictArgs::new(tmp.join("m.json"), tmp.join("test.jsonl"));
        p.posterior = Some(post);
        let rmse = rmse_to_truth(&predict(&p).unwrap(), &truth);
        // Amplitude 1.2 lies between the training objects' 0.9 and 1.5; measured 0.055 for
        // both methods, noise s.d. 0.05.
        assert!(rmse < 0.15, "{method:?}: RMSE of the adapted object {rmse}");
        adapted.push(rmse);
    }
    // The same predictions with the prior as the new object's posterior: not adapting is
    // several times worse (measured 0.85 against 0.055), so the posterior file is what carries
    // the new object's amplitude.
    let tm = TrainedModel::load(&tmp.join("m.json")).unwrap();
    let prior = PosteriorFile {
        model_fingerprint: tm.fingerprint(),
        object: "fresh".into(),
        transitions: 0,
        posterior: Posterior::Gaussian(tm.model.prior().clone()),
        summary: Value::Null,
    };
    prior.save(&tmp.join("prior.json")).unwrap();
    let mut p = PredictArgs::new(tmp.join("m.json"), tmp.join("test.jsonl"));
    p.posterior = Some(tmp.join("prior.json"));
    let rmse_prior = rmse_to_truth(&predict(&p).unwrap(), &truth);
    assert!(
        adapted.iter().all(|r| 3.0 * r < rmse_prior),
        "adapted {adapted:?} vs prior {rmse_prior}"
    );
}

#[test]
fn the_clap_commands_parse_and_run() {
    // The subcommands as the `ofm` binary declares them (flattened ByodCommand).
    #[derive(clap::Parser)]
    struct Cli {
        #[command(subcommand)]
        command: ByodCommand,
    }
    use clap::Parser;
    let tmp = TempDir::new("clap");
    let dir = docs().join("throwing");
    let model = tmp.join("m.json");
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let argv = [
        "ofm".to_owned(),
        "train".into(),
        "--spec".into(),
        s(&dir.join("spec.json")),
        "--data".into(),
        s(&dir.join("train.jsonl")),
        "--out".into(),
        s(&model),
        "--steps".into(),
        "3".into(),
        "--latent-samples".into(),
        "1".into(),
        "--quiet".into(),
    ];
    let cli = Cli::try_parse_from(&argv).unwrap();
    let mut out = Vec::new();
    run_command(&cli.command, &mut out).unwrap();
    let summary = lines(&out);
    assert_eq!(summary.len(), 1);
    assert_eq!(summary[0]["steps"], 3);
    let cli = Cli::try_parse_from([
        "ofm".to_owned(),
        "predict".into(),
        "--model".into(),
        s(&model),
        "--data".into(),
        s(&dir.join("train.jsonl")),
        "--samples".into(),
        "2".into(),
    ])
    .unwrap();
    let mut out = Vec::new();
    run_command(&cli.command, &mut out).unwrap();
    assert_eq!(lines(&out).len(), 200);
    assert!(
        Cli::try_parse_from([
            "ofm", "adapt", "--model", "m", "--data", "d", "--out", "o", "--method", "mcmc"
        ])
        .is_err()
    );
}

#[test]
fn the_ofm_binary_trains_and_predicts() {
    let tmp = TempDir::new("binary");
    let dir = docs().join("throwing");
    let model = tmp.join("m.json");
    let bin = env!("CARGO_BIN_EXE_ofm");
    let help = std::process::Command::new(bin)
        .arg("--help")
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&help.stdout)
            .lines()
            .any(|l| l.trim_start().starts_with("train ")),
        "the ofm binary has no `train` command: flatten ofm::byod::ByodCommand into its \
         subcommands (src/main.rs)"
    );
    let run = std::process::Command::new(bin)
        .args([
            "train",
            "--quiet",
            "--steps",
            "3",
            "--latent-samples",
            "1",
            "--spec",
        ])
        .arg(dir.join("spec.json"))
        .arg("--data")
        .arg(dir.join("train.jsonl"))
        .arg("--out")
        .arg(&model)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let summary = lines(&run.stdout);
    assert_eq!(summary.len(), 1);
    assert_eq!(summary[0]["steps"], 3);
    let run = std::process::Command::new(bin)
        .args(["predict", "--samples", "2", "--model"])
        .arg(&model)
        .arg("--data")
        .arg(dir.join("train.jsonl"))
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert_eq!(lines(&run.stdout).len(), 200);
    // A broken data file: a non-zero exit and a message naming file, line and field.
    let bad = tmp.join("bad.jsonl");
    std::fs::write(
        &bad,
        "{\"objects\": [\"ball-0\"], \"angle\": 1, \"spin\": \"x\"}\n",
    )
    .unwrap();
    let run = std::process::Command::new(bin)
        .args(["predict", "--model"])
        .arg(&model)
        .arg("--data")
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("bad.jsonl:1: field \"spin\""), "{err}");
}

#[test]
fn inconsistent_model_and_posterior_files_are_errors_naming_the_field() {
    let tmp = TempDir::new("inconsistent");
    let dir = docs().join("throwing");
    let model_path = tmp.join("model.json");
    let mut train = TrainArgs::new(dir.join("spec.json"), dir.join("train.jsonl"), &model_path);
    train.steps = Some(2);
    train.latent_samples = 1;
    train.quiet = true;
    run_train(&train).unwrap();
    let text = std::fs::read_to_string(&model_path).unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let edited = |edit: &dyn Fn(&mut Value)| {
        let mut d = doc.clone();
        edit(&mut d);
        TrainedModel::from_bytes(d.to_string().as_bytes(), Path::new("model.json")).unwrap_err()
    };
    // The spec edited after training: the weights no longer fit it.
    let e = edited(&|d| d["spec"]["network"]["hidden"][0] = 12.into());
    assert_eq!(located(&e).2, "model.ensemble.net", "{e}");
    // Another likelihood in the spec than in the model.
    let e = edited(&|d| d["spec"]["outcome"]["min_scale"] = 0.2.into());
    assert_eq!(located(&e).2, "model.outcome", "{e}");
    // Weights of the wrong length inside the model.
    let e = edited(&|d| {
        d["model"]["model"]["ensemble"]["members"][0]
            .as_array_mut()
            .unwrap()
            .pop();
    });
    assert_eq!(located(&e).2, "model", "{e}");
    // An id table that does not match the posteriors.
    let e = edited(&|d| d["objects"].as_array_mut().unwrap().push("ball-8".into()));
    assert_eq!(located(&e).2, "objects", "{e}");
    let e = edited(&|d| d["objects"][7] = "ball-6".into());
    assert_eq!(located(&e).2, "objects[7]", "{e}");
    // An unknown field.
    let e = edited(&|d| d["comment"] = "hello".into());
    assert_eq!(located(&e).2, "comment", "{e}");
    // Truncated: a syntax error with a position, not a panic.
    let e = TrainedModel::from_bytes(&text.as_bytes()[..text.len() / 2], Path::new("model.json"))
        .unwrap_err();
    assert!(matches!(e, ByodError::Syntax { .. }), "{e}");
    // A posterior file given as the model.
    let post = tmp.join("post.json");
    let mut a = AdaptArgs::new(
        &model_path,
        dir.join("new_ball.jsonl"),
        &post,
        AdaptMethod::Vi,
    );
    a.steps = Some(2);
    a.anneal_steps = Some(0);
    run_adapt(&a).unwrap();
    let e = TrainedModel::load(&post).unwrap_err();
    assert_eq!(located(&e), ("post.json".into(), None, "format".into()));
    // A posterior whose dimension was edited.
    let ptext = std::fs::read_to_string(&post).unwrap();
    let edited = ptext.replacen("\"latent_dim\":2", "\"latent_dim\":3", 1);
    assert!(
        edited != ptext,
        "the posterior file names its latent dimension"
    );
    let e = PosteriorFile::from_bytes(edited.as_bytes(), Path::new("post.json")).unwrap_err();
    assert_eq!(located(&e).2, "posterior.mean", "{e}");
    // Adapting on a file in which a transition does not involve the new object.
    let mixed = tmp.join("mixed.jsonl");
    std::fs::write(
        &mixed,
        "{\"objects\": [\"red\"], \"angle\": 1, \"spin\": 0, \"outcome\": 1}\n\
         {\"objects\": [\"ball-1\"], \"angle\": 1, \"spin\": 0, \"outcome\": 1}\n",
    )
    .unwrap();
    let e = run_adapt(&AdaptArgs::new(&model_path, &mixed, &post, AdaptMethod::Vi)).unwrap_err();
    assert_eq!(
        located(&e),
        ("mixed.jsonl".into(), Some(2), "objects".into())
    );
}

#[test]
fn writes_are_atomic_and_failures_leave_no_file() {
    let tmp = TempDir::new("atomic");
    let dir = docs().join("throwing");
    let model_path = tmp.join("model.json");
    let mut train = TrainArgs::new(dir.join("spec.json"), dir.join("train.jsonl"), &model_path);
    train.steps = Some(1);
    train.latent_samples = 1;
    train.quiet = true;
    run_train(&train).unwrap();
    let before = std::fs::read(&model_path).unwrap();
    // Overwriting goes through a temporary file in the same directory, renamed over the
    // target: afterwards only the model is there.
    train.seed = Some(5);
    run_train(&train).unwrap();
    let names: Vec<String> = std::fs::read_dir(&tmp.0)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["model.json".to_owned()]);
    assert_ne!(std::fs::read(&model_path).unwrap(), before);
    // A failing run (bad data) never touches the existing model.
    let bad = tmp.join("bad.csv");
    std::fs::write(&bad, "objects,angle,spin,outcome\nball-0,1,2,inf\n").unwrap();
    let after = std::fs::read(&model_path).unwrap();
    let mut t = train.clone();
    t.data = bad;
    let e = run_train(&t).unwrap_err();
    assert_eq!(located(&e), ("bad.csv".into(), Some(2), "outcome".into()));
    assert_eq!(std::fs::read(&model_path).unwrap(), after);
    // An unwritable destination is an I/O error naming it, and nothing is left behind.
    let mut t = train.clone();
    t.out = tmp.join("missing-dir/model.json");
    let e = run_train(&t).unwrap_err();
    assert!(
        matches!(&e, ByodError::Io { path, .. } if path.ends_with("missing-dir/model.json")),
        "{e}"
    );
    assert!(!tmp.join("missing-dir").exists());
}

/// The tutorial's code blocks: every `ofm` command parses; the files it reads exist or were
/// written by an earlier command; its JSON and data examples parse, and its specifications
/// are the example files.
#[test]
fn the_tutorial_is_consistent_with_the_code_and_the_files() {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(subcommand)]
        command: ByodCommand,
    }
    use clap::Parser;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("docs/byod.md")).unwrap();
    let mut blocks: Vec<(String, String)> = Vec::new();
    let mut current: Option<(String, String)> = None;
    for line in text.lines() {
        match (&mut current, line.strip_prefix("```")) {
            (None, Some(lang)) => current = Some((lang.to_owned(), String::new())),
            (Some(_), Some("")) => blocks.push(current.take().unwrap()),
            (Some((_, body)), _) => {
                body.push_str(line);
                body.push('\n');
            }
            (None, None) => {}
        }
    }
    assert!(current.is_none(), "unterminated code block");
    let mut written: Vec<PathBuf> = Vec::new();
    let mut commands = 0;
    for (lang, body) in &blocks {
        match lang.as_str() {
            "sh" => {
                let joined = body.replace("\\\n", " ");
                for cmd in joined.lines().filter(|l| l.starts_with("ofm ")) {
                    commands += 1;
                    let parsed = Cli::try_parse_from(cmd.split_whitespace())
                        .unwrap_or_else(|e| panic!("{cmd}: {e}"))
                        .command;
                    let (inputs, out): (Vec<&PathBuf>, Option<&PathBuf>) = match &parsed {
                        ByodCommand::Train(a) => (vec![&a.spec, &a.data], Some(&a.out)),
                        ByodCommand::Adapt(a) => (vec![&a.model, &a.data], Some(&a.out)),
                        ByodCommand::Suggest(a) => {
                            (vec![&a.model, &a.posterior, &a.candidates], None)
                        }
                        ByodCommand::Predict(a) => (
                            [&a.model, &a.data]
                                .into_iter()
                                .chain(&a.posterior)
                                .collect(),
                            None,
                        ),
                    };
                    for p in inputs {
                        assert!(
                            root.join(p).exists() || written.contains(p),
                            "{cmd}: {} neither exists nor is written by an earlier command",
                            p.display()
                        );
                    }
                    written.extend(out.cloned());
                }
            }
            "json" => {
                let spec = ofm::byod::Spec::from_bytes(body.as_bytes(), Path::new("docs/byod.md"))
                    .unwrap_or_else(|e| panic!("{e}\n{body}"));
                let files = ["throwing", "stacking"]
                    .map(|d| ofm::byod::Spec::load(docs().join(d).join("spec.json")).unwrap());
                assert!(
                    files.contains(&spec),
                    "a spec in the tutorial is not an example file"
                );
            }
            "jsonl" | "csv" => {
                let format = if lang == "csv" {
                    ofm::byod::DataFormat::Csv
                } else {
                    ofm::byod::DataFormat::JsonLines
                };
                let parses = ["throwing", "stacking"].iter().any(|d| {
                    let spec = ofm::byod::Spec::load(docs().join(d).join("spec.json")).unwrap();
                    let schema = ofm::byod::Schema::of(&spec, Path::new("s")).unwrap();
                    ofm::byod::Dataset::parse(
                        body.as_bytes(),
                        Path::new("docs/byod.md"),
                        format,
                        &schema,
                        ofm::byod::OutcomeRule::Required,
                    )
                    .is_ok_and(|d| !d.rows.is_empty())
                });
                assert!(parses, "example does not parse:\n{body}");
            }
            _ => {}
        }
    }
    assert_eq!(commands, 8, "the tutorial's commands");
}

/// A graph network's pass grows with the square of a transition's objects: a transition too
/// large for one sample's pass is a data error at its line, and a minibatch too large for one
/// member's pass is a usage error naming the option to lower — before anything is allocated.
#[test]
fn graph_transitions_too_large_for_a_pass_are_refused_up_front() {
    let tmp = TempDir::new("graph-limits");
    let mut spec: Value =
        serde_json::from_str(&std::fs::read_to_string(docs().join("stacking/spec.json")).unwrap())
            .unwrap();
    spec["features"]["objects"] = serde_json::json!({"min": 2});
    spec["network"]["relation"] = "all_pairs".into();
    let spec_path = tmp.join("spec.json");
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    let tower = |n: usize, outcome: u8| {
        let objects: Vec<Value> = (0..n)
            .map(|i| {
                serde_json::json!({"id": format!("b{i}"), "dx": 0.1, "dy": 0.1, "dz": 0.1,
                    "x": 0.0, "y": 0.0, "z": 0.05 + 0.1 * i as f64})
            })
            .collect();
        format!(
            "{}\n",
            serde_json::json!({"objects": objects, "outcome": outcome})
        )
    };
    let data = tmp.join("towers.jsonl");
    let mut args = TrainArgs::new(&spec_path, &data, tmp.join("model.json"));
    args.quiet = true;
    args.steps = Some(1);

    // 300 objects: 89 700 messages of a 64-wide three-layer MLP, over 2²⁴ values per sample.
    std::fs::write(&data, tower(3, 1) + &tower(300, 0)).unwrap();
    let e = run_train(&args).unwrap_err();
    assert_eq!(
        located(&e),
        ("towers.jsonl".into(), Some(2), "objects".into())
    );
    assert!(e.to_string().contains("300 objects"), "{e}");

    // 150 objects fit one sample, but not 2 transitions × 10 latent samples in one pass.
    std::fs::write(&data, tower(3, 1) + &tower(150, 0)).unwrap();
    let e = run_train(&args).unwrap_err();
    assert!(
        matches!(
            e,
            ByodError::Usage {
                option: "latent-samples",
                ..
            }
        ),
        "{e}"
    );
}
