//! `ganpd fewest`: how far the on-line planners are from the fewest drops a mission can
//! need, by the bounded exhaustive search of [`crate::planner::fewest`].
//!
//! Each scenario is flown noise-free with greedy and with the daemon's default (lookahead,
//! rehearsed); the search starts at greedy's first planning request and looks for a
//! sequence of drops that completes the path with no more than the fewer of the two counts.
//! Exhaustive, it gives the fewest drops within its model and branching: equal to the
//! planners' count, no planner that searches the same sites could spend fewer.

use crate::mission::scenario::Scenario;
use crate::mission::setup::{PlannerChoice, planner_for};
use crate::planner::fewest::{Fewest, fewest};
use crate::planner::{PlanOutcome, PlanRequest, PlannerKind};
use crate::sim::{SimOptions, planner_flown, simulate_kind, simulate_with};
use serde::Serialize;
use std::fmt::Write as _;
use std::time::Instant;

/// The search's bounds.
#[derive(Debug, Clone, Copy)]
pub struct FewestOptions {
    /// Sites tried at each drop (the best of each ranking).
    pub branch: usize,
    /// Rankings the search may make before it stops (then not exhaustive).
    pub max_nodes: u64,
    /// Sites of one ranking at least this far apart (None: the scenario's lookahead setting).
    pub separation_m: Option<f64>,
    pub seed: u64,
}

/// One scenario's study.
#[derive(Debug, Clone, Serialize)]
pub struct FewestRow {
    pub scenario: String,
    pub selection: crate::math::pdop::Selection,
    /// Noise-free anchors: greedy's, and the default planner's (with the rehearsal).
    pub greedy: usize,
    pub default: usize,
    /// The planner the rehearsal flew for the default.
    pub default_flown: String,
    /// The fewest drops the search found (None: none within the planners' count).
    pub fewest: Option<usize>,
    pub branch: usize,
    pub separation_m: f64,
    pub nodes: u64,
    pub exhaustive: bool,
    pub ms: f64,
    /// The sequence found, flown noise-free by the offline planner (each site dropped back
    /// and forth from its nearest path point): anchors dropped, truth rows above p^m,
    /// completed.
    pub flown: Option<(usize, usize, bool)>,
}

/// One noise-free flight with `choice`: its anchors, the planner flown, and its first
/// planning request.
fn flight(s: &Scenario, choice: PlannerChoice, seed: u64) -> (usize, String, Option<PlanRequest>) {
    let mut first = None;
    let opts = SimOptions {
        planner: choice,
        seed,
        noise_free: true,
        ..SimOptions::default()
    };
    let r = simulate_with(
        s,
        &opts,
        &mut |req, out| {
            if first.is_none() && matches!(out, PlanOutcome::Plan(_)) {
                first = Some(req.clone());
            }
        },
        &mut |_| true,
    );
    let flown = planner_flown(&r.planner, &r.events);
    let anchors = if r.metrics.completed {
        r.metrics.anchors_deployed
    } else {
        usize::MAX
    };
    (anchors, flown, first)
}

/// Study `s` (its selection as set).
pub fn study(s: &Scenario, o: &FewestOptions) -> FewestRow {
    let (greedy, _, first) = flight(s, PlannerChoice::Greedy, o.seed);
    let (default, default_flown, _) = flight(s, PlannerChoice::Lookahead, o.seed);
    let PlannerKind::Lookahead(mut la) = planner_for(s, PlannerChoice::Lookahead) else {
        unreachable!("lookahead's settings")
    };
    la.separation_m = o.separation_m.unwrap_or(la.separation_m);
    let bound = greedy.min(default).min(200);
    let started = Instant::now();
    let found = match &first {
        Some(req) => {
            let mut req = req.clone();
            req.budget = req.budget.max(bound);
            fewest(&req, &la, o.branch, bound, o.max_nodes)
        }
        None => Fewest {
            drops: Some(0),
            sites: Vec::new(),
            nodes: 0,
            exhaustive: true,
        },
    };
    let ms = started.elapsed().as_secs_f64() * 1e3;
    let flown = (!found.sites.is_empty()).then(|| {
        let sites = found.sites.iter().map(|(p, _)| [p.x, p.y]).collect();
        let junctions = found.sites.iter().map(|(_, j)| *j).collect();
        let opts = SimOptions {
            planner: PlannerChoice::Offline,
            seed: o.seed,
            noise_free: true,
            ..SimOptions::default()
        };
        let m = simulate_kind(s, PlannerKind::Offline { sites, junctions }, &opts).metrics;
        (m.anchors_deployed, m.violations, m.completed)
    });
    FewestRow {
        scenario: s.name.clone(),
        selection: s.selection,
        greedy,
        default,
        default_flown,
        fewest: found.drops,
        branch: o.branch,
        separation_m: la.separation_m,
        nodes: found.nodes,
        exhaustive: found.exhaustive,
        ms,
        flown,
    }
}

fn count(n: usize) -> String {
    if n == usize::MAX {
        "not completed".into()
    } else {
        n.to_string()
    }
}

/// The rows as Markdown, with the sums over the scenarios every column completes.
pub fn render(rows: &[FewestRow]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| scenario | selection | greedy | default (flown) | fewest found | branch, separation | nodes | exhaustive | search [s] | found, flown: anchors, rows > p^m |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} ({}) | {} | {}, {} m | {} | {} | {:.1} | {} |",
            r.scenario,
            r.selection.name(),
            count(r.greedy),
            count(r.default),
            r.default_flown,
            r.fewest
                .map_or("none within the planners' count".into(), |f| f.to_string()),
            r.branch,
            r.separation_m,
            r.nodes,
            if r.exhaustive { "yes" } else { "no (node cap)" },
            r.ms / 1e3,
            r.flown.map_or("-".into(), |(a, v, c)| format!(
                "{a}, {v}{}",
                if c { "" } else { ", not completed" }
            )),
        );
    }
    let all: Vec<&FewestRow> = rows
        .iter()
        .filter(|r| r.greedy != usize::MAX && r.default != usize::MAX && r.fewest.is_some())
        .collect();
    let sum = |f: &dyn Fn(&FewestRow) -> usize| all.iter().map(|r| f(r)).sum::<usize>();
    let (g, d, f) = (
        sum(&|r| r.greedy),
        sum(&|r| r.default),
        sum(&|r| r.fewest.unwrap_or(0)),
    );
    let _ = writeln!(
        out,
        "\nover the {} rows all complete: greedy {g}, default {d}, fewest found {f} ({:.3} x greedy)",
        all.len(),
        f as f64 / g.max(1) as f64
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::pdop::Selection;

    /// The star at p^m 2.0 under the best 4: greedy and the default spend 4 anchors; the
    /// search finds 3 (branch 6) and that sequence flies, noise-free, with every truth row
    /// within p^m. A search bounded below it finds nothing (exhaustive).
    #[test]
    fn the_star_needs_one_anchor_fewer_than_the_planners_and_that_sequence_flies() {
        let mut s = Scenario::load(std::path::Path::new(
            "sitl/scenarios/planning/star-pdop2.toml",
        ))
        .expect("the shipped star");
        s.selection = Selection::Best;
        let o = FewestOptions {
            branch: 6,
            max_nodes: 5_000,
            separation_m: None,
            seed: 1,
        };
        let row = study(&s, &o);
        assert_eq!((row.greedy, row.default), (4, 4));
        assert!(row.exhaustive);
        assert_eq!(row.fewest, Some(3));
        assert_eq!(row.flown, Some((3, 0, true)));
        // Nothing below 3 within the same model and branching.
        let (_, _, first) = flight(&s, PlannerChoice::Greedy, 1);
        let PlannerKind::Lookahead(la) = planner_for(&s, PlannerChoice::Lookahead) else {
            unreachable!()
        };
        let below = fewest(&first.expect("a first plan"), &la, 6, 2, 5_000);
        assert!(below.exhaustive);
        assert_eq!(below.drops, None);
        let table = render(&[row]);
        assert!(table.contains("fewest found 3 (0.750 x greedy)"), "{table}");
    }
}
