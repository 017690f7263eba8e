//! The baselines the papers compare against: M-method count difference, a
//! first-order IIR low-pass of it, and the second-order tracking PLL of
//! common drive firmware.
//!
//! All three are f64, structure-of-arrays over axes, allocation-free after
//! construction, and take raw counts as wrapping `i32` (the difference of two
//! consecutive counts is taken wrapping, so a counter that wraps at ±2^31 is
//! followed exactly). Each is a [`Kernel`] of the generic [`Bank`] (which
//! keeps the step protocol): its coefficients (`MMethod`, `Iir`, `Pll`) apart
//! from its state (`IirState`, `PllState`). Each step and write is one pass
//! over the arrays, compiled per SIMD level and dispatched at run time
//! ([`super::simd`]).

use super::bank::{Bank, Batch, Kernel, Output, dispatched};
use super::gap::GapGain;
use super::lanes::lanes;
use super::simd::{Dispatch, i64_to_f64, record};
use super::{AxisConfig, AxisEstimate, AxisState, AxisUnits, finite, positive_or, unwrap_step};

/// The M-method (Wang & Wan eq. 1, Bellini eq. 1): speed = Δcount·2π/(cpr·T·periods);
/// acceleration by difference of that speed, Δω/(T·periods).
///
/// ```
/// use encoder_estimator::filter::{AxisConfig, BatchEstimator, AxisEstimate, baseline::MMethodBank};
/// let axis = AxisConfig { counts_per_rev: 10_000, period_s: 100e-6, ..AxisConfig::PAPER_DRIVE };
/// let mut sut = MMethodBank::new(&axis, 1);
/// sut.reset_axis(0, 0);
/// sut.step(&[2], &[0.0], &[], 1);
/// let mut out = [AxisEstimate::default()];
/// sut.write(&mut out, &[]);
/// // 2 counts in 100 µs on 10 000 counts/rev = 120 r/min = 4π rad/s.
/// assert!((out[0].velocity - 4.0 * core::f32::consts::PI).abs() < 1e-4);
/// ```
///
/// It is the IIR kernel below without filtering (τ = 0, gain 1): y = x,
/// α = Δx/Δt. Its coefficients are the [`Iir`]'s, its state an [`IirState`].
#[derive(Debug, Clone)]
pub struct MMethod(Iir);

/// A bank of M-method estimators.
pub type MMethodBank = Bank<MMethod>;

impl MMethod {
    /// The coefficients for `axis`: the [`Iir`] with τ = 0.
    pub fn new(axis: &AxisConfig) -> Self {
        Self(Iir::new(0.0, axis))
    }
}

/// The [`Iir`] kernel's, with τ = 0.
impl Kernel for MMethod {
    type State = IirState;
    const ACCEL: bool = false;
    /// Any gap is stepped through.
    const MAX_GAP: u32 = u32::MAX;

    fn new_state(&self, axes: usize) -> IirState {
        IirState::new(axes)
    }

    fn state(&self, q: &IirState, axis: usize) -> AxisState {
        self.0.state(q, axis)
    }

    fn seed(&self, q: &mut IirState, axis: usize, state: &AxisState) {
        self.0.seed(q, axis, state);
    }

    fn run(&self, q: &mut IirState, dispatch: Dispatch, f: Batch<'_>) {
        self.0.run(q, dispatch, f);
    }

    fn write(&self, q: &IirState, dispatch: Dispatch, out: Output<'_>) {
        self.0.write(q, dispatch, out);
    }

    fn same_format(&self, old: &Self) -> bool {
        self.0.same_format(&old.0)
    }
}

impl Bank<MMethod> {
    /// A bank of `axes` M-method estimators for `axis`.
    pub fn new(axis: &AxisConfig, axes: usize) -> Self {
        Self::of(MMethod::new(axis), axes)
    }
}

/// First-order low-pass of the M-method speed: 1/(1 + τs) discretised with a
/// zero-order hold, y += (1 − e^{−T/τ})(x − y), τ = `tau_periods`·T
/// (Bellini's Fig. 2 uses τ = 2T and 5T). Acceleration by difference of the
/// filtered speed.
///
/// The step response after k periods is exactly 1 − e^{−kT/τ}. These are
/// the coefficients; the per-axis state is an [`IirState`].
#[derive(Debug, Clone)]
pub struct Iir {
    units: AxisUnits,
    tau_periods: f64,
    /// 1 − e^{−T/τ}, the gain for one period.
    gain: f64,
}

lanes! {
    /// The per-axis state of the IIR and M-method banks, structure of arrays.
    pub struct IirState {
        /// Unwrapped counts, their low 32 bits the last raw count ([`unwrap_step`]).
        total: i64 = 0,
        /// Filtered speed, rad/s.
        omega: f64 = 0.0,
        /// Acceleration, rad/s².
        alpha: f64 = 0.0,
    }
}

/// A bank of IIR low-pass filters of the M-method speed.
pub type IirBank = Bank<Iir>;

impl Iir {
    /// The coefficients for `axis` with time constant `tau_periods` periods
    /// (> 0; a non-positive or non-finite value is taken as 0, i.e. no filtering).
    pub fn new(tau_periods: f64, axis: &AxisConfig) -> Self {
        let tau_periods = positive_or(tau_periods, 0.0);
        Self {
            units: AxisUnits::of(axis),
            tau_periods,
            gain: iir_gain(1.0, tau_periods),
        }
    }
}

impl Bank<Iir> {
    /// A bank of `axes` low-pass filters with time constant `tau_periods` periods
    /// (> 0; a non-positive or non-finite value is taken as 0, i.e. no filtering).
    pub fn new(tau_periods: f64, axis: &AxisConfig, axes: usize) -> Self {
        Self::of(Iir::new(tau_periods, axis), axes)
    }
}

/// The quotient a/b from the reciprocal `inv_b` = 1/b (rounded), bit for
/// bit the IEEE quotient `a / b` where [`fma_quotient_is_exact`] holds for
/// b and a: q = a·(1/b), then one Markstein correction with the exact
/// remainder a − q·b (an FMA). Two FMAs and a multiplication instead of a
/// division, which is what bounds these filters' throughput (an f64 division
/// vectorises, but issues one lane per 2 cycles).
///
/// Markstein's theorem (Cornea, Harrison & Tang, *Scientific Computing on
/// Itanium-based Systems*, Thm. 8.10; Muller et al., *Handbook of
/// Floating-Point Arithmetic*, § 4.7): with y = RN(1/b) and q a faithful
/// a/b, q + (a − bq)·y rounded once is RN(a/b), provided the remainder is
/// exact (it is, with an FMA, when a is far from underflow) and nothing
/// overflows. `a` must not be −0 (it gives +0): no dividend here is. x =
/// Δ·rad/count is +0 for Δ = 0 (rad/count > 0); y − ω is −0 only for
/// y = −0 and ω = +0, and y = −0 needs ω = −0 (y = x, never −0, or
/// y = ω + t, −0 only when both terms are).
#[inline(always)]
fn fma_quotient(a: f64, b: f64, inv_b: f64) -> f64 {
    let q = a * inv_b;
    let r = (-q).mul_add(b, a);
    r.mul_add(inv_b, q)
}

/// 2^-800: the smallest nonzero magnitude of a state that may enter
/// [`fma_quotient`] (far from underflow).
const FMA_STATE_MIN: f64 = pow2(-800);

/// 2^e for a normal power of two (e ∈ [−1022, 1023]).
const fn pow2(e: i32) -> f64 {
    f64::from_bits(((1023 + e) as u64) << 52)
}

/// The per-step conditions under which [`fma_quotient`] is the IEEE
/// quotient for every axis whose state passes [`fma_state_ok`]: dt and its
/// reciprocal normal and within 2^±100, rad/count within [2^-40, 2^10]
/// (every counts-per-rev ≥ 1 is), the gain 1 or at least 2^-600.
///
/// Then every dividend is 0 or of magnitude within [2^-853, 2^176] and
/// every quotient below 2^276: Δ·rad/count (Δ a nonzero i32) is within
/// [2^-40, 2^41]; y − ω with |ω| ∈ {0} ∪ [2^-800, 2^174] (see
/// [`fma_state_ok`] for the upper bound) is 0, or ≥ 2^-853 (two floats, the
/// larger ≥ 2^-800, differ by a multiple of 2^-853), or ≥ gain·|x| ≥
/// 2^-600·2^-140 when ω = 0.
fn fma_quotient_is_exact(rad_per_count: f64, dt: f64, inv_dt: f64, gain: f64) -> bool {
    let in_range = |x: f64| (pow2(-100)..=pow2(100)).contains(&x);
    in_range(dt)
        && in_range(inv_dt)
        && (pow2(-40)..=pow2(10)).contains(&rad_per_count)
        && (gain == 1.0 || (pow2(-600)..=1.0).contains(&gain))
}

/// Whether every ω of a block is 0 or at least 2^-800 in magnitude.
///
/// No upper bound is needed: a state is a seed (an f32, below 2^128) or
/// ω + gain·(x − ω) with gain ∈ (0, 1], which stays within max(|ω|, |x|)
/// up to an ulp a step (so below 2^174), and every x is within 2^173 when
/// [`fma_quotient_is_exact`] holds for any step (see `IirStep::x_states`).
/// In bits: (bits << 1) − 1, wrapping, maps ±0 to the top and keeps the order of
/// the other magnitudes, so one unsigned minimum per lane decides the block
/// (it vectorises; a NaN, which no state is, would pass).
#[inline(always)]
fn fma_state_ok(omega: &[f64]) -> bool {
    const MIN: u64 = (FMA_STATE_MIN.to_bits() << 1) - 1;
    let mut lowest = u64::MAX;
    for &w in omega {
        lowest = lowest.min((w.to_bits() << 1).wrapping_sub(1));
    }
    lowest >= MIN
}

/// Axes per block of [`iir_step`]: the unit for which [`fma_state_ok`] picks
/// the FMA quotient or the division.
const IIR_BLOCK: usize = 64;

/// The constants of one IIR step.
#[derive(Debug, Clone, Copy)]
struct IirStep {
    rad_per_count: f64,
    dt: f64,
    /// RN(1/dt).
    inv_dt: f64,
    gain: f64,
    /// y = x exactly (τ = 0), else y = ω + gain·(x − ω).
    unit_gain: bool,
    /// [`fma_quotient_is_exact`] for this step.
    fma_ok: bool,
    /// Every ω is 0, an f32 seed (2^±149) or an earlier x (the M-method,
    /// τ = 0), so no block needs [`fma_state_ok`]: |x| ∈ [2^-40/dt, 2^41/dt],
    /// and once dt = period·n is within 2^±100 for one n, the period is
    /// within [2^-132, 2^100] and every dt (n < 2^32) within 2^±132, so
    /// every x was within 2^±173, whatever the steps before computed.
    x_states: bool,
}

/// One IIR period for one block; `FMA` divides by [`fma_quotient`], `UNIT`
/// is `p.unit_gain` (a constant, so that the loop has no branch).
#[inline(always)]
fn iir_block<const FMA: bool, const UNIT: bool>(
    p: IirStep,
    counts: &[i32],
    total: &mut [i64],
    omega: &mut [f64],
    alpha: &mut [f64],
) {
    let n = counts.len();
    let (total, omega, alpha) = (&mut total[..n], &mut omega[..n], &mut alpha[..n]);
    let div = |a: f64| {
        if FMA {
            fma_quotient(a, p.dt, p.inv_dt)
        } else {
            a / p.dt
        }
    };
    for i in 0..n {
        let c = counts[i];
        let delta = unwrap_step(&mut total[i], c);
        let x = div(f64::from(delta) * p.rad_per_count);
        let w = omega[i];
        // Gain 1 (τ = 0, the M-method) is exactly x, not x ± rounding.
        let y = if UNIT { x } else { w + p.gain * (x - w) };
        alpha[i] = div(y - w);
        omega[i] = y;
    }
}

/// One IIR (or M-method) period for `counts.len()` axes, block by block.
/// `FMA`: the variant has FMA instructions, so blocks that qualify divide by
/// [`fma_quotient`] (the same bits as the division).
#[inline(always)]
fn iir_step<const FMA: bool>(
    p: IirStep,
    counts: &[i32],
    total: &mut [i64],
    omega: &mut [f64],
    alpha: &mut [f64],
) {
    let n = counts.len();
    let (total, omega, alpha) = (&mut total[..n], &mut omega[..n], &mut alpha[..n]);
    let mut start = 0;
    while start < n {
        let r = start..(start + IIR_BLOCK).min(n);
        let (c, t) = (&counts[r.clone()], &mut total[r.clone()]);
        let (w, a) = (&mut omega[r.clone()], &mut alpha[r.clone()]);
        let fma = FMA && p.fma_ok && (p.x_states || fma_state_ok(w));
        match (fma, p.unit_gain) {
            (true, true) => iir_block::<true, true>(p, c, t, w, a),
            (true, false) => iir_block::<true, false>(p, c, t, w, a),
            (false, true) => iir_block::<false, true>(p, c, t, w, a),
            (false, false) => iir_block::<false, false>(p, c, t, w, a),
        }
        start = r.end;
    }
}

dispatched! {
    /// [`iir_step`] in the variant the bank runs: the widest with the FMA
    /// quotient where its instructions are, the baseline with the division
    /// itself (no FMA on the baseline x86-64).
    fn iir_step_dispatched(
        p: IirStep,
        counts: &[i32],
        total: &mut [i64],
        omega: &mut [f64],
        alpha: &mut [f64],
    )
    widest {
        // A constant of each variant (evaluated at compile time). "fma" is
        // an x86 feature name (another architecture's name panics there);
        // AArch64 has the FMA in its base instruction set.
        #[cfg(target_arch = "x86_64")]
        const FMA: bool = multiversion::target::selected_target!().supports_feature_str("fma");
        #[cfg(not(target_arch = "x86_64"))]
        const FMA: bool = cfg!(target_arch = "aarch64");
        iir_step::<FMA>(p, counts, total, omega, alpha)
    }
    baseline {
        iir_step::<false>(p, counts, total, omega, alpha)
    }
}

dispatched! {
    /// position = total·rad/count − `offset`, velocity ω, acceleration α (the
    /// expressions of `estimate`), status `status[i]` (0 without), for
    /// `out.len()` axes. `offset` is None for no offset (the IIR, the M/T
    /// method), the PLL's error otherwise. One loop storing each record as
    /// three u64 words ([`record`]), which vectorises (field by field it ran
    /// scalar).
    pub(super) fn write_f64(
        rad_per_count: f64,
        out: &mut [AxisEstimate],
        total: &[i64],
        offset: Option<&[f64]>,
        omega: &[f64],
        alpha: &[f64],
        status: Option<&[u32]>,
    ) {
        let n = out.len();
        let (total, omega, alpha) = (&total[..n], &omega[..n], &alpha[..n]);
        // `i64_to_f64` is `as f64`.
        let base = |i: usize| i64_to_f64(total[i]) * rad_per_count;
        macro_rules! fill {
            ($pos:expr, $status:expr) => {
                for i in 0..n {
                    out[i] = record($pos(i), omega[i] as f32, alpha[i] as f32, $status(i));
                }
            };
        }
        match (offset, status) {
            (None, None) => fill!(base, |_| 0),
            (None, Some(st)) => {
                let st = &st[..n];
                fill!(base, |i: usize| st[i])
            }
            (Some(err), None) => {
                let err = &err[..n];
                fill!(|i: usize| base(i) - err[i], |_| 0)
            }
            (Some(err), Some(st)) => {
                let (err, st) = (&err[..n], &st[..n]);
                fill!(|i: usize| base(i) - err[i], |i: usize| st[i])
            }
        }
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

/// The IIR's step and write (and the M-method's, τ = 0).
impl Kernel for Iir {
    type State = IirState;
    const ACCEL: bool = false;
    /// Any gap is stepped through.
    const MAX_GAP: u32 = u32::MAX;

    fn new_state(&self, axes: usize) -> IirState {
        IirState {
            total: vec![0; axes],
            omega: vec![0.0; axes],
            alpha: vec![0.0; axes],
        }
    }

    /// The position is the count's: no offset.
    fn state(&self, q: &IirState, axis: usize) -> AxisState {
        AxisState::without_accel(q.total[axis], 0.0, q.omega[axis], q.alpha[axis])
    }

    /// The low-passed speed and the acceleration from `state`.
    fn seed(&self, q: &mut IirState, axis: usize, state: &AxisState) {
        q.total[axis] = state.total;
        q.omega[axis] = finite(state.velocity);
        q.alpha[axis] = finite(state.acceleration);
    }

    /// One `iir_step` over the frame's axes: the difference over all
    /// `periods`, filtered with the gain for `periods`.
    fn run(&self, q: &mut IirState, dispatch: Dispatch, f: Batch<'_>) {
        let n = f.periods;
        let dt = self.units.period_s * f64::from(n);
        let gain = if n == 1 {
            self.gain
        } else {
            iir_gain(f64::from(n), self.tau_periods)
        };
        let inv_dt = 1.0 / dt;
        let p = IirStep {
            rad_per_count: self.units.rad_per_count,
            dt,
            inv_dt,
            gain,
            unit_gain: gain == 1.0,
            fma_ok: fma_quotient_is_exact(self.units.rad_per_count, dt, inv_dt, gain),
            x_states: self.tau_periods == 0.0,
        };
        let r = f.start..f.start + f.counts.len();
        let (total, omega, alpha) = (
            &mut q.total[r.clone()],
            &mut q.omega[r.clone()],
            &mut q.alpha[r],
        );
        iir_step_dispatched(dispatch, p, f.counts, total, omega, alpha);
    }

    /// `write_f64` without an offset, the frame's status in the same pass.
    fn write(&self, q: &IirState, dispatch: Dispatch, out: Output<'_>) {
        let (rpc, total, omega, alpha) = (self.units.rad_per_count, &q.total, &q.omega, &q.alpha);
        let Output { estimates, status } = out;
        write_f64(dispatch, rpc, estimates, total, None, omega, alpha, status);
    }

    /// The lanes are counts and SI units: the same for the same axis scale.
    fn same_format(&self, old: &Self) -> bool {
        self.units == old.units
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
///
/// These are the coefficients; the per-axis state is a [`PllState`].
#[derive(Debug, Clone)]
pub struct Pll {
    units: AxisUnits,
    kp: f64,
    ki: f64,
    /// The gain of the measurement after lost frames (the loop as the
    /// observer θ̂ = θ̃ + kp·T·e, ω̂ = ω̃ + ki·T·e; see [`super::gap`]).
    gap: GapGain,
}

lanes! {
    /// The per-axis state of the PLL bank, structure of arrays.
    pub struct PllState {
        /// Unwrapped counts, their low 32 bits the last raw count ([`unwrap_step`]).
        total: i64 = 0,
        /// θ̂ − θ_meas(latest count), rad.
        theta_rel: f64 = 0.0,
        /// ω̂, rad/s.
        omega: f64 = 0.0,
        /// ki·e, rad/s².
        alpha: f64 = 0.0,
        /// The latest position error e, rad.
        err: f64 = 0.0,
    }
}

/// A bank of tracking PLLs.
pub type PllBank = Bank<Pll>;

impl Pll {
    /// The coefficients of a PLL of bandwidth `bw` rad/s (kp = 2·bw,
    /// ki = bw²) for `axis` (a non-positive or non-finite `bw` is 0).
    pub fn new(bw: f64, axis: &AxisConfig) -> Self {
        let bw = positive_or(bw, 0.0);
        Self {
            units: AxisUnits::of(axis),
            kp: 2.0 * bw,
            ki: bw * bw,
            gap: GapGain::new(
                [2.0 * bw * axis.period_s, bw * bw * axis.period_s, 0.0],
                axis.period_s,
                axis.rad_per_count(),
            ),
        }
    }

    /// The frame after lost ones (rare: one variant, not dispatched; the
    /// compiler may vectorise it for the baseline target): the prediction
    /// over every period since the last frame, θ̃ = θ̂ + p·T·ω̂, then the gap
    /// gain's correction. The position written is the corrected θ̂ (the
    /// one-period step writes θ̃, the error left by a gap is not).
    fn run_gap(&self, q: &mut PllState, f: Batch<'_>) {
        let t = self.units.period_s;
        let [g1, g2, _] = self.gap.gain(f.periods);
        let coast = t * f64::from(f.periods - 1);
        let dt = t * f64::from(f.periods);
        let r = f.start..f.start + f.counts.len();
        let (total, theta_rel) = (&mut q.total[r.clone()], &mut q.theta_rel[r.clone()]);
        let (omega, alpha) = (&mut q.omega[r.clone()], &mut q.alpha[r.clone()]);
        let err = &mut q.err[r];
        for (i, &c) in f.counts.iter().enumerate() {
            let delta = unwrap_step(&mut total[i], c);
            let th = theta_rel[i] + coast * omega[i] - f64::from(delta) * self.units.rad_per_count;
            let e = -th;
            let w = omega[i] + g2 * e;
            theta_rel[i] = th + g1 * e + t * w;
            omega[i] = w;
            alpha[i] = g2 * e / dt;
            err[i] = e - g1 * e;
        }
    }
}

impl Bank<Pll> {
    /// A bank of `axes` PLLs of bandwidth `bw` rad/s (kp = 2·bw, ki = bw²).
    pub fn new(bw: f64, axis: &AxisConfig, axes: usize) -> Self {
        Self::of(Pll::new(bw, axis), axes)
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

dispatched! {
    /// One PLL update for `counts.len()` axes (today's expressions, per axis).
    fn pll_step(
        p: PllStep,
        counts: &[i32],
        total: &mut [i64],
        theta_rel: &mut [f64],
        omega: &mut [f64],
        alpha: &mut [f64],
        err: &mut [f64],
    ) {
        let n = counts.len();
        let (total, theta_rel) = (&mut total[..n], &mut theta_rel[..n]);
        let (omega, alpha, err) = (&mut omega[..n], &mut alpha[..n], &mut err[..n]);
        for i in 0..n {
            let c = counts[i];
            let delta = unwrap_step(&mut total[i], c);
            let th = theta_rel[i] + p.coast * omega[i] - f64::from(delta) * p.rad_per_count;
            let e = -th;
            let w = omega[i] + p.ki * p.t * e;
            theta_rel[i] = th + p.t * (w + p.kp * e);
            omega[i] = w;
            alpha[i] = p.ki * e;
            err[i] = e;
        }
    }
}

/// The PLL's step (the gap step after lost frames) and write.
impl Kernel for Pll {
    type State = PllState;
    const ACCEL: bool = false;
    /// Any gap is stepped through.
    const MAX_GAP: u32 = u32::MAX;

    fn new_state(&self, axes: usize) -> PllState {
        PllState::new(axes)
    }

    /// The position written (θ_meas − e) as the offset.
    fn state(&self, q: &PllState, axis: usize) -> AxisState {
        let (total, offset) = (q.total[axis], -q.err[axis]);
        AxisState::without_accel(total, offset, q.omega[axis], q.alpha[axis])
    }

    /// The loop's position, speed (its integrator) and acceleration from
    /// `state`; its prediction to the next sample θ̂ + T·ω̂.
    fn seed(&self, q: &mut PllState, axis: usize, state: &AxisState) {
        let (offset, omega) = (finite(state.offset), finite(state.velocity));
        q.total[axis] = state.total;
        q.err[axis] = -offset;
        q.theta_rel[axis] = offset + self.units.period_s * omega;
        q.omega[axis] = omega;
        q.alpha[axis] = finite(state.acceleration);
    }

    /// One `pll_step` over the frame's axes; after lost frames the gap step.
    fn run(&self, q: &mut PllState, dispatch: Dispatch, f: Batch<'_>) {
        if f.periods > 1 {
            return self.run_gap(q, f);
        }
        let t = self.units.period_s;
        let coast = 0.0;
        let p = PllStep {
            rad_per_count: self.units.rad_per_count,
            t,
            coast,
            kp: self.kp,
            ki: self.ki,
        };
        let r = f.start..f.start + f.counts.len();
        let (total, th, w) = (
            &mut q.total[r.clone()],
            &mut q.theta_rel[r.clone()],
            &mut q.omega[r.clone()],
        );
        let (a, e) = (&mut q.alpha[r.clone()], &mut q.err[r]);
        pll_step(dispatch, p, f.counts, total, th, w, a, e);
    }

    /// `write_f64` with the position less the loop's error, the frame's
    /// status in the same pass.
    fn write(&self, q: &PllState, dispatch: Dispatch, out: Output<'_>) {
        let (rpc, total, err) = (self.units.rad_per_count, &q.total, Some(&q.err[..]));
        let Output { estimates, status } = out;
        write_f64(
            dispatch, rpc, estimates, total, err, &q.omega, &q.alpha, status,
        );
    }

    /// The lanes are counts and SI units: the same for the same axis scale.
    fn same_format(&self, old: &Self) -> bool {
        self.units == old.units
    }
}

/// An estimate with no status bits, field by field (the reference the
/// tests hold `write` to).
#[cfg(test)]
fn estimate(position: f64, omega: f64, alpha: f64) -> AxisEstimate {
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
    use crate::filter::BatchEstimator;
    use crate::filter::bank::MAX_GAP_PERIODS;
    use crate::filter::bank::testing::{
        W_AND_W, assert_run_honours_start, assert_status_in_write, rng, run,
    };
    use core::f64::consts::TAU;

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
        sut.step(&[i32::MIN + 4], &[0.0], &[], 4); // 8 counts in 4 periods
        let mut out = [AxisEstimate::default()];
        sut.write(&mut out, &[]);
        let want = 2.0 * TAU / (10_000.0 * 100e-6);
        assert!((f64::from(out[0].velocity) - want).abs() < 1e-3);
    }

    #[test]
    fn any_gap_is_stepped_through_works() {
        // The baselines predict through a gap of any length (no
        // re-initialisation past the SSLKF's limit): 2 counts per period
        // over the gap is a speed, not a reset to rest.
        let mut banks: [Box<dyn BatchEstimator>; 3] = [
            Box::new(MMethodBank::new(&W_AND_W, 2)),
            Box::new(IirBank::new(2.0, &W_AND_W, 2)),
            Box::new(PllBank::new(1000.0, &W_AND_W, 2)),
        ];
        let rate = 2.0 * TAU / (10_000.0 * 100e-6);
        for (k, sut) in banks.iter_mut().enumerate() {
            sut.reset_axis(0, 0);
            sut.reset_axis(1, 0);
            sut.step(&[5, 5], &[0.0; 2], &[], 1);
            for periods in [MAX_GAP_PERIODS + 1, MAX_GAP_PERIODS + 2, 5000] {
                let s = sut.state(1).unwrap();
                let next = s.total + 2 * i64::from(periods);
                sut.step(&[5, next as i32], &[0.0; 2], &[], periods);
                let s = sut.state(1).unwrap();
                assert_eq!(s.total, next, "bank {k}, {periods}");
                assert!(s.velocity > 0.1 * rate, "bank {k}, {periods}: {s:?}");
            }
        }
    }

    #[test]
    fn kernels_honour_the_frame_start_works() {
        for periods in [1, 3, MAX_GAP_PERIODS + 1] {
            assert_run_honours_start(&MMethod::new(&W_AND_W), periods);
            assert_run_honours_start(&Iir::new(2.0, &W_AND_W), periods);
            assert_run_honours_start(&Pll::new(1000.0, &W_AND_W), periods);
        }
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

    #[test]
    fn fma_quotient_is_the_ieee_quotient_works() {
        // The divisors the banks use (period·n) and random ones over 2^±100;
        // dividends: count differences, any magnitude in 2^±900, both signs.
        let mut next = rng(0x9e37_79b9_7f4a_7c15);
        let mut divisors: Vec<f64> = [100e-6, 125e-6, 62.5e-6, 50e-6, 1e-3, 1.0 / 3.0, 7.0]
            .iter()
            .flat_map(|&t| [1.0, 2.0, 3.0, 5.0, 1000.0, 65_537.0].map(|n| t * n))
            .collect();
        for _ in 0..64 {
            let e = 1023 - 100 + next() % 200;
            divisors.push(f64::from_bits(e << 52 | next() >> 12));
        }
        let mut checked = 0u64;
        for &b in &divisors {
            let inv_b = 1.0 / b;
            assert!(fma_quotient_is_exact(TAU / 10_000.0, b, inv_b, 1.0));
            for k in 0..20_000u64 {
                let r = next();
                let a = match k % 3 {
                    0 => f64::from(r as i32) * (TAU / 8192.0),
                    1 => f64::from_bits((1023 - 900 + r % 1800) << 52 | r >> 12),
                    _ => f64::from_bits((1023 - 60 + r % 120) << 52 | r >> 12),
                };
                let a = if r >> 63 == 1 { -a } else { a };
                let (got, want) = (fma_quotient(a, b, inv_b), a / b);
                assert_eq!(got.to_bits(), want.to_bits(), "{a:e} / {b:e}");
                checked += 1;
            }
        }
        assert!(checked > 1_000_000);
        assert_eq!(fma_quotient(0.0, 1e-4, 1e4).to_bits(), 0);
        // The one dividend excluded by its contract (none of the banks' is −0).
        assert_eq!(fma_quotient(-0.0, 1e-4, 1e4).to_bits(), 0);
    }

    #[test]
    fn fma_quotient_needs_its_range_check_works() {
        // Near underflow the remainder is not exact and the quotient can be
        // off: the reason for `fma_state_ok` (this finds such a case).
        let (b, inv_b) = (100e-6, 1.0 / 100e-6);
        let mut next = rng(7);
        let off = (0..100_000)
            .map(|_| f64::from_bits(next() >> 12)) // subnormal dividends
            .filter(|&a| fma_quotient(a, b, inv_b).to_bits() != (a / b).to_bits())
            .count();
        assert!(off > 0);
        assert!(!fma_state_ok(&[1.0, 1e-300]));
        assert!(!fma_state_ok(&[-1e-300, 1.0]));
        assert!(!fma_state_ok(&[f64::from_bits(1)]));
        assert!(!fma_state_ok(&[pow2(-801), 0.0]));
        assert!(!fma_state_ok(&[-pow2(-800) * (1.0 - f64::EPSILON / 2.0)]));
        assert!(fma_state_ok(&[
            0.0,
            -0.0,
            1e-200,
            -1e200,
            3.0,
            pow2(-800),
            -pow2(-800)
        ]));
        assert!(fma_state_ok(&[]));
        assert!(!fma_quotient_is_exact(TAU / 10_000.0, 1e-40, 1e40, 1.0));
        assert!(!fma_quotient_is_exact(f64::INFINITY, 1e-4, 1e4, 1.0));
        assert!(!fma_quotient_is_exact(TAU / 10_000.0, 1e-4, 1e4, 1e-300));
    }

    /// The IIR recurrence with the division, per axis, written out (the reference).
    fn iir_reference(tau: f64, w0: f64, counts: &[i32]) -> Vec<(f64, f64)> {
        let (rpc, t) = (TAU / 10_000.0, 100e-6);
        let g = if tau > 0.0 {
            -(-1.0 / tau).exp_m1()
        } else {
            1.0
        };
        let mut w = w0;
        counts
            .windows(2)
            .map(|c| {
                let x = f64::from(c[1].wrapping_sub(c[0])) * rpc / t;
                let y = if tau > 0.0 { w + g * (x - w) } else { x };
                let a = (y - w) / t;
                w = y;
                (y, a)
            })
            .collect()
    }

    #[test]
    fn iir_decay_through_underflow_matches_the_division_works() {
        // A seeded axis that stands still: ω decays geometrically through the
        // subnormals (about 1500 periods at τ = 2) to a fixed point.
        for dispatch in [Dispatch::Widest, Dispatch::Baseline] {
            for (tau, seed) in [(2.0, 1.0f32), (5.0, -3.0e38), (2.0, 1e-44), (0.0, 7.0)] {
                let mut sut = IirBank::new(tau, &W_AND_W, 3);
                sut.set_dispatch(dispatch);
                let from = AxisState {
                    total: 5,
                    velocity: f64::from(seed),
                    ..AxisState::default()
                };
                for i in 0..3 {
                    sut.seed_state(i, &from);
                }
                let counts = vec![5; 4000];
                let want = iir_reference(tau, f64::from(seed), &counts);
                let mut subnormal = false;
                for (k, (y, a)) in want.iter().enumerate() {
                    sut.step(&[5, 5, 5], &[0.0; 3], &[], 1);
                    subnormal |= y.is_subnormal();
                    for i in 0..3 {
                        let q = sut.lanes();
                        assert_eq!(q.omega[i].to_bits(), y.to_bits(), "{tau} {seed} k={k}");
                        assert_eq!(q.alpha[i].to_bits(), a.to_bits(), "{tau} {seed} k={k}");
                    }
                }
                assert_eq!(subnormal, tau > 0.0, "{tau} {seed}");
            }
        }
    }

    proptest::proptest! {
        #[test]
        fn dispatch_variants_agree_works(
            seed in proptest::prelude::any::<u64>(),
            kind in 0usize..4,
            axes in 1usize..200,
            periods in proptest::prop_oneof![proptest::strategy::Just(1u32), 1u32..5],
        ) {
            let mut next = rng(seed);
            let make = |k: usize| -> Box<dyn BatchEstimator> {
                match k {
                    0 => Box::new(MMethodBank::new(&W_AND_W, axes)),
                    1 => Box::new(IirBank::new(2.0, &W_AND_W, axes)),
                    2 => Box::new(IirBank::new(1e6, &W_AND_W, axes)),
                    _ => Box::new(PllBank::new(1000.0, &W_AND_W, axes)),
                }
            };
            let (mut wide, mut base) = (make(kind), make(kind));
            wide.set_dispatch(Dispatch::Widest);
            base.set_dispatch(Dispatch::Baseline);
            let mut counts = vec![0i32; axes];
            for (i, c) in counts.iter_mut().enumerate() {
                let r = next();
                *c = r as i32;
                // Seeds of every magnitude an f32 has, some 0 or non-finite.
                let from = AxisState {
                    total: i64::from(*c),
                    velocity: f64::from(f32::from_bits((r >> 32) as u32)),
                    acceleration: f64::from(f32::from_bits((r >> 16) as u32)),
                    ..AxisState::default()
                };
                if r % 3 == 0 { wide.reset_axis(i, *c); base.reset_axis(i, *c); }
                else { wide.seed_state(i, &from); base.seed_state(i, &from); }
            }
            let (mut o1, mut o2) = (vec![AxisEstimate::default(); axes], vec![AxisEstimate::default(); axes]);
            for _ in 0..40 {
                for c in counts.iter_mut() {
                    let r = next();
                    // Standing still, small steps, or any count.
                    *c = c.wrapping_add(match r % 5 { 0 | 1 => 0, 2 => r as i32, _ => (r % 41) as i32 - 20 });
                }
                wide.step(&counts, &[0.0; 200][..axes], &[], periods);
                base.step(&counts, &[0.0; 200][..axes], &[], periods);
                wide.write(&mut o1, &[]);
                base.write(&mut o2, &[]);
                for i in 0..axes {
                    proptest::prop_assert_eq!(o1[i].position.to_bits(), o2[i].position.to_bits());
                    proptest::prop_assert_eq!(o1[i].velocity.to_bits(), o2[i].velocity.to_bits());
                    proptest::prop_assert_eq!(o1[i].acceleration.to_bits(), o2[i].acceleration.to_bits());
                }
            }
        }
    }

    #[test]
    fn write_matches_the_per_axis_estimate_works() {
        // Over more than one vector and a remainder, with and without the
        // frame's status, against the field-by-field expressions.
        let axes = 37;
        let mut next = rng(11);
        let mut banks: [Box<dyn BatchEstimator>; 3] = [
            Box::new(MMethodBank::new(&W_AND_W, axes)),
            Box::new(IirBank::new(2.0, &W_AND_W, axes)),
            Box::new(PllBank::new(1000.0, &W_AND_W, axes)),
        ];
        let status: Vec<u32> = (0..axes).map(|_| next() as u32).collect();
        for bank in &mut banks {
            let mut counts: Vec<i32> = (0..axes).map(|_| next() as i32).collect();
            for (i, &c) in counts.iter().enumerate() {
                bank.reset_axis(i, c);
            }
            for _ in 0..3 {
                for c in &mut counts {
                    *c = c.wrapping_add((next() % 2001) as i32 - 1000);
                }
                bank.step(&counts, &vec![0.0; axes], &[], 1);
            }
        }
        let rpc = TAU / 10_000.0;
        let iir = |b: &IirBank, i: usize| {
            let q = b.lanes();
            estimate(q.total[i] as f64 * rpc, q.omega[i], q.alpha[i])
        };
        let pll = |b: &PllBank, i: usize| {
            let q = b.lanes();
            estimate(q.total[i] as f64 * rpc - q.err[i], q.omega[i], q.alpha[i])
        };
        for (k, bank) in banks.iter().enumerate() {
            assert_status_in_write(bank.as_ref(), &status, 5);
            let mut plain = vec![AxisEstimate::default(); axes];
            bank.write(&mut plain, &[]);
            for (i, want) in plain.iter().enumerate() {
                assert_eq!(want.status, 0);
                assert!(
                    want.position.is_finite() && want.velocity != 0.0,
                    "bank {k} axis {i}"
                );
            }
        }
        // The reference expressions, on banks stepped the same way.
        let mut iir_bank = IirBank::new(2.0, &W_AND_W, axes);
        let mut pll_bank = PllBank::new(1000.0, &W_AND_W, axes);
        let counts: Vec<i32> = (0..axes)
            .map(|i| (i32::MAX - 3).wrapping_add(7 * i as i32))
            .collect();
        for i in 0..axes {
            iir_bank.reset_axis(i, i32::MAX - 10);
            pll_bank.reset_axis(i, i32::MAX - 10);
        }
        iir_bank.step(&counts, &vec![0.0; axes], &[], 1);
        pll_bank.step(&counts, &vec![0.0; axes], &[], 1);
        let mut out = vec![AxisEstimate::default(); axes];
        iir_bank.write(&mut out, &status);
        for i in 0..axes {
            let mut want = iir(&iir_bank, i);
            want.status = status[i];
            assert_eq!(out[i], want, "iir axis {i}");
        }
        // A status slice shorter than the axes is OR-ed where it reaches.
        pll_bank.write(&mut out, &status[..5]);
        for i in 0..axes {
            let mut want = pll(&pll_bank, i);
            want.status = if i < 5 { status[i] } else { 0 };
            assert_eq!(out[i], want, "pll axis {i}");
        }
    }
}
