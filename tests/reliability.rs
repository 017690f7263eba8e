//! Failure behaviour of the real server: crashed and restarted publishers and
//! servers, slow and stopped subscribers, malformed frames, bad configuration,
//! a test-sized soak and access by another user. Every process is the real
//! binary (or this test binary as a helper), on its own unique instance,
//! killed by PID on every path ([`ChildGuard`]); shared memory is cleaned by
//! [`InstanceCleanup`]. No test asserts a maximum time: [`PATIENCE`] only
//! stops a hung test. See the docs/failure-behaviour.md.

use std::f64::consts::TAU;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::ipc::abi::*;
use encoder_estimator::ipc::client::{EstimateStream, SampleSource, StatsStream, monotonic_now_ns};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

use crate::util::{
    self as util, ChildGuard, InstanceCleanup, PATIENCE, Scratch, Stderr, bin, is_root,
    output_locked, root, services_named, skip, source, summary, u, unique_instance,
};

/// The filters the server tests run: the default (`sslkf`) and the M-method baseline.
const FILTERS: [Option<&str>; 2] = [None, Some("m-method")];

/// `serve` on `instance` (SCHED_OTHER, event wait), stderr to `log`.
fn serve(instance: &str, filter: Option<&str>, log: &Path, extra: &[&str]) -> ChildGuard {
    let filter = filter.map_or(vec![], |f| vec!["--filter", f]);
    let args = [&["--priority", "0", "--wait", "event"][..], &filter, extra].concat();
    util::serve(instance, &args, Stderr::File(log))
}

fn alive(child: &mut ChildGuard) -> bool {
    child
        .0
        .as_mut()
        .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// Waits for a frame satisfying `ok`; returns it (header, estimates) or panics with `what`.
fn wait_frame(
    stream: &mut EstimateStream,
    what: &str,
    mut ok: impl FnMut(&EstimateHeader, &[AxisEstimate]) -> bool,
) -> (EstimateHeader, Vec<AxisEstimate>) {
    let deadline = Instant::now() + PATIENCE;
    let mut last = None;
    while Instant::now() < deadline {
        if let Some(f) = stream.next_timeout(Duration::from_millis(100)).unwrap() {
            let (h, e) = (*f.header(), f.estimates().to_vec());
            if ok(&h, &e) {
                return (h, e);
            }
            last = Some((h, e));
        }
    }
    panic!("no frame where {what}; last: {last:?}");
}

/// Stats satisfying `ok` (published once a second), or panics with `what`.
fn wait_stats(stats: &mut StatsStream, what: &str, ok: impl Fn(&LoopStats) -> bool) -> LoopStats {
    let deadline = Instant::now() + PATIENCE;
    let mut last = None;
    while Instant::now() < deadline {
        if let Some(s) = stats.next_timeout(Duration::from_millis(200)).unwrap() {
            if ok(&s) {
                return s;
            }
            last = Some(s);
        }
    }
    panic!("no stats where {what}; last: {last:?}");
}

/// Speed of axis `i` of `n` of `source --profile constant --speed-rpm rpm`, rad/s.
fn source_omega(rpm: f64, i: usize, n: usize) -> f64 {
    rpm * TAU / 60.0 * (1.0 + i as f64 / n as f64)
}

/// Within 2 % + 6 rad/s (one count per period is 5.1 rad/s: the M-method's resolution).
fn tracks(e: &[AxisEstimate], rpm: f64) -> bool {
    e.iter().enumerate().all(|(i, x)| {
        let w = source_omega(rpm, i, e.len());
        x.status == 0 && (f64::from(x.velocity) - w).abs() < 0.02 * w + 6.0
    })
}

fn fresh(h: &EstimateHeader, e: &[AxisEstimate]) -> bool {
    h.flags & (frame_flags::STALE | frame_flags::REJECTED) == 0
        && e.iter().all(|x| x.status & axis_status::STALE == 0)
}

/// Whether iceoryx2 lists a node (alive or dead) created by process `pid`.
fn node_of_pid_listed(pid: u32) -> bool {
    let mut found = false;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        let id = match &state {
            NodeState::Alive(v) => Some(*v.id()),
            NodeState::Dead(v) => Some(*v.id()),
            _ => None,
        };
        if id
            .and_then(|i| i.pid::<ipc::Service>().ok())
            .map(|p| p.value() as u32)
            == Some(pid)
        {
            found = true;
        }
        CallbackProgression::Continue
    });
    found
}

/// Names of the iceoryx2 services whose name contains `instance`.
fn services_of(instance: &str) -> Vec<String> {
    let mut names = Vec::new();
    let _ = ipc::Service::list(Config::global_config(), |s| {
        let name = s.static_details.name().as_str().to_owned();
        if name.contains(instance) {
            names.push(name);
        }
        CallbackProgression::Continue
    });
    names
}

/// Sends SIGTERM to `child` and waits for it to exit; the summary it wrote to `dir`.
fn stop_and_summary(child: &mut ChildGuard, dir: &Path) -> serde_json::Value {
    // SAFETY: kill(2) on the PID of a child this test spawned and has not reaped.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = child
        .wait_timeout(PATIENCE)
        .expect("server exits on SIGTERM");
    assert!(status.success(), "server exit: {status:?}");
    summary(dir)
}

/// Sends frame `sequence` (8 axes at count 0) from `src`, a publisher that
/// stays alive, and waits for its answer. A `source` process that exits may
/// take its last unread frames with it (iceoryx2 drops a departed publisher's
/// samples); frames sent around such anchors are all accounted by sequence.
fn anchor(src: &mut SampleSource, stream: &mut EstimateStream, sequence: u64) {
    src.set_next_sequence(sequence);
    src.publish(monotonic_now_ns(), |_| AxisSample::default())
        .unwrap();
    wait_frame(
        stream,
        &format!("anchor frame {sequence} is answered"),
        |h, _| h.sequence == sequence,
    );
}

/// `source` arguments for an axis at rest (count 0, like the anchors).
const AT_REST: [&str; 6] = ["--axes", "8", "--profile", "constant", "--speed-rpm", "0"];

// ---- 1. publisher crash and restart ----

#[test]
fn source_sigkill_and_restart_works() {
    for filter in FILTERS {
        let instance = unique_instance("rel-src-kill");
        let _cleanup = InstanceCleanup::new(&instance);
        let scratch = Scratch::new(&instance);
        let log = scratch.path("serve.log");
        let mut server = serve(&instance, filter, &log, &["--duration", "120"]);
        let mut sut = EstimateStream::new(&instance).unwrap().expect_axes(8);
        let mut stats = StatsStream::new(&instance).unwrap();
        sut.wait_for_server(PATIENCE).unwrap();
        let src_args = ["--axes", "8", "--profile", "constant", "--speed-rpm"];

        let mut first = source(&instance, &[&src_args[..], &["300"]].concat());
        let (before, _) = wait_frame(&mut sut, "the first source is tracked", |h, e| {
            fresh(h, e) && tracks(e, 300.0)
        });
        let dead_pid = first.id();
        first.kill();

        // The server keeps publishing holds, flagged STALE on the header and every axis.
        let (stale, held) = wait_frame(&mut sut, "every axis is STALE", |h, e| {
            h.flags & frame_flags::STALE != 0
                && e.iter().all(|x| x.status & axis_status::STALE != 0)
        });
        let (stale2, _) = wait_frame(&mut sut, "a later hold", |h, _| {
            h.output_sequence > stale.output_sequence
        });
        assert!(stale2.flags & frame_flags::STALE != 0, "{stale2:?}");
        assert!(
            stale.sequence >= before.sequence,
            "hold answers the last input"
        );
        assert!(held.iter().all(|x| x.velocity.is_finite()), "{held:?}");
        assert!(alive(&mut server), "server died: {}", read(&log));

        // A new source on the same instance: sequence restarts at 1 → REINIT.
        let _second = source(&instance, &[&src_args[..], &["600"]].concat());
        let (after, _) = wait_frame(&mut sut, "the new source is tracked", |h, e| {
            fresh(h, e) && tracks(e, 600.0)
        });
        eprintln!("before the kill {before:?}; after the restart {after:?}");
        let s = wait_stats(&mut stats, "the restart is counted", |s| s.restarts >= 1);
        assert_eq!(s.restarts, 1, "{s:?}");
        assert!(s.stale_events >= 1, "{s:?}");

        // The SIGKILLed source's node is cleaned once another node is created
        // (the new source's, and our streams' opens); check by its PID.
        let deadline = Instant::now() + PATIENCE;
        while node_of_pid_listed(dead_pid) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(
            !node_of_pid_listed(dead_pid),
            "the dead source's node (pid {dead_pid}) was never cleaned"
        );
        assert!(alive(&mut server), "server died: {}", read(&log));
    }
}

/// More source crashes than the `samples` service has publisher slots: each
/// dead publisher is cleaned, so every new source still connects.
#[test]
fn source_sigkill_more_times_than_publisher_slots_works() {
    let instance = unique_instance("rel-src-kill-n");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let log = scratch.path("serve.log");
    let mut server = serve(&instance, None, &log, &["--axes", "2", "--duration", "120"]);
    let mut sut = EstimateStream::new(&instance).unwrap().expect_axes(2);
    sut.wait_for_server(PATIENCE).unwrap();
    for round in 0..qos::MAX_PUBLISHERS + 2 {
        let rpm = 100.0 + 100.0 * round as f64;
        let rpm_text = rpm.to_string();
        let mut src = source(
            &instance,
            &[
                "--axes",
                "2",
                "--profile",
                "constant",
                "--speed-rpm",
                &rpm_text,
            ],
        );
        wait_frame(&mut sut, &format!("source #{round} is tracked"), |h, e| {
            fresh(h, e) && tracks(e, rpm)
        });
        src.kill();
    }
    assert!(alive(&mut server), "server died: {}", read(&log));
}

// ---- 2. server crash and restart ----

#[test]
fn serve_sigkill_and_restart_works() {
    for filter in FILTERS {
        let instance = unique_instance("rel-srv-kill");
        let _cleanup = InstanceCleanup::new(&instance);
        let scratch = Scratch::new(&instance);
        let mut src = source(
            &instance,
            &["--axes", "4", "--profile", "constant", "--speed-rpm", "300"],
        );
        let mut sut = EstimateStream::new(&instance).unwrap().expect_axes(4);
        let mut first = serve(
            &instance,
            filter,
            &scratch.path("a.log"),
            &["--axes", "4", "--duration", "120"],
        );
        let (a, _) = wait_frame(&mut sut, "server A tracks", |h, e| {
            fresh(h, e) && tracks(e, 300.0)
        });
        let (a, _) = wait_frame(&mut sut, "a later frame of A", |h, _| {
            h.output_sequence > a.output_sequence + 100
        });
        first.kill();
        std::thread::sleep(Duration::from_millis(300));

        // Not refused: the kernel released the flock, the stale ports are cleaned at start.
        let log_b = scratch.path("b.log");
        let mut second = serve(
            &instance,
            filter,
            &log_b,
            &["--axes", "4", "--duration", "120"],
        );
        let (b, _) = wait_frame(&mut sut, "server B answers the same stream", |h, _| {
            h.output_sequence < a.output_sequence
        });
        assert!(
            alive(&mut second),
            "second server refused: {}",
            read(&log_b)
        );
        eprintln!("last seen from A {a:?}; first seen from B {b:?}");
        // The source ran on through the ≥ 300 ms outage (≥ 2000 periods): its sequence jumped.
        assert!(
            b.sequence > a.sequence + 1000,
            "input sequence jumps over the outage: A {a:?}, B {b:?}"
        );
        wait_frame(&mut sut, "server B tracks", |h, e| {
            fresh(h, e) && tracks(e, 300.0)
        });
        assert!(
            alive(&mut src),
            "the source did not survive the server crash"
        );
        assert!(
            !read(&log_b).contains("already running"),
            "{}",
            read(&log_b)
        );
    }
}

// ---- 3. slow or dead subscriber ----

/// Env var that turns [`estimate_subscriber_child`] into a reading subscriber of that instance.
const SUBSCRIBER_ENV: &str = "ENCODER_ESTIMATOR_TEST_SUBSCRIBER";

/// Not a test: the body of the subscriber process that
/// `serve_with_stalled_subscribers_is_not_blocked_works` SIGSTOPs.
#[test]
#[ignore = "helper process for serve_with_stalled_subscribers_is_not_blocked_works"]
fn estimate_subscriber_child() {
    let Ok(instance) = std::env::var(SUBSCRIBER_ENV) else {
        return;
    };
    let mut stream = EstimateStream::new(&instance).unwrap();
    let stop = Instant::now() + Duration::from_secs(120);
    while Instant::now() < stop {
        let _ = stream.next_timeout(Duration::from_millis(10));
    }
}

/// Runs serve + a paced source of `frames` frames; returns the server's summary.
fn subscriber_run(instance: &str, frames: u64, stalled: bool) -> serde_json::Value {
    let scratch = Scratch::new(instance);
    let hist = scratch.path("hist");
    let mut server = serve(
        instance,
        None,
        &scratch.path("serve.log"),
        &["--hist-dir", hist.to_str().unwrap()],
    );
    let probe = EstimateStream::new(instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    // A subscriber in this process that never reads, and a process that is stopped.
    let never_reads = stalled.then(|| EstimateStream::new(instance).unwrap());
    let stopped = stalled.then(|| {
        let child = ChildGuard::spawn(
            Command::new(std::env::current_exe().unwrap())
                .args([
                    "--exact",
                    "reliability::estimate_subscriber_child",
                    "--ignored",
                    "--test-threads=1",
                ])
                .env(SUBSCRIBER_ENV, instance)
                .stdout(Stdio::null())
                .stderr(Stdio::null()),
        )
        .unwrap();
        // Wait until it subscribed (a second subscriber besides `probe` and `never_reads`).
        let names = ServiceNames::new(instance).unwrap();
        let node = qos::create_node("test-count").unwrap();
        let svc = qos::estimates_service(&node, &names).unwrap();
        let deadline = Instant::now() + PATIENCE;
        while svc.dynamic_config().number_of_subscribers() < 3 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(svc.dynamic_config().number_of_subscribers() >= 3);
        // SAFETY: kill(2) on the PID of a child this test spawned.
        unsafe { libc::kill(child.id() as i32, libc::SIGSTOP) };
        // The stop is delivered asynchronously: poll /proc until the state is T.
        let stat_path = format!("/proc/{}/stat", child.id());
        let deadline = Instant::now() + PATIENCE;
        let mut stat = read(Path::new(&stat_path));
        while !stat.contains(") T ") && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
            stat = read(Path::new(&stat_path));
        }
        assert!(stat.contains(") T "), "not stopped: {stat}");
        child
    });
    // Frames 1 and `frames` from an anchor publisher, 2..frames-1 from a `source` process.
    let mut probe = probe;
    let mut anchors = SampleSource::new(instance, 8).unwrap();
    anchor(&mut anchors, &mut probe, 1);
    let (f, n) = ("2".to_string(), (frames - 2).to_string());
    let mut src = source(
        instance,
        &[&AT_REST[..], &["--first-sequence", &f, "--frames", &n]].concat(),
    );
    assert!(src.wait_timeout(PATIENCE * 4).is_some_and(|s| s.success()));
    anchor(&mut anchors, &mut probe, frames);
    drop(probe);
    std::thread::sleep(Duration::from_millis(200));
    let s = stop_and_summary(&mut server, &hist);
    drop(never_reads);
    drop(stopped);
    s
}

#[test]
fn serve_with_stalled_subscribers_is_not_blocked_works() {
    let frames = 10_000;
    let base_instance = unique_instance("rel-sub-base");
    let _c1 = InstanceCleanup::new(&base_instance);
    let baseline = subscriber_run(&base_instance, frames, false);
    let instance = unique_instance("rel-sub-stall");
    let _c2 = InstanceCleanup::new(&instance);
    let sut = subscriber_run(&instance, frames, true);
    for s in [&baseline, &sut] {
        assert_eq!(u(s, "frames") + u(s, "lost"), frames, "{s}");
        assert!(u(s, "published") >= u(s, "frames"), "{s}");
        assert_eq!(u(s, "rejected"), 0, "{s}");
    }
    let p99 = |s: &serde_json::Value| s["compute_ns"]["p99"].as_u64().unwrap().max(1);
    let ratio = p99(&sut) as f64 / p99(&baseline) as f64;
    eprintln!(
        "compute p99: baseline {} ns, stalled subscribers {} ns (×{ratio:.2}); e2e p99 {} / {} ns",
        p99(&baseline),
        p99(&sut),
        baseline["e2e_ns"]["p99"],
        sut["e2e_ns"]["p99"]
    );
    assert!(ratio < 5.0, "compute p99 ×{ratio:.2}: {baseline} vs {sut}");
}

// ---- 4. bad frames through the real server ----

/// A raw samples publisher that can send any header with any slice length.
struct RawSource {
    publisher: qos::SamplesPublisher,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    _service: qos::SamplesService,
    _node: Node<ipc::Service>,
}

impl RawSource {
    fn new(instance: &str) -> Self {
        let names = ServiceNames::new(instance).unwrap();
        let node = qos::create_node("test-raw-source").unwrap();
        let service = qos::samples_service(&node, &names).unwrap();
        let ready = qos::samples_ready_service(&node, &names).unwrap();
        Self {
            publisher: qos::samples_publisher(&service, 16).unwrap(),
            notifier: qos::notifier(&ready).unwrap(),
            _service: service,
            _node: node,
        }
    }

    fn send(&self, header: SampleHeader, samples: &[AxisSample]) {
        let mut s = self.publisher.loan_slice_uninit(samples.len()).unwrap();
        *s.user_header_mut() = header;
        s.write_from_slice(samples).send().unwrap();
        self.notifier.notify().unwrap();
    }
}

/// Every estimate frame, in order (a raw subscriber: nothing skipped).
struct AllFrames(
    qos::EstimatesSubscriber,
    qos::EstimatesService,
    #[allow(dead_code)] Node<ipc::Service>,
);

impl AllFrames {
    fn new(instance: &str) -> Self {
        let names = ServiceNames::new(instance).unwrap();
        let node = qos::create_node("test-all-frames").unwrap();
        let svc = qos::estimates_service(&node, &names).unwrap();
        Self(qos::estimates_subscriber(&svc).unwrap(), svc, node)
    }

    fn next(&self) -> Option<(EstimateHeader, Vec<AxisEstimate>)> {
        let deadline = Instant::now() + PATIENCE;
        while Instant::now() < deadline {
            if let Some(s) = self.0.receive().unwrap() {
                return Some((*s.user_header(), s.payload().to_vec()));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        None
    }
}

const AXES: usize = 4;

struct BadFrameRun {
    raw: RawSource,
    out: AllFrames,
    sequence: u64,
    counts: [i32; AXES],
    speed: [i32; AXES],
}

impl BadFrameRun {
    fn header(&self, sequence: u64) -> SampleHeader {
        SampleHeader {
            sequence,
            sample_time_ns: monotonic_now_ns(),
            axis_count: AXES as u32,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        }
    }

    fn samples(&self) -> Vec<AxisSample> {
        self.counts
            .iter()
            .map(|&count| AxisSample {
                count,
                expected_accel: 0.0,
                ..Default::default()
            })
            .collect()
    }

    /// Advances the counts one period; the next sequence.
    fn advance(&mut self) -> u64 {
        for (c, v) in self.counts.iter_mut().zip(self.speed) {
            *c = c.wrapping_add(v);
        }
        self.sequence += 1;
        self.sequence
    }

    /// Sends and returns the server's answer (the next frame published).
    fn exchange(
        &self,
        header: SampleHeader,
        samples: &[AxisSample],
    ) -> (EstimateHeader, Vec<AxisEstimate>) {
        self.raw.send(header, samples);
        let (h, e) = self.out.next().expect("an answer");
        assert_eq!(h.sequence, header.sequence, "answers another frame: {h:?}");
        assert!(
            e.iter().all(|x| x.position.is_finite()
                && x.velocity.is_finite()
                && x.acceleration.is_finite()),
            "{e:?}"
        );
        (h, e)
    }

    /// A good frame; returns the answer.
    fn good(&mut self) -> (EstimateHeader, Vec<AxisEstimate>) {
        let seq = self.advance();
        self.exchange(self.header(seq), &self.samples())
    }

    /// `k` good frames; the last answer must be flag-free on every axis.
    fn settle(&mut self, k: usize) -> Vec<AxisEstimate> {
        let mut last = Vec::new();
        for _ in 0..k {
            let (h, e) = self.good();
            last = e;
            // This test exchanges one frame at a time and stamps each with
            // the clock at send, not on the server's period: TIME_MISMATCH
            // (like LATE) says so, and is not what this test is about.
            assert_eq!(
                h.flags & !(frame_flags::LATE | frame_flags::TIME_MISMATCH),
                0,
                "{h:?}"
            );
        }
        assert!(last.iter().all(|x| x.status == 0), "{last:?}");
        last
    }
}

#[test]
fn serve_bad_frames_are_counted_and_flagged_works() {
    for filter in FILTERS {
        let instance = unique_instance("rel-bad");
        let _cleanup = InstanceCleanup::new(&instance);
        let scratch = Scratch::new(&instance);
        let hist = scratch.path("hist");
        let log = scratch.path("serve.log");
        let axes = AXES.to_string();
        let mut server = serve(
            &instance,
            filter,
            &log,
            &[
                "--axes",
                &axes,
                "--stale-periods",
                "1000000",
                "--hist-dir",
                hist.to_str().unwrap(),
            ],
        );
        let out = AllFrames::new(&instance);
        let mut stats = StatsStream::new(&instance).unwrap();
        let deadline = Instant::now() + PATIENCE;
        while out.1.dynamic_config().number_of_publishers() == 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut run = BadFrameRun {
            raw: RawSource::new(&instance),
            out,
            sequence: 0,
            counts: [0, 1000, -5000, i32::MAX - 20],
            speed: [3, -2, 5, 1],
        };
        let (h, _) = run.good();
        assert_eq!(h.flags & frame_flags::REINIT, frame_flags::REINIT);
        let held = run.settle(50);

        // Rejected: header/slice mismatch, wrong axis count, wrong ABI version.
        let next = run.sequence + 1;
        let s = run.samples();
        let mut rejects = Vec::new();
        let mut h = run.header(next);
        rejects.push((h, s[..3].to_vec())); // header says 4, slice holds 3
        let mut long = s.clone();
        long.extend_from_slice(&s);
        rejects.push((h, long)); // slice holds 8
        h.axis_count = 5;
        let mut five = s.clone();
        five.push(s[0]);
        rejects.push((h, five)); // wrong axis count, consistent slice
        h.axis_count = 3;
        rejects.push((h, s.clone())); // header differs from slice and from the config
        let mut h = run.header(next);
        h.abi_version = 0;
        rejects.push((h, s.clone()));
        h.abi_version = ABI_VERSION + 1;
        rejects.push((h, s.clone()));
        rejects.push((h, Vec::new())); // empty slice
        for (h, s) in &rejects {
            let (ah, ae) = run.exchange(*h, s);
            assert_eq!(
                ah.flags & frame_flags::REJECTED,
                frame_flags::REJECTED,
                "{ah:?}"
            );
            assert_eq!(ae, held, "a rejected frame changed the estimates");
        }
        let held = run.settle(5);
        let _ = held;

        // ă: NaN, +Inf, −Inf, 1e30 on axes 1..4, axis 0 untouched.
        let mut invalid = 0;
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30] {
            let seq = run.advance();
            let mut s = run.samples();
            for x in &mut s[1..] {
                x.expected_accel = bad;
            }
            let (_, e) = run.exchange(run.header(seq), &s);
            assert_eq!(e[0].status, 0, "{bad}: axis 0 poisoned: {e:?}");
            for x in &e[1..] {
                assert_eq!(
                    x.status & axis_status::INVALID_INPUT,
                    axis_status::INVALID_INPUT,
                    "{bad}: {e:?}"
                );
            }
            invalid += AXES as u64 - 1;
        }
        run.settle(5);

        // Count jump: axis 2 moves 100 000 counts in one period (ωmax allows ~31).
        run.counts[2] = run.counts[2].wrapping_add(100_000);
        let (_, e) = run.good();
        assert_eq!(
            e[2].status,
            axis_status::COUNT_JUMP | axis_status::REINIT,
            "{e:?}"
        );
        for i in [0, 1, 3] {
            assert_eq!(e[i].status, 0, "axis {i} poisoned by the jump: {e:?}");
        }
        run.settle(5);

        // Duplicate: not answered (the next answer is for the next frame).
        let dup = run.header(run.sequence);
        run.raw.send(dup, &run.samples());
        run.good();

        // Gap of 3 frames: predicted through, GAP flags.
        for _ in 0..3 {
            run.advance();
        }
        let (h, e) = run.good();
        assert_eq!(h.flags & frame_flags::GAP, frame_flags::GAP, "{h:?}");
        assert!(e.iter().all(|x| x.status == axis_status::GAP), "{e:?}");
        run.settle(5);

        // Reordered: k+2 before k+1. k+2 is a gap of one; k+1 arrives late
        // (within the reorder window, same source): ignored, not answered.
        let k = run.sequence;
        let s1 = {
            run.advance();
            run.samples()
        };
        let s2 = {
            run.advance();
            run.samples()
        };
        let (h2, _) = run.exchange(run.header(k + 2), &s2);
        assert_eq!(h2.flags & frame_flags::GAP, frame_flags::GAP, "{h2:?}");
        run.raw.send(run.header(k + 1), &s1);
        // The next frame continues from k+2: no gap, no re-initialisation.
        let (h, e) = run.good();
        assert_eq!(
            h.flags & (frame_flags::GAP | frame_flags::REINIT),
            0,
            "{h:?}"
        );
        assert!(e.iter().all(|x| x.status == 0), "{e:?}");
        run.settle(5);

        // RESET flag: every axis re-initialised.
        let seq = run.advance();
        let mut h = run.header(seq);
        h.flags = sample_flags::RESET;
        let (ah, e) = run.exchange(h, &run.samples());
        assert_eq!(ah.flags & frame_flags::REINIT, frame_flags::REINIT);
        assert!(
            e.iter().all(|x| x.status & axis_status::REINIT != 0),
            "{e:?}"
        );
        run.settle(20);
        assert!(alive(&mut server), "server died: {}", read(&log));

        let expected = [
            ("rejected", rejects.len() as u64),
            // The duplicate and the late frame.
            ("duplicates", 2),
            // The RESET flag.
            ("restarts", 1),
            ("count_jumps", 1),
            ("invalid_inputs", invalid),
            // The gap of 3 and k+1 (counted lost when k+2 came).
            ("lost", 3 + 1),
        ];
        let of = |s: &LoopStats| {
            [
                s.rejected,
                s.duplicates,
                s.restarts,
                s.count_jumps,
                s.invalid_inputs,
                s.lost,
            ]
        };
        let want: Vec<u64> = expected.iter().map(|e| e.1).collect();
        wait_stats(&mut stats, &format!("the stats count {expected:?}"), |s| {
            of(s)[..] == want[..]
        });
        let sum = stop_and_summary(&mut server, &hist);
        for (key, want) in expected {
            // summary.json keeps late frames apart (`reordered`); the wire folds them in.
            let got = if key == "duplicates" {
                u(&sum, "duplicates") + u(&sum, "reordered")
            } else {
                u(&sum, key)
            };
            assert_eq!(got, want, "summary {key} ({filter:?}): {sum}");
        }
        assert_eq!(u(&sum, "reordered"), 1, "{sum}");
    }
}

// ---- 6. bad configuration ----

/// `serve --config` with `toml`; asserts it fails before creating any service,
/// with a message containing every one of `needles` (`{file}` = the path).
fn config_fails(tag: &str, toml: Option<&str>, needles: &[&str]) {
    let instance = unique_instance(&format!("rel-cfg-{tag}"));
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let file = scratch.path(&format!("{tag}.toml"));
    if let Some(text) = toml {
        std::fs::write(&file, text).unwrap();
    }
    let log = scratch.path("stderr.log");
    let mut child = ChildGuard::spawn(
        Command::new(bin())
            .args([
                "serve",
                "--instance",
                &instance,
                "--priority",
                "0",
                "--duration",
                "5",
                "--config",
            ])
            .arg(&file)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap()),
    )
    .unwrap();
    let status = child.wait_timeout(PATIENCE).expect("serve exits");
    let stderr = read(&log);
    assert!(!status.success(), "{tag}: accepted: {stderr}");
    let file_text = file.display().to_string();
    for n in needles {
        let n = n.replace("{file}", &file_text);
        assert!(stderr.contains(&n), "{tag}: message lacks `{n}`: {stderr}");
    }
    let services = services_of(&instance);
    assert!(services.is_empty(), "{tag}: services created: {services:?}");
    eprintln!("{tag}: {}", stderr.trim());
}

const AXIS: &str = "[[axis]]\nname = \"spindle\"\ncounts_per_rev = 8192\n";

#[test]
fn serve_config_unknown_key_fails() {
    config_fails(
        "unknown-key",
        Some(&format!("{AXIS}omega_max = 3\n")),
        &["{file}:4:", "axis `spindle`", "key `omega_max`"],
    );
}

#[test]
fn serve_config_wrong_value_type_fails() {
    config_fails(
        "wrong-type",
        Some("[[axis]]\nname = \"spindle\"\ncounts_per_rev = \"8192\"\n"),
        &["{file}:3:", "axis `spindle`", "key `counts_per_rev`"],
    );
}

#[test]
fn serve_config_duplicate_axis_name_fails() {
    config_fails(
        "dup-axis",
        Some(&format!("{AXIS}{AXIS}")),
        &["{file}", "axis `spindle`", "duplicate axis name"],
    );
}

#[test]
fn serve_config_zero_period_fails() {
    config_fails(
        "zero-period",
        Some(&format!("period_us = 0\n{AXIS}")),
        &["{file}", "period_us"],
    );
}

#[test]
fn serve_config_bad_counts_per_rev_fails() {
    for cpr in ["0", "-8192"] {
        config_fails(
            &format!("cpr{cpr}"),
            Some(&format!(
                "[[axis]]\nname = \"spindle\"\ncounts_per_rev = {cpr}\n"
            )),
            &["{file}", "axis `spindle`", "counts_per_rev", cpr],
        );
    }
}

#[test]
fn serve_config_bad_filter_parameters_fail() {
    for (tag, spec) in [
        ("phi", "sslkf:phi=95"),
        ("phi0", "sslkf:phi=0"),
        ("slow-pole", "sslkf:p0=1e-9"),
        ("negative-w", "sslkf:w=-1000"),
        ("negpole", "sslkf:p0=-1000"),
        ("unknown-filter", "kalman"),
    ] {
        config_fails(
            tag,
            Some(&format!("{AXIS}filter = \"{spec}\"\n")),
            &["{file}", "axis `spindle`", "filter"],
        );
    }
    config_fails(
        "default-filter",
        Some(&format!("filter = \"kalman\"\n{AXIS}")),
        &["{file}", "filter", "kalman"],
    );
}

#[test]
fn serve_config_omega_max_overflow_fails() {
    config_fails(
        "omega-max",
        Some(&format!("{AXIS}omega_max_rpm = 1e9\nfilter = \"sslkf\"\n")),
        &["{file}", "axis `spindle`", "omega_max_rpm"],
    );
}

#[test]
fn serve_config_missing_file_fails() {
    config_fails("missing", None, &["{file}", "cannot read"]);
}

#[test]
fn serve_config_no_axes_fails() {
    config_fails(
        "no-axes",
        Some("period_us = 150.0\n"),
        &["{file}", "[[axis]]"],
    );
}

// ---- 7. soak ----

fn vm_rss_kib(pid: u32) -> u64 {
    read(Path::new(&format!("/proc/{pid}/status")))
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS")
}

#[test]
fn serve_soak_accounts_every_frame_works() {
    const WARMUP: u64 = 100_000;
    const TOTAL: u64 = 1_000_000;
    let instance = unique_instance("rel-soak");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let hist = scratch.path("hist");
    let log = scratch.path("serve.log");
    let mut server = serve(
        &instance,
        None,
        &log,
        &["--axes", "8", "--hist-dir", hist.to_str().unwrap()],
    );
    let mut stats = StatsStream::new(&instance).unwrap();
    let mut sut = EstimateStream::new(&instance).unwrap();
    sut.wait_for_server(PATIENCE).unwrap();
    let run = |first: u64, frames: u64| {
        let (f, n) = (first.to_string(), frames.to_string());
        let mut src = source(
            &instance,
            &[
                &AT_REST[..],
                &["--no-pacing", "--first-sequence", &f, "--frames", &n],
            ]
            .concat(),
        );
        let status = src.wait_timeout(PATIENCE * 4).expect("source finishes");
        assert!(status.success());
    };
    // Frames 1, WARMUP and TOTAL come from an anchor publisher that stays alive.
    let mut anchors = SampleSource::new(&instance, 8).unwrap();
    anchor(&mut anchors, &mut sut, 1);
    run(2, WARMUP - 2);
    anchor(&mut anchors, &mut sut, WARMUP);
    let accounted = |s: &LoopStats, n: u64| s.frames + s.lost >= n;
    wait_stats(&mut stats, "the warm-up is accounted", |s| {
        accounted(s, WARMUP)
    });
    let rss0 = vm_rss_kib(server.id());
    let start = Instant::now();
    run(WARMUP + 1, TOTAL - WARMUP - 1);
    let secs = start.elapsed().as_secs_f64();
    anchor(&mut anchors, &mut sut, TOTAL);
    let s = wait_stats(&mut stats, "every frame is accounted", |s| {
        accounted(s, TOTAL)
    });
    let rss1 = vm_rss_kib(server.id());
    assert!(alive(&mut server), "server died: {}", read(&log));
    let sum = stop_and_summary(&mut server, &hist);
    eprintln!(
        "soak: {TOTAL} frames sent ({:.0} frames/s unpaced), {} received, {} lost, {} published; VmRSS {rss0} → {rss1} KiB",
        (TOTAL - WARMUP) as f64 / secs,
        u(&sum, "frames"),
        u(&sum, "lost"),
        u(&sum, "published"),
    );
    assert_eq!(s.frames + s.lost, TOTAL, "{s:?}");
    assert_eq!(u(&sum, "frames") + u(&sum, "lost"), TOTAL, "{sum}");
    // Unpaced, the server loses most frames (4-deep buffer): gaps over
    // MAX_GAP_FRAMES re-initialise and count as restarts; nothing else may happen.
    eprintln!("soak: {} restarts from over-long gaps", u(&sum, "restarts"));
    for key in ["duplicates", "rejected", "count_jumps", "invalid_inputs"] {
        assert_eq!(u(&sum, key), 0, "{key}: {sum}");
    }
    assert_eq!(u(&sum, "rt_allocations"), 0, "{sum}");
    assert!(rss1 < rss0 + 1024, "VmRSS grew {rss0} → {rss1} KiB");
}

// ---- 8. access ----

/// Deletes the user on drop.
struct TempUser(String);

impl Drop for TempUser {
    fn drop(&mut self) {
        let _ = Command::new("userdel").arg(&self.0).output();
    }
}

#[test]
fn client_of_other_user_is_refused_works() {
    let cargo = read(&root().join("Cargo.toml"));
    assert!(
        !cargo.contains("dev_permissions"),
        "iceoryx2's dev_permissions feature makes services world-accessible"
    );
    if !is_root() {
        skip("not root (cannot create a throwaway user)");
        return;
    }
    let user = format!("ee-test-{}", std::process::id());
    let Ok(out) = Command::new("useradd")
        .args([
            "--system",
            "--no-create-home",
            "--shell",
            "/usr/sbin/nologin",
            &user,
        ])
        .output()
    else {
        skip("useradd not found");
        return;
    };
    assert!(
        out.status.success(),
        "useradd: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _user = TempUser(user.clone());

    let instance = unique_instance("rel-access");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    // A copy of the binary the other user can surely execute.
    let exe = scratch.path("encoder-estimator");
    std::fs::copy(bin(), &exe).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&*scratch, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
    let as_user = |args: &[&str]| {
        output_locked(
            Command::new("runuser")
                .args(["-u", &user, "--"])
                .arg(&exe)
                .args(args)
                .env("TMPDIR", "/tmp"),
        )
    };
    let version = as_user(&["--version"]);
    assert!(
        version.status.success(),
        "the user cannot run the binary: {version:?}"
    );

    let log = scratch.path("serve.log");
    let mut server = serve(&instance, None, &log, &["--duration", "60"]);
    let probe = EstimateStream::new(&instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    let mut src = source(&instance, &["--axes", "8"]);
    std::thread::sleep(Duration::from_millis(200));

    for args in [
        vec![
            "monitor",
            "--instance",
            &instance,
            "--count",
            "1",
            "--timeout",
            "3",
        ],
        vec![
            "source",
            "--instance",
            &instance,
            "--axes",
            "8",
            "--frames",
            "100",
        ],
    ] {
        let out = as_user(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        eprintln!(
            "as {user}: {} → {:?}: {}",
            args[0],
            out.status,
            stderr.trim()
        );
        assert!(
            !out.status.success(),
            "{} as another user was NOT refused: {stderr}",
            args[0]
        );
        assert!(stderr.contains("encoder-estimator: error:"), "{stderr}");
        // iceoryx2 0.10 reports the owner-only /tmp/iceoryx2 as `InternalError`;
        // the client library turns it into a permission message.
        assert!(
            stderr.contains("permission denied") && stderr.contains("same user"),
            "the refusal does not say what failed: {stderr}"
        );
    }
    // A second server as the other user: root's lock file (0644) is locked
    // read-only, so it is refused as a second server of the instance.
    let out = as_user(&["serve", "--instance", &instance, "--duration", "5"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("as {user}: serve → {:?}: {}", out.status, stderr.trim());
    assert!(!out.status.success(), "serve as another user ran: {stderr}");
    assert!(
        stderr.contains("already running") && stderr.contains(&instance),
        "{stderr}"
    );
    // A lock file it cannot even open: the refusal says whose it probably is
    // (before, a bare "Permission denied").
    let unreadable = unique_instance("rel-access-lock");
    let lock = encoder_estimator::rt::lock::instance_lock_path(&unreadable);
    std::fs::write(&lock, b"").unwrap();
    std::fs::set_permissions(&lock, std::fs::Permissions::from_mode(0o600)).unwrap();
    let out = as_user(&["serve", "--instance", &unreadable, "--duration", "5"]);
    let _ = std::fs::remove_file(&lock);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("as {user}: serve → {:?}: {}", out.status, stderr.trim());
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("another user's server probably holds instance")
            && stderr.contains("Permission denied"),
        "{stderr}"
    );
    assert!(services_named(&unreadable).is_empty());
    assert!(alive(&mut server), "server died: {}", read(&log));
    assert!(alive(&mut src), "source died");
}
