component edge_age "Age of the last change of a raw count, for encoder-estimator's sslkf:edges";

description """
Tracks a raw count (a software counter updated in the fast thread, such as
sim_encoder's rawcounts) in the fast thread, and at each servo sample gives
the count and the age of its last change as of the same instant, for
encoder-estimator-hal's ee.N.counts and ee.N.edge-age-ns.

Add *edge-age.N.fast* to the fast thread after the function that updates
the count, and *edge-age.N.capture* to the servo thread.

*fast* counts its ticks; when the count differs from the previous tick's, the
edge is at this tick (an edge that happened between two ticks is seen at the
next one, as LinuxCNC's encoder sees it). The age is (ticks since that
tick) × the fast thread's period: thread time, like encoder's timestamps.

*capture* copies the count and the age of the newest fast tick (a seqlock:
in uspace the two threads are POSIX threads that may run at once on two
CPUs), so that sample-counts and edge-age-ns always belong together: both
describe the instant of that fast tick, *phase-ns* before the capture.
""";

pin in s32 counts "The raw count, updated in the fast thread before *fast* runs";
pin out s32 sample_counts "The count at the last fast tick before the servo sample (for ee.N.counts)";
pin out u32 edge_age_ns "ns from the last change of the count to that tick (for ee.N.edge-age-ns); 0xFFFFFFFF: no change seen yet, or 4.29 s or more ago";
pin out u32 ticks "Fast ticks counted up to that tick (wraps)";
pin out s32 phase_ns "rtapi time from that fast tick to the capture: the phase of the servo thread against the fast thread";
pin out u32 sample_seq "Odd while capture writes the pins above, even after: a reader that sees the same even value before and after reading them has a consistent set (for ee.N.edge-seq)";

variable unsigned seq;
variable unsigned tick;
variable unsigned edge_tick;
variable int have_edge;
variable int have_count;
variable int last_count;
variable int pub_count;
variable unsigned pub_age = 0xFFFFFFFF;
variable unsigned pub_tick;
variable rtapi_s64 pub_time;

function fast nofp "Fast thread: note the tick of every change of counts";
function capture nofp "Servo thread: latch the count and its edge age of the newest fast tick";
license "GPL";
author "encoder-estimator";
;;

#define EDGE_AGE_UNKNOWN 0xFFFFFFFFu

FUNCTION(fast) {
    /* Private state (tick, edge_tick, last_count, have_*) is this function's
       alone; capture reads only the pub_* copies, under the seqlock. */
    int c = counts;
    rtapi_u64 age;
    unsigned s = seq;

    tick++;
    if (have_count && c != last_count) {
        edge_tick = tick;
        have_edge = 1;
    }
    last_count = c;
    have_count = 1;
    age = (rtapi_u64)(tick - edge_tick) * (rtapi_u64)period;

    /* Seqlock writer: odd while the copies are being written. */
    __atomic_store_n(&seq, s + 1, __ATOMIC_RELAXED);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    __atomic_store_n(&pub_count, c, __ATOMIC_RELAXED);
    __atomic_store_n(&pub_age,
        (!have_edge || age >= EDGE_AGE_UNKNOWN) ? EDGE_AGE_UNKNOWN : (unsigned)age,
        __ATOMIC_RELAXED);
    __atomic_store_n(&pub_tick, tick, __ATOMIC_RELAXED);
    __atomic_store_n(&pub_time, rtapi_get_time(), __ATOMIC_RELAXED);
    __atomic_store_n(&seq, s + 2, __ATOMIC_RELEASE);
}

FUNCTION(capture) {
    unsigned s1, s2, a, t;
    int c;
    rtapi_s64 when;
    int tries = 0;

    do {
        s1 = __atomic_load_n(&seq, __ATOMIC_ACQUIRE);
        c = __atomic_load_n(&pub_count, __ATOMIC_RELAXED);
        a = __atomic_load_n(&pub_age, __ATOMIC_RELAXED);
        t = __atomic_load_n(&pub_tick, __ATOMIC_RELAXED);
        when = __atomic_load_n(&pub_time, __ATOMIC_RELAXED);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        s2 = __atomic_load_n(&seq, __ATOMIC_RELAXED);
        /* The writer holds it for well under a microsecond: a few tries suffice. */
    } while ((s1 != s2 || (s1 & 1)) && ++tries < 1000);

    /* Seqlock writer towards a userspace reader (encoder-estimator-hal reads
       sample-counts and edge-age-ns at its own times, in another process). */
    s1 = sample_seq;
    __atomic_store_n(&sample_seq, s1 + 1, __ATOMIC_RELAXED);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    sample_counts = c;
    edge_age_ns = a;
    ticks = t;
    phase_ns = t ? (int)(rtapi_get_time() - when) : 0;
    __atomic_store_n(&sample_seq, (s1 + 2) & ~1u, __ATOMIC_RELEASE);
}
