//! Recordings of the `samples` and `estimates` services in iceoryx2's own
//! record format — the files `iox2 service record` writes (iceoryx2-cli
//! 0.10), read and written with iceoryx2's userland record-and-replay crate,
//! so files from either tool are interchangeable.
//!
//! A file is a record header (the service name, the iceoryx2 version and the
//! payload, user-header and system-header type details) and one record per
//! received sample: a timestamp in **milliseconds** since the recording
//! started, then the raw bytes of iceoryx2's system header, of our user header
//! and of the payload slice. Two representations: `HUMANREADABLE` (a TOML
//! header, the marker line `### Recorded Data Start ###`, then hex text) and
//! `IOX2DUMP` (the header struct and length-prefixed records as raw bytes, for
//! the same iceoryx2 version and architecture). [`Recording::open`] tells them
//! apart by the marker.
//!
//! The millisecond timestamps are too coarse for a 150 µs period: replay
//! uses the `sample_time_ns` in each frame's header instead.

use crate::ipc::abi::{
    AXIS_ESTIMATE_TYPE_NAME, AXIS_SAMPLE_TYPE_NAME, AxisEstimate, AxisSample,
    ESTIMATE_HEADER_TYPE_NAME, EstimateHeader, SAMPLE_HEADER_TYPE_NAME, SampleHeader,
};
use iceoryx2::prelude::{SemanticString, ServiceName};
use iceoryx2_userland_record_and_replay::prelude::{
    DataRepresentation, FilePath, RawRecord, Record, RecorderBuilder, ReplayerOpener, ServiceTypes,
};
use iceoryx2_userland_record_and_replay::recorder::Recorder;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The line after the TOML header of a `HUMANREADABLE` file.
const HUMAN_READABLE_MARKER: &[u8] = b"### Recorded Data Start ###";

/// Why a recording could not be read or written.
#[derive(Debug)]
pub struct RecordError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub reason: String,
}

impl core::fmt::Display for RecordError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.reason)
    }
}

impl std::error::Error for RecordError {}

fn err(path: &Path, reason: impl Into<String>) -> RecordError {
    RecordError {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

fn file_path(path: &Path) -> Result<FilePath, RecordError> {
    let text = path.to_str().ok_or_else(|| err(path, "not a UTF-8 path"))?;
    FilePath::new(text.as_bytes()).map_err(|e| err(path, format!("not a valid file path ({e:?})")))
}

/// The two representations iceoryx2 writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Representation {
    /// Hex text after a TOML header (`HUMANREADABLE`, iceoryx2's default).
    HumanReadable,
    /// Raw bytes (`IOX2DUMP`).
    Iox2Dump,
}

impl Representation {
    fn iceoryx2(self) -> DataRepresentation {
        match self {
            Self::HumanReadable => DataRepresentation::HumanReadable,
            Self::Iox2Dump => DataRepresentation::Iox2Dump,
        }
    }

    /// Which one `path` is: `HUMANREADABLE` has the marker line after its header.
    pub fn detect(path: &Path) -> Result<Self, RecordError> {
        use std::io::Read;
        let mut head = Vec::new();
        std::fs::File::open(path)
            .and_then(|f| f.take(1 << 16).read_to_end(&mut head))
            .map_err(|e| err(path, e.to_string()))?;
        let human = head
            .windows(HUMAN_READABLE_MARKER.len())
            .any(|w| w == HUMAN_READABLE_MARKER);
        Ok(if human {
            Self::HumanReadable
        } else {
            Self::Iox2Dump
        })
    }
}

/// A whole recording in memory.
#[derive(Debug)]
pub struct Recording {
    /// The recorded service (`encoder-estimator/<instance>/samples`, ...).
    pub service_name: String,
    /// Type name of the payload elements.
    pub payload_type: String,
    /// Size of one payload element, bytes.
    pub payload_size: usize,
    /// Type name of the user header.
    pub user_header_type: String,
    /// The file's representation.
    pub representation: Representation,
    /// Every record, in file order.
    pub records: Vec<Record>,
}

impl Recording {
    /// Reads a whole file (either representation).
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let representation = Representation::detect(path)?;
        let replayer = ReplayerOpener::new(&file_path(path)?)
            .data_representation(representation.iceoryx2())
            .open()
            .map_err(|e| err(path, format!("not an iceoryx2 record file ({e:?})")))?;
        let header = replayer.header().clone();
        let records = replayer
            .read_into_buffer()
            .map_err(|e| err(path, format!("corrupted record ({e:?})")))?;
        let types = &header.details.types;
        Ok(Self {
            service_name: header.service_name.as_str().to_owned(),
            payload_type: types.payload.type_name().to_string(),
            payload_size: types.payload.size(),
            user_header_type: types.user_header.type_name().to_string(),
            representation,
            records,
        })
    }

    fn expect_types(&self, payload: &str, header: &str) -> Result<(), String> {
        if self.payload_type != payload || self.user_header_type != header {
            return Err(format!(
                "service `{}` records {}/{}, not {payload}/{header}",
                self.service_name, self.user_header_type, self.payload_type
            ));
        }
        Ok(())
    }

    /// The sample frames of a `samples` recording.
    pub fn sample_frames(&self) -> Result<Vec<SampleFrameRecord>, String> {
        self.expect_types(AXIS_SAMPLE_TYPE_NAME, SAMPLE_HEADER_TYPE_NAME)?;
        self.records
            .iter()
            .map(|r| {
                let header = decode_sample_header(&r.user_header)?;
                let samples = r
                    .payload
                    .chunks_exact(core::mem::size_of::<AxisSample>())
                    .map(|c| AxisSample {
                        count: i32::from_le_bytes(c[0..4].try_into().expect("4 bytes")),
                        expected_accel: f32::from_le_bytes(c[4..8].try_into().expect("4 bytes")),
                        edge_age_ns: u32::from_le_bytes(c[8..12].try_into().expect("4 bytes")),
                        reserved: u32::from_le_bytes(c[12..16].try_into().expect("4 bytes")),
                    })
                    .collect();
                Ok(SampleFrameRecord {
                    timestamp: r.timestamp,
                    origin: origin_of(&r.system_header),
                    header,
                    samples,
                })
            })
            .collect()
    }

    /// The estimate frames of an `estimates` recording.
    pub fn estimate_frames(&self) -> Result<Vec<EstimateFrameRecord>, String> {
        self.expect_types(AXIS_ESTIMATE_TYPE_NAME, ESTIMATE_HEADER_TYPE_NAME)?;
        self.records
            .iter()
            .map(|r| {
                let header = decode_estimate_header(&r.user_header)?;
                let estimates = r
                    .payload
                    .chunks_exact(24)
                    .map(|c| AxisEstimate {
                        position: f64::from_le_bytes(c[0..8].try_into().expect("8 bytes")),
                        velocity: f32::from_le_bytes(c[8..12].try_into().expect("4 bytes")),
                        acceleration: f32::from_le_bytes(c[12..16].try_into().expect("4 bytes")),
                        status: u32::from_le_bytes(c[16..20].try_into().expect("4 bytes")),
                        reserved: u32::from_le_bytes(c[20..24].try_into().expect("4 bytes")),
                    })
                    .collect();
                Ok(EstimateFrameRecord {
                    timestamp: r.timestamp,
                    header,
                    estimates,
                })
            })
            .collect()
    }
}

/// The publisher a record came from: iceoryx2's system header without its
/// last two fields (`number_of_elements`, `payload_offset`), i.e. the node and
/// publisher-port ids. A change means a new source.
fn origin_of(system_header: &[u8]) -> Vec<u8> {
    system_header[..system_header.len().saturating_sub(16)].to_vec()
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn decode_sample_header(b: &[u8]) -> Result<SampleHeader, String> {
    if b.len() != size_of::<SampleHeader>() {
        return Err(format!("a sample header of {} bytes", b.len()));
    }
    Ok(SampleHeader {
        sequence: u64_at(b, 0),
        sample_time_ns: u64_at(b, 8),
        axis_count: u32_at(b, 16),
        flags: u32_at(b, 20),
        abi_version: u32_at(b, 24),
        reserved: u32_at(b, 28),
    })
}

fn decode_estimate_header(b: &[u8]) -> Result<EstimateHeader, String> {
    if b.len() != size_of::<EstimateHeader>() {
        return Err(format!("an estimate header of {} bytes", b.len()));
    }
    Ok(EstimateHeader {
        sequence: u64_at(b, 0),
        sample_time_ns: u64_at(b, 8),
        receive_time_ns: u64_at(b, 16),
        publish_time_ns: u64_at(b, 24),
        output_sequence: u64_at(b, 32),
        compute_ns: u32_at(b, 40),
        flags: u32_at(b, 44),
        axis_count: u32_at(b, 48),
        abi_version: u32_at(b, 52),
    })
}

/// The bytes of a [`SampleHeader`] as they lie in shared memory (little-endian, no padding).
pub fn sample_header_bytes(h: &SampleHeader) -> Vec<u8> {
    let mut v = Vec::with_capacity(32);
    v.extend_from_slice(&h.sequence.to_le_bytes());
    v.extend_from_slice(&h.sample_time_ns.to_le_bytes());
    v.extend_from_slice(&h.axis_count.to_le_bytes());
    v.extend_from_slice(&h.flags.to_le_bytes());
    v.extend_from_slice(&h.abi_version.to_le_bytes());
    v.extend_from_slice(&h.reserved.to_le_bytes());
    v
}

/// The bytes of a sample slice as they lie in shared memory.
pub fn samples_bytes(s: &[AxisSample]) -> Vec<u8> {
    s.iter()
        .flat_map(|a| {
            let mut b = [0u8; core::mem::size_of::<AxisSample>()];
            b[..4].copy_from_slice(&a.count.to_le_bytes());
            b[4..8].copy_from_slice(&a.expected_accel.to_le_bytes());
            b[8..12].copy_from_slice(&a.edge_age_ns.to_le_bytes());
            b[12..].copy_from_slice(&a.reserved.to_le_bytes());
            b
        })
        .collect()
}

/// The bytes of an [`EstimateHeader`] as they lie in shared memory.
pub fn estimate_header_bytes(h: &EstimateHeader) -> Vec<u8> {
    let mut v = Vec::with_capacity(56);
    for x in [
        h.sequence,
        h.sample_time_ns,
        h.receive_time_ns,
        h.publish_time_ns,
        h.output_sequence,
    ] {
        v.extend_from_slice(&x.to_le_bytes());
    }
    for x in [h.compute_ns, h.flags, h.axis_count, h.abi_version] {
        v.extend_from_slice(&x.to_le_bytes());
    }
    v
}

/// The bytes of an estimate slice as they lie in shared memory.
pub fn estimates_bytes(s: &[AxisEstimate]) -> Vec<u8> {
    let mut v = Vec::with_capacity(24 * s.len());
    for e in s {
        v.extend_from_slice(&e.position.to_le_bytes());
        v.extend_from_slice(&e.velocity.to_le_bytes());
        v.extend_from_slice(&e.acceleration.to_le_bytes());
        v.extend_from_slice(&e.status.to_le_bytes());
        v.extend_from_slice(&e.reserved.to_le_bytes());
    }
    v
}

/// One recorded sample frame.
#[derive(Debug, Clone)]
pub struct SampleFrameRecord {
    /// Since the recording started (ms resolution).
    pub timestamp: Duration,
    /// Identity of the publisher (see [`Recording::sample_frames`]).
    pub origin: Vec<u8>,
    /// The frame's header.
    pub header: SampleHeader,
    /// Its axes.
    pub samples: Vec<AxisSample>,
}

/// One recorded estimate frame.
#[derive(Debug, Clone)]
pub struct EstimateFrameRecord {
    /// Since the recording started (ms resolution).
    pub timestamp: Duration,
    /// The frame's header.
    pub header: EstimateHeader,
    /// Its axes.
    pub estimates: Vec<AxisEstimate>,
}

/// Writes one service's records, as `iox2 service record` does.
#[derive(Debug)]
pub struct RecordWriter {
    recorder: Recorder,
    path: PathBuf,
    /// Records written.
    pub written: u64,
}

impl RecordWriter {
    /// Creates `path` (refused if it exists) for `service` with the service's own
    /// type details (take them from its static config, as the iox2 CLI does).
    pub fn create(
        path: &Path,
        service: &str,
        types: ServiceTypes,
        representation: Representation,
    ) -> Result<Self, RecordError> {
        let name = ServiceName::new(service)
            .map_err(|e| err(path, format!("service name `{service}` ({e:?})")))?;
        let recorder = RecorderBuilder::new(&types)
            .data_representation(representation.iceoryx2())
            .create(&file_path(path)?, &name)
            .map_err(|e| err(path, format!("cannot create ({e:?})")))?;
        Ok(Self {
            recorder,
            path: path.to_owned(),
            written: 0,
        })
    }

    /// Appends one record.
    pub fn write(
        &mut self,
        timestamp: Duration,
        system_header: &[u8],
        user_header: &[u8],
        payload: &[u8],
    ) -> Result<(), RecordError> {
        self.recorder
            .write(RawRecord {
                timestamp,
                system_header,
                user_header,
                payload,
            })
            .map_err(|e| err(&self.path, format!("cannot write a record ({e:?})")))?;
        self.written += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::*;

    /// The type details iceoryx2 computes for our samples service (a
    /// process-local service: nothing in shared memory).
    fn sample_types() -> ServiceTypes {
        crate::ipc::client::quiet_iceoryx2_logs();
        let node = NodeBuilder::new().create::<local::Service>().unwrap();
        let name = ServiceName::new("record-test/samples").unwrap();
        let svc = node
            .service_builder(&name)
            .publish_subscribe::<[AxisSample]>()
            .user_header::<SampleHeader>()
            .create()
            .unwrap();
        let d = svc.static_config().message_type_details();
        ServiceTypes {
            payload: d.payload,
            user_header: d.user_header,
            system_header: d.header,
        }
    }

    fn frames() -> Vec<(SampleHeader, Vec<AxisSample>)> {
        (0..50u64)
            .map(|k| {
                let h = SampleHeader {
                    sequence: 1 + k + k / 10, // with gaps
                    sample_time_ns: 1_000_000_000 + k * 150_000,
                    axis_count: 3,
                    flags: u32::from(k == 7),
                    abi_version: crate::ipc::abi::ABI_VERSION,
                    reserved: 0,
                };
                let s = (0..3)
                    .map(|a| AxisSample {
                        count: (k as i32 - 25) * (a + 1) * 1000 + i32::MIN / 3 * a,
                        expected_accel: if a == 2 { f32::NAN } else { k as f32 * -0.5 },
                        edge_age_ns: if a == 1 { k as u32 * 1000 } else { u32::MAX },
                        reserved: 0,
                    })
                    .collect();
                (h, s)
            })
            .collect()
    }

    #[test]
    fn record_files_read_back_identically_works() {
        let types = sample_types();
        let system = vec![0xabu8; types.system_header.size()];
        for rep in [Representation::HumanReadable, Representation::Iox2Dump] {
            let path = std::env::temp_dir().join(format!(
                "ee-record-test-{}-{rep:?}.iox2",
                std::process::id()
            ));
            let _ = std::fs::remove_file(&path);
            let mut sut =
                RecordWriter::create(&path, "encoder-estimator/x/samples", types.clone(), rep)
                    .unwrap();
            let want = frames();
            for (k, (h, s)) in want.iter().enumerate() {
                sut.write(
                    Duration::from_millis(k as u64 / 7),
                    &system,
                    &sample_header_bytes(h),
                    &samples_bytes(s),
                )
                .unwrap();
            }
            drop(sut);
            let back = Recording::open(&path).unwrap();
            assert_eq!(back.representation, rep);
            assert_eq!(back.service_name, "encoder-estimator/x/samples");
            assert_eq!(back.payload_type, AXIS_SAMPLE_TYPE_NAME);
            assert_eq!(back.user_header_type, SAMPLE_HEADER_TYPE_NAME);
            let got = back.sample_frames().unwrap();
            assert_eq!(got.len(), want.len());
            for (k, (g, (h, s))) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.header, *h);
                assert_eq!(g.timestamp, Duration::from_millis(k as u64 / 7));
                assert_eq!(g.origin, system[..system.len() - 16]);
                // Bit for bit, NaN included.
                let bits = |v: &[AxisSample]| -> Vec<(i32, u32)> {
                    v.iter()
                        .map(|a| (a.count, a.expected_accel.to_bits()))
                        .collect()
                };
                assert_eq!(bits(&g.samples), bits(s));
            }
            // Not an estimates recording.
            assert!(back.estimate_frames().is_err());
            let _ = std::fs::remove_file(&path);
        }
    }

    #[test]
    fn estimate_bytes_round_trip_works() {
        let h = EstimateHeader {
            sequence: 9,
            sample_time_ns: 8,
            receive_time_ns: 7,
            publish_time_ns: 6,
            output_sequence: 5,
            compute_ns: 4,
            flags: 3,
            axis_count: 1,
            abi_version: crate::ipc::abi::ABI_VERSION,
        };
        assert_eq!(decode_estimate_header(&estimate_header_bytes(&h)), Ok(h));
        assert_eq!(estimate_header_bytes(&h).len(), size_of::<EstimateHeader>());
        let e = [AxisEstimate {
            position: -1.5e300,
            velocity: 3.25,
            acceleration: f32::MIN_POSITIVE,
            status: 0x21,
            reserved: 0,
        }];
        assert_eq!(estimates_bytes(&e).len(), size_of::<AxisEstimate>());
    }
}
