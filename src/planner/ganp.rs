//! GANP: Genetic Anchor Node Placement (paper section III).
//!
//! At path point q_i the planner looks r points ahead. If some q_j of the horizon would exceed
//! the path limit (margin * p^m), it grows a region of width w around the chord q_i -> q_e
//! (e = i + r), splits it into n sub-areas along the chord, and looks for the fewest new
//! anchors, at most one per sub-area, that keep every flown point within the limits:
//!
//! - subsets of sub-areas are tried by increasing size (fewest anchors first); within a size
//!   every subset gets its own GA run and the best feasible one wins;
//! - the GA is real-coded (SBX crossover, polynomial mutation, elitism) with binary tournaments
//!   under Deb's feasibility rules, so no penalty weight needs tuning;
//! - the constraint is the flown timeline ([`super::manoeuvre::Timeline`]): the candidates
//!   themselves and the detours to them within p* (each anchor counted only once dropped), and
//!   every horizon point within margin * p^m with the anchors dropped by then;
//! - the fitness is the paper's distance-weighted PDoP sum Y = sum_j g(q_j) w_j with
//!   w_j = ln(1 + |q_j - q_i| / 1 m). The paper's ln(|q_j - q_i|) is negative below 1 m and zero
//!   at 1 m; ln(1 + d) keeps its intent (weights grow with distance along the path, so anchors
//!   are pushed deep) and is 0 only at q_i itself;
//! - "four anchors in sub-area j means fall back to j - 1": a subset whose shallowest sub-area
//!   is *detached* (no point of it within p* of the existing anchors, so the first drop could
//!   never be made there) is skipped; a larger subset with an anchor in an earlier sub-area is
//!   tried instead;
//! - when the chord is shorter than half the horizon's arc length (the path turns back), the
//!   region follows the path and its local perpendicular instead of the chord;
//! - if no subset of any size within the budget is feasible, the horizon is halved (down to 2
//!   points) and the search repeats, since nearer placements are easier to reach.
//!
//! Deterministic: each GA run draws from ChaCha8 seeded by the request seed, on a stream named
//! by the horizon attempt and the subset, so parallel runs give the same plan bit for bit.

use super::manoeuvre::{Manoeuvre, Timeline, TimelineCheck, choose};
use super::{Plan, PlanOutcome, PlanRequest, PlanStats};
use crate::math::geometry::{Vec2, left_normal};
use crate::math::pdop::{BLIND_PER_TIE, Selection};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// GANP tuning (paper section III); every field has a default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GanpSettings {
    /// Horizon r, in path points.
    pub horizon_points: usize,
    /// Number of sub-areas n along the horizon.
    pub sub_areas: usize,
    /// Width w of the search region, metres (w/2 each side of the chord).
    pub width_m: f64,
    /// Fraction of p^m the predicted PDoP must stay under (the paper's 95 % margin for anchor
    /// offsets).
    pub margin: f64,
    /// p* / p^m on the deployment detours (the paper's tighter threshold, p* < p^m).
    pub detour_factor: f64,
    /// GA population size.
    pub population: usize,
    /// GA generations.
    pub generations: usize,
    /// Generations without improvement after which the GA stops early.
    pub stall_generations: usize,
    /// Spacing of the samples the constraint checks along detours and path, metres.
    pub check_spacing_m: f64,
}

impl Default for GanpSettings {
    fn default() -> Self {
        // r, n, w from the paper's Table FactorComb "average" row (27 m rounded to 30 m).
        Self {
            horizon_points: 30,
            sub_areas: 3,
            width_m: 30.0,
            margin: 0.95,
            detour_factor: 0.95,
            population: 16,
            generations: 25,
            stall_generations: 6,
            check_spacing_m: 0.5,
        }
    }
}

/// Largest number of sub-areas (and so of anchors per plan).
pub const MAX_SUB_AREAS: usize = 6;
const GENES: usize = 2 * MAX_SUB_AREAS;
/// Feasible candidates kept for the fine verification.
const ARCHIVE: usize = 6;

/// True when some point q_{i+1}..q_{i+r} exceeds the path limit with the current anchors
/// (points verified by an earlier plan are held to p^m itself). q_i is where the drone is: no
/// placement can change it, so it is not judged (see [`Timeline::check`]).
pub fn horizon_violated(req: &PlanRequest, r: usize) -> bool {
    first_violated(req, r).is_some()
}

/// The first of q_{i+1}..q_{i+r} above its limit with the current anchors (see
/// [`horizon_violated`]).
fn first_violated(req: &PlanRequest, r: usize) -> Option<usize> {
    let last = req.path.len() - 1;
    let end = (req.index + r).min(last);
    super::first_above(req, &req.limits, end, |j| {
        if req.verified_until.is_some_and(|v| j <= v) {
            req.limits.pdop_max
        } else {
            req.limits.path_limit()
        }
    })
}

/// Path points the drone must still have before the first point above the limit for a failed
/// search to be deferred rather than declared infeasible.
const DEFER_POINTS: usize = 2;

/// The search region around the horizon.
#[derive(Debug, Clone)]
enum Region {
    /// Along the chord q_i -> q_e, `normal` its left normal.
    Chord {
        origin: Vec2,
        axis: Vec2,
        normal: Vec2,
    },
    /// Along the path itself (for horizons that turn back on themselves).
    Path {
        points: Vec<Vec2>,
        cumulative: Vec<f64>,
    },
}

impl Region {
    fn new(path: &[Vec2], i: usize, e: usize) -> Region {
        let pts: Vec<Vec2> = path[i..=e].to_vec();
        let mut cumulative = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        cumulative.push(0.0);
        for w in pts.windows(2) {
            acc += (w[1] - w[0]).norm();
            cumulative.push(acc);
        }
        let chord = pts[pts.len() - 1] - pts[0];
        match left_normal(chord) {
            Some(normal) if chord.norm() >= 0.5 * acc => Region::Chord {
                origin: pts[0],
                axis: chord,
                normal,
            },
            _ => Region::Path {
                points: pts,
                cumulative,
            },
        }
    }

    /// The point at fraction `t` of the horizon and `lateral` metres to the left.
    fn point(&self, t: f64, lateral: f64) -> Vec2 {
        match self {
            Region::Chord {
                origin,
                axis,
                normal,
            } => origin + axis * t + normal * lateral,
            Region::Path { points, cumulative } => {
                let total = *cumulative.last().expect("non-empty");
                let s = t.clamp(0.0, 1.0) * total;
                let k = cumulative
                    .partition_point(|c| *c < s)
                    .clamp(1, points.len().max(2) - 1);
                if points.len() < 2 {
                    return points[0];
                }
                let (a, b) = (points[k - 1], points[k]);
                let seg = cumulative[k] - cumulative[k - 1];
                let f = if seg > 0.0 {
                    (s - cumulative[k - 1]) / seg
                } else {
                    0.0
                };
                let n = left_normal(b - a).unwrap_or(Vec2::zeros());
                a + (b - a) * f + n * lateral
            }
        }
    }
}

/// The fixed part of one planning attempt, shared by its GA runs.
struct Problem<'a> {
    req: &'a PlanRequest,
    settings: &'a GanpSettings,
    region: Region,
    end: usize,
    weights: Vec<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Individual {
    genes: [f64; GENES],
    fitness: f64,
    violation: f64,
}

impl Individual {
    fn feasible(&self) -> bool {
        self.violation == 0.0
    }

    /// Deb's rules: feasible beats infeasible, then objective, then violation.
    fn beats(&self, other: &Individual) -> bool {
        match (self.feasible(), other.feasible()) {
            (true, false) => true,
            (false, true) => false,
            (true, true) => self.fitness < other.fitness,
            (false, false) => self.violation < other.violation,
        }
    }
}

struct RunResult {
    best: Option<(f64, Vec<Vec2>, Manoeuvre, TimelineCheck)>,
    evaluations: u64,
    generations: u32,
}

impl Problem<'_> {
    fn sites(&self, subset: &[usize], genes: &[f64; GENES]) -> Vec<Vec2> {
        let n = self.settings.sub_areas as f64;
        subset
            .iter()
            .enumerate()
            .map(|(k, &area)| {
                let t = (area as f64 + genes[2 * k]) / n;
                let lateral = (genes[2 * k + 1] - 0.5) * self.settings.width_m;
                self.region.point(t, lateral)
            })
            .collect()
    }

    fn evaluate(
        &self,
        tl: &mut Timeline,
        subset: &[usize],
        genes: &[f64; GENES],
        spacing: f64,
    ) -> (Individual, Vec<Vec2>, Manoeuvre, TimelineCheck) {
        let req = self.req;
        let sites = self.sites(subset, genes);
        let m = choose(&req.path, req.index, self.end, &sites);
        let check = tl.check(
            &req.anchors,
            &req.path,
            req.index,
            self.end,
            &m,
            &req.limits,
            spacing,
            req.verified_until,
        );
        let violation = check.violation + self.blind_edge(&sites);
        let fitness = if violation == 0.0 {
            tl.load(&req.anchors, &sites);
            (req.index..=self.end)
                .zip(&self.weights)
                .map(|(j, w)| tl.pdop_loaded(req.path[j], req.limits.planning_range_m()) * w)
                .sum()
        } else {
            f64::INFINITY
        };
        (
            Individual {
                genes: *genes,
                fitness,
                violation,
            },
            sites,
            m,
            check,
        )
    }

    /// Under the nearest 4, how far the sites sit inside half a tie margin of the blind
    /// radius ([`BLIND_PER_TIE`] tie margins) about a path point of the horizon, summed: the
    /// drop lands up to the hover's radius off its site, and across that edge the anchor
    /// gains or loses its bearing at the point (the plan verified on one side flies on the
    /// other). 0 when no site is that near the edge.
    fn blind_edge(&self, sites: &[Vec2]) -> f64 {
        let limits = &self.req.limits;
        if limits.selection != Selection::Nearest || limits.tie_margin_m <= 0.0 {
            return 0.0;
        }
        let blind = BLIND_PER_TIE * limits.tie_margin_m;
        let half = 0.5 * limits.tie_margin_m;
        let mut sum = 0.0;
        for s in sites {
            for q in &self.req.path[self.req.index + 1..=self.end] {
                let edge = ((s - q).norm() - blind).abs();
                if edge < half {
                    sum += half - edge;
                }
            }
        }
        sum
    }

    /// Whether no sampled point of sub-area `area` is within p* of the existing anchors.
    fn detached(&self, area: usize) -> bool {
        let n = self.settings.sub_areas as f64;
        let limit = self.req.limits.detour_limit();
        for a in 0..5 {
            for b in 0..5 {
                let t = (area as f64 + a as f64 / 4.0) / n;
                let lateral = (b as f64 / 4.0 - 0.5) * self.settings.width_m;
                let p = self.region.point(t, lateral);
                if self.req.limits.pdop(&self.req.anchors, p) <= limit {
                    return false;
                }
            }
        }
        true
    }

    fn run_ga(&self, subset: &[usize], stream: u64) -> RunResult {
        let s = self.settings;
        let dims = 2 * subset.len();
        let mut rng = ChaCha8Rng::seed_from_u64(self.req.seed);
        rng.set_stream(stream);
        let mut tl = Timeline::for_limits(&self.req.limits);
        tl.cache_base(
            &self.req.anchors,
            &self.req.path,
            self.req.index,
            self.end,
            self.req.limits.planning_range_m(),
        );
        // The search samples detours coarsely; the best few feasible candidates are then
        // verified at the fine spacing, in fitness order.
        let coarse = (4.0 * s.check_spacing_m).max(s.check_spacing_m);
        let mut evaluations = 0u64;
        let mut archive: Vec<(f64, [f64; GENES])> = Vec::new();
        let mut remember = |ind: &Individual| {
            if ind.feasible() && !archive.iter().any(|a| a.1 == ind.genes) {
                let pos = archive.partition_point(|a| a.0 <= ind.fitness);
                archive.insert(pos, (ind.fitness, ind.genes));
                archive.truncate(ARCHIVE);
            }
        };
        // Initial population: a few structured seeds (deep and mid-area, on and beside the
        // chord), the rest uniform.
        let mut pop: Vec<Individual> = Vec::with_capacity(s.population);
        let seeds = [
            (1.0, 0.5),
            (1.0, 0.25),
            (1.0, 0.75),
            (0.5, 0.5),
            (0.5, 0.1),
            (0.5, 0.9),
        ];
        for k in 0..s.population {
            let mut g = [0.0; GENES];
            for (d, gene) in g.iter_mut().enumerate().take(dims) {
                *gene = match seeds.get(k) {
                    Some(seed) if d % 2 == 0 => seed.0,
                    Some(seed) => seed.1,
                    None => rng.random::<f64>(),
                };
            }
            let (ind, ..) = self.evaluate(&mut tl, subset, &g, coarse);
            evaluations += 1;
            remember(&ind);
            pop.push(ind);
        }
        let mut generations = 0u32;
        let mut stall = 0usize;
        let mut best_key = population_best(&pop);
        for _ in 0..s.generations {
            generations += 1;
            let mut next: Vec<Individual> = Vec::with_capacity(s.population);
            // Elitism: the two best survive.
            let mut order: Vec<usize> = (0..pop.len()).collect();
            order.sort_by(|&a, &b| compare(&pop[a], &pop[b]));
            next.push(pop[order[0]]);
            next.push(pop[order[1]]);
            while next.len() < s.population {
                let p1 = tournament(&pop, &mut rng);
                let p2 = tournament(&pop, &mut rng);
                let (mut c1, mut c2) = (p1.genes, p2.genes);
                if rng.random::<f64>() < 0.9 {
                    sbx(&mut c1, &mut c2, dims, &mut rng);
                }
                mutate(&mut c1, dims, &mut rng);
                mutate(&mut c2, dims, &mut rng);
                for c in [c1, c2] {
                    if next.len() < s.population {
                        let (ind, ..) = self.evaluate(&mut tl, subset, &c, coarse);
                        evaluations += 1;
                        remember(&ind);
                        next.push(ind);
                    }
                }
            }
            pop = next;
            let key = population_best(&pop);
            let improved = match (best_key, key) {
                ((true, f0), (true, f1)) => f1 < f0 - 1e-9 * f0.abs(),
                ((false, _), (true, _)) => true,
                ((false, v0), (false, v1)) => v1 < v0 - 1e-9,
                _ => false,
            };
            if improved {
                stall = 0;
                best_key = key;
            } else {
                stall += 1;
            }
            // Stop early once the search stalls: sooner when feasible, later when not.
            let limit = if best_key.0 {
                s.stall_generations
            } else {
                2 * s.stall_generations
            };
            if stall >= limit {
                break;
            }
        }
        let mut best = None;
        for (_, genes) in &archive {
            let (ind, sites, m, c) = self.evaluate(&mut tl, subset, genes, s.check_spacing_m);
            evaluations += 1;
            if ind.feasible() {
                best = Some((ind.fitness, sites, m, c));
                break;
            }
        }
        RunResult {
            best,
            evaluations,
            generations,
        }
    }
}

/// (feasible, fitness or violation) of the population's best.
fn population_best(pop: &[Individual]) -> (bool, f64) {
    let b = pop
        .iter()
        .min_by(|a, b| compare(a, b))
        .expect("population is not empty");
    (
        b.feasible(),
        if b.feasible() { b.fitness } else { b.violation },
    )
}

fn compare(a: &Individual, b: &Individual) -> std::cmp::Ordering {
    if a.beats(b) {
        std::cmp::Ordering::Less
    } else if b.beats(a) {
        std::cmp::Ordering::Greater
    } else {
        std::cmp::Ordering::Equal
    }
}

fn tournament<'p>(pop: &'p [Individual], rng: &mut ChaCha8Rng) -> &'p Individual {
    let a = &pop[rng.random_range(0..pop.len())];
    let b = &pop[rng.random_range(0..pop.len())];
    if b.beats(a) { b } else { a }
}

/// Simulated binary crossover (distribution index 15) on genes in [0, 1].
fn sbx(c1: &mut [f64; GENES], c2: &mut [f64; GENES], dims: usize, rng: &mut ChaCha8Rng) {
    const ETA: f64 = 15.0;
    for d in 0..dims {
        if rng.random::<f64>() < 0.5 {
            let u: f64 = rng.random();
            let beta = if u <= 0.5 {
                (2.0 * u).powf(1.0 / (ETA + 1.0))
            } else {
                (1.0 / (2.0 * (1.0 - u))).powf(1.0 / (ETA + 1.0))
            };
            let (p1, p2) = (c1[d], c2[d]);
            c1[d] = (0.5 * ((1.0 + beta) * p1 + (1.0 - beta) * p2)).clamp(0.0, 1.0);
            c2[d] = (0.5 * ((1.0 - beta) * p1 + (1.0 + beta) * p2)).clamp(0.0, 1.0);
        }
    }
}

/// Polynomial mutation (distribution index 20), each gene with probability 1 / dims.
fn mutate(c: &mut [f64; GENES], dims: usize, rng: &mut ChaCha8Rng) {
    const ETA: f64 = 20.0;
    let p = 1.0 / dims as f64;
    for g in c.iter_mut().take(dims) {
        if rng.random::<f64>() < p {
            let u: f64 = rng.random();
            let delta = if u < 0.5 {
                (2.0 * u).powf(1.0 / (ETA + 1.0)) - 1.0
            } else {
                1.0 - (2.0 * (1.0 - u)).powf(1.0 / (ETA + 1.0))
            };
            *g = (*g + delta).clamp(0.0, 1.0);
        }
    }
}

/// Subsets of `0..n` with `m` elements, deepest first (sub-area n-1 before n-2 ...).
fn subsets(n: usize, m: usize) -> Vec<Vec<usize>> {
    let mut out = Vec::new();
    for mask in 0u32..(1 << n) {
        if mask.count_ones() as usize == m {
            out.push((0..n).filter(|k| mask & (1 << k) != 0).collect::<Vec<_>>());
        }
    }
    // Deepest first: compare the subsets from their deepest element down.
    out.sort_by(|a, b| b.iter().rev().cmp(a.iter().rev()));
    out
}

fn mask_of(subset: &[usize]) -> u64 {
    subset.iter().fold(0u64, |m, k| m | (1 << k))
}

/// Plan at `req.index`; see the module docs.
///
/// When no placement keeps the horizon within margin * p^m, the search is repeated with the
/// margin relaxed to p^m itself (the plan's stats say so) before the request is declared
/// infeasible: the margin is a reserve for drop offsets, and spending it is better than ending
/// the mission.
///
/// The horizon is halved only down to the first point above the limit: a shorter horizon is
/// already within it and would drop an anchor for nothing (under the nearest 4 an anchor more
/// can also make it worse). When no placement from here keeps that point within the limit and
/// the drone has path points left before it, the plan is deferred: the mission flies on and
/// asks again nearer it, where the sub-areas fall differently.
pub fn plan(req: &PlanRequest, settings: &GanpSettings) -> PlanOutcome {
    let mut stats = PlanStats::default();
    let Some(first) = first_violated(req, settings.horizon_points) else {
        return PlanOutcome::NotNeeded;
    };
    if req.budget == 0 {
        return PlanOutcome::Infeasible {
            reason: "no anchors left to drop".into(),
            stats,
        };
    }
    if let Some(p) = search(req, settings, first, 0, &mut stats) {
        return PlanOutcome::Plan(p);
    }
    if req.limits.margin < 1.0 {
        let mut relaxed = req.clone();
        relaxed.limits.margin = 1.0;
        if let Some(mut p) = search(&relaxed, settings, first, 32, &mut stats) {
            p.stats.margin_relaxed = true;
            return PlanOutcome::Plan(p);
        }
    }
    if first > req.index + DEFER_POINTS {
        return PlanOutcome::Deferred {
            reason: format!(
                "no placement of at most {} anchors from path point {} keeps q_{first} within {:.3}; planning again nearer it",
                settings.sub_areas.min(req.budget),
                req.index,
                req.limits.path_limit(),
            ),
            stats,
        };
    }
    PlanOutcome::Infeasible {
        reason: format!(
            "no placement of at most {} anchors keeps PDoP within {:.3} (nor within p^m {:.3}) from path point {}, down to a 2-point horizon",
            settings.sub_areas.min(req.budget),
            req.limits.path_limit(),
            req.limits.pdop_max,
            req.index
        ),
        stats,
    }
}

/// One search at `req.limits`, horizon r halved down to 2 points but never short of `first`
/// (the first point above the limit); GA streams are numbered from `first_attempt` so a
/// relaxed repeat draws fresh numbers.
fn search(
    req: &PlanRequest,
    settings: &GanpSettings,
    first: usize,
    first_attempt: u64,
    stats: &mut PlanStats,
) -> Option<Plan> {
    let last = req.path.len() - 1;
    let mut horizon = settings.horizon_points;
    let mut attempt = first_attempt;
    let shortest = 2.max(first.saturating_sub(req.index));
    while horizon >= shortest {
        let end = (req.index + horizon).min(last);
        if end <= req.index {
            break;
        }
        stats.horizon_points = end - req.index;
        let weights = (req.index..=end)
            .map(|j| (1.0 + (req.path[j] - req.path[req.index]).norm()).ln())
            .collect();
        let problem = Problem {
            req,
            settings,
            region: Region::new(&req.path, req.index, end),
            end,
            weights,
        };
        let n = settings.sub_areas.min(MAX_SUB_AREAS);
        let detached: Vec<bool> = (0..n).map(|a| problem.detached(a)).collect();
        for m in 1..=n.min(req.budget) {
            let candidates: Vec<Vec<usize>> = subsets(n, m)
                .into_iter()
                .filter(|s| !detached[s[0]])
                .collect();
            if candidates.is_empty() {
                continue;
            }
            let runs: Vec<RunResult> = candidates
                .par_iter()
                .map(|s| problem.run_ga(s, attempt * 64 + mask_of(s)))
                .collect();
            let mut chosen: Option<(f64, Manoeuvre, TimelineCheck)> = None;
            for r in runs {
                stats.evaluations += r.evaluations;
                stats.generations += r.generations;
                stats.ga_runs += 1;
                if let Some((f, _, man, chk)) = r.best {
                    if chosen.as_ref().is_none_or(|c| f < c.0) {
                        chosen = Some((f, man, chk));
                    }
                }
            }
            if let Some((fitness, manoeuvre, check)) = chosen {
                stats.fitness = fitness;
                return Some(Plan {
                    manoeuvre,
                    horizon_end: end,
                    predicted_max_pdop: check.max_pdop,
                    stats: stats.clone(),
                });
            }
        }
        horizon /= 2;
        attempt += 1;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::math::geometry::v2;

    /// A request at q_0 of `path` with 4 anchors on a 20 m square about the origin, 3 spares
    /// and the default settings.
    fn square_request(path: Vec<Vec2>) -> (GanpSettings, PlanRequest) {
        use crate::planner::{Limits, PlannerKind};
        let settings = GanpSettings::default();
        let anchors = vec![
            v2(-10.0, -10.0),
            v2(10.0, -10.0),
            v2(10.0, 10.0),
            v2(-10.0, 10.0),
        ];
        let req = PlanRequest {
            anchors,
            path: path.into(),
            index: 0,
            budget: 3,
            limits: Limits::new(1.5, 60.0, &settings),
            seed: 1,
            planner: PlannerKind::Ganp(settings),
            pattern_start: 0,
            verified_until: None,
        };
        (settings, req)
    }

    #[test]
    fn the_present_point_does_not_trigger_a_plan() {
        // q_0 out of range of every anchor (no fix there), the rest inside the square.
        let mut path: Vec<Vec2> = vec![v2(200.0, 0.0)];
        path.extend((0..10).map(|k| v2(k as f64 - 5.0, 0.0)));
        let (settings, mut req) = square_request(path.clone());
        assert!(!horizon_violated(&req, settings.horizon_points));
        assert_eq!(plan(&req, &settings), PlanOutcome::NotNeeded);
        // The same point one step ahead is judged.
        path.insert(0, v2(-6.0, 0.0));
        req.path = path.into();
        assert!(horizon_violated(&req, settings.horizon_points));
    }

    #[test]
    fn a_point_no_placement_from_here_can_fix_is_deferred_until_it_is_near() {
        // q_0..q_29 inside the square's reach, q_30 a kilometre off: 3 spares cannot put 4
        // anchors in range there, from anywhere.
        let mut path: Vec<Vec2> = (0..30).map(|k| v2(k as f64 * 0.2 - 3.0, 0.0)).collect();
        path.push(v2(1000.0, 0.0));
        let (settings, mut req) = square_request(path);
        match plan(&req, &settings) {
            PlanOutcome::Deferred { reason, .. } => {
                assert!(reason.contains("keeps q_30"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
        // Two points before it, there is nowhere left to defer to.
        req.index = 28;
        assert!(matches!(
            plan(&req, &settings),
            PlanOutcome::Infeasible { .. }
        ));
    }

    #[test]
    fn subsets_are_deepest_first() {
        assert_eq!(subsets(3, 1), vec![vec![2], vec![1], vec![0]]);
        assert_eq!(subsets(3, 2), vec![vec![1, 2], vec![0, 2], vec![0, 1]]);
        assert_eq!(subsets(4, 4).len(), 1);
        assert_eq!(subsets(4, 2).len(), 6);
    }
}
