//! MAVLink 2 message signing, without I/O.
//!
//! A signed frame sets incompatibility flag 0x01 and carries a 13-byte trailer: link id (1),
//! timestamp (6, little-endian, units of 10 us since 2015-01-01 UTC) and the first 6 bytes of
//! SHA-256(key || frame from the magic byte through the timestamp). Timestamps must grow per
//! (link, system, component); a new stream more than a minute behind ours is refused.
//!
//! The key is never formatted: [`Signing`]'s `Debug` hides it and key-file errors name the file
//! and the problem only.

use mavlink::Message;
use mavlink::dialects::common::MavMessage;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::Path;

const IFLAG_SIGNED: u8 = 0x01;
/// One minute in signing-timestamp units (10 us).
const ONE_MINUTE: u64 = 60 * 100_000;
/// Seconds between 1970-01-01 and 2015-01-01.
const EPOCH_2015_S: u64 = 1_420_070_400;

/// The signing timestamp for a Unix time in microseconds.
pub fn timestamp_from_unix_us(us: u128) -> u64 {
    (us.saturating_sub(u128::from(EPOCH_2015_S) * 1_000_000) / 10) as u64
}

/// Read a 32-byte key from `path`: 32 raw bytes, 64 hex digits, or a passphrase whose SHA-256
/// is the key (as MAVProxy's `signing setup` and QGroundControl derive it).
pub fn key_from_file(path: &Path) -> Result<[u8; 32], String> {
    let name = path.display();
    let bytes = std::fs::read(path).map_err(|e| format!("{name}: {e}"))?;
    if bytes.len() == 32 {
        let mut k = [0u8; 32];
        k.copy_from_slice(&bytes);
        return Ok(k);
    }
    let text =
        String::from_utf8(bytes).map_err(|_| format!("{name}: neither 32 raw bytes nor text"))?;
    let t = text.trim();
    if t.is_empty() {
        return Err(format!("{name}: empty key file"));
    }
    if t.len() == 64 && t.chars().all(|c| c.is_ascii_hexdigit()) {
        let mut k = [0u8; 32];
        for (i, b) in k.iter_mut().enumerate() {
            *b = u8::from_str_radix(&t[2 * i..2 * i + 2], 16)
                .map_err(|_| format!("{name}: bad hex"))?;
        }
        return Ok(k);
    }
    Ok(Sha256::digest(t.as_bytes()).into())
}

/// Signing state of one link.
pub struct Signing {
    key: [u8; 32],
    link_id: u8,
    next: u64,
    accept_unsigned: bool,
    streams: HashMap<(u8, u8, u8), u64>,
}

impl std::fmt::Debug for Signing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Signing")
            .field("key", &"<hidden>")
            .field("link_id", &self.link_id)
            .field("next", &self.next)
            .field("accept_unsigned", &self.accept_unsigned)
            .finish()
    }
}

/// Why an incoming frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// Unsigned, and unsigned frames are not accepted.
    Unsigned,
    /// The signature does not match.
    BadSignature,
    /// The timestamp did not increase on its stream, or a new stream is too old.
    Replay,
}

impl Signing {
    /// Signing with `key` on `link_id`, starting at timestamp `start` (never lower than the
    /// last one persisted).
    pub fn new(key: [u8; 32], link_id: u8, start: u64, accept_unsigned: bool) -> Self {
        Self {
            key,
            link_id,
            next: start,
            accept_unsigned,
            streams: HashMap::new(),
        }
    }

    /// The next timestamp to be used (persist it so a restart never goes back).
    pub fn timestamp(&self) -> u64 {
        self.next
    }

    fn signature(&self, frame_through_ts: &[u8]) -> [u8; 6] {
        let mut h = Sha256::new();
        h.update(self.key);
        h.update(frame_through_ts);
        let d = h.finalize();
        let mut s = [0u8; 6];
        s.copy_from_slice(&d[..6]);
        s
    }

    /// Sign an unsigned MAVLink 2 frame (as [`super::codec::encode`] makes) in place, with a
    /// timestamp of at least `now_ts`.
    pub fn sign(&mut self, frame: &mut Vec<u8>, now_ts: u64) {
        if frame.len() < 12 || frame[0] != 0xFD || frame[2] & IFLAG_SIGNED != 0 {
            return;
        }
        let len = frame[1] as usize;
        let crc_at = 10 + len;
        let msgid = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
        frame[2] |= IFLAG_SIGNED;
        let crc = mavlink::calculate_crc(&frame[1..crc_at], MavMessage::extra_crc(msgid));
        frame[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        let ts = self.next.max(now_ts);
        self.next = ts + 1;
        frame.push(self.link_id);
        frame.extend_from_slice(&ts.to_le_bytes()[..6]);
        let sig = self.signature(frame);
        frame.extend_from_slice(&sig);
    }

    /// Check a received frame's raw bytes (`signed` per its flag).
    pub fn check(&mut self, raw: &[u8], signed: bool) -> Result<(), Refused> {
        if !signed {
            return if self.accept_unsigned {
                Ok(())
            } else {
                Err(Refused::Unsigned)
            };
        }
        if raw.len() < 12 + 13 {
            return Err(Refused::BadSignature);
        }
        let (body, sig) = raw.split_at(raw.len() - 6);
        if self.signature(body) != sig {
            return Err(Refused::BadSignature);
        }
        let t = &body[body.len() - 6..];
        let ts = u64::from_le_bytes([t[0], t[1], t[2], t[3], t[4], t[5], 0, 0]);
        let link = body[body.len() - 7];
        let key = (link, raw[5], raw[6]);
        match self.streams.get(&key) {
            Some(&last) if ts <= last => return Err(Refused::Replay),
            None if ts + ONE_MINUTE < self.next => return Err(Refused::Replay),
            _ => {}
        }
        self.streams.insert(key, ts);
        self.next = self.next.max(ts);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mav::codec::{Decoded, Decoder, encode};
    use mavlink::dialects::common::*;

    fn hb() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())
    }

    #[test]
    fn signed_frames_decode_verify_and_replays_are_refused() {
        let key = [7u8; 32];
        let mut tx = Signing::new(key, 1, 1000, false);
        let mut rx = Signing::new(key, 0, 1000, false);
        let mut f = encode(1, 1, 0, &hb());
        tx.sign(&mut f, 5000);
        let mut d = Decoder::new();
        d.push(&f);
        let Some(Decoded::Frame(fr)) = d.next(true) else {
            panic!("signed frame not decoded")
        };
        assert!(fr.signed);
        assert_eq!(rx.check(&fr.raw, true), Ok(()));
        assert_eq!(rx.check(&fr.raw, true), Err(Refused::Replay));
        let mut bad = fr.raw.clone();
        let n = bad.len();
        bad[n - 1] ^= 1;
        assert_eq!(rx.check(&bad, true), Err(Refused::BadSignature));
        let other = Signing::new([8u8; 32], 0, 0, false).signature(&fr.raw[..n - 6]);
        assert_ne!(&other[..], &fr.raw[n - 6..]);
        assert_eq!(
            rx.check(&encode(1, 1, 1, &hb()), false),
            Err(Refused::Unsigned)
        );
        // Timestamps grow, from at least the clock.
        let mut g = encode(1, 1, 1, &hb());
        tx.sign(&mut g, 10);
        let ts = |r: &[u8]| {
            let t = &r[r.len() - 12..r.len() - 6];
            u64::from_le_bytes([t[0], t[1], t[2], t[3], t[4], t[5], 0, 0])
        };
        assert_eq!(ts(&f), 5000);
        assert_eq!(ts(&g), 5001);
    }

    #[test]
    fn key_files_raw_hex_and_passphrase() {
        let dir = std::env::temp_dir().join(format!("ganpd-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("k");
        std::fs::write(&p, [3u8; 32]).unwrap();
        assert_eq!(key_from_file(&p).unwrap(), [3u8; 32]);
        std::fs::write(&p, "0f".repeat(32) + "\n").unwrap();
        assert_eq!(key_from_file(&p).unwrap(), [0x0f; 32]);
        std::fs::write(&p, "correct horse\n").unwrap();
        let k = key_from_file(&p).unwrap();
        assert_eq!(k, <[u8; 32]>::from(Sha256::digest(b"correct horse")));
        std::fs::write(&p, "").unwrap();
        let e = key_from_file(&p).unwrap_err();
        assert!(e.contains("empty") && !e.contains("horse"));
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(timestamp_from_unix_us(1_420_070_400_000_000 + 100), 10);
    }
}
