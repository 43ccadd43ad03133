//! Shell mode: the `lec` CSV stream and the session that enters the shell and starts it.
//!
//! Line grammar (values in metres, two decimals, signed):
//!
//! ```text
//! DIST,<n>{,AN<i>,<ID 4 hex>,<ax>,<ay>,<az>,<dist>}*n[,POS,<x>,<y>,<z>,<qf>]\r\n
//! ```
//!
//! Quirks handled (each has a test): the prompt glued to the first line (`dwm> DIST,...`), the
//! prompt alone without a newline, banner and `[000044.950 INF]` log lines, command echo,
//! merged lines (two `DIST,` on one line: the last complete one wins), mangled lines (reported
//! with their byte offset), partial reads (the trailing fragment is kept), `\r\n` or `\n`
//! endings, runaway lines without a newline (dropped at a length cap).

use super::{AnchorRange, LocationFrame};
use std::fmt::Write as _;

/// The shell prompt.
pub const PROMPT: &str = "dwm> ";
/// Longest line kept (a full 4-anchor `lec` line is about 150 bytes).
pub const MAX_LINE: usize = 512;

/// What the decoder found in the byte stream.
#[derive(Debug, Clone, PartialEq)]
pub enum ShellEvent {
    /// A location update.
    Location(LocationFrame),
    /// The shell prompt (the shell is ready for a command).
    Prompt,
    /// A firmware log line (`[000044.950 INF] ...`).
    Log(String),
    /// Any other text: banner, command echo, command output.
    Text(String),
    /// A `DIST` line that does not parse; `offset` is the stream offset of its first byte.
    Malformed {
        offset: u64,
        line: String,
        reason: String,
    },
    /// More than [`MAX_LINE`] bytes without a newline were dropped from `offset` on.
    Overflow { offset: u64, dropped: usize },
    /// A line with no location in it and bytes the shell never prints (control bytes other
    /// than tab and CR, or anything above 0x7E): line noise, `bytes` long from `offset`.
    Garbled { offset: u64, bytes: usize },
}

/// Byte-in, event-out decoder of the shell's output.
#[derive(Debug, Default, Clone)]
pub struct ShellDecoder {
    buf: Vec<u8>,
    /// Stream offset of `buf[0]`.
    start: u64,
}

impl ShellDecoder {
    /// A decoder at stream offset 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Append bytes read from the port.
    pub fn push(&mut self, data: &[u8]) {
        self.buf.extend_from_slice(data);
    }

    /// Bytes held (a partial line).
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// The next event, or `None` until more bytes arrive.
    pub fn next_event(&mut self) -> Option<ShellEvent> {
        loop {
            if let Some(nl) = self.buf.iter().position(|&b| b == b'\n') {
                let offset = self.start;
                let line: Vec<u8> = self.buf.drain(..=nl).collect();
                self.start += line.len() as u64;
                if line.len() > MAX_LINE {
                    return Some(ShellEvent::Overflow {
                        offset,
                        dropped: line.len(),
                    });
                }
                if let Some(ev) = classify(&line[..line.len() - 1], offset) {
                    return Some(ev);
                }
                continue;
            }
            // No newline: a prompt waiting for input, or a partial line.
            if let Some(p) = find(&self.buf, PROMPT.as_bytes()) {
                if self.buf[p + PROMPT.len()..].is_empty() {
                    let text = String::from_utf8_lossy(&self.buf[..p]).trim().to_string();
                    self.start += self.buf.len() as u64;
                    self.buf.clear();
                    if !text.is_empty() {
                        // Text before the prompt on the same line (end of command output).
                        self.buf.extend_from_slice(PROMPT.as_bytes());
                        self.start -= PROMPT.len() as u64;
                        return Some(ShellEvent::Text(text));
                    }
                    return Some(ShellEvent::Prompt);
                }
            }
            if self.buf.len() > MAX_LINE {
                let offset = self.start;
                let dropped = self.buf.len();
                self.start += dropped as u64;
                self.buf.clear();
                return Some(ShellEvent::Overflow { offset, dropped });
            }
            return None;
        }
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Classify one line (without its `\n`).
fn classify(raw: &[u8], offset: u64) -> Option<ShellEvent> {
    let text = String::from_utf8_lossy(raw);
    let mut line = text.trim_end_matches(['\r', ' ', '\0']);
    let mut skipped = 0usize;
    let mut prompt = false;
    while let Some(rest) = line.strip_prefix("dwm>") {
        skipped += 4;
        prompt = true;
        let t = rest.trim_start_matches(' ');
        skipped += rest.len() - t.len();
        line = t;
    }
    if line.is_empty() {
        return prompt.then_some(ShellEvent::Prompt);
    }
    let starts: Vec<usize> = line.match_indices("DIST,").map(|(i, _)| i).collect();
    let noise = raw
        .iter()
        .any(|&b| (b < 0x20 && b != b'\t' && b != b'\r' && b != 0) || b > 0x7E);
    if starts.is_empty() && noise {
        return Some(ShellEvent::Garbled {
            offset,
            bytes: raw.len() + 1,
        });
    }
    if starts.is_empty() {
        if line.starts_with('[') && line.contains(']') {
            return Some(ShellEvent::Log(line.to_string()));
        }
        return Some(ShellEvent::Text(line.to_string()));
    }
    // Merged lines: the last complete DIST wins; earlier fragments are the tail of a lost line.
    let mut last_err = String::new();
    for &s in starts.iter().rev() {
        match parse_lec(&line[s..]) {
            Ok(f) => return Some(ShellEvent::Location(f)),
            Err(e) => {
                if last_err.is_empty() {
                    last_err = e;
                }
            }
        }
    }
    Some(ShellEvent::Malformed {
        offset: offset + skipped as u64 + starts[0] as u64,
        line: line.to_string(),
        reason: last_err,
    })
}

fn num(tok: Option<&str>, what: &str) -> Result<f64, String> {
    let t = tok.ok_or_else(|| format!("missing {what}"))?;
    let v: f64 = t
        .trim()
        .parse()
        .map_err(|_| format!("{what} `{t}` is not a number"))?;
    if !v.is_finite() || v.abs() > 1e5 {
        return Err(format!("{what} `{t}` out of range"));
    }
    Ok(v)
}

/// Parse one `DIST,...` line.
pub fn parse_lec(line: &str) -> Result<LocationFrame, String> {
    let mut it = line.split(',');
    if it.next() != Some("DIST") {
        return Err("does not start with DIST".into());
    }
    let n: usize = it
        .next()
        .and_then(|t| t.trim().parse().ok())
        .filter(|n| *n <= 15)
        .ok_or("bad anchor count")?;
    let mut ranges = Vec::with_capacity(n);
    for k in 0..n {
        let tag = it.next().ok_or_else(|| format!("missing AN{k}"))?;
        if !(tag.starts_with("AN") && tag.len() > 2 && tag[2..].chars().all(|c| c.is_ascii_digit()))
        {
            return Err(format!("expected AN{k}, found `{tag}`"));
        }
        let id_t = it.next().ok_or("missing anchor id")?;
        if id_t.len() != 4 {
            return Err(format!("anchor id `{id_t}` is not 4 hex digits"));
        }
        let id =
            u16::from_str_radix(id_t, 16).map_err(|_| format!("anchor id `{id_t}` is not hex"))?;
        let ax = num(it.next(), "anchor x")?;
        let ay = num(it.next(), "anchor y")?;
        let az = num(it.next(), "anchor z")?;
        let d = num(it.next(), "distance")?;
        if d < 0.0 {
            return Err(format!("negative distance {d}"));
        }
        ranges.push(AnchorRange {
            id,
            anchor_pos: [ax, ay, az],
            dist_m: d,
            quality: 100,
        });
    }
    let position = match it.next() {
        None => None,
        Some("POS") => {
            let x = num(it.next(), "x")?;
            let y = num(it.next(), "y")?;
            let z = num(it.next(), "z")?;
            let q = it
                .next()
                .and_then(|t| t.trim().parse::<u8>().ok())
                .filter(|q| *q <= 100)
                .ok_or("bad quality factor")?;
            Some(([x, y, z], q))
        }
        Some(t) => return Err(format!("unexpected `{t}` after {n} anchors")),
    };
    if let Some(t) = it.next() {
        return Err(format!("trailing `{t}`"));
    }
    Ok(LocationFrame { ranges, position })
}

/// Encode a frame as the firmware prints it.
pub fn encode_lec(f: &LocationFrame) -> String {
    let mut s = format!("DIST,{}", f.ranges.len());
    for (k, r) in f.ranges.iter().enumerate() {
        let _ = write!(
            s,
            ",AN{k},{:04X},{:.2},{:.2},{:.2},{:.2}",
            r.id, r.anchor_pos[0], r.anchor_pos[1], r.anchor_pos[2], r.dist_m
        );
    }
    if let Some((p, q)) = f.position {
        let _ = write!(s, ",POS,{:.2},{:.2},{:.2},{q}", p[0], p[1], p[2]);
    }
    s.push_str("\r\n");
    s
}

/// The shell commands that turn the module into an anchor at `pos_mm` (x, y, z millimetres,
/// the firmware's anchor coordinates): `aps` sets the position, `nma` the node mode (the
/// module resets into it).
pub fn encode_become_anchor(pos_mm: [i32; 3]) -> Vec<u8> {
    format!("aps {} {} {}\rnma\r", pos_mm[0], pos_mm[1], pos_mm[2]).into_bytes()
}

/// Where the shell session stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionState {
    /// `\r\r` sent, waiting for the prompt.
    Entering,
    /// In the shell; waiting briefly for a stream left running (a toggle must not stop it).
    WaitingForStream,
    /// `lec` sent, waiting for the first line.
    Starting,
    /// Lines arriving.
    Streaming,
    /// The stream stopped; `quit` sent, leaving the shell before entering it again.
    Leaving,
}

/// Session timing, seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionTiming {
    /// Wait for the prompt after `\r\r` before trying again.
    pub prompt_timeout: f64,
    /// Wait for a stream left running before sending `lec`.
    pub running_grace: f64,
    /// Wait for the first line after `lec`.
    pub start_timeout: f64,
    /// No line for this long means the stream is gone.
    pub stream_timeout: f64,
    /// Pause after `quit` before `\r\r`.
    pub quit_pause: f64,
}

impl Default for SessionTiming {
    fn default() -> Self {
        Self {
            prompt_timeout: 1.0,
            running_grace: 0.5,
            start_timeout: 1.5,
            stream_timeout: 2.0,
            quit_pause: 0.2,
        }
    }
}

/// The shell session: enters the shell and keeps `lec` streaming, without I/O.
///
/// `lec` is a toggle, and an empty `\r` repeats the last command, so the session never sends a
/// bare `\r` once in the shell and never sends `lec` while lines arrive. After a stream loss it
/// sends `quit` (in TLV mode that is a harmless broken frame) and enters again: a stream left
/// running resumes on entry by itself.
#[derive(Debug, Clone)]
pub struct ShellSession {
    state: SessionState,
    since: f64,
    last_line: f64,
    tries: u32,
    out: Vec<u8>,
    timing: SessionTiming,
}

impl ShellSession {
    /// A new session; call [`ShellSession::connected`] when the port opens.
    pub fn new(timing: SessionTiming) -> Self {
        Self {
            state: SessionState::Entering,
            since: 0.0,
            last_line: 0.0,
            tries: 0,
            out: Vec::new(),
            timing,
        }
    }

    /// The port (re)opened at `now`: start entering the shell.
    pub fn connected(&mut self, now: f64) {
        self.enter(now);
    }

    fn enter(&mut self, now: f64) {
        self.state = SessionState::Entering;
        self.since = now;
        self.out.extend_from_slice(b"\r\r");
    }

    /// Current state.
    pub fn state(&self) -> SessionState {
        self.state
    }

    /// Bytes to write to the port, if any.
    pub fn poll_transmit(&mut self) -> Option<Vec<u8>> {
        (!self.out.is_empty()).then(|| std::mem::take(&mut self.out))
    }

    /// A decoded event at `now`.
    pub fn handle_event(&mut self, now: f64, ev: &ShellEvent) {
        match ev {
            ShellEvent::Location(_) => {
                self.last_line = now;
                self.tries = 0;
                self.state = SessionState::Streaming;
            }
            ShellEvent::Prompt if self.state == SessionState::Entering => {
                self.state = SessionState::WaitingForStream;
                self.since = now;
            }
            _ => {}
        }
    }

    /// When [`ShellSession::handle_timeout`] is next due.
    pub fn poll_timeout(&self) -> f64 {
        let t = &self.timing;
        match self.state {
            SessionState::Entering => self.since + t.prompt_timeout,
            SessionState::WaitingForStream => self.since + t.running_grace,
            SessionState::Starting => self.since + t.start_timeout,
            SessionState::Streaming => self.last_line + t.stream_timeout,
            SessionState::Leaving => self.since + t.quit_pause,
        }
    }

    /// Advance the timers to `now`.
    pub fn handle_timeout(&mut self, now: f64) {
        if now < self.poll_timeout() {
            return;
        }
        match self.state {
            SessionState::Entering => {
                // No prompt: the module may be in TLV mode, or busy; try again.
                self.tries += 1;
                self.enter(now);
            }
            SessionState::WaitingForStream => {
                self.out.extend_from_slice(b"lec\r");
                self.state = SessionState::Starting;
                self.since = now;
            }
            SessionState::Starting | SessionState::Streaming => {
                self.tries += 1;
                self.out.extend_from_slice(b"quit\r");
                self.state = SessionState::Leaving;
                self.since = now;
            }
            SessionState::Leaving => self.enter(now),
        }
    }

    /// Recovery attempts since the last line.
    pub fn tries(&self) -> u32 {
        self.tries
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINE: &str = "DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,0.00,8.00,2.25,6.50,AN2,111C,5.00,0.00,2.25,3.24,AN3,1150,0.00,0.00,2.25,3.19,POS,2.55,2.01,1.71,98";

    fn events(bytes: &[u8]) -> Vec<ShellEvent> {
        let mut d = ShellDecoder::new();
        d.push(bytes);
        std::iter::from_fn(|| d.next_event()).collect()
    }

    fn locations(evs: &[ShellEvent]) -> Vec<&LocationFrame> {
        evs.iter()
            .filter_map(|e| match e {
                ShellEvent::Location(f) => Some(f),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn reference_line() {
        let f = parse_lec(LINE).unwrap();
        assert_eq!(f.ranges.len(), 4);
        assert_eq!(f.ranges[1].id, 0x0CA8);
        assert_eq!(f.ranges[0].anchor_pos, [5.0, 8.0, 2.25]);
        assert_eq!(f.ranges[3].dist_m, 3.19);
        assert_eq!(f.position, Some(([2.55, 2.01, 1.71], 98)));
        assert_eq!(encode_lec(&f), format!("{LINE}\r\n"));
    }

    #[test]
    fn without_position_and_with_fewer_anchors() {
        let f =
            parse_lec("DIST,2,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,-1.50,8.00,2.25,6.50").unwrap();
        assert_eq!(f.ranges.len(), 2);
        assert_eq!(f.ranges[1].anchor_pos[0], -1.5);
        assert!(f.position.is_none());
        assert_eq!(parse_lec("DIST,0").unwrap().ranges.len(), 0);
    }

    #[test]
    fn prompt_glued_to_the_first_line() {
        let evs = events(format!("dwm> lec\r\ndwm> {LINE}\r\n").as_bytes());
        assert_eq!(locations(&evs).len(), 1);
        assert!(evs.iter().any(|e| *e == ShellEvent::Text("lec".into())));
    }

    #[test]
    fn prompt_alone_is_reported() {
        let evs = events(b"\r\n\r\nDWM1001 TWR Real Time Location System\r\n\r\nCopyright :  2016-2019 LEAPS and Decawave\r\n\r\ndwm> ");
        assert_eq!(evs.last(), Some(&ShellEvent::Prompt));
        assert!(
            evs.iter()
                .any(|e| matches!(e, ShellEvent::Text(t) if t.starts_with("DWM1001")))
        );
    }

    #[test]
    fn log_lines_are_recognised() {
        let evs = events(
            b"[000044.950 INF] cfg: sync=0 fwup=0 ble=1 leds=1 le=1 lp=0 stat=0 mode=0 upd=1\r\n",
        );
        assert!(matches!(&evs[0], ShellEvent::Log(l) if l.contains("INF")));
    }

    #[test]
    fn merged_lines_keep_the_complete_one() {
        let merged = "DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,0.00,8.00,2.25,6.50,AN2,111C,5.00,0.00,2.25,3.24,AN3,15BA,0.00,0";
        let evs = events(format!("{merged}{LINE}\r\n").as_bytes());
        assert_eq!(locations(&evs).len(), 1);
        assert_eq!(locations(&evs)[0].ranges[3].id, 0x1150);
    }

    #[test]
    fn mangled_line_reports_its_offset() {
        let bad =
            "DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN3,15BA,0.00,0,AN3,15BA,0.00,8.00,2.25,1.00";
        let text = format!("{LINE}\r\n{bad}\r\n{LINE}\r\n");
        let evs = events(text.as_bytes());
        assert_eq!(locations(&evs).len(), 2, "the lines around it survive");
        let m = evs
            .iter()
            .find_map(|e| match e {
                ShellEvent::Malformed { offset, reason, .. } => Some((*offset, reason.clone())),
                _ => None,
            })
            .unwrap();
        assert_eq!(m.0, LINE.len() as u64 + 2);
        assert!(!m.1.is_empty());
    }

    #[test]
    fn line_noise_is_reported_with_its_offset_and_the_stream_survives() {
        // Binary noise with a newline in it between two good lines (the SITL garbage fault's
        // pattern), then a plain text line, which is not noise.
        let noise: Vec<u8> = (0..200u8)
            .map(|k| k.wrapping_mul(37).wrapping_add(11))
            .collect();
        let cut = noise.iter().position(|&b| b == b'\n').unwrap();
        let mut bytes = format!("{LINE}\r\n").into_bytes();
        bytes.extend_from_slice(&noise);
        bytes.extend_from_slice(b"\r\n");
        bytes.extend_from_slice(format!("{LINE}\r\nlec\r\n").as_bytes());
        let evs = events(&bytes);
        assert_eq!(locations(&evs).len(), 2, "{evs:?}");
        let garbled: Vec<(u64, usize)> = evs
            .iter()
            .filter_map(|e| match e {
                ShellEvent::Garbled { offset, bytes } => Some((*offset, *bytes)),
                _ => None,
            })
            .collect();
        let start = LINE.len() as u64 + 2;
        assert_eq!(
            garbled,
            vec![
                (start, cut + 1),
                (start + cut as u64 + 1, noise.len() - cut - 1 + 2)
            ]
        );
        assert!(evs.contains(&ShellEvent::Text("lec".into())));
    }

    #[test]
    fn partial_reads_keep_the_fragment() {
        let all = format!("{LINE}\r\n{LINE}\r\n");
        let mut d = ShellDecoder::new();
        let mut got = 0;
        for chunk in all.as_bytes().chunks(7) {
            d.push(chunk);
            while let Some(e) = d.next_event() {
                assert!(matches!(e, ShellEvent::Location(_)), "{e:?}");
                got += 1;
            }
        }
        assert_eq!(got, 2);
        assert_eq!(d.pending(), 0);
    }

    #[test]
    fn bare_newline_endings_work() {
        assert_eq!(locations(&events(format!("{LINE}\n").as_bytes())).len(), 1);
    }

    #[test]
    fn runaway_garbage_is_dropped_then_resynchronised() {
        let mut bytes = vec![b'x'; 2000];
        bytes.extend_from_slice(b"\r\n");
        bytes.extend_from_slice(format!("{LINE}\r\n").as_bytes());
        let evs = events(&bytes);
        assert!(
            evs.iter()
                .any(|e| matches!(e, ShellEvent::Overflow { offset: 0, .. }))
        );
        assert_eq!(locations(&evs).len(), 1);
    }

    #[test]
    fn binary_noise_does_not_hide_the_next_line() {
        let mut bytes = vec![0x40, 0x01, 0x01, 0xff, 0xfe, 0x00, 0x0d];
        bytes.extend_from_slice(format!("\r\n{LINE}\r\n").as_bytes());
        assert_eq!(locations(&events(&bytes)).len(), 1);
    }

    fn drain(s: &mut ShellSession) -> String {
        s.poll_transmit()
            .map(|b| String::from_utf8(b).unwrap())
            .unwrap_or_default()
    }

    #[test]
    fn session_starts_the_stream_once() {
        let mut s = ShellSession::new(SessionTiming::default());
        s.connected(0.0);
        assert_eq!(drain(&mut s), "\r\r");
        s.handle_event(0.1, &ShellEvent::Prompt);
        assert_eq!(s.state(), SessionState::WaitingForStream);
        s.handle_timeout(0.3);
        assert_eq!(drain(&mut s), "", "too early for lec");
        s.handle_timeout(0.7);
        assert_eq!(drain(&mut s), "lec\r");
        let f = parse_lec(LINE).unwrap();
        s.handle_event(0.8, &ShellEvent::Location(f));
        assert_eq!(s.state(), SessionState::Streaming);
        s.handle_timeout(1.5);
        assert_eq!(drain(&mut s), "", "a streaming session sends nothing");
    }

    #[test]
    fn a_stream_left_running_is_not_toggled_off() {
        let mut s = ShellSession::new(SessionTiming::default());
        s.connected(0.0);
        drain(&mut s);
        s.handle_event(0.05, &ShellEvent::Prompt);
        s.handle_event(0.15, &ShellEvent::Location(parse_lec(LINE).unwrap()));
        s.handle_timeout(1.0);
        assert_eq!(
            drain(&mut s),
            "",
            "no lec: it would stop the running stream"
        );
    }

    #[test]
    fn a_lost_stream_quits_and_reenters() {
        let mut s = ShellSession::new(SessionTiming::default());
        s.connected(0.0);
        drain(&mut s);
        s.handle_event(0.1, &ShellEvent::Location(parse_lec(LINE).unwrap()));
        s.handle_timeout(2.2);
        assert_eq!(drain(&mut s), "quit\r");
        s.handle_timeout(2.5);
        assert_eq!(drain(&mut s), "\r\r");
        assert_eq!(s.state(), SessionState::Entering);
        // No prompt within a second: try again.
        s.handle_timeout(3.6);
        assert_eq!(drain(&mut s), "\r\r");
    }
}
