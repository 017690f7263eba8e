//! `bench`: the whole pipeline on this machine, per wait mode, against the
//! raw iceoryx2 floor measured in the same run.
//!
//! For each mode the bench re-executes its own binary as separate processes
//! on a fresh instance: `serve`, a `bench-child --role subscriber` and a
//! `source`; then the same source and subscriber through a `bench-child
//! --role forwarder` (copy, no filter) on another instance — the floor. The
//! subscriber measures delivery latency (its receive time − the frame's
//! `sample_time_ns`, CLOCK_MONOTONIC) for every frame.
//!
//! Pinning: on 2 CPUs the server (or forwarder) is alone on the last CPU and
//! source and subscriber share CPU 0, where the subscriber blocks on the
//! event (a same-core busy-poll would cost a whole scheduler slice). The
//! subscriber runs at SCHED_FIFO 75 above the source (70): `sample_time_ns`
//! is stamped at latch time, so the source's own jitter (and a late latch
//! caused by the subscriber's few µs of work) never enters the delivery
//! latency, while a subscriber preempted by the source's simulation (≈ 30 ns
//! per axis: 4096 axes take most of a period) would.
//! With 3 or more CPUs the subscriber gets its own CPU and busy-polls in the
//! spin and hybrid modes.
//!
//! Children never outlive the bench: each is spawned with
//! `PR_SET_PDEATHSIG(SIGKILL)`, held in a guard that SIGKILLs it by PID on
//! drop, and stopped SIGTERM-then-SIGKILL on Ctrl-C or when a sibling dies.

use crate::bench_child::SubscriberReport;
use crate::cli::{BenchArgs, WaitStrategy};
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

/// Who runs where.
#[derive(Debug, Clone, Copy, Serialize)]
struct Placement {
    server: usize,
    source: usize,
    subscriber: usize,
}

fn placement() -> Placement {
    let mut ids: Vec<usize> = core_affinity::get_core_ids()
        .unwrap_or_default()
        .into_iter()
        .map(|c| c.id)
        .collect();
    ids.sort_unstable();
    let first = ids.first().copied().unwrap_or(0);
    let last = ids.last().copied().unwrap_or(0);
    let subscriber = if ids.len() >= 3 { ids[1] } else { first };
    Placement {
        server: last,
        source: first,
        subscriber,
    }
}

/// One child process, its output lines, and whether we asked it to stop.
struct Proc {
    label: String,
    pid: u32,
    child: Child,
    stdout: Arc<Mutex<Vec<String>>>,
    stderr: Arc<Mutex<Vec<String>>>,
    status: Option<ExitStatus>,
    stopped_by_us: bool,
    readers: Vec<std::thread::JoinHandle<()>>,
}

impl Proc {
    fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.status = Some(s);
            }
        }
        self.status
    }

    fn signal(&mut self, sig: libc::c_int) {
        if self.poll().is_none() {
            // SAFETY: kill(2) on the PID of a child we have not reaped yet
            // (so the PID cannot have been reused); no memory is involved.
            unsafe { libc::kill(self.pid as libc::pid_t, sig) };
        }
    }

    fn stderr_tail(&self, n: usize) -> String {
        let lines = self.stderr.lock().map(|l| l.clone()).unwrap_or_default();
        let start = lines.len().saturating_sub(n);
        lines[start..].join("\n")
    }

    fn has_line(&self, stdout: bool, pred: impl Fn(&str) -> bool) -> bool {
        let v = if stdout { &self.stdout } else { &self.stderr };
        v.lock().is_ok_and(|l| l.iter().any(|s| pred(s)))
    }
}

fn describe(status: ExitStatus) -> String {
    if let Some(sig) = status.signal() {
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGTERM => " (SIGTERM)",
            libc::SIGINT => " (SIGINT)",
            libc::SIGBUS => " (SIGBUS)",
            _ => "",
        };
        format!("killed by signal {sig}{name}")
    } else {
        format!("exit status {}", status.code().unwrap_or(-1))
    }
}

/// Every child of the bench; dropping it SIGKILLs and reaps whatever is left, by PID.
struct Procs {
    list: Vec<Proc>,
    all_pids: Vec<u32>,
    progress: Option<indicatif::ProgressBar>,
}

impl Drop for Procs {
    fn drop(&mut self) {
        for p in &mut self.list {
            p.signal(libc::SIGKILL);
            let _ = p.child.wait();
        }
    }
}

fn reader(
    stream: impl std::io::Read + Send + 'static,
    sink: Arc<Mutex<Vec<String>>>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            if let Ok(mut v) = sink.lock() {
                v.push(line);
            }
        }
    })
}

impl Procs {
    fn say(&self, msg: &str) {
        match &self.progress {
            Some(pb) => pb.suspend(|| eprintln!("{msg}")),
            None => eprintln!("{msg}"),
        }
    }

    /// Spawn `args` of our own binary; returns its index.
    fn spawn(&mut self, label: String, args: &[String]) -> anyhow::Result<usize> {
        let exe = std::env::current_exe().context("cannot find the bench's own binary")?;
        let mut cmd = Command::new(exe);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        // SAFETY: runs in the forked child before exec. prctl(2), getppid(2) and
        // _exit(2) are async-signal-safe and touch no memory of the parent; no
        // allocation or lock happens here. The PDEATHSIG makes the kernel SIGKILL
        // the child when the bench dies, even by SIGKILL; the getppid check closes
        // the race where the bench died before the prctl.
        let parent = std::process::id() as libc::pid_t;
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(
                    libc::PR_SET_PDEATHSIG,
                    libc::SIGKILL as libc::c_ulong,
                    0,
                    0,
                    0,
                ) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                Ok(())
            });
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("cannot start {label}"))?;
        let pid = child.id();
        let stdout = Arc::new(Mutex::new(Vec::new()));
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let mut readers = Vec::new();
        if let Some(s) = child.stdout.take() {
            readers.push(reader(s, Arc::clone(&stdout)));
        }
        if let Some(s) = child.stderr.take() {
            readers.push(reader(s, Arc::clone(&stderr)));
        }
        self.say(&format!("bench: started {label} pid {pid}"));
        self.all_pids.push(pid);
        self.list.push(Proc {
            label,
            pid,
            child,
            stdout,
            stderr,
            status: None,
            stopped_by_us: false,
            readers,
        });
        Ok(self.list.len() - 1)
    }

    /// A child that ended on its own with a failure, if any.
    fn crashed(&mut self) -> Option<anyhow::Error> {
        for p in &mut self.list {
            if let Some(s) = p.poll() {
                if !s.success() && !p.stopped_by_us {
                    let tail = p.stderr_tail(5);
                    return Some(anyhow!(
                        "{} (pid {}) died: {}{}",
                        p.label,
                        p.pid,
                        describe(s),
                        if tail.is_empty() {
                            String::new()
                        } else {
                            format!("; its last output:\n{tail}")
                        }
                    ));
                }
            }
        }
        None
    }

    /// Wait until child `i` prints a line that `pred` accepts.
    fn wait_ready(
        &mut self,
        i: usize,
        stdout: bool,
        pred: impl Fn(&str) -> bool,
    ) -> anyhow::Result<()> {
        let deadline = Instant::now() + START_TIMEOUT;
        loop {
            if self.list[i].has_line(stdout, &pred) {
                return Ok(());
            }
            if let Some(e) = self.crashed() {
                return Err(e);
            }
            if let Some(s) = self.list[i].poll() {
                bail!(
                    "{} (pid {}) exited before it was ready: {}",
                    self.list[i].label,
                    self.list[i].pid,
                    describe(s)
                );
            }
            if signals::termination_requested() {
                bail!("interrupted");
            }
            if Instant::now() >= deadline {
                bail!(
                    "{} (pid {}) did not start within {} s",
                    self.list[i].label,
                    self.list[i].pid,
                    START_TIMEOUT.as_secs()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// SIGTERM every live child, wait `KILL_GRACE`, SIGKILL and reap the rest.
    fn stop_all(&mut self) {
        for p in &mut self.list {
            if p.poll().is_none() {
                p.stopped_by_us = true;
                p.signal(libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + KILL_GRACE;
        while Instant::now() < deadline && self.list.iter_mut().any(|p| p.poll().is_none()) {
            std::thread::sleep(Duration::from_millis(10));
        }
        for p in &mut self.list {
            p.signal(libc::SIGKILL);
            if p.status.is_none() {
                p.status = p.child.wait().ok();
            }
            // The pipes are closed now: the readers have every line.
            for r in p.readers.drain(..) {
                let _ = r.join();
            }
        }
    }

    /// Forget the reaped children of the last path.
    fn clear(&mut self) {
        self.list.retain_mut(|p| p.poll().is_none());
    }
}

/// One measured path (server or floor) of a mode.
struct PathResult {
    delivery: SubscriberReport,
    summary: Option<RunSummary>,
    head_pid: u32,
    interrupted: bool,
}

/// Everything a path needs to know.
struct Ctx<'a> {
    args: &'a BenchArgs,
    frames: u64,
    budget_us: f64,
    place: Placement,
    subscriber_spins: bool,
    hist_root: PathBuf,
}

fn s<T: ToString>(v: T) -> String {
    v.to_string()
}

fn run_path(
    procs: &mut Procs,
    ctx: &Ctx<'_>,
    mode: WaitStrategy,
    instance: &str,
    floor: bool,
) -> anyhow::Result<PathResult> {
    let a = ctx.args;
    let name = mode.name();
    let mode_dir = ctx.hist_root.join(name);
    let sub_dir = mode_dir.join(if floor { "floor" } else { "subscriber" });
    let _ = std::fs::remove_file(sub_dir.join("delivery.json"));
    let period_s = a.period_us * 1e-6;
    let cap_s = ctx.frames as f64 * period_s + 60.0;
    let common = |v: &mut Vec<String>| {
        v.extend([
            s("--instance"),
            s(instance),
            s("--axes"),
            s(a.axes),
            s("--period-us"),
            s(a.period_us),
        ]);
    };

    // ---- the head: server or forwarder, alone on the last CPU ----
    let head = if floor {
        let mut v = vec![s("bench-child"), s("--role"), s("forwarder")];
        common(&mut v);
        v.extend([
            s("--wait"),
            s(name),
            s("--frames"),
            s(ctx.frames),
            s("--cpu"),
            s(ctx.place.server),
            s("--priority"),
            s(if mode == WaitStrategy::Spin { 0 } else { 80 }),
            s("--duration"),
            s(cap_s),
        ]);
        let i = procs.spawn(format!("forwarder ({name})"), &v)?;
        procs.wait_ready(i, true, |l| l == "ready")?;
        i
    } else {
        let mut v = vec![s("serve")];
        common(&mut v);
        v.extend([
            s("--wait"),
            s(name),
            s("--filter"),
            a.filter.clone(),
            s("--budget-us"),
            s(ctx.budget_us),
            s("--frames"),
            s(ctx.frames),
            s("--duration"),
            s(cap_s),
            s("--cpu"),
            s(ctx.place.server),
            s("--hist-dir"),
            mode_dir.join("server").display().to_string(),
            s("--json"),
        ]);
        let i = procs.spawn(format!("serve ({name})"), &v)?;
        procs.wait_ready(i, false, |l| l.starts_with("encoder-estimator serve:"))?;
        i
    };

    // ---- the subscriber ----
    let mut v = vec![s("bench-child"), s("--role"), s("subscriber")];
    common(&mut v);
    let spins = ctx.subscriber_spins && mode != WaitStrategy::Event;
    v.extend([
        s("--wait"),
        s(if spins { name } else { "event" }),
        s("--frames"),
        s(ctx.frames),
        s("--cpu"),
        s(ctx.place.subscriber),
        s("--priority"),
        s(if spins { 0 } else { SUBSCRIBER_PRIORITY }),
        s("--budget-us"),
        s(ctx.budget_us),
        s("--duration"),
        s(cap_s),
        s("--out"),
        sub_dir.display().to_string(),
    ]);
    let path = if floor { "floor" } else { "server" };
    let sub = procs.spawn(format!("subscriber ({name}, {path})"), &v)?;
    procs.wait_ready(sub, true, |l| l == "ready")?;

    // ---- the source ----
    let mut v = vec![s("source")];
    common(&mut v);
    v.extend([
        s("--frames"),
        s(ctx.frames),
        s("--cpu"),
        s(ctx.place.source),
        s("--priority"),
        s(SOURCE_PRIORITY),
    ]);
    let src = procs.spawn(format!("source ({name}, {path})"), &v)?;

    let started = Instant::now();
    let mut interrupted = false;
    loop {
        if let Some(e) = procs.crashed() {
            procs.stop_all();
            return Err(e);
        }
        if signals::termination_requested() {
            interrupted = true;
            break;
        }
        if procs.list[src].poll().is_some() {
            break;
        }
        if let Some(pb) = &procs.progress {
            let done = (started.elapsed().as_secs_f64() / period_s) as u64;
            pb.set_message(format!("{name} {path}"));
            pb.set_position(pb.position().max(done.min(ctx.frames)));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // ---- drain: let subscriber and head finish by themselves, then stop them ----
    let deadline = Instant::now() + DRAIN_GRACE;
    while !interrupted
        && Instant::now() < deadline
        && (procs.list[sub].poll().is_none() || procs.list[head].poll().is_none())
    {
        if let Some(e) = procs.crashed() {
            procs.stop_all();
            return Err(e);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if let Some(e) = procs.crashed() {
        procs.stop_all();
        return Err(e);
    }
    procs.stop_all();
    if let Some(pb) = &procs.progress {
        pb.inc(0);
    }
    let report_path = sub_dir.join("delivery.json");
    let delivery: SubscriberReport = std::fs::read_to_string(&report_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .with_context(|| {
            format!(
                "the {path} subscriber of {name} wrote no report ({}): {}",
                report_path.display(),
                procs.list[sub].stderr_tail(5)
            )
        })?;
    let summary = if floor {
        None
    } else {
        procs.list[head]
            .stdout
            .lock()
            .ok()
            .and_then(|l| l.iter().rev().find_map(|t| serde_json::from_str(t).ok()))
    };
    let head_pid = procs.list[head].pid;
    procs.clear();
    Ok(PathResult {
        delivery,
        summary,
        head_pid,
        interrupted,
    })
}

/// One mode's row of the table and of the JSON.
#[derive(Debug, Clone, Serialize)]
struct ModeResult {
    wait: &'static str,
    frames: u64,
    received: u64,
    lost: u64,
    budget_ns: u64,
    misses: u64,
    e2e_ns: Percentiles,
    floor_ns: Option<Percentiles>,
    floor_received: Option<u64>,
    floor_lost: Option<u64>,
    floor_misses: Option<u64>,
    ratio_p50: Option<f64>,
    ratio_p99: Option<f64>,
    server_cpu_percent: Option<f64>,
    server_compute_ns: Option<Percentiles>,
    server_e2e_ns: Option<Percentiles>,
    server_misses: Option<u64>,
    server_policy: Option<String>,
    subscriber_blocking: bool,
    server_pid: u32,
    floor_pid: Option<u32>,
    interrupted: bool,
    verdict: String,
}

/// What `cyclictest` measured right after the modes.
#[derive(Debug, Clone, Serialize)]
struct Cyclictest {
    command: String,
    loops: u64,
    over_budget: u64,
    overflows: u64,
    max_us: Option<u64>,
    budget_us: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    machine: String,
    cpus: usize,
    axes: usize,
    period_us: f64,
    filter: String,
    placement: Placement,
    modes: Vec<ModeResult>,
    cyclictest: Option<Cyclictest>,
    verdict: String,
    pids: Vec<u32>,
}

fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

fn fmt_latency(ns: u64) -> String {
    if ns >= 1_000_000 {
        format!("{:.1} ms", ns as f64 / 1e6)
    } else {
        format!("{:.1} µs", ns as f64 / 1e3)
    }
}

fn fmt_budget(us: f64) -> String {
    if us.fract() == 0.0 {
        format!("{us:.0} µs")
    } else {
        format!("{us} µs")
    }
}

fn verdict(misses: u64, lost: u64, frames: u64, budget_us: f64, worst_ns: u64) -> String {
    let lost_txt = if lost > 0 {
        format!("; {lost} frames lost")
    } else {
        String::new()
    };
    if misses == 0 && lost == 0 {
        format!(
            "deadline met: 0 of {frames} frames over {}",
            fmt_budget(budget_us)
        )
    } else {
        format!(
            "deadline missed: {misses} of {frames} frames over {} (worst {}){lost_txt}",
            fmt_budget(budget_us),
            fmt_latency(worst_ns)
        )
    }
}

fn machine() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned())
}

/// Run `cyclictest` on the server's CPU; `Ok(None)` when it is not installed.
fn cyclictest(ctx: &Ctx<'_>) -> anyhow::Result<Option<Cyclictest>> {
    let budget_us = ctx.budget_us;
    let hist = (budget_us * 2.0).ceil().max(1.0) as u64;
    let args = [
        s("-p"),
        s(80),
        s("-m"),
        s("-a"),
        s(ctx.place.server),
        s("-i"),
        s(ctx.args.period_us.round() as u64),
        s("-l"),
        s(ctx.frames),
        s("-q"),
        s("-h"),
        s(hist),
    ];
    let command = format!("cyclictest {}", args.join(" "));
    let out = match Command::new("cyclictest")
        .args(&args)
        .stdin(Stdio::null())
        .output()
    {
        Ok(o) => o,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => bail!("cannot run cyclictest: {e}"),
    };
    if !out.status.success() {
        bail!(
            "{command} failed ({}): {}",
            describe(out.status),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(Some(parse_cyclictest(
        &String::from_utf8_lossy(&out.stdout),
        command,
        ctx.frames,
        budget_us,
    )))
}

/// Count cyclictest's histogram buckets above the budget (bucket k holds
/// latencies of k µs, so "over 150 µs" is buckets 151.. plus the overflows).
fn parse_cyclictest(text: &str, command: String, loops: u64, budget_us: f64) -> Cyclictest {
    let mut over = 0u64;
    let mut overflows = 0u64;
    let mut max_us = None;
    for line in text.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            overflows = rest
                .split_whitespace()
                .filter_map(|v| v.parse::<u64>().ok())
                .sum();
        } else if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            max_us = rest
                .split_whitespace()
                .filter_map(|v| v.parse::<u64>().ok())
                .max();
        } else if !line.starts_with('#') {
            let mut cols = line.split_whitespace().map(|v| v.parse::<u64>());
            if let (Some(Ok(bucket)), Some(Ok(count))) = (cols.next(), cols.next()) {
                if bucket as f64 > budget_us {
                    over += count;
                }
            }
        }
    }
    Cyclictest {
        command,
        loops,
        over_budget: over + overflows,
        overflows,
        max_us,
        budget_us,
    }
}

/// Run the bench.
pub(crate) fn run(args: &BenchArgs) -> anyhow::Result<()> {
    // ---- validate (one clear line per bad flag) ----
    if args.wait.is_empty() {
        bail!("--wait: give at least one of spin, hybrid, event");
    }
    encoder_estimator::config::ServerConfig::uniform(args.axes, args.period_us, &args.filter)
        .map_err(|e| anyhow!("{e}"))?;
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

    signals::install_termination_handler();
    let place = placement();
    let cpus = sched::cpu_count();
    let ctx = Ctx {
        args,
        frames,
        budget_us,
        place,
        subscriber_spins: cpus >= 3,
        hist_root: hist_root.clone(),
    };
    let paths_per_mode = if args.no_floor { 1 } else { 2 };
    let progress = {
        use std::io::IsTerminal;
        std::io::stderr().is_terminal().then(|| {
            let pb =
                indicatif::ProgressBar::new(frames * (args.wait.len() * paths_per_mode) as u64);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames  {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            pb
        })
    };
    let mut procs = Procs {
        list: Vec::new(),
        all_pids: Vec::new(),
        progress,
    };

    let mut modes: Vec<ModeResult> = Vec::new();
    let mut failure: Option<anyhow::Error> = None;
    let mut offset = 0u64;
    for &mode in &args.wait {
        let name = mode.name();
        let server = run_path(&mut procs, &ctx, mode, &format!("{prefix}-{name}"), false);
        offset += frames;
        if let Some(pb) = &procs.progress {
            pb.set_position(offset);
        }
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
            match run_path(
                &mut procs,
                &ctx,
                mode,
                &format!("{prefix}-{name}-floor"),
                true,
            ) {
                Ok(r) => Some(r),
                Err(e) => {
                    failure = Some(e);
                    None
                }
            }
        };
        offset += frames * u64::from(!args.no_floor);
        if let Some(pb) = &procs.progress {
            pb.set_position(offset);
        }
        let d = &server.delivery;
        let f = floor.as_ref().map(|f| &f.delivery);
        // An interrupted run counts only the frames the source had reached.
        let (frames, lost) = if server.interrupted {
            (d.reached, d.reached.saturating_sub(d.received))
        } else {
            (frames, d.lost)
        };
        modes.push(ModeResult {
            wait: name,
            frames,
            received: d.received,
            lost,
            budget_ns: d.budget_ns,
            misses: d.misses,
            e2e_ns: d.e2e_ns,
            floor_ns: f.map(|f| f.e2e_ns),
            floor_received: f.map(|f| f.received),
            floor_lost: f.map(|f| f.lost),
            floor_misses: f.map(|f| f.misses),
            ratio_p50: f.and_then(|f| ratio(d.e2e_ns.p50, f.e2e_ns.p50)),
            ratio_p99: f.and_then(|f| ratio(d.e2e_ns.p99, f.e2e_ns.p99)),
            server_cpu_percent: server.summary.as_ref().map(|s| s.cpu_percent),
            server_compute_ns: server.summary.as_ref().map(|s| s.compute_ns),
            server_e2e_ns: server.summary.as_ref().map(|s| s.e2e_ns),
            server_misses: server.summary.as_ref().map(|s| s.misses),
            server_policy: server.summary.as_ref().map(|s| s.policy.clone()),
            subscriber_blocking: d.blocking,
            server_pid: server.head_pid,
            floor_pid: floor.as_ref().map(|f| f.head_pid),
            interrupted: server.interrupted || floor.as_ref().is_some_and(|f| f.interrupted),
            verdict: verdict(d.misses, lost, frames, budget_us, d.e2e_ns.max),
        });
        if failure.is_some() || signals::termination_requested() {
            break;
        }
    }
    if let Some(pb) = procs.progress.take() {
        pb.finish_and_clear();
    }
    if let Some(e) = failure {
        procs.stop_all();
        if temp {
            let _ = std::fs::remove_dir_all(&hist_root);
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

    let total_frames: u64 = modes.iter().map(|m| m.frames).sum();
    let total_misses: u64 = modes.iter().map(|m| m.misses).sum();
    let total_lost: u64 = modes.iter().map(|m| m.lost).sum();
    let worst = modes.iter().map(|m| m.e2e_ns.max).max().unwrap_or(0);
    let report = Report {
        machine: machine(),
        cpus,
        axes: args.axes,
        period_us: args.period_us,
        filter: args.filter.clone(),
        placement: place,
        verdict: verdict(total_misses, total_lost, total_frames, budget_us, worst),
        modes,
        cyclictest: cyclic,
        pids: procs.all_pids.clone(),
    };

    if let Some(p) = &args.plot {
        plot(p, &report, &hist_root).with_context(|| format!("--plot {}", p.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report, args, budget_us);
    }
    if temp {
        let _ = std::fs::remove_dir_all(&hist_root);
    }
    if interrupted {
        bail!("interrupted: the table shows what was measured before the signal");
    }
    Ok(())
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

fn row(label: &str, p: &Percentiles) -> String {
    format!(
        "  {label:<8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.1}",
        us(p.p50),
        us(p.p90),
        us(p.p99),
        us(p.p999),
        us(p.p9999),
        us(p.max)
    )
}

fn print_table(r: &Report, args: &BenchArgs, budget_us: f64) {
    println!(
        "encoder-estimator bench: {} axes, period {} µs, budget {}, filter {}; {} ({} CPUs): server cpu {}, source cpu {} (SCHED_FIFO {SOURCE_PRIORITY}), subscriber cpu {}",
        r.axes,
        r.period_us,
        fmt_budget(budget_us),
        r.filter,
        r.machine,
        r.cpus,
        r.placement.server,
        r.placement.source,
        r.placement.subscriber,
    );
    for m in &r.modes {
        println!();
        println!(
            "wait {}{} — delivery latency at the subscriber ({}), µs",
            m.wait,
            if m.interrupted { " (interrupted)" } else { "" },
            if m.subscriber_blocking {
                "blocking"
            } else {
                "busy-poll"
            }
        );
        println!(
            "  {:<8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}   {:>8} {:>8} {:>6} {:>7}",
            "path",
            "p50",
            "p90",
            "p99",
            "p99.9",
            "p99.99",
            "max",
            "frames",
            "received",
            "lost",
            "misses"
        );
        println!(
            "{}   {:>8} {:>8} {:>6} {:>7}",
            row("server", &m.e2e_ns),
            m.frames,
            m.received,
            m.lost,
            m.misses
        );
        if let Some(f) = &m.floor_ns {
            println!(
                "{}   {:>8} {:>8} {:>6} {:>7}",
                row("floor", f),
                m.frames,
                m.floor_received.unwrap_or(0),
                m.floor_lost.unwrap_or(0),
                m.floor_misses.unwrap_or(0)
            );
            let rt = |a: u64, b: u64| ratio(a, b).map_or("-".to_owned(), |x| format!("{x:.2}×"));
            println!(
                "  {:<8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
                "ratio",
                rt(m.e2e_ns.p50, f.p50),
                rt(m.e2e_ns.p90, f.p90),
                rt(m.e2e_ns.p99, f.p99),
                rt(m.e2e_ns.p999, f.p999),
                rt(m.e2e_ns.p9999, f.p9999),
                rt(m.e2e_ns.max, f.max),
            );
        }
        match (&m.server_compute_ns, m.server_cpu_percent) {
            (Some(c), Some(cpu)) => println!(
                "  server: compute p99 {:.1} µs, CPU {cpu:.1} % (RT thread, {}), its own publish − sample misses {}",
                us(c.p99),
                m.server_policy.as_deref().unwrap_or("-"),
                m.server_misses.unwrap_or(0)
            ),
            _ => println!("  server: no summary (it did not exit cleanly)"),
        }
        println!("  {}: {}", m.wait, m.verdict);
    }
    println!();
    match &r.cyclictest {
        Some(c) => println!(
            "cyclictest: {} of {} over {} (max {} µs)  [{}]",
            c.over_budget,
            c.loops,
            fmt_budget(c.budget_us),
            c.max_us.map_or("-".to_owned(), |m| m.to_string()),
            c.command
        ),
        None if args.cyclictest => println!("cyclictest: not run"),
        None => {}
    }
    println!("{}", r.verdict);
}

/// (1/(1−percentile), µs) points of a `.hgrm` file.
fn read_hgrm(path: &Path) -> Vec<(f64, f64)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let c: Vec<f64> = l
                .split_whitespace()
                .map(|v| v.parse::<f64>())
                .collect::<Result<_, _>>()
                .ok()?;
            (c.len() == 4 && c[3].is_finite() && c[0] > 0.0).then(|| (c[3], c[0]))
        })
        .collect()
}

fn plot(path: &Path, r: &Report, hist_root: &Path) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let colours = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
    ];
    let mut series = Vec::new();
    for m in &r.modes {
        for (what, dir) in [("server", "subscriber"), ("floor", "floor")] {
            let pts = read_hgrm(&hist_root.join(m.wait).join(dir).join("delivery.hgrm"));
            if !pts.is_empty() {
                series.push((m.wait, what, pts));
            }
        }
    }
    if series.is_empty() {
        bail!("nothing was measured");
    }
    let x_max = 1e5f64;
    let (lo, hi) = series
        .iter()
        .flat_map(|(_, _, p)| p.iter().map(|&(_, v)| v))
        .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = ((lo * 0.7).max(0.01), hi * 1.5);
    let root = BitMapBackend::new(path, (1400, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let caption = format!(
        "encoder-estimator bench: delivery latency, {} axes, T = {} µs, filter {} — {} ({} CPUs)",
        r.axes, r.period_us, r.filter, r.machine, r.cpus
    );
    let root = root.titled(&caption, ("sans-serif", 22))?;
    let mut chart = ChartBuilder::on(&root)
        .margin(20)
        .margin_right(60)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(
            (1.0f64..x_max)
                .log_scale()
                .with_key_points(vec![2.0, 10.0, 100.0, 1000.0, 10000.0, 100000.0]),
            (lo..hi).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc("percentile")
        .y_desc("delivery latency [µs]")
        .x_label_formatter(&|x| {
            let p = 100.0 * (1.0 - 1.0 / x);
            match p {
                p if (p - 50.0).abs() < 1e-6 => "50 %".to_owned(),
                p if (p - 90.0).abs() < 1e-6 => "90 %".to_owned(),
                p if (p - 99.0).abs() < 1e-6 => "99 %".to_owned(),
                p if (p - 99.9).abs() < 1e-6 => "99.9 %".to_owned(),
                p if (p - 99.99).abs() < 1e-6 => "99.99 %".to_owned(),
                p => format!("{p:.3} %"),
            }
        })
        .y_label_formatter(&|y| {
            if *y >= 10.0 {
                format!("{y:.0}")
            } else {
                format!("{y:.1}")
            }
        })
        .light_line_style(RGBColor(235, 235, 235))
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()?;
    // Budget line.
    let budget = r.modes.first().map_or(0.0, |m| m.budget_ns as f64 / 1e3);
    if budget > lo && budget < hi {
        chart
            .draw_series(DashedLineSeries::new(
                [(1.0, budget), (x_max, budget)],
                8,
                6,
                BLACK.mix(0.6).stroke_width(1),
            ))?
            .label(format!("budget {budget} µs"))
            .legend(|(x, y)| {
                plotters::element::DashedPathElement::new(
                    [(x, y), (x + 20, y)],
                    5,
                    3,
                    BLACK.mix(0.6).stroke_width(1),
                )
            });
    }
    for (wait, what, pts) in &series {
        let i = r.modes.iter().position(|m| m.wait == *wait).unwrap_or(0);
        let c = colours[i % colours.len()];
        let pts: Vec<(f64, f64)> = pts
            .iter()
            .map(|&(x, y)| (x.min(x_max), y.clamp(lo, hi)))
            .collect();
        let label = format!("{wait} {what}");
        if *what == "server" {
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(3)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(3)));
        } else {
            chart
                .draw_series(DashedLineSeries::new(pts, 6, 4, c.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| {
                    plotters::element::DashedPathElement::new(
                        [(x, y), (x + 20, y)],
                        5,
                        3,
                        c.stroke_width(2),
                    )
                });
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()?;
    root.present()?;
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
    fn cyclictest_counts_buckets_over_the_budget_and_overflows() {
        let text = "000149 000010\n000150 000003\n000151 000002\n000299 000001\n# Total: 000000016\n# Max Latencies: 00412\n# Histogram Overflows: 00004\n";
        let sut = parse_cyclictest(text, "c".into(), 20, 150.0);
        assert_eq!(sut.over_budget, 7);
        assert_eq!(sut.overflows, 4);
        assert_eq!(sut.max_us, Some(412));
    }
}
