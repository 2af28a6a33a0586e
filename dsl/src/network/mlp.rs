//! A multilayer perceptron over a fixed number of objects, optionally re-injecting the latents
//! before every layer (the throwing network).

use super::activation::Activation;
use super::aligned::Aligned;
use super::blocked::{self, Epilogue};
use super::dense::{Dense, Layer, Stack, Tape};
use super::fold::{self, FoldedSecondLayer, FusedOutput, TwoLayers};
use super::kernel::{self, Real};
use super::{
    Batch, BatchGrads, BindError, IoDims, LATENT_CHUNK, LatentGrid, Network, ObjectCount,
    ParamLayout, Precision, Sample,
};
use crate::scalar::Scalar;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::cell::Cell;

/// A multilayer perceptron.
///
/// The first layer reads `[globals, every object's features, every object's latent]` (objects
/// in the transition's order, each block flattened row by row); with
/// [`reinject_latents`](Mlp::reinject_latents) every later layer reads
/// `[previous hidden layer, every object's latent]`. Hidden layers use the configured
/// activation (default ReLU); the output layer is linear. The number of objects is fixed
/// (`ObjectCount::Exactly(k)`); for variable object counts use
/// [`GraphNet`](super::graph::GraphNet).
///
/// Input and output widths come from the model when it [binds](Network::bind) the network, so
/// `Mlp::new([16, 64])` needs no dimensions up front. The throwing network — two globals, one
/// ball with a 2-d latent, two outputs — has layers 4 → 16, 18 → 64, 66 → 2:
///
/// ```
/// use ofm_dsl::network::{IoDims, Network, ObjectCount, mlp::Mlp};
/// let mut net = Mlp::new([16, 64]).relu().reinject_latents();
/// net.bind(&IoDims { globals: 2, object_features: 0, latent: 2,
///                    objects: ObjectCount::Exactly(1), outputs: 2 })?;
/// assert_eq!(net.n_params(), (4 * 16 + 16) + (18 * 64 + 64) + (66 * 2 + 2));
/// # Ok::<(), ofm_dsl::network::BindError>(())
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[must_use]
pub struct Mlp {
    hidden: Vec<usize>,
    #[serde(default)]
    activation: Activation,
    #[serde(default)]
    reinject_latents: bool,
    /// Precision of forward-only passes.
    #[serde(default)]
    forward_precision: Precision,
    /// Precision of passes with gradients.
    #[serde(default)]
    gradient_precision: Precision,
    /// The model's dimensions, once bound.
    #[serde(default)]
    dims: Option<IoDims>,
}

impl Mlp {
    /// An MLP with these hidden-layer widths (possibly none: a single linear layer), ReLU
    /// activations and no latent re-injection, not yet bound to a model.
    pub fn new(hidden: impl IntoIterator<Item = usize>) -> Self {
        Mlp {
            hidden: hidden.into_iter().collect(),
            activation: Activation::Relu,
            reinject_latents: false,
            forward_precision: Precision::F64,
            gradient_precision: Precision::F64,
            dims: None,
        }
    }

    /// Sets the precision of forward-only passes (default [`Precision::F64`]).
    pub fn forward_precision(self, forward_precision: Precision) -> Self {
        Mlp {
            forward_precision,
            ..self
        }
    }

    /// Sets the precision of passes with gradients (training, VI, MALA, design refinement;
    /// default [`Precision::F64`], which keeps the adjoint exact). In `f32` the forward and
    /// adjoint products run in `f32` and the parameter gradient is accumulated into the
    /// caller's `f64` vector, as mixed-precision frameworks do.
    pub fn gradient_precision(self, gradient_precision: Precision) -> Self {
        Mlp {
            gradient_precision,
            ..self
        }
    }

    /// The precision of forward-only passes.
    pub fn precision(&self) -> Precision {
        self.forward_precision
    }

    /// The precision of passes with gradients.
    pub fn precision_of_gradients(&self) -> Precision {
        self.gradient_precision
    }

    /// Sets the hidden layers' activation.
    pub fn activation(self, activation: Activation) -> Self {
        Mlp { activation, ..self }
    }

    /// Shorthand for `.activation(Activation::Relu)` (the default).
    pub fn relu(self) -> Self {
        self.activation(Activation::Relu)
    }

    /// Shorthand for `.activation(Activation::Tanh)`.
    pub fn tanh(self) -> Self {
        self.activation(Activation::Tanh)
    }

    /// Concatenates the objects' latents to the input of every layer after the first.
    pub fn reinject_latents(self) -> Self {
        Mlp {
            reinject_latents: true,
            ..self
        }
    }

    /// Hidden-layer widths.
    pub fn hidden(&self) -> &[usize] {
        &self.hidden
    }

    /// The hidden layers' activation.
    pub fn nonlinearity(&self) -> Activation {
        self.activation
    }

    /// Whether the latents are re-injected before every layer.
    pub fn reinjects_latents(&self) -> bool {
        self.reinject_latents
    }

    /// The model dimensions the network is bound to, if any.
    pub fn dims(&self) -> Option<&IoDims> {
        self.dims.as_ref()
    }

    /// Scalars one sample's batched pass stores: every layer's input and output. A pass over
    /// `n` samples holds about `n` times this (the adjoint as much again), which is what
    /// callers bound before allocating a large batch.
    pub fn tape_values(&self) -> usize {
        self.layers()
            .iter()
            .map(|l| l.dense.inputs + l.dense.outputs)
            .sum()
    }

    /// `(objects, latent rows re-injected into later layers, first layer's input width)`.
    fn shape(&self) -> (usize, usize, usize) {
        let d = self.io();
        let k = d.objects.max();
        let extra = if self.reinject_latents {
            k * d.latent
        } else {
            0
        };
        (k, extra, d.globals + k * (d.object_features + d.latent))
    }

    /// The layers with their parameter offsets.
    fn layers(&self) -> Vec<Layer> {
        let (_, extra, in0) = self.shape();
        let outputs = self.io().outputs;
        let mut layers = Vec::with_capacity(self.hidden.len() + 1);
        let mut offset = 0;
        let mut inputs = in0;
        for (i, &w) in self.hidden.iter().chain([&outputs]).enumerate() {
            let last = i == self.hidden.len();
            let dense = Dense::new(inputs, w);
            layers.push(Layer {
                dense,
                offset,
                act: if last {
                    Activation::Identity
                } else {
                    self.activation
                },
            });
            offset += dense.n_params();
            inputs = w + extra;
        }
        layers
    }
}

/// Reusable buffers of the batched passes (one set per thread; see [`with_scratch`]).
#[derive(Debug, Default)]
struct Scratch {
    /// The parameters rounded to `f32`, for the passes in `f32`.
    params32: Vec<f32>,
    /// The `f32` adjoint's parameter gradient, added into the caller's `f64` one.
    dparams32: Vec<f32>,
    batch: PassScratch<f64>,
    batch32: PassScratch<f32>,
    grid: GridScratch<f64>,
    grid32: GridScratch<f32>,
}

/// Buffers of the batched forward and adjoint passes in `T` ([`Mlp::adjoint`]).
#[derive(Debug, Default)]
struct PassScratch<T> {
    tape: Tape<T>,
    extra: Aligned<T>,
    /// Outputs and their cotangents, sample-major, as the callback sees them.
    out: Aligned<f64>,
    dout: Aligned<f64>,
    /// The output cotangent, feature-major.
    g: Aligned<T>,
    /// Cotangents of the first layer's input and of the re-injected rows.
    dx0: Aligned<T>,
    dextra: Aligned<T>,
}

/// One layer's context and latent terms in a latent-grid pass.
#[derive(Debug, Default)]
struct GridTerms<T> {
    /// The context term (bias included), `width × n_contexts`.
    context: Aligned<T>,
    /// The latent term per object slot, then per context with several varying slots their
    /// sum, then a zero block; each block `width × n_latents`.
    latent: Aligned<T>,
}

/// Buffers of the latent-grid pass ([`Mlp::grid_pass`]).
#[derive(Debug, Default)]
struct GridScratch<T> {
    /// Context inputs with the varying slots zeroed, feature-major `in0 × n_contexts`.
    contexts: Aligned<T>,
    /// The varying latents, feature-major `d × n_latents`.
    latents: Aligned<T>,
    /// Each layer's parts of the pre-activation that depend on the context or the latent only.
    terms: Vec<GridTerms<T>>,
    /// Hidden layers at one context, ping-pong, `width × n_latents`.
    hidden: Aligned<T>,
    next: Aligned<T>,
    /// The second layer with the first layer's settled ReLUs folded away.
    fold: FoldedSecondLayer<T>,
    /// The first two layers' context terms context-major (`n_contexts × width`), for the fold.
    context_major: [Vec<T>; 2],
}

thread_local! {
    // Boxed, so that taking it moves a pointer rather than the buffers' headers (1.6 kB,
    // moved twice per call, showed in profiles of the SMC update).
    static SCRATCH: Cell<Option<Box<Scratch>>> = const { Cell::new(None) };
}

/// Runs `f` with this thread's scratch buffers. They are moved out for the duration, so a
/// re-entrant call (e.g. from inside a cotangent callback) just gets fresh buffers.
fn with_scratch<T>(f: impl FnOnce(&mut Scratch) -> T) -> T {
    let mut s = SCRATCH.take().unwrap_or_default();
    let r = f(&mut s);
    SCRATCH.set(Some(s));
    r
}

impl Mlp {
    /// Batched forward into `tape` (feature-major, in `T`); `extra` receives the re-injected
    /// rows. Returns the layers.
    fn forward_tape<T: Real>(
        &self,
        params: &[T],
        batch: &Batch,
        tape: &mut Tape<T>,
        extra_rows: &mut Aligned<T>,
        for_adjoint: bool,
    ) -> Vec<Layer> {
        let d = self.io();
        let (k, extra, in0) = self.shape();
        let n = batch.len();
        debug_assert!(self.dims.is_some(), "Mlp used before binding");
        debug_assert_eq!(batch.total_objects(), n * k, "Mlp batch object count");
        let layers = self.layers();
        let (g, kf, kl) = (d.globals, k * d.object_features, k * d.latent);
        let x0 = tape.input(&layers, in0, n);
        transpose_into(n, g, &batch.globals, &mut x0[..g * n]);
        transpose_into(n, kf, &batch.objects, &mut x0[g * n..(g + kf) * n]);
        transpose_into(n, kl, &batch.latents, &mut x0[(g + kf) * n..in0 * n]);
        extra_rows.clear();
        if extra > 0 {
            extra_rows.extend_from_slice(&x0[(g + kf) * n..in0 * n]);
        }
        Stack {
            layers: &layers,
            extra_rows: extra,
        }
        .forward(params, extra_rows, tape, for_adjoint);
        layers
    }
}

impl Mlp {
    /// The outputs at every pair of `grid`, output-major (`outputs × pairs`) into `out`.
    ///
    /// Layer `l`'s pre-activation at pair `(t, p)` is `W_h·h(t, p) + c(t) + d(p)`: the weights
    /// on the previous hidden layer times its value, plus a context term `c` (bias and the
    /// fixed objects' inputs) and a latent term `d` (the weights on the varying slots times
    /// `z_p`). Only the first is per pair, so the first layer needs no per-pair product at all
    /// and later layers multiply the hidden width only. The context terms are computed once per
    /// call, the latent terms and the per-pair part once per run of [`LATENT_CHUNK`] latents.
    fn grid_pass<T: Real, O: Real>(
        &self,
        params: &[T],
        grid: &LatentGrid<'_>,
        s: &mut GridScratch<T>,
        out: &mut [O],
    ) {
        let io = self.io();
        let (k, extra, in0) = self.shape();
        let d = io.latent;
        let (g, kf, kl) = (io.globals, k * io.object_features, k * d);
        let ctx = grid.contexts;
        let (n_t, n_z) = (ctx.len(), grid.n_latents());
        debug_assert_eq!(ctx.total_objects(), n_t * k, "Mlp grid object count");
        assert_eq!(
            grid.slots.len(),
            n_t,
            "LatentGrid: one slot list per context"
        );
        assert!(
            grid.slots.iter().flatten().all(|&slot| slot < k),
            "LatentGrid: a slot beyond the {k} objects"
        );
        s.contexts.clear();
        s.contexts.resize(in0 * n_t, T::ZERO);
        transpose_into(n_t, g, &ctx.globals, &mut s.contexts[..g * n_t]);
        transpose_into(
            n_t,
            kf,
            &ctx.objects,
            &mut s.contexts[g * n_t..(g + kf) * n_t],
        );
        transpose_into(n_t, kl, &ctx.latents, &mut s.contexts[(g + kf) * n_t..]);
        let mut used = vec![false; k];
        for (t, slots) in grid.slots.iter().enumerate() {
            for &slot in slots {
                used[slot] = true;
                for j in 0..d {
                    s.contexts[(g + kf + slot * d + j) * n_t + t] = T::ZERO;
                }
            }
        }
        // Which block of a layer's latent terms each context adds: its slot's; for a context with
        // several varying slots, a block after the k slots' holding their sum; for one with
        // none, the all-zero last block.
        let mut sums: Vec<&[usize]> = Vec::new();
        let mut latent_of: Vec<usize> = grid
            .slots
            .iter()
            .map(|slots| match slots.as_slice() {
                [] => usize::MAX,
                [slot] => *slot,
                many => {
                    sums.push(many);
                    k + sums.len() - 1
                }
            })
            .collect();
        let zero_block = k + sums.len();
        let adds_zero_block = latent_of.contains(&usize::MAX);
        latent_of
            .iter_mut()
            .filter(|b| **b == usize::MAX)
            .for_each(|b| *b = zero_block);
        let layers = self.layers();
        if s.terms.len() < layers.len() {
            s.terms.resize_with(layers.len(), GridTerms::default);
        }
        let blocks = GridBlocks {
            used: &used,
            sums: &sums,
            zero_block,
            adds_zero_block,
        };
        // Where the first layer is a ReLU, the second layer's product can skip the first
        // layer's rows that keep their sign over a run of latents (see `fold`); the folded
        // product carries the second layer's latent term itself, so that layer's latent terms
        // are only computed once a context needs the dense product.
        let folds = layers.len() >= 2 && layers[0].act == super::Activation::Relu && d > 0;
        // Layer `l`'s weights from its first column that reads latents (the first layer's
        // latent block, or the re-injected rows after the hidden ones) with their row stride;
        // `None` for a layer that reads no latents.
        let latent_weights = |l: usize| {
            let dense = &layers[l].dense;
            let reads_latents = d > 0 && if l == 0 { kl > 0 } else { extra > 0 };
            let col = if l == 0 { g + kf } else { dense.inputs - extra };
            let w = dense.weights(layers[l].params(params));
            reads_latents.then(|| (&w[col..], dense.inputs))
        };
        for (l, (layer, terms)) in layers.iter().zip(&mut s.terms).enumerate() {
            let (m, inputs) = (layer.dense.outputs, layer.dense.inputs);
            let p = layer.params(params);
            let (w, bias) = (layer.dense.weights(p), layer.dense.bias(p));
            terms.context.clear();
            terms.context.resize(m * n_t, T::ZERO);
            if l == 0 {
                kernel::gemm(
                    m,
                    n_t,
                    in0,
                    w,
                    inputs,
                    &s.contexts,
                    &mut terms.context,
                    false,
                );
            } else if let Some((latent_w, stride)) = latent_weights(l) {
                let fixed = &s.contexts[(g + kf) * n_t..];
                kernel::gemm(
                    m,
                    n_t,
                    kl,
                    latent_w,
                    stride,
                    fixed,
                    &mut terms.context,
                    false,
                );
            }
            for (row, &b) in terms.context.chunks_exact_mut(n_t).zip(bias) {
                row.iter_mut().for_each(|v| *v += b);
            }
        }
        let two_layers = folds.then(|| {
            let (first, second) = (&layers[0], &layers[1]);
            TwoLayers {
                first: first.dense.weights(first.params(params)),
                first_stride: first.dense.inputs,
                first_latent_col: g + kf,
                second: second.dense.weights(second.params(params)),
                second_stride: second.dense.inputs,
                second_latent_col: (extra > 0).then(|| second.dense.inputs - extra),
                widths: (first.dense.outputs, second.dense.outputs),
            }
        });
        // A ReLU second layer followed by a narrow output layer runs fused with it.
        let fused = two_layers.is_some()
            && layers.len() == 3
            && layers[1].act == super::Activation::Relu
            && io.outputs <= fold::FUSED_OUTPUTS;
        if let Some(two) = &two_layers {
            s.fold.start(two);
            // The fold reads every row of both layers' context terms at one context: each
            // context's as one contiguous run (a column of `m × n_t` is a cache line per row).
            for (l, major) in s.context_major.iter_mut().enumerate() {
                let m = layers[l].dense.outputs;
                major.resize(m * n_t, T::ZERO);
                kernel::transpose_convert(m, n_t, &s.terms[l].context, n_t, major);
            }
        }
        let o = io.outputs;
        // The latents a run of `LATENT_CHUNK` at a time: the fold classifies the first layer's
        // rows over one run, and everything above, which depends on the contexts alone, is
        // shared by all runs.
        for run in (0..n_z).step_by(LATENT_CHUNK) {
            let n_c = LATENT_CHUNK.min(n_z - run);
            s.latents.clear();
            s.latents.resize(d * n_c, T::ZERO);
            transpose_into(
                n_c,
                d,
                &grid.latents[run * d..(run + n_c) * d],
                &mut s.latents,
            );
            for (l, (layer, terms)) in layers.iter().zip(&mut s.terms).enumerate() {
                if !(folds && l == 1) {
                    let latents = (&s.latents[..], d, n_c);
                    blocks.latent_terms(
                        layer.dense.outputs,
                        latent_weights(l),
                        latents,
                        &mut terms.latent,
                    );
                }
            }
            let mut second_terms_ready = !folds;
            let padded = if fused {
                n_c.next_multiple_of(fold::PAD)
            } else {
                n_c
            };
            if let Some(two) = &two_layers {
                s.fold.start_run(&s.latents, (d, n_c, padded));
                let block_len = two.widths.0 * n_c;
                for &block in &latent_of {
                    let slots = if block < k {
                        std::slice::from_ref(&block)
                    } else if block < zero_block {
                        sums[block - k]
                    } else {
                        continue;
                    };
                    let terms = &s.terms[0].latent[block * block_len..(block + 1) * block_len];
                    s.fold.register_block(two, block, slots, terms);
                }
            }
            // The per-pair part one context at a time, so that a layer's activations stay in cache
            // and its terms are added as the product stores them.
            for (t, &block) in latent_of.iter().enumerate() {
                let mut first_layer = 0;
                if let Some(two) = &two_layers {
                    let (m0, m1) = two.widths;
                    let contexts = (
                        &s.context_major[0][t * m0..(t + 1) * m0],
                        &s.context_major[1][t * m1..(t + 1) * m1],
                    );
                    let latent0 = &s.terms[0].latent[block * m0 * n_c..(block + 1) * m0 * n_c];
                    if let Some(inner) = s.fold.plan(two, block, contexts, latent0) {
                        if fused {
                            let (w, bias, inputs) = s.fold.product(inner);
                            let out_layer = &layers[2];
                            if s.next.len() < o * padded {
                                s.next.resize(o * padded, T::ZERO);
                            }
                            FusedOutput {
                                m1,
                                n: padded,
                                k: inner,
                                weights: w,
                                bias,
                                inputs,
                                w2: out_layer.dense.weights(out_layer.params(params)),
                                w2_stride: out_layer.dense.inputs,
                                outputs: o,
                                out: &mut s.next[..o * padded],
                            }
                            .run();
                            // The output layer's context and latent terms, summed first as the
                            // grid epilogue sums them.
                            let terms = &s.terms[2];
                            let latent = &terms.latent[block * o * n_c..(block + 1) * o * n_c];
                            if s.hidden.len() < o * n_c {
                                s.hidden.resize(o * n_c, T::ZERO);
                            }
                            for r in 0..o {
                                let c = terms.context[r * n_t + t];
                                let product = &s.next[r * padded..r * padded + n_c];
                                let row = &mut s.hidden[r * n_c..(r + 1) * n_c];
                                add_terms(row, product, c, &latent[r * n_c..(r + 1) * n_c]);
                            }
                            kernel::activate(out_layer.act, &mut s.hidden[..o * n_c]);
                            first_layer = 3;
                        } else {
                            if s.hidden.len() < m1 * n_c {
                                s.hidden.resize(m1 * n_c, T::ZERO);
                            }
                            let (w, bias, inputs) = s.fold.product(inner);
                            let relu = layers[1].act == super::Activation::Relu;
                            blocked::gemm(
                                m1,
                                n_c,
                                inner,
                                kernel::Strided::transposed(w, m1),
                                inputs,
                                &mut s.hidden[..m1 * n_c],
                                false,
                                Epilogue::Bias { bias, relu },
                            );
                            if !relu {
                                kernel::activate(layers[1].act, &mut s.hidden[..m1 * n_c]);
                            }
                            first_layer = 2;
                        }
                    }
                }
                if first_layer == 0 && !second_terms_ready {
                    // This context runs the dense product, which adds the second layer's terms.
                    let (m, latents) = (layers[1].dense.outputs, (&s.latents[..], d, n_c));
                    blocks.latent_terms(m, latent_weights(1), latents, &mut s.terms[1].latent);
                    second_terms_ready = true;
                }
                for (l, (layer, terms)) in layers.iter().zip(&s.terms).enumerate().skip(first_layer)
                {
                    let (m, inputs) = (layer.dense.outputs, layer.dense.inputs);
                    let w = layer.dense.weights(layer.params(params));
                    if s.next.len() < m * n_c {
                        s.next.resize(m * n_c, T::ZERO);
                    }
                    let next = &mut s.next[..m * n_c];
                    let relu = layer.act == super::Activation::Relu;
                    let latent = &terms.latent[block * m * n_c..(block + 1) * m * n_c];
                    if l == 0 {
                        kernel::grid_terms(
                            (m, n_c),
                            next,
                            (&terms.context[t..], n_t),
                            latent,
                            relu,
                        );
                    } else {
                        // Later layers read the previous hidden layer through their first
                        // `inputs − extra` columns.
                        let epilogue = Epilogue::Grid {
                            context: &terms.context[t..],
                            stride: n_t,
                            latent,
                            relu,
                        };
                        let w = kernel::Strided::rows(w, inputs);
                        let hidden_width = inputs - extra;
                        blocked::gemm(m, n_c, hidden_width, w, &s.hidden, next, false, epilogue);
                    }
                    if !relu {
                        kernel::activate(layer.act, next);
                    }
                    std::mem::swap(&mut s.hidden, &mut s.next);
                }
                // Output-major: output `j` of pair `t·n_z + p` at `j·n_t·n_z + t·n_z + p`.
                for (j, values) in s.hidden.chunks_exact(n_c).take(o).enumerate() {
                    let start = j * n_t * n_z + t * n_z + run;
                    kernel::transpose_convert(1, n_c, values, n_c, &mut out[start..start + n_c]);
                }
            }
        }
    }
}

/// Which block of a layer's latent terms each slot and slot sum occupies in a grid pass (see
/// [`GridTerms::latent`]).
struct GridBlocks<'a> {
    /// The slots some context varies: blocks `0..k`, one per slot.
    used: &'a [bool],
    /// The slot lists of contexts that vary several: the blocks after the slots'.
    sums: &'a [&'a [usize]],
    /// The all-zero block, last; `adds_zero_block` if some context varies no slot.
    zero_block: usize,
    adds_zero_block: bool,
}

impl GridBlocks<'_> {
    /// A layer's latent terms (`m` rows) into `latent`: per block, `V_slot · z` over the
    /// feature-major latents (`d × n_z`) for the varying slots and their sums. `weights` are the
    /// layer's weights from its first latent column, with their row stride; `None` for a
    /// layer that reads no latents (every block zero).
    fn latent_terms<T: Real>(
        &self,
        m: usize,
        weights: Option<(&[T], usize)>,
        (latents, d, n_z): (&[T], usize, usize),
        latent: &mut Aligned<T>,
    ) {
        let k = self.used.len();
        let block = m * n_z;
        latent.resize((self.zero_block + 1) * block, T::ZERO);
        let Some((w, stride)) = weights else {
            latent.fill(T::ZERO);
            return;
        };
        // Blocks left zero add nothing. The used slots' blocks are overwritten by their
        // products below and the other slots' are never read, so only the summed blocks and
        // the zero block (if some context adds it) are cleared.
        if self.adds_zero_block {
            latent[k * block..].fill(T::ZERO);
        } else {
            latent[k * block..self.zero_block * block].fill(T::ZERO);
        }
        for slot in (0..k).filter(|&slot| self.used[slot]) {
            kernel::gemm(
                m,
                n_z,
                d,
                &w[slot * d..],
                stride,
                latents,
                &mut latent[slot * block..(slot + 1) * block],
                false,
            );
        }
        let (single, summed) = latent.split_at_mut(k * block);
        for (sum, slots) in summed.chunks_exact_mut(block).zip(self.sums) {
            for &slot in slots.iter() {
                let term = &single[slot * block..(slot + 1) * block];
                for (a, &b) in sum.iter_mut().zip(term) {
                    *a += b;
                }
            }
        }
    }
}

/// `row[p] = product[p] + (context + latent[p])`: a fused product plus its layer's context and
/// latent terms, summed as the grid epilogue sums them.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn add_terms<T: Real>(row: &mut [T], product: &[T], context: T, latent: &[T]) {
    for ((y, &x), &l) in row.iter_mut().zip(product).zip(latent) {
        *y = x + (context + l);
    }
}

/// Writes the sample-major `n × w` matrix `src` feature-major (`w × n`) into `dst`.
fn transpose_into<T: Real>(n: usize, w: usize, src: &[f64], dst: &mut [T]) {
    kernel::transpose_convert(n, w, src, w, dst);
}

impl Network for Mlp {
    /// The bound dimensions; before binding, all widths are 0 and objects `Exactly(0)`.
    fn io(&self) -> IoDims {
        self.dims.unwrap_or(IoDims {
            globals: 0,
            object_features: 0,
            latent: 0,
            objects: ObjectCount::Exactly(0),
            outputs: 0,
        })
    }

    /// Takes the model's widths. The model must give a fixed object count of at least one,
    /// at least one input and one output; hidden widths must be positive. Binding again
    /// replaces the dimensions (parameters drawn before no longer fit).
    fn bind(&mut self, model: &IoDims) -> Result<(), BindError> {
        let k = match model.objects {
            ObjectCount::Exactly(k) if k >= 1 => k,
            other => {
                return Err(BindError::ObjectCount {
                    network: ObjectCount::Exactly(other.max().max(1)),
                    model: other,
                });
            }
        };
        if let Some(i) = self.hidden.iter().position(|&w| w == 0) {
            return Err(BindError::Invalid(format!(
                "Mlp hidden layer {i} has width 0"
            )));
        }
        if model.outputs == 0 {
            return Err(BindError::Invalid("Mlp with 0 outputs".into()));
        }
        if model.globals + k * (model.object_features + model.latent) == 0 {
            return Err(BindError::Invalid("Mlp with 0 inputs".into()));
        }
        self.dims = Some(*model);
        Ok(())
    }

    fn layout(&self) -> ParamLayout {
        let mut layout = ParamLayout::default();
        for (i, l) in self.layers().iter().enumerate() {
            layout.push(format!("layer{i}.weight"), l.dense.outputs, l.dense.inputs);
            layout.push(format!("layer{i}.bias"), l.dense.outputs, 1);
        }
        layout
    }

    fn n_params(&self) -> usize {
        self.layers().iter().map(|l| l.dense.n_params()).sum()
    }

    /// He-uniform weights (gain of the activation; 1 for the linear output layer) and zero
    /// biases; see [`Dense::init`].
    fn init<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        let layers = self.layers();
        let mut p = vec![0.0; self.n_params()];
        for l in &layers {
            let gain = if l.act == Activation::Identity {
                1.0
            } else {
                l.act.gain()
            };
            l.dense
                .init(gain, rng, &mut p[l.offset..l.offset + l.dense.n_params()]);
        }
        p
    }

    fn forward<D: Scalar>(&self, params: &[D], sample: &Sample<'_, D>) -> Vec<D> {
        debug_assert!(self.dims.is_some(), "Mlp used before binding");
        let layers = self.layers();
        let mut x: Vec<D> = Vec::with_capacity(self.shape().2);
        x.extend_from_slice(sample.globals);
        x.extend_from_slice(sample.objects);
        x.extend_from_slice(sample.latents);
        let mut y = Vec::new();
        for (i, l) in layers.iter().enumerate() {
            y.clear();
            l.dense.forward_into(l.params(params), &x, &mut y);
            if i + 1 == layers.len() {
                break;
            }
            x.clear();
            x.extend(y.iter().map(|&v| l.act.apply(v)));
            if self.reinject_latents {
                x.extend_from_slice(sample.latents);
            }
        }
        y
    }

    fn forward_batch(&self, params: &[f64], batch: &Batch, out: &mut Vec<f64>) {
        with_scratch(|s| {
            let o = self.io().outputs;
            out.clear();
            out.resize(batch.len() * o, 0.0);
            match self.forward_precision {
                Precision::F64 => {
                    let f = &mut s.batch;
                    let layers = self.forward_tape(params, batch, &mut f.tape, &mut f.extra, false);
                    kernel::transpose(o, batch.len(), f.tape.output(&layers), batch.len(), out);
                }
                Precision::F32 => {
                    kernel::round_to_f32(params, &mut s.params32);
                    let f = &mut s.batch32;
                    let layers =
                        self.forward_tape(&s.params32, batch, &mut f.tape, &mut f.extra, false);
                    let y = f.tape.output(&layers);
                    kernel::transpose_convert(o, batch.len(), y, batch.len(), out);
                }
            }
        });
    }

    /// Per layer, the context-only and latent-only parts of the pre-activation are computed once
    /// per context and once per latent; only the product with the previous hidden layer is per
    /// pair. After a ReLU first layer, the second layer's product at each context skips the
    /// first layer's units that keep their sign over all the grid's latents (the folded second
    /// layer), and with an output layer of at most two rows runs fused with it, so a grid of
    /// nearby latents costs less per pair. Values agree with
    /// [`forward_batch`](Network::forward_batch) up to the rounding of the reordered sums.
    fn forward_latent_grid(&self, params: &[f64], grid: &LatentGrid<'_>, out: &mut Vec<f64>) {
        self.latent_grid_into(params, grid, out);
    }

    /// The forward precision.
    fn grid_precision(&self) -> Precision {
        self.forward_precision
    }

    /// In `f32` the pass's own outputs, unwidened; in `f64` rounded.
    fn forward_latent_grid_f32(&self, params: &[f64], grid: &LatentGrid<'_>, out: &mut Vec<f32>) {
        self.latent_grid_into(params, grid, out);
    }

    /// Adjoint pass: one matrix product per layer and direction over the whole batch, in
    /// the [gradient precision](Mlp::gradient_precision).
    fn vjp_batch<F>(&self, params: &[f64], batch: &Batch, cotangent: F, grads: &mut BatchGrads)
    where
        F: FnMut(&[f64], &mut [f64]),
    {
        self.adjoint_in_precision(params, batch, cotangent, grads, true);
    }

    /// The adjoint pass without the weight-gradient products (a third of its multiply–adds).
    fn vjp_batch_inputs<F>(
        &self,
        params: &[f64],
        batch: &Batch,
        cotangent: F,
        grads: &mut BatchGrads,
    ) where
        F: FnMut(&[f64], &mut [f64]),
    {
        self.adjoint_in_precision(params, batch, cotangent, grads, false);
    }
}

impl Mlp {
    /// [`Network::vjp_batch`] in the gradient precision; with `with_params` false it is
    /// [`Network::vjp_batch_inputs`] and leaves `grads.params` alone.
    fn adjoint_in_precision<F>(
        &self,
        params: &[f64],
        batch: &Batch,
        cotangent: F,
        grads: &mut BatchGrads,
        with_params: bool,
    ) where
        F: FnMut(&[f64], &mut [f64]),
    {
        with_scratch(|s| match self.gradient_precision {
            Precision::F64 => {
                let mut dparams = std::mem::take(&mut grads.params);
                let wanted = with_params.then_some(&mut dparams[..]);
                self.adjoint(params, batch, cotangent, wanted, grads, &mut s.batch);
                grads.params = dparams;
            }
            Precision::F32 => {
                kernel::round_to_f32(params, &mut s.params32);
                if !with_params {
                    self.adjoint(&s.params32, batch, cotangent, None, grads, &mut s.batch32);
                    return;
                }
                s.dparams32.clear();
                s.dparams32.resize(params.len(), 0.0);
                let mut dparams = std::mem::take(&mut s.dparams32);
                self.adjoint(
                    &s.params32,
                    batch,
                    cotangent,
                    Some(&mut dparams),
                    grads,
                    &mut s.batch32,
                );
                for (g, &d) in grads.params.iter_mut().zip(&dparams) {
                    *g += f64::from(d);
                }
                s.dparams32 = dparams;
            }
        });
    }

    /// [`Network::forward_latent_grid`] with the outputs in `O`.
    fn latent_grid_into<O: Real>(&self, params: &[f64], grid: &LatentGrid<'_>, out: &mut Vec<O>) {
        with_scratch(|s| {
            let o = self.io().outputs;
            let n = grid.len();
            // The pass writes every pair, so only growth needs filling (the SMC's calls reuse
            // one buffer per member at one size).
            out.truncate(n * o);
            out.resize(n * o, O::ZERO);
            if n == 0 {
                return;
            }
            match self.forward_precision {
                Precision::F64 => self.grid_pass(params, grid, &mut s.grid, out),
                Precision::F32 => {
                    kernel::round_to_f32(params, &mut s.params32);
                    self.grid_pass(&s.params32, grid, &mut s.grid32, out);
                }
            }
        });
    }

    /// [`Network::vjp_batch`] in `T`: adds dL/dθ into `dparams` if given and writes the input
    /// cotangents into `grads` (its `params` field is left alone).
    fn adjoint<T: Real, F>(
        &self,
        params: &[T],
        batch: &Batch,
        mut cotangent: F,
        dparams: Option<&mut [T]>,
        grads: &mut BatchGrads,
        s: &mut PassScratch<T>,
    ) where
        F: FnMut(&[f64], &mut [f64]),
    {
        let d = self.io();
        let (k, extra, in0) = self.shape();
        let n = batch.len();
        let o = d.outputs;
        let layers = self.forward_tape(params, batch, &mut s.tape, &mut s.extra, true);
        s.out.resize_for_overwrite(n * o);
        kernel::transpose_convert(o, n, s.tape.output(&layers), n, &mut s.out);
        s.dout.clear();
        s.dout.resize(n * o, 0.0);
        cotangent(&s.out, &mut s.dout);
        s.g.resize_for_overwrite(o * n);
        kernel::transpose_convert(n, o, &s.dout, o, &mut s.g);
        s.dx0.resize_for_overwrite(in0 * n);
        s.dextra.clear();
        s.dextra.resize(extra * n, T::ZERO);
        Stack {
            layers: &layers,
            extra_rows: extra,
        }
        .backward(
            params,
            &mut s.tape,
            &s.g,
            dparams,
            Some(&mut s.dx0),
            false,
            &mut s.dextra,
        );
        let (g, kf, kl) = (d.globals, k * d.object_features, k * d.latent);
        if extra > 0 {
            for (a, &b) in s.dx0[(g + kf) * n..].iter_mut().zip(s.dextra.iter()) {
                *a += b;
            }
        }
        kernel::transpose_convert(g, n, &s.dx0[..g * n], n, &mut grads.globals[..n * g]);
        kernel::transpose_convert(
            kf,
            n,
            &s.dx0[g * n..(g + kf) * n],
            n,
            &mut grads.objects[..n * kf],
        );
        kernel::transpose_convert(
            kl,
            n,
            &s.dx0[(g + kf) * n..in0 * n],
            n,
            &mut grads.latents[..n * kl],
        );
    }
}
