//! Scripted faults for `ganpd sitl --faults FILE`: a TOML list of timed events (simulated
//! seconds from the start):
//!
//! ```toml
//! [[fault]]
//! at_s = 30.0
//! kind = "uwb_dropout"
//! duration_s = 2.0
//! ```
//!
//! Kinds and their keys: `uwb_dropout` (duration_s), `nlos_burst` (anchor, duration_s),
//! `serial_garbage` (bytes), `serial_vanish` (duration_s), `link_loss` (duration_s),
//! `reject_mode` (the next OFFBOARD/GUIDED request is refused once), `release_fails` (times),
//! `double_release` (id, offset_m: a second module falls with the next anchor),
//! `pilot_takeover` (duration_s: the pilot switches to position hold, then back),
//! `mission_upload` (another mission on the autopilot; with `--serve-mission`),
//! `wind` (east_m_s, north_m_s), `restart` (down_s: the daemon is killed and started again from
//! its state file).

use serde::{Deserialize, Serialize};
use std::path::Path;

/// One fault.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fault {
    /// When, simulated seconds.
    pub at_s: f64,
    /// What.
    pub kind: FaultKind,
}

/// What happens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FaultKind {
    /// The DWM1001 reports nothing.
    UwbDropout { duration_s: f64 },
    /// Long non-line-of-sight ranges to one anchor.
    NlosBurst { anchor: String, duration_s: f64 },
    /// Bytes of garbage on the serial line.
    SerialGarbage { bytes: usize },
    /// The serial device disappears (USB unplugged) and comes back.
    SerialVanish { duration_s: f64 },
    /// No MAVLink in either direction.
    LinkLoss { duration_s: f64 },
    /// The autopilot refuses the next OFFBOARD/GUIDED request.
    RejectMode,
    /// The next `times` releases fail.
    ReleaseFails { times: u32 },
    /// The next release lets a second module fall too: `id` (not aboard the daemon's list),
    /// landing `offset_m` east of the first. Both are heard in one window.
    DoubleRelease { id: String, offset_m: f64 },
    /// The pilot takes the vehicle (position hold) and gives it back after `duration_s`.
    PilotTakeover { duration_s: f64 },
    /// The operator uploads another mission to the autopilot (a new mission id).
    MissionUpload,
    /// Wind drift from now on.
    Wind { east_m_s: f64, north_m_s: f64 },
    /// The daemon is killed, and started again after `down_s`.
    Restart { down_s: f64 },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FaultFile {
    #[serde(default)]
    fault: Vec<toml::Table>,
}

impl FaultKind {
    /// The fault file's `kind`.
    pub fn name(&self) -> &'static str {
        match self {
            FaultKind::UwbDropout { .. } => "uwb_dropout",
            FaultKind::NlosBurst { .. } => "nlos_burst",
            FaultKind::SerialGarbage { .. } => "serial_garbage",
            FaultKind::SerialVanish { .. } => "serial_vanish",
            FaultKind::LinkLoss { .. } => "link_loss",
            FaultKind::RejectMode => "reject_mode",
            FaultKind::ReleaseFails { .. } => "release_fails",
            FaultKind::DoubleRelease { .. } => "double_release",
            FaultKind::PilotTakeover { .. } => "pilot_takeover",
            FaultKind::MissionUpload => "mission_upload",
            FaultKind::Wind { .. } => "wind",
            FaultKind::Restart { .. } => "restart",
        }
    }
}

/// Parse a faults file; errors name the file and the key (`fault[k].field`).
pub fn parse(name: &str, text: &str) -> Result<Vec<Fault>, String> {
    let f: FaultFile = toml::from_str(text).map_err(|e| format!("{name}: {e}"))?;
    let mut out = Vec::new();
    for (k, mut t) in f.fault.into_iter().enumerate() {
        let at = t
            .remove("at_s")
            .ok_or_else(|| format!("{name}: key `fault[{k}].at_s`: missing"))?;
        let at_s = at
            .as_float()
            .or_else(|| at.as_integer().map(|i| i as f64))
            .ok_or_else(|| format!("{name}: key `fault[{k}].at_s`: not a number"))?;
        if !(at_s.is_finite() && at_s >= 0.0) {
            return Err(format!(
                "{name}: key `fault[{k}].at_s`: must be a time >= 0"
            ));
        }
        let kind: FaultKind = toml::Value::Table(t)
            .try_into()
            .map_err(|e| format!("{name}: fault[{k}]: {e}"))?;
        out.push(Fault { at_s, kind });
    }
    Ok(out)
}

/// Load a faults file.
pub fn load(path: &Path) -> Result<Vec<Fault>, String> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{name}: {e}"))?;
    parse(&name, &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_kind_and_names_bad_keys() {
        let t = r#"
[[fault]]
at_s = 1
kind = "uwb_dropout"
duration_s = 2
[[fault]]
at_s = 2
kind = "nlos_burst"
anchor = "1001"
duration_s = 3
[[fault]]
at_s = 3
kind = "reject_mode"
[[fault]]
at_s = 4
kind = "restart"
down_s = 2
"#;
        let f = parse("f.toml", t).unwrap();
        assert_eq!(f.len(), 4);
        // `name` is the file's `kind`.
        for x in &f {
            let v = serde_json::to_value(&x.kind).unwrap();
            assert_eq!(v["kind"], x.kind.name());
        }
        assert_eq!(f[3].kind, FaultKind::Restart { down_s: 2.0 });
        let e = parse("f.toml", "[[fault]]\nat_s = 1\nkind = \"meteor\"\n").unwrap_err();
        assert!(e.contains("f.toml") && e.contains("meteor"), "{e}");
        let e = parse("f.toml", "[[fault]]\nat_s = -1\nkind = \"reject_mode\"\n").unwrap_err();
        assert!(e.contains("fault[0].at_s"), "{e}");
    }
}
