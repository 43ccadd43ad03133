//! The exploration path from the autopilot, sans-IO: the MAVLink mission protocol's download
//! (MISSION_REQUEST_LIST, MISSION_COUNT, MISSION_REQUEST_INT per item, MISSION_ITEM_INT,
//! MISSION_ACK; each request repeated after [`TIMEOUT_S`] up to [`RETRIES`] times, as the
//! protocol's reference implementations do), the geographic origin (GPS_GLOBAL_ORIGIN), and the
//! conversion of the mission's waypoints to the map frame.
//!
//! Understood items: NAV_WAYPOINT (the path), NAV_TAKEOFF (the daemon takes off itself),
//! NAV_LAND and NAV_RETURN_TO_LAUNCH (the end of the path; later items are not flown). Any
//! other item is named in a warning and skipped.

use super::frame::NedFromMap;
use crate::math::geometry::Vec2;
use mavlink::dialects::common::{
    MISSION_ACK_DATA, MISSION_REQUEST_INT_DATA, MISSION_REQUEST_LIST_DATA, MavCmd, MavFrame,
    MavMessage, MavMissionResult, MavMissionType,
};

/// Seconds before a request is sent again.
pub const TIMEOUT_S: f64 = 1.5;
/// Sends of one request before the download fails.
pub const RETRIES: u32 = 5;
/// Mean Earth radius for the local tangent plane, metres.
const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// One mission item as downloaded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Item {
    pub seq: u16,
    pub command: MavCmd,
    pub frame: MavFrame,
    /// Latitude and longitude in 1e-7 degrees (global frames), or metres x 1e4 (local).
    pub x: i32,
    pub y: i32,
    pub z: f32,
}

/// Where a download stands.
#[derive(Debug, Clone, PartialEq)]
pub enum Download {
    /// Still talking.
    Running,
    /// Every item received and acknowledged; `opaque_id` identifies the mission (0: the
    /// autopilot does not say).
    Done { items: Vec<Item>, opaque_id: u32 },
    /// Given up, with the reason.
    Failed(String),
}

/// The download of the mission from system/component `target`.
#[derive(Debug, Clone)]
pub struct MissionDownload {
    target: (u8, u8),
    count: Option<u16>,
    opaque_id: u32,
    items: Vec<Item>,
    sends: u32,
    last_sent: f64,
    out: Vec<MavMessage>,
    state: Download,
}

impl MissionDownload {
    /// Start at `now`: the list is requested.
    pub fn new(target: (u8, u8), now: f64) -> Self {
        let mut d = Self {
            target,
            count: None,
            opaque_id: 0,
            items: Vec::new(),
            sends: 0,
            last_sent: now,
            out: Vec::new(),
            state: Download::Running,
        };
        d.request(now);
        d
    }

    /// Where it stands.
    pub fn state(&self) -> &Download {
        &self.state
    }

    /// The next message to send.
    pub fn poll_transmit(&mut self) -> Option<MavMessage> {
        if self.out.is_empty() {
            None
        } else {
            Some(self.out.remove(0))
        }
    }

    fn request(&mut self, now: f64) {
        let (ts, tc) = self.target;
        let m = match self.count {
            None => MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                target_system: ts,
                target_component: tc,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            }),
            Some(_) => MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq: self.items.len() as u16,
                target_system: ts,
                target_component: tc,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            }),
        };
        self.sends += 1;
        self.last_sent = now;
        self.out.push(m);
    }

    /// Time passes: a request unanswered for [`TIMEOUT_S`] is sent again, up to [`RETRIES`].
    pub fn handle_timeout(&mut self, now: f64) {
        if self.state != Download::Running || now - self.last_sent < TIMEOUT_S {
            return;
        }
        if self.sends >= RETRIES {
            let what = match self.count {
                None => "MISSION_COUNT".to_string(),
                Some(n) => format!("item {} of {n}", self.items.len()),
            };
            self.state = Download::Failed(format!(
                "no {what} after {RETRIES} requests {TIMEOUT_S} s apart"
            ));
            return;
        }
        self.request(now);
    }

    /// A message from the autopilot.
    pub fn handle(&mut self, now: f64, msg: &MavMessage) {
        if self.state != Download::Running {
            return;
        }
        match msg {
            MavMessage::MISSION_COUNT(c)
                if self.count.is_none()
                    && c.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION =>
            {
                self.count = Some(c.count);
                self.opaque_id = c.opaque_id;
                self.sends = 0;
                if c.count == 0 {
                    self.finish();
                } else {
                    self.request(now);
                }
            }
            MavMessage::MISSION_ITEM_INT(i)
                if self.count.is_some()
                    && usize::from(i.seq) == self.items.len()
                    && i.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION =>
            {
                self.items.push(Item {
                    seq: i.seq,
                    command: i.command,
                    frame: i.frame,
                    x: i.x,
                    y: i.y,
                    z: i.z,
                });
                self.sends = 0;
                if Some(self.items.len() as u16) == self.count {
                    self.finish();
                } else {
                    self.request(now);
                }
            }
            _ => {}
        }
    }

    fn finish(&mut self) {
        let (ts, tc) = self.target;
        self.out.push(MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: ts,
            target_component: tc,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: self.opaque_id,
        }));
        self.state = Download::Done {
            items: std::mem::take(&mut self.items),
            opaque_id: self.opaque_id,
        };
    }
}

/// A geographic point: degrees, degrees, metres above mean sea level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geo {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
}

impl Geo {
    /// From GPS_GLOBAL_ORIGIN's integers (1e-7 degrees, millimetres).
    pub fn from_origin(lat_e7: i32, lon_e7: i32, alt_mm: i32) -> Self {
        Self {
            lat_deg: f64::from(lat_e7) * 1e-7,
            lon_deg: f64::from(lon_e7) * 1e-7,
            alt_m: f64::from(alt_mm) * 1e-3,
        }
    }

    /// North and east of `self` (the origin) to `lat`, `lon` on the local tangent plane,
    /// metres (equirectangular: within a millimetre per 100 m at the site's scale).
    pub fn north_east(&self, lat_deg: f64, lon_deg: f64) -> [f64; 2] {
        let n = (lat_deg - self.lat_deg).to_radians() * EARTH_RADIUS_M;
        let e = (lon_deg - self.lon_deg).to_radians()
            * EARTH_RADIUS_M
            * self.lat_deg.to_radians().cos();
        [n, e]
    }

    /// The inverse of [`Geo::north_east`]: latitude and longitude, degrees.
    pub fn lat_lon(&self, north_m: f64, east_m: f64) -> (f64, f64) {
        let lat = self.lat_deg + (north_m / EARTH_RADIUS_M).to_degrees();
        let lon = self.lon_deg
            + (east_m / (EARTH_RADIUS_M * self.lat_deg.to_radians().cos())).to_degrees();
        (lat, lon)
    }
}

/// The path a mission gives, in the map frame, and what was skipped.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionPath {
    pub waypoints: Vec<Vec2>,
    /// One line per item not flown (its number, command and why).
    pub warnings: Vec<String>,
}

/// A global frame: the `_INT` variants are deprecated in the XML but still what autopilots
/// and ground stations put in missions, so they are accepted.
#[allow(deprecated)]
fn global(f: MavFrame) -> bool {
    use MavFrame::*;
    matches!(
        f,
        MAV_FRAME_GLOBAL
            | MAV_FRAME_GLOBAL_INT
            | MAV_FRAME_GLOBAL_RELATIVE_ALT
            | MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            | MAV_FRAME_GLOBAL_TERRAIN_ALT
            | MAV_FRAME_GLOBAL_TERRAIN_ALT_INT
    )
}

/// The exploration path of `items`: NAV_WAYPOINTs in a global frame (converted around `origin`,
/// the autopilot's local NED origin, then into the map frame by `ned`) or in MAV_FRAME_LOCAL_NED,
/// up to the first NAV_LAND or NAV_RETURN_TO_LAUNCH. The waypoints' heights are not used: the
/// daemon flies at `mission.altitude_m`. Fewer than 2 waypoints is an error.
pub fn mission_path(
    items: &[Item],
    origin: Option<Geo>,
    ned: &NedFromMap,
) -> Result<MissionPath, String> {
    let mut waypoints: Vec<Vec2> = Vec::new();
    let mut warnings = Vec::new();
    let mut ended: Option<(u16, MavCmd)> = None;
    for it in items {
        if let Some((seq, cmd)) = ended {
            warnings.push(format!(
                "item {}: {:?} after {:?} (item {seq}) not flown",
                it.seq, it.command, cmd
            ));
            continue;
        }
        match it.command {
            MavCmd::MAV_CMD_NAV_WAYPOINT => {
                let (n, e) = if global(it.frame) {
                    let Some(o) = origin else {
                        return Err(format!(
                            "item {}: a global waypoint and no geographic origin (the autopilot sent no GPS_GLOBAL_ORIGIN; set frame.geo_origin)",
                            it.seq
                        ));
                    };
                    let [n, e] = o.north_east(f64::from(it.x) * 1e-7, f64::from(it.y) * 1e-7);
                    (n, e)
                } else if it.frame == MavFrame::MAV_FRAME_LOCAL_NED {
                    (f64::from(it.x) * 1e-4, f64::from(it.y) * 1e-4)
                } else {
                    warnings.push(format!(
                        "item {}: NAV_WAYPOINT in {:?} skipped (global or MAV_FRAME_LOCAL_NED only)",
                        it.seq, it.frame
                    ));
                    continue;
                };
                let (p, _) = ned.inverse_point([n, e, ned.plane_down_m]);
                if !(p.x.is_finite() && p.y.is_finite()) {
                    return Err(format!("item {}: not a finite position", it.seq));
                }
                if waypoints.last().is_some_and(|q| (*q - p).norm() < 1e-3) {
                    warnings.push(format!("item {}: repeats the previous waypoint", it.seq));
                    continue;
                }
                waypoints.push(p);
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => {}
            MavCmd::MAV_CMD_NAV_LAND | MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                ended = Some((it.seq, it.command));
            }
            other => warnings.push(format!("item {}: {other:?} skipped", it.seq)),
        }
    }
    if waypoints.len() < 2 {
        return Err(format!(
            "the autopilot's mission has {} usable NAV_WAYPOINT(s) of {} items; it needs at least 2",
            waypoints.len(),
            items.len()
        ));
    }
    Ok(MissionPath {
        waypoints,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;
    use mavlink::dialects::common::{MISSION_COUNT_DATA, MISSION_ITEM_INT_DATA};

    fn item(seq: u16, command: MavCmd, x: i32, y: i32) -> MavMessage {
        MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
            param1: 0.0,
            param2: 0.0,
            param3: 0.0,
            param4: 0.0,
            x,
            y,
            z: 10.0,
            seq,
            command,
            target_system: 191,
            target_component: 1,
            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            current: 0,
            autocontinue: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        })
    }

    fn count(n: u16) -> MavMessage {
        MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: n,
            target_system: 1,
            target_component: 191,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: 77,
        })
    }

    #[test]
    fn downloads_item_by_item_acks_and_retries_a_lost_request() {
        let mut d = MissionDownload::new((1, 1), 0.0);
        assert!(matches!(
            d.poll_transmit(),
            Some(MavMessage::MISSION_REQUEST_LIST(_))
        ));
        d.handle(0.1, &count(2));
        let Some(MavMessage::MISSION_REQUEST_INT(r)) = d.poll_transmit() else {
            panic!()
        };
        assert_eq!(r.seq, 0);
        d.handle(0.2, &item(0, MavCmd::MAV_CMD_NAV_WAYPOINT, 1, 2));
        assert!(
            matches!(d.poll_transmit(), Some(MavMessage::MISSION_REQUEST_INT(r)) if r.seq == 1)
        );
        // The answer to item 1 is lost: asked again after the timeout, not before.
        d.handle_timeout(1.0);
        assert!(d.poll_transmit().is_none());
        d.handle_timeout(1.8);
        assert!(
            matches!(d.poll_transmit(), Some(MavMessage::MISSION_REQUEST_INT(r)) if r.seq == 1)
        );
        // A duplicate of item 0 changes nothing; item 1 ends it with an ACK.
        d.handle(1.9, &item(0, MavCmd::MAV_CMD_NAV_WAYPOINT, 1, 2));
        d.handle(2.0, &item(1, MavCmd::MAV_CMD_NAV_LAND, 3, 4));
        assert!(matches!(d.poll_transmit(), Some(MavMessage::MISSION_ACK(a)) if a.opaque_id == 77));
        let Download::Done { items, opaque_id } = d.state() else {
            panic!("{:?}", d.state())
        };
        assert_eq!((items.len(), *opaque_id), (2, 77));
        assert_eq!(
            (items[0].x, items[1].command),
            (1, MavCmd::MAV_CMD_NAV_LAND)
        );
    }

    #[test]
    fn an_autopilot_that_never_answers_fails_after_the_retries() {
        let mut d = MissionDownload::new((1, 1), 0.0);
        let mut sent = 0;
        let mut t = 0.0;
        while d.state() == &Download::Running && t < 60.0 {
            while d.poll_transmit().is_some() {
                sent += 1;
            }
            t += 0.1;
            d.handle_timeout(t);
        }
        assert_eq!(sent, RETRIES as usize);
        let Download::Failed(why) = d.state() else {
            panic!()
        };
        assert!(why.contains("MISSION_COUNT"), "{why}");
    }

    #[test]
    fn global_waypoints_land_in_the_map_frame_and_other_items_are_named() {
        let o = Geo {
            lat_deg: 46.0667,
            lon_deg: 11.15,
            alt_m: 200.0,
        };
        // The map x axis points east, its origin 10 m north of the EKF origin.
        let ned = NedFromMap {
            map_x_heading_deg: 90.0,
            origin_north_m: 10.0,
            origin_east_m: 0.0,
            plane_down_m: 0.0,
        };
        let ll = |p: Vec2| {
            let [n, e, _] = ned.point(p, 0.0);
            let (lat, lon) = o.lat_lon(n, e);
            ((lat * 1e7).round() as i32, (lon * 1e7).round() as i32)
        };
        let want = [v2(2.5, 2.5), v2(40.0, 2.5), v2(40.0, 30.0)];
        let mut items = vec![Item {
            seq: 0,
            command: MavCmd::MAV_CMD_NAV_TAKEOFF,
            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            x: 0,
            y: 0,
            z: 2.0,
        }];
        for (k, p) in want.iter().enumerate() {
            let (x, y) = ll(*p);
            items.push(Item {
                seq: k as u16 + 1,
                command: MavCmd::MAV_CMD_NAV_WAYPOINT,
                frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
                x,
                y,
                z: 2.0,
            });
            if k == 0 {
                items.push(Item {
                    seq: 2,
                    command: MavCmd::MAV_CMD_DO_CHANGE_SPEED,
                    ..items[1]
                });
            }
        }
        for (k, it) in items.iter_mut().enumerate() {
            it.seq = k as u16;
        }
        let n = items.len() as u16;
        items.push(Item {
            seq: n,
            command: MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH,
            ..items[1]
        });
        items.push(Item {
            seq: n + 1,
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            ..items[1]
        });
        let p = mission_path(&items, Some(o), &ned).unwrap();
        assert_eq!(p.waypoints.len(), 3);
        for (a, b) in p.waypoints.iter().zip(want) {
            // 1e-7 degrees is 1.1 cm of latitude.
            assert!((*a - b).norm() < 0.02, "{a:?} vs {b:?}");
        }
        assert_eq!(p.warnings.len(), 2, "{:?}", p.warnings);
        assert!(p.warnings[0].contains("MAV_CMD_DO_CHANGE_SPEED"));
        assert!(p.warnings[1].contains("not flown"));
        // No origin: refused, naming the key.
        let e = mission_path(&items, None, &ned).unwrap_err();
        assert!(e.contains("frame.geo_origin"), "{e}");
        // A takeoff alone is no path.
        assert!(mission_path(&items[..1], Some(o), &ned).is_err());
    }
}
