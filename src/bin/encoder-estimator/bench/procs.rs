//! The bench's child processes: spawned from the bench's own binary with
//! PR_SET_PDEATHSIG, read line by line, stopped SIGTERM-then-SIGKILL by PID,
//! and where they are pinned.

use super::*;

/// Who runs where.
#[derive(Debug, Clone, Copy, Serialize)]
pub(super) struct Placement {
    pub(super) server: usize,
    pub(super) source: usize,
    pub(super) subscriber: usize,
}

pub(super) fn placement() -> Placement {
    let mut ids: Vec<usize> = core_affinity::get_core_ids()
        .unwrap_or_default()
        .into_iter()
        .map(|c| c.id)
        .collect();
    ids.sort_unstable();
    let first = ids.first().copied().unwrap_or(0);
    let last = ids.last().copied().unwrap_or(0);
    let subscriber = if ids.len() >= 3 { ids[1] } else { first };
    Placement {
        server: last,
        source: first,
        subscriber,
    }
}

/// One child process, its output lines, and whether we asked it to stop.
pub(super) struct Proc {
    pub(super) label: String,
    pub(super) pid: u32,
    pub(super) child: Child,
    pub(super) stdout: Arc<Mutex<Vec<String>>>,
    pub(super) stderr: Arc<Mutex<Vec<String>>>,
    pub(super) status: Option<ExitStatus>,
    pub(super) stopped_by_us: bool,
    pub(super) readers: Vec<std::thread::JoinHandle<()>>,
}

impl Proc {
    pub(super) fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.status = Some(s);
            }
        }
        self.status
    }

    pub(super) fn signal(&mut self, sig: libc::c_int) {
        if self.poll().is_none() {
            // SAFETY: kill(2) on the PID of a child we have not reaped yet
            // (so the PID cannot have been reused); no memory is involved.
            unsafe { libc::kill(self.pid as libc::pid_t, sig) };
        }
    }

    pub(super) fn stderr_tail(&self, n: usize) -> String {
        let lines = self.stderr.lock().map(|l| l.clone()).unwrap_or_default();
        let start = lines.len().saturating_sub(n);
        lines[start..].join("\n")
    }

    pub(super) fn has_line(&self, stdout: bool, pred: impl Fn(&str) -> bool) -> bool {
        let v = if stdout { &self.stdout } else { &self.stderr };
        v.lock().is_ok_and(|l| l.iter().any(|s| pred(s)))
    }
}

pub(super) fn describe(status: ExitStatus) -> String {
    if let Some(sig) = status.signal() {
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGTERM => " (SIGTERM)",
            libc::SIGINT => " (SIGINT)",
            libc::SIGBUS => " (SIGBUS)",
            _ => "",
        };
        format!("killed by signal {sig}{name}")
    } else {
        format!("exit status {}", status.code().unwrap_or(-1))
    }
}

/// Every child of the bench; dropping it SIGKILLs and reaps whatever is left, by PID.
pub(super) struct Procs {
    pub(super) list: Vec<Proc>,
    pub(super) all_pids: Vec<u32>,
    pub(super) progress: Option<indicatif::ProgressBar>,
}

impl Drop for Procs {
    fn drop(&mut self) {
        for p in &mut self.list {
            p.signal(libc::SIGKILL);
            let _ = p.child.wait();
        }
    }
}

pub(super) fn reader(
    stream: impl std::io::Read + Send + 'static,
    sink: Arc<Mutex<Vec<String>>>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            if let Ok(mut v) = sink.lock() {
                v.push(line);
            }
        }
    })
}

impl Procs {
    pub(super) fn say(&self, msg: &str) {
        match &self.progress {
            Some(pb) => pb.suspend(|| eprintln!("{msg}")),
            None => eprintln!("{msg}"),
        }
    }

    /// Spawn `args` of our own binary; returns its index.
    pub(super) fn spawn(&mut self, label: String, args: &[String]) -> anyhow::Result<usize> {
        let exe = std::env::current_exe().context("cannot find the bench's own binary")?;
        let mut cmd = Command::new(exe);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        // SAFETY: runs in the forked child before exec. prctl(2), getppid(2) and
        // _exit(2) are async-signal-safe and touch no memory of the parent; no
        // allocation or lock happens here. The PDEATHSIG makes the kernel SIGKILL
        // the child when the bench dies, even by SIGKILL; the getppid check closes
        // the race where the bench died before the prctl.
        let parent = std::process::id() as libc::pid_t;
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(
                    libc::PR_SET_PDEATHSIG,
                    libc::SIGKILL as libc::c_ulong,
                    0,
                    0,
                    0,
                ) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                Ok(())
            });
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("cannot start {label}"))?;
        let pid = child.id();
        let stdout = Arc::new(Mutex::new(Vec::new()));
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let mut readers = Vec::new();
        if let Some(s) = child.stdout.take() {
            readers.push(reader(s, Arc::clone(&stdout)));
        }
        if let Some(s) = child.stderr.take() {
            readers.push(reader(s, Arc::clone(&stderr)));
        }
        self.say(&format!("bench: started {label} pid {pid}"));
        self.all_pids.push(pid);
        self.list.push(Proc {
            label,
            pid,
            child,
            stdout,
            stderr,
            status: None,
            stopped_by_us: false,
            readers,
        });
        Ok(self.list.len() - 1)
    }

    /// A child that ended on its own with a failure, if any.
    pub(super) fn crashed(&mut self) -> Option<anyhow::Error> {
        for p in &mut self.list {
            if let Some(s) = p.poll() {
                if !s.success() && !p.stopped_by_us {
                    let tail = p.stderr_tail(5);
                    return Some(anyhow!(
                        "{} (pid {}) died: {}{}",
                        p.label,
                        p.pid,
                        describe(s),
                        if tail.is_empty() {
                            String::new()
                        } else {
                            format!("; its last output:\n{tail}")
                        }
                    ));
                }
            }
        }
        None
    }

    /// Wait until child `i` prints a line that `pred` accepts.
    pub(super) fn wait_ready(
        &mut self,
        i: usize,
        stdout: bool,
        pred: impl Fn(&str) -> bool,
    ) -> anyhow::Result<()> {
        let deadline = Instant::now() + START_TIMEOUT;
        loop {
            if self.list[i].has_line(stdout, &pred) {
                return Ok(());
            }
            if let Some(e) = self.crashed() {
                return Err(e);
            }
            if let Some(s) = self.list[i].poll() {
                bail!(
                    "{} (pid {}) exited before it was ready: {}",
                    self.list[i].label,
                    self.list[i].pid,
                    describe(s)
                );
            }
            if signals::termination_requested() {
                bail!("interrupted");
            }
            if Instant::now() >= deadline {
                bail!(
                    "{} (pid {}) did not start within {} s",
                    self.list[i].label,
                    self.list[i].pid,
                    START_TIMEOUT.as_secs()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// SIGTERM every live child, wait `KILL_GRACE`, SIGKILL and reap the rest.
    pub(super) fn stop_all(&mut self) {
        for p in &mut self.list {
            if p.poll().is_none() {
                p.stopped_by_us = true;
                p.signal(libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + KILL_GRACE;
        while Instant::now() < deadline && self.list.iter_mut().any(|p| p.poll().is_none()) {
            std::thread::sleep(Duration::from_millis(10));
        }
        for p in &mut self.list {
            p.signal(libc::SIGKILL);
            if p.status.is_none() {
                p.status = p.child.wait().ok();
            }
            // The pipes are closed now: the readers have every line.
            for r in p.readers.drain(..) {
                let _ = r.join();
            }
        }
    }

    /// Forget the reaped children of the last path.
    pub(super) fn clear(&mut self) {
        self.list.retain_mut(|p| p.poll().is_none());
    }
}
