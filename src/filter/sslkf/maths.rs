//! The SSLKF's arithmetic in its fixed-point formats (the module doc of
//! [`super`]): the design's shifts and gains as the step takes them, eq. 13
//! (one period and a gap's closed form), the 16-bit prediction error, eq. 19
//! (written once, generic over the word of its increments) and the gap gain's
//! correction. Shared by `sslkf` and `sslkf:edges`.
#![forbid(unsafe_code)]

use crate::design::SslkfDesign;
use crate::estimate::axis_status;
use crate::filter::fixed::{FRACTION_BITS, sat_add};
use crate::filter::gap::{GapGain, sat_i32};

/// The design's prediction shifts and gain mantissas as the integer passes
/// take them (per bank, hoisted out of the loop).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SslkfShifts {
    /// Right shift for k1 = 2^-kω.
    pub k1_shift: u32,
    /// Right shift for k2 = 2^-(1+ka+kω).
    pub k2_shift: u32,
    /// Right shift for k3 = 2^-ka.
    pub k3_shift: u32,
    /// Gain mantissas m1..m3 (g* = m·2^-s).
    pub mantissa: [i32; 3],
    /// Left shift 16 − s where s ≤ 16, else 0.
    pub left: [u32; 3],
    /// Right shift s − 16 where s > 16, else 0.
    pub right: [u32; 3],
    /// Rounding constant for the right shift, 2^(right−1) or 0.
    pub round: [i32; 3],
}

impl SslkfShifts {
    /// The shifts of a design.
    pub fn new(design: &SslkfDesign) -> Self {
        let s = &design.scaling;
        let mut k = Self {
            k1_shift: s.k1_shift(),
            k2_shift: s.k2_shift(),
            k3_shift: s.k3_shift(),
            mantissa: [0; 3],
            left: [0; 3],
            right: [0; 3],
            round: [0; 3],
        };
        for (i, g) in design.g_fixed.iter().enumerate() {
            k.mantissa[i] = i32::from(g.mantissa);
            if g.shift <= FRACTION_BITS {
                k.left[i] = FRACTION_BITS - g.shift;
            } else {
                k.right[i] = g.shift - FRACTION_BITS;
                k.round[i] = (1i32 << k.right[i]) >> 1;
            }
        }
        k
    }
}

/// round(p · 2^(left − right)) with saturation on the left shift; the
/// second value is −1 when it saturated, else 0.
#[inline(always)]
pub(super) fn scale_sat(p: i32, left: u32, right: u32, round: i32) -> (i32, i32) {
    let t = p.wrapping_shl(left);
    let o = -i32::from((t >> left) != p);
    let limit = (p >> 31) ^ i32::MAX;
    let t = t ^ (o & (t ^ limit));
    // left > 0 ⇒ round = 0; left = 0 ⇒ |t| < 2^30, round ≤ 2^23.
    ((t + round) >> right, o)
}

/// The 16-bit prediction error of a wrapping 32-bit difference `d`:
/// ⌊d/2^16⌋ + bit 15 of d (round half up), at most 2^15 − 1.
///
/// Computed as (min(d, 2^31 − 2^15 − 1) + 2^15) >> 16: with d = q·2^16 + r,
/// ⌊(d + 2^15)/2^16⌋ = q + [r ≥ 2^15]; the min keeps the sum in i32 and maps
/// every d whose rounded value would be 2^15 to 2^15 − 1 (three operations
/// instead of five; equal for every d, see the unit test).
#[inline(always)]
pub(super) fn error16(d: i32) -> i16 {
    ((d.min(0x7fff_7fff) + (1 << (FRACTION_BITS - 1))) >> FRACTION_BITS) as i16
}

/// The exact 32-bit product of two 16-bit values.
#[inline(always)]
pub(super) fn mul16(a: i16, b: i16) -> i32 {
    i32::from(a) * i32::from(b)
}

/// Eqs. 13 and 19 for one axis: updates θ̂, ω̂, ε̂ from θ_meas and ă;
/// returns the status bits. (Frames after lost ones: [`correct_gap`].)
#[inline(always)]
pub(super) fn correct_axis(
    k: &SslkfShifts,
    theta_meas: i32,
    accel_q16: i32,
    theta: &mut i32,
    omega: &mut i32,
    eps: &mut i32,
) -> u32 {
    let [m1, m2, m3] = k.mantissa.map(|m| m as i16);
    let (th, w, e0) = (*theta, *omega, *eps);
    // Eq. 13.
    let (theta_pred, omega_pred, _, s01) = predict::<false>(k, th, w, e0, accel_q16);
    // e* = θ_meas* − θ̃*, the wrapping difference rounded to 16 bits.
    let e = error16(theta_meas.wrapping_sub(theta_pred));
    // Eq. 19: 16 × 16 → 32-bit products (|m·e| < 2^30).
    let d_theta = mul16(m1, e)
        .wrapping_shl(k.left[0])
        .wrapping_add(k.round[0])
        >> k.right[0];
    let (d_omega, s2) = scale_sat(mul16(m2, e), k.left[1], k.right[1], k.round[1]);
    let (d_eps, s3) = scale_sat(mul16(m3, e), k.left[2], k.right[2], k.round[2]);
    let s45;
    (*theta, *omega, *eps, s45) = correct(theta_pred, omega_pred, e0, [d_theta, d_omega, d_eps]);
    (s01 | s2 | s3 | s45) as u32 & axis_status::SATURATED
}

/// Eq. 13 over `periods` periods in closed form, in the fixed-point
/// formats: (θ̃, ω̃, saturation mask) from θ̂, ω̂ and a = ε̂ + ă. θ advances
/// by (p·ω̂ + p(p−1)/2·(a >> ka)) >> kω + p·(a >> (1+ka+kω)) (the sum of the
/// one-period steps to within p LSBs of θ_q32), wrapping; ω̃ saturates.
/// Shared by `sslkf` and `sslkf:edges`.
#[inline]
pub(crate) fn predict_periods(
    k: &SslkfShifts,
    theta: i32,
    omega: i32,
    eps: i32,
    accel: i32,
    periods: u32,
) -> (i32, i32, i32) {
    let (a, s0) = sat_add(eps, accel);
    let p = i64::from(periods);
    let advance = predicted_advance(k, omega, eps, accel, periods);
    let theta_pred = theta.wrapping_add(advance as i32);
    let (omega_pred, s1) = sat_i32(i64::from(omega) + p * i64::from(a >> k.k3_shift));
    (theta_pred, omega_pred, s0 | s1)
}

/// The prediction error after a gap in whole θ_q32 LSBs, **not** modulo a
/// turn: `wrapped` is the 32-bit difference (θ_meas − θ̃ modulo 2^32, what a
/// 32-bit angle can hold), `approx` any value within half a turn of the true
/// error. The result is the one congruent to `wrapped` modulo 2^32 nearest to
/// `approx`.
///
/// Through a long gap the prediction error can exceed half a turn (ε̂'s
/// steady-state noise times (pT)²/2: several turns at p ≈ 1000, T = 1 ms),
/// and the wrapping difference alone then corrects ω̂ and ε̂ by the wrong
/// number of turns (g_p ≈ 2/(pT) per rad for ω: 12.6 rad/s a turn).
#[inline]
pub(crate) fn unwrap_error(wrapped: i32, approx: i64) -> i64 {
    let w = i64::from(wrapped);
    // approx − w is a multiple of 2^32 to within half a turn: round it.
    let turns = (approx.wrapping_sub(w).wrapping_add(1 << 31)) >> 32;
    w.wrapping_add(turns.wrapping_shl(32))
}

/// The measured advance of the angle through a gap in θ_q32 LSBs, unwrapped:
/// the count change `delta` (the wrapping i32 difference the bank unwraps
/// its total with) times 2^32/cpr, to within one LSB.
#[inline]
pub(crate) fn count_advance_q32(delta: i32, counts_per_rev: u32) -> i64 {
    (i64::from(delta) << 32) / i64::from(counts_per_rev.max(1))
}

/// The unwrapped prediction advance of [`predict_periods`] (θ_q32 LSBs over
/// `periods`, not modulo a turn).
#[inline]
pub(crate) fn predicted_advance(
    k: &SslkfShifts,
    omega: i32,
    eps: i32,
    accel: i32,
    periods: u32,
) -> i64 {
    let (a, _) = sat_add(eps, accel);
    let p = i64::from(periods);
    let a3 = i64::from(a >> k.k3_shift);
    let sum = p * i64::from(omega) + p * (p - 1) / 2 * a3;
    (sum >> k.k1_shift) + p * i64::from(a >> k.k2_shift)
}

/// Eq. 19 with the gap gain g_p* (f64, per LSB of θ_q32 error: the gain
/// of [`super::gap::GapGain`] through [`crate::design::FixedPointScaling::g_star`])
/// and the full error `e` (θ_q32 LSBs, unwrapped: [`unwrap_error`]): (θ̂, ω̂, ε̂, saturation mask).
/// Shared by `sslkf` and `sslkf:edges`.
#[inline]
pub(crate) fn correct_gap(
    g_star: [f64; 3],
    e: i64,
    theta_pred: i32,
    omega_pred: i32,
    eps: i32,
) -> (i32, i32, i32, i32) {
    let e = e as f64;
    // `as` saturates (and maps NaN to 0).
    correct(
        theta_pred,
        omega_pred,
        eps,
        g_star.map(|g| (g * e).round() as i64),
    )
}

/// The constants of a frame after lost ones ([`predict_periods`],
/// [`correct_gap`]), shared by `sslkf` and `sslkf:edges`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GapStep {
    shifts: SslkfShifts,
    /// The gap gain in θ_q32 LSBs ([`super::gap`]).
    g_star: [f64; 3],
    counts_per_rev: u32,
    periods: u32,
}

impl GapStep {
    /// For `periods` periods since the last frame of a bank of `design`.
    pub(crate) fn new(
        design: &SslkfDesign,
        shifts: &SslkfShifts,
        gap: &GapGain,
        periods: u32,
    ) -> Self {
        Self {
            shifts: *shifts,
            g_star: design.scaling.g_star(gap.gain(periods)),
            counts_per_rev: design.axis.counts_per_rev,
            periods,
        }
    }

    /// Eq. 13 over the periods: (θ̃, ω̃, saturation mask) from `prior`
    /// = [θ̂, ω̂, ε̂, ă, the previous θ_meas].
    #[inline]
    pub(crate) fn predict(&self, prior: [i32; 5]) -> (i32, i32, i32) {
        let [theta, omega, eps, accel, _] = prior;
        predict_periods(&self.shifts, theta, omega, eps, accel, self.periods)
    }

    /// Eq. 19 with the gap gain: the error `wrapped` (θ_q32, modulo a turn)
    /// unwrapped by the measured count change `delta` (the previous θ_meas is
    /// within a fraction of a turn of θ̂), applied to the prediction
    /// `(θ̃, ω̃)`: (θ̂, ω̂, ε̂, saturation mask).
    #[inline]
    pub(crate) fn correct(
        &self,
        prior: [i32; 5],
        delta: i32,
        wrapped: i32,
        (theta_pred, omega_pred): (i32, i32),
    ) -> (i32, i32, i32, i32) {
        let [theta, omega, eps, accel, meas_before] = prior;
        let k = &self.shifts;
        let approx = i64::from(meas_before.wrapping_sub(theta))
            + count_advance_q32(delta, self.counts_per_rev)
            - predicted_advance(k, omega, eps, accel, self.periods);
        let err = unwrap_error(wrapped, approx);
        correct_gap(self.g_star, err, theta_pred, omega_pred, eps)
    }
}

/// Eq. 13 for one axis, written once: (θ̃, ω̃, a = ε̂ + ă, the OR of the
/// additions' overflow flags) from θ̂, ω̂, ε̂ and ă. Saturating (`WRAPPING =
/// false`, the flag −1 where it saturated: the exact passes, `sslkf:edges`)
/// or wrapping (the flag's sign bit set where it overflowed: the fast path).
#[inline(always)]
pub(crate) fn predict<const WRAPPING: bool>(
    k: &SslkfShifts,
    theta: i32,
    omega: i32,
    eps: i32,
    accel: i32,
) -> (i32, i32, i32, i32) {
    let add = |x: i32, y: i32| {
        if WRAPPING {
            let s = x.wrapping_add(y);
            (s, (x ^ s) & (y ^ s))
        } else {
            sat_add(x, y)
        }
    };
    let (a, f0) = add(eps, accel);
    let theta_pred = theta
        .wrapping_add(omega >> k.k1_shift)
        .wrapping_add(a >> k.k2_shift);
    let (omega_pred, f1) = add(omega, a >> k.k3_shift);
    (theta_pred, omega_pred, a, f0 | f1)
}

/// One state's increment in a correction (eq. 19's g·e, in the word a
/// form computes it in), and how it is added: to θ̃ wrapping (θ is an
/// angle), to ω̃ and ε̂ with an overflow flag.
pub(crate) trait Increment: Copy {
    /// `theta` + this, wrapping.
    fn wrap_onto(self, theta: i32) -> i32;
    /// `x` + this in i32 and its flag: saturating with −1 where it
    /// saturated (`i32`, `i64`), or wrapping with the sign bit set where it
    /// overflowed ([`Wrapping`], the fast path).
    fn add_onto(self, x: i32) -> (i32, i32);
}

/// An i32 increment, added saturating.
impl Increment for i32 {
    #[inline(always)]
    fn wrap_onto(self, theta: i32) -> i32 {
        theta.wrapping_add(self)
    }

    #[inline(always)]
    fn add_onto(self, x: i32) -> (i32, i32) {
        sat_add(x, self)
    }
}

/// An i64 increment (the gap gain's), its sum saturated to i32.
impl Increment for i64 {
    #[inline(always)]
    fn wrap_onto(self, theta: i32) -> i32 {
        theta.wrapping_add(self as i32)
    }

    #[inline(always)]
    fn add_onto(self, x: i32) -> (i32, i32) {
        sat_i32(i64::from(x).saturating_add(self))
    }
}

/// An i32 increment added wrapping (the fast path: the flag's sign bit marks an overflow).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Wrapping(pub(crate) i32);

impl Increment for Wrapping {
    #[inline(always)]
    fn wrap_onto(self, theta: i32) -> i32 {
        theta.wrapping_add(self.0)
    }

    #[inline(always)]
    fn add_onto(self, x: i32) -> (i32, i32) {
        let s = x.wrapping_add(self.0);
        (s, (x ^ s) & (self.0 ^ s))
    }
}

/// Eq. 19 for one axis, written once for every integer form (the exact
/// pass, the fast path, after a gap, `sslkf:edges`): θ̂ = θ̃ + Δθ, ω̂ = ω̃ +
/// Δω, ε̂ = ε̂ + Δε from the increments `[Δθ, Δω, Δε]`: (θ̂, ω̂, ε̂, the OR of
/// the additions' flags).
#[inline(always)]
pub(crate) fn correct<D: Increment>(
    theta_pred: i32,
    omega_pred: i32,
    eps: i32,
    [d_theta, d_omega, d_eps]: [D; 3],
) -> (i32, i32, i32, i32) {
    let (omega, f0) = d_omega.add_onto(omega_pred);
    let (eps, f1) = d_eps.add_onto(eps);
    (d_theta.wrap_onto(theta_pred), omega, eps, f0 | f1)
}
