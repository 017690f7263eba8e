//! The ABI types' bytes as they lie in shared memory and in a record
//! (little-endian, no padding): decoded from a record, encoded for one.

use super::FrameError;
use crate::ipc::abi::{AxisEstimate, AxisSample, EstimateHeader, SampleHeader};

/// The publisher a record came from: iceoryx2's system header without its
/// last two fields (`number_of_elements`, `payload_offset`), i.e. the node and
/// publisher-port ids. A change means a new source.
pub(super) fn origin_of(system_header: &[u8]) -> Vec<u8> {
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

pub(super) fn decode_sample_header(record: usize, b: &[u8]) -> Result<SampleHeader, FrameError> {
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

pub(super) fn decode_estimate_header(
    record: usize,
    b: &[u8],
) -> Result<EstimateHeader, FrameError> {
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
pub(super) fn decode_sample(c: &[u8]) -> AxisSample {
    AxisSample {
        count: u32_at(c, 0) as i32,
        expected_accel: f32_at(c, 4),
        edge_age_ns: u32_at(c, 8),
        reserved: u32_at(c, 12),
    }
}

/// One [`AxisEstimate`] from its 24 bytes.
pub(super) fn decode_estimate(c: &[u8]) -> AxisEstimate {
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
