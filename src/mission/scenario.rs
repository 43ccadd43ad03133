//! Mission scenarios: the surveyed anchors A0, the exploration path S_p, the limits p^m and
//! rho^m, the payload, and optional planner and ranging settings, read from TOML.
//!
//! Every error names the file and the key (`anchor[2].x`, `path.waypoints[0]`, ...). See
//! `sitl/scenarios/` for the shipped files and `sitl/README.md` for the format.

use crate::addr::ShortAddr;
use crate::math::geometry::{Polyline, Vec2, v2};
use crate::math::pdop::{Selection, selected_pdop};
use crate::math::ranging::RangeCalibration;
pub use crate::planner::ganp::GanpSettings;
use crate::planner::{GreedySettings, LookaheadSettings};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::Path;

/// A surveyed or carried anchor: DWM1001 short address and map position.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AnchorSpec {
    /// Short address (4 hex digits in the file).
    pub id: ShortAddr,
    /// Map position, metres.
    pub position: Vec2,
    /// Height of the anchor above the anchors' plane, metres (0 for the plane itself).
    pub z: f64,
}

/// A validated scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scenario {
    /// Scenario name.
    pub name: String,
    /// p^m.
    pub pdop_max: f64,
    /// rho^m, metres.
    pub range_max_m: f64,
    /// Flight height above the anchors' plane, metres.
    pub altitude_m: f64,
    /// Surveyed anchors A0 (at least 4).
    pub anchors: Vec<AnchorSpec>,
    /// Short addresses of the anchors carried, in drop order: the listed `spare_ids`, else
    /// provisional labels D001... (skipping the surveyed ids) for addresses to be learned.
    pub spare_ids: Vec<ShortAddr>,
    /// `spare_ids` was listed in the file. When not, the daemon learns each spare's address
    /// after its release ([`crate::nav::binding`]).
    pub spare_ids_listed: bool,
    /// The exploration path's vertices, map frame.
    pub waypoints: Vec<Vec2>,
    /// Spacing of the path points q_i, metres.
    pub path_spacing_m: f64,
    /// Cruise speed, m/s.
    pub speed_m_s: f64,
    /// GANP's settings.
    pub ganp: GanpSettings,
    /// The greedy planner's settings.
    pub greedy: GreedySettings,
    /// The lookahead planner's settings.
    pub lookahead: LookaheadSettings,
    /// Which 4 anchors the simulated tag ranges to, and the planner assumes: `best` (the
    /// paper's model, the default) or `nearest` (what a DWM1001 does).
    pub selection: Selection,
    /// The planner's tie margin under the nearest 4, metres ([`crate::planner::Limits`]).
    pub tie_margin_m: f64,
    /// Ranging model of the simulated DWM1001.
    pub ranging: RangeCalibration,
}

/// Why a scenario was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{file}: {message}")]
    Io { file: String, message: String },
    /// TOML syntax or a key of the wrong type (the message carries line and key).
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    /// A key with a value the mission cannot use.
    #[error("{file}: key `{key}`: {message}")]
    Invalid {
        file: String,
        key: String,
        message: String,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAnchor {
    id: String,
    x: f64,
    y: f64,
    #[serde(default)]
    z: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRrt {
    seed: u64,
    start: [f64; 2],
    bounds: [f64; 4],
    length_m: f64,
    #[serde(default = "default_rrt_step")]
    step_m: f64,
}

fn default_rrt_step() -> f64 {
    3.0
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPath {
    waypoints: Option<Vec<[f64; 2]>>,
    rrt: Option<RawRrt>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    pdop_max: f64,
    range_max_m: f64,
    altitude_m: f64,
    spare_anchors: usize,
    spare_ids: Option<Vec<String>>,
    anchor: Vec<RawAnchor>,
    #[serde(default)]
    path: Option<RawPath>,
    #[serde(default)]
    path_spacing_m: Option<f64>,
    #[serde(default)]
    speed_m_s: Option<f64>,
    #[serde(default)]
    ganp: GanpSettings,
    #[serde(default)]
    greedy: GreedySettings,
    #[serde(default)]
    lookahead: LookaheadSettings,
    #[serde(default)]
    selection: Selection,
    #[serde(default)]
    tie_margin_m: Option<f64>,
    #[serde(default)]
    ranging: Option<RangeCalibration>,
}

/// A scenario written back as TOML (the daemon reads missions by path; flight logs carry it).
#[derive(Serialize)]
struct ScenarioToml {
    name: String,
    pdop_max: f64,
    range_max_m: f64,
    altitude_m: f64,
    spare_anchors: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    spare_ids: Option<Vec<ShortAddr>>,
    path_spacing_m: f64,
    speed_m_s: f64,
    ganp: GanpSettings,
    greedy: GreedySettings,
    lookahead: LookaheadSettings,
    selection: Selection,
    tie_margin_m: f64,
    ranging: crate::math::ranging::RangeCalibration,
    anchor: Vec<AnchorToml>,
    #[serde(skip_serializing_if = "Option::is_none")]
    path: Option<PathToml>,
}

#[derive(Serialize)]
struct AnchorToml {
    id: String,
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
struct PathToml {
    waypoints: Vec<[f64; 2]>,
}

impl From<&Scenario> for ScenarioToml {
    fn from(s: &Scenario) -> Self {
        Self {
            name: s.name.clone(),
            pdop_max: s.pdop_max,
            range_max_m: s.range_max_m,
            altitude_m: s.altitude_m,
            spare_anchors: s.spare_ids.len(),
            spare_ids: s.spare_ids_listed.then(|| s.spare_ids.clone()),
            path_spacing_m: s.path_spacing_m,
            speed_m_s: s.speed_m_s,
            ganp: s.ganp,
            greedy: s.greedy,
            lookahead: s.lookahead,
            selection: s.selection,
            tie_margin_m: s.tie_margin_m,
            ranging: s.ranging,
            anchor: s
                .anchors
                .iter()
                .map(|a| AnchorToml {
                    id: a.id.to_string(),
                    x: a.position.x,
                    y: a.position.y,
                    z: a.z,
                })
                .collect(),
            path: (!s.waypoints.is_empty()).then(|| PathToml {
                waypoints: s.waypoints.iter().map(|p| [p.x, p.y]).collect(),
            }),
        }
    }
}

/// A scenario file's name (for errors) and text.
fn read(path: &Path) -> Result<(String, String), ScenarioError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
        file: file.clone(),
        message: e.to_string(),
    })?;
    Ok((file, text))
}

/// The error-maker of one scenario file: key and message in, a [`ScenarioError`] out.
type Bad<'a> = dyn Fn(&str, String) -> ScenarioError + 'a;

/// The surveyed anchors, each id a 4-hex-digit address seen once.
fn surveyed_anchors(
    raw: &[RawAnchor],
    seen: &mut HashSet<ShortAddr>,
    bad: &Bad,
) -> Result<Vec<AnchorSpec>, ScenarioError> {
    let mut anchors = Vec::with_capacity(raw.len());
    for (k, a) in raw.iter().enumerate() {
        let id: ShortAddr = a.id.parse().map_err(|_| {
            bad(
                &format!("anchor[{k}].id"),
                format!("`{}` is not a 4-hex-digit short address", a.id),
            )
        })?;
        if !seen.insert(id) {
            return Err(bad(
                &format!("anchor[{k}].id"),
                format!("duplicate id {id}"),
            ));
        }
        for (name, v) in [("x", a.x), ("y", a.y), ("z", a.z)] {
            if !v.is_finite() {
                return Err(bad(
                    &format!("anchor[{k}].{name}"),
                    format!("{v} is not finite"),
                ));
            }
        }
        anchors.push(AnchorSpec {
            id,
            position: v2(a.x, a.y),
            z: a.z,
        });
    }
    Ok(anchors)
}

/// The spare anchors' ids: the listed ones (one per spare, unseen), else D001... skipping
/// the surveyed ids.
fn spare_ids(
    listed: Option<Vec<String>>,
    count: usize,
    seen: &mut HashSet<ShortAddr>,
    bad: &Bad,
) -> Result<Vec<ShortAddr>, ScenarioError> {
    Ok(match listed {
        Some(ids) => {
            if ids.len() != count {
                return Err(bad(
                    "spare_ids",
                    format!("{} ids given for spare_anchors = {}", ids.len(), count),
                ));
            }
            let mut out = Vec::with_capacity(ids.len());
            for (k, s) in ids.iter().enumerate() {
                let id: ShortAddr = s.parse().map_err(|_| {
                    bad(
                        &format!("spare_ids[{k}]"),
                        format!("`{s}` is not a 4-hex-digit short address"),
                    )
                })?;
                if !seen.insert(id) {
                    return Err(bad(
                        &format!("spare_ids[{k}]"),
                        format!("duplicate id {id}"),
                    ));
                }
                out.push(id);
            }
            out
        }
        None => {
            let mut out = Vec::with_capacity(count);
            let mut next = 0xD001u16;
            while out.len() < count {
                let id = ShortAddr(next);
                next += 1;
                if seen.insert(id) {
                    out.push(id);
                }
            }
            out
        }
    })
}

/// The path's waypoints: given, or grown by the seeded RRT.
fn waypoints(path: RawPath, bad: &Bad) -> Result<Vec<Vec2>, ScenarioError> {
    Ok(match (path.waypoints, path.rrt) {
        (Some(_), Some(_)) => {
            return Err(bad(
                "path",
                "give either `waypoints` or `rrt`, not both".into(),
            ));
        }
        (None, None) => return Err(bad("path", "needs `waypoints` or `rrt`".into())),
        (Some(w), None) => {
            if w.is_empty() {
                return Err(bad("path.waypoints", "the path is empty".into()));
            }
            for (k, p) in w.iter().enumerate() {
                if !(p[0].is_finite() && p[1].is_finite()) {
                    return Err(bad(
                        &format!("path.waypoints[{k}]"),
                        format!("[{}, {}] is not finite", p[0], p[1]),
                    ));
                }
            }
            w.iter().map(|p| v2(p[0], p[1])).collect()
        }
        (None, Some(r)) => rrt_path(&r).map_err(|(key, m)| bad(&format!("path.rrt.{key}"), m))?,
    })
}

/// GANP's settings within their ranges, and the margins above PDoP 1.
fn check_ganp(g: &GanpSettings, pdop_max: f64, bad: &Bad) -> Result<(), ScenarioError> {
    let checks: [(&str, bool); 9] = [
        ("ganp.horizon_points", g.horizon_points >= 2),
        ("ganp.sub_areas", (1..=6).contains(&g.sub_areas)),
        ("ganp.width_m", g.width_m.is_finite() && g.width_m > 0.0),
        ("ganp.margin", g.margin > 0.0 && g.margin <= 1.0),
        (
            "ganp.detour_factor",
            g.detour_factor > 0.0 && g.detour_factor <= 1.0,
        ),
        ("ganp.population", g.population >= 4),
        ("ganp.generations", g.generations >= 1),
        ("ganp.stall_generations", g.stall_generations >= 1),
        (
            "ganp.check_spacing_m",
            g.check_spacing_m.is_finite() && g.check_spacing_m > 0.0,
        ),
    ];
    if let Some((key, _)) = checks.iter().find(|(_, ok)| !ok) {
        let hint = match *key {
            "ganp.horizon_points" => "must be >= 2",
            "ganp.sub_areas" => "must be 1..=6",
            "ganp.margin" | "ganp.detour_factor" => "must be in (0, 1]",
            "ganp.population" => "must be >= 4",
            _ => "must be a finite number > 0 (or >= 1 for counts)",
        };
        return Err(bad(key, hint.into()));
    }
    if g.margin * pdop_max <= 1.0 || g.detour_factor * pdop_max <= 1.0 {
        return Err(bad(
            "ganp.margin",
            format!(
                "margin and detour_factor times pdop_max must stay above 1.0 (got {:.3} and {:.3})",
                g.margin * pdop_max,
                g.detour_factor * pdop_max
            ),
        ));
    }
    Ok(())
}

impl Scenario {
    /// The scenario as TOML that [`Scenario::parse`] reads back to an equal scenario (the path
    /// as its vertices, RRT paths included).
    pub fn to_toml(&self) -> String {
        toml::to_string(&ScenarioToml::from(self)).expect("plain data serialises")
    }

    /// As [`Scenario::to_toml`] without `[path]`: what a daemon that downloads its path from
    /// the autopilot reads.
    pub fn to_toml_without_path(&self) -> String {
        let mut t = ScenarioToml::from(self);
        t.path = None;
        toml::to_string(&t).expect("plain data serialises")
    }
}

/// A short address: exactly 4 hex digits; returned upper case.
impl Scenario {
    /// Read and validate a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let (file, text) = read(path)?;
        Self::parse(&file, &text)
    }

    /// Parse and validate scenario TOML; `file` names the source in errors.
    pub fn parse(file: &str, text: &str) -> Result<Self, ScenarioError> {
        Self::parse_with(file, text, true)
    }

    /// Read a scenario whose `[path]` may be missing: the daemon with
    /// `mission.path_source = "autopilot"` downloads the path and sets `waypoints` (empty until
    /// then).
    pub fn load_without_path(path: &Path) -> Result<Self, ScenarioError> {
        let (file, text) = read(path)?;
        Self::parse_with(&file, &text, false)
    }

    fn parse_with(file: &str, text: &str, path_required: bool) -> Result<Self, ScenarioError> {
        let raw: RawScenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            file: file.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        let bad = |key: &str, message: String| ScenarioError::Invalid {
            file: file.to_string(),
            key: key.to_string(),
            message,
        };
        let finite_pos = |key: &str, v: f64| -> Result<f64, ScenarioError> {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(bad(key, format!("must be a finite number > 0, got {v}")))
            }
        };
        if raw.name.trim().is_empty() {
            return Err(bad("name", "must not be empty".into()));
        }
        let pdop_max = raw.pdop_max;
        if !pdop_max.is_finite() || pdop_max <= 1.0 {
            return Err(bad(
                "pdop_max",
                format!(
                    "must be a finite number above 1.0, the PDoP bound 2/sqrt(4) of four anchors; got {pdop_max}"
                ),
            ));
        }
        let range_max_m = finite_pos("range_max_m", raw.range_max_m)?;
        if !raw.altitude_m.is_finite() || raw.altitude_m < 0.0 {
            return Err(bad(
                "altitude_m",
                format!("must be a finite number >= 0, got {}", raw.altitude_m),
            ));
        }
        let path_spacing_m = finite_pos("path_spacing_m", raw.path_spacing_m.unwrap_or(1.0))?;
        let speed_m_s = finite_pos("speed_m_s", raw.speed_m_s.unwrap_or(2.0))?;
        if raw.anchor.len() < 4 {
            return Err(bad(
                "anchor",
                format!(
                    "at least 4 surveyed anchors are needed for a 2-D PDoP, found {}",
                    raw.anchor.len()
                ),
            ));
        }
        let mut seen = HashSet::new();
        let anchors = surveyed_anchors(&raw.anchor, &mut seen, &bad)?;
        let spare_ids_listed = raw.spare_ids.is_some();
        let spare_ids = spare_ids(raw.spare_ids, raw.spare_anchors, &mut seen, &bad)?;
        let waypoints = match raw.path {
            Some(p) => waypoints(p, &bad)?,
            None if !path_required => Vec::new(),
            None => {
                return Err(bad(
                    "path",
                    "missing: give `[path] waypoints` or `rrt`".into(),
                ));
            }
        };
        let g = raw.ganp;
        check_ganp(&g, pdop_max, &bad)?;
        if let Some((key, hint)) = raw.greedy.invalid() {
            return Err(bad(&format!("greedy.{key}"), hint.into()));
        }
        if let Some((key, hint)) = raw.lookahead.invalid() {
            return Err(bad(&format!("lookahead.{key}"), hint.into()));
        }
        let tie_margin_m = raw
            .tie_margin_m
            .unwrap_or(crate::planner::DEFAULT_TIE_MARGIN_M);
        if !(tie_margin_m.is_finite() && (0.0..=2.0).contains(&tie_margin_m)) {
            return Err(bad(
                "tie_margin_m",
                format!("must be a number in [0, 2] metres, got {tie_margin_m}"),
            ));
        }
        let ranging = raw.ranging.unwrap_or(RangeCalibration::PAPER);
        let ranging_ok = ranging.sigma_m.is_finite()
            && ranging.sigma_m > 0.0
            && ranging.bias_m.is_finite()
            && ranging.bias_per_m.is_finite()
            && ranging.bias_per_m > -0.5;
        if !ranging_ok {
            return Err(bad(
                "ranging",
                "sigma_m must be > 0, bias_m finite, bias_per_m > -0.5".into(),
            ));
        }
        let s = Scenario {
            name: raw.name,
            pdop_max,
            range_max_m,
            altitude_m: raw.altitude_m,
            anchors,
            spare_ids,
            spare_ids_listed,
            waypoints,
            path_spacing_m,
            speed_m_s,
            ganp: g,
            greedy: raw.greedy,
            lookahead: raw.lookahead,
            selection: raw.selection,
            tie_margin_m,
            ranging,
        };
        if !s.waypoints.is_empty() {
            s.check_start()
                .map_err(|(key, message)| bad(key, message))?;
        }
        Ok(s)
    }

    /// The path's start must be covered by the surveyed anchors (PDoP within p^m): the key and
    /// the reason when it is not. Checked on load, and on a path downloaded later.
    pub fn check_start(&self) -> Result<(), (&'static str, String)> {
        let Some(&start) = self.waypoints.first() else {
            return Err(("path", "no path".into()));
        };
        let a0 = self.anchor_positions();
        let p0 = selected_pdop(&a0, start, self.range_max_m, self.selection);
        if p0 > self.pdop_max {
            return Err((
                "path.waypoints[0]",
                format!(
                    "the start ({:.2}, {:.2}) is not covered by the surveyed anchors: PDoP {} > pdop_max {}",
                    start.x,
                    start.y,
                    if p0.is_finite() {
                        format!("{p0:.3}")
                    } else {
                        "inf (fewer than 4 in range)".into()
                    },
                    self.pdop_max
                ),
            ));
        }
        Ok(())
    }

    /// Map positions of the surveyed anchors.
    pub fn anchor_positions(&self) -> Vec<Vec2> {
        self.anchors.iter().map(|a| a.position).collect()
    }

    /// The path S_p resampled at `path_spacing_m` with every vertex kept.
    pub fn path_points(&self) -> Polyline {
        Polyline::new(self.waypoints.clone())
            .expect("validated: non-empty and finite")
            .densify(self.path_spacing_m)
    }
}

/// A seeded RRT-like exploration path: grow a tree in `bounds` from `start` by steps of
/// `step_m` towards uniform samples until a branch is `length_m` long, then return that branch.
fn rrt_path(r: &RawRrt) -> Result<Vec<Vec2>, (&'static str, String)> {
    let [x0, y0, x1, y1] = r.bounds;
    if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite() && x1 > x0 && y1 > y0)
    {
        return Err((
            "bounds",
            "must be [xmin, ymin, xmax, ymax] with max > min".into(),
        ));
    }
    if !(r.step_m.is_finite() && r.step_m > 0.0) {
        return Err(("step_m", "must be > 0".into()));
    }
    if !(r.length_m.is_finite() && r.length_m > r.step_m && r.length_m < 1e5) {
        return Err(("length_m", "must be > step_m and < 100 km".into()));
    }
    let start = v2(r.start[0], r.start[1]);
    if !(start.x >= x0 && start.x <= x1 && start.y >= y0 && start.y <= y1) {
        return Err(("start", "must lie inside bounds".into()));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(r.seed);
    let mut nodes: Vec<(Vec2, usize, f64)> = vec![(start, usize::MAX, 0.0)];
    for _ in 0..200_000 {
        let sample = v2(rng.random_range(x0..x1), rng.random_range(y0..y1));
        let (near, _) = nodes
            .iter()
            .enumerate()
            .map(|(k, n)| (k, (n.0 - sample).norm_squared()))
            .fold((0, f64::INFINITY), |b, c| if c.1 < b.1 { c } else { b });
        let d = sample - nodes[near].0;
        if d.norm() < 1e-9 {
            continue;
        }
        let p = nodes[near].0 + d * (r.step_m / d.norm()).min(1.0);
        let len = nodes[near].2 + (p - nodes[near].0).norm();
        nodes.push((p, near, len));
        if len >= r.length_m {
            let mut branch = vec![p];
            let mut k = near;
            while k != usize::MAX {
                branch.push(nodes[k].0);
                k = nodes[k].1;
            }
            branch.reverse();
            return Ok(branch);
        }
    }
    Err((
        "length_m",
        "no branch reached the length inside bounds".into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "t"
pdop_max = 1.5
range_max_m = 60.0
altitude_m = 1.5
spare_anchors = 3
[[anchor]]
id = "1001"
x = 0.0
y = 0.0
[[anchor]]
id = "1002"
x = 5.0
y = 0.0
[[anchor]]
id = "1003"
x = 5.0
y = 5.0
[[anchor]]
id = "1004"
x = 0.0
y = 5.0
[path]
waypoints = [[2.5, 2.5], [62.5, 2.5]]
"#;

    fn err(text: &str) -> String {
        Scenario::parse("s.toml", text).unwrap_err().to_string()
    }

    #[test]
    fn parses_a_good_file() {
        let s = Scenario::parse("s.toml", GOOD).unwrap();
        assert_eq!(s.anchors.len(), 4);
        assert_eq!(
            s.spare_ids
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>(),
            vec!["D001", "D002", "D003"]
        );
        // Not listed: provisional labels, learned in flight; written back unlisted.
        assert!(!s.spare_ids_listed);
        let back = Scenario::parse("back.toml", &s.to_toml()).unwrap();
        assert!(!back.spare_ids_listed);
        let listed = GOOD.replace(
            "spare_anchors = 3",
            "spare_anchors = 3\nspare_ids = [\"5001\", \"5002\", \"5003\"]",
        );
        let l = Scenario::parse("l.toml", &listed).unwrap();
        assert!(l.spare_ids_listed);
        let back = Scenario::parse("back.toml", &l.to_toml()).unwrap();
        assert!(back.spare_ids_listed && back.spare_ids == l.spare_ids);
        assert_eq!(s.path_points().len(), 61);
        assert_eq!(s.ganp, GanpSettings::default());
    }

    #[test]
    fn errors_name_the_key() {
        assert!(err(&GOOD.replace("pdop_max = 1.5", "pdop_max = 1.0")).contains("key `pdop_max`"));
        assert!(err(&GOOD.replace("pdop_max = 1.5", "pdop_max = \"x\"")).contains("pdop_max"));
        assert!(err(&GOOD.replace("pdop_max = 1.5", "")).contains("pdop_max"));
        let three = GOOD.replacen("[[anchor]]\nid = \"1004\"\nx = 0.0\ny = 5.0\n", "", 1);
        assert!(err(&three).contains("at least 4 surveyed anchors"));
        assert!(
            err(&GOOD.replace("\"1004\"", "\"1001\"")).contains("anchor[3].id`: duplicate id 1001")
        );
        assert!(err(&GOOD.replace("\"1004\"", "\"10G4\"")).contains("anchor[3].id"));
        assert!(err(&GOOD.replace("x = 5.0\ny = 5.0", "x = nan\ny = 5.0")).contains("anchor[2].x"));
        assert!(err(&GOOD.replace("[[2.5, 2.5], [62.5, 2.5]]", "[]")).contains("path.waypoints"));
        assert!(
            err(&GOOD.replace("[[2.5, 2.5], [62.5, 2.5]]", "[[200.0, 0.0]]"))
                .contains("not covered")
        );
        assert!(
            err(&GOOD.replace("spare_anchors = 3", "spare_anchors = 3\nbogus = 1"))
                .contains("bogus")
        );
        assert!(err(&format!("{GOOD}\n[ganp]\nsub_areas = 9\n")).contains("ganp.sub_areas"));
        assert!(err(&format!("{GOOD}\n[ganp]\nmargin = 0.5\n")).contains("ganp.margin"));
        assert!(err(&format!("{GOOD}\n[lookahead]\nbeam = 0\n")).contains("lookahead.beam"));
        assert!(err(&format!("{GOOD}\n[greedy]\nreach_m = -1.0\n")).contains("greedy.reach_m"));
        assert!(
            err(&GOOD.replace("spare_anchors = 3", "spare_anchors = 3\ntie_margin_m = 5.0"))
                .contains("key `tie_margin_m`")
        );
        assert!(
            err(&GOOD.replace(
                "spare_anchors = 3",
                "spare_anchors = 3\nselection = \"closest\""
            ))
            .contains("selection")
        );
        let near = Scenario::parse(
            "s.toml",
            &GOOD.replace(
                "spare_anchors = 3",
                "spare_anchors = 3\nselection = \"nearest\"",
            ),
        )
        .unwrap();
        assert_eq!(near.selection, Selection::Nearest);
        // Written back and read again, equal (the new keys included).
        assert_eq!(Scenario::parse("back.toml", &near.to_toml()).unwrap(), near);
        assert!(
            err(&GOOD.replace(
                "spare_anchors = 3",
                "spare_anchors = 2\nspare_ids = [\"1001\", \"AAAA\"]"
            ))
            .contains("spare_ids[0]")
        );
    }

    #[test]
    fn rrt_is_seeded() {
        let text = GOOD.replace(
            "waypoints = [[2.5, 2.5], [62.5, 2.5]]",
            "rrt = { seed = 4, start = [2.5, 2.5], bounds = [-10.0, -10.0, 80.0, 40.0], length_m = 80.0 }",
        );
        let a = Scenario::parse("s.toml", &text).unwrap();
        let b = Scenario::parse("s.toml", &text).unwrap();
        assert_eq!(a.waypoints, b.waypoints);
        let len = Polyline::new(a.waypoints.clone()).unwrap().length();
        assert!((80.0..84.0).contains(&len), "{len}");
    }
}
