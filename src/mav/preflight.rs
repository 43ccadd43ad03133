//! The autopilot half of `ganpd check`, sans-IO: which parameters a GNSS-denied UWB flight
//! needs (the README's tables, `../shared/reference/mavlink.md`), reading them one by one with
//! PARAM_REQUEST_READ (retried), and judging each value with the reason and the fix.

use super::autopilot::Flavour;
use mavlink::dialects::common::{MavMessage, MavParamType, PARAM_REQUEST_READ_DATA};

/// How a check came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Ok,
    Warning,
    Failed,
}

impl Level {
    /// The word printed at the start of the line.
    pub fn word(self) -> &'static str {
        match self {
            Level::Ok => "ok",
            Level::Warning => "warning",
            Level::Failed => "failed",
        }
    }
}

/// One line of the check.
#[derive(Debug, Clone, PartialEq)]
pub struct Finding {
    pub level: Level,
    /// What was checked (a parameter name, "serial", "heartbeat"...).
    pub what: String,
    /// What was found and, unless ok, what to do.
    pub detail: String,
}

impl Finding {
    pub fn new(level: Level, what: impl Into<String>, detail: impl Into<String>) -> Self {
        Self {
            level,
            what: what.into(),
            detail: detail.into(),
        }
    }
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:<8} {:<16} {}",
            self.level.word(),
            self.what,
            self.detail
        )
    }
}

/// What the daemon's configuration implies for the parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Expect {
    pub flavour: Flavour,
    /// The vision message is ODOMETRY (it carries velocity too).
    pub odometry: bool,
}

/// The parameters read for a flavour, in the order printed.
pub fn parameters(flavour: Flavour) -> &'static [&'static str] {
    match flavour {
        Flavour::Px4 => &[
            "EKF2_EV_CTRL",
            "EKF2_HGT_REF",
            "EKF2_GPS_CTRL",
            "EKF2_EV_DELAY",
            "COM_OF_LOSS_T",
            "COM_OBL_RC_ACT",
            "COM_RC_IN_MODE",
        ],
        Flavour::Ardupilot => &[
            "VISO_TYPE",
            "EK3_SRC1_POSXY",
            "EK3_SRC1_VELXY",
            "EK3_SRC1_POSZ",
            "GPS1_TYPE",
            "GUID_TIMEOUT",
            "FS_GCS_ENABLE",
        ],
    }
}

/// Judge parameter `name` = `v` (decoded, [`decode_value`]).
pub fn judge(e: &Expect, name: &str, v: f64) -> Finding {
    use Level::*;
    let i = v.round() as i64;
    let (level, detail) = match name {
        "EKF2_EV_CTRL" if i & 1 == 0 => (
            Failed,
            format!("{i}: horizontal vision position not fused; set bit 0 (EKF2_EV_CTRL = 1)"),
        ),
        "EKF2_EV_CTRL" if i & 0b1110 != 0 && !e.odometry => (
            Warning,
            format!("{i}: fuses vision height/velocity/yaw the daemon does not send; set 1"),
        ),
        "EKF2_HGT_REF" if i == 3 => (
            Failed,
            "3 (vision): the daemon sends no height; use 0 (baro) or 2 (range finder)".into(),
        ),
        "EKF2_GPS_CTRL" if i != 0 => (
            Warning,
            format!("{i}: GNSS fused; set 0 where there is none (it fights the UWB position)"),
        ),
        "EKF2_EV_DELAY" if v <= 0.0 => (
            Warning,
            format!("{v} ms: the DWM1001 fix is 50 to 150 ms old; tune it from a log"),
        ),
        "COM_OF_LOSS_T" if v > 2.0 => (
            Warning,
            format!("{v} s: a stalled companion is noticed late; 1.0 is advised"),
        ),
        "COM_OBL_RC_ACT" if i == 3 => (
            Warning,
            "3 (Return): needs a home and GNSS; use 0 (Position) or 4 (Land)".into(),
        ),
        "VISO_TYPE" if i != 1 => (
            Failed,
            format!("{i}: not MAVLink external navigation; set VISO_TYPE = 1"),
        ),
        "EK3_SRC1_POSXY" if i != 6 => (
            Failed,
            format!("{i}: horizontal position not from ExternalNav; set EK3_SRC1_POSXY = 6"),
        ),
        "EK3_SRC1_VELXY" if i == 6 && !e.odometry => (
            Warning,
            "6 (ExternalNav): VISION_POSITION_ESTIMATE carries no velocity; set 0, or send \
             mavlink.vision_message = \"odometry\""
                .into(),
        ),
        "EK3_SRC1_POSZ" if i == 6 => (
            Failed,
            "6 (ExternalNav): the daemon sends no height; use 1 (baro) or 2 (range finder)".into(),
        ),
        "GPS1_TYPE" if i != 0 => (
            Warning,
            format!("{i}: a GPS is configured; set 0 where there is none"),
        ),
        "GUID_TIMEOUT" if !(0.5..=5.0).contains(&v) => (
            Warning,
            format!("{v} s: stopped setpoints are noticed late or never; 3 is the default"),
        ),
        _ => (Ok, fmt_value(v)),
    };
    Finding::new(level, name, detail)
}

fn fmt_value(v: f64) -> String {
    if v.fract() == 0.0 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

/// A PARAM_VALUE's value as a number. PX4 sends integer parameters bytewise in the float's
/// bits (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot casts them to float.
pub fn decode_value(flavour: Flavour, value: f32, ty: MavParamType) -> f64 {
    use MavParamType::*;
    if flavour == Flavour::Ardupilot {
        return f64::from(value);
    }
    let b = value.to_le_bytes();
    match ty {
        MAV_PARAM_TYPE_UINT8 => f64::from(b[0]),
        MAV_PARAM_TYPE_INT8 => f64::from(b[0] as i8),
        MAV_PARAM_TYPE_UINT16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
        MAV_PARAM_TYPE_INT16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
        MAV_PARAM_TYPE_UINT32 => f64::from(u32::from_le_bytes(b)),
        MAV_PARAM_TYPE_INT32 => f64::from(i32::from_le_bytes(b)),
        _ => f64::from(value),
    }
}

/// The inverse of [`decode_value`]: what an autopilot of `flavour` sends for `v`.
pub fn encode_value(flavour: Flavour, v: f64, ty: MavParamType) -> f32 {
    if flavour == Flavour::Ardupilot || ty == MavParamType::MAV_PARAM_TYPE_REAL32 {
        return v as f32;
    }
    f32::from_le_bytes((v as i32).to_le_bytes())
}

/// Reads parameters one at a time: a request, up to `tries` sends `timeout_s` apart, then the
/// next name.
#[derive(Debug, Clone)]
pub struct ParamReader {
    target: (u8, u8),
    flavour: Flavour,
    names: Vec<String>,
    values: Vec<Option<f64>>,
    k: usize,
    sent: u32,
    last_sent: f64,
    tries: u32,
    timeout_s: f64,
}

impl ParamReader {
    /// Read `names` from system/component `target` of an autopilot of `flavour`.
    pub fn new(target: (u8, u8), flavour: Flavour, names: &[&str]) -> Self {
        Self {
            target,
            flavour,
            names: names.iter().map(|s| s.to_string()).collect(),
            values: vec![None; names.len()],
            k: 0,
            sent: 0,
            last_sent: f64::NEG_INFINITY,
            tries: 3,
            timeout_s: 1.0,
        }
    }

    /// The request due at `now`, if any.
    pub fn poll_transmit(&mut self, now: f64) -> Option<MavMessage> {
        while self.k < self.names.len() {
            if self.values[self.k].is_some() {
                self.next();
                continue;
            }
            if now - self.last_sent < self.timeout_s {
                return None;
            }
            if self.sent >= self.tries {
                self.next();
                continue;
            }
            self.sent += 1;
            self.last_sent = now;
            return Some(MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: -1,
                target_system: self.target.0,
                target_component: self.target.1,
                param_id: self.names[self.k].as_str().into(),
            }));
        }
        None
    }

    fn next(&mut self) {
        self.k += 1;
        self.sent = 0;
        self.last_sent = f64::NEG_INFINITY;
    }

    /// A message from the autopilot (PARAM_VALUE of any requested name counts).
    pub fn handle(&mut self, msg: &MavMessage) {
        if let MavMessage::PARAM_VALUE(p) = msg {
            let id = p.param_id.to_str().unwrap_or("").trim_end_matches('\0');
            if let Some(k) = self.names.iter().position(|n| n == id) {
                self.values[k] = Some(decode_value(self.flavour, p.param_value, p.param_type));
            }
        }
    }

    /// Every name answered or given up.
    pub fn done(&self) -> bool {
        self.k >= self.names.len()
    }

    /// The values read, in the order asked (`None`: no answer).
    pub fn values(&self) -> Vec<(String, Option<f64>)> {
        self.names
            .iter()
            .cloned()
            .zip(self.values.iter().copied())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::PARAM_VALUE_DATA;

    fn value(name: &str, v: f32, ty: MavParamType) -> MavMessage {
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: v,
            param_count: 1,
            param_index: 0,
            param_id: name.into(),
            param_type: ty,
        })
    }

    #[test]
    fn px4_integers_are_bytewise_and_ardupilot_casts() {
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        let px4 = encode_value(Flavour::Px4, 1.0, int);
        assert_eq!(px4.to_bits(), 1, "bytewise: the int's bits");
        assert_eq!(decode_value(Flavour::Px4, px4, int), 1.0);
        assert_eq!(decode_value(Flavour::Ardupilot, 6.0, int), 6.0);
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        assert_eq!(decode_value(Flavour::Px4, 0.05, real), f64::from(0.05f32));
    }

    #[test]
    fn reads_one_at_a_time_retries_then_moves_on() {
        let mut r = ParamReader::new((1, 1), Flavour::Px4, &["EKF2_EV_CTRL", "COM_OF_LOSS_T"]);
        let Some(MavMessage::PARAM_REQUEST_READ(q)) = r.poll_transmit(0.0) else {
            panic!()
        };
        assert_eq!(
            q.param_id.to_str().unwrap().trim_end_matches('\0'),
            "EKF2_EV_CTRL"
        );
        assert_eq!((q.target_system, q.param_index), (1, -1));
        assert!(r.poll_transmit(0.5).is_none(), "waits for the answer");
        // No answer: sent again after the timeout, three times in all, then the next name.
        assert!(r.poll_transmit(1.0).is_some());
        assert!(r.poll_transmit(2.0).is_some());
        let Some(MavMessage::PARAM_REQUEST_READ(q)) = r.poll_transmit(3.0) else {
            panic!()
        };
        assert_eq!(
            q.param_id.to_str().unwrap().trim_end_matches('\0'),
            "COM_OF_LOSS_T"
        );
        r.handle(&value(
            "COM_OF_LOSS_T",
            1.0,
            MavParamType::MAV_PARAM_TYPE_REAL32,
        ));
        assert!(r.poll_transmit(3.1).is_none());
        assert!(r.done());
        assert_eq!(
            r.values(),
            vec![
                ("EKF2_EV_CTRL".into(), None),
                ("COM_OF_LOSS_T".into(), Some(1.0))
            ]
        );
    }

    #[test]
    fn judges_name_the_fix() {
        let px4 = Expect {
            flavour: Flavour::Px4,
            odometry: false,
        };
        let f = judge(&px4, "EKF2_EV_CTRL", 0.0);
        assert_eq!(f.level, Level::Failed);
        assert!(f.detail.contains("EKF2_EV_CTRL = 1"), "{f}");
        assert_eq!(judge(&px4, "EKF2_EV_CTRL", 1.0).level, Level::Ok);
        assert_eq!(judge(&px4, "EKF2_EV_CTRL", 15.0).level, Level::Warning);
        assert_eq!(judge(&px4, "EKF2_HGT_REF", 3.0).level, Level::Failed);
        let ap = Expect {
            flavour: Flavour::Ardupilot,
            odometry: false,
        };
        assert_eq!(judge(&ap, "EK3_SRC1_POSXY", 3.0).level, Level::Failed);
        assert_eq!(judge(&ap, "EK3_SRC1_POSXY", 6.0).level, Level::Ok);
        assert_eq!(judge(&ap, "VISO_TYPE", 0.0).level, Level::Failed);
        assert_eq!(judge(&ap, "EK3_SRC1_VELXY", 6.0).level, Level::Warning);
        let ap_odo = Expect {
            odometry: true,
            ..ap
        };
        assert_eq!(judge(&ap_odo, "EK3_SRC1_VELXY", 6.0).level, Level::Ok);
    }
}
