//! `bench`: the whole pipeline on this machine, per wait mode, against the
//! raw iceoryx2 floor measured in the same run.
//!
//! For each mode the bench re-executes its own binary as separate processes
//! on a fresh instance: `serve`, a `bench-child --role subscriber` and a
//! `source`; then the same source and subscriber through a `bench-child
//! --role forwarder` (copy, no filter) on another instance — the floor. The
//! subscriber measures delivery latency (its receive time − the instant the
//! source published the frame, which the source stores in a shared file,
//! [`crate::publish_times`]) and the age of the data (its receive time − the
//! frame's `sample_time_ns`, the instant the counts describe) for every frame,
//! CLOCK_MONOTONIC.
//!
//! Pinning: on 2 CPUs the server (or forwarder) is alone on the last CPU and
//! source and subscriber share CPU 0, where the subscriber blocks on the
//! event (a same-core busy-poll would cost a whole scheduler slice). The
//! subscriber runs at SCHED_FIFO 75 above the source (70): delivery is
//! measured from the publish instant, so the source's own wake-up jitter (and
//! a late wake-up caused by the subscriber's few µs of work) never enters it
//! (it is in the age), while a subscriber preempted by the source's
//! simulation (≈ 1.9 µs per axis with its 10 MHz edge times, 40 ns without:
//! 64 axes take 119 µs of the 150 µs period, `cargo bench --bench edges --
//! source`; the source computes a frame before its due instant) would.
//! With 3 or more CPUs the subscriber gets its own CPU and busy-polls in the
//! spin and hybrid modes.
//!
//! Children never outlive the bench: each is spawned with
//! `PR_SET_PDEATHSIG(SIGKILL)`, held in a guard that SIGKILLs it by PID on
//! drop, and stopped SIGTERM-then-SIGKILL on Ctrl-C or when a sibling dies.

mod cyclictest;
mod path;
mod plot;
mod procs;
mod report;

use cyclictest::*;
use path::*;
use plot::*;
use procs::*;
use report::*;

use crate::bench_child::SubscriberReport;
use crate::cli::{self, BenchArgs, BenchChildArgs, ServeArgs, SourceArgs, ToArgv, WaitStrategy};
use anyhow::{Context, anyhow, bail};
use encoder_estimator::metrics::{Percentiles, RunSummary};
use encoder_estimator::rt::{sched, signals};
use serde::Serialize;
use std::io::{BufRead, BufReader};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long a child may take to open its ports (a loaded machine is slow).
const START_TIMEOUT: Duration = Duration::from_secs(30);
/// After the source ends: how long the others get to finish by themselves.
const DRAIN_GRACE: Duration = Duration::from_secs(2);
/// SIGTERM → SIGKILL.
const KILL_GRACE: Duration = Duration::from_secs(3);
/// Source SCHED_FIFO priority (below the subscriber and the server).
const SOURCE_PRIORITY: i32 = 70;
/// Subscriber SCHED_FIFO priority when it blocks (above the source it shares a CPU with).
const SUBSCRIBER_PRIORITY: i32 = 75;

/// The bench's validated flags: one clear line per bad flag, before any process starts.
struct Plan {
    frames: u64,
    budget_us: f64,
    prefix: String,
    hist_root: PathBuf,
    /// `hist_root` is ours (no --hist-dir): removed at the end.
    temp: bool,
    /// The source's capture clock: its default where the filter reads edge
    /// times, else 0 (finding each axis's last edge costs the source ≈ 1.9 µs
    /// an axis, which at 4096 axes stretched every period to 7.6 ms).
    edge_clock_mhz: Option<f64>,
}

/// The source's `--edge-clock-mhz` for a server running `filter`: its
/// default (`None`) where the filter reads edge times, else 0.
fn source_edge_clock(filter: &str) -> Option<f64> {
    let edges = encoder_estimator::filter::FilterSpec::parse(filter)
        .is_ok_and(|s| s.kind.uses_edge_times());
    (!edges).then_some(0.0)
}

fn plan(args: &BenchArgs) -> anyhow::Result<Plan> {
    if args.wait.is_empty() {
        bail!("--wait: give at least one of spin, hybrid, event");
    }
    encoder_estimator::config::ServerConfig::uniform(args.axes, args.period_us, &args.filter)
        .map_err(crate::cli::flagged)?;
    let budget_us = args.budget_us.unwrap_or(args.period_us);
    if !(budget_us.is_finite() && budget_us > 0.0) {
        bail!("--budget-us {budget_us}: must be a number > 0");
    }
    let frames = match args.soak {
        Some(sec) if !(sec.is_finite() && sec > 0.0) => {
            bail!("--soak {sec}: must be a number of seconds > 0")
        }
        Some(sec) => (sec * 1e6 / args.period_us).ceil() as u64,
        None => args.frames,
    };
    if frames == 0 {
        bail!("--frames 0: must be at least 1");
    }
    if let Some(p) = &args.plot {
        if p.extension().and_then(|e| e.to_str()) != Some("png") {
            bail!("--plot {}: must be a .png file", p.display());
        }
        crate::cli::check_output_file("--plot", p)?;
    }
    let prefix = args
        .instance_prefix
        .clone()
        .unwrap_or_else(|| format!("bench-{}", std::process::id()));
    encoder_estimator::ipc::services::ServiceNames::new(&format!("{prefix}-spin-floor"))
        .map_err(|e| anyhow!("--instance-prefix {prefix}: {e}"))?;
    let (hist_root, temp) = match &args.hist_dir {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("encoder-estimator-bench-{}", std::process::id())),
            true,
        ),
    };
    std::fs::create_dir_all(&hist_root)
        .with_context(|| format!("cannot create {}", hist_root.display()))?;
    Ok(Plan {
        frames,
        budget_us,
        prefix,
        hist_root,
        temp,
        edge_clock_mhz: source_edge_clock(&args.filter),
    })
}

/// A progress bar over every path's frames, on a terminal only.
fn progress_bar(total_frames: u64) -> Option<indicatif::ProgressBar> {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal().then(|| {
        let pb = indicatif::ProgressBar::new(total_frames);
        pb.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames  {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        pb
    })
}

/// Each `--wait` mode's paths in turn: the server path, then (without
/// `--no-floor`) the floor path. Stops at the first failure (returned with
/// the modes measured before it) or termination request.
fn run_modes(
    procs: &mut Procs,
    ctx: &Ctx<'_>,
    paths_per_mode: usize,
) -> (Vec<ModeResult>, Option<anyhow::Error>) {
    let (args, frames, budget_us) = (ctx.args, ctx.plan.frames, ctx.plan.budget_us);
    let prefix = &ctx.plan.prefix;
    let mut modes: Vec<ModeResult> = Vec::new();
    let mut failure: Option<anyhow::Error> = None;
    for (k, &mode) in args.wait.iter().enumerate() {
        let name = mode.name();
        let server = run_path(procs, ctx, mode, &format!("{prefix}-{name}"), false);
        let server = match server {
            Ok(r) => r,
            Err(e) => {
                failure = Some(e);
                break;
            }
        };
        let floor = if args.no_floor || server.interrupted {
            None
        } else {
            let instance = format!("{prefix}-{name}-floor");
            run_path(procs, ctx, mode, &instance, true)
                .map_err(|e| failure = Some(e))
                .ok()
        };
        if let Some(pb) = &procs.progress {
            pb.set_position(frames * ((k + 1) * paths_per_mode) as u64);
        }
        modes.push(ModeResult::new(
            name,
            &server,
            floor.as_ref(),
            frames,
            budget_us,
        ));
        if failure.is_some() || signals::termination_requested() {
            break;
        }
    }
    (modes, failure)
}

/// Run the bench.
pub(crate) fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let plan = plan(args)?;
    let Plan {
        frames,
        budget_us,
        temp,
        ..
    } = plan;
    let hist_root = &plan.hist_root;
    signals::install_termination_handler();
    let place = placement();
    let cpus = sched::cpu_count();
    let ctx = Ctx {
        args,
        plan: &plan,
        place,
        subscriber_spins: cpus >= 3,
    };
    let paths_per_mode = if args.no_floor { 1 } else { 2 };
    let mut procs = Procs {
        list: Vec::new(),
        all_pids: Vec::new(),
        progress: progress_bar(frames * (args.wait.len() * paths_per_mode) as u64),
    };

    // ---- per mode: the server path, then the floor path ----
    let (modes, failure) = run_modes(&mut procs, &ctx, paths_per_mode);
    if let Some(pb) = procs.progress.take() {
        pb.finish_and_clear();
    }
    if let Some(e) = failure {
        procs.stop_all();
        if temp {
            let _ = std::fs::remove_dir_all(hist_root);
        }
        return Err(e);
    }
    let interrupted = signals::termination_requested();

    let cyclic = if args.cyclictest && !interrupted {
        let r = cyclictest(&ctx)?;
        if r.is_none() {
            eprintln!(
                "bench: cyclictest is not installed (apt-get install rt-tests); no comparison"
            );
        }
        r
    } else {
        None
    };

    // ---- report ----
    let report = Report::new(
        args,
        cpus,
        place,
        modes,
        cyclic,
        procs.all_pids.clone(),
        budget_us,
    );
    // The results first: a plot that fails after the run must not lose them.
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report, args, budget_us);
    }
    if let Some(p) = &args.plot {
        plot(p, &report, hist_root).map_err(|e| {
            anyhow!(
                "--plot {}: cannot draw: {}",
                p.display(),
                crate::cli::plain(&e)
            )
        })?;
    }
    if temp {
        let _ = std::fs::remove_dir_all(hist_root);
    }
    if interrupted {
        bail!("interrupted: the table shows what was measured before the signal");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdict_reads_like_the_contract() {
        assert_eq!(
            verdict(0, 0, 200_000, 150.0, 90_000),
            "deadline met: 0 of 200000 frames over 150 µs"
        );
        assert_eq!(
            verdict(12, 0, 200_000, 150.0, 4_100_000),
            "deadline missed: 12 of 200000 frames over 150 µs (worst 4.1 ms)"
        );
    }

    #[test]
    fn source_computes_edge_times_only_for_a_filter_that_reads_them_works() {
        for f in ["sslkf", "sslkf:p0=900", "sdkf", "pll:bw=500", "m-method"] {
            assert_eq!(source_edge_clock(f), Some(0.0), "{f}");
        }
        for f in [
            "sslkf:edges",
            "sslkf-f64:edges",
            "mt-method",
            "sslkf:p0=900,edges",
        ] {
            assert_eq!(source_edge_clock(f), None, "{f}");
        }
    }

    #[test]
    fn cyclictest_counts_buckets_over_the_budget_and_overflows() {
        let text = "000149 000010\n000150 000003\n000151 000002\n000299 000001\n# Total: 000000016\n# Max Latencies: 00412\n# Histogram Overflows: 00004\n";
        let sut = parse_cyclictest(text, "c".into(), 20, 150.0);
        assert_eq!(sut.over_budget, 7);
        assert_eq!(sut.overflows, 4);
        assert_eq!(sut.max_us, Some(412));
    }
}
