//! What the component decides each period, without HAL or iceoryx2: unit
//! conversion, which answers are fresh, when the link is up, when a server's
//! estimates disagree with the counts. `main.rs` wires it to pins and ports.

use core::f64::consts::TAU;

use encoder_estimator::filter::count_step;
use encoder_estimator::ipc::abi::{
    AxisEstimate, EDGE_AGE_UNKNOWN, EstimateHeader, axis_status, frame_flags,
};

/// Axis status bits that make `<name>.N.valid` false.
pub const INVALID_AXIS: u32 =
    axis_status::STALE | axis_status::COUNT_JUMP | axis_status::SATURATED | axis_status::REINIT;
/// Frame flags that make every axis invalid.
pub const INVALID_FRAME: u32 = frame_flags::STALE | frame_flags::REJECTED;

/// Radians ↔ user units of one axis: `counts_per_rev` counts per turn,
/// `position_scale` counts per user unit (LinuxCNC's `position-scale`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Units {
    units_per_rad: f64,
}

impl Units {
    pub fn new(counts_per_rev: u32, position_scale: f64) -> Self {
        Self {
            units_per_rad: f64::from(counts_per_rev) / (TAU * position_scale),
        }
    }

    /// rad (or rad/s, rad/s²) → user units (/s, /s²).
    pub fn user_units(&self, rad: f64) -> f64 {
        rad * self.units_per_rad
    }

    /// user units/s² → rad/s² (for ă); 0 for NaN or infinity (the server would flag it).
    pub fn accel_to_rad(&self, units: f64) -> f32 {
        let rad = units / self.units_per_rad;
        if rad.is_finite() { rad as f32 } else { 0.0 }
    }
}

/// The output pins' values of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AxisOut {
    pub position: f64,
    pub velocity: f64,
    pub acceleration: f64,
    pub status: u32,
    pub valid: bool,
}

/// One axis's pins from the server's estimate.
pub fn axis_out(units: &Units, e: &AxisEstimate, frame_flags: u32, fresh: bool) -> AxisOut {
    AxisOut {
        position: units.user_units(e.position),
        velocity: units.user_units(f64::from(e.velocity)),
        acceleration: units.user_units(f64::from(e.acceleration)),
        status: e.status,
        valid: fresh && e.status & INVALID_AXIS == 0 && frame_flags & INVALID_FRAME == 0,
    }
}

/// Reads a count and its edge age written together by a realtime component in
/// another thread (linuxcnc/hal/edge_age.comp), whose sequence (`sample-seq`,
/// netted to `edge-seq`) is odd while it writes and even after: a pair read
/// between two equal even values belongs together. An unconnected `edge-seq`
/// stays 0, so the first read is taken. After 100 torn reads (a writer stuck
/// mid-write) the count is still a sample, its age is unknown.
pub fn read_consistent(
    mut seq: impl FnMut() -> u32,
    mut pair: impl FnMut() -> (i32, u32),
) -> (i32, u32) {
    use std::sync::atomic::{Ordering, fence};
    let mut last = (0, EDGE_AGE_UNKNOWN);
    // The writer holds the odd value for well under a microsecond.
    for _ in 0..100 {
        let before = seq();
        fence(Ordering::Acquire);
        last = pair();
        fence(Ordering::Acquire);
        if before & 1 == 0 && seq() == before {
            return last;
        }
        std::hint::spin_loop();
    }
    (last.0, EDGE_AGE_UNKNOWN)
}

/// Whether the server answers: the newest answer is for a frame sampled less
/// than `timeout_ns` ago.
#[derive(Debug, Clone)]
pub struct Link {
    timeout_ns: u64,
    newest_answered_ns: Option<u64>,
    newest_sequence: Option<u64>,
}

/// What to do with an estimate frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Answer {
    /// The answer to the frame just sent.
    OnTime,
    /// The answer to an earlier frame, newer than the last one used.
    Late,
    /// Older than (or the same as) one already used, or from another source's frame: ignore.
    Stale,
}

impl Link {
    pub fn new(timeout_ns: u64) -> Self {
        Self {
            timeout_ns,
            newest_answered_ns: None,
            newest_sequence: None,
        }
    }

    /// Classifies an answer to our frame `sent` (sequence) and records it if used.
    /// `sent_time_ns` is the sample time of `sent`; the header carries the sample
    /// time of the frame it answers (hold frames carry the server's clock: not ours).
    pub fn take(&mut self, header: &EstimateHeader, sent: u64, sent_time_ns: u64) -> Answer {
        if header.flags & frame_flags::STALE != 0 || header.sequence > sent {
            return Answer::Stale;
        }
        if self.newest_sequence.is_some_and(|s| header.sequence <= s) {
            return Answer::Stale;
        }
        // An answer far older than the timeout is not ours to trust (a restarted bridge's
        // frames, or a server catching up).
        if sent_time_ns.saturating_sub(header.sample_time_ns) > self.timeout_ns {
            return Answer::Stale;
        }
        self.newest_sequence = Some(header.sequence);
        self.newest_answered_ns = Some(header.sample_time_ns);
        if header.sequence == sent {
            Answer::OnTime
        } else {
            Answer::Late
        }
    }

    /// Whether answers are fresh at `now_ns`.
    pub fn connected(&self, now_ns: u64) -> bool {
        self.newest_answered_ns
            .is_some_and(|t| now_ns.saturating_sub(t) <= self.timeout_ns)
    }

    /// The sequence of the newest answer used.
    pub fn newest_sequence(&self) -> Option<u64> {
        self.newest_sequence
    }

    /// Forget every answer (a mismatched server): disconnected until a good one.
    pub fn drop_answers(&mut self) {
        self.newest_answered_ns = None;
    }
}

/// Checks, while an axis turns, that the server's speed agrees with the counts:
/// over a window of frames, Σ v̂·T must match the counts' own travel. A server
/// with another period (or counts/rev) than this component scales every speed
/// by the ratio; the filter's lag changes the sum by only lag × Δspeed.
///
/// It judges the answers it has: each on-time answer adds the travel since the
/// previously answered frame and v̂ × the periods between them (a Riemann sum
/// of the speed over the answered frames), so misses in between only thin the
/// sum out; a gap of more than [`MAX_GAP`](Self::MAX_GAP) periods starts the
/// chain again (issue 37: restarting the window at every miss turned the check
/// off at any miss rate above about one in the window's length).
#[derive(Debug, Clone)]
pub struct Agreement {
    window: u32,
    period_s: f64,
    rad_per_count: Vec<f64>,
    frames: u32,
    estimated_rad: Vec<f64>,
    counted: Vec<i64>,
    last_count: Vec<i32>,
    last_sequence: Option<u64>,
}

/// A window's verdict.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Not enough frames or travel yet.
    Undecided,
    /// Speeds match the counts within 25 %.
    Agrees,
    /// Σ v̂·T / travel on this axis: the period or counts/rev differ by about this factor.
    Disagrees { axis: usize, ratio: f64 },
}

impl Agreement {
    /// Travel needed on an axis before it is judged, counts.
    pub const MIN_TRAVEL: i64 = 200;
    /// The longest run of periods between two answers that still adds to the
    /// sums (beyond it, the speed may have changed too much in between).
    pub const MAX_GAP: u64 = 20;

    /// `window`: answers judged per verdict.
    pub fn new(counts_per_rev: &[u32], period_s: f64, window: u32) -> Self {
        let n = counts_per_rev.len();
        Self {
            window,
            period_s,
            rad_per_count: counts_per_rev.iter().map(|&c| TAU / f64::from(c)).collect(),
            frames: 0,
            estimated_rad: vec![0.0; n],
            counted: vec![0; n],
            last_count: vec![0; n],
            last_sequence: None,
        }
    }

    /// An on-time answer to frame `sequence`, which carried `counts`.
    pub fn add(&mut self, sequence: u64, counts: &[i32], estimates: &[AxisEstimate]) -> Verdict {
        let periods = self
            .last_sequence
            .map(|last| sequence.wrapping_sub(last))
            .filter(|p| (1..=Self::MAX_GAP).contains(p));
        let follows = periods.is_some();
        for (i, (&c, e)) in counts.iter().zip(estimates).enumerate() {
            let delta = count_step(&mut self.last_count[i], c);
            if let Some(p) = periods {
                self.counted[i] += i64::from(delta);
                self.estimated_rad[i] += f64::from(e.velocity) * self.period_s * p as f64;
            }
        }
        self.last_sequence = Some(sequence);
        if !follows {
            return Verdict::Undecided;
        }
        self.frames += 1;
        if self.frames < self.window {
            return Verdict::Undecided;
        }
        let mut verdict = Verdict::Undecided;
        for i in 0..self.counted.len() {
            if self.counted[i].abs() >= Self::MIN_TRAVEL {
                let ratio =
                    self.estimated_rad[i] / (self.counted[i] as f64 * self.rad_per_count[i]);
                if !(0.8..=1.25).contains(&ratio) {
                    verdict = Verdict::Disagrees { axis: i, ratio };
                    break;
                }
                verdict = Verdict::Agrees;
            }
        }
        self.frames = 0;
        self.estimated_rad.fill(0.0);
        self.counted.fill(0);
        verdict
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units_are_position_scale_units_works() {
        // 400 counts/rev, position-scale 400: revolutions.
        let u = Units::new(400, 400.0);
        assert!((u.user_units(TAU) - 1.0).abs() < 1e-12);
        // position-scale 100 counts per mm: 4 mm per revolution.
        let u = Units::new(400, 100.0);
        assert!((u.user_units(TAU) - 4.0).abs() < 1e-12);
        assert!((f64::from(u.accel_to_rad(4.0)) - TAU).abs() < 1e-5);
        assert_eq!(u.accel_to_rad(f64::NAN), 0.0);
        // A negative scale reverses the direction, as in LinuxCNC.
        assert!(Units::new(400, -400.0).user_units(1.0) < 0.0);
    }

    #[test]
    fn valid_needs_fresh_and_clean_status_works() {
        let u = Units::new(400, 400.0);
        let e = AxisEstimate {
            position: TAU,
            velocity: TAU as f32,
            ..AxisEstimate::default()
        };
        let out = axis_out(&u, &e, 0, true);
        assert!(out.valid);
        assert!((out.velocity - 1.0).abs() < 1e-6);
        assert!(!axis_out(&u, &e, 0, false).valid);
        assert!(!axis_out(&u, &e, frame_flags::REJECTED, true).valid);
        for bit in [
            axis_status::STALE,
            axis_status::COUNT_JUMP,
            axis_status::SATURATED,
            axis_status::REINIT,
        ] {
            let e = AxisEstimate { status: bit, ..e };
            assert!(!axis_out(&u, &e, 0, true).valid, "{bit}");
        }
        let e = AxisEstimate {
            status: axis_status::GAP,
            ..e
        };
        assert!(
            axis_out(&u, &e, 0, true).valid,
            "a gap predicted through is still valid"
        );
    }

    #[test]
    fn read_consistent_rereads_a_torn_pair_works() {
        use std::cell::Cell;
        // Unconnected edge-seq (0): one read.
        let reads = Cell::new(0);
        let got = read_consistent(
            || 0,
            || {
                reads.set(reads.get() + 1);
                (5, 700)
            },
        );
        assert_eq!((got, reads.get()), ((5, 700), 1));

        // The writer is mid-write (odd) at the first read (seq is not looked at
        // again), writes again between the second read's two looks at seq, then
        // rests: the third pair is taken.
        let seqs = [3u32, 4, 6, 6, 6];
        let pairs = [(1, 10), (2, 20), (3, 30)];
        let (s, p) = (Cell::new(0), Cell::new(0));
        let got = read_consistent(
            || {
                s.set(s.get() + 1);
                seqs[s.get() - 1]
            },
            || {
                p.set(p.get() + 1);
                pairs[p.get() - 1]
            },
        );
        assert_eq!(got, (3, 30));
        assert_eq!((s.get(), p.get()), (5, 3));

        // Never consistent: the count, with the age unknown.
        let n = Cell::new(0u32);
        let got = read_consistent(
            || {
                n.set(n.get() + 1);
                n.get()
            },
            || (9, 123),
        );
        assert_eq!(got, (9, EDGE_AGE_UNKNOWN));
    }

    fn header(sequence: u64, sample_time_ns: u64) -> EstimateHeader {
        EstimateHeader {
            sequence,
            sample_time_ns,
            ..EstimateHeader::default()
        }
    }

    #[test]
    fn link_takes_newer_answers_and_times_out_works() {
        let ms = 1_000_000;
        let mut sut = Link::new(20 * ms);
        assert!(!sut.connected(0));
        assert_eq!(sut.take(&header(5, 5 * ms), 5, 5 * ms), Answer::OnTime);
        assert!(sut.connected(6 * ms));
        assert_eq!(
            sut.take(&header(5, 5 * ms), 6, 6 * ms),
            Answer::Stale,
            "same answer twice"
        );
        assert_eq!(sut.take(&header(7, 7 * ms), 8, 8 * ms), Answer::Late);
        assert_eq!(
            sut.take(&header(9, 9 * ms), 8, 8 * ms),
            Answer::Stale,
            "not sent yet"
        );
        let hold = EstimateHeader {
            flags: frame_flags::STALE,
            ..header(8, 8 * ms)
        };
        assert_eq!(sut.take(&hold, 8, 8 * ms), Answer::Stale);
        assert!(sut.connected(27 * ms));
        assert!(!sut.connected(28 * ms));
        assert_eq!(
            sut.take(&header(10, 10 * ms), 100, 100 * ms),
            Answer::Stale,
            "too old"
        );
        sut.drop_answers();
        assert!(!sut.connected(8 * ms));
    }

    fn est(velocity: f32) -> AxisEstimate {
        AxisEstimate {
            velocity,
            ..AxisEstimate::default()
        }
    }

    #[test]
    fn agreement_spots_a_period_mismatch_works() {
        // 400 counts/rev at 1 ms; the axis turns at 2 rev/s = 0.8 counts/period.
        let mut sut = Agreement::new(&[400], 1e-3, 500);
        let run = |sut: &mut Agreement, from: u64, speed_factor: f64| {
            let mut verdict = Verdict::Undecided;
            for k in from..from + 501 {
                let count = (k as f64 * 0.8).floor() as i32;
                let v = (2.0 * TAU * speed_factor) as f32;
                verdict = sut.add(k, &[count], &[est(v)]);
            }
            verdict
        };
        assert_eq!(run(&mut sut, 0, 1.0), Verdict::Agrees);
        // A server at 150 µs reads the same counts per frame as 1/0.15 times the speed.
        match run(&mut sut, 1000, 1.0 / 0.15) {
            Verdict::Disagrees { axis: 0, ratio } => assert!((ratio - 6.67).abs() < 0.1, "{ratio}"),
            v => panic!("{v:?}"),
        }
        // Standing still decides nothing.
        let mut still = Agreement::new(&[400], 1e-3, 10);
        for k in 0..20 {
            assert_eq!(still.add(k, &[7], &[est(0.0)]), Verdict::Undecided);
        }
    }

    /// Issue 37: a component at 400 counts/rev attached to a server at 4 000,
    /// the encoder at 2 rev/s, missing one period in 2 to 400 (unanswered, or
    /// skipped): the window of 2 000 frames restarted at every miss and never
    /// decided, so the wrong speeds (0.1 ×) went on the pins as valid. Judged
    /// across the misses, it decides within one window's worth of answers.
    #[test]
    fn agreement_decides_whatever_the_miss_rate_works() {
        for miss_every in [2u64, 7, 50, 400] {
            let mut sut = Agreement::new(&[400], 1e-3, 2000);
            // What the server says: counts/4000 per period, i.e. a tenth.
            let v = (2.0 * TAU * 0.1) as f32;
            let mut verdict = None;
            let mut answered = 0u32;
            for k in 0..20_000u64 {
                if k % miss_every == miss_every - 1 {
                    continue;
                }
                answered += 1;
                let count = (k as f64 * 0.8).floor() as i32;
                match sut.add(k, &[count], &[est(v)]) {
                    Verdict::Undecided => {}
                    v => {
                        verdict = Some(v);
                        break;
                    }
                }
            }
            match verdict {
                Some(Verdict::Disagrees { axis: 0, ratio }) => {
                    assert!((ratio - 0.1).abs() < 0.01, "1 in {miss_every}: {ratio}")
                }
                v => panic!("1 in {miss_every}: {v:?} after {answered} answers"),
            }
            // Every answer but the first is judged: one window's worth.
            assert_eq!(answered, 2001, "1 in {miss_every}");
        }
    }
}
