//! Test helpers: unique instance names, child processes that die with the
//! test, the binary under test, and cleanup of what a test left in shared memory.
//!
//! How cleanup finds a test's files: iceoryx2 does not put the service name
//! in file names; it names every file of a service by the service's *hash*
//! (`/dev/shm/iox2_<hash>...`, `/tmp/iceoryx2/services/iox2_<hash>...`) and
//! the node directories under `/tmp/iceoryx2/nodes/` hold tags named by the
//! hash too. So [`InstanceCleanup`] (1) removes the stale resources of dead
//! nodes through iceoryx2 (`cleanup_dead_nodes`: the files of a SIGKILLed
//! child go with them), then (2) lists the services still registered,
//! keeps those whose name contains the test's unique instance, and removes
//! every `/dev/shm/iox2_*` and `/tmp/iceoryx2/**` entry whose name contains
//! one of their hashes. Files of other tests running in parallel are never
//! touched: their hashes come from other instance names.
//!
//! One file is left on purpose: `/dev/shm/iox2_<hash>_node.<version>.global_mgmt`,
//! iceoryx2's global node-management segment, created by the first node of
//! any process and shared by every iceoryx2 process of the user — it belongs
//! to no instance, and removing it under a running process would break it.

#![allow(dead_code)]

use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Condvar, Mutex, PoisonError};
use std::thread::ThreadId;
use std::time::{SystemTime, UNIX_EPOCH};

use encoder_estimator::ipc::client::cleanup_dead_nodes;
use iceoryx2::prelude::*;

/// Every filter kind of `--filter` (issue 21 item 3), as the disturbance
/// tests run them at T = 1 ms: the default pll (bw = 1000 rad/s) is unstable
/// there (bw·T = 1, beyond 2(√2 − 1)) and refused
/// (`SpecError::UnstablePllBandwidth`); 200 rad/s is a PLL for this period.
pub const KINDS: [&str; 9] = [
    "sslkf",
    "sslkf:edges",
    "sslkf-f64",
    "sslkf-f64:edges",
    "sdkf",
    "m-method",
    "mt-method",
    "iir",
    "pll:bw=200",
];

/// Generous: tests never assert a maximum time, this only stops a hung test.
pub const PATIENCE: std::time::Duration = std::time::Duration::from_secs(30);

/// The file every test process locks (`flock`) while it runs processes: the
/// same path for every checkout, so that two suites on one machine (two
/// worktrees, `cargo test` beside `cargo nextest`) do not overlap either.
/// Holding it from a shell: `flock /tmp/encoder-estimator-rt-tests.lock CMD`.
pub const RT_LOCK_FILE: &str = "encoder-estimator-rt-tests.lock";

/// Who holds the process tests' lock inside this test binary.
struct RtState {
    owner: Option<ThreadId>,
    holds: usize,
    file: Option<std::fs::File>,
}

static RT_STATE: Mutex<RtState> = Mutex::new(RtState {
    owner: None,
    holds: 0,
    file: None,
});
static RT_FREED: Condvar = Condvar::new();

/// One hold of the process tests' lock (see [`rt_lock`]); released on drop,
/// from whichever thread drops it.
#[derive(Debug)]
pub struct RtLock(());

/// Takes the lock that serialises every test which starts processes
/// (servers, sources, subscribers, the CLI tools): at most one such test runs
/// at a time on this machine, in this test binary (other threads wait here)
/// and across processes (an exclusive `flock` on [`RT_LOCK_FILE`] in the
/// temporary directory: nextest's per-test processes, a second checkout).
/// Pure tests never take it and still run in parallel.
///
/// Re-entrant for the thread that holds it: a test may hold several
/// [`ChildGuard`]s (each takes a hold) and call this itself around work that
/// must not overlap another test's processes (an in-process publisher).
/// The lock is released when the last hold is dropped. A test must not
/// spawn processes from a second thread of its own while its first thread
/// holds the lock (that thread would wait for the test to end).
pub fn rt_lock() -> RtLock {
    let me = std::thread::current().id();
    let mut state = RT_STATE.lock().unwrap_or_else(PoisonError::into_inner);
    while state.holds > 0 && state.owner != Some(me) {
        state = RT_FREED.wait(state).unwrap_or_else(PoisonError::into_inner);
    }
    if state.holds == 0 {
        let path = std::env::temp_dir().join(RT_LOCK_FILE);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // SAFETY: flock(2) on a descriptor this function owns; it has no
        // memory effects.
        let free = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
        // `flock LOCKFILE cargo test ...` from a shell holds it for us: waiting
        // for our own ancestor would never end.
        if !free && !held_by_an_ancestor(&file) {
            // SAFETY: as above; this call blocks until no other process holds it.
            let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX) };
            assert_eq!(rc, 0, "flock {}", path.display());
        }
        state.file = Some(file);
        state.owner = Some(me);
    }
    state.holds += 1;
    RtLock(())
}

/// Whether a process this one descends from holds a `flock` on `file`
/// (read from `/proc/locks`, which names the holder's PID and the inode).
fn held_by_an_ancestor(file: &std::fs::File) -> bool {
    use std::os::unix::fs::MetadataExt;
    let Ok(inode) = file.metadata().map(|m| m.ino()) else {
        return false;
    };
    let holders: Vec<u32> = std::fs::read_to_string("/proc/locks")
        .unwrap_or_default()
        .lines()
        .filter_map(|line| {
            let f: Vec<&str> = line.split_whitespace().collect();
            // "1: FLOCK ADVISORY WRITE <pid> <maj>:<min>:<inode> 0 EOF"
            let i = f.iter().position(|w| *w == "FLOCK")?;
            let pid = f.get(i + 3)?.parse().ok()?;
            let ino: u64 = f.get(i + 4)?.rsplit(':').next()?.parse().ok()?;
            (ino == inode).then_some(pid)
        })
        .collect();
    let mut pid = std::process::id();
    while pid > 1 {
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            return false;
        };
        // "<pid> (<comm>) <state> <ppid> ...": the comm may hold spaces.
        let Some(ppid) = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse().ok())
        else {
            return false;
        };
        if holders.contains(&ppid) {
            return true;
        }
        pid = ppid;
    }
    false
}

impl Drop for RtLock {
    fn drop(&mut self) {
        let mut state = RT_STATE.lock().unwrap_or_else(PoisonError::into_inner);
        state.holds -= 1;
        if state.holds == 0 {
            // Closing the file releases the flock.
            state.file = None;
            state.owner = None;
            RT_FREED.notify_all();
        }
    }
}

/// Runs `command` to completion under the [`rt_lock`] (for process tests
/// that wait for a command's output instead of holding a [`ChildGuard`]).
pub fn output_locked(command: &mut Command) -> Output {
    let _rt = rt_lock();
    command
        .output()
        .unwrap_or_else(|e| panic!("{command:?}: {e}"))
}

/// A per-test scratch directory, removed (with everything in it) on drop.
/// Derefs to its [`Path`].
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl Scratch {
    /// A new directory `ee-<tag>-<unique>` in the temporary directory.
    pub fn new(tag: &str) -> Self {
        Self::at(std::env::temp_dir().join(format!("ee-{}", unique_instance(tag))))
    }

    /// The directory `dir` (created, with its parents).
    pub fn at(dir: PathBuf) -> Self {
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        Self(dir)
    }

    /// `name` inside the directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The `summary.json` a server wrote into `dir`.
pub fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json"))
        .unwrap_or_else(|e| panic!("{}/summary.json: {e}", dir.display()));
    serde_json::from_str(&text).expect("summary.json parses")
}

/// The unsigned integer `key` of a JSON object (a `summary.json`), or a
/// panic naming the key and the object.
pub fn u(v: &serde_json::Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("{key} in {v}"))
}

/// Every frame of a source that started at sequence `first_sent`, as the
/// run's `summary.json` accounts for it: processed (`frames`), lost in a
/// gap (`lost`), and lost before the first frame the server accepted
/// (`first_sequence − first_sent`: sent before its first read, e.g. by a
/// SCHED_OTHER server woken late on a loaded machine while the 4-deep
/// buffer overflowed; no gap can count those).
pub fn accounted(s: &serde_json::Value, first_sent: u64) -> u64 {
    let first = u(s, "first_sequence");
    assert!(
        first >= first_sent,
        "first sequence {first} < {first_sent}: {s}"
    );
    u(s, "frames") + u(s, "lost") + (first - first_sent)
}

/// A test's prerequisite (a compiler, root, Python, a CLI) is missing: on a
/// developer's machine the test is skipped with a `SKIPPED:` line; under CI
/// (`CI=true`, as `.ci/run` runs) it fails, because CI installs everything
/// the suite needs and a silent skip would hide a test that never ran.
pub fn skip(reason: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("prerequisite missing under CI=true: {reason}");
    }
    eprintln!("SKIPPED: {reason}");
}

/// Whether this process runs as root.
pub fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// A name no other test (in this or another process) uses: `t-<tag>-<pid>-<n>-<nanos>`.
pub fn unique_instance(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("t-{tag}-{}-{n}-{nanos}", std::process::id())
}

/// The `encoder-estimator` binary cargo built for these tests.
pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_encoder-estimator"))
}

/// The crate root (for `examples/python/...`).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A child process killed (SIGKILL, by its PID) and reaped when dropped.
///
/// Spawning one takes the [`rt_lock`] (held until the guard drops), so the
/// processes of two tests never run at the same time.
#[derive(Debug)]
pub struct ChildGuard(pub Option<Child>, RtLock, Option<u32>);

impl ChildGuard {
    /// Spawns `command`, after taking the [`rt_lock`].
    pub fn spawn(command: &mut Command) -> std::io::Result<Self> {
        let lock = rt_lock();
        command.spawn().map(|c| Self(Some(c), lock, None))
    }

    /// The child's PID.
    pub fn id(&self) -> u32 {
        self.0.as_ref().map_or(0, Child::id)
    }

    /// SIGKILLs the child now and reaps it. What it leaves in shared memory
    /// stays until the guard drops (a test of a restart wants the stale
    /// ports there).
    pub fn kill(&mut self) {
        if let Some(mut child) = self.0.take() {
            // Child::kill sends SIGKILL to this PID only.
            let _ = child.kill();
            let _ = child.wait();
            self.2 = Some(child.id());
        }
    }

    /// Waits for the child to exit by itself (polling until `timeout`), then
    /// takes it: the guard no longer kills it. `None` if it is still running.
    pub fn wait_timeout(
        &mut self,
        timeout: std::time::Duration,
    ) -> Option<std::process::ExitStatus> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let child = self.0.as_mut()?;
            if let Ok(Some(status)) = child.try_wait() {
                self.2 = Some(child.id());
                self.0 = None;
                return Some(status);
            }
            if std::time::Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }

    /// Takes the child out of the guard (it is no longer killed on drop;
    /// the guard's hold of the [`rt_lock`] ends here).
    pub fn into_inner(mut self) -> Option<Child> {
        self.0.take()
    }

    /// Waits for the child to exit and collects its output, holding the
    /// [`rt_lock`] until it has.
    pub fn wait_with_output(mut self) -> std::io::Result<Output> {
        let child = self.0.take().expect("the child is still in the guard");
        child.wait_with_output()
    }
}

/// Kills the child; once it is reaped (here, by [`kill`](ChildGuard::kill)
/// or [`wait_timeout`](ChildGuard::wait_timeout)), iceoryx2 cleans up after
/// the dead node and the `/dev/shm` segments that cleanup left and that this
/// child made are removed ([`remove_shm_of`]).
impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.kill();
        if let Some(pid) = self.2 {
            cleanup_dead_nodes();
            remove_shm_of(pid);
        }
    }
}

/// The creating PID in the name of an iceoryx2 segment
/// `iox2_<hash>_<id>.<kind>`: its unique id is `counter << 96 | pid << 64 |
/// ns << 32 | seconds` (iceoryx2's `UniqueSystemId`), so bits 64..96.
fn shm_creator(name: &str) -> Option<u32> {
    let stem = name.strip_prefix("iox2_")?.split('.').next()?;
    let id: u128 = stem.rsplit('_').next()?.parse().ok()?;
    Some((id >> 64) as u32)
}

/// Removes the `/dev/shm` segments the (dead, reaped) process `pid` made:
/// a port's `.dynamic` segment survives a SIGKILL now and then, even after
/// iceoryx2's own dead-node cleanup, and nothing else would ever remove it
/// (its name carries no instance). Returns what it removed.
pub fn remove_shm_of(pid: u32) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return removed;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if shm_creator(&name) == Some(pid) && std::fs::remove_file(entry.path()).is_ok() {
            removed.push(entry.path());
        }
    }
    removed
}

#[test]
fn shm_creator_reads_the_pid_of_a_segment_name_works() {
    // Names as this machine's runs left them; the PIDs were those of the
    // `serve` and test processes (read off `strace -f -e execve`).
    let name =
        "iox2_112437a14a36c452eeea7e2aefc2af954fc5a3f2_79228472217126303652301017021.dynamic";
    assert_eq!(shm_creator(name), Some(16789));
    let id = (7u128 << 96) | (4242u128 << 64) | (123u128 << 32) | 99;
    assert_eq!(
        shm_creator(&format!("iox2_33c1ac61_{id}.event_mgmt")),
        Some(4242)
    );
    // Not an iceoryx2 segment with an id: no PID.
    assert_eq!(shm_creator("iox2_9204dd18_node.0_10_0.global_mgmt"), None);
    assert_eq!(shm_creator("other_123.dynamic"), None);
}

/// Where a launched command's stderr goes (its stdout is always discarded).
#[derive(Debug, Clone, Copy)]
pub enum Stderr<'a> {
    /// Discarded.
    Null,
    /// The test process's own stderr (shown as it comes, not captured).
    Inherit,
    /// A pipe the test reads (`wait_with_output`, [`run_with_output`]).
    Piped,
    /// Written to this file (created), for a message on failure.
    File(&'a Path),
}

/// The one launcher of the binary's long-running commands:
/// `encoder-estimator COMMAND --instance INSTANCE ARGS…`, stdout discarded,
/// as a [`ChildGuard`] (so under the [`rt_lock`], killed by PID on drop).
pub fn launch(command: &str, instance: &str, args: &[&str], stderr: Stderr<'_>) -> ChildGuard {
    let mut cmd = Command::new(bin());
    cmd.args([command, "--instance", instance])
        .args(args)
        .stdout(Stdio::null());
    match stderr {
        Stderr::Null => cmd.stderr(Stdio::null()),
        Stderr::Inherit => cmd.stderr(Stdio::inherit()),
        Stderr::Piped => cmd.stderr(Stdio::piped()),
        Stderr::File(path) => cmd.stderr(
            std::fs::File::create(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        ),
    };
    ChildGuard::spawn(&mut cmd).unwrap_or_else(|e| panic!("{command} {instance}: {e}"))
}

/// `encoder-estimator serve --instance INSTANCE ARGS…` (see [`launch`]).
pub fn serve(instance: &str, args: &[&str], stderr: Stderr<'_>) -> ChildGuard {
    launch("serve", instance, args, stderr)
}

/// `encoder-estimator source --instance INSTANCE ARGS…`, stderr discarded
/// (see [`launch`]).
pub fn source(instance: &str, args: &[&str]) -> ChildGuard {
    launch("source", instance, args, Stderr::Null)
}

/// Runs the guarded child to completion, keeping stdout and stderr (as the
/// command was spawned with them); SIGKILLs it and fails with its stderr if
/// it is still running after [`PATIENCE`].
pub fn run_with_output(mut guard: ChildGuard) -> Output {
    let mut child = guard.0.take().expect("the child is still in the guard");
    let pid = child.id();
    let deadline = std::time::Instant::now() + PATIENCE;
    loop {
        if let Ok(Some(_)) = child.try_wait() {
            return child.wait_with_output().unwrap();
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "pid {pid} hung; stderr: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

/// Removes, on drop, the shared-memory and `/tmp/iceoryx2` entries of one
/// test instance (see the module doc). Declare it *before* the clients so it
/// drops after them.
#[derive(Debug)]
pub struct InstanceCleanup {
    instance: String,
    /// Every hash [`service_hashes`](Self::service_hashes) has seen: a
    /// service whose last node died is no longer listed, but a dead node's
    /// tag of it may still lie in `/tmp/iceoryx2/nodes/` (iceoryx2 cannot
    /// deregister a node from a service that is already gone, or another
    /// process was cleaning the same dead node at that moment).
    seen: Mutex<Vec<String>>,
}

impl InstanceCleanup {
    /// Cleans up after `instance` when dropped.
    pub fn new(instance: &str) -> Self {
        Self {
            instance: instance.to_owned(),
            seen: Mutex::new(Vec::new()),
        }
    }

    /// Hashes of the services still registered whose name contains the instance.
    pub fn service_hashes(&self) -> Vec<String> {
        let mut hashes = Vec::new();
        let _ = ipc::Service::list(Config::global_config(), |details| {
            if details
                .static_details
                .name()
                .as_str()
                .contains(&self.instance)
            {
                hashes.push(details.static_details.service_hash().as_str().to_owned());
            }
            CallbackProgression::Continue
        });
        let mut seen = self.seen.lock().unwrap_or_else(PoisonError::into_inner);
        for hash in &hashes {
            if !seen.contains(hash) {
                seen.push(hash.clone());
            }
        }
        hashes
    }

    /// Runs the cleanup now; returns the entries it had to remove by hand.
    pub fn run(&self) -> Vec<PathBuf> {
        cleanup_dead_nodes();
        self.service_hashes();
        let hashes = self
            .seen
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        let mut removed = Vec::new();
        if hashes.is_empty() {
            return removed;
        }
        remove_matching(Path::new("/dev/shm"), &hashes, &mut removed);
        remove_matching(Path::new("/tmp/iceoryx2"), &hashes, &mut removed);
        if !removed.is_empty() {
            // A dead node whose tags were removed by hand now cleans up whole.
            cleanup_dead_nodes();
        }
        removed
    }
}

/// Also removes the instance's lock file
/// (`encoder_estimator::rt::lock::instance_lock_path`), which a SIGKILLed
/// server leaves (every [`ChildGuard`] kills with SIGKILL): declared before
/// the guards, this drops after them, when no server of the instance is left.
impl Drop for InstanceCleanup {
    fn drop(&mut self) {
        self.run();
        let own = encoder_estimator::rt::lock::instance_lock_path(&self.instance);
        let _ = std::fs::remove_file(&own);
        // And those of the instances derived from it (the bench's
        // `<prefix>-<mode>` servers): the same name and a `-` before the rest.
        let (Some(dir), Some(stem)) = (own.parent(), own.file_stem()) else {
            return;
        };
        let derived = format!("{}-", stem.to_string_lossy());
        for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(&derived) && name.ends_with(".lock") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

fn remove_matching(dir: &Path, hashes: &[String], removed: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
        if hashes.iter().any(|h| name.contains(h.as_str())) {
            let ok = if is_dir {
                std::fs::remove_dir_all(&path)
            } else {
                std::fs::remove_file(&path)
            };
            if ok.is_ok() {
                removed.push(path);
            }
        } else if is_dir {
            remove_matching(&path, hashes, removed);
        }
    }
}

/// Whether `python3` with the `iceoryx2` module is available; prints why not.
pub fn python_with_iceoryx2() -> bool {
    match Command::new("python3")
        .args(["-c", "import iceoryx2"])
        .output()
    {
        Ok(out) if out.status.success() => true,
        Ok(_) => {
            skip(
                "python3 has no `iceoryx2` module (pip install -r examples/python/requirements.txt)",
            );
            false
        }
        Err(_) => {
            skip("python3 not found");
            false
        }
    }
}

/// Whether this test may do what needs root (`what`): true as root; outside
/// CI a non-root run skips (prints why, returns false); with `CI=true` it fails.
pub fn root_or_skip(what: &str) -> bool {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        return true;
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "{what} needs root, and CI=true: not skipping"
    );
    eprintln!("SKIPPED: {what} needs root");
    false
}

/// Names of the iceoryx2 services whose name contains `instance`.
pub fn services_named(instance: &str) -> Vec<String> {
    let mut names = Vec::new();
    let _ = ipc::Service::list(Config::global_config(), |s| {
        let name = s.static_details.name().as_str().to_owned();
        if name.contains(instance) {
            names.push(name);
        }
        CallbackProgression::Continue
    });
    names
}

/// Sends `signal` to the child process `pid` (a PID this test spawned and has not reaped).
pub fn signal(pid: u32, signal: i32) {
    // SAFETY: kill(2) on the PID of a live child of this test.
    let rc = unsafe { libc::kill(pid as i32, signal) };
    assert_eq!(rc, 0, "kill({pid}, {signal})");
}

/// Waits (up to `timeout`) until `/proc/PID/stat` shows state `state` (e.g. 'T'); true if it did.
pub fn wait_proc_state(pid: u32, state: char, timeout: std::time::Duration) -> bool {
    let path = format!("/proc/{pid}/stat");
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let stat = std::fs::read_to_string(&path).unwrap_or_default();
        // The state follows the parenthesised command name.
        if stat
            .rsplit_once(") ")
            .is_some_and(|(_, rest)| rest.starts_with(state))
        {
            return true;
        }
        if std::time::Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

/// A loopback port nobody listens on right now (the kernel's pick; freed before use).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `GET path` over HTTP/1.0: (status line, body); `None` while nothing listens.
pub fn http_get(port: u16, path: &str) -> Option<(String, String)> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(PATIENCE)).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let (head, body) = text.split_once("\r\n\r\n")?;
    Some((head.lines().next()?.to_owned(), body.to_owned()))
}

/// The type details iceoryx2 computes for the samples service, as a record
/// file's header holds them (a process-local service: nothing in shared memory).
pub fn sample_types() -> iceoryx2_userland_record_and_replay::prelude::ServiceTypes {
    use encoder_estimator::ipc::abi::{AxisSample, SampleHeader};
    use iceoryx2::prelude::*;
    encoder_estimator::ipc::client::quiet_iceoryx2_logs();
    let node = NodeBuilder::new().create::<local::Service>().unwrap();
    let name = ServiceName::new(&unique_instance("types")).unwrap();
    let svc = node
        .service_builder(&name)
        .publish_subscribe::<[AxisSample]>()
        .user_header::<SampleHeader>()
        .create()
        .unwrap();
    let d = svc.static_config().message_type_details();
    iceoryx2_userland_record_and_replay::prelude::ServiceTypes {
        payload: d.payload,
        user_header: d.user_header,
        system_header: d.header,
    }
}
