//! The reporter thread (not real-time): receives each 1 s interval's
//! histograms from the loop, merges them into the run's totals, writes the
//! evidence as it goes (appends the interval log, rewrites the `.hgrm` files
//! and `summary.json` with `"complete": false`: see
//! [`EvidenceWriter`](crate::metrics::EvidenceWriter)) and publishes
//! `LoopStats` on the stats service. The loop hands sets over through bounded
//! channels it only `try_send`s / `try_recv`s; the reporter polls, so the loop
//! never has a waiter to wake, and a slow or failing disk never reaches it.

use crate::counters::{AtomicCounters, Counters};
use crate::ipc::abi::{ABI_VERSION, LoopStats};
use crate::ipc::qos;
use crate::ipc::services::ServiceNames;
use crate::metrics::{EvidenceWriter, LatencySet, Percentiles, RunSummary};
use crate::rt::alloc;
use crate::rt::frame::FrameProcessor;
use crate::rt::metrics_http::{MetricsExporter, MetricsSnapshot};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError};
use std::time::{Duration, Instant};

/// What the loop publishes to the reporter: its totals, and the sequence of
/// the first frame it accepted.
#[derive(Debug, Default)]
pub(crate) struct Shared {
    counters: AtomicCounters,
    first_seen: AtomicBool,
    first_sequence: AtomicU64,
    /// Per wire axis, the edge offsets its filter has learnt.
    edge_offsets: Box<[EdgeOffsetsCell]>,
}

/// One axis's learnt edge offsets, as the loop last stored them.
#[derive(Debug, Default)]
struct EdgeOffsetsCell {
    /// 0: the axis's filter learns none; 1: the values below are its.
    learns: AtomicBool,
    /// The four offsets, Q24 counts (boundary mod 4).
    q24: [AtomicI32; 4],
    /// Differences learnt from.
    differences: AtomicU32,
}

/// One axis's learnt edge offsets as the reporter reads them: the four
/// offsets in counts (by boundary mod 4) and the differences learnt from.
pub(crate) type EdgeOffsetsRead = Option<([f64; 4], u32)>;

impl Shared {
    /// Room for `axes` axes' edge offsets.
    pub(crate) fn new(axes: usize) -> Self {
        Self {
            edge_offsets: (0..axes).map(|_| EdgeOffsetsCell::default()).collect(),
            ..Self::default()
        }
    }

    /// One axis's learnt edge offsets (`None` also out of range).
    pub(crate) fn edge_offsets_of(&self, axis: usize) -> EdgeOffsetsRead {
        let c = self.edge_offsets.get(axis)?;
        c.learns.load(Ordering::Relaxed).then(|| {
            let q24 = c.q24.each_ref().map(|v| v.load(Ordering::Relaxed));
            (
                crate::filter::edge_offsets::counts_of(q24),
                c.differences.load(Ordering::Relaxed),
            )
        })
    }

    /// Every axis's learnt edge offsets (the reporter's thread: allocates).
    pub(crate) fn edge_offsets(&self) -> Vec<EdgeOffsetsRead> {
        (0..self.edge_offsets.len())
            .map(|a| self.edge_offsets_of(a))
            .collect()
    }
}

impl Shared {
    fn load(&self) -> Counters {
        self.counters.load()
    }

    fn first_sequence(&self) -> Option<u64> {
        self.first_seen
            .load(Ordering::Acquire)
            .then(|| self.first_sequence.load(Ordering::Relaxed))
    }
}

pub(crate) enum ToReporter {
    /// The loop is about to start (sent once, before it runs).
    Started(Box<RunStart>),
    Interval(Box<LatencySet>, u64),
    Done(Box<LatencySet>, u64),
}

/// What the loop knows only once it is set up (for the running `summary.json`).
#[derive(Debug)]
pub(crate) struct RunStart {
    /// CLOCK_MONOTONIC ns at the loop's start.
    pub(crate) t0: u64,
    /// Scheduling policy obtained.
    pub(crate) policy: String,
    /// CPU the loop runs on.
    pub(crate) cpu: Option<usize>,
    /// The counting allocator is installed.
    pub(crate) counting: bool,
    /// `alloc::armed_allocations()` at the start.
    pub(crate) alloc_before: u64,
    /// `alloc::foreign_allocations()` at the start.
    pub(crate) foreign_before: u64,
    /// `alloc::pool_allocations()` at the start.
    pub(crate) pool_before: u64,
    /// The loop thread's CPU-time clock and its reading at the start.
    pub(crate) cpu_clock: Option<(libc::clockid_t, u64)>,
}

impl RunStart {
    /// The calling (loop) thread's CPU-time clock and its current reading.
    pub(crate) fn this_thread_cpu_clock() -> Option<(libc::clockid_t, u64)> {
        let mut id: libc::clockid_t = 0;
        // SAFETY: pthread_self() is the calling thread; `id` is a valid, writable clockid_t.
        let rc = unsafe { libc::pthread_getcpuclockid(libc::pthread_self(), &mut id) };
        if rc != 0 {
            return None;
        }
        clock_ns(id).map(|t| (id, t))
    }
}

fn clock_ns(id: libc::clockid_t) -> Option<u64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; a stale clock id makes it fail, not misbehave.
    let rc = unsafe { libc::clock_gettime(id, &mut ts) };
    (rc == 0).then(|| ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
}

/// Where and how the reporter writes the run's evidence while it goes.
#[derive(Debug, Clone)]
pub(crate) struct Evidence {
    /// `--hist-dir` (`None`: nothing is written).
    pub(crate) dir: Option<PathBuf>,
    /// fsync the files at most this often (`None`: never).
    pub(crate) fsync_every: Option<Duration>,
    /// The summary's fixed fields (budget, period, axes, wait); the reporter
    /// fills the rest at each interval.
    pub(crate) summary: RunSummary,
}

/// Publish the loop's totals (the processor's, and the loop's `own`:
/// `published`, `misses`) to the reporter.
pub(crate) fn store_counters(shared: &Shared, p: &FrameProcessor, own: &Counters) {
    shared.counters.store(&p.counters().plus(own));
    // Once a second, one virtual call and five stores per axis; no allocation.
    for (axis, cell) in shared.edge_offsets.iter().enumerate() {
        let learnt = p.edge_offsets(axis);
        if let Some(o) = &learnt {
            for (v, q) in cell.q24.iter().zip(o.q24()) {
                v.store(q, Ordering::Relaxed);
            }
            cell.differences.store(o.learnt(), Ordering::Relaxed);
        }
        cell.learns.store(learnt.is_some(), Ordering::Relaxed);
    }
    if let Some(first) = p.first_sequence() {
        shared.first_sequence.store(first, Ordering::Relaxed);
        shared.first_seen.store(true, Ordering::Release);
    }
}

/// The run's totals now: the loop's, with the reporter's own (`report_errors`).
fn totals(shared: &Shared, report_errors: u64) -> Counters {
    Counters {
        report_errors,
        ..shared.load()
    }
}

/// The running summary after the interval ending at `end_ns` (`complete: false`).
fn running_summary(
    base: &RunSummary,
    start: Option<&RunStart>,
    shared: &Shared,
    total: &LatencySet,
    end_ns: u64,
    report_errors: u64,
) -> RunSummary {
    let mut s = base.clone();
    s.counters = totals(shared, report_errors);
    s.first_sequence = shared.first_sequence();
    s.clamped = total.clamped;
    s.late_arrivals = total.late_arrivals;
    s.e2e_ns = Percentiles::of(&total.e2e);
    s.compute_ns = Percentiles::of(&total.compute);
    s.wakeup_ns = Percentiles::of(&total.wakeup);
    s.check_ns = Percentiles::of(&total.check);
    s.filter_ns = Percentiles::of(&total.filter);
    s.publish_ns = Percentiles::of(&total.publish);
    s.complete = false;
    if let Some(st) = start {
        s.duration_s = end_ns.saturating_sub(st.t0) as f64 / 1e9;
        if let Some((id, before)) = st.cpu_clock {
            if let Some(now) = clock_ns(id) {
                let cpu_ns = now.saturating_sub(before);
                s.cpu_percent = if s.duration_s > 0.0 {
                    cpu_ns as f64 / 1e7 / s.duration_s
                } else {
                    0.0
                };
            }
        }
        if st.counting {
            s.rt_allocations = alloc::armed_allocations().saturating_sub(st.alloc_before);
            s.ipc_allocations = alloc::foreign_allocations().saturating_sub(st.foreign_before);
            s.ipc_pool_allocations = alloc::pool_allocations().saturating_sub(st.pool_before);
        }
    }
    s
}

/// Prints the writer's last failure, at most once a second.
fn warn_errors(w: &mut EvidenceWriter, last_warned: &mut Option<Instant>) {
    if last_warned.is_some_and(|t| t.elapsed() < Duration::from_secs(1)) {
        return;
    }
    if let Some(e) = w.take_last_error() {
        crate::log::emitf!(
            "warning: {e} ({} failed write(s) so far; retrying each interval)",
            w.errors()
        );
        *last_warned = Some(Instant::now());
    }
}

/// What the reporter has said once: the first sign of a source that does
/// not match the server (every frame of it is then flagged or counted, and
/// the estimates are wrong or absent, so one line says why at once).
#[derive(Debug, Default)]
struct Said {
    time_mismatch: bool,
    rejected: bool,
}

impl Said {
    fn first_signs_of_a_misconfigured_source(
        &mut self,
        c: &Counters,
        axes: usize,
        timing: &LatencySet,
        period_ns: u64,
    ) {
        if c.time_mismatch > 0 && !self.time_mismatch {
            self.time_mismatch = true;
            crate::log::emitf!(
                "warning: frames' sample times disagree with their sequence at this server's period (flagged TIME_MISMATCH, counted in time_mismatch): {}",
                time_mismatch_cause(timing, period_ns, c.time_mismatch)
            );
        }
        if c.rejected > 0 && !self.rejected {
            self.rejected = true;
            crate::log::emitf!(
                "warning: frames rejected (counted in rejected): their axis count, slice length or ABI version is not this server's ({axes} axes, ABI {ABI_VERSION}); they get no estimates"
            );
        }
    }
}

/// Which it is, from what the loop measured of the sample times
/// ([`LatencySet::sample_step`], [`LatencySet::sample_lateness`]): a source at
/// another period moves its sample time by its own period a frame; one whose
/// samples jitter moves it by this server's period, give or take its lateness.
/// And what helps.
pub(crate) fn time_mismatch_cause(timing: &LatencySet, period_ns: u64, mismatched: u64) -> String {
    let us = |ns: u64| ns as f64 / 1e3;
    let period_us = us(period_ns);
    let steps = timing.sample_step.len();
    if steps == 0 {
        return format!(
            "{mismatched} frame(s) so far, none measured yet; the filters step one period ({period_us} µs) per frame"
        );
    }
    let median = timing.sample_step.value_at_quantile(0.5);
    if median.abs_diff(period_ns) > period_ns / 10 {
        let ratio = median as f64 / period_ns as f64;
        format!(
            "the source publishes at another period: its sample times step by {:.0} µs a frame (median of {steps}), this server's period is {period_us} µs. The filters step one period per frame, so every speed is off by {ratio:.3}×: run both at one period (`serve --period-us {:.0}`, or the source at {period_us} µs)",
            us(median),
            us(median),
        )
    } else if timing.sample_lateness.max() <= period_ns / 2 {
        // Neither the period nor lateness explains it: the time jumped
        // (backwards, or ahead of the grid) while the sequence went on.
        format!(
            "the source is at this server's period ({:.0} µs median step of {steps}, {period_us} µs) and its samples are never more than half a period late, but its sample times jumped ({mismatched} frame(s) so far went backwards or moved by more than half a period against their sequence): a source that restarted its time base (or its clock) without restarting its sequence. Give a restart a new sequence or the RESET flag (`SampleSource::reset`), and keep sample_time_ns on one CLOCK_MONOTONIC timeline",
            us(median),
        )
    } else {
        let p99 = timing.sample_lateness.value_at_quantile(0.99);
        let max = timing.sample_lateness.max();
        format!(
            "the source is at this server's period ({:.0} µs median step of {steps}, {period_us} µs) but its samples jitter: their lateness behind the period grid is {:.0} µs at p99, {:.0} µs at most ({mismatched} frame(s) so far moved by more than half a period, {:.0} µs, from the one before). Stamp sample_time_ns with the instant the counts describe (their latch, or the source's due tick t0 + k·T), not the instant the frame is sent, and run the source at a real-time priority (SCHED_FIFO: `source --priority`, CAP_SYS_NICE)",
            us(median),
            us(p99),
            us(max),
            us(period_ns / 2),
        )
    }
}

/// The stats service's sample of one interval (`set`) with the run's
/// totals `counters`.
fn loop_stats(
    set: &LatencySet,
    counters: &Counters,
    axes: usize,
    budget_ns: u64,
    uptime_ns: u64,
) -> LoopStats {
    let e2e = Percentiles::of(&set.e2e);
    let compute = Percentiles::of(&set.compute);
    let mut stats = LoopStats {
        abi_version: ABI_VERSION,
        axis_count: axes as u32,
        budget_ns,
        uptime_ns,
        interval_frames: set.e2e.len(),
        e2e_p50_ns: e2e.p50,
        e2e_p99_ns: e2e.p99,
        e2e_p999_ns: e2e.p999,
        e2e_max_ns: e2e.max,
        compute_p50_ns: compute.p50,
        compute_p99_ns: compute.p99,
        compute_p999_ns: compute.p999,
        compute_max_ns: compute.max,
        ..LoopStats::default()
    };
    stats.set_counters(counters);
    stats
}

/// The stats service's publisher on `node` (`Err` when there is none: the
/// reporter goes on without).
fn stats_publisher(
    node: &Result<
        iceoryx2::node::Node<iceoryx2::service::ipc::Service>,
        crate::ipc::error::ClientError,
    >,
    instance: &str,
) -> Result<qos::StatsPublisher, crate::ipc::error::ClientError> {
    let node = node.as_ref().map_err(Clone::clone)?;
    let names = ServiceNames::new(instance)?;
    let svc = qos::stats_service(node, &names)?;
    qos::stats_publisher(&svc)
}

/// The reporter: merges intervals, writes the evidence, publishes `LoopStats`.
/// Returns the run's totals and the evidence writer (for its final write).
#[allow(clippy::too_many_arguments)]
pub(crate) fn reporter_thread(
    rx: Receiver<ToReporter>,
    empties: SyncSender<Box<LatencySet>>,
    shared: Arc<Shared>,
    instance: &str,
    axes: usize,
    period_ns: u64,
    budget_ns: u64,
    start_ns: u64,
    evidence: Evidence,
    metrics: Option<Arc<MetricsExporter>>,
) -> (LatencySet, Option<EvidenceWriter>) {
    let mut total = LatencySet::new(start_ns);
    let mut writer = evidence
        .dir
        .as_deref()
        .map(|d| EvidenceWriter::new(d, start_ns, evidence.fsync_every));
    let mut base = evidence.summary;
    let mut run_start: Option<Box<RunStart>> = None;
    let mut last_warned = None;
    let stats_node = qos::create_server_node("reporter");
    let stats_pub = stats_publisher(&stats_node, instance);
    if let Err(e) = &stats_pub {
        crate::log::emitf!("warning: no stats service: {e}");
    }
    let mut said = Said::default();
    loop {
        // Poll rather than block: the loop's try_send then never has a waiter to wake.
        let msg = match rx.try_recv() {
            Ok(m) => m,
            Err(TryRecvError::Empty) => {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            Err(TryRecvError::Disconnected) => break,
        };
        let (set, end_ns, done) = match msg {
            ToReporter::Started(st) => {
                base.policy.clone_from(&st.policy);
                base.cpu = st.cpu;
                if let Some(w) = writer.as_mut() {
                    let errors = w.errors();
                    w.start(
                        &running_summary(&base, Some(&st), &shared, &total, st.t0, errors),
                        st.t0,
                    );
                    warn_errors(w, &mut last_warned);
                }
                run_start = Some(st);
                continue;
            }
            ToReporter::Interval(s, t) => (s, t, false),
            ToReporter::Done(s, t) => (s, t, true),
        };
        total.add(&set);
        if let Some(w) = writer.as_mut() {
            if done {
                if !set.e2e.is_empty() {
                    w.last_interval(&set, end_ns);
                }
            } else {
                let errors = w.errors();
                let summary =
                    running_summary(&base, run_start.as_deref(), &shared, &total, end_ns, errors);
                w.interval(&set, end_ns, &total, &summary);
            }
            warn_errors(w, &mut last_warned);
        }
        {
            let counters = totals(&shared, writer.as_ref().map_or(0, |w| w.errors()));
            said.first_signs_of_a_misconfigured_source(&counters, axes, &set, period_ns);
            let uptime_ns = end_ns.saturating_sub(start_ns);
            let stats = loop_stats(&set, &counters, axes, budget_ns, uptime_ns);
            if let Ok(p) = &stats_pub {
                let _ = p.send_copy(stats);
            }
            if let Some(m) = &metrics {
                m.update(&MetricsSnapshot {
                    counters,
                    axes: axes as u64,
                    budget_ns,
                    e2e: &set.e2e,
                    compute: &set.compute,
                    edge_offsets: &shared.edge_offsets(),
                    final_update: done,
                });
            }
        }
        if done {
            break;
        }
        let mut set = set;
        set.reset(end_ns);
        let _ = empties.try_send(set);
    }
    (total, writer)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measured(steps: impl Iterator<Item = (u64, u64)>) -> LatencySet {
        let mut sut = LatencySet::new(0);
        for (step, lateness) in steps {
            sut.record_sample_timing(step, lateness);
        }
        sut
    }

    /// Issue 37: the warning says which it is from what was measured.
    #[test]
    fn time_mismatch_cause_tells_another_period_from_jitter_works() {
        // A 150 µs source into a 1 ms server.
        let other = measured((0..1000).map(|k| (150_000, k * 850_000)));
        let m = time_mismatch_cause(&other, 1_000_000, 1000);
        assert!(m.contains("another period"), "{m}");
        assert!(m.contains("step by 150 µs a frame"), "{m}");
        assert!(m.contains("--period-us 150"), "{m}");
        assert!(m.contains("0.150×"), "{m}");
        assert!(!m.contains("jitter"), "{m}");
        // A 1 ms source that is 600 µs late on 2 % of its frames.
        let jitter = measured((0..1000).map(|k| {
            if k % 50 == 0 {
                (1_600_000, 600_000)
            } else {
                (1_000_000, 0)
            }
        }));
        let m = time_mismatch_cause(&jitter, 1_000_000, 40);
        assert!(m.contains("jitter"), "{m}");
        assert!(m.contains("1000 µs median step"), "{m}");
        assert!(m.contains("600 µs at p99"), "{m}");
        assert!(m.contains("instant the counts describe"), "{m}");
        assert!(m.contains("SCHED_FIFO"), "{m}");
        assert!(!m.contains("another period"), "{m}");
        // On the grid, never late, but the time went back (a source that
        // restarted its clock and not its sequence): neither of the two.
        let jumped = measured((0..1000).map(|k| (if k % 100 == 0 { 0 } else { 1_000_000 }, 0)));
        let m = time_mismatch_cause(&jumped, 1_000_000, 10);
        assert!(m.contains("its sample times jumped"), "{m}");
        assert!(m.contains("RESET"), "{m}");
        assert!(
            !m.contains("jitter") && !m.contains("another period"),
            "{m}"
        );
    }
}
