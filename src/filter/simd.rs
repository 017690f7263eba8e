//! Runtime choice of the widest dispatch variant the CPU runs, and the
//! vectorisable building blocks the passes share.
//!
//! Every bank's hot loop is compiled several times by [`multiversion`]: for
//! AVX-512 (F, BW, CD, DQ, VL), for AVX2 (x86-64-v3) and for the target's
//! baseline; the first call picks the widest variant the CPU supports (the
//! choice is made once and cached by `multiversion`). The variants compute
//! the same bits: only element-wise integer and IEEE operations without
//! contraction (Rust never fuses `a * b + c`), so the lane width cannot change
//! a result. `ENCODER_ESTIMATOR_KERNEL=baseline` in the environment, read once
//! per process, makes every bank built afterwards run the baseline variant.

use std::sync::OnceLock;

/// Applies `multiversion` with this crate's target list to one function.
///
/// The list is written once here so that [`widest_name`] reports exactly the
/// variant the passes run.
macro_rules! multiversioned {
    ($($item:tt)*) => {
        #[multiversion::multiversion(targets(
            "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
            "x86_64+avx2+fma+bmi1+bmi2+lzcnt+popcnt",
        ))]
        $($item)*
    };
}
pub(crate) use multiversioned;

/// Which compiled variant of the passes a bank runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Dispatch {
    /// The widest variant this CPU supports, chosen at run time.
    #[default]
    Widest,
    /// The target's baseline code (what a portable build runs on any CPU of the architecture).
    Baseline,
}

/// The environment variable that forces the baseline passes (`baseline`; `auto` or unset: the widest).
pub const KERNEL_ENV: &str = "ENCODER_ESTIMATOR_KERNEL";

/// The values [`KERNEL_ENV`] takes: `baseline` (force the baseline kernels)
/// and `auto` (the widest the CPU runs, as when the variable is unset or empty).
pub const KERNEL_ENV_VALUES: [&str; 2] = ["auto", "baseline"];

/// [`KERNEL_ENV`] set to a value [`check_kernel_env`] refuses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelEnvError {
    /// The value, `None` when it is not UTF-8 text.
    pub value: Option<String>,
}

impl core::fmt::Display for KernelEnvError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match &self.value {
            Some(v) => write!(
                f,
                "{KERNEL_ENV}={v}: must be `auto` or `baseline` (unset or empty: auto)"
            ),
            None => write!(
                f,
                "{KERNEL_ENV}: not UTF-8 text; must be `auto` or `baseline`"
            ),
        }
    }
}

impl std::error::Error for KernelEnvError {}

/// `Err` when [`KERNEL_ENV`] is set to anything but one of
/// [`KERNEL_ENV_VALUES`] (case and surrounding blanks ignored) or empty:
/// the command line refuses it rather than run a variant the user did not ask for.
pub fn check_kernel_env() -> Result<(), KernelEnvError> {
    match std::env::var(KERNEL_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(()),
        Ok(v)
            if v.trim().is_empty()
                || KERNEL_ENV_VALUES
                    .iter()
                    .any(|k| v.trim().eq_ignore_ascii_case(k)) =>
        {
            Ok(())
        }
        Ok(v) => Err(KernelEnvError { value: Some(v) }),
        Err(_) => Err(KernelEnvError { value: None }),
    }
}

impl Dispatch {
    /// The process default: [`Dispatch::Baseline`] when [`KERNEL_ENV`] is
    /// `baseline`, else [`Dispatch::Widest`]. Read once per process.
    pub fn from_env() -> Self {
        static CHOICE: OnceLock<Dispatch> = OnceLock::new();
        *CHOICE.get_or_init(|| match std::env::var(KERNEL_ENV) {
            Ok(v) if v.trim().eq_ignore_ascii_case("baseline") => Self::Baseline,
            _ => Self::Widest,
        })
    }

    /// The name of the variant this choice runs on this CPU: `"avx512"`, `"avx2"` or `"baseline"`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Widest => widest_name(),
            Self::Baseline => "baseline",
        }
    }
}

/// The dispatch variant new banks run in this process: `"avx512"`, `"avx2"` or
/// `"baseline"` (the last also on other architectures, and when
/// `ENCODER_ESTIMATOR_KERNEL=baseline`).
pub fn kernel_name() -> &'static str {
    Dispatch::from_env().name()
}

/// The name of the variant `multiversion` selects on this CPU.
fn widest_name() -> &'static str {
    ["baseline", "avx2", "avx512"][usize::from(widest_level())]
}

#[cfg(target_arch = "x86_64")]
multiversioned! {
    /// 2 for the AVX-512 variant, 1 for AVX2, 0 for the baseline.
    fn widest_level() -> u8 {
        let t = multiversion::target::selected_target!();
        if t.supports_feature_str("avx512f") {
            2
        } else if t.supports_feature_str("avx2") {
            1
        } else {
            0
        }
    }
}

/// 0: the target list is x86-64's, so other architectures run their baseline
/// (NEON on aarch64). `supports_feature_str("avx512f")` would panic there: the
/// name is not one of that architecture's features.
#[cfg(not(target_arch = "x86_64"))]
fn widest_level() -> u8 {
    0
}

/// `x as i32` for every f32 `x` — truncation toward zero, saturation at
/// `i32::MIN`/`i32::MAX`, NaN → 0 — in integer operations only.
///
/// Rust's saturating float cast compiles to `llvm.fptosi.sat`, which LLVM's
/// loop vectoriser does not vectorise on x86-64; this formulation vectorises
/// on every SIMD level (variable shifts per lane on AVX2/AVX-512). It is
/// checked against `as` on every one of the 2^32 inputs by an ignored test and
/// on the edges by the unit tests.
#[inline(always)]
pub fn f32_to_i32_sat(x: f32) -> i32 {
    let bits = x.to_bits();
    let neg = (bits as i32) >> 31; // −1 for negative, else 0
    let exp = (bits >> 23) & 0xff;
    // The significand with its leading 1 at bit 31: |x| = top·2^(exp − 158),
    // so ⌊|x|⌋ = top >> (158 − exp) for exp ∈ [127, 157], and 0 below
    // (shift ≥ 32; a shift by 32 or more is 0 on every SIMD level too).
    let top = (bits << 8) | 0x8000_0000;
    let magnitude = top.checked_shr(158u32.wrapping_sub(exp)).unwrap_or(0) as i32;
    // Two's-complement negation by the sign mask: (m ^ s) − s.
    let value = (magnitude ^ neg).wrapping_sub(neg);
    if exp >= 158 {
        // |x| ≥ 2^31, ±Inf or NaN.
        if x.is_nan() { 0 } else { neg ^ i32::MAX }
    } else {
        value
    }
}

/// `round(y)` of a finite f64 with |y| < 2^31 as i32, by the 1.5·2^52
/// magic-number addition (round to nearest, ties to even), integer bits only.
#[inline(always)]
pub fn f64_round_to_i32(y: f64) -> i32 {
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 · 2^52
    (y + MAGIC).to_bits() as u32 as i32
}

/// `i as f64` for every i64 `i`, with 32-bit conversions only: hi·2^32 and lo
/// are exact in f64 and their exact sum is `i`, so the one rounding of the
/// addition is the correctly rounded conversion `as` performs.
#[inline(always)]
pub fn i64_to_f64(i: i64) -> f64 {
    halves_to_f64((i >> 32) as i32, i as u32)
}

/// `(hi·2^32 + lo) as f64`, correctly rounded ([`i64_to_f64`] of the i64
/// whose halves these are).
#[inline(always)]
pub fn halves_to_f64(hi: i32, lo: u32) -> f64 {
    f64::from(hi) * super::fixed::TWO_POW_32 + f64::from(lo)
}

/// The u64 whose memory holds the u32 `first`, then the u32 `second` (two
/// adjacent 4-byte fields of a `repr(C)` record, as one word).
#[inline(always)]
pub(crate) fn word(first: u32, second: u32) -> u64 {
    if cfg!(target_endian = "little") {
        u64::from(first) | u64::from(second) << 32
    } else {
        u64::from(second) | u64::from(first) << 32
    }
}

/// One estimate record, built as its three 8-byte words (position; velocity
/// and acceleration; status and the zero `reserved`): LLVM vectorises a loop
/// storing these (an interleaved store of u64s), not one storing the mixed
/// f64/f32/u32 fields one by one.
#[inline(always)]
pub(crate) fn record(
    position: f64,
    velocity: f32,
    acceleration: f32,
    status: u32,
) -> crate::filter::AxisEstimate {
    bytemuck::cast([
        position.to_bits(),
        word(velocity.to_bits(), acceleration.to_bits()),
        word(status, 0),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn f32_to_i32_sat_edges_work() {
        let edges = [
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7f80_0001), // signalling NaN
            f32::from_bits(0xffc0_0001),
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            -f32::MAX,
            2_147_483_648.0,  // 2^31
            -2_147_483_648.0, // −2^31: exactly i32::MIN
            2_147_483_520.0,  // the largest f32 below 2^31
            -2_147_483_520.0,
            4_294_967_296.0,
            16_777_216.0, // 2^24
            16_777_217.0,
            8_388_608.5,
            1.0,
            -1.0,
            0.999_999_94,
            -0.999_999_94,
            1.5,
            -1.5,
            0.5,
            0.0,
            -0.0,
            1e-40, // subnormal
            -1e-40,
            f32::MIN_POSITIVE,
            f32::from_bits(1),
            f32::from_bits(0x8000_0001),
            123_456.79,
            -123_456.79,
        ];
        for x in edges {
            assert_eq!(f32_to_i32_sat(x), x as i32, "{x:e} ({:#010x})", x.to_bits());
        }
        // Hand-checked values, not only `as`.
        assert_eq!(f32_to_i32_sat(f32::NAN), 0);
        assert_eq!(f32_to_i32_sat(f32::INFINITY), i32::MAX);
        assert_eq!(f32_to_i32_sat(-2_147_483_648.0), i32::MIN);
        assert_eq!(f32_to_i32_sat(2_147_483_520.0), 2_147_483_520);
        assert_eq!(f32_to_i32_sat(-7.9), -7);
    }

    #[test]
    fn f32_to_i32_sat_every_exponent_works() {
        // Around every power of two, both signs, every exponent (incl. 0 and 255).
        for exp in 0u32..=255 {
            for mant in [
                0u32, 1, 2, 0x3f_ffff, 0x40_0000, 0x40_0001, 0x7f_fffe, 0x7f_ffff,
            ] {
                for sign in [0u32, 1] {
                    let x = f32::from_bits(sign << 31 | exp << 23 | mant);
                    assert_eq!(f32_to_i32_sat(x), x as i32, "{:#010x}", x.to_bits());
                }
            }
        }
    }

    /// All 2^32 inputs (≈ 10 s in a release build): `cargo test --release f32_to_i32_sat_all -- --ignored`.
    #[test]
    #[ignore = "exhaustive: 2^32 inputs"]
    fn f32_to_i32_sat_all_inputs_work() {
        let bad = (0..=u32::MAX)
            .filter(|&b| {
                let x = f32::from_bits(b);
                f32_to_i32_sat(x) != x as i32
            })
            .count();
        assert_eq!(bad, 0);
    }

    #[test]
    fn i64_to_f64_edges_work() {
        for i in [
            0i64,
            1,
            -1,
            i64::MAX,
            i64::MIN,
            i64::MIN + 1,
            (1 << 53) + 1,
            (1 << 53) + 3,
            -(1 << 53) - 1,
            (1 << 62) + (1 << 9) + 1,
            (1 << 62) + (1 << 9),
            u32::MAX as i64,
            -(u32::MAX as i64),
            i32::MIN as i64,
        ] {
            assert_eq!(i64_to_f64(i).to_bits(), (i as f64).to_bits(), "{i}");
        }
    }

    #[test]
    fn f64_round_to_i32_works() {
        for (y, want) in [
            (0.0, 0),
            (0.5, 0),
            (1.5, 2),
            (-1.5, -2),
            (-0.4, 0),
            (2.0e9, 2_000_000_000),
        ] {
            assert_eq!(f64_round_to_i32(y), want, "{y}");
        }
        assert_eq!(f64_round_to_i32(-2_147_483_648.0), i32::MIN);
    }

    #[test]
    fn record_is_the_struct_field_by_field_works() {
        for (p, v, a, s) in [
            (1.5f64, -2.25f32, 3.0e9f32, 0x8000_0001u32),
            (-0.0, f32::NAN, f32::NEG_INFINITY, 0),
            (f64::MAX, f32::from_bits(1), -0.0, u32::MAX),
        ] {
            let r = record(p, v, a, s);
            assert_eq!(r.position.to_bits(), p.to_bits());
            assert_eq!(r.velocity.to_bits(), v.to_bits());
            assert_eq!(r.acceleration.to_bits(), a.to_bits());
            assert_eq!((r.status, r.reserved), (s, 0));
        }
    }

    #[test]
    fn kernel_name_is_known_works() {
        assert!(["avx512", "avx2", "baseline"].contains(&kernel_name()));
        assert_eq!(Dispatch::Baseline.name(), "baseline");
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512cd")
            && std::is_x86_feature_detected!("fma")
            && std::is_x86_feature_detected!("bmi2")
        {
            assert_eq!(Dispatch::Widest.name(), "avx512");
        }
    }

    proptest! {
        #[test]
        fn f32_to_i32_sat_matches_as_works(bits in any::<u32>()) {
            let x = f32::from_bits(bits);
            prop_assert_eq!(f32_to_i32_sat(x), x as i32);
        }

        #[test]
        fn f32_to_i32_sat_near_limits_works(x in -3.0e9f32..3.0e9) {
            prop_assert_eq!(f32_to_i32_sat(x), x as i32);
        }

        #[test]
        fn i64_to_f64_matches_as_works(i in any::<i64>()) {
            prop_assert_eq!(i64_to_f64(i).to_bits(), (i as f64).to_bits());
        }
    }
}
