//! The autonomy core of `ganpd run`: a plain struct with no tokio and no clock.
//!
//! It composes the DWM1001 session and decoders, fusion and the mission state machine, the
//! autopilot link, the failsafes, telemetry to the operator and the persisted state. Inputs
//! carry the time (seconds since start): [`Core::handle_serial`], [`Core::handle_datagram`],
//! [`Core::handle_plan`], [`Core::handle_timeout`], and the serial port's connection changes.
//! Outputs are pulled with [`Core::poll_output`]: bytes for the serial port, MAVLink frames,
//! planning requests, snapshots to persist and records for the flight log. A SITL run, a replay
//! and the tests drive this same code.
//!
//! Invariants:
//! - the setpoint stream is a timer of its own ([`Core::poll_timeout`] includes it); nothing
//!   here blocks, and a pending plan only holds the drone at its path point;
//! - only frames from the latched autopilot (and the configured GCS) are acted on;
//! - every change of the anchor map or of the mission progress yields a snapshot to persist.

use crate::anchors::{AnchorMap, OffsetStatus, fmt_id, parse_id};
use crate::config::{DaemonConfig, EndChoice, FailsafeAction, StartMode, VisionMessage};
use crate::dwm::shell::{SessionTiming, ShellDecoder, ShellEvent, ShellSession};
use crate::dwm::tlv::{TlvDecoder, TlvEvent};
use crate::dwm::{Interface, LocationFrame};
use crate::fusion::{FusionSettings, RangeSample};
use crate::geometry::Vec2;
use crate::mav::autopilot::{
    Autopilot, LinkEvent, LinkOutput, LinkSettings, Phase, Purpose, pose_covariance,
};
use crate::mav::codec::{self, Decoded, Decoder};
use crate::mav::frame::NedFromMap;
use crate::mission::{self, EndAction, Mission, MissionConfig, Output as MOut, State};
use crate::pdop::selected_pdop;
use crate::planner::{PlanOutcome, PlanRequest};
use crate::scenario::Scenario;
use crate::sim;
use mavlink::dialects::common::*;
use serde::Serialize;
use std::collections::VecDeque;

use super::state::Snapshot;
use crate::mav::signing::Signing;
use mavlink::Message;

/// The persisted signing timestamp runs 20 s (in 10 us units) ahead of the one in use, and is
/// moved every 10 s: a restart never reuses a timestamp.
const SIGNING_PERSIST_MARGIN: u64 = 20 * 100_000;

/// A record for the flight log (JSON lines) and the console.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record {
    /// The flight's set-up, first in every log: the mission (as scenario TOML), the path points
    /// in use, the effective configuration and the seed.
    Start {
        scenario_toml: String,
        path: Vec<[f64; 2]>,
        config: serde_json::Value,
        seed: u64,
        resumed: bool,
    },
    /// A mission event.
    Mission { event: mission::Event },
    /// One epoch of DWM1001 ranges as fused: anchor short address and metres.
    Ranges { t: f64, ranges: Vec<(String, f64)> },
    /// A fused fix (map frame). `pdop` is the fix's own geometry (the anchors ranged this
    /// epoch); `map_pdop` is the anchor map's at the estimate for the subset the tag uses:
    /// what the planner and the PDoP failsafe judge.
    Fix {
        t: f64,
        x: f64,
        y: f64,
        sigma_x: f64,
        sigma_y: f64,
        /// The off-diagonal of the fix's covariance, m^2.
        cov_xy: f64,
        pdop: f64,
        map_pdop: f64,
        anchors: usize,
        rejected: usize,
    },
    /// A position setpoint sent to the autopilot, map frame and height above the anchors.
    Setpoint { t: f64, x: f64, y: f64, z: f64 },
    /// The anchor map after a change (first in the record, then after every drop, correction
    /// or loss): what the estimators use.
    Anchors { t: f64, anchors: Vec<AnchorRow> },
    /// A fix could not be made from an epoch of ranges.
    NoFix { t: f64, reason: String },
    /// Serial input that could not be used, with its stream offset.
    SerialInput { t: f64, what: String },
    /// The serial port connected or dropped; `gap_s` is the time without it.
    Serial {
        t: f64,
        connected: bool,
        gap_s: Option<f64>,
    },
    /// MAVLink input that could not be used, with its byte offset.
    MavlinkInput { t: f64, what: String },
    /// Autopilot link events (latch, phases, commands, heartbeat).
    Link { t: f64, what: String },
    /// A failsafe began, escalated or ended.
    Failsafe { t: f64, what: String },
    /// A planning request sent to the worker pool: every input but the path (which is in the
    /// `start` record), so `ganpd replan` can repeat it bit for bit.
    PlanRequest {
        t: f64,
        id: u64,
        planner: String,
        /// Path index the drone is at, and the path's length in points.
        index: usize,
        path_points: usize,
        budget: usize,
        seed: u64,
        pdop_max: f64,
        margin: f64,
        detour_factor: f64,
        range_max_m: f64,
        /// The planner counted anchors within range_max_m - range_margin_m.
        range_margin_m: f64,
        /// The tag's anchor selection the planner models.
        selection: crate::pdop::Selection,
        /// Last path index an earlier plan verified (held to p^m rather than the margin).
        verified_until: Option<usize>,
        /// First anchor of the latest trivial pattern set (trivial rule only).
        pattern_start: usize,
        /// The planner and its settings (GANP's r, n, w, GA sizes ...).
        settings: Box<crate::planner::PlannerKind>,
        /// Believed anchor positions the plan starts from.
        anchors: Vec<[f64; 2]>,
    },
    /// A planning request finished: outcome, chosen placements, search statistics, latency
    /// (core time, so simulated milliseconds in SITL).
    PlanResult {
        t: f64,
        id: u64,
        latency_ms: f64,
        outcome: String,
        /// Drop sites in drop order (empty unless a plan).
        sites: Vec<[f64; 2]>,
        manoeuvre: Option<String>,
        predicted_max_pdop: Option<f64>,
        horizon_end: Option<usize>,
        stats: Option<crate::planner::PlanStats>,
    },
    /// The onboard DWM1001 was switched to anchor mode after landing.
    BecameAnchor {
        t: f64,
        id: Option<String>,
        x: f64,
        y: f64,
    },
}

/// One anchor of the map as logged.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AnchorRow {
    pub id: String,
    pub x: f64,
    pub y: f64,
    /// "surveyed", "dropped" (drop estimate in use) or "corrected".
    pub source: &'static str,
}

/// What the core wants done.
#[derive(Debug, Clone)]
pub enum Output {
    /// Bytes for the DWM1001 serial port.
    Serial(Vec<u8>),
    /// An encoded MAVLink frame for the autopilot link.
    Mavlink(Vec<u8>),
    /// A MAVLink frame received (raw bytes), for the .tlog.
    Received(Vec<u8>),
    /// Run this planning request (off the I/O path) and hand the result to
    /// [`Core::handle_plan`] with the same id.
    Plan { id: u64, request: Box<PlanRequest> },
    /// Persist this state.
    Persist(Box<Snapshot>),
    /// Log this record.
    Record(Record),
}

#[derive(Debug)]
enum Uwb {
    Shell {
        dec: ShellDecoder,
        session: ShellSession,
    },
    Tlv {
        dec: TlvDecoder,
        next_poll: f64,
        last_byte: Option<f64>,
        last_ranges: Vec<(u16, u32)>,
        last_change: f64,
        /// Requests waiting for the answer to the previous one.
        queue: VecDeque<Vec<u8>>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
enum FailsafeKind {
    UwbLost,
    PdopHigh,
    NoPlacement,
}

#[derive(Debug, Clone)]
struct Failsafe {
    kind: FailsafeKind,
    since: f64,
    hold: Vec2,
    acted: bool,
}

/// The core.
#[derive(Debug)]
pub struct Core {
    cfg: DaemonConfig,
    scenario_name: String,
    mission: Mission,
    link: Autopilot,
    ned: NedFromMap,
    uwb: Uwb,
    serial_up: bool,
    serial_down_since: Option<f64>,
    mav_in: Decoder,
    mav_seq: u8,
    out: VecDeque<Output>,
    period: f64,
    next_setpoint: f64,
    next_second: f64,
    last_fix_t: Option<f64>,
    last_good: Option<Vec2>,
    /// Take-off point, start time and starting height of the climb.
    takeoff_from: Option<(Vec2, f64, f64)>,
    failsafe: Option<Failsafe>,
    pending_plan: Option<(u64, f64)>,
    plan_ids: u64,
    lost: Vec<u16>,
    added: Vec<u16>,
    last_snapshot: Option<Snapshot>,
    flown: Vec<Vec2>,
    returning: Option<Vec<Vec2>>,
    ended: bool,
    pdop_bad_since: Option<f64>,
    pdop_good_since: Option<f64>,
    last_cleared: Option<(FailsafeKind, f64, f64)>,
    battery_low: bool,
    became_anchor: bool,
    status_id: u16,
    now: f64,
    last_anchor_rows: Vec<AnchorRow>,
    /// MAVLink 2 signing and the signing timestamp at core time 0.
    signing: Option<(Signing, u64)>,
    signing_persisted: Option<u64>,
    next_signing_persist: f64,
    vision_resets: u8,
    height_default_warned: bool,
}

/// Ranges older than this at a TLV poll are the module repeating its last answer.
fn tlv_ranges(f: &LocationFrame) -> Vec<(u16, u32)> {
    f.ranges
        .iter()
        .map(|r| (r.id, (r.dist_m * 1000.0).round() as u32))
        .collect()
}

/// The mission configuration a daemon config and scenario give.
pub fn mission_config(
    cfg: &DaemonConfig,
    s: &Scenario,
    next_path: Option<Vec<[f64; 2]>>,
) -> MissionConfig {
    let end = match cfg.mission.end_action {
        EndChoice::Land => EndAction::Land,
        EndChoice::Return => EndAction::ReturnToStart,
        EndChoice::Continue => EndAction::Continue {
            path: next_path.unwrap_or_default(),
        },
    };
    let mut m = sim::mission_config(
        s,
        sim::planner_for(s, sim::PlannerChoice::Ganp),
        cfg.mission.seed,
        end,
    );
    m.acceptance_radius_m = cfg.mission.acceptance_radius_m;
    m.drop_settle_fixes = cfg.mission.drop_settle_fixes;
    m.limits.selection = cfg.ranging.selection;
    m.limits.range_margin_m = cfg.mission.range_margin_m;
    m.offset.enabled = cfg.ranging.offset_correction;
    m.fusion = FusionSettings {
        calibration: cfg.ranging.calibration,
        height_tolerance_m: cfg.ranging.height_tolerance_m,
        residual_gate: cfg.ranging.residual_gate,
        range_max_m: s.range_max_m,
        refine: true,
    };
    m
}

/// The anchor map of a scenario with the per-anchor calibrations of the config.
pub fn anchor_map(cfg: &DaemonConfig, s: &Scenario) -> AnchorMap {
    let mut map = sim::anchor_map(s);
    for (id, cal) in &cfg.ranging.anchor_calibration {
        if let Some(k) = parse_id(id).and_then(|i| map.index_of(i)) {
            map.set_calibration(k, *cal);
        }
    }
    map
}

impl Core {
    /// A core for `cfg` flying `scenario`, resumed from `restored` if given.
    pub fn new(
        cfg: DaemonConfig,
        scenario: &Scenario,
        next_path: Option<Vec<[f64; 2]>>,
        restored: Option<&Snapshot>,
    ) -> Result<Self, String> {
        let mcfg = mission_config(&cfg, scenario, next_path);
        let mut map = anchor_map(&cfg, scenario);
        let mut lost = Vec::new();
        let mut added = Vec::new();
        let mission = match restored {
            Some(s) => {
                if s.scenario != scenario.name {
                    return Err(format!(
                        "the state file belongs to mission `{}`, not `{}`; move it away to start afresh",
                        s.scenario, scenario.name
                    ));
                }
                s.restore_into(&mut map)?;
                lost = s.lost.iter().filter_map(|i| parse_id(i)).collect();
                added = s.added.iter().filter_map(|a| parse_id(&a.id)).collect();
                Mission::restore(mcfg, map, &s.progress)
            }
            None => Mission::new(mcfg, map),
        };
        let ned = NedFromMap::from(&cfg.frame);
        let m = &cfg.mavlink;
        let link = Autopilot::new(
            LinkSettings {
                flavour: m.autopilot,
                system_id: m.system_id,
                component_id: m.component_id,
                gcs_system_id: m.gcs_system_id,
                heartbeat_timeout_s: m.heartbeat_timeout_s,
                command_retries: m.command_retries,
                command_timeout_s: m.command_timeout_s,
                offboard_lead_s: m.offboard_lead_s,
                auto_start: m.start == StartMode::Auto,
                takeoff_height_m: cfg.mission.altitude_m,
                drop: cfg.drop.clone(),
                ekf_origin: cfg.frame.ekf_origin,
            },
            cfg.frame.plane_down_m,
        );
        let uwb = match cfg.serial.interface {
            Interface::Shell => Uwb::Shell {
                dec: ShellDecoder::new(),
                session: ShellSession::new(SessionTiming::default()),
            },
            Interface::Tlv => Uwb::Tlv {
                dec: TlvDecoder::new(),
                next_poll: f64::INFINITY,
                last_byte: None,
                last_ranges: Vec::new(),
                last_change: 0.0,
                queue: VecDeque::new(),
            },
        };
        let period = 1.0 / cfg.mavlink.setpoint_rate_hz;
        let mut core = Self {
            scenario_name: scenario.name.clone(),
            mission,
            link,
            ned,
            uwb,
            serial_up: false,
            serial_down_since: None,
            mav_in: Decoder::new(),
            mav_seq: 0,
            out: VecDeque::new(),
            period,
            next_setpoint: 0.0,
            next_second: 0.0,
            last_fix_t: None,
            last_good: None,
            takeoff_from: None,
            failsafe: None,
            pending_plan: None,
            plan_ids: 0,
            lost,
            added,
            last_snapshot: None,
            flown: Vec::new(),
            returning: None,
            ended: false,
            pdop_bad_since: None,
            pdop_good_since: None,
            last_cleared: None,
            battery_low: false,
            became_anchor: false,
            status_id: 0,
            now: 0.0,
            signing: None,
            signing_persisted: None,
            next_signing_persist: 0.0,
            vision_resets: 0,
            height_default_warned: false,
            last_anchor_rows: Vec::new(),
            cfg,
        };
        let start = Record::Start {
            scenario_toml: scenario.to_toml(),
            path: core.mission.path().iter().map(|p| [p.x, p.y]).collect(),
            config: serde_json::to_value(&core.cfg).unwrap_or(serde_json::Value::Null),
            seed: core.cfg.mission.seed,
            resumed: restored.is_some(),
        };
        core.record(start);
        if restored.is_some() {
            // The restored mission re-emits its hold target; nothing else is pending.
            core.drain_mission(0.0);
        }
        core.persist_if_changed();
        Ok(core)
    }

    /// Sign every frame sent and check every frame received; `base` is the signing timestamp
    /// at core time 0 (from the wall clock, never below the persisted one).
    pub fn enable_signing(&mut self, signing: Signing, base: u64) {
        self.signing = Some((signing, base));
        self.signing_persisted = self.signing_checkpoint();
        self.persist_if_changed();
    }

    /// The mission state machine.
    pub fn mission(&self) -> &Mission {
        &self.mission
    }

    /// The autopilot link.
    pub fn link(&self) -> &Autopilot {
        &self.link
    }

    /// Take the next output.
    pub fn poll_output(&mut self) -> Option<Output> {
        self.out.pop_front()
    }

    fn record(&mut self, r: Record) {
        self.out.push_back(Output::Record(r));
    }

    fn send(&mut self, msg: &MavMessage) {
        let mut bytes = codec::encode(
            self.cfg.mavlink.system_id,
            self.cfg.mavlink.component_id,
            self.mav_seq,
            msg,
        );
        self.mav_seq = self.mav_seq.wrapping_add(1);
        if let Some((s, base)) = self.signing.as_mut() {
            let ts = *base + (self.now.max(0.0) * 1e5) as u64;
            s.sign(&mut bytes, ts);
        }
        self.out.push_back(Output::Mavlink(bytes));
    }

    /// Signing timestamp to persist: ahead of anything sent before the next persist.
    fn signing_checkpoint(&self) -> Option<u64> {
        self.signing
            .as_ref()
            .map(|(s, _)| s.timestamp() + SIGNING_PERSIST_MARGIN)
    }

    fn status(&mut self, severity: MavSeverity, text: &str) {
        self.status_id = self.status_id.wrapping_add(1);
        for m in Autopilot::statustext(severity, text, self.status_id) {
            self.send(&m);
        }
    }

    // ----- serial -----

    /// The serial port opened at `now`.
    pub fn serial_connected(&mut self, now: f64) {
        self.now = now;
        self.serial_up = true;
        let gap = self.serial_down_since.take().map(|t| now - t);
        self.record(Record::Serial {
            t: now,
            connected: true,
            gap_s: gap,
        });
        match &mut self.uwb {
            Uwb::Shell { dec, session } => {
                *dec = ShellDecoder::new();
                session.connected(now);
            }
            Uwb::Tlv {
                dec,
                next_poll,
                last_byte,
                ..
            } => {
                *dec = TlvDecoder::new();
                *last_byte = None;
                // A module left in shell mode leaves it on `quit`; in TLV mode the bytes are a
                // broken frame, answered with an error and otherwise harmless.
                self.out.push_back(Output::Serial(b"quit\r".to_vec()));
                *next_poll = now + 0.3;
            }
        }
        self.flush_serial();
    }

    /// The serial port closed or failed at `now`.
    pub fn serial_disconnected(&mut self, now: f64) {
        self.now = now;
        if self.serial_up {
            self.serial_up = false;
            self.serial_down_since = Some(now);
            self.record(Record::Serial {
                t: now,
                connected: false,
                gap_s: None,
            });
            if let Uwb::Tlv { next_poll, .. } = &mut self.uwb {
                *next_poll = f64::INFINITY;
            }
        }
    }

    fn flush_serial(&mut self) {
        if let Uwb::Shell { session, .. } = &mut self.uwb {
            if let Some(b) = session.poll_transmit() {
                self.out.push_back(Output::Serial(b));
            }
        }
    }

    /// Bytes read from the serial port at `now`.
    pub fn handle_serial(&mut self, now: f64, data: &[u8]) {
        self.now = now;
        let mut frames = Vec::new();
        let mut notes = Vec::new();
        match &mut self.uwb {
            Uwb::Shell { dec, session } => {
                dec.push(data);
                while let Some(ev) = dec.next_event() {
                    session.handle_event(now, &ev);
                    match ev {
                        ShellEvent::Location(f) => frames.push(f),
                        ShellEvent::Malformed {
                            offset,
                            line,
                            reason,
                        } => notes.push(format!(
                            "malformed lec line at byte {offset}: {reason}: {line:?}"
                        )),
                        ShellEvent::Overflow { offset, dropped } => notes.push(format!(
                            "{dropped} bytes without a newline dropped at byte {offset}"
                        )),
                        _ => {}
                    }
                }
            }
            Uwb::Tlv {
                dec,
                last_byte,
                queue,
                ..
            } => {
                dec.push(data);
                *last_byte = Some(now);
                if Self::drain_tlv(dec, false, &mut frames, &mut notes) {
                    if let Some(next) = queue.pop_front() {
                        self.out.push_back(Output::Serial(next));
                    }
                }
            }
        }
        for what in notes {
            self.record(Record::SerialInput { t: now, what });
        }
        self.flush_serial();
        for f in frames {
            self.handle_location(now, &f);
        }
    }

    fn drain_tlv(
        dec: &mut TlvDecoder,
        end_of_burst: bool,
        frames: &mut Vec<LocationFrame>,
        notes: &mut Vec<String>,
    ) -> bool {
        let mut answered = false;
        while let Some(ev) = dec.next_event(end_of_burst) {
            match ev {
                TlvEvent::Location(f) => frames.push(f),
                TlvEvent::Error { code, offset } => {
                    answered = true;
                    notes.push(format!(
                        "TLV error {code} ({}) at byte {offset}",
                        crate::dwm::tlv::status_text(code)
                    ))
                }
                TlvEvent::Skipped { offset, count } => {
                    notes.push(format!("{count} TLV bytes skipped at byte {offset}"))
                }
                TlvEvent::Ok { .. } => answered = true,
            }
        }
        answered
    }

    /// One location update from the DWM1001.
    fn handle_location(&mut self, now: f64, f: &LocationFrame) {
        if let Uwb::Tlv {
            last_ranges,
            last_change,
            ..
        } = &mut self.uwb
        {
            // dwm_loc_get repeats the last ranges when nothing new was measured: repeated
            // ranges are stale once older than the configured age.
            let r = tlv_ranges(f);
            if r == *last_ranges {
                if now - *last_change > self.cfg.serial.stale_after_s {
                    return;
                }
            } else {
                *last_ranges = r;
                *last_change = now;
            }
        }
        let samples: Vec<RangeSample> = f
            .ranges
            .iter()
            .map(|r| RangeSample {
                id: r.id,
                range_m: r.dist_m,
            })
            .collect();
        self.record(Record::Ranges {
            t: now,
            ranges: samples.iter().map(|r| (fmt_id(r.id), r.range_m)).collect(),
        });
        let height = match self.link.height_m() {
            Some(h) => h,
            None => {
                if !self.height_default_warned {
                    self.height_default_warned = true;
                    self.record(Record::Link {
                        t: now,
                        what: "no height from the autopilot yet: ranges projected with the flight height".into(),
                    });
                }
                if self.link.flying() {
                    self.cfg.mission.altitude_m
                } else {
                    0.0
                }
            }
        };
        let steering = self.link.flying() && self.failsafe.is_none() && self.returning.is_none();
        let res = if steering {
            self.mission.handle_ranges(now, &samples, height)
        } else {
            self.mission.observe_ranges(now, &samples, height)
        };
        match res {
            Ok(()) => {
                let fx = self.mission.fix().expect("just fused").clone();
                self.last_fix_t = Some(now);
                let p = fx.fix.position;
                // The PDoP the anchor map gives at the estimate, for the subset the tag uses:
                // what the planner controls. A dropout that leaves 3 ranges for one epoch is
                // not a geometry problem (and a missing fix is the UWB timeout's business).
                let lim = self.mission.limits();
                let map_pdop = selected_pdop(
                    &self.mission.map().positions(),
                    p,
                    lim.range_max_m,
                    lim.selection,
                );
                self.record(Record::Fix {
                    t: now,
                    x: p.x,
                    y: p.y,
                    sigma_x: fx.fix.covariance[(0, 0)].sqrt(),
                    sigma_y: fx.fix.covariance[(1, 1)].sqrt(),
                    cov_xy: fx.fix.covariance[(0, 1)],
                    pdop: fx.pdop,
                    map_pdop,
                    anchors: fx.used.len(),
                    rejected: fx.rejected.len(),
                });
                self.send_vision(now, p, &fx.fix.covariance);
                let hold = self.cfg.failsafe.pdop_hold_s;
                let good = map_pdop <= self.cfg_pdop_max();
                if good {
                    self.pdop_bad_since = None;
                    self.pdop_good_since.get_or_insert(now);
                } else {
                    self.pdop_good_since = None;
                    self.pdop_bad_since.get_or_insert(now);
                }
                let good_long = self.pdop_good_since.is_some_and(|t| now - t >= hold);
                let bad_long = self.pdop_bad_since.is_some_and(|t| now - t >= hold);
                if good {
                    self.last_good = Some(p);
                    if self.link.flying() && self.flown.last().is_none_or(|q| (q - p).norm() >= 1.0)
                    {
                        self.flown.push(p);
                    }
                    if let Some(fs) = &self.failsafe {
                        let clears = match fs.kind {
                            FailsafeKind::UwbLost => true,
                            FailsafeKind::PdopHigh => good_long,
                            FailsafeKind::NoPlacement => false,
                        };
                        if !fs.acted && clears {
                            let what = format!("{:?} cleared", fs.kind);
                            self.last_cleared = Some((fs.kind, fs.since, now));
                            self.failsafe = None;
                            self.record(Record::Failsafe {
                                t: now,
                                what: what.clone(),
                            });
                            self.status(
                                MavSeverity::MAV_SEVERITY_NOTICE,
                                &format!("ganpd: {what}"),
                            );
                        }
                    }
                } else if self.link.flying() && bad_long {
                    self.begin_failsafe(now, FailsafeKind::PdopHigh);
                }
                self.step_return(now, p);
                self.step_takeoff(now);
            }
            Err(e) => self.record(Record::NoFix {
                t: now,
                reason: e.to_string(),
            }),
        }
        self.drain_mission(now);
        self.drain_link(now);
        self.persist_if_changed();
    }

    fn cfg_pdop_max(&self) -> f64 {
        self.mission.limits().pdop_max
    }

    fn send_vision(&mut self, now: f64, p: Vec2, cov: &nalgebra::Matrix2<f64>) {
        let h = self.link.height_m().unwrap_or(0.0);
        let ned = self.ned.point(p, h);
        let ncov = self.ned.covariance(cov);
        // The height is the autopilot's own (baro / range finder); UWB gives none: a large
        // variance keeps EKF2/EKF3 from fusing it should vertical fusion be enabled.
        let c = pose_covariance(&ncov, 100.0);
        let usec = (now * 1e6) as u64;
        let msg = match self.cfg.mavlink.vision_message {
            VisionMessage::VisionPositionEstimate => {
                MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
                    usec,
                    x: ned[0] as f32,
                    y: ned[1] as f32,
                    z: ned[2] as f32,
                    roll: 0.0,
                    pitch: 0.0,
                    yaw: 0.0,
                    covariance: c,
                    reset_counter: self.vision_resets,
                })
            }
            VisionMessage::Odometry => MavMessage::ODOMETRY(ODOMETRY_DATA {
                time_usec: usec,
                x: ned[0] as f32,
                y: ned[1] as f32,
                z: ned[2] as f32,
                q: [f32::NAN, 0.0, 0.0, 0.0],
                vx: f32::NAN,
                vy: f32::NAN,
                vz: f32::NAN,
                rollspeed: f32::NAN,
                pitchspeed: f32::NAN,
                yawspeed: f32::NAN,
                pose_covariance: c,
                velocity_covariance: {
                    let mut v = [0f32; 21];
                    v[0] = f32::NAN;
                    v
                },
                frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                reset_counter: self.vision_resets,
                estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
                quality: -1,
            }),
        };
        self.send(&msg);
    }

    // ----- MAVLink -----

    /// A datagram (or stream chunk) from the autopilot link at `now`.
    pub fn handle_datagram(&mut self, now: f64, data: &[u8]) {
        self.now = now;
        self.mav_in.push(data);
        while let Some(d) = self.mav_in.next(true) {
            match d {
                Decoded::Frame(f) => {
                    self.out.push_back(Output::Received(f.raw.clone()));
                    if let Some((s, _)) = self.signing.as_mut() {
                        if let Err(why) = s.check(&f.raw, f.signed) {
                            let what = format!(
                                "{why:?} frame refused: message {} from {}/{}",
                                f.msg.message_id(),
                                f.header.system_id,
                                f.header.component_id
                            );
                            self.record(Record::MavlinkInput { t: now, what });
                            continue;
                        }
                    }
                    self.link.handle_frame(now, &f.header, &f.msg)
                }
                Decoded::Error(e) => self.record(Record::MavlinkInput {
                    t: now,
                    what: e.to_string(),
                }),
            }
        }
        self.drain_link(now);
        self.persist_if_changed();
    }

    fn drain_link(&mut self, now: f64) {
        while let Some(o) = self.link.poll_output() {
            match o {
                LinkOutput::Send(m) => self.send(&m),
                LinkOutput::Event(e) => self.on_link_event(now, e),
            }
        }
    }

    fn on_link_event(&mut self, now: f64, e: LinkEvent) {
        match &e {
            LinkEvent::Height { .. } => {
                self.step_takeoff(now);
                return;
            }
            LinkEvent::Battery { percent } => {
                if *percent < self.cfg.mission.battery_land_percent && !self.battery_low {
                    self.battery_low = true;
                    let text = format!("ganpd: battery {percent:.0} %: landing");
                    self.record(Record::Failsafe {
                        t: now,
                        what: text.clone(),
                    });
                    self.status(MavSeverity::MAV_SEVERITY_WARNING, &text);
                    self.link.land(now);
                }
                return;
            }
            LinkEvent::CommandDone {
                purpose: Purpose::Drop { id },
                accepted,
                detail,
            } => {
                let (id, ok) = (*id, *accepted);
                if !ok {
                    self.record(Record::Link {
                        t: now,
                        what: format!("drop of {} failed: {detail}", fmt_id(id)),
                    });
                }
                self.mission.handle_drop_ack(now, id, ok);
                self.drain_mission(now);
            }
            LinkEvent::PhaseChanged {
                to: Phase::Landed, ..
            } => {
                self.on_landed(now);
            }
            LinkEvent::HeartbeatLost => {
                self.status(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "ganpd: autopilot heartbeat lost",
                );
            }
            LinkEvent::PhaseChanged {
                to: Phase::Paused { reason },
                ..
            } => {
                let text = format!("ganpd paused: {reason}");
                self.status(MavSeverity::MAV_SEVERITY_WARNING, &text);
            }
            _ => {}
        }
        self.record(Record::Link {
            t: now,
            what: format!("{e:?}"),
        });
    }

    // ----- planning -----

    /// A planning result for request `id`.
    pub fn handle_plan(&mut self, now: f64, id: u64, outcome: PlanOutcome) {
        self.now = now;
        let Some((pid, asked)) = self.pending_plan else {
            return;
        };
        if pid != id {
            return;
        }
        self.pending_plan = None;
        let label = outcome.label();
        let (sites, manoeuvre, predicted, horizon_end, stats) = match &outcome {
            PlanOutcome::NotNeeded => (Vec::new(), None, None, None, None),
            PlanOutcome::Plan(p) => (
                p.manoeuvre.sites().map(|q| [q.x, q.y]).collect(),
                Some(format!("{:?}", p.manoeuvre.kind)),
                Some(p.predicted_max_pdop),
                Some(p.horizon_end),
                Some(p.stats.clone()),
            ),
            PlanOutcome::Infeasible { stats, .. } => {
                (Vec::new(), None, None, None, Some(stats.clone()))
            }
        };
        self.record(Record::PlanResult {
            t: now,
            id,
            latency_ms: (now - asked) * 1e3,
            outcome: label,
            sites,
            manoeuvre,
            predicted_max_pdop: predicted,
            horizon_end,
            stats,
        });
        self.mission.handle_plan(now, outcome);
        self.drain_mission(now);
        self.persist_if_changed();
    }

    fn drain_mission(&mut self, now: f64) {
        while let Some(o) = self.mission.poll_output() {
            match o {
                MOut::Setpoint(_) => {}
                MOut::Plan(req) => {
                    self.plan_ids += 1;
                    let id = self.plan_ids;
                    self.pending_plan = Some((id, now));
                    self.record(Record::PlanRequest {
                        t: now,
                        id,
                        planner: match &req.planner {
                            crate::planner::PlannerKind::Ganp(_) => "ganp",
                            crate::planner::PlannerKind::Trivial { .. } => "trivial",
                            crate::planner::PlannerKind::Offline { .. } => "offline",
                        }
                        .into(),
                        index: req.index,
                        path_points: req.path.len(),
                        budget: req.budget,
                        seed: req.seed,
                        pdop_max: req.limits.pdop_max,
                        margin: req.limits.margin,
                        detour_factor: req.limits.detour_factor,
                        range_max_m: req.limits.range_max_m,
                        range_margin_m: req.limits.range_margin_m,
                        selection: req.limits.selection,
                        verified_until: req.verified_until,
                        pattern_start: req.pattern_start,
                        settings: Box::new(req.planner.clone()),
                        anchors: req.anchors.iter().map(|a| [a.x, a.y]).collect(),
                    });
                    self.out.push_back(Output::Plan { id, request: req });
                }
                MOut::Drop { id, .. } => self.link.drop_anchor(now, id),
                MOut::Land => self.link.land(now),
                MOut::Event(ev) => self.on_mission_event(now, ev),
            }
        }
        self.drain_link(now);
    }

    fn on_mission_event(&mut self, now: f64, ev: mission::Event) {
        use mission::Event as E;
        let text = match &ev {
            E::Dropped { id, estimate, .. } => Some((
                MavSeverity::MAV_SEVERITY_INFO,
                format!(
                    "ganpd: anchor {id} dropped at {:.2},{:.2}",
                    estimate[0], estimate[1]
                ),
            )),
            E::DropLost { id, .. } => Some((
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("ganpd: anchor {id} lost; replanning"),
            )),
            E::OffsetCorrected { id, delta, .. } => Some((
                MavSeverity::MAV_SEVERITY_INFO,
                format!("ganpd: anchor {id} offset {:.2},{:.2}", delta[0], delta[1]),
            )),
            E::Infeasible { reason, .. } => Some((
                MavSeverity::MAV_SEVERITY_ERROR,
                format!("ganpd: no feasible placement: {reason}"),
            )),
            E::Finished { action, .. } => Some((
                MavSeverity::MAV_SEVERITY_NOTICE,
                format!("ganpd: mission finished ({action})"),
            )),
            _ => None,
        };
        if let E::DropLost { id, .. } = &ev {
            if let Some(i) = parse_id(id) {
                self.lost.push(i);
            }
        }
        if let E::Infeasible { .. } = &ev {
            self.begin_failsafe(now, FailsafeKind::NoPlacement);
        }
        if let Some((sev, t)) = text {
            self.status(sev, &t);
        }
        self.record(Record::Mission { event: ev });
    }

    // ----- failsafes and end of mission -----

    fn begin_failsafe(&mut self, now: f64, kind: FailsafeKind) {
        if self.failsafe.as_ref().is_some_and(|f| f.kind == kind) || self.ended {
            return;
        }
        let retreat = if kind == FailsafeKind::PdopHigh {
            self.retreat_point()
        } else {
            None
        };
        let hold = retreat
            .or(self.last_good)
            .or_else(|| self.mission.fix().map(|f| f.fix.position))
            .unwrap_or_else(|| self.mission.path()[0]);
        // Back in the same failsafe within 10 s of clearing it: the clock keeps running, so a
        // hold that keeps flapping still reaches its configured action.
        let since = match self.last_cleared {
            Some((k, since, cleared)) if k == kind && now - cleared < 10.0 => since,
            _ => now,
        };
        self.failsafe = Some(Failsafe {
            kind,
            since,
            hold,
            acted: false,
        });
        let what = format!("{kind:?}: holding at {:.2},{:.2}", hold.x, hold.y);
        self.record(Record::Failsafe {
            t: now,
            what: what.clone(),
        });
        self.status(
            MavSeverity::MAV_SEVERITY_CRITICAL,
            &format!("ganpd failsafe {what}"),
        );
    }

    /// Where a PdopHigh hold goes: the latest point flown (the last good fix, then the track
    /// back, 1 m apart) whose PDoP in today's map is within the path limit when the planner's
    /// range margin is applied. The last good fix alone is often at the edge (the PDoP crossed
    /// p^m just after it), and a hold there keeps losing the 4th anchor to the hover's noise.
    fn retreat_point(&self) -> Option<Vec2> {
        let lim = self.mission.limits();
        let anchors = self.mission.map().positions();
        self.last_good
            .iter()
            .chain(self.flown.iter().rev())
            .copied()
            .find(|&q| lim.pdop(&anchors, q) <= lim.path_limit())
    }

    fn escalate_failsafe(&mut self, now: f64) {
        let Some(fs) = self.failsafe.clone() else {
            return;
        };
        if fs.acted || now < fs.since + self.cfg.failsafe.action_after_s {
            return;
        }
        let action = if fs.kind == FailsafeKind::NoPlacement {
            // No placement: the configured end action (continue is impossible: land).
            match self.cfg.mission.end_action {
                EndChoice::Return => FailsafeAction::Return,
                _ => FailsafeAction::Land,
            }
        } else {
            self.cfg.failsafe.action
        };
        if let Some(f) = self.failsafe.as_mut() {
            f.acted = true;
        }
        let what = format!("{:?} after {:.0} s: {action:?}", fs.kind, now - fs.since);
        self.record(Record::Failsafe {
            t: now,
            what: what.clone(),
        });
        self.status(
            MavSeverity::MAV_SEVERITY_CRITICAL,
            &format!("ganpd failsafe {what}"),
        );
        match action {
            FailsafeAction::Wait => {}
            FailsafeAction::Land => self.link.land(now),
            FailsafeAction::Return => {
                let mut route = self.flown.clone();
                route.reverse();
                self.returning = Some(route);
            }
        }
    }

    fn step_return(&mut self, now: f64, p: Vec2) {
        let r = self.cfg.mission.acceptance_radius_m;
        if let Some(route) = self.returning.as_mut() {
            while route.first().is_some_and(|q| (q - p).norm() <= r.max(0.5)) {
                route.remove(0);
            }
            if route.is_empty() {
                self.returning = None;
                self.record(Record::Failsafe {
                    t: now,
                    what: "returned along the flown path: landing".into(),
                });
                self.link.land(now);
                self.ended = true;
            }
        }
    }

    fn step_takeoff(&mut self, now: f64) {
        if let Phase::TakingOff { .. } = self.link.phase() {
            let target = self.cfg.mission.altitude_m;
            let reached = match self.link.height_m() {
                Some(h) => h >= target - 0.2,
                None => {
                    self.ramp_height(now) >= target
                        && self.takeoff_from.is_some_and(|(_, t, _)| {
                            now - t > target / self.cfg.mission.climb_rate_m_s + 2.0
                        })
                }
            };
            if reached {
                self.link.airborne();
                self.record(Record::Link {
                    t: now,
                    what: format!("airborne at {target:.2} m"),
                });
                self.drain_link(now);
            }
        }
    }

    fn ramp_height(&self, now: f64) -> f64 {
        match self.takeoff_from {
            Some((_, t0, h0)) => (h0 + (now - t0) * self.cfg.mission.climb_rate_m_s)
                .min(self.cfg.mission.altitude_m.max(h0)),
            None => 0.0,
        }
    }

    fn on_landed(&mut self, now: f64) {
        self.ended = true;
        if self.became_anchor || self.mission.state() != State::Finished {
            return;
        }
        if self.cfg.mission.end_action != EndChoice::Land {
            return;
        }
        // Land and become part of the infrastructure: the onboard DWM1001 turns into an
        // anchor at the landed position.
        let Some(p) = self.last_good else { return };
        self.became_anchor = true;
        let mm = |v: f64| (v * 1000.0).round() as i32;
        let pos = [mm(p.x), mm(p.y), 0];
        match &mut self.uwb {
            Uwb::Shell { .. } => self
                .out
                .push_back(Output::Serial(crate::dwm::shell::encode_become_anchor(pos))),
            Uwb::Tlv {
                next_poll, queue, ..
            } => {
                // No more polling: the module is about to reset into anchor mode.
                *next_poll = f64::INFINITY;
                let mut reqs: VecDeque<Vec<u8>> = crate::dwm::tlv::encode_become_anchor(pos).into();
                if let Some(first) = reqs.pop_front() {
                    self.out.push_back(Output::Serial(first));
                }
                *queue = reqs;
            }
        }
        let id = self.cfg.serial.tag_id.clone();
        if let Some(i) = id.as_deref().and_then(parse_id) {
            self.mission.add_surveyed(i, p, 0.0);
            self.added.push(i);
        }
        self.record(Record::BecameAnchor {
            t: now,
            id,
            x: p.x,
            y: p.y,
        });
        self.status(
            MavSeverity::MAV_SEVERITY_NOTICE,
            "ganpd: landed; onboard DWM1001 is now an anchor",
        );
        self.persist_if_changed();
    }

    // ----- timers -----

    /// When [`Core::handle_timeout`] is next due, seconds.
    pub fn poll_timeout(&self) -> f64 {
        let mut t = self
            .next_setpoint
            .min(self.next_second)
            .min(self.link.poll_timeout());
        match &self.uwb {
            Uwb::Shell { session, .. } if self.serial_up => t = t.min(session.poll_timeout()),
            Uwb::Tlv {
                next_poll,
                last_byte,
                ..
            } => {
                t = t.min(*next_poll);
                if let Some(b) = last_byte {
                    t = t.min(b + 0.02);
                }
            }
            _ => {}
        }
        if let Some(fs) = &self.failsafe {
            if !fs.acted {
                t = t.min(fs.since + self.cfg.failsafe.action_after_s);
            }
        }
        if let Some(f) = self.last_fix_t {
            if self.failsafe.is_none() {
                t = t.min(f + self.cfg.failsafe.uwb_timeout_s);
            }
        }
        t
    }

    /// Advance every timer to `now`.
    pub fn handle_timeout(&mut self, now: f64) {
        self.now = now;
        // Serial session.
        let mut frames = Vec::new();
        let mut notes = Vec::new();
        match &mut self.uwb {
            Uwb::Shell { session, .. } if self.serial_up => session.handle_timeout(now),
            Uwb::Tlv {
                dec,
                next_poll,
                last_byte,
                ..
            } => {
                if last_byte.is_some_and(|b| now >= b + 0.02) {
                    *last_byte = None;
                    Self::drain_tlv(dec, true, &mut frames, &mut notes);
                }
                if now >= *next_poll {
                    self.out.push_back(Output::Serial(vec![0x0C, 0x00]));
                    *next_poll = now + 1.0 / self.cfg.serial.update_rate_hz;
                }
            }
            _ => {}
        }
        for what in notes {
            self.record(Record::SerialInput { t: now, what });
        }
        self.flush_serial();
        for f in frames {
            self.handle_location(now, &f);
        }
        // Autopilot link.
        self.link.handle_timeout(now);
        self.drain_link(now);
        // Start once an autopilot is latched and a fix exists.
        if *self.link.phase() == Phase::Standby && self.last_fix_t.is_some() && !self.ended {
            self.link.start(now);
            self.drain_link(now);
        }
        if let Phase::TakingOff { since } = self.link.phase() {
            let since = *since;
            if self.takeoff_from.is_none_or(|(_, t, _)| t < since) {
                // Climb from where the vehicle is: on the ground, or already in the air when
                // the operator hands over (or after a restart).
                let p = self.last_good.unwrap_or_else(|| self.mission.path()[0]);
                let h0 = self.link.height_m().unwrap_or(0.0).max(0.0);
                self.takeoff_from = Some((p, since, h0));
            }
            self.step_takeoff(now);
        }
        // UWB failsafe.
        if let Some(f) = self.last_fix_t {
            if now >= f + self.cfg.failsafe.uwb_timeout_s
                && self.link.flying()
                && self
                    .failsafe
                    .as_ref()
                    .is_none_or(|x| x.kind != FailsafeKind::UwbLost)
            {
                self.begin_failsafe(now, FailsafeKind::UwbLost);
            }
        }
        self.escalate_failsafe(now);
        // Setpoint stream.
        if now >= self.next_setpoint {
            self.stream_setpoint(now);
            // Keep the phase of the stream: no drift and no burst after a late wake-up.
            self.next_setpoint += self.period;
            if self.next_setpoint <= now {
                self.next_setpoint = now + self.period;
            }
        }
        // Once a second: heartbeat and operator telemetry.
        if now >= self.next_second {
            self.next_second = now + 1.0;
            self.heartbeat_and_telemetry(now);
        }
        self.persist_if_changed();
    }

    fn setpoint_target(&self, now: f64) -> Option<(Vec2, f64)> {
        let alt = self.cfg.mission.altitude_m;
        match self.link.phase() {
            Phase::NoAutopilot | Phase::Landing | Phase::Landed => None,
            Phase::Standby | Phase::Lead { .. } | Phase::SettingMode | Phase::Arming => {
                // Hold where the vehicle is: on the ground, or at its height when it is already
                // armed (in the air after a restart or with a pilot), so that the switch to
                // OFFBOARD does not pull it down.
                let p = self
                    .last_good
                    .or_else(|| self.mission.fix().map(|f| f.fix.position))?;
                let h = if self.link.armed() {
                    self.link.height_m().unwrap_or(0.0).max(0.0)
                } else {
                    0.0
                };
                Some((p, h))
            }
            Phase::TakingOff { .. } => {
                if self.cfg.mavlink.autopilot == crate::config::Autopilot::Ardupilot {
                    // ArduPilot climbs on NAV_TAKEOFF; a position target would cut it short.
                    return None;
                }
                let (p, _, _) = self.takeoff_from?;
                Some((p, self.ramp_height(now)))
            }
            Phase::Paused { .. } => {
                let p = self
                    .last_good
                    .or_else(|| self.mission.fix().map(|f| f.fix.position))?;
                Some((p, self.link.height_m().unwrap_or(alt)))
            }
            Phase::Flying => {
                if let Some(fs) = &self.failsafe {
                    return Some((fs.hold, alt));
                }
                if let Some(r) = &self.returning {
                    return r.first().map(|q| (*q, alt));
                }
                self.mission.target().map(|q| (q, alt))
            }
        }
    }

    fn stream_setpoint(&mut self, now: f64) {
        if !self.link.streaming() {
            return;
        }
        if let Some((p, h)) = self.setpoint_target(now) {
            let ned = self.ned.point(p, h);
            let ms = (now * 1e3) as u32;
            let m = self.link.setpoint(ms, ned, None);
            self.send(&m);
            self.record(Record::Setpoint {
                t: now,
                x: p.x,
                y: p.y,
                z: h,
            });
        }
    }

    fn heartbeat_and_telemetry(&mut self, now: f64) {
        // Every 10 s, move the persisted signing timestamp ahead of what will be sent.
        if self.signing.is_some() && now >= self.next_signing_persist {
            self.next_signing_persist = now + 10.0;
            self.signing_persisted = self.signing_checkpoint();
        }
        let state = if self.failsafe.is_some() {
            MavState::MAV_STATE_CRITICAL
        } else if self.link.flying() {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        let hb = self.link.heartbeat(state);
        self.send(&hb);
        if self.link.target().is_none() {
            return;
        }
        let ms = (now * 1e3) as u32;
        let pdop = self.mission.fix().map_or(f64::NAN, |f| f.pdop);
        let dropped = self
            .mission
            .map()
            .anchors()
            .iter()
            .filter(|a| a.dropped.is_some())
            .count();
        let code = state_code(self.mission.state());
        for (name, v) in [("PDOP", pdop), ("ANCHORS", dropped as f64), ("STATE", code)] {
            let m = Autopilot::named_value(ms, name, v);
            self.send(&m);
        }
    }

    fn persist_if_changed(&mut self) {
        let mut snap = Snapshot::of(
            &self.scenario_name,
            self.mission.map(),
            self.mission.progress(),
            &self.lost,
            &self.added,
        );
        snap.signing_timestamp = self.signing_persisted;
        let rows: Vec<AnchorRow> = self
            .mission
            .map()
            .anchors()
            .iter()
            .map(|a| AnchorRow {
                id: fmt_id(a.id),
                x: a.position.x,
                y: a.position.y,
                source: match &a.dropped {
                    None => "surveyed",
                    Some(d) if matches!(d.status, OffsetStatus::Corrected { .. }) => "corrected",
                    Some(_) => "dropped",
                },
            })
            .collect();
        if rows != self.last_anchor_rows {
            self.last_anchor_rows = rows.clone();
            self.record(Record::Anchors {
                t: self.now,
                anchors: rows,
            });
        }
        if self.last_snapshot.as_ref() != Some(&snap) {
            self.last_snapshot = Some(snap.clone());
            self.out.push_back(Output::Persist(Box::new(snap)));
        }
    }
}

/// The STATE value sent as NAMED_VALUE_FLOAT: 0 mission, 1 planning, 2 deployment, 3 placed,
/// 4 returning, 5 finished, 6 failed.
pub fn state_code(s: State) -> f64 {
    match s {
        State::Mission => 0.0,
        State::Planning => 1.0,
        State::Deployment => 2.0,
        State::Placed => 3.0,
        State::Returning => 4.0,
        State::Finished => 5.0,
        State::Failed => 6.0,
    }
}
