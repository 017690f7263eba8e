//! Prints the estimates of axis 0 (and the frame flags) a few times a second.
//!
//! `cargo run --release --example estimate_subscriber [INSTANCE]`

use encoder_estimator::ipc::abi::frame_flags;
use encoder_estimator::ipc::client::EstimateStream;
use std::io::Write;
use std::time::{Duration, Instant};

const PRINT_EVERY: Duration = Duration::from_millis(250);

fn main() -> Result<(), Box<dyn core::error::Error>> {
    let instance = std::env::args().nth(1).unwrap_or_else(|| "default".into());
    let mut estimates = EstimateStream::new(&instance)?;
    // writeln! rather than println!: a closed pipe (`| head`) ends the
    // program quietly instead of panicking.
    let mut out = std::io::stdout().lock();
    if writeln!(out, "waiting for estimates on instance {instance}").is_err() {
        return Ok(());
    }

    let mut frames = 0u64;
    let mut next_print = Instant::now();
    loop {
        let Some(frame) = estimates.next_timeout(Duration::from_secs(1))? else {
            if writeln!(
                out,
                "no estimates for 1 s (is `encoder-estimator serve --instance {instance}` running?)"
            )
            .is_err()
            {
                return Ok(());
            }
            continue;
        };
        frames += 1;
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
}
