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

/// `Σ ln x_i` with one logarithm per block of sixteen: each positive normal `x = m·2^e` with
/// `m ∈ [0.5, 1)` contributes `e` to an exact integer sum and `m` to a product (≥ 2^-16, so it
/// cannot underflow), whose logarithm is taken once. Differs from the plain sum by about 1e-15
/// per block (the product's sixteen roundings). Any zero, negative, subnormal, infinite or NaN
/// entry sends the whole sum to the plain `Σ ln x_i`, which gives the IEEE result for it.
#[inline]
pub(crate) fn sum_ln(xs: &[f64]) -> f64 {
    const MANTISSA: u64 = (1 << 52) - 1;
    const HALF_EXPONENT: u64 = 1022 << 52;
    let mut exponents = 0i64;
    let mut logs = 0.0;
    for block in xs.chunks(16) {
        // Eight independent products, so that the multiplications vectorise.
        let mut products = [1.0f64; 8];
        let mut regular = true;
        for (i, &x) in block.iter().enumerate() {
            let bits = x.to_bits();
            // Sign and exponent: a positive normal number has 1 ≤ field ≤ 2046.
            let field = (bits >> 52) as i64;
            regular &= (1..=2046).contains(&field);
            exponents += field - 1022;
            products[i % 8] *= f64::from_bits((bits & MANTISSA) | HALF_EXPONENT);
        }
        if !regular {
            return xs.iter().map(|x| x.ln()).sum();
        }
        logs += products.iter().product::<f64>().ln();
    }
    logs + exponents as f64 * std::f64::consts::LN_2
}

/// `e^x` for `f64` in straight-line code that LLVM vectorises (libm's `exp` is an opaque call):
/// Cody–Waite reduction `x = k ln 2 + r`, |r| ≤ ln 2 / 2, a degree-13 Taylor polynomial in `r`
/// (truncation error < 1e-17 relative) by fused multiply–adds, and `2^k` applied in two exact
/// halves so that overflow, underflow and subnormal results come out right. Within 1 ulp of
/// libm's `exp` over the whole finite range (the test sweeps it); NaN gives NaN, ±∞ give ∞ and
/// 0. Every operation is correctly rounded (software FMA where the CPU has none), so results are
/// the same on every machine.
#[inline(always)]
pub(crate) fn exp_vectorisable(x: f64) -> f64 {
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // Beyond these e^x is ∞ or 0 in f64; clamping keeps k in range (NaN passes through).
    let x = x.clamp(-746.0, 710.0);
    let k = (x * std::f64::consts::LOG2_E).round_ties_even();
    let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, x));
    // 1/n! for n = 13 down to 2.
    const C: [f64; 12] = [
        1.605_904_383_682_161_3e-10,
        2.087_675_698_786_81e-9,
        2.505_210_838_544_172e-8,
        2.755_731_922_398_589e-7,
        2.755_731_922_398_589_3e-6,
        2.480_158_730_158_73e-5,
        1.984_126_984_126_984e-4,
        1.388_888_888_888_889e-3,
        8.333_333_333_333_333e-3,
        4.166_666_666_666_666_4e-2,
        1.666_666_666_666_666_6e-1,
        0.5,
    ];
    let mut p = C[0];
    for &c in &C[1..] {
        p = p.mul_add(r, c);
    }
    let p = p.mul_add(r, 1.0).mul_add(r, 1.0);
    // 2^e for an integral e in [−1022, 1023], built in the float domain (no integer conversion,
    // so it vectorises without AVX-512DQ): the low bits of 2^52 + e + 1023 are e + 1023, which
    // shifted into the exponent field give 2^e. NaN gives some finite scale; p is NaN anyway.
    let pow2 = |e: f64| f64::from_bits((e + (1023.0 + 4_503_599_627_370_496.0)).to_bits() << 52);
    let k1 = (k * 0.5).floor();
    p * pow2(k1) * pow2(k - k1)
}

/// [`exp_vectorisable`] for `f32`: the same reduction with `ln 2` split for `f32`, a degree-7
/// Taylor polynomial (truncation error < 6e-9 relative on |r| ≤ ln 2 / 2) and `2^k` in two
/// exact halves. Within 1 ulp of the correctly rounded `e^x` over the whole finite range (the
/// test sweeps it against `f64`'s); NaN gives NaN, ±∞ give ∞ and 0.
#[inline(always)]
pub(crate) fn exp_vectorisable_f32(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Beyond these e^x is ∞ or 0 in f32; clamping keeps k in range (NaN passes through).
    let x = x.clamp(-104.0, 89.0);
    let k = (x * std::f32::consts::LOG2_E).round_ties_even();
    let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, x));
    // 1/n! for n = 7 down to 2.
    const C: [f32; 6] = [
        1.984_127e-4,
        1.388_888_9e-3,
        8.333_334e-3,
        4.166_666_8e-2,
        1.666_666_7e-1,
        0.5,
    ];
    let mut p = C[0];
    for &c in &C[1..] {
        p = p.mul_add(r, c);
    }
    let p = p.mul_add(r, 1.0).mul_add(r, 1.0);
    // 2^e for an integral e in [−126, 127], as for `f64`: the low bits of 2^23 + e + 127.
    let pow2 = |e: f32| f32::from_bits((e + (127.0 + 8_388_608.0)).to_bits() << 23);
    let k1 = (k * 0.5).floor();
    p * pow2(k1) * pow2(k - k1)
}

/// `ln x` for `f32` in straight-line code that LLVM vectorises (libm's `logf` is an opaque
/// call): `x = m·2^e` with `m ∈ [√½, √2)`, `ln m = 2 atanh(s)` for `s = (m − 1)/(m + 1)`,
/// `|s| ≤ 0.172`, by its odd series to `s⁹` (truncation error < 1e-9 relative), and `e ln 2` in
/// two parts. Within 1 ulp of the correctly rounded logarithm over the positive `f32`s,
/// subnormals included (the test sweeps them against `f64`'s); 0 gives −∞, +∞ gives ∞, and a
/// negative number or NaN gives NaN.
#[inline(always)]
pub(crate) fn ln_vectorisable_f32(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MANTISSA: u32 = (1 << 23) - 1;
    // Subnormals scaled into the normal range first (selected, so that the loop stays
    // branch-free).
    let subnormal = x < f32::MIN_POSITIVE;
    let (scaled, offset) = if subnormal {
        (x * 16_777_216.0, -24.0)
    } else {
        (x, 0.0)
    };
    let bits = scaled.to_bits();
    let mut e = ((bits >> 23) & 0xff) as f32 - 127.0 + offset;
    let mut m = f32::from_bits((bits & MANTISSA) | 0x3f80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1.0;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    // 2/n for n = 9 down to 3.
    let p = (2.0f32 / 9.0)
        .mul_add(s2, 2.0 / 7.0)
        .mul_add(s2, 2.0 / 5.0)
        .mul_add(s2, 2.0 / 3.0);
    let ln_m = (p * s2).mul_add(s, 2.0 * s);
    let finite = e.mul_add(LN2_HI, e.mul_add(LN2_LO, ln_m));
    if x > 0.0 && x < f32::INFINITY {
        finite
    } else if x == 0.0 {
        f32::NEG_INFINITY
    } else if x == f32::INFINITY {
        x
    } else {
        f32::NAN
    }
}

#[cfg(test)]
mod vectorisable_tests {
    use super::{exp_vectorisable, exp_vectorisable_f32, ln_vectorisable_f32, sum_ln};

    /// Within 1 ulp of libm's `exp` across the whole finite range, with the special values
    /// right.
    #[test]
    fn exp_matches_libm() {
        let mut worst = 0.0f64;
        let n = 200_000;
        for i in 0..=n {
            let x = -745.0 + 1454.7 * i as f64 / n as f64;
            let (got, want) = (exp_vectorisable(x), x.exp());
            if want == 0.0 || want.is_infinite() {
                assert_eq!(got, want, "{x}");
                continue;
            }
            // Relative to the spacing of f64 at `want` (subnormals: absolute, one ulp 5e-324).
            let ulp = (f64::from_bits(want.to_bits() + 1) - want).max(f64::from_bits(1));
            worst = worst.max((got - want).abs() / ulp);
        }
        assert!(worst <= 1.0, "worst error {worst} ulp");
        for x in [
            -1e-300f64, 0.0, 1e-300, 1e-10, 0.5, -0.5, 1.0, 700.0, -700.0, -740.0,
        ] {
            let ulp = f64::EPSILON * x.exp();
            assert!(
                (exp_vectorisable(x) - x.exp()).abs() <= ulp.max(f64::from_bits(1)),
                "{x}"
            );
        }
        assert_eq!(exp_vectorisable(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp_vectorisable(f64::INFINITY), f64::INFINITY);
        assert_eq!(exp_vectorisable(710.0), f64::INFINITY);
        assert!(exp_vectorisable(f64::NAN).is_nan());
        assert_eq!(exp_vectorisable(0.0), 1.0);
    }

    /// Within 1 ulp of the correctly rounded `e^x` (`f64`'s, rounded) across the whole finite
    /// `f32` range, with the special values right.
    #[test]
    fn exp_f32_matches_the_rounded_f64_exp() {
        let mut worst = 0.0f64;
        let n = 400_000;
        for i in 0..=n {
            let x = (-104.0 + 193.0 * i as f64 / n as f64) as f32;
            let (got, want) = (exp_vectorisable_f32(x), (x as f64).exp() as f32);
            if want == 0.0 || want.is_infinite() {
                // At the edges one side of the rounding may still be the smallest subnormal
                // or the largest finite value.
                assert!(
                    got == want || (got - want).abs() <= f32::from_bits(1) || got.is_infinite(),
                    "{x}: {got} vs {want}"
                );
                continue;
            }
            let ulp = (f32::from_bits(want.to_bits() + 1) - want).max(f32::from_bits(1));
            worst = worst.max(((got - want).abs() / ulp) as f64);
        }
        assert!(worst <= 1.0, "worst error {worst} ulp");
        assert_eq!(exp_vectorisable_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_vectorisable_f32(-200.0), 0.0);
        assert_eq!(exp_vectorisable_f32(f32::INFINITY), f32::INFINITY);
        assert_eq!(exp_vectorisable_f32(89.0), f32::INFINITY);
        assert!(exp_vectorisable_f32(f32::NAN).is_nan());
        assert_eq!(exp_vectorisable_f32(0.0), 1.0);
    }

    /// Within 1 ulp of the correctly rounded logarithm (`f64`'s, rounded) over every binade of
    /// the positive `f32`s, subnormals included, with the special values right.
    #[test]
    fn ln_f32_matches_the_rounded_f64_ln() {
        let mut worst = 0.0f64;
        // 4096 points in each of the 277 binades from the smallest subnormal to the largest.
        for e in -149..128 {
            for i in 0..4096 {
                let x = (2f64.powi(e) * (1.0 + i as f64 / 4096.0)) as f32;
                if x == 0.0 || x.is_infinite() {
                    continue;
                }
                let (got, want) = (ln_vectorisable_f32(x), (x as f64).ln() as f32);
                let ulp = f32::from_bits(want.abs().to_bits() + 1) - want.abs();
                worst = worst.max(((got - want).abs() / ulp) as f64);
            }
        }
        assert!(worst <= 1.0, "worst error {worst} ulp");
        assert_eq!(ln_vectorisable_f32(1.0), 0.0);
        assert_eq!(ln_vectorisable_f32(0.0), f32::NEG_INFINITY);
        assert_eq!(ln_vectorisable_f32(f32::INFINITY), f32::INFINITY);
        assert!(ln_vectorisable_f32(-1.0).is_nan());
        assert!(ln_vectorisable_f32(f32::NAN).is_nan());
        assert!(ln_vectorisable_f32(f32::NEG_INFINITY).is_nan());
    }

    /// The blocked sum of logarithms equals the plain one over wide exponent ranges and
    /// lengths that end mid-block, and defers to it for every irregular input.
    #[test]
    fn sum_ln_equals_the_plain_sum() {
        for len in [1usize, 15, 16, 17, 40, 161] {
            let xs: Vec<f64> = (0..len)
                .map(|i| {
                    let m = 0.1 + ((i * 7919) % 97) as f64 / 10.0;
                    m * 2f64.powi((i as i32 * 37) % 400 - 200)
                })
                .collect();
            let want: f64 = xs.iter().map(|x| x.ln()).sum();
            let got = sum_ln(&xs);
            // ≤ 16 roundings per block product, then one logarithm: ~1e-15 relative.
            assert!(
                (got - want).abs() <= 1e-13 * want.abs().max(1.0),
                "{len}: {got} vs {want}"
            );
        }
        let with = |bad: f64| {
            let mut xs = vec![2.0; 20];
            xs[17] = bad;
            sum_ln(&xs)
        };
        assert_eq!(with(0.0), f64::NEG_INFINITY);
        assert_eq!(with(f64::INFINITY), f64::INFINITY);
        assert!(with(-1.0).is_nan());
        assert!(with(f64::NAN).is_nan());
        let tiny = f64::MIN_POSITIVE / 8.0;
        let want = 19.0 * 2f64.ln() + tiny.ln();
        assert!((with(tiny) - want).abs() < 1e-12 * want.abs());
        assert_eq!(sum_ln(&[]), 0.0);
    }
}
