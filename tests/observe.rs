//! Issue 15, "see it and replay it": `check --json`, the systemd unit, the
//! `serve --metrics-addr` endpoint read by the official Python parser,
//! record/replay in iceoryx2's record format, and the bit-exact replay of
//! live estimates.

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::ipc::client::EstimateStream;

use crate::util::{
    ChildGuard, InstanceCleanup, PATIENCE, Scratch, bin, free_port, http_get, root,
    run_with_output, skip, unique_instance,
};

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
    let dir = Scratch::new("unit");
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
}

/// Parses OpenMetrics text with the official Python client's parsers: the
/// strict OpenMetrics one and the classic Prometheus text one. Returns
/// `{sample name + labels: value}` from the OpenMetrics parser, and the
/// number of families the classic parser saw.
const PARSE_PY: &str = r#"
import json, sys
from prometheus_client.openmetrics.parser import text_string_to_metric_families as om
from prometheus_client.parser import text_string_to_metric_families as prom
text = sys.stdin.read()
out = {"samples": {}, "types": {}}
for fam in om(text):
    out["types"][fam.name] = fam.type
    for s in fam.samples:
        key = s.name + "".join("|%s=%s" % kv for kv in sorted(s.labels.items()))
        out["samples"][key] = s.value
out["classic_families"] = len(list(prom(text)))
print(json.dumps(out))
"#;

fn parse_metrics(text: &str) -> Option<serde_json::Value> {
    use std::io::Write;
    let mut child = Command::new("python3")
        .args(["-c", PARSE_PY])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .ok()?;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "the Python parser refused the text: {}\n{text}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

fn python_with_prometheus_client() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import prometheus_client"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        skip("python3 with `prometheus_client` (pip install -r examples/python/requirements.txt)");
    }
    ok
}

fn sample(parsed: &serde_json::Value, name: &str, instance: &str, le: Option<&str>) -> f64 {
    let mut key = format!("{name}|ee_instance={instance}");
    if let Some(le) = le {
        key = format!("{name}|ee_instance={instance}|le={le}");
    }
    parsed["samples"][&key]
        .as_f64()
        .unwrap_or_else(|| panic!("no sample {key} in {}", parsed["samples"]))
}

fn terminate(guard: &ChildGuard) {
    // SAFETY: kill(2) on the PID of a child this test spawned and still holds.
    unsafe { libc::kill(guard.id() as i32, libc::SIGTERM) };
}

#[test]
fn serve_metrics_endpoint_counts_equal_the_summary_works() {
    if !python_with_prometheus_client() {
        return;
    }
    let instance = unique_instance("metrics");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("metrics");
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let frames = "8000";
    let mut serve = ChildGuard::spawn(
        Command::new(bin())
            .args(["serve", "--instance", &instance, "--frames", frames])
            .args(["--metrics-addr", &addr, "--metrics-linger", "60"])
            .arg("--hist-dir")
            .arg(&dir)
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    let stream = EstimateStream::new(&instance).unwrap();
    stream.wait_for_server(PATIENCE).unwrap();
    // The source runs until it is dropped: `serve --frames` counts from the
    // server's first read, and on a loaded machine the first frames can
    // overflow its 4-frame buffer (600 µs) before that read; a source that
    // stopped at the same count then left the server short of it for ever
    // ("never finished"; reproduced beside two CPU hogs: 1 run in 12 began
    // at sequence 3 and counted 7 998 of 8 000).
    let _source = ChildGuard::spawn(
        Command::new(bin())
            .args(["source", "--instance", &instance])
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();

    // A live scrape, mid-run.
    let (status, live) = http_get(port, "/metrics").expect("the endpoint answers");
    assert!(status.contains("200"), "{status}");
    let parsed = parse_metrics(&live).unwrap();
    assert_eq!(parsed["types"]["encoder_estimator_frames"], "counter");
    assert_eq!(
        parsed["types"]["encoder_estimator_e2e_seconds"],
        "histogram"
    );
    assert_eq!(parsed["types"]["encoder_estimator_axes"], "gauge");
    assert!(parsed["classic_families"].as_u64().unwrap() >= 16);
    assert_eq!(
        sample(&parsed, "encoder_estimator_budget_seconds", &instance, None),
        150e-6
    );
    let (status, _) = http_get(port, "/other").unwrap();
    assert!(status.contains("404"), "{status}");

    // The run's last interval reached the endpoint: `finished` 1.
    let deadline = Instant::now() + PATIENCE;
    let last = loop {
        let (_, text) = http_get(port, "/metrics").expect("the endpoint lingers");
        if text.contains(&format!(
            "encoder_estimator_finished{{ee_instance=\"{instance}\"}} 1"
        )) {
            break text;
        }
        assert!(Instant::now() < deadline, "never finished:\n{text}");
        std::thread::sleep(Duration::from_millis(100));
    };
    terminate(&serve);
    let status = serve
        .wait_timeout(PATIENCE)
        .expect("serve exits on SIGTERM");
    assert!(status.success(), "{status:?}");

    let parsed = parse_metrics(&last).unwrap();
    let summary = crate::util::summary(&dir);
    let get = |n: &str| sample(&parsed, n, &instance, None);
    let want = |k: &str| summary[k].as_f64().unwrap();
    eprintln!(
        "metrics: frames {} misses {} published {}; summary.json: frames {} misses {} published {}",
        get("encoder_estimator_frames_total"),
        get("encoder_estimator_misses_total"),
        get("encoder_estimator_published_total"),
        want("frames"),
        want("misses"),
        want("published")
    );
    assert_eq!(get("encoder_estimator_frames_total"), want("frames"));
    assert_eq!(get("encoder_estimator_misses_total"), want("misses"));
    assert_eq!(get("encoder_estimator_published_total"), want("published"));
    assert_eq!(get("encoder_estimator_lost_total"), want("lost"));
    assert_eq!(
        get("encoder_estimator_stale_events_total"),
        want("stale_events")
    );
    assert_eq!(get("encoder_estimator_axes"), 8.0);
    assert!(get("encoder_estimator_frames_total") > 0.0);
    // Every processed frame is one e2e observation, and +Inf holds them all.
    let count = get("encoder_estimator_e2e_seconds_count");
    assert_eq!(count, want("frames"));
    assert_eq!(
        sample(
            &parsed,
            "encoder_estimator_e2e_seconds_bucket",
            &instance,
            Some("+Inf")
        ),
        count
    );
    // The budget is a bucket edge; what lies above it is the misses, up to
    // hdrhistogram's resolution at the edge (values within 0.1 %).
    let on_time = sample(
        &parsed,
        "encoder_estimator_e2e_seconds_bucket",
        &instance,
        Some("0.00015"),
    );
    assert!(on_time <= count);
    assert!(
        ((count - on_time) - want("misses")).abs() <= 0.001 * count + 2.0,
        "over the budget {} vs misses {}",
        count - on_time,
        want("misses")
    );
    // docs/grafana-dashboard.json queries only series the endpoint exports.
    let dashboard = std::fs::read_to_string(root().join("docs/grafana-dashboard.json")).unwrap();
    let _: serde_json::Value = serde_json::from_str(&dashboard).expect("the dashboard is JSON");
    let exported: Vec<String> = parsed["samples"]
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.split('|').next().unwrap().to_owned())
        .collect();
    let mut used = 0;
    for (i, _) in dashboard.match_indices("encoder_estimator_") {
        let name: String = dashboard[i..]
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        assert!(
            exported.contains(&name),
            "the dashboard uses {name}, not exported"
        );
        used += 1;
    }
    assert!(used >= 10, "{used} series in the dashboard");
}

#[test]
fn serve_refuses_a_bad_metrics_address_fails() {
    let instance = unique_instance("badaddr");
    let _cleanup = InstanceCleanup::new(&instance);
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let busy = taken.local_addr().unwrap().to_string();
    for addr in ["not-an-address", busy.as_str()] {
        let out = run_bin(&[
            "serve",
            "--instance",
            &instance,
            "--duration",
            "5",
            "--metrics-addr",
            addr,
        ]);
        assert_eq!(out.status.code(), Some(1), "{addr}: {}", stderr(&out));
        let err = stderr(&out);
        assert_eq!(err.lines().count(), 1, "one line: {err}");
        assert!(err.contains("--metrics-addr"), "{err}");
        // Refused before any service of the instance existed.
        assert!(
            _cleanup.service_hashes().is_empty(),
            "{addr}: a service was created"
        );
    }
}

/// SIGTERMs `guard` and waits for a clean exit; returns its stdout.
fn stop_and_collect(guard: ChildGuard) -> String {
    let out = stop_and_collect_output(guard);
    assert!(out.status.success(), "{}", stderr(&out));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// SIGTERM to the child, and its output once it has exited (whatever its status).
fn stop_and_collect_output(mut guard: ChildGuard) -> Output {
    terminate(&guard);
    let mut child = guard.0.take().unwrap();
    let deadline = Instant::now() + PATIENCE;
    while child.try_wait().unwrap().is_none() {
        assert!(
            Instant::now() < deadline,
            "pid {} ignored SIGTERM",
            child.id()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.wait_with_output().unwrap()
}

fn spawn_piped(args: &[&str]) -> ChildGuard {
    ChildGuard::spawn(
        Command::new(bin())
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
    .unwrap()
}

/// `record --instance instance --out out --priority 70 --json`, returned once
/// it is subscribed to both services (it creates its files after that,
/// `estimates.iox2` last).
fn start_recorder(instance: &str, out: &std::path::Path) -> ChildGuard {
    let recorder = spawn_piped(&[
        "record",
        "--instance",
        instance,
        "--out",
        out.to_str().unwrap(),
        "--priority",
        "70",
        "--json",
    ]);
    wait_for_file(&out.join("estimates.iox2"));
    recorder
}

/// Waits until `path` exists (the recorder creates its files once subscribed).
fn wait_for_file(path: &std::path::Path) {
    let deadline = Instant::now() + PATIENCE;
    while !path.exists() {
        assert!(
            Instant::now() < deadline,
            "{} never appeared",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // Both subscribers exist before the files are created; give iceoryx2 a moment.
    std::thread::sleep(Duration::from_millis(200));
}

/// `record --frames N` of a source that sends fewer: it gives up `--timeout`
/// after the last frame (exit 1, saying how many it has), and the files keep
/// them; before, it waited for the missing frames until a signal.
#[test]
fn record_gives_up_on_a_source_that_stops_short_of_its_frames_works() {
    let instance = unique_instance("recshort");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("recshort");
    let rec = dir.join("rec");
    let recorder = spawn_piped(&[
        "record",
        "--instance",
        &instance,
        "--out",
        rec.to_str().unwrap(),
        "--priority",
        "70",
        "--frames",
        "500",
        "--timeout",
        "1",
        "--json",
    ]);
    wait_for_file(&rec.join("estimates.iox2"));
    let source = run_bin(&[
        "source",
        "--instance",
        &instance,
        "--axes",
        "2",
        "--frames",
        "50",
        "--period-us",
        PERIOD_US,
    ]);
    assert!(
        source.status.success(),
        "{}",
        String::from_utf8_lossy(&source.stderr)
    );
    // Hangs (and fails after PATIENCE) if record waits for the 450 others.
    let out = run_with_output(recorder);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    let n = summary["samples"].as_u64().unwrap();
    assert!((1..=50).contains(&n), "{summary}");
    assert!(
        err.contains(&format!("only {n} of the 500 sample frames asked for"))
            && err.contains("for 1 s"),
        "{err}"
    );
    let kept = encoder_estimator::record::Recording::open(&rec.join("samples.iox2")).unwrap();
    assert_eq!(kept.sample_frames().unwrap().len() as u64, n);
}

/// A 2 ms period: four frames of subscriber buffer are 8 ms, so a loaded
/// machine does not make the recorder (SCHED_FIFO) or the server lose frames.
const PERIOD_US: &str = "2000";
const FRAMES: &str = "1000";

/// A live run of `serve --filter SPEC` with `record` and `source`: the record
/// directory, the summary and the recorder's JSON.
/// The run's scratch directory (its `rec/` holds the recording), the
/// server's summary and `record --json`.
fn live_recording(spec: &str, tag: &str) -> (Scratch, serde_json::Value, serde_json::Value) {
    let instance = unique_instance(tag);
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new(tag);
    let hist = dir.join("hist");
    let rec = dir.join("rec");
    let serve = ChildGuard::spawn(
        Command::new(bin())
            .args(["serve", "--instance", &instance, "--filter", spec])
            .args(["--period-us", PERIOD_US, "--frames", FRAMES])
            .arg("--hist-dir")
            .arg(&hist)
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    let stream = EstimateStream::new(&instance).unwrap();
    stream.wait_for_server(PATIENCE).unwrap();
    let recorder = start_recorder(&instance, &rec);
    // The source runs until it is dropped: the server's `--frames` counts from
    // its first read, so a source stopping at the same count would leave it
    // waiting for ever if its first frames overflowed before that read.
    let source = spawn_piped(&[
        "source",
        "--instance",
        &instance,
        "--period-us",
        PERIOD_US,
        "--priority",
        "60",
    ]);
    let out = run_with_output(serve);
    assert!(out.status.success(), "serve: {}", stderr(&out));
    drop(source);
    // A recorder that lost frames by sequence ends with exit 1 and still
    // prints its JSON; whether that matters is the caller's to judge.
    let out = stop_and_collect_output(recorder);
    let rec_json: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("record --json ({e}): {}", stderr(&out)));
    let gaps =
        rec_json["sample_gaps"].as_u64().unwrap() + rec_json["estimate_gaps"].as_u64().unwrap();
    assert_eq!(
        out.status.success(),
        gaps == 0,
        "record exits 0 exactly when it missed no frame: {rec_json} {}",
        stderr(&out)
    );
    let summary = crate::util::summary(&hist);
    (dir, summary, rec_json)
}

/// `(sequence, axis)` → the CSV's position, velocity, acceleration, status for `spec`.
fn replayed_estimates(
    csv: &str,
    spec: &str,
) -> std::collections::HashMap<(u64, usize), (u64, u32, u32, u32)> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
    };
    let (seq, axis) = (col("sequence"), col("axis"));
    let p = col(&format!("{spec}.position"));
    let v = col(&format!("{spec}.velocity"));
    let a = col(&format!("{spec}.acceleration"));
    let s = col(&format!("{spec}.status"));
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                (f[seq].parse().unwrap(), f[axis].parse().unwrap()),
                (
                    f[p].parse::<f64>().unwrap().to_bits(),
                    f[v].parse::<f32>().unwrap().to_bits(),
                    f[a].parse::<f32>().unwrap().to_bits(),
                    f[s].parse().unwrap(),
                ),
            )
        })
        .collect()
}

/// A copy of a `HUMANREADABLE` samples recording with only the records whose
/// sequence (the first 8 bytes of the user header, little-endian) is in `keep`.
fn keep_only(path: &std::path::Path, keep: &std::collections::HashSet<u64>) -> PathBuf {
    let text = std::fs::read_to_string(path).unwrap();
    let marker = "### Recorded Data Start ###\n";
    let at = text.find(marker).expect("a HUMANREADABLE file") + marker.len();
    let mut out = text[..at].to_owned();
    for record in text[at..].split("\n\n").filter(|r| !r.trim().is_empty()) {
        let user = record
            .lines()
            .find_map(|l| l.strip_prefix("usr head: "))
            .expect("a user header line");
        let bytes: Vec<u8> = user
            .split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect();
        let sequence = u64::from_le_bytes(bytes[..8].try_into().unwrap());
        if keep.contains(&sequence) {
            out.push_str(record.trim_start_matches('\n'));
            out.push_str("\n\n");
        }
    }
    let filtered = path.with_file_name("samples-stepped.iox2");
    std::fs::write(&filtered, out).unwrap();
    filtered
}

/// The sample sequences the server stepped (answered with an estimate that
/// is not a stale hold nor a rejection), from the recorded estimates, and the
/// last output sequence those are known up to.
///
/// An estimate frame the recorder missed (`estimate_gaps`) hides which sample
/// it answered. When the server lost no input frame (`summary.lost` 0) and
/// rejected none, it stepped every sample between the recorded neighbours of
/// the hole; otherwise the stepped set is known only up to the first hole, and
/// the comparison stops there (`Some(output_sequence)`).
fn stepped_sequences(
    live: &[encoder_estimator::record::EstimateFrameRecord],
    summary: &serde_json::Value,
) -> (std::collections::HashSet<u64>, Option<u64>) {
    use encoder_estimator::ipc::abi::frame_flags;
    let answers = |f: &encoder_estimator::record::EstimateFrameRecord| {
        f.header.flags & (frame_flags::STALE | frame_flags::REJECTED) == 0
    };
    let server_dropped = summary["lost"].as_u64().unwrap() + summary["rejected"].as_u64().unwrap();
    let mut stepped = std::collections::HashSet::new();
    let mut previous: Option<&encoder_estimator::record::EstimateFrameRecord> = None;
    for f in live {
        if let Some(p) = previous {
            if f.header.output_sequence > p.header.output_sequence + 1 {
                if server_dropped > 0 {
                    return (stepped, Some(p.header.output_sequence));
                }
                stepped.extend(p.header.sequence + 1..f.header.sequence);
            }
        }
        if answers(f) {
            stepped.insert(f.header.sequence);
        }
        previous = Some(f);
    }
    (stepped, None)
}

/// Every estimate the server published live for a stepped frame equals,
/// bit for bit, what `evaluate --replay` computes from the recorded samples.
///
/// The replay needs every *sample* (`sample_gaps` 0: the recorder's 64-frame
/// buffers hold 128 ms at the test's 2 ms); an estimate frame the recorder
/// missed is one comparison fewer, not a failure (the recorder's own test,
/// `record_keeps_every_frame_through_a_stall_shorter_than_its_buffer_works`,
/// holds it to losing none).
fn replay_is_bit_exact(spec: &str, tag: &str) {
    use encoder_estimator::ipc::abi::frame_flags;
    use encoder_estimator::record::Recording;
    let (dir, summary, rec_json) = live_recording(spec, tag);
    let rec = dir.join("rec");
    // The precondition of an exact replay: the recording has every frame the source sent.
    assert_eq!(
        rec_json["sample_gaps"], 0,
        "the recorder lost frames: {rec_json}"
    );
    let live = Recording::open(&rec.join("estimates.iox2"))
        .unwrap()
        .estimate_frames()
        .unwrap();
    // A loaded machine can make the server itself miss a frame (its
    // subscriber buffer overflowed): the server's input is then the recorded
    // stream without it.
    let (stepped, known_up_to) = stepped_sequences(&live, &summary);
    let complete = known_up_to.is_none();
    if complete {
        assert_eq!(Some(stepped.len() as u64), summary["frames"].as_u64());
    }
    let input = keep_only(&rec.join("samples.iox2"), &stepped);
    if complete {
        // The samples of the server's run: from its first read to the last
        // frame it answered (the source went on until it was stopped).
        let first = summary["first_sequence"].as_u64().unwrap();
        let last = stepped.iter().max().copied().unwrap();
        let in_run = sample_frames(&rec.join("samples.iox2"))
            .iter()
            .filter(|f| (first..=last).contains(&f.header.sequence))
            .count() as u64;
        assert_eq!(
            sample_frames(&input).len() as u64 + summary["lost"].as_u64().unwrap(),
            in_run,
            "the server lost exactly the frames it did not answer"
        );
    }

    let csv = rec.join("replay.csv");
    let out = run_bin(&[
        "evaluate",
        "--replay",
        input.to_str().unwrap(),
        "--filters",
        spec,
        "--period-us",
        PERIOD_US,
        "--csv",
        csv.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "evaluate --replay: {}", stderr(&out));
    let replayed = replayed_estimates(&std::fs::read_to_string(&csv).unwrap(), spec);
    let (mut frames, mut values) = (0u64, 0u64);
    for f in &live {
        if known_up_to.is_some_and(|last| f.header.output_sequence > last) {
            break;
        }
        if f.header.flags & (frame_flags::STALE | frame_flags::REJECTED) != 0 {
            continue;
        }
        frames += 1;
        for (axis, e) in f.estimates.iter().enumerate() {
            let got = replayed
                .get(&(f.header.sequence, axis))
                .unwrap_or_else(|| panic!("sequence {} not replayed", f.header.sequence));
            let want = (
                e.position.to_bits(),
                e.velocity.to_bits(),
                e.acceleration.to_bits(),
                e.status,
            );
            assert_eq!(
                *got, want,
                "{spec}: sequence {} axis {axis}: replayed {got:?}, live {want:?} ({e:?})",
                f.header.sequence
            );
            values += 1;
        }
    }
    // Every stepped frame the recording holds was compared: all of the
    // run's but those whose estimates the recorder missed.
    let missed = rec_json["estimate_gaps"].as_u64().unwrap();
    if complete {
        let all = summary["frames"].as_u64().unwrap();
        assert!(
            frames <= all && frames + missed >= all,
            "{frames} compared + {missed} missed vs {all} stepped"
        );
    }
    assert!(frames >= 51, "{frames} frames compared");
    eprintln!(
        "{spec}: {frames} live estimate frames, {values} axis estimates equal bit for bit (server lost {}, recorder missed {missed} estimate frames{})",
        summary["lost"],
        if complete {
            ""
        } else {
            "; compared up to the first"
        }
    );
}

#[test]
fn replay_reproduces_live_sslkf_estimates_bit_for_bit_works() {
    replay_is_bit_exact("sslkf", "det-sslkf");
}

#[test]
fn replay_reproduces_live_sdkf_estimates_bit_for_bit_works() {
    // At the test's 2 ms period the paper's PLL gains (time in ms) are unstable
    // and refused (`SpecError::UnstablePll`); read per sample, the same
    // filter with its PLL is stable at any period.
    replay_is_bit_exact("sdkf:time=periods", "det-sdkf");
}

fn sample_frames(path: &std::path::Path) -> Vec<encoder_estimator::record::SampleFrameRecord> {
    encoder_estimator::record::Recording::open(path)
        .unwrap_or_else(|e| panic!("{e}"))
        .sample_frames()
        .unwrap()
}

fn frame_key(f: &encoder_estimator::record::SampleFrameRecord) -> (u64, Vec<(i32, u32)>) {
    (
        f.header.sequence,
        f.samples
            .iter()
            .map(|s| (s.count, s.expected_accel.to_bits()))
            .collect(),
    )
}

#[test]
fn source_replay_republishes_a_recording_works() {
    let (dir, _, first_json) = live_recording("sslkf", "srcreplay");
    let rec = dir.join("rec");
    let original = sample_frames(&rec.join("samples.iox2"));
    let instance = unique_instance("srcreplay2");
    let _cleanup = InstanceCleanup::new(&instance);
    let rec2 = rec.parent().unwrap().join("rec2");
    let recorder = start_recorder(&instance, &rec2);
    let out = run_bin(&[
        "source",
        "--instance",
        &instance,
        "--replay",
        rec.join("samples.iox2").to_str().unwrap(),
        "--period-us",
        PERIOD_US,
        "--speed",
        "2",
        "--priority",
        "60",
        "--json",
    ]);
    assert!(out.status.success(), "source --replay: {}", stderr(&out));
    let rec_json: serde_json::Value =
        serde_json::from_str(stop_and_collect(recorder).trim()).unwrap();
    // The same frames: sequences, counts and ă, in order. (The second
    // recorder, on a loaded machine, can itself miss a frame: its JSON counts
    // them; every frame it has must be the original's, and nearly all are there.)
    let again = sample_frames(&rec2.join("samples.iox2"));
    let missed =
        rec_json["sample_gaps"].as_u64().unwrap() - first_json["sample_gaps"].as_u64().unwrap();
    assert_eq!(
        again.len() as u64 + missed,
        original.len() as u64,
        "{rec_json}"
    );
    assert!(missed * 100 <= original.len() as u64, "{rec_json}");
    let by_seq: std::collections::HashMap<u64, _> = original
        .iter()
        .map(|f| (f.header.sequence, frame_key(f)))
        .collect();
    let mut last = 0;
    for f in &again {
        assert_eq!(Some(&frame_key(f)), by_seq.get(&f.header.sequence));
        assert!(f.header.sequence > last, "in order");
        last = f.header.sequence;
    }
    // At --speed 2, no frame goes out before half its recorded offset.
    let span = |v: &[encoder_estimator::record::SampleFrameRecord]| {
        v.last().unwrap().header.sample_time_ns - v[0].header.sample_time_ns
    };
    assert!(
        span(&again) as f64 >= 0.5 * span(&original) as f64 * 0.999,
        "replayed over {} ns, recorded over {} ns",
        span(&again),
        span(&original)
    );
}

/// `iox2 service record` (iceoryx2-cli 0.10) of a live run, in both
/// representations, next to our own `record`: `evaluate --replay` reads the
/// iox2 files, and they hold the same frames as ours.
#[test]
fn iox2_service_record_files_replay_works() {
    if Command::new("iox2").arg("--help").output().is_err() {
        skip("iox2 not found (cargo install iceoryx2-cli --version 0.10.0)");
        return;
    }
    let instance = unique_instance("iox2rec");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("iox2rec");
    let serve = ChildGuard::spawn(
        Command::new(bin())
            .args(["serve", "--instance", &instance])
            .args(["--period-us", PERIOD_US, "--frames", "500"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    let stream = EstimateStream::new(&instance).unwrap();
    stream.wait_for_server(PATIENCE).unwrap();
    let service = format!("encoder-estimator/{instance}/samples");
    let mut iox2 = Vec::new();
    for rep in ["HUMANREADABLE", "IOX2DUMP"] {
        let file = dir.join(format!("iox2-{rep}.iox2"));
        iox2.push((
            file.clone(),
            ChildGuard::spawn(
                Command::new("iox2")
                    .args([
                        "service",
                        "record",
                        "--data-representation",
                        rep,
                        "--output",
                    ])
                    .arg(&file)
                    .arg(&service)
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped()),
            )
            .unwrap(),
        ));
    }
    let ours = dir.join("ours");
    let recorder = start_recorder(&instance, &ours);
    for (file, _) in &iox2 {
        wait_for_file(file);
    }
    // Until dropped, not `--frames 500`: the server counts from its first
    // read (see `serve_metrics_endpoint_counts_equal_the_summary_works`).
    let source = spawn_piped(&["source", "--instance", &instance, "--period-us", PERIOD_US]);
    let out = run_with_output(serve);
    assert!(out.status.success(), "serve: {}", stderr(&out));
    drop(source);
    stop_and_collect(recorder);
    let our_frames: std::collections::HashMap<u64, (u64, Vec<(i32, u32)>)> =
        sample_frames(&ours.join("samples.iox2"))
            .iter()
            .map(|f| (f.header.sequence, frame_key(f)))
            .collect();
    for (file, guard) in iox2 {
        stop_and_collect(guard);
        let out = run_bin(&[
            "evaluate",
            "--replay",
            file.to_str().unwrap(),
            "--period-us",
            PERIOD_US,
            "--filters",
            // At 2 ms the PLL of the default sdkf (time in ms) is unstable and refused.
            "sslkf,sdkf:time=periods",
            "--json",
        ]);
        assert!(out.status.success(), "{}: {}", file.display(), stderr(&out));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let theirs = sample_frames(&file);
        assert_eq!(v["frames"].as_u64(), Some(theirs.len() as u64));
        assert!(
            theirs.len() > 100,
            "{}: {} frames",
            file.display(),
            theirs.len()
        );
        assert_eq!(v["filters"].as_array().unwrap().len(), 2);
        let mut common = 0;
        for f in &theirs {
            if let Some(k) = our_frames.get(&f.header.sequence) {
                assert_eq!(*k, frame_key(f), "sequence {}", f.header.sequence);
                common += 1;
            }
        }
        assert!(
            common > 100,
            "{}: {common} frames in common",
            file.display()
        );
    }
}

/// A loop-mounted ext4 image at `mnt`; thawed (if frozen), unmounted and
/// its loop device released when dropped, on every path.
struct LoopMount {
    mnt: PathBuf,
}

impl LoopMount {
    /// Formats a 64 MiB image at `image` and mounts it at `mnt`.
    fn new(image: &std::path::Path, mnt: &std::path::Path) -> Self {
        let ok = |c: &mut Command| {
            let o = c.output().unwrap_or_else(|e| panic!("{c:?}: {e}"));
            assert!(
                o.status.success(),
                "{c:?}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        };
        std::fs::File::create(image)
            .and_then(|f| f.set_len(64 << 20))
            .unwrap();
        ok(Command::new("mkfs.ext4").args(["-q", "-F"]).arg(image));
        std::fs::create_dir_all(mnt).unwrap();
        ok(Command::new("mount")
            .args(["-o", "loop"])
            .arg(image)
            .arg(mnt));
        Self {
            mnt: mnt.to_owned(),
        }
    }

    /// `fsfreeze -f` (`true`) or `-u`: writes to the filesystem block until thawed.
    fn freeze(&self, frozen: bool) -> bool {
        Command::new("fsfreeze")
            .arg(if frozen { "-f" } else { "-u" })
            .arg(&self.mnt)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    }
}

impl Drop for LoopMount {
    fn drop(&mut self) {
        let _ = self.freeze(false);
        let _ = Command::new("umount").arg(&self.mnt).status();
    }
}

/// `record` keeps every frame while its disk stalls: the filesystem its files
/// are on is frozen (`fsfreeze`: every write blocks) for 500 ms in the middle
/// of a 200 Hz run (100 frames while frozen). The receiving loop only hands
/// frames to the writer thread, so none is lost by sequence, and all are in
/// the file once thawed. (Before, the loop wrote each frame itself: a blocked
/// write let the 4-deep subscriber buffers overflow, and ~96 were lost.)
/// The freeze (100 frames) outlasts the recorder's 64-frame buffers (320 ms
/// at 5 ms), so only the hand-off to the writer can keep every frame; the
/// buffers themselves are on trial in the SIGSTOP tests below.
#[test]
fn record_keeps_every_frame_while_its_disk_is_frozen_works() {
    let _turn = crate::util::rt_lock();
    if !crate::util::root_or_skip("a loop-mounted filesystem to freeze") {
        return;
    }
    for tool in ["mkfs.ext4", "fsfreeze", "mount", "umount"] {
        if Command::new(tool).arg("--version").output().is_err() {
            return skip(&format!(
                "{tool} is not installed (e2fsprogs, util-linux, mount)"
            ));
        }
    }
    let instance = unique_instance("rec-freeze");
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let disk = LoopMount::new(&scratch.path("disk.img"), &scratch.path("mnt"));
    let out = disk.mnt.join("rec");
    let recorder = start_recorder(&instance, &out);
    let frames = 400u64;
    let n = frames.to_string();
    let src = ChildGuard::spawn(
        Command::new(bin())
            .args(["source", "--instance", &instance, "--axes", "2"])
            .args(["--period-us", "5000", "--frames", &n, "--priority", "60"])
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(700));
    assert!(disk.freeze(true), "fsfreeze -f {}", disk.mnt.display());
    std::thread::sleep(Duration::from_millis(500));
    assert!(disk.freeze(false), "fsfreeze -u {}", disk.mnt.display());
    let status = run_with_output(src).status;
    assert!(status.success(), "source: {status:?}");
    let json: serde_json::Value = serde_json::from_str(stop_and_collect(recorder).trim()).unwrap();
    eprintln!("recorded across a 500 ms freeze: {json}");
    assert_eq!(json["sample_gaps"], 0, "{json}");
    assert_eq!(json["samples"], frames, "{json}");
    let got = sample_frames(&out.join("samples.iox2"));
    let sequences: Vec<u64> = got.iter().map(|f| f.header.sequence).collect();
    assert_eq!(sequences, (1..=frames).collect::<Vec<_>>());
}

/// A `record` of a 200 Hz two-axis source (no server) stopped with SIGSTOP
/// for `stall` in the middle of 400 frames: the recorder's exit status, its
/// `--json` and its stderr.
fn record_through_a_stall(tag: &str, stall: Duration) -> (Output, serde_json::Value) {
    let instance = unique_instance(tag);
    let _cleanup = InstanceCleanup::new(&instance);
    let scratch = Scratch::new(&instance);
    let recorder = start_recorder(&instance, &scratch.path("rec"));
    let src = ChildGuard::spawn(
        Command::new(bin())
            .args(["source", "--instance", &instance, "--axes", "2"])
            .args(["--period-us", "5000", "--frames", "400", "--priority", "60"])
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let pid = recorder.id() as i32;
    // SAFETY: kill(2) on the PID of a child this test spawned and still holds.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
    std::thread::sleep(stall);
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGCONT) }, 0);
    let status = run_with_output(src).status;
    assert!(status.success(), "source: {status:?}");
    let out = stop_and_collect_output(recorder);
    let json = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("record --json ({e}): {}", stderr(&out)));
    eprintln!("record through a {stall:?} stall: {json}");
    (out, json)
}

/// The recorder's subscriber buffers carry it through a stall of its own:
/// stopped for 200 ms of a 200 Hz run (40 frames, ten times a real-time
/// client's 4-frame buffer, which lost 36 of them before) it keeps every
/// frame, and exits 0.
#[test]
fn record_keeps_every_frame_through_a_stall_shorter_than_its_buffer_works() {
    let (out, json) = record_through_a_stall("rec-stall", Duration::from_millis(200));
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(json["buffer_frames"], 64, "{json}");
    assert_eq!(json["sample_gaps"], 0, "{json}");
    assert_eq!(json["samples"], 400, "{json}");
    assert!(
        json["longest_pause_ms"].as_f64().unwrap() >= 150.0,
        "{json}"
    );
}

/// Stopped for longer than its buffers hold (800 ms: 160 frames against 64),
/// the recorder loses frames and says so: exit 1, the frames missing by
/// sequence in `--json` and on stderr, with the pause that explains them.
#[test]
fn record_that_loses_frames_to_a_long_stall_says_so_fails() {
    let (out, json) = record_through_a_stall("rec-stall-long", Duration::from_millis(800));
    assert!(!out.status.success(), "exit 0 with frames lost: {json}");
    let gaps = json["sample_gaps"].as_u64().unwrap();
    // 160 frames sent while stopped, 64 of them kept.
    assert!((40..=160).contains(&gaps), "{json}");
    assert_eq!(json["samples"].as_u64().unwrap() + gaps, 400, "{json}");
    assert!(
        json["longest_pause_ms"].as_f64().unwrap() >= 700.0,
        "{json}"
    );
    let err = stderr(&out);
    assert!(
        err.contains(&format!("misses {gaps} sample and 0 estimate frames"))
            && err.contains("paused up to"),
        "{err}"
    );
}
