//! The offline yardstick: with the whole path known before take-off, few anchors that keep
//! every path point within the path limit, each reachable when the drone passes it.
//!
//! Greedy cover over a candidate grid (every `grid_m` metres along the path and across a band
//! of width w), in flight order: a path point q_j counts as covered by the anchors whose
//! junction (nearest path point) is at or before j, since an anchor dropped from q_k exists
//! only after k. A candidate is admissible only if its back-and-forth detour stays within p*
//! with the anchors dropped before it (OEPP). Each step adds the admissible candidate that
//! covers the most uncovered points (ties: the deepest); then a pruning pass drops every anchor
//! whose removal keeps the cover and the detours feasible. Best-subset PDoP never rises when an
//! anchor is added, so the greedy never loses feasibility it had.
//!
//! It is a yardstick, not an optimum: greedy cover is within a log factor of the fewest
//! anchors for the candidate grid, and the grid itself limits where anchors can go.

use super::manoeuvre::{Leg, Manoeuvre, ManoeuvreKind, Timeline, junction_for};
use super::{Limits, Plan, PlanOutcome, PlanRequest, PlanStats};
use crate::math::geometry::{Vec2, left_normal};

/// How the offline search ran.
#[derive(Debug, Clone, PartialEq)]
pub struct OfflineSolution {
    /// Drop sites in flight order.
    pub sites: Vec<Vec2>,
    /// Path points still above the limit (empty when the cover is complete).
    pub uncovered: Vec<usize>,
    /// Candidates considered.
    pub candidates: usize,
}

/// Candidate sites: every `grid_m` along the path, across a band of `width_m`.
fn candidates(path: &[Vec2], width_m: f64, grid_m: f64) -> Vec<Vec2> {
    let mut out = Vec::new();
    let mut since = f64::INFINITY;
    let lateral_steps = ((width_m / 2.0) / grid_m).floor() as i64;
    for k in 0..path.len() {
        if k > 0 {
            since += (path[k] - path[k - 1]).norm();
        }
        if since < grid_m {
            continue;
        }
        since = 0.0;
        let dir = if k + 1 < path.len() {
            path[k + 1] - path[k]
        } else if k > 0 {
            path[k] - path[k - 1]
        } else {
            Vec2::new(1.0, 0.0)
        };
        let n = left_normal(dir).unwrap_or(Vec2::new(0.0, 1.0));
        for l in -lateral_steps..=lateral_steps {
            let c = path[k] + n * (l as f64 * grid_m);
            if out.iter().all(|o: &Vec2| (o - c).norm() > 0.5 * grid_m) {
                out.push(c);
            }
        }
    }
    out
}

/// Anchors present when the drone is at path point `j`: the base plus chosen sites whose
/// junction is at or before `j` (`chosen` is sorted by junction).
fn present(base: &[Vec2], chosen: &[(usize, Vec2)], j: usize, out: &mut Vec<Vec2>) {
    out.clear();
    out.extend_from_slice(base);
    out.extend(chosen.iter().take_while(|(k, _)| *k <= j).map(|(_, s)| *s));
}

fn detour_ok(
    base: &[Vec2],
    chosen: &[(usize, Vec2)],
    path: &[Vec2],
    site: Vec2,
    junction: usize,
    limits: &Limits,
    tl: &mut Timeline,
) -> bool {
    let mut before = base.to_vec();
    before.extend(
        chosen
            .iter()
            .filter(|(k, _)| *k < junction)
            .map(|(_, s)| *s),
    );
    tl.detour_ok(&before, path, site, junction, limits, 0.5)
}

fn uncovered(
    base: &[Vec2],
    chosen: &[(usize, Vec2)],
    path: &[Vec2],
    limits: &Limits,
) -> Vec<usize> {
    let mut buf = Vec::new();
    (0..path.len())
        .filter(|&j| {
            present(base, chosen, j, &mut buf);
            limits.pdop(&buf, path[j]) > limits.path_limit()
        })
        .collect()
}

/// Solve the offline placement for `path` (path points) from the surveyed anchors `base`.
pub fn solve(
    base: &[Vec2],
    path: &[Vec2],
    limits: &Limits,
    width_m: f64,
    grid_m: f64,
) -> OfflineSolution {
    let cands = candidates(path, width_m, grid_m);
    let junctions: Vec<usize> = cands
        .iter()
        .map(|c| junction_for(path, 0, path.len() - 1, *c))
        .collect();
    let mut chosen: Vec<(usize, Vec2)> = Vec::new();
    let mut tl = Timeline::for_limits(limits);
    let mut buf = Vec::new();
    let mut open = uncovered(base, &chosen, path, limits);
    while !open.is_empty() {
        let mut best: Option<(usize, usize)> = None; // (gain, candidate)
        for (ci, c) in cands.iter().enumerate() {
            let jc = junctions[ci];
            // Only points at or after the junction, within range, can gain.
            let mut trial = chosen.clone();
            let pos = trial.partition_point(|(k, _)| *k <= jc);
            trial.insert(pos, (jc, *c));
            let gain = open
                .iter()
                .filter(|&&j| j >= jc && (path[j] - c).norm() <= limits.planning_range_m())
                .filter(|&&j| {
                    present(base, &trial, j, &mut buf);
                    limits.pdop(&buf, path[j]) <= limits.path_limit()
                })
                .count();
            if gain == 0 || best.is_some_and(|(g, b)| gain < g || (gain == g && jc <= junctions[b]))
            {
                continue;
            }
            if detour_ok(base, &chosen, path, *c, jc, limits, &mut tl) {
                best = Some((gain, ci));
            }
        }
        let Some((_, ci)) = best else { break };
        let pos = chosen.partition_point(|(k, _)| *k <= junctions[ci]);
        chosen.insert(pos, (junctions[ci], cands[ci]));
        open = uncovered(base, &chosen, path, limits);
    }
    // Pruning: drop anchors the cover and every later detour can do without.
    let mut k = chosen.len();
    while k > 0 {
        k -= 1;
        let mut without = chosen.clone();
        without.remove(k);
        let still = uncovered(base, &without, path, limits).len() <= open.len()
            && without
                .iter()
                .all(|(j, s)| detour_ok(base, &without, path, *s, *j, limits, &mut tl));
        if still {
            chosen = without;
        }
    }
    OfflineSolution {
        sites: chosen.iter().map(|(_, s)| *s).collect(),
        uncovered: uncovered(base, &chosen, path, limits),
        candidates: cands.len(),
    }
}

/// Sites not yet dropped whose junction (`junctions[k]`, else the site's nearest path point)
/// is at or before `req.index`.
pub fn next_site_due(
    req: &PlanRequest,
    sites: &[[f64; 2]],
    junctions: &[usize],
) -> Option<Vec<Vec2>> {
    let last = req.path.len() - 1;
    let due: Vec<Vec2> = sites
        .iter()
        .enumerate()
        .map(|(k, s)| (k, Vec2::new(s[0], s[1])))
        .filter(|(k, s)| {
            let j = junctions
                .get(*k)
                .copied()
                .unwrap_or_else(|| junction_for(&req.path, 0, last, *s));
            j <= req.index
        })
        .map(|(_, s)| s)
        .filter(|s| req.anchors.iter().all(|a| (a - s).norm() > 0.5))
        .collect();
    (!due.is_empty()).then_some(due)
}

/// The detours for the sites due at `req.index`.
pub fn plan_next(req: &PlanRequest, sites: &[[f64; 2]], junctions: &[usize]) -> PlanOutcome {
    let Some(due) = next_site_due(req, sites, junctions) else {
        return PlanOutcome::NotNeeded;
    };
    if req.budget < due.len() {
        return PlanOutcome::Infeasible {
            reason: format!("{} anchors due, {} left", due.len(), req.budget),
            stats: PlanStats::default(),
        };
    }
    let legs = due
        .iter()
        .map(|s| Leg {
            junction: req.index,
            sites: vec![*s],
        })
        .collect();
    let manoeuvre = Manoeuvre {
        kind: ManoeuvreKind::BackAndForth,
        legs,
    };
    PlanOutcome::Plan(Plan::by_rule(req, manoeuvre, req.index))
}
