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
    let mut hist = metrics::new_histogram();
    let mut age_hist = metrics::new_histogram();
    let publish_times = args
        .publish_times
        .as_deref()
        .map(crate::publish_times::PublishTimes::open)
        .transpose()?;
    let mut publish_timed = 0u64;
    realtime(args);
    ready();

    let first_expected = args.first_sequence;
    let last_expected = first_expected + args.frames - 1;
    let start = clock::monotonic_ns();
    let hard_deadline = deadline_of(args, start);
    let mut received = 0u64;
    let mut duplicates = 0u64;
    let mut misses = 0u64;
    let mut first_seen: Option<u64> = None;
    let mut highest: Option<u64> = None;
    let mut spins = 0u32;

    'run: loop {
        // ---- take every queued frame, oldest first ----
        while let Ok(Some(sample)) = sub.receive() {
            let now = clock::monotonic_ns();
            let h: EstimateHeader = *sample.user_header();
            drop(sample);
            if h.flags & (frame_flags::STALE | frame_flags::REJECTED) != 0 {
                continue;
            }
            if highest.is_some_and(|hi| h.sequence <= hi) {
                duplicates += 1;
                continue;
            }
            if h.sequence < first_expected || h.sequence > last_expected {
                continue;
            }
            let sent = publish_times
                .as_ref()
                .and_then(|t| t.get(h.sequence - first_expected));
            publish_timed += u64::from(sent.is_some());
            let age = now.saturating_sub(h.sample_time_ns);
            let latency = sent.map_or(age, |t| now.saturating_sub(t));
            metrics::record_clamped(&mut hist, latency);
            metrics::record_clamped(&mut age_hist, age);
            misses += u64::from(latency > budget_ns);
            received += 1;
            highest = Some(h.sequence);
            if first_seen.is_none() {
                first_seen = Some(h.sequence);
            }
            if h.sequence >= last_expected {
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

    let report = SubscriberReport {
        frames: args.frames,
        reached: highest.map_or(0, |h| h + 1 - first_expected),
        received,
        lost: args.frames.saturating_sub(received),
        duplicates,
        misses,
        budget_ns,
        first_sequence: first_seen,
        last_sequence: highest,
        e2e_ns: Percentiles::of(&hist),
        sample_age_ns: Percentiles::of(&age_hist),
        publish_timed,
        blocking,
    };
    write_report(out_dir, &hist, &report)?;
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
