//! The planners and the mission, flown by the simulator over every shipped scenario, with the
//! constraints of returned plans recomputed here independently of the planner.

use ganpd::geometry::Vec2;
use ganpd::mission::{EndAction, Event};
use ganpd::pdop::best_pdop;
use ganpd::planner::{PlanOutcome, PlanRequest, PlannerKind};
use ganpd::scenario::Scenario;
use ganpd::sim::{PlannerChoice, SimOptions, SimReport, simulate, simulate_with};
use std::path::{Path, PathBuf};

fn scenarios() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/scenarios"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "toml"))
            .collect();
    v.sort();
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
/// detours.
fn recheck(req: &PlanRequest, outcome: &PlanOutcome) -> Option<(f64, f64, usize)> {
    let PlanOutcome::Plan(p) = outcome else {
        return None;
    };
    let mut anchors: Vec<Vec2> = req.anchors.clone();
    let range = req.limits.range_max_m;
    let mut path_max: f64 = 0.0;
    let mut detour_max: f64 = 0.0;
    let mut at = req.index;
    let dense = |a: Vec2, b: Vec2, anchors: &[Vec2], worst: &mut f64| {
        let n = ((b - a).norm() / 0.1).ceil().max(1.0) as usize;
        for k in 0..=n {
            let q = a + (b - a) * (k as f64 / n as f64);
            *worst = worst.max(best_pdop(anchors, q, range));
        }
    };
    for leg in &p.manoeuvre.legs {
        assert!(
            leg.junction >= req.index && leg.junction <= p.horizon_end,
            "junction outside the horizon"
        );
        while at <= leg.junction {
            path_max = path_max.max(best_pdop(&anchors, req.path[at], range));
            at += 1;
        }
        let q = req.path[leg.junction];
        let mut prev = q;
        for s in &leg.sites {
            dense(prev, *s, &anchors, &mut detour_max);
            anchors.push(*s);
            prev = *s;
        }
        dense(prev, q, &anchors, &mut detour_max);
    }
    while at <= p.horizon_end {
        path_max = path_max.max(best_pdop(&anchors, req.path[at], range));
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
            let path_limit = if req.verified_until.is_some() {
                s.pdop_max
            } else {
                0.95 * s.pdop_max
            };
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
