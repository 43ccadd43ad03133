//! The flight record: what the daemon writes, typed, and the one reader every tool uses.
//!
//! - [`Record`]: every record kind, `Serialize` and `Deserialize` (JSON lines, tagged by
//!   `kind`). Events are structured enums; a record's `what` text is for people and for
//!   records of version 1, which had nothing else.
//! - [`reader`]: the tolerant reader: typed records plus the lines it could not read, with
//!   their line numbers. Tools never index JSON by hand.
//! - [`TruthRecord`]: the SITL truth written beside the record (`*.truth.jsonl`).
//! - [`writer`]: the flight's files: JSON lines, MCAP, and the MAVLink `.tlog`.
//! - [`mcap`]: the record as an unchunked MCAP file, one channel per record kind.
//! - [`foxglove`]: Foxglove's well-known messages derived from records.
//!
//! Versions: 1 is every record before the `version` field (2026-12-15): link and failsafe
//! events as text only, `plan_result.manoeuvre` in Rust's debug spelling, fewer `start`
//! fields. 2 adds `start.version`, the structured `event` of `link` and `failsafe` records and
//! the `airborne`, `height_assumed` and `drop_failed` records. A version-1 record reads as the
//! same types with those fields absent, so old records still replay.

pub mod foxglove;
pub mod mcap;
pub mod reader;
pub mod writer;

use crate::addr::ShortAddr;
use crate::config::{DaemonConfig, FailsafeAction};
use crate::mav::autopilot::LinkEvent;
use crate::mission;
use crate::planner::{ManoeuvreKind, PlanRequest, PlanStats};
use serde::{Deserialize, Deserializer, Serialize};

pub use reader::{Log, Unread, read, read_file, read_truth};

/// The record format this build writes (`start.version`).
pub const VERSION: u32 = 2;

fn version_1() -> u32 {
    1
}

/// A PDoP as written: JSON has no infinity, so serde_json writes an undefined PDoP (+inf) as
/// `null`; it reads back as +inf.
fn f64_or_inf<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
}

/// As [`f64_or_inf`], for a field that older records leave out (absent: `None`).
fn some_f64_or_inf<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    f64_or_inf(d).map(Some)
}

/// The configuration of a `start` record: typed when it matches this build's configuration,
/// otherwise (a record of an older build with other keys) absent rather than an unreadable
/// record.
fn lenient_config<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Box<DaemonConfig>>, D::Error> {
    let v = serde_json::Value::deserialize(d)?;
    Ok(serde_json::from_value(v).ok().map(Box::new))
}

/// A record for the flight log (JSON lines) and the console.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record {
    /// The flight's set-up, first in every log (and again after each restart): the record
    /// format, the mission (as scenario TOML), the path points in use, the effective
    /// configuration and the seed.
    Start {
        #[serde(default = "version_1")]
        version: u32,
        #[serde(default)]
        scenario_toml: String,
        path: Vec<[f64; 2]>,
        #[serde(default, deserialize_with = "lenient_config")]
        config: Option<Box<DaemonConfig>>,
        #[serde(default)]
        seed: u64,
        #[serde(default)]
        resumed: bool,
    },
    /// A mission event.
    Mission { event: mission::Event },
    /// One epoch of DWM1001 ranges as fused: anchor short address and metres.
    Ranges {
        t: f64,
        ranges: Vec<(ShortAddr, f64)>,
    },
    /// A fused fix (map frame). `pdop` is the fix's own geometry (the anchors ranged this
    /// epoch); `map_pdop` is the anchor map's at the estimate for the subset the tag uses:
    /// what the planner and the PDoP failsafe judge.
    Fix {
        t: f64,
        x: f64,
        y: f64,
        sigma_x: f64,
        sigma_y: f64,
        /// The off-diagonal of the fix's covariance, m^2.
        #[serde(default)]
        cov_xy: f64,
        #[serde(deserialize_with = "f64_or_inf")]
        pdop: f64,
        /// Absent in the oldest records: the fix's own PDoP stands in.
        #[serde(default, deserialize_with = "some_f64_or_inf")]
        map_pdop: Option<f64>,
        anchors: usize,
        rejected: usize,
    },
    /// A position setpoint sent to the autopilot, map frame and height above the anchors.
    Setpoint { t: f64, x: f64, y: f64, z: f64 },
    /// The anchor map after a change (first in the record, then after every drop, correction
    /// or loss): what the estimators use.
    Anchors { t: f64, anchors: Vec<AnchorRow> },
    /// A fix could not be made from an epoch of ranges.
    NoFix { t: f64, reason: String },
    /// Serial input that could not be used, with its stream offset.
    SerialInput { t: f64, what: String },
    /// The serial port connected or dropped; `gap_s` is the time without it.
    Serial {
        t: f64,
        connected: bool,
        gap_s: Option<f64>,
    },
    /// MAVLink input that could not be used, with its byte offset.
    MavlinkInput { t: f64, what: String },
    /// An autopilot link event (latch, phases, commands, heartbeat, height, battery).
    Link {
        t: f64,
        /// The event as text (version 1: all there is).
        what: String,
        #[serde(default)]
        event: Option<LinkEvent>,
    },
    /// No height from the autopilot yet: ranges are projected with the flight height.
    HeightAssumed { t: f64, height_m: f64 },
    /// The take-off reached the flight height.
    Airborne { t: f64, height_m: f64 },
    /// The autopilot refused or failed a release.
    DropFailed {
        t: f64,
        id: ShortAddr,
        detail: String,
    },
    /// A failsafe began, escalated or ended.
    Failsafe {
        t: f64,
        /// The event as text (version 1: all there is).
        what: String,
        #[serde(default)]
        event: Option<FailsafeEvent>,
    },
    /// A planning request sent to the worker pool: every input but the path (which is in the
    /// `start` record), so `ganpd replan` can repeat it bit for bit.
    PlanRequest {
        t: f64,
        id: u64,
        /// The planner's name (`ganp`, `trivial`, `offline`).
        planner: String,
        /// The path's length in points.
        path_points: usize,
        /// The request itself, its path left out (`PlanRequest::path` is not serialised).
        #[serde(flatten)]
        request: Box<PlanRequest>,
    },
    /// A planning request finished: outcome, chosen placements, search statistics, latency
    /// (core time, so simulated milliseconds in SITL).
    PlanResult {
        t: f64,
        id: u64,
        latency_ms: f64,
        outcome: String,
        /// Drop sites in drop order (empty unless a plan).
        sites: Vec<[f64; 2]>,
        manoeuvre: Option<ManoeuvreKind>,
        predicted_max_pdop: Option<f64>,
        horizon_end: Option<usize>,
        stats: Option<PlanStats>,
    },
    /// The onboard DWM1001 was switched to anchor mode after landing.
    BecameAnchor {
        t: f64,
        id: Option<ShortAddr>,
        x: f64,
        y: f64,
    },
    /// The exploration path came from the autopilot's mission (`mission.path_source =
    /// "autopilot"`): the waypoints flown (map frame), the items skipped, the origin used.
    PathDownloaded {
        t: f64,
        items: usize,
        opaque_id: u32,
        waypoints: Vec<[f64; 2]>,
        skipped: Vec<String>,
        origin: Option<[f64; 3]>,
        origin_source: String,
    },
    /// The autopilot's mission changed after the path was downloaded: ignored.
    MissionChanged { t: f64, what: String },
}

impl Record {
    /// The record's `kind` as written (`fix`, `plan_request`, ...).
    pub fn kind(&self) -> &'static str {
        match self {
            Record::Start { .. } => "start",
            Record::Mission { .. } => "mission",
            Record::Ranges { .. } => "ranges",
            Record::Fix { .. } => "fix",
            Record::Setpoint { .. } => "setpoint",
            Record::Anchors { .. } => "anchors",
            Record::NoFix { .. } => "no_fix",
            Record::SerialInput { .. } => "serial_input",
            Record::Serial { .. } => "serial",
            Record::MavlinkInput { .. } => "mavlink_input",
            Record::Link { .. } => "link",
            Record::HeightAssumed { .. } => "height_assumed",
            Record::Airborne { .. } => "airborne",
            Record::DropFailed { .. } => "drop_failed",
            Record::Failsafe { .. } => "failsafe",
            Record::PlanRequest { .. } => "plan_request",
            Record::PlanResult { .. } => "plan_result",
            Record::BecameAnchor { .. } => "became_anchor",
            Record::PathDownloaded { .. } => "path_downloaded",
            Record::MissionChanged { .. } => "mission_changed",
        }
    }

    /// The record's time (core seconds), where it has one.
    pub fn t(&self) -> Option<f64> {
        match self {
            Record::Start { .. } => None,
            Record::Mission { event } => Some(event.t()),
            Record::Ranges { t, .. }
            | Record::Fix { t, .. }
            | Record::Setpoint { t, .. }
            | Record::Anchors { t, .. }
            | Record::NoFix { t, .. }
            | Record::SerialInput { t, .. }
            | Record::Serial { t, .. }
            | Record::MavlinkInput { t, .. }
            | Record::Link { t, .. }
            | Record::HeightAssumed { t, .. }
            | Record::Airborne { t, .. }
            | Record::DropFailed { t, .. }
            | Record::Failsafe { t, .. }
            | Record::PlanRequest { t, .. }
            | Record::PlanResult { t, .. }
            | Record::BecameAnchor { t, .. }
            | Record::PathDownloaded { t, .. }
            | Record::MissionChanged { t, .. } => Some(*t),
        }
    }

    /// The autopilot link event of a `link` record: the structured event, or for a version-1
    /// record (text only) the heartbeat events its text names. Heartbeat loss and return are
    /// what the review draws; other version-1 texts give `None`.
    pub fn link_event(&self) -> Option<LinkEvent> {
        match self {
            Record::Link { event: Some(e), .. } => Some(e.clone()),
            Record::Link {
                event: None, what, ..
            } => match what.as_str() {
                "HeartbeatLost" => Some(LinkEvent::HeartbeatLost),
                "HeartbeatBack" => Some(LinkEvent::HeartbeatBack),
                _ => None,
            },
            _ => None,
        }
    }
}

/// Where an anchor of the map as logged comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AnchorSource {
    /// Surveyed before the flight.
    Surveyed,
    /// Dropped: the drop estimate in use.
    Dropped,
    /// Dropped, its offset estimated and applied.
    Corrected,
    /// Dropped, estimated jointly from every range to it (`cov` holds its covariance).
    Joint,
}

/// One anchor of the map as logged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnchorRow {
    pub id: ShortAddr,
    pub x: f64,
    pub y: f64,
    pub source: AnchorSource,
    /// The position's covariance `[xx, xy, yy]`, m^2, when an estimator gave one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cov: Option<[f64; 3]>,
}

/// Which failsafe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeKind {
    /// No fresh fix.
    UwbLost,
    /// The map's PDoP at the estimate above p^m.
    PdopHigh,
    /// The planner found no placement.
    NoPlacement,
}

/// What a failsafe did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum FailsafeEvent {
    /// A hold began at `hold` (map frame, metres).
    Began { kind: FailsafeKind, hold: [f64; 2] },
    /// The condition cleared before the hold ran out.
    Cleared { kind: FailsafeKind },
    /// The hold ran out after `after_s`: the configured action.
    Escalated {
        kind: FailsafeKind,
        after_s: f64,
        action: FailsafeAction,
    },
    /// The return along the flown path arrived: landing.
    Returned,
    /// The battery fell below `mission.battery_land_percent`: landing.
    BatteryLow { percent: f64 },
}

/// A record of the SITL truth sidecar (`flight-*.truth.jsonl`), which the daemon never sees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TruthRecord {
    /// The vehicle's true state at `t` (core seconds), and the true PDoP of the best 4 and of
    /// the 4 nearest anchors within rho^m.
    Truth {
        t: f64,
        x: f64,
        y: f64,
        z: f64,
        #[serde(deserialize_with = "f64_or_inf")]
        pdop: f64,
        #[serde(rename = "pdop_nearest4", deserialize_with = "f64_or_inf")]
        pdop_nearest: f64,
    },
    /// An anchor's true position, and when it was released (dropped anchors).
    TruthAnchor {
        id: ShortAddr,
        x: f64,
        y: f64,
        #[serde(default)]
        released_at: Option<f64>,
    },
}

/// The path of a new flight record in `dir`: `flight-<unix>.jsonl`, or `flight-<unix>-<k>.jsonl` (k from 2)
/// when a daemon started in the same second already holds that name (two SITL runs side by
/// side interleaved their rows in one file). The record is created here, empty, so no other
/// process can take the name; the tlog and MCAP files take the same stem. If `dir` cannot be
/// written the plain name is returned, and opening it reports the error.
pub fn new_flight_log(dir: &std::path::Path, unix: u64) -> std::path::PathBuf {
    let _ = std::fs::create_dir_all(dir);
    for k in 1..1000u32 {
        let name = if k == 1 {
            format!("flight-{unix}.jsonl")
        } else {
            format!("flight-{unix}-{k}.jsonl")
        };
        let path = dir.join(name);
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
        {
            Ok(_) => return path,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(_) => break,
        }
    }
    dir.join(format!("flight-{unix}.jsonl"))
}

#[cfg(test)]
mod new_flight_log_tests {
    #[test]
    fn two_records_started_in_the_same_second_get_two_files() {
        let dir = std::env::temp_dir().join(format!("ganpd-newlog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let a = super::new_flight_log(&dir, 1_797_000_000);
        let b = super::new_flight_log(&dir, 1_797_000_000);
        assert_eq!(a.file_name().unwrap(), "flight-1797000000.jsonl");
        assert_eq!(b.file_name().unwrap(), "flight-1797000000-2.jsonl");
        assert!(a.exists() && b.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
