//! Start-up checks of what a run needs outside the process, made before any
//! iceoryx2 service, instance lock or thread exists: `/dev/shm` has room for
//! the instance's shared memory, and the output directory is this server's
//! alone (locked: see [`crate::rt::hist_dir`]) and can be written. A failed
//! check is one line and exit 1, like a bad configuration; nothing is left
//! behind but the directory and its lock file.
//!
//! Why `/dev/shm` is checked in advance: iceoryx2 0.10 sizes a segment with
//! `ftruncate`, which succeeds on a tmpfs far too small for it (the file is
//! sparse); the pages are only allocated when the publisher first writes a
//! sample — and then the process dies of **SIGBUS**. Measured here: a server
//! for 4096 axes starts "fine" on a 300 KiB `/dev/shm`, and the `source`
//! feeding it dies with `Bus error` (exit 135) at its first frame. So the
//! server compares the space the instance will touch with `statvfs` first,
//! and installs a SIGBUS handler that says what most likely happened if the
//! space goes away later.

use crate::ipc::abi::{AxisEstimate, AxisSample, EstimateHeader, SampleHeader};
use crate::ipc::qos;
use crate::rt::hist_dir::HistDirLock;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// Where iceoryx2 puts its shared-memory segments on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// iceoryx2's default of samples a subscriber may hold at once (the crate does not change it).
const SUBSCRIBER_MAX_BORROWED_SAMPLES: usize = 2;

/// Per-sample overhead of a data segment beyond header and payload (iceoryx2
/// 0.10's alignment and bookkeeping), bytes. Calibrated with this crate's QoS
/// (1 058 samples per segment): the estimates segment measured 317 543 B for
/// 8 axes, 1 739 495 B for 64 and 104 120 039 B for 4096 axes, i.e. exactly
/// 1 058 samples × 24 B per axis plus 114 407 B (108.1 B per sample, of which
/// the 56 B `EstimateHeader`); the samples segment 224 439, 1 172 407 and
/// 69 426 103 B, 1 058 × 16 B per axis plus 89 015 B (84.1 B per sample, of
/// which the 32 B `SampleHeader`). 64 B beyond the header covers both.
const SAMPLE_OVERHEAD: usize = 64;

/// Everything of an instance besides the two data segments, measured
/// 538 425 B for the server alone (the stats publisher's segment 253 590 B,
/// a second data segment of 258 302 B, the dynamic service segments of
/// ~4.3 KiB, the event and node segments), plus 278 250 B per subscriber
/// connection (the server's to the source; a monitor or recorder adds its
/// own): 1 MiB, rounded up.
const FIXED_BYTES: u64 = 1 << 20;

/// The shared memory an instance needs, bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShmNeed {
    /// The server's own segments (the estimates publisher's, the stats publisher's, the services').
    pub server: u64,
    /// One `source`'s samples publisher segment.
    pub source: u64,
}

impl ShmNeed {
    /// Server and one source.
    pub fn total(&self) -> u64 {
        self.server + self.source
    }
}

/// Samples a publisher's data segment holds: every subscriber's buffer and
/// borrows, the history and the publisher's own loans (iceoryx2 0.10's sizing;
/// 1 058 with this crate's QoS, confirmed by the measurements above).
pub fn samples_per_segment() -> usize {
    qos::MAX_SUBSCRIBERS * (qos::SUBSCRIBER_MAX_BUFFER_SIZE + SUBSCRIBER_MAX_BORROWED_SAMPLES)
        + qos::HISTORY_SIZE
        + qos::MAX_LOANED_SAMPLES
}

/// The shared memory an instance with `axes` axes needs (estimate, rounded up to pages).
pub fn shm_needed(axes: usize) -> ShmNeed {
    let pages = |b: usize| (b as u64).div_ceil(4096) * 4096;
    let n = samples_per_segment();
    let estimates = n
        * (axes * core::mem::size_of::<AxisEstimate>()
            + core::mem::size_of::<EstimateHeader>()
            + SAMPLE_OVERHEAD);
    let samples = n
        * (axes * core::mem::size_of::<AxisSample>()
            + core::mem::size_of::<SampleHeader>()
            + SAMPLE_OVERHEAD);
    ShmNeed {
        server: pages(estimates) + FIXED_BYTES,
        source: pages(samples),
    }
}

/// Free space of the file system holding `path`, bytes (what an unprivileged writer may use).
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes())
        .map_err(|_| std::io::Error::from(std::io::ErrorKind::InvalidInput))?;
    // SAFETY: an all-zero statvfs is a valid value of this plain C struct.
    let mut st: libc::statvfs = unsafe { core::mem::zeroed() };
    // SAFETY: `c` is a NUL-terminated path; `st` is a valid, writable statvfs.
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(st.f_bavail as u64 * st.f_frsize as u64)
}

fn kib(b: u64) -> String {
    if b >= 1 << 20 {
        format!("{:.1} MiB", b as f64 / f64::from(1 << 20))
    } else {
        format!("{} KiB", b.div_ceil(1024))
    }
}

/// Why a start-up check refused the run. `Display` says what failed and
/// where; [`source`](std::error::Error::source) is the operating system's error.
#[derive(Debug)]
#[non_exhaustive]
pub enum PreflightError {
    /// The free space of the shared-memory directory could not be read (`statvfs`).
    ShmUnchecked {
        /// The directory (`/dev/shm`).
        dir: PathBuf,
        /// The operating system's error.
        source: io::Error,
    },
    /// The shared-memory file system has less free space than the instance needs.
    ShmTooSmall {
        /// The directory (`/dev/shm`).
        dir: PathBuf,
        /// The instance's axes.
        axes: usize,
        /// Free bytes there.
        free: u64,
        /// What the instance needs.
        need: ShmNeed,
    },
    /// The histogram directory could not be created, locked, written or
    /// cleaned, or the previous run's files in it could not be moved aside.
    HistDir {
        /// The directory.
        dir: PathBuf,
        /// The step that failed.
        step: HistDirStep,
        /// The operating system's error.
        source: io::Error,
    },
    /// Another running server holds the histogram directory's lock: two runs
    /// would overwrite each other's files.
    HistDirInUse {
        /// The directory.
        dir: PathBuf,
    },
}

/// The step of [`check_hist_dir`] (or of keeping the previous run) that failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum HistDirStep {
    /// Creating the directory (and its parents).
    Create,
    /// Opening or locking its lock file ([`crate::rt::hist_dir::LOCK_FILE`]).
    Lock,
    /// Writing and syncing a probe file in it.
    Write,
    /// Removing the probe file.
    Remove,
    /// Moving the previous run's files into [`crate::rt::hist_dir::PREVIOUS_DIR`].
    KeepPrevious,
}

impl core::fmt::Display for HistDirStep {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::Create => "cannot create the directory",
            Self::Lock => "cannot lock it",
            Self::Write => "cannot write there",
            Self::Remove => "cannot remove a file there",
            Self::KeepPrevious => "cannot move the previous run's files into previous/",
        })
    }
}

impl core::fmt::Display for PreflightError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::ShmUnchecked { dir, .. } => write!(
                f,
                "cannot check the free space of {} (iceoryx2's shared memory)",
                dir.display()
            ),
            Self::ShmTooSmall {
                dir,
                axes,
                free,
                need,
            } => write!(
                f,
                "{} has {} free, but an instance with {axes} axes needs about {} of shared memory ({} for the server, {} for one source); free space there or mount a larger tmpfs (e.g. `mount -o remount,size=1G {}`)",
                dir.display(),
                kib(*free),
                kib(need.total()),
                kib(need.server),
                kib(need.source),
                dir.display(),
            ),
            Self::HistDir { dir, step, .. } => {
                write!(f, "histogram directory {}: {step}", dir.display())
            }
            Self::HistDirInUse { dir } => write!(
                f,
                "histogram directory {} is in use by another running server",
                dir.display()
            ),
        }
    }
}

impl std::error::Error for PreflightError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::ShmUnchecked { source, .. } | Self::HistDir { source, .. } => Some(source),
            Self::ShmTooSmall { .. } | Self::HistDirInUse { .. } => None,
        }
    }
}

/// Refuses when the file system of `shm_dir` has less free space than `axes` axes need.
pub fn check_shm(shm_dir: &Path, axes: usize) -> Result<(), PreflightError> {
    let need = shm_needed(axes);
    let free = free_bytes(shm_dir).map_err(|source| PreflightError::ShmUnchecked {
        dir: shm_dir.to_owned(),
        source,
    })?;
    if free < need.total() {
        return Err(PreflightError::ShmTooSmall {
            dir: shm_dir.to_owned(),
            axes,
            free,
            need,
        });
    }
    Ok(())
}

/// Creates `dir` if missing, locks it for this run (refused when another
/// live server holds it) and proves it writable by writing, syncing and
/// removing a probe file. The lock lasts as long as the returned value.
pub fn check_hist_dir(dir: &Path) -> Result<HistDirLock, PreflightError> {
    let fail = |step: HistDirStep, source: io::Error| PreflightError::HistDir {
        dir: dir.to_owned(),
        step,
        source,
    };
    std::fs::create_dir_all(dir).map_err(|e| fail(HistDirStep::Create, e))?;
    // Before anything is written: a live server's files are never touched.
    let lock = HistDirLock::acquire(dir)
        .map_err(|e| fail(HistDirStep::Lock, e))?
        .ok_or_else(|| PreflightError::HistDirInUse {
            dir: dir.to_owned(),
        })?;
    let probe = dir.join(format!(".write-test-{}", std::process::id()));
    let written = std::fs::File::create(&probe).and_then(|mut f| {
        f.write_all(b"encoder-estimator write test\n")?;
        f.sync_data()
    });
    let removed = std::fs::remove_file(&probe);
    written.map_err(|e| fail(HistDirStep::Write, e))?;
    removed.map_err(|e| fail(HistDirStep::Remove, e))?;
    Ok(lock)
}

const SIGBUS_MESSAGE: &[u8] = b"encoder-estimator: fatal: bus error (SIGBUS) touching shared memory: most likely /dev/shm is full (iceoryx2 segments are sparse files whose pages are allocated on first write); free space in /dev/shm or enlarge it\n";

extern "C" fn on_sigbus(_: libc::c_int) {
    // SAFETY: write(2) and raise(3) are async-signal-safe; the message is a
    // static buffer. SA_RESETHAND restored the default action, so the raise
    // ends the process with SIGBUS as before (exit status and core dump kept).
    unsafe {
        let _ = libc::write(2, SIGBUS_MESSAGE.as_ptr().cast(), SIGBUS_MESSAGE.len());
        libc::raise(libc::SIGBUS);
    }
}

/// Makes a SIGBUS print what most likely caused it before the process dies of it.
pub fn install_sigbus_message() {
    // SAFETY: an all-zero sigaction is valid; the handler only calls
    // async-signal-safe functions; SA_RESETHAND makes it run at most once.
    unsafe {
        let mut sa: libc::sigaction = core::mem::zeroed();
        sa.sa_sigaction = on_sigbus as *const () as usize;
        sa.sa_flags = libc::SA_RESETHAND;
        libc::sigemptyset(&mut sa.sa_mask);
        let _ = libc::sigaction(libc::SIGBUS, &sa, core::ptr::null_mut());
    }
}

/// Every start-up check of a server run (call first: nothing exists yet).
/// Returns the histogram directory's lock, to hold for the whole run.
pub fn check(axes: usize, hist_dir: Option<&Path>) -> Result<Option<HistDirLock>, PreflightError> {
    // Shared memory first: a refusal then leaves no histogram directory behind either.
    check_shm(Path::new(SHM_DIR), axes)?;
    let lock = hist_dir.map(check_hist_dir).transpose()?;
    install_sigbus_message();
    Ok(lock)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shm_needed_covers_the_measured_segments() {
        // iceoryx2 0.10's sizing of a data segment, from the QoS: every
        // subscriber's buffer and borrows, the history, the publisher's loans.
        assert_eq!(samples_per_segment(), 16 * (64 + 2) + 2);
        let n = samples_per_segment() as u64;
        // Measured here with iceoryx2 0.10 (`ls -l /dev/shm` of a running
        // `serve --axes N` fed by `source --axes N`): the estimates and the
        // samples publishers' data segments.
        for (axes, estimates, samples) in [
            (8usize, 317_543u64, 224_439u64),
            (64, 1_739_495, 1_172_407),
            (4096, 104_120_039, 69_426_103),
        ] {
            let sut = shm_needed(axes);
            let server = sut.server - FIXED_BYTES;
            assert!(server >= estimates, "{axes} axes: {sut:?} < {estimates}");
            assert!(sut.source >= samples, "{axes} axes: {sut:?} < {samples}");
            // …and not wildly more: within 16 B per sample and a page.
            assert!(server < estimates + 16 * n + 4096, "{axes}: {sut:?}");
            assert!(sut.source < samples + 16 * n + 4096, "{axes}: {sut:?}");
        }
    }

    #[test]
    fn check_hist_dir_creates_missing_dirs_and_refuses_proc() {
        let base = crate::scratch::Scratch::new("preflight");
        let sut = base.join("a/b");
        let lock = check_hist_dir(&sut).unwrap();
        assert!(sut.is_dir());
        let left: Vec<_> = std::fs::read_dir(&sut)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, [".lock"], "probe left behind");
        // Held: a second server is refused before it writes anything.
        let e = check_hist_dir(&sut).unwrap_err();
        assert!(matches!(&e, PreflightError::HistDirInUse { .. }), "{e:?}");
        assert_eq!(
            e.to_string(),
            format!(
                "histogram directory {} is in use by another running server",
                sut.display()
            )
        );
        drop((lock, base));
        let e = check_hist_dir(Path::new("/proc/nope")).unwrap_err();
        assert!(
            matches!(
                &e,
                PreflightError::HistDir {
                    step: HistDirStep::Create,
                    ..
                }
            ),
            "{e:?}"
        );
        let line = crate::log::chain(&e);
        assert!(
            line.starts_with("histogram directory /proc/nope: cannot create the directory: ")
                && !line.contains('\n'),
            "{line}"
        );
    }

    #[test]
    fn check_shm_names_the_size_needed() {
        // Whatever /dev/shm has free, 2^40 axes do not fit; the message names the need.
        let e = check_shm(Path::new("/"), 1 << 36).unwrap_err().to_string();
        assert!(e.contains("axes needs about") && e.contains("MiB"), "{e}");
    }
}
