//! Little-endian field-by-field encodings of the records that cross hosts (the gateway,
//! docs/ARCHITECTURE.md, "Many machines"): independent of the in-memory layout and of the
//! hosts' byte order. Decoding checks the size; the receiver validates the values as it
//! would a record from shared memory. Transitions use [`crate::file_format`].

use crate::{Control, Heartbeat, RecordError, RecordHeader, WeightHeader};

/// Reads fixed-size little-endian fields in order; the caller has checked the length.
pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(bytes: &'a [u8]) -> Reader<'a> {
        Reader { bytes, at: 0 }
    }
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.bytes[self.at..self.at + N]);
        self.at += N;
        a
    }
    pub(crate) fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    pub(crate) fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
}

fn sized<'a>(
    bytes: &'a [u8],
    record: &'static str,
    expected: usize,
) -> Result<Reader<'a>, RecordError> {
    if bytes.len() != expected {
        return Err(RecordError::Size {
            record,
            found: bytes.len(),
            expected,
        });
    }
    Ok(Reader::new(bytes))
}

/// Encoded size of a [`RecordHeader`].
pub const HEADER_BYTES: usize = 4 + 4 + 8 + 4 + 4 + 8 + 8 + 4 + 4 + 8;

pub(crate) fn put_header(out: &mut Vec<u8>, h: &RecordHeader) {
    for v in [h.magic, h.version] {
        out.extend(v.to_le_bytes());
    }
    out.extend(h.run_id.to_le_bytes());
    for v in [h.actor_id, h.env_id] {
        out.extend(v.to_le_bytes());
    }
    for v in [h.sequence, h.policy_version] {
        out.extend(v.to_le_bytes());
    }
    for v in [h.embodiment, h.flags] {
        out.extend(v.to_le_bytes());
    }
    out.extend(h.actor_steps.to_le_bytes());
}

pub(crate) fn read_header(r: &mut Reader) -> RecordHeader {
    RecordHeader {
        magic: r.u32(),
        version: r.u32(),
        run_id: r.u64(),
        actor_id: r.u32(),
        env_id: r.u32(),
        sequence: r.u64(),
        policy_version: r.u64(),
        embodiment: r.u32(),
        flags: r.u32(),
        actor_steps: r.u64(),
    }
}

/// Encoded size of a [`Heartbeat`].
pub const HEARTBEAT_BYTES: usize = HEADER_BYTES + 5 * 8 + 2 * 4;

pub fn encode_heartbeat(b: &Heartbeat) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEARTBEAT_BYTES);
    put_header(&mut out, &b.header);
    for v in [
        b.env_steps,
        b.episodes,
        b.successes,
        b.eval_episodes,
        b.eval_successes,
    ] {
        out.extend(v.to_le_bytes());
    }
    for v in [b.last, b._pad] {
        out.extend(v.to_le_bytes());
    }
    out
}

pub fn decode_heartbeat(bytes: &[u8]) -> Result<Heartbeat, RecordError> {
    let mut r = sized(bytes, "heartbeat", HEARTBEAT_BYTES)?;
    Ok(Heartbeat {
        header: read_header(&mut r),
        env_steps: r.u64(),
        episodes: r.u64(),
        successes: r.u64(),
        eval_episodes: r.u64(),
        eval_successes: r.u64(),
        last: r.u32(),
        _pad: r.u32(),
    })
}

/// Encoded size of a [`Control`].
pub const CONTROL_BYTES: usize = 4 + 4 + 8 + 4 + 4;

pub fn encode_control(c: &Control) -> Vec<u8> {
    let mut out = Vec::with_capacity(CONTROL_BYTES);
    for v in [c.magic, c.version] {
        out.extend(v.to_le_bytes());
    }
    out.extend(c.run_id.to_le_bytes());
    for v in [c.kind, c._pad] {
        out.extend(v.to_le_bytes());
    }
    out
}

pub fn decode_control(bytes: &[u8]) -> Result<Control, RecordError> {
    let mut r = sized(bytes, "control record", CONTROL_BYTES)?;
    Ok(Control {
        magic: r.u32(),
        version: r.u32(),
        run_id: r.u64(),
        kind: r.u32(),
        _pad: r.u32(),
    })
}

/// Encoded size of a [`WeightHeader`]; the blob follows it on the wire.
pub const WEIGHT_HEADER_BYTES: usize = 4 + 4 + 5 * 8 + 4 + 4;

/// A weight blob on the wire: its header, then the payload as it is in shared memory.
pub fn encode_weights(h: &WeightHeader, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(WEIGHT_HEADER_BYTES + payload.len());
    for v in [h.magic, h.version] {
        out.extend(v.to_le_bytes());
    }
    for v in [
        h.run_id,
        h.policy_version,
        h.updates,
        h.byte_len,
        h.checksum,
    ] {
        out.extend(v.to_le_bytes());
    }
    for v in [h.actor_updates, h._pad] {
        out.extend(v.to_le_bytes());
    }
    out.extend_from_slice(payload);
    out
}

/// The header and the payload of [`encode_weights`]'s bytes; the caller checks the blob
/// against the header (`validate_weights`).
pub fn decode_weights(bytes: &[u8]) -> Result<(WeightHeader, &[u8]), RecordError> {
    if bytes.len() < WEIGHT_HEADER_BYTES {
        return Err(RecordError::Size {
            record: "weight message",
            found: bytes.len(),
            expected: WEIGHT_HEADER_BYTES,
        });
    }
    let (head, payload) = bytes.split_at(WEIGHT_HEADER_BYTES);
    let mut r = Reader::new(head);
    let h = WeightHeader {
        magic: r.u32(),
        version: r.u32(),
        run_id: r.u64(),
        policy_version: r.u64(),
        updates: r.u64(),
        byte_len: r.u64(),
        checksum: r.u64(),
        actor_updates: r.u32(),
        _pad: r.u32(),
    };
    Ok((h, payload))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CONTROL_SHUTDOWN, validate_weights};

    #[test]
    fn every_record_round_trips_and_a_wrong_size_is_refused() {
        let mut header = RecordHeader::new(0x1234_5678_9abc_def0, 3);
        header.sequence = 1 << 41;
        header.flags = 5;
        let beat = Heartbeat {
            header,
            env_steps: 10,
            episodes: 2,
            successes: 1,
            eval_episodes: 4,
            eval_successes: 3,
            last: 1,
            _pad: 0,
        };
        let bytes = encode_heartbeat(&beat);
        assert_eq!(bytes.len(), HEARTBEAT_BYTES);
        assert_eq!(decode_heartbeat(&bytes).unwrap(), beat);
        assert!(matches!(
            decode_heartbeat(&bytes[1..]),
            Err(RecordError::Size { found, .. }) if found == HEARTBEAT_BYTES - 1
        ));

        let control = Control::new(9, CONTROL_SHUTDOWN);
        let bytes = encode_control(&control);
        assert_eq!(decode_control(&bytes).unwrap(), control);
        assert!(decode_control(&[bytes.clone(), vec![0]].concat()).is_err());

        let blob: Vec<u8> = (0..1001u32).map(|i| (i * 7) as u8).collect();
        let h = WeightHeader {
            actor_updates: 2,
            ..WeightHeader::of_blob(9, 4, 32, &blob)
        };
        let bytes = encode_weights(&h, &blob);
        let (back, payload) = decode_weights(&bytes).unwrap();
        assert_eq!((back, payload), (h, &blob[..]));
        assert!(validate_weights(&back, payload, 9, back.byte_len).is_ok());
        // A blob cut short on the way fails the header's length; a flipped byte, its checksum.
        let (back, payload) = decode_weights(&bytes[..bytes.len() - 1]).unwrap();
        assert!(validate_weights(&back, payload, 9, back.byte_len).is_err());
        let mut flipped = bytes.clone();
        *flipped.last_mut().unwrap() ^= 1;
        let (back, payload) = decode_weights(&flipped).unwrap();
        assert!(matches!(
            validate_weights(&back, payload, 9, back.byte_len),
            Err(RecordError::Checksum { .. })
        ));
        assert!(decode_weights(&bytes[..10]).is_err());
    }
}
