//! `serve --metrics-addr`: the run's counters, gauges and latency histograms
//! as OpenMetrics text at `http://ADDR/metrics`, for Prometheus and Grafana.
//!
//! Nothing here runs on the real-time thread. The reporter thread calls
//! [`MetricsExporter::update`] once per reporting interval with the totals it
//! already has and that interval's hdrhistograms; a thread of the exporter's
//! own answers HTTP requests (a small blocking server, `tiny_http`) with the
//! registry encoded by `prometheus-client`. Every metric carries the label
//! [`INSTANCE_LABEL`] (`ee_instance`, the `--instance` name): not `instance`,
//! which is Prometheus's own target label (`HOST:PORT` of the scrape) — a
//! series with its own `instance` is stored as `exported_instance`.
//!
//! The histograms are Prometheus histograms (cumulative over the run) of
//! `e2e` and `compute` in seconds, with edges 1-2-5 per decade from 1 µs to
//! 10 ms plus the budget itself, so `le="<budget>"` counts the frames on
//! time. Bucket counts come from the hdrhistograms, whose resolution is 3
//! significant digits: each value is counted by the low end of its
//! hdrhistogram range, so one within 0.1 % above an edge may be counted
//! below it. The exact miss count is the `misses` counter.

use crate::counters::Counters;
use hdrhistogram::Histogram;
use prometheus_client::encoding::{EncodeMetric, MetricEncoder, NoLabelSet};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::{MetricType, TypedMetric};
use prometheus_client::registry::{Registry, Unit};
use std::borrow::Cow;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// The label naming the server's `--instance` on every metric. It was
/// `instance` until the label collided with Prometheus's target label (the
/// one rename issue 23 allowed).
pub const INSTANCE_LABEL: &str = "ee_instance";

/// What the reporter hands over once per interval.
#[derive(Debug)]
pub struct MetricsSnapshot<'a> {
    /// Totals since start: one `encoder_estimator_<name>_total` counter each.
    pub counters: Counters,
    /// Axes served.
    pub axes: u64,
    /// Deadline, ns.
    pub budget_ns: u64,
    /// This interval's e2e latencies, ns.
    pub e2e: &'a Histogram<u64>,
    /// This interval's compute latencies, ns.
    pub compute: &'a Histogram<u64>,
    /// Per axis, the edge offsets its filter has learnt (counts, by boundary
    /// mod 4) and the differences learnt from; `None`: it learns none.
    pub edge_offsets: &'a [Option<([f64; 4], u32)>],
    /// The run is over: these are the final values (`finished` becomes 1).
    pub final_update: bool,
}

/// Why the exporter could not start.
#[derive(Debug)]
pub struct MetricsError {
    /// The address asked for.
    pub addr: String,
    /// What went wrong.
    pub kind: MetricsErrorKind,
}

/// What went wrong binding the exporter.
#[derive(Debug)]
#[non_exhaustive]
pub enum MetricsErrorKind {
    /// The address is not `IP:PORT`.
    NotAnAddress(std::net::AddrParseError),
    /// The address parses but cannot be listened on (in use, not local, not permitted).
    Listen(Box<dyn std::error::Error + Send + Sync>),
    /// The HTTP thread could not be started.
    Thread(std::io::Error),
}

impl core::fmt::Display for MetricsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let what = match self.kind {
            MetricsErrorKind::NotAnAddress(_) => "not an IP:PORT address",
            MetricsErrorKind::Listen(_) => "cannot listen",
            MetricsErrorKind::Thread(_) => "cannot start the HTTP thread",
        };
        write!(f, "metrics address {}: {what}", self.addr)
    }
}

impl std::error::Error for MetricsError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match &self.kind {
            MetricsErrorKind::NotAnAddress(e) => Some(e),
            MetricsErrorKind::Listen(e) => Some(e.as_ref()),
            MetricsErrorKind::Thread(e) => Some(e),
        }
    }
}

/// Histogram edges in seconds: 1-2-5 from 1 µs to 10 ms, plus the budget.
pub fn bucket_edges_ns(budget_ns: u64) -> Vec<u64> {
    let mut edges = Vec::new();
    let mut decade = 1_000u64;
    while decade <= 10_000_000 {
        for m in [1, 2, 5] {
            let e = decade * m;
            if e <= 10_000_000 {
                edges.push(e);
            }
        }
        decade *= 10;
    }
    if budget_ns > 0 && !edges.contains(&budget_ns) {
        edges.push(budget_ns);
    }
    edges.sort_unstable();
    edges
}

/// A Prometheus histogram fed from bucket counts (not single observations).
#[derive(Debug)]
struct BucketHistogram {
    edges_ns: Vec<u64>,
    inner: Mutex<BucketState>,
}

#[derive(Debug, Default)]
struct BucketState {
    sum_s: f64,
    count: u64,
    /// Per edge, then +Inf (not cumulative).
    counts: Vec<u64>,
}

impl BucketHistogram {
    fn new(edges_ns: Vec<u64>) -> Self {
        let n = edges_ns.len() + 1;
        Self {
            edges_ns,
            inner: Mutex::new(BucketState {
                counts: vec![0; n],
                ..BucketState::default()
            }),
        }
    }

    /// Adds every value of `h` (ns) to its bucket.
    fn add(&self, h: &Histogram<u64>) {
        let mut s = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        for v in h.iter_recorded() {
            // Bucketed by the low end of hdrhistogram's value range (a value on
            // an edge counts ≤ it); summed at its middle.
            let low = h.lowest_equivalent(v.value_iterated_to());
            let n = v.count_at_value();
            let i = self.edges_ns.partition_point(|&e| e < low);
            s.counts[i] += n;
            s.count += n;
            s.sum_s += h.median_equivalent(low) as f64 / 1e9 * n as f64;
        }
    }
}

impl TypedMetric for BucketHistogram {
    const TYPE: MetricType = MetricType::Histogram;
}

impl EncodeMetric for BucketHistogram {
    fn encode(&self, mut encoder: MetricEncoder<'_>) -> Result<(), std::fmt::Error> {
        let s = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        let mut buckets: Vec<(f64, u64)> = self
            .edges_ns
            .iter()
            .zip(&s.counts)
            .map(|(&e, &c)| (e as f64 / 1e9, c))
            .collect();
        buckets.push((f64::MAX, s.counts[self.edges_ns.len()]));
        encoder.encode_histogram::<NoLabelSet>(s.sum_s, s.count, &buckets, None)
    }

    fn metric_type(&self) -> MetricType {
        Self::TYPE
    }
}

/// Every metric of the endpoint.
#[derive(Debug)]
struct Metrics {
    /// One per [`Counters::INFO`] entry, in its order.
    counters: Vec<Counter>,
    axes: Gauge,
    budget_seconds: Gauge<f64, AtomicU64>,
    rt_cpu_percent: Gauge<f64, AtomicU64>,
    finished: Gauge,
    updates: Counter,
    e2e: Arc<BucketHistogram>,
    compute: Arc<BucketHistogram>,
    /// Per axis and edge (boundary mod 4), the learnt edge offset, counts.
    edge_offset: Family<Labels, Gauge<f64, AtomicU64>>,
    /// Per axis, the differences its edge offsets were learnt from.
    edge_differences: Family<Labels, Gauge>,
}

/// The labels of a per-axis metric: `axis` and, for an edge's, `edge`.
type Labels = Vec<(&'static str, String)>;

/// Wrapper so that an `Arc`ed histogram can be registered.
#[derive(Debug)]
struct Shared<T>(Arc<T>);

impl<T: EncodeMetric> EncodeMetric for Shared<T> {
    fn encode(&self, encoder: MetricEncoder<'_>) -> Result<(), std::fmt::Error> {
        self.0.encode(encoder)
    }
    fn metric_type(&self) -> MetricType {
        self.0.metric_type()
    }
}

/// CPU time of one thread of this process, from `/proc/self/task/TID/schedstat`.
#[derive(Debug, Default)]
struct CpuClock {
    tid: Option<i32>,
    last: Option<(u64, u64)>,
}

fn thread_cpu_ns(tid: i32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/self/task/{tid}/schedstat")).ok()?;
    text.split_whitespace().next()?.parse().ok()
}

/// The registry, its HTTP thread, and the entry point the reporter calls.
pub struct MetricsExporter {
    registry: Arc<Registry>,
    metrics: Metrics,
    cpu: Mutex<CpuClock>,
    addr: SocketAddr,
    server: Arc<tiny_http::Server>,
    thread: Option<JoinHandle<()>>,
    scrapes: Arc<AtomicU64>,
}

impl core::fmt::Debug for MetricsExporter {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("MetricsExporter")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl MetricsExporter {
    /// Listens on `addr` (e.g. `127.0.0.1:9464`) and starts the HTTP thread.
    /// Call before any iceoryx2 service exists: a bad address fails here.
    pub fn bind(addr: &str, instance: &str, budget_ns: u64) -> Result<Self, MetricsError> {
        let err = |kind| MetricsError {
            addr: addr.to_owned(),
            kind,
        };
        let sock: SocketAddr = addr
            .parse()
            .map_err(|e| err(MetricsErrorKind::NotAnAddress(e)))?;
        let server = tiny_http::Server::http(sock).map_err(|e| err(MetricsErrorKind::Listen(e)))?;
        let local = server.server_addr().to_ip().unwrap_or(sock);

        let mut registry = Registry::with_prefix_and_labels(
            "encoder_estimator",
            [(
                Cow::Borrowed(INSTANCE_LABEL),
                Cow::Owned(instance.to_owned()),
            )]
            .into_iter(),
        );
        let counters: Vec<Counter> = Counters::INFO
            .iter()
            .map(|info| {
                let c = Counter::default();
                // The registry ends the help with a period of its own.
                let help = info.help.trim_end_matches('.');
                registry.register(info.name, help, c.clone());
                c
            })
            .collect();
        let edges = bucket_edges_ns(budget_ns);
        let metrics = Metrics {
            counters,
            axes: Gauge::default(),
            budget_seconds: Gauge::default(),
            rt_cpu_percent: Gauge::default(),
            finished: Gauge::default(),
            updates: Counter::default(),
            e2e: Arc::new(BucketHistogram::new(edges.clone())),
            compute: Arc::new(BucketHistogram::new(edges)),
            edge_offset: Family::default(),
            edge_differences: Family::default(),
        };
        registry.register(
            "edge_offset_counts",
            "Edge offset an sslkf:edges axis has learnt, counts, per axis and edge (boundary mod 4)",
            metrics.edge_offset.clone(),
        );
        registry.register(
            "edge_offset_differences",
            "Differences an sslkf:edges axis's edge offsets were learnt from",
            metrics.edge_differences.clone(),
        );
        metrics.budget_seconds.set(budget_ns as f64 / 1e9);
        registry.register("axes", "Axes served", metrics.axes.clone());
        registry.register_with_unit(
            "budget",
            "Deadline for publish - sample time",
            Unit::Seconds,
            metrics.budget_seconds.clone(),
        );
        registry.register(
            "rt_cpu_percent",
            "CPU time of the real-time thread over the last interval, percent of one CPU",
            metrics.rt_cpu_percent.clone(),
        );
        registry.register(
            "finished",
            "1 once the run is over and these are its final values",
            metrics.finished.clone(),
        );
        registry.register(
            "reporter_updates",
            "Intervals the reporter handed to this endpoint",
            metrics.updates.clone(),
        );
        for (name, help, histogram) in [
            (
                "e2e",
                "End-to-end latency: publish time - sample time",
                &metrics.e2e,
            ),
            (
                "compute",
                "Compute latency: publish time - receive time",
                &metrics.compute,
            ),
        ] {
            let histogram = Shared(Arc::clone(histogram));
            registry.register_with_unit(name, help, Unit::Seconds, histogram);
        }

        let registry = Arc::new(registry);
        let server = Arc::new(server);
        let scrapes = Arc::new(AtomicU64::new(0));
        let thread = {
            let registry = Arc::clone(&registry);
            let server = Arc::clone(&server);
            let scrapes = Arc::clone(&scrapes);
            std::thread::Builder::new()
                .name("ee-metrics".into())
                .spawn(move || serve_http(&server, &registry, &scrapes))
                .map_err(|e| err(MetricsErrorKind::Thread(e)))?
        };
        Ok(Self {
            registry,
            metrics,
            cpu: Mutex::new(CpuClock::default()),
            addr: local,
            server,
            thread: Some(thread),
            scrapes,
        })
    }

    /// The address actually listened on (port 0 resolved).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Requests answered so far.
    pub fn scrapes(&self) -> u64 {
        self.scrapes.load(Ordering::Relaxed)
    }

    /// The thread whose CPU time `rt_cpu_percent` reports (the real-time
    /// thread's kernel id, `gettid()`); until set the gauge stays 0.
    pub fn watch_thread(&self, tid: i32) {
        let mut c = self.cpu.lock().unwrap_or_else(|e| e.into_inner());
        c.tid = Some(tid);
        c.last = thread_cpu_ns(tid).map(|cpu| (crate::clock::monotonic_ns(), cpu));
    }

    /// One reporting interval: set the counters, add the interval's
    /// histograms, recompute the real-time thread's CPU share.
    pub fn update(&self, snapshot: &MetricsSnapshot<'_>) {
        for ((_, value), counter) in snapshot.counters.values().zip(&self.metrics.counters) {
            // Absolute totals from the loop: a counter never goes down within a run.
            counter.inner().fetch_max(value, Ordering::Relaxed);
        }
        self.metrics.axes.set(snapshot.axes as i64);
        self.metrics
            .budget_seconds
            .set(snapshot.budget_ns as f64 / 1e9);
        self.metrics.e2e.add(snapshot.e2e);
        self.metrics.compute.add(snapshot.compute);
        for (axis, learnt) in snapshot.edge_offsets.iter().enumerate() {
            let labels = |edge: Option<usize>| {
                let mut l = vec![("axis", axis.to_string())];
                l.extend(edge.map(|e| ("edge", e.to_string())));
                l
            };
            match learnt {
                Some((offsets, differences)) => {
                    for (edge, &v) in offsets.iter().enumerate() {
                        self.metrics
                            .edge_offset
                            .get_or_create(&labels(Some(edge)))
                            .set(v);
                    }
                    (self.metrics.edge_differences)
                        .get_or_create(&labels(None))
                        .set(i64::from(*differences));
                }
                // A filter that learns none (any more, after a retune): no series.
                None => {
                    for edge in 0..4 {
                        self.metrics.edge_offset.remove(&labels(Some(edge)));
                    }
                    self.metrics.edge_differences.remove(&labels(None));
                }
            }
        }
        {
            let mut clock = self.cpu.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(tid) = clock.tid {
                let now = crate::clock::monotonic_ns();
                if let (Some(cpu), Some((t0, c0))) = (thread_cpu_ns(tid), clock.last) {
                    if now > t0 {
                        let pct = 100.0 * cpu.saturating_sub(c0) as f64 / (now - t0) as f64;
                        self.metrics.rt_cpu_percent.set(pct);
                    }
                    clock.last = Some((now, cpu));
                }
            }
        }
        self.metrics.updates.inc();
        if snapshot.final_update {
            self.metrics.finished.set(1);
        }
    }

    /// The text a scrape returns now.
    pub fn encode(&self) -> String {
        encode(&self.registry)
    }
}

fn encode(registry: &Registry) -> String {
    let mut out = String::new();
    // Writing into a String cannot fail.
    let _ = prometheus_client::encoding::text::encode(&mut out, registry);
    out
}

fn serve_http(server: &tiny_http::Server, registry: &Registry, scrapes: &AtomicU64) {
    for request in server.incoming_requests() {
        let path = request.url().split('?').next().unwrap_or("");
        let response = if path == "/metrics" {
            let header = tiny_http::Header::from_bytes(
                &b"Content-Type"[..],
                &b"application/openmetrics-text; version=1.0.0; charset=utf-8"[..],
            )
            .expect("a valid header");
            tiny_http::Response::from_string(encode(registry)).with_header(header)
        } else {
            tiny_http::Response::from_string("encoder-estimator: metrics are at /metrics\n")
                .with_status_code(404)
        };
        let _ = request.respond(response);
        scrapes.fetch_add(1, Ordering::Relaxed);
    }
}

impl Drop for MetricsExporter {
    fn drop(&mut self) {
        self.server.unblock();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The kernel id of the calling thread (for [`MetricsExporter::watch_thread`]).
pub fn current_tid() -> i32 {
    // SAFETY: gettid has no preconditions and cannot fail.
    unsafe { libc::gettid() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_counter_is_exported_with_its_value_works() {
        let sut = MetricsExporter::bind("127.0.0.1:0", "unit", 150_000).unwrap();
        let h = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).unwrap();
        let counters = crate::counters::one_bit_each();
        sut.update(&MetricsSnapshot {
            counters,
            axes: 4,
            budget_ns: 150_000,
            e2e: &h,
            compute: &h,
            edge_offsets: &[],
            final_update: false,
        });
        let text = sut.encode();
        for (i, info) in Counters::INFO.iter().enumerate() {
            let name = format!("encoder_estimator_{}_total", info.name);
            let line = format!("{name}{{{INSTANCE_LABEL}=\"unit\"}} {}", 1u64 << i);
            assert!(text.lines().any(|l| l == line), "no `{line}` in\n{text}");
            let help = format!(
                "# HELP encoder_estimator_{} {}",
                info.name,
                info.help.trim_end_matches('.')
            );
            assert!(
                text.lines().any(|l| l.starts_with(&help)),
                "no `{help}` in\n{text}"
            );
        }
    }

    #[test]
    fn bucket_edges_include_the_budget_works() {
        let sut = bucket_edges_ns(150_000);
        assert_eq!(sut.first(), Some(&1_000));
        assert_eq!(sut.last(), Some(&10_000_000));
        assert!(sut.contains(&150_000));
        assert!(sut.windows(2).all(|w| w[0] < w[1]));
        // 1-2-5 over 1 µs..10 ms is 13 edges, plus the budget.
        assert_eq!(sut.len(), 14);
        assert_eq!(bucket_edges_ns(100_000).len(), 13);
    }

    #[test]
    fn bucket_histogram_counts_values_at_or_below_each_edge_works() {
        let sut = BucketHistogram::new(bucket_edges_ns(150_000));
        let mut h = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).unwrap();
        // 10 on time at 20 µs (well inside 20 µs's bucket resolution: exactly an edge).
        h.record_n(20_000, 10).unwrap();
        h.record_n(120_000, 3).unwrap();
        h.record_n(400_000, 2).unwrap();
        h.record_n(50_000_000, 1).unwrap();
        sut.add(&h);
        let s = sut.inner.lock().unwrap();
        assert_eq!(s.count, 16);
        let at = |edge: u64| s.counts[sut.edges_ns.iter().position(|&e| e == edge).unwrap()];
        assert_eq!(at(20_000), 10);
        assert_eq!(at(150_000), 3);
        assert_eq!(at(500_000), 2);
        assert_eq!(s.counts[sut.edges_ns.len()], 1, "+Inf");
        let want = (10.0 * 20e-6) + 3.0 * 120e-6 + 2.0 * 400e-6 + 50e-3;
        assert!(
            (s.sum_s - want).abs() < want * 1e-3,
            "{} vs {want}",
            s.sum_s
        );
    }
}
