"""The encoder-estimator wire ABI v2 for Python (mirrors src/ipc/abi.rs).

ctypes structures with the Rust types' layout; `type_name()` returns the
Rust `#[type_name]`, which is what iceoryx2 matches (with size and
alignment) when a service is opened. Also: service names and the QoS
contract of src/ipc/qos.rs, and `open_services()` applying it.

Caveat (iceoryx2 issue #1533, 0.10.0): `len()` of a received or loaned slice
is its size in BYTES, not elements. Bound every loop by the header's
`axis_count`; writing past the loaned elements corrupts shared memory.
"""

import ctypes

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
SUBSCRIBER_MAX_BUFFER_SIZE = 4
HISTORY_SIZE = 0
ENABLE_SAFE_OVERFLOW = True
MAX_NODES = 32
MAX_LOANED_SAMPLES = 2  # not settable from Python 0.10; the default is 2 as well
SUBSCRIBER_BUFFER_SIZE = 4
MAX_NOTIFIERS = 8
MAX_LISTENERS = 16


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


for _t, _size in ((SampleHeader, 32), (AxisSample, 16), (EstimateHeader, 56), (AxisEstimate, 24)):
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


def create_node():
    """A node, with iceoryx2's log level from IOX2_LOG_LEVEL or Error."""
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    return iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
