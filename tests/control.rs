//! The control plane with real processes (issue 14): `tune` against a
//! running `serve` (bumpless retunes, every axis bit-identical
//! to an offline run without the tune, refused designs), SIGHUP reload, one
//! source at a time, `tune` without a server, and the control types' layout
//! in C and Python.

use std::f64::consts::TAU;
use std::io::Write as _;
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use encoder_estimator::config::ServerConfig;
use encoder_estimator::filter::FilterSpec;
use encoder_estimator::ipc::abi::*;
use encoder_estimator::ipc::client::{EstimateStream, SampleSource};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use encoder_estimator::rt::frame::{FrameProcessor, Retune};

use crate::util::{
    self as util, ChildGuard, InstanceCleanup, PATIENCE, Scratch, Stderr, bin,
    python_with_iceoryx2, root, skip, summary, unique_instance,
};

const RPM: f64 = 300.0;
const CPR: f64 = 8192.0;
const T: f64 = 150e-6;

fn serve(instance: &str, args: &[&str]) -> ChildGuard {
    let args = [&["--wait", "event"][..], args].concat();
    util::serve(instance, &args, Stderr::Piped)
}

fn tune(instance: &str, args: &[&str]) -> Output {
    Command::new(bin())
        .args(["tune", "--instance", instance])
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The count of axis `axis` at frame `k` of the test's profile: every axis at
/// 300 r/min, axis i offset by i·1000 counts.
fn count(k: u64, axis: usize) -> i32 {
    let theta = RPM / 60.0 * TAU * T * k as f64;
    (theta * CPR / TAU).floor() as i32 + axis as i32 * 1000
}

/// Waits until `tune --show` answers (the control service is up).
fn wait_control(instance: &str) {
    let deadline = Instant::now() + PATIENCE;
    while Instant::now() < deadline {
        if tune(instance, &["--show", "--axis", "0"]).status.success() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("the server's control service did not answer");
}

#[test]
fn tune_retunes_one_axis_bumplessly_works() {
    const AXES: usize = 8;
    let instance = unique_instance("tune");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("tune-hist");
    let d = dir.display().to_string();
    // Frames come every ms (sample times still 150 µs apart): the server never
    // falls behind, so it processes every frame and the offline replay below
    // sees exactly the frames it saw. No stale holds in between.
    let mut server = serve(
        &instance,
        &["--axes", "8", "--stale-periods", "100000", "--hist-dir", &d],
    );
    let mut source = SampleSource::new(&instance, AXES).unwrap();
    let mut stream = EstimateStream::new(&instance).unwrap().expect_axes(AXES);
    stream.wait_for_server(PATIENCE).unwrap();
    wait_control(&instance);

    // A raw subscriber: every queued frame, oldest first (an EstimateStream
    // keeps only the newest).
    let node = qos::create_node("test-tune").unwrap();
    let names = ServiceNames::new(&instance).unwrap();
    let service = qos::estimates_service(&node, &names).unwrap();
    let sub = qos::estimates_subscriber(&service).unwrap();
    let mut frames: Vec<(EstimateHeader, Vec<AxisEstimate>)> = Vec::new();
    let drain = |_: &mut EstimateStream, frames: &mut Vec<_>| {
        while let Some(s) = sub.receive().unwrap() {
            frames.push((*s.user_header(), s.payload().to_vec()));
        }
    };
    let total = 1500u64;
    // The tunes, by frame: axis 2 to sdkf, axis 3 to new gains, and axis 2
    // again to the sdkf it runs. That last one keeps sdkf's whole state (its
    // P too: issue 22, item 2), so the replay below, which does not do it,
    // must still agree bit for bit.
    let tunes: [(u64, usize, &str); 3] = [
        (300, 2, "sdkf"),
        (700, 3, "sslkf:p0=600,w=600,phi=30"),
        (1000, 2, "sdkf"),
    ];
    for k in 0..total {
        source
            .publish(k * 150_000, |axis| AxisSample::new(count(k, axis), 0.0))
            .unwrap();
        for &(at, axis, spec) in &tunes {
            if k == at {
                let axis = axis.to_string();
                let out = tune(&instance, &["--axis", &axis, "--filter", spec]);
                assert!(out.status.success(), "tune: {}", text(&out));
            }
        }
        std::thread::sleep(Duration::from_millis(1));
        drain(&mut stream, &mut frames);
    }
    let deadline = Instant::now() + Duration::from_millis(500);
    while Instant::now() < deadline {
        drain(&mut stream, &mut frames);
    }
    // get_design shows the new gains: the same as `design` prints for that spec.
    let shown = tune(&instance, &["--axis", "3", "--show", "--json"]);
    assert!(shown.status.success(), "{}", text(&shown));
    let shown: serde_json::Value = serde_json::from_slice(&shown.stdout).unwrap();
    let design = Command::new(bin())
        .args([
            "design",
            "--p0",
            "600",
            "--w",
            "600",
            "--phi-deg",
            "30",
            "--json",
        ])
        .output()
        .unwrap();
    let design: serde_json::Value = serde_json::from_slice(&design.stdout).unwrap();
    assert_eq!(shown["axes"][0]["spec"], "sslkf:p0=600,w=600,phi=30");
    assert_eq!(shown["axes"][0]["g"], design["g"], "{shown} vs {design}");
    let other = tune(&instance, &["--axis", "2", "--show", "--json"]);
    let other: serde_json::Value = serde_json::from_slice(&other.stdout).unwrap();
    assert_eq!(other["axes"][0]["spec"], "sdkf");
    let untouched = tune(&instance, &["--axis", "1", "--show", "--json"]);
    let untouched: serde_json::Value = serde_json::from_slice(&untouched.stdout).unwrap();
    assert_eq!(untouched["axes"][0]["spec"], "sslkf");

    unsafe_kill(server.id(), libc::SIGTERM);
    let status = server
        .wait_timeout(PATIENCE)
        .expect("server exits on SIGTERM");
    assert!(status.success());
    let s = summary(&dir);
    assert_eq!(s["rt_allocations"], 0, "{s}");

    // Every estimate frame arrived (output sequence without holes).
    let frames: Vec<_> = frames
        .into_iter()
        .filter(|(h, _)| h.flags & (frame_flags::STALE | frame_flags::REJECTED) == 0)
        .collect();
    assert!(frames.len() as u64 >= total - 5, "{} frames", frames.len());
    for w in frames.windows(2) {
        assert_eq!(
            w[1].0.output_sequence,
            w[0].0.output_sequence + 1,
            "a missed estimate frame"
        );
    }

    // Exactly three frames are RETUNED, each after its request, with its axis alone.
    let retuned: Vec<_> = frames
        .iter()
        .filter(|(h, _)| h.flags & frame_flags::RETUNED != 0)
        .collect();
    assert_eq!(retuned.len(), 3, "RETUNED frames");
    for ((rh, re), &(request, tuned_axis, _)) in retuned.iter().zip(&tunes) {
        assert!(
            rh.sequence >= request,
            "retuned at {} before the request at {request}",
            rh.sequence
        );
        for (axis, e) in re.iter().enumerate() {
            assert_eq!(
                e.status & axis_status::RETUNED != 0,
                axis == tuned_axis,
                "axis {axis} in the frame of {}",
                rh.sequence
            );
        }
    }

    // Bumpless: axis 3 tracks 300 r/min within 1 rad/s through the swap.
    let omega = RPM / 60.0 * TAU;
    for (h, e) in &frames {
        if h.sequence >= 300 {
            let v = f64::from(e[3].velocity);
            assert!(
                (v - omega).abs() < 1.0,
                "axis 3 at frame {}: {v} rad/s",
                h.sequence
            );
        }
    }

    // Every axis is bit-identical to an offline replay of the frames the
    // server stepped (a loaded machine can make it miss one; it then
    // predicted through the gap, and so does the replay), with the first two
    // retunes applied before the frames the server flagged RETUNED, and not
    // the third: a retune to the spec an axis runs changes no estimate.
    let stepped: std::collections::HashSet<u64> = frames.iter().map(|(h, _)| h.sequence).collect();
    assert_eq!(Some(stepped.len() as u64), s["frames"].as_u64(), "{s}");
    let config = ServerConfig::uniform(AXES, 150.0, "sslkf").unwrap();
    let mut sut = FrameProcessor::new(&config.axes).unwrap();
    let mut by_seq = std::collections::HashMap::new();
    for k in (0..total).filter(|k| stepped.contains(k)) {
        for ((rh, _), &(_, axis, spec)) in retuned.iter().zip(&tunes).take(2) {
            if rh.sequence == k {
                let spec = FilterSpec::parse(spec).unwrap();
                let axis_config = config.axes[axis].axis;
                let mut change = Retune::new(vec![axis], AXES, &spec, &axis_config).unwrap();
                sut.apply_retune(&mut change);
                assert!(change.applied());
            }
        }
        let header = SampleHeader {
            sequence: k,
            sample_time_ns: k * 150_000,
            axis_count: AXES as u32,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        let samples: Vec<_> = (0..AXES)
            .map(|axis| AxisSample::new(count(k, axis), 0.0))
            .collect();
        sut.process(&header, &samples);
        by_seq.insert(k, sut.estimates().to_vec());
    }
    for (h, e) in &frames {
        let want = &by_seq[&h.sequence];
        for axis in 0..AXES {
            let (a, b) = (e[axis], want[axis]);
            assert_eq!(
                (
                    a.position.to_bits(),
                    a.velocity.to_bits(),
                    a.acceleration.to_bits(),
                    a.status & !axis_status::RETUNED
                ),
                (
                    b.position.to_bits(),
                    b.velocity.to_bits(),
                    b.acceleration.to_bits(),
                    b.status & !axis_status::RETUNED
                ),
                "axis {axis} at frame {}",
                h.sequence
            );
        }
    }
}

fn unsafe_kill(pid: u32, signal: i32) {
    // SAFETY: kill(2) on a PID this test spawned and still owns (the guard reaps it).
    unsafe { libc::kill(pid as libc::pid_t, signal) };
}

#[test]
fn tune_refuses_an_unrepresentable_spec_and_keeps_the_filter_works() {
    let instance = unique_instance("tune-bad");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = serve(&instance, &["--axes", "4", "--duration", "60"]);
    wait_control(&instance);
    let out = tune(
        &instance,
        &["--axis", "2", "--filter", "sslkf:p0=1,w=1,phi=89"],
    );
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("gain design failed"), "{}", text(&out));
    // An unknown filter and a bad axis are refused too, with their reasons.
    let out = tune(&instance, &["--axis", "2", "--filter", "kalman9000"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out).contains("unknown filter"), "{}", text(&out));
    let out = tune(&instance, &["--axis", "9", "--filter", "m-method"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out).contains("out of range"), "{}", text(&out));
    let out = tune(&instance, &["--reload"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out).contains("without --config"), "{}", text(&out));
    // The old filter still runs.
    let shown = tune(&instance, &["--show", "--json"]);
    let shown: serde_json::Value = serde_json::from_slice(&shown.stdout).unwrap();
    let specs: Vec<_> = shown["axes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["spec"].clone())
        .collect();
    assert_eq!(specs, vec!["sslkf"; 4]);
}

#[test]
fn tune_without_server_exits_2_works() {
    let instance = unique_instance("tune-none");
    let _cleanup = InstanceCleanup::new(&instance);
    let started = Instant::now();
    let out = tune(&instance, &["--show", "--timeout-ms", "300"]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("no server answers"), "{}", text(&out));
    // Bounded by PATIENCE only (never a performance bound).
    assert!(started.elapsed() < PATIENCE);
}

fn write(path: &Path, text: &str) {
    let mut f = std::fs::File::create(path).unwrap();
    f.write_all(text.as_bytes()).unwrap();
}

#[test]
fn serve_sighup_reloads_the_config_or_refuses_a_broken_one_works() {
    let instance = unique_instance("hup");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("hup");
    let cfg = dir.join("axes.toml");
    let axis = |name: &str, filter: &str| {
        format!("[[axis]]\nname = \"{name}\"\ncounts_per_rev = 8192\nfilter = \"{filter}\"\n")
    };
    write(&cfg, &(axis("x", "sslkf") + &axis("y", "sslkf")));
    let c = cfg.display().to_string();
    let server = serve(&instance, &["--config", &c, "--duration", "60"]);
    wait_control(&instance);
    let spec_of = |i: usize| {
        let o = tune(&instance, &["--show", "--json"]);
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["axes"][i]["spec"].as_str().unwrap().to_owned()
    };
    assert_eq!(spec_of(1), "sslkf");

    write(&cfg, &(axis("x", "sslkf") + &axis("y", "m-method")));
    unsafe_kill(server.id(), libc::SIGHUP);
    let deadline = Instant::now() + PATIENCE;
    while spec_of(1) != "m-method" && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(spec_of(1), "m-method");
    assert_eq!(spec_of(0), "sslkf");

    // A broken file: refused with the start-up message, the server carries on.
    write(
        &cfg,
        &(axis("x", "sslkf") + "[[axis]]\nname = \"y\"\ncounts_per_rev = -3\n"),
    );
    unsafe_kill(server.id(), libc::SIGHUP);
    // The same request through `tune --reload` gives the same refusal.
    let out = tune(&instance, &["--reload"]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("counts_per_rev"), "{}", text(&out));
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(spec_of(1), "m-method");
    unsafe_kill(server.id(), libc::SIGTERM);
    let out = server.wait_with_output().unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("reload (SIGHUP): "), "{err}");
    assert!(
        err.contains("reload (SIGHUP) refused, the running configuration stays"),
        "{err}"
    );
    assert!(err.contains("counts_per_rev"), "{err}");
}

fn source(instance: &str, rpm: &str) -> ChildGuard {
    let args = ["--axes", "2", "--profile", "constant", "--speed-rpm", rpm];
    util::source(instance, &args)
}

/// The newest fresh (not STALE, not REJECTED) estimates, within `PATIENCE`, that satisfy `ok`.
fn wait_estimates(
    stream: &mut EstimateStream,
    ok: impl Fn(&[AxisEstimate]) -> bool,
) -> Vec<AxisEstimate> {
    let deadline = Instant::now() + PATIENCE;
    let mut last = Vec::new();
    while Instant::now() < deadline {
        if let Some(f) = stream.next_timeout(Duration::from_millis(50)).unwrap() {
            if f.header().flags & (frame_flags::STALE | frame_flags::REJECTED) == 0 {
                last = f.estimates().to_vec();
                if ok(&last) {
                    return last;
                }
            }
        }
    }
    panic!("no estimates as expected; last {last:?}");
}

#[test]
fn serve_follows_one_source_and_takes_the_next_when_it_dies_works() {
    let instance = unique_instance("two-src");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("two-src");
    let d = dir.display().to_string();
    // A followed source counts as gone after 100 silent periods (15 ms): a
    // loaded machine may starve a live source for a few periods.
    let mut server = serve(
        &instance,
        &["--axes", "2", "--stale-periods", "100", "--hist-dir", &d],
    );
    let mut stream = EstimateStream::new(&instance).unwrap().expect_axes(2);
    stream.wait_for_server(PATIENCE).unwrap();
    // 300 r/min ≈ 31.4 rad/s (axis 0), then a second source at 900 r/min ≈ 94 rad/s.
    let near = |rpm: f64| {
        move |e: &[AxisEstimate]| (f64::from(e[0].velocity) - rpm / 60.0 * TAU).abs() < 1.0
    };
    let mut first = source(&instance, "300");
    wait_estimates(&mut stream, near(300.0));
    let _second = source(&instance, "900");
    std::thread::sleep(Duration::from_millis(500));
    // Still the first source's speed: the second one's frames are rejected.
    let e = wait_estimates(&mut stream, |_| true);
    assert!(near(300.0)(&e), "followed the second source: {e:?}");
    first.kill();
    wait_estimates(&mut stream, near(900.0));
    unsafe_kill(server.id(), libc::SIGTERM);
    assert!(
        server
            .wait_timeout(PATIENCE)
            .expect("server exits")
            .success()
    );
    let s = summary(&dir);
    assert!(s["foreign_frames"].as_u64().unwrap() > 100, "{s}");
    // One re-initialisation: the first frame of the second source once the first died.
    assert_eq!(s["restarts"], 1, "{s}");
}

/// The control types and flags in `include/encoder_estimator.h` match the Rust ABI.
#[test]
fn c_header_control_types_match_rust_works() {
    if Command::new("cc").arg("--version").output().is_err() {
        skip("no C compiler `cc` on PATH");
        return;
    }
    let dir = Scratch::new("c-control");
    let program = r#"
#include <stdio.h>
#include <stddef.h>
#include "encoder_estimator.h"
int main(void) {
  printf("%zu %zu %zu\n", sizeof(EE_ControlRequest), offsetof(EE_ControlRequest, axis_name), offsetof(EE_ControlRequest, spec));
  printf("%zu %zu %zu %zu %zu\n", sizeof(EE_DesignSummary), offsetof(EE_DesignSummary, axis_index), offsetof(EE_DesignSummary, gain), offsetof(EE_DesignSummary, k_omega), offsetof(EE_DesignSummary, poles_im));
  printf("%zu %zu %zu\n", sizeof(EE_ControlResponse), offsetof(EE_ControlResponse, message), offsetof(EE_ControlResponse, design));
  printf("%u %u %u %u %u %u %u %u\n", EE_CONTROL_SET_FILTER, EE_CONTROL_GET_DESIGN, EE_CONTROL_RESET_AXIS, EE_CONTROL_RELOAD, EE_CONTROL_ALL_AXES, EE_CONTROL_BY_NAME, EE_FRAME_RETUNED, EE_AXIS_RETUNED);
  printf("%s %s\n", EE_CONTROL_REQUEST_TYPE_NAME, EE_CONTROL_RESPONSE_TYPE_NAME);
  return 0;
}
"#;
    let src = dir.join("control.c");
    std::fs::write(&src, program).unwrap();
    let exe = dir.join("control");
    let out = Command::new("cc")
        .arg(&src)
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I"])
        .arg(root().join("include"))
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let got = String::from_utf8(Command::new(&exe).output().unwrap().stdout).unwrap();
    use core::mem::{offset_of, size_of};
    let want = format!(
        "{} {} {}\n{} {} {} {} {}\n{} {} {}\n{} {} {} {} {} {} {} {}\n{CONTROL_REQUEST_TYPE_NAME} {CONTROL_RESPONSE_TYPE_NAME}\n",
        size_of::<ControlRequest>(),
        offset_of!(ControlRequest, axis_name),
        offset_of!(ControlRequest, spec),
        size_of::<DesignSummary>(),
        offset_of!(DesignSummary, axis_index),
        offset_of!(DesignSummary, gain),
        offset_of!(DesignSummary, k_omega),
        offset_of!(DesignSummary, poles_im),
        size_of::<ControlResponse>(),
        offset_of!(ControlResponse, message),
        offset_of!(ControlResponse, design),
        control_kind::SET_FILTER,
        control_kind::GET_DESIGN,
        control_kind::RESET_AXIS,
        control_kind::RELOAD,
        CONTROL_ALL_AXES,
        CONTROL_BY_NAME,
        frame_flags::RETUNED,
        axis_status::RETUNED,
    );
    assert_eq!(got, want);
}

/// The Python example retunes an axis and reads its design back through the
/// official binding's request-response API.
#[test]
fn python_tune_sets_filter_and_gets_design_works() {
    if !python_with_iceoryx2() {
        return;
    }
    let instance = unique_instance("py-tune");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = serve(&instance, &["--axes", "4", "--duration", "60"]);
    wait_control(&instance);
    let out = Command::new("python3")
        .arg(root().join("examples/python/tune.py"))
        .args([
            "--instance",
            &instance,
            "--axis",
            "1",
            "--filter",
            "sslkf:p0=600,w=600,phi=30",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["design"]["spec"], "sslkf:p0=600,w=600,phi=30");
    assert_eq!(v["set"]["axes_changed"], 1);
    // The server agrees.
    let shown = tune(&instance, &["--axis", "1", "--show", "--json"]);
    let shown: serde_json::Value = serde_json::from_slice(&shown.stdout).unwrap();
    assert_eq!(shown["axes"][0]["g"], v["design"]["g"]);
}

/// A client that is not `tune` (the Python example, through the official
/// binding) sends `ff=`: the server refuses it with the reason and keeps the
/// running filter, where it used to drop ff= silently.
#[test]
fn python_tune_with_ff_is_refused_by_the_server_works() {
    if !python_with_iceoryx2() {
        return;
    }
    let instance = unique_instance("py-ff");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = serve(&instance, &["--axes", "2", "--duration", "60"]);
    wait_control(&instance);
    let before = tune(&instance, &["--axis", "1", "--show", "--json"]);
    let before: serde_json::Value = serde_json::from_slice(&before.stdout).unwrap();
    let out = Command::new("python3")
        .arg(root().join("examples/python/tune.py"))
        .args(["--instance", &instance, "--axis", "1"])
        .args(["--filter", "sslkf:p0=600,w=600,phi=30,ff=0.5"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("ff= is for `evaluate`'s simulation only"),
        "{err}"
    );
    assert!(err.contains("the running filter stays"), "{err}");
    let after = tune(&instance, &["--axis", "1", "--show", "--json"]);
    let after: serde_json::Value = serde_json::from_slice(&after.stdout).unwrap();
    assert_eq!(
        after["axes"][0]["spec"], before["axes"][0]["spec"],
        "{after}"
    );
    assert_eq!(after["axes"][0]["g"], before["axes"][0]["g"], "{after}");
}
