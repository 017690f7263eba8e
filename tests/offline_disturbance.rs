//! Disturbances offline: `FrameProcessor` driven by exact simulated frames
//! (`encoder::EdgeTracker`), every estimate judged against the true motion.
//! Gaps at constant speed (issue 21 item 1), position continuity across every
//! re-initialisation but RESET (item 2), and the 9 × 9 live-swap matrix (item 3).

use core::f64::consts::TAU;
use encoder_estimator::config::AxisSetup;
use encoder_estimator::encoder::{EdgeTracker, Profile, Simulation};
use encoder_estimator::filter::{AxisConfig, FilterSpec};
use encoder_estimator::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, SampleHeader, axis_status, frame_flags, sample_flags,
};
use encoder_estimator::rt::frame::{FrameProcessor, Outcome, Retune};

use crate::util::KINDS;

const PERIOD_S: f64 = 1e-3;
const PERIOD_NS: u64 = 1_000_000;

fn axis() -> AxisConfig {
    AxisConfig {
        period_s: PERIOD_S,
        ..AxisConfig::PAPER_DRIVE
    }
}

fn rpm(r: f64) -> f64 {
    r * TAU / 60.0
}

/// A source of exact frames: one encoder simulation per axis (with edge
/// times at 100 MHz), sampled at `k·T`, counts offset by `offset` (so that an
/// i32 wrap can be put anywhere) and sent as wrapping i32.
struct Source {
    tracks: Vec<EdgeTracker>,
    offset: i64,
}

/// One frame's samples and the true motion at it.
struct Frame {
    samples: Vec<AxisSample>,
    /// (θ, ω) per axis, θ including the count offset.
    truth: Vec<(f64, f64)>,
}

impl Source {
    fn new(profiles: &[Profile], offset: i64) -> Self {
        let tracks = profiles
            .iter()
            .map(|&profile| {
                EdgeTracker::new(
                    Simulation {
                        profile,
                        counts_per_rev: axis().counts_per_rev,
                        period_s: PERIOD_S,
                    },
                    100.0,
                )
            })
            .collect();
        Self { tracks, offset }
    }

    /// Frame `k` (call for every k in order, sent or not: the edge capture
    /// runs whether the frame reaches the server or not).
    fn frame(&mut self, k: u64) -> Frame {
        let rpc = axis().rad_per_count();
        let mut samples = Vec::new();
        let mut truth = Vec::new();
        for t in &mut self.tracks {
            let (s, age) = t.next(k);
            let count = s.count + self.offset;
            samples.push(AxisSample {
                count: count as i32,
                expected_accel: 0.0,
                edge_age_ns: age,
                reserved: 0,
            });
            truth.push((s.truth.theta + self.offset as f64 * rpc, s.truth.omega));
        }
        Frame { samples, truth }
    }
}

fn header(sequence: u64, time_ns: u64, axes: usize, flags: u32) -> SampleHeader {
    SampleHeader {
        sequence,
        sample_time_ns: time_ns,
        axis_count: axes as u32,
        flags,
        abi_version: ABI_VERSION,
        reserved: 0,
    }
}

fn processor(n: usize, spec: &str) -> FrameProcessor {
    let axes = AxisSetup::uniform(n, axis(), &FilterSpec::parse(spec).unwrap());
    FrameProcessor::new(&axes).unwrap()
}

/// The four axes of the issue: 600, 900, 1200 and 1500 r/min, constant.
fn constant_profiles() -> Vec<Profile> {
    [600.0, 900.0, 1200.0, 1500.0]
        .iter()
        .map(|&r| Profile::Constant { omega: rpm(r) })
        .collect()
}

/// Worst |ω̂ − ω| over the axes of one frame.
fn speed_error(est: &[AxisEstimate], truth: &[(f64, f64)]) -> f64 {
    est.iter()
        .zip(truth)
        .map(|(e, t)| (f64::from(e.velocity) - t.1).abs())
        .fold(0.0, f64::max)
}

/// Worst |θ̂ − θ| over the axes of one frame, in counts.
fn position_error_counts(est: &[AxisEstimate], truth: &[(f64, f64)]) -> f64 {
    let rpc = axis().rad_per_count();
    est.iter()
        .zip(truth)
        .map(|(e, t)| (e.position - t.0).abs() / rpc)
        .fold(0.0, f64::max)
}

/// Settling frames before anything is judged.
const SETTLE: u64 = 2000;
/// Frames of steady state measured.
const STEADY: u64 = 2000;
/// Frames judged after a disturbance.
const AFTER: u64 = 50;

/// The steady-state worst speed error of `spec` at constant speed, and the
/// worst speed error in the [`AFTER`] frames after a gap of `k` frames.
fn gap_run(spec: &str, k: u64) -> (f64, f64, u32) {
    let mut src = Source::new(&constant_profiles(), 0);
    let mut sut = processor(4, spec);
    let mut steady: f64 = 0.0;
    let mut after: f64 = 0.0;
    let mut flags_seen = 0;
    let gap_at = SETTLE + STEADY;
    let mut seq = 0;
    for f in 0..gap_at + k + AFTER + 1 {
        let frame = src.frame(f);
        if (gap_at + 1..=gap_at + k).contains(&f) {
            continue;
        }
        let out = sut.process(&header(f, f * PERIOD_NS, 4, 0), &frame.samples);
        seq = f;
        if let Outcome::Updated { flags } = out {
            if f > gap_at {
                flags_seen |= flags;
            }
        }
        let err = speed_error(sut.estimates(), &frame.truth);
        if (SETTLE..gap_at).contains(&f) {
            steady = steady.max(err);
        } else if f > gap_at {
            after = after.max(err);
        }
    }
    assert_eq!(seq, gap_at + k + AFTER);
    (steady, after, flags_seen)
}

#[test]
fn gap_at_constant_speed_is_predicted_through_every_kind_works() {
    for spec in KINDS {
        for k in [1u64, 3, 10, 37, 200, 999] {
            let (steady, after, flags) = gap_run(spec, k);
            eprintln!("{spec:>16} k={k:>4}: steady {steady:.3} after {after:.3} rad/s");
            assert_eq!(flags & frame_flags::REINIT, 0, "{spec} k={k}");
            assert_ne!(flags & frame_flags::GAP, 0, "{spec} k={k}");
            assert_eq!(flags & frame_flags::TIME_MISMATCH, 0, "{spec} k={k}");
            assert!(
                steady > 0.0,
                "{spec}: no steady-state error measured (NaN?)"
            );
            assert!(
                after <= 2.0 * steady,
                "{spec} k={k}: {after} rad/s after the gap, steady state {steady}"
            );
        }
    }
}

/// Count offset that puts the i32 wrap of the fastest axis inside the run:
/// the wire counts start 60 000 counts below `i32::MAX`.
const NEAR_WRAP: i64 = i32::MAX as i64 - 60_000;

/// The re-initialisations a source does not ask for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reinit {
    GapBeyondLimit,
    SequenceBack,
    NewSource,
}

/// Frames judged after a re-initialisation.
const REINIT_WINDOW: u64 = 300;
/// Consecutive frames inside the band that count as back in it (as in `disturbance.rs`).
const BACK_FRAMES: u64 = 50;

/// What a re-initialisation did, against the true motion.
#[derive(Debug)]
struct ReinitRow {
    /// Position error at the re-initialising frame, counts (worst axis).
    at: f64,
    /// Worst position error over it and the [`REINIT_WINDOW`] frames after, counts.
    pos_max: f64,
    /// Worst speed error over the same frames, rad/s.
    spd_max: f64,
    /// Worst steady-state speed error before it (the band), rad/s.
    band: f64,
    /// Frames from the re-initialising one until [`BACK_FRAMES`] consecutive
    /// frames have every axis's speed error within the band.
    back: Option<u64>,
    flags: u32,
}

/// One re-initialisation of `how` after 1000 frames (the wire counts near
/// the i32 wrap), then [`REINIT_WINDOW`] frames of the same motion.
fn reinit_run(spec: &str, how: Reinit) -> ReinitRow {
    let mut src = Source::new(&constant_profiles(), NEAR_WRAP);
    let mut sut = processor(4, spec);
    let mut seq = 0u64;
    let mut k = 0u64;
    let mut band: f64 = 0.0;
    // 1500 r/min is 204.8 counts per period: past the wrap after ~300 frames.
    while k < 1000 {
        let f = src.frame(k);
        sut.process(&header(seq, k * PERIOD_NS, 4, 0), &f.samples);
        if k >= 500 {
            band = band.max(speed_error(sut.estimates(), &f.truth));
        }
        (seq, k) = (seq + 1, k + 1);
    }
    match how {
        Reinit::GapBeyondLimit => {
            for _ in 0..1500 {
                src.frame(k);
                (seq, k) = (seq + 1, k + 1);
            }
        }
        Reinit::SequenceBack => seq = 1,
        Reinit::NewSource => sut.source_changed(),
    }
    let f = src.frame(k);
    let Outcome::Updated { flags } = sut.process(&header(seq, k * PERIOD_NS, 4, 0), &f.samples)
    else {
        panic!("{spec} {how:?}: not updated");
    };
    let at = position_error_counts(sut.estimates(), &f.truth);
    let (mut pos_max, mut spd_max) = (at, speed_error(sut.estimates(), &f.truth));
    let (mut run, mut back) = (u64::from(spd_max <= band), None);
    for i in 1..=REINIT_WINDOW {
        (seq, k) = (seq + 1, k + 1);
        let f = src.frame(k);
        sut.process(&header(seq, k * PERIOD_NS, 4, 0), &f.samples);
        pos_max = pos_max.max(position_error_counts(sut.estimates(), &f.truth));
        let err = speed_error(sut.estimates(), &f.truth);
        spd_max = spd_max.max(err);
        run = if err <= band { run + 1 } else { 0 };
        if run == BACK_FRAMES && back.is_none() {
            back = Some(i + 1 - BACK_FRAMES);
        }
    }
    ReinitRow {
        at,
        pos_max,
        spd_max,
        band,
        back,
        flags,
    }
}

#[test]
fn reinit_keeps_the_multi_turn_position_every_kind_works() {
    for spec in KINDS {
        for how in [
            Reinit::GapBeyondLimit,
            Reinit::SequenceBack,
            Reinit::NewSource,
        ] {
            let r = reinit_run(spec, how);
            eprintln!(
                "{spec:>16} {how:>14?}: position at the reinit {:.3}, worst after {:.3} counts; speed worst {:.3} rad/s (band {:.3}), back in the band after {:?} frames",
                r.at, r.pos_max, r.spd_max, r.band, r.back
            );
            assert_ne!(r.flags & frame_flags::REINIT, 0, "{spec} {how:?}");
            assert!(r.band > 0.0, "{spec}: no steady-state error measured");
            // Issue 21's goal, at the re-initialisation and in every frame after it.
            assert!(
                r.pos_max <= 2.0,
                "{spec} {how:?}: {} counts off the true motion (at the reinit {})",
                r.pos_max,
                r.at
            );
            // Measured: back in 0–14 frames (sdkf, iir after a restart: 14).
            // With speed 0 after a re-initialisation (before) it was 9–10 frames
            // of up to 157 rad/s and 17 counts of lag.
            assert!(
                r.back.is_some_and(|n| n <= REINIT_BACK_MAX),
                "{spec} {how:?}: back in the band after {:?} frames (bound {REINIT_BACK_MAX})",
                r.back
            );
        }
    }
}

/// Frames after a re-initialisation until the speed is back in the band:
/// the bound asserted (measured at most 14).
const REINIT_BACK_MAX: u64 = 20;

#[test]
fn count_jump_keeps_the_turns_and_reset_rebases_works() {
    let rpc = axis().rad_per_count();
    for spec in KINDS {
        let mut src = Source::new(&constant_profiles(), NEAR_WRAP);
        let mut sut = processor(4, spec);
        for k in 0..1000 {
            let f = src.frame(k);
            sut.process(&header(k, k * PERIOD_NS, 4, 0), &f.samples);
        }
        // Axis 0's count jumps by 100 000 (a glitch the source did not announce).
        let mut f = src.frame(1000);
        f.samples[0].count = f.samples[0].count.wrapping_add(100_000);
        sut.process(&header(1000, 1000 * PERIOD_NS, 4, 0), &f.samples);
        let e = sut.estimates()[0];
        assert_ne!(e.status & axis_status::COUNT_JUMP, 0, "{spec}");
        let want = f.truth[0].0 + 100_000.0 * rpc;
        assert!(
            (e.position - want).abs() <= 2.0 * rpc,
            "{spec}: {} vs {want}",
            e.position
        );
        // The count jumped, not the motion: the speed is kept, and the
        // position follows the jumped counts in every frame after it.
        let (mut pos, mut spd) = (0.0f64, f64::from(e.velocity) - f.truth[0].1);
        spd = spd.abs();
        for k in 1001..1300 {
            let mut f = src.frame(k);
            f.samples[0].count = f.samples[0].count.wrapping_add(100_000);
            sut.process(&header(k, k * PERIOD_NS, 4, 0), &f.samples);
            let e = sut.estimates()[0];
            pos = pos.max((e.position - f.truth[0].0 - 100_000.0 * rpc).abs() / rpc);
            spd = spd.max((f64::from(e.velocity) - f.truth[0].1).abs());
        }
        eprintln!("{spec:>16} COUNT_JUMP: worst position {pos:.3} counts, speed {spd:.3} rad/s");
        assert!(pos <= 2.0, "{spec}: {pos} counts off after the jump");
        // Measured ≤ 0.71 rad/s (the M-method's quantum); at speed 0 it was 62.8 rad/s.
        assert!(spd <= 1.0, "{spec}: speed error {spd} rad/s after the jump");
        // RESET re-bases every axis to its raw count (homing).
        let f = src.frame(1300);
        sut.process(
            &header(1300, 1300 * PERIOD_NS, 4, sample_flags::RESET),
            &f.samples,
        );
        for (e, s) in sut.estimates().iter().zip(&f.samples) {
            let want = f64::from(s.count) * rpc;
            assert!(
                (e.position - want).abs() <= 2.0 * rpc,
                "{spec}: RESET {} vs {want}",
                e.position
            );
        }
    }
}

/// Retune `axes` of the `n` axes of `sut` to `spec`, live; it must be applied.
fn retune(sut: &mut FrameProcessor, axes: &[usize], n: usize, spec: &str) {
    let parsed = FilterSpec::parse(spec).unwrap();
    let mut change = Retune::new(axes.to_vec(), n, &parsed, &axis()).unwrap();
    sut.apply_retune(&mut change);
    assert!(change.applied(), "retune of {axes:?} to {spec}");
}

/// The speed step of a live swap `from` → `to` of axis 1 of 2 (300 and
/// 600 r/min), the position error at the swap (counts), the flags; axis 0
/// must stay bit-identical with a processor that was not retuned.
fn swap_run(from: &str, to: &str) -> (f64, f64, u32, u32) {
    let profiles = [
        Profile::Constant { omega: rpm(600.0) },
        Profile::Constant { omega: rpm(300.0) },
    ];
    let mut src = Source::new(&profiles, NEAR_WRAP);
    let mut sut = processor(2, from);
    let mut reference = processor(2, from);
    let mut before = AxisEstimate::default();
    for k in 0..3000 {
        let f = src.frame(k);
        sut.process(&header(k, k * PERIOD_NS, 2, 0), &f.samples);
        reference.process(&header(k, k * PERIOD_NS, 2, 0), &f.samples);
        before = sut.estimates()[1];
    }
    retune(&mut sut, &[1], 2, to);
    assert_eq!(sut.banks(), 2, "{from} -> {to}: one bank per axis set");
    let f = src.frame(3000);
    let out = sut.process(&header(3000, 3000 * PERIOD_NS, 2, 0), &f.samples);
    reference.process(&header(3000, 3000 * PERIOD_NS, 2, 0), &f.samples);
    let Outcome::Updated { flags } = out else {
        panic!("{from} -> {to}: {out:?}");
    };
    let after = sut.estimates()[1];
    assert_eq!(
        sut.estimates()[0],
        reference.estimates()[0],
        "{from} -> {to}: axis 0 touched"
    );
    let step = f64::from(after.velocity - before.velocity).abs();
    let pos = (after.position - f.truth[1].0).abs() / axis().rad_per_count();
    (step, pos, flags, after.status)
}

/// Worst speed error (rad/s) over frames 1500..1600 of a sinusoidal axis
/// (300 r/min amplitude, 3 Hz) for `from` retuned to `to` at frame 1500,
/// and for each of the two never retuned.
fn retune_on_sine(from: &str, to: &str) -> [f64; 3] {
    let profile = [Profile::Sine {
        omega_amp: rpm(300.0),
        freq_hz: 3.0,
    }];
    let mut src = Source::new(&profile, NEAR_WRAP);
    let mut sut = processor(1, from);
    let mut refs = [processor(1, from), processor(1, to)];
    let mut worst = [0.0f64; 3];
    for k in 0..1600 {
        if k == 1500 {
            retune(&mut sut, &[0], 1, to);
        }
        let f = src.frame(k);
        let h = header(k, k * PERIOD_NS, 1, 0);
        let out = sut.process(&h, &f.samples);
        for r in &mut refs {
            r.process(&h, &f.samples);
        }
        if k == 1500 {
            assert_eq!(
                out,
                Outcome::Updated {
                    flags: frame_flags::RETUNED
                },
                "{from} -> {to}"
            );
        }
        if k >= 1500 {
            for (w, p) in worst.iter_mut().zip([&sut, &refs[0], &refs[1]]) {
                *w = w.max(speed_error(p.estimates(), &f.truth));
            }
        }
    }
    worst
}

#[test]
fn same_kind_retune_to_new_coefficients_stays_true_works() {
    // The whole state carries over (adopt_state) and the new coefficients go
    // on from it: right after the swap the speed is as close to the true
    // motion as either filter's own, never retuned.
    for (from, to) in [
        ("sslkf", "sslkf:p0=600,w=600,phi=30"),
        ("sslkf:edges", "sslkf:edges:p0=600,w=600"),
        ("sslkf-f64", "sslkf-f64:p0=900,w=300"),
        ("sdkf", "sdkf:q=const,lambda=2"),
        ("sdkf", "sdkf:tau=0.001"),
        ("iir:tau=2", "iir:tau=5"),
        ("pll:bw=200", "pll:bw=300"),
        ("mt-method", "mt-method:timeout_ms=5"),
    ] {
        let [sut, a, b] = retune_on_sine(from, to);
        eprintln!(
            "{from:>16} -> {to:<28} worst speed error after: {sut:.3} rad/s (never retuned: {a:.3}, {b:.3})"
        );
        assert!(
            sut <= 1.05 * a.max(b) + 0.02,
            "{from} -> {to}: {sut} rad/s after the swap, {a} and {b} without"
        );
    }
}

#[test]
fn live_swap_matrix_is_bumpless_works() {
    let mut worst: f64 = 0.0;
    for from in KINDS {
        for to in KINDS {
            let (step, pos, flags, status) = swap_run(from, to);
            eprintln!(
                "{from:>16} -> {to:<16} speed step {step:.3} rad/s, position {pos:.3} counts"
            );
            worst = worst.max(step);
            assert_ne!(flags & frame_flags::RETUNED, 0, "{from} -> {to}");
            assert_eq!(flags & frame_flags::REINIT, 0, "{from} -> {to}");
            assert_ne!(status & axis_status::RETUNED, 0, "{from} -> {to}");
            assert_eq!(status & axis_status::REINIT, 0, "{from} -> {to}");
            assert!(step <= 1.0, "{from} -> {to}: speed step {step} rad/s");
            assert!(pos <= 2.0, "{from} -> {to}: position {pos} counts off");
        }
    }
    eprintln!("worst speed step {worst:.3} rad/s");
}

/// A retune to the filter an axis already runs changes nothing but the
/// RETUNED flag: a same-kind retune keeps the filter's whole state
/// (covariances, edge times, PLL lanes), not only what `AxisState` carries.
/// Judged against a processor that was never retuned, bit for bit, for 1 500
/// frames after the swap, on an accelerating and a sinusoidal axis; axes
/// `tuned` of 2 retuned.
fn same_spec_run(spec: &str, tuned: &[usize]) {
    let profiles = [
        Profile::Trapezoid {
            accel: 400.0,
            omega: rpm(900.0),
            hold_s: 0.5,
        },
        Profile::Sine {
            omega_amp: rpm(300.0),
            freq_hz: 3.0,
        },
    ];
    let mut src = Source::new(&profiles, NEAR_WRAP);
    let mut sut = processor(2, spec);
    let mut reference = processor(2, spec);
    let bits = |e: &AxisEstimate| {
        (
            e.position.to_bits(),
            e.velocity.to_bits(),
            e.acceleration.to_bits(),
            e.status & !axis_status::RETUNED,
        )
    };
    for k in 0..3000 {
        if k == 1500 {
            retune(&mut sut, tuned, 2, spec);
        }
        let f = src.frame(k);
        let out = sut.process(&header(k, k * PERIOD_NS, 2, 0), &f.samples);
        reference.process(&header(k, k * PERIOD_NS, 2, 0), &f.samples);
        if k == 1500 {
            assert_eq!(
                out,
                Outcome::Updated {
                    flags: frame_flags::RETUNED
                },
                "{spec} {tuned:?}"
            );
        }
        for (axis, (a, b)) in sut
            .estimates()
            .iter()
            .zip(reference.estimates())
            .enumerate()
        {
            assert_eq!(
                bits(a),
                bits(b),
                "{spec}, axes {tuned:?} retuned: axis {axis} at frame {k}"
            );
        }
    }
}

#[test]
fn same_spec_retune_is_invisible_every_kind_works() {
    for spec in KINDS {
        same_spec_run(spec, &[1]);
        same_spec_run(spec, &[0, 1]);
    }
}
