/*
 * encoder_estimator.h — the encoder-estimator wire ABI v2 for C and C++.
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
 */
#ifndef ENCODER_ESTIMATOR_H
#define ENCODER_ESTIMATOR_H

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

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* ENCODER_ESTIMATOR_H */
