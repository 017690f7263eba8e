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
use crate::counters::Counters;
use crate::ipc::abi::{ABI_VERSION, SampleHeader, frame_flags};
use crate::ipc::error::ClientError;
use crate::ipc::services::ServiceNames;
use crate::metrics::{LatencySet, Percentiles, RunSummary};
use crate::rt::control::{Change, ControlPlane};
use crate::rt::frame::{FrameProcessor, Outcome};
use crate::rt::hist_dir::HistDirLock;
use crate::rt::lock::{InstanceLock, LockError};
use crate::rt::ports::{EstimateSender, PublishError, SampleFrame, ServerPorts};
use crate::rt::preflight::{HistDirStep, PreflightError};
use crate::rt::reporter::{Shared, ToReporter, reporter_thread, store_counters};
use crate::rt::sched::RtSetup;
use crate::rt::wait::Waiter;
use crate::rt::{alloc, clock, sched, signals};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError};
use std::thread::JoinHandle;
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
    /// Follow another publisher after this long without a frame of the
    /// followed one even if its port still exists (`serve --switch-after-ms`).
    pub switch_after: Duration,
    /// Stop after this many input frames, counted by sequence (processed + lost).
    pub frames: Option<u64>,
    /// Stop after this long.
    pub duration: Option<Duration>,
    /// Export directory.
    pub hist_dir: Option<PathBuf>,
    /// fsync the files in `hist_dir` at most this often (`None`: never).
    pub fsync: Option<Duration>,
    /// The `--config` file the configuration came from (`reload` and SIGHUP re-read it).
    pub config_path: Option<PathBuf>,
    /// The OpenMetrics endpoint the reporter updates (bound before start-up).
    pub metrics: Option<Arc<crate::rt::metrics_http::MetricsExporter>>,
}

/// Why the server could not run. `Display` says what failed, without its
/// cause; [`source`](std::error::Error::source) is the cause
/// ([`crate::log::chain`] or anyhow's `{:#}` print both on one line).
#[derive(Debug)]
#[non_exhaustive]
pub enum ServerError {
    /// Another server holds this instance.
    AlreadyRunning(String),
    /// An iceoryx2 operation failed.
    Ipc(ClientError),
    /// Writing the histograms failed.
    Export(std::io::Error),
    /// Bad options (an invalid instance name).
    Options(String),
    /// A start-up check refused the run: the shared memory or the histogram directory.
    Preflight(PreflightError),
    /// An axis's filter bank could not be built.
    Setup(crate::rt::frame::SetupError),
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
                "another encoder-estimator server is already running on instance `{i}`"
            ),
            Self::Ipc(e) => write!(f, "{e}"),
            Self::Export(_) => write!(f, "cannot write the histograms"),
            Self::Options(m) => write!(f, "{m}"),
            Self::Preflight(e) => write!(f, "{e}"),
            Self::Setup(e) => write!(f, "{e}"),
            Self::Io { what, .. } => write!(f, "{what}"),
            Self::ReporterPanicked => write!(f, "the reporter thread panicked"),
        }
    }
}

impl std::error::Error for ServerError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Export(e) | Self::Io { source: e, .. } => Some(e),
            // Transparent: the inner error's own words, then its cause.
            Self::Ipc(e) => e.source(),
            Self::Preflight(e) => e.source(),
            Self::Setup(e) => e.source(),
            _ => None,
        }
    }
}

impl From<ClientError> for ServerError {
    fn from(e: ClientError) -> Self {
        Self::Ipc(e)
    }
}

impl From<LockError> for ServerError {
    fn from(e: LockError) -> Self {
        match e {
            LockError::AlreadyRunning(instance) => Self::AlreadyRunning(instance),
            LockError::Io { what, source } => Self::Io { what, source },
        }
    }
}

/// Length of one reporting interval (stats sample, interval-log entry).
const REPORT_INTERVAL_NS: u64 = 1_000_000_000;

/// The followed publisher's port is looked at at most once every this many
/// periods (and only while another publisher sends and it is silent) ...
const LIVENESS_CHECK_PERIODS: u64 = 10;
/// ... and at most once a millisecond.
const LIVENESS_CHECK_MIN_NS: u64 = 1_000_000;

/// How often the sweeper looks at the loop's request, and the least time
/// between two sweeps.
const SWEEP_POLL: Duration = Duration::from_millis(5);
const SWEEP_MIN_INTERVAL: Duration = Duration::from_millis(20);

/// The sweeper thread (not real-time): while the loop suspects the followed
/// source is dead (`suspect`: it is silent while another publisher sends),
/// remove the resources of dead iceoryx2 nodes, so that a SIGKILLed source's
/// publisher port disappears from `samples` and the loop can switch without
/// waiting for `--switch-after-ms`. Ends when `done` is set.
fn sweep_dead_nodes(done: &AtomicBool, suspect: &AtomicBool) {
    while !done.load(Ordering::Relaxed) {
        if suspect.swap(false, Ordering::Relaxed) {
            crate::ipc::client::cleanup_dead_nodes();
            std::thread::sleep(SWEEP_MIN_INTERVAL);
        } else {
            std::thread::sleep(SWEEP_POLL);
        }
    }
}

/// Starts the server's non-real-time helper thread `ee-<name>` (reporter,
/// control, sweeper), pinned to `cpu` when given (best effort: off the
/// real-time CPU).
fn spawn_helper<T: Send + 'static>(
    name: &str,
    cpu: Option<usize>,
    body: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, ServerError> {
    std::thread::Builder::new()
        .name(format!("ee-{name}"))
        .spawn(move || {
            if let Some(c) = cpu {
                let _ = sched::pin(c);
            }
            body()
        })
        .map_err(|source| ServerError::Io {
            what: format!("cannot start the {name} thread"),
            source,
        })
}

/// Run the server until the frame count, the duration or a signal ends it.
///
/// The loop body reads top to bottom: wait → take → check → step → publish →
/// record (in `LoopState::on_frame`); the stale hold and the interval swap
/// run between frames.
pub fn run(opts: &ServerOptions) -> Result<RunSummary, ServerError> {
    let (server, mut state) = Server::start(opts)?;
    let _attached = server.ports.attach(opts.wait)?;
    // Loan the first estimate sample now: faults the publish path in before the first frame.
    let mut sender = EstimateSender::new(&server.ports, server.axes);
    let stop = server.stop;
    state.arm(&server.rt);

    loop {
        let until = state.next_duty();
        let mut frame = state.waiter.wait(
            || server.ports.take(),
            |timeout_ns| server.ports.block(timeout_ns),
            until,
            stop,
        );
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // Every queued frame, oldest first (the subscriber buffer holds 4;
        // anything older was overwritten and shows up as a sequence gap).
        while let Some(sample) = frame.take() {
            state.on_frame(&sample, &mut sender, &server.ports);
            // After the answer is out: release the input, loan the next output.
            alloc::foreign(|| drop(sample));
            sender.loan_ahead();
            frame = server.ports.take();
        }
        let now = clock::monotonic_ns();
        state.take_control();
        state.hold_if_stale(now, &mut sender);
        state.swap_interval(now);
        if state.finished(now) {
            break;
        }
    }

    drop(sender);
    drop(_attached);
    server.finish(state)
}

/// What start-up built and the run keeps until its end: the instance lock,
/// the reporter thread, every port, the real-time set-up.
struct Server<'o> {
    opts: &'o ServerOptions,
    axes: usize,
    period_ns: u64,
    stop: &'static AtomicBool,
    reporter: JoinHandle<(LatencySet, Option<crate::metrics::EvidenceWriter>)>,
    control: JoinHandle<()>,
    control_done: Arc<AtomicBool>,
    sweeper: JoinHandle<()>,
    // Dropped before the lock (field order): nothing of the instance outlives it.
    ports: ServerPorts,
    rt: RtSetup,
    _lock: InstanceLock,
    // Held until the run's last file is written (`finish` writes them before it drops).
    _hist_dir: Option<crate::rt::hist_dir::HistDirLock>,
}

impl<'o> Server<'o> {
    /// Start-up, off the real-time path: lock the instance, design every
    /// filter bank, start the reporter (before pinning: threads inherit
    /// affinity and policy), open every port, go real-time, print one line.
    fn start(opts: &'o ServerOptions) -> Result<(Self, LoopState), ServerError> {
        let (names, lock, hist_dir) = claim_instance(opts)?;
        crate::ipc::client::quiet_iceoryx2_logs();
        let stop = signals::install_termination_handler();
        crate::ipc::client::cleanup_dead_nodes();

        let axes = opts.config.axes.len();
        let period_ns = (opts.config.period_s * 1e9).round() as u64;
        let processor = FrameProcessor::new(&opts.config.axes).map_err(ServerError::Setup)?;

        let helper_cpu = sched::other_cpu(opts.cpu);
        let reporter = start_reporter(opts, axes, period_ns, helper_cpu)?;
        // The control plane, like the reporter, before the loop goes real-time.
        let learnt = Arc::clone(&reporter.ends.shared);
        let control = start_control(opts, &names, learnt, helper_cpu)?;
        // The sweeper: cleans dead nodes when the loop suspects the followed source died.
        let suspect = Arc::new(AtomicBool::new(false));
        let sweeper = {
            let suspect = Arc::clone(&suspect);
            let done = Arc::clone(&control.done);
            spawn_helper("sweeper", helper_cpu, move || {
                sweep_dead_nodes(&done, &suspect)
            })?
        };

        let rt = go_realtime(opts);
        let state = LoopState::new(
            opts,
            processor,
            period_ns,
            reporter.ends,
            control.ends,
            suspect,
        );
        // The ports last, once the thread is real-time and the loop's memory
        // is allocated and locked: a source that starts when the services
        // appear finds a server that reads from its first frame on (opened
        // earlier, the first frames could overflow the subscriber's buffer
        // during the set-up and never be seen, nor counted as lost).
        let ports = ServerPorts::open(&names, "server", axes)?;
        announce(opts, state.processor.banks(), period_ns, &rt);

        let server = Self {
            opts,
            axes,
            period_ns,
            stop,
            reporter: reporter.thread,
            control: control.thread,
            control_done: control.done,
            sweeper,
            ports,
            rt,
            _lock: lock,
            _hist_dir: hist_dir,
        };
        Ok((server, state))
    }

    /// Teardown: hand the last interval to the reporter, close the ports, join
    /// the reporter, assemble the summary and write the histograms.
    fn finish(self, state: LoopState) -> Result<RunSummary, ServerError> {
        alloc::arm_current_thread(false);
        let t_end = clock::monotonic_ns();
        let start = state.start;
        let cpu_ns = clock::thread_cpu_ns() - start.cpu_ns;
        let rt_allocations = alloc::armed_allocations() - start.allocations;
        let ipc_allocations = alloc::foreign_allocations() - start.foreign_allocations;
        let ipc_pool_allocations = alloc::pool_allocations() - start.pool_allocations;
        let counting = alloc::counting_installed();
        store_counters(&state.shared, &state.processor, &state.own);
        let _ = state
            .to_reporter
            .send(ToReporter::Done(state.active, t_end));
        drop(state.to_reporter);
        drop(self.ports);
        self.control_done.store(true, Ordering::Relaxed);
        drop(state.control_rx);
        drop(state.unreturned);
        let _ = self.control.join();
        let _ = self.sweeper.join();
        let reporter = self.reporter.join();
        let (total, evidence) = reporter.map_err(|_| ServerError::ReporterPanicked)?;
        let duration_s = t_end.saturating_sub(start.t0_ns) as f64 / 1e9;
        let mut summary = RunSummary {
            counters: state.processor.counters().plus(&state.own),
            first_sequence: state.processor.first_sequence(),
            budget_ns: self.opts.budget_ns,
            period_ns: self.period_ns,
            axes: self.axes,
            wait: self.opts.wait.name().to_owned(),
            policy: self.rt.policy(),
            cpu: self.rt.cpu,
            duration_s,
            cpu_percent: if duration_s > 0.0 {
                cpu_ns as f64 / 1e7 / duration_s
            } else {
                0.0
            },
            rt_allocations: if counting { rt_allocations } else { 0 },
            ipc_allocations: if counting { ipc_allocations } else { 0 },
            ipc_pool_allocations: if counting { ipc_pool_allocations } else { 0 },
            clamped: total.clamped,
            late_arrivals: total.late_arrivals,
            e2e_ns: Percentiles::of(&total.e2e),
            compute_ns: Percentiles::of(&total.compute),
            wakeup_ns: Percentiles::of(&total.wakeup),
            check_ns: Percentiles::of(&total.check),
            filter_ns: Percentiles::of(&total.filter),
            publish_ns: Percentiles::of(&total.publish),
            complete: true,
        };
        if state.interval_dropped {
            crate::log::emitf!(
                "warning: the reporter fell behind; some 1 s intervals were merged into the next"
            );
        }
        if let Some(e) = state.publish_error {
            crate::log::emitf!("warning: publishing failed at least once: {e}");
        }
        if !counting {
            crate::log::emitf!(
                "note: the counting allocator is not installed in this process; rt_allocations was not measured"
            );
        }
        if let Some(mut w) = evidence {
            w.finish(&total, &mut summary)
                .map_err(ServerError::Export)?;
        }
        Ok(summary)
    }
}

/// The instance first: a second server of this instance (with its
/// --hist-dir too, as the unit's command line run again by hand) is told it
/// is already running, not that the directory is in use. Then the outputs
/// and shared memory are checked before any service exists, and the
/// histogram directory is locked for this run (a killed run's evidence kept).
fn claim_instance(
    opts: &ServerOptions,
) -> Result<(ServiceNames, InstanceLock, Option<HistDirLock>), ServerError> {
    let names =
        ServiceNames::new(&opts.instance).map_err(|e| ServerError::Options(e.to_string()))?;
    let lock = InstanceLock::acquire(&opts.instance)?;
    let hist_dir = crate::rt::preflight::check(opts.config.axes.len(), opts.hist_dir.as_deref())
        .map_err(ServerError::Preflight)?;
    if let Some(h) = &hist_dir {
        keep_previous_run(h)?;
    }
    Ok((names, lock, hist_dir))
}

/// Once this run is sure to be the instance's: move the previous run's
/// files in the histogram directory aside, and say where.
fn keep_previous_run(h: &HistDirLock) -> Result<(), ServerError> {
    let kept = h.keep_previous_run().map_err(|source| {
        ServerError::Preflight(PreflightError::HistDir {
            dir: h.dir().to_owned(),
            step: HistDirStep::KeepPrevious,
            source,
        })
    })?;
    let Some(kept) = kept else {
        return Ok(());
    };
    let removed = match kept.removed.as_slice() {
        [] => String::new(),
        r => format!(
            "; removed the oldest ({})",
            r.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    crate::log::emitf!(
        "note: the previous run's files in {} were moved to {} (the {} most recent previous runs are kept{removed})",
        h.dir().display(),
        kept.path.display(),
        crate::rt::hist_dir::PREVIOUS_RUNS_KEPT,
    );
    if let Some(e) = &kept.prune_error {
        crate::log::emitf!("warning: {e}");
    }
    Ok(())
}

/// The reporter thread and the loop's ends of its channels.
struct ReporterLink {
    thread: JoinHandle<(LatencySet, Option<crate::metrics::EvidenceWriter>)>,
    ends: ReporterEnds,
}

/// What the loop hands the reporter through: its totals, the full sets, the empty ones.
struct ReporterEnds {
    shared: Arc<Shared>,
    to_reporter: SyncSender<ToReporter>,
    /// Emptied sets coming back (three to start with).
    empties: Receiver<Box<LatencySet>>,
    /// CLOCK_MONOTONIC ns when the sets were made.
    start_ns: u64,
}

/// Start the reporter thread on `cpu`, with the sets it swaps with the loop.
fn start_reporter(
    opts: &ServerOptions,
    axes: usize,
    period_ns: u64,
    cpu: Option<usize>,
) -> Result<ReporterLink, ServerError> {
    let shared = Arc::new(Shared::new(axes));
    let (to_reporter, full_rx) = std::sync::mpsc::sync_channel::<ToReporter>(4);
    let (empty_tx, empties) = std::sync::mpsc::sync_channel::<Box<LatencySet>>(4);
    let start_ns = clock::monotonic_ns();
    for _ in 0..3 {
        let _ = empty_tx.try_send(Box::new(LatencySet::new(start_ns)));
    }
    if let Some(m) = &opts.metrics {
        // This thread becomes the real-time one: its CPU share is a gauge.
        m.watch_thread(crate::rt::metrics_http::current_tid());
    }
    let metrics = opts.metrics.clone();
    let thread = {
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
        spawn_helper("reporter", cpu, move || {
            reporter_thread(
                full_rx, empty_tx, shared, &instance, axes, period_ns, budget_ns, start_ns,
                evidence, metrics,
            )
        })?
    };
    Ok(ReporterLink {
        thread,
        ends: ReporterEnds {
            shared,
            to_reporter,
            empties,
            start_ns,
        },
    })
}

/// The loop's ends of the control plane's channels: changes in, and the
/// way back for what they replaced.
struct ControlEnds {
    rx: Receiver<Box<Change>>,
    back: SyncSender<Box<Change>>,
}

/// The control thread, its end flag (the sweeper's too) and the loop's ends.
struct ControlLink {
    thread: JoinHandle<()>,
    done: Arc<AtomicBool>,
    ends: ControlEnds,
}

/// Start the control plane's thread on `cpu` (SIGHUP reloads from here on).
fn start_control(
    opts: &ServerOptions,
    names: &ServiceNames,
    learnt: Arc<Shared>,
    cpu: Option<usize>,
) -> Result<ControlLink, ServerError> {
    let (to_loop, rx) = std::sync::mpsc::sync_channel::<Box<Change>>(1);
    let (back, from_loop) = std::sync::mpsc::sync_channel::<Box<Change>>(4);
    let done = Arc::new(AtomicBool::new(false));
    let hup = signals::install_reload_handler();
    let plane = ControlPlane::new(
        names.clone(),
        &opts.config,
        opts.config_path.clone(),
        to_loop,
        from_loop,
        learnt,
    );
    let thread = {
        let done = Arc::clone(&done);
        spawn_helper("control", cpu, move || plane.run(&done, hup))?
    };
    Ok(ControlLink {
        thread,
        done,
        ends: ControlEnds { rx, back },
    })
}

/// Make this thread the real-time one (pinned, SCHED_FIFO, memory locked)
/// and say what could not be had.
fn go_realtime(opts: &ServerOptions) -> RtSetup {
    let rt = sched::make_realtime(opts.cpu, opts.priority);
    // iceoryx2's small blocks come from this pool on the RT thread: fault
    // it in now (mlockall has, when permitted), not at the first frames.
    alloc::prefault_pool();
    for w in &rt.warnings {
        crate::log::emitf!("{w}");
    }
    if opts.wait == WaitStrategy::Spin && rt.fifo_priority.is_some() {
        if let Some((runtime, period)) = sched::rt_throttling() {
            crate::log::emitf!(
                "warning: spin at SCHED_FIFO is throttled by the kernel ({runtime}/{period} µs RT runtime): expect a ~{} ms stall each second, which the hybrid wait or priority 0 (no SCHED_FIFO) avoids",
                (period - runtime) / 1000
            );
        }
    }
    rt
}

/// The start-up line: what runs, on what, how.
fn announce(opts: &ServerOptions, banks: usize, period_ns: u64, rt: &RtSetup) {
    crate::log::emitf!(
        "encoder-estimator serve: instance `{}`, {} axes in {} bank(s), period {:.1} µs, budget {:.1} µs, wait {}, cpu {}, {}, mlockall {}, kernel {}, ABI v{ABI_VERSION}",
        opts.instance,
        opts.config.axes.len(),
        banks,
        period_ns as f64 / 1e3,
        opts.budget_ns as f64 / 1e3,
        opts.wait.name(),
        rt.cpu.map_or("unpinned".to_owned(), |c| c.to_string()),
        rt.policy(),
        if rt.mlocked { "on" } else { "off" },
        crate::filter::kernel_name(),
    );
}

/// Where the run's CPU and allocation counters stood when the loop started.
#[derive(Debug, Clone, Copy, Default)]
struct Baseline {
    t0_ns: u64,
    cpu_ns: u64,
    allocations: u64,
    foreign_allocations: u64,
    pool_allocations: u64,
}

/// Everything the loop changes, and the steps it is made of.
struct LoopState {
    processor: FrameProcessor,
    waiter: Waiter,
    shared: Arc<Shared>,
    to_reporter: SyncSender<ToReporter>,
    empties: Receiver<Box<LatencySet>>,
    /// This interval's histograms.
    active: Box<LatencySet>,
    budget_ns: u64,
    period_ns: u64,
    stale_after_ns: u64,
    frames_limit: Option<u64>,
    duration: Option<Duration>,
    deadline_ns: Option<u64>,
    next_report_ns: u64,
    /// When the last frame was stepped (the stale clock).
    last_input_ns: u64,
    /// When the next stale hold is due once holding (u64::MAX: not holding).
    next_hold_ns: u64,
    /// The publisher followed (one source at a time).
    followed: Option<iceoryx2::identifiers::UniquePublisherId>,
    /// When it last sent a frame.
    followed_ns: u64,
    /// Follow another publisher after this long without a frame of the
    /// followed one, even if its port still exists.
    switch_after_ns: u64,
    /// Look at the followed publisher's port at most this often.
    liveness_every_ns: u64,
    /// When it was last looked at.
    liveness_checked_ns: u64,
    /// Set when the followed publisher is silent while another one sends:
    /// asks the sweeper thread to clean dead nodes (a SIGKILLed source's port).
    suspect: Arc<AtomicBool>,
    /// Changes from the control thread, and the way back for what they replaced.
    control_rx: Receiver<Box<Change>>,
    control_back: SyncSender<Box<Change>>,
    /// A change the control thread has not taken back yet (never freed here).
    unreturned: Option<Box<Change>>,
    /// The loop's own counts (`published`, `misses`); the frame
    /// processor keeps the others.
    own: Counters,
    interval_dropped: bool,
    publish_error: Option<PublishError>,
    start: Baseline,
}

impl LoopState {
    /// The loop's state before its first wait (armed by [`arm`](Self::arm)).
    fn new(
        opts: &ServerOptions,
        processor: FrameProcessor,
        period_ns: u64,
        reporter: ReporterEnds,
        control: ControlEnds,
        suspect: Arc<AtomicBool>,
    ) -> Self {
        Self {
            processor,
            waiter: Waiter::new(opts.wait, period_ns, opts.margin_ns),
            shared: reporter.shared,
            to_reporter: reporter.to_reporter,
            empties: reporter.empties,
            active: Box::new(LatencySet::new(reporter.start_ns)),
            budget_ns: opts.budget_ns,
            period_ns,
            stale_after_ns: period_ns.saturating_mul(u64::from(opts.stale_periods.max(1))),
            frames_limit: opts.frames,
            duration: opts.duration,
            deadline_ns: None,
            next_report_ns: u64::MAX,
            last_input_ns: 0,
            next_hold_ns: u64::MAX,
            followed: None,
            followed_ns: 0,
            switch_after_ns: u64::try_from(opts.switch_after.as_nanos()).unwrap_or(u64::MAX),
            liveness_every_ns: period_ns
                .saturating_mul(LIVENESS_CHECK_PERIODS)
                .max(LIVENESS_CHECK_MIN_NS),
            liveness_checked_ns: 0,
            suspect,
            control_rx: control.rx,
            control_back: control.back,
            unreturned: None,
            own: Counters::default(),
            interval_dropped: false,
            publish_error: None,
            start: Baseline::default(),
        }
    }

    /// Start the clocks and arm the allocation counter: from here on, this
    /// crate's code on this thread must not allocate.
    fn arm(&mut self, rt: &RtSetup) {
        self.start = Baseline {
            allocations: alloc::armed_allocations(),
            foreign_allocations: alloc::foreign_allocations(),
            pool_allocations: alloc::pool_allocations(),
            cpu_ns: clock::thread_cpu_ns(),
            t0_ns: clock::monotonic_ns(),
        };
        let t0 = self.start.t0_ns;
        // The reporter writes `summary.json` as the run goes: it needs the run's start.
        let _ = self.to_reporter.send(ToReporter::Started(Box::new(
            crate::rt::reporter::RunStart {
                t0,
                policy: rt.policy(),
                cpu: rt.cpu,
                counting: alloc::counting_installed(),
                alloc_before: self.start.allocations,
                foreign_before: self.start.foreign_allocations,
                pool_before: self.start.pool_allocations,
                cpu_clock: crate::rt::reporter::RunStart::this_thread_cpu_clock(),
            },
        )));
        if let Ok(fresh) = self.empties.try_recv() {
            self.active = fresh;
        }
        self.active.reset(t0);
        self.deadline_ns = self.duration.map(|d| t0 + d.as_nanos() as u64);
        self.next_report_ns = t0 + REPORT_INTERVAL_NS;
        self.last_input_ns = t0;
        alloc::arm_current_thread(true);
    }

    /// When the stale hold is next due (never before the first frame).
    fn hold_due_ns(&self) -> u64 {
        if self.processor.last_sequence().is_none() {
            u64::MAX
        } else if self.next_hold_ns == u64::MAX {
            self.last_input_ns.saturating_add(self.stale_after_ns)
        } else {
            self.next_hold_ns
        }
    }

    /// The wait's limit: the next report, the end of the run or a stale hold.
    fn next_duty(&self) -> u64 {
        self.next_report_ns
            .min(self.deadline_ns.unwrap_or(u64::MAX))
            .min(self.hold_due_ns())
    }

    /// One received frame: check → step → publish (estimates written straight
    /// into the loaned sample) → record.
    #[inline]
    fn on_frame(
        &mut self,
        sample: &SampleFrame,
        sender: &mut EstimateSender<'_>,
        ports: &ServerPorts,
    ) {
        let receive_ns = clock::monotonic_ns();
        let header = *sample.user_header();
        // One source at a time: another publisher is followed only once the
        // followed one is gone (its port no longer exists) or has been silent
        // for `--switch-after-ms`.
        let origin = sample.origin();
        let followed = self.followed;
        match followed {
            Some(o) if o == origin => {}
            Some(o) if !self.followed_gone(o, receive_ns, ports) => {
                self.processor.count_foreign();
                self.publish_held(sender, &header, receive_ns, frame_flags::REJECTED);
                return;
            }
            Some(_) => {
                // A new source: its sequence starts afresh (one REINIT).
                self.processor.source_changed();
                self.followed = Some(origin);
            }
            None => self.followed = Some(origin),
        }
        self.followed_ns = receive_ns;
        let checked = self.processor.check(&header, sample.payload());
        let checked_ns = clock::monotonic_ns();
        let processor = &mut self.processor;
        match checked {
            Ok(checked) => {
                let timing = checked.timing();
                let Outcome::Updated { flags } = processor.step(checked) else {
                    unreachable!("step always updates")
                };
                let stepped_ns = clock::monotonic_ns();
                self.last_input_ns = receive_ns;
                self.next_hold_ns = u64::MAX;
                self.waiter.observe(header.sample_time_ns);
                match sender.publish(&header, receive_ns, flags, self.budget_ns, |out| {
                    processor.write_estimates(out)
                }) {
                    Ok(publish_ns) => {
                        self.own.published += 1;
                        let missed = self.active.record(
                            publish_ns.saturating_sub(header.sample_time_ns),
                            publish_ns - receive_ns,
                            receive_ns.saturating_sub(header.sample_time_ns),
                            self.budget_ns,
                        );
                        self.own.misses += u64::from(missed);
                        self.active.record_breakdown(
                            checked_ns - receive_ns,
                            stepped_ns - checked_ns,
                            publish_ns.saturating_sub(stepped_ns),
                        );
                        // For the TIME_MISMATCH warning (worded by the reporter).
                        if let Some(t) = timing {
                            self.active.record_sample_timing(t.step_ns, t.lateness_ns);
                        }
                    }
                    Err(e) => {
                        self.publish_error.get_or_insert(e);
                    }
                }
            }
            Err(Outcome::Rejected(_)) => {
                self.publish_held(sender, &header, receive_ns, frame_flags::REJECTED);
            }
            Err(_) => {} // duplicate or late: nothing to answer
        }
    }

    /// A frame of another publisher arrived at `now`: is the followed one
    /// (`followed`) gone? Yes after `--switch-after-ms` without a frame of it;
    /// before that only if its port no longer exists, looked at most once
    /// every `liveness_every_ns` and only once it has missed a period (a
    /// publisher that sent within the last period is alive). Allocation-free
    /// but for iceoryx2's own listing (counted apart).
    fn followed_gone(
        &mut self,
        followed: iceoryx2::identifiers::UniquePublisherId,
        now: u64,
        ports: &ServerPorts,
    ) -> bool {
        let silent = now.saturating_sub(self.followed_ns);
        if silent >= self.switch_after_ns {
            return true;
        }
        if silent <= self.period_ns {
            return false;
        }
        if silent >= self.liveness_every_ns {
            // Silent for a while: if its process was SIGKILLed, only cleaning its
            // dead node removes the port (off this thread).
            self.suspect.store(true, Ordering::Relaxed);
        }
        if now.saturating_sub(self.liveness_checked_ns) < self.liveness_every_ns {
            return false;
        }
        self.liveness_checked_ns = now;
        !ports.publisher_connected(followed)
    }

    /// Between frames: take a change from the control thread, apply it, and
    /// give the box back (with what it replaced) to be dropped there.
    fn take_control(&mut self) {
        if let Some(back) = self.unreturned.take() {
            if let Err(TrySendError::Full(back) | TrySendError::Disconnected(back)) =
                self.control_back.try_send(back)
            {
                self.unreturned = Some(back);
                return;
            }
        }
        let Ok(mut change) = self.control_rx.try_recv() else {
            return;
        };
        match &mut *change {
            Change::Retune(r) => self.processor.apply_retune(r),
            Change::Reset(axes) => {
                for &a in axes.iter() {
                    self.processor.request_reset(a);
                }
            }
        }
        if let Err(TrySendError::Full(back) | TrySendError::Disconnected(back)) =
            self.control_back.try_send(change)
        {
            self.unreturned = Some(back);
        }
    }

    /// Publish the held estimates (no measurement update) flagged `flag`
    /// (REJECTED or STALE; never LATE: no budget applies to a hold).
    fn publish_held(
        &mut self,
        sender: &mut EstimateSender<'_>,
        header: &SampleHeader,
        at_ns: u64,
        flag: u32,
    ) {
        let processor = &mut self.processor;
        let sent = sender.publish(header, at_ns, flag, u64::MAX, |out| {
            processor.write_estimates(out)
        });
        self.own.published += u64::from(sent.is_ok());
    }

    /// No input for `--stale-periods`: publish the held estimates, flagged
    /// STALE, once a period.
    fn hold_if_stale(&mut self, now: u64, sender: &mut EstimateSender<'_>) {
        if now < self.hold_due_ns() {
            return;
        }
        self.processor.mark_stale();
        let header = SampleHeader {
            sequence: self.processor.last_sequence().unwrap_or(0),
            sample_time_ns: now,
            ..SampleHeader::default()
        };
        self.publish_held(sender, &header, now, frame_flags::STALE);
        self.next_hold_ns = now + self.period_ns;
        sender.loan_ahead();
    }

    /// Once a second: hand this interval's histograms to the reporter and
    /// continue with an empty set (no allocation, no blocking).
    fn swap_interval(&mut self, now: u64) {
        if now < self.next_report_ns {
            return;
        }
        store_counters(&self.shared, &self.processor, &self.own);
        match self.empties.try_recv() {
            Ok(mut fresh) => {
                // The reporter emptied it before giving it back.
                fresh.restart(now);
                let full = core::mem::replace(&mut self.active, fresh);
                if let Err(
                    TrySendError::Full(ToReporter::Interval(back, _))
                    | TrySendError::Disconnected(ToReporter::Interval(back, _)),
                ) = self.to_reporter.try_send(ToReporter::Interval(full, now))
                {
                    // Reporter is behind: keep accumulating into the old set.
                    self.active.add(&back);
                    self.interval_dropped = true;
                }
            }
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => self.interval_dropped = true,
        }
        self.next_report_ns = now + REPORT_INTERVAL_NS;
    }

    /// The run is over: enough frames (counted by sequence: processed or lost
    /// in a gap) or the duration has passed.
    fn finished(&self, now: u64) -> bool {
        let c = self.processor.counters();
        self.frames_limit.is_some_and(|n| c.frames + c.lost >= n)
            || self.deadline_ns.is_some_and(|d| now >= d)
    }
}
