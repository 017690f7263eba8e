//! The histogram directory of a run (`serve --hist-dir`): locked so that it is
//! one live server's, and emptied of the previous run's files by moving them
//! into `previous/<start>/` before the new run writes anything.
//!
//! Why: the evidence a killed server leaves is what its directory is for,
//! and a restarted server (systemd restarts one a second after a crash)
//! would otherwise truncate it at once. At most [`PREVIOUS_RUNS_KEPT`]
//! previous runs are kept, the oldest removed first, so a server restarted
//! every day does not fill the disk.

use crate::rt::lock::try_flock;
use std::fs::File;
use std::io::{self, Read};
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

/// The lock file inside the directory: an exclusive `flock` held for the
/// whole run. Never removed (it is the directory's, not a run's), so no
/// starter can lock a file that no longer has this name.
pub const LOCK_FILE: &str = ".lock";

/// The subdirectory the previous runs are moved to, one directory each.
pub const PREVIOUS_DIR: &str = "previous";

/// Previous runs kept under [`PREVIOUS_DIR`]; the oldest beyond this are
/// removed when a new run starts. Eight: a week of daily restarts and the run
/// before them; in a crash loop, the last eight crashes (the first one is
/// gone after eight more).
/// A count, not a size: the interval log grows about 3 KB a second while
/// frames arrive (measured: 19 KB for 6 s at T = 150 µs), ≈ 260 MB a day.
pub const PREVIOUS_RUNS_KEPT: usize = 8;

/// The files a run writes (`EvidenceWriter`), and what a kill can leave of
/// its atomic replaces (`.<name>.tmp`). Only these are moved: anything else
/// in the directory is the operator's.
const RUN_FILES: [&str; 5] = [
    "latency.hlog",
    "summary.json",
    "e2e.hgrm",
    "compute.hgrm",
    "wakeup.hgrm",
];

/// Suffixes tried after a previous run's name when that name is taken
/// (runs that started in the same second).
const MAX_SUFFIX: u32 = 1000;

/// The histogram directory, locked for this process's run (released by the
/// kernel when the process ends, however it ends).
#[derive(Debug)]
pub struct HistDirLock {
    _file: File,
    dir: PathBuf,
}

/// Where [`HistDirLock::keep_previous_run`] put the previous run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeptRun {
    /// `DIR/previous/<name>`: the previous run's files, as they were.
    pub path: PathBuf,
    /// Older runs removed to keep [`PREVIOUS_RUNS_KEPT`], oldest first.
    pub removed: Vec<PathBuf>,
    /// Why removing the older runs stopped, if it did (the run starts all
    /// the same: its own evidence is not at stake, only disk space).
    pub prune_error: Option<String>,
}

impl HistDirLock {
    /// Locks `dir` (which exists): `None` when another live process holds
    /// it; `Err` when its lock file cannot be opened or locked.
    pub fn acquire(dir: &Path) -> io::Result<Option<Self>> {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(dir.join(LOCK_FILE))?;
        Ok(try_flock(&file)?.then(|| Self {
            _file: file,
            dir: dir.to_owned(),
        }))
    }

    /// The directory locked.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Moves the previous run's files (if the directory holds any) into
    /// `previous/<name>/` — renames within the directory, nothing copied —
    /// where `<name>` is the run's start in UTC, `2026-12-22T08-01-02Z`
    /// (from `latency.hlog`'s `StartTime`, else the files' oldest
    /// modification time), with `-2`, `-3`, … when taken. Then removes the
    /// oldest previous runs beyond [`PREVIOUS_RUNS_KEPT`] (never the one just
    /// kept). `None` when there was nothing to keep.
    pub fn keep_previous_run(&self) -> io::Result<Option<KeptRun>> {
        let files = run_files_in(&self.dir);
        if files.is_empty() {
            return Ok(None);
        }
        let start = hlog_start_s(&self.dir.join("latency.hlog"))
            .or_else(|| oldest_mtime_s(&self.dir, &files))
            .unwrap_or(0);
        let previous = self.dir.join(PREVIOUS_DIR);
        std::fs::create_dir_all(&previous)?;
        let path = new_run_dir(&previous, &utc_name(start))?;
        for name in &files {
            std::fs::rename(self.dir.join(name), path.join(name))?;
        }
        let (removed, prune_error) = match prune(&previous, PREVIOUS_RUNS_KEPT, &path) {
            Ok(removed) => (removed, None),
            Err(e) => (
                Vec::new(),
                Some(format!(
                    "cannot remove the oldest of {}: {e}",
                    previous.display()
                )),
            ),
        };
        // The renames survive a power cut too (best effort: the run goes on without).
        for d in [&path, &previous, &self.dir] {
            let _ = File::open(d).and_then(|f| f.sync_all());
        }
        Ok(Some(KeptRun {
            path,
            removed,
            prune_error,
        }))
    }
}

/// The run files present in `dir` (regular files only).
fn run_files_in(dir: &Path) -> Vec<String> {
    RUN_FILES
        .iter()
        .flat_map(|n| [(*n).to_owned(), format!(".{n}.tmp")])
        .filter(|n| std::fs::symlink_metadata(dir.join(n)).is_ok_and(|m| m.file_type().is_file()))
        .collect()
}

/// The `#[StartTime: <s> (seconds since epoch)]` of an interval log's header, whole seconds.
fn hlog_start_s(path: &Path) -> Option<u64> {
    let mut head = Vec::with_capacity(1024);
    File::open(path)
        .ok()?
        .take(4096)
        .read_to_end(&mut head)
        .ok()?;
    let text = String::from_utf8_lossy(&head);
    let value = text
        .lines()
        .find_map(|l| l.strip_prefix("#[StartTime: "))?
        .split_whitespace()
        .next()?;
    let s: f64 = value.parse().ok()?;
    (s.is_finite() && s >= 0.0).then_some(s as u64)
}

/// The oldest modification time of `files` in `dir`, seconds since the epoch.
fn oldest_mtime_s(dir: &Path, files: &[String]) -> Option<u64> {
    files
        .iter()
        .filter_map(|n| std::fs::symlink_metadata(dir.join(n)).ok()?.modified().ok())
        .filter_map(|t| t.duration_since(UNIX_EPOCH).ok())
        .map(|d| d.as_secs())
        .min()
}

/// Creates `previous/<base>` or, when taken, `<base>-2`, `<base>-3`, ….
fn new_run_dir(previous: &Path, base: &str) -> io::Result<PathBuf> {
    for n in 1..=MAX_SUFFIX {
        let name = if n == 1 {
            base.to_owned()
        } else {
            format!("{base}-{n}")
        };
        let path = previous.join(name);
        match std::fs::create_dir(&path) {
            Ok(()) => return Ok(path),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(e),
        }
    }
    Err(io::Error::new(
        io::ErrorKind::AlreadyExists,
        format!("{MAX_SUFFIX} previous runs named {base}"),
    ))
}

/// Removes the oldest run directories in `previous` until at most `keep`
/// remain, never `spare` (the run just kept: its name could sort oldest after
/// the clock went back). Only names this module makes count; anything else
/// there is left alone. Returns what was removed, oldest first.
fn prune(previous: &Path, keep: usize, spare: &Path) -> io::Result<Vec<PathBuf>> {
    let mut runs: Vec<((String, u32), PathBuf)> = std::fs::read_dir(previous)?
        .filter_map(Result::ok)
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter_map(|e| Some((run_order(e.file_name().to_str()?)?, e.path())))
        .collect();
    runs.sort();
    let excess = runs.len().saturating_sub(keep);
    let mut removed = Vec::new();
    for (_, path) in runs.into_iter().filter(|(_, p)| p != spare).take(excess) {
        std::fs::remove_dir_all(&path)?;
        removed.push(path);
    }
    Ok(removed)
}

/// Length of [`utc_name`]'s output: `YYYY-MM-DDTHH-MM-SSZ`.
const STAMP_LEN: usize = 20;

/// The sort key of a run directory's name (`<stamp>` or `<stamp>-<n>`, n ≥ 2):
/// its start, then its suffix (so `-10` comes after `-9`). `None` for any other name.
fn run_order(name: &str) -> Option<(String, u32)> {
    let stamp = name.get(..STAMP_LEN)?;
    let shape_ok = stamp.bytes().enumerate().all(|(i, b)| match i {
        4 | 7 | 13 | 16 => b == b'-',
        10 => b == b'T',
        19 => b == b'Z',
        _ => b.is_ascii_digit(),
    });
    if !shape_ok {
        return None;
    }
    let n = match &name[STAMP_LEN..] {
        "" => 1,
        rest => {
            let digits = rest.strip_prefix('-')?;
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                return None;
            }
            digits.parse().ok()?
        }
    };
    Some((stamp.to_owned(), n))
}

/// `secs` since the epoch as `YYYY-MM-DDTHH-MM-SSZ` (UTC; `-` for `:` so
/// the name is a portable file name; sorts as the time does up to year 9999).
pub fn utc_name(secs: u64) -> String {
    const LAST: u64 = 253_402_300_799; // 9999-12-31T23:59:59Z
    let secs = secs.min(LAST);
    let days = secs / 86_400;
    let of_day = secs % 86_400;
    let (y, m, d) = civil_from_days(days);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}-{:02}-{:02}Z",
        of_day / 3600,
        of_day % 3600 / 60,
        of_day % 60
    )
}

/// Year, month, day of `days` since 1970-01-01 (proleptic Gregorian; Howard
/// Hinnant's `civil_from_days`, for days ≥ 0).
fn civil_from_days(days: u64) -> (u64, u64, u64) {
    let z = days + 719_468;
    let era = z / 146_097;
    let doe = z % 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + u64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::Scratch;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn utc_name_formats_known_instants_works() {
        assert_eq!(utc_name(0), "1970-01-01T00-00-00Z");
        // date -u -d @1798012862 +%FT%H-%M-%SZ
        assert_eq!(utc_name(1_798_012_862), "2026-12-23T08-01-02Z");
        assert_eq!(utc_name(951_782_400), "2000-02-29T00-00-00Z");
        assert_eq!(utc_name(u64::MAX), "9999-12-31T23-59-59Z");
        assert!(utc_name(1_798_012_862) < utc_name(1_798_012_863));
    }

    #[test]
    fn run_order_sorts_suffixes_numerically_and_ignores_other_names_works() {
        let a = run_order("2026-12-22T08-01-02Z").unwrap();
        let b = run_order("2026-12-22T08-01-02Z-9").unwrap();
        let c = run_order("2026-12-22T08-01-02Z-10").unwrap();
        assert!(a < b && b < c, "{a:?} {b:?} {c:?}");
        for other in [
            "notes",
            "2026-12-22T08-01-02",
            "2026-12-22T08-01-02Z-",
            "2026-12-22T08-01-02Zx",
        ] {
            assert_eq!(run_order(other), None, "{other}");
        }
    }

    #[test]
    fn prune_keeps_the_eight_most_recent_of_nine_runs_works() {
        let previous = Scratch::new("histdir-prune");
        let mut all = Vec::new();
        for day in 1..=9 {
            let name = format!("2026-12-{day:02}T00-00-00Z");
            std::fs::create_dir(previous.join(&name)).unwrap();
            std::fs::write(previous.join(&name).join("summary.json"), b"{}").unwrap();
            all.push(name);
        }
        std::fs::create_dir(previous.join("operator-notes")).unwrap();
        let newest = previous.join(&all[8]);
        let removed = prune(&previous, PREVIOUS_RUNS_KEPT, &newest).unwrap();
        assert_eq!(removed, vec![previous.join(&all[0])]);
        let mut expected: Vec<String> = all[1..].to_vec();
        expected.push("operator-notes".to_owned());
        expected.sort();
        assert_eq!(names(&previous), expected);
        // Already within the limit: nothing more goes.
        assert!(
            prune(&previous, PREVIOUS_RUNS_KEPT, &newest)
                .unwrap()
                .is_empty()
        );
    }

    #[test]
    fn prune_never_removes_the_run_just_kept_works() {
        // The clock went back (no RTC until NTP): the run just kept sorts oldest.
        let previous = Scratch::new("histdir-spare");
        for name in [
            "1970-01-01T00-00-05Z",
            "2026-12-01T00-00-00Z",
            "2026-12-02T00-00-00Z",
        ] {
            std::fs::create_dir(previous.join(name)).unwrap();
        }
        let just_kept = previous.join("1970-01-01T00-00-05Z");
        let removed = prune(&previous, 2, &just_kept).unwrap();
        assert_eq!(removed, vec![previous.join("2026-12-01T00-00-00Z")]);
        assert!(just_kept.is_dir());
    }

    #[test]
    fn keep_previous_run_moves_the_files_and_names_them_by_start_works() {
        let dir = Scratch::new("histdir-keep");
        let hlog = b"#[Logged with encoder-estimator 0.1.0]\n#[Histogram log format version 1.3]\n#[StartTime: 1798012862.250 (seconds since epoch)]\n";
        std::fs::write(dir.join("latency.hlog"), hlog).unwrap();
        std::fs::write(dir.join("summary.json"), b"{\"frames\": 7}\n").unwrap();
        std::fs::write(dir.join(".summary.json.tmp"), b"{\"fr").unwrap();
        std::fs::write(dir.join("README"), b"the operator's").unwrap();
        let sut = HistDirLock::acquire(&dir).unwrap().unwrap();
        let kept = sut.keep_previous_run().unwrap().expect("a previous run");
        let run = dir.join("previous/2026-12-23T08-01-02Z");
        assert_eq!(
            kept,
            KeptRun {
                path: run.clone(),
                removed: vec![],
                prune_error: None,
            }
        );
        assert_eq!(std::fs::read(run.join("latency.hlog")).unwrap(), hlog);
        assert_eq!(
            std::fs::read(run.join("summary.json")).unwrap(),
            b"{\"frames\": 7}\n"
        );
        assert_eq!(
            std::fs::read(run.join(".summary.json.tmp")).unwrap(),
            b"{\"fr"
        );
        // The directory is fresh but for the lock, the operator's file and previous/.
        assert_eq!(names(&dir), [".lock", "README", "previous"]);
        assert_eq!(
            sut.keep_previous_run().unwrap(),
            None,
            "nothing left to keep"
        );
        // A second run that started in the same second gets a suffix.
        std::fs::write(dir.join("latency.hlog"), hlog).unwrap();
        let again = sut.keep_previous_run().unwrap().unwrap();
        assert_eq!(again.path, dir.join("previous/2026-12-23T08-01-02Z-2"));
    }

    #[test]
    fn keep_previous_run_without_a_log_names_the_run_by_its_files_mtime_works() {
        let dir = Scratch::new("histdir-mtime");
        let file = dir.join("summary.json");
        std::fs::write(&file, b"{}").unwrap();
        let t = UNIX_EPOCH + std::time::Duration::from_secs(1_798_012_862);
        File::options()
            .write(true)
            .open(&file)
            .unwrap()
            .set_modified(t)
            .unwrap();
        let sut = HistDirLock::acquire(&dir).unwrap().unwrap();
        let kept = sut.keep_previous_run().unwrap().unwrap();
        assert_eq!(kept.path, dir.join("previous/2026-12-23T08-01-02Z"));
    }

    #[test]
    fn keep_previous_run_removes_the_oldest_beyond_eight_works() {
        let dir = Scratch::new("histdir-nine");
        let sut = HistDirLock::acquire(&dir).unwrap().unwrap();
        let mut kept = Vec::new();
        for i in 0..=PREVIOUS_RUNS_KEPT as u64 {
            let start = 1_798_012_862 + i * 86_400;
            std::fs::write(
                dir.join("latency.hlog"),
                format!("#[StartTime: {start}.000 (seconds since epoch)]\n"),
            )
            .unwrap();
            kept.push(sut.keep_previous_run().unwrap().unwrap());
        }
        let last = kept.last().unwrap();
        assert_eq!(last.removed, vec![kept[0].path.clone()]);
        assert!(!kept[0].path.exists());
        assert_eq!(names(&dir.join(PREVIOUS_DIR)).len(), PREVIOUS_RUNS_KEPT);
    }

    #[test]
    fn hist_dir_lock_refuses_a_second_holder_works() {
        let dir = Scratch::new("histdir-second");
        let first = HistDirLock::acquire(&dir).unwrap().unwrap();
        assert!(
            HistDirLock::acquire(&dir).unwrap().is_none(),
            "locked twice"
        );
        drop(first);
        let again = HistDirLock::acquire(&dir).unwrap().unwrap();
        assert_eq!(again.dir(), &*dir);
    }
}
