//! Latency histograms, deadline accounting and their export.
//!
//! The real-time thread records into a pre-allocated [`LatencySet`] (no
//! allocation: the histograms have fixed bounds) and, once a second, hands
//! the whole set to the reporter thread in exchange for an empty one. The
//! reporter merges intervals into totals, writes the HdrHistogram interval
//! log, and at exit the percentile distributions (`.hgrm`) and
//! `summary.json`.
//!
//! All values are recorded in nanoseconds with 3 significant figures; the
//! text exports (`.hgrm`, the interval log's max column) are in microseconds.

use crate::counters::Counters;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use serde::Serialize;
use std::io::Write;
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Highest trackable latency, ns (10 s). Larger values are clamped and counted.
pub const HIST_MAX_NS: u64 = 10_000_000_000;
/// Significant figures.
pub const HIST_SIGFIG: u8 = 3;

/// A histogram with this crate's bounds.
pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, HIST_MAX_NS, HIST_SIGFIG).expect("static bounds are valid")
}

/// Record `v` ns, clamping into the trackable range; returns false when clamped.
#[inline]
pub fn record_clamped(h: &mut Histogram<u64>, v: u64) -> bool {
    let c = v.clamp(1, HIST_MAX_NS);
    // Cannot fail: `c` is within the bounds the histogram was built with.
    let _ = h.record(c);
    c == v
}

/// The three histograms of one interval (or of the whole run).
#[derive(Debug, Clone)]
pub struct LatencySet {
    /// publish − sample time.
    pub e2e: Histogram<u64>,
    /// publish − receive.
    pub compute: Histogram<u64>,
    /// receive − sample time: how late the loop had the frame in hand.
    pub wakeup: Histogram<u64>,
    /// Where compute goes, part 1: receive → checked (ABI, sequence and input checks, de-interleave).
    pub check: Histogram<u64>,
    /// Part 2: checked → stepped (the filter banks).
    pub filter: Histogram<u64>,
    /// Part 3: stepped → sent (estimates written into shared memory, header, send, notify).
    pub publish: Histogram<u64>,
    /// How far each frame's sample time moved per sequence step (the source's
    /// period as its sample times say it), ns.
    pub sample_step: Histogram<u64>,
    /// How far each frame's sample time lay behind the period grid's earliest
    /// phase (the source's jitter), ns.
    pub sample_lateness: Histogram<u64>,
    /// Of the frames whose e2e exceeded the budget (the `misses` counter,
    /// which the loop keeps: [`record`](Self::record) says which frame
    /// missed), those already older than the budget when the loop had them
    /// in hand (`wakeup` over it): the source sent them late.
    pub late_arrivals: u64,
    /// Values clamped to the histogram range.
    pub clamped: u64,
    /// CLOCK_MONOTONIC ns of the interval start.
    pub start_ns: u64,
}

impl LatencySet {
    /// Empty set, interval starting at `start_ns`.
    pub fn new(start_ns: u64) -> Self {
        Self {
            e2e: new_histogram(),
            compute: new_histogram(),
            wakeup: new_histogram(),
            check: new_histogram(),
            filter: new_histogram(),
            publish: new_histogram(),
            sample_step: new_histogram(),
            sample_lateness: new_histogram(),
            late_arrivals: 0,
            clamped: 0,
            start_ns,
        }
    }

    /// Record one frame. Returns whether it missed the budget (e2e over
    /// it: one more for the `misses` counter). No allocation.
    #[inline]
    #[must_use = "a frame over the budget is a miss to count"]
    pub fn record(&mut self, e2e: u64, compute: u64, wakeup: u64, budget_ns: u64) -> bool {
        let ok = record_clamped(&mut self.e2e, e2e)
            & record_clamped(&mut self.compute, compute)
            & record_clamped(&mut self.wakeup, wakeup);
        self.clamped += u64::from(!ok);
        self.late_arrivals += u64::from(wakeup > budget_ns);
        e2e > budget_ns
    }

    /// Record where one frame's compute time went (see [`check`](Self::check)). No allocation.
    #[inline]
    pub fn record_breakdown(&mut self, check: u64, filter: u64, publish: u64) {
        let ok = record_clamped(&mut self.check, check)
            & record_clamped(&mut self.filter, filter)
            & record_clamped(&mut self.publish, publish);
        self.clamped += u64::from(!ok);
    }

    /// Record how one frame's sample time stood against the period grid (0,
    /// the common lateness, is kept as 1 ns, and not counted in `clamped`,
    /// which is about latencies). No allocation.
    #[inline]
    pub fn record_sample_timing(&mut self, step_ns: u64, lateness_ns: u64) {
        record_clamped(&mut self.sample_step, step_ns);
        record_clamped(&mut self.sample_lateness, lateness_ns);
    }

    /// Empty it for reuse (no allocation).
    pub fn reset(&mut self, start_ns: u64) {
        self.e2e.reset();
        self.compute.reset();
        self.wakeup.reset();
        self.check.reset();
        self.filter.reset();
        self.publish.reset();
        self.sample_step.reset();
        self.sample_lateness.reset();
        self.late_arrivals = 0;
        self.clamped = 0;
        self.start_ns = start_ns;
    }

    /// Start an empty set's interval at `start_ns`: what the real-time loop
    /// does with a set the reporter gave back already emptied ([`reset`](Self::reset)
    /// writes every bucket of eight histograms, about 1.6 MB: ~20 µs even in
    /// cache, too long for the loop).
    pub fn restart(&mut self, start_ns: u64) {
        debug_assert!(self.e2e.is_empty() && self.compute.is_empty() && self.late_arrivals == 0);
        self.start_ns = start_ns;
    }

    /// Add another set into this one.
    pub fn add(&mut self, other: &LatencySet) {
        // Same bounds on both sides: `add` cannot fail.
        let _ = self.e2e.add(&other.e2e);
        let _ = self.compute.add(&other.compute);
        let _ = self.wakeup.add(&other.wakeup);
        let _ = self.check.add(&other.check);
        let _ = self.filter.add(&other.filter);
        let _ = self.publish.add(&other.publish);
        let _ = self.sample_step.add(&other.sample_step);
        let _ = self.sample_lateness.add(&other.sample_lateness);
        self.late_arrivals += other.late_arrivals;
        self.clamped += other.clamped;
    }
}

/// p50 … max of a histogram, ns (the JSON shape of `summary.json` and `bench --json`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Percentiles {
    /// Median.
    pub p50: u64,
    /// 90th percentile.
    pub p90: u64,
    /// 99th.
    pub p99: u64,
    /// 99.9th.
    pub p999: u64,
    /// 99.99th.
    pub p9999: u64,
    /// Largest value.
    pub max: u64,
}

impl Percentiles {
    /// From a histogram (zeros when empty).
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            p50: h.value_at_quantile(0.5),
            p90: h.value_at_quantile(0.9),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            p9999: h.value_at_quantile(0.9999),
            max: h.max(),
        }
    }
}

/// Write `h` as HdrHistogram's `outputPercentileDistribution` text (values in µs,
/// 5 ticks per half distance), the format the public HdrHistogram plotter reads.
pub fn write_hgrm(h: &Histogram<u64>, out: &mut impl Write) -> std::io::Result<()> {
    const SCALE: f64 = 1000.0;
    writeln!(
        out,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    )?;
    let mut total = 0u64;
    if !h.is_empty() {
        for v in h.iter_quantiles(5) {
            total += v.count_since_last_iteration();
            let q = v.quantile_iterated_to();
            let value = h.highest_equivalent(v.value_iterated_to()) as f64 / SCALE;
            if q < 1.0 {
                writeln!(
                    out,
                    "{value:12.3} {q:2.12} {total:10} {:14.2}",
                    1.0 / (1.0 - q)
                )?;
            } else {
                writeln!(out, "{value:12.3} {q:2.12} {total:10}")?;
            }
        }
    }
    let (mean, sd) = if h.is_empty() {
        (0.0, 0.0)
    } else {
        (h.mean() / SCALE, h.stdev() / SCALE)
    };
    writeln!(out, "#[Mean    = {mean:12.3}, StdDeviation   = {sd:12.3}]")?;
    writeln!(
        out,
        "#[Max     = {:12.3}, Total count    = {:12}]",
        h.max() as f64 / SCALE,
        h.len()
    )?;
    writeln!(
        out,
        "#[Buckets = {:12}, SubBuckets     = {:12}]",
        h.buckets(),
        h.distinct_values()
    )?;
    Ok(())
}

/// An HdrHistogram interval log (`latency.hlog`): V2 DEFLATE-compressed
/// histograms, tagged `e2e`, `compute`, `wakeup`, one line each per interval.
///
/// The text accumulates in a pending buffer until [`IntervalLog::drain_into`]
/// writes it out, so a file can be appended interval by interval: the header
/// lines (version, start time, column legend) go out with the first write.
pub struct IntervalLog {
    buf: Vec<u8>,
    serializer: V2DeflateSerializer,
    start_ns: u64,
}

impl core::fmt::Debug for IntervalLog {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("IntervalLog")
            .field("pending_bytes", &self.buf.len())
            .field("start_ns", &self.start_ns)
            .finish()
    }
}

impl IntervalLog {
    /// Start a log whose timestamps are relative to `start_ns` (CLOCK_MONOTONIC).
    pub fn new(start_ns: u64) -> Self {
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default()
            .as_secs_f64();
        let mut buf = Vec::new();
        // The Rust writer omits the version line and the column legend that
        // the Java tools write and expect; write the standard header by hand.
        // The timestamps are relative to `start_ns`, whose wall time is `now`:
        // that is the BaseTime (with 0, Java's HistogramLogProcessor takes the
        // timestamps as absolute, 1970, and finds no interval in its range).
        let _ = write!(
            buf,
            "#[Logged with encoder-estimator {}]\n#[Histogram log format version 1.3]\n#[StartTime: {now:.3} (seconds since epoch)]\n#[BaseTime: {now:.3} (seconds since epoch)]\n\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"\n",
            env!("CARGO_PKG_VERSION")
        );
        Self {
            buf,
            serializer: V2DeflateSerializer::new(),
            start_ns,
        }
    }

    /// Append one interval (`set.start_ns` .. `end_ns`) to the pending text.
    pub fn append(&mut self, set: &LatencySet, end_ns: u64) -> std::io::Result<()> {
        let start = Duration::from_nanos(set.start_ns.saturating_sub(self.start_ns));
        let len = Duration::from_nanos(end_ns.saturating_sub(set.start_ns));
        let mut w = IntervalLogWriterBuilder::new()
            .with_max_value_divisor(1000.0)
            .begin_log_with(&mut self.buf, &mut self.serializer)?;
        // The builder re-emits its `#[MaxValueDivisor: 1000.000]` comment on
        // every begin: a comment line, which the readers skip.
        for (tag, h) in [
            ("e2e", &set.e2e),
            ("compute", &set.compute),
            ("wakeup", &set.wakeup),
        ] {
            w.write_histogram(h, start, len, Tag::new(tag))
                .map_err(|e| std::io::Error::other(e.to_string()))?;
        }
        Ok(())
    }

    /// The text not yet written out (all of it, when nothing was drained).
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf
    }

    /// Write the pending text to `out`. What was written leaves the buffer
    /// even when a later write fails, so a retry continues exactly where the
    /// file stopped (no line is duplicated or cut in two by a retry).
    pub fn drain_into(&mut self, out: &mut impl Write) -> std::io::Result<()> {
        let mut done = 0;
        let result = loop {
            if done == self.buf.len() {
                break Ok(());
            }
            match out.write(&self.buf[done..]) {
                Ok(0) => break Err(std::io::ErrorKind::WriteZero.into()),
                Ok(n) => done += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => break Err(e),
            }
        };
        self.buf.drain(..done);
        result
    }

    /// Write the log to `path` (the pending text; everything if nothing was drained).
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, &self.buf)
    }
}

/// `summary.json` of a server run.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct RunSummary {
    /// Every counter of the run (flattened: one key each, see
    /// [`Counters::INFO`]).
    #[serde(flatten)]
    pub counters: Counters,
    /// Sequence number of the first frame the run accepted (`null` before
    /// any). What a source sent before it was never seen, so `lost` cannot
    /// count it: a source that started at sequence 1 lost `first_sequence − 1`
    /// frames before the server's first read (the subscriber buffer holds 4).
    #[serde(default)]
    pub first_sequence: Option<u64>,
    /// Deadline, ns.
    pub budget_ns: u64,
    /// Sampling period, ns.
    pub period_ns: u64,
    /// Axes served.
    pub axes: usize,
    /// Wait mode.
    pub wait: String,
    /// Scheduling policy obtained.
    pub policy: String,
    /// CPU the loop ran on.
    pub cpu: Option<usize>,
    /// Wall time of the run, s.
    pub duration_s: f64,
    /// CPU time the RT thread used, as % of one core over the run.
    pub cpu_percent: f64,
    /// Heap allocations made by this crate's code on the RT thread after start-up (must be 0).
    pub rt_allocations: u64,
    /// Heap allocations made inside iceoryx2 calls on the RT thread after
    /// start-up: what the RT thread's block pool could not serve (0 in steady
    /// state; see `rt::alloc`).
    pub ipc_allocations: u64,
    /// Allocations inside iceoryx2 calls on the RT thread served by its
    /// pre-faulted fixed-block pool (no heap, no lock, no syscall): iceoryx2
    /// 0.10 makes one small reference-counted block per loaned sample.
    #[serde(default)]
    pub ipc_pool_allocations: u64,
    /// Of the `misses`, the frames that arrived already older than the
    /// budget (receive − sample time over it: the source sent them late, the
    /// server could not have met the deadline).
    #[serde(default)]
    pub late_arrivals: u64,
    /// Latencies clamped to the histogram range.
    pub clamped: u64,
    /// publish − sample time.
    pub e2e_ns: Percentiles,
    /// publish − receive.
    pub compute_ns: Percentiles,
    /// receive − sample time.
    pub wakeup_ns: Percentiles,
    /// `compute_ns`, part 1: receive → checked (frame and input checks).
    #[serde(default)]
    pub check_ns: Percentiles,
    /// `compute_ns`, part 2: checked → stepped (the filter banks).
    #[serde(default)]
    pub filter_ns: Percentiles,
    /// `compute_ns`, part 3: stepped → sent (estimates into shared memory, send, notify).
    #[serde(default)]
    pub publish_ns: Percentiles,
    /// `false` while the run goes (the file is rewritten every interval);
    /// `true` once the server exited cleanly. A killed run leaves `false`.
    #[serde(default)]
    pub complete: bool,
}

/// Write `.hgrm` files, the interval log and `summary.json` into `dir`.
pub fn export(
    dir: &Path,
    total: &LatencySet,
    log: &IntervalLog,
    summary: &RunSummary,
) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for (name, h) in [
        ("e2e", &total.e2e),
        ("compute", &total.compute),
        ("wakeup", &total.wakeup),
    ] {
        let mut f =
            std::io::BufWriter::new(std::fs::File::create(dir.join(format!("{name}.hgrm")))?);
        write_hgrm(h, &mut f)?;
        f.flush()?;
    }
    log.save(&dir.join("latency.hlog"))?;
    let json = serde_json::to_string_pretty(summary).map_err(std::io::Error::other)?;
    std::fs::write(dir.join("summary.json"), json + "\n")
}

/// Replace `dir/name` by `bytes` atomically: write `dir/.name.tmp`, then
/// rename it over the old file, so a reader (or a crash) sees the old or the
/// new content, never a part. With `sync`, the data is on disk before the rename.
pub fn write_atomic(dir: &Path, name: &str, bytes: &[u8], sync: bool) -> std::io::Result<()> {
    let tmp = dir.join(format!(".{name}.tmp"));
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(bytes)?;
    if sync {
        f.sync_data()?;
    }
    drop(f);
    std::fs::rename(&tmp, dir.join(name))
}

/// The interval log, the `.hgrm` files and `summary.json` of a run, written
/// as the run goes (by the reporter thread, never the real-time one).
///
/// - `latency.hlog` is appended once per interval and flushed to the kernel at
///   once (a killed process loses nothing already written); it is fsynced at
///   most once per `fsync_every` (against an OS crash or power cut).
/// - `e2e.hgrm`, `compute.hgrm`, `wakeup.hgrm` and `summary.json` are
///   replaced atomically every interval, so all four files describe the same
///   full intervals as the log; `summary.json` says `"complete": false`
///   until [`EvidenceWriter::finish`].
///
/// A failed write is counted ([`EvidenceWriter::errors`]) and retried at the
/// next interval; the log's unwritten text is kept (up to
/// [`EvidenceWriter::MAX_PENDING`] bytes) and written when the disk works again.
#[derive(Debug)]
pub struct EvidenceWriter {
    dir: std::path::PathBuf,
    log: IntervalLog,
    hlog: Option<std::fs::File>,
    fsync_every: Option<Duration>,
    /// CLOCK_MONOTONIC ns of the interval end at the last fsync.
    last_sync_ns: Option<u64>,
    errors: u64,
    last_error: Option<String>,
}

impl EvidenceWriter {
    /// Pending interval-log text kept while writes fail (~16 MiB: hours of intervals).
    pub const MAX_PENDING: usize = 16 << 20;

    /// A writer into `dir` (created if missing at the first write); log
    /// timestamps relative to `start_ns`; fsync at most every `fsync_every`
    /// (`None`: never fsync; the kernel writes back in its own time).
    pub fn new(dir: &Path, start_ns: u64, fsync_every: Option<Duration>) -> Self {
        Self {
            dir: dir.to_owned(),
            log: IntervalLog::new(start_ns),
            hlog: None,
            fsync_every,
            last_sync_ns: None,
            errors: 0,
            last_error: None,
        }
    }

    /// The directory written to.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Failed writes so far.
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// The last failure's message, taken (`None` when none since the last call).
    pub fn take_last_error(&mut self) -> Option<String> {
        self.last_error.take()
    }

    /// Write the log's header and a first `summary.json` (call at start-up,
    /// `now_ns` CLOCK_MONOTONIC).
    pub fn start(&mut self, summary: &RunSummary, now_ns: u64) {
        let sync = self.sync_due(now_ns);
        let r = self
            .write_log(sync)
            .and_then(|()| self.write_summary(summary, sync));
        self.note(r, sync, now_ns);
    }

    /// One interval: append it to the log, flush, rewrite the `.hgrm` files
    /// of the run's `total` and `summary` (`complete` is written `false`).
    pub fn interval(
        &mut self,
        set: &LatencySet,
        end_ns: u64,
        total: &LatencySet,
        summary: &RunSummary,
    ) {
        self.append(set, end_ns);
        let sync = self.sync_due(end_ns);
        let r = self
            .write_log(sync)
            .and_then(|()| self.write_hgrms(total, sync))
            .and_then(|()| self.write_summary(summary, sync));
        self.note(r, sync, end_ns);
    }

    /// The last (partial) interval of a run: appended to the log only;
    /// [`EvidenceWriter::finish`] writes the rest.
    pub fn last_interval(&mut self, set: &LatencySet, end_ns: u64) {
        self.append(set, end_ns);
        let r = self.write_log(false);
        self.note(r, false, end_ns);
    }

    /// At a clean exit: the log, the `.hgrm` files and `summary` with
    /// `"complete": true` and this writer's error count, all fsynced (unless
    /// fsync is off). An error here is returned, not only counted.
    pub fn finish(&mut self, total: &LatencySet, summary: &mut RunSummary) -> std::io::Result<()> {
        let sync = self.fsync_every.is_some();
        let r = self
            .write_log(sync)
            .and_then(|()| self.write_hgrms(total, sync));
        if r.is_err() {
            self.errors += 1;
        }
        summary.counters.report_errors = self.errors;
        summary.complete = true;
        r?;
        self.write_summary(summary, sync)?;
        if sync {
            sync_dir(&self.dir)?;
        }
        Ok(())
    }

    fn append(&mut self, set: &LatencySet, end_ns: u64) {
        if self.log.as_bytes().len() > Self::MAX_PENDING {
            // The disk has failed for hours: this interval is lost to the log (counted).
            self.errors += 1;
            self.last_error = Some(format!(
                "{}: the interval log is {} MiB behind; dropping an interval",
                self.dir.display(),
                Self::MAX_PENDING >> 20
            ));
            return;
        }
        if let Err(e) = self.log.append(set, end_ns) {
            self.errors += 1;
            self.last_error = Some(format!("interval log: {e}"));
        }
    }

    /// Timed by the intervals' own end times (≥ 1 s apart), not by when the
    /// reporter gets to them: with `--fsync-ms 1000` every interval is synced.
    fn sync_due(&self, now_ns: u64) -> bool {
        match (self.fsync_every, self.last_sync_ns) {
            (None, _) => false,
            (Some(_), None) => true,
            (Some(every), Some(t)) => now_ns.saturating_sub(t) >= every.as_nanos() as u64,
        }
    }

    fn note(&mut self, r: std::io::Result<()>, synced: bool, now_ns: u64) {
        match r {
            Ok(()) => {
                if synced {
                    self.last_sync_ns = Some(now_ns);
                }
            }
            Err(e) => {
                self.errors += 1;
                self.last_error = Some(format!("cannot write to {}: {e}", self.dir.display()));
            }
        }
    }

    fn write_log(&mut self, sync: bool) -> std::io::Result<()> {
        if self.hlog.is_none() {
            std::fs::create_dir_all(&self.dir)?;
            // Created once per run and appended to from then on. A previous
            // run's log is not truncated: the server moved it aside at start-up
            // (`rt::hist_dir`), under the directory's lock.
            self.hlog = Some(std::fs::File::create(self.dir.join("latency.hlog"))?);
        }
        let Some(f) = self.hlog.as_mut() else {
            return Ok(());
        };
        self.log.drain_into(f)?;
        if sync {
            f.sync_data()?;
        }
        Ok(())
    }

    fn write_hgrms(&self, total: &LatencySet, sync: bool) -> std::io::Result<()> {
        for (name, h) in [
            ("e2e.hgrm", &total.e2e),
            ("compute.hgrm", &total.compute),
            ("wakeup.hgrm", &total.wakeup),
        ] {
            let mut text = Vec::with_capacity(16 << 10);
            write_hgrm(h, &mut text)?;
            write_atomic(&self.dir, name, &text, sync)?;
        }
        Ok(())
    }

    fn write_summary(&self, summary: &RunSummary, sync: bool) -> std::io::Result<()> {
        let json = serde_json::to_string_pretty(summary).map_err(std::io::Error::other)?;
        write_atomic(&self.dir, "summary.json", (json + "\n").as_bytes(), sync)?;
        if sync {
            sync_dir(&self.dir)?;
        }
        Ok(())
    }
}

/// fsync a directory: makes the renames in it durable.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use base64::Engine;
    use hdrhistogram::serialization::Deserializer;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};

    /// 1000 frames, and how many of them missed the 900 µs budget.
    fn filled_counting_misses() -> (LatencySet, u64) {
        let mut s = LatencySet::new(1_000);
        let mut misses = 0;
        for v in 1..=1000u64 {
            misses += u64::from(s.record(v * 1000, v * 10, v * 990, 900_000));
        }
        (s, misses)
    }

    fn filled() -> LatencySet {
        filled_counting_misses().0
    }

    #[test]
    fn record_counts_misses_over_the_budget() {
        let (sut, misses) = filled_counting_misses();
        // e2e = 1000..=1_000_000 ns step 1000; over 900 µs: 901..=1000 → 100 frames.
        assert_eq!(misses, 100);
        // wakeup = 990..=990_000 ns step 990; over 900 µs: v ≥ 910 → 91 frames.
        assert_eq!(sut.late_arrivals, 91);
        assert_eq!(sut.e2e.len(), 1000);
    }

    #[test]
    fn record_clamps_out_of_range_values() {
        let mut sut = LatencySet::new(0);
        let _ = sut.record(HIST_MAX_NS * 2, 0, 5, 1);
        assert_eq!(sut.clamped, 1);
        assert_eq!(sut.e2e.len(), 1);
    }

    #[test]
    fn percentiles_are_within_three_figures() {
        let p = Percentiles::of(&filled().e2e);
        assert!((p.p50 as f64 - 500_000.0).abs() / 500_000.0 < 2e-3, "{p:?}");
        assert!((p.p99 as f64 - 990_000.0).abs() / 990_000.0 < 2e-3, "{p:?}");
        assert!(
            p.p50 <= p.p90
                && p.p90 <= p.p99
                && p.p99 <= p.p999
                && p.p999 <= p.p9999
                && p.p9999 <= p.max
        );
    }

    #[test]
    fn hgrm_has_header_rows_and_footer() {
        let mut out = Vec::new();
        write_hgrm(&filled().e2e, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(text.starts_with("       Value     Percentile TotalCount 1/(1-Percentile)"));
        assert!(text.contains("#[Max     ="));
        assert!(text.contains("Total count    =         1000]"));
        // Percentile column ends at 1.0 with the total count.
        let last_row = text
            .lines()
            .rfind(|l| !l.starts_with('#') && !l.trim().is_empty())
            .unwrap();
        let cols: Vec<&str> = last_row.split_whitespace().collect();
        assert_eq!(cols[1].parse::<f64>().unwrap(), 1.0);
        assert_eq!(cols[2], "1000");
    }

    #[test]
    fn interval_log_round_trips_through_the_deserializer() {
        let set = filled();
        let mut sut = IntervalLog::new(0);
        sut.append(&set, 1_000_000_001).unwrap();
        let text = String::from_utf8(sut.as_bytes().to_vec()).unwrap();
        assert!(text.contains("#[Histogram log format version 1.3]"));
        let mut hists = 0;
        for entry in IntervalLogIterator::new(sut.as_bytes()) {
            if let LogEntry::Interval(ih) = entry.unwrap() {
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(ih.encoded_histogram())
                    .unwrap();
                let h: Histogram<u64> = Deserializer::new().deserialize(&mut &bytes[..]).unwrap();
                assert_eq!(h.len(), 1000);
                hists += 1;
            }
        }
        assert_eq!(hists, 3);
    }

    /// Accepts `room` bytes, then fails.
    struct FailsAfter {
        out: Vec<u8>,
        room: usize,
    }

    impl Write for FailsAfter {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            if self.room == 0 {
                return Err(std::io::ErrorKind::StorageFull.into());
            }
            let n = buf.len().min(self.room).min(7);
            self.out.extend_from_slice(&buf[..n]);
            self.room -= n;
            Ok(n)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn drain_into_resumes_after_a_failed_write() {
        let mut sut = IntervalLog::new(0);
        sut.append(&filled(), 1_000_000_001).unwrap();
        let whole = sut.as_bytes().to_vec();
        let mut disk = FailsAfter {
            out: Vec::new(),
            room: 100,
        };
        assert!(sut.drain_into(&mut disk).is_err());
        assert_eq!(disk.out.len(), 100);
        disk.room = usize::MAX;
        sut.drain_into(&mut disk).unwrap();
        assert_eq!(
            disk.out, whole,
            "the retry continues where the write stopped"
        );
        assert!(sut.as_bytes().is_empty());
    }

    fn e2e_total_of(log: &[u8]) -> (u64, usize) {
        let mut total = 0;
        let mut n = 0;
        for entry in IntervalLogIterator::new(log) {
            if let LogEntry::Interval(ih) = entry.unwrap() {
                if ih.tag().map(|t| t.as_str()) == Some("e2e") {
                    let bytes = base64::engine::general_purpose::STANDARD
                        .decode(ih.encoded_histogram())
                        .unwrap();
                    let h: Histogram<u64> =
                        Deserializer::new().deserialize(&mut &bytes[..]).unwrap();
                    total += h.len();
                    n += 1;
                }
            }
        }
        (total, n)
    }

    #[test]
    fn evidence_writer_leaves_every_interval_before_finish() {
        let dir = crate::scratch::Scratch::new("evidence");
        let mut sut = EvidenceWriter::new(&dir.join("hist"), 0, Some(Duration::from_secs(1)));
        let mut summary = RunSummary::default();
        sut.start(&summary, 0);
        let mut total = LatencySet::new(0);
        for i in 0..3u64 {
            let mut set = filled();
            set.start_ns = i * 1_000_000_000;
            total.add(&set);
            summary.counters.frames = total.e2e.len();
            sut.interval(&set, (i + 1) * 1_000_000_000, &total, &summary);
        }
        // As a killed process leaves it: no finish.
        let hist = dir.join("hist");
        let log = std::fs::read(hist.join("latency.hlog")).unwrap();
        assert!(log.starts_with(b"#[Logged with encoder-estimator"));
        assert_eq!(e2e_total_of(&log), (3000, 3));
        let s: RunSummary =
            serde_json::from_str(&std::fs::read_to_string(hist.join("summary.json")).unwrap())
                .unwrap();
        assert!(!s.complete);
        assert_eq!(s.counters.frames, 3000);
        let hgrm = std::fs::read_to_string(hist.join("e2e.hgrm")).unwrap();
        assert!(hgrm.contains("Total count    =         3000]"), "{hgrm}");
        // No temp file is left beside them.
        let names: Vec<String> = std::fs::read_dir(&hist)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
        sut.finish(&total, &mut summary).unwrap();
        let s: RunSummary =
            serde_json::from_str(&std::fs::read_to_string(hist.join("summary.json")).unwrap())
                .unwrap();
        assert!(s.complete);
        assert_eq!((s.counters.report_errors, sut.errors()), (0, 0));
    }

    #[test]
    fn summary_json_has_every_counter_as_a_top_level_key_works() {
        let summary = RunSummary {
            counters: crate::counters::one_bit_each(),
            ..RunSummary::default()
        };
        let v = serde_json::to_value(&summary).unwrap();
        for (i, info) in Counters::INFO.iter().enumerate() {
            assert_eq!(v[info.name], 1u64 << i, "{}", info.name);
        }
        let back: RunSummary = serde_json::from_value(v).unwrap();
        assert_eq!(back.counters, summary.counters);
    }

    #[test]
    fn summary_json_first_sequence_is_null_before_a_frame_and_reads_back_works() {
        let none = serde_json::to_value(RunSummary::default()).unwrap();
        assert!(none["first_sequence"].is_null(), "{none}");
        let seven = RunSummary {
            first_sequence: Some(7),
            ..RunSummary::default()
        };
        let v = serde_json::to_value(&seven).unwrap();
        assert_eq!(v["first_sequence"], 7);
        let back: RunSummary = serde_json::from_value(v).unwrap();
        assert_eq!(back.first_sequence, Some(7));
        // A summary written before the key existed still reads.
        let mut old = none;
        old.as_object_mut().unwrap().remove("first_sequence");
        let back: RunSummary = serde_json::from_value(old).unwrap();
        assert_eq!(back.first_sequence, None);
    }

    #[test]
    fn evidence_writer_counts_failed_writes() {
        // A regular file where the directory should be: every write fails.
        let dir = crate::scratch::Scratch::new("evidence-file");
        let file = dir.join("file");
        std::fs::write(&file, b"x").unwrap();
        let mut sut = EvidenceWriter::new(&file.join("hist"), 0, None);
        let set = filled();
        sut.interval(&set, 1_000_000_000, &set, &RunSummary::default());
        sut.interval(&set, 2_000_000_000, &set, &RunSummary::default());
        assert_eq!(sut.errors(), 2);
        assert!(sut.take_last_error().is_some());
        let mut summary = RunSummary::default();
        assert!(sut.finish(&set, &mut summary).is_err());
        assert_eq!(summary.counters.report_errors, 3);
    }
}
