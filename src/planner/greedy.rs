//! The greedy yardstick: one anchor at a time, at the site that extends the verified path the
//! furthest (`--planner greedy`).
//!
//! At path point q_i, when some point of the next r is above its limit, let q_b be the first
//! such point (the *blocking* point). Every site of a 1 m lattice (global, so the same sites
//! whatever q_i is) within `reach_m` of the path q_i..q_{b-1} is a candidate; its junction is
//! the nearest path point in i..=b-1, since the drop must happen before the drone reaches q_b.
//! A candidate's *extent* is the last path index up to which every point after its junction is
//! within its limit once it is dropped (judged with the tag's selection, so a drop that steals
//! a better anchor's place in the nearest 4 is seen). Candidates are ranked by extent, then by
//! the PDoP at the point that stops them (lower is closer to going further), then by the
//! detour's length; the first of that order whose back-and-forth detour stays within p* (the
//! shared [`Timeline`], OEPP) is the plan. When no single site passes q_b, the site that
//! lowers PDoP at q_b the most is a step towards it (nearest-4 coverage is not submodular:
//! two drops can clear what one cannot); when none helps, the margin is relaxed to p^m once
//! (as GANP does), then two sites at once are tried ([`pair_plan`]), then the request is
//! infeasible.
//!
//! PDoP is judged by [`crate::math::pdop::planning_pdop`] under the request's tie margin:
//! a plan must not rest on one anchor being a few centimetres nearer than another, nor on
//! the bearing of an anchor a metre away, since drops land off their sites.
//!
//! [`rank`] exposes the ranked feasible candidates, which [`super::lookahead`] searches over.
//! Deterministic: no random draw; the candidate order is fixed by the lattice.

use super::manoeuvre::{Manoeuvre, Timeline, choose, junction_for, sample_points};
use super::{Limits, Plan, PlanOutcome, PlanRequest, PlanStats};
use crate::math::geometry::{Vec2, distance_to_segment, v2};
use crate::math::pdop::{
    BestBase, NearestKeyBase, PdopScratch, PlanningBase, Selection, planning_pdop,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::OnceLock;

/// Greedy tuning; every field has a default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GreedySettings {
    /// Horizon r, in path points: a plan is made when a point this close ahead is above its
    /// limit.
    pub horizon_points: usize,
    /// Lattice spacing of the candidate sites, metres.
    pub grid_m: f64,
    /// Candidates lie within this distance of the path ahead, metres (the detour's reach).
    pub reach_m: f64,
    /// An extent is followed at most this many path points past the junction.
    pub max_extent_points: usize,
    /// Spacing of the samples the detour check takes, metres.
    pub check_spacing_m: f64,
}

impl Default for GreedySettings {
    fn default() -> Self {
        Self {
            horizon_points: 30,
            grid_m: 1.0,
            reach_m: 15.0,
            max_extent_points: 300,
            check_spacing_m: 0.5,
        }
    }
}

impl GreedySettings {
    /// The first setting out of its range, as (key, what it must be).
    pub fn invalid(&self) -> Option<(&'static str, &'static str)> {
        let checks = [
            ("horizon_points", self.horizon_points >= 2, "must be >= 2"),
            (
                "grid_m",
                self.grid_m.is_finite() && self.grid_m >= 0.1,
                "must be a finite number >= 0.1",
            ),
            (
                "reach_m",
                self.reach_m.is_finite() && self.reach_m > 0.0 && self.reach_m <= 100.0,
                "must be in (0, 100]",
            ),
            (
                "max_extent_points",
                self.max_extent_points >= 2,
                "must be >= 2",
            ),
            (
                "check_spacing_m",
                self.check_spacing_m.is_finite() && self.check_spacing_m > 0.0,
                "must be a finite number > 0",
            ),
        ];
        checks
            .iter()
            .find(|c| !c.1)
            .map(|&(key, _, hint)| (key, hint))
    }
}

/// One candidate that passed every check, with what it achieves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ranked {
    /// The drop site.
    pub site: Vec2,
    /// Its junction (path index the detour leaves from).
    pub junction: usize,
    /// Last path index verified with it dropped.
    pub extent: usize,
    /// PDoP at `extent + 1` with it dropped (+inf past the path's end or out of range).
    pub blocking_pdop: f64,
    /// Length of the back-and-forth detour, metres.
    pub detour_m: f64,
}

/// The ranked feasible candidates of one request.
#[derive(Debug, Clone, Default)]
pub struct Ranking {
    /// Feasible candidates, best first, at most the number asked for.
    pub ranked: Vec<Ranked>,
    /// The blocking point q_b (first point above its limit), if any.
    pub blocking: Option<usize>,
    /// Candidates generated.
    pub candidates: usize,
    /// PDoP evaluations made.
    pub evaluations: u64,
}

/// The limit on path point `k`: margin * p^m, or half-way from it to p^m if an earlier plan
/// verified the point. (GANP holds verified points to p^m itself; but they were verified
/// with planned sites, and the drops landed off them, so a point verified at 1.497 flies at
/// 1.501: half the margin stays in reserve.)
fn path_limit(req: &PlanRequest, limits: &Limits, k: usize) -> f64 {
    if req.verified_until.is_some_and(|v| k <= v) {
        0.5 * (limits.pdop_max + limits.path_limit())
    } else {
        limits.path_limit()
    }
}

/// The first point of `i+1 ..= i+r` above its limit, if any, or whose way from the point
/// before it is (under the nearest 4, where the tag's 4 nearest change on it).
pub fn blocking_point(req: &PlanRequest, limits: &Limits, r: usize) -> Option<usize> {
    let end = (req.index + r).min(req.path.len() - 1);
    super::first_above(req, limits, end, |k| path_limit(req, limits, k))
}

/// The corners (lowest x and y, highest x and y) of the box around `pts` (not empty).
fn bounds(pts: &[Vec2]) -> (Vec2, Vec2) {
    pts.iter()
        .fold((pts[0], pts[0]), |(lo, hi), p| (lo.inf(p), hi.sup(p)))
}

/// Lattice points within `reach` of the polyline `pts`.
/// With [`Limits::blind_relief`], drop the sites within half a tie margin of the blind radius
/// about any of `pts`: a drop lands a few centimetres off its site, and on the other side of
/// that radius the point's planning PDoP is another (its bearing counted or not). Without the
/// relief the detour's reserve covers it.
fn off_blind_edges(cands: &mut Vec<Vec2>, pts: &[Vec2], limits: &Limits) {
    let Some(blind) = limits.relief_radius_m() else {
        return;
    };
    let half = 0.5 * limits.tie_margin_m;
    cands.retain(|c| pts.iter().all(|q| ((c - q).norm() - blind).abs() >= half));
}

fn lattice_near(pts: &[Vec2], reach: f64, grid: f64) -> Vec<Vec2> {
    let (lo, hi) = bounds(pts);
    let (x0, x1) = (
        ((lo.x - reach) / grid).floor() as i64,
        ((hi.x + reach) / grid).ceil() as i64,
    );
    let (y0, y1) = (
        ((lo.y - reach) / grid).floor() as i64,
        ((hi.y + reach) / grid).ceil() as i64,
    );
    let mut out = Vec::new();
    for gy in y0..=y1 {
        for gx in x0..=x1 {
            let c = v2(gx as f64 * grid, gy as f64 * grid);
            let near = if pts.len() == 1 {
                (c - pts[0]).norm() <= reach
            } else {
                pts.windows(2)
                    .any(|w| distance_to_segment(c, w[0], w[1]) <= reach)
            };
            if near {
                out.push(c);
            }
        }
    }
    out
}

/// The anchors that can be within the planning range of a point within `reach` of
/// `path[from..=to]`, in their original order (so nearest-4 ties break the same way).
fn anchors_near(
    anchors: &[Vec2],
    path: &[Vec2],
    from: usize,
    to: usize,
    reach: f64,
    range: f64,
) -> Vec<Vec2> {
    let (lo, hi) = bounds(&path[from..=to]);
    let pad = reach + range + 1.0;
    anchors
        .iter()
        .copied()
        .filter(|a| {
            a.x >= lo.x - pad && a.x <= hi.x + pad && a.y >= lo.y - pad && a.y <= hi.y + pad
        })
        .collect()
}

/// The base anchors that can matter at each path point `from..=to` once one more anchor is
/// added: under the nearest 4, those within the 4th nearest's distance plus the tie margin
/// (a new anchor only moves the 4th nearer), in their original order so that ties break as
/// in a full evaluation; under the best 4, every one in range, held as their bearings with
/// the map's own best subset found once ([`BestBase`]: a site then costs only the subsets
/// that contain it).
struct NearLists {
    from: usize,
    lists: Vec<Vec<Vec2>>,
    best: Vec<BestBase>,
    /// Under the nearest 4 with a tie margin, each point's list ready for one more anchor.
    planning: Vec<PlanningBase>,
    /// The same, from point `k - 1` to `k` (index `k - from - 1`): both points' anchors, and
    /// the tag's 4 nearest of them at either end.
    stretches: Vec<Stretch>,
}

/// The way from one path point to the next, as [`NearLists::stretch_above`] judges it.
struct Stretch {
    anchors: Vec<Vec2>,
    at_start: NearestKeyBase,
    at_end: NearestKeyBase,
    /// Its samples ([`sample_points`]) ready for one more anchor, made when first needed.
    samples: OnceLock<Vec<PlanningBase>>,
}

impl NearLists {
    fn new(req: &PlanRequest, anchors: &[Vec2], from: usize, to: usize, limits: &Limits) -> Self {
        let path = &req.path;
        let range = limits.planning_range_m();
        if limits.selection == Selection::Best {
            let best = (from..=to)
                .map(|k| BestBase::new(anchors, path[k], range, path_limit(req, limits, k)))
                .collect();
            return Self {
                from,
                lists: Vec::new(),
                best,
                planning: Vec::new(),
                stretches: Vec::new(),
            };
        }
        let lists: Vec<Vec<Vec2>> = (from..=to)
            .map(|k| {
                let q = path[k];
                let in_range = anchors.iter().copied().filter(|a| (q - a).norm() <= range);
                let mut d: Vec<f64> = in_range.clone().map(|a| (q - a).norm()).collect();
                if d.len() <= 4 {
                    return in_range.collect();
                }
                d.select_nth_unstable_by(3, f64::total_cmp);
                let keep = d[3] + limits.tie_margin_m;
                in_range.filter(|a| (q - a).norm() <= keep).collect()
            })
            .collect();
        let tie = limits.tie_margin_m;
        let (planning, stretches) = if tie > 0.0 {
            let planning = lists
                .iter()
                .zip(from..=to)
                .map(|(l, k)| PlanningBase::new(l, path[k], range, tie))
                .collect();
            let stretches = lists
                .windows(2)
                .zip(from + 1..=to)
                .map(|(w, k)| {
                    let mut both = w[0].clone();
                    for a in &w[1] {
                        if !both.contains(a) {
                            both.push(*a);
                        }
                    }
                    Stretch {
                        at_start: NearestKeyBase::new(&both, path[k - 1], range),
                        at_end: NearestKeyBase::new(&both, path[k], range),
                        anchors: both,
                        samples: OnceLock::new(),
                    }
                })
                .collect();
            (planning, stretches)
        } else {
            (Vec::new(), Vec::new())
        };
        Self {
            from,
            lists,
            best: Vec::new(),
            planning,
            stretches,
        }
    }

    /// Whether, with `site` added, the way from path point `k - 1` to `k` is above `limit`
    /// where the tag's 4 nearest change on it ([`super::manoeuvre::switch_samples`]; the
    /// anchors that matter at either end). False under the best 4, without a tie margin, and
    /// for `k - 1` before the lists.
    fn stretch_above(
        &self,
        path: &[Vec2],
        k: usize,
        site: Vec2,
        limit: f64,
        limits: &Limits,
    ) -> bool {
        if limits.selection != Selection::Nearest || k <= self.from {
            return false;
        }
        let Some(st) = self.stretches.get(k - 1 - self.from) else {
            return false;
        };
        // [`switch_samples`]'s test, with the lists' part found once.
        if st.at_start.key_with(site) == st.at_end.key_with(site) {
            return false;
        }
        let (range, tie) = (limits.planning_range_m(), limits.tie_margin_m);
        st.samples
            .get_or_init(|| {
                sample_points(path[k - 1], path[k], tie)
                    .map(|s| PlanningBase::new(&st.anchors, s, range, tie))
                    .collect()
            })
            .iter()
            .any(|b| b.pdop_with(site) > limit)
    }

    /// PDoP at path point `k` with `site` added, as the planner judges it. Under the best 4,
    /// unless `exact`, any value within the point's limit stands for every such value.
    fn pdop_with(
        &self,
        scratch: &mut Scratch,
        path: &[Vec2],
        k: usize,
        site: Vec2,
        limits: &Limits,
        exact: bool,
    ) -> f64 {
        if let Some(b) = self.best.get(k - self.from) {
            return b.pdop_with(site, exact);
        }
        if let Some(p) = self.planning.get(k - self.from) {
            return p.pdop_with(site);
        }
        scratch.pts.clear();
        scratch.pts.extend_from_slice(&self.lists[k - self.from]);
        scratch.pts.push(site);
        planning_pdop(
            &mut scratch.pdop,
            &scratch.pts,
            path[k],
            limits.planning_range_m(),
            limits.selection,
            limits.tie_margin_m,
        )
    }
}

#[derive(Default)]
struct Scratch {
    pts: Vec<Vec2>,
    pdop: PdopScratch,
}

/// Extent of `site` dropped from `junction`: the last index after the junction up to which
/// every point is within its limit, and the PDoP at the point that stops it.
#[allow(clippy::too_many_arguments)]
fn extent_of(
    near: &NearLists,
    scratch: &mut Scratch,
    req: &PlanRequest,
    limits: &Limits,
    site: Vec2,
    junction: usize,
    cap: usize,
    evals: &mut u64,
) -> (usize, f64) {
    extent_from(
        req,
        limits,
        junction + 1,
        cap,
        |k, scratch: &mut Scratch| {
            *evals += 1;
            near.pdop_with(scratch, &req.path, k, site, limits, false)
        },
        |k, limit, _: &mut Scratch| near.stretch_above(&req.path, k, site, limit, limits),
        scratch,
    )
}

/// Walk path points `from..=cap` while `pdop_at` keeps each within its limit, and
/// `stretch_above` the way to it (from the point before): the last index within (`from - 1`
/// when the first is not) and the PDoP at the point that stops the walk (+inf when it reaches
/// `cap`; the limit when the way to it stops it).
fn extent_from<C>(
    req: &PlanRequest,
    limits: &Limits,
    from: usize,
    cap: usize,
    mut pdop_at: impl FnMut(usize, &mut C) -> f64,
    mut stretch_above: impl FnMut(usize, f64, &mut C) -> bool,
    ctx: &mut C,
) -> (usize, f64) {
    for k in from..=cap {
        let limit = path_limit(req, limits, k);
        let p = pdop_at(k, ctx);
        if p > limit {
            return (k - 1, p);
        }
        if stretch_above(k, limit, ctx) {
            return (k - 1, limit);
        }
    }
    (cap, f64::INFINITY)
}

fn order(a: &Ranked, b: &Ranked) -> std::cmp::Ordering {
    b.extent
        .cmp(&a.extent)
        .then(a.blocking_pdop.total_cmp(&b.blocking_pdop))
        .then(a.detour_m.total_cmp(&b.detour_m))
        .then(a.site.x.total_cmp(&b.site.x))
        .then(a.site.y.total_cmp(&b.site.y))
}

/// The blocking point q_b, the last index an extent is followed to, and the anchors that can
/// matter there; `None` when nothing in the horizon is above its limit.
fn window(
    req: &PlanRequest,
    limits: &Limits,
    s: &GreedySettings,
) -> Option<(usize, usize, Vec<Vec2>)> {
    let b = blocking_point(req, limits, s.horizon_points)?;
    let cap = (b + s.max_extent_points).min(req.path.len() - 1);
    let anchors = anchors_near(
        &req.anchors,
        &req.path,
        req.index,
        cap,
        s.reach_m,
        limits.planning_range_m(),
    );
    Some((b, cap, anchors))
}

/// The feasible candidates at `req` under `limits`, best first: at most `keep` of them, and
/// only those that pass the blocking point. Sites within `min_separation_m` of a better kept
/// one are skipped (so a beam holds different choices, not one site's neighbours).
pub fn rank(
    req: &PlanRequest,
    limits: &Limits,
    s: &GreedySettings,
    keep: usize,
    min_separation_m: f64,
) -> Ranking {
    rank_among(req, limits, s, keep, min_separation_m, None)
}

/// [`rank`] over the given sites instead of the lattice (the scripted planner's site and its
/// neighbours), with no partial step: the feasible ones that pass the blocking point, best
/// first.
pub fn rank_sites(
    req: &PlanRequest,
    limits: &Limits,
    s: &GreedySettings,
    sites: &[Vec2],
) -> Ranking {
    rank_among(req, limits, s, sites.len().max(1), 0.0, Some(sites))
}

fn rank_among(
    req: &PlanRequest,
    limits: &Limits,
    s: &GreedySettings,
    keep: usize,
    min_separation_m: f64,
    given: Option<&[Vec2]>,
) -> Ranking {
    let Some((b, cap, anchors)) = window(req, limits, s) else {
        return Ranking::default();
    };
    let i = req.index;
    let cands = match given {
        Some(sites) => sites.to_vec(),
        None => {
            let mut c = lattice_near(&req.path[i..b], s.reach_m, s.grid_m);
            off_blind_edges(&mut c, &req.path[i + 1..=b], limits);
            c
        }
    };
    let near = NearLists::new(req, &anchors, i, cap, limits);
    let scene = Scene {
        req,
        limits,
        s,
        anchors: &anchors,
        near: &near,
        b,
        cap,
    };
    let res = if keep == 1 {
        scene.best_one(&cands)
    } else {
        scene.best_many(&cands, keep, min_separation_m)
    };
    let (mut ranked, mut evaluations) = res;
    if ranked.is_empty() && given.is_none() {
        let (partial, more) = scene.best_partial(&cands);
        ranked.extend(partial);
        evaluations += more;
    }
    Ranking {
        ranked,
        blocking: Some(b),
        candidates: cands.len(),
        evaluations,
    }
}

/// How far (path points) below the best extent a site may reach and still be in a beam.
pub const BEAM_SLACK_POINTS: usize = 12;

/// One ranking's fixed parts.
struct Scene<'a> {
    req: &'a PlanRequest,
    limits: &'a Limits,
    s: &'a GreedySettings,
    anchors: &'a [Vec2],
    near: &'a NearLists,
    b: usize,
    cap: usize,
}

impl Scene<'_> {
    /// `site` with its junction and extent; `None` when it cannot reach `at_least` (checked
    /// first at that point, the likeliest to fail).
    fn score(
        &self,
        scratch: &mut Scratch,
        site: Vec2,
        at_least: usize,
        evals: &mut u64,
    ) -> Option<Ranked> {
        let (req, limits) = (self.req, self.limits);
        let junction = junction_for(&req.path, req.index, self.b - 1, site);
        for probe in [self.b, at_least] {
            if probe > junction && probe <= self.cap {
                *evals += 1;
                let limit = path_limit(req, limits, probe);
                if self
                    .near
                    .pdop_with(scratch, &req.path, probe, site, limits, false)
                    > limit
                {
                    return None;
                }
            }
        }
        let (extent, blocking_pdop) = extent_of(
            self.near, scratch, req, limits, site, junction, self.cap, evals,
        );
        (extent >= at_least.max(self.b)).then(|| self.ranked(site, junction, extent, blocking_pdop))
    }

    fn detour_ok(&self, tl: &mut Timeline, r: &Ranked, spacing: f64) -> bool {
        tl.detour_ok(
            self.anchors,
            &self.req.path,
            r.site,
            r.junction,
            self.limits,
            spacing,
        )
    }

    /// `site` dropped from `junction`, reaching `extent`, stopped by `blocking_pdop`.
    fn ranked(&self, site: Vec2, junction: usize, extent: usize, blocking_pdop: f64) -> Ranked {
        Ranked {
            site,
            junction,
            extent,
            blocking_pdop,
            detour_m: 2.0 * (site - self.req.path[junction]).norm(),
        }
    }

    /// The best feasible candidate. Candidates are scored in parallel against the best extent
    /// found so far whose detour passes a coarse check (4x the spacing): one that cannot reach
    /// it is dropped after one probe. Every candidate of the final best extent is still scored
    /// in full (the threshold never exceeds it), so the answer does not depend on the threads'
    /// timing; the fine detour check then goes down them in order. When none of them passes
    /// it, the ranking is made again without the threshold.
    fn best_one(&self, cands: &[Vec2]) -> (Vec<Ranked>, u64) {
        use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering::Relaxed};
        let fine = self.s.check_spacing_m;
        let coarse = 4.0 * fine;
        let best = AtomicUsize::new(self.b);
        let evals = AtomicU64::new(0);
        let found: Vec<Ranked> = cands
            .par_iter()
            .map_init(
                || (Scratch::default(), Timeline::for_limits(self.limits)),
                |(scratch, tl), &site| {
                    let mut n = 0;
                    let r = self.score(scratch, site, best.load(Relaxed), &mut n);
                    let r = r.filter(|r| {
                        n += 1;
                        r.extent >= best.load(Relaxed) && self.detour_ok(tl, r, coarse)
                    });
                    if let Some(r) = &r {
                        best.fetch_max(r.extent, Relaxed);
                    }
                    evals.fetch_add(n, Relaxed);
                    r
                },
            )
            .flatten()
            .collect();
        let mut evaluations = evals.into_inner();
        let top = found.iter().map(|r| r.extent).max();
        let mut top: Vec<Ranked> = found
            .into_iter()
            .filter(|r| Some(r.extent) == top)
            .collect();
        top.sort_by(order);
        let mut tl = Timeline::for_limits(self.limits);
        for r in top {
            evaluations += 1;
            if self.detour_ok(&mut tl, &r, fine) {
                return (vec![r], evaluations);
            }
        }
        let (all, more) = self.best_many_unpruned(cands, 1, 0.0, self.b);
        (all, evaluations + more)
    }

    /// When no site passes q_b: the site that lowers PDoP at q_b the most (by at least 1 %),
    /// every point before it still within its limit and its detour within p*. Nearest-4
    /// coverage is not submodular: two drops can clear a point that no single drop can, so
    /// a step towards it is a plan (its extent is q_{b-1}; the next plan starts from the
    /// junction with it in the map). `None` when no site helps.
    fn best_partial(&self, cands: &[Vec2]) -> (Option<Ranked>, u64) {
        let (req, limits) = (self.req, self.limits);
        let b = self.b;
        let base_b = limits.pdop(self.anchors, req.path[b]);
        let scored: Vec<(Option<Ranked>, u64)> = cands
            .par_iter()
            .map_init(Scratch::default, |scratch, &site| {
                let junction = junction_for(&req.path, req.index, b - 1, site);
                let mut n = 1;
                let at_b = self
                    .near
                    .pdop_with(scratch, &req.path, b, site, limits, true);
                // (NaN or no gain: no help.)
                if at_b.is_nan() || at_b >= 0.99 * base_b {
                    return (None, n);
                }
                let (extent, _) = extent_of(
                    self.near,
                    scratch,
                    req,
                    limits,
                    site,
                    junction,
                    b - 1,
                    &mut n,
                );
                let r = (extent + 1 >= b).then(|| self.ranked(site, junction, b - 1, at_b));
                (r, n)
            })
            .collect();
        let mut evaluations = scored.iter().map(|f| f.1).sum();
        let mut found: Vec<Ranked> = scored.into_iter().filter_map(|f| f.0).collect();
        found.sort_by(order);
        let mut tl = Timeline::for_limits(limits);
        for r in found {
            evaluations += 1;
            if self.detour_ok(&mut tl, &r, self.s.check_spacing_m) {
                return (Some(r), evaluations);
            }
        }
        (None, evaluations)
    }

    /// The `keep` best feasible candidates at least `sep` apart, among those whose extent is
    /// within `BEAM_SLACK_POINTS` of the best one's (found first, fast); each scored in full.
    fn best_many(&self, cands: &[Vec2], keep: usize, sep: f64) -> (Vec<Ranked>, u64) {
        let (best, evaluations) = self.best_one(cands);
        let Some(top) = best.first() else {
            return (best, evaluations);
        };
        let at_least = top.extent.saturating_sub(BEAM_SLACK_POINTS).max(self.b);
        let (ranked, more) = self.best_many_unpruned(cands, keep, sep, at_least);
        (ranked, evaluations + more)
    }

    /// The `keep` best feasible candidates at least `sep` apart among those reaching
    /// `at_least`, every one scored in full.
    fn best_many_unpruned(
        &self,
        cands: &[Vec2],
        keep: usize,
        sep: f64,
        at_least: usize,
    ) -> (Vec<Ranked>, u64) {
        let mut scored: Vec<(Option<Ranked>, u64)> = cands
            .par_iter()
            .map_init(Scratch::default, |scratch, &site| {
                let mut n = 0;
                let r = self.score(scratch, site, at_least, &mut n);
                (r, n)
            })
            .collect();
        let mut evaluations: u64 = scored.iter().map(|s| s.1).sum();
        let mut all: Vec<Ranked> = scored.drain(..).filter_map(|s| s.0).collect();
        all.sort_by(order);
        let mut tl = Timeline::for_limits(self.limits);
        let mut ranked: Vec<Ranked> = Vec::new();
        for r in all {
            if ranked.len() >= keep {
                break;
            }
            if ranked.iter().any(|k| (k.site - r.site).norm() < sep) {
                continue;
            }
            evaluations += 1;
            if self.detour_ok(&mut tl, &r, self.s.check_spacing_m) {
                ranked.push(r);
            }
        }
        (ranked, evaluations)
    }
}

/// The limits of the request, and the same with the margin relaxed to p^m when it has one.
pub(super) fn limit_steps(req: &PlanRequest) -> Vec<(Limits, bool)> {
    let mut steps = vec![(req.limits, false)];
    if req.limits.margin < 1.0 {
        let mut relaxed = req.limits;
        relaxed.margin = 1.0;
        steps.push((relaxed, true));
    }
    steps
}

/// [`limit_steps`], each followed, with `relief`, by itself relieved
/// ([`Limits::blind_relieved`], where the selection has a blind radius): the relief's hover
/// ring can refuse what the limits as given accept.
pub(super) fn limit_steps_with(req: &PlanRequest, relief: bool) -> Vec<(Limits, bool)> {
    limit_steps(req)
        .into_iter()
        .flat_map(|(l, relaxed)| {
            let relieved = l.blind_relieved().filter(|_| relief);
            std::iter::once((l, relaxed)).chain(relieved.map(|r| (r, relaxed)))
        })
        .collect()
}

/// The plan of dropping `r` (one anchor), judged over the whole timeline to its extent.
pub(super) fn plan_of(
    req: &PlanRequest,
    limits: &Limits,
    r: &Ranked,
    spacing: f64,
    stats: PlanStats,
) -> Plan {
    let manoeuvre = Manoeuvre::single(r.site, r.junction);
    let check = Timeline::for_limits(limits).check(
        &req.anchors,
        &req.path,
        req.index,
        r.extent,
        &manoeuvre,
        limits,
        spacing,
        req.verified_until,
    );
    Plan {
        manoeuvre,
        horizon_end: r.extent,
        predicted_max_pdop: check.max_pdop,
        stats,
    }
}

/// Why no single drop helps at `req`.
pub(super) fn no_plan_reason(req: &PlanRequest, blocking: Option<usize>, reach_m: f64) -> String {
    match blocking {
        Some(b) => format!(
            "no single site within {reach_m} m of the path q_{}..q_{} keeps PDoP within {:.3} past q_{b} with its detour within p* {:.3} (nor within p^m {:.3})",
            req.index,
            b.saturating_sub(1),
            req.limits.path_limit(),
            req.limits.detour_limit(),
            req.limits.pdop_max,
        ),
        None => "the horizon is within limits".into(),
    }
}

/// Whether a plan is due at `req` (some point of the horizon above its limit).
pub fn needs_plan(req: &PlanRequest, s: &GreedySettings) -> bool {
    blocking_point(req, &req.limits, s.horizon_points).is_some()
}

/// The outcome before any search: not needed, or no spare left; `None` to search.
pub(super) fn before_search(req: &PlanRequest, s: &GreedySettings) -> Option<PlanOutcome> {
    if !needs_plan(req, s) {
        return Some(PlanOutcome::NotNeeded);
    }
    (req.budget == 0).then(|| PlanOutcome::Infeasible {
        reason: "no anchors left to drop".into(),
        stats: PlanStats::default(),
    })
}

/// Plan at `req.index`; see the module docs.
pub fn plan(req: &PlanRequest, s: &GreedySettings) -> PlanOutcome {
    if let Some(early) = before_search(req, s) {
        return early;
    }
    let mut stats = PlanStats::default();
    let mut blocking = None;
    for (limits, relaxed) in limit_steps(req) {
        let ranking = rank(req, &limits, s, 1, 0.0);
        stats.evaluations += ranking.evaluations;
        blocking = blocking.or(ranking.blocking);
        if let Some(r) = ranking.ranked.first() {
            stats.horizon_points = r.extent - req.index;
            stats.fitness = r.extent as f64;
            stats.margin_relaxed = relaxed;
            return PlanOutcome::Plan(plan_of(req, &limits, r, s.check_spacing_m, stats));
        }
    }
    fallback(req, s, blocking, stats, false)
}

/// What greedy and lookahead do when no single site helps: two sites at once
/// ([`pair_plan`]), at the margin and then at p^m; else the request is infeasible.
pub(super) fn fallback(
    req: &PlanRequest,
    s: &GreedySettings,
    blocking: Option<usize>,
    mut stats: PlanStats,
    relief: bool,
) -> PlanOutcome {
    if req.budget >= 2 {
        for (limits, relaxed) in limit_steps_with(req, relief) {
            let (plan, evals) = pair_plan(req, &limits, s);
            stats.evaluations += evals;
            if let Some(mut p) = plan {
                stats.horizon_points = p.horizon_end - req.index;
                stats.fitness = p.horizon_end as f64;
                stats.margin_relaxed = relaxed;
                stats.blind_relief = limits.blind_relief;
                p.stats = stats;
                return PlanOutcome::Plan(p);
            }
        }
    }
    PlanOutcome::Infeasible {
        reason: no_plan_reason(req, blocking, s.reach_m),
        stats,
    }
}

/// Sites tried in pairs: the best this many by PDoP at q_b.
const PAIR_POOL: usize = 40;

/// Two drops at once, for a blocking point no single drop clears (under the nearest 4, a
/// lone new anchor near a sparse map displaces a good one from the selection). The pool is
/// the [`PAIR_POOL`] sites of a 2 m lattice that lower PDoP at q_b the most (2 m apart);
/// every pair is flown as [`choose`] shapes it and judged on the shared [`Timeline`] from q_i
/// to q_b; the feasible pair reaching furthest wins (then the lower predicted PDoP).
pub fn pair_plan(req: &PlanRequest, limits: &Limits, s: &GreedySettings) -> (Option<Plan>, u64) {
    let Some((b, cap, anchors)) = window(req, limits, s) else {
        return (None, 0);
    };
    let i = req.index;
    let mut cands = lattice_near(&req.path[i..b], s.reach_m, s.grid_m.max(2.0));
    off_blind_edges(&mut cands, &req.path[i + 1..=b], limits);
    // The pool: half the sites that lower PDoP at q_b the most on their own, half the sites
    // nearest to q_b (a pair there can replace two of its nearest 4 where one site cannot).
    let mut by_pdop: Vec<(f64, Vec2)> = cands
        .iter()
        .map(|&c| {
            (
                limits.pdop(&[anchors.as_slice(), &[c]].concat(), req.path[b]),
                c,
            )
        })
        .collect();
    let mut evaluations = cands.len() as u64;
    let tie = |a: &(f64, Vec2), b: &(f64, Vec2)| {
        a.0.total_cmp(&b.0)
            .then(a.1.x.total_cmp(&b.1.x))
            .then(a.1.y.total_cmp(&b.1.y))
    };
    by_pdop.sort_by(tie);
    let mut by_distance: Vec<(f64, Vec2)> = cands
        .iter()
        .map(|&c| ((c - req.path[b]).norm(), c))
        .collect();
    by_distance.sort_by(tie);
    let mut picked: Vec<Vec2> = Vec::new();
    for list in [&by_pdop, &by_distance] {
        let goal = picked.len() + PAIR_POOL / 2;
        for (_, c) in list.iter() {
            if picked.len() >= goal {
                break;
            }
            if picked.iter().all(|p| (p - c).norm() >= 2.0) {
                picked.push(*c);
            }
        }
    }
    let pairs: Vec<(usize, usize)> = (0..picked.len())
        .flat_map(|a| (a + 1..picked.len()).map(move |b| (a, b)))
        .collect();
    let judged: Vec<Option<(usize, f64, Manoeuvre)>> = pairs
        .par_iter()
        .map_init(
            || Timeline::for_limits(limits),
            |tl, &(a, c)| {
                let m = choose(&req.path, i, b - 1, &[picked[a], picked[c]]);
                let chk = tl.check(
                    &anchors,
                    &req.path,
                    i,
                    b,
                    &m,
                    limits,
                    s.check_spacing_m,
                    req.verified_until,
                );
                if chk.violation > 0.0 {
                    return None;
                }
                // How far past q_b both reach.
                tl.load(&anchors, &[picked[a], picked[c]]);
                let range = limits.planning_range_m();
                let (k, _) = extent_from(
                    req,
                    limits,
                    b + 1,
                    cap,
                    |k, tl: &mut Timeline| tl.pdop_loaded(req.path[k], range),
                    |k, limit, tl: &mut Timeline| {
                        tl.stretch_above_loaded(req.path[k - 1], req.path[k], limit, range)
                    },
                    tl,
                );
                Some((k, chk.max_pdop, m))
            },
        )
        .collect();
    evaluations += pairs.len() as u64;
    let best = judged
        .into_iter()
        .flatten()
        .min_by(|x, y| y.0.cmp(&x.0).then(x.1.total_cmp(&y.1)));
    let plan = best.map(|(extent, _, manoeuvre)| {
        let check = Timeline::for_limits(limits).check(
            &req.anchors,
            &req.path,
            i,
            extent,
            &manoeuvre,
            limits,
            s.check_spacing_m,
            req.verified_until,
        );
        Plan {
            manoeuvre,
            horizon_end: extent,
            predicted_max_pdop: check.max_pdop,
            stats: PlanStats::default(),
        }
    });
    (plan, evaluations)
}

/// A test request: four anchors in a 10 m square at the start of a straight path of
/// `length` metres, 5 spares, p^m 1.5, rho^m 60 m.
#[cfg(test)]
pub(crate) fn corridor_request(
    selection: Selection,
    length: usize,
    planner: super::PlannerKind,
) -> PlanRequest {
    let anchors = vec![v2(-5.0, -5.0), v2(-5.0, 5.0), v2(5.0, -5.0), v2(5.0, 5.0)];
    let path: Vec<Vec2> = (0..=length).map(|k| v2(k as f64, 0.0)).collect();
    let mut limits = Limits::new(1.5, 60.0, &super::GanpSettings::default());
    limits.selection = selection;
    PlanRequest {
        anchors,
        path: path.into(),
        index: 0,
        budget: 5,
        limits,
        seed: 1,
        planner,
        pattern_start: 0,
        verified_until: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::PlannerKind;

    #[test]
    fn the_plan_passes_the_blocking_point_and_its_timeline_is_within_limits() {
        for sel in [Selection::Best, Selection::Nearest] {
            let req = corridor_request(sel, 80, PlannerKind::Greedy(GreedySettings::default()));
            let s = GreedySettings::default();
            let b = blocking_point(&req, &req.limits, s.horizon_points).expect("blocked");
            let PlanOutcome::Plan(p) = plan(&req, &s) else {
                panic!("{sel:?}: no plan")
            };
            assert_eq!(p.manoeuvre.anchor_count(), 1);
            let leg = &p.manoeuvre.legs[0];
            assert!(
                leg.junction < b,
                "{sel:?}: junction {} vs q_b {b}",
                leg.junction
            );
            assert!(
                p.horizon_end >= b,
                "{sel:?}: extent {} < q_b {b}",
                p.horizon_end
            );
            // On the lattice, within reach of the path.
            let site = leg.sites[0];
            assert_eq!(site.x, site.x.round());
            assert!(site.y.abs() <= s.reach_m);
            // The independent re-check: every path point to the extent and the detour.
            let mut tl = Timeline::new(sel);
            let c = tl.check(
                &req.anchors,
                &req.path,
                0,
                p.horizon_end,
                &p.manoeuvre,
                &req.limits,
                0.25,
                None,
            );
            assert_eq!(c.violation, 0.0, "{sel:?}");
            // Nothing ranked better by extent passes the checks: the ranking's head is it.
            let r = rank(&req, &req.limits, &s, 3, 2.0);
            assert_eq!(r.ranked[0].site, site);
            assert!(r.ranked.windows(2).all(|w| w[0].extent >= w[1].extent));
        }
    }

    #[test]
    fn no_budget_and_no_need_are_told_apart() {
        let mut req = corridor_request(
            Selection::Nearest,
            80,
            PlannerKind::Greedy(GreedySettings::default()),
        );
        let s = GreedySettings::default();
        req.budget = 0;
        assert!(matches!(plan(&req, &s), PlanOutcome::Infeasible { .. }));
        req.budget = 3;
        req.path = (0..=5)
            .map(|k| v2(k as f64 * 0.5, 0.0))
            .collect::<Vec<_>>()
            .into();
        assert_eq!(plan(&req, &s), PlanOutcome::NotNeeded);
    }

    #[test]
    fn out_of_reach_is_infeasible_with_the_reason() {
        // The path jumps 200 m away: nothing within 15 m of q_0 can reach it.
        let mut req = corridor_request(
            Selection::Nearest,
            80,
            PlannerKind::Greedy(GreedySettings::default()),
        );
        req.path = vec![v2(0.0, 0.0), v2(200.0, 0.0), v2(201.0, 0.0)].into();
        let PlanOutcome::Infeasible { reason, .. } = plan(&req, &GreedySettings::default()) else {
            panic!("planned")
        };
        assert!(reason.contains("past q_1"), "{reason}");
    }

    #[test]
    fn lattice_covers_the_band_and_nothing_beyond() {
        let pts = [v2(0.0, 0.0), v2(10.0, 0.0)];
        let l = lattice_near(&pts, 2.0, 1.0);
        assert!(
            l.iter()
                .all(|c| c.x >= -2.0 && c.x <= 12.0 && c.y.abs() <= 2.0)
        );
        // 11 columns x 5 rows in the band, plus the rounded ends.
        assert!(l.len() > 55 && l.len() < 70, "{}", l.len());
    }
}
