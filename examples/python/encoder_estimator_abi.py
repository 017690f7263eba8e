"""The encoder-estimator wire ABI v2 for Python (mirrors src/ipc/abi.rs).

ctypes structures with the Rust types' layout; `type_name()` returns the
Rust `#[type_name]`, which is what iceoryx2 matches (with size and
alignment) when a service is opened. Also: service names and the QoS
contract of src/ipc/qos.rs, `open_pubsub()`/`open_event()` applying it, and
`open_pubsub_for_subscriber()`/`open_event_for_listener()`, which open an
existing service with only a subscriber's requirements (so they also work on
a host where the iceoryx2 zenoh tunnel created the services).

Caveat (iceoryx2 issue #1533, 0.10.0): `len()` of a received or loaned slice
is its size in BYTES, not elements. Bound every loop by the header's
`axis_count`; writing past the loaned elements corrupts shared memory.
"""

import ctypes
import time

import iceoryx2 as iox2

ABI_VERSION = 2

# Sample header flags.
SAMPLE_RESET = 1 << 0
# Estimate header flags.
FRAME_LATE, FRAME_GAP, FRAME_REINIT, FRAME_STALE, FRAME_REJECTED = (1 << i for i in range(5))
# Axis status bits.
AXIS_STALE, AXIS_COUNT_JUMP, AXIS_SATURATED, AXIS_INVALID_INPUT, AXIS_GAP, AXIS_REINIT = (
    1 << i for i in range(6)
)

# QoS contract (src/ipc/qos.rs). Every process opens with the same numbers.
MAX_PUBLISHERS = 4
MAX_SUBSCRIBERS = 16
SUBSCRIBER_MAX_BUFFER_SIZE = 64  # the recorder asks for it; real-time clients for SUBSCRIBER_BUFFER_SIZE
HISTORY_SIZE = 0
ENABLE_SAFE_OVERFLOW = True
MAX_NODES = 32
MAX_LOANED_SAMPLES = 2  # not settable from Python 0.10; the default is 2 as well
SUBSCRIBER_BUFFER_SIZE = 4
MAX_NOTIFIERS = 8
MAX_LISTENERS = 16

# What a subscriber requires of an existing service (src/ipc/qos.rs,
# docs/wire-format.md): safe overflow and 2 borrowable samples; any other limit
# the creator chose (e.g. the zenoh tunnel, with iceoryx2's defaults) is fine.
SUBSCRIBER_MIN_BORROWED_SAMPLES = 2


class SampleHeader(ctypes.Structure):
    """User header of `samples` (32 bytes)."""

    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("sample_time_ns", ctypes.c_uint64),
        ("axis_count", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("abi_version", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "EncoderEstimator.SampleHeader.v2"


# AxisSample.edge_age_ns when the time of the last edge is not known.
EDGE_AGE_UNKNOWN = 0xFFFFFFFF


class AxisSample(ctypes.Structure):
    """One axis of a sample frame (16 bytes). v2 added `edge_age_ns`: the time
    from the axis's last count edge to `sample_time_ns`, ns, or EDGE_AGE_UNKNOWN."""

    _fields_ = [
        ("count", ctypes.c_int32),
        ("expected_accel", ctypes.c_float),
        ("edge_age_ns", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "EncoderEstimator.AxisSample.v2"


class EstimateHeader(ctypes.Structure):
    """User header of `estimates` (56 bytes)."""

    _fields_ = [
        ("sequence", ctypes.c_uint64),
        ("sample_time_ns", ctypes.c_uint64),
        ("receive_time_ns", ctypes.c_uint64),
        ("publish_time_ns", ctypes.c_uint64),
        ("output_sequence", ctypes.c_uint64),
        ("compute_ns", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("axis_count", ctypes.c_uint32),
        ("abi_version", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "EncoderEstimator.EstimateHeader.v2"


class AxisEstimate(ctypes.Structure):
    """One axis of an estimate frame (24 bytes)."""

    _fields_ = [
        ("position", ctypes.c_double),
        ("velocity", ctypes.c_float),
        ("acceleration", ctypes.c_float),
        ("status", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "EncoderEstimator.AxisEstimate.v2"


# The `control` service (request-response; iceoryx2's default QoS). Strings: UTF-8, NUL-padded.
CONTROL_SET_FILTER, CONTROL_GET_DESIGN, CONTROL_RESET_AXIS, CONTROL_RELOAD = 1, 2, 3, 4
CONTROL_ALL_AXES, CONTROL_BY_NAME = 0xFFFFFFFF, 0xFFFFFFFE
CONTROL_OK, CONTROL_REFUSED = 0, 1
FRAME_RETUNED = 1 << 5
FRAME_TIME_MISMATCH = 1 << 6
AXIS_RETUNED = 1 << 6


class ControlRequest(ctypes.Structure):
    """Request of `control` (272 bytes)."""

    _fields_ = [
        ("abi_version", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("axis_index", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("axis_name", ctypes.c_char * 64),
        ("spec", ctypes.c_char * 192),
    ]

    @staticmethod
    def type_name() -> str:
        return "EncoderEstimator.ControlRequest.v2"


class DesignSummary(ctypes.Structure):
    """An axis's design inside a ControlResponse (328 bytes)."""

    _fields_ = [
        ("spec", ctypes.c_char * 192),
        ("axis_index", ctypes.c_uint32),
        ("has_sslkf_design", ctypes.c_uint32),
        ("gain", ctypes.c_double * 3),
        ("gain_scaled", ctypes.c_double * 3),
        ("gain_mantissa", ctypes.c_int32 * 3),
        ("gain_shift", ctypes.c_uint32 * 3),
        ("k_omega", ctypes.c_uint32),
        ("k_a", ctypes.c_uint32),
        ("poles_re", ctypes.c_double * 3),
        ("poles_im", ctypes.c_double * 3),
    ]


class ControlResponse(ctypes.Structure):
    """Response of `control` (600 bytes)."""

    _fields_ = [
        ("abi_version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("axis_count", ctypes.c_uint32),
        ("axes_changed", ctypes.c_uint32),
        ("message", ctypes.c_char * 256),
        ("design", DesignSummary),
    ]

    @staticmethod
    def type_name() -> str:
        return "EncoderEstimator.ControlResponse.v2"


for _t, _size in (
    (SampleHeader, 32),
    (AxisSample, 16),
    (EstimateHeader, 56),
    (AxisEstimate, 24),
    (ControlRequest, 272),
    (DesignSummary, 328),
    (ControlResponse, 600),
):
    assert ctypes.sizeof(_t) == _size, (_t, ctypes.sizeof(_t))
assert (AxisSample.count.offset, AxisSample.expected_accel.offset) == (0, 4)
assert (AxisSample.edge_age_ns.offset, AxisSample.reserved.offset) == (8, 12)


def service_name(instance: str, service: str) -> "iox2.ServiceName":
    """`encoder-estimator/<instance>/<service>`."""
    return iox2.ServiceName.new(f"encoder-estimator/{instance}/{service}")


def open_pubsub(node, instance: str, service: str, payload, header):
    """open_or_create a slice publish-subscribe service with the contract QoS."""
    return (
        node.service_builder(service_name(instance, service))
        .publish_subscribe(iox2.Slice[payload])
        .user_header(header)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER_SIZE)
        .history_size(HISTORY_SIZE)
        .enable_safe_overflow(ENABLE_SAFE_OVERFLOW)
        .max_nodes(MAX_NODES)
        .open_or_create()
    )


def open_event(node, instance: str, service: str):
    """open_or_create an event service with the contract QoS."""
    return (
        node.service_builder(service_name(instance, service))
        .event()
        .max_notifiers(MAX_NOTIFIERS)
        .max_listeners(MAX_LISTENERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
    )


# How long the *_for_subscriber helpers retry while another process creates or
# removes the service (as src/ipc/qos.rs).
RACE_TIMEOUT_S = 2.0


def _open_else_create(open_, create):
    """open_(); if the service does not exist, create(); if someone else created
    (or is creating, or removing) it meanwhile, open again."""
    deadline = time.monotonic() + RACE_TIMEOUT_S
    while True:
        try:
            return open_()
        except (iox2.PublishSubscribeOpenError, iox2.EventOpenError) as e:
            reason = e.args[0] if e.args else ""
            if reason == "DoesNotExist":
                try:
                    return create()
                except (iox2.PublishSubscribeCreateError, iox2.EventCreateError) as c:
                    reason = c.args[0] if c.args else ""
                    if reason not in ("AlreadyExists", "IsBeingCreatedByAnotherInstance"):
                        raise
            elif reason not in ("HangsInCreation", "IsMarkedForDestruction"):
                raise
            if time.monotonic() >= deadline:
                raise
        time.sleep(0.001)


def open_pubsub_for_subscriber(node, instance: str, service: str, payload, header):
    """Opens a slice publish-subscribe service as a subscriber: an existing one
    with only safe overflow and SUBSCRIBER_MIN_BORROWED_SAMPLES required, a
    missing one created with the contract QoS (as `open_pubsub`)."""

    def builder():
        return (
            node.service_builder(service_name(instance, service))
            .publish_subscribe(iox2.Slice[payload])
            .user_header(header)
        )

    return _open_else_create(
        lambda: builder()
        .enable_safe_overflow(ENABLE_SAFE_OVERFLOW)
        .subscriber_max_borrowed_samples(SUBSCRIBER_MIN_BORROWED_SAMPLES)
        .open(),
        lambda: builder()
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER_SIZE)
        .history_size(HISTORY_SIZE)
        .enable_safe_overflow(ENABLE_SAFE_OVERFLOW)
        .max_nodes(MAX_NODES)
        .create(),
    )


def open_event_for_listener(node, instance: str, service: str):
    """Opens an event service as a listener: an existing one with any limits,
    a missing one created with the contract QoS (as `open_event`)."""
    name = service_name(instance, service)
    return _open_else_create(
        lambda: node.service_builder(name).event().open(),
        lambda: node.service_builder(name)
        .event()
        .max_notifiers(MAX_NOTIFIERS)
        .max_listeners(MAX_LISTENERS)
        .max_nodes(MAX_NODES)
        .create(),
    )


def subscriber_buffer_size(service) -> int:
    """SUBSCRIBER_BUFFER_SIZE, or less when the service allows less (the newest
    sample is all a subscriber here takes; safe overflow keeps it)."""
    return max(1, min(SUBSCRIBER_BUFFER_SIZE, service.static_config.subscriber_max_buffer_size))


def create_node():
    """A node, with iceoryx2's log level from IOX2_LOG_LEVEL or Error."""
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    return iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
