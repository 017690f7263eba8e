//! `serve`, `source` and `monitor` as real processes: estimates track the
//! simulated speed, the exported histograms parse and account for every
//! frame, the loop does not allocate, signals end the server cleanly, and a
//! second server on the same instance is refused.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::ipc::abi::{AxisEstimate, axis_status, frame_flags};
use encoder_estimator::ipc::client::EstimateStream;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};

use crate::util::{
    ChildGuard, InstanceCleanup, PATIENCE, Scratch, bin, run_with_output, summary, unique_instance,
};

fn spawn(args: &[&str]) -> ChildGuard {
    ChildGuard::spawn(
        Command::new(bin())
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
    .unwrap()
}

/// [`run_with_output`], and the process must have succeeded (its stderr if not).
fn run_ok(guard: ChildGuard) -> Output {
    let out = run_with_output(guard);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn wait_for_server(instance: &str) -> EstimateStream {
    let stream = EstimateStream::new(instance).unwrap();
    stream.wait_for_server(PATIENCE).unwrap();
    stream
}

/// The total count and last percentile row of a `.hgrm` file.
fn hgrm_total(path: &Path) -> u64 {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.starts_with("       Value     Percentile TotalCount 1/(1-Percentile)"));
    let last = text
        .lines()
        .rfind(|l| !l.starts_with('#') && !l.trim().is_empty())
        .unwrap();
    let cols: Vec<&str> = last.split_whitespace().collect();
    assert_eq!(cols[1].parse::<f64>().unwrap(), 1.0, "last row {last}");
    cols[2].parse().unwrap()
}

/// Sum of the `e2e` interval histograms of an interval log.
fn hlog_e2e_total(path: &Path) -> u64 {
    use base64::Engine;
    let bytes = std::fs::read(path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    assert!(text.contains("#[Histogram log format version 1.3]"));
    assert!(text.contains(
        "\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\""
    ));
    let mut total = 0;
    let mut tags = std::collections::BTreeSet::new();
    for entry in IntervalLogIterator::new(&bytes) {
        if let LogEntry::Interval(ih) = entry.unwrap() {
            let tag = ih.tag().map(|t| t.as_str().to_owned()).unwrap_or_default();
            let raw = base64::engine::general_purpose::STANDARD
                .decode(ih.encoded_histogram())
                .unwrap();
            let h: Histogram<u64> = Deserializer::new().deserialize(&mut &raw[..]).unwrap();
            if tag == "e2e" {
                total += h.len();
            }
            tags.insert(tag);
        }
    }
    assert_eq!(
        tags.into_iter().collect::<Vec<_>>(),
        ["compute", "e2e", "wakeup"]
    );
    total
}

#[test]
fn serve_with_source_tracks_speed_and_accounts_every_frame_works() {
    let instance = unique_instance("serve-e2e");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("serve-e2e-hist");
    let frames = 4000u64;
    let server = spawn(&[
        "serve",
        "--instance",
        &instance,
        "--axes",
        "8",
        "--wait",
        "event",
        "--frames",
        &frames.to_string(),
        "--duration",
        "25",
        "--hist-dir",
        dir.to_str().unwrap(),
    ]);
    let mut stream = wait_for_server(&instance).expect_axes(8);
    let source = spawn(&[
        "source",
        "--instance",
        &instance,
        "--axes",
        "8",
        "--frames",
        &frames.to_string(),
        "--profile",
        "constant",
        "--speed-rpm",
        "300",
    ]);
    // Read estimates while the run goes on; keep the last one of each axis.
    let mut last: Vec<AxisEstimate> = Vec::new();
    let mut headers = 0u64;
    let deadline = Instant::now() + PATIENCE;
    while Instant::now() < deadline {
        match stream.next_timeout(Duration::from_millis(500)).unwrap() {
            Some(f) => {
                headers += 1;
                if f.header().flags & frame_flags::STALE == 0 {
                    f.copy_into(&mut last);
                }
            }
            None => break,
        }
    }
    run_ok(source);
    let out = run_ok(server);
    assert!(headers > 0);

    // Axis i runs at (1 + i/8) × 300 r/min (the source's documented profile).
    assert_eq!(last.len(), 8);
    for (i, e) in last.iter().enumerate() {
        let omega = 300.0 * std::f64::consts::TAU / 60.0 * (1.0 + i as f64 / 8.0);
        // Bound: 0.5 rad/s, ~1 % of the slowest axis; the SSLKF's steady error
        // at constant speed is a fraction of Sω = 0.02 rad/s.
        assert!(
            (f64::from(e.velocity) - omega).abs() < 0.5,
            "axis {i}: {} vs {omega}",
            e.velocity
        );
        assert_eq!(e.status & (axis_status::STALE | axis_status::SATURATED), 0);
    }

    // Every frame the source sent is either processed or accounted as lost.
    let s = summary(&dir);
    let processed = s["frames"].as_u64().unwrap();
    assert_eq!(crate::util::accounted(&s, 1), frames, "{s}");
    assert_eq!(s["rejected"].as_u64(), Some(0));
    assert_eq!(s["axes"].as_u64(), Some(8));
    assert_eq!(s["budget_ns"].as_u64(), Some(150_000));
    // The loop's own code does not allocate after start-up, and iceoryx2's
    // blocks come from the RT thread's pool, not the heap.
    assert_eq!(s["rt_allocations"].as_u64(), Some(0), "{s}");
    assert_eq!(s["ipc_allocations"].as_u64(), Some(0), "{s}");
    for key in ["e2e_ns", "compute_ns", "wakeup_ns"] {
        let p = &s[key];
        let v: Vec<u64> = ["p50", "p90", "p99", "p999", "p9999", "max"]
            .iter()
            .map(|k| p[k].as_u64().unwrap())
            .collect();
        assert!(v.windows(2).all(|w| w[0] <= w[1]), "{key}: {v:?}");
        assert!(v[0] > 0, "{key}: {v:?}");
    }
    // The exported histograms hold exactly the processed frames.
    for name in ["e2e", "compute", "wakeup"] {
        assert_eq!(
            hgrm_total(&dir.join(format!("{name}.hgrm"))),
            processed,
            "{name}.hgrm"
        );
    }
    assert_eq!(hlog_e2e_total(&dir.join("latency.hlog")), processed);
    // A cyclictest-like summary on stdout.
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("# e2e") && text.contains("# misses:"),
        "{text}"
    );
}

fn signal_ends_server_cleanly(signal: i32, tag: &str) {
    let instance = unique_instance(tag);
    let cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new(tag);
    let server = spawn(&[
        "serve",
        "--instance",
        &instance,
        "--axes",
        "4",
        "--wait",
        "hybrid",
        "--hist-dir",
        dir.to_str().unwrap(),
    ]);
    let stream = wait_for_server(&instance);
    let source = spawn(&[
        "source",
        "--instance",
        &instance,
        "--axes",
        "4",
        "--frames",
        "2000",
    ]);
    run_ok(source);
    drop(stream);
    let pid = server.id();
    let t0 = Instant::now();
    assert_eq!(unsafe_kill(pid, signal), 0);
    let out = run_with_output(server);
    let took = t0.elapsed();
    eprintln!("{tag}: server exited {:?} after the signal", took);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "e2e.hgrm",
        "compute.hgrm",
        "wakeup.hgrm",
        "latency.hlog",
        "summary.json",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    assert!(summary(&dir)["frames"].as_u64().unwrap() > 0);
    // Nothing of this instance remains registered in iceoryx2, nor in /dev/shm.
    assert_eq!(cleanup.service_hashes(), Vec::<String>::new());
    assert_eq!(
        cleanup.run(),
        Vec::<PathBuf>::new(),
        "files were left behind"
    );
}

fn unsafe_kill(pid: u32, signal: i32) -> i32 {
    // SAFETY: kill(2) has no memory-safety preconditions; `pid` is our child.
    unsafe { libc::kill(pid as libc::pid_t, signal) }
}

#[test]
fn serve_sigterm_exits_cleanly_works() {
    signal_ends_server_cleanly(libc::SIGTERM, "serve-sigterm");
}

#[test]
fn serve_sigint_exits_cleanly_works() {
    signal_ends_server_cleanly(libc::SIGINT, "serve-sigint");
}

/// Two `serve` on one instance, each with `TMPDIR` set to its own directory
/// when `own_tmpdirs`: the second is refused, whatever its `TMPDIR`.
fn second_server_on_same_instance_is_refused(tag: &str, own_tmpdirs: bool) {
    let instance = unique_instance(tag);
    let _cleanup = InstanceCleanup::new(&instance);
    let tmpdirs = [Scratch::new("tmpdir-a"), Scratch::new("tmpdir-b")];
    // Both with the same --hist-dir, as the unit's command line run again by
    // hand: the refusal is the instance's, not "--hist-dir … is in use".
    let hist = Scratch::new("twice-hist");
    let serve = |tmpdir: &Scratch| {
        let mut cmd = Command::new(bin());
        cmd.args(["serve", "--instance", &instance, "--axes", "2"])
            .args(["--wait", "event", "--duration", "20", "--hist-dir"])
            .arg(hist.as_os_str())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if own_tmpdirs {
            cmd.env("TMPDIR", tmpdir.as_os_str());
        }
        ChildGuard::spawn(&mut cmd).unwrap()
    };
    let _first = serve(&tmpdirs[0]);
    let _stream = wait_for_server(&instance);
    // The lock lies at its fixed place, not under either $TMPDIR.
    let lock = encoder_estimator::rt::lock::instance_lock_path(&instance);
    assert!(lock.exists(), "{} missing", lock.display());
    let out = run_with_output(serve(&tmpdirs[1]));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("already running") && err.contains(&instance),
        "{err}"
    );
    // The command, not the library, names the flag that picks another instance.
    assert!(err.contains("use --instance NAME"), "{err}");
    for dir in &tmpdirs {
        assert!(
            !dir.path("encoder-estimator").exists(),
            "a lock directory under $TMPDIR {}",
            dir.display()
        );
    }
}

#[test]
fn serve_second_server_on_same_instance_fails() {
    second_server_on_same_instance_is_refused("serve-twice", false);
}

/// The lock once lived under `$TMPDIR`, iceoryx2's services do not: two
/// servers with different `TMPDIR` both started and answered every client twice.
#[test]
fn serve_second_server_on_same_instance_with_another_tmpdir_fails() {
    second_server_on_same_instance_is_refused("serve-twice-tmpdir", true);
}

#[test]
fn serve_bad_flags_fail_before_creating_services() {
    let cases: [(&[&str], &str); 7] = [
        (&["--axes", "0"], "--axes"),
        (&["--period-us", "0"], "--period-us"),
        (&["--cpu", "4096"], "--cpu"),
        (&["--filter", "kalman"], "unknown filter"),
        (&["--filter", "sslkf:phi=95"], "phi"),
        (&["--priority", "120"], "--priority"),
        (&["--budget-us=-1"], "--budget-us"),
    ];
    for (args, needle) in cases {
        let instance = unique_instance("serve-badflag");
        let cleanup = InstanceCleanup::new(&instance);
        let mut all = vec!["serve", "--instance", instance.as_str(), "--duration", "5"];
        all.extend_from_slice(args);
        let out = Command::new(bin()).args(&all).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} was accepted");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert_eq!(
            err.trim().lines().count(),
            1,
            "{args:?}: not one line: {err}"
        );
        assert_eq!(
            cleanup.service_hashes(),
            Vec::<String>::new(),
            "{args:?} created services"
        );
    }
}

#[test]
fn monitor_prints_lines_of_a_running_server_works() {
    let instance = unique_instance("monitor");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = spawn(&[
        "serve",
        "--instance",
        &instance,
        "--axes",
        "2",
        "--wait",
        "event",
        "--duration",
        "20",
    ]);
    let _stream = wait_for_server(&instance);
    let _source = spawn(&[
        "source",
        "--instance",
        &instance,
        "--axes",
        "2",
        "--frames",
        "100000",
    ]);
    let out = run_ok(spawn(&[
        "monitor",
        "--instance",
        &instance,
        "--count",
        "2",
        "--json",
    ]));
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(lines[1]["axes"].as_u64(), Some(2));
    assert!(lines[1]["frames"].as_u64().unwrap() >= lines[0]["frames"].as_u64().unwrap());
}

#[test]
fn monitor_without_server_fails() {
    let instance = unique_instance("monitor-none");
    let _cleanup = InstanceCleanup::new(&instance);
    let out = run_with_output(spawn(&[
        "monitor",
        "--instance",
        &instance,
        "--timeout",
        "0.5",
    ]));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no server") && err.contains(&instance),
        "{err}"
    );
}

/// In every wait mode, with a source connecting during the run, the RT
/// thread never calls the heap allocator, iceoryx2 included: iceoryx2's one
/// block per loaned estimate (and per WaitSet wake-up in `event`) comes from
/// the pre-faulted pool, and the connection's blocks too.
#[test]
fn serve_rt_thread_never_calls_the_heap_in_any_wait_mode_works() {
    let frames = 1500u64;
    for wait in ["spin", "hybrid", "event"] {
        let instance = unique_instance(&format!("serve-heap-{wait}"));
        let _cleanup = InstanceCleanup::new(&instance);
        let dir = Scratch::new("serve-heap");
        let server = spawn(&[
            "serve",
            "--instance",
            &instance,
            "--axes",
            "4",
            "--period-us",
            "1000",
            "--wait",
            wait,
            "--frames",
            &frames.to_string(),
            "--duration",
            "25",
            "--hist-dir",
            dir.to_str().unwrap(),
        ]);
        drop(wait_for_server(&instance));
        let source = spawn(&[
            "source",
            "--instance",
            &instance,
            "--axes",
            "4",
            "--period-us",
            "1000",
            "--frames",
            &frames.to_string(),
        ]);
        run_ok(source);
        let out = run_ok(server);
        let s = summary(&dir);
        let processed = s["frames"].as_u64().unwrap();
        assert!(processed > 0, "{wait}: {s}");
        assert_eq!(s["rt_allocations"].as_u64(), Some(0), "{wait}: {s}");
        assert_eq!(s["ipc_allocations"].as_u64(), Some(0), "{wait}: {s}");
        // One pool block at least per published estimate: the pool is what
        // served iceoryx2 (a counter that stayed 0 would prove nothing).
        let pooled = s["ipc_pool_allocations"].as_u64().unwrap();
        assert!(
            pooled >= processed,
            "{wait}: {pooled} pool blocks for {processed} frames: {s}"
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            stdout.contains(&format!(
                "0 ours, 0 in iceoryx2 ({pooled} of its blocks from the RT pool)"
            )),
            "{wait}: {stdout}"
        );
    }
}

#[test]
fn serve_says_once_when_a_source_does_not_match_it_works() {
    // A source at 150 µs into a 1 ms server (every frame TIME_MISMATCH, the
    // speed 6.7× off), and one of 8 axes into a 3-axis server (every frame
    // rejected): before, only the counters said so.
    for (server_args, source_args, want, count) in [
        (
            ["--axes", "3", "--period-us", "1000"],
            ["--axes", "3", "--period-us", "150"],
            "sample times disagree with their sequence",
            "time_mismatch",
        ),
        (
            ["--axes", "3", "--period-us", "150"],
            ["--axes", "8", "--period-us", "150"],
            "frames rejected (counted in rejected)",
            "rejected",
        ),
    ] {
        let instance = unique_instance("serve-mismatch");
        let _cleanup = InstanceCleanup::new(&instance);
        let dir = Scratch::new("serve-mismatch");
        let mut args = vec!["serve", "--instance", &instance, "--wait", "event"];
        args.extend(server_args);
        args.extend(["--duration", "3", "--hist-dir", dir.to_str().unwrap()]);
        let server = spawn(&args);
        wait_for_server(&instance);
        let mut args = vec!["source", "--instance", &instance, "--frames", "1500"];
        args.extend(source_args);
        run_ok(spawn(&args));
        let out = run_ok(server);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.matches(want).count(), 1, "{count}: {err}");
        assert!(summary(&dir)[count].as_u64().unwrap() > 0, "{count}");
    }
}
