/*
 * encoder_estimator.h — the encoder-estimator wire ABI v2 for C and C++, and
 * the calls of the C library libencoder_estimator (docs/c-api.md):
 * `cc prog.c $(pkg-config --cflags --libs encoder-estimator)`.
 *
 * Mirrors src/ipc/abi.rs exactly (fixed-width types, explicit reserved fields,
 * no implicit padding); tests/clients.rs compiles a program against this header
 * and compares every size, offset, flag and type name with the Rust types.
 *
 * Use with iceoryx2's C or C++ bindings: the payload and user-header type
 * names given to iceoryx2 must be the EE_*_TYPE_NAME strings below (iceoryx2
 * matches type name + size + alignment when a service is opened). Services:
 * "encoder-estimator/<instance>/samples" ([EE_AxisSample] + EE_SampleHeader),
 * ".../samples-ready" (event), ".../estimates" ([EE_AxisEstimate] +
 * EE_EstimateHeader), ".../estimates-ready" (event), ".../stats" (EE_LoopStats).
 * Open every service with the QoS EE_QOS_* below (open_or_create).
 *
 * A layout change bumps EE_ABI_VERSION and every type name.
 *
 * With the library (the second half of this file) none of that is needed:
 * ee_source_open / ee_estimates_open / ee_stats_open / ee_control_open take
 * the instance name and use the Rust side's names and QoS.
 */
#ifndef ENCODER_ESTIMATOR_H
#define ENCODER_ESTIMATOR_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define EE_ABI_VERSION 2u

#define EE_SAMPLE_HEADER_TYPE_NAME "EncoderEstimator.SampleHeader.v2"
#define EE_AXIS_SAMPLE_TYPE_NAME "EncoderEstimator.AxisSample.v2"
#define EE_ESTIMATE_HEADER_TYPE_NAME "EncoderEstimator.EstimateHeader.v2"
#define EE_AXIS_ESTIMATE_TYPE_NAME "EncoderEstimator.AxisEstimate.v2"
#define EE_LOOP_STATS_TYPE_NAME "EncoderEstimator.LoopStats.v2"

/* EE_SampleHeader.flags */
#define EE_SAMPLE_RESET (1u << 0) /* re-initialise every axis from this frame */

/* EE_EstimateHeader.flags */
#define EE_FRAME_LATE (1u << 0)     /* publish - sample time exceeded the budget */
#define EE_FRAME_GAP (1u << 1)      /* input frames were lost before this one */
#define EE_FRAME_REINIT (1u << 2)   /* filters re-initialised at this frame */
#define EE_FRAME_STALE (1u << 3)    /* no input for the stale limit: a hold */
#define EE_FRAME_REJECTED (1u << 4) /* newest input rejected (or a second publisher's); last good estimates */
#define EE_FRAME_RETUNED (1u << 5)  /* a control request replaced some axes' filters just before */
#define EE_FRAME_TIME_MISMATCH (1u << 6) /* sample_time_ns disagrees with the sequence (another period, or backwards) */

/* EE_AxisEstimate.status */
#define EE_AXIS_STALE (1u << 0)
#define EE_AXIS_COUNT_JUMP (1u << 1)
#define EE_AXIS_SATURATED (1u << 2)
#define EE_AXIS_INVALID_INPUT (1u << 3)
#define EE_AXIS_GAP (1u << 4)
#define EE_AXIS_REINIT (1u << 5)
#define EE_AXIS_RETUNED (1u << 6) /* this axis's filter was replaced (bumplessly) just before */

/* Service QoS contract (src/ipc/qos.rs). */
#define EE_QOS_MAX_PUBLISHERS 4
#define EE_QOS_MAX_SUBSCRIBERS 16
#define EE_QOS_SUBSCRIBER_MAX_BUFFER_SIZE 64
#define EE_QOS_HISTORY_SIZE 0
#define EE_QOS_ENABLE_SAFE_OVERFLOW 1
#define EE_QOS_MAX_NODES 32
#define EE_QOS_MAX_LOANED_SAMPLES 2
#define EE_QOS_SUBSCRIBER_BUFFER_SIZE 4
#define EE_QOS_MAX_NOTIFIERS 8
#define EE_QOS_MAX_LISTENERS 16

/* User header of `samples`, one per frame, written by the encoder source. */
typedef struct EE_SampleHeader {
    uint64_t sequence;       /* +1 per frame */
    uint64_t sample_time_ns; /* CLOCK_MONOTONIC, ns, when the counts were latched */
    uint32_t axis_count;     /* valid EE_AxisSample elements in the slice */
    uint32_t flags;          /* EE_SAMPLE_* */
    uint32_t abi_version;    /* EE_ABI_VERSION */
    uint32_t reserved;       /* zero */
} EE_SampleHeader;

/* One axis of a sample frame. */
typedef struct EE_AxisSample {
    int32_t count;        /* raw accumulated quadrature count, wraps */
    float expected_accel; /* expected acceleration, rad/s^2, 0 when unknown */
    uint32_t edge_age_ns; /* last count edge -> sample_time_ns, ns; EE_EDGE_AGE_UNKNOWN if not known (v2) */
    uint32_t reserved;    /* zero */
} EE_AxisSample;

/* EE_AxisSample.edge_age_ns of a source without edge capture (or no edge yet). */
#define EE_EDGE_AGE_UNKNOWN 0xFFFFFFFFu

/* User header of `estimates`, written by the server. */
typedef struct EE_EstimateHeader {
    uint64_t sequence;        /* sequence of the input frame answered */
    uint64_t sample_time_ns;  /* its sample_time_ns */
    uint64_t receive_time_ns; /* CLOCK_MONOTONIC when the server took it */
    uint64_t publish_time_ns; /* CLOCK_MONOTONIC just before send */
    uint64_t output_sequence; /* +1 per published frame since server start */
    uint32_t compute_ns;      /* receive -> publish */
    uint32_t flags;           /* EE_FRAME_* */
    uint32_t axis_count;      /* valid EE_AxisEstimate elements in the slice */
    uint32_t abi_version;     /* EE_ABI_VERSION of the server */
} EE_EstimateHeader;

/* One axis of an estimate frame. */
typedef struct EE_AxisEstimate {
    double position;    /* unwrapped multi-turn position, rad */
    float velocity;     /* rad/s */
    float acceleration; /* epsilon-hat + expected accel, rad/s^2 */
    uint32_t status;    /* EE_AXIS_* */
    uint32_t reserved;  /* zero */
} EE_AxisEstimate;

/* Payload of `stats`, once a second. Totals since start; latencies (ns) over the last interval. */
typedef struct EE_LoopStats {
    uint32_t abi_version;
    uint32_t axis_count;
    uint64_t budget_ns;
    uint64_t uptime_ns;
    uint64_t frames;
    uint64_t published;
    uint64_t misses;
    uint64_t lost;
    uint64_t duplicates;
    uint64_t rejected;
    uint64_t restarts;
    uint64_t count_jumps;
    uint64_t invalid_inputs;
    uint64_t stale_events;
    uint64_t interval_frames;
    uint64_t e2e_p50_ns;
    uint64_t e2e_p99_ns;
    uint64_t e2e_p999_ns;
    uint64_t e2e_max_ns;
    uint64_t compute_p50_ns;
    uint64_t compute_p99_ns;
    uint64_t compute_p999_ns;
    uint64_t compute_max_ns;
    uint64_t foreign_frames; /* frames of a second publisher, rejected (v2) */
    uint64_t report_errors;  /* failed writes of the --hist-dir evidence (v2) */
} EE_LoopStats;

/* ---- The `control` service: iceoryx2 request-response, EE_ControlRequest -> EE_ControlResponse,
 * iceoryx2's default request-response QoS. Strings are UTF-8, NUL-padded. ---- */
#define EE_CONTROL_REQUEST_TYPE_NAME "EncoderEstimator.ControlRequest.v2"
#define EE_CONTROL_RESPONSE_TYPE_NAME "EncoderEstimator.ControlResponse.v2"
#define EE_CONTROL_NAME_LEN 64
#define EE_CONTROL_SPEC_LEN 192
#define EE_CONTROL_MESSAGE_LEN 256
/* EE_ControlRequest.kind */
#define EE_CONTROL_SET_FILTER 1u
#define EE_CONTROL_GET_DESIGN 2u
#define EE_CONTROL_RESET_AXIS 3u
#define EE_CONTROL_RELOAD 4u
/* EE_ControlRequest.axis_index */
#define EE_CONTROL_ALL_AXES 0xFFFFFFFFu
#define EE_CONTROL_BY_NAME 0xFFFFFFFEu
/* EE_ControlResponse.status */
#define EE_CONTROL_OK 0u
#define EE_CONTROL_REFUSED 1u

typedef struct EE_ControlRequest {
    uint32_t abi_version; /* EE_ABI_VERSION */
    uint32_t kind;        /* EE_CONTROL_SET_FILTER ... */
    uint32_t axis_index;  /* index, EE_CONTROL_ALL_AXES or EE_CONTROL_BY_NAME */
    uint32_t reserved;    /* zero */
    char axis_name[EE_CONTROL_NAME_LEN];
    char spec[EE_CONTROL_SPEC_LEN]; /* e.g. "sslkf:p0=600,w=600,phi=30" */
} EE_ControlRequest;

typedef struct EE_DesignSummary {
    char spec[EE_CONTROL_SPEC_LEN]; /* the axis's current filter spec */
    uint32_t axis_index;
    uint32_t has_sslkf_design; /* 1: the fields below hold an SSLKF design */
    double gain[3];            /* g (Bellini eq. 10) */
    double gain_scaled[3];     /* g* (eq. 20) */
    int32_t gain_mantissa[3];  /* 16-bit mantissas */
    uint32_t gain_shift[3];    /* g* = mantissa * 2^-shift */
    uint32_t k_omega;
    uint32_t k_a;
    double poles_re[3]; /* closed-loop poles, z plane */
    double poles_im[3];
} EE_DesignSummary;

typedef struct EE_ControlResponse {
    uint32_t abi_version;
    uint32_t status;       /* EE_CONTROL_OK or EE_CONTROL_REFUSED */
    uint32_t axis_count;   /* axes the server serves */
    uint32_t axes_changed; /* axes the request changed */
    char message[EE_CONTROL_MESSAGE_LEN];
    EE_DesignSummary design;
} EE_ControlResponse;

#ifdef __cplusplus
#define EE_STATIC_ASSERT(c, m) static_assert(c, m)
#else
#define EE_STATIC_ASSERT(c, m) _Static_assert(c, m)
#endif

EE_STATIC_ASSERT(sizeof(EE_SampleHeader) == 32, "EE_SampleHeader layout");
EE_STATIC_ASSERT(sizeof(EE_AxisSample) == 16, "EE_AxisSample layout");
EE_STATIC_ASSERT(sizeof(EE_EstimateHeader) == 56, "EE_EstimateHeader layout");
EE_STATIC_ASSERT(sizeof(EE_AxisEstimate) == 24, "EE_AxisEstimate layout");
EE_STATIC_ASSERT(sizeof(EE_LoopStats) == 192, "EE_LoopStats layout");
EE_STATIC_ASSERT(sizeof(EE_ControlRequest) == 272, "EE_ControlRequest layout");
EE_STATIC_ASSERT(sizeof(EE_DesignSummary) == 328, "EE_DesignSummary layout");
EE_STATIC_ASSERT(sizeof(EE_ControlResponse) == 600, "EE_ControlResponse layout");

/* ======================================================================
 * The C library: libencoder_estimator (-lencoder_estimator), docs/c-api.md.
 *
 * Status: every call returns an int: EE_OK (0), a positive status that is
 * not an error (EE_TIMEOUT, EE_NO_DATA, EE_REJECTED), or a negative EE_ERR_*
 * code; after an error ee_last_error_message() says what happened. No call
 * aborts the process or unwinds into C: a NULL pointer or a short buffer is
 * an error, and an internal panic is caught (EE_ERR_PANIC).
 *
 * Memory: handles are opaque; create/open allocates them, *_free releases
 * them (NULL is a no-op). Every other buffer is the caller's. After create
 * or open, ee_processor_step, ee_processor_hold_stale, ee_processor_reset,
 * ee_source_publish, ee_estimates_take and ee_estimates_wait make no heap
 * allocation (iceoryx2's per-sample blocks come from the library's static
 * pool) and no system call beyond iceoryx2's own (the clock is the vDSO's;
 * ee_estimates_wait blocks in iceoryx2's listener).
 *
 * Thread-safety:
 * - EE_Processor: no internal locking. One thread at a time may call any
 *   function on a given processor (steps, retunes and resets are usually
 *   made by the cycle's own thread); it may be moved between threads between
 *   calls. Different processors are independent.
 * - EE_Source, EE_Estimates, EE_Stats, EE_Control: iceoryx2 ports, which are
 *   not thread-safe and not movable: use each handle only on the thread that
 *   opened it, including *_free. Open one per thread if several threads
 *   publish or receive.
 * - ee_last_error_message() is per thread; every other free function
 *   (ee_status_name, ee_version, ee_abi_version, ee_monotonic_ns) may be
 *   called from any thread at any time.
 * - Not for a hard real-time cycle: the create/open calls, ee_processor_retune
 *   (designs a filter), ee_control_* (sleep while waiting), ee_stats_wait.
 * ====================================================================== */

/* Status codes. */
#define EE_OK 0
#define EE_TIMEOUT 1              /* a wait ended without a frame */
#define EE_NO_DATA 2              /* nothing new (take), or a duplicate / late input frame (step) */
#define EE_REJECTED 3             /* step: input frame refused; held estimates written, EE_FRAME_REJECTED */
#define EE_ERR_NULL (-1)          /* a required pointer is NULL */
#define EE_ERR_BUFFER (-2)        /* an output buffer is shorter than the frame */
#define EE_ERR_INVALID_ARGUMENT (-3)
#define EE_ERR_CONFIG (-4)        /* configuration, TOML or filter spec refused */
#define EE_ERR_IPC (-5)           /* iceoryx2 failed, or incompatible types / QoS */
#define EE_ERR_ABI (-6)           /* frame of another ABI version or axis count */
#define EE_ERR_NO_SERVER (-7)     /* no server on the instance (in time) */
#define EE_ERR_INTERRUPTED (-8)   /* a wait interrupted by SIGINT / SIGTERM */
#define EE_ERR_REFUSED (-9)       /* the server refused a control request */
#define EE_ERR_PANIC (-10)        /* a bug inside the library, caught */

/* Opaque handles. */
typedef struct EE_Processor EE_Processor;
typedef struct EE_Source EE_Source;
typedef struct EE_Estimates EE_Estimates;
typedef struct EE_Stats EE_Stats;
typedef struct EE_Control EE_Control;

/* ---- Errors and versions (any thread) ---- */
/* This thread's last error message ("" if none); valid until its next failing call. */
const char *ee_last_error_message(void);
/* The name of a status code ("EE_ERR_BUFFER"); static. */
const char *ee_status_name(int status);
/* The library's version ("0.1.0"); static. */
const char *ee_version(void);
/* EE_ABI_VERSION of the library. */
uint32_t ee_abi_version(void);
/* CLOCK_MONOTONIC now, ns: the clock of every *_time_ns field. */
uint64_t ee_monotonic_ns(void);

/* ---- In-process: the server's per-frame logic, no IPC ---- */
/* From the TOML text `serve --config` reads; file_name (may be NULL) names it in messages. */
int ee_processor_create_toml(const char *toml, const char *file_name, EE_Processor **out);
/* From a configuration file (`serve --config PATH`). */
int ee_processor_create_file(const char *path, EE_Processor **out);
/* axes identical axes of the paper's drive (`serve --axes N --period-us P --filter SPEC`);
 * filter NULL: "sslkf". */
int ee_processor_create_uniform(uint32_t axes, double period_us, const char *filter, EE_Processor **out);
void ee_processor_free(EE_Processor *processor);
/* Axes of the processor (0 for NULL). */
uint32_t ee_processor_axes(const EE_Processor *processor);
/* One frame in (header + count samples), one out (out_header + axes estimates, capacity >= axes),
 * exactly as `serve`: EE_OK, EE_REJECTED (held estimates written), EE_NO_DATA (duplicate or late:
 * nothing written), or an error. out_header's receive_time_ns, publish_time_ns and compute_ns are 0
 * (no transport). No allocation, no clock read. */
int ee_processor_step(EE_Processor *processor, const EE_SampleHeader *header,
                      const EE_AxisSample *samples, size_t count,
                      EE_EstimateHeader *out_header, EE_AxisEstimate *out, size_t capacity);
/* The held estimates flagged EE_FRAME_STALE / EE_AXIS_STALE (serve's hold without input). */
int ee_processor_hold_stale(EE_Processor *processor, uint64_t now_ns,
                            EE_EstimateHeader *out_header, EE_AxisEstimate *out, size_t capacity);
/* Replace the filter of axis_index (or EE_CONTROL_ALL_AXES) by spec, bumplessly; the next frame
 * flags EE_AXIS_RETUNED. Designs and allocates: between steps, not in a hard RT cycle. */
int ee_processor_retune(EE_Processor *processor, uint32_t axis_index, const char *spec);
/* Re-initialise axis_index (or EE_CONTROL_ALL_AXES) at its next count, speed 0. No allocation. */
int ee_processor_reset(EE_Processor *processor, uint32_t axis_index);
/* Frames now come from another source: its first frame re-initialises every axis. */
int ee_processor_source_changed(EE_Processor *processor);
/* The counters so far (frames, lost, duplicates, rejected, restarts, ...; published = frames written). */
int ee_processor_counters(const EE_Processor *processor, EE_LoopStats *out);

/* ---- Shared memory: a source publishes counts to `serve --instance NAME` ---- */
int ee_source_open(const char *instance, uint32_t axes, EE_Source **out);
void ee_source_free(EE_Source *source);
/* Publish count == axes samples (sequence, time, axis count, flags, ABI stamped); never blocks.
 * sequence (may be NULL) receives the frame's sequence number. No heap allocation. */
int ee_source_publish(EE_Source *source, uint64_t sample_time_ns,
                      const EE_AxisSample *samples, size_t count, uint64_t *sequence);
/* EE_SAMPLE_RESET on the next frame. */
int ee_source_reset(EE_Source *source);
/* The next frame's sequence number (starts at 0). */
int ee_source_set_next_sequence(EE_Source *source, uint64_t sequence);
/* 1 when a subscriber (the server) is connected. */
int ee_source_server_connected(const EE_Source *source);

/* ---- Shared memory: the server's estimates ---- */
/* expect_axes > 0: a frame of another axis count is EE_ERR_ABI; 0: any. */
int ee_estimates_open(const char *instance, uint32_t expect_axes, EE_Estimates **out);
void ee_estimates_free(EE_Estimates *estimates);
/* EE_OK once a server publishes, EE_ERR_NO_SERVER after timeout_ns. */
int ee_estimates_wait_for_server(EE_Estimates *estimates, uint64_t timeout_ns);
/* The newest frame since the last call (older ones skipped), without blocking: EE_OK or
 * EE_NO_DATA. header and count may be NULL; EE_ERR_BUFFER (with *count) if capacity is short.
 * No heap allocation. */
int ee_estimates_take(EE_Estimates *estimates, EE_EstimateHeader *header,
                      EE_AxisEstimate *out, size_t capacity, size_t *count);
/* The same, waiting up to timeout_ns: EE_OK, EE_TIMEOUT or EE_ERR_INTERRUPTED. */
int ee_estimates_wait(EE_Estimates *estimates, uint64_t timeout_ns, EE_EstimateHeader *header,
                      EE_AxisEstimate *out, size_t capacity, size_t *count);
/* 1 when a publisher (the server) is connected. */
int ee_estimates_server_connected(const EE_Estimates *estimates);

/* ---- Shared memory: the server's once-a-second stats ---- */
int ee_stats_open(const char *instance, EE_Stats **out);
void ee_stats_free(EE_Stats *stats);
/* The newest stats, polling up to timeout_ns (0: look once): EE_OK or EE_TIMEOUT. */
int ee_stats_wait(EE_Stats *stats, uint64_t timeout_ns, EE_LoopStats *out);

/* ---- Shared memory: tune a running server (what `tune` does) ---- */
/* Opens the instance's control service; EE_ERR_NO_SERVER when no server runs. */
int ee_control_open(const char *instance, EE_Control **out);
void ee_control_free(EE_Control *control);
/* Any request; the answer in *response: EE_OK, EE_ERR_REFUSED (response->message), EE_ERR_NO_SERVER. */
int ee_control_request(EE_Control *control, const EE_ControlRequest *request, uint64_t timeout_ns,
                       EE_ControlResponse *response);
/* SET_FILTER of axis_index (or EE_CONTROL_ALL_AXES) to spec; response may be NULL. */
int ee_control_set_filter(EE_Control *control, uint32_t axis_index, const char *spec,
                          uint64_t timeout_ns, EE_ControlResponse *response);

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* ENCODER_ESTIMATOR_H */
