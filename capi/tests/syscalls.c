/* The C side of capi/tests/syscalls.rs, run under `strace -k -f`: after
 * open and a warm-up, round trips (publish, wait for the server's answer,
 * step the in-process processor), then steps alone, then waits that time
 * out, each stretch between two marker writes the test finds in the trace.
 *
 *   syscalls INSTANCE FRAMES
 */
#define _POSIX_C_SOURCE 200809L
#include <encoder_estimator.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#define AXES 8
/* A marker in the trace: write(2) to no file, its text readable by strace. */
static void mark(const char *m) { if (write(-1, m, strlen(m)) != -1) abort(); }
static int fail(const char *what) {
    fprintf(stderr, "%s: %s\n", what, ee_last_error_message());
    return 1;
}
int main(int argc, char **argv) {
    if (argc < 3) return 1;
    const char *instance = argv[1];
    unsigned long frames = strtoul(argv[2], NULL, 10);
    EE_Source *src = NULL;
    EE_Estimates *est = NULL;
    EE_Processor *p = NULL;
    if (ee_source_open(instance, AXES, &src) != EE_OK) return fail("ee_source_open");
    if (ee_estimates_open(instance, AXES, &est) != EE_OK) return fail("ee_estimates_open");
    if (ee_processor_create_uniform(AXES, 1000.0, NULL, &p) != EE_OK) return fail("ee_processor_create_uniform");
    if (ee_estimates_wait_for_server(est, 30000000000ull) != EE_OK) return fail("no server");
    while (!ee_source_server_connected(src)) {
        struct timespec ms = {0, 1000000};
        nanosleep(&ms, NULL);
    }
    EE_AxisSample in[AXES];
    EE_AxisEstimate out[AXES], mine[AXES];
    EE_EstimateHeader h, mh;
    size_t n = 0;
    unsigned long answered = 0;
    /* The first `frames` round trips warm up (iceoryx2 maps what it maps
     * once); the next `frames` are traced: publish, wait for the answer,
     * step the in-process processor. Then `frames` steps alone. */
    for (unsigned long k = 0; k < 3 * frames; k++) {
        if (k == frames) mark("ee-round-trips-begin");
        if (k == 2 * frames) { mark("ee-round-trips-end"); mark("ee-steps-begin"); }
        for (unsigned i = 0; i < AXES; i++) {
            in[i].count = (int32_t)(k * (i + 1));
            in[i].expected_accel = 0.0f;
            in[i].edge_age_ns = EE_EDGE_AGE_UNKNOWN;
            in[i].reserved = 0;
        }
        uint64_t time = k * 1000000ull, seq = k;
        if (k < 2 * frames) {
            if (ee_source_publish(src, time, in, AXES, &seq) != EE_OK) return fail("ee_source_publish");
            for (;;) {
                int s = ee_estimates_wait(est, 2000000000ull, &h, out, AXES, &n);
                if (s < 0) return fail("ee_estimates_wait");
                if (s == EE_TIMEOUT) break;
                if (h.sequence == seq) { answered++; break; }
            }
        }
        EE_SampleHeader sh = {seq, time, AXES, 0, EE_ABI_VERSION, 0};
        if (ee_processor_step(p, &sh, in, AXES, &mh, mine, AXES) != EE_OK) return fail("ee_processor_step");
    }
    mark("ee-steps-end");
    /* Waits that time out: the blocking path (nothing is published). */
    mark("ee-waits-begin");
    for (int w = 0; w < 20; w++) {
        int s = ee_estimates_wait(est, 5000000ull, &h, out, AXES, &n);
        if (s != EE_TIMEOUT) return fail("ee_estimates_wait (expected EE_TIMEOUT)");
    }
    mark("ee-waits-end");
    printf("answered %lu of %lu\n", answered, 2 * frames);
    ee_processor_free(p);
    ee_estimates_free(est);
    ee_source_free(src);
    return 0;
}
