//! The service QoS contract between the server and its clients, and the
//! helpers that open (or create) every service and port with it.
//!
//! Every process — server, encoder source, consumer, in any language — calls
//! `open_or_create` with *these* numbers, so start order does not matter.
//! iceoryx2 treats the QoS passed when opening an existing service as
//! minimums: a process asking for more than the creator granted is refused
//! (`DoesNotSupportRequestedAmountOfPublishers`, ...). Changing a number here
//! is therefore a contract change: change it in docs/wire-format.md, in
//! `include/encoder_estimator.h` and in `examples/python/` too ([`CONTRACT`]
//! lists them; a test compares both files with it).
//!
//! Who creates what: the server open_or_creates all five services (so it can
//! start before the source); sources open_or_create `samples` and
//! `samples-ready`.
//!
//! Subscribers (consumers of `estimates` and `estimates-ready`, monitors of
//! `stats`) are gentler: they *open* an existing service asking only for what
//! a subscriber needs ([`SUBSCRIBER_REQUIRES_SAFE_OVERFLOW`],
//! [`SUBSCRIBER_MIN_BORROWED_SAMPLES`]; nothing of an event service), and
//! *create* it with the full contract only when it does not exist yet
//! ([`estimates_service_for_subscriber`] and its siblings). So they also work
//! on a service that someone else created with other limits, e.g. the
//! iceoryx2 zenoh tunnel, which mirrors a remote host's services with
//! iceoryx2's default QoS (docs/remote.md).

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use std::path::Path;
use std::time::{Duration, Instant};

use super::abi::{AxisEstimate, AxisSample, EstimateHeader, LoopStats, SampleHeader};
use super::error::{
    ClientError, OpenFailure, OpenOrCreateError, iceoryx as port_error, map_open_error,
    quiet_iceoryx2_logs,
};
use super::services::ServiceNames;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;

/// Publish-subscribe: publishers per service (source, spare, tools).
pub const MAX_PUBLISHERS: usize = 4;
/// Publish-subscribe: subscribers per service (server, controllers, loggers, monitor).
pub const MAX_SUBSCRIBERS: usize = 16;
/// Publish-subscribe: the largest buffer a subscriber may ask for — the
/// recorder's ([`RECORDER_BUFFER_SIZE`]); real-time clients ask for
/// [`SUBSCRIBER_BUFFER_SIZE`]. iceoryx2 sizes every publisher's data segment
/// for all subscribers holding this many frames (docs/server.md gives the
/// shared memory it costs).
pub const SUBSCRIBER_MAX_BUFFER_SIZE: usize = 64;
/// Publish-subscribe: no history — a late joiner starts with the next frame.
pub const HISTORY_SIZE: usize = 0;
/// Publish-subscribe: a full subscriber buffer drops its oldest sample; a publisher never blocks.
pub const ENABLE_SAFE_OVERFLOW: bool = true;
/// Nodes per service (publish-subscribe and event). Dead nodes count until cleaned up.
pub const MAX_NODES: usize = 32;
/// Publisher: samples loaned at once.
pub const MAX_LOANED_SAMPLES: usize = 2;
/// Publisher: slices grow in powers of two beyond `initial_max_slice_len(axes)`.
pub const ALLOCATION_STRATEGY: AllocationStrategy = AllocationStrategy::PowerOfTwo;
/// Subscriber: buffer size of a real-time client (newest 4 frames kept; it
/// only ever takes the newest).
pub const SUBSCRIBER_BUFFER_SIZE: usize = 4;
/// Subscriber: buffer size of an observer that must see every frame (`record`):
/// 64 frames, 9.6 ms at 150 µs and 128 ms at 2 ms, longer than the 5–7 ms
/// stalls a process sees on a loaded VM. Not part of [`CONTRACT`]: it is what
/// the recorder asks for, bounded by the service's
/// `subscriber_max_buffer_size` ([`deep_samples_subscriber`]).
pub const RECORDER_BUFFER_SIZE: usize = SUBSCRIBER_MAX_BUFFER_SIZE;
/// Event: notifiers per service.
pub const MAX_NOTIFIERS: usize = 8;
/// Event: listeners per service.
pub const MAX_LISTENERS: usize = 16;

/// What a subscriber requires of an *existing* publish-subscribe service
/// (`estimates`, `stats`): safe overflow, because [`EstimateStream`] and
/// [`StatsStream`] hand out the newest sample and the publisher must never
/// block on (or lose the newest frames to) a slow subscriber.
///
/// [`EstimateStream`]: super::client::EstimateStream
/// [`StatsStream`]: super::client::StatsStream
pub const SUBSCRIBER_REQUIRES_SAFE_OVERFLOW: bool = ENABLE_SAFE_OVERFLOW;
/// What a subscriber requires of an existing service: samples it may borrow
/// at once — one held by the caller (an `EstimateFrame`) while the next
/// `try_next` receives one more. iceoryx2's default is 2, which is what the
/// server's services (created without setting it) and the tunnel's have.
pub const SUBSCRIBER_MIN_BORROWED_SAMPLES: usize = 2;

/// Every number of the contract above by name: the one list that the C header
/// (`EE_QOS_<NAME>`) and the Python module (`<NAME>`) must repeat exactly
/// (a test reads both files and compares every entry). Booleans are 0/1.
pub const CONTRACT: [(&str, usize); 10] = [
    ("MAX_PUBLISHERS", MAX_PUBLISHERS),
    ("MAX_SUBSCRIBERS", MAX_SUBSCRIBERS),
    ("SUBSCRIBER_MAX_BUFFER_SIZE", SUBSCRIBER_MAX_BUFFER_SIZE),
    ("HISTORY_SIZE", HISTORY_SIZE),
    ("ENABLE_SAFE_OVERFLOW", ENABLE_SAFE_OVERFLOW as usize),
    ("MAX_NODES", MAX_NODES),
    ("MAX_LOANED_SAMPLES", MAX_LOANED_SAMPLES),
    ("SUBSCRIBER_BUFFER_SIZE", SUBSCRIBER_BUFFER_SIZE),
    ("MAX_NOTIFIERS", MAX_NOTIFIERS),
    ("MAX_LISTENERS", MAX_LISTENERS),
];

/// The `samples` service: `[AxisSample]` with a [`SampleHeader`].
pub type SamplesService = publish_subscribe::PortFactory<ipc::Service, [AxisSample], SampleHeader>;
/// The `estimates` service: `[AxisEstimate]` with an [`EstimateHeader`].
pub type EstimatesService =
    publish_subscribe::PortFactory<ipc::Service, [AxisEstimate], EstimateHeader>;
/// The `stats` service: one [`LoopStats`].
pub type StatsService = publish_subscribe::PortFactory<ipc::Service, LoopStats, ()>;
/// An event service (`samples-ready`, `estimates-ready`).
pub type EventService = event::PortFactory<ipc::Service>;

/// Publisher of sample frames.
pub type SamplesPublisher = Publisher<ipc::Service, [AxisSample], SampleHeader>;
/// Subscriber of sample frames (the server's input).
pub type SamplesSubscriber = Subscriber<ipc::Service, [AxisSample], SampleHeader>;
/// Publisher of estimate frames (the server's output).
pub type EstimatesPublisher = Publisher<ipc::Service, [AxisEstimate], EstimateHeader>;
/// Subscriber of estimate frames.
pub type EstimatesSubscriber = Subscriber<ipc::Service, [AxisEstimate], EstimateHeader>;
/// Publisher of [`LoopStats`].
pub type StatsPublisher = Publisher<ipc::Service, LoopStats, ()>;
/// Subscriber of [`LoopStats`].
pub type StatsSubscriber = Subscriber<ipc::Service, LoopStats, ()>;

fn service_name(name: &str) -> Result<ServiceName, ClientError> {
    ServiceName::new(name).map_err(|e| port_error("service name", name, e))
}

/// Applies the publish-subscribe QoS of this module to a builder.
macro_rules! pubsub_qos {
    ($builder:expr) => {
        $builder
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER_SIZE)
            .history_size(HISTORY_SIZE)
            .enable_safe_overflow(ENABLE_SAFE_OVERFLOW)
            .max_nodes(MAX_NODES)
    };
}

/// Opens or creates the frame service `name` (`[T]` with a `H` header) with the contract QoS.
fn slice_service<T, H>(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<publish_subscribe::PortFactory<ipc::Service, [T], H>, ClientError>
where
    T: core::fmt::Debug + ZeroCopySend + 'static,
    H: core::fmt::Debug + ZeroCopySend + 'static,
{
    pubsub_qos!(
        node.service_builder(&service_name(name)?)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
    )
    .open_or_create()
    .map_err(|e| map_open_error(name, e))
}

/// Applies the event QoS of this module to a builder.
macro_rules! event_qos {
    ($builder:expr) => {
        $builder
            .max_notifiers(MAX_NOTIFIERS)
            .max_listeners(MAX_LISTENERS)
            .max_nodes(MAX_NODES)
    };
}

/// Opens or creates `encoder-estimator/<instance>/samples` with the contract QoS.
pub fn samples_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<SamplesService, ClientError> {
    slice_service(node, &names.samples)
}

/// Opens or creates `encoder-estimator/<instance>/estimates` with the contract QoS.
pub fn estimates_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<EstimatesService, ClientError> {
    slice_service(node, &names.estimates)
}

/// Opens or creates `encoder-estimator/<instance>/stats` with the contract QoS.
pub fn stats_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<StatsService, ClientError> {
    let name = service_name(&names.stats)?;
    pubsub_qos!(node.service_builder(&name).publish_subscribe::<LoopStats>())
        .open_or_create()
        .map_err(|e| map_open_error(&names.stats, e))
}

fn event_service(node: &Node<ipc::Service>, name: &str) -> Result<EventService, ClientError> {
    event_qos!(node.service_builder(&service_name(name)?).event())
        .open_or_create()
        .map_err(|e| map_open_error(name, e))
}

/// Opens or creates `encoder-estimator/<instance>/samples-ready` with the contract QoS.
pub fn samples_ready_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<EventService, ClientError> {
    event_service(node, &names.samples_ready)
}

/// Opens or creates `encoder-estimator/<instance>/estimates-ready` with the contract QoS.
pub fn estimates_ready_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<EventService, ClientError> {
    event_service(node, &names.estimates_ready)
}

/// How long [`open_else_create`] keeps retrying while other processes create
/// or remove the service (iceoryx2's own `creation_timeout` is 500 ms).
const RACE_TIMEOUT: Duration = Duration::from_secs(2);

/// Opens the service with `open`; if it does not exist, creates it with
/// `create`; if someone else created it in between (or is creating or removing
/// it), opens again — until [`RACE_TIMEOUT`].
fn open_else_create<S, E: OpenOrCreateError>(
    service: &str,
    mut open: impl FnMut() -> Result<S, E>,
    mut create: impl FnMut() -> Result<S, E>,
) -> Result<S, ClientError> {
    let deadline = Instant::now() + RACE_TIMEOUT;
    loop {
        let mut error = match open() {
            Ok(factory) => return Ok(factory),
            Err(e) => e,
        };
        if let OpenFailure::Missing = error.classify() {
            error = match create() {
                Ok(factory) => return Ok(factory),
                Err(e) => e,
            };
        }
        match error.classify() {
            OpenFailure::Busy if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(1))
            }
            _ => return Err(map_open_error(service, error)),
        }
    }
}

/// Applies what a subscriber requires of an existing publish-subscribe service.
macro_rules! subscriber_requirements {
    ($builder:expr) => {
        $builder
            .enable_safe_overflow(SUBSCRIBER_REQUIRES_SAFE_OVERFLOW)
            .subscriber_max_borrowed_samples(SUBSCRIBER_MIN_BORROWED_SAMPLES)
    };
}

/// [`open_else_create`] of a publish-subscribe service as a subscriber: opens
/// what `$builder()` builds with [`subscriber_requirements`], creates it with
/// the contract QoS. A macro, not a function: iceoryx2 has separate `open` and
/// `create` methods for slice and for sized payloads.
macro_rules! open_for_subscriber {
    ($service:expr, $builder:expr) => {{
        let builder = $builder;
        open_else_create(
            $service,
            || {
                subscriber_requirements!(builder())
                    .open()
                    .map_err(PublishSubscribeOpenOrCreateError::from)
            },
            || {
                pubsub_qos!(builder())
                    .create()
                    .map_err(PublishSubscribeOpenOrCreateError::from)
            },
        )
    }};
}

/// Opens `encoder-estimator/<instance>/estimates` as a subscriber: an existing
/// service is accepted with any limits that satisfy
/// [`SUBSCRIBER_REQUIRES_SAFE_OVERFLOW`] and [`SUBSCRIBER_MIN_BORROWED_SAMPLES`]
/// (e.g. one the zenoh tunnel created with iceoryx2's defaults); a missing one
/// is created with the full contract QoS, as [`estimates_service`] would.
pub fn estimates_service_for_subscriber(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<EstimatesService, ClientError> {
    let name = service_name(&names.estimates)?;
    open_for_subscriber!(&names.estimates, || {
        node.service_builder(&name)
            .publish_subscribe::<[AxisEstimate]>()
            .user_header::<EstimateHeader>()
    })
}

/// Opens `encoder-estimator/<instance>/samples` as a subscriber (see
/// [`estimates_service_for_subscriber`]): an observer of the samples (`record`)
/// accepts a service created with other limits; a missing one is created with
/// the contract QoS, as [`samples_service`] would.
pub fn samples_service_for_subscriber(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<SamplesService, ClientError> {
    let name = service_name(&names.samples)?;
    open_for_subscriber!(&names.samples, || {
        node.service_builder(&name)
            .publish_subscribe::<[AxisSample]>()
            .user_header::<SampleHeader>()
    })
}

/// Opens `encoder-estimator/<instance>/stats` as a subscriber (see
/// [`estimates_service_for_subscriber`]); creates it with the contract QoS when missing.
pub fn stats_service_for_subscriber(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<StatsService, ClientError> {
    let name = service_name(&names.stats)?;
    open_for_subscriber!(&names.stats, || {
        node.service_builder(&name).publish_subscribe::<LoopStats>()
    })
}

/// Opens `encoder-estimator/<instance>/estimates-ready` as a listener: an
/// existing event service is accepted with any limits (one listener needs no
/// more than a free listener slot, which iceoryx2 checks when the listener is
/// created); a missing one is created with the contract QoS.
pub fn estimates_ready_service_for_listener(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<EventService, ClientError> {
    let name = service_name(&names.estimates_ready)?;
    open_else_create(
        &names.estimates_ready,
        || {
            node.service_builder(&name)
                .event()
                .open()
                .map_err(EventOpenOrCreateError::from)
        },
        || {
            event_qos!(node.service_builder(&name).event())
                .create()
                .map_err(EventOpenOrCreateError::from)
        },
    )
}

/// The buffer a subscriber asks for: [`SUBSCRIBER_BUFFER_SIZE`], or less when
/// the service allows less (a service created by someone else, e.g. the
/// tunnel: iceoryx2's default is 2). The clients only ever take the newest
/// sample, and safe overflow keeps the newest, so any buffer ≥ 1 serves them.
fn subscriber_buffer_size(service_max: usize) -> usize {
    SUBSCRIBER_BUFFER_SIZE.min(service_max).max(1)
}

/// A publisher of `axes`-element slices with the contract's loans and growth.
fn slice_publisher<T, H>(
    service: &publish_subscribe::PortFactory<ipc::Service, [T], H>,
    axes: usize,
) -> Result<Publisher<ipc::Service, [T], H>, ClientError>
where
    T: core::fmt::Debug + ZeroCopySend + 'static,
    H: core::fmt::Debug + ZeroCopySend + 'static,
{
    service
        .publisher_builder()
        .initial_max_slice_len(axes)
        .allocation_strategy(ALLOCATION_STRATEGY)
        .max_loaned_samples(MAX_LOANED_SAMPLES)
        .create()
        .map_err(|e| port_error("create publisher", service.name().as_str(), e))
}

/// A publisher of sample frames of `axes` axes (slices grow past that in powers of two).
pub fn samples_publisher(
    service: &SamplesService,
    axes: usize,
) -> Result<SamplesPublisher, ClientError> {
    slice_publisher(service, axes)
}

/// A subscriber with a buffer of `buffer` samples.
fn subscriber<P, H>(
    service: &publish_subscribe::PortFactory<ipc::Service, P, H>,
    buffer: usize,
) -> Result<Subscriber<ipc::Service, P, H>, ClientError>
where
    P: IceoryxSend + core::fmt::Debug + ?Sized,
    H: core::fmt::Debug + ZeroCopySend,
{
    service
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| port_error("create subscriber", service.name().as_str(), e))
}

/// A subscriber with a buffer of [`SUBSCRIBER_BUFFER_SIZE`], or less on a
/// service that allows less (see `subscriber_buffer_size`).
fn fitted_subscriber<P, H>(
    service: &publish_subscribe::PortFactory<ipc::Service, P, H>,
) -> Result<Subscriber<ipc::Service, P, H>, ClientError>
where
    P: IceoryxSend + core::fmt::Debug + ?Sized,
    H: core::fmt::Debug + ZeroCopySend,
{
    let service_max = service.static_config().subscriber_max_buffer_size();
    subscriber(service, subscriber_buffer_size(service_max))
}

/// A subscriber of sample frames (what the server reads).
pub fn samples_subscriber(service: &SamplesService) -> Result<SamplesSubscriber, ClientError> {
    subscriber(service, SUBSCRIBER_BUFFER_SIZE)
}

/// A subscriber with a buffer of [`RECORDER_BUFFER_SIZE`], or the service's
/// `subscriber_max_buffer_size` when that is less (a service created by an
/// older server, or by the zenoh tunnel with iceoryx2's default of 2), and
/// the buffer it got.
fn deep_subscriber<P, H>(
    service: &publish_subscribe::PortFactory<ipc::Service, P, H>,
) -> Result<(Subscriber<ipc::Service, P, H>, usize), ClientError>
where
    P: IceoryxSend + core::fmt::Debug + ?Sized,
    H: core::fmt::Debug + ZeroCopySend,
{
    let service_max = service.static_config().subscriber_max_buffer_size();
    let buffer = RECORDER_BUFFER_SIZE.min(service_max).max(1);
    Ok((subscriber(service, buffer)?, buffer))
}

/// A subscriber of sample frames for an observer that must not lose frames
/// to a stall of its own (`record`): [`RECORDER_BUFFER_SIZE`] deep, or as deep
/// as the service allows; returns the depth it got.
pub fn deep_samples_subscriber(
    service: &SamplesService,
) -> Result<(SamplesSubscriber, usize), ClientError> {
    deep_subscriber(service)
}

/// A subscriber of estimate frames as deep as [`deep_samples_subscriber`]'s.
pub fn deep_estimates_subscriber(
    service: &EstimatesService,
) -> Result<(EstimatesSubscriber, usize), ClientError> {
    deep_subscriber(service)
}

/// A publisher of estimate frames of `axes` axes (what the server writes).
pub fn estimates_publisher(
    service: &EstimatesService,
    axes: usize,
) -> Result<EstimatesPublisher, ClientError> {
    slice_publisher(service, axes)
}

/// A subscriber of estimate frames, with a buffer of [`SUBSCRIBER_BUFFER_SIZE`]
/// (less on a service that allows less, see `subscriber_buffer_size`).
pub fn estimates_subscriber(
    service: &EstimatesService,
) -> Result<EstimatesSubscriber, ClientError> {
    fitted_subscriber(service)
}

/// A publisher of [`LoopStats`] (the server, once a second).
pub fn stats_publisher(service: &StatsService) -> Result<StatsPublisher, ClientError> {
    service
        .publisher_builder()
        .max_loaned_samples(MAX_LOANED_SAMPLES)
        .create()
        .map_err(|e| port_error("create publisher", service.name().as_str(), e))
}

/// A subscriber of [`LoopStats`], with a buffer of [`SUBSCRIBER_BUFFER_SIZE`]
/// (less on a service that allows less, see `subscriber_buffer_size`).
pub fn stats_subscriber(service: &StatsService) -> Result<StatsSubscriber, ClientError> {
    fitted_subscriber(service)
}

/// A notifier on an event service (`notify()` after every `send()`).
pub fn notifier(service: &EventService) -> Result<Notifier<ipc::Service>, ClientError> {
    service
        .notifier_builder()
        .create()
        .map_err(|e| port_error("create notifier", service.name().as_str(), e))
}

/// A listener on an event service (attach it to a WaitSet, or `timed_wait`; drain it with `try_wait`).
pub fn listener(service: &EventService) -> Result<Listener<ipc::Service>, ClientError> {
    service
        .listener_builder()
        .create()
        .map_err(|e| port_error("create listener", service.name().as_str(), e))
}

/// A node named `encoder-estimator-<role>` (the name is informational; it shows in `iox2 node list`),
/// with iceoryx2's own SIGINT/SIGTERM handling, so that a client's blocking waits end with
/// [`ClientError::Interrupted`].
///
/// Quiets iceoryx2's logging first ([`quiet_iceoryx2_logs`]).
pub fn create_node(role: &str) -> Result<Node<ipc::Service>, ClientError> {
    node_with(role, SignalHandlingMode::HandleTerminationRequests)
}

/// A node for the server's own threads (and the bench's floor forwarder): iceoryx2's signal
/// handling is disabled, because those loops poll `rt::signals` instead (a spin loop
/// never blocks in iceoryx2, so iceoryx2 could not stop it).
pub fn create_server_node(role: &str) -> Result<Node<ipc::Service>, ClientError> {
    node_with(role, SignalHandlingMode::Disabled)
}

fn node_with(role: &str, signals: SignalHandlingMode) -> Result<Node<ipc::Service>, ClientError> {
    quiet_iceoryx2_logs();
    let text = format!("encoder-estimator-{role}");
    let name = NodeName::new(&text).map_err(|e| port_error("node name", &text, e))?;
    NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(signals)
        .create::<ipc::Service>()
        .map_err(|e| {
            // iceoryx2 0.10 reports a foreign-owned node directory as an
            // `InternalError`; say what it is.
            if owned_by_someone_else(Path::new(ICEORYX2_ROOT)) {
                ClientError::PermissionDenied {
                    service: format!("{ICEORYX2_ROOT} (iceoryx2's node and service directory)"),
                }
            } else {
                port_error("create node", &text, e)
            }
        })
}

/// Where iceoryx2 0.10 keeps its node and service files by default.
const ICEORYX2_ROOT: &str = "/tmp/iceoryx2";

/// Whether `dir` exists but this process may not create files in it.
fn owned_by_someone_else(dir: &Path) -> bool {
    if !dir.is_dir() {
        return false;
    }
    let probe = dir.join(format!(".encoder-estimator-probe-{}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            false
        }
        Err(e) => e.kind() == std::io::ErrorKind::PermissionDenied,
    }
}
