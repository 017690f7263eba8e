#!/usr/bin/env bash
# Checks the realtime component encoder_estimator (issue 36) in halrun, as
# root (it installs the module and creates a user): builds and installs it
# with build-rt.sh against LIBDIR, then as an ordinary user (rtapi_app refuses
# root) in a private mount and IPC namespace (own /tmp and /dev/shm, as
# linuxcnc/tests/halrun.rs does):
#   1. examples/linuxcnc/sim-spindle-rt.hal: every pin listed; velocity
#      against the commanded sine: RMS < 0.05 rev/s, |mean| < 0.01, valid
#      >= 95 % of the samples (compare.py's figures are printed);
#   2. bad modparams fail loadrt with one line naming them;
#   3. unloadrt while the thread runs, then loadrt again, at another period;
#   4. examples/linuxcnc/compare-rt.hal with a busy loop on every core (the
#      load of issue 36's goals): RMS velocity error against the commanded
#      speed, as a ratio to LinuxCNC's `encoder`, on the six profiles (sine,
#      ramp, constant at 100 and 1000 ppr), one filter spec each: `sslkf`
#      <= 0.9 and `sslkf:edges` <= 0.5 on every profile, `valid` on >= 99.9 %
#      of the ticks after the first 2 s.
#
#   sudo linuxcnc/hal/test-rt.sh [--static] [LIBDIR]     (default: target/release)
set -euo pipefail
# One HAL session on the machine at a time (halrun refuses to start beside
# another rtapi_app, even in another namespace): the lock the project's
# real-time test suites take (tests/util.rs, linuxcnc/tests/halrun.rs).
exec 9>"${TMPDIR:-/tmp}/encoder-estimator-rt-tests.lock"
flock 9
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
static=()
if [ "${1:-}" = "--static" ]; then static=(--static); shift; fi
libdir="${1:-$root/target/release}"
OUT_DIR=/tmp "$here/build-rt.sh" --install "${static[@]}" "$libdir" >/dev/null
# compare-rt.hal also loads edge_age (.ci/linuxcnc installs it too).
(cd /tmp && halcompile --install "$here/edge_age.comp" >/dev/null)
user="eert$$"
dir="/var/tmp/encoder-estimator-rt-test-$user"
useradd --create-home --shell /bin/sh "$user"
hogs=()
cleanup() {
    for pid in "${hogs[@]}"; do kill "$pid" 2>/dev/null || true; done
    userdel -r "$user" 2>/dev/null || true; rm -rf "$dir"
}
trap cleanup EXIT
mkdir -p "$dir"
cp "$root/examples/linuxcnc/sim-spindle-rt.hal" "$root/examples/linuxcnc/compare-rt.hal" \
    "$root/examples/linuxcnc/compare.py" "$dir/"
as_user() {
    timeout --kill-after=5 60 unshare --mount --ipc --propagation private sh -c \
        "mount -t tmpfs -o mode=1777 tmpfs /tmp && mount -t tmpfs -o mode=1777 tmpfs /dev/shm && \
         exec runuser -u $user -- env -i HOME=/home/$user USER=$user LOGNAME=$user PATH=/usr/bin:/bin sh -c 'cd $dir && $1'"
}
fail() { echo "test-rt: FAIL: $*" >&2; exit 1; }

# 1. the example
chown -R "$user" "$dir"
out="$(as_user 'halrun -f sim-spindle-rt.hal' 2>&1)" || fail "sim-spindle-rt.hal: $out"
for pin in 0.counts 0.expected-accel 0.edge-age-ns 0.position 0.velocity 0.acceleration 0.status 0.valid step-ns; do
    grep -q "encoder-estimator\.$pin\b" <<<"$out" || fail "no pin encoder-estimator.$pin in: $out"
done
as_user 'python3 compare.py sim-spindle-rt.samples'
python3 - "$dir/sim-spindle-rt.samples" <<'PY' || fail "sim-spindle-rt.samples"
import math, sys
rows = [l.split() for l in open(sys.argv[1]) if len(l.split()) == 4][2000:]
err = [float(r[2]) - float(r[0]) for r in rows]
valid = sum(1 for r in rows if r[3] == "1") / len(rows)
rms = math.sqrt(sum(e * e for e in err) / len(err)); mean = sum(err) / len(err)
print(f"test-rt: sine 100 ppr: RMS {rms:.4f} rev/s, mean {mean:+.5f}, valid {100 * valid:.1f} % of {len(rows)}")
sys.exit(0 if rms < 0.05 and abs(mean) < 0.01 and valid >= 0.95 else 1)
PY

# 2. bad modparams: loadrt fails, one line of ours names the parameter
for case in "count|count=0 counts_per_rev=400" "counts_per_rev|count=1" \
            "counts_per_rev|count=2 counts_per_rev=400,x" \
            "position_scale|count=1 counts_per_rev=400 position_scale=0" \
            "filter|count=2 counts_per_rev=400 filter=sslkf:p0=50,w=50,phi=40,bogus" \
            "filter|count=1 counts_per_rev=400 filter=sdkf,sdkf"; do
    param="${case%%|*}"; args="${case#*|}"
    printf 'loadrt threads name1=servo-thread period1=1000000\nloadrt encoder_estimator %s\n' "$args" >"$dir/bad.hal"
    chown "$user" "$dir/bad.hal"
    if out="$(as_user 'halrun -f bad.hal' 2>&1)"; then fail "loadrt $args succeeded"; fi
    n="$(grep -c "^encoder_estimator: $param=" <<<"$out" || true)"
    [ "$n" = 1 ] || fail "loadrt $args: expected one line naming $param, got: $out"
done
echo "test-rt: bad modparams refused, one line each"

# 3. unload while running, load again at another period
cat >"$dir/unload.hal" <<'HAL'
loadrt threads name1=servo-thread period1=500000
loadrt encoder_estimator count=6 counts_per_rev=400
addf encoder-estimator.update servo-thread
start
loadusr -w sleep 0.3
getp encoder-estimator.0.valid
unloadrt encoder_estimator
loadrt encoder_estimator count=2 counts_per_rev=400 period_ns=500000
addf encoder-estimator.update servo-thread
loadusr -w sleep 0.3
getp encoder-estimator.1.valid
HAL
chown "$user" "$dir/unload.hal"
out="$(as_user 'halrun -f unload.hal' 2>&1)" || fail "unload.hal: $out"
[ "$(grep -c '^TRUE$' <<<"$out")" = 2 ] || fail "unload.hal: $out"
echo "test-rt: unloadrt while running and loadrt again: ok"

# 4. the comparison under load: a busy loop on every core for the session.
# The goals are for a servo thread that keeps its ticks beside the loops; a
# session that lost more than 2 % of them (the machine busier than that:
# other builds, a noisy neighbour) measures the overload, not the filter, and
# is run again, at most three times; the check fails if none kept its ticks.
compare_under_load() {
    for _ in $(seq "$(nproc)"); do
        ( while :; do :; done ) &
        hogs+=("$!")
    done
    chown -R "$user" "$dir"
    local out
    out="$(as_user 'halrun -f compare-rt.hal' 2>&1)" || fail "compare-rt.hal: $out"
    for pid in "${hogs[@]}"; do kill "$pid" 2>/dev/null || true; done
    hogs=()
    as_user 'python3 compare.py --json compare-rt-0.samples compare-rt-1.samples compare-rt-2.samples' \
        >"$dir/compare-rt.json" || fail "compare.py on compare-rt.hal's samples"
    python3 - "$dir/compare-rt.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
s = r["servo"]
print(f"test-rt: under load: valid {s['valid_pct_min']:.2f} % of {s['samples']} ticks (worst axis), "
      f"lost {s['lost']}, step-ns p50 {s['step_ns_p50']:.0f} p99 {s['step_ns_p99']:.0f}")
if s["lost"] > 0.02 * s["samples"]:
    print(f"test-rt: under load: the servo thread lost {s['lost']} ticks, over 2 %: the machine is busier than the goals' load")
    sys.exit(3)
bad = []
for q in r["ratios"]:
    edges = "edges" in q["estimator"]
    bound = 0.5 if edges else 0.9
    ok = q["ratio"] <= bound
    print(f"test-rt: under load: {q['profile']} {q['ppr']} ppr {q['estimator']}: RMS {q['rms']:.4f} "
          f"/ LinuxCNC {q['lcnc_rms']:.4f} = {q['ratio']:.2f} (<= {bound}: {'ok' if ok else 'NO'})")
    bad += [] if ok else [q]
if len(r["ratios"]) != 12:
    bad.append(f"{len(r['ratios'])} ratios, expected 12")
if s["valid_pct_min"] < 99.9:
    bad.append("valid")
# A servo tick over two periods late is rtapi_app stalled, and when the fast
# thread stalls with it, so does its simulated encoder: the shaft stops for
# those milliseconds while the commanded speed, the reference, does not. A filter
# with memory then shows that stop for tens of milliseconds after it
# (docs/linuxcnc.md). Such a session that misses a bound measured the
# stall, not the filter: it is run again, as an overloaded one is; a session
# that misses a bound without a stall fails at once.
if bad and s["late_ns_max"] > 2 * 1_000_000:
    print(f"test-rt: under load: the servo thread woke {s['late_ns_max'] / 1e6:.1f} ms late once: rtapi_app stalled")
    sys.exit(3)
sys.exit(1 if bad else 0)
PY
}
for attempt in 1 2 3; do
    rc=0; compare_under_load || rc=$?
    [ "$rc" = 0 ] && break
    [ "$rc" = 3 ] || fail "compare-rt.hal under load: a goal above does not hold"
    [ "$attempt" = 3 ] && fail "compare-rt.hal under load: three sessions lost over 2 % of their ticks or stalled"
done
echo "test-rt: compare-rt.hal under load: ok"
echo "test-rt: ok"
