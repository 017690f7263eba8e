//! The SSLKF's passes over its lanes: the measurement in the form each
//! counts-per-rev takes in a lane, the state's arrays re-sliced per call,
//! the exact pass and the entry points compiled per SIMD level.
#![forbid(unsafe_code)]

use super::maths::{SslkfShifts, correct_axis};
use crate::filter::fixed::{Measure, QState, advance_residue, lane_count_step};
use crate::filter::simd::{f32_to_i32_sat, f64_round_to_i32};

impl Measure {
    /// The form the passes use for this measurement.
    pub(super) fn lane(&self) -> MeasureLane {
        match *self {
            Self::PowerOfTwo { shift } => MeasureLane::PowerOfTwo(PowerOfTwoLane {
                shift: shift & 31,
                mask: if shift >= 32 { 0 } else { u32::MAX },
            }),
            Self::General { cpr, .. } if cpr <= SmallCprLane::MAX_CPR => {
                MeasureLane::Small(SmallCprLane::new(cpr))
            }
            Self::General {
                cpr,
                magic,
                magic_shift,
            } => MeasureLane::Wide(WideCprLane {
                cpr,
                magic,
                magic_shift,
            }),
        }
    }
}

/// One axis's measurement in a pass: takes the raw count and its
/// wrapping difference to the last one, advances the residue, returns θ_meas.
pub(super) trait MeasureStep: Copy {
    fn step(self, count: i32, delta: i32, residue: &mut u32) -> i32;
}

/// cpr = 2^b: θ = count << (32 − b) (`mask` 0 for cpr = 1, whose shift is 32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct PowerOfTwoLane {
    shift: u32,
    mask: u32,
}

impl MeasureStep for PowerOfTwoLane {
    #[inline(always)]
    fn step(self, count: i32, _delta: i32, _residue: &mut u32) -> i32 {
        (((count as u32) << self.shift) & self.mask) as i32
    }
}

/// cpr ≤ [`SmallCprLane::MAX_CPR`], not a power of two: the residue and θ in
/// 32/64-bit lane arithmetic, exactly as [`advance_residue`] and
/// [`Measure::angle`] compute them.
///
/// Residue: q = round(δ·(1/cpr)) in f64 is ⌊δ/cpr⌋ or ⌊δ/cpr⌋ + 1 (the
/// relative error of the product is below 2^-51 and |δ/cpr| < 2^31), so
/// δ − q·cpr ∈ [−cpr, cpr) and one conditional add, then one conditional
/// subtract after adding the old residue, give (residue + δ) mod cpr exactly
/// (wrapping i32 arithmetic: the true values fit).
///
/// Angle: ⌊r·2^32/cpr⌋ = (r·M) >> k with M = ⌊2^(32+k)/cpr⌋ + 1 for any
/// 2^k ≥ cpr² (the argument in the module doc); the smallest such k keeps
/// r·M < 2^(32+k) + cpr ≤ 2^63 + cpr, inside u64, for cpr² ≤ 2^31.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct SmallCprLane {
    cpr: i32,
    inv_cpr: f64,
    magic: u64,
    shift: u32,
}

impl SmallCprLane {
    /// ⌊√2^31⌋: cpr² ≤ 2^31.
    pub(super) const MAX_CPR: u32 = 46_340;

    fn new(cpr: u32) -> Self {
        debug_assert!((2..=Self::MAX_CPR).contains(&cpr));
        let sq = u64::from(cpr) * u64::from(cpr);
        let k = 64 - (sq - 1).leading_zeros(); // 2^k ≥ cpr², k ≤ 31
        Self {
            cpr: cpr as i32,
            inv_cpr: 1.0 / f64::from(cpr),
            magic: ((1u128 << (32 + k)) / u128::from(cpr)) as u64 + 1,
            shift: k,
        }
    }
}

impl MeasureStep for SmallCprLane {
    #[inline(always)]
    fn step(self, _count: i32, delta: i32, residue: &mut u32) -> i32 {
        let cpr = self.cpr;
        let q = f64_round_to_i32(f64::from(delta) * self.inv_cpr);
        let rem = delta.wrapping_sub(q.wrapping_mul(cpr));
        let rem = rem + if rem < 0 { cpr } else { 0 };
        let r = *residue as i32 + rem;
        let r = r - if r >= cpr { cpr } else { 0 };
        *residue = r as u32;
        ((u64::from(r as u32) * self.magic) >> self.shift) as u32 as i32
    }
}

/// Any other cpr: 128-bit products, as [`Measure::General`] (not vectorised).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct WideCprLane {
    cpr: u32,
    magic: u128,
    magic_shift: u32,
}

impl MeasureStep for WideCprLane {
    #[inline(always)]
    fn step(self, _count: i32, delta: i32, residue: &mut u32) -> i32 {
        *residue = advance_residue(*residue, delta, self.cpr);
        ((u128::from(*residue) * self.magic) >> self.magic_shift) as u32 as i32
    }
}

/// The measurement of a bank, in the form its passes take.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum MeasureLane {
    PowerOfTwo(PowerOfTwoLane),
    Small(SmallCprLane),
    Wide(WideCprLane),
}

/// The per-axis arrays of a bank, re-sliced to the axes of one `Kernel::run`.
///
/// The multiversioned entry points take them as separate `&mut` parameters:
/// only a parameter carries the no-alias guarantee that lets LLVM vectorise
/// without runtime overlap checks between nine arrays. Inside an entry
/// (everything below is `#[inline(always)]`) they travel in this struct.
pub(super) struct Slices<'a> {
    pub(super) theta: &'a mut [i32],
    pub(super) omega: &'a mut [i32],
    pub(super) eps: &'a mut [i32],
    pub(super) accel: &'a mut [i32],
    pub(super) meas: &'a mut [i32],
    pub(super) last: &'a mut [i32],
    pub(super) wraps: &'a mut [i32],
    pub(super) residue: &'a mut [u32],
    pub(super) status: &'a mut [u32],
}

impl Slices<'_> {
    /// Axes `r` of these lanes.
    #[inline(always)]
    pub(super) fn range(&mut self, r: core::ops::Range<usize>) -> Slices<'_> {
        Slices {
            theta: &mut self.theta[r.clone()],
            omega: &mut self.omega[r.clone()],
            eps: &mut self.eps[r.clone()],
            accel: &mut self.accel[r.clone()],
            meas: &mut self.meas[r.clone()],
            last: &mut self.last[r.clone()],
            wraps: &mut self.wraps[r.clone()],
            residue: &mut self.residue[r.clone()],
            status: &mut self.status[r],
        }
    }
}

impl QState {
    /// The per-axis arrays of every axis.
    pub(super) fn slices(&mut self) -> Slices<'_> {
        Slices {
            theta: &mut self.theta,
            omega: &mut self.omega,
            eps: &mut self.eps,
            accel: &mut self.accel,
            meas: &mut self.meas,
            last: &mut self.last,
            wraps: &mut self.wraps,
            residue: &mut self.residue,
            status: &mut self.status,
        }
    }
}

/// The constants of the fast path's [`fast_block`](super::fast::fast_block): the gains with their left shift folded
/// into the mantissa, and the largest |e| for which no correction can
/// saturate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct FastConstants {
    /// m·2^(16−s) for s ≤ 16 (< 2^31 in magnitude), else m.
    pub(super) mantissa: [i32; 3],
    pub(super) round: [i32; 3],
    pub(super) right: [u32; 3],
    /// |e| ≤ this ⇒ |m·e·2^left| < 2^31 for the saturating corrections
    /// (Δω, Δε); `i32::MAX` when no 16-bit e can saturate them.
    pub(super) e_limit: i32,
    /// Some gain has a right shift (and a rounding constant).
    pub(super) rounds: bool,
}

impl FastConstants {
    pub(super) fn new(k: &SslkfShifts) -> Self {
        let m = k.mantissa.map(|m| i32::from(m as i16));
        let mut e_limit = i32::MAX;
        // Δθ wraps by definition; Δω and Δε saturate.
        for (&m, &left) in m.iter().zip(&k.left).skip(1) {
            let scaled = i64::from(m).abs() << left;
            if left > 0 && scaled > 0 {
                let limit = i64::from(i32::MAX) / scaled;
                if limit < 1 << 15 {
                    e_limit = e_limit.min(limit as i32);
                }
            }
        }
        Self {
            mantissa: [0, 1, 2].map(|i| m[i].wrapping_shl(k.left[i])),
            round: k.round,
            right: k.right,
            e_limit,
            rounds: k.right.iter().any(|&r| r > 0),
        }
    }
}

/// The constants of one pass: the shifts, the fast path's, the
/// measurement form and the ă scale (2^16/Sa).
#[derive(Clone, Copy)]
pub(super) struct Pass<'a, M> {
    pub(super) k: &'a SslkfShifts,
    pub(super) f: &'a FastConstants,
    pub(super) measure: M,
    pub(super) accel_to_q16: f32,
}

/// The exact pass over `counts.len()` axes (every array has at least that
/// length, `expected_accel` too): measurement (unwrap, residue, θ_meas),
/// ă → fixed, prediction, 16-bit error and correction (eqs. 13, 19),
/// saturation status.
///
/// The arithmetic is the one the module doc describes, axis by axis; axes are
/// independent, so the loop vectorises across them.
///
/// `SPLIT = true` (the baseline variant) runs the same arithmetic as three
/// passes — ă with `as`, measurement, prediction and correction — as the
/// filter did before: measured ~2× faster than the fused loop on x86-64's
/// SSE2 baseline (16 registers, no per-lane variable shift, no 32-bit
/// multiply, so the fused loop spills and is partly scalarised).
#[inline(always)]
pub(super) fn fused<M: MeasureStep, const SPLIT: bool>(
    p: Pass<'_, M>,
    counts: &[i32],
    expected_accel: &[f32],
    mut l: Slices<'_>,
) {
    let Pass {
        k,
        measure,
        accel_to_q16,
        ..
    } = p;
    let n = counts.len();
    let expected_accel = &expected_accel[..n];
    let Slices {
        theta,
        omega,
        eps,
        accel,
        meas,
        last,
        wraps,
        residue,
        status,
    } = l.range(0..n);
    if SPLIT {
        for i in 0..n {
            accel[i] = (expected_accel[i] * accel_to_q16) as i32;
        }
        for i in 0..n {
            let c = counts[i];
            let delta = lane_count_step(&mut last[i], &mut wraps[i], c);
            meas[i] = measure.step(c, delta, &mut residue[i]);
        }
        for i in 0..n {
            status[i] = correct_axis(
                k,
                meas[i],
                accel[i],
                &mut theta[i],
                &mut omega[i],
                &mut eps[i],
            );
        }
    } else {
        for i in 0..n {
            // ă → ε format, saturating, NaN → 0 (exactly `as`).
            let accel_q16 = f32_to_i32_sat(expected_accel[i] * accel_to_q16);
            accel[i] = accel_q16;
            // Measurement.
            let c = counts[i];
            let delta = lane_count_step(&mut last[i], &mut wraps[i], c);
            let theta_meas = measure.step(c, delta, &mut residue[i]);
            meas[i] = theta_meas;
            status[i] = correct_axis(
                k,
                theta_meas,
                accel_q16,
                &mut theta[i],
                &mut omega[i],
                &mut eps[i],
            );
        }
    }
}
