//! The `ofm` command-line tool.

use clap::{Parser, Subcommand};
use ofm::domains::stacking::{self, Physics, TowerSpec};
use ofm::domains::throwing::{Ball, Throw, ThrowSimulator};
use rand::SeedableRng;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "ofm",
    version,
    about = "Object-factored latent-variable models"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Release-mode benchmarks; each prints one JSON object.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// The throwing domain.
    Throwing {
        #[command(subcommand)]
        command: ThrowingCommand,
    },
    /// The stacking domain.
    Stacking {
        #[command(subcommand)]
        command: StackingCommand,
    },
    /// Reproduce the paper's experiments (Figures 2 and 3): training, adaptation runs,
    /// figures and summary.md in --out.
    Reproduce(ofm::reproduce::ReproduceArgs),
    /// Bring-your-own-data commands: train, adapt, suggest, predict.
    #[command(flatten)]
    Byod(ofm::byod::ByodCommand),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Time per sample-gradient (parameters and latent inputs) of the throwing MLP and the
    /// stacking graph network.
    Grad,
    /// One joint training step of the throwing model (10 members × 16 × 10 latent samples).
    TrainStep,
    /// One SMC update: 1000 particles, 10-member ensemble, 20 past observations.
    SmcUpdate,
    /// Time per simulated throw over random throws.
    Simulate {
        /// Number of throws (at most 1 000 000: they are drawn up front).
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(..=1_000_000))]
        throws: u64,
        /// Seed of the random balls and throws.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Measured f64 and f32 multiply–add peak of this machine and the arithmetic floor it puts
    /// under `train-step` and `smc-update`.
    Peak,
    /// Stability checks per second, closed form and rapier.
    Stability {
        /// Seed of the random towers.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum ThrowingCommand {
    /// Simulate one throw; prints {"distance", "steps", "time", "hit_shelf"}.
    Simulate {
        /// Release angle (rad), in [0, π/2].
        #[arg(long)]
        angle: f64,
        /// Spin (rad/s) about the axis perpendicular to the throw.
        #[arg(long)]
        spin: f64,
        /// Ball radius (m).
        #[arg(long, default_value_t = 0.025)]
        radius: f64,
        /// Linear drag coefficient d.
        #[arg(long, default_value_t = 1.0)]
        drag: f64,
        /// Rolling resistance μ_roll (m).
        #[arg(long, default_value_t = 5e-4)]
        rolling: f64,
        /// Standard deviation of Gaussian noise added to the distance (m).
        #[arg(long, default_value_t = 0.0)]
        noise: f64,
        /// Seed of the noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum StackingCommand {
    /// Check a tower's stability; prints {"stable", "margins", "first_failure"}.
    Check {
        /// Tower file: {"blocks": [{"dims", "mass", "com", "pos"}, …]}, bottom to top.
        #[arg(long)]
        tower: PathBuf,
        /// analytic (closed form) or rapier (simulation).
        #[arg(long, default_value = "analytic")]
        physics: Physics,
        /// Placement noise s.d. (m) applied before checking; 0 checks the tower as given.
        #[arg(long, default_value_t = 0.0)]
        noise: f64,
        /// Seed of the placement noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn run(cli: Cli) -> Result<serde_json::Value, String> {
    match cli.command {
        Command::Bench { which } => Ok(match which {
            BenchCommand::Grad => ofm::bench::grad::bench_grad(),
            BenchCommand::TrainStep => ofm::bench::train::bench_train_step(),
            BenchCommand::SmcUpdate => ofm::bench::smc::bench_smc_update(),
            BenchCommand::Peak => ofm::bench::peak::bench_peak(),
            BenchCommand::Simulate { throws, seed } => {
                ofm::bench::simulate::bench_simulate(throws as usize, seed)
            }
            BenchCommand::Stability { seed } => ofm::bench::stability::bench_stability(seed),
        }),
        Command::Byod(_) => Err("handled in main".into()),
        Command::Reproduce(args) => {
            let summary = ofm::reproduce::run(&args).map_err(|e| e.to_string())?;
            eprintln!(
                "figures and summary.md written to {} ({} runs, {:.0} s)",
                summary.out.display(),
                summary.runs,
                summary.seconds
            );
            serde_json::to_value(summary).map_err(|e| e.to_string())
        }
        Command::Throwing {
            command:
                ThrowingCommand::Simulate {
                    angle,
                    spin,
                    radius,
                    drag,
                    rolling,
                    noise,
                    seed,
                },
        } => {
            let ball = Ball::new(radius, drag, rolling).map_err(|e| e.to_string())?;
            let throw = Throw::new(angle, spin).map_err(|e| e.to_string())?;
            let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(seed);
            let outcome = ThrowSimulator::default()
                .simulate_noisy(&ball, &throw, noise, &mut rng)
                .map_err(|e| e.to_string())?;
            serde_json::to_value(outcome).map_err(|e| e.to_string())
        }
        Command::Stacking {
            command:
                StackingCommand::Check {
                    tower,
                    physics,
                    noise,
                    seed,
                },
        } => {
            let text =
                std::fs::read_to_string(&tower).map_err(|e| format!("{}: {e}", tower.display()))?;
            let parsed =
                TowerSpec::from_json(&text).map_err(|e| format!("{}: {e}", tower.display()))?;
            let report = stacking::check(&parsed, physics, noise, seed)
                .map_err(|e| format!("{}: {e}", tower.display()))?;
            serde_json::to_value(report).map_err(|e| e.to_string())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // The command runs on a worker of rayon's global pool, so the engines' parallel regions
    // fork from inside the pool. Called from this thread instead, every region (a training
    // step is one, an SMC update about six) would be handed to the pool while this thread
    // sleeps and is woken again, and on two cores this third thread competes with the
    // workers: about a tenth of `bench train-step`'s time.
    rayon::scope(|_| run_cli(cli))
}

fn run_cli(cli: Cli) -> ExitCode {
    // suggest and predict stream JSON Lines, so these commands write their own output.
    if let Command::Byod(command) = &cli.command {
        return match ofm::byod::run_command(command, &mut std::io::stdout().lock()) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(2)
            }
        };
    }
    match run(cli) {
        Ok(value) => {
            println!("{value}");
            ExitCode::SUCCESS
        }
        Err(message) => {
            eprintln!("error: {message}");
            ExitCode::from(2)
        }
    }
}
