//! `serve`: the estimation server.

use crate::cli::ServeArgs;
use anyhow::{Context, bail};
use encoder_estimator::config::ServerConfig;
use encoder_estimator::metrics::{Percentiles, RunSummary};
use encoder_estimator::rt::metrics_http::{MetricsErrorKind, MetricsExporter};
use encoder_estimator::rt::preflight::PreflightError;
use encoder_estimator::rt::server::{self, ServerError, ServerOptions, WaitStrategy};
use encoder_estimator::rt::{sched, signals};
use std::sync::Arc;
use std::time::Duration;

/// Whether `--margin-us` is on this process's command line (`serve` runs
/// only as its own process: the bench starts it by its argv).
fn margin_given() -> bool {
    std::env::args().any(|a| a == "--margin-us" || a.starts_with("--margin-us="))
}

/// Turn the command line into validated server options (no service is created here).
pub(crate) fn options(args: &ServeArgs) -> anyhow::Result<ServerOptions> {
    let config = match &args.config {
        Some(path) => ServerConfig::from_file(path)?,
        None => ServerConfig::uniform(args.axes, args.period_us, &args.filter)
            .map_err(crate::cli::flagged)?,
    };
    let period_us = config.period_s * 1e6;
    let budget_us = args.budget_us.unwrap_or(period_us);
    if !(budget_us.is_finite() && budget_us > 0.0) {
        bail!("--budget-us {budget_us}: must be a number > 0");
    }
    if !(args.margin_us.is_finite() && args.margin_us >= 0.0 && args.margin_us < period_us) {
        // The user may not have given --margin-us at all: say it is the default.
        let given = if !margin_given() {
            format!("--margin-us {} (the default)", args.margin_us)
        } else {
            format!("--margin-us {}", args.margin_us)
        };
        bail!(
            "{given}: must be between 0 and the period ({period_us} µs); give a smaller --margin-us"
        );
    }
    let priority = args.priority.unwrap_or(match args.wait {
        WaitStrategy::Spin => 0,
        _ => 80,
    });
    crate::cli::check_priority(priority)?;
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration {d}: must be a number of seconds > 0");
        }
    }
    if args.frames == Some(0) {
        bail!("--frames 0: must be at least 1");
    }
    if args.stale_periods == 0 {
        bail!("--stale-periods 0: must be at least 1");
    }
    if args.switch_after_ms == 0 {
        bail!("--switch-after-ms 0: must be at least 1");
    }
    let cpu = match args.cpu {
        Some(c) => Some(crate::cli::check_cpu(c)?),
        None => sched::last_cpu(),
    };
    if !(args.metrics_linger.is_finite() && args.metrics_linger >= 0.0) {
        bail!(
            "--metrics-linger {}: must be a number of seconds ≥ 0",
            args.metrics_linger
        );
    }
    let budget_ns = (budget_us * 1e3).round() as u64;
    // Bound here, before any iceoryx2 service exists: a bad address is a one-line error.
    let metrics = match &args.metrics_addr {
        Some(addr) => Some(Arc::new(
            MetricsExporter::bind(addr, &args.instance.instance, budget_ns).map_err(|e| {
                // The flag here; the library says only the address and what failed.
                match &e.kind {
                    MetricsErrorKind::NotAnAddress(cause) => {
                        anyhow::anyhow!("--metrics-addr {addr}: not an IP:PORT address ({cause})")
                    }
                    MetricsErrorKind::Listen(cause) => {
                        anyhow::anyhow!("--metrics-addr {addr}: cannot listen: {cause}")
                    }
                    MetricsErrorKind::Thread(cause) => anyhow::anyhow!(
                        "--metrics-addr {addr}: cannot start the HTTP thread: {cause}"
                    ),
                    _ => anyhow::Error::new(e).context("--metrics-addr"),
                }
            })?,
        )),
        None => None,
    };
    Ok(ServerOptions {
        instance: args.instance.instance.clone(),
        config,
        wait: args.wait,
        cpu,
        priority,
        budget_ns,
        margin_ns: (args.margin_us * 1e3).round() as u64,
        stale_periods: args.stale_periods,
        switch_after: Duration::from_millis(args.switch_after_ms),
        frames: args.frames,
        duration: args.duration.map(Duration::from_secs_f64),
        hist_dir: args.hist_dir.clone(),
        config_path: args.config.clone(),
        fsync: (args.fsync_ms > 0).then(|| Duration::from_millis(args.fsync_ms)),
        metrics,
    })
}

/// The server's error, with the flag that gave the value it refused.
fn flagged(e: ServerError) -> anyhow::Error {
    match &e {
        ServerError::Preflight(PreflightError::HistDir { dir, step, source }) => anyhow::anyhow!(
            "--hist-dir {}: {step}: {source}; refusing to start a run whose evidence could not be written",
            dir.display()
        ),
        ServerError::Preflight(PreflightError::HistDirInUse { dir }) => anyhow::anyhow!(
            "--hist-dir {} is in use by another running server; give each server its own --hist-dir",
            dir.display()
        ),
        ServerError::AlreadyRunning(_) => anyhow::anyhow!("{e}; stop it or use --instance NAME"),
        _ => e.into(),
    }
}

pub(crate) fn run(args: &ServeArgs) -> anyhow::Result<()> {
    let opts = options(args)?;
    if let Some(m) = &opts.metrics {
        eprintln!(
            "encoder-estimator serve: metrics at http://{}/metrics",
            m.local_addr()
        );
    }
    let summary = server::run(&opts).map_err(flagged).context("serve")?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_summary(&summary);
    }
    if opts.metrics.is_some() && args.metrics_linger > 0.0 {
        linger(Duration::from_secs_f64(args.metrics_linger));
    }
    Ok(())
}

/// Keep the process (and so the endpoint, which serves the final values) up
/// for `d`, or until SIGINT/SIGTERM.
fn linger(d: Duration) {
    use std::io::Write;
    let _ = std::io::stdout().flush();
    let end = std::time::Instant::now() + d;
    while std::time::Instant::now() < end && !signals::termination_requested() {
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

fn line(name: &str, p: &Percentiles, count: u64) -> String {
    format!(
        "# {name:<8} C: {count:>9}  p50: {:>8.1}  p99: {:>8.1}  p99.9: {:>8.1}  p99.99: {:>8.1}  Max: {:>9.1} µs",
        us(p.p50),
        us(p.p99),
        us(p.p999),
        us(p.p9999),
        us(p.max)
    )
}

/// A cyclictest-like summary on stdout.
pub(crate) fn print_summary(s: &RunSummary) {
    println!(
        "encoder-estimator serve: {} frames in {:.1} s ({} axes, wait {}, {}, cpu {}), {:.1} % CPU",
        s.counters.frames,
        s.duration_s,
        s.axes,
        s.wait,
        s.policy,
        s.cpu.map_or("-".into(), |c| c.to_string()),
        s.cpu_percent
    );
    let n = s.counters.frames;
    println!("{}", line("e2e", &s.e2e_ns, n));
    println!("{}", line("compute", &s.compute_ns, n));
    println!("{}", line("wakeup", &s.wakeup_ns, n));
    println!(
        "# misses: {} of {} frames over {:.1} µs ({} of them arrived older than that: their source sent them late); {}; RT-thread heap allocations after start-up: {} ours, {} in iceoryx2 ({} of its blocks from the RT pool)",
        s.counters.misses,
        s.counters.frames,
        us(s.budget_ns),
        s.late_arrivals,
        // Every other counter, as `counters!` defines them.
        s.counters.listed(&["misses", "frames"]),
        s.rt_allocations,
        s.ipc_allocations,
        s.ipc_pool_allocations
    );
}
