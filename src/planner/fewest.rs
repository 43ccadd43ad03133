//! How few drops can a mission need? A bounded exhaustive search, the yardstick for the
//! on-line planners (`ganpd fewest`).
//!
//! Lookahead and greedy both choose one drop at a time. Whether a cleverer planner could
//! spend fewer anchors on a mission is a question about every sequence of drops, not about
//! the next one. This module answers it within the model lookahead's beam uses (each drop
//! placed where the mission would place it, with the site in the map exactly and the path to
//! its extent verified, [`super::lookahead`]'s `after`): a depth-first branch and bound over
//! the `branch` best sites [`greedy::rank`] gives at each drop (as given and, with the blind
//! relief, relieved; at least `separation_m` apart), pruned only by the best complete
//! sequence found so far. Within that model and branching, a search that runs out its
//! nodes without beating an incumbent shows that no sequence of fewer drops completes the
//! path, which a planner that only looks further cannot change.
//!
//! Deterministic: no random draw; children are tried in rank order, and the root's branches
//! are searched in parallel but each on its own, so neither the count nor the sequence
//! depends on the threads.

use super::PlanRequest;
use super::greedy::{self, Ranked, limit_steps_with};
use super::lookahead::{LookaheadSettings, after};
use crate::math::geometry::Vec2;
use rayon::prelude::*;

/// What the search found.
#[derive(Debug, Clone, PartialEq)]
pub struct Fewest {
    /// The fewest drops of a sequence found that completes the path (`None`: none within
    /// `max_drops`).
    pub drops: Option<usize>,
    /// That sequence's sites, in drop order, each with the path index it is dropped from.
    pub sites: Vec<(Vec2, usize)>,
    /// Nodes (rankings) the search made.
    pub nodes: u64,
    /// Whether every node within the bound was searched (false: the node cap stopped it, and
    /// `drops` is only the best found).
    pub exhaustive: bool,
}

/// Whether no point from `req.index` to the path's end, nor the way between two of them, is
/// above its limit: greedy's blocking point with the whole rest of the path as its horizon.
fn complete(req: &PlanRequest) -> bool {
    greedy::blocking_point(req, &req.limits, req.path.len()).is_none()
}

/// The children of `req`: the `branch` best sites at the first limit step (the margin, then
/// p^m) that has any, as given and relieved, in rank order, duplicates dropped.
fn children(req: &PlanRequest, s: &LookaheadSettings, branch: usize) -> Vec<Ranked> {
    let mut out: Vec<Ranked> = Vec::new();
    let steps = limit_steps_with(req, s.blind_relief);
    for pair in steps.chunk_by(|a, b| a.1 == b.1) {
        for (limits, _) in pair {
            let r = greedy::rank(req, limits, &s.greedy, branch, s.separation_m);
            for c in r.ranked {
                if !out.iter().any(|o| (o.site - c.site).norm() < 1e-9) {
                    out.push(c);
                }
            }
        }
        if !out.is_empty() {
            break;
        }
    }
    out.sort_by_key(|c| std::cmp::Reverse(c.extent));
    out
}

struct Search<'a> {
    s: &'a LookaheadSettings,
    branch: usize,
    max_nodes: u64,
    nodes: u64,
    /// Drops of the best complete sequence so far (`max_drops + 1` while none).
    best: usize,
    best_sites: Vec<(Vec2, usize)>,
}

impl Search<'_> {
    fn visit(&mut self, req: &PlanRequest, sites: &mut Vec<(Vec2, usize)>) {
        if complete(req) {
            if sites.len() < self.best {
                self.best = sites.len();
                self.best_sites = sites.clone();
            }
            return;
        }
        // Not complete: at least one drop more. Prune unless that can beat the best.
        if sites.len() + 1 >= self.best || req.budget == 0 {
            return;
        }
        self.nodes += 1;
        if self.nodes > self.max_nodes {
            return;
        }
        for c in children(req, self.s, self.branch) {
            if sites.len() + 1 >= self.best {
                return;
            }
            sites.push((c.site, c.junction));
            self.visit(&after(req, &c, &self.s.greedy), sites);
            sites.pop();
        }
    }
}

/// The fewest drops that complete `req.path` from `req`, each among the `branch` best sites
/// of its ranking, at most `max_drops` (the search's first bound: pass the count to beat)
/// and about `max_nodes` rankings. See the module docs.
///
/// The root's branches are searched in parallel, each on its own (its own bound and its
/// share of the nodes), so the result does not depend on the threads' timing.
pub fn fewest(
    req: &PlanRequest,
    s: &LookaheadSettings,
    branch: usize,
    max_drops: usize,
    max_nodes: u64,
) -> Fewest {
    if complete(req) {
        return Fewest {
            drops: Some(0),
            sites: Vec::new(),
            nodes: 0,
            exhaustive: true,
        };
    }
    let branch = branch.max(1);
    let roots = children(req, s, branch);
    let share = max_nodes.saturating_sub(1) / roots.len().max(1) as u64;
    let searched: Vec<Search> = roots
        .par_iter()
        .map(|c| {
            let mut search = Search {
                s,
                branch,
                max_nodes: share,
                nodes: 0,
                best: max_drops.saturating_add(1),
                best_sites: Vec::new(),
            };
            let mut sites = vec![(c.site, c.junction)];
            search.visit(&after(req, c, &s.greedy), &mut sites);
            search
        })
        .collect();
    let nodes = 1 + searched.iter().map(|r| r.nodes).sum::<u64>();
    let exhaustive = searched.iter().all(|r| r.nodes <= r.max_nodes);
    // The fewest, the first root (in rank order) on a tie.
    let best = searched
        .into_iter()
        .filter(|r| r.best <= max_drops)
        .min_by_key(|r| r.best);
    Fewest {
        drops: best.as_ref().map(|r| r.best),
        sites: best.map(|r| r.best_sites).unwrap_or_default(),
        nodes,
        exhaustive,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::pdop::Selection;
    use crate::planner::PlannerKind;

    /// The greedy chain in the search's own model: each request planned by greedy and
    /// followed with `after`, to the path's end.
    fn greedy_chain(req: &PlanRequest, s: &LookaheadSettings) -> usize {
        let mut r = req.clone();
        let mut drops = 0;
        while !complete(&r) {
            let c = children(&r, s, 1);
            assert!(!c.is_empty(), "greedy finds a site");
            r = after(&r, &c[0], &s.greedy);
            drops += 1;
            assert!(drops < 50);
        }
        drops
    }

    #[test]
    fn the_search_finds_greedys_count_or_fewer_and_none_below_its_proof() {
        for sel in [Selection::Best, Selection::Nearest] {
            let s = LookaheadSettings::default();
            let mut req = greedy::corridor_request(sel, 45, PlannerKind::Lookahead(s));
            req.budget = 50;
            let g = greedy_chain(&req, &s);
            assert!(g >= 2, "{sel:?}: {g}");
            // Bounded by greedy's count, with one branch: greedy's own chain.
            let one = fewest(&req, &s, 1, g, 10_000);
            assert_eq!(one.drops, Some(g), "{sel:?}");
            assert!(one.exhaustive);
            // Wider: never more than greedy; the sequence it returns completes the path.
            let wide = fewest(&req, &s, 2, g, 100_000);
            let d = wide.drops.expect("greedy's chain is within the bound");
            assert!(d <= g, "{sel:?}: {d} > {g}");
            assert_eq!(wide.sites.len(), d);
            // Bounded below what it found: exhaustive and nothing found.
            if wide.exhaustive && d > 0 {
                let below = fewest(&req, &s, 2, d - 1, 100_000);
                assert_eq!(below.drops, None, "{sel:?}");
            }
            // A node cap of 1 stops it and says so.
            assert!(!fewest(&req, &s, 2, g, 1).exhaustive);
        }
    }
}
