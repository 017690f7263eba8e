//! libFuzzer target: bytes → a stream of (header, samples) frames through
//! `FrameProcessor::process`, for a filter chosen by the first byte. Panics
//! (including arithmetic overflow: cargo fuzz builds with debug assertions),
//! non-finite estimates and REJECTED/flag inconsistencies are crashes.
//! Run: `.ci/fuzz` (both targets, time-boxed, stable toolchain), or
//! `cargo fuzz run --sanitizer none frame fuzz/corpus/frame fuzz/seeds/frame`.
#![no_main]

use encoder_estimator::filter::{AxisConfig, FilterSpec};
use encoder_estimator::ipc::abi::{ABI_VERSION, AxisSample, SampleHeader, axis_status};
use encoder_estimator::config::AxisSetup;
use encoder_estimator::rt::frame::{FrameProcessor, Outcome, Retune};
use libfuzzer_sys::fuzz_target;

const FILTERS: [&str; 11] = [
    "sslkf",
    "sslkf-f64",
    "sdkf",
    "m-method",
    "iir:tau=2",
    "pll:bw=1000",
    "sslkf:edges",
    "sslkf-f64:edges",
    "mt-method",
    "sslkf:p0=600,w=600,phi=30",
    "sdkf:q=const,time=periods",
];

/// Reads little-endian integers from the input; zeros once it runs out.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0; N];
        let n = N.min(self.0.len());
        out[..n].copy_from_slice(&self.0[..n]);
        self.0 = &self.0[n..];
        out
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
}

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes(data);
    let spec = FILTERS[usize::from(b.u8()) % FILTERS.len()];
    let n = usize::from(b.u8() % 8) + 1;
    let axis = AxisConfig::PAPER_DRIVE;
    let setups = AxisSetup::uniform(n, axis, &FilterSpec::parse(spec).unwrap());
    let mut sut = FrameProcessor::new(&setups).unwrap();
    while !b.0.is_empty() {
        // Control byte: bit 0 valid ABI, bit 1 axis_count = n, bit 2 len = n,
        // bit 3 mark stale, bit 4 a retune first (filter byte, axis mask byte:
        // axes in any order, some the processor may not have).
        let control = b.u8();
        if control & 16 != 0 {
            let spec = FilterSpec::parse(FILTERS[usize::from(b.u8()) % FILTERS.len()]).unwrap();
            let mask = b.u8();
            let axes: Vec<usize> = (0..8).rev().filter(|i| mask & (1 << i) != 0).collect();
            if let Ok(mut change) = Retune::new(axes.clone(), n, &spec, &axis) {
                let banks = sut.banks();
                sut.apply_retune(&mut change);
                let fits = !axes.is_empty() && axes.iter().all(|&a| a < n);
                assert_eq!(change.applied(), fits, "retune of {axes:?} of {n} axes");
                assert!(sut.banks() <= n, "{} banks for {n} axes", sut.banks());
                if !fits {
                    assert_eq!(sut.banks(), banks);
                }
            }
        }
        let header = SampleHeader {
            sequence: b.u64(),
            sample_time_ns: 0,
            axis_count: if control & 2 != 0 { n as u32 } else { b.u32() },
            flags: b.u32(),
            abi_version: if control & 1 != 0 { ABI_VERSION } else { b.u32() },
            reserved: 0,
        };
        let len = if control & 4 != 0 { n } else { usize::from(b.u8()) % (2 * n + 1) };
        let samples: Vec<AxisSample> = (0..len)
            .map(|_| AxisSample {
                count: b.u32() as i32,
                expected_accel: f32::from_bits(b.u32()),
                edge_age_ns: b.u32(),
                reserved: 0,
            })
            .collect();
        if control & 8 != 0 {
            sut.mark_stale();
        }
        let ok = header.abi_version == ABI_VERSION
            && header.axis_count as usize == n
            && samples.len() == n;
        match sut.process(&header, &samples) {
            Outcome::Rejected(_) => assert!(!ok, "rejected a well-formed frame"),
            Outcome::Duplicate | Outcome::Late => assert!(ok),
            Outcome::Updated { .. } => {
                assert!(ok, "accepted a malformed frame");
                for (e, s) in sut.estimates().iter().zip(&samples) {
                    assert!(e.position.is_finite() && e.velocity.is_finite() && e.acceleration.is_finite());
                    let bad = !s.expected_accel.is_finite() || s.expected_accel.abs() > axis.accel_max as f32;
                    assert_eq!(e.status & axis_status::INVALID_INPUT != 0, bad);
                    if e.status & axis_status::COUNT_JUMP != 0 {
                        assert!(e.status & axis_status::REINIT != 0);
                    }
                }
            }
        }
    }
});
