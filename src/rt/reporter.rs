//! The reporter thread (not real-time): receives each 1 s interval's
//! histograms from the loop, merges them into the run's totals, appends the
//! interval log and publishes `LoopStats` on the stats service. The loop hands
//! sets over through bounded channels it only `try_send`s / `try_recv`s; the
//! reporter polls, so the loop never has a waiter to wake.

use crate::ipc::abi::{ABI_VERSION, LoopStats};
use crate::ipc::qos;
use crate::ipc::services::ServiceNames;
use crate::metrics::{IntervalLog, LatencySet, Percentiles};
use crate::rt::frame::FrameProcessor;
use crate::rt::metrics_http::{MetricsCounters, MetricsExporter, MetricsSnapshot};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError};
use std::time::Duration;

/// Totals the loop publishes to the reporter (relaxed atomics: monotonic counters).
#[derive(Debug, Default)]
pub(crate) struct Shared {
    pub(crate) frames: AtomicU64,
    published: AtomicU64,
    lost: AtomicU64,
    duplicates: AtomicU64,
    rejected: AtomicU64,
    restarts: AtomicU64,
    count_jumps: AtomicU64,
    invalid_inputs: AtomicU64,
    stale_events: AtomicU64,
}

pub(crate) enum ToReporter {
    Interval(Box<LatencySet>, u64),
    Done(Box<LatencySet>, u64),
}

pub(crate) fn store_counters(shared: &Shared, p: &FrameProcessor, published: u64) {
    let c = p.counters();
    shared.frames.store(c.frames, Ordering::Relaxed);
    shared.published.store(published, Ordering::Relaxed);
    shared.lost.store(c.lost, Ordering::Relaxed);
    // The wire's `duplicates` counts duplicate and late (out-of-order) frames.
    shared
        .duplicates
        .store(c.duplicates + c.reordered, Ordering::Relaxed);
    shared.rejected.store(c.rejected, Ordering::Relaxed);
    shared.restarts.store(c.restarts, Ordering::Relaxed);
    shared.count_jumps.store(c.count_jumps, Ordering::Relaxed);
    shared
        .invalid_inputs
        .store(c.invalid_inputs, Ordering::Relaxed);
    shared.stale_events.store(c.stale_events, Ordering::Relaxed);
}

/// The reporter: merges intervals, writes the interval log, publishes `LoopStats`
/// (and updates the OpenMetrics endpoint, when there is one).
#[allow(clippy::too_many_arguments)]
pub(crate) fn reporter_thread(
    rx: Receiver<ToReporter>,
    empties: SyncSender<Box<LatencySet>>,
    shared: Arc<Shared>,
    instance: &str,
    axes: usize,
    budget_ns: u64,
    start_ns: u64,
    metrics: Option<Arc<MetricsExporter>>,
) -> (LatencySet, IntervalLog) {
    let mut total = LatencySet::new(start_ns);
    let mut log = IntervalLog::new(start_ns);
    let stats_node = qos::create_server_node("reporter");
    let stats_pub = stats_node.as_ref().map_err(Clone::clone).and_then(|node| {
        let names = ServiceNames::new(instance)?;
        let svc = qos::stats_service(node, &names)?;
        qos::stats_publisher(&svc)
    });
    if let Err(e) = &stats_pub {
        eprintln!("warning: no stats service: {e}");
    }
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
            ToReporter::Interval(s, t) => (s, t, false),
            ToReporter::Done(s, t) => (s, t, true),
        };
        total.add(&set);
        if !set.e2e.is_empty() || !done {
            let _ = log.append(&set, end_ns);
        }
        {
            let e2e = Percentiles::of(&set.e2e);
            let compute = Percentiles::of(&set.compute);
            let stats = LoopStats {
                abi_version: ABI_VERSION,
                axis_count: axes as u32,
                budget_ns,
                uptime_ns: end_ns.saturating_sub(start_ns),
                frames: shared.frames.load(Ordering::Relaxed),
                published: shared.published.load(Ordering::Relaxed),
                misses: total.misses,
                lost: shared.lost.load(Ordering::Relaxed),
                duplicates: shared.duplicates.load(Ordering::Relaxed),
                rejected: shared.rejected.load(Ordering::Relaxed),
                restarts: shared.restarts.load(Ordering::Relaxed),
                count_jumps: shared.count_jumps.load(Ordering::Relaxed),
                invalid_inputs: shared.invalid_inputs.load(Ordering::Relaxed),
                stale_events: shared.stale_events.load(Ordering::Relaxed),
                interval_frames: set.e2e.len(),
                e2e_p50_ns: e2e.p50,
                e2e_p99_ns: e2e.p99,
                e2e_p999_ns: e2e.p999,
                e2e_max_ns: e2e.max,
                compute_p50_ns: compute.p50,
                compute_p99_ns: compute.p99,
                compute_p999_ns: compute.p999,
                compute_max_ns: compute.max,
            };
            if let Ok(p) = &stats_pub {
                let _ = p.send_copy(stats);
            }
            if let Some(m) = &metrics {
                m.update(&MetricsSnapshot {
                    counters: MetricsCounters::from_stats(&stats),
                    e2e: &set.e2e,
                    compute: &set.compute,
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
    (total, log)
}
