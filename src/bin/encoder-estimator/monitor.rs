//! `monitor`: one line a second from a running server's stats service.

use crate::cli::MonitorArgs;
use anyhow::{Context, bail};
use encoder_estimator::ipc::client::StatsStream;
use std::time::Duration;

pub(crate) fn run(args: &MonitorArgs) -> anyhow::Result<()> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!(
            "--timeout {}: must be a number of seconds > 0",
            args.timeout
        );
    }
    let instance = &args.instance.instance;
    let mut stats = StatsStream::new(instance).context("monitor")?;
    let timeout = Duration::from_secs_f64(args.timeout);
    let mut printed = 0u64;
    let mut last: Option<(u64, u64)> = None;
    while args.count.is_none_or(|n| printed < n) {
        let Some(s) = stats.next_timeout(timeout)? else {
            bail!(
                "no server statistics on instance `{instance}` within {:.1} s: is `encoder-estimator serve --instance {instance}` running?",
                args.timeout
            );
        };
        let rate = match last {
            Some((frames, up)) if s.uptime_ns > up => {
                (s.frames - frames.min(s.frames)) as f64 / ((s.uptime_ns - up) as f64 / 1e9)
            }
            _ => s.interval_frames as f64,
        };
        last = Some((s.frames, s.uptime_ns));
        if args.json {
            println!(
                "{}",
                serde_json::json!({
                    "uptime_s": s.uptime_ns as f64 / 1e9, "frames": s.frames, "rate_hz": rate,
                    "misses": s.misses, "lost": s.lost, "rejected": s.rejected, "duplicates": s.duplicates,
                    "e2e_p99_ns": s.e2e_p99_ns, "e2e_max_ns": s.e2e_max_ns,
                    "compute_p99_ns": s.compute_p99_ns, "axes": s.axis_count,
                })
            );
        } else {
            println!(
                "{:>8.1} s  frames {:>10}  rate {:>8.0}/s  misses {:>6}  lost {:>6}  rejected {:>4}  e2e p99 {:>7.1} µs  max {:>8.1} µs  compute p99 {:>5.1} µs",
                s.uptime_ns as f64 / 1e9,
                s.frames,
                rate,
                s.misses,
                s.lost,
                s.rejected,
                s.e2e_p99_ns as f64 / 1e3,
                s.e2e_max_ns as f64 / 1e3,
                s.compute_p99_ns as f64 / 1e3
            );
        }
        printed += 1;
    }
    Ok(())
}
