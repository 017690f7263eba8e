//! The server: start-up off the real-time path, the real-time loop, and the
//! reporter thread.
//!
//! The loop, top to bottom: **wait** (spin, event or hybrid) → **take** the
//! newest sample frame → **step** every axis in one batched call per filter
//! bank → **publish** the estimates and notify → **record** e2e, compute and
//! wake-up latency. Its budget is one sampling period: a frame is late when
//! `publish_time − sample_time > budget`; late frames are still published,
//! with `LATE` set. Nothing inside the loop allocates (the counting allocator
//! proves it: `rt_allocations` in `summary.json`), locks a lock of ours,
//! logs or formats; the reporter thread does the printing and file writing
//! and receives the histograms by swapping pre-allocated sets through
//! bounded channels that the loop only ever `try_send`s / `try_recv`s.

use crate::config::ServerConfig;
use crate::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, EstimateHeader, SampleHeader, frame_flags,
};
use crate::ipc::error::ClientError;
use crate::ipc::qos;
use crate::ipc::services::ServiceNames;
use crate::metrics::{LatencySet, Percentiles, RunSummary};
use crate::rt::frame::{FrameProcessor, Outcome};
use crate::rt::reporter::{Shared, ToReporter, reporter_thread, store_counters};
use crate::rt::wait::Waiter;
use crate::rt::{alloc, clock, sched, signals};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::TryRecvError;
use std::time::Duration;

pub use crate::rt::wait::WaitStrategy;

/// Everything the server needs to run.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Instance name.
    pub instance: String,
    /// Axes and period.
    pub config: ServerConfig,
    /// Wait strategy.
    pub wait: WaitStrategy,
    /// CPU for the real-time thread.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (0: SCHED_OTHER).
    pub priority: i32,
    /// Deadline, ns.
    pub budget_ns: u64,
    /// Hybrid: wake this long before the expected frame, ns.
    pub margin_ns: u64,
    /// Periods without input before STALE.
    pub stale_periods: u32,
    /// Stop after this many input frames, counted by sequence (processed + lost).
    pub frames: Option<u64>,
    /// Stop after this long.
    pub duration: Option<Duration>,
    /// Export directory.
    pub hist_dir: Option<PathBuf>,
    /// fsync the files in `hist_dir` at most this often (`None`: never).
    pub fsync: Option<Duration>,
}

/// Why the server could not run.
#[derive(Debug)]
#[non_exhaustive]
pub enum ServerError {
    /// Another server holds this instance.
    AlreadyRunning(String),
    /// An iceoryx2 operation failed.
    Ipc(ClientError),
    /// Writing the histograms failed.
    Export(std::io::Error),
    /// Bad options or configuration (an invalid instance name, an axis whose filter cannot be built).
    Options(String),
    /// A file or thread the server needs could not be created.
    Io {
        /// What was attempted.
        what: String,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The reporter thread panicked; the run's totals are lost.
    ReporterPanicked,
}

impl core::fmt::Display for ServerError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::AlreadyRunning(i) => write!(
                f,
                "another encoder-estimator server is already running on instance `{i}`; stop it or use --instance NAME"
            ),
            Self::Ipc(e) => write!(f, "{e}"),
            Self::Export(e) => write!(f, "cannot write the histograms: {e}"),
            Self::Options(m) => write!(f, "{m}"),
            Self::Io { what, source } => write!(f, "{what}: {source}"),
            Self::ReporterPanicked => write!(f, "the reporter thread panicked"),
        }
    }
}

impl std::error::Error for ServerError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Ipc(e) => Some(e),
            Self::Export(e) | Self::Io { source: e, .. } => Some(e),
            _ => None,
        }
    }
}

impl From<ClientError> for ServerError {
    fn from(e: ClientError) -> Self {
        Self::Ipc(e)
    }
}

type Ipc = ipc::Service;

fn ipc_err(operation: &'static str, service: &str, e: impl core::fmt::Debug) -> ServerError {
    ServerError::Ipc(crate::ipc::error::iceoryx(operation, service, e))
}

/// An advisory lock: one server per instance. Released by the kernel when the process dies.
#[derive(Debug)]
struct InstanceLock {
    _file: std::fs::File,
    path: PathBuf,
}

impl InstanceLock {
    fn acquire(instance: &str) -> Result<Self, ServerError> {
        let dir = std::env::temp_dir().join("encoder-estimator");
        std::fs::create_dir_all(&dir).map_err(|source| ServerError::Io {
            what: format!("cannot create {}", dir.display()),
            source,
        })?;
        let path = dir.join(format!("{instance}.lock"));
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|source| ServerError::Io {
                what: format!("cannot open {}", path.display()),
                source,
            })?;
        use std::os::fd::AsRawFd;
        // SAFETY: flock on a file descriptor this function owns; no memory is involved.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            return Err(ServerError::AlreadyRunning(instance.to_owned()));
        }
        Ok(Self { _file: file, path })
    }
}

impl Drop for InstanceLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

struct Ports {
    _node: Node<Ipc>,
    samples: qos::SamplesSubscriber,
    estimates: qos::EstimatesPublisher,
    estimates_ready: Notifier<Ipc>,
    samples_ready: Listener<Ipc>,
}

fn open_ports(names: &ServiceNames, axes: usize) -> Result<Ports, ServerError> {
    let node = qos::create_server_node("server")?;
    let samples_svc = qos::samples_service(&node, names)?;
    let estimates_svc = qos::estimates_service(&node, names)?;
    let samples_ready_svc = qos::samples_ready_service(&node, names)?;
    let estimates_ready_svc = qos::estimates_ready_service(&node, names)?;
    let samples = qos::samples_subscriber(&samples_svc)?;
    let estimates = qos::estimates_publisher(&estimates_svc, axes)?;
    let estimates_ready = qos::notifier(&estimates_ready_svc)?;
    let samples_ready = qos::listener(&samples_ready_svc)?;
    Ok(Ports {
        _node: node,
        samples,
        estimates,
        estimates_ready,
        samples_ready,
    })
}

/// CPU time of the calling thread, ns.
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Run the server until the frame count, the duration or a signal ends it.
pub fn run(opts: &ServerOptions) -> Result<RunSummary, ServerError> {
    crate::rt::preflight::check(opts)?;
    let names =
        ServiceNames::new(&opts.instance).map_err(|e| ServerError::Options(e.to_string()))?;
    let _lock = InstanceLock::acquire(&opts.instance)?;
    iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
    let stop = signals::install_termination_handler();
    crate::ipc::client::cleanup_dead_nodes();

    let axes = opts.config.axes.len();
    let period_ns = (opts.config.period_s * 1e9).round() as u64;
    let mut processor = FrameProcessor::new(&opts.config.axes)
        .map_err(|(axis, e)| ServerError::Options(format!("axis `{axis}`: {e}")))?;

    // Reporter thread first: threads inherit affinity and policy.
    let shared = Arc::new(Shared::default());
    let (full_tx, full_rx) = std::sync::mpsc::sync_channel::<ToReporter>(4);
    let (empty_tx, empty_rx) = std::sync::mpsc::sync_channel::<Box<LatencySet>>(4);
    let start_ns = clock::monotonic_ns();
    for _ in 0..3 {
        let _ = empty_tx.try_send(Box::new(LatencySet::new(start_ns)));
    }
    let reporter_cpu = sched::other_cpu(opts.cpu);
    let reporter = {
        let shared = Arc::clone(&shared);
        let instance = opts.instance.clone();
        let budget_ns = opts.budget_ns;
        let evidence = crate::rt::reporter::Evidence {
            dir: opts.hist_dir.clone(),
            fsync_every: opts.fsync,
            summary: RunSummary {
                budget_ns: opts.budget_ns,
                period_ns,
                axes,
                wait: opts.wait.name().to_owned(),
                ..RunSummary::default()
            },
        };
        std::thread::Builder::new()
            .name("ee-reporter".into())
            .spawn(move || {
                if let Some(c) = reporter_cpu {
                    let _ = sched::pin(c);
                }
                reporter_thread(
                    full_rx, empty_tx, shared, &instance, axes, budget_ns, start_ns, evidence,
                )
            })
            .map_err(|source| ServerError::Io {
                what: "cannot start the reporter thread".into(),
                source,
            })?
    };

    let ports = open_ports(&names, axes)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| ipc_err("create WaitSet", "the server's WaitSet", e))?;
    let _guard = if opts.wait == WaitStrategy::Event {
        Some(
            waitset
                .attach_notification(&ports.samples_ready)
                .map_err(|e| ipc_err("attach to WaitSet", &names.samples_ready, e))?,
        )
    } else {
        None
    };

    let rt = sched::make_realtime(opts.cpu, opts.priority);
    for w in &rt.warnings {
        eprintln!("{w}");
    }
    if opts.wait == WaitStrategy::Spin && rt.fifo_priority.is_some() {
        if let Some((runtime, period)) = sched::rt_throttling() {
            eprintln!(
                "warning: spin at SCHED_FIFO is throttled by the kernel ({runtime}/{period} µs RT runtime): expect a ~{} ms stall each second; use --wait hybrid or --priority 0",
                (period - runtime) / 1000
            );
        }
    }
    eprintln!(
        "encoder-estimator serve: instance `{}`, {} axes in {} bank(s), period {:.1} µs, budget {:.1} µs, wait {}, cpu {}, {}, mlockall {}, ABI v{ABI_VERSION}",
        opts.instance,
        axes,
        processor.banks(),
        period_ns as f64 / 1e3,
        opts.budget_ns as f64 / 1e3,
        opts.wait.name(),
        rt.cpu.map_or("unpinned".to_owned(), |c| c.to_string()),
        rt.policy(),
        if rt.mlocked { "on" } else { "off" },
    );

    // Loan the first estimate sample now: faults the publish path in before the first frame.
    let mut sender = EstimateSender::new(&ports, axes);
    let counting = alloc::counting_installed();
    let alloc_before = alloc::armed_allocations();
    let foreign_before = alloc::foreign_allocations();
    let cpu_before = thread_cpu_ns();
    let t0 = clock::monotonic_ns();
    let _ = full_tx.send(ToReporter::Started(Box::new(
        crate::rt::reporter::RunStart {
            t0,
            policy: rt.policy(),
            cpu: rt.cpu,
            counting,
            alloc_before,
            foreign_before,
            cpu_clock: crate::rt::reporter::RunStart::this_thread_cpu_clock(),
        },
    )));
    alloc::arm_current_thread(true);

    let mut active: Box<LatencySet> = match empty_rx.try_recv() {
        Ok(s) => s,
        Err(_) => Box::new(LatencySet::new(t0)),
    };
    active.reset(t0);
    let deadline_ns = opts.duration.map(|d| t0 + d.as_nanos() as u64);
    let stale_after_ns = period_ns.saturating_mul(u64::from(opts.stale_periods.max(1)));
    let mut next_report = t0 + 1_000_000_000;
    let mut last_input_ns = t0;
    let mut next_hold_ns = u64::MAX;
    let mut published = 0u64;
    let mut interval_dropped = false;
    let mut publish_error: Option<String> = None;

    // When the stale hold is next due (u64::MAX before the first frame).
    let hold_due = |next_hold_ns: u64, last_input_ns: u64, seen: bool| {
        if !seen {
            u64::MAX
        } else if next_hold_ns == u64::MAX {
            last_input_ns.saturating_add(stale_after_ns)
        } else {
            next_hold_ns
        }
    };
    let mut waiter = Waiter::new(opts.wait, period_ns, opts.margin_ns);
    let mut last_origin = None;

    loop {
        // ---- wait ----
        let until = next_report
            .min(deadline_ns.unwrap_or(u64::MAX))
            .min(hold_due(
                next_hold_ns,
                last_input_ns,
                processor.last_sequence().is_some(),
            ));
        let mut frame = waiter.wait(
            || take(&ports.samples),
            |timeout_ns| {
                // The WaitSet allocates a little per wake-up in iceoryx2 0.10: counted apart.
                let _ = alloc::foreign(|| {
                    waitset.wait_and_process_once_with_timeout(
                        |_| {
                            let _ = ports.samples_ready.try_wait(|_| {});
                            CallbackProgression::Continue
                        },
                        Duration::from_nanos(timeout_ns),
                    )
                });
            },
            until,
            stop,
        );
        if stop.load(Ordering::Relaxed) {
            break;
        }

        // ---- take, step, publish, record: every queued frame, oldest first ----
        // (the subscriber buffer holds 4; anything older was overwritten and
        // shows up as a sequence gap, predicted through and counted as lost)
        while let Some(sample) = frame.take() {
            let receive_ns = clock::monotonic_ns();
            let header = *sample.user_header();
            // A new publisher is a new source: its sequence starts afresh.
            let origin = sample.origin();
            if last_origin.is_some_and(|o| o != origin) {
                processor.source_changed();
            }
            last_origin = Some(origin);
            let outcome = processor.process(&header, sample.payload());
            match outcome {
                Outcome::Updated { flags } => {
                    last_input_ns = receive_ns;
                    next_hold_ns = u64::MAX;
                    waiter.observe(header.sample_time_ns);
                    match sender.publish(&processor, &header, receive_ns, flags, opts.budget_ns) {
                        Ok(publish_ns) => {
                            published += 1;
                            active.record(
                                publish_ns.saturating_sub(header.sample_time_ns),
                                publish_ns - receive_ns,
                                receive_ns.saturating_sub(header.sample_time_ns),
                                opts.budget_ns,
                            );
                        }
                        Err(e) => {
                            if publish_error.is_none() {
                                publish_error = Some(e);
                            }
                        }
                    }
                }
                Outcome::Duplicate | Outcome::Late => {}
                Outcome::Rejected(_) => {
                    if sender
                        .publish(
                            &processor,
                            &header,
                            receive_ns,
                            frame_flags::REJECTED,
                            u64::MAX,
                        )
                        .is_ok()
                    {
                        published += 1;
                    }
                }
            }
            // After the answer is out: release the input, loan the next output.
            alloc::foreign(|| drop(sample));
            sender.loan_ahead();
            frame = take(&ports.samples);
        }

        let now = clock::monotonic_ns();
        // ---- stale input: hold the estimates, flagged, once a period ----
        if now
            >= hold_due(
                next_hold_ns,
                last_input_ns,
                processor.last_sequence().is_some(),
            )
        {
            processor.mark_stale();
            let header = SampleHeader {
                sequence: processor.last_sequence().unwrap_or(0),
                sample_time_ns: now,
                ..SampleHeader::default()
            };
            if sender
                .publish(&processor, &header, now, frame_flags::STALE, u64::MAX)
                .is_ok()
            {
                published += 1;
            }
            next_hold_ns = now + period_ns;
            sender.loan_ahead();
        }

        // ---- report: swap the interval's histograms (no allocation, no blocking) ----
        if now >= next_report {
            store_counters(&shared, &processor, published);
            match empty_rx.try_recv() {
                Ok(mut fresh) => {
                    fresh.reset(now);
                    let full = core::mem::replace(&mut active, fresh);
                    if let Err(
                        std::sync::mpsc::TrySendError::Full(ToReporter::Interval(back, _))
                        | std::sync::mpsc::TrySendError::Disconnected(ToReporter::Interval(back, _)),
                    ) = full_tx.try_send(ToReporter::Interval(full, now))
                    {
                        // Reporter is behind: keep accumulating into the old set.
                        active.add(&back);
                        interval_dropped = true;
                    }
                }
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => interval_dropped = true,
            }
            next_report = now + 1_000_000_000;
        }
        // Frames are counted by sequence: processed or lost in a gap.
        let accounted = processor.counters().frames + processor.counters().lost;
        if opts.frames.is_some_and(|n| accounted >= n) || deadline_ns.is_some_and(|d| now >= d) {
            break;
        }
    }

    alloc::arm_current_thread(false);
    let t_end = clock::monotonic_ns();
    let cpu_ns = thread_cpu_ns() - cpu_before;
    let rt_allocations = alloc::armed_allocations() - alloc_before;
    let ipc_allocations = alloc::foreign_allocations() - foreign_before;
    store_counters(&shared, &processor, published);
    let _ = full_tx.send(ToReporter::Done(active, t_end));
    drop(full_tx);
    // The loaned-ahead sample goes back before its publisher.
    drop(sender);
    drop(_guard);
    drop(waitset);
    drop(ports);
    let (total, evidence) = reporter.join().map_err(|_| ServerError::ReporterPanicked)?;
    let c = processor.counters();
    let duration_s = (t_end - t0) as f64 / 1e9;
    let mut summary = RunSummary {
        counters: *c,
        published,
        misses: total.misses,
        budget_ns: opts.budget_ns,
        period_ns,
        axes,
        wait: opts.wait.name().to_owned(),
        policy: rt.policy(),
        cpu: rt.cpu,
        duration_s,
        cpu_percent: if duration_s > 0.0 {
            cpu_ns as f64 / 1e7 / duration_s
        } else {
            0.0
        },
        rt_allocations: if counting { rt_allocations } else { 0 },
        ipc_allocations: if counting { ipc_allocations } else { 0 },
        clamped: total.clamped,
        e2e_ns: Percentiles::of(&total.e2e),
        compute_ns: Percentiles::of(&total.compute),
        wakeup_ns: Percentiles::of(&total.wakeup),
        report_errors: 0,
        complete: true,
    };
    if interval_dropped {
        eprintln!(
            "warning: the reporter fell behind; some 1 s intervals were merged into the next"
        );
    }
    if let Some(e) = publish_error {
        eprintln!("warning: publishing failed at least once: {e}");
    }
    if !counting {
        eprintln!(
            "note: the counting allocator is not installed in this process; rt_allocations was not measured"
        );
    }
    if let Some(mut w) = evidence {
        w.finish(&total, &mut summary)
            .map_err(ServerError::Export)?;
    }
    Ok(summary)
}

/// The oldest queued sample frame, if any.
#[inline]
fn take(
    sub: &qos::SamplesSubscriber,
) -> Option<iceoryx2::sample::Sample<Ipc, [AxisSample], SampleHeader>> {
    // iceoryx2 allocates when publishers connect or leave: count that apart.
    alloc::foreign(|| sub.receive().ok().flatten())
}

type EstimateLoan = iceoryx2::sample_mut_uninit::SampleMutUninit<
    Ipc,
    [core::mem::MaybeUninit<AxisEstimate>],
    EstimateHeader,
>;

/// Publishes estimate frames from a sample loaned ahead of time, so that the
/// loan (iceoryx2 0.10 allocates and takes its pool lock) is off the path
/// between receiving a frame and publishing its answer.
struct EstimateSender<'a> {
    ports: &'a Ports,
    axes: usize,
    next: Option<EstimateLoan>,
    output_sequence: u64,
}

impl<'a> EstimateSender<'a> {
    fn new(ports: &'a Ports, axes: usize) -> Self {
        let mut s = Self {
            ports,
            axes,
            next: None,
            output_sequence: 0,
        };
        s.loan_ahead();
        s
    }

    /// Loan the next sample now (between frames).
    #[inline]
    fn loan_ahead(&mut self) {
        if self.next.is_none() {
            self.next = alloc::foreign(|| self.ports.estimates.loan_slice_uninit(self.axes)).ok();
        }
    }

    /// Write the processor's estimates, stamp, send, notify; returns the publish time.
    #[inline]
    fn publish(
        &mut self,
        processor: &FrameProcessor,
        input: &SampleHeader,
        receive_ns: u64,
        mut flags: u32,
        budget_ns: u64,
    ) -> Result<u64, String> {
        let estimates = processor.estimates();
        let sample = match self.next.take() {
            Some(s) => s,
            None => alloc::foreign(|| self.ports.estimates.loan_slice_uninit(estimates.len()))
                .map_err(|e| format!("loan: {e:?}"))?,
        };
        let mut sample = sample.write_from_slice(estimates);
        let publish_ns = clock::monotonic_ns();
        if publish_ns.saturating_sub(input.sample_time_ns) > budget_ns {
            flags |= frame_flags::LATE;
        }
        self.output_sequence += 1;
        *sample.user_header_mut() = EstimateHeader {
            sequence: input.sequence,
            sample_time_ns: input.sample_time_ns,
            receive_time_ns: receive_ns,
            publish_time_ns: publish_ns,
            output_sequence: self.output_sequence,
            compute_ns: (publish_ns - receive_ns).min(u64::from(u32::MAX)) as u32,
            flags,
            axis_count: estimates.len() as u32,
            abi_version: ABI_VERSION,
        };
        alloc::foreign(|| sample.send()).map_err(|e| format!("send: {e:?}"))?;
        let _ = alloc::foreign(|| self.ports.estimates_ready.notify());
        Ok(publish_ns)
    }
}
