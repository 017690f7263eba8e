//! `bench-child`: the bench's hidden helper processes.
//!
//! - `--role subscriber` receives every estimate frame of an instance and
//!   measures delivery latency = its receive time − the instant the source
//!   published the frame (`--publish-times`, [`crate::publish_times`]; without
//!   it, − `sample_time_ns`) and the age of the data = its receive time −
//!   `sample_time_ns` (the instant the counts describe, so the source's own
//!   wake-up lateness is in it) into pre-allocated HDR histograms; at the end
//!   it writes `delivery.hgrm` and `delivery.json` ([`SubscriberReport`]) into
//!   `--out`.
//! - `--role forwarder` is the floor: a plain iceoryx2 hop that copies each
//!   sample frame into an estimates frame of the same length (count →
//!   position, nothing computed), sends and notifies, with the server's own
//!   port set, estimate sender and wait code (`rt::ports`, `rt::wait`).
//!
//! Both print `ready` on stdout once every port exists, so the bench starts
//! the source only when nobody can miss its first frame. Inside the
//! per-frame loops nothing allocates, formats or prints.

use crate::cli::{BenchChildArgs, WaitStrategy};
use anyhow::{Context, bail};
use encoder_estimator::ipc::abi::{EstimateHeader, frame_flags};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use encoder_estimator::metrics::{self, Percentiles};
use encoder_estimator::rt::ports::{EstimateSender, ServerPorts};
use encoder_estimator::rt::wait::Waiter;
use encoder_estimator::rt::{clock, sched, signals};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// What the subscriber measured (`delivery.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(crate) struct SubscriberReport {
    /// Frames the source was asked to send.
    pub frames: u64,
    /// Frames up to the highest sequence received (what an interrupted run reached).
    #[serde(default)]
    pub reached: u64,
    /// Distinct frames of `first_expected ..` received.
    pub received: u64,
    /// `frames − received`: never delivered (overwritten, dropped, or not sent).
    pub lost: u64,
    /// Frames whose sequence was not above the last one (restarts, repeats).
    pub duplicates: u64,
    /// Deliveries later than `budget_ns`.
    pub misses: u64,
    /// Deadline, ns.
    pub budget_ns: u64,
    /// First and last sequence received.
    pub first_sequence: Option<u64>,
    /// Last sequence received.
    pub last_sequence: Option<u64>,
    /// Delivery latency (receive − publish instant; receive − sample time
    /// when the source stored no publish instant) percentiles, ns.
    pub e2e_ns: Percentiles,
    /// Age of the data at the subscriber (receive − `sample_time_ns`, the
    /// instant the counts describe: the source's wake-up lateness included), ns.
    #[serde(default)]
    pub sample_age_ns: Percentiles,
    /// Frames whose publish instant the source stored (the rest are measured
    /// from their sample time).
    #[serde(default)]
    pub publish_timed: u64,
    /// Whether the subscriber blocked on the event (true) or busy-polled.
    pub blocking: bool,
}

/// Run one helper role.
pub(crate) fn run(args: &BenchChildArgs) -> anyhow::Result<()> {
    crate::cli::check_axes_and_period(args.axes, args.period_us)?;
    if args.frames == 0 {
        bail!("--frames 0: must be at least 1");
    }
    if !(0..=99).contains(&args.priority) {
        bail!("--priority {}: must be between 0 and 99", args.priority);
    }
    match args.role.as_str() {
        "subscriber" => subscriber(args),
        "forwarder" => forwarder(args),
        other => bail!("--role {other}: must be `subscriber` or `forwarder`"),
    }
}

fn realtime(args: &BenchChildArgs) {
    let rt = sched::make_realtime(args.cpu, args.priority);
    for w in &rt.warnings {
        // cpu_dma_latency is held by the server already; the rest matters.
        if !w.contains("cpu_dma_latency") {
            eprintln!("bench-child {}: {w}", args.role);
        }
    }
    // Keep the file open (dma latency) for the whole run.
    std::mem::forget(rt.dma_latency);
}

fn ready() {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "ready");
    let _ = out.flush();
}

fn deadline_of(args: &BenchChildArgs, start: u64) -> u64 {
    args.duration
        .filter(|d| d.is_finite() && *d > 0.0)
        .map_or(u64::MAX, |d| start + (d * 1e9) as u64)
}

/// What the subscriber counts of the estimate frames it receives: the
/// expected ones are `first_expected ..= last_expected`.
struct Tally {
    first_expected: u64,
    last_expected: u64,
    budget_ns: u64,
    publish_times: Option<crate::publish_times::PublishTimes>,
    /// Delivery latency: from the publish instant when stored, else the sample's age.
    hist: hdrhistogram::Histogram<u64>,
    age_hist: hdrhistogram::Histogram<u64>,
    publish_timed: u64,
    received: u64,
    duplicates: u64,
    misses: u64,
    first_seen: Option<u64>,
    highest: Option<u64>,
}

impl Tally {
    fn new(
        first_expected: u64,
        frames: u64,
        budget_ns: u64,
        publish_times: Option<crate::publish_times::PublishTimes>,
    ) -> Self {
        Self {
            first_expected,
            last_expected: first_expected + frames - 1,
            budget_ns,
            publish_times,
            hist: metrics::new_histogram(),
            age_hist: metrics::new_histogram(),
            publish_timed: 0,
            received: 0,
            duplicates: 0,
            misses: 0,
            first_seen: None,
            highest: None,
        }
    }

    /// Counts the frame of header `h` received at `now` (ns); `true` when it
    /// is the last one expected.
    fn take(&mut self, h: &EstimateHeader, now: u64) -> bool {
        if h.flags & (frame_flags::STALE | frame_flags::REJECTED) != 0 {
            return false;
        }
        if self.highest.is_some_and(|hi| h.sequence <= hi) {
            self.duplicates += 1;
            return false;
        }
        if h.sequence < self.first_expected || h.sequence > self.last_expected {
            return false;
        }
        let sent = self
            .publish_times
            .as_ref()
            .and_then(|t| t.get(h.sequence - self.first_expected));
        self.publish_timed += u64::from(sent.is_some());
        let age = now.saturating_sub(h.sample_time_ns);
        let latency = sent.map_or(age, |t| now.saturating_sub(t));
        metrics::record_clamped(&mut self.hist, latency);
        metrics::record_clamped(&mut self.age_hist, age);
        self.misses += u64::from(latency > self.budget_ns);
        self.received += 1;
        self.highest = Some(h.sequence);
        if self.first_seen.is_none() {
            self.first_seen = Some(h.sequence);
        }
        h.sequence >= self.last_expected
    }

    /// The report of a run of `frames` frames (`blocking`: the subscriber waited on events).
    fn report(&self, frames: u64, blocking: bool) -> SubscriberReport {
        SubscriberReport {
            frames,
            reached: self.highest.map_or(0, |h| h + 1 - self.first_expected),
            received: self.received,
            lost: frames.saturating_sub(self.received),
            duplicates: self.duplicates,
            misses: self.misses,
            budget_ns: self.budget_ns,
            first_sequence: self.first_seen,
            last_sequence: self.highest,
            e2e_ns: Percentiles::of(&self.hist),
            sample_age_ns: Percentiles::of(&self.age_hist),
            publish_timed: self.publish_timed,
            blocking,
        }
    }
}

fn subscriber(args: &BenchChildArgs) -> anyhow::Result<()> {
    let stop = signals::install_termination_handler();
    let out_dir = args
        .out
        .as_deref()
        .context("--out DIR is required for the subscriber")?;
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    let period_ns = (args.period_us * 1e3).round() as u64;
    let budget_ns = args
        .budget_us
        .map_or(period_ns, |b| (b * 1e3).round() as u64);
    let blocking = args.wait != WaitStrategy::Spin;

    let names = ServiceNames::new(&args.instance.instance)?;
    let node = qos::create_server_node("bench-subscriber")?;
    let service = qos::estimates_service(&node, &names)?;
    let ready_svc = qos::estimates_ready_service(&node, &names)?;
    let sub = qos::estimates_subscriber(&service)?;
    let listener = qos::listener(&ready_svc)?;
    let publish_times = args
        .publish_times
        .as_deref()
        .map(crate::publish_times::PublishTimes::open)
        .transpose()?;
    let mut tally = Tally::new(args.first_sequence, args.frames, budget_ns, publish_times);
    realtime(args);
    ready();

    let start = clock::monotonic_ns();
    let hard_deadline = deadline_of(args, start);
    let mut spins = 0u32;

    'run: loop {
        // ---- take every queued frame, oldest first ----
        while let Ok(Some(sample)) = sub.receive() {
            let now = clock::monotonic_ns();
            let h: EstimateHeader = *sample.user_header();
            drop(sample);
            if tally.take(&h, now) {
                break 'run;
            }
        }
        // ---- wait ----
        if blocking {
            // Returns at the first notification (and drains pending ones).
            let _ = listener.timed_wait(|_| {}, Duration::from_millis(50));
            if stop.load(Ordering::Relaxed) || clock::monotonic_ns() >= hard_deadline {
                break;
            }
        } else {
            spins = spins.wrapping_add(1);
            if spins % 64 == 0 {
                let _ = listener.try_wait(|_| {});
                if stop.load(Ordering::Relaxed) || clock::monotonic_ns() >= hard_deadline {
                    break;
                }
            }
            core::hint::spin_loop();
        }
    }

    let report = tally.report(args.frames, blocking);
    write_report(out_dir, &tally.hist, &report)?;
    drop(listener);
    drop(sub);
    drop(node);
    Ok(())
}

fn write_report(
    dir: &Path,
    hist: &hdrhistogram::Histogram<u64>,
    report: &SubscriberReport,
) -> anyhow::Result<()> {
    let path = dir.join("delivery.hgrm");
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(&path).with_context(|| format!("cannot write {}", path.display()))?,
    );
    metrics::write_hgrm(hist, &mut f)?;
    f.flush()?;
    let path = dir.join("delivery.json");
    std::fs::write(&path, serde_json::to_string_pretty(report)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

fn forwarder(args: &BenchChildArgs) -> anyhow::Result<()> {
    let stop = signals::install_termination_handler();
    let period_ns = (args.period_us * 1e3).round() as u64;
    let margin_ns = (args.margin_us.clamp(0.0, args.period_us) * 1e3).round() as u64;
    let wait = args.wait;
    let names = ServiceNames::new(&args.instance.instance)?;
    // The server's own port set, wait code and estimate sender: the floor
    // differs from the server only in "no filter".
    let ports = ServerPorts::open(&names, "bench-forwarder", args.axes)?;
    let _attached = ports.attach(wait)?;
    realtime(args);
    let mut sender = EstimateSender::new(&ports, args.axes);
    ready();

    let start = clock::monotonic_ns();
    let deadline = deadline_of(args, start);
    let mut waiter = Waiter::new(wait, period_ns, margin_ns);
    let mut forwarded = 0u64;
    'run: while forwarded < args.frames {
        let mut frame = waiter.wait(|| ports.take(), |t| ports.block(t), deadline, stop);
        // ---- forward every queued frame, oldest first: count → position ----
        while let Some(sample) = frame.take() {
            let receive_ns = clock::monotonic_ns();
            let h = *sample.user_header();
            let input = sample.payload();
            let sent = sender.publish(&h, receive_ns, 0, u64::MAX, |out| {
                for (o, s) in out.iter_mut().zip(input) {
                    o.position = f64::from(s.count);
                }
            });
            drop(sample);
            sender.loan_ahead();
            if sent.is_ok() {
                waiter.observe(h.sample_time_ns);
                forwarded += 1;
            }
            if forwarded >= args.frames {
                break 'run;
            }
            frame = ports.take();
        }
        if stop.load(Ordering::Relaxed) || clock::monotonic_ns() >= deadline {
            break;
        }
    }
    Ok(())
}
