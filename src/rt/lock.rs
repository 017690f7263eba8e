//! One server per instance: an exclusive `flock` on
//! `/tmp/encoder-estimator/<instance>.lock`, released by the kernel when the
//! process dies.
//!
//! The path is fixed because the namespace it guards is: iceoryx2 0.10 keeps
//! its node and service files under `/tmp/iceoryx2` (its platform constant
//! `ICEORYX2_ROOT_PATH`) whatever `$TMPDIR` says, so two servers started with
//! different `$TMPDIR` share one instance's services and must meet at one
//! lock. (iceoryx2 also reads an `iceoryx2.toml` if one exists — under
//! `config/` in the working directory, the user's configuration directory or
//! `/etc/iceoryx2/` — whose `root-path` would move its files; this lock does
//! not follow such a file. None is shipped or needed: with one, keep every
//! server of an instance on the same configuration.)

use std::fs::File;
use std::io;
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// The directory of the instance locks, beside iceoryx2's `/tmp/iceoryx2`.
/// Created mode 1777 (sticky, like `/tmp`): every user can create the lock of
/// their own instances, and nobody can remove another user's.
pub const INSTANCE_LOCK_DIR: &str = "/tmp/encoder-estimator";

/// The lock file of `instance`.
pub fn instance_lock_path(instance: &str) -> PathBuf {
    Path::new(INSTANCE_LOCK_DIR).join(format!("{instance}.lock"))
}

/// Why the instance lock was not taken (the server's
/// `LockError::AlreadyRunning` and `LockError::Io`).
#[derive(Debug)]
pub(crate) enum LockError {
    /// Another live process holds the instance.
    AlreadyRunning(String),
    /// Its directory or file could not be made, opened or locked.
    Io {
        /// What was attempted.
        what: String,
        /// The operating system's error.
        source: io::Error,
    },
}

/// How often a lock that turned out to be on a replaced file is taken again
/// before giving up (each retry means another server exited or started in
/// between: more than a few in a row is not a race but a loop).
const LOCK_ATTEMPTS: usize = 8;

/// Takes an exclusive `flock` on `file` without waiting: `Ok(false)` when
/// another open file (of any process, this one included) holds it.
pub(crate) fn try_flock(file: &File) -> io::Result<bool> {
    // SAFETY: flock(2) on a descriptor `file` owns for the whole call; no memory is involved.
    let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(true);
    }
    let e = io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

/// Whether `path` still names the file `file` has open (same device and inode).
fn names_same_file(path: &Path, file: &File) -> bool {
    match (std::fs::symlink_metadata(path), file.metadata()) {
        (Ok(p), Ok(f)) => p.dev() == f.dev() && p.ino() == f.ino(),
        _ => false,
    }
}

/// Creates `dir` mode 1777 if missing. An existing one of this user with
/// another mode (0755: made by an older version) is opened up; one of another
/// user is left as it is (opening the lock file then says whose it is).
fn shared_dir(dir: &Path) -> Result<(), LockError> {
    let sticky = std::fs::Permissions::from_mode(0o1777);
    match std::fs::DirBuilder::new().mode(0o1777).create(dir) {
        // mkdir applied the umask (1755 under 022): set the mode itself.
        Ok(()) => std::fs::set_permissions(dir, sticky).map_err(|source| LockError::Io {
            what: format!("cannot make {} writable for every user", dir.display()),
            source,
        }),
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
            // SAFETY: geteuid has no preconditions and cannot fail.
            let me = unsafe { libc::geteuid() };
            // symlink_metadata: a link planted at this path is not followed
            // (its target is left alone; opening the lock file then fails).
            if let Ok(m) = std::fs::symlink_metadata(dir) {
                if m.is_dir() && m.uid() == me && m.mode() & 0o7777 != 0o1777 {
                    let _ = std::fs::set_permissions(dir, sticky);
                }
            }
            Ok(())
        }
        Err(source) => Err(LockError::Io {
            what: format!("cannot create {}", dir.display()),
            source,
        }),
    }
}

/// Opens `path` to lock it: created mode 0644 if missing; another user's
/// existing file, which this user may not write (or, in a sticky directory
/// under `fs.protected_regular`, not even open with `O_CREAT`), is opened
/// read-only: `flock` needs no write access. `O_NOFOLLOW`: the directory is
/// writable by everyone, so a symbolic link there is never followed.
fn open_lock_file(path: &Path) -> io::Result<File> {
    let read_write = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o644)
        .custom_flags(libc::O_NOFOLLOW)
        .open(path);
    match read_write {
        Err(e) if e.kind() == io::ErrorKind::PermissionDenied => std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NOFOLLOW)
            .open(path)
            // Neither: the lock is not ours to take (its file or the directory belongs to another user).
            .map_err(|e2| {
                if e2.kind() == io::ErrorKind::NotFound {
                    e
                } else {
                    e2
                }
            }),
        other => other,
    }
}

/// The instance's lock, held for the life of the server.
///
/// A server removes its lock file when it ends (a SIGKILLed one leaves it;
/// the next server takes it over). Removing it while held opens the classic
/// race: a starter that opened the old file before the removal gets the lock
/// on a file no path names any more, while another starter creates and
/// locks a new one. So after every successful `flock` the path is checked
/// to still name the locked file (fstat of the descriptor against stat of
/// the path); if not, the lock is dropped and taken again (at most
/// [`LOCK_ATTEMPTS`] times). Only the holder ever removes the file, so a
/// lock whose path checked out stays the instance's. (Never removing the
/// file would avoid the race too, but leave one file per instance ever
/// served: the test suite alone makes thousands.)
#[derive(Debug)]
pub(crate) struct InstanceLock {
    // Dropped after `Drop::drop` has removed the path: removed while still held.
    _file: File,
    path: PathBuf,
}

impl InstanceLock {
    /// The lock of `instance` in [`INSTANCE_LOCK_DIR`].
    pub(crate) fn acquire(instance: &str) -> Result<Self, LockError> {
        Self::acquire_in(Path::new(INSTANCE_LOCK_DIR), instance)
    }

    /// The lock of `instance` in `dir` (tests use their own).
    fn acquire_in(dir: &Path, instance: &str) -> Result<Self, LockError> {
        shared_dir(dir)?;
        let path = dir.join(format!("{instance}.lock"));
        for _ in 0..LOCK_ATTEMPTS {
            let file = match open_lock_file(&path) {
                Ok(f) => f,
                // Removed by a server that just ended, between our two opens.
                Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
                Err(source) if source.kind() == io::ErrorKind::PermissionDenied => {
                    return Err(LockError::Io {
                        what: format!(
                            "cannot open {}: another user's server probably holds instance `{instance}` (the lock file or its directory belongs to that user; run the servers and clients of an instance as one user)",
                            path.display()
                        ),
                        source,
                    });
                }
                Err(source) => {
                    return Err(LockError::Io {
                        what: format!("cannot open {}", path.display()),
                        source,
                    });
                }
            };
            let locked = try_flock(&file).map_err(|source| LockError::Io {
                what: format!("cannot lock {}", path.display()),
                source,
            })?;
            if !locked {
                return Err(LockError::AlreadyRunning(instance.to_owned()));
            }
            if names_same_file(&path, &file) {
                return Ok(Self { _file: file, path });
            }
            // Locked a file its holder removed on exit: drop it, take the current one.
        }
        Err(LockError::Io {
            what: format!(
                "cannot lock {}: the file was replaced {LOCK_ATTEMPTS} times while it was being locked",
                path.display()
            ),
            source: io::Error::from(io::ErrorKind::WouldBlock),
        })
    }
}

impl Drop for InstanceLock {
    fn drop(&mut self) {
        // While the descriptor (and so the lock) is still held: see the type's doc.
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::Scratch;

    #[test]
    fn instance_lock_refuses_a_second_holder_and_is_removed_at_drop_works() {
        let scratch = Scratch::new("lock-second");
        // Not there yet: acquire creates it, sticky and writable for all.
        let dir = scratch.join("locks");
        let sut = InstanceLock::acquire_in(&dir, "i").unwrap();
        let mode = std::fs::metadata(&dir).unwrap().mode() & 0o7777;
        assert_eq!(mode, 0o1777, "{mode:o}");
        // flock is per open file: a second open in this process conflicts too.
        let e = InstanceLock::acquire_in(&dir, "i").unwrap_err();
        assert!(
            matches!(&e, LockError::AlreadyRunning(i) if i == "i"),
            "{e:?}"
        );
        let e = crate::rt::server::ServerError::from(e);
        assert!(e.to_string().contains("already running"), "{e}");
        // Another instance is another lock.
        let other = InstanceLock::acquire_in(&dir, "j").unwrap();
        drop(sut);
        assert!(!dir.join("i.lock").exists(), "removed at drop");
        let again = InstanceLock::acquire_in(&dir, "i").unwrap();
        drop((again, other));
    }

    #[test]
    fn instance_lock_takes_over_a_file_a_killed_server_left_works() {
        let dir = Scratch::new("lock-left");
        std::fs::write(dir.join("i.lock"), b"").unwrap();
        let sut = InstanceLock::acquire_in(&dir, "i").unwrap();
        assert!(names_same_file(&dir.join("i.lock"), &sut._file));
    }

    #[test]
    fn names_same_file_sees_a_removed_or_replaced_lock_file_works() {
        let dir = Scratch::new("lock-replaced");
        let path = dir.join("i.lock");
        let old = open_lock_file(&path).unwrap();
        assert!(names_same_file(&path, &old));
        std::fs::remove_file(&path).unwrap();
        assert!(!names_same_file(&path, &old), "removed");
        let new = open_lock_file(&path).unwrap();
        assert!(!names_same_file(&path, &old), "replaced");
        assert!(names_same_file(&path, &new));
        // The race the check closes: the old file is free to lock, yet no
        // longer the instance's lock; the new one is what acquire takes.
        assert!(try_flock(&old).unwrap());
        let sut = InstanceLock::acquire_in(&dir, "i").unwrap();
        assert!(names_same_file(&path, &sut._file));
        assert!(!try_flock(&new).unwrap(), "the lock is on the current file");
    }

    #[test]
    fn open_lock_file_never_follows_a_symbolic_link_works() {
        let dir = Scratch::new("lock-symlink");
        let target = dir.join("target");
        std::os::unix::fs::symlink(&target, dir.join("i.lock")).unwrap();
        let e = InstanceLock::acquire_in(&dir, "i").unwrap_err();
        assert!(matches!(&e, LockError::Io { .. }), "{e:?}");
        assert!(!target.exists(), "followed the link");
    }
}
