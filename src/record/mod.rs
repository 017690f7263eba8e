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

use crate::ipc::abi::{
    AXIS_ESTIMATE_TYPE_NAME, AXIS_SAMPLE_TYPE_NAME, AxisEstimate, AxisSample,
    ESTIMATE_HEADER_TYPE_NAME, EstimateHeader, SAMPLE_HEADER_TYPE_NAME, SampleHeader,
};
use iceoryx2::prelude::{SemanticString, ServiceName};
use iceoryx2::service::static_config::message_type_details::TypeVariant;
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

// ---- Validation of a record file before iceoryx2 reads its header ----
//
// iceoryx2's reader trusts its input: an `IOX2DUMP` header is read as the raw
// bytes of its `RecordHeader` struct (invalid enum values would be undefined
// behaviour), a record's lengths are allocated as read (a text file gave a
// 6.7 EB allocation and SIGABRT), and a `HUMANREADABLE` line is put into a
// `String` unchecked and sliced at byte 10. [`validate`] checks all of that;
// `Recording::open` lets iceoryx2 parse only the header, and decodes the
// records walked here itself.

use iceoryx2::constants::{MAX_SERVICE_NAME_LENGTH, MAX_TYPE_NAME_LENGTH};
use iceoryx2_userland_record_and_replay::record_header::RecordHeader;

/// Byte layout of iceoryx2 0.10's `StaticString<N>` (`#[repr(C)]`: the bytes,
/// a terminator, then the length as a `u64`).
const fn static_string_len_offset(capacity: usize) -> usize {
    (capacity + 1).div_ceil(8) * 8
}
const fn static_string_size(capacity: usize) -> usize {
    static_string_len_offset(capacity) + 8
}
/// `TypeDetail` (`#[repr(C)]`): variant (`#[repr(C)]` enum, a C int), type
/// name, size, alignment.
const TYPE_DETAIL_NAME: usize = 8;
const TYPE_DETAIL_SIZE: usize = TYPE_DETAIL_NAME + static_string_size(MAX_TYPE_NAME_LENGTH);
const TYPE_DETAIL_ALIGNMENT: usize = TYPE_DETAIL_SIZE + 8;
// The layout above is the one this build links (a new iceoryx2 fails to compile here).
const _: () = assert!(
    size_of::<iceoryx2::service::static_config::message_type_details::TypeDetail>()
        == TYPE_DETAIL_ALIGNMENT + 8
);
const _: () = assert!(
    size_of::<iceoryx2::prelude::ServiceName>() == static_string_size(MAX_SERVICE_NAME_LENGTH)
);
const _: () = assert!(size_of::<iceoryx2::prelude::MessagingPattern>() == 4);

/// Sizes from a record file's header.
#[derive(Debug, Clone, Copy)]
struct TypeSizes {
    system_header: u64,
    user_header: u64,
    payload: u64,
    payload_dynamic: bool,
}

/// A record's length field (iceoryx2 writes them little-endian).
fn le_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// A field of the raw header struct (this machine's byte order).
fn ne_u64(b: &[u8], at: usize) -> u64 {
    u64::from_ne_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// A `StaticString<capacity>` at `at`: its text, if the bytes are one.
fn static_string(b: &[u8], at: usize, capacity: usize, what: &str) -> Result<String, String> {
    let len = ne_u64(b, at + static_string_len_offset(capacity));
    if len > capacity as u64 || b[at + capacity] != 0 {
        return Err(format!("the header's {what} is not a string"));
    }
    let text = &b[at..at + len as usize];
    match core::str::from_utf8(text) {
        Ok(t) if !t.contains('\0') => Ok(t.to_owned()),
        _ => Err(format!("the header's {what} is not UTF-8 text")),
    }
}

/// A `TypeDetail` at `at`: (size, dynamic), if every field is valid.
fn type_detail(b: &[u8], at: usize, what: &str) -> Result<(u64, bool), String> {
    let variant = u32::from_ne_bytes(b[at..at + 4].try_into().expect("4 bytes"));
    if variant > 1 {
        return Err(format!(
            "the header's {what} type variant {variant} is unknown"
        ));
    }
    static_string(b, at + TYPE_DETAIL_NAME, MAX_TYPE_NAME_LENGTH, what)?;
    let size = ne_u64(b, at + TYPE_DETAIL_SIZE);
    let align = ne_u64(b, at + TYPE_DETAIL_ALIGNMENT);
    if !align.is_power_of_two() {
        return Err(format!(
            "the header's {what} alignment {align} is not a power of two"
        ));
    }
    Ok((size, variant == 1))
}

fn check_sizes(
    sizes: TypeSizes,
    sys: u64,
    usr: u64,
    payload: u64,
    record: u64,
) -> Result<(), String> {
    if sys != sizes.system_header || usr != sizes.user_header {
        return Err(format!(
            "record {record}: headers of {sys} and {usr} bytes, the file header says {} and {}",
            sizes.system_header, sizes.user_header
        ));
    }
    let fits = if sizes.payload_dynamic {
        if sizes.payload == 0 {
            payload == 0
        } else {
            payload % sizes.payload == 0
        }
    } else {
        payload == sizes.payload
    };
    if !fits {
        return Err(format!(
            "record {record}: a payload of {payload} bytes, not a whole number of {}-byte elements",
            sizes.payload
        ));
    }
    Ok(())
}

/// Record `record`'s timestamp `ms` against the one before, `last_ms`:
/// iceoryx2's reader refuses a recording that goes back in time (its
/// `CorruptedTimeline`), so the check refuses it first, naming the record.
/// `Ok` the new last timestamp.
fn check_timeline(record: u64, ms: u64, last_ms: u64) -> Result<u64, String> {
    if ms < last_ms {
        return Err(format!(
            "record {record} is stamped {ms} ms, before the {last_ms} ms of the record before it (a recording never goes back in time)"
        ));
    }
    Ok(ms)
}

/// Checks an `IOX2DUMP` file: its raw header field by field, then every
/// record's lengths against the header's sizes and the bytes left.
fn walk_iox2dump<'a>(b: &'a [u8], each: &mut dyn FnMut(FileRecord<'a>)) -> Result<(), String> {
    let sizes = iox2dump_header(b)?;
    walk_iox2dump_records(b, sizes, each)
}

/// The raw `IOX2DUMP` header at the start of `b`, field by field: the sizes
/// it gives (only the header's bytes are looked at).
fn iox2dump_header(b: &[u8]) -> Result<TypeSizes, String> {
    use core::mem::offset_of;
    let h = size_of::<RecordHeader>();
    if b.len() < h {
        return Err(format!(
            "{} bytes, shorter than the {h}-byte IOX2DUMP header (and no `{}` line)",
            b.len(),
            core::str::from_utf8(HUMAN_READABLE_MARKER).unwrap_or_default()
        ));
    }
    static_string(
        b,
        offset_of!(RecordHeader, service_name),
        MAX_SERVICE_NAME_LENGTH,
        "service name",
    )?;
    let version = ne_u64(b, offset_of!(RecordHeader, details.file_format_version));
    if version != 1 {
        return Err(format!("file format version {version}, this build reads 1"));
    }
    let pattern_at = offset_of!(RecordHeader, details.messaging_pattern);
    let pattern = u32::from_ne_bytes(b[pattern_at..pattern_at + 4].try_into().expect("4 bytes"));
    if pattern != iceoryx2::prelude::MessagingPattern::PublishSubscribe as u32 {
        return Err(format!(
            "messaging pattern {pattern}, not publish-subscribe"
        ));
    }
    let (payload, payload_dynamic) = type_detail(
        b,
        offset_of!(RecordHeader, details.types.payload),
        "payload",
    )?;
    let (user_header, _) = type_detail(
        b,
        offset_of!(RecordHeader, details.types.user_header),
        "user header",
    )?;
    let (system_header, _) = type_detail(
        b,
        offset_of!(RecordHeader, details.types.system_header),
        "system header",
    )?;
    Ok(TypeSizes {
        system_header,
        user_header,
        payload,
        payload_dynamic,
    })
}

/// The rest of [`walk_iox2dump`]: the records after the header.
fn walk_iox2dump_records<'a>(
    b: &'a [u8],
    sizes: TypeSizes,
    each: &mut dyn FnMut(FileRecord<'a>),
) -> Result<(), String> {
    let h = size_of::<RecordHeader>();
    let mut at = h;
    let mut record = 0u64;
    let field = |at: &mut usize, what: &str, record: u64| -> Result<&'a [u8], String> {
        if b.len() - *at < 8 {
            return Err(format!("record {record} is cut short in its {what} length"));
        }
        let len = le_u64(b, *at);
        *at += 8;
        if len > (b.len() - *at) as u64 {
            return Err(format!(
                "record {record}: a {what} of {len} bytes, more than the {} left in the file",
                b.len() - *at
            ));
        }
        let start = *at;
        *at += len as usize;
        Ok(&b[start..*at])
    };
    let mut last_ms = 0u64;
    while at < b.len() {
        if b.len() - at < 8 {
            return Err(format!("record {record} is cut short in its timestamp"));
        }
        last_ms = check_timeline(record, le_u64(b, at), last_ms)?;
        at += 8;
        let sys = field(&mut at, "system header", record)?;
        let usr = field(&mut at, "user header", record)?;
        let pay = field(&mut at, "payload", record)?;
        let len = |f: &[u8]| f.len() as u64;
        check_sizes(sizes, len(sys), len(usr), len(pay), record)?;
        each(FileRecord {
            ms: last_ms,
            fields: [sys, usr, pay],
        });
        record += 1;
    }
    Ok(())
}

/// Checks the records of a `HUMANREADABLE` file (after the marker line):
/// ASCII lines, each group `time:` (decimal), `sys head:`, `usr head:`,
/// `payload:` (hex bytes), as iceoryx2 writes them.
fn walk_human_readable<'a>(
    records: &'a [u8],
    each: &mut dyn FnMut(FileRecord<'a>),
) -> Result<(), String> {
    const PREFIXES: [&[u8]; 4] = [b"time:     ", b"sys head: ", b"usr head: ", b"payload:  "];
    let mut fields: [&[u8]; 3] = [&[]; 3];
    let mut which = 0usize;
    let mut record = 0u64;
    let mut last_ms = 0u64;
    let mut lines = records.split(|&c| c == b'\n').peekable();
    while let Some(line) = lines.next() {
        if line.is_empty() {
            continue;
        }
        if lines.peek().is_none() {
            // iceoryx2 would drop an unterminated last line silently: a cut file.
            return Err(format!("record {record} is cut short (no end of line)"));
        }
        let Some(value) = line.strip_prefix(PREFIXES[which]) else {
            return Err(format!(
                "record {record}: a line that does not start with `{}`",
                String::from_utf8_lossy(PREFIXES[which]).trim_end()
            ));
        };
        if !value.is_ascii() {
            return Err(format!("record {record}: a line that is not ASCII text"));
        }
        let text = core::str::from_utf8(value).unwrap_or_default();
        let ok = if which == 0 {
            match text.parse::<u64>() {
                Ok(ms) => {
                    last_ms = check_timeline(record, ms, last_ms)?;
                    true
                }
                Err(_) => false,
            }
        } else {
            text.split_ascii_whitespace()
                .all(|t| t.len() <= 2 && u8::from_str_radix(t, 16).is_ok())
        };
        if !ok {
            return Err(format!(
                "record {record}: `{}` is not {}",
                String::from_utf8_lossy(PREFIXES[which]).trim_end(),
                if which == 0 {
                    "a number of ms"
                } else {
                    "hex bytes"
                }
            ));
        }
        if which > 0 {
            fields[which - 1] = value;
        }
        which = (which + 1) % 4;
        if which == 0 {
            each(FileRecord {
                ms: last_ms,
                fields,
            });
            record += 1;
        }
    }
    if which != 0 {
        return Err(format!("record {record} is cut short"));
    }
    Ok(())
}

/// Why bytes are not a well-formed iceoryx2 record file of this build
/// ([`validate`]): what is wrong, and at which record or field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidRecord {
    /// What is wrong, phrased (e.g. `record 3 is cut short`).
    pub reason: String,
}

impl core::fmt::Display for InvalidRecord {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.reason)
    }
}

impl std::error::Error for InvalidRecord {}

/// Checks that `bytes` are a well-formed iceoryx2 record file, and which
/// representation: `HUMANREADABLE` when the marker line is there (the TOML
/// header before it is parsed by iceoryx2's serde reader), otherwise
/// `IOX2DUMP`, whose raw header is checked field by field for this build's
/// iceoryx2 layout. Every record's lengths are checked against the file's
/// size, and its timestamp against the record before (never earlier); no
/// input makes it (or the reader after it) panic or allocate more than the
/// file's size.
pub fn validate(bytes: &[u8]) -> Result<Representation, InvalidRecord> {
    walk(bytes, &mut |_| {}).map_err(|reason| InvalidRecord { reason })
}

/// One record as a file holds it, checked by [`walk`]: its timestamp, ms,
/// and its system header, user header and payload, as raw bytes
/// (`IOX2DUMP`) or as the hex text of its lines (`HUMANREADABLE`).
#[derive(Debug, Clone, Copy)]
struct FileRecord<'a> {
    ms: u64,
    fields: [&'a [u8]; 3],
}

impl FileRecord<'_> {
    /// The record as iceoryx2's reader gives it, its sizes checked against
    /// the header's `sizes` (`record`: its index, for the message).
    fn decode(
        &self,
        representation: Representation,
        sizes: TypeSizes,
        record: u64,
    ) -> Result<Record, String> {
        let [sys, usr, pay] = self.fields.map(|f| match representation {
            Representation::Iox2Dump => f.to_vec(),
            // As iceoryx2's reader decodes a line; `walk` checked that it is
            // ASCII and every token a byte in hex.
            Representation::HumanReadable => core::str::from_utf8(f)
                .unwrap_or_default()
                .split_ascii_whitespace()
                .map(|t| u8::from_str_radix(t, 16).unwrap_or_default())
                .collect(),
        });
        let len = |f: &[u8]| f.len() as u64;
        check_sizes(sizes, len(&sys), len(&usr), len(&pay), record)?;
        Ok(Record {
            timestamp: Duration::from_millis(self.ms),
            system_header: sys,
            user_header: usr,
            payload: pay,
        })
    }
}

/// Checks `bytes` as [`validate`] says, handing `each` every record in
/// file order; the representation.
fn walk<'a>(
    bytes: &'a [u8],
    each: &mut dyn FnMut(FileRecord<'a>),
) -> Result<Representation, String> {
    match marker_line(bytes) {
        Some(at) => {
            let header = &bytes[..at];
            if core::str::from_utf8(header).is_err() {
                return Err("the header before the marker line is not UTF-8 text".into());
            }
            let rest = (at + HUMAN_READABLE_MARKER.len() + 1).min(bytes.len());
            walk_human_readable(&bytes[rest..], each)?;
            Ok(Representation::HumanReadable)
        }
        None if !bytes.contains(&0) && core::str::from_utf8(bytes).is_ok() => Err(format!(
            "text without the `{}` line (so not HUMANREADABLE), and IOX2DUMP files are binary",
            core::str::from_utf8(HUMAN_READABLE_MARKER).unwrap_or_default()
        )),
        None => {
            walk_iox2dump(bytes, each)?;
            Ok(Representation::Iox2Dump)
        }
    }
}

/// Where the `HUMANREADABLE` marker line starts in `bytes` (a whole line of
/// its own), if it is there.
fn marker_line(bytes: &[u8]) -> Option<usize> {
    let whole_line = |at: usize| {
        (at == 0 || bytes[at - 1] == b'\n')
            && matches!(
                bytes.get(at + HUMAN_READABLE_MARKER.len()),
                None | Some(b'\n')
            )
    };
    bytes
        .windows(HUMAN_READABLE_MARKER.len())
        .enumerate()
        .find(|&(at, w)| w == HUMAN_READABLE_MARKER && whole_line(at))
        .map(|(at, _)| at)
}

/// How much of a file [`Recording::open`] reads before it has judged the
/// header: every header iceoryx2 0.10 writes is far shorter (the TOML of a
/// `HUMANREADABLE` file is under 2 KiB: one service name and three type names
/// of at most 255 bytes; the raw `IOX2DUMP` header is `size_of::<RecordHeader>()`).
pub const HEADER_PREFIX_BYTES: usize = 64 * 1024;

/// Judges a file from its first bytes, `prefix` (the whole file when it is
/// no longer, which [`walk`] then judges whole): a `HUMANREADABLE` header is
/// UTF-8 text ending at the marker line, an `IOX2DUMP` one a raw header whose
/// every field is valid. A file that is neither is refused here, without
/// reading the rest (a 3 GB file, `/dev/zero`'s zeros).
fn check_header(prefix: &[u8]) -> Result<(), String> {
    if let Some(at) = marker_line(prefix) {
        return if core::str::from_utf8(&prefix[..at]).is_err() {
            Err("the header before the marker line is not UTF-8 text".into())
        } else {
            Ok(())
        };
    }
    // Text (a cut multi-byte character at the end aside) is no IOX2DUMP file.
    let text = match core::str::from_utf8(prefix) {
        Ok(_) => true,
        Err(e) => e.error_len().is_none() && e.valid_up_to() + 4 > prefix.len(),
    };
    if text && !prefix.contains(&0) {
        return Err(format!(
            "text without the `{}` line in its first {} bytes (so not HUMANREADABLE), and IOX2DUMP files are binary",
            core::str::from_utf8(HUMAN_READABLE_MARKER).unwrap_or_default(),
            prefix.len()
        ));
    }
    iox2dump_header(prefix).map(|_| ())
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

/// `Err` unless the user header `b` of record `record` is `T`'s size.
fn header_size<T>(record: usize, b: &[u8]) -> Result<(), FrameError> {
    if b.len() == size_of::<T>() {
        Ok(())
    } else {
        Err(FrameError::HeaderSize {
            record,
            len: b.len(),
            expected: size_of::<T>(),
        })
    }
}

fn decode_sample_header(record: usize, b: &[u8]) -> Result<SampleHeader, FrameError> {
    header_size::<SampleHeader>(record, b)?;
    Ok(SampleHeader {
        sequence: u64_at(b, 0),
        sample_time_ns: u64_at(b, 8),
        axis_count: u32_at(b, 16),
        flags: u32_at(b, 20),
        abi_version: u32_at(b, 24),
        reserved: u32_at(b, 28),
    })
}

fn decode_estimate_header(record: usize, b: &[u8]) -> Result<EstimateHeader, FrameError> {
    header_size::<EstimateHeader>(record, b)?;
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

fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_bits(u32_at(b, at))
}

/// One [`AxisSample`] from its 16 bytes.
fn decode_sample(c: &[u8]) -> AxisSample {
    AxisSample {
        count: u32_at(c, 0) as i32,
        expected_accel: f32_at(c, 4),
        edge_age_ns: u32_at(c, 8),
        reserved: u32_at(c, 12),
    }
}

/// One [`AxisEstimate`] from its 24 bytes.
fn decode_estimate(c: &[u8]) -> AxisEstimate {
    AxisEstimate {
        position: f64::from_bits(u64_at(c, 0)),
        velocity: f32_at(c, 8),
        acceleration: f32_at(c, 12),
        status: u32_at(c, 16),
        reserved: u32_at(c, 20),
    }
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
