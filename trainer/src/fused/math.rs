//! `exp`, `erf` and GELU for `f32`, written without library calls so that a loop over a
//! slice of them vectorises (libm's scalar `erff` was 4.5% of a `tiny` training step).
//!
//! Accuracy, checked by the tests against f64 references: `exp` within 2e-7 relative over
//! its range, `erf` within 2e-7 absolute everywhere.

/// `exp(x)`: `2^n p(r)` with `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and `p` the Taylor
/// polynomial of degree 7 (its remainder below 6e-9). Inputs are clamped to `[-87, 88]`, the
/// normal range of the result.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // 1.5 * 2^23: adding it rounds to a whole number n, which then sits in the sum's low
    // bits (its bits are ROUND's plus n), so 2^n is made from bits alone: no float-to-int
    // conversion, which would keep the loop from vectorising.
    const ROUND: f32 = 12_582_912.0;
    // ln 2 in two parts, the first with few enough bits that `n * LN2_HI` is exact.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let v = x * std::f32::consts::LOG2_E + ROUND;
    let n = v - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 5040.0;
    for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = p * r + c;
    }
    p * f32::from_bits(v.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23)
}

/// The coefficients of `q(t)`, highest power first, in `erfc(a) = t exp(-a^2 + q(t))` with
/// `t = 1 / (1 + a / 2)`: a least-squares fit of degree 10 over `a` in [0, 10], made for
/// this file (its error in f64 is 2.4e-8).
#[allow(clippy::excessive_precision)] // the fit's digits as printed, rounded to f32 here
const ERFC_FIT: [f32; 11] = [
    -1.322_038_9e-1,
    9.185_590_8e-1,
    -2.660_384_4,
    4.065_858_5,
    -3.407_748_5,
    1.589_637_1,
    -6.848_514_5e-1,
    2.197_643_9e-1,
    3.553_123_4e-1,
    1.001_627_5,
    -1.265_570_7,
];

/// `erf(x)`: below 0.5 its Maclaurin series to `x^11` (remainder below 2e-8), where
/// `1 - erfc` would lose bits; above, from the fit of `erfc`. Both are computed and one
/// selected, so a loop over it has no branch.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.5 * a);
    let mut q = ERFC_FIT[0];
    for &c in &ERFC_FIT[1..] {
        q = q * t + c;
    }
    let far = 1.0 - t * exp(q - a * a);
    // 2 / sqrt(pi) (1 - a^2/3 + a^4/10 - a^6/42 + a^8/216 - a^10/1320) a.
    let a2 = a * a;
    let mut s = -1.0 / 1320.0;
    for c in [1.0 / 216.0, -1.0 / 42.0, 1.0 / 10.0, -1.0 / 3.0, 1.0] {
        s = s * a2 + c;
    }
    let near = std::f32::consts::FRAC_2_SQRT_PI * s * a;
    (if a < 0.5 { near } else { far }).copysign(x)
}

/// GELU, `x Phi(x)`, as burn's `gelu` (the exact form, not the tanh approximation).
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// GELU's derivative, `Phi(x) + x phi(x)`.
#[inline(always)]
pub fn gelu_slope(x: f32) -> f32 {
    // 1 / sqrt(2 pi).
    const INV_SQRT_2PI: f32 = 0.398_942_3;
    0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2)) + x * INV_SQRT_2PI * exp(-0.5 * x * x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// erf in f64: its Maclaurin series up to 3 (exact to about 1e-12 there), and beyond
    /// `1 - erfc` from erfc's asymptotic series to its fifth term (error below 1e-8 from 3).
    fn erf_f64(x: f64) -> f64 {
        let a = x.abs();
        if a > 3.0 {
            let y = 1.0 / (a * a);
            let series = 1.0 - y / 2.0 + 3.0 * y * y / 4.0 - 15.0 * y.powi(3) / 8.0 + 105.0 * y.powi(4) / 16.0;
            return x.signum() * (1.0 - (-a * a).exp() / (a * std::f64::consts::PI.sqrt()) * series);
        }
        let (mut term, mut sum) = (x, x);
        for n in 1..200 {
            term *= -x * x / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    fn grid() -> impl Iterator<Item = f32> {
        (-120_000..=120_000).map(|i| i as f32 / 10_000.0)
    }

    #[test]
    fn exp_is_within_2e7_relative() {
        for x in (-8_700..=8_800).map(|i| i as f32 / 100.0) {
            let want = (x as f64).exp();
            let rel = ((exp(x) as f64 - want) / want).abs();
            assert!(rel < 2e-7, "exp({x}) = {} against {want}: {rel:e}", exp(x));
        }
        assert_eq!(exp(-1000.0), exp(-87.0), "clamped below");
        assert!(exp(1000.0).is_finite(), "clamped above");
    }

    #[test]
    fn erf_is_within_2e7_absolute() {
        for x in grid() {
            let err = (erf(x) as f64 - erf_f64(x as f64)).abs();
            assert!(err < 2e-7, "erf({x}) = {} against {}: {err:e}", erf(x), erf_f64(x as f64));
        }
        assert_eq!(erf(0.0), 0.0);
        assert_eq!(erf(50.0), 1.0);
        assert_eq!(erf(-50.0), -1.0);
    }

    #[test]
    fn gelus_slope_is_its_derivative() {
        for x in grid().step_by(37) {
            let h = 1e-3f64;
            let g = |x: f64| 0.5 * x * (1.0 + erf_f64(x / std::f64::consts::SQRT_2));
            let numeric = (g(x as f64 + h) - g(x as f64 - h)) / (2.0 * h);
            assert!((gelu_slope(x) as f64 - numeric).abs() < 1e-5, "at {x}: {} against {numeric}", gelu_slope(x));
            assert!((gelu(x) as f64 - g(x as f64)).abs() < 2e-6 * (1.0 + x.abs() as f64), "gelu({x})");
        }
    }
}
