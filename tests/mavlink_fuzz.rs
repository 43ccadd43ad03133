//! MAVLink frames through the decoder, damaged: 300,000 datagrams and 300,000 stream chunks of
//! garbage (stray magic bytes, fragments of real frames, noise), a mutated frame and two good
//! frames. No panic, every error names an offset inside the input, and the good frames after
//! the damage come out.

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

fn case(rng: &mut ChaCha8Rng) -> (Vec<u8>, Vec<MavMessage>) {
    let msgs: Vec<MavMessage> = (0..3).map(|_| random_msg(rng)).collect();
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
    for c in 0..CASES {
        let (bytes, good) = case(&mut rng);
        let start = total;
        total += bytes.len() as u64;
        d.push(&bytes);
        let mut got = Vec::new();
        let mut log = Vec::new();
        while let Some(x) = d.next(true) {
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
}

#[test]
fn stream_chunks_with_damage_resynchronise() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5717);
    let mut d = Decoder::new();
    let mut expected = Vec::new();
    let mut got = Vec::new();
    for _ in 0..CASES {
        let (bytes, good) = case(&mut rng);
        expected.push(good[1].clone());
        let mut k = 0;
        while k < bytes.len() {
            let n = rng.random_range(1..=40).min(bytes.len() - k);
            d.push(&bytes[k..k + n]);
            k += n;
            while let Some(x) = d.next(false) {
                if let Decoded::Frame(f) = x {
                    got.push(f.msg);
                }
            }
        }
    }
    while let Some(x) = d.next(true) {
        if let Decoded::Frame(f) = x {
            got.push(f.msg);
        }
    }
    // Every case's last good frame comes out, in order.
    let mut it = got.iter();
    for (c, e) in expected.iter().enumerate() {
        assert!(it.any(|g| g == e), "case {c}: frame lost in the stream");
    }
}
