//! Greedy with lookahead (`--planner lookahead`, the daemon's default): the greedy planner's
//! candidates, each judged by where the drops after it can take the drone.
//!
//! Greedy keeps the site that extends the verified path the furthest. Under nearest-4 ranging
//! that is short-sighted: the last drops dominate the selection, so a site that reaches far
//! but sits where the next anchor cannot complement it (same side, same bearing) costs an
//! extra anchor later. Here the `beam` best feasible sites of [`greedy::rank`] (at least
//! `separation_m` apart) start a beam search `depth` drops deep: each level expands every
//! node with its `beam` best next sites (its single best at the last level), placed as the
//! mission would place them (the next request is at the point where the horizon would next be
//! violated, never before the junction, with the site in the map and the path to its extent
//! verified), and keeps the `beam` best nodes by extent, then by the PDoP that stops them.
//! The first drop of the best final node is planned (receding horizon), so every later
//! choice is made again with the anchor's real, estimated position.
//!
//! Greedy's choice is the first of the beam, and a chain that finds nothing still scores its
//! last drop's extent; ties keep the first site's rank order. The margin is relaxed to p^m as
//! in greedy before the request is infeasible.

use super::greedy::{self, GreedySettings, Ranked, limit_steps, plan_of};
use super::{Limits, PlanOutcome, PlanRequest, PlanStats};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Lookahead tuning; every field has a default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LookaheadSettings {
    /// The greedy search each step makes.
    #[serde(flatten)]
    pub greedy: GreedySettings,
    /// First sites followed.
    pub beam: usize,
    /// Drops in a chain, the first included (1 is greedy).
    pub depth: usize,
    /// Sites of the beam at least this far apart, metres.
    pub separation_m: f64,
    /// Under the nearest 4, each search made twice, as given and with the detours judged with
    /// [`crate::planner::Limits::blind_relief`], the further-reaching chain flown. On by
    /// default (with `beam = 6`, which keeps the doubled search within the planning-time
    /// target): it flies the tight tunnel and spends the fewest anchors; the hover ring about
    /// each relieved site ([`crate::planner::RELEASE_HOLD_M`]) keeps the reserve the
    /// vehicle's own excursions there need (README "Planners under the tag's selection").
    pub blind_relief: bool,
    /// Before take-off, the mission flown noise-free with this planner and with greedy
    /// ([`crate::sim::rehearsal`]); the one that spends fewer anchors flies (greedy on a tie).
    pub rehearse: bool,
    /// With `rehearse`, the rehearsal also searches this many rankings for a sequence of
    /// fewer drops than both ([`crate::planner::fewest`], `beam` sites per drop) and, if that
    /// sequence flies noise-free with fewer anchors and no truth row above p^m, the mission
    /// flies it ([`crate::planner::scripted`]). 0: no search.
    pub search_nodes: u64,
}

impl Default for LookaheadSettings {
    fn default() -> Self {
        Self {
            greedy: GreedySettings::default(),
            beam: 6,
            depth: 2,
            separation_m: 2.0,
            blind_relief: true,
            rehearse: true,
            search_nodes: 0,
        }
    }
}

impl LookaheadSettings {
    /// The first setting out of its range, as (key, what it must be).
    pub fn invalid(&self) -> Option<(&'static str, &'static str)> {
        if let Some(bad) = self.greedy.invalid() {
            return Some(bad);
        }
        if !(1..=32).contains(&self.beam) {
            return Some(("beam", "must be 1..=32"));
        }
        if !(1..=4).contains(&self.depth) {
            return Some(("depth", "must be 1..=4"));
        }
        if !(self.separation_m.is_finite() && self.separation_m >= 0.0) {
            return Some(("separation_m", "must be a finite number >= 0"));
        }
        if self.search_nodes > 1_000_000 {
            return Some(("search_nodes", "must be 0..=1000000"));
        }
        None
    }
}

/// The request the mission would make after dropping `r`: at the first point from which the
/// horizon reaches past its extent (not before the junction), with it in the map.
pub(super) fn after(req: &PlanRequest, r: &Ranked, s: &GreedySettings) -> PlanRequest {
    let mut next = req.clone();
    next.anchors.push(r.site);
    next.budget -= 1;
    next.verified_until = Some(r.extent.max(req.verified_until.unwrap_or(0)));
    next.index = (r.extent + 1)
        .saturating_sub(s.horizon_points)
        .max(r.junction);
    next
}

/// One partial plan of the beam: the drops so far (as the request after them), the last
/// extent reached, the PDoP that stops it, and which first site it started from.
#[derive(Clone)]
struct Node {
    req: PlanRequest,
    last: Ranked,
    root: usize,
    done: bool,
}

fn better(a: &Node, b: &Node) -> std::cmp::Ordering {
    b.last
        .extent
        .cmp(&a.last.extent)
        .then(a.last.blocking_pdop.total_cmp(&b.last.blocking_pdop))
        .then(a.root.cmp(&b.root))
}

/// Beam search from the first sites `firsts`: `depth - 1` more levels, each node expanded
/// with its `beam` best next sites (its single best at the last level), the `beam` best
/// nodes kept. Returns the index in `firsts` of the best final node's first site, its final
/// extent, and the evaluations spent.
fn search(
    req: &PlanRequest,
    limits: &Limits,
    firsts: &[Ranked],
    s: &LookaheadSettings,
) -> (usize, usize, u64) {
    let mut nodes: Vec<Node> = firsts
        .iter()
        .enumerate()
        .map(|(k, r)| Node {
            req: after(req, r, &s.greedy),
            last: *r,
            root: k,
            done: false,
        })
        .collect();
    let mut evals = 0;
    for level in 1..s.depth {
        let keep = if level + 1 == s.depth { 1 } else { s.beam };
        let grown: Vec<(Vec<Node>, u64)> = nodes
            .par_iter()
            .map(|n| {
                let end = n.done || n.req.budget == 0 || n.last.extent + 1 >= req.path.len();
                let r = if end {
                    greedy::Ranking::default()
                } else {
                    greedy::rank(&n.req, limits, &s.greedy, keep, s.separation_m)
                };
                if r.ranked.is_empty() {
                    // A chain that can go no further keeps its extent.
                    let done = Node {
                        done: true,
                        ..n.clone()
                    };
                    return (vec![done], r.evaluations);
                }
                let children = r
                    .ranked
                    .iter()
                    .map(|c| Node {
                        req: after(&n.req, c, &s.greedy),
                        last: *c,
                        root: n.root,
                        done: false,
                    })
                    .collect();
                (children, r.evaluations)
            })
            .collect();
        evals += grown.iter().map(|g| g.1).sum::<u64>();
        nodes = grown.into_iter().flat_map(|g| g.0).collect();
        nodes.sort_by(better);
        nodes.truncate(s.beam);
    }
    let best = nodes
        .iter()
        .min_by(|a, b| better(a, b))
        .expect("at least one first site");
    (best.root, best.last.extent, evals)
}

/// Plan at `req.index`; see the module docs.
pub fn plan(req: &PlanRequest, s: &LookaheadSettings) -> PlanOutcome {
    if let Some(early) = greedy::before_search(req, &s.greedy) {
        return early;
    }
    let mut stats = PlanStats::default();
    let mut blocking = None;
    for (limits, relaxed) in limit_steps(req) {
        // Each step judged as given and, with the relief, relieved: the chain that reaches
        // further is flown (the one as given on a tie).
        let mut best: Option<(Limits, Ranked, usize)> = None;
        let relief = limits.blind_relieved().filter(|_| s.blind_relief);
        for l in std::iter::once(&limits).chain(relief.as_ref()) {
            let ranking = greedy::rank(req, l, &s.greedy, s.beam.max(1), s.separation_m);
            stats.evaluations += ranking.evaluations;
            blocking = blocking.or(ranking.blocking);
            if ranking.ranked.is_empty() {
                continue;
            }
            let (k, reached, evals) = search(req, l, &ranking.ranked, s);
            stats.evaluations += evals;
            if best.as_ref().is_none_or(|b| reached > b.2) {
                best = Some((*l, ranking.ranked[k], reached));
            }
        }
        let Some((l, r, reached)) = best else {
            continue;
        };
        stats.horizon_points = r.extent - req.index;
        stats.fitness = reached as f64;
        stats.margin_relaxed = relaxed;
        stats.blind_relief = l.blind_relief;
        return PlanOutcome::Plan(plan_of(req, &l, &r, s.greedy.check_spacing_m, stats));
    }
    greedy::fallback(req, &s.greedy, blocking, stats, s.blind_relief)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::pdop::Selection;
    use crate::planner::PlannerKind;

    #[test]
    fn depth_one_is_greedy_and_the_search_reaches_at_least_as_far() {
        let req = greedy::corridor_request(
            Selection::Nearest,
            120,
            PlannerKind::Lookahead(LookaheadSettings::default()),
        );
        let limits = req.limits;
        let PlanOutcome::Plan(g) = greedy::plan(&req, &GreedySettings::default()) else {
            panic!("greedy: no plan")
        };
        // Depth 1 (without the blind relief, greedy's rule) is greedy.
        let one = LookaheadSettings {
            depth: 1,
            blind_relief: false,
            ..LookaheadSettings::default()
        };
        let PlanOutcome::Plan(p1) = plan(&req, &one) else {
            panic!("depth 1: no plan")
        };
        assert_eq!(p1.manoeuvre, g.manoeuvre);
        assert_eq!(p1.horizon_end, g.horizon_end);
        // Two drops deep: the chain from the chosen site reaches at least as far as the chain
        // greedy's site starts, and the first drop still clears the blocking point.
        let s = LookaheadSettings::default();
        let ranking = greedy::rank(&req, &limits, &s.greedy, s.beam, s.separation_m);
        let from_greedy = search(&req, &limits, &ranking.ranked[..1], &s).1;
        let PlanOutcome::Plan(p) = plan(&req, &s) else {
            panic!("no plan")
        };
        assert!(p.stats.fitness as usize >= from_greedy);
        assert!(p.horizon_end >= ranking.blocking.unwrap());
        assert!(
            p.stats.fitness as usize > p.horizon_end,
            "the second drop reaches further"
        );
    }

    #[test]
    fn settings_out_of_range_are_named() {
        let mut s = LookaheadSettings::default();
        assert_eq!(s.invalid(), None);
        s.beam = 0;
        assert_eq!(s.invalid().map(|b| b.0), Some("beam"));
        s.beam = 4;
        s.greedy.grid_m = 0.0;
        assert_eq!(s.invalid().map(|b| b.0), Some("grid_m"));
    }
}
