//! The posterior of one object's latent, as the adaptation engines see it.
//!
//! A [`LatentTarget`] is the unnormalised density `p(z) Π_t p(y_t | z)` over a latent `z ∈ R^d`,
//! written once generic over the scalar so that `f64` evaluates it and num-dual numbers
//! differentiate it. Engines (SMC, VI) only ever talk to this trait; what sits behind it (a trained
//! ensemble, a closed-form test model) is the implementor's business.

use std::ops::Range;

use ofm_dsl::scalar::{Dual64, DualSVec64, Scalar};

/// The unnormalised posterior of one object's latent: prior × likelihood of its observations.
pub trait LatentTarget: Sync {
    /// Latent dimension.
    fn dim(&self) -> usize;

    /// Number of observations available.
    fn n_observations(&self) -> usize;

    /// log p(z), over any scalar.
    fn log_prior<D: Scalar>(&self, z: &[D]) -> D;

    /// log p(y_t | z) for observation t, over any scalar (ensemble-marginal in ofm's use).
    fn log_likelihood<D: Scalar>(&self, z: &[D], t: usize) -> D;

    /// For each particle p (rows of the row-major `particles`, `dim` wide):
    /// `out[p] = Σ_{t ∈ range} log p(y_t | z_p)`. Default: loops over `log_likelihood`.
    ///
    /// Implementors may override this to evaluate many particles at once (one batched network
    /// pass). The engines call it on chunks of nearby particles whose make-up is a function of
    /// the particles alone (never of the thread count), so the value for a particle may depend
    /// on the other particles of its batch through rounding only: a network's grid pass, for
    /// one, skips the ReLUs that keep their sign over each run of
    /// [`LATENT_CHUNK`](ofm_dsl::network::LATENT_CHUNK) particles of the batch.
    fn log_likelihood_batch(&self, particles: &[f64], range: Range<usize>, out: &mut [f64]) {
        let d = self.dim();
        if d == 0 {
            let v: f64 = range.map(|t| self.log_likelihood::<f64>(&[], t)).sum();
            out.iter_mut().for_each(|o| *o = v);
            return;
        }
        for (z, o) in particles.chunks_exact(d).zip(out.iter_mut()) {
            *o = range
                .clone()
                .map(|t| self.log_likelihood::<f64>(z, t))
                .sum();
        }
    }

    /// ∇_z [log p(z) + Σ_{t<n} log p(y_t | z)] and its value, for MALA. Default: num-dual forward
    /// mode on the generic functions (one `Dual64` pass per dimension, or `DualSVec64<N>` for
    /// small N).
    fn log_posterior_and_grad(&self, z: &[f64], n: usize) -> (f64, Vec<f64>) {
        value_and_gradient(&Posterior { target: self, n }, z)
    }
}

/// ∇_z log p(z) and its value, by forward mode on [`LatentTarget::log_prior`].
///
/// Tempered targets `p(z) L(z)^λ` need the prior's gradient apart from the likelihood's; the
/// trait's [`LatentTarget::log_posterior_and_grad`] only gives their sum.
pub fn log_prior_and_grad<T: LatentTarget + ?Sized>(target: &T, z: &[f64]) -> (f64, Vec<f64>) {
    value_and_gradient(&Prior { target }, z)
}

/// A scalar function of `z` written once over [`Scalar`], so that it can be evaluated in `f64`
/// and differentiated with any num-dual type. (Closures cannot be generic over the scalar.)
pub trait GenericObjective {
    /// Evaluate at `z`.
    fn eval<D: Scalar>(&self, z: &[D]) -> D;
}

/// `log p(z) + Σ_{t<n} log p(y_t | z)` of a target.
struct Posterior<'a, T: ?Sized> {
    target: &'a T,
    n: usize,
}

impl<T: LatentTarget + ?Sized> GenericObjective for Posterior<'_, T> {
    fn eval<D: Scalar>(&self, z: &[D]) -> D {
        let mut acc = self.target.log_prior(z);
        for t in 0..self.n {
            acc += self.target.log_likelihood(z, t);
        }
        acc
    }
}

/// `log p(z)` of a target.
struct Prior<'a, T: ?Sized> {
    target: &'a T,
}

impl<T: LatentTarget + ?Sized> GenericObjective for Prior<'_, T> {
    fn eval<D: Scalar>(&self, z: &[D]) -> D {
        self.target.log_prior(z)
    }
}

/// Value and gradient of `f` at `z` by num-dual forward mode.
///
/// For `1 ≤ d ≤ 8` one pass with a statically sized gradient (`DualSVec64<d>`); above that, one
/// `Dual64` pass per coordinate (ofm's latents are small, so that branch is never the hot path).
pub fn value_and_gradient<F: GenericObjective + ?Sized>(f: &F, z: &[f64]) -> (f64, Vec<f64>) {
    match z.len() {
        0 => (f.eval::<f64>(&[]), Vec::new()),
        1 => svec_pass::<1, F>(f, z),
        2 => svec_pass::<2, F>(f, z),
        3 => svec_pass::<3, F>(f, z),
        4 => svec_pass::<4, F>(f, z),
        5 => svec_pass::<5, F>(f, z),
        6 => svec_pass::<6, F>(f, z),
        7 => svec_pass::<7, F>(f, z),
        8 => svec_pass::<8, F>(f, z),
        d => {
            let mut grad = vec![0.0; d];
            let mut value = 0.0;
            let mut zd: Vec<Dual64> = z.iter().map(|&x| Dual64::from_re(x)).collect();
            for i in 0..d {
                zd[i].eps = 1.0;
                let r = f.eval::<Dual64>(&zd);
                zd[i].eps = 0.0;
                grad[i] = r.eps;
                value = r.re;
            }
            (value, grad)
        }
    }
}

fn svec_pass<const N: usize, F: GenericObjective + ?Sized>(f: &F, z: &[f64]) -> (f64, Vec<f64>) {
    let zd: Vec<DualSVec64<N>> = z
        .iter()
        .enumerate()
        .map(|(i, &x)| DualSVec64::<N>::from_re(x).derivative(i))
        .collect();
    let r = f.eval(&zd);
    // A function that does not depend on z at all leaves the derivative part empty (`None`).
    let grad = match r.eps.0.as_ref() {
        Some(g) => (0..N).map(|i| g[i]).collect(),
        None => vec![0.0; N],
    };
    (r.re, grad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `log p(z) = −½|z|²`, `log p(y_t | z) = −½ c_t (z·u − y_t)²` with `u = (1, 2, …, d)`.
    struct Quadratic {
        d: usize,
        c: Vec<f64>,
        y: Vec<f64>,
    }

    impl LatentTarget for Quadratic {
        fn dim(&self) -> usize {
            self.d
        }
        fn n_observations(&self) -> usize {
            self.y.len()
        }
        fn log_prior<D: Scalar>(&self, z: &[D]) -> D {
            z.iter().fold(D::zero(), |acc, &x| acc + x * x) * -0.5
        }
        fn log_likelihood<D: Scalar>(&self, z: &[D], t: usize) -> D {
            let r = z
                .iter()
                .enumerate()
                .fold(D::zero(), |acc, (i, &x)| acc + x * (i + 1) as f64)
                - self.y[t];
            r * r * (-0.5 * self.c[t])
        }
    }

    impl Quadratic {
        fn exact(&self, z: &[f64], n: usize) -> (f64, Vec<f64>) {
            let dot: f64 = z.iter().enumerate().map(|(i, x)| x * (i + 1) as f64).sum();
            let mut v = -0.5 * z.iter().map(|x| x * x).sum::<f64>();
            let mut g: Vec<f64> = z.iter().map(|x| -x).collect();
            for t in 0..n {
                let r = dot - self.y[t];
                v -= 0.5 * self.c[t] * r * r;
                for (i, gi) in g.iter_mut().enumerate() {
                    *gi -= self.c[t] * r * (i + 1) as f64;
                }
            }
            (v, g)
        }
    }

    #[test]
    fn default_gradient_matches_the_analytic_one_on_both_paths() {
        // d = 3 takes the DualSVec64 path, d = 11 the per-coordinate Dual64 path.
        for d in [1, 3, 8, 11] {
            let target = Quadratic {
                d,
                c: vec![0.7, 2.0, 0.1],
                y: vec![0.3, -1.0, 2.5],
            };
            let z: Vec<f64> = (0..d).map(|i| 0.1 * i as f64 - 0.4).collect();
            for n in 0..=3 {
                let (v, g) = target.log_posterior_and_grad(&z, n);
                let (ve, ge) = target.exact(&z, n);
                assert!((v - ve).abs() < 1e-12 * ve.abs().max(1.0), "d={d} n={n}");
                for (a, b) in g.iter().zip(&ge) {
                    assert!((a - b).abs() < 1e-12 * b.abs().max(1.0), "d={d} n={n}");
                }
            }
            let (vp, gp) = log_prior_and_grad(&target, &z);
            let (ve, ge) = target.exact(&z, 0);
            assert!((vp - ve).abs() < 1e-14);
            assert_eq!(gp, ge);
        }
    }

    #[test]
    fn default_batch_sums_the_requested_observations() {
        let target = Quadratic {
            d: 2,
            c: vec![1.0, 1.0, 1.0],
            y: vec![0.0, 1.0, 2.0],
        };
        let particles = [0.5, 0.0, 1.0, 1.0];
        let mut out = [0.0; 2];
        target.log_likelihood_batch(&particles, 1..3, &mut out);
        for (p, o) in out.iter().enumerate() {
            let z = &particles[2 * p..2 * p + 2];
            let expected = target.log_likelihood(z, 1) + target.log_likelihood(z, 2);
            assert_eq!(*o, expected);
        }
    }

    #[test]
    fn a_constant_function_has_zero_gradient() {
        struct Constant;
        impl GenericObjective for Constant {
            fn eval<D: Scalar>(&self, _z: &[D]) -> D {
                D::from(3.0)
            }
        }
        assert_eq!(
            value_and_gradient(&Constant, &[1.0, 2.0]),
            (3.0, vec![0.0, 0.0])
        );
    }
}
