//! The planners and the mission, flown by the simulator over every shipped scenario, with the
//! constraints of returned plans recomputed here independently of the planner.

use ganpd::math::geometry::Vec2;
use ganpd::math::pdop::selected_pdop;
use ganpd::mission::scenario::Scenario;
use ganpd::mission::setup::PlannerChoice;
use ganpd::mission::{EndAction, Event, RehearsalRun};
use ganpd::planner::{PlanOutcome, PlanRequest, PlannerKind};
use ganpd::sim::{SimOptions, SimReport, simulate, simulate_with};
use std::path::{Path, PathBuf};

/// The scenarios `dir` (under the repository) holds, sorted.
fn scenarios_in(dir: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(dir))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

/// The SITL scenarios.
fn scenarios() -> Vec<PathBuf> {
    scenarios_in("sitl/scenarios")
}

/// The SITL scenarios and the planning ones.
fn all_scenarios() -> Vec<PathBuf> {
    let mut v = scenarios();
    v.extend(scenarios_in("sitl/scenarios/planning"));
    v
}

fn load(name: &str) -> Scenario {
    Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("sitl/scenarios")
            .join(name),
    )
    .unwrap()
}

fn run(s: &Scenario, planner: PlannerChoice, seed: u64) -> SimReport {
    simulate(
        s,
        &SimOptions {
            planner,
            seed,
            ..SimOptions::default()
        },
    )
}

/// Recompute a plan's constraints without the planner's code: walk the flown timeline at
/// 0.1 m, anchors counted once dropped, and return the largest PDoP on path points and on
/// detours. q_i, where the drone is when it plans, is not judged: no placement changes it.
fn recheck(req: &PlanRequest, outcome: &PlanOutcome) -> Option<(f64, f64, usize)> {
    let PlanOutcome::Plan(p) = outcome else {
        return None;
    };
    let mut anchors: Vec<Vec2> = req.anchors.clone();
    let range = req.limits.range_max_m;
    let sel = req.limits.selection;
    let pdop = |anchors: &[Vec2], q: Vec2| selected_pdop(anchors, q, range, sel);
    let mut path_max: f64 = 0.0;
    let mut detour_max: f64 = 0.0;
    let mut at = req.index + 1;
    // A detour's first sample, its junction, is a path point and judged as one.
    let dense = |a: Vec2, b: Vec2, anchors: &[Vec2], worst: &mut f64, from_path: bool| {
        let n = ((b - a).norm() / 0.1).ceil().max(1.0) as usize;
        for k in usize::from(from_path)..=n {
            let q = a + (b - a) * (k as f64 / n as f64);
            *worst = worst.max(pdop(anchors, q));
        }
    };
    for leg in &p.manoeuvre.legs {
        assert!(
            leg.junction >= req.index && leg.junction <= p.horizon_end,
            "junction outside the horizon"
        );
        while at <= leg.junction {
            path_max = path_max.max(pdop(&anchors, req.path[at]));
            at += 1;
        }
        let q = req.path[leg.junction];
        let mut prev = q;
        for (j, s) in leg.sites.iter().enumerate() {
            dense(prev, *s, &anchors, &mut detour_max, j == 0);
            anchors.push(*s);
            prev = *s;
        }
        dense(prev, q, &anchors, &mut detour_max, false);
    }
    while at <= p.horizon_end {
        path_max = path_max.max(pdop(&anchors, req.path[at]));
        at += 1;
    }
    Some((path_max, detour_max, p.manoeuvre.anchor_count()))
}

#[test]
fn ganp_keeps_the_limit_on_every_scenario_and_beats_the_trivial_rule() {
    let files = scenarios();
    assert!(files.len() >= 6, "{files:?}");
    let mut trivial_violated_somewhere = false;
    for f in &files {
        let s = Scenario::load(f).unwrap();
        let mut plans = Vec::new();
        let g = simulate_with(
            &s,
            &SimOptions::default(),
            &mut |req, out| plans.push((req.clone(), out.clone())),
            &mut |_| true,
        );
        assert!(
            g.metrics.completed,
            "{}: GANP did not complete: {:?}",
            s.name, g.reason
        );
        assert_eq!(
            g.metrics.violations, 0,
            "{}: GANP rows above the limit",
            s.name
        );
        assert!(
            g.metrics.max_pdop <= s.pdop_max,
            "{}: {}",
            s.name,
            g.metrics.max_pdop
        );
        assert!(g.metrics.anchors_deployed <= s.spare_ids.len());
        assert!(!plans.is_empty(), "{}: no planning call", s.name);
        for (req, out) in &plans {
            let Some((path_max, detour_max, count)) = recheck(req, out) else {
                continue;
            };
            let GanpSettingsView { n } = view(&req.planner);
            assert!(
                count >= 1 && count <= n.min(req.budget),
                "{}: {count} anchors",
                s.name
            );
            // Path points are sampled exactly by the planner: held to the margin, or to p^m
            // where an earlier plan verified them.
            let path_limit = path_limit_of(req, out, &s);
            assert!(
                path_max <= path_limit + 1e-9,
                "{}: path PDoP {path_max} at q_{}",
                s.name,
                req.index
            );
            // Detours are sampled every 0.5 m by the planner and every 0.1 m here: between its
            // samples PDoP may rise a little over p* = 0.95 p^m, never over p^m.
            assert!(
                detour_max <= s.pdop_max,
                "{}: detour PDoP {detour_max} at q_{}",
                s.name,
                req.index
            );
        }
        let t = run(&s, PlannerChoice::Trivial, 1);
        assert!(
            g.metrics.anchors_deployed < t.metrics.anchors_deployed,
            "{}: GANP {} vs trivial {}",
            s.name,
            g.metrics.anchors_deployed,
            t.metrics.anchors_deployed
        );
        trivial_violated_somewhere |= t.metrics.violations > 0;
    }
    assert!(
        trivial_violated_somewhere,
        "the trivial rule kept the limit everywhere"
    );
}

/// The limit a plan's path points are held to: the margin, or p^m where an earlier plan
/// verified them or the plan relaxed the margin.
fn path_limit_of(req: &PlanRequest, out: &PlanOutcome, s: &Scenario) -> f64 {
    let relaxed = matches!(out, PlanOutcome::Plan(p) if p.stats.margin_relaxed);
    if req.verified_until.is_some() || relaxed {
        s.pdop_max
    } else {
        0.95 * s.pdop_max
    }
}

/// How far above p^m the re-check of a relieved plan's hover ring may find PDoP between the
/// planner's samples.
const RING_TOLERANCE: f64 = 0.005;

/// Fly `s` with `planner`, re-check every plan independently, and return the report.
fn flown_and_rechecked(s: &Scenario, planner: PlannerChoice) -> SimReport {
    let mut plans = Vec::new();
    let r = simulate_with(
        s,
        &SimOptions {
            planner,
            ..SimOptions::default()
        },
        &mut |req, out| plans.push((req.clone(), out.clone())),
        &mut |_| true,
    );
    let who = format!("{} {:?} {}", s.name, s.selection, planner.name());
    for (req, out) in &plans {
        let Some((path_max, detour_max, count)) = recheck(req, out) else {
            continue;
        };
        assert!(count >= 1 && count <= req.budget, "{who}: {count} anchors");
        let path_limit = path_limit_of(req, out, s);
        assert!(
            path_max <= path_limit + 1e-9,
            "{who}: path PDoP {path_max} at q_{}",
            req.index
        );
        assert!(
            detour_max <= s.pdop_max,
            "{who}: detour PDoP {detour_max} at q_{}",
            req.index
        );
        // A relieved plan's sites keep p^m wherever the drone may hover before the release,
        // re-checked at 32 points of the ring where the planner takes 8: between those PDoP
        // can rise by a few thousandths (1.5014 on rrt-random), hence the tolerance.
        if matches!(out, PlanOutcome::Plan(p) if p.stats.blind_relief) {
            let ring = worst_pdop_around_sites(req, out, req.limits.release_hold_m);
            assert!(
                ring <= s.pdop_max + RING_TOLERANCE,
                "{who}: PDoP {ring} within {} m of a site planned at q_{}",
                req.limits.release_hold_m,
                req.index
            );
        }
    }
    // The truth, every 0.2 m of flight (10 Hz at 2 m/s), under the selection flown.
    assert_eq!(r.metrics.violations, 0, "{who}: rows above p^m");
    r
}

/// GANP under the nearest 4 stopped on the spiral (q_54, 3 anchors: a site 1.2 m from the
/// path, the blind radius, landed on its other side) and ran out of anchors on the lawnmower
/// (halving its horizon into points already within the limit, it dropped anchors for
/// nothing). Both complete now, every plan re-checked.
#[test]
fn ganp_under_the_nearest_4_completes_the_spiral_and_the_lawnmower() {
    use ganpd::math::pdop::Selection;
    for name in ["spiral.toml", "lawnmower.toml"] {
        let mut s = load(name);
        s.selection = Selection::Nearest;
        let r = flown_and_rechecked(&s, PlannerChoice::Ganp);
        println!(
            "GANP nearest {}: {} anchors, {}",
            s.name,
            r.metrics.anchors_deployed,
            r.completion()
        );
        assert!(r.metrics.completed, "{}: {:?}", s.name, r.reason);
        assert!(
            r.metrics.anchors_deployed <= s.spare_ids.len(),
            "{}: {}",
            s.name,
            r.metrics.anchors_deployed
        );
    }
}

#[test]
fn lookahead_never_places_more_than_greedy_and_every_plan_rechecks() {
    use ganpd::math::pdop::Selection;
    let files = all_scenarios();
    assert!(files.len() >= 12, "{files:?}");
    for sel in [Selection::Nearest, Selection::Best] {
        let (mut sum_g, mut sum_l) = (0, 0);
        for f in &files {
            let mut s = Scenario::load(f).unwrap();
            s.selection = sel;
            let g = flown_and_rechecked(&s, PlannerChoice::Greedy);
            let l = flown_and_rechecked(&s, PlannerChoice::Lookahead);
            let (ng, nl) = (g.metrics.anchors_deployed, l.metrics.anchors_deployed);
            println!(
                "{:?} {:<20} greedy {ng:>3} ({}) lookahead {nl:>3} ({})",
                sel,
                s.name,
                g.completion(),
                l.completion()
            );
            assert!(
                l.metrics.completed || !g.metrics.completed,
                "{} {sel:?}: greedy completes, lookahead does not: {:?}",
                s.name,
                l.reason
            );
            if l.metrics.completed && g.metrics.completed {
                // Under both selections: the rehearsal flies greedy where lookahead would
                // spend more (README "Planners").
                assert!(nl <= ng, "{} {sel:?}: lookahead {nl} > greedy {ng}", s.name);
                sum_g += ng;
                sum_l += nl;
            }
        }
        println!("{sel:?}: summed over the completed missions, greedy {sum_g}, lookahead {sum_l}");
        if sel == Selection::Nearest {
            assert!(
                sum_l as f64 <= 0.9 * sum_g as f64,
                "nearest 4: lookahead {sum_l} vs greedy {sum_g}"
            );
        }
    }
}

/// The furthest path point the true trajectory came within 0.5 m of.
fn reached(r: &SimReport) -> usize {
    r.path
        .iter()
        .rposition(|q| {
            r.trajectory
                .iter()
                .any(|p| (p[1] - q[0]).hypot(p[2] - q[1]) <= 0.5)
        })
        .unwrap_or(0)
}

/// The blind relief (lookahead's default, `blind_relief = true, beam = 6`) flies the tight
/// tunnel (p^m 1.3, rho^m 40 m) to its end under the nearest 4, where the paper's detour rule
/// (lookahead without it, 2026-12-18's default) finds no placement from q_19 after 10
/// anchors; every plan re-checked, the hover ring included, 0 truth rows above p^m, and fewer
/// anchors than the greedy needed there (37).
#[test]
fn the_blind_relief_flies_the_tight_tunnel() {
    let f = all_scenarios()
        .into_iter()
        .find(|f| f.ends_with("tight-tunnel.toml"))
        .expect("tight-tunnel.toml");
    let mut s = Scenario::load(&f).unwrap();
    s.selection = ganpd::math::pdop::Selection::Nearest;
    let relieved = flown_and_rechecked(&s, PlannerChoice::Lookahead);
    s.lookahead.blind_relief = false;
    s.lookahead.beam = 10;
    let plain = flown_and_rechecked(&s, PlannerChoice::Lookahead);
    let (far, near) = (reached(&relieved), reached(&plain));
    println!(
        "tight tunnel, nearest 4: lookahead to q_{near} with {} ({}), with the relief to q_{far} with {} ({})",
        plain.metrics.anchors_deployed,
        plain.completion(),
        relieved.metrics.anchors_deployed,
        relieved.completion()
    );
    assert!(relieved.metrics.completed, "{:?}", relieved.reason);
    assert!(far >= near + 5, "the relief q_{far}, without q_{near}");
    assert_eq!(relieved.metrics.violations, 0);
    assert!(relieved.metrics.anchors_deployed < 37);
}

struct GanpSettingsView {
    n: usize,
}

fn view(p: &PlannerKind) -> GanpSettingsView {
    match p {
        PlannerKind::Ganp(g) => GanpSettingsView { n: g.sub_areas },
        _ => panic!("GANP expected"),
    }
}

#[test]
fn same_seed_same_flight_bit_for_bit() {
    let s = load("l-corridor.toml");
    let a = run(&s, PlannerChoice::Ganp, 9);
    let b = run(&s, PlannerChoice::Ganp, 9);
    assert_eq!(a.trajectory, b.trajectory);
    assert_eq!(
        serde_json::to_string(&a.anchors).unwrap(),
        serde_json::to_string(&b.anchors).unwrap()
    );
    assert_eq!(
        serde_json::to_string(&a.events).unwrap(),
        serde_json::to_string(&b.events).unwrap()
    );
    let c = run(&s, PlannerChoice::Ganp, 10);
    assert_ne!(a.trajectory, c.trajectory, "the seed changes nothing");
}

#[test]
fn trajectory_rows_follow_the_contract() {
    let s = load("corridor-60m.toml");
    let r = run(&s, PlannerChoice::Ganp, 1);
    assert!(r.trajectory.windows(2).all(|w| {
        let d = ((w[1][1] - w[0][1]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt();
        d <= 0.5 + 1e-9 && w[1][0] > w[0][0]
    }));
    let v: serde_json::Value = serde_json::to_value(&r).unwrap();
    for key in [
        "scenario",
        "planner",
        "seed",
        "anchors",
        "trajectory",
        "metrics",
    ] {
        assert!(v.get(key).is_some(), "{key}");
    }
    for key in [
        "anchors_deployed",
        "distance_m",
        "max_pdop",
        "violations",
        "planning_ms_total",
        "planning_ms_max",
        "completed",
    ] {
        assert!(v["metrics"].get(key).is_some(), "metrics.{key}");
    }
    let deployed: Vec<&serde_json::Value> = v["anchors"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["deployed"] == true)
        .collect();
    assert_eq!(deployed.len(), r.metrics.anchors_deployed);
    assert!(
        deployed
            .iter()
            .all(|a| a["x_est"].is_f64() && a["t"].is_f64())
    );
    // The distance is the length of the trajectory.
    let len: f64 = r
        .trajectory
        .windows(2)
        .map(|w| ((w[1][1] - w[0][1]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt())
        .sum();
    assert!(
        (len - r.metrics.distance_m).abs() < 1.0,
        "{len} vs {}",
        r.metrics.distance_m
    );
}

#[test]
fn a_budget_that_cannot_cover_the_path_ends_incomplete_with_a_reason() {
    let mut s = load("tunnel-300m.toml");
    s.spare_ids.truncate(3);
    let r = run(&s, PlannerChoice::Ganp, 1);
    assert!(!r.metrics.completed);
    assert!(r.metrics.anchors_deployed <= 3);
    let reason = r.reason.unwrap();
    assert!(reason.contains("anchor"), "{reason}");
    assert_eq!(
        r.metrics.violations, 0,
        "failing safe must not break the limit"
    );
}

/// The shortfall events of a flight.
fn shortfalls(r: &SimReport) -> Vec<(f64, usize, usize, usize)> {
    r.events
        .iter()
        .filter_map(|e| match e {
            Event::BudgetShortfall {
                t,
                needed,
                carried,
                left,
                ..
            } => Some((*t, *needed, *carried, *left)),
            _ => None,
        })
        .collect()
}

/// The flight's rehearsal: the planner it chose, and its runs.
fn rehearsal_of(r: &SimReport) -> Option<(&str, &[RehearsalRun])> {
    r.events.iter().find_map(|e| match e {
        Event::Rehearsed { flown, runs, .. } => Some((flown.as_str(), &runs[..])),
        _ => None,
    })
}

/// The anchors the rehearsal's run of the planner flown dropped.
fn rehearsed_need(r: &SimReport) -> Option<(String, usize, bool)> {
    let (flown, runs) = rehearsal_of(r)?;
    runs.iter()
        .find(|x| x.planner == flown)
        .map(|x| (flown.to_string(), x.anchors, x.completed))
}

#[test]
fn a_shortfall_is_told_at_the_first_plan_and_once() {
    // The 300 m tunnel needs about 28 anchors under the nearest 4. With the rehearsal (the
    // default) the forecast is its count, told before take-off; without it, the in-flight
    // bound (the best gain per anchor so far), told at the first plan.
    for rehearse in [true, false] {
        let mut s = load("tunnel-300m.toml");
        s.selection = ganpd::math::pdop::Selection::Nearest;
        s.lookahead.rehearse = rehearse;
        s.spare_ids.truncate(12);
        let r = run(&s, PlannerChoice::Lookahead, 1);
        let told = shortfalls(&r);
        assert_eq!(told.len(), 1, "rehearse {rehearse}: {told:?}");
        let (t, needed, carried, left) = told[0];
        assert_eq!(carried, 12);
        assert!(needed > 12, "{needed}");
        let first_plan = r
            .events
            .iter()
            .find_map(|e| match e {
                Event::PlanReady { t, .. } => Some(*t),
                _ => None,
            })
            .unwrap();
        assert!(t <= first_plan, "rehearse {rehearse}: told at {t} s");
        if rehearse {
            // Before any drop, with the rehearsal's own count.
            assert_eq!(left, 12);
            let (_, n, completed) = rehearsed_need(&r).unwrap();
            assert!(completed);
            assert_eq!(needed, n);
        } else {
            assert!(left >= 10, "told with {left} left");
            assert_eq!(t, first_plan);
            assert!(rehearsed_need(&r).is_none());
        }
    }
    // A budget that lasts is not warned about: the corridor, and the tunnel with its 40
    // spares, whose first drops (a baseline built off the 5 m surveyed square) gain 4 to 8 m
    // each where the later ones gain 12 (at the rate so far, 55 to 69 anchors were predicted
    // at the second to fourth plans). With the rehearsal, told at take-off with one spare
    // fewer than its own count.
    for name in ["corridor-60m.toml", "tunnel-300m.toml"] {
        for rehearse in [true, false] {
            let mut ok = load(name);
            ok.selection = ganpd::math::pdop::Selection::Nearest;
            ok.lookahead.rehearse = rehearse;
            let r = run(&ok, PlannerChoice::Lookahead, 1);
            println!(
                "{name}, rehearse {rehearse}: {} of {} spares dropped",
                r.metrics.anchors_deployed,
                ok.spare_ids.len()
            );
            assert!(r.metrics.completed, "{name}");
            assert!(
                shortfalls(&r).is_empty(),
                "{name}: a warning on a mission that had enough"
            );
            if let (true, Some((_, n, true))) = (rehearse, rehearsed_need(&r)) {
                let mut just = ok.clone();
                just.spare_ids.truncate(n);
                // Not told before take-off; the flight, with its noise, may still need one
                // more than the rehearsal, and the in-flight check then tells it.
                let r = run(&just, PlannerChoice::Lookahead, 1);
                assert!(
                    shortfalls(&r).iter().all(|s| s.0 > 0.0),
                    "{name} with {n} spares: {:?}",
                    shortfalls(&r)
                );
                let mut short = ok.clone();
                short.spare_ids.truncate(n - 1);
                let told = shortfalls(&run(&short, PlannerChoice::Lookahead, 1));
                assert_eq!(told.len(), 1, "{name} with {} spares", n - 1);
                assert_eq!((told[0].0, told[0].1), (0.0, n));
            }
        }
    }
}

/// The rehearsal flies greedy exactly where greedy's noise-free flight spends no more than
/// lookahead's (or lookahead's does not complete), and lookahead elsewhere; it is the same
/// whatever the ranging noise's seed, and `rehearse = false` flies lookahead unrehearsed.
#[test]
fn the_rehearsal_flies_the_planner_that_spends_fewer() {
    use ganpd::math::pdop::Selection;
    let mut flown = Vec::new();
    for f in all_scenarios() {
        let mut s = Scenario::load(&f).unwrap();
        s.selection = Selection::Nearest;
        let r = run(&s, PlannerChoice::Lookahead, 1);
        let Some((choice, runs)) = rehearsal_of(&r) else {
            panic!("{}: no rehearsal", s.name)
        };
        let [l, g] = runs else { panic!("{runs:?}") };
        assert_eq!(
            (l.planner.as_str(), g.planner.as_str()),
            ("lookahead", "greedy")
        );
        let greedy_flies = g.completed && (!l.completed || g.anchors <= l.anchors);
        println!(
            "{:<20} rehearsed lookahead {:>3} ({}), greedy {:>3} ({}): {choice}",
            s.name, l.anchors, l.completed, g.anchors, g.completed
        );
        assert_eq!(
            choice,
            if greedy_flies { "greedy" } else { "lookahead" },
            "{}",
            s.name
        );
        // The profile ends with the run's count.
        assert_eq!(l.profile.last().map(|p| p.1), Some(l.anchors), "{}", s.name);
        flown.push(choice.to_string());
        if s.name == "corridor-60m" {
            let again = run(&s, PlannerChoice::Lookahead, 7);
            assert_eq!(
                rehearsal_of(&again).map(|x| x.1),
                Some(runs),
                "the rehearsal depends on the noise seed"
            );
            let mut plain = s.clone();
            plain.lookahead.rehearse = false;
            let p = run(&plain, PlannerChoice::Lookahead, 1);
            assert!(rehearsal_of(&p).is_none());
        }
    }
    // Both planners fly somewhere: the choice is made per mission, not once for all.
    assert!(flown.iter().any(|c| c == "greedy"), "{flown:?}");
    assert!(flown.iter().any(|c| c == "lookahead"), "{flown:?}");
}

#[test]
fn a_lost_anchor_is_retried_once_then_replanned_with_the_next() {
    let s = load("corridor-60m.toml");
    let mut calls = 0;
    let mut plans = 0;
    let r = simulate_with(
        &s,
        &SimOptions::default(),
        &mut |_, _| plans += 1,
        // The first anchor's release fails twice: it is lost.
        &mut |id| {
            calls += 1;
            !(id == 0xD001 && calls <= 2)
        },
    );
    assert!(r.metrics.completed, "{:?}", r.reason);
    assert_eq!(r.metrics.violations, 0);
    let retries = r
        .events
        .iter()
        .filter(|e| matches!(e, Event::DropRetry { .. }))
        .count();
    let lost = r
        .events
        .iter()
        .filter(|e| matches!(e, Event::DropLost { .. }))
        .count();
    assert_eq!((retries, lost), (1, 1));
    assert!(
        r.anchors.iter().all(|a| a.id != "D001"),
        "the lost anchor is not on the map"
    );
    let normal = run(&s, PlannerChoice::Ganp, 1);
    assert!(
        plans > normal.metrics.planning_calls,
        "no replanning after the loss"
    );
}

#[test]
fn end_actions() {
    let s = load("corridor-60m.toml");
    let r = simulate(
        &s,
        &SimOptions {
            end_action: EndAction::ReturnToStart,
            ..SimOptions::default()
        },
    );
    assert!(r.metrics.completed);
    let last = r.trajectory.last().unwrap();
    assert!(
        (last[1] - 2.5).abs() < 0.5 && (last[2] - 2.5).abs() < 0.5,
        "{last:?}"
    );
    assert_eq!(r.metrics.violations, 0);
    let r = simulate(
        &s,
        &SimOptions {
            end_action: EndAction::Continue {
                path: vec![[62.5, 22.5]],
            },
            ..SimOptions::default()
        },
    );
    assert!(r.metrics.completed, "{:?}", r.reason);
    let last = r.trajectory.last().unwrap();
    assert!(
        (last[1] - 62.5).abs() < 0.5 && (last[2] - 22.5).abs() < 0.5,
        "{last:?}"
    );
    assert_eq!(r.metrics.violations, 0);
}

#[test]
fn a_continued_path_keeps_the_rehearsals_forecast() {
    // The rehearsal flies the end action too: with `continue`, its profile runs on over the
    // second path (its path points counted after the first path's), and the budget check on
    // that path reads the profile there, not at the first path's point of the same index
    // (which would count the anchors of the whole second path as still to come).
    let mut s = load("corridor-60m.toml");
    s.selection = ganpd::math::pdop::Selection::Nearest;
    let opts = |spares: usize| {
        let mut s = s.clone();
        s.spare_ids = (0xD001..)
            .take(spares)
            .map(ganpd::addr::ShortAddr)
            .collect();
        (
            s,
            SimOptions {
                noise_free: true,
                planner: PlannerChoice::Lookahead,
                end_action: EndAction::Continue {
                    path: vec![[62.5, 62.5]],
                },
                ..SimOptions::default()
            },
        )
    };
    let (all, o) = opts(60);
    let r = simulate(&all, &o);
    assert!(r.metrics.completed, "{:?}", r.reason);
    let (flown, runs) = rehearsal_of(&r).unwrap();
    let run = runs.iter().find(|x| x.planner == flown).unwrap();
    assert!(run.completed);
    let n = run.anchors;
    let first_leg = r.path.len();
    println!(
        "corridor and its continuation: rehearsed {flown} {n}, flown {}, profile {:?}",
        r.metrics.anchors_deployed, run.profile
    );
    assert!(
        run.profile.windows(2).all(|w| w[0].0 <= w[1].0),
        "{:?}",
        run.profile
    );
    assert!(
        run.profile.last().unwrap().0 >= first_leg,
        "the profile stops on the first path ({first_leg} points): {:?}",
        run.profile
    );
    assert_eq!(r.metrics.anchors_deployed, n, "noise-free, as rehearsed");
    // Exactly enough: nothing told, on either path.
    let (just, o) = opts(n);
    let r = simulate(&just, &o);
    assert!(r.metrics.completed, "{:?}", r.reason);
    assert_eq!(shortfalls(&r), vec![], "with {n} spares");
    // One fewer: told before take-off, once.
    let (short, o) = opts(n - 1);
    let told = shortfalls(&simulate(&short, &o));
    assert_eq!(told.len(), 1, "{told:?}");
    assert_eq!((told[0].0, told[0].1), (0.0, n));
}

#[test]
fn offline_yardstick_keeps_the_limit() {
    for name in ["corridor-60m.toml", "lawnmower.toml"] {
        let s = load(name);
        let r = run(&s, PlannerChoice::Offline, 1);
        assert!(r.metrics.completed, "{name}: {:?}", r.reason);
        assert_eq!(r.metrics.violations, 0, "{name}");
        assert!(r.metrics.anchors_deployed > 0);
    }
}

#[test]
fn offsets_of_dropped_anchors_are_corrected_and_improve_the_map() {
    let s = load("lawnmower.toml");
    let r = run(&s, PlannerChoice::Ganp, 3);
    assert!(
        r.metrics.offsets_corrected >= r.metrics.anchors_deployed / 2,
        "{:?}",
        r.metrics
    );
    for a in r.anchors.iter().filter(|a| a.x_corr.is_some()) {
        let est = ((a.x_est.unwrap() - a.x).powi(2) + (a.y_est.unwrap() - a.y).powi(2)).sqrt();
        let corr = ((a.x_corr.unwrap() - a.x).powi(2) + (a.y_corr.unwrap() - a.y).powi(2)).sqrt();
        // A correction never makes an anchor grossly worse than its drop estimate.
        assert!(
            corr < est + 0.15,
            "{}: drop error {est:.3}, after correction {corr:.3}",
            a.id
        );
    }
}

/// A request flown in SITL (the CI run that failed on 2026-12-12): after a drop 0.29 m from
/// its planned site, the replan at the junction q_781 found every candidate infeasible,
/// because q_781 itself, where the drone stood, was at nearest-4 PDoP 2.04. The record's
/// requests replay: the one before gives exactly what was flown, the failed one now plans.
#[test]
fn the_flown_replan_after_a_drop_does_not_judge_where_the_drone_is() {
    let log =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spiral-replan-after-drop.jsonl");
    let recs = ganpd::tools::replan::read(&log).unwrap();
    assert_eq!(recs.iter().map(|r| r.id).collect::<Vec<_>>(), [27, 28]);
    let before = ganpd::tools::replan::replay(&recs[0], &Default::default());
    assert_eq!(before.same, Some(true), "{:?}", before.outcome);
    let req = &recs[1].request;
    let here = selected_pdop(
        &req.anchors,
        req.path[req.index],
        req.limits.range_max_m,
        req.limits.selection,
    );
    assert!(here > req.limits.pdop_max, "q_781 at {here}");
    let after = ganpd::tools::replan::replay(&recs[1], &Default::default());
    assert_eq!(after.same, Some(false));
    let PlanOutcome::Plan(p) = &after.outcome else {
        panic!("{:?}", after.outcome)
    };
    assert!(!p.stats.margin_relaxed);
    let (path_max, detour_max, count) = recheck(req, &after.outcome).unwrap();
    assert_eq!(count, 1);
    // Up to q_799 an earlier plan verified the points (p^m); beyond, the margin.
    assert!(path_max <= req.limits.pdop_max, "{path_max}");
    assert!(detour_max <= req.limits.pdop_max, "{detour_max}");
    assert!(p.predicted_max_pdop <= req.limits.pdop_max);
    // The detail view flags q_781 and shows the plan.
    let text = ganpd::tools::replan::detail(&after);
    assert!(
        text.contains("q_781") && text.contains("2.036 ") && text.contains("*"),
        "{text}"
    );
}

/// When no placement keeps the horizon within margin * p^m, the planner tries p^m itself and
/// says so, rather than ending the mission.
#[test]
fn the_margin_is_relaxed_to_p_m_only_when_it_cannot_be_met() {
    let s = load("corridor-60m.toml");
    let mut first: Option<PlanRequest> = None;
    simulate_with(
        &s,
        &SimOptions::default(),
        &mut |req, _| {
            first.get_or_insert_with(|| req.clone());
        },
        &mut |_| true,
    );
    let mut req = first.expect("the corridor needs a plan");
    let normal = ganpd::planner::plan(&req);
    let PlanOutcome::Plan(p) = &normal else {
        panic!("{normal:?}")
    };
    assert!(!p.stats.margin_relaxed);
    // A 2-D PDoP is never below 1 (four anchors at right angles), so a margin of 0.66 (limit
    // 0.99) cannot be met anywhere.
    req.limits.margin = 0.66;
    let relaxed = ganpd::planner::plan(&req);
    let PlanOutcome::Plan(p) = &relaxed else {
        panic!("{relaxed:?}")
    };
    assert!(p.stats.margin_relaxed);
    assert!(
        relaxed.label().ends_with("(margin relaxed to p^m)"),
        "{}",
        relaxed.label()
    );
    let (path_max, detour_max, _) = recheck(&req, &relaxed).unwrap();
    assert!(path_max <= s.pdop_max && path_max > 0.99, "{path_max}");
    assert!(detour_max <= s.pdop_max, "{detour_max}");
    // With no anchor to drop it is infeasible, and the reason names both limits.
    req.budget = 0;
    assert!(matches!(
        ganpd::planner::plan(&req),
        PlanOutcome::Infeasible { .. }
    ));
}

/// The worst PDoP (at rho^m itself, the anchors before the drop) on a ring of `radius` around
/// every site of a plan: where a hover off the site, within the acceptance radius and the
/// fix noise, can put the drone before the release.
fn worst_pdop_around_sites(req: &PlanRequest, outcome: &PlanOutcome, radius: f64) -> f64 {
    let PlanOutcome::Plan(p) = outcome else {
        panic!("{outcome:?}")
    };
    let mut anchors = req.anchors.clone();
    let mut worst: f64 = 0.0;
    for site in p.manoeuvre.sites() {
        for k in 0..32 {
            let a = k as f64 * std::f64::consts::TAU / 32.0;
            let q = site + Vec2::new(a.cos(), a.sin()) * radius;
            worst = worst.max(selected_pdop(
                &anchors,
                q,
                req.limits.range_max_m,
                req.limits.selection,
            ));
        }
        anchors.push(site);
    }
    worst
}

/// Requests flown in SITL (the tunnel run of CI that failed on 2026-12-12): GANP pushed each
/// site as deep as the map allowed, so the 4th anchor sat 2 cm inside rho^m (request 23), and
/// the drone hovering 0.5 m off the site ranged to 3 anchors, then held, then landed. With the
/// daemon's range margin every site keeps 4 anchors anywhere within 0.5 m of it.
#[test]
fn a_range_margin_keeps_four_anchors_around_the_flown_drop_sites() {
    let log =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/tunnel-sites-at-range-limit.jsonl");
    let recs = ganpd::tools::replan::read(&log).unwrap();
    assert_eq!(recs.iter().map(|r| r.id).collect::<Vec<_>>(), [20, 23]);
    let mut flown_worst: f64 = 0.0;
    for rec in &recs {
        let req = &rec.request;
        assert_eq!(req.limits.range_margin_m, 0.0, "recorded before the margin");
        let flown = ganpd::tools::replan::replay(rec, &Default::default());
        assert_eq!(flown.same, Some(true), "{:?}", flown.outcome);
        flown_worst = flown_worst.max(worst_pdop_around_sites(req, &flown.outcome, 0.5));
        let what_if = ganpd::tools::replan::WhatIf {
            range_margin_m: Some(1.0),
            ..Default::default()
        };
        let margined = ganpd::tools::replan::replay(rec, &what_if);
        let PlanOutcome::Plan(p) = &margined.outcome else {
            panic!("{:?}", margined.outcome)
        };
        assert_eq!(
            p.manoeuvre.anchor_count(),
            ganpd::tools::replan::sites(&flown.outcome).len(),
            "request {}: the margin costs no anchor here",
            rec.id
        );
        let around = worst_pdop_around_sites(req, &margined.outcome, 0.5);
        assert!(
            around <= req.limits.detour_limit(),
            "request {}: PDoP {around} within 0.5 m of a site",
            rec.id
        );
        let (path_max, detour_max, _) = recheck(req, &margined.outcome).unwrap();
        assert!(path_max <= req.limits.pdop_max, "{path_max}");
        assert!(detour_max <= req.limits.detour_limit(), "{detour_max}");
    }
    // What was flown lost the 4th anchor within 0.5 m of a site (no PDoP: 99).
    assert!(flown_worst > 50.0, "{flown_worst}");
}

/// With `[lookahead] search_nodes` the rehearsal also searches for fewer drops than both
/// planners and flies the sequence it finds (`scripted`) when that flies noise-free with
/// fewer anchors and no truth row above p^m. The star at p^m 2.0 under the best 4: greedy
/// and lookahead 4, the script 3; flown with noise on two seeds, every plan re-checked, 3
/// anchors and 0 truth rows. Without the search (the default) nothing changes.
#[test]
fn the_rehearsals_search_flies_the_star_with_one_anchor_fewer() {
    use ganpd::math::pdop::Selection;
    let mut s = load("planning/star-pdop2.toml");
    s.selection = Selection::Best;
    let plain = flown_and_rechecked(&s, PlannerChoice::Lookahead);
    assert_eq!(plain.metrics.anchors_deployed, 4);
    let (choice, runs) = rehearsal_of(&plain).expect("rehearsed");
    assert_eq!((choice, runs.len()), ("greedy", 2));
    s.lookahead.search_nodes = 1000;
    let r = flown_and_rechecked(&s, PlannerChoice::Lookahead);
    let (choice, runs) = rehearsal_of(&r).expect("rehearsed");
    let counts: Vec<(&str, usize)> = runs
        .iter()
        .map(|r| (r.planner.as_str(), r.anchors))
        .collect();
    println!("star, best 4, search on: {choice} flown; rehearsed {counts:?}");
    assert_eq!(choice, "scripted");
    assert_eq!(counts, [("lookahead", 4), ("greedy", 4), ("scripted", 3)]);
    assert_eq!(r.metrics.anchors_deployed, 3);
    assert!(r.metrics.completed);
    let other = simulate(
        &s,
        &SimOptions {
            planner: PlannerChoice::Lookahead,
            seed: 5,
            ..SimOptions::default()
        },
    );
    assert_eq!(
        (other.metrics.anchors_deployed, other.metrics.violations),
        (3, 0)
    );
}
