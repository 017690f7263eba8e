//! `source`: a simulated encoder publisher, paced by absolute-time sleeps.

use crate::cli::{Motion, SourceArgs};
use anyhow::{Context, bail};
use encoder_estimator::encoder::{EdgeTracker, Profile, Simulation};
use encoder_estimator::ipc::abi::AxisSample;
use encoder_estimator::ipc::client::SampleSource;
use encoder_estimator::rt::{clock, signals};
use std::sync::atomic::Ordering;

/// `source --replay FILE`: republish a samples recording, each frame at its
/// recorded offset from the first (`sample_time_ns`, divided by `--speed`),
/// with its recorded sequence numbers (gaps kept), counts, ă and RESET
/// flag, stamped with that instant (`--no-pacing`: when it is sent).
fn replay(args: &SourceArgs, file: &std::path::Path) -> anyhow::Result<()> {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        bail!("--speed {}: must be a number > 0", args.speed);
    }
    let rec = encoder_estimator::record::Recording::open(file)?;
    let frames = rec
        .sample_frames()
        .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    let Some(first) = frames.first() else {
        bail!("{}: no frames recorded", file.display());
    };
    let axes = first.samples.len();
    crate::cli::check_axes_and_period(axes, args.period_us)?;
    let stop = signals::install_termination_handler();
    crate::cli::make_realtime(args.cpu, args.priority)?;
    let mut source = SampleSource::new(&args.instance.instance, axes).context("source")?;
    let t0 = clock::monotonic_ns() + 1_000_000;
    let limit = args.frames.unwrap_or(u64::MAX);
    let (mut sent, mut errors) = (0u64, 0u64);
    for f in frames.iter().take(limit.try_into().unwrap_or(usize::MAX)) {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        if f.samples.len() != axes {
            errors += 1;
            continue;
        }
        let offset = f
            .header
            .sample_time_ns
            .saturating_sub(first.header.sample_time_ns);
        // Paced, the frame describes the recorded instant moved to this run
        // (its offset from the first, divided by --speed): that instant is its
        // `sample_time_ns`, however late the source wakes for it. Unpaced,
        // there is no such instant: it is stamped when it is sent.
        let sample_time = if args.no_pacing {
            clock::monotonic_ns()
        } else {
            // A slow --speed or a long pause in the recording: the float
            // saturates, the sum saturates, and the wait still ends on a signal.
            let due = t0.saturating_add((offset as f64 / args.speed) as u64);
            if !sleep_until_unless_stopped(due, stop) {
                break;
            }
            due
        };
        source.set_next_sequence(f.header.sequence);
        if f.header.flags & encoder_estimator::ipc::abi::sample_flags::RESET != 0 {
            source.reset();
        }
        if source.publish_slice(sample_time, &f.samples).is_err() {
            errors += 1;
        }
        sent += 1;
    }
    let linger_end = clock::monotonic_ns() + args.linger_ms * 1_000_000;
    while !stop.load(Ordering::Relaxed) && clock::monotonic_ns() < linger_end {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({"frames": sent, "errors": errors, "replay": file})
        );
    } else {
        eprintln!(
            "encoder-estimator source: replayed {sent} frames of {axes} axes from {} ({errors} errors)",
            file.display()
        );
    }
    Ok(())
}

/// Longest single sleep of a replay: a wait for a frame far ahead still
/// looks at the stop flag this often (`clock::sleep_until_ns` resumes after a
/// signal, by design, for the pacing of the real-time paths).
const STOP_POLL_NS: u64 = 50_000_000;

/// Sleep until `deadline_ns`, in slices of at most [`STOP_POLL_NS`]; false
/// when `stop` was raised first.
fn sleep_until_unless_stopped(deadline_ns: u64, stop: &std::sync::atomic::AtomicBool) -> bool {
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = clock::monotonic_ns();
        if now >= deadline_ns {
            return true;
        }
        clock::sleep_until_ns(deadline_ns.min(now.saturating_add(STOP_POLL_NS)));
    }
}

/// The profile of axis `i` of `n`: the base profile at (1 + i/n) × the speed.
pub(crate) fn axis_profile(
    args: &SourceArgs,
    i: usize,
    n: usize,
    duration_s: f64,
    period_s: f64,
) -> Profile {
    args.profile.profile(&Motion {
        speed_rpm: args.speed_rpm,
        from_rpm: args.from_rpm,
        accel: args.accel,
        freq_hz: args.freq_hz,
        scale: 1.0 + i as f64 / n as f64,
        duration_s,
        period_s,
    })
}

/// The simulation's flags checked: the axes and period as a server checks
/// them, a count per revolution, finite numbers, the profile's frequency.
fn check_simulation(args: &SourceArgs) -> anyhow::Result<()> {
    crate::cli::check_axes_and_period(args.axes, args.period_us)?;
    if args.counts_per_rev == 0 {
        bail!("--counts-per-rev 0: must be at least 1");
    }
    for (name, v) in [
        ("--speed-rpm", args.speed_rpm),
        ("--accel", args.accel),
        ("--freq-hz", args.freq_hz),
        ("--from-rpm", args.from_rpm),
        ("--ff", args.ff),
        ("--edge-clock-mhz", args.edge_clock_mhz),
    ] {
        if !v.is_finite() {
            bail!("{name} {v}: must be a finite number");
        }
    }
    args.profile.check_frequency(args.freq_hz)?;
    Ok(())
}

/// Most of the period simulating: the cost is the cause, and the user can
/// change it. (A few late frames of a cheap simulation are stalls of the
/// source, which `late` counts and the machine's own tests measure.) `late`
/// of `k` frames were late; the simulation took `sim_mean_us` a frame on
/// average, `sim_max_us` at most.
fn warn_if_slow(args: &SourceArgs, late: u64, k: u64, sim_mean_us: f64, sim_max_us: f64) {
    if late > 0 && sim_mean_us > 0.5 * args.period_us {
        eprintln!(
            "encoder-estimator source: warning: {late} of {k} frames were published after the next was due; simulating {} axes{} took {sim_mean_us:.1} µs a frame on average, {sim_max_us:.1} µs at most, of the {} µs period ({} take less)",
            args.axes,
            if args.edge_clock_mhz > 0.0 {
                " with edge times"
            } else {
                ""
            },
            args.period_us,
            if args.edge_clock_mhz > 0.0 {
                "fewer axes, a longer --period-us or --edge-clock-mhz 0"
            } else {
                "fewer axes or a longer --period-us"
            },
        );
    }
}

pub(crate) fn run(args: &SourceArgs) -> anyhow::Result<()> {
    if let Some(file) = &args.replay {
        return replay(args, file);
    }
    check_simulation(args)?;
    let stop = signals::install_termination_handler();
    crate::cli::make_realtime(args.cpu, args.priority)?;

    let period_ns = (args.period_us * 1e3).round() as u64;
    let period_s = period_ns as f64 * 1e-9;
    let duration_s = args.frames.map_or(60.0, |n| n as f64 * period_s);
    if args.edge_clock_mhz < 0.0 {
        bail!("--edge-clock-mhz {}: must be >= 0", args.edge_clock_mhz);
    }
    // One edge tracker per axis: the counts and, with a capture clock, the
    // age of each axis's last edge (what an eQEP capture unit latches).
    let errors = args.encoder.errors()?;
    let mut sims: Vec<EdgeTracker> = (0..args.axes)
        .map(|i| {
            let sim = Simulation {
                profile: axis_profile(args, i, args.axes, duration_s, period_s),
                counts_per_rev: args.counts_per_rev,
                period_s,
            };
            // One generator per axis: their jitter and slips differ.
            EdgeTracker::with_errors(sim, args.edge_clock_mhz, errors, i as u64 + 1)
        })
        .collect::<Result<_, _>>()?;
    let mut source = SampleSource::new(&args.instance.instance, args.axes).context("source")?;
    source.set_next_sequence(args.first_sequence);
    let mut frame = vec![AxisSample::default(); args.axes];
    let publish_times = args
        .publish_times
        .as_deref()
        .map(crate::publish_times::PublishTimes::open)
        .transpose()?;
    let t0 = clock::monotonic_ns() + 1_000_000;
    let mut k: u64 = 0;
    let mut errors = 0u64;
    // Frames published after the next one was due: the simulation took
    // longer than the period, or the source was stalled past a due time.
    let mut late = 0u64;
    // The simulation's time a frame: total and largest, ns.
    let (mut sim_ns, mut sim_max_ns) = (0u64, 0u64);
    while !stop.load(std::sync::atomic::Ordering::Relaxed) && args.frames.is_none_or(|n| k < n) {
        // Frame k describes the motion at t0 + k·T: that instant is its
        // `sample_time_ns` (docs/wire-format.md), whenever it is sent. Its counts are computed
        // before that instant (as a capture unit has them latched at it), so
        // that it goes out as soon as the source wakes, with no simulation
        // time in between.
        let due = t0 + k * period_ns;
        let started = clock::monotonic_ns();
        for (s, sim) in frame.iter_mut().zip(&mut sims) {
            let (sample, edge_age_ns) = sim.next(k);
            *s = AxisSample::with_edge_age(
                sample.count as i32,
                (args.ff * sample.truth.alpha) as f32,
                edge_age_ns,
            );
        }
        let took = clock::monotonic_ns().saturating_sub(started);
        (sim_ns, sim_max_ns) = (sim_ns + took, sim_max_ns.max(took));
        // Unpaced (a throughput test), frames run ahead of the clock and have
        // no due instant: each is stamped when it is sent.
        let sample_time = if args.no_pacing {
            clock::monotonic_ns()
        } else {
            clock::sleep_until_ns(due);
            due
        };
        if let Some(times) = &publish_times {
            times.set(k, clock::monotonic_ns());
        }
        if source.publish_slice(sample_time, &frame).is_err() {
            errors += 1;
        }
        k += 1;
        late += u64::from(!args.no_pacing && clock::monotonic_ns() > t0 + k * period_ns);
    }
    let elapsed = (clock::monotonic_ns().saturating_sub(t0)) as f64 / 1e9;
    // Give the server time to take the last frames before the publisher goes.
    let linger_end = clock::monotonic_ns() + args.linger_ms * 1_000_000;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) && clock::monotonic_ns() < linger_end {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let sim_mean_us = sim_ns as f64 / k.max(1) as f64 / 1e3;
    let sim_max_us = sim_max_ns as f64 / 1e3;
    warn_if_slow(args, late, k, sim_mean_us, sim_max_us);
    if args.json {
        println!(
            "{}",
            serde_json::json!({"frames": k, "errors": errors, "late": late, "simulate_mean_us": sim_mean_us, "simulate_max_us": sim_max_us, "first_sequence": args.first_sequence, "duration_s": elapsed, "encoder": args.encoder.json()})
        );
    } else {
        eprintln!(
            "encoder-estimator source: published {k} frames of {} axes ({errors} errors, {late} late) in {elapsed:.1} s",
            args.axes
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cli::{Cli, Command};
    use clap::Parser;

    #[test]
    fn irregular_sine_scales_its_amplitude_per_axis_works() {
        let cli = Cli::try_parse_from([
            "encoder-estimator",
            "source",
            "--profile",
            "irregular-sine",
            "--speed-rpm",
            "600",
            "--freq-hz",
            "2",
        ])
        .expect("valid flags");
        let Command::Source(args) = cli.command else {
            panic!("not source")
        };
        // Axis 1 of 2 runs at 1.5 × 600 r/min = 30π rad/s.
        let Profile::IrregularSine { omega_amp, freq_hz } = axis_profile(&args, 1, 2, 1.0, 150e-6)
        else {
            panic!("not the irregular sine")
        };
        assert!(
            (omega_amp - 30.0 * std::f64::consts::PI).abs() < 1e-12,
            "{omega_amp}"
        );
        assert_eq!(freq_hz, 2.0);
    }
}
