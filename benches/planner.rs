//! Planning speed: the slowest single call of each planner's mission over every scenario
//! (SITL and planning sets) under both selections, one whole mission's planning, and the
//! rehearsal before take-off (both noise-free flights) of every scenario.
//! Targets (README "Planners"): no single lookahead call over 50 ms under the nearest 4, the
//! daemon's selection; the 60 m corridor's whole GANP mission planned in < 0.3 s.

use criterion::{Criterion, criterion_group, criterion_main};
use ganpd::math::pdop::Selection;
use ganpd::mission::EndAction;
use ganpd::mission::scenario::Scenario;
use ganpd::mission::setup::{self, PlannerChoice};
use ganpd::planner::{self, PlanRequest};
use ganpd::sim::{SimOptions, rehearsal, simulate, simulate_with};
use std::hint::black_box;
use std::path::{Path, PathBuf};

fn files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut all = Vec::new();
    for dir in ["sitl/scenarios", "sitl/scenarios/planning"] {
        let mut v: Vec<PathBuf> = std::fs::read_dir(root.join(dir))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "toml"))
            .collect();
        v.sort();
        all.extend(v);
    }
    all
}

/// Every scenario, under the nearest 4 and under the best 4.
fn every_scenario_and_selection() -> Vec<Scenario> {
    let mut out = Vec::new();
    for f in files() {
        let base = Scenario::load(&f).unwrap();
        for sel in [Selection::Nearest, Selection::Best] {
            let mut s = base.clone();
            s.selection = sel;
            out.push(s);
        }
    }
    out
}

/// Every planning request a mission of `planner` over `s` makes.
fn requests(s: &Scenario, planner: PlannerChoice) -> Vec<PlanRequest> {
    let mut out = Vec::new();
    simulate_with(
        s,
        &SimOptions {
            planner,
            ..SimOptions::default()
        },
        &mut |r, _| out.push(r.clone()),
        &mut |_| true,
    );
    out
}

/// The slowest request, found by timing each once.
fn slowest(reqs: &[PlanRequest]) -> Option<PlanRequest> {
    reqs.iter()
        .max_by_key(|r| {
            let t = std::time::Instant::now();
            black_box(planner::plan(r));
            t.elapsed()
        })
        .cloned()
}

fn bench_calls(c: &mut Criterion) {
    let mut g = c.benchmark_group("slowest_call");
    g.sample_size(10);
    for mut s in every_scenario_and_selection() {
        // Lookahead's own calls: unrehearsed, or the spiral's would be greedy's.
        s.lookahead.rehearse = false;
        for p in [PlannerChoice::Lookahead, PlannerChoice::Greedy] {
            let Some(req) = slowest(&requests(&s, p)) else {
                continue;
            };
            g.bench_function(
                format!("{}/{}/{}", s.name, s.selection.name(), p.name()),
                |b| b.iter(|| planner::plan(black_box(&req))),
            );
        }
    }
    g.finish();
}

fn bench_mission(c: &mut Criterion) {
    let s = Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/scenarios/corridor-60m.toml"),
    )
    .unwrap();
    let reqs = requests(&s, PlannerChoice::Ganp);
    let mut g = c.benchmark_group("mission");
    g.sample_size(10);
    g.bench_function("corridor-60m_all_ganp_plans", |b| {
        b.iter(|| {
            for r in &reqs {
                black_box(planner::plan(r));
            }
        })
    });
    g.bench_function("corridor-60m_simulate", |b| {
        b.iter(|| simulate(black_box(&s), &SimOptions::default()))
    });
    g.finish();
}

fn bench_rehearsal(c: &mut Criterion) {
    let mut g = c.benchmark_group("rehearsal");
    g.sample_size(10);
    for s in every_scenario_and_selection() {
        let kind = setup::planner_for(&s, PlannerChoice::Lookahead);
        let cfg = setup::mission_config(&s, kind, 1, EndAction::Land);
        g.bench_function(format!("{}/{}", s.name, s.selection.name()), |b| {
            b.iter(|| {
                let mut c = cfg.clone();
                black_box(rehearsal::apply(&s, &mut c))
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_calls, bench_mission, bench_rehearsal);
criterion_main!(benches);
