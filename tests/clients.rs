//! Client library tests: round trips against raw iceoryx2 ports, type and ABI
//! mismatches, reconnection across a SIGKILLed server, the C header layout,
//! Python clients, and the server end to end.

use std::f64::consts::TAU;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::ipc::abi::*;
use encoder_estimator::ipc::client::{ClientError, EstimateStream, SampleSource};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use iceoryx2::prelude::*;

use crate::util::{
    self as util, ChildGuard, InstanceCleanup, PATIENCE, Scratch, Stderr, python_with_iceoryx2,
    root, skip, unique_instance,
};

fn receive_samples(sub: &qos::SamplesSubscriber, n: usize) -> Vec<(SampleHeader, Vec<AxisSample>)> {
    let mut got = Vec::new();
    let deadline = Instant::now() + PATIENCE;
    while got.len() < n && Instant::now() < deadline {
        match sub.receive().unwrap() {
            Some(s) => got.push((*s.user_header(), s.payload().to_vec())),
            None => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    got
}

fn estimate(i: usize, marker: f64) -> AxisEstimate {
    AxisEstimate {
        position: marker,
        velocity: i as f32,
        acceleration: -(i as f32),
        status: 0,
        reserved: 0,
    }
}

/// A raw estimates publisher (what the server does), built with the same QoS helpers.
struct RawServer {
    publisher: qos::EstimatesPublisher,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    _samples: qos::SamplesService,
    samples_sub: qos::SamplesSubscriber,
    _estimates: qos::EstimatesService,
    _node: Node<ipc::Service>,
    output_sequence: u64,
}

impl RawServer {
    fn new(instance: &str, axes: usize) -> Self {
        let names = ServiceNames::new(instance).unwrap();
        let node = qos::create_node("test-server").unwrap();
        let estimates = qos::estimates_service(&node, &names).unwrap();
        let ready = qos::estimates_ready_service(&node, &names).unwrap();
        let samples = qos::samples_service(&node, &names).unwrap();
        Self {
            publisher: qos::estimates_publisher(&estimates, axes).unwrap(),
            notifier: qos::notifier(&ready).unwrap(),
            samples_sub: qos::samples_subscriber(&samples).unwrap(),
            _samples: samples,
            _estimates: estimates,
            _node: node,
            output_sequence: 0,
        }
    }

    fn publish(&mut self, header: EstimateHeader, estimates: &[AxisEstimate]) {
        let mut sample = self.publisher.loan_slice_uninit(estimates.len()).unwrap();
        *sample.user_header_mut() = header;
        sample.write_from_slice(estimates).send().unwrap();
        self.notifier.notify().unwrap();
        self.output_sequence += 1;
    }

    fn header(&self, axes: usize) -> EstimateHeader {
        EstimateHeader {
            sequence: self.output_sequence,
            output_sequence: self.output_sequence,
            axis_count: axes as u32,
            abi_version: ABI_VERSION,
            ..Default::default()
        }
    }
}

#[test]
fn sample_source_publish_reaches_raw_subscriber_works() {
    let instance = unique_instance("src-raw");
    let _cleanup = InstanceCleanup::new(&instance);
    let server = RawServer::new(&instance, 3);
    let mut sut = SampleSource::new(&instance, 3).unwrap();
    assert!(sut.server_connected());
    sut.set_next_sequence(41);

    let frames: Vec<Vec<AxisSample>> = (0..3)
        .map(|f| {
            (0..3)
                .map(|a| AxisSample {
                    count: f * 100 + a - 150,
                    expected_accel: a as f32 * 0.5,
                    ..Default::default()
                })
                .collect()
        })
        .collect();
    assert_eq!(sut.publish_slice(1_000, &frames[0]).unwrap(), 41);
    sut.reset();
    assert_eq!(sut.publish(2_000, |a| frames[1][a]).unwrap(), 42);
    assert_eq!(sut.publish_slice(3_000, &frames[2]).unwrap(), 43);

    let got = receive_samples(&server.samples_sub, 3);
    assert_eq!(got.len(), 3);
    for (i, (header, samples)) in got.iter().enumerate() {
        let expected = SampleHeader {
            sequence: 41 + i as u64,
            sample_time_ns: 1_000 * (i as u64 + 1),
            axis_count: 3,
            flags: if i == 1 { sample_flags::RESET } else { 0 },
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        assert_eq!(*header, expected);
        assert_eq!(samples, &frames[i]);
    }
}

#[test]
fn sample_source_publish_slice_with_wrong_length_fails() {
    let instance = unique_instance("src-len");
    let _cleanup = InstanceCleanup::new(&instance);
    let mut sut = SampleSource::new(&instance, 4).unwrap();
    let err = sut
        .publish_slice(0, &[AxisSample::default(); 3])
        .unwrap_err();
    assert_eq!(
        err,
        ClientError::WrongSliceLength {
            expected: 4,
            actual: 3
        }
    );
    assert_eq!(sut.next_sequence(), 0, "a refused frame takes no sequence");
}

#[test]
fn estimate_stream_receives_from_raw_publisher_works() {
    let instance = unique_instance("est-raw");
    let _cleanup = InstanceCleanup::new(&instance);
    let mut server = RawServer::new(&instance, 5);
    let mut sut = EstimateStream::new(&instance).unwrap().expect_axes(5);
    sut.wait_for_server(PATIENCE).unwrap();
    assert!(sut.try_next().unwrap().is_none());

    let estimates: Vec<_> = (0..5).map(|i| estimate(i, 1.5)).collect();
    let header = EstimateHeader {
        sample_time_ns: 7,
        publish_time_ns: 9,
        compute_ns: 2,
        flags: frame_flags::GAP,
        ..server.header(5)
    };
    server.publish(header, &estimates);
    let frame = sut.next_timeout(PATIENCE).unwrap().expect("a frame");
    assert_eq!(*frame.header(), header);
    assert_eq!(frame.estimates(), &estimates[..]);
    drop(frame);

    // Several queued frames: try_next gives the newest only.
    for _ in 0..3 {
        let h = server.header(5);
        server.publish(h, &estimates);
    }
    let mut copy = Vec::new();
    let newest = sut.try_next_into(&mut copy).unwrap().expect("a frame");
    assert_eq!(newest.output_sequence, 3);
    assert_eq!(copy, estimates);
    assert!(sut.try_next().unwrap().is_none());
    assert!(
        sut.next_timeout(Duration::from_millis(20))
            .unwrap()
            .is_none()
    );
    assert!(
        sut.poll_spin(Instant::now() + Duration::from_millis(5))
            .unwrap()
            .is_none()
    );
}

#[test]
fn estimate_stream_with_other_abi_version_or_axes_fails() {
    let instance = unique_instance("est-abi");
    let _cleanup = InstanceCleanup::new(&instance);
    let mut server = RawServer::new(&instance, 2);
    let mut sut = EstimateStream::new(&instance).unwrap().expect_axes(2);
    let estimates = [estimate(0, 0.0), estimate(1, 0.0)];

    let header = EstimateHeader {
        abi_version: ABI_VERSION + 1,
        ..server.header(2)
    };
    server.publish(header, &estimates);
    let err = sut.next_timeout(PATIENCE).unwrap_err();
    assert!(matches!(
        err,
        ClientError::AbiVersionMismatch {
            server: 3,
            client: ABI_VERSION,
            ..
        }
    ));
    assert!(
        err.to_string().contains("server speaks v3, this client v2"),
        "{err}"
    );

    server.publish(server.header(1), &estimates[..1]);
    let err = sut.next_timeout(PATIENCE).unwrap_err();
    assert_eq!(
        err,
        ClientError::AxisCountMismatch {
            server: 1,
            client: 2
        }
    );

    // A correct frame still comes through afterwards.
    server.publish(server.header(2), &estimates);
    assert!(sut.next_timeout(PATIENCE).unwrap().is_some());
}

/// A `SampleHeader` of an older ABI: same layout, older type name.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("EncoderEstimator.SampleHeader.v0")]
#[repr(C)]
struct SampleHeaderV0 {
    sequence: u64,
    sample_time_ns: u64,
    axis_count: u32,
    flags: u32,
    abi_version: u32,
    reserved: u32,
}

/// An `AxisSample` of another size (same type name).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("EncoderEstimator.AxisSample.v2")]
#[repr(C)]
struct AxisSampleWide {
    count: i64,
    expected_accel: f64,
}

fn raw_samples_builder(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> iceoryx2::service::builder::publish_subscribe::Builder<[AxisSample], (), ipc::Service> {
    node.service_builder(&ServiceName::new(&names.samples).unwrap())
        .publish_subscribe::<[AxisSample]>()
}

#[test]
fn open_with_foreign_layout_fails_and_service_stays_usable() {
    let instance = unique_instance("types");
    let _cleanup = InstanceCleanup::new(&instance);
    let names = ServiceNames::new(&instance).unwrap();
    let node = qos::create_node("test-foreign").unwrap();

    // The foreign process came first: our client names the mismatch.
    {
        let _old = raw_samples_builder(&node, &names)
            .user_header::<SampleHeaderV0>()
            .open_or_create()
            .unwrap();
        let err = SampleSource::new(&instance, 2).unwrap_err();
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

    // Our client came first: every foreign opener is refused, ours keeps working.
    let server = RawServer::new(&instance, 2);
    let mut sut = SampleSource::new(&instance, 2).unwrap();
    let wrong_header = raw_samples_builder(&node, &names)
        .user_header::<EstimateHeader>()
        .open_or_create();
    let old_abi = raw_samples_builder(&node, &names)
        .user_header::<SampleHeaderV0>()
        .open_or_create();
    let wrong_payload = node
        .service_builder(&ServiceName::new(&names.samples).unwrap())
        .publish_subscribe::<[AxisSampleWide]>()
        .user_header::<SampleHeader>()
        .open_or_create();
    let no_header = raw_samples_builder(&node, &names).open_or_create();
    for (what, result) in [
        ("wrong header", wrong_header.map(|_| ())),
        ("old ABI", old_abi.map(|_| ())),
        ("wrong payload", wrong_payload.map(|_| ())),
        ("no header", no_header.map(|_| ())),
    ] {
        let err = result.expect_err(what);
        assert!(
            format!("{err:?}").contains("IncompatibleTypes"),
            "{what}: {err:?}"
        );
    }
    sut.publish(5, |i| AxisSample {
        count: i as i32,
        expected_accel: 0.0,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(receive_samples(&server.samples_sub, 1).len(), 1);
}

/// Env var that turns [`fake_server_child`] into a fake server for that instance.
const FAKE_SERVER_ENV: &str = "ENCODER_ESTIMATOR_TEST_FAKE_SERVER";

/// Not a test: the body of the child process of
/// `clients_survive_server_sigkill_works`. Publishes estimates every ms with
/// `position` = its PID and `velocity` = the newest axis-0 count it received.
#[test]
#[ignore = "helper process for clients_survive_server_sigkill_works"]
fn fake_server_child() {
    let Ok(instance) = std::env::var(FAKE_SERVER_ENV) else {
        return;
    };
    encoder_estimator::ipc::client::cleanup_dead_nodes();
    let mut server = RawServer::new(&instance, 1);
    let pid = f64::from(std::process::id());
    let mut last_count = 0;
    let stop = Instant::now() + Duration::from_secs(60);
    while Instant::now() < stop {
        while let Some(s) = server.samples_sub.receive().unwrap() {
            last_count = s.payload()[0].count;
        }
        let mut e = estimate(0, pid);
        e.velocity = last_count as f32;
        server.publish(server.header(1), &[e]);
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn spawn_fake_server(instance: &str) -> ChildGuard {
    ChildGuard::spawn(
        Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "clients::fake_server_child",
                "--ignored",
                "--test-threads=1",
            ])
            .env(FAKE_SERVER_ENV, instance)
            .stdout(Stdio::null()),
    )
    .unwrap()
}

/// Waits for a frame from the fake server with PID `pid` echoing `count`.
fn wait_for_echo(
    sut: &mut EstimateStream,
    source: &mut SampleSource,
    pid: u32,
    count: i32,
) -> bool {
    let deadline = Instant::now() + PATIENCE;
    while Instant::now() < deadline {
        source
            .publish(0, |_| AxisSample {
                count,
                expected_accel: 0.0,
                ..Default::default()
            })
            .unwrap();
        if let Some(f) = sut.next_timeout(Duration::from_millis(50)).unwrap() {
            let e = f.estimates()[0];
            if e.position == f64::from(pid) && e.velocity == count as f32 {
                return true;
            }
        }
    }
    false
}

#[test]
fn clients_survive_server_sigkill_works() {
    let instance = unique_instance("restart");
    let _cleanup = InstanceCleanup::new(&instance);
    let mut source = SampleSource::new(&instance, 1).unwrap();
    let mut sut = EstimateStream::new(&instance).unwrap();

    let mut first = spawn_fake_server(&instance);
    assert!(
        wait_for_echo(&mut sut, &mut source, first.id(), 11),
        "first server"
    );
    first.kill(); // SIGKILL: its ports and shared memory stay behind as stale

    let second = spawn_fake_server(&instance);
    assert!(
        wait_for_echo(&mut sut, &mut source, second.id(), 22),
        "the same SampleSource and EstimateStream reach the restarted server"
    );
}

/// The C program printing the layout of `include/encoder_estimator.h`.
const C_LAYOUT_PROGRAM: &str = r#"
#include <stdio.h>
#include <stddef.h>
#include "encoder_estimator.h"
#define F(T, f) printf(#T "." #f " %zu %zu\n", offsetof(T, f), sizeof(((T *)0)->f));
#define S(T) printf(#T " %zu %zu\n", sizeof(T), _Alignof(T));
int main(void) {
  S(EE_SampleHeader) F(EE_SampleHeader, sequence) F(EE_SampleHeader, sample_time_ns)
  F(EE_SampleHeader, axis_count) F(EE_SampleHeader, flags) F(EE_SampleHeader, abi_version)
  F(EE_SampleHeader, reserved)
  S(EE_AxisSample) F(EE_AxisSample, count) F(EE_AxisSample, expected_accel)
  F(EE_AxisSample, edge_age_ns) F(EE_AxisSample, reserved)
  S(EE_EstimateHeader) F(EE_EstimateHeader, sequence) F(EE_EstimateHeader, sample_time_ns)
  F(EE_EstimateHeader, receive_time_ns) F(EE_EstimateHeader, publish_time_ns)
  F(EE_EstimateHeader, output_sequence) F(EE_EstimateHeader, compute_ns) F(EE_EstimateHeader, flags)
  F(EE_EstimateHeader, axis_count) F(EE_EstimateHeader, abi_version)
  S(EE_AxisEstimate) F(EE_AxisEstimate, position) F(EE_AxisEstimate, velocity)
  F(EE_AxisEstimate, acceleration) F(EE_AxisEstimate, status) F(EE_AxisEstimate, reserved)
  S(EE_LoopStats)
  F(EE_LoopStats, abi_version) F(EE_LoopStats, axis_count) F(EE_LoopStats, budget_ns)
  F(EE_LoopStats, uptime_ns) F(EE_LoopStats, frames) F(EE_LoopStats, published)
  F(EE_LoopStats, misses) F(EE_LoopStats, lost) F(EE_LoopStats, duplicates)
  F(EE_LoopStats, rejected) F(EE_LoopStats, restarts) F(EE_LoopStats, count_jumps)
  F(EE_LoopStats, invalid_inputs) F(EE_LoopStats, stale_events) F(EE_LoopStats, interval_frames)
  F(EE_LoopStats, e2e_p50_ns) F(EE_LoopStats, e2e_p99_ns) F(EE_LoopStats, e2e_p999_ns)
  F(EE_LoopStats, e2e_max_ns) F(EE_LoopStats, compute_p50_ns) F(EE_LoopStats, compute_p99_ns)
  F(EE_LoopStats, compute_p999_ns) F(EE_LoopStats, compute_max_ns)
  F(EE_LoopStats, foreign_frames) F(EE_LoopStats, report_errors)
  printf("ABI_VERSION %u\n", (unsigned)EE_ABI_VERSION);
  printf("SAMPLE_RESET %u\n", (unsigned)EE_SAMPLE_RESET);
  printf("EDGE_AGE_UNKNOWN %u\n", (unsigned)EE_EDGE_AGE_UNKNOWN);
  printf("FRAME_LATE %u\nFRAME_GAP %u\nFRAME_REINIT %u\nFRAME_STALE %u\nFRAME_REJECTED %u\n",
         (unsigned)EE_FRAME_LATE, (unsigned)EE_FRAME_GAP, (unsigned)EE_FRAME_REINIT,
         (unsigned)EE_FRAME_STALE, (unsigned)EE_FRAME_REJECTED);
  printf("AXIS_STALE %u\nAXIS_COUNT_JUMP %u\nAXIS_SATURATED %u\nAXIS_INVALID_INPUT %u\nAXIS_GAP %u\nAXIS_REINIT %u\n",
         (unsigned)EE_AXIS_STALE, (unsigned)EE_AXIS_COUNT_JUMP, (unsigned)EE_AXIS_SATURATED,
         (unsigned)EE_AXIS_INVALID_INPUT, (unsigned)EE_AXIS_GAP, (unsigned)EE_AXIS_REINIT);
  printf("TN_SampleHeader %s\nTN_AxisSample %s\nTN_EstimateHeader %s\nTN_AxisEstimate %s\nTN_LoopStats %s\n",
         EE_SAMPLE_HEADER_TYPE_NAME, EE_AXIS_SAMPLE_TYPE_NAME, EE_ESTIMATE_HEADER_TYPE_NAME,
         EE_AXIS_ESTIMATE_TYPE_NAME, EE_LOOP_STATS_TYPE_NAME);
  return 0;
}
"#;

/// What the C program must print, from the Rust types.
fn rust_layout() -> String {
    use core::mem::{align_of, offset_of, size_of};
    let mut out = String::new();
    macro_rules! s {
        ($t:ty, $c:literal) => {
            out += &format!("{} {} {}\n", $c, size_of::<$t>(), align_of::<$t>());
        };
    }
    macro_rules! f {
        ($t:ident, $c:literal, $($f:ident),+) => {$(
            let x = $t::default();
            out += &format!("{}.{} {} {}\n", $c, stringify!($f), offset_of!($t, $f), size_of_val(&x.$f));
        )+};
    }
    s!(SampleHeader, "EE_SampleHeader");
    f!(
        SampleHeader,
        "EE_SampleHeader",
        sequence,
        sample_time_ns,
        axis_count,
        flags,
        abi_version,
        reserved
    );
    s!(AxisSample, "EE_AxisSample");
    f!(
        AxisSample,
        "EE_AxisSample",
        count,
        expected_accel,
        edge_age_ns,
        reserved
    );
    s!(EstimateHeader, "EE_EstimateHeader");
    f!(
        EstimateHeader,
        "EE_EstimateHeader",
        sequence,
        sample_time_ns,
        receive_time_ns,
        publish_time_ns,
        output_sequence,
        compute_ns,
        flags,
        axis_count,
        abi_version
    );
    s!(AxisEstimate, "EE_AxisEstimate");
    f!(
        AxisEstimate,
        "EE_AxisEstimate",
        position,
        velocity,
        acceleration,
        status,
        reserved
    );
    s!(LoopStats, "EE_LoopStats");
    f!(
        LoopStats,
        "EE_LoopStats",
        abi_version,
        axis_count,
        budget_ns,
        uptime_ns,
        frames,
        published,
        misses,
        lost,
        duplicates,
        rejected,
        restarts,
        count_jumps,
        invalid_inputs,
        stale_events,
        interval_frames,
        e2e_p50_ns,
        e2e_p99_ns,
        e2e_p999_ns,
        e2e_max_ns,
        compute_p50_ns,
        compute_p99_ns,
        compute_p999_ns,
        compute_max_ns,
        foreign_frames,
        report_errors
    );
    out += &format!(
        "ABI_VERSION {ABI_VERSION}\nSAMPLE_RESET {}\nEDGE_AGE_UNKNOWN {EDGE_AGE_UNKNOWN}\n",
        sample_flags::RESET
    );
    use frame_flags as ff;
    out += &format!(
        "FRAME_LATE {}\nFRAME_GAP {}\nFRAME_REINIT {}\nFRAME_STALE {}\nFRAME_REJECTED {}\n",
        ff::LATE,
        ff::GAP,
        ff::REINIT,
        ff::STALE,
        ff::REJECTED
    );
    use axis_status as a;
    out += &format!(
        "AXIS_STALE {}\nAXIS_COUNT_JUMP {}\nAXIS_SATURATED {}\nAXIS_INVALID_INPUT {}\nAXIS_GAP {}\nAXIS_REINIT {}\n",
        a::STALE,
        a::COUNT_JUMP,
        a::SATURATED,
        a::INVALID_INPUT,
        a::GAP,
        a::REINIT
    );
    out += &format!(
        "TN_SampleHeader {SAMPLE_HEADER_TYPE_NAME}\nTN_AxisSample {AXIS_SAMPLE_TYPE_NAME}\nTN_EstimateHeader {ESTIMATE_HEADER_TYPE_NAME}\nTN_AxisEstimate {AXIS_ESTIMATE_TYPE_NAME}\nTN_LoopStats {LOOP_STATS_TYPE_NAME}\n"
    );
    out
}

#[test]
fn c_header_layout_matches_rust() {
    if Command::new("cc").arg("--version").output().is_err() {
        skip("no C compiler `cc` on PATH");
        return;
    }
    let dir = Scratch::new("c-layout");
    let source = dir.join("layout.c");
    std::fs::write(&source, C_LAYOUT_PROGRAM).unwrap();
    let exe = dir.join("layout");
    for (compiler, std) in [("cc", "-std=c11"), ("c++", "-std=c++11")] {
        if compiler == "c++" && Command::new("c++").arg("--version").output().is_err() {
            skip("no C++ compiler `c++`: the header was checked as C only");
            continue;
        }
        let mut cmd = Command::new(compiler);
        if compiler == "c++" {
            // Compile the header alone as C++ (static_assert path); the C program uses C11 _Alignof.
            let cpp = dir.join("check.cpp");
            std::fs::write(
                &cpp,
                "#include \"encoder_estimator.h\"\nint main() { return 0; }\n",
            )
            .unwrap();
            cmd.arg(&cpp);
        } else {
            cmd.arg(&source);
        }
        let out = cmd
            .args([std, "-Wall", "-Wextra", "-Werror", "-pedantic", "-I"])
            .arg(root().join("include"))
            .arg("-o")
            .arg(&exe)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{compiler}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        if compiler == "cc" {
            let run = Command::new(&exe).output().unwrap();
            assert!(run.status.success());
            let c = String::from_utf8(run.stdout).unwrap();
            let rust = rust_layout();
            for (c_line, rust_line) in c.lines().zip(rust.lines()) {
                assert_eq!(c_line, rust_line);
            }
            assert_eq!(c.lines().count(), rust.lines().count());
        }
    }
}

/// Runs `examples/python/<script>` with `args`; `None` (skipped) without python3 + iceoryx2.
fn python(script: &str, args: &[&str]) -> Option<ChildGuard> {
    if !python_with_iceoryx2() {
        return None;
    }
    let guard = ChildGuard::spawn(
        Command::new("python3")
            .arg(root().join("examples/python").join(script))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    Some(guard)
}

fn python_output(guard: ChildGuard) -> (bool, String) {
    let out = guard.wait_with_output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[test]
fn python_subscriber_reports_json_from_raw_publisher_works() {
    let instance = unique_instance("py-json");
    let _cleanup = InstanceCleanup::new(&instance);
    let mut server = RawServer::new(&instance, 3);
    let estimates: Vec<_> = (0..3).map(|i| estimate(i + 7, 0.0)).collect();
    let Some(child) = python(
        "subscriber.py",
        &[
            "--instance",
            &instance,
            "--frames",
            "20",
            "--timeout",
            "20",
            "--json",
        ],
    ) else {
        return;
    };
    let pid = child.id();
    let waiter = std::thread::spawn(move || python_output(child));
    let deadline = Instant::now() + PATIENCE;
    while !waiter.is_finished() && Instant::now() < deadline {
        server.publish(server.header(3), &estimates);
        std::thread::sleep(Duration::from_millis(2));
    }
    let (ok, text) = waiter.join().unwrap();
    assert!(ok, "python subscriber (pid {pid}): {text}");
    let json: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(json["frames"], 20, "{text}");
    assert_eq!(json["axis_count"], 3, "{text}");
    assert_eq!(json["axis0_velocity"], 7.0, "{text}");
    assert!(json["last_sequence"].as_u64().unwrap() >= 19, "{text}");
}

#[test]
fn python_publisher_reaches_raw_subscriber_works() {
    let instance = unique_instance("py-pub");
    let _cleanup = InstanceCleanup::new(&instance);
    let server = RawServer::new(&instance, 4);
    let Some(child) = python(
        "publisher.py",
        &[
            "--instance",
            &instance,
            "--axes",
            "4",
            "--frames",
            "200",
            "--period-us",
            "1000",
        ],
    ) else {
        return;
    };
    let got = receive_samples(&server.samples_sub, 100);
    let (ok, text) = python_output(child);
    assert!(ok, "{text}");
    assert!(got.len() >= 100, "got {} frames", got.len());
    for (header, samples) in &got {
        assert_eq!(header.axis_count, 4);
        assert_eq!(header.abi_version, ABI_VERSION);
        assert_eq!(samples.len(), 4, "slice length in elements, not bytes");
        // 300 r/min, 1 ms, 8192 counts/rev: floor(θ·8192/2π) at frame `sequence`.
        let theta = 300.0 / 60.0 * TAU * header.sequence as f64 * 1e-3;
        let count = (theta * 8192.0 / TAU).floor() as i32;
        assert!(
            samples.iter().all(|s| s.count == count),
            "{header:?} {samples:?}"
        );
    }
}

// ---- End to end with the real server (issue 5) ----

/// Starts `encoder-estimator serve` on `instance`.
fn serve(instance: &str, axes: usize, extra: &[&str]) -> ChildGuard {
    let axes = axes.to_string();
    let args = [&["--axes", &axes, "--priority", "0"][..], extra].concat();
    util::serve(instance, &args, Stderr::Inherit)
}

/// Publishes `rpm` on every axis at 150 µs for `duration` with `source`; returns the true ω, rad/s.
fn publish_constant_speed(source: &mut SampleSource, rpm: f64, duration: Duration) -> f64 {
    let omega = rpm / 60.0 * TAU;
    let period = Duration::from_micros(150);
    let start = Instant::now();
    let mut k = 0u32;
    while start.elapsed() < duration {
        let next = start + period * k;
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let theta = omega * 150e-6 * f64::from(k);
        let count = (theta * 8192.0 / TAU).floor() as i32;
        source
            .publish(u64::from(k) * 150_000, |_| AxisSample {
                count,
                expected_accel: 0.0,
                ..Default::default()
            })
            .unwrap();
        k += 1;
    }
    omega
}

#[test]
fn serve_tracks_rust_publisher_speed() {
    let instance = unique_instance("serve-speed");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = serve(&instance, 8, &["--wait", "event", "--duration", "30"]);
    let mut source = SampleSource::new(&instance, 8).unwrap();
    let mut sut = EstimateStream::new(&instance).unwrap().expect_axes(8);
    sut.wait_for_server(PATIENCE).unwrap();
    let omega = publish_constant_speed(&mut source, 300.0, Duration::from_millis(500));
    // Collect what arrived; the last frame answers (one of) the last samples.
    let mut last = Vec::new();
    while let Some(frame) = sut.next_timeout(Duration::from_millis(200)).unwrap() {
        frame.copy_into(&mut last);
    }
    assert_eq!(last.len(), 8, "no estimates received");
    for (axis, e) in last.iter().enumerate() {
        // Bound: 1 rad/s ≈ 0.03 % of 31.4 rad/s after 0.5 s (≈ 3300 periods) of constant speed.
        assert!(
            (f64::from(e.velocity) - omega).abs() < 1.0,
            "axis {axis}: {} rad/s, true {omega} rad/s",
            e.velocity
        );
    }
}

#[test]
fn python_subscriber_receives_from_server() {
    if !python_with_iceoryx2() {
        return;
    }
    let instance = unique_instance("serve-pysub");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = serve(&instance, 8, &["--wait", "event", "--duration", "30"]);
    let mut source = SampleSource::new(&instance, 8).unwrap();
    let child = python(
        "subscriber.py",
        &[
            "--instance",
            &instance,
            "--frames",
            "50",
            "--timeout",
            "20",
            "--json",
        ],
    )
    .unwrap();
    let waiter = std::thread::spawn(move || python_output(child));
    let deadline = Instant::now() + PATIENCE;
    while !waiter.is_finished() && Instant::now() < deadline {
        publish_constant_speed(&mut source, 300.0, Duration::from_millis(20));
    }
    let (ok, text) = waiter.join().unwrap();
    assert!(ok, "{text}");
    let json: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(json["frames"], 50, "{text}");
    assert_eq!(json["axis_count"], 8, "{text}");
}

#[test]
fn python_publisher_feeds_server() {
    if !python_with_iceoryx2() {
        return;
    }
    let instance = unique_instance("serve-pypub");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = serve(&instance, 8, &["--wait", "event", "--duration", "30"]);
    let mut sut = EstimateStream::new(&instance).unwrap().expect_axes(8);
    sut.wait_for_server(PATIENCE).unwrap();
    let child = python(
        "publisher.py",
        &[
            "--instance",
            &instance,
            "--axes",
            "8",
            "--frames",
            "4000",
            "--speed-rpm",
            "300",
        ],
    )
    .unwrap();
    let waiter = std::thread::spawn(move || python_output(child));
    let mut frames = 0;
    let mut last = Vec::new();
    while !waiter.is_finished() || frames == 0 {
        if let Some(frame) = sut.next_timeout(Duration::from_millis(200)).unwrap() {
            frames += 1;
            frame.copy_into(&mut last);
        } else if waiter.is_finished() {
            break;
        }
    }
    let (ok, text) = waiter.join().unwrap();
    assert!(ok, "{text}");
    assert!(frames > 0, "no estimates from the python-fed server");
    // Python pacing is coarse: the frames carry a 150 µs period regardless of
    // when they were sent, so the estimate still converges to 300 r/min.
    let omega = 300.0 / 60.0 * TAU;
    assert!(
        (f64::from(last[0].velocity) - omega).abs() < 1.0,
        "{last:?}"
    );
}

/// The QoS numbers exist in three languages; `qos::CONTRACT` is the truth and
/// the C header and the Python module must say exactly the same, no more, no less.
#[test]
fn qos_contract_is_the_same_in_c_and_python_works() {
    let contract: std::collections::BTreeMap<String, usize> = qos::CONTRACT
        .iter()
        .map(|&(k, v)| (k.to_owned(), v))
        .collect();
    let header = std::fs::read_to_string(root().join("include/encoder_estimator.h")).unwrap();
    let c: std::collections::BTreeMap<String, usize> = header
        .lines()
        .filter_map(|l| l.trim().strip_prefix("#define EE_QOS_"))
        .map(|l| {
            let (k, v) = l.split_once(' ').expect("#define EE_QOS_NAME VALUE");
            (k.to_owned(), v.trim().parse().expect("a number"))
        })
        .collect();
    assert_eq!(c, contract, "include/encoder_estimator.h vs src/ipc/qos.rs");
    let python =
        std::fs::read_to_string(root().join("examples/python/encoder_estimator_abi.py")).unwrap();
    let py: std::collections::BTreeMap<String, usize> = python
        .lines()
        .filter_map(|l| {
            let (k, v) = l.split_once(" = ")?;
            let v = v.split('#').next()?.trim();
            contract.contains_key(k).then_some(())?;
            let v = match v {
                "True" => 1,
                "False" => 0,
                n => n.parse().expect("a number"),
            };
            Some((k.to_owned(), v))
        })
        .collect();
    assert_eq!(
        py, contract,
        "examples/python/encoder_estimator_abi.py vs src/ipc/qos.rs"
    );
}
