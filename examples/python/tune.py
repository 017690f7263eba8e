#!/usr/bin/env python3
"""Retune a running encoder-estimator server from Python: set an axis's filter
and read its design back, through the official iceoryx2 binding's
request-response API (the server's `control` service).

    python3 examples/python/tune.py --instance default --axis 3 --filter sslkf:p0=600,w=600,phi=30
    python3 examples/python/tune.py --instance default --axis 3          # get_design only

Prints one JSON object: {"set": {...} or null, "design": {...}}. Exit status
0 on success, 1 when the server refused (its message is printed), 2 when no
server answered within --timeout.
"""

import argparse
import ctypes
import json
import sys
import time

import iceoryx2 as iox2

import encoder_estimator_abi as abi


def ask(client, request: abi.ControlRequest, timeout: float) -> abi.ControlResponse:
    pending = client.send_copy(request)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        response = pending.receive()
        if response is not None:
            # Copy out of shared memory before the response sample is released.
            return abi.ControlResponse.from_buffer_copy(response.payload().contents)
        time.sleep(0.001)
    print(f"no server answered within {timeout} s", file=sys.stderr)
    sys.exit(2)


def design_dict(d: abi.DesignSummary) -> dict:
    out = {"axis": d.axis_index, "spec": d.spec.decode()}
    if d.has_sslkf_design:
        out["g"] = list(d.gain)
        out["g_fixed"] = [
            {"mantissa": d.gain_mantissa[k], "shift": d.gain_shift[k]} for k in range(3)
        ]
        out["k_omega"] = d.k_omega
        out["k_a"] = d.k_a
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--instance", default="default")
    p.add_argument("--axis", type=int, required=True, help="axis index (wire order)")
    p.add_argument("--filter", help="new filter spec for the axis")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for an answer")
    args = p.parse_args()

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    name = abi.service_name(args.instance, "control")
    try:
        service = (
            node.service_builder(name)
            .request_response(abi.ControlRequest, abi.ControlResponse)
            .open()
        )
    except Exception as e:  # the binding raises its own open error types
        print(f"no control service on instance {args.instance}: {e}", file=sys.stderr)
        sys.exit(2)
    client = service.client_builder().create()

    result = {"set": None}
    if args.filter is not None:
        req = abi.ControlRequest(abi_version=abi.ABI_VERSION, kind=abi.CONTROL_SET_FILTER)
        req.axis_index = args.axis
        req.spec = args.filter.encode()
        r = ask(client, req, args.timeout)
        if r.status != abi.CONTROL_OK:
            print(f"refused: {r.message.decode()}", file=sys.stderr)
            sys.exit(1)
        result["set"] = {"message": r.message.decode(), "axes_changed": r.axes_changed}

    req = abi.ControlRequest(abi_version=abi.ABI_VERSION, kind=abi.CONTROL_GET_DESIGN)
    req.axis_index = args.axis
    r = ask(client, req, args.timeout)
    if r.status != abi.CONTROL_OK:
        print(f"refused: {r.message.decode()}", file=sys.stderr)
        sys.exit(1)
    result["design"] = design_dict(r.design)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
