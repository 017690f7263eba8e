//! The C and C++ examples, built with `cc` / `c++` against an installed copy
//! of the library (headers, `.so`, `.a` and `encoder-estimator.pc` under a
//! scratch prefix, found through `pkg-config` only), then run: the C++ speed
//! loop on its own, the C publisher → `serve` → the C subscriber beside a
//! Rust subscriber of the same run.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use ee::ipc::client::EstimateStream;

use crate::c::bits;
use crate::util::{
    ChildGuard, InstanceCleanup, PATIENCE, Scratch, Stderr, accounted, run_with_output, serve,
    skip, summary, unique_instance,
};

pub(crate) fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub(crate) fn have(tool: &str) -> bool {
    let found = Command::new(tool)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !found {
        skip(&format!("{tool} not installed"));
    }
    found
}

/// The library installed under a scratch prefix, as `make install` (or the
/// Debian package, at /usr) lays it out.
pub(crate) struct Installed {
    pub(crate) prefix: Scratch,
}

impl Installed {
    pub(crate) fn new() -> Option<Self> {
        if !(have("cc") && have("c++") && have("pkg-config")) {
            return None;
        }
        let built = Path::new(env!("EE_PROFILE_DIR"));
        let prefix = Scratch::new("capi-prefix");
        for dir in ["include", "lib/pkgconfig", "bin"] {
            std::fs::create_dir_all(prefix.join(dir)).unwrap();
        }
        for h in ["encoder_estimator.h", "encoder_estimator.hpp"] {
            std::fs::copy(
                root().join("include").join(h),
                prefix.join("include").join(h),
            )
            .unwrap();
        }
        for lib in ["libencoder_estimator.so", "libencoder_estimator.a"] {
            let from = built.join(lib);
            std::fs::copy(&from, prefix.join("lib").join(lib)).unwrap_or_else(|e| {
                panic!(
                    "{}: {e} (cargo build --release -p encoder-estimator-c)",
                    from.display()
                )
            });
        }
        let pc = std::fs::read_to_string(root().join("capi/encoder-estimator.pc")).unwrap();
        let pc: String = pc
            .lines()
            .map(|l| {
                if l.starts_with("prefix=") {
                    format!("prefix={}\n", prefix.display())
                } else {
                    format!("{l}\n")
                }
            })
            .collect();
        std::fs::write(prefix.join("lib/pkgconfig/encoder-estimator.pc"), pc).unwrap();
        Some(Self { prefix })
    }

    /// `pkg-config ARGS encoder-estimator`, split into words.
    pub(crate) fn pkg_config(&self, args: &[&str]) -> Vec<String> {
        let out = Command::new("pkg-config")
            .args(args)
            .arg("encoder-estimator")
            .env("PKG_CONFIG_PATH", self.prefix.join("lib/pkgconfig"))
            .env_remove("PKG_CONFIG_LIBDIR")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout)
            .unwrap()
            .split_whitespace()
            .map(str::to_owned)
            .collect()
    }

    /// `compiler FLAGS SOURCE -o OUT $(pkg-config --cflags --libs encoder-estimator)`.
    pub(crate) fn build(&self, compiler: &str, flags: &[&str], source: &str, out: &str) -> PathBuf {
        let exe = self.prefix.join("bin").join(out);
        let libs = self.pkg_config(&["--cflags", "--libs"]);
        let result = Command::new(compiler)
            .args(flags)
            .arg(root().join(source))
            .arg("-o")
            .arg(&exe)
            .args(&libs)
            .output()
            .unwrap();
        assert!(
            result.status.success(),
            "{compiler} {flags:?} {source} {libs:?}:\n{}",
            String::from_utf8_lossy(&result.stderr)
        );
        exe
    }

    /// A command running `exe` against the installed `.so`.
    pub(crate) fn command(&self, exe: &Path) -> Command {
        let mut c = Command::new(exe);
        c.env("LD_LIBRARY_PATH", self.prefix.join("lib"));
        c
    }
}

pub(crate) const C_FLAGS: &[&str] = &["-std=c11", "-Wall", "-Wextra", "-Werror", "-O2"];

#[test]
fn examples_build_against_the_installed_files_works() {
    let Some(sut) = Installed::new() else { return };
    // What pkg-config gives is the prefix's, nothing of this checkout.
    let cflags = sut.pkg_config(&["--cflags"]);
    assert_eq!(cflags, [format!("-I{}/include", sut.prefix.display())]);
    assert_eq!(
        sut.pkg_config(&["--modversion"]),
        [env!("CARGO_PKG_VERSION")]
    );
    sut.build("cc", C_FLAGS, "examples/c/publisher.c", "publisher");
    sut.build("cc", C_FLAGS, "examples/c/subscriber.c", "subscriber");
    let cxx = ["-Wall", "-Wextra", "-Werror", "-O2"];
    sut.build(
        "c++",
        &[&["-std=c++17"], &cxx[..]].concat(),
        "examples/cpp/speed_loop.cpp",
        "speed17",
    );
    // The wrapper needs no exceptions, and has spans in C++20.
    sut.build(
        "c++",
        &[&["-std=c++20", "-fno-exceptions"], &cxx[..]].concat(),
        "examples/cpp/speed_loop.cpp",
        "speed20",
    );
    // Statically: the .a and pkg-config's private libraries suffice.
    let mut libs = sut.pkg_config(&["--static", "--libs"]);
    for w in &mut libs {
        if w == "-lencoder_estimator" {
            *w = sut
                .prefix
                .join("lib/libencoder_estimator.a")
                .display()
                .to_string();
        }
    }
    let exe = sut.prefix.join("bin/publisher-static");
    let out = Command::new("cc")
        .args(C_FLAGS)
        .args(&cflags)
        .arg(root().join("examples/c/publisher.c"))
        .arg("-o")
        .arg(&exe)
        .args(&libs)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A static binary does not need the .so; its usage check runs.
    let out = Command::new(&exe).args(["x", "0"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("AXES"));
}

#[test]
fn cpp_speed_loop_holds_the_target_speed_works() {
    let Some(sut) = Installed::new() else { return };
    let exe = sut.build(
        "c++",
        &["-std=c++17", "-O2"],
        "examples/cpp/speed_loop.cpp",
        "speed_loop",
    );
    let out = sut.command(&exe).args(["600", "1.0"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // "target T rad/s, estimated E, true W": the loop's own speed is within 1 % of the target.
    let last = text.lines().last().unwrap();
    let numbers: Vec<f64> = last
        .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
        .filter_map(|w| w.parse().ok())
        .collect();
    let [target, estimated, truth] = numbers[..] else {
        panic!("{last}")
    };
    assert!((target - 62.832).abs() < 0.01, "{last}");
    assert!((truth - target).abs() < 0.01 * target, "{last}");
    assert!((estimated - truth).abs() < 0.5, "{last}");
}

/// The pairs' server: `serve --axes 8 --wait event --frames FRAMES` on
/// `instance`, its summary in `hist`, returned once it publishes.
fn pair_server(instance: &str, frames: u64, hist: &Scratch) -> ChildGuard {
    let server = serve(
        instance,
        &[
            "--axes",
            "8",
            "--wait",
            "event",
            "--frames",
            &frames.to_string(),
            "--duration",
            "25",
            "--hist-dir",
            hist.to_str().unwrap(),
        ],
        Stderr::Piped,
    );
    EstimateStream::new(instance)
        .unwrap()
        .wait_for_server(PATIENCE)
        .unwrap();
    server
}

#[test]
fn c_publisher_to_serve_to_c_subscriber_accounts_every_frame_works() {
    let Some(sut) = Installed::new() else { return };
    if !crate::util::bin().exists() {
        skip("the server binary is not built (`cargo build --release`)");
        return;
    }
    let publisher = sut.build("cc", C_FLAGS, "examples/c/publisher.c", "publisher");
    let subscriber = sut.build("cc", C_FLAGS, "examples/c/subscriber.c", "subscriber");
    let instance = unique_instance("capi-pair");
    let _cleanup = InstanceCleanup::new(&instance);
    let hist = Scratch::new("capi-pair-hist");
    let frames = 4000u64;
    let server = pair_server(&instance, frames, &hist);
    // A Rust subscriber of the same run, on its own thread (its ports stay there).
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    let rust_instance = instance.clone();
    let rust = std::thread::spawn(move || {
        let mut stream = EstimateStream::new(&rust_instance).unwrap();
        tx.send(()).unwrap();
        let mut got: BTreeMap<u64, Vec<(u64, u32, u32, u32)>> = BTreeMap::new();
        let mut latency = Vec::with_capacity(8192);
        while let Some(f) = stream.next_timeout(Duration::from_secs(3)).unwrap() {
            // Delivery as the C subscriber measures it: receive − sample time.
            latency.push(ee::clock::monotonic_ns().saturating_sub(f.header().sample_time_ns));
            got.insert(
                f.header().output_sequence,
                f.estimates().iter().map(bits).collect(),
            );
        }
        latency.sort_unstable();
        let at = |q: f64| latency.get((latency.len() as f64 * q) as usize).copied();
        (got, at(0.5), at(0.99))
    });
    rx.recv().unwrap();
    // Its dump (~1 MB) goes to a file: a pipe nobody reads until the end would block it.
    let dump = hist.path("c-subscriber.txt");
    let mut c_sub = sut.command(&subscriber);
    c_sub
        .args([instance.as_str(), &frames.to_string(), "dump"])
        .stdout(std::fs::File::create(&dump).unwrap())
        .stderr(Stdio::piped());
    let c_sub = ChildGuard::spawn(&mut c_sub).unwrap();
    std::thread::sleep(Duration::from_millis(300)); // the C subscriber has subscribed
    let mut c_pub = sut.command(&publisher);
    c_pub
        .args([instance.as_str(), "8", &frames.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let out = run_with_output(ChildGuard::spawn(&mut c_pub).unwrap());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains(&format!("sent {frames}")));
    let served = run_with_output(server);
    assert!(
        served.status.success(),
        "{}",
        String::from_utf8_lossy(&served.stderr)
    );
    let sub = run_with_output(c_sub);
    let sub_err = String::from_utf8_lossy(&sub.stderr).into_owned();
    assert!(sub.status.success(), "{sub_err}");
    let (rust, rust_p50, rust_p99) = rust.join().unwrap();

    // Every frame the C publisher sent (from sequence 0) is processed or lost.
    let s = summary(&hist);
    assert_eq!(accounted(&s, 0), frames, "{s}");
    assert_eq!(s["rejected"].as_u64(), Some(0), "{s}");
    // What the C subscriber received is bit for bit what the Rust one did.
    let c: BTreeMap<u64, Vec<(u64, u32, u32, u32)>> = std::fs::read_to_string(&dump)
        .unwrap()
        .lines()
        .map(|line| {
            let mut w = line.split(' ');
            let output_sequence = w.next().unwrap().parse().unwrap();
            let estimates = w
                .skip(2)
                .map(|e| {
                    let f: Vec<&str> = e.split(':').collect();
                    let hex = |i: usize| u64::from_str_radix(f[i], 16).unwrap();
                    (hex(0), hex(1) as u32, hex(2) as u32, hex(3) as u32)
                })
                .collect();
            (output_sequence, estimates)
        })
        .collect();
    let common: Vec<_> = c.keys().filter(|k| rust.contains_key(k)).collect();
    eprintln!(
        "C subscriber {} frames, Rust subscriber {}, in common {}; C delivery: {}; \
         Rust delivery (same run): p50_ns {rust_p50:?} p99_ns {rust_p99:?}",
        c.len(),
        rust.len(),
        common.len(),
        sub_err.trim()
    );
    // Both take the newest frame and skip older ones, so how many they share
    // depends on the machine's load (3 423 of 4 000 on a quiet one); a tenth
    // is plenty to compare.
    assert!(
        common.len() as u64 > frames / 10,
        "{} in common",
        common.len()
    );
    for k in common {
        assert_eq!(c[k].len(), 8);
        assert_eq!(c[k], rust[k], "output_sequence {k}");
    }
    // The estimates are of moving axes (not zeros): axis 7 turns at 800 r/min.
    let last = c.values().last().unwrap();
    let omega = f32::from_bits(last[7].1);
    assert!(
        (f64::from(omega) - 800.0 * std::f64::consts::TAU / 60.0).abs() < 1.0,
        "{omega}"
    );
}

#[test]
fn docs_c_example_counts_to_speed_works() {
    let Some(sut) = Installed::new() else { return };
    let source = sut.prefix.join("counts.c");
    std::fs::write(&source, docs_c_example()).unwrap();
    // The page's own command line: `cc counts.c -o counts $(pkg-config …) -lm`.
    let exe = sut.prefix.join("bin/counts");
    let out = Command::new("cc")
        .args(["-Wall", "-Wextra", "-Werror"])
        .arg(&source)
        .arg("-o")
        .arg(&exe)
        .args(sut.pkg_config(&["--cflags", "--libs"]))
        .arg("-lm")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_counts_to_speed(sut.command(&exe));
}

/// The first C block of docs/c-api.md ("Counts to speed in 20 lines").
pub(crate) fn docs_c_example() -> String {
    let page = std::fs::read_to_string(root().join("docs/c-api.md")).unwrap();
    let start = page.find("```c\n").expect("a C block in docs/c-api.md") + 5;
    let code = &page[start..start + page[start..].find("```").unwrap()];
    assert!(
        code.lines().count() <= 25,
        "the page promises a short example"
    );
    code.to_owned()
}

/// Runs the docs' example: it prints a speed within 0.1 rad/s of 100.
pub(crate) fn assert_counts_to_speed(mut command: Command) {
    let out = command.output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let speed: f64 = text
        .strip_prefix("speed ")
        .and_then(|t| t.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{text}"));
    assert!((speed - 100.0).abs() < 0.1, "{text}");
}

/// The C program of the step timing: `ee_processor_step` from C on AXES
/// axes (sslkf, constant speeds), ROUNDS rounds of FRAMES frames after a
/// warm-up round; the best round's thread CPU time per frame, ns, on stdout.
/// CPU time rather than wall time: a preempted round on a shared machine
/// does not count the time it did not run.
const C_STEP_TIMING: &str = r#"
#define _POSIX_C_SOURCE 200809L
#include <encoder_estimator.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static double cpu_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}
int main(int argc, char **argv) {
    unsigned axes = (unsigned)atoi(argv[1]);
    unsigned long frames = strtoul(argv[2], NULL, 10);
    unsigned rounds = (unsigned)atoi(argv[3]);
    EE_Processor *p = NULL;
    if (ee_processor_create_uniform(axes, 150.0, "sslkf", &p) != EE_OK) return 1;
    EE_AxisSample *in = calloc(axes, sizeof *in);
    EE_AxisEstimate *out = calloc(axes, sizeof *out);
    EE_EstimateHeader oh;
    double best = 1e300;
    unsigned long k = 0;
    for (unsigned r = 0; r <= rounds; r++) {
        double start = cpu_ns();
        for (unsigned long f = 0; f < frames; f++, k++) {
            for (unsigned i = 0; i < axes; i++) {
                in[i].count = (int32_t)(k * (i + 1) / 3);
                in[i].edge_age_ns = EE_EDGE_AGE_UNKNOWN;
            }
            EE_SampleHeader h = {k, k * 150000, axes, 0, EE_ABI_VERSION, 0};
            if (ee_processor_step(p, &h, in, axes, &oh, out, axes) != EE_OK) return 2;
        }
        double ns = (cpu_ns() - start) / (double)frames;
        if (r > 0 && ns < best) best = ns; /* round 0 warms up */
    }
    printf("%.1f\n", best);
    ee_processor_free(p);
    return 0;
}
"#;

/// What the C program does, on the Rust `FrameProcessor` as `serve` drives
/// it (check, step, the estimates written into a cleared buffer): the best
/// round's CPU time per frame, ns.
fn rust_step_timing(axes: usize, frames: u64, rounds: u32) -> f64 {
    use ee::config::ServerConfig;
    use ee::ipc::abi::{ABI_VERSION, AxisEstimate, AxisSample, SampleHeader};
    use ee::rt::frame::FrameProcessor;
    let config = ServerConfig::uniform(axes, 150.0, "sslkf").unwrap();
    let mut p = FrameProcessor::new(&config.axes).unwrap();
    let mut input = vec![AxisSample::default(); axes];
    let mut est = vec![AxisEstimate::default(); axes];
    let mut best = f64::MAX;
    let mut k = 0u64;
    for r in 0..=rounds {
        let start = ee::clock::thread_cpu_ns();
        for _ in 0..frames {
            for (i, s) in input.iter_mut().enumerate() {
                s.count = (k * (i as u64 + 1) / 3) as i32;
                s.edge_age_ns = u32::MAX;
            }
            let h = SampleHeader {
                sequence: k,
                sample_time_ns: k * 150_000,
                axis_count: axes as u32,
                flags: 0,
                abi_version: ABI_VERSION,
                reserved: 0,
            };
            let checked = p.check(&h, &input).unwrap();
            let _ = p.step(checked);
            est.fill(AxisEstimate::default());
            p.write_estimates(&mut est);
            std::hint::black_box(&est);
            k += 1;
        }
        // The clock the C program's `cpu_ns` reads.
        let ns = (ee::clock::thread_cpu_ns() - start) as f64 / frames as f64;
        if r > 0 {
            best = best.min(ns);
        }
    }
    best
}

/// The issue's goal "in-process step from C within 1.2× the Rust
/// FrameProcessor's time per frame at 8 and 64 axes", measured in one run:
/// the C program and the Rust processor take turns (five turns each, every
/// turn 20 rounds of 20 000 frames), each keeps its best round's CPU time
/// per frame. A measurement, not a check: `--ignored --nocapture` prints it.
#[test]
#[ignore = "a timing measurement: run with --ignored --nocapture"]
fn step_from_c_time_per_frame_against_the_frame_processor() {
    let Some(sut) = Installed::new() else { return };
    let source = sut.prefix.join("step_timing.c");
    std::fs::write(&source, C_STEP_TIMING).unwrap();
    let exe = sut.prefix.join("bin/step_timing");
    let out = Command::new("cc")
        .args(["-O2"])
        .arg(&source)
        .arg("-o")
        .arg(&exe)
        .args(sut.pkg_config(&["--cflags", "--libs"]))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (frames, rounds) = (20_000u64, 20u32);
    for axes in [8usize, 64] {
        let (mut c_best, mut rust_best) = (f64::MAX, f64::MAX);
        for _ in 0..5 {
            let out = sut
                .command(&exe)
                .args([axes.to_string(), frames.to_string(), rounds.to_string()])
                .output()
                .unwrap();
            assert!(out.status.success());
            let ns: f64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
            c_best = c_best.min(ns);
            rust_best = rust_best.min(rust_step_timing(axes, frames, rounds));
        }
        eprintln!(
            "{axes} axes: ee_processor_step from C {c_best:.1} ns/frame, FrameProcessor \
             {rust_best:.1} ns/frame: {:.2}x",
            c_best / rust_best
        );
    }
}

/// One pair's run: `serve --axes 8 --wait event` on a fresh instance, the
/// subscriber (`SUBSCRIBER INSTANCE FRAMES`) and then the publisher
/// (`PUBLISHER INSTANCE 8 FRAMES`); the subscriber's delivery line
/// (`frames N p50_ns X p99_ns Y`) parsed: (frames, p50, p99).
fn pair_delivery(mut publisher: Command, mut subscriber: Command, frames: u64) -> [u64; 3] {
    let instance = unique_instance("capi-delivery");
    let _cleanup = InstanceCleanup::new(&instance);
    let hist = Scratch::new("capi-delivery-hist");
    let server = pair_server(&instance, frames, &hist);
    subscriber
        .args([instance.as_str(), &frames.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let sub = ChildGuard::spawn(&mut subscriber).unwrap();
    std::thread::sleep(Duration::from_millis(300)); // it has subscribed
    publisher
        .args([instance.as_str(), "8", &frames.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let out = run_with_output(ChildGuard::spawn(&mut publisher).unwrap());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let served = run_with_output(server);
    assert!(
        served.status.success(),
        "{}",
        String::from_utf8_lossy(&served.stderr)
    );
    let sub = run_with_output(sub);
    let text = String::from_utf8_lossy(&sub.stderr).into_owned();
    assert!(sub.status.success(), "{text}");
    let line = text
        .lines()
        .find(|l| l.starts_with("frames "))
        .unwrap_or_else(|| panic!("no delivery line: {text}"));
    let words: Vec<&str> = line.split(' ').collect();
    let [_, n, _, p50, _, p99] = words[..] else {
        panic!("{line}")
    };
    [n, p50, p99].map(|w| w.parse().unwrap())
}

/// The issue's goal "delivery p50 and p99 of the C pair within 1.1× the
/// Rust example pair's, measured in the same run": the C pair
/// (examples/c/publisher.c → serve → examples/c/subscriber.c) and the Rust
/// example pair (`encoder_publisher` → serve → `estimate_subscriber`, both
/// given a frame count) take turns, five runs of 4 000 frames at 150 µs
/// each; delivery is receive − sample time (the publisher's due tick) in
/// both. The medians of the runs' p50 and p99 are compared. A measurement,
/// not a check: `--ignored --nocapture` prints it.
#[test]
#[ignore = "a latency measurement: run with --ignored --nocapture"]
fn delivery_of_the_c_pair_against_the_rust_example_pair() {
    let Some(sut) = Installed::new() else { return };
    let examples = Path::new(env!("EE_PROFILE_DIR")).join("examples");
    let rust_pub = examples.join("encoder_publisher");
    let rust_sub = examples.join("estimate_subscriber");
    assert!(
        rust_pub.exists() && rust_sub.exists() && crate::util::bin().exists(),
        "needs the server and the Rust examples: cargo build --release --examples"
    );
    let c_pub = sut.build("cc", C_FLAGS, "examples/c/publisher.c", "publisher");
    let c_sub = sut.build("cc", C_FLAGS, "examples/c/subscriber.c", "subscriber");
    let frames = 4000u64;
    let (mut c, mut rust) = (Vec::new(), Vec::new());
    for _ in 0..5 {
        c.push(pair_delivery(
            sut.command(&c_pub),
            sut.command(&c_sub),
            frames,
        ));
        rust.push(pair_delivery(
            Command::new(&rust_pub),
            Command::new(&rust_sub),
            frames,
        ));
    }
    let median = |runs: &[[u64; 3]], i: usize| {
        let mut v: Vec<u64> = runs.iter().map(|r| r[i]).collect();
        v.sort_unstable();
        v[v.len() / 2]
    };
    eprintln!("C pair runs (frames, p50_ns, p99_ns): {c:?}");
    eprintln!("Rust example pair runs: {rust:?}");
    for (name, i) in [("p50", 1), ("p99", 2)] {
        let (cm, rm) = (median(&c, i), median(&rust, i));
        eprintln!(
            "delivery {name}: C pair {cm} ns, Rust example pair {rm} ns: {:.2}x",
            cm as f64 / rm as f64
        );
    }
}
