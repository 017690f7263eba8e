//! Issue 23: every input refused cleanly, nothing silently ignored, no
//! process or file left behind, and messages that say what happened — each
//! through the real binary (exit status and stderr), with a real server or
//! source where the command needs one.

use crate::util::{
    ChildGuard, InstanceCleanup, PATIENCE, Scratch, bin, output_locked, root, services_named,
    signal, unique_instance,
};
use encoder_estimator::ipc::abi::{ABI_VERSION, AxisSample, SampleHeader};
use encoder_estimator::record::{
    RecordWriter, Recording, Representation, sample_header_bytes, samples_bytes, validate,
};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn run(args: &[&str]) -> Output {
    output_locked(Command::new(bin()).args(args))
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Refused: a non-zero status `code`, no panic, and every needle in stderr.
fn refused(o: &Output, code: i32, needles: &[&str]) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(code), "status; stderr: {err}");
    assert!(!err.contains("panicked"), "a panic: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}: {err}");
    }
}

// ---- recordings ----

/// A samples recording of `frames` frames of 2 axes at `period_ns`, the
/// axes turning at 1 and 2 counts a frame.
fn write_recording(path: &Path, rep: Representation, frames: u64, period_ns: u64) {
    let types = crate::util::sample_types();
    let system = vec![0x5au8; types.system_header.size()];
    let mut w = RecordWriter::create(path, "encoder-estimator/rec/samples", types, rep).unwrap();
    for k in 0..frames {
        let h = SampleHeader {
            sequence: 1 + k,
            sample_time_ns: 1_000_000_000 + k * period_ns,
            axis_count: 2,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        let s: Vec<AxisSample> = (0..2)
            .map(|a| AxisSample {
                count: (k as i32) * (a + 1),
                expected_accel: 0.0,
                edge_age_ns: u32::MAX,
                reserved: 0,
            })
            .collect();
        w.write(
            Duration::from_millis(k * period_ns / 1_000_000),
            &system,
            &sample_header_bytes(&h),
            &samples_bytes(&s),
        )
        .unwrap();
    }
}

#[test]
fn replay_of_a_file_that_is_not_a_recording_is_refused_cleanly() {
    let cargo_toml = root().join("Cargo.toml");
    let text = cargo_toml.to_str().unwrap();
    // Before: "memory allocation of 6711037953985111396 bytes failed", SIGABRT.
    let o = run(&["evaluate", "--replay", text]);
    refused(&o, 1, &["not an iceoryx2 record file"]);
    assert!(!stderr(&o).contains("memory allocation"));
    let o = run(&[
        "source",
        "--replay",
        text,
        "--instance",
        &unique_instance("rs"),
    ]);
    refused(&o, 1, &["not an iceoryx2 record file"]);
}

#[test]
fn damaged_recordings_are_refused_and_whole_ones_read() {
    let dir = Scratch::new("damaged");
    for rep in [Representation::HumanReadable, Representation::Iox2Dump] {
        let path = dir.join(format!("{rep:?}.iox2"));
        write_recording(&path, rep, 40, 150_000);
        let whole = std::fs::read(&path).unwrap();
        assert_eq!(validate(&whole), Ok(rep));
        let rec = Recording::open(&path).unwrap();
        assert_eq!(rec.sample_frames().unwrap().len(), 40);
        // Cut inside the last record, and a record length far beyond the file.
        let mut damaged: Vec<(String, Vec<u8>)> =
            vec![("cut".into(), whole[..whole.len() - 7].to_vec())];
        if rep == Representation::Iox2Dump {
            let header =
                size_of::<iceoryx2_userland_record_and_replay::record_header::RecordHeader>();
            let mut huge = whole.clone();
            // The first record's system-header length.
            huge[header + 8..header + 16].copy_from_slice(&u64::MAX.to_le_bytes());
            damaged.push(("huge".into(), huge));
            let mut pattern = whole.clone();
            pattern[..header].iter_mut().for_each(|b| *b = 0xff);
            damaged.push(("header".into(), pattern));
        } else {
            let text = String::from_utf8(whole.clone()).unwrap();
            damaged.push((
                "not hex".into(),
                text.replacen("payload:  ", "payload:  zz ", 1).into_bytes(),
            ));
            damaged.push((
                "multibyte".into(),
                text.replacen("sys head: ", "sys hé", 1).into_bytes(),
            ));
        }
        for (what, bytes) in damaged {
            assert!(validate(&bytes).is_err(), "{rep:?} {what} validates");
            let p = dir.join(format!("{rep:?}-{}.iox2", what.replace(' ', "-")));
            std::fs::write(&p, &bytes).unwrap();
            let e = Recording::open(&p).unwrap_err();
            assert!(e.reason.contains("not an iceoryx2 record file"), "{e}");
            let o = run(&["evaluate", "--replay", p.to_str().unwrap()]);
            refused(&o, 1, &["not an iceoryx2 record file"]);
        }
    }
}

/// A small, deterministic mutation fuzz of the reader (`.ci/fuzz` runs the
/// coverage-guided `record` target): no mutation of a whole recording may
/// panic or abort (an abort ends this test binary), and what `validate`
/// refuses `Recording::open` refuses.
#[test]
fn mutated_recordings_never_crash_the_reader() {
    let dir = Scratch::new("mutate");
    let mut next = encoder_estimator::test_rng::TestRng::new(0x9e37_79b9_7f4a_7c15).into_fn();
    let mut refused_count = 0;
    for rep in [Representation::HumanReadable, Representation::Iox2Dump] {
        let path = dir.join(format!("{rep:?}.iox2"));
        write_recording(&path, rep, 6, 150_000);
        let whole = std::fs::read(&path).unwrap();
        let p = dir.join("m.iox2");
        for _ in 0..1500 {
            let mut m = whole.clone();
            match next() % 4 {
                0 => m.truncate((next() as usize) % m.len()),
                1 => {
                    for _ in 0..1 + next() % 4 {
                        let i = (next() as usize) % m.len();
                        m[i] = next() as u8;
                    }
                }
                2 => {
                    let i = (next() as usize) % (m.len() - 8);
                    m[i..i + 8].copy_from_slice(&next().to_le_bytes());
                }
                _ => {
                    let i = (next() as usize) % m.len();
                    let b = next() as u8;
                    m.insert(i, b);
                }
            }
            let valid = validate(&m);
            std::fs::write(&p, &m).unwrap();
            let opened = Recording::open(&p);
            if valid.is_err() {
                assert!(opened.is_err(), "open accepted what validate refused");
                refused_count += 1;
            }
            if let Ok(r) = opened {
                let _ = r.sample_frames();
            }
        }
    }
    assert!(
        refused_count > 500,
        "only {refused_count} mutations refused"
    );
}

#[test]
fn evaluate_replay_takes_the_period_from_the_recording() {
    let dir = Scratch::new("period");
    let path = dir.join("samples.iox2");
    // 100 µs, not evaluate's default 150 µs.
    write_recording(&path, Representation::HumanReadable, 400, 100_000);
    let p = path.to_str().unwrap();
    let o = run(&["evaluate", "--replay", p, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(j["period_us"], 100.0);
    // Axis 0 turns one count a frame: 2π/8192 rad per 100 µs.
    let speed = core::f64::consts::TAU / 8192.0 / 100e-6;
    let lag = j["filters"][0]["velocity_rms_vs_reference"]
        .as_f64()
        .unwrap();
    assert!(
        lag < 0.1 * speed,
        "vs reference {lag} rad/s at {speed} rad/s"
    );
    let o = run(&["evaluate", "--replay", p, "--period-us", "100"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["evaluate", "--replay", p, "--period-us", "150"]);
    refused(&o, 1, &["--period-us 150 contradicts", "100.000 µs"]);
    let o = run(&["evaluate", "--replay", p, "--profile", "sine"]);
    refused(&o, 2, &["--profile", "--replay"]);
}

#[test]
fn source_replay_waiting_for_a_far_frame_stops_on_sigterm() {
    let dir = Scratch::new("slowreplay");
    let path = dir.join("samples.iox2");
    write_recording(&path, Representation::HumanReadable, 3, 150_000);
    // At 1e-6× the second frame is due in 150 s; at 1e-15× its offset
    // overflowed the deadline, which wrapped, and every frame went out at once.
    for speed in ["1e-6", "1e-15"] {
        let instance = unique_instance("slowreplay");
        let _cleanup = InstanceCleanup::new(&instance);
        let mut cmd = Command::new(bin());
        cmd.args(["source", "--instance", &instance, "--json", "--replay"])
            .arg(&path)
            .args(["--speed", speed, "--linger-ms", "0"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null());
        let mut guard = ChildGuard::spawn(&mut cmd).unwrap();
        let mut stdout = guard.0.as_mut().and_then(|c| c.stdout.take()).unwrap();
        // Its services exist once its handler is installed and its publisher
        // made; the first frame is due 1 ms later.
        assert!(
            eventually(|| !services_named(&instance).is_empty()),
            "--speed {speed}: the source never made its services"
        );
        std::thread::sleep(Duration::from_millis(300));
        signal(guard.id(), libc::SIGTERM);
        let status = guard.wait_timeout(PATIENCE);
        assert!(
            status.is_some(),
            "--speed {speed}: still running after SIGTERM"
        );
        assert!(status.unwrap().success(), "--speed {speed}: {status:?}");
        let mut out = String::new();
        stdout.read_to_string(&mut out).unwrap();
        let j: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        assert_eq!(j["frames"], 1, "--speed {speed}: {out}");
    }
}

// ---- broken pipes ----

/// Runs the command with its stdout a pipe whose reader is already gone.
fn with_closed_stdout(args: &[&str]) -> Output {
    let _rt = crate::util::rt_lock();
    let mut child = Command::new(bin())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let mut err = Vec::new();
    child.stderr.take().unwrap().read_to_end(&mut err).unwrap();
    let status = child.wait().unwrap();
    Output {
        status,
        stdout: Vec::new(),
        stderr: err,
    }
}

#[test]
fn a_closed_stdout_ends_every_printing_command_quietly() {
    for args in [
        &["evaluate", "--samples", "2000"][..],
        &["evaluate", "--samples", "2000", "--csv", "-"],
        &["evaluate", "--samples", "2000", "--json"],
        &["design"],
        &["design", "--json"],
        &["design", "--filter", "sdkf"],
    ] {
        let o = with_closed_stdout(args);
        assert_eq!(o.status.code(), Some(0), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).is_empty(), "{args:?}: {}", stderr(&o));
    }
}

// ---- durations ----

#[test]
fn every_duration_flag_is_validated_by_one_parser() {
    let i = unique_instance("dur");
    for args in [
        &["serve", "--instance", &i, "--duration", "1e30"][..],
        &["monitor", "--instance", &i, "--timeout", "1e30"],
        &[
            "record",
            "--instance",
            &i,
            "--out",
            "/nonexistent",
            "--duration",
            "1e30",
        ],
        &[
            "record",
            "--instance",
            &i,
            "--out",
            "/nonexistent",
            "--timeout",
            "inf",
        ],
        &["check", "--duration", "1e30"],
        &["bench", "--soak", "1e30"],
        &[
            "serve",
            "--instance",
            &i,
            "--metrics-addr",
            "127.0.0.1:0",
            "--metrics-linger",
            "-1",
        ],
    ] {
        let o = run(args);
        refused(&o, 2, &["must be a number of seconds from 0 to 1e9"]);
        let flag = args.iter().rev().nth(1).unwrap();
        assert!(stderr(&o).contains(flag), "{args:?}: {}", stderr(&o));
    }
    // --duration-ms -5 is a value (then refused), not an unknown argument.
    let o = run(&["evaluate", "--duration-ms", "-5"]);
    refused(
        &o,
        1,
        &["--duration-ms must be a finite number > 0, got -5"],
    );
}

#[test]
fn source_refuses_a_motion_it_cannot_draw() {
    // A sine of frequency 0 is 0/0 in its position: every count would be NaN.
    let i = unique_instance("srcmotion");
    for (flags, want) in [
        (
            ["--profile", "sine", "--freq-hz", "0"],
            "--freq-hz must be a finite number > 0, got 0",
        ),
        (
            ["--profile", "irregular-sine", "--freq-hz=-1", "--axes=2"],
            "--freq-hz must be a finite number > 0, got -1",
        ),
        (
            ["--profile", "speed-change", "--from-rpm", "nan"],
            "--from-rpm NaN: must be a finite number",
        ),
    ] {
        let o = run(&[&["source", "--instance", &i, "--frames", "1"][..], &flags].concat());
        refused(&o, 1, &[want]);
    }
}

#[test]
fn source_says_when_its_frames_come_out_later_than_the_period_works() {
    // 4096 axes with edge times: ≈ 8 ms of simulation a frame, against 150 µs.
    let instance = unique_instance("srclate");
    let _cleanup = InstanceCleanup::new(&instance);
    let common = [
        "source",
        "--instance",
        &instance,
        "--axes",
        "4096",
        "--frames",
        "5",
    ];
    let extra = ["--json", "--linger-ms", "0"];
    let o = run(&[&common[..], &extra].concat());
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["frames"], 5, "{v}");
    assert!(v["late"].as_u64().is_some_and(|n| n >= 1), "{v}");
    let err = stderr(&o);
    assert!(
        err.contains("frames were published after the next was due")
            && err.contains("simulating 4096 axes with edge times took")
            && err.contains("--edge-clock-mhz 0 take less"),
        "{err}"
    );
    // Its own time a frame, which the warning blamed.
    let mean = v["simulate_mean_us"].as_f64().unwrap();
    assert!(
        mean > 0.0 && v["simulate_max_us"].as_f64().unwrap() >= mean,
        "{v}"
    );
    // Unpaced, no frame is due at a time: none is late.
    let o = run(&[&common[..], &extra, &["--no-pacing"]].concat());
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["late"], 0, "{v}");
    assert!(!stderr(&o).contains("warning"), "{}", stderr(&o));
}

#[test]
fn values_that_would_do_nothing_or_out_of_range_are_refused() {
    let i = unique_instance("nothing");
    let out = std::env::temp_dir().join(&i);
    let out = out.to_str().unwrap();
    // Before: a `record` that then said "no frames recorded (is a source
    // running?)", a `tune` that said "no server answers", a `check` that
    // measured 0 wake-ups and said ok, a `source`/`record` that only warned
    // about a priority `serve` and `check` refuse.
    for (args, code, want) in [
        (
            &["record", "--instance", &i, "--out", out, "--frames", "0"][..],
            1,
            "--frames 0: must be at least 1",
        ),
        (
            &["tune", "--instance", &i, "--show", "--timeout-ms", "0"],
            1,
            "--timeout-ms 0: must be at least 1",
        ),
        (
            &["monitor", "--instance", &i, "--count", "0"],
            1,
            "--count 0: must be at least 1",
        ),
        (
            &["check", "--duration", "1e-9"],
            1,
            "--duration 0.000000001: shorter than one period",
        ),
        (
            &[
                "source",
                "--instance",
                &i,
                "--frames",
                "1",
                "--priority",
                "100",
            ],
            1,
            "--priority 100: must be between 0 (SCHED_OTHER) and 99",
        ),
        (
            &[
                "record",
                "--instance",
                &i,
                "--out",
                out,
                "--priority",
                "100",
            ],
            1,
            "--priority 100: must be between 0 (SCHED_OTHER) and 99",
        ),
    ] {
        refused(&run(args), code, &[want]);
        assert!(!Path::new(out).exists(), "{args:?} created {out}");
    }
}

// ---- processes and files left behind ----

/// Polls `f` until it holds or PATIENCE runs out.
fn eventually(mut f: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < PATIENCE {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}

fn shm_entries_with(hashes: &[String]) -> Vec<PathBuf> {
    let mut found = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2/services"] {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if hashes.iter().any(|h| name.contains(h.as_str())) {
                found.push(e.path());
            }
        }
    }
    found
}

#[test]
fn monitor_ends_on_sigint_and_sigterm_leaving_nothing() {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        let instance = unique_instance("monsig");
        let cleanup = InstanceCleanup::new(&instance);
        let mut monitor = ChildGuard::spawn(
            Command::new(bin())
                .args(["monitor", "--instance", &instance, "--timeout", "60"])
                .stdout(Stdio::null())
                .stderr(Stdio::piped()),
        )
        .unwrap();
        assert!(
            eventually(|| !services_named(&instance).is_empty()),
            "monitor never opened its stats service"
        );
        let hashes = cleanup.service_hashes();
        assert!(!hashes.is_empty());
        // Once its service exists, the wait loop runs soon after.
        std::thread::sleep(Duration::from_millis(300));
        signal(monitor.id(), sig);
        let status = monitor.wait_timeout(PATIENCE).expect("monitor ends");
        assert_eq!(status.code(), Some(0), "signal {sig}: {status:?}");
        assert!(services_named(&instance).is_empty());
        let left = shm_entries_with(&hashes);
        assert!(left.is_empty(), "signal {sig} left {left:?}");
    }
}

#[test]
fn a_failed_or_empty_record_leaves_nothing_and_says_so() {
    let base = Scratch::new("rec");
    let out = base.join("out");
    let o_str = out.to_str().unwrap();
    let instance = unique_instance("recnone");
    let _cleanup = InstanceCleanup::new(&instance);
    // No source: the timeout fails the run, twice in a row (no leftover files).
    for _ in 0..2 {
        let o = run(&[
            "record",
            "--instance",
            &instance,
            "--out",
            o_str,
            "--duration",
            "5",
            "--timeout",
            "0.5",
        ]);
        refused(&o, 1, &["no frames on instance"]);
        assert!(!out.exists(), "record left {}", out.display());
    }
    // The duration ends before the timeout: an empty recording is an error too.
    std::fs::create_dir_all(&out).unwrap();
    let o = run(&[
        "record",
        "--instance",
        &instance,
        "--out",
        o_str,
        "--duration",
        "0.3",
        "--timeout",
        "5",
    ]);
    refused(&o, 1, &["no frames recorded"]);
    assert!(out.exists(), "a directory the user made stays");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0);
}

#[test]
fn output_files_are_checked_before_the_run() {
    let o = run(&[
        "bench",
        "--plot",
        "/nonexistent/x.png",
        "--frames",
        "200",
        "--wait",
        "spin",
        "--no-floor",
    ]);
    refused(
        &o,
        1,
        &[
            "--plot /nonexistent/x.png: cannot write this file",
            "No such file",
        ],
    );
    assert!(stdout(&o).is_empty(), "the bench ran: {}", stdout(&o));
    for flag in ["--plot", "--csv"] {
        let o = run(&["evaluate", "--samples", "100", flag, "/nonexistent/x.png"]);
        refused(&o, 1, &[flag, "cannot write this file", "No such file"]);
        assert!(!stderr(&o).contains("ImageError") && !stderr(&o).contains("Os {"));
    }
}

// ---- flags accepted and ignored ----

#[test]
fn conflicting_flags_are_errors_naming_both() {
    let dir = Scratch::new("flags");
    let config = dir.join("c.toml");
    std::fs::write(&config, "[[axis]]\n").unwrap();
    let c = config.to_str().unwrap();
    let i = unique_instance("flags");
    for (args, a, b) in [
        (
            &["serve", "--config", c, "--axes", "3"][..],
            "--config",
            "--axes",
        ),
        (
            &["serve", "--config", c, "--filter", "m-method"],
            "--config",
            "--filter",
        ),
        (
            &["serve", "--config", c, "--period-us", "100"],
            "--config",
            "--period-us",
        ),
        (
            &["serve", "--metrics-linger", "5"],
            "--metrics-addr",
            "--metrics-linger",
        ),
        (&["source", "--speed", "2"], "--replay", "--speed"),
        (
            &["source", "--replay", c, "--axes", "3"],
            "--replay",
            "--axes",
        ),
        (
            &["evaluate", "--replay", c, "--profile", "sine"],
            "--replay",
            "--profile",
        ),
        (
            &["source", "--replay", c, "--profile", "sine"],
            "--replay",
            "--profile",
        ),
        (
            &["source", "--replay", c, "--counts-per-rev", "1000"],
            "--replay",
            "--counts-per-rev",
        ),
        (
            &["source", "--replay", c, "--first-sequence", "9"],
            "--replay",
            "--first-sequence",
        ),
    ] {
        let mut full = args.to_vec();
        if args[0] != "evaluate" {
            full.extend(["--instance", &i]);
        }
        refused(&run(&full), 2, &[a, b]);
    }
    refused(
        &run(&["evaluate", "--samples", "100", "--csv", "-", "--json"]),
        1,
        &["--json conflicts with --csv -"],
    );
    // ff= needs the true acceleration: only evaluate's simulation has it.
    refused(
        &run(&["serve", "--instance", &i, "--filter", "sslkf:ff=0.5"]),
        1,
        &["ff= is for `evaluate`"],
    );
    refused(
        &run(&[
            "tune",
            "--instance",
            &i,
            "--all",
            "--filter",
            "sslkf:ff=0.5",
        ]),
        1,
        &["ff= is for `evaluate`"],
    );
    std::fs::write(&config, "filter = \"sslkf:ff=1\"\n[[axis]]\n").unwrap();
    refused(
        &run(&["serve", "--instance", &i, "--config", c]),
        1,
        &["ff= is for"],
    );
    // sdkf's tau is seconds: 100 (periods meant) was a silent 100 s low-pass.
    refused(
        &run(&["evaluate", "--samples", "100", "--filters", "sdkf:tau=100"]),
        1,
        &["tau", "seconds, at most 1"],
    );
}

#[test]
fn the_kernel_variable_takes_its_documented_values_only() {
    let kernel = |v: &str| {
        output_locked(
            Command::new(bin())
                .args(["evaluate", "--samples", "200", "--filters", "sslkf"])
                .env("ENCODER_ESTIMATOR_KERNEL", v),
        )
    };
    for ok in ["baseline", "auto", "", "BASELINE"] {
        let o = kernel(ok);
        assert!(o.status.success(), "{ok:?}: {}", stderr(&o));
    }
    for bad in ["avx2", "avx512", "fast"] {
        refused(
            &kernel(bad),
            1,
            &[
                &format!("ENCODER_ESTIMATOR_KERNEL={bad}"),
                "`auto` or `baseline`",
            ],
        );
    }
}

// ---- messages ----

#[test]
fn messages_name_defaults_and_use_one_wording() {
    let i = unique_instance("msg");
    let o = run(&["serve", "--instance", &i, "--period-us", "5"]);
    refused(&o, 1, &["--margin-us 50 (the default)"]);
    let o = run(&[
        "serve",
        "--instance",
        &i,
        "--period-us",
        "5",
        "--margin-us",
        "6",
    ]);
    refused(&o, 1, &["--margin-us 6: must be between 0 and the period"]);
    assert!(!stderr(&o).contains("(the default)"));
    let bad_cpu = "--cpu 1000: no such CPU available to this process";
    refused(
        &run(&["serve", "--instance", &i, "--cpu", "1000"]),
        1,
        &[bad_cpu],
    );
    refused(
        &run(&["source", "--instance", &i, "--cpu", "1000"]),
        1,
        &[bad_cpu],
    );
    refused(
        &run(&[
            "record",
            "--instance",
            &i,
            "--out",
            "/tmp/x",
            "--cpu",
            "1000",
        ]),
        1,
        &[bad_cpu],
    );
}

// ---- a live server: the exit line, tune --show ----

#[test]
fn the_exit_line_and_tune_show_say_what_summary_and_design_say() {
    let instance = unique_instance("live");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("live");
    let mut server = ChildGuard::spawn(
        Command::new(bin())
            .args([
                "serve",
                "--instance",
                &instance,
                "--axes",
                "2",
                "--wait",
                "event",
            ])
            .args(["--priority", "0", "--frames", "400", "--hist-dir"])
            .arg(dir.as_os_str())
            .stdout(Stdio::piped())
            .stderr(Stdio::null()),
    )
    .unwrap();
    // Taken now: waiting takes the child out of the guard. The exit lines fit in the pipe.
    let mut server_out = server.0.as_mut().unwrap().stdout.take().unwrap();
    assert!(eventually(|| {
        let o = Command::new(bin())
            .args(["tune", "--instance", &instance, "--show"])
            .output()
            .unwrap();
        o.status.success()
    }));
    let o = Command::new(bin())
        .args(["tune", "--instance", &instance, "--show"])
        .output()
        .unwrap();
    let text = stdout(&o);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2, "{text}");
    // The real pole of the paper's design, independently: z = e^{−p0·T}.
    let z = (-1000.0f64 * 150e-6).exp();
    for (k, line) in lines.iter().enumerate() {
        assert!(
            line.starts_with(&format!("axis {k} `axis{k}`: sslkf")),
            "{line}"
        );
        assert!(
            line.contains(&format!("poles z = {z:.5}")),
            "{line} (z = {z:.5})"
        );
    }
    // Both monitor schemas are documented, key by key.
    let text = doc("docs/observability.md");
    let section = &text[text
        .find("## `encoder-estimator monitor`")
        .expect("a monitor section")..];
    let section = &section[..section[3..].find("\n## ").map_or(section.len(), |e| e + 3)];
    for all in [false, true] {
        let mut cmd = Command::new(bin());
        cmd.args(["monitor", "--json", "--count", "1", "--timeout", "20"]);
        if !all {
            cmd.args(["--instance", &instance]);
        } else {
            cmd.arg("--all");
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "monitor (all: {all}): {}", stderr(&o));
        let line = stdout(&o)
            .lines()
            .find(|l| !all || l.contains(&instance))
            .unwrap_or_else(|| panic!("no line for {instance}: {}", stdout(&o)))
            .to_owned();
        let j: serde_json::Value = serde_json::from_str(&line).unwrap();
        for key in j.as_object().unwrap().keys() {
            assert!(
                section.contains(&format!("`{key}`")),
                "monitor (all: {all}) key `{key}` undocumented"
            );
        }
    }
    let mut source = ChildGuard::spawn(
        Command::new(bin())
            .args([
                "source",
                "--instance",
                &instance,
                "--axes",
                "2",
                "--frames",
                "20000",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    )
    .unwrap();
    let status = server.wait_timeout(PATIENCE).expect("serve ends");
    assert!(status.success());
    source.kill();
    let mut out = String::new();
    server_out.read_to_string(&mut out).unwrap();
    let summary = crate::util::summary(&dir);
    let reordered = summary["reordered"].as_u64().unwrap();
    assert!(
        out.contains(&format!("reordered {reordered},")),
        "exit line: {out}"
    );
    assert!(!out.contains(" late "), "exit line: {out}");
}

#[test]
fn design_prints_the_one_period_design_of_sslkf_edges() {
    let plain = run(&["design", "--json"]);
    let edges = run(&["design", "--filter", "sslkf:edges", "--json"]);
    assert!(edges.status.success(), "{}", stderr(&edges));
    assert!(stderr(&edges).contains("one-period design"));
    assert_eq!(stdout(&plain), stdout(&edges));
    let keyed = run(&["design", "--filter", "sslkf:edges:p0=800", "--json"]);
    let flags = run(&["design", "--p0", "800", "--json"]);
    assert!(keyed.status.success(), "{}", stderr(&keyed));
    assert_eq!(stdout(&keyed), stdout(&flags));
}

// ---- docs that match ----

fn doc(name: &str) -> String {
    std::fs::read_to_string(root().join(name)).unwrap()
}

#[test]
fn docs_match_the_code() {
    // Plot commands must not overwrite the tracked figures.
    for name in [
        "README.md",
        "docs/filters.md",
        "docs/observability.md",
        "docs/performance.md",
    ] {
        assert!(
            !doc(name).contains("--plot docs/"),
            "{name} plots into docs/"
        );
    }
    // The sdkf grammar lists every key the parser takes (its own error lists them).
    let e = encoder_estimator::filter::FilterSpec::parse("sdkf:nokey=1")
        .unwrap_err()
        .to_string();
    let filters = doc("docs/filters.md");
    let grammar = filters
        .lines()
        .find(|l| l.starts_with("| `sdkf[:"))
        .expect("the sdkf grammar row");
    let keys = e.rsplit(": ").next().unwrap();
    let mut n = 0;
    for key in keys.split(", ").map(|k| k.split(' ').next().unwrap()) {
        assert!(
            grammar.contains(&format!("{key}=")),
            "`{key}=` missing: {grammar}"
        );
        n += 1;
    }
    assert!(n >= 14, "{keys}");
    // /dev/shm: the failure table quotes the preflight's figures for 4096 axes.
    let need = encoder_estimator::rt::preflight::shm_needed(4096);
    let mib = |b: u64| format!("{:.1} MiB", b as f64 / f64::from(1 << 20));
    let quote = format!(
        "needs about {} of shared memory ({} for the server, {} for one source)",
        mib(need.total()),
        mib(need.server),
        mib(need.source)
    );
    let failure = doc("docs/failure-behaviour.md");
    assert!(
        failure.contains(&quote),
        "failure-behaviour.md lacks `{quote}`"
    );
    assert!(!failure.contains("does not carry `report_errors`"));
    // Histograms are written every interval, not at stop.
    for name in ["docs/deploy.md", "deploy/encoder-estimator@.service"] {
        assert!(!doc(name).contains("written at stop"), "{name}");
    }
    let wire = doc("docs/wire-format.md");
    assert!(wire.contains("all six services") && !wire.contains("all five services"));
    assert!(wire.contains("`get_design` takes one axis and refuses it"));
}

#[test]
fn check_json_is_documented() {
    let o = run(&["check", "--json", "--duration", "0.2"]);
    assert!(!stdout(&o).is_empty(), "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    let text = doc("docs/observability.md");
    for item in j["items"].as_array().unwrap() {
        let status = item["status"].as_str().unwrap();
        assert!(
            text.contains(&format!("`\"{status}\"`")),
            "status {status} undocumented"
        );
        // advice exactly where something is to change
        assert_eq!(item.get("advice").is_some(), status != "ok", "{item}");
    }
}
