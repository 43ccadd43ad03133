//! `ganpd sitl`: the real daemon (core and drivers, unmodified) against the simulated vehicle
//! and DWM1001, over a loopback UDP socket and an in-process byte stream, on one clock that runs
//! `speedup` times faster than the wall clock. Scripted faults act on the endpoints.

use super::dwm::{DwmConfig, DwmEmulator};
use super::faults::{Fault, FaultKind};
use super::vehicle::{SimVehicle, VehicleConfig};
use crate::addr::ShortAddr;
use crate::config::{Autopilot as Flavour, DEFAULT_TOML, DaemonConfig, StartMode};
use crate::daemon::clock::Clock;
use crate::daemon::core::Core;
use crate::daemon::run::{self, DriverSettings, SerialIo, SerialOpener, Sinks};
use crate::daemon::state::{self, Loaded, Snapshot};
use crate::math::geometry::{Polyline, Vec2};
use crate::math::pdop::best_pdop;
use crate::mav::codec::{Decoded, Decoder, encode};
use crate::mav::frame::NedFromMap;
use crate::mav::link::Address;
use crate::mission::scenario::Scenario;
use crate::nav::anchors::{fmt_id, parse_id};
use crate::record::{Record, TruthRecord};
use crate::sim::{AnchorReport, Metrics, SimReport};
use mavlink::MavHeader;
use serde::Serialize;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;

/// What to fly.
#[derive(Debug, Clone)]
pub struct SitlOptions {
    /// The mission.
    pub scenario: Scenario,
    /// Where the scenario came from (the daemon reads it by path); written to `log_dir` if
    /// the scenario is the embedded default.
    pub scenario_path: Option<PathBuf>,
    /// Autopilot flavour of the simulated vehicle and the daemon.
    pub autopilot: Flavour,
    /// Simulated seconds per wall second.
    pub speedup: f64,
    /// Seed of the DWM1001 noise (the planner's seed is the daemon's `mission.seed`).
    pub seed: u64,
    /// Flight log, state and the daemon's config go here.
    pub log_dir: PathBuf,
    /// Timed faults.
    pub faults: Vec<Fault>,
    /// Print a live status line on a terminal.
    pub status_line: bool,
    /// The PANS interface the daemon uses (the emulator answers both).
    pub interface: crate::dwm::Interface,
    /// Serve the endpoints for a daemon run elsewhere (`ganpd sim-vehicle`) instead of
    /// running one in process: the vehicle listens on this UDP port of 127.0.0.1 and the
    /// DWM1001 is the master side of a pty whose slave path is printed.
    pub external_port: Option<u16>,
}

impl SitlOptions {
    /// A PX4 flight of `scenario` at 10x in shell mode, seed 1, no faults, no status line:
    /// what `ganpd sitl --scenario FILE` flies.
    pub fn new(scenario: Scenario, scenario_path: Option<PathBuf>, log_dir: PathBuf) -> Self {
        Self {
            scenario,
            scenario_path,
            autopilot: Flavour::Px4,
            speedup: 10.0,
            seed: 1,
            log_dir,
            faults: Vec::new(),
            status_line: false,
            interface: crate::dwm::Interface::Shell,
            external_port: None,
        }
    }
}

/// The daemon's own figures, beside the truth.
#[derive(Debug, Clone, Serialize)]
pub struct DaemonFigures {
    /// Longest gap between setpoints the vehicle received while the daemon was running and
    /// the link up, simulated seconds.
    pub setpoint_max_gap_s: f64,
    /// Simulated time the longest gap began at.
    pub setpoint_max_gap_at_s: f64,
    /// Setpoint rate at the vehicle, Hz (simulated time).
    pub setpoint_rate_hz: f64,
    /// RMS of the vision position error at the vehicle, metres: against the true position,
    /// so it includes the drift of the whole anchor map along a chain of drops.
    pub vision_error_rms_m: f64,
    /// RMS of the vision position error against the daemon's own map, metres: the estimate
    /// minus where noise-free ranges to the 4 nearest anchors on the ground put the vehicle
    /// in the map the daemon believes. The fusion's own error, without the map's drift.
    pub vision_error_own_map_rms_m: f64,
    /// Vision messages received.
    pub vision_messages: usize,
    /// Largest true PDoP of the 4 anchors the firmware ranged to (nearest 4), against the
    /// paper's best-4 figure in `metrics.max_pdop`.
    pub max_pdop_nearest4: f64,
    /// Daemon starts (1 + restarts).
    pub starts: usize,
    /// Times the scripted pilot handed the vehicle back to the daemon (OFFBOARD/GUIDED).
    pub pilot_handbacks: usize,
    /// Every dropped anchor is in the final state file.
    pub no_anchor_forgotten: bool,
    /// STATUSTEXT lines the vehicle received.
    pub statustext: Vec<String>,
    /// The flight log.
    pub flight_log: String,
    /// Wall-clock duration, seconds.
    pub wall_s: f64,
    /// Wall seconds the shared clock did not count: pauses of the whole machine longer than
    /// 10 ms (simulated time stops with them; 0 with an external daemon).
    pub paused_wall_s: f64,
    /// Mission events from the flight log.
    pub events: Vec<crate::mission::Event>,
}

/// The `--json` contract: `ganpd simulate`'s, plus `daemon`.
#[derive(Debug, Clone, Serialize)]
pub struct SitlReport {
    #[serde(flatten)]
    pub sim: SimReport,
    pub daemon: DaemonFigures,
}

/// Events the simulated world shares with the runner.
struct World {
    vehicle: SimVehicle,
    dwm: DwmEmulator,
    truth: Vec<(u16, [f64; 3])>,
    port_gone_until: f64,
    link_down_until: f64,
}

/// The emulator's side of the serial line: where it writes, and what the daemon wrote.
type Device = (
    tokio::io::WriteHalf<Box<dyn SerialIo>>,
    mpsc::UnboundedReceiver<Vec<u8>>,
);

/// A running daemon: its task (returning the last snapshot written) and its stop switch.
type Daemon = (
    tokio::task::JoinHandle<std::io::Result<Option<Snapshot>>>,
    tokio::sync::oneshot::Sender<()>,
);

/// Wall time the shared clock counts at most between two readings: the runner reads it every
/// 2 ms, so only a pause of the whole machine (or a runner starved that long) is cut short.
const MAX_CLOCK_STEP: Duration = Duration::from_millis(10);

fn daemon_config(o: &SitlOptions, scenario_path: &Path, vehicle_port: u16) -> DaemonConfig {
    let mut c: DaemonConfig = toml::from_str(DEFAULT_TOML).expect("built-in defaults");
    c.mission.scenario = scenario_path.to_path_buf();
    c.mission.altitude_m = o.scenario.altitude_m;
    c.mavlink.address = Address::UdpOut(std::net::SocketAddr::from(([127, 0, 0, 1], vehicle_port)));
    c.mavlink.autopilot = o.autopilot;
    c.mavlink.start = StartMode::Auto;
    c.ranging.calibration = o.scenario.ranging;
    c.serial.port = "sitl".into();
    c.serial.interface = o.interface;
    c.serial.tag_id = Some("0C2A".into());
    c.state.dir = o.log_dir.join("state");
    c.log.dir = o.log_dir.clone();
    c.failsafe.action_after_s = 10.0;
    c
}

/// Fly `o`; blocks until the mission ends or the time runs out.
pub fn run_sitl(o: &SitlOptions) -> Result<SitlReport, String> {
    std::fs::create_dir_all(&o.log_dir).map_err(|e| format!("{}: {e}", o.log_dir.display()))?;
    let scen_path = match &o.scenario_path {
        Some(p) => p.clone(),
        None => {
            let p = o.log_dir.join("scenario.toml");
            let text = o.scenario.to_toml();
            std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display()))?;
            p
        }
    };
    let state_dir = o.log_dir.join("state");
    let _ = std::fs::remove_dir_all(&state_dir);
    // One thread for the daemon's drivers and the endpoints, as `ganpd run` has one for its
    // drivers: a stall of that thread stops both, so the shared clock (which skips pauses)
    // sees it. With a thread each, a stall of only the daemon's read as a setpoint gap.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    rt.block_on(fly(o, &scen_path))
}

async fn fly(o: &SitlOptions, scen_path: &Path) -> Result<SitlReport, String> {
    let wall0 = Instant::now();
    // One clock for the daemon and the endpoints. A daemon in another process (`ganpd
    // sim-vehicle`) reads the wall clock, so the endpoints then must too: no pause there.
    let max_step = o.external_port.is_none().then_some(MAX_CLOCK_STEP);
    let clock = Arc::new(Clock::new(o.speedup.max(0.1), max_step));
    let sock = tokio::net::UdpSocket::bind(("127.0.0.1", o.external_port.unwrap_or(0)))
        .await
        .map_err(|e| format!("127.0.0.1:{}: {e}", o.external_port.unwrap_or(0)))?;
    let port = sock.local_addr().map_err(|e| e.to_string())?.port();
    let cfg = daemon_config(o, scen_path, port);
    let ned = NedFromMap::from(&cfg.frame);
    let s = &o.scenario;
    let payload: Vec<u16> = s.spare_ids.iter().filter_map(|i| parse_id(i)).collect();
    let world = Arc::new(Mutex::new(World {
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
            endurance_s: 3600.0,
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
            .map(|a| {
                (
                    parse_id(&a.id).expect("validated"),
                    [a.position.x, a.position.y, a.z],
                )
            })
            .collect(),
        port_gone_until: f64::NEG_INFINITY,
        link_down_until: f64::NEG_INFINITY,
    }));
    // The serial "device": each open makes a new byte stream; the emulator gets the other end.
    let (port_tx, mut port_rx) = mpsc::unbounded_channel::<Box<dyn SerialIo>>();
    let make_opener = |world: Arc<Mutex<World>>,
                       port_tx: mpsc::UnboundedSender<Box<dyn SerialIo>>|
     -> SerialOpener {
        let clock = clock.clone();
        Box::new(move || {
            let gone = {
                let w = world.lock().expect("world");
                clock.now() < w.port_gone_until
            };
            let res = if gone {
                Err(std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "sitl: no such device (unplugged)",
                ))
            } else {
                let (daemon_end, device_end) = tokio::io::duplex(1 << 16);
                let _ = port_tx.send(Box::new(device_end));
                Ok(Box::new(daemon_end) as Box<dyn SerialIo>)
            };
            Box::pin(async move { res })
        })
    };
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let flight_log = o.log_dir.join(format!("flight-{unix}.jsonl"));
    let sinks = Sinks {
        state_file: state::state_path(&cfg.state.dir),
        flight_log: Some(flight_log.clone()),
        tlog: Some(flight_log.with_extension("tlog")),
        mcap: Some(flight_log.with_extension("mcap")),
        notify_systemd: false,
    };
    let drivers = DriverSettings {
        mavlink: Address::UdpOut(format!("127.0.0.1:{port}").parse().expect("literal")),
        reconnect_initial_s: cfg.serial.reconnect_initial_s / clock.speedup(),
        reconnect_max_s: cfg.serial.reconnect_max_s / clock.speedup(),
        clock: clock.clone(),
    };
    let start_daemon = |restored: Option<Snapshot>| -> Result<Daemon, String> {
        let core = Core::new(cfg.clone(), s, None, restored.as_ref())?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opener = make_opener(world.clone(), port_tx.clone());
        let h = tokio::spawn(run::run(
            core,
            opener,
            drivers.clone(),
            sinks.clone(),
            async move {
                let _ = stop_rx.await;
            },
        ));
        Ok((h, stop_tx))
    };
    // In process: start the daemon. External: a pty for its serial port, and wait for it.
    let mut _pty_slave = None;
    let (mut daemon, mut stop) = match o.external_port {
        None => {
            let (d, st) = start_daemon(None)?;
            (Some(d), Some(st))
        }
        Some(p) => {
            let (master, slave) =
                tokio_serial::SerialStream::pair().map_err(|e| format!("pty: {e}"))?;
            use tokio_serial::SerialPort;
            let name = slave.name().unwrap_or_else(|| "?".into());
            println!("serial device: {name}");
            println!(
                "mavlink: the vehicle listens on udp 127.0.0.1:{p} (mavlink.address = \"udpout:127.0.0.1:{p}\", system id {})",
                cfg.mavlink.system_id
            );
            println!(
                "autopilot: {:?}; Ctrl-C ends the run and prints the summary",
                o.autopilot
            );
            let _ = port_tx.send(Box::new(master));
            _pty_slave = Some(slave);
            (None, None)
        }
    };
    let mut starts = usize::from(daemon.is_some());
    let interrupted = Arc::new(std::sync::atomic::AtomicBool::new(false));
    if o.external_port.is_some() {
        let flag = interrupted.clone();
        tokio::spawn(async move {
            let _ = tokio::signal::ctrl_c().await;
            flag.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }

    let path = Polyline::new(s.waypoints.clone())
        .map_err(|e| e.to_string())?
        .densify(s.path_spacing_m);
    let path_pts: Vec<Vec2> = path.points().to_vec();
    let t_max = if o.external_port.is_some() {
        f64::INFINITY
    } else {
        120.0 + 8.0 * path.length() / s.speed_m_s.max(0.5)
    };
    let mut faults = o.faults.clone();
    faults.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    let mut fault_k = 0;

    let mut dec = Decoder::new();
    let mut peer: Option<std::net::SocketAddr> = None;
    let mut seq = 0u8;
    let mut buf = vec![0u8; 65536];
    let mut device: Option<Device> = None;
    let mut trajectory = Vec::new();
    let mut heights: Vec<f64> = Vec::new();
    let mut pdop_rows = Vec::new();
    let (mut distance, mut max_pdop, mut violations, mut max_near) = (0.0, 0.0f64, 0usize, 0.0f64);
    let mut next_row = 0.0;
    let mut last_t = 0.0;
    let mut last_xy = Vec2::new(s.waypoints[0].x, s.waypoints[0].y);
    let mut progress = 0usize;
    let mut next_status = Instant::now();
    let mut pending_restart: Option<f64> = None;
    let mut handbacks = 0usize;
    let mut airborne_at: Option<f64> = None;
    let mut landing_at: Option<f64> = None;
    let tty = o.status_line && std::io::stderr().is_terminal();
    let mut reason: Option<String> = None;
    let mut ticker = tokio::time::interval(Duration::from_millis(2));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let end_t;
    loop {
        ticker.tick().await;
        let now = clock.now();
        let dt = (now - last_t).clamp(0.0, 0.05);
        last_t = now;
        // A new serial connection from the daemon.
        while let Ok(dev) = port_rx.try_recv() {
            let (mut rd, wr) = tokio::io::split(dev);
            let (tx, rx) = mpsc::unbounded_channel();
            tokio::spawn(async move {
                let mut b = vec![0u8; 4096];
                while let Ok(n) = rd.read(&mut b).await {
                    if n == 0 || tx.send(b[..n].to_vec()).is_err() {
                        break;
                    }
                }
            });
            world.lock().expect("world").dwm.reconnected();
            device = Some((wr, rx));
        }
        // Faults due now.
        while fault_k < faults.len() && faults[fault_k].at_s <= now {
            let f = faults[fault_k].clone();
            fault_k += 1;
            let mut w = world.lock().expect("world");
            match f.kind {
                FaultKind::UwbDropout { duration_s } => w.dwm.silent_until = now + duration_s,
                FaultKind::NlosBurst { anchor, duration_s } => {
                    if let Some(id) = parse_id(&anchor) {
                        w.dwm.nlos_burst(id, now + duration_s);
                    }
                }
                FaultKind::SerialGarbage { bytes } => {
                    let g: Vec<u8> = (0..bytes)
                        .map(|k| (k as u8).wrapping_mul(37).wrapping_add(11))
                        .collect();
                    w.dwm.inject(&g);
                }
                FaultKind::SerialVanish { duration_s } => {
                    w.port_gone_until = now + duration_s;
                    device = None; // the daemon reads EOF
                }
                FaultKind::LinkLoss { duration_s } => w.link_down_until = now + duration_s,
                FaultKind::RejectMode => w.vehicle.reject_next_mode = true,
                FaultKind::ReleaseFails { times } => {
                    // The next `times` releases answer FAILED.
                    w.vehicle.fail_releases = times;
                }
                FaultKind::Wind {
                    east_m_s,
                    north_m_s,
                } => w.vehicle.wind = Vec2::new(east_m_s, north_m_s),
                FaultKind::Restart { down_s } => pending_restart = Some(now + down_s),
            }
        }
        if let Some(at) = pending_restart {
            if let Some(d) = daemon.as_ref() {
                if !d.is_finished() && stop.as_ref().is_some_and(stop_is_open) {
                    // Killed: the task is dropped without a graceful stop.
                    d.abort();
                    device = None;
                }
            }
            if now >= at {
                pending_restart = None;
                let restored = match state::load(&state::state_path(&cfg.state.dir)) {
                    Ok(Loaded::State(s)) => Some(*s),
                    Ok(Loaded::Fresh) => None,
                    Ok(Loaded::Corrupt { reason, .. }) => {
                        return Err(format!("state corrupt after restart: {reason}"));
                    }
                    Err(e) => return Err(e.to_string()),
                };
                if o.external_port.is_none() {
                    let (d, st) = start_daemon(restored)?;
                    daemon = Some(d);
                    stop = Some(st);
                    starts += 1;
                }
            }
        }
        // MAVLink in.
        let link_up = now >= world.lock().expect("world").link_down_until;
        while let Ok((n, from)) = sock.try_recv_from(&mut buf) {
            if !link_up {
                continue;
            }
            peer = Some(from);
            dec.push(&buf[..n]);
            while let Some(d) = dec.next(true) {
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
        // Physics, ranging, and outputs.
        let (serial_out, mav_out, pos, truth_pts, state, landed, flew, armed) = {
            let mut w = world.lock().expect("world");
            if w.vehicle.scripted_pilot(now, 3.0) {
                handbacks += 1;
            }
            w.vehicle.step(now, dt);
            let released: Vec<(u16, [f64; 3])> = w
                .vehicle
                .released()
                .iter()
                .map(|r| (r.id, [r.pos.x, r.pos.y, 0.0]))
                .collect();
            for r in released {
                if !w.truth.iter().any(|(id, _)| *id == r.0) {
                    w.truth.push(r);
                }
            }
            let pos = w.vehicle.pos;
            let truth = w.truth.clone();
            w.dwm.tick(now, pos, &truth);
            let so = w.dwm.poll_output();
            let mut mo = Vec::new();
            while let Some(m) = w.vehicle.poll() {
                mo.push(m);
            }
            (
                so,
                mo,
                pos,
                truth,
                w.vehicle.companion_state,
                w.vehicle.landed(),
                w.vehicle.ever_flew(),
                w.vehicle.armed(),
            )
        };
        if let (Some(b), Some((wr, _))) = (serial_out, device.as_mut()) {
            if wr.write_all(&b).await.is_err() {
                device = None;
            }
        }
        if let Some((_, rx)) = device.as_mut() {
            while let Ok(b) = rx.try_recv() {
                world.lock().expect("world").dwm.handle_input(now, &b);
            }
        }
        if link_up {
            if let Some(p) = peer {
                for m in &mav_out {
                    let b = encode(1, 1, seq, m);
                    seq = seq.wrapping_add(1);
                    let _ = sock.try_send_to(&b, p);
                }
            }
        }
        if airborne_at.is_none() && pos[2] >= s.altitude_m - 0.2 {
            airborne_at = Some(now);
        }
        if landing_at.is_none()
            && airborne_at.is_some()
            && world.lock().expect("world").vehicle.landing()
        {
            landing_at = Some(now);
        }
        // The truth, 10 rows per simulated second.
        let xy = Vec2::new(pos[0], pos[1]);
        distance += (xy - last_xy).norm();
        last_xy = xy;
        if now >= next_row {
            next_row = now + 0.1;
            let pts: Vec<Vec2> = truth_pts
                .iter()
                .map(|(_, a)| Vec2::new(a[0], a[1]))
                .collect();
            let airborne = pos[2] > 0.3;
            let p_true = best_pdop(&pts, xy, s.range_max_m);
            let mut near: Vec<Vec2> = pts.clone();
            near.sort_by(|a, b| (a - xy).norm().total_cmp(&(b - xy).norm()));
            near.truncate(4);
            let p_near = crate::math::pdop::pdop(&near, xy);
            if airborne {
                max_pdop = max_pdop.max(p_true);
                max_near = max_near.max(p_near);
                if p_true > s.pdop_max {
                    violations += 1;
                }
            }
            trajectory.push([now, pos[0], pos[1]]);
            pdop_rows.push([now, cap(p_true), cap(p_near)]);
            heights.push(pos[2]);
            while progress + 1 < path_pts.len() && (path_pts[progress + 1] - xy).norm() < 1.0 {
                progress += 1;
            }
        }
        if tty && Instant::now() >= next_status {
            next_status = Instant::now() + Duration::from_millis(500);
            let st = state.map_or("-".to_string(), |c| c.name().to_string());
            let w = world.lock().expect("world");
            eprint!(
                "\r  t {:7.1} s  state {:<10} PDoP(true) {:5.2}  anchors {:2}  progress {:3.0} %  ",
                now,
                st,
                pdop_rows.last().map_or(0.0, |r| r[1]),
                w.vehicle.released().len(),
                100.0 * progress as f64 / (path_pts.len().max(2) - 1) as f64
            );
        }
        let done = flew
            && landed
            && !armed
            && matches!(
                state,
                Some(crate::mission::State::Finished | crate::mission::State::Failed)
            );
        if done {
            end_t = now;
            break;
        }
        if now > t_max {
            reason = Some(format!(
                "mission not finished after {t_max:.0} s of simulated time"
            ));
            end_t = now;
            break;
        }
        if daemon.as_ref().is_some_and(|d| d.is_finished()) && pending_restart.is_none() {
            reason = Some("the daemon stopped".into());
            end_t = now;
            break;
        }
        if interrupted.load(std::sync::atomic::Ordering::SeqCst) {
            reason = Some("interrupted".into());
            end_t = now;
            break;
        }
    }
    if tty {
        eprintln!();
    }
    if let Some(st) = stop {
        let _ = st.send(());
    }
    let last = match daemon {
        Some(d) => match tokio::time::timeout(Duration::from_secs(10), d).await {
            Ok(Ok(Ok(s))) => s,
            Ok(Ok(Err(e))) => return Err(format!("daemon: {e}")),
            _ => None,
        },
        None => None,
    };
    let snapshot = last.or_else(|| match state::load(&state::state_path(&cfg.state.dir)) {
        Ok(Loaded::State(s)) => Some(*s),
        _ => None,
    });
    let w = world.lock().expect("world");
    let v = &w.vehicle;
    let completed = reason.is_none() && v.companion_state == Some(crate::mission::State::Finished);
    if reason.is_none() && !completed {
        reason = Some(format!(
            "the daemon ended in state {}",
            v.companion_state.map_or("-", |s| s.name())
        ));
    }
    // The daemon's belief about every anchor, from its state file.
    let dropped: Vec<crate::daemon::state::DroppedRecord> = snapshot
        .as_ref()
        .map(|s| s.dropped.clone())
        .unwrap_or_default();
    let mut anchors = Vec::new();
    let (mut drop_e2, mut map_e2, mut corrected) = (0.0, 0.0, 0usize);
    for (id, a) in &w.truth {
        let rec = dropped.iter().find(|r| parse_id(&r.id) == Some(*id));
        if let Some(r) = rec {
            let corr = matches!(
                r.offset,
                crate::nav::anchors::OffsetStatus::Corrected { .. }
            );
            corrected += usize::from(corr);
            drop_e2 += (r.estimate[0] - a[0]).powi(2) + (r.estimate[1] - a[1]).powi(2);
            map_e2 += (r.position[0] - a[0]).powi(2) + (r.position[1] - a[1]).powi(2);
            anchors.push(AnchorReport::dropped(
                fmt_id(*id),
                (a[0], a[1]),
                (r.estimate[0], r.estimate[1]),
                corr.then_some((r.position[0], r.position[1])),
                Some(r.t),
            ));
        } else {
            // Released by the vehicle but not in the daemon's map (a lost drop), or surveyed.
            let released = v.released().iter().find(|r| r.id == *id);
            anchors.push(AnchorReport {
                deployed: released.is_some(),
                t: released.map(|r| r.t),
                ..AnchorReport::surveyed(fmt_id(*id), a[0], a[1])
            });
        }
    }
    let no_anchor_forgotten = v
        .released()
        .iter()
        .all(|r| dropped.iter().any(|d| parse_id(&d.id) == Some(r.id)));
    let n_drop = dropped.len();
    let rms = |s2: f64, n: usize| if n == 0 { 0.0 } else { (s2 / n as f64).sqrt() };
    let log = crate::record::read_file(&flight_log).unwrap_or_else(|_| crate::record::Log {
        records: Vec::new(),
        unread: Vec::new(),
    });
    let lat: Vec<f64> = log
        .iter()
        .filter_map(|r| match r {
            Record::PlanResult { latency_ms, .. } => Some(latency_ms / clock.speedup()),
            _ => None,
        })
        .collect();
    let fix_failures = log
        .iter()
        .filter(|r| matches!(r, Record::NoFix { .. }))
        .count();
    let events: Vec<crate::mission::Event> = log
        .iter()
        .filter_map(|r| match r {
            Record::Mission { event } => Some(event.clone()),
            _ => None,
        })
        .collect();
    // Setpoint gaps while the daemon ran and the link was up: the faults' windows excluded.
    let excluded: Vec<(f64, f64)> = o
        .faults
        .iter()
        .filter_map(|f| match f.kind {
            FaultKind::LinkLoss { duration_s } => Some((f.at_s, f.at_s + duration_s + 1.0)),
            FaultKind::Restart { down_s } => Some((f.at_s, f.at_s + down_s + 5.0)),
            _ => None,
        })
        .collect();
    // From the first arrival at flight height (ArduPilot climbs on NAV_TAKEOFF without
    // setpoints, on purpose) to the landing command (the stream stops, on purpose).
    let sp = &v.setpoint_times;
    let (mut max_gap, mut max_gap_at) = (0.0f64, 0.0);
    for w2 in sp.windows(2) {
        let (a, b) = (w2[0], w2[1]);
        if airborne_at.is_none_or(|t| a < t) || landing_at.is_some_and(|t| b > t) {
            continue;
        }
        if excluded.iter().any(|(x, y)| a < *y && b > *x) {
            continue;
        }
        // Landing: the daemon stops streaming on purpose.
        if b - a > max_gap {
            (max_gap, max_gap_at) = (b - a, a);
        }
    }
    let sp_rate = if sp.len() > 1 {
        (sp.len() - 1) as f64 / (sp[sp.len() - 1] - sp[0]).max(1e-9)
    } else {
        0.0
    };
    let verr: Vec<f64> = v
        .vision_samples
        .iter()
        .map(|(_, est, truth)| (est - truth).norm())
        .collect();
    let vrms = rms(verr.iter().map(|e| e * e).sum(), verr.len());
    let map_err = vision_error_in_own_map(
        &v.vision_samples,
        &w.truth,
        v.released(),
        &dropped,
        s.range_max_m,
    );
    let map_rms = rms(map_err.iter().map(|e| e * e).sum(), map_err.len());
    write_truth(
        &flight_log.with_extension("truth.jsonl"),
        &trajectory,
        &pdop_rows,
        &heights,
        &w.truth,
        v.released(),
    )?;
    let sim = SimReport {
        scenario: s.name.clone(),
        planner: "ganp".into(),
        seed: o.seed,
        pdop_max: s.pdop_max,
        anchors,
        trajectory,
        pdop: pdop_rows,
        path: path_pts.iter().map(|p| [p.x, p.y]).collect(),
        metrics: Metrics {
            anchors_deployed: v.released().len(),
            distance_m: distance,
            max_pdop: cap(max_pdop),
            violations,
            planning_ms_total: lat.iter().sum(),
            planning_ms_max: lat.iter().copied().fold(0.0, f64::max),
            completed,
            mission_time_s: end_t,
            planning_calls: lat.len(),
            position_error_rms_m: vrms,
            anchor_error_rms_m: rms(map_e2, n_drop),
            drop_error_rms_m: rms(drop_e2, n_drop),
            offsets_corrected: corrected,
            fix_failures,
        },
        reason,
        events: Vec::new(),
    };
    Ok(SitlReport {
        sim,
        daemon: DaemonFigures {
            setpoint_max_gap_s: max_gap,
            setpoint_max_gap_at_s: max_gap_at,
            setpoint_rate_hz: sp_rate,
            vision_error_rms_m: vrms,
            vision_error_own_map_rms_m: map_rms,
            vision_messages: verr.len(),
            max_pdop_nearest4: cap(max_near),
            starts,
            pilot_handbacks: handbacks,
            no_anchor_forgotten,
            statustext: v.statustext.iter().map(|(_, t)| t.clone()).collect(),
            flight_log: flight_log.display().to_string(),
            wall_s: wall0.elapsed().as_secs_f64(),
            paused_wall_s: clock.skipped_s(),
            events,
        },
    })
}

/// The simulator's truth beside the flight record, for `ganpd review`: `flight-<unix>.truth.jsonl`
/// with one `truth_anchor` line per anchor on the ground (surveyed, or released with its time)
/// and one `truth` line per 0.1 s: true position, height, the true PDoP of the best 4 anchors
/// and of the nearest 4 (the ones the firmware ranges to).
fn write_truth(
    path: &Path,
    trajectory: &[[f64; 3]],
    pdop_rows: &[[f64; 3]],
    heights: &[f64],
    anchors: &[(u16, [f64; 3])],
    released: &[super::vehicle::Released],
) -> Result<(), String> {
    use std::io::Write;
    let err = |e: std::io::Error| format!("{}: {e}", path.display());
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(err)?);
    let put = |w: &mut std::io::BufWriter<std::fs::File>, r: &TruthRecord| {
        let line = serde_json::to_string(r).map_err(std::io::Error::other);
        line.and_then(|l| writeln!(w, "{l}")).map_err(err)
    };
    for (id, a) in anchors {
        let t = released.iter().find(|r| r.id == *id).map(|r| r.t);
        let line = TruthRecord::TruthAnchor {
            id: ShortAddr(*id),
            x: a[0],
            y: a[1],
            released_at: t,
        };
        put(&mut w, &line)?;
    }
    for ((p, d), z) in trajectory.iter().zip(pdop_rows).zip(heights) {
        let line = TruthRecord::Truth {
            t: p[0],
            x: p[1],
            y: p[2],
            z: *z,
            pdop: d[1],
            pdop_nearest: d[2],
        };
        put(&mut w, &line)?;
    }
    w.flush().map_err(err)
}

/// For each vision sample, the estimate's distance from where noise-free horizontal ranges to
/// the (up to) 4 nearest anchors on the ground within `range_max` put the vehicle in the
/// believed map (surveyed anchors where surveyed, dropped ones where the daemon's state has
/// them). Samples with fewer than 3 such anchors are left out.
fn vision_error_in_own_map(
    samples: &[(f64, Vec2, Vec2)],
    truth: &[(u16, [f64; 3])],
    released: &[super::vehicle::Released],
    dropped: &[crate::daemon::state::DroppedRecord],
    range_max: f64,
) -> Vec<f64> {
    use crate::math::multilateration::{RangeObs, RefineOptions, refine};
    let anchors: Vec<(Option<f64>, Vec2, Vec2)> = truth
        .iter()
        .map(|(id, a)| {
            let at = Vec2::new(a[0], a[1]);
            let t = released.iter().find(|r| r.id == *id).map(|r| r.t);
            let believed = dropped
                .iter()
                .find(|d| parse_id(&d.id) == Some(*id))
                .map_or(at, |d| Vec2::new(d.position[0], d.position[1]));
            (t, at, believed)
        })
        .collect();
    let mut out = Vec::with_capacity(samples.len());
    let mut near: Vec<(f64, Vec2)> = Vec::new();
    for (t, est, pos) in samples {
        near.clear();
        near.extend(
            anchors
                .iter()
                .filter(|(tr, ..)| tr.is_none_or(|tr| tr <= *t))
                .map(|(_, at, b)| ((at - pos).norm(), *b))
                .filter(|(d, _)| *d <= range_max),
        );
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(4);
        if near.len() < 3 {
            continue;
        }
        let obs: Vec<RangeObs> = near
            .iter()
            .map(|(d, b)| RangeObs {
                anchor: *b,
                range_m: *d,
                sigma_m: 1.0,
            })
            .collect();
        if let Ok(r) = refine(&obs, *est, RefineOptions::default()) {
            out.push((est - r.fix.position).norm());
        }
    }
    out
}

fn stop_is_open(s: &tokio::sync::oneshot::Sender<()>) -> bool {
    !s.is_closed()
}

fn cap(v: f64) -> f64 {
    if v.is_finite() { v.min(99.0) } else { 99.0 }
}

/// A summary of a SITL run.
pub fn summary(r: &SitlReport) -> String {
    let m = &r.sim.metrics;
    let d = &r.daemon;
    format!(
        "sitl {} ({}): {}\n  anchors dropped {}   distance {:.1} m   mission time {:.1} s (wall {:.1} s, machine paused {:.2} s)\n  max PDoP (true, best 4) {:.3} (limit {:.2})   rows above the limit {}   nearest-4 max {:.2}\n  planning: {} calls, worst {:.1} ms\n  vision error RMS {:.3} m (in the daemon's own map {:.3} m) over {} messages; drop error RMS {:.3} m, map error {:.3} m ({} corrected)\n  setpoints {:.1} Hz, longest gap {:.3} s; daemon starts {}; every dropped anchor in the state file: {}\n  flight log {}\n",
        r.sim.scenario,
        r.sim.planner,
        if m.completed {
            "completed".to_string()
        } else {
            format!("not completed: {}", r.sim.reason.as_deref().unwrap_or("?"))
        },
        m.anchors_deployed,
        m.distance_m,
        m.mission_time_s,
        d.wall_s,
        d.paused_wall_s,
        m.max_pdop,
        r.sim.pdop_max,
        m.violations,
        d.max_pdop_nearest4,
        m.planning_calls,
        m.planning_ms_max,
        d.vision_error_rms_m,
        d.vision_error_own_map_rms_m,
        d.vision_messages,
        m.drop_error_rms_m,
        m.anchor_error_rms_m,
        m.offsets_corrected,
        d.setpoint_rate_hz,
        d.setpoint_max_gap_s,
        d.starts,
        d.no_anchor_forgotten,
        d.flight_log
    )
}
