// A PI speed loop closed on the in-process estimator, no server, no IPC: a
// simulated motor (inertia J, 8192 counts/rev) gives counts every 150 us; the
// processor (the server's SSLKF, libencoder_estimator) turns them into speed;
// the controller drives the torque, and tells the filter the acceleration it
// expects (torque / J) as expected_accel. Simulated time: runs as fast as it can.
//
//   c++ -std=c++17 speed_loop.cpp -o speed_loop $(pkg-config --cflags --libs encoder-estimator)
//   ./speed_loop [TARGET_RPM] [SECONDS]
#include <encoder_estimator.hpp>

#include <array>
#include <cmath>
#include <cstdio>
#include <cstdlib>

int main(int argc, char **argv) {
    const double target = (argc > 1 ? std::atof(argv[1]) : 600.0) / 60.0 * 2.0 * M_PI; // rad/s
    const double seconds = argc > 2 ? std::atof(argv[2]) : 1.0;
    const double T = 150e-6, J = 1e-3, kp = 0.05, ki = 2.0, torque_max = 2.0;

    ee::Processor p;
    if (ee::Processor::uniform(1, 150.0, "sslkf", p) != EE_OK) {
        std::fprintf(stderr, "processor: %s\n", ee::last_error());
        return 1;
    }
    std::array<EE_AxisSample, 1> in{};
    std::array<EE_AxisEstimate, 1> out{};
    EE_EstimateHeader oh{};
    double theta = 0.0, omega = 0.0, torque = 0.0, integral = 0.0;
    const long frames = static_cast<long>(seconds / T);
    for (long k = 0; k < frames; k++) {
        // The motor over one period, then its encoder latches the count.
        const double alpha = torque / J;
        theta += omega * T + 0.5 * alpha * T * T;
        omega += alpha * T;
        in[0] = {static_cast<int32_t>(std::floor(theta / (2.0 * M_PI) * 8192.0)),
                 static_cast<float>(alpha), EE_EDGE_AGE_UNKNOWN, 0};
        EE_SampleHeader h{static_cast<uint64_t>(k), static_cast<uint64_t>(k) * 150000u, 1, 0,
                          EE_ABI_VERSION, 0};
        const int s = p.step(h, in, oh, out);
        if (s != EE_OK) {
            std::fprintf(stderr, "step: %s %s\n", ee::status_name(s), ee::last_error());
            return 1;
        }
        // PI on the estimated speed, torque-limited, anti-windup by clamping.
        const double error = target - out[0].velocity;
        integral = std::fmax(-torque_max / ki, std::fmin(torque_max / ki, integral + error * T));
        torque = std::fmax(-torque_max, std::fmin(torque_max, kp * error + ki * integral));
        if (k % (frames / 5 > 0 ? frames / 5 : 1) == 0 || k == frames - 1)
            std::printf("t %6.3f s  true %8.3f rad/s  estimated %8.3f rad/s  torque %6.3f N m\n",
                        k * T, omega, out[0].velocity, torque);
    }
    const double miss = std::fabs(out[0].velocity - target);
    std::printf("target %.3f rad/s, estimated %.3f, true %.3f\n", target, out[0].velocity, omega);
    return miss < 0.01 * target ? 0 : 2;
}
