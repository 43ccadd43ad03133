//! 10^6 arbitrary or mutated byte strings through the DWM1001 decoders: no panic, no
//! non-finite value out, resynchronisation within one line (shell) or one frame (TLV), and
//! (TLV) no reply read whose structure bytes were damaged. Neither interface carries a
//! checksum, so damage confined to a value is read as sent; the test states how often.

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

/// The DWM1001 API guide's `dwm_loc_get` answer, checked byte for byte and independently of
/// the decoder: status `40 01 00`; position `41 0D` x, y, z (i32 mm) and a quality <= 100;
/// then a tag's range list `49 (1 + 20 n) n` with n entries of address (2), distance (4),
/// quality <= 100, position (13, its quality <= 100), or an anchor's `48 (1 + s n) n` with
/// entries of s = 7 or 13 bytes (address of 2 or 8, distance, quality <= 100); nothing after.
fn is_loc_get_answer(b: &[u8]) -> bool {
    if b.len() < 21 || b[..5] != [0x40, 0x01, 0x00, 0x41, 0x0D] || b[17] > 100 {
        return false;
    }
    let (t, len, n) = (b[18], b[19] as usize, b[20] as usize);
    if b.len() != 20 + len || len == 0 {
        return false;
    }
    let entries = &b[21..];
    match t {
        0x49 => {
            len == 1 + 20 * n
                && entries
                    .chunks(20)
                    .all(|e| e.len() == 20 && e[6] <= 100 && e[19] <= 100)
        }
        0x48 => {
            let s = (len - 1).checked_div(n).unwrap_or(7);
            matches!(s, 7 | 13)
                && len == 1 + s * n
                && entries.chunks(s).all(|e| e.len() == s && e[s - 1] <= 100)
        }
        _ => false,
    }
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
    let (mut structural_cases, mut value_cases, mut value_read) = (0usize, 0usize, 0usize);
    let mut spliced = 0usize;
    for case in 0..CASES {
        let frames: Vec<LocationFrame> = (0..3).map(|_| random_frame(&mut rng)).collect();
        let enc: Vec<Vec<u8>> = frames.iter().map(encode_loc_get_response).collect();
        let mut bytes = garbage(&mut rng, &enc[0]);
        let mut damaged = enc[0].clone();
        if case % 2 == 1 {
            mutate(&mut rng, &mut damaged);
        }
        // The bytes of the reply's structure: the status TLV (type, length, error code), the
        // position TLV's type and length, the ranges TLV's type, length and count. The
        // interface has no checksum, so damage to a value byte (a distance, a coordinate)
        // cannot be seen here; damage to the structure must be.
        // Damage that turned one valid structure into another (a tag's range list of none
        // into an anchor's of none: 49 01 00 into 48 01 00) is no structural damage a reader
        // can see; the independent grammar below tells.
        let structural = [0usize, 1, 2, 3, 4, 18, 19, 20]
            .iter()
            .any(|&k| damaged.get(k) != enc[0].get(k))
            && !is_loc_get_answer(&damaged);
        let value_damaged = !structural && damaged != enc[0];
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
        // A reply out that was never sent comes from the damaged one: never when its structure
        // was hit; at the rate the damage spares the structure when only values were hit.
        let forged_in_stream = got.iter().filter(|g| !enc.contains(g)).count();
        // The damaged reply on its own (no garbage before it to splice with), then the two
        // good ones: what a reply out that was never sent can only come from.
        let forged = {
            let mut alone = TlvDecoder::new();
            alone.push(&damaged);
            alone.push(&enc[1]);
            alone.push(&enc[2]);
            let mut n = 0;
            while let Some(e) = alone.next_event(true) {
                if let TlvEvent::Location(f) = e {
                    n += usize::from(!enc.contains(&encode_loc_get_response(&f)));
                }
            }
            n
        };
        if structural {
            assert_eq!(
                forged, 0,
                "case {case}: a reply with damaged structure was read: {damaged:02x?}"
            );
            structural_cases += 1;
        } else if value_damaged {
            value_cases += 1;
            value_read += usize::from(forged > 0);
        } else {
            // Garbage that splices a fragment of a real reply onto stray type bytes can make
            // a well-formed reply by chance (a position of one, a range list of none).
            spliced += usize::from(forged_in_stream > 0);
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
    eprintln!(
        "TLV: {structural_cases} replies with damaged structure, none read; {value_read} of {value_cases} with only values damaged read as sent (no checksum to catch them: the fusion's residual gate must); {spliced} of {} undamaged cases read a reply spliced out of the garbage",
        CASES - structural_cases - value_cases
    );
    assert!(structural_cases > 50_000 && value_cases > 10_000);
    // The garbage is built to look like the stream (fragments of the real reply, stray type
    // bytes): a reply cut short whose rest the garbage fills is, without a checksum, a reply.
    // Measured 1766 of 250360 (0.7 %); a decoder that skipped its length and quality checks
    // reads many more.
    assert!(
        spliced * 100 < CASES - structural_cases - value_cases,
        "{spliced} spliced replies"
    );
}
