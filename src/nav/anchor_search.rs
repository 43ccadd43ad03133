//! A dropped anchor's first position from its ranges alone, for an anchor whose prior is too
//! broad to linearise about (the stranger of an ambiguous release: its drop estimate is
//! where the drone was, not where it fell).
//!
//! Ranges from a short arc of the drone's path pin such an anchor only on a circle; Gauss-Newton
//! started at the prior's centre slides to the point of that circle nearest to it, and once
//! marginalised the joint estimator holds that point with centimetres of confidence (issue 13:
//! the SITL `double-release` fault's stranger ended 1.5-1.9 m off in 3 of 6 flights). So the
//! joint estimator ([`super::joint`]) keeps such an anchor out of its window and collects its
//! ranges with the drone's positions; [`search`] then looks over the prior's whole 3-sigma
//! region (a grid, every grid minimum refined by Gauss-Newton) and answers only when one
//! minimum is both sharp and unique: no other minimum comes within [`UNIQUE_COST`] of its cost
//! (the mirror image across a straight flight line is such a second minimum).
//!
//! Sans-IO and deterministic.

use crate::math::geometry::Vec2;
use nalgebra::Matrix2;

/// A second minimum whose cost is within this of the best makes the answer ambiguous (half the
/// squared whitened residual: 8 is a 4-sigma difference).
pub const UNIQUE_COST: f64 = 8.0;

/// Grid cells from the prior's centre to the edge of its 3-sigma region, each way.
const CELLS: i32 = 15;

/// The widest the searched region reaches from the prior's centre, metres.
const MAX_REACH_M: f64 = 10.0;

/// One observation: the drone's position, the horizontal range to the anchor, its sigma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeFrom {
    pub from: Vec2,
    pub range_m: f64,
    pub sigma_m: f64,
}

/// The answer of a search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Search {
    /// One sharp minimum: the position, and its covariance (ranges and prior), m^2.
    Found {
        position: Vec2,
        covariance: Matrix2<f64>,
    },
    /// The best minimum's sigma (its widest axis) is above the asked one, metres.
    NotSharp { sigma_m: f64 },
    /// Another minimum is too close in cost (the best and the other, metres apart).
    Ambiguous { best: Vec2, other: Vec2 },
    /// No observation, or a prior that is not a covariance.
    Nothing,
}

/// The Huber kernel at threshold `k`: (cost, IRLS weight) of the whitened residual `r`.
pub(super) fn huber(r: f64, k: f64) -> (f64, f64) {
    let a = r.abs();
    if a <= k {
        (0.5 * r * r, 1.0)
    } else {
        (k * a - 0.5 * k * k, k / a)
    }
}

struct Problem<'a> {
    huber_k: f64,
    mean: Vec2,
    info: Matrix2<f64>,
    obs: &'a [RangeFrom],
}

impl Problem<'_> {
    fn cost(&self, x: Vec2) -> f64 {
        let d = x - self.mean;
        let mut c = 0.5 * (d.transpose() * self.info * d)[(0, 0)];
        for o in self.obs {
            c += huber(((x - o.from).norm() - o.range_m) / o.sigma_m, self.huber_k).0;
        }
        c
    }

    /// Gauss-Newton from `x` (Huber-weighted); the minimum and its information matrix.
    fn refine(&self, mut x: Vec2) -> (Vec2, Matrix2<f64>, f64) {
        let mut cost = self.cost(x);
        let mut h = self.info;
        for _ in 0..10 {
            h = self.info;
            let mut g = -(self.info * (x - self.mean));
            for o in self.obs {
                let d = x - o.from;
                let n = d.norm();
                if n < 1e-6 {
                    continue;
                }
                let u = d / n;
                let r = (n - o.range_m) / o.sigma_m;
                let (_, w) = huber(r, self.huber_k);
                let j = u / o.sigma_m;
                h += j * j.transpose() * w;
                g -= j * r * w;
            }
            let Some(step) = h.try_inverse().map(|hi| hi * g) else {
                break;
            };
            let mut t = 1.0;
            let mut moved = false;
            while t > 1e-3 {
                let y = x + step * t;
                let c = self.cost(y);
                if c < cost {
                    x = y;
                    cost = c;
                    moved = true;
                    break;
                }
                t *= 0.5;
            }
            if !moved || step.norm() * t < 1e-5 {
                break;
            }
        }
        (x, h, cost)
    }
}

/// Search the 3-sigma region of the prior (`mean`, `covariance`) for the anchor's position
/// from `obs`, the range residuals under a Huber kernel of `huber_k` sigmas (the joint
/// estimator's); [`Search::Found`] when the best minimum's sigma is at most `sharp_sigma_m`
/// and no other minimum farther than 3 of its sigmas comes within [`UNIQUE_COST`].
pub fn search(
    mean: Vec2,
    covariance: Matrix2<f64>,
    obs: &[RangeFrom],
    sharp_sigma_m: f64,
    huber_k: f64,
) -> Search {
    let Some(info) = covariance.try_inverse() else {
        return Search::Nothing;
    };
    if obs.is_empty() || !info.iter().all(|v| v.is_finite()) {
        return Search::Nothing;
    }
    let widest = covariance.symmetric_eigenvalues().max().max(0.0).sqrt();
    let reach = (3.0 * widest).min(MAX_REACH_M);
    let step = reach / f64::from(CELLS);
    let p = Problem {
        huber_k,
        mean,
        info,
        obs,
    };
    let side = (2 * CELLS + 1) as usize;
    let cell = |i: i32, j: i32| mean + Vec2::new(f64::from(i), f64::from(j)) * step;
    let costs: Vec<f64> = (-CELLS..=CELLS)
        .flat_map(|i| (-CELLS..=CELLS).map(move |j| (i, j)))
        .map(|(i, j)| p.cost(cell(i, j)))
        .collect();
    let at = |i: i32, j: i32| costs[((i + CELLS) as usize) * side + (j + CELLS) as usize];
    // Every grid minimum (no lower neighbour), refined.
    let mut minima: Vec<(Vec2, Matrix2<f64>, f64)> = Vec::new();
    for i in -CELLS..=CELLS {
        for j in -CELLS..=CELLS {
            let c = at(i, j);
            let lowest = (-1..=1).all(|di| {
                (-1..=1).all(|dj| {
                    let (a, b) = (i + di, j + dj);
                    (di == 0 && dj == 0)
                        || !(-CELLS..=CELLS).contains(&a)
                        || !(-CELLS..=CELLS).contains(&b)
                        || at(a, b) >= c
                })
            });
            if lowest {
                minima.push(p.refine(cell(i, j)));
            }
        }
    }
    let Some(best) = minima.iter().copied().min_by(|a, b| a.2.total_cmp(&b.2)) else {
        return Search::Nothing;
    };
    let Some(cov) = best.1.try_inverse() else {
        return Search::Nothing;
    };
    let sigma = cov.symmetric_eigenvalues().max().max(0.0).sqrt();
    if sigma > sharp_sigma_m {
        return Search::NotSharp { sigma_m: sigma };
    }
    let apart = 3.0 * sigma + step;
    if let Some(other) = minima
        .iter()
        .filter(|m| (m.0 - best.0).norm() > apart && m.2 < best.2 + UNIQUE_COST)
        .min_by(|a, b| a.2.total_cmp(&b.2))
    {
        return Search::Ambiguous {
            best: best.0,
            other: other.0,
        };
    }
    Search::Found {
        position: best.0,
        covariance: cov,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    fn ranges(anchor: Vec2, from: &[Vec2]) -> Vec<RangeFrom> {
        // A deterministic +-3 cm pattern as noise.
        from.iter()
            .enumerate()
            .map(|(k, q)| RangeFrom {
                from: *q,
                range_m: (anchor - q).norm() + if k % 2 == 0 { 0.03 } else { -0.03 },
                sigma_m: 0.05,
            })
            .collect()
    }

    #[test]
    fn an_arc_and_a_line_find_the_anchor_far_from_the_prior_centre() {
        // The drone hovers over the drop at (9, 4), returns to the path y = 2.5 and flies on:
        // the module fell 0.8 m east; the prior (1 m sigma) is centred on the drop.
        let truth = v2(9.8, 4.0);
        let mut from: Vec<Vec2> = (0..10).map(|k| v2(9.0, 4.0 - 0.15 * k as f64)).collect();
        from.extend((0..30).map(|k| v2(9.0 + 0.3 * k as f64, 2.5)));
        let obs = ranges(truth, &from);
        let s = search(v2(9.0, 4.0), Matrix2::identity(), &obs, 0.1, 3.0);
        let Search::Found {
            position,
            covariance,
        } = s
        else {
            panic!("{s:?}");
        };
        assert!((position - truth).norm() < 0.05, "{position}");
        assert!(covariance.trace().sqrt() < 0.1);
    }

    #[test]
    fn a_straight_line_leaves_the_mirror_image_and_says_so() {
        // Ranges only from a straight line 1.5 m from the anchor: its mirror across the line
        // fits them as well; the prior (3 m sigma) does not tell them apart.
        let truth = v2(10.0, 4.0);
        let from: Vec<Vec2> = (0..40).map(|k| v2(4.0 + 0.3 * k as f64, 2.5)).collect();
        let obs = ranges(truth, &from);
        let s = search(v2(10.0, 2.5), Matrix2::identity() * 9.0, &obs, 0.1, 3.0);
        let Search::Ambiguous { best, other } = s else {
            panic!("{s:?}");
        };
        let mirror = v2(10.0, 1.0);
        assert!(
            (best - truth).norm() < 0.1 && (other - mirror).norm() < 0.1
                || (best - mirror).norm() < 0.1 && (other - truth).norm() < 0.1,
            "{best} {other}"
        );
    }

    #[test]
    fn ranges_from_one_spot_are_not_sharp() {
        let obs = ranges(v2(1.0, 0.0), &[v2(0.0, 0.0); 20]);
        let s = search(v2(0.0, 0.0), Matrix2::identity(), &obs, 0.1, 3.0);
        assert!(
            matches!(s, Search::NotSharp { sigma_m } if sigma_m > 0.3),
            "{s:?}"
        );
        assert_eq!(
            search(v2(0.0, 0.0), Matrix2::identity(), &[], 0.1, 3.0),
            Search::Nothing
        );
    }
}
