component encoder_estimator "Encoder speed estimation in a HAL thread, on encoder-estimator's in-process processor";

description """
The realtime version of *encoder-estimator-hal*: the server's per-frame logic
(libencoder_estimator's in-process processor, docs/c-api.md) called inside a HAL
thread, one batched call for every axis, no IPC, no server process. The estimate
of this tick's counts is on the pins in this tick.

  loadrt encoder_estimator count=2 counts_per_rev=400,4000 filter=sslkf:p0=50,w=50,phi=40,sdkf
  addf encoder-estimator.update servo-thread

Per axis N (0 to count-1; made by the component itself, so not in the PINS
list below), with the units and meanings of encoder-estimator-hal's ee.N.*
(docs/linuxcnc.md):

  encoder-estimator.N.counts          s32 in   the raw accumulated count (encoder.N.rawcounts, hm2 ...rawcounts)
  encoder-estimator.N.expected-accel  float in expected acceleration, user units/s^2 (0: unknown)
  encoder-estimator.N.edge-age-ns     u32 in   ns from the last edge to the sample (edge_age's edge-age-ns), 0xFFFFFFFF unknown
  encoder-estimator.N.position        float out filtered position, user units (counts / position_scale)
  encoder-estimator.N.velocity        float out user units/s
  encoder-estimator.N.acceleration    float out user units/s^2
  encoder-estimator.N.status          u32 out  the axis status bits (docs/wire-format.md)
  encoder-estimator.N.valid           bit out  no STALE, COUNT_JUMP, SATURATED or REINIT bit, frame not rejected

*count* axes (1 to 64, default 1). *counts_per_rev* (required: counts per turn
after decoding, 4 x ppr for quadrature) and *position_scale* (counts per user
unit, default counts_per_rev: revolutions and rev/s) take one value for every
axis or one per axis, comma-separated. *filter* takes the server's filter
specs (docs/filters.md), one for every axis or one per axis, default
sslkf:p0=50,w=50,phi=40 (encoder-estimator-hal's). The specs contain commas
themselves, and *filter* is one string parameter (HAL does not split it):
as in `encoder-estimator evaluate --filters`, a comma starts the next axis's
spec unless the item after it is a key=value or the bare `edges`, so
`filter=sslkf:p0=50,w=50,phi=40,sdkf,sslkf:edges` is three specs. A `|`
also separates two axes' specs (`filter=sslkf:p0=50,w=50|sdkf`).

The period is the thread's. The frame's sequence number is the number of the
thread's periods since the first tick (from the tick's due time, the thread's
own deadline in uspace), plus the whole periods the call comes late: an
overrun, a tick a period or more late, is a gap, and the filters predict
through the missing periods as the server does (*lost* counts them; valid
stays true). The ticks of a thread catching up after an overrun fall in a
period already sampled: they are skipped (*skipped*) and the pins keep their
values.

Why C and halcompile rather than a Rust cdylib exporting the rtapi entry points:
rtapi_app loads a module by its rtapi_app_main/rtapi_app_exit, its
.rtapi_export section and its modparam symbols (rtapi_info_*), all
produced by halcompile's and rtapi.h's macros; a Rust cdylib would have to
reproduce those by hand, for each LinuxCNC version, with no bindgen. The C
component is a thin shell: every decision (gaps, wraps, count jumps, flags) is
the library's own, the same code as `serve`.
""";

notes """
The module is linked against libencoder_estimator.so (build-rt.sh, with an
rpath to the library's directory, or an installed /usr/lib copy).

The processor's filters are designed for the thread's period, which is known
only when the function first runs. rtapi_app_main designs them for
*period_ns* (default 1000000, the usual servo period; this also checks every
modparam, so that a bad one fails loadrt: give the thread's period when a
filter is valid only at it, a `pll` for a fast thread say); if the thread has
another period, a helper thread of the module
(not the realtime one) designs them for that period at the first tick, and
the axes are not valid until it has (a few milliseconds). The function itself
never allocates and makes no system call.

The processor holds the axes sorted by filter spec and counts per turn (the
pins keep their numbers): axes with the same spec and encoder are one filter
bank in the library, and adjacent they are stepped in place, without a gather
and a scatter per call; the estimates are the same in any order. The
function reads rtapi_get_clocks() (the TSC on x86) at its start and its end
and no other clock: step-ns is their difference in ns (by the rate measured
against rtapi_get_time() over 10 ms at loadrt), and the time the lateness is
taken from is the first, mapped to rtapi_get_time()'s by an anchor the helper
thread refreshes whenever it wakes (at least every 50 ms; rtapi_get_time()
itself when the anchor is over a second away).
""";

pin out u32 step_ns "ns spent in the last call of update (rtapi_get_clocks before and after, in ns by the rate measured at loadrt)";
pin out u32 lost "Periods predicted through since start (the calls a period or more late)";
pin out s32 late_ns "How late the last call came after its tick's due time, ns (uspace: from the thread's deadline; 0 where unknown)";
pin out u32 skipped "Ticks skipped because they fell in a period already sampled (a thread catching up)";

function update "Step every axis: read the pins, one ee_processor_step, write the pins";
option singleton yes;
option extra_setup yes;
option extra_cleanup yes;
license "GPL";
author "encoder-estimator";
/* Before the pin macros (a pin `lost` would rename EE_LoopStats.lost). */
include <encoder_estimator.h>;
include <pthread.h>;
include <time.h>;
include <stdlib.h>;
include <string.h>;
include <math.h>;
;;


#define EE_MAX_AXES 64
#define EE_DEFAULT_FILTER "sslkf:p0=50,w=50,phi=40"
#define EE_FIRST_PERIOD_NS 1000000L /* the processor rtapi_app_main designs */
#define EE_SPEC_MAX 192
#define EE_INVALID_AXIS (EE_AXIS_STALE | EE_AXIS_COUNT_JUMP | EE_AXIS_SATURATED | EE_AXIS_REINIT)
#define EE_INVALID_FRAME (EE_FRAME_STALE | EE_FRAME_REJECTED)

static int count = 1;
RTAPI_MP_INT(count, "number of axes, 1 to 64");
static char *filter = EE_DEFAULT_FILTER;
RTAPI_MP_STRING(filter, "filter spec(s), one for all axes or one per axis (see the description)");
static char *counts_per_rev = "";
RTAPI_MP_STRING(counts_per_rev, "counts per revolution after decoding, one or one per axis");
static int period_ns = EE_FIRST_PERIOD_NS;
RTAPI_MP_INT(period_ns, "the period (ns) loadrt designs the filters for, default 1000000; the first tick redesigns them for the thread's if it differs");
static char *position_scale = "";
RTAPI_MP_STRING(position_scale, "counts per user unit, one or one per axis (default counts_per_rev)");

/* What the function needs of one axis, in the processor's axis order
   (`wire_axis`): its pins and its scale, side by side. */
struct ee_axis_pins {
    hal_s32_t *counts;
    hal_float_t *expected_accel;
    hal_u32_t *edge_age_ns;
    hal_float_t *position;
    hal_float_t *velocity;
    hal_float_t *acceleration;
    hal_u32_t *status;
    hal_bit_t *valid;
    double units_per_rad;                       /* counts_per_rev / (2 pi position_scale) */
};

static struct ee_axis_pins *axis_pins;          /* hal_malloc'd (HAL wants pin pointers in its memory), count of them, by processor axis */
static double units_per_rad[EE_MAX_AXES];       /* by user axis (the pins' N) */
static unsigned axis_cpr[EE_MAX_AXES];
static char axis_filter[EE_MAX_AXES][EE_SPEC_MAX];
/* The processor's axis k is the user's axis wire_user[k]: the axes sorted
   (stably) by filter spec and counts per turn, so that the axes the library
   puts in one filter bank (same spec, same encoder) are adjacent and each
   bank steps its part of the frame in place, with no gather or scatter.
   Each axis's estimate is the same in any order (the banks' lanes are
   independent). */
static int wire_user[EE_MAX_AXES];
static char toml_text[EE_MAX_AXES * (EE_SPEC_MAX + 160) + 256];
/* rtapi time from rtapi_get_clocks() (the TSC on x86 uspace), so that the
   function reads the clock once at its start and once at its end, both
   cheap, instead of rtapi_get_time() (clock_gettime through the vDSO: ~80
   TSC clocks warm, 210-240 in a HAL thread here): time = t + (clocks - c) *
   ns_per_clock. The helper thread writes a fresh anchor every time it wakes
   (2 or 50 ms) into the slot the function is not reading, then publishes
   it (clock_gen: the slot in use is clock_gen & 1); the rate is measured
   from the first anchor, over ever longer. A read that sees clock_gen
   change under it, or an anchor over a second away (a starved helper), reads
   rtapi_get_time() instead. The error is the rate's over at most the time
   since the anchor: a CLOCK_MONOTONIC slewed by NTP at its most, 500 ppm,
   against the average rate, is 25 us over 50 ms, far inside the period the
   function rounds `late` to. The helper and the function may run on
   different CPUs: this takes the TSC to be one clock on all of them, as
   Linux does when its clocksource is `tsc` (constant_tsc, nonstop_tsc;
   this VM's). */
struct ee_clock_anchor {
    rtapi_s64 t;                                /* rtapi_get_time() ... */
    long long c;                                /* ... at this rtapi_get_clocks() */
    double ns_per_clock;
};
static struct ee_clock_anchor clock_anchor[2];
static unsigned clock_gen;
static struct ee_clock_anchor clock_first;      /* helper only: the first anchor */
static double ns_per_clock;                     /* step-ns: the rate over 10 ms at loadrt */
#define EE_ANCHOR_MAX_NS 1000000000.0
static void publish_anchor(void);

/* Used by the function only. */
static EE_Processor *cur;                       /* the processor stepped */
static long cur_period;                         /* the period it was designed for, ns */
static EE_SampleHeader sample_header;           /* abi_version, axis_count set at loadrt */
static EE_AxisSample samples[EE_MAX_AXES];      /* reserved: 0 */
static EE_AxisEstimate est[EE_MAX_AXES];
static int started;                             /* 2: last_due, base and last_seq hold */
static rtapi_s64 last_due;                      /* the last tick's due time, rtapi time (CLOCK_MONOTONIC ns) */
static rtapi_u64 base;                          /* the thread's periods since the first tick, by due times */
static rtapi_u64 last_seq;
static int said_error;

/* Handover between the function and the helper thread (atomics, no lock). */
static EE_Processor *ready_proc;                /* helper -> function: designed for ready_period */
static long ready_period;
static long wanted_period;                      /* function -> helper: the thread's period */
static EE_Processor *retired_proc;              /* function -> helper: to free */
static int helper_stop;
static int ran;                                 /* the function has run at least once */
static int stop_req, stop_ack;                  /* rtapi_app_exit -> function -> rtapi_app_exit */
static int helper_running;
static pthread_t helper;

static int build_toml(long design_ns, const int *order) {
    size_t n = 0;
    int i, w;
    w = rtapi_snprintf(toml_text, sizeof(toml_text),
        "# encoder_estimator (HAL realtime component), thread period %ld ns\nperiod_us = %.3f\n",
        design_ns, (double)design_ns / 1000.0);
    if (w < 0 || (size_t)w >= sizeof(toml_text)) return -1;
    n = (size_t)w;
    for (i = 0; i < count; i++) {
        int u = order ? order[i] : i;
        w = rtapi_snprintf(toml_text + n, sizeof(toml_text) - n,
            "\n[[axis]]\nname = \"encoder-estimator.%d\"\ncounts_per_rev = %u\n"
            "omega_max_rpm = 6000.0\naccel_max = 50000.0\nfilter = \"%s\"\n",
            u, axis_cpr[u], axis_filter[u]);
        if (w < 0 || (size_t)w >= sizeof(toml_text) - n) return -1;
        n += (size_t)w;
    }
    return 0;
}

/* The processor for design_ns, its axes in wire_user's order. A refused
   configuration is said as the user's order names it (the axis's number in
   the error is its N): then it is designed once more in that order. */
static int create_for(long design_ns, EE_Processor **out) {
    int st, i, sorted = 0;
    for (i = 0; i < count; i++) sorted |= wire_user[i] != i;
    if (build_toml(design_ns, wire_user) != 0) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: configuration too long\n");
        return EE_ERR_CONFIG;
    }
    st = ee_processor_create_toml(toml_text, "encoder_estimator modparams", out);
    if (st != EE_OK && sorted && build_toml(design_ns, NULL) == 0) {
        EE_Processor *p = NULL;
        int again = ee_processor_create_toml(toml_text, "encoder_estimator modparams", &p);
        if (again == EE_OK) ee_processor_free(p); /* not expected: the same axes */
        else st = again;
    }
    if (st != EE_OK)
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=%s counts_per_rev=%s at period %ld ns: %s\n",
                        filter, counts_per_rev, design_ns, ee_last_error_message());
    return st;
}

/* Not realtime: designs the filters for the thread's period when it is not
   the one rtapi_app_main designed for, and frees what the function retired. */
static void *helper_main(void *arg) {
    long failed = 0;
    struct timespec ts = {0, 2000000};
    (void)arg;
    while (!__atomic_load_n(&helper_stop, __ATOMIC_ACQUIRE)) {
        EE_Processor *r = __atomic_exchange_n(&retired_proc, NULL, __ATOMIC_ACQ_REL);
        long want = __atomic_load_n(&wanted_period, __ATOMIC_ACQUIRE);
        if (r) ee_processor_free(r);
        publish_anchor();
        if (want > 0 && want != failed && !__atomic_load_n(&ready_proc, __ATOMIC_ACQUIRE)) {
            EE_Processor *p = NULL;
            if (create_for(want, &p) == EE_OK) {
                __atomic_store_n(&ready_period, want, __ATOMIC_RELAXED);
                __atomic_store_n(&ready_proc, p, __ATOMIC_RELEASE);
                rtapi_print_msg(RTAPI_MSG_INFO, "encoder_estimator: filters designed for the thread's period, %ld ns\n", want);
            } else {
                failed = want; /* said once; the axes stay invalid */
            }
            __atomic_compare_exchange_n(&wanted_period, &want, 0, 0, __ATOMIC_ACQ_REL, __ATOMIC_RELAXED);
        }
        /* 2 ms until the function has run and while a design is wanted or
           waits to be taken; then 50 ms (a later addf to another thread). */
        ts.tv_nsec = (!__atomic_load_n(&ran, __ATOMIC_ACQUIRE)
                      || __atomic_load_n(&wanted_period, __ATOMIC_ACQUIRE)
                      || __atomic_load_n(&ready_proc, __ATOMIC_ACQUIRE)) ? 2000000 : 50000000;
        nanosleep(&ts, NULL);
    }
    return NULL;
}

/* Splits a comma list into exactly count values (one value: all axes). */
static int split_list(const char *name, const char *text, char out[][32]) {
    int n = 0;
    const char *p = text;
    while (*p) {
        const char *e = strchr(p, ',');
        size_t len = e ? (size_t)(e - p) : strlen(p);
        if (n >= count || len == 0 || len >= 32) {
            rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: %s=%s: one value, or %d comma-separated values (one per axis)\n",
                            name, text, count);
            return -EINVAL;
        }
        memcpy(out[n], p, len);
        out[n][len] = 0;
        n++;
        p = e ? e + 1 : p + len;
        if (e && !*p) n = count + 1; /* trailing comma */
    }
    if (n == 1) {
        int i;
        for (i = 1; i < count; i++) strcpy(out[i], out[0]);
        n = count;
    }
    if (n != count) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: %s=%s: one value, or %d comma-separated values (one per axis)\n",
                        name, text, count);
        return -EINVAL;
    }
    return 0;
}

/* An item after a comma continues the spec before it when it is key=value or `edges`. */
static int continues_spec(const char *item, size_t len) {
    const char *eq = memchr(item, '=', len);
    const char *colon = memchr(item, ':', len);
    if (len == 5 && memcmp(item, "edges", 5) == 0) return 1;
    return eq && (!colon || eq < colon);
}

static int split_filters(void) {
    int n = 0;
    const char *p = filter;
    if (!filter || !*filter) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=: empty (default " EE_DEFAULT_FILTER ")\n");
        return -EINVAL;
    }
    for (p = filter; *p; p++) {
        if (*p == '"' || *p == '\\' || (unsigned char)*p < 0x20) {
            rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=%s: a quote, backslash or control character\n", filter);
            return -EINVAL;
        }
    }
    p = filter;
    while (*p) {
        /* one item: up to the next ',' or '|' */
        size_t len = strcspn(p, ",|");
        char sep = p[len];
        int cont = n > 0 && p != filter && p[-1] == ',' && continues_spec(p, len);
        if (len == 0) {
            rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=%s: an empty spec\n", filter);
            return -EINVAL;
        }
        if (cont) {
            size_t have = strlen(axis_filter[n - 1]);
            if (have + 1 + len >= EE_SPEC_MAX) goto too_long;
            axis_filter[n - 1][have] = ',';
            memcpy(axis_filter[n - 1] + have + 1, p, len);
            axis_filter[n - 1][have + 1 + len] = 0;
        } else {
            if (n >= count) {
                rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=%s: more specs than count=%d axes\n", filter, count);
                return -EINVAL;
            }
            if (len >= EE_SPEC_MAX) goto too_long;
            memcpy(axis_filter[n], p, len);
            axis_filter[n][len] = 0;
            n++;
        }
        p += len;
        if (sep) {
            p++;
            if (!*p) {
                rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=%s: ends with a separator\n", filter);
                return -EINVAL;
            }
        }
    }
    if (n == 1) {
        int i;
        for (i = 1; i < count; i++) strcpy(axis_filter[i], axis_filter[0]);
        n = count;
    }
    if (n != count) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=%s: %d specs for count=%d axes (one, or one per axis)\n",
                        filter, n, count);
        return -EINVAL;
    }
    return 0;
too_long:
    rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: filter=%s: a spec longer than %d characters\n", filter, EE_SPEC_MAX - 1);
    return -EINVAL;
}

static int parse_modparams(void) {
    static char cpr_items[EE_MAX_AXES][32], scale_items[EE_MAX_AXES][32];
    int i, r;
    if (count < 1 || count > EE_MAX_AXES) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: count=%d: 1 to %d axes\n", count, EE_MAX_AXES);
        return -EINVAL;
    }
    if (!counts_per_rev || !*counts_per_rev) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: counts_per_rev= is required: counts per revolution after decoding (4 x ppr for quadrature)\n");
        return -EINVAL;
    }
    if ((r = split_list("counts_per_rev", counts_per_rev, cpr_items)) != 0) return r;
    for (i = 0; i < count; i++) {
        char *end;
        unsigned long v = strtoul(cpr_items[i], &end, 10);
        if (*end || end == cpr_items[i] || cpr_items[i][0] == '-' || v < 4 || v > 0x7fffffffUL) {
            rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: counts_per_rev=%s: `%s` is not a whole number of at least 4\n",
                            counts_per_rev, cpr_items[i]);
            return -EINVAL;
        }
        axis_cpr[i] = (unsigned)v;
    }
    if (position_scale && *position_scale) {
        if ((r = split_list("position_scale", position_scale, scale_items)) != 0) return r;
    } else {
        for (i = 0; i < count; i++) rtapi_snprintf(scale_items[i], 32, "%u", axis_cpr[i]);
    }
    for (i = 0; i < count; i++) {
        char *end;
        double s = strtod(scale_items[i], &end);
        if (*end || end == scale_items[i] || !isfinite(s) || s == 0.0) {
            rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: position_scale=%s: `%s` is not a finite, non-zero number\n",
                            position_scale, scale_items[i]);
            return -EINVAL;
        }
        units_per_rad[i] = (double)axis_cpr[i] / (2.0 * M_PI * s);
    }
    return split_filters();
}

/* wire_user: the axes stably sorted by (filter spec, counts per turn). */
static void order_axes(void) {
    int i, j;
    for (i = 0; i < count; i++) {
        int u = i;
        for (j = i; j > 0; j--) {
            int v = wire_user[j - 1], c = strcmp(axis_filter[v], axis_filter[u]);
            if (c < 0 || (c == 0 && axis_cpr[v] <= axis_cpr[u])) break;
            wire_user[j] = v;
        }
        wire_user[j] = u;
    }
}

/* ns per rtapi_get_clocks() tick (the TSC on x86 uspace, rtapi_get_time's
   ns elsewhere): both clocks over 10 ms, each end the clocks reading with the
   tightest pair of rtapi_get_time around it out of five. */
static void clock_pair(rtapi_s64 *t, long long *c) {
    rtapi_s64 best = -1;
    int i;
    for (i = 0; i < 5; i++) {
        rtapi_s64 a = rtapi_get_time();
        long long k = rtapi_get_clocks();
        rtapi_s64 b = rtapi_get_time();
        if (best < 0 || b - a < best) {
            best = b - a;
            *t = a + (b - a) / 2;
            *c = k;
        }
    }
}

/* A new anchor from the helper: the rate over the time since the first. */
static void publish_anchor(void) {
    struct ee_clock_anchor a;
    struct ee_clock_anchor *slot;
    unsigned g = __atomic_load_n(&clock_gen, __ATOMIC_RELAXED);
    clock_pair(&a.t, &a.c);
    a.ns_per_clock = a.c > clock_first.c && a.t > clock_first.t
        ? (double)(a.t - clock_first.t) / (double)(a.c - clock_first.c)
        : clock_anchor[g & 1].ns_per_clock;
    slot = &clock_anchor[(g + 1) & 1];
    __atomic_store(&slot->t, &a.t, __ATOMIC_RELAXED);
    __atomic_store(&slot->c, &a.c, __ATOMIC_RELAXED);
    __atomic_store(&slot->ns_per_clock, &a.ns_per_clock, __ATOMIC_RELAXED);
    __atomic_store_n(&clock_gen, g + 1, __ATOMIC_RELEASE);
}

/* At loadrt: the first anchor, and the rate over 10 ms. */
static void start_clock(void) {
    struct timespec ts = {0, 10000000};
    clock_pair(&clock_first.t, &clock_first.c);
    clock_first.ns_per_clock = 1.0;
    clock_anchor[0] = clock_first;
    clock_anchor[1] = clock_first;
    clock_gen = 0;
    nanosleep(&ts, NULL);
    publish_anchor();
    ns_per_clock = clock_anchor[clock_gen & 1].ns_per_clock;
}

/* The anchor the function reads (a seqlock read that never waits: 0 if
   the helper published meanwhile). */
static inline int read_anchor(struct ee_clock_anchor *a) {
    unsigned g = __atomic_load_n(&clock_gen, __ATOMIC_ACQUIRE);
    const struct ee_clock_anchor *slot = &clock_anchor[g & 1];
    __atomic_load(&slot->t, &a->t, __ATOMIC_RELAXED);
    __atomic_load(&slot->c, &a->c, __ATOMIC_RELAXED);
    __atomic_load(&slot->ns_per_clock, &a->ns_per_clock, __ATOMIC_RELAXED);
    __atomic_thread_fence(__ATOMIC_ACQUIRE);
    return __atomic_load_n(&clock_gen, __ATOMIC_RELAXED) == g;
}

/* rtapi_get_time() at rtapi_get_clocks() = clocks, from the anchor. */
static inline rtapi_s64 time_at(long long clocks, const struct ee_clock_anchor *a, int fresh) {
    double ns = (double)(clocks - a->c) * a->ns_per_clock;
    return fresh && ns > -EE_ANCHOR_MAX_NS && ns < EE_ANCHOR_MAX_NS ? a->t + (rtapi_s64)ns : rtapi_get_time();
}

/* step-ns of a call that began at rtapi_get_clocks() = start. */
static inline rtapi_u32 step_time(long long start) {
    double ns = (double)(rtapi_get_clocks() - start) * ns_per_clock;
    return ns <= 0.0 ? 0 : ns >= 4294967295.0 ? 0xffffffffu : (rtapi_u32)ns;
}

EXTRA_SETUP() {
    int i, k, r;
    (void)extra_arg;
    /* A module dlopen'd again need not get fresh statics (if rtapi_app's dlclose
       did not unload it): start from a clean state. */
    cur = NULL; ready_proc = NULL; retired_proc = NULL; wanted_period = 0;
    helper_stop = 0; helper_running = 0; ran = 0; stop_req = 0; stop_ack = 0;
    started = 0; said_error = 0;
    if ((r = parse_modparams()) != 0) return r;
    if (period_ns < 10000 || period_ns > 1000000000) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: period_ns=%d: 10000 to 1000000000 ns\n", period_ns);
        return -EINVAL;
    }
    order_axes();
    if (create_for(period_ns, &cur) != EE_OK) return -EINVAL;
    cur_period = period_ns;
    start_clock();
    axis_pins = hal_malloc(sizeof(*axis_pins) * (size_t)count);
    if (!axis_pins) return -ENOMEM;
    memset(axis_pins, 0, sizeof(*axis_pins) * (size_t)count);
    memset(samples, 0, sizeof(samples));
    memset(&sample_header, 0, sizeof(sample_header));
    sample_header.axis_count = (uint32_t)count;
    sample_header.abi_version = EE_ABI_VERSION;
    for (k = 0; k < count; k++) {
        struct ee_axis_pins *a = &axis_pins[k];
        i = wire_user[k];
        a->units_per_rad = units_per_rad[i];
        if ((r = hal_pin_s32_newf(HAL_IN, &a->counts, comp_id, "%s.%d.counts", prefix, i))) return r;
        if ((r = hal_pin_float_newf(HAL_IN, &a->expected_accel, comp_id, "%s.%d.expected-accel", prefix, i))) return r;
        if ((r = hal_pin_u32_newf(HAL_IN, &a->edge_age_ns, comp_id, "%s.%d.edge-age-ns", prefix, i))) return r;
        if ((r = hal_pin_float_newf(HAL_OUT, &a->position, comp_id, "%s.%d.position", prefix, i))) return r;
        if ((r = hal_pin_float_newf(HAL_OUT, &a->velocity, comp_id, "%s.%d.velocity", prefix, i))) return r;
        if ((r = hal_pin_float_newf(HAL_OUT, &a->acceleration, comp_id, "%s.%d.acceleration", prefix, i))) return r;
        if ((r = hal_pin_u32_newf(HAL_OUT, &a->status, comp_id, "%s.%d.status", prefix, i))) return r;
        if ((r = hal_pin_bit_newf(HAL_OUT, &a->valid, comp_id, "%s.%d.valid", prefix, i))) return r;
        *a->edge_age_ns = EE_EDGE_AGE_UNKNOWN;
    }
    if (pthread_create(&helper, NULL, helper_main, NULL) != 0) {
        rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: cannot start its helper thread\n");
        return -ENOMEM;
    }
    helper_running = 1;
    return 0;
}

EXTRA_CLEANUP() {
    /* halcompile's rtapi_app_exit calls this before hal_exit takes the function
       out of its thread: while the thread runs, ask the function to stop using
       the processor, and wait (up to 100 ms) until a call has seen it, which
       means the last step is over, before freeing. */
    if (__atomic_load_n(&ran, __ATOMIC_ACQUIRE)) {
        int i;
        struct timespec ms = {0, 1000000};
        __atomic_store_n(&stop_req, 1, __ATOMIC_RELEASE);
        for (i = 0; i < 100 && !__atomic_load_n(&stop_ack, __ATOMIC_ACQUIRE); i++) nanosleep(&ms, NULL);
    }
    if (helper_running) {
        __atomic_store_n(&helper_stop, 1, __ATOMIC_RELEASE);
        pthread_join(helper, NULL);
        helper_running = 0;
    }
    ee_processor_free(__atomic_exchange_n(&retired_proc, NULL, __ATOMIC_ACQ_REL));
    ee_processor_free(__atomic_exchange_n(&ready_proc, NULL, __ATOMIC_ACQ_REL));
    ee_processor_free(cur);
    cur = NULL;
}

static void all_invalid(void) {
    int i;
    for (i = 0; i < count; i++) *axis_pins[i].valid = 0;
}

FUNCTION(update) {
    long long start = rtapi_get_clocks();
    struct ee_clock_anchor clk;
    int fresh = read_anchor(&clk);
    rtapi_s64 now = time_at(start, &clk, fresh);
    rtapi_s64 due, late;
    rtapi_u64 seq;
    EE_EstimateHeader oh;
    int i, st;

    if (__atomic_load_n(&stop_req, __ATOMIC_ACQUIRE)) {
        __atomic_store_n(&stop_ack, 1, __ATOMIC_RELEASE);
        return;
    }
    if (!ran) __atomic_store_n(&ran, 1, __ATOMIC_RELEASE);
    if (period != cur_period) {
        /* The thread's period is not the design's: take the helper's processor when it is ready. */
        EE_Processor *r = __atomic_load_n(&ready_proc, __ATOMIC_ACQUIRE);
        if (r && __atomic_load_n(&ready_period, __ATOMIC_RELAXED) == period
            && !__atomic_load_n(&retired_proc, __ATOMIC_ACQUIRE)) {
            __atomic_store_n(&ready_proc, NULL, __ATOMIC_RELAXED);
            __atomic_store_n(&retired_proc, cur, __ATOMIC_RELEASE);
            cur = r;
            cur_period = period;
            started = 0;
            __atomic_store_n(&wanted_period, 0, __ATOMIC_RELEASE);
        } else {
            if (r && !__atomic_load_n(&retired_proc, __ATOMIC_ACQUIRE)) {
                /* made for an older period */
                __atomic_store_n(&ready_proc, NULL, __ATOMIC_RELAXED);
                __atomic_store_n(&retired_proc, r, __ATOMIC_RELEASE);
            }
            __atomic_store_n(&wanted_period, period, __ATOMIC_RELEASE);
            all_invalid();
            step_ns = step_time(start);
            return;
        }
    }

    /* The sequence number counts the thread's periods from tick to tick,
       by the ticks' due times (uspace: the thread's own deadline,
       rtapi_task_pll_get_reference; from one tick to the next, so that a
       PLL-corrected period (hm2_eth) does not accumulate), plus the whole
       periods this call is late: a tick a period or more late is a gap (the
       filters predict through it), and a tick of a thread catching up after
       an overrun, which falls in a period already sampled, is skipped. */
    due = rtapi_task_pll_get_reference();
    if (due <= 0 || due > now) due = now;
    late = now - due;
    late_ns = late > 0x7fffffff ? 0x7fffffff : (rtapi_s32)late;
    if (!started) {
        started = 1;
        base = 0;
        seq = (rtapi_u64)(late / period);
    } else {
        rtapi_s64 d = due - last_due;
        base += d <= period / 2 ? 1 : (rtapi_u64)((d + period / 2) / period);
        seq = base + (rtapi_u64)(late / period);
    }
    last_due = due;
    if (started > 1) {
        if (seq <= last_seq) {
            skipped++;
            step_ns = step_time(start);
            return;
        }
        if (seq > last_seq + 1) lost += (rtapi_u32)(seq - last_seq - 1);
    }
    started = 2;
    last_seq = seq;

    /* In the processor's axis order (wire_user). */
    for (i = 0; i < count; i++) {
        const struct ee_axis_pins *a = &axis_pins[i];
        double acc = *a->expected_accel / a->units_per_rad;
        samples[i].count = *a->counts;
        samples[i].expected_accel = isfinite(acc) ? (float)acc : 0.0f;
        samples[i].edge_age_ns = *a->edge_age_ns;
    }
    sample_header.sequence = seq;
    /* The instant the counts are taken for: the due time of the period they fall in. */
    sample_header.sample_time_ns = (uint64_t)(due + (late / period) * period);

    st = ee_processor_step(cur, &sample_header, samples, (size_t)count, &oh, est, EE_MAX_AXES);
    if (st == EE_OK || st == EE_REJECTED) {
        int frame_bad = st == EE_REJECTED || (oh.flags & EE_INVALID_FRAME);
        for (i = 0; i < count; i++) {
            const struct ee_axis_pins *a = &axis_pins[i];
            *a->position = est[i].position * a->units_per_rad;
            *a->velocity = (double)est[i].velocity * a->units_per_rad;
            *a->acceleration = (double)est[i].acceleration * a->units_per_rad;
            *a->status = est[i].status;
            *a->valid = !frame_bad && !(est[i].status & EE_INVALID_AXIS);
        }
    } else if (st < 0) {
        all_invalid();
        if (!said_error) {
            said_error = 1;
            rtapi_print_msg(RTAPI_MSG_ERR, "encoder_estimator: ee_processor_step: %s\n", ee_status_name(st));
        }
    }
    step_ns = step_time(start);
}
