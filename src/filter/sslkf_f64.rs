//! The SSLKF in f64 (Bellini eq. 4 with ă through b): the reference that
//! measures the fixed-point filter's error.
//!
//! State per axis, structure-of-arrays: θ̂ (rad, unwrapped), ω̂ (rad/s),
//! ε̂ (rad/s²). The measurement is the unwrapped count · 2π/cpr.
//!
//! It is written as a user would write eq. 4 in f64, one axis at a time; the
//! batch is one pass over the arrays, compiled per SIMD level and dispatched
//! at run time ([`super::simd`]), like every bank, so the comparison with the
//! fixed-point filter is of arithmetic, not of loop structure.

use super::bank::{Bank, Batch, Kernel, Output, SslkfFamily, dispatched};
use super::gap::GapGain;
use super::lanes::lanes;
use super::simd::{Dispatch, i64_to_f64};
use super::{AxisEstimate, AxisState, AxisUnits, finite, or_status, unwrap_step};
use crate::design::SslkfDesign;
use core::f64::consts::TAU;

/// The coefficients of an f64 SSLKF bank: a design and the gains it runs
/// (the design's own, or another set to compare with).
#[derive(Debug, Clone)]
pub struct SslkfF64 {
    /// The design (its axis, poles and scaling).
    pub(crate) design: SslkfDesign,
    /// The gain of one period (rad, rad/s, rad/s² per rad of prediction error).
    pub(crate) g: [f64; 3],
    /// The gain of the measurement after lost frames.
    pub(crate) gap: GapGain,
    /// The axis's units (rad per count as TAU / counts per rev, at least one count).
    pub(crate) units: AxisUnits,
}

/// The SSLKF in f64 for a bank of identical axes.
pub type SslkfF64Bank = Bank<SslkfF64>;

lanes! {
    /// The per-axis state of both f64 SSLKF banks (`sslkf-f64`,
    /// `sslkf-f64:edges`), structure of arrays: the count totals, θ̂ (rad,
    /// unwrapped), ω̂, ε̂ and the ă of the last step.
    pub struct F64State {
        /// Unwrapped counts, their low 32 bits the last raw count ([`unwrap_step`]).
        total: i64 = 0,
        theta: f64 = 0.0,
        omega: f64 = 0.0,
        eps: f64 = 0.0,
        accel: f64 = 0.0,
    }
}

impl SslkfF64 {
    /// The coefficients of `design` with the gains `g`.
    pub fn new(design: &SslkfDesign, g: [f64; 3]) -> Self {
        let rad_per_count = TAU / f64::from(design.axis.counts_per_rev.max(1));
        Self {
            design: *design,
            g,
            gap: GapGain::new(g, design.axis.period_s, rad_per_count),
            units: AxisUnits {
                rad_per_count,
                period_s: design.axis.period_s,
            },
        }
    }
}

/// Eq. 13 in f64, written once (every f64 SSLKF kind, one period or a
/// gap's closed form): (θ̃, ω̃) over `dt` = p·T from θ̂, ω̂ and a = ε̂ + ă.
#[inline(always)]
pub(crate) fn predict(theta: f64, omega: f64, a: f64, dt: f64) -> (f64, f64) {
    (theta + dt * omega + 0.5 * dt * dt * a, omega + dt * a)
}

/// Eq. 19 in f64, written once: (θ̂, ω̂, ε̂) from the prediction (θ̃, ω̃), ε̂,
/// the gain `g` and the prediction error `err`.
#[inline(always)]
pub(crate) fn correct(
    (theta_pred, omega_pred): (f64, f64),
    eps: f64,
    [g1, g2, g3]: [f64; 3],
    err: f64,
) -> (f64, f64, f64) {
    (theta_pred + g1 * err, omega_pred + g2 * err, eps + g3 * err)
}

/// The constants of one step.
#[derive(Debug, Clone, Copy)]
struct Step {
    t: f64,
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
        total: &mut [i64],
        theta: &mut [f64],
        omega: &mut [f64],
        eps: &mut [f64],
        accel: &mut [f64],
    ) {
        let n = counts.len();
        let expected_accel = &expected_accel[..n];
        let (total, theta) = (&mut total[..n], &mut theta[..n]);
        let (omega, eps, accel) = (&mut omega[..n], &mut eps[..n], &mut accel[..n]);
        let (t, g) = (s.t, s.g);
        for i in 0..n {
            let a_in = f64::from(expected_accel[i]);
            let a_in = if a_in.is_finite() { a_in } else { 0.0 };
            accel[i] = a_in;
            unwrap_step(&mut total[i], counts[i]);
            let theta_meas = i64_to_f64(total[i]) * s.rad_per_count;
            let (th, w, e) = (theta[i], omega[i], eps[i]);
            let a = e + a_in;
            // Eq. 4: prediction, then correction.
            let (th_p, w_p) = predict(th, w, a, t);
            (theta[i], omega[i], eps[i]) = correct((th_p, w_p), e, g, theta_meas - th_p);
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

/// Reset, state, seed and write of both f64 banks; the step of `sslkf-f64`.
impl Kernel for SslkfF64 {
    type State = F64State;
    const ACCEL: bool = true;

    fn new_state(&self, axes: usize) -> F64State {
        F64State::new(axes)
    }

    fn state(&self, q: &F64State, axis: usize) -> AxisState {
        let total = q.total[axis];
        AxisState {
            total,
            offset: q.theta[axis] - i64_to_f64(total) * self.units.rad_per_count,
            velocity: q.omega[axis],
            acceleration: q.eps[axis] + q.accel[axis],
            expected_accel: q.accel[axis],
        }
    }

    /// θ̂ = total·q + offset, ω̂, ε̂ = the acceleration less the ă in it, ă 0
    /// (at rest at a count: a reset).
    fn seed(&self, q: &mut F64State, axis: usize, state: &AxisState) {
        q.total[axis] = state.total;
        let base = i64_to_f64(state.total) * self.units.rad_per_count;
        q.theta[axis] = base + finite(state.offset);
        q.omega[axis] = finite(state.velocity);
        q.eps[axis] = finite(state.acceleration - state.expected_accel);
        q.accel[axis] = 0.0;
    }

    /// Eq. 4 over the frame's axes; a non-finite ă is 0.
    fn run(&self, q: &mut F64State, dispatch: Dispatch, f: Batch<'_>) {
        let gap = f.periods - 1;
        let dt = self.units.period_s * f64::from(f.periods);
        let s = Step {
            t: dt,
            g: if gap == 0 {
                self.g
            } else {
                self.gap.gain(f.periods)
            },
            rad_per_count: self.units.rad_per_count,
        };
        let r = f.start..f.start + f.counts.len();
        let total = &mut q.total[r.clone()];
        let (th, w) = (&mut q.theta[r.clone()], &mut q.omega[r.clone()]);
        let (e, a) = (&mut q.eps[r.clone()], &mut q.accel[r]);
        let d = if gap == 0 {
            dispatch
        } else {
            Dispatch::Baseline
        };
        let (c, x) = (f.counts, f.expected_accel);
        eq4(d, s, c, x, total, th, w, e, a);
    }

    /// The estimates (status 0, then the frame's OR-ed in).
    fn write(&self, q: &F64State, dispatch: Dispatch, out: Output<'_>) {
        let (th, w, e, a) = (&q.theta, &q.omega, &q.eps, &q.accel);
        write_estimates(dispatch, out.estimates, th, w, e, a);
        if let Some(st) = out.status {
            or_status(out.estimates, st);
        }
    }

    /// The lanes are counts and SI units: the same for the same axis scale.
    fn same_format(&self, old: &Self) -> bool {
        self.units == old.units
    }
}

/// The design's f64 gains (not quantised).
impl SslkfFamily for SslkfF64 {
    fn from_design(design: &SslkfDesign) -> Self {
        Self::new(design, design.gains.g)
    }

    fn design(&self) -> &SslkfDesign {
        &self.design
    }
}

impl Bank<SslkfF64> {
    /// `axes` filters of `design` running the gains `g` (e.g. the
    /// fixed-point bank's quantised gains, to isolate its arithmetic error).
    pub fn with_gains(design: &SslkfDesign, g: [f64; 3], axes: usize) -> Self {
        Self::of(SslkfF64::new(design, g), axes)
    }

    /// The gains in use.
    pub fn gain(&self) -> [f64; 3] {
        self.coefficients().g
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::BatchEstimator;
    use crate::params::{AxisConfig, SslkfParams};

    #[test]
    fn predict_is_eq13_repeated_works() {
        let (t, a) = (1e-3, 7.0);
        let (mut th, mut w) = (0.5, 3.0);
        for _ in 0..10 {
            th += t * w + 0.5 * t * t * a;
            w += t * a;
        }
        let (th2, w2) = predict(0.5, 3.0, a, 10.0 * t);
        assert!((th - th2).abs() < 1e-12 && (w - w2).abs() < 1e-12);
    }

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
            sut.step(&[count(k)], &[0.0], &[], 1);
            if k > n / 2 {
                let mut out = [AxisEstimate::default()];
                sut.write(&mut out, &[]);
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
        sut.step(&[1], &[0.0], &[], 1);
        let mut out = [AxisEstimate::default()];
        sut.write(&mut out, &[]);
        let e = TAU / 8192.0;
        let g = sut.gain();
        assert!((out[0].position - g[0] * e).abs() < 1e-15);
        assert!((f64::from(out[0].velocity) - g[1] * e).abs() < 1e-4);
        assert!((f64::from(out[0].acceleration) - g[2] * e).abs() < 1e-2);
    }
}
