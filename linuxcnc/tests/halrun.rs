//! End to end under LinuxCNC: `halrun -f` of the examples, as an ordinary
//! user this test creates (rtapi_app refuses root), in a private mount and IPC
//! namespace with its own `/tmp` and `/dev/shm` (so that iceoryx2's files and
//! HAL's shared memory vanish with it and never meet another run's).
//!
//! Needs root (useradd, unshare, mount), LinuxCNC (`halrun`, Debian
//! `linuxcnc-uspace`), python3, and `encoder-estimator` built beside this
//! crate's binary (`cargo build --release` at the root). `.ci/linuxcnc`
//! provides all of them; where one is missing the tests skip, and under
//! `CI=true` they fail.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The realtime component of linuxcnc/hal/edge_age.comp, as `halcompile --install` puts it.
const EDGE_AGE_MODULE: &str = "/usr/lib/linuxcnc/modules/edge_age.so";

/// useradd and userdel lock /etc/passwd: one test at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// The lock the root crate's process tests take (`tests/util.rs`,
/// `rt_lock`): a HAL run (servers at SCHED_FIFO, HAL's threads) must not
/// overlap another suite's real-time processes on this machine either.
const RT_LOCK_FILE: &str = "encoder-estimator-rt-tests.lock";

/// One test at a time in this process, and none beside another suite's
/// real-time processes: held until dropped.
struct Serial {
    _guard: std::sync::MutexGuard<'static, ()>,
    _file: std::fs::File,
}

fn serial() -> Serial {
    use std::os::fd::AsRawFd;
    let guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let path = std::env::temp_dir().join(RT_LOCK_FILE);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    // SAFETY: flock(2) on a descriptor we own; it blocks until no other
    // process holds the lock and has no memory effects. Closing the file
    // (dropping `Serial`) releases it.
    let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX) };
    assert_eq!(rc, 0, "flock {}", path.display());
    Serial {
        _guard: guard,
        _file: file,
    }
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_owned()
}

fn bridge_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_encoder-estimator-hal"))
}

fn server_bin() -> PathBuf {
    bridge_bin().with_file_name("encoder-estimator")
}

fn on_path(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// `None` when everything is there; else what is missing. Under CI=true a
/// missing prerequisite is a failure, not a skip.
fn missing() -> Option<String> {
    let mut need = Vec::new();
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        need.push("root (to create the test user and the namespace)".to_owned());
    }
    for tool in [
        "halrun",
        "halcmd",
        "halsampler",
        "unshare",
        "useradd",
        "userdel",
        "runuser",
        "python3",
        "timeout",
        "setcap",
    ] {
        if !on_path(tool) {
            need.push(tool.to_owned());
        }
    }
    if !Path::new(EDGE_AGE_MODULE).is_file() {
        need.push(format!(
            "{EDGE_AGE_MODULE} (halcompile --install linuxcnc/hal/edge_age.comp, as .ci/linuxcnc does)"
        ));
    }
    if !server_bin().is_file() {
        need.push(format!(
            "{} (cargo build --release at the root)",
            server_bin().display()
        ));
    }
    if need.is_empty() {
        return None;
    }
    let text = format!("missing: {}", need.join(", "));
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{text} (CI=true: a missing prerequisite fails; .ci/linuxcnc installs them)");
    }
    eprintln!("skipped: {text}");
    Some(text)
}

/// An ordinary user and its work directory (with copies of the binaries and
/// examples, so that nothing of the checkout needs to be readable by it);
/// both removed on drop, with any process the user still has.
struct TestUser {
    name: String,
    dir: PathBuf,
}

impl TestUser {
    fn new(tag: &str) -> Self {
        let name = format!("eehal{tag}{}", std::process::id() % 100_000);
        let dir = PathBuf::from(format!("/var/tmp/encoder-estimator-hal-test-{name}"));
        let _ = std::fs::remove_dir_all(&dir);
        let ok = Command::new("useradd")
            .args(["--create-home", "--shell", "/bin/sh", &name])
            .status()
            .expect("useradd");
        assert!(ok.success(), "useradd {name} failed");
        let me = Self { name, dir };
        std::fs::create_dir_all(me.dir.join("bin")).unwrap();
        for bin in [bridge_bin(), server_bin()] {
            std::fs::copy(&bin, me.dir.join("bin").join(bin.file_name().unwrap())).unwrap();
        }
        for f in [
            "sim-spindle.hal",
            "compare.hal",
            "compare.toml",
            "compare.py",
        ] {
            std::fs::copy(repo().join("examples/linuxcnc").join(f), me.dir.join(f)).unwrap();
        }
        let ok = Command::new("chown")
            .args(["-R", &me.name])
            .arg(&me.dir)
            .status()
            .unwrap();
        assert!(ok.success());
        // The deployment of docs/linuxcnc.md: SCHED_FIFO (and mlockall for the server)
        // through file capabilities, not root. After chown, which clears them.
        for (bin, caps) in [
            ("encoder-estimator", "cap_sys_nice,cap_ipc_lock+ep"),
            ("encoder-estimator-hal", "cap_sys_nice+ep"),
        ] {
            let ok = Command::new("setcap")
                .arg(caps)
                .arg(me.dir.join("bin").join(bin))
                .status()
                .expect("setcap");
            assert!(ok.success(), "setcap {caps} {bin}");
        }
        me
    }

    /// Runs `script` (sh) as the user, in the work directory, in a new mount and
    /// IPC namespace with fresh tmpfs /tmp and /dev/shm; killed after `limit`.
    fn run(&self, script: &str, limit: Duration) -> Output {
        self.run_after("true", script, limit)
    }

    /// [`run`](Self::run), with `as_root` run first (as root, in the namespace,
    /// after the fresh /tmp and /dev/shm are mounted).
    fn run_after(&self, as_root: &str, script: &str, limit: Duration) -> Output {
        let inner = format!(
            "mount -t tmpfs -o mode=1777 tmpfs /tmp && mount -t tmpfs -o mode=1777 tmpfs /dev/shm && \
             {as_root} && exec runuser -u {user} -- env -i HOME=/home/{user} USER={user} LOGNAME={user} \
             PATH={dir}/bin:/usr/local/bin:/usr/bin:/bin sh -c 'cd {dir} && {script}'",
            user = self.name,
            dir = self.dir.display(),
        );
        let start = Instant::now();
        let out = Command::new("timeout")
            .args(["--kill-after=5", &format!("{}", limit.as_secs())])
            .args([
                "unshare",
                "--mount",
                "--ipc",
                "--propagation",
                "private",
                "sh",
                "-c",
                &inner,
            ])
            .output()
            .expect("timeout/unshare");
        eprintln!(
            "--- {script} ({:.1} s, {})\n{}{}",
            start.elapsed().as_secs_f64(),
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        out
    }

    /// Pids of the user's processes still alive.
    fn leftovers(&self) -> Vec<i32> {
        let out = Command::new("ps")
            .args(["-u", &self.name, "-o", "pid="])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .filter_map(|p| p.parse().ok())
            .collect()
    }
}

impl Drop for TestUser {
    fn drop(&mut self) {
        // This test's own user: whatever it still runs was started here.
        for pid in self.leftovers() {
            // SAFETY: kill by pid of a process of this test's user.
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        std::thread::sleep(Duration::from_millis(100));
        let _ = Command::new("userdel")
            .args(["--remove", &self.name])
            .output();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Rows of a halsampler file (overrun lines dropped).
fn samples(path: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .filter(|l| !l.trim().is_empty() && l.trim() != "overrun")
        .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
        .collect()
}

fn assert_clean_exit(user: &TestUser, log: &str) {
    // halrun has returned; give the last exits a moment.
    let deadline = Instant::now() + Duration::from_secs(3);
    while !user.leftovers().is_empty() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let left = Command::new("ps")
        .args(["-u", &user.name, "-o", "pid=,args="])
        .output()
        .unwrap();
    let left = String::from_utf8_lossy(&left.stdout);
    assert!(
        left.trim().is_empty(),
        "processes left after halrun:\n{left}\n{log}"
    );
}

#[test]
fn sim_spindle_follows_the_commanded_speed_as_an_ordinary_user_works() {
    let _serial = serial();
    if missing().is_some() {
        return;
    }
    let user = TestUser::new("s");
    let out = user.run("halrun -f sim-spindle.hal", Duration::from_secs(90));
    let log = text(&out);
    assert!(out.status.success(), "halrun failed:\n{log}");
    assert_clean_exit(&user, &log);
    // `show pin ee` lists every pin (the issue's goal).
    for pin in [
        "ee.0.counts",
        "ee.0.expected-accel",
        "ee.0.edge-age-ns",
        "ee.0.edge-seq",
        "ee.0.position",
        "ee.0.velocity",
        "ee.0.acceleration",
        "ee.0.status",
        "ee.0.valid",
        "ee.frames",
        "ee.misses",
        "ee.connected",
    ] {
        assert!(log.contains(pin), "`show pin ee` lacks {pin}:\n{log}");
    }
    assert!(
        log.contains("stopped after"),
        "the component did not say it stopped:\n{log}"
    );
    // setcap (docs/linuxcnc.md): both run SCHED_FIFO as the ordinary user.
    assert!(
        log.contains("SCHED_FIFO 80, mlockall on"),
        "the server did not get SCHED_FIFO and mlockall from its capabilities:\n{log}"
    );
    assert!(
        !log.contains("--priority 70: SCHED_FIFO refused"),
        "the component did not get SCHED_FIFO from its capability:\n{log}"
    );
    assert!(
        log.contains("encoder-estimator serve: "),
        "the server's exit summary is missing:\n{log}"
    );

    // Columns: commanded speed, LinuxCNC's velocity, ours, ours valid (rev/s).
    let rows = samples(&user.dir.join("sim-spindle.samples"));
    assert!(rows.len() >= 9000, "{} samples", rows.len());
    let rows = &rows[2000..]; // 2 s of start-up
    let n = rows.len() as f64;
    let valid = rows.iter().filter(|r| r[3] != 0.0).count() as f64 / n;
    let err: Vec<f64> = rows.iter().map(|r| r[2] - r[0]).collect();
    let rms = (err.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let mean = err.iter().sum::<f64>() / n;
    let lcnc = (rows.iter().map(|r| (r[1] - r[0]).powi(2)).sum::<f64>() / n).sqrt();
    eprintln!(
        "sim-spindle: ours RMS error {rms:.4} rev/s (mean {mean:+.4}), LinuxCNC's {lcnc:.4}, valid {:.1} %",
        100.0 * valid
    );
    assert!(
        valid >= 0.95,
        "ee.0.valid only {:.1} % of the time",
        100.0 * valid
    );
    // The commanded speed spans 0.5..2.5 rev/s; measured here 0.02 (LinuxCNC's 0.026).
    assert!(
        rms < 0.06,
        "RMS error {rms} rev/s against the commanded speed"
    );
    assert!(
        mean.abs() < 0.01,
        "mean error {mean} rev/s: a scale or sign error?"
    );
}

#[test]
fn compare_prints_its_table_works() {
    let _serial = serial();
    if missing().is_some() {
        return;
    }
    let user = TestUser::new("c");
    let out = user.run(
        "halrun -f compare.hal && python3 compare.py compare-0.samples compare-1.samples",
        Duration::from_secs(120),
    );
    let log = text(&out);
    assert!(out.status.success(), "halrun or compare.py failed:\n{log}");
    assert_clean_exit(&user, &log);
    assert!(
        log.contains("| profile | ppr | estimator | RMS error [rev/s] |"),
        "no table:\n{log}"
    );
    for row in [
        "| sine | 100 | LinuxCNC encoder |",
        "| constant | 1000 | ours sslkf |",
        "| ramp | 100 | ours m-method |",
    ] {
        assert!(log.contains(row), "the table lacks {row}:\n{log}");
    }
    let ratio = |what: &str| -> f64 {
        let prefix = format!("sine, 100 ppr: {what} ours (sslkf) / LinuxCNC encoder = ");
        log.lines()
            .find_map(|l| l.strip_prefix(prefix.as_str()))
            .and_then(|l| l.rsplit(" = ").next())
            .and_then(|r| r.trim().parse().ok())
            .unwrap_or_else(|| panic!("no `{prefix}` line:\n{log}"))
    };
    let (rms, p90) = (ratio("RMS error"), ratio("p90 error"));
    eprintln!("sine, 100 ppr: ours / LinuxCNC = {rms} (RMS), {p90} (p90)");
    // The RMS ratio is the run's more than the filter's: 0.48 on a quiet run,
    // 7.0 after a 6.5 ms stall of the host that made the component miss 166
    // periods (docs/linuxcnc.md). The 90th percentile leaves out that tail of
    // late wake-ups: ours must beat LinuxCNC's there (measured 0.50 in the
    // documented table; a filter with a wrong scale or sign is far above 1).
    assert!(
        p90 < 1.0,
        "ours is {p90} × LinuxCNC's p90 error (RMS {rms} ×)"
    );
    for row in [
        "| sine | 100 | ours sslkf:edges |",
        "| constant | 1000 | ours sslkf:edges |",
    ] {
        assert!(log.contains(row), "the table lacks {row}:\n{log}");
    }
    assert!(
        log.contains("edge_age: capture "),
        "compare.py did not say where the captures fell against the fast thread:\n{log}"
    );
    edge_age_is_real_and_sslkf_edges_follows(&samples(&user.dir.join("compare-1.samples")));
}

/// compare-1.samples, encoder 4: sim_encoder at a constant 1.5 rev/s, 100 ppr
/// (400 counts/rev), fast thread 50 µs. Columns 6 (command) and 11
/// (`sslkf:edges` velocity), 18 (`edge-age.4.edge-age-ns`), 19 (`edge-age.4.ticks`).
fn edge_age_is_real_and_sslkf_edges_follows(rows: &[Vec<f64>]) {
    const T_FAST_NS: u64 = 50_000;
    let speed = 1.5; // rev/s
    let edges_per_s = speed * 400.0;
    // sim_encoder steps on fast ticks: an edge every 33.3 ticks, i.e. 33 or 34 apart.
    let edge_ticks = 1e9 / edges_per_s / T_FAST_NS as f64;
    assert!(rows.len() >= 9000, "{} samples", rows.len());
    assert!(
        rows.iter().all(|r| r.len() == 20),
        "compare-1.samples has 20 columns"
    );
    let rows = &rows[2000..];
    let age: Vec<u64> = rows.iter().map(|r| r[18] as u64).collect();
    let ticks: Vec<u32> = rows.iter().map(|r| r[19] as u32).collect();

    // The age never reaches the next edge: at most ceil(33.3) - 1 ticks.
    let max_age = (edge_ticks.ceil() as u64 - 1) * T_FAST_NS;
    let worst = *age.iter().max().unwrap();
    assert!(
        worst <= max_age,
        "edge age {worst} ns at constant speed: an edge every {edge_ticks:.2} ticks allows {max_age}"
    );
    // Between two servo samples Δ fast ticks pass: the age either grew by exactly
    // Δ × 50 µs (no edge) or restarted at an edge within them (< Δ × 50 µs).
    let (mut resets, mut may_hold_more) = (0u64, 0u64);
    for i in 1..rows.len() {
        let dt = u64::from(ticks[i].wrapping_sub(ticks[i - 1])) * T_FAST_NS;
        if age[i] == age[i - 1] + dt {
            continue;
        }
        assert!(
            age[i] < dt,
            "sample {i}: edge age {} ns after {} ns and {dt} ns of fast ticks: neither grown nor restarted",
            age[i],
            age[i - 1]
        );
        resets += 1;
        // Edges come 33 or 34 ticks apart: Δ ticks hold at most
        // Δ / 33 + 1 of them, all seen as this one restart (a servo period
        // stretched by a loaded machine holds several).
        may_hold_more += u64::from(ticks[i].wrapping_sub(ticks[i - 1])) / edge_ticks.floor() as u64;
    }
    // One restart per edge: the edges sim_encoder made in the fast ticks counted.
    let total_ticks = f64::from(ticks[ticks.len() - 1].wrapping_sub(ticks[0]));
    let edges = total_ticks / edge_ticks;
    eprintln!(
        "edge_age: max age {worst} ns, {resets} restarts for {edges:.0} edges in {total_ticks} ticks (the sample gaps could hide {may_hold_more} more)"
    );
    assert!(
        (resets as f64) <= edges + 1.0 && resets as f64 >= edges - 1.0 - may_hold_more as f64,
        "{resets} restarts of the edge age for {edges:.1} edges (the sample gaps could hide {may_hold_more})"
    );

    // sslkf:edges against the commanded speed. Each edge time is quantised to the
    // fast tick: one edge interval (33.3 ticks) measures the speed to ±1 tick, i.e.
    // ±speed/33.3 = 0.045 rev/s; the filter averages many intervals, so its error is
    // below that (measured: 90 % of samples within 0.0034 rev/s), unless the edge
    // ages were wrong. The 90th percentile, not the RMS or the maximum: those are the
    // bridge's late wake-ups on a loaded machine (docs/linuxcnc.md), not the physics.
    let n = rows.len() as f64;
    let err: Vec<f64> = rows.iter().map(|r| r[11] - r[6]).collect();
    let rms = (err.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let mean = err.iter().sum::<f64>() / n;
    let mut abs: Vec<f64> = err.iter().map(|e| e.abs()).collect();
    abs.sort_by(f64::total_cmp);
    let p90 = abs[abs.len() * 9 / 10];
    let bound = speed / edge_ticks;
    eprintln!(
        "sslkf:edges at 1.5 rev/s, 100 ppr: |error| p90 {p90:.4} rev/s, RMS {rms:.4} (mean {mean:+.4}), bound {bound:.4}"
    );
    assert!(p90 < bound, "sslkf:edges |error| p90 {p90} rev/s ≥ {bound}");
    // The travel over 10 s is exact to a count (0.00025 rev/s); the rest is the drift
    // between HAL's tick time and the real clock on a loaded machine (docs/linuxcnc.md).
    assert!(mean.abs() < 0.01, "sslkf:edges mean error {mean} rev/s");
}

#[test]
fn missing_mismatched_or_dead_server_never_hangs_hal_works() {
    let _serial = serial();
    if missing().is_some() {
        return;
    }
    let user = TestUser::new("d");
    // No server at first; then one comes (attached), is refused to a 2-axis
    // bridge, and is SIGKILLed: HAL goes on answering throughout.
    let hal = "\
loadrt threads name1=servo period1=1000000
loadusr -Wn ee encoder-estimator-hal --name ee --instance dead --axes 1 --period-us 1000 --counts-per-rev 400 --timeout-ms 50
start
loadusr -w sleep 0.5
loadusr -w echo PHASE-1
show pin ee.connected
loadusr -w sh start-server.sh
loadusr -w echo PHASE-2
show pin ee.connected
show pin ee.0.valid
loadusr -w -i encoder-estimator-hal --name ee2 --instance dead --axes 2 --counts-per-rev 400
loadusr -w sh kill-server.sh
loadusr -w echo PHASE-3
show pin ee.connected
show pin ee.0.valid
loadusr -Wn eei encoder-estimator-hal --name eei --instance dead --axes 1 --counts-per-rev 400
loadusr -w sh sigint.sh
loadusr -w echo PHASE-4
show comp eei
";
    // (halcmd expands `$`: the shell parts are scripts.)
    let files = [
        ("dead.hal", hal),
        (
            "start-server.sh",
            "encoder-estimator serve --instance dead --axes 1 --period-us 1000 \\\n  --filter sslkf:p0=50,w=50,phi=40 > serve.log 2>&1 &\necho $! > server.pid\nsleep 3\n",
        ),
        (
            "kill-server.sh",
            "kill -KILL \"$(cat server.pid)\"\nsleep 1\n",
        ),
        (
            // Gone, or a zombie: halcmd reaps it only after this script.
            "sigint.sh",
            "pid=$(halcmd show comp eei | awk '$3 == \"eei\" { print $4 }')\n\
             kill -INT \"$pid\"\n\
             for i in $(seq 50); do\n\
             case \"$(ps -o stat= -p \"$pid\")\" in \"\"|Z*) exit 0;; esac; sleep 0.1\n\
             done\n\
             echo \"eei still running 5 s after SIGINT\"\n",
        ),
    ];
    for (name, body) in files {
        std::fs::write(user.dir.join(name), body).unwrap();
        let _ = Command::new("chown")
            .arg(&user.name)
            .arg(user.dir.join(name))
            .status();
    }
    // No time bound of our own: `run`'s 60 s only stops a hung halrun (the
    // script's own checks say what hung), a slow machine is not a failure.
    let out = user.run("halrun -f dead.hal", Duration::from_secs(60));
    let log = text(&out);
    assert!(out.status.success(), "halrun failed:\n{log}");
    assert_clean_exit(&user, &log);
    let phase = |n: u32| -> &str {
        let from = log
            .find(&format!("PHASE-{n}"))
            .unwrap_or_else(|| panic!("no PHASE-{n}:\n{log}"));
        let rest = &log[from..];
        let to = rest[8..].find("PHASE-").map_or(rest.len(), |i| i + 8);
        &rest[..to]
    };
    let line = |p: &str, pin: &str| -> String {
        p.lines()
            .find(|l| l.trim_end().ends_with(pin) || l.contains(&format!("{pin} ")))
            .unwrap_or("")
            .to_owned()
    };
    assert!(
        line(phase(1), "ee.connected").contains("FALSE"),
        "no server, yet connected:\n{log}"
    );
    assert!(
        line(phase(2), "ee.connected").contains("TRUE"),
        "the server came, not connected:\n{log}"
    );
    assert!(
        line(phase(2), "ee.0.valid").contains("TRUE"),
        "the server came, not valid:\n{log}"
    );
    assert!(
        log.contains("serves 1 axes, this component has --axes 2"),
        "a 2-axis bridge was not refused with one line:\n{log}"
    );
    assert!(
        line(phase(3), "ee.connected").contains("FALSE"),
        "the server died, still connected:\n{log}"
    );
    assert!(
        line(phase(3), "ee.0.valid").contains("FALSE"),
        "the server died, still valid:\n{log}"
    );
    // SIGINT: a clean exit, out of HAL.
    assert!(
        log.contains("encoder-estimator-hal eei: stopped after"),
        "eei did not stop cleanly on SIGINT:\n{log}"
    );
    assert!(!log.contains("eei still running"), "{log}");
    assert!(
        !phase(4)
            .lines()
            .any(|l| l.split_whitespace().nth(2) == Some("eei")),
        "eei still in `show comp` after SIGINT:\n{log}"
    );
}

/// The two-line recipe of docs/linuxcnc.md, as printed there.
fn docs_two_lines() -> Vec<String> {
    let doc = std::fs::read_to_string(repo().join("docs/linuxcnc.md")).unwrap();
    let from = doc
        .find("## Two lines in a `.hal` file")
        .expect("the section");
    let block = &doc[from..];
    let start = block.find("```\n").expect("its code block") + 4;
    let end = start + block[start..].find("```").unwrap();
    let lines: Vec<String> = block[start..end].lines().map(str::to_owned).collect();
    assert_eq!(lines.len(), 2, "{lines:?}");
    lines
}

/// Issue 37, rows 2, 3 and 6, in one HAL session on a turning encoder (a
/// 100 ppr `sim_encoder` at 2 rev/s, 800 counts/s):
///
/// - the docs' two-line recipe as printed takes SCHED_FIFO by itself (the
///   binaries have the capabilities the docs give them) and says so: before,
///   it ran at normal priority unless `--priority` was added, and missed a
///   fifth of its periods on a busy machine;
/// - a component with no server still sends a frame every period (`frames`
///   about the periods, each one a miss): before, iceoryx2's timed wait,
///   rounded to jiffies, made it send one frame in ten (115 frames, 995
///   misses in 1.1 s);
/// - a component at 400 counts/rev attached to a server of 8 192 counts/rev
///   (`serve --axes 1`'s default drive) is told in one line that the speeds
///   are 400 / 8192 = 0.049 × what the counts say, and `connected` and
///   `valid` are false: before, the agreement window restarted at every miss
///   and never decided on a machine that misses more than one period in
///   2 000.
#[test]
fn first_hour_recipe_no_server_and_mismatch_works() {
    let _serial = serial();
    if missing().is_some() {
        return;
    }
    let user = TestUser::new("f");
    let recipe = docs_two_lines().join("\n");
    let hal = format!(
        "\
loadrt threads name1=fast period1=50000 name2=servo period2=1000000
loadrt sim_encoder num_chan=1
loadrt encoder num_chan=1
addf sim-encoder.make-pulses fast
addf encoder.update-counters fast
addf sim-encoder.update-speed servo
addf encoder.capture-position servo
setp sim-encoder.0.ppr 100
setp sim-encoder.0.speed 2
setp encoder.0.x4-mode 1
net phase-a sim-encoder.0.phase-A => encoder.0.phase-A
net phase-b sim-encoder.0.phase-B => encoder.0.phase-B
{recipe}
loadusr -Wn nos encoder-estimator-hal --name nos --instance fh-nobody --axes 1 --period-us 1000 --counts-per-rev 400
loadusr -w sh start-server.sh
loadusr -Wn mm encoder-estimator-hal --name mm --instance fh-mm --axes 1 --period-us 1000 --counts-per-rev 400
net spindle-counts => mm.0.counts
start
loadusr -w sleep 8
loadusr -w echo PHASE-1
show pin nos.frames
show pin nos.misses
show pin mm.connected
show pin mm.0.valid
show pin ee.connected
loadusr -w sh kill-server.sh
"
    );
    let files = [
        ("first-hour.hal", hal.as_str()),
        (
            "start-server.sh",
            "encoder-estimator serve --instance fh-mm --axes 1 --period-us 1000 --wait event > serve.log 2>&1 &\necho $! > server.pid\nsleep 2\n",
        ),
        (
            "kill-server.sh",
            "kill -TERM \"$(cat server.pid)\"\nsleep 1\n",
        ),
    ];
    for (name, body) in files {
        std::fs::write(user.dir.join(name), body).unwrap();
        let _ = Command::new("chown")
            .arg(&user.name)
            .arg(user.dir.join(name))
            .status();
    }
    let out = user.run("halrun -f first-hour.hal", Duration::from_secs(90));
    let log = text(&out);
    assert!(out.status.success(), "halrun failed:\n{log}");
    assert_clean_exit(&user, &log);
    // The recipe's component: SCHED_FIFO by itself.
    let ee_start = log
        .lines()
        .find(|l| l.starts_with("encoder-estimator-hal ee: 1 axes every"))
        .unwrap_or_else(|| panic!("no start-up line of ee:\n{log}"));
    assert!(
        ee_start.ends_with(", SCHED_FIFO 70"),
        "the recipe as printed did not get SCHED_FIFO: {ee_start}\n{log}"
    );
    let from = log
        .find("PHASE-1")
        .unwrap_or_else(|| panic!("no PHASE-1:\n{log}"));
    let phase = &log[from..];
    let pin = |name: &str| -> String {
        phase
            .lines()
            .find(|l| l.trim_end().ends_with(&format!(" {name}")))
            .unwrap_or_else(|| panic!("no pin {name}:\n{log}"))
            .split_whitespace()
            .nth(3)
            .unwrap()
            .to_owned()
    };
    let hex = |v: String| u32::from_str_radix(v.trim_start_matches("0x"), 16).unwrap();
    // No server: a frame every period it was not late for, each one a miss.
    let (frames, misses) = (hex(pin("nos.frames")), hex(pin("nos.misses")));
    assert!(
        misses > 1000 && u64::from(frames) * 10 >= u64::from(misses) * 8,
        "no server: {frames} frames for {misses} misses\n{log}"
    );
    // The mismatched server: one line with the factor, not used.
    let told: Vec<&str> = log
        .lines()
        .filter(|l| l.starts_with("encoder-estimator-hal mm: the server's speeds"))
        .collect();
    assert_eq!(told.len(), 1, "{log}");
    assert!(
        told[0].contains("are 0.049 × what axis 0's counts say"),
        "{}\n{log}",
        told[0]
    );
    assert_eq!(pin("mm.connected"), "FALSE", "{log}");
    assert_eq!(pin("mm.0.valid"), "FALSE", "{log}");
    // The recipe's own server agrees: connected.
    assert_eq!(pin("ee.connected"), "TRUE", "{log}");
}

/// Issue 37, row 5: after root once ran an iceoryx2 program, `/tmp/iceoryx2`
/// is root's (mode 755) and the component, run as the LinuxCNC user, was
/// refused with "(run client and server as the same user)", also with
/// `--serve`, where they are. Now its refusal names the owner and the fix,
/// and `loadusr` fails.
#[test]
fn root_owned_iceoryx2_directory_is_named_with_its_fix_works() {
    let _serial = serial();
    if missing().is_some() {
        return;
    }
    let user = TestUser::new("r");
    std::fs::write(
        user.dir.join("root-dir.hal"),
        "loadusr -Wn ee encoder-estimator-hal --name ee --instance fh-root --axes 1 --serve --period-us 1000 --counts-per-rev 400\n",
    )
    .unwrap();
    let out = user.run_after(
        "mkdir -m 755 /tmp/iceoryx2",
        "halrun -f root-dir.hal",
        Duration::from_secs(60),
    );
    let log = text(&out);
    assert!(!out.status.success(), "loadusr did not fail:\n{log}");
    for want in [
        "encoder-estimator-hal ee: ",
        "/tmp/iceoryx2 belongs to uid 0 (root",
        "with no iceoryx2 process running, remove it (`sudo rm -rf /tmp/iceoryx2`)",
    ] {
        assert!(log.contains(want), "lacks {want:?}:\n{log}");
    }
    assert_clean_exit(&user, &log);
}
