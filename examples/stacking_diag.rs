//! Diagnostics of the stacking training phase: how well do the latent and no-latent models
//! predict tower stability, on held-out towers of the training blocks and on pair towers of a
//! new block after adapting to some of its towers?
//!
//! ```text
//! cargo run --release --example stacking_diag -- [--steps 6000] [--eval-every 1000] ...
//! ```
//!
//! Prints one line per evaluation (and a JSON object per line with `--json`):
//!
//! * the Bayes ceiling on the held-out towers: the closed form with the *true* masses and
//!   centres of mass, its label-noise-limited accuracy (noise-free plan) and the log-loss of
//!   the exact stability probability under the 3 mm placement noise (Monte Carlo, 200 draws);
//! * for each model after every `--eval-every` steps: training-tower and held-out accuracy and
//!   log-loss (training blocks' latents at their posterior means), the mean posterior std and
//!   the R² of a linear regression of the true (mass, cx, cy) on the q means;
//! * with `--new-blocks K`: for K new blocks, SMC adaptation (LatentLearner) on random pair
//!   towers on training blocks, and the held-out accuracy/log-loss on 100 other random pair
//!   towers of the block after 0, 5, 10 and 20 observations, for the latent model and the
//!   no-latent baseline (fine-tuned); plus the overhang regret of the plan.
//!
//! Everything is seeded (`--seed`).

use clap::Parser;
use ofm::domains::stacking::env::{OverhangTask, StackingEnv};
use ofm::domains::stacking::model::{self, no_latent_model, stacking_model};
use ofm::domains::stacking::overhang::execute_overhang;
use ofm::domains::stacking::{
    Block, BlockDistribution, StackingConfig, StackingDataset, Tower, analyze,
};
use ofm::dsl::model::{Model, Transition};
use ofm::dsl::network::{GraphNet, Network};
use ofm::dsl::outcome::{Bernoulli, Likelihood};
use ofm::inference::acquisition::Belief;
use ofm::inference::active::{Environment, LatentInference, LatentLearner, Learner};
use ofm::inference::baseline::{EnsembleLearner, FineTuneSettings};
use ofm::inference::engine::Engine;
use ofm::inference::optim::Adam;
use ofm::inference::predictive::{WeightedLatents, predictive};
use ofm::inference::train::{TrainConfig, TrainEngine, TrainState};
use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use std::time::Instant;

#[derive(Parser, Debug, Clone)]
#[command(about = "Stacking training-phase diagnostics")]
struct Args {
    #[arg(long, default_value_t = 50)]
    blocks: usize,
    #[arg(long, default_value_t = 2500)]
    towers: usize,
    /// Towers held out (taken from the end of the generated towers).
    #[arg(long, default_value_t = 500)]
    held_out: usize,
    #[arg(long, default_value_t = 7)]
    members: usize,
    #[arg(long, default_value_t = 6000)]
    steps: u64,
    #[arg(long, default_value_t = 1000)]
    eval_every: u64,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 4)]
    samples: usize,
    #[arg(long, default_value_t = 2e-3)]
    lr_theta: f64,
    #[arg(long, default_value_t = 2e-2)]
    lr_q: f64,
    #[arg(long, default_value_t = 0.3)]
    init_scale: f64,
    /// Which models: latent, plain, both, or none (only the physics references).
    #[arg(long, default_value = "both")]
    which: String,
    /// New blocks to adapt to after training.
    #[arg(long, default_value_t = 0)]
    new_blocks: usize,
    /// SMC particles for adaptation.
    #[arg(long, default_value_t = 500)]
    particles: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also print a JSON object per evaluation.
    #[arg(long)]
    json: bool,
}

fn clamp(p: f64) -> f64 {
    p.clamp(1e-6, 1.0 - 1e-6)
}

/// (accuracy, mean log-loss) of probabilities `p` for outcomes `y`.
fn score(p: &[f64], y: &[bool]) -> (f64, f64) {
    let n = p.len() as f64;
    let acc = p.iter().zip(y).filter(|(p, y)| (**p > 0.5) == **y).count() as f64 / n;
    let ll = p
        .iter()
        .zip(y)
        .map(|(&p, &y)| {
            -if y {
                clamp(p).ln()
            } else {
                (1.0 - clamp(p)).ln()
            }
        })
        .sum::<f64>()
        / n;
    (acc, ll)
}

/// Stability probabilities of the model for transitions of training blocks only.
fn probs<N: Network, L: Likelihood>(m: &Model<N, L>, data: &[Transition]) -> Vec<f64> {
    let d = m.latent_dim();
    data.iter()
        .map(|t| {
            predictive(m, t, usize::MAX, &WeightedLatents::uniform(d, vec![0.0; d]))
                .expect("training blocks")
                .prob()
        })
        .collect()
}

/// R² of the least-squares fit of `y` on `[1, x]` (x: rows of `k` columns).
fn r_squared(x: &[Vec<f64>], y: &[f64]) -> f64 {
    let k = x[0].len() + 1;
    let n = y.len();
    // Normal equations (small k), solved by Gaussian elimination with partial pivoting.
    let mut a = vec![vec![0.0; k + 1]; k];
    for (row, &yi) in x.iter().zip(y) {
        let mut r = vec![1.0];
        r.extend_from_slice(row);
        for i in 0..k {
            for j in 0..k {
                a[i][j] += r[i] * r[j];
            }
            a[i][k] += r[i] * yi;
        }
    }
    for i in 0..k {
        let piv = (i..k)
            .max_by(|&p, &q| a[p][i].abs().total_cmp(&a[q][i].abs()))
            .unwrap();
        a.swap(i, piv);
        if a[i][i].abs() < 1e-12 {
            return f64::NAN;
        }
        for r in 0..k {
            if r != i {
                let f = a[r][i] / a[i][i];
                for c in i..=k {
                    a[r][c] -= f * a[i][c];
                }
            }
        }
    }
    let beta: Vec<f64> = (0..k).map(|i| a[i][k] / a[i][i]).collect();
    let mean = y.iter().sum::<f64>() / n as f64;
    let (mut ss_res, mut ss_tot) = (0.0, 0.0);
    for (row, &yi) in x.iter().zip(y) {
        let pred = beta[0] + row.iter().zip(&beta[1..]).map(|(a, b)| a * b).sum::<f64>();
        ss_res += (yi - pred).powi(2);
        ss_tot += (yi - mean).powi(2);
    }
    1.0 - ss_res / ss_tot
}

struct Split {
    ds: StackingDataset,
    train: Vec<Transition>,
    held: Vec<Transition>,
    held_towers: Vec<Tower>,
}

fn split(args: &Args) -> Split {
    let ds = StackingDataset::generate(
        &StackingConfig {
            n_blocks: args.blocks,
            n_towers: args.towers + args.held_out,
            ..StackingConfig::default()
        },
        args.seed,
    )
    .expect("dataset");
    let all = model::transitions(&ds);
    let mut train = Vec::new();
    let mut held = Vec::new();
    let mut held_towers = Vec::new();
    for (d, t) in ds.data.iter().zip(all) {
        if d.tower < args.towers {
            train.push(t);
        } else {
            held_towers.push(ds.datum_tower(d).expect("valid"));
            held.push(t);
        }
    }
    Split {
        ds,
        train,
        held,
        held_towers,
    }
}

/// The Bayes ceiling: the true physics on the planned tower, and the exact P(stable) under the
/// placement noise (Monte Carlo).
fn ceiling(s: &Split) -> (f64, f64) {
    let y: Vec<bool> = s.held.iter().map(|t| t.outcome == 1.0).collect();
    let hard: Vec<f64> = s
        .held_towers
        .iter()
        .map(|t| if analyze(t).stable { 1.0 } else { 0.0 })
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(12345);
    let draws = 200;
    let soft: Vec<f64> = s
        .held_towers
        .iter()
        .map(|t| {
            let ok = (0..draws)
                .filter(|_| analyze(&t.perturbed(0.003, &mut rng).unwrap()).stable)
                .count();
            (ok as f64 + 0.5) / (draws as f64 + 1.0)
        })
        .collect();
    (score(&hard, &y).0, score(&soft, &y).1)
}

fn train_cfg(args: &Args, samples: usize) -> TrainConfig {
    TrainConfig {
        batch_size: args.batch,
        latent_samples: samples,
        theta_optimizer: Adam::with_lr(args.lr_theta).unwrap(),
        latent_optimizer: Adam::with_lr(args.lr_q).unwrap(),
        init_latent_scale: args.init_scale,
        seed: args.seed ^ 0xD1A6,
        ..TrainConfig::default()
    }
}

fn report<N: Network, L: Likelihood>(
    args: &Args,
    s: &Split,
    what: &str,
    step: u64,
    m: &Model<N, L>,
    secs: f64,
) {
    let sub = &s.train[..s.train.len().min(2000)];
    let y_tr: Vec<bool> = sub.iter().map(|t| t.outcome == 1.0).collect();
    let y_ho: Vec<bool> = s.held.iter().map(|t| t.outcome == 1.0).collect();
    let (a_tr, l_tr) = score(&probs(m, sub), &y_tr);
    let (a_ho, l_ho) = score(&probs(m, &s.held), &y_ho);
    let (mut sd, mut r2) = (f64::NAN, [f64::NAN; 3]);
    if m.latent_dim() > 0 {
        let q = m.posteriors();
        sd = q.iter().flat_map(|p| p.std().to_vec()).sum::<f64>() / (3 * q.len()) as f64;
        let x: Vec<Vec<f64>> = q.iter().map(|p| p.mean().to_vec()).collect();
        let blocks = s.ds.blocks.blocks();
        let truth: [Vec<f64>; 3] = [
            blocks.iter().map(|b| b.mass()).collect(),
            blocks.iter().map(|b| b.com()[0] / b.dims()[0]).collect(),
            blocks.iter().map(|b| b.com()[1] / b.dims()[1]).collect(),
        ];
        for i in 0..3 {
            r2[i] = r_squared(&x, &truth[i]);
        }
        let (mut mm, mut ms) = ([0.0; 3], [0.0; 3]);
        for row in &x {
            for j in 0..3 {
                mm[j] += row[j] / x.len() as f64;
            }
        }
        for row in &x {
            for j in 0..3 {
                ms[j] += (row[j] - mm[j]).powi(2) / x.len() as f64;
            }
        }
        println!(
            "{what:>7} step {step:>6}: q means: mean {:.2} {:.2} {:.2}, sd {:.2} {:.2} {:.2}",
            mm[0],
            mm[1],
            mm[2],
            ms[0].sqrt(),
            ms[1].sqrt(),
            ms[2].sqrt()
        );
    }
    println!(
        "{what:>7} step {step:>6}: train acc {a_tr:.3} ll {l_tr:.3} | held-out acc {a_ho:.3} ll {l_ho:.3} | q sd {sd:.3} R2(mass, cx/dx, cy/dy) {:.2} {:.2} {:.2} | {secs:.0} s",
        r2[0], r2[1], r2[2]
    );
    if args.json {
        println!(
            "{}",
            serde_json::json!({"model": what, "step": step, "train_acc": a_tr, "train_ll": l_tr,
            "held_acc": a_ho, "held_ll": l_ho, "q_sd": sd, "r2": r2, "seconds": secs})
        );
    }
}

fn fit<N: Network, L: Likelihood>(
    args: &Args,
    s: &Split,
    what: &str,
    model: &Model<N, L>,
    cfg: TrainConfig,
) -> Model<N, L> {
    let engine = TrainEngine::new(model, &s.train, args.blocks, cfg).expect("engine");
    let mut state: TrainState = engine.init_state();
    let start = Instant::now();
    let mut rejected = 0;
    for step in 1..=args.steps {
        if engine.step(&mut state).is_err() {
            rejected += 1;
        }
        if step % args.eval_every == 0 || step == args.steps {
            report(
                args,
                s,
                what,
                step,
                &engine.finish(&state),
                start.elapsed().as_secs_f64(),
            );
        }
    }
    if rejected > 0 {
        println!("{what}: {rejected} rejected steps");
    }
    engine.finish(&state)
}

/// Held-out pair towers of the new block: (transitions, outcomes).
fn pair_tests(
    env: &mut StackingEnv,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<Transition>, Vec<bool>) {
    let cands = env.candidates(n, rng);
    let ts = cands.iter().map(|a| env.transition(a)).collect();
    let ys = cands.iter().map(|a| env.execute(a, rng) == 1.0).collect();
    (ts, ys)
}

fn belief_scores<N: Network, L: Likelihood>(
    belief: &Belief<'_, N, L>,
    ts: &[Transition],
    ys: &[bool],
) -> (f64, f64) {
    let p: Vec<f64> = ts
        .iter()
        .map(|t| belief.predictive(t).expect("predictive").prob())
        .collect();
    score(&p, ys)
}

/// Regret of the plan that maximises E[R] under the *true* stability probability (Monte
/// Carlo over the placement noise), on the task's grid: the floor any model can reach.
fn oracle_regret(env: &StackingEnv, task: &OverhangTask, rng: &mut ChaCha8Rng) -> f64 {
    let mut total = 0.0;
    let mut n = 0;
    let top = *env.new_block();
    for &base in &task.bases {
        let bottom = env.training().blocks()[base];
        let mut best = (f64::NEG_INFINITY, [0.0; 2]);
        for c in task.candidates(env, base) {
            let tower = Tower::new(vec![bottom, top], vec![[0.0, 0.0], c.offset]).unwrap();
            let draws = 300;
            let ok = (0..draws)
                .filter(|_| analyze(&tower.perturbed(0.003, rng).unwrap()).stable)
                .count();
            let p = ok as f64 / draws as f64;
            let r = c.offset[0] + 0.5 * top.dims()[0] - 0.5 * bottom.dims()[0];
            let v = -(1.0 - p) + r * p;
            if v > best.0 {
                best = (v, c.offset);
            }
        }
        for _ in 0..task.executions {
            total += execute_overhang(&bottom, &top, best.1, 0.003, rng)
                .unwrap()
                .regret;
            n += 1;
        }
    }
    total / n as f64
}

/// Regret (and fall fraction) of the model's plan when the "new" block is training block
/// `j`, whose latent is represented by 128 draws of its trained q: the task performance with
/// the latent already known.
fn known_latent_regret(
    s: &Split,
    m: &Model<GraphNet, Bernoulli>,
    task: &OverhangTask,
    j: usize,
    rng: &mut ChaCha8Rng,
) -> f64 {
    use ofm::dsl::distributions::Draw;
    let mut env = StackingEnv::new(s.ds.blocks.clone(), BlockDistribution::default(), 0.003);
    env.set_new_block(s.ds.blocks.blocks()[j]);
    let q = &m.posteriors()[j];
    let points: Vec<f64> = (0..128).flat_map(|_| q.draw(rng)).collect();
    let belief = Belief::latent(m, env.new_object(), WeightedLatents::uniform(3, points)).unwrap();
    task.regret(&env, &belief, rng).unwrap()
}

/// The standard normal CDF (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7).
fn phi(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-z * z).exp();
    if x >= 0.0 {
        0.5 * (1.0 + erf)
    } else {
        0.5 * (1.0 - erf)
    }
}

/// The exact P(stable) of a 2-block tower (top centre at `offset` from the bottom's centre)
/// for a top-block COM offset `c`: it stands iff the top COM lies over the bottom footprint
/// (the ground interface then holds by convexity), with relative placement noise of s.d.
/// 3 mm·√2 per axis.
fn pair_p_stable(bottom: &Block, offset: [f64; 2], c: [f64; 2]) -> f64 {
    let s = 0.003 * std::f64::consts::SQRT_2;
    let b = bottom.dims();
    (0..2)
        .map(|ax| {
            let u = offset[ax] + c[ax];
            phi((0.5 * b[ax] - u) / s) - phi((-0.5 * b[ax] - u) / s)
        })
        .product()
}

/// The ideal Bayesian: the exact likelihood of the observed pair towers on a grid over the new
/// block's (cx, cy) (uniform prior on the middle 90 %), planning by E[R] under that posterior.
/// Returns the regret after each checkpoint's number of observations.
fn ideal_bayes_regret(
    env: &StackingEnv,
    actions: &[ofm::domains::stacking::env::Placement],
    outcomes: &[f64],
    checkpoints: &[usize],
    task: &OverhangTask,
    seed: u64,
) -> Vec<f64> {
    let top = *env.new_block();
    let t = top.dims();
    let n = 81;
    let grid: Vec<[f64; 2]> = (0..n * n)
        .map(|i| {
            let u = |k: usize| -0.45 + 0.9 * k as f64 / (n - 1) as f64;
            [u(i / n) * t[0], u(i % n) * t[1]]
        })
        .collect();
    let mut log_w = vec![0.0; grid.len()];
    let mut obs = 0;
    let mut out = Vec::new();
    for &cp in checkpoints {
        while obs < cp {
            let a = &actions[obs];
            let bottom = env.training().blocks()[a.base];
            for (lw, c) in log_w.iter_mut().zip(&grid) {
                let p = pair_p_stable(&bottom, a.offset, *c).clamp(1e-12, 1.0 - 1e-12);
                *lw += if outcomes[obs] == 1.0 {
                    p.ln()
                } else {
                    (1.0 - p).ln()
                };
            }
            obs += 1;
        }
        let mx = log_w.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = log_w.iter().map(|l| (l - mx).exp()).collect();
        let z: f64 = w.iter().sum();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut total = 0.0;
        let mut k = 0;
        for &base in &task.bases {
            let bottom = env.training().blocks()[base];
            let mut best = (f64::NEG_INFINITY, [0.0; 2]);
            for cand in task.candidates(env, base) {
                let p = grid
                    .iter()
                    .zip(&w)
                    .map(|(c, wi)| wi * pair_p_stable(&bottom, cand.offset, *c))
                    .sum::<f64>()
                    / z;
                let r = cand.offset[0] + 0.5 * t[0] - 0.5 * bottom.dims()[0];
                let v = -(1.0 - p) + r * p;
                if v > best.0 {
                    best = (v, cand.offset);
                }
            }
            for _ in 0..task.executions {
                total += execute_overhang(&bottom, &top, best.1, 0.003, &mut rng)
                    .unwrap()
                    .regret;
                k += 1;
            }
        }
        out.push(total / k as f64);
    }
    out
}

/// The task's plans under `belief`: mean predicted P(stand) of the chosen placements, the
/// fraction of their noisy executions that stood, and the mean regret.
fn plan_calibration<N: Network, L: Likelihood>(
    env: &StackingEnv,
    task: &OverhangTask,
    belief: &Belief<'_, N, L>,
    rng: &mut ChaCha8Rng,
) -> (f64, f64, f64) {
    let (mut p, mut stood, mut regret, mut n) = (0.0, 0.0, 0.0, 0.0);
    for &base in &task.bases {
        let plan = task.plan(env, belief, base).unwrap();
        p += belief.predictive(&env.transition(&plan)).unwrap().prob();
        for _ in 0..task.executions {
            let o = execute_overhang(
                &env.training().blocks()[base],
                env.new_block(),
                plan.offset,
                0.003,
                rng,
            )
            .unwrap();
            stood += if o.stood { 1.0 } else { 0.0 } / task.executions as f64;
            regret += o.regret / task.executions as f64;
        }
        n += 1.0;
    }
    (p / n, stood / n, regret / n)
}

fn adaptation(
    args: &Args,
    s: &Split,
    latent: Option<&Model<GraphNet, Bernoulli>>,
    plain: Option<&Model<GraphNet, Bernoulli>>,
) {
    let checkpoints = [0usize, 5, 10, 20];
    let n_cp = checkpoints.len();
    let mut sums: Vec<[f64; 5]> = vec![[0.0; 5]; 2 * n_cp];
    let (mut oracle, mut known) = (0.0, 0.0);
    let mut ideal = vec![0.0; n_cp];
    for k in 0..args.new_blocks {
        let mut env = StackingEnv::new(s.ds.blocks.clone(), BlockDistribution::default(), 0.003);
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ (1000 + k as u64));
        env.set_new_block(Block::sample(&BlockDistribution::default(), &mut rng));
        let (ts, ys) = pair_tests(&mut env, 100, &mut rng);
        let train_actions = env.candidates(20, &mut rng);
        let outcomes: Vec<f64> = train_actions
            .iter()
            .map(|a| env.execute(a, &mut rng))
            .collect();
        let task = OverhangTask {
            bases: vec![0, 1],
            grid: (30, 3),
            executions: 5,
        };
        let new_object = env.new_object();
        for (i, r) in ideal_bayes_regret(
            &env,
            &train_actions,
            &outcomes,
            &checkpoints,
            &task,
            99 + k as u64,
        )
        .into_iter()
        .enumerate()
        {
            ideal[i] += r;
        }
        let mut orng = ChaCha8Rng::seed_from_u64(5 + k as u64);
        oracle += oracle_regret(&env, &task, &mut orng);
        if let Some(m) = latent {
            // Training block k (bases 0 and 1 excluded) as the top block, latent known.
            let j = 2 + k % (args.blocks - 2);
            known += known_latent_regret(s, m, &task, j, &mut orng);
        }
        for (which, present) in [(0, latent.is_some()), (1, plain.is_some())] {
            if !present {
                continue;
            }
            let mut obs = 0;
            let mut latent_learner = latent.filter(|_| which == 0).map(|m| {
                LatentLearner::new(m, new_object, LatentInference::smc(args.particles), 7)
                    .unwrap()
                    .max_points(128)
                    .unwrap()
            });
            let mut plain_learner = plain.filter(|_| which == 1).map(|m| {
                EnsembleLearner::new(m.clone(), new_object, FineTuneSettings::default()).unwrap()
            });
            for (ci, &cp) in checkpoints.iter().enumerate() {
                while obs < cp {
                    let mut t = env.transition(&train_actions[obs]);
                    t.outcome = outcomes[obs];
                    if which == 0 {
                        latent_learner
                            .as_mut()
                            .unwrap()
                            .observe(&t, obs as u64)
                            .unwrap();
                    } else {
                        plain_learner
                            .as_mut()
                            .unwrap()
                            .observe(&t, obs as u64)
                            .unwrap();
                    }
                    obs += 1;
                }
                let mut trng = ChaCha8Rng::seed_from_u64(99 + k as u64);
                let (acc, ll, reg, pbar, stood) = if which == 0 {
                    let b = latent_learner.as_ref().unwrap().belief(3).unwrap();
                    let (a, l) = belief_scores(&b, &ts, &ys);
                    let (pb, st, r) = plan_calibration(&env, &task, &b, &mut trng);
                    (a, l, r, pb, st)
                } else {
                    let b = plain_learner.as_ref().unwrap().belief(3).unwrap();
                    let (a, l) = belief_scores(&b, &ts, &ys);
                    let (pb, st, r) = plan_calibration(&env, &task, &b, &mut trng);
                    (a, l, r, pb, st)
                };
                let e = &mut sums[which * n_cp + ci];
                e[0] += acc;
                e[1] += ll;
                e[2] += reg;
                e[3] += pbar;
                e[4] += stood;
            }
        }
    }
    let n = args.new_blocks as f64;
    println!(
        "overhang regret: true-probability planner {:.3}; latent model on training blocks with q known {:.3}",
        oracle / n,
        known / n
    );
    for (ci, cp) in checkpoints.iter().enumerate() {
        println!(
            "new blocks (ideal Bayes, true physics) after {cp:>2} obs: regret {:.3}",
            ideal[ci] / n
        );
    }
    for (which, name) in [(0, "latent"), (1, "plain")] {
        for (ci, cp) in checkpoints.iter().enumerate() {
            let e = sums[which * n_cp + ci];
            if e[0] > 0.0 {
                println!(
                    "new blocks ({name:>6}) after {cp:>2} obs: acc {:.3} ll {:.3} regret {:.3} | plans: mean predicted P(stand) {:.3}, stood {:.3}",
                    e[0] / n,
                    e[1] / n,
                    e[2] / n,
                    e[3] / n,
                    e[4] / n
                );
            }
        }
    }
}

fn main() {
    let args = Args::parse();
    let s = split(&args);
    let base = s.held.iter().filter(|t| t.outcome == 1.0).count() as f64 / s.held.len() as f64;
    let (hard, soft_ll) = ceiling(&s);
    println!(
        "data: {} train / {} held-out subtowers; held-out stable rate {base:.3}; true-physics accuracy {hard:.3}, exact-probability log-loss {soft_ll:.3}",
        s.train.len(),
        s.held.len()
    );
    let norm = model::normalisation(&s.train);
    let mut latent = None;
    let mut plain = None;
    if args.which == "latent" || args.which == "both" {
        let mut m = stacking_model(args.members, args.seed + 1).unwrap();
        m.set_normalisation(norm.clone()).unwrap();
        latent = Some(fit(&args, &s, "latent", &m, train_cfg(&args, args.samples)));
    }
    if args.which == "plain" || args.which == "both" {
        let mut m = no_latent_model(args.members, args.seed + 2).unwrap();
        m.set_normalisation(norm).unwrap();
        plain = Some(fit(&args, &s, "plain", &m, train_cfg(&args, 1)));
    }
    if args.new_blocks > 0 {
        adaptation(&args, &s, latent.as_ref(), plain.as_ref());
    }
}
