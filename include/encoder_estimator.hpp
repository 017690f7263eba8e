/*
 * encoder_estimator.hpp — a header-only C++ wrapper of libencoder_estimator
 * (encoder_estimator.h, docs/c-api.md): RAII handles that free themselves,
 * buffers as arrays (and std::span in C++20), status codes as return
 * values. No exceptions are thrown and none are required (-fno-exceptions
 * works). C++11 or later.
 *
 *   ee::Processor p;
 *   if (ee::Processor::uniform(8, 150.0, "sslkf", p) != EE_OK) { puts(ee::last_error()); ... }
 *   std::array<EE_AxisSample, 8> in{};  std::array<EE_AxisEstimate, 8> out{};
 *   EE_SampleHeader h{}; EE_EstimateHeader oh{};
 *   int s = p.step(h, in, oh, out);
 *
 * Thread-safety is the C library's (see encoder_estimator.h): a Processor on
 * one thread at a time; Source, Estimates, Stats and Control on the thread
 * that opened them (they are movable only within that thread).
 */
#ifndef ENCODER_ESTIMATOR_HPP
#define ENCODER_ESTIMATOR_HPP

#include "encoder_estimator.h"

#include <array>
#include <cstddef>
#include <cstdint>
#include <utility>
#if __cplusplus >= 202002L
#include <span>
#endif

namespace ee {

/* This thread's last error message. */
inline const char *last_error() { return ee_last_error_message(); }
/* A status code's name. */
inline const char *status_name(int status) { return ee_status_name(status); }
/* CLOCK_MONOTONIC, ns. */
inline std::uint64_t now_ns() { return ee_monotonic_ns(); }

namespace detail {
/* A unique owner of a C handle freed by Free. */
template <typename T, void (*Free)(T *)>
class Handle {
  public:
    Handle() = default;
    Handle(const Handle &) = delete;
    Handle &operator=(const Handle &) = delete;
    Handle(Handle &&o) noexcept : h_(o.h_) { o.h_ = nullptr; }
    Handle &operator=(Handle &&o) noexcept {
        if (this != &o) {
            reset();
            h_ = o.h_;
            o.h_ = nullptr;
        }
        return *this;
    }
    ~Handle() { reset(); }
    void reset() {
        Free(h_);
        h_ = nullptr;
    }
    T *get() const { return h_; }
    explicit operator bool() const { return h_ != nullptr; }
    /* Where a C create/open call writes the new handle (frees the current one). */
    T **out() {
        reset();
        return &h_;
    }

  private:
    T *h_ = nullptr;
};
} // namespace detail

/* The server's per-frame logic in-process (EE_Processor). */
class Processor : public detail::Handle<EE_Processor, ee_processor_free> {
  public:
    static int uniform(std::uint32_t axes, double period_us, const char *filter, Processor &out) {
        return ee_processor_create_uniform(axes, period_us, filter, out.out());
    }
    static int from_toml(const char *toml, Processor &out) {
        return ee_processor_create_toml(toml, nullptr, out.out());
    }
    static int from_file(const char *path, Processor &out) {
        return ee_processor_create_file(path, out.out());
    }
    std::uint32_t axes() const { return ee_processor_axes(get()); }

    int step(const EE_SampleHeader &header, const EE_AxisSample *samples, std::size_t count,
             EE_EstimateHeader &out_header, EE_AxisEstimate *out, std::size_t capacity) {
        return ee_processor_step(get(), &header, samples, count, &out_header, out, capacity);
    }
    template <std::size_t N, std::size_t M>
    int step(const EE_SampleHeader &header, const std::array<EE_AxisSample, N> &samples,
             EE_EstimateHeader &out_header, std::array<EE_AxisEstimate, M> &out) {
        return step(header, samples.data(), N, out_header, out.data(), M);
    }
#if __cplusplus >= 202002L
    int step(const EE_SampleHeader &header, std::span<const EE_AxisSample> samples,
             EE_EstimateHeader &out_header, std::span<EE_AxisEstimate> out) {
        return step(header, samples.data(), samples.size(), out_header, out.data(), out.size());
    }
#endif
    int hold_stale(std::uint64_t now, EE_EstimateHeader &out_header, EE_AxisEstimate *out,
                   std::size_t capacity) {
        return ee_processor_hold_stale(get(), now, &out_header, out, capacity);
    }
    int retune(std::uint32_t axis, const char *spec) { return ee_processor_retune(get(), axis, spec); }
    int reset(std::uint32_t axis = EE_CONTROL_ALL_AXES) { return ee_processor_reset(get(), axis); }
    int source_changed() { return ee_processor_source_changed(get()); }
    int counters(EE_LoopStats &out) const { return ee_processor_counters(get(), &out); }
};

/* A publisher of count frames (EE_Source). */
class Source : public detail::Handle<EE_Source, ee_source_free> {
  public:
    static int open(const char *instance, std::uint32_t axes, Source &out) {
        return ee_source_open(instance, axes, out.out());
    }
    int publish(std::uint64_t sample_time_ns, const EE_AxisSample *samples, std::size_t count,
                std::uint64_t *sequence = nullptr) {
        return ee_source_publish(get(), sample_time_ns, samples, count, sequence);
    }
    template <std::size_t N>
    int publish(std::uint64_t sample_time_ns, const std::array<EE_AxisSample, N> &samples,
                std::uint64_t *sequence = nullptr) {
        return publish(sample_time_ns, samples.data(), N, sequence);
    }
    int reset() { return ee_source_reset(get()); }
    int set_next_sequence(std::uint64_t s) { return ee_source_set_next_sequence(get(), s); }
    bool server_connected() const { return ee_source_server_connected(get()) == 1; }
};

/* A subscriber of estimate frames (EE_Estimates). */
class Estimates : public detail::Handle<EE_Estimates, ee_estimates_free> {
  public:
    static int open(const char *instance, std::uint32_t expect_axes, Estimates &out) {
        return ee_estimates_open(instance, expect_axes, out.out());
    }
    int wait_for_server(std::uint64_t timeout_ns) {
        return ee_estimates_wait_for_server(get(), timeout_ns);
    }
    int take(EE_EstimateHeader &header, EE_AxisEstimate *out, std::size_t capacity,
             std::size_t *count = nullptr) {
        return ee_estimates_take(get(), &header, out, capacity, count);
    }
    int wait(std::uint64_t timeout_ns, EE_EstimateHeader &header, EE_AxisEstimate *out,
             std::size_t capacity, std::size_t *count = nullptr) {
        return ee_estimates_wait(get(), timeout_ns, &header, out, capacity, count);
    }
    template <std::size_t N>
    int wait(std::uint64_t timeout_ns, EE_EstimateHeader &header, std::array<EE_AxisEstimate, N> &out,
             std::size_t *count = nullptr) {
        return wait(timeout_ns, header, out.data(), N, count);
    }
    bool server_connected() const { return ee_estimates_server_connected(get()) == 1; }
};

/* A subscriber of the once-a-second stats (EE_Stats). */
class Stats : public detail::Handle<EE_Stats, ee_stats_free> {
  public:
    static int open(const char *instance, Stats &out) { return ee_stats_open(instance, out.out()); }
    int wait(std::uint64_t timeout_ns, EE_LoopStats &out) { return ee_stats_wait(get(), timeout_ns, &out); }
};

/* A client of a server's control service (EE_Control). */
class Control : public detail::Handle<EE_Control, ee_control_free> {
  public:
    static int open(const char *instance, Control &out) { return ee_control_open(instance, out.out()); }
    int request(const EE_ControlRequest &req, std::uint64_t timeout_ns, EE_ControlResponse &resp) {
        return ee_control_request(get(), &req, timeout_ns, &resp);
    }
    int set_filter(std::uint32_t axis, const char *spec, std::uint64_t timeout_ns,
                   EE_ControlResponse *resp = nullptr) {
        return ee_control_set_filter(get(), axis, spec, timeout_ns, resp);
    }
};

} // namespace ee

#endif /* ENCODER_ESTIMATOR_HPP */
