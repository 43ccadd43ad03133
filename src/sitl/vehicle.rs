//! A scripted multicopter autopilot, without I/O: it takes MAVLink messages and time, flies
//! position setpoints with speed and acceleration limits (and optional wind), and produces the
//! messages a PX4 or ArduPilot Copter would, with their rules and rejections:
//!
//! - PX4: OFFBOARD (main mode 6) refused ("temporarily rejected") until setpoints have streamed
//!   for a second at more than 2 Hz; leaves OFFBOARD for POSCTL after `offboard_loss_s` without
//!   setpoints; disarms 10 s after arming without a take-off; NAV_LAND switches to AUTO.LAND.
//! - ArduPilot: GUIDED (4), NAV_TAKEOFF accepted only armed, landed and in GUIDED (a GUIDED
//!   vehicle on the ground ignores position targets until then); LAND (9).
//! - Releases (DO_GRIPPER, DO_SET_SERVO at a release PWM, DO_SET_ACTUATOR) drop the next anchor
//!   of the payload at the vehicle's true position.
//!
//! The truth is kept in the map frame; MAVLink positions go through the same [`NedFromMap`] the
//! daemon uses.

use crate::math::geometry::Vec2;
use crate::mav::autopilot::Flavour;
use crate::mav::frame::NedFromMap;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use std::collections::VecDeque;

/// Vehicle settings.
#[derive(Debug, Clone)]
pub struct VehicleConfig {
    /// Firmware flavour.
    pub flavour: Flavour,
    /// System id.
    pub system_id: u8,
    /// Horizontal speed limit, m/s.
    pub max_speed_m_s: f64,
    /// Vertical speed limit, m/s.
    pub max_climb_m_s: f64,
    /// Acceleration limit, m/s^2.
    pub max_accel_m_s2: f64,
    /// PX4 COM_OF_LOSS_T, seconds.
    pub offboard_loss_s: f64,
    /// Anchor short addresses in the payload, in release order.
    pub payload: Vec<u16>,
    /// Start position (map frame), on the ground.
    pub start: Vec2,
    /// Map-to-NED transform (as configured in the daemon).
    pub ned: NedFromMap,
    /// Flight time from full to empty battery, seconds.
    pub endurance_s: f64,
    /// Error of the EKF's heading, degrees (a compass bias): LOCAL_POSITION_NED's velocity and
    /// ATTITUDE's yaw are turned by it, as a real EKF's are by its yaw error.
    pub heading_error_deg: f64,
}

/// What the injected faults did at the vehicle: each counter is the proof that a fault of
/// that kind fired (a fault whose trigger never matches leaves its counter at 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct VehicleEvidence {
    /// OFFBOARD/GUIDED requests refused by `reject_mode`.
    pub modes_rejected: u64,
    /// Releases answered FAILED by `release_fails`.
    pub releases_failed: u64,
    /// Second modules released by `double_release`.
    pub extra_released: u64,
    /// Pilot takeovers of a vehicle in the air.
    pub takeovers: u64,
    /// Seconds in the air with wind blowing.
    pub wind_airborne_s: f64,
}

/// A released anchor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Released {
    /// Short address.
    pub id: u16,
    /// True position (map frame), metres.
    pub pos: Vec2,
    /// Time of release, seconds.
    pub t: f64,
}

/// The simulated vehicle.
#[derive(Debug)]
pub struct SimVehicle {
    c: VehicleConfig,
    /// True position: map x, y and height above the anchors' plane.
    pub pos: [f64; 3],
    vel: [f64; 3],
    integ: [f64; 2],
    /// Wind drift, map frame, m/s.
    pub wind: Vec2,
    armed: bool,
    armed_at: f64,
    custom_mode: u32,
    setpoint: Option<[f64; 3]>,
    last_setpoint: f64,
    stream_since: Option<f64>,
    recent: VecDeque<f64>,
    takeoff_to: Option<f64>,
    landing: bool,
    landed_since: Option<f64>,
    flown_time: f64,
    released: Vec<Released>,
    /// Vision estimates received: (t, the estimate, the true position), map frame.
    pub vision_samples: Vec<(f64, Vec2, Vec2)>,
    /// The EKF's error: the last external position minus the truth at its arrival. The
    /// autopilot flies its estimate, so the truth ends where estimate and setpoint meet.
    nav_error: Vec2,
    /// Setpoints received: their times.
    pub setpoint_times: Vec<f64>,
    /// Every change of the horizontal setpoint (time, map x, y).
    pub setpoint_changes: Vec<(f64, [f64; 2])>,
    /// When the scripted pilot handed the vehicle back to the companion.
    pub handback_times: Vec<f64>,
    /// The pilot has the vehicle (a takeover) until then: no handback before.
    pub pilot_until: f64,
    /// The parameters it answers PARAM_REQUEST_READ with: the README's settings.
    pub params: Vec<(String, f64, MavParamType)>,
    /// The mission it serves (MISSION_REQUEST_LIST / _INT), its id, and its geographic
    /// origin (GPS_GLOBAL_ORIGIN): [`SimVehicle::serve_mission`].
    pub mission: Vec<MISSION_ITEM_INT_DATA>,
    pub mission_id: u32,
    pub geo_origin: crate::mav::mission::Geo,
    /// The companion acknowledged a complete download.
    pub mission_acked: bool,
    /// NAMED_VALUE_FLOAT STATE from the companion, latest.
    pub companion_state: Option<crate::mission::State>,
    /// STATUSTEXT lines received.
    pub statustext: Vec<(f64, String)>,
    /// Refuse this many releases from now on (fault injection).
    pub fail_releases: u32,
    /// The next release drops this module too, at this east offset (fault injection).
    pub extra_release: Option<(u16, f64)>,
    fail_streak: u32,
    hold_at: Option<[f64; 3]>,
    /// Refuse the next OFFBOARD/GUIDED request (fault injection).
    pub reject_next_mode: bool,
    /// Every DO_SET_MODE request: (time, whether it was accepted).
    pub mode_requests: Vec<(f64, bool)>,
    /// What the injected faults did to this vehicle (the proof they fired).
    pub evidence: VehicleEvidence,
    out: VecDeque<MavMessage>,
    next_hb: f64,
    next_fast: f64,
    ever_flew: bool,
}

const PX4_POSCTL: u32 = 3 << 16;
const PX4_OFFBOARD: u32 = 6 << 16;
const PX4_AUTO_LAND: u32 = (4 << 16) | (6 << 24);
const AP_STABILIZE: u32 = 0;
const AP_GUIDED: u32 = 4;
const AP_LOITER: u32 = 5;

/// The parameters the README tells users to set, as a configured autopilot holds them.
fn readme_params(flavour: Flavour) -> Vec<(String, f64, MavParamType)> {
    let int = MavParamType::MAV_PARAM_TYPE_INT32;
    let real = MavParamType::MAV_PARAM_TYPE_REAL32;
    let p: &[(&str, f64, MavParamType)] = match flavour {
        Flavour::Px4 => &[
            ("EKF2_EV_CTRL", 1.0, int),
            ("EKF2_HGT_REF", 0.0, int),
            ("EKF2_GPS_CTRL", 0.0, int),
            ("EKF2_EV_DELAY", 100.0, real),
            ("COM_OF_LOSS_T", 1.0, real),
            ("COM_OBL_RC_ACT", 0.0, int),
            ("COM_RC_IN_MODE", 0.0, int),
        ],
        Flavour::Ardupilot => &[
            ("VISO_TYPE", 1.0, MavParamType::MAV_PARAM_TYPE_INT8),
            ("EK3_SRC1_POSXY", 6.0, MavParamType::MAV_PARAM_TYPE_INT8),
            ("EK3_SRC1_VELXY", 0.0, MavParamType::MAV_PARAM_TYPE_INT8),
            ("EK3_SRC1_POSZ", 1.0, MavParamType::MAV_PARAM_TYPE_INT8),
            ("GPS1_TYPE", 0.0, MavParamType::MAV_PARAM_TYPE_INT8),
            ("GUID_TIMEOUT", 3.0, real),
            ("FS_GCS_ENABLE", 0.0, MavParamType::MAV_PARAM_TYPE_INT8),
        ],
    };
    p.iter().map(|(n, v, t)| (n.to_string(), *v, *t)).collect()
}
const AP_LAND: u32 = 9;

impl SimVehicle {
    /// A disarmed vehicle on the ground at `c.start`.
    pub fn new(c: VehicleConfig) -> Self {
        let mode = match c.flavour {
            Flavour::Px4 => PX4_POSCTL,
            Flavour::Ardupilot => AP_STABILIZE,
        };
        Self {
            pos: [c.start.x, c.start.y, 0.0],
            vel: [0.0; 3],
            integ: [0.0; 2],
            wind: Vec2::zeros(),
            armed: false,
            armed_at: 0.0,
            custom_mode: mode,
            setpoint: None,
            last_setpoint: f64::NEG_INFINITY,
            stream_since: None,
            recent: VecDeque::new(),
            takeoff_to: None,
            landing: false,
            landed_since: Some(0.0),
            flown_time: 0.0,
            released: Vec::new(),
            vision_samples: Vec::new(),
            nav_error: Vec2::zeros(),
            setpoint_times: Vec::new(),
            setpoint_changes: Vec::new(),
            handback_times: Vec::new(),
            pilot_until: f64::NEG_INFINITY,
            params: readme_params(c.flavour),
            mission: Vec::new(),
            mission_id: 0,
            geo_origin: crate::mav::mission::Geo {
                lat_deg: 46.0667,
                lon_deg: 11.15,
                alt_m: 194.0,
            },
            mission_acked: false,
            companion_state: None,
            statustext: Vec::new(),
            fail_releases: 0,
            extra_release: None,
            fail_streak: 0,
            hold_at: None,
            reject_next_mode: false,
            mode_requests: Vec::new(),
            evidence: VehicleEvidence::default(),
            out: VecDeque::new(),
            next_hb: 0.0,
            next_fast: 0.0,
            ever_flew: false,
            c,
        }
    }

    /// Anchors released so far.
    pub fn released(&self) -> &[Released] {
        &self.released
    }

    /// Armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// On the ground.
    pub fn landed(&self) -> bool {
        self.pos[2] < 0.05
    }

    /// Landing (NAV_LAND accepted).
    pub fn landing(&self) -> bool {
        self.landing
    }

    /// Has been in the air.
    pub fn ever_flew(&self) -> bool {
        self.ever_flew
    }

    /// The autopilot's mode word (HEARTBEAT custom_mode).
    pub fn custom_mode(&self) -> u32 {
        self.custom_mode
    }

    /// The scripted operator selects OFFBOARD (PX4) or GUIDED (ArduPilot) on the RC, as a
    /// pilot hands the vehicle back to the companion.
    pub fn operator_selects_offboard(&mut self) {
        self.custom_mode = match self.c.flavour {
            Flavour::Px4 => PX4_OFFBOARD,
            Flavour::Ardupilot => AP_GUIDED,
        };
    }

    /// Serve `waypoints` (map frame) as the mission an operator uploaded: NAV_TAKEOFF, a
    /// NAV_WAYPOINT each (global frame, relative altitude, around [`SimVehicle::geo_origin`]),
    /// a DO_CHANGE_SPEED after the first (which the companion must skip and name), NAV_LAND.
    pub fn serve_mission(&mut self, waypoints: &[Vec2], height_m: f64, mission_id: u32) {
        let item = |seq: usize, command: MavCmd, p: Option<Vec2>| {
            let (x, y) = match p {
                Some(p) => {
                    let [n, e, _] = self.c.ned.point(p, height_m);
                    let (lat, lon) = self.geo_origin.lat_lon(n, e);
                    ((lat * 1e7).round() as i32, (lon * 1e7).round() as i32)
                }
                None => (0, 0),
            };
            MISSION_ITEM_INT_DATA {
                param1: if command == MavCmd::MAV_CMD_DO_CHANGE_SPEED {
                    1.0
                } else {
                    0.0
                },
                param2: 0.0,
                param3: 0.0,
                param4: 0.0,
                x,
                y,
                z: height_m as f32,
                seq: seq as u16,
                command,
                target_system: 0,
                target_component: 0,
                frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
                current: u8::from(seq == 0),
                autocontinue: 1,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            }
        };
        let mut m = vec![item(0, MavCmd::MAV_CMD_NAV_TAKEOFF, None)];
        for (k, p) in waypoints.iter().enumerate() {
            m.push(item(m.len(), MavCmd::MAV_CMD_NAV_WAYPOINT, Some(*p)));
            if k == 0 {
                m.push(item(m.len(), MavCmd::MAV_CMD_DO_CHANGE_SPEED, None));
            }
        }
        m.push(item(m.len(), MavCmd::MAV_CMD_NAV_LAND, None));
        self.mission = m;
        self.mission_id = mission_id;
    }

    /// The pilot takes the vehicle at `now` (position hold: POSCTL / LOITER) and keeps it for
    /// `duration_s` before handing it back.
    pub fn pilot_takeover(&mut self, now: f64, duration_s: f64) {
        self.evidence.takeovers += u64::from(self.ever_flew && !self.landed());
        self.custom_mode = match self.c.flavour {
            Flavour::Px4 => PX4_POSCTL,
            Flavour::Ardupilot => AP_LOITER,
        };
        self.pilot_until = now + duration_s;
    }

    /// The scripted pilot: a vehicle in the air that has dropped out of OFFBOARD/GUIDED (link
    /// loss, a companion restart) while the companion streams setpoints again is handed back
    /// after `after_s` of steady stream, as a pilot watching the GCS would. True when it did.
    pub fn scripted_pilot(&mut self, now: f64, after_s: f64) -> bool {
        let streaming =
            now - self.last_setpoint < 0.2 && self.stream_since.is_some_and(|s| now - s >= after_s);
        if self.armed
            && !self.landed()
            && !self.landing
            && !self.offboard()
            && streaming
            && now >= self.pilot_until
        {
            self.operator_selects_offboard();
            self.handback_times.push(now);
            return true;
        }
        false
    }

    /// The next message to send.
    pub fn poll(&mut self) -> Option<MavMessage> {
        self.out.pop_front()
    }

    fn offboard(&self) -> bool {
        match self.c.flavour {
            Flavour::Px4 => self.custom_mode == PX4_OFFBOARD,
            Flavour::Ardupilot => self.custom_mode == AP_GUIDED,
        }
    }

    fn ack(&mut self, c: &COMMAND_LONG_DATA, h: &MavHeader, result: MavResult) {
        self.out
            .push_back(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command: c.command,
                result,
                progress: 0,
                result_param2: 0,
                target_system: h.system_id as u8,
                target_component: h.component_id,
            }));
    }

    /// A message from the companion at `now`.
    pub fn handle(&mut self, now: f64, h: &MavHeader, msg: &MavMessage) {
        match msg {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                if sp.target_system != 0 && sp.target_system != self.c.system_id {
                    return;
                }
                if ![sp.x, sp.y, sp.z].iter().all(|v| v.is_finite()) {
                    return; // PX4 drops non-finite setpoints
                }
                let (p, hgt) =
                    self.c
                        .ned
                        .inverse_point([f64::from(sp.x), f64::from(sp.y), f64::from(sp.z)]);
                self.setpoint = Some([p.x, p.y, hgt]);
                let xy = [p.x, p.y];
                if self.setpoint_changes.last().is_none_or(|(_, q)| *q != xy) {
                    self.setpoint_changes.push((now, xy));
                }
                if now - self.last_setpoint > 0.5 {
                    self.stream_since = Some(now);
                }
                self.last_setpoint = now;
                self.setpoint_times.push(now);
                self.recent.push_back(now);
                while self.recent.front().is_some_and(|t| now - t > 1.0) {
                    self.recent.pop_front();
                }
            }
            MavMessage::VISION_POSITION_ESTIMATE(v) => {
                self.external_position(now, [v.x, v.y, v.z]);
            }
            MavMessage::ODOMETRY(v) => {
                self.external_position(now, [v.x, v.y, v.z]);
            }
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                self.out.push_back(MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: (now * 1e9) as i64,
                    ts1: t.ts1,
                    target_system: h.system_id as u8,
                    target_component: h.component_id,
                }));
            }
            MavMessage::NAMED_VALUE_FLOAT(n) if n.name.to_str().ok() == Some("STATE") => {
                self.companion_state = crate::mission::State::from_code(n.value);
            }
            MavMessage::STATUSTEXT(s) => {
                self.statustext
                    .push((now, s.text.to_str().unwrap_or("").to_string()));
            }
            MavMessage::COMMAND_LONG(c) if c.target_system == self.c.system_id => {
                self.command(now, h, c)
            }
            MavMessage::MISSION_REQUEST_LIST(r)
                if r.target_system == self.c.system_id
                    && r.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION =>
            {
                self.out
                    .push_back(MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                        count: self.mission.len() as u16,
                        target_system: h.system_id as u8,
                        target_component: h.component_id,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                        opaque_id: self.mission_id,
                    }));
            }
            MavMessage::MISSION_REQUEST_INT(r) if r.target_system == self.c.system_id => {
                if let Some(i) = self.mission.get(usize::from(r.seq)) {
                    self.out
                        .push_back(MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
                            target_system: h.system_id as u8,
                            target_component: h.component_id,
                            ..*i
                        }));
                }
            }
            MavMessage::MISSION_ACK(a) if a.target_system == self.c.system_id => {
                self.mission_acked = a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED;
            }
            MavMessage::PARAM_REQUEST_READ(r) if r.target_system == self.c.system_id => {
                let name = r.param_id.to_str().unwrap_or("").trim_end_matches('\0');
                let k = if r.param_index >= 0 {
                    Some(r.param_index as usize)
                } else {
                    self.params.iter().position(|(n, _, _)| *n == name)
                };
                if let Some((n, v, ty)) = k.and_then(|k| self.params.get(k)) {
                    self.out
                        .push_back(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                            param_value: crate::mav::preflight::encode_value(
                                self.c.flavour,
                                *v,
                                *ty,
                            ),
                            param_count: self.params.len() as u16,
                            param_index: k.unwrap_or(0) as u16,
                            param_id: n.as_str().into(),
                            param_type: *ty,
                        }));
                }
            }
            _ => {}
        }
    }

    fn external_position(&mut self, now: f64, ned: [f32; 3]) {
        let (p, _) =
            self.c
                .ned
                .inverse_point([f64::from(ned[0]), f64::from(ned[1]), f64::from(ned[2])]);
        if !(p.x.is_finite() && p.y.is_finite()) {
            return;
        }
        let truth = Vec2::new(self.pos[0], self.pos[1]);
        let err = p - truth;
        self.vision_samples.push((now, p, truth));
        // An EKF smooths: follow the measured error with a short time constant.
        self.nav_error += (err - self.nav_error) * 0.3;
    }

    fn command(&mut self, now: f64, h: &MavHeader, c: &COMMAND_LONG_DATA) {
        use MavResult::*;
        let r = match c.command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let want = c.param2 as u32;
                match self.c.flavour {
                    Flavour::Px4 if want == 6 => {
                        let streamed = self.stream_since.is_some_and(|s| now - s >= 1.0)
                            && now - self.last_setpoint < 0.5
                            && self.recent.len() > 2;
                        if self.reject_next_mode {
                            self.reject_next_mode = false;
                            self.evidence.modes_rejected += 1;
                            MAV_RESULT_TEMPORARILY_REJECTED
                        } else if streamed {
                            self.custom_mode = PX4_OFFBOARD;
                            MAV_RESULT_ACCEPTED
                        } else {
                            MAV_RESULT_TEMPORARILY_REJECTED
                        }
                    }
                    Flavour::Ardupilot if want == 4 => {
                        if self.reject_next_mode {
                            self.reject_next_mode = false;
                            self.evidence.modes_rejected += 1;
                            MAV_RESULT_FAILED
                        } else {
                            self.custom_mode = AP_GUIDED;
                            MAV_RESULT_ACCEPTED
                        }
                    }
                    _ => MAV_RESULT_UNSUPPORTED,
                }
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if c.param1 == 1.0 {
                    if !self.armed {
                        self.armed = true;
                        self.armed_at = now;
                    }
                } else {
                    self.armed = false;
                }
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => match self.c.flavour {
                Flavour::Ardupilot
                    if self.armed && self.landed() && self.custom_mode == AP_GUIDED =>
                {
                    self.takeoff_to = Some(f64::from(c.param7).max(0.5));
                    MAV_RESULT_ACCEPTED
                }
                Flavour::Ardupilot => MAV_RESULT_FAILED,
                Flavour::Px4 => MAV_RESULT_UNSUPPORTED,
            },
            MavCmd::MAV_CMD_REQUEST_MESSAGE if c.param1 == 49.0 => {
                self.send_origin();
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_NAV_LAND => {
                self.landing = true;
                self.custom_mode = match self.c.flavour {
                    Flavour::Px4 => PX4_AUTO_LAND,
                    Flavour::Ardupilot => AP_LAND,
                };
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_GRIPPER if c.param2 == 0.0 => self.release(now),
            MavCmd::MAV_CMD_DO_SET_SERVO if c.param2 >= 1700.0 => self.release(now),
            MavCmd::MAV_CMD_DO_SET_ACTUATOR => self.release(now),
            _ => MAV_RESULT_UNSUPPORTED,
        };
        if c.command == MavCmd::MAV_CMD_DO_SET_MODE {
            self.mode_requests.push((now, r == MAV_RESULT_ACCEPTED));
        }
        self.ack(c, h, r);
    }

    fn release(&mut self, now: f64) -> MavResult {
        if self.fail_releases > 0 {
            self.fail_releases -= 1;
            self.evidence.releases_failed += 1;
            // Two failures in a row on one anchor: it is a dud, jettisoned without ranging (the
            // daemon, which retries once, has given it up as lost by then).
            self.fail_streak += 1;
            if self.fail_streak >= 2 && !self.c.payload.is_empty() {
                self.c.payload.remove(0);
                self.fail_streak = 0;
            }
            return MavResult::MAV_RESULT_FAILED;
        }
        self.fail_streak = 0;
        if self.c.payload.is_empty() {
            return MavResult::MAV_RESULT_FAILED;
        }
        let id = self.c.payload.remove(0);
        let pos = Vec2::new(self.pos[0], self.pos[1]);
        self.released.push(Released { id, pos, t: now });
        if let Some((extra, offset_m)) = self.extra_release.take() {
            self.evidence.extra_released += 1;
            self.released.push(Released {
                id: extra,
                pos: pos + Vec2::new(offset_m, 0.0),
                t: now,
            });
        }
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// Advance the physics by `dt` to `now` and queue the periodic messages.
    pub fn step(&mut self, now: f64, dt: f64) {
        if !(dt > 0.0 && dt.is_finite()) {
            self.telemetry(now);
            return;
        }
        // Mode rules.
        if self.c.flavour == Flavour::Px4
            && self.custom_mode == PX4_OFFBOARD
            && now - self.last_setpoint > self.c.offboard_loss_s
        {
            self.custom_mode = PX4_POSCTL;
            self.out.push_back(MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity: MavSeverity::MAV_SEVERITY_WARNING,
                text: "Failsafe: offboard lost, Position".into(),
                id: 0,
                chunk_seq: 0,
            }));
        }
        if self.c.flavour == Flavour::Px4
            && self.armed
            && self.landed()
            && !self.ever_flew
            && now - self.armed_at > 10.0
        {
            self.armed = false; // COM_DISARM_PRFLT
        }
        // Target: what the current mode flies to.
        let here = self.pos;
        let here_est = [
            here[0] + self.nav_error.x,
            here[1] + self.nav_error.y,
            here[2],
        ];
        // Hold, land and take off where the estimate was when they began, not where it drifts.
        // ArduCopter in GUIDED does not leave the ground on a position target: it needs
        // MAV_CMD_NAV_TAKEOFF first (it holds on the ground instead).
        let grounded_guided = self.c.flavour == Flavour::Ardupilot && self.landed();
        let steering = self.armed
            && !self.landing
            && self.takeoff_to.is_none()
            && self.offboard()
            && !grounded_guided;
        if steering || !self.armed {
            self.hold_at = None;
        } else if self.hold_at.is_none() {
            self.integ = [0.0; 2];
            self.hold_at = Some(here_est);
        }
        let h = self.hold_at.unwrap_or(here_est);
        let target = if !self.armed {
            None
        } else if self.landing {
            Some([h[0], h[1], 0.0])
        } else if let Some(alt) = self.takeoff_to {
            if here[2] >= alt - 0.1 {
                self.takeoff_to = None;
            }
            Some([h[0], h[1], alt])
        } else if steering {
            self.setpoint
        } else {
            Some(h)
        };
        let mut acc = [0.0; 3];
        if let Some(tg) = target {
            // Horizontal control on the estimate (truth + EKF error), height on the truth
            // (baro / range finder).
            let e = [tg[0] - here_est[0], tg[1] - here_est[1], tg[2] - here[2]];
            for (i, ek) in self.integ.iter_mut().zip(&e[..2]) {
                *i = (*i + ek * dt).clamp(-2.0, 2.0);
            }
            let mut v = [
                1.2 * e[0] + 0.4 * self.integ[0],
                1.2 * e[1] + 0.4 * self.integ[1],
                1.5 * e[2],
            ];
            let n = v[0].hypot(v[1]);
            if n > self.c.max_speed_m_s {
                v[0] *= self.c.max_speed_m_s / n;
                v[1] *= self.c.max_speed_m_s / n;
            }
            let climb = if self.landing {
                0.7
            } else {
                self.c.max_climb_m_s
            };
            v[2] = v[2].clamp(-climb, climb);
            let amax = self.c.max_accel_m_s2;
            for ((a, vk), cur) in acc.iter_mut().zip(&v).zip(&self.vel) {
                *a = ((vk - cur) / dt).clamp(-amax, amax);
            }
        } else {
            self.vel = [0.0; 3];
        }
        for (vk, a) in self.vel.iter_mut().zip(&acc) {
            *vk += a * dt;
        }
        let airborne = self.pos[2] > 0.05 || self.vel[2] > 0.0;
        let drift = if airborne { self.wind } else { Vec2::zeros() };
        if drift.norm() > 0.0 {
            self.evidence.wind_airborne_s += dt;
        }
        self.pos[0] += (self.vel[0] + drift.x) * dt;
        self.pos[1] += (self.vel[1] + drift.y) * dt;
        self.pos[2] = (self.pos[2] + self.vel[2] * dt).max(0.0);
        if self.pos[2] > 0.3 {
            self.ever_flew = true;
        }
        if self.armed && self.pos[2] > 0.05 {
            self.flown_time += dt;
        }
        if self.landed() {
            self.vel[2] = self.vel[2].max(0.0);
            let since = *self.landed_since.get_or_insert(now);
            if self.landing && now - since > 1.0 {
                self.armed = false;
                self.landing = false;
            }
        } else {
            self.landed_since = None;
        }
        self.telemetry(now);
    }

    fn send_origin(&mut self) {
        let g = self.geo_origin;
        self.out
            .push_back(MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
                latitude: (g.lat_deg * 1e7).round() as i32,
                longitude: (g.lon_deg * 1e7).round() as i32,
                altitude: (g.alt_m * 1e3).round() as i32,
                time_usec: 0,
            }));
    }

    fn telemetry(&mut self, now: f64) {
        if now >= self.next_fast {
            self.next_fast = now + 0.1;
            let ned = self
                .c
                .ned
                .point(Vec2::new(self.pos[0], self.pos[1]), self.pos[2]);
            let (vm, vh) = (Vec2::new(self.vel[0], self.vel[1]), self.vel[2]);
            // Velocities through the same transform (a difference of points).
            let o = self.c.ned.point(Vec2::zeros(), 0.0);
            let v = self.c.ned.point(vm, vh);
            // The EKF's yaw error turns its horizontal velocity (clockwise, as NED yaw).
            let (se, ce) = self.c.heading_error_deg.to_radians().sin_cos();
            let (vn, ve) = (v[0] - o[0], v[1] - o[1]);
            let (vn, ve) = (ce * vn - se * ve, se * vn + ce * ve);
            self.out
                .push_back(MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: (now * 1e3) as u32,
                    x: ned[0] as f32,
                    y: ned[1] as f32,
                    z: ned[2] as f32,
                    vx: vn as f32,
                    vy: ve as f32,
                    vz: (v[2] - o[2]) as f32,
                }));
            self.out.push_back(MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: (now * 1e3) as u32,
                yaw: (self.c.ned.yaw(0.0) + self.c.heading_error_deg.to_radians()) as f32,
                ..Default::default()
            }));
        }
        if now >= self.next_hb {
            self.next_hb = now + 1.0;
            let (autopilot, mut base) = match self.c.flavour {
                Flavour::Px4 => (
                    MavAutopilot::MAV_AUTOPILOT_PX4,
                    MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                ),
                Flavour::Ardupilot => (
                    MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                    MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                ),
            };
            if self.armed {
                base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            if !self.mission.is_empty() {
                self.out
                    .push_back(MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
                        seq: 0,
                        total: self.mission.len() as u16,
                        mission_id: self.mission_id,
                        ..Default::default()
                    }));
            }
            self.out.push_back(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: self.custom_mode,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot,
                base_mode: base,
                system_status: if self.armed {
                    MavState::MAV_STATE_ACTIVE
                } else {
                    MavState::MAV_STATE_STANDBY
                },
                mavlink_version: 3,
            }));
            let landed = if self.landed() {
                MavLandedState::MAV_LANDED_STATE_ON_GROUND
            } else {
                MavLandedState::MAV_LANDED_STATE_IN_AIR
            };
            self.out
                .push_back(MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
                    landed_state: landed,
                }));
            let remaining =
                (100.0 * (1.0 - self.flown_time / self.c.endurance_s)).clamp(0.0, 100.0);
            self.out.push_back(MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                battery_remaining: remaining as i8,
                voltage_battery: (14_800.0 + 2_000.0 * remaining / 100.0) as u16,
                ..Default::default()
            }));
            self.out
                .push_back(MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
                    battery_remaining: remaining as i8,
                    ..Default::default()
                }));
        }
    }
}
