//! The results of `ofm reproduce`: one record per adaptation/testing run, with the task metric
//! after every acquisition. Shards write these; `--merge` reads them back.

use serde::{Deserialize, Serialize};

/// Which of the paper's figures a run belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Figure {
    /// Figure 2 left: stacking regret, information gain vs random vs no-latent baseline.
    Fig2Stacking,
    /// Figure 2 right: throwing RMSE, the same three strategies.
    Fig2Throwing,
    /// Figure 3: stacking regret, ensemble vs single network (both information gain).
    Fig3,
}

impl Figure {
    /// File stem of the figure's SVG and CSV.
    pub fn stem(self) -> &'static str {
        match self {
            Figure::Fig2Stacking => "figure2_stacking",
            Figure::Fig2Throwing => "figure2_throwing",
            Figure::Fig3 => "figure3",
        }
    }
    /// The metric plotted.
    pub fn metric(self) -> &'static str {
        match self {
            Figure::Fig2Throwing => "rmse",
            _ => "regret",
        }
    }
    /// Title as in the paper.
    pub fn title(self) -> &'static str {
        match self {
            Figure::Fig2Stacking => "Stacking: regret after each acquisition",
            Figure::Fig2Throwing => "Throwing: RMSE after each acquisition",
            Figure::Fig3 => "Stacking: ensemble vs single network",
        }
    }
}

/// The learners and acquisition rules compared.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// Latent model, information-gain acquisition.
    InformationGain,
    /// Latent model, random acquisition.
    Random,
    /// No-latent deep ensemble fine-tuned on the new object's data, acquiring by BALD.
    NoLatentBaseline,
    /// Latent model with a single network (M = 1), information-gain acquisition.
    SingleNetwork,
}

impl Strategy {
    /// Legend label.
    pub fn label(self) -> &'static str {
        match self {
            Strategy::InformationGain => "information gain",
            Strategy::Random => "random",
            Strategy::NoLatentBaseline => "no-latent ensemble (BALD)",
            Strategy::SingleNetwork => "single network (M = 1)",
        }
    }
}

/// One adaptation/testing run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// The figure.
    pub figure: Figure,
    /// The strategy.
    pub strategy: Strategy,
    /// Run index (0-based) within (figure, strategy).
    pub run: usize,
    /// The run's seed (derived from the command's seed, figure, strategy and run).
    pub seed: u64,
    /// Metric name ("regret" or "rmse").
    pub metric: String,
    /// The metric after 0, 1, …, budget acquisitions; NaN where it could not be evaluated
    /// (written as `null`, see [`nan_as_null`]).
    #[serde(with = "nan_as_null")]
    pub values: Vec<f64>,
    /// The experiments chosen, as JSON (one per acquisition).
    pub actions: Vec<serde_json::Value>,
    /// Their outcomes.
    #[serde(with = "nan_as_null")]
    pub outcomes: Vec<f64>,
    /// Stacking: how many of the task's executed test towers fell after 0, 1, …, budget
    /// acquisitions (empty for throwing, and in results written before falls were recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub falls: Vec<usize>,
    /// Stacking: test towers executed per evaluation (the denominator of `falls`; 0 without
    /// fall records).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub executions: usize,
}

/// JSON has no spelling for NaN: a NaN entry is written as `null` and read back as NaN, so that
/// `--merge` accepts what the runs wrote (serde_json writes NaN as `null` but refuses `null` for an
/// `f64`). Infinities, which JSON cannot spell either, are also written as `null`.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(values: &[f64], serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_seq(values.iter().map(|v| v.is_finite().then_some(*v)))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<f64>, D::Error> {
        let entries = Vec::<Option<f64>>::deserialize(deserializer)?;
        Ok(entries.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
    }
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// Everything a reproduction run (or a merge of shards) produced.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Results {
    /// The configuration, as JSON (shards must agree on it to be merged).
    pub config: serde_json::Value,
    /// All runs, sorted by (figure, strategy, run).
    pub runs: Vec<RunResult>,
}

impl Results {
    /// Sorts runs into their canonical order.
    pub fn sort(&mut self) {
        self.runs.sort_by_key(|r| (r.figure, r.strategy, r.run));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_with(values: Vec<f64>) -> RunResult {
        RunResult {
            figure: Figure::Fig2Throwing,
            strategy: Strategy::Random,
            run: 0,
            seed: 7,
            metric: "rmse".to_owned(),
            values,
            actions: vec![],
            outcomes: vec![0.25, f64::NAN],
            falls: vec![],
            executions: 0,
        }
    }

    #[test]
    fn nan_entries_round_trip_through_json() {
        let written = run_with(vec![1.5, f64::NAN, 0.125, f64::INFINITY]);
        let text = serde_json::to_string(&written).unwrap();
        assert!(text.contains(r#""values":[1.5,null,0.125,null]"#), "{text}");
        assert!(text.contains(r#""outcomes":[0.25,null]"#), "{text}");
        let back: RunResult = serde_json::from_str(&text).unwrap();
        assert_eq!(back.values[0], 1.5);
        assert!(back.values[1].is_nan() && back.values[3].is_nan());
        assert_eq!(back.values[2], 0.125);
        assert_eq!(back.outcomes[0], 0.25);
        assert!(back.outcomes[1].is_nan());
        // Finite values keep every bit (serde_json's float_roundtrip).
        let exact = run_with(vec![0.1 + 0.2, 1.0 / 3.0]);
        let back: RunResult =
            serde_json::from_str(&serde_json::to_string(&exact).unwrap()).unwrap();
        assert_eq!(back.values, exact.values);
        // Anything but a number or null is still refused.
        let bad = text.replace("[1.5,null", r#"["1.5",null"#);
        assert!(serde_json::from_str::<RunResult>(&bad).is_err());
    }
}
