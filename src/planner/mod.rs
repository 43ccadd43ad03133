//! Anchor placement planners: pure functions from a request (anchor map, path, position on it,
//! limits, budget, seed) to a plan (where to drop which anchor and how to fly there). No I/O,
//! no clock: the caller measures planning time.
//!
//! - [`ganp`]: the paper's Genetic Anchor Node Placement (section III).
//! - [`trivial`]: the paper's baseline: drop a new set of 4 in the initial pattern.
//! - [`greedy`]: the yardstick under either selection: one anchor at a time, at the site that
//!   extends the verified path the furthest.
//! - [`lookahead`]: greedy's best sites each followed by the drops after it; the daemon's
//!   default.
//! - [`offline`]: the whole path known before take-off; fewest anchors by greedy cover.
//! - [`manoeuvre`]: back-and-forth or sequential deployment tours (section III-A) and the flown
//!   timeline they imply, on which OEPP feasibility is judged.

pub mod ganp;
pub mod greedy;
pub mod lookahead;
pub mod manoeuvre;
pub mod offline;
pub mod trivial;

use crate::math::geometry::Vec2;
pub use ganp::GanpSettings;
pub use greedy::GreedySettings;
pub use lookahead::LookaheadSettings;
use serde::Serialize;
use std::sync::Arc;

pub use manoeuvre::{Leg, Manoeuvre, ManoeuvreKind};

/// The tie margin [`Limits::new`] sets, metres: a few drop errors (SITL's are 0.05-0.1 m).
pub const DEFAULT_TIE_MARGIN_M: f64 = 0.3;

/// Largest planner range margin the config and `ganpd replan --range-margin` accept, metres.
pub const RANGE_MARGIN_MAX_M: f64 = 10.0;

/// The PDoP limits a plan must respect.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct Limits {
    /// p^m.
    pub pdop_max: f64,
    /// rho^m, metres: the tag's ranging limit, which the fusion and the PDoP failsafe use.
    pub range_max_m: f64,
    /// How far inside rho^m the planner counts an anchor as in range (metres; 0 in the paper).
    /// A drop site or path point whose 4th anchor sits at rho^m - 2 cm in the map is lost
    /// by a hover 0.3 m off the site, or by the map's own distortion: the daemon plans with
    /// a margin (`mission.range_margin_m`). Records before it existed planned with none.
    #[serde(default)]
    pub range_margin_m: f64,
    /// How far apart (metres) two anchors' distances must be before the planner trusts the
    /// nearest-4 selection to tell them apart: within it, every choice the tag could make is
    /// judged and the worst counts (see [`crate::math::pdop::planning_pdop`]). A drop lands
    /// off its planned site and the map is off the truth, so a plan that relies on one anchor
    /// being 4 cm nearer than another fails in flight. Records before it existed planned
    /// with none; it does not change plans under the best-4 selection.
    #[serde(default)]
    pub tie_margin_m: f64,
    /// Fraction of p^m the path points must stay under (offset margin, 0.95 in the paper).
    pub margin: f64,
    /// p* / p^m on the deployment detours.
    pub detour_factor: f64,
    /// Which 4 anchors the tag uses (the paper: the best 4; a DWM1001: the nearest 4).
    pub selection: crate::math::pdop::Selection,
}

impl Limits {
    /// Build from p^m, rho^m and the GANP settings.
    pub fn new(pdop_max: f64, range_max_m: f64, g: &GanpSettings) -> Self {
        Self {
            pdop_max,
            range_max_m,
            range_margin_m: 0.0,
            tie_margin_m: DEFAULT_TIE_MARGIN_M,
            margin: g.margin,
            detour_factor: g.detour_factor,
            selection: crate::math::pdop::Selection::Best,
        }
    }

    /// The range within which the planner counts an anchor: rho^m - range_margin_m.
    pub fn planning_range_m(&self) -> f64 {
        self.range_max_m - self.range_margin_m
    }

    /// The PDoP the planner judges at `q` with `anchors`: the tag's selection of those within
    /// the planning range.
    pub fn pdop(&self, anchors: &[Vec2], q: Vec2) -> f64 {
        if self.selection == crate::math::pdop::Selection::Best || self.tie_margin_m <= 0.0 {
            // The same value, with the thread's reusable scratch.
            return crate::math::pdop::selected_pdop(
                anchors,
                q,
                self.planning_range_m(),
                self.selection,
            );
        }
        crate::math::pdop::planning_pdop(
            &mut crate::math::pdop::PdopScratch::default(),
            anchors,
            q,
            self.planning_range_m(),
            self.selection,
            self.tie_margin_m,
        )
    }

    /// The limit on path points: margin * p^m.
    pub fn path_limit(&self) -> f64 {
        self.margin * self.pdop_max
    }

    /// The limit on detour samples: p* = detour_factor * p^m.
    pub fn detour_limit(&self) -> f64 {
        self.detour_factor * self.pdop_max
    }
}

/// Which planner, with its settings.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PlannerKind {
    /// GANP with its settings.
    Ganp(GanpSettings),
    /// Greedy, one anchor at a time.
    Greedy(GreedySettings),
    /// Greedy with a lookahead over its best sites.
    Lookahead(LookaheadSettings),
    /// The trivial rule with the pattern of A0 as offsets from the start point.
    Trivial { pattern: Vec<[f64; 2]> },
    /// Drops at precomputed sites, each flown back and forth from its junction.
    Offline { sites: Vec<[f64; 2]> },
}

impl PlannerKind {
    /// The planner's name, as `--planner` and the flight record spell it.
    pub fn name(&self) -> &'static str {
        match self {
            PlannerKind::Ganp(_) => "ganp",
            PlannerKind::Greedy(_) => "greedy",
            PlannerKind::Lookahead(_) => "lookahead",
            PlannerKind::Trivial { .. } => "trivial",
            PlannerKind::Offline { .. } => "offline",
        }
    }

    /// The horizon r a plan is triggered by, in path points (30 for the rules without one).
    pub fn horizon_points(&self) -> usize {
        match self {
            PlannerKind::Ganp(g) => g.horizon_points,
            PlannerKind::Greedy(g) => g.horizon_points,
            PlannerKind::Lookahead(l) => l.greedy.horizon_points,
            PlannerKind::Trivial { .. } | PlannerKind::Offline { .. } => 30,
        }
    }
}

/// One planning problem, owned so it can cross to a worker thread.
///
/// Serialised (in the flight record's `plan_request`) without its path, which the record's
/// `start` holds once: a deserialised request has an empty path until the reader sets it.
/// The limits are flattened and the planner is `settings`, as records have always had them.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct PlanRequest {
    /// Believed positions of every anchor in the map (surveyed and dropped).
    pub anchors: Vec<Vec2>,
    /// The path points q_1..q_h, map frame.
    #[serde(skip)]
    pub path: Arc<[Vec2]>,
    /// Index i of the path point the drone is at.
    pub index: usize,
    /// Anchors still carried.
    pub budget: usize,
    /// Limits.
    #[serde(flatten)]
    pub limits: Limits,
    /// Seed of the planner's random source for this call.
    pub seed: u64,
    /// Which planner and how.
    #[serde(rename = "settings")]
    pub planner: PlannerKind,
    /// Index of the first anchor of the latest trivial pattern set (trivial rule only).
    #[serde(default)]
    pub pattern_start: usize,
    /// Last path index an earlier plan verified, if any: points up to it are held to p^m
    /// rather than the margin.
    #[serde(default)]
    pub verified_until: Option<usize>,
}

/// What planning produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum PlanOutcome {
    /// The horizon is within the limit: fly on.
    NotNeeded,
    /// Drop these anchors with this manoeuvre.
    Plan(Plan),
    /// No placement within the limits and the budget.
    Infeasible { reason: String, stats: PlanStats },
}

impl PlanOutcome {
    /// The one-line outcome the flight record keeps (`plan_result.outcome`).
    pub fn label(&self) -> String {
        match self {
            PlanOutcome::NotNeeded => "not_needed".to_string(),
            PlanOutcome::Plan(p) => format!(
                "plan of {} anchors{}",
                p.manoeuvre.anchor_count(),
                if p.stats.margin_relaxed {
                    " (margin relaxed to p^m)"
                } else {
                    ""
                }
            ),
            PlanOutcome::Infeasible { reason, .. } => format!("infeasible: {reason}"),
        }
    }
}

/// A placement and how to fly it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    /// The manoeuvre; its sites are the new anchors in drop order.
    pub manoeuvre: Manoeuvre,
    /// Last path index the plan verified (i + horizon actually used).
    pub horizon_end: usize,
    /// Largest PDoP predicted along the flown timeline (path and detours).
    pub predicted_max_pdop: f64,
    /// Search statistics.
    pub stats: PlanStats,
}

impl Plan {
    /// A plan made by a rule rather than a search: its timeline PDoP up to `horizon_end` is
    /// measured and reported, not enforced.
    pub fn by_rule(req: &PlanRequest, manoeuvre: Manoeuvre, horizon_end: usize) -> Plan {
        let check = manoeuvre::Timeline::for_limits(&req.limits).check(
            &req.anchors,
            &req.path,
            req.index,
            horizon_end,
            &manoeuvre,
            &req.limits,
            0.5,
            None,
        );
        Plan {
            manoeuvre,
            horizon_end,
            predicted_max_pdop: check.max_pdop,
            stats: PlanStats::default(),
        }
    }
}

/// Search statistics of one planning call.
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PlanStats {
    /// Fitness and constraint evaluations.
    pub evaluations: u64,
    /// GA runs (one per sub-area subset tried).
    pub ga_runs: u32,
    /// Horizon (points) of the successful or last attempt.
    pub horizon_points: usize,
    /// Fitness Y of the chosen placement.
    pub fitness: f64,
    /// Generations run over all GA runs.
    pub generations: u32,
    /// No placement met margin * p^m, so the plan holds the horizon to p^m itself.
    pub margin_relaxed: bool,
}

/// Run the planner the request names.
pub fn plan(req: &PlanRequest) -> PlanOutcome {
    match &req.planner {
        PlannerKind::Ganp(settings) => ganp::plan(req, settings),
        PlannerKind::Greedy(settings) => greedy::plan(req, settings),
        PlannerKind::Lookahead(settings) => lookahead::plan(req, settings),
        PlannerKind::Trivial { pattern } => trivial::plan(req, pattern),
        PlannerKind::Offline { sites } => offline::plan_next(req, sites),
    }
}

/// Whether the planner must be asked at path point `index` (cheap; the mission calls it at
/// every path point).
pub fn needs_plan(req: &PlanRequest) -> bool {
    match &req.planner {
        PlannerKind::Ganp(settings) => ganp::horizon_violated(req, settings.horizon_points),
        PlannerKind::Greedy(settings) => greedy::needs_plan(req, settings),
        PlannerKind::Lookahead(settings) => greedy::needs_plan(req, &settings.greedy),
        PlannerKind::Trivial { .. } => trivial::triggered(req),
        PlannerKind::Offline { sites } => offline::next_site_due(req, sites).is_some(),
    }
}
