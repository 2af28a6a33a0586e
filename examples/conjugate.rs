//! VI and SMC against the exact posterior of a conjugate linear-Gaussian model declared
//! through the DSL.
//!
//! ```text
//! cargo run --release --example conjugate -- --data FILE.json
//! ```
//! FILE is `{"sigma": s, "actions": [[a_11, …, a_1d], …], "outcomes": [y_1, …]}`; without
//! `--data` the example generates 20 observations in 2 dimensions. Prints one JSON object with
//! the marginal posterior means and variances of z from VI, SMC and the closed form.

#[path = "../tests/common/conjugate.rs"]
mod conjugate;

use clap::Parser;
use ofm::inference::adapt::{SmcSettings, ViSettings, adapt_smc, adapt_vi, particles_of};
use ofm::inference::exact::LinearGaussian;
use serde_json::json;

#[derive(Parser)]
#[command(about = "VI and SMC vs the exact posterior of y = a·z + ε")]
struct Args {
    /// JSON file {"sigma", "actions", "outcomes"}; generated if absent.
    #[arg(long)]
    data: Option<std::path::PathBuf>,
    /// Seed for generated data and the engines.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn load(path: &std::path::Path) -> Result<LinearGaussian, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let p: LinearGaussian =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let d = p.dim();
    if !(p.sigma > 0.0 && p.sigma.is_finite()) {
        return Err(format!(
            "{}: sigma must be positive, got {}",
            path.display(),
            p.sigma
        ));
    }
    if p.actions.len() != p.outcomes.len() {
        return Err(format!(
            "{}: {} actions but {} outcomes",
            path.display(),
            p.actions.len(),
            p.outcomes.len()
        ));
    }
    if d == 0 {
        return Err(format!("{}: no actions", path.display()));
    }
    if let Some(t) = p.actions.iter().position(|a| a.len() != d) {
        return Err(format!(
            "{}: action {t} has {} entries, expected {d}",
            path.display(),
            p.actions[t].len()
        ));
    }
    Ok(p)
}

fn run(args: Args) -> Result<serde_json::Value, String> {
    let problem = match &args.data {
        Some(path) => load(path)?,
        None => conjugate::generate(2, 20, 0.5, args.seed),
    };
    let model = conjugate::model(problem.dim(), problem.sigma).map_err(|e| e.to_string())?;
    let data = conjugate::transitions(&problem);
    let vi = ViSettings {
        steps: 3000,
        ..ViSettings::default()
    };
    let (q, _) = adapt_vi(&model, &data, 0, &vi, None).map_err(|e| e.to_string())?;
    let smc = SmcSettings {
        particles: 4000,
        ..SmcSettings::default()
    };
    let state = adapt_smc(&model, &data, 0, &smc, args.seed).map_err(|e| e.to_string())?;
    let particles = particles_of(&state).map_err(|e| e.to_string())?;
    let exact = problem.posterior();
    Ok(json!({
        "vi": {"mean": q.mean(), "var": q.variance()},
        "smc": {"mean": particles.mean(), "var": particles.variance(),
                "log_evidence": state.log_evidence()},
        "exact": {"mean": exact.mean, "var": exact.marginal_variance(),
                  "mean_field_var": exact.mean_field_variance(),
                  "log_evidence": exact.log_evidence},
    }))
}

fn main() {
    match run(Args::parse()) {
        Ok(v) => println!("{v}"),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
}
