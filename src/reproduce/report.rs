//! Figures, tables and the claims summary of `ofm reproduce`.
//!
//! [`write_outputs`] turns a [`Results`] into the files a reader checks the paper against:
//!
//! * `runs.json` — the whole [`Results`], pretty-printed;
//! * `runs.csv` — one row per (figure, strategy, run, step);
//! * `<stem>.svg` and `<stem>.csv` per figure — the median and interquartile band of each
//!   strategy after 0, 1, …, budget acquisitions, as in the paper's Figures 2 and 3;
//! * `summary.md` — the configuration, tables of the quartiles at a few steps, and whether each
//!   of the paper's claims held in this run, with the numbers that decide it.
//!
//! Numbers are written either with a fixed number of decimals or with Rust's shortest
//! round-trip `Display`, and nothing depends on hash order, so the same [`Results`] always
//! gives byte-identical files.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde::Serialize;

use super::results::{Figure, Results, RunResult, Strategy};

/// Width of every figure, in SVG pixels.
pub const FIGURE_WIDTH: u32 = 800;
/// Height of every figure, in SVG pixels.
pub const FIGURE_HEIGHT: u32 = 500;
/// Steps (numbers of acquisitions) tabulated in `summary.md`, where the results reach them.
pub const TABLE_STEPS: [usize; 6] = [0, 1, 2, 5, 10, 20];
/// Regret at or above which a (run, step) entry counts as a fall when the results carry no fall
/// records (older results). A fallen tower has regret exactly 1 and the margin absorbs rounding
/// in `(R* − achieved) / R*`, but the converse fails: a plan that stands flush with the base
/// also has regret ≈ 1, so runs now record their falls ([`RunResult::falls`]).
pub const FALLEN_REGRET: f64 = 0.999;

/// Why [`write_outputs`] could not write its files.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The output directory could not be created.
    #[error("cannot create the output directory {path}: {source}")]
    CreateDir {
        /// The directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The results (or a name in them) could not be serialised.
    #[error("cannot serialise the results to JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// A run records a different metric from the one its figure plots.
    #[error(
        "run {run} of {figure:?} / {strategy:?} records metric {found:?}, \
         but {figure:?} plots {expected:?}"
    )]
    MetricMismatch {
        /// The run's figure.
        figure: Figure,
        /// The run's strategy.
        strategy: Strategy,
        /// The run index.
        run: usize,
        /// The metric the run records.
        found: String,
        /// The metric the figure plots.
        expected: &'static str,
    },
    /// No run of a figure has a single finite metric value, so there is nothing to plot.
    #[error("no run of {figure:?} has a finite metric value to plot ({runs} runs)")]
    EmptyFigure {
        /// The figure.
        figure: Figure,
        /// How many runs it has.
        runs: usize,
    },
    /// The plotting library failed while drawing a figure.
    #[error("cannot draw {figure:?}: {message}")]
    Plot {
        /// The figure.
        figure: Figure,
        /// The plotting library's message.
        message: String,
    },
}

/// The 25 % quantile, the median and the 75 % quantile of `values`, NaN entries ignored.
///
/// Definition (linear interpolation between order statistics, "type 7" of Hyndman & Fan, the
/// default of R and NumPy): with the `n` non-NaN values sorted as `x₀ ≤ … ≤ xₙ₋₁`, the
/// `p`-quantile is `x_⌊h⌋ + (h − ⌊h⌋)(x_⌊h⌋₊₁ − x_⌊h⌋)` with `h = p (n − 1)`. Infinite values
/// are kept and sort to the ends. If no value is left after dropping NaNs, all three are NaN.
///
/// ```
/// use ofm::reproduce::report::quantiles;
/// assert_eq!(quantiles(&[4.0, 1.0, f64::NAN, 3.0, 2.0]), (1.75, 2.5, 3.25));
/// ```
pub fn quantiles(values: &[f64]) -> (f64, f64, f64) {
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| !v.is_nan()).collect();
    if sorted.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    sorted.sort_by(f64::total_cmp);
    (
        interpolate(&sorted, 0.25),
        interpolate(&sorted, 0.5),
        interpolate(&sorted, 0.75),
    )
}

/// The `p`-quantile of non-empty sorted data by linear interpolation.
fn interpolate(sorted: &[f64], p: f64) -> f64 {
    let h = p * (sorted.len() - 1) as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let frac = h - lo as f64;
    let (a, b) = (sorted[lo], sorted[hi]);
    // Returning `a` outright keeps equal infinite neighbours infinite (∞ − ∞ would be NaN).
    if frac == 0.0 || a == b {
        a
    } else {
        a + frac * (b - a)
    }
}

/// Writes `runs.json`, `runs.csv`, `<stem>.svg` and `<stem>.csv` for every figure present, and
/// `summary.md` into `out` (created if missing), each atomically. Returns the paths written, in
/// that order (figures in [`Figure`] order).
///
/// The results are validated before anything is written: every run must record its figure's
/// metric ([`Figure::metric`]) and every figure present must have at least one finite value.
pub fn write_outputs(results: &Results, out: &Path) -> Result<Vec<PathBuf>, ReportError> {
    let groups = group_runs(results);
    let mut figures: Vec<(Figure, Vec<Curve>)> = Vec::new();
    for (&figure, by_strategy) in &groups {
        for runs in by_strategy.values() {
            for run in runs {
                if run.metric != figure.metric() {
                    return Err(ReportError::MetricMismatch {
                        figure,
                        strategy: run.strategy,
                        run: run.run,
                        found: run.metric.clone(),
                        expected: figure.metric(),
                    });
                }
            }
        }
        let curves: Vec<Curve> = by_strategy
            .iter()
            .map(|(&strategy, runs)| Curve::from_runs(strategy, runs))
            .collect();
        if y_extent(&curves).is_none() {
            return Err(ReportError::EmptyFigure {
                figure,
                runs: by_strategy.values().map(Vec::len).sum(),
            });
        }
        figures.push((figure, curves));
    }

    // Render everything before touching the disk, so a failure leaves no partial set of files.
    let mut files: Vec<(PathBuf, Vec<u8>)> = Vec::new();
    let mut json = serde_json::to_string_pretty(results)?;
    json.push('\n');
    files.push((out.join("runs.json"), json.into_bytes()));
    files.push((out.join("runs.csv"), runs_csv(&groups)?.into_bytes()));
    for (figure, curves) in &figures {
        let svg = render_svg(*figure, curves)?;
        files.push((out.join(format!("{}.svg", figure.stem())), svg.into_bytes()));
        let csv = quartiles_csv(curves)?;
        files.push((out.join(format!("{}.csv", figure.stem())), csv.into_bytes()));
    }
    let summary = summary_markdown(results, &groups, &figures)?;
    files.push((out.join("summary.md"), summary.into_bytes()));

    std::fs::create_dir_all(out).map_err(|source| ReportError::CreateDir {
        path: out.to_owned(),
        source,
    })?;
    let mut written = Vec::with_capacity(files.len());
    for (path, bytes) in files {
        ofm_dsl::io::write_atomic(&path, &bytes).map_err(|source| ReportError::Write {
            path: path.clone(),
            source,
        })?;
        written.push(path);
    }
    Ok(written)
}

/// Runs grouped by figure and strategy, each group sorted by run index (stable, so duplicates
/// keep their input order).
type Groups<'a> = BTreeMap<Figure, BTreeMap<Strategy, Vec<&'a RunResult>>>;

fn group_runs(results: &Results) -> Groups<'_> {
    let mut groups: Groups<'_> = BTreeMap::new();
    for run in &results.runs {
        groups
            .entry(run.figure)
            .or_default()
            .entry(run.strategy)
            .or_default()
            .push(run);
    }
    for by_strategy in groups.values_mut() {
        for runs in by_strategy.values_mut() {
            runs.sort_by_key(|r| r.run);
        }
    }
    groups
}

/// The quartiles of one strategy's metric across runs at one step.
#[derive(Clone, Copy, Debug, PartialEq)]
struct StepQuartiles {
    step: usize,
    /// Runs with a non-NaN value at this step.
    n: usize,
    q25: f64,
    median: f64,
    q75: f64,
}

impl StepQuartiles {
    fn is_finite(&self) -> bool {
        self.q25.is_finite() && self.median.is_finite() && self.q75.is_finite()
    }
}

/// One strategy's per-step quartiles within one figure.
#[derive(Clone, Debug, PartialEq)]
struct Curve {
    strategy: Strategy,
    runs: usize,
    /// Steps 0..=last step any run reached.
    steps: Vec<StepQuartiles>,
}

impl Curve {
    fn from_runs(strategy: Strategy, runs: &[&RunResult]) -> Curve {
        let len = runs.iter().map(|r| r.values.len()).max().unwrap_or(0);
        let steps = (0..len)
            .map(|step| {
                let values: Vec<f64> = runs
                    .iter()
                    .filter_map(|r| r.values.get(step))
                    .copied()
                    .collect();
                let (q25, median, q75) = quantiles(&values);
                StepQuartiles {
                    step,
                    n: values.iter().filter(|v| !v.is_nan()).count(),
                    q25,
                    median,
                    q75,
                }
            })
            .collect();
        Curve {
            strategy,
            runs: runs.len(),
            steps,
        }
    }

    fn at(&self, step: usize) -> Option<&StepQuartiles> {
        self.steps.get(step)
    }

    /// The finite median at `step`, if there is one.
    fn median(&self, step: usize) -> Option<f64> {
        self.at(step).map(|q| q.median).filter(|m| m.is_finite())
    }

    /// Maximal runs of consecutive steps whose quartiles are all finite: each is drawn as one
    /// unbroken line and band, so a step without data shows as a gap rather than a wrong value.
    fn finite_segments(&self) -> Vec<&[StepQuartiles]> {
        self.steps
            .split(|q| !q.is_finite())
            .filter(|s| !s.is_empty())
            .collect()
    }
}

/// Smallest first quartile and largest third quartile over all finite steps, if any.
fn y_extent(curves: &[Curve]) -> Option<(f64, f64)> {
    curves
        .iter()
        .flat_map(|c| c.steps.iter())
        .filter(|q| q.is_finite())
        .fold(None, |acc, q| match acc {
            None => Some((q.q25, q.q75)),
            Some((lo, hi)) => Some((lo.min(q.q25), hi.max(q.q75))),
        })
}

/// The name serde gives a figure or strategy (e.g. `fig2_stacking`, `information_gain`), so the
/// CSVs use the same spelling as `runs.json`.
fn serde_name<T: Serialize>(value: T) -> Result<String, ReportError> {
    match serde_json::to_value(value)? {
        serde_json::Value::String(s) => Ok(s),
        other => Ok(other.to_string()),
    }
}

/// A CSV field, quoted when it contains a separator, a quote or a line break (RFC 4180).
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

fn runs_csv(groups: &Groups<'_>) -> Result<String, ReportError> {
    let mut csv = String::from("figure,strategy,run,seed,step,metric,value\n");
    for (&figure, by_strategy) in groups {
        let figure_name = serde_name(figure)?;
        for (&strategy, runs) in by_strategy {
            let strategy_name = serde_name(strategy)?;
            for run in runs {
                let metric = csv_field(&run.metric);
                for (step, value) in run.values.iter().enumerate() {
                    let _ = writeln!(
                        csv,
                        "{figure_name},{strategy_name},{},{},{step},{metric},{value}",
                        run.run, run.seed
                    );
                }
            }
        }
    }
    Ok(csv)
}

fn quartiles_csv(curves: &[Curve]) -> Result<String, ReportError> {
    let mut csv = String::from("strategy,step,n,q25,median,q75\n");
    for curve in curves {
        let name = serde_name(curve.strategy)?;
        for q in &curve.steps {
            let _ = writeln!(
                csv,
                "{name},{},{},{},{},{}",
                q.step, q.n, q.q25, q.median, q.q75
            );
        }
    }
    Ok(csv)
}

/// The metric's name in prose.
fn metric_name(figure: Figure) -> &'static str {
    match figure {
        Figure::Fig2Throwing => "RMSE",
        Figure::Fig2Stacking | Figure::Fig3 => "regret",
    }
}

/// The y-axis label, with units.
fn axis_label(figure: Figure) -> &'static str {
    match figure {
        Figure::Fig2Throwing => "RMSE (m)",
        Figure::Fig2Stacking | Figure::Fig3 => "Regret",
    }
}

/// Fixed colours (matplotlib's tab10, as in the paper's plots), so a strategy keeps its colour
/// across figures.
fn strategy_color(strategy: Strategy) -> RGBColor {
    match strategy {
        Strategy::InformationGain => RGBColor(31, 119, 180),
        Strategy::Random => RGBColor(255, 127, 14),
        Strategy::NoLatentBaseline => RGBColor(44, 160, 44),
        Strategy::SingleNetwork => RGBColor(214, 39, 40),
    }
}

/// Opacity of the interquartile bands: light enough that overlapping bands and the median
/// lines beneath stay visible.
const BAND_OPACITY: f64 = 0.2;

fn render_svg(figure: Figure, curves: &[Curve]) -> Result<String, ReportError> {
    let plot_err = |e: &dyn std::fmt::Display| ReportError::Plot {
        figure,
        message: e.to_string(),
    };
    let (lo, hi) = y_extent(curves).ok_or(ReportError::EmptyFigure {
        figure,
        runs: curves.iter().map(|c| c.runs).sum(),
    })?;
    // Metrics here are non-negative, so anchor the axis at 0 as the paper does; pad the top so
    // the highest band does not touch the frame.
    let y_lo = lo.min(0.0);
    let span = if hi > y_lo { hi - y_lo } else { 1.0 };
    let y_hi = y_lo + 1.05 * span;
    let y_lo = if y_lo < 0.0 { y_lo - 0.05 * span } else { y_lo };
    let y_decimals = (-(span / 10.0).log10().floor()).clamp(0.0, 6.0) as usize;
    // `+ 0.0` turns −0 into +0, so a tick at zero never prints as "-0.0".
    let y_format = move |y: &f64| format!("{:.*}", y_decimals, *y + 0.0);

    let budget = curves
        .iter()
        .map(|c| c.steps.len())
        .max()
        .unwrap_or(1)
        .saturating_sub(1);
    let x_max = budget.max(1);

    let mut svg = String::new();
    {
        let root =
            SVGBackend::with_string(&mut svg, (FIGURE_WIDTH, FIGURE_HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot_err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(figure.title(), ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(0usize..x_max, y_lo..y_hi)
            .map_err(|e| plot_err(&e))?;
        chart
            .configure_mesh()
            .x_desc("Number of acquisitions")
            .y_desc(axis_label(figure))
            .x_labels((x_max + 1).min(11))
            .y_labels(8)
            .y_label_formatter(&y_format)
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(200, 200, 200))
            .axis_desc_style(("sans-serif", 18))
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| plot_err(&e))?;

        // Bands first, then all lines, so no band dims another strategy's median.
        for curve in curves {
            let band = strategy_color(curve.strategy).mix(BAND_OPACITY).filled();
            for segment in curve.finite_segments() {
                let mut outline: Vec<(usize, f64)> =
                    segment.iter().map(|q| (q.step, q.q75)).collect();
                outline.extend(segment.iter().rev().map(|q| (q.step, q.q25)));
                chart
                    .draw_series(std::iter::once(Polygon::new(outline, band)))
                    .map_err(|e| plot_err(&e))?;
            }
        }
        for curve in curves {
            let color = strategy_color(curve.strategy);
            for segment in curve.finite_segments() {
                // A line through one point draws nothing: mark an isolated step (e.g. budget 0)
                // with a dot at the median and a bar over the interquartile range.
                if let [q] = segment {
                    chart
                        .draw_series([PathElement::new(
                            vec![(q.step, q.q25), (q.step, q.q75)],
                            color.mix(BAND_OPACITY * 2.0).stroke_width(8),
                        )])
                        .map_err(|e| plot_err(&e))?;
                    chart
                        .draw_series([Circle::new((q.step, q.median), 4, color.filled())])
                        .map_err(|e| plot_err(&e))?;
                    continue;
                }
                chart
                    .draw_series(LineSeries::new(
                        segment.iter().map(|q| (q.step, q.median)),
                        color.stroke_width(2),
                    ))
                    .map_err(|e| plot_err(&e))?;
            }
            // The legend entry rides on an empty series, so a strategy whose medians are all
            // missing is still listed.
            chart
                .draw_series(std::iter::empty::<PathElement<(usize, f64)>>())
                .map_err(|e| plot_err(&e))?
                .label(curve.strategy.label())
                .legend(move |(x, y)| {
                    EmptyElement::at((x, y))
                        + Rectangle::new([(0, -6), (22, 6)], color.mix(BAND_OPACITY).filled())
                        + PathElement::new(vec![(0, 0), (22, 0)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(legend_position(curves, x_max, y_lo, y_hi))
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(120, 120, 120))
            .label_font(("sans-serif", 15))
            .draw()
            .map_err(|e| plot_err(&e))?;
        root.present().map_err(|e| plot_err(&e))?;
    }
    Ok(svg)
}

/// Where the legend covers the least data. The paper's plots put it top right, but there a
/// curve stuck at regret 1 (a single network whose towers fall) would be hidden, so each
/// candidate corner is scored by how much of the bands falls inside the box the legend would
/// occupy (estimated as a fraction of the plotting area), and the first least-covered candidate
/// in preference order wins.
fn legend_position(curves: &[Curve], x_max: usize, y_lo: f64, y_hi: f64) -> SeriesLabelPosition {
    // Fractions of the plotting area a legend of `curves.len()` entries takes (15 px labels in
    // an ~700 × 390 px area, the longest label ~25 characters).
    let width = 0.38;
    let height = (0.05 + 0.06 * curves.len() as f64).min(0.5);
    let candidates = [
        (SeriesLabelPosition::UpperRight, 1.0, 1.0),
        (SeriesLabelPosition::MiddleRight, 1.0, 0.5),
        (SeriesLabelPosition::LowerRight, 1.0, 0.0),
        (SeriesLabelPosition::UpperLeft, 0.0, 1.0),
        (SeriesLabelPosition::MiddleLeft, 0.0, 0.5),
        (SeriesLabelPosition::LowerLeft, 0.0, 0.0),
    ];
    // Sample the bands densely in x so that short budgets, whose lines cross the box between
    // integer steps, are scored too.
    const SAMPLES: usize = 200;
    let x_span = x_max as f64;
    let y_span = y_hi - y_lo;
    let mut best = (SeriesLabelPosition::UpperRight, usize::MAX);
    for (position, x_anchor, y_anchor) in candidates {
        let x0 = x_anchor * (1.0 - width);
        let y0 = y_anchor * (1.0 - height);
        let (box_x, box_y) = (x0..=x0 + width, y0..=y0 + height);
        let mut covered = 0;
        for curve in curves {
            for segment in curve.finite_segments() {
                for i in 0..=SAMPLES {
                    let x = x_span * i as f64 / SAMPLES as f64;
                    if !box_x.contains(&(x / x_span)) {
                        continue;
                    }
                    let Some((q25, q75)) = band_at(segment, x) else {
                        continue;
                    };
                    let (lo, hi) = ((q25 - y_lo) / y_span, (q75 - y_lo) / y_span);
                    if lo <= *box_y.end() && hi >= *box_y.start() {
                        covered += 1;
                    }
                }
            }
        }
        if covered < best.1 {
            best = (position, covered);
        }
    }
    best.0
}

/// The band (q25, q75) at fractional step `x`, linearly interpolated as drawn, if `x` lies
/// within the segment.
fn band_at(segment: &[StepQuartiles], x: f64) -> Option<(f64, f64)> {
    let first = segment.first()?.step as f64;
    let last = segment.last()?.step as f64;
    if x < first || x > last {
        return None;
    }
    let i = ((x - first).floor() as usize).min(segment.len() - 1);
    let a = &segment[i];
    let Some(b) = segment.get(i + 1) else {
        return Some((a.q25, a.q75));
    };
    let t = x - a.step as f64;
    Some((a.q25 + t * (b.q25 - a.q25), a.q75 + t * (b.q75 - a.q75)))
}

/// A number with three decimals; NaN and infinities spelled out.
fn fmt3(x: f64) -> String {
    if x.is_finite() {
        format!("{:.3}", x + 0.0)
    } else {
        format!("{x}")
    }
}

/// Whether a claim held, and why.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Verdict {
    Held,
    DidNotHold,
    NotEvaluated,
}

impl Verdict {
    fn from_bool(held: bool) -> Verdict {
        if held {
            Verdict::Held
        } else {
            Verdict::DidNotHold
        }
    }

    fn text(self) -> &'static str {
        match self {
            Verdict::Held => "**held**",
            Verdict::DidNotHold => "**did not hold**",
            Verdict::NotEvaluated => "not evaluated (no data)",
        }
    }
}

/// One of the paper's claims as evaluated on these results.
#[derive(Clone, Debug, PartialEq)]
struct Claim {
    statement: &'static str,
    verdict: Verdict,
    /// The numbers that decide it (empty when not evaluated).
    evidence: String,
}

impl Claim {
    fn not_evaluated(statement: &'static str) -> Claim {
        Claim {
            statement,
            verdict: Verdict::NotEvaluated,
            evidence: String::new(),
        }
    }

    fn line(&self) -> String {
        if self.evidence.is_empty() {
            format!("- {} — {}.", self.statement, self.verdict.text())
        } else {
            format!(
                "- {} — {}: {}.",
                self.statement,
                self.verdict.text(),
                self.evidence
            )
        }
    }
}

/// "steps 1–5", "step 3" or "steps 1, 2, 4" for the steps actually averaged.
fn describe_steps(steps: &[usize]) -> String {
    match steps {
        [] => "no steps".to_owned(),
        [one] => format!("step {one}"),
        [first, .., last] if last - first + 1 == steps.len() => format!("steps {first}–{last}"),
        _ => {
            let list: Vec<String> = steps.iter().map(usize::to_string).collect();
            format!("steps {}", list.join(", "))
        }
    }
}

/// The mean over `range` of each curve's median, over the steps in `range` where every curve
/// has a finite median (so the curves are compared on the same steps). `None` if there is no
/// such step.
fn mean_medians(curves: &[&Curve], range: RangeInclusive<usize>) -> Option<(Vec<f64>, Vec<usize>)> {
    let steps: Vec<usize> = range
        .filter(|&s| curves.iter().all(|c| c.median(s).is_some()))
        .collect();
    if steps.is_empty() {
        return None;
    }
    let means = curves
        .iter()
        .map(|c| steps.iter().filter_map(|&s| c.median(s)).sum::<f64>() / steps.len() as f64)
        .collect();
    Some((means, steps))
}

fn curve_of(
    figures: &[(Figure, Vec<Curve>)],
    figure: Figure,
    strategy: Strategy,
) -> Option<&Curve> {
    figures
        .iter()
        .find(|(f, _)| *f == figure)
        .and_then(|(_, curves)| curves.iter().find(|c| c.strategy == strategy))
}

const CLAIM_STACKING_IG: &str =
    "Stacking (Figure 2): information gain beats random within 5 acquisitions";
const CLAIM_STACKING_BASELINE: &str =
    "Stacking (Figure 2): the no-latent baseline adapts more slowly than information gain";
const CLAIM_THROWING_BASELINE: &str =
    "Throwing (Figure 2): the no-latent baseline adapts more slowly than information gain";
const CLAIM_THROWING_RANDOM: &str =
    "Throwing (Figure 2): active (information gain) ≈ random, both good";
const CLAIM_FIG3: &str =
    "Stacking (Figure 3): the single network's tower falls far more often than the ensemble's";

/// Information gain's mean median below random's over steps 1..=5.
fn claim_stacking_ig(figures: &[(Figure, Vec<Curve>)]) -> Claim {
    let fig = Figure::Fig2Stacking;
    let (Some(ig), Some(random)) = (
        curve_of(figures, fig, Strategy::InformationGain),
        curve_of(figures, fig, Strategy::Random),
    ) else {
        return Claim::not_evaluated(CLAIM_STACKING_IG);
    };
    let Some((means, steps)) = mean_medians(&[ig, random], 1..=5) else {
        return Claim::not_evaluated(CLAIM_STACKING_IG);
    };
    Claim {
        statement: CLAIM_STACKING_IG,
        verdict: Verdict::from_bool(means[0] < means[1]),
        evidence: format!(
            "mean over {} of the median regret: information gain {}, random {}",
            describe_steps(&steps),
            fmt3(means[0]),
            fmt3(means[1])
        ),
    }
}

/// The baseline's mean median above information gain's over steps 1..=10.
fn claim_baseline(figures: &[(Figure, Vec<Curve>)], fig: Figure, statement: &'static str) -> Claim {
    let (Some(ig), Some(baseline)) = (
        curve_of(figures, fig, Strategy::InformationGain),
        curve_of(figures, fig, Strategy::NoLatentBaseline),
    ) else {
        return Claim::not_evaluated(statement);
    };
    let Some((means, steps)) = mean_medians(&[ig, baseline], 1..=10) else {
        return Claim::not_evaluated(statement);
    };
    Claim {
        statement,
        verdict: Verdict::from_bool(means[1] > means[0]),
        evidence: format!(
            "mean over {} of the median {}: no-latent baseline {}, information gain {}",
            describe_steps(&steps),
            metric_name(fig),
            fmt3(means[1]),
            fmt3(means[0])
        ),
    }
}

/// Largest allowed ratio between the larger and the smaller of the two throwing curves' means
/// for "active ≈ random" ("within 25 % of each other").
const THROWING_RATIO_TOLERANCE: f64 = 1.25;

/// Both curves' mean medians over steps 5..=20 within 25 % of each other (larger ≤ 1.25 ×
/// smaller) and each below its own step-0 median.
fn claim_throwing_random(figures: &[(Figure, Vec<Curve>)]) -> Claim {
    let fig = Figure::Fig2Throwing;
    let (Some(ig), Some(random)) = (
        curve_of(figures, fig, Strategy::InformationGain),
        curve_of(figures, fig, Strategy::Random),
    ) else {
        return Claim::not_evaluated(CLAIM_THROWING_RANDOM);
    };
    let (Some(ig0), Some(random0), Some((means, steps))) = (
        ig.median(0),
        random.median(0),
        mean_medians(&[ig, random], 5..=20),
    ) else {
        return Claim::not_evaluated(CLAIM_THROWING_RANDOM);
    };
    let (ig_mean, random_mean) = (means[0], means[1]);
    let close = ig_mean.max(random_mean) <= THROWING_RATIO_TOLERANCE * ig_mean.min(random_mean);
    let good = ig_mean < ig0 && random_mean < random0;
    Claim {
        statement: CLAIM_THROWING_RANDOM,
        verdict: Verdict::from_bool(close && good),
        evidence: format!(
            "mean over {} of the median RMSE: information gain {}, random {}, ratio random / \
             information gain {} (within 25 %: {}); step-0 medians: information gain {}, \
             random {} (both improved: {})",
            describe_steps(&steps),
            fmt3(ig_mean),
            fmt3(random_mean),
            fmt3(random_mean / ig_mean),
            if close { "yes" } else { "no" },
            fmt3(ig0),
            fmt3(random0),
            if good { "yes" } else { "no" }
        ),
    }
}

/// Entries (run, step ≥ 1) with regret ≥ [`FALLEN_REGRET`], and non-NaN entries: the fall
/// count for results without fall records.
fn regret_one_counts(runs: &[&RunResult]) -> (usize, usize) {
    runs.iter()
        .flat_map(|r| r.values.iter().skip(1))
        .filter(|v| !v.is_nan())
        .fold((0, 0), |(falls, total), &v| {
            (falls + usize::from(v >= FALLEN_REGRET), total + 1)
        })
}

/// Executed test towers that fell and test towers executed, over all runs at steps ≥ 1; `None`
/// unless every run recorded its falls at every step.
fn recorded_fall_counts(runs: &[&RunResult]) -> Option<(usize, usize)> {
    if runs
        .iter()
        .any(|r| r.executions == 0 || r.falls.len() != r.values.len())
    {
        return None;
    }
    Some(runs.iter().fold((0, 0), |(falls, total), r| {
        let steps = r.falls.len().saturating_sub(1);
        (
            falls + r.falls.iter().skip(1).sum::<usize>(),
            total + steps * r.executions,
        )
    }))
}

/// The single network's fall fraction at least twice the ensemble's and at least 0.05 above it.
///
/// Falls are the executed test towers that fell (recorded by the stacking runs). Results
/// without fall records (written by older versions) fall back to counting (run, step) entries
/// whose mean regret is at least [`FALLEN_REGRET`] — a proxy that also counts cautious plans
/// that stood flush with the base (regret 1 without a fall), so with records both are shown.
fn claim_fig3(groups: &Groups<'_>) -> Claim {
    let Some(by_strategy) = groups.get(&Figure::Fig3) else {
        return Claim::not_evaluated(CLAIM_FIG3);
    };
    let (Some(ensemble), Some(single)) = (
        by_strategy.get(&Strategy::InformationGain),
        by_strategy.get(&Strategy::SingleNetwork),
    ) else {
        return Claim::not_evaluated(CLAIM_FIG3);
    };
    let proxy = (regret_one_counts(single), regret_one_counts(ensemble));
    let recorded = recorded_fall_counts(single).zip(recorded_fall_counts(ensemble));
    let ((single_falls, single_total), (ensemble_falls, ensemble_total)) =
        recorded.unwrap_or(proxy);
    if single_total == 0 || ensemble_total == 0 {
        return Claim::not_evaluated(CLAIM_FIG3);
    }
    let fs = single_falls as f64 / single_total as f64;
    let fe = ensemble_falls as f64 / ensemble_total as f64;
    let held = fs >= 2.0 * fe && fs - fe >= 0.05;
    let needs = "(needs single ≥ 2 × ensemble and single − ensemble ≥ 0.05)";
    let evidence = if recorded.is_some() {
        let ((ps, pst), (pe, pet)) = proxy;
        format!(
            "fraction of executed test towers (steps ≥ 1) that fell: single network \
             {single_falls}/{single_total} = {}, ensemble {ensemble_falls}/{ensemble_total} = {} \
             {needs}; for comparison, (run, step ≥ 1) entries with mean regret ≥ \
             {FALLEN_REGRET}: single network {ps}/{pst}, ensemble {pe}/{pet}",
            fmt3(fs),
            fmt3(fe)
        )
    } else {
        format!(
            "fraction of (run, step ≥ 1) entries with regret ≥ {FALLEN_REGRET} (no fall \
             records in these results): single network {single_falls}/{single_total} = {}, \
             ensemble {ensemble_falls}/{ensemble_total} = {} {needs}",
            fmt3(fs),
            fmt3(fe)
        )
    };
    Claim {
        statement: CLAIM_FIG3,
        verdict: Verdict::from_bool(held),
        evidence,
    }
}

fn evaluate_claims(groups: &Groups<'_>, figures: &[(Figure, Vec<Curve>)]) -> Vec<Claim> {
    vec![
        claim_stacking_ig(figures),
        claim_baseline(figures, Figure::Fig2Stacking, CLAIM_STACKING_BASELINE),
        claim_baseline(figures, Figure::Fig2Throwing, CLAIM_THROWING_BASELINE),
        claim_throwing_random(figures),
        claim_fig3(groups),
    ]
}

/// A figure's table: one row per strategy, `median [q25, q75]` at each of [`TABLE_STEPS`] the
/// figure reaches.
fn figure_table(curves: &[Curve]) -> String {
    let last = curves.iter().map(|c| c.steps.len()).max().unwrap_or(0);
    let steps: Vec<usize> = TABLE_STEPS.iter().copied().filter(|&s| s < last).collect();
    let mut table = String::from("| strategy | runs |");
    for s in &steps {
        let _ = write!(table, " step {s} |");
    }
    table.push_str("\n|---|---:|");
    for _ in &steps {
        table.push_str("---|");
    }
    table.push('\n');
    for curve in curves {
        let _ = write!(table, "| {} | {} |", curve.strategy.label(), curve.runs);
        for &s in &steps {
            match curve.at(s) {
                Some(q) if q.n > 0 => {
                    let _ = write!(
                        table,
                        " {} [{}, {}] |",
                        fmt3(q.median),
                        fmt3(q.q25),
                        fmt3(q.q75)
                    );
                }
                _ => table.push_str(" — |"),
            }
        }
        table.push('\n');
    }
    table
}

fn summary_markdown(
    results: &Results,
    groups: &Groups<'_>,
    figures: &[(Figure, Vec<Curve>)],
) -> Result<String, ReportError> {
    let mut md = String::from("# `ofm reproduce` — summary\n\n");
    let _ = writeln!(
        md,
        "{} runs. Medians and interquartile ranges are across runs, written \
         `median [q25, q75]` (linear interpolation, NaN values ignored).\n",
        results.runs.len()
    );
    md.push_str("## Configuration\n\n```json\n");
    md.push_str(&serde_json::to_string_pretty(&results.config)?);
    md.push_str("\n```\n");
    for (figure, curves) in figures {
        let _ = writeln!(
            md,
            "\n## {} — {}\n\nMetric: {} after each number of acquisitions. Plot: `{}.svg`; \
             every step: `{}.csv`.\n",
            figure_heading(*figure),
            figure.title(),
            axis_label(*figure),
            figure.stem(),
            figure.stem()
        );
        if *figure == Figure::Fig3 {
            md.push_str(
                "Here \"information gain\" is the full ensemble; both learners acquire by \
                 information gain.\n\n",
            );
        }
        md.push_str(&figure_table(curves));
    }
    md.push_str("\n## Claims\n\n");
    for claim in evaluate_claims(groups, figures) {
        md.push_str(&claim.line());
        md.push('\n');
    }
    Ok(md)
}

fn figure_heading(figure: Figure) -> &'static str {
    match figure {
        Figure::Fig2Stacking => "Figure 2 (left)",
        Figure::Fig2Throwing => "Figure 2 (right)",
        Figure::Fig3 => "Figure 3",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(figure: Figure, strategy: Strategy, run: usize, values: Vec<f64>) -> RunResult {
        let n = values.len().saturating_sub(1);
        RunResult {
            figure,
            strategy,
            run,
            seed: 1000 + run as u64,
            metric: figure.metric().to_owned(),
            values,
            actions: vec![serde_json::json!({"placement": 0.0}); n],
            outcomes: vec![1.0; n],
            falls: Vec::new(),
            executions: 0,
        }
    }

    /// A curve decaying from `start` with time constant `tau`, offset per run so the runs
    /// spread into a band.
    fn decay(start: f64, tau: f64, run: usize, budget: usize) -> Vec<f64> {
        (0..=budget)
            .map(|s| start * (-(s as f64) / tau).exp() + 0.02 * run as f64)
            .collect()
    }

    /// Two figures: stacking (IG fast, random slow, baseline slowest) and Figure 3 (single
    /// network falls in runs 0..4 from step 1 on, the ensemble never).
    fn synthetic() -> Results {
        let mut runs = Vec::new();
        for r in 0..5 {
            runs.push(run(
                Figure::Fig2Stacking,
                Strategy::InformationGain,
                r,
                decay(0.9, 1.5, r, 20),
            ));
            runs.push(run(
                Figure::Fig2Stacking,
                Strategy::Random,
                r,
                decay(0.9, 6.0, r, 20),
            ));
            runs.push(run(
                Figure::Fig2Stacking,
                Strategy::NoLatentBaseline,
                r,
                decay(0.9, 30.0, r, 20),
            ));
            runs.push(run(
                Figure::Fig3,
                Strategy::InformationGain,
                r,
                decay(0.9, 1.5, r, 20),
            ));
            let mut single = decay(0.9, 1.5, r, 20);
            if r < 4 {
                single[1..].iter_mut().for_each(|v| *v = 1.0);
            }
            runs.push(run(Figure::Fig3, Strategy::SingleNetwork, r, single));
        }
        let mut results = Results {
            config: serde_json::json!({"runs": 5, "budget": 20, "seed": 7}),
            runs,
        };
        results.sort();
        results
    }

    /// A fresh empty directory under the system temp dir, unique to this process and test.
    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("ofm-report-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    fn claim_lines(summary: &str) -> Vec<&str> {
        let claims = summary.split("## Claims").nth(1).expect("claims section");
        claims.lines().filter(|l| l.starts_with("- ")).collect()
    }

    fn line_for<'a>(lines: &[&'a str], prefix: &str) -> &'a str {
        lines
            .iter()
            .find(|l| l.starts_with(&format!("- {prefix}")))
            .expect(prefix)
    }

    #[test]
    fn quantiles_of_known_inputs() {
        // Exact: every expected value is a dyadic rational, so no tolerance is needed.
        assert_eq!(quantiles(&[1.0, 2.0, 3.0, 4.0, 5.0]), (2.0, 3.0, 4.0));
        assert_eq!(quantiles(&[4.0, 1.0, 3.0, 2.0]), (1.75, 2.5, 3.25));
        assert_eq!(
            quantiles(&[f64::NAN, 4.0, 1.0, f64::NAN, 3.0, 2.0]),
            (1.75, 2.5, 3.25)
        );
        assert_eq!(quantiles(&[7.0]), (7.0, 7.0, 7.0));
        assert_eq!(quantiles(&[0.0, 1.0]), (0.25, 0.5, 0.75));
        assert_eq!(
            quantiles(&[1.0, 1.0, f64::INFINITY, f64::INFINITY]).2,
            f64::INFINITY
        );
        let (a, b, c) = quantiles(&[]);
        assert!(a.is_nan() && b.is_nan() && c.is_nan());
        let (a, b, c) = quantiles(&[f64::NAN, f64::NAN]);
        assert!(a.is_nan() && b.is_nan() && c.is_nan());
    }

    #[test]
    fn write_outputs_creates_every_file() {
        let dir = temp_dir("files");
        let results = synthetic();
        let written = write_outputs(&results, &dir).unwrap();
        let names: Vec<String> = written
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                "runs.json",
                "runs.csv",
                "figure2_stacking.svg",
                "figure2_stacking.csv",
                "figure3.svg",
                "figure3.csv",
                "summary.md"
            ]
        );
        for p in &written {
            assert!(std::fs::metadata(p).unwrap().len() > 0, "{p:?} is empty");
        }
        // No temporary files are left behind by the atomic writes.
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), written.len());

        let back: Results =
            serde_json::from_str(&std::fs::read_to_string(dir.join("runs.json")).unwrap()).unwrap();
        assert_eq!(back, results);

        // 25 runs × 21 steps, plus the header.
        let runs_csv = std::fs::read_to_string(dir.join("runs.csv")).unwrap();
        assert_eq!(runs_csv.lines().count(), 1 + 25 * 21);
        assert_eq!(
            runs_csv.lines().next().unwrap(),
            "figure,strategy,run,seed,step,metric,value"
        );
        assert!(runs_csv.lines().all(|l| l.split(',').count() == 7));
        assert!(runs_csv.contains("\nfig3,single_network,4,1004,20,regret,"));

        // Three strategies × 21 steps for stacking, two × 21 for Figure 3.
        let stack_csv = std::fs::read_to_string(dir.join("figure2_stacking.csv")).unwrap();
        assert_eq!(stack_csv.lines().count(), 1 + 3 * 21);
        let fig3_csv = std::fs::read_to_string(dir.join("figure3.csv")).unwrap();
        assert_eq!(fig3_csv.lines().count(), 1 + 2 * 21);
        // Runs 0..4 of the single network are 1.0 at step 1, run 4 is lower: median exactly 1.
        assert!(
            fig3_csv.contains("\nsingle_network,1,5,1,1,1\n"),
            "{fig3_csv}"
        );

        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn svg_has_axes_title_legend_and_bands() {
        let dir = temp_dir("svg");
        write_outputs(&synthetic(), &dir).unwrap();
        let svg = std::fs::read_to_string(dir.join("figure2_stacking.svg")).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains(r#"width="800" height="500""#));
        for text in [
            "Number of acquisitions",
            "Regret",
            Figure::Fig2Stacking.title(),
            Strategy::InformationGain.label(),
            Strategy::Random.label(),
            Strategy::NoLatentBaseline.label(),
        ] {
            assert!(svg.contains(text), "missing {text:?}");
        }
        assert!(!svg.contains(Strategy::SingleNetwork.label()));
        // One band per strategy (its data has no gaps) plus at least one polyline each.
        assert_eq!(svg.matches("<polygon").count(), 3);
        assert!(svg.matches("<polyline").count() >= 3);
        assert!(svg.contains(r#"opacity="0.2""#));
        let fig3 = std::fs::read_to_string(dir.join("figure3.svg")).unwrap();
        assert!(fig3.contains(Strategy::SingleNetwork.label()));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn summary_tables_and_claims_on_known_data() {
        let dir = temp_dir("claims");
        write_outputs(&synthetic(), &dir).unwrap();
        let summary = std::fs::read_to_string(dir.join("summary.md")).unwrap();
        assert!(summary.starts_with("# "));
        assert!(summary.contains("```json\n{\n  \"budget\": 20,"));
        assert!(summary.contains(
            "| strategy | runs | step 0 | step 1 | step 2 | step 5 | step 10 | step 20 |"
        ));
        // Five runs at step 0 are 0.90, 0.92, …, 0.98: quartiles 0.92 and 0.96.
        assert!(
            summary.contains("| information gain | 5 | 0.940 [0.920, 0.960] |"),
            "{summary}"
        );

        let lines = claim_lines(&summary);
        assert_eq!(lines.len(), 5);
        // IG's time constant is 4× shorter than random's and 20× shorter than the baseline's.
        assert!(
            line_for(&lines, "Stacking (Figure 2): information gain beats").contains("— **held**:")
        );
        assert!(line_for(&lines, "Stacking (Figure 2): the no-latent").contains("— **held**:"));
        // No throwing data was given.
        for prefix in [
            "Throwing (Figure 2): the no-latent",
            "Throwing (Figure 2): active",
        ] {
            assert!(line_for(&lines, prefix).ends_with("— not evaluated (no data)."));
        }
        // Single: 4 of 5 runs fall at all 20 steps = 0.8; ensemble never = 0.
        let fig3 = line_for(&lines, "Stacking (Figure 3)");
        assert!(
            fig3.contains("— **held**:")
                && fig3.contains("80/100 = 0.800")
                && fig3.contains("0/100 = 0.000"),
            "{fig3}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Throwing only, with random's plateau `random_level` against IG's 0.1 from a start of 1.
    fn throwing(random_level: f64, baseline_level: f64) -> Results {
        let curve = |level: f64| {
            let mut v = vec![level; 21];
            v[0] = 1.0;
            v
        };
        let mut runs = Vec::new();
        for r in 0..3 {
            runs.push(run(
                Figure::Fig2Throwing,
                Strategy::InformationGain,
                r,
                curve(0.1),
            ));
            runs.push(run(
                Figure::Fig2Throwing,
                Strategy::Random,
                r,
                curve(random_level),
            ));
            runs.push(run(
                Figure::Fig2Throwing,
                Strategy::NoLatentBaseline,
                r,
                curve(baseline_level),
            ));
        }
        Results {
            config: serde_json::Value::Null,
            runs,
        }
    }

    fn claims_of(results: &Results) -> Vec<Claim> {
        let groups = group_runs(results);
        let figures: Vec<(Figure, Vec<Curve>)> = groups
            .iter()
            .map(|(&f, by)| (f, by.iter().map(|(&s, r)| Curve::from_runs(s, r)).collect()))
            .collect();
        evaluate_claims(&groups, &figures)
    }

    #[test]
    fn throwing_claims_decided_by_their_thresholds() {
        // Ratio 1.2 is within 25 %; 1.3 is not; a baseline at IG's level is not slower.
        let c = claims_of(&throwing(0.12, 0.5));
        assert_eq!(c[0].verdict, Verdict::NotEvaluated);
        assert_eq!(c[1].verdict, Verdict::NotEvaluated);
        assert_eq!(c[2].verdict, Verdict::Held);
        assert_eq!(c[3].verdict, Verdict::Held, "{}", c[3].evidence);
        assert!(
            c[3].evidence.contains("steps 5–20")
                && c[3]
                    .evidence
                    .contains("ratio random / information gain 1.200")
        );
        assert_eq!(c[4].verdict, Verdict::NotEvaluated);
        let c = claims_of(&throwing(0.13, 0.1));
        assert_eq!(c[2].verdict, Verdict::DidNotHold);
        assert_eq!(c[3].verdict, Verdict::DidNotHold);
        // Random close to IG but no better than at step 0 ⇒ "both good" fails.
        let c = claims_of(&throwing(1.0, 0.5));
        assert_eq!(c[3].verdict, Verdict::DidNotHold);
        assert!(c[3].evidence.contains("both improved: no"));
        // A throwing run with only steps 0..=3 cannot say anything about steps 5..=20.
        let mut short = throwing(0.1, 0.5);
        short.runs.iter_mut().for_each(|r| r.values.truncate(4));
        let c = claims_of(&short);
        assert_eq!(c[2].verdict, Verdict::Held);
        assert!(c[2].evidence.contains("steps 1–3"));
        assert_eq!(c[3].verdict, Verdict::NotEvaluated);
    }

    #[test]
    fn figure3_and_stacking_claims_fail_when_they_should() {
        let mut runs = Vec::new();
        for r in 0..10 {
            // The single network falls in run 0 at every step ≥ 1 (20/200 = 0.1), the ensemble
            // in run 0 at step 1 only (1/200 = 0.005): 0.1 ≥ 2 × 0.005 and 0.095 ≥ 0.05 ⇒ held.
            let mut single = vec![0.2; 21];
            let mut ensemble = vec![0.2; 21];
            if r == 0 {
                single[1..].iter_mut().for_each(|v| *v = 1.0);
                ensemble[1] = 1.0;
            }
            runs.push(run(Figure::Fig3, Strategy::SingleNetwork, r, single));
            runs.push(run(Figure::Fig3, Strategy::InformationGain, r, ensemble));
            // Random better than IG ⇒ "IG beats random" fails.
            runs.push(run(
                Figure::Fig2Stacking,
                Strategy::InformationGain,
                r,
                vec![0.8, 0.5, 0.5, 0.5, 0.5, 0.5],
            ));
            runs.push(run(
                Figure::Fig2Stacking,
                Strategy::Random,
                r,
                vec![0.8, 0.4, 0.4, 0.4, 0.4, 0.4],
            ));
        }
        let results = Results {
            config: serde_json::Value::Null,
            runs,
        };
        let c = claims_of(&results);
        assert_eq!(c[0].verdict, Verdict::DidNotHold, "{}", c[0].evidence);
        assert!(
            c[0].evidence
                .contains("information gain 0.500, random 0.400")
        );
        assert_eq!(c[1].verdict, Verdict::NotEvaluated, "no baseline runs");
        assert_eq!(c[4].verdict, Verdict::Held, "{}", c[4].evidence);

        // The ensemble now falls in 4 % of entries and the single network in 8 %: twice as
        // often, but only 0.04 more ⇒ did not hold.
        let mut results = results;
        for r in results.runs.iter_mut().filter(|r| r.figure == Figure::Fig3) {
            let falls = if r.strategy == Strategy::SingleNetwork {
                16
            } else {
                8
            };
            r.values = vec![0.2; 21];
            if r.run == 0 {
                r.values[1..=falls].iter_mut().for_each(|v| *v = 1.0);
            }
        }
        let c = claims_of(&results);
        assert_eq!(c[4].verdict, Verdict::DidNotHold, "{}", c[4].evidence);
        assert!(
            c[4].evidence.contains("16/200 = 0.080") && c[4].evidence.contains("8/200 = 0.040")
        );
    }

    /// Regression: a cautious plan that stands flush with the base has regret ≈ 1 and was
    /// counted as a fall. With fall records the claim counts the towers that actually fell.
    #[test]
    fn figure3_counts_recorded_falls_not_regret_one() {
        let mut runs = Vec::new();
        for r in 0..10 {
            // Both learners: regret 1 at every step (the ensemble by standing flush, the single
            // network by falling in 3 of its 5 executions in runs 0..5).
            let mut single = run(Figure::Fig3, Strategy::SingleNetwork, r, vec![1.0; 21]);
            single.executions = 5;
            single.falls = vec![if r < 5 { 3 } else { 0 }; 21];
            let mut ensemble = run(Figure::Fig3, Strategy::InformationGain, r, vec![1.0; 21]);
            ensemble.executions = 5;
            ensemble.falls = vec![0; 21];
            ensemble.falls[1] = 1;
            runs.push(single);
            runs.push(ensemble);
        }
        let results = Results {
            config: serde_json::Value::Null,
            runs,
        };
        let c = claims_of(&results);
        // Single 5 runs × 20 steps × 3 = 300 of 1000; ensemble 1 in each run, 10 of 1000 ⇒
        // held.
        assert_eq!(c[4].verdict, Verdict::Held, "{}", c[4].evidence);
        assert!(
            c[4].evidence.contains("300/1000 = 0.300")
                && c[4].evidence.contains("ensemble 10/1000 = 0.010")
                && c[4]
                    .evidence
                    .contains("single network 200/200, ensemble 200/200"),
            "{}",
            c[4].evidence
        );
        // The proxy alone (records dropped from one run) cannot tell them apart ⇒ did not hold.
        let mut proxy_only = results;
        proxy_only.runs[0].falls.clear();
        let c = claims_of(&proxy_only);
        assert_eq!(c[4].verdict, Verdict::DidNotHold, "{}", c[4].evidence);
        assert!(
            c[4].evidence.contains("no fall records"),
            "{}",
            c[4].evidence
        );
    }

    #[test]
    fn same_results_give_identical_bytes() {
        let (a, b) = (temp_dir("same-a"), temp_dir("same-b"));
        let results = synthetic();
        let wa = write_outputs(&results, &a).unwrap();
        let wb = write_outputs(&results, &b).unwrap();
        assert_eq!(wa.len(), wb.len());
        for (pa, pb) in wa.iter().zip(&wb) {
            assert_eq!(
                std::fs::read(pa).unwrap(),
                std::fs::read(pb).unwrap(),
                "{pa:?}"
            );
        }
        std::fs::remove_dir_all(&a).unwrap();
        std::fs::remove_dir_all(&b).unwrap();
    }

    #[test]
    fn invalid_results_are_rejected_before_writing() {
        let dir = temp_dir("invalid");
        let mut wrong_metric = synthetic();
        wrong_metric.runs[3].metric = "rmse".to_owned();
        let err = write_outputs(&wrong_metric, &dir).unwrap_err();
        assert!(
            matches!(err, ReportError::MetricMismatch { ref found, expected: "regret", .. } if found == "rmse"),
            "{err}"
        );

        let empty = Results {
            config: serde_json::Value::Null,
            runs: vec![run(
                Figure::Fig2Throwing,
                Strategy::Random,
                0,
                vec![f64::NAN, f64::NAN],
            )],
        };
        let err = write_outputs(&empty, &dir).unwrap_err();
        assert!(
            matches!(
                err,
                ReportError::EmptyFigure {
                    figure: Figure::Fig2Throwing,
                    runs: 1
                }
            ),
            "{err}"
        );
        assert!(!dir.exists(), "nothing may be written for invalid results");
    }

    #[test]
    fn legend_avoids_the_data() {
        // Decreasing curves leave the top right free, as in the paper's plots.
        let groups_of = |results: &Results| -> Vec<Curve> {
            group_runs(results)[&Figure::Fig3]
                .iter()
                .map(|(&s, r)| Curve::from_runs(s, r))
                .collect()
        };
        let falling = Results {
            config: serde_json::Value::Null,
            runs: (0..3)
                .map(|r| {
                    run(
                        Figure::Fig3,
                        Strategy::InformationGain,
                        r,
                        decay(0.9, 1.5, r, 20),
                    )
                })
                .collect(),
        };
        let curves = groups_of(&falling);
        assert_eq!(
            legend_position(&curves, 20, 0.0, 1.0),
            SeriesLabelPosition::UpperRight
        );
        // A single network stuck at regret 1 occupies the top, the ensemble the bottom right:
        // the middle right is free.
        let mut stuck = synthetic();
        stuck.runs.retain(|r| r.figure == Figure::Fig3);
        let curves = groups_of(&stuck);
        assert_eq!(
            legend_position(&curves, 20, 0.0, 1.05),
            SeriesLabelPosition::MiddleRight
        );
    }

    #[test]
    fn gaps_split_lines_and_bands() {
        // Step 2 has no data: the curve is drawn as two pieces, not bridged.
        let results = Results {
            config: serde_json::Value::Null,
            runs: vec![run(
                Figure::Fig2Throwing,
                Strategy::Random,
                0,
                vec![1.0, 0.5, f64::NAN, 0.3, 0.2],
            )],
        };
        let groups = group_runs(&results);
        let curve = Curve::from_runs(
            Strategy::Random,
            &groups[&Figure::Fig2Throwing][&Strategy::Random],
        );
        let segments: Vec<Vec<usize>> = curve
            .finite_segments()
            .iter()
            .map(|s| s.iter().map(|q| q.step).collect())
            .collect();
        assert_eq!(segments, [vec![0, 1], vec![3, 4]]);
        let svg = render_svg(Figure::Fig2Throwing, std::slice::from_ref(&curve)).unwrap();
        assert_eq!(svg.matches("<polygon").count(), 2);
        assert!(svg.contains("RMSE (m)"));
    }
}
