//! Scripted (`scripted`, chosen only by the rehearsal): the sequence of sites the rehearsal's
//! search found ([`super::fewest`]), each dropped while it still verifies, lookahead
//! everywhere else.
//!
//! The search finds, noise-free and before take-off, a sequence of drops that completes the
//! path with fewer anchors than lookahead or greedy would. In flight the map is the
//! estimates, not the sites, so each plan judges the next scripted site afresh with greedy's
//! own ranking (its extent must pass the blocking point and its detour the timeline, under
//! the limits as given, then relieved, then relaxed, as every search does), together with
//! its lattice neighbours within [`SCRIPT_REPAIR_M`], and the best of them by greedy's order
//! is dropped: the drops before it landed within the acceptance radius of their sites, not
//! on them, so the site itself can fall short where a neighbour still reaches, or a
//! neighbour reach further. The first time none verifies, or the anchors in the map are no longer the script's prefix
//! (a drop that failed, a plan of lookahead's), the mission has left the script and
//! lookahead plans from there on.

use super::greedy::{self, limit_steps_with, plan_of};
use super::lookahead::{self, LookaheadSettings};
use super::{PlanOutcome, PlanRequest, PlanStats};
use crate::math::geometry::Vec2;

/// A dropped anchor matches its scripted site within this distance, metres: a neighbour
/// within [`SCRIPT_REPAIR_M`] may have stood in for it, and the drop lands off its site by
/// the acceptance radius and the fix's error.
pub const SCRIPT_MATCH_M: f64 = SCRIPT_REPAIR_M + 0.75;

/// The next scripted site, if the map's anchors after the first `surveyed` are exactly the
/// script's prefix (each within [`SCRIPT_MATCH_M`] of its site) and the script goes on.
pub fn next_site(req: &PlanRequest, surveyed: usize, script: &[[f64; 2]]) -> Option<Vec2> {
    let dropped = req.anchors.get(surveyed..)?;
    if dropped.len() >= script.len() {
        return None;
    }
    let on_script = dropped
        .iter()
        .zip(script)
        .all(|(a, s)| (a - Vec2::new(s[0], s[1])).norm() <= SCRIPT_MATCH_M);
    on_script.then(|| {
        let s = script[dropped.len()];
        Vec2::new(s[0], s[1])
    })
}

/// Sites ranked for a scripted one: itself and the lattice points within [`SCRIPT_REPAIR_M`]
/// of it, all on an equal footing (greedy's order picks among them).
fn around(site: Vec2, grid: f64) -> Vec<Vec2> {
    let n = (SCRIPT_REPAIR_M / grid).floor() as i64;
    let mut out = vec![site];
    for i in -n..=n {
        for j in -n..=n {
            let p = site + Vec2::new(i as f64 * grid, j as f64 * grid);
            if (i, j) != (0, 0) && (p - site).norm() <= SCRIPT_REPAIR_M + 1e-9 {
                out.push(p);
            }
        }
    }
    out
}

/// How far from a scripted site a neighbour may stand in for it, metres.
pub const SCRIPT_REPAIR_M: f64 = 2.0;

/// Plan at `req.index`; see the module docs.
pub fn plan(
    req: &PlanRequest,
    s: &LookaheadSettings,
    surveyed: usize,
    script: &[[f64; 2]],
) -> PlanOutcome {
    if let Some(early) = greedy::before_search(req, &s.greedy) {
        return early;
    }
    if let Some(site) = next_site(req, surveyed, script) {
        let mut stats = PlanStats::default();
        for (limits, relaxed) in limit_steps_with(req, s.blind_relief) {
            let r = greedy::rank_sites(req, &limits, &s.greedy, &around(site, s.greedy.grid_m));
            stats.evaluations += r.evaluations;
            if let Some(c) = r.ranked.first() {
                stats.horizon_points = c.extent - req.index;
                stats.fitness = c.extent as f64;
                stats.margin_relaxed = relaxed;
                stats.blind_relief = limits.blind_relief;
                return PlanOutcome::Plan(plan_of(
                    req,
                    &limits,
                    c,
                    s.greedy.check_spacing_m,
                    stats,
                ));
            }
        }
    }
    lookahead::plan(req, s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;
    use crate::math::pdop::Selection;
    use crate::planner::PlannerKind;

    #[test]
    fn the_script_is_followed_while_it_verifies_and_left_when_the_map_leaves_it() {
        let s = LookaheadSettings::default();
        let req = greedy::corridor_request(Selection::Best, 60, PlannerKind::Lookahead(s));
        let PlanOutcome::Plan(look) = lookahead::plan(&req, &s) else {
            panic!("lookahead: no plan")
        };
        // A feasible site other than lookahead's: the ranking's second.
        let ranked = greedy::rank(&req, &req.limits, &s.greedy, 3, s.separation_m).ranked;
        let other = ranked
            .iter()
            .map(|r| r.site)
            .find(|p| !look.manoeuvre.sites().any(|q| (q - p).norm() < 1e-9))
            .expect("a second site");
        let script = [[other.x, other.y], [100.0, 100.0]];
        let PlanOutcome::Plan(p) = plan(&req, &s, 4, &script) else {
            panic!("scripted: no plan")
        };
        assert!(p.manoeuvre.sites().any(|q| (q - other).norm() < 1e-9));
        // After it, the script's next site (far off the path) does not verify: lookahead.
        let mut next = req.clone();
        next.anchors.push(other + v2(0.05, -0.03));
        assert_eq!(next_site(&next, 4, &script), Some(v2(100.0, 100.0)));
        let (PlanOutcome::Plan(lk), PlanOutcome::Plan(sc)) =
            (lookahead::plan(&next, &s), plan(&next, &s, 4, &script))
        else {
            panic!("no plan after the first drop")
        };
        // (The evaluation counts of the pruned parallel ranking vary with the threads.)
        assert_eq!(
            (sc.manoeuvre, sc.horizon_end),
            (lk.manoeuvre, lk.horizon_end)
        );
        // An anchor that is not the script's: off the script for good.
        let mut off = req.clone();
        off.anchors.push(other + v2(SCRIPT_MATCH_M + 0.5, 0.0));
        assert_eq!(next_site(&off, 4, &script), None);
        // The script done: none.
        next.anchors.push(v2(100.0, 100.0));
        assert_eq!(next_site(&next, 4, &script), None);
    }
}
