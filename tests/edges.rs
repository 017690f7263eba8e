//! Issue 13 end to end: a real `serve` running `sslkf:edges`, fed by
//! `source --edge-clock-mhz 10` at low speed, publishes estimates as quiet
//! as `evaluate` says; a v1 client (the old layout and type names) is
//! refused with the clear message.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::ipc::abi::frame_flags;
use encoder_estimator::ipc::client::{ClientError, EstimateStream, SampleSource};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use iceoryx2::prelude::*;

use crate::util::{ChildGuard, InstanceCleanup, PATIENCE, bin, unique_instance};

/// 1.1 counts per period on 8192 counts/rev at 150 µs, r/min: 1.1 × 60/(8192 · 150 µs).
const LOW_RPM: f64 = 1.1 * 60.0 / (8192.0 * 150e-6);

/// The end-to-end run's period: 1 ms, a pace a loaded 2-core machine holds
/// (at 150 µs the server lost hundreds of frames beside a busy suite, and
/// with them the comparison), at the same 1.1 counts per period.
const E2E_PERIOD_US: &str = "1000";
/// 1.1 counts per period at [`E2E_PERIOD_US`], r/min.
const E2E_RPM: f64 = 1.1 * 60.0 / (8192.0 * 1e-3);

fn spawn(args: &[&str]) -> ChildGuard {
    ChildGuard::spawn(
        Command::new(bin())
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
    .unwrap()
}

/// `evaluate --json` velocity_rms_error of `filter` on the constant
/// [`E2E_RPM`] run of `samples` at [`E2E_PERIOD_US`].
fn evaluate_rms(filter: &str, samples: u64) -> f64 {
    let out = Command::new(bin())
        .args([
            "evaluate",
            "--json",
            "--period-us",
            E2E_PERIOD_US,
            "--profile",
            "constant",
            "--speed-rpm",
            &E2E_RPM.to_string(),
            "--samples",
            &samples.to_string(),
            "--edge-clock-mhz",
            "10",
            "--filters",
            filter,
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["filters"][0]["velocity_rms_error"].as_f64().unwrap()
}

#[test]
fn serve_with_edge_source_matches_evaluate_works() {
    let instance = unique_instance("edges-e2e");
    let _cleanup = InstanceCleanup::new(&instance);
    let frames = 6000u64;
    let mut server = spawn(&[
        "serve",
        "--instance",
        &instance,
        "--axes",
        "1",
        "--filter",
        "sslkf:edges",
        "--wait",
        "event",
        "--period-us",
        E2E_PERIOD_US,
        "--frames",
        &frames.to_string(),
        "--duration",
        "25",
    ]);
    let mut stream = EstimateStream::new(&instance).unwrap();
    stream.wait_for_server(PATIENCE).unwrap();
    let mut source = spawn(&[
        "source",
        "--instance",
        &instance,
        "--axes",
        "1",
        "--frames",
        &frames.to_string(),
        "--profile",
        "constant",
        "--speed-rpm",
        &E2E_RPM.to_string(),
        "--period-us",
        E2E_PERIOD_US,
        "--edge-clock-mhz",
        "10",
    ]);
    let omega = E2E_RPM * core::f64::consts::TAU / 60.0;
    // Sample k of the source is sequence k + 1; skip evaluate's start-up window (10 %).
    // `evaluate` has every sample; the server may lose some on a loaded
    // machine (flagged GAP, predicted through). What a gap does to the
    // estimate is the disturbance suite's to judge: here the frames up to
    // RECOVERY sequences after a gap are left out, so that the comparison
    // is of the same samples, through the same arithmetic.
    const RECOVERY: u64 = 50;
    let (mut sq, mut n, mut gaps, mut excluded) = (0.0, 0u64, 0u64, 0u64);
    let (mut last_gap_at, mut prev) = (None::<u64>, None);
    let deadline = Instant::now() + PATIENCE;
    while Instant::now() < deadline {
        match stream.next_timeout(Duration::from_millis(500)).unwrap() {
            Some(f) => {
                let h = *f.header();
                if h.flags & (frame_flags::STALE | frame_flags::REJECTED) != 0 {
                    continue;
                }
                // A GAP flag, or (when this subscriber missed the flagged
                // frame) more input sequences than published frames since
                // the last frame read here.
                let skipped_inputs = prev.is_some_and(|(seq, out): (u64, u64)| {
                    h.sequence.wrapping_sub(seq) != h.output_sequence.wrapping_sub(out)
                });
                prev = Some((h.sequence, h.output_sequence));
                if h.flags & frame_flags::GAP != 0 || skipped_inputs {
                    gaps += 1;
                    last_gap_at = Some(h.sequence);
                }
                if last_gap_at.is_some_and(|g| h.sequence < g + RECOVERY) {
                    excluded += 1;
                } else if h.sequence > frames / 10 + 1 {
                    let e = f64::from(f.estimates()[0].velocity) - omega;
                    sq += e * e;
                    n += 1;
                }
            }
            None => break,
        }
    }
    assert!(source.wait_timeout(PATIENCE).unwrap().success());
    assert!(server.wait_timeout(PATIENCE).unwrap().success());
    // The subscriber may miss estimates on a loaded machine (buffer 4, safe
    // overflow): 500 are plenty for an RMS.
    assert!(
        n >= 500,
        "only {n} estimates received ({gaps} gaps, {excluded} frames left out after them)"
    );
    let served = (sq / n as f64).sqrt();
    let simulated = evaluate_rms("sslkf:edges", frames);
    let counts_only = evaluate_rms("sslkf", frames);
    eprintln!(
        "at 1.1 counts/period: served sslkf:edges RMS {served:.6} rad/s over {n} frames ({gaps} gaps, {excluded} frames left out after them), \
         evaluate {simulated:.6}, evaluate sslkf {counts_only:.6}"
    );
    // The server sees the same counts and edge ages as `evaluate` (the same
    // encoder model and sample index) and runs the same arithmetic, so
    // away from lost frames the errors are the same up to the frames the
    // subscriber skipped: allow the simulated RMS plus 50 % and 2·10⁻⁵ rad/s
    // (a thousandth of Sω). The edge ages must have crossed the wire: with
    // counts only the error is sslkf's, > 1000× larger here.
    assert!(
        served <= 1.5 * simulated + 2e-5,
        "served {served} vs evaluate {simulated}"
    );
    assert!(
        served * 100.0 < counts_only,
        "{served} vs sslkf {counts_only}"
    );
}

/// v1's `AxisSample`: 8 bytes, no edge age.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("EncoderEstimator.AxisSample.v1")]
#[repr(C)]
struct AxisSampleV1 {
    count: i32,
    expected_accel: f32,
}

/// v1's `SampleHeader`: the same layout under its v1 name.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("EncoderEstimator.SampleHeader.v1")]
#[repr(C)]
struct SampleHeaderV1 {
    sequence: u64,
    sample_time_ns: u64,
    axis_count: u32,
    flags: u32,
    abi_version: u32,
    reserved: u32,
}

fn open_v1(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<(), iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError> {
    node.service_builder(&ServiceName::new(&names.samples).unwrap())
        .publish_subscribe::<[AxisSampleV1]>()
        .user_header::<SampleHeaderV1>()
        .open_or_create()
        .map(|_| ())
}

#[test]
fn v1_client_is_refused_works() {
    let instance = unique_instance("edges-v1");
    let _cleanup = InstanceCleanup::new(&instance);
    let names = ServiceNames::new(&instance).unwrap();
    let node = qos::create_node("test-v1").unwrap();

    // A v1 process created the service: a v2 client names the mismatch.
    {
        let _v1 = node
            .service_builder(&ServiceName::new(&names.samples).unwrap())
            .publish_subscribe::<[AxisSampleV1]>()
            .user_header::<SampleHeaderV1>()
            .open_or_create()
            .unwrap();
        let err = SampleSource::new(&instance, 1).unwrap_err();
        assert_eq!(
            err,
            ClientError::IncompatibleTypes {
                service: names.samples.clone()
            }
        );
        assert!(
            err.to_string().starts_with(&format!(
                "incompatible types on service {}: another process created it with a different layout",
                names.samples
            )),
            "{err}"
        );
    }

    // A v2 server runs: the v1 client's open is refused as incompatible types.
    let mut server = spawn(&[
        "serve",
        "--instance",
        &instance,
        "--axes",
        "1",
        "--duration",
        "20",
    ]);
    EstimateStream::new(&instance)
        .unwrap()
        .wait_for_server(PATIENCE)
        .unwrap();
    let err = open_v1(&node, &names).expect_err("a v1 client must be refused");
    assert!(format!("{err:?}").contains("IncompatibleTypes"), "{err:?}");
    server.kill();
}

/// `evaluate --json` metrics (RMS, max, lag) of each filter of a run on Bellini's drive.
fn evaluate_metrics(args: &[&str], filters: &str) -> Vec<(String, f64, f64, f64)> {
    let out = Command::new(bin())
        .args([
            "evaluate",
            "--json",
            "--edge-clock-mhz",
            "10",
            "--filters",
            filters,
        ])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["filters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            (
                f["name"].as_str().unwrap().to_owned(),
                f["velocity_rms_error"].as_f64().unwrap(),
                f["velocity_max_error"].as_f64().unwrap(),
                f["lag_s"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// Issue 13's goals, as `evaluate` measures them: ≥ 10× less noise than
/// `sslkf` at 1.1 counts per period, ≥ 3× at 0.1 (an edge every 10 periods)
/// with a max error below sslkf's RMS (no spikes at edges), and no more lag
/// on the 1000 rad/s² ramp.
#[test]
fn evaluate_sslkf_edges_meets_the_low_speed_goals_works() {
    for (fraction, factor) in [(1.1, 10.0), (0.1, 3.0)] {
        let rpm = (fraction / 1.1 * LOW_RPM).to_string();
        let m = evaluate_metrics(
            &[
                "--profile",
                "constant",
                "--speed-rpm",
                &rpm,
                "--samples",
                "20000",
            ],
            "sslkf,sslkf:edges",
        );
        let (sslkf, edges) = (&m[0], &m[1]);
        eprintln!("{fraction} counts/period: {m:?}");
        assert!(edges.1 * factor <= sslkf.1, "{fraction}: {m:?}");
        assert!(edges.2 < sslkf.1, "{fraction}: spikes: {m:?}");
    }
    let m = evaluate_metrics(
        &["--profile", "ramp", "--accel", "1000"],
        "sslkf,sslkf:edges",
    );
    assert!(m[1].3 <= m[0].3, "lag {m:?}");
    assert!(m[1].1 <= m[0].1, "ramp error {m:?}");
}

/// Issue 39's goal for the ideal encoder: issue 13's figures within 10 %.
/// Issue 13 measured `sslkf:edges` (then assuming ideal edges) on Bellini's
/// drive at exactly 1.1 and 0.1 counts per period (one count per period is
/// 48.828125 r/min): 1 624× and 11 820× less speed noise than `sslkf`. The
/// learning default must keep them. At an edge every 10 periods the figure
/// depends on how the edges fall on the edge clock, so the speeds are the
/// exact fractions, written out (1.1 and 0.1 are not exact in binary).
#[test]
fn evaluate_ideal_encoder_keeps_issue_13s_gains_works() {
    for (rpm, samples, issue_13) in [
        ("53.7109375", "40000", 1624.0),
        ("4.8828125", "20000", 11820.0),
    ] {
        let m = evaluate_metrics(
            &[
                "--profile",
                "constant",
                "--speed-rpm",
                rpm,
                "--samples",
                samples,
            ],
            "sslkf,sslkf:edges",
        );
        let gain = m[0].1 / m[1].1;
        eprintln!("{rpm} r/min: gain of edges {gain:.0}× (issue 13: {issue_13}×)");
        assert!(
            gain >= 0.9 * issue_13,
            "{rpm} r/min: {gain}× < 0.9 × {issue_13}×"
        );
    }
}

#[test]
fn evaluate_negative_edge_clock_fails() {
    let out = Command::new(bin())
        .args(["evaluate", "--edge-clock-mhz=-1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--edge-clock-mhz"));
}
