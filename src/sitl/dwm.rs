//! A DWM1001 tag running PANS, without I/O: it answers the bytes the daemon writes and, at the
//! module's 10 Hz, measures slant ranges from the vehicle's true 3-D position to the true
//! anchors, writing the real byte formats through the encoders of [`crate::dwm`].
//!
//! - Boots in generic (TLV) mode. `\r\r` within a second enters the shell (banner, `dwm> `); a
//!   lone `\r` or any unknown request in TLV mode is a broken frame, answered `40 01 01`. One
//!   write is one TLV frame (the firmware ends a frame on line silence).
//! - Shell: commands end in `\r` and are echoed; an empty line repeats the last command; `lec` is
//!   a toggle; `quit` returns to TLV mode, and a stream left running resumes on the next entry;
//!   the first line of a new stream sometimes carries the prompt (`dwm> DIST,...`).
//! - TLV: `dwm_loc_get` (0C 00) answers with the latest measurement (the same one again if
//!   polled faster than the module measures); `dwm_status_get` (32 00) answers the flags, bit 0
//!   set from a measurement until the next status read or `dwm_loc_get`, bit 1 (joined) always;
//!   `dwm_pos_set`, `dwm_cfg_anchor_set` and `dwm_reset` switch the node to an anchor.
//! - Ranges: at most 4 per update, the 4 nearest (the firmware's choice, not the best PDoP),
//!   within rho^m, with the linear bias and Gaussian noise of the calibration, dropouts, and
//!   long non-line-of-sight errors on an anchor during a burst.

use crate::dwm::shell::encode_lec;
use crate::dwm::tlv::{
    STATUS_LOC_READY, STATUS_UWBMAC_JOINED, encode_loc_get_response, encode_status_response,
};
use crate::dwm::{AnchorRange, LocationFrame};
use crate::math::ranging::RangeCalibration;
use crate::nav::bound::RangedEpoch;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// Emulator settings.
#[derive(Debug, Clone)]
pub struct DwmConfig {
    /// Ranging model.
    pub calibration: RangeCalibration,
    /// Range limit rho^m, metres.
    pub range_max_m: f64,
    /// Probability that one anchor's range is missing from an update.
    pub dropout: f64,
    /// Update rate, Hz (aurs 1 1: 10 Hz).
    pub update_hz: f64,
    /// Seed of every draw.
    pub seed: u64,
}

#[derive(Debug, Clone, PartialEq)]
enum Mode {
    Tlv,
    Shell,
}

/// The emulated module.
#[derive(Debug)]
pub struct DwmEmulator {
    c: DwmConfig,
    rng: ChaCha8Rng,
    mode: Mode,
    streaming: bool,
    last_cmd: String,
    line: Vec<u8>,
    lone_cr_at: Option<f64>,
    out: Vec<u8>,
    next_update: f64,
    latest: LocationFrame,
    /// A measurement was made since the status or the location was last read.
    loc_ready: bool,
    prompt_quirk_pending: bool,
    anchor_cfg: bool,
    nlos_until: HashMap<u16, f64>,
    /// No measurement at all until this time (fault: UWB dropout).
    pub silent_until: f64,
    /// Measurement epochs the UWB dropout silenced.
    pub epochs_silenced: u64,
    /// Ranges an NLOS burst lengthened.
    pub nlos_ranges: u64,
    /// Every measurement epoch: the true tag position and the anchors ranged in line of
    /// sight (the Cramer-Rao bound of the map, [`crate::nav::bound`]).
    pub epochs: Vec<RangedEpoch>,
    /// Injected garbage bytes in the output not yet polled.
    garbage_queued: u64,
    /// Injected garbage bytes handed to the port by [`DwmEmulator::poll_output`].
    pub garbage_polled: u64,
    /// The anchor position configured (millimetres).
    pub anchor_at: Option<[i32; 3]>,
    /// The node was reset into anchor mode: it no longer ranges as a tag.
    pub is_anchor: bool,
}

impl DwmEmulator {
    /// A module just booted (TLV mode).
    pub fn new(c: DwmConfig) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(c.seed),
            mode: Mode::Tlv,
            streaming: false,
            last_cmd: String::new(),
            line: Vec::new(),
            lone_cr_at: None,
            out: Vec::new(),
            next_update: 0.0,
            latest: LocationFrame {
                ranges: Vec::new(),
                position: None,
            },
            loc_ready: false,
            prompt_quirk_pending: false,
            anchor_cfg: false,
            nlos_until: HashMap::new(),
            silent_until: f64::NEG_INFINITY,
            epochs_silenced: 0,
            nlos_ranges: 0,
            epochs: Vec::new(),
            garbage_queued: 0,
            garbage_polled: 0,
            anchor_at: None,
            is_anchor: false,
            c,
        }
    }

    /// Bytes for the port, if any.
    pub fn poll_output(&mut self) -> Option<Vec<u8>> {
        self.garbage_polled += std::mem::take(&mut self.garbage_queued);
        (!self.out.is_empty()).then(|| std::mem::take(&mut self.out))
    }

    /// Inject bytes into the output (fault: serial garbage).
    pub fn inject(&mut self, bytes: &[u8]) {
        self.out.extend_from_slice(bytes);
        self.garbage_queued += bytes.len() as u64;
    }

    /// The sigma of a range after the calibration's bias correction, metres.
    pub fn range_sigma(&self) -> f64 {
        self.c.calibration.corrected_sigma()
    }

    /// Long non-line-of-sight errors on anchor `id` until `until`.
    pub fn nlos_burst(&mut self, id: u16, until: f64) {
        self.nlos_until.insert(id, until);
    }

    /// The port was closed and opened again: the module itself keeps its mode.
    pub fn reconnected(&mut self) {
        self.line.clear();
        self.lone_cr_at = None;
    }

    /// One write from the host at `now`.
    pub fn handle_input(&mut self, now: f64, data: &[u8]) {
        match self.mode {
            Mode::Tlv => self.tlv_input(now, data),
            Mode::Shell => {
                for &b in data {
                    self.shell_byte(now, b);
                }
            }
        }
    }

    fn tlv_input(&mut self, now: f64, data: &[u8]) {
        // `\r\r` (in one write or two within a second) enters the shell.
        let crs = data.iter().take_while(|&&b| b == b'\r').count();
        if crs == data.len() && crs > 0 {
            let pairs = crs + usize::from(self.lone_cr_at.is_some_and(|t| now - t <= 1.0));
            if pairs >= 2 {
                self.lone_cr_at = None;
                self.enter_shell();
            } else {
                self.lone_cr_at = Some(now);
                self.out.extend_from_slice(&[0x40, 0x01, 0x01]);
            }
            return;
        }
        self.lone_cr_at = None;
        match data {
            [0x0C, 0x00] => {
                self.loc_ready = false;
                let f = self.latest.clone();
                self.out.extend(encode_loc_get_response(&f));
            }
            [0x32, 0x00] => {
                let ready = if std::mem::take(&mut self.loc_ready) {
                    STATUS_LOC_READY
                } else {
                    0
                };
                self.out
                    .extend(encode_status_response(ready | STATUS_UWBMAC_JOINED));
            }
            [0x01, 13, rest @ ..] if rest.len() == 13 => {
                let v =
                    |k: usize| i32::from_le_bytes([rest[k], rest[k + 1], rest[k + 2], rest[k + 3]]);
                self.anchor_at = Some([v(0), v(4), v(8)]);
                self.out.extend_from_slice(&[0x40, 0x01, 0x00]);
            }
            [0x07, 0x02, _, _] => {
                self.anchor_cfg = true;
                self.out.extend_from_slice(&[0x40, 0x01, 0x00]);
            }
            [0x14, 0x00] => {
                self.is_anchor = self.anchor_cfg;
                self.out.extend_from_slice(&[0x40, 0x01, 0x00]);
            }
            _ => self.out.extend_from_slice(&[0x40, 0x01, 0x01]),
        }
    }

    fn enter_shell(&mut self) {
        self.mode = Mode::Shell;
        self.out.extend_from_slice(
            b"\r\n\r\nDWM1001 TWR Real Time Location System\r\n\r\nCopyright :  2016-2019 LEAPS and Decawave\r\nLicense   :  Please visit https://decawave.com/dwm1001_license\r\nCompiled  :  Mar 12 2019 09:06:23\r\n\r\nHelp      :  ? or help\r\n\r\ndwm> ",
        );
        if self.streaming {
            self.prompt_quirk_pending = false;
        }
    }

    fn shell_byte(&mut self, _now: f64, b: u8) {
        if b != b'\r' {
            if b != b'\n' && self.line.len() < 256 {
                self.line.push(b);
            }
            return;
        }
        let mut cmd = String::from_utf8_lossy(&self.line).trim().to_string();
        self.line.clear();
        if cmd.is_empty() {
            // Enter repeats the last command.
            cmd = self.last_cmd.clone();
            if cmd.is_empty() {
                self.out.extend_from_slice(b"\r\ndwm> ");
                return;
            }
        } else {
            self.out.extend_from_slice(cmd.as_bytes());
        }
        self.out.extend_from_slice(b"\r\n");
        self.last_cmd = cmd.clone();
        let word = cmd.split_whitespace().next().unwrap_or("");
        match word {
            "lec" => {
                self.streaming = !self.streaming;
                if self.streaming {
                    self.prompt_quirk_pending = true;
                } else {
                    self.out.extend_from_slice(b"dwm> ");
                }
            }
            "quit" => {
                self.mode = Mode::Tlv;
                self.last_cmd.clear();
            }
            "aps" => {
                let v: Vec<i32> = cmd
                    .split_whitespace()
                    .skip(1)
                    .filter_map(|x| x.parse().ok())
                    .collect();
                if v.len() == 3 {
                    self.anchor_at = Some([v[0], v[1], v[2]]);
                }
                self.out.extend_from_slice(b"dwm> ");
            }
            "nma" => {
                // The module resets into anchor mode and prints its banner in TLV mode.
                self.mode = Mode::Tlv;
                self.streaming = false;
                self.is_anchor = true;
            }
            _ => self.out.extend_from_slice(b"dwm> "),
        }
    }

    /// Advance to `now` with the tag at `tag` (map x, y and height) and the true anchors
    /// `(id, [x, y, z])`; measure when an update is due.
    pub fn tick(&mut self, now: f64, tag: [f64; 3], anchors: &[(u16, [f64; 3])]) {
        if now < self.next_update || self.is_anchor {
            return;
        }
        self.next_update = now + 1.0 / self.c.update_hz;
        if now < self.silent_until {
            self.epochs_silenced += 1;
            return;
        }
        let mut near: Vec<(f64, u16, [f64; 3])> = anchors
            .iter()
            .map(|(id, a)| {
                let d =
                    ((a[0] - tag[0]).powi(2) + (a[1] - tag[1]).powi(2) + (a[2] - tag[2]).powi(2))
                        .sqrt();
                (d, *id, *a)
            })
            .filter(|(d, _, _)| *d <= self.c.range_max_m)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(4);
        let mut ranges = Vec::with_capacity(4);
        let mut los = Vec::with_capacity(4);
        for (d, id, a) in near {
            if self.rng.random_bool(self.c.dropout.clamp(0.0, 1.0)) {
                continue;
            }
            let mut r = self.c.calibration.sample(d, &mut self.rng);
            if self.nlos_until.get(&id).is_some_and(|&u| now < u) {
                // Reflections: always long, by 1 to 3 m, and noisier.
                r += self.rng.random_range(1.0..3.0) + 0.3 * self.rng.random_range(-1.0..1.0);
                self.nlos_ranges += 1;
            } else {
                los.push(id);
            }
            ranges.push(AnchorRange {
                id,
                anchor_pos: [a[0], a[1], a[2]],
                dist_m: (r * 1000.0).round() / 1000.0,
                quality: 100,
            });
        }
        self.latest = LocationFrame {
            ranges,
            position: None,
        };
        self.epochs.push(RangedEpoch {
            t: now,
            tag,
            ids: los,
        });
        self.loc_ready = true;
        if self.mode == Mode::Shell && self.streaming {
            if self.prompt_quirk_pending {
                self.prompt_quirk_pending = false;
                if self.rng.random_bool(0.5) {
                    self.out.extend_from_slice(b"dwm> ");
                }
            }
            let line = encode_lec(&self.latest);
            self.out.extend_from_slice(line.as_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dwm::shell::{SessionTiming, ShellDecoder, ShellEvent, ShellSession};

    fn emu() -> DwmEmulator {
        DwmEmulator::new(DwmConfig {
            calibration: RangeCalibration::PAPER,
            range_max_m: 60.0,
            dropout: 0.0,
            update_hz: 10.0,
            seed: 3,
        })
    }

    const ANCHORS: [(u16, [f64; 3]); 5] = [
        (1, [0.0, 0.0, 0.0]),
        (2, [5.0, 0.0, 0.0]),
        (3, [5.0, 5.0, 0.0]),
        (4, [0.0, 5.0, 0.0]),
        (5, [50.0, 50.0, 0.0]),
    ];

    /// The daemon's own shell session and decoder against the emulator.
    #[test]
    fn the_daemons_session_gets_a_stream_and_ranges_are_the_nearest_four() {
        let mut e = emu();
        let mut s = ShellSession::new(SessionTiming::default());
        let mut d = ShellDecoder::new();
        s.connected(0.0);
        let mut frames = Vec::new();
        let mut t = 0.0;
        while t < 3.0 {
            if let Some(b) = s.poll_transmit() {
                e.handle_input(t, &b);
            }
            e.tick(t, [2.5, 2.5, 1.5], &ANCHORS);
            if let Some(b) = e.poll_output() {
                d.push(&b);
                while let Some(ev) = d.next_event() {
                    s.handle_event(t, &ev);
                    if let ShellEvent::Location(f) = ev {
                        frames.push(f);
                    }
                }
            }
            s.handle_timeout(t);
            t += 0.01;
        }
        assert!(frames.len() >= 15, "{} lines", frames.len());
        for f in &frames {
            let mut ids: Vec<u16> = f.ranges.iter().map(|r| r.id).collect();
            ids.sort();
            assert_eq!(
                ids,
                vec![1, 2, 3, 4],
                "the far anchor is not among the 4 nearest"
            );
            for r in &f.ranges {
                // True slant range sqrt(2.5^2 + 2.5^2 + 1.5^2) = 3.841; bias 0.04 + 0.02 d.
                assert!((r.dist_m - 3.958).abs() < 0.15, "{}", r.dist_m);
            }
        }
    }

    #[test]
    fn toggles_and_modes_behave_like_the_firmware() {
        let mut e = emu();
        // TLV: a lone \r is a broken frame.
        e.handle_input(0.0, b"\r");
        assert_eq!(e.poll_output().unwrap(), vec![0x40, 0x01, 0x01]);
        // A second \r within a second enters the shell.
        e.handle_input(0.5, b"\r");
        assert!(String::from_utf8_lossy(&e.poll_output().unwrap()).ends_with("dwm> "));
        e.handle_input(0.6, b"lec\r");
        e.tick(0.7, [1.0, 1.0, 1.0], &ANCHORS);
        assert!(String::from_utf8_lossy(&e.poll_output().unwrap()).contains("DIST,4"));
        // Enter repeats lec: the stream stops.
        e.handle_input(0.8, b"\r");
        let _ = e.poll_output();
        e.tick(0.9, [1.0, 1.0, 1.0], &ANCHORS);
        assert!(
            e.poll_output()
                .is_none_or(|b| !String::from_utf8_lossy(&b).contains("DIST"))
        );
        // quit: TLV mode, dwm_loc_get answers with the latest measurement.
        e.handle_input(1.0, b"quit\r");
        let _ = e.poll_output();
        e.handle_input(1.1, &[0x0C, 0x00]);
        let b = e.poll_output().unwrap();
        assert_eq!(&b[..3], &[0x40, 0x01, 0x00]);
        assert_eq!(b[3], 0x41);
        // dwm_status_get flags a measurement once: read, the flag is down until the next one.
        let status = |e: &mut DwmEmulator, t: f64| {
            e.handle_input(t, &[0x32, 0x00]);
            e.poll_output().unwrap()
        };
        assert_eq!(
            status(&mut e, 1.15),
            vec![0x40, 0x01, 0x00, 0x5A, 0x02, 0x02, 0x00]
        );
        e.tick(1.2, [1.0, 1.0, 1.0], &ANCHORS);
        assert_eq!(status(&mut e, 1.21)[5], 0x03);
        assert_eq!(status(&mut e, 1.22)[5], 0x02);
        // ... and so does dwm_loc_get.
        e.tick(1.3, [1.0, 1.0, 1.0], &ANCHORS);
        e.handle_input(1.31, &[0x0C, 0x00]);
        let _ = e.poll_output();
        assert_eq!(status(&mut e, 1.32)[5], 0x02);
    }
}
