//! Property-based fuzzing of the frame path: [`FrameProcessor::process`]
//! driven through the library API with arbitrary headers and samples, for
//! every filter kind, checked against an independent model of the
//! sequence-number and per-axis checks.
//!
//! Each proptest case is a stream of [`FRAMES_PER_CASE`] frames generated
//! from a seed and a mix of fault probabilities (the strategy), so a case
//! exercises state: gaps after duplicates, jumps after re-initialisation,
//! stale marks between frames, live retunes of random axes to any of
//! [`RETUNE_SPECS`] (now and then naming an axis the processor does not
//! have, which must be refused), and retunes of random axes to the spec they
//! already run: a reference processor fed the same frames and every other
//! retune, but not those, must give the same estimates bit for bit (each
//! axis's whole state adopted, whichever banks it came from). A failure prints the seed, the frame index
//! and the frame. `cargo test --release` (CI) runs 1024 cases × 4096 frames
//! per filter (≈4.2 M frames each, ≈38 M in all, 9 kinds); a debug build (where arithmetic overflow panics) runs 32 × 1024.
//! `FUZZ_FRAME_CASES` overrides the number of cases.

use encoder_estimator::test_rng::TestRng as Rng;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use encoder_estimator::config::AxisSetup;
use encoder_estimator::filter::{AxisConfig, FilterSpec};
use encoder_estimator::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, SampleHeader, axis_status, frame_flags, sample_flags,
};
use encoder_estimator::rt::frame::{
    FrameProcessor, MAX_GAP_FRAMES, Outcome, REORDER_WINDOW, Rejection, Retune,
};
use proptest::prelude::*;

/// Frames per proptest case.
const FRAMES_PER_CASE: usize = if cfg!(debug_assertions) { 1024 } else { 4096 };
/// Proptest cases per filter (overridden by `FUZZ_FRAME_CASES`).
const CASES: u32 = if cfg!(debug_assertions) { 32 } else { 1024 };

fn cases() -> u32 {
    std::env::var("FUZZ_FRAME_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(CASES)
}

/// Every bit `FrameProcessor` or a filter may set.
const AXIS_BITS: u32 = axis_status::STALE
    | axis_status::COUNT_JUMP
    | axis_status::SATURATED
    | axis_status::INVALID_INPUT
    | axis_status::GAP
    | axis_status::REINIT
    | axis_status::RETUNED;

/// What a live retune switches axes to: every kind, and new coefficients of
/// some (same kind, same format: the state is adopted; `time=periods` and
/// another kind: seeded).
const RETUNE_SPECS: [&str; 11] = [
    "sslkf",
    "sslkf:p0=600,w=600,phi=30",
    "sslkf-f64",
    "sslkf:edges",
    "sslkf-f64:edges",
    "sdkf",
    "sdkf:time=periods",
    "m-method",
    "mt-method",
    "iir:tau=5",
    "pll:bw=300",
];

/// How often each fault appears in a case (per 1024 frames or axis updates).
#[derive(Debug, Clone)]
struct Mix {
    axes: usize,
    seed: u64,
    bad_abi: u32,
    bad_axis_count: u32,
    bad_slice: u32,
    duplicate: u32,
    backwards: u32,
    gap: u32,
    huge_gap: u32,
    random_sequence: u32,
    reset_flag: u32,
    random_flags: u32,
    count_jump: u32,
    random_count: u32,
    bad_accel: u32,
    random_accel_bits: u32,
    stale: u32,
    retune: u32,
}

fn mix() -> impl Strategy<Value = Mix> {
    let p = || 0u32..200;
    (
        (1usize..=6, any::<u64>(), p(), p(), p(), p(), p(), p()),
        (p(), p(), p(), p(), p(), p(), p(), p(), p(), p()),
    )
        .prop_map(
            |(
                (axes, seed, bad_abi, bad_axis_count, bad_slice, duplicate, backwards, gap),
                (
                    huge_gap,
                    random_sequence,
                    reset_flag,
                    random_flags,
                    count_jump,
                    random_count,
                    bad_accel,
                    random_accel_bits,
                    stale,
                    retune,
                ),
            )| Mix {
                axes,
                seed: seed | 1,
                bad_abi,
                bad_axis_count,
                bad_slice,
                duplicate,
                backwards,
                gap,
                huge_gap: huge_gap / 8,
                random_sequence: random_sequence / 8,
                reset_flag,
                random_flags,
                count_jump,
                random_count,
                bad_accel,
                random_accel_bits,
                stale,
                retune: retune / 16,
            },
        )
}

/// Special ă values a broken client could send.
const SPECIAL_ACCEL: [f32; 12] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    1e30,
    -1e30,
    f32::MAX,
    f32::MIN,
    f32::MIN_POSITIVE,
    1e-45,
    -0.0,
    50_000.0,
    -50_000.001,
];

/// One generated frame.
struct Frame {
    header: SampleHeader,
    samples: Vec<AxisSample>,
    stale_before: bool,
}

/// The frame stream of one case; keeps each axis's "true" count moving at a speed.
struct Generator {
    rng: Rng,
    mix: Mix,
    sequence: u64,
    counts: Vec<i32>,
    speed: Vec<i32>,
}

impl Generator {
    fn new(mix: &Mix) -> Self {
        let mut rng = Rng::new(mix.seed);
        let n = mix.axes;
        let counts = (0..n).map(|_| rng.next() as i32).collect();
        // Up to ±20 counts/period: below ωmax (20.48 counts per 150 µs at 8192 counts/rev).
        let speed = (0..n).map(|_| rng.below(41) as i32 - 20).collect();
        Self {
            sequence: rng.below(1 << 20),
            rng,
            mix: mix.clone(),
            counts,
            speed,
        }
    }

    fn next(&mut self) -> Frame {
        let n = self.mix.axes;
        let m = self.mix.clone();
        let r = &mut self.rng;
        self.sequence = if r.chance(m.duplicate) {
            self.sequence
        } else if r.chance(m.backwards) {
            self.sequence.wrapping_sub(1 + r.below(50))
        } else if r.chance(m.gap) {
            self.sequence.wrapping_add(2 + r.below(10))
        } else if r.chance(m.huge_gap) {
            self.sequence.wrapping_add(MAX_GAP_FRAMES + r.below(3))
        } else if r.chance(m.random_sequence) {
            match r.below(3) {
                0 => u64::MAX - r.below(3),
                1 => r.below(3),
                _ => r.next(),
            }
        } else {
            self.sequence.wrapping_add(1)
        };
        for i in 0..n {
            self.counts[i] = self.counts[i].wrapping_add(self.speed[i]);
            if r.chance(m.count_jump) {
                self.counts[i] = self.counts[i].wrapping_add(r.next() as i32 | 0x40);
            } else if r.chance(m.random_count) {
                self.counts[i] = match r.below(4) {
                    0 => i32::MAX,
                    1 => i32::MIN,
                    _ => r.next() as i32,
                };
            }
        }
        let len = if r.chance(m.bad_slice) {
            r.below(2 * n as u64 + 1) as usize
        } else {
            n
        };
        let samples = (0..len)
            .map(|i| {
                let expected_accel = if r.chance(m.random_accel_bits) {
                    f32::from_bits(r.next() as u32)
                } else if r.chance(m.bad_accel) {
                    SPECIAL_ACCEL[r.below(SPECIAL_ACCEL.len() as u64) as usize]
                } else {
                    (r.below(20_001) as f32 - 10_000.0) * 0.5
                };
                // Edge ages: any u32 (u32::MAX = not known) or a plausible one.
                let edge_age_ns = if r.chance(m.random_accel_bits) {
                    r.next() as u32
                } else {
                    r.below(2_000_000) as u32
                };
                AxisSample {
                    count: self.counts.get(i).copied().unwrap_or(r.next() as i32),
                    expected_accel,
                    edge_age_ns,
                    reserved: 0,
                }
            })
            .collect();
        let header = SampleHeader {
            sequence: self.sequence,
            // Mostly the server's period per sequence step (150 µs, the
            // PAPER_DRIVE period), now and then anything (TIME_MISMATCH).
            sample_time_ns: if r.chance(128) {
                r.next()
            } else {
                self.sequence.wrapping_mul(150_000)
            },
            axis_count: if r.chance(m.bad_axis_count) {
                if r.chance(512) {
                    r.next() as u32
                } else {
                    r.below(2 * n as u64 + 1) as u32
                }
            } else {
                n as u32
            },
            flags: if r.chance(m.random_flags) {
                r.next() as u32
            } else if r.chance(m.reset_flag) {
                sample_flags::RESET
            } else {
                0
            },
            abi_version: if r.chance(m.bad_abi) {
                r.next() as u32
            } else {
                ABI_VERSION
            },
            reserved: r.next() as u32,
        };
        Frame {
            header,
            samples,
            stale_before: r.chance(m.stale),
        }
    }
}

fn bits(e: &[AxisEstimate]) -> Vec<(u64, u32, u32, u32)> {
    e.iter()
        .map(|x| {
            (
                x.position.to_bits(),
                x.velocity.to_bits(),
                x.acceleration.to_bits(),
                x.status,
            )
        })
        .collect()
}

/// [`bits`] without `RETUNED`.
fn unflagged(e: &[AxisEstimate]) -> Vec<(u64, u32, u32, u32)> {
    let mut b = bits(e);
    b.iter_mut().for_each(|x| x.3 &= !axis_status::RETUNED);
    b
}

/// Runs one case through `spec`; `Err` names the frame that broke a property.
/// Adds the frames and the processor's counters to `totals`.
fn run_case(spec: &str, mix: &Mix, totals: &Totals) -> Result<(), TestCaseError> {
    let n = mix.axes;
    let axis = AxisConfig::PAPER_DRIVE;
    let amax = axis.accel_max as f32;
    let setups = AxisSetup::uniform(n, axis, &FilterSpec::parse(spec).unwrap());
    let mut sut = FrameProcessor::new(&setups).unwrap();
    // Gets every frame and every retune but the ones to an axis's own spec.
    let mut reference = FrameProcessor::new(&setups).unwrap();
    // The spec each axis runs.
    let mut running = vec![spec; n];
    let mut generator = Generator::new(mix);
    let mut last: Option<u64> = None;
    let mut last_time_ns = 0u64;
    let period_ns = (axis.period_s * 1e9).round() as u64;
    // The axes retuned since the last updated frame: that frame flags them.
    let mut retuned = vec![false; n];
    let mut picker = Rng::new(mix.seed.rotate_left(17) | 1);
    let prepare = |axes: &[usize], to: &str| {
        Retune::new(axes.to_vec(), n, &FilterSpec::parse(to).unwrap(), &axis)
            .map_err(|e| TestCaseError::fail(format!("{to}: {e}")))
    };
    for k in 0..FRAMES_PER_CASE {
        if picker.chance(mix.retune) && picker.chance(256) {
            // To the spec they run: some of the axes that run axis a's.
            let a = picker.below(n as u64) as usize;
            let mask = picker.next();
            let axes: Vec<usize> = (0..n)
                .filter(|&b| b == a || (running[b] == running[a] && mask >> b & 1 != 0))
                .collect();
            let mut r = prepare(&axes, running[a])?;
            sut.apply_retune(&mut r);
            prop_assert!(
                r.applied(),
                "{}: retune of {:?} to their own {}",
                spec,
                axes,
                running[a]
            );
            axes.iter().for_each(|&a| retuned[a] = true);
            totals.0[6].fetch_add(1, Ordering::Relaxed);
        } else if picker.chance(mix.retune) {
            let to = RETUNE_SPECS[picker.below(RETUNE_SPECS.len() as u64) as usize];
            let mask = picker.next();
            // Now and then one axis beyond the processor's: refused whole.
            let beyond = picker.chance(128);
            let mut axes: Vec<usize> = (0..n).filter(|&a| mask >> a & 1 != 0).collect();
            if beyond {
                axes.push(n + picker.below(3) as usize);
            }
            // In any order, an axis named twice: `Retune::new` sorts and dedups.
            if picker.chance(256) {
                axes.reverse();
            }
            if picker.chance(256) && !axes.is_empty() {
                axes.push(axes[0]);
            }
            let mut r = prepare(&axes, to)?;
            let banks = sut.banks();
            sut.apply_retune(&mut r);
            reference.apply_retune(&mut prepare(&axes, to)?);
            let applies = !beyond && !axes.is_empty();
            prop_assert_eq!(
                r.applied(),
                applies,
                "{}, seed {:#x}, before frame {}: retune of {:?} to {}",
                spec,
                mix.seed,
                k,
                axes,
                to
            );
            if applies {
                axes.iter().for_each(|&a| {
                    retuned[a] = true;
                    running[a] = to;
                });
                totals.0[6].fetch_add(1, Ordering::Relaxed);
            } else {
                prop_assert_eq!(sut.banks(), banks, "a refused retune changed the banks");
            }
            // Each axis is served by exactly one bank: never more banks than axes.
            prop_assert!(sut.banks() <= n, "{} banks for {} axes", sut.banks(), n);
        }
        let f = generator.next();
        let (h, s) = (&f.header, &f.samples[..]);
        let ctx = || format!("{spec}, seed {:#x}, frame {k}: {h:?} {s:?}", mix.seed);
        if f.stale_before && last.is_some() {
            sut.mark_stale();
            reference.mark_stale();
            prop_assert!(
                sut.estimates()
                    .iter()
                    .all(|e| e.status & axis_status::STALE != 0),
                "mark_stale: {}",
                ctx()
            );
        }
        let before = bits(sut.estimates());
        let c0 = *sut.counters();
        let out = sut.process(h, s);
        let c1 = *sut.counters();
        reference.process(h, s);
        prop_assert_eq!(
            unflagged(sut.estimates()),
            unflagged(reference.estimates()),
            "a retune to the spec the axes run changed an estimate: {}",
            ctx()
        );

        let expected_rejection = if h.abi_version != ABI_VERSION {
            Some(Rejection::AbiVersion(h.abi_version))
        } else if h.axis_count as usize != n {
            Some(Rejection::AxisCount(h.axis_count))
        } else if s.len() != n {
            Some(Rejection::SliceLength(s.len()))
        } else {
            None
        };
        if let Some(r) = expected_rejection {
            prop_assert_eq!(out, Outcome::Rejected(r), "{}", ctx());
            prop_assert_eq!(
                bits(sut.estimates()),
                before,
                "rejected changed state: {}",
                ctx()
            );
            prop_assert_eq!(c1.rejected, c0.rejected + 1, "{}", ctx());
            continue;
        }
        let reset = h.flags & sample_flags::RESET != 0;
        let late =
            !reset && last.is_some_and(|l| h.sequence < l && l - h.sequence <= REORDER_WINDOW);
        if late {
            prop_assert_eq!(out, Outcome::Late, "{}", ctx());
            prop_assert_eq!(
                bits(sut.estimates()),
                before,
                "late frame changed state: {}",
                ctx()
            );
            prop_assert_eq!(c1.reordered, c0.reordered + 1, "{}", ctx());
            continue;
        }
        if !reset && last == Some(h.sequence) {
            prop_assert_eq!(out, Outcome::Duplicate, "{}", ctx());
            prop_assert_eq!(
                bits(sut.estimates()),
                before,
                "duplicate changed state: {}",
                ctx()
            );
            prop_assert_eq!(c1.duplicates, c0.duplicates + 1, "{}", ctx());
            continue;
        }
        let Outcome::Updated { flags } = out else {
            return Err(TestCaseError::fail(format!(
                "expected Updated, got {out:?}: {}",
                ctx()
            )));
        };
        let missing = last.and_then(|l| h.sequence.checked_sub(l)?.checked_sub(1));
        let reinit_all = last.is_none()
            || h.sequence < last.unwrap_or(0)
            || missing.is_some_and(|m| m > MAX_GAP_FRAMES)
            || reset;
        let gap = missing.is_some_and(|m| m > 0);
        let predicted_through =
            !reinit_all && missing.is_some_and(|m| (1..=MAX_GAP_FRAMES).contains(&m));
        let mut expected_flags = 0;
        if reinit_all {
            expected_flags |= frame_flags::REINIT;
        }
        if gap {
            expected_flags |= frame_flags::GAP;
        }
        if retuned.contains(&true) {
            expected_flags |= frame_flags::RETUNED;
        }
        // docs/wire-format.md: the sample time must move by (sequence
        // difference) × the period, to within half a period, forwards.
        let mut mismatch = 0;
        if !reinit_all {
            let want = (missing.unwrap_or(0) + 1).saturating_mul(period_ns);
            let moved = h.sample_time_ns.wrapping_sub(last_time_ns) as i64;
            if moved < 0 || (moved as u64).abs_diff(want) > period_ns / 2 {
                expected_flags |= frame_flags::TIME_MISMATCH;
                mismatch = 1;
            }
        }
        prop_assert_eq!(flags, expected_flags, "frame flags: {}", ctx());
        prop_assert_eq!(c1.time_mismatch, c0.time_mismatch + mismatch, "{}", ctx());
        last_time_ns = h.sample_time_ns;
        prop_assert_eq!(c1.frames, c0.frames + 1, "{}", ctx());
        prop_assert_eq!(sut.last_sequence(), Some(h.sequence), "{}", ctx());
        prop_assert!(!sut.is_stale(), "{}", ctx());
        last = Some(h.sequence);

        let mut invalid = 0;
        let mut jumps = 0;
        for (i, (e, x)) in sut.estimates().iter().zip(s).enumerate() {
            prop_assert!(
                e.position.is_finite() && e.velocity.is_finite() && e.acceleration.is_finite(),
                "axis {i} not finite: {e:?}: {}",
                ctx()
            );
            prop_assert_eq!(
                e.status & !AXIS_BITS,
                0,
                "axis {} unknown bits: {}",
                i,
                ctx()
            );
            prop_assert_eq!(
                e.status & axis_status::STALE,
                0,
                "axis {} STALE: {}",
                i,
                ctx()
            );
            let bad = !x.expected_accel.is_finite() || x.expected_accel.abs() > amax;
            prop_assert_eq!(
                e.status & axis_status::INVALID_INPUT != 0,
                bad,
                "axis {} INVALID_INPUT for ă {}: {}",
                i,
                x.expected_accel,
                ctx()
            );
            invalid += u64::from(bad);
            if e.status & axis_status::COUNT_JUMP != 0 {
                jumps += 1;
                prop_assert!(e.status & axis_status::REINIT != 0, "axis {i}: {}", ctx());
                prop_assert!(
                    !reinit_all,
                    "COUNT_JUMP on a frame that reinits all: {}",
                    ctx()
                );
            }
            if reinit_all {
                prop_assert!(e.status & axis_status::REINIT != 0, "axis {i}: {}", ctx());
            }
            prop_assert_eq!(
                e.status & axis_status::GAP != 0,
                predicted_through,
                "axis {} GAP: {}",
                i,
                ctx()
            );
            prop_assert_eq!(
                e.status & axis_status::RETUNED != 0,
                core::mem::take(&mut retuned[i]),
                "axis {} RETUNED: {}",
                i,
                ctx()
            );
        }
        prop_assert_eq!(c1.invalid_inputs, c0.invalid_inputs + invalid, "{}", ctx());
        prop_assert_eq!(c1.count_jumps, c0.count_jumps + jumps, "{}", ctx());
    }
    let c = sut.counters();
    for (t, v) in totals.0.iter().zip([
        FRAMES_PER_CASE as u64,
        c.rejected,
        c.duplicates,
        c.restarts,
        c.count_jumps,
        c.invalid_inputs,
    ]) {
        t.fetch_add(v, Ordering::Relaxed);
    }
    Ok(())
}

/// Frames, rejected, duplicates, restarts, count jumps, invalid ă and
/// applied retunes over every case.
#[derive(Debug, Default)]
struct Totals([AtomicU64; 7]);

fn fuzz(spec: &str) {
    let start = Instant::now();
    let totals = Totals::default();
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
        cases: cases(),
        failure_persistence: None,
        ..ProptestConfig::default()
    });
    let result = runner.run(&mix(), |m| run_case(spec, &m, &totals));
    if let Err(e) = result {
        panic!("{spec}: {e}");
    }
    let t: Vec<u64> = totals.0.iter().map(|a| a.load(Ordering::Relaxed)).collect();
    let s = start.elapsed().as_secs_f64();
    eprintln!(
        "fuzz_frame {spec}: {} frames in {s:.1} s ({:.2} M frames/s); rejected {}, duplicates {}, restarts {}, count jumps {}, invalid ă {}, retunes {}",
        t[0],
        t[0] as f64 / s / 1e6,
        t[1],
        t[2],
        t[3],
        t[4],
        t[5],
        t[6]
    );
}

#[test]
fn process_fuzz_sslkf_works() {
    fuzz("sslkf");
}

#[test]
fn process_fuzz_sslkf_f64_works() {
    fuzz("sslkf-f64");
}

#[test]
fn process_fuzz_sdkf_works() {
    fuzz("sdkf");
}

#[test]
fn process_fuzz_m_method_works() {
    fuzz("m-method");
}

#[test]
fn process_fuzz_iir_works() {
    fuzz("iir:tau=2");
}

#[test]
fn process_fuzz_pll_works() {
    fuzz("pll:bw=1000");
}

#[test]
fn process_fuzz_sslkf_edges_works() {
    fuzz("sslkf:edges");
}

#[test]
fn process_fuzz_mt_method_works() {
    fuzz("mt-method");
}

#[test]
fn process_fuzz_sslkf_f64_edges_works() {
    fuzz("sslkf-f64:edges");
}
