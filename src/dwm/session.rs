//! The serial session with the onboard DWM1001, either interface, without I/O.
//!
//! [`TlvSession`] runs generic (TLV) mode. It polls `dwm_status_get` `ready_poll_hz` times a
//! second, one request on the line at a time, and asks `dwm_loc_get` as soon as the status flags
//! a new location: the location is then at most one status period old when it arrives, where
//! polling `dwm_loc_get` at the module's own rate hands on answers up to a whole update period
//! old (at 10 Hz and 1 m/s, 5 cm of lag on average, and as much scatter). A module that refuses
//! or does not answer the status 3 times running, or never flags a location, is polled
//! `dwm_loc_get` once per update period instead (the only mode with `ready_poll_hz = 0`); a
//! flagging module that flags nothing for 3 update periods still gets one `dwm_loc_get`
//! (its answer's staleness decides). A lone status reply is taken as complete when 20 ms pass
//! without a byte; queued requests (the become-an-anchor sequence) go one per answer; the
//! module's repeated answer (it repeats its last ranges when nothing new was measured) is
//! dropped once older than `stale_after_s`.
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
/// A request unanswered this long is given up (the module answers within 1 s), seconds.
const TLV_ANSWER_TIMEOUT_S: f64 = 1.0;
/// Status requests refused or unanswered this many times running: poll the location instead.
const STATUS_FAILURES: u32 = 3;
/// A flagging module that flags nothing for this many update periods still gets a
/// `dwm_loc_get`; one that never flagged a location by then is polled instead.
const UNFLAGGED_PERIODS: f64 = 3.0;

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
    /// TLV: the module's location updates per second (the `dwm_loc_get` rate without the
    /// status).
    pub update_rate_hz: f64,
    /// TLV: `dwm_status_get` polls per second; 0: poll `dwm_loc_get` at the update rate.
    pub ready_poll_hz: f64,
    /// TLV: an unchanged answer older than this is stale, seconds.
    pub stale_after_s: f64,
    /// Shell: the session's timers.
    pub shell_timing: SessionTiming,
}

/// How the TLV session learns of a new location.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Readiness {
    /// `dwm_status_get` asked, not yet answered with flags.
    Probing,
    /// The module answers its status: `dwm_loc_get` when it flags a location.
    Flagged,
    /// `dwm_loc_get` once per update period.
    Polled,
}

/// A request on the line, waiting for its answer.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pending {
    Status,
    Location,
}

/// The TLV polling session.
#[derive(Debug, Clone)]
pub struct TlvSession {
    dec: TlvDecoder,
    period_s: f64,
    /// Seconds between status polls (`None`: the status is not polled).
    ready_period_s: Option<f64>,
    readiness: Readiness,
    /// The request waiting for its answer, and when it was sent.
    pending: Option<(Pending, f64)>,
    /// Status requests refused or unanswered in a row.
    status_failures: u32,
    /// A location was ever flagged since the port opened.
    flagged_once: bool,
    /// When `dwm_loc_get` was last sent (or the status polling began).
    last_location_request: f64,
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
    /// A session for a module measuring `update_rate_hz` times a second, polling its status
    /// `ready_poll_hz` times a second (0: polling `dwm_loc_get` at `update_rate_hz`); call
    /// [`TlvSession::connected`] when the port opens.
    pub fn new(update_rate_hz: f64, ready_poll_hz: f64, stale_after_s: f64) -> Self {
        let ready_period_s = (ready_poll_hz > 0.0).then(|| 1.0 / ready_poll_hz);
        Self {
            dec: TlvDecoder::new(),
            period_s: 1.0 / update_rate_hz,
            ready_period_s,
            readiness: Readiness::Polled,
            pending: None,
            status_failures: 0,
            flagged_once: false,
            last_location_request: 0.0,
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
        self.readiness = if self.ready_period_s.is_some() {
            Readiness::Probing
        } else {
            Readiness::Polled
        };
        self.pending = None;
        self.status_failures = 0;
        self.flagged_once = false;
        self.last_location_request = self.next_poll;
    }

    /// The port closed: no polling until it opens again.
    pub fn disconnected(&mut self) {
        self.next_poll = f64::INFINITY;
        self.pending = None;
    }

    /// Whether the status is polled now (the session learns of locations from its flags).
    pub fn polls_status(&self) -> bool {
        self.readiness != Readiness::Polled
    }

    /// Give up the status: poll `dwm_loc_get` once per update period from `now`, and say why.
    fn poll_locations(&mut self, now: f64, why: String) {
        self.readiness = Readiness::Polled;
        self.pending = None;
        if self.next_poll.is_finite() {
            self.next_poll = now;
        }
        self.events.push_back(SessionEvent::Unusable(format!(
            "{why}: polling dwm_loc_get at {:.1} Hz",
            1.0 / self.period_s
        )));
    }

    /// A status request was refused or went unanswered at `now`.
    fn status_failed(&mut self, now: f64, why: &str) {
        self.status_failures += 1;
        if self.status_failures >= STATUS_FAILURES {
            let n = self.status_failures;
            self.poll_locations(now, format!("dwm_status_get {why} {n} times running"));
        }
    }

    /// Ask for the location now.
    fn request_location(&mut self, now: f64) {
        self.out.push_back(tlv::LOC_GET.to_vec());
        self.pending = Some((Pending::Location, now));
        self.last_location_request = now;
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
                    if matches!(self.pending, Some((Pending::Location, _))) {
                        self.pending = None;
                    }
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
                    match self.pending.take() {
                        Some((Pending::Status, _)) if self.polls_status() => {
                            self.status_failed(now, "refused");
                        }
                        // A refused location request: the next poll asks again.
                        _ => {}
                    }
                }
                TlvEvent::Flags { flags, .. } => {
                    if !matches!(self.pending, Some((Pending::Status, _))) {
                        continue;
                    }
                    self.pending = None;
                    self.status_failures = 0;
                    if self.readiness == Readiness::Probing {
                        self.readiness = Readiness::Flagged;
                        self.last_location_request = now;
                    }
                    // Asked only while polling (not in the become-an-anchor sequence).
                    if flags & tlv::STATUS_LOC_READY != 0 && self.next_poll.is_finite() {
                        self.flagged_once = true;
                        self.request_location(now);
                    }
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

    /// Advance the timers to `now`: end a reply gone quiet, give up an unanswered request,
    /// send the next poll.
    pub fn handle_timeout(&mut self, now: f64) {
        if self.last_byte.is_some_and(|b| now >= b + TLV_QUIET_S) {
            self.last_byte = None;
            self.drain(now, true);
        }
        if let Some((what, at)) = self.pending {
            if now - at >= TLV_ANSWER_TIMEOUT_S {
                self.pending = None;
                if what == Pending::Status && self.polls_status() {
                    self.status_failed(now, "unanswered");
                }
            }
        }
        if now < self.next_poll {
            return;
        }
        match (self.readiness, self.ready_period_s) {
            (Readiness::Polled, _) | (_, None) => {
                self.out.push_back(tlv::LOC_GET.to_vec());
                self.last_location_request = now;
                self.next_poll = now + self.period_s;
            }
            (_, Some(ready_period)) => {
                self.next_poll = now + ready_period;
                if self.pending.is_some() {
                    return;
                }
                let quiet = now - self.last_location_request >= UNFLAGGED_PERIODS * self.period_s;
                if quiet && self.readiness == Readiness::Flagged && !self.flagged_once {
                    self.poll_locations(now, "dwm_status_get never flagged a location".into());
                    self.handle_timeout(now);
                } else if quiet && self.readiness == Readiness::Flagged {
                    self.request_location(now);
                } else {
                    self.out.push_back(tlv::STATUS_GET.to_vec());
                    self.pending = Some((Pending::Status, now));
                }
            }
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
            Interface::Tlv => Session::Tlv(TlvSession::new(
                s.update_rate_hz,
                s.ready_poll_hz,
                s.stale_after_s,
            )),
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
        let mut s = TlvSession::new(10.0, 0.0, 0.5);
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

    /// Bytes of a status answer with the location flagged or not.
    fn status(ready: bool) -> Vec<u8> {
        let ready = if ready { tlv::STATUS_LOC_READY } else { 0 };
        tlv::encode_status_response(ready | tlv::STATUS_UWBMAC_JOINED)
    }

    fn notes(s: &mut TlvSession) -> Vec<String> {
        std::iter::from_fn(|| s.poll_event())
            .filter_map(|e| match e {
                SessionEvent::Unusable(w) => Some(w),
                SessionEvent::Location(_) => None,
            })
            .collect()
    }

    #[test]
    fn tlv_asks_the_location_as_soon_as_the_status_flags_it() {
        let mut s = TlvSession::new(10.0, 50.0, 0.5);
        s.connected(0.0);
        transmit(&mut s);
        s.handle_timeout(0.3);
        assert_eq!(transmit(&mut s), vec![tlv::STATUS_GET.to_vec()]);
        // One request on the line: nothing more while it is unanswered.
        s.handle_timeout(0.32);
        assert!(transmit(&mut s).is_empty());
        s.handle_bytes(0.325, &status(false));
        assert!(transmit(&mut s).is_empty(), "no location flagged");
        assert!(s.polls_status());
        s.handle_timeout(0.34);
        assert_eq!(transmit(&mut s), vec![tlv::STATUS_GET.to_vec()]);
        // Flagged: dwm_loc_get at once, on the answer's arrival, not at the next poll.
        s.handle_bytes(0.345, &status(true));
        assert_eq!(transmit(&mut s), vec![tlv::LOC_GET.to_vec()]);
        s.handle_timeout(0.36);
        assert!(transmit(&mut s).is_empty(), "the location is on the line");
        s.handle_bytes(0.352, &tlv::encode_loc_get_response(&frame(3.0)));
        assert!(matches!(s.poll_event(), Some(SessionEvent::Location(_))));
        s.handle_timeout(0.38);
        assert_eq!(transmit(&mut s), vec![tlv::STATUS_GET.to_vec()]);
        // A status answer nobody asked for (a late one) asks for nothing.
        s.handle_bytes(0.385, &status(false));
        s.handle_bytes(0.386, &status(true));
        assert!(transmit(&mut s).is_empty());
    }

    #[test]
    fn tlv_polls_the_location_when_the_status_is_refused_unanswered_or_never_flags() {
        // Refused three times running (early firmware without dwm_status_get).
        let mut s = TlvSession::new(10.0, 50.0, 0.5);
        s.connected(0.0);
        transmit(&mut s);
        let mut t = 0.3;
        for _ in 0..STATUS_FAILURES {
            s.handle_timeout(t);
            assert_eq!(transmit(&mut s), vec![tlv::STATUS_GET.to_vec()]);
            s.handle_bytes(t + 0.005, &[0x40, 0x01, 0x01]);
            s.handle_timeout(t + 0.005 + TLV_QUIET_S);
            t += 0.04;
        }
        assert!(!s.polls_status());
        let n = notes(&mut s);
        assert!(
            n.last().unwrap()
                == "dwm_status_get refused 3 times running: polling dwm_loc_get at 10.0 Hz",
            "{n:?}"
        );
        s.handle_timeout(t);
        assert_eq!(transmit(&mut s), vec![tlv::LOC_GET.to_vec()]);
        s.handle_timeout(t + 0.05);
        assert!(transmit(&mut s).is_empty(), "one poll per update period");
        s.handle_timeout(t + 0.1);
        assert_eq!(transmit(&mut s), vec![tlv::LOC_GET.to_vec()]);

        // Never answered: each request is given up after a second.
        let mut s = TlvSession::new(10.0, 50.0, 0.5);
        s.connected(0.0);
        transmit(&mut s);
        let mut t = 0.3;
        let mut sent = 0;
        while s.polls_status() && t < 10.0 {
            s.handle_timeout(t);
            sent += transmit(&mut s)
                .iter()
                .filter(|b| **b == tlv::STATUS_GET)
                .count();
            t += 0.01;
        }
        assert_eq!(sent, 3, "one request a second");
        assert!((3.2..3.4).contains(&t), "{t}");
        assert!(notes(&mut s)[0].starts_with("dwm_status_get unanswered 3 times running"));

        // Answered, but no location flagged in 3 update periods.
        let mut s = TlvSession::new(10.0, 50.0, 0.5);
        s.connected(0.0);
        transmit(&mut s);
        let (mut t, mut last) = (0.3, Vec::new());
        while s.polls_status() && t < 2.0 {
            s.handle_timeout(t);
            last = transmit(&mut s);
            if last.contains(&tlv::STATUS_GET.to_vec()) {
                s.handle_bytes(t + 0.002, &status(false));
            }
            t += 0.005;
        }
        assert!((0.6..0.65).contains(&t), "{t}");
        assert_eq!(last, vec![tlv::LOC_GET.to_vec()]);
        assert!(notes(&mut s)[0].starts_with("dwm_status_get never flagged a location"));
    }

    #[test]
    fn a_flagging_module_gone_quiet_still_gets_a_location_request() {
        let mut s = TlvSession::new(10.0, 50.0, 0.5);
        s.connected(0.0);
        transmit(&mut s);
        s.handle_timeout(0.3);
        transmit(&mut s);
        s.handle_bytes(0.302, &status(true));
        assert_eq!(transmit(&mut s), vec![tlv::LOC_GET.to_vec()]);
        s.handle_bytes(0.304, &tlv::encode_loc_get_response(&frame(3.0)));
        // Then nothing flagged (a UWB dropout): a location request every 3 update periods,
        // status polls between them, and the status is still polled.
        let (mut t, mut locs, mut stats) = (0.32, Vec::new(), 0);
        while t < 1.3 {
            s.handle_timeout(t);
            for b in transmit(&mut s) {
                if b == tlv::LOC_GET {
                    locs.push(t);
                    s.handle_bytes(t + 0.002, &tlv::encode_loc_get_response(&frame(3.0)));
                } else {
                    stats += 1;
                    s.handle_bytes(t + 0.002, &status(false));
                }
            }
            t += 0.005;
        }
        assert!(s.polls_status());
        assert_eq!(locs.len(), 3, "{locs:?}");
        // 3 update periods after the last request (0.302), at the next status poll.
        assert!((0.6..0.63).contains(&locs[0]), "{locs:?}");
        assert!((locs[2] - locs[0] - 0.6).abs() < 0.03, "{locs:?}");
        assert!(stats > 30, "{stats}");
    }

    #[test]
    fn tlv_sends_queued_requests_one_per_answer_and_names_bad_bytes() {
        let mut s = TlvSession::new(10.0, 0.0, 0.5);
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
            ready_poll_hz: 50.0,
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
