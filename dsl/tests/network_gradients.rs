//! The built-in networks' batched forward and adjoint passes against independent oracles:
//! the generic per-sample forward pass, num-dual forward mode over every parameter and input,
//! forward-mode directional derivatives, and central finite differences.
//!
//! Every test uses a random cotangent so that every output matters.

use num_dual::{Dual64, DualSVec64};
use ofm_dsl::network::fallback::vjp_by_forward_mode;
use ofm_dsl::network::{
    Activation, Batch, BatchGrads, GraphNet, IoDims, Mlp, Network, ObjectCount, Precision,
    Relation, Sample,
};
use proptest::prelude::*;
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn uniform(rng: &mut ChaCha8Rng, n: usize, a: f64) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(-a..a)).collect()
}

/// The network's own initialisation with every parameter (biases included) perturbed, so that
/// no gradient component is trivially zero.
fn params_for<N: Network>(net: &N, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let mut p = net.init(rng);
    for v in &mut p {
        *v += rng.random_range(-0.2..0.2);
    }
    p
}

fn throwing_dims() -> IoDims {
    IoDims {
        globals: 2,
        object_features: 0,
        latent: 2,
        objects: ObjectCount::Exactly(1),
        outputs: 2,
    }
}

fn stacking_dims() -> IoDims {
    IoDims {
        globals: 0,
        object_features: 6,
        latent: 3,
        objects: ObjectCount::Between { min: 2, max: 5 },
        outputs: 1,
    }
}

fn throwing_net(act: Activation) -> Mlp {
    let mut net = Mlp::new([16, 64]).activation(act).reinject_latents();
    net.bind(&throwing_dims()).unwrap();
    net
}

fn stacking_net(width: usize, rounds: usize, relation: Relation, act: Activation) -> GraphNet {
    let mut net = GraphNet::above_to_below(width)
        .rounds(rounds)
        .relation(relation)
        .activation(act);
    net.bind(&stacking_dims()).unwrap();
    net
}

/// A batch of `n` samples for `dims`, sample `i` with `counts[i % counts.len()]` objects.
fn batch_for(dims: &IoDims, n: usize, counts: &[usize], rng: &mut ChaCha8Rng) -> Batch {
    let mut b = Batch::for_dims(dims);
    for i in 0..n {
        let k = counts[i % counts.len()];
        let g = uniform(rng, dims.globals, 1.5);
        let o = uniform(rng, k * dims.object_features, 1.5);
        let l = uniform(rng, k * dims.latent, 1.5);
        b.push(&g, &o, &l);
    }
    b
}

fn adjoint<N: Network>(net: &N, p: &[f64], b: &Batch, cot: &[f64]) -> BatchGrads {
    let mut g = BatchGrads::zeros(p.len(), b);
    net.vjp_batch(p, b, |_, d| d.copy_from_slice(cot), &mut g);
    g
}

fn fallback<N: Network>(net: &N, p: &[f64], b: &Batch, cot: &[f64]) -> BatchGrads {
    let mut g = BatchGrads::zeros(p.len(), b);
    vjp_by_forward_mode(net, p, b, |_, d| d.copy_from_slice(cot), &mut g);
    g
}

/// The oracle: for each sample, forward mode over every parameter and input (8 directions
/// per pass), contracted with the cotangent. Written independently of the library's fallback.
fn forward_mode<N: Network>(net: &N, p: &[f64], b: &Batch, cot: &[f64]) -> BatchGrads {
    type D = DualSVec64<8>;
    let o = net.io().outputs;
    let mut g = BatchGrads::zeros(p.len(), b);
    for i in 0..b.len() {
        let s = b.sample(i);
        let blocks = [s.globals.len(), s.objects.len(), s.latents.len()];
        let all: Vec<f64> = p
            .iter()
            .chain(s.globals)
            .chain(s.objects)
            .chain(s.latents)
            .copied()
            .collect();
        for start in (0..all.len()).step_by(8) {
            let vars: Vec<D> = all
                .iter()
                .enumerate()
                .map(|(k, &v)| {
                    let x = D::from_re(v);
                    if (start..start + 8).contains(&k) {
                        x.derivative(k - start)
                    } else {
                        x
                    }
                })
                .collect();
            let (dp, rest) = vars.split_at(p.len());
            let (dg, rest) = rest.split_at(blocks[0]);
            let (dobj, dl) = rest.split_at(blocks[1]);
            let y = net.forward(
                dp,
                &Sample {
                    globals: dg,
                    objects: dobj,
                    latents: dl,
                    n_objects: s.n_objects,
                },
            );
            for k in start..(start + 8).min(all.len()) {
                let v: f64 = (0..o)
                    .map(|j| y[j].eps.0.map_or(0.0, |e| e[k - start]) * cot[i * o + j])
                    .sum();
                if k < p.len() {
                    g.params[k] += v;
                } else {
                    let k = k - p.len();
                    let a = b.offsets[i];
                    if k < blocks[0] {
                        g.globals[i * blocks[0] + k] = v;
                    } else if k < blocks[0] + blocks[1] {
                        g.objects[a * b.object_dim() + k - blocks[0]] = v;
                    } else {
                        let lat = b.latent_dim();
                        g.latents[a * lat + k - blocks[0] - blocks[1]] = v;
                    }
                }
            }
        }
    }
    g
}

/// `|got − want| ≤ rel · max(|want|, floor)` componentwise, with the floor at 1 % of the
/// largest |want| so that components which are small through cancellation are judged on the
/// vector's scale rather than their own.
fn assert_close(what: &str, got: &[f64], want: &[f64], rel: f64) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let floor = (0.01 * scale).max(1e-300);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= rel * w.abs().max(floor),
            "{what}[{i}]: got {g}, want {w} (scale {scale})"
        );
    }
}

fn assert_grads_close(what: &str, got: &BatchGrads, want: &BatchGrads, rel: f64) {
    assert_close(&format!("{what} params"), &got.params, &want.params, rel);
    assert_close(&format!("{what} globals"), &got.globals, &want.globals, rel);
    assert_close(&format!("{what} objects"), &got.objects, &want.objects, rel);
    assert_close(&format!("{what} latents"), &got.latents, &want.latents, rel);
}

/// `forward_batch` equals the generic per-sample forward pass.
fn assert_batched_forward<N: Network>(net: &N, p: &[f64], b: &Batch, tol: f64) {
    let mut out = Vec::new();
    net.forward_batch(p, b, &mut out);
    let o = net.io().outputs;
    assert_eq!(out.len(), b.len() * o);
    for i in 0..b.len() {
        let y = net.forward(p, &b.sample(i));
        for j in 0..o {
            let (got, want) = (out[i * o + j], y[j]);
            assert!(
                (got - want).abs() <= tol * want.abs().max(1.0),
                "sample {i} output {j}: batched {got}, generic {want}"
            );
        }
    }
}

/// `Σ cot · forward_batch` — the scalar whose gradient the VJP is.
fn loss<N: Network>(net: &N, p: &[f64], b: &Batch, cot: &[f64]) -> f64 {
    let mut out = Vec::new();
    net.forward_batch(p, b, &mut out);
    out.iter().zip(cot).map(|(a, c)| a * c).sum()
}

/// Central differences of [`loss`] with respect to every parameter and input.
fn finite_differences<N: Network>(
    net: &N,
    p: &[f64],
    b: &Batch,
    cot: &[f64],
    h: f64,
) -> BatchGrads {
    let mut g = BatchGrads::zeros(p.len(), b);
    let mut pp = p.to_vec();
    for k in 0..p.len() {
        pp[k] = p[k] + h;
        let up = loss(net, &pp, b, cot);
        pp[k] = p[k] - h;
        let down = loss(net, &pp, b, cot);
        pp[k] = p[k];
        g.params[k] = (up - down) / (2.0 * h);
    }
    let mut bb = b.clone();
    let fields: [fn(&mut Batch) -> &mut Vec<f64>; 3] =
        [|b| &mut b.globals, |b| &mut b.objects, |b| &mut b.latents];
    for (which, field) in fields.iter().enumerate() {
        for k in 0..field(&mut bb).len() {
            let x = field(&mut bb)[k];
            field(&mut bb)[k] = x + h;
            let up = loss(net, p, &bb, cot);
            field(&mut bb)[k] = x - h;
            let down = loss(net, p, &bb, cot);
            field(&mut bb)[k] = x;
            let target = match which {
                0 => &mut g.globals,
                1 => &mut g.objects,
                _ => &mut g.latents,
            };
            target[k] = (up - down) / (2.0 * h);
        }
    }
    g
}

/// One forward-mode pass along a random direction `v` over every parameter and input:
/// `⟨vjp(cot), v⟩` must equal `cot · (J v)`.
fn directional_check<N: Network>(net: &N, p: &[f64], b: &Batch, cot: &[f64], rng: &mut ChaCha8Rng) {
    let g = adjoint(net, p, b, cot);
    let vp = uniform(rng, p.len(), 1.0);
    let vg = uniform(rng, b.globals.len(), 1.0);
    let vo = uniform(rng, b.objects.len(), 1.0);
    let vl = uniform(rng, b.latents.len(), 1.0);
    let dot = |a: &[f64], c: &[f64]| a.iter().zip(c).map(|(x, y)| x * y).sum::<f64>();
    let reverse =
        dot(&g.params, &vp) + dot(&g.globals, &vg) + dot(&g.objects, &vo) + dot(&g.latents, &vl);
    let dual = |x: &[f64], v: &[f64]| -> Vec<Dual64> {
        x.iter().zip(v).map(|(&a, &e)| Dual64::new(a, e)).collect()
    };
    let pd = dual(p, &vp);
    let (gd, od, ld) = (
        dual(&b.globals, &vg),
        dual(&b.objects, &vo),
        dual(&b.latents, &vl),
    );
    let o = net.io().outputs;
    let (gdim, odim, ldim) = (b.globals_dim(), b.object_dim(), b.latent_dim());
    let mut forward = 0.0;
    // Magnitude of the terms, for a rounding-aware tolerance.
    let mut magnitude = 0.0;
    for i in 0..b.len() {
        let (a, c) = (b.offsets[i], b.offsets[i + 1]);
        let y = net.forward(
            &pd,
            &Sample {
                globals: &gd[i * gdim..(i + 1) * gdim],
                objects: &od[a * odim..c * odim],
                latents: &ld[a * ldim..c * ldim],
                n_objects: c - a,
            },
        );
        for j in 0..o {
            forward += y[j].eps * cot[i * o + j];
            magnitude += (y[j].eps * cot[i * o + j]).abs();
        }
    }
    // Both sides are exact up to rounding; 1e-10 of the terms' total magnitude.
    assert!(
        (reverse - forward).abs() <= 1e-10 * magnitude.max(1e-300),
        "directional derivative: reverse {reverse}, forward {forward}"
    );
}

// ---------------------------------------------------------------- throwing MLP

#[test]
fn throwing_mlp_adjoint_equals_forward_mode_over_all_parameters_and_inputs() {
    let mut r = rng(11);
    let net = throwing_net(Activation::Relu);
    assert_eq!(net.n_params(), 80 + 1216 + 134);
    let p = params_for(&net, &mut r);
    let b = batch_for(&throwing_dims(), 6, &[1], &mut r);
    let cot = uniform(&mut r, 6 * 2, 1.0);
    let got = adjoint(&net, &p, &b, &cot);
    // Both are exact; they differ only in summation order: 1e-10 relative.
    assert_grads_close(
        "adjoint vs forward mode",
        &got,
        &forward_mode(&net, &p, &b, &cot),
        1e-10,
    );
    assert_grads_close(
        "adjoint vs fallback",
        &got,
        &fallback(&net, &p, &b, &cot),
        1e-10,
    );
    directional_check(&net, &p, &b, &cot, &mut r);
}

#[test]
fn throwing_mlp_adjoint_equals_finite_differences() {
    for (seed, act) in [
        (12, Activation::Relu),
        (13, Activation::Tanh),
        (14, Activation::Softplus),
    ] {
        let mut r = rng(seed);
        let net = throwing_net(act);
        let p = params_for(&net, &mut r);
        let b = batch_for(&throwing_dims(), 4, &[1], &mut r);
        let cot = uniform(&mut r, 4 * 2, 1.0);
        // h = 1e-6: truncation O(h²) ≈ 1e-12, rounding ≈ 1e-16·|L|/h ≈ 1e-9 relative. With
        // ReLU, a kink within ~1e-6 of a pre-activation would spoil one component; this seed's
        // ~400 pre-activations are all farther (the test would fail otherwise, deterministically).
        let fd = finite_differences(&net, &p, &b, &cot, 1e-6);
        assert_grads_close(
            &format!("{act:?} vs FD"),
            &adjoint(&net, &p, &b, &cot),
            &fd,
            1e-6,
        );
    }
}

#[test]
fn throwing_mlp_batched_forward_equals_generic_forward() {
    let mut r = rng(15);
    let net = throwing_net(Activation::Relu);
    let p = params_for(&net, &mut r);
    let b = batch_for(&throwing_dims(), 160, &[1], &mut r);
    // Same products summed in another order: ≈ 1e-15 relative; allow 1e-12.
    assert_batched_forward(&net, &p, &b, 1e-12);
}

const EVERY_ACTIVATION: [Activation; 5] = [
    Activation::Relu,
    Activation::Tanh,
    Activation::Softplus,
    Activation::Sigmoid,
    Activation::Identity,
];

/// An `f32` forward pass agrees with the `f64` one to `f32` rounding, for every activation and
/// for a batch wider than any kernel tile; the adjoint is unaffected by the setting.
#[test]
fn f32_forward_passes_agree_with_f64_to_single_precision() {
    let mut r = rng(16);
    for act in EVERY_ACTIVATION {
        let net = throwing_net(act);
        let p = params_for(&net, &mut r);
        let b = batch_for(&throwing_dims(), 333, &[1], &mut r);
        let single = net.clone().forward_precision(Precision::F32);
        assert_eq!(single.precision(), Precision::F32);
        let (mut want, mut got) = (Vec::new(), Vec::new());
        net.forward_batch(&p, &b, &mut want);
        single.forward_batch(&p, &b, &mut got);
        assert_eq!(got.len(), want.len());
        // The single-precision path really ran: some output carries its rounding.
        assert!(got.iter().zip(&want).any(|(g, w)| g != w), "{act:?}");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            // Inputs, weights and every partial sum round at 6e-8 relative; through three
            // layers of ≤ 66 terms of O(1) values the error stays below 1e-5 of the scale.
            assert!(
                (g - w).abs() <= 1e-5 * w.abs().max(1.0),
                "{act:?} output {i}: {g} vs {w}"
            );
        }
        let cot = uniform(&mut r, want.len(), 1.0);
        let want = adjoint(&net, &p, &b, &cot);
        let got = adjoint(&single, &p, &b, &cot);
        assert_eq!(
            got.params, want.params,
            "{act:?}: the adjoint runs in f64 either way"
        );
    }
}

/// With `gradient_precision(F32)` the adjoint runs in `f32` and agrees with the exact `f64`
/// one to single precision, for every activation; parameter gradients still accumulate.
#[test]
fn f32_gradient_passes_agree_with_f64_to_single_precision() {
    let mut r = rng(18);
    for act in EVERY_ACTIVATION {
        let net = throwing_net(act);
        let p = params_for(&net, &mut r);
        let b = batch_for(&throwing_dims(), 333, &[1], &mut r);
        let single = net.clone().gradient_precision(Precision::F32);
        assert_eq!(single.precision_of_gradients(), Precision::F32);
        let cot = uniform(&mut r, 2 * b.len(), 1.0);
        let want = adjoint(&net, &p, &b, &cot);
        let got = adjoint(&single, &p, &b, &cot);
        // The single-precision path really ran: some gradient carries its rounding.
        assert!(
            got.params.iter().zip(&want.params).any(|(g, w)| g != w),
            "{act:?}"
        );
        // Every value rounds at 6e-8 relative; sums of ≤ 333 terms through three layers stay
        // within 1e-4 of the gradient's scale (the floor of `assert_close`).
        assert_grads_close(&format!("{act:?} f32"), &got, &want, 1e-4);
        // The forward-only passes keep their own precision.
        let (mut y64, mut y32) = (Vec::new(), Vec::new());
        net.forward_batch(&p, &b, &mut y64);
        single.forward_batch(&p, &b, &mut y32);
        assert_eq!(y32, y64, "{act:?}: forward passes stay f64");
        let mut twice = got.clone();
        single.vjp_batch(&p, &b, |_, d| d.copy_from_slice(&cot), &mut twice);
        let doubled: Vec<f64> = got.params.iter().map(|v| 2.0 * v).collect();
        assert_close("accumulated f32 params", &twice.params, &doubled, 1e-14);
    }
}

#[test]
fn every_activation_and_plain_mlp_is_exact() {
    let acts = [
        Activation::Identity,
        Activation::Relu,
        Activation::Tanh,
        Activation::Softplus,
        Activation::Sigmoid,
    ];
    let dims = IoDims {
        globals: 1,
        object_features: 2,
        latent: 2,
        objects: ObjectCount::Exactly(2),
        outputs: 3,
    };
    for (i, act) in acts.into_iter().enumerate() {
        for reinject in [false, true] {
            let mut r = rng(20 + i as u64);
            let mut net = Mlp::new([5, 4]).activation(act);
            if reinject {
                net = net.reinject_latents();
            }
            net.bind(&dims).unwrap();
            let p = params_for(&net, &mut r);
            let b = batch_for(&dims, 5, &[2], &mut r);
            let cot = uniform(&mut r, 5 * 3, 1.0);
            let got = adjoint(&net, &p, &b, &cot);
            let what = format!("{act:?} reinject={reinject}");
            assert_grads_close(&what, &got, &forward_mode(&net, &p, &b, &cot), 1e-10);
            if act != Activation::Relu {
                let fd = finite_differences(&net, &p, &b, &cot, 1e-6);
                assert_grads_close(&format!("{what} FD"), &got, &fd, 1e-6);
            }
            assert_batched_forward(&net, &p, &b, 1e-12);
        }
    }
}

#[test]
fn cotangent_sees_the_outputs_and_may_reenter_the_network() {
    let mut r = rng(16);
    let net = throwing_net(Activation::Relu);
    let p = params_for(&net, &mut r);
    let b = batch_for(&throwing_dims(), 7, &[1], &mut r);
    let mut want = Vec::new();
    net.forward_batch(&p, &b, &mut want);
    let mut g = BatchGrads::zeros(p.len(), &b);
    let mut seen = Vec::new();
    net.vjp_batch(
        &p,
        &b,
        |out, d| {
            seen = out.to_vec();
            // Re-entering the network from the callback must not disturb the pass.
            let mut again = Vec::new();
            net.forward_batch(&p, &b, &mut again);
            d.copy_from_slice(&again);
        },
        &mut g,
    );
    assert_eq!(seen, want);
    assert_grads_close("re-entrant", &g, &adjoint(&net, &p, &b, &want), 0.0);
}

#[test]
fn params_accumulate_and_inputs_are_overwritten() {
    let mut r = rng(17);
    let net = throwing_net(Activation::Relu);
    let p = params_for(&net, &mut r);
    let b = batch_for(&throwing_dims(), 3, &[1], &mut r);
    let cot = uniform(&mut r, 6, 1.0);
    let once = adjoint(&net, &p, &b, &cot);
    let mut g = once.clone();
    g.latents.iter_mut().for_each(|v| *v = 99.0);
    net.vjp_batch(&p, &b, |_, d| d.copy_from_slice(&cot), &mut g);
    let doubled: Vec<f64> = once.params.iter().map(|v| 2.0 * v).collect();
    assert_close("accumulated params", &g.params, &doubled, 1e-14);
    assert_eq!(g.latents, once.latents);
}

/// `vjp_batch_inputs` writes the input gradients `vjp_batch` writes, bit for bit, and leaves
/// `grads.params` as it was: for the MLP's own pass (both precisions, with and without the
/// latent re-injected, a batch past one vector of columns), the graph network's own pass, and
/// the trait's default (a wrapped graph network whose adjoint is the forward-mode fallback).
#[test]
fn input_only_adjoint_writes_the_full_adjoints_inputs_and_leaves_params_alone() {
    let mut r = rng(19);
    let dims = throwing_dims();
    for precision in [Precision::F64, Precision::F32] {
        for reinject in [false, true] {
            let mut net = Mlp::new([16, 64]).relu().gradient_precision(precision);
            if reinject {
                net = net.reinject_latents();
            }
            net.bind(&dims).unwrap();
            let what = format!("mlp {precision:?} reinject={reinject}");
            check_input_only_adjoint(&what, &net, &[1], &mut r);
        }
    }
    let graph = stacking_net(2, 2, Relation::AboveToBelow, Activation::Tanh);
    check_input_only_adjoint("graph", &graph, &[2, 5, 3], &mut r);
    let by_default = LargestBatch {
        net: graph,
        largest: Default::default(),
    };
    check_input_only_adjoint("default", &by_default, &[2, 5, 3], &mut r);
}

/// One case of the test above, on a batch of 37 samples with `counts` objects in turn.
fn check_input_only_adjoint<N: Network>(what: &str, net: &N, counts: &[usize], r: &mut ChaCha8Rng) {
    let io = net.io();
    let p = params_for(net, r);
    let b = batch_for(&io, 37, counts, r);
    let cot = uniform(r, io.outputs * b.len(), 1.0);
    let full = adjoint(net, &p, &b, &cot);
    let mut got = BatchGrads::zeros(p.len(), &b);
    got.params.iter_mut().for_each(|v| *v = 7.0);
    got.latents.iter_mut().for_each(|v| *v = 99.0);
    net.vjp_batch_inputs(&p, &b, |_, d| d.copy_from_slice(&cot), &mut got);
    assert!(
        got.params.iter().all(|&v| v == 7.0),
        "{what}: params touched"
    );
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&got.latents), bits(&full.latents), "{what}: latents");
    assert_eq!(bits(&got.globals), bits(&full.globals), "{what}: globals");
    assert_eq!(bits(&got.objects), bits(&full.objects), "{what}: objects");
    // An empty parameter gradient is allowed.
    let mut bare = BatchGrads::zeros(0, &b);
    net.vjp_batch_inputs(&p, &b, |_, d| d.copy_from_slice(&cot), &mut bare);
    assert!(bare.params.is_empty(), "{what}");
    assert_eq!(
        bits(&bare.latents),
        bits(&full.latents),
        "{what}: latents, no params"
    );
}

// ---------------------------------------------------------------- stacking graph network

#[test]
fn stacking_graph_adjoint_equals_forward_mode_for_every_relation_and_two_rounds() {
    let configs = [
        (1, Relation::AboveToBelow),
        (2, Relation::AboveToBelow),
        (1, Relation::BelowToAbove),
        (2, Relation::AllPairs),
    ];
    for (c, (rounds, relation)) in configs.into_iter().enumerate() {
        let mut r = rng(30 + c as u64);
        let net = stacking_net(12, rounds, relation, Activation::Relu);
        let p = params_for(&net, &mut r);
        // Towers of 2..=5 blocks.
        let b = batch_for(&stacking_dims(), 4, &[2, 3, 4, 5], &mut r);
        let cot = uniform(&mut r, 4, 1.0);
        let got = adjoint(&net, &p, &b, &cot);
        let what = format!("rounds={rounds} {relation:?}");
        assert_grads_close(&what, &got, &forward_mode(&net, &p, &b, &cot), 1e-10);
        assert_grads_close(
            &format!("{what} fallback"),
            &got,
            &fallback(&net, &p, &b, &cot),
            1e-10,
        );
        assert_batched_forward(&net, &p, &b, 1e-12);
    }
}

#[test]
fn stacking_graph_full_width_directional_derivatives() {
    // The paper's network (width 64, 3 message layers) is too large for a per-parameter
    // oracle in a fast test; one forward-mode pass along a random direction over all ~18k
    // parameters and every input checks the whole adjoint at once.
    for (seed, rounds) in [(40, 1), (41, 2)] {
        let mut r = rng(seed);
        let net = stacking_net(64, rounds, Relation::AboveToBelow, Activation::Relu);
        let p = params_for(&net, &mut r);
        let b = batch_for(&stacking_dims(), 8, &[2, 3, 4, 5], &mut r);
        let cot = uniform(&mut r, 8, 1.0);
        directional_check(&net, &p, &b, &cot, &mut r);
        assert_batched_forward(&net, &p, &b, 1e-12);
    }
}

#[test]
fn stacking_graph_adjoint_equals_finite_differences() {
    for (seed, act, relation) in [
        (50, Activation::Tanh, Relation::AboveToBelow),
        (51, Activation::Softplus, Relation::AllPairs),
        (52, Activation::Relu, Relation::AboveToBelow),
    ] {
        let mut r = rng(seed);
        let net = stacking_net(6, 2, relation, act);
        let p = params_for(&net, &mut r);
        let b = batch_for(&stacking_dims(), 3, &[2, 5, 3], &mut r);
        let cot = uniform(&mut r, 3, 1.0);
        // As for the MLP: h = 1e-6 gives ≈ 1e-9 relative error; this ReLU seed has no
        // pre-activation near a kink.
        let fd = finite_differences(&net, &p, &b, &cot, 1e-6);
        assert_grads_close(
            &format!("{act:?} FD"),
            &adjoint(&net, &p, &b, &cot),
            &fd,
            1e-6,
        );
    }
}

#[test]
fn graph_with_globals_single_objects_and_no_rounds() {
    let dims = IoDims {
        globals: 2,
        object_features: 1,
        latent: 2,
        objects: ObjectCount::Between { min: 1, max: 4 },
        outputs: 2,
    };
    for rounds in [0, 1, 2] {
        let mut r = rng(60 + rounds as u64);
        let mut net = GraphNet::new(5).rounds(rounds).relation(Relation::AllPairs);
        net.bind(&dims).unwrap();
        let p = params_for(&net, &mut r);
        // Single-object samples have no edges: their message sums are zero.
        let b = batch_for(&dims, 5, &[1, 3, 1, 4, 2], &mut r);
        let cot = uniform(&mut r, 10, 1.0);
        let got = adjoint(&net, &p, &b, &cot);
        assert_grads_close(
            &format!("rounds={rounds}"),
            &got,
            &forward_mode(&net, &p, &b, &cot),
            1e-10,
        );
        assert_batched_forward(&net, &p, &b, 1e-12);
        // A batch without a single edge.
        let b = batch_for(&dims, 3, &[1], &mut r);
        let cot = uniform(&mut r, 6, 1.0);
        let got = adjoint(&net, &p, &b, &cot);
        assert_grads_close("no edges", &got, &forward_mode(&net, &p, &b, &cot), 1e-10);
        assert_batched_forward(&net, &p, &b, 1e-12);
    }
}

#[test]
fn unbound_networks_do_not_panic_outside_debug_checks() {
    // Binding happens in the model builder; before it, sizes are zero and initialisation is
    // still well defined (layers with no inputs get zero weights).
    let mlp = Mlp::new([16, 64]).reinject_latents();
    assert_eq!(mlp.io().outputs, 0);
    assert_eq!(mlp.init(&mut rng(2)).len(), mlp.n_params());
    let g = GraphNet::above_to_below(8);
    assert_eq!(
        g.io().objects,
        ObjectCount::Between {
            min: 1,
            max: usize::MAX
        }
    );
    assert_eq!(g.init(&mut rng(3)).len(), g.n_params());
}

// ---------------------------------------------------------------- property tests

fn activation() -> impl Strategy<Value = Activation> {
    prop_oneof![
        Just(Activation::Identity),
        Just(Activation::Relu),
        Just(Activation::Tanh),
        Just(Activation::Softplus),
        Just(Activation::Sigmoid),
    ]
}

fn relation() -> impl Strategy<Value = Relation> {
    prop_oneof![
        Just(Relation::AboveToBelow),
        Just(Relation::BelowToAbove),
        Just(Relation::AllPairs),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn mlp_adjoint_equals_fallback_on_random_shapes(
        globals in 0usize..3, features in 0usize..3, latent in 1usize..3, k in 1usize..3,
        hidden in prop::collection::vec(1usize..7, 0..3), outputs in 1usize..4,
        act in activation(), reinject in any::<bool>(), n in 1usize..5, seed in any::<u64>(),
    ) {
        let dims = IoDims { globals, object_features: features, latent,
                            objects: ObjectCount::Exactly(k), outputs };
        let mut net = Mlp::new(hidden).activation(act);
        if reinject { net = net.reinject_latents(); }
        net.bind(&dims).unwrap();
        let mut r = rng(seed);
        let p = params_for(&net, &mut r);
        let b = batch_for(&dims, n, &[k], &mut r);
        let cot = uniform(&mut r, n * outputs, 1.0);
        let got = adjoint(&net, &p, &b, &cot);
        assert_grads_close("mlp", &got, &fallback(&net, &p, &b, &cot), 1e-10);
        assert_batched_forward(&net, &p, &b, 1e-12);
    }

    #[test]
    fn graph_adjoint_equals_fallback_on_random_shapes(
        globals in 0usize..2, features in 0usize..3, latent in 1usize..3,
        message in prop::collection::vec(1usize..5, 1..3), update in prop::collection::vec(1usize..5, 1..3),
        readout in prop::collection::vec(1usize..5, 0..2), rounds in 0usize..3, outputs in 1usize..3,
        act in activation(), rel in relation(),
        counts in prop::collection::vec(1usize..5, 1..4), seed in any::<u64>(),
    ) {
        let dims = IoDims { globals, object_features: features, latent,
                            objects: ObjectCount::Between { min: 1, max: 4 }, outputs };
        let mut net = GraphNet::new(4).message_widths(message).update_widths(update)
            .readout_widths(readout).rounds(rounds).activation(act).relation(rel);
        net.bind(&dims).unwrap();
        let mut r = rng(seed);
        let p = params_for(&net, &mut r);
        let b = batch_for(&dims, counts.len(), &counts, &mut r);
        let cot = uniform(&mut r, counts.len() * outputs, 1.0);
        let got = adjoint(&net, &p, &b, &cot);
        assert_grads_close("graph", &got, &fallback(&net, &p, &b, &cot), 1e-10);
        assert_batched_forward(&net, &p, &b, 1e-12);
    }
}

// ---------------------------------------------------------------- binding

#[test]
fn binding_checks_dimensions() {
    let mut mlp = Mlp::new([3, 0]);
    assert!(mlp.bind(&throwing_dims()).is_err());
    let mut mlp = Mlp::new([3]);
    assert_eq!(mlp.io().outputs, 0);
    assert!(
        mlp.bind(&stacking_dims()).is_err(),
        "an MLP needs a fixed object count"
    );
    mlp.bind(&throwing_dims()).unwrap();
    assert_eq!(mlp.io(), throwing_dims());
    // Re-binding to its own dims (as after deserialising) succeeds.
    let own = mlp.io();
    mlp.bind(&own).unwrap();
    let mut g = GraphNet::above_to_below(8);
    let mut zero = stacking_dims();
    zero.objects = ObjectCount::Between { min: 0, max: 3 };
    assert!(
        g.bind(&zero).is_err(),
        "towers of zero blocks are not admissible"
    );
    g.bind(&stacking_dims()).unwrap();
    assert_eq!(g.io(), stacking_dims());
    assert!(
        GraphNet::new(8)
            .message_widths([])
            .bind(&stacking_dims())
            .is_err()
    );
    assert_eq!(g.layout().len(), g.n_params());
    assert_eq!(g.init(&mut rng(1)).len(), g.n_params());
}

/// `net` (re-injecting latents when `reinject`) bound to two objects with a 2-d latent each,
/// two globals and one feature per object, with its parameters, five contexts and their
/// varying slots: one slot, the other, both, none, one.
fn grid_case(
    mut net: Mlp,
    reinject: bool,
    outputs: usize,
    r: &mut ChaCha8Rng,
) -> (Mlp, Vec<f64>, Batch, Vec<Vec<usize>>) {
    let dims = IoDims {
        globals: 2,
        object_features: 1,
        latent: 2,
        objects: ObjectCount::Exactly(2),
        outputs,
    };
    if reinject {
        net = net.reinject_latents();
    }
    net.bind(&dims).unwrap();
    let p = params_for(&net, r);
    let contexts = batch_for(&dims, 5, &[2], r);
    let slots = vec![vec![0], vec![1], vec![0, 1], vec![], vec![1]];
    (net, p, contexts, slots)
}

/// `net`'s grid pass over `grid` against its full batch of pairs: the same sums in another order
/// (f64: ≈ 1e-15 relative); in f32 both passes round at 6e-8 per value, as in the f32 test
/// above.
fn assert_grid_pass_is_the_batch(
    net: &Mlp,
    p: &[f64],
    grid: &ofm_dsl::network::LatentGrid<'_>,
    precision: Precision,
    what: &str,
) {
    let (mut want, mut got) = (Vec::new(), Vec::new());
    net.forward_batch(p, &grid.to_batch(), &mut want);
    let want = output_major(&want, net.io().outputs);
    net.forward_latent_grid(p, grid, &mut got);
    assert_eq!(got.len(), want.len());
    let tol = if precision == Precision::F64 {
        1e-12
    } else {
        1e-5
    };
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            (g - w).abs() <= tol * w.abs().max(1.0),
            "{what} output {i}: {g} vs {w}"
        );
    }
    // The f32 outputs are the same pass's: unwidened in f32 (so widening them gives the f64
    // outputs exactly), rounded in f64.
    assert_eq!(net.grid_precision(), precision);
    let mut narrow = Vec::new();
    net.forward_latent_grid_f32(p, grid, &mut narrow);
    let rounded: Vec<f32> = got.iter().map(|&v| v as f32).collect();
    assert_eq!(narrow, rounded, "{what}: f32 outputs");
    if precision == Precision::F32 {
        let widened: Vec<f64> = narrow.iter().map(|&v| f64::from(v)).collect();
        assert_eq!(widened, got, "{what}: f32 outputs widened");
    }
}

/// The latent-grid pass — each layer's context and latent terms computed once — gives the
/// outputs of the full batch of pairs, for every activation, with and without re-injection,
/// for output widths on both sides of the few-rows kernel, in both precisions, and for
/// contexts where the varying latent fills no slot, one slot or several.
#[test]
fn latent_grid_pass_equals_the_full_batch() {
    let mut r = rng(40);
    // Two and three hidden layers; output widths on both sides of the few-rows kernel (≤ 4).
    for (case, (act, reinject, hidden, outputs, precision)) in [
        (Activation::Relu, true, vec![7, 19], 2, Precision::F64),
        (Activation::Relu, true, vec![7, 19], 2, Precision::F32),
        (Activation::Relu, true, vec![16, 19], 2, Precision::F32),
        (Activation::Relu, false, vec![8, 20], 1, Precision::F32),
        (Activation::Relu, true, vec![5, 16, 12], 2, Precision::F32),
        (Activation::Relu, true, vec![5, 16, 12], 2, Precision::F64),
        (Activation::Tanh, true, vec![7, 19], 1, Precision::F64),
        (Activation::Softplus, false, vec![7, 19], 3, Precision::F64),
        (Activation::Relu, false, vec![7, 19], 6, Precision::F32),
        (Activation::Sigmoid, true, vec![7, 19], 5, Precision::F64),
    ]
    .into_iter()
    .enumerate()
    {
        let net = Mlp::new(hidden)
            .activation(act)
            .forward_precision(precision);
        let (net, p, contexts, slots) = grid_case(net, reinject, outputs, &mut r);
        // 37 latents: two full 16-column blocks and a partial one.
        let latents = uniform(&mut r, 37 * 2, 1.5);
        let grid = ofm_dsl::network::LatentGrid {
            contexts: &contexts,
            slots: &slots,
            latents: &latents,
        };
        assert_eq!((grid.n_latents(), grid.len()), (37, 185));
        let batch = grid.to_batch();
        // Pair (t = 2, p = 3): both objects take z_3.
        assert_eq!(
            batch.sample(2 * 37 + 3).latents,
            &[latents[6], latents[7]].repeat(2)[..]
        );
        assert_grid_pass_is_the_batch(&net, &p, &grid, precision, &format!("case {case}"));
        // Then a grid that leaves slot 0 unused, on the scratch the call above filled: no
        // term of the previous grid may leak into this one.
        let slots = vec![vec![1], vec![], vec![1], vec![1], vec![]];
        let grid = ofm_dsl::network::LatentGrid {
            contexts: &contexts,
            slots: &slots,
            latents: &latents,
        };
        let what = format!("case {case}, slot 0 unused");
        assert_grid_pass_is_the_batch(&net, &p, &grid, precision, &what);
    }
}

/// On a chunk of nearby latents — an SMC cloud's chunk — most first-layer ReLUs keep their sign
/// over the chunk and the grid pass folds them away (the blocked product of the folded second
/// layer, or that product fused with a narrow output layer); the outputs stay those of the full
/// batch, for one, two and three hidden layers, narrow and wide outputs, one or several varying
/// slots, both precisions and a chunk that is not a whole number of vectors; then on a cloud
/// of three runs of the pass elsewhere, with the buffers of the first.
#[test]
fn latent_grid_pass_on_nearby_latents_equals_the_full_batch() {
    let mut r = rng(41);
    for (case, (reinject, hidden, outputs, precision)) in [
        // Fused with the output layer.
        (true, vec![16, 64], 2, Precision::F32),
        (true, vec![16, 64], 2, Precision::F64),
        (false, vec![12, 9], 1, Precision::F32),
        // The folded product, then the remaining layers.
        (true, vec![16, 20], 5, Precision::F32),
        (true, vec![16, 20, 8], 2, Precision::F64),
        (true, vec![16], 2, Precision::F32),
    ]
    .into_iter()
    .enumerate()
    {
        let net = Mlp::new(hidden).forward_precision(precision);
        let (net, p, contexts, slots) = grid_case(net, reinject, outputs, &mut r);
        // 45 latents within 0.02 of (0.4, −0.3).
        let latents: Vec<f64> = uniform(&mut r, 45 * 2, 0.02)
            .iter()
            .enumerate()
            .map(|(i, u)| [0.4, -0.3][i % 2] + u)
            .collect();
        let grid = ofm_dsl::network::LatentGrid {
            contexts: &contexts,
            slots: &slots,
            latents: &latents,
        };
        assert_grid_pass_is_the_batch(&net, &p, &grid, precision, &format!("case {case}"));
        // Then 150 latents elsewhere, on the buffers the pass above filled (its chunk's sign
        // ranges, folded weights and padding must not carry over): three runs of the pass
        // (64 + 64 + 22), nearby within each run, the runs 0.3 apart.
        assert_eq!(ofm_dsl::network::LATENT_CHUNK, 64);
        let latents: Vec<f64> = uniform(&mut r, 150 * 2, 0.02)
            .iter()
            .enumerate()
            .map(|(i, u)| [-0.5, 0.6][i % 2] + 0.3 * (i / 128) as f64 + u)
            .collect();
        let grid = ofm_dsl::network::LatentGrid {
            contexts: &contexts,
            slots: &slots,
            latents: &latents,
        };
        let what = format!("case {case}, second cloud");
        assert_grid_pass_is_the_batch(&net, &p, &grid, precision, &what);
    }
}

/// The GNN has no grid pass of its own: the default gives the full batch's outputs.
#[test]
fn latent_grid_default_is_the_full_batch() {
    let mut r = rng(41);
    let net = stacking_net(6, 2, Relation::AboveToBelow, Activation::Relu);
    let p = params_for(&net, &mut r);
    let contexts = batch_for(&stacking_dims(), 3, &[2, 3, 5], &mut r);
    let slots = vec![vec![1], vec![0, 2], vec![4]];
    let latents = uniform(&mut r, 4 * 3, 1.0);
    let grid = ofm_dsl::network::LatentGrid {
        contexts: &contexts,
        slots: &slots,
        latents: &latents,
    };
    let (mut want, mut got) = (Vec::new(), Vec::new());
    net.forward_batch(&p, &grid.to_batch(), &mut want);
    net.forward_latent_grid(&p, &grid, &mut got);
    assert_eq!(got, output_major(&want, net.io().outputs));
    assert_eq!(net.grid_precision(), Precision::F64);
    let mut narrow = Vec::new();
    net.forward_latent_grid_f32(&p, &grid, &mut narrow);
    assert_eq!(narrow, got.iter().map(|&v| v as f32).collect::<Vec<_>>());
}

/// A network that takes every pass of the GNN it wraps except the grid pass, and records the
/// largest batch its batched forward pass was handed.
#[derive(Clone, Debug)]
struct LargestBatch {
    net: GraphNet,
    largest: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl Network for LargestBatch {
    fn io(&self) -> IoDims {
        self.net.io()
    }
    fn layout(&self) -> ofm_dsl::network::ParamLayout {
        self.net.layout()
    }
    fn init<R: rand::Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        self.net.init(rng)
    }
    fn forward<D: ofm_dsl::scalar::Scalar>(&self, params: &[D], sample: &Sample<'_, D>) -> Vec<D> {
        self.net.forward(params, sample)
    }
    fn forward_batch(&self, params: &[f64], batch: &Batch, out: &mut Vec<f64>) {
        self.largest
            .fetch_max(batch.len(), std::sync::atomic::Ordering::Relaxed);
        self.net.forward_batch(params, batch, out)
    }
}

/// The default grid pass over more pairs than one pass takes: runs of at most
/// `GRID_PAIRS_PER_PASS` pairs (so a large grid does not grow a thread's buffers), each put in
/// place, the outputs those of the full batch bit for bit (a sample's outputs do not depend on
/// the batch around it).
#[test]
fn latent_grid_default_runs_bounded_passes() {
    use ofm_dsl::network::GRID_PAIRS_PER_PASS;
    let mut r = rng(43);
    let dims = IoDims {
        outputs: 2,
        ..stacking_dims()
    };
    let mut net = GraphNet::above_to_below(5).rounds(2);
    net.bind(&dims).unwrap();
    let p = params_for(&net, &mut r);
    let contexts = batch_for(&dims, 3, &[2, 4, 5], &mut r);
    let slots = vec![vec![0], vec![1, 3], vec![4]];
    // 3 × 700 pairs: two full runs and a partial one.
    let latents = uniform(&mut r, 700 * 3, 1.0);
    let grid = ofm_dsl::network::LatentGrid {
        contexts: &contexts,
        slots: &slots,
        latents: &latents,
    };
    assert!(
        grid.len() > 2 * GRID_PAIRS_PER_PASS && !grid.len().is_multiple_of(GRID_PAIRS_PER_PASS)
    );
    let mut want = Vec::new();
    net.forward_batch(&p, &grid.to_batch(), &mut want);
    let wrapped = LargestBatch {
        net,
        largest: Default::default(),
    };
    let mut got = Vec::new();
    wrapped.forward_latent_grid(&p, &grid, &mut got);
    assert_eq!(got, output_major(&want, 2));
    let largest = wrapped.largest.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(largest, GRID_PAIRS_PER_PASS);
}

/// A batch's outputs (`rows × outputs`) output-major (`outputs × rows`), as the grid pass
/// writes them.
fn output_major(by_row: &[f64], outputs: usize) -> Vec<f64> {
    (0..outputs)
        .flat_map(|j| by_row.iter().skip(j).step_by(outputs))
        .copied()
        .collect()
}

/// The per-sample tape sizes that the commands bound before a large pass: the throwing MLP's
/// layers (4 → 16, 16 + 2 → 64, 64 + 2 → 2) store their inputs and outputs; a graph network's
/// message count is that of the relation (enumerated with `sends`), and its tape is affine in
/// the messages and the nodes, so quadratic in the objects.
#[test]
fn tape_values_count_every_layers_inputs_and_outputs() {
    let mlp = throwing_net(Activation::Relu);
    assert_eq!(mlp.tape_values(), (4 + 16) + (18 + 64) + (66 + 2));
    for relation in [
        Relation::AboveToBelow,
        Relation::BelowToAbove,
        Relation::AllPairs,
    ] {
        let net = stacking_net(8, 2, relation, Activation::Relu);
        for n in 0..7 {
            let pairs = (0..n)
                .flat_map(|i| (0..n).map(move |j| (i, j)))
                .filter(|&(i, j)| relation.sends(i, j))
                .count();
            assert_eq!(net.messages(n), pairs, "{relation:?}, {n} objects");
        }
        // Solve tape(n) = c + a·messages(n) + b·n from n = 0, 1, 2 (messages 0, 0, 1 or 2),
        // then check it far out.
        let c = net.tape_values(0);
        let b = net.tape_values(1) - c;
        let a = (net.tape_values(2) - c - 2 * b) / net.messages(2);
        assert!(a > 0 && b > 0 && c > 0);
        for n in [5, 40, 300] {
            assert_eq!(net.tape_values(n), c + a * net.messages(n) + b * n);
        }
        assert_eq!(net.tape_values(usize::MAX), usize::MAX, "saturates");
    }
}
