//! Elementwise nonlinearities: generic over the scalar, plus a fast `f64` value-and-derivative
//! path for the adjoint pass whose derivatives come from num-dual.

use crate::scalar::{Dual64, Scalar, softplus};
use serde::{Deserialize, Serialize};

/// An elementwise activation function.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// `x` (a linear layer).
    Identity,
    /// `max(x, 0)`; its derivative at 0 is taken as 0.
    #[default]
    Relu,
    /// `tanh x`.
    Tanh,
    /// `ln(1 + eˣ)`.
    Softplus,
    /// `1 / (1 + e⁻ˣ)`.
    Sigmoid,
}

// The smooth activations below are written so that an `f64` and a dual number evaluate the
// very same floating-point operations on their real parts — num-dual divides by multiplying with
// the reciprocal, so they multiply by `recip()` rather than divide. The batched path (values from
// `Dual64`) then agrees bit for bit with the generic `f64` forward pass.

/// `tanh x` as `−m · (2 + m)⁻¹` with `m = expm1(−2|x|)`, odd-extended. num-dual's own `tanh` is
/// `sinh / cosh`, which is `∞/∞ = NaN` for |x| ≳ 710; this form never overflows and keeps full
/// relative accuracy near 0.
#[inline]
fn tanh<D: Scalar>(x: D) -> D {
    if x.re() >= 0.0 {
        let m = (x * -2.0).exp_m1();
        -m * (m + 2.0).recip()
    } else {
        let m = (x * 2.0).exp_m1();
        m * (m + 2.0).recip()
    }
}

/// `1 / (1 + e⁻ˣ)`, stable for large |x| (see the note above on `recip`).
#[inline]
fn sigmoid<D: Scalar>(x: D) -> D {
    if x.re() >= 0.0 {
        ((-x).exp() + 1.0).recip()
    } else {
        let e = x.exp();
        e * (e + 1.0).recip()
    }
}

impl Activation {
    /// Whether the activation's derivative needs its own pass (anything but identity and ReLU,
    /// whose adjoint reads the layer's output).
    pub(crate) fn is_smooth(self) -> bool {
        !matches!(self, Activation::Identity | Activation::Relu)
    }

    /// The activation at `x`, over any scalar (branches on the real part only).
    #[inline]
    pub fn apply<D: Scalar>(self, x: D) -> D {
        match self {
            Activation::Identity => x,
            Activation::Relu => {
                if x.re() > 0.0 {
                    x
                } else {
                    D::zero()
                }
            }
            Activation::Tanh => tanh(x),
            Activation::Softplus => softplus(x),
            Activation::Sigmoid => sigmoid(x),
        }
    }

    /// Value and derivative at `x`. The smooth activations differentiate their generic
    /// [`apply`](Activation::apply) with a [`Dual64`], so the adjoint pass uses exactly the
    /// function the forward pass evaluates.
    #[inline]
    pub fn value_and_derivative(self, x: f64) -> (f64, f64) {
        match self {
            Activation::Identity => (x, 1.0),
            Activation::Relu => {
                if x > 0.0 {
                    (x, 1.0)
                } else {
                    (0.0, 0.0)
                }
            }
            smooth => {
                let d = smooth.apply(Dual64::new(x, 1.0));
                (d.re, d.eps)
            }
        }
    }

    /// Applies the activation in place to `values` and writes each derivative into `derivs`
    /// (same length). This is the batched forward step that the adjoint pass later consumes.
    pub fn apply_batch(self, values: &mut [f64], derivs: &mut [f64]) {
        debug_assert_eq!(values.len(), derivs.len());
        super::kernel::activate_with_derivative(self, values, derivs);
    }

    /// The He/Kaiming gain for a layer followed by this activation: the factor by which the
    /// initial weights' scale is multiplied so that activations keep their variance through
    /// depth (√2 for ReLU, 5/3 for tanh, 1 otherwise).
    pub fn gain(self) -> f64 {
        match self {
            Activation::Relu => std::f64::consts::SQRT_2,
            Activation::Tanh => 5.0 / 3.0,
            Activation::Identity | Activation::Softplus | Activation::Sigmoid => 1.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [Activation; 5] = [
        Activation::Identity,
        Activation::Relu,
        Activation::Tanh,
        Activation::Softplus,
        Activation::Sigmoid,
    ];

    #[test]
    fn derivatives_match_finite_differences() {
        for act in ALL {
            for &x in &[-3.1, -0.7, 0.2, 1.3, 25.0, -25.0] {
                let (v, d) = act.value_and_derivative(x);
                assert_eq!(v, act.apply(x));
                let h = 1e-6;
                let fd = (act.apply(x + h) - act.apply(x - h)) / (2.0 * h);
                // Central differences have O(h²) ≈ 1e-12 truncation error and ≈ 1e-10
                // rounding error for these O(1) functions.
                assert!((d - fd).abs() < 1e-8, "{act:?} at {x}: {d} vs {fd}");
            }
        }
    }

    #[test]
    fn tanh_is_accurate_and_never_overflows() {
        for &x in &[-30.0, -2.0, -1e-9, 0.0, 1e-12, 0.3, 5.0, 800.0] {
            let t: f64 = Activation::Tanh.apply(x);
            // Within a few ulps of the C library's tanh everywhere.
            assert!(
                (t - x.tanh()).abs() <= 4.0 * f64::EPSILON * x.tanh().abs(),
                "{x}"
            );
        }
        for &x in &[-800.0, 800.0, 1e5] {
            let d = Activation::Tanh.apply(Dual64::new(x, 1.0));
            assert_eq!((d.re.abs(), d.eps), (1.0, 0.0), "{x}");
        }
    }

    #[test]
    fn relu_derivative_at_zero_is_zero_and_batch_agrees() {
        assert_eq!(Activation::Relu.value_and_derivative(0.0), (0.0, 0.0));
        for act in ALL {
            let xs = [-2.0, -0.0, 0.0, 0.5, 3.0];
            let mut v = xs;
            let mut d = [f64::NAN; 5];
            act.apply_batch(&mut v, &mut d);
            for i in 0..5 {
                assert_eq!((v[i], d[i]), act.value_and_derivative(xs[i]));
            }
        }
    }

    #[test]
    fn serde_names_are_snake_case() {
        let s = serde_json::to_string(&Activation::Softplus).unwrap();
        assert_eq!(s, "\"softplus\"");
        let a: Activation = serde_json::from_str("\"relu\"").unwrap();
        assert_eq!(a, Activation::Relu);
    }
}
