//! `--serve`: the `encoder-estimator serve` child, started with a generated
//! `--config`, stopped (SIGTERM, then SIGKILL after 3 s) when the guard drops,
//! and told by the kernel to stop (PR_SET_PDEATHSIG) if this process dies
//! without dropping it (SIGKILL).

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

/// The `encoder-estimator` binary: `explicit`, else the one beside this
/// executable, else the first on `PATH`.
pub fn find_server(explicit: Option<&Path>) -> Result<PathBuf, String> {
    if let Some(p) = explicit {
        return if p.is_file() {
            Ok(p.to_owned())
        } else {
            Err(format!("--server {}: no such file", p.display()))
        };
    }
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_owned))
    {
        let beside = dir.join("encoder-estimator");
        if beside.is_file() {
            return Ok(beside);
        }
    }
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let p = dir.join("encoder-estimator");
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    Err("--serve: no `encoder-estimator` beside this binary nor on PATH (install it, or give --server PATH)".into())
}

/// The running server and its config file; both go when this drops.
#[derive(Debug)]
pub struct ServerChild {
    child: Child,
    dir: PathBuf,
    exited: Option<ExitStatus>,
}

impl ServerChild {
    /// Writes `config` into a private directory and starts `server serve
    /// --instance I --config FILE EXTRA...`.
    pub fn start(
        server: &Path,
        instance: &str,
        config: &str,
        extra: &[String],
    ) -> Result<Self, String> {
        let dir = std::env::temp_dir().join(format!(
            "encoder-estimator-hal-{instance}-{}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let file = dir.join("serve.toml");
        std::fs::write(&file, config).map_err(|e| format!("{}: {e}", file.display()))?;
        let mut cmd = Command::new(server);
        cmd.arg("serve")
            .arg("--instance")
            .arg(instance)
            .arg("--config")
            .arg(&file)
            .args(extra);
        // SAFETY: the closure runs in the child between fork and exec and only calls
        // prctl and getppid, which are async-signal-safe.
        unsafe {
            cmd.pre_exec(|| {
                // Stop with SIGTERM when the parent dies, even by SIGKILL.
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::getppid() == 1 {
                    // The parent already died before prctl.
                    return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
                }
                Ok(())
            });
        }
        let child = cmd.spawn().map_err(|e| {
            let _ = std::fs::remove_dir_all(&dir);
            format!("starting {}: {e}", server.display())
        })?;
        Ok(Self {
            child,
            dir,
            exited: None,
        })
    }

    /// The child's pid.
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// `Some(status)` once the server has exited (reaped; reported once by the caller).
    pub fn exited(&mut self) -> Option<ExitStatus> {
        if self.exited.is_none() {
            self.exited = self.child.try_wait().ok().flatten();
        }
        self.exited
    }

    /// SIGTERM, wait up to `grace`, then SIGKILL; returns the exit status.
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        if let Some(s) = self.exited() {
            return Some(s);
        }
        // SAFETY: kill on our own, not yet reaped child (its pid cannot be reused).
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if let Some(s) = self.exited() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        self.exited = self.child.wait().ok();
        self.exited
    }
}

impl Drop for ServerChild {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(3));
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_server_must_exist_works() {
        assert!(
            find_server(Some(Path::new("/nonexistent/encoder-estimator")))
                .unwrap_err()
                .contains("no such file")
        );
        assert_eq!(
            find_server(Some(Path::new("/bin/sh"))).unwrap(),
            PathBuf::from("/bin/sh")
        );
    }

    #[test]
    fn stop_terminates_and_cleans_up_works() {
        // `sh serve --instance x --config F` runs a script named `serve`: use sleep via -c instead.
        let dir;
        {
            let mut sut = ServerChild::start(Path::new("/bin/sleep"), "t", "", &[]).unwrap();
            // `sleep serve ...` fails at once (bad interval): exited() sees it.
            let deadline = Instant::now() + Duration::from_secs(5);
            while sut.exited().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
            assert!(sut.exited().is_some_and(|s| !s.success()));
            dir = sut.dir.clone();
            assert!(dir.join("serve.toml").is_file());
        }
        assert!(!dir.exists(), "the config directory is removed");
    }
}
