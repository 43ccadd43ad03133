//! Planning speed: single GANP calls captured from real missions, and a whole mission.
//! Targets (README): the 60 m corridor's whole mission planned in < 0.3 s, no single call
//! over 50 ms on the shipped scenarios.

use criterion::{Criterion, criterion_group, criterion_main};
use ganpd::mission::scenario::Scenario;
use ganpd::planner::{self, PlanRequest};
use ganpd::sim::{SimOptions, simulate, simulate_with};
use std::hint::black_box;
use std::path::Path;

fn load(name: &str) -> Scenario {
    Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("sitl/scenarios")
            .join(name),
    )
    .unwrap()
}

/// Every planning request a GANP mission over `name` makes.
fn requests(name: &str) -> Vec<PlanRequest> {
    let s = load(name);
    let mut out = Vec::new();
    simulate_with(
        &s,
        &SimOptions::default(),
        &mut |r, _| out.push(r.clone()),
        &mut |_| true,
    );
    out
}

fn bench_calls(c: &mut Criterion) {
    let mut g = c.benchmark_group("ganp_call");
    g.sample_size(20);
    for name in ["corridor-60m.toml", "spiral.toml", "tunnel-300m.toml"] {
        let reqs = requests(name);
        // The slowest call of the mission, found by timing each once.
        let slowest = reqs
            .iter()
            .max_by_key(|r| {
                let t = std::time::Instant::now();
                black_box(planner::plan(r));
                t.elapsed()
            })
            .expect("the mission plans")
            .clone();
        g.bench_function(format!("{}_slowest", name.trim_end_matches(".toml")), |b| {
            b.iter(|| planner::plan(black_box(&slowest)))
        });
        g.bench_function(format!("{}_first", name.trim_end_matches(".toml")), |b| {
            b.iter(|| planner::plan(black_box(&reqs[0])))
        });
    }
    g.finish();
}

fn bench_mission(c: &mut Criterion) {
    let s = load("corridor-60m.toml");
    let reqs = requests("corridor-60m.toml");
    let mut g = c.benchmark_group("mission");
    g.sample_size(10);
    g.bench_function("corridor-60m_all_plans", |b| {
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

criterion_group!(benches, bench_calls, bench_mission);
criterion_main!(benches);
