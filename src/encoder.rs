//! Motion profiles and the exact quantisation of an incremental encoder.
//!
//! A profile gives the true angle θ(t), speed ω(t) and acceleration α(t) in
//! closed form; the encoder reports `floor(θ(kT) · cpr / 2π)` at each sample
//! instant kT (Wang & Wan eq. 2). Time is computed as `k · T` for every
//! sample, never accumulated, and a count that lands within 10⁻⁹ (relative) of
//! an encoder edge is taken as on the edge, so that floating-point rounding
//! cannot turn an exact 8 into 7.999… (which would shift Wang & Wan's Table 1).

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
    /// The previous sample: (k, count).
    prev: Option<(u64, i64)>,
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
        }
    }

    /// The simulation followed.
    pub fn simulation(&self) -> &Simulation {
        &self.sim
    }

    /// Sample `k` and the exact time of the last edge at or before it (`None`:
    /// no count change since the first sample). Call with k = 0, 1, 2, ...;
    /// after any other `k` only the period ending at `k` is searched.
    pub fn sample(&mut self, k: u64) -> (Sample, Option<f64>) {
        let s = self.sim.sample(k);
        let follows = matches!(self.prev, Some((pk, _)) if pk + 1 == k);
        if k > 0 {
            if !follows {
                self.last_edge_s = None;
            }
            if let Some(t) = self.last_change(k, s.count) {
                self.last_edge_s = Some(t);
            }
        }
        self.prev = Some((k, s.count));
        (s, self.last_edge_s)
    }

    /// Sample `k` and the edge age a capture unit reports, ns (`u32::MAX`: not known).
    /// Without a capture clock every age is not known, and no edge is searched
    /// for (the search is most of a sample's cost: up to 16 + 60 profile
    /// evaluations; at t ≈ 1 s the bisection ends after 35 halvings: see
    /// `cargo bench --bench edges -- source`).
    pub fn next(&mut self, k: u64) -> (Sample, u32) {
        if self.clock_hz == 0.0 {
            (self.last_edge_s, self.prev) = (None, None);
            return (self.sim.sample(k), u32::MAX);
        }
        let (s, edge) = self.sample(k);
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
        let at = |t: f64| quantise(self.sim.profile.state(t).theta, self.sim.counts_per_rev);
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
}
