//! The SSLKF in f64 (Bellini eq. 4 with ă through b): the reference that
//! measures the fixed-point filter's error.
//!
//! State per axis, structure-of-arrays: θ̂ (rad, unwrapped), ω̂ (rad/s),
//! ε̂ (rad/s²). The measurement is the unwrapped count · 2π/cpr.
//!
//! It is written as a user would write eq. 4 in f64, one axis at a time; the
//! batch is one pass over the arrays, compiled per SIMD level and dispatched
//! at run time ([`super::simd`]), like every bank, so the comparison with the
//! fixed-point kernel is of arithmetic, not of loop structure.

use super::bank::{core_state, dispatched, step_observer, write_pass};
use super::gap::GapGain;
use super::simd::{Dispatch, i64_to_f64};
use super::{AxisConfig, AxisEstimate, AxisState, BatchEstimator, CountUnwrapper, finite};
use crate::design::{DesignError, SslkfDesign};
use crate::params::SslkfParams;
use core::f64::consts::TAU;

/// The f64 SSLKF for a bank of identical axes.
#[derive(Debug, Clone)]
pub struct SslkfF64Bank {
    core: F64Core,
    /// The gain in use (rad, rad/s, rad/s² per rad of prediction error).
    g: [f64; 3],
    dispatch: Dispatch,
}

/// What both f64 SSLKF banks (`sslkf-f64`, `sslkf-f64:edges`) are made of:
/// the design, the gap gain and the per-axis state (the count total, θ̂ in
/// rad unwrapped, ω̂, ε̂ and ă); their state and seed, written once.
#[derive(Debug, Clone)]
pub(crate) struct F64Core {
    pub(crate) design: SslkfDesign,
    /// The gain of the measurement after lost frames.
    pub(crate) gap: GapGain,
    pub(crate) period_s: f64,
    pub(crate) rad_per_count: f64,
    pub(crate) counts: CountUnwrapper,
    pub(crate) theta: Vec<f64>,
    pub(crate) omega: Vec<f64>,
    pub(crate) eps: Vec<f64>,
    pub(crate) accel: Vec<f64>,
}

impl F64Core {
    /// `axes` axes of `design` at count 0, at rest; the gap gain designed
    /// from the one-period gain `g`.
    pub(crate) fn new(design: &SslkfDesign, g: [f64; 3], axes: usize) -> Self {
        let rad_per_count = TAU / f64::from(design.axis.counts_per_rev.max(1));
        Self {
            design: *design,
            gap: GapGain::new(g, design.axis.period_s, rad_per_count),
            period_s: design.axis.period_s,
            rad_per_count,
            counts: CountUnwrapper::new(axes),
            theta: vec![0.0; axes],
            omega: vec![0.0; axes],
            eps: vec![0.0; axes],
            accel: vec![0.0; axes],
        }
    }

    pub(crate) fn axes(&self) -> usize {
        self.theta.len()
    }

    pub(crate) fn state(&self, axis: usize) -> Option<AxisState> {
        let total = *self.counts.totals().get(axis)?;
        Some(AxisState {
            total,
            offset: self.theta[axis] - i64_to_f64(total) * self.rad_per_count,
            velocity: self.omega[axis],
            acceleration: self.eps[axis] + self.accel[axis],
            expected_accel: self.accel[axis],
        })
    }

    /// θ̂ = total·q + offset, ω̂, ε̂ = the acceleration less the ă in it, ă 0
    /// (at rest at a count: a reset); `false` (and nothing) out of range.
    pub(crate) fn seed(&mut self, axis: usize, state: &AxisState) -> bool {
        if axis >= self.axes() {
            return false;
        }
        self.counts.set(axis, state.total);
        let base = i64_to_f64(state.total) * self.rad_per_count;
        self.theta[axis] = base + finite(state.offset);
        self.omega[axis] = finite(state.velocity);
        self.eps[axis] = finite(state.acceleration - state.expected_accel);
        self.accel[axis] = 0.0;
        true
    }

    /// The estimates of the first `min(out.len(), axes)` axes (status 0), by
    /// kernel variant `dispatch`.
    pub(crate) fn write(&self, dispatch: Dispatch, out: &mut [AxisEstimate]) {
        let (th, w, e, a) = (&self.theta, &self.omega, &self.eps, &self.accel);
        write_pass(self.axes(), out, None, |out, _| {
            write_estimates(dispatch, out, th, w, e, a)
        });
    }
}

/// The constants of one step.
#[derive(Debug, Clone, Copy)]
struct Step {
    t: f64,
    half_t2: f64,
    g: [f64; 3],
    rad_per_count: f64,
}

dispatched! {
    /// Eq. 4 for `counts.len()` axes (`expected_accel` as long): prediction
    /// over `s.t` (one period, or every period since the last frame in closed
    /// form after lost ones), then correction with `s.g`.
    fn eq4(
        s: Step,
        counts: &[i32],
        expected_accel: &[f32],
        last: &mut [i32],
        total: &mut [i64],
        theta: &mut [f64],
        omega: &mut [f64],
        eps: &mut [f64],
        accel: &mut [f64],
    ) {
        let n = counts.len();
        let expected_accel = &expected_accel[..n];
        let (last, total, theta) = (&mut last[..n], &mut total[..n], &mut theta[..n]);
        let (omega, eps, accel) = (&mut omega[..n], &mut eps[..n], &mut accel[..n]);
        let (t, half_t2, [g1, g2, g3]) = (s.t, s.half_t2, s.g);
        for i in 0..n {
            let a_in = f64::from(expected_accel[i]);
            let a_in = if a_in.is_finite() { a_in } else { 0.0 };
            accel[i] = a_in;
            let c = counts[i];
            let delta = c.wrapping_sub(last[i]);
            last[i] = c;
            total[i] = total[i].wrapping_add(i64::from(delta));
            let theta_meas = i64_to_f64(total[i]) * s.rad_per_count;
            let (th, w, e) = (theta[i], omega[i], eps[i]);
            let a = e + a_in;
            // Eq. 4: prediction, then correction.
            let th_p = th + t * w + half_t2 * a;
            let w_p = w + t * a;
            let err = theta_meas - th_p;
            theta[i] = th_p + g1 * err;
            omega[i] = w_p + g2 * err;
            eps[i] = e + g3 * err;
        }
    }
}

dispatched! {
    /// Writes `out.len()` estimates.
    fn write_estimates(
        out: &mut [AxisEstimate],
        theta: &[f64],
        omega: &[f64],
        eps: &[f64],
        accel: &[f64],
    ) {
        let n = out.len();
        let (theta, omega, eps, accel) = (&theta[..n], &omega[..n], &eps[..n], &accel[..n]);
        for i in 0..n {
            out[i] = AxisEstimate {
                position: theta[i],
                velocity: omega[i] as f32,
                acceleration: (eps[i] + accel[i]) as f32,
                status: 0,
                reserved: 0,
            };
        }
    }
}

impl SslkfF64Bank {
    /// Design the gains for `(p, axis)` and build `axes` filters, all at count 0.
    pub fn from_params(
        p: &SslkfParams,
        axis: &AxisConfig,
        axes: usize,
    ) -> Result<Self, DesignError> {
        let design = SslkfDesign::new(p, axis)?;
        Ok(Self::with_gains(&design, design.gains.g, axes))
    }

    /// A bank that uses gain `g` instead of the design's f64 gain (e.g.
    /// `design.gains_fixed.g`, to isolate the fixed-point arithmetic error).
    pub fn with_gains(design: &SslkfDesign, g: [f64; 3], axes: usize) -> Self {
        Self {
            core: F64Core::new(design, g, axes),
            g,
            dispatch: Dispatch::from_env(),
        }
    }

    /// One kernel call over axes `start..start + counts.len()`.
    fn run(&mut self, start: usize, counts: &[i32], expected_accel: &[f32], gap: u32) {
        // After lost frames: eq. 13 over every period since the last frame
        // (closed form), corrected with the gap gain (`super::gap`).
        let q = &mut self.core;
        let dt = q.period_s * f64::from(gap + 1);
        let s = Step {
            t: dt,
            half_t2: dt * dt / 2.0,
            g: if gap == 0 {
                self.g
            } else {
                q.gap.gain(gap + 1)
            },
            rad_per_count: q.rad_per_count,
        };
        let r = start..start + counts.len();
        let (last, total) = q.counts.lanes_mut();
        let (last, total) = (&mut last[r.clone()], &mut total[r.clone()]);
        let (th, w) = (&mut q.theta[r.clone()], &mut q.omega[r.clone()]);
        let (e, a) = (&mut q.eps[r.clone()], &mut q.accel[r]);
        // Frames after lost ones: rare, not worth a vectorised variant.
        let d = if gap == 0 {
            self.dispatch
        } else {
            Dispatch::Baseline
        };
        let (c, x) = (counts, expected_accel);
        eq4(d, s, c, x, last, total, th, w, e, a);
    }

    /// The design in use.
    pub fn design(&self) -> &SslkfDesign {
        &self.core.design
    }

    /// The gain in use.
    pub fn gain(&self) -> [f64; 3] {
        self.g
    }
}

impl BatchEstimator for SslkfF64Bank {
    core_state!();

    /// θ̂ = total·q + offset, ω̂, and ε̂ = the acceleration less the ă in it.
    fn seed_state(&mut self, axis: usize, state: &AxisState) {
        self.core.seed(axis, state);
    }

    /// Same conventions as the fixed-point bank: `min(axes, counts.len())`
    /// axes, missing or non-finite ă is 0, `periods = 0` is 1, a gap beyond
    /// `MAX_GAP_PERIODS` re-initialises.
    fn step(&mut self, counts: &[i32], expected_accel: &[f32], periods: u32) {
        step_observer(self, counts, expected_accel, periods, Self::run);
    }

    fn write(&self, out: &mut [AxisEstimate]) {
        self.core.write(self.dispatch, out);
    }

    fn set_dispatch(&mut self, dispatch: Dispatch) {
        self.dispatch = dispatch;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_speed_is_tracked_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        let mut sut = SslkfF64Bank::from_params(&SslkfParams::default(), &axis, 1).unwrap();
        let w = 100.0;
        let cpr = f64::from(axis.counts_per_rev);
        let count = |k: u64| (w * k as f64 * axis.period_s * cpr / TAU).floor() as i32;
        sut.reset_axis(0, 0);
        let mut sum = 0.0;
        let n = 20_000;
        for k in 1..=n {
            sut.step(&[count(k)], &[0.0], 1);
            if k > n / 2 {
                let mut out = [AxisEstimate::default()];
                sut.write(&mut out);
                sum += f64::from(out[0].velocity) - w;
            }
        }
        let mean = sum / (n / 2) as f64;
        assert!(mean.abs() < 0.05, "mean speed error {mean}");
    }

    #[test]
    fn one_step_matches_hand_computation_works() {
        // From rest at 0, one count at T: x̃ = 0, e = 2π/cpr, x̂ = g·e.
        let axis = AxisConfig::PAPER_DRIVE;
        let mut sut = SslkfF64Bank::from_params(&SslkfParams::default(), &axis, 1).unwrap();
        sut.reset_axis(0, 0);
        sut.step(&[1], &[0.0], 1);
        let mut out = [AxisEstimate::default()];
        sut.write(&mut out);
        let e = TAU / 8192.0;
        let g = sut.gain();
        assert!((out[0].position - g[0] * e).abs() < 1e-15);
        assert!((f64::from(out[0].velocity) - g[1] * e).abs() < 1e-4);
        assert!((f64::from(out[0].acceleration) - g[2] * e).abs() < 1e-2);
    }
}
