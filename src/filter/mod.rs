//! The estimators: fixed-point SSLKF (Bellini et al.), its f64 reference,
//! the adaptive SDKF with PLL acceleration (Wang & Wan), and the baselines.
//!
//! Every filter follows one shape: a configuration value designed off the hot
//! path, per-axis state stored structure-of-arrays, and one
//! [`BatchEstimator::step`] call that advances every axis of a frame by one
//! sampling period. Nothing here allocates after construction.
#![forbid(unsafe_code)]

pub mod bank;
pub mod baseline;
pub mod edge_offsets;
pub(crate) mod fixed;
pub(crate) mod gap;
pub mod lanes;
pub mod mt_method;
pub mod sdkf;
pub mod simd;
pub mod spec;
pub mod sslkf;
pub mod sslkf_edges;
pub mod sslkf_f64;

pub use crate::estimate::AxisEstimate;
pub use crate::params::AxisConfig;
pub use bank::{Bank, Batch, Kernel, Output};
use core::ops::Range;
pub use simd::{Dispatch, kernel_name};
pub use spec::{FilterKind, FilterSpec, SpecError};

/// OR `status[i]` into the status of `out[i]`, as far as both go.
pub(crate) fn or_status(out: &mut [AxisEstimate], status: &[u32]) {
    for (e, &s) in out.iter_mut().zip(status) {
        e.status |= s;
    }
}

/// A bank of identical filters, one per axis, stepped together (its one
/// implementer: [`Bank`]).
///
/// Protocol: construct, call [`reset_axis`](Self::reset_axis) for every axis
/// with its first count, then call [`step`](Self::step) once per sampling
/// period with the new counts. Implementations never panic on any input
/// values (counts wrap, accelerations are finite by contract but
/// non-finite values must not poison other axes) and never allocate in
/// `step`, `reset_axis` or `write`.
pub trait BatchEstimator: Send {
    /// Number of axes in the bank.
    fn axes(&self) -> usize;

    /// Re-initialise one axis at raw count `count`: position from the count,
    /// speed and acceleration zero ([`seed_state`](Self::seed_state) at rest
    /// at that count, sign-extended).
    fn reset_axis(&mut self, axis: usize, count: i32);

    /// The exact state of one axis (this bank's own numbers converted once
    /// to f64, the count total as it is), or `None` out of range: what a
    /// bumpless retune starts the next filter from.
    fn state(&self, axis: usize) -> Option<AxisState>;

    /// Re-initialise one axis from `state`, in this bank's own number format
    /// (rounded, saturated; a non-finite value is 0): count total
    /// `state.total` (the raw count is its low 32 bits), position
    /// `total·2π/cpr + offset` where the filter keeps a position of its own,
    /// speed and acceleration. A filter's other internal states (covariances,
    /// edge times) restart as [`reset_axis`](Self::reset_axis) sets them
    /// (a same-kind retune keeps them: [`adopt_states`](Self::adopt_states)).
    /// Out of range: nothing.
    fn seed_state(&mut self, axis: usize, state: &AxisState);

    /// Advance every axis by `periods` sampling periods (`periods >= 1`; more
    /// than one means frames were lost: predict through the missing ones, then
    /// update with these counts). `counts` and `expected_accel` (ă, rad/s²)
    /// have [`axes`](Self::axes) elements; `edge_age_ns` is each axis's edge
    /// age (ABI v2 `AxisSample::edge_age_ns`: ns from the last count edge to
    /// the sample instant, `u32::MAX` = not known), as many as are known
    /// (`&[]`: none). Filters without an ă input ignore it; those that do not
    /// use edge times ignore the ages (a [`Bank`] hands them to its
    /// [`Kernel`]; those of `sslkf:edges`, `sslkf-f64:edges` and `mt-method`
    /// read them through [`Batch::edge_age`]).
    fn step(&mut self, counts: &[i32], expected_accel: &[f32], edge_age_ns: &[u32], periods: u32);

    /// Write every axis's current estimate into `out` (`axes()` elements):
    /// position (rad, unwrapped), velocity (rad/s), acceleration (rad/s²) and
    /// the status bits the filter itself knows (`SATURATED`), with
    /// `status[i]` (the bits the frame's checks set) OR-ed into estimate `i`
    /// as far as both go (`&[]`: none), in the same pass.
    fn write(&self, out: &mut [AxisEstimate], status: &[u32]);

    /// Run the dispatch variant `dispatch` from now on (banks start with
    /// [`Dispatch::from_env`]); the variants compute the same bits, so this
    /// only changes speed.
    fn set_dispatch(&mut self, dispatch: Dispatch);

    /// This bank as [`Any`](core::any::Any), for
    /// [`adopt_states`](Self::adopt_states) to recognise its own kind.
    fn as_any(&self) -> &dyn core::any::Any;

    /// A same-kind retune of the axes `src` of `from` into the axes from
    /// `dest` on (as `slice::copy_within` names them): each takes its whole
    /// state (covariances, edge times, every internal lane, not only what
    /// [`AxisState`] carries), when `from` is the same kind of filter and
    /// keeps its state in the same number format; the new coefficients then
    /// go on from exactly where the old ones were. Returns how many, counted
    /// from the first, it adopted; the others are unchanged (the caller seeds
    /// them from [`state`](Self::state) instead). No allocation.
    fn adopt_states(&mut self, from: &dyn BatchEstimator, src: Range<usize>, dest: usize) -> usize;

    /// The encoder's edge offsets this bank has learnt for one axis
    /// (`sslkf:edges`, `sslkf-f64:edges`: [`edge_offsets`]); `None` for a
    /// filter that learns none, or out of range.
    fn edge_offsets(&self, axis: usize) -> Option<edge_offsets::AxisOffsets>;
}

/// One axis's state in a form every filter kind can start from
/// ([`BatchEstimator::state`], [`BatchEstimator::seed_state`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AxisState {
    /// The unwrapped count total; its low 32 bits are the last raw count.
    pub total: i64,
    /// The position estimate less `total·2π/cpr`, rad.
    pub offset: f64,
    /// Speed, rad/s.
    pub velocity: f64,
    /// Acceleration, rad/s² (ε̂ + ă for the SSLKF family).
    pub acceleration: f64,
    /// The ă included in `acceleration`, rad/s² (0 for kinds without an ă input).
    pub expected_accel: f64,
}

impl AxisState {
    /// At rest at count total `total` (a re-initialisation).
    pub fn at_rest(total: i64) -> Self {
        Self {
            total,
            ..Self::default()
        }
    }

    /// The state of a filter without an ă input (`expected_accel` 0).
    pub(crate) fn without_accel(total: i64, offset: f64, velocity: f64, acceleration: f64) -> Self {
        Self {
            total,
            offset,
            velocity,
            acceleration,
            expected_accel: 0.0,
        }
    }
}

/// `x`, or 0 when it is NaN or infinite.
pub(crate) fn finite(x: f64) -> f64 {
    if x.is_finite() { x } else { 0.0 }
}

/// `x` rounded to i32, saturating, non-finite → 0 (a seed in a fixed-point format).
pub(crate) fn round_sat(x: f64) -> i32 {
    finite(x).round() as i32
}

/// The count total that has `count` as its low 32 bits (modulo 2^32) and
/// lies nearest `near` (a position in counts, e.g. the last estimate or its
/// prediction): how a re-initialisation the source did not ask for keeps the
/// multi-turn position. A non-finite `near` (or beyond ±2^62) gives `count`
/// sign-extended.
pub fn nearest_total(count: i32, near: f64) -> i64 {
    if !near.is_finite() || near.abs() > 4.6e18 {
        return i64::from(count);
    }
    let base = near.round() as i64;
    base.wrapping_add(i64::from(count.wrapping_sub(base as i32)))
}

/// The units of an f64 kernel's lanes: counts of `rad_per_count` radians,
/// SI units over periods of `period_s`. Two kernels with equal units keep
/// states that mean the same ([`Kernel::same_format`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AxisUnits {
    pub(crate) rad_per_count: f64,
    pub(crate) period_s: f64,
}

impl AxisUnits {
    /// The units of `axis`.
    pub(crate) fn of(axis: &AxisConfig) -> Self {
        Self {
            rad_per_count: axis.rad_per_count(),
            period_s: axis.period_s,
        }
    }
}

/// `x` where it is finite and > 0, else `otherwise` (a filter parameter
/// out of its domain takes its documented fallback).
pub(crate) fn positive_or(x: f64, otherwise: f64) -> f64 {
    if x.is_finite() && x > 0.0 {
        x
    } else {
        otherwise
    }
}

/// The count step, written once for every filter, the replay and the
/// LinuxCNC bridge: the wrapping i32 difference from the last raw count
/// `last` to `count`, and `last` becomes `count`. It follows a counter that
/// wraps at ±2^31 as long as fewer than 2^31 counts pass between two
/// samples. Its two running totals: `unwrap_step` (an i64 total, the f64
/// kinds) and `fixed::lane_count_step` (the last count and its wraps as
/// two i32 lanes: `sslkf`, `sslkf:edges`, `sdkf`).
#[inline(always)]
pub fn count_step(last: &mut i32, count: i32) -> i32 {
    let delta = count.wrapping_sub(*last);
    *last = count;
    delta
}

/// [`count_step`] into the unwrapped count total `total`, whose low 32 bits
/// are the last raw count (it starts at a count, or at a seed's total, and
/// moves by the step's differences); returns the difference.
#[inline(always)]
pub(crate) fn unwrap_step(total: &mut i64, count: i32) -> i32 {
    let mut last = *total as i32;
    let delta = count_step(&mut last, count);
    *total = total.wrapping_add(i64::from(delta));
    delta
}

/// Unwraps raw i32 quadrature counts into a 64-bit running total, per axis
/// (`unwrap_step` on each; the total's low 32 bits are the last raw count).
///
/// Differences are taken wrapping, so a counter that wraps at ±2^31 is
/// followed exactly as long as fewer than 2^31 counts pass between two
/// samples.
#[derive(Debug, Clone, Default)]
pub struct CountUnwrapper {
    total: Vec<i64>,
}

impl CountUnwrapper {
    /// `axes` axes, all at count 0.
    pub fn new(axes: usize) -> Self {
        Self {
            total: vec![0; axes],
        }
    }

    /// Restart one axis: its total becomes `count` (sign-extended).
    pub fn reset(&mut self, axis: usize, count: i32) {
        self.total[axis] = i64::from(count);
    }

    /// Restart one axis at count total `total` (its low 32 bits the raw count).
    pub fn set(&mut self, axis: usize, total: i64) {
        self.total[axis] = total;
    }

    /// Take a new raw count; returns the wrapping difference to the previous one.
    #[inline]
    pub fn update(&mut self, axis: usize, count: i32) -> i32 {
        unwrap_step(&mut self.total[axis], count)
    }

    /// The unwrapped total of one axis.
    #[inline]
    pub fn total(&self, axis: usize) -> i64 {
        self.total[axis]
    }

    /// The unwrapped totals of every axis.
    pub fn totals(&self) -> &[i64] {
        &self.total
    }

    /// The totals, for a batched pass that runs `unwrap_step` on them itself.
    pub fn totals_mut(&mut self) -> &mut [i64] {
        &mut self.total
    }
}

impl core::fmt::Debug for dyn BatchEstimator {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "BatchEstimator({} axes)", self.axes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn count_unwrapper_follows_i32_wrap() {
        let mut sut = CountUnwrapper::new(1);
        sut.reset(0, i32::MAX - 1);
        assert_eq!(sut.update(0, i32::MAX), 1);
        assert_eq!(sut.update(0, i32::MIN), 1);
        assert_eq!(sut.update(0, i32::MIN + 5), 5);
        // (MAX - 1) + 1 + 1 + 5
        assert_eq!(sut.total(0), i64::from(i32::MAX) + 6);
        assert_eq!(sut.update(0, i32::MAX), -6);
        assert_eq!(sut.total(0), i64::from(i32::MAX));
    }

    #[test]
    fn both_count_unwrappers_agree_works() {
        // The i64 total (`unwrap_step`) against the 32-bit-lane form (last
        // count + i32 wraps, `fixed::lane_count_step`) and an i128 reference of
        // the wrapping differences, from a seed several turns of 2^32 out.
        let mut rng = crate::filter::bank::testing::rng(7);
        let start = 3 * (1i64 << 32) - 5;
        let (mut total, mut last, mut wraps) = (start, start as i32, 3i32);
        let mut reference = i128::from(start);
        let mut count = last;
        for k in 0..20_000 {
            let r = rng();
            count = match k % 4 {
                0 => count.wrapping_add((r >> 40) as i32 - (1 << 23)),
                1 => r as i32,
                2 => i32::MAX - (r % 3) as i32,
                _ => i32::MIN + (r % 3) as i32,
            };
            let delta = unwrap_step(&mut total, count);
            assert_eq!(delta, count.wrapping_sub(last));
            reference += i128::from(delta);
            assert_eq!(fixed::lane_count_step(&mut last, &mut wraps, count), delta);
            assert_eq!(i128::from(total), reference, "step {k}");
            assert_eq!(
                (i64::from(wraps) << 32) + i64::from(last),
                total,
                "step {k}"
            );
        }
    }

    #[test]
    fn nearest_total_keeps_the_turns_works() {
        // Independent: the candidates count + j·2^32, the nearest by brute force.
        let two32 = 1i64 << 32;
        for (count, near) in [
            (5i32, 5.0f64),
            (i32::MIN + 3, f64::from(i32::MAX) + 10.0),
            (i32::MAX - 2, -(f64::from(i32::MAX)) - 10.0),
            (17, 3.0 * two32 as f64 + 1e6),
            (-4, -7.5 * two32 as f64),
        ] {
            let want = (-10..=10)
                .map(|j| i64::from(count) + j * two32)
                .min_by(|a, b| {
                    (*a as f64 - near)
                        .abs()
                        .total_cmp(&(*b as f64 - near).abs())
                })
                .unwrap();
            assert_eq!(nearest_total(count, near), want, "{count} near {near}");
        }
        assert_eq!(nearest_total(9, f64::NAN), 9);
    }
}
