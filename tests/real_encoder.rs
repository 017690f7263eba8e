//! Issue 39: a real encoder in the simulation, and the edge filter that
//! keeps its gain on one. `evaluate` and `source` place the edges of an
//! encoder with A/B phase and duty-cycle errors, eccentricity, edge-time
//! jitter and lost or doubled counts (`EncoderErrors`). The reference figures
//! are the issue's, measured with a Python source of its author's that placed
//! the edges of such an encoder (T = 1 ms, 8192 counts/rev, constant speed, a
//! real `serve`): an independent model, not this code. They were measured
//! with the edge filter that assumed an ideal encoder, which
//! `sslkf:edges:offsets=ideal` still is; `sslkf:edges` (its default,
//! `offsets=learn`) learns the edges' places, and is held to the issue's
//! goals against the true speed.

use std::process::{Command, Output};

fn run(cmd: &str, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_encoder-estimator"))
        .arg(cmd)
        .args(args)
        .output()
        .expect("the binary runs")
}

/// The command's stdout; it must succeed.
fn run_ok(cmd: &str, args: &[&str]) -> Vec<u8> {
    let out = run(cmd, args);
    assert!(
        out.status.success(),
        "{cmd} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// `evaluate` on the issue's drive: constant `omega` rad/s, T = 1 ms, 8192
/// counts/rev, 6 s, then `more` (output, filters, encoder flags); its stdout.
fn evaluate_drive(omega: f64, more: &[&str]) -> Vec<u8> {
    let rpm = (omega * 60.0 / core::f64::consts::TAU).to_string();
    let mut args = vec![
        "--profile",
        "constant",
        "--speed-rpm",
        &rpm,
        "--period-us",
        "1000",
        "--counts-per-rev",
        "8192",
        "--duration-ms",
        "6000",
    ];
    args.extend_from_slice(more);
    run_ok("evaluate", &args)
}

/// `evaluate --json` on the issue's drive with `sslkf` and `edges` (an edge
/// filter's spec): the RMS speed errors, and the JSON.
fn rms_of(edges: &str, omega: f64, encoder: &[&str]) -> (f64, f64, serde_json::Value) {
    let filters = format!("sslkf,{edges}");
    let mut more = vec!["--json", "--filters", &filters];
    more.extend_from_slice(encoder);
    let v: serde_json::Value = serde_json::from_slice(&evaluate_drive(omega, &more)).unwrap();
    let f = |i: usize| v["filters"][i]["velocity_rms_error"].as_f64().unwrap();
    (f(0), f(1), v)
}

/// [`rms_of`] the edge filter that assumes an ideal encoder (the issue's).
fn rms(omega: f64, encoder: &[&str]) -> (f64, f64, serde_json::Value) {
    rms_of("sslkf:edges:offsets=ideal", omega, encoder)
}

const PHASE_10_DUTY_6: [&str; 4] = ["--phase-error-deg", "10", "--duty-error-deg", "6"];
const PHASE_3_DUTY_2: [&str; 4] = ["--phase-error-deg", "3", "--duty-error-deg", "2"];

#[test]
fn evaluate_real_encoder_matches_the_issues_measurement_works() {
    // The issue's table: speed, encoder, sslkf RMS, sslkf:edges RMS (rad/s).
    let table: [(f64, &[&str], f64, f64); 6] = [
        (0.5, &[], 0.228, 0.00003),
        (0.5, &PHASE_10_DUTY_6, 0.234, 0.0877),
        (3.0, &[], 0.201, 0.00008),
        (3.0, &PHASE_3_DUTY_2, 0.201, 0.0089),
        (3.0, &PHASE_10_DUTY_6, 0.199, 0.0290),
        (30.0, &PHASE_10_DUTY_6, 0.229, 0.0509),
    ];
    for (omega, encoder, counts, edges) in table {
        let (got_counts, got_edges, v) = rms(omega, encoder);
        eprintln!(
            "{omega} rad/s {encoder:?}: sslkf {got_counts:.4} (issue {counts}), sslkf:edges {got_edges:.3e} (issue {edges})"
        );
        // sslkf sees counts only: the edges' places move its noise little.
        assert!(
            (got_counts / counts - 1.0).abs() < 0.1,
            "{omega} {encoder:?}: sslkf {got_counts} vs {counts}"
        );
        // The ideal-encoder edge filter's error is the edges' displacement:
        // within 10 % of the issue's (its own run, its own start), and for
        // the ideal encoder within the same order of magnitude (≤ 10⁻⁴ rad/s).
        if encoder.is_empty() {
            assert!(got_edges < 1e-4, "{omega}: ideal sslkf:edges {got_edges}");
        } else {
            assert!(
                (got_edges / edges - 1.0).abs() < 0.1,
                "{omega} {encoder:?}: sslkf:edges {got_edges} vs {edges}"
            );
        }
        let phase = if encoder.is_empty() {
            0.0
        } else {
            encoder[1].parse().unwrap()
        };
        assert_eq!(
            v["encoder"]["phase_error_deg"].as_f64(),
            Some(phase),
            "--json names the encoder"
        );
    }
}

/// Issue 39's goals, in one run each against the true speed: `sslkf:edges`
/// as users write it has ≥ 100× less speed noise than `sslkf` at 0.5, 3 and
/// 30 rad/s with phase 10°, duty 6°, ≥ 300× at 3 rad/s with phase 3°, duty
/// 2°, and on the ideal encoder ≥ 1 000× at 3 rad/s and within 10 % of the
/// filter that assumes an ideal encoder at every speed (it costs the ideal
/// encoder nothing).
#[test]
fn evaluate_learnt_offsets_keep_the_gain_of_edges_works() {
    let goals: [(f64, &[&str], f64); 4] = [
        (0.5, &PHASE_10_DUTY_6, 100.0),
        (3.0, &PHASE_10_DUTY_6, 100.0),
        (30.0, &PHASE_10_DUTY_6, 100.0),
        (3.0, &PHASE_3_DUTY_2, 300.0),
    ];
    for (omega, encoder, goal) in goals {
        let (counts, edges, _) = rms_of("sslkf:edges", omega, encoder);
        let gain = counts / edges;
        eprintln!("{omega} rad/s {encoder:?}: gain of edges {gain:.0}× (goal {goal}×)");
        assert!(gain >= goal, "{omega} {encoder:?}: {gain}× < {goal}×");
    }
    for omega in [0.5, 3.0, 30.0] {
        let (counts, learn, _) = rms_of("sslkf:edges", omega, &[]);
        let (_, ideal, _) = rms(omega, &[]);
        eprintln!("{omega} rad/s ideal encoder: learnt {learn:.3e}, assumed ideal {ideal:.3e}");
        assert!(learn <= 1.1 * ideal, "{omega}: {learn} vs {ideal}");
        if omega == 3.0 {
            assert!(counts / learn >= 1000.0, "{}×", counts / learn);
        }
    }
}

/// The offsets are learnt within one revolution at 3 rad/s (2 094 periods):
/// over the second half of the first revolution the speed noise is within
/// 2× of the last second's (the converged filter's), on phase 10°, duty 6°.
#[test]
fn evaluate_learnt_offsets_converge_within_one_revolution_works() {
    let stdout = evaluate_drive(
        3.0,
        &[
            "--csv",
            "-",
            "--filters",
            "sslkf:edges",
            "--phase-error-deg",
            "10",
            "--duty-error-deg",
            "6",
        ],
    );
    let text = String::from_utf8(stdout).unwrap();
    // k, t, true θ, true ω, true α, count, then ω̂ and α̂ of the filter.
    let err: Vec<f64> = text
        .lines()
        .filter_map(|l| {
            let f: Vec<f64> = l
                .split(',')
                .map(|x| x.parse().ok())
                .collect::<Option<_>>()?;
            Some(f[6] - f[3])
        })
        .collect();
    assert!(err.len() >= 6000, "{} rows", err.len());
    let rms = |w: &[f64]| (w.iter().map(|e| e * e).sum::<f64>() / w.len() as f64).sqrt();
    let (late, last) = (rms(&err[1047..2094]), rms(&err[err.len() - 1000..]));
    eprintln!("second half of the first turn {late:.3e}, last second {last:.3e}");
    assert!(late <= 2.0 * last, "{late} vs {last}");
}

#[test]
fn evaluate_ideal_flags_are_the_default_encoder_works() {
    let zero = [
        "--phase-error-deg",
        "0",
        "--duty-error-deg",
        "0",
        "--eccentricity-lines",
        "0",
        "--edge-jitter-ns",
        "0",
        "--missing-edges-ppm",
        "0",
        "--extra-edges-ppm",
        "0",
    ];
    let (_, _, a) = rms(3.0, &[]);
    let (_, _, b) = rms(3.0, &zero);
    assert_eq!(
        a["filters"], b["filters"],
        "zero errors are the ideal encoder, to the bit"
    );
    for k in [
        "phase_error_deg",
        "duty_error_deg",
        "eccentricity_lines",
        "edge_jitter_ns",
        "missing_edges_ppm",
        "extra_edges_ppm",
    ] {
        assert_eq!(a["encoder"][k].as_f64(), Some(0.0), "{k}");
    }
}

#[test]
fn evaluate_jitter_and_lost_counts_reach_the_estimate_works() {
    // Jitter of 2 µs at 3 rad/s moves an edge by 2 µs × 3911 counts/s ≈ 0.008
    // count: the edge filter's noise grows from 8·10⁻⁵ rad/s by far more than
    // 10×, and stays far below counts-only sslkf's.
    let (counts, edges, _) = rms(3.0, &["--edge-jitter-ns", "2000"]);
    assert!(
        edges > 1e-3 && edges < counts / 5.0,
        "jitter: sslkf:edges {edges}, sslkf {counts}"
    );
    // A lost count every 10 000 edges: the position ends about 2.3 counts
    // short (23 466 edges in 6 s), the speed does not drift.
    let stdout = evaluate_drive(
        3.0,
        &[
            "--csv",
            "-",
            "--filters",
            "sslkf",
            "--missing-edges-ppm",
            "100",
        ],
    );
    let text = String::from_utf8(stdout).unwrap();
    let last: Vec<f64> = text
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    // k, t, true θ, true ω, true α, count
    let ideal = (last[2] / core::f64::consts::TAU * 8192.0).floor();
    let lost = ideal - last[5];
    assert!(
        (0.0..=12.0).contains(&lost),
        "{lost} counts lost (expected ≈ 2.3, Poisson)"
    );
    assert!(
        (last[6] - last[3]).abs() < 0.5,
        "speed {} vs {}",
        last[6],
        last[3]
    );
}

#[test]
fn bad_encoder_flags_name_the_flag_works() {
    for (cmd, flag, value) in [
        ("evaluate", "--phase-error-deg", "95"),
        ("evaluate", "--eccentricity-lines", "1.5"),
        ("evaluate", "--edge-jitter-ns=-1", ""),
        ("source", "--duty-error-deg", "nan"),
        ("source", "--missing-edges-ppm", "2000000"),
    ] {
        let mut args: Vec<&str> = vec![flag];
        args.extend([value].into_iter().filter(|v| !v.is_empty()));
        if cmd == "source" {
            args.extend(["--frames", "1"]);
        }
        let out = run(cmd, &args);
        assert_eq!(out.status.code(), Some(1), "{cmd} {args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        let name = flag.split('=').next().unwrap();
        assert!(
            err.contains(name) && err.lines().count() == 1,
            "{cmd} {args:?}: {err}"
        );
    }
    let out = run(
        "evaluate",
        &["--phase-error-deg", "45", "--duty-error-deg", "45"],
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--phase-error-deg + --duty-error-deg"));
    // A recording has its own encoder: the flags conflict with --replay.
    let out = run(
        "evaluate",
        &["--replay", "/nonexistent.iox2", "--phase-error-deg", "3"],
    );
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn source_json_names_its_encoder_works() {
    // A process on shared memory: one at a time on the machine, as every such test.
    let _rt = crate::util::rt_lock();
    let instance = crate::util::unique_instance("real-encoder-source");
    let _cleanup = crate::util::InstanceCleanup::new(&instance);
    let stdout = run_ok(
        "source",
        &[
            "--instance",
            &instance,
            "--axes",
            "2",
            "--frames",
            "20",
            "--phase-error-deg",
            "3",
            "--eccentricity-lines",
            "0.05",
            "--json",
        ],
    );
    let v: serde_json::Value = serde_json::from_slice(&stdout).unwrap();
    assert_eq!(v["frames"], 20);
    assert_eq!(v["encoder"]["phase_error_deg"].as_f64(), Some(3.0));
    assert_eq!(v["encoder"]["eccentricity_lines"].as_f64(), Some(0.05));
    assert_eq!(v["encoder"]["duty_error_deg"].as_f64(), Some(0.0));
}

/// The learnt offsets are visible where users look: `tune --show --json`
/// (`edge_offsets`, `edge_offset_differences`) and `/metrics`
/// (`encoder_estimator_edge_offset_counts{axis, edge}`), on a real `serve`
/// fed by a `source` whose encoder has phase 10°, duty 6°: they are that
/// encoder's offsets (from its model: −0.0889, +0.0222, −0.0222, +0.0889
/// counts); a retune to a filter that learns none hides them, and a retune
/// back starts from zero.
#[test]
fn serve_shows_the_learnt_offsets_in_tune_and_metrics_works() {
    use crate::util::{
        InstanceCleanup, PATIENCE, Stderr, free_port, http_get, serve, source, unique_instance,
    };
    use std::time::{Duration, Instant};
    let instance = unique_instance("offsets");
    let _cleanup = InstanceCleanup::new(&instance);
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let _serve = serve(
        &instance,
        &["--filter", "sslkf:edges", "--metrics-addr", &addr],
        Stderr::Null,
    );
    let _source = source(
        &instance,
        &["--phase-error-deg", "10", "--duty-error-deg", "6"],
    );
    let truth = [0.0, 10.0, 6.0, 16.0].map(|d: f64| (d - 8.0) / 90.0);
    let tune = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_encoder-estimator"))
            .args(["tune", "--instance", &instance])
            .args(args)
            .output()
            .unwrap();
        (out.status.success(), out.stdout)
    };
    let shown = |axis: &str| -> Option<(Vec<f64>, u64)> {
        let (ok, out) = tune(&["--show", "--axis", axis, "--json"]);
        let v: serde_json::Value = serde_json::from_slice(&out).ok().filter(|_| ok)?;
        let a = &v["axes"][0];
        let q = a["edge_offsets"]
            .as_array()?
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        Some((q, a["edge_offset_differences"].as_u64()?))
    };
    // Learnt within a few seconds (the source's 600 r/min sine, T = 150 µs).
    let deadline = Instant::now() + PATIENCE;
    let learnt = loop {
        if let Some((q, n)) = shown("0") {
            if n > 2000 && (0..4).all(|i| (q[i] - truth[i]).abs() < 3e-3) {
                break q;
            }
        }
        assert!(Instant::now() < deadline, "not learnt: {:?}", shown("0"));
        std::thread::sleep(Duration::from_millis(200));
    };
    eprintln!("tune --show: {learnt:?} (encoder {truth:?})");
    let (status, text) = http_get(port, "/metrics").expect("/metrics answers");
    assert!(status.contains("200"), "{status}");
    for (edge, want) in truth.iter().enumerate() {
        let key =
            format!("edge_offset_counts{{ee_instance=\"{instance}\",axis=\"0\",edge=\"{edge}\"}} ");
        let line = text
            .lines()
            .find(|l| l.contains(&key))
            .unwrap_or_else(|| panic!("{key}:\n{text}"));
        let v: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
        assert!((v - want).abs() < 3e-3, "{line}");
    }
    // Another filter learns none: no offsets shown, once the loop has stored (≤ 1 s).
    assert!(tune(&["--axis", "0", "--filter", "sslkf"]).0);
    let deadline = Instant::now() + PATIENCE;
    while shown("0").is_some() {
        assert!(
            Instant::now() < deadline,
            "offsets still shown after the retune"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    // Back to sslkf:edges: learnt afresh from zero differences.
    assert!(tune(&["--axis", "0", "--filter", "sslkf:edges"]).0);
    std::thread::sleep(Duration::from_millis(1500));
    let (_, n) = shown("0").expect("sslkf:edges shows its offsets");
    let (_, others) = shown("1").expect("axis 1 kept learning");
    assert!(
        n < others,
        "axis 0 started afresh: {n} vs axis 1's {others} differences"
    );
}
