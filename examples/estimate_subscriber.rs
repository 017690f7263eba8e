//! Prints the estimates of axis 0 (and the frame flags) a few times a second.
//!
//! `cargo run --release --example estimate_subscriber [INSTANCE] [FRAMES]`
//!
//! With FRAMES, it stops after FRAMES frames (or 2 s without one) and prints
//! the delivery latency (receive − sample time) p50 and p99 on stderr, as
//! `examples/c/subscriber.c` does: `frames N p50_ns X p99_ns Y`.

use encoder_estimator::ipc::abi::frame_flags;
use encoder_estimator::ipc::client::{EstimateStream, monotonic_now_ns};
use std::io::Write;
use std::time::{Duration, Instant};

const PRINT_EVERY: Duration = Duration::from_millis(250);

fn main() -> Result<(), Box<dyn core::error::Error>> {
    let mut args = std::env::args().skip(1);
    let instance = args.next().unwrap_or_else(|| "default".into());
    let wanted: usize = args.next().map_or(Ok(0), |a| a.parse())?;
    // Allocated before the first frame: the loop only writes into it.
    let mut latency: Vec<u64> = Vec::with_capacity(wanted);
    let mut estimates = EstimateStream::new(&instance)?;
    // writeln! rather than println!: a closed pipe (`| head`) ends the
    // program quietly instead of panicking.
    let mut out = std::io::stdout().lock();
    if writeln!(out, "waiting for estimates on instance {instance}").is_err() {
        return Ok(());
    }

    let mut frames = 0u64;
    let mut next_print = Instant::now();
    while wanted == 0 || latency.len() < wanted {
        let timeout = Duration::from_secs(if wanted == 0 { 1 } else { 2 });
        let next = estimates.next_timeout(timeout)?;
        let now_ns = monotonic_now_ns();
        if next.is_none() && wanted > 0 && frames > 0 {
            break; // the source stopped
        }
        let Some(frame) = next else {
            if writeln!(
                out,
                "no estimates for {} s (is `encoder-estimator serve --instance {instance}` running?)",
                timeout.as_secs()
            )
            .is_err()
            {
                return Ok(());
            }
            continue;
        };
        frames += 1;
        if wanted > 0 {
            latency.push(now_ns.saturating_sub(frame.header().sample_time_ns));
        }
        if Instant::now() < next_print {
            continue;
        }
        next_print += PRINT_EVERY;
        let h = frame.header();
        let Some(axis0) = frame.estimates().first() else {
            continue;
        };
        let flag = |bit, name| if h.flags & bit != 0 { name } else { "" };
        let line = writeln!(
            out,
            "#{:>8} ({frames} frames) θ {:>10.3} rad  ω {:>9.3} rad/s  α {:>10.1} rad/s²  status {:#x} {}{}{}{}{}{}{}",
            h.sequence,
            axis0.position,
            axis0.velocity,
            axis0.acceleration,
            axis0.status,
            flag(frame_flags::LATE, "LATE "),
            flag(frame_flags::GAP, "GAP "),
            flag(frame_flags::REINIT, "REINIT "),
            flag(frame_flags::STALE, "STALE "),
            flag(frame_flags::REJECTED, "REJECTED "),
            flag(frame_flags::RETUNED, "RETUNED "),
            flag(frame_flags::TIME_MISMATCH, "TIME_MISMATCH "),
        );
        if line.is_err() {
            return Ok(());
        }
    }
    if !latency.is_empty() {
        latency.sort_unstable();
        let at = |q: f64| latency[((latency.len() as f64 * q) as usize).min(latency.len() - 1)];
        eprintln!(
            "frames {} p50_ns {} p99_ns {}",
            latency.len(),
            at(0.5),
            at(0.99)
        );
    }
    Ok(())
}
