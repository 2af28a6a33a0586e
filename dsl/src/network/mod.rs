//! Networks generic over the scalar, batched over samples, with exact reverse-mode gradients.
//!
//! A network maps one transition — global features (e.g. the action), the observed features of
//! each object involved, and each object's latent vector — to the outcome head's inputs. Every
//! network implements [`Network::forward`] once, generic over [`Scalar`]; built-in layers also
//! provide a batched `f64` path and an adjoint pass ([`Network::vjp_batch`]) that return
//! gradients with respect to parameters *and* inputs. A user network that only implements the
//! generic forward pass still trains: the default `vjp_batch` uses chunked forward mode (exact,
//! slower).

use crate::scalar::Scalar;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::fmt::Debug;
use std::ops::Range;

/// How many objects one transition involves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectCount {
    /// Always exactly this many (the throwing MLP sees one ball).
    Exactly(usize),
    /// Any number in `min..=max` (the stacking network sees towers of 2–5 blocks).
    Between {
        /// Fewest objects.
        min: usize,
        /// Most objects.
        max: usize,
    },
}

impl ObjectCount {
    /// Whether `n` objects are allowed.
    pub fn admits(&self, n: usize) -> bool {
        match *self {
            ObjectCount::Exactly(k) => n == k,
            ObjectCount::Between { min, max } => (min..=max).contains(&n),
        }
    }
    /// The largest admissible count.
    pub fn max(&self) -> usize {
        match *self {
            ObjectCount::Exactly(k) => k,
            ObjectCount::Between { max, .. } => max,
        }
    }
}

/// Sizes of a network's inputs and outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct IoDims {
    /// Per-transition features (e.g. the action).
    pub globals: usize,
    /// Observed features per object.
    pub object_features: usize,
    /// Latent dimension per object.
    pub latent: usize,
    /// How many objects a transition involves.
    pub objects: ObjectCount,
    /// Network outputs (what the outcome head consumes).
    pub outputs: usize,
}

/// A network's dimensions disagree with the model around it.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BindError {
    /// A dimension the network declares differs from the model's.
    #[error("network expects {what} = {network}, the model has {model}")]
    Mismatch {
        /// Which dimension.
        what: &'static str,
        /// What the network declares.
        network: usize,
        /// What the model has.
        model: usize,
    },
    /// The network cannot take the model's object counts.
    #[error("network takes objects {network:?}, the model has {model:?}")]
    ObjectCount {
        /// What the network takes.
        network: ObjectCount,
        /// What the model declares.
        model: ObjectCount,
    },
    /// The architecture's own configuration is invalid (e.g. a zero-width layer).
    #[error("invalid architecture: {0}")]
    Invalid(String),
}

/// One transition's input, over any scalar. `objects` is row-major `n_objects × object_features`,
/// `latents` is row-major `n_objects × latent`; objects are listed in the transition's order
/// (for towers: bottom to top).
#[derive(Clone, Copy, Debug)]
pub struct Sample<'a, D> {
    /// Per-transition features.
    pub globals: &'a [D],
    /// Observed features of each object, row-major.
    pub objects: &'a [D],
    /// Latent of each object, row-major.
    pub latents: &'a [D],
    /// Number of objects.
    pub n_objects: usize,
}

/// A batch of samples in `f64`, stored flat so layers run as matrix products.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Batch {
    globals_dim: usize,
    object_dim: usize,
    latent_dim: usize,
    /// `len × globals_dim`, row-major.
    pub globals: Vec<f64>,
    /// `total_objects × object_dim`, row-major.
    pub objects: Vec<f64>,
    /// `total_objects × latent_dim`, row-major.
    pub latents: Vec<f64>,
    /// `offsets[i]..offsets[i+1]` are sample i's objects; length `len + 1`.
    pub offsets: Vec<usize>,
}

impl Batch {
    /// An empty batch for inputs of these sizes.
    pub fn new(globals_dim: usize, object_dim: usize, latent_dim: usize) -> Self {
        Batch {
            globals_dim,
            object_dim,
            latent_dim,
            globals: Vec::new(),
            objects: Vec::new(),
            latents: Vec::new(),
            offsets: vec![0],
        }
    }

    /// An empty batch sized for `dims`.
    pub fn for_dims(dims: &IoDims) -> Self {
        Self::new(dims.globals, dims.object_features, dims.latent)
    }

    /// Removes all samples, keeping the allocations.
    pub fn clear(&mut self) {
        self.globals.clear();
        self.objects.clear();
        self.latents.clear();
        self.offsets.clear();
        self.offsets.push(0);
    }

    /// Appends one sample, inferring its object count from the latent (or feature) widths.
    /// Use [`Batch::push_objects`] when both widths are zero. Panics if the slice lengths are
    /// inconsistent with the batch's sizes (a programming error: user data is validated
    /// before it reaches a batch).
    pub fn push(&mut self, globals: &[f64], objects: &[f64], latents: &[f64]) {
        let n = latents
            .len()
            .checked_div(self.latent_dim)
            .or_else(|| objects.len().checked_div(self.object_dim))
            .unwrap_or(0);
        self.push_objects(globals, objects, latents, n);
    }

    /// Appends one sample of `n_objects` objects. Panics on inconsistent lengths.
    pub fn push_objects(
        &mut self,
        globals: &[f64],
        objects: &[f64],
        latents: &[f64],
        n_objects: usize,
    ) {
        assert_eq!(globals.len(), self.globals_dim, "globals length");
        assert_eq!(objects.len(), n_objects * self.object_dim, "objects length");
        assert_eq!(latents.len(), n_objects * self.latent_dim, "latents length");
        self.globals.extend_from_slice(globals);
        self.objects.extend_from_slice(objects);
        self.latents.extend_from_slice(latents);
        let last = *self.offsets.last().expect("offsets start with 0");
        self.offsets.push(last + n_objects);
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Whether the batch holds no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total number of objects over all samples.
    pub fn total_objects(&self) -> usize {
        *self.offsets.last().expect("offsets start with 0")
    }

    /// Global-feature width.
    pub fn globals_dim(&self) -> usize {
        self.globals_dim
    }
    /// Per-object feature width.
    pub fn object_dim(&self) -> usize {
        self.object_dim
    }
    /// Per-object latent width.
    pub fn latent_dim(&self) -> usize {
        self.latent_dim
    }

    /// Sample `i` as a borrowed [`Sample`].
    pub fn sample(&self, i: usize) -> Sample<'_, f64> {
        let (a, b) = (self.offsets[i], self.offsets[i + 1]);
        Sample {
            globals: &self.globals[i * self.globals_dim..(i + 1) * self.globals_dim],
            objects: &self.objects[a * self.object_dim..b * self.object_dim],
            latents: &self.latents[a * self.latent_dim..b * self.latent_dim],
            n_objects: b - a,
        }
    }
}

/// The run of latents over which a network's grid pass may share work between nearby latents:
/// the MLP's pass with a ReLU first layer classifies that layer's rows over each run of this
/// many latents (from the first) and skips the rows that keep their sign over the run, so a
/// caller that orders its latents into compact runs of this length (an SMC cloud in locality
/// order) saves the most. The outputs do not depend on the order beyond rounding.
pub const LATENT_CHUNK: usize = 64;

/// The most (context, latent) pairs the default [`Network::forward_latent_grid`] hands one
/// [`Network::forward_batch`]: enough that a pass's fixed costs are spread thin, few enough
/// that its buffers stay small (an SMC update of the stacking network meets grids of 256
/// particles × tens of observations).
pub const GRID_PAIRS_PER_PASS: usize = 1024;

/// Every pairing of one varying object's latent vectors with a set of contexts — the inputs of
/// an SMC likelihood, where each particle `z_p` meets every past observation `t`.
///
/// Context `t` is sample `t` of `contexts`; the objects at positions `slots[t]` of that sample
/// take the varying latent (their latent rows in `contexts` are ignored), the others keep theirs.
/// Pair `(t, p)` is context `t` with `z_p` (row `p` of `latents`, row-major `n_latents × d`).
/// Passes over a grid panic if `slots` does not hold one list per context or names a position
/// beyond a context's objects (a programming error: the engines build grids from validated
/// data).
#[derive(Clone, Copy, Debug)]
pub struct LatentGrid<'a> {
    /// One sample per context.
    pub contexts: &'a Batch,
    /// Per context, the object positions that take the varying latent.
    pub slots: &'a [Vec<usize>],
    /// The varying latents, row-major `n_latents × latent_dim`.
    pub latents: &'a [f64],
}

impl LatentGrid<'_> {
    /// Number of varying latent vectors.
    pub fn n_latents(&self) -> usize {
        self.latents
            .len()
            .checked_div(self.contexts.latent_dim())
            .unwrap_or(0)
    }

    /// Number of (context, latent) pairs.
    pub fn len(&self) -> usize {
        self.contexts.len() * self.n_latents()
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every pair as one batch: sample `t·n_latents + p` is context `t` with `z_p`.
    pub fn to_batch(&self) -> Batch {
        let c = self.contexts;
        let mut batch = Batch::new(c.globals_dim(), c.object_dim(), c.latent_dim());
        self.pairs_into(0..self.len(), &mut batch);
        batch
    }

    /// Pairs `pairs` (numbered as in [`to_batch`](LatentGrid::to_batch)) as the samples of
    /// `batch`, which is cleared first and keeps its allocations.
    pub fn pairs_into(&self, pairs: Range<usize>, batch: &mut Batch) {
        let c = self.contexts;
        let d = c.latent_dim();
        assert_eq!(
            self.slots.len(),
            c.len(),
            "LatentGrid: one slot list per context"
        );
        assert!(pairs.end <= self.len(), "LatentGrid: pairs beyond the grid");
        batch.clear();
        let n = self.n_latents();
        let mut latents = Vec::new();
        for r in pairs {
            let (sample, z) = (c.sample(r / n), &self.latents[(r % n) * d..(r % n + 1) * d]);
            latents.clear();
            latents.extend_from_slice(sample.latents);
            for &s in &self.slots[r / n] {
                latents[s * d..(s + 1) * d].copy_from_slice(z);
            }
            batch.push_objects(sample.globals, sample.objects, &latents, sample.n_objects);
        }
    }
}

/// Gradients of a scalar loss with respect to everything a batch touched.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchGrads {
    /// dL/dθ, accumulated (summed over the batch); length `n_params`.
    pub params: Vec<f64>,
    /// dL/d(latents), same layout as [`Batch::latents`].
    pub latents: Vec<f64>,
    /// dL/d(globals), same layout as [`Batch::globals`].
    pub globals: Vec<f64>,
    /// dL/d(object features), same layout as [`Batch::objects`].
    pub objects: Vec<f64>,
}

impl BatchGrads {
    /// Zeroed gradients for a network with `n_params` parameters and this batch.
    pub fn zeros(n_params: usize, batch: &Batch) -> Self {
        BatchGrads {
            params: vec![0.0; n_params],
            latents: vec![0.0; batch.latents.len()],
            globals: vec![0.0; batch.globals.len()],
            objects: vec![0.0; batch.objects.len()],
        }
    }

    /// Resizes for `batch` and zeroes everything, keeping allocations.
    pub fn reset(&mut self, n_params: usize, batch: &Batch) {
        self.reset_params(n_params);
        self.reset_inputs(batch);
    }

    /// Resizes the parameter gradient to `n_params` and zeroes it, leaving the input gradients
    /// as they are.
    pub fn reset_params(&mut self, n_params: usize) {
        zero_resized(&mut self.params, n_params);
    }

    /// Resizes the input gradients for `batch` and zeroes them, leaving `params` as it is (so
    /// that parameter gradients can accumulate over several batches).
    pub fn reset_inputs(&mut self, batch: &Batch) {
        zero_resized(&mut self.latents, batch.latents.len());
        zero_resized(&mut self.globals, batch.globals.len());
        zero_resized(&mut self.objects, batch.objects.len());
    }
}

fn zero_resized(v: &mut Vec<f64>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

/// A named block of a flat parameter vector (a weight matrix or a bias).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamBlock {
    /// E.g. `"layer0.weight"`.
    pub name: String,
    /// Offset into the flat vector.
    pub offset: usize,
    /// `(rows, cols)`; a bias is `(n, 1)`.
    pub shape: (usize, usize),
}

impl ParamBlock {
    /// Number of scalars in the block.
    pub fn len(&self) -> usize {
        self.shape.0 * self.shape.1
    }
    /// Whether the block is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The block's range in the flat vector.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// The named blocks of a network's flat parameter vector, in order.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamLayout {
    /// Blocks in order; contiguous from offset 0.
    pub blocks: Vec<ParamBlock>,
}

impl ParamLayout {
    /// Appends a block and returns its offset.
    pub fn push(&mut self, name: impl Into<String>, rows: usize, cols: usize) -> usize {
        let offset = self.len();
        self.blocks.push(ParamBlock {
            name: name.into(),
            offset,
            shape: (rows, cols),
        });
        offset
    }
    /// Total number of parameters.
    pub fn len(&self) -> usize {
        self.blocks.last().map_or(0, |b| b.offset + b.len())
    }
    /// Whether there are no parameters.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The block named `name`.
    pub fn get(&self, name: &str) -> Option<&ParamBlock> {
        self.blocks.iter().find(|b| b.name == name)
    }
}

/// A network: a generic forward pass plus (optionally fast) batched gradients.
///
/// Implement [`io`](Network::io), [`layout`](Network::layout), [`init`](Network::init) and
/// [`forward`](Network::forward); the batched methods have exact defaults.
pub trait Network: Clone + Debug + Send + Sync {
    /// Input and output sizes.
    fn io(&self) -> IoDims;

    /// Fits the network to the model's dimensions. Built-in architectures fill in their input
    /// and output widths here; the default checks that [`io`](Network::io) already agrees.
    fn bind(&mut self, model: &IoDims) -> Result<(), BindError> {
        check_io(&self.io(), model)
    }

    /// The named blocks of the flat parameter vector.
    fn layout(&self) -> ParamLayout;

    /// Number of parameters.
    fn n_params(&self) -> usize {
        self.layout().len()
    }

    /// Fresh parameters drawn from `rng`.
    fn init<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64>;

    /// The network's outputs for one sample, over any scalar.
    fn forward<D: Scalar>(&self, params: &[D], sample: &Sample<'_, D>) -> Vec<D>;

    /// Outputs for a whole batch, row-major `batch.len() × outputs`, written into `out`.
    fn forward_batch(&self, params: &[f64], batch: &Batch, out: &mut Vec<f64>) {
        out.clear();
        for i in 0..batch.len() {
            out.extend(self.forward(params, &batch.sample(i)));
        }
    }

    /// Outputs at every pair of `grid`, *output-major*: output `j` of pair `r` at
    /// `out[j·pairs + r]`, where pair `r = t·n_latents + p` is context `t` with latent `p` (the
    /// row order of [`LatentGrid::to_batch`]). Each output is one contiguous run over the
    /// pairs, as a vectorised likelihood reads it
    /// ([`Likelihood::log_mean_likelihood_rows`](crate::outcome::Likelihood::log_mean_likelihood_rows)).
    ///
    /// The default runs [`forward_batch`](Network::forward_batch) on runs of at most
    /// [`GRID_PAIRS_PER_PASS`] pairs and transposes each into place, so that a pass's buffers
    /// (a thread's scratch keeps its largest) stay the same size however large the grid. The MLP
    /// overrides it to compute each layer's context-only and latent-only terms once rather than
    /// once per pair, and to skip the ReLUs that do not change sign over the grid's latents.
    fn forward_latent_grid(&self, params: &[f64], grid: &LatentGrid<'_>, out: &mut Vec<f64>) {
        let (pairs, outputs) = (grid.len(), self.io().outputs);
        out.clear();
        out.resize(pairs * outputs, 0.0);
        if outputs == 0 {
            return;
        }
        let c = grid.contexts;
        let mut batch = Batch::new(c.globals_dim(), c.object_dim(), c.latent_dim());
        let mut by_pair = Vec::new();
        for start in (0..pairs).step_by(GRID_PAIRS_PER_PASS) {
            let end = (start + GRID_PAIRS_PER_PASS).min(pairs);
            grid.pairs_into(start..end, &mut batch);
            self.forward_batch(params, &batch, &mut by_pair);
            for (r, row) in (start..end).zip(by_pair.chunks_exact(outputs)) {
                for (j, &v) in row.iter().enumerate() {
                    out[j * pairs + r] = v;
                }
            }
        }
    }

    /// The precision of the network's forward-only passes: a caller that reads
    /// [`forward_latent_grid_f32`](Network::forward_latent_grid_f32) when it is `F32` loses
    /// nothing the pass had not already rounded away. `F64` unless the network says otherwise.
    fn grid_precision(&self) -> Precision {
        Precision::F64
    }

    /// [`forward_latent_grid`](Network::forward_latent_grid) with the outputs in `f32`, in the
    /// same layout. A network whose forward passes run in `f32` (see
    /// [`grid_precision`](Network::grid_precision)) writes them without widening, so that a
    /// likelihood can read them in `f32`
    /// ([`Likelihood::log_mean_likelihood_rows_f32`](crate::outcome::Likelihood::log_mean_likelihood_rows_f32));
    /// the default rounds the `f64` pass's outputs.
    fn forward_latent_grid_f32(&self, params: &[f64], grid: &LatentGrid<'_>, out: &mut Vec<f32>) {
        let mut wide = Vec::new();
        self.forward_latent_grid(params, grid, &mut wide);
        out.clear();
        out.extend(wide.iter().map(|&v| v as f32));
    }

    /// Reverse pass. Computes the batch's outputs, asks `cotangent(outputs, d_outputs)` for
    /// dL/d(outputs) (`d_outputs` arrives zeroed, same layout as `outputs`), then *adds*
    /// dL/dθ into `grads.params` and *writes* dL/d(inputs) into the other fields of `grads`
    /// (which must be sized for the batch, e.g. by [`BatchGrads::reset`]).
    ///
    /// The default is exact chunked forward mode over the generic
    /// [`forward`](Network::forward); built-in layers override it with an adjoint pass.
    fn vjp_batch<F>(&self, params: &[f64], batch: &Batch, cotangent: F, grads: &mut BatchGrads)
    where
        F: FnMut(&[f64], &mut [f64]),
    {
        crate::network::fallback::vjp_by_forward_mode(self, params, batch, cotangent, grads)
    }

    /// [`vjp_batch`](Network::vjp_batch) for the inputs only: writes dL/d(inputs) into `grads`,
    /// the same values `vjp_batch` writes, and leaves `grads.params` alone (it may be empty).
    /// For passes with θ frozen (adapting a new object by VI, MALA's gradient over a history),
    /// which would throw dL/dθ away.
    ///
    /// The default runs `vjp_batch` into a zeroed parameter gradient of its own; the built-in
    /// networks override it to skip the weight-gradient products.
    fn vjp_batch_inputs<F>(
        &self,
        params: &[f64],
        batch: &Batch,
        cotangent: F,
        grads: &mut BatchGrads,
    ) where
        F: FnMut(&[f64], &mut [f64]),
    {
        let kept = std::mem::replace(&mut grads.params, vec![0.0; self.n_params()]);
        self.vjp_batch(params, batch, cotangent, grads);
        grads.params = kept;
    }
}

/// Checks that a network's declared sizes equal the model's.
pub fn check_io(network: &IoDims, model: &IoDims) -> Result<(), BindError> {
    let pairs = [
        ("globals", network.globals, model.globals),
        (
            "object_features",
            network.object_features,
            model.object_features,
        ),
        ("latent", network.latent, model.latent),
        ("outputs", network.outputs, model.outputs),
    ];
    for (what, n, m) in pairs {
        if n != m {
            return Err(BindError::Mismatch {
                what,
                network: n,
                model: m,
            });
        }
    }
    if network.objects != model.objects {
        return Err(BindError::ObjectCount {
            network: network.objects,
            model: model.objects,
        });
    }
    Ok(())
}

/// The floating-point precision of a network's batched passes. An [`Mlp`] sets it
/// separately for forward-only passes (predictions, likelihoods inside SMC, acquisition scores)
/// and for passes with gradients (training, VI, MALA, design refinement); both default to
/// `f64`, which keeps the adjoint exact.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// In `f64` (the default).
    #[default]
    F64,
    /// In `f32` — about twice the multiply–add rate — with inputs and parameters rounded to
    /// `f32` (relative error ~1e-7 per value); outputs and gradients are returned as `f64`,
    /// except a grid pass's outputs asked for in `f32`
    /// ([`Network::forward_latent_grid_f32`]), which the SMC target's mixture reads unwidened.
    F32,
}

pub mod activation;
mod aligned;
pub mod architecture;
mod blocked;
pub mod dense;
pub mod ensemble;
pub mod fallback;
mod fold;
pub mod graph;
mod kernel;
pub mod mlp;

pub use activation::Activation;
pub use architecture::Architecture;
pub use dense::Dense;
pub use ensemble::{Ensemble, member_rng};
pub use graph::{GraphNet, Relation};
pub use mlp::Mlp;
