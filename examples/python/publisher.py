"""Publishes a simulated constant-speed encoder to encoder-estimator in Python.

    python3 examples/python/publisher.py --instance default --axes 8 --frames 2000 --speed-rpm 300

Counts are floor(theta * cpr / 2pi); one frame every --period-us, paced to absolute deadlines.
Each axis also carries `edge_age_ns` (ABI v2): the time since its last count edge, as an
edge-capture unit clocked at --edge-clock-mhz reports it (0: EDGE_AGE_UNKNOWN, no capture).
A real source reads it from its capture hardware: TI eQEP's capture timer (QCTMR, time since
the last unit-position event, times the capture prescaler), a Mesa hostmot2 encoder's edge
timestamp subtracted from the sample's timestamp, or an MCU timer's input-capture register.
"""

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import iceoryx2 as iox2  # noqa: E402
from encoder_estimator_abi import (  # noqa: E402
    ABI_VERSION,
    EDGE_AGE_UNKNOWN,
    AxisSample,
    SampleHeader,
    create_node,
    open_event,
    open_pubsub,
)

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("--instance", default="default")
parser.add_argument("--axes", type=int, default=8)
parser.add_argument("--frames", type=int, default=2000)
parser.add_argument("--period-us", type=float, default=150.0)
parser.add_argument("--speed-rpm", type=float, default=300.0)
parser.add_argument("--counts-per-rev", type=int, default=8192)
parser.add_argument("--edge-clock-mhz", type=float, default=10.0)
args = parser.parse_args()

node = create_node()
samples = open_pubsub(node, args.instance, "samples", AxisSample, SampleHeader)
publisher = (
    samples.publisher_builder()
    .initial_max_slice_len(args.axes)
    .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
    .create()
)
notifier = open_event(node, args.instance, "samples-ready").notifier_builder().create()

omega = args.speed_rpm * 2.0 * math.pi / 60.0
period = args.period_us * 1e-6
# Frame k describes the encoder at start + k*T: that instant is its
# sample_time_ns (docs/wire-format.md), however late this process wakes for it.
start_ns = time.monotonic_ns()
start = start_ns * 1e-9
period_ns = round(args.period_us * 1000)
for sequence in range(args.frames):
    deadline = start + sequence * period
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    theta = omega * sequence * period
    count = math.floor(theta * args.counts_per_rev / (2.0 * math.pi))
    # The last edge (into `count`) was at theta = count * 2pi / cpr; its age is
    # what a capture clock of f Hz counts since: floor(age * f) ticks.
    edge_age_ns = EDGE_AGE_UNKNOWN
    if args.edge_clock_mhz > 0 and omega > 0 and count > 0:
        t_edge = count * 2.0 * math.pi / args.counts_per_rev / omega
        ticks = math.floor((sequence * period - t_edge) * args.edge_clock_mhz * 1e6 + 1e-6)
        edge_age_ns = min(round(ticks * 1e3 / args.edge_clock_mhz), EDGE_AGE_UNKNOWN)
    count = (count + 2**31) % 2**32 - 2**31  # wraps like i32
    sample = publisher.loan_slice_uninit(args.axes)
    header = sample.user_header().contents
    header.sequence = sequence
    header.sample_time_ns = start_ns + sequence * period_ns
    header.axis_count = args.axes
    header.flags = 0
    header.abi_version = ABI_VERSION
    header.reserved = 0
    payload = sample.payload()
    for axis in range(args.axes):  # never range(len(payload)): len() is bytes (#1533)
        payload[axis] = AxisSample(count, 0.0, edge_age_ns, 0)
    sample.assume_init().send()
    notifier.notify()
print(f"published {args.frames} frames on {args.axes} axes at {args.speed_rpm} r/min")
