//! The posterior of a *new* object's latent under a trained, frozen ensemble:
//! p(z) Π_t p(y_t | X_t, a_t, z, D) with the ensemble marginalised,
//! p(y_t | …, z) = (1/M) Σ_m p(y_t | X_t, a_t, z, θ_m).
//!
//! Other objects in a transition (e.g. the training block under a new block) are held at their
//! posterior means. Batched forms run one network pass per member over all (particle,
//! observation) pairs; the gradient for MALA comes from the adjoint pass.

use crate::target::LatentTarget;
use ofm_dsl::model::{DataError, Model, Transition};
use ofm_dsl::network::{Batch, BatchGrads, LatentGrid, Network, Precision, Sample};
use ofm_dsl::outcome::Likelihood;
use ofm_dsl::scalar::{Scalar, log_sum_exp, log_sum_exp_generic};
use std::cell::Cell;
use std::ops::Range;

/// The most (observation, particle) pairs of one grid pass of
/// [`EnsembleTarget::log_likelihood_batch`]. A thread keeps every member's outputs over a pass's
/// pairs: for 10 members of 2 outputs at most 2¹⁶ × 20 × 8 bytes ≈ 10 MB, where single passes
/// over a history of 15 000 observations took `ofm adapt` to 552 MB (docs/performance.md).
const PAIRS_PER_GRID: usize = 1 << 16;

/// Buffers of [`EnsembleTarget::log_likelihood_batch`] (one set per thread).
#[derive(Debug, Default)]
struct GridScratch {
    member_outputs: Vec<Vec<f64>>,
    /// The members' outputs of a network whose grid pass runs in `f32`.
    member_outputs_f32: Vec<Vec<f32>>,
    ys: Vec<f64>,
    by_row: Vec<f64>,
}

thread_local! {
    static GRID_SCRATCH: Cell<GridScratch> = Cell::new(GridScratch::default());
}

/// One observation in network units, with the slots the new object occupies.
#[derive(Clone, Debug)]
struct Observation {
    globals: Vec<f64>,
    features: Vec<f64>,
    /// Latents of every object; the new object's slots are overwritten per particle.
    latents: Vec<f64>,
    /// Object positions (within the transition) that are the new object.
    slots: Vec<usize>,
    /// Objects in the transition.
    n_objects: usize,
    /// Outcome in network units.
    y: f64,
}

/// The ensemble-marginal posterior target of one new object.
#[derive(Clone, Debug)]
pub struct EnsembleTarget<'a, N, L> {
    model: &'a Model<N, L>,
    obs: Vec<Observation>,
    log_jacobian: f64,
}

impl<'a, N: Network, L: Likelihood> EnsembleTarget<'a, N, L> {
    /// The target for the object with id `new_object` given its transitions `data` (other ids
    /// must be training objects with posteriors in the model).
    pub fn new(
        model: &'a Model<N, L>,
        data: &[Transition],
        new_object: usize,
    ) -> Result<Self, DataError> {
        let mut t = EnsembleTarget {
            model,
            obs: Vec::with_capacity(data.len()),
            log_jacobian: if model.outcome().is_continuous() {
                model.normalisation().log_outcome_scale()
            } else {
                0.0
            },
        };
        for tr in data {
            t.push(tr, new_object)?;
        }
        Ok(t)
    }

    /// Adds one more observation (the adaptation loop's newest datum).
    pub fn push(&mut self, tr: &Transition, new_object: usize) -> Result<(), DataError> {
        let index = self.obs.len();
        let known = self.model.posteriors().len().max(new_object + 1);
        self.model.check_transition(index, tr, Some(known))?;
        if let Some(&id) = tr
            .objects
            .iter()
            .find(|&&id| id != new_object && id >= self.model.posteriors().len())
        {
            return Err(DataError::UnknownObject {
                index,
                id,
                known: self.model.posteriors().len(),
            });
        }
        let d = self.model.latent_dim();
        let norm = self.model.normalisation();
        let mut globals = Vec::new();
        norm.globals.apply_rows(&tr.globals, &mut globals);
        let mut features = Vec::new();
        norm.objects.apply_rows(&tr.object_features, &mut features);
        let mut latents = Vec::with_capacity(tr.objects.len() * d);
        let mut slots = Vec::new();
        for (slot, &id) in tr.objects.iter().enumerate() {
            if id == new_object {
                slots.push(slot);
                latents.extend(std::iter::repeat_n(0.0, d));
            } else {
                latents.extend_from_slice(self.model.posteriors()[id].mean());
            }
        }
        self.obs.push(Observation {
            globals,
            features,
            latents,
            slots,
            n_objects: tr.objects.len(),
            y: self.model.outcome_to_model(tr.outcome),
        });
        Ok(())
    }

    /// The model.
    pub fn model(&self) -> &Model<N, L> {
        self.model
    }

    fn push_row(&self, batch: &mut Batch, o: &Observation, z: &[f64], scratch: &mut Vec<f64>) {
        let d = z.len();
        scratch.clear();
        scratch.extend_from_slice(&o.latents);
        for &s in &o.slots {
            scratch[s * d..(s + 1) * d].copy_from_slice(z);
        }
        batch.push_objects(&o.globals, &o.features, scratch, o.n_objects);
    }

    /// [`log_likelihood_batch`](LatentTarget::log_likelihood_batch) by grid passes of at most
    /// `max_pairs` (observation, particle) pairs (at least one observation each), so that the
    /// members' outputs a thread keeps stay the same size however long the history. Each
    /// particle's terms are added in the observations' order, as in one pass.
    fn log_likelihood_by_grids(
        &self,
        particles: &[f64],
        range: Range<usize>,
        out: &mut [f64],
        max_pairs: usize,
    ) {
        if range.is_empty() {
            out.fill(0.0);
            return;
        }
        // Each sum starts where `Iterator::sum` starts, at −0.0, as the sums of one pass did.
        out.fill(-0.0);
        let per_grid = (max_pairs / out.len().max(1)).max(1);
        for start in range.clone().step_by(per_grid) {
            self.add_grid_log_likelihood(particles, start..(start + per_grid).min(range.end), out);
        }
    }

    /// Adds `Σ_{t ∈ range} log p(y_t | z_p)` to `out[p]`, by one grid pass per member.
    fn add_grid_log_likelihood(&self, particles: &[f64], range: Range<usize>, out: &mut [f64]) {
        let n_p = out.len();
        let n_t = range.len();
        let net = self.model.net();
        // Every (observation, particle) pair, with the new object's slots taking the particle.
        let mut contexts = Batch::for_dims(&net.io());
        let mut slots = Vec::with_capacity(n_t);
        for o in &self.obs[range.clone()] {
            contexts.push_objects(&o.globals, &o.features, &o.latents, o.n_objects);
            slots.push(o.slots.clone());
        }
        let grid = LatentGrid {
            contexts: &contexts,
            slots: &slots,
            latents: particles,
        };
        let m = self.model.n_members();
        // This thread's buffers, reused across calls: the outputs of a member over the grid
        // run to megabytes, and fresh ones would be zeroed and page-faulted every time.
        let mut s = GRID_SCRATCH.take();
        // Grid row t·n_p + p is observation t with particle p.
        s.ys.clear();
        s.ys.extend((0..n_t * n_p).map(|r| self.obs[range.start + r / n_p].y));
        s.by_row.resize(n_t * n_p, 0.0);
        // Each member's outputs over the grid, then the ensemble mixture at every pair; in
        // `f32` when the pass runs in `f32`, whose outputs widening would not make more exact.
        let (outcome, rows) = (self.model.outcome(), &mut s.by_row[..n_t * n_p]);
        match net.grid_precision() {
            Precision::F32 => {
                s.member_outputs_f32.resize_with(m, Vec::new);
                for (k, outputs) in s.member_outputs_f32.iter_mut().enumerate() {
                    net.forward_latent_grid_f32(self.model.member_params(k), &grid, outputs);
                }
                let members: Vec<&[f32]> = s.member_outputs_f32[..m]
                    .iter()
                    .map(Vec::as_slice)
                    .collect();
                outcome.log_mean_likelihood_rows_f32(&members, &s.ys, rows);
            }
            Precision::F64 => {
                s.member_outputs.resize_with(m, Vec::new);
                for (k, outputs) in s.member_outputs.iter_mut().enumerate() {
                    net.forward_latent_grid(self.model.member_params(k), &grid, outputs);
                }
                let members: Vec<&[f64]> =
                    s.member_outputs[..m].iter().map(Vec::as_slice).collect();
                outcome.log_mean_likelihood_rows(&members, &s.ys, rows);
            }
        }
        // Added over observations in order, per particle.
        for (p, o) in out.iter_mut().enumerate() {
            for t in 0..n_t {
                *o += s.by_row[t * n_p + p] - self.log_jacobian;
            }
        }
        GRID_SCRATCH.set(s);
    }
}

impl<N: Network, L: Likelihood> LatentTarget for EnsembleTarget<'_, N, L> {
    fn dim(&self) -> usize {
        self.model.latent_dim()
    }

    fn n_observations(&self) -> usize {
        self.obs.len()
    }

    fn log_prior<D: Scalar>(&self, z: &[D]) -> D {
        self.model.prior().log_density(z)
    }

    fn log_likelihood<D: Scalar>(&self, z: &[D], t: usize) -> D {
        let o = &self.obs[t];
        let d = z.len();
        let mut latents: Vec<D> = o.latents.iter().map(|&v| D::from(v)).collect();
        for &s in &o.slots {
            latents[s * d..(s + 1) * d].copy_from_slice(z);
        }
        let globals: Vec<D> = o.globals.iter().map(|&v| D::from(v)).collect();
        let features: Vec<D> = o.features.iter().map(|&v| D::from(v)).collect();
        let sample = Sample {
            globals: &globals,
            objects: &features,
            latents: &latents,
            n_objects: o.n_objects,
        };
        let m = self.model.n_members();
        let lps: Vec<D> = (0..m)
            .map(|k| {
                let params: Vec<D> = self
                    .model
                    .member_params(k)
                    .iter()
                    .map(|&v| D::from(v))
                    .collect();
                let out = self.model.net().forward(&params, &sample);
                self.model.outcome().log_likelihood(&out, o.y)
            })
            .collect();
        log_sum_exp_generic(&lps) - (m as f64).ln() - self.log_jacobian
    }

    fn log_likelihood_batch(&self, particles: &[f64], range: Range<usize>, out: &mut [f64]) {
        self.log_likelihood_by_grids(particles, range, out, PAIRS_PER_GRID);
    }

    fn log_posterior_and_grad(&self, z: &[f64], n: usize) -> (f64, Vec<f64>) {
        let d = self.dim();
        let (lprior, gprior) = crate::target::log_prior_and_grad(self, z);
        let mut grad = gprior;
        if n == 0 {
            return (lprior, grad);
        }
        let net = self.model.net();
        let n_out = net.io().outputs;
        let mut batch = Batch::for_dims(&net.io());
        let mut scratch = Vec::new();
        for t in 0..n {
            self.push_row(&mut batch, &self.obs[t], z, &mut scratch);
        }
        let m = self.model.n_members();
        // Per member: log p_{m,t} and ∂ log p_{m,t}/∂(latent rows) from one adjoint pass.
        let mut lp = vec![0.0; m * n];
        let mut dz = vec![vec![0.0; batch.latents.len()]; m];
        let mut grads = BatchGrads::zeros(0, &batch);
        let mut g = vec![0.0; n_out];
        for k in 0..m {
            grads.reset_inputs(&batch);
            net.vjp_batch_inputs(
                self.model.member_params(k),
                &batch,
                |out, d_out| {
                    for (t, (o, dd)) in out
                        .chunks_exact(n_out)
                        .zip(d_out.chunks_exact_mut(n_out))
                        .enumerate()
                    {
                        lp[k * n + t] =
                            self.model
                                .outcome()
                                .log_likelihood_and_grad(o, self.obs[t].y, &mut g);
                        dd.copy_from_slice(&g);
                    }
                },
                &mut grads,
            );
            dz[k].copy_from_slice(&grads.latents);
        }
        let log_m = (m as f64).ln();
        let mut value = lprior;
        let mut row_start = 0; // object-row offset of observation t in the batch
        for t in 0..n {
            let col: Vec<f64> = (0..m).map(|k| lp[k * n + t]).collect();
            let lse = log_sum_exp(&col);
            value += lse - log_m - self.log_jacobian;
            let n_obj = self.obs[t].n_objects;
            for k in 0..m {
                let w = (col[k] - lse).exp();
                for &s in &self.obs[t].slots {
                    let base = (row_start + s) * d;
                    for j in 0..d {
                        grad[j] += w * dz[k][base + j];
                    }
                }
            }
            row_start += n_obj;
        }
        (value, grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ofm_dsl::prelude::*;

    /// A throwing-shaped model: a 2-d latent, two observed inputs, a Gaussian head.
    fn throwing_like(members: usize, net: Mlp, seed: u64) -> Model<Mlp, Gaussian> {
        Model::builder()
            .objects(Latents::per_object(2).prior(Prior::standard()))
            .observed(Features::new(&["angle", "spin"]))
            .dynamics(Ensemble::of(members, net))
            .outcome(Gaussian::heteroscedastic().min_scale(0.1))
            .seed(seed)
            .build()
            .unwrap()
    }

    /// `n` transitions of object 0.
    fn throws(n: usize) -> Vec<Transition> {
        (0..n)
            .map(|i| Transition {
                objects: vec![0],
                object_features: vec![],
                globals: vec![0.3 * i as f64 - 1.0, 0.5 - 0.2 * i as f64],
                outcome: 0.4 * i as f64 - 1.2,
            })
            .collect()
    }

    /// The batched likelihood (grid pass, one-pass mixture) equals the generic per-observation
    /// likelihood summed over the range, in both forward precisions.
    #[test]
    fn batched_likelihood_equals_the_generic_one() {
        for precision in [Precision::F64, Precision::F32] {
            let net = Mlp::new([16, 24])
                .reinject_latents()
                .forward_precision(precision);
            let model = throwing_like(4, net, 3);
            let data = throws(7);
            let target = EnsembleTarget::new(&model, &data, 0).unwrap();
            // 21 particles: a full 16-lane block of the fused kernel and a partial one.
            let particles: Vec<f64> = (0..42)
                .map(|i| ((i * 37) % 17) as f64 * 0.25 - 2.0)
                .collect();
            let mut got = vec![0.0; 21];
            target.log_likelihood_batch(&particles, 2..7, &mut got);
            // Grids of two observations (and a last of one), or of one: the same bits.
            for max_pairs in [2 * 21, 1] {
                let mut by_grids = vec![0.0; 21];
                target.log_likelihood_by_grids(&particles, 2..7, &mut by_grids, max_pairs);
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&by_grids),
                    bits(&got),
                    "{precision:?}, {max_pairs} pairs a grid"
                );
            }
            for (p, g) in got.iter().enumerate() {
                let z = &particles[2 * p..2 * p + 2];
                let want: f64 = (2..7).map(|t| target.log_likelihood::<f64>(z, t)).sum();
                // f64: the same sums reordered (≪ 1e-10). f32: outputs carry ~1e-6 relative
                // error, which σ ≥ 0.1 and residuals of a few units turn into ≲ 1e-3 per term.
                let tol = if precision == Precision::F64 {
                    1e-10
                } else {
                    5e-3
                };
                assert!(
                    (g - want).abs() <= tol * want.abs().max(1.0),
                    "{precision:?} particle {p}: {g} vs {want}"
                );
            }
        }
    }

    /// MALA's value and gradient over a history (one input-only adjoint pass per member, then
    /// the mixture's weights) equal num-dual forward mode through the generic posterior. The
    /// same products summed in another order: 1e-10 relative.
    #[test]
    fn posterior_gradient_equals_forward_mode_through_the_generic_posterior() {
        struct Generic<'a, 'm>(&'a EnsembleTarget<'m, Mlp, Gaussian>, usize);
        impl crate::target::GenericObjective for Generic<'_, '_> {
            fn eval<D: Scalar>(&self, z: &[D]) -> D {
                let mut acc = self.0.log_prior(z);
                for t in 0..self.1 {
                    acc += self.0.log_likelihood(z, t);
                }
                acc
            }
        }
        let model = throwing_like(3, Mlp::new([16, 24]).reinject_latents(), 4);
        let data = throws(6);
        let target = EnsembleTarget::new(&model, &data, 0).unwrap();
        for z in [[0.3, -0.7], [-1.2, 0.4], [0.0, 1.5]] {
            for n in [0, 1, 6] {
                let (v, g) = target.log_posterior_and_grad(&z, n);
                let (want_v, want_g) = crate::target::value_and_gradient(&Generic(&target, n), &z);
                assert!(
                    (v - want_v).abs() <= 1e-10 * want_v.abs().max(1.0),
                    "{z:?} {n}"
                );
                for (a, b) in g.iter().zip(&want_g) {
                    assert!(
                        (a - b).abs() <= 1e-10 * b.abs().max(1.0),
                        "{z:?} {n}: {a} vs {b}"
                    );
                }
            }
        }
    }
}
