//! `bench-child`: the bench's hidden helper processes.
//!
//! - `--role subscriber` receives every estimate frame of an instance and
//!   measures delivery latency = its receive time − `sample_time_ns` into a
//!   pre-allocated HDR histogram; at the end it writes `delivery.hgrm` and
//!   `delivery.json` ([`SubscriberReport`]) into `--out`.
//! - `--role forwarder` is the floor: a plain iceoryx2 hop that copies each
//!   sample frame into an estimates frame of the same length (count →
//!   position, nothing computed), sends and notifies, waiting the way
//!   `--wait` says (a faithful small copy of the server's three waits).
//!
//! Both print `ready` on stdout once every port exists, so the bench starts
//! the source only when nobody can miss its first frame. Inside the
//! per-frame loops nothing allocates, formats or prints.

use crate::cli::{BenchChildArgs, WaitMode};
use anyhow::{Context, bail};
use encoder_estimator::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, EstimateHeader, SampleHeader, frame_flags,
};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use encoder_estimator::metrics::{self, Percentiles};
use encoder_estimator::rt::wait::Waiter;
use encoder_estimator::rt::{clock, sched, signals};
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Duration;

type Ipc = ipc::Service;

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
    /// Delivery latency (receive − sample time) percentiles, ns.
    pub e2e_ns: Percentiles,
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

fn node(role: &str) -> anyhow::Result<Node<Ipc>> {
    encoder_estimator::ipc::client::quiet_iceoryx2_logs();
    let name = NodeName::new(&format!("encoder-estimator-bench-{role}"))
        .map_err(|e| anyhow::anyhow!("node name: {e:?}"))?;
    NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("cannot create the iceoryx2 node: {e:?}"))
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
    let blocking = args.wait != WaitMode::Spin;

    let names = ServiceNames::new(&args.instance.instance)?;
    let node = node("subscriber")?;
    let service = qos::estimates_service(&node, &names)?;
    let ready_svc = qos::estimates_ready_service(&node, &names)?;
    let sub = qos::estimates_subscriber(&service)?;
    let listener = qos::listener(&ready_svc)?;
    let mut hist = metrics::new_histogram();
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
            let latency = now.saturating_sub(h.sample_time_ns);
            metrics::record_clamped(&mut hist, latency);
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

type SampleIn = iceoryx2::sample::Sample<Ipc, [AxisSample], SampleHeader>;

struct ForwardPorts {
    samples: qos::SamplesSubscriber,
    estimates: qos::EstimatesPublisher,
    notifier: iceoryx2::port::notifier::Notifier<Ipc>,
}

#[inline]
fn take(p: &ForwardPorts) -> Option<SampleIn> {
    p.samples.receive().ok().flatten()
}

/// Copy one frame through: count → position, nothing computed.
#[inline]
fn forward(p: &ForwardPorts, sample: SampleIn, output_sequence: &mut u64) -> Option<u64> {
    let receive_ns = clock::monotonic_ns();
    let h = *sample.user_header();
    let input = sample.payload();
    let n = (h.axis_count as usize).min(input.len());
    let out = p.estimates.loan_slice_uninit(n).ok()?;
    let mut out = out.write_from_fn(|i| AxisEstimate {
        position: f64::from(input[i].count),
        ..AxisEstimate::default()
    });
    drop(sample);
    let publish_ns = clock::monotonic_ns();
    *output_sequence += 1;
    *out.user_header_mut() = EstimateHeader {
        sequence: h.sequence,
        sample_time_ns: h.sample_time_ns,
        receive_time_ns: receive_ns,
        publish_time_ns: publish_ns,
        output_sequence: *output_sequence,
        compute_ns: (publish_ns - receive_ns).min(u64::from(u32::MAX)) as u32,
        flags: 0,
        axis_count: n as u32,
        abi_version: ABI_VERSION,
    };
    out.send().ok()?;
    let _ = p.notifier.notify();
    Some(h.sample_time_ns)
}

fn forwarder(args: &BenchChildArgs) -> anyhow::Result<()> {
    let stop = signals::install_termination_handler();
    let period_ns = (args.period_us * 1e3).round() as u64;
    let margin_ns = (args.margin_us.clamp(0.0, args.period_us) * 1e3).round() as u64;
    let names = ServiceNames::new(&args.instance.instance)?;
    let node = node("forwarder")?;
    let samples_svc = qos::samples_service(&node, &names)?;
    let estimates_svc = qos::estimates_service(&node, &names)?;
    let samples_ready_svc = qos::samples_ready_service(&node, &names)?;
    let estimates_ready_svc = qos::estimates_ready_service(&node, &names)?;
    let ports = ForwardPorts {
        samples: qos::samples_subscriber(&samples_svc)?,
        estimates: qos::estimates_publisher(&estimates_svc, args.axes)?,
        notifier: qos::notifier(&estimates_ready_svc)?,
    };
    let samples_ready = qos::listener(&samples_ready_svc)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("cannot create the WaitSet: {e:?}"))?;
    let _guard = if args.wait == WaitMode::Event {
        Some(
            waitset
                .attach_notification(&samples_ready)
                .map_err(|e| anyhow::anyhow!("cannot attach samples-ready: {e:?}"))?,
        )
    } else {
        None
    };
    realtime(args);
    // Fault the publish path in before the first frame, as the server does.
    if let Ok(s) = ports.estimates.loan_slice_uninit(args.axes) {
        drop(s);
    }
    ready();

    let start = clock::monotonic_ns();
    let deadline = deadline_of(args, start);
    let mut waiter = Waiter::new(crate::serve::wait_strategy(args.wait), period_ns, margin_ns);
    let mut forwarded = 0u64;
    let mut output_sequence = 0u64;
    'run: while forwarded < args.frames {
        // ---- wait: the server's own wait code ----
        let mut frame = waiter.wait(
            || take(&ports),
            |timeout_ns| {
                let _ = waitset.wait_and_process_once_with_timeout(
                    |_| {
                        let _ = samples_ready.try_wait(|_| {});
                        CallbackProgression::Continue
                    },
                    Duration::from_nanos(timeout_ns),
                );
            },
            deadline,
            stop,
        );
        // ---- forward every queued frame, oldest first ----
        while let Some(sample) = frame.take() {
            if let Some(t) = forward(&ports, sample, &mut output_sequence) {
                waiter.observe(t);
                forwarded += 1;
            }
            if forwarded >= args.frames {
                break 'run;
            }
            frame = take(&ports);
        }
        if stop.load(Ordering::Relaxed) || clock::monotonic_ns() >= deadline {
            break;
        }
    }
    drop(_guard);
    drop(waitset);
    drop(samples_ready);
    drop(ports);
    drop(node);
    Ok(())
}
