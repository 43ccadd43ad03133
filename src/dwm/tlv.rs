//! Generic (TLV) mode: `[type u8][len u8][value; len]`, integers little-endian.
//!
//! The daemon polls `dwm_status_get` (`32 00`, answered `40 01 00 5A LL flags`) and asks for
//! the location when its bit 0 says a new one is ready, or polls `dwm_loc_get` (`0C 00`) at the
//! update rate on a module that does not answer the status. A tag answers `dwm_loc_get`
//!
//! ```text
//! 40 01 <err>                                    status, 0 = ok
//! 41 0D x:i32 y:i32 z:i32 qf:u8                  position, millimetres
//! 49 LL cnt:u8 {addr:u16 dist:u32 dqf:u8 ax:i32 ay:i32 az:i32 aqf:u8}*cnt
//! ```
//!
//! (20 bytes per anchor; an anchor node answers type 48 with `{addr, dist:u32, qf:u8}` entries
//! whose address width sources disagree on, so the stride is derived as (LL - 1) / cnt).
//! The decoder checks every length against its type, drops one byte and retries on anything
//! that does not fit (shell text in TLV mode, line noise), and reports each drop with its
//! offset: it resynchronises within one frame.

use super::{AnchorRange, LocationFrame};

/// `dwm_loc_get` request.
pub const LOC_GET: [u8; 2] = [0x0C, 0x00];
/// `dwm_pos_get` request.
pub const POS_GET: [u8; 2] = [0x02, 0x00];
/// `dwm_status_get` request: answered `40 01 00 5A LL flags` (LL 1 on early firmware, 2 on
/// PANS R2), flag bit 0 = a new location is ready.
pub const STATUS_GET: [u8; 2] = [0x32, 0x00];
/// `dwm_status_get`'s "location data ready" flag.
pub const STATUS_LOC_READY: u16 = 1 << 0;
/// `dwm_status_get`'s "joined the UWB network" flag.
pub const STATUS_UWBMAC_JOINED: u16 = 1 << 1;

const T_STATUS: u8 = 0x40;
const T_POS: u8 = 0x41;
const T_RANGES_ANCHOR: u8 = 0x48;
const T_RANGES_TAG: u8 = 0x49;
const T_FLAGS: u8 = 0x5A;

/// Status codes of the `40 01 <err>` item.
pub fn status_text(code: u8) -> &'static str {
    match code {
        0 => "ok",
        1 => "unknown command or broken frame",
        2 => "internal error",
        3 => "invalid parameter",
        4 => "busy",
        5 => "operation not permitted",
        _ => "unknown status",
    }
}

/// What the decoder found.
#[derive(Debug, Clone, PartialEq)]
pub enum TlvEvent {
    /// A complete `dwm_loc_get` answer.
    Location(LocationFrame),
    /// A non-zero status (the request was refused).
    Error { code: u8, offset: u64 },
    /// A status-ok answer with no location items (e.g. to another request).
    Ok { offset: u64 },
    /// A `dwm_status_get` answer: the module's status flags ([`STATUS_LOC_READY`], ...).
    Flags { flags: u16, offset: u64 },
    /// Bytes dropped while resynchronising, from `offset`.
    Skipped { offset: u64, count: usize },
}

/// Byte-in, event-out decoder of TLV responses.
#[derive(Debug, Default, Clone)]
pub struct TlvDecoder {
    buf: Vec<u8>,
    start: u64,
    skipped_at: Option<(u64, usize)>,
}

enum Item<'a> {
    Incomplete,
    Invalid,
    Found(u8, &'a [u8]),
}

fn item(buf: &[u8]) -> Item<'_> {
    if buf.len() < 2 {
        return Item::Incomplete;
    }
    let (t, len) = (buf[0], buf[1] as usize);
    let ok = match t {
        T_STATUS => len == 1,
        T_POS => len == 13,
        T_RANGES_TAG => len >= 1 && (len - 1) % 20 == 0,
        T_RANGES_ANCHOR => len >= 1,
        T_FLAGS => len == 1 || len == 2,
        _ => false,
    };
    if !ok {
        return Item::Invalid;
    }
    if buf.len() < 2 + len {
        return Item::Incomplete;
    }
    let v = &buf[2..2 + len];
    // Quality factors are 0..100: anything else is a damaged item.
    let qualities_ok = match t {
        T_POS => v[12] <= 100,
        T_RANGES_TAG => {
            v[0] as usize * 20 + 1 == len
                && (0..v[0] as usize).all(|i| v[1 + 20 * i + 6] <= 100 && v[1 + 20 * i + 19] <= 100)
        }
        _ => true,
    };
    if !qualities_ok {
        return Item::Invalid;
    }
    Item::Found(t, v)
}

fn i32_at(b: &[u8], k: usize) -> i32 {
    i32::from_le_bytes([b[k], b[k + 1], b[k + 2], b[k + 3]])
}

fn u32_at(b: &[u8], k: usize) -> u32 {
    u32::from_le_bytes([b[k], b[k + 1], b[k + 2], b[k + 3]])
}

fn mm(v: i32) -> f64 {
    f64::from(v) / 1000.0
}

impl TlvDecoder {
    /// A decoder at stream offset 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Append bytes read from the port.
    pub fn push(&mut self, data: &[u8]) {
        self.buf.extend_from_slice(data);
    }

    fn skip(&mut self, n: usize) {
        match &mut self.skipped_at {
            Some((_, c)) => *c += n,
            None => self.skipped_at = Some((self.start, n)),
        }
        self.buf.drain(..n);
        self.start += n as u64;
    }

    fn consume(&mut self, n: usize) {
        self.buf.drain(..n);
        self.start += n as u64;
    }

    /// The next event, or `None` until more bytes arrive. `end_of_burst` says the line has
    /// been silent long enough that a partial answer will not be completed (the caller's
    /// timer, e.g. 20 ms after the last byte): pending bytes are then dropped and reported.
    pub fn next_event(&mut self, end_of_burst: bool) -> Option<TlvEvent> {
        'answers: loop {
            if self.buf.is_empty() {
                return self.flush_skipped();
            }
            if self.buf[0] != T_STATUS {
                self.skip(1);
                continue;
            }
            let offset = self.start;
            match item(&self.buf) {
                // Silence inside an answer: it will not be completed; drop its first byte and
                // look for the next answer in what is left.
                Item::Incomplete if end_of_burst => {
                    self.skip(1);
                    continue;
                }
                Item::Incomplete => return None,
                Item::Invalid => {
                    self.skip(1);
                    continue;
                }
                Item::Found(_, v) => {
                    let code = v[0];
                    if code != 0 {
                        if let Some(e) = self.flush_skipped() {
                            return Some(e);
                        }
                        self.consume(3);
                        return Some(TlvEvent::Error { code, offset });
                    }
                }
            }
            // Status ok: the items that follow, up to the range list (the last item of a
            // location answer), the next status, or bytes that are no item.
            let mut k = 3;
            let mut position = None;
            let mut ranges: Option<Vec<AnchorRange>> = None;
            while ranges.is_none() {
                let rest = &self.buf[k..];
                if rest.is_empty() && !end_of_burst {
                    return None;
                }
                match item(rest) {
                    Item::Incomplete if !end_of_burst => return None,
                    // Cut short inside an item (or a damaged length): the answer is dropped
                    // from its first byte on and the rest is scanned again.
                    Item::Incomplete if !rest.is_empty() => {
                        self.skip(1);
                        continue 'answers;
                    }
                    // dwm_loc_get answers a position and then the range list, always (with a
                    // count of 0 when nothing is in range): a position followed by anything else,
                    // or a range list whose length or contents do not hold together, is a
                    // damaged answer, dropped like a cut one (from its first byte, the rest
                    // scanned again), never read as an answer without ranges.
                    Item::Invalid | Item::Found(T_STATUS | T_FLAGS, _) | Item::Incomplete
                        if position.is_some()
                            || matches!(rest.first(), Some(&(T_RANGES_TAG | T_RANGES_ANCHOR))) =>
                    {
                        self.skip(1);
                        continue 'answers;
                    }
                    Item::Incomplete | Item::Invalid | Item::Found(T_STATUS, _) => break,
                    // A status answer: its one item, alone after the status.
                    Item::Found(T_FLAGS, v) => {
                        let flags = u16::from(v[0]) | v.get(1).map_or(0, |h| u16::from(*h) << 8);
                        k += 2 + v.len();
                        if let Some(e) = self.flush_skipped() {
                            return Some(e);
                        }
                        self.consume(k);
                        return Some(TlvEvent::Flags { flags, offset });
                    }
                    Item::Found(T_POS, v) => {
                        position = Some((
                            [mm(i32_at(v, 0)), mm(i32_at(v, 4)), mm(i32_at(v, 8))],
                            v[12],
                        ));
                        k += 2 + v.len();
                    }
                    Item::Found(T_RANGES_TAG, v) => {
                        let cnt = v[0] as usize;
                        if v.len() != 1 + 20 * cnt {
                            break;
                        }
                        ranges = Some(
                            (0..cnt)
                                .map(|i| {
                                    let e = &v[1 + 20 * i..];
                                    AnchorRange {
                                        id: u16::from_le_bytes([e[0], e[1]]),
                                        dist_m: f64::from(u32_at(e, 2)) / 1000.0,
                                        quality: e[6],
                                        anchor_pos: [
                                            mm(i32_at(e, 7)),
                                            mm(i32_at(e, 11)),
                                            mm(i32_at(e, 15)),
                                        ],
                                    }
                                })
                                .collect(),
                        );
                        k += 2 + v.len();
                    }
                    Item::Found(T_RANGES_ANCHOR, v) => {
                        let cnt = v[0] as usize;
                        let stride = (v.len() - 1).checked_div(cnt).unwrap_or(7);
                        // Entries of a 2-byte or an 8-byte address, a 4-byte distance and a
                        // quality: 7 or 13 bytes, nothing else.
                        if !matches!(stride, 7 | 13) || v.len() != 1 + stride * cnt {
                            self.skip(1);
                            continue 'answers;
                        }
                        let aw = stride - 5; // address width: 2 or 8 bytes
                        ranges = Some(
                            (0..cnt)
                                .map(|i| {
                                    let e = &v[1 + stride * i..];
                                    AnchorRange {
                                        id: u16::from_le_bytes([e[0], e[1]]),
                                        dist_m: f64::from(u32_at(e, aw)) / 1000.0,
                                        quality: e[aw + 4],
                                        anchor_pos: [0.0; 3],
                                    }
                                })
                                .collect(),
                        );
                        k += 2 + v.len();
                    }
                    Item::Found(..) => break,
                }
            }
            if let Some(e) = self.flush_skipped() {
                return Some(e);
            }
            self.consume(k);
            return Some(match (ranges, position) {
                (Some(ranges), position) => TlvEvent::Location(LocationFrame { ranges, position }),
                (None, Some(p)) => TlvEvent::Location(LocationFrame {
                    ranges: Vec::new(),
                    position: Some(p),
                }),
                (None, None) => TlvEvent::Ok { offset },
            });
        }
    }

    fn flush_skipped(&mut self) -> Option<TlvEvent> {
        self.skipped_at
            .take()
            .map(|(offset, count)| TlvEvent::Skipped { offset, count })
    }
}

/// A tag's answer to `dwm_status_get`: status ok and the flags, two bytes (PANS R2).
pub fn encode_status_response(flags: u16) -> Vec<u8> {
    let [lo, hi] = flags.to_le_bytes();
    vec![T_STATUS, 1, 0, T_FLAGS, 2, lo, hi]
}

/// The TLV requests that turn the module into an anchor at `pos_mm` (millimetres):
/// `dwm_pos_set` (0x01, 13 bytes: x, y, z as i32 LE and quality 100), `dwm_cfg_anchor_set`
/// (0x07, 2 bytes: not initiator, not bridge, LED, BLE and firmware update on, UWB mode
/// active; no backhaul routing), then `dwm_reset` (0x14) to apply the node mode. Each is one
/// request, to be written alone and answered before the next.
pub fn encode_become_anchor(pos_mm: [i32; 3]) -> Vec<Vec<u8>> {
    let mut pos = vec![0x01, 13];
    for v in pos_mm {
        pos.extend_from_slice(&v.to_le_bytes());
    }
    pos.push(100);
    vec![pos, vec![0x07, 0x02, 0b0001_1110, 0x00], vec![0x14, 0x00]]
}

/// Encode a tag's `dwm_loc_get` answer, as the firmware sends it.
pub fn encode_loc_get_response(f: &LocationFrame) -> Vec<u8> {
    let to_mm = |v: f64| {
        ((v * 1000.0).round() as i64).clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
    };
    let mut out = vec![T_STATUS, 1, 0];
    let (p, q) = f.position.unwrap_or(([0.0; 3], 0));
    out.extend_from_slice(&[T_POS, 13]);
    for v in p {
        out.extend_from_slice(&to_mm(v).to_le_bytes());
    }
    out.push(q);
    let n = f.ranges.len().min(12);
    out.extend_from_slice(&[T_RANGES_TAG, (1 + 20 * n) as u8, n as u8]);
    for r in &f.ranges[..n] {
        out.extend_from_slice(&r.id.to_le_bytes());
        let d = ((r.dist_m * 1000.0).round().max(0.0) as u64).min(u64::from(u32::MAX)) as u32;
        out.extend_from_slice(&d.to_le_bytes());
        out.push(r.quality);
        for v in r.anchor_pos {
            out.extend_from_slice(&to_mm(v).to_le_bytes());
        }
        out.push(100);
    }
    out
}

/// Encode an error answer (`40 01 <code>`).
pub fn encode_error(code: u8) -> Vec<u8> {
    vec![T_STATUS, 1, code]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> LocationFrame {
        LocationFrame {
            ranges: vec![
                AnchorRange {
                    id: 0x1151,
                    anchor_pos: [5.0, 8.0, 2.25],
                    dist_m: 6.44,
                    quality: 100,
                },
                AnchorRange {
                    id: 0x0CA8,
                    anchor_pos: [-1.0, 8.0, 2.25],
                    dist_m: 6.5,
                    quality: 97,
                },
            ],
            position: Some(([2.55, -2.01, 1.71], 98)),
        }
    }

    fn all(d: &mut TlvDecoder, eob: bool) -> Vec<TlvEvent> {
        std::iter::from_fn(|| d.next_event(eob)).collect()
    }

    /// Bytes assembled by hand from the API guide's `dwm_loc_get` grammar (not by our encoder):
    /// the shell example's location (DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,...) with
    /// AN1 at x = -1.50 m to exercise a signed coordinate, little-endian throughout.
    const LOC_GET_KNOWN: &str = "40 01 00 \
        41 0D F6 09 00 00 DA 07 00 00 AE 06 00 00 62 \
        49 51 04 \
        51 11 28 19 00 00 64 88 13 00 00 40 1F 00 00 CA 08 00 00 64 \
        A8 0C 64 19 00 00 5F 24 FA FF FF 40 1F 00 00 CA 08 00 00 64 \
        1C 11 A8 0C 00 00 64 88 13 00 00 00 00 00 00 CA 08 00 00 64 \
        50 11 76 0C 00 00 64 00 00 00 00 00 00 00 00 CA 08 00 00 64";

    fn known_bytes() -> Vec<u8> {
        LOC_GET_KNOWN
            .split_whitespace()
            .map(|h| u8::from_str_radix(h, 16).unwrap())
            .collect()
    }

    fn known_frame() -> LocationFrame {
        let r = |id, anchor_pos, dist_m, quality| AnchorRange {
            id,
            anchor_pos,
            dist_m,
            quality,
        };
        LocationFrame {
            ranges: vec![
                r(0x1151, [5.0, 8.0, 2.25], 6.44, 100),
                r(0x0CA8, [-1.5, 8.0, 2.25], 6.5, 95),
                r(0x111C, [5.0, 0.0, 2.25], 3.24, 100),
                r(0x1150, [0.0, 0.0, 2.25], 3.19, 100),
            ],
            position: Some(([2.55, 2.01, 1.71], 98)),
        }
    }

    #[test]
    fn the_api_guides_loc_get_answer_decodes_and_encodes_to_the_same_bytes() {
        let bytes = known_bytes();
        assert_eq!(bytes.len(), 3 + 2 + 13 + 2 + 81);
        let mut d = TlvDecoder::new();
        d.push(&bytes);
        assert_eq!(all(&mut d, false), vec![TlvEvent::Location(known_frame())]);
        assert_eq!(encode_loc_get_response(&known_frame()), bytes);
    }

    #[test]
    fn round_trip_with_signed_coordinates() {
        let bytes = encode_loc_get_response(&frame());
        assert_eq!(&bytes[..5], &[0x40, 0x01, 0x00, 0x41, 0x0D]);
        assert_eq!(bytes[18], 0x49);
        assert_eq!(bytes[19], 41);
        let mut d = TlvDecoder::new();
        d.push(&bytes);
        assert_eq!(all(&mut d, false), vec![TlvEvent::Location(frame())]);
    }

    #[test]
    fn byte_by_byte() {
        let bytes = encode_loc_get_response(&frame());
        let mut d = TlvDecoder::new();
        let mut got = Vec::new();
        for b in &bytes {
            d.push(&[*b]);
            got.extend(all(&mut d, false));
        }
        assert_eq!(got, vec![TlvEvent::Location(frame())]);
    }

    #[test]
    fn status_answers_of_one_and_two_flag_bytes_decode_between_locations() {
        let mut d = TlvDecoder::new();
        // Early firmware's one byte (ready), PANS R2's two (joined only), then a location.
        d.push(&[0x40, 0x01, 0x00, 0x5A, 0x01, 0x03]);
        d.push(&encode_status_response(STATUS_UWBMAC_JOINED | 0x0100));
        d.push(&encode_loc_get_response(&frame()));
        assert_eq!(
            all(&mut d, false),
            vec![
                TlvEvent::Flags {
                    flags: 0x03,
                    offset: 0
                },
                TlvEvent::Flags {
                    flags: 0x0102,
                    offset: 6
                },
                TlvEvent::Location(frame()),
            ]
        );
        // A position followed by a flags item is a damaged location answer (a fuzz case:
        // `49 01 00`, an empty range list, hit into `5A 01 00`), never a location without ranges.
        let mut d = TlvDecoder::new();
        let mut bytes = encode_loc_get_response(&LocationFrame {
            ranges: Vec::new(),
            position: Some(([0.0, 0.0, 0.07], 0)),
        });
        let n = bytes.len();
        bytes[n - 3] = 0x5A;
        d.push(&bytes);
        let got = all(&mut d, true);
        assert!(
            got.iter().all(|e| !matches!(e, TlvEvent::Location(_))),
            "{got:?}"
        );
        // A flags item of 3 bytes is no status answer: skipped, and named.
        let mut d = TlvDecoder::new();
        d.push(&[0x40, 0x01, 0x00, 0x5A, 0x03, 0x01, 0x00, 0x00]);
        let got = all(&mut d, true);
        assert!(
            got.iter().all(|e| !matches!(e, TlvEvent::Flags { .. })),
            "{got:?}"
        );
    }

    #[test]
    fn error_reply_to_a_broken_frame() {
        // A lone \r in TLV mode is answered 40 01 01.
        let mut d = TlvDecoder::new();
        d.push(&encode_error(1));
        assert_eq!(
            all(&mut d, false),
            vec![TlvEvent::Error { code: 1, offset: 0 }]
        );
        assert_eq!(status_text(1), "unknown command or broken frame");
    }

    #[test]
    fn shell_text_in_tlv_mode_is_skipped_and_reported() {
        let mut d = TlvDecoder::new();
        let mut bytes = b"dwm> DIST,4,AN0\r\n".to_vec();
        let garbage = bytes.len();
        bytes.extend(encode_loc_get_response(&frame()));
        d.push(&bytes);
        let evs = all(&mut d, false);
        assert_eq!(
            evs,
            vec![
                TlvEvent::Skipped {
                    offset: 0,
                    count: garbage
                },
                TlvEvent::Location(frame())
            ]
        );
    }

    #[test]
    fn truncated_answer_is_dropped_at_end_of_burst() {
        let bytes = encode_loc_get_response(&frame());
        let mut d = TlvDecoder::new();
        d.push(&bytes[..30]);
        assert_eq!(all(&mut d, false), vec![]);
        assert_eq!(
            all(&mut d, true),
            vec![TlvEvent::Skipped {
                offset: 0,
                count: 30
            }]
        );
        d.push(&bytes);
        assert_eq!(all(&mut d, false), vec![TlvEvent::Location(frame())]);
    }

    #[test]
    fn wrong_stride_is_not_misread() {
        // A 13-byte stride (a known driver bug's assumption) must not parse as a tag list.
        let mut bytes = vec![0x40, 1, 0, 0x41, 13];
        bytes.extend([0u8; 13]);
        bytes.extend([0x49, 1 + 13, 1]);
        bytes.extend([0u8; 13]);
        let mut d = TlvDecoder::new();
        d.push(&bytes);
        let evs = all(&mut d, true);
        assert!(
            evs.iter()
                .all(|e| !matches!(e, TlvEvent::Location(f) if !f.ranges.is_empty())),
            "{evs:?}"
        );
    }

    #[test]
    fn anchor_node_list_with_derived_stride() {
        for aw in [2usize, 8] {
            let stride = aw + 5;
            let mut v = vec![2u8];
            for (addr, dist) in [(0x1151u16, 6440u32), (0x0CA8, 6500)] {
                let mut e = vec![0u8; stride];
                e[..2].copy_from_slice(&addr.to_le_bytes());
                e[aw..aw + 4].copy_from_slice(&dist.to_le_bytes());
                e[aw + 4] = 90;
                v.extend(e);
            }
            let mut bytes = vec![0x40, 1, 0, 0x48, v.len() as u8];
            bytes.extend(v);
            let mut d = TlvDecoder::new();
            d.push(&bytes);
            match all(&mut d, true).as_slice() {
                [TlvEvent::Location(f)] => {
                    assert_eq!(f.ranges.len(), 2);
                    assert_eq!(f.ranges[1].id, 0x0CA8);
                    assert_eq!(f.ranges[1].dist_m, 6.5);
                    assert_eq!(f.ranges[1].quality, 90);
                }
                other => panic!("stride {stride}: {other:?}"),
            }
        }
    }
}
