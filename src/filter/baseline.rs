//! The baselines the papers compare against: M-method count difference, a
//! first-order IIR low-pass of it, and the second-order tracking PLL of
//! common drive firmware.
//!
//! All three are f64, structure-of-arrays over axes, allocation-free after
//! construction, and take raw counts as wrapping `i32` (the difference of two
//! consecutive counts is taken wrapping, so a counter that wraps at ±2^31 is
//! followed exactly). Each `step` and `write` is one pass over the arrays,
//! compiled per SIMD level and dispatched at run time ([`super::simd`]).

use super::simd::{Dispatch, multiversioned};
use super::{AxisConfig, AxisEstimate, BatchEstimator, CountUnwrapper, finite_or_zero};

/// The M-method (Wang & Wan eq. 1, Bellini eq. 1): speed = Δcount·2π/(cpr·T·periods);
/// acceleration by difference of that speed, Δω/(T·periods).
///
/// ```
/// use encoder_estimator::filter::{AxisConfig, BatchEstimator, AxisEstimate, baseline::MMethodBank};
/// let axis = AxisConfig { counts_per_rev: 10_000, period_s: 100e-6, ..AxisConfig::PAPER_DRIVE };
/// let mut sut = MMethodBank::new(&axis, 1);
/// sut.reset_axis(0, 0);
/// sut.step(&[2], &[0.0], 1);
/// let mut out = [AxisEstimate::default()];
/// sut.write(&mut out);
/// // 2 counts in 100 µs on 10 000 counts/rev = 120 r/min = 4π rad/s.
/// assert!((out[0].velocity - 4.0 * core::f32::consts::PI).abs() < 1e-4);
/// ```
///
/// It is the IIR bank below without filtering (τ = 0, gain 1): y = x, α = Δx/Δt.
#[derive(Debug, Clone)]
pub struct MMethodBank(IirBank);

impl MMethodBank {
    /// A bank of `axes` M-method estimators for `axis`.
    pub fn new(axis: &AxisConfig, axes: usize) -> Self {
        Self(IirBank::new(0.0, axis, axes))
    }
}

impl BatchEstimator for MMethodBank {
    fn axes(&self) -> usize {
        self.0.axes()
    }

    fn reset_axis(&mut self, axis: usize, count: i32) {
        self.0.reset_axis(axis, count);
    }

    fn seed_axis(&mut self, axis: usize, count: i32, from: &AxisEstimate) {
        self.0.seed_axis(axis, count, from);
    }

    fn step(&mut self, counts: &[i32], expected_accel: &[f32], periods: u32) {
        self.0.step(counts, expected_accel, periods);
    }

    fn write(&self, out: &mut [AxisEstimate]) {
        self.0.write(out);
    }

    fn set_dispatch(&mut self, dispatch: Dispatch) {
        self.0.set_dispatch(dispatch);
    }
}

/// First-order low-pass of the M-method speed: 1/(1 + τs) discretised with a
/// zero-order hold, y += (1 − e^{−T/τ})(x − y), τ = `tau_periods`·T
/// (Bellini's Fig. 2 uses τ = 2T and 5T). Acceleration by difference of the
/// filtered speed.
///
/// The step response after k periods is exactly 1 − e^{−kT/τ}.
#[derive(Debug, Clone)]
pub struct IirBank {
    rad_per_count: f64,
    period_s: f64,
    tau_periods: f64,
    /// 1 − e^{−T/τ}, the gain for one period.
    gain: f64,
    counts: CountUnwrapper,
    /// Filtered speed, rad/s.
    omega: Vec<f64>,
    /// Acceleration, rad/s².
    alpha: Vec<f64>,
    dispatch: Dispatch,
}

impl IirBank {
    /// A bank of `axes` low-pass filters with time constant `tau_periods` periods
    /// (> 0; a non-positive or non-finite value is taken as 0, i.e. no filtering).
    pub fn new(tau_periods: f64, axis: &AxisConfig, axes: usize) -> Self {
        let tau_periods = if tau_periods.is_finite() && tau_periods > 0.0 {
            tau_periods
        } else {
            0.0
        };
        Self {
            rad_per_count: axis.rad_per_count(),
            period_s: axis.period_s,
            tau_periods,
            gain: iir_gain(1.0, tau_periods),
            counts: CountUnwrapper::new(axes),
            omega: vec![0.0; axes],
            alpha: vec![0.0; axes],
            dispatch: Dispatch::from_env(),
        }
    }
}

/// One IIR (or M-method, `unit_gain`) period for `counts.len()` axes.
///
/// `unit_gain`: y = x exactly (τ = 0), else y = ω + gain·(x − ω); the
/// expressions are today's, per axis, so every variant gives the same bits.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn iir_step(
    rad_per_count: f64,
    dt: f64,
    gain: f64,
    unit_gain: bool,
    counts: &[i32],
    last: &mut [i32],
    total: &mut [i64],
    omega: &mut [f64],
    alpha: &mut [f64],
) {
    let n = counts.len();
    let (last, total, omega, alpha) = (
        &mut last[..n],
        &mut total[..n],
        &mut omega[..n],
        &mut alpha[..n],
    );
    for i in 0..n {
        let c = counts[i];
        let delta = c.wrapping_sub(last[i]);
        last[i] = c;
        total[i] = total[i].wrapping_add(i64::from(delta));
        let x = f64::from(delta) * rad_per_count / dt;
        let w = omega[i];
        // Gain 1 (τ = 0, the M-method) is exactly x, not x ± rounding.
        let y = if unit_gain { x } else { w + gain * (x - w) };
        alpha[i] = (y - w) / dt;
        omega[i] = y;
    }
}

multiversioned! {
    #[allow(clippy::too_many_arguments)]
    fn iir_step_widest(
        rad_per_count: f64,
        dt: f64,
        gain: f64,
        unit_gain: bool,
        counts: &[i32],
        last: &mut [i32],
        total: &mut [i64],
        omega: &mut [f64],
        alpha: &mut [f64],
    ) {
        iir_step(rad_per_count, dt, gain, unit_gain, counts, last, total, omega, alpha)
    }
}

/// position = total·rad/count − `offset`, velocity ω, acceleration α, for `out.len()` axes.
/// `offset` is None for no offset (the IIR), the PLL's error otherwise.
#[inline(always)]
fn write_f64(
    rad_per_count: f64,
    out: &mut [AxisEstimate],
    total: &[i64],
    offset: Option<&[f64]>,
    omega: &[f64],
    alpha: &[f64],
) {
    // One plain loop: measured faster here than computing in blocks and
    // storing after (the f64 arithmetic is light; the 24-byte stores dominate).
    let n = out.len();
    let (total, omega, alpha) = (&total[..n], &omega[..n], &alpha[..n]);
    match offset {
        None => {
            for i in 0..n {
                out[i] = estimate(total[i] as f64 * rad_per_count, omega[i], alpha[i]);
            }
        }
        Some(err) => {
            let err = &err[..n];
            for i in 0..n {
                out[i] = estimate(total[i] as f64 * rad_per_count - err[i], omega[i], alpha[i]);
            }
        }
    }
}

multiversioned! {
    fn write_f64_widest(
        rad_per_count: f64,
        out: &mut [AxisEstimate],
        total: &[i64],
        offset: Option<&[f64]>,
        omega: &[f64],
        alpha: &[f64],
    ) {
        write_f64(rad_per_count, out, total, offset, omega, alpha)
    }
}

/// [`write_f64`] in the variant `dispatch` names.
fn write_dispatched(
    dispatch: Dispatch,
    rad_per_count: f64,
    out: &mut [AxisEstimate],
    total: &[i64],
    offset: Option<&[f64]>,
    omega: &[f64],
    alpha: &[f64],
) {
    let n = out.len().min(omega.len());
    let out = &mut out[..n];
    match dispatch {
        Dispatch::Widest => write_f64_widest(rad_per_count, out, total, offset, omega, alpha),
        Dispatch::Baseline => write_f64(rad_per_count, out, total, offset, omega, alpha),
    }
}

/// 1 − e^{−n/τ} for n periods and τ in periods (1 when τ = 0).
fn iir_gain(periods: f64, tau_periods: f64) -> f64 {
    if tau_periods > 0.0 {
        -(-periods / tau_periods).exp_m1()
    } else {
        1.0
    }
}

impl BatchEstimator for IirBank {
    fn axes(&self) -> usize {
        self.omega.len()
    }

    fn reset_axis(&mut self, axis: usize, count: i32) {
        self.counts.reset(axis, count);
        self.omega[axis] = 0.0;
        self.alpha[axis] = 0.0;
    }

    /// Bumpless start: the low-passed speed and the acceleration from `from`.
    fn seed_axis(&mut self, axis: usize, count: i32, from: &AxisEstimate) {
        self.reset_axis(axis, count);
        if axis < self.omega.len() {
            self.omega[axis] = finite_or_zero(from.velocity);
            self.alpha[axis] = finite_or_zero(from.acceleration);
        }
    }

    fn step(&mut self, counts: &[i32], _expected_accel: &[f32], periods: u32) {
        let n = periods.max(1);
        let dt = self.period_s * f64::from(n);
        let gain = if n == 1 {
            self.gain
        } else {
            iir_gain(f64::from(n), self.tau_periods)
        };
        let counts = &counts[..counts.len().min(self.omega.len())];
        let (last, total) = self.counts.lanes_mut();
        let (rpc, unit) = (self.rad_per_count, gain == 1.0);
        let (omega, alpha) = (&mut self.omega[..], &mut self.alpha[..]);
        match self.dispatch {
            Dispatch::Widest => {
                iir_step_widest(rpc, dt, gain, unit, counts, last, total, omega, alpha)
            }
            Dispatch::Baseline => iir_step(rpc, dt, gain, unit, counts, last, total, omega, alpha),
        }
    }

    fn write(&self, out: &mut [AxisEstimate]) {
        let total = self.counts.totals();
        write_dispatched(
            self.dispatch,
            self.rad_per_count,
            out,
            total,
            None,
            &self.omega,
            &self.alpha,
        );
    }

    fn set_dispatch(&mut self, dispatch: Dispatch) {
        self.dispatch = dispatch;
    }
}

/// The second-order tracking PLL of common drive firmware (a type-II
/// position loop): e = θ_meas − θ̂, ω̂ += ki·T·e, θ̂ += T·(ω̂ + kp·e), with
/// kp = 2·bw and ki = bw² (both closed-loop poles near −bw, critically damped
/// in continuous time).
///
/// Outputs: velocity ω̂ (the integrator state), acceleration ki·e (the
/// integrator's input, i.e. dω̂/dt), position θ̂ as compared with this
/// sample's count (before the prediction to the next). θ̂ is kept relative to the
/// latest count, so the error is computed from wrapping count differences
/// and loses no precision however far the axis turns.
#[derive(Debug, Clone)]
pub struct PllBank {
    rad_per_count: f64,
    period_s: f64,
    kp: f64,
    ki: f64,
    counts: CountUnwrapper,
    /// θ̂ − θ_meas(latest count), rad.
    theta_rel: Vec<f64>,
    /// ω̂, rad/s.
    omega: Vec<f64>,
    /// ki·e, rad/s².
    alpha: Vec<f64>,
    /// The latest position error e, rad.
    err: Vec<f64>,
    dispatch: Dispatch,
}

impl PllBank {
    /// A bank of `axes` PLLs of bandwidth `bw` rad/s (kp = 2·bw, ki = bw²).
    pub fn new(bw: f64, axis: &AxisConfig, axes: usize) -> Self {
        let bw = if bw.is_finite() && bw > 0.0 { bw } else { 0.0 };
        Self {
            rad_per_count: axis.rad_per_count(),
            period_s: axis.period_s,
            kp: 2.0 * bw,
            ki: bw * bw,
            counts: CountUnwrapper::new(axes),
            theta_rel: vec![0.0; axes],
            omega: vec![0.0; axes],
            alpha: vec![0.0; axes],
            err: vec![0.0; axes],
            dispatch: Dispatch::from_env(),
        }
    }
}

/// The PLL's constants for one step.
#[derive(Debug, Clone, Copy)]
struct PllStep {
    rad_per_count: f64,
    t: f64,
    coast: f64,
    kp: f64,
    ki: f64,
}

/// One PLL update for `counts.len()` axes (today's expressions, per axis).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn pll_step(
    p: PllStep,
    counts: &[i32],
    last: &mut [i32],
    total: &mut [i64],
    theta_rel: &mut [f64],
    omega: &mut [f64],
    alpha: &mut [f64],
    err: &mut [f64],
) {
    let n = counts.len();
    let (last, total, theta_rel) = (&mut last[..n], &mut total[..n], &mut theta_rel[..n]);
    let (omega, alpha, err) = (&mut omega[..n], &mut alpha[..n], &mut err[..n]);
    for i in 0..n {
        let c = counts[i];
        let delta = c.wrapping_sub(last[i]);
        last[i] = c;
        total[i] = total[i].wrapping_add(i64::from(delta));
        let th = theta_rel[i] + p.coast * omega[i] - f64::from(delta) * p.rad_per_count;
        let e = -th;
        let w = omega[i] + p.ki * p.t * e;
        theta_rel[i] = th + p.t * (w + p.kp * e);
        omega[i] = w;
        alpha[i] = p.ki * e;
        err[i] = e;
    }
}

multiversioned! {
    #[allow(clippy::too_many_arguments)]
    fn pll_step_widest(
        p: PllStep,
        counts: &[i32],
        last: &mut [i32],
        total: &mut [i64],
        theta_rel: &mut [f64],
        omega: &mut [f64],
        alpha: &mut [f64],
        err: &mut [f64],
    ) {
        pll_step(p, counts, last, total, theta_rel, omega, alpha, err)
    }
}

impl BatchEstimator for PllBank {
    fn axes(&self) -> usize {
        self.omega.len()
    }

    fn reset_axis(&mut self, axis: usize, count: i32) {
        self.counts.reset(axis, count);
        self.theta_rel[axis] = 0.0;
        self.omega[axis] = 0.0;
        self.alpha[axis] = 0.0;
        self.err[axis] = 0.0;
    }

    /// Bumpless start: the loop's speed (its integrator) and acceleration from `from`.
    fn seed_axis(&mut self, axis: usize, count: i32, from: &AxisEstimate) {
        self.reset_axis(axis, count);
        if axis < self.omega.len() {
            self.omega[axis] = finite_or_zero(from.velocity);
            self.alpha[axis] = finite_or_zero(from.acceleration);
        }
    }

    fn step(&mut self, counts: &[i32], _expected_accel: &[f32], periods: u32) {
        let t = self.period_s;
        // Predict through lost periods at the held speed, then one update.
        let coast = t * f64::from(periods.max(1) - 1);
        let p = PllStep {
            rad_per_count: self.rad_per_count,
            t,
            coast,
            kp: self.kp,
            ki: self.ki,
        };
        let counts = &counts[..counts.len().min(self.omega.len())];
        let (last, total) = self.counts.lanes_mut();
        let (th, w) = (&mut self.theta_rel[..], &mut self.omega[..]);
        let (a, e) = (&mut self.alpha[..], &mut self.err[..]);
        match self.dispatch {
            Dispatch::Widest => pll_step_widest(p, counts, last, total, th, w, a, e),
            Dispatch::Baseline => pll_step(p, counts, last, total, th, w, a, e),
        }
    }

    fn write(&self, out: &mut [AxisEstimate]) {
        let total = self.counts.totals();
        let err = Some(&self.err[..]);
        write_dispatched(
            self.dispatch,
            self.rad_per_count,
            out,
            total,
            err,
            &self.omega,
            &self.alpha,
        );
    }

    fn set_dispatch(&mut self, dispatch: Dispatch) {
        self.dispatch = dispatch;
    }
}

/// An estimate with no status bits.
#[inline(always)]
pub(crate) fn estimate(position: f64, omega: f64, alpha: f64) -> AxisEstimate {
    AxisEstimate {
        position,
        velocity: omega as f32,
        acceleration: alpha as f32,
        status: 0,
        reserved: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f64::consts::TAU;

    const W_AND_W: AxisConfig = AxisConfig {
        counts_per_rev: 10_000,
        period_s: 100e-6,
        omega_max: 3000.0 * TAU / 60.0,
        accel_max: 50_000.0,
    };

    fn run(sut: &mut dyn BatchEstimator, counts: &[i32]) -> Vec<AxisEstimate> {
        sut.reset_axis(0, counts[0]);
        counts[1..]
            .iter()
            .map(|&c| {
                sut.step(&[c], &[0.0], 1);
                let mut out = [AxisEstimate::default()];
                sut.write(&mut out);
                out[0]
            })
            .collect()
    }

    #[test]
    fn m_method_on_table1_counts_works() {
        // Wang & Wan Table 1: P_k, m_k and n'_k in r/min.
        let counts = [0, 1, 3, 4, 6, 8, 9, 11, 12, 14, 16];
        let rpm = [
            60.0, 120.0, 60.0, 120.0, 120.0, 60.0, 120.0, 60.0, 120.0, 120.0,
        ];
        let mut sut = MMethodBank::new(&W_AND_W, 1);
        let out = run(&mut sut, &counts);
        for (k, (o, n)) in out.iter().zip(rpm).enumerate() {
            let want = n * TAU / 60.0;
            assert!((f64::from(o.velocity) - want).abs() < 1e-4, "k={k}");
        }
        // Acceleration by difference: (4π − 2π)/T at k = 2.
        assert!((f64::from(out[1].acceleration) - TAU / 100e-6).abs() < 1.0);
        assert!((out[9].position - 16.0 * TAU / 10_000.0).abs() < 1e-12);
    }

    #[test]
    fn m_method_over_lost_periods_and_wrap_works() {
        let mut sut = MMethodBank::new(&W_AND_W, 1);
        sut.reset_axis(0, i32::MAX - 3);
        sut.step(&[i32::MIN + 4], &[0.0], 4); // 8 counts in 4 periods
        let mut out = [AxisEstimate::default()];
        sut.write(&mut out);
        let want = 2.0 * TAU / (10_000.0 * 100e-6);
        assert!((f64::from(out[0].velocity) - want).abs() < 1e-3);
    }

    #[test]
    fn iir_step_response_is_one_minus_exp() {
        // A constant 5 counts per period from k = 1: the M-method speed is a step.
        let tau = 2.0;
        let mut sut = IirBank::new(tau, &W_AND_W, 1);
        let counts: Vec<i32> = (0..=20).map(|k| 5 * k).collect();
        let out = run(&mut sut, &counts);
        let x = 5.0 * TAU / (10_000.0 * 100e-6);
        for (i, o) in out.iter().enumerate() {
            let k = (i + 1) as f64;
            let want = x * (1.0 - (-k / tau).exp());
            assert!(
                (f64::from(o.velocity) - want).abs() < 1e-4 * x,
                "k={k}: {} vs {want}",
                o.velocity
            );
        }
        // Acceleration of the first step: x·(1 − e^{−1/2})/T.
        let a1 = x * (1.0 - (-0.5f64).exp()) / 100e-6;
        assert!((f64::from(out[0].acceleration) - a1).abs() < 1e-3 * a1);
    }

    #[test]
    fn pll_tracks_constant_speed() {
        // 3 counts per period = 3·2π/(10000·1e-4) = 18.85 rad/s.
        let mut sut = PllBank::new(500.0, &W_AND_W, 1);
        let counts: Vec<i32> = (0..=4000).map(|k| 3 * k).collect();
        let out = run(&mut sut, &counts);
        let want = 3.0 * TAU / (10_000.0 * 100e-6);
        let last = out.last().unwrap();
        assert!((f64::from(last.velocity) - want).abs() < 1e-3 * want);
        assert!(f64::from(last.acceleration).abs() < 1.0);
        assert!((last.position - 12_000.0 * TAU / 10_000.0).abs() < 1e-3);
    }

    #[test]
    fn pll_first_step_matches_hand_computation() {
        // From rest, one count: e = 2π/10000, ω̂ = ki·T·e, accel = ki·e.
        let bw = 1000.0;
        let mut sut = PllBank::new(bw, &W_AND_W, 1);
        let out = run(&mut sut, &[7, 8]);
        let e = TAU / 10_000.0;
        assert!((f64::from(out[0].velocity) - bw * bw * 100e-6 * e).abs() < 1e-6);
        assert!((f64::from(out[0].acceleration) - bw * bw * e).abs() < 1e-2);
    }

    #[test]
    fn baselines_never_panic_on_wild_counts() {
        let counts = [0, i32::MAX, i32::MIN, 0, -1, i32::MAX, 12345];
        let mut banks: [Box<dyn BatchEstimator>; 3] = [
            Box::new(MMethodBank::new(&W_AND_W, 1)),
            Box::new(IirBank::new(5.0, &W_AND_W, 1)),
            Box::new(PllBank::new(1000.0, &W_AND_W, 1)),
        ];
        for b in &mut banks {
            let out = run(b.as_mut(), &counts);
            assert!(out.iter().all(|o| o.position.is_finite()));
        }
    }
}
