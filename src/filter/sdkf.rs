//! Wang & Wan's single-dimensional Kalman filter (SDKF) on the M-method
//! speed, with adaptive process noise Q, and acceleration by a PLL (PI)
//! structure instead of differentiation (eqs. 1–11).
//!
//! # Units: the reading chosen, and the arithmetic behind it
//!
//! The paper gives no units for eqs. 3 and 7–11. It does state numbers:
//! R = 5 and Q = 10 (Fig. 2 b), Q "in ranges of [1, 20]" with R = 5 (the
//! experiment), λ = 10, γ = 1 (Fig. 3), kp = 0.9, ki = 0.5, τ = 100 µs
//! (Fig. 5), gains "after divided by the calibration 100" and a velocity PI
//! with a 10 ms integral time (the experiment). This implementation reads
//! them in the units that make those numbers coherent:
//!
//! - **Speed in "unit velocity" u = counts per period**, the paper's own unit
//!   (one count per period, 60 r/min at 10 000 counts/rev and 100 µs). The
//!   M-method speed (eq. 1) is the count difference itself; **R = 5 u²** and
//!   Q in u². With a constant Q the steady gain depends on Q/R only:
//!   P⁻ = (Q + √(Q² + 4QR))/2, G = P⁻/(P⁻ + R). The paper's pair Q = 10,
//!   R = 5 gives G = √3 − 1 = 0.732 (a filter, with "some obvious ripples",
//!   as Fig. 2 b shows); its range Q ∈ [1, 20] gives G ∈ [0.358, 0.828].
//!   In r/min, R = 5 would sit against a quantisation variance of
//!   0.24 u² = 864 (r/min)² at 96 r/min (Table 1: counts 1 and 2, mean 1.6)
//!   and give G ≈ 1, no filter at all.
//! - **Time in milliseconds** (`time=ms`, the default): T = 0.1 at 100 µs,
//!   τ = 0.1.
//!   - Eq. 7: λ²T² = 10²·0.1² = 1, so Q = Γ²·e^{−γω²} u². A quantisation
//!     innovation (|Γ| < 1 u) gives Q < 1, clamped to 1 (G = 0.36:
//!     smoothing); the 0 → 500 r/min step of Fig. 6 (Γ = 8.3 u) gives
//!     Q ≈ 67, clamped to 20 (G = 0.83: tracking). The clamp [1, 20] bites at
//!     both ends in exactly the regimes the paper describes. Read per period
//!     (T = 1), λ²T² = 100 and every innovation above 0.45 u already hits the
//!     top of the range; read in seconds, λ²T² = 10⁻⁶ and Q never leaves 1.
//!   - Eqs. 9–11: kp = 0.9 ms⁻¹ = 900 s⁻¹, ki = 0.5 ms⁻² = 5·10⁵ s⁻²,
//!     τ = 0.1 ms. The continuous loop τs³ + s² + kp·s + ki = 0 (eq. 10
//!     closed) has poles −466 ± 578j s⁻¹ (118 Hz, ζ = 0.63) and −9068 s⁻¹;
//!     the discrete loop implemented here has 119 Hz, ζ = 0.65
//!     (`encoder-estimator design --filter sdkf`). That is a velocity-loop
//!     bandwidth, as the paper asks ("with regard to the bandwidth of
//!     velocity loop"), next to its 10 ms velocity PI. Read per period, the
//!     same numbers are kp = 9000 s⁻¹, ki = 5·10⁷ s⁻², τ = T: the discrete
//!     loop's poles are at 1.58 kHz with ζ = 0.22, a resonance that
//!     amplifies the quantisation noise (more than a first difference does),
//!     so it can never be quieter than differentiation. `sdkf:time=periods`
//!     keeps that reading, for comparison.
//! - **ω in the exponent of eqs. 7–8 per unit of the rated speed**
//!   (ω/m_N, m_N = n_N·L·T/60 counts per period at n_N = `rated_rpm`):
//!   γ multiplies a squared speed, so it needs a speed scale, and the rated
//!   speed is the one the paper uses (eq. 4). In u, e^{−ω²} would switch the
//!   adaptation off above ~3 u (180 r/min). `rated_rpm` sets the scale
//!   (at 10 000 counts/rev and 100 µs, `rated_rpm=60` makes it u).
//!
//! R by eq. 3 stays available (`sdkf:r=eq3`): with N_I = 1 u, N_i = i u and
//! ρ_i = 1/m_N it reads R = (1 + δ)/m_N · Σ_{i=1}^{m_N} 1/i²; for the
//! paper's encoder (m_N = 50) R ≈ 0.0325 u², Q/R ≈ 300 at Q = 10: G ≈ 0.997,
//! the M-method itself.
//!
//! # The PLL
//!
//! Fig. 4, eqs. 9–11, in the time unit above, with the SDKF speed ω as
//! reference: Δω_k = ω_k − ω'_k; α_k = α_{k−1} + (kp + ki·T)Δω_k − kp·Δω_{k−1}
//! (eq. 11, u per time unit); the low-pass 1/(1 + τs) of eq. 10 as
//! a_f += (1 − e^{−T/τ})(α − a_f); ω'_{k+1} = ω'_k + T·a_f. The acceleration
//! output is α (the PI output, eq. 9). `sdkf:accel=diff` replaces it by
//! (ω_k − ω_{k−1})/T, the paper's baseline.
//!
//! # Implementation
//!
//! [`SdkfBank`] is a [`Bank`] of the [`Sdkf`] kernel: [`Sdkf`] holds the
//! coefficients (designed once, immutable), [`SdkfState`] the per-axis
//! state, and the bank the step protocol (axis range, slice lengths, the
//! status merge, the dispatch variant). A gap of any length is stepped
//! through (`Kernel::MAX_GAP` is `u32::MAX`): the M-method over the whole
//! gap, the PLL advanced per period up to `MAX_PLL_CATCH_UP`. The state is f32 structure-of-arrays (the
//! paper's DSP is a 32-bit fixed point chip; f32 carries ω to 10⁻⁷
//! relative), stepped in one fused pass per frame, monomorphised over the Q
//! mode and the acceleration mode so the loop body has no branches and
//! vectorises. e^x of eq. 7 is a branch-free polynomial ([`exp_neg`]),
//! because a libm call per axis does not vectorise. At
//! [`write`](super::BatchEstimator::write) everything is converted to SI:
//! ω·2π/(cpr·T) rad/s and α·2π/(cpr·T·t_u) rad/s² (t_u the time unit in s);
//! position is the unwrapped count·2π/cpr.

use super::bank::{Bank, Batch, Kernel, Output, dispatched};
use super::fixed::lane_count_step;
use super::lanes::lanes;
use super::simd::{Dispatch, halves_to_f64, record};
use super::{AxisConfig, AxisEstimate, AxisState};
use crate::params::{SdkfAccel, SdkfParams, SdkfQ, SdkfTime};
use nalgebra::{Complex, Matrix3};

/// Most periods the PLL is advanced in one step after lost frames (the PLL
/// runs once per period; a longer gap is treated as this many).
const MAX_PLL_CATCH_UP: u32 = 1024;

/// Kernel selectors of the Q mode: eq. 7, eq. 8, constant.
const EXP_Q: u8 = 0;
const RATIONAL_Q: u8 = 1;
const CONST_Q: u8 = 2;

/// Largest P⁻, u²: keeps G = P⁻/(P⁻ + R) finite without a per-axis check.
const P_MAX: f32 = 1e30;

/// Largest λ²T²: with |Γ| < 2³² u, λ²T²Γ² stays finite in f32.
const LAMBDA_SQ_T_SQ_MAX: f64 = 1e18;

/// The coefficients of one bank, f32, designed once (`&self` in `Kernel::run`).
#[derive(Debug, Clone, Copy)]
struct Coeffs {
    /// Constant Q, u².
    q_const: f32,
    /// Bounds of the adaptive Q, u².
    q_min: f32,
    q_max: f32,
    /// λ²T² of eqs. 7–8, T in the time unit.
    lambda_sq_t_sq: f32,
    /// γ / m_N²: γ·ω² with ω in u gives γ·(ω per unit of rated speed)².
    gamma_u: f32,
    /// Measurement noise variance R, u².
    r: f32,
    kp: f32,
    /// kp + ki·T of eq. 11.
    kp_ki_t: f32,
    /// 1 − e^{−T/τ} of the PLL's low-pass (1 when τ = 0).
    lp_gain: f32,
    /// T in the time unit (the PLL's integrator step).
    t: f32,
}

/// The coefficients of an SDKF + PLL bank (Wang & Wan): the Q and
/// acceleration modes, the passes' f32 constants and the SI scales,
/// designed once by [`Sdkf::new`] and immutable after.
#[derive(Debug, Clone)]
pub struct Sdkf {
    q: SdkfQ,
    accel: SdkfAccel,
    c: Coeffs,
    /// rad/s per u.
    si_speed: f64,
    /// rad/s² per u per time unit.
    si_accel: f64,
    rad_per_count: f64,
}

/// A bank of SDKF + PLL estimators (Wang & Wan), state structure-of-arrays.
pub type SdkfBank = Bank<Sdkf>;

lanes! {
    /// The per-axis state of an SDKF bank, structure-of-arrays: the raw count
    /// and its wraps, the Kalman speed and variance, and the PLL's lanes.
    pub struct SdkfState {
        /// Last raw count per axis.
        last: i32 = 0,
        /// Net number of i32 wraps of the raw count since the reset: the
        /// unwrapped count is `last + wraps·2³²` (32-bit lanes keep the pass
        /// 4 axes wide on SSE2, where an i64 total halves it).
        wraps: i32 = 0,
        /// ω(k|k), u.
        omega: f32 = 0.0,
        /// P(k|k), u².
        p: f32 = 0.0,
        /// PLL speed ω', u.
        pll_omega: f32 = 0.0,
        /// The acceleration output, u per time unit: the PI output α, or the difference.
        alpha: f32 = 0.0,
        /// Low-passed α, u per time unit.
        pll_alpha_f: f32 = 0.0,
        /// Previous Δω, u.
        pll_err: f32 = 0.0,
    }
}

/// (T in the time unit of eqs. 7–11, that unit in s) for a sampling period `period_s`.
fn time_scale(time: SdkfTime, period_s: f64) -> (f64, f64) {
    match time {
        SdkfTime::Millis => (period_s * 1e3, 1e-3),
        SdkfTime::Periods => (1.0, period_s),
    }
}

/// The measurement noise variance R in u²: `p.r`, or eqs. 3–4 when `None`
/// (or not a finite number > 0).
fn noise_r(p: &SdkfParams, axis: &AxisConfig) -> f64 {
    match p.r {
        Some(r) if r.is_finite() && r > 0.0 => r,
        _ => measurement_noise(p.delta, rated_units(p.rated_rpm, axis)),
    }
}

/// 1 − e^{−T/τ}: the PLL low-pass's gain per period (1 when τ = 0).
fn low_pass_gain(tau_s: f64, period_s: f64) -> f64 {
    if tau_s > 0.0 && tau_s.is_finite() {
        -(-period_s / tau_s).exp_m1()
    } else {
        1.0
    }
}

impl Sdkf {
    /// The coefficients of the SDKF for `axis` with parameters `p`; R by
    /// eqs. 3–4 when `p.r` is `None`, computed here once.
    pub fn new(p: &SdkfParams, axis: &AxisConfig) -> Self {
        let cpr = f64::from(axis.counts_per_rev.max(1));
        let period = axis.period_s;
        let (t, tu) = time_scale(p.time, period);
        let m_n = rated_units(p.rated_rpm, axis);
        let r = noise_r(p, axis);
        let rad_per_count = core::f64::consts::TAU / cpr;
        let c = Coeffs {
            q_const: p.q_const as f32,
            q_min: p.q_min as f32,
            q_max: p.q_max.min(P_MAX as f64) as f32,
            lambda_sq_t_sq: (p.lambda * p.lambda * t * t).min(LAMBDA_SQ_T_SQ_MAX) as f32,
            gamma_u: (p.gamma / (m_n * m_n)) as f32,
            r: r as f32,
            kp: p.kp as f32,
            kp_ki_t: (p.kp + p.ki * t) as f32,
            lp_gain: low_pass_gain(p.tau_s, period) as f32,
            t: t as f32,
        };
        Self {
            q: p.q,
            accel: p.accel,
            c,
            si_speed: rad_per_count / period,
            si_accel: rad_per_count / (period * tu),
            rad_per_count,
        }
    }

    /// The measurement noise variance R in use, u² (counts per period, squared).
    pub fn measurement_noise(&self) -> f64 {
        f64::from(self.c.r)
    }
}

impl Bank<Sdkf> {
    /// A bank of `axes` SDKFs for `axis` with parameters `p`, all at count 0,
    /// at rest; R by eqs. 3–4 when `p.r` is `None`, computed here once.
    pub fn new(p: &SdkfParams, axis: &AxisConfig, axes: usize) -> Self {
        Self::of(Sdkf::new(p, axis), axes)
    }

    /// The measurement noise variance R in use, u² (counts per period, squared).
    pub fn measurement_noise(&self) -> f64 {
        self.coefficients().measurement_noise()
    }
}

/// The fused pass: M-method, eqs. 6–8 and one PLL step (or the
/// difference), for every axis of `counts`. `Q` is [`EXP_Q`], [`RATIONAL_Q`]
/// or [`CONST_Q`]. `ONE`: `periods` is 1, whose products (Δ·1/n, n·Q) are
/// exact and left out. Element-wise f32/i32 arithmetic only, so every SIMD
/// width computes the same bits.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn pass<const Q: u8, const PLL: bool, const ONE: bool>(
    c: Coeffs,
    periods: u32,
    counts: &[i32],
    last: &mut [i32],
    wraps: &mut [i32],
    omega: &mut [f32],
    p: &mut [f32],
    pll: &mut PllLanes<'_>,
) {
    let nf = periods as f32;
    let inv_n = 1.0 / nf;
    // 1/(n·T): the difference's divisor after a gap.
    let inv_nt = 1.0 / (nf * c.t);
    let len = counts.len().min(omega.len());
    let counts = &counts[..len];
    let last = &mut last[..len];
    let wraps = &mut wraps[..len];
    let omega = &mut omega[..len];
    let p = &mut p[..len];
    let mut pll = pll.first(len);
    for i in 0..len {
        // Eq. 1: the M-method speed, u (over `n` periods after a gap).
        let delta = lane_count_step(&mut last[i], &mut wraps[i], counts[i]);
        let measured = if ONE {
            delta as f32
        } else {
            delta as f32 * inv_n
        };
        let prior = omega[i];
        let gamma_k = measured - prior;
        let q = if Q == CONST_Q {
            c.q_const
        } else {
            let w2 = c.gamma_u * measured * measured;
            let shape = if Q == EXP_Q {
                exp_neg(-w2)
            } else {
                1.0 / (1.0 + w2)
            };
            let q = c.lambda_sq_t_sq * gamma_k * gamma_k * shape;
            // Clamp as selects (NaN-free inputs), so the loop vectorises.
            let q = if q < c.q_min { c.q_min } else { q };
            if q > c.q_max { c.q_max } else { q }
        };
        // Eq. 6, with Q accumulated over every period since the last update.
        // Capped so that G stays finite when the bounds are lifted (G = 1 − 10⁻³⁰·R).
        let p_prior = p[i] + if ONE { q } else { nf * q };
        let p_prior = if p_prior > P_MAX { P_MAX } else { p_prior };
        // The M-method speed over n periods (after lost frames) is the count
        // difference over n: its quantisation variance is R/n², not R.
        let r = if ONE { c.r } else { c.r * inv_n * inv_n };
        let g = p_prior / (p_prior + r);
        let w = prior + g * gamma_k;
        omega[i] = w;
        // (1 − G)·P⁻ = R·P⁻/(P⁻ + R) = R·G.
        p[i] = r * g;
        if PLL {
            pll.period(&c, w, i);
        } else {
            pll.alpha[i] = (w - prior) * inv_nt;
        }
    }
}

/// The PLL's lanes of a bank, each a separate `&mut` slice: ω' (u), the
/// acceleration output α, its low-passed a_f (u per time unit) and the
/// previous Δω (u).
struct PllLanes<'a> {
    omega: &'a mut [f32],
    alpha: &'a mut [f32],
    alpha_f: &'a mut [f32],
    err: &'a mut [f32],
}

impl PllLanes<'_> {
    /// The first `len` axes of every lane.
    #[inline(always)]
    fn first(&mut self, len: usize) -> PllLanes<'_> {
        PllLanes {
            omega: &mut self.omega[..len],
            alpha: &mut self.alpha[..len],
            alpha_f: &mut self.alpha_f[..len],
            err: &mut self.err[..len],
        }
    }

    /// Eqs. 9–11, one PLL period of axis `i`, with the speed `w` as reference.
    #[inline(always)]
    fn period(&mut self, c: &Coeffs, w: f32, i: usize) {
        let err = w - self.omega[i];
        let a = self.alpha[i] + c.kp_ki_t * err - c.kp * self.err[i];
        self.alpha[i] = a;
        self.err[i] = err;
        let af = self.alpha_f[i] + c.lp_gain * (a - self.alpha_f[i]);
        self.alpha_f[i] = af;
        self.omega[i] += c.t * af;
    }

    /// One more PLL period for every axis with the reference `omega` held
    /// (lost frames).
    #[inline(always)]
    fn catch_up(&mut self, c: &Coeffs, omega: &[f32]) {
        let mut pll = self.first(omega.len());
        for (i, &w) in omega.iter().enumerate() {
            pll.period(c, w, i);
        }
    }
}

dispatched! {
    /// One `step` of a bank: the fused pass in the mode (`q`, `accel`), then
    /// the PLL's lost periods. `periods` ≥ 1.
    fn step_lanes(
        q: SdkfQ,
        accel: SdkfAccel,
        c: Coeffs,
        periods: u32,
        counts: &[i32],
        last: &mut [i32],
        wraps: &mut [i32],
        omega: &mut [f32],
        p: &mut [f32],
        pll_omega: &mut [f32],
        alpha: &mut [f32],
        alpha_f: &mut [f32],
        pll_err: &mut [f32],
    ) {
        let mut pll = PllLanes {
            omega: pll_omega,
            alpha,
            alpha_f,
            err: pll_err,
        };
        macro_rules! run {
            ($q:expr, $pll:expr) => {
                if periods == 1 {
                    pass::<$q, $pll, true>(c, periods, counts, last, wraps, omega, p, &mut pll)
                } else {
                    pass::<$q, $pll, false>(c, periods, counts, last, wraps, omega, p, &mut pll)
                }
            };
        }
        match (q, accel) {
            (SdkfQ::AdaptiveExp, SdkfAccel::Pll) => run!(EXP_Q, true),
            (SdkfQ::AdaptiveRational, SdkfAccel::Pll) => run!(RATIONAL_Q, true),
            (SdkfQ::Const, SdkfAccel::Pll) => run!(CONST_Q, true),
            (SdkfQ::AdaptiveExp, SdkfAccel::Diff) => run!(EXP_Q, false),
            (SdkfQ::AdaptiveRational, SdkfAccel::Diff) => run!(RATIONAL_Q, false),
            (SdkfQ::Const, SdkfAccel::Diff) => run!(CONST_Q, false),
        }
        if accel == SdkfAccel::Pll {
            // The PLL runs once per period: the lost ones with the reference held.
            for _ in 1..periods.min(MAX_PLL_CATCH_UP) {
                pll.catch_up(&c, omega);
            }
        }
    }
}

/// The SI units of [`write_lanes`].
#[derive(Debug, Clone, Copy)]
struct WriteScale {
    rad_per_count: f64,
    si_speed: f64,
    si_accel: f64,
}

dispatched! {
    /// Every estimate of `out.len()` axes: position = (last + wraps·2³²)·rad/count,
    /// velocity ω·si_speed, acceleration α·si_accel (the expressions of
    /// `baseline::estimate`), status `status[i]` or 0 without `status` — one loop
    /// storing each record as three u64 words ([`record`]), which vectorises.
    #[allow(clippy::needless_range_loop)] // every lane indexed by the same i
    fn write_lanes(
        s: WriteScale,
        out: &mut [AxisEstimate],
        last: &[i32],
        wraps: &[i32],
        omega: &[f32],
        alpha: &[f32],
        status: Option<&[u32]>,
    ) {
        let n = out.len();
        let (last, wraps, omega, alpha) = (&last[..n], &wraps[..n], &omega[..n], &alpha[..n]);
        let one = |i: usize| {
            // `halves_to_f64` is `(last + wraps·2³²) as f64`, correctly rounded.
            let unwrapped = i64::from(last[i]) + (i64::from(wraps[i]) << 32);
            let position =
                halves_to_f64((unwrapped >> 32) as i32, last[i] as u32) * s.rad_per_count;
            let velocity = (f64::from(omega[i]) * s.si_speed) as f32;
            let acceleration = (f64::from(alpha[i]) * s.si_accel) as f32;
            (position, velocity, acceleration)
        };
        match status {
            Some(status) => {
                let status = &status[..n];
                for i in 0..n {
                    let (p, v, a) = one(i);
                    out[i] = record(p, v, a, status[i]);
                }
            }
            None => {
                for i in 0..n {
                    let (p, v, a) = one(i);
                    out[i] = record(p, v, a, 0);
                }
            }
        }
    }
}

/// e^x for x ≤ 0, branch-free (so a loop calling it vectorises), relative
/// error below 3·10⁻⁷; x below −87 gives e^−87 (≈ 1.6·10⁻³⁸), NaN gives a
/// finite value.
///
/// x = n·ln 2 + r with |r| ≤ ln 2 / 2, e^r by its degree-6 Taylor polynomial
/// (remainder r⁷/7! < 1.2·10⁻⁷), 2ⁿ assembled in the exponent bits.
#[inline(always)]
pub fn exp_neg(x: f32) -> f32 {
    // 1.5·2²³: adding it rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // NaN compares false: it becomes −87 here.
    let x = if x >= -87.0 { x } else { -87.0 };
    let x = if x > 0.0 { 0.0 } else { x };
    let t = x * core::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let poly = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // t's bits are ROUND's plus n (two's complement); n ∈ [−126, 0].
    let n_bits = t.to_bits().wrapping_sub(ROUND.to_bits());
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    poly * scale
}

/// m_N of eq. 4: counts per period at the rated speed (> 0; at least 10⁻⁹).
fn rated_units(rated_rpm: f64, axis: &AxisConfig) -> f64 {
    let m = rated_rpm / 60.0 * f64::from(axis.counts_per_rev) * axis.period_s;
    if m.is_finite() && m > 1e-9 { m } else { 1e-9 }
}

/// R of eq. 3 in u²: (1 + δ)/M · Σ_{i=1}^{M} 1/i², M = round(m_N) ≥ 1.
///
/// The sum is taken exactly up to 10⁶ terms; beyond, its tail is 1/10⁶ − 1/M
/// to better than 10⁻¹².
pub fn measurement_noise(delta: f64, m_n: f64) -> f64 {
    const EXACT_TERMS: f64 = 1e6;
    let m = m_n.round().max(1.0);
    let exact = m.min(EXACT_TERMS) as u64;
    let mut sum: f64 = (1..=exact).rev().map(|i| 1.0 / (i as f64 * i as f64)).sum();
    if m > EXACT_TERMS {
        sum += 1.0 / EXACT_TERMS - 1.0 / m;
    }
    let r = (1.0 + delta) * sum / m;
    if r.is_finite() && r > 0.0 { r } else { 1.0 }
}

/// The steady-state gain of the scalar Kalman filter of eq. 6 with constant
/// Q and R: P⁻ = (Q + √(Q² + 4QR))/2, G = P⁻/(P⁻ + R). 1 for an infinite Q,
/// 0 for Q = 0.
pub fn steady_gain(q: f64, r: f64) -> f64 {
    if q.is_infinite() {
        return 1.0;
    }
    let p_prior = 0.5 * (q + (q * q + 4.0 * q * r).sqrt());
    p_prior / (p_prior + r)
}

/// What `design --filter sdkf` shows: the gain range of the Q range and the
/// PLL's closed-loop poles.
#[derive(Debug, Clone, PartialEq)]
pub struct SdkfDesign {
    /// The parameters designed for.
    pub params: SdkfParams,
    /// The axis designed for.
    pub axis: AxisConfig,
    /// Measurement noise variance R, u².
    pub r: f64,
    /// Smallest and largest Q the filter can use, u² (equal for a constant Q).
    pub q_min: f64,
    /// See `q_min` (infinite when the bound is lifted).
    pub q_max: f64,
    /// The steady gain at `q_min` and at `q_max`.
    pub gain_min: f64,
    /// See `gain_min`.
    pub gain_max: f64,
    /// The time unit of eqs. 7–11, s.
    pub time_unit_s: f64,
    /// T in that unit.
    pub t: f64,
    /// 1 − e^{−T/τ}.
    pub lp_gain: f64,
    /// Closed-loop poles of the discrete PLL (z-plane).
    pub pll_poles_z: [Complex<f64>; 3],
    /// The same poles as s = ln(z)/T_s, s⁻¹.
    pub pll_poles_s: [Complex<f64>; 3],
    /// Natural frequency |s|/2π of the dominant pole pair (the complex pair
    /// with the smallest |s|; the slowest real pole when none is complex), Hz.
    pub pll_natural_hz: f64,
    /// Damping −Re(s)/|s| of that pole (1 for a real one).
    pub pll_damping: f64,
}

impl SdkfDesign {
    /// The design of `p` on `axis`.
    ///
    /// The PLL loop of eq. 11 closed through the low-pass and the integrator:
    /// PI(z) = ((kp + ki·T)z − kp)/(z − 1), LP(z) = c·z/(z − (1 − c)),
    /// I(z) = T/(z − 1), characteristic polynomial
    /// (z − 1)²(z − (1 − c)) + T·c·z·((kp + ki·T)z − kp).
    pub fn new(p: &SdkfParams, axis: &AxisConfig) -> Self {
        let (t, tu) = time_scale(p.time, axis.period_s);
        let r = noise_r(p, axis);
        let (q_min, q_max) = match p.q {
            SdkfQ::Const => (p.q_const, p.q_const),
            SdkfQ::AdaptiveExp | SdkfQ::AdaptiveRational => (p.q_min, p.q_max),
        };
        let c = low_pass_gain(p.tau_s, axis.period_s);
        let pll_poles_z = pll_poles(p.kp, p.ki, t, c);
        let pll_poles_s = pll_poles_z.map(|z| z.ln() / axis.period_s);
        let dominant = pll_poles_s
            .iter()
            .filter(|s| s.im.abs() > 1e-9 * s.norm())
            .min_by(|a, b| a.norm().total_cmp(&b.norm()))
            .or_else(|| {
                pll_poles_s
                    .iter()
                    .min_by(|a, b| a.norm().total_cmp(&b.norm()))
            })
            .copied()
            .unwrap_or_default();
        let norm = dominant.norm();
        Self {
            params: *p,
            axis: *axis,
            r,
            q_min,
            q_max,
            gain_min: steady_gain(q_min, r),
            gain_max: steady_gain(q_max, r),
            time_unit_s: tu,
            t,
            lp_gain: c,
            pll_poles_z,
            pll_poles_s,
            pll_natural_hz: norm / core::f64::consts::TAU,
            pll_damping: if norm > 0.0 { -dominant.re / norm } else { 1.0 },
        }
    }
}

/// The roots of z³ + a·z² + b·z + d for the PLL loop (companion-matrix eigenvalues).
fn pll_poles(kp: f64, ki: f64, t: f64, c: f64) -> [Complex<f64>; 3] {
    // (z − 1)²(z − (1 − c)) = z³ − (3 − c)z² + (3 − 2c)z − (1 − c).
    let a = -(3.0 - c) + t * c * (kp + ki * t);
    let b = (3.0 - 2.0 * c) - t * c * kp;
    let d = -(1.0 - c);
    let companion = Matrix3::new(-a, -b, -d, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let e = companion.complex_eigenvalues();
    let mut z = [e[0], e[1], e[2]];
    z.sort_by(|x, y| y.norm().total_cmp(&x.norm()).then(y.im.total_cmp(&x.im)));
    z
}

/// Reset, state, seed, step and write of an SDKF bank.
impl Kernel for Sdkf {
    type State = SdkfState;
    const ACCEL: bool = false;
    /// Any gap is stepped through (the PLL up to `MAX_PLL_CATCH_UP` periods).
    const MAX_GAP: u32 = u32::MAX;

    /// P at its reset value R, everything else 0.
    fn new_state(&self, axes: usize) -> SdkfState {
        let mut s = SdkfState::new(axes);
        s.p.fill(self.c.r);
        s
    }

    /// The position is the count's: no offset.
    fn state(&self, s: &SdkfState, axis: usize) -> AxisState {
        let (last, wraps) = (s.last[axis], s.wraps[axis]);
        let total = (i64::from(wraps) << 32).wrapping_add(i64::from(last));
        let velocity = f64::from(s.omega[axis]) * self.si_speed;
        let acceleration = f64::from(s.alpha[axis]) * self.si_accel;
        AxisState::without_accel(total, 0.0, velocity, acceleration)
    }

    /// The Kalman and PLL speeds and the acceleration from `state` (in this
    /// bank's units), P at its reset value.
    fn seed(&self, s: &mut SdkfState, axis: usize, state: &AxisState) {
        let count = state.total as i32;
        self.reset(s, axis, count);
        s.wraps[axis] = (state.total.wrapping_sub(i64::from(count)) >> 32) as i32;
        let unit = |x: f64, si: f64| {
            let v = x / si;
            if v.is_finite() { v as f32 } else { 0.0 }
        };
        let omega = unit(state.velocity, self.si_speed);
        let alpha = unit(state.acceleration, self.si_accel);
        s.omega[axis] = omega;
        s.pll_omega[axis] = omega;
        s.alpha[axis] = alpha;
        s.pll_alpha_f[axis] = alpha;
    }

    /// At rest at `count`, no wraps, P = R, the PLL at rest.
    fn reset(&self, s: &mut SdkfState, axis: usize, count: i32) {
        s.last[axis] = count;
        s.wraps[axis] = 0;
        s.omega[axis] = 0.0;
        s.p[axis] = self.c.r;
        s.pll_omega[axis] = 0.0;
        s.alpha[axis] = 0.0;
        s.pll_alpha_f[axis] = 0.0;
        s.pll_err[axis] = 0.0;
    }

    /// The fused pass (`step_lanes`) over the frame's axes (ă is not an input
    /// of the SDKF).
    fn run(&self, s: &mut SdkfState, dispatch: Dispatch, f: Batch<'_>) {
        let r = f.start..f.start + f.counts.len();
        // Each lane a separate `&mut` slice: the pass's arguments do not alias.
        let (last, wraps) = (&mut s.last[r.clone()], &mut s.wraps[r.clone()]);
        let (omega, p) = (&mut s.omega[r.clone()], &mut s.p[r.clone()]);
        let (pw, a) = (&mut s.pll_omega[r.clone()], &mut s.alpha[r.clone()]);
        let (af, e) = (&mut s.pll_alpha_f[r.clone()], &mut s.pll_err[r]);
        let (q, accel, c, n, counts) = (self.q, self.accel, self.c, f.periods, f.counts);
        step_lanes(
            dispatch, q, accel, c, n, counts, last, wraps, omega, p, pw, a, af, e,
        );
    }

    /// One pass (`write_lanes`): this filter's own status bits are 0.
    fn write(&self, s: &SdkfState, dispatch: Dispatch, out: Output<'_>) {
        let scale = WriteScale {
            rad_per_count: self.rad_per_count,
            si_speed: self.si_speed,
            si_accel: self.si_accel,
        };
        let (last, wraps, omega, alpha) = (&s.last, &s.wraps, &s.omega, &s.alpha);
        let Output { estimates, status } = out;
        write_lanes(
            dispatch, scale, estimates, last, wraps, omega, alpha, status,
        );
    }

    /// The lanes are in the time unit of eqs. 7–11 (u): the same when it is.
    fn same_format(&self, old: &Self) -> bool {
        let unit = |k: &Self| (k.si_speed, k.si_accel, k.rad_per_count);
        unit(self) == unit(old)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::BatchEstimator;
    use crate::filter::bank::MAX_GAP_PERIODS;
    use crate::filter::bank::testing::{W_AND_W, assert_status_in_write, rng};
    use core::f64::consts::TAU;

    #[test]
    fn r_by_eq3_for_the_papers_encoder_works() {
        // m_N = 3000/60 · 10000 · 1e-4 = 50; R = (1/50)·Σ_{i=1}^{50} 1/i².
        // Σ_{i=1}^{50} 1/i² = π²/6 − ψ'(51) = 1.625132733621529 (ψ'(51) ≈ 1/51 + 1/(2·51²) + 1/(6·51³)).
        let want = 1.625_132_733_621_529 / 50.0;
        let eq3 = SdkfParams {
            r: None,
            ..SdkfParams::default()
        };
        let sut = SdkfBank::new(&eq3, &W_AND_W, 1);
        assert!((sut.measurement_noise() - want).abs() < 1e-8);
        let p = SdkfParams { delta: 0.2, ..eq3 };
        let sut = SdkfBank::new(&p, &W_AND_W, 1);
        assert!((sut.measurement_noise() - 1.2 * want).abs() < 1e-8);
    }

    #[test]
    fn default_r_is_the_papers_five() {
        let sut = SdkfBank::new(&SdkfParams::default(), &W_AND_W, 1);
        assert_eq!(sut.measurement_noise(), 5.0);
    }

    #[test]
    fn measurement_noise_for_huge_m_is_finite() {
        let r = measurement_noise(0.0, 1e12);
        assert!(r > 0.0 && r.is_finite());
        assert!((r * 1e12 - core::f64::consts::PI.powi(2) / 6.0).abs() < 1e-6);
    }

    #[test]
    fn steady_gain_of_the_papers_pair_is_sqrt3_minus_1() {
        // Q = 10, R = 5: P⁻² − Q·P⁻ − Q·R = 0 → P⁻ = 5 + 5√3, G = P⁻/(P⁻ + 5) = √3 − 1.
        assert!((steady_gain(10.0, 5.0) - (3f64.sqrt() - 1.0)).abs() < 1e-12);
        // Q = 1, R = 5: P⁻ = (1 + √21)/2, G = P⁻/(P⁻ + 5).
        let p = (1.0 + 21f64.sqrt()) / 2.0;
        assert!((steady_gain(1.0, 5.0) - p / (p + 5.0)).abs() < 1e-12);
        assert_eq!(steady_gain(f64::INFINITY, 5.0), 1.0);
        assert_eq!(steady_gain(0.0, 5.0), 0.0);
    }

    #[test]
    fn steady_gain_is_where_the_filter_settles() {
        // Constant Q: eq. 6 iterated converges to the closed form.
        let (q, r) = (3.0, 5.0);
        let mut p = r;
        let mut g = 0.0;
        for _ in 0..200 {
            let pp = p + q;
            g = pp / (pp + r);
            p = (1.0 - g) * pp;
        }
        assert!((g - steady_gain(q, r)).abs() < 1e-12);
    }

    #[test]
    fn exp_neg_matches_std_exp() {
        let mut x = -87.0f32;
        while x <= 0.0 {
            let want = f64::from(x).exp();
            let got = f64::from(exp_neg(x));
            assert!((got - want).abs() <= 3e-7 * want, "{x}: {got} vs {want}");
            x += 0.013;
        }
        assert_eq!(exp_neg(0.0), 1.0);
        assert!((f64::from(exp_neg(-1e30)) - (-87f64).exp()).abs() < 1e-7 * (-87f64).exp());
        assert!(exp_neg(f32::NAN).is_finite());
        assert!(exp_neg(f32::NEG_INFINITY) > 0.0);
    }

    #[test]
    fn design_of_the_paper_reads_time_in_ms() {
        // Golden poles: the roots of the characteristic polynomial in the doc,
        // for kp = 0.9, ki = 0.5, T = τ = 0.1 (c = 1 − e⁻¹), found by an
        // independent Durand–Kerner iteration: z = 0.951332 ± 0.054266j and
        // 0.405163; s = ln z / 100 µs = −482.68 ± 569.81j s⁻¹ (118.85 Hz,
        // ζ = 0.6464) and −9034.6 s⁻¹.
        let d = SdkfDesign::new(&SdkfParams::default(), &W_AND_W);
        assert!((d.t - 0.1).abs() < 1e-15);
        assert!(
            (d.pll_natural_hz - 118.851).abs() < 0.01,
            "{}",
            d.pll_natural_hz
        );
        assert!((d.pll_damping - 0.64636).abs() < 1e-4, "{}", d.pll_damping);
        let real = d.pll_poles_z.iter().find(|z| z.im == 0.0).unwrap();
        assert!((real.re - 0.405_163_4).abs() < 1e-6);
        let cplx = d.pll_poles_s.iter().find(|s| s.im > 0.0).unwrap();
        assert!((cplx.re + 482.68).abs() < 0.01 && (cplx.im - 569.81).abs() < 0.01);
        assert_eq!((d.q_min, d.q_max, d.r), (1.0, 20.0, 5.0));
        let p1 = (1.0 + 21f64.sqrt()) / 2.0;
        assert!((d.gain_min - p1 / (p1 + 5.0)).abs() < 1e-12);
        let p20 = (20.0 + 800f64.sqrt()) / 2.0;
        assert!((d.gain_max - p20 / (p20 + 5.0)).abs() < 1e-12);
    }

    #[test]
    fn design_per_period_is_the_resonant_loop() {
        // T = τ = 1 period: z = 0.457144 ± 0.661804j, 0.568623 (same
        // independent computation): 1576.5 Hz, ζ = 0.2198.
        let p = SdkfParams {
            time: SdkfTime::Periods,
            ..SdkfParams::default()
        };
        let d = SdkfDesign::new(&p, &W_AND_W);
        assert!(
            (d.pll_natural_hz - 1576.48).abs() < 0.05,
            "{}",
            d.pll_natural_hz
        );
        assert!((d.pll_damping - 0.21981).abs() < 1e-4, "{}", d.pll_damping);
    }

    fn run(p: &SdkfParams, per_period: i32, n: usize) -> AxisEstimate {
        let mut sut = SdkfBank::new(p, &W_AND_W, 1);
        sut.reset_axis(0, 0);
        let mut count = 0i32;
        for _ in 0..n {
            count = count.wrapping_add(per_period);
            sut.step(&[count], &[0.0], &[], 1);
        }
        let mut out = [AxisEstimate::default()];
        sut.write(&mut out, &[]);
        out[0]
    }

    #[test]
    fn sdkf_on_constant_input_converges() {
        let want = 4.0 * TAU / (10_000.0 * 100e-6);
        for q in [SdkfQ::AdaptiveExp, SdkfQ::AdaptiveRational, SdkfQ::Const] {
            for accel in [SdkfAccel::Pll, SdkfAccel::Diff] {
                for time in [SdkfTime::Millis, SdkfTime::Periods] {
                    let p = SdkfParams {
                        q,
                        accel,
                        time,
                        ..SdkfParams::default()
                    };
                    let out = run(&p, 4, 4000);
                    assert!(
                        (f64::from(out.velocity) - want).abs() < 1e-3 * want,
                        "{p:?}: {}",
                        out.velocity
                    );
                    assert!(
                        f64::from(out.acceleration).abs() < 1.0,
                        "{p:?}: {}",
                        out.acceleration
                    );
                    assert!((out.position - 16000.0 * TAU / 10_000.0).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn sdkf_first_step_matches_eq6_by_hand() {
        // Const Q = 10, R = 2: P⁻ = 2 + 10, G = 12/14, ω = G·3 u.
        let p = SdkfParams {
            q: SdkfQ::Const,
            q_const: 10.0,
            r: Some(2.0),
            ..SdkfParams::default()
        };
        let out = run(&p, 3, 1);
        let w = 12.0 / 14.0 * 3.0;
        let want = w * TAU / (10_000.0 * 100e-6);
        assert!((f64::from(out.velocity) - want).abs() < 1e-4);
        // PLL, time in ms (T = 0.1): Δω = ω, α = (kp + ki·T)·Δω u/ms → ×1000 /(cpr·T) rad/s².
        let alpha = (0.9 + 0.05) * w * TAU / (10_000.0 * 100e-6 * 1e-3);
        assert!((f64::from(out.acceleration) - alpha).abs() < 1e-5 * alpha);
        // Differentiation: ω/T.
        let diff = SdkfParams {
            accel: SdkfAccel::Diff,
            ..p
        };
        let out = run(&diff, 3, 1);
        let alpha = w * TAU / (10_000.0 * 1e-8);
        assert!((f64::from(out.acceleration) - alpha).abs() < 1e-5 * alpha);
    }

    #[test]
    fn adaptive_q_is_clamped() {
        // First step from rest at 3 u: Γ = 3, Q = λ²T²Γ²·e^{−γ(3/50)²} = 9·0.99641 (ms: λ²T² = 1).
        let p = SdkfParams::default();
        let q: f64 = 9.0 * (-(3.0f64 / 50.0).powi(2)).exp();
        let pp = 5.0 + q;
        let want = pp / (pp + 5.0) * 3.0 * TAU / (10_000.0 * 100e-6);
        let out = run(&p, 3, 1);
        assert!((f64::from(out.velocity) - want).abs() < 1e-5 * want);
        // 30 u: Q = 900·e^{−0.36} = 628 → clamped to 20: G = 25/30.
        let out = run(&p, 30, 1);
        let want = 25.0 / 30.0 * 30.0 * TAU / (10_000.0 * 100e-6);
        assert!((f64::from(out.velocity) - want).abs() < 1e-5 * want);
        // Bounds lifted: G = (5 + 628.)/(10 + 628.).
        let free = SdkfParams {
            q_min: 0.0,
            q_max: f64::INFINITY,
            ..p
        };
        let q: f64 = 900.0 * (-0.36f64).exp();
        let want = (5.0 + q) / (10.0 + q) * 30.0 * TAU / (10_000.0 * 100e-6);
        let out = run(&free, 30, 1);
        assert!((f64::from(out.velocity) - want).abs() < 1e-5 * want);
    }

    #[test]
    fn pll_tracks_a_speed_ramp() {
        // A count sequence with constant acceleration of 0.01 u/period: c_k = 0.005·k².
        for time in [SdkfTime::Millis, SdkfTime::Periods] {
            let p = SdkfParams {
                time,
                ..SdkfParams::default()
            };
            let mut sut = SdkfBank::new(&p, &W_AND_W, 1);
            sut.reset_axis(0, 0);
            let mut sum = 0.0;
            let mut out = [AxisEstimate::default()];
            for k in 1..=3000i64 {
                sut.step(&[(k * k / 200) as i32], &[0.0], &[], 1);
                if k > 2000 {
                    sut.write(&mut out, &[]);
                    sum += f64::from(out[0].acceleration);
                }
            }
            // The mean over the last 1000 periods (the quantisation noise averages out).
            let want = 0.01 * TAU / (10_000.0 * 1e-8);
            let got = sum / 1000.0;
            assert!(
                (got - want).abs() < 0.02 * want,
                "{time:?}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn lost_frames_advance_the_pll_per_period() {
        // n periods in one step = n single steps with the same count increment spread out,
        // for the PLL: after a gap the reference is held, so compare with a bank stepped
        // through the same reference (constant speed already reached).
        let p = SdkfParams::default();
        let mut a = SdkfBank::new(&p, &W_AND_W, 2);
        a.reset_axis(0, 0);
        a.reset_axis(1, 0);
        let mut c = 0i32;
        for _ in 0..5000 {
            c += 2;
            a.step(&[c, c], &[0.0, 0.0], &[], 1);
        }
        let mut b = a.clone();
        // Gap of 3 periods at the same speed: 6 counts.
        a.step(&[c + 6, c + 6], &[0.0, 0.0], &[], 3);
        for k in 1..=3 {
            b.step(&[c + 2 * k, c + 2 * k], &[0.0, 0.0], &[], 1);
        }
        let (mut oa, mut ob) = ([AxisEstimate::default(); 2], [AxisEstimate::default(); 2]);
        a.write(&mut oa, &[]);
        b.write(&mut ob, &[]);
        assert_eq!(oa[0].position, ob[0].position);
        assert!((oa[0].velocity - ob[0].velocity).abs() < 1e-3);
        assert!((oa[1].acceleration - ob[1].acceleration).abs() < 1.0);
    }

    #[test]
    fn position_follows_i32_wrap() {
        // As CountUnwrapper: (MAX − 1) + 1 + 1 + 5, then back by 6.
        let mut sut = SdkfBank::new(&SdkfParams::default(), &W_AND_W, 1);
        sut.reset_axis(0, i32::MAX - 1);
        let rad = TAU / 10_000.0;
        let mut out = [AxisEstimate::default()];
        for (c, want) in [
            (i32::MAX, i64::from(i32::MAX)),
            (i32::MIN, i64::from(i32::MAX) + 1),
            (i32::MIN + 5, i64::from(i32::MAX) + 6),
            (i32::MAX, i64::from(i32::MAX)),
            (i32::MIN + 1, i64::from(i32::MAX) + 2),
            (i32::MAX - 3, i64::from(i32::MAX) - 3),
        ] {
            sut.step(&[c], &[0.0], &[], 1);
            sut.write(&mut out, &[]);
            assert_eq!(out[0].position, want as f64 * rad, "{c}");
        }
        // Negative direction: from MIN + 1 down through the wrap.
        sut.reset_axis(0, i32::MIN + 1);
        sut.step(&[i32::MAX - 1], &[0.0], &[], 1);
        sut.write(&mut out, &[]);
        assert_eq!(out[0].position, (i64::from(i32::MIN) - 2) as f64 * rad);
    }

    #[test]
    fn sdkf_never_panics_on_wild_counts() {
        // Every jump between wild counts, over one period and over gaps up
        // to the longest (the SDKF steps through any gap).
        for q_max in [20.0, f64::INFINITY] {
            let p = SdkfParams {
                q_max,
                lambda: 1e30,
                ..SdkfParams::default()
            };
            for periods in [1, 2, MAX_GAP_PERIODS + 2, u32::MAX] {
                let mut sut = SdkfBank::new(&p, &W_AND_W, 2);
                sut.reset_axis(0, i32::MAX);
                sut.reset_axis(1, 0);
                for c in [i32::MIN, 0, i32::MAX, -5, i32::MIN] {
                    sut.step(&[c, c], &[f32::NAN, 0.0], &[], periods);
                    sut.step(&[c, c], &[f32::NAN, 0.0], &[], 1);
                }
                let mut out = [AxisEstimate::default(); 2];
                sut.write(&mut out, &[]);
                assert!(out.iter().all(|o| o.position.is_finite()));
                assert!(out.iter().all(|o| o.velocity.is_finite()), "{out:?}");
            }
        }
    }

    #[test]
    fn any_gap_is_stepped_through_on_the_frames_axes_works() {
        // The SDKF predicts through a gap of any length (no re-initialisation
        // past the SSLKF's limit): the M-method speed over the gap is the
        // count rate, and only the frame's axes advance (the PLL of the
        // others is not).
        let mut sut = SdkfBank::new(&SdkfParams::default(), &W_AND_W, 3);
        let mut c = 0i32;
        for _ in 0..100 {
            c += 3;
            sut.step(&[c, c, c], &[], &[], 1);
        }
        let kept = state_bits(&sut, 2);
        for periods in [3, MAX_GAP_PERIODS + 1, MAX_GAP_PERIODS + 2, 5000] {
            let mut gap = sut.clone();
            let next = c + 3 * periods as i32;
            gap.step(&[next, next], &[], &[], periods);
            for i in 0..2 {
                let w = gap.lanes().omega[i];
                assert!((w - 3.0).abs() < 0.1, "{periods}: ω {w}");
                assert_eq!(gap.lanes().last[i], next, "{periods}");
            }
            assert_eq!(state_bits(&gap, 2), kept, "{periods}");
        }
    }

    /// Every state lane of axis `i`, as bits.
    fn state_bits(b: &SdkfBank, i: usize) -> [u32; 8] {
        let s = b.lanes();
        [
            s.last[i] as u32,
            s.wraps[i] as u32,
            s.omega[i].to_bits(),
            s.p[i].to_bits(),
            s.pll_omega[i].to_bits(),
            s.alpha[i].to_bits(),
            s.pll_alpha_f[i].to_bits(),
            s.pll_err[i].to_bits(),
        ]
    }

    proptest::proptest! {
        #[test]
        fn dispatch_variants_agree_works(
            seed in proptest::prelude::any::<u64>(),
            mode in 0usize..12,
            axes in 1usize..300,
            periods in proptest::prop_oneof![proptest::strategy::Just(1u32), 1u32..5],
        ) {
            let q = [SdkfQ::AdaptiveExp, SdkfQ::AdaptiveRational, SdkfQ::Const][mode % 3];
            let accel = [SdkfAccel::Pll, SdkfAccel::Diff][mode / 3 % 2];
            let time = [SdkfTime::Millis, SdkfTime::Periods][mode / 6];
            let p = SdkfParams { q, accel, time, ..SdkfParams::default() };
            let mut wide = SdkfBank::new(&p, &W_AND_W, axes);
            wide.set_dispatch(Dispatch::Widest);
            let mut base = wide.clone();
            base.set_dispatch(Dispatch::Baseline);
            let mut next = rng(seed);
            for i in 0..axes {
                let c = next() as i32;
                wide.reset_axis(i, c);
                base.reset_axis(i, c);
            }
            let mut counts: Vec<i32> = wide.lanes().last.clone();
            let accel = vec![0f32; axes];
            let (mut o1, mut o2) = (vec![AxisEstimate::default(); axes], vec![AxisEstimate::default(); axes]);
            for _ in 0..50 {
                for c in counts.iter_mut() {
                    let r = next();
                    // Mostly small steps, sometimes any count (wraps, huge innovations).
                    *c = c.wrapping_add(if r % 17 == 0 { r as i32 } else { (r % 201) as i32 - 100 });
                }
                wide.step(&counts, &accel, &[], periods);
                base.step(&counts, &accel, &[], periods);
                wide.write(&mut o1, &[]);
                base.write(&mut o2, &[]);
                for i in 0..axes {
                    proptest::prop_assert_eq!(state_bits(&wide, i), state_bits(&base, i));
                    proptest::prop_assert_eq!(o1[i].position.to_bits(), o2[i].position.to_bits());
                    proptest::prop_assert_eq!(o1[i].velocity.to_bits(), o2[i].velocity.to_bits());
                    proptest::prop_assert_eq!(o1[i].acceleration.to_bits(), o2[i].acceleration.to_bits());
                    proptest::prop_assert_eq!(o1[i].status, o2[i].status);
                }
            }
        }
    }

    #[test]
    fn write_matches_the_per_axis_expressions() {
        // The blocked write against today's per-axis expressions, over more than one block.
        let mut sut = SdkfBank::new(&SdkfParams::default(), &W_AND_W, 150);
        // Past i32::MAX: the raw counts wrap, the unwrapped ones go on.
        let counts: Vec<i32> = (0..150).map(|i| (i32::MAX - 40).wrapping_add(i)).collect();
        for i in 0..150 {
            sut.reset_axis(i, i32::MAX - 100);
        }
        sut.step(&counts, &[0.0; 150], &[], 1);
        let mut out = vec![AxisEstimate::default(); 150];
        sut.write(&mut out, &[]);
        let (s, k) = (sut.lanes(), sut.coefficients());
        for (i, o) in out.iter().enumerate() {
            let unwrapped = i64::from(s.last[i]) + (i64::from(s.wraps[i]) << 32);
            assert_eq!(unwrapped, i64::from(i32::MAX) - 40 + i as i64);
            assert_eq!(o.position, unwrapped as f64 * (TAU / 10_000.0));
            let v = (f64::from(s.omega[i]) * k.si_speed) as f32;
            let a = (f64::from(s.alpha[i]) * k.si_accel) as f32;
            assert_eq!(
                (o.velocity.to_bits(), o.acceleration.to_bits()),
                (v.to_bits(), a.to_bits())
            );
            assert!(o.velocity > 0.0 && o.status == 0);
        }
        // The frame's status in the same pass; a shorter slice where it reaches.
        let status: Vec<u32> = (0..150)
            .map(|i| 0x9e37_79b9u32.wrapping_mul(i + 1))
            .collect();
        assert_status_in_write(&sut, &status, 7);
    }
}
