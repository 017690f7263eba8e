//! A real Prometheus server (Debian's `prometheus`, installed by
//! `.ci/prometheus`) scraping `serve --metrics-addr` stores our `ee_instance`
//! label and its own `instance` target label side by side, with the values
//! of `summary.json` (issue 23).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::ipc::client::EstimateStream;

use crate::util::{
    ChildGuard, InstanceCleanup, PATIENCE, Scratch, bin, free_port, http_get, skip, summary,
    unique_instance,
};

/// Waits for `guard` to exit by itself; panics (the guard kills it) if it hangs.
fn wait_success(guard: &mut ChildGuard, what: &str) {
    let status = guard
        .wait_timeout(Duration::from_secs(90))
        .unwrap_or_else(|| panic!("{what} did not exit"));
    assert!(status.success(), "{what}: {status:?}");
}

/// Percent-encodes a query parameter (RFC 3986 unreserved characters stay).
fn encode(q: &str) -> String {
    q.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// `/api/v1/query?query=Q`: the result vector (empty while nothing matches).
fn query(port: u16, q: &str) -> Vec<serde_json::Value> {
    let (status, body) =
        http_get(port, &format!("/api/v1/query?query={}", encode(q))).expect("prometheus answers");
    assert!(status.contains("200"), "{status}: {body}");
    let v: serde_json::Value = serde_json::from_str(&body).expect("JSON");
    assert_eq!(v["status"], "success", "{v}");
    assert_eq!(v["data"]["resultType"], "vector", "{v}");
    v["data"]["result"].as_array().cloned().unwrap_or_default()
}

/// The value of a one-element result.
fn value(result: &[serde_json::Value]) -> f64 {
    assert_eq!(result.len(), 1, "{result:?}");
    result[0]["value"][1]
        .as_str()
        .unwrap()
        .parse()
        .expect("a number")
}

fn prometheus_available() -> bool {
    let ok = Command::new("prometheus")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        skip("the `prometheus` server is not installed (bash .ci/prometheus)");
    }
    ok
}

#[test]
fn prometheus_stores_our_label_beside_its_instance_label_works() {
    if !prometheus_available() {
        return;
    }
    let instance = unique_instance("prom");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("prom");
    let metrics_port = free_port();
    let prom_port = free_port();
    let target = format!("127.0.0.1:{metrics_port}");
    let config = dir.join("prometheus.yml");
    std::fs::write(
        &config,
        format!(
            "global:\n  scrape_interval: 500ms\n  scrape_timeout: 400ms\n\
             scrape_configs:\n  - job_name: ee\n    static_configs:\n      - targets: ['{target}']\n"
        ),
    )
    .unwrap();
    let mut prometheus = ChildGuard::spawn(
        Command::new("prometheus")
            .arg(format!("--config.file={}", config.display()))
            .arg(format!(
                "--storage.tsdb.path={}",
                dir.join("data").display()
            ))
            .arg(format!("--web.listen-address=127.0.0.1:{prom_port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();

    let frames = "6000";
    let hist = dir.join("hist");
    std::fs::create_dir_all(&hist).unwrap();
    let mut serve = ChildGuard::spawn(
        Command::new(bin())
            .args(["serve", "--instance", &instance, "--frames", frames])
            .args(["--metrics-addr", &target, "--metrics-linger", "120"])
            .arg("--hist-dir")
            .arg(&hist)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit()),
    )
    .unwrap();
    let stream = EstimateStream::new(&instance).unwrap();
    stream.wait_for_server(PATIENCE).unwrap();
    // The source runs until it is dropped: `serve --frames` counts from the
    // server's first read, and on a loaded machine the source's first frames
    // can overflow the server's 4-frame buffer (600 µs) before that read; a
    // source that stopped at the same count then left the server short of it
    // for ever (seen: first sequence 3, 7 998 of 8 000, beside two CPU hogs).
    let source = ChildGuard::spawn(
        Command::new(bin())
            .args(["source", "--instance", &instance])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit()),
    )
    .unwrap();

    // Prometheus has scraped the final values: `finished` 1.
    let ours = format!("{{ee_instance=\"{instance}\"}}");
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        if http_get(prom_port, "/-/ready").is_some_and(|(s, _)| s.contains("200")) {
            let r = query(prom_port, &format!("encoder_estimator_finished{ours}"));
            if r.len() == 1 && value(&r) == 1.0 {
                break;
            }
        }
        assert!(Instant::now() < deadline, "prometheus never saw finished 1");
        std::thread::sleep(Duration::from_millis(200));
    }
    let frames_series = query(prom_port, &format!("encoder_estimator_frames_total{ours}"));
    let misses = value(&query(
        prom_port,
        &format!("encoder_estimator_misses_total{ours}"),
    ));
    let on_time = value(&query(
        prom_port,
        &format!("1 - encoder_estimator_misses_total{ours} / encoder_estimator_frames_total{ours}"),
    ));
    let bucket_on_time = value(&query(
        prom_port,
        &format!(
            "sum(encoder_estimator_e2e_seconds_bucket{{ee_instance=\"{instance}\",le=\"0.00015\"}}) \
             / sum(encoder_estimator_e2e_seconds_count{ours})"
        ),
    ));
    // The dashboard's variable query: label values of our label.
    let (_, values) = http_get(
        prom_port,
        "/api/v1/label/ee_instance/values?match[]=encoder_estimator_frames_total",
    )
    .unwrap();
    let _ = std::fs::remove_dir_all(dir.join("data"));

    // SIGTERM ends the linger: summary.json is complete.
    crate::util::signal(serve.id(), libc::SIGTERM);
    wait_success(&mut serve, "serve");
    drop(source);
    prometheus.kill();
    drop(stream);
    let s = summary(&hist);
    let frames_summary = s["frames"].as_f64().unwrap();
    let misses_summary = s["misses"].as_f64().unwrap();
    eprintln!(
        "prometheus: frames {} misses {misses} on-time {on_time} (buckets {bucket_on_time}); \
         summary.json: frames {frames_summary} misses {misses_summary}",
        value(&frames_series)
    );

    // The labels: ours, and Prometheus's own target label, unmodified.
    let labels = frames_series[0]["metric"].as_object().unwrap();
    assert_eq!(labels["ee_instance"], instance.as_str(), "{labels:?}");
    assert_eq!(labels["instance"], target.as_str(), "{labels:?}");
    assert_eq!(labels["job"], "ee", "{labels:?}");
    assert!(!labels.contains_key("exported_instance"), "{labels:?}");
    assert!(values.contains(&format!("\"{instance}\"")), "{values}");

    // The values: those of summary.json.
    assert!(frames_summary > 0.0);
    assert_eq!(value(&frames_series), frames_summary);
    assert_eq!(misses, misses_summary);
    assert_eq!(on_time, 1.0 - misses_summary / frames_summary);
    // From the histogram: the same, up to hdrhistogram's 0.1 % at the edge.
    assert!(
        (bucket_on_time - on_time).abs() <= 0.001 + 2.0 / frames_summary,
        "buckets {bucket_on_time} vs {on_time}"
    );
}
