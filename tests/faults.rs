//! Faults of the machine rather than of the clients, with real processes:
//! the server SIGKILLed mid-run (the evidence it leaves), outputs that cannot
//! be written, a `/dev/shm` too small, the server SIGSTOPped, CPU hogs on
//! both cores. Every process is the real binary on its own instance, killed
//! by PID ([`ChildGuard`]); shared memory is cleaned by [`InstanceCleanup`].
//! No test asserts a maximum time: [`PATIENCE`] only stops a hung test.
//! See docs/failure-behaviour.md. Issue 17.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use encoder_estimator::ipc::client::{EstimateStream, StatsStream};
use hdrhistogram::Histogram;
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};

use crate::util::{
    self as util, ChildGuard, InstanceCleanup, PATIENCE, Scratch, Stderr, bin, output_locked,
    root_or_skip, services_named, signal, source, summary, u, unique_instance, wait_proc_state,
};

/// The source's default period, s, and so frames per second.
const PERIOD_S: f64 = 150e-6;
const FRAMES_PER_S: f64 = 1.0 / PERIOD_S;

/// `serve` on `instance` with `args`, stderr to `log`.
fn serve(instance: &str, args: &[&str], log: &Path) -> ChildGuard {
    util::serve(instance, args, Stderr::File(log))
}

/// Counts of the `e2e` histograms of an interval log, decoded with the
/// hdrhistogram crate's own reader and deserializer.
fn e2e_interval_counts(log: &[u8]) -> Vec<u64> {
    let mut counts = Vec::new();
    for entry in IntervalLogIterator::new(log) {
        match entry.expect("a well-formed interval log line") {
            LogEntry::Interval(ih) if ih.tag().map(|t| t.as_str()) == Some("e2e") => {
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(ih.encoded_histogram())
                    .unwrap();
                let h: Histogram<u64> = Deserializer::new().deserialize(&mut &bytes[..]).unwrap();
                counts.push(h.len());
            }
            _ => {}
        }
    }
    counts
}

/// `Total count` of an `.hgrm` file's footer.
fn hgrm_total(path: &Path) -> u64 {
    let text = std::fs::read_to_string(path).unwrap();
    let line = text
        .lines()
        .find(|l| l.contains("Total count"))
        .unwrap_or_else(|| panic!("no footer in {}", path.display()));
    line.rsplit('=')
        .next()
        .unwrap()
        .trim()
        .trim_end_matches(']')
        .trim()
        .parse()
        .unwrap()
}

/// The Done-when test of issue 17: a server SIGKILLed after a few seconds of
/// a real run leaves an interval log whose total is the frames of the full
/// intervals before the kill, and a `summary.json` saying `complete: false`.
#[test]
fn serve_sigkill_leaves_the_evidence_of_every_full_interval_works() {
    let _turn = crate::util::rt_lock();
    let instance = unique_instance("fault-kill");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let hist = scratch.path("hist");
    let mut server = serve(
        &instance,
        &[
            "--priority",
            "0",
            "--wait",
            "event",
            "--hist-dir",
            hist.to_str().unwrap(),
        ],
        &scratch.path("serve.log"),
    );
    let probe = EstimateStream::new(&instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    let mut stats = StatsStream::new(&instance).unwrap();
    let t_source = Instant::now();
    let mut src = source(&instance, &["--frames", "10000000"]);
    // Watch the stats service for 4.5 s: the last interval the server announced before dying.
    let mut last_announced = 0;
    while t_source.elapsed() < Duration::from_millis(4500) {
        if let Some(s) = stats.next_timeout(Duration::from_millis(50)).unwrap() {
            last_announced = s.frames;
        }
    }
    let t_kill = t_source.elapsed();
    server.kill();
    src.kill();
    drop(probe);
    // The killed server could not remove its lock file (the kernel released the lock).
    let _ = std::fs::remove_file(lock_file(&instance));

    let log = std::fs::read(hist.join("latency.hlog")).expect("latency.hlog left behind");
    let text = String::from_utf8_lossy(&log);
    // The header lines the standard tools expect, before any interval.
    assert!(
        text.starts_with("#[Logged with encoder-estimator"),
        "{text}"
    );
    assert!(text.contains("#[Histogram log format version 1.3]\n"));
    assert!(text.contains(
        "\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"\n"
    ));
    let counts = e2e_interval_counts(&log);
    let total: u64 = counts.iter().sum();
    let sent = t_kill.as_secs_f64() * FRAMES_PER_S;
    let one_interval = FRAMES_PER_S;
    let s = summary(&hist);
    eprintln!(
        "killed after {:.2} s of source: {} intervals in the log, e2e total {total}, per interval {counts:?}; ≈{sent:.0} frames sent; last announced on the stats service {last_announced}; summary.json frames {} lost {} complete {}",
        t_kill.as_secs_f64(),
        counts.len(),
        u(&s, "frames"),
        u(&s, "lost"),
        s["complete"]
    );
    // The server ran ≥ 4.5 s: at least 4 intervals ended; one may not have been written yet.
    assert!(counts.len() >= 3, "{counts:?}");
    // Everything the server announced before the kill is in the file.
    assert!(total >= last_announced, "{total} < {last_announced}");
    // summary.json parses, says the run did not complete, and describes the
    // same intervals (or one fewer, had the kill fallen between the two writes).
    assert_eq!(s["complete"], serde_json::Value::Bool(false), "{s}");
    let frames = u(&s, "frames");
    let last = *counts.last().unwrap();
    let lagging = frames + last == total && frames != total;
    assert!(
        frames == total || lagging,
        "summary frames {frames} vs log {total} (last interval {last})"
    );
    // The frames of the full intervals before the kill, ± one interval (the
    // part after the last full interval is less than one interval). Counted
    // by sequence (processed + lost), so a starved server does not fool it.
    let accounted = (frames + u(&s, "lost")) as f64;
    assert!(
        total as f64 <= sent + 0.05 * one_interval,
        "{total} > {sent}"
    );
    assert!(
        accounted <= sent + 0.05 * one_interval,
        "{accounted} > {sent}"
    );
    let short = if lagging { 3.0 } else { 2.0 } * one_interval;
    assert!(
        accounted >= sent - short,
        "{accounted}: more than one interval short of {sent}"
    );
    assert_eq!(u(&s, "report_errors"), 0);
    // The .hgrm files are whole and agree with one of the two.
    let hgrm = hgrm_total(&hist.join("e2e.hgrm"));
    assert!((frames..=total).contains(&hgrm), "e2e.hgrm {hgrm}");
    for name in ["compute.hgrm", "wakeup.hgrm"] {
        assert!((frames..=total).contains(&hgrm_total(&hist.join(name))));
    }
    let leftovers: Vec<_> = std::fs::read_dir(&hist)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(
        leftovers.len() <= 1,
        "at most the temp file being written at the kill: {leftovers:?}"
    );
}

/// Waits (up to [`PATIENCE`]) until `f` holds; whether it did.
fn within_patience(mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + PATIENCE;
    while Instant::now() < deadline {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

/// `hist/latency.hlog`'s e2e interval counts, empty while it does not exist.
fn hlog_counts(hist: &Path) -> Vec<u64> {
    std::fs::read(hist.join("latency.hlog"))
        .map_or_else(|_| Vec::new(), |l| e2e_interval_counts(&l))
}

/// The review's finding: a server SIGKILLed with `--hist-dir D` left its
/// evidence (`complete: false`), and the next `serve` on D — systemd's
/// restart a second later — truncated it. Now the restarted server moves the
/// killed run's files into `D/previous/<its start>/`, byte for byte, and
/// starts fresh.
#[test]
fn serve_restarted_on_the_hist_dir_of_a_killed_run_keeps_that_run_works() {
    let _turn = crate::util::rt_lock();
    let instance = unique_instance("fault-keep");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let hist = scratch.path("hist");
    let d = hist.to_str().unwrap();
    let mut killed = serve(
        &instance,
        &["--priority", "0", "--wait", "event", "--hist-dir", d],
        &scratch.path("killed.log"),
    );
    let probe = EstimateStream::new(&instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    let mut src = source(&instance, &["--frames", "10000000"]);
    // Some full intervals with frames in them, as the review's run had.
    assert!(
        within_patience(|| hlog_counts(&hist).iter().filter(|&&c| c > 0).count() >= 2),
        "no two intervals with frames: {:?}",
        hlog_counts(&hist)
    );
    killed.kill();
    src.kill();
    drop(probe);
    let old_log = std::fs::read(hist.join("latency.hlog")).unwrap();
    let old_summary = std::fs::read(hist.join("summary.json")).unwrap();
    let old = summary(&hist);
    assert_eq!(old["complete"], serde_json::Value::Bool(false), "{old}");
    assert!(u(&old, "frames") > 0, "{old}");
    // Where it must go: the run's start, from the log's own header.
    let start: f64 = String::from_utf8_lossy(&old_log)
        .lines()
        .find_map(|l| l.strip_prefix("#[StartTime: "))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("a StartTime in the log");
    let name = encoder_estimator::rt::hist_dir::utc_name(start as u64);
    let kept = hist.join("previous").join(&name);

    let log = scratch.path("restarted.log");
    let mut restarted = serve(
        &instance,
        &["--priority", "0", "--wait", "event", "--hist-dir", d],
        &log,
    );
    let probe = EstimateStream::new(&instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    drop(probe);
    // The killed run's files, unchanged, under previous/<start>/.
    assert_eq!(
        std::fs::read(kept.join("latency.hlog")).unwrap(),
        old_log,
        "latency.hlog kept as it was"
    );
    assert_eq!(
        std::fs::read(kept.join("summary.json")).unwrap(),
        old_summary
    );
    let s = summary(&kept);
    assert_eq!(u(&s, "frames"), u(&old, "frames"));
    assert_eq!(s["complete"], serde_json::Value::Bool(false));
    for name in ["e2e.hgrm", "compute.hgrm", "wakeup.hgrm"] {
        assert!(kept.join(name).is_file(), "{name} not kept");
    }
    // The new run's files are its own: a fresh log (no interval with a
    // frame: no source runs) and summary.json, once the loop has started.
    assert!(
        within_patience(|| hist.join("summary.json").exists()),
        "no new summary.json"
    );
    let new_log = std::fs::read(hist.join("latency.hlog")).unwrap();
    assert_ne!(new_log, old_log);
    assert!(hlog_counts(&hist).iter().all(|&c| c == 0));
    let fresh = summary(&hist);
    assert_eq!(
        (u(&fresh, "frames"), &fresh["complete"]),
        (0, &serde_json::Value::Bool(false)),
        "{fresh}"
    );
    signal(restarted.id(), libc::SIGTERM);
    let status = restarted.wait_timeout(PATIENCE).expect("exits on SIGTERM");
    assert!(status.success(), "{status:?}");
    assert_eq!(summary(&hist)["complete"], serde_json::Value::Bool(true));
    // One line says where the previous run went.
    let stderr = std::fs::read_to_string(&log).unwrap();
    let note: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("previous run"))
        .collect();
    assert_eq!(note.len(), 1, "{stderr}");
    assert!(note[0].contains(&kept.display().to_string()), "{stderr}");
    eprintln!("{}", note[0]);
}

/// Two live servers (two instances) given one `--hist-dir` overwrote each
/// other's files; the second is now refused before it writes anything.
#[test]
fn serve_second_server_on_a_live_hist_dir_is_refused_works() {
    let _turn = crate::util::rt_lock();
    let instance = unique_instance("fault-histlock");
    let other = unique_instance("fault-histlock-b");
    let _cleanup = InstanceCleanup::new(&instance);
    let _cleanup_other = InstanceCleanup::new(&other);
    let scratch = Scratch::new(&instance);
    let hist = scratch.path("hist");
    let d = hist.to_str().unwrap();
    let mut first = serve(
        &instance,
        &["--priority", "0", "--wait", "event", "--hist-dir", d],
        &scratch.path("first.log"),
    );
    let probe = EstimateStream::new(&instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    drop(probe);
    assert!(
        within_patience(|| hist.join("summary.json").exists()),
        "the first server wrote no summary.json"
    );
    let header = |log: &[u8]| {
        String::from_utf8_lossy(log)
            .lines()
            .find(|l| l.starts_with("#[StartTime: "))
            .map(str::to_owned)
    };
    let before = std::fs::read(hist.join("latency.hlog")).unwrap();

    let (status, stderr) = serve_to_exit(&other, &["--hist-dir", d, "--duration", "2"]);
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
    assert!(
        stderr.contains(&format!(
            "--hist-dir {d} is in use by another running server"
        )),
        "{stderr}"
    );
    // Refused before anything of its own existed.
    assert!(!stderr.contains("instance `"), "{stderr}");
    assert!(services_named(&other).is_empty());
    assert!(!lock_file(&other).exists());
    // The first server's files are where they were, and still its own:
    // the same log, only appended to; nothing was moved aside.
    assert!(!hist.join("previous").exists());
    let after = std::fs::read(hist.join("latency.hlog")).unwrap();
    assert!(after.starts_with(&before), "latency.hlog rewritten");
    assert_eq!(header(&after), header(&before));
    signal(first.id(), libc::SIGTERM);
    let status = first.wait_timeout(PATIENCE).expect("exits on SIGTERM");
    assert!(status.success(), "{status:?}");
    let s = summary(&hist);
    assert_eq!(s["complete"], serde_json::Value::Bool(true), "{s}");
}

/// Runs `serve` with `args` to exit by itself; its status and stderr.
fn serve_to_exit(instance: &str, args: &[&str]) -> (std::process::ExitStatus, String) {
    let out = output_locked(
        Command::new(bin())
            .args(["serve", "--instance", instance])
            .args(args)
            .stdin(Stdio::null()),
    );
    (
        out.status,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn lock_file(instance: &str) -> PathBuf {
    encoder_estimator::rt::lock::instance_lock_path(instance)
}

#[test]
fn serve_hist_dir_unwritable_is_refused_at_start_works() {
    let instance = unique_instance("fault-histdir");
    let _cleanup = InstanceCleanup::new(&instance);
    // /proc refuses new directories; a regular file cannot hold one either.
    let scratch = Scratch::new(&instance);
    let file = scratch.path("a-file");
    std::fs::write(&file, b"x").unwrap();
    let under_file = file.join("hist");
    for dir in [Path::new("/proc/nope"), under_file.as_path()] {
        let d = dir.to_str().unwrap();
        let (status, stderr) = serve_to_exit(&instance, &["--hist-dir", d, "--duration", "2"]);
        assert_eq!(status.code(), Some(1), "{stderr}");
        assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
        assert!(stderr.contains(&format!("--hist-dir {d}")), "{stderr}");
        // Refused before anything existed: no banner, no service, no lock file.
        assert!(!stderr.contains("instance `"), "{stderr}");
        assert!(services_named(&instance).is_empty());
        assert!(!lock_file(&instance).exists());
    }
    std::fs::remove_file(&file).unwrap();
}

/// Total of `MiB` figure after `needs about` in the shm refusal.
fn needed_mib(stderr: &str) -> f64 {
    let rest = stderr
        .split("needs about ")
        .nth(1)
        .unwrap_or_else(|| panic!("no size needed in: {stderr}"));
    let (num, unit) = rest.split_once(' ').unwrap();
    assert!(unit.starts_with("MiB"), "{stderr}");
    num.parse().unwrap()
}

#[test]
fn serve_shm_too_small_is_refused_at_start_works() {
    if !root_or_skip("mounting a small tmpfs on /dev/shm in a private mount namespace") {
        return;
    }
    let instance = unique_instance("fault-shm");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let hist = scratch.path("hist");
    // `unshare -m` gives the shell a private mount namespace (util-linux
    // makes mounts in it private): the 300 KiB tmpfs hides /dev/shm for the
    // server only. $0 is the binary; the rest are its arguments.
    let out = output_locked(
        Command::new("unshare")
            .args([
                "-m",
                "sh",
                "-c",
                "mount -t tmpfs -o size=300k tmpfs /dev/shm || exit 99; exec \"$0\" \"$@\"",
            ])
            .arg(bin())
            .args(["serve", "--instance", &instance, "--axes", "4096"])
            .args(["--hist-dir", hist.to_str().unwrap(), "--duration", "2"])
            .stdin(Stdio::null()),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_ne!(
        out.status.code(),
        Some(99),
        "cannot mount a tmpfs in a private namespace: {stderr}"
    );
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
    assert!(
        stderr.contains("/dev/shm has") && stderr.contains("4096 axes"),
        "{stderr}"
    );
    // Independently: the estimates publisher alone holds 98 samples
    // (16 subscribers × (4 buffered + 2 borrowed) + 2 loans) of 4096 × 24 B.
    let estimates_mib = (98 * 4096 * 24) as f64 / f64::from(1 << 20);
    let need = needed_mib(&stderr);
    assert!(need >= estimates_mib, "{need} MiB < {estimates_mib} MiB");
    // Nothing left behind: no service, no lock file, no hist dir.
    assert!(services_named(&instance).is_empty());
    assert!(!lock_file(&instance).exists());
    assert!(!hist.exists(), "hist dir created although refused");
    eprintln!("refusal: {}", stderr.trim());
}

/// The server runs SCHED_OTHER and is stopped by the test once the source
/// has sent everything (not by `--frames`): on a loaded machine a
/// SCHED_OTHER server can first read after the source has sent more than its
/// 4-deep buffer holds, and those first frames are lost without a gap to
/// count them (`first_sequence` > 1). `--frames` counts processed + lost, so
/// it would wait for them forever; the accounting below includes them. The
/// source stays 2 s after its last frame, so the server reads the last one
/// before the publisher (and its unread samples) goes.
#[test]
fn serve_sigstopped_500ms_catches_up_and_counts_works() {
    let _turn = crate::util::rt_lock();
    let frames = 20_000u64;
    let instance = unique_instance("fault-stop");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let hist = scratch.path("hist");
    let n = frames.to_string();
    let mut server = serve(
        &instance,
        &[
            "--priority",
            "0",
            "--wait",
            "event",
            "--hist-dir",
            hist.to_str().unwrap(),
        ],
        &scratch.path("serve.log"),
    );
    let probe = EstimateStream::new(&instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    drop(probe);
    let mut src = source(&instance, &["--frames", &n, "--linger-ms", "2000"]);
    std::thread::sleep(Duration::from_secs(1));
    signal(server.id(), libc::SIGSTOP);
    assert!(wait_proc_state(server.id(), 'T', PATIENCE), "not stopped");
    let stopped = Instant::now();
    std::thread::sleep(Duration::from_millis(500));
    signal(server.id(), libc::SIGCONT);
    let stop_s = stopped.elapsed().as_secs_f64();
    assert!(src.wait_timeout(PATIENCE).is_some_and(|s| s.success()));
    signal(server.id(), libc::SIGTERM);
    let status = server
        .wait_timeout(PATIENCE)
        .expect("the server exits on SIGTERM");
    assert!(status.success(), "{status:?}");
    let s = summary(&hist);
    let (got, lost, misses) = (u(&s, "frames"), u(&s, "lost"), u(&s, "misses"));
    let unseen = u(&s, "first_sequence") - 1;
    eprintln!(
        "SIGSTOP {stop_s:.3} s: frames {got} + lost {lost} + {unseen} before the first read = {} of {frames} sent; restarts {}, misses {misses}, e2e max {} µs, p99 {} µs",
        got + lost + unseen,
        u(&s, "restarts"),
        s["e2e_ns"]["max"].as_u64().unwrap() / 1000,
        s["e2e_ns"]["p99"].as_u64().unwrap() / 1000
    );
    assert_eq!(s["complete"], serde_json::Value::Bool(true));
    // Every frame sent is processed or accounted as lost.
    assert_eq!(util::accounted(&s, 1), frames, "{s}");
    // What was sent while stopped beyond the 4-deep buffer is lost, and
    // counted (half of it at least: a source descheduled meanwhile sends late).
    let sent_while_stopped = 0.5 * FRAMES_PER_S;
    assert!(
        lost as f64 >= 0.5 * sent_while_stopped,
        "lost {lost} of ≈{sent_while_stopped:.0} sent while stopped"
    );
    // The frames still buffered when it resumed were over the budget: misses, not hidden.
    assert!(misses >= 1, "{s}");
    assert!(s["e2e_ns"]["max"].as_u64().unwrap() > u(&s, "budget_ns"));
    // The interval log holds the same frames.
    let counts = e2e_interval_counts(&std::fs::read(hist.join("latency.hlog")).unwrap());
    assert_eq!(counts.iter().sum::<u64>(), got);
}

/// A process spinning at SCHED_OTHER pinned to `cpu` (a shell loop: no child of its own).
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

/// `serve --wait hybrid` (SCHED_FIFO 80 by default) + a paced source of `frames`; the summary.
fn hybrid_run(instance: &str, frames: u64, hogs: bool) -> serde_json::Value {
    let scratch = Scratch::new(instance);
    let hist = scratch.path("hist");
    let n = frames.to_string();
    let mut server = serve(
        instance,
        &[
            "--wait",
            "hybrid",
            "--frames",
            &n,
            "--hist-dir",
            hist.to_str().unwrap(),
        ],
        &scratch.path("serve.log"),
    );
    let probe = EstimateStream::new(instance).unwrap();
    probe.wait_for_server(PATIENCE).unwrap();
    drop(probe);
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let _hogs: Vec<ChildGuard> = if hogs {
        (0..cpus.min(2)).map(|c| hog(cpus - 1 - c)).collect()
    } else {
        Vec::new()
    };
    let mut src = source(instance, &["--frames", &n]);
    assert!(src.wait_timeout(PATIENCE * 2).is_some_and(|s| s.success()));
    let status = server
        .wait_timeout(PATIENCE)
        .expect("server stops at --frames");
    assert!(status.success(), "{status:?}");
    summary(&hist)
}

/// Ignored in the parallel run: hogs on every core starve the tests running
/// beside it (seen: a SIGKILL test's server got 999 of 30 000 frames, a
/// Python client's speed test failed). CI runs it alone:
/// `cargo test --release --test integration -- --ignored --exact faults::serve_hybrid_fifo_with_cpu_hogs_on_both_cores_works`.
#[test]
#[ignore = "CPU hogs on every core: run alone (--ignored --exact), see the doc comment"]
fn serve_hybrid_fifo_with_cpu_hogs_on_both_cores_works() {
    let _turn = crate::util::rt_lock();
    if !root_or_skip("SCHED_FIFO for the hybrid loop") {
        return;
    }
    let frames = 20_000u64;
    let quiet_instance = unique_instance("fault-hog-quiet");
    let _c1 = InstanceCleanup::new(&quiet_instance);
    let quiet = hybrid_run(&quiet_instance, frames, false);
    let hog_instance = unique_instance("fault-hog");
    let _c2 = InstanceCleanup::new(&hog_instance);
    let hogged = hybrid_run(&hog_instance, frames, true);
    for (name, s) in [("quiet", &quiet), ("hogs on both cores", &hogged)] {
        eprintln!(
            "hybrid {}, {name}: frames {} lost {} misses {} ({:.2} %, {} arrived late); e2e p50/p99/p99.9/max {}/{}/{}/{} µs, compute p99 {:.1} µs, wakeup p99 {} µs",
            s["policy"],
            u(s, "frames"),
            u(s, "lost"),
            u(s, "misses"),
            100.0 * u(s, "misses") as f64 / u(s, "frames").max(1) as f64,
            u(s, "late_arrivals"),
            s["e2e_ns"]["p50"].as_u64().unwrap() / 1000,
            s["e2e_ns"]["p99"].as_u64().unwrap() / 1000,
            s["e2e_ns"]["p999"].as_u64().unwrap() / 1000,
            s["e2e_ns"]["max"].as_u64().unwrap() / 1000,
            s["compute_ns"]["p99"].as_u64().unwrap() as f64 / 1000.0,
            s["wakeup_ns"]["p99"].as_u64().unwrap() / 1000,
        );
    }
    for s in [&quiet, &hogged] {
        assert!(
            s["policy"].as_str().unwrap().contains("FIFO"),
            "{}",
            s["policy"]
        );
        assert_eq!(util::accounted(s, 1), frames, "{s}");
        assert_eq!(s["complete"], serde_json::Value::Bool(true));
    }
    // Loose: under the hogs the FIFO loop still meets most deadlines it
    // could meet. `sample_time_ns` is the instant the counts describe, so a
    // frame the paced source (SCHED_OTHER, beside a hog) sent late arrives
    // already over the budget: those are the source's (`late_arrivals`, a
    // subset of `misses`), not the loop's.
    let (misses, late) = (u(&hogged, "misses"), u(&hogged, "late_arrivals"));
    assert!(late <= misses, "{late} late arrivals of {misses} misses");
    assert!(
        2 * (misses - late) < u(&hogged, "frames"),
        "misses {misses} ({late} arrived late) of {} frames",
        u(&hogged, "frames")
    );
}

#[test]
fn serve_disk_full_during_the_run_is_counted_and_recovered_works() {
    let _turn = crate::util::rt_lock();
    if !root_or_skip("mounting a small tmpfs for --hist-dir in a private mount namespace") {
        return;
    }
    let instance = unique_instance("fault-full");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let hist = scratch.path("hist");
    let out = scratch.path("out");
    std::fs::create_dir_all(&hist).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    // In a private mount namespace: a 256 KiB tmpfs as --hist-dir, filled
    // from 2 s to 4 s of a 6 s run, then freed; the files are copied out at the end.
    let script = r#"
        mount -t tmpfs -o size=256k tmpfs "$1" || exit 99
        "$0" serve --instance "$3" --priority 0 --wait event --hist-dir "$1" --duration 6 2>"$2/serve.log" &
        pid=$!
        sleep 2
        dd if=/dev/zero of="$1/fill" bs=4k 2>/dev/null
        sleep 2
        rm "$1/fill"
        wait $pid
        rc=$?
        cp "$1"/* "$2"/
        exit $rc
    "#;
    let mut run = ChildGuard::spawn(
        Command::new("unshare")
            .args(["-m", "sh", "-c", script])
            .arg(bin())
            .args([&hist, &out])
            .arg(&instance)
            .stdout(Stdio::null()),
    )
    .expect("unshare (util-linux) runs");
    let mut src = source(&instance, &["--frames", "60000"]);
    let status = run.wait_timeout(PATIENCE).expect("serve --duration 6 ends");
    src.kill();
    let log = std::fs::read_to_string(out.join("serve.log")).unwrap_or_default();
    assert_ne!(status.code(), Some(99), "cannot mount a tmpfs: {log}");
    assert!(status.success(), "{status:?}: {log}");
    let s = summary(&out);
    let warnings: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("failed write(s) so far"))
        .collect();
    eprintln!(
        "disk full 2 s of 6: report_errors {}, {} warning lines, frames {}; first warning: {:?}",
        u(&s, "report_errors"),
        warnings.len(),
        u(&s, "frames"),
        warnings.first()
    );
    assert_eq!(s["complete"], serde_json::Value::Bool(true));
    assert!(u(&s, "report_errors") >= 1, "{s}");
    assert!(
        !warnings.is_empty() && warnings[0].contains("No space left"),
        "{log}"
    );
    // At most one line a second (a 2 s outage, intervals once a second).
    assert!(warnings.len() <= 4, "{warnings:?}");
    // The intervals that could not be written while the disk was full were
    // kept and written once it had room: the log holds every frame.
    let counts = e2e_interval_counts(&std::fs::read(out.join("latency.hlog")).unwrap());
    assert_eq!(counts.iter().sum::<u64>(), u(&s, "frames"), "{counts:?}");
    assert!(counts.len() >= 5, "{counts:?}");
}

const SIGBUS_CHILD_ENV: &str = "EE_FAULTS_SIGBUS_CHILD";

/// Helper process: installs the server's SIGBUS message, then touches a
/// shared mapping whose file was truncated under it — a real bus error, the
/// one a full tmpfs gives.
#[test]
#[ignore = "helper process for sigbus_is_explained_before_the_process_dies_works"]
fn sigbus_child() {
    let Some(path) = std::env::var_os(SIGBUS_CHILD_ENV) else {
        return;
    };
    encoder_estimator::rt::preflight::install_sigbus_message();
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(true)
        .open(&path)
        .unwrap();
    file.set_len(8192).unwrap();
    use std::os::fd::AsRawFd;
    // SAFETY: no core file (the crash is the point); mmap of a file this
    // process owns; the read after the truncation is meant to fault.
    unsafe {
        let no_core = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        libc::setrlimit(libc::RLIMIT_CORE, &no_core);
        let p = libc::mmap(
            core::ptr::null_mut(),
            8192,
            libc::PROT_READ,
            libc::MAP_SHARED,
            file.as_raw_fd(),
            0,
        );
        assert_ne!(p, libc::MAP_FAILED);
        file.set_len(0).unwrap();
        let _ = core::ptr::read_volatile(p.cast::<u8>().add(4096));
    }
    unreachable!("no SIGBUS");
}

#[test]
fn sigbus_is_explained_before_the_process_dies_works() {
    let path = std::env::temp_dir().join(format!("ee-faults-sigbus-{}", std::process::id()));
    let out = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "faults::sigbus_child",
            "--ignored",
            "--test-threads=1",
            "--nocapture",
        ])
        .env(SIGBUS_CHILD_ENV, &path)
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&path);
    let stderr = String::from_utf8_lossy(&out.stderr);
    use std::os::unix::process::ExitStatusExt;
    // It still dies of the signal (exit status as before), after saying why.
    assert_eq!(out.status.signal(), Some(libc::SIGBUS), "{stderr}");
    assert!(
        stderr.contains(
            "fatal: bus error (SIGBUS) touching shared memory: most likely /dev/shm is full"
        ),
        "{stderr}"
    );
}
