//! The simulated world of a SITL run: the scripted vehicle and the DWM1001 emulator with the
//! anchors' truth, the fault script, the truth sampled along the flight, and the vehicle's end
//! of the MAVLink link. The runner ([`super::run`]) steps it and moves bytes.

use super::dwm::{DwmConfig, DwmEmulator};
use super::faults::{Fault, FaultKind};
use super::run::SitlOptions;
use super::vehicle::{SimVehicle, VehicleConfig};
use crate::config::DaemonConfig;
use crate::math::geometry::Vec2;
use crate::math::pdop::{Selection, best_pdop, capped, selected_pdop};
use crate::mav::codec::{Decoded, Decoder, encode};
use crate::mav::frame::NedFromMap;
use crate::nav::anchors::parse_id;
use crate::sim::metrics::TruthTrack;
use mavlink::MavHeader;
use std::sync::Mutex;

/// Above this height (metres) a truth row is judged: the vehicle is in the air.
pub const AIRBORNE_M: f64 = 0.3;

/// Events the simulated world shares with the runner.
pub(super) struct World {
    pub(super) vehicle: SimVehicle,
    pub(super) dwm: DwmEmulator,
    pub(super) truth: Vec<(u16, [f64; 3])>,
    pub(super) port_gone_until: f64,
    pub(super) link_down_until: f64,
    /// A released module joins the tag's network this long after the release, seconds.
    pub(super) join_delay_s: f64,
    /// What the faults did outside the vehicle and the module.
    pub(super) evidence: RunnerEvidence,
}

/// What the injected faults did at the runner (the serial port, the link, the daemon): with
/// [`super::vehicle::VehicleEvidence`] and the emulator's counters, the proof each fired.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct RunnerEvidence {
    /// Injected garbage bytes written to the daemon's serial port.
    pub(super) garbage_delivered: u64,
    /// Serial ports closed under the daemon (`serial_vanish`).
    pub(super) serial_closed: u64,
    /// Datagrams from the daemon lost while the link was down (`link_loss`).
    pub(super) datagrams_lost: u64,
    /// Daemons killed (`restart`).
    pub(super) daemons_killed: u64,
    /// Missions uploaded in flight (`mission_upload`).
    pub(super) missions_uploaded: u64,
}

/// The short addresses of the spare modules aboard, in release order: the scenario's listed
/// `spare_ids`, else 5001, 5002... (skipping ids in use), which the daemon has to learn: its
/// provisional labels are D001...
pub fn module_ids(s: &crate::mission::scenario::Scenario) -> Vec<u16> {
    if s.spare_ids_listed {
        return s.spare_ids.iter().map(|i| i.0).collect();
    }
    let taken: Vec<u16> = s
        .anchors
        .iter()
        .map(|a| a.id.0)
        .chain(s.spare_ids.iter().map(|i| i.0))
        .collect();
    (0x5001u16..)
        .filter(|id| !taken.contains(id))
        .take(s.spare_ids.len())
        .collect()
}

impl World {
    /// The vehicle at the path's start, the DWM1001 emulator, the surveyed anchors' truth.
    pub(super) fn new(o: &SitlOptions, cfg: &DaemonConfig, ned: NedFromMap) -> World {
        let s = &o.scenario;
        let payload = module_ids(s);
        let mut w = World {
            vehicle: SimVehicle::new(VehicleConfig {
                flavour: o.autopilot,
                system_id: cfg.mavlink.system_id,
                max_speed_m_s: s.speed_m_s.max(0.5),
                max_climb_m_s: 1.0,
                max_accel_m_s2: 3.0,
                offboard_loss_s: 1.0,
                payload,
                start: s.waypoints[0],
                ned,
                endurance_s: o.endurance_s,
                heading_error_deg: o.heading_error_deg,
            }),
            dwm: DwmEmulator::new(DwmConfig {
                calibration: s.ranging,
                range_max_m: s.range_max_m,
                dropout: 0.015,
                update_hz: 10.0,
                seed: o.seed,
            }),
            truth: s
                .anchors
                .iter()
                .map(|a| (a.id.0, [a.position.x, a.position.y, a.z]))
                .collect(),
            port_gone_until: f64::NEG_INFINITY,
            link_down_until: f64::NEG_INFINITY,
            join_delay_s: o.join_delay_s.max(0.0),
            evidence: RunnerEvidence::default(),
        };
        if o.serve_mission {
            w.vehicle.serve_mission(&s.waypoints, s.altitude_m, 0x4D31);
        }
        for (name, v) in &o.params {
            match w.vehicle.params.iter_mut().find(|(n, _, _)| n == name) {
                Some(p) => p.1 = *v,
                None => w.vehicle.params.push((
                    name.clone(),
                    *v,
                    mavlink::dialects::common::MavParamType::MAV_PARAM_TYPE_REAL32,
                )),
            }
        }
        w
    }

    /// Apply fault `f` at `now`. Returns what the runner itself must do.
    pub(super) fn apply(&mut self, f: &Fault, now: f64) -> FaultEffect {
        match &f.kind {
            FaultKind::UwbDropout { duration_s } => self.dwm.silent_until = now + duration_s,
            FaultKind::NlosBurst { anchor, duration_s } => {
                if let Some(id) = parse_id(anchor) {
                    self.dwm.nlos_burst(id, now + duration_s);
                }
            }
            FaultKind::SerialGarbage { bytes } => {
                let g: Vec<u8> = (0..*bytes)
                    .map(|k| (k as u8).wrapping_mul(37).wrapping_add(11))
                    .collect();
                self.dwm.inject(&g);
            }
            FaultKind::SerialVanish { duration_s } => {
                self.port_gone_until = now + duration_s;
                return FaultEffect::CloseSerial; // the daemon reads EOF
            }
            FaultKind::LinkLoss { duration_s } => self.link_down_until = now + duration_s,
            FaultKind::RejectMode => self.vehicle.reject_next_mode = true,
            // The next `times` releases answer FAILED.
            FaultKind::ReleaseFails { times } => self.vehicle.fail_releases = *times,
            FaultKind::MissionUpload => {
                // The operator uploads another mission: two waypoints, a new id.
                let id = self.vehicle.mission_id.wrapping_add(1);
                let other = [Vec2::new(0.0, 0.0), Vec2::new(5.0, 0.0)];
                self.vehicle.serve_mission(&other, 1.5, id);
                self.evidence.missions_uploaded += 1;
            }
            FaultKind::PilotTakeover { duration_s } => {
                self.vehicle.pilot_takeover(now, *duration_s);
            }
            FaultKind::DoubleRelease { id, offset_m } => {
                if let Some(id) = parse_id(id) {
                    self.vehicle.extra_release = Some((id, *offset_m));
                }
            }
            FaultKind::Wind {
                east_m_s,
                north_m_s,
            } => self.vehicle.wind = Vec2::new(*east_m_s, *north_m_s),
            FaultKind::Restart { down_s } => return FaultEffect::RestartAt(now + down_s),
        }
        FaultEffect::None
    }
}

/// What a fault asks of the runner beyond the world.
pub(super) enum FaultEffect {
    None,
    /// The serial device is gone: drop the emulator's end.
    CloseSerial,
    /// Kill the daemon now, start it again at this time.
    RestartAt(f64),
}

/// The faults of a run in time order, released as they fall due.
pub(super) struct FaultScript {
    faults: Vec<Fault>,
    next: usize,
}

impl FaultScript {
    pub(super) fn new(faults: &[Fault]) -> Self {
        let mut faults = faults.to_vec();
        faults.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        Self { faults, next: 0 }
    }

    /// The next fault due at `now`, if any.
    pub(super) fn due(&mut self, now: f64) -> Option<&Fault> {
        let f = self.faults.get(self.next).filter(|f| f.at_s <= now)?;
        self.next += 1;
        Some(f)
    }
}

/// The truth of a flight, sampled every 0.1 s of simulated time: trajectory, heights, the true
/// PDoP of the best 4 and of the tag's nearest 4, the track judged against p^m, and the
/// progress along the path (for the status line).
pub(super) struct TruthRows {
    pub(super) track: TruthTrack,
    pub(super) trajectory: Vec<[f64; 3]>,
    pub(super) heights: Vec<f64>,
    /// `[t, best 4, nearest 4]`, capped.
    pub(super) pdop_rows: Vec<[f64; 3]>,
    pub(super) next_row: f64,
    pub(super) progress: usize,
    /// Per path point, the closest the vehicle came to it in the air (every step), metres.
    pub(super) closest: Vec<f64>,
    /// Times of the airborne rows whose nearest 4 are above p^m (the first 1000).
    pub(super) nearest4_above_at: Vec<f64>,
    pdop_max: f64,
}

impl TruthRows {
    pub(super) fn new(pdop_max: f64, start: Vec2, path_points: usize) -> Self {
        let mut track = TruthTrack::new(pdop_max);
        track.move_to(start);
        Self {
            track,
            trajectory: Vec::new(),
            heights: Vec::new(),
            pdop_rows: Vec::new(),
            next_row: 0.0,
            progress: 0,
            closest: vec![f64::INFINITY; path_points],
            nearest4_above_at: Vec::new(),
            pdop_max,
        }
    }

    /// The vehicle at `pos` at `now` with the anchors on the ground `truth`.
    pub(super) fn sample(
        &mut self,
        now: f64,
        pos: [f64; 3],
        truth: &[(u16, [f64; 3])],
        path: &[Vec2],
        range_max: f64,
    ) {
        let xy = Vec2::new(pos[0], pos[1]);
        self.track.move_to(xy);
        if pos[2] > AIRBORNE_M {
            for (c, q) in self.closest.iter_mut().zip(path) {
                *c = c.min((q - xy).norm());
            }
        }
        if now < self.next_row {
            return;
        }
        self.next_row = now + 0.1;
        let pts: Vec<Vec2> = truth.iter().map(|(_, a)| Vec2::new(a[0], a[1])).collect();
        let p_true = best_pdop(&pts, xy, range_max);
        // What the tag really ranges to: its 4 nearest within rho^m.
        let p_near = selected_pdop(&pts, xy, range_max, Selection::Nearest);
        self.track.row(now, pos[2] > AIRBORNE_M, p_true, p_near);
        if pos[2] > AIRBORNE_M && p_near > self.pdop_max && self.nearest4_above_at.len() < 1000 {
            self.nearest4_above_at.push(now);
        }
        self.trajectory.push([now, pos[0], pos[1]]);
        self.pdop_rows.push([now, capped(p_true), capped(p_near)]);
        self.heights.push(pos[2]);
        while self.progress + 1 < path.len() && (path[self.progress + 1] - xy).norm() < 1.0 {
            self.progress += 1;
        }
    }
}

/// What one step of the world gives the runner.
pub(super) struct Step {
    /// Bytes the DWM1001 emulator writes to the daemon.
    pub(super) serial_out: Option<Vec<u8>>,
    /// Messages the vehicle sends.
    pub(super) mav_out: Vec<mavlink::dialects::common::MavMessage>,
    /// The vehicle's true position (x, y, height).
    pub(super) pos: [f64; 3],
    /// Every anchor on the ground, true positions.
    pub(super) truth: Vec<(u16, [f64; 3])>,
    /// The mission state the daemon last reported.
    pub(super) state: Option<crate::mission::State>,
    pub(super) landed: bool,
    pub(super) flew: bool,
    pub(super) armed: bool,
    /// The scripted pilot handed the vehicle back to the daemon.
    pub(super) handback: bool,
    /// Injected garbage bytes in `serial_out`.
    pub(super) garbage: u64,
}

impl World {
    /// Advance the vehicle and the emulator to `now` by `dt`; released anchors join the truth.
    pub(super) fn step(&mut self, now: f64, dt: f64) -> Step {
        let handback = self.vehicle.scripted_pilot(now, 3.0);
        self.vehicle.step(now, dt);
        let released: Vec<(u16, [f64; 3])> = self
            .vehicle
            .released()
            .iter()
            .filter(|r| now >= r.t + self.join_delay_s)
            .map(|r| (r.id, [r.pos.x, r.pos.y, 0.0]))
            .collect();
        for r in released {
            if !self.truth.iter().any(|(id, _)| *id == r.0) {
                self.truth.push(r);
            }
        }
        let pos = self.vehicle.pos;
        let truth = self.truth.clone();
        self.dwm.tick(now, pos, &truth);
        let polled = self.dwm.garbage_polled;
        let serial_out = self.dwm.poll_output();
        let garbage = self.dwm.garbage_polled - polled;
        let mav_out = std::iter::from_fn(|| self.vehicle.poll()).collect();
        Step {
            serial_out,
            mav_out,
            pos,
            truth,
            state: self.vehicle.companion_state,
            landed: self.vehicle.landed(),
            flew: self.vehicle.ever_flew(),
            armed: self.vehicle.armed(),
            handback,
            garbage,
        }
    }
}

/// The vehicle's end of the MAVLink link: the UDP socket, its decoder, where the daemon is.
pub(super) struct VehicleLink {
    sock: tokio::net::UdpSocket,
    dec: Decoder,
    buf: Vec<u8>,
    peer: Option<std::net::SocketAddr>,
    seq: u8,
}

impl VehicleLink {
    pub(super) fn new(sock: tokio::net::UdpSocket) -> Self {
        Self {
            sock,
            dec: Decoder::new(),
            buf: vec![0u8; 65536],
            peer: None,
            seq: 0,
        }
    }

    /// Datagrams from the daemon at `now` to the vehicle (dropped while the link is down);
    /// the last sender is where the vehicle answers.
    pub(super) fn receive(&mut self, world: &Mutex<World>, now: f64, link_up: bool) {
        while let Ok((n, from)) = self.sock.try_recv_from(&mut self.buf) {
            if !link_up {
                world.lock().expect("world").evidence.datagrams_lost += 1;
                continue;
            }
            self.peer = Some(from);
            self.dec.push(&self.buf[..n]);
            while let Some(d) = self.dec.next(true) {
                if let Decoded::Frame(f) = d {
                    let h = MavHeader {
                        system_id: f.header.system_id,
                        component_id: f.header.component_id,
                        sequence: f.header.sequence,
                    };
                    world.lock().expect("world").vehicle.handle(now, &h, &f.msg);
                }
            }
        }
    }

    /// The vehicle's messages to the daemon, once it has been heard.
    pub(super) fn send(&mut self, msgs: &[mavlink::dialects::common::MavMessage]) {
        let Some(p) = self.peer else { return };
        for m in msgs {
            let b = encode(1, 1, self.seq, m);
            self.seq = self.seq.wrapping_add(1);
            let _ = self.sock.try_send_to(&b, p);
        }
    }
}
