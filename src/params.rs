//! Parameters: the physical description of an axis and the parameters of
//! each filter design, as plain values. The bottom layer: `design` turns
//! them into gains, `filter` into running banks; neither is imported here.

use core::f64::consts::TAU;

/// The physical description of an axis that every filter needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisConfig {
    /// Quadrature counts per mechanical revolution (any value ≥ 1, not only powers of two).
    pub counts_per_rev: u32,
    /// Sampling period T, s.
    pub period_s: f64,
    /// Largest speed the axis can reach, rad/s (sets the SSLKF speed scaling and the count-jump limit).
    pub omega_max: f64,
    /// Largest acceleration, rad/s² (sets the SSLKF acceleration scaling).
    pub accel_max: f64,
}

impl AxisConfig {
    /// The paper's drive (Bellini §5): 8192 counts/rev, T = 150 µs, 6000 r/min, 50 000 rad/s².
    pub const PAPER_DRIVE: AxisConfig = AxisConfig {
        counts_per_rev: 8192,
        period_s: 150e-6,
        omega_max: 6000.0 * TAU / 60.0,
        accel_max: 50_000.0,
    };

    /// Radians per count.
    pub fn rad_per_count(&self) -> f64 {
        TAU / f64::from(self.counts_per_rev)
    }
}

impl Default for AxisConfig {
    fn default() -> Self {
        Self::PAPER_DRIVE
    }
}

/// Parameters of the SSLKF design, fixed point or f64.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SslkfParams {
    /// Real pole p0 of the continuous prototype, rad/s (Bellini §3).
    pub p0: f64,
    /// Modulus w of the complex pole pair, rad/s.
    pub w: f64,
    /// Angle φ of the complex pole pair, degrees, in (0, 90).
    pub phi_deg: f64,
    /// When set, the gain comes from the (Q, r) Riccati design instead of pole placement.
    pub riccati: Option<RiccatiParams>,
}

impl Default for SslkfParams {
    /// The paper's choice: p0 = w = 1000 rad/s, φ = 40°.
    fn default() -> Self {
        Self {
            p0: 1000.0,
            w: 1000.0,
            phi_deg: 40.0,
            riccati: None,
        }
    }
}

/// The "usual" Kalman design: diagonal process noise Q and measurement noise r.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RiccatiParams {
    /// Q\[0,0\], rad².
    pub q_theta: f64,
    /// Q\[1,1\], (rad/s)².
    pub q_omega: f64,
    /// Q\[2,2\], (rad/s²)².
    pub q_eps: f64,
    /// Measurement noise variance r, rad².
    pub r: f64,
}

/// How the SDKF's process noise Q is obtained (Wang & Wan).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdkfQ {
    /// Eq. 7: Q = λ²T²Γ²·exp(−γω²), clamped to [`q_min`, `q_max`](SdkfParams).
    AdaptiveExp,
    /// Eq. 8: Q = λ²T²Γ² / (1 + γω²), clamped to [`q_min`, `q_max`](SdkfParams).
    AdaptiveRational,
    /// A constant Q (`qc`).
    Const,
}

/// The time unit in which eqs. 7–11 are read (the paper gives none).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdkfTime {
    /// Milliseconds: T = 0.1 at 100 µs, kp = 0.9 ms⁻¹, ki = 0.5 ms⁻², τ = 0.1 ms
    /// (the reading under which the paper's numbers are coherent; the default).
    Millis,
    /// Sampling periods: T = 1, kp = 0.9 and ki = 0.5 per period.
    Periods,
}

/// How the SDKF estimates acceleration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdkfAccel {
    /// The PLL (PI) structure of Fig. 4, eqs. 9–11 (the paper's proposal).
    Pll,
    /// Differentiating the SDKF's own speed (the paper's baseline in Figs. 5–7).
    Diff,
}

/// Parameters of the SDKF with PLL acceleration (Wang & Wan eqs. 1–11).
///
/// Speeds are in the paper's "unit velocity" u (counts per sampling
/// period), so Q and R are in u²; times are in [`time`](Self::time) units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SdkfParams {
    /// Q mode.
    pub q: SdkfQ,
    /// Q when `q` is `Const`, u² (the paper's Fig. 2b: 10).
    pub q_const: f64,
    /// Lower bound of the adaptive Q, u² (the paper's experiment: 1; 0 lifts it).
    pub q_min: f64,
    /// Upper bound of the adaptive Q, u² (the paper's experiment: 20; `f64::INFINITY` lifts it).
    pub q_max: f64,
    /// Measurement noise variance R, u² (the paper: 5); `None`: computed by eqs. 3–4.
    pub r: Option<f64>,
    /// λ of eqs. 7–8 (paper: 10).
    pub lambda: f64,
    /// γ of eqs. 7–8, per (rated speed)² (paper: 1).
    pub gamma: f64,
    /// Correction factor δ of eq. 3 (paper: within ±0.2; default 0).
    pub delta: f64,
    /// Rated speed n_N of eq. 4 and of the exponent's speed scale, r/min (paper: 3000).
    pub rated_rpm: f64,
    /// PLL proportional gain k_p of eqs. 9–11, per time unit (paper: 0.9).
    pub kp: f64,
    /// PLL integral gain k_i, per time unit squared (paper: 0.5).
    pub ki: f64,
    /// Low-pass time constant τ of eq. 10, s (paper: 100 µs).
    pub tau_s: f64,
    /// The time unit of eqs. 7–11.
    pub time: SdkfTime,
    /// Acceleration by the PLL or by differentiation.
    pub accel: SdkfAccel,
}

impl Default for SdkfParams {
    /// The paper's values: adaptive Q by eq. 7 with λ = 10, γ = 1, clamped to
    /// [1, 20]; R = 5; kp = 0.9, ki = 0.5, τ = 100 µs; time in ms; PLL acceleration.
    fn default() -> Self {
        Self {
            q: SdkfQ::AdaptiveExp,
            q_const: 10.0,
            q_min: 1.0,
            q_max: 20.0,
            r: Some(5.0),
            lambda: 10.0,
            gamma: 1.0,
            delta: 0.0,
            rated_rpm: 3000.0,
            kp: 0.9,
            ki: 0.5,
            tau_s: 100e-6,
            time: SdkfTime::Millis,
            accel: SdkfAccel::Pll,
        }
    }
}

/// Parameters of the M/T method with edge timestamps (`mt-method`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MtMethodParams {
    /// Time without an edge after which the speed is reported as 0, s
    /// (LinuxCNC hostmot2's `vel-timeout`).
    pub timeout_s: f64,
}

impl Default for MtMethodParams {
    /// LinuxCNC's default `vel-timeout`: 0.5 s.
    fn default() -> Self {
        Self { timeout_s: 0.5 }
    }
}
