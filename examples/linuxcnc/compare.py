#!/usr/bin/env python3
"""The comparison table of docs/linuxcnc.md from halsampler files (stdlib only).

    python3 compare.py sim-spindle.samples                    # examples/linuxcnc/sim-spindle.hal
    python3 compare.py compare-0.samples compare-1.samples    # examples/linuxcnc/compare.hal
    python3 compare.py compare-rt-0.samples compare-rt-1.samples compare-rt-2.samples
                                                              # examples/linuxcnc/compare-rt.hal
    python3 compare.py step-time-rt.samples                   # examples/linuxcnc/step-time-rt.hal

compare.hal's estimators: LinuxCNC's encoder, and ours with sslkf, sdkf,
m-method and sslkf:edges (fed by the realtime component edge_age).
compare-rt.hal's: LinuxCNC's encoder, and the realtime component
encoder_estimator's sslkf and sslkf:edges axes ("ours rt ..."); its third
file (servo-thread figures: valid, step-ns, late-ns, lost, skipped and the
functions' .time) is summarised after the table.

Every line of a halsampler file is one servo period (1 ms); `overrun` lines
(lost samples) are dropped, with a warning. The first --skip-s seconds
(default 2: start-up, the servers connecting) are left out. For every
estimator, against the commanded speed (what sim_encoder was told, rev/s):

  rms      RMS of (estimate - command), rev/s
  max      largest |estimate - command|, rev/s
  p90      the 90th percentile of |estimate - command|, rev/s: the error without
           its tail (a userspace component's late wake-ups make the maximum)
  lag      the delay, ms, in whole servo periods (0..20), that minimises the RMS
           of (estimate(t) - command(t - lag))
  rms@lag  that RMS: the error left once the delay is taken out (noise + shape)
  noise    on the constant-speed encoders: the RMS about the estimate's own mean

`--json` prints the rows as JSON instead of a Markdown table (for
compare-rt.hal: an object with the rows, the ratios and the servo figures).
"""

import argparse
import json
import math
import sys

PERIOD_MS = 1.0

# Column layouts, recognised by the column count.
SIM_SPINDLE = {  # sim-spindle.hal: one encoder, 4 columns
    4: [("sine", 100, {"LinuxCNC encoder": 1, "ours (sslkf)": 2})],
}
COMPARE_ESTIMATORS = {
    "LinuxCNC encoder": 1,
    "ours sslkf": 2,
    "ours sdkf": 3,
    "ours m-method": 4,
    "ours sslkf:edges": 5,
}
# compare.hal: two files of three encoders, 6 columns each (command first), and
# two more: the first file edge-age.0's phase-ns and ticks, the second
# edge-age.4's edge-age-ns and ticks. Files of
# 15 columns (5 per encoder, no sslkf:edges) are from compare.hal before edge_age.
COMPARE = [
    [("sine", 100), ("sine", 1000), ("ramp", 100)],
    [("ramp", 1000), ("constant", 100), ("constant", 1000)],
]
# compare-rt.hal: the same encoders, 4 columns each (command, LinuxCNC's
# encoder, the realtime component's sslkf axis N and sslkf:edges axis N+6),
# 14 columns per file (the same two edge_age columns after them), and a third
# file of 18: encoder-estimator.0..11.valid, step-ns, late-ns, lost, skipped,
# encoder-estimator.update.time and encoder.capture-position.time.
COMPARE_RT_ESTIMATORS = {
    "LinuxCNC encoder": 1,
    "ours rt sslkf": 2,
    "ours rt sslkf:edges": 3,
}
RT_AXES = 12  # encoder-estimator.update's axes in compare-rt.hal
RT_CHANNELS = 6  # encoder.capture-position's channels
# step-time-rt.hal: one file of 12 columns, the same figures for 6 axes:
# encoder-estimator.0..5.valid, step-ns, late-ns, lost, skipped and the two .time.
STEP_TIME_AXES = 6


def quantile(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def tsc_mhz():
    """rtapi_get_clocks() is the TSC on x86 uspace: its rate, from /proc/cpuinfo (None if unknown)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("cpu MHz"):
                    return float(line.split(":")[1])
    except (OSError, ValueError):
        pass
    return None


def servo_figures(rows, axes=RT_AXES, channels=RT_CHANNELS):
    """compare-rt-2.samples or step-time-rt.samples (after --skip-s): the
    servo thread's figures; columns: axes valid bits, step-ns, late-ns, lost,
    skipped, encoder-estimator.update.time, encoder.capture-position.time."""
    n = len(rows)
    valid = [sum(1 for r in rows if r[j] == 1) / n for j in range(axes)]
    step = [r[axes] for r in rows]
    late = [r[axes + 1] for r in rows]
    ee_time = [r[axes + 4] for r in rows]
    enc_time = [r[axes + 5] for r in rows]
    mhz = tsc_mhz()
    f = {
        "samples": n,
        "valid_pct_min": 100.0 * min(valid),
        "valid_pct_per_axis": [100.0 * v for v in valid],
        "axes": axes,
        "channels": channels,
        "valid_all_pct": 100.0 * sum(1 for r in rows if all(r[j] == 1 for j in range(axes))) / n,
        "step_ns_p50": quantile(step, 0.5),
        "step_ns_p99": quantile(step, 0.99),
        "step_ns_max": max(step),
        "late_ns_p50": quantile(late, 0.5),
        "late_ns_p99": quantile(late, 0.99),
        "late_ns_max": max(late),
        "lost": int(rows[-1][axes + 2] - rows[0][axes + 2]),
        "skipped": int(rows[-1][axes + 3] - rows[0][axes + 3]),
        "update_time_p50": quantile(ee_time, 0.5),
        "update_time_p99": quantile(ee_time, 0.99),
        "capture_time_p50": quantile(enc_time, 0.5),
        "capture_time_p99": quantile(enc_time, 0.99),
        "tsc_mhz": mhz,
    }
    f["update_time_per_axis_p50"] = f["update_time_p50"] / axes
    f["capture_time_per_channel_p50"] = f["capture_time_p50"] / channels
    return f


def read(path):
    rows, overruns = [], 0
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            if line == "overrun":
                overruns += 1
                continue
            rows.append([float(x) for x in line.split()])
    if overruns:
        print(f"warning: {path}: {overruns} overrun line(s): samples were lost", file=sys.stderr)
    if not rows:
        sys.exit(f"{path}: no samples")
    return rows


def rms(xs):
    return math.sqrt(sum(x * x for x in xs) / len(xs)) if xs else float("nan")


def measure(cmd, est, profile):
    n = len(cmd)
    err = [e - c for e, c in zip(est, cmd)]
    best = None
    for lag in range(0, 21):
        r = rms([est[i] - cmd[i - lag] for i in range(20, n)])
        if best is None or r < best[1]:
            best = (lag, r)
    row = {
        "rms": rms(err),
        "max": max(abs(x) for x in err),
        "p90": sorted(abs(x) for x in err)[n * 9 // 10],
        "lag_ms": best[0] * PERIOD_MS,
        "rms_at_lag": best[1],
    }
    if profile == "constant":
        mean = sum(est) / n
        row["noise"] = rms([e - mean for e in est])
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", help="halsampler output files")
    ap.add_argument("--skip-s", type=float, default=2.0, help="seconds left out at the start (default 2)")
    ap.add_argument("--json", action="store_true", help="JSON rows instead of a table")
    a = ap.parse_args()

    skip = int(a.skip_s * 1000 / PERIOD_MS)
    tables = [read(p) for p in a.files]
    groups = []  # (profile, ppr, {estimator: column}, rows)
    if len(tables) == 1 and len(tables[0][0]) == 2 * STEP_TIME_AXES:
        servo = servo_figures(tables[0][skip:], STEP_TIME_AXES, RT_CHANNELS)
        if a.json:
            print(json.dumps({"servo": servo}, indent=1))
        else:
            print_servo(servo)
        return
    if len(tables) == 1 and len(tables[0][0]) in SIM_SPINDLE:
        rows = tables[0]
        for profile, ppr, est in SIM_SPINDLE[len(rows[0])]:
            groups.append((profile, ppr, est, [r[: 1 + max(est.values())] for r in rows], 0))
    elif len(tables) == 2 and all(len(t[0]) == 15 for t in tables):
        old = {k: v for k, v in COMPARE_ESTIMATORS.items() if v < 5}
        for t, layout in zip(tables, COMPARE):
            for k, (profile, ppr) in enumerate(layout):
                groups.append((profile, ppr, old, t, 5 * k))
    elif len(tables) == 2 and all(len(t[0]) == 20 for t in tables):
        for t, layout in zip(tables, COMPARE):
            for k, (profile, ppr) in enumerate(layout):
                groups.append((profile, ppr, COMPARE_ESTIMATORS, t, 6 * k))
    elif len(tables) in (2, 3) and all(len(t[0]) == 14 for t in tables[:2]) and (
        len(tables) == 2 or len(tables[2][0]) == 18
    ):
        for t, layout in zip(tables, COMPARE):
            for k, (profile, ppr) in enumerate(layout):
                groups.append((profile, ppr, COMPARE_RT_ESTIMATORS, t, 4 * k))
    else:
        sys.exit(
            "expected one sim-spindle.samples file (4 columns), the two compare-*.samples "
            "files (20 columns each) or compare-rt-*.samples (14, 14 and 18 columns); see the "
            "top of this script"
        )
    rt = len(tables[0][0]) == 14

    out = []
    for profile, ppr, estimators, rows, base in groups:
        rows = rows[skip:]
        if len(rows) < 1000:
            sys.exit(f"only {len(rows)} samples after --skip-s: record longer")
        cmd = [r[base] for r in rows]
        for name, col in estimators.items():
            est = [r[base + col] for r in rows]
            m = measure(cmd, est, profile)
            m.update({"profile": profile, "ppr": ppr, "estimator": name, "samples": len(rows)})
            out.append(m)

    if rt:
        report_rt(out, tables, skip, a.json)
        return
    if a.json:
        print(json.dumps(out, indent=1))
        return
    print_table(out)
    # The goal: ours against LinuxCNC's on the 100 ppr sine.
    sine = [m for m in out if m["profile"] == "sine" and m["ppr"] == 100]
    lcnc = next((m for m in sine if m["estimator"].startswith("LinuxCNC")), None)
    ours = next((m for m in sine if m["estimator"] == "ours sslkf"), None)
    if lcnc and ours:
        print()
        print(
            f"sine, 100 ppr: RMS error ours (sslkf) / LinuxCNC encoder = "
            f"{ours['rms']:.4f} / {lcnc['rms']:.4f} = {ours['rms'] / lcnc['rms']:.2f}"
        )
        # The same without the error's tail: the late wake-ups of a userspace
        # component on a loaded machine make the RMS, not the filter.
        print(
            f"sine, 100 ppr: p90 error ours (sslkf) / LinuxCNC encoder = "
            f"{ours['p90']:.4f} / {lcnc['p90']:.4f} = {ours['p90'] / lcnc['p90']:.2f}"
        )
    # sslkf:edges (edge times from edge_age) against LinuxCNC's, every profile.
    for m in out:
        if m["estimator"] != "ours sslkf:edges":
            continue
        ref = linuxcnc_row(out, m)
        print(
            f"{m['profile']}, {m['ppr']} ppr: RMS error ours (sslkf:edges) / LinuxCNC encoder = "
            f"{m['rms']:.4f} / {ref['rms']:.4f} = {m['rms'] / ref['rms']:.2f}"
        )

    # How the servo thread's capture falls against the fast thread (edge-age.0).
    if len(tables[0][0]) == 20:
        print_edge_age_phase(tables[0][skip:], 18, 19)


def print_edge_age_phase(rows, phase_col, tick_col):
    """edge-age.0's capture phase (ns after the fast tick it latched, column
    phase_col) and its fast-tick counter's steps per servo period (tick_col)."""
    phase = sorted(r[phase_col] / 1000.0 for r in rows)
    steps = {}
    for a_, b_ in zip(rows, rows[1:]):
        d = (int(b_[tick_col]) - int(a_[tick_col])) % 2**32
        steps[d] = steps.get(d, 0) + 1
    common = sorted(steps.items(), key=lambda kv: -kv[1])[:6]
    n = len(phase)
    print(
        f"edge_age: capture {phase[n // 100]:.0f} / {phase[n // 2]:.0f} / {phase[99 * n // 100]:.0f} µs "
        f"(p1 / p50 / p99) after the fast tick it latched, {100.0 * sum(p < 50 for p in phase) / n:.0f} % "
        f"within one fast period; fast ticks per servo period: "
        + ", ".join(f"{d}: {c}" for d, c in common)
    )


def linuxcnc_row(out, m):
    """The LinuxCNC encoder's row of m's profile and ppr."""
    return next(
        r for r in out
        if r["profile"] == m["profile"] and r["ppr"] == m["ppr"] and r["estimator"].startswith("LinuxCNC")
    )


def print_table(out):
    print("| profile | ppr | estimator | RMS error [rev/s] | max error [rev/s] | lag [ms] | RMS at lag [rev/s] | noise [rev/s] | p90 error [rev/s] |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for m in out:
        noise = f"{m['noise']:.4f}" if "noise" in m else "—"
        print(
            f"| {m['profile']} | {m['ppr']} | {m['estimator']} | {m['rms']:.4f} | {m['max']:.4f} "
            f"| {m['lag_ms']:.0f} | {m['rms_at_lag']:.4f} | {noise} | {m['p90']:.4f} |"
        )


def report_rt(out, tables, skip, as_json):
    """compare-rt.hal: the table, the RMS ratios to LinuxCNC's encoder for both
    realtime axes on every profile, edge_age's phase, and the servo figures."""
    ratios = []
    for m in out:
        if not m["estimator"].startswith("ours rt"):
            continue
        ref = linuxcnc_row(out, m)
        ratios.append({
            "profile": m["profile"], "ppr": m["ppr"], "estimator": m["estimator"],
            "rms": m["rms"], "lcnc_rms": ref["rms"], "ratio": m["rms"] / ref["rms"],
        })
    servo = servo_figures(tables[2][skip:]) if len(tables) == 3 else None
    if as_json:
        print(json.dumps({"rows": out, "ratios": ratios, "servo": servo}, indent=1))
        return
    print_table(out)
    print()
    for q in ratios:
        print(
            f"{q['profile']}, {q['ppr']} ppr: RMS error {q['estimator']} / LinuxCNC encoder = "
            f"{q['rms']:.4f} / {q['lcnc_rms']:.4f} = {q['ratio']:.2f}"
        )
    print_edge_age_phase(tables[0][skip:], 12, 13)
    if servo is not None:
        print_servo(servo)


def print_servo(f):
    """The servo thread's figures of compare-rt-2.samples or step-time-rt.samples."""
    axes, channels = f["axes"], f["channels"]
    print(
        f"servo thread, {f['samples']} ticks: valid {f['valid_pct_min']:.2f} % of the ticks on the worst "
        f"of {axes} axes, all {axes} valid on {f['valid_all_pct']:.2f} %; lost {f['lost']}, "
        f"skipped {f['skipped']}; late-ns p50 {f['late_ns_p50'] / 1000:.1f} µs, p99 {f['late_ns_p99'] / 1000:.1f} µs"
    )
    print(
        f"step-ns ({axes} axes, one call): p50 {f['step_ns_p50'] / 1000:.2f} µs, "
        f"p99 {f['step_ns_p99'] / 1000:.2f} µs, max {f['step_ns_max'] / 1000:.1f} µs"
    )
    mhz = f["tsc_mhz"]
    ns = (lambda c: f" ({c * 1000.0 / mhz:.0f} ns)") if mhz else (lambda c: "")
    print(
        f".time (clocks{f', TSC {mhz:.0f} MHz' if mhz else ''}), median: encoder-estimator.update "
        f"{f['update_time_p50']:.0f}{ns(f['update_time_p50'])} for {axes} axes = "
        f"{f['update_time_per_axis_p50']:.0f}{ns(f['update_time_per_axis_p50'])} per axis; "
        f"encoder.capture-position {f['capture_time_p50']:.0f}{ns(f['capture_time_p50'])} for "
        f"{channels} channels = {f['capture_time_per_channel_p50']:.0f}"
        f"{ns(f['capture_time_per_channel_p50'])} per channel; per axis / per channel = "
        f"{f['update_time_per_axis_p50'] / f['capture_time_per_channel_p50']:.2f}"
    )


if __name__ == "__main__":
    main()
