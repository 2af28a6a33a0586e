//! First-order optimisers over flat parameter vectors.
//!
//! An optimiser is an immutable configuration ([`Adam`], [`Sgd`]) plus a serialisable state
//! ([`AdamState`], [`SgdState`]) that the engine keeps inside its own state, so checkpoints
//! capture the moment estimates too. Steps minimise: `params` moves against `grad`.
//!
//! ```
//! use ofm_inference::optim::{Adam, Optimizer};
//!
//! let adam = Adam::default(); // lr 1e-3, betas (0.9, 0.999), eps 1e-8
//! let mut state = adam.init_state(2);
//! let mut params = [1.0, -1.0];
//! adam.step(&mut state, &mut params, &[0.5, -2.0]);
//! // Adam's first step has size ≈ lr in every coordinate, whatever the gradient's scale.
//! assert!((params[0] - (1.0 - 1e-3)).abs() < 1e-10);
//! assert!((params[1] - (-1.0 + 1e-3)).abs() < 1e-10);
//! ```

use core::fmt::Debug;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Invalid optimiser settings or mismatched vector lengths.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum OptimError {
    /// The learning rate must be finite and positive.
    #[error("learning rate must be finite and > 0, got {lr}")]
    LearningRate {
        /// The rejected value.
        lr: f64,
    },
    /// A moment-decay rate must lie in [0, 1).
    #[error("{name} must lie in [0, 1), got {value}")]
    Decay {
        /// Which parameter (`"beta1"`, `"beta2"` or `"momentum"`).
        name: &'static str,
        /// The rejected value.
        value: f64,
    },
    /// Adam's epsilon must be finite and positive.
    #[error("eps must be finite and > 0, got {eps}")]
    Epsilon {
        /// The rejected value.
        eps: f64,
    },
    /// Parameters, gradient and optimiser state must have the same length.
    #[error("length mismatch: {params} parameters, {grad} gradient entries, state for {state}")]
    LengthMismatch {
        /// Number of parameters.
        params: usize,
        /// Number of gradient entries.
        grad: usize,
        /// Length the state was initialised for.
        state: usize,
    },
}

/// A first-order optimiser: immutable settings, mutable per-run state.
pub trait Optimizer {
    /// Per-parameter state (moments, step count); serialisable for checkpoints.
    type State: Clone + Debug + Serialize + DeserializeOwned;

    /// Fresh state for `n` parameters.
    fn init_state(&self, n: usize) -> Self::State;

    /// Number of parameters `state` was initialised for.
    fn state_len(state: &Self::State) -> usize;

    /// Update `params` in place by one step against `grad`. Allocates nothing.
    ///
    /// The caller guarantees `grad` is finite (engines check before stepping so that a bad
    /// gradient is reported, not applied).
    ///
    /// # Panics
    /// If `params`, `grad` and `state` differ in length — a programming error; use
    /// [`Optimizer::try_step`] where the lengths come from user data (e.g. a checkpoint).
    fn step(&self, state: &mut Self::State, params: &mut [f64], grad: &[f64]);

    /// [`Optimizer::step`] after checking lengths; never panics.
    ///
    /// # Errors
    /// [`OptimError::LengthMismatch`] if the three lengths differ; nothing is changed then.
    fn try_step(
        &self,
        state: &mut Self::State,
        params: &mut [f64],
        grad: &[f64],
    ) -> Result<(), OptimError> {
        let n = Self::state_len(state);
        if params.len() != n || grad.len() != n {
            return Err(OptimError::LengthMismatch {
                params: params.len(),
                grad: grad.len(),
                state: n,
            });
        }
        self.step(state, params, grad);
        Ok(())
    }
}

/// The first non-finite entry of `values` as `(index, value)`, if any.
///
/// Engines call this on a loss gradient before [`Optimizer::step`] so the offending
/// coordinate can be named in the rejection.
#[must_use]
pub fn first_non_finite(values: &[f64]) -> Option<(usize, f64)> {
    // `x · 0` is ±0 for a finite x and NaN otherwise, so one vectorised sum in eight chains
    // says whether to look; the search runs only when something is there to name.
    let mut chains = [0.0f64; 8];
    let blocks = values.chunks_exact(8);
    let tail = blocks.remainder();
    for block in blocks {
        for (c, &x) in chains.iter_mut().zip(block) {
            *c += x * 0.0;
        }
    }
    let all_finite = chains.iter().chain(tail).all(|v| v.is_finite());
    if all_finite {
        return None;
    }
    values
        .iter()
        .copied()
        .enumerate()
        .find(|(_, v)| !v.is_finite())
}

fn check_lr(lr: f64) -> Result<f64, OptimError> {
    if lr.is_finite() && lr > 0.0 {
        Ok(lr)
    } else {
        Err(OptimError::LearningRate { lr })
    }
}

fn check_decay(name: &'static str, value: f64) -> Result<f64, OptimError> {
    if (0.0..1.0).contains(&value) {
        Ok(value)
    } else {
        Err(OptimError::Decay { name, value })
    }
}

fn assert_lengths(params: usize, grad: usize, state: usize) {
    assert!(
        params == state && grad == state,
        "optimiser length mismatch: {params} parameters, {grad} gradient entries, state for {state}"
    );
}

/// Adam (Kingma & Ba 2015) with bias correction:
/// `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
/// `θ ← θ − lr · m̂ / (√v̂ + ε)` with `m̂ = m/(1−β₁ᵗ)`, `v̂ = v/(1−β₂ᵗ)`.
///
/// Defaults: `lr = 1e-3`, `beta1 = 0.9`, `beta2 = 0.999`, `eps = 1e-8`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "AdamParams")]
pub struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

/// Unvalidated serde form of [`Adam`].
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AdamParams {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl TryFrom<AdamParams> for Adam {
    type Error = OptimError;
    fn try_from(p: AdamParams) -> Result<Self, OptimError> {
        Adam::new(p.lr, p.beta1, p.beta2, p.eps)
    }
}

impl Default for Adam {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

impl Adam {
    /// Adam with every setting given.
    ///
    /// # Errors
    /// [`OptimError::LearningRate`] unless `lr` is finite and > 0; [`OptimError::Decay`]
    /// unless both betas lie in [0, 1); [`OptimError::Epsilon`] unless `eps` is finite and > 0.
    pub fn new(lr: f64, beta1: f64, beta2: f64, eps: f64) -> Result<Self, OptimError> {
        if !(eps.is_finite() && eps > 0.0) {
            return Err(OptimError::Epsilon { eps });
        }
        Ok(Self {
            lr: check_lr(lr)?,
            beta1: check_decay("beta1", beta1)?,
            beta2: check_decay("beta2", beta2)?,
            eps,
        })
    }

    /// Default Adam with learning rate `lr`.
    ///
    /// # Errors
    /// [`OptimError::LearningRate`] unless `lr` is finite and > 0.
    pub fn with_lr(lr: f64) -> Result<Self, OptimError> {
        Ok(Self {
            lr: check_lr(lr)?,
            ..Self::default()
        })
    }

    /// The learning rate.
    #[must_use]
    pub fn lr(&self) -> f64 {
        self.lr
    }

    /// First-moment decay β₁.
    #[must_use]
    pub fn beta1(&self) -> f64 {
        self.beta1
    }

    /// Second-moment decay β₂.
    #[must_use]
    pub fn beta2(&self) -> f64 {
        self.beta2
    }

    /// Denominator offset ε.
    #[must_use]
    pub fn eps(&self) -> f64 {
        self.eps
    }
}

/// Adam's state: first and second moment estimates and the number of steps taken.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    /// First-moment (mean) estimate, one per parameter.
    pub m: Vec<f64>,
    /// Second-moment (uncentred variance) estimate, one per parameter.
    pub v: Vec<f64>,
    /// Steps taken so far.
    pub t: u64,
}

impl Optimizer for Adam {
    type State = AdamState;

    fn init_state(&self, n: usize) -> AdamState {
        AdamState {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    fn state_len(state: &AdamState) -> usize {
        // A deserialised state may have unequal moment vectors; report the shorter so the
        // length check in try_step rejects it.
        if state.m.len() == state.v.len() {
            state.m.len()
        } else {
            usize::MAX
        }
    }

    fn step(&self, state: &mut AdamState, params: &mut [f64], grad: &[f64]) {
        assert_lengths(params.len(), grad.len(), state.m.len());
        assert_lengths(params.len(), grad.len(), state.v.len());
        state.t += 1;
        adam_update(
            self.constants(state.t),
            params,
            grad,
            (&mut state.m, &mut state.v),
        );
    }
}

impl Adam {
    /// The [`step`](Optimizer::step) from `(state, params)` written into `(next, next_params)`
    /// (resized to fit), leaving the inputs untouched: an engine computes a step it may still
    /// reject without copying the parameters and moments first. Bit-identical to `step`.
    ///
    /// # Panics
    /// If `params`, `grad` and `state` differ in length, as [`step`](Optimizer::step).
    pub fn step_into(
        &self,
        state: &AdamState,
        params: &[f64],
        grad: &[f64],
        next: &mut AdamState,
        next_params: &mut Vec<f64>,
    ) {
        assert_lengths(params.len(), grad.len(), state.m.len());
        assert_lengths(params.len(), grad.len(), state.v.len());
        let n = params.len();
        next.t = state.t + 1;
        next_params.resize(n, 0.0);
        next.m.resize(n, 0.0);
        next.v.resize(n, 0.0);
        adam_update_into(
            self.constants(next.t),
            (params, grad, &state.m, &state.v),
            (next_params, &mut next.m, &mut next.v),
        );
    }

    /// The per-step constants of step `t` (counted from 1).
    fn constants(&self, t: u64) -> StepConstants {
        // t as f64 is exact up to 2^53 steps; powf once per step, not per parameter.
        let t = t as f64;
        let bc1 = 1.0 - self.beta1.powf(t);
        let bc2 = 1.0 - self.beta2.powf(t);
        StepConstants {
            step_size: self.lr / bc1,
            beta1: self.beta1,
            beta2: self.beta2,
            eps: self.eps,
            inv_sqrt_bc2: bc2.sqrt().recip(),
        }
    }
}

/// What one Adam step applies to every coordinate.
#[derive(Clone, Copy, Debug)]
struct StepConstants {
    step_size: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    inv_sqrt_bc2: f64,
}

impl StepConstants {
    /// `(p, m, v)` after the step with gradient `g`. `lr·(m/bc1)/(√(v/bc2) + eps)` is computed as
    /// `(lr/bc1)·m/(√v·(1/√bc2) + eps)`, close to PyTorch's arrangement: one division per
    /// parameter instead of three (they dominate the update).
    #[inline(always)]
    fn coordinate(self, p: f64, g: f64, m: f64, v: f64) -> (f64, f64, f64) {
        let m = self.beta1 * m + (1.0 - self.beta1) * g;
        let v = self.beta2 * v + (1.0 - self.beta2) * g * g;
        let p = p - self.step_size * m / (v.sqrt() * self.inv_sqrt_bc2 + self.eps);
        (p, m, v)
    }
}

/// Adam's per-coordinate update, compiled per instruction set (its square roots and divisions
/// vectorise eight lanes wide under AVX-512) and picked at run time.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn adam_update(
    constants: StepConstants,
    params: &mut [f64],
    grad: &[f64],
    (m, v): (&mut [f64], &mut [f64]),
) {
    for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(m).zip(v) {
        (*p, *m, *v) = constants.coordinate(*p, g, *m, *v);
    }
}

/// [`adam_update`] out of place: reads the old values and writes the new.
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
fn adam_update_into(
    constants: StepConstants,
    (params, grad, m, v): (&[f64], &[f64], &[f64], &[f64]),
    (next_params, next_m, next_v): (&mut [f64], &mut [f64], &mut [f64]),
) {
    let old = params.iter().zip(grad).zip(m).zip(v);
    let new = next_params.iter_mut().zip(next_m).zip(next_v);
    for ((((&p, &g), &m), &v), ((p_new, m_new), v_new)) in old.zip(new) {
        (*p_new, *m_new, *v_new) = constants.coordinate(p, g, m, v);
    }
}

/// Stochastic gradient descent with heavy-ball momentum (PyTorch convention):
/// `u ← μu + g`, `θ ← θ − lr · u`. With `momentum = 0` this is plain `θ ← θ − lr · g`.
///
/// Defaults: `lr = 1e-2`, `momentum = 0`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SgdParams")]
pub struct Sgd {
    lr: f64,
    momentum: f64,
}

/// Unvalidated serde form of [`Sgd`].
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SgdParams {
    lr: f64,
    momentum: f64,
}

impl TryFrom<SgdParams> for Sgd {
    type Error = OptimError;
    fn try_from(p: SgdParams) -> Result<Self, OptimError> {
        Sgd::new(p.lr, p.momentum)
    }
}

impl Default for Sgd {
    fn default() -> Self {
        Self {
            lr: 1e-2,
            momentum: 0.0,
        }
    }
}

impl Sgd {
    /// SGD with learning rate `lr` and momentum `momentum`.
    ///
    /// # Errors
    /// [`OptimError::LearningRate`] unless `lr` is finite and > 0; [`OptimError::Decay`]
    /// unless `momentum` lies in [0, 1).
    pub fn new(lr: f64, momentum: f64) -> Result<Self, OptimError> {
        Ok(Self {
            lr: check_lr(lr)?,
            momentum: check_decay("momentum", momentum)?,
        })
    }

    /// The learning rate.
    #[must_use]
    pub fn lr(&self) -> f64 {
        self.lr
    }

    /// The momentum coefficient μ.
    #[must_use]
    pub fn momentum(&self) -> f64 {
        self.momentum
    }
}

/// SGD's state: the momentum buffer and the number of steps taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SgdState {
    /// Momentum buffer `u`, one per parameter (all zero and unused when momentum is 0).
    pub velocity: Vec<f64>,
    /// Steps taken so far.
    pub t: u64,
}

impl Optimizer for Sgd {
    type State = SgdState;

    fn init_state(&self, n: usize) -> SgdState {
        SgdState {
            velocity: vec![0.0; n],
            t: 0,
        }
    }

    fn state_len(state: &SgdState) -> usize {
        state.velocity.len()
    }

    fn step(&self, state: &mut SgdState, params: &mut [f64], grad: &[f64]) {
        assert_lengths(params.len(), grad.len(), state.velocity.len());
        state.t += 1;
        let mu = self.momentum;
        for ((p, &g), u) in params.iter_mut().zip(grad).zip(state.velocity.iter_mut()) {
            *u = mu * *u + g;
            *p -= self.lr * *u;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gradient of f(x) = ½ Σ aᵢ (xᵢ − cᵢ)², an ill-conditioned quadratic (condition 100).
    fn quad_grad(x: &[f64], grad: &mut [f64]) {
        const A: [f64; 3] = [1.0, 10.0, 100.0];
        const C: [f64; 3] = [1.0, -2.0, 0.5];
        for i in 0..3 {
            grad[i] = A[i] * (x[i] - C[i]);
        }
    }

    /// `step_into` is `step` on a copy, bit for bit, over several steps, and leaves its
    /// inputs as they were.
    #[test]
    fn adam_step_into_equals_step() {
        let adam = Adam::new(0.05, 0.8, 0.95, 1e-6).unwrap();
        let mut x = vec![0.3, -1.0, 2.0, 0.0, 5.0, -0.25, 1e-3, 7.0, 0.5];
        let mut state = adam.init_state(x.len());
        let (mut next, mut next_x) = (adam.init_state(0), Vec::new());
        for step in 0..5 {
            let grad: Vec<f64> = x
                .iter()
                .enumerate()
                .map(|(i, v)| v * (i as f64 - 3.0) + step as f64)
                .collect();
            let (before, before_state) = (x.clone(), state.clone());
            adam.step_into(&state, &x, &grad, &mut next, &mut next_x);
            assert_eq!((&x, &state), (&before, &before_state));
            adam.step(&mut state, &mut x, &grad);
            assert_eq!((&next_x, &next), (&x, &state));
        }
    }

    fn max_err(x: &[f64]) -> f64 {
        let c = [1.0, -2.0, 0.5];
        x.iter()
            .zip(c)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn adam_matches_hand_computed_steps() {
        // Reference values computed independently in Python with the formulas of
        // Kingma & Ba (Algorithm 1): lr 0.1, betas (0.9, 0.999), eps 1e-8, θ₀ = 1,
        // g₁ = 2, g₂ = -1.
        //   m₁ = 0.2, v₁ = 0.004, θ₁ = 1 - 0.1·2/(2+1e-8)
        //   m₂ = 0.08, v₂ = 0.004996, m̂₂ = 0.08/0.19, v̂₂ = 0.004996/0.001999
        let adam = Adam::new(0.1, 0.9, 0.999, 1e-8).unwrap();
        let mut s = adam.init_state(1);
        let mut p = [1.0];
        adam.step(&mut s, &mut p, &[2.0]);
        assert!((s.m[0] - 0.2).abs() < 1e-15);
        assert!((s.v[0] - 0.004).abs() < 1e-15);
        assert!((p[0] - 0.900_000_000_5).abs() < 1e-12, "{}", p[0]);
        adam.step(&mut s, &mut p, &[-1.0]);
        assert_eq!(s.t, 2);
        assert!((s.m[0] - 0.08).abs() < 1e-15);
        assert!((s.v[0] - 0.004_996).abs() < 1e-15);
        // θ₂ = θ₁ − 0.1 · (0.08/0.19) / (√(0.004996/0.001999) + 1e-8) = 0.8733662967024315
        assert!((p[0] - 0.873_366_296_702_431_5).abs() < 1e-14, "{}", p[0]);
    }

    #[test]
    fn sgd_matches_hand_computed_steps() {
        // lr 0.1, μ 0.5, θ₀ = 1, g = 2 then 2:
        //   u₁ = 2,           θ₁ = 1 − 0.2 = 0.8
        //   u₂ = 0.5·2 + 2 = 3, θ₂ = 0.8 − 0.3 = 0.5
        let sgd = Sgd::new(0.1, 0.5).unwrap();
        let mut s = sgd.init_state(1);
        let mut p = [1.0];
        sgd.step(&mut s, &mut p, &[2.0]);
        assert!((p[0] - 0.8).abs() < 1e-15);
        sgd.step(&mut s, &mut p, &[2.0]);
        assert!((s.velocity[0] - 3.0).abs() < 1e-15);
        assert!((p[0] - 0.5).abs() < 1e-15);
        // Without momentum SGD is θ − lr·g exactly.
        let plain = Sgd::new(0.25, 0.0).unwrap();
        let mut s = plain.init_state(2);
        let mut p = [1.0, 2.0];
        plain.step(&mut s, &mut p, &[4.0, -4.0]);
        assert_eq!(p, [0.0, 3.0]);
    }

    #[test]
    fn adam_converges_on_ill_conditioned_quadratic() {
        // Deterministic; Adam with constant lr settles within O(lr) of the optimum and
        // keeps shrinking as m and v decay together. 3000 steps at lr 0.01 reach 1.3e-6
        // (measured); tolerance 1e-4. A broken bias correction or sign would be off by O(1).
        let adam = Adam::with_lr(0.01).unwrap();
        let mut s = adam.init_state(3);
        let mut x = [5.0, 5.0, 5.0];
        let mut g = [0.0; 3];
        for _ in 0..3000 {
            quad_grad(&x, &mut g);
            adam.step(&mut s, &mut x, &g);
        }
        assert!(max_err(&x) < 1e-4, "{x:?}");
    }

    #[test]
    fn sgd_with_momentum_converges_on_ill_conditioned_quadratic() {
        // lr·a_max = 1.5 < 2(1+μ) keeps the stiff coordinate stable; every coordinate is
        // underdamped, so errors contract like √μ ≈ 0.95 per step: 500 steps give ~1e-11
        // (measured 2.2e-11), against a tolerance of 1e-10.
        let sgd = Sgd::new(0.015, 0.9).unwrap();
        let mut s = sgd.init_state(3);
        let mut x = [5.0, 5.0, 5.0];
        let mut g = [0.0; 3];
        for _ in 0..500 {
            quad_grad(&x, &mut g);
            sgd.step(&mut s, &mut x, &g);
        }
        assert!(max_err(&x) < 1e-10, "{x:?}");
    }

    #[test]
    fn constructors_reject_bad_settings() {
        assert_eq!(
            Adam::new(0.0, 0.9, 0.999, 1e-8),
            Err(OptimError::LearningRate { lr: 0.0 })
        );
        assert_eq!(
            Adam::new(1e-3, 1.0, 0.999, 1e-8),
            Err(OptimError::Decay {
                name: "beta1",
                value: 1.0
            })
        );
        assert_eq!(
            Adam::new(1e-3, 0.9, -0.1, 1e-8),
            Err(OptimError::Decay {
                name: "beta2",
                value: -0.1
            })
        );
        assert_eq!(
            Adam::new(1e-3, 0.9, 0.999, 0.0),
            Err(OptimError::Epsilon { eps: 0.0 })
        );
        assert!(matches!(
            Adam::with_lr(f64::NAN),
            Err(OptimError::LearningRate { .. })
        ));
        assert_eq!(
            Sgd::new(0.1, 1.5),
            Err(OptimError::Decay {
                name: "momentum",
                value: 1.5
            })
        );
        assert_eq!(
            Sgd::new(f64::INFINITY, 0.0),
            Err(OptimError::LearningRate { lr: f64::INFINITY })
        );
    }

    #[test]
    fn deserialisation_validates_settings() {
        let ok: Adam =
            serde_json::from_str(r#"{"lr":0.01,"beta1":0.9,"beta2":0.99,"eps":1e-8}"#).unwrap();
        assert_eq!(ok.beta2(), 0.99);
        let err = serde_json::from_str::<Adam>(r#"{"lr":-1,"beta1":0.9,"beta2":0.99,"eps":1e-8}"#)
            .unwrap_err();
        assert!(err.to_string().contains("learning rate"), "{err}");
        let err = serde_json::from_str::<Sgd>(r#"{"lr":0.1,"momentum":1}"#).unwrap_err();
        assert!(err.to_string().contains("momentum"), "{err}");
        let sgd = Sgd::new(0.1, 0.5).unwrap();
        let back: Sgd = serde_json::from_str(&serde_json::to_string(&sgd).unwrap()).unwrap();
        assert_eq!(back, sgd);
    }

    #[test]
    fn try_step_rejects_mismatched_lengths_without_changes() {
        let adam = Adam::default();
        let mut s = adam.init_state(2);
        let mut p = [1.0, 2.0, 3.0];
        let err = adam.try_step(&mut s, &mut p, &[0.1, 0.2, 0.3]).unwrap_err();
        assert_eq!(
            err,
            OptimError::LengthMismatch {
                params: 3,
                grad: 3,
                state: 2
            }
        );
        assert_eq!(p, [1.0, 2.0, 3.0]);
        assert_eq!(s.t, 0);
        // A corrupted state (unequal moments) is rejected, not indexed out of bounds.
        let mut bad = AdamState {
            m: vec![0.0; 2],
            v: vec![0.0; 1],
            t: 0,
        };
        assert!(adam.try_step(&mut bad, &mut p[..2], &[0.0, 0.0]).is_err());
        let sgd = Sgd::default();
        let mut s = sgd.init_state(1);
        assert!(sgd.try_step(&mut s, &mut p[..1], &[0.0, 1.0]).is_err());
        assert!(sgd.try_step(&mut s, &mut p[..1], &[1.0]).is_ok());
    }

    #[test]
    fn state_roundtrips_through_json() {
        let adam = Adam::default();
        let mut s = adam.init_state(2);
        let mut p = [0.3, -0.7];
        adam.step(&mut s, &mut p, &[0.123, -4.56]);
        let back: AdamState = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!(back.t, 1);
        assert_eq!(back.m.len(), 2);
    }

    #[test]
    fn first_non_finite_names_the_coordinate() {
        assert_eq!(first_non_finite(&[1.0, 2.0]), None);
        let (i, v) = first_non_finite(&[1.0, f64::NAN, f64::INFINITY]).unwrap();
        assert_eq!(i, 1);
        assert!(v.is_nan());
        // In the vectorised blocks and in the tail, and for either infinity.
        for len in [8, 17, 40] {
            for at in [0, 7, len - 1] {
                for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                    let mut v = vec![1.5; len];
                    v[at] = bad;
                    v[len - 1] = if at == len - 1 { bad } else { -2.0 };
                    let (i, got) = first_non_finite(&v).unwrap();
                    assert_eq!(i, at);
                    assert_eq!(got.to_bits(), bad.to_bits());
                }
            }
            assert_eq!(first_non_finite(&vec![f64::MAX; len]), None);
        }
    }
}
