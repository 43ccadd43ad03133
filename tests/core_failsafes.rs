//! The daemon core driven without I/O and on a simulated clock: a DWM1001 shell and a PX4-like
//! autopilot emulated in process, every byte through the real codecs. Each test provokes one
//! failsafe or end-of-mission path and checks what the core commands.

use ganpd::config::{DEFAULT_TOML, DaemonConfig, FailsafeAction};
use ganpd::daemon::core::{Core, Output};
use ganpd::dwm::shell::encode_lec;
use ganpd::dwm::{AnchorRange, LocationFrame};
use ganpd::math::geometry::Vec2;
use ganpd::math::pdop::selected_pdop;
use ganpd::mav::codec::{Decoded, Decoder, encode};
use ganpd::mav::signing::Signing;
use ganpd::mission::scenario::Scenario;
use ganpd::planner;
use ganpd::record::Record;
use mavlink::dialects::common::*;

mod common;
use common::peer::SCENARIO;

struct Rig {
    core: Core,
    t: f64,
    /// Map x, y and height.
    pos: [f64; 3],
    target: Option<[f64; 3]>,
    anchors: Vec<(u16, [f64; 2])>,
    spares: Vec<u16>,
    mode: u32,
    armed: bool,
    on_ground: bool,
    /// Emulation switches.
    uwb_on: bool,
    heartbeat_on: bool,
    /// The vehicle ignores setpoints (a pilot's stick or a gust moves it instead).
    frozen: bool,
    lec: bool,
    serial_written: Vec<u8>,
    dec: Decoder,
    /// (time, message) the core sent.
    sent: Vec<(f64, MavMessage)>,
    records: Vec<Record>,
    next_line: f64,
    next_hb: f64,
    seq: u8,
    /// The autopilot's own signing, when the link is signed.
    signer: Option<Signing>,
}

fn config() -> DaemonConfig {
    let mut c: DaemonConfig = toml::from_str(DEFAULT_TOML).unwrap();
    c.mavlink.start = ganpd::config::StartMode::Auto;
    c.failsafe.action_after_s = 3.0;
    c.serial.tag_id = Some(ganpd::addr::ShortAddr(0x0C2A));
    c
}

impl Rig {
    fn new(cfg: DaemonConfig, scenario: &str) -> Self {
        let s = Scenario::parse("core.toml", scenario).unwrap();
        let mut core = Core::new(cfg, &s, None, None).unwrap();
        core.serial_connected(0.0);
        Self {
            core,
            t: 0.0,
            pos: [2.5, 2.5, 0.0],
            target: None,
            anchors: vec![
                (0x1001, [0.0, 0.0]),
                (0x1002, [5.0, 0.0]),
                (0x1003, [5.0, 5.0]),
                (0x1004, [0.0, 5.0]),
            ],
            spares: vec![0x2001, 0x2002, 0x2003, 0x2004],
            mode: 0,
            armed: false,
            on_ground: true,
            uwb_on: true,
            heartbeat_on: true,
            frozen: false,
            lec: false,
            serial_written: Vec::new(),
            dec: Decoder::new(),
            sent: Vec::new(),
            records: Vec::new(),
            next_line: 0.0,
            next_hb: 0.0,
            seq: 0,
            signer: None,
        }
    }

    fn send_to_core(&mut self, m: &MavMessage) {
        let mut b = encode(1, 1, self.seq, m);
        self.seq = self.seq.wrapping_add(1);
        if let Some(s) = self.signer.as_mut() {
            s.sign(&mut b, (self.t * 1e5) as u64 + 1_000_000);
        }
        self.core.handle_datagram(self.t, &b);
    }

    fn drain(&mut self) {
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
                Output::Persist(_) | Output::Received(_) => {}
                Output::Record(r) => self.records.push(r),
            }
        }
    }

    fn autopilot(&mut self, msg: &MavMessage) {
        match msg {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                self.target = Some([f64::from(sp.y), f64::from(sp.x), -f64::from(sp.z)]);
            }
            MavMessage::COMMAND_LONG(c) => {
                match c.command {
                    MavCmd::MAV_CMD_DO_SET_MODE => self.mode = (c.param2 as u32) << 16,
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => self.armed = c.param1 == 1.0,
                    MavCmd::MAV_CMD_NAV_LAND => self.mode = 4 << 16 | 6 << 24,
                    MavCmd::MAV_CMD_DO_GRIPPER if !self.spares.is_empty() => {
                        let id = self.spares.remove(0);
                        self.anchors.push((id, [self.pos[0], self.pos[1]]));
                    }
                    _ => {}
                }
                let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result: MavResult::MAV_RESULT_ACCEPTED,
                    progress: 0,
                    result_param2: 0,
                    target_system: 1,
                    target_component: 191,
                });
                self.send_to_core(&ack);
            }
            _ => {}
        }
    }

    fn line(&self) -> Vec<u8> {
        let mut near: Vec<(f64, u16, [f64; 2])> = self
            .anchors
            .iter()
            .map(|(id, p)| {
                let d = ((p[0] - self.pos[0]).powi(2)
                    + (p[1] - self.pos[1]).powi(2)
                    + self.pos[2].powi(2))
                .sqrt();
                (d, *id, *p)
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(4);
        let f = LocationFrame {
            ranges: near
                .iter()
                .map(|(d, id, p)| AnchorRange {
                    id: *id,
                    anchor_pos: [p[0], p[1], 0.0],
                    dist_m: d + 0.04 + 0.02 * d,
                    quality: 100,
                })
                .collect(),
            position: None,
        };
        encode_lec(&f).into_bytes()
    }

    /// Advance the simulated world by `secs` in 10 ms ticks.
    fn run(&mut self, secs: f64) {
        let end = self.t + secs;
        while self.t < end {
            self.t += 0.01;
            // The vehicle flies to the setpoint at up to 5 m/s while armed in OFFBOARD;
            // NAV_LAND brings it down at 1 m/s.
            let offboard = (self.mode >> 16) & 0xFF == 6;
            let landing = self.mode == (4 << 16 | 6 << 24);
            if self.armed && offboard && !self.frozen {
                if let Some(tg) = self.target {
                    let d: Vec<f64> = (0..3).map(|k| tg[k] - self.pos[k]).collect();
                    let n = d.iter().map(|x| x * x).sum::<f64>().sqrt();
                    let step = (5.0 * 0.01f64).min(n);
                    if n > 1e-9 {
                        for (p, dk) in self.pos.iter_mut().zip(&d) {
                            *p += dk / n * step;
                        }
                    }
                }
            } else if landing {
                self.pos[2] = (self.pos[2] - 0.01).max(0.0);
                if self.pos[2] == 0.0 {
                    self.armed = false;
                }
            }
            self.on_ground = self.pos[2] < 0.05;
            if self.heartbeat_on && self.t >= self.next_hb {
                self.next_hb = self.t + 1.0;
                let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: self.mode,
                    mavtype: MavType::MAV_TYPE_QUADROTOR,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                    base_mode: if self.armed {
                        MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                    } else {
                        MavModeFlag::empty()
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
            }
            if self.t >= self.next_line {
                self.next_line = self.t + 0.1;
                if self.heartbeat_on {
                    let lp = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                        x: self.pos[1] as f32,
                        y: self.pos[0] as f32,
                        z: -self.pos[2] as f32,
                        ..Default::default()
                    });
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

    fn run_until(&mut self, what: &str, max_s: f64, mut cond: impl FnMut(&Rig) -> bool) {
        let end = self.t + max_s;
        while self.t < end {
            self.run(0.1);
            if cond(self) {
                return;
            }
        }
        panic!("{what}: not within {max_s} s (t = {:.1})", self.t);
    }

    fn flying(&mut self) {
        self.run_until("airborne", 30.0, |r| r.core.link().flying());
    }

    fn failsafes(&self) -> Vec<String> {
        self.records
            .iter()
            .filter_map(|r| match r {
                Record::Failsafe { what, .. } => Some(what.clone()),
                _ => None,
            })
            .collect()
    }

    fn commands_since(&self, t: f64) -> Vec<MavCmd> {
        self.sent
            .iter()
            .filter(|(ts, _)| *ts >= t)
            .filter_map(|(_, m)| match m {
                MavMessage::COMMAND_LONG(c) => Some(c.command),
                _ => None,
            })
            .collect()
    }

    fn setpoints_between(&self, a: f64, b: f64) -> Vec<[f32; 3]> {
        self.sent
            .iter()
            .filter(|(ts, _)| *ts >= a && *ts < b)
            .filter_map(|(_, m)| match m {
                MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) => Some([s.x, s.y, s.z]),
                _ => None,
            })
            .collect()
    }
}

#[test]
fn uwb_loss_holds_then_lands_after_the_timeout() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(2.0);
    r.uwb_on = false;
    let t_loss = r.t;
    r.run(1.5);
    assert!(
        r.failsafes().iter().any(|f| f.starts_with("UwbLost")),
        "{:?}",
        r.failsafes()
    );
    // Holding: every setpoint since the failsafe is the same point.
    let sp = r.setpoints_between(t_loss + 1.2, r.t);
    assert!(sp.len() >= 4);
    assert!(sp.windows(2).all(|w| w[0] == w[1]), "hold point moves");
    assert!(!r.commands_since(t_loss).contains(&MavCmd::MAV_CMD_NAV_LAND));
    // action_after_s = 3: the configured action (land) follows.
    r.run(3.0);
    assert!(r.commands_since(t_loss).contains(&MavCmd::MAV_CMD_NAV_LAND));
    let texts: Vec<String> = r
        .sent
        .iter()
        .filter_map(|(_, m)| match m {
            MavMessage::STATUSTEXT(s) => Some(s.text.to_str().unwrap_or("").to_string()),
            _ => None,
        })
        .collect();
    assert!(
        texts.iter().any(|t| t.contains("failsafe UwbLost")),
        "{texts:?}"
    );
}

#[test]
fn uwb_back_before_the_timeout_clears_the_failsafe_and_the_mission_goes_on() {
    let mut cfg = config();
    cfg.failsafe.action = FailsafeAction::Land;
    let mut r = Rig::new(cfg, SCENARIO);
    r.flying();
    r.run(2.0);
    r.uwb_on = false;
    r.run(1.5);
    let reached = r.core.mission().last_reached();
    r.uwb_on = true;
    r.run(0.5);
    assert!(
        r.failsafes().iter().any(|f| f.contains("cleared")),
        "{:?}",
        r.failsafes()
    );
    r.run(5.0);
    assert!(
        r.core.mission().last_reached() > reached,
        "mission did not go on"
    );
    assert!(!r.commands_since(0.0).contains(&MavCmd::MAV_CMD_NAV_LAND));
}

#[test]
fn pdop_above_the_limit_holds_at_the_last_good_point() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(1.0);
    // The vehicle is put far down the corridor, beyond what the anchors cover. No vehicle
    // flies 40 m in a step, so the fusion refuses the fixes there for its jump window
    // (0.5 s, `fusion::plausible_step`) before it takes them.
    r.pos[0] = 45.0;
    r.target = None;
    // Not at once: the map's PDoP must then stay above p^m for failsafe.pdop_hold_s (1 s).
    r.run(0.5);
    assert!(!r.failsafes().iter().any(|f| f.starts_with("PdopHigh")));
    r.run(1.5);
    assert!(
        r.failsafes().iter().any(|f| f.starts_with("PdopHigh")),
        "{:?}",
        r.failsafes()
    );
    let sp = r.setpoints_between(r.t - 0.2, r.t);
    let hold = sp.last().unwrap();
    // NED east = map x: the hold point is back near the start, not at 45 m.
    assert!(f64::from(hold[1]) < 20.0, "hold at {hold:?}");
}

/// A slow drift out of coverage: the last good fix is at the edge (PDoP just under p^m), and a
/// hold there would keep losing the limit to the hover's noise. The hold goes back along the
/// track to a point with the planner's reserve (path limit, range margin).
#[test]
fn pdop_above_the_limit_after_a_drift_retreats_to_a_point_with_reserve() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(1.0);
    r.frozen = true;
    while !r.failsafes().iter().any(|f| f.starts_with("PdopHigh")) {
        assert!(r.pos[1] < 40.0, "no PdopHigh failsafe: {:?}", r.failsafes());
        r.pos[1] += 0.03;
        r.run(0.1);
    }
    let lim = r.core.mission().limits();
    let map = r.core.mission().map().positions();
    let pdop = |x: f64, y: f64| {
        selected_pdop(&map, Vec2::new(x, y), lim.planning_range_m(), lim.selection)
    };
    // The last fix within p^m, which the hold used to be.
    let edge = r
        .records
        .iter()
        .rev()
        .find_map(|rec| match rec {
            Record::Fix { map_pdop, x, y, .. } if map_pdop.is_some_and(|m| m <= lim.pdop_max) => {
                Some((*x, *y))
            }
            _ => None,
        })
        .unwrap();
    assert!(pdop(edge.0, edge.1) > lim.path_limit(), "{edge:?}");
    r.frozen = false;
    r.run(0.3);
    let hold = *r.setpoints_between(r.t - 0.2, r.t).last().unwrap();
    // NED north = map y, east = map x.
    let (hx, hy) = (f64::from(hold[1]), f64::from(hold[0]));
    assert!(pdop(hx, hy) <= lim.path_limit(), "hold at ({hx}, {hy})");
    assert!(hy < edge.1 - 0.5, "hold ({hx}, {hy}), edge {edge:?}");
}

#[test]
fn heartbeat_loss_stops_setpoints_until_the_autopilot_is_back_in_offboard() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(1.0);
    r.heartbeat_on = false;
    let t0 = r.t;
    r.run(4.0);
    assert!(
        r.setpoints_between(t0 + 3.2, r.t).is_empty(),
        "still commanding"
    );
    r.heartbeat_on = true;
    let t1 = r.t;
    r.run(1.5);
    assert!(
        !r.setpoints_between(t1 + 1.0, r.t).is_empty(),
        "did not resume"
    );
    // It came back in OFFBOARD: no mode request was needed or sent.
    assert!(!r.commands_since(t0).contains(&MavCmd::MAV_CMD_DO_SET_MODE));
}

#[test]
fn no_feasible_placement_holds_then_takes_the_end_action() {
    let none = SCENARIO
        .replace("spare_anchors = 4", "spare_anchors = 0")
        .replace(
            "spare_ids = [\"2001\", \"2002\", \"2003\", \"2004\"]",
            "spare_ids = []",
        );
    let mut r = Rig::new(config(), &none);
    r.spares.clear();
    r.flying();
    r.run_until("no placement", 20.0, |r| {
        r.failsafes().iter().any(|f| f.starts_with("NoPlacement"))
    });
    let t = r.t;
    assert!(!r.commands_since(t).contains(&MavCmd::MAV_CMD_NAV_LAND));
    r.run(3.5);
    assert!(
        r.commands_since(t).contains(&MavCmd::MAV_CMD_NAV_LAND),
        "end action (land) not taken"
    );
}

#[test]
fn landing_at_the_end_turns_the_onboard_dwm1001_into_an_anchor() {
    let short = SCENARIO.replace("[40.0, 2.5]", "[6.0, 2.5]");
    let mut r = Rig::new(config(), &short);
    r.flying();
    r.run_until("landed", 90.0, |r| {
        r.records
            .iter()
            .any(|x| matches!(x, Record::BecameAnchor { .. }))
    });
    let text = String::from_utf8_lossy(&r.serial_written).to_string();
    let aps = text
        .lines()
        .flat_map(|l| l.split('\r'))
        .find(|l| l.starts_with("aps "))
        .unwrap_or_else(|| panic!("no aps in {text:?}"));
    let mm: Vec<i64> = aps[4..].split(' ').map(|v| v.parse().unwrap()).collect();
    // The landed position in millimetres, near the path's end.
    assert!(
        (mm[0] - 6000).abs() < 600 && (mm[1] - 2500).abs() < 600,
        "{aps}"
    );
    assert!(text.contains("nma\r"));
    assert!(
        r.core.mission().map().index_of(0x0C2A).is_some(),
        "the drone joins the map"
    );
}

#[test]
fn signed_link_refuses_unsigned_frames_and_signs_its_own() {
    let key = [0x5au8; 32];
    let mut r = Rig::new(config(), SCENARIO);
    r.core
        .enable_signing(Signing::new(key, 1, 1_000, false), 1_000);
    // An unsigned autopilot is not latched onto.
    r.run(3.0);
    assert!(r.core.link().target().is_none());
    assert!(
        r.records.iter().any(
            |x| matches!(x, Record::MavlinkInput { what, .. } if what.starts_with("Unsigned"))
        )
    );
    // Signed with the right key: latched, and it flies.
    r.signer = Some(Signing::new(key, 0, 0, false));
    r.flying();
    // Everything the core sent is signed with the key, timestamps increasing.
    let mut check = Signing::new(key, 9, 0, false);
    let mut n = 0;
    let mut frames = Vec::new();
    // The raw frames the core sends over one more second.
    let mut dec = Decoder::new();
    for _ in 0..100 {
        r.t += 0.01;
        r.core.handle_timeout(r.t);
        while let Some(o) = r.core.poll_output() {
            if let Output::Mavlink(b) = o {
                dec.push(&b);
                while let Some(Decoded::Frame(f)) = dec.next(true) {
                    frames.push(*f);
                }
            }
        }
    }
    for f in &frames {
        assert!(f.signed, "unsigned frame sent");
        assert_eq!(
            check.check(&f.raw, true),
            Ok(()),
            "bad signature or replayed timestamp"
        );
        n += 1;
    }
    assert!(n >= 20, "{n} frames");
    // A wrong key is refused.
    r.signer = Some(Signing::new([1u8; 32], 0, 0, false));
    let before = r.records.len();
    r.run(1.5);
    assert!(r.records[before..].iter().any(
        |x| matches!(x, Record::MavlinkInput { what, .. } if what.starts_with("BadSignature"))
    ));
}
