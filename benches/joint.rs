//! The joint estimator's cost per epoch (issue 13's target: worst update < 5 ms on this
//! machine), and its map error with each way a drop estimate can enter it.
//!
//! A drone flies 300 m east along a gently winding line at 2 m/s with 10 Hz epochs, ranging to
//! its 4 nearest anchors (3 cm), dropping an anchor every 8 m, 2 m beside the path; every epoch
//! goes through `JointEstimator::update`, timed one by one. Two drop models:
//!
//! - `independent`: the map believes each drop at the truth plus an independent 5 cm error
//!   (the timed run, as before);
//! - `at the fix`: as in the daemon, the map believes it where the drone's own fix was (a
//!   weighted least squares against the map as it stands, the estimator's), so the drop
//!   estimate carries the map's error; the module lands with a 5 cm scatter.
//!
//! `cargo bench --bench joint`. Prints the median, p99 and worst update and the largest window,
//! then, over seeds 1-8, each drop prior's map RMS, far-end error and the far end's error over
//! the estimator's own sigma (1 for an honest covariance).

use ganpd::math::geometry::{Vec2, v2};
use ganpd::math::multilateration::{RangeObs, wls};
use ganpd::nav::joint::{AnchorInfo, DropPrior, JointEstimator, JointRange, JointSettings};
use nalgebra::Matrix2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::time::Instant;

struct Flight {
    times: Vec<f64>,
    largest: usize,
    rms: f64,
    far_error: f64,
    far_sigma: f64,
}

/// Id, believed position, covariance, and whether the drop estimate is independent of the map.
type Map = Vec<(u16, Vec2, Matrix2<f64>, bool)>;

/// The tag's fix from `ranges` against the map (surveyed truth, dropped estimates): the
/// weighted least squares the daemon's fusion starts from; `fallback` if it has none.
fn fix(fallback: Vec2, ranges: &[JointRange], at: impl Fn(u16) -> Vec2) -> Vec2 {
    let obs: Vec<RangeObs> = ranges
        .iter()
        .map(|r| RangeObs {
            anchor: at(r.id),
            range_m: r.range_m,
            sigma_m: r.sigma_m,
        })
        .collect();
    wls(&obs).map_or(fallback, |f| f.position)
}

fn fly(seed: u64, settings: JointSettings, at_fix: bool) -> Flight {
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
    let mut map: Map = Vec::new();
    let mut est = JointEstimator::new(settings);
    let (dt, speed) = (0.1, 2.0);
    let mut times = Vec::new();
    let mut largest = 0;
    let mut next_drop = 8.0;
    let mut id = 100u16;
    let mut x = 3.0;
    let mut t = 0.0;
    let mut last = v2(x, 3.0);
    while x < 300.0 {
        let p = v2(x, 3.0 + 2.0 * (x / 9.0).sin());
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
        let believed_at = |q: u16| {
            surveyed
                .iter()
                .find(|a| a.0 == q)
                .map(|a| a.1)
                .or_else(|| map.iter().find(|a| a.0 == q).map(|a| a.1))
                .expect("ranged anchors are in the map")
        };
        let f = if at_fix {
            fix(last, &ranges, believed_at)
        } else {
            p + v2(0.02, -0.01)
        };
        if x >= next_drop {
            let side = v2(0.0, if id % 2 == 0 { 2.0 } else { -2.0 });
            let scatter = v2(drop_err.sample(&mut rng), drop_err.sample(&mut rng));
            let (site, believed) = if at_fix {
                (p + side + scatter, f + side)
            } else {
                (p + side, p + side + scatter)
            };
            truth.push((id, site));
            map.push((id, believed, Matrix2::identity() * 0.0025, !at_fix));
            id += 1;
            next_drop += 8.0;
        }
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
                        independent: a.3,
                    })
                })
        };
        let t0 = Instant::now();
        let u = est.update(t, f, None, &ranges, info);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        largest = largest.max(est.unknowns());
        last = u.position;
        for e in u.active.iter().chain(&u.frozen) {
            if let Some(a) = map.iter_mut().find(|a| a.0 == e.id) {
                a.1 = e.position;
                a.2 = e.covariance;
                // Now the estimator's own estimate: handed back, it enters as it is.
                a.3 = true;
            }
        }
        t += dt;
        x += speed * dt;
    }
    let err = |id: u16, a: Vec2| (map.iter().find(|m| m.0 == id).unwrap().1 - a).norm();
    let err2: f64 = truth.iter().map(|(id, a)| err(*id, *a).powi(2)).sum();
    let (far_id, far) = *truth.last().unwrap();
    let far_cov = map.iter().find(|m| m.0 == far_id).unwrap().2;
    Flight {
        times,
        largest,
        rms: (err2 / truth.len() as f64).sqrt(),
        far_error: err(far_id, far),
        far_sigma: far_cov.symmetric_eigenvalues().max().sqrt(),
    }
}

fn main() {
    let seed = 1u64;
    let timed = fly(seed, JointSettings::default(), false);
    let mut sorted = timed.times.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
    println!(
        "joint estimator, seed {seed}: {} epochs, 37 dropped anchors; update median {:.3} ms, p99 {:.3} ms, worst {:.3} ms (target < 5 ms); largest window {} unknowns; map RMS {:.3} m (independent drop error 0.05 m per axis)",
        timed.times.len(),
        q(0.5),
        q(0.99),
        sorted.last().unwrap(),
        timed.largest,
        timed.rms
    );
    for at_fix in [false, true] {
        for prior in [DropPrior::Absolute, DropPrior::Tied, DropPrior::Auto] {
            let settings = JointSettings {
                drop_prior: prior,
                ..JointSettings::default()
            };
            let flights: Vec<Flight> = (1..=8).map(|s| fly(s, settings, at_fix)).collect();
            let med = |f: &dyn Fn(&Flight) -> f64| {
                let mut v: Vec<f64> = flights.iter().map(f).collect();
                v.sort_by(f64::total_cmp);
                (v[v.len() / 2], v[v.len() - 1])
            };
            let rms = med(&|f| f.rms);
            let far = med(&|f| f.far_error);
            let ratio = med(&|f| f.far_error / f.far_sigma);
            println!(
                "drops {:<11} prior {:<8}: map RMS median {:.3} (worst {:.3}) m, far end median {:.3} (worst {:.3}) m, far-end error / own sigma median {:.1} (worst {:.1}), seeds 1-8",
                if at_fix { "at the fix" } else { "independent" },
                format!("{prior:?}").to_lowercase(),
                rms.0,
                rms.1,
                far.0,
                far.1,
                ratio.0,
                ratio.1
            );
        }
    }
}
