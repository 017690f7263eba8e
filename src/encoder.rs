//! Motion profiles and the exact quantisation of an incremental encoder.
//!
//! A profile gives the true angle θ(t), speed ω(t) and acceleration α(t) in
//! closed form; the encoder reports `floor(θ(kT) · cpr / 2π)` at each sample
//! instant kT (Wang & Wan eq. 2). Time is computed as `k · T` for every
//! sample, never accumulated, and a count that lands within 10⁻⁹ (relative) of
//! an encoder edge is taken as on the edge, so that floating-point rounding
//! cannot turn an exact 8 into 7.999… (which would shift Wang & Wan's Table 1).

use crate::test_rng::TestRng;
use core::f64::consts::TAU;

/// The components of [`Profile::IrregularSine`]: (fraction of the amplitude,
/// multiple of the base frequency). The amplitudes sum to 1, so |ω| never
/// exceeds the amplitude; the frequencies are not harmonics of each other,
/// so the waveform does not repeat within a base period.
pub const IRREGULAR_SINE: [(f64, f64); 3] = [(0.6, 1.0), (0.3, 2.3), (0.1, 5.7)];

/// True motion at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotionState {
    /// Angle, rad.
    pub theta: f64,
    /// Speed, rad/s.
    pub omega: f64,
    /// Acceleration, rad/s².
    pub alpha: f64,
}

/// A motion profile, starting at θ = 0 at t = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Profile {
    /// Constant speed ω (rad/s).
    Constant {
        /// Speed, rad/s.
        omega: f64,
    },
    /// Constant acceleration from rest.
    Ramp {
        /// Acceleration, rad/s².
        accel: f64,
    },
    /// Accelerate at `accel` to `omega`, hold for `hold_s`, decelerate at `accel` to rest, stay.
    Trapezoid {
        /// Acceleration magnitude, rad/s² (> 0).
        accel: f64,
        /// Plateau speed, rad/s.
        omega: f64,
        /// Plateau duration, s.
        hold_s: f64,
    },
    /// ω(t) = `omega_amp` · sin(2π `freq_hz` t).
    Sine {
        /// Speed amplitude, rad/s.
        omega_amp: f64,
        /// Frequency, Hz (> 0).
        freq_hz: f64,
    },
    /// Wang & Wan Fig. 5's "irregularly sinusoidal" speed: a sum of three
    /// sines of different frequency and amplitude,
    /// ω(t) = `omega_amp` · Σ aᵢ·sin(2π mᵢ `freq_hz` t) with (aᵢ, mᵢ) from
    /// [`IRREGULAR_SINE`] = (0.6, 1), (0.3, 2.3), (0.1, 5.7).
    IrregularSine {
        /// Speed amplitude (bound of |ω|), rad/s.
        omega_amp: f64,
        /// Base frequency, Hz (> 0).
        freq_hz: f64,
    },
    /// ω = 0 before `t_step`, `omega` after (α is reported as 0: the impulse is not sampled).
    Step {
        /// Speed after the step, rad/s.
        omega: f64,
        /// Time of the step, s.
        t_step: f64,
    },
    /// Piecewise-constant acceleration: speed moves linearly from `omega0`
    /// to `omega1` between `t0` and `t1` (Wang & Wan's 96 → 420 r/min run).
    SpeedChange {
        /// Initial speed, rad/s.
        omega0: f64,
        /// Final speed, rad/s.
        omega1: f64,
        /// Start of the change, s.
        t0: f64,
        /// End of the change, s (> t0).
        t1: f64,
    },
}

/// [`Profile::Trapezoid`] at time `t`: accelerate at |`accel`| to `omega`,
/// hold it `hold_s`, decelerate as fast to rest.
fn trapezoid(accel: f64, omega: f64, hold_s: f64, t: f64) -> MotionState {
    let a = accel.abs() * omega.signum();
    let t1 = if accel == 0.0 { 0.0 } else { (omega / a).abs() };
    let th1 = 0.5 * a * t1 * t1;
    let t2 = t1 + hold_s.max(0.0);
    let th2 = th1 + omega * (t2 - t1);
    let t3 = t2 + t1;
    if t < t1 {
        MotionState {
            theta: 0.5 * a * t * t,
            omega: a * t,
            alpha: a,
        }
    } else if t < t2 {
        MotionState {
            theta: th1 + omega * (t - t1),
            omega,
            alpha: 0.0,
        }
    } else if t < t3 {
        let d = t - t2;
        MotionState {
            theta: th2 + omega * d - 0.5 * a * d * d,
            omega: omega - a * d,
            alpha: -a,
        }
    } else {
        MotionState {
            theta: th2 + 0.5 * omega * t1,
            omega: 0.0,
            alpha: 0.0,
        }
    }
}

/// [`Profile::SpeedChange`] at time `t`: `omega0`, a constant acceleration
/// from `t0` to `t1`, then `omega1`.
fn speed_change(omega0: f64, omega1: f64, t0: f64, t1: f64, t: f64) -> MotionState {
    let a = (omega1 - omega0) / (t1 - t0);
    if t < t0 {
        MotionState {
            theta: omega0 * t,
            omega: omega0,
            alpha: 0.0,
        }
    } else if t < t1 {
        let d = t - t0;
        MotionState {
            theta: omega0 * t + 0.5 * a * d * d,
            omega: omega0 + a * d,
            alpha: a,
        }
    } else {
        let d = t1 - t0;
        MotionState {
            theta: omega0 * t1 + 0.5 * a * d * d + omega1 * (t - t1),
            omega: omega1,
            alpha: 0.0,
        }
    }
}

impl Profile {
    /// The true motion at time `t` (s, ≥ 0).
    pub fn state(&self, t: f64) -> MotionState {
        match *self {
            Profile::Constant { omega } => MotionState {
                theta: omega * t,
                omega,
                alpha: 0.0,
            },
            Profile::Ramp { accel } => MotionState {
                theta: 0.5 * accel * t * t,
                omega: accel * t,
                alpha: accel,
            },
            Profile::Trapezoid {
                accel,
                omega,
                hold_s,
            } => trapezoid(accel, omega, hold_s, t),
            Profile::Sine { omega_amp, freq_hz } => {
                let w = TAU * freq_hz;
                MotionState {
                    theta: omega_amp * (1.0 - (w * t).cos()) / w,
                    omega: omega_amp * (w * t).sin(),
                    alpha: omega_amp * w * (w * t).cos(),
                }
            }
            Profile::IrregularSine { omega_amp, freq_hz } => {
                let mut s = MotionState::default();
                for (a, m) in IRREGULAR_SINE {
                    let w = TAU * freq_hz * m;
                    let amp = omega_amp * a;
                    s.theta += amp * (1.0 - (w * t).cos()) / w;
                    s.omega += amp * (w * t).sin();
                    s.alpha += amp * w * (w * t).cos();
                }
                s
            }
            Profile::Step { omega, t_step } => MotionState {
                theta: omega * (t - t_step).max(0.0),
                omega: if t >= t_step { omega } else { 0.0 },
                alpha: 0.0,
            },
            Profile::SpeedChange {
                omega0,
                omega1,
                t0,
                t1,
            } => speed_change(omega0, omega1, t0, t1, t),
        }
    }

    /// The largest |ω| the profile reaches in `[0, duration_s]` (sampled finely for the sine).
    pub fn max_speed(&self, duration_s: f64) -> f64 {
        match *self {
            Profile::Constant { omega } => omega.abs(),
            Profile::Ramp { accel } => (accel * duration_s).abs(),
            Profile::Trapezoid { accel, omega, .. } => omega.abs().min(accel.abs() * duration_s),
            Profile::Sine { omega_amp, freq_hz } => {
                if duration_s * freq_hz >= 0.25 {
                    omega_amp.abs()
                } else {
                    (omega_amp * (TAU * freq_hz * duration_s).sin()).abs()
                }
            }
            // The sum of the amplitudes: a bound, reached or nearly so in a
            // few base periods.
            Profile::IrregularSine { omega_amp, .. } => omega_amp.abs(),
            Profile::Step { omega, t_step } => {
                if duration_s >= t_step {
                    omega.abs()
                } else {
                    0.0
                }
            }
            Profile::SpeedChange { omega0, omega1, .. } => omega0.abs().max(omega1.abs()),
        }
    }
}

/// Quantise an angle to the encoder count: `floor(θ · cpr / 2π)`, with values
/// within 10⁻⁹ (relative) of an edge taken as on it.
///
/// ```
/// use encoder_estimator::encoder::quantise;
/// // 96 r/min, 10000 counts/rev, t = 500 µs: exactly 8 counts, not 7.
/// let theta = 96.0 / 60.0 * core::f64::consts::TAU * 500e-6;
/// assert_eq!(quantise(theta, 10_000), 8);
/// ```
pub fn quantise(theta: f64, counts_per_rev: u32) -> i64 {
    let x = theta / TAU * f64::from(counts_per_rev);
    let nearest = x.round();
    if (x - nearest).abs() <= 1e-9 * nearest.abs().max(1.0) {
        nearest as i64
    } else {
        x.floor() as i64
    }
}

/// One sample of a simulated encoder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Sample index (0 is the initial instant).
    pub k: u64,
    /// Time kT, s.
    pub t: f64,
    /// True motion at kT.
    pub truth: MotionState,
    /// Accumulated count at kT (unwrapped; the wire carries it as a wrapping i32).
    pub count: i64,
}

/// A simulated encoder following a profile, sampled every `period_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Simulation {
    /// The motion.
    pub profile: Profile,
    /// Counts per revolution.
    pub counts_per_rev: u32,
    /// Sampling period, s.
    pub period_s: f64,
}

impl Simulation {
    /// Sample `k` (time `k · period_s`).
    pub fn sample(&self, k: u64) -> Sample {
        let t = k as f64 * self.period_s;
        let truth = self.profile.state(t);
        Sample {
            k,
            t,
            truth,
            count: quantise(truth.theta, self.counts_per_rev),
        }
    }

    /// Samples `0..=n`.
    pub fn samples(&self, n: u64) -> impl Iterator<Item = Sample> + '_ {
        (0..=n).map(move |k| self.sample(k))
    }
}

/// How a real incremental encoder places its edges (all zero: the ideal
/// encoder [`quantise`] models, whose four edges per line sit exactly a
/// quarter line apart).
///
/// A line (4 counts, 360 electrical degrees) has four edges: A rises at 0°,
/// B rises at 90° + `phase_deg`, A falls at 180° + `duty_deg`, B falls at
/// 270° + `phase_deg` + `duty_deg` (both channels high for 180° + `duty_deg`).
/// The four offsets, in counts, are taken about their mean, so the encoder's
/// zero is the ideal one's on average. `eccentricity_lines` adds a
/// once-per-revolution error to every edge, `ε · sin(2π · edge / counts_per_rev)`
/// lines (a disc mounted off-centre). `jitter_ns` is the RMS of a Gaussian
/// error of each reported edge time (the count changes at the true edge).
/// `missing_ppm` and `extra_ppm`: per million edges crossed, a count the
/// decoder loses or counts twice (a glitch on a line), a lasting error of one
/// count from then on, as a real decoder's would be.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EncoderErrors {
    /// A/B phase error, electrical degrees (B's edges late by it).
    pub phase_deg: f64,
    /// Duty-cycle error, electrical degrees (falling edges late by it).
    pub duty_deg: f64,
    /// Once-per-revolution edge position error, fraction of a line (amplitude).
    pub eccentricity_lines: f64,
    /// RMS edge-time jitter, ns.
    pub jitter_ns: f64,
    /// Lost counts per million edges crossed.
    pub missing_ppm: f64,
    /// Doubled counts per million edges crossed.
    pub extra_ppm: f64,
}

/// Which value of [`EncoderErrors`] is out of its range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncoderErrorField {
    /// `phase_deg`.
    Phase,
    /// `duty_deg`.
    Duty,
    /// `phase_deg + duty_deg`.
    PhasePlusDuty,
    /// `eccentricity_lines`.
    Eccentricity,
    /// `jitter_ns`.
    Jitter,
    /// `missing_ppm`.
    Missing,
    /// `extra_ppm`.
    Extra,
}

impl EncoderErrorField {
    /// The value's name in plain words.
    pub fn name(self) -> &'static str {
        match self {
            Self::Phase => "phase error",
            Self::Duty => "duty error",
            Self::PhasePlusDuty => "phase + duty error",
            Self::Eccentricity => "eccentricity",
            Self::Jitter => "edge jitter",
            Self::Missing => "missing edges",
            Self::Extra => "extra edges",
        }
    }
}

/// A value of [`EncoderErrors`] out of its range: which, what it was, and
/// the range it must be in.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderErrorsInvalid {
    /// The value out of range.
    pub field: EncoderErrorField,
    /// What it was.
    pub value: f64,
    /// The range it must be in, in words.
    pub why: &'static str,
}

impl core::fmt::Display for EncoderErrorsInvalid {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{} {}: {}", self.field.name(), self.value, self.why)
    }
}

impl std::error::Error for EncoderErrorsInvalid {}

impl EncoderErrors {
    /// The ideal encoder.
    pub const IDEAL: Self = Self {
        phase_deg: 0.0,
        duty_deg: 0.0,
        eccentricity_lines: 0.0,
        jitter_ns: 0.0,
        missing_ppm: 0.0,
        extra_ppm: 0.0,
    };

    /// Whether every error is zero.
    pub fn is_ideal(&self) -> bool {
        *self == Self::IDEAL
    }

    /// Checks the ranges in which edges stay in order: |phase|, |duty| and
    /// |phase + duty| below 90° (an edge may not pass its neighbour),
    /// eccentricity in [0, 1) line, jitter in [0, 10⁹) ns, the rates in
    /// [0, 10⁶] per million.
    pub fn validate(&self) -> Result<(), EncoderErrorsInvalid> {
        use EncoderErrorField as F;
        let bad = |field, value, why| Err(EncoderErrorsInvalid { field, value, why });
        const DEGREES: &str = "must be within ±90 electrical degrees";
        for (field, v) in [(F::Phase, self.phase_deg), (F::Duty, self.duty_deg)] {
            if !(v.is_finite() && v.abs() < 90.0) {
                return bad(field, v, DEGREES);
            }
        }
        let sum = self.phase_deg + self.duty_deg;
        if sum.abs() >= 90.0 {
            return bad(F::PhasePlusDuty, sum, DEGREES);
        }
        let e = self.eccentricity_lines;
        if !(e.is_finite() && (0.0..1.0).contains(&e)) {
            return bad(F::Eccentricity, e, "must be in [0, 1) line");
        }
        let j = self.jitter_ns;
        if !(j.is_finite() && (0.0..1e9).contains(&j)) {
            return bad(F::Jitter, j, "must be in [0, 1e9) ns");
        }
        for (field, v) in [(F::Missing, self.missing_ppm), (F::Extra, self.extra_ppm)] {
            if !(v.is_finite() && (0.0..=1e6).contains(&v)) {
                return bad(field, v, "must be in [0, 1e6] per million");
            }
        }
        Ok(())
    }

    /// The offset of edge `b` (the one between counts b−1 and b) from its
    /// ideal place, counts.
    pub fn edge_offset(&self, b: i64, counts_per_rev: u32) -> f64 {
        let o = [
            0.0,
            self.phase_deg,
            self.duty_deg,
            self.phase_deg + self.duty_deg,
        ];
        let mean = (self.phase_deg + self.duty_deg) / 2.0;
        let quarter = (o[b.rem_euclid(4) as usize] - mean) / 90.0;
        let ecc = if self.eccentricity_lines == 0.0 {
            0.0
        } else {
            let turn = b.rem_euclid(i64::from(counts_per_rev)) as f64 / f64::from(counts_per_rev);
            4.0 * self.eccentricity_lines * (TAU * turn).sin()
        };
        quarter + ecc
    }

    /// The count of this encoder at angle `theta`: the last edge at or
    /// before it ([`quantise`] for the ideal encoder; lost and doubled counts
    /// are the tracker's, not a function of the angle).
    pub fn quantise(&self, theta: f64, counts_per_rev: u32) -> i64 {
        let n = quantise(theta, counts_per_rev);
        if self.phase_deg == 0.0 && self.duty_deg == 0.0 && self.eccentricity_lines == 0.0 {
            return n;
        }
        let x = theta / TAU * f64::from(counts_per_rev);
        let at = |b: i64| b as f64 + self.edge_offset(b, counts_per_rev);
        // Edges stay in order (validate), and move at most 4 + 1 counts: a few steps.
        let mut c = n;
        while at(c + 1) <= x {
            c += 1;
        }
        while at(c) > x {
            c -= 1;
        }
        c
    }
}

/// Sub-intervals of a period searched for the last count change (an excursion
/// that leaves and re-enters a count within one of them is not seen).
pub const EDGE_SEARCH_STEPS: u32 = 16;

/// Bisection steps that locate an edge inside a sub-interval (to 2^-60 of it,
/// or to two adjacent doubles, which comes first from t ≈ 60 ns on at
/// T = 150 µs).
const EDGE_BISECTION_STEPS: u32 = 60;

/// Edge times of a simulated encoder: for each sample, the instant of the
/// last count change at or before it, found from the profile, and its age as
/// an edge-capture unit (TI eQEP capture, Mesa hostmot2 timestamps, timer
/// input capture) clocked at `clock_mhz` reports it.
///
/// The last edge inside period `(k−1)T, kT]` is found by checking the count
/// at [`EDGE_SEARCH_STEPS`] sub-instants from the end backwards and bisecting
/// the last sub-interval in which it changed, so it is exact (to 2^-60 of
/// the sub-interval) for any profile that crosses an edge at most once per
/// sub-interval. A period without a change keeps the previous edge.
///
/// The capture unit shares the sampling clock: the sample instant is a
/// clock tick, the edge is latched at the first tick at or after it, so the
/// reported age is `floor((kT − t_edge) · f)` ticks (0 ≤ true − reported < 1
/// tick), converted to ns and rounded. No edge yet, a clock of 0 MHz (a
/// source without edge capture) or an age beyond `u32::MAX − 1` ns is
/// reported as `u32::MAX` (the wire's "not known").
///
/// ```
/// use encoder_estimator::encoder::{EdgeTracker, Profile, Simulation};
/// // One count (of 8192 per turn) every 10 periods of 150 µs.
/// let omega = core::f64::consts::TAU / 8192.0 / 1.5e-3;
/// let sim = Simulation { profile: Profile::Constant { omega }, counts_per_rev: 8192, period_s: 150e-6 };
/// let mut sut = EdgeTracker::new(sim, 10.0);
/// let ages: Vec<u32> = (0..=12).map(|k| sut.next(k).1).collect();
/// assert_eq!(ages[9], u32::MAX); // no edge yet: the first is at 1.5 ms = sample 10
/// assert_eq!(&ages[10..], &[0, 150_000, 300_000]);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeTracker {
    sim: Simulation,
    clock_hz: f64,
    /// Exact time of the last edge so far.
    last_edge_s: Option<f64>,
    /// The previous sample: (k, count of the encoder's edges, no slips).
    prev: Option<(u64, i64)>,
    /// The encoder's edge placement ([`EncoderErrors::IDEAL`] by default).
    errors: EncoderErrors,
    /// The last edge's time as the capture unit saw it (with jitter).
    reported_edge_s: Option<f64>,
    /// Counts lost (−) or doubled (+) by the decoder so far.
    slip: i64,
    /// The generator of the jitter and slips (deterministic per seed).
    rng: TestRng,
}

impl EdgeTracker {
    /// Follow `sim` with a capture clock of `clock_mhz` MHz (0: no edge times).
    pub fn new(sim: Simulation, clock_mhz: f64) -> Self {
        let clock_hz = if clock_mhz.is_finite() && clock_mhz > 0.0 {
            clock_mhz * 1e6
        } else {
            0.0
        };
        Self {
            sim,
            clock_hz,
            last_edge_s: None,
            prev: None,
            errors: EncoderErrors::IDEAL,
            reported_edge_s: None,
            slip: 0,
            rng: TestRng::new(0x9E37_79B9_7F4A_7C15),
        }
    }

    /// Follow `sim` on a real encoder: its edges placed by `errors` (checked
    /// with [`EncoderErrors::validate`]), its jitter and slips drawn from a
    /// generator started at `seed` (the same seed, the same run).
    pub fn with_errors(
        sim: Simulation,
        clock_mhz: f64,
        errors: EncoderErrors,
        seed: u64,
    ) -> Result<Self, EncoderErrorsInvalid> {
        errors.validate()?;
        let mut sut = Self::new(sim, clock_mhz);
        sut.errors = errors;
        sut.rng = TestRng::new(seed);
        Ok(sut)
    }

    /// Uniform in (0, 1).
    fn uniform(&mut self) -> f64 {
        ((self.rng.next() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// The count slips of `crossed` edges crossed in direction `dir` (±1).
    fn slips(&mut self, crossed: u64, dir: i64) -> i64 {
        let (miss, extra) = (self.errors.missing_ppm * 1e-6, self.errors.extra_ppm * 1e-6);
        if miss == 0.0 && extra == 0.0 {
            return 0;
        }
        let mut slip = 0;
        for _ in 0..crossed.min(1 << 16) {
            let u = self.uniform();
            if u < miss {
                slip -= dir;
            } else if u < miss + extra {
                slip += dir;
            }
        }
        slip
    }

    /// A Gaussian draw of the edge-time jitter, s.
    fn jitter_s(&mut self) -> f64 {
        if self.errors.jitter_ns == 0.0 {
            return 0.0;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        self.errors.jitter_ns * 1e-9 * (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
    }

    /// The simulation followed.
    pub fn simulation(&self) -> &Simulation {
        &self.sim
    }

    /// Sample `k` and the exact time of the last edge at or before it (`None`:
    /// no count change since the first sample). Call with k = 0, 1, 2, ...;
    /// after any other `k` only the period ending at `k` is searched.
    /// On a real encoder ([`EdgeTracker::with_errors`]) the count is that
    /// encoder's, with its slips, and the edge time the true one (without
    /// jitter: [`EdgeTracker::next`] reports the jittered one).
    pub fn sample(&mut self, k: u64) -> (Sample, Option<f64>) {
        let mut s = self.sim.sample(k);
        if !self.errors.is_ideal() {
            s.count = self.errors.quantise(s.truth.theta, self.sim.counts_per_rev);
        }
        let follows = matches!(self.prev, Some((pk, _)) if pk + 1 == k);
        if k > 0 {
            if !follows {
                self.last_edge_s = None;
                self.reported_edge_s = None;
            }
            if let Some(t) = self.last_change(k, s.count) {
                self.last_edge_s = Some(t);
                let jitter = self.jitter_s();
                self.reported_edge_s = Some(t + jitter);
            }
            if let Some((_, pc)) = self.prev.filter(|_| follows) {
                let moved = s.count - pc;
                self.slip += self.slips(moved.unsigned_abs(), moved.signum());
            }
        }
        self.prev = Some((k, s.count));
        s.count += self.slip;
        (s, self.last_edge_s)
    }

    /// Sample `k` and the edge age a capture unit reports, ns (`u32::MAX`: not known).
    /// Without a capture clock every age is not known, and no edge is searched
    /// for (the search is most of a sample's cost: up to 16 + 60 profile
    /// evaluations; at t ≈ 1 s the bisection ends after 35 halvings: see
    /// `cargo bench --bench edges -- source`).
    pub fn next(&mut self, k: u64) -> (Sample, u32) {
        if self.clock_hz == 0.0 && self.errors.is_ideal() {
            (self.last_edge_s, self.prev) = (None, None);
            return (self.sim.sample(k), u32::MAX);
        }
        let (s, _) = self.sample(k);
        // The jittered edge is never reported after the sample that sees it.
        let edge = self.reported_edge_s.map(|t| t.min(s.t));
        (s, self.age_ns(s.t, edge))
    }

    /// The reported age of an edge at `edge_s` seen from the sample at `t_s`.
    pub fn age_ns(&self, t_s: f64, edge_s: Option<f64>) -> u32 {
        let Some(edge) = edge_s else {
            return u32::MAX;
        };
        if self.clock_hz == 0.0 {
            return u32::MAX;
        }
        // A tiny tolerance so that an edge exactly on a tick is not pushed a tick late by rounding.
        let ticks = ((t_s - edge).max(0.0) * self.clock_hz + 1e-6).floor();
        let ns = (ticks * 1e9 / self.clock_hz).round();
        if ns < f64::from(u32::MAX) {
            ns as u32
        } else {
            u32::MAX
        }
    }

    /// The last instant in ((k−1)T, kT] at which the count became `count`, if it changed there.
    fn last_change(&self, k: u64, count: i64) -> Option<f64> {
        let t1 = k as f64 * self.sim.period_s;
        let t0 = (k - 1) as f64 * self.sim.period_s;
        let at = |t: f64| {
            self.errors
                .quantise(self.sim.profile.state(t).theta, self.sim.counts_per_rev)
        };
        let steps = EDGE_SEARCH_STEPS;
        let sub = |j: u32| t0 + (t1 - t0) * f64::from(j) / f64::from(steps);
        // From the end backwards: the last sub-instant whose count differs.
        let j = (0..steps).rev().find(|&j| at(sub(j)) != count)?;
        let (mut lo, mut hi) = (sub(j), sub(j + 1));
        for _ in 0..EDGE_BISECTION_STEPS {
            let mid = 0.5 * (lo + hi);
            // lo and hi are adjacent doubles: every further step would
            // compute this mid again and change neither (the same result,
            // after 35 of the 60 steps at t ≈ 1 s).
            if mid == lo || mid == hi {
                break;
            }
            if at(mid) == count {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        Some(hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's drive: 8192 counts/rev, T = 150 µs; `PAPER_Q` rad per count.
    const PAPER_T: f64 = 150e-6;
    const PAPER_Q: f64 = TAU / 8192.0;

    fn paper_drive(profile: Profile) -> Simulation {
        Simulation {
            profile,
            counts_per_rev: 8192,
            period_s: PAPER_T,
        }
    }

    /// Wang & Wan, Table 1: 96 r/min, 2500 lines × 4, T = 100 µs.
    #[test]
    fn table1_counts_are_exact() {
        let sut = Simulation {
            profile: Profile::Constant {
                omega: 96.0 * TAU / 60.0,
            },
            counts_per_rev: 10_000,
            period_s: 100e-6,
        };
        let counts: Vec<i64> = (1..=10).map(|k| sut.sample(k).count).collect();
        assert_eq!(counts, [1, 3, 4, 6, 8, 9, 11, 12, 14, 16]);
    }

    #[test]
    fn profiles_are_consistent_derivatives() {
        // θ' = ω and ω' = α, checked by central differences away from phase edges.
        let profiles = [
            Profile::Constant { omega: 3.0 },
            Profile::Ramp { accel: 1000.0 },
            Profile::Trapezoid {
                accel: 1000.0,
                omega: 100.0,
                hold_s: 0.05,
            },
            Profile::Sine {
                omega_amp: 62.8,
                freq_hz: 1.0,
            },
            Profile::IrregularSine {
                omega_amp: 62.8,
                freq_hz: 1.0,
            },
            Profile::SpeedChange {
                omega0: 10.0,
                omega1: 44.0,
                t0: 0.01,
                t1: 0.05,
            },
        ];
        let h = 1e-6;
        for p in profiles {
            for t in [0.003, 0.037, 0.07, 0.121, 0.2] {
                let d_theta = (p.state(t + h).theta - p.state(t - h).theta) / (2.0 * h);
                let d_omega = (p.state(t + h).omega - p.state(t - h).omega) / (2.0 * h);
                let s = p.state(t);
                assert!(
                    (d_theta - s.omega).abs() < 1e-4 * (1.0 + s.omega.abs()),
                    "{p:?} at {t}"
                );
                assert!(
                    (d_omega - s.alpha).abs() < 1e-3 * (1.0 + s.alpha.abs()),
                    "{p:?} at {t}"
                );
            }
        }
    }

    #[test]
    fn trapezoid_returns_to_rest() {
        let sut = Profile::Trapezoid {
            accel: 1000.0,
            omega: 100.0,
            hold_s: 0.1,
        };
        let end = sut.state(1.0);
        assert_eq!(end.omega, 0.0);
        // 2 × ½·a·t1² + ω·hold with t1 = 0.1 s.
        assert!((end.theta - (10.0 + 10.0)).abs() < 1e-9);
    }

    /// Edge instants from the closed form θ(t_e) = n·2π/cpr, computed here.
    #[test]
    fn edge_times_match_the_closed_form_works() {
        let (q, t) = (PAPER_Q, PAPER_T);
        // Constant speed 1.1 counts per period from θ0 = 0: edge n at n·q/ω.
        let omega = 1.1 * q / t;
        let mut sut = EdgeTracker::new(paper_drive(Profile::Constant { omega }), 0.0);
        for k in 0..2000u64 {
            let (s, edge) = sut.sample(k);
            if s.count == 0 {
                assert_eq!(edge, None);
                continue;
            }
            let want = s.count as f64 * q / omega;
            let got = edge.unwrap();
            // `quantise` takes angles within 1e-9 (relative) of an edge as on it.
            let tol = 1e-9 * s.count as f64 * q / omega + 1e-15;
            assert!((got - want).abs() <= tol, "k {k}: {got} vs {want}");
            assert!(got <= s.t + 1e-15 && got > s.t - t / 1.1 - 1e-12);
        }
        // Ramp from rest: edge n at sqrt(2·n·q/a).
        let a = 1000.0;
        let mut sut = EdgeTracker::new(paper_drive(Profile::Ramp { accel: a }), 0.0);
        for k in 0..700u64 {
            let (s, edge) = sut.sample(k);
            if s.count > 0 {
                let want = (2.0 * s.count as f64 * q / a).sqrt();
                let tol = 1e-9 * s.count as f64 * q / (a * want) + 1e-15;
                assert!((edge.unwrap() - want).abs() <= tol, "k {k}");
            }
        }
    }

    /// The search stops its bisection once the bracket is two adjacent
    /// doubles: the edge is the one all 60 halvings give, bit for bit.
    #[test]
    fn edge_search_ends_where_sixty_halvings_would_works() {
        let full = |sim: &Simulation, k: u64, count: i64| -> Option<f64> {
            let (t0, t1) = ((k - 1) as f64 * sim.period_s, k as f64 * sim.period_s);
            let at = |t: f64| quantise(sim.profile.state(t).theta, sim.counts_per_rev);
            let n = f64::from(EDGE_SEARCH_STEPS);
            let sub = |j: u32| t0 + (t1 - t0) * f64::from(j) / n;
            let j = (0..EDGE_SEARCH_STEPS)
                .rev()
                .find(|&j| at(sub(j)) != count)?;
            let (mut lo, mut hi) = (sub(j), sub(j + 1));
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if at(mid) == count {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            Some(hi)
        };
        let w = TAU * 600.0 / 60.0;
        for (profile, from) in [
            (
                Profile::IrregularSine {
                    omega_amp: w,
                    freq_hz: 3.0,
                },
                0,
            ),
            (Profile::Ramp { accel: 1000.0 }, 0),
            (
                Profile::Constant {
                    omega: 0.3 * PAPER_Q / PAPER_T,
                },
                0,
            ),
            // Late in a long run (t ≈ 1 h): fewer halvings are left to do.
            (
                Profile::Constant {
                    omega: 2.7 * PAPER_Q / PAPER_T,
                },
                24_000_000,
            ),
        ] {
            let sim = paper_drive(profile);
            let mut sut = EdgeTracker::new(sim, 0.0);
            let mut edges = 0;
            for k in from..from + 3000 {
                let (s, edge) = sut.sample(k);
                if k == from {
                    continue;
                }
                if let Some(want) = full(&sim, k, s.count) {
                    assert_eq!(
                        edge.map(f64::to_bits),
                        Some(want.to_bits()),
                        "{profile:?} k {k}"
                    );
                    edges += 1;
                }
            }
            assert!(edges > 100, "{profile:?}: {edges} edges");
        }
    }

    #[test]
    fn edge_age_is_quantised_to_the_capture_clock_works() {
        let omega = 0.37 * PAPER_Q / PAPER_T;
        let sim = paper_drive(Profile::Constant { omega });
        let mut exact = EdgeTracker::new(sim, 0.0);
        let mut sut = EdgeTracker::new(sim, 10.0);
        let mut none = EdgeTracker::new(sim, 0.0);
        for k in 0..3000u64 {
            let (s, edge) = exact.sample(k);
            let (_, age) = sut.next(k);
            assert_eq!(none.next(k).1, u32::MAX, "clock 0 reports no edge times");
            let Some(edge) = edge else {
                assert_eq!(age, u32::MAX);
                continue;
            };
            let true_ns = (s.t - edge) * 1e9;
            // 10 MHz: a multiple of 100 ns, at most one tick below the truth.
            assert_eq!(age % 100, 0, "k {k}");
            let diff = true_ns - f64::from(age);
            assert!((-1e-3..100.0 + 1e-3).contains(&diff), "k {k}: {diff}");
        }
    }

    #[test]
    fn edge_of_a_reversal_is_the_last_crossing_works() {
        // Sine: forward then back through the same edges; the last edge before
        // each sample must be a change *into* the sample's count.
        let cpr = 1000u32;
        let sim = Simulation {
            profile: Profile::Sine {
                omega_amp: 2.0,
                freq_hz: 5.0,
            },
            counts_per_rev: cpr,
            period_s: 1e-3,
        };
        let mut sut = EdgeTracker::new(sim, 0.0);
        for k in 0..400u64 {
            let (s, edge) = sut.sample(k);
            if let Some(te) = edge {
                let eps = 1e-9;
                assert_eq!(quantise(sim.profile.state(te + eps).theta, cpr), s.count);
                assert_ne!(quantise(sim.profile.state(te - eps).theta, cpr), s.count);
            }
        }
    }

    #[test]
    fn quantise_floors_below_an_edge() {
        assert_eq!(quantise(TAU * 0.99995 / 10_000.0, 10_000), 0);
        assert_eq!(quantise(-TAU * 0.5 / 10_000.0, 10_000), -1);
    }

    #[test]
    fn irregular_sine_is_the_documented_sum() {
        // ω(0.1 s) at A = 1, f = 1 Hz: 0.6·sin(0.2π) + 0.3·sin(0.46π) + 0.1·sin(1.14π),
        // evaluated apart (Python math.sin): 0.352671 + 0.297634 − 0.042578 = 0.607728.
        let sut = Profile::IrregularSine {
            omega_amp: 1.0,
            freq_hz: 1.0,
        };
        assert!((sut.state(0.1).omega - 0.607_728).abs() < 1e-6);
        let start = sut.state(0.0);
        assert_eq!((start.theta, start.omega), (0.0, 0.0));
        // α(0) = 2π·(0.6·1 + 0.3·2.3 + 0.1·5.7) = 2π·1.86.
        assert!((start.alpha - TAU * 1.86).abs() < 1e-12);
        assert_eq!(sut.max_speed(1.0), 1.0);
    }

    /// The edges a tracker reports at a constant speed fine enough for one
    /// edge per period at most: (the count after it, its true time).
    fn edge_times(errors: EncoderErrors, omega: f64, cpr: u32, n: u64) -> Vec<(i64, f64)> {
        let sim = Simulation {
            profile: Profile::Constant { omega },
            counts_per_rev: cpr,
            period_s: 1e-5,
        };
        let mut sut = EdgeTracker::with_errors(sim, 10.0, errors, 1).unwrap();
        let mut out: Vec<(i64, f64)> = Vec::new();
        for k in 0..=n {
            let (s, edge) = sut.sample(k);
            if let Some(t) = edge {
                if out.last().is_none_or(|&(c, _)| c != s.count) {
                    out.push((s.count, t));
                }
            }
        }
        out
    }

    #[test]
    fn ideal_errors_are_the_ideal_tracker_works() {
        let sim = paper_drive(Profile::Sine {
            omega_amp: 40.0,
            freq_hz: 3.0,
        });
        let mut ideal = EdgeTracker::new(sim, 10.0);
        let mut sut = EdgeTracker::with_errors(sim, 10.0, EncoderErrors::IDEAL, 7).unwrap();
        for k in 0..5000 {
            assert_eq!(ideal.next(k), sut.next(k), "sample {k}");
        }
    }

    #[test]
    fn phase_and_duty_errors_move_the_quarter_edges_works() {
        // φ = 10°, δ = 6°: within a line the edges sit at 0°, 100°, 186°, 286°
        // (independently: A rises at 0, B at 90 + φ, A falls at 180 + δ, B at
        // 270 + φ + δ), so the intervals between consecutive edges are 100,
        // 86, 100 and 74 electrical degrees, and every fourth edge is a whole
        // line (360°) after its own kind.
        let errors = EncoderErrors {
            phase_deg: 10.0,
            duty_deg: 6.0,
            ..EncoderErrors::IDEAL
        };
        let cpr = 400;
        let omega = 2.0; // rad/s: 127 counts/s, an edge per 787 periods of 10 µs
        let deg_s = TAU / f64::from(cpr) / 4.0 / 90.0 / omega * 4.0; // s per electrical degree
        let edges = edge_times(errors, omega, cpr, 200_000);
        assert!(edges.len() > 200, "{} edges", edges.len());
        for w in edges.windows(5) {
            let (c, t) = w[0];
            let expect = match c.rem_euclid(4) {
                0 => 100.0, // the next edge is B's rise (count 1)
                1 => 86.0,
                2 => 100.0,
                _ => 74.0,
            };
            let got = (w[1].1 - t) / deg_s;
            assert!(
                (got - expect).abs() < 0.01,
                "edge after count {c}: {got}° not {expect}°"
            );
            let line = (w[4].1 - t) / deg_s;
            assert!(
                (line - 360.0).abs() < 0.01,
                "a line from count {c}: {line}°"
            );
        }
    }

    #[test]
    fn eccentricity_is_once_per_revolution_works() {
        let errors = EncoderErrors {
            eccentricity_lines: 0.1,
            ..EncoderErrors::IDEAL
        };
        let cpr = 1000;
        // 0.1 line = 0.4 count at a quarter and three quarters of a turn, 0 at 0 and a half.
        for (b, expect) in [(0, 0.0), (250, 0.4), (500, 0.0), (750, -0.4), (1250, 0.4)] {
            let got = errors.edge_offset(b, cpr);
            assert!((got - expect).abs() < 1e-12, "edge {b}: {got}");
        }
        // The count follows the moved edge: edge 250 sits at 250.4 counts.
        let theta = |x: f64| x / f64::from(cpr) * TAU;
        assert_eq!(errors.quantise(theta(250.3), cpr), 249);
        assert_eq!(errors.quantise(theta(250.5), cpr), 250);
    }

    /// Constant `omega` on 8192 counts/rev sampled every 1 ms.
    fn constant_1ms(omega: f64) -> Simulation {
        Simulation {
            profile: Profile::Constant { omega },
            counts_per_rev: 8192,
            period_s: 1e-3,
        }
    }

    #[test]
    fn jitter_moves_the_reported_edge_by_its_rms_works() {
        let omega = 30.0;
        let sim = constant_1ms(omega);
        let errors = EncoderErrors {
            jitter_ns: 200.0,
            ..EncoderErrors::IDEAL
        };
        let mut ideal = EdgeTracker::new(sim, 1000.0);
        let mut sut = EdgeTracker::with_errors(sim, 1000.0, errors, 3).unwrap();
        let mut d2 = 0.0;
        let n = 20_000;
        for k in 0..n {
            let ((s0, a0), (s1, a1)) = (ideal.next(k), sut.next(k));
            assert_eq!(s0.count, s1.count, "jitter moves the time, not the count");
            if k > 0 {
                let d = f64::from(a1) - f64::from(a0);
                d2 += d * d;
            }
        }
        let rms = (d2 / (n - 1) as f64).sqrt();
        // 1 GHz capture: the RMS of the age differences is the jitter's.
        assert!((rms - 200.0).abs() < 10.0, "RMS {rms} ns");
    }

    #[test]
    fn missing_and_extra_edges_slip_the_count_works() {
        let omega = 100.0;
        let sim = constant_1ms(omega);
        let run = |errors: EncoderErrors| {
            let mut sut = EdgeTracker::with_errors(sim, 10.0, errors, 5).unwrap();
            let got = (0..=1000).map(|k| sut.next(k).0.count).last().unwrap();
            (got, sim.sample(1000).count)
        };
        let all_lost = EncoderErrors {
            missing_ppm: 1e6,
            ..EncoderErrors::IDEAL
        };
        let mut sut = EdgeTracker::with_errors(sim, 10.0, all_lost, 5).unwrap();
        assert!(
            (0..1000).all(|k| sut.next(k).0.count == 0),
            "every edge lost: the count stays"
        );
        let (got, ideal) = run(EncoderErrors {
            extra_ppm: 1e6,
            ..EncoderErrors::IDEAL
        });
        assert_eq!(got, 2 * ideal, "every edge doubled");
        // 1000 per million over the 130 000 edges of 1 s: about 130 lost (Poisson, ±5σ).
        let (got, ideal) = run(EncoderErrors {
            missing_ppm: 1000.0,
            ..EncoderErrors::IDEAL
        });
        let lost = ideal - got;
        let mean = ideal as f64 * 1e-3;
        assert!(
            (lost as f64 - mean).abs() < 5.0 * mean.sqrt(),
            "{lost} lost of {ideal}, expected ≈ {mean}"
        );
    }

    #[test]
    fn out_of_range_errors_are_refused_by_name_works() {
        for (e, name) in [
            (
                EncoderErrors {
                    phase_deg: 90.0,
                    ..EncoderErrors::IDEAL
                },
                "phase error",
            ),
            (
                EncoderErrors {
                    duty_deg: f64::NAN,
                    ..EncoderErrors::IDEAL
                },
                "duty error",
            ),
            (
                EncoderErrors {
                    phase_deg: 50.0,
                    duty_deg: 45.0,
                    ..EncoderErrors::IDEAL
                },
                "phase + duty",
            ),
            (
                EncoderErrors {
                    eccentricity_lines: 1.0,
                    ..EncoderErrors::IDEAL
                },
                "eccentricity",
            ),
            (
                EncoderErrors {
                    jitter_ns: -1.0,
                    ..EncoderErrors::IDEAL
                },
                "edge jitter",
            ),
            (
                EncoderErrors {
                    missing_ppm: 2e6,
                    ..EncoderErrors::IDEAL
                },
                "missing edges",
            ),
            (
                EncoderErrors {
                    extra_ppm: -1.0,
                    ..EncoderErrors::IDEAL
                },
                "extra edges",
            ),
        ] {
            let err = e.validate().unwrap_err().to_string();
            assert!(err.starts_with(name), "{err}");
        }
        assert!(
            EncoderErrors {
                phase_deg: -45.0,
                duty_deg: 44.0,
                ..EncoderErrors::IDEAL
            }
            .validate()
            .is_ok()
        );
    }
}
