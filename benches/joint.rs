//! The joint estimator's cost per epoch (issue 13's target: worst update < 5 ms on this
//! machine). A drone flies 300 m east along a gently winding line at 2 m/s with 10 Hz epochs,
//! ranging to its 4 nearest anchors (3 cm), dropping an anchor every 8 m beside the path; every
//! epoch goes through `JointEstimator::update`, timed one by one.
//!
//! `cargo bench --bench joint`. Prints the median, p99 and worst update and the largest window.

use ganpd::math::geometry::{Vec2, v2};
use ganpd::nav::joint::{AnchorInfo, JointEstimator, JointRange, JointSettings};
use nalgebra::Matrix2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::time::Instant;

fn main() {
    let seed = 1u64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 0.03).unwrap();
    let drop_err = Normal::new(0.0, 0.05).unwrap();
    let surveyed: Vec<(u16, Vec2)> = vec![
        (1, v2(0.0, 0.0)),
        (2, v2(0.0, 6.0)),
        (3, v2(6.0, 0.0)),
        (4, v2(6.0, 6.0)),
    ];
    let mut truth: Vec<(u16, Vec2)> = Vec::new();
    let mut map: Vec<(u16, Vec2, Matrix2<f64>)> = Vec::new();
    let mut est = JointEstimator::new(JointSettings::default());
    let (dt, speed) = (0.1, 2.0);
    let mut times = Vec::new();
    let mut largest = 0;
    let mut next_drop = 8.0;
    let mut id = 100u16;
    let mut x = 3.0;
    let mut t = 0.0;
    while x < 300.0 {
        let p = v2(x, 3.0 + 2.0 * (x / 9.0).sin());
        if x >= next_drop {
            let site = p + v2(0.0, if id % 2 == 0 { 2.0 } else { -2.0 });
            truth.push((id, site));
            let believed = site + v2(drop_err.sample(&mut rng), drop_err.sample(&mut rng));
            map.push((id, believed, Matrix2::identity() * 0.0025));
            id += 1;
            next_drop += 8.0;
        }
        let mut all: Vec<(u16, Vec2)> = surveyed.iter().chain(&truth).copied().collect();
        all.sort_by(|a, b| (a.1 - p).norm().total_cmp(&(b.1 - p).norm()));
        let ranges: Vec<JointRange> = all
            .iter()
            .take(4)
            .filter(|(_, a)| (a - p).norm() <= 60.0)
            .map(|(id, a)| JointRange {
                id: *id,
                range_m: (a - p).norm() + noise.sample(&mut rng),
                sigma_m: 0.03,
            })
            .collect();
        let m = &map;
        let info = |q: u16| {
            surveyed
                .iter()
                .find(|a| a.0 == q)
                .map(|a| AnchorInfo::Surveyed(a.1))
                .or_else(|| {
                    m.iter().find(|a| a.0 == q).map(|a| AnchorInfo::Dropped {
                        position: a.1,
                        covariance: a.2,
                    })
                })
        };
        let t0 = Instant::now();
        let u = est.update(t, p + v2(0.02, -0.01), None, &ranges, info);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        largest = largest.max(est.unknowns());
        for e in u.active.iter().chain(&u.frozen) {
            if let Some(a) = map.iter_mut().find(|a| a.0 == e.id) {
                a.1 = e.position;
                a.2 = e.covariance;
            }
        }
        t += dt;
        x += speed * dt;
    }
    let err2: f64 = truth
        .iter()
        .map(|(id, a)| (map.iter().find(|m| m.0 == *id).unwrap().1 - a).norm_squared())
        .sum();
    let rms = (err2 / truth.len() as f64).sqrt();
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
    println!(
        "joint estimator, seed {seed}: {} epochs, {} dropped anchors; update median {:.3} ms, p99 {:.3} ms, worst {:.3} ms (target < 5 ms); largest window {} unknowns; map RMS {:.3} m (drop error 0.05 m per axis)",
        times.len(),
        truth.len(),
        q(0.5),
        q(0.99),
        sorted.last().unwrap(),
        largest,
        rms
    );
}
