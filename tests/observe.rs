//! Issue 15, "see it and replay it": `check --json`, the systemd unit, the
//! `serve --metrics-addr` endpoint read by the official Python parser,
//! record/replay in iceoryx2's record format, and the bit-exact replay of
//! live estimates.

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use crate::util::{ChildGuard, PATIENCE, bin, root, skip, unique_instance};

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(unique_instance(tag));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs to completion with a watchdog, keeping stdout and stderr.
fn run_with_output(mut guard: ChildGuard) -> Output {
    let mut child = guard.0.take().unwrap();
    let pid = child.id();
    let deadline = Instant::now() + PATIENCE;
    loop {
        if let Ok(Some(_)) = child.try_wait() {
            return child.wait_with_output().unwrap();
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "pid {pid} hung; stderr: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn run_bin(args: &[&str]) -> Output {
    let guard = ChildGuard::spawn(
        Command::new(bin())
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    run_with_output(guard)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn check_json_reports_every_item_with_a_value_works() {
    let out = run_bin(&["check", "--json", "--duration", "0.5"]);
    assert!(out.status.success(), "stderr: {}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let items = v["items"].as_array().expect("items");
    let names: Vec<&str> = items.iter().map(|i| i["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "sched_fifo",
            "mlockall",
            "rt_throttling",
            "isolated_cpus",
            "cpu_governor",
            "c_states",
            "preempt_rt",
            "dev_shm",
            "iceoryx2_root",
            "timer_wakeup",
        ]
    );
    for i in items {
        let value = i["value"].as_str().unwrap_or("");
        assert!(!value.trim().is_empty(), "item without a value: {i}");
        let status = i["status"].as_str().unwrap();
        assert!(["ok", "warn", "fail"].contains(&status), "{i}");
        if status != "ok" {
            assert!(
                i["advice"].as_str().is_some_and(|a| !a.is_empty()),
                "a ✗/⚠ item says what to change: {i}"
            );
        }
    }
    // The measurement really ran: wake-ups at start + k·150 µs up to 0.5 s
    // (cyclictest's schedule: a late one does not shift the next), so
    // ⌊0.5 s / 150 µs⌋ = 3333 of them, however late.
    let timer = &items[9]["data"];
    assert_eq!(timer["wakeups"].as_u64(), Some(3333), "{timer}");
    assert!(timer["p50_ns"].as_u64().unwrap() >= 1);
    assert!(timer["max_ns"].as_u64().unwrap() >= timer["p99_ns"].as_u64().unwrap());
    // /dev/shm figures are the kernel's: free ≤ total.
    let shm = &items[7]["data"];
    assert!(shm["free_bytes"].as_u64().unwrap() <= shm["total_bytes"].as_u64().unwrap());
    // The same sched_rt_runtime_us the kernel shows.
    let runtime: i64 = std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us")
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert_eq!(
        items[2]["data"]["sched_rt_runtime_us"].as_i64(),
        Some(runtime)
    );
}

#[test]
fn check_does_not_change_the_scheduling_of_the_process_works() {
    // The text form; then the process that ran it is gone, so look at what
    // check could have changed that outlives it: nothing in /proc/sys.
    let before = std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us").unwrap();
    let out = run_bin(&["check", "--duration", "0.2"]);
    assert!(out.status.success(), "stderr: {}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        text.lines()
            .filter(|l| l.starts_with('✓') || l.starts_with('⚠') || l.starts_with('✗'))
            .count(),
        10,
        "{text}"
    );
    let after = std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us").unwrap();
    assert_eq!(before, after);
}

#[test]
fn deploy_unit_passes_systemd_analyze_verify_works() {
    if Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_err()
    {
        skip("systemd-analyze not found (Debian package `systemd`)");
        return;
    }
    let unit = std::fs::read_to_string(root().join("deploy/encoder-estimator@.service")).unwrap();
    for needed in [
        "CPUAffinity=",
        "LimitRTPRIO=",
        "LimitMEMLOCK=",
        "Restart=on-failure",
        "KillSignal=SIGTERM",
        "--instance %i",
    ] {
        assert!(unit.contains(needed), "the unit sets {needed}");
    }
    // verify insists that ExecStart exists: point it at the binary under test.
    assert!(unit.contains("/usr/local/bin/encoder-estimator "));
    let unit = unit.replace(
        "/usr/local/bin/encoder-estimator ",
        &format!("{} ", bin().display()),
    );
    let dir = temp_dir("unit");
    std::fs::write(dir.join("encoder-estimator@.service"), unit).unwrap();
    std::os::unix::fs::symlink(
        "encoder-estimator@.service",
        dir.join("encoder-estimator@axes1.service"),
    )
    .unwrap();
    let out = Command::new("systemd-analyze")
        .args(["verify", "./encoder-estimator@axes1.service"])
        .current_dir(&dir)
        .output()
        .unwrap();
    let err = stderr(&out);
    // verify exits 0 even when it ignores a directive it cannot parse: read its words too.
    let ours: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("encoder-estimator@"))
        .collect();
    assert!(out.status.success(), "systemd-analyze verify: {err}");
    assert!(
        ours.is_empty(),
        "systemd-analyze verify complains: {ours:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
