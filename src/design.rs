//! Gain design for the SSLKF (Bellini et al. 2003): pole placement (eqs. 5–10),
//! the "usual" steady-state Riccati design from (Q, r), and the fixed-point
//! scaling of §4 (eqs. 12–20). f64 and nalgebra, off the hot path.
//!
//! Everything a bank needs is bundled in [`SslkfDesign`]; the `design`
//! command prints the same value. Every function validates its inputs and
//! returns a [`DesignError`] instead of panicking.
//!
//! ```
//! use encoder_estimator::design::SslkfDesign;
//! use encoder_estimator::filter::{AxisConfig, spec::SslkfParams};
//! let d = SslkfDesign::new(&SslkfParams::default(), &AxisConfig::PAPER_DRIVE).unwrap();
//! assert_eq!((d.scaling.k_omega, d.scaling.k_a), (5, 6));
//! assert_eq!((d.g_fixed[0].mantissa, d.g_fixed[0].shift), (20710, 16));
//! ```

use crate::params::{AxisConfig, RiccatiParams, SslkfParams};
use core::f64::consts::TAU;
use core::fmt;
use nalgebra::{Matrix3, Vector3};

pub use nalgebra::Complex;

/// Largest shift of a fixed-point gain `mantissa · 2^-shift`.
///
/// The kernel computes `(m·e) · 2^(16 − shift)`; with `shift ≤ 40` the right
/// shift is at most 24 bits and its rounding constant keeps `m·e + round`
/// below 2^31 (see `filter::sslkf`).
pub const MAX_GAIN_SHIFT: u32 = 40;

/// Smallest accepted gain mantissa: 15 significant bits (2^14).
pub const MIN_GAIN_MANTISSA: i16 = 1 << 14;

/// Largest value of `1 + kω + ka` (the shift of k2 must fit a 32-bit word).
pub const MAX_K2_SHIFT: u32 = 31;

/// Riccati iteration limit.
pub const RICCATI_MAX_ITERATIONS: usize = 1_000_000;

/// Relative change of every gain between two Riccati iterations below which the iteration has converged.
pub const RICCATI_TOLERANCE: f64 = 1e-13;

/// Why a design was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum DesignError {
    /// The sampling period T is zero, negative, infinite or NaN.
    InvalidPeriod(f64),
    /// The real pole p0 is zero, negative, infinite or NaN.
    InvalidRealPole(f64),
    /// The modulus w of the complex pole pair is zero, negative, infinite or NaN.
    InvalidPoleModulus(f64),
    /// The angle φ of the complex pole pair is not strictly between 0° and 90°.
    InvalidPoleAngle(f64),
    /// The designed filter is not stable: an eigenvalue of Â = A(I − g cᵀ) has modulus ≥ 1.
    Unstable {
        /// The largest pole modulus.
        max_modulus: f64,
    },
    /// The design produced a gain that is infinite or NaN (e.g. T so small that 1/T² overflows).
    NonFiniteGain,
    /// A Riccati parameter is invalid: a Q entry negative or non-finite, or r not positive and finite.
    InvalidNoise {
        /// Which parameter (`q_theta`, `q_omega`, `q_eps`, `r`).
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// The Riccati iteration did not settle within [`RICCATI_MAX_ITERATIONS`].
    RiccatiNotConverged {
        /// Iterations run.
        iterations: usize,
    },
    /// The largest speed ωmax is zero, negative, infinite or NaN.
    InvalidOmegaMax(f64),
    /// The largest acceleration amax is zero, negative, infinite or NaN.
    InvalidAccelMax(f64),
    /// kω of eq. 16 is outside 0..=30: ωmax is half a turn per period or more
    /// (kω < 0), or so small that the shifts no longer fit 32 bits.
    SpeedScaleOutOfRange {
        /// kω as computed by eq. 16.
        k_omega: i64,
    },
    /// ka of eq. 18 is outside the valid range: negative (amax too large for
    /// the speed scaling) or with 1 + kω + ka > 31.
    AccelScaleOutOfRange {
        /// kω used.
        k_omega: u32,
        /// ka as computed by eq. 18.
        k_a: i64,
    },
    /// A scaled gain g* (eq. 20) cannot be written as a 16-bit mantissa × 2^-shift
    /// with 15 significant bits and 0 ≤ shift ≤ [`MAX_GAIN_SHIFT`].
    GainNotRepresentable {
        /// Gain index, 1..=3 (g1*, g2*, g3*).
        index: usize,
        /// The value of g*.
        value: f64,
    },
    /// The encoder's counts per revolution is zero.
    ZeroCountsPerRev,
}

impl fmt::Display for DesignError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::InvalidPeriod(v) => write!(
                f,
                "the sampling period must be a positive, finite time (got {v} s)"
            ),
            Self::InvalidRealPole(v) => write!(
                f,
                "the real pole p0 must be a positive, finite rate in rad/s (got {v})"
            ),
            Self::InvalidPoleModulus(v) => write!(
                f,
                "the complex pole modulus w must be a positive, finite rate in rad/s (got {v})"
            ),
            Self::InvalidPoleAngle(v) => write!(
                f,
                "the complex pole angle phi must be strictly between 0 and 90 degrees (got {v})"
            ),
            Self::Unstable { max_modulus } => write!(
                f,
                "the designed filter is unstable: a pole has modulus {max_modulus} (must be below 1)"
            ),
            Self::NonFiniteGain => write!(
                f,
                "the design gave an infinite or undefined gain (sampling period too small?)"
            ),
            Self::InvalidNoise { name, value } => {
                if *name == "r" {
                    write!(
                        f,
                        "the measurement noise variance r must be positive and finite (got {value})"
                    )
                } else {
                    write!(
                        f,
                        "the process noise {name} must be zero or positive and finite (got {value})"
                    )
                }
            }
            Self::RiccatiNotConverged { iterations } => write!(
                f,
                "the Riccati design did not converge in {iterations} iterations (is the process noise Q all zero or far too small for r?)"
            ),
            Self::InvalidOmegaMax(v) => write!(
                f,
                "the largest speed omega_max must be a positive, finite speed (got {v} rad/s)"
            ),
            Self::InvalidAccelMax(v) => write!(
                f,
                "the largest acceleration accel_max must be a positive, finite value (got {v} rad/s^2)"
            ),
            Self::SpeedScaleOutOfRange { k_omega } => {
                if *k_omega < 0 {
                    write!(
                        f,
                        "the largest speed omega_max is half a turn per sampling period or more (speed shift k_omega = {k_omega} < 0)"
                    )
                } else {
                    write!(
                        f,
                        "the largest speed omega_max is too small for the fixed-point scaling (speed shift k_omega = {k_omega} > 30)"
                    )
                }
            }
            Self::AccelScaleOutOfRange { k_omega, k_a } => {
                if *k_a < 0 {
                    write!(
                        f,
                        "the largest acceleration accel_max is too large for the speed scaling (acceleration shift k_a = {k_a} < 0)"
                    )
                } else {
                    write!(
                        f,
                        "the largest acceleration accel_max is too small for the fixed-point scaling (1 + k_omega + k_a = {} > {MAX_K2_SHIFT})",
                        1 + i64::from(*k_omega) + k_a
                    )
                }
            }
            Self::GainNotRepresentable { index, value } => write!(
                f,
                "the scaled gain g{index}* = {value} cannot be represented as a 16-bit mantissa times 2^-shift (needs 2^-26 <= g* < 32768)"
            ),
            Self::ZeroCountsPerRev => {
                write!(f, "the encoder counts per revolution must be at least 1")
            }
        }
    }
}

impl std::error::Error for DesignError {}

/// A pole-placement specification (Bellini §3): continuous prototype poles
/// −p0 and −w(cos φ ± j sin φ), discretised at period T.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolePlacement {
    /// Real pole p0, rad/s.
    pub p0: f64,
    /// Modulus w of the complex pair, rad/s.
    pub w: f64,
    /// Angle φ of the complex pair, degrees, in (0, 90).
    pub phi_deg: f64,
    /// Sampling period T, s.
    pub period_s: f64,
}

/// The discrete poles that pole placement imposes (after eq. 8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacedPoles {
    /// ρ0 = exp(−p0 T), the real pole.
    pub rho0: f64,
    /// ρ1 = exp(−w T cos φ), the modulus of the complex pair.
    pub rho1: f64,
    /// ϕ = w T sin φ, the angle of the complex pair, rad.
    pub varphi: f64,
}

impl PlacedPoles {
    /// The three poles: ρ0, ρ1·e^{+jϕ}, ρ1·e^{−jϕ}.
    pub fn poles(&self) -> [Complex<f64>; 3] {
        [
            Complex::new(self.rho0, 0.0),
            Complex::from_polar(self.rho1, self.varphi),
            Complex::from_polar(self.rho1, -self.varphi),
        ]
    }
}

/// A continuous-time (f64) steady-state gain and what follows from it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains {
    /// Sampling period T, s.
    pub period_s: f64,
    /// Kalman gain g = (g1, g2, g3) for (θ rad, ω rad/s, ε rad/s²) per rad of error (eq. 10).
    pub g: [f64; 3],
    /// l = A g (eq. 6).
    pub l: [f64; 3],
    /// Characteristic polynomial λ³ + c2 λ² + c1 λ + c0 of Â, as (c0, c1, c2) (eq. 7).
    pub c: [f64; 3],
    /// Eigenvalues of Â = A(I − g cᵀ), computed numerically: real first, then +im, then −im.
    pub poles: [Complex<f64>; 3],
    /// The poles that were imposed, for pole placement.
    pub placed: Option<PlacedPoles>,
}

impl Gains {
    /// Build from g: l, c and the eigenvalues of Â; fails when g is not
    /// finite or Â is not stable.
    pub fn from_g(period_s: f64, g: [f64; 3]) -> Result<Self, DesignError> {
        check_period(period_s)?;
        if g.iter().any(|x| !x.is_finite()) {
            return Err(DesignError::NonFiniteGain);
        }
        let t = period_s;
        let a = transition(t);
        let gv = Vector3::from(g);
        let lv = a * gv;
        let l = [lv[0], lv[1], lv[2]];
        let c = [
            -1.0 + l[0] - l[1] * t + l[2] * t * t / 2.0,
            3.0 - 2.0 * l[0] + l[1] * t + l[2] * t * t / 2.0,
            l[0] - 3.0,
        ];
        let a_hat = a * (Matrix3::identity() - gv * Vector3::new(1.0, 0.0, 0.0).transpose());
        let ev = a_hat.complex_eigenvalues();
        let mut poles = [ev[0], ev[1], ev[2]];
        if poles
            .iter()
            .any(|p| !(p.re.is_finite() && p.im.is_finite()))
        {
            return Err(DesignError::NonFiniteGain);
        }
        // Real first (smallest |im|), then the pair with +im before −im.
        poles.sort_by(|x, y| {
            x.im.abs()
                .total_cmp(&y.im.abs())
                .then(y.im.total_cmp(&x.im))
        });
        if poles[1].im < poles[2].im {
            poles.swap(1, 2);
        }
        let max_modulus = poles.iter().map(|p| p.norm()).fold(0.0, f64::max);
        if max_modulus.is_nan() || max_modulus >= 1.0 {
            return Err(DesignError::Unstable { max_modulus });
        }
        Ok(Self {
            period_s,
            g,
            l,
            c,
            poles,
            placed: None,
        })
    }

    /// The largest pole modulus.
    pub fn max_pole_modulus(&self) -> f64 {
        self.poles.iter().map(|p| p.norm()).fold(0.0, f64::max)
    }
}

/// The state transition matrix A of eq. 3.
pub fn transition(period_s: f64) -> Matrix3<f64> {
    let t = period_s;
    Matrix3::new(1.0, t, t * t / 2.0, 0.0, 1.0, t, 0.0, 0.0, 1.0)
}

/// `x` when it is finite and > 0, else the error `invalid(x)`.
fn positive(x: f64, invalid: fn(f64) -> DesignError) -> Result<f64, DesignError> {
    if x.is_finite() && x > 0.0 {
        Ok(x)
    } else {
        Err(invalid(x))
    }
}

fn check_period(period_s: f64) -> Result<f64, DesignError> {
    positive(period_s, DesignError::InvalidPeriod)
}

/// Pole placement, Bellini eqs. 7–10: poles (ρ0, ρ1 e^{±jϕ}) → c → l → g.
pub fn place_poles(spec: &PolePlacement) -> Result<Gains, DesignError> {
    let t = check_period(spec.period_s)?;
    positive(spec.p0, DesignError::InvalidRealPole)?;
    positive(spec.w, DesignError::InvalidPoleModulus)?;
    if !(spec.phi_deg > 0.0 && spec.phi_deg < 90.0) {
        return Err(DesignError::InvalidPoleAngle(spec.phi_deg));
    }
    let phi = spec.phi_deg.to_radians();
    let placed = PlacedPoles {
        rho0: (-spec.p0 * t).exp(),
        rho1: (-spec.w * t * phi.cos()).exp(),
        varphi: spec.w * t * phi.sin(),
    };
    let (rho0, rho1, vp) = (placed.rho0, placed.rho1, placed.varphi);
    // Eq. 8.
    let c2 = -2.0 * rho1 * vp.cos() - rho0;
    let c1 = rho1 * (2.0 * rho0 * vp.cos() + rho1);
    let c0 = -rho0 * rho1 * rho1;
    let mut gains = Gains::from_g(t, gains_of_polynomial([c2, c1, c0], t))?;
    gains.placed = Some(placed);
    Ok(gains)
}

/// The gain vector g of the characteristic polynomial z³ + c2·z² + c1·z + c0
/// (`[c2, c1, c0]`) at period `t`: Bellini eq. 9 (l from c), then eq. 10
/// (g from l).
pub fn gains_of_polynomial([c2, c1, c0]: [f64; 3], t: f64) -> [f64; 3] {
    // Eq. 9.
    let l1 = c2 + 3.0;
    let l2 = (c1 - c0 - 4.0 + 3.0 * l1) / (2.0 * t);
    let l3 = (c1 + c0 - 2.0 + l1) / (t * t);
    // Eq. 10.
    let g3 = l3;
    let g2 = l2 - t * g3;
    let g1 = l1 - t * g2 - g3 * t * t / 2.0;
    [g1, g2, g3]
}

/// The "usual" design: iterate the discrete Riccati equation
/// P̃ = A P̂ Aᵀ + Q, g = P̃c/(cᵀP̃c + r), P̂ = (I − g cᵀ)P̃ from P̂ = Q until
/// every gain changes by less than [`RICCATI_TOLERANCE`] (relative).
pub fn riccati(period_s: f64, q: &RiccatiParams) -> Result<Gains, DesignError> {
    check_period(period_s)?;
    for (name, value) in [
        ("q_theta", q.q_theta),
        ("q_omega", q.q_omega),
        ("q_eps", q.q_eps),
    ] {
        if !(value.is_finite() && value >= 0.0) {
            return Err(DesignError::InvalidNoise { name, value });
        }
    }
    if !(q.r.is_finite() && q.r > 0.0) {
        return Err(DesignError::InvalidNoise {
            name: "r",
            value: q.r,
        });
    }
    let a = transition(period_s);
    let qm = Matrix3::from_diagonal(&Vector3::new(q.q_theta, q.q_omega, q.q_eps));
    let mut p_hat = qm;
    let mut g_old = Vector3::zeros();
    for it in 1..=RICCATI_MAX_ITERATIONS {
        let mut p_tilde = a * p_hat * a.transpose() + qm;
        p_tilde = (p_tilde + p_tilde.transpose()) * 0.5;
        let s = p_tilde[(0, 0)] + q.r;
        let g: Vector3<f64> = p_tilde.column(0) / s;
        if g.iter().any(|x| !x.is_finite()) {
            return Err(DesignError::NonFiniteGain);
        }
        // P̂ = (I − g cᵀ) P̃ = P̃ − g · (first row of P̃).
        p_hat = p_tilde - g * p_tilde.row(0);
        let converged = g
            .iter()
            .zip(g_old.iter())
            .all(|(n, o): (&f64, &f64)| (n - o).abs() <= RICCATI_TOLERANCE * n.abs());
        g_old = g;
        if converged && it > 1 {
            return Gains::from_g(period_s, [g[0], g[1], g[2]]);
        }
    }
    Err(DesignError::RiccatiNotConverged {
        iterations: RICCATI_MAX_ITERATIONS,
    })
}

/// The fixed-point scaling of Bellini §4 (eqs. 12–18).
///
/// θ* = θ/Sθ, ω* = ω/Sω, a* = a/Sa are the paper's 16-bit representations;
/// the prediction coefficients are k1 = 2^-kω, k2 = 2^-(1+ka+kω), k3 = 2^-ka.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedPointScaling {
    /// kω (eq. 16), 0..=30.
    pub k_omega: u32,
    /// ka (eq. 18), with 1 + kω + ka ≤ 31.
    pub k_a: u32,
    /// Sθ = 2π/2^16, rad per LSB (eq. 14).
    pub s_theta: f64,
    /// Sω = 2π/(2^(16+kω) T), rad/s per LSB (eq. 15).
    pub s_omega: f64,
    /// Sa = 2π/(2^(16+kω+ka) T²), rad/s² per LSB (eq. 17).
    pub s_a: f64,
    /// ωmin = Sθ/T, rad/s: one LSB of angle per period.
    pub omega_min: f64,
    /// amin = 2π/(2^(16+kω) T²), rad/s².
    pub a_min: f64,
}

impl FixedPointScaling {
    /// Scale for an axis: validates T, ωmax and amax.
    pub fn new(axis: &AxisConfig) -> Result<Self, DesignError> {
        let t = check_period(axis.period_s)?;
        positive(axis.omega_max, DesignError::InvalidOmegaMax)?;
        positive(axis.accel_max, DesignError::InvalidAccelMax)?;
        let s_theta = TAU / 65536.0;
        let omega_min = s_theta / t;
        let ratio = axis.omega_max / omega_min;
        if !ratio.is_finite() {
            return Err(DesignError::InvalidPeriod(t));
        }
        // int(): floor, so that ωmax* < 2^15 holds for every ratio.
        let k_omega = 14 - ratio.log2().floor() as i64;
        if !(0..=30).contains(&k_omega) {
            return Err(DesignError::SpeedScaleOutOfRange { k_omega });
        }
        let k_omega = k_omega as u32;
        let a_min = TAU / (2f64.powi(16 + k_omega as i32) * t * t);
        let ratio_a = axis.accel_max / a_min;
        if !(ratio_a.is_finite() && ratio_a > 0.0) {
            return Err(DesignError::InvalidAccelMax(axis.accel_max));
        }
        let k_a = 14 - ratio_a.log2().floor() as i64;
        if k_a < 0 || 1 + i64::from(k_omega) + k_a > i64::from(MAX_K2_SHIFT) {
            return Err(DesignError::AccelScaleOutOfRange { k_omega, k_a });
        }
        let k_a = k_a as u32;
        Ok(Self {
            k_omega,
            k_a,
            s_theta,
            s_omega: TAU / (2f64.powi(16 + k_omega as i32) * t),
            s_a: TAU / (2f64.powi((16 + k_omega + k_a) as i32) * t * t),
            omega_min,
            a_min,
        })
    }

    /// Right shift implementing k1 = 2^-kω.
    pub fn k1_shift(&self) -> u32 {
        self.k_omega
    }

    /// Right shift implementing k2 = 2^-(1+ka+kω).
    pub fn k2_shift(&self) -> u32 {
        1 + self.k_a + self.k_omega
    }

    /// Right shift implementing k3 = 2^-ka.
    pub fn k3_shift(&self) -> u32 {
        self.k_a
    }

    /// Eq. 20: g* = (g1, Sθ/Sω·g2, Sθ/Sa·g3).
    pub fn g_star(&self, g: [f64; 3]) -> [f64; 3] {
        [
            g[0],
            self.s_theta / self.s_omega * g[1],
            self.s_theta / self.s_a * g[2],
        ]
    }

    /// The inverse of [`g_star`](Self::g_star): the f64 gain a scaled gain stands for.
    pub fn g_from_star(&self, g_star: [f64; 3]) -> [f64; 3] {
        [
            g_star[0],
            self.s_omega / self.s_theta * g_star[1],
            self.s_a / self.s_theta * g_star[2],
        ]
    }
}

/// A fixed-point gain: `mantissa · 2^-shift`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FixedGain {
    /// 16-bit signed mantissa (2^14 ≤ mantissa ≤ 2^15 − 1 for a valid design).
    pub mantissa: i16,
    /// Right shift, 0..=[`MAX_GAIN_SHIFT`].
    pub shift: u32,
}

impl FixedGain {
    /// Quantise a positive value: the largest shift whose mantissa fits in
    /// i16, mantissa truncated toward zero. `index` (1..=3) names the gain in
    /// the error.
    pub fn quantise(value: f64, index: usize) -> Result<Self, DesignError> {
        let err = DesignError::GainNotRepresentable { index, value };
        if !(value.is_finite() && value > 0.0) {
            return Err(err);
        }
        for shift in (0..=MAX_GAIN_SHIFT).rev() {
            let m = (value * 2f64.powi(shift as i32)).trunc();
            if m <= f64::from(i16::MAX) {
                if m < f64::from(MIN_GAIN_MANTISSA) {
                    return Err(err);
                }
                return Ok(Self {
                    mantissa: m as i16,
                    shift,
                });
            }
        }
        Err(err)
    }

    /// The value represented.
    pub fn value(&self) -> f64 {
        f64::from(self.mantissa) / 2f64.powi(self.shift as i32)
    }
}

/// Quantise g* (eq. 20) into three [`FixedGain`]s.
pub fn fixed_gains(
    g: [f64; 3],
    scaling: &FixedPointScaling,
) -> Result<[FixedGain; 3], DesignError> {
    let gs = scaling.g_star(g);
    Ok([
        FixedGain::quantise(gs[0], 1)?,
        FixedGain::quantise(gs[1], 2)?,
        FixedGain::quantise(gs[2], 3)?,
    ])
}

/// Which design produced the gain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DesignMethod {
    /// Pole placement (eqs. 5–10).
    PolePlacement,
    /// Steady-state Riccati from (Q, r).
    Riccati,
}

impl DesignMethod {
    /// `"pole-placement"` or `"riccati"`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::PolePlacement => "pole-placement",
            Self::Riccati => "riccati",
        }
    }
}

/// Everything both SSLKF banks and the `design` command need for one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SslkfDesign {
    /// The axis.
    pub axis: AxisConfig,
    /// Which design was used.
    pub method: DesignMethod,
    /// The f64 gain, with l, c and poles.
    pub gains: Gains,
    /// Fixed-point scaling.
    pub scaling: FixedPointScaling,
    /// g* of eq. 20.
    pub g_star: [f64; 3],
    /// g* quantised.
    pub g_fixed: [FixedGain; 3],
    /// The f64 gain the fixed-point gains actually implement, with its poles.
    pub gains_fixed: Gains,
}

impl SslkfDesign {
    /// Design for `(params, axis)`: pole placement, or Riccati when `params.riccati` is set.
    pub fn new(params: &SslkfParams, axis: &AxisConfig) -> Result<Self, DesignError> {
        if axis.counts_per_rev == 0 {
            return Err(DesignError::ZeroCountsPerRev);
        }
        let (method, gains) = match &params.riccati {
            Some(q) => (DesignMethod::Riccati, riccati(axis.period_s, q)?),
            None => (
                DesignMethod::PolePlacement,
                place_poles(&PolePlacement {
                    p0: params.p0,
                    w: params.w,
                    phi_deg: params.phi_deg,
                    period_s: axis.period_s,
                })?,
            ),
        };
        let scaling = FixedPointScaling::new(axis)?;
        let g_star = scaling.g_star(gains.g);
        let g_fixed = fixed_gains(gains.g, &scaling)?;
        let gains_fixed = Gains::from_g(
            axis.period_s,
            scaling.g_from_star([g_fixed[0].value(), g_fixed[1].value(), g_fixed[2].value()]),
        )?;
        Ok(Self {
            axis: *axis,
            method,
            gains,
            scaling,
            g_star,
            g_fixed,
            gains_fixed,
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::needless_range_loop)]
    use super::*;
    use core::mem::discriminant;

    const PAPER: PolePlacement = PolePlacement {
        p0: 1000.0,
        w: 1000.0,
        phi_deg: 40.0,
        period_s: 150e-6,
    };

    fn paper_design() -> SslkfDesign {
        SslkfDesign::new(&SslkfParams::default(), &AxisConfig::PAPER_DRIVE).unwrap()
    }

    /// Round to `digits` significant digits.
    fn sig(x: f64, digits: i32) -> f64 {
        let e = x.abs().log10().floor() as i32;
        let f = 10f64.powi(digits - 1 - e);
        (x * f).round() / f
    }

    #[test]
    fn place_poles_paper_gains_work() {
        let sut = place_poles(&PAPER).unwrap();
        // Bellini §5: g1 = 0.31601, g2 = 315.106, g3 = 124212.
        assert_eq!(sig(sut.g[0], 5), 0.31601);
        assert_eq!(sig(sut.g[1], 6), 315.106);
        assert_eq!(sig(sut.g[2], 6), 124212.0);
    }

    #[test]
    fn place_poles_eigenvalues_equal_placed_poles_works() {
        let sut = place_poles(&PAPER).unwrap();
        let t = PAPER.period_s;
        let phi = 40f64.to_radians();
        let rho0 = (-1000.0 * t).exp();
        let rho1 = (-1000.0 * t * phi.cos()).exp();
        let vp = 1000.0 * t * phi.sin();
        let want = [
            Complex::new(rho0, 0.0),
            Complex::new(rho1 * vp.cos(), rho1 * vp.sin()),
            Complex::new(rho1 * vp.cos(), -rho1 * vp.sin()),
        ];
        for (got, want) in sut.poles.iter().zip(want.iter()) {
            assert!((got - want).norm() < 1e-9, "{got} vs {want}");
        }
    }

    #[test]
    fn place_poles_over_a_grid_matches_eigenvalues_works() {
        for &(p0, w, phi, t) in &[
            (100.0, 5000.0, 20.0, 50e-6),
            (5000.0, 100.0, 70.0, 1e-3),
            (300.0, 2000.0, 55.0, 250e-6),
        ] {
            let sut = place_poles(&PolePlacement {
                p0,
                w,
                phi_deg: phi,
                period_s: t,
            })
            .unwrap();
            let want = sut.placed.unwrap().poles();
            for w in want {
                let best = sut
                    .poles
                    .iter()
                    .map(|p| (p - w).norm())
                    .fold(f64::INFINITY, f64::min);
                assert!(best < 1e-9, "pole {w} not found in {:?}", sut.poles);
            }
        }
    }

    #[test]
    fn scaling_paper_shifts_work() {
        let sut = FixedPointScaling::new(&AxisConfig::PAPER_DRIVE).unwrap();
        assert_eq!((sut.k_omega, sut.k_a), (5, 6));
        assert_eq!((sut.k1_shift(), sut.k2_shift(), sut.k3_shift()), (5, 12, 6));
        // Bellini §5: Sω = π/2^20 · 10^6/150, Sa = π/2^26 · 10^12/150².
        let pi = core::f64::consts::PI;
        assert!((sut.s_omega / (pi / 2f64.powi(20) * 1e6 / 150.0) - 1.0).abs() < 1e-12);
        assert!((sut.s_a / (pi / 2f64.powi(26) * 1e12 / 22500.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn design_paper_fixed_gains_work() {
        let sut = paper_design();
        assert_eq!(sig(sut.g_star[0], 5), 0.31601);
        assert_eq!(sig(sut.g_star[1], 5), 1.5125);
        assert_eq!(sig(sut.g_star[2], 5), 5.7237);
        let m: Vec<(i16, u32)> = sut.g_fixed.iter().map(|g| (g.mantissa, g.shift)).collect();
        assert_eq!(m, [(20710, 16), (24780, 14), (23444, 12)]);
        assert!(sut.gains_fixed.max_pole_modulus() < 1.0);
    }

    #[test]
    fn fixed_gain_truncates_and_takes_largest_shift_works() {
        let sut = FixedGain::quantise(0.99999, 1).unwrap();
        assert_eq!((sut.mantissa, sut.shift), (32767, 15));
        let sut = FixedGain::quantise(32767.9, 1).unwrap();
        assert_eq!((sut.mantissa, sut.shift), (32767, 0));
        let sut = FixedGain::quantise(1.0, 1).unwrap();
        assert_eq!((sut.mantissa, sut.shift), (16384, 14));
        assert_eq!(sut.value(), 1.0);
    }

    #[test]
    fn fixed_gain_too_large_fails() {
        assert!(matches!(
            FixedGain::quantise(32768.0, 2),
            Err(DesignError::GainNotRepresentable { index: 2, .. })
        ));
    }

    #[test]
    fn fixed_gain_too_small_fails() {
        assert!(FixedGain::quantise(2f64.powi(-27), 3).is_err());
        assert!(FixedGain::quantise(2f64.powi(-26), 3).is_ok());
    }

    #[test]
    fn fixed_gain_not_positive_fails() {
        for v in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(FixedGain::quantise(v, 1).is_err(), "{v}");
        }
    }

    fn with(f: impl FnOnce(&mut PolePlacement)) -> Result<Gains, DesignError> {
        let mut p = PAPER;
        f(&mut p);
        place_poles(&p)
    }

    const NOT_POSITIVE: &[f64] = &[0.0, -1.0, f64::NAN, f64::INFINITY];

    /// `design` with each invalid value of each parameter (named, with its
    /// values and an error of the kind they must give) fails with that kind.
    fn assert_refused<T: core::fmt::Debug>(
        design: impl Fn(&str, f64) -> Result<T, DesignError>,
        cases: &[(&str, &[f64], DesignError)],
    ) {
        for (name, values, kind) in cases {
            for &v in *values {
                let got = design(name, v);
                let same_kind = |e: &DesignError| discriminant(e) == discriminant(kind);
                assert!(got.as_ref().is_err_and(same_kind), "{name} = {v}: {got:?}");
            }
        }
    }

    #[test]
    fn place_poles_bad_parameter_fails() {
        let design = |name: &str, v| {
            with(|p| match name {
                "period_s" => p.period_s = v,
                "p0" => p.p0 = v,
                "w" => p.w = v,
                _ => p.phi_deg = v,
            })
        };
        let period = &[0.0, -1e-4, f64::NAN, f64::INFINITY];
        let phi = &[0.0, 90.0, -10.0, 120.0, f64::NAN];
        let cases = [
            ("period_s", &period[..], DesignError::InvalidPeriod(0.0)),
            ("p0", NOT_POSITIVE, DesignError::InvalidRealPole(0.0)),
            ("w", NOT_POSITIVE, DesignError::InvalidPoleModulus(0.0)),
            ("phi_deg", phi, DesignError::InvalidPoleAngle(0.0)),
        ];
        assert_refused(design, &cases);
    }

    #[test]
    fn gains_unstable_fails() {
        // g = 0: Â = A, all poles at 1.
        assert!(matches!(
            Gains::from_g(150e-6, [0.0, 0.0, 0.0]),
            Err(DesignError::Unstable { .. })
        ));
        // g1 = 3: a pole far outside the unit circle.
        assert!(matches!(
            Gains::from_g(150e-6, [3.0, 0.0, 0.0]),
            Err(DesignError::Unstable { .. })
        ));
    }

    #[test]
    fn gains_non_finite_fails() {
        assert_eq!(
            Gains::from_g(150e-6, [f64::NAN, 0.0, 0.0]),
            Err(DesignError::NonFiniteGain)
        );
    }

    fn axis_with(f: impl FnOnce(&mut AxisConfig)) -> Result<SslkfDesign, DesignError> {
        let mut a = AxisConfig::PAPER_DRIVE;
        f(&mut a);
        SslkfDesign::new(&SslkfParams::default(), &a)
    }

    #[test]
    fn design_bad_limit_fails() {
        let design = |name: &str, v| {
            axis_with(|a| match name {
                "omega_max" => a.omega_max = v,
                _ => a.accel_max = v,
            })
        };
        let cases = [
            ("omega_max", NOT_POSITIVE, DesignError::InvalidOmegaMax(0.0)),
            ("accel_max", NOT_POSITIVE, DesignError::InvalidAccelMax(0.0)),
        ];
        assert_refused(design, &cases);
    }

    #[test]
    fn design_omega_max_beyond_half_turn_per_period_fails() {
        // π/T is half a turn per period: kω = −1.
        let r = axis_with(|a| a.omega_max = core::f64::consts::PI / a.period_s);
        assert_eq!(r, Err(DesignError::SpeedScaleOutOfRange { k_omega: -1 }));
        // Just below it: kω = 0 is fine (with an amax that fits).
        let r = axis_with(|a| {
            a.omega_max = 0.99 * core::f64::consts::PI / a.period_s;
            a.accel_max = 1e6;
        });
        assert_eq!(r.unwrap().scaling.k_omega, 0);
    }

    #[test]
    fn design_omega_max_tiny_fails() {
        let r = axis_with(|a| a.omega_max = 1e-9);
        assert!(matches!(
            r,
            Err(DesignError::SpeedScaleOutOfRange { k_omega }) if k_omega > 30
        ));
    }

    #[test]
    fn design_accel_max_too_large_fails() {
        let r = axis_with(|a| a.accel_max = 1e9);
        assert!(matches!(
            r,
            Err(DesignError::AccelScaleOutOfRange { k_a, .. }) if k_a < 0
        ));
    }

    #[test]
    fn design_accel_max_tiny_fails() {
        let r = axis_with(|a| a.accel_max = 1e-6);
        assert!(matches!(
            r,
            Err(DesignError::AccelScaleOutOfRange { k_a, .. }) if k_a > 0
        ));
    }

    #[test]
    fn design_zero_counts_per_rev_fails() {
        assert_eq!(
            axis_with(|a| a.counts_per_rev = 0),
            Err(DesignError::ZeroCountsPerRev)
        );
    }

    #[test]
    fn design_gain_not_representable_fails() {
        // T = 1 ms, p0 = w = 5000 rad/s with a small ωmax: g2* = T·2^kω·g2 ≥ 2^15.
        let p = SslkfParams {
            p0: 5000.0,
            w: 5000.0,
            phi_deg: 40.0,
            riccati: None,
        };
        let a = AxisConfig {
            counts_per_rev: 8192,
            period_s: 1e-3,
            omega_max: 0.01,
            accel_max: 1.0,
        };
        assert!(matches!(
            SslkfDesign::new(&p, &a),
            Err(DesignError::GainNotRepresentable { .. })
        ));
    }

    const RIC: RiccatiParams = RiccatiParams {
        q_theta: 0.0,
        q_omega: 0.0,
        q_eps: 1e4,
        r: (TAU / 8192.0) * (TAU / 8192.0) / 12.0,
    };

    #[test]
    fn riccati_bad_noise_fails() {
        for (q, name) in [
            (
                RiccatiParams {
                    q_theta: -1.0,
                    ..RIC
                },
                "q_theta",
            ),
            (
                RiccatiParams {
                    q_omega: f64::NAN,
                    ..RIC
                },
                "q_omega",
            ),
            (
                RiccatiParams {
                    q_eps: f64::INFINITY,
                    ..RIC
                },
                "q_eps",
            ),
            (RiccatiParams { r: 0.0, ..RIC }, "r"),
        ] {
            assert!(
                matches!(riccati(150e-6, &q), Err(DesignError::InvalidNoise { name: n, .. }) if n == name),
                "{name}"
            );
        }
    }

    #[test]
    fn riccati_bad_period_fails() {
        assert!(matches!(
            riccati(0.0, &RIC),
            Err(DesignError::InvalidPeriod(_))
        ));
    }

    #[test]
    fn riccati_zero_q_fails() {
        let q = RiccatiParams {
            q_theta: 0.0,
            q_omega: 0.0,
            q_eps: 0.0,
            r: 1.0,
        };
        assert!(matches!(
            riccati(150e-6, &q),
            Err(DesignError::RiccatiNotConverged { .. } | DesignError::Unstable { .. })
        ));
    }

    /// The steady-state equation, written out with plain arrays (independent
    /// of the nalgebra code under test).
    fn riccati_step(t: f64, q: &RiccatiParams, p: [[f64; 3]; 3]) -> ([[f64; 3]; 3], [f64; 3]) {
        let a = [[1.0, t, t * t / 2.0], [0.0, 1.0, t], [0.0, 0.0, 1.0]];
        let mut ap = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    ap[i][j] += a[i][k] * p[k][j];
                }
            }
        }
        let mut pt = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    pt[i][j] += ap[i][k] * a[j][k];
                }
            }
        }
        pt[0][0] += q.q_theta;
        pt[1][1] += q.q_omega;
        pt[2][2] += q.q_eps;
        let s = pt[0][0] + q.r;
        let g = [pt[0][0] / s, pt[1][0] / s, pt[2][0] / s];
        let mut ph = pt;
        for i in 0..3 {
            for j in 0..3 {
                ph[i][j] = pt[i][j] - g[i] * pt[0][j];
            }
        }
        (ph, g)
    }

    #[test]
    fn riccati_satisfies_steady_state_equation_works() {
        let t = 150e-6;
        let sut = riccati(t, &RIC).unwrap();
        assert!(sut.max_pole_modulus() < 1.0);
        // Independent iteration with plain arrays from P = 0.
        let mut p = [[0.0; 3]; 3];
        let mut g = [0.0; 3];
        for _ in 0..200_000 {
            (p, g) = riccati_step(t, &RIC, p);
        }
        for i in 0..3 {
            assert!(
                (sut.g[i] - g[i]).abs() <= 1e-8 * g[i].abs(),
                "g{} = {} vs {}",
                i + 1,
                sut.g[i],
                g[i]
            );
        }
        // Fixed point: one more step leaves g unchanged.
        let (_, g2) = riccati_step(t, &RIC, p);
        for i in 0..3 {
            assert!((g2[i] - g[i]).abs() <= 1e-12 * g[i].abs());
        }
    }

    #[test]
    fn riccati_poles_fed_to_pole_placement_give_the_same_gain_works() {
        // A stable observable third-order system has exactly one gain per
        // pole set: placing the Riccati design's poles must give its gain.
        let t = 150e-6;
        let sut = riccati(t, &RIC).unwrap();
        let real = sut.poles[0];
        let pair = sut.poles[1];
        assert!(real.im == 0.0 && pair.im > 0.0, "{:?}", sut.poles);
        let p0 = -real.re.ln() / t;
        let sigma = -pair.norm().ln() / t; // w cos φ
        let omega = pair.arg() / t; // w sin φ
        let placed = place_poles(&PolePlacement {
            p0,
            w: sigma.hypot(omega),
            phi_deg: omega.atan2(sigma).to_degrees(),
            period_s: t,
        })
        .unwrap();
        for i in 0..3 {
            assert!(
                (placed.g[i] - sut.g[i]).abs() <= 1e-6 * sut.g[i].abs(),
                "g{}: {} vs {}",
                i + 1,
                placed.g[i],
                sut.g[i]
            );
        }
    }

    #[test]
    fn riccati_design_through_sslkf_design_works() {
        let p = SslkfParams {
            riccati: Some(RIC),
            ..SslkfParams::default()
        };
        let sut = SslkfDesign::new(&p, &AxisConfig::PAPER_DRIVE).unwrap();
        assert_eq!(sut.method, DesignMethod::Riccati);
        assert!(sut.gains_fixed.max_pole_modulus() < 1.0);
    }

    #[test]
    fn design_error_messages_name_the_parameter_works() {
        let cases: [(DesignError, &str); 6] = [
            (DesignError::InvalidPeriod(0.0), "sampling period"),
            (DesignError::InvalidRealPole(0.0), "p0"),
            (DesignError::InvalidPoleModulus(0.0), "w"),
            (DesignError::InvalidPoleAngle(0.0), "phi"),
            (DesignError::InvalidOmegaMax(0.0), "omega_max"),
            (DesignError::ZeroCountsPerRev, "counts per revolution"),
        ];
        for (e, word) in cases {
            assert!(e.to_string().contains(word), "{e}");
        }
    }
}
