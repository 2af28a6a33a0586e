//! Observers: everything that watches a run without influencing it.
//!
//! The runner calls every observer on start, on each accepted step, on each validation, on
//! each rejected attempt and at the end. Provided here: a progress bar on stderr
//! ([`ProgressBarObserver`]), an in-memory event log ([`MemoryTrace`]), and writers of
//! [`Telemetry::fields`] as CSV ([`CsvWriter`]) and JSON lines ([`JsonLinesWriter`]).

use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::{Map, Value, json};
use thiserror::Error;

use super::Telemetry;
use super::nonfinite_f64;
use super::runner::{BestValidation, Rejection, RunError, Termination};

/// Why an observer failed; the run then stops with [`RunError::Observer`].
#[derive(Debug, Error)]
pub enum ObserverError {
    /// Writing the output failed.
    #[error("{observer}: {source}")]
    Io {
        /// Which observer.
        observer: &'static str,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
    /// A record's field names differ from the first record's (tabular output needs fixed
    /// columns).
    #[error("{observer}: telemetry fields changed from {expected:?} to {found:?}")]
    FieldsChanged {
        /// Which observer.
        observer: &'static str,
        /// The columns fixed by the first record.
        expected: Vec<&'static str>,
        /// This record's names.
        found: Vec<&'static str>,
    },
    /// Two fields of one record share a name (or a field is named like a fixed column).
    #[error("{observer}: duplicate telemetry field {name:?}")]
    DuplicateField {
        /// Which observer.
        observer: &'static str,
        /// The repeated name.
        name: &'static str,
    },
    /// Any other failure of a user-defined observer.
    #[error("{observer}: {message}")]
    Other {
        /// Which observer.
        observer: &'static str,
        /// What went wrong.
        message: String,
    },
}

/// Passed to [`Observer::on_start`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunStart {
    /// Accepted steps already taken (non-zero when resuming).
    pub start_step: u64,
    /// The runner's step limit.
    pub max_steps: u64,
    /// Whether this continues a checkpointed run.
    pub resumed: bool,
}

/// Passed to [`Observer::on_validation`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidationEvent {
    /// Accepted-step count at which the metric was measured.
    pub step: u64,
    /// The metric (lower is better; may be non-finite).
    pub metric: f64,
    /// Whether it became the new best.
    pub improved: bool,
    /// The best validation after this one.
    pub best: Option<BestValidation>,
    /// Validations since the best one (the early-stopping patience counter).
    pub bad_validations: u64,
}

/// Passed to [`Observer::on_end`].
#[derive(Debug)]
pub struct RunEnd<'a> {
    /// Accepted steps in total.
    pub steps: u64,
    /// Attempts in total.
    pub attempts: u64,
    /// Rejected attempts in total.
    pub rejected: usize,
    /// How the run ended.
    pub outcome: Result<&'a Termination, &'a RunError>,
}

/// Watches a run. Every method defaults to doing nothing.
pub trait Observer<R> {
    /// Before the first step.
    ///
    /// # Errors
    /// Any failure; the run stops with [`RunError::Observer`].
    fn on_start(&mut self, _start: &RunStart) -> Result<(), ObserverError> {
        Ok(())
    }

    /// After each accepted step; `step` is the 1-based accepted-step count.
    ///
    /// # Errors
    /// Any failure; the run stops with [`RunError::Observer`].
    fn on_step(&mut self, _step: u64, _record: &R) -> Result<(), ObserverError> {
        Ok(())
    }

    /// After each validation.
    ///
    /// # Errors
    /// Any failure; the run stops with [`RunError::Observer`].
    fn on_validation(&mut self, _event: &ValidationEvent) -> Result<(), ObserverError> {
        Ok(())
    }

    /// After each rejected attempt.
    ///
    /// # Errors
    /// Any failure; the run stops with [`RunError::Observer`].
    fn on_rejection(&mut self, _rejection: &Rejection) -> Result<(), ObserverError> {
        Ok(())
    }

    /// Once at the end, whether the run succeeded or failed (also after an observer error).
    ///
    /// # Errors
    /// Any failure; a successful run then returns [`RunError::Observer`].
    fn on_end(&mut self, _end: &RunEnd<'_>) -> Result<(), ObserverError> {
        Ok(())
    }
}

fn check_unique(
    observer: &'static str,
    fields: &[(&'static str, f64)],
    reserved: &[&'static str],
) -> Result<(), ObserverError> {
    for (i, (name, _)) in fields.iter().enumerate() {
        if reserved.contains(name) || fields[..i].iter().any(|(n, _)| n == name) {
            return Err(ObserverError::DuplicateField { observer, name });
        }
    }
    Ok(())
}

fn json_f64(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::String(nonfinite_f64::label(v).to_owned())
    }
}

// ---------------------------------------------------------------------------------------
// Progress bar

/// A progress bar on stderr showing step, ETA, the first few telemetry fields, the last
/// validation metric and the number of rejections. Hidden automatically when stderr is not
/// a terminal.
#[derive(Debug)]
pub struct ProgressBarObserver {
    bar: ProgressBar,
    validation: Option<f64>,
    rejected: u64,
}

impl Default for ProgressBarObserver {
    fn default() -> Self {
        Self::new()
    }
}

impl ProgressBarObserver {
    /// Fields shown in the bar's message; more would not fit a terminal line.
    const SHOWN_FIELDS: usize = 4;

    /// A bar drawing to stderr.
    #[must_use]
    pub fn new() -> Self {
        Self::with_draw_target(ProgressDrawTarget::stderr())
    }

    /// A bar drawing to `target` (e.g. [`ProgressDrawTarget::hidden`] in tests).
    #[must_use]
    pub fn with_draw_target(target: ProgressDrawTarget) -> Self {
        let bar = ProgressBar::with_draw_target(None, target);
        // The template is a constant known to parse; fall back to the default style anyway
        // rather than panic.
        if let Ok(style) = ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        ) {
            bar.set_style(style);
        }
        Self {
            bar,
            validation: None,
            rejected: 0,
        }
    }

    fn message(&self, fields: &[(&'static str, f64)]) -> String {
        use std::fmt::Write as _;
        let mut msg = String::new();
        for (name, v) in fields.iter().take(Self::SHOWN_FIELDS) {
            let _ = write!(msg, "{name}={v:.4e} ");
        }
        if let Some(v) = self.validation {
            let _ = write!(msg, "val={v:.4e} ");
        }
        if self.rejected > 0 {
            let _ = write!(msg, "rejected={}", self.rejected);
        }
        msg
    }
}

impl<R: Telemetry> Observer<R> for ProgressBarObserver {
    fn on_start(&mut self, start: &RunStart) -> Result<(), ObserverError> {
        self.bar.set_length(start.max_steps);
        self.bar.set_position(start.start_step);
        Ok(())
    }

    fn on_step(&mut self, step: u64, record: &R) -> Result<(), ObserverError> {
        self.bar.set_position(step);
        self.bar.set_message(self.message(&record.fields()));
        Ok(())
    }

    fn on_validation(&mut self, event: &ValidationEvent) -> Result<(), ObserverError> {
        self.validation = Some(event.metric);
        Ok(())
    }

    fn on_rejection(&mut self, _rejection: &Rejection) -> Result<(), ObserverError> {
        self.rejected += 1;
        Ok(())
    }

    fn on_end(&mut self, end: &RunEnd<'_>) -> Result<(), ObserverError> {
        match end.outcome {
            Ok(t) => self.bar.finish_with_message(format!("{t:?}")),
            Err(e) => self.bar.abandon_with_message(e.to_string()),
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// In-memory trace

/// One event recorded by [`MemoryTrace`].
#[derive(Debug, Clone, PartialEq)]
pub enum TraceEvent {
    /// The run started.
    Start(RunStart),
    /// An accepted step and its telemetry.
    Step {
        /// 1-based accepted-step count.
        step: u64,
        /// The record's [`Telemetry::fields`].
        fields: Vec<(&'static str, f64)>,
    },
    /// A validation.
    Validation(ValidationEvent),
    /// A rejected attempt.
    Rejection(Rejection),
    /// The run ended: the termination, or the error's message.
    End(Result<Termination, String>),
}

/// Records every event in memory. Clones share one log, so keep a clone to read it after
/// handing the observer to the runner:
///
/// ```
/// # use ofm_inference::engine::MemoryTrace;
/// let trace = MemoryTrace::new();
/// let for_runner = Box::new(trace.clone()); // pass to Runner::observer
/// # drop(for_runner);
/// assert!(trace.events().is_empty());
/// ```
#[derive(Debug, Clone, Default)]
pub struct MemoryTrace {
    events: Arc<Mutex<Vec<TraceEvent>>>,
}

impl MemoryTrace {
    /// An empty log.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, Vec<TraceEvent>> {
        // A panic elsewhere while holding the lock leaves the log intact (pushes are
        // atomic from the log's point of view), so poisoning is ignored.
        self.events.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn push(&self, event: TraceEvent) {
        self.lock().push(event);
    }

    /// A copy of all events so far.
    #[must_use]
    pub fn events(&self) -> Vec<TraceEvent> {
        self.lock().clone()
    }

    /// `(step, value)` of the field `name` over all step events that have it.
    #[must_use]
    pub fn column(&self, name: &str) -> Vec<(u64, f64)> {
        self.lock()
            .iter()
            .filter_map(|e| match e {
                TraceEvent::Step { step, fields } => fields
                    .iter()
                    .find(|(n, _)| *n == name)
                    .map(|&(_, v)| (*step, v)),
                _ => None,
            })
            .collect()
    }

    /// All validation events.
    #[must_use]
    pub fn validations(&self) -> Vec<ValidationEvent> {
        self.lock()
            .iter()
            .filter_map(|e| match e {
                TraceEvent::Validation(v) => Some(*v),
                _ => None,
            })
            .collect()
    }

    /// All rejected attempts.
    #[must_use]
    pub fn rejections(&self) -> Vec<Rejection> {
        self.lock()
            .iter()
            .filter_map(|e| match e {
                TraceEvent::Rejection(r) => Some(r.clone()),
                _ => None,
            })
            .collect()
    }

    /// Forget all events.
    pub fn clear(&self) {
        self.lock().clear();
    }
}

impl<R: Telemetry> Observer<R> for MemoryTrace {
    fn on_start(&mut self, start: &RunStart) -> Result<(), ObserverError> {
        self.push(TraceEvent::Start(*start));
        Ok(())
    }

    fn on_step(&mut self, step: u64, record: &R) -> Result<(), ObserverError> {
        self.push(TraceEvent::Step {
            step,
            fields: record.fields(),
        });
        Ok(())
    }

    fn on_validation(&mut self, event: &ValidationEvent) -> Result<(), ObserverError> {
        self.push(TraceEvent::Validation(*event));
        Ok(())
    }

    fn on_rejection(&mut self, rejection: &Rejection) -> Result<(), ObserverError> {
        self.push(TraceEvent::Rejection(rejection.clone()));
        Ok(())
    }

    fn on_end(&mut self, end: &RunEnd<'_>) -> Result<(), ObserverError> {
        self.push(TraceEvent::End(
            end.outcome.copied().map_err(|e| e.to_string()),
        ));
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// CSV

/// Writes one CSV row per accepted step: `step` then the record's fields, header from the
/// first record. Values use Rust's shortest round-trip formatting (`NaN`, `inf`, `-inf` for
/// non-finite). The output is flushed after every row so it can be followed live.
#[derive(Debug)]
pub struct CsvWriter<W: Write> {
    out: W,
    columns: Option<Vec<&'static str>>,
    write_header: bool,
}

impl CsvWriter<BufWriter<File>> {
    /// Create (or truncate) `path`.
    ///
    /// # Errors
    /// If the file cannot be created.
    pub fn create(path: impl AsRef<Path>) -> io::Result<Self> {
        Ok(Self::new(BufWriter::new(File::create(path)?)))
    }

    /// Append to `path` (created if missing), e.g. when resuming; the header is written only
    /// if the file is empty, and existing columns are not checked.
    ///
    /// # Errors
    /// If the file cannot be opened.
    pub fn append(path: impl AsRef<Path>) -> io::Result<Self> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let empty = file.metadata()?.len() == 0;
        let mut w = Self::new(BufWriter::new(file));
        w.write_header = empty;
        Ok(w)
    }
}

impl<W: Write> CsvWriter<W> {
    const NAME: &'static str = "csv writer";

    /// Write to `out`.
    pub fn new(out: W) -> Self {
        Self {
            out,
            columns: None,
            write_header: true,
        }
    }

    fn io(source: io::Error) -> ObserverError {
        ObserverError::Io {
            observer: Self::NAME,
            source,
        }
    }

    /// RFC 4180 quoting for names containing separators or quotes.
    fn write_name(&mut self, name: &str) -> io::Result<()> {
        if name.contains([',', '"', '\n', '\r']) {
            write!(self.out, "\"{}\"", name.replace('"', "\"\""))
        } else {
            self.out.write_all(name.as_bytes())
        }
    }
}

impl<W: Write, R: Telemetry> Observer<R> for CsvWriter<W> {
    fn on_step(&mut self, step: u64, record: &R) -> Result<(), ObserverError> {
        let fields = record.fields();
        let names: Vec<&'static str> = fields.iter().map(|(n, _)| *n).collect();
        match &self.columns {
            Some(cols) if *cols != names => {
                return Err(ObserverError::FieldsChanged {
                    observer: Self::NAME,
                    expected: cols.clone(),
                    found: names,
                });
            }
            Some(_) => {}
            None => {
                check_unique(Self::NAME, &fields, &["step"])?;
                if self.write_header {
                    self.out.write_all(b"step").map_err(Self::io)?;
                    for name in &names {
                        self.out.write_all(b",").map_err(Self::io)?;
                        self.write_name(name).map_err(Self::io)?;
                    }
                    self.out.write_all(b"\n").map_err(Self::io)?;
                }
                self.columns = Some(names);
            }
        }
        write!(self.out, "{step}").map_err(Self::io)?;
        for (_, v) in &fields {
            write!(self.out, ",{v}").map_err(Self::io)?;
        }
        self.out.write_all(b"\n").map_err(Self::io)?;
        self.out.flush().map_err(Self::io)
    }

    fn on_end(&mut self, _end: &RunEnd<'_>) -> Result<(), ObserverError> {
        self.out.flush().map_err(Self::io)
    }
}

// ---------------------------------------------------------------------------------------
// JSON lines

/// Writes one JSON object per line for every event, tagged by `"event"`:
///
/// - `{"event":"start","step":0,"max_steps":100,"resumed":false}`
/// - `{"event":"step","step":1,"fields":{"loss":0.5}}`
/// - `{"event":"validation","step":1,"metric":0.4,"improved":true,"best_step":1,"best_metric":0.4,"bad_validations":0}`
/// - `{"event":"rejection","step":2,"attempt":2,"what":"member 3","message":"…","error":{…}}`
/// - `{"event":"end","steps":100,"attempts":101,"rejected":1,"termination":"MaxSteps"}`
///   (or `"error":"…"` instead of `"termination"`)
///
/// Non-finite numbers are written as the strings `"NaN"`, `"inf"`, `"-inf"`. Flushed after
/// every line.
#[derive(Debug)]
pub struct JsonLinesWriter<W: Write> {
    out: W,
}

impl JsonLinesWriter<BufWriter<File>> {
    /// Create (or truncate) `path`.
    ///
    /// # Errors
    /// If the file cannot be created.
    pub fn create(path: impl AsRef<Path>) -> io::Result<Self> {
        Ok(Self::new(BufWriter::new(File::create(path)?)))
    }

    /// Append to `path` (created if missing), e.g. when resuming.
    ///
    /// # Errors
    /// If the file cannot be opened.
    pub fn append(path: impl AsRef<Path>) -> io::Result<Self> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        Ok(Self::new(BufWriter::new(file)))
    }
}

impl<W: Write> JsonLinesWriter<W> {
    const NAME: &'static str = "json-lines writer";

    /// Write to `out`.
    pub fn new(out: W) -> Self {
        Self { out }
    }

    fn line(&mut self, value: &Value) -> Result<(), ObserverError> {
        let io = |source| ObserverError::Io {
            observer: Self::NAME,
            source,
        };
        serde_json::to_writer(&mut self.out, value).map_err(|e| io(e.into()))?;
        self.out.write_all(b"\n").map_err(io)?;
        self.out.flush().map_err(io)
    }
}

impl<W: Write, R: Telemetry> Observer<R> for JsonLinesWriter<W> {
    fn on_start(&mut self, start: &RunStart) -> Result<(), ObserverError> {
        self.line(&json!({
            "event": "start",
            "step": start.start_step,
            "max_steps": start.max_steps,
            "resumed": start.resumed,
        }))
    }

    fn on_step(&mut self, step: u64, record: &R) -> Result<(), ObserverError> {
        let fields = record.fields();
        check_unique(Self::NAME, &fields, &[])?;
        let map: Map<String, Value> = fields
            .iter()
            .map(|&(n, v)| (n.to_owned(), json_f64(v)))
            .collect();
        self.line(&json!({ "event": "step", "step": step, "fields": map }))
    }

    fn on_validation(&mut self, event: &ValidationEvent) -> Result<(), ObserverError> {
        self.line(&json!({
            "event": "validation",
            "step": event.step,
            "metric": json_f64(event.metric),
            "improved": event.improved,
            "best_step": event.best.map(|b| b.step),
            "best_metric": event.best.map(|b| json_f64(b.metric)),
            "bad_validations": event.bad_validations,
        }))
    }

    fn on_rejection(&mut self, rejection: &Rejection) -> Result<(), ObserverError> {
        // StepError's own serde writes non-finite values as strings, so this cannot fail.
        let error = serde_json::to_value(&rejection.error).unwrap_or(Value::Null);
        self.line(&json!({
            "event": "rejection",
            "step": rejection.step,
            "attempt": rejection.attempt,
            "what": rejection.what(),
            "message": rejection.error.to_string(),
            "error": error,
        }))
    }

    fn on_end(&mut self, end: &RunEnd<'_>) -> Result<(), ObserverError> {
        let mut v = json!({
            "event": "end",
            "steps": end.steps,
            "attempts": end.attempts,
            "rejected": end.rejected,
        });
        if let Value::Object(map) = &mut v {
            match end.outcome {
                Ok(t) => {
                    let t = serde_json::to_value(t).unwrap_or(Value::Null);
                    map.insert("termination".to_owned(), t);
                }
                Err(e) => {
                    map.insert("error".to_owned(), Value::String(e.to_string()));
                }
            }
        }
        self.line(&v)
    }
}
