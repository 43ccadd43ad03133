//! `ganpd sitl`: the real daemon (core and drivers, unmodified) against the simulated vehicle
//! and DWM1001, over a loopback UDP socket and an in-process byte stream, on one clock that runs
//! `speedup` times faster than the wall clock. Scripted faults act on the endpoints.

use super::faults::Fault;
use super::report::{Ended, report};
use super::world::{FaultEffect, FaultScript, Step, TruthRows, VehicleLink, World};
use crate::config::{Autopilot as Flavour, DEFAULT_TOML, DaemonConfig, StartMode};
use crate::daemon::clock::Clock;
use crate::daemon::core::Core;
use crate::daemon::run::{self, DriverSettings, SerialIo, SerialOpener, Sinks};
use crate::daemon::state::{self, Loaded, Snapshot};
use crate::math::geometry::{Polyline, Vec2};
use crate::mav::frame::NedFromMap;
use crate::mav::link::Address;
use crate::mission::scenario::Scenario;
use crate::sim::SimReport;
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
    /// A released module joins the UWB network (the tag can range to it) this long after it
    /// leaves the drone, seconds: the reference says "plan for seconds".
    pub join_delay_s: f64,
    /// The simulated battery's flight time from full to empty, seconds.
    pub endurance_s: f64,
    /// The simulated EKF's heading error, degrees ([`super::vehicle::VehicleConfig`]).
    pub heading_error_deg: f64,
    /// Autopilot parameters that differ from the README's settings (NAME, value): a
    /// misconfigured vehicle for `ganpd check`.
    pub params: Vec<(String, f64)>,
    /// The vehicle serves the scenario's path as its mission (global frame around its
    /// GPS_GLOBAL_ORIGIN) and the daemon, given the scenario without `[path]` and
    /// `mission.path_source = "autopilot"`, downloads it.
    pub serve_mission: bool,
    /// Settings of the in-process daemon's configuration, `(dotted key, TOML value)`, applied
    /// over the built-in defaults and SITL's own settings (`ganpd sitl --set`).
    pub config_set: Vec<(String, String)>,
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
            join_delay_s: 2.0,
            endurance_s: 3600.0,
            heading_error_deg: 0.0,
            params: Vec::new(),
            serve_mission: false,
            config_set: Vec::new(),
        }
    }
}

/// A pilot takeover and what the companion asked for around it.
#[derive(Debug, Clone, Serialize)]
pub struct Takeover {
    /// The pilot took the vehicle, simulated seconds.
    pub at_s: f64,
    /// The pilot gave it back, if it did.
    pub handback_s: Option<f64>,
    /// The horizontal setpoint in force just before the takeover (map frame).
    pub before: Option<[f64; 2]>,
    /// The target the mission resumed with: the one before if it was in force at some moment
    /// of the 1.5 s after the handback, else the one in force at their end.
    pub after: Option<[f64; 2]>,
    /// How far the vehicle truly was from `before` at the handback, metres: within the
    /// acceptance radius that target is reached at once and passed on.
    pub handback_off_m: Option<f64>,
}

/// The probability of the bound's quantiles in [`DaemonFigures`]: a flight whose error is
/// above it is one an efficient estimator flies once in a thousand.
pub const BOUND_QUANTILE: f64 = 0.999;

/// The daemon's own figures, beside the truth.
#[derive(Debug, Clone, Serialize)]
pub struct DaemonFigures {
    /// The PANS interface the daemon used (shell, the default, or TLV polling).
    pub interface: crate::dwm::Interface,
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
    /// Anchors in the daemon's map under the address of the module released there (the truth
    /// module nearest to the daemon's drop estimate has that address).
    pub bound_right: usize,
    /// Anchors in the daemon's map whose address is not the module's at that place (a wrong
    /// binding, or a provisional label left in the map), described.
    pub wrong_bindings: Vec<String>,
    /// Ids the daemon kept as an ambiguous release (used by fusion, bound to no drop).
    pub ambiguous_ids: Vec<String>,
    /// Map error RMS against the truth over the dropped anchors bound to a release (the map
    /// error of `metrics.anchor_error_rms_m` without the ambiguous ids), metres.
    pub bound_map_error_rms_m: f64,
    /// The Cramer-Rao bound of that map error for the flight's geometry (the root of the mean
    /// trace over the same anchors, [`crate::nav::bound`]): what any unbiased estimator can
    /// reach, in expectation, from the ranges the tag measured and the releases, metres.
    pub map_bound_rms_m: f64,
    /// The Cramer-Rao bound of the position error RMS over the span of the vision messages
    /// (every 10 Hz epoch the flight determines), metres: the map's bound carried into each
    /// fix, so the part of `vision_error_rms_m` no estimator can remove.
    pub position_bound_rms_m: f64,
    /// Each dropped anchor's bound, (address, the root of its covariance bound's trace in
    /// metres; infinite where nothing measured it), in the truth's order.
    pub anchor_bounds_m: Vec<(String, f64)>,
    /// Its part from each fix's own ranges, the map known (the rest is the map's, common to
    /// many fixes), metres.
    pub position_bound_fix_rms_m: f64,
    /// The [`BOUND_QUANTILE`]-quantile of the map error RMS an efficient estimator draws in
    /// one flight of this geometry (over the anchors of `map_bound_rms_m`): the map's error
    /// is drawn once per flight, so a flight spreads about the bound as a weighted
    /// chi-square ([`crate::nav::bound::MapBound::rms_quantile_m`]), metres.
    pub map_bound_quantile_m: f64,
    /// The same quantile of the map's share of the position error RMS (the fixes' own
    /// noise, averaged over thousands of fixes, does not spread), metres.
    pub position_bound_map_quantile_m: f64,
    /// Each ambiguous id's map error against the module of that address, metres.
    pub ambiguous_errors_m: Vec<(String, f64)>,
    /// Each pilot takeover of the fault script: the companion's target before it and in force
    /// 1.5 s after the handback (the daemon hears the mode in the 1 Hz heartbeat).
    pub takeovers: Vec<Takeover>,
    /// STATUSTEXT lines the vehicle received.
    pub statustext: Vec<String>,
    /// Every OFFBOARD/GUIDED request at the vehicle: (time, accepted).
    pub mode_requests: Vec<(f64, bool)>,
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

/// The `--json` contract: `ganpd simulate`'s, plus `daemon`, `truth` and `faults`.
#[derive(Debug, Clone, Serialize)]
pub struct SitlReport {
    #[serde(flatten)]
    pub sim: SimReport,
    pub daemon: DaemonFigures,
    pub truth: TruthFigures,
    pub faults: Vec<FiredFault>,
}

/// The flight judged on the simulator's truth alone (nothing the daemon says counts).
#[derive(Debug, Clone, Serialize)]
pub struct TruthFigures {
    /// A path point is reached when the vehicle, in the air, came this close to it: the
    /// daemon's acceptance radius plus [`TRUTH_SLACK_M`] for its own position error, plus
    /// [`DRIFT_SLACK_PER_M`] per metre the path goes from the surveyed anchors for the map's
    /// drift along a chain of drops (which ranges cannot see).
    pub acceptance_m: f64,
    /// Points of the resampled path (what the daemon flies, not only the waypoints).
    pub path_points: usize,
    /// Points the vehicle never came within `acceptance_m` of.
    pub path_points_missed: usize,
    /// The first of them: index and the closest the vehicle came, metres.
    pub first_missed: Option<(usize, f64)>,
    /// The farthest closest approach over all points, metres.
    pub worst_approach_m: f64,
    /// Airborne rows (every 0.1 s) where the 4 anchors the tag really ranges to (its nearest 4
    /// within rho^m, true positions) are above p^m.
    pub nearest4_rows_above: usize,
    /// The first of them: time and PDoP.
    pub nearest4_first_above: Option<(f64, f64)>,
    /// The times of the first 1000 of them.
    pub nearest4_above_at: Vec<f64>,
    /// 95th percentile and largest vision position error against the true position, metres.
    pub vision_error_p95_m: f64,
    pub vision_error_max_m: f64,
    /// Largest vision error in the daemon's own map (the fusion's error, no map drift), metres.
    pub vision_error_own_map_max_m: f64,
}

/// Slack on the daemon's acceptance radius when the truth judges a path point reached: the
/// daemon counts a point reached by its own estimate, which is off the truth by its position
/// error (p95 0.07-0.35 m in the shipped flights, the most after two modules fell at one
/// site), so the slack is the bound the suite puts on that error's 95th percentile.
pub const TRUTH_SLACK_M: f64 = 0.5;

/// Slack per metre the path goes from the nearest surveyed anchor, on every judgement of
/// position against the truth: along a chain of drops the map drifts (mostly a rotation)
/// by what each link adds, which ranges cannot see. Measured on the 300 m tunnel in release
/// flights (README "Map accuracy", 2026-12-17), the same seed giving different flights (the
/// daemon's timing changes which epochs it fuses): with the joint estimator's unheard anchors
/// kept (the default), 13 flights, position error RMS 0.04 to 0.31 m, p95 0.07 to 0.54 m,
/// largest 0.17 to 0.79 m, the truth's worst approach to a path point 0.35 to 0.85 m; when it
/// froze them, 13 flights, up to 0.54, 0.96, 1.18 and 1.20 m. 2 mm per metre adds 0.6 m at
/// the tunnel's far end and 0.12 m on the 60 m corridor.
pub const DRIFT_SLACK_PER_M: f64 = 0.002;

/// The farthest `path` goes from its nearest point of `surveyed`, metres (0 without either).
pub fn farthest_from_surveyed(surveyed: &[Vec2], path: &[Vec2]) -> f64 {
    path.iter()
        .map(|q| {
            surveyed
                .iter()
                .map(|a| (a - q).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .filter(|d| d.is_finite())
        .fold(0.0, f64::max)
}

/// One fault of the script and the proof that it fired: what it did to the world.
#[derive(Debug, Clone, Serialize)]
pub struct FiredFault {
    pub at_s: f64,
    /// The fault file's `kind`.
    pub kind: String,
    /// Whether the world shows its effect (a fault whose trigger never matched: false).
    pub fired: bool,
    /// What it did, counted.
    pub evidence: String,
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

/// The daemon's state file, for a restart.
fn restored_state(cfg: &DaemonConfig) -> Result<Option<Snapshot>, String> {
    match state::load(&state::state_path(&cfg.state.dir)) {
        Ok(Loaded::State(s)) => Ok(Some(*s)),
        Ok(Loaded::Fresh) => Ok(None),
        Ok(Loaded::Corrupt { reason, .. }) => Err(format!("state corrupt after restart: {reason}")),
        Err(e) => Err(e.to_string()),
    }
}

/// The serial "device" of an in-process daemon: each open makes a new byte stream and hands
/// the emulator the other end; while the device is unplugged (a fault), opening fails.
fn serial_opener(
    clock: Arc<Clock>,
    world: Arc<Mutex<World>>,
    port_tx: mpsc::UnboundedSender<Box<dyn SerialIo>>,
) -> SerialOpener {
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
}

/// The flight log's path (a new `flight-<unix>.jsonl` in the log directory) and the daemon's
/// sinks.
fn log_sinks(o: &SitlOptions, cfg: &DaemonConfig) -> (PathBuf, Sinks) {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let flight_log = crate::record::new_flight_log(&o.log_dir, unix);
    let sinks = Sinks {
        state_file: state::state_path(&cfg.state.dir),
        flight_log: Some(flight_log.clone()),
        tlog: Some(flight_log.with_extension("tlog")),
        mcap: Some(flight_log.with_extension("mcap")),
        notify_systemd: false,
    };
    (flight_log, sinks)
}

/// For a daemon in another process (`ganpd sim-vehicle`): a pty whose master end the
/// emulator writes, the vehicle on UDP port `p`; says where both are. Returns the slave end,
/// which must stay open while the daemon uses it.
fn serve_pty(
    p: u16,
    o: &SitlOptions,
    cfg: &DaemonConfig,
    port_tx: &mpsc::UnboundedSender<Box<dyn SerialIo>>,
) -> Result<tokio_serial::SerialStream, String> {
    use tokio_serial::SerialPort;
    let (master, slave) = tokio_serial::SerialStream::pair().map_err(|e| format!("pty: {e}"))?;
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
    Ok(slave)
}

/// The emulator's end of a new serial connection: its writer, and a task that reads what the
/// daemon writes into a channel.
fn attach(dev: Box<dyn SerialIo>) -> Device {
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
    (wr, rx)
}

/// Stop the in-process daemon (gracefully, 10 s at most) and return its last state: the
/// snapshot it wrote last, else its state file.
async fn stop_daemon(
    daemon: Option<tokio::task::JoinHandle<std::io::Result<Option<Snapshot>>>>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    cfg: &DaemonConfig,
) -> Result<Option<Snapshot>, String> {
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
    Ok(
        last.or_else(|| match state::load(&state::state_path(&cfg.state.dir)) {
            Ok(Loaded::State(s)) => Some(*s),
            _ => None,
        }),
    )
}

/// The live status line of an interactive `ganpd sitl` (stderr a terminal).
fn status_line(
    now: f64,
    state: Option<crate::mission::State>,
    rows: &TruthRows,
    released: usize,
    path_points: usize,
) {
    eprint!(
        "\r  t {:7.1} s  state {:<10} PDoP(true) {:5.2}  anchors {:2}  progress {:3.0} %  ",
        now,
        state.map_or("-", |c| c.name()),
        rows.pdop_rows.last().map_or(0.0, |r| r[1]),
        released,
        100.0 * rows.progress as f64 / (path_points.max(2) - 1) as f64
    );
}

/// Ctrl-C ends an interactive run with an external daemon (it prints the summary then).
fn ctrl_c_flag(external: bool) -> Arc<std::sync::atomic::AtomicBool> {
    let interrupted = Arc::new(std::sync::atomic::AtomicBool::new(false));
    if external {
        let flag = interrupted.clone();
        tokio::spawn(async move {
            let _ = tokio::signal::ctrl_c().await;
            flag.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    interrupted
}

/// The resampled path the daemon flies, and the simulated time after which a flight that has
/// not ended fails (none with an external daemon).
fn path_and_deadline(o: &SitlOptions) -> Result<(Vec<Vec2>, f64), String> {
    let s = &o.scenario;
    let path = Polyline::new(s.waypoints.clone())
        .map_err(|e| e.to_string())?
        .densify(s.path_spacing_m);
    let t_max = if o.external_port.is_some() {
        f64::INFINITY
    } else {
        120.0 + 8.0 * path.length() / s.speed_m_s.max(0.5)
    };
    Ok((path.points().to_vec(), t_max))
}

/// Wall time the shared clock counts at most between two readings: the runner reads it every
/// 2 ms, so only a pause of the whole machine (or a runner starved that long) is cut short.
const MAX_CLOCK_STEP: Duration = Duration::from_millis(10);

fn daemon_config(
    o: &SitlOptions,
    scenario_path: &Path,
    vehicle_port: u16,
) -> Result<DaemonConfig, String> {
    let mut c: DaemonConfig = toml::from_str(DEFAULT_TOML).expect("built-in defaults");
    c.mission.scenario = scenario_path.to_path_buf();
    c.mission.altitude_m = o.scenario.altitude_m;
    c.mavlink.address = Address::UdpOut(std::net::SocketAddr::from(([127, 0, 0, 1], vehicle_port)));
    c.mavlink.autopilot = o.autopilot;
    c.mavlink.start = StartMode::Auto;
    c.ranging.calibration = o.scenario.ranging;
    c.serial.port = "sitl".into();
    c.serial.interface = o.interface;
    c.serial.tag_id = Some(crate::addr::ShortAddr(0x0C2A));
    c.state.dir = o.log_dir.join("state");
    c.log.dir = o.log_dir.clone();
    c.failsafe.action_after_s = 10.0;
    if o.serve_mission {
        c.mission.path_source = crate::config::PathSource::Autopilot;
    }
    for (k, v) in &o.config_set {
        c = crate::config::with_override(&c, k, v).map_err(|e| e.0)?;
    }
    Ok(c)
}

/// Fly `o`; blocks until the mission ends or the time runs out.
pub fn run_sitl(o: &SitlOptions) -> Result<SitlReport, String> {
    std::fs::create_dir_all(&o.log_dir).map_err(|e| format!("{}: {e}", o.log_dir.display()))?;
    let scen_path = match &o.scenario_path {
        _ if o.serve_mission => {
            let p = o.log_dir.join("scenario-without-path.toml");
            let text = o.scenario.to_toml_without_path();
            std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display()))?;
            p
        }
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
    let cfg = daemon_config(o, scen_path, port)?;
    let ned = NedFromMap::from(&cfg.frame);
    let s = &o.scenario;
    let world = Arc::new(Mutex::new(World::new(o, &cfg, ned)));
    // The serial "device": each open makes a new byte stream; the emulator gets the other end.
    let (port_tx, mut port_rx) = mpsc::unbounded_channel::<Box<dyn SerialIo>>();
    let (flight_log, sinks) = log_sinks(o, &cfg);
    let drivers = DriverSettings {
        mavlink: Address::UdpOut(format!("127.0.0.1:{port}").parse().expect("literal")),
        reconnect_initial_s: cfg.serial.reconnect_initial_s / clock.speedup(),
        reconnect_max_s: cfg.serial.reconnect_max_s / clock.speedup(),
        clock: clock.clone(),
    };
    let start_daemon = |restored: Option<Snapshot>| -> Result<Daemon, String> {
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opener = serial_opener(clock.clone(), world.clone(), port_tx.clone());
        let stop = async move {
            let _ = stop_rx.await;
        };
        if !o.serve_mission {
            let core = Core::new(cfg.clone(), s, None, restored.as_ref())?;
            let h = tokio::spawn(run::run(core, opener, drivers.clone(), sinks.clone(), stop));
            return Ok((h, stop_tx));
        }
        // The path from the vehicle's mission (or the state file's on a restart), then the
        // core, as `ganpd run` does.
        let (cfg, mut s, clock) = (cfg.clone(), s.clone(), clock.clone());
        let (drivers, sinks) = (drivers.clone(), sinks.clone());
        let h = tokio::spawn(async move {
            let io = |e: String| std::io::Error::other(e);
            let d = crate::daemon::download::prepare_path(
                &cfg,
                &mut s,
                restored.as_ref(),
                &clock,
                60.0,
                None,
            )
            .await
            .map_err(io)?;
            let mut core = Core::new(cfg, &s, None, restored.as_ref()).map_err(io)?;
            if let Some(d) = d {
                core.path_downloaded(clock.now(), d.for_core());
            }
            run::run(core, opener, drivers, sinks, stop).await
        });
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
            _pty_slave = Some(serve_pty(p, o, &cfg, &port_tx)?);
            (None, None)
        }
    };
    let mut starts = usize::from(daemon.is_some());
    let interrupted = ctrl_c_flag(o.external_port.is_some());

    let (path_pts, t_max) = path_and_deadline(o)?;
    let mut script = FaultScript::new(&o.faults);

    let mut link = VehicleLink::new(sock);
    let mut device: Option<Device> = None;
    let mut rows = TruthRows::new(s.pdop_max, s.waypoints[0], path_pts.len());
    let mut last_t = 0.0;
    let mut next_status = Instant::now();
    let mut pending_restart: Option<f64> = None;
    let mut handbacks = 0usize;
    let mut airborne_at: Option<f64> = None;
    let mut landing_at: Option<f64> = None;
    let tty = o.status_line && std::io::stderr().is_terminal();
    let mut ticker = tokio::time::interval(Duration::from_millis(2));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let (reason, end_t) = loop {
        ticker.tick().await;
        let now = clock.now();
        let dt = (now - last_t).clamp(0.0, 0.05);
        last_t = now;
        // A new serial connection from the daemon.
        while let Ok(dev) = port_rx.try_recv() {
            world.lock().expect("world").dwm.reconnected();
            device = Some(attach(dev));
        }
        // Faults due now.
        while let Some(f) = script.due(now) {
            // The lock is released before the arms, which take it again.
            let effect = world.lock().expect("world").apply(f, now);
            match effect {
                FaultEffect::None => {}
                FaultEffect::CloseSerial => {
                    if device.take().is_some() {
                        world.lock().expect("world").evidence.serial_closed += 1;
                    }
                }
                FaultEffect::RestartAt(at) => pending_restart = Some(at),
            }
        }
        if let Some(at) = pending_restart {
            if let Some(d) = daemon.as_ref() {
                if !d.is_finished() && stop.as_ref().is_some_and(stop_is_open) {
                    // Killed: the task is dropped without a graceful stop.
                    d.abort();
                    world.lock().expect("world").evidence.daemons_killed += 1;
                    device = None;
                }
            }
            if now >= at {
                pending_restart = None;
                let restored = restored_state(&cfg)?;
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
        link.receive(&world, now, link_up);
        // Physics, ranging, and outputs.
        let Step {
            serial_out,
            mav_out,
            pos,
            truth: truth_pts,
            state,
            landed,
            flew,
            armed,
            handback,
            garbage,
        } = world.lock().expect("world").step(now, dt);
        handbacks += usize::from(handback);
        if let (Some(b), Some((wr, _))) = (serial_out, device.as_mut()) {
            if wr.write_all(&b).await.is_err() {
                device = None;
            } else {
                world.lock().expect("world").evidence.garbage_delivered += garbage;
            }
        }
        if let Some((_, rx)) = device.as_mut() {
            let mut wrote = false;
            while let Ok(b) = rx.try_recv() {
                world.lock().expect("world").dwm.handle_input(now, &b);
                wrote = true;
            }
            // A module answers a request within a millisecond or two: the answer goes out in
            // this tick, not with the next one's measurements (20 simulated ms later at 10x,
            // which in TLV mode put a tick of age on every polled location).
            let answer = wrote
                .then(|| world.lock().expect("world").dwm.poll_output())
                .flatten();
            if let (Some(b), Some((wr, _))) = (answer, device.as_mut()) {
                if wr.write_all(&b).await.is_err() {
                    device = None;
                }
            }
        }
        if link_up {
            link.send(&mav_out);
        }
        // The setpoint stream is judged from the first arrival at flight height to the landing.
        airborne_at = airborne_at.or((pos[2] >= s.altitude_m - 0.2).then_some(now));
        let landing = airborne_at.is_some() && world.lock().expect("world").vehicle.landing();
        landing_at = landing_at.or(landing.then_some(now));
        // The truth, 10 rows per simulated second.
        rows.sample(now, pos, &truth_pts, &path_pts, s.range_max_m);
        if tty && Instant::now() >= next_status {
            next_status = Instant::now() + Duration::from_millis(500);
            let released = world.lock().expect("world").vehicle.released().len();
            status_line(now, state, &rows, released, path_pts.len());
        }
        // Over when the vehicle is down and disarmed after the mission ended, or after a
        // landing the daemon commanded for another reason (a failsafe, the battery).
        let done = flew
            && landed
            && !armed
            && (landing_at.is_some()
                || matches!(
                    state,
                    Some(crate::mission::State::Finished | crate::mission::State::Failed)
                ));
        let why = if done {
            Some(None)
        } else if now > t_max {
            Some(Some(format!(
                "mission not finished after {t_max:.0} s of simulated time"
            )))
        } else if daemon.as_ref().is_some_and(|d| d.is_finished()) && pending_restart.is_none() {
            Some(Some("the daemon stopped".into()))
        } else if interrupted.load(std::sync::atomic::Ordering::SeqCst) {
            Some(Some("interrupted".into()))
        } else {
            None
        };
        if let Some(why) = why {
            break (why, now);
        }
    };
    if tty {
        eprintln!();
    }
    let snapshot = stop_daemon(daemon, stop, &cfg).await?;
    let w = world.lock().expect("world");
    report(
        o,
        &w,
        Ended {
            reason,
            end_t,
            snapshot,
            starts,
            handbacks,
            airborne_at,
            landing_at,
            rows,
            path: path_pts,
            flight_log,
            paused_wall_s: clock.skipped_s(),
            speedup: clock.speedup(),
            wall_s: wall0.elapsed().as_secs_f64(),
            acceptance_m: cfg.mission.acceptance_radius_m,
        },
    )
}

fn stop_is_open(s: &tokio::sync::oneshot::Sender<()>) -> bool {
    !s.is_closed()
}

/// A summary of a SITL run.
pub fn summary(r: &SitlReport) -> String {
    let m = &r.sim.metrics;
    let d = &r.daemon;
    format!(
        "sitl {} ({}): {}\n  anchors dropped {}   distance {:.1} m   mission time {:.1} s (wall {:.1} s, machine paused {:.2} s)\n  max PDoP (true, best 4) {:.3} (limit {:.2})   rows above the limit {}   nearest-4 max {:.2}\n  planning: {} calls, worst {:.1} ms\n  vision error RMS {:.3} m (in the daemon's own map {:.3} m; Cramer-Rao bound {:.3} m) over {} messages; drop error RMS {:.3} m, map error {:.3} m ({} re-estimated after the drop; Cramer-Rao bound {:.3} m, an efficient estimator's flight within {:.3} m at {})\n  setpoints {:.1} Hz, longest gap {:.3} s; daemon starts {}; every dropped anchor in the state file: {}\n  addresses: {} bound to the module released there, {} wrong{}, {} ambiguous\n  truth: {} of {} path points reached within {:.2} m (worst {:.2} m); nearest-4 rows above p^m {}; vision error p95 {:.3} m, max {:.3} m\n{}  flight log {}\n",
        r.sim.scenario,
        crate::sim::planner_flown(&r.sim.planner, &r.daemon.events),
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
        d.position_bound_rms_m,
        d.vision_messages,
        m.drop_error_rms_m,
        m.anchor_error_rms_m,
        m.offsets_corrected,
        d.map_bound_rms_m,
        d.map_bound_quantile_m,
        BOUND_QUANTILE,
        d.setpoint_rate_hz,
        d.setpoint_max_gap_s,
        d.starts,
        d.no_anchor_forgotten,
        d.bound_right,
        d.wrong_bindings.len(),
        if d.wrong_bindings.is_empty() {
            String::new()
        } else {
            format!(" ({})", d.wrong_bindings.join("; "))
        },
        d.ambiguous_ids.len(),
        r.truth.path_points - r.truth.path_points_missed,
        r.truth.path_points,
        r.truth.acceptance_m,
        r.truth.worst_approach_m,
        r.truth.nearest4_rows_above,
        r.truth.vision_error_p95_m,
        r.truth.vision_error_max_m,
        r.faults
            .iter()
            .map(|f| format!(
                "  fault {} at {:.1} s: {} ({})\n",
                f.kind,
                f.at_s,
                if f.fired { "fired" } else { "NEVER FIRED" },
                f.evidence
            ))
            .collect::<String>(),
        d.flight_log
    )
}
