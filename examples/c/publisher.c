/* Publishes a simulated encoder (8192 counts/rev, every axis at its own
 * constant speed) every 150 us to an encoder-estimator server.
 *
 *   cc publisher.c -o publisher $(pkg-config --cflags --libs encoder-estimator)
 *   ./publisher [INSTANCE] [AXES] [FRAMES]      (FRAMES 0: forever)
 */
#define _POSIX_C_SOURCE 200809L
#include <encoder_estimator.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define PERIOD_NS 150000ull
#define MAX_AXES 256

static int fail(const char *what, int status) {
    fprintf(stderr, "%s: %s: %s\n", what, ee_status_name(status), ee_last_error_message());
    return 1;
}

int main(int argc, char **argv) {
    const char *instance = argc > 1 ? argv[1] : "default";
    unsigned axes = argc > 2 ? (unsigned)atoi(argv[2]) : 8;
    unsigned long long frames = argc > 3 ? strtoull(argv[3], NULL, 10) : 0;
    if (axes == 0 || axes > MAX_AXES) {
        fprintf(stderr, "AXES: 1..%d\n", MAX_AXES);
        return 1;
    }

    EE_Source *source = NULL;
    int s = ee_source_open(instance, axes, &source);
    if (s != EE_OK) return fail("ee_source_open", s);
    printf("publishing %u axes on instance %s every 150 us\n", axes, instance);

    EE_AxisSample samples[MAX_AXES];
    /* Frame k describes the encoder at start + k * T: that instant is its
     * sample time (docs/wire-format.md), however late this process wakes. */
    uint64_t start_ns = ee_monotonic_ns();
    unsigned long long k;
    for (k = 0; frames == 0 || k < frames; k++) {
        /* Absolute-time pacing: sleep to the k-th tick, no drift. */
        uint64_t due = start_ns + k * PERIOD_NS;
        struct timespec next = {(time_t)(due / 1000000000ull), (long)(due % 1000000000ull)};
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        /* Axis i turns at 100 * (i + 1) r/min: 8192 * rpm / 60 counts/s. */
        for (unsigned i = 0; i < axes; i++) {
            double counts = 8192.0 * 100.0 * (i + 1) / 60.0 * (double)(k * PERIOD_NS) * 1e-9;
            samples[i].count = (int32_t)(long long)counts;
            samples[i].expected_accel = 0.0f;         /* unknown */
            samples[i].edge_age_ns = EE_EDGE_AGE_UNKNOWN; /* no edge capture */
            samples[i].reserved = 0;
        }
        s = ee_source_publish(source, due, samples, axes, NULL);
        if (s != EE_OK) { ee_source_free(source); return fail("ee_source_publish", s); }
    }
    printf("sent %llu\n", k);
    ee_source_free(source);
    return 0;
}
