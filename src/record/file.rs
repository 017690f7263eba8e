//! The record file itself, checked before iceoryx2 reads any of it.
//!
//! iceoryx2's reader trusts its input: an `IOX2DUMP` header is read as the raw
//! bytes of its `RecordHeader` struct (invalid enum values would be undefined
//! behaviour), a record's lengths are allocated as read (a text file gave a
//! 6.7 EB allocation and SIGABRT), and a `HUMANREADABLE` line is put into a
//! `String` unchecked and sliced at byte 10. [`validate`] checks all of that;
//! [`Recording::open`] lets iceoryx2 parse only the header, and decodes the
//! records walked here itself.

#[cfg(doc)]
use super::Recording;
use super::Representation;
use iceoryx2::constants::{MAX_SERVICE_NAME_LENGTH, MAX_TYPE_NAME_LENGTH};
use iceoryx2_userland_record_and_replay::prelude::Record;
use iceoryx2_userland_record_and_replay::record_header::RecordHeader;
use std::time::Duration;

/// The line after the TOML header of a `HUMANREADABLE` file.
pub(super) const HUMAN_READABLE_MARKER: &[u8] = b"### Recorded Data Start ###";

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
pub(super) struct TypeSizes {
    pub(super) system_header: u64,
    pub(super) user_header: u64,
    pub(super) payload: u64,
    pub(super) payload_dynamic: bool,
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
pub(super) struct FileRecord<'a> {
    ms: u64,
    fields: [&'a [u8]; 3],
}

impl FileRecord<'_> {
    /// The record as iceoryx2's reader gives it, its sizes checked against
    /// the header's `sizes` (`record`: its index, for the message).
    pub(super) fn decode(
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
pub(super) fn walk<'a>(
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
pub(super) fn check_header(prefix: &[u8]) -> Result<(), String> {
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
