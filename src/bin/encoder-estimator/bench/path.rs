//! One measured path of a wait mode: the server (or the floor forwarder),
//! a subscriber and a source, with arguments built from the clap structs.

use super::*;

/// One measured path (server or floor) of a mode.
pub(super) struct PathResult {
    pub(super) delivery: SubscriberReport,
    pub(super) summary: Option<RunSummary>,
    pub(super) head_pid: u32,
    pub(super) interrupted: bool,
}

/// Everything a path needs to know: the flags, what [`plan`] made of them,
/// and where the processes run.
pub(super) struct Ctx<'a> {
    pub(super) args: &'a BenchArgs,
    pub(super) plan: &'a Plan,
    pub(super) place: Placement,
    pub(super) subscriber_spins: bool,
}

/// A `bench-child` in `role` on `instance`, otherwise at the parser's
/// defaults: the path's frames of the bench's axes and period, with the
/// safety cap `cap_s` (s) on its run.
fn child(role: &str, instance: &str, ctx: &Ctx<'_>, cap_s: f64) -> BenchChildArgs {
    let mut c = cli::defaults::<BenchChildArgs>(&["--role", role, "--frames", "1", "--axes", "1"]);
    c.instance.instance = instance.to_owned();
    c.axes = ctx.args.axes;
    c.period_us = ctx.args.period_us;
    c.frames = ctx.plan.frames;
    c.duration = Some(cap_s);
    c
}

pub(super) fn run_path(
    procs: &mut Procs,
    ctx: &Ctx<'_>,
    mode: WaitStrategy,
    instance: &str,
    floor: bool,
) -> anyhow::Result<PathResult> {
    let a = ctx.args;
    let name = mode.name();
    let mode_dir = ctx.plan.hist_root.join(name);
    let sub_dir = mode_dir.join(if floor { "floor" } else { "subscriber" });
    let _ = std::fs::remove_file(sub_dir.join("delivery.json"));
    let period_s = a.period_us * 1e-6;
    let cap_s = ctx.plan.frames as f64 * period_s + 60.0;
    let path = if floor { "floor" } else { "server" };

    // ---- the head: server or forwarder, alone on the last CPU ----
    let head = start_head(procs, ctx, mode, instance, floor, &mode_dir, cap_s)?;

    // ---- the subscriber ----
    // The source stores each frame's publish instant here, the subscriber
    // measures delivery from it (`sample_time_ns` is the instant the counts
    // describe, earlier by the source's wake-up lateness).
    std::fs::create_dir_all(&sub_dir)
        .with_context(|| format!("cannot create {}", sub_dir.display()))?;
    let times = sub_dir.join("publish-times.bin");
    crate::publish_times::PublishTimes::create(&times, ctx.plan.frames)?;
    let spins = ctx.subscriber_spins && mode != WaitStrategy::Event;
    let mut c = child("subscriber", instance, ctx, cap_s);
    c.wait = if spins { mode } else { WaitStrategy::Event };
    c.cpu = Some(ctx.place.subscriber);
    c.priority = if spins { 0 } else { SUBSCRIBER_PRIORITY };
    c.budget_us = Some(ctx.plan.budget_us);
    c.out = Some(sub_dir.clone());
    c.publish_times = Some(times.clone());
    let sub = procs.spawn(format!("subscriber ({name}, {path})"), &c.argv())?;
    procs.wait_ready(sub, true, |l| l == "ready")?;

    // ---- the source ----
    let src = start_source(
        procs,
        ctx,
        instance,
        &times,
        &format!("source ({name}, {path})"),
    )?;

    let interrupted = watch(procs, ctx, src, &format!("{name} {path}"), period_s)?;
    // ---- drain: let subscriber and head finish by themselves, then stop them ----
    drain(procs, sub, head, interrupted)?;
    // A source that could not keep the period says so: the run was not at it.
    pass_on_warnings(procs, src, &format!("bench: source ({name}, {path})"));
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
    let _ = std::fs::remove_file(&times);
    Ok(PathResult {
        delivery,
        summary,
        head_pid,
        interrupted,
    })
}

/// Starts the head of a path on its CPU: the floor's forwarder, or the
/// server (its histograms in `mode_dir`/server), and waits until it is ready.
fn start_head(
    procs: &mut Procs,
    ctx: &Ctx<'_>,
    mode: WaitStrategy,
    instance: &str,
    floor: bool,
    mode_dir: &std::path::Path,
    cap_s: f64,
) -> anyhow::Result<usize> {
    let a = ctx.args;
    let name = mode.name();
    Ok(if floor {
        let mut c = child("forwarder", instance, ctx, cap_s);
        c.wait = mode;
        c.cpu = Some(ctx.place.server);
        c.priority = if mode == WaitStrategy::Spin { 0 } else { 80 };
        let i = procs.spawn(format!("forwarder ({name})"), &c.argv())?;
        procs.wait_ready(i, true, |l| l == "ready")?;
        i
    } else {
        let mut c = cli::defaults::<ServeArgs>(&[]);
        c.instance.instance = instance.to_owned();
        c.axes = a.axes;
        c.period_us = a.period_us;
        c.wait = mode;
        c.filter = a.filter.clone();
        c.budget_us = Some(ctx.plan.budget_us);
        c.frames = Some(ctx.plan.frames);
        c.duration = Some(cap_s);
        c.cpu = Some(ctx.place.server);
        c.hist_dir = Some(mode_dir.join("server"));
        c.json = true;
        let i = procs.spawn(format!("serve ({name})"), &c.argv())?;
        procs.wait_ready(i, false, |l| l.starts_with("encoder-estimator serve:"))?;
        i
    })
}

/// Starts the source of a path (named `label`), storing each frame's publish
/// instant in `times`.
fn start_source(
    procs: &mut Procs,
    ctx: &Ctx<'_>,
    instance: &str,
    times: &std::path::Path,
    label: &str,
) -> anyhow::Result<usize> {
    let a = ctx.args;
    let mut c = cli::defaults::<SourceArgs>(&[]);
    c.instance.instance = instance.to_owned();
    c.axes = a.axes;
    c.period_us = a.period_us;
    c.frames = Some(ctx.plan.frames);
    c.cpu = Some(ctx.place.source);
    c.priority = SOURCE_PRIORITY;
    c.publish_times = Some(times.to_path_buf());
    if let Some(mhz) = ctx.plan.edge_clock_mhz {
        c.edge_clock_mhz = mhz;
    }
    let v = c.argv();
    procs.spawn(label.to_owned(), &v)
}

/// Waits until the source `src` has sent its frames (the progress bar says
/// `message`), or a termination is asked for (`true`: interrupted). A
/// crashed process stops them all.
fn watch(
    procs: &mut Procs,
    ctx: &Ctx<'_>,
    src: usize,
    message: &str,
    period_s: f64,
) -> anyhow::Result<bool> {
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
            pb.set_message(message.to_owned());
            pb.set_position(pb.position().max(done.min(ctx.plan.frames)));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(interrupted)
}

/// Lets the subscriber `sub` and the head `head` finish by themselves (not
/// after an interruption), then stops every process.
fn drain(procs: &mut Procs, sub: usize, head: usize, interrupted: bool) -> anyhow::Result<()> {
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
    Ok(())
}

/// The source's warnings (`src`) passed on, each after `who`.
fn pass_on_warnings(procs: &Procs, src: usize, who: &str) {
    let warnings: Vec<String> = procs.list[src]
        .stderr
        .lock()
        .map(|l| {
            l.iter()
                .filter(|t| t.contains("warning:"))
                .cloned()
                .collect()
        })
        .unwrap_or_default();
    for w in warnings {
        procs.say(&format!("{who}: {w}"));
    }
}
