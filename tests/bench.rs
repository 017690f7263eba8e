//! `bench` end to end: a short run's JSON is consistent and leaves no
//! process behind; a SIGKILLed server child makes the bench fail clearly.
//! Never asserts a time or a latency.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use crate::util::{ChildGuard, InstanceCleanup, PATIENCE, bin, unique_instance};

/// A whole `bench` run takes minutes: ten times the suite's patience.
const BENCH_PATIENCE: Duration = Duration::from_secs(PATIENCE.as_secs() * 10);

/// Whether `pid` is still a live `encoder-estimator` process (zombies and reused PIDs do not count).
fn alive(pid: u64) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the parenthesised command name.
    let state = stat
        .rsplit(')')
        .next()
        .and_then(|r| r.split_whitespace().next());
    let ours = std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|c| String::from_utf8_lossy(&c).contains("encoder-estimator"))
        .unwrap_or(false);
    state != Some("Z") && ours
}

fn check_percentiles(p: &serde_json::Value, what: &str) {
    let keys = ["p50", "p90", "p99", "p999", "p9999", "max"];
    let v: Vec<u64> = keys
        .iter()
        .map(|k| {
            p[k].as_u64()
                .unwrap_or_else(|| panic!("{what}.{k} missing: {p}"))
        })
        .collect();
    assert!(v[0] > 0, "{what} not measured: {p}");
    assert!(v.windows(2).all(|w| w[0] <= w[1]), "{what} decreasing: {p}");
}

#[test]
fn bench_short_run_json_is_consistent_works() {
    let prefix = unique_instance("bench");
    let _cleanup = InstanceCleanup::new(&prefix);
    let mut sut = ChildGuard::spawn(
        Command::new(bin())
            .args(["bench", "--frames", "3000", "--json", "--instance-prefix"])
            .arg(&prefix)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    let child = sut.0.take().unwrap();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bench failed: {stderr}");
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let modes = json["modes"].as_array().unwrap();
    let names: Vec<&str> = modes.iter().map(|m| m["wait"].as_str().unwrap()).collect();
    assert_eq!(names, ["spin", "hybrid", "event"]);
    for m in modes {
        let frames = m["frames"].as_u64().unwrap();
        assert_eq!(frames, 3000);
        assert_eq!(m["budget_ns"].as_u64(), Some(150_000), "{m}");
        let (received, lost) = (m["received"].as_u64().unwrap(), m["lost"].as_u64().unwrap());
        assert_eq!(received + lost, frames, "{m}");
        assert!(received > 0, "{m}");
        let (fr, fl) = (
            m["floor_received"].as_u64().unwrap(),
            m["floor_lost"].as_u64().unwrap(),
        );
        assert_eq!(fr + fl, frames, "{m}");
        assert!(fr > 0, "{m}");
        check_percentiles(&m["e2e_ns"], "e2e_ns");
        check_percentiles(&m["floor_ns"], "floor_ns");
        assert!(m["misses"].as_u64().unwrap() <= received, "{m}");
        assert!(m["server_cpu_percent"].as_f64().is_some(), "{m}");
    }
    let verdict = json["verdict"].as_str().unwrap();
    assert!(verdict.starts_with("deadline "), "{verdict}");
    let pids: Vec<u64> = json["pids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_u64().unwrap())
        .collect();
    // serve, subscriber, source, forwarder, subscriber, source per mode.
    assert_eq!(pids.len(), 18, "{pids:?}");
    for pid in pids {
        assert!(!alive(pid), "child {pid} outlived the bench");
    }
}

#[test]
fn bench_with_a_killed_server_child_fails() {
    let prefix = unique_instance("bench-kill");
    let _cleanup = InstanceCleanup::new(&prefix);
    let mut sut = ChildGuard::spawn(
        Command::new(bin())
            .args([
                "bench",
                "--wait",
                "event",
                "--frames",
                "200000",
                "--instance-prefix",
            ])
            .arg(&prefix)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    let stderr = sut.0.as_mut().unwrap().stderr.take().unwrap();
    let (tx, rx) = mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let pid_of = |line: &str| -> Option<u64> { line.rsplit(' ').next()?.parse().ok() };
    let mut lines = Vec::new();
    let mut server_pid = None;
    let mut pids = Vec::new();
    // Kill the server once the source runs (mid-measurement).
    while let Ok(line) = rx.recv_timeout(BENCH_PATIENCE) {
        if line.starts_with("bench: started ") {
            pids.extend(pid_of(&line));
        }
        if line.starts_with("bench: started serve (event) pid ") {
            server_pid = pid_of(&line);
        }
        let source_started = line.starts_with("bench: started source");
        lines.push(line);
        if source_started {
            break;
        }
    }
    let server_pid = server_pid.unwrap_or_else(|| panic!("no server pid in {lines:?}"));
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: SIGKILL to the bench's server child, a PID the bench just reported.
    assert_eq!(
        unsafe { libc::kill(server_pid as libc::pid_t, libc::SIGKILL) },
        0
    );
    let status = sut
        .wait_timeout(BENCH_PATIENCE)
        .expect("bench did not exit");
    reader.join().unwrap();
    lines.extend(rx.try_iter());
    let text = lines.join("\n");
    assert!(!status.success(), "bench succeeded: {text}");
    assert!(
        text.contains(&format!(
            "serve (event) (pid {server_pid}) died: killed by signal 9"
        )),
        "{text}"
    );
    for pid in pids {
        assert!(!alive(pid), "child {pid} outlived the bench: {text}");
    }
}
