//! Issue 37, "the first hour of a new user": no false alarms, every
//! misconfiguration caught, every refusal says the fix. Each test names the
//! row of the issue's table it is for.

use crate::util::{InstanceCleanup, PATIENCE, Scratch, source, unique_instance};
use encoder_estimator::ipc::abi::{ABI_VERSION, AxisSample, SampleHeader};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use encoder_estimator::record::{RecordWriter, Representation, sample_header_bytes, samples_bytes};
use std::path::Path;
use std::time::{Duration, Instant};

/// Every sample frame of `instance` until `n` arrived, `guard` ended and
/// nothing more came, or [`PATIENCE`] × 2 passed; the subscriber exists
/// before this returns control to `start` (which starts the publisher).
fn samples_of(
    instance: &str,
    n: usize,
    start: impl FnOnce() -> crate::util::ChildGuard,
) -> Vec<SampleHeader> {
    let names = ServiceNames::new(instance).unwrap();
    let node = qos::create_node("first-hour-test").unwrap();
    let svc = qos::samples_service(&node, &names).unwrap();
    let sub = qos::samples_subscriber(&svc).unwrap();
    let mut guard = start();
    let mut got = Vec::new();
    let deadline = Instant::now() + PATIENCE * 2;
    let mut ended_at: Option<Instant> = None;
    while got.len() < n && Instant::now() < deadline {
        match sub.receive().unwrap() {
            Some(s) => got.push(*s.user_header()),
            None => {
                if ended_at.is_none() && guard.0.as_mut().unwrap().try_wait().unwrap().is_some() {
                    ended_at = Some(Instant::now());
                }
                if ended_at.is_some_and(|t| t.elapsed() > Duration::from_millis(500)) {
                    break;
                }
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    }
    drop(guard);
    got
}

/// Row 1 (the README's quick start warned "sample times disagree" with a
/// source and a server both at 150 µs): the simulated source stamped each
/// frame with the instant it had finished it, so every late wake-up of the
/// source moved its `sample_time_ns` off the period grid. It must be the
/// instant the counts describe, `t0 + k·T`, exactly. Failed before: the
/// steps were the source's wake-ups (1 000 000 ± its lateness ns).
#[test]
fn source_stamps_the_instant_the_counts_describe_works() {
    let instance = unique_instance("fh-stamp");
    let _cleanup = InstanceCleanup::new(&instance);
    let frames = 300;
    let got = samples_of(&instance, frames, || {
        source(
            &instance,
            &["--axes", "2", "--period-us", "1000", "--frames", "300"],
        )
    });
    assert!(
        got.len() > frames / 2,
        "only {} of {frames} frames",
        got.len()
    );
    let first = got[0];
    let off_grid: Vec<(u64, i64)> = got
        .iter()
        .filter_map(|h| {
            let want = first.sample_time_ns + (h.sequence - first.sequence) * 1_000_000;
            (h.sample_time_ns != want).then(|| (h.sequence, h.sample_time_ns as i64 - want as i64))
        })
        .take(5)
        .collect();
    assert!(
        off_grid.is_empty(),
        "frames off the 1 ms grid (sequence, ns off): {off_grid:?}"
    );
}

/// A samples recording of `frames` frames whose sample times jitter: frame k
/// at 1 s + k ms + (k mod 7) × 20 µs.
fn write_jittered_recording(path: &Path, frames: u64) -> Vec<u64> {
    let types = crate::util::sample_types();
    let system = vec![0x5au8; types.system_header.size()];
    let mut w = RecordWriter::create(
        path,
        "encoder-estimator/rec/samples",
        types,
        Representation::Iox2Dump,
    )
    .unwrap();
    let mut times = Vec::new();
    for k in 0..frames {
        let t = 1_000_000_000 + k * 1_000_000 + (k % 7) * 20_000;
        times.push(t);
        let h = SampleHeader {
            sequence: 1 + k,
            sample_time_ns: t,
            axis_count: 1,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        w.write(
            Duration::from_millis(k),
            &system,
            &sample_header_bytes(&h),
            &samples_bytes(&[AxisSample::new(k as i32, 0.0)]),
        )
        .unwrap();
    }
    times
}

/// Row 1, `source --replay`: each frame describes its recorded instant; the
/// replay stamps that instant moved to this run (its offset from the first,
/// divided by --speed), not the instant it got round to sending it. Failed
/// before: each frame carried its send time.
#[test]
fn source_replay_stamps_the_recorded_instants_works() {
    let dir = Scratch::new("fh-replay");
    let file = dir.join("samples.iox2");
    let times = write_jittered_recording(&file, 200);
    let instance = unique_instance("fh-replay");
    let _cleanup = InstanceCleanup::new(&instance);
    let got = samples_of(&instance, times.len(), || {
        source(
            &instance,
            &["--replay", file.to_str().unwrap(), "--speed", "2"],
        )
    });
    assert!(
        got.len() > times.len() / 2,
        "only {} of {} frames",
        got.len(),
        times.len()
    );
    let first = got[0];
    let t_first = times[(first.sequence - 1) as usize];
    let wrong: Vec<(u64, i64)> = got
        .iter()
        .filter_map(|h| {
            let recorded = times[(h.sequence - 1) as usize];
            let want = first.sample_time_ns + (recorded - t_first) / 2;
            (h.sample_time_ns != want).then(|| (h.sequence, h.sample_time_ns as i64 - want as i64))
        })
        .take(5)
        .collect();
    assert!(
        wrong.is_empty(),
        "frames not at their recorded instants / 2 (sequence, ns off): {wrong:?}"
    );
}

/// Row 1, the warning itself: it said "is the source publishing at another
/// period?" for a source that was at the server's period and only jittered.
/// Now it says which it is, from what the server measured: the median step
/// for a source at another period, the p99 of the lateness for one that
/// jitters, and what helps. Failed before: neither "another period: its
/// sample times step by" nor "jitter … at p99" was in the warning.
#[test]
fn serve_says_which_time_mismatch_it_is_works() {
    use encoder_estimator::ipc::client::{EstimateStream, SampleSource, monotonic_now_ns};
    // (sample time of frame k at period 1 ms, what the warning must say)
    type Stamp = fn(u64) -> u64;
    let cases: [(&str, Stamp, &[&str]); 2] = [
        (
            "another-period",
            |k| k * 150_000,
            &[
                "the source publishes at another period",
                "step by 150 µs a frame",
                "this server's period is 1000 µs",
                "--period-us 150",
            ],
        ),
        (
            "jitter",
            // On the 1 ms grid, but every 20th frame 700 µs late.
            |k| k * 1_000_000 + if k % 20 == 0 { 700_000 } else { 0 },
            &[
                "its samples jitter",
                "1000 µs median step",
                "700 µs at p99",
                "the instant the counts describe",
                "SCHED_FIFO",
            ],
        ),
    ];
    for (what, stamp, want) in cases {
        let instance = unique_instance("fh-mismatch");
        let _cleanup = InstanceCleanup::new(&instance);
        let server = crate::util::serve(
            &instance,
            &[
                "--axes",
                "1",
                "--period-us",
                "1000",
                "--wait",
                "event",
                "--duration",
                "3",
            ],
            crate::util::Stderr::Piped,
        );
        EstimateStream::new(&instance)
            .unwrap()
            .wait_for_server(PATIENCE)
            .unwrap();
        let mut sut = SampleSource::new(&instance, 1).unwrap();
        let t0 = monotonic_now_ns();
        for k in 0..1200u64 {
            std::thread::sleep(Duration::from_micros(1000));
            sut.publish_slice(t0 + stamp(k), &[AxisSample::new(k as i32, 0.0)])
                .unwrap();
        }
        drop(sut);
        let out = crate::util::run_with_output(server);
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err
            .lines()
            .filter(|l| l.contains("sample times disagree with their sequence"))
            .collect();
        assert_eq!(lines.len(), 1, "{what}: {err}");
        for w in want {
            assert!(lines[0].contains(w), "{what}: lacks {w:?}: {}", lines[0]);
        }
    }
}

/// Runs the binary with `args` (stdout discarded, stderr to a file) and
/// returns its exit status, its stderr and its peak resident memory, KiB
/// (`wait4`'s `ru_maxrss`); `None` when it had not ended after
/// [`crate::util::PATIENCE`] (it is then killed by PID and reaped).
#[expect(
    clippy::zombie_processes,
    reason = "reaped by wait4 (for its rusage), or killed and reaped by waitpid"
)]
fn peak_memory(args: &[&str], stderr: &std::path::Path) -> Option<(i32, String, i64)> {
    let child = std::process::Command::new(crate::util::bin())
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(stderr).unwrap())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let deadline = Instant::now() + crate::util::PATIENCE;
    loop {
        let mut status = 0;
        // SAFETY: an all-zero rusage is a valid value of this plain C struct.
        let mut usage: libc::rusage = unsafe { core::mem::zeroed() };
        // SAFETY: `pid` is our unreaped child; both pointers are valid and writable.
        let reaped = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        if reaped == pid {
            let err = std::fs::read_to_string(stderr).unwrap_or_default();
            return Some((status, err, usage.ru_maxrss));
        }
        if Instant::now() > deadline {
            // SAFETY: `pid` is our child, not yet reaped: the PID is still ours.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            // SAFETY: as above; blocks until the killed child is reaped.
            unsafe { libc::waitpid(pid, &mut status, 0) };
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Row 8 (`evaluate --replay` of a 3 GB non-recording read it all, 2.1 GB of
/// memory and 20 s, and `/dev/zero` never ended): a recording's header is at
/// its start, so a file that is none is refused there, with the one-line
/// error of every malformed file, and read no further: its peak memory
/// stays that of a process that read a header (under 64 MiB, against 2.1 GB
/// before). The issue's "under 100 ms" is what we measured on a quiet
/// machine, not asserted (a loaded one may take longer to start a process at
/// all); that it ends at all is (`/dev/zero` and the FIFO never ended).
#[test]
fn recording_readers_refuse_a_non_recording_at_its_header_works() {
    let dir = Scratch::new("fh-not-a-recording");
    // 3 GB, sparse (no disk used): a little text, then zeros.
    let big = dir.join("big.iox2");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&big).unwrap();
        f.write_all(b"this is a log file, not a recording\n")
            .unwrap();
        f.set_len(3 << 30).unwrap();
    }
    // Text only (no marker line), larger than the prefix that is read.
    let text = dir.join("text.iox2");
    std::fs::write(&text, "key = \"value\"\n".repeat(20_000)).unwrap();
    let fifo = dir.join("fifo.iox2");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path; mkfifo only reads it.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let cases = [
        (big.to_str().unwrap(), "not an iceoryx2 record file"),
        (text.to_str().unwrap(), "not an iceoryx2 record file"),
        ("/dev/zero", "a character device, not a regular file"),
        (fifo.to_str().unwrap(), "a FIFO, not a regular file"),
    ];
    for (file, want) in cases {
        for command in [
            &["evaluate", "--replay", file][..],
            &["source", "--instance", "fh-never-opened", "--replay", file][..],
        ] {
            let (status, err, peak_kib) = peak_memory(command, &dir.join("stderr"))
                .unwrap_or_else(|| panic!("{command:?} did not end"));
            eprintln!("{command:?}: exit status {status:#x}, peak memory {peak_kib} KiB");
            assert!(
                libc::WIFEXITED(status) && libc::WEXITSTATUS(status) != 0,
                "{command:?}: status {status:#x}: {err}"
            );
            assert!(err.contains(want), "{command:?}: lacks {want:?}: {err}");
            assert_eq!(err.trim_end().lines().count(), 1, "{command:?}: {err}");
            assert!(peak_kib < 64 << 10, "{command:?}: peak {peak_kib} KiB");
        }
    }
}

/// Whether this test can run as another user in its own mount namespace;
/// under CI=true a missing prerequisite is a failure, not a skip.
fn can_run_as_another_user() -> bool {
    let mut need = Vec::new();
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        need.push("root".to_owned());
    }
    for tool in ["useradd", "userdel", "unshare", "runuser", "timeout"] {
        let found = std::process::Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .output()
            .is_ok_and(|o| o.status.success());
        if !found {
            need.push(tool.to_owned());
        }
    }
    if need.is_empty() {
        return true;
    }
    let text = format!("missing: {}", need.join(", "));
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{text} (CI=true: a missing prerequisite fails)");
    }
    eprintln!("skipped: {text}");
    false
}

/// An ordinary user without a home, removed on drop with every process it
/// still has (killed by PID: they were started by this test).
struct OtherUser(String);

impl OtherUser {
    fn new(tag: &str) -> Self {
        let name = format!("eefh{tag}{}", std::process::id() % 100_000);
        let ok = std::process::Command::new("useradd")
            .args(["--no-create-home", "--shell", "/bin/sh", &name])
            .status()
            .unwrap();
        assert!(ok.success(), "useradd {name}");
        Self(name)
    }
}

impl Drop for OtherUser {
    fn drop(&mut self) {
        let out = std::process::Command::new("ps")
            .args(["-u", &self.0, "-o", "pid="])
            .output()
            .unwrap();
        for pid in String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .filter_map(|p| p.parse::<i32>().ok())
        {
            // SAFETY: kill by PID of a process of this test's own user.
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        let _ = std::process::Command::new("userdel").arg(&self.0).output();
    }
}

/// Row 5 (after root once ran an iceoryx2 program, every command of an
/// ordinary user said "permission denied … (run client and server as the same
/// user)", also when both were that user): the refusal says that iceoryx2's
/// directory belongs to root, and the fix. Run as an ordinary user in a
/// private mount and IPC namespace whose fresh `/tmp` holds a root-owned
/// `/tmp/iceoryx2` (mode 755), as root leaves it. Failed before: the message
/// named neither the owner nor the fix.
#[test]
fn a_root_owned_iceoryx2_directory_is_named_with_its_fix_works() {
    if !can_run_as_another_user() {
        return;
    }
    let user = OtherUser::new("r");
    // The fresh /tmp hides the build's, and a checkout under /tmp (a CI
    // clone) with it: the user runs a copy kept outside /tmp.
    let bin_dir = BinCopy::new();
    let bin = bin_dir.0.join("encoder-estimator");
    let instance = unique_instance("fh-root-dir");
    for (what, args) in [
        ("serve", "serve --axes 1 --duration 1"),
        ("source", "source --axes 1 --frames 10"),
        ("monitor", "monitor --count 1 --timeout 1"),
    ] {
        let script = format!(
            "mount -t tmpfs -o mode=1777 tmpfs /tmp && mount -t tmpfs -o mode=1777 tmpfs /dev/shm && \
             mkdir -m 755 /tmp/iceoryx2 && \
             exec runuser -u {user} -- {bin} {args} --instance {instance}",
            user = user.0,
            bin = bin.display(),
        );
        let guard = crate::util::ChildGuard::spawn(
            std::process::Command::new("timeout")
                .args(["--kill-after=5", "30", "unshare", "--mount", "--ipc"])
                .args(["--propagation", "private", "sh", "-c", &script])
                .stdin(std::process::Stdio::null())
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped()),
        )
        .unwrap();
        let out = crate::util::run_with_output(guard);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what} succeeded: {err}");
        for want in [
            "/tmp/iceoryx2 belongs to uid 0 (root",
            "with no iceoryx2 process running, remove it (`sudo rm -rf /tmp/iceoryx2`)",
        ] {
            assert!(err.contains(want), "{what}: lacks {want:?}: {err}");
        }
    }
}

/// A copy of the binary under `/var/tmp` (outside `/tmp`), readable and
/// executable by every user; removed when dropped, on every path.
struct BinCopy(std::path::PathBuf);

impl BinCopy {
    fn new() -> Self {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::path::PathBuf::from(format!(
            "/var/tmp/ee-fh-bin-{}-{}",
            std::process::id(),
            unique_instance("b")
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let copy = Self(dir);
        let exe = copy.0.join("encoder-estimator");
        std::fs::copy(crate::util::bin(), &exe).unwrap();
        for (path, mode) in [(&copy.0, 0o755), (&exe, 0o755)] {
            std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
        }
        copy
    }
}

impl Drop for BinCopy {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Row 4 (the examples' recipe, `PATH=…/target/release:$PATH halrun -f
/// compare.hal`, ran binaries without capabilities: `SCHED_FIFO 80 refused`,
/// 592 misses): the recipe installs the binaries and gives them their
/// capabilities after the last copy (copying drops them), and runs `halrun`
/// with those, not with target/release's. Failed before: the block put
/// target/release on PATH and had no `setcap`.
#[test]
fn linuxcnc_examples_recipe_keeps_the_capabilities_works() {
    let doc = std::fs::read_to_string(crate::util::root().join("docs/linuxcnc.md")).unwrap();
    let from = doc.find("\n## Examples").expect("the Examples section");
    let section = &doc[from..];
    let start = section.find("```sh\n").expect("its recipe") + 6;
    let block = &section[start..start + section[start..].find("```").unwrap()];
    assert!(!block.contains("target/release:$PATH"), "{block}");
    let at = |s: &str| {
        block
            .rfind(s)
            .unwrap_or_else(|| panic!("lacks {s:?}: {block}"))
    };
    let installed = at(
        "install -m 755 target/release/encoder-estimator target/release/encoder-estimator-hal /usr/local/bin/",
    );
    let server = at("setcap cap_sys_nice,cap_ipc_lock+ep /usr/local/bin/encoder-estimator\n");
    let component = at("setcap cap_sys_nice+ep /usr/local/bin/encoder-estimator-hal\n");
    let halrun = at("halrun -f compare.hal");
    assert!(installed < server && installed < component, "{block}");
    assert!(server < halrun && component < halrun, "{block}");
    // Nothing copies the binaries again after setcap.
    assert!(
        !block[server.max(component)..].contains("target/release/"),
        "{block}"
    );
}
