//! The daemon's configuration: typed, validated, layered.
//!
//! Layers, later ones winning: built-in defaults, `config/default.toml` (when present in the
//! working directory), the file given by `--config` (else `/etc/ganpd/ganpd.toml` when
//! present), then environment variables `GANPD_<SECTION>__<KEY>` (one underscore after the
//! prefix, two between section and key, e.g. `GANPD_MAVLINK__SETPOINT_RATE_HZ=50`).
//!
//! A key that is unknown, of the wrong type or out of range stops start-up with a message that
//! names the key and the layer it came from; the binary exits with 78 (`EX_CONFIG`).

use crate::dwm::Interface;
use crate::math::ranging::RangeCalibration;
pub use crate::mav::autopilot::{DropMechanism, DropSettings, Flavour as Autopilot};
use crate::mav::frame::NedFromMap;
pub use crate::mav::vision::VisionMessage;
use crate::mission::scenario::Scenario;
use crate::mission::setup;
use crate::mission::{EndAction, MissionConfig};
use crate::nav::anchors::{AnchorMap, parse_id};
use crate::nav::fusion::FusionSettings;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `sysexits.h` EX_CONFIG: the exit code of a configuration error.
pub const EX_CONFIG: u8 = 78;

/// The built-in defaults, also shipped as `config/default.toml`.
pub const DEFAULT_TOML: &str = include_str!("../config/default.toml");

/// What to do after a failsafe hold times out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeAction {
    /// Keep holding.
    Wait,
    /// Fly back along the flown path.
    Return,
    /// Land where it is.
    Land,
}

/// Where the exploration path comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PathSource {
    /// The scenario's `[path]`.
    #[default]
    Scenario,
    /// The mission uploaded to the autopilot (QGroundControl), downloaded before take-off.
    Autopilot,
}

/// End of the path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndChoice {
    /// Land and become an anchor.
    Land,
    /// Return to the start along the path.
    Return,
    /// Continue with `mission.next_path`.
    Continue,
}

/// The planner the daemon flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DaemonPlanner {
    /// Greedy with a lookahead over its best sites (the default: fewest anchors under the
    /// nearest 4, README "Planners").
    Lookahead,
    /// One anchor at a time, the site that extends the verified path the furthest.
    Greedy,
    /// The paper's GANP.
    Ganp,
}

impl From<DaemonPlanner> for setup::PlannerChoice {
    fn from(p: DaemonPlanner) -> Self {
        match p {
            DaemonPlanner::Lookahead => setup::PlannerChoice::Lookahead,
            DaemonPlanner::Greedy => setup::PlannerChoice::Greedy,
            DaemonPlanner::Ganp => setup::PlannerChoice::Ganp,
        }
    }
}

/// Who starts the flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartMode {
    /// The daemon requests the mode, arms and takes off.
    Auto,
    /// The operator switches to OFFBOARD/GUIDED and arms; the daemon then takes off.
    Operator,
}

/// Log output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    /// Human-readable lines.
    Pretty,
    /// JSON lines.
    Json,
    /// Plain lines without timestamps (journald adds its own).
    Journald,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionSection {
    /// Scenario file (path, A0, spare anchors, p^m, rho^m): the format of `sitl/scenarios/`.
    pub scenario: PathBuf,
    /// The planner: `lookahead`, `greedy` or `ganp` (each with its scenario settings).
    pub planner: DaemonPlanner,
    /// End action at the last path point.
    pub end_action: EndChoice,
    /// Path file for `end_action = "continue"` (a TOML with `waypoints = [[x, y], ...]`).
    pub next_path: Option<PathBuf>,
    /// Battery percentage below which the mission ends by landing, whatever `end_action` says.
    pub battery_land_percent: f64,
    /// Flight height above the anchors' plane, metres.
    pub altitude_m: f64,
    /// A target counts as reached within this distance, metres.
    pub acceptance_radius_m: f64,
    /// Consecutive fixes within the acceptance radius of a drop site, within 0.1 m of their
    /// mean, before the anchor is released at that mean (1: at the first fix in the radius).
    pub drop_settle_fixes: usize,
    /// The planner counts an anchor within rho^m minus this (metres), so that hovering off a
    /// drop site, fix noise and the map's distortion do not lose the 4th anchor at rho^m.
    pub range_margin_m: f64,
    /// Under the nearest 4, the planner judges every selection the tag could make among
    /// anchors whose distances differ by less than this (metres): drops land off their sites.
    pub tie_margin_m: f64,
    /// Under the nearest 4 with the blind relief (lookahead's default), the planner keeps
    /// p^m on a ring of this radius about each drop site, where the drone may hover before
    /// the release: its overshoot of the site, the acceptance radius and the fix's error
    /// (metres; 1 m fits SITL's 0.68-0.91 m overshoot).
    pub release_hold_m: f64,
    /// Climb rate of the PX4 take-off ramp, m/s.
    pub climb_rate_m_s: f64,
    /// Seed of the planner (each call adds its number).
    pub seed: u64,
    /// Where the path comes from: the scenario's `[path]`, or the autopilot's mission.
    #[serde(default)]
    pub path_source: PathSource,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SerialSection {
    /// Serial device of the DWM1001 (e.g. /dev/ttyACM0).
    pub port: String,
    /// Baud rate (the DWM1001 uses 115200 8N1).
    pub baud: u32,
    /// PANS interface.
    pub interface: Interface,
    /// Location update rate, Hz (1..=10; sets `aurs`, and the TLV `dwm_loc_get` rate when the
    /// status is not polled).
    pub update_rate_hz: f64,
    /// TLV: `dwm_status_get` polls per second, `dwm_loc_get` as soon as a location is flagged
    /// (0: `dwm_loc_get` at `update_rate_hz`, each answer up to an update period old).
    #[serde(default = "default_ready_poll_hz")]
    pub ready_poll_hz: f64,
    /// Ranges older than this are not used, seconds.
    pub stale_after_s: f64,
    /// Reconnect backoff: first delay and cap, seconds.
    pub reconnect_initial_s: f64,
    pub reconnect_max_s: f64,
    /// The onboard tag's own short address (4 hex digits): after landing as an anchor it joins
    /// the map under this id.
    pub tag_id: Option<crate::addr::ShortAddr>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangingSection {
    /// Default calibration for every anchor.
    pub calibration: RangeCalibration,
    /// Per-anchor calibrations by short address (output of `ganpd calibrate`).
    #[serde(default)]
    pub anchor_calibration: BTreeMap<String, RangeCalibration>,
    /// Slant ranges up to this much shorter than the height difference are clamped, metres.
    pub height_tolerance_m: f64,
    /// Which 4 anchors the planner assumes the tag ranges to: `nearest` (what the DWM1001
    /// firmware does) or `best` (the paper's best-PDoP subset).
    pub selection: crate::math::pdop::Selection,
    /// Estimate and apply the offset of dropped anchors (paper section IV-B).
    pub offset_correction: bool,
    /// Estimate the dropped anchors jointly from every range to them ([`crate::nav::joint`]);
    /// excludes `offset_correction`.
    #[serde(default)]
    pub joint_estimator: bool,
    /// The joint estimator's settings.
    #[serde(default)]
    pub joint: crate::nav::joint::JointSettings,
    /// Chi-square gate of the residual test.
    pub residual_gate: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MavlinkSection {
    /// `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    pub address: crate::mav::link::Address,
    /// Autopilot flavour.
    pub autopilot: Autopilot,
    /// The vehicle's system id (MAV_SYS_ID / SYSID_THISMAV); ours is the same.
    pub system_id: u8,
    /// Our component id (191, MAV_COMP_ID_ONBOARD_COMPUTER).
    pub component_id: u8,
    /// A ground station whose commands are also acted on, if any.
    pub gcs_system_id: Option<u8>,
    /// SET_POSITION_TARGET_LOCAL_NED rate, Hz.
    pub setpoint_rate_hz: f64,
    /// Which message carries the fused position.
    pub vision_message: VisionMessage,
    /// Autopilot heartbeat silence that counts as lost, seconds.
    pub heartbeat_timeout_s: f64,
    /// Command retries before a command is reported failed.
    pub command_retries: u32,
    /// Wait for a COMMAND_ACK, seconds.
    pub command_timeout_s: f64,
    /// File holding the 32-byte MAVLink 2 signing key (hex or raw); unsigned when absent.
    pub signing_key_file: Option<PathBuf>,
    /// MAVLink 2 signing link id of our frames.
    pub signing_link_id: u8,
    /// With signing on, act on unsigned frames too (e.g. a radio link that cannot sign).
    pub accept_unsigned: bool,
    /// `auto`: request OFFBOARD/GUIDED, arm and take off; `operator`: stream setpoints and
    /// wait for the operator to switch the mode and arm.
    pub start: StartMode,
    /// PX4: setpoints stream this long before OFFBOARD is requested, seconds.
    pub offboard_lead_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameSection {
    /// Angle from north to the map's x axis, degrees clockwise (90 = map x is east).
    pub map_x_heading_deg: f64,
    /// The map origin in the autopilot's local NED frame, metres.
    pub origin_north_m: f64,
    pub origin_east_m: f64,
    /// Down of the anchors' plane in local NED, metres (0 when the EKF origin is on it).
    pub plane_down_m: f64,
    /// ArduPilot: EKF origin sent with SET_GPS_GLOBAL_ORIGIN on latching (any fixed point;
    /// the site's real coordinates make logs georeferenced). Degrees, degrees, metres AMSL.
    pub ekf_origin: Option<[f64; 3]>,
    /// The geographic origin of the autopilot's local NED (latitude, longitude degrees,
    /// altitude m) for a mission downloaded when the autopilot sends no GPS_GLOBAL_ORIGIN;
    /// `ekf_origin` when unset.
    #[serde(default)]
    pub geo_origin: Option<[f64; 3]>,
}

impl From<&FrameSection> for NedFromMap {
    fn from(f: &FrameSection) -> Self {
        Self {
            map_x_heading_deg: f.map_x_heading_deg,
            origin_north_m: f.origin_north_m,
            origin_east_m: f.origin_east_m,
            plane_down_m: f.plane_down_m,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FailsafeSection {
    /// No fresh fix for this long: hold, seconds.
    pub uwb_timeout_s: f64,
    /// The map's PDoP at the estimate must stay above p^m this long to start the PDoP
    /// failsafe, and below it this long to clear it, seconds.
    pub pdop_hold_s: f64,
    /// Then this action after `action_after_s`.
    pub action: FailsafeAction,
    pub action_after_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateSection {
    /// Directory of the persisted anchor map and mission progress.
    pub dir: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogSection {
    /// Output format.
    pub format: LogFormat,
    /// Filter (tracing-subscriber syntax).
    pub level: String,
    /// Directory of the flight logs.
    pub dir: PathBuf,
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonConfig {
    pub mission: MissionSection,
    pub serial: SerialSection,
    pub ranging: RangingSection,
    pub mavlink: MavlinkSection,
    pub frame: FrameSection,
    pub drop: DropSettings,
    /// How a dropped anchor's short address is settled (listed or learned).
    pub anchors: crate::nav::binding::BindingSettings,
    pub failsafe: FailsafeSection,
    pub state: StateSection,
    pub log: LogSection,
}

/// A configuration error; `Display` names the key and the layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("configuration error: {0}")]
pub struct ConfigError(pub String);

/// Where the layers come from.
#[derive(Debug, Clone, Default)]
pub struct Sources {
    /// `config/default.toml` or another defaults file, if present.
    pub defaults_file: Option<PathBuf>,
    /// The user's file (`--config`, or `/etc/ganpd/ganpd.toml`).
    pub file: Option<PathBuf>,
    /// Environment variables (name, value); only `GANPD_*` are used.
    pub env: Vec<(String, String)>,
}

impl Sources {
    /// The standard layers for `ganpd run [--config FILE]` in the current process.
    pub fn standard(config: Option<&Path>) -> Self {
        let defaults = PathBuf::from("config/default.toml");
        let etc = PathBuf::from("/etc/ganpd/ganpd.toml");
        Self {
            defaults_file: defaults.exists().then_some(defaults),
            file: config
                .map(Path::to_path_buf)
                .or_else(|| etc.exists().then_some(etc)),
            env: std::env::vars()
                .filter(|(k, _)| k.starts_with("GANPD_"))
                .collect(),
        }
    }
}

impl DaemonConfig {
    /// The mission configuration this config and a scenario give: the scenario's set-up with
    /// the daemon's acceptance radius, settle, selection, margin, offset and fusion settings.
    pub fn mission_config(&self, s: &Scenario, next_path: Option<Vec<[f64; 2]>>) -> MissionConfig {
        let end = match self.mission.end_action {
            EndChoice::Land => EndAction::Land,
            EndChoice::Return => EndAction::ReturnToStart,
            EndChoice::Continue => EndAction::Continue {
                path: next_path.unwrap_or_default(),
            },
        };
        let mut m = setup::mission_config(
            s,
            setup::planner_for(s, self.mission.planner.into()),
            self.mission.seed,
            end,
        );
        m.acceptance_radius_m = self.mission.acceptance_radius_m;
        m.drop_settle_fixes = self.mission.drop_settle_fixes;
        m.limits.selection = self.ranging.selection;
        m.limits.range_margin_m = self.mission.range_margin_m;
        m.limits.tie_margin_m = self.mission.tie_margin_m;
        m.limits.release_hold_m = self.mission.release_hold_m;
        m.offset.enabled = self.ranging.offset_correction;
        m.joint = self.mission_config_joint();
        m.binding = Some(self.anchors);
        m.fusion = FusionSettings {
            calibration: self.ranging.calibration,
            height_tolerance_m: self.ranging.height_tolerance_m,
            residual_gate: self.ranging.residual_gate,
            range_max_m: s.range_max_m,
            refine: true,
            ..FusionSettings::default()
        };
        m
    }

    /// The joint estimator's settings when it is on (`ranging.joint_estimator`).
    pub fn mission_config_joint(&self) -> Option<crate::nav::joint::JointSettings> {
        self.ranging.joint_estimator.then_some(self.ranging.joint)
    }

    /// The anchor map of a scenario with the per-anchor calibrations of this config.
    pub fn anchor_map(&self, s: &Scenario) -> AnchorMap {
        let mut map = setup::anchor_map(s);
        for (id, cal) in &self.ranging.anchor_calibration {
            if let Some(k) = parse_id(id).and_then(|i| map.index_of(i)) {
                map.set_calibration(k, *cal);
            }
        }
        map
    }
}

fn layer_error(layer: &str, e: impl std::fmt::Display) -> ConfigError {
    ConfigError(format!("{layer}: {e}"))
}

/// Load and validate the configuration from `sources`.
pub fn load(sources: &Sources) -> Result<DaemonConfig, ConfigError> {
    use config::{Config, Environment, File, FileFormat};
    // Each layer is checked alone first, so that an unknown key or a wrong type is blamed on
    // the layer that holds it.
    let mut b = Config::builder().add_source(File::from_str(DEFAULT_TOML, FileFormat::Toml));
    if let Some(p) = &sources.defaults_file {
        check_layer(
            &p.display().to_string(),
            File::from(p.as_path()).format(FileFormat::Toml),
        )?;
        b = b.add_source(File::from(p.as_path()).format(FileFormat::Toml));
    }
    if let Some(p) = &sources.file {
        if !p.exists() {
            return Err(ConfigError(format!("{}: file not found", p.display())));
        }
        check_layer(
            &p.display().to_string(),
            File::from(p.as_path()).format(FileFormat::Toml),
        )?;
        b = b.add_source(File::from(p.as_path()).format(FileFormat::Toml));
    }
    let env_map: config::Map<String, String> = sources
        .env
        .iter()
        .filter(|(k, _)| k.starts_with("GANPD_"))
        .cloned()
        .collect();
    let env = || {
        Environment::with_prefix("GANPD")
            .prefix_separator("_")
            .separator("__")
            .try_parsing(true)
            .source(Some(env_map.clone()))
    };
    check_layer("environment (GANPD_*)", env())?;
    b = b.add_source(env());
    let merged = b.build().map_err(|e| layer_error("merging layers", e))?;
    let cfg: DaemonConfig = merged
        .try_deserialize()
        .map_err(|e| layer_error("merged configuration", e))?;
    validate(&cfg)?;
    Ok(cfg)
}

/// Deserialize the defaults with one layer on top, to blame that layer for what it adds.
fn check_layer<S>(name: &str, source: S) -> Result<(), ConfigError>
where
    S: config::Source + Send + Sync + 'static,
{
    use config::{Config, File, FileFormat};
    let c = Config::builder()
        .add_source(File::from_str(DEFAULT_TOML, FileFormat::Toml))
        .add_source(source)
        .build()
        .map_err(|e| layer_error(name, e))?;
    c.try_deserialize::<DaemonConfig>()
        .map(|_| ())
        .map_err(|e| layer_error(name, e))
}

fn default_ready_poll_hz() -> f64 {
    50.0
}

fn range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ConfigError(format!(
            "key `{key}`: {v} is outside {lo}..={hi}"
        )))
    }
}

/// Range checks the types cannot express.
/// `cfg` with `key` (dotted, e.g. `ranging.joint_estimator`) set to `value` (TOML: a number,
/// `true`, `"text"`, an array; a bare word is taken as a string), then validated: what
/// `ganpd sitl --set` does to the in-process daemon's configuration. An unknown key or a value
/// of the wrong type is an error that names the key.
pub fn with_override(
    cfg: &DaemonConfig,
    key: &str,
    value: &str,
) -> Result<DaemonConfig, ConfigError> {
    let err = |why: String| ConfigError(format!("--set {key}={value}: {why}"));
    let mut root = toml::Value::try_from(cfg).map_err(|e| err(e.to_string()))?;
    let v: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {value}")) {
        Ok(mut t) => t.remove("v").expect("parsed key v"),
        Err(_) => toml::Value::String(value.to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(err("not a dotted key".into()));
    }
    let mut at = &mut root;
    for p in &parts[..parts.len() - 1] {
        at = at
            .as_table_mut()
            .and_then(|t| t.get_mut(*p))
            .ok_or_else(|| err(format!("no table `{p}` in the configuration")))?;
    }
    let table = at
        .as_table_mut()
        .ok_or_else(|| err("its parent is not a table".into()))?;
    table.insert(parts[parts.len() - 1].to_string(), v);
    let out: DaemonConfig = root
        .try_into()
        .map_err(|e: toml::de::Error| err(e.message().to_string()))?;
    validate(&out)?;
    Ok(out)
}

pub fn validate(c: &DaemonConfig) -> Result<(), ConfigError> {
    range(
        "mission.battery_land_percent",
        c.mission.battery_land_percent,
        0.0,
        100.0,
    )?;
    range("mission.altitude_m", c.mission.altitude_m, 0.2, 50.0)?;
    range(
        "mission.drop_settle_fixes",
        c.mission.drop_settle_fixes as f64,
        1.0,
        100.0,
    )?;
    range(
        "mission.range_margin_m",
        c.mission.range_margin_m,
        0.0,
        crate::planner::RANGE_MARGIN_MAX_M,
    )?;
    range("mission.tie_margin_m", c.mission.tie_margin_m, 0.0, 2.0)?;
    range(
        "mission.release_hold_m",
        c.mission.release_hold_m,
        0.0,
        crate::planner::RELEASE_HOLD_MAX_M,
    )?;
    range(
        "mission.acceptance_radius_m",
        c.mission.acceptance_radius_m,
        0.05,
        5.0,
    )?;
    if c.ranging.offset_correction && c.ranging.joint_estimator {
        return Err(ConfigError(
            "keys `ranging.offset_correction` and `ranging.joint_estimator`: both true; they \
             estimate the same anchors two ways, choose one"
                .into(),
        ));
    }
    c.ranging
        .joint
        .validate()
        .map_err(|(k, why)| ConfigError(format!("key `ranging.joint.{k}`: {why}")))?;
    if c.mission.end_action == EndChoice::Continue && c.mission.next_path.is_none() {
        return Err(ConfigError(
            "key `mission.next_path`: required when mission.end_action = \"continue\"".into(),
        ));
    }
    range("mission.climb_rate_m_s", c.mission.climb_rate_m_s, 0.1, 5.0)?;
    range("failsafe.pdop_hold_s", c.failsafe.pdop_hold_s, 0.0, 30.0)?;
    range("anchors.window_s", c.anchors.window_s, 1.0, 600.0)?;
    range(
        "anchors.confirm_s",
        c.anchors.confirm_s,
        0.0,
        c.anchors.window_s,
    )?;
    range(
        "anchors.min_consistent",
        f64::from(c.anchors.min_consistent),
        1.0,
        1000.0,
    )?;
    range("anchors.gate_m", c.anchors.gate_m, 0.05, 20.0)?;
    range(
        "mavlink.offboard_lead_s",
        c.mavlink.offboard_lead_s,
        0.5,
        10.0,
    )?;
    if c.serial.port.trim().is_empty() {
        return Err(ConfigError("key `serial.port`: empty".into()));
    }
    if c.serial.baud != 115_200 {
        return Err(ConfigError(format!(
            "key `serial.baud`: the DWM1001 UART runs at 115200, got {}",
            c.serial.baud
        )));
    }
    range("serial.update_rate_hz", c.serial.update_rate_hz, 0.1, 10.0)?;
    range("serial.stale_after_s", c.serial.stale_after_s, 0.05, 10.0)?;
    if c.serial.ready_poll_hz != 0.0 {
        range("serial.ready_poll_hz", c.serial.ready_poll_hz, 1.0, 200.0)?;
    }
    range(
        "serial.reconnect_initial_s",
        c.serial.reconnect_initial_s,
        0.01,
        60.0,
    )?;
    range(
        "serial.reconnect_max_s",
        c.serial.reconnect_max_s,
        c.serial.reconnect_initial_s,
        600.0,
    )?;
    let cal = |key: &str, k: &RangeCalibration| -> Result<(), ConfigError> {
        range(&format!("{key}.sigma_m"), k.sigma_m, 1e-4, 5.0)?;
        range(&format!("{key}.bias_m"), k.bias_m, -5.0, 5.0)?;
        range(&format!("{key}.bias_per_m"), k.bias_per_m, -0.5, 0.5)
    };
    cal("ranging.calibration", &c.ranging.calibration)?;
    for (id, k) in &c.ranging.anchor_calibration {
        if crate::nav::anchors::parse_id(id).is_none() {
            return Err(ConfigError(format!(
                "key `ranging.anchor_calibration.{id}`: `{id}` is not a 4-hex-digit short address"
            )));
        }
        cal(&format!("ranging.anchor_calibration.{id}"), k)?;
    }
    range(
        "ranging.height_tolerance_m",
        c.ranging.height_tolerance_m,
        0.0,
        5.0,
    )?;
    range("ranging.residual_gate", c.ranging.residual_gate, 1.0, 1e6)?;
    if c.mavlink.system_id == 0 {
        return Err(ConfigError(
            "key `mavlink.system_id`: 0 is the broadcast id".into(),
        ));
    }
    range(
        "mavlink.setpoint_rate_hz",
        c.mavlink.setpoint_rate_hz,
        2.5,
        100.0,
    )?;
    range(
        "mavlink.heartbeat_timeout_s",
        c.mavlink.heartbeat_timeout_s,
        0.5,
        60.0,
    )?;
    range(
        "mavlink.command_timeout_s",
        c.mavlink.command_timeout_s,
        0.05,
        10.0,
    )?;
    if c.mavlink.command_retries > 10 {
        return Err(ConfigError(
            "key `mavlink.command_retries`: at most 10".into(),
        ));
    }
    range(
        "frame.map_x_heading_deg",
        c.frame.map_x_heading_deg,
        -360.0,
        360.0,
    )?;
    for (k, v) in [
        ("frame.origin_north_m", c.frame.origin_north_m),
        ("frame.origin_east_m", c.frame.origin_east_m),
        ("frame.plane_down_m", c.frame.plane_down_m),
    ] {
        range(k, v, -1e5, 1e5)?;
    }
    if !(1..=6).contains(&c.drop.actuator_index) {
        return Err(ConfigError("key `drop.actuator_index`: 1..=6".into()));
    }
    range(
        "drop.actuator_release_value",
        c.drop.actuator_release_value,
        -1.0,
        1.0,
    )?;
    range(
        "drop.servo_release_pwm",
        f64::from(c.drop.servo_release_pwm),
        500.0,
        2500.0,
    )?;
    range(
        "failsafe.uwb_timeout_s",
        c.failsafe.uwb_timeout_s,
        0.1,
        60.0,
    )?;
    range(
        "failsafe.action_after_s",
        c.failsafe.action_after_s,
        0.0,
        3600.0,
    )?;
    if tracing_subscriber::EnvFilter::try_new(&c.log.level).is_err() {
        return Err(ConfigError(format!(
            "key `log.level`: `{}` is not a filter",
            c.log.level
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_file(text: &str) -> Result<DaemonConfig, ConfigError> {
        // One directory per call: tests run in parallel, and two texts may be of one length.
        static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("ganpd-cfg-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("ganpd.toml");
        std::fs::write(&p, text).unwrap();
        load(&Sources {
            file: Some(p),
            ..Sources::default()
        })
    }

    fn with_env(k: &str, v: &str) -> Result<DaemonConfig, ConfigError> {
        load(&Sources {
            env: vec![(k.into(), v.into())],
            ..Sources::default()
        })
    }

    #[test]
    fn defaults_are_valid() {
        let c = load(&Sources::default()).unwrap();
        assert_eq!(c.mavlink.component_id, 191);
        assert_eq!(c.mavlink.setpoint_rate_hz, 20.0);
        assert_eq!(c.serial.baud, 115_200);
    }

    #[test]
    fn the_map_estimator_keys_are_checked_and_set_overrides_them() {
        let c = load(&Sources::default()).unwrap();
        let j = with_override(&c, "ranging.joint_estimator", "true").unwrap();
        assert!(j.ranging.joint_estimator);
        assert!(j.mission_config_joint().is_some());
        let j = with_override(&j, "ranging.joint.window", "20").unwrap();
        assert_eq!(j.ranging.joint.window, 20);
        // Both estimators at once, a bad setting, a typo and a wrong type: errors naming the key.
        let e = with_override(&j, "ranging.offset_correction", "true")
            .unwrap_err()
            .0;
        assert!(
            e.contains("ranging.offset_correction") && e.contains("ranging.joint_estimator"),
            "{e}"
        );
        let e = with_override(&c, "ranging.joint.window", "1")
            .unwrap_err()
            .0;
        assert!(e.contains("key `ranging.joint.window`"), "{e}");
        let e = with_override(&c, "ranging.joint_estimatr", "true")
            .unwrap_err()
            .0;
        assert!(e.contains("joint_estimatr"), "{e}");
        let e = with_override(&c, "ranging.joint_estimator", "maybe")
            .unwrap_err()
            .0;
        assert!(e.contains("--set ranging.joint_estimator=maybe"), "{e}");
        let e = with_override(&c, "rangin.joint_estimator", "true")
            .unwrap_err()
            .0;
        assert!(e.contains("no table `rangin`"), "{e}");
        let e = with_file("[ranging]\njoint_estimator = true\noffset_correction = true\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("both true"), "{e}");
    }

    #[test]
    fn the_release_hold_reaches_the_planners_limits_and_is_range_checked() {
        let c = load(&Sources::default()).unwrap();
        assert_eq!(c.mission.release_hold_m, crate::planner::RELEASE_HOLD_M);
        let s = Scenario::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/scenarios/corridor-60m.toml"),
        )
        .unwrap();
        let tight = with_override(&c, "mission.release_hold_m", "0.4").unwrap();
        assert_eq!(tight.mission_config(&s, None).limits.release_hold_m, 0.4);
        assert_eq!(
            c.mission_config(&s, None).limits.release_hold_m,
            crate::planner::RELEASE_HOLD_M
        );
        refused(&c, "mission.release_hold_m", &["-0.1", "5.5"], "\"wide\"");
    }

    /// Each of `out_of_range` is refused naming the key as out of its range, and `wrong_type`
    /// naming the key.
    fn refused(c: &DaemonConfig, key: &str, out_of_range: &[&str], wrong_type: &str) {
        for bad in out_of_range {
            let e = with_override(c, key, bad).unwrap_err().0;
            assert!(e.contains(&format!("key `{key}`")), "{bad}: {e}");
        }
        let e = with_override(c, key, wrong_type).unwrap_err().0;
        assert!(e.contains(key), "{e}");
    }

    #[test]
    fn the_tlv_status_poll_rate_is_off_or_within_its_range() {
        let c = load(&Sources::default()).unwrap();
        assert_eq!(c.serial.ready_poll_hz, 50.0);
        let off = with_override(&c, "serial.ready_poll_hz", "0.0").unwrap();
        assert_eq!(off.serial.ready_poll_hz, 0.0);
        refused(
            &c,
            "serial.ready_poll_hz",
            &["0.5", "500.0", "-1.0"],
            "\"fast\"",
        );
    }

    #[test]
    fn file_and_env_layers_override() {
        let c =
            with_file("[mavlink]\nsetpoint_rate_hz = 30.0\nautopilot = \"ardupilot\"\n").unwrap();
        assert_eq!(c.mavlink.setpoint_rate_hz, 30.0);
        assert_eq!(c.mavlink.autopilot, Autopilot::Ardupilot);
        let c = with_env("GANPD_MAVLINK__SETPOINT_RATE_HZ", "50").unwrap();
        assert_eq!(c.mavlink.setpoint_rate_hz, 50.0);
        let c = with_env("GANPD_SERIAL__PORT", "/dev/ttyUSB3").unwrap();
        assert_eq!(c.serial.port, "/dev/ttyUSB3");
        let c = with_env("GANPD_MAVLINK__GCS_SYSTEM_ID", "255").unwrap();
        assert_eq!(c.mavlink.gcs_system_id, Some(255));
    }

    /// Embedded defaults < defaults file < the user's file < environment, key by key: each
    /// layer wins over those below it for the keys it sets and leaves the others alone.
    #[test]
    fn environment_over_file_over_defaults_file_over_embedded_defaults() {
        let dir = std::env::temp_dir().join(format!("ganpd-layers-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let defaults = dir.join("default.toml");
        std::fs::write(
            &defaults,
            "[mavlink]\nsetpoint_rate_hz = 25.0\nheartbeat_timeout_s = 4.0\ncommand_retries = 5\n",
        )
        .unwrap();
        let file = dir.join("ganpd.toml");
        std::fs::write(
            &file,
            "[mavlink]\nsetpoint_rate_hz = 30.0\nheartbeat_timeout_s = 6.0\n",
        )
        .unwrap();
        let embedded = load(&Sources::default()).unwrap().mavlink;
        let c = load(&Sources {
            defaults_file: Some(defaults),
            file: Some(file),
            env: vec![
                ("GANPD_MAVLINK__SETPOINT_RATE_HZ".into(), "40".into()),
                // Not ours: ignored.
                ("MAVLINK__HEARTBEAT_TIMEOUT_S".into(), "9".into()),
            ],
        })
        .unwrap()
        .mavlink;
        assert_eq!(c.setpoint_rate_hz, 40.0, "environment over file");
        assert_eq!(c.heartbeat_timeout_s, 6.0, "file over defaults file");
        assert_eq!(c.command_retries, 5, "defaults file over embedded");
        assert_ne!(embedded.command_retries, 5);
        assert_eq!(c.command_timeout_s, embedded.command_timeout_s, "embedded");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn errors_name_key_and_layer() {
        let e = with_file("[mavlink]\nsetpoint_rate_hz = \"fast\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ganpd.toml") && e.contains("setpoint_rate_hz"),
            "{e}"
        );
        let e = with_file("[mavlink]\nsetpoint_rate = 20.0\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ganpd.toml") && e.contains("setpoint_rate"),
            "{e}"
        );
        let e = with_file("[mavlink]\nsetpoint_rate_hz = 1000.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("key `mavlink.setpoint_rate_hz`"), "{e}");
        let e = with_env("GANPD_SERIAL__BAUD", "lots")
            .unwrap_err()
            .to_string();
        assert!(e.contains("environment") && e.contains("baud"), "{e}");
        let e = with_env("GANPD_SERIAL__PROT", "/dev/x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("environment") && e.contains("prot"), "{e}");
        let e = with_file("[mavlink]\naddress = \"carrier-pigeon:1\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("key `mavlink.address`"), "{e}");
        let e = with_file(
            "[ranging.anchor_calibration.XYZ]\nbias_m = 0.0\nbias_per_m = 0.0\nsigma_m = 0.03\n",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("ranging.anchor_calibration.XYZ") || e.contains("anchor_calibration.xyz"),
            "{e}"
        );
        let e = load(&Sources {
            file: Some("/nonexistent/ganpd.toml".into()),
            ..Sources::default()
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("/nonexistent/ganpd.toml: file not found"), "{e}");
    }
}
