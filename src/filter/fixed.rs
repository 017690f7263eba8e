//! The fixed-point pieces the integer SSLKF kinds (`sslkf`, `sslkf:edges`)
//! share, each written once: the Q formats, the saturating add, the exact
//! count → angle measurement, and one axis's state to and from [`AxisState`].
#![forbid(unsafe_code)]

use super::lanes::lanes;
use super::{AxisState, count_step, finite, round_sat};
use crate::design::FixedPointScaling;
use core::f64::consts::TAU;

/// 2^32 as f64: the θ_q32 LSB is 2π/2^32 rad.
pub(crate) const TWO_POW_32: f64 = 4_294_967_296.0;
/// The 16 fractional bits below the paper's 16-bit representation.
pub(crate) const FRACTION_BITS: u32 = 16;
/// 2^[`FRACTION_BITS`] as f64.
pub(crate) const FRACTION_SCALE: f64 = 65_536.0;

/// Saturating i32 addition; the second value is −1 when it saturated, else 0.
///
/// Written with wrapping arithmetic and a sign test instead of
/// `overflowing_add`, whose intrinsic blocks LLVM's loop vectoriser.
#[inline(always)]
pub(crate) fn sat_add(x: i32, y: i32) -> (i32, i32) {
    let s = x.wrapping_add(y);
    let o = ((x ^ s) & (y ^ s)) >> 31;
    let limit = (x >> 31) ^ i32::MAX;
    (s ^ (o & (s ^ limit)), o)
}

/// (residue + delta) mod cpr, exact for every delta.
#[inline]
pub(crate) fn advance_residue(residue: u32, delta: i32, cpr: u32) -> u32 {
    let cpr = i64::from(cpr);
    let x = i64::from(residue) + i64::from(delta);
    let x = if x < 0 {
        x + cpr
    } else if x >= cpr {
        x - cpr
    } else {
        x
    };
    if (0..cpr).contains(&x) {
        x as u32
    } else {
        x.rem_euclid(cpr) as u32
    }
}

/// How a count residue becomes a 32-bit angle, exactly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Measure {
    /// cpr = 2^b: θ = count << (32 − b).
    PowerOfTwo { shift: u32 },
    /// θ = (residue·magic) >> magic_shift: exact, because
    /// magic·cpr ∈ (2^(32+k), 2^(32+k) + cpr].
    General {
        cpr: u32,
        magic: u128,
        magic_shift: u32,
    },
}

impl Measure {
    pub(crate) fn new(cpr: u32) -> Self {
        if cpr.is_power_of_two() {
            Self::PowerOfTwo {
                shift: 32 - cpr.trailing_zeros(),
            }
        } else {
            let bits = 32 - (cpr - 1).leading_zeros(); // 2^bits ≥ cpr
            let k = 2 * bits;
            let magic = (1u128 << (32 + k)) / u128::from(cpr) + 1;
            Self::General {
                cpr,
                magic,
                magic_shift: k,
            }
        }
    }

    /// θ_q32 of a raw count whose residue modulo cpr is `residue`.
    #[inline(always)]
    pub(crate) fn angle(&self, count: i32, residue: u32) -> i32 {
        match *self {
            Self::PowerOfTwo { shift } => ((u64::from(count as u32) << shift) as u32) as i32,
            Self::General {
                magic, magic_shift, ..
            } => ((u128::from(residue) * magic) >> magic_shift) as u32 as i32,
        }
    }

    /// (θ of count c, θ of count c + 1), θ_q32, for a count whose residue is
    /// `residue` (r + 1 = cpr gives exactly 2^32, i.e. 0).
    #[inline(always)]
    pub(crate) fn angles(&self, count: i32, residue: u32) -> (i32, i32) {
        (
            self.angle(count, residue),
            self.angle(count.wrapping_add(1), residue + 1),
        )
    }

    /// cpr for a general count, `None` for a power of two (no residue kept).
    pub(crate) fn cpr(&self) -> Option<u32> {
        match *self {
            Self::PowerOfTwo { .. } => None,
            Self::General { cpr, .. } => Some(cpr),
        }
    }

    /// The residue of `count` (0 for a power of two).
    pub(crate) fn residue(&self, count: i32) -> u32 {
        self.cpr()
            .map_or(0, |cpr| i64::from(count).rem_euclid(i64::from(cpr)) as u32)
    }

    /// The residue after the count moved by `delta`.
    #[inline(always)]
    pub(crate) fn advance(&self, residue: u32, delta: i32) -> u32 {
        self.cpr()
            .map_or(0, |cpr| advance_residue(residue, delta, cpr))
    }
}

/// One axis of an integer SSLKF in its own formats: θ̂ − θ_meas (q32, a
/// fraction of a turn), ω̂ and ε̂ (Q16 of s_ω, s_a), ă (Q16 of s_a).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct QAxis {
    pub(crate) offset: i32,
    pub(crate) omega: i32,
    pub(crate) eps: i32,
    pub(crate) accel: i32,
}

impl QAxis {
    /// The exact state, converted once to f64.
    pub(crate) fn to_state(self, total: i64, scaling: &FixedPointScaling) -> AxisState {
        let (s_omega, s_a) = (
            scaling.s_omega / FRACTION_SCALE,
            scaling.s_a / FRACTION_SCALE,
        );
        let accel = f64::from(self.accel);
        AxisState {
            total,
            offset: f64::from(self.offset) * (TAU / TWO_POW_32),
            velocity: f64::from(self.omega) * s_omega,
            acceleration: (f64::from(self.eps) + accel) * s_a,
            expected_accel: accel * s_a,
        }
    }

    /// `state` in these formats (rounded, saturated; ε̂ is the acceleration
    /// less the ă in it; `accel` 0: the next step brings its own ă).
    pub(crate) fn from_state(state: &AxisState, scaling: &FixedPointScaling) -> Self {
        let (s_omega, s_a) = (
            scaling.s_omega / FRACTION_SCALE,
            scaling.s_a / FRACTION_SCALE,
        );
        Self {
            // |offset| is a fraction of a turn: the q32 angle wraps.
            offset: (finite(state.offset) * (TWO_POW_32 / TAU)).round() as i64 as i32,
            omega: round_sat(state.velocity / s_omega),
            eps: round_sat((state.acceleration - state.expected_accel) / s_a),
            accel: 0,
        }
    }
}

/// The signed wraps of a raw count from `before` to `count` (`delta` their
/// wrapping difference): +1 when `before + delta` overflowed i32 upwards, −1
/// downwards, else 0. The 64-bit total of the counts is `wraps·2^32 + last`.
#[inline(always)]
pub(crate) fn wrap_step(before: i32, count: i32, delta: i32) -> i32 {
    // before + delta overflowed exactly when count's sign differs from both.
    let overflowed = ((count ^ before) & (count ^ delta)) >> 31;
    overflowed & ((delta >> 31) | 1)
}

/// [`count_step`] in the 32-bit lanes: the last raw count `last` and its
/// signed wraps `wraps` (the 64-bit total is `wraps·2^32 + last`) take
/// `count`; returns the wrapping difference.
#[inline(always)]
pub(crate) fn lane_count_step(last: &mut i32, wraps: &mut i32, count: i32) -> i32 {
    let before = *last;
    let delta = count_step(last, count);
    *wraps = wraps.wrapping_add(wrap_step(before, count, delta));
    delta
}

lanes! {
    /// The per-axis state of an integer SSLKF bank (`sslkf`, `sslkf:edges`),
    /// structure of arrays, one element per axis, in the formats of `QAxis`.
    pub struct QState {
        /// θ̂·2^32/2π (θ̂*·2^16), wrapping.
        theta: i32 = 0,
        /// ω̂*·2^16.
        omega: i32 = 0,
        /// ε̂*·2^16.
        eps: i32 = 0,
        /// ă*·2^16 of the last step.
        accel: i32 = 0,
        /// θ_meas·2^32/2π of the last step (the angle of the count), wrapping.
        meas: i32 = 0,
        /// The last raw count.
        last: i32 = 0,
        /// Signed i32 wraps of the raw count: the 64-bit total is `wraps·2^32 + last`.
        wraps: i32 = 0,
        /// The count modulo counts-per-rev (0 for a power of two).
        residue: u32 = 0,
        status: u32 = 0,
    }
}

impl QState {
    /// Axis `axis` (< `axes`) at `count`, at rest.
    pub(crate) fn reset(&mut self, axis: usize, count: i32, measure: &Measure) {
        let residue = measure.residue(count);
        let theta = measure.angle(count, residue);
        self.last[axis] = count;
        self.wraps[axis] = 0;
        self.residue[axis] = residue;
        self.meas[axis] = theta;
        self.theta[axis] = theta;
        self.omega[axis] = 0;
        self.eps[axis] = 0;
        self.accel[axis] = 0;
        self.status[axis] = 0;
    }

    /// The unwrapped 64-bit count total of axis `axis` (< `axes`).
    pub(crate) fn total(&self, axis: usize) -> i64 {
        (i64::from(self.wraps[axis]) << 32).wrapping_add(i64::from(self.last[axis]))
    }

    /// The state of axis `axis` (< `axes`) in f64.
    pub(crate) fn state(&self, axis: usize, scaling: &FixedPointScaling) -> AxisState {
        let total = self.total(axis);
        let q = QAxis {
            offset: self.theta[axis].wrapping_sub(self.meas[axis]),
            omega: self.omega[axis],
            eps: self.eps[axis],
            accel: self.accel[axis],
        };
        q.to_state(total, scaling)
    }

    /// Axis `axis` at the count total, θ̂ = θ_meas + offset, ω̂ and ε̂ (the
    /// acceleration less the ă in it) of `state` (`axis` < `axes`).
    pub(crate) fn seed(
        &mut self,
        axis: usize,
        state: &AxisState,
        measure: &Measure,
        scaling: &FixedPointScaling,
    ) {
        let count = state.total as i32;
        self.reset(axis, count, measure);
        self.wraps[axis] = (state.total.wrapping_sub(i64::from(count)) >> 32) as i32;
        let q = QAxis::from_state(state, scaling);
        self.theta[axis] = self.meas[axis].wrapping_add(q.offset);
        self.omega[axis] = q.omega;
        self.eps[axis] = q.eps;
    }
}
