//! Deployment manoeuvres (paper section III-A) and the flown timeline they imply.
//!
//! A manoeuvre is a list of legs; a leg leaves the path at a junction point q_j, visits its drop
//! sites in order, and comes back to q_j. Back-and-forth: one leg per anchor, from the path
//! point nearest to it. Sequential: one leg from the first junction visiting every site. The
//! shorter detour wins.
//!
//! [`Timeline`] walks what the drone will actually fly from q_i to the horizon end (path,
//! detours, path again), with the anchors that exist at each moment (an anchor helps only after
//! it is dropped), and measures PDoP against the path limit on path points and the tighter
//! detour limit p* on detour samples: the paper's OEPP, not only its OPP.

use super::Limits;
use crate::math::geometry::Vec2;
use crate::math::pdop::{PdopScratch, Selection, nearest_indices, planning_pdop, planning_within};
use serde::Serialize;

/// Which shape a manoeuvre has.
/// (Records of version 1 spelt them `BackAndForth` and `Sequential`.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ManoeuvreKind {
    /// One out-and-back detour per anchor, each from its own junction.
    #[serde(alias = "BackAndForth")]
    BackAndForth,
    /// One tour over every site from the first junction and back to it.
    #[serde(alias = "Sequential")]
    Sequential,
}

/// One detour: from path point `junction`, through `sites` in order, back to `junction`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Leg {
    /// Path index where the detour leaves and rejoins the path.
    pub junction: usize,
    /// Drop sites in visiting order, map frame.
    pub sites: Vec<Vec2>,
}

/// A deployment manoeuvre: legs in flight order (non-decreasing junctions).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Manoeuvre {
    /// The shape chosen.
    pub kind: ManoeuvreKind,
    /// The legs.
    pub legs: Vec<Leg>,
}

impl Manoeuvre {
    /// One back-and-forth detour from path point `junction` to `site`.
    pub fn single(site: Vec2, junction: usize) -> Self {
        Manoeuvre {
            kind: ManoeuvreKind::BackAndForth,
            legs: vec![Leg {
                junction,
                sites: vec![site],
            }],
        }
    }

    /// Every drop site in drop order.
    pub fn sites(&self) -> impl Iterator<Item = Vec2> + '_ {
        self.legs.iter().flat_map(|l| l.sites.iter().copied())
    }

    /// Number of anchors dropped.
    pub fn anchor_count(&self) -> usize {
        self.legs.iter().map(|l| l.sites.len()).sum()
    }

    /// Length of the detours off the path, metres.
    pub fn detour_length(&self, path: &[Vec2]) -> f64 {
        self.legs
            .iter()
            .map(|l| leg_length(path[l.junction], &l.sites))
            .sum()
    }
}

fn leg_length(q: Vec2, sites: &[Vec2]) -> f64 {
    let mut len = 0.0;
    let mut at = q;
    for s in sites {
        len += (s - at).norm();
        at = *s;
    }
    len + (q - at).norm()
}

/// Index in `from..=to` of the path point nearest to `site` (the first of equals).
pub fn junction_for(path: &[Vec2], from: usize, to: usize, site: Vec2) -> usize {
    let mut best = from;
    let mut bd = f64::INFINITY;
    for (k, q) in path.iter().enumerate().take(to + 1).skip(from) {
        let d = (q - site).norm_squared();
        if d < bd {
            bd = d;
            best = k;
        }
    }
    best
}

/// The shorter of back-and-forth and sequential for `sites` (any order), junctions searched in
/// `from..=to`. Sites are dropped in order of their junctions (depth along the path).
pub fn choose(path: &[Vec2], from: usize, to: usize, sites: &[Vec2]) -> Manoeuvre {
    let mut by_junction: Vec<(usize, Vec2)> = sites
        .iter()
        .map(|s| (junction_for(path, from, to, *s), *s))
        .collect();
    // Depth first by junction, then by distance along the local direction for ties.
    by_junction.sort_by(|a, b| {
        a.0.cmp(&b.0).then(
            (a.1 - path[a.0])
                .norm()
                .total_cmp(&(b.1 - path[b.0]).norm()),
        )
    });
    let back_and_forth = Manoeuvre {
        kind: ManoeuvreKind::BackAndForth,
        legs: by_junction
            .iter()
            .map(|(j, s)| Leg {
                junction: *j,
                sites: vec![*s],
            })
            .collect(),
    };
    if sites.len() < 2 {
        return back_and_forth;
    }
    let sequential = Manoeuvre {
        kind: ManoeuvreKind::Sequential,
        legs: vec![Leg {
            junction: by_junction[0].0,
            sites: by_junction.iter().map(|(_, s)| *s).collect(),
        }],
    };
    if sequential.detour_length(path) < back_and_forth.detour_length(path) {
        sequential
    } else {
        back_and_forth
    }
}

/// PDoP over a flown timeline: the total violation (sum of excesses over the limits, each
/// capped at 10) and the largest PDoP seen.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TimelineCheck {
    /// Sum over samples of max(0, min(pdop, limit + 10) - limit).
    pub violation: f64,
    /// Largest PDoP over all samples (+inf if some sample has fewer than 4 anchors in range).
    pub max_pdop: f64,
    /// Samples evaluated.
    pub samples: u32,
}

/// The limit of a detour's samples: p*, or with [`Limits::blind_relief`] within its radius of
/// the anchor dropped last the relief's limit.
#[derive(Debug, Clone, Copy)]
struct DetourLimit {
    limit: f64,
    /// The relief's radius and limit.
    relief: Option<(f64, f64)>,
    /// The anchor dropped last.
    fresh: Option<Vec2>,
    /// The site flown to: the drone releases when it is near, a little short of it.
    ahead: Option<Vec2>,
}

impl DetourLimit {
    fn at(&self, p: Vec2) -> f64 {
        match self.relief {
            Some((r, l)) if self.fresh.is_some_and(|f| (p - f).norm() < r) => l,
            _ => self.limit,
        }
    }

    /// Within the relief radius short of the site ahead, where the release may come: the
    /// relief's limit, to be judged with the anchor already there.
    fn released_at(&self, p: Vec2) -> Option<(Vec2, f64)> {
        let (r, l) = self.relief?;
        let s = self.ahead?;
        ((p - s).norm() < r).then_some((s, l))
    }
}

/// Samples on the ring of [`Timeline::hold_ring`].
const HOLD_RING_SAMPLES: usize = 8;

/// The points [`Timeline::hold_ring`] judges about `site`, `radius` metres from it.
fn hold_ring_points(site: Vec2, radius: f64) -> impl Iterator<Item = Vec2> {
    (0..HOLD_RING_SAMPLES).map(move |k| {
        let a = std::f64::consts::TAU * k as f64 / HOLD_RING_SAMPLES as f64;
        site + crate::math::geometry::v2(a.cos(), a.sin()) * radius
    })
}

/// Evaluates flown timelines with reusable buffers.
#[derive(Debug, Default)]
pub struct Timeline {
    anchors: Vec<Vec2>,
    scratch: PdopScratch,
    /// PDoP of the base anchors at path points `base_from..`, set by [`Timeline::cache_base`]:
    /// the path before the first drop is the same for every candidate of a search.
    base_from: usize,
    base_pdop: Vec<f64>,
    selection: Selection,
    tie_m: f64,
    /// Pass or fail only ([`Timeline::detour_ok`]): each sample is asked whether it is within
    /// its limit (the best-4 search stops at the first subset that is), the first violation
    /// counts 1 and ends the evaluation.
    pass_fail: bool,
}

impl Timeline {
    /// A timeline judging PDoP with the subsets `selection` picks, distances taken as exact.
    pub fn new(selection: Selection) -> Self {
        Self {
            selection,
            ..Self::default()
        }
    }

    /// A timeline judging PDoP as the planner must under `limits`: its selection and tie
    /// margin ([`crate::math::pdop::planning_pdop`]).
    pub fn for_limits(limits: &Limits) -> Self {
        Self {
            selection: limits.selection,
            tie_m: limits.tie_margin_m,
            ..Self::default()
        }
    }

    fn eval(&mut self, s: Vec2, range_max: f64) -> f64 {
        planning_pdop(
            &mut self.scratch,
            &self.anchors,
            s,
            range_max,
            self.selection,
            self.tie_m,
        )
    }

    /// Remember the PDoP of `base` at path points `from..=to`, for every later [`check`] with
    /// the same base anchors (the caller's promise).
    ///
    /// [`check`]: Timeline::check
    pub fn cache_base(
        &mut self,
        base: &[Vec2],
        path: &[Vec2],
        from: usize,
        to: usize,
        range_max: f64,
    ) {
        self.base_from = from;
        self.base_pdop = (from..=to)
            .map(|k| {
                planning_pdop(
                    &mut self.scratch,
                    base,
                    path[k],
                    range_max,
                    self.selection,
                    self.tie_m,
                )
            })
            .collect();
    }

    /// Check the flight from path index `from` to `to` with `manoeuvre` flown on the way, the
    /// anchors in `base` present from the start and each new anchor present once dropped.
    /// Path points up to `relaxed_until` (already verified by an earlier plan) are held to
    /// p^m itself rather than the margin: the margin is there for the drop offsets they were
    /// planned with.
    ///
    /// q_from is where the drone is when it plans: it is not judged (nor counted in
    /// `max_pdop`, a prediction of the flight ahead), since no placement can change it; after
    /// a drop whose position differs from the planned site it can be above the limit, and
    /// judging it made every candidate infeasible. A detour's first sample is its junction, a path point already
    /// judged at the path limit, so it is not sampled again.
    #[allow(clippy::too_many_arguments)]
    pub fn check(
        &mut self,
        base: &[Vec2],
        path: &[Vec2],
        from: usize,
        to: usize,
        manoeuvre: &Manoeuvre,
        limits: &Limits,
        spacing: f64,
        relaxed_until: Option<usize>,
    ) -> TimelineCheck {
        self.anchors.clear();
        self.anchors.extend_from_slice(base);
        let mut acc = TimelineCheck::default();
        let path_limit = |k: usize| {
            if relaxed_until.is_some_and(|r| k <= r) {
                limits.pdop_max
            } else {
                limits.path_limit()
            }
        };
        let detour_limit = limits.detour_limit();
        // `at`: the next path index not yet sampled.
        let mut at = from;
        for (n, leg) in manoeuvre.legs.iter().enumerate() {
            for (k, q) in path.iter().enumerate().take(leg.junction + 1).skip(at) {
                let cached = (n == 0)
                    .then(|| {
                        k.checked_sub(self.base_from)
                            .and_then(|i| self.base_pdop.get(i))
                    })
                    .flatten()
                    .copied();
                if k == from {
                    continue;
                }
                match cached {
                    Some(p) => record(p, path_limit(k), &mut acc),
                    None => self.sample(*q, path_limit(k), limits.planning_range_m(), &mut acc),
                }
                self.path_between(path, from, k, path_limit(k), limits, &mut acc);
            }
            at = at.max(leg.junction + 1);
            let q = path[leg.junction];
            let mut prev = q;
            // The anchor dropped last, with the radius and limit of its relief.
            let mut fresh = None;
            let relief = limits.relief_radius_m().map(|r| (r, limits.pdop_max));
            for (j, s) in leg.sites.iter().enumerate() {
                let lim = DetourLimit {
                    limit: detour_limit,
                    relief,
                    fresh,
                    ahead: Some(*s),
                };
                self.segment(
                    prev,
                    *s,
                    lim,
                    limits.planning_range_m(),
                    spacing,
                    j == 0,
                    &mut acc,
                );
                if let Some((_, l)) = relief {
                    self.hold_ring(
                        *s,
                        limits.release_hold_m,
                        l,
                        limits.planning_range_m(),
                        &mut acc,
                    );
                }
                // The anchor exists once it is on the ground.
                self.anchors.push(*s);
                prev = *s;
                fresh = Some(*s);
            }
            let lim = DetourLimit {
                limit: detour_limit,
                relief,
                fresh,
                ahead: None,
            };
            self.segment(
                prev,
                q,
                lim,
                limits.planning_range_m(),
                spacing,
                false,
                &mut acc,
            );
        }
        for (k, q) in path.iter().enumerate().take(to + 1).skip(at.max(from + 1)) {
            self.sample(*q, path_limit(k), limits.planning_range_m(), &mut acc);
            self.path_between(path, from, k, path_limit(k), limits, &mut acc);
        }
        acc
    }

    /// Whether the back-and-forth detour from path point `junction` to `site`, with `anchors`
    /// present, stays within p* (only the detour: checked from the junction to itself).
    pub fn detour_ok(
        &mut self,
        anchors: &[Vec2],
        path: &[Vec2],
        site: Vec2,
        junction: usize,
        limits: &Limits,
        spacing: f64,
    ) -> bool {
        let m = Manoeuvre::single(site, junction);
        self.pass_fail = true;
        let c = self.check(anchors, path, junction, junction, &m, limits, spacing, None);
        self.pass_fail = false;
        c.violation == 0.0
    }

    /// PDoP of the base anchors plus `extra` at point `s` (a helper for fitness sums).
    pub fn pdop_with(&mut self, base: &[Vec2], extra: &[Vec2], s: Vec2, range_max: f64) -> f64 {
        self.anchors.clear();
        self.anchors.extend_from_slice(base);
        self.anchors.extend_from_slice(extra);
        self.eval(s, range_max)
    }

    /// Load `base` plus `extra` as the anchor set for [`Timeline::pdop_loaded`].
    pub fn load(&mut self, base: &[Vec2], extra: &[Vec2]) {
        self.anchors.clear();
        self.anchors.extend_from_slice(base);
        self.anchors.extend_from_slice(extra);
    }

    /// PDoP at `s` of the anchors given to the last [`Timeline::load`].
    pub fn pdop_loaded(&mut self, s: Vec2, range_max: f64) -> f64 {
        self.eval(s, range_max)
    }

    fn sample(&mut self, s: Vec2, limit: f64, range_max: f64, acc: &mut TimelineCheck) {
        if self.pass_fail {
            if acc.violation == 0.0 {
                acc.samples += 1;
                let within = planning_within(
                    &mut self.scratch,
                    &self.anchors,
                    s,
                    range_max,
                    self.selection,
                    self.tie_m,
                    limit,
                );
                acc.violation = if within { 0.0 } else { 1.0 };
            }
            return;
        }
        let p = self.eval(s, range_max);
        record(p, limit, acc);
    }

    #[allow(clippy::too_many_arguments)]
    fn segment(
        &mut self,
        a: Vec2,
        b: Vec2,
        limit: DetourLimit,
        range_max: f64,
        spacing: f64,
        skip_start: bool,
        acc: &mut TimelineCheck,
    ) {
        let n = ((b - a).norm() / spacing).ceil().max(1.0) as usize;
        // Both ends are sampled, unless the start is a path point judged already.
        let at = |k: usize| a + (b - a) * (k as f64 / n as f64);
        for k in usize::from(skip_start)..=n {
            self.sample(at(k), limit.at(at(k)), range_max, acc);
            // The release may come here: then the drone is over the fresh anchor (counted
            // without its bearing wherever it landed this near) with the other anchors' PDoP.
            if let Some((site, l)) = limit.released_at(at(k)) {
                self.anchors.push(site);
                self.sample(at(k), l, range_max, acc);
                self.anchors.pop();
            }
            if k > 0 {
                // A stretch leaving the relief is held to the stricter limit.
                let l = limit.at(at(k - 1)).min(limit.at(at(k)));
                self.between(at(k - 1), at(k), l, range_max, acc);
            }
        }
    }

    /// With [`Limits::blind_relief`], the hover about a drop site before the release: the
    /// drone may stand anywhere within `radius` ([`Limits::release_hold_m`]) of it
    /// (acceptance radius, fix error, overshoot), with the anchors before the drop, and there
    /// the relief's limit (p^m) holds. The site itself is judged at p* on the approach.
    ///
    /// The release itself is judged on the approach only (with the anchor down within the
    /// blind radius short of the site), not anywhere within the acceptance radius: a ring
    /// there with the anchor under the drone cost the tight tunnel and made a SITL flight end
    /// with no placement (README "Planners under the tag's selection").
    fn hold_ring(
        &mut self,
        site: Vec2,
        radius: f64,
        limit: f64,
        range_max: f64,
        acc: &mut TimelineCheck,
    ) {
        for x in hold_ring_points(site, radius) {
            self.sample(x, limit, range_max, acc);
        }
    }

    /// [`Timeline::between`] path points `k - 1` and `k`, unless `k - 1` is where the drone
    /// plans from (not judged, and the stretch from it neither).
    fn path_between(
        &mut self,
        path: &[Vec2],
        from: usize,
        k: usize,
        limit: f64,
        limits: &Limits,
        acc: &mut TimelineCheck,
    ) {
        if k > from + 1 {
            self.between(path[k - 1], path[k], limit, limits.planning_range_m(), acc);
        }
    }

    /// Under the nearest 4, the open stretch between two judged samples `a` and `b`: where
    /// the tag's 4 nearest differ at its ends it switches anchors on the way, and PDoP can
    /// peak at the switch, so the stretch is judged every half tie margin. With that step some
    /// sample lies within half a margin of each switch, where [`planning_pdop`] takes the worse
    /// of both choices. A stretch whose ends have the same 4 (a switch and its reverse between
    /// them) is not looked into; without a tie margin (distances taken as exact, and records
    /// from before it, which replay unchanged) neither is any.
    fn between(&mut self, a: Vec2, b: Vec2, limit: f64, range_max: f64, acc: &mut TimelineCheck) {
        if self.selection != Selection::Nearest
            || self.tie_m <= 0.0
            || (self.pass_fail && acc.violation != 0.0)
        {
            return;
        }
        let Some(samples) = switch_samples(&self.anchors, a, b, range_max, self.tie_m) else {
            return;
        };
        for s in samples {
            self.sample(s, limit, range_max, acc);
        }
    }

    /// Whether, with the anchors of the last [`Timeline::load`], the open stretch from `a` to
    /// `b` has a sample above `limit` where the tag's 4 nearest change on it (the samples of
    /// [`Timeline::between`]; always false under the best 4 or without a tie margin).
    pub fn stretch_above_loaded(&mut self, a: Vec2, b: Vec2, limit: f64, range_max: f64) -> bool {
        self.selection == Selection::Nearest
            && switch_samples(&self.anchors, a, b, range_max, self.tie_m)
                .is_some_and(|mut samples| samples.any(|s| self.eval(s, range_max) > limit))
    }
}

/// The points strictly between `a` and `b`, every half tie margin, at which to judge the
/// stretch when the tag's 4 nearest of `anchors` differ at its ends (`None` when they do not,
/// or without a tie margin): some sample then lies within half a margin of each switch.
pub fn switch_samples(
    anchors: &[Vec2],
    a: Vec2,
    b: Vec2,
    range_max: f64,
    tie_m: f64,
) -> Option<impl Iterator<Item = Vec2> + use<>> {
    if tie_m <= 0.0
        || nearest_indices(anchors, a, range_max) == nearest_indices(anchors, b, range_max)
    {
        return None;
    }
    Some(sample_points(a, b, tie_m))
}

/// The points strictly between `a` and `b` every half tie margin (`tie_m > 0`): the samples
/// of [`switch_samples`] once the 4 nearest are known to differ at the ends.
pub fn sample_points(a: Vec2, b: Vec2, tie_m: f64) -> impl Iterator<Item = Vec2> + use<> {
    let n = ((b - a).norm() / (0.5 * tie_m)).ceil() as usize;
    (1..n).map(move |k| a + (b - a) * (k as f64 / n as f64))
}

fn record(p: f64, limit: f64, acc: &mut TimelineCheck) {
    acc.samples += 1;
    if p > acc.max_pdop {
        acc.max_pdop = p;
    }
    if p > limit {
        acc.violation += p.min(limit + 10.0) - limit;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    /// Nearest-4 limits with a 0.3 m tie margin, rho^m 60 m, no path margin, no relief.
    fn nearest_limits(pdop_max: f64, detour_factor: f64) -> Limits {
        Limits {
            selection: Selection::Nearest,
            pdop_max,
            range_max_m: 60.0,
            range_margin_m: 0.0,
            tie_margin_m: 0.3,
            margin: 1.0,
            detour_factor,
            blind_relief: false,
            release_hold_m: crate::planner::RELEASE_HOLD_M,
        }
    }

    fn line(n: usize) -> Vec<Vec2> {
        (0..n).map(|k| v2(k as f64, 0.0)).collect()
    }

    #[test]
    fn single_anchor_is_back_and_forth_from_the_nearest_point() {
        let path = line(30);
        let m = choose(&path, 0, 29, &[v2(12.3, 8.0)]);
        assert_eq!(m.kind, ManoeuvreKind::BackAndForth);
        assert_eq!(m.legs[0].junction, 12);
        assert!((m.detour_length(&path) - 2.0 * (0.3f64.hypot(8.0))).abs() < 1e-12);
    }

    #[test]
    fn picks_the_shorter_shape() {
        let path = line(40);
        // Two anchors far out on the same side, close to each other: one tour is shorter.
        let m = choose(&path, 0, 39, &[v2(10.0, 15.0), v2(14.0, 15.0)]);
        assert_eq!(m.kind, ManoeuvreKind::Sequential);
        assert_eq!(m.legs.len(), 1);
        assert_eq!(m.legs[0].junction, 10);
        assert_eq!(m.anchor_count(), 2);
        // Two anchors near the path, far apart along it: two short detours.
        let m = choose(&path, 0, 39, &[v2(30.0, 2.0), v2(5.0, 2.0)]);
        assert_eq!(m.kind, ManoeuvreKind::BackAndForth);
        assert_eq!(
            m.legs.iter().map(|l| l.junction).collect::<Vec<_>>(),
            vec![5, 30]
        );
    }

    #[test]
    fn timeline_counts_anchors_only_after_their_drop() {
        // Four anchors around x = 0..10, path to x = 30; an anchor at (25, 5) helps only the
        // tail of the path, and not the detour to it.
        let base = [v2(0.0, -5.0), v2(0.0, 5.0), v2(10.0, -5.0), v2(10.0, 5.0)];
        let path: Vec<Vec2> = (0..31).map(|k| v2(k as f64, 0.0)).collect();
        let limits = Limits {
            selection: crate::math::pdop::Selection::Best,
            pdop_max: 1e9,
            range_max_m: 60.0,
            range_margin_m: 0.0,
            tie_margin_m: 0.0,
            margin: 1.0,
            detour_factor: 1.0,
            blind_relief: false,
            release_hold_m: crate::planner::RELEASE_HOLD_M,
        };
        let m = choose(&path, 0, 30, &[v2(25.0, 5.0)]);
        let mut t = Timeline::new(Selection::Best);
        let c = t.check(&base, &path, 0, 30, &m, &limits, 0.5, None);
        assert_eq!(c.violation, 0.0);
        // q_0 is where the drone is (not judged); the detour's first sample is its junction
        // q_25, judged once as a path point.
        let n_path = 30;
        let n_detour = 10 + 11;
        assert_eq!(c.samples as usize, n_path + n_detour);
        // Max PDoP is at the drop site itself, before the anchor exists.
        let at_site = t.pdop_with(&base, &[], v2(25.0, 5.0), 60.0);
        assert!((c.max_pdop - at_site).abs() < 1e-12 || c.max_pdop > at_site);
        let tight = Limits {
            pdop_max: 1.2,
            ..limits
        };
        let c2 = t.check(&base, &path, 0, 30, &m, &tight, 0.5, None);
        assert!(c2.violation > 0.0);
    }

    #[test]
    fn the_blind_relief_holds_the_fresh_drops_radius_to_p_m_and_judges_the_release_short_of_it() {
        // Four anchors about a 10 m path, a drop 1 m off q_5: over the fresh drop the tag's
        // nearest 4 are it (no bearing within the blind radius, 1.2 m) and 3 of the square.
        let base = [v2(0.0, -5.0), v2(0.0, 5.0), v2(10.0, -5.0), v2(10.0, 5.0)];
        let path = line(11);
        let site = v2(5.0, 1.0);
        let m = Manoeuvre::single(site, 5);
        let mut t = Timeline::new(Selection::Nearest);
        t.tie_m = 0.3;
        let over_drop = t.pdop_with(&base, &[site], site, 60.0);
        let four = t.pdop_with(&base, &[], site, 60.0);
        assert!(four < 1.05 && over_drop > 1.2, "{four} {over_drop}");
        let limits = |pdop_max: f64| nearest_limits(pdop_max, 1.05 / pdop_max);
        let mut check = |l: &Limits| t.check(&base, &path, 0, 10, &m, l, 0.1, None).violation;
        // p* 1.05 cannot hold the 3 anchors' PDoP over the drop; p^m can, unless it is lower.
        let plain = limits(over_drop + 0.005);
        assert!(check(&plain) > 0.0);
        let relieved = plain.blind_relieved().unwrap();
        assert!(relieved.blind_relief && relieved.relief_radius_m() == Some(1.2));
        assert_eq!(check(&relieved), 0.0);
        assert!(check(&limits(over_drop - 0.005).blind_relieved().unwrap()) > 0.0);
        // No relief under the best 4 (no blind radius).
        let best = Limits {
            selection: Selection::Best,
            ..plain
        };
        assert_eq!(best.blind_relieved(), None);

        // The release comes when the drone is near the site, a little short of it: the
        // approach's last blind radius is judged with the anchor already down. Site (9, 1)
        // from q_9: 1.28 over it, 1.38 at worst on the way in.
        let site = v2(9.0, 1.0);
        let l = limits(1.30).blind_relieved().unwrap();
        let relief = l.relief_radius_m().map(|r| (r, l.pdop_max));
        let mut approach = |ahead: Option<Vec2>| {
            t.anchors.clear();
            t.anchors.extend_from_slice(&base);
            let mut acc = TimelineCheck::default();
            let lim = DetourLimit {
                limit: l.detour_limit(),
                relief,
                fresh: None,
                ahead,
            };
            t.segment(v2(9.0, 0.0), site, lim, 60.0, 0.05, true, &mut acc);
            acc
        };
        assert_eq!(
            approach(None).violation,
            0.0,
            "the 4 anchors before the release"
        );
        let judged = approach(Some(site));
        assert!(
            judged.violation > 0.0 && judged.max_pdop > 1.35,
            "{judged:?}"
        );
        assert_eq!(
            t.anchors.len(),
            base.len(),
            "the released anchor is taken back"
        );
    }

    #[test]
    fn the_relief_judges_the_hover_ring_about_each_site_with_the_anchors_before_the_drop() {
        // A site 1.6 m from the fifth anchor, off q_6: on the ring 1 m about it the drone
        // comes within the blind radius of that anchor (1.2 m: counted without its bearing),
        // where PDoP climbs above anything on the detour's line (1.41 against 1.22).
        let base = [
            v2(0.0, -4.0),
            v2(0.0, 4.0),
            v2(10.0, -4.0),
            v2(10.0, 4.0),
            v2(5.0, 3.0),
        ];
        let path = line(11);
        let site = v2(5.5, 1.5);
        let m = Manoeuvre::single(site, 6);
        let mut t = Timeline::new(Selection::Nearest);
        t.tie_m = 0.3;
        let ring_max = hold_ring_points(site, crate::planner::RELEASE_HOLD_M)
            .map(|x| t.pdop_with(&base, &[], x, 60.0))
            .fold(0.0, f64::max);
        let limits = |pdop_max: f64| nearest_limits(pdop_max, 1.0);
        let plain = limits(ring_max - 0.01);
        let c = t.check(&base, &path, 0, 10, &m, &plain, 0.1, None);
        assert!(
            c.max_pdop < ring_max - 0.01,
            "the line alone is within: {c:?}"
        );
        assert_eq!(c.violation, 0.0, "no ring without the relief");
        let relieved = plain.blind_relieved().unwrap();
        let r = t.check(&base, &path, 0, 10, &m, &relieved, 0.1, None);
        assert!(r.violation > 0.0 && r.max_pdop >= ring_max - 1e-12, "{r:?}");
        let wide = limits(ring_max + 0.01).blind_relieved().unwrap();
        assert_eq!(
            t.check(&base, &path, 0, 10, &m, &wide, 0.1, None).violation,
            0.0
        );
        // A vehicle that holds its drop sites tighter (`mission.release_hold_m`) is judged on
        // a smaller ring: here a 0.2 m one stays within the limit the 1 m ring broke.
        let small_max = hold_ring_points(site, 0.2)
            .map(|x| t.pdop_with(&base, &[], x, 60.0))
            .fold(0.0, f64::max);
        assert!(
            small_max < ring_max - 0.01,
            "{small_max} against {ring_max}"
        );
        let tight = Limits {
            release_hold_m: 0.2,
            ..relieved
        };
        assert_eq!(
            t.check(&base, &path, 0, 10, &m, &tight, 0.1, None)
                .violation,
            0.0
        );
    }

    #[test]
    fn a_switch_of_the_nearest_4_between_path_points_is_judged() {
        // Between q_1 and q_2 the tag's 4 nearest change; PDoP is 1.16 at q_1 and 1.20 at
        // q_2, and on the way, where the new set is nearly collinear, far above p^m.
        let base = [
            v2(6.9, -2.4),
            v2(-4.4, 2.9),
            v2(-2.4, 2.9),
            v2(3.6, 5.8),
            v2(4.5, -2.0),
        ];
        let path = [v2(0.0, 0.0), v2(1.0, 0.0), v2(2.0, 0.0)];
        let scan = (0..=100)
            .map(|i| {
                let s = v2(1.0 + f64::from(i) / 100.0, 0.0);
                crate::math::pdop::selected_pdop(&base, s, 60.0, Selection::Nearest)
            })
            .fold(0.0, f64::max);
        assert!(scan > 3.0, "the case has no peak: {scan}");
        let none = Manoeuvre {
            kind: ManoeuvreKind::BackAndForth,
            legs: Vec::new(),
        };
        let mut limits = Limits::new(1.5, 60.0, &crate::planner::GanpSettings::default());
        limits.selection = Selection::Nearest;
        limits.margin = 1.0;
        limits.tie_margin_m = 0.3;
        let mut t = Timeline::for_limits(&limits);
        let c = t.check(&base, &path, 0, 2, &none, &limits, 0.5, None);
        assert!(
            c.violation > 0.0 && c.max_pdop > 0.8 * scan,
            "{c:?} (scan {scan})"
        );
        // q_1 and q_2, and 6 samples between them (1 m at half the 0.3 m tie margin).
        assert_eq!(c.samples, 2 + 6);
        // Only the path points (no tie margin, the old judgement): the peak is missed.
        limits.tie_margin_m = 0.0;
        let mut t = Timeline::for_limits(&limits);
        let c = t.check(&base, &path, 0, 2, &none, &limits, 0.5, None);
        assert_eq!((c.violation, c.samples), (0.0, 2));
    }

    #[test]
    fn detour_ok_is_the_full_check_without_a_violation() {
        // Pass-or-fail evaluation (early stops) against the full timeline, both selections,
        // sites on both sides of a corridor from four anchors at its start.
        let base = [v2(-5.0, -5.0), v2(-5.0, 5.0), v2(5.0, -5.0), v2(5.0, 5.0)];
        let path: Vec<Vec2> = (0..41).map(|k| v2(k as f64, 0.0)).collect();
        let (mut ok, mut not) = (0, 0);
        for sel in [Selection::Best, Selection::Nearest] {
            let mut limits = Limits::new(1.5, 60.0, &crate::planner::GanpSettings::default());
            limits.selection = sel;
            limits.tie_margin_m = 0.3;
            let mut t = Timeline::for_limits(&limits);
            for x in (2..30).step_by(3) {
                for y in [-9.0, -4.0, -1.0, 2.0, 6.0, 11.0] {
                    let site = v2(x as f64, y);
                    let j = junction_for(&path, 0, 39, site);
                    let m = Manoeuvre::single(site, j);
                    let full = t.check(&base, &path, j, j, &m, &limits, 0.5, None);
                    let quick = t.detour_ok(&base, &path, site, j, &limits, 0.5);
                    assert_eq!(quick, full.violation == 0.0, "{sel:?} {site:?}");
                    if quick { ok += 1 } else { not += 1 }
                }
            }
        }
        assert!(ok > 10 && not > 10, "{ok} pass, {not} fail");
    }
}
