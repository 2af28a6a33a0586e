//! The runner against toy engines: exact resume, early stopping, rejected steps, writers.

use std::fs;

use ofm_inference::engine::{
    Checkpoint, ConfigError, CsvWriter, Engine, JsonLinesWriter, MemoryTrace, Observer,
    ObserverError, ProgressBarObserver, RunError, RunReport, Runner, StepError, Telemetry,
    Termination, TraceEvent,
};
use ofm_inference::optim::{Adam, AdamState, Optimizer, first_non_finite};
use ofm_inference::rng::EngineRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Adam on f(x) = ½|x − c|² with gradient noise from the state's RNG. Each coordinate plays
/// an ensemble "member"; on the listed attempt numbers member 1's gradient is NaN.
struct NoisyQuadratic {
    target: Vec<f64>,
    noise: f64,
    adam: Adam,
    poison_attempts: Vec<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct QState {
    x: Vec<f64>,
    opt: AdamState,
    rng: EngineRng,
    attempts: u64,
    grad: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq)]
struct QRecord {
    loss: f64,
    grad_norm: f64,
}

impl Telemetry for QRecord {
    fn fields(&self) -> Vec<(&'static str, f64)> {
        vec![("loss", self.loss), ("grad_norm", self.grad_norm)]
    }
}

impl NoisyQuadratic {
    fn new(poison_attempts: Vec<u64>) -> Self {
        Self {
            target: vec![1.0, -2.0, 0.5],
            noise: 0.3,
            adam: Adam::with_lr(0.05).unwrap(),
            poison_attempts,
        }
    }

    fn init(&self, seed: u64) -> QState {
        QState {
            x: vec![0.0; 3],
            opt: self.adam.init_state(3),
            rng: EngineRng::stream(seed, 0),
            attempts: 0,
            grad: vec![0.0; 3],
        }
    }

    fn loss(&self, x: &[f64]) -> f64 {
        0.5 * x
            .iter()
            .zip(&self.target)
            .map(|(a, c)| (a - c) * (a - c))
            .sum::<f64>()
    }
}

impl Engine for NoisyQuadratic {
    type State = QState;
    type Record = QRecord;

    fn step(&self, s: &mut QState) -> Result<QRecord, StepError> {
        s.attempts += 1;
        // Noise is drawn before any check so a rejected attempt still advances the RNG.
        for i in 0..3 {
            let z: f64 = StandardNormal.sample(&mut s.rng);
            s.grad[i] = s.x[i] - self.target[i] + self.noise * z;
        }
        if self.poison_attempts.contains(&s.attempts) {
            s.grad[1] = f64::NAN;
        }
        if let Some((i, value)) = first_non_finite(&s.grad) {
            return Err(StepError::non_finite(format!("member {i}"), value));
        }
        let grad_norm = s.grad.iter().map(|g| g * g).sum::<f64>().sqrt();
        self.adam.step(&mut s.opt, &mut s.x, &s.grad);
        Ok(QRecord {
            loss: self.loss(&s.x),
            grad_norm,
        })
    }

    fn validate(&self, s: &QState) -> Option<f64> {
        Some(self.loss(&s.x))
    }
}

/// Steps through a fixed sequence of validation metrics; the state is just the step count.
struct Schedule {
    metrics: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Count(u64);

#[derive(Debug, Clone)]
struct Unit;

impl Telemetry for Unit {
    fn fields(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}

impl Engine for Schedule {
    type State = Count;
    type Record = Unit;

    fn step(&self, s: &mut Count) -> Result<Unit, StepError> {
        s.0 += 1;
        Ok(Unit)
    }

    fn validate(&self, s: &Count) -> Option<f64> {
        let i = usize::try_from(s.0).ok()?.checked_sub(1)?;
        self.metrics.get(i).copied()
    }

    fn is_done(&self, s: &Count) -> bool {
        s.0 >= 1000
    }
}

/// Fails at a given step, simulating a crash of the process mid-run.
struct CrashAt(u64);

impl<R> Observer<R> for CrashAt {
    fn on_step(&mut self, step: u64, _: &R) -> Result<(), ObserverError> {
        if step == self.0 {
            Err(ObserverError::Other {
                observer: "crash",
                message: format!("simulated crash at step {step}"),
            })
        } else {
            Ok(())
        }
    }
}

fn assert_same_run(a: &RunReport<QState, QRecord>, b: &RunReport<QState, QRecord>) {
    assert_eq!(
        a.state, b.state,
        "engine state (x, Adam moments, RNG) must match exactly"
    );
    assert_eq!(a.termination, b.termination);
    assert_eq!(a.steps, b.steps);
    assert_eq!(a.attempts, b.attempts);
    assert_eq!(a.best, b.best);
    assert_eq!(a.restored_best, b.restored_best);
    assert_eq!(a.rejections.len(), b.rejections.len());
    for (x, y) in a.rejections.iter().zip(&b.rejections) {
        assert_eq!((x.step, x.attempt, x.what()), (y.step, y.attempt, y.what()));
    }
}

/// Poison attempts on both sides of the interruption points used below.
const POISON: [u64; 3] = [4, 13, 25];

fn runner(engine: &NoisyQuadratic, max_steps: u64) -> Runner<&NoisyQuadratic> {
    Runner::new(engine)
        .max_steps(max_steps)
        .validate_every(3)
        .early_stopping(1000, 0.0)
}

#[test]
fn resume_from_final_checkpoint_matches_uninterrupted_run() {
    let engine = NoisyQuadratic::new(POISON.to_vec());
    let whole = runner(&engine, 40).run(engine.init(11)).unwrap();
    assert_eq!(whole.rejected(), 3);

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.json");
    // Stops at 17, not a multiple of 5: the final checkpoint is the one at step 17.
    let first = runner(&engine, 17)
        .checkpoint(&path, 5)
        .run(engine.init(11))
        .unwrap();
    assert_eq!(first.steps, 17);
    let saved: Checkpoint<QState> = Checkpoint::load(&path).unwrap();
    assert_eq!(saved.step, 17);
    let resumed = runner(&engine, 40).resume(&path).unwrap();
    assert_same_run(&whole, &resumed);
    // The returned state is the best-validated one; also compare the last states.
    let last_whole = runner(&engine, 40)
        .restore_best(false)
        .run(engine.init(11))
        .unwrap();
    let last_resumed = runner(&engine, 40)
        .restore_best(false)
        .resume(&path)
        .unwrap();
    assert_same_run(&last_whole, &last_resumed);
    assert_ne!(
        last_whole.state, whole.state,
        "best and last state should differ here"
    );
}

#[test]
fn resume_after_crash_from_periodic_checkpoint_matches_uninterrupted_run() {
    let engine = NoisyQuadratic::new(POISON.to_vec());
    let whole = runner(&engine, 40).run(engine.init(5)).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.json");
    let crashed = runner(&engine, 40)
        .checkpoint(&path, 5)
        .observer(Box::new(CrashAt(23)))
        .run(engine.init(5));
    assert!(
        matches!(crashed, Err(RunError::Observer { step: 23, .. })),
        "{crashed:?}"
    );
    let saved: Checkpoint<QState> = Checkpoint::load(&path).unwrap();
    assert_eq!(saved.step, 20, "last periodic checkpoint before the crash");
    let resumed = runner(&engine, 40).resume(&path).unwrap();
    assert_same_run(&whole, &resumed);
}

#[test]
fn early_stopping_restores_the_best_state() {
    // patience 3, min_delta 0.1: best 2.5 at step 4; 2.6, 2.45 (not better by > 0.1) and
    // 2.7 are three bad validations, so the run stops after step 7.
    let engine = Schedule {
        metrics: vec![5.0, 4.0, 3.0, 2.5, 2.6, 2.45, 2.7, 0.0, 0.0],
    };
    let trace = MemoryTrace::new();
    let report = Runner::new(&engine)
        .early_stopping(3, 0.1)
        .observer(Box::new(trace.clone()))
        .run(Count(0))
        .unwrap();
    assert_eq!(
        report.termination,
        Termination::EarlyStopped { best_step: 4 }
    );
    assert_eq!(report.steps, 7);
    assert_eq!(report.state, Count(4), "best state restored");
    assert!(report.restored_best);
    let best = report.best.unwrap();
    assert_eq!((best.step, best.metric), (4, 2.5));
    let improved: Vec<bool> = trace.validations().iter().map(|v| v.improved).collect();
    assert_eq!(improved, [true, true, true, true, false, false, false]);

    let last = Runner::new(&engine)
        .early_stopping(3, 0.1)
        .restore_best(false)
        .run(Count(0))
        .unwrap();
    assert_eq!(last.state, Count(7));
    assert!(!last.restored_best);

    // Validating every 2nd step sees 4.0, 2.5, 2.45, 0.0: with min_delta 0 every one improves.
    let sparse = Runner::new(&engine)
        .max_steps(8)
        .validate_every(2)
        .early_stopping(1, 0.0)
        .run(Count(0))
        .unwrap();
    assert_eq!(sparse.termination, Termination::MaxSteps);
    assert_eq!(sparse.state, Count(8));
}

#[test]
fn non_finite_metrics_never_count_as_best() {
    let engine = Schedule {
        metrics: vec![f64::NAN, 3.0, f64::INFINITY, f64::NAN, 2.0],
    };
    let report = Runner::new(&engine)
        .max_steps(5)
        .early_stopping(3, 0.0)
        .run(Count(0))
        .unwrap();
    assert_eq!(report.termination, Termination::MaxSteps);
    let best = report.best.unwrap();
    assert_eq!((best.step, best.metric), (5, 2.0));
    assert_eq!(report.state, Count(5));
}

#[test]
fn resuming_an_early_stopped_run_stops_again_without_stepping() {
    let engine = Schedule {
        metrics: vec![3.0, 2.0, 2.5, 2.5],
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("es.json");
    let first = Runner::new(&engine)
        .early_stopping(2, 0.0)
        .checkpoint(&path, 100)
        .run(Count(0))
        .unwrap();
    assert_eq!(
        first.termination,
        Termination::EarlyStopped { best_step: 2 }
    );
    let again = Runner::new(&engine)
        .early_stopping(2, 0.0)
        .resume(&path)
        .unwrap();
    assert_eq!(again.termination, first.termination);
    assert_eq!((again.steps, again.state), (4, Count(2)));
}

#[test]
fn non_finite_step_is_rejected_reported_and_never_applied() {
    let engine = NoisyQuadratic::new(vec![3, 4, 9]);

    // The engine contract itself: a poisoned attempt leaves parameters and optimiser state
    // untouched but advances the RNG.
    let mut s = engine.init(1);
    engine.step(&mut s).unwrap();
    engine.step(&mut s).unwrap();
    let before = s.clone();
    let err = engine.step(&mut s).unwrap_err();
    assert!(
        matches!(&err, StepError::NonFinite { what, value } if what == "member 1" && value.is_nan()),
        "{err:?}"
    );
    assert_eq!(s.x, before.x);
    assert_eq!(s.opt, before.opt);
    assert!(s.rng.word_pos() > before.rng.word_pos());

    let trace = MemoryTrace::new();
    let report = Runner::new(&engine)
        .max_steps(10)
        .max_rejections(2)
        .observer(Box::new(trace.clone()))
        .run(engine.init(1))
        .unwrap();
    assert_eq!(report.termination, Termination::MaxSteps);
    assert_eq!((report.steps, report.attempts), (10, 13));
    // Attempts 1–2 are steps 1–2; attempts 3 and 4 both fail at step 3; attempts 5–8 are
    // steps 3–6; attempt 9 fails at step 7.
    let seen: Vec<(u64, u64, &str)> = report
        .rejections
        .iter()
        .map(|r| (r.step, r.attempt, r.what()))
        .collect();
    assert_eq!(
        seen,
        [(3, 3, "member 1"), (3, 4, "member 1"), (7, 9, "member 1")]
    );
    assert_eq!(report.rejection_counts().get("member 1"), Some(&3));
    assert!(report.state.x.iter().all(|v| v.is_finite()));
    assert_eq!(
        report.state.opt.t, 10,
        "only accepted steps reach the optimiser"
    );
    assert_eq!(trace.rejections().len(), 3);
    let steps: Vec<u64> = trace.column("loss").iter().map(|&(k, _)| k).collect();
    assert_eq!(steps, (1..=10).collect::<Vec<_>>());
}

#[test]
fn too_many_consecutive_rejections_stop_with_an_error() {
    let engine = NoisyQuadratic::new(vec![5, 6, 7]);
    let trace = MemoryTrace::new();
    let result = Runner::new(&engine)
        .max_steps(20)
        .max_rejections(2)
        .observer(Box::new(trace.clone()))
        .run(engine.init(2));
    match result {
        Err(RunError::TooManyRejections {
            step,
            consecutive,
            last: StepError::NonFinite { what, .. },
        }) => {
            assert_eq!((step, consecutive), (5, 3));
            assert_eq!(what, "member 1");
        }
        other => panic!("expected TooManyRejections, got {other:?}"),
    }
    let events = trace.events();
    assert!(
        matches!(events.last(), Some(TraceEvent::End(Err(msg))) if msg.contains("3 consecutive")),
        "{:?}",
        events.last()
    );
    // Three in a row are tolerated with a limit of 3.
    let ok = Runner::new(&engine)
        .max_steps(20)
        .max_rejections(3)
        .run(engine.init(2))
        .unwrap();
    assert_eq!((ok.steps, ok.rejected()), (20, 3));
}

#[test]
fn fatal_step_error_ends_the_run() {
    struct Fails;
    impl Engine for Fails {
        type State = Count;
        type Record = Unit;
        fn step(&self, s: &mut Count) -> Result<Unit, StepError> {
            s.0 += 1;
            if s.0 == 3 {
                Err(StepError::Fatal {
                    reason: "data exhausted".into(),
                })
            } else {
                Ok(Unit)
            }
        }
    }
    let err = Runner::new(Fails)
        .max_rejections(100)
        .run(Count(0))
        .unwrap_err();
    assert!(
        matches!(&err, RunError::Fatal { step: 3, reason } if reason == "data exhausted"),
        "{err:?}"
    );
}

#[test]
fn engine_done_terminates() {
    let engine = Schedule { metrics: vec![] };
    let report = Runner::new(&engine)
        .max_steps(5000)
        .run(Count(990))
        .unwrap();
    assert_eq!(report.termination, Termination::EngineDone);
    assert_eq!((report.state, report.steps), (Count(1000), 10));
}

#[test]
fn invalid_settings_are_reported_before_any_step() {
    let engine = Schedule { metrics: vec![] };
    let cases: [(Runner<&Schedule>, ConfigError); 4] = [
        (
            Runner::new(&engine).early_stopping(0, 0.0),
            ConfigError::Patience { patience: 0 },
        ),
        (
            Runner::new(&engine).early_stopping(2, -1.0),
            ConfigError::MinDelta { min_delta: -1.0 },
        ),
        (
            Runner::new(&engine)
                .early_stopping(2, 0.0)
                .validate_every(0),
            ConfigError::NoValidation,
        ),
        (
            Runner::new(&engine).checkpoint("unused.json", 0),
            ConfigError::CheckpointEvery { every: 0 },
        ),
    ];
    for (runner, expected) in cases {
        match runner.run(Count(0)) {
            Err(RunError::Config(e)) => assert_eq!(e, expected),
            other => panic!("expected {expected:?}, got {other:?}"),
        }
    }
}

#[test]
fn csv_and_json_lines_writers_produce_parseable_output() {
    let engine = NoisyQuadratic::new(vec![3, 8]);
    let dir = tempfile::tempdir().unwrap();
    let csv_path = dir.path().join("trace.csv");
    let jsonl_path = dir.path().join("trace.jsonl");
    let trace = MemoryTrace::new();
    let report = Runner::new(&engine)
        .max_steps(12)
        .validate_every(4)
        .observer(Box::new(CsvWriter::create(&csv_path).unwrap()))
        .observer(Box::new(JsonLinesWriter::create(&jsonl_path).unwrap()))
        .observer(Box::new(trace.clone()))
        .observer(Box::new(ProgressBarObserver::with_draw_target(
            indicatif::ProgressDrawTarget::hidden(),
        )))
        .keep_trace(true)
        .run(engine.init(3))
        .unwrap();
    assert_eq!(report.trace.len(), 12);

    let csv = fs::read_to_string(&csv_path).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("step,loss,grad_norm"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|c| c.parse::<f64>().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 12);
    for (k, (row, rec)) in rows.iter().zip(&report.trace).enumerate() {
        // Shortest round-trip formatting parses back to the identical double.
        assert_eq!(row, &vec![(k + 1) as f64, rec.loss, rec.grad_norm]);
    }

    let events: Vec<Value> = fs::read_to_string(&jsonl_path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let kinds: Vec<&str> = events
        .iter()
        .map(|e| e["event"].as_str().unwrap())
        .collect();
    assert_eq!(kinds.first(), Some(&"start"));
    assert_eq!(kinds.last(), Some(&"end"));
    assert_eq!(kinds.iter().filter(|k| **k == "step").count(), 12);
    assert_eq!(kinds.iter().filter(|k| **k == "validation").count(), 3);
    let rejections: Vec<&Value> = events
        .iter()
        .filter(|e| e["event"] == "rejection")
        .collect();
    assert_eq!(rejections.len(), 2);
    assert_eq!(rejections[0]["what"], "member 1");
    assert_eq!(rejections[0]["error"]["NonFinite"]["value"], "NaN");
    let steps: Vec<&Value> = events.iter().filter(|e| e["event"] == "step").collect();
    assert_eq!(steps[4]["step"], 5);
    assert_eq!(
        steps[4]["fields"]["loss"].as_f64(),
        Some(report.trace[4].loss)
    );
    assert_eq!(events.last().unwrap()["termination"], "MaxSteps");
    assert_eq!(events.last().unwrap()["rejected"], 2);
    let vals: Vec<f64> = trace.validations().iter().map(|v| v.metric).collect();
    let logged: Vec<f64> = events
        .iter()
        .filter(|e| e["event"] == "validation")
        .map(|e| e["metric"].as_f64().unwrap())
        .collect();
    assert_eq!(vals, logged);
}

#[test]
fn csv_writer_rejects_changing_columns() {
    struct Shifty;
    #[derive(Debug, Clone)]
    struct Rec(u64);
    impl Telemetry for Rec {
        fn fields(&self) -> Vec<(&'static str, f64)> {
            if self.0 < 2 {
                vec![("a", 1.0)]
            } else {
                vec![("b", 1.0)]
            }
        }
    }
    impl Engine for Shifty {
        type State = Count;
        type Record = Rec;
        fn step(&self, s: &mut Count) -> Result<Rec, StepError> {
            s.0 += 1;
            Ok(Rec(s.0))
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let err = Runner::new(Shifty)
        .max_steps(5)
        .observer(Box::new(
            CsvWriter::create(dir.path().join("x.csv")).unwrap(),
        ))
        .run(Count(0))
        .unwrap_err();
    assert!(
        matches!(
            &err,
            RunError::Observer { step: 2, source: ObserverError::FieldsChanged { expected, found, .. } }
                if expected == &["a"] && found == &["b"]
        ),
        "{err:?}"
    );
}

/// Records, at every step, which worker of the current rayon pool runs the loop (`None` off the
/// pool).
struct WorkerIndex(std::sync::Arc<std::sync::Mutex<Vec<Option<usize>>>>);

impl<R> Observer<R> for WorkerIndex {
    fn on_step(&mut self, _step: u64, _record: &R) -> Result<(), ObserverError> {
        self.0.lock().unwrap().push(rayon::current_thread_index());
        Ok(())
    }
}

#[test]
fn the_loop_runs_on_a_worker_of_the_current_pool() {
    let engine = NoisyQuadratic::new(Vec::new());
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    // Called from a thread outside any pool: the loop moves to a worker of the global pool.
    assert_eq!(rayon::current_thread_index(), None);
    let off_pool = Runner::new(&engine)
        .max_steps(4)
        .observer(Box::new(WorkerIndex(seen.clone())))
        .run(engine.init(3))
        .unwrap();
    let indices = std::mem::take(&mut *seen.lock().unwrap());
    assert_eq!(indices.len(), 4);
    assert!(indices.iter().all(Option::is_some), "{indices:?}");
    // Called from inside a pool: the loop stays in that pool, and the result is the same.
    let in_pool = pool.install(|| {
        Runner::new(&engine)
            .max_steps(4)
            .observer(Box::new(WorkerIndex(seen.clone())))
            .run(engine.init(3))
            .unwrap()
    });
    let indices = seen.lock().unwrap().clone();
    assert!(
        indices.iter().all(|i| i.is_some_and(|i| i < 2)),
        "{indices:?}"
    );
    assert_eq!(off_pool.state, in_pool.state);
}
