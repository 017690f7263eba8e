//! The M/T method with edge timestamps (`mt-method`): the textbook baseline
//! for an encoder interface that time-stamps its count edges.
//!
//! Speed is the count difference over the time between the first and the
//! last edge of the window, ω = Δc·2π/(cpr·Δt_edges). The window is the
//! span from the previous sample's last edge to this sample's last edge: it
//! holds exactly Δc edge intervals, so the estimate has no quantisation
//! error (only the capture clock's). With edge ages `a_k` (ns from the last
//! edge to sample k) and `p` periods between the samples,
//! Δt_edges = a_(k−1) + p·T − a_k.
//!
//! Without a new edge the last speed is held, bounded by what the missing
//! edge proves: |ω| ≤ one count over the time since the last edge. After
//! `timeout` without an edge the speed is 0 (LinuxCNC hostmot2's
//! `vel-timeout`, default 0.5 s as there). With an unknown edge age
//! (`u32::MAX`) the period is estimated by the M-method. Acceleration is the
//! difference of two successive M/T speeds over the time between their
//! edges. f64, structure-of-arrays, no allocation after construction: a
//! [`Kernel`] of the generic [`Bank`], which keeps the step protocol (this
//! kernel steps through any gap); the estimates are written by the
//! baselines' vectorised store, with the frame's status in the same pass.

use super::bank::{Bank, Batch, Kernel, Output};
use super::baseline::write_f64;
use super::lanes::lanes;
use super::{AxisConfig, AxisState, AxisUnits, Dispatch, finite, positive_or, unwrap_step};

/// LinuxCNC's default `vel-timeout`, s.
pub const DEFAULT_TIMEOUT_S: f64 = 0.5;

/// The coefficients of the M/T method; the per-axis state is an
/// [`MtMethodState`].
#[derive(Debug, Clone)]
pub struct MtMethod {
    units: AxisUnits,
    timeout_s: f64,
}

lanes! {
    /// The per-axis state of the M/T method, structure of arrays.
    pub struct MtMethodState {
        /// Unwrapped counts, their low 32 bits the last raw count ([`unwrap_step`]).
        total: i64 = 0,
        /// Time from the last edge to the last sample, s (infinite: not known).
        since_edge: f64 = f64::INFINITY,
        /// Reported speed, rad/s.
        omega: f64 = 0.0,
        /// The last M/T measurement, rad/s (what is held).
        measured: f64 = 0.0,
        /// Acceleration, rad/s².
        alpha: f64 = 0.0,
    }
}

/// The M/T method for a bank of identical axes.
pub type MtMethodBank = Bank<MtMethod>;

impl MtMethod {
    /// The coefficients for `axis`; the speed drops to 0 after `timeout_s`
    /// without an edge (non-finite or ≤ 0: [`DEFAULT_TIMEOUT_S`]).
    pub fn new(timeout_s: f64, axis: &AxisConfig) -> Self {
        Self {
            units: AxisUnits::of(axis),
            timeout_s: positive_or(timeout_s, DEFAULT_TIMEOUT_S),
        }
    }

    /// The timeout in use, s.
    pub fn timeout_s(&self) -> f64 {
        self.timeout_s
    }
}

impl Bank<MtMethod> {
    /// A bank of `axes` M/T estimators for `axis`; the speed drops to 0 after
    /// `timeout_s` without an edge (non-finite or ≤ 0: [`DEFAULT_TIMEOUT_S`]).
    pub fn new(timeout_s: f64, axis: &AxisConfig, axes: usize) -> Self {
        Self::of(MtMethod::new(timeout_s, axis), axes)
    }

    /// The timeout in use, s.
    pub fn timeout_s(&self) -> f64 {
        self.coefficients().timeout_s
    }
}

/// The M/T method's step (per axis, branching: not vectorised) and write.
impl Kernel for MtMethod {
    type State = MtMethodState;
    const ACCEL: bool = false;
    /// Any gap is stepped through.
    const MAX_GAP: u32 = u32::MAX;

    fn new_state(&self, axes: usize) -> MtMethodState {
        MtMethodState::new(axes)
    }

    /// The position is the count's: no offset.
    fn state(&self, q: &MtMethodState, axis: usize) -> AxisState {
        let (w, a) = (q.omega[axis], q.alpha[axis]);
        AxisState::without_accel(q.total[axis], 0.0, w, a)
    }

    /// The speed (also as the held measurement) and the acceleration from
    /// `state`; the last edge's time not known.
    fn seed(&self, q: &mut MtMethodState, axis: usize, state: &AxisState) {
        q.total[axis] = state.total;
        q.since_edge[axis] = f64::INFINITY;
        q.omega[axis] = finite(state.velocity);
        q.measured[axis] = q.omega[axis];
        q.alpha[axis] = finite(state.acceleration);
    }

    /// The frame's axes by their edge ages ([`Batch::edge_age`]); an age
    /// not known (`u32::MAX`, or none given): the M-method.
    fn run(&self, q: &mut MtMethodState, _dispatch: Dispatch, f: Batch<'_>) {
        let dt = self.units.period_s * f64::from(f.periods);
        let r = f.start..f.start + f.counts.len();
        let total = &mut q.total[r.clone()];
        let (since_edge, omega) = (&mut q.since_edge[r.clone()], &mut q.omega[r.clone()]);
        let (measured, alpha) = (&mut q.measured[r.clone()], &mut q.alpha[r]);
        for (i, &c) in f.counts.iter().enumerate() {
            let delta = f64::from(unwrap_step(&mut total[i], c));
            let age = f.edge_age(i);
            if age == u32::MAX {
                let w = delta * self.units.rad_per_count / dt;
                alpha[i] = (w - omega[i]) / dt;
                omega[i] = w;
                measured[i] = w;
                since_edge[i] = f64::INFINITY;
                continue;
            }
            let age_s = f64::from(age) * 1e-9;
            let expected = since_edge[i] + dt;
            let new_edge = delta != 0.0 || age_s + 0.5 * self.units.period_s < expected;
            if new_edge && delta != 0.0 {
                // Δc edges between the previous last edge and this one.
                let span = expected - age_s;
                let w = if span.is_finite() && span > 0.0 {
                    delta * self.units.rad_per_count / span
                } else {
                    delta * self.units.rad_per_count / dt
                };
                let between = if span.is_finite() && span > 0.0 {
                    span
                } else {
                    dt
                };
                alpha[i] = (w - measured[i]) / between;
                omega[i] = w;
                measured[i] = w;
            } else if new_edge {
                // Edges that cancel (a count left and re-entered): no net motion.
                alpha[i] = 0.0;
                omega[i] = 0.0;
                measured[i] = 0.0;
            } else if age_s > self.timeout_s {
                alpha[i] = 0.0;
                omega[i] = 0.0;
            } else {
                // No edge yet: the speed is at most one count over the time since the last one.
                let bound = self.units.rad_per_count / age_s.max(f64::MIN_POSITIVE);
                let held = measured[i];
                if held.abs() > bound {
                    omega[i] = bound.copysign(held);
                    alpha[i] = 0.0;
                } else {
                    omega[i] = held;
                }
            }
            since_edge[i] = age_s;
        }
    }

    /// The baselines' `write_f64` (no offset), the frame's status in the
    /// same pass.
    fn write(&self, q: &MtMethodState, dispatch: Dispatch, out: Output<'_>) {
        let (rpc, total) = (self.units.rad_per_count, &q.total);
        let Output { estimates, status } = out;
        write_f64(
            dispatch, rpc, estimates, total, None, &q.omega, &q.alpha, status,
        );
    }

    /// The lanes are counts and SI units: the same for the same axis scale.
    fn same_format(&self, old: &Self) -> bool {
        self.units == old.units
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::bank::MAX_GAP_PERIODS;
    use crate::filter::bank::testing::{assert_run_honours_start, assert_status_in_write};
    use crate::filter::{AxisEstimate, BatchEstimator};
    use core::f64::consts::TAU;

    const T: f64 = 150e-6;

    /// One axis of the paper's drive with timeout `timeout_s`, reset at count 0.
    fn bank(timeout_s: f64) -> MtMethodBank {
        let mut sut = MtMethodBank::new(timeout_s, &AxisConfig::PAPER_DRIVE, 1);
        sut.reset_axis(0, 0);
        sut
    }

    fn velocity(b: &MtMethodBank) -> f64 {
        let mut out = [AxisEstimate::default()];
        b.write(&mut out, &[]);
        f64::from(out[0].velocity)
    }

    #[test]
    fn two_edges_give_the_exact_speed_works() {
        let mut sut = bank(0.5);
        // Edge into count 1 at 40 µs before sample 1; count 2 at 10 µs before sample 4.
        sut.step(&[1], &[0.0], &[40_000], 1);
        for age in [190_000, 340_000] {
            sut.step(&[1], &[0.0], &[age], 1);
        }
        sut.step(&[2], &[0.0], &[10_000], 1);
        // One count in 40 + 3·150 − 10 = 480 µs.
        let want = TAU / 8192.0 / 480e-6;
        assert!(
            (velocity(&sut) - want).abs() < 1e-4 * want,
            "{}",
            velocity(&sut)
        );
    }

    #[test]
    fn no_edge_bounds_then_times_out_works() {
        let mut sut = bank(0.01);
        sut.step(&[1], &[0.0], &[0], 1);
        sut.step(&[2], &[0.0], &[0], 1); // one count per period
        let fast = TAU / 8192.0 / T;
        assert!((velocity(&sut) - fast).abs() < 1e-3 * fast);
        // Then no edge: the bound q/age takes over, then the timeout.
        let mut age = 0u32;
        let mut last = velocity(&sut);
        for _ in 0..60 {
            age += 150_000;
            sut.step(&[2], &[0.0], &[age], 1);
            let v = velocity(&sut);
            let bound = TAU / 8192.0 / (f64::from(age) * 1e-9);
            if f64::from(age) * 1e-9 <= 0.01 {
                assert!(v <= last + 1e-6 && (v - bound.min(fast)).abs() < 1e-3 * fast);
            } else {
                assert_eq!(v, 0.0);
            }
            last = v;
        }
    }

    #[test]
    fn any_gap_is_stepped_through_works() {
        // A gap of any length is stepped through (no re-initialisation past
        // the SSLKF's limit): the M/T speed over the gap.
        for periods in [MAX_GAP_PERIODS + 1, MAX_GAP_PERIODS + 2, 5000] {
            let mut sut = bank(0.5);
            sut.step(&[1], &[0.0], &[0], 1);
            sut.step(&[3], &[0.0], &[0], periods);
            let want = 2.0 * TAU / (8192.0 * T * f64::from(periods));
            assert!((velocity(&sut) - want).abs() < 1e-6 * want, "{periods}");
        }
    }

    #[test]
    fn kernel_honours_the_frame_start_works() {
        for periods in [1, 3, MAX_GAP_PERIODS + 1] {
            assert_run_honours_start(&MtMethod::new(0.5, &AxisConfig::PAPER_DRIVE), periods);
        }
    }

    #[test]
    fn write_with_a_status_is_write_with_the_status_works() {
        // Before, the default (write, then OR the status); now the same pass.
        let axes = 9;
        let mut sut = MtMethodBank::new(0.5, &AxisConfig::PAPER_DRIVE, axes);
        let counts: Vec<i32> = (0..axes as i32)
            .map(|i| (i32::MAX - 4).wrapping_add(3 * i))
            .collect();
        for (i, &c) in counts.iter().enumerate() {
            sut.reset_axis(i, c.wrapping_sub(5 * i as i32));
        }
        let ages: Vec<u32> = (0..axes as u32).map(|i| 10_000 * i).collect();
        sut.step(&counts, &[], &ages, 2);
        let status: Vec<u32> = (0..axes as u32).map(|i| 0x8000_0001 ^ (i << 3)).collect();
        assert_status_in_write(&sut, &status, 4);
        let mut out = vec![AxisEstimate::default(); axes];
        sut.write(&mut out, &[]);
        for (i, o) in out.iter().enumerate() {
            let total = sut.state(i).unwrap().total;
            assert_eq!(o.position, total as f64 * TAU / 8192.0, "axis {i}");
            assert_eq!(o.velocity, sut.lanes().omega[i] as f32, "axis {i}");
            assert_eq!(o.acceleration, sut.lanes().alpha[i] as f32, "axis {i}");
            assert_eq!(o.status, 0, "axis {i}");
        }
        assert!(out.iter().skip(1).all(|o| o.velocity != 0.0));
    }

    #[test]
    fn unknown_age_is_the_m_method_works() {
        let mut sut = bank(0.5);
        sut.step(&[3], &[0.0], &[], 1);
        let want = 3.0 * TAU / (8192.0 * T);
        assert!((velocity(&sut) - want).abs() < 1e-4 * want);
    }
}
