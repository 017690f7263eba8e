//! The disturbance suite (issue 21): a real `serve`, a publisher in this test
//! process that injects faults deterministically, and every estimate judged
//! against the true motion of an exactly quantised simulated encoder
//! (`encoder::Simulation`, `EdgeTracker` for the edge ages).
//!
//! Four axes at constant speed (300, 600, 1 000, 1 500 r/min, 8 192 counts/rev),
//! T = 1 ms; axis 3 starts just below `i32::MAX`, so its wire count wraps
//! early in the run. Disturbances: gaps of 1, 10, 37, 200 and 999 frames
//! (sequence and `sample_time_ns` jump together, and the source is silent in
//! wall time for as long), a gap beyond the limit after the wrap, `RESET`, the
//! source's publisher dropped and a new one started (sequence from 0), the
//! server SIGSTOPped for 50 ms, a live `tune --axis 1 --filter KIND` to every
//! kind and back, and (on a server of its own) a second live publisher with
//! CPU hogs on both cores. For each the suite prints a markdown row: the
//! largest position and speed error, the frames until the speed error is back
//! inside the steady-state band, and the flags seen. Frames the server lost
//! that the test did not plan (the machine is shared: a starved publisher
//! catches up in bursts the 4-deep buffer cannot hold) are found by their
//! unplanned `GAP` flag; the 50 frames after one are left out of every
//! comparison and counted in the row, never covered by a looser bound.
//!
//! The asserted goals are the issue's, as error bounds (no test here asserts a
//! time). They are checked after the whole table is printed, so that a
//! failing run shows every figure (`--nocapture`).
//!
//! Also here: source arbitration with two `encoder-estimator source`
//! processes under CPU hogs (issue 21 item 4).

use std::collections::HashSet;
use std::f64::consts::TAU;
use std::fmt::Write as _;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::clock::monotonic_ns;
use encoder_estimator::encoder::{EdgeTracker, Profile, Simulation};
use encoder_estimator::ipc::abi::{
    AxisEstimate, AxisSample, EstimateHeader, axis_status, frame_flags,
};
use encoder_estimator::ipc::client::{EstimateStream, SampleSource, StatsStream};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use iceoryx2::prelude::*;

use crate::util::{
    self as util, ChildGuard, InstanceCleanup, KINDS, PATIENCE, Scratch, Stderr, bin, signal,
    summary, u, unique_instance,
};
const PERIOD_NS: u64 = 1_000_000;
const PERIOD_S: f64 = 1e-3;
const AXES: usize = 4;
const CPR: u32 = 8192;
const RPM: [f64; AXES] = [300.0, 600.0, 1000.0, 1500.0];
/// Each axis's count at t = 0; axis 3 wraps i32 after ≈ 60 000 counts (0.3 s at 1 500 r/min).
const START: [i64; AXES] = [0, -1_000_000, 123_457, i32::MAX as i64 - 60_000];
/// The axis retuned live (600 r/min: inside the 300–600 r/min).
const TUNED_AXIS: usize = 1;
/// Frames of a disturbance's window, and the first ones the gap goal bounds.
const WINDOW: u64 = 300;
const GOAL_FRAMES: u64 = 50;
/// Consecutive frames inside the band that count as back in it.
const BACK_FRAMES: u32 = 50;
/// Frames left out after an unplanned server-side loss.
const TAINT_FRAMES: u64 = 50;
/// The serve command's frame limit before a re-initialisation (frame.rs `MAX_GAP_FRAMES`).
const BEYOND_LIMIT: u64 = 1200;

fn omega(axis: usize) -> f64 {
    RPM[axis] / 60.0 * TAU
}

fn sim(rpm: f64) -> Simulation {
    Simulation {
        profile: Profile::Constant {
            omega: rpm / 60.0 * TAU,
        },
        counts_per_rev: CPR,
        period_s: PERIOD_S,
    }
}

fn serve(instance: &str, hist: &Path, log: &Path) -> ChildGuard {
    let (axes, hist) = (AXES.to_string(), hist.to_str().expect("a UTF-8 path"));
    let args = ["--axes", &axes, "--period-us", "1000", "--wait", "event"];
    util::serve(
        instance,
        &[&args[..], &["--hist-dir", hist]].concat(),
        Stderr::File(log),
    )
}

/// SIGTERM, wait, and the run's `summary.json`.
fn stop(mut server: ChildGuard, hist: &Path, log: &Path) -> serde_json::Value {
    signal(server.id(), libc::SIGTERM);
    let status = server
        .wait_timeout(PATIENCE)
        .expect("serve exits on SIGTERM");
    assert!(
        status.success(),
        "{status:?}: {}",
        std::fs::read_to_string(log).unwrap_or_default()
    );
    summary(hist)
}

fn wait_for_server(instance: &str) {
    let probe = EstimateStream::new(instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
}

/// A process spinning at SCHED_OTHER pinned to `cpu` (as in `faults.rs`).
fn hog(cpu: usize) -> ChildGuard {
    let mut cmd = Command::new("sh");
    cmd.args(["-c", "while :; do :; done"]);
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure runs in the forked child before exec and only calls
    // sched_setaffinity (async-signal-safe) on stack data.
    unsafe {
        cmd.pre_exec(move || {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            if libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    ChildGuard::spawn(cmd.stdout(Stdio::null())).unwrap()
}

/// One hog on each of (up to) two cores.
fn hogs() -> Vec<ChildGuard> {
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    (0..cpus.min(2)).map(|c| hog(cpus - 1 - c)).collect()
}

/// Every estimate frame, in order (a raw subscriber: `EstimateStream` keeps only the newest).
struct AllFrames(
    qos::EstimatesSubscriber,
    #[allow(dead_code)] qos::EstimatesService,
    #[allow(dead_code)] Node<ipc::Service>,
);

impl AllFrames {
    fn new(instance: &str) -> Self {
        let names = ServiceNames::new(instance).unwrap();
        let node = qos::create_node("test-disturbance").unwrap();
        let svc = qos::estimates_service(&node, &names).unwrap();
        Self(qos::estimates_subscriber(&svc).unwrap(), svc, node)
    }
}

/// One answer of the server.
#[derive(Debug, Clone, Copy)]
struct Answer {
    h: EstimateHeader,
    e: [AxisEstimate; AXES],
    /// The sample index its `sample_time_ns` stands for.
    k: u64,
}

impl Answer {
    /// An estimate of the followed source's frame `k` (not a hold, not a rejection).
    fn measured(&self) -> bool {
        self.h.flags & (frame_flags::STALE | frame_flags::REJECTED) == 0
    }
}

/// A publisher of the simulated encoders: its own sequence, its trackers.
struct Publisher {
    src: SampleSource,
    trackers: Vec<EdgeTracker>,
    start: [i64; AXES],
}

impl Publisher {
    fn new(instance: &str, rpm: [f64; AXES], start: [i64; AXES]) -> Self {
        Self {
            src: SampleSource::new(instance, AXES).unwrap(),
            trackers: rpm
                .iter()
                .map(|&r| EdgeTracker::new(sim(r), 10.0))
                .collect(),
            start,
        }
    }

    /// Sample `k` of every axis (trackers advance even when nothing is sent).
    fn samples(&mut self, k: u64) -> [AxisSample; AXES] {
        let mut out = [AxisSample::default(); AXES];
        for (a, t) in self.trackers.iter_mut().enumerate() {
            let (s, age) = t.next(k);
            // The wire carries the accumulated count as a wrapping i32.
            let wire = (self.start[a] + s.count) as i32;
            out[a] = AxisSample::with_edge_age(wire, 0.0, age);
        }
        out
    }
}

/// A disturbance and the window of frames it is judged on.
#[derive(Debug, Clone)]
struct Mark {
    name: String,
    /// First sample index of the disturbance (the first frame not sent, or the swap).
    k: u64,
    /// True: the gap goal applies (speed error ≤ 2× steady state).
    gap_goal: bool,
    /// True: the continuity goal applies (position within 2 counts).
    continuity_goal: bool,
    /// A retune: its `tune` succeeded, and the speed step at the swap (rad/s) is measured.
    retune: Option<bool>,
}

/// The test's side of a run: the publisher, the answers, the marks.
struct Rig {
    instance: String,
    main: Option<Publisher>,
    second: Option<Publisher>,
    seq: u64,
    second_seq: u64,
    k: u64,
    t0: u64,
    out: AllFrames,
    answers: Vec<Answer>,
    /// Truth in counts = base + θ·cpr/2π, from sample index `.0` on.
    epochs: Vec<(u64, [i64; AXES])>,
    /// Sample indices at which a `GAP` is planned (the first frame after a planned gap).
    planned_gap: HashSet<u64>,
    /// Sample-index ranges in which any `GAP` is planned (SIGSTOP).
    planned_ranges: Vec<(u64, u64)>,
    marks: Vec<Mark>,
    /// Frames deliberately not sent.
    not_sent: u64,
}

impl Rig {
    fn new(instance: &str) -> Self {
        let out = AllFrames::new(instance);
        let main = Publisher::new(instance, RPM, START);
        Self {
            instance: instance.to_owned(),
            main: Some(main),
            second: None,
            seq: 0,
            second_seq: 0,
            k: 0,
            t0: monotonic_ns() + 2 * PERIOD_NS,
            out,
            answers: Vec::new(),
            epochs: vec![(0, START)],
            planned_gap: HashSet::new(),
            planned_ranges: Vec::new(),
            marks: Vec::new(),
            not_sent: 0,
        }
    }

    fn sample_time(&self, k: u64) -> u64 {
        self.t0 + k * PERIOD_NS
    }

    /// One period: send frame `k` (or not: a gap), wait for the next tick, read the answers.
    fn tick(&mut self, send: bool) {
        let k = self.k;
        let st = self.sample_time(k);
        if let Some(p) = self.main.as_mut() {
            let samples = p.samples(k);
            if send {
                p.src.set_next_sequence(self.seq);
                p.src.publish_slice(st, &samples).unwrap();
            }
        }
        if !send {
            self.not_sent += 1;
        }
        self.seq += 1;
        if let Some(p) = self.second.as_mut() {
            let samples = p.samples(k);
            p.src.set_next_sequence(self.second_seq);
            p.src.publish_slice(st, &samples).unwrap();
            self.second_seq += 1;
        }
        self.k += 1;
        let next = self.sample_time(self.k);
        let now = monotonic_ns();
        if next > now {
            std::thread::sleep(Duration::from_nanos(next - now));
        }
        self.drain();
    }

    fn drain(&mut self) {
        while let Some(s) = self.out.0.receive().unwrap() {
            let h = *s.user_header();
            let mut e = [AxisEstimate::default(); AXES];
            e.copy_from_slice(&s.payload()[..AXES]);
            let k = (h.sample_time_ns.saturating_sub(self.t0) + PERIOD_NS / 2) / PERIOD_NS;
            self.answers.push(Answer { h, e, k });
        }
    }

    fn run(&mut self, frames: u64) {
        for _ in 0..frames {
            self.tick(true);
        }
    }

    fn gap(&mut self, frames: u64) {
        for _ in 0..frames {
            self.tick(false);
        }
        self.planned_gap.insert(self.k);
    }

    fn mark(&mut self, name: &str, k: u64, gap_goal: bool, continuity_goal: bool) {
        self.marks.push(Mark {
            name: name.to_owned(),
            k,
            gap_goal,
            continuity_goal,
            retune: None,
        });
    }

    /// The next sample index is the current wall-clock tick (after a pause of the test itself).
    fn resync(&mut self) {
        let now_k = (monotonic_ns().saturating_sub(self.t0)) / PERIOD_NS + 1;
        while self.k < now_k {
            // Nothing sent: the trackers and the sequence still advance.
            self.tick_silent();
        }
        self.planned_gap.insert(self.k);
    }

    fn tick_silent(&mut self) {
        let k = self.k;
        if let Some(p) = self.main.as_mut() {
            let _ = p.samples(k);
        }
        self.not_sent += 1;
        self.seq += 1;
        self.k += 1;
    }

    /// `tune --axis TUNED_AXIS --filter spec`, live: frames keep flowing while it runs.
    fn retune(&mut self, from: &str, spec: &str, log: &Path) {
        let k = self.k;
        let mut tune = ChildGuard::spawn(
            Command::new(bin())
                .args(["tune", "--instance", &self.instance, "--axis"])
                .arg(TUNED_AXIS.to_string())
                .args(["--filter", spec, "--timeout-ms", "5000"])
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(log).unwrap()),
        )
        .unwrap();
        let deadline = Instant::now() + PATIENCE;
        let status = loop {
            self.tick(true);
            if let Some(s) = tune.wait_timeout(Duration::ZERO) {
                break s;
            }
            assert!(Instant::now() < deadline, "tune {spec} hangs");
        };
        self.marks.push(Mark {
            name: format!("retune `{from}` → `{spec}`"),
            k,
            gap_goal: false,
            continuity_goal: false,
            retune: Some(status.success()),
        });
        if !status.success() {
            eprintln!(
                "tune {spec} failed ({status:?}): {}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
        }
        self.run(100);
    }

    /// The base of the truth at sample index `k`.
    fn base(&self, k: u64) -> [i64; AXES] {
        self.epochs
            .iter()
            .rev()
            .find(|(from, _)| *from <= k)
            .map_or(START, |(_, b)| *b)
    }

    /// Position error (counts) and speed error (rad/s) of `axis` in `a`.
    fn errors(&self, a: &Answer, axis: usize) -> (f64, f64) {
        let truth_theta = omega(axis) * a.k as f64 * PERIOD_S;
        let truth_counts = self.base(a.k)[axis] as f64 + truth_theta / TAU * f64::from(CPR);
        let pos = a.e[axis].position / TAU * f64::from(CPR) - truth_counts;
        let spd = f64::from(a.e[axis].velocity) - omega(axis);
        (pos, spd)
    }

    /// Sample indices to leave out: 50 frames from every unplanned GAP.
    fn tainted(&self) -> HashSet<u64> {
        let mut out = HashSet::new();
        for a in self.answers.iter().filter(|a| a.measured()) {
            let planned = self.planned_gap.contains(&a.k)
                || self
                    .planned_ranges
                    .iter()
                    .any(|&(s, e)| (s..e).contains(&a.k));
            if a.h.flags & frame_flags::GAP != 0 && !planned {
                out.extend(a.k..a.k + TAINT_FRAMES);
            }
        }
        out
    }
}

/// Steady-state worst errors, per axis: (|position| counts, |speed| rad/s).
#[derive(Debug, Clone, Copy)]
struct Band {
    pos: [f64; AXES],
    spd: [f64; AXES],
}

fn band(rig: &Rig, from: u64, to: u64, tainted: &HashSet<u64>) -> Band {
    let mut b = Band {
        pos: [0.0; AXES],
        spd: [0.0; AXES],
    };
    let mut n = 0;
    for a in rig
        .answers
        .iter()
        .filter(|a| a.measured() && (from..to).contains(&a.k) && !tainted.contains(&a.k))
    {
        n += 1;
        for axis in 0..AXES {
            let (p, s) = rig.errors(a, axis);
            b.pos[axis] = b.pos[axis].max(p.abs());
            b.spd[axis] = b.spd[axis].max(s.abs());
        }
    }
    eprintln!("steady state {from}..{to}: {n} frames measured");
    assert!(n >= 100, "only {n} steady-state frames in {from}..{to}");
    b
}

fn flag_names(frame: u32, axes: u32) -> String {
    let mut s = Vec::new();
    for (bit, name) in [
        (frame_flags::LATE, "LATE"),
        (frame_flags::GAP, "GAP"),
        (frame_flags::REINIT, "REINIT"),
        (frame_flags::STALE, "STALE"),
        (frame_flags::REJECTED, "REJECTED"),
        (frame_flags::RETUNED, "RETUNED"),
    ] {
        if frame & bit != 0 {
            s.push(name.to_owned());
        }
    }
    for (bit, name) in [
        (axis_status::COUNT_JUMP, "axis COUNT_JUMP"),
        (axis_status::SATURATED, "axis SATURATED"),
        (axis_status::INVALID_INPUT, "axis INVALID_INPUT"),
    ] {
        if axes & bit != 0 {
            s.push(name.to_owned());
        }
    }
    if s.is_empty() {
        "—".into()
    } else {
        s.join(" ")
    }
}

/// One measured row.
#[derive(Debug, Clone)]
struct Row {
    name: String,
    pos_max: f64,
    /// Worst |position error| over the axes at the re-initialising answer
    /// (the first flagged REINIT): the multi-turn total the server chose.
    pos_reinit: Option<f64>,
    spd_max: f64,
    /// Worst speed error in the first 50 frames over the steady-state worst, per axis, the largest.
    ratio_50: f64,
    recovery: Option<u64>,
    flags: String,
    excluded: usize,
    /// Retunes: speed step at the swap on the tuned axis, rad/s, and whether RETUNED was seen there.
    step: Option<(f64, bool)>,
    seen: usize,
}

fn measure(rig: &Rig, m: &Mark, end: u64, band: &Band, tainted: &HashSet<u64>) -> Row {
    let window: Vec<&Answer> = rig
        .answers
        .iter()
        .filter(|a| (m.k..end).contains(&a.k))
        .collect();
    let (mut frame, mut axes) = (0, 0);
    for a in &window {
        frame |= a.h.flags;
        for e in &a.e {
            axes |= e.status;
        }
    }
    let measured: Vec<&&Answer> = window
        .iter()
        .filter(|a| a.measured() && !tainted.contains(&a.k))
        .collect();
    let excluded = window
        .iter()
        .filter(|a| a.measured() && tainted.contains(&a.k))
        .count();
    let (mut pos_max, mut spd_max) = (0.0f64, 0.0f64);
    let mut worst50 = [0.0f64; AXES];
    // Back in the band: the first of 50 consecutive frames with every axis's
    // speed error within its steady-state worst.
    let (mut run_start, mut run, mut recovery) = (None, 0, None);
    let first = measured.first().map_or(m.k, |a| a.k);
    for a in &measured {
        let mut out = false;
        for (axis, worst) in worst50.iter_mut().enumerate() {
            let (p, s) = rig.errors(a, axis);
            pos_max = pos_max.max(p.abs());
            spd_max = spd_max.max(s.abs());
            if a.k < first + GOAL_FRAMES {
                *worst = worst.max(s.abs());
            }
            out |= s.abs() > band.spd[axis];
        }
        if out {
            run = 0;
            run_start = None;
        } else {
            run += 1;
            let start = *run_start.get_or_insert(a.k);
            if run == BACK_FRAMES && recovery.is_none() {
                recovery = Some(start - first);
            }
        }
    }
    let ratio_50 = (0..AXES)
        .map(|a| worst50[a] / band.spd[a])
        .fold(0.0, f64::max);
    let pos_reinit = measured
        .iter()
        .find(|a| a.h.flags & frame_flags::REINIT != 0)
        .map(|a| {
            (0..AXES)
                .map(|axis| rig.errors(a, axis).0.abs())
                .fold(0.0, f64::max)
        });
    let step = m.retune.map(|_| {
        // The first answer flagged RETUNED after the tune started, and the measured one before it.
        let i = rig
            .answers
            .iter()
            .position(|a| a.k >= m.k && a.h.flags & frame_flags::RETUNED != 0);
        match i {
            Some(i) => {
                let after = &rig.answers[i];
                let before = rig.answers[..i].iter().rev().find(|a| a.measured());
                let retuned = after.e[TUNED_AXIS].status & axis_status::RETUNED != 0;
                let step = before.map_or(f64::INFINITY, |b| {
                    (rig.errors(after, TUNED_AXIS).1 - rig.errors(b, TUNED_AXIS).1).abs()
                });
                (step, retuned)
            }
            None => (f64::INFINITY, false),
        }
    });
    Row {
        name: m.name.clone(),
        pos_max,
        pos_reinit,
        spd_max,
        ratio_50,
        recovery,
        flags: flag_names(frame, axes),
        excluded,
        step,
        seen: measured.len(),
    }
}

fn table(rows: &[Row]) -> String {
    let mut t = String::new();
    t.push_str("| disturbance | worst position error, counts | worst speed error, rad/s | worst speed error in 50 frames / steady-state worst | frames until back in the band | speed step at the swap, rad/s | flags seen | frames measured (left out) |\n");
    t.push_str("|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let _ = writeln!(
            t,
            "| {} | {:.2} | {:.2} | {:.1} | {} | {} | {} | {} ({}) |",
            r.name,
            r.pos_max,
            r.spd_max,
            r.ratio_50,
            r.recovery
                .map_or(format!("not within {WINDOW}"), |n| n.to_string()),
            r.step.map_or("—".into(), |(s, retuned)| format!(
                "{s:.2}{}",
                if retuned { "" } else { " (axis not RETUNED)" }
            )),
            r.flags,
            r.seen,
            r.excluded
        );
    }
    t
}

/// Issue 21's disturbances on one server, then a second live publisher under
/// CPU hogs on another; one table, then the goals.
#[test]
fn disturbances_are_measured_against_the_true_motion_works() {
    let _rt = crate::util::rt_lock();
    let mut rows = Vec::new();
    let mut failures = Vec::new();

    // --- One source, every disturbance in turn. ---
    let instance = unique_instance("dist");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("dist");
    let (hist, log) = (dir.join("hist"), dir.join("serve.log"));
    let server = serve(&instance, &hist, &log);
    let server_pid = server.id();
    wait_for_server(&instance);
    let mut rig = Rig::new(&instance);
    rig.run(300); // settle
    let steady = (rig.k, rig.k + 500);
    rig.run(500);
    for k in [1, 10, 37, 200, 999] {
        let at = rig.k;
        rig.gap(k);
        rig.mark(&format!("gap of {k} frames"), at, true, false);
        rig.run(WINDOW);
    }
    // Axis 3's wire count has wrapped by now.
    assert!(START[3] + sim(RPM[3]).sample(rig.k).count > i64::from(i32::MAX));
    let at = rig.k;
    rig.gap(BEYOND_LIMIT);
    rig.mark(
        &format!("gap of {BEYOND_LIMIT} frames (beyond the limit) after an i32 count wrap"),
        at,
        false,
        true,
    );
    rig.run(WINDOW);
    // RESET: the source asks for a re-base of the position to its counts.
    let at = rig.k;
    rig.main.as_mut().unwrap().src.reset();
    let mut rebased = [0; AXES];
    for (a, b) in rebased.iter_mut().enumerate() {
        let q = sim(RPM[a]).sample(at).count;
        *b = i64::from((START[a] + q) as i32) - q;
    }
    rig.epochs.push((at, rebased));
    rig.mark(
        "`RESET` (position re-based to the wire count)",
        at,
        false,
        false,
    );
    rig.run(WINDOW);
    // RESET is one frame's flag: on a loaded machine that frame can be lost
    // on the way (the server's `lost` counts it; no estimate of it exists),
    // and then nothing was re-based. Judge by what the server received: if
    // its estimate of the RESET frame exists, it must be the re-base (REINIT);
    // if the frame was lost, the truth is not re-based either, and the row
    // says so.
    match rig.answers.iter().find(|a| a.k == at && a.measured()) {
        Some(a) => assert_ne!(
            a.h.flags & frame_flags::REINIT,
            0,
            "the server's estimate of the RESET frame {at} is not a re-initialisation: {:?}",
            a.h
        ),
        None => {
            rig.epochs.pop();
            let last = rig.marks.len() - 1;
            rig.marks[last].name =
                "`RESET`: its frame was lost on the way (counted in `lost`), nothing re-based"
                    .to_owned();
            eprintln!("the RESET frame {at} never reached the server: not re-based");
        }
    }
    // The source's publisher dropped and a new one (sequence from 0): a restarted source.
    let at = rig.k;
    rig.main = None;
    let mut fresh = Publisher::new(&instance, RPM, START);
    // Its trackers catch up with the motion (the encoder kept turning).
    rig.resync();
    for k in at..rig.k {
        let _ = fresh.samples(k);
    }
    rig.main = Some(fresh);
    rig.seq = 0;
    rig.mark(
        "source restarted (new publisher, sequence from 0)",
        at,
        false,
        true,
    );
    rig.run(WINDOW);
    // The server SIGSTOPped for 50 ms.
    let at = rig.k;
    signal(server_pid, libc::SIGSTOP);
    rig.run(50);
    signal(server_pid, libc::SIGCONT);
    rig.planned_ranges.push((at, at + 100));
    rig.mark("server SIGSTOPped for 50 ms", at, false, true);
    rig.run(WINDOW);
    // A live retune of axis 1 to every kind, and back.
    for kind in KINDS {
        rig.retune("sslkf", kind, &dir.join("tune.log"));
        if kind != "sslkf" {
            rig.retune(kind, "sslkf", &dir.join("tune.log"));
        }
    }
    let s = stop(server, &hist, &log);
    rig.drain();
    let tainted = rig.tainted();
    let b = band(&rig, steady.0, steady.1, &tainted);
    eprintln!(
        "steady state (frames {}..{}): worst |position error| per axis {:.2?} counts, worst |speed error| {:.3?} rad/s",
        steady.0, steady.1, b.pos, b.spd
    );
    let ends: Vec<u64> = rig
        .marks
        .iter()
        .skip(1)
        .map(|m| m.k)
        .chain([rig.k])
        .collect();
    for (m, &end) in rig.marks.iter().zip(&ends) {
        let r = measure(&rig, m, end, &b, &tainted);
        if m.gap_goal && r.ratio_50 > 2.0 {
            failures.push(format!(
                "{}: worst speed error in the next {GOAL_FRAMES} frames is {:.1}× the steady-state worst (goal ≤ 2×)",
                r.name, r.ratio_50
            ));
        }
        let reinit = r.flags.contains("REINIT");
        // Item 2's goal: the position within 2 counts of the true motion at
        // the re-initialising frame and in every frame after it (the filter
        // restarts from the speed of the motion, frame.rs `Why`), and the
        // speed error in the next 50 frames within the gap goal's 2× the
        // steady-state worst. RESET restarts at speed 0 (its lag is tabled).
        let at_reinit = r.pos_reinit.unwrap_or(r.pos_max);
        if (m.continuity_goal || reinit) && !m.name.contains("RESET") {
            if r.pos_max > 2.0 {
                failures.push(format!(
                    "{}: position error {:.2} counts in the window (goal ≤ 2; at the re-initialisation {at_reinit:.2})",
                    r.name, r.pos_max
                ));
            }
            if r.ratio_50 > 2.0 {
                failures.push(format!(
                    "{}: worst speed error in the next {GOAL_FRAMES} frames is {:.1}× the steady-state worst (goal ≤ 2×)",
                    r.name, r.ratio_50
                ));
            }
        }
        if let (Some(ok), Some((step, retuned))) = (m.retune, r.step) {
            if !ok {
                failures.push(format!("{}: tune failed (see the log above)", r.name));
            } else if step > 1.0 || !retuned || !r.flags.contains("RETUNED") {
                failures.push(format!(
                    "{}: speed step {step:.2} rad/s at 600 r/min, axis RETUNED {retuned} (goal ≤ 1 rad/s, RETUNED)",
                    r.name
                ));
            }
        }
        if r.seen < 10 {
            failures.push(format!("{}: only {} frames measured", r.name, r.seen));
        }
        rows.push(r);
    }
    eprintln!(
        "server: frames {}, lost {} (not sent on purpose {}), restarts {}, stale events {}; answers read {}; sample indices left out for unplanned losses {}",
        u(&s, "frames"),
        u(&s, "lost"),
        rig.not_sent,
        u(&s, "restarts"),
        u(&s, "stale_events"),
        rig.answers.len(),
        tainted.len()
    );
    drop(rig);

    // --- A second live publisher, CPU hogs on both cores. ---
    let instance = unique_instance("dist-two");
    let _cleanup2 = InstanceCleanup::new(&instance);
    let dir2 = Scratch::new("dist-two");
    let (hist, log) = (dir2.join("hist"), dir2.join("serve.log"));
    let server = serve(&instance, &hist, &log);
    wait_for_server(&instance);
    let mut rig = Rig::new(&instance);
    rig.run(300);
    let steady = (rig.k, rig.k + 300);
    rig.run(300);
    let at = rig.k;
    // The second master: other speeds, other counts; its frames must be counted, not followed.
    rig.second = Some(Publisher::new(
        &instance,
        [900.0, 1200.0, 200.0, 700.0],
        [5_000, 6_000, 7_000, 8_000],
    ));
    let hogs = hogs();
    rig.run(2000);
    drop(hogs);
    rig.mark(
        "a second live publisher for 2 s, CPU hogs on both cores",
        at,
        false,
        true,
    );
    let end = rig.k;
    rig.run(50);
    let s = stop(server, &hist, &log);
    rig.drain();
    let tainted = rig.tainted();
    let b = band(&rig, steady.0, steady.1, &tainted);
    let mut r = measure(&rig, &rig.marks[0], end, &b, &tainted);
    let (restarts, foreign) = (u(&s, "restarts"), u(&s, "foreign_frames"));
    r.name = format!("{} (restarts {restarts}, foreign_frames {foreign})", r.name);
    if restarts != 0 {
        failures.push(format!(
            "two live publishers under load: restarts {restarts} (goal 0)"
        ));
    }
    if foreign == 0 {
        failures.push("two live publishers: foreign_frames 0".into());
    }
    if r.pos_max > 2.0 + b.pos.iter().fold(0.0, |m: f64, &p| m.max(p)) {
        failures.push(format!(
            "two live publishers: position error {:.1} counts: the second one was followed",
            r.pos_max
        ));
    }
    rows.push(r);
    eprintln!(
        "two publishers: frames {}, lost {}, foreign_frames {foreign}, restarts {restarts}; sample indices left out {}",
        u(&s, "frames"),
        u(&s, "lost"),
        tainted.len()
    );

    let t = table(&rows);
    println!("\n{t}");
    eprintln!("\n{t}");
    assert!(
        failures.is_empty(),
        "{} goal(s) of issue 21 not met:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// `source --axes 2 --period-us 1000 --profile constant --speed-rpm RPM`.
fn cli_source(instance: &str, rpm: &str) -> ChildGuard {
    ChildGuard::spawn(
        Command::new(bin())
            .args(["source", "--instance", instance, "--axes", "2"])
            .args([
                "--period-us",
                "1000",
                "--profile",
                "constant",
                "--speed-rpm",
                rpm,
            ])
            .args(["--frames", "100000000"])
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap()
}

/// Issue 21 item 4: two `source` processes on one `serve` for 2 s with CPU
/// hogs on both cores: the second is counted, never followed, and nothing
/// restarts; SIGKILL the followed one: exactly one restart, and the estimates
/// follow the second.
#[test]
fn serve_two_live_sources_under_load_never_restart_and_switch_once_when_the_followed_dies_works() {
    let instance = unique_instance("arb");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("dist");
    let (hist, log) = (dir.join("hist"), dir.join("serve.log"));
    let server = ChildGuard::spawn(
        Command::new(bin())
            .args(["serve", "--instance", &instance, "--axes", "2"])
            .args(["--period-us", "1000", "--wait", "event", "--hist-dir"])
            .arg(&hist)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap()),
    )
    .unwrap();
    let mut stream = EstimateStream::new(&instance).unwrap().expect_axes(2);
    stream.wait_for_server(PATIENCE).unwrap();
    let mut stats = StatsStream::new(&instance).unwrap();
    let near = |rpm: f64| {
        move |e: &[AxisEstimate]| (f64::from(e[0].velocity) - rpm / 60.0 * TAU).abs() < 1.0
    };
    let wait_for = |stream: &mut EstimateStream, ok: &dyn Fn(&[AxisEstimate]) -> bool| {
        let deadline = Instant::now() + PATIENCE;
        while Instant::now() < deadline {
            if let Some(f) = stream.next_timeout(Duration::from_millis(50)).unwrap() {
                if f.header().flags & frame_flags::REJECTED == 0 && ok(f.estimates()) {
                    return true;
                }
            }
        }
        false
    };
    // 300 r/min (31.4 rad/s) followed, then a second master at 900 r/min.
    let mut first = cli_source(&instance, "300");
    assert!(
        wait_for(&mut stream, &near(300.0)),
        "never followed the first source"
    );
    let _second = cli_source(&instance, "900");
    let hogs = hogs();
    let t_hogs = Instant::now();
    let mut followed_second = 0;
    while t_hogs.elapsed() < Duration::from_secs(2) {
        if let Some(f) = stream.next_timeout(Duration::from_millis(50)).unwrap() {
            if f.header().flags & frame_flags::REJECTED == 0 && near(900.0)(f.estimates()) {
                followed_second += 1;
            }
        }
    }
    drop(hogs);
    // A stats sample published after the hogs stopped covers the whole 2 s.
    let t_stop = Instant::now();
    let mut during = None;
    while during.is_none() && t_stop.elapsed() < PATIENCE {
        if let Some(s) = stats.next_timeout(Duration::from_millis(100)).unwrap() {
            if t_stop.elapsed() > Duration::from_millis(5) {
                during = Some(s);
            }
        }
    }
    let during = during.expect("stats after the hogs");
    eprintln!(
        "2 s of two live sources under CPU hogs: frames {}, lost {}, restarts {}, foreign_frames {}, stale events {}; estimates of the second source seen {followed_second}",
        during.frames, during.lost, during.restarts, during.foreign_frames, during.stale_events
    );
    assert_eq!(during.restarts, 0, "{during:?}");
    assert!(during.foreign_frames > 0, "{during:?}");
    assert_eq!(
        followed_second, 0,
        "the second source's speed was published"
    );
    // The followed source dies: one switch.
    let t_kill = Instant::now();
    first.kill();
    assert!(
        wait_for(&mut stream, &near(900.0)),
        "never followed the second source"
    );
    eprintln!(
        "followed the second source {:.0} ms after the SIGKILL of the first",
        t_kill.elapsed().as_secs_f64() * 1e3
    );
    std::thread::sleep(Duration::from_millis(200));
    assert!(wait_for(&mut stream, &near(900.0)));
    drop(stream);
    drop(stats);
    let s = stop(server, &hist, &log);
    eprintln!(
        "end: restarts {}, foreign_frames {}, stale events {}",
        u(&s, "restarts"),
        u(&s, "foreign_frames"),
        u(&s, "stale_events")
    );
    assert_eq!(u(&s, "restarts"), 1, "{s}");
    assert!(u(&s, "foreign_frames") >= during.foreign_frames, "{s}");
}
