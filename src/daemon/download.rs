//! The driver of the path download (`mission.path_source = "autopilot"`): before the core
//! exists, open the MAVLink endpoint, announce ourselves with a heartbeat, latch onto the
//! autopilot of `mavlink.system_id`, ask for its geographic origin (MAV_CMD_REQUEST_MESSAGE
//! GPS_GLOBAL_ORIGIN), and pump the sans-IO [`MissionDownload`]; then convert the mission to
//! the map frame ([`mission_path`]). The endpoint is closed again; `run` opens it for the flight.

use super::clock::Clock;
use super::run::{Mav, open_mavlink, recv_mav, send_mav};
use crate::config::DaemonConfig;
use crate::mav::codec::{Decoded, Decoder, encode};
use crate::mav::frame::NedFromMap;
use crate::mav::mission::{Download, Geo, MissionDownload, MissionPath, mission_path};
use crate::mav::signing::Signing;
use mavlink::dialects::common::{COMMAND_LONG_DATA, MavAutopilot, MavCmd, MavMessage, MavState};
use std::time::Duration;

/// GPS_GLOBAL_ORIGIN's message id, for MAV_CMD_REQUEST_MESSAGE.
const GPS_GLOBAL_ORIGIN_ID: f32 = 49.0;
/// After the items are in, wait this long for GPS_GLOBAL_ORIGIN before falling back to the
/// configured origin, seconds.
const ORIGIN_WAIT_S: f64 = 3.0;

/// What the download gave.
#[derive(Debug, Clone)]
pub struct Downloaded {
    /// The path in the map frame and the items skipped.
    pub path: MissionPath,
    /// Items in the mission.
    pub items: usize,
    /// The mission's id (MISSION_COUNT.opaque_id; 0 when the autopilot gives none).
    pub opaque_id: u32,
    /// The geographic origin used, and where it came from.
    pub origin: Option<Geo>,
    pub origin_source: &'static str,
}

impl Downloaded {
    /// What the core records of it.
    pub fn for_core(&self) -> super::core::PathFromAutopilot {
        super::core::PathFromAutopilot {
            items: self.items,
            opaque_id: self.opaque_id,
            waypoints: self.path.waypoints.iter().map(|p| [p.x, p.y]).collect(),
            skipped: self.path.warnings.clone(),
            origin: self.origin.map(|o| [o.lat_deg, o.lon_deg, o.alt_m]),
            origin_source: self.origin_source.into(),
        }
    }
}

/// The path a daemon of `cfg` flies, set in `scenario.waypoints`: the scenario's own; with
/// `mission.path_source = "autopilot"` the path stored in `restored` (a restart resumes the
/// mission it downloaded, never a newer one), else the mission downloaded now (within
/// `within_s`), whose start the surveyed anchors must cover. Returns the download, for
/// [`super::core::Core::path_downloaded`]; errors name the key.
pub async fn prepare_path(
    cfg: &DaemonConfig,
    scenario: &mut crate::mission::scenario::Scenario,
    restored: Option<&super::state::Snapshot>,
    clock: &Clock,
    within_s: f64,
    signing: Option<&mut Signing>,
) -> Result<Option<Downloaded>, String> {
    if cfg.mission.path_source == crate::config::PathSource::Scenario {
        return Ok(None);
    }
    if let Some(s) = restored.filter(|s| s.progress.path.len() >= 2) {
        scenario.waypoints = s
            .progress
            .path
            .iter()
            .map(|q| crate::math::geometry::Vec2::new(q[0], q[1]))
            .collect();
        tracing::info!("path from the state file (downloaded before the restart)");
        return Ok(None);
    }
    let key = "mission.path_source = \"autopilot\"";
    let d = download_path(cfg, clock, within_s, signing)
        .await
        .map_err(|e| format!("{key}: {e}"))?;
    scenario.waypoints = d.path.waypoints.clone();
    scenario
        .check_start()
        .map_err(|(_, why)| format!("{key}: the mission's first waypoint: {why}"))?;
    Ok(Some(d))
}

/// Download the autopilot's mission within `within_s` seconds of `clock`.
/// With `signing`, every frame sent is signed (and its timestamps carry on into the core's).
pub async fn download_path(
    cfg: &DaemonConfig,
    clock: &Clock,
    within_s: f64,
    mut signing: Option<&mut Signing>,
) -> Result<Downloaded, String> {
    let addr = &cfg.mavlink.address;
    let mut mav: Mav = open_mavlink(addr)
        .await
        .map_err(|e| format!("mavlink endpoint {addr}: {e}"))?;
    let (sys, comp) = (cfg.mavlink.system_id, cfg.mavlink.component_id);
    let mut seq = 0u8;
    let mut send = |mav: &mut Mav, m: &MavMessage| {
        let mut b = encode(sys, comp, seq, m);
        if let Some(s) = signing.as_deref_mut() {
            let ts = s.timestamp();
            s.sign(&mut b, ts);
        }
        send_mav(mav, b);
        seq = seq.wrapping_add(1);
    };
    let hb = crate::mav::autopilot::companion_heartbeat(MavState::MAV_STATE_BOOT);
    let t0 = clock.now();
    let mut dec = Decoder::new();
    let mut buf = vec![0u8; 65536];
    let mut last_hb = f64::NEG_INFINITY;
    let mut dl: Option<MissionDownload> = None;
    let mut origin: Option<Geo> = None;
    let mut done_at: Option<f64> = None;
    loop {
        let now = clock.now();
        if now - t0 > within_s {
            let what = match (&dl, done_at) {
                (None, _) => format!("no heartbeat from autopilot system {sys}"),
                (Some(_), None) => "the download did not finish".into(),
                (Some(_), Some(_)) => "no geographic origin".into(),
            };
            return Err(format!("{what} on {addr} within {within_s} s"));
        }
        if now - last_hb >= 1.0 {
            send(&mut mav, &hb);
            last_hb = now;
        }
        if let Some(d) = dl.as_mut() {
            d.handle_timeout(now);
            while let Some(m) = d.poll_transmit() {
                send(&mut mav, &m);
            }
            match d.state() {
                Download::Failed(why) => return Err(format!("mission download: {why}")),
                Download::Done { items, opaque_id } => {
                    let at = *done_at.get_or_insert(now);
                    let fallback = cfg.frame.geo_origin.or(cfg.frame.ekf_origin).map(|g| Geo {
                        lat_deg: g[0],
                        lon_deg: g[1],
                        alt_m: g[2],
                    });
                    if origin.is_some() || now - at >= ORIGIN_WAIT_S {
                        let (used, source) = match origin {
                            Some(o) => (Some(o), "GPS_GLOBAL_ORIGIN"),
                            None => (
                                fallback,
                                if cfg.frame.geo_origin.is_some() {
                                    "frame.geo_origin"
                                } else {
                                    "frame.ekf_origin"
                                },
                            ),
                        };
                        let ned = NedFromMap::from(&cfg.frame);
                        let path = mission_path(items, used, &ned)?;
                        return Ok(Downloaded {
                            path,
                            items: items.len(),
                            opaque_id: *opaque_id,
                            origin: used,
                            origin_source: source,
                        });
                    }
                }
                Download::Running => {}
            }
        }
        let got =
            tokio::time::timeout(Duration::from_millis(20), recv_mav(&mut mav, &mut buf)).await;
        let n = match got {
            Ok(Ok(Some(n))) => n,
            Ok(Err(e)) => return Err(format!("mavlink endpoint {addr}: {e}")),
            _ => continue,
        };
        dec.push(&buf[..n]);
        while let Some(d) = dec.next(true) {
            let Decoded::Frame(f) = d else { continue };
            if f.header.system_id != u32::from(sys) {
                continue;
            }
            let now = clock.now();
            match &f.msg {
                MavMessage::HEARTBEAT(h)
                    if dl.is_none() && h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID =>
                {
                    let target = (sys, f.header.component_id);
                    send(
                        &mut mav,
                        &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                            param1: GPS_GLOBAL_ORIGIN_ID,
                            param2: 0.0,
                            param3: 0.0,
                            param4: 0.0,
                            param5: 0.0,
                            param6: 0.0,
                            param7: 0.0,
                            command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
                            target_system: target.0,
                            target_component: target.1,
                            confirmation: 0,
                        }),
                    );
                    dl = Some(MissionDownload::new(target, now));
                }
                MavMessage::GPS_GLOBAL_ORIGIN(g) => {
                    origin = Some(Geo::from_origin(g.latitude, g.longitude, g.altitude));
                }
                m => {
                    if let Some(d) = dl.as_mut() {
                        d.handle(now, m);
                    }
                }
            }
        }
    }
}
