//! The configurations of `ofm reproduce`: the paper-scale default and `--quick`.

use serde::{Deserialize, Serialize};

/// The throwing experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ThrowingSetup {
    /// Training balls.
    pub balls: usize,
    /// Random throws per training ball.
    pub throws_per_ball: usize,
    /// Ensemble members M.
    pub members: usize,
    /// Training steps (each: every member one minibatch).
    pub train_steps: u64,
    /// Minibatch per member.
    pub batch_size: usize,
    /// Latent samples per datum during training.
    pub latent_samples: usize,
    /// SMC particles during adaptation.
    pub particles: usize,
    /// Weighted points a belief keeps for acquisition and planning.
    pub belief_points: usize,
    /// Candidate experiments per acquisition.
    pub candidates: usize,
    /// Goal distances per RMSE evaluation.
    pub goals: usize,
    /// Candidate throws the goal planner chooses among.
    pub plan_candidates: usize,
}

/// The stacking experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StackingSetup {
    /// Training blocks.
    pub blocks: usize,
    /// Training towers.
    pub towers: usize,
    /// Ensemble members M.
    pub members: usize,
    /// Training steps.
    pub train_steps: u64,
    /// Minibatch per member.
    pub batch_size: usize,
    /// Latent samples per datum during training.
    pub latent_samples: usize,
    /// SMC particles during adaptation.
    pub particles: usize,
    /// Weighted points a belief keeps for acquisition and planning.
    pub belief_points: usize,
    /// Candidate experiments per acquisition.
    pub candidates: usize,
    /// Base blocks the overhang task is evaluated on (regret averaged).
    pub bases: usize,
    /// Noisy executions per planned tower.
    pub executions: usize,
    /// Overhang planner grid (x, y).
    pub grid: (usize, usize),
}

/// Everything that determines a reproduction's results.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReproduceConfig {
    /// Runs per strategy.
    pub runs: usize,
    /// Acquisitions per run.
    pub budget: usize,
    /// Master seed.
    pub seed: u64,
    /// Throwing settings.
    pub throwing: ThrowingSetup,
    /// Stacking settings.
    pub stacking: StackingSetup,
}

impl ReproduceConfig {
    /// The paper-scale configuration (20 runs, 50 stacking blocks × 2500 towers).
    pub fn full(runs: usize, seed: u64) -> Self {
        ReproduceConfig {
            runs,
            budget: 20,
            seed,
            throwing: ThrowingSetup {
                balls: 50,
                throws_per_ball: 50,
                members: 10,
                train_steps: 8000,
                batch_size: 16,
                latent_samples: 10,
                particles: 1000,
                belief_points: 64,
                candidates: 100,
                goals: 20,
                plan_candidates: 200,
            },
            stacking: StackingSetup {
                blocks: 50,
                towers: 2500,
                members: 7,
                train_steps: 6000,
                batch_size: 16,
                latent_samples: 4,
                particles: 1000,
                belief_points: 128,
                candidates: 100,
                bases: 2,
                executions: 5,
                grid: (30, 3),
            },
        }
    }

    /// A reduced configuration that still shows the effects, for a ≤ 10-minute run.
    pub fn quick(runs: usize, seed: u64) -> Self {
        let mut c = Self::full(runs, seed);
        c.throwing = ThrowingSetup {
            balls: 25,
            throws_per_ball: 40,
            train_steps: 3000,
            particles: 500,
            belief_points: 32,
            candidates: 50,
            goals: 10,
            plan_candidates: 100,
            ..c.throwing
        };
        // The paper's training set (50 blocks × 2500 towers), ensemble size (M = 7) and the
        // full run's training length (so quick and full share one cached training phase).
        // With 25 blocks × 1000 towers, M = 5 and 2500 steps the latent space did not
        // generalise to new blocks: the ensemble's test towers fell 10.8 % of the time (single
        // network 16.0 %) and information gain trailed the no-latent baseline. Training is
        // cheap next to the adaptation runs (~1.5 min on one core).
        c.stacking = StackingSetup {
            blocks: 50,
            towers: 2500,
            members: 7,
            train_steps: 6000,
            particles: 500,
            belief_points: 128,
            candidates: 50,
            bases: 1,
            executions: 5,
            grid: (25, 3),
            ..c.stacking
        };
        c
    }

    /// A tiny configuration for tests (seconds).
    pub fn tiny(runs: usize, seed: u64) -> Self {
        let mut c = Self::quick(runs, seed);
        c.budget = 3;
        c.throwing = ThrowingSetup {
            balls: 4,
            throws_per_ball: 10,
            members: 2,
            train_steps: 20,
            particles: 64,
            belief_points: 8,
            candidates: 6,
            goals: 3,
            plan_candidates: 8,
            ..c.throwing
        };
        c.stacking = StackingSetup {
            blocks: 6,
            towers: 20,
            members: 2,
            train_steps: 20,
            particles: 64,
            belief_points: 8,
            candidates: 6,
            grid: (5, 1),
            executions: 2,
            ..c.stacking
        };
        c
    }
}
