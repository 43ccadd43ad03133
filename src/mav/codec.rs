//! MAVLink frames, byte in / message out, with no I/O: the message types and their payload
//! (de)serialisation come from rust-mavlink's `common` dialect, the framing, CRC check and
//! error reporting with byte offsets are here.
//!
//! A v2 frame is `FD len incompat compat seq sys comp msgid[3] payload crc[2] [signature 13]`,
//! a v1 frame `FE len seq sys comp msgid payload crc[2]`. The CRC covers everything after the
//! magic byte plus the message's CRC_EXTRA. A bad CRC or an unknown incompatibility flag drops
//! one byte and scans on (a real frame can start inside a damaged one); a frame cut short at
//! the end of a datagram is reported as truncated with its offset.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

const STX_V2: u8 = 0xFD;
const STX_V1: u8 = 0xFE;
const IFLAG_SIGNED: u8 = 0x01;
const SIGNATURE_LEN: usize = 13;

/// A decoded message.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Sender and sequence.
    pub header: MavHeader,
    /// The message.
    pub msg: MavMessage,
    /// MAVLink 2 with a signature trailer.
    pub signed: bool,
    /// MAVLink version of the frame.
    pub v2: bool,
    /// The frame's bytes (for the .tlog).
    pub raw: Vec<u8>,
}

/// What could not be decoded, and where.
#[derive(Debug, Clone, PartialEq)]
pub enum DecodeError {
    /// Bytes that start no frame.
    Garbage { offset: u64, count: usize },
    /// A frame whose CRC does not match (dropped one byte, scanning on).
    BadCrc { offset: u64, msgid: u32 },
    /// A frame cut short: `have` of `need` bytes at the end of a datagram.
    Truncated {
        offset: u64,
        have: usize,
        need: usize,
    },
    /// A well-formed frame of a message this dialect does not know (skipped whole).
    Unknown { offset: u64, msgid: u32 },
    /// A known message whose payload does not parse.
    BadPayload {
        offset: u64,
        msgid: u32,
        reason: String,
    },
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::Garbage { offset, count } => {
                write!(f, "{count} bytes of garbage at byte {offset}")
            }
            DecodeError::BadCrc { offset, msgid } => {
                write!(f, "bad CRC on message {msgid} at byte {offset}")
            }
            DecodeError::Truncated { offset, have, need } => {
                write!(
                    f,
                    "truncated frame at byte {offset}: {have} of {need} bytes"
                )
            }
            DecodeError::Unknown { offset, msgid } => {
                write!(f, "unknown message {msgid} at byte {offset}")
            }
            DecodeError::BadPayload {
                offset,
                msgid,
                reason,
            } => {
                write!(f, "message {msgid} at byte {offset}: {reason}")
            }
        }
    }
}

/// One decoder output.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded {
    /// A frame (boxed: a MavMessage is large).
    Frame(Box<Frame>),
    /// Something that did not decode.
    Error(DecodeError),
}

/// Byte-in, frame-out MAVLink decoder (v1 and v2).
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    start: u64,
    garbage: Option<(u64, usize)>,
}

impl Decoder {
    /// A decoder at stream offset 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Append received bytes (a datagram, or a chunk of a stream).
    pub fn push(&mut self, data: &[u8]) {
        self.buf.extend_from_slice(data);
    }

    fn drop_bytes(&mut self, n: usize) {
        self.buf.drain(..n);
        self.start += n as u64;
    }

    fn garbage(&mut self, n: usize) {
        match &mut self.garbage {
            Some((_, c)) => *c += n,
            None => self.garbage = Some((self.start, n)),
        }
        self.drop_bytes(n);
    }

    fn flush_garbage(&mut self) -> Option<Decoded> {
        self.garbage
            .take()
            .map(|(offset, count)| Decoded::Error(DecodeError::Garbage { offset, count }))
    }

    /// The next frame or error; `end_of_input` at a datagram boundary (or end of stream) turns
    /// a pending partial frame into a `Truncated` error instead of waiting for more bytes.
    pub fn next(&mut self, end_of_input: bool) -> Option<Decoded> {
        loop {
            let Some(pos) = self.buf.iter().position(|&b| b == STX_V2 || b == STX_V1) else {
                let n = self.buf.len();
                if n > 0 {
                    self.garbage(n);
                }
                return self.flush_garbage();
            };
            if pos > 0 {
                self.garbage(pos);
            }
            if let Some(g) = self.flush_garbage() {
                return Some(g);
            }
            let offset = self.start;
            let v2 = self.buf[0] == STX_V2;
            let header_len = if v2 { 10 } else { 6 };
            if self.buf.len() < 2 {
                return self.truncated(end_of_input, offset, header_len + 2);
            }
            let len = self.buf[1] as usize;
            let signed = v2 && self.buf.len() > 2 && self.buf[2] & IFLAG_SIGNED != 0;
            if v2 && self.buf.len() > 2 && self.buf[2] & !IFLAG_SIGNED != 0 {
                // An incompatibility flag we do not support: not a frame we can read.
                self.garbage(1);
                continue;
            }
            let need = header_len + len + 2 + if signed { SIGNATURE_LEN } else { 0 };
            if self.buf.len() < need {
                return self.truncated(end_of_input, offset, need);
            }
            let (seq, sys, comp, msgid) = if v2 {
                let b = &self.buf;
                (b[4], b[5], b[6], u32::from_le_bytes([b[7], b[8], b[9], 0]))
            } else {
                let b = &self.buf;
                (b[2], b[3], b[4], u32::from(b[5]))
            };
            // A stray magic byte with a random length must not swallow real frames: whatever
            // it claims, it is not a frame if a CRC-valid frame of ours starts inside it.
            let mut inner = false;
            for k in 1..need {
                match known_frame_at(&self.buf[k..]) {
                    Check::Valid => {
                        inner = true;
                        break;
                    }
                    // A frame may start inside and end in bytes not yet here: wait for them.
                    Check::Incomplete if !end_of_input => return None,
                    _ => {}
                }
            }
            if MavMessage::default_message_from_id(msgid).is_none() {
                // No CRC_EXTRA to check an unknown message against: skip it whole, unless it
                // would hide a real frame.
                if inner {
                    self.garbage(1);
                    continue;
                }
                self.drop_bytes(need);
                return Some(Decoded::Error(DecodeError::Unknown { offset, msgid }));
            }
            let crc_at = header_len + len;
            let crc = u16::from_le_bytes([self.buf[crc_at], self.buf[crc_at + 1]]);
            let computed =
                mavlink::calculate_crc(&self.buf[1..crc_at], MavMessage::extra_crc(msgid));
            if computed != crc || inner {
                self.garbage(1);
                return Some(Decoded::Error(DecodeError::BadCrc { offset, msgid }));
            }
            let version = if v2 {
                MavlinkVersion::V2
            } else {
                MavlinkVersion::V1
            };
            let payload = &self.buf[header_len..header_len + len];
            let parsed = MavMessage::parse(version, msgid, payload);
            let raw: Vec<u8> = self.buf[..need].to_vec();
            self.drop_bytes(need);
            return Some(match parsed {
                Ok(msg) => Decoded::Frame(Box::new(Frame {
                    header: MavHeader {
                        system_id: u32::from(sys),
                        component_id: comp,
                        sequence: seq,
                    },
                    msg,
                    signed,
                    v2,
                    raw,
                })),
                Err(e) => Decoded::Error(DecodeError::BadPayload {
                    offset,
                    msgid,
                    reason: e.to_string(),
                }),
            });
        }
    }

    fn truncated(&mut self, end_of_input: bool, offset: u64, need: usize) -> Option<Decoded> {
        if !end_of_input {
            return None;
        }
        let have = self.buf.len();
        // Drop up to the next possible start, not the whole rest: the "frame" may be a stray
        // magic byte with real frames after it in the same datagram.
        let skip = self.buf[1..]
            .iter()
            .position(|&b| b == STX_V2 || b == STX_V1)
            .map_or(have, |k| k + 1);
        self.drop_bytes(skip);
        Some(Decoded::Error(DecodeError::Truncated {
            offset,
            have,
            need,
        }))
    }
}

#[derive(PartialEq)]
enum Check {
    Valid,
    Invalid,
    Incomplete,
}

/// Does `b` start with a complete MAVLink frame of a known message whose CRC checks?
fn known_frame_at(b: &[u8]) -> Check {
    let v2 = match b.first() {
        Some(&STX_V2) => true,
        Some(&STX_V1) => false,
        _ => return Check::Invalid,
    };
    let header_len = if v2 { 10 } else { 6 };
    if b.len() < header_len {
        return Check::Incomplete;
    }
    let len = b[1] as usize;
    if v2 && b[2] & !IFLAG_SIGNED != 0 {
        return Check::Invalid;
    }
    let msgid = if v2 {
        u32::from_le_bytes([b[7], b[8], b[9], 0])
    } else {
        u32::from(b[5])
    };
    if MavMessage::default_message_from_id(msgid).is_none() {
        return Check::Invalid;
    }
    let crc_at = header_len + len;
    if b.len() < crc_at + 2 {
        return Check::Incomplete;
    }
    let crc = u16::from_le_bytes([b[crc_at], b[crc_at + 1]]);
    if mavlink::calculate_crc(&b[1..crc_at], MavMessage::extra_crc(msgid)) == crc {
        Check::Valid
    } else {
        Check::Invalid
    }
}

/// Encode `msg` as an unsigned MAVLink 2 frame from `sys`/`comp` with sequence `seq`.
pub fn encode(sys: u8, comp: u8, seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut payload = [0u8; 255];
    let len = msg.ser(MavlinkVersion::V2, &mut payload);
    let id = msg.message_id();
    let idb = id.to_le_bytes();
    let mut out = Vec::with_capacity(12 + len);
    out.extend_from_slice(&[
        STX_V2, len as u8, 0, 0, seq, sys, comp, idb[0], idb[1], idb[2],
    ]);
    out.extend_from_slice(&payload[..len]);
    let crc = mavlink::calculate_crc(&out[1..], MavMessage::extra_crc(id));
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{
        COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavModeFlag, MavState, MavType,
    };

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 6 << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn all(d: &mut Decoder, eoi: bool) -> Vec<Decoded> {
        std::iter::from_fn(|| d.next(eoi)).collect()
    }

    #[test]
    fn round_trip() {
        let bytes = encode(1, 1, 7, &heartbeat());
        assert_eq!(bytes[0], 0xFD);
        let mut d = Decoder::new();
        d.push(&bytes);
        match all(&mut d, true).as_slice() {
            [Decoded::Frame(f)] => {
                assert_eq!(f.msg, heartbeat());
                assert_eq!(
                    (f.header.system_id, f.header.component_id, f.header.sequence),
                    (1, 1, 7)
                );
                assert_eq!(f.raw, bytes);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn truncated_frame_names_its_offset() {
        let mut bytes = encode(1, 1, 0, &heartbeat());
        let second = encode(1, 1, 1, &heartbeat());
        let cut = second.len() - 3;
        let first_len = bytes.len();
        bytes.extend_from_slice(&second[..cut]);
        let mut d = Decoder::new();
        d.push(&bytes);
        let evs = all(&mut d, true);
        assert!(matches!(evs[0], Decoded::Frame(_)));
        assert_eq!(
            evs[1],
            Decoded::Error(DecodeError::Truncated {
                offset: first_len as u64,
                have: cut,
                need: second.len()
            })
        );
        assert!(
            evs[1].clone()
                != Decoded::Error(DecodeError::Garbage {
                    offset: 0,
                    count: 0
                })
        );
        // On a stream the decoder waits instead.
        let mut d = Decoder::new();
        d.push(&second[..cut]);
        assert!(all(&mut d, false).is_empty());
        d.push(&second[cut..]);
        assert!(matches!(all(&mut d, false).as_slice(), [Decoded::Frame(_)]));
    }

    #[test]
    fn bad_crc_resynchronises_on_the_next_frame() {
        let mut bad = encode(1, 1, 0, &heartbeat());
        let n = bad.len();
        bad[n - 1] ^= 0xff;
        let good = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 1,
            target_component: 1,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            param1: 1.0,
            ..COMMAND_LONG_DATA::default()
        });
        let mut bytes = b"noise".to_vec();
        bytes.extend(&bad);
        bytes.extend(encode(1, 191, 3, &good));
        let mut d = Decoder::new();
        d.push(&bytes);
        let evs = all(&mut d, true);
        assert_eq!(
            evs[0],
            Decoded::Error(DecodeError::Garbage {
                offset: 0,
                count: 5
            })
        );
        assert!(matches!(
            evs[1],
            Decoded::Error(DecodeError::BadCrc {
                offset: 5,
                msgid: 0
            })
        ));
        let frames: Vec<&Frame> = evs
            .iter()
            .filter_map(|e| match e {
                Decoded::Frame(f) => Some(&**f),
                _ => None,
            })
            .collect();
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].msg, good);
    }
}
