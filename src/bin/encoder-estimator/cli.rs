//! The command line: the contract of DESIGN.md §5. Names here are relied on
//! by scripts; add, never rename.

use crate::encoder_args::EncoderArgs;
use clap::{Args, Parser, Subcommand, ValueEnum};
use encoder_estimator::encoder::Profile;
use std::f64::consts::TAU;
use std::path::PathBuf;

mod argv;
mod checks;

pub use argv::{ToArgv, defaults};
pub use checks::{
    check_axes_and_period, check_cpu, check_output_file, check_priority, flagged, make_realtime,
    plain, seconds,
};

/// Real-time shared-memory estimation server for incremental encoders.
///
/// Encoder counts for many axes arrive over iceoryx2 shared memory; a pinned
/// real-time loop turns them into low-noise, low-lag position, speed and
/// acceleration with the fixed-point Kalman filter of Bellini et al. (or the
/// SDKF of Wang & Wan and the usual baselines) and publishes them back,
/// recording latency histograms that prove every frame met its deadline.
///
/// Start with `encoder-estimator bench` (the whole pipeline on this machine),
/// `encoder-estimator design` (the paper's gains) or
/// `encoder-estimator evaluate` (the filters on a simulated encoder).
#[derive(Debug, Parser)]
#[command(name = "encoder-estimator", version, about, long_about)]
pub struct Cli {
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the estimation server (the real-time loop).
    Serve(ServeArgs),
    /// Publish simulated encoder counts, as a drive's fieldbus master would.
    Source(SourceArgs),
    /// Measure the whole pipeline (source → server → subscriber) against the raw iceoryx2 floor.
    Bench(BenchArgs),
    /// Design the SSLKF gains: pole placement or Riccati, fixed-point scaling and mantissas.
    Design(DesignArgs),
    /// Run filters on a simulated motion profile with exact encoder quantisation.
    Evaluate(EvaluateArgs),
    /// Print a running server's statistics once a second.
    Monitor(MonitorArgs),
    /// Record an instance's samples and estimates in iceoryx2's record format (a plain subscriber).
    Record(RecordArgs),
    /// Can this machine meet the budget? One line per item with ✓/✗ and what to change.
    Check(CheckArgs),
    #[command(hide = true)]
    /// Internal: the bench's subscriber and raw forwarder processes.
    BenchChild(BenchChildArgs),
    /// Retune a running server: set an axis's filter, show the designs, reset an axis, reload the config.
    Tune(TuneArgs),
}

pub use encoder_estimator::rt::wait::WaitStrategy;

/// Motion profile of a simulated axis (`source`, `evaluate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ProfileName {
    /// Constant speed `--speed-rpm`.
    Constant,
    /// Constant acceleration `--accel` from rest.
    Ramp,
    /// Accelerate at `--accel` to `--speed-rpm`, hold, decelerate to rest.
    Trapezoid,
    /// Speed `--speed-rpm` × sin(2π `--freq-hz` t).
    Sine,
    /// Speed steps from 0 to `--speed-rpm` at a quarter of the run (Wang & Wan Fig. 6: 500 r/min).
    Step,
    /// Wang & Wan's run: `--from-rpm` (default 96), then from a quarter of the
    /// run a linear change at `--accel` to `--speed-rpm`, then hold.
    SpeedChange,
    /// Wang & Wan Fig. 5's irregular sine: `--speed-rpm` × (0.6 sin(2πft) +
    /// 0.3 sin(2π·2.3ft) + 0.1 sin(2π·5.7ft)), f = `--freq-hz`.
    IrregularSine,
}

/// The motion flags of `source` and `evaluate` and the run they describe.
#[derive(Debug, Clone, Copy)]
pub struct Motion {
    /// `--speed-rpm`, r/min.
    pub speed_rpm: f64,
    /// `--from-rpm`, r/min.
    pub from_rpm: f64,
    /// `--accel`, rad/s².
    pub accel: f64,
    /// `--freq-hz`, Hz.
    pub freq_hz: f64,
    /// Factor on the speeds (and on the ramp's acceleration): `source`'s
    /// axis i runs at (1 + i/axes) × the speed; 1 in `evaluate`.
    pub scale: f64,
    /// Length of the run, s.
    pub duration_s: f64,
    /// Sampling period, s: the shortest speed change.
    pub period_s: f64,
}

impl ProfileName {
    /// The motion this profile and these flags describe. A zero (or
    /// non-finite) `--accel` is taken as 10⁻⁹ rad/s² where the profile
    /// divides by it.
    pub fn profile(self, m: &Motion) -> Profile {
        let rad_s = |rpm: f64| rpm * TAU / 60.0 * m.scale;
        let omega = rad_s(m.speed_rpm);
        let accel = if m.accel.abs() > 0.0 {
            m.accel.abs()
        } else {
            1e-9
        };
        match self {
            Self::Constant => Profile::Constant { omega },
            Self::Ramp => Profile::Ramp {
                accel: m.accel * m.scale,
            },
            Self::Trapezoid => Profile::Trapezoid {
                accel: m.accel,
                omega,
                hold_s: (m.duration_s - 2.0 * omega.abs() / accel).max(0.0) / 2.0,
            },
            Self::Sine => Profile::Sine {
                omega_amp: omega,
                freq_hz: m.freq_hz,
            },
            Self::IrregularSine => Profile::IrregularSine {
                omega_amp: omega,
                freq_hz: m.freq_hz,
            },
            Self::Step => Profile::Step {
                omega,
                t_step: m.duration_s / 4.0,
            },
            Self::SpeedChange => {
                let (omega0, t0) = (rad_s(m.from_rpm), m.duration_s / 4.0);
                Profile::SpeedChange {
                    omega0,
                    omega1: omega,
                    t0,
                    t1: t0 + ((omega - omega0).abs() / accel).max(m.period_s),
                }
            }
        }
    }

    /// `--freq-hz` is finite and > 0 where this profile is a sine (at 0 its
    /// position is 0/0: every count would be NaN).
    pub fn check_frequency(self, freq_hz: f64) -> anyhow::Result<()> {
        let sine = matches!(self, Self::Sine | Self::IrregularSine);
        if sine && !(freq_hz.is_finite() && freq_hz > 0.0) {
            anyhow::bail!("--freq-hz must be a finite number > 0, got {freq_hz}");
        }
        Ok(())
    }

    /// The name on the command line (and in `evaluate`'s report).
    pub fn name(self) -> String {
        self.to_possible_value()
            .map(|v| v.get_name().to_owned())
            .unwrap_or_default()
    }
}

/// Flags shared by everything that talks to a server instance.
#[derive(Debug, Clone, Args)]
pub struct InstanceArgs {
    /// Server instance: services are `encoder-estimator/<INSTANCE>/...`.
    #[arg(long, default_value = "default")]
    pub instance: String,
}

/// `serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub instance: InstanceArgs,
    /// Number of axes of the paper's drive (8192 counts/rev, T = 150 µs, sslkf) when no --config is given.
    #[arg(long, default_value_t = 8, conflicts_with = "config")]
    pub axes: usize,
    /// Per-axis configuration (TOML); see docs/server.md.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Filter spec for every axis when no --config is given (e.g. `sslkf:p0=800`).
    #[arg(long, default_value = "sslkf", conflicts_with = "config")]
    pub filter: String,
    /// Sampling period in µs when no --config is given (a source must publish at this period).
    #[arg(long, default_value_t = 150.0, conflicts_with = "config")]
    pub period_us: f64,
    /// How the loop waits for frames.
    #[arg(long, value_enum, default_value_t = WaitStrategy::Hybrid)]
    pub wait: WaitStrategy,
    /// CPU to pin the real-time thread to (default: the last core).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (1..=99, cyclictest's -p); 0 keeps SCHED_OTHER.
    /// Default 80 for `event` and `hybrid`; 0 for `spin`, because a thread that
    /// never sleeps at SCHED_FIFO is stalled by the kernel's RT throttling.
    #[arg(long)]
    pub priority: Option<i32>,
    /// Deadline in µs for publish − sample time (default: the period).
    #[arg(long)]
    pub budget_us: Option<f64>,
    /// Hybrid: wake this many µs before the expected frame, then poll (more:
    /// lower p99 latency, more CPU; see docs/performance.md).
    #[arg(long, default_value_t = 50.0)]
    pub margin_us: f64,
    /// Periods without input before every axis is flagged STALE.
    #[arg(long, default_value_t = 3)]
    pub stale_periods: u32,
    /// With two publishers on the instance, follow the other one after this
    /// many ms without a frame of the followed one even though its port still
    /// exists (a stopped or hung source). A source whose port is gone (it
    /// exited or was killed) is replaced at once; a live one never is before
    /// this (see docs/server.md, "One source at a time").
    #[arg(long, default_value_t = 1000)]
    pub switch_after_ms: u64,
    /// Write e2e/compute/wakeup .hgrm, latency.hlog and summary.json here:
    /// created, locked (one running server per directory) and test-written
    /// at start-up, then written every 1 s interval (a killed run leaves
    /// every full interval; `"complete": true` in summary.json marks a clean
    /// exit). A previous run's files there are first moved into
    /// previous/<its start, UTC>/; the 8 most recent previous runs are kept.
    #[arg(long)]
    pub hist_dir: Option<PathBuf>,
    /// fsync the --hist-dir files at most every this many ms (they reach the
    /// kernel every interval whatever this is; fsync guards against an OS
    /// crash or power cut). 0: never fsync.
    #[arg(long, default_value_t = 1000)]
    pub fsync_ms: u64,
    /// Stop after this many input frames, counted by sequence number (processed or lost).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long, value_parser = seconds, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Print the exit summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Serve OpenMetrics text at http://ADDR/metrics (e.g. 127.0.0.1:9464) from a
    /// non-real-time thread; off by default. See docs/observability.md.
    #[arg(long)]
    pub metrics_addr: Option<String>,
    /// With --metrics-addr: keep serving the final values this many seconds
    /// after the run ends (so a scraper reads them); SIGINT/SIGTERM ends it sooner.
    #[arg(long, default_value_t = 0.0, requires = "metrics_addr", value_parser = seconds, allow_negative_numbers = true)]
    pub metrics_linger: f64,
}

/// `source`.
#[derive(Debug, Clone, Args)]
pub struct SourceArgs {
    #[command(flatten)]
    pub instance: InstanceArgs,
    /// Number of axes to publish (with --replay: the file's).
    #[arg(long, default_value_t = 8, conflicts_with = "replay")]
    pub axes: usize,
    /// Publishing period, µs (with --replay only checked: the frames keep
    /// their recorded times).
    #[arg(long, default_value_t = 150.0)]
    pub period_us: f64,
    /// Motion profile of every axis (axis i runs at (1 + i/axes) × the speed).
    #[arg(long, value_enum, default_value_t = ProfileName::Sine, conflicts_with = "replay")]
    pub profile: ProfileName,
    /// Peak speed, r/min.
    #[arg(long, default_value_t = 600.0, conflicts_with = "replay")]
    pub speed_rpm: f64,
    /// Acceleration for ramp and trapezoid, rad/s².
    #[arg(long, default_value_t = 1000.0, conflicts_with = "replay")]
    pub accel: f64,
    /// Frequency of the sine profile (base frequency of irregular-sine), Hz.
    #[arg(long, default_value_t = 1.0, conflicts_with = "replay")]
    pub freq_hz: f64,
    /// Initial speed of the speed-change profile, r/min.
    #[arg(long, default_value_t = 96.0, conflicts_with = "replay")]
    pub from_rpm: f64,
    /// Encoder counts per revolution.
    #[arg(long, default_value_t = 8192, conflicts_with = "replay")]
    pub counts_per_rev: u32,
    /// Publish ă = ff × the true acceleration.
    #[arg(long, default_value_t = 0.0, conflicts_with = "replay")]
    pub ff: f64,
    /// Edge-capture clock, MHz: publish each axis's last-edge age (ABI v2
    /// `edge_age_ns`) quantised to it; 0 publishes "not known" (u32::MAX).
    /// Finding the edges costs ≈ 2 µs an axis a frame (64 axes fit in a
    /// 150 µs period, 128 do not; without edges ≈ 40 ns an axis).
    #[arg(long, default_value_t = 10.0, conflicts_with = "replay")]
    pub edge_clock_mhz: f64,
    /// The simulated encoder's imperfections (default: ideal).
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Stop after this many frames (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub frames: Option<u64>,
    /// CPU to pin to.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (0 keeps SCHED_OTHER).
    #[arg(long, default_value_t = 0)]
    pub priority: i32,
    /// Sequence number of the first frame.
    #[arg(long, default_value_t = 1, conflicts_with = "replay")]
    pub first_sequence: u64,
    /// Publish back to back without sleeping (soak and throughput tests).
    /// Each frame is then stamped when it is sent (paced, `sample_time_ns` is
    /// the instant its counts describe, t0 + k × the period).
    #[arg(long)]
    pub no_pacing: bool,
    /// The bench's side channel: store each frame's publish instant in this
    /// file (made by the bench; one u64 per frame).
    #[arg(long, hide = true, conflicts_with = "replay")]
    pub publish_times: Option<PathBuf>,
    /// Keep the publisher this many ms after the last frame, so the server
    /// reads it (iceoryx2 drops the unread samples of a publisher that left).
    #[arg(long, default_value_t = 100)]
    pub linger_ms: u64,
    /// Print a JSON summary at exit: `frames`, `errors`, `late` (frames
    /// published after the next was due), `simulate_mean_us` and
    /// `simulate_max_us` (the simulation's time a frame), `first_sequence`,
    /// `duration_s`.
    #[arg(long)]
    pub json: bool,
    /// Republish a samples recording (iceoryx2 record file, either representation)
    /// at its recorded timing instead of simulating; sets --axes from the file,
    /// and the recording is the motion (not with the simulation's flags:
    /// --profile, --speed-rpm, --accel, --freq-hz, --from-rpm, --counts-per-rev,
    /// --ff, --edge-clock-mhz, --first-sequence).
    #[arg(long)]
    pub replay: Option<PathBuf>,
    /// With --replay: play back this many times faster (2 = twice as fast).
    #[arg(long, default_value_t = 1.0, requires = "replay")]
    pub speed: f64,
}

/// `bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Frames per wait mode (default: ~30 s at 150 µs).
    #[arg(long, default_value_t = 200_000)]
    pub frames: u64,
    /// Sampling period, µs.
    #[arg(long, default_value_t = 150.0)]
    pub period_us: f64,
    /// Axes per frame.
    #[arg(long, default_value_t = 64)]
    pub axes: usize,
    /// Wait modes to measure (comma-separated; default all three).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [WaitStrategy::Spin, WaitStrategy::Hybrid, WaitStrategy::Event])]
    pub wait: Vec<WaitStrategy>,
    /// Filter spec the server runs.
    #[arg(long, default_value = "sslkf")]
    pub filter: String,
    /// Deadline, µs (default: the period).
    #[arg(long)]
    pub budget_us: Option<f64>,
    /// Keep every histogram (.hgrm, .hlog, summary.json) here.
    #[arg(long)]
    pub hist_dir: Option<PathBuf>,
    /// Draw the latency percentile distributions of server and floor to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Skip the raw iceoryx2 floor measurement.
    #[arg(long)]
    pub no_floor: bool,
    /// Soak: run for this many seconds per mode instead of --frames.
    #[arg(long, value_parser = seconds, allow_negative_numbers = true)]
    pub soak: Option<f64>,
    /// One JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// After the modes, run `cyclictest` (rt-tests) on the server's CPU for as
    /// many loops at the same period, and report its own count over the budget.
    #[arg(long)]
    pub cyclictest: bool,
    /// Prefix of the instance names (default `bench-<pid>`): `<prefix>-<mode>` and `<prefix>-<mode>-floor`.
    #[arg(long)]
    pub instance_prefix: Option<String>,
}

/// `bench-child` (internal).
#[derive(Debug, Clone, Args)]
pub struct BenchChildArgs {
    /// Role: `subscriber` or `forwarder`.
    #[arg(long)]
    pub role: String,
    #[command(flatten)]
    pub instance: InstanceArgs,
    /// Wait mode.
    #[arg(long, value_enum, default_value_t = WaitStrategy::Spin)]
    pub wait: WaitStrategy,
    /// Frames to expect.
    #[arg(long)]
    pub frames: u64,
    /// Axes.
    #[arg(long)]
    pub axes: usize,
    /// Period, µs.
    #[arg(long, default_value_t = 150.0)]
    pub period_us: f64,
    /// CPU to pin to.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Output directory for the measured histogram.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// SCHED_FIFO priority (0 keeps SCHED_OTHER).
    #[arg(long, default_value_t = 0)]
    pub priority: i32,
    /// Subscriber: deadline in µs for delivery latency (default: the period).
    #[arg(long)]
    pub budget_us: Option<f64>,
    /// Safety cap: stop after this many seconds.
    #[arg(long, value_parser = seconds, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Forwarder, hybrid: wake this many µs before the expected frame, then poll.
    #[arg(long, default_value_t = 50.0)]
    pub margin_us: f64,
    /// Subscriber: sequence number of the source's first frame.
    #[arg(long, default_value_t = 1)]
    pub first_sequence: u64,
    /// Subscriber: the file where the source stores each frame's publish
    /// instant (delivery latency = receive − that instant).
    #[arg(long)]
    pub publish_times: Option<PathBuf>,
}

/// `design`.
#[derive(Debug, Clone, Args)]
pub struct DesignArgs {
    /// The filter to design: `sslkf` (default; also `sslkf-f64`) or an `sdkf[:key=value...]`
    /// spec (its steady gain range and the PLL's closed-loop poles). The SSLKF is set by the flags below.
    #[arg(long)]
    pub filter: Option<String>,
    /// Sampling period T, µs [default: 150 for sslkf, 100 for sdkf (Wang & Wan)].
    #[arg(long)]
    pub period_us: Option<f64>,
    /// Real pole p0, rad/s [default: 1000]. Not with a --filter spec that has
    /// keys, nor with sdkf: the spec is the design.
    #[arg(long)]
    pub p0: Option<f64>,
    /// Modulus w of the complex pole pair, rad/s [default: 1000].
    #[arg(long)]
    pub w: Option<f64>,
    /// Angle φ of the complex pole pair, degrees (0 < φ < 90) [default: 40].
    #[arg(long)]
    pub phi_deg: Option<f64>,
    /// Encoder counts per revolution [default: 8192 for sslkf, 10000 for sdkf].
    #[arg(long)]
    pub counts_per_rev: Option<u32>,
    /// Largest speed, r/min (sets kω, eq. 16).
    #[arg(long, default_value_t = 6000.0)]
    pub omega_max_rpm: f64,
    /// Largest acceleration, rad/s² (sets ka, eq. 18).
    #[arg(long, default_value_t = 50_000.0)]
    pub accel_max: f64,
    /// Riccati design: process noise Q[0,0], rad². Any --q-* or --r selects the Riccati design.
    #[arg(long)]
    pub q_theta: Option<f64>,
    /// Riccati design: Q[1,1], (rad/s)².
    #[arg(long)]
    pub q_omega: Option<f64>,
    /// Riccati design: Q[2,2], (rad/s²)².
    #[arg(long)]
    pub q_eps: Option<f64>,
    /// Riccati design: measurement noise variance r, rad².
    #[arg(long)]
    pub r: Option<f64>,
    /// One JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `evaluate`.
#[derive(Debug, Clone, Args)]
#[command(after_long_help = EVALUATE_METRICS)]
pub struct EvaluateArgs {
    /// Motion profile (not with --replay: the recording is the motion).
    #[arg(long, value_enum, default_value_t = ProfileName::Ramp, conflicts_with = "replay")]
    pub profile: ProfileName,
    /// Speed (constant, trapezoid plateau, sine amplitudes, step height), r/min.
    #[arg(long, default_value_t = 600.0, conflicts_with = "replay")]
    pub speed_rpm: f64,
    /// Acceleration for ramp and trapezoid, rad/s².
    #[arg(long, default_value_t = 1000.0, conflicts_with = "replay")]
    pub accel: f64,
    /// Frequency of the sine profile (base frequency of irregular-sine), Hz.
    #[arg(long, default_value_t = 1.0, conflicts_with = "replay")]
    pub freq_hz: f64,
    /// Initial speed of the speed-change profile, r/min (the other profiles start from rest).
    #[arg(long, default_value_t = 96.0, conflicts_with = "replay")]
    pub from_rpm: f64,
    /// Number of samples (overrides --duration-ms).
    #[arg(long, conflicts_with = "replay")]
    pub samples: Option<u64>,
    /// Duration of the run, ms.
    #[arg(
        long,
        default_value_t = 100.0,
        allow_negative_numbers = true,
        conflicts_with = "replay"
    )]
    pub duration_ms: f64,
    /// Encoder counts per revolution (with --replay: the recorded encoder's).
    #[arg(long, default_value_t = 8192)]
    pub counts_per_rev: u32,
    /// Sampling period, µs [default: 150; with --replay: the recording's, and a
    /// value that contradicts it is refused].
    #[arg(long)]
    pub period_us: Option<f64>,
    /// Largest speed of the drive, r/min (SSLKF scaling; the profile must stay
    /// below it; with --replay also the count-jump limit, as in `serve`).
    #[arg(long, default_value_t = 6000.0)]
    pub omega_max_rpm: f64,
    /// Largest acceleration of the drive, rad/s² (with --replay also the limit
    /// of the recorded ă, as in `serve`).
    #[arg(long, default_value_t = 50_000.0)]
    pub accel_max: f64,
    /// Filter specs, comma-separated (repeatable). Default: the papers' comparison.
    #[arg(long)]
    pub filters: Vec<String>,
    /// Edge-capture clock of the simulated encoder, MHz: the filters that use
    /// edge times (`sslkf:edges`, `mt-method`) get the last edge's age
    /// quantised to it; 0 = the source reports no edge times (not with
    /// --replay: a recording has the edge ages its source sent).
    #[arg(long, default_value_t = 10.0, conflicts_with = "replay")]
    pub edge_clock_mhz: f64,
    /// The simulated encoder's imperfections (default: ideal).
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Write one row per sample (`-` for stdout).
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Draw speed and acceleration against time to this PNG (or .jpg, .jpeg,
    /// .bmp: the format follows the extension).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// One JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Run the filters offline on a recorded samples stream (an iceoryx2 record
    /// file, from `record` or `iox2 service record`) instead of a simulated profile.
    /// The encoder and drive flags (--counts-per-rev, --omega-max-rpm,
    /// --accel-max; --period-us) describe the recorded axes; the motion flags
    /// (--profile, --speed-rpm, --accel, --freq-hz, --from-rpm, --samples,
    /// --duration-ms) and --edge-clock-mhz are refused with it.
    #[arg(long)]
    pub replay: Option<PathBuf>,
}

/// Metric definitions shown by `evaluate --help`.
pub const EVALUATE_METRICS: &str = "\
Metrics (SI units), over the samples after the start-up window:
  velocity_rms_error      RMS of (estimated − true) speed, rad/s
  velocity_max_error      largest |estimated − true| speed, rad/s
  lag_s                   the shift L (whole periods, 0 ≤ L ≤ min(200, start-up window))
                          of the true speed that minimises the RMS of
                          estimated(k) − true(k − L); reported as L·T, s
  velocity_noise_rms      RMS of estimated(k) − true(k − L) at that L, rad/s
  acceleration_rms_error  RMS of (estimated − true) acceleration, rad/s²
The start-up window is the first 10 % of the run (at least 20 samples, at
most N − 1); filters start from rest at sample 0 and are stepped for k = 1..=N.
Profiles: trapezoid holds for max(0, D − 2·t1)/2 (t1 = speed/accel, D = the run)
and then rests; step jumps at D/4 (its acceleration is reported as 0: the
impulse is not sampled); speed-change starts at D/4; irregular-sine is
A·(0.6 sin(2πft) + 0.3 sin(2π·2.3ft) + 0.1 sin(2π·5.7ft)), A = --speed-rpm,
f = --freq-hz.
Wang & Wan's runs (10 000 counts/rev, 100 µs: --counts-per-rev 10000 --period-us 100):
  Figs. 2-3  --profile speed-change --from-rpm 96 --speed-rpm 420 --accel 1000 --duration-ms 200
  Fig. 5     --profile sine --speed-rpm 600 --freq-hz 1 --duration-ms 1000, and irregular-sine
  Fig. 6     --profile step --speed-rpm 500 --duration-ms 200
  with --filters sdkf,sdkf:q=const,sdkf:accel=diff";

/// `tune`: talks to a running server's `control` service (iceoryx2 request-response).
///
/// Exit status: 0 done, 1 refused by the server (its message is printed), 2 no server answered
/// within --timeout-ms.
#[derive(Debug, Clone, Args)]
#[command(group(clap::ArgGroup::new("action").required(true).args(["filter", "show", "reset", "reload"])))]
#[command(group(clap::ArgGroup::new("target").args(["axis", "all"])))]
pub struct TuneArgs {
    #[command(flatten)]
    pub instance: InstanceArgs,
    /// The axis: its name or its index (wire order). With --filter or --reset; --show takes it too.
    #[arg(long, conflicts_with = "all")]
    pub axis: Option<String>,
    /// Every axis (with --filter or --reset).
    #[arg(long)]
    pub all: bool,
    /// Replace the axis's filter by this spec, bumplessly (e.g. `sslkf:p0=600,w=600,phi=30`).
    ///
    /// Within one kind (new gains, tau, bw, q) the filter keeps its whole state and only its
    /// coefficients change; to another kind it starts from the old one's position, speed and
    /// acceleration. Either way the axis is flagged RETUNED in the next estimate frame.
    #[arg(long, requires = "target")]
    pub filter: Option<String>,
    /// Print the current design of every axis (or of --axis).
    #[arg(long)]
    pub show: bool,
    /// Re-initialise the axis (or --all) at its next count.
    #[arg(long, requires = "target")]
    pub reset: bool,
    /// Re-read the server's --config file and apply what changed (as SIGHUP does).
    #[arg(long)]
    pub reload: bool,
    /// Give up when no server answers within this many ms (at least 1).
    #[arg(long, default_value_t = 1000)]
    pub timeout_ms: u64,
    /// One JSON object on stdout (--show: a list of the axes' designs).
    #[arg(long)]
    pub json: bool,
}

/// `monitor`.
#[derive(Debug, Clone, Args)]
pub struct MonitorArgs {
    #[command(flatten)]
    pub instance: InstanceArgs,
    /// Stop after this many lines (with --all: this many rounds of one line per instance).
    #[arg(long)]
    pub count: Option<u64>,
    /// Give up when no stats arrive within this many seconds (with --all: when
    /// no instance is visible within this many seconds).
    #[arg(long, default_value_t = 3.0, value_parser = seconds, allow_negative_numbers = true)]
    pub timeout: f64,
    /// One JSON object per line.
    #[arg(long)]
    pub json: bool,
    /// Every instance visible (each `encoder-estimator/*/stats` service, local
    /// or through the zenoh tunnel): once a second one line per instance with
    /// its axes, frames, misses, lost, e2e and compute p99, and the age of its
    /// last stats sample.
    #[arg(long, conflicts_with = "instance")]
    pub all: bool,
}

/// Data representation of a record file (the names `iox2 service record` uses).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RecordFormat {
    /// Hex text after a TOML header (iceoryx2's default).
    #[value(name = "HUMANREADABLE", alias = "human-readable")]
    HumanReadable,
    /// Raw bytes.
    #[value(name = "IOX2DUMP", alias = "iox2dump")]
    Iox2Dump,
}

/// `record`.
#[derive(Debug, Clone, Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub instance: InstanceArgs,
    /// Directory for `samples.iox2` and `estimates.iox2` (created; existing files are refused).
    #[arg(long)]
    pub out: PathBuf,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long, value_parser = seconds, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Data representation of the files.
    #[arg(long, value_enum, default_value_t = RecordFormat::HumanReadable)]
    pub format: RecordFormat,
    /// Stop after this many samples frames (at least 1).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Give up when no frame arrives within this many seconds, and with
    /// --frames when none arrives for this long before the count is reached
    /// (exit 1; the files keep what was recorded).
    #[arg(long, default_value_t = 10.0, value_parser = seconds, allow_negative_numbers = true)]
    pub timeout: f64,
    /// SCHED_FIFO priority of the recorder's receiving thread (0 keeps
    /// SCHED_OTHER; where SCHED_FIFO is not permitted it says so and runs
    /// SCHED_OTHER). A receiver that is not scheduled for 64 periods loses
    /// frames (its subscriber buffers hold 64), and the recording then ends
    /// with exit 1 saying how many; the files are written by a separate
    /// SCHED_OTHER thread, so a stalled disk does not delay it.
    #[arg(long, default_value_t = 70)]
    pub priority: i32,
    /// CPU to pin the recorder's receiving thread to (the writer may run on any).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// One JSON object on stdout at the end.
    #[arg(long)]
    pub json: bool,
}

/// `check`.
#[derive(Debug, Clone, Args)]
pub struct CheckArgs {
    /// CPU to measure on (default: the one `serve` would use, the last core).
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Period of the timer measurement, µs.
    #[arg(long, default_value_t = 150.0)]
    pub period_us: f64,
    /// Length of the timer measurement, s.
    #[arg(long, default_value_t = 2.0, value_parser = seconds, allow_negative_numbers = true)]
    pub duration: f64,
    /// SCHED_FIFO priority of the measuring thread (0: SCHED_OTHER).
    #[arg(long, default_value_t = 80)]
    pub priority: i32,
    /// One JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reparse(argv: Vec<String>) -> Command {
        let mut full = vec!["encoder-estimator".to_owned()];
        full.extend(argv);
        Cli::try_parse_from(full).expect("argv parses").command
    }

    #[test]
    fn serve_args_argv_round_trips_works() {
        let mut sut = defaults::<ServeArgs>(&[]);
        sut.instance.instance = "x-1".into();
        sut.axes = 17;
        sut.filter = "sslkf:p0=900,w=900".into();
        sut.wait = WaitStrategy::Event;
        sut.cpu = Some(1);
        sut.priority = Some(7);
        sut.budget_us = Some(120.5);
        sut.hist_dir = Some("/tmp/h d".into());
        sut.frames = Some(99);
        sut.duration = Some(2.5);
        sut.json = true;
        sut.metrics_addr = Some("127.0.0.1:9464".into());
        let Command::Serve(back) = reparse(sut.argv()) else {
            panic!("not serve")
        };
        assert_eq!(format!("{back:?}"), format!("{sut:?}"));
    }

    #[test]
    fn source_args_argv_round_trips_works() {
        let mut sut = defaults::<SourceArgs>(&[]);
        sut.frames = Some(5);
        sut.cpu = Some(0);
        sut.priority = 70;
        sut.no_pacing = true;
        sut.replay = Some("/tmp/r e/samples.iox2".into());
        sut.speed = 2.5;
        let Command::Source(back) = reparse(sut.argv()) else {
            panic!("not source")
        };
        assert_eq!(format!("{back:?}"), format!("{sut:?}"));
        // Without --replay: --axes and the motion are given, --speed is not.
        sut.replay = None;
        sut.speed = 1.0;
        sut.axes = 3;
        sut.profile = ProfileName::Trapezoid;
        sut.ff = 0.5;
        sut.edge_clock_mhz = 2.5;
        sut.first_sequence = 9;
        let Command::Source(back) = reparse(sut.argv()) else {
            panic!("not source")
        };
        assert_eq!(format!("{back:?}"), format!("{sut:?}"));
    }

    #[test]
    fn profile_names_are_the_command_line_ones_works() {
        // The names README, docs and scripts pass to `--profile`, and
        // `evaluate --json` reports as "profile".
        let named = [
            (ProfileName::Constant, "constant"),
            (ProfileName::Ramp, "ramp"),
            (ProfileName::Trapezoid, "trapezoid"),
            (ProfileName::Sine, "sine"),
            (ProfileName::Step, "step"),
            (ProfileName::SpeedChange, "speed-change"),
            (ProfileName::IrregularSine, "irregular-sine"),
        ];
        assert_eq!(named.len(), ProfileName::value_variants().len());
        for (profile, name) in named {
            assert_eq!(profile.name(), name);
            let mut sut = defaults::<SourceArgs>(&[]);
            sut.profile = profile;
            let Command::Source(back) = reparse(sut.argv()) else {
                panic!("not source")
            };
            assert_eq!(back.profile, profile, "{name}");
        }
    }

    #[test]
    fn bench_child_args_argv_round_trips_works() {
        let mut sut =
            defaults::<BenchChildArgs>(&["--role", "forwarder", "--frames", "1", "--axes", "1"]);
        sut.role = "subscriber".into();
        sut.frames = 1234;
        sut.axes = 64;
        sut.out = Some("/tmp/o".into());
        sut.budget_us = Some(150.0);
        sut.duration = Some(61.5);
        sut.wait = WaitStrategy::Hybrid;
        let Command::BenchChild(back) = reparse(sut.argv()) else {
            panic!("not bench-child")
        };
        assert_eq!(format!("{back:?}"), format!("{sut:?}"));
    }
}
