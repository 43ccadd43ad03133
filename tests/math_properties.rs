//! Property tests of the positioning mathematics against independent oracles.

use ganpd::math::geometry::{Vec2, v2};
use ganpd::math::multilateration::{RangeObs, RefineOptions, refine, wls};
use ganpd::math::offset::{LmOptions, OffsetObservation, estimate_offset_lm, estimate_offset_ls};
use ganpd::math::pdop::{
    best_subset, best_subset_brute_force, pdop, pdop_closed_form, pdop_lower_bound,
};
use nalgebra::Matrix2;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// det / (trace/2)^2 of the anchors' scatter matrix: 0 when they are collinear.
fn scatter_conditioning(a: &[Vec2]) -> f64 {
    let c = a.iter().fold(Vec2::zeros(), |s, p| s + p) / a.len() as f64;
    let m = a
        .iter()
        .fold(Matrix2::zeros(), |m, p| m + (p - c) * (p - c).transpose());
    m.determinant() / (0.25 * m.trace() * m.trace())
}

fn point(r: f64) -> impl Strategy<Value = Vec2> {
    (-r..r, -r..r).prop_map(|(x, y)| v2(x, y))
}

fn anchors(min: usize, max: usize, r: f64) -> impl Strategy<Value = Vec<Vec2>> {
    prop::collection::vec(point(r), min..=max)
}

proptest! {
    // A fixed seed: the same 512 cases on every run (regressions found earlier replay first).
    #![proptest_config(ProptestConfig {
        cases: 512,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261212),
        ..ProptestConfig::default()
    })]

    #[test]
    fn pdop_is_at_least_the_bound(a in anchors(2, 12, 50.0), s in point(60.0)) {
        let p = pdop(&a, s);
        let n = a.iter().filter(|q| (s - **q).norm() >= 1e-6).count();
        prop_assert!(p >= pdop_lower_bound(n) - 1e-12, "pdop {p} < bound for n={n}");
    }

    #[test]
    fn closed_form_equals_matrix_form(a in anchors(2, 12, 50.0), s in point(60.0)) {
        let m = pdop(&a, s);
        let c = pdop_closed_form(&a, s);
        if m.is_finite() && m < 1e4 {
            prop_assert!((m - c).abs() <= 1e-9 * m, "matrix {m} vs closed {c}");
        } else {
            // Near-singular: both must say so (or agree on a huge value).
            prop_assert!(c > 1e3 || !c.is_finite(), "matrix {m} vs closed {c}");
        }
    }

    #[test]
    fn best_subset_equals_brute_force(a in anchors(0, 22, 40.0), s in point(45.0), range in 10.0f64..80.0) {
        let fast = best_subset(&a, s, range);
        let slow = best_subset_brute_force(&a, s, range);
        match (fast, slow) {
            (Some(f), Some(b)) => {
                prop_assert!((f.pdop - b.pdop).abs() <= 1e-9 * b.pdop, "fast {} slow {}", f.pdop, b.pdop);
                // The chosen indices really give that PDoP and are in range.
                let pts: Vec<Vec2> = f.indices.iter().map(|&i| a[i]).collect();
                prop_assert!((pdop(&pts, s) - f.pdop).abs() <= 1e-9 * f.pdop);
                prop_assert!(f.indices.iter().all(|&i| (a[i] - s).norm() <= range));
                prop_assert!(f.indices.windows(2).all(|w| w[0] < w[1]));
            }
            (None, None) => {}
            (f, b) => prop_assert!(false, "fast {f:?} vs brute force {b:?}"),
        }
    }

    #[test]
    fn wls_is_exact_without_noise(a in anchors(3, 10, 50.0), s in point(50.0), sig in prop::collection::vec(0.01f64..0.5, 10)) {
        // Only well-observed geometries: a fix 1e-9 m exact needs a PDoP that does not blow up.
        // The squared-range WLS is also conditioned by the anchors' own spread: with anchors
        // nearly on one line it loses digits even where the bearings from s are fine.
        prop_assume!(pdop(&a, s) < 20.0);
        prop_assume!(scatter_conditioning(&a) > 1e-3);
        let obs: Vec<RangeObs> = a.iter().enumerate().map(|(i, q)| RangeObs {
            anchor: *q, range_m: (s - q).norm(), sigma_m: sig[i],
        }).collect();
        let f = wls(&obs).unwrap();
        // Squared ranges of ~5000 m^2 leave about 1e-12 relative: a few nanometres.
        prop_assert!((f.position - s).norm() < 1e-8, "error {}", (f.position - s).norm());
        prop_assert!(f.covariance[(0, 0)] > 0.0 && f.covariance[(1, 1)] > 0.0);
        let r = refine(&obs, f.position, RefineOptions::default()).unwrap();
        // The refinement on the raw ranges is exact to the 1e-9 m.
        prop_assert!((r.fix.position - s).norm() < 1e-9, "refined error {}", (r.fix.position - s).norm());
    }

    #[test]
    fn wls_never_panics_or_returns_nan(
        xs in prop::collection::vec(prop::num::f64::ANY, 0..24),
    ) {
        let obs: Vec<RangeObs> = xs.chunks_exact(4).map(|c| RangeObs {
            anchor: v2(c[0], c[1]), range_m: c[2], sigma_m: c[3],
        }).collect();
        if let Ok(f) = wls(&obs) {
            prop_assert!(f.position.x.is_finite() && f.position.y.is_finite());
        }
        if let Ok(r) = refine(&obs, v2(0.0, 0.0), RefineOptions::default()) {
            prop_assert!(r.fix.position.x.is_finite() && r.fix.position.y.is_finite());
        }
    }

    #[test]
    fn lm_recovers_a_known_offset(
        truth in point(30.0),
        delta in point(0.5),
        ps in prop::collection::vec(point(30.0), 3..8),
    ) {
        // The offset is observable only if the positions see the anchor from different
        // bearings and are not on top of it.
        let dirs: Vec<Vec2> = ps.iter().map(|p| p - truth).collect();
        prop_assume!(dirs.iter().all(|d| d.norm() > 2.0));
        let spread = dirs.iter().flat_map(|a| dirs.iter().map(move |b| (a.perp(b) / (a.norm() * b.norm())).abs()))
            .fold(0.0, f64::max);
        prop_assume!(spread > 0.3);
        let est = truth + delta;
        let obs: Vec<OffsetObservation> = ps.iter().map(|p| OffsetObservation {
            position: *p, range_m: (p - truth).norm(), samples: 10,
        }).collect();
        let lm = estimate_offset_lm(est, &obs, &LmOptions::default()).unwrap();
        prop_assert!(lm.converged());
        prop_assert!((lm.delta - delta).norm() < 1e-6, "lm {:?} vs {:?}", lm.delta, delta);
        // LS is a linearisation: its error is second order in |delta|.
        let ls = estimate_offset_ls(est, &obs).unwrap();
        prop_assert!(ls.delta.x.is_finite() && ls.delta.y.is_finite());
    }

    #[test]
    fn offset_solvers_never_panic(xs in prop::collection::vec(prop::num::f64::ANY, 0..20), ax in prop::num::f64::ANY) {
        let obs: Vec<OffsetObservation> = xs.chunks_exact(3).map(|c| OffsetObservation {
            position: v2(c[0], c[1]), range_m: c[2], samples: 1,
        }).collect();
        if let Ok(e) = estimate_offset_lm(v2(ax, 1.0), &obs, &LmOptions::default()) {
            prop_assert!(e.delta.x.is_finite() || e.termination == ganpd::math::offset::Termination::MaxIterations);
        }
        let _ = estimate_offset_ls(v2(ax, 1.0), &obs);
    }
}

/// The empirical covariance of the WLS over many noisy trials matches Xi (eq. CovGDoP1).
#[test]
fn wls_covariance_matches_xi() {
    let cases: [(&[Vec2], Vec2, &[f64]); 3] = [
        (
            &[v2(0.0, 0.0), v2(10.0, 0.0), v2(10.0, 10.0), v2(0.0, 10.0)],
            v2(3.0, 6.0),
            &[0.03, 0.03, 0.03, 0.03],
        ),
        (
            &[
                v2(0.0, 0.0),
                v2(20.0, 2.0),
                v2(14.0, 18.0),
                v2(-4.0, 9.0),
                v2(8.0, -7.0),
            ],
            v2(22.0, 10.0),
            &[0.02, 0.05, 0.03, 0.04, 0.02],
        ),
        (
            &[v2(0.0, 0.0), v2(12.0, 0.0), v2(12.0, 8.0)],
            v2(18.0, 4.0),
            &[0.03, 0.03, 0.08],
        ),
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(2021);
    let n = 40_000;
    for (anchors, s, sig) in cases {
        let exact: Vec<RangeObs> = anchors
            .iter()
            .zip(sig)
            .map(|(a, &sigma_m)| RangeObs {
                anchor: *a,
                range_m: (s - a).norm(),
                sigma_m,
            })
            .collect();
        let xi = wls(&exact).unwrap().covariance;
        let mut mean = Vec2::zeros();
        let mut errs = Vec::with_capacity(n);
        for _ in 0..n {
            let obs: Vec<RangeObs> = exact
                .iter()
                .map(|o| RangeObs {
                    range_m: o.range_m + Normal::new(0.0, o.sigma_m).unwrap().sample(&mut rng),
                    ..*o
                })
                .collect();
            let e = wls(&obs).unwrap().position - s;
            mean += e;
            errs.push(e);
        }
        mean /= n as f64;
        let mut cov = Matrix2::<f64>::zeros();
        for e in &errs {
            let d = e - mean;
            cov += d * d.transpose();
        }
        cov /= (n - 1) as f64;
        let scale = (xi[(0, 0)] * xi[(1, 1)]).sqrt();
        for (i, j) in [(0, 0), (1, 1), (0, 1)] {
            let rel = (cov[(i, j)] - xi[(i, j)]).abs() / scale;
            assert!(
                rel < 0.04,
                "case at {s:?}: cov[{i}{j}] {} vs Xi {} ({rel:.3})",
                cov[(i, j)],
                xi[(i, j)]
            );
        }
        let rel_trace = (cov.trace() - xi.trace()).abs() / xi.trace();
        assert!(rel_trace < 0.03, "trace {} vs {}", cov.trace(), xi.trace());
        // And the WLS is unbiased to well inside its own spread.
        assert!(
            mean.norm() < 0.05 * xi.trace().sqrt(),
            "mean error {mean:?}"
        );
    }
}
