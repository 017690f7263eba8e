//! Recordings of the `samples` and `estimates` services in iceoryx2's own
//! record format — the files `iox2 service record` writes (iceoryx2-cli
//! 0.10), written with iceoryx2's userland record-and-replay crate, whose
//! reader parses a file's header, so files from either tool are
//! interchangeable (the records are decoded here: [`Recording::open`]).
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

mod bytes;
mod file;

pub use bytes::{estimate_header_bytes, estimates_bytes, sample_header_bytes, samples_bytes};
pub use file::{HEADER_PREFIX_BYTES, InvalidRecord, validate};

use crate::ipc::abi::{
    AXIS_ESTIMATE_TYPE_NAME, AXIS_SAMPLE_TYPE_NAME, AxisEstimate, AxisSample,
    ESTIMATE_HEADER_TYPE_NAME, EstimateHeader, SAMPLE_HEADER_TYPE_NAME, SampleHeader,
};
use bytes::{
    decode_estimate, decode_estimate_header, decode_sample, decode_sample_header, origin_of,
};
use file::{HUMAN_READABLE_MARKER, TypeSizes, check_header, walk};
use iceoryx2::prelude::{SemanticString, ServiceName};
use iceoryx2::service::static_config::message_type_details::TypeVariant;
use iceoryx2_userland_record_and_replay::prelude::{
    DataRepresentation, FilePath, RawRecord, Record, RecorderBuilder, ReplayerOpener, ServiceTypes,
};
use iceoryx2_userland_record_and_replay::recorder::Recorder;
use std::path::{Path, PathBuf};
use std::time::Duration;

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

/// Why [`Recording::sample_frames`] or [`Recording::estimate_frames`] could
/// not decode a recording's frames.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum FrameError {
    /// The recording is of another service: its (user header, payload) type
    /// names are not the ones asked for.
    WrongTypes {
        /// The recorded service.
        service: String,
        /// The recording's (user header, payload) type names.
        found: (String, String),
        /// The (user header, payload) type names asked for.
        expected: (&'static str, &'static str),
    },
    /// A record's user header is not the size of the header type.
    HeaderSize {
        /// The record, from 0, in file order.
        record: usize,
        /// Its user header's length, bytes.
        len: usize,
        /// The header type's size, bytes.
        expected: usize,
    },
}

impl core::fmt::Display for FrameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::WrongTypes {
                service,
                found,
                expected,
            } => write!(
                f,
                "service `{service}` records {}/{}, not {}/{}",
                found.0, found.1, expected.0, expected.1
            ),
            Self::HeaderSize {
                record,
                len,
                expected,
            } => write!(
                f,
                "record {record} has a user header of {len} bytes, not {expected}"
            ),
        }
    }
}

impl std::error::Error for FrameError {}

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
        open_regular(path)?
            .take(HEADER_PREFIX_BYTES as u64)
            .read_to_end(&mut head)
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
    /// Reads a whole file (either representation). The file is checked by
    /// [`validate`], which also finds its records; iceoryx2's reader parses
    /// only the header (the type details), and the records are decoded from
    /// the bytes already in memory: its reader makes one `read(2)` per byte
    /// of a `HUMANREADABLE` file (36 s for 34 MB, 51 000 frames of 8 axes).
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        use std::io::Read;
        use std::os::fd::AsRawFd;
        let invalid = |reason| {
            err(
                path,
                format!("not an iceoryx2 record file of this build: {reason}"),
            )
        };
        let mut file = open_regular(path)?;
        // The header first, from a bounded prefix: a file that is no recording
        // is refused there, in milliseconds, whatever its size.
        let mut bytes = Vec::with_capacity(
            HEADER_PREFIX_BYTES.min(
                file.metadata()
                    .map_or(0, |m| usize::try_from(m.len()).unwrap_or(usize::MAX)),
            ),
        );
        (&mut file)
            .take(HEADER_PREFIX_BYTES as u64)
            .read_to_end(&mut bytes)
            .map_err(|e| err(path, e.to_string()))?;
        if bytes.len() == HEADER_PREFIX_BYTES {
            check_header(&bytes).map_err(invalid)?;
            file.read_to_end(&mut bytes)
                .map_err(|e| err(path, e.to_string()))?;
        }
        // iceoryx2 opens a path: this descriptor's, so that the header it
        // parses is the one checked here even if `path` is replaced meanwhile.
        let fd_path = PathBuf::from(format!("/proc/self/fd/{}", file.as_raw_fd()));
        let header_path = if fd_path.exists() {
            fd_path
        } else {
            path.to_owned()
        };
        let mut found = Vec::new();
        let representation = walk(&bytes, &mut |r| found.push(r)).map_err(invalid)?;
        let replayer = ReplayerOpener::new(&file_path(&header_path)?)
            .data_representation(representation.iceoryx2())
            .open()
            .map_err(|e| err(path, format!("not an iceoryx2 record file ({e:?})")))?;
        let header = replayer.header().clone();
        let types = &header.details.types;
        let sizes = TypeSizes {
            system_header: types.system_header.size() as u64,
            user_header: types.user_header.size() as u64,
            payload: types.payload.size() as u64,
            payload_dynamic: types.payload.variant() == TypeVariant::Dynamic,
        };
        let records = found
            .iter()
            .enumerate()
            .map(|(i, r)| r.decode(representation, sizes, i as u64))
            .collect::<Result<Vec<_>, _>>()
            .map_err(invalid)?;
        Ok(Self {
            service_name: header.service_name.as_str().to_owned(),
            payload_type: types.payload.type_name().to_string(),
            payload_size: types.payload.size(),
            user_header_type: types.user_header.type_name().to_string(),
            representation,
            records,
        })
    }

    fn expect_types(
        &self,
        payload: &'static str,
        user_header: &'static str,
    ) -> Result<(), FrameError> {
        if self.payload_type != payload || self.user_header_type != user_header {
            return Err(FrameError::WrongTypes {
                service: self.service_name.clone(),
                found: (self.user_header_type.clone(), self.payload_type.clone()),
                expected: (user_header, payload),
            });
        }
        Ok(())
    }

    /// The sample frames of a `samples` recording.
    pub fn sample_frames(&self) -> Result<Vec<SampleFrameRecord>, FrameError> {
        let types = (AXIS_SAMPLE_TYPE_NAME, SAMPLE_HEADER_TYPE_NAME);
        self.frames(
            types,
            decode_sample_header,
            decode_sample,
            |r, header, samples| SampleFrameRecord {
                timestamp: r.timestamp,
                origin: origin_of(&r.system_header),
                header,
                samples,
            },
        )
    }

    /// The estimate frames of an `estimates` recording.
    pub fn estimate_frames(&self) -> Result<Vec<EstimateFrameRecord>, FrameError> {
        let types = (AXIS_ESTIMATE_TYPE_NAME, ESTIMATE_HEADER_TYPE_NAME);
        self.frames(
            types,
            decode_estimate_header,
            decode_estimate,
            |r, header, estimates| EstimateFrameRecord {
                timestamp: r.timestamp,
                header,
                estimates,
            },
        )
    }

    /// Every record decoded as a frame of payload elements `E` (`element`
    /// decodes one, `size_of::<E>()` bytes) under a user header `H`, once the
    /// recording's `(payload, user header)` type names are checked.
    fn frames<H, E, F>(
        &self,
        (payload, user_header): (&'static str, &'static str),
        header: fn(usize, &[u8]) -> Result<H, FrameError>,
        element: fn(&[u8]) -> E,
        frame: impl Fn(&Record, H, Vec<E>) -> F,
    ) -> Result<Vec<F>, FrameError> {
        self.expect_types(payload, user_header)?;
        self.records
            .iter()
            .enumerate()
            .map(|(record, r)| {
                let h = header(record, &r.user_header)?;
                let elements = r.payload.chunks_exact(size_of::<E>()).map(element);
                Ok(frame(r, h, elements.collect()))
            })
            .collect()
    }
}

/// Opens `path` for reading a recording: a regular file only (a FIFO, a
/// device or a socket has no header to check before a read that may never end,
/// and iceoryx2's reader opens the path a second time), opened without
/// blocking on a FIFO that has no writer.
fn open_regular(path: &Path) -> Result<std::fs::File, RecordError> {
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| err(path, e.to_string()))?;
    let kind = file
        .metadata()
        .map_err(|e| err(path, e.to_string()))?
        .file_type();
    let what = if kind.is_file() {
        return Ok(file);
    } else if kind.is_fifo() {
        "a FIFO"
    } else if kind.is_char_device() {
        "a character device"
    } else if kind.is_block_device() {
        "a block device"
    } else if kind.is_socket() {
        "a socket"
    } else if kind.is_dir() {
        "a directory"
    } else {
        "not a regular file"
    };
    Err(err(
        path,
        format!(
            "not an iceoryx2 record file of this build: {what}, not a regular file (a recording is read from a file: copy it into one first)"
        ),
    ))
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
        let dir = crate::scratch::Scratch::new("record");
        for rep in [Representation::HumanReadable, Representation::Iox2Dump] {
            let path = dir.join(format!("{rep:?}.iox2"));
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
            // The records decoded from the bytes are the ones iceoryx2's own
            // reader gives.
            let theirs = ReplayerOpener::new(&file_path(&path).unwrap())
                .data_representation(rep.iceoryx2())
                .open()
                .unwrap()
                .read_into_buffer()
                .unwrap();
            let fields = |r: &Record| {
                (
                    r.timestamp,
                    r.system_header.clone(),
                    r.user_header.clone(),
                    r.payload.clone(),
                )
            };
            assert_eq!(
                back.records.iter().map(fields).collect::<Vec<_>>(),
                theirs.iter().map(fields).collect::<Vec<_>>(),
                "{rep:?}"
            );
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
            // Not an estimates recording: the kind says which types it has.
            assert_eq!(
                back.estimate_frames().unwrap_err(),
                FrameError::WrongTypes {
                    service: "encoder-estimator/x/samples".into(),
                    found: (SAMPLE_HEADER_TYPE_NAME.into(), AXIS_SAMPLE_TYPE_NAME.into()),
                    expected: (ESTIMATE_HEADER_TYPE_NAME, AXIS_ESTIMATE_TYPE_NAME),
                }
            );
            // A record whose user header lost a byte is named, from 0.
            let mut cut = back;
            cut.records[3].user_header.pop();
            let e = cut.sample_frames().unwrap_err();
            assert_eq!(
                e,
                FrameError::HeaderSize {
                    record: 3,
                    len: size_of::<SampleHeader>() - 1,
                    expected: size_of::<SampleHeader>(),
                }
            );
            assert_eq!(
                e.to_string(),
                format!(
                    "record 3 has a user header of {} bytes, not {}",
                    size_of::<SampleHeader>() - 1,
                    size_of::<SampleHeader>()
                )
            );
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
        assert_eq!(decode_estimate_header(0, &estimate_header_bytes(&h)), Ok(h));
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
