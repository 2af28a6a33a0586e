//! The default reverse pass for networks that implement only the generic forward pass:
//! exact vector–Jacobian products by chunked forward mode.
//!
//! Outputs and their cotangent are computed once in `f64`. Then, for each chunk of
//! [`CHUNK`] parameters, the parameters are seeded as [`DualSVec64<CHUNK>`] numbers and every
//! sample's forward pass is re-run, contracting the output derivatives with the cotangent; the
//! inputs of each sample are handled the same way with the parameters held constant. The cost is
//! `⌈n_params / CHUNK⌉ + ⌈n_inputs / CHUNK⌉` dual forward passes per sample — exact but slow, which
//! is why the built-in layers override [`Network::vjp_batch`] with an adjoint pass.

use super::{Batch, BatchGrads, Network, Sample};
use crate::scalar::DualSVec64;

/// Directions propagated per dual forward pass.
pub const CHUNK: usize = 8;

type D = DualSVec64<CHUNK>;

#[inline]
fn eps(x: &D, q: usize) -> f64 {
    x.eps.0.as_ref().map_or(0.0, |e| e[q])
}

/// Exact VJP of `net` over `batch` by chunked forward mode; see the module docs. Same contract
/// as [`Network::vjp_batch`]: adds dL/dθ into `grads.params` and writes the input gradients.
pub fn vjp_by_forward_mode<N: Network, F>(
    net: &N,
    params: &[f64],
    batch: &Batch,
    mut cotangent: F,
    grads: &mut BatchGrads,
) where
    F: FnMut(&[f64], &mut [f64]),
{
    let mut out = Vec::new();
    net.forward_batch(params, batch, &mut out);
    let mut d_out = vec![0.0; out.len()];
    cotangent(&out, &mut d_out);
    let n_samples = batch.len();
    if n_samples == 0 {
        return;
    }
    let n_out = out.len() / n_samples;

    // Inputs as constant duals, converted once for the whole batch.
    let to_dual = |v: &[f64]| v.iter().map(|&x| D::from_re(x)).collect::<Vec<_>>();
    let globals = to_dual(&batch.globals);
    let objects = to_dual(&batch.objects);
    let latents = to_dual(&batch.latents);
    let (g_dim, o_dim, l_dim) = (batch.globals_dim(), batch.object_dim(), batch.latent_dim());
    let dual_sample = |i: usize| {
        let (a, b) = (batch.offsets[i], batch.offsets[i + 1]);
        Sample {
            globals: &globals[i * g_dim..(i + 1) * g_dim],
            objects: &objects[a * o_dim..b * o_dim],
            latents: &latents[a * l_dim..b * l_dim],
            n_objects: b - a,
        }
    };

    // Parameters, CHUNK directions at a time.
    let mut dparams: Vec<D> = params.iter().map(|&x| D::from_re(x)).collect();
    for start in (0..params.len()).step_by(CHUNK) {
        let end = (start + CHUNK).min(params.len());
        for (q, p) in (start..end).enumerate() {
            dparams[p] = D::from_re(params[p]).derivative(q);
        }
        for i in 0..n_samples {
            let y = net.forward(&dparams, &dual_sample(i));
            let w = &d_out[i * n_out..(i + 1) * n_out];
            for (q, p) in (start..end).enumerate() {
                grads.params[p] += y.iter().zip(w).map(|(y, w)| eps(y, q) * w).sum::<f64>();
            }
        }
        for p in start..end {
            dparams[p] = D::from_re(params[p]);
        }
    }

    // Inputs of each sample ([globals, objects, latents] in order), CHUNK at a time.
    let mut g_buf: Vec<D> = Vec::new();
    let mut o_buf: Vec<D> = Vec::new();
    let mut l_buf: Vec<D> = Vec::new();
    for i in 0..n_samples {
        let (a, b) = (batch.offsets[i], batch.offsets[i + 1]);
        let ranges = [
            (i * g_dim, (i + 1) * g_dim),
            (a * o_dim, b * o_dim),
            (a * l_dim, b * l_dim),
        ];
        let sizes = ranges.map(|(s, e)| e - s);
        let total: usize = sizes.iter().sum();
        let w = &d_out[i * n_out..(i + 1) * n_out];
        g_buf.clear();
        g_buf.extend_from_slice(&globals[ranges[0].0..ranges[0].1]);
        o_buf.clear();
        o_buf.extend_from_slice(&objects[ranges[1].0..ranges[1].1]);
        l_buf.clear();
        l_buf.extend_from_slice(&latents[ranges[2].0..ranges[2].1]);
        for start in (0..total).step_by(CHUNK) {
            let end = (start + CHUNK).min(total);
            let seed = |bufs: [&mut Vec<D>; 3], on: bool| {
                for (q, k) in (start..end).enumerate() {
                    let (which, idx) = locate(k, &sizes);
                    let v = D::from_re(bufs[which][idx].re);
                    bufs[which][idx] = if on { v.derivative(q) } else { v };
                }
            };
            seed([&mut g_buf, &mut o_buf, &mut l_buf], true);
            let sample = Sample {
                globals: &g_buf,
                objects: &o_buf,
                latents: &l_buf,
                n_objects: b - a,
            };
            let y = net.forward(&dparams, &sample);
            for (q, k) in (start..end).enumerate() {
                let v: f64 = y.iter().zip(w).map(|(y, w)| eps(y, q) * w).sum();
                let (which, idx) = locate(k, &sizes);
                let target = match which {
                    0 => &mut grads.globals,
                    1 => &mut grads.objects,
                    _ => &mut grads.latents,
                };
                target[ranges[which].0 + idx] = v;
            }
            seed([&mut g_buf, &mut o_buf, &mut l_buf], false);
        }
    }
}

/// Which of the concatenated input blocks index `k` falls in, and where within it.
fn locate(k: usize, sizes: &[usize; 3]) -> (usize, usize) {
    if k < sizes[0] {
        (0, k)
    } else if k < sizes[0] + sizes[1] {
        (1, k - sizes[0])
    } else {
        (2, k - sizes[0] - sizes[1])
    }
}
