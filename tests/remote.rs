//! Two hosts for real, through the iceoryx2 zenoh tunnel (docs/remote.md).
//!
//! Host A is this machine as it is: `serve` and `source` of a unique instance
//! and one `iox2-link-tunnel-zenoh`. Host B is a private mount namespace
//! (`unshare -m`) with its own tmpfs on `/dev/shm` and `/tmp/iceoryx2` (the
//! two places iceoryx2 keeps its files), so it shares no iceoryx2 file with host A — only the loopback network, over which the two
//! tunnels talk zenoh on ports this test picks. On host B, `monitor --all
//! --json`, `monitor --instance X --json`, an `EstimateStream` (this test
//! binary in its helper mode, [`host_b_estimate_stream`]) and, when Python with
//! iceoryx2 is there, `examples/python/subscriber.py` must receive host A's
//! stats and estimates: the right instance, the right axis count, and speeds
//! that match the source's constant-speed profile.
//!
//! Every process is a [`ChildGuard`] (SIGKILL by PID): both tunnels, and every
//! process in host B, which is started so that its PID is the program's own
//! (`unshare` and `sh` exec the tunnel; `nsenter` execs the others). Host B's
//! tmpfs goes with its namespace when its last process is gone; host A's
//! iceoryx2 files of the instance are removed by [`InstanceCleanup`] and
//! checked to be gone. Only what must be hidden is: the rest of the file
//! system, `/tmp` included, is host B's too, so the test works wherever the
//! checkout lies (`/tmp`, `/var/tmp`, `/work`); the zenoh configs are in
//! cargo's target tmpdir, the binaries in `target/`.
//!
//! Needs root (mount namespaces), `unshare`/`nsenter` and the tunnel binary
//! (`.ci/install-iox2`); skips without them outside CI. Two tests without the
//! tunnel run everywhere: subscribers open services created with iceoryx2's
//! defaults (as the tunnel creates them), and create them with the whole
//! contract when they come first.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use encoder_estimator::ipc::abi::{ABI_VERSION, AxisEstimate, EstimateHeader, LoopStats};
use encoder_estimator::ipc::client::{ClientError, EstimateStream, StatsStream, monotonic_now_ns};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern;

use crate::util::{
    ChildGuard, InstanceCleanup, PATIENCE, Scratch, bin, is_root, python_with_iceoryx2, root, skip,
    unique_instance,
};

/// The tunnel's binary (crate `iceoryx2-integrations-zenoh-link-tunnel-cli`).
const TUNNEL: &str = "iox2-link-tunnel-zenoh";

/// Axes of the test's server.
const AXES: usize = 8;
/// The source's constant speed, r/min; axis i runs at (1 + i/axes) × it.
const SPEED_RPM: f64 = 600.0;

/// `name` on `PATH`, or in cargo's bin directory (where `cargo install` puts it).
fn find_program(name: &str) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).collect())
        .unwrap_or_default();
    if let Some(home) = std::env::var_os("CARGO_HOME") {
        dirs.push(PathBuf::from(home).join("bin"));
    }
    if let Some(home) = std::env::var_os("HOME") {
        dirs.push(PathBuf::from(home).join(".cargo/bin"));
    }
    dirs.into_iter().map(|d| d.join(name)).find(|p| p.is_file())
}

/// Two distinct free loopback TCP ports (both held until both are chosen).
fn free_ports() -> (u16, u16) {
    let a = TcpListener::bind("127.0.0.1:0").unwrap();
    let b = TcpListener::bind("127.0.0.1:0").unwrap();
    (
        a.local_addr().unwrap().port(),
        b.local_addr().unwrap().port(),
    )
}

/// A zenoh peer config with explicit endpoints and no multicast scouting.
fn zenoh_config(dir: &Path, name: &str, listen: u16, connect: Option<u16>) -> PathBuf {
    let connect = connect.map_or(String::new(), |p| {
        format!(r#"connect: {{ endpoints: ["tcp/127.0.0.1:{p}"] }},"#)
    });
    let text = format!(
        "{{\n  mode: \"peer\",\n  listen: {{ endpoints: [\"tcp/127.0.0.1:{listen}\"] }},\n  {connect}\n  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},\n}}\n"
    );
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// The tunnel's arguments: the zenoh config, only this instance's services
/// (so the tunnel never touches another test's), polling every millisecond.
fn tunnel_args(config: &Path, instance: &str) -> Vec<String> {
    vec![
        "--zenoh-config".into(),
        config.display().to_string(),
        "--allow".into(),
        format!("encoder-estimator/{instance}/*"),
        "--poll".into(),
        "1".into(),
    ]
}

/// Host B: a mount namespace with its own `/dev/shm` and `/tmp/iceoryx2`, held by its
/// tunnel (the namespace's first process).
struct HostB {
    tunnel: ChildGuard,
}

impl HostB {
    /// Starts the tunnel in a new mount namespace; returns once it runs there.
    fn start(tunnel: &Path, args: &[String]) -> Self {
        let guard = ChildGuard::spawn(
            Command::new("unshare")
                .args(["-m", "--propagation", "private", "sh", "-c"])
                .arg(
                    "mkdir -p /tmp/iceoryx2 && mount -t tmpfs tmpfs /dev/shm && mount -t tmpfs tmpfs /tmp/iceoryx2 && exec \"$0\" \"$@\"",
                )
                .arg(tunnel)
                .args(args)
                // Nobody reads its log: a pipe would fill and stall it.
                .stdout(Stdio::null())
                .stderr(Stdio::null()),
        )
        .expect("unshare");
        let pid = guard.id();
        // `unshare` and `sh` exec: once the PID runs the tunnel, both mounts are done.
        let deadline = Instant::now() + PATIENCE;
        while std::fs::read_link(format!("/proc/{pid}/exe"))
            .ok()
            .as_deref()
            != Some(tunnel)
        {
            assert!(Instant::now() < deadline, "host B's tunnel did not start");
            std::thread::sleep(Duration::from_millis(10));
        }
        let sut = Self { tunnel: guard };
        assert_ne!(
            std::fs::read_link(format!("/proc/{pid}/ns/mnt")).unwrap(),
            std::fs::read_link("/proc/self/ns/mnt").unwrap(),
            "host B has its own mount namespace"
        );
        sut
    }

    /// `program` run inside host B (`nsenter` execs it: the PID is the program's).
    fn command(&self, program: &Path) -> Command {
        let mut c = Command::new("nsenter");
        c.arg("-t")
            .arg(self.tunnel.id().to_string())
            .args(["-m", "--"])
            .arg(program);
        c
    }
}

/// Runs to completion (killed and reported after [`PATIENCE`]), keeping stdout and stderr.
fn output_of(command: &mut Command) -> Output {
    let mut guard =
        ChildGuard::spawn(command.stdout(Stdio::piped()).stderr(Stdio::piped())).unwrap();
    let deadline = Instant::now() + PATIENCE;
    // Outputs here are a few lines: the pipes never fill while we poll.
    while guard.0.as_mut().unwrap().try_wait().unwrap().is_none() {
        if Instant::now() >= deadline {
            guard.kill();
            panic!("{command:?} hung");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    guard.wait_with_output().unwrap()
}

fn json_lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect()
}

/// The speed the source gives axis `axis`, rad/s (its `constant` profile).
fn expected_speed(axis: usize) -> f64 {
    SPEED_RPM * 2.0 * std::f64::consts::PI / 60.0 * (1.0 + axis as f64 / AXES as f64)
}

#[test]
fn remote_host_receives_stats_and_estimates_through_the_zenoh_tunnel_works() {
    if !is_root() {
        return skip("the two-host test needs root (mount namespaces)");
    }
    for tool in ["unshare", "nsenter"] {
        if find_program(tool).is_none() {
            return skip(&format!("`{tool}` not found (util-linux)"));
        }
    }
    let Some(tunnel) = find_program(TUNNEL) else {
        return skip(&format!("`{TUNNEL}` not found (run .ci/install-iox2)"));
    };
    let instance = unique_instance("remote");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::at(PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(&instance));
    std::fs::create_dir_all(&*dir).unwrap();
    let (port_a, port_b) = free_ports();

    // ---- host A: server, source, tunnel ----
    let axes = AXES.to_string();
    let _server = ChildGuard::spawn(
        Command::new(bin())
            .args(["serve", "--instance", &instance, "--axes", &axes])
            .args([
                "--period-us",
                "1000",
                "--wait",
                "event",
                "--duration",
                "120",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();
    EstimateStream::new(&instance)
        .unwrap()
        .wait_for_server(PATIENCE)
        .unwrap();
    let _source = ChildGuard::spawn(
        Command::new(bin())
            .args(["source", "--instance", &instance, "--axes", &axes])
            .args(["--period-us", "1000", "--profile", "constant"])
            .args(["--speed-rpm", &SPEED_RPM.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();
    // The server's stats reporter creates `stats` a moment after the others.
    let deadline = Instant::now() + PATIENCE;
    let mut hashes_on_a = _cleanup.service_hashes();
    while hashes_on_a.len() < 5 {
        assert!(
            Instant::now() < deadline,
            "the instance's five services on host A"
        );
        std::thread::sleep(Duration::from_millis(10));
        hashes_on_a = _cleanup.service_hashes();
    }
    let config_a = zenoh_config(&dir, "zenoh-a.json5", port_a, None);
    let _tunnel_a = ChildGuard::spawn(
        Command::new(&tunnel)
            .args(tunnel_args(&config_a, &instance))
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();

    // ---- host B: its tunnel, then the clients ----
    let config_b = zenoh_config(&dir, "zenoh-b.json5", port_b, Some(port_a));
    let host_b = HostB::start(&tunnel, &tunnel_args(&config_b, &instance));

    // monitor --all first: it opens only services it sees listed, i.e. the
    // ones host B's tunnel created (with iceoryx2's default QoS).
    let all = output_of(host_b.command(&bin()).args([
        "monitor",
        "--all",
        "--json",
        "--count",
        "3",
        "--timeout",
        "30",
    ]));
    assert!(
        all.status.success(),
        "monitor --all: {}",
        String::from_utf8_lossy(&all.stderr)
    );
    let all = json_lines(&all);
    let ours: Vec<_> = all
        .iter()
        .filter(|l| l["instance"] == instance.as_str())
        .collect();
    assert_eq!(ours.len(), 3, "one line per round for {instance}: {all:?}");
    assert!(
        ours.iter().any(|l| l["axes"].as_u64() == Some(AXES as u64)),
        "host A's stats reached host B: {ours:?}"
    );
    assert_eq!(
        all.len(),
        ours.len(),
        "host B sees only the tunnelled instance: {all:?}"
    );

    let monitor = output_of(host_b.command(&bin()).args([
        "monitor",
        "--instance",
        &instance,
        "--json",
        "--count",
        "2",
        "--timeout",
        "30",
    ]));
    assert!(
        monitor.status.success(),
        "monitor: {}",
        String::from_utf8_lossy(&monitor.stderr)
    );
    let lines = json_lines(&monitor);
    assert_eq!(lines.len(), 2, "{lines:?}");
    assert_eq!(lines[1]["axes"].as_u64(), Some(AXES as u64));
    assert!(lines[1]["frames"].as_u64().unwrap() > lines[0]["frames"].as_u64().unwrap());

    let exe = std::env::current_exe().unwrap();
    let stream = output_of(
        host_b
            .command(&exe)
            .args(["--exact", "remote::host_b_estimate_stream", "--ignored"])
            .args(["--nocapture", "--test-threads", "1"])
            .env("EE_REMOTE_INSTANCE", &instance)
            .env("EE_REMOTE_AXES", &axes)
            .env("EE_REMOTE_FRAMES", "200"),
    );
    let text = String::from_utf8_lossy(&stream.stdout);
    assert!(
        stream.status.success(),
        "helper: {text}\n{}",
        String::from_utf8_lossy(&stream.stderr)
    );
    let result: serde_json::Value = text
        .lines()
        .find_map(|l| l.split_once("REMOTE_RESULT ").map(|(_, json)| json))
        .map(|l| serde_json::from_str(l).unwrap())
        .unwrap_or_else(|| panic!("no REMOTE_RESULT in {text}"));
    assert_ne!(
        result["max_publishers"].as_u64(),
        Some(qos::MAX_PUBLISHERS as u64),
        "host B's estimates service was created by the tunnel, not with our QoS: {result}"
    );
    assert!(result["frames"].as_u64().unwrap() >= 200, "{result}");
    assert_eq!(result["axis_count"].as_u64(), Some(AXES as u64));
    let velocities = result["velocities"].as_array().unwrap();
    assert_eq!(velocities.len(), AXES);
    for (axis, v) in velocities.iter().enumerate() {
        let v = v.as_f64().unwrap();
        let expected = expected_speed(axis);
        assert!(
            (v - expected).abs() < 0.02 * expected,
            "axis {axis}: {v} rad/s at host B, the source runs it at {expected} rad/s"
        );
    }

    if python_with_iceoryx2() {
        let py = output_of(
            host_b
                .command(Path::new("python3"))
                .arg(root().join("examples/python/subscriber.py"))
                .args([
                    "--instance",
                    &instance,
                    "--frames",
                    "50",
                    "--timeout",
                    "20",
                    "--json",
                ]),
        );
        assert!(
            py.status.success(),
            "python: {}",
            String::from_utf8_lossy(&py.stderr)
        );
        let py = &json_lines(&py)[0];
        assert_eq!(py["axis_count"].as_u64(), Some(AXES as u64), "{py}");
        let v = py["axis0_velocity"].as_f64().unwrap();
        assert!(
            (v - expected_speed(0)).abs() < 0.02 * expected_speed(0),
            "{py}"
        );
    }

    // ---- teardown: every process by PID, then host A's files ----
    for hash in _cleanup.service_hashes() {
        if !hashes_on_a.contains(&hash) {
            hashes_on_a.push(hash);
        }
    }
    drop(host_b);
    drop(_tunnel_a);
    drop(_source);
    drop(_server);
    _cleanup.run();
    let mut left = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        collect_matching(Path::new(dir), &hashes_on_a, &mut left);
    }
    assert!(left.is_empty(), "left on host A: {left:?}");
}

fn collect_matching(dir: &Path, hashes: &[String], out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if hashes.iter().any(|h| name.contains(h.as_str())) {
            out.push(entry.path());
        } else if entry.file_type().is_ok_and(|t| t.is_dir()) {
            collect_matching(&entry.path(), hashes, out);
        }
    }
}

/// What the tunnel does on host B, without the tunnel: the services exist
/// with iceoryx2's *default* QoS. The full contract is refused there (the
/// error of issue 16), the subscribers open them and receive.
#[test]
fn subscribers_open_services_created_with_iceoryx2_defaults_works() {
    let instance = unique_instance("defaults");
    let _cleanup = InstanceCleanup::new(&instance);
    let names = ServiceNames::new(&instance).unwrap();
    let defaults = &Config::global_config().defaults.publish_subscribe;
    assert!(
        defaults.max_publishers < qos::MAX_PUBLISHERS,
        "precondition: iceoryx2's default allows fewer publishers than the contract"
    );
    let node = qos::create_node("test-defaults").unwrap();
    let name = |n: &str| ServiceName::new(n).unwrap();
    let estimates = node
        .service_builder(&name(&names.estimates))
        .publish_subscribe::<[AxisEstimate]>()
        .user_header::<EstimateHeader>()
        .create()
        .unwrap();
    let _ready = node
        .service_builder(&name(&names.estimates_ready))
        .event()
        .create()
        .unwrap();
    let stats = node
        .service_builder(&name(&names.stats))
        .publish_subscribe::<LoopStats>()
        .create()
        .unwrap();

    let err = qos::estimates_service(&node, &names).unwrap_err();
    assert!(
        matches!(&err, ClientError::IncompatibleQos { detail, .. }
            if detail.contains("DoesNotSupportRequestedAmountOfPublishers")),
        "{err:?}"
    );

    let mut stream = EstimateStream::new(&instance).unwrap().expect_axes(2);
    let mut monitor = StatsStream::new(&instance).unwrap();
    let publisher = estimates
        .publisher_builder()
        .initial_max_slice_len(2)
        .create()
        .unwrap();
    let mut sample = publisher.loan_slice_uninit(2).unwrap();
    *sample.user_header_mut() = EstimateHeader {
        sequence: 7,
        axis_count: 2,
        abi_version: ABI_VERSION,
        ..Default::default()
    };
    sample
        .write_from_fn(|i| AxisEstimate {
            velocity: 10.0 * (i + 1) as f32,
            ..Default::default()
        })
        .send()
        .unwrap();
    let frame = stream.next_timeout(PATIENCE).unwrap().expect("the frame");
    assert_eq!(frame.header().sequence, 7);
    let speeds: Vec<f32> = frame.estimates().iter().map(|e| e.velocity).collect();
    assert_eq!(speeds, [10.0, 20.0]);

    let stats_publisher = stats.publisher_builder().create().unwrap();
    stats_publisher
        .send_copy(LoopStats {
            abi_version: ABI_VERSION,
            axis_count: 2,
            frames: 41,
            ..Default::default()
        })
        .unwrap();
    let got = monitor.next_timeout(PATIENCE).unwrap().expect("the stats");
    assert_eq!((got.axis_count, got.frames), (2, 41));
}

/// A subscriber that comes first creates the services with the whole
/// contract, so the server (which asks for all of it) opens them later.
#[test]
fn subscriber_first_creates_the_services_with_the_contract_works() {
    let instance = unique_instance("sub-first");
    let _cleanup = InstanceCleanup::new(&instance);
    let names = ServiceNames::new(&instance).unwrap();
    let _stream = EstimateStream::new(&instance).unwrap();
    let _monitor = StatsStream::new(&instance).unwrap();
    let node = qos::create_node("test-sub-first").unwrap();
    let estimates = qos::estimates_service(&node, &names).unwrap();
    let stats = qos::stats_service(&node, &names).unwrap();
    let ready = qos::estimates_ready_service(&node, &names).unwrap();
    for config in [estimates.static_config(), stats.static_config()] {
        assert_eq!(config.max_publishers(), qos::MAX_PUBLISHERS);
        assert_eq!(config.max_subscribers(), qos::MAX_SUBSCRIBERS);
        assert_eq!(
            config.subscriber_max_buffer_size(),
            qos::SUBSCRIBER_MAX_BUFFER_SIZE
        );
        assert_eq!(config.max_nodes(), qos::MAX_NODES);
    }
    assert_eq!(ready.static_config().max_notifiers(), qos::MAX_NOTIFIERS);
    assert_eq!(ready.static_config().max_listeners(), qos::MAX_LISTENERS);
}

/// Helper mode, run by the two-host test inside host B (`--ignored --exact`):
/// waits until the tunnel has created `estimates`, notes the limits it was
/// created with, receives `EE_REMOTE_FRAMES` frames through an
/// [`EstimateStream`] and prints `REMOTE_RESULT {json}` (frames, axis count,
/// the last frame's velocities, the rate and the delay publish → receive,
/// which one clock measures because both "hosts" share the kernel).
#[test]
#[ignore = "helper of remote_host_receives_..._works, run inside host B"]
fn host_b_estimate_stream() {
    let instance = std::env::var("EE_REMOTE_INSTANCE").expect("EE_REMOTE_INSTANCE");
    let axes: usize = std::env::var("EE_REMOTE_AXES").unwrap().parse().unwrap();
    let wanted: u64 = std::env::var("EE_REMOTE_FRAMES").unwrap().parse().unwrap();
    let service = format!("encoder-estimator/{instance}/estimates");

    let deadline = Instant::now() + PATIENCE;
    let max_publishers = loop {
        let mut found = None;
        ipc::Service::list(Config::global_config(), |details| {
            if details.static_details.name().as_str() == service
                && let MessagingPattern::PublishSubscribe(p) =
                    details.static_details.messaging_pattern()
            {
                found = Some(p.max_publishers());
            }
            CallbackProgression::Continue
        })
        .unwrap();
        if let Some(n) = found {
            break n;
        }
        assert!(Instant::now() < deadline, "{service} never appeared");
        std::thread::sleep(Duration::from_millis(20));
    };

    let mut stream = EstimateStream::new(&instance).unwrap().expect_axes(axes);
    let mut frames = 0u64;
    let mut delays_ns = Vec::new();
    let mut last = Vec::<AxisEstimate>::new();
    let mut axis_count = 0;
    let mut first_at = None;
    let mut first_sequence = 0;
    let mut last_sequence = 0;
    while frames < wanted {
        assert!(Instant::now() < deadline, "{frames} of {wanted} frames");
        let Some(frame) = stream.next_timeout(Duration::from_millis(100)).unwrap() else {
            continue;
        };
        let now = monotonic_now_ns();
        let h = *frame.header();
        delays_ns.push(now.saturating_sub(h.publish_time_ns));
        axis_count = h.axis_count;
        frame.copy_into(&mut last);
        if first_at.is_none() {
            first_at = Some(Instant::now());
            first_sequence = h.output_sequence;
        }
        last_sequence = h.output_sequence;
        frames += 1;
    }
    let seconds = first_at.unwrap().elapsed().as_secs_f64();
    delays_ns.sort_unstable();
    let pct = |p: f64| delays_ns[((delays_ns.len() - 1) as f64 * p) as usize];
    let result = serde_json::json!({
        "max_publishers": max_publishers,
        "frames": frames,
        "axis_count": axis_count,
        "velocities": last.iter().map(|e| e.velocity).collect::<Vec<_>>(),
        "rate_hz": (frames - 1) as f64 / seconds,
        "published_rate_hz": (last_sequence - first_sequence) as f64 / seconds,
        "delay_p50_us": pct(0.5) as f64 / 1e3,
        "delay_p99_us": pct(0.99) as f64 / 1e3,
        "delay_max_us": pct(1.0) as f64 / 1e3,
    });
    // On a line of its own (the harness prints "test ... " before it).
    println!("\nREMOTE_RESULT {result}");
}
