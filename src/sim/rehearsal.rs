//! The rehearsal: before take-off, the whole mission flown in the kinematic simulator with its
//! ranges noise-free, once with lookahead and once with greedy; the one that spends fewer
//! anchors flies (greedy on a tie, or when lookahead does not complete and greedy does).
//!
//! Why: lookahead's two-drop search spends fewer anchors than greedy on most paths, by a
//! fifth to a third under the nearest 4, but it is a receding horizon, and on a path that
//! comes back past its earlier drops (the spiral) its choices can cost more than greedy's
//! over the whole mission. Which of the two a mission favours is a property of its path and
//! anchors, which the mission knows before take-off; the rehearsal measures it with the
//! planners themselves. Ties go to greedy: the same anchors foreseen with a planner about
//! five times cheaper per call.
//!
//! The rehearsal flies the mission's path, surveyed anchors, limits (the tag's selection and
//! the range margin included), acceptance radius and end action, with spares enough for any
//! need, so a run that would run out still says how many it needs: the flown planner's count
//! is the mission's forecast ([`crate::mission::Mission::rehearsed`] tells a shortfall before
//! the first plan). Deterministic: no noise, and both planners are.
//!
//! With `[lookahead] search_nodes` above 0 the rehearsal then searches, from greedy's first
//! planning request, for a sequence of fewer drops than both ([`crate::planner::fewest`],
//! `beam` sites per drop, at most that many rankings) and flies what it finds as a third run
//! with the [`crate::planner::scripted`] planner: if that run completes with fewer anchors
//! than both and no truth row above p^m, the mission flies it.

use super::{SimOptions, fly};
use crate::mission::scenario::Scenario;
use crate::mission::setup::mission_config;
use crate::mission::{MissionConfig, RehearsalRun};
use crate::planner::fewest::fewest;
use crate::planner::lookahead::LookaheadSettings;
use crate::planner::{PlanOutcome, PlanRequest, PlannerKind};
use std::time::Instant;

/// Spares the rehearsal carries beyond the mission's.
const EXTRA_SPARES: usize = 200;

/// What the rehearsal found and chose.
#[derive(Debug, Clone)]
pub struct Rehearsal {
    /// The planner the mission flies (its name, as in `--planner`).
    pub flown: &'static str,
    pub runs: Vec<RehearsalRun>,
    /// Wall-clock time of both runs, milliseconds.
    pub ms: f64,
}

/// If `cfg` flies lookahead with `rehearse` on, rehearse the mission and set `cfg.planner` to
/// the planner chosen (lookahead with `rehearse` off, or greedy with lookahead's greedy
/// settings). `s` gives the truth the runs fly against (its surveyed anchors, height, speed).
pub fn apply(s: &Scenario, cfg: &mut MissionConfig) -> Option<Rehearsal> {
    let PlannerKind::Lookahead(la) = &cfg.planner else {
        return None;
    };
    let la = *la;
    if !la.rehearse {
        return None;
    }
    let started = Instant::now();
    let look = PlannerKind::Lookahead(LookaheadSettings {
        rehearse: false,
        ..la
    });
    let greedy = PlannerKind::Greedy(la.greedy);
    let ((l, _, _), (g, _, first)) =
        rayon::join(|| run(s, cfg, look.clone()), || run(s, cfg, greedy.clone()));
    let greedy_flies = g.completed && (!l.completed || g.anchors <= l.anchors);
    let (mut flown, mut kind) = if greedy_flies {
        ("greedy", greedy)
    } else {
        ("lookahead", look)
    };
    let best = [&l, &g]
        .iter()
        .filter(|r| r.completed)
        .map(|r| r.anchors)
        .min();
    let mut runs = vec![l, g];
    // The search for fewer drops than both, and its sequence flown before it is trusted.
    if let (Some(best), Some(req), true) = (best, first, la.search_nodes > 0) {
        let plain = LookaheadSettings {
            rehearse: false,
            ..la
        };
        let found = fewest(
            &req,
            &plain,
            la.beam,
            best.saturating_sub(1),
            la.search_nodes,
        );
        if found.drops.is_some() {
            let scripted = PlannerKind::Scripted {
                settings: plain,
                surveyed: req.anchors.len(),
                script: found.sites.iter().map(|(p, _)| [p.x, p.y]).collect(),
            };
            let (r, violations, _) = run(s, cfg, scripted.clone());
            if r.completed && r.anchors < best && violations == 0 {
                (flown, kind) = ("scripted", scripted);
            }
            runs.push(r);
        }
    }
    cfg.planner = kind;
    Some(Rehearsal {
        flown,
        runs,
        ms: started.elapsed().as_secs_f64() * 1e3,
    })
}

/// One noise-free flight of `cfg`'s mission with `planner`: its run, its truth rows above
/// p^m, and its first planning request.
fn run(
    s: &Scenario,
    cfg: &MissionConfig,
    planner: PlannerKind,
) -> (RehearsalRun, usize, Option<PlanRequest>) {
    let name = planner.name().to_string();
    let mut quiet = s.clone();
    quiet.selection = cfg.limits.selection;
    let mut c = mission_config(&quiet, planner, cfg.seed, cfg.end_action.clone());
    c.waypoints = cfg.waypoints.clone();
    c.path_spacing_m = cfg.path_spacing_m;
    c.limits = cfg.limits;
    c.acceptance_radius_m = cfg.acceptance_radius_m;
    // Spares enough for any need, with addresses no anchor of the mission has.
    let taken: Vec<u16> = s
        .anchors
        .iter()
        .map(|a| a.id.0)
        .chain(c.spare_ids.iter().copied())
        .collect();
    let extra: Vec<u16> = (0xA000..=u16::MAX)
        .filter(|id| !taken.contains(id))
        .take(EXTRA_SPARES)
        .collect();
    c.spare_ids.extend(extra);
    let opts = SimOptions {
        noise_free: true,
        seed: cfg.seed,
        end_action: cfg.end_action.clone(),
        ..SimOptions::default()
    };
    let mut profile = Vec::new();
    let mut dropped = 0;
    // The path points are counted over the legs flown: a continued path's (the `continue`
    // end action) after the first path's, as the mission counts them.
    let mut leg: Option<std::sync::Arc<[crate::math::geometry::Vec2]>> = None;
    let mut offset = 0;
    let mut first = None;
    let mut on_plan = |req: &PlanRequest, out: &PlanOutcome| {
        match &leg {
            Some(p) if **p == *req.path => {}
            _ => {
                offset += leg.as_ref().map_or(0, |p| p.len());
                leg = Some(req.path.clone());
            }
        }
        if let PlanOutcome::Plan(p) = out {
            if first.is_none() {
                first = Some(req.clone());
            }
            dropped += p.manoeuvre.anchor_count();
            profile.push((offset + p.horizon_end, dropped));
        }
    };
    let r = fly(&quiet, c, &opts, 0.0, None, &mut on_plan, &mut |_| true);
    let run = RehearsalRun {
        planner: name,
        anchors: r.metrics.anchors_deployed,
        completed: r.metrics.completed,
        profile,
    };
    (run, r.metrics.violations, first)
}
