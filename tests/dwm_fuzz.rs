//! 10^6 arbitrary or mutated byte strings through the DWM1001 decoders: no panic, no
//! non-finite value out, and resynchronisation within one line (shell) or one frame (TLV).

use ganpd::dwm::shell::{ShellDecoder, ShellEvent, encode_lec};
use ganpd::dwm::tlv::{TlvDecoder, TlvEvent, encode_loc_get_response};
use ganpd::dwm::{AnchorRange, LocationFrame};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const CASES: usize = 500_000; // per decoder: 10^6 in all

fn random_frame(rng: &mut ChaCha8Rng) -> LocationFrame {
    let n = rng.random_range(0..=4);
    let q =
        |rng: &mut ChaCha8Rng, lo: f64, hi: f64| (rng.random_range(lo..hi) * 100.0).round() / 100.0;
    LocationFrame {
        ranges: (0..n)
            .map(|_| AnchorRange {
                id: rng.random(),
                anchor_pos: [
                    q(rng, -300.0, 300.0),
                    q(rng, -300.0, 300.0),
                    q(rng, -5.0, 5.0),
                ],
                dist_m: q(rng, 0.0, 60.0),
                quality: 100,
            })
            .collect(),
        position: rng.random_bool(0.7).then(|| {
            (
                [
                    q(rng, -300.0, 300.0),
                    q(rng, -300.0, 300.0),
                    q(rng, -5.0, 5.0),
                ],
                rng.random_range(0..=100),
            )
        }),
    }
}

/// Bytes that look like the real stream: fragments of lines, prompts, noise.
fn garbage(rng: &mut ChaCha8Rng, sample: &[u8]) -> Vec<u8> {
    let len = rng.random_range(0..96);
    let mut g = Vec::with_capacity(len);
    while g.len() < len {
        match rng.random_range(0..6) {
            0 => g.extend_from_slice(b"dwm> "),
            1 => g.extend_from_slice(b"DIST,"),
            2 => {
                let a = rng.random_range(0..sample.len());
                let b = rng.random_range(a..=sample.len());
                g.extend_from_slice(&sample[a..b]);
            }
            3 => g.push([b'\r', b'\n', b',', 0x40, 0x01, 0x49][rng.random_range(0..6)]),
            _ => g.push(rng.random()),
        }
    }
    g
}

fn mutate(rng: &mut ChaCha8Rng, bytes: &mut [u8]) {
    if bytes.is_empty() {
        return;
    }
    for _ in 0..rng.random_range(1..4) {
        let k = rng.random_range(0..bytes.len());
        bytes[k] = rng.random();
    }
}

fn push_in_chunks<F: FnMut(&[u8])>(rng: &mut ChaCha8Rng, bytes: &[u8], mut f: F) {
    let mut k = 0;
    while k < bytes.len() {
        let n = rng.random_range(1..=32).min(bytes.len() - k);
        f(&bytes[k..k + n]);
        k += n;
    }
}

fn finite(f: &LocationFrame) -> bool {
    f.ranges.iter().all(|r| {
        r.dist_m.is_finite() && r.dist_m >= 0.0 && r.anchor_pos.iter().all(|v| v.is_finite())
    }) && f
        .position
        .is_none_or(|(p, q)| p.iter().all(|v| v.is_finite()) && q <= 100)
}

#[test]
fn shell_decoder_survives_and_resynchronises() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5e11);
    let mut d = ShellDecoder::new();
    for case in 0..CASES {
        let want = random_frame(&mut rng);
        let line = encode_lec(&want);
        let mut bytes = garbage(&mut rng, line.as_bytes());
        if case % 2 == 1 {
            // A mutated copy of a real line in the garbage.
            let mut m = line.clone().into_bytes();
            mutate(&mut rng, &mut m);
            bytes.extend(m);
        }
        bytes.extend_from_slice(b"\r\n");
        bytes.extend_from_slice(line.as_bytes());
        let mut got = Vec::new();
        push_in_chunks(&mut rng, &bytes, |c| {
            d.push(c);
            while let Some(e) = d.next_event() {
                if let ShellEvent::Location(f) = e {
                    assert!(finite(&f), "case {case}: non-finite values out: {f:?}");
                    got.push(f);
                }
            }
        });
        assert_eq!(
            got.last(),
            Some(&want),
            "case {case}: the line after the garbage was lost"
        );
    }
}

#[test]
fn tlv_decoder_survives_and_resynchronises() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x71f);
    let mut d = TlvDecoder::new();
    let mut next_lost = 0usize;
    for case in 0..CASES {
        let frames: Vec<LocationFrame> = (0..3).map(|_| random_frame(&mut rng)).collect();
        let enc: Vec<Vec<u8>> = frames.iter().map(encode_loc_get_response).collect();
        let mut bytes = garbage(&mut rng, &enc[0]);
        let mut damaged = enc[0].clone();
        if case % 2 == 1 {
            mutate(&mut rng, &mut damaged);
        }
        bytes.extend(&damaged);
        bytes.extend(&enc[1]);
        bytes.extend(&enc[2]);
        let mut got = Vec::new();
        push_in_chunks(&mut rng, &bytes, |c| {
            d.push(c);
            while let Some(e) = d.next_event(false) {
                if let TlvEvent::Location(f) = e {
                    assert!(finite(&f), "case {case}: {f:?}");
                    got.push(encode_loc_get_response(&f));
                }
            }
        });
        // The line falls silent: whatever is pending is flushed.
        while let Some(e) = d.next_event(true) {
            if let TlvEvent::Location(f) = e {
                got.push(encode_loc_get_response(&f));
            }
        }
        // Garbage can line up with the next frame's first bytes and take it: at most one
        // frame is lost, so the one after is always there.
        assert!(
            got.contains(&enc[2]),
            "case {case}: two frames after garbage and a damaged frame were lost"
        );
        next_lost += usize::from(!got.contains(&enc[1]));
    }
    assert!(
        next_lost * 100 < CASES,
        "the frame right after the damage was lost in {next_lost} of {CASES} cases"
    );
}
