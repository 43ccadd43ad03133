//! The serial session with the onboard DWM1001, either interface, without I/O.
//!
//! [`TlvSession`] polls `dwm_loc_get` in generic (TLV) mode: one request per update period,
//! the reply taken as complete when 20 ms pass without a byte, queued requests (the
//! become-an-anchor sequence) sent one per answer, and the module's repeated answer (it repeats
//! its last ranges when nothing new was measured) dropped once older than `stale_after_s`.
//! [`Session`] is that or the shell session ([`ShellSession`] with its `lec` decoder) behind one
//! interface: bytes and times in; bytes for the port, locations and notes out.

use super::shell::{SessionTiming, ShellDecoder, ShellEvent, ShellSession, encode_become_anchor};
use super::tlv::{self, TlvDecoder, TlvEvent};
use super::{Interface, LocationFrame};
use std::collections::VecDeque;

/// A TLV reply is complete when no byte arrived for this long, seconds.
const TLV_QUIET_S: f64 = 0.02;
/// After the port opens, wait this long for the `quit` to take effect before polling, seconds.
const TLV_FIRST_POLL_S: f64 = 0.3;

/// What the session has for the daemon.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionEvent {
    /// A fresh location update.
    Location(LocationFrame),
    /// Input that could not be used, with its stream offset (for the record).
    Unusable(String),
}

/// Settings of a session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionSettings {
    /// Which interface.
    pub interface: Interface,
    /// TLV: polls per second.
    pub update_rate_hz: f64,
    /// TLV: an unchanged answer older than this is stale, seconds.
    pub stale_after_s: f64,
    /// Shell: the session's timers.
    pub shell_timing: SessionTiming,
}

/// The TLV polling session.
#[derive(Debug, Clone)]
pub struct TlvSession {
    dec: TlvDecoder,
    period_s: f64,
    stale_after_s: f64,
    next_poll: f64,
    last_byte: Option<f64>,
    last_ranges: Vec<(u16, u32)>,
    last_change: f64,
    /// Requests waiting for the answer to the previous one.
    queue: VecDeque<Vec<u8>>,
    out: VecDeque<Vec<u8>>,
    events: VecDeque<SessionEvent>,
}

/// A location's ranges as the module reports them (millimetres), for the staleness test.
fn tlv_ranges(f: &LocationFrame) -> Vec<(u16, u32)> {
    f.ranges
        .iter()
        .map(|r| (r.id, (r.dist_m * 1000.0).round() as u32))
        .collect()
}

impl TlvSession {
    /// A session polling `update_rate_hz` times a second; call [`TlvSession::connected`] when
    /// the port opens.
    pub fn new(update_rate_hz: f64, stale_after_s: f64) -> Self {
        Self {
            dec: TlvDecoder::new(),
            period_s: 1.0 / update_rate_hz,
            stale_after_s,
            next_poll: f64::INFINITY,
            last_byte: None,
            last_ranges: Vec::new(),
            last_change: 0.0,
            queue: VecDeque::new(),
            out: VecDeque::new(),
            events: VecDeque::new(),
        }
    }

    /// The port (re)opened at `now`.
    pub fn connected(&mut self, now: f64) {
        self.dec = TlvDecoder::new();
        self.last_byte = None;
        // A module left in shell mode leaves it on `quit`; in TLV mode the bytes are a broken
        // frame, answered with an error and otherwise harmless.
        self.out.push_back(b"quit\r".to_vec());
        self.next_poll = now + TLV_FIRST_POLL_S;
    }

    /// The port closed: no polling until it opens again.
    pub fn disconnected(&mut self) {
        self.next_poll = f64::INFINITY;
    }

    /// Bytes read at `now`.
    pub fn handle_bytes(&mut self, now: f64, data: &[u8]) {
        self.dec.push(data);
        self.last_byte = Some(now);
        self.drain(now, false);
    }

    /// Decode what is buffered. A status answer (ok or error) releases the next queued
    /// request. A lone `40 01 00` is only known complete at the end of its burst (an item
    /// could follow it), so answers found at the quiet timeout count too: the daemon before
    /// this session only counted those found on arrival, and a become-anchor sequence in TLV
    /// mode stopped after its first request.
    fn drain(&mut self, now: f64, end_of_burst: bool) {
        let mut answered = false;
        while let Some(ev) = self.dec.next_event(end_of_burst) {
            match ev {
                TlvEvent::Location(f) => {
                    let r = tlv_ranges(&f);
                    if r == self.last_ranges {
                        if now - self.last_change > self.stale_after_s {
                            continue;
                        }
                    } else {
                        self.last_ranges = r;
                        self.last_change = now;
                    }
                    self.events.push_back(SessionEvent::Location(f));
                }
                TlvEvent::Error { code, offset } => {
                    answered = true;
                    self.events.push_back(SessionEvent::Unusable(format!(
                        "TLV error {code} ({}) at byte {offset}",
                        tlv::status_text(code)
                    )));
                }
                TlvEvent::Skipped { offset, count } => self.events.push_back(
                    SessionEvent::Unusable(format!("{count} TLV bytes skipped at byte {offset}")),
                ),
                TlvEvent::Ok { .. } => answered = true,
            }
        }
        if answered {
            if let Some(next) = self.queue.pop_front() {
                self.out.push_back(next);
            }
        }
    }

    /// When [`TlvSession::handle_timeout`] is next due.
    pub fn poll_timeout(&self) -> f64 {
        let quiet = self.last_byte.map_or(f64::INFINITY, |b| b + TLV_QUIET_S);
        self.next_poll.min(quiet)
    }

    /// Advance the timers to `now`: end a reply gone quiet, send the next poll.
    pub fn handle_timeout(&mut self, now: f64) {
        if self.last_byte.is_some_and(|b| now >= b + TLV_QUIET_S) {
            self.last_byte = None;
            self.drain(now, true);
        }
        if now >= self.next_poll {
            self.out.push_back(tlv::LOC_GET.to_vec());
            self.next_poll = now + self.period_s;
        }
    }

    /// Stop polling and send the become-an-anchor requests at `pos_mm`, one per answer.
    pub fn become_anchor(&mut self, pos_mm: [i32; 3]) {
        self.next_poll = f64::INFINITY;
        self.queue = tlv::encode_become_anchor(pos_mm).into();
        if let Some(first) = self.queue.pop_front() {
            self.out.push_back(first);
        }
    }

    /// Bytes to write to the port, if any.
    pub fn poll_transmit(&mut self) -> Option<Vec<u8>> {
        self.out.pop_front()
    }

    /// The next event, if any.
    pub fn poll_event(&mut self) -> Option<SessionEvent> {
        self.events.pop_front()
    }
}

/// The session of either interface.
#[derive(Debug, Clone)]
pub enum Session {
    /// Shell mode: the `lec` decoder and the toggle-safe session.
    Shell {
        dec: ShellDecoder,
        session: ShellSession,
        /// The port is open (the session's timers run only then).
        up: bool,
        out: VecDeque<Vec<u8>>,
        events: VecDeque<SessionEvent>,
    },
    /// Generic mode: `dwm_loc_get` polling.
    Tlv(TlvSession),
}

impl Session {
    /// A session for `s`; call [`Session::connected`] when the port opens.
    pub fn new(s: &SessionSettings) -> Self {
        match s.interface {
            Interface::Shell => Session::Shell {
                dec: ShellDecoder::new(),
                session: ShellSession::new(s.shell_timing),
                up: false,
                out: VecDeque::new(),
                events: VecDeque::new(),
            },
            Interface::Tlv => Session::Tlv(TlvSession::new(s.update_rate_hz, s.stale_after_s)),
        }
    }

    /// The port (re)opened at `now`.
    pub fn connected(&mut self, now: f64) {
        match self {
            Session::Shell {
                dec, session, up, ..
            } => {
                *dec = ShellDecoder::new();
                *up = true;
                session.connected(now);
            }
            Session::Tlv(t) => t.connected(now),
        }
    }

    /// The port closed.
    pub fn disconnected(&mut self) {
        match self {
            Session::Shell { up, .. } => *up = false,
            Session::Tlv(t) => t.disconnected(),
        }
    }

    /// Bytes read at `now`.
    pub fn handle_bytes(&mut self, now: f64, data: &[u8]) {
        match self {
            Session::Shell {
                dec,
                session,
                events,
                ..
            } => {
                dec.push(data);
                while let Some(ev) = dec.next_event() {
                    session.handle_event(now, &ev);
                    match ev {
                        ShellEvent::Location(f) => events.push_back(SessionEvent::Location(f)),
                        ShellEvent::Malformed {
                            offset,
                            line,
                            reason,
                        } => events.push_back(SessionEvent::Unusable(format!(
                            "malformed lec line at byte {offset}: {reason}: {line:?}"
                        ))),
                        ShellEvent::Overflow { offset, dropped } => {
                            events.push_back(SessionEvent::Unusable(format!(
                                "{dropped} bytes without a newline dropped at byte {offset}"
                            )))
                        }
                        ShellEvent::Garbled { offset, bytes } => {
                            events.push_back(SessionEvent::Unusable(format!(
                                "{bytes} bytes of line noise (no location) at byte {offset}"
                            )))
                        }
                        _ => {}
                    }
                }
            }
            Session::Tlv(t) => t.handle_bytes(now, data),
        }
    }

    /// When [`Session::handle_timeout`] is next due (+inf: never).
    pub fn poll_timeout(&self) -> f64 {
        match self {
            Session::Shell { session, up, .. } if *up => session.poll_timeout(),
            Session::Shell { .. } => f64::INFINITY,
            Session::Tlv(t) => t.poll_timeout(),
        }
    }

    /// Advance the timers to `now`.
    pub fn handle_timeout(&mut self, now: f64) {
        match self {
            Session::Shell { session, up, .. } => {
                if *up {
                    session.handle_timeout(now);
                }
            }
            Session::Tlv(t) => t.handle_timeout(now),
        }
    }

    /// Switch the module to anchor mode at `pos_mm` (after landing).
    pub fn become_anchor(&mut self, pos_mm: [i32; 3]) {
        match self {
            Session::Shell { out, .. } => out.push_back(encode_become_anchor(pos_mm)),
            Session::Tlv(t) => t.become_anchor(pos_mm),
        }
    }

    /// Bytes to write to the port, if any.
    pub fn poll_transmit(&mut self) -> Option<Vec<u8>> {
        match self {
            Session::Shell { session, out, .. } => {
                out.pop_front().or_else(|| session.poll_transmit())
            }
            Session::Tlv(t) => t.poll_transmit(),
        }
    }

    /// The next event, if any.
    pub fn poll_event(&mut self) -> Option<SessionEvent> {
        match self {
            Session::Shell { events, .. } => events.pop_front(),
            Session::Tlv(t) => t.poll_event(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dwm::AnchorRange;

    fn frame(d: f64) -> LocationFrame {
        LocationFrame {
            ranges: (0..4)
                .map(|k| AnchorRange {
                    id: 0x1000 + k,
                    anchor_pos: [0.0; 3],
                    dist_m: d + f64::from(k),
                    quality: 100,
                })
                .collect(),
            position: None,
        }
    }

    fn transmit(s: &mut TlvSession) -> Vec<Vec<u8>> {
        std::iter::from_fn(|| s.poll_transmit()).collect()
    }

    #[test]
    fn tlv_polls_at_the_rate_and_drops_a_repeated_answer_once_stale() {
        let mut s = TlvSession::new(10.0, 0.5);
        s.connected(0.0);
        assert_eq!(transmit(&mut s), vec![b"quit\r".to_vec()]);
        assert!((s.poll_timeout() - 0.3).abs() < 1e-12);
        s.handle_timeout(0.3);
        assert_eq!(transmit(&mut s), vec![tlv::LOC_GET.to_vec()]);
        assert!((s.poll_timeout() - 0.4).abs() < 1e-12);
        // The same answer at 0.35, 0.6 and 0.9: fresh, fresh (0.25 s old), stale (0.55 s).
        let reply = tlv::encode_loc_get_response(&frame(3.0));
        let mut fresh = 0;
        for t in [0.35, 0.6, 0.9] {
            s.handle_bytes(t, &reply);
            s.handle_timeout(t + TLV_QUIET_S);
            while let Some(e) = s.poll_event() {
                assert!(matches!(e, SessionEvent::Location(_)), "{e:?}");
                fresh += 1;
            }
        }
        assert_eq!(fresh, 2);
        // A changed answer is fresh again.
        s.handle_bytes(1.0, &tlv::encode_loc_get_response(&frame(3.1)));
        s.handle_timeout(1.0 + TLV_QUIET_S);
        assert!(matches!(s.poll_event(), Some(SessionEvent::Location(_))));
        s.disconnected();
        assert_eq!(s.poll_timeout(), f64::INFINITY);
    }

    #[test]
    fn tlv_sends_queued_requests_one_per_answer_and_names_bad_bytes() {
        let mut s = TlvSession::new(10.0, 0.5);
        s.connected(0.0);
        transmit(&mut s);
        s.become_anchor([1000, 2000, 0]);
        let first = transmit(&mut s);
        assert_eq!(first.len(), 1);
        let all = tlv::encode_become_anchor([1000, 2000, 0]);
        assert_eq!(first[0], all[0]);
        // No polling any more; each answer releases the next request.
        s.handle_timeout(5.0);
        assert!(transmit(&mut s).is_empty());
        for (k, next) in all[1..].iter().enumerate() {
            let t = 5.1 + k as f64;
            s.handle_bytes(t, &[0x40, 0x01, 0x00]);
            // A lone status is complete only when the line goes quiet.
            assert!(transmit(&mut s).is_empty());
            s.handle_timeout(t + TLV_QUIET_S);
            assert_eq!(transmit(&mut s), vec![next.clone()]);
        }
        s.handle_bytes(6.0, &[0x40, 0x01, 0x03, 0x99]);
        s.handle_timeout(6.0 + TLV_QUIET_S);
        let notes: Vec<String> = std::iter::from_fn(|| s.poll_event())
            .map(|e| match e {
                SessionEvent::Unusable(w) => w,
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(notes.len(), 2, "{notes:?}");
        assert!(
            notes[0].starts_with("TLV error 3 (invalid parameter) at byte"),
            "{notes:?}"
        );
        assert!(notes[1].contains("TLV bytes skipped at byte"), "{notes:?}");
    }

    #[test]
    fn the_shell_session_runs_its_timers_only_while_the_port_is_open() {
        let settings = SessionSettings {
            interface: Interface::Shell,
            update_rate_hz: 10.0,
            stale_after_s: 0.5,
            shell_timing: SessionTiming::default(),
        };
        let mut s = Session::new(&settings);
        assert_eq!(s.poll_timeout(), f64::INFINITY);
        s.connected(0.0);
        assert_eq!(s.poll_transmit(), Some(b"\r\r".to_vec()));
        assert!(s.poll_timeout().is_finite());
        s.disconnected();
        assert_eq!(s.poll_timeout(), f64::INFINITY);
        s.become_anchor([1, 2, 3]);
        assert_eq!(s.poll_transmit(), Some(b"aps 1 2 3\rnma\r".to_vec()));
    }
}
