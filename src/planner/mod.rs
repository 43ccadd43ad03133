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

pub mod fewest;
pub mod ganp;
pub mod greedy;
pub mod lookahead;
pub mod manoeuvre;
pub mod offline;
pub mod scripted;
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

/// How far from a drop site (metres) the drone may stand before it releases, where
/// [`Limits::blind_relief`] judges a ring at p^m with the anchors before the drop, unless the
/// config says otherwise (`mission.release_hold_m`, [`Limits::release_hold_m`]): the
/// acceptance radius (0.3 m by default), the fix's own error, and the vehicle's overshoot of
/// the site (0.68 m in SITL, 0.91 m while the fixes stopped for 2 s). Without the relief the
/// reserve of p* about the site covered it; with the relief and a 0.5 m ring SITL flew rows
/// above p^m there (README "Planners under the tag's selection").
pub const RELEASE_HOLD_M: f64 = 1.0;

/// Largest hover ring the config accepts, metres.
pub const RELEASE_HOLD_MAX_M: f64 = 5.0;

fn default_release_hold_m() -> f64 {
    RELEASE_HOLD_M
}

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
    /// Under the nearest 4 ([`Limits::blind_relieved`], lookahead's default): detour samples
    /// within the blind radius of the anchor just dropped are held to p^m, not p*. Records
    /// before it existed never relieved.
    #[serde(default)]
    pub blind_relief: bool,
    /// With [`Limits::blind_relief`], the radius of the ring about a drop site the drone may
    /// hover within before the release, metres ([`RELEASE_HOLD_M`] by default, and in records
    /// before it existed): the vehicle's overshoot plus the acceptance radius and the fix's
    /// error.
    #[serde(default = "default_release_hold_m")]
    pub release_hold_m: f64,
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
            blind_relief: false,
            release_hold_m: RELEASE_HOLD_M,
        }
    }

    /// These limits with [`Limits::blind_relief`]: detour samples within the blind radius
    /// ([`crate::math::pdop::BLIND_PER_TIE`] tie margins) of the anchor just dropped held to
    /// p^m rather than p*. There the planning PDoP is that of the other anchors (the fresh
    /// one counts no bearing), which the drop's own error cannot raise, so the reserve p*
    /// keeps for it is not needed; the drone's own offset at the release is judged instead
    /// ([`crate::planner::manoeuvre::Timeline::check`] also judges the approach's last blind
    /// radius with the anchor already released). `None` under the best 4 or without a tie
    /// margin (no blind radius).
    pub fn blind_relieved(&self) -> Option<Limits> {
        (self.selection == crate::math::pdop::Selection::Nearest && self.tie_margin_m > 0.0)
            .then_some(Limits {
                blind_relief: true,
                ..*self
            })
    }

    /// Radius about a fresh drop within which [`Limits::blind_relief`] holds detour samples
    /// to p^m, metres (`None`: no relief).
    pub fn relief_radius_m(&self) -> Option<f64> {
        self.blind_relief
            .then_some(crate::math::pdop::BLIND_PER_TIE * self.tie_margin_m)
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
    /// Drops at precomputed sites, each flown back and forth from its junction: the path
    /// index in `junctions` (`ganpd fewest`'s sequences), else its nearest path point.
    Offline {
        sites: Vec<[f64; 2]>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        junctions: Vec<usize>,
    },
    /// The rehearsal's searched sequence, each site dropped while it verifies, lookahead
    /// elsewhere ([`scripted`]): the anchors after the first `surveyed` are the script's.
    Scripted {
        settings: LookaheadSettings,
        surveyed: usize,
        script: Vec<[f64; 2]>,
    },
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
            PlannerKind::Scripted { .. } => "scripted",
        }
    }

    /// The horizon r a plan is triggered by, in path points (30 for the rules without one).
    pub fn horizon_points(&self) -> usize {
        match self {
            PlannerKind::Ganp(g) => g.horizon_points,
            PlannerKind::Greedy(g) => g.horizon_points,
            PlannerKind::Lookahead(l) | PlannerKind::Scripted { settings: l, .. } => {
                l.greedy.horizon_points
            }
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
    /// No placement from here, but the first point above the limit is still ahead: fly on
    /// and ask again nearer it (GANP, whose sub-areas move with the drone).
    Deferred { reason: String, stats: PlanStats },
}

impl PlanOutcome {
    /// The one-line outcome the flight record keeps (`plan_result.outcome`).
    pub fn label(&self) -> String {
        match self {
            PlanOutcome::NotNeeded => "not_needed".to_string(),
            PlanOutcome::Plan(p) => format!(
                "plan of {} anchors{}",
                p.manoeuvre.anchor_count(),
                if p.stats.detour_relaxed {
                    " (margin and detour limit relaxed to p^m)"
                } else if p.stats.margin_relaxed {
                    " (margin relaxed to p^m)"
                } else {
                    ""
                }
            ),
            PlanOutcome::Infeasible { reason, .. } => format!("infeasible: {reason}"),
            PlanOutcome::Deferred { reason, .. } => format!("deferred: {reason}"),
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
    /// No placement kept its detours within p* either, so the plan holds path and detours to
    /// p^m itself (the last step before infeasible; see [`plan`]).
    pub detour_relaxed: bool,
    /// The plan was judged with [`Limits::blind_relief`].
    pub blind_relief: bool,
}

/// Run the planner the request names.
///
/// The searching planners (GANP, greedy, lookahead) relax the path margin to p^m themselves.
/// When they still find nothing and the detours are held under p* < p^m, the request is
/// asked once more with path and detours both held to p^m: p* is the paper's reserve on the
/// detours, p^m the limit the drone must never cross, and a plan within p^m is better than
/// holding on the no-placement failsafe. That happens when the drone already stands where
/// the map's PDoP is above p* (two modules released at one site take two of the tag's nearest
/// 4 there, say): every detour starts above p*. The plan says so (`detour_relaxed`).
pub fn plan(req: &PlanRequest) -> PlanOutcome {
    let first = plan_as_given(req);
    let searching = matches!(
        req.planner,
        PlannerKind::Ganp(_)
            | PlannerKind::Greedy(_)
            | PlannerKind::Lookahead(_)
            | PlannerKind::Scripted { .. }
    );
    let PlanOutcome::Infeasible { stats, .. } = &first else {
        return first;
    };
    if !searching || req.budget == 0 || req.limits.detour_factor >= 1.0 {
        return first;
    }
    let mut relaxed = req.clone();
    relaxed.limits.margin = 1.0;
    relaxed.limits.detour_factor = 1.0;
    if let PlannerKind::Ganp(g) = &mut relaxed.planner {
        g.margin = 1.0;
        g.detour_factor = 1.0;
    }
    match plan_as_given(&relaxed) {
        PlanOutcome::Plan(mut p) => {
            p.stats.evaluations += stats.evaluations;
            p.stats.ga_runs += stats.ga_runs;
            p.stats.generations += stats.generations;
            p.stats.margin_relaxed = true;
            p.stats.detour_relaxed = true;
            PlanOutcome::Plan(p)
        }
        _ => first,
    }
}

fn plan_as_given(req: &PlanRequest) -> PlanOutcome {
    let (outcome, spacing) = match &req.planner {
        PlannerKind::Ganp(settings) => (ganp::plan(req, settings), settings.check_spacing_m),
        PlannerKind::Greedy(settings) => (greedy::plan(req, settings), settings.check_spacing_m),
        PlannerKind::Lookahead(settings) => (
            lookahead::plan(req, settings),
            settings.greedy.check_spacing_m,
        ),
        PlannerKind::Scripted {
            settings,
            surveyed,
            script,
        } => (
            scripted::plan(req, settings, *surveyed, script),
            settings.greedy.check_spacing_m,
        ),
        PlannerKind::Trivial { pattern } => return trivial::plan(req, pattern),
        PlannerKind::Offline { sites, junctions } => {
            return offline::plan_next(req, sites, junctions);
        }
    };
    match outcome {
        PlanOutcome::Plan(p) => PlanOutcome::Plan(verified_horizon(req, p, spacing)),
        other => other,
    }
}

/// The searching planners rank their candidates on the path points; under the nearest 4 the
/// stretches between them, where the tag's 4 nearest change, are judged by the plan's full
/// timeline check only. Where that check finds the path above its limit before the plan's
/// horizon ends, the horizon ends before it (binary search over the end, the manoeuvre's last
/// junction the earliest): the mission then plans again there rather than fly through it. A
/// plan whose manoeuvre itself is not within the limits is left as it is.
fn verified_horizon(req: &PlanRequest, mut p: Plan, spacing: f64) -> Plan {
    if req.limits.selection != crate::math::pdop::Selection::Nearest
        || req.limits.tie_margin_m <= 0.0
    {
        return p;
    }
    let mut limits = req.limits;
    if p.stats.margin_relaxed {
        limits.margin = 1.0;
    }
    if p.stats.detour_relaxed {
        limits.detour_factor = 1.0;
    }
    limits.blind_relief = p.stats.blind_relief;
    let mut tl = manoeuvre::Timeline::for_limits(&limits);
    let mut check = |end: usize| {
        tl.check(
            &req.anchors,
            &req.path,
            req.index,
            end,
            &p.manoeuvre,
            &limits,
            spacing,
            req.verified_until,
        )
    };
    if check(p.horizon_end).violation == 0.0 {
        return p;
    }
    let junction = p.manoeuvre.legs.iter().map(|l| l.junction).max();
    let mut lo = junction.unwrap_or(req.index).max(req.index);
    let first = check(lo);
    if first.violation > 0.0 {
        return p;
    }
    let mut best = first;
    let mut hi = p.horizon_end;
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        let c = check(mid);
        if c.violation == 0.0 {
            lo = mid;
            best = c;
        } else {
            hi = mid;
        }
    }
    p.horizon_end = lo;
    p.predicted_max_pdop = best.max_pdop;
    p
}

/// The first path point of `index+1 ..= end` above `limit_at` it with `limits`, or whose way
/// from the point before it is (under the nearest 4, where the tag's 4 nearest change on it;
/// the way from where the drone stands is not judged, as in the timeline check).
pub(crate) fn first_above(
    req: &PlanRequest,
    limits: &Limits,
    end: usize,
    limit_at: impl Fn(usize) -> f64,
) -> Option<usize> {
    let mut tl = manoeuvre::Timeline::for_limits(limits);
    tl.load(&req.anchors, &[]);
    (req.index + 1..=end).find(|&k| {
        let limit = limit_at(k);
        limits.pdop(&req.anchors, req.path[k]) > limit
            || (k > req.index + 1
                && tl.stretch_above_loaded(
                    req.path[k - 1],
                    req.path[k],
                    limit,
                    limits.planning_range_m(),
                ))
    })
}

/// Whether the planner must be asked at path point `index` (cheap; the mission calls it at
/// every path point).
pub fn needs_plan(req: &PlanRequest) -> bool {
    match &req.planner {
        PlannerKind::Ganp(settings) => ganp::horizon_violated(req, settings.horizon_points),
        PlannerKind::Greedy(settings) => greedy::needs_plan(req, settings),
        PlannerKind::Lookahead(settings) | PlannerKind::Scripted { settings, .. } => {
            greedy::needs_plan(req, &settings.greedy)
        }
        PlannerKind::Trivial { .. } => trivial::triggered(req),
        PlannerKind::Offline { sites, junctions } => {
            offline::next_site_due(req, sites, junctions).is_some()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;
    use crate::math::pdop::Selection;

    /// The request a SITL flight made after two modules fell at one site (the daemon keeps
    /// both at the drop estimate): under the nearest 4 they take two places at q_7, where the
    /// drone stands at PDoP 1.67 in the map, so every detour starts above p* = 1.425.
    fn pair_at_one_site(planner: PlannerKind) -> PlanRequest {
        let pair = v2(10.267686332215717, 3.0629926455955285);
        let mut limits = Limits::new(1.5, 60.0, &GanpSettings::default());
        limits.selection = Selection::Nearest;
        limits.range_margin_m = 1.0;
        limits.tie_margin_m = 0.3;
        PlanRequest {
            anchors: vec![
                v2(0.0, 0.0),
                v2(5.0, 0.0),
                v2(5.0, 5.0),
                v2(0.0, 5.0),
                v2(4.07002412105535, -3.2426402087264448),
                pair,
                pair,
            ],
            path: (0..61).map(|k| v2(2.5 + k as f64, 2.5)).collect(),
            index: 7,
            budget: 18,
            limits,
            seed: 3,
            planner,
            pattern_start: 0,
            verified_until: None,
        }
    }

    #[test]
    fn a_drone_already_above_p_star_gets_a_plan_within_p_m() {
        let req = pair_at_one_site(PlannerKind::Lookahead(LookaheadSettings::default()));
        assert!(req.limits.pdop(&req.anchors, req.path[7]) > req.limits.detour_limit());
        // As given, nothing fits: every detour starts above p*.
        assert!(matches!(
            plan_as_given(&req),
            PlanOutcome::Infeasible { .. }
        ));
        let PlanOutcome::Plan(p) = plan(&req) else {
            panic!("no plan within p^m")
        };
        assert!(p.stats.detour_relaxed && p.stats.margin_relaxed);
        assert!(
            plan(&req)
                .label()
                .ends_with("(margin and detour limit relaxed to p^m)")
        );
        // The whole flown timeline (detours included; sampled at the planner's 0.5 m, since
        // the drone stands above p^m at q_7 and the first few decimetres of any way out are
        // where it already is) within p^m, and past the blocking point q_8.
        assert!(
            p.predicted_max_pdop <= req.limits.pdop_max,
            "{}",
            p.predicted_max_pdop
        );
        assert!(p.horizon_end > 8, "{}", p.horizon_end);
        let check = manoeuvre::Timeline::for_limits(&req.limits).check(
            &req.anchors,
            &req.path,
            req.index,
            p.horizon_end,
            &p.manoeuvre,
            &req.limits,
            0.5,
            None,
        );
        assert!(
            check.max_pdop <= req.limits.pdop_max + 1e-9,
            "{}",
            check.max_pdop
        );
    }

    #[test]
    fn the_detour_is_relaxed_only_when_nothing_fits_as_given() {
        // An ordinary request is planned as given: no relaxation flagged.
        let req = greedy::corridor_request(
            Selection::Nearest,
            120,
            PlannerKind::Lookahead(LookaheadSettings::default()),
        );
        let PlanOutcome::Plan(p) = plan(&req) else {
            panic!("no plan")
        };
        assert!(!p.stats.detour_relaxed);
        let same = |a: &PlanOutcome, b: &PlanOutcome| {
            a.label() == b.label()
                && match (a, b) {
                    (PlanOutcome::Plan(x), PlanOutcome::Plan(y)) => {
                        x.manoeuvre == y.manoeuvre && x.horizon_end == y.horizon_end
                    }
                    _ => true,
                }
        };
        assert!(same(&plan(&req), &plan_as_given(&req)));
        // A rule-based planner is never relaxed, nor a request with p* = p^m already.
        let mut flat = pair_at_one_site(PlannerKind::Lookahead(LookaheadSettings::default()));
        flat.limits.detour_factor = 1.0;
        assert!(same(&plan(&flat), &plan_as_given(&flat)));
        assert!(matches!(plan(&flat), PlanOutcome::Plan(_)));
        // With no spare, infeasible stays infeasible.
        let mut empty = pair_at_one_site(PlannerKind::Greedy(GreedySettings::default()));
        empty.budget = 0;
        assert!(matches!(plan(&empty), PlanOutcome::Infeasible { .. }));
    }
}
