//! `ganpd review` of a flight record longer than 10 minutes (target: under 2 s here): the
//! record of a SITL flight of the 300 m tunnel (about 800 s of mission, 30-odd anchors),
//! produced first (about 35 s at speedup 25).

use criterion::{Criterion, criterion_group, criterion_main};
use std::path::PathBuf;

fn record() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let scen = root.join("sitl/scenarios/tunnel-300m.toml");
    let dir = std::env::temp_dir().join(format!("ganpd-review-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let r = ganpd::sitl::run::run_sitl(&ganpd::sitl::run::SitlOptions {
        speedup: 25.0,
        ..ganpd::sitl::run::SitlOptions::new(
            ganpd::mission::scenario::Scenario::load(&scen).unwrap(),
            Some(scen),
            dir.clone(),
        )
    })
    .unwrap();
    let p = PathBuf::from(&r.daemon.flight_log);
    eprintln!(
        "record: {:.0} s of mission, {} anchors, {} bytes",
        r.sim.metrics.mission_time_s,
        r.sim.metrics.anchors_deployed,
        std::fs::metadata(&p).unwrap().len()
    );
    p
}

fn bench(c: &mut Criterion) {
    let p = record();
    let mut g = c.benchmark_group("review");
    g.sample_size(10);
    g.bench_function("tunnel_flight", |b| {
        b.iter(|| ganpd::tools::review::review(&p).unwrap().html.len())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
