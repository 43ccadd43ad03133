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

use crate::addr::ShortAddr;
use crate::config::{DaemonConfig, EndChoice, FailsafeAction, StartMode};
use crate::dwm::LocationFrame;
use crate::dwm::session::{Session, SessionEvent, SessionSettings};
use crate::dwm::shell::SessionTiming;
use crate::math::geometry::Vec2;
use crate::math::pdop::selected_pdop;
use crate::mav::autopilot::{Autopilot, LinkEvent, LinkOutput, LinkSettings, Phase, Purpose};
use crate::mav::codec::{self, Decoded, Decoder};
use crate::mav::frame::NedFromMap;
use crate::mav::vision::{pose_covariance, vision_message};
use crate::mission::scenario::Scenario;
use crate::mission::{self, Mission, Output as MOut, State};
use crate::nav::anchors::{OffsetStatus, parse_id};
use crate::nav::fusion::RangeSample;
use crate::planner::{PlanOutcome, PlanRequest};
use crate::record::{self, AnchorRow, AnchorSource, FailsafeKind, Record};
use mavlink::dialects::common::*;
use std::collections::VecDeque;

use super::failsafe::{FailsafeOutput, FailsafeSettings, Failsafes, Severity};
use super::state::Snapshot;
use crate::mav::signing::Signing;
use mavlink::Message;

/// The persisted signing timestamp runs 20 s (in 10 us units) ahead of the one in use, and is
/// moved every 10 s: a restart never reuses a timestamp.
const SIGNING_PERSIST_MARGIN: u64 = 20 * 100_000;

/// A change that only refines the dropped anchors' estimates (the joint estimator moves them a
/// few times a second) reaches the state file and the `anchors` record at most this often,
/// seconds; a drop, a binding or progress goes out at once. (Unthrottled, a soak wrote the
/// state file, with its fsync, 2.5 to 4.5 times a second.)
const REFINE_PERSIST_S: f64 = 1.0;

/// The autopilot's velocity (LOCAL_POSITION_NED, 10 Hz or more when configured as README
/// says) is used for at most this long after it arrived, seconds.
const VELOCITY_MAX_AGE_S: f64 = 0.5;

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

/// The core.
#[derive(Debug)]
pub struct Core {
    cfg: DaemonConfig,
    scenario_name: String,
    mission: Mission,
    link: Autopilot,
    ned: NedFromMap,
    uwb: Session,
    serial_up: bool,
    serial_down_since: Option<f64>,
    mav_in: Decoder,
    mav_seq: u8,
    out: VecDeque<Output>,
    period: f64,
    next_setpoint: f64,
    next_second: f64,
    last_fix_t: Option<f64>,
    /// Take-off point, start time and starting height of the climb.
    takeoff_from: Option<(Vec2, f64, f64)>,
    pending_plan: Option<(u64, f64)>,
    plan_ids: u64,
    lost: Vec<u16>,
    added: Vec<u16>,
    last_snapshot: Option<Snapshot>,
    ended: bool,
    /// The failsafes: holds, hysteresis, escalation, the return route.
    fs: Failsafes,
    became_anchor: bool,
    status_id: u16,
    now: f64,
    last_anchor_rows: Vec<AnchorRow>,
    /// When the last snapshot and the last `anchors` record went out.
    last_persist_t: f64,
    last_rows_t: f64,
    /// A refinement held back until then.
    refine_due: Option<f64>,
    /// MAVLink 2 signing and the signing timestamp at core time 0.
    signing: Option<(Signing, u64)>,
    signing_persisted: Option<u64>,
    next_signing_persist: f64,
    vision_resets: u8,
    height_default_warned: bool,
    /// The downloaded mission (its items and id) to watch for changes, and whether a change
    /// was said.
    mission_watch: Option<(usize, u32, bool)>,
    /// STATUSTEXT said before the autopilot is latched, sent when it is.
    early_status: Vec<(MavSeverity, String)>,
}

/// The path of a mission downloaded from the autopilot, for [`Core::path_downloaded`].
#[derive(Debug, Clone)]
pub struct PathFromAutopilot {
    pub items: usize,
    pub opaque_id: u32,
    pub waypoints: Vec<[f64; 2]>,
    pub skipped: Vec<String>,
    pub origin: Option<[f64; 3]>,
    pub origin_source: String,
}

impl Core {
    /// A core for `cfg` flying `scenario`, resumed from `restored` if given.
    pub fn new(
        cfg: DaemonConfig,
        scenario: &Scenario,
        next_path: Option<Vec<[f64; 2]>>,
        restored: Option<&Snapshot>,
    ) -> Result<Self, String> {
        let mut mcfg = cfg.mission_config(scenario, next_path);
        // Lookahead or greedy, by a noise-free flight of this mission with each.
        let rehearsal = crate::sim::rehearsal::apply(scenario, &mut mcfg);
        if let Some(r) = &rehearsal {
            tracing::info!(flown = r.flown, runs = ?r.runs, ms = r.ms, "planner rehearsed");
        }
        let mut map = cfg.anchor_map(scenario);
        let mut lost = Vec::new();
        let mut added = Vec::new();
        let mission = match restored {
            Some(s) => {
                if s.scenario != scenario.name {
                    return Err(format!(
                        "the state file belongs to mission `{}`, not `{}`: it may list anchors of that \
                         mission still in the field; move it away, or start afresh with \
                         `ganpd run --fresh` (which keeps a copy)",
                        s.scenario, scenario.name
                    ));
                }
                s.restore_into(&mut map)?;
                lost = s.lost.iter().filter_map(|i| parse_id(i)).collect();
                added = s.added.iter().filter_map(|a| parse_id(&a.id)).collect();
                let mut m = Mission::restore(mcfg, map, &s.progress);
                if let Some(r) = rehearsal {
                    m.rehearsed_on_resume(r.flown, r.runs, r.ms);
                }
                m
            }
            None => {
                let mut m = Mission::new(mcfg, map);
                if let Some(r) = rehearsal {
                    m.rehearsed(r.flown, r.runs, r.ms);
                }
                m
            }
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
        let uwb = Session::new(&SessionSettings {
            interface: cfg.serial.interface,
            update_rate_hz: cfg.serial.update_rate_hz,
            ready_poll_hz: cfg.serial.ready_poll_hz,
            stale_after_s: cfg.serial.stale_after_s,
            shell_timing: SessionTiming::default(),
        });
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
            takeoff_from: None,
            pending_plan: None,
            plan_ids: 0,
            lost,
            added,
            last_snapshot: None,
            ended: false,
            fs: Failsafes::new(FailsafeSettings {
                pdop_hold_s: cfg.failsafe.pdop_hold_s,
                action_after_s: cfg.failsafe.action_after_s,
                action: cfg.failsafe.action,
                // No placement: the configured end action (continue is impossible: land).
                no_placement_action: match cfg.mission.end_action {
                    EndChoice::Return => FailsafeAction::Return,
                    _ => FailsafeAction::Land,
                },
                uwb_timeout_s: cfg.failsafe.uwb_timeout_s,
                acceptance_radius_m: cfg.mission.acceptance_radius_m,
                battery_land_percent: cfg.mission.battery_land_percent,
            }),
            became_anchor: false,
            status_id: 0,
            now: 0.0,
            signing: None,
            signing_persisted: None,
            next_signing_persist: 0.0,
            vision_resets: 0,
            height_default_warned: false,
            mission_watch: None,
            early_status: Vec::new(),
            last_anchor_rows: Vec::new(),
            last_persist_t: f64::NEG_INFINITY,
            last_rows_t: f64::NEG_INFINITY,
            refine_due: None,
            cfg,
        };
        let start = Record::Start {
            version: record::VERSION,
            scenario_toml: scenario.to_toml(),
            path: core.mission.path().iter().map(|p| [p.x, p.y]).collect(),
            config: Some(Box::new(core.cfg.clone())),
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

    /// The path came from the autopilot's mission: record it (the waypoints flown, the items
    /// skipped, the origin), tell the pilot, and watch for a mission changed later.
    pub fn path_downloaded(&mut self, now: f64, d: PathFromAutopilot) {
        self.now = now;
        self.mission_watch = Some((d.items, d.opaque_id, false));
        let len = crate::math::geometry::arc_length(self.mission.path());
        let text = format!(
            "ganpd: path from the autopilot: {} waypoints, {len:.0} m",
            d.waypoints.len()
        );
        // Said once the link is latched ([`Core::status`] holds it until then).
        self.status(MavSeverity::MAV_SEVERITY_INFO, &text);
        for w in d.skipped.iter().take(3) {
            self.status(
                MavSeverity::MAV_SEVERITY_WARNING,
                &format!("ganpd: mission {w}"),
            );
        }
        self.record(Record::PathDownloaded {
            t: now,
            items: d.items,
            opaque_id: d.opaque_id,
            waypoints: d.waypoints,
            skipped: d.skipped,
            origin: d.origin,
            origin_source: d.origin_source,
        });
    }

    /// A MISSION_CURRENT after the download: a different mission id or item count means the
    /// operator uploaded another mission; it is not flown, and said once.
    fn watch_mission(&mut self, now: f64, m: &mavlink::dialects::common::MISSION_CURRENT_DATA) {
        let Some((items, id, told)) = self.mission_watch else {
            return;
        };
        if told {
            return;
        }
        let other_id = id != 0 && m.mission_id != 0 && m.mission_id != id;
        let other_count = m.total != u16::MAX && usize::from(m.total) != items;
        if other_id || other_count {
            self.mission_watch = Some((items, id, true));
            let what = format!(
                "now {} items (id {}), downloaded {items} (id {id})",
                m.total, m.mission_id
            );
            self.status(
                MavSeverity::MAV_SEVERITY_WARNING,
                "ganpd: mission changed on the autopilot; ignored",
            );
            self.record(Record::MissionChanged { t: now, what });
        }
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
        if self.link.target().is_none() {
            // Said once the link is latched (a ground station hears the vehicle's system then).
            self.early_status.push((severity, text.to_string()));
            return;
        }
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
        self.uwb.connected(now);
        self.flush_serial(now);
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
            self.uwb.disconnected();
        }
    }

    /// Hand on what the DWM1001 session wants written, then what it decoded: unusable input
    /// to the record, then each location to fusion.
    fn flush_serial(&mut self, now: f64) {
        while let Some(b) = self.uwb.poll_transmit() {
            self.out.push_back(Output::Serial(b));
        }
        let mut frames = Vec::new();
        while let Some(ev) = self.uwb.poll_event() {
            match ev {
                SessionEvent::Location(f) => frames.push(f),
                SessionEvent::Unusable(what) => self.record(Record::SerialInput { t: now, what }),
            }
        }
        for f in frames {
            self.handle_location(now, &f);
        }
    }

    /// Bytes read from the serial port at `now`.
    pub fn handle_serial(&mut self, now: f64, data: &[u8]) {
        self.now = now;
        self.uwb.handle_bytes(now, data);
        self.flush_serial(now);
    }

    /// One location update from the DWM1001.
    fn handle_location(&mut self, now: f64, f: &LocationFrame) {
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
            ranges: samples
                .iter()
                .map(|r| (ShortAddr(r.id), r.range_m))
                .collect(),
        });
        let height = match self.link.height_m() {
            Some(h) => h,
            None => {
                if !self.height_default_warned {
                    self.height_default_warned = true;
                    self.record(Record::HeightAssumed {
                        t: now,
                        height_m: self.cfg.mission.altitude_m,
                    });
                }
                if self.link.flying() {
                    self.cfg.mission.altitude_m
                } else {
                    0.0
                }
            }
        };
        let velocity = self.link.velocity_ned(now, VELOCITY_MAX_AGE_S);
        self.mission
            .set_velocity(velocity.map(|v| self.ned.map_vector(v)));
        let steering = self.link.flying() && !self.fs.in_control();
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
                    map_pdop: Some(map_pdop),
                    anchors: fx.used.len(),
                    rejected: fx.rejected.len(),
                });
                self.send_vision(now, p, &fx.fix.covariance);
                let good = map_pdop <= self.cfg_pdop_max();
                if self.fs.on_fix(now, p, good, self.link.flying()) {
                    self.begin_failsafe(now, FailsafeKind::PdopHigh);
                }
                if self.fs.step_return(p) {
                    self.ended = true;
                }
                self.drain_failsafes(now);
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
        let msg = vision_message(
            self.cfg.mavlink.vision_message,
            (now * 1e6) as u64,
            ned,
            c,
            self.vision_resets,
        );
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
                    if let mavlink::dialects::common::MavMessage::MISSION_CURRENT(m) = &f.msg {
                        if f.header.system_id == u32::from(self.cfg.mavlink.system_id) {
                            self.watch_mission(now, m);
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
                self.fs.battery(*percent);
                self.drain_failsafes(now);
                return;
            }
            LinkEvent::CommandDone {
                purpose: Purpose::Drop { id },
                accepted,
                detail,
            } => {
                let (id, ok) = (*id, *accepted);
                if !ok {
                    self.record(Record::DropFailed {
                        t: now,
                        id: ShortAddr(id),
                        detail: detail.clone(),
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
            LinkEvent::Latched { .. } => {
                for (sev, text) in std::mem::take(&mut self.early_status) {
                    self.status(sev, &text);
                }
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
            LinkEvent::PhaseChanged {
                from: Phase::Paused { .. },
                to: Phase::Flying,
            } => {
                let text = format!(
                    "ganpd resumed: {} from q_{}",
                    self.mission.state().name(),
                    self.mission.last_reached()
                );
                self.status(MavSeverity::MAV_SEVERITY_NOTICE, &text);
            }
            _ => {}
        }
        self.record(Record::Link {
            t: now,
            what: format!("{e:?}"),
            event: Some(e),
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
                Some(p.manoeuvre.kind),
                Some(p.predicted_max_pdop),
                Some(p.horizon_end),
                Some(p.stats.clone()),
            ),
            PlanOutcome::Infeasible { stats, .. } | PlanOutcome::Deferred { stats, .. } => {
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
                        planner: req.planner.name().into(),
                        path_points: req.path.len(),
                        request: req.clone(),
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
            E::Dropped {
                id,
                estimate,
                provisional,
                ..
            } => Some((
                MavSeverity::MAV_SEVERITY_INFO,
                if *provisional {
                    format!(
                        "ganpd: dropped at {:.2},{:.2}; learning its id",
                        estimate[0], estimate[1]
                    )
                } else {
                    format!(
                        "ganpd: anchor {id} dropped at {:.2},{:.2}",
                        estimate[0], estimate[1]
                    )
                },
            )),
            E::AnchorBound {
                drop, id, estimate, ..
            } => Some((
                MavSeverity::MAV_SEVERITY_NOTICE,
                format!(
                    "ganpd: anchor {id} = drop {drop} at {:.2},{:.2}",
                    estimate[0], estimate[1]
                ),
            )),
            E::AnchorRebound {
                drop, listed, id, ..
            } => Some((
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("ganpd: drop {drop} is {id}, not listed {listed}"),
            )),
            E::BindingAmbiguous { drop, ids, .. } => Some((
                MavSeverity::MAV_SEVERITY_WARNING,
                format!(
                    "ganpd: drop {drop}: {} new at once; none bound",
                    ids.iter()
                        .map(ToString::to_string)
                        .collect::<Vec<_>>()
                        .join(" ")
                ),
            )),
            E::AnchorNotHeard { drop, listed, .. } => Some((
                MavSeverity::MAV_SEVERITY_WARNING,
                match listed {
                    Some(id) => format!("ganpd: listed anchor {id} (drop {drop}) not heard"),
                    None => format!("ganpd: drop {drop} not heard; not used"),
                },
            )),
            E::UnknownAnchor { id, .. } => Some((
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("ganpd: unknown anchor {id} ignored"),
            )),
            E::DropLost { id, .. } => Some((
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("ganpd: anchor {id} lost; replanning"),
            )),
            E::OffsetCorrected { id, delta, .. } => Some((
                MavSeverity::MAV_SEVERITY_INFO,
                format!("ganpd: anchor {id} offset {:.2},{:.2}", delta[0], delta[1]),
            )),
            E::BudgetShortfall {
                needed,
                carried,
                left,
                ..
            } => Some((
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("ganpd: spares short: ~{needed} needed, {carried} carried, {left} left"),
            )),
            E::Rehearsed { flown, runs, .. } => Some((
                MavSeverity::MAV_SEVERITY_INFO,
                format!(
                    "ganpd: flying {flown}; rehearsed {}",
                    runs.iter()
                        .map(|r| format!(
                            "{} {}{}",
                            r.planner,
                            r.anchors,
                            if r.completed { "" } else { " (incomplete)" }
                        ))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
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
            self.lost.push(id.0);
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
        if self.fs.is_active(kind) || self.ended {
            return;
        }
        let retreat = if kind == FailsafeKind::PdopHigh {
            self.retreat_point()
        } else {
            None
        };
        let hold = retreat
            .or(self.fs.last_good())
            .or_else(|| self.mission.fix().map(|f| f.fix.position))
            .unwrap_or_else(|| self.mission.path()[0]);
        self.fs.begin(now, kind, hold);
        self.drain_failsafes(now);
    }

    /// Where a PdopHigh hold goes: the latest point flown (the last good fix, then the track
    /// back, 1 m apart) whose PDoP in today's map is within the path limit when the planner's
    /// range margin is applied. The last good fix alone is often at the edge (the PDoP crossed
    /// p^m just after it), and a hold there keeps losing the 4th anchor to the hover's noise.
    fn retreat_point(&self) -> Option<Vec2> {
        let lim = self.mission.limits();
        let anchors = self.mission.map().positions();
        self.fs
            .retreat_candidates()
            .find(|&q| lim.pdop(&anchors, q) <= lim.path_limit())
    }

    /// Carry out what the failsafes want: records, STATUSTEXT, landings.
    fn drain_failsafes(&mut self, now: f64) {
        while let Some(o) = self.fs.poll_output() {
            match o {
                FailsafeOutput::Event {
                    event,
                    what,
                    status,
                } => {
                    self.record(Record::Failsafe {
                        t: now,
                        what,
                        event: Some(event),
                    });
                    if let Some((sev, text)) = status {
                        let sev = match sev {
                            Severity::Notice => MavSeverity::MAV_SEVERITY_NOTICE,
                            Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
                            Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
                        };
                        self.status(sev, &text);
                    }
                }
                FailsafeOutput::Land => self.link.land(now),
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
                self.record(Record::Airborne {
                    t: now,
                    height_m: target,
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
        let Some(p) = self.fs.last_good() else { return };
        self.became_anchor = true;
        let mm = |v: f64| (v * 1000.0).round() as i32;
        let pos = [mm(p.x), mm(p.y), 0];
        // No more polling (TLV): the module is about to reset into anchor mode.
        self.uwb.become_anchor(pos);
        self.flush_serial(now);
        let id = self.cfg.serial.tag_id;
        if let Some(i) = id {
            self.mission.add_surveyed(i.0, p, 0.0);
            self.added.push(i.0);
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
        t = t.min(self.uwb.poll_timeout());
        t = t.min(self.refine_due.unwrap_or(f64::INFINITY));
        t.min(self.fs.poll_timeout(self.last_fix_t))
    }

    /// Advance every timer to `now`.
    pub fn handle_timeout(&mut self, now: f64) {
        self.now = now;
        // Serial session.
        self.uwb.handle_timeout(now);
        self.flush_serial(now);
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
                let p = self
                    .fs
                    .last_good()
                    .unwrap_or_else(|| self.mission.path()[0]);
                let h0 = self.link.height_m().unwrap_or(0.0).max(0.0);
                self.takeoff_from = Some((p, since, h0));
            }
            self.step_takeoff(now);
        }
        // UWB failsafe.
        if self
            .fs
            .uwb_lost_due(now, self.last_fix_t, self.link.flying())
        {
            self.begin_failsafe(now, FailsafeKind::UwbLost);
        }
        self.fs.handle_timeout(now);
        self.drain_failsafes(now);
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
                    .fs
                    .last_good()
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
                    .fs
                    .last_good()
                    .or_else(|| self.mission.fix().map(|f| f.fix.position))?;
                Some((p, self.link.height_m().unwrap_or(alt)))
            }
            Phase::Flying => {
                if self.fs.in_control() {
                    return self.fs.target().map(|q| (q, alt));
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
        let state = if self.fs.active().is_some() {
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
        let code = f64::from(self.mission.state().code());
        for (name, v) in [("PDOP", pdop), ("ANCHORS", dropped as f64), ("STATE", code)] {
            let m = Autopilot::named_value(ms, name, v);
            self.send(&m);
        }
    }

    fn persist_if_changed(&mut self) {
        self.persist(false);
    }

    /// Snapshot and `anchors` record of what changed; `force`: refinements too, at once.
    fn persist(&mut self, force: bool) {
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
                id: ShortAddr(a.id),
                x: a.position.x,
                y: a.position.y,
                source: match &a.dropped {
                    None => AnchorSource::Surveyed,
                    Some(d) if matches!(d.status, OffsetStatus::Corrected { .. }) => {
                        AnchorSource::Corrected
                    }
                    Some(d) if d.status == OffsetStatus::Joint => AnchorSource::Joint,
                    Some(_) => AnchorSource::Dropped,
                },
                cov: a
                    .dropped
                    .as_ref()
                    .and_then(|d| d.map_covariance)
                    .map(|c| [c[(0, 0)], c[(0, 1)], c[(1, 1)]]),
            })
            .collect();
        let now = self.now;
        // Whether a change goes out now: anything but a refinement at once, a refinement a
        // second after the last one of its kind; otherwise when it falls due.
        let goes_now =
            |refine: bool, last_t: f64| !refine || force || now >= last_t + REFINE_PERSIST_S;
        let mut due: Option<f64> = None;
        if rows != self.last_anchor_rows {
            let refine = rows.len() == self.last_anchor_rows.len()
                && rows
                    .iter()
                    .zip(&self.last_anchor_rows)
                    .all(|(a, b)| a.id == b.id && a.source == b.source);
            if goes_now(refine, self.last_rows_t) {
                self.last_anchor_rows = rows.clone();
                self.last_rows_t = now;
                self.record(Record::Anchors {
                    t: now,
                    anchors: rows,
                });
            } else {
                due = Some(self.last_rows_t + REFINE_PERSIST_S);
            }
        }
        if self.last_snapshot.as_ref() != Some(&snap) {
            let refine = self
                .last_snapshot
                .as_ref()
                .is_some_and(|l| l.differs_only_in_estimates(&snap));
            if goes_now(refine, self.last_persist_t) {
                self.last_snapshot = Some(snap.clone());
                self.last_persist_t = now;
                self.out.push_back(Output::Persist(Box::new(snap)));
            } else {
                let d = self.last_persist_t + REFINE_PERSIST_S;
                due = Some(due.map_or(d, |x| x.min(d)));
            }
        }
        self.refine_due = due;
    }

    /// Write out whatever refinement is held back (the daemon is stopping).
    pub fn flush_state(&mut self) {
        self.persist(true);
    }
}
