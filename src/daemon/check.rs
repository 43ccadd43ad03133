//! `ganpd check`: the preflight check. It reads the configuration and the mission as `ganpd run`
//! would, opens the serial port and drives the same DWM1001 session until location updates
//! arrive, waits for the autopilot's heartbeat on the configured link, reads the parameters a
//! GNSS-denied UWB flight needs ([`crate::mav::preflight`]) and prints one line per check: ok,
//! warning or failed, with the reason and the fix. Exit 0 when nothing failed, 1 otherwise,
//! 78 for a configuration error (as `ganpd run`).

use super::run::{Mav, open_mavlink, recv_mav, send_mav, serial_port_opener};
use super::service::{prepare, signing_from_config};
use crate::config::{Autopilot, DaemonConfig, EX_CONFIG, PathSource};
use crate::dwm::session::{Session, SessionEvent, SessionSettings};
use crate::dwm::shell::SessionTiming;
use crate::mav::autopilot::Flavour;
use crate::mav::codec::{Decoded, Decoder, encode};
use crate::mav::link::Address;
use crate::mav::preflight::{Expect, Finding, Level, ParamReader, judge, parameters};
use crate::mission::scenario::Scenario;
use crate::nav::anchors::fmt_id;
use mavlink::dialects::common::{MavAutopilot, MavMessage, MavState};
use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// How long each check waits.
#[derive(Debug, Clone, Copy)]
pub struct Waits {
    /// For location updates from the DWM1001, seconds.
    pub serial_s: f64,
    /// For the autopilot's heartbeat, seconds.
    pub heartbeat_s: f64,
}

impl Default for Waits {
    fn default() -> Self {
        Self {
            serial_s: 6.0,
            heartbeat_s: 10.0,
        }
    }
}

/// Run every check, print the lines, return the exit code.
pub fn main(config_file: Option<&Path>, waits: Waits) -> u8 {
    let (cfg, scenario, _) = match prepare(config_file) {
        Ok(p) => p,
        Err(stop) => {
            println!(
                "{}",
                Finding::new(Level::Failed, "configuration", stop.message)
            );
            return EX_CONFIG;
        }
    };
    let mut lines = vec![
        Finding::new(
            Level::Ok,
            "configuration",
            match config_file {
                Some(p) => format!("{} (over the built-in defaults)", p.display()),
                None => "the built-in defaults and /etc/ganpd/ganpd.toml if present".into(),
            },
        ),
        mission_line(&cfg, &scenario),
    ];
    for l in &lines {
        println!("{l}");
    }
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            println!("{}", Finding::new(Level::Failed, "runtime", e.to_string()));
            return 1;
        }
    };
    let serial = rt.block_on(check_serial(&cfg, &scenario, waits.serial_s));
    serial.iter().for_each(|l| println!("{l}"));
    let mut autopilot = rt.block_on(check_autopilot(&cfg, waits.heartbeat_s));
    let heard = autopilot
        .iter()
        .any(|l| l.what == "heartbeat" && l.level == Level::Ok);
    if cfg.mission.path_source == PathSource::Autopilot && heard {
        autopilot.extend(rt.block_on(check_mission(&cfg)));
    }
    autopilot.iter().for_each(|l| println!("{l}"));
    lines.extend(serial);
    lines.extend(autopilot);
    let failed = lines.iter().filter(|l| l.level == Level::Failed).count();
    let warned = lines.iter().filter(|l| l.level == Level::Warning).count();
    println!(
        "{} checks: {} failed, {} warnings",
        lines.len(),
        failed,
        warned
    );
    u8::from(failed > 0)
}

/// `mission.path_source = "autopilot"`: the mission downloads and gives a path, as it will at
/// start-up.
async fn check_mission(cfg: &DaemonConfig) -> Vec<Finding> {
    let clock = super::clock::Clock::wall();
    let mut signing = check_signing(cfg).ok().flatten();
    match super::download::download_path(cfg, &clock, 20.0, signing.as_mut()).await {
        Ok(d) => {
            let w = &d.path.waypoints;
            let len = crate::math::geometry::arc_length(w);
            let mut out = vec![Finding::new(
                Level::Ok,
                "autopilot path",
                format!(
                    "{} items, {} waypoints, {len:.1} m in the map frame (origin from {})",
                    d.items,
                    w.len(),
                    d.origin_source
                ),
            )];
            out.extend(
                d.path
                    .warnings
                    .iter()
                    .map(|x| Finding::new(Level::Warning, "autopilot path", x.clone())),
            );
            out
        }
        Err(e) => vec![Finding::new(
            Level::Failed,
            "autopilot path",
            format!(
                "{e}; upload the mission (QGroundControl) or set mission.path_source = \"scenario\""
            ),
        )],
    }
}

/// The signing of `mavlink.signing_key_file` at the wall clock's timestamp, if configured.
fn check_signing(cfg: &DaemonConfig) -> Result<Option<crate::mav::signing::Signing>, String> {
    signing_from_config(cfg, None)
        .map(|s| s.map(|(s, _)| s))
        .map_err(|e| format!("mavlink.signing_key_file: {e}"))
}

fn mission_line(cfg: &DaemonConfig, s: &Scenario) -> Finding {
    let waypoints = if cfg.mission.path_source == PathSource::Autopilot {
        "path from the autopilot's mission".to_string()
    } else {
        format!("{} waypoints", s.waypoints.len())
    };
    let ids = if s.spare_ids_listed {
        "addresses listed"
    } else {
        "addresses learned in flight"
    };
    Finding::new(
        Level::Ok,
        "mission",
        format!(
            "{}: {} surveyed anchors, {} spares ({ids}), p^m {}, rho^m {} m, {waypoints} ({})",
            s.name,
            s.anchors.len(),
            s.spare_ids.len(),
            s.pdop_max,
            s.range_max_m,
            cfg.mission.scenario.display()
        ),
    )
}

/// The DWM1001: the port opens, and the session the daemon uses yields location updates.
async fn check_serial(cfg: &DaemonConfig, s: &Scenario, wait_s: f64) -> Vec<Finding> {
    let port = cfg.serial.port.clone();
    let open = serial_port_opener(port.clone(), cfg.serial.baud)();
    let dev = match tokio::time::timeout(Duration::from_secs(3), open).await {
        Ok(Ok(d)) => d,
        Ok(Err(e)) => {
            return vec![Finding::new(
                Level::Failed,
                "serial",
                format!(
                    "{port}: {e}; plug in the DWM1001-DEV (J-Link CDC, usually /dev/ttyACM0) or set serial.port"
                ),
            )];
        }
        Err(_) => {
            return vec![Finding::new(
                Level::Failed,
                "serial",
                format!("{port}: the open did not return in 3 s"),
            )];
        }
    };
    let (mut rd, mut wr) = tokio::io::split(dev);
    let mut session = Session::new(&SessionSettings {
        interface: cfg.serial.interface,
        update_rate_hz: cfg.serial.update_rate_hz,
        ready_poll_hz: cfg.serial.ready_poll_hz,
        stale_after_s: cfg.serial.stale_after_s,
        shell_timing: SessionTiming::default(),
    });
    let t0 = Instant::now();
    let now = || t0.elapsed().as_secs_f64();
    session.connected(now());
    let (mut updates, mut unusable) = (0usize, Vec::new());
    let mut heard = BTreeSet::new();
    let mut buf = vec![0u8; 4096];
    while now() < wait_s && updates < 20 {
        while let Some(b) = session.poll_transmit() {
            if let Err(e) = wr.write_all(&b).await {
                return vec![Finding::new(
                    Level::Failed,
                    "serial",
                    format!("{port}: write failed: {e}"),
                )];
            }
        }
        let due = (session.poll_timeout() - now()).clamp(0.001, 0.05);
        match tokio::time::timeout(Duration::from_secs_f64(due), rd.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => break,
            Ok(Ok(n)) => session.handle_bytes(now(), &buf[..n]),
            Err(_) => {}
        }
        if now() >= session.poll_timeout() {
            session.handle_timeout(now());
        }
        while let Some(ev) = session.poll_event() {
            match ev {
                SessionEvent::Location(f) => {
                    updates += 1;
                    heard.extend(f.ranges.iter().map(|r| r.id));
                }
                SessionEvent::Unusable(w) => unusable.push(w),
            }
        }
    }
    let interface = format!("{:?}", cfg.serial.interface).to_lowercase();
    if updates == 0 {
        let why = unusable
            .first()
            .map_or("nothing decodable".to_string(), |w| format!("first: {w}"));
        return vec![Finding::new(
            Level::Failed,
            "serial",
            format!(
                "{port} opened but no location update in {wait_s} s over the {interface} interface ({} unusable inputs, {why}); is the module a tag, in a network with anchors, and serial.interface right?",
                unusable.len()
            ),
        )];
    }
    let mut out = vec![Finding::new(
        Level::Ok,
        "serial",
        format!(
            "DWM1001 on {port} ({interface}): {updates} location updates in {:.1} s",
            now()
        ),
    )];
    let known: Vec<u16> = s.anchors.iter().map(|a| a.id.0).collect();
    let (inside, strangers): (Vec<u16>, Vec<u16>) = heard.iter().partition(|i| known.contains(i));
    let list = |v: &[u16]| v.iter().map(|i| fmt_id(*i)).collect::<Vec<_>>().join(" ");
    out.push(Finding::new(
        if inside.len() >= 3 {
            Level::Ok
        } else {
            Level::Warning
        },
        "anchors",
        if inside.len() >= 3 {
            format!("ranging to surveyed anchors {}", list(&inside))
        } else {
            format!(
                "ranging to {} surveyed anchors here ({}): a fix needs 3; start where the tag hears 4",
                inside.len(),
                list(&inside)
            )
        },
    ));
    if !strangers.is_empty() {
        out.push(Finding::new(
            Level::Warning,
            "anchors",
            format!(
                "ranging to {} not in the mission: they take slots of the tag's 4; switch them off or survey them",
                list(&strangers)
            ),
        ));
    }
    out
}

/// The autopilot: its heartbeat on the configured link, the firmware the config says, and the
/// parameters.
async fn check_autopilot(cfg: &DaemonConfig, wait_s: f64) -> Vec<Finding> {
    let addr: &Address = &cfg.mavlink.address;
    let mut mav: Mav = match tokio::time::timeout(Duration::from_secs(3), open_mavlink(addr)).await
    {
        Ok(Ok(m)) => m,
        Ok(Err(e)) => {
            return vec![Finding::new(
                Level::Failed,
                "mavlink",
                format!("{addr}: {e}; check mavlink.address"),
            )];
        }
        Err(_) => {
            return vec![Finding::new(
                Level::Failed,
                "mavlink",
                format!("{addr}: no connection in 3 s"),
            )];
        }
    };
    let (sys, comp) = (cfg.mavlink.system_id, cfg.mavlink.component_id);
    let flavour = match cfg.mavlink.autopilot {
        Autopilot::Px4 => Flavour::Px4,
        Autopilot::Ardupilot => Flavour::Ardupilot,
    };
    let mut out = Vec::new();
    let mut signing = match check_signing(cfg) {
        Ok(s) => s,
        Err(e) => {
            out.push(Finding::new(Level::Failed, "signing", e));
            None
        }
    };
    if signing.is_some() {
        out.push(Finding::new(
            Level::Ok,
            "signing",
            "key read; the check's frames are signed",
        ));
    }
    let mut seq = 0u8;
    let mut send = |mav: &mut Mav, m: &MavMessage| {
        let mut b = encode(sys, comp, seq, m);
        seq = seq.wrapping_add(1);
        if let Some(s) = signing.as_mut() {
            let ts = s.timestamp();
            s.sign(&mut b, ts);
        }
        send_mav(mav, b);
    };
    let hb = crate::mav::autopilot::companion_heartbeat(MavState::MAV_STATE_STANDBY);
    let t0 = Instant::now();
    let now = || t0.elapsed().as_secs_f64();
    let mut dec = Decoder::new();
    let mut buf = vec![0u8; 65536];
    let mut last_hb = f64::NEG_INFINITY;
    let mut target: Option<(u8, u8, MavAutopilot)> = None;
    let mut others = BTreeSet::new();
    let mut reader: Option<ParamReader> = None;
    let deadline = wait_s;
    loop {
        let t = now();
        if t - last_hb >= 1.0 {
            send(&mut mav, &hb);
            last_hb = t;
        }
        if let Some(r) = reader.as_mut() {
            if let Some(m) = r.poll_transmit(t) {
                send(&mut mav, &m);
            }
            if r.done() {
                break;
            }
        } else if t > deadline {
            break;
        }
        let got =
            tokio::time::timeout(Duration::from_millis(50), recv_mav(&mut mav, &mut buf)).await;
        let n = match got {
            Ok(Ok(Some(n))) => n,
            Ok(Err(e)) => {
                out.push(Finding::new(
                    Level::Failed,
                    "mavlink",
                    format!("{addr}: {e}"),
                ));
                return out;
            }
            _ => continue,
        };
        dec.push(&buf[..n]);
        while let Some(d) = dec.next(true) {
            let Decoded::Frame(f) = d else { continue };
            if f.header.system_id != u32::from(sys) {
                others.insert(f.header.system_id);
                continue;
            }
            let from = (sys, f.header.component_id);
            match (&f.msg, target) {
                (MavMessage::HEARTBEAT(h), None)
                    if h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID =>
                {
                    target = Some((from.0, from.1, h.autopilot));
                    reader = Some(ParamReader::new(from, flavour, parameters(flavour)));
                }
                (m, Some(_)) => {
                    if let Some(r) = reader.as_mut() {
                        r.handle(m);
                    }
                }
                _ => {}
            }
        }
    }
    let Some((s, c, ap)) = target else {
        let also = if others.is_empty() {
            String::new()
        } else {
            format!(
                " (heard system ids {:?}: is mavlink.system_id right?)",
                others.iter().collect::<Vec<_>>()
            )
        };
        out.push(Finding::new(
            Level::Failed,
            "heartbeat",
            format!(
                "no autopilot heartbeat from system {sys} on {addr} in {wait_s} s{also}; check the link, mavlink.address and MAV_SYS_ID / SYSID_THISMAV"
            ),
        ));
        return out;
    };
    out.push(Finding::new(
        Level::Ok,
        "heartbeat",
        format!("autopilot {s}/{c} on {addr} ({ap:?})"),
    ));
    let firmware_ok = matches!(
        (flavour, ap),
        (Flavour::Px4, MavAutopilot::MAV_AUTOPILOT_PX4)
            | (
                Flavour::Ardupilot,
                MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA
            )
    );
    if !firmware_ok {
        out.push(Finding::new(
            Level::Failed,
            "autopilot",
            format!(
                "the heartbeat says {ap:?} but mavlink.autopilot = {:?}; set it to the firmware flown",
                cfg.mavlink.autopilot
            ),
        ));
    }
    let e = Expect {
        flavour,
        odometry: cfg.mavlink.vision_message == crate::mav::vision::VisionMessage::Odometry,
    };
    for (name, v) in reader.map(|r| r.values()).unwrap_or_default() {
        out.push(match v {
            Some(v) => judge(&e, &name, v),
            None => Finding::new(
                Level::Warning,
                name,
                "no answer to PARAM_REQUEST_READ (renamed in this firmware?); check it by hand",
            ),
        });
    }
    out
}
