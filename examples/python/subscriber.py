"""Receives encoder-estimator estimates in Python.

    python3 examples/python/subscriber.py --instance default --frames 100 --timeout 5 [--json]

Exits 0 when it received --frames frames, 1 on timeout.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import iceoryx2 as iox2  # noqa: E402
from encoder_estimator_abi import (  # noqa: E402
    ABI_VERSION,
    AxisEstimate,
    EstimateHeader,
    create_node,
    open_event_for_listener,
    open_pubsub_for_subscriber,
    subscriber_buffer_size,
)

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("--instance", default="default")
parser.add_argument("--frames", type=int, default=100)
parser.add_argument("--timeout", type=float, default=5.0, help="seconds")
parser.add_argument("--json", action="store_true")
args = parser.parse_args()

node = create_node()
# Open with a subscriber's requirements only: works on a host where the zenoh
# tunnel created the services with iceoryx2's defaults (docs/remote.md).
estimates = open_pubsub_for_subscriber(node, args.instance, "estimates", AxisEstimate, EstimateHeader)
subscriber = estimates.subscriber_builder().buffer_size(subscriber_buffer_size(estimates)).create()
listener = open_event_for_listener(node, args.instance, "estimates-ready").listener_builder().create()

frames, last_sequence, axis_count, velocity0, flags = 0, None, 0, None, 0
deadline = time.monotonic() + args.timeout
while frames < args.frames and time.monotonic() < deadline:
    listener.timed_wait(iox2.Duration.from_millis(20))  # returns early on a notification
    while frames < args.frames:
        sample = subscriber.receive()
        if sample is None:
            break
        header = sample.user_header().contents
        if header.abi_version != ABI_VERSION:
            sys.exit(f"ABI version mismatch: server speaks v{header.abi_version}, this client v{ABI_VERSION}")
        # Bound by axis_count, never by len() (iceoryx2 #1533: len() is bytes).
        axis_count = header.axis_count
        if axis_count > 0:
            velocity0 = sample.payload()[0].velocity
        frames, last_sequence, flags = frames + 1, header.sequence, header.flags

result = {"frames": frames, "last_sequence": last_sequence, "axis_count": axis_count,
          "axis0_velocity": velocity0, "last_flags": flags}
if args.json:
    print(json.dumps(result))
else:
    print(f"received {frames} frames, last sequence {last_sequence}, axis 0 velocity {velocity0} rad/s")
sys.exit(0 if frames >= args.frames else 1)
