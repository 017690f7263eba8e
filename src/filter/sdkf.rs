//! Wang & Wan's single-dimensional Kalman filter (SDKF) on the M-method
//! speed, with adaptive process noise Q, and acceleration by a PLL (PI)
//! structure instead of differentiation (eqs. 1–11).
//!
//! # Units: the interpretation chosen
//!
//! The paper gives no units for eqs. 3 and 7–11, and its numbers are
//! nonsense in SI: eq. 7 with γ = 1 in rad/s or r/min makes e^{−γω²} = 0 at
//! every speed of the paper's runs, and kp = 0.9 s⁻¹ would be a 0.14 Hz
//! acceleration loop. This implementation works, internally, in the units of
//! a DSP drive loop:
//!
//! - **speed in "unit velocity" u = counts per period**, the paper's own unit
//!   (one count per period, 60 r/min at 10 000 counts/rev and 100 µs). The
//!   M-method speed (eq. 1) is then the count difference itself, and eq. 3
//!   with N_I = 1 u, N_i = i u and ρ_i = 1/m_N reads
//!   R = (1 + δ)/m_N · Σ_{i=1}^{m_N} 1/i², with m_N = n_N·L·T/60 (eq. 4,
//!   rounded, at least 1). For the paper's encoder (L = 10 000, T = 100 µs,
//!   n_N = 3000 r/min) m_N = 50 and R ≈ 0.0325 u².
//! - **time in sampling periods** (T = 1) in eq. 7 and eqs. 9–11: the
//!   "incremental digital form" of eq. 11 with kp = 0.9, ki = 0.5 only makes
//!   sense per sample, and eq. 7's λ²T² is taken the same way, so
//!   Q = λ²Γ²·e^{−γ ω_pu²} in u² with Γ = ω(k) − ω(k−1|k−1) in u.
//! - **ω in the exponent of eqs. 7–8 per unit of the rated speed**
//!   (ω_pu = ω / m_N): γ multiplies a squared speed, so it needs a speed
//!   scale, and the rated speed n_N is the one the paper uses (eq. 4). In u,
//!   e^{−ω²} would switch Q off above ~3 u (180 r/min), freezing the filter
//!   over the whole 420 r/min part of the paper's Fig. 3 run, which shows Q
//!   varying there; per unit, Q decreases with speed monotonically (the
//!   paper's first requirement) by e^{−γ} at rated speed.
//!
//! The consequence, measured and reported rather than tuned away: with the
//! paper's λ = 10 this Q is ≈ 100·Γ² ≫ R, so the gain is ≈ 1 and the
//! adaptive filter follows the M-method closely; smaller λ (e.g. 0.3) gives
//! the smoothing the paper describes. The defaults stay the paper's.
//!
//! The PLL (Fig. 4, eqs. 9–11), per sample, with the SDKF speed ω as reference:
//! Δω_k = ω_k − ω'_k; α_k = α_{k−1} + (kp + ki)Δω_k − kp·Δω_{k−1} (eq. 11,
//! u/period); the low-pass 1/(1 + τs) of eq. 10 as a_f += (1 − e^{−T/τ})(α − a_f);
//! ω'_{k+1} = ω'_k + a_f. The acceleration output is α (the PI output).
//!
//! At [`write`](BatchEstimator::write) everything is converted to SI:
//! ω·2π/(cpr·T) rad/s and α·2π/(cpr·T²) rad/s²; position is the unwrapped
//! count·2π/cpr.

use super::{AxisConfig, AxisEstimate, BatchEstimator, CountUnwrapper, baseline::estimate};
use crate::params::{SdkfParams, SdkfQ};

/// Most periods the PLL is advanced in one step after lost frames (the PLL
/// runs once per period; a longer gap is treated as this many).
const MAX_PLL_CATCH_UP: u32 = 1024;

/// A bank of SDKF + PLL estimators (Wang & Wan), state structure-of-arrays.
#[derive(Debug, Clone)]
pub struct SdkfBank {
    q: SdkfQ,
    /// Constant Q, u².
    q_const: f64,
    /// λ² of eqs. 7–8 (T = 1 period).
    lambda_sq: f64,
    /// γ of eqs. 7–8, per (rated speed)².
    gamma: f64,
    /// 1/m_N: converts u to per unit of the rated speed.
    inv_rated_u: f64,
    /// Measurement noise variance R, u².
    r: f64,
    kp: f64,
    ki: f64,
    /// 1 − e^{−T/τ} of the PLL's low-pass (1 when τ = 0).
    lp_gain: f64,
    /// rad/s per u.
    si_speed: f64,
    /// rad/s² per u/period.
    si_accel: f64,
    rad_per_count: f64,
    counts: CountUnwrapper,
    /// ω(k|k), u.
    omega: Vec<f64>,
    /// P(k|k), u².
    p: Vec<f64>,
    /// PLL speed ω', u.
    pll_omega: Vec<f64>,
    /// PLL acceleration α (PI output), u/period.
    pll_alpha: Vec<f64>,
    /// Low-passed α, u/period.
    pll_alpha_f: Vec<f64>,
    /// Previous Δω, u.
    pll_err: Vec<f64>,
}

impl SdkfBank {
    /// A bank of `axes` SDKFs for `axis` with parameters `p`; R by eqs. 3–4
    /// when `p.r` is `None`, computed here once.
    pub fn new(p: &SdkfParams, axis: &AxisConfig, axes: usize) -> Self {
        let cpr = f64::from(axis.counts_per_rev.max(1));
        let t = axis.period_s;
        let m_n = rated_units(p.rated_rpm, axis);
        let r = match p.r {
            Some(r) if r.is_finite() && r > 0.0 => r,
            _ => measurement_noise(p.delta, m_n),
        };
        let lp_gain = if p.tau_s > 0.0 && p.tau_s.is_finite() {
            -(-t / p.tau_s).exp_m1()
        } else {
            1.0
        };
        let rad_per_count = core::f64::consts::TAU / cpr;
        Self {
            q: p.q,
            q_const: p.q_const,
            lambda_sq: p.lambda * p.lambda,
            gamma: p.gamma,
            inv_rated_u: 1.0 / m_n,
            r,
            kp: p.kp,
            ki: p.ki,
            lp_gain,
            si_speed: rad_per_count / t,
            si_accel: rad_per_count / (t * t),
            rad_per_count,
            counts: CountUnwrapper::new(axes),
            omega: vec![0.0; axes],
            p: vec![r; axes],
            pll_omega: vec![0.0; axes],
            pll_alpha: vec![0.0; axes],
            pll_alpha_f: vec![0.0; axes],
            pll_err: vec![0.0; axes],
        }
    }

    /// The measurement noise variance R in use, u² (counts per period, squared).
    pub fn measurement_noise(&self) -> f64 {
        self.r
    }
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

impl BatchEstimator for SdkfBank {
    fn axes(&self) -> usize {
        self.omega.len()
    }

    fn reset_axis(&mut self, axis: usize, count: i32) {
        self.counts.reset(axis, count);
        self.omega[axis] = 0.0;
        self.p[axis] = self.r;
        self.pll_omega[axis] = 0.0;
        self.pll_alpha[axis] = 0.0;
        self.pll_alpha_f[axis] = 0.0;
        self.pll_err[axis] = 0.0;
    }

    fn step(&mut self, counts: &[i32], _expected_accel: &[f32], periods: u32) {
        let n = periods.max(1);
        let nf = f64::from(n);
        for (axis, &count) in counts.iter().enumerate().take(self.omega.len()) {
            // Eq. 1: the M-method speed, u (over `n` periods after a gap).
            let measured = f64::from(self.counts.update(axis, count)) / nf;
            let prior = self.omega[axis];
            let gamma_k = measured - prior;
            let w_pu = measured * self.inv_rated_u;
            let q = match self.q {
                SdkfQ::AdaptiveExp => {
                    self.lambda_sq * gamma_k * gamma_k * (-self.gamma * w_pu * w_pu).exp()
                }
                SdkfQ::AdaptiveRational => {
                    self.lambda_sq * gamma_k * gamma_k / (1.0 + self.gamma * w_pu * w_pu)
                }
                SdkfQ::Const => self.q_const,
            };
            // Eq. 6, with Q accumulated over every period since the last update.
            let p_prior = self.p[axis] + nf * q;
            let g = p_prior / (p_prior + self.r);
            if g.is_finite() {
                self.omega[axis] = prior + g * gamma_k;
                self.p[axis] = (1.0 - g) * p_prior;
            } else {
                // Q overflowed: the measurement is all we have.
                self.omega[axis] = measured;
                self.p[axis] = self.r;
            }
            // Eqs. 9–11, once per period.
            let reference = self.omega[axis];
            for _ in 0..n.min(MAX_PLL_CATCH_UP) {
                let err = reference - self.pll_omega[axis];
                self.pll_alpha[axis] += (self.kp + self.ki) * err - self.kp * self.pll_err[axis];
                self.pll_err[axis] = err;
                self.pll_alpha_f[axis] +=
                    self.lp_gain * (self.pll_alpha[axis] - self.pll_alpha_f[axis]);
                self.pll_omega[axis] += self.pll_alpha_f[axis];
            }
        }
    }

    fn write(&self, out: &mut [AxisEstimate]) {
        for (axis, o) in out.iter_mut().enumerate().take(self.omega.len()) {
            *o = estimate(
                self.counts.total(axis) as f64 * self.rad_per_count,
                self.omega[axis] * self.si_speed,
                self.pll_alpha[axis] * self.si_accel,
            );
        }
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

    #[test]
    fn r_by_eq3_for_the_papers_encoder_works() {
        // m_N = 3000/60 · 10000 · 1e-4 = 50; R = (1/50)·Σ_{i=1}^{50} 1/i².
        // Σ_{i=1}^{50} 1/i² = π²/6 − ψ'(51) = 1.625132733621529 (ψ'(51) ≈ 1/51 + 1/(2·51²) + 1/(6·51³)).
        let want = 1.625_132_733_621_529 / 50.0;
        let sut = SdkfBank::new(&SdkfParams::default(), &W_AND_W, 1);
        assert!((sut.measurement_noise() - want).abs() < 1e-12);
        let p = SdkfParams {
            delta: 0.2,
            ..SdkfParams::default()
        };
        let sut = SdkfBank::new(&p, &W_AND_W, 1);
        assert!((sut.measurement_noise() - 1.2 * want).abs() < 1e-12);
    }

    #[test]
    fn measurement_noise_for_huge_m_is_finite() {
        let r = measurement_noise(0.0, 1e12);
        assert!(r > 0.0 && r.is_finite());
        assert!((r * 1e12 - core::f64::consts::PI.powi(2) / 6.0).abs() < 1e-6);
    }

    fn run(p: &SdkfParams, per_period: i32, n: usize) -> AxisEstimate {
        let mut sut = SdkfBank::new(p, &W_AND_W, 1);
        sut.reset_axis(0, 0);
        let mut count = 0i32;
        for _ in 0..n {
            count = count.wrapping_add(per_period);
            sut.step(&[count], &[0.0], 1);
        }
        let mut out = [AxisEstimate::default()];
        sut.write(&mut out);
        out[0]
    }

    #[test]
    fn sdkf_on_constant_input_converges() {
        let want = 4.0 * TAU / (10_000.0 * 100e-6);
        for q in [SdkfQ::AdaptiveExp, SdkfQ::AdaptiveRational, SdkfQ::Const] {
            let p = SdkfParams {
                q,
                ..SdkfParams::default()
            };
            let out = run(&p, 4, 2000);
            assert!(
                (f64::from(out.velocity) - want).abs() < 1e-3 * want,
                "{q:?}: {}",
                out.velocity
            );
            assert!(
                f64::from(out.acceleration).abs() < 1.0,
                "{q:?}: {}",
                out.acceleration
            );
            assert!((out.position - 8000.0 * TAU / 10_000.0).abs() < 1e-9);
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
        let want = 12.0 / 14.0 * 3.0 * TAU / (10_000.0 * 100e-6);
        assert!((f64::from(out.velocity) - want).abs() < 1e-4);
        // PLL: Δω = ω, α = (kp + ki)·Δω (u/period) → SI.
        let alpha = 1.4 * 12.0 / 14.0 * 3.0 * TAU / (10_000.0 * 1e-8);
        assert!((f64::from(out.acceleration) - alpha).abs() < 1e-4 * alpha);
    }

    #[test]
    fn pll_tracks_a_speed_ramp() {
        // A count sequence with constant acceleration of 0.01 u/period: c_k = 0.005·k².
        let p = SdkfParams::default();
        let mut sut = SdkfBank::new(&p, &W_AND_W, 1);
        sut.reset_axis(0, 0);
        let mut sum = 0.0;
        let mut out = [AxisEstimate::default()];
        for k in 1..=3000i64 {
            sut.step(&[(k * k / 200) as i32], &[0.0], 1);
            if k > 2000 {
                sut.write(&mut out);
                sum += f64::from(out[0].acceleration);
            }
        }
        // The mean over the last 1000 periods (the quantisation noise averages out).
        let want = 0.01 * TAU / (10_000.0 * 1e-8);
        let got = sum / 1000.0;
        assert!((got - want).abs() < 0.02 * want, "{got} vs {want}");
    }

    #[test]
    fn sdkf_never_panics_on_wild_counts() {
        let mut sut = SdkfBank::new(&SdkfParams::default(), &W_AND_W, 2);
        sut.reset_axis(0, i32::MAX);
        sut.reset_axis(1, 0);
        for c in [i32::MIN, 0, i32::MAX, -5, i32::MIN] {
            sut.step(&[c, c], &[f32::NAN, 0.0], u32::MAX);
        }
        let mut out = [AxisEstimate::default(); 2];
        sut.write(&mut out);
        assert!(out.iter().all(|o| o.position.is_finite()));
    }
}
