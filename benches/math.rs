//! Speed of the positioning mathematics: PDoP, the best subset, WLS, LM refinement and the
//! offset solvers. Targets (README): best subset over 20 in-range anchors < 20 us, WLS < 5 us.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use ganpd::math::geometry::{Vec2, v2};
use ganpd::math::multilateration::{RangeObs, RefineOptions, refine, wls};
use ganpd::math::offset::{LmOptions, OffsetObservation, estimate_offset_lm, estimate_offset_ls};
use ganpd::math::pdop::{best_subset, best_subset_brute_force, pdop};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

/// `n` anchors uniformly in a disc of radius 55 m around the origin (all within 60 m).
fn anchors(n: usize, seed: u64) -> Vec<Vec2> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let r = 55.0 * rng.random::<f64>().sqrt() + 1.0;
            let t = rng.random::<f64>() * std::f64::consts::TAU;
            v2(r * t.cos(), r * t.sin())
        })
        .collect()
}

fn bench_pdop(c: &mut Criterion) {
    let a = anchors(4, 1);
    c.bench_function("pdop/4", |b| {
        b.iter(|| pdop(black_box(&a), black_box(v2(0.3, 0.2))))
    });
    let mut g = c.benchmark_group("best_subset");
    for n in [4usize, 10, 20, 40] {
        // Average over several layouts: the branch-and-bound's speed depends on the layout.
        let layouts: Vec<Vec<Vec2>> = (0..16).map(|k| anchors(n, 100 + k)).collect();
        g.bench_with_input(BenchmarkId::from_parameter(n), &layouts, |b, layouts| {
            let mut k = 0;
            b.iter(|| {
                k = (k + 1) % layouts.len();
                best_subset(black_box(&layouts[k]), black_box(v2(0.1, -0.2)), 60.0)
            })
        });
    }
    g.finish();
    let a20 = anchors(20, 7);
    c.bench_function("best_subset_brute_force/20", |b| {
        b.iter(|| best_subset_brute_force(black_box(&a20), black_box(v2(0.1, -0.2)), 60.0))
    });
}

fn obs_for(a: &[Vec2], s: Vec2) -> Vec<RangeObs> {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    a.iter()
        .map(|q| RangeObs {
            anchor: *q,
            range_m: (s - q).norm() + 0.03 * (rng.random::<f64>() - 0.5),
            sigma_m: 0.03,
        })
        .collect()
}

fn bench_wls(c: &mut Criterion) {
    let s = v2(2.0, 1.0);
    for n in [4usize, 8] {
        let obs = obs_for(&anchors(n, 3), s);
        c.bench_function(&format!("wls/{n}"), |b| b.iter(|| wls(black_box(&obs))));
    }
    let obs = obs_for(&anchors(4, 3), s);
    let start = wls(&obs).unwrap().position;
    c.bench_function("wls_refine/4", |b| {
        b.iter(|| refine(black_box(&obs), black_box(start), RefineOptions::default()))
    });
}

fn bench_offset(c: &mut Criterion) {
    let truth = v2(20.0, 10.0);
    let est = truth + v2(0.06, -0.04);
    let obs: Vec<OffsetObservation> = [v2(12.0, 4.0), v2(18.0, 4.0), v2(24.0, 4.0)]
        .iter()
        .zip([0.01, -0.02, 0.015])
        .map(|(p, e)| OffsetObservation {
            position: *p,
            range_m: (p - truth).norm() + e,
            samples: 10,
        })
        .collect();
    c.bench_function("offset_ls/3", |b| {
        b.iter(|| estimate_offset_ls(black_box(est), black_box(&obs)))
    });
    c.bench_function("offset_lm/3", |b| {
        b.iter(|| estimate_offset_lm(black_box(est), black_box(&obs), &LmOptions::default()))
    });
}

criterion_group!(benches, bench_pdop, bench_wls, bench_offset);
criterion_main!(benches);
