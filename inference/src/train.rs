//! The training phase (paper Algorithm 1): deep-ensemble maximum likelihood for θ and
//! mean-field Gaussian VI for every object's q(z⁽ᵏ⁾), with the correct minibatch ELBO.
//!
//! For member m with its own minibatch B_m and S reparameterised samples z = μ + σ ⊙ ε:
//!
//! * L_θm = (N/|B_m|) Σ_{t∈B_m} (1/S) Σ_s −log p(y_t | X_t, a_t, z_s, θ_m)
//! * L_z  = (1/M) Σ_m (N/|B_m|) Σ_{t∈B_m} (1/S) Σ_s −log p(y_t | …, z_s, θ_m) + KL(q(Z) ‖ p(Z))
//!
//! KL is analytic and *not* divided by the batch size. Network gradients come from the
//! adjoint pass ([`Network::vjp_batch`]); its input cotangents give ∂L/∂z, which the
//! reparameterisation maps to (μ, log σ); the KL gradient is taken by num-dual forward mode on
//! the generic terms of [`kl_diag_normal`](ofm_dsl::distributions::kl_diag_normal)
//! ([`kl_normal_term`]). Each member draws its own data order and noise from its own
//! RNG stream, so results are bit-identical for any thread count.
//!
//! The same engine with θ frozen and only one trainable object is VI adaptation
//! ([`TrainEngine::adaptation`]).

use crate::engine::{Engine, StepError, Telemetry};
use crate::optim::{Adam, AdamState, Optimizer, first_non_finite};
use crate::rng::EngineRng;
use nalgebra::{Const, U1};
use ofm_dsl::distributions::{DiagNormal, kl_normal_term};
use ofm_dsl::model::{DataError, Model, Transition};
use ofm_dsl::network::{Batch, BatchGrads, Network};
use ofm_dsl::outcome::Likelihood;
use ofm_dsl::scalar::{DualSVec64, log_sum_exp};
use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Mutex;

/// How θ and q(Z) are updated within a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// One pass computes both gradients at the current (θ, q); both are updated (the paper:
    /// "stochastic gradient ascent to optimize the joint ELBO directly").
    #[default]
    Joint,
    /// θ is updated first; q's gradient is then computed with the updated θ on the same
    /// minibatches (Algorithm 1's block-coordinate form). Costs two passes.
    BlockCoordinate,
}

/// Training settings. Defaults are the paper's throwing settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Minibatch size per member (default 16).
    pub batch_size: usize,
    /// Reparameterised latent samples per datum S (default 10).
    pub latent_samples: usize,
    /// Update schedule (default joint).
    pub schedule: Schedule,
    /// Optimiser for each member's θ (default Adam, lr 1e-3).
    pub theta_optimizer: Adam,
    /// Optimiser for q(Z) (default Adam, lr 1e-2).
    pub latent_optimizer: Adam,
    /// Whether θ is trained (false: θ frozen, VI over q only).
    pub train_theta: bool,
    /// Initial posterior scale of untrained objects (default 0.3 × prior scale).
    pub init_latent_scale: f64,
    /// Latent samples per datum for the validation predictive (default 8).
    pub validation_samples: usize,
    /// Seed of the run (data orders, noise).
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            batch_size: 16,
            latent_samples: 10,
            schedule: Schedule::Joint,
            theta_optimizer: Adam::with_lr(1e-3).expect("valid lr"),
            latent_optimizer: Adam::with_lr(1e-2).expect("valid lr"),
            train_theta: true,
            init_latent_scale: 0.3,
            validation_samples: 8,
            seed: 0,
        }
    }
}

/// Why a training engine could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A transition does not fit the model.
    #[error("training data: {0}")]
    Data(#[from] DataError),
    /// A validation transition does not fit the model.
    #[error("validation data: {0}")]
    ValidationData(DataError),
    /// No training data.
    #[error("no training data")]
    Empty,
    /// A setting is invalid.
    #[error("invalid setting {name}: {reason}")]
    Config {
        /// Setting.
        name: &'static str,
        /// Why.
        reason: String,
    },
    /// A state does not fit the engine (e.g. a checkpoint from another run).
    #[error("state does not fit the engine: {0}")]
    State(String),
    /// The training run failed (e.g. too many rejected steps).
    #[error("training run: {0}")]
    Run(String),
}

/// Transitions in network units, flattened for fast batch assembly.
#[derive(Clone, Debug, Default)]
pub struct Prepared {
    offsets: Vec<usize>,
    objects: Vec<usize>,
    globals: Vec<f64>,
    object_features: Vec<f64>,
    outcomes: Vec<f64>,
    g: usize,
    f: usize,
}

impl Prepared {
    /// Validates and normalises `data` for `model`; object ids must be `< n_objects`.
    pub fn new<N: Network, L: Likelihood>(
        model: &Model<N, L>,
        data: &[Transition],
        n_objects: usize,
    ) -> Result<Self, DataError> {
        let io = model.io();
        let mut p = Prepared {
            offsets: vec![0],
            g: io.globals,
            f: io.object_features,
            ..Default::default()
        };
        let norm = model.normalisation();
        for (i, t) in data.iter().enumerate() {
            model.check_transition(i, t, Some(n_objects))?;
            p.objects.extend_from_slice(&t.objects);
            p.offsets.push(p.objects.len());
            norm.globals.apply_rows(&t.globals, &mut p.globals);
            norm.objects
                .apply_rows(&t.object_features, &mut p.object_features);
            p.outcomes.push(model.outcome_to_model(t.outcome));
        }
        Ok(p)
    }
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.outcomes.len()
    }
    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.outcomes.is_empty()
    }
    fn objects_of(&self, t: usize) -> &[usize] {
        &self.objects[self.offsets[t]..self.offsets[t + 1]]
    }
    fn globals_of(&self, t: usize) -> &[f64] {
        &self.globals[t * self.g..(t + 1) * self.g]
    }
    fn features_of(&self, t: usize) -> &[f64] {
        &self.object_features[self.offsets[t] * self.f..self.offsets[t + 1] * self.f]
    }
}

/// One member's data loader: its own permutation of the data and its own RNG stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Loader {
    order: Vec<usize>,
    cursor: usize,
    /// Completed passes over the data.
    pub epoch: usize,
    rng: EngineRng,
}

impl Loader {
    fn new(n: usize, rng: EngineRng) -> Self {
        let mut l = Loader {
            order: (0..n).collect(),
            cursor: n,
            epoch: 0,
            rng,
        };
        l.reshuffle();
        l.epoch = 0;
        l
    }
    fn reshuffle(&mut self) {
        // Fisher–Yates with the loader's own stream.
        for i in (1..self.order.len()).rev() {
            let j = self.rng.random_range(0..=i);
            self.order.swap(i, j);
        }
        self.cursor = 0;
        self.epoch += 1;
    }
    fn next_batch(&mut self, size: usize, out: &mut Vec<usize>) {
        out.clear();
        while out.len() < size {
            if self.cursor == self.order.len() {
                self.reshuffle();
            }
            out.push(self.order[self.cursor]);
            self.cursor += 1;
        }
    }
}

/// Everything a training run changes: checkpointable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Each member's parameters θ_m.
    pub members: Vec<Vec<f64>>,
    /// q means, row-major `objects × latent_dim`.
    pub q_mean: Vec<f64>,
    /// q log standard deviations, same layout.
    pub q_log_std: Vec<f64>,
    /// Each member's optimiser state.
    pub theta_opt: Vec<AdamState>,
    /// q's optimiser state over `[q_mean, q_log_std]`.
    pub q_opt: AdamState,
    /// Each member's data loader.
    pub loaders: Vec<Loader>,
    /// Steps taken.
    pub step: usize,
}

impl TrainState {
    /// Object `k`'s posterior q(z_k).
    pub fn posterior(&self, k: usize, dim: usize) -> DiagNormal {
        let r = k * dim..(k + 1) * dim;
        DiagNormal::new(
            self.q_mean[r.clone()].to_vec(),
            self.q_log_std[r].iter().map(|s| s.exp()).collect(),
        )
        .expect("engine keeps q finite")
    }

    /// Sets object `k`'s q (a warm start); `q` must have the engine's latent dimension.
    pub fn set_posterior(&mut self, k: usize, q: &DiagNormal) {
        let d = q.dim();
        self.q_mean[k * d..(k + 1) * d].copy_from_slice(q.mean());
        for (dst, s) in self.q_log_std[k * d..(k + 1) * d].iter_mut().zip(q.std()) {
            *dst = s.ln();
        }
    }
}

/// What one training step reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainRecord {
    /// Mean over members of L_θm.
    pub loss_theta: f64,
    /// L_z: the members' mean expected NLL estimate plus KL.
    pub loss_z: f64,
    /// KL(q(Z) ‖ p(Z)) over trainable objects.
    pub kl: f64,
    /// Epochs completed by member 0's loader.
    pub epoch: usize,
}

impl Telemetry for TrainRecord {
    fn fields(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("loss_theta", self.loss_theta),
            ("loss_z", self.loss_z),
            ("kl", self.kl),
            ("epoch", self.epoch as f64),
        ]
    }
}

/// One member's minibatch, noise and pass results, kept between steps so that a step
/// allocates nothing.
#[derive(Debug, Default)]
struct MemberWork {
    /// The minibatch's data indices and the latent noise ε, drawn from the member's stream.
    batch_idx: Vec<usize>,
    eps: Vec<f64>,
    /// The network inputs (z = μ + σ ⊙ ε) and the adjoint's results.
    batch: Batch,
    grads: BatchGrads,
    /// Each row's outcome.
    ys: Vec<f64>,
    loss: f64,
    /// ∂(member's expected NLL)/∂μ, objects × L; the step divides it by the member count
    /// ([`MemberWork::divide_latent_grads`]).
    d_mean: Vec<f64>,
    /// ∂/∂log σ, likewise.
    d_log_std: Vec<f64>,
    /// The first non-finite entry of the θ gradient, if any.
    bad_theta: Option<(usize, f64)>,
    /// The member's parameters and optimiser state after this step's joint-schedule update,
    /// computed in the pass and swapped in only if the whole step is accepted.
    next_params: Vec<f64>,
    next_opt: AdamState,
}

impl MemberWork {
    /// Divides the latents' gradients by the number of members, whose mean the step takes:
    /// in the member's own task, so that the serial sum after the parallel region only adds
    /// (the same values as dividing there).
    fn divide_latent_grads(&mut self, members: usize) {
        let members = members as f64;
        for g in self.d_mean.iter_mut().chain(&mut self.d_log_std) {
            *g /= members;
        }
    }
}

/// The training-phase engine over a model, its data and its objects.
#[derive(Debug)]
pub struct TrainEngine<'a, N, L> {
    model: &'a Model<N, L>,
    data: Prepared,
    validation: Option<Prepared>,
    n_objects: usize,
    trainable: Vec<bool>,
    config: TrainConfig,
    /// One workspace per member (locked only by the thread running that member).
    work: Vec<Mutex<MemberWork>>,
    /// [`ROWS_PER_PASS`], which the tests lower.
    rows_per_pass: usize,
}

impl<'a, N: Network, L: Likelihood> TrainEngine<'a, N, L> {
    /// Trains θ and q(z_k) for objects `0..n_objects` on `data`.
    pub fn new(
        model: &'a Model<N, L>,
        data: &[Transition],
        n_objects: usize,
        config: TrainConfig,
    ) -> Result<Self, TrainError> {
        Self::with_trainable(model, data, vec![true; n_objects], config)
    }

    /// θ frozen; only object `new_object` has a trainable q, every other object keeps the
    /// model's posterior (so its latent is marginalised over q, not fixed). Full-batch by
    /// default: set `config.batch_size` to the data size or leave it larger.
    pub fn adaptation(
        model: &'a Model<N, L>,
        data: &[Transition],
        new_object: usize,
        mut config: TrainConfig,
    ) -> Result<Self, TrainError> {
        config.train_theta = false;
        let n_objects = model.posteriors().len().max(new_object + 1);
        let mut trainable = vec![false; n_objects];
        trainable[new_object] = true;
        Self::with_trainable(model, data, trainable, config)
    }

    fn with_trainable(
        model: &'a Model<N, L>,
        data: &[Transition],
        trainable: Vec<bool>,
        config: TrainConfig,
    ) -> Result<Self, TrainError> {
        if data.is_empty() {
            return Err(TrainError::Empty);
        }
        if config.batch_size == 0 {
            return Err(TrainError::Config {
                name: "batch_size",
                reason: "must be at least 1".into(),
            });
        }
        if config.latent_samples == 0 {
            return Err(TrainError::Config {
                name: "latent_samples",
                reason: "must be at least 1".into(),
            });
        }
        if !(config.init_latent_scale > 0.0 && config.init_latent_scale.is_finite()) {
            return Err(TrainError::Config {
                name: "init_latent_scale",
                reason: format!("{} is not positive and finite", config.init_latent_scale),
            });
        }
        let n_objects = trainable.len();
        let data = Prepared::new(model, data, n_objects)?;
        Ok(TrainEngine {
            model,
            data,
            validation: None,
            n_objects,
            trainable,
            config,
            work: (0..model.n_members()).map(|_| Mutex::default()).collect(),
            rows_per_pass: ROWS_PER_PASS,
        })
    }

    /// Held-out transitions (of the same objects) for early stopping on the negative mean
    /// log predictive density.
    pub fn with_validation(mut self, data: &[Transition]) -> Result<Self, TrainError> {
        self.validation = Some(
            Prepared::new(self.model, data, self.n_objects).map_err(TrainError::ValidationData)?,
        );
        Ok(self)
    }

    /// The settings.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// A fresh state, warm-started from the model: its member weights, and the model's
    /// posteriors for the objects it has (others start at the prior mean with
    /// `init_latent_scale` × prior scale).
    pub fn init_state(&self) -> TrainState {
        let d = self.model.latent_dim();
        let prior = self.model.prior();
        let mut q_mean = Vec::with_capacity(self.n_objects * d);
        let mut q_log_std = Vec::with_capacity(self.n_objects * d);
        for k in 0..self.n_objects {
            match self.model.posteriors().get(k) {
                Some(q) => {
                    q_mean.extend_from_slice(q.mean());
                    q_log_std.extend(q.std().iter().map(|s| s.ln()));
                }
                None => {
                    q_mean.extend_from_slice(prior.mean());
                    q_log_std.extend(
                        prior
                            .std()
                            .iter()
                            .map(|s| (s * self.config.init_latent_scale).ln()),
                    );
                }
            }
        }
        let members: Vec<Vec<f64>> = (0..self.model.n_members())
            .map(|m| self.model.member_params(m).to_vec())
            .collect();
        let n = self.data.len();
        TrainState {
            theta_opt: members
                .iter()
                .map(|p| self.config.theta_optimizer.init_state(p.len()))
                .collect(),
            q_opt: self.config.latent_optimizer.init_state(2 * q_mean.len()),
            loaders: (0..members.len())
                .map(|m| Loader::new(n, EngineRng::stream(self.config.seed, m as u64)))
                .collect(),
            members,
            q_mean,
            q_log_std,
            step: 0,
        }
    }

    /// Checks that a state (e.g. from a checkpoint) fits this engine.
    pub fn check_state(&self, s: &TrainState) -> Result<(), TrainError> {
        let m = self.model.n_members();
        let p = self.model.net().n_params();
        let q = self.n_objects * self.model.latent_dim();
        let ok = s.members.len() == m
            && s.members.iter().all(|v| v.len() == p)
            && s.theta_opt.len() == m
            && s.loaders.len() == m
            && s.loaders.iter().all(|l| l.order.len() == self.data.len())
            && s.q_mean.len() == q
            && s.q_log_std.len() == q;
        if ok {
            Ok(())
        } else {
            Err(TrainError::State(format!(
                "expected {m} members × {p} parameters, {q} latent values and {} data",
                self.data.len()
            )))
        }
    }

    /// The trained model: the state's member weights and the posteriors of all objects.
    pub fn finish(&self, state: &TrainState) -> Model<N, L> {
        let d = self.model.latent_dim();
        let mut model = self
            .model
            .clone()
            .with_members(state.members.clone())
            .expect("engine keeps member sizes");
        let posteriors = (0..self.n_objects).map(|k| state.posterior(k, d)).collect();
        model
            .set_posteriors(posteriors)
            .expect("engine keeps latent sizes");
        model
    }

    /// Runs one member's pass, forward + adjoint, on the minibatch and noise in `w`, with
    /// q's means and standard deviations `q_std`. A minibatch of more than [`ROWS_PER_PASS`]
    /// rows (a full-batch VI fit of a long history) runs a whole number of data points at a
    /// time, so that the pass's buffers stay the same size however much data there is; with θ
    /// frozen the adjoint skips dL/dθ.
    fn member_pass(&self, params: &[f64], q_mean: &[f64], q_std: &[f64], w: &mut MemberWork) {
        let s_count = self.config.latent_samples;
        let net = self.model.net();
        let outcome = self.model.outcome();
        let MemberWork {
            batch_idx,
            eps,
            batch,
            grads,
            ys,
            loss,
            d_mean,
            d_log_std,
            bad_theta,
            ..
        } = w;
        if batch.offsets.is_empty() {
            // First use: a defaulted batch has no sizes yet.
            *batch = Batch::for_dims(&net.io());
        }
        let scale = self.data.len() as f64 / batch_idx.len() as f64 / s_count as f64;
        let train_theta = self.config.train_theta;
        if train_theta {
            grads.reset_params(params.len());
        }
        *loss = 0.0;
        d_mean.clear();
        d_mean.resize(q_mean.len(), 0.0);
        d_log_std.clear();
        d_log_std.resize(q_mean.len(), 0.0);
        let mut eps_at = 0;
        for points in batch_idx.chunks((self.rows_per_pass / s_count).max(1)) {
            let pass_start = eps_at;
            eps_at += self.fill_rows(points, q_mean, q_std, &eps[pass_start..], batch, ys);
            grads.reset_inputs(batch);
            let cotangent = |out: &[f64], d_out: &mut [f64]| {
                *loss += -scale * outcome.log_likelihood_and_grad_rows(out, ys, d_out);
                d_out.iter_mut().for_each(|x| *x *= -scale);
            };
            if train_theta {
                net.vjp_batch(params, batch, cotangent, grads);
            } else {
                net.vjp_batch_inputs(params, batch, cotangent, grads);
            }
            self.scatter_latent_grads(points, q_std, &eps[pass_start..], grads, d_mean, d_log_std);
        }
        *bad_theta = if train_theta {
            first_non_finite(&grads.params)
        } else {
            None
        };
    }

    /// Writes the rows of `points` (each point's `latent_samples` rows in turn, its latents
    /// `z = μ + σ ⊙ ε` from the noise `eps` in the same order) into `batch` and their outcomes
    /// into `ys`, and returns how many noise values they used.
    ///
    /// The buffers are sized once and filled through slices: pushed a value at a time, each
    /// push reloaded its vector's length and capacity (the compiler cannot tell the vectors
    /// apart), which made this loop a tenth of a training step.
    fn fill_rows(
        &self,
        points: &[usize],
        q_mean: &[f64],
        q_std: &[f64],
        eps: &[f64],
        batch: &mut Batch,
        ys: &mut Vec<f64>,
    ) -> usize {
        let (d, s_count) = (self.model.latent_dim(), self.config.latent_samples);
        let (g, f) = (self.data.g, self.data.f);
        let data = &self.data;
        let objects: usize = points.iter().map(|&t| data.objects_of(t).len()).sum();
        let rows = points.len() * s_count;
        // Every value is overwritten below, so the buffers are only resized (which keeps
        // their allocations and, at a training step's fixed sizes, writes nothing).
        ys.resize(rows, 0.0);
        batch.globals.resize(rows * g, 0.0);
        batch.objects.resize(objects * s_count * f, 0.0);
        batch.latents.resize(objects * s_count * d, 0.0);
        batch.offsets.resize(rows + 1, 0);
        batch.offsets[0] = 0;
        let (mut ys_rest, mut globals_rest) = (&mut ys[..], &mut batch.globals[..]);
        let (mut features_rest, mut latents_rest) =
            (&mut batch.objects[..], &mut batch.latents[..]);
        let (mut offsets_rest, mut eps_rest) = (&mut batch.offsets[1..], eps);
        let mut end = 0;
        for &t in points {
            let objs = data.objects_of(t);
            let (globals, features) = (data.globals_of(t), data.features_of(t));
            let latent_len = objs.len() * d;
            ys_rest = fill_next(ys_rest, s_count, |ys| ys.fill(data.outcomes[t]));
            globals_rest = fill_next(globals_rest, s_count * g, |out| repeat_row(out, globals));
            features_rest = fill_next(features_rest, s_count * features.len(), |out| {
                repeat_row(out, features)
            });
            let (eps_t, rest) = eps_rest.split_at(s_count * latent_len);
            eps_rest = rest;
            latents_rest = fill_next(latents_rest, s_count * latent_len, |out| {
                // An object's block in every row in turn, its μ and σ taken once; slices of
                // length d, so that the loop over coordinates checks no bounds.
                for (at, &k) in (0..).step_by(d.max(1)).zip(objs) {
                    let (mean, std) = (&q_mean[k * d..][..d], &q_std[k * d..][..d]);
                    for row in (at..out.len()).step_by(latent_len.max(1)) {
                        let (z, e) = (&mut out[row..][..d], &eps_t[row..][..d]);
                        for i in 0..d {
                            z[i] = mean[i] + std[i] * e[i];
                        }
                    }
                }
            });
            offsets_rest = fill_next(offsets_rest, s_count, |offsets| {
                for offset in offsets {
                    end += objs.len();
                    *offset = end;
                }
            });
        }
        eps.len() - eps_rest.len()
    }

    /// Adds the latents' gradients of the rows [`fill_rows`](Self::fill_rows) wrote for
    /// `points` into `d_mean` and `d_log_std` (through `z = μ + σ ⊙ ε`), row by row in the
    /// order the rows were written.
    fn scatter_latent_grads(
        &self,
        points: &[usize],
        q_std: &[f64],
        eps: &[f64],
        grads: &BatchGrads,
        d_mean: &mut [f64],
        d_log_std: &mut [f64],
    ) {
        let (d, s_count) = (self.model.latent_dim(), self.config.latent_samples);
        let (mut dz_rest, mut eps_rest) = (&grads.latents[..], eps);
        for &t in points {
            let objs = self.data.objects_of(t);
            let latent_len = objs.len() * d;
            let len = s_count * latent_len;
            let ((dz_t, dz_next), (eps_t, eps_next)) =
                (dz_rest.split_at(len), eps_rest.split_at(len));
            (dz_rest, eps_rest) = (dz_next, eps_next);
            for row in (0..len).step_by(latent_len.max(1)) {
                for (at, &k) in (row..).step_by(d.max(1)).zip(objs) {
                    let (dz, e) = (&dz_t[at..][..d], &eps_t[at..][..d]);
                    let (d_mean, d_log_std) =
                        (&mut d_mean[k * d..][..d], &mut d_log_std[k * d..][..d]);
                    let std = &q_std[k * d..][..d];
                    for i in 0..d {
                        d_mean[i] += dz[i];
                        d_log_std[i] += dz[i] * std[i] * e[i];
                    }
                }
            }
        }
    }

    /// Draws the member's next minibatch and noise from its loader into `w` and runs its pass.
    fn draw_and_pass(
        &self,
        loader: &mut Loader,
        params: &[f64],
        q_mean: &[f64],
        q_std: &[f64],
        w: &mut MemberWork,
    ) {
        self.draw_noise(loader, &mut w.batch_idx, &mut w.eps);
        self.member_pass(params, q_mean, q_std, w);
    }

    /// KL(q ‖ p) of trainable objects and its gradient w.r.t. (μ, log σ), by forward mode.
    ///
    /// The KL is a sum of one term per coordinate ([`kl_normal_term`]), so one pass per
    /// coordinate with its two directions gives the whole gradient: an exponential and a
    /// logarithm per coordinate, where 2d passes over each object's sum took 2d² of each. This
    /// runs between the members' parallel region and the update, with one thread working.
    fn kl_and_grad(&self, state: &TrainState, d_mean: &mut [f64], d_log_std: &mut [f64]) -> f64 {
        let d = self.model.latent_dim();
        let (prior_mean, prior_std) = (self.model.prior().mean(), self.model.prior().std());
        let mut kl = 0.0;
        for k in (0..self.n_objects).filter(|&k| self.trainable[k]) {
            // Summed from zero in coordinate order, as `kl_diag_normal` sums an object's terms.
            let mut object_kl = 0.0;
            for i in 0..d {
                let j = k * d + i;
                let mean = DualSVec64::<2>::from_re(state.q_mean[j]).derivative(0);
                let log_std = DualSVec64::<2>::from_re(state.q_log_std[j]).derivative(1);
                let term = kl_normal_term(mean, log_std, prior_mean[i], prior_std[i]);
                let grad = term.eps.unwrap_generic(Const::<2>, U1);
                object_kl += term.re;
                d_mean[j] += grad[0];
                d_log_std[j] += grad[1];
            }
            kl += object_kl;
        }
        kl
    }

    fn draw_noise(&self, loader: &mut Loader, batch_idx: &mut Vec<usize>, eps: &mut Vec<f64>) {
        loader.next_batch(self.config.batch_size.min(self.data.len()), batch_idx);
        let d = self.model.latent_dim();
        let n: usize = batch_idx
            .iter()
            .map(|&t| self.data.objects_of(t).len() * d)
            .sum::<usize>()
            * self.config.latent_samples;
        eps.clear();
        eps.extend((0..n).map(|_| -> f64 { StandardNormal.sample(&mut loader.rng) }));
    }

    /// Negative mean log predictive density of the validation data (mixture over members ×
    /// `validation_samples` draws of each q, with a fixed seed so the metric is a deterministic
    /// function of the state). The data run 1024 points at a time, drawing in the same order,
    /// so memory stays bounded however large the validation set.
    pub fn validation_nlpd(&self, state: &TrainState) -> Option<f64> {
        self.validation_nlpd_in_chunks(state, VALIDATION_CHUNK)
    }

    fn validation_nlpd_in_chunks(&self, state: &TrainState, chunk: usize) -> Option<f64> {
        let val = self.validation.as_ref()?;
        let d = self.model.latent_dim();
        let s_count = self.config.validation_samples.max(1);
        let net = self.model.net();
        let n_out = net.io().outputs;
        let outcome = self.model.outcome();
        let mut rng = EngineRng::stream(self.config.seed, u64::MAX);
        let m = state.members.len();
        let log_k = ((m * s_count) as f64).ln();
        let jac = if outcome.is_continuous() {
            self.model.normalisation().log_outcome_scale()
        } else {
            0.0
        };
        let mut batch = Batch::for_dims(&net.io());
        let (mut z, mut out, mut lps) = (Vec::new(), Vec::new(), Vec::new());
        let mut total = 0.0;
        for start in (0..val.len()).step_by(chunk) {
            let points = start..(start + chunk).min(val.len());
            batch.clear();
            for t in points.clone() {
                for _ in 0..s_count {
                    z.clear();
                    for &k in val.objects_of(t) {
                        for j in 0..d {
                            let i = k * d + j;
                            let e: f64 = StandardNormal.sample(&mut rng);
                            z.push(state.q_mean[i] + state.q_log_std[i].exp() * e);
                        }
                    }
                    batch.push_objects(
                        val.globals_of(t),
                        val.features_of(t),
                        &z,
                        val.objects_of(t).len(),
                    );
                }
            }
            // Per point, its m × s_count log densities, member by member.
            lps.clear();
            lps.resize(points.len() * m * s_count, 0.0);
            for (member, params) in state.members.iter().enumerate() {
                net.forward_batch(params, &batch, &mut out);
                for (r, o) in out.chunks_exact(n_out).enumerate() {
                    let (p, sample) = (r / s_count, r % s_count);
                    let y = val.outcomes[points.start + p];
                    lps[(p * m + member) * s_count + sample] = outcome.log_likelihood::<f64>(o, y);
                }
            }
            for v in lps.chunks_exact(m * s_count) {
                total += log_sum_exp(v) - log_k - jac;
            }
        }
        Some(-total / val.len() as f64)
    }
}

/// Validation points per pass of [`TrainEngine::validation_nlpd`].
const VALIDATION_CHUNK: usize = 1024;

/// Hands `f` the first `n` elements of `rest` and returns the others.
fn fill_next<T>(rest: &mut [T], n: usize, f: impl FnOnce(&mut [T])) -> &mut [T] {
    let (head, tail) = rest.split_at_mut(n);
    f(head);
    tail
}

/// Fills `out` with copies of `row`, element by element: the rows are a few values, for which
/// `copy_from_slice`'s call to `memcpy` costs more than the copy.
#[inline]
fn repeat_row(out: &mut [f64], row: &[f64]) {
    if row.is_empty() {
        return;
    }
    for chunk in out.chunks_exact_mut(row.len()) {
        for (o, &v) in chunk.iter_mut().zip(row) {
            *o = v;
        }
    }
}

/// The most rows (data points × latent samples) one member pass hands the network at once,
/// unless a single data point's samples are more. A training step's minibatch (16 × 10 rows by
/// default) stays within one pass, so its sums run as before; a full-batch VI fit of a long
/// history runs in several.
pub const ROWS_PER_PASS: usize = 2048;

impl<N: Network, L: Likelihood> Engine for TrainEngine<'_, N, L> {
    type State = TrainState;
    type Record = TrainRecord;

    fn step(&self, state: &mut TrainState) -> Result<TrainRecord, StepError> {
        let m_count = state.members.len();
        let lock = |m: usize| self.work[m].lock().expect("a member pass panicked");
        // σ of every object, once: the same values the per-sample exponentials would give.
        let q_std: Vec<f64> = state.q_log_std.iter().map(|s| s.exp()).collect();
        // Every member draws its batch and noise from its own stream (advanced even if the
        // step is rejected, so a retry sees fresh randomness).
        {
            let TrainState {
                members,
                q_mean,
                loaders,
                theta_opt,
                ..
            } = &mut *state;
            // Under the joint schedule each member's θ update needs only its own gradient, so
            // it is computed here, in the same parallel region as the pass.
            let update_in_pass = self.config.train_theta && self.config.schedule == Schedule::Joint;
            loaders.par_iter_mut().enumerate().for_each(|(m, loader)| {
                let mut w = lock(m);
                self.draw_and_pass(loader, &members[m], q_mean, &q_std, &mut w);
                w.divide_latent_grads(m_count);
                if update_in_pass && w.loss.is_finite() && w.bad_theta.is_none() {
                    let w = &mut *w;
                    self.config.theta_optimizer.step_into(
                        &theta_opt[m],
                        &members[m],
                        &w.grads.params,
                        &mut w.next_opt,
                        &mut w.next_params,
                    );
                }
            });
        }
        let mut loss_sum = 0.0;
        for m in 0..m_count {
            let w = lock(m);
            if !w.loss.is_finite() {
                return Err(StepError::non_finite(format!("member {m} loss"), w.loss));
            }
            if let Some((i, v)) = w.bad_theta {
                return Err(StepError::non_finite(
                    format!("member {m} gradient[{i}]"),
                    v,
                ));
            }
            loss_sum += w.loss;
        }
        let loss_theta = loss_sum / m_count as f64;
        // Block-coordinate: θ is stepped (on copies, committed only if the step is accepted)
        // and the latent gradient recomputed with the new θ on the same minibatches.
        let updated_theta = match self.config.schedule {
            Schedule::BlockCoordinate if self.config.train_theta => {
                let mut members = state.members.clone();
                let mut opts = state.theta_opt.clone();
                members
                    .par_iter_mut()
                    .zip(opts.par_iter_mut())
                    .enumerate()
                    .for_each(|(m, (params, opt))| {
                        let mut w = lock(m);
                        self.config
                            .theta_optimizer
                            .step(opt, params, &w.grads.params);
                        self.member_pass(params, &state.q_mean, &q_std, &mut w);
                        w.divide_latent_grads(m_count);
                    });
                Some((members, opts))
            }
            _ => None,
        };
        let n_q = state.q_mean.len();
        let mut grad = vec![0.0; 2 * n_q];
        let (gm, gs) = grad.split_at_mut(n_q);
        let mut loss_z = 0.0;
        for m in 0..m_count {
            let w = lock(m);
            // (Each member's gradients were divided by the member count in its task.)
            gm.iter_mut().zip(&w.d_mean).for_each(|(g, &d)| *g += d);
            gs.iter_mut().zip(&w.d_log_std).for_each(|(g, &d)| *g += d);
            loss_z += w.loss / m_count as f64;
        }
        let kl = self.kl_and_grad(state, gm, gs);
        let d = self.model.latent_dim().max(1);
        for k in 0..self.n_objects {
            if !self.trainable[k] {
                gm[k * d..(k + 1) * d].iter_mut().for_each(|g| *g = 0.0);
                gs[k * d..(k + 1) * d].iter_mut().for_each(|g| *g = 0.0);
            }
        }
        if let Some((i, v)) = first_non_finite(&grad) {
            let object = (i % n_q) / d;
            return Err(StepError::non_finite(
                format!("object {object} latent gradient"),
                v,
            ));
        }
        let loss_z = loss_z + kl;
        // All checks passed: apply.
        if let Some((members, opts)) = updated_theta {
            state.members = members;
            state.theta_opt = opts;
        } else if self.config.train_theta {
            for m in 0..m_count {
                let mut w = lock(m);
                std::mem::swap(&mut state.members[m], &mut w.next_params);
                std::mem::swap(&mut state.theta_opt[m], &mut w.next_opt);
            }
        }
        if n_q > 0 {
            let mut q: Vec<f64> = state
                .q_mean
                .iter()
                .chain(&state.q_log_std)
                .copied()
                .collect();
            self.config
                .latent_optimizer
                .step(&mut state.q_opt, &mut q, &grad);
            state.q_mean.copy_from_slice(&q[..n_q]);
            state.q_log_std.copy_from_slice(&q[n_q..]);
        }
        state.step += 1;
        Ok(TrainRecord {
            loss_theta,
            loss_z,
            kl,
            epoch: state.loaders[0].epoch,
        })
    }

    fn validate(&self, state: &TrainState) -> Option<f64> {
        self.validation_nlpd(state)
    }
}

/// Trains `model` on `data` (objects `0..n_objects`) for `steps` steps of `config` and returns
/// the trained model (weights and per-object posteriors). A convenience over
/// [`TrainEngine`] + [`Runner`](crate::engine::Runner) for callers that need no observers.
pub fn train<N: Network, L: Likelihood>(
    model: &Model<N, L>,
    data: &[Transition],
    n_objects: usize,
    config: TrainConfig,
    steps: u64,
) -> Result<Model<N, L>, TrainError> {
    let engine = TrainEngine::new(model, data, n_objects, config)?;
    let report = crate::engine::Runner::new(&engine)
        .max_steps(steps)
        .run(engine.init_state())
        .map_err(|e| TrainError::Run(e.to_string()))?;
    Ok(engine.finish(&report.state))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ofm_dsl::prelude::*;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Three members of `net` over a 2-d latent and one observed input.
    fn small_model<N: Network>(net: N) -> Model<N, Gaussian> {
        Model::builder()
            .objects(Latents::per_object(2))
            .observed(Features::new(&["a"]))
            .dynamics(Ensemble::of(3, net))
            .outcome(Gaussian::heteroscedastic().min_scale(0.1))
            .seed(5)
            .build()
            .unwrap()
    }

    /// 40 transitions, ten of each of four objects.
    fn four_objects() -> Vec<Transition> {
        (0..40)
            .map(|i| Transition {
                objects: vec![i % 4],
                object_features: vec![],
                globals: vec![(i as f64 * 0.37).sin()],
                outcome: (i as f64 * 0.11).cos(),
            })
            .collect()
    }

    /// The validation metric does not depend on how many points a pass takes: the draws run in
    /// the same order and each point's mixture sees the same densities. Per-row network outputs
    /// do not depend on the batch around them beyond rounding, hence the 1e-12 relative.
    #[test]
    fn validation_nlpd_does_not_depend_on_the_chunk_size() {
        let model = small_model(Mlp::new([8]).reinject_latents());
        let data = four_objects();
        let engine = TrainEngine::new(&model, &data[..20], 4, TrainConfig::default())
            .unwrap()
            .with_validation(&data[20..])
            .unwrap();
        let mut state = engine.init_state();
        for _ in 0..5 {
            engine.step(&mut state).unwrap();
        }
        let whole = engine.validation_nlpd_in_chunks(&state, 20).unwrap();
        assert!(whole.is_finite());
        for chunk in [1, 3, 7, VALIDATION_CHUNK] {
            let got = engine.validation_nlpd_in_chunks(&state, chunk).unwrap();
            assert!(
                (got - whole).abs() <= 1e-12 * whole.abs().max(1.0),
                "chunk {chunk}: {got} vs {whole}"
            );
        }
        assert_eq!(engine.validation_nlpd(&state), Some(whole));
    }

    /// An MLP that records the largest batch its adjoint passes were handed and how many of
    /// them computed dL/dθ.
    #[derive(Clone, Debug)]
    struct Recording {
        net: Mlp,
        largest: Arc<AtomicUsize>,
        full_adjoints: Arc<AtomicUsize>,
    }

    impl Network for Recording {
        fn io(&self) -> IoDims {
            self.net.io()
        }
        fn bind(&mut self, model: &IoDims) -> Result<(), ofm_dsl::network::BindError> {
            self.net.bind(model)
        }
        fn layout(&self) -> ofm_dsl::network::ParamLayout {
            self.net.layout()
        }
        fn init<R: rand::Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
            self.net.init(rng)
        }
        fn forward<D: ofm_dsl::scalar::Scalar>(
            &self,
            params: &[D],
            sample: &ofm_dsl::network::Sample<'_, D>,
        ) -> Vec<D> {
            self.net.forward(params, sample)
        }
        fn vjp_batch<F>(&self, params: &[f64], batch: &Batch, cotangent: F, grads: &mut BatchGrads)
        where
            F: FnMut(&[f64], &mut [f64]),
        {
            self.largest.fetch_max(batch.len(), Ordering::Relaxed);
            self.full_adjoints.fetch_add(1, Ordering::Relaxed);
            self.net.vjp_batch(params, batch, cotangent, grads)
        }
        fn vjp_batch_inputs<F>(
            &self,
            params: &[f64],
            batch: &Batch,
            cotangent: F,
            grads: &mut BatchGrads,
        ) where
            F: FnMut(&[f64], &mut [f64]),
        {
            self.largest.fetch_max(batch.len(), Ordering::Relaxed);
            self.net.vjp_batch_inputs(params, batch, cotangent, grads)
        }
    }

    /// A member pass over more rows than [`ROWS_PER_PASS`] runs whole data points at a time
    /// and gives what one pass over all of them gives: the latents' gradients add up in the
    /// same order (the same bits: a row's adjoint does not depend on the batch around it), the
    /// loss and θ's gradient are sums split differently (1e-12 relative). With θ frozen the
    /// adjoint never computes dL/dθ.
    #[test]
    fn member_passes_run_bounded_batches_with_the_one_pass_results() {
        let largest = Arc::new(AtomicUsize::new(0));
        let full_adjoints = Arc::new(AtomicUsize::new(0));
        let net = Recording {
            net: Mlp::new([8]).reinject_latents(),
            largest: largest.clone(),
            full_adjoints: full_adjoints.clone(),
        };
        let model = small_model(net);
        let data = four_objects();
        let close = |a: &[f64], b: &[f64], what: &str| {
            for (x, y) in a.iter().zip(b) {
                assert!(
                    (x - y).abs() <= 1e-12 * y.abs().max(1.0),
                    "{what}: {x} vs {y}"
                );
            }
        };
        let adaptation = TrainConfig {
            batch_size: usize::MAX,
            latent_samples: 16,
            ..TrainConfig::default()
        };
        let training = TrainConfig {
            batch_size: usize::MAX,
            ..TrainConfig::default()
        };
        for (frozen, config) in [(true, adaptation), (false, training)] {
            let engine = |rows: usize| {
                let mut e = if frozen {
                    TrainEngine::adaptation(&model, &data, 3, config.clone())
                } else {
                    TrainEngine::new(&model, &data, 4, config.clone())
                }
                .unwrap();
                e.rows_per_pass = rows;
                e
            };
            let (one_pass, bounded) = (engine(usize::MAX), engine(3 * config.latent_samples + 1));
            let (mut a, mut b) = (one_pass.init_state(), bounded.init_state());
            largest.store(0, Ordering::Relaxed);
            full_adjoints.store(0, Ordering::Relaxed);
            for _ in 0..4 {
                let (ra, rb) = (
                    one_pass.step(&mut a).unwrap(),
                    bounded.step(&mut b).unwrap(),
                );
                close(
                    &[rb.loss_theta, rb.loss_z],
                    &[ra.loss_theta, ra.loss_z],
                    "loss",
                );
                if frozen {
                    assert_eq!(b.q_mean, a.q_mean);
                    assert_eq!(b.q_log_std, a.q_log_std);
                } else {
                    close(&b.q_mean, &a.q_mean, "q mean");
                    close(&b.q_log_std, &a.q_log_std, "q log std");
                    for (pb, pa) in b.members.iter().zip(&a.members) {
                        close(pb, pa, "θ");
                    }
                }
            }
            // The one-pass engine handed over all 40 points' rows; the bounded one, 3 points.
            assert_eq!(largest.load(Ordering::Relaxed), 40 * config.latent_samples);
            let seen_full = full_adjoints.load(Ordering::Relaxed);
            largest.store(0, Ordering::Relaxed);
            bounded.step(&mut b).unwrap();
            assert_eq!(largest.load(Ordering::Relaxed), 3 * config.latent_samples);
            if frozen {
                assert_eq!(seen_full, 0, "θ frozen: no adjoint computed dL/dθ");
            } else {
                assert!(seen_full > 0);
            }
        }
    }

    /// The member pass's loss and latent gradients equal forward-mode differentiation (num-dual)
    /// of the member's reparameterised loss `−scale Σ_rows ln p(y | f(x, μ + e^ρ ⊙ ε))` at the
    /// pass's own noise, on transitions of two objects with per-object features, one of them
    /// naming the same object twice and one drawn twice into the minibatch: the rows are laid out
    /// as the network reads them and each gradient goes back to its object. Tolerance 1e-10
    /// relative: the adjoint and forward mode round the same `f64` operations differently.
    #[test]
    fn member_pass_latent_gradients_equal_forward_mode() {
        use ofm_dsl::scalar::{Dual64, DualNum};
        let model = Model::builder()
            .objects(Latents::per_object(2))
            .observed(
                Features::per_object(&["w"])
                    .with_globals(&["a"])
                    .objects(ObjectCount::Exactly(2)),
            )
            .dynamics(Ensemble::of(2, Mlp::new([8]).reinject_latents()))
            .outcome(Gaussian::heteroscedastic().min_scale(0.1))
            .seed(7)
            .build()
            .unwrap();
        let data: Vec<Transition> = (0..12)
            .map(|i| Transition {
                objects: if i == 5 {
                    vec![1, 1]
                } else {
                    vec![i % 3, (i + 1) % 3]
                },
                object_features: vec![(i as f64 * 0.3).sin(), (i as f64 * 0.7).cos()],
                globals: vec![(i as f64 * 0.37).sin()],
                outcome: (i as f64 * 0.11).cos(),
            })
            .collect();
        let config = TrainConfig {
            latent_samples: 3,
            ..TrainConfig::default()
        };
        let engine = TrainEngine::new(&model, &data, 3, config).unwrap();
        let state = engine.init_state();
        let (d, s_count) = (2, 3);
        let q_mean: Vec<f64> = (0..6).map(|j| 0.3 * j as f64 - 0.5).collect();
        let q_log_std: Vec<f64> = (0..6).map(|j| -0.2 - 0.1 * j as f64).collect();
        let q_std: Vec<f64> = q_log_std.iter().map(|s| s.exp()).collect();
        let points = vec![0, 5, 7, 5];
        let eps: Vec<f64> = (0..points.len() * s_count * 2 * d)
            .map(|i| (i as f64 * 0.91).sin() * 1.5)
            .collect();
        let mut w = MemberWork {
            batch_idx: points.clone(),
            eps: eps.clone(),
            ..MemberWork::default()
        };
        let params = &state.members[1];
        engine.member_pass(params, &q_mean, &q_std, &mut w);

        // The loss with dual parts in one direction: μ_j (`false`) or ρ_j (`true`).
        let scale = data.len() as f64 / points.len() as f64 / s_count as f64;
        let duals = |v: &[f64]| v.iter().map(|&x| Dual64::from(x)).collect::<Vec<_>>();
        let loss = |direction: Option<(usize, bool)>| {
            let theta = duals(params);
            let mut total = Dual64::from(0.0);
            let mut at = 0;
            for &t in &points {
                let objs = engine.data.objects_of(t);
                let (globals, features) = (
                    duals(engine.data.globals_of(t)),
                    duals(engine.data.features_of(t)),
                );
                for _ in 0..s_count {
                    let mut latents = Vec::new();
                    for &k in objs {
                        for j in k * d..(k + 1) * d {
                            let tangent = |log_std| f64::from(direction == Some((j, log_std)));
                            let mean = Dual64::new(q_mean[j], tangent(false));
                            let log_std = Dual64::new(q_log_std[j], tangent(true));
                            latents.push(mean + log_std.exp() * eps[at]);
                            at += 1;
                        }
                    }
                    let sample = Sample {
                        globals: &globals,
                        objects: &features,
                        latents: &latents,
                        n_objects: objs.len(),
                    };
                    let out = model.net().forward(&theta, &sample);
                    total -= model
                        .outcome()
                        .log_likelihood(&out, engine.data.outcomes[t])
                        * scale;
                }
            }
            assert_eq!(at, eps.len(), "the oracle used every noise value");
            total
        };
        let close = |a: f64, b: f64, what: &str| {
            assert!(
                (a - b).abs() <= 1e-10 * b.abs().max(1.0),
                "{what}: pass {a}, forward mode {b}"
            );
        };
        close(w.loss, loss(None).re, "loss");
        for j in 0..6 {
            close(
                w.d_mean[j],
                loss(Some((j, false))).eps,
                &format!("∂/∂μ[{j}]"),
            );
            close(
                w.d_log_std[j],
                loss(Some((j, true))).eps,
                &format!("∂/∂ρ[{j}]"),
            );
        }
        // Every object was in the batch, so no gradient is zero.
        assert!(w.d_mean.iter().chain(&w.d_log_std).all(|&g| g != 0.0));
    }

    /// The KL and its gradient, one forward pass per coordinate, equal forward mode on the
    /// whole [`kl_diag_normal`](ofm_dsl::distributions::kl_diag_normal) (2d passes per object,
    /// as the engine took them before) bit for bit, and the closed form ∂/∂μ = (μ − m₀)/s₀²,
    /// ∂/∂ρ = e^{2ρ}/s₀² − 1 to within 1e-12 (rounding of a few operations on values of
    /// order 10); objects whose q is not trainable add nothing.
    #[test]
    fn kl_gradient_per_coordinate_equals_forward_mode_on_the_whole_sum() {
        use ofm_dsl::distributions::kl_diag_normal;
        use ofm_dsl::scalar::Dual64;
        let (prior_mean, prior_std) = (vec![0.5, -1.0, 0.0], vec![2.0, 0.3, 1.0]);
        let model = Model::builder()
            .objects(
                Latents::per_object(3)
                    .prior(Prior::diagonal(prior_mean.clone(), prior_std.clone())),
            )
            .observed(Features::new(&["a"]))
            .dynamics(Ensemble::of(2, Mlp::new([4])))
            .outcome(Gaussian::heteroscedastic().min_scale(0.1))
            .seed(5)
            .build()
            .unwrap();
        let data = four_objects();
        let engine = TrainEngine::new(&model, &data, 4, TrainConfig::default()).unwrap();
        let mut state = engine.init_state();
        for (i, (m, s)) in state
            .q_mean
            .iter_mut()
            .zip(&mut state.q_log_std)
            .enumerate()
        {
            *m = (i as f64 * 0.7).sin() * 3.0;
            *s = (i as f64 * 0.3).cos() - 0.5;
        }
        let n_q = state.q_mean.len();
        let (mut gm, mut gs) = (vec![0.0; n_q], vec![0.0; n_q]);
        let kl = engine.kl_and_grad(&state, &mut gm, &mut gs);

        let mut expected_kl = 0.0;
        for k in 0..4 {
            let r = k * 3..(k + 1) * 3;
            let mut mean: Vec<Dual64> = state.q_mean[r.clone()].iter().map(|&x| x.into()).collect();
            let mut log_std: Vec<Dual64> = state.q_log_std[r.clone()]
                .iter()
                .map(|&x| x.into())
                .collect();
            expected_kl += kl_diag_normal(&mean, &log_std, model.prior()).re;
            for i in 0..3 {
                mean[i].eps = 1.0;
                let by_mean = kl_diag_normal(&mean, &log_std, model.prior()).eps;
                mean[i].eps = 0.0;
                log_std[i].eps = 1.0;
                let by_log_std = kl_diag_normal(&mean, &log_std, model.prior()).eps;
                log_std[i].eps = 0.0;
                let j = k * 3 + i;
                assert_eq!(
                    gm[j].to_bits(),
                    by_mean.to_bits(),
                    "∂/∂μ of object {k}[{i}]"
                );
                assert_eq!(
                    gs[j].to_bits(),
                    by_log_std.to_bits(),
                    "∂/∂ρ of object {k}[{i}]"
                );
                let var_ratio = (2.0 * state.q_log_std[j]).exp() / (prior_std[i] * prior_std[i]);
                let closed_mean = (state.q_mean[j] - prior_mean[i]) / (prior_std[i] * prior_std[i]);
                assert!((gm[j] - closed_mean).abs() <= 1e-12 * closed_mean.abs().max(1.0));
                assert!((gs[j] - (var_ratio - 1.0)).abs() <= 1e-12 * var_ratio.max(1.0));
            }
        }
        assert_eq!(kl.to_bits(), expected_kl.to_bits());

        // Adapting object 3 alone: the other objects' coordinates stay untouched.
        let adapting = TrainEngine::adaptation(&model, &data, 3, TrainConfig::default()).unwrap();
        let (mut adapt_mean, mut adapt_log_std) = (vec![0.0; n_q], vec![0.0; n_q]);
        let kl_3 = adapting.kl_and_grad(&state, &mut adapt_mean, &mut adapt_log_std);
        assert!(
            adapt_mean[..9]
                .iter()
                .chain(&adapt_log_std[..9])
                .all(|&g| g == 0.0)
        );
        assert_eq!(adapt_mean[9..], gm[9..]);
        assert_eq!(adapt_log_std[9..], gs[9..]);
        let r = 9..12;
        let only_3 = kl_diag_normal(&state.q_mean[r.clone()], &state.q_log_std[r], model.prior());
        assert_eq!(kl_3.to_bits(), only_3.to_bits());
    }
}
