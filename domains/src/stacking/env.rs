//! The stacking environment of the adaptation loop, and the maximum-overhang task.
//!
//! An episode is a new block with hidden mass and centre of mass. Experiments are 2-block
//! towers with the new block placed on a training block (offsets drawn like the training
//! towers'); executing one adds the 3 mm placement noise and reports whether it stands. The
//! task places the new block on a training block to maximise E\[R\] = −1·(1 − p̄) + r·p̄.

use super::model::{pair_tower, transition};
use super::overhang::{execute_overhang, optimal_overhang};
use super::{Block, BlockDistribution, BlockSet, stability};
use ofm_dsl::model::Transition;
use ofm_dsl::network::Network;
use ofm_dsl::outcome::Likelihood;
use ofm_inference::acquisition::Belief;
use ofm_inference::active::{Environment, MetricError};
use rand::RngExt;
use rand::rngs::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A placement of the new block on top of training block `base`, at horizontal offset
/// `offset` (the new block's centre relative to the base's centre).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Placement {
    /// Training block id underneath.
    pub base: usize,
    /// Offset of the new block's centre (m).
    pub offset: [f64; 2],
}

/// A new block among known training blocks.
#[derive(Clone, Debug)]
pub struct StackingEnv {
    training: BlockSet,
    distribution: BlockDistribution,
    new_block: Block,
    noise_sd: f64,
    offset_scale: f64,
    offset_clip: f64,
}

impl StackingEnv {
    /// An environment over the training blocks (ids `0..training.len()`; the new block gets id
    /// `training.len()`), new blocks from `distribution`, placement noise `noise_sd` (m).
    pub fn new(training: BlockSet, distribution: BlockDistribution, noise_sd: f64) -> Self {
        let new_block = training.blocks()[0];
        StackingEnv {
            training,
            distribution,
            new_block,
            noise_sd,
            offset_scale: 0.5,
            offset_clip: 0.95,
        }
    }

    /// The current new block (ground truth).
    pub fn new_block(&self) -> &Block {
        &self.new_block
    }

    /// Sets the new block (instead of drawing one at reset).
    pub fn set_new_block(&mut self, b: Block) {
        self.new_block = b;
    }

    /// The training blocks.
    pub fn training(&self) -> &BlockSet {
        &self.training
    }

    fn base(&self, id: usize) -> &Block {
        &self.training.blocks()[id]
    }
}

impl Environment for StackingEnv {
    type Action = Placement;

    fn reset(&mut self, rng: &mut ChaCha8Rng) {
        self.new_block = Block::sample(&self.distribution, rng);
    }

    fn candidates(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Placement> {
        (0..n)
            .map(|_| {
                let base = rng.random_range(0..self.training.blocks().len());
                let (b, t) = (self.base(base).dims(), self.new_block.dims());
                let mut offset = [0.0; 2];
                for (a, o) in offset.iter_mut().enumerate() {
                    let e: f64 = StandardNormal.sample(rng);
                    let u = (self.offset_scale * e).clamp(-self.offset_clip, self.offset_clip);
                    *o = 0.5 * (b[a] + t[a]) * u;
                }
                Placement { base, offset }
            })
            .collect()
    }

    fn transition(&self, a: &Placement) -> Transition {
        let tower = pair_tower(self.base(a.base), &self.new_block, a.offset)
            .expect("candidate offsets keep the blocks in contact");
        transition(&tower, &[a.base, self.new_object()], false)
    }

    fn execute(&mut self, a: &Placement, rng: &mut ChaCha8Rng) -> f64 {
        let tower = pair_tower(self.base(a.base), &self.new_block, a.offset)
            .expect("candidate offsets keep the blocks in contact");
        match tower.perturbed(self.noise_sd, rng) {
            Ok(executed) if stability::analyze(&executed).stable => 1.0,
            _ => 0.0,
        }
    }

    fn new_object(&self) -> usize {
        self.training.blocks().len()
    }
}

/// The result of one evaluation of the overhang task ([`OverhangTask::evaluate`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TaskOutcome {
    /// Mean regret over the executions.
    pub regret: f64,
    /// Executed towers that fell.
    pub falls: usize,
    /// Executed towers.
    pub executions: usize,
}

/// The maximum-overhang task on a fixed set of base blocks.
#[derive(Clone, Debug)]
pub struct OverhangTask {
    /// Training block ids to place the new block on (one regret each, averaged).
    pub bases: Vec<usize>,
    /// Offsets along x as fractions of the reachable range, and along y as fractions of the
    /// smaller half-width: the candidate grid.
    pub grid: (usize, usize),
    /// Noisy executions per plan (the regret is averaged over them).
    pub executions: usize,
}

impl Default for OverhangTask {
    fn default() -> Self {
        OverhangTask {
            bases: vec![0],
            grid: (40, 5),
            executions: 5,
        }
    }
}

impl OverhangTask {
    /// Candidate placements on `base`: overhang r from 0 to just short of the whole top block,
    /// y offsets within ±30 % of the smaller half-width.
    pub fn candidates(&self, env: &StackingEnv, base: usize) -> Vec<Placement> {
        let (b, t) = (env.base(base).dims(), env.new_block.dims());
        let (nx, ny) = self.grid;
        let x0 = 0.5 * (b[0] - t[0]);
        let x1 = 0.5 * (b[0] + t[0]) * 0.999;
        let half_y = 0.5 * b[1].min(t[1]);
        let mut out = Vec::with_capacity(nx * ny);
        for i in 0..nx {
            let x = x0 + (x1 - x0) * i as f64 / (nx.max(2) - 1) as f64;
            for j in 0..ny {
                let y = if ny == 1 {
                    0.0
                } else {
                    half_y * 0.3 * (2.0 * j as f64 / (ny - 1) as f64 - 1.0)
                };
                out.push(Placement {
                    base,
                    offset: [x, y],
                });
            }
        }
        out
    }

    /// The placement on `base` maximising E\[R\] = −(1 − p̄) + r·p̄ under `belief`.
    pub fn plan<N: Network, L: Likelihood>(
        &self,
        env: &StackingEnv,
        belief: &Belief<'_, N, L>,
        base: usize,
    ) -> Result<Placement, MetricError> {
        let (b, t) = (env.base(base).dims()[0], env.new_block.dims()[0]);
        let mut best = (f64::NEG_INFINITY, None);
        for c in self.candidates(env, base) {
            let p = belief.predictive(&env.transition(&c))?.prob();
            let r = c.offset[0] + 0.5 * t - 0.5 * b;
            let value = -(1.0 - p) + r * p;
            if value > best.0 {
                best = (value, Some(c));
            }
        }
        best.1.ok_or_else(|| "no candidate placement".into())
    }

    /// Mean regret (R* − achieved)/R* over the bases and noisy executions of the plans.
    pub fn regret<N: Network, L: Likelihood>(
        &self,
        env: &StackingEnv,
        belief: &Belief<'_, N, L>,
        rng: &mut ChaCha8Rng,
    ) -> Result<f64, MetricError> {
        Ok(self.evaluate(env, belief, rng)?.regret)
    }

    /// Plans on every base under `belief` and executes each plan `executions` times: the mean
    /// regret and how many of the executed towers fell.
    ///
    /// A fall has regret exactly 1, but regret 1 does not mean a fall: a tower that stands with
    /// zero overhang (the cautious plan when the centre of mass is unknown) also has regret 1,
    /// and noise can push a standing tower's regret above 1. Falls are therefore counted from
    /// the executions themselves.
    pub fn evaluate<N: Network, L: Likelihood>(
        &self,
        env: &StackingEnv,
        belief: &Belief<'_, N, L>,
        rng: &mut ChaCha8Rng,
    ) -> Result<TaskOutcome, MetricError> {
        let mut total = 0.0;
        let mut executions = 0;
        let mut falls = 0;
        for &base in &self.bases {
            let plan = self.plan(env, belief, base)?;
            let bottom = env.base(base);
            optimal_overhang(bottom, &env.new_block)?;
            for _ in 0..self.executions.max(1) {
                let out = execute_overhang(bottom, &env.new_block, plan.offset, env.noise_sd, rng)?;
                total += out.regret;
                executions += 1;
                falls += usize::from(!out.stood);
            }
        }
        Ok(TaskOutcome {
            regret: total / executions as f64,
            falls,
            executions,
        })
    }
}
