//! The daemon core driven without I/O on a simulated clock, against a DWM1001 shell and a PX4-
//! or ArduPilot-like autopilot emulated in process, every byte through the real codecs. Shared
//! by the core's failsafe and link tests.
#![allow(dead_code)]

use ganpd::config::{Autopilot as Flavour, DEFAULT_TOML, DaemonConfig};
use ganpd::daemon::core::{Core, Output};
use ganpd::daemon::state::Snapshot;
use ganpd::mav::codec::{Decoded, Decoder, encode};
use ganpd::mav::signing::Signing;
use ganpd::mission::scenario::Scenario;
use ganpd::planner;
use ganpd::record::Record;
use mavlink::dialects::common::*;

/// PX4 custom modes (main mode in bits 16..24, sub mode in 24..32).
pub const PX4_OFFBOARD: u32 = 6 << 16;
pub const PX4_POSCTL: u32 = 3 << 16;
pub const PX4_LAND: u32 = 4 << 16 | 6 << 24;
/// ArduCopter modes.
pub const AP_STABILIZE: u32 = 0;
pub const AP_GUIDED: u32 = 4;
pub const AP_LOITER: u32 = 5;
pub const AP_LAND: u32 = 9;

/// The default configuration with auto start, a 3 s failsafe action delay and the tag's id.
pub fn config() -> DaemonConfig {
    let mut c: DaemonConfig = toml::from_str(DEFAULT_TOML).unwrap();
    c.mavlink.start = ganpd::config::StartMode::Auto;
    c.failsafe.action_after_s = 3.0;
    c.serial.tag_id = Some(ganpd::addr::ShortAddr(0x0C2A));
    c
}

pub struct Rig {
    pub core: Core,
    pub t: f64,
    pub flavour: Flavour,
    /// Map x, y and height.
    pub pos: [f64; 3],
    pub target: Option<[f64; 3]>,
    pub anchors: Vec<(u16, [f64; 2])>,
    pub spares: Vec<u16>,
    pub mode: u32,
    pub armed: bool,
    pub on_ground: bool,
    /// ArduPilot: NAV_TAKEOFF accepted, climbing to this height.
    pub takeoff_to: Option<f64>,
    /// Emulation switches.
    pub uwb_on: bool,
    pub heartbeat_on: bool,
    /// The vehicle ignores setpoints (a pilot's stick or a gust moves it instead).
    pub frozen: bool,
    /// SYS_STATUS battery_remaining sent with each heartbeat (-1: not sent).
    pub battery_percent: i8,
    pub lec: bool,
    pub serial_written: Vec<u8>,
    dec: Decoder,
    /// (time, message) the core sent.
    pub sent: Vec<(f64, MavMessage)>,
    /// (time, raw frame) the core sent.
    pub sent_raw: Vec<(f64, Vec<u8>)>,
    pub records: Vec<Record>,
    next_line: f64,
    /// Where the vehicle was at the last LOCAL_POSITION_NED (its velocity is the step since).
    last_local: [f64; 3],
    /// The velocity the last LOCAL_POSITION_NED carried, in the map frame (x, y), m/s.
    pub local_velocity_map: [f64; 2],
    next_hb: f64,
    seq: u8,
    /// The autopilot's own signing, when the link is signed.
    pub signer: Option<Signing>,
    /// The autopilot's signing timestamp at time 0 (10 us units).
    pub signer_base: u64,
    /// The last state the core asked to persist.
    pub last_persist: Option<Snapshot>,
    /// Every state the core asked to persist, with the time.
    pub persists: Vec<(f64, Box<Snapshot>)>,
}

impl Rig {
    pub fn new(cfg: DaemonConfig, scenario: &str) -> Self {
        let flavour = cfg.mavlink.autopilot;
        let s = Scenario::parse("core.toml", scenario).unwrap();
        let mut core = Core::new(cfg, &s, None, None).unwrap();
        core.serial_connected(0.0);
        Self {
            core,
            t: 0.0,
            flavour,
            pos: super::peer::START,
            target: None,
            anchors: super::peer::SURVEYED.to_vec(),
            spares: super::peer::SPARES.to_vec(),
            mode: match flavour {
                Flavour::Px4 => PX4_POSCTL,
                Flavour::Ardupilot => AP_STABILIZE,
            },
            armed: false,
            on_ground: true,
            takeoff_to: None,
            uwb_on: true,
            heartbeat_on: true,
            frozen: false,
            battery_percent: -1,
            lec: false,
            serial_written: Vec::new(),
            dec: Decoder::new(),
            sent: Vec::new(),
            sent_raw: Vec::new(),
            records: Vec::new(),
            next_line: 0.0,
            last_local: [f64::NAN; 3],
            local_velocity_map: [0.0; 2],
            next_hb: 0.0,
            seq: 0,
            signer: None,
            signer_base: 1_000_000,
            last_persist: None,
            persists: Vec::new(),
        }
    }

    /// In the mode that follows the companion's setpoints.
    pub fn offboard(&self) -> bool {
        match self.flavour {
            Flavour::Px4 => self.mode & 0x00FF_0000 == PX4_OFFBOARD,
            Flavour::Ardupilot => self.mode == AP_GUIDED,
        }
    }

    fn landing(&self) -> bool {
        match self.flavour {
            Flavour::Px4 => self.mode == PX4_LAND,
            Flavour::Ardupilot => self.mode == AP_LAND,
        }
    }

    /// The frame `m` as system 1, component 1 (signed when the link is) would send it.
    pub fn frame(&mut self, m: &MavMessage) -> Vec<u8> {
        let mut b = encode(1, 1, self.seq, m);
        self.seq = self.seq.wrapping_add(1);
        if let Some(s) = self.signer.as_mut() {
            s.sign(&mut b, self.signer_base + (self.t * 1e5) as u64);
        }
        b
    }

    pub fn send_to_core(&mut self, m: &MavMessage) {
        let b = self.frame(m);
        self.core.handle_datagram(self.t, &b);
    }

    /// `m` from another system and component on the same link (unsigned).
    pub fn send_from(&mut self, system: u8, component: u8, m: &MavMessage) {
        let b = encode(system, component, 0, m);
        self.core.handle_datagram(self.t, &b);
        self.drain();
    }

    pub fn drain(&mut self) {
        while let Some(o) = self.core.poll_output() {
            match o {
                Output::Serial(b) => {
                    self.serial_written.extend_from_slice(&b);
                    let text = String::from_utf8_lossy(&b).to_string();
                    if text.contains("\r\r") {
                        self.core.handle_serial(self.t, b"\r\ndwm> ");
                    }
                    if text.contains("lec\r") {
                        self.lec = true;
                    }
                }
                Output::Mavlink(b) => {
                    self.sent_raw.push((self.t, b.clone()));
                    self.dec.push(&b);
                    while let Some(Decoded::Frame(f)) = self.dec.next(true) {
                        let msg = f.msg.clone();
                        self.sent.push((self.t, msg.clone()));
                        self.autopilot(&msg);
                    }
                }
                Output::Plan { id, request } => {
                    // Synchronous here; the daemon runs it on rayon.
                    let out = planner::plan(&request);
                    self.core.handle_plan(self.t, id, out);
                }
                Output::Persist(snap) => {
                    self.persists.push((self.t, snap.clone()));
                    self.last_persist = Some(*snap);
                }
                Output::Received(_) => {}
                Output::Record(r) => self.records.push(r),
            }
        }
    }

    fn ack(&mut self, command: MavCmd, result: MavResult) {
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: 1,
            target_component: 191,
        });
        self.send_to_core(&ack);
    }

    fn autopilot(&mut self, msg: &MavMessage) {
        match msg {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                self.target = Some([f64::from(sp.y), f64::from(sp.x), -f64::from(sp.z)]);
            }
            MavMessage::COMMAND_LONG(c) => {
                let mut result = MavResult::MAV_RESULT_ACCEPTED;
                match c.command {
                    MavCmd::MAV_CMD_DO_SET_MODE => {
                        self.mode = match self.flavour {
                            Flavour::Px4 => (c.param2 as u32) << 16,
                            Flavour::Ardupilot => c.param2 as u32,
                        }
                    }
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => self.armed = c.param1 == 1.0,
                    MavCmd::MAV_CMD_NAV_LAND => {
                        self.mode = match self.flavour {
                            Flavour::Px4 => PX4_LAND,
                            Flavour::Ardupilot => AP_LAND,
                        }
                    }
                    // ArduCopter: only armed, landed and in GUIDED.
                    MavCmd::MAV_CMD_NAV_TAKEOFF => {
                        if self.armed && self.on_ground && self.offboard() {
                            self.takeoff_to = Some(f64::from(c.param7));
                            // The guided target becomes the take-off point.
                            self.target = None;
                        } else {
                            result = MavResult::MAV_RESULT_FAILED;
                        }
                    }
                    MavCmd::MAV_CMD_DO_GRIPPER
                    | MavCmd::MAV_CMD_DO_SET_SERVO
                    | MavCmd::MAV_CMD_DO_SET_ACTUATOR
                        if !self.spares.is_empty() =>
                    {
                        let id = self.spares.remove(0);
                        self.anchors.push((id, [self.pos[0], self.pos[1]]));
                    }
                    _ => {}
                }
                self.ack(c.command, result);
            }
            _ => {}
        }
    }

    fn line(&self) -> Vec<u8> {
        super::peer::nearest_four_line(&self.anchors, self.pos)
    }

    fn step_vehicle(&mut self, dt: f64) {
        let go_to = |pos: &mut [f64; 3], tg: [f64; 3]| {
            let d: Vec<f64> = (0..3).map(|k| tg[k] - pos[k]).collect();
            let n = d.iter().map(|x| x * x).sum::<f64>().sqrt();
            let step = (5.0 * dt).min(n);
            if n > 1e-9 {
                for (p, dk) in pos.iter_mut().zip(&d) {
                    *p += dk / n * step;
                }
            }
        };
        if self.landing() {
            // Down at 1 m/s; disarmed on touchdown.
            self.pos[2] = (self.pos[2] - dt).max(0.0);
            if self.pos[2] == 0.0 {
                self.armed = false;
            }
        } else if let (true, Some(h)) = (self.armed, self.takeoff_to) {
            let up = [self.pos[0], self.pos[1], h];
            go_to(&mut self.pos, up);
            if self.pos[2] >= h - 0.05 {
                self.takeoff_to = None;
            }
        } else if self.armed && self.offboard() && !self.frozen {
            // ArduCopter in GUIDED does not leave the ground on a setpoint: it needs
            // NAV_TAKEOFF. PX4 climbs to an OFFBOARD setpoint.
            let grounded = self.flavour == Flavour::Ardupilot && self.on_ground;
            if let (Some(tg), false) = (self.target, grounded) {
                go_to(&mut self.pos, tg);
            }
        }
        self.on_ground = self.pos[2] < 0.05;
    }

    fn heartbeat(&mut self) {
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: match self.flavour {
                Flavour::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
                Flavour::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            },
            base_mode: if self.armed {
                MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                    | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            } else {
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            },
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        self.send_to_core(&hb);
        let es = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: if self.on_ground {
                MavLandedState::MAV_LANDED_STATE_ON_GROUND
            } else {
                MavLandedState::MAV_LANDED_STATE_IN_AIR
            },
        });
        self.send_to_core(&es);
        if self.battery_percent >= 0 {
            let s = MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                battery_remaining: self.battery_percent,
                ..Default::default()
            });
            self.send_to_core(&s);
        }
    }

    /// Advance the simulated world by `secs` in 10 ms ticks.
    pub fn run(&mut self, secs: f64) {
        let end = self.t + secs;
        while self.t < end {
            self.t += 0.01;
            self.step_vehicle(0.01);
            if self.heartbeat_on && self.t >= self.next_hb {
                self.next_hb = self.t + 1.0;
                self.heartbeat();
            }
            if self.t >= self.next_line {
                self.next_line = self.t + 0.1;
                if self.heartbeat_on {
                    // NED: north = map y, east = map x; the velocity over the last 0.1 s.
                    let v = |k: usize| {
                        let d = (self.pos[k] - self.last_local[k]) / 0.1;
                        if d.is_finite() { d as f32 } else { 0.0 }
                    };
                    let lp = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                        x: self.pos[1] as f32,
                        y: self.pos[0] as f32,
                        z: -self.pos[2] as f32,
                        vx: v(1),
                        vy: v(0),
                        ..Default::default()
                    });
                    self.local_velocity_map = [f64::from(v(0)), f64::from(v(1))];
                    self.last_local = self.pos;
                    self.send_to_core(&lp);
                }
                if self.uwb_on && self.lec {
                    let l = self.line();
                    self.core.handle_serial(self.t, &l);
                }
            }
            if self.t >= self.core.poll_timeout() {
                self.core.handle_timeout(self.t);
            }
            self.drain();
        }
    }

    pub fn run_until(&mut self, what: &str, max_s: f64, mut cond: impl FnMut(&Rig) -> bool) {
        let end = self.t + max_s;
        while self.t < end {
            self.run(0.1);
            if cond(self) {
                return;
            }
        }
        panic!("{what}: not within {max_s} s (t = {:.1})", self.t);
    }

    pub fn flying(&mut self) {
        self.run_until("airborne", 30.0, |r| r.core.link().flying());
    }

    pub fn failsafes(&self) -> Vec<String> {
        self.records
            .iter()
            .filter_map(|r| match r {
                Record::Failsafe { what, .. } => Some(what.clone()),
                _ => None,
            })
            .collect()
    }

    pub fn commands_since(&self, t: f64) -> Vec<MavCmd> {
        self.sent
            .iter()
            .filter(|(ts, _)| *ts >= t)
            .filter_map(|(_, m)| match m {
                MavMessage::COMMAND_LONG(c) => Some(c.command),
                _ => None,
            })
            .collect()
    }

    pub fn command_params(&self, cmd: MavCmd) -> Vec<[f32; 7]> {
        self.sent
            .iter()
            .filter_map(|(_, m)| match m {
                MavMessage::COMMAND_LONG(c) if c.command == cmd => Some([
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ]),
                _ => None,
            })
            .collect()
    }

    pub fn setpoints_between(&self, a: f64, b: f64) -> Vec<[f32; 3]> {
        self.sent
            .iter()
            .filter(|(ts, _)| *ts >= a && *ts < b)
            .filter_map(|(_, m)| match m {
                MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) => Some([s.x, s.y, s.z]),
                _ => None,
            })
            .collect()
    }

    pub fn statustexts(&self) -> Vec<String> {
        self.sent
            .iter()
            .filter_map(|(_, m)| match m {
                MavMessage::STATUSTEXT(s) => Some(s.text.to_str().unwrap_or("").to_string()),
                _ => None,
            })
            .collect()
    }

    /// Messages the core sent, of the kind `pick` selects.
    pub fn sent_of<T>(&self, pick: impl Fn(&MavMessage) -> Option<T>) -> Vec<T> {
        self.sent.iter().filter_map(|(_, m)| pick(m)).collect()
    }
}
