//! A message-passing network over the objects of a transition (the stacking network).

use super::activation::Activation;
use super::blocked::{self, Epilogue};
use super::dense::{Dense, Layer, Stack, Tape};
use super::kernel;
use super::{Batch, BatchGrads, BindError, IoDims, Network, ObjectCount, ParamLayout, Sample};
use crate::scalar::Scalar;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::cell::Cell;

/// Which ordered pairs of objects exchange messages; objects are indexed in the transition's
/// order (for towers: bottom to top).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    /// Object `i` receives from every `j > i` (every block above sends to each block below).
    #[default]
    AboveToBelow,
    /// Object `i` receives from every `j < i`.
    BelowToAbove,
    /// Object `i` receives from every `j ≠ i`.
    AllPairs,
}

impl Relation {
    /// Whether `receiver` gets a message from `sender`.
    pub fn sends(self, receiver: usize, sender: usize) -> bool {
        match self {
            Relation::AboveToBelow => sender > receiver,
            Relation::BelowToAbove => sender < receiver,
            Relation::AllPairs => sender != receiver,
        }
    }
}

/// The stacking network: message passing between the objects of a transition, mean pooling,
/// and a readout.
///
/// Node `i` starts as `h_i = x_i = [features_i, latent_i, globals]`. In each round `r`,
/// every ordered pair allowed by the [`Relation`] sends `m_ij = M_r([h_i, h_j])` (an MLP whose
/// every layer, the last included, is followed by the activation), node `i` sums what it
/// receives (`s_i = 0` with no senders) and updates `h_i ← U_r([h_i, s_i])` (activation after
/// every layer). Rounds have separate parameters. After the rounds the nodes are averaged and
/// the readout `O` (hidden layers with the activation, then a linear layer to the outputs)
/// gives the result. A transition with no objects pools to zeros.
///
/// Defaults ([`GraphNet::new`] / [`GraphNet::above_to_below`]): one round, messages from above
/// to below, `M` = 3 layers of `width`, `U` = 1 layer of `width`, `O` = one hidden layer of
/// `width`, ReLU. Any object count of at least one is accepted.
///
/// ```
/// use ofm_dsl::network::{IoDims, Network, ObjectCount, graph::GraphNet};
/// let mut net = GraphNet::above_to_below(64);
/// net.bind(&IoDims { globals: 0, object_features: 6, latent: 3,
///                    objects: ObjectCount::Between { min: 2, max: 5 }, outputs: 1 })?;
/// // M: 18 → 64 → 64 → 64, U: 73 → 64, O: 64 → 64 → 1.
/// let m = (18 * 64 + 64) + 2 * (64 * 64 + 64);
/// assert_eq!(net.n_params(), m + (73 * 64 + 64) + (64 * 64 + 64) + (64 + 1));
/// # Ok::<(), ofm_dsl::network::BindError>(())
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[must_use]
pub struct GraphNet {
    relation: Relation,
    rounds: usize,
    message: Vec<usize>,
    update: Vec<usize>,
    readout: Vec<usize>,
    activation: Activation,
    /// The model's dimensions, once bound.
    #[serde(default)]
    dims: Option<IoDims>,
}

impl GraphNet {
    /// The default configuration with every layer `width` wide (see the type docs).
    pub fn new(width: usize) -> Self {
        GraphNet {
            relation: Relation::AboveToBelow,
            rounds: 1,
            message: vec![width; 3],
            update: vec![width],
            readout: vec![width],
            activation: Activation::Relu,
            dims: None,
        }
    }

    /// The stacking network of the paper: [`GraphNet::new`] with messages from above to below.
    pub fn above_to_below(width: usize) -> Self {
        Self::new(width)
    }

    /// Number of message-passing rounds (0 pools the inputs directly).
    pub fn rounds(self, rounds: usize) -> Self {
        GraphNet { rounds, ..self }
    }

    /// Which pairs exchange messages.
    pub fn relation(self, relation: Relation) -> Self {
        GraphNet { relation, ..self }
    }

    /// Number of layers of the message MLP, each as wide as its current last layer.
    pub fn message_layers(self, layers: usize) -> Self {
        let w = self.message.last().copied().unwrap_or(64);
        GraphNet {
            message: vec![w; layers],
            ..self
        }
    }

    /// The message MLP's layer widths.
    pub fn message_widths(self, widths: impl IntoIterator<Item = usize>) -> Self {
        GraphNet {
            message: widths.into_iter().collect(),
            ..self
        }
    }

    /// The update MLP's layer widths (the last is the node-state width).
    pub fn update_widths(self, widths: impl IntoIterator<Item = usize>) -> Self {
        GraphNet {
            update: widths.into_iter().collect(),
            ..self
        }
    }

    /// The readout's hidden-layer widths (a final linear layer to the outputs follows).
    pub fn readout_widths(self, widths: impl IntoIterator<Item = usize>) -> Self {
        GraphNet {
            readout: widths.into_iter().collect(),
            ..self
        }
    }

    /// The activation of every hidden layer.
    pub fn activation(self, activation: Activation) -> Self {
        GraphNet { activation, ..self }
    }

    /// The message relation.
    pub fn relation_kind(&self) -> Relation {
        self.relation
    }

    /// Number of rounds.
    pub fn n_rounds(&self) -> usize {
        self.rounds
    }

    /// The model dimensions the network is bound to, if any.
    pub fn dims(&self) -> Option<&IoDims> {
        self.dims.as_ref()
    }

    /// Messages one round sends between `n_objects` objects under the relation.
    pub fn messages(&self, n_objects: usize) -> usize {
        let pairs = n_objects.saturating_mul(n_objects.saturating_sub(1));
        match self.relation {
            Relation::AllPairs => pairs,
            Relation::AboveToBelow | Relation::BelowToAbove => pairs / 2,
        }
    }

    /// Scalars the batched pass stores for one sample of `n_objects` objects: every layer's
    /// input and output, per message for the message MLPs and per node for the updates. It
    /// grows with the square of the object count; a pass over `n` samples holds about `n`
    /// times this (the adjoint as much again), which is what callers bound before allocating a
    /// large batch. Saturates at `usize::MAX`.
    pub fn tape_values(&self, n_objects: usize) -> usize {
        let values = |layers: &[Layer]| -> usize {
            layers
                .iter()
                .map(|l| l.dense.inputs + l.dense.outputs)
                .sum()
        };
        let plan = self.plan();
        let edges = self.messages(n_objects);
        plan.rounds.iter().fold(values(&plan.readout), |acc, r| {
            acc.saturating_add(edges.saturating_mul(values(&r.message)))
                .saturating_add(n_objects.saturating_mul(values(&r.update)))
        })
    }

    /// Input width of a node, `object_features + latent + globals`.
    fn node_width(&self) -> usize {
        let d = self.io();
        d.object_features + d.latent + d.globals
    }

    fn plan(&self) -> Plan {
        let mut offset = 0;
        let mut chain = |widths: &[usize], inputs: usize, linear_last: bool| {
            let mut layers = Vec::with_capacity(widths.len());
            let mut inputs = inputs;
            for (i, &w) in widths.iter().enumerate() {
                let dense = Dense::new(inputs, w);
                let act = if linear_last && i + 1 == widths.len() {
                    Activation::Identity
                } else {
                    self.activation
                };
                layers.push(Layer { dense, offset, act });
                offset += dense.n_params();
                inputs = w;
            }
            layers
        };
        let mut d = self.node_width();
        let mut rounds = Vec::with_capacity(self.rounds);
        for _ in 0..self.rounds {
            let message = chain(&self.message, 2 * d, false);
            let mw = self.message.last().copied().unwrap_or(0);
            let update = chain(&self.update, d + mw, false);
            rounds.push(RoundPlan { d, message, update });
            d = self.update.last().copied().unwrap_or(0);
        }
        let mut widths = self.readout.clone();
        widths.push(self.io().outputs);
        let readout = chain(&widths, d, true);
        Plan {
            rounds,
            readout,
            d_final: d,
        }
    }
}

#[derive(Debug)]
struct RoundPlan {
    /// Node-state width entering the round.
    d: usize,
    message: Vec<Layer>,
    update: Vec<Layer>,
}

#[derive(Debug)]
struct Plan {
    rounds: Vec<RoundPlan>,
    readout: Vec<Layer>,
    d_final: usize,
}

impl Plan {
    fn n_params(&self) -> usize {
        self.readout
            .last()
            .map_or(0, |l| l.offset + l.dense.n_params())
    }
}

/// Runs `layers` on one vector, over any scalar.
fn run<D: Scalar>(layers: &[Layer], params: &[D], x: Vec<D>) -> Vec<D> {
    let mut x = x;
    let mut y = Vec::new();
    for l in layers {
        y.clear();
        l.dense
            .forward_into(&params[l.offset..l.offset + l.dense.n_params()], &x, &mut y);
        if l.act != Activation::Identity {
            y.iter_mut().for_each(|v| *v = l.act.apply(*v));
        }
        std::mem::swap(&mut x, &mut y);
    }
    x
}

/// Per-round buffers of the batched passes.
#[derive(Debug, Default)]
struct RoundScratch {
    /// Derivative of the first message layer's activation (`mw1 × E`).
    dz0: Vec<f64>,
    /// The message MLP after its first layer, on the edges.
    message: Tape,
    /// The update MLP on `[h, s]`, on the nodes.
    update: Tape,
}

/// Reusable buffers of the batched passes (one set per thread, moved out while in use).
#[derive(Debug, Default)]
struct Scratch {
    recv: Vec<usize>,
    send: Vec<usize>,
    node_sample: Vec<usize>,
    /// Node states entering each round, and after the last (`d_r × N`).
    hs: Vec<Vec<f64>>,
    rounds: Vec<RoundScratch>,
    readout: Tape,
    pa: Vec<f64>,
    pb: Vec<f64>,
    out: Vec<f64>,
    dout: Vec<f64>,
    g: Vec<f64>,
    dp: Vec<f64>,
    dh: Vec<f64>,
    dh_prev: Vec<f64>,
    duin: Vec<f64>,
    dm: Vec<f64>,
    da0: Vec<f64>,
    dpa: Vec<f64>,
    dpb: Vec<f64>,
}

thread_local! {
    static SCRATCH: Cell<Scratch> = Cell::new(Scratch::default());
}

fn with_scratch<T>(f: impl FnOnce(&mut Scratch) -> T) -> T {
    let mut s = SCRATCH.take();
    let r = f(&mut s);
    SCRATCH.set(s);
    r
}

fn zeroed(v: &mut Vec<f64>, len: usize) -> &mut [f64] {
    v.clear();
    v.resize(len, 0.0);
    v
}

impl GraphNet {
    /// Batched forward over the whole batch (feature-major buffers in `s`).
    fn forward_tape(
        &self,
        plan: &Plan,
        params: &[f64],
        batch: &Batch,
        s: &mut Scratch,
        for_adjoint: bool,
    ) {
        debug_assert!(self.dims.is_some(), "GraphNet used before binding");
        let io = self.io();
        let (f, l, g) = (io.object_features, io.latent, io.globals);
        let n_nodes = batch.total_objects();
        let d0 = self.node_width();

        // Graph structure of the whole batch.
        s.recv.clear();
        s.send.clear();
        s.node_sample.clear();
        for i in 0..batch.len() {
            let (a, b) = (batch.offsets[i], batch.offsets[i + 1]);
            s.node_sample.extend(std::iter::repeat_n(i, b - a));
            for r in 0..b - a {
                for t in 0..b - a {
                    if self.relation.sends(r, t) {
                        s.recv.push(a + r);
                        s.send.push(a + t);
                    }
                }
            }
        }
        let n_edges = s.recv.len();

        if s.hs.len() < plan.rounds.len() + 1 {
            s.hs.resize_with(plan.rounds.len() + 1, Vec::new);
        }
        if s.rounds.len() < plan.rounds.len() {
            s.rounds
                .resize_with(plan.rounds.len(), RoundScratch::default);
        }
        let h0 = zeroed(&mut s.hs[0], d0 * n_nodes);
        kernel::transpose(n_nodes, f, &batch.objects, f, &mut h0[..f * n_nodes]);
        kernel::transpose(
            n_nodes,
            l,
            &batch.latents,
            l,
            &mut h0[f * n_nodes..(f + l) * n_nodes],
        );
        for q in 0..g {
            let row = &mut h0[(f + l + q) * n_nodes..(f + l + q + 1) * n_nodes];
            for (node, v) in row.iter_mut().enumerate() {
                *v = batch.globals[s.node_sample[node] * g + q];
            }
        }

        for (r, rp) in plan.rounds.iter().enumerate() {
            let d = rp.d;
            let (hs_head, hs_tail) = s.hs.split_at_mut(r + 1);
            let h = &hs_head[r][..d * n_nodes];
            let rs = &mut s.rounds[r];
            // First message layer, [h_i, h_j] ↦ W_a h_i + W_b h_j + b: the products run on the
            // nodes and are gathered onto the edges.
            let first = &rp.message[0];
            let mw1 = first.dense.outputs;
            let w0 = &params[first.offset..first.offset + mw1 * 2 * d];
            let b0 = &params[first.offset + mw1 * 2 * d..first.offset + first.dense.n_params()];
            let pa = zeroed(&mut s.pa, mw1 * n_nodes);
            kernel::gemm(mw1, n_nodes, d, w0, 2 * d, h, pa, false);
            let pb = zeroed(&mut s.pb, mw1 * n_nodes);
            kernel::gemm(mw1, n_nodes, d, &w0[d..], 2 * d, h, pb, false);
            let rest = &rp.message[1..];
            let z = rs.message.input(rest, mw1, n_edges);
            for q in 0..mw1 {
                let (pa_q, pb_q) = (
                    &s.pa[q * n_nodes..(q + 1) * n_nodes],
                    &s.pb[q * n_nodes..(q + 1) * n_nodes],
                );
                let zq = &mut z[q * n_edges..(q + 1) * n_edges];
                for (e, zv) in zq.iter_mut().enumerate() {
                    *zv = pa_q[s.recv[e]] + pb_q[s.send[e]] + b0[q];
                }
            }
            if for_adjoint {
                let dz0 = zeroed(&mut rs.dz0, mw1 * n_edges);
                first.act.apply_batch(z, dz0);
            } else {
                kernel::activate(first.act, z);
            }
            let stack = Stack {
                layers: rest,
                extra_rows: 0,
            };
            stack.forward(params, &[], &mut rs.message, for_adjoint);
            // Sum the messages into their receivers, beside h, as the update's input.
            let m = rs.message.output(rest);
            let mw = rp.update[0].dense.inputs - d;
            let u_in = rs.update.input(&rp.update, d + mw, n_nodes);
            u_in[..d * n_nodes].copy_from_slice(h);
            let sums = &mut u_in[d * n_nodes..];
            sums.fill(0.0);
            for q in 0..mw {
                let mq = &m[q * n_edges..(q + 1) * n_edges];
                let sq = &mut sums[q * n_nodes..(q + 1) * n_nodes];
                for (e, &v) in mq.iter().enumerate() {
                    sq[s.recv[e]] += v;
                }
            }
            Stack {
                layers: &rp.update,
                extra_rows: 0,
            }
            .forward(params, &[], &mut rs.update, for_adjoint);
            let next = rs.update.output(&rp.update);
            let h_next = &mut hs_tail[0];
            h_next.clear();
            h_next.extend_from_slice(next);
        }

        // Mean over each sample's nodes, then the readout.
        let df = plan.d_final;
        let h = &s.hs[plan.rounds.len()];
        let n_samples = batch.len();
        let pooled = s.readout.input(&plan.readout, df, n_samples);
        for q in 0..df {
            let hq = &h[q * n_nodes..(q + 1) * n_nodes];
            for i in 0..n_samples {
                let (a, b) = (batch.offsets[i], batch.offsets[i + 1]);
                pooled[q * n_samples + i] = if b > a {
                    hq[a..b].iter().sum::<f64>() / (b - a) as f64
                } else {
                    0.0
                };
            }
        }
        Stack {
            layers: &plan.readout,
            extra_rows: 0,
        }
        .forward(params, &[], &mut s.readout, for_adjoint);
    }
}

impl Network for GraphNet {
    /// The bound dimensions; before binding, all widths are 0 and objects `Between { 1, MAX }`.
    fn io(&self) -> IoDims {
        self.dims.unwrap_or(IoDims {
            globals: 0,
            object_features: 0,
            latent: 0,
            objects: ObjectCount::Between {
                min: 1,
                max: usize::MAX,
            },
            outputs: 0,
        })
    }

    /// Takes the model's widths. Every admissible object count must be at least one; layer
    /// widths, node inputs and outputs must be positive. Binding again replaces the dimensions.
    fn bind(&mut self, model: &IoDims) -> Result<(), BindError> {
        let ok = match model.objects {
            ObjectCount::Exactly(k) => k >= 1,
            ObjectCount::Between { min, max } => min >= 1 && min <= max,
        };
        if !ok {
            return Err(BindError::ObjectCount {
                network: ObjectCount::Between {
                    min: 1,
                    max: usize::MAX,
                },
                model: model.objects,
            });
        }
        if self.rounds > 0 && (self.message.is_empty() || self.update.is_empty()) {
            return Err(BindError::Invalid(
                "GraphNet needs at least one message and one update layer".into(),
            ));
        }
        let widths = self.message.iter().chain(&self.update).chain(&self.readout);
        if widths.into_iter().any(|&w| w == 0) {
            return Err(BindError::Invalid("GraphNet layer of width 0".into()));
        }
        if model.outputs == 0 {
            return Err(BindError::Invalid("GraphNet with 0 outputs".into()));
        }
        if model.object_features + model.latent + model.globals == 0 {
            return Err(BindError::Invalid("GraphNet with 0 node inputs".into()));
        }
        self.dims = Some(*model);
        Ok(())
    }

    fn layout(&self) -> ParamLayout {
        let plan = self.plan();
        let mut layout = ParamLayout::default();
        let mut push = |name: String, l: &Layer| {
            layout.push(format!("{name}.weight"), l.dense.outputs, l.dense.inputs);
            layout.push(format!("{name}.bias"), l.dense.outputs, 1);
        };
        for (r, rp) in plan.rounds.iter().enumerate() {
            for (i, l) in rp.message.iter().enumerate() {
                push(format!("round{r}.message{i}"), l);
            }
            for (i, l) in rp.update.iter().enumerate() {
                push(format!("round{r}.update{i}"), l);
            }
        }
        for (i, l) in plan.readout.iter().enumerate() {
            push(format!("readout{i}"), l);
        }
        layout
    }

    fn n_params(&self) -> usize {
        self.plan().n_params()
    }

    /// He-uniform weights (gain of the activation; 1 for the linear output layer) and zero
    /// biases; see [`Dense::init`].
    fn init<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        let plan = self.plan();
        let mut p = vec![0.0; plan.n_params()];
        let layers = plan
            .rounds
            .iter()
            .flat_map(|rp| rp.message.iter().chain(&rp.update))
            .chain(&plan.readout);
        for l in layers {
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
        debug_assert!(self.dims.is_some(), "GraphNet used before binding");
        let plan = self.plan();
        let io = self.io();
        let (f, l) = (io.object_features, io.latent);
        let n = sample.n_objects;
        let mut h: Vec<Vec<D>> = (0..n)
            .map(|i| {
                let mut x = Vec::with_capacity(self.node_width());
                x.extend_from_slice(&sample.objects[i * f..(i + 1) * f]);
                x.extend_from_slice(&sample.latents[i * l..(i + 1) * l]);
                x.extend_from_slice(sample.globals);
                x
            })
            .collect();
        for rp in &plan.rounds {
            let mw = rp.update[0].dense.inputs - rp.d;
            let next: Vec<Vec<D>> = (0..n)
                .map(|i| {
                    let mut sum = vec![D::zero(); mw];
                    for j in (0..n).filter(|&j| self.relation.sends(i, j)) {
                        let mut x = h[i].clone();
                        x.extend_from_slice(&h[j]);
                        for (acc, m) in sum.iter_mut().zip(run(&rp.message, params, x)) {
                            *acc += m;
                        }
                    }
                    let mut x = h[i].clone();
                    x.extend(sum);
                    run(&rp.update, params, x)
                })
                .collect();
            h = next;
        }
        let mut pooled = vec![D::zero(); plan.d_final];
        for hi in &h {
            for (p, &v) in pooled.iter_mut().zip(hi) {
                *p += v;
            }
        }
        if n > 0 {
            let inv = 1.0 / n as f64;
            pooled.iter_mut().for_each(|p| *p *= inv);
        }
        run(&plan.readout, params, pooled)
    }

    fn forward_batch(&self, params: &[f64], batch: &Batch, out: &mut Vec<f64>) {
        let plan = self.plan();
        with_scratch(|s| {
            self.forward_tape(&plan, params, batch, s, false);
            let o = self.io().outputs;
            out.clear();
            out.resize(batch.len() * o, 0.0);
            kernel::transpose(
                o,
                batch.len(),
                s.readout.output(&plan.readout),
                batch.len(),
                out,
            );
        });
    }

    /// Adjoint pass: every layer runs as matrix products over all edges / nodes / samples of the
    /// batch, messages scatter-add to their receivers and gradients gather back.
    fn vjp_batch<F>(&self, params: &[f64], batch: &Batch, cotangent: F, grads: &mut BatchGrads)
    where
        F: FnMut(&[f64], &mut [f64]),
    {
        self.adjoint(params, batch, cotangent, grads, true);
    }

    /// The adjoint pass without the weight-gradient products.
    fn vjp_batch_inputs<F>(
        &self,
        params: &[f64],
        batch: &Batch,
        cotangent: F,
        grads: &mut BatchGrads,
    ) where
        F: FnMut(&[f64], &mut [f64]),
    {
        self.adjoint(params, batch, cotangent, grads, false);
    }
}

impl GraphNet {
    /// [`Network::vjp_batch`]; with `with_params` false it is [`Network::vjp_batch_inputs`]
    /// and leaves `grads.params` alone.
    fn adjoint<F>(
        &self,
        params: &[f64],
        batch: &Batch,
        mut cotangent: F,
        grads: &mut BatchGrads,
        with_params: bool,
    ) where
        F: FnMut(&[f64], &mut [f64]),
    {
        let plan = self.plan();
        with_scratch(|s| {
            self.forward_tape(&plan, params, batch, s, true);
            let io = self.io();
            let (f, l, g) = (io.object_features, io.latent, io.globals);
            let o = io.outputs;
            let n_samples = batch.len();
            let n_nodes = batch.total_objects();
            let n_edges = s.recv.len();
            let out = zeroed(&mut s.out, n_samples * o);
            kernel::transpose(
                o,
                n_samples,
                s.readout.output(&plan.readout),
                n_samples,
                out,
            );
            zeroed(&mut s.dout, n_samples * o);
            cotangent(&s.out, &mut s.dout);
            let gout = zeroed(&mut s.g, o * n_samples);
            kernel::transpose(n_samples, o, &s.dout, o, gout);

            // Readout, then the mean over nodes.
            let df = plan.d_final;
            let dp = zeroed(&mut s.dp, df * n_samples);
            Stack {
                layers: &plan.readout,
                extra_rows: 0,
            }
            .backward(
                params,
                &mut s.readout,
                &s.g,
                with_params.then_some(&mut grads.params[..]),
                Some(dp),
                false,
                &mut [],
            );
            let dh = zeroed(&mut s.dh, df * n_nodes);
            for i in 0..n_samples {
                let (a, b) = (batch.offsets[i], batch.offsets[i + 1]);
                if b == a {
                    continue;
                }
                let inv = 1.0 / (b - a) as f64;
                for q in 0..df {
                    let v = s.dp[q * n_samples + i] * inv;
                    dh[q * n_nodes + a..q * n_nodes + b].fill(v);
                }
            }

            for (r, rp) in plan.rounds.iter().enumerate().rev() {
                let d = rp.d;
                let rs = &mut s.rounds[r];
                let mw = rp.update[0].dense.inputs - d;
                // Update MLP.
                let duin = zeroed(&mut s.duin, (d + mw) * n_nodes);
                Stack {
                    layers: &rp.update,
                    extra_rows: 0,
                }
                .backward(
                    params,
                    &mut rs.update,
                    &s.dh,
                    with_params.then_some(&mut grads.params[..]),
                    Some(duin),
                    false,
                    &mut [],
                );
                let dh_prev = zeroed(&mut s.dh_prev, d * n_nodes);
                dh_prev.copy_from_slice(&s.duin[..d * n_nodes]);
                // Scatter-add ↦ gather.
                let ds = &s.duin[d * n_nodes..];
                let dm = zeroed(&mut s.dm, mw * n_edges);
                for q in 0..mw {
                    let dsq = &ds[q * n_nodes..(q + 1) * n_nodes];
                    for (e, v) in dm[q * n_edges..(q + 1) * n_edges].iter_mut().enumerate() {
                        *v = dsq[s.recv[e]];
                    }
                }
                // Message MLP after its first layer.
                let first = &rp.message[0];
                let rest = &rp.message[1..];
                let mw1 = first.dense.outputs;
                let da0 = zeroed(&mut s.da0, mw1 * n_edges);
                Stack {
                    layers: rest,
                    extra_rows: 0,
                }
                .backward(
                    params,
                    &mut rs.message,
                    &s.dm,
                    with_params.then_some(&mut grads.params[..]),
                    Some(da0),
                    false,
                    &mut [],
                );
                // First message layer: through its activation, then gather ↦ scatter-add.
                for (a, b) in da0.iter_mut().zip(&rs.dz0) {
                    *a *= b;
                }
                let dz = &s.da0;
                let w_len = mw1 * 2 * d;
                let dpa = zeroed(&mut s.dpa, mw1 * n_nodes);
                let dpb = zeroed(&mut s.dpb, mw1 * n_nodes);
                for q in 0..mw1 {
                    let dzq = &dz[q * n_edges..(q + 1) * n_edges];
                    let (paq, pbq) = (
                        &mut dpa[q * n_nodes..(q + 1) * n_nodes],
                        &mut dpb[q * n_nodes..(q + 1) * n_nodes],
                    );
                    for (e, &v) in dzq.iter().enumerate() {
                        paq[s.recv[e]] += v;
                        pbq[s.send[e]] += v;
                    }
                }
                if with_params {
                    let (dw0, db0) = grads.params
                        [first.offset..first.offset + first.dense.n_params()]
                        .split_at_mut(w_len);
                    kernel::add_row_sums(dz, n_edges, db0);
                    let h = &s.hs[r][..d * n_nodes];
                    kernel::gemm_abt(mw1, d, n_nodes, dpa, h, dw0, 2 * d);
                    kernel::gemm_abt(mw1, d, n_nodes, dpb, h, &mut dw0[d..], 2 * d);
                }
                let w0 = &params[first.offset..first.offset + w_len];
                let wa = kernel::Strided::transposed(w0, 2 * d);
                blocked::gemm(d, n_nodes, mw1, wa, dpa, dh_prev, true, Epilogue::Store);
                let wb = kernel::Strided::transposed(&w0[d..], 2 * d);
                blocked::gemm(d, n_nodes, mw1, wb, dpb, dh_prev, true, Epilogue::Store);
                std::mem::swap(&mut s.dh, &mut s.dh_prev);
            }

            // Node inputs [features, latent, globals].
            let dx = &s.dh;
            kernel::transpose(
                f,
                n_nodes,
                &dx[..f * n_nodes],
                n_nodes,
                &mut grads.objects[..n_nodes * f],
            );
            kernel::transpose(
                l,
                n_nodes,
                &dx[f * n_nodes..(f + l) * n_nodes],
                n_nodes,
                &mut grads.latents[..n_nodes * l],
            );
            grads.globals[..n_samples * g].fill(0.0);
            for q in 0..g {
                let row = &dx[(f + l + q) * n_nodes..(f + l + q + 1) * n_nodes];
                for (node, &v) in row.iter().enumerate() {
                    grads.globals[s.node_sample[node] * g + q] += v;
                }
            }
        });
    }
}
