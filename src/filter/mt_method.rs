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
//! edges. f64, structure-of-arrays, no allocation after construction.

use super::bank::{MAX_GAP_PERIODS, active};
use super::{AxisConfig, AxisEstimate, AxisState, BatchEstimator, CountUnwrapper, finite};

/// LinuxCNC's default `vel-timeout`, s.
pub const DEFAULT_TIMEOUT_S: f64 = 0.5;

/// The M/T method for a bank of identical axes.
#[derive(Debug, Clone)]
pub struct MtMethodBank {
    rad_per_count: f64,
    period_s: f64,
    timeout_s: f64,
    counts: CountUnwrapper,
    /// Time from the last edge to the last sample, s (infinite: not known).
    since_edge: Vec<f64>,
    /// Reported speed, rad/s.
    omega: Vec<f64>,
    /// The last M/T measurement, rad/s (what is held).
    measured: Vec<f64>,
    /// Acceleration, rad/s².
    alpha: Vec<f64>,
}

impl MtMethodBank {
    /// A bank of `axes` M/T estimators for `axis`; the speed drops to 0 after
    /// `timeout_s` without an edge (non-finite or ≤ 0: [`DEFAULT_TIMEOUT_S`]).
    pub fn new(timeout_s: f64, axis: &AxisConfig, axes: usize) -> Self {
        let timeout_s = if timeout_s.is_finite() && timeout_s > 0.0 {
            timeout_s
        } else {
            DEFAULT_TIMEOUT_S
        };
        Self {
            rad_per_count: axis.rad_per_count(),
            period_s: axis.period_s,
            timeout_s,
            counts: CountUnwrapper::new(axes),
            since_edge: vec![f64::INFINITY; axes],
            omega: vec![0.0; axes],
            measured: vec![0.0; axes],
            alpha: vec![0.0; axes],
        }
    }

    /// The timeout in use, s.
    pub fn timeout_s(&self) -> f64 {
        self.timeout_s
    }
}

impl BatchEstimator for MtMethodBank {
    fn axes(&self) -> usize {
        self.omega.len()
    }

    /// The position is the count's: no offset.
    fn state(&self, axis: usize) -> Option<AxisState> {
        let total = *self.counts.totals().get(axis)?;
        let (w, a) = (self.omega[axis], self.alpha[axis]);
        Some(AxisState::without_accel(total, 0.0, w, a))
    }

    /// The speed (also as the held measurement) and the acceleration from
    /// `state`; the last edge's time not known.
    fn seed_state(&mut self, axis: usize, state: &AxisState) {
        if axis >= self.axes() {
            return;
        }
        self.counts.set(axis, state.total);
        self.since_edge[axis] = f64::INFINITY;
        self.omega[axis] = finite(state.velocity);
        self.measured[axis] = self.omega[axis];
        self.alpha[axis] = finite(state.acceleration);
    }

    /// Without edge ages: the M-method.
    fn step(&mut self, counts: &[i32], expected_accel: &[f32], periods: u32) {
        self.step_with_edges(counts, expected_accel, &[], periods);
    }

    /// Missing `edge_age_ns` entries are "not known"; more than
    /// [`MAX_GAP_PERIODS`] + 1 periods re-initialises the axes at these counts.
    fn step_with_edges(
        &mut self,
        counts: &[i32],
        _expected_accel: &[f32],
        edge_age_ns: &[u32],
        periods: u32,
    ) {
        if periods.max(1) - 1 > MAX_GAP_PERIODS {
            for (i, &c) in active(self.axes(), counts).iter().enumerate() {
                self.reset_axis(i, c);
            }
            return;
        }
        let dt = self.period_s * f64::from(periods.max(1));
        for (i, &c) in active(self.axes(), counts).iter().enumerate() {
            let delta = f64::from(self.counts.update(i, c));
            let age = edge_age_ns.get(i).copied().unwrap_or(u32::MAX);
            if age == u32::MAX {
                let w = delta * self.rad_per_count / dt;
                self.alpha[i] = (w - self.omega[i]) / dt;
                self.omega[i] = w;
                self.measured[i] = w;
                self.since_edge[i] = f64::INFINITY;
                continue;
            }
            let age_s = f64::from(age) * 1e-9;
            let expected = self.since_edge[i] + dt;
            let new_edge = delta != 0.0 || age_s + 0.5 * self.period_s < expected;
            if new_edge && delta != 0.0 {
                // Δc edges between the previous last edge and this one.
                let span = expected - age_s;
                let w = if span.is_finite() && span > 0.0 {
                    delta * self.rad_per_count / span
                } else {
                    delta * self.rad_per_count / dt
                };
                let between = if span.is_finite() && span > 0.0 {
                    span
                } else {
                    dt
                };
                self.alpha[i] = (w - self.measured[i]) / between;
                self.omega[i] = w;
                self.measured[i] = w;
            } else if new_edge {
                // Edges that cancel (a count left and re-entered): no net motion.
                self.alpha[i] = 0.0;
                self.omega[i] = 0.0;
                self.measured[i] = 0.0;
            } else if age_s > self.timeout_s {
                self.alpha[i] = 0.0;
                self.omega[i] = 0.0;
            } else {
                // No edge yet: the speed is at most one count over the time since the last one.
                let bound = self.rad_per_count / age_s.max(f64::MIN_POSITIVE);
                let held = self.measured[i];
                if held.abs() > bound {
                    self.omega[i] = bound.copysign(held);
                    self.alpha[i] = 0.0;
                } else {
                    self.omega[i] = held;
                }
            }
            self.since_edge[i] = age_s;
        }
    }

    fn write(&self, out: &mut [AxisEstimate]) {
        for (i, o) in out.iter_mut().enumerate().take(self.axes()) {
            *o = AxisEstimate {
                position: self.counts.total(i) as f64 * self.rad_per_count,
                velocity: self.omega[i] as f32,
                acceleration: self.alpha[i] as f32,
                status: 0,
                reserved: 0,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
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
        b.write(&mut out);
        f64::from(out[0].velocity)
    }

    #[test]
    fn two_edges_give_the_exact_speed_works() {
        let mut sut = bank(0.5);
        // Edge into count 1 at 40 µs before sample 1; count 2 at 10 µs before sample 4.
        sut.step_with_edges(&[1], &[0.0], &[40_000], 1);
        for age in [190_000, 340_000] {
            sut.step_with_edges(&[1], &[0.0], &[age], 1);
        }
        sut.step_with_edges(&[2], &[0.0], &[10_000], 1);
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
        sut.step_with_edges(&[1], &[0.0], &[0], 1);
        sut.step_with_edges(&[2], &[0.0], &[0], 1); // one count per period
        let fast = TAU / 8192.0 / T;
        assert!((velocity(&sut) - fast).abs() < 1e-3 * fast);
        // Then no edge: the bound q/age takes over, then the timeout.
        let mut age = 0u32;
        let mut last = velocity(&sut);
        for _ in 0..60 {
            age += 150_000;
            sut.step_with_edges(&[2], &[0.0], &[age], 1);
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
    fn a_gap_beyond_the_limit_reinitialises_works() {
        // MAX_GAP_PERIODS + 1 periods are stepped through, one more
        // re-initialises at the frame's count (the last edge not known).
        let mut sut = bank(0.5);
        sut.step_with_edges(&[1], &[0.0], &[0], 1);
        sut.step_with_edges(&[2], &[0.0], &[0], MAX_GAP_PERIODS + 1);
        assert!(velocity(&sut) > 0.0);
        sut.step_with_edges(&[-3], &[0.0], &[0], MAX_GAP_PERIODS + 2);
        assert_eq!(sut.state(0), Some(AxisState::at_rest(-3)));
        // At rest with the edge not known: the next step is the M-method's.
        sut.step(&[-1], &[0.0], 1);
        let want = 2.0 * TAU / (8192.0 * T);
        assert!((velocity(&sut) - want).abs() < 1e-4 * want);
    }

    #[test]
    fn unknown_age_is_the_m_method_works() {
        let mut sut = bank(0.5);
        sut.step(&[3], &[0.0], 1);
        let want = 3.0 * TAU / (8192.0 * T);
        assert!((velocity(&sut) - want).abs() < 1e-4 * want);
    }
}
