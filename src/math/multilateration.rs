//! Multilateration: the weighted least squares of the paper's eq. CovGDoP0 on squared-range
//! differences, its covariance Xi (eq. CovGDoP1), and an optional Levenberg-Marquardt
//! refinement on the raw ranges.
//!
//! With anchor 1 as reference, each other anchor i gives one linear equation
//!
//! ```text
//! 2 (a_i - a_1) . s = rho_1^2 - rho_i^2 + |a_i|^2 - |a_1|^2        (h_i)
//! ```
//!
//! whose errors are correlated through rho_1. To first order var(rho^2) = 4 rho^2 sigma^2, so
//! cov(h) = 4 N with the paper's N_k (eq. Nk): sigma_1^2 rho_1^2 off the diagonal and
//! sigma_1^2 rho_1^2 + sigma_i^2 rho_i^2 on it. The estimate is
//! s = 1/2 (A^T N^-1 A)^-1 A^T N^-1 h and its covariance Xi = (A^T N^-1 A)^-1 (the 1/2 and the 4
//! cancel). [`wls`] computes exactly this estimator in an equivalent O(n) form that allocates
//! nothing and does not depend on which anchor is the reference (see its docs). The weights use
//! the measured ranges in place of the unknown true ones.
//!
//! Per-anchor sigma lets the caller inflate a dropped anchor's noise (eq. deltaRV) or carry the
//! inflation of a slant-to-plane projection.

use crate::math::geometry::{Vec2, is_finite};
use nalgebra::{Matrix2, Vector2};

/// One horizontal range to an anchor of known (or believed) position, map frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeObs {
    /// Anchor position, metres.
    pub anchor: Vec2,
    /// Measured horizontal range, metres (bias-corrected).
    pub range_m: f64,
    /// Standard deviation of the range, metres.
    pub sigma_m: f64,
}

/// A position estimate with its covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    /// Estimated position, map frame, metres.
    pub position: Vec2,
    /// Covariance of `position`, m^2 (Xi for the WLS, (J^T W J)^-1 after refinement).
    pub covariance: Matrix2<f64>,
}

/// Why no position could be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PositionError {
    /// Fewer than 3 ranges: the plane needs at least 3.
    #[error("{got} ranges given, at least 3 are needed for a 2-D fix")]
    TooFewRanges { got: usize },
    /// Range `index` has a non-finite anchor, range or sigma, a negative range or a sigma <= 0.
    #[error("range {index} is not usable: anchor ({x}, {y}), range {range_m}, sigma {sigma_m}")]
    BadRange {
        index: usize,
        x: f64,
        y: f64,
        range_m: f64,
        sigma_m: f64,
    },
    /// The anchors are (nearly) collinear or coincide: the position is not observable.
    #[error("anchors are collinear or coincident: position not observable (conditioning {0:.2e})")]
    Collinear(f64),
}

/// Floors that keep N positive definite when a range is ~0 (tag on the anchor).
const MIN_WEIGHT_RANGE_M: f64 = 0.05;

fn check(obs: &[RangeObs]) -> Result<(), PositionError> {
    if obs.len() < 3 {
        return Err(PositionError::TooFewRanges { got: obs.len() });
    }
    for (index, o) in obs.iter().enumerate() {
        let ok = is_finite(&o.anchor)
            && o.range_m.is_finite()
            && o.range_m >= 0.0
            && o.sigma_m.is_finite()
            && o.sigma_m > 0.0;
        if !ok {
            return Err(PositionError::BadRange {
                index,
                x: o.anchor.x,
                y: o.anchor.y,
                range_m: o.range_m,
                sigma_m: o.sigma_m,
            });
        }
    }
    Ok(())
}

/// Ratio det / (trace/2)^2 of a symmetric 2x2: 1 for isotropic, 0 for singular.
fn conditioning(m: &Matrix2<f64>) -> f64 {
    let t = m.trace();
    if t <= 0.0 || !t.is_finite() {
        return 0.0;
    }
    m.determinant() / (0.25 * t * t)
}

const MIN_CONDITIONING: f64 = 1e-10;

/// The WLS fix of eq. CovGDoP0 with covariance Xi (eq. CovGDoP1).
///
/// Computed in an equivalent, better-conditioned form: differencing against a reference anchor
/// with the full covariance N is the same estimator as a weighted fit of
/// (|a_i|^2 - rho_i^2) / 2 = a_i . s + c with a free intercept c and weights
/// w_i = 1 / (sigma_i^2 rho_i^2). Centring the anchors on their weighted centroid a_bar makes
/// the intercept drop out, leaving
///
/// ```text
/// Xi = (sum w_i b_i b_i^T)^-1,   s = a_bar + Xi sum w_i b_i (|b_i|^2 - rho_i^2) / 2,
/// ```
///
/// with b_i = a_i - a_bar: no |a|^2 terms to cancel. The unit tests
/// check it against the paper's dense matrices.
pub fn wls(obs: &[RangeObs]) -> Result<Fix, PositionError> {
    check(obs)?;
    let weight = |o: &RangeObs| {
        let r = o.range_m.max(MIN_WEIGHT_RANGE_M);
        1.0 / (o.sigma_m * o.sigma_m * r * r)
    };
    let mut w_sum = 0.0;
    let mut centroid = Vector2::<f64>::zeros();
    // Shift by the first anchor before summing so the centroid is computed on small numbers.
    let origin = obs[0].anchor;
    for o in obs {
        let w = weight(o);
        w_sum += w;
        centroid += (o.anchor - origin) * w;
    }
    let a_bar = origin + centroid / w_sum;
    let mut info = Matrix2::<f64>::zeros();
    let mut rhs = Vector2::<f64>::zeros();
    for o in obs {
        let w = weight(o);
        let b = o.anchor - a_bar;
        let bn = b.norm();
        info += b * b.transpose() * w;
        rhs += b * (w * 0.5 * (bn - o.range_m) * (bn + o.range_m));
    }
    let cond = conditioning(&info);
    if cond < MIN_CONDITIONING {
        return Err(PositionError::Collinear(cond));
    }
    let xi = info.try_inverse().ok_or(PositionError::Collinear(cond))?;
    let position = a_bar + xi * rhs;
    if !is_finite(&position) || !xi.iter().all(|v| v.is_finite()) {
        return Err(PositionError::Collinear(cond));
    }
    Ok(Fix {
        position,
        covariance: xi,
    })
}

/// Options of [`refine`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    /// Largest number of iterations.
    pub max_iterations: u32,
    /// Stop when a step is shorter than this, metres.
    pub step_tolerance_m: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            max_iterations: 20,
            step_tolerance_m: 1e-7,
        }
    }
}

/// A refined fix and how the iteration ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refined {
    /// The refined position and the covariance (J^T W J)^-1 at it.
    pub fix: Fix,
    /// Iterations used.
    pub iterations: u32,
    /// True when the last step was below the tolerance.
    pub converged: bool,
}

/// Levenberg-Marquardt on the raw ranges from `start`: minimises
/// sum ((|s - a_i| - rho_i) / sigma_i)^2. Removes the small second-order bias of the
/// squared-range WLS; costs a few WLS solves.
pub fn refine(
    obs: &[RangeObs],
    start: Vec2,
    opts: RefineOptions,
) -> Result<Refined, PositionError> {
    check(obs)?;
    let cost_at = |s: Vec2| -> f64 {
        obs.iter()
            .map(|o| {
                let r = ((s - o.anchor).norm() - o.range_m) / o.sigma_m;
                r * r
            })
            .sum()
    };
    let normal = |s: Vec2| -> (Matrix2<f64>, Vector2<f64>) {
        let mut h = Matrix2::zeros();
        let mut g = Vector2::zeros();
        for o in obs {
            let d = s - o.anchor;
            let n = d.norm().max(MIN_WEIGHT_RANGE_M * 1e-3);
            let u = d / n;
            let w = 1.0 / (o.sigma_m * o.sigma_m);
            let r = n - o.range_m;
            h += u * u.transpose() * w;
            g += u * (w * r);
        }
        (h, g)
    };
    let mut s = start;
    let mut cost = cost_at(s);
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opts.max_iterations {
        iterations += 1;
        let (h, g) = normal(s);
        let mut damped = h;
        damped[(0, 0)] *= 1.0 + lambda;
        damped[(1, 1)] *= 1.0 + lambda;
        let Some(inv) = damped.try_inverse() else {
            return Err(PositionError::Collinear(conditioning(&h)));
        };
        let step = -(inv * g);
        let trial = s + step;
        let trial_cost = cost_at(trial);
        if trial_cost <= cost {
            s = trial;
            cost = trial_cost;
            lambda = (lambda / 3.0).max(1e-12);
            if step.norm() < opts.step_tolerance_m {
                converged = true;
                break;
            }
        } else {
            lambda *= 4.0;
            if step.norm() < opts.step_tolerance_m {
                converged = true;
                break;
            }
        }
    }
    let (h, _) = normal(s);
    let cond = conditioning(&h);
    if cond < MIN_CONDITIONING {
        return Err(PositionError::Collinear(cond));
    }
    let covariance = h.try_inverse().ok_or(PositionError::Collinear(cond))?;
    Ok(Refined {
        fix: Fix {
            position: s,
            covariance,
        },
        iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    fn exact(anchors: &[Vec2], s: Vec2, sigma: f64) -> Vec<RangeObs> {
        anchors
            .iter()
            .map(|a| RangeObs {
                anchor: *a,
                range_m: (s - a).norm(),
                sigma_m: sigma,
            })
            .collect()
    }

    #[test]
    fn noise_free_is_exact() {
        let a = [v2(0.0, 0.0), v2(10.0, 0.0), v2(10.0, 10.0), v2(0.0, 10.0)];
        let s = v2(3.3, 7.1);
        let f = wls(&exact(&a, s, 0.05)).unwrap();
        assert!((f.position - s).norm() < 1e-9);
        let r = refine(
            &exact(&a, s, 0.05),
            f.position + v2(0.5, -0.3),
            RefineOptions::default(),
        )
        .unwrap();
        assert!(r.converged);
        assert!((r.fix.position - s).norm() < 1e-9);
    }

    #[test]
    fn reference_choice_does_not_matter() {
        let a = [
            v2(0.0, 0.0),
            v2(12.0, 1.0),
            v2(9.0, 11.0),
            v2(-1.0, 8.0),
            v2(4.0, -6.0),
        ];
        let s = v2(5.0, 4.0);
        let mut obs = exact(&a, s, 0.03);
        for (k, o) in obs.iter_mut().enumerate() {
            o.range_m += [0.02, -0.05, 0.04, 0.01, -0.03][k];
            o.sigma_m *= 1.0 + k as f64 * 0.3;
        }
        let f0 = wls(&obs).unwrap();
        obs.rotate_left(2);
        let f2 = wls(&obs).unwrap();
        assert!((f0.position - f2.position).norm() < 1e-9);
        assert!((f0.covariance - f2.covariance).norm() < 1e-12);
    }

    #[test]
    fn matches_dense_formula() {
        // The O(n) centred form against the paper's dense matrices.
        let a = [v2(0.0, 0.0), v2(12.0, 1.0), v2(9.0, 11.0), v2(-1.0, 8.0)];
        let ranges = [6.1, 7.4, 8.2, 5.9];
        let sig = [0.03, 0.05, 0.04, 0.02];
        let obs: Vec<RangeObs> = (0..4)
            .map(|i| RangeObs {
                anchor: a[i],
                range_m: ranges[i],
                sigma_m: sig[i],
            })
            .collect();
        let n = 3;
        let mut am = nalgebra::DMatrix::<f64>::zeros(n, 2);
        let mut h = nalgebra::DVector::<f64>::zeros(n);
        let mut nk = nalgebra::DMatrix::<f64>::zeros(n, n);
        let c = sig[0] * sig[0] * ranges[0] * ranges[0];
        for i in 1..4 {
            am[(i - 1, 0)] = a[i].x - a[0].x;
            am[(i - 1, 1)] = a[i].y - a[0].y;
            h[i - 1] =
                ranges[0].powi(2) - ranges[i].powi(2) + a[i].norm_squared() - a[0].norm_squared();
            for j in 1..4 {
                nk[(i - 1, j - 1)] = c;
            }
            nk[(i - 1, i - 1)] += sig[i] * sig[i] * ranges[i] * ranges[i];
        }
        let ninv = nk.try_inverse().unwrap();
        let xi = (am.transpose() * &ninv * &am).try_inverse().unwrap();
        let s = &xi * am.transpose() * &ninv * &h * 0.5;
        let f = wls(&obs).unwrap();
        assert!((f.position.x - s[0]).abs() < 1e-9 && (f.position.y - s[1]).abs() < 1e-9);
        for i in 0..2 {
            for j in 0..2 {
                assert!((f.covariance[(i, j)] - xi[(i, j)]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let a = [v2(0.0, 0.0), v2(10.0, 0.0), v2(10.0, 10.0)];
        let s = v2(3.0, 3.0);
        assert_eq!(
            wls(&exact(&a[..2], s, 0.05)),
            Err(PositionError::TooFewRanges { got: 2 })
        );
        let line = [v2(0.0, 0.0), v2(5.0, 0.0), v2(10.0, 0.0), v2(20.0, 0.0)];
        assert!(matches!(
            wls(&exact(&line, s, 0.05)),
            Err(PositionError::Collinear(_))
        ));
        let same = [v2(1.0, 1.0), v2(1.0, 1.0), v2(1.0, 1.0)];
        assert!(matches!(
            wls(&exact(&same, s, 0.05)),
            Err(PositionError::Collinear(_))
        ));
        let mut obs = exact(&a, s, 0.05);
        obs[1].range_m = f64::NAN;
        assert!(matches!(
            wls(&obs),
            Err(PositionError::BadRange { index: 1, .. })
        ));
        let mut obs = exact(&a, s, 0.05);
        obs[2].anchor.x = f64::INFINITY;
        assert!(matches!(
            wls(&obs),
            Err(PositionError::BadRange { index: 2, .. })
        ));
        let mut obs = exact(&a, s, 0.05);
        obs[0].sigma_m = 0.0;
        assert!(matches!(
            wls(&obs),
            Err(PositionError::BadRange { index: 0, .. })
        ));
        let mut obs = exact(&a, s, 0.05);
        obs[0].range_m = -1.0;
        assert!(matches!(
            wls(&obs),
            Err(PositionError::BadRange { index: 0, .. })
        ));
    }
}
