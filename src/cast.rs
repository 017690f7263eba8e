//! The one float → integer conversion the numeric core cannot write safely
//! and fast: `x as i32` in one vectorisable instruction.
//!
//! Rust's `as` saturates (NaN → 0, out of range → the limit) and compiles to
//! `llvm.fptosi.sat`, which LLVM's loop vectoriser leaves scalar on x86-64.
//! Inside i32's range `as` is a plain truncation, which the hardware does for
//! 16 lanes at once (`vcvttps2dq`), but only `f32::to_int_unchecked` asks
//! for it, and it is `unsafe`: undefined for a value whose truncation does
//! not fit. [`f32_to_i32_checked`] establishes that range itself, so it is a
//! safe function for every input; `src/filter/` (`forbid(unsafe_code)`)
//! calls it.

/// 2^31 as f32.
const TWO_POW_31: f32 = 2_147_483_648.0;

/// `(x as i32, true)` when |x| < 2^31, else `(0, false)` (NaN, ±Inf and every
/// |x| ≥ 2^31, including −2^31 itself, which the caller then converts the
/// slow way). Vectorises to a compare, a masked move and `vcvttps2dq`.
#[inline(always)]
pub(crate) fn f32_to_i32_checked(x: f32) -> (i32, bool) {
    let in_range = x.abs() < TWO_POW_31; // false for NaN
    let x = if in_range { x } else { 0.0 };
    // SAFETY: |x| < 2^31 here (or x = 0), so trunc(x) ∈ (−2^31, 2^31) is
    // finite and representable in i32: the precondition of
    // `to_int_unchecked`. Inside that range it truncates toward zero, as `as`.
    let value = unsafe { x.to_int_unchecked::<i32>() };
    (value, in_range)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The range and the value, against `as` and an f64 comparison.
    fn check(x: f32) {
        let (value, in_range) = f32_to_i32_checked(x);
        let expect_in = f64::from(x).abs() < 2_147_483_648.0;
        assert_eq!(in_range, expect_in, "{x:e} ({:#010x})", x.to_bits());
        assert_eq!(value, if expect_in { x as i32 } else { 0 }, "{x:e}");
    }

    #[test]
    fn f32_to_i32_checked_edges_work() {
        for x in [
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7f80_0001), // signalling NaN
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            -f32::MAX,
            2_147_483_648.0,  // 2^31
            -2_147_483_648.0, // −2^31: fits, but is left to the slow path
            2_147_483_520.0,  // the largest f32 below 2^31
            -2_147_483_520.0,
            1e-40, // subnormal
            -1e-40,
            f32::from_bits(1),
            0.0,
            -0.0,
            0.999_999_94,
            -0.999_999_94,
            -7.9,
            16_777_217.0,
        ] {
            check(x);
        }
        assert_eq!(f32_to_i32_checked(2_147_483_520.0), (2_147_483_520, true));
        assert_eq!(f32_to_i32_checked(-7.9), (-7, true));
        assert_eq!(f32_to_i32_checked(f32::NAN), (0, false));
        assert_eq!(f32_to_i32_checked(-2_147_483_648.0), (0, false));
    }

    #[test]
    fn f32_to_i32_checked_every_exponent_works() {
        for exp in 0u32..=255 {
            for mant in [0u32, 1, 0x3f_ffff, 0x40_0000, 0x7f_fffe, 0x7f_ffff] {
                for sign in [0u32, 1] {
                    check(f32::from_bits(sign << 31 | exp << 23 | mant));
                }
            }
        }
    }

    proptest! {
        #[test]
        fn f32_to_i32_checked_matches_as_works(bits in any::<u32>()) {
            check(f32::from_bits(bits));
        }
    }
}
