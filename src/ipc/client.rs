//! Client library for encoder sources and estimate consumers: a
//! [`SampleSource`] publishes count frames, an [`EstimateStream`] receives the
//! server's estimates, a [`StatsStream`] its once-a-second [`LoopStats`].
//!
//! A [`SampleSource`] opens its services with `open_or_create` and the QoS of
//! [`qos`]; the subscribers ([`EstimateStream`], [`StatsStream`])
//! open an existing service asking only for what a subscriber needs, and create
//! it with the full QoS when they come first
//! ([`qos::estimates_service_for_subscriber`]), so they also work on a host
//! where the iceoryx2 zenoh tunnel created the services (docs/remote.md).
//! Clients and server can start in any order, and a
//! client outlives a server restart on the same instance without being
//! recreated: its ports keep the services alive, and the new server opens them
//! again (tested in `tests/clients.rs`).
//!
//! Ports of `ipc::Service` are not `Send`: create each client on the thread
//! that uses it.
//!
//! ```no_run
//! use encoder_estimator::ipc::abi::AxisSample;
//! use encoder_estimator::ipc::client::{EstimateStream, SampleSource};
//! use std::time::Duration;
//!
//! # fn main() -> Result<(), encoder_estimator::ipc::client::ClientError> {
//! let mut source = SampleSource::new("default", 8)?;
//! let mut estimates = EstimateStream::new("default")?;
//! let now_ns = 0; // CLOCK_MONOTONIC when the counts were latched
//! source.publish(now_ns, |axis| AxisSample::new(axis as i32, 0.0))?;
//! if let Some(frame) = estimates.next_timeout(Duration::from_millis(10))? {
//!     println!("axis 0: {} rad/s", frame.estimates()[0].velocity);
//! }
//! # Ok(())
//! # }
//! ```

use core::fmt;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use super::abi::{ABI_VERSION, AxisEstimate, AxisSample, EstimateHeader, LoopStats, sample_flags};
use super::error::iceoryx;
use super::qos::{
    self, EstimatesService, EstimatesSubscriber, EventService, SamplesPublisher, SamplesService,
};
use super::services::ServiceNames;

pub use super::error::{ClientError, IceoryxError, quiet_iceoryx2_logs};
/// CLOCK_MONOTONIC now, ns: the clock of every `*_time_ns` field of the wire ABI.
pub use crate::clock::monotonic_ns as monotonic_now_ns;

/// Removes the stale resources (ports, shared memory, node files) of every dead
/// iceoryx2 node of this user, e.g. of a SIGKILLed server or source. Returns how
/// many dead nodes were cleaned. The server calls it at start; it is harmless to
/// call at any time.
pub fn cleanup_dead_nodes() -> usize {
    quiet_iceoryx2_logs();
    let mut cleaned = 0;
    // A listing failure (no node directory yet) means there is nothing to clean.
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Publishes frames of raw counts (and ă) to a server instance: the encoder side.
///
/// [`publish`](Self::publish) never blocks: with safe overflow, a slow server
/// loses the oldest frames, never the newest.
///
/// ```no_run
/// use encoder_estimator::ipc::abi::AxisSample;
/// # fn main() -> Result<(), encoder_estimator::ipc::client::ClientError> {
/// let mut sut = encoder_estimator::ipc::client::SampleSource::new("default", 2)?;
/// let counts = [100, -7];
/// let sequence = sut.publish(1_000, |i| AxisSample::new(counts[i], 0.0))?;
/// assert_eq!(sequence, 0);
/// # Ok(())
/// # }
/// ```
#[derive(Debug)]
pub struct SampleSource {
    /// The publisher on `samples`, the notifier on `samples-ready`.
    ports: Ports<SamplesPublisher, Notifier<ipc::Service>, SamplesService>,
    axes: usize,
    next_sequence: u64,
    pending_flags: u32,
}

/// A client's ports on one instance: the `data` port on `service`, the
/// `event` port on its `-ready` service, the node they belong to.
#[derive(Debug)]
struct Ports<D, E, S> {
    data: D,
    event: E,
    service: S,
    names: ServiceNames,
    // Dropped last: the ports above belong to it.
    _node: Node<ipc::Service>,
}

impl<D, E, S> Ports<D, E, S> {
    /// Opens `service` and `ready` of `instance` on a node of `role`, then
    /// creates the `data` port on the first and the `event` port on the second.
    fn open(
        instance: &str,
        role: &str,
        service: impl FnOnce(&Node<ipc::Service>, &ServiceNames) -> Result<S, ClientError>,
        ready: impl FnOnce(&Node<ipc::Service>, &ServiceNames) -> Result<EventService, ClientError>,
        data: impl FnOnce(&S) -> Result<D, ClientError>,
        event: impl FnOnce(&EventService) -> Result<E, ClientError>,
    ) -> Result<Self, ClientError> {
        let names = ServiceNames::new(instance)?;
        let node = qos::create_node(role)?;
        let service = service(&node, &names)?;
        let ready = ready(&node, &names)?;
        Ok(Self {
            data: data(&service)?,
            event: event(&ready)?,
            service,
            names,
            _node: node,
        })
    }
}

impl SampleSource {
    /// Opens (or creates) the `samples` and `samples-ready` services of
    /// `instance` and creates a publisher for frames of `axes` axes.
    pub fn new(instance: &str, axes: usize) -> Result<Self, ClientError> {
        let ports = Ports::open(
            instance,
            "source",
            qos::samples_service,
            qos::samples_ready_service,
            |service| qos::samples_publisher(service, axes),
            qos::notifier,
        )?;
        Ok(Self {
            ports,
            axes,
            next_sequence: 0,
            pending_flags: 0,
        })
    }

    /// Axes per frame.
    pub fn axes(&self) -> usize {
        self.axes
    }

    /// The sequence number the next frame will carry (starts at 0).
    pub fn next_sequence(&self) -> u64 {
        self.next_sequence
    }

    /// Sets the sequence number of the next frame (e.g. to continue after a restart).
    pub fn set_next_sequence(&mut self, sequence: u64) {
        self.next_sequence = sequence;
    }

    /// Sets [`sample_flags::RESET`] on the next frame: the server re-initialises every axis from it.
    pub fn reset(&mut self) {
        self.pending_flags |= sample_flags::RESET;
    }

    /// Whether a subscriber (normally the server) is connected to `samples`.
    pub fn server_connected(&self) -> bool {
        self.ports.service.dynamic_config().number_of_subscribers() > 0
    }

    /// Publishes one frame: `fill(axis)` gives each axis's sample. Stamps
    /// sequence, time, axis count, flags and ABI version, sends, notifies
    /// `samples-ready`. Returns the frame's sequence number.
    pub fn publish(
        &mut self,
        sample_time_ns: u64,
        fill: impl FnMut(usize) -> AxisSample,
    ) -> Result<u64, ClientError> {
        let service = &self.ports.names.samples;
        let mut sample = self
            .ports
            .data
            .loan_slice_uninit(self.axes)
            .map_err(|e| iceoryx("loan", service, e))?;
        let sequence = self.next_sequence;
        *sample.user_header_mut() = super::abi::SampleHeader {
            sequence,
            sample_time_ns,
            axis_count: self.axes as u32,
            flags: self.pending_flags,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        let sample = sample.write_from_fn(fill);
        sample.send().map_err(|e| iceoryx("send", service, e))?;
        self.pending_flags = 0;
        self.next_sequence = sequence.wrapping_add(1);
        let ready = &self.ports.names.samples_ready;
        self.ports
            .event
            .notify()
            .map_err(|e| iceoryx("notify", ready, e))?;
        Ok(sequence)
    }

    /// Publishes one frame from a slice of exactly [`axes`](Self::axes) samples.
    pub fn publish_slice(
        &mut self,
        sample_time_ns: u64,
        samples: &[AxisSample],
    ) -> Result<u64, ClientError> {
        if samples.len() != self.axes {
            return Err(ClientError::WrongSliceLength {
                expected: self.axes,
                actual: samples.len(),
            });
        }
        self.publish(sample_time_ns, |i| samples[i])
    }
}

/// One received estimate frame, borrowed from shared memory (zero-copy).
///
/// Holding a frame holds one of the subscriber's two borrow slots: keep at
/// most one frame alive while calling `try_next` again.
#[derive(Debug)]
pub struct EstimateFrame {
    sample: Sample<ipc::Service, [AxisEstimate], EstimateHeader>,
}

impl EstimateFrame {
    /// The frame's header.
    pub fn header(&self) -> &EstimateHeader {
        self.sample.user_header()
    }

    /// The estimates, one per axis (`header().axis_count` of them).
    pub fn estimates(&self) -> &[AxisEstimate] {
        let payload = self.sample.payload();
        // `try_next` checked axis_count <= payload.len().
        &payload[..self.header().axis_count as usize]
    }

    /// Copies the estimates into `out` (cleared first; reuses its allocation).
    pub fn copy_into(&self, out: &mut Vec<AxisEstimate>) {
        out.clear();
        out.extend_from_slice(self.estimates());
    }
}

/// A frame of `service` whose `abi_version` is not this client's [`ABI_VERSION`] is refused.
#[inline]
fn check_abi(service: &str, abi_version: u32) -> Result<(), ClientError> {
    if abi_version != ABI_VERSION {
        return Err(ClientError::AbiVersionMismatch {
            service: service.to_owned(),
            server: abi_version,
            client: ABI_VERSION,
        });
    }
    Ok(())
}

/// Drains `subscriber` and keeps only the newest sample, never borrowing more than one at a time.
fn newest<P, H>(
    subscriber: &iceoryx2::port::subscriber::Subscriber<ipc::Service, P, H>,
    receive: impl Fn(
        &iceoryx2::port::subscriber::Subscriber<ipc::Service, P, H>,
    ) -> Result<Option<Sample<ipc::Service, P, H>>, iceoryx2::port::ReceiveError>,
    service: &str,
) -> Result<Option<Sample<ipc::Service, P, H>>, ClientError>
where
    P: fmt::Debug + IceoryxSend + ?Sized,
    H: fmt::Debug + ZeroCopySend,
{
    let mut newest = receive(subscriber).map_err(|e| iceoryx("receive", service, e))?;
    while newest.is_some()
        && subscriber
            .has_samples()
            .map_err(|e| iceoryx("receive", service, e))?
    {
        drop(newest.take());
        newest = receive(subscriber).map_err(|e| iceoryx("receive", service, e))?;
    }
    Ok(newest)
}

/// The `next_timeout` of a stream: `try_next` until it gives one or `timeout`
/// has passed (`None`), `pause` for at most the time left between tries.
fn next_within<S, T>(
    stream: &mut S,
    timeout: Duration,
    try_next: impl Fn(&mut S) -> Result<Option<T>, ClientError>,
    pause: impl Fn(&S, Duration) -> Result<(), ClientError>,
) -> Result<Option<T>, ClientError> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(next) = try_next(stream)? {
            return Ok(Some(next));
        }
        let now = Instant::now();
        if now >= deadline {
            return Ok(None);
        }
        pause(stream, deadline - now)?;
    }
}

/// Waits up to `timeout` for a notification on `listener`, then drains every
/// pending one. Not iceoryx2's `timed_wait`: that sets `SO_RCVTIMEO` on the
/// listener's socket, which the kernel rounds up to whole jiffies (4–10 ms),
/// so a wait of a fraction of a period lasted ten periods when no
/// notification came (issue 37: the LinuxCNC component without a server sent
/// one frame in ten). `ppoll` on the socket's descriptor keeps the timeout to
/// the microsecond (high-resolution timers).
fn wait_on(
    listener: &Listener<ipc::Service>,
    timeout: Duration,
    service: &str,
) -> Result<(), ClientError> {
    use iceoryx2::prelude::FileDescriptorBased;
    let mut fd = libc::pollfd {
        // SAFETY: the descriptor is only polled during this call, while
        // `listener` (which owns it) is borrowed; it is never stored or closed.
        fd: unsafe { listener.file_descriptor().native_handle() },
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i64::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: one valid pollfd for the duration of the call, a valid
    // timespec, no signal mask (null: the caller's stays).
    let rc = unsafe { libc::ppoll(&mut fd, 1, &ts, core::ptr::null()) };
    if rc < 0 {
        let e = std::io::Error::last_os_error();
        return if e.raw_os_error() == Some(libc::EINTR) {
            Err(ClientError::Interrupted)
        } else {
            Err(iceoryx("wait", service, e))
        };
    }
    if rc > 0 {
        listener
            .try_wait(|_| {})
            .map_err(|e| iceoryx("wait", service, e))?;
    }
    Ok(())
}

/// Receives the server's estimate frames: the consumer side.
///
/// ```no_run
/// use std::time::Duration;
/// # fn main() -> Result<(), encoder_estimator::ipc::client::ClientError> {
/// let mut sut = encoder_estimator::ipc::client::EstimateStream::new("default")?;
/// sut.wait_for_server(Duration::from_secs(5))?;
/// while let Some(frame) = sut.next_timeout(Duration::from_secs(1))? {
///     println!("{} {:?}", frame.header().sequence, frame.estimates()[0]);
/// }
/// # Ok(())
/// # }
/// ```
#[derive(Debug)]
pub struct EstimateStream {
    /// The subscriber on `estimates`, the listener on `estimates-ready`.
    ports: Ports<EstimatesSubscriber, Listener<ipc::Service>, EstimatesService>,
    instance: String,
    expected_axes: Option<usize>,
}

impl EstimateStream {
    /// Opens (or creates) the `estimates` and `estimates-ready` services of
    /// `instance` and subscribes. An existing service is opened with a
    /// subscriber's requirements only
    /// ([`qos::estimates_service_for_subscriber`]).
    pub fn new(instance: &str) -> Result<Self, ClientError> {
        let ports = Ports::open(
            instance,
            "consumer",
            qos::estimates_service_for_subscriber,
            qos::estimates_ready_service_for_listener,
            qos::estimates_subscriber,
            qos::listener,
        )?;
        Ok(Self {
            ports,
            instance: instance.to_owned(),
            expected_axes: None,
        })
    }

    /// Makes every received frame with another axis count an
    /// [`ClientError::AxisCountMismatch`].
    pub fn expect_axes(mut self, axes: usize) -> Self {
        self.expected_axes = Some(axes);
        self
    }

    /// Whether a publisher (normally the server) is connected to `estimates`.
    pub fn server_connected(&self) -> bool {
        self.ports.service.dynamic_config().number_of_publishers() > 0
    }

    /// Waits until a server publishes on the instance; [`ClientError::ServerNotRunning`] after `timeout`.
    pub fn wait_for_server(&self, timeout: Duration) -> Result<(), ClientError> {
        let deadline = Instant::now() + timeout;
        while !self.server_connected() {
            if Instant::now() >= deadline {
                return Err(ClientError::ServerNotRunning {
                    instance: self.instance.clone(),
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    /// The newest frame received since the last call, or `None`; never blocks.
    /// Older frames still queued are skipped.
    pub fn try_next(&mut self) -> Result<Option<EstimateFrame>, ClientError> {
        let service = &self.ports.names.estimates;
        let Some(sample) = newest(&self.ports.data, |s| s.receive(), service)? else {
            return Ok(None);
        };
        let header = *sample.user_header();
        check_abi(service, header.abi_version)?;
        let axes = header.axis_count as usize;
        if axes > sample.payload().len() {
            return Err(ClientError::MalformedFrame {
                service: service.clone(),
                detail: format!(
                    "header says {axes} axes, slice holds {}",
                    sample.payload().len()
                ),
            });
        }
        if let Some(client) = self.expected_axes
            && client != axes
        {
            return Err(ClientError::AxisCountMismatch {
                server: axes,
                client,
            });
        }
        Ok(Some(EstimateFrame { sample }))
    }

    /// Like [`try_next`](Self::try_next), copying into `out`; returns the header.
    pub fn try_next_into(
        &mut self,
        out: &mut Vec<AxisEstimate>,
    ) -> Result<Option<EstimateHeader>, ClientError> {
        Ok(self.try_next()?.map(|frame| {
            frame.copy_into(out);
            *frame.header()
        }))
    }

    /// The newest frame, waiting on `estimates-ready` up to `timeout` for one
    /// (blocking: costs a wake-up, ~30 µs across cores on a VM). `None` on timeout.
    pub fn next_timeout(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<EstimateFrame>, ClientError> {
        // `wait_on` returns at the first notification and drains every pending
        // one, so notifications of frames already taken only cost one extra turn.
        next_within(self, timeout, Self::try_next, |s, left| {
            wait_on(&s.ports.event, left, &s.ports.names.estimates_ready)
        })
    }

    /// The newest frame, busy-polling until `deadline` (lowest latency, burns the core). `None` at the deadline.
    pub fn poll_spin(&mut self, deadline: Instant) -> Result<Option<EstimateFrame>, ClientError> {
        loop {
            if let Some(frame) = self.try_next()? {
                // Keep the listener from piling up notifications nobody waits for.
                let _ = self.ports.event.try_wait(|_| {});
                return Ok(Some(frame));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            core::hint::spin_loop();
        }
    }
}

/// Receives the server's [`LoopStats`] (published once a second); what `monitor` uses.
///
/// ```no_run
/// use std::time::Duration;
/// # fn main() -> Result<(), encoder_estimator::ipc::client::ClientError> {
/// let mut sut = encoder_estimator::ipc::client::StatsStream::new("default")?;
/// if let Some(stats) = sut.next_timeout(Duration::from_secs(2))? {
///     println!("{} frames, {} misses", stats.frames, stats.misses);
/// }
/// # Ok(())
/// # }
/// ```
#[derive(Debug)]
pub struct StatsStream {
    subscriber: qos::StatsSubscriber,
    _service: qos::StatsService,
    _node: Node<ipc::Service>,
    names: ServiceNames,
}

impl StatsStream {
    /// How often [`next_timeout`](Self::next_timeout) polls (stats have no event service).
    pub const POLL_INTERVAL: Duration = Duration::from_millis(10);

    /// Opens (or creates) the `stats` service of `instance` and subscribes. An
    /// existing service is opened with a subscriber's requirements only
    /// ([`qos::stats_service_for_subscriber`]).
    pub fn new(instance: &str) -> Result<Self, ClientError> {
        let names = ServiceNames::new(instance)?;
        let node = qos::create_node("monitor")?;
        let service = qos::stats_service_for_subscriber(&node, &names)?;
        let subscriber = qos::stats_subscriber(&service)?;
        Ok(Self {
            subscriber,
            _service: service,
            _node: node,
            names,
        })
    }

    /// The newest stats received since the last call, or `None`; never blocks.
    pub fn try_next(&mut self) -> Result<Option<LoopStats>, ClientError> {
        let service = &self.names.stats;
        let Some(sample) = newest(&self.subscriber, |s| s.receive(), service)? else {
            return Ok(None);
        };
        let stats = *sample.payload();
        check_abi(service, stats.abi_version)?;
        Ok(Some(stats))
    }

    /// The newest stats, polling every [`POLL_INTERVAL`](Self::POLL_INTERVAL) up to `timeout`.
    pub fn next_timeout(&mut self, timeout: Duration) -> Result<Option<LoopStats>, ClientError> {
        next_within(self, timeout, Self::try_next, |_, left| {
            std::thread::sleep(Self::POLL_INTERVAL.min(left));
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_says_what_to_do() {
        let sut = ClientError::ServerNotRunning {
            instance: "x".into(),
        };
        assert_eq!(
            sut.to_string(),
            "server not running on instance x (start `encoder-estimator serve --instance x`)"
        );
        let sut = ClientError::AbiVersionMismatch {
            service: "s".into(),
            server: 2,
            client: 1,
        };
        assert!(sut.to_string().contains("server speaks v2, this client v1"));
        let sut = ClientError::AxisCountMismatch {
            server: 8,
            client: 4,
        };
        assert!(
            sut.to_string().starts_with(
                "axis count mismatch: the server serves 8 axes, this client expects 4"
            )
        );
    }

    #[test]
    fn new_with_bad_instance_fails() {
        assert!(matches!(
            SampleSource::new("a/b", 1),
            Err(ClientError::InvalidInstance(_))
        ));
    }
}
