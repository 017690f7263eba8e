//! The SSLKF in f64 (Bellini eq. 4 with ă through b): the reference that
//! measures the fixed-point filter's error.
//!
//! State per axis, structure-of-arrays: θ̂ (rad, unwrapped), ω̂ (rad/s),
//! ε̂ (rad/s²). The measurement is the unwrapped count · 2π/cpr.

use super::{AxisConfig, AxisEstimate, BatchEstimator, CountUnwrapper};
use crate::design::{DesignError, SslkfDesign};
use crate::filter::sslkf::MAX_GAP_PERIODS;
use crate::params::SslkfParams;
use core::f64::consts::TAU;

/// The f64 SSLKF for a bank of identical axes.
#[derive(Debug, Clone)]
pub struct SslkfF64Bank {
    design: SslkfDesign,
    /// The gain in use (rad, rad/s, rad/s² per rad of prediction error).
    g: [f64; 3],
    period_s: f64,
    rad_per_count: f64,
    counts: CountUnwrapper,
    theta: Vec<f64>,
    omega: Vec<f64>,
    eps: Vec<f64>,
    accel: Vec<f64>,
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
            design: *design,
            g,
            period_s: design.axis.period_s,
            rad_per_count: TAU / f64::from(design.axis.counts_per_rev.max(1)),
            counts: CountUnwrapper::new(axes),
            theta: vec![0.0; axes],
            omega: vec![0.0; axes],
            eps: vec![0.0; axes],
            accel: vec![0.0; axes],
        }
    }

    /// The design in use.
    pub fn design(&self) -> &SslkfDesign {
        &self.design
    }

    /// The gain in use.
    pub fn gain(&self) -> [f64; 3] {
        self.g
    }
}

impl BatchEstimator for SslkfF64Bank {
    fn axes(&self) -> usize {
        self.theta.len()
    }

    fn reset_axis(&mut self, axis: usize, count: i32) {
        if axis >= self.axes() {
            return;
        }
        self.counts.reset(axis, count);
        self.theta[axis] = f64::from(count) * self.rad_per_count;
        self.omega[axis] = 0.0;
        self.eps[axis] = 0.0;
        self.accel[axis] = 0.0;
    }

    /// Same conventions as the fixed-point bank: `min(axes, counts.len())`
    /// axes, missing or non-finite ă is 0, `periods = 0` is 1, a gap beyond
    /// `MAX_GAP_PERIODS` re-initialises.
    fn step(&mut self, counts: &[i32], expected_accel: &[f32], periods: u32) {
        let n = self.axes().min(counts.len());
        let gap = periods.max(1) - 1;
        if gap > MAX_GAP_PERIODS {
            for (i, &c) in counts[..n].iter().enumerate() {
                self.reset_axis(i, c);
            }
            return;
        }
        let t = self.period_s;
        let half_t2 = t * t / 2.0;
        let [g1, g2, g3] = self.g;
        for (i, &count) in counts[..n].iter().enumerate() {
            let a_in = expected_accel.get(i).map_or(0.0, |&a| f64::from(a));
            let a_in = if a_in.is_finite() { a_in } else { 0.0 };
            self.accel[i] = a_in;
            self.counts.update(i, count);
            let theta_meas = self.counts.total(i) as f64 * self.rad_per_count;
            let (mut th, mut w, e) = (self.theta[i], self.omega[i], self.eps[i]);
            let a = e + a_in;
            for _ in 0..gap {
                th += t * w + half_t2 * a;
                w += t * a;
            }
            // Eq. 4: prediction, then correction.
            let th_p = th + t * w + half_t2 * a;
            let w_p = w + t * a;
            let err = theta_meas - th_p;
            self.theta[i] = th_p + g1 * err;
            self.omega[i] = w_p + g2 * err;
            self.eps[i] = e + g3 * err;
        }
    }

    fn write(&self, out: &mut [AxisEstimate]) {
        for (i, o) in out.iter_mut().enumerate().take(self.axes()) {
            *o = AxisEstimate {
                position: self.theta[i],
                velocity: self.omega[i] as f32,
                acceleration: (self.eps[i] + self.accel[i]) as f32,
                status: 0,
                reserved: 0,
            };
        }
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
