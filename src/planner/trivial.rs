//! The paper's trivial rule (start of section III), its baseline: when PDoP at the next path
//! point reaches p^m, or a range to the latest set of anchors reaches rho^m, drop a new set of
//! anchors in the initial pattern (A0's shape, as offsets from the path start) around the
//! current point, then start over. The tour over the new set is not PDoP-checked: that is the
//! weakness the paper points out, and the simulator counts its violations.

use super::manoeuvre::{Leg, Manoeuvre, ManoeuvreKind};
use super::{Plan, PlanOutcome, PlanRequest, PlanStats};
use crate::math::geometry::{Vec2, v2};

/// True when the rule fires at `req.index`: judged at the next path point.
pub fn triggered(req: &PlanRequest) -> bool {
    let next = (req.index + 1).min(req.path.len() - 1);
    let q = req.path[next];
    let latest = &req.anchors[req.pattern_start.min(req.anchors.len())..];
    req.limits.pdop(&req.anchors, q) >= req.limits.pdop_max
        || latest
            .iter()
            .any(|a| (a - q).norm() >= req.limits.planning_range_m())
}

/// The new set around the current point, toured in nearest-neighbour order.
pub fn plan(req: &PlanRequest, pattern: &[[f64; 2]]) -> PlanOutcome {
    if !triggered(req) {
        return PlanOutcome::NotNeeded;
    }
    let count = pattern.len().min(req.budget);
    if count == 0 {
        return PlanOutcome::Infeasible {
            reason: "no anchors left for a new pattern set".into(),
            stats: PlanStats::default(),
        };
    }
    let q = req.path[req.index];
    let mut left: Vec<Vec2> = pattern
        .iter()
        .take(count)
        .map(|p| q + v2(p[0], p[1]))
        .collect();
    let mut sites = Vec::with_capacity(count);
    let mut at = q;
    while !left.is_empty() {
        let k = (0..left.len())
            .min_by(|&a, &b| (left[a] - at).norm().total_cmp(&(left[b] - at).norm()))
            .expect("non-empty");
        at = left.swap_remove(k);
        sites.push(at);
    }
    let manoeuvre = Manoeuvre {
        kind: ManoeuvreKind::Sequential,
        legs: vec![Leg {
            junction: req.index,
            sites,
        }],
    };
    // Reported, not enforced: what the rule's tour will see.
    let end = (req.index + 1).min(req.path.len() - 1);
    PlanOutcome::Plan(Plan::by_rule(req, manoeuvre, end))
}
