//! The link to the autopilot, without I/O: who the autopilot is, what mode it is in, the
//! commands in flight and their acknowledgements, and the flight phase (bring-up, flying,
//! landing, paused).
//!
//! Inputs are [`Autopilot::handle_frame`] and [`Autopilot::handle_timeout`] with the time in
//! seconds; outputs are pulled with [`Autopilot::poll_output`]: messages to send and events for
//! the daemon core. The setpoint stream itself is the core's (it owns the target); this module
//! only says whether setpoints should flow ([`Autopilot::streaming`]) and builds them.
//!
//! Rules kept here, from the autopilots' documentation:
//! - latch onto the first autopilot heartbeat of the configured system id (component 1, or any
//!   component whose `autopilot` field is not INVALID); only its messages (and a configured
//!   GCS's) are acted on;
//! - one command in flight; no COMMAND_ACK within the timeout resends with `confirmation`
//!   incremented, IN_PROGRESS waits longer, any rejection is reported once and not retried;
//! - PX4: the setpoint stream runs for `offboard_lead_s` before OFFBOARD is requested; take-off
//!   is a ramped setpoint. ArduPilot: GUIDED, arm, MAV_CMD_NAV_TAKEOFF;
//! - the mode is never re-requested after the autopilot left OFFBOARD/GUIDED on its own: the
//!   link pauses and resumes only when the vehicle is back in that mode (the operator's call).

use crate::math::geometry::Vec2;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// PX4 custom main mode OFFBOARD.
pub const PX4_MAIN_MODE_OFFBOARD: u32 = 6;
/// ArduPilot Copter GUIDED.
pub const ARDUPILOT_MODE_GUIDED: u32 = 4;

/// Which autopilot firmware the daemon talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Flavour {
    /// PX4: OFFBOARD (custom main mode 6), setpoints streaming before the switch.
    Px4,
    /// ArduPilot Copter: GUIDED (mode 4), NAV_TAKEOFF.
    Ardupilot,
}

/// The release mechanism of the anchor payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DropMechanism {
    /// MAV_CMD_DO_GRIPPER (211), release.
    Gripper,
    /// MAV_CMD_DO_SET_SERVO (183) to the release PWM.
    Servo,
    /// MAV_CMD_DO_SET_ACTUATOR (187) to the release value.
    Actuator,
}

/// How the anchor payload is released (config section `[drop]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DropSettings {
    /// Release mechanism.
    pub mechanism: DropMechanism,
    /// Gripper instance (MAV_CMD_DO_GRIPPER param1).
    pub gripper_instance: u8,
    /// Servo output number and release PWM, microseconds.
    pub servo_number: u8,
    pub servo_release_pwm: u16,
    /// Actuator index (1..=6) and release value (-1..=1).
    pub actuator_index: u8,
    pub actuator_release_value: f64,
}

/// Link settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkSettings {
    /// Autopilot firmware.
    pub flavour: Flavour,
    /// The vehicle's system id (ours too).
    pub system_id: u8,
    /// Our component id (191).
    pub component_id: u8,
    /// A GCS whose commands are also accepted, if any.
    pub gcs_system_id: Option<u8>,
    /// Heartbeat silence after which the autopilot counts as lost, seconds.
    pub heartbeat_timeout_s: f64,
    /// Sends of a command before it fails for want of an ACK.
    pub command_retries: u32,
    /// Wait for an ACK, seconds.
    pub command_timeout_s: f64,
    /// PX4: setpoints stream this long before OFFBOARD is requested, seconds.
    pub offboard_lead_s: f64,
    /// Request the mode, arm and take off by ourselves (`true`), or wait for the operator to
    /// put the vehicle in OFFBOARD/GUIDED and arm it (`false`).
    pub auto_start: bool,
    /// Take-off height above the anchors' plane, metres.
    pub takeoff_height_m: f64,
    /// Drop mechanism and its parameters.
    pub drop: DropSettings,
    /// ArduPilot: the EKF origin to set on latching (latitude, longitude degrees, altitude
    /// metres AMSL).
    pub ekf_origin: Option<[f64; 3]>,
}

/// Where the flight stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "phase", rename_all = "snake_case")]
pub enum Phase {
    /// No autopilot heard yet.
    NoAutopilot,
    /// Latched, waiting for the core to start (a fix and a mission).
    Standby,
    /// Setpoints streaming ahead of the mode switch (PX4), or waiting for the operator.
    Lead { since: f64 },
    /// Mode requested.
    SettingMode,
    /// Arming.
    Arming,
    /// Taking off (PX4: ramping the setpoint; ArduPilot: NAV_TAKEOFF sent).
    TakingOff { since: f64 },
    /// In the air under our setpoints.
    Flying,
    /// NAV_LAND sent; waiting for touchdown.
    Landing,
    /// On the ground after our landing, disarmed or landed.
    Landed,
    /// Not commanding: the reason says why; resumes when the vehicle is back in our mode.
    Paused { reason: String },
}

/// What a command was for.
#[derive(Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "purpose", rename_all = "snake_case")]
pub enum Purpose {
    /// Mode switch to OFFBOARD/GUIDED.
    SetMode,
    /// Arm.
    Arm,
    /// ArduPilot take-off.
    Takeoff,
    /// Land.
    Land,
    /// Release of anchor `id`.
    Drop { id: u16 },
}

/// As derived, but the anchor's short address in the hex the DWM1001 and the logs use
/// (`Drop { id: D001 }`, not `Drop { id: 53249 }`).
impl std::fmt::Debug for Purpose {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Purpose::SetMode => f.write_str("SetMode"),
            Purpose::Arm => f.write_str("Arm"),
            Purpose::Takeoff => f.write_str("Takeoff"),
            Purpose::Land => f.write_str("Land"),
            Purpose::Drop { id } => {
                write!(f, "Drop {{ id: {} }}", crate::addr::ShortAddr(*id))
            }
        }
    }
}

/// Something the core must know (recorded as the `event` of a `link` record).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum LinkEvent {
    /// Latched onto the autopilot.
    Latched { system_id: u8, component_id: u8 },
    /// The autopilot's heartbeat stopped.
    HeartbeatLost,
    /// The heartbeat is back.
    HeartbeatBack,
    /// A command finished: accepted or not, with the reason.
    CommandDone {
        purpose: Purpose,
        accepted: bool,
        detail: String,
    },
    /// The phase changed.
    PhaseChanged { from: Phase, to: Phase },
    /// The vehicle's height above the anchors' plane (from LOCAL_POSITION_NED or
    /// DISTANCE_SENSOR), metres.
    Height { height_m: f64 },
    /// Battery remaining, percent.
    Battery { percent: f64 },
}

/// An output.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkOutput {
    /// A message to send with our header (boxed: a MavMessage is large).
    Send(Box<MavMessage>),
    /// An event for the core.
    Event(LinkEvent),
}

#[derive(Debug, Clone)]
struct InFlight {
    purpose: Purpose,
    cmd: COMMAND_LONG_DATA,
    sends: u32,
    deadline: f64,
}

/// The autopilot link state machine.
#[derive(Debug)]
pub struct Autopilot {
    s: LinkSettings,
    phase: Phase,
    target: Option<(u8, u8)>,
    last_heartbeat: f64,
    lost: bool,
    custom_mode: u32,
    armed: bool,
    landed_state: Option<MavLandedState>,
    in_flight: Option<InFlight>,
    queue: VecDeque<(Purpose, COMMAND_LONG_DATA)>,
    out: VecDeque<LinkOutput>,
    plane_down_m: f64,
    height_m: Option<f64>,
    /// The last LOCAL_POSITION_NED velocity (north, east), m/s, with its arrival time.
    velocity_ned: Option<(f64, Vec2)>,
    was_in_our_mode: bool,
    mode_retried: bool,
}

impl Autopilot {
    /// A link with settings `s`; `plane_down_m` is the anchors' plane in local NED.
    pub fn new(s: LinkSettings, plane_down_m: f64) -> Self {
        Self {
            s,
            phase: Phase::NoAutopilot,
            target: None,
            last_heartbeat: f64::NEG_INFINITY,
            lost: false,
            custom_mode: 0,
            armed: false,
            landed_state: None,
            in_flight: None,
            queue: VecDeque::new(),
            out: VecDeque::new(),
            plane_down_m,
            height_m: None,
            velocity_ned: None,
            was_in_our_mode: false,
            mode_retried: false,
        }
    }

    /// The settings.
    pub fn settings(&self) -> &LinkSettings {
        &self.s
    }

    /// The current phase.
    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    /// The latched autopilot (system, component).
    pub fn target(&self) -> Option<(u8, u8)> {
        self.target
    }

    /// Armed, per the last heartbeat.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The vehicle's height above the anchors' plane, if reported.
    pub fn height_m(&self) -> Option<f64> {
        self.height_m
    }

    /// The vehicle's horizontal velocity in local NED (north, east), m/s, from its EKF, when
    /// the last LOCAL_POSITION_NED arrived at most `max_age_s` before `now`.
    pub fn velocity_ned(&self, now: f64, max_age_s: f64) -> Option<Vec2> {
        self.velocity_ned
            .filter(|(t, v)| now - t <= max_age_s && v.x.is_finite() && v.y.is_finite())
            .map(|(_, v)| v)
    }

    /// True while the autopilot is in OFFBOARD (PX4) or GUIDED (ArduPilot).
    pub fn in_our_mode(&self) -> bool {
        match self.s.flavour {
            Flavour::Px4 => (self.custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD,
            Flavour::Ardupilot => self.custom_mode == ARDUPILOT_MODE_GUIDED,
        }
    }

    /// Should setpoints flow now? (Whenever an autopilot is latched and alive, except on the
    /// ground after landing: PX4 needs the stream before OFFBOARD and to stay in it.)
    pub fn streaming(&self) -> bool {
        self.target.is_some() && !self.lost && !matches!(self.phase, Phase::Landed)
    }

    /// Are our setpoints steering the vehicle (the mission may advance)?
    pub fn flying(&self) -> bool {
        matches!(self.phase, Phase::Flying) && !self.lost
    }

    /// Take the next output.
    pub fn poll_output(&mut self) -> Option<LinkOutput> {
        self.out.pop_front()
    }

    fn event(&mut self, e: LinkEvent) {
        self.out.push_back(LinkOutput::Event(e));
    }

    fn set_phase(&mut self, to: Phase) {
        if to != self.phase {
            let from = std::mem::replace(&mut self.phase, to.clone());
            self.event(LinkEvent::PhaseChanged { from, to });
        }
    }

    /// Is a message from `h` one we act on?
    fn trusted(&self, h: &MavHeader) -> bool {
        let sys = h.system_id as u8;
        match self.target {
            Some((ts, tc)) => {
                (sys == ts && h.component_id == tc) || Some(sys) == self.s.gcs_system_id
            }
            None => false,
        }
    }

    /// A received message at `now`.
    pub fn handle_frame(&mut self, now: f64, h: &MavHeader, msg: &MavMessage) {
        if let MavMessage::HEARTBEAT(hb) = msg {
            self.handle_heartbeat(now, h, hb);
            return;
        }
        // TIMESYNC requests are answered for whoever asks on our system.
        if let MavMessage::TIMESYNC(ts) = msg {
            if ts.tc1 == 0 && h.system_id as u8 == self.s.system_id {
                let reply = TIMESYNC_DATA {
                    tc1: (now * 1e9) as i64,
                    ts1: ts.ts1,
                    target_system: h.system_id as u8,
                    target_component: h.component_id,
                };
                self.out
                    .push_back(LinkOutput::Send(Box::new(MavMessage::TIMESYNC(reply))));
            }
            return;
        }
        if !self.trusted(h) {
            return;
        }
        match msg {
            MavMessage::COMMAND_ACK(ack) => self.handle_ack(now, ack),
            MavMessage::LOCAL_POSITION_NED(p) => {
                let height = self.plane_down_m - f64::from(p.z);
                self.height_m = Some(height);
                self.velocity_ned = Some((now, Vec2::new(f64::from(p.vx), f64::from(p.vy))));
                self.event(LinkEvent::Height { height_m: height });
            }
            MavMessage::DISTANCE_SENSOR(d)
                if d.orientation == MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270 =>
            {
                // A downward range finder: centimetres above the floor, taken as the plane.
                let height = f64::from(d.current_distance) / 100.0;
                self.height_m = Some(height);
                self.event(LinkEvent::Height { height_m: height });
            }
            MavMessage::EXTENDED_SYS_STATE(e) => {
                self.landed_state = Some(e.landed_state);
                if self.phase == Phase::Landing
                    && e.landed_state == MavLandedState::MAV_LANDED_STATE_ON_GROUND
                {
                    self.set_phase(Phase::Landed);
                }
            }
            MavMessage::SYS_STATUS(s) if s.battery_remaining >= 0 => {
                self.event(LinkEvent::Battery {
                    percent: f64::from(s.battery_remaining),
                });
            }
            _ => {}
        }
    }

    fn handle_heartbeat(&mut self, now: f64, h: &MavHeader, hb: &HEARTBEAT_DATA) {
        let sys = h.system_id as u8;
        let is_autopilot = hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
            && hb.mavtype != MavType::MAV_TYPE_GCS
            && hb.mavtype != MavType::MAV_TYPE_ONBOARD_CONTROLLER;
        if self.target.is_none() {
            if !is_autopilot || sys != self.s.system_id {
                return;
            }
            self.target = Some((sys, h.component_id));
            self.event(LinkEvent::Latched {
                system_id: sys,
                component_id: h.component_id,
            });
            if let (Flavour::Ardupilot, Some(o)) = (self.s.flavour, self.s.ekf_origin) {
                // EKF3 on external navigation needs an origin before it can arm in GUIDED.
                // The message is deprecated in favour of MAV_CMD_DO_SET_GLOBAL_ORIGIN (2025),
                // which released ArduPilot versions do not all accept yet.
                #[allow(deprecated)]
                let m = MavMessage::SET_GPS_GLOBAL_ORIGIN(SET_GPS_GLOBAL_ORIGIN_DATA {
                    latitude: (o[0] * 1e7).round() as i32,
                    longitude: (o[1] * 1e7).round() as i32,
                    altitude: (o[2] * 1e3).round() as i32,
                    target_system: sys,
                    time_usec: 0,
                });
                self.out.push_back(LinkOutput::Send(Box::new(m)));
            }
            self.set_phase(Phase::Standby);
        }
        if self.target != Some((sys, h.component_id)) {
            return;
        }
        self.last_heartbeat = now;
        if self.lost {
            self.lost = false;
            self.event(LinkEvent::HeartbeatBack);
        }
        self.custom_mode = hb.custom_mode;
        self.armed = hb
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
        let ours = self.in_our_mode();
        match self.phase.clone() {
            Phase::Flying | Phase::TakingOff { .. } if !ours => {
                self.set_phase(Phase::Paused {
                    reason: "the autopilot left the offboard/guided mode".into(),
                });
            }
            Phase::Paused { .. } if ours && self.armed => {
                // The operator (or the autopilot after a link loss) put it back in our mode.
                self.set_phase(Phase::Flying);
            }
            Phase::Lead { .. } if !self.s.auto_start && ours && self.armed => {
                self.operator_handed_over(now);
            }
            Phase::Landing if !self.armed => self.set_phase(Phase::Landed),
            _ => {}
        }
        self.was_in_our_mode = ours;
    }

    fn handle_ack(&mut self, now: f64, ack: &COMMAND_ACK_DATA) {
        let Some(f) = self.in_flight.as_mut() else {
            return;
        };
        if ack.command != f.cmd.command {
            return;
        }
        // Extension targets: 0 from autopilots that do not fill them.
        if (ack.target_system != 0 && ack.target_system != self.s.system_id)
            || (ack.target_component != 0 && ack.target_component != self.s.component_id)
        {
            return;
        }
        if ack.result == MavResult::MAV_RESULT_IN_PROGRESS {
            f.deadline = now + 3.0 * self.s.command_timeout_s;
            return;
        }
        let f = self.in_flight.take().expect("checked above");
        let accepted = ack.result == MavResult::MAV_RESULT_ACCEPTED;
        let detail = format!("{:?}", ack.result);
        let retry = ack.result == MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        self.command_done(now, f.purpose, accepted, retry, detail);
    }

    /// A command finished: `accepted`, or refused (`temporarily`: the autopilot said it may
    /// accept it later), with the reason as text for the record.
    fn command_done(
        &mut self,
        now: f64,
        purpose: Purpose,
        accepted: bool,
        temporarily: bool,
        detail: String,
    ) {
        self.event(LinkEvent::CommandDone {
            purpose,
            accepted,
            detail: detail.clone(),
        });
        match (purpose, accepted) {
            (Purpose::SetMode, true) => {
                self.set_phase(Phase::Arming);
                self.arm();
            }
            (Purpose::Arm, true) => {
                self.set_phase(Phase::TakingOff { since: now });
                if self.s.flavour == Flavour::Ardupilot {
                    self.takeoff();
                }
            }
            (Purpose::SetMode, false) if temporarily && !self.mode_retried => {
                // "Temporarily": PX4 says so when the stream has not run long enough. One more
                // lead period, once; a second refusal stands.
                self.mode_retried = true;
                self.set_phase(Phase::Lead { since: now });
            }
            (Purpose::SetMode | Purpose::Arm | Purpose::Takeoff, false) => {
                self.set_phase(Phase::Paused {
                    reason: format!("{purpose:?} refused: {detail}"),
                });
            }
            _ => {}
        }
        self.send_next(now);
    }

    fn command(&mut self, purpose: Purpose, command: MavCmd, p: [f32; 7]) {
        let (ts, tc) = self.target.unwrap_or((self.s.system_id, 1));
        let cmd = COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: ts,
            target_component: tc,
            confirmation: 0,
        };
        self.queue.push_back((purpose, cmd));
    }

    fn send_next(&mut self, now: f64) {
        if self.in_flight.is_some() {
            return;
        }
        if let Some((purpose, cmd)) = self.queue.pop_front() {
            self.out
                .push_back(LinkOutput::Send(Box::new(MavMessage::COMMAND_LONG(
                    cmd.clone(),
                ))));
            self.in_flight = Some(InFlight {
                purpose,
                cmd,
                sends: 1,
                deadline: now + self.s.command_timeout_s,
            });
        }
    }

    fn arm(&mut self) {
        self.command(
            Purpose::Arm,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
    }

    /// The core has a fix and a mission: bring the vehicle up (or wait for the operator).
    /// A vehicle already armed (a restart in flight, or a pilot flying it) is never switched
    /// by us: the operator hands it over by selecting OFFBOARD/GUIDED.
    pub fn start(&mut self, now: f64) {
        if self.phase == Phase::Standby {
            if self.armed {
                self.s.auto_start = false;
            }
            self.set_phase(Phase::Lead { since: now });
            if !self.s.auto_start && self.armed && self.in_our_mode() {
                self.operator_handed_over(now);
            }
        }
    }

    /// The operator armed the vehicle and selected OFFBOARD/GUIDED: take off. PX4 climbs on
    /// the core's ramped setpoint; ArduCopter does not leave the ground on a GUIDED setpoint,
    /// so on the ground it gets MAV_CMD_NAV_TAKEOFF (neither a mode nor an arm command: the
    /// operator's switch stays the only start). A vehicle the pilot already flew up needs none.
    fn operator_handed_over(&mut self, now: f64) {
        self.set_phase(Phase::TakingOff { since: now });
        let on_ground = match self.landed_state {
            Some(l) => l == MavLandedState::MAV_LANDED_STATE_ON_GROUND,
            None => self.height_m.is_some_and(|h| h < 0.3),
        };
        if self.s.flavour == Flavour::Ardupilot && on_ground {
            self.takeoff();
            self.send_next(now);
        }
    }

    fn takeoff(&mut self) {
        let h = self.s.takeoff_height_m as f32;
        self.command(
            Purpose::Takeoff,
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, h],
        );
    }

    /// The core's take-off ramp reached the flight height (PX4), or the vehicle reports it
    /// (ArduPilot): the mission may begin.
    pub fn airborne(&mut self) {
        if matches!(self.phase, Phase::TakingOff { .. }) {
            self.set_phase(Phase::Flying);
        }
    }

    /// Land where the vehicle is.
    pub fn land(&mut self, now: f64) {
        if matches!(self.phase, Phase::Landing | Phase::Landed) {
            return;
        }
        self.set_phase(Phase::Landing);
        self.command(
            Purpose::Land,
            MavCmd::MAV_CMD_NAV_LAND,
            [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN],
        );
        self.send_next(now);
    }

    /// Release anchor `id` with the configured mechanism.
    pub fn drop_anchor(&mut self, now: f64, id: u16) {
        let d = &self.s.drop;
        let (cmd, p) = match d.mechanism {
            DropMechanism::Gripper => (
                MavCmd::MAV_CMD_DO_GRIPPER,
                [f32::from(d.gripper_instance), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            DropMechanism::Servo => (
                MavCmd::MAV_CMD_DO_SET_SERVO,
                [
                    f32::from(d.servo_number),
                    f32::from(d.servo_release_pwm),
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                ],
            ),
            DropMechanism::Actuator => {
                // param1..6 are actuators 1..6; NaN leaves the others unchanged.
                let mut p = [f32::NAN; 7];
                p[6] = 0.0;
                p[usize::from(d.actuator_index.clamp(1, 6)) - 1] = d.actuator_release_value as f32;
                (MavCmd::MAV_CMD_DO_SET_ACTUATOR, p)
            }
        };
        self.command(Purpose::Drop { id }, cmd, p);
        self.send_next(now);
    }

    /// When [`Autopilot::handle_timeout`] is next due, seconds.
    pub fn poll_timeout(&self) -> f64 {
        let mut t = f64::INFINITY;
        if self.target.is_some() && !self.lost {
            t = t.min(self.last_heartbeat + self.s.heartbeat_timeout_s);
        }
        if let Some(f) = &self.in_flight {
            t = t.min(f.deadline);
        }
        if let Phase::Lead { since } = self.phase {
            if self.s.auto_start {
                t = t.min(since + self.s.offboard_lead_s);
            }
        }
        t
    }

    /// Advance the timers to `now`.
    pub fn handle_timeout(&mut self, now: f64) {
        if self.target.is_some()
            && !self.lost
            && now >= self.last_heartbeat + self.s.heartbeat_timeout_s
        {
            self.lost = true;
            self.event(LinkEvent::HeartbeatLost);
            if !matches!(self.phase, Phase::Landed | Phase::Standby) {
                self.set_phase(Phase::Paused {
                    reason: "autopilot heartbeat lost".into(),
                });
            }
            // Commands to a silent autopilot are abandoned, not queued up.
            if let Some(f) = self.in_flight.take() {
                self.command_done(now, f.purpose, false, false, "heartbeat lost".into());
            }
            self.queue.clear();
        }
        let resend = self.in_flight.as_ref().is_some_and(|f| now >= f.deadline);
        if resend {
            let f = self.in_flight.as_mut().expect("checked");
            if f.sends < self.s.command_retries.max(1) {
                f.sends += 1;
                f.cmd.confirmation = f.cmd.confirmation.wrapping_add(1);
                f.deadline = now + self.s.command_timeout_s;
                let m = MavMessage::COMMAND_LONG(f.cmd.clone());
                self.out.push_back(LinkOutput::Send(Box::new(m)));
            } else {
                let f = self.in_flight.take().expect("checked");
                let detail = format!("no COMMAND_ACK after {} sends", f.sends);
                self.command_done(now, f.purpose, false, false, detail);
            }
        }
        if let Phase::Lead { since } = self.phase {
            if self.s.auto_start && now >= since + self.s.offboard_lead_s && !self.lost {
                if self.in_our_mode() {
                    self.set_phase(Phase::Arming);
                    self.arm();
                } else {
                    self.set_phase(Phase::SettingMode);
                    let (main, sub) = match self.s.flavour {
                        Flavour::Px4 => (PX4_MAIN_MODE_OFFBOARD as f32, 0.0),
                        Flavour::Ardupilot => (ARDUPILOT_MODE_GUIDED as f32, 0.0),
                    };
                    self.command(
                        Purpose::SetMode,
                        MavCmd::MAV_CMD_DO_SET_MODE,
                        [1.0, main, sub, 0.0, 0.0, 0.0, 0.0],
                    );
                }
                self.send_next(now);
            }
        }
    }

    /// Our HEARTBEAT: an onboard controller with the vehicle's system id.
    pub fn heartbeat(&self, state: MavState) -> MavMessage {
        companion_heartbeat(state)
    }

    /// A position setpoint in local NED (metres), position-only type mask, with yaw.
    pub fn setpoint(&self, time_boot_ms: u32, ned: [f64; 3], yaw: Option<f64>) -> MavMessage {
        let (ts, tc) = self.target.unwrap_or((self.s.system_id, 1));
        // Ignore velocity, acceleration and yaw rate; yaw too when not given.
        let mut mask = 0x0DF8u16;
        if yaw.is_some() {
            mask &= !0x0400;
        }
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms,
            x: ned[0] as f32,
            y: ned[1] as f32,
            z: ned[2] as f32,
            yaw: yaw.unwrap_or(0.0) as f32,
            type_mask: PositionTargetTypemask::from_bits_truncate(mask),
            target_system: ts,
            target_component: tc,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        })
    }

    /// STATUSTEXT messages for `text` (chunked beyond 50 characters).
    pub fn statustext(severity: MavSeverity, text: &str, id: u16) -> Vec<MavMessage> {
        let bytes = text.as_bytes();
        if bytes.len() <= 50 {
            return vec![MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: text.into(),
                id: 0,
                chunk_seq: 0,
            })];
        }
        bytes
            .chunks(50)
            .enumerate()
            .map(|(k, c)| {
                let mut a = [0u8; 50];
                a[..c.len()].copy_from_slice(c);
                MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                    severity,
                    text: a.into(),
                    id,
                    chunk_seq: k as u8,
                })
            })
            .collect()
    }

    /// NAMED_VALUE_FLOAT `name` = `value`.
    pub fn named_value(time_boot_ms: u32, name: &str, value: f64) -> MavMessage {
        MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
            time_boot_ms,
            value: value as f32,
            name: name.into(),
        })
    }
}

/// The companion's HEARTBEAT: an onboard controller, no autopilot of its own.
pub fn companion_heartbeat(state: MavState) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: state,
        mavlink_version: 3,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(flavour: Flavour, auto_start: bool) -> LinkSettings {
        LinkSettings {
            flavour,
            system_id: 1,
            component_id: 191,
            gcs_system_id: Some(255),
            heartbeat_timeout_s: 3.0,
            command_retries: 3,
            command_timeout_s: 1.0,
            offboard_lead_s: 1.0,
            auto_start,
            takeoff_height_m: 1.5,
            ekf_origin: Some([46.07, 11.12, 200.0]),
            drop: DropSettings {
                mechanism: DropMechanism::Gripper,
                gripper_instance: 1,
                servo_number: 9,
                servo_release_pwm: 1900,
                actuator_index: 1,
                actuator_release_value: 1.0,
            },
        }
    }

    fn hdr(sys: u8, comp: u8) -> MavHeader {
        MavHeader {
            system_id: sys.into(),
            component_id: comp,
            sequence: 0,
        }
    }

    fn hb(custom_mode: u32, armed: bool) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: if armed {
                MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                    | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            } else {
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            },
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn ack(cmd: MavCmd, result: MavResult) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: cmd,
            result,
            progress: 0,
            result_param2: 0,
            target_system: 1,
            target_component: 191,
        })
    }

    fn drain(a: &mut Autopilot) -> (Vec<MavMessage>, Vec<LinkEvent>) {
        let (mut m, mut e) = (vec![], vec![]);
        while let Some(o) = a.poll_output() {
            match o {
                LinkOutput::Send(x) => m.push(*x),
                LinkOutput::Event(x) => e.push(x),
            }
        }
        (m, e)
    }

    fn commands(m: &[MavMessage]) -> Vec<(MavCmd, u8)> {
        m.iter()
            .filter_map(|x| match x {
                MavMessage::COMMAND_LONG(c) => Some((c.command, c.confirmation)),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn the_ekf_velocity_is_kept_while_fresh() {
        let mut a = Autopilot::new(settings(Flavour::Px4, true), 0.0);
        a.handle_frame(0.0, &hdr(1, 1), &hb(0, false));
        assert_eq!(a.velocity_ned(0.0, 0.5), None);
        let lp = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            vx: 1.5,
            vy: -0.5,
            z: -1.0,
            ..Default::default()
        });
        a.handle_frame(1.0, &hdr(1, 1), &lp);
        assert_eq!(a.velocity_ned(1.2, 0.5), Some(Vec2::new(1.5, -0.5)));
        assert_eq!(a.velocity_ned(1.6, 0.5), None, "stale");
        // Another system's is not ours.
        let mut b = Autopilot::new(settings(Flavour::Px4, true), 0.0);
        b.handle_frame(0.0, &hdr(1, 1), &hb(0, false));
        b.handle_frame(1.0, &hdr(2, 1), &lp);
        assert_eq!(b.velocity_ned(1.0, 0.5), None);
    }

    #[test]
    fn a_drop_names_its_anchor_in_hex() {
        assert_eq!(
            format!("{:?}", Purpose::Drop { id: 0xD001 }),
            "Drop { id: D001 }"
        );
        assert_eq!(format!("{:?}", Purpose::SetMode), "SetMode");
    }

    #[test]
    fn px4_bring_up_waits_for_the_stream_then_offboard_then_arm() {
        let mut a = Autopilot::new(settings(Flavour::Px4, true), 0.0);
        // A GCS heartbeat is not an autopilot.
        let mut gcs = hb(0, false);
        if let MavMessage::HEARTBEAT(h) = &mut gcs {
            h.mavtype = MavType::MAV_TYPE_GCS;
            h.autopilot = MavAutopilot::MAV_AUTOPILOT_INVALID;
        }
        a.handle_frame(0.0, &hdr(255, 190), &gcs);
        assert_eq!(a.target(), None);
        a.handle_frame(0.0, &hdr(1, 1), &hb(0, false));
        assert_eq!(a.target(), Some((1, 1)));
        a.start(0.1);
        a.handle_timeout(0.5);
        assert!(
            commands(&drain(&mut a).0).is_empty(),
            "no mode request before the lead"
        );
        assert!(a.poll_timeout() <= 1.1 + 1e-9);
        a.handle_timeout(1.1);
        let (m, _) = drain(&mut a);
        assert_eq!(commands(&m), vec![(MavCmd::MAV_CMD_DO_SET_MODE, 0)]);
        let MavMessage::COMMAND_LONG(c) = &m[0] else {
            panic!("{m:?}")
        };
        assert_eq!((c.param1, c.param2), (1.0, 6.0));
        // No ACK: resent with confirmation 1.
        a.handle_timeout(2.1);
        assert_eq!(
            commands(&drain(&mut a).0),
            vec![(MavCmd::MAV_CMD_DO_SET_MODE, 1)]
        );
        a.handle_frame(2.2, &hdr(1, 1), &hb(6 << 16, false));
        a.handle_frame(
            2.2,
            &hdr(1, 1),
            &ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
        );
        let (m, _) = drain(&mut a);
        assert_eq!(
            commands(&m),
            vec![(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0)]
        );
        a.handle_frame(
            2.3,
            &hdr(1, 1),
            &ack(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
        );
        assert!(matches!(a.phase(), Phase::TakingOff { .. }));
        // PX4 takes off by the ramped setpoint: no NAV_TAKEOFF.
        assert!(commands(&drain(&mut a).0).is_empty());
        a.airborne();
        assert!(a.flying());
    }

    #[test]
    fn leaving_offboard_pauses_and_is_never_re_requested() {
        let mut a = Autopilot::new(settings(Flavour::Px4, true), 0.0);
        a.handle_frame(0.0, &hdr(1, 1), &hb(6 << 16, true));
        a.start(0.0);
        a.handle_timeout(1.0);
        a.handle_frame(
            1.1,
            &hdr(1, 1),
            &ack(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
        );
        a.airborne();
        drain(&mut a);
        // The autopilot switches to POSCTL (3) on its own.
        a.handle_frame(2.0, &hdr(1, 1), &hb(3 << 16, true));
        assert!(matches!(a.phase(), Phase::Paused { .. }));
        for k in 0..20 {
            let t = 2.0 + f64::from(k) * 0.5;
            a.handle_frame(t, &hdr(1, 1), &hb(3 << 16, true));
            a.handle_timeout(t);
        }
        assert!(commands(&drain(&mut a).0).is_empty(), "mode not fought for");
        assert!(
            a.streaming(),
            "hold setpoints keep flowing so the operator can switch back"
        );
        a.handle_frame(12.5, &hdr(1, 1), &hb(6 << 16, true));
        assert!(a.flying());
    }

    #[test]
    fn rejection_is_reported_once_and_not_retried() {
        let mut a = Autopilot::new(settings(Flavour::Ardupilot, true), 0.0);
        a.handle_frame(0.0, &hdr(1, 1), &hb(0, false));
        a.start(0.0);
        a.handle_timeout(1.0);
        let (m, _) = drain(&mut a);
        let mode = m.iter().find_map(|x| match x {
            MavMessage::COMMAND_LONG(c) => Some(c.param2),
            _ => None,
        });
        assert_eq!(mode, Some(4.0), "ArduPilot GUIDED");
        a.handle_frame(
            1.1,
            &hdr(1, 1),
            &ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_DENIED),
        );
        let (m, e) = drain(&mut a);
        assert!(commands(&m).is_empty());
        assert!(e.iter().any(|x| matches!(
            x,
            LinkEvent::CommandDone {
                accepted: false,
                ..
            }
        )));
        assert!(matches!(a.phase(), Phase::Paused { .. }));
        a.handle_timeout(5.0);
        assert!(commands(&drain(&mut a).0).is_empty());
    }

    #[test]
    fn temporarily_rejected_offboard_is_asked_once_more_after_another_lead() {
        let mut a = Autopilot::new(settings(Flavour::Px4, true), 0.0);
        a.handle_frame(0.0, &hdr(1, 1), &hb(0, false));
        a.start(0.0);
        a.handle_timeout(1.0);
        drain(&mut a);
        let rej = ack(
            MavCmd::MAV_CMD_DO_SET_MODE,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
        );
        a.handle_frame(1.1, &hdr(1, 1), &rej);
        assert!(matches!(a.phase(), Phase::Lead { .. }));
        a.handle_frame(1.5, &hdr(1, 1), &hb(0, false));
        a.handle_timeout(2.1);
        assert_eq!(
            commands(&drain(&mut a).0),
            vec![(MavCmd::MAV_CMD_DO_SET_MODE, 0)]
        );
        a.handle_frame(2.2, &hdr(1, 1), &rej);
        assert!(
            matches!(a.phase(), Phase::Paused { .. }),
            "a second refusal stands"
        );
        a.handle_timeout(4.0);
        assert!(commands(&drain(&mut a).0).is_empty());
    }

    #[test]
    fn ardupilot_takes_off_with_nav_takeoff_and_drops_are_acked() {
        let mut a = Autopilot::new(settings(Flavour::Ardupilot, true), 0.0);
        a.handle_frame(0.0, &hdr(1, 1), &hb(4, false));
        // The EKF origin goes out on latching.
        let (m, _) = drain(&mut a);
        #[allow(deprecated)]
        let origin_sent = matches!(&m[..], [MavMessage::SET_GPS_GLOBAL_ORIGIN(o)]
            if o.latitude == 460_700_000 && o.longitude == 111_200_000 && o.altitude == 200_000);
        assert!(origin_sent, "{m:?}");
        a.start(0.0);
        a.handle_timeout(1.0);
        let (m, _) = drain(&mut a);
        assert_eq!(
            commands(&m),
            vec![(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0)],
            "already GUIDED"
        );
        a.handle_frame(
            1.1,
            &hdr(1, 1),
            &ack(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED,
            ),
        );
        let (m, _) = drain(&mut a);
        assert_eq!(commands(&m), vec![(MavCmd::MAV_CMD_NAV_TAKEOFF, 0)]);
        let MavMessage::COMMAND_LONG(c) = &m[0] else {
            panic!("{m:?}")
        };
        assert_eq!(c.param7, 1.5);
        a.handle_frame(
            1.2,
            &hdr(1, 1),
            &ack(MavCmd::MAV_CMD_NAV_TAKEOFF, MavResult::MAV_RESULT_ACCEPTED),
        );
        a.airborne();
        drain(&mut a);
        a.drop_anchor(2.0, 0x1234);
        let (m, _) = drain(&mut a);
        assert_eq!(commands(&m), vec![(MavCmd::MAV_CMD_DO_GRIPPER, 0)]);
        // An ACK from another system is ignored; IN_PROGRESS waits longer.
        a.handle_frame(
            2.1,
            &hdr(7, 1),
            &ack(MavCmd::MAV_CMD_DO_GRIPPER, MavResult::MAV_RESULT_ACCEPTED),
        );
        a.handle_frame(
            2.1,
            &hdr(1, 1),
            &ack(
                MavCmd::MAV_CMD_DO_GRIPPER,
                MavResult::MAV_RESULT_IN_PROGRESS,
            ),
        );
        a.handle_frame(3.0, &hdr(1, 1), &hb(4, true));
        a.handle_timeout(3.5);
        assert!(commands(&drain(&mut a).0).is_empty());
        a.handle_frame(
            3.6,
            &hdr(1, 1),
            &ack(MavCmd::MAV_CMD_DO_GRIPPER, MavResult::MAV_RESULT_ACCEPTED),
        );
        let (_, e) = drain(&mut a);
        assert!(e.contains(&LinkEvent::CommandDone {
            purpose: Purpose::Drop { id: 0x1234 },
            accepted: true,
            detail: "MAV_RESULT_ACCEPTED".into()
        }));
    }

    #[test]
    fn heartbeat_loss_stops_commanding_and_timesync_is_answered() {
        let mut a = Autopilot::new(settings(Flavour::Px4, true), 0.0);
        a.handle_frame(0.0, &hdr(1, 1), &hb(6 << 16, true));
        a.drop_anchor(0.5, 1);
        drain(&mut a);
        a.handle_timeout(3.0);
        let (_, e) = drain(&mut a);
        assert!(e.contains(&LinkEvent::HeartbeatLost));
        assert!(e.iter().any(|x| matches!(
            x,
            LinkEvent::CommandDone {
                accepted: false,
                ..
            }
        )));
        assert!(!a.streaming());
        a.handle_frame(4.0, &hdr(1, 1), &hb(6 << 16, true));
        assert!(a.streaming());
        a.handle_frame(
            4.0,
            &hdr(1, 1),
            &MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1: 42,
                target_system: 0,
                target_component: 0,
            }),
        );
        let (m, _) = drain(&mut a);
        assert!(m.iter().any(
            |x| matches!(x, MavMessage::TIMESYNC(t) if t.ts1 == 42 && t.tc1 == 4_000_000_000)
        ));
    }

    #[test]
    fn statustext_chunks_and_setpoint_mask() {
        let long = "x".repeat(120);
        let v = Autopilot::statustext(MavSeverity::MAV_SEVERITY_INFO, &long, 9);
        assert_eq!(v.len(), 3);
        let a = Autopilot::new(settings(Flavour::Px4, true), 0.0);
        if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) = a.setpoint(0, [1.0, 2.0, -1.5], None)
        {
            assert_eq!(s.type_mask.bits(), 3576);
            assert_eq!(s.z, -1.5);
        } else {
            panic!("not a setpoint");
        }
    }
}
