//! The scalar every differentiable function is written over.
//!
//! A function generic over [`Scalar`] runs with `f64` at no cost, and with num-dual numbers to get
//! exact derivatives by forward mode. Branch on `re`-style real parts only
//! (`x.re()`), never on derivative parts.

pub use num_dual::{Dual64, DualNum, DualSVec64, DualStruct};

/// A real number or a dual number over `f64`: the bound every generic function in ofm uses.
pub trait Scalar: DualNum<Primitive = f64> + Copy + Send + Sync {}

impl<T: DualNum<Primitive = f64> + Copy + Send + Sync> Scalar for T {}

/// Real part of a scalar.
#[inline]
pub fn re<D: Scalar>(x: D) -> f64 {
    x.re()
}

/// `ln(1 + e^x)`, stable for large |x|.
#[inline]
pub fn softplus<D: Scalar>(x: D) -> D {
    if x.re() > 0.0 {
        x + (-x).exp().ln_1p()
    } else {
        x.exp().ln_1p()
    }
}

/// Logistic sigmoid `1 / (1 + e^{-x})`, stable for large |x|.
#[inline]
pub fn sigmoid<D: Scalar>(x: D) -> D {
    if x.re() >= 0.0 {
        ((-x).exp() + 1.0).recip()
    } else {
        let e = x.exp();
        e / (e + 1.0)
    }
}

/// `ln σ(x) = −softplus(−x)`.
#[inline]
pub fn log_sigmoid<D: Scalar>(x: D) -> D {
    -softplus(-x)
}

/// `ln Σ exp(x_i)`, stable; `−∞` for an empty slice.
pub fn log_sum_exp(xs: &[f64]) -> f64 {
    let max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    max + xs.iter().map(|&x| (x - max).exp()).sum::<f64>().ln()
}

/// `ln Σ exp(x_i)` over any scalar, stable; `−∞` for an empty slice.
pub fn log_sum_exp_generic<D: Scalar>(xs: &[D]) -> D {
    let max = xs.iter().map(|x| x.re()).fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return D::from(max);
    }
    let sum = xs.iter().fold(D::zero(), |acc, &x| acc + (x - max).exp());
    sum.ln() + max
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softplus_is_stable_and_exact() {
        assert_eq!(softplus(1000.0), 1000.0);
        assert!((softplus(-1000.0f64)).abs() < 1e-300);
        assert!((softplus(0.0f64) - 2f64.ln()).abs() < 1e-15);
        let d = softplus(Dual64::new(0.3, 1.0));
        assert!((d.eps - sigmoid(0.3)).abs() < 1e-15);
    }

    #[test]
    fn log_sum_exp_handles_extremes() {
        assert!((log_sum_exp(&[1000.0, 1000.0]) - (1000.0 + 2f64.ln())).abs() < 1e-12);
        assert_eq!(log_sum_exp(&[]), f64::NEG_INFINITY);
        assert_eq!(log_sum_exp(&[f64::NEG_INFINITY, 0.0]), 0.0);
        let g = log_sum_exp_generic(&[Dual64::new(0.0, 1.0), Dual64::new(0.0, 0.0)]);
        assert!((g.eps - 0.5).abs() < 1e-15);
    }

    #[test]
    fn sigmoid_symmetry() {
        for &x in &[-40.0, -3.0, 0.0, 2.5, 40.0] {
            assert!((sigmoid(x) + sigmoid(-x) - 1.0f64).abs() < 1e-15);
            assert!((log_sigmoid(x) - sigmoid(x).ln()).abs() < 1e-12);
        }
    }
}
