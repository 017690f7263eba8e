/* Receives an encoder-estimator server's estimates: axis 0 four times a
 * second, or with FRAMES, that many frames and their delivery latency
 * (receive - sample time) p50 / p99; `dump` prints every frame bit for bit.
 *
 *   cc subscriber.c -o subscriber $(pkg-config --cflags --libs encoder-estimator)
 *   ./subscriber [INSTANCE] [FRAMES] [dump]
 */
#include <encoder_estimator.h>
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define MAX_AXES 256
#define MAX_FRAMES 1000000

static int cmp(const void *a, const void *b) {
    uint64_t x = *(const uint64_t *)a, y = *(const uint64_t *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    const char *instance = argc > 1 ? argv[1] : "default";
    long frames = argc > 2 ? atol(argv[2]) : 0;
    int dump = argc > 3 && strcmp(argv[3], "dump") == 0;
    if (frames < 0 || frames > MAX_FRAMES) frames = MAX_FRAMES;

    EE_Estimates *est = NULL;
    int s = ee_estimates_open(instance, 0, &est);
    if (s != EE_OK) {
        fprintf(stderr, "ee_estimates_open: %s\n", ee_last_error_message());
        return 1;
    }
    static uint64_t latency[MAX_FRAMES];
    EE_AxisEstimate out[MAX_AXES];
    EE_EstimateHeader h;
    size_t n = 0;
    long got = 0;
    uint64_t next_print = 0;
    while (frames == 0 || got < frames) {
        s = ee_estimates_wait(est, 2000000000ull, &h, out, MAX_AXES, &n);
        uint64_t now = ee_monotonic_ns();
        if (s == EE_TIMEOUT && frames > 0) break; /* the source stopped */
        if (s == EE_TIMEOUT) { printf("no estimates for 2 s (is `encoder-estimator serve --instance %s` running?)\n", instance); continue; }
        if (s != EE_OK) { fprintf(stderr, "ee_estimates_wait: %s\n", ee_last_error_message()); break; }
        if (frames > 0) latency[got] = now - h.sample_time_ns;
        got++;
        if (dump) {
            printf("%" PRIu64 " %" PRIu64 " %" PRIx32, h.output_sequence, h.sequence, h.flags);
            for (size_t i = 0; i < n; i++) {
                uint64_t p; uint32_t v, a;
                memcpy(&p, &out[i].position, 8); memcpy(&v, &out[i].velocity, 4); memcpy(&a, &out[i].acceleration, 4);
                printf(" %016" PRIx64 ":%08" PRIx32 ":%08" PRIx32 ":%" PRIx32, p, v, a, out[i].status);
            }
            printf("\n");
        } else if (n > 0 && now >= next_print) {
            next_print = now + 250000000ull;
            printf("#%8" PRIu64 " theta %10.3f rad  omega %9.3f rad/s  alpha %10.1f rad/s^2  flags %#" PRIx32 "\n",
                   h.sequence, out[0].position, out[0].velocity, out[0].acceleration, h.flags);
        }
    }
    if (frames > 0 && got > 0) {
        qsort(latency, (size_t)got, sizeof latency[0], cmp);
        fprintf(stderr, "frames %ld p50_ns %" PRIu64 " p99_ns %" PRIu64 "\n", got,
                latency[got / 2], latency[(size_t)((double)got * 0.99)]);
    }
    ee_estimates_free(est);
    return s < 0 ? 1 : 0;
}
