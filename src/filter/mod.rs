//! The estimators: fixed-point SSLKF (Bellini et al.), its f64 reference,
//! the adaptive SDKF with PLL acceleration (Wang & Wan), and the baselines.
//!
//! Every filter follows one shape: a configuration value designed off the hot
//! path, per-axis state stored structure-of-arrays, and one
//! [`BatchEstimator::step`] call that advances every axis of a frame by one
//! sampling period. Nothing here allocates after construction.
#![forbid(unsafe_code)]

pub mod baseline;
pub mod mt_method;
pub mod sdkf;
pub mod simd;
pub mod spec;
pub mod sslkf;
pub mod sslkf_edges;
pub mod sslkf_f64;

pub use crate::ipc::abi::AxisEstimate;
pub use crate::params::AxisConfig;
pub use simd::{Dispatch, kernel_name};
pub use spec::{FilterKind, FilterSpec, SpecError};

/// `x` as f64, or 0 when it is NaN or infinite (a seed from another filter's estimate).
pub(crate) fn finite_or_zero(x: f32) -> f64 {
    if x.is_finite() { f64::from(x) } else { 0.0 }
}

/// OR `status[i]` into the status of `out[i]`, as far as both go.
pub(crate) fn or_status(out: &mut [AxisEstimate], status: &[u32]) {
    for (e, &s) in out.iter_mut().zip(status) {
        e.status |= s;
    }
}

/// A bank of identical filters, one per axis, stepped together.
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
    /// speed and acceleration zero.
    fn reset_axis(&mut self, axis: usize, count: i32);

    /// Re-initialise one axis bumplessly, from another filter's estimate
    /// `from` (position, velocity, acceleration) at raw count `count`. The
    /// default restarts from rest ([`reset_axis`](Self::reset_axis)); filters
    /// that can take a state override it.
    fn seed_axis(&mut self, axis: usize, count: i32, from: &AxisEstimate) {
        let _ = from;
        self.reset_axis(axis, count);
    }

    /// Advance every axis by `periods` sampling periods (`periods >= 1`; more
    /// than one means frames were lost: predict through the missing ones, then
    /// update with these counts). `counts` and `expected_accel` (ă, rad/s²)
    /// have [`axes`](Self::axes) elements. Filters without an ă input ignore it.
    fn step(&mut self, counts: &[i32], expected_accel: &[f32], periods: u32);

    /// [`step`](Self::step) with each axis's edge age (ABI v2
    /// `AxisSample::edge_age_ns`: ns from the last count edge to the sample
    /// instant, `u32::MAX` = not known). Filters that do not use edge times
    /// ignore it (this default); `sslkf:edges` and `mt-method` override it.
    fn step_with_edges(
        &mut self,
        counts: &[i32],
        expected_accel: &[f32],
        edge_age_ns: &[u32],
        periods: u32,
    ) {
        let _ = edge_age_ns;
        self.step(counts, expected_accel, periods)
    }

    /// Write every axis's current estimate into `out` (`axes()` elements):
    /// position (rad, unwrapped), velocity (rad/s), acceleration (rad/s²) and
    /// the status bits the filter itself knows (`SATURATED`); other bits zero.
    fn write(&self, out: &mut [AxisEstimate]);

    /// [`write`](Self::write), with `status[i]` OR-ed into the status bits of
    /// estimate `i` (the bits the frame's checks set). Filters that can do it
    /// in the same pass override this default.
    fn write_with_status(&self, out: &mut [AxisEstimate], status: &[u32]) {
        self.write(out);
        or_status(out, status);
    }

    /// Run the kernel variant `dispatch` from now on (banks start with
    /// [`Dispatch::from_env`]); the variants compute the same bits, so this
    /// only changes speed. A filter with one variant ignores it.
    fn set_dispatch(&mut self, dispatch: Dispatch) {
        let _ = dispatch;
    }
}

/// Unwraps raw i32 quadrature counts into a 64-bit running total, per axis.
///
/// Differences are taken wrapping, so a counter that wraps at ±2^31 is
/// followed exactly as long as fewer than 2^31 counts pass between two
/// samples.
#[derive(Debug, Clone, Default)]
pub struct CountUnwrapper {
    last: Vec<i32>,
    total: Vec<i64>,
}

impl CountUnwrapper {
    /// `axes` axes, all at count 0.
    pub fn new(axes: usize) -> Self {
        Self {
            last: vec![0; axes],
            total: vec![0; axes],
        }
    }

    /// Restart one axis: its total becomes `count` (sign-extended).
    pub fn reset(&mut self, axis: usize, count: i32) {
        self.last[axis] = count;
        self.total[axis] = i64::from(count);
    }

    /// Take a new raw count; returns the wrapping difference to the previous one.
    #[inline]
    pub fn update(&mut self, axis: usize, count: i32) -> i32 {
        let delta = count.wrapping_sub(self.last[axis]);
        self.last[axis] = count;
        self.total[axis] = self.total[axis].wrapping_add(i64::from(delta));
        delta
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

    /// The last raw counts and the totals, for a batched kernel that does
    /// [`update`](Self::update)'s arithmetic itself.
    pub fn lanes_mut(&mut self) -> (&mut [i32], &mut [i64]) {
        (&mut self.last, &mut self.total)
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
}
