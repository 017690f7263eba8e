//! The bench's side channel for the instant each frame was published.
//!
//! `sample_time_ns` is the instant a frame's counts describe (the source's
//! due time `t0 + k·T`), not when the source got round to sending it; the
//! bench wants both: the age of the data at the subscriber (receive −
//! `sample_time_ns`) and the transport's delivery latency (receive − the
//! publish instant), which leaves the source's own wake-up lateness out. The
//! bench creates a file of one `u64` per frame; the source (`--publish-times`)
//! stores each frame's publish instant (CLOCK_MONOTONIC ns) at index
//! `sequence − first_sequence` just before it sends the frame, and the
//! subscriber (`bench-child --publish-times`) reads it when the frame
//! arrives. Both map the file shared: a store and a load, no system call, in
//! their per-frame loops.

use anyhow::{Context, bail};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

/// A shared mapping of `len` `u64` slots.
#[derive(Debug)]
pub(crate) struct PublishTimes {
    ptr: *mut AtomicU64,
    len: usize,
}

impl PublishTimes {
    /// Creates (or truncates) `path` with `len` zeroed slots.
    pub(crate) fn create(path: &Path, len: u64) -> anyhow::Result<()> {
        let f = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        f.set_len(len.saturating_mul(8))
            .with_context(|| format!("cannot size {}", path.display()))?;
        Ok(())
    }

    /// Maps `path` (made by [`create`](Self::create)) for reading and writing.
    pub(crate) fn open(path: &Path) -> anyhow::Result<Self> {
        use std::os::fd::AsRawFd;
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let bytes = f.metadata()?.len() as usize;
        let len = bytes / 8;
        if len == 0 {
            bail!("{}: empty", path.display());
        }
        // SAFETY: a fresh shared mapping of the whole file (its length a multiple
        // of 8 up to `bytes`); the kernel picks the address. The mapping outlives
        // the file descriptor, and is unmapped in `Drop`.
        let p = unsafe {
            libc::mmap(
                core::ptr::null_mut(),
                len * 8,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                f.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            bail!(
                "cannot map {}: {}",
                path.display(),
                std::io::Error::last_os_error()
            );
        }
        Ok(Self { ptr: p.cast(), len })
    }

    fn slot(&self, index: u64) -> Option<&AtomicU64> {
        let i = usize::try_from(index).ok().filter(|&i| i < self.len)?;
        // SAFETY: `i < len` slots of a live, page-aligned mapping; AtomicU64 has
        // the size and alignment of u64, and every access is atomic.
        Some(unsafe { &*self.ptr.add(i) })
    }

    /// Stores the publish instant of frame `index` (out of range: ignored).
    #[inline]
    pub(crate) fn set(&self, index: u64, publish_ns: u64) {
        if let Some(s) = self.slot(index) {
            s.store(publish_ns, Ordering::Release);
        }
    }

    /// The publish instant of frame `index`, if the source stored one.
    #[inline]
    pub(crate) fn get(&self, index: u64) -> Option<u64> {
        self.slot(index)
            .map(|s| s.load(Ordering::Acquire))
            .filter(|&t| t != 0)
    }
}

impl Drop for PublishTimes {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `open`, unmapped once.
        unsafe { libc::munmap(self.ptr.cast(), self.len * 8) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn publish_times_are_shared_between_mappings_works() {
        let dir = std::env::temp_dir().join(format!("ee-publish-times-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t");
        PublishTimes::create(&path, 4).unwrap();
        let writer = PublishTimes::open(&path).unwrap();
        let sut = PublishTimes::open(&path).unwrap();
        assert_eq!(sut.get(2), None);
        writer.set(2, 12_345);
        writer.set(9, 1); // beyond the file: ignored
        assert_eq!(sut.get(2), Some(12_345));
        assert_eq!(sut.get(9), None);
        drop((writer, sut));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
