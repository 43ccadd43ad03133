//! MAVLink frames through the decoder, damaged: 300,000 datagrams and 300,000 stream chunks of
//! garbage (stray magic bytes, fragments of real frames, noise), a mutated frame and two good
//! frames. No panic, every error names an offset inside the input, the good frames after
//! the damage come out, and the damage yields a frame only at the rate CRC-16 collisions
//! allow: every candidate frame the decoder judges by its CRC (a `BadCrc` error, or a frame
//! out) passes a wrong one with probability 2^-16, so the frames out that were never sent
//! are at most about (CRC checks) / 65536. A decoder that skipped its CRC would put out
//! thousands.

use ganpd::mav::codec::{DecodeError, Decoded, Decoder, encode};
use mavlink::dialects::common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const CASES: usize = 300_000;

fn random_msg(rng: &mut ChaCha8Rng) -> MavMessage {
    match rng.random_range(0..4) {
        0 => MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: rng.random(),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_truncate(rng.random()),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
        1 => MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_DO_GRIPPER,
            result: MavResult::MAV_RESULT_ACCEPTED,
            progress: rng.random(),
            result_param2: rng.random(),
            target_system: 1,
            target_component: 191,
        }),
        2 => MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: rng.random(),
            x: rng.random_range(-100.0..100.0),
            y: rng.random_range(-100.0..100.0),
            z: rng.random_range(-10.0..0.0),
            ..Default::default()
        }),
        _ => MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: rng.random(),
            target_system: 0,
            target_component: 0,
        }),
    }
}

fn garbage(rng: &mut ChaCha8Rng, sample: &[u8]) -> Vec<u8> {
    let len = rng.random_range(0..64);
    let mut g = Vec::with_capacity(len);
    while g.len() < len {
        match rng.random_range(0..5) {
            0 => g.push(0xFD),
            1 => g.push(0xFE),
            2 => {
                let a = rng.random_range(0..sample.len());
                let b = rng.random_range(a..=sample.len());
                g.extend_from_slice(&sample[a..b]);
            }
            _ => g.push(rng.random()),
        }
    }
    g
}

/// Frames out that were never sent, against the CRC judgements made.
#[derive(Default)]
struct Collisions {
    /// Frames out whose message is none of the case's three.
    forged: u64,
    /// Candidate frames judged by their CRC: `BadCrc` errors plus frames out (and
    /// `BadPayload`, which passed the CRC).
    crc_checks: u64,
}

impl Collisions {
    fn see(&mut self, x: &Decoded, sent: &[MavMessage]) {
        match x {
            Decoded::Frame(f) => {
                self.crc_checks += 1;
                self.forged += u64::from(!sent.contains(&f.msg));
            }
            Decoded::Error(DecodeError::BadCrc { .. } | DecodeError::BadPayload { .. }) => {
                self.crc_checks += 1;
            }
            Decoded::Error(_) => {}
        }
    }

    /// The forged frames are within what CRC collisions explain: their expected count
    /// checks / 2^16, plus 5 standard deviations of the Poisson count and 3.
    fn judge(&self, what: &str) {
        let expected = self.crc_checks as f64 / 65536.0;
        let bound = expected + 5.0 * expected.sqrt() + 3.0;
        eprintln!(
            "{what}: {} frames never sent came out of {} CRC judgements (CRC-16 collisions explain {expected:.1}; bound {bound:.1})",
            self.forged, self.crc_checks
        );
        assert!(
            self.crc_checks > 100_000,
            "{what}: only {} CRC checks",
            self.crc_checks
        );
        assert!(
            (self.forged as f64) <= bound,
            "{what}: {} forged frames, CRC collisions explain {expected:.1}",
            self.forged
        );
    }
}

/// A case: garbage, a damaged frame, two good frames; the bytes, the two good messages, and
/// all three messages sent.
fn case_sent(rng: &mut ChaCha8Rng) -> (Vec<u8>, Vec<MavMessage>, Vec<MavMessage>) {
    let msgs: Vec<MavMessage> = (0..3).map(|_| random_msg(rng)).collect();
    let (bytes, good) = case_of(rng, &msgs);
    (bytes, good, msgs)
}

fn case_of(rng: &mut ChaCha8Rng, msgs: &[MavMessage]) -> (Vec<u8>, Vec<MavMessage>) {
    let enc: Vec<Vec<u8>> = msgs
        .iter()
        .enumerate()
        .map(|(k, m)| encode(1, 1, k as u8, m))
        .collect();
    let mut bytes = garbage(rng, &enc[0]);
    let mut damaged = enc[0].clone();
    for _ in 0..rng.random_range(1..4) {
        let k = rng.random_range(0..damaged.len());
        damaged[k] = rng.random();
    }
    bytes.extend(&damaged);
    bytes.extend(&enc[1]);
    bytes.extend(&enc[2]);
    (bytes, msgs[1..].to_vec())
}

fn offset_of(e: &DecodeError) -> u64 {
    match e {
        DecodeError::Garbage { offset, .. }
        | DecodeError::BadCrc { offset, .. }
        | DecodeError::Truncated { offset, .. }
        | DecodeError::Unknown { offset, .. }
        | DecodeError::BadPayload { offset, .. } => *offset,
    }
}

#[test]
fn datagrams_with_damage_still_deliver_the_frames_after_it() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x3a71);
    let mut d = Decoder::new();
    let mut total = 0u64;
    let mut lost_first = 0usize;
    let mut col = Collisions::default();
    for c in 0..CASES {
        let (bytes, good, sent) = case_sent(&mut rng);
        let start = total;
        total += bytes.len() as u64;
        d.push(&bytes);
        let mut got = Vec::new();
        let mut log = Vec::new();
        while let Some(x) = d.next(true) {
            col.see(&x, &sent);
            log.push(format!("{x:?}").chars().take(120).collect::<String>());
            match x {
                Decoded::Frame(f) => got.push(f.msg),
                Decoded::Error(e) => {
                    let o = offset_of(&e);
                    assert!(
                        o >= start && o < total,
                        "case {c}: offset {o} outside {start}..{total}: {e}"
                    );
                }
            }
        }
        assert!(
            got.contains(&good[1]),
            "case {c}: the last good frame was lost: {bytes:02x?}\n{log:#?}"
        );
        if !got.contains(&good[0]) {
            lost_first += 1;
        }
    }
    // A garbage header can cover the first good frame only if its CRC collides.
    assert!(
        lost_first * 1000 < CASES,
        "{lost_first} of {CASES} first good frames lost"
    );
    col.judge("datagrams");
}

#[test]
fn stream_chunks_with_damage_resynchronise() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5717);
    let mut d = Decoder::new();
    let mut expected = Vec::new();
    let mut got = Vec::new();
    let mut col = Collisions::default();
    // The messages of the last 20 cases: a stray header that claims 255 bytes holds the
    // frames inside it until its end arrives, so a case's frames can come out cases later.
    let mut recent: std::collections::VecDeque<MavMessage> = Default::default();
    for _ in 0..CASES {
        let (bytes, good, sent) = case_sent(&mut rng);
        recent.extend(sent);
        while recent.len() > 60 {
            recent.pop_front();
        }
        let recent_v: Vec<MavMessage> = recent.iter().cloned().collect();
        expected.push(good[1].clone());
        let mut k = 0;
        while k < bytes.len() {
            let n = rng.random_range(1..=40).min(bytes.len() - k);
            d.push(&bytes[k..k + n]);
            k += n;
            while let Some(x) = d.next(false) {
                col.see(&x, &recent_v);
                if let Decoded::Frame(f) = x {
                    got.push(f.msg);
                }
            }
        }
    }
    let recent_v: Vec<MavMessage> = recent.iter().cloned().collect();
    while let Some(x) = d.next(true) {
        col.see(&x, &recent_v);
        if let Decoded::Frame(f) = x {
            got.push(f.msg);
        }
    }
    col.judge("stream");
    // Every case's last good frame comes out, in order.
    let mut it = got.iter();
    for (c, e) in expected.iter().enumerate() {
        assert!(it.any(|g| g == e), "case {c}: frame lost in the stream");
    }
}
