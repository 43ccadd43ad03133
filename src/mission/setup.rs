//! The mission set-up a scenario gives: the planner it names, the mission configuration, the
//! surveyed anchor map. The kinematic simulator uses these as they are; the daemon's config
//! layer adjusts them ([`crate::config::DaemonConfig::mission_config`]).

use crate::math::geometry::Vec2;
use crate::mission::scenario::Scenario;
use crate::mission::{EndAction, MissionConfig};
use crate::nav::anchors::{AnchorMap, OffsetSettings};
use crate::nav::fusion::FusionSettings;
use crate::planner::{Limits, PlannerKind, offline};
use serde::Serialize;

/// Which planner to fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PlannerChoice {
    /// The paper's GANP.
    Ganp,
    /// One anchor at a time, the site that extends the verified path the furthest.
    Greedy,
    /// Greedy's best sites, each followed by the drops after it (the daemon's default).
    Lookahead,
    /// The paper's trivial baseline.
    Trivial,
    /// The offline yardstick (path known before take-off).
    Offline,
}

impl PlannerChoice {
    /// Lower-case name.
    pub fn name(&self) -> &'static str {
        match self {
            PlannerChoice::Ganp => "ganp",
            PlannerChoice::Greedy => "greedy",
            PlannerChoice::Lookahead => "lookahead",
            PlannerChoice::Trivial => "trivial",
            PlannerChoice::Offline => "offline",
        }
    }
}

/// The planner configuration for a scenario (solving the offline placement if asked).
pub fn planner_for(s: &Scenario, choice: PlannerChoice) -> PlannerKind {
    match choice {
        PlannerChoice::Ganp => PlannerKind::Ganp(s.ganp),
        PlannerChoice::Greedy => PlannerKind::Greedy(s.greedy),
        PlannerChoice::Lookahead => PlannerKind::Lookahead(s.lookahead),
        PlannerChoice::Trivial => {
            let start = s.waypoints[0];
            PlannerKind::Trivial {
                pattern: s
                    .anchors
                    .iter()
                    .map(|a| [a.position.x - start.x, a.position.y - start.y])
                    .collect(),
            }
        }
        PlannerChoice::Offline => {
            let limits = limits(s);
            let path: Vec<Vec2> = s.path_points().points().to_vec();
            let sol = offline::solve(&s.anchor_positions(), &path, &limits, s.ganp.width_m, 2.0);
            PlannerKind::Offline {
                sites: sol.sites.iter().map(|p| [p.x, p.y]).collect(),
                junctions: Vec::new(),
            }
        }
    }
}

/// The limits a scenario sets: p^m, rho^m, GANP's margins and the tag's selection.
pub fn limits(s: &Scenario) -> Limits {
    let mut l = Limits::new(s.pdop_max, s.range_max_m, &s.ganp);
    l.selection = s.selection;
    l.tie_margin_m = s.tie_margin_m;
    l
}

/// The mission configuration for a scenario.
pub fn mission_config(
    s: &Scenario,
    planner: PlannerKind,
    seed: u64,
    end_action: EndAction,
) -> MissionConfig {
    MissionConfig {
        waypoints: s.waypoints.clone(),
        path_spacing_m: s.path_spacing_m,
        limits: limits(s),
        planner,
        spare_ids: s.spare_ids.iter().map(|i| i.0).collect(),
        learn_ids: !s.spare_ids_listed,
        binding: None,
        acceptance_radius_m: 0.3,
        offset: OffsetSettings::default(),
        joint: None,
        fusion: FusionSettings {
            calibration: s.ranging,
            range_max_m: s.range_max_m,
            ..FusionSettings::default()
        },
        end_action,
        seed,
        drop_retries: 1,
        drop_settle_fixes: 1,
    }
}

/// The surveyed anchor map of a scenario.
pub fn anchor_map(s: &Scenario) -> AnchorMap {
    AnchorMap::surveyed(s.anchors.iter().map(|a| (a.id.0, a.position, a.z)))
}
