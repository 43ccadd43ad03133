//! The constant offset of a dropped anchor (the paper's eq. CovGDoP7).
//!
//! A dropped anchor is believed to be at a_hat, the drone's own estimate when it let go; its true
//! site is a = a_hat - delta. From m >= 3 later drone positions p_j (estimated with other
//! anchors) and, at each, the mean rho_j of several ranges to the new anchor, delta minimises
//!
//! ```text
//! sum_j [ |p_j - a_hat + delta|^2 - rho_j^2 ]^2.
//! ```
//!
//! Two solvers: Levenberg-Marquardt on that cost ([`estimate_offset_lm`]) and the linearised
//! least squares that drops the |delta|^2 term ([`estimate_offset_ls`]), i.e. one Gauss-Newton
//! step from delta = 0. Both report how they ended.

use crate::math::geometry::{Vec2, is_finite};
use nalgebra::{Matrix2, Vector2};
use serde::Serialize;

/// One later position of the drone and its averaged range to the dropped anchor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OffsetObservation {
    /// The drone's estimated position, map frame, metres.
    pub position: Vec2,
    /// The mean horizontal range to the dropped anchor at that position, metres.
    pub range_m: f64,
    /// How many ranges were averaged.
    pub samples: u32,
}

impl OffsetObservation {
    /// Average `ranges` (metres) taken at `position`; `None` when no range is finite.
    pub fn from_ranges(position: Vec2, ranges: &[f64]) -> Option<Self> {
        let (sum, n) = ranges
            .iter()
            .filter(|r| r.is_finite())
            .fold((0.0, 0u32), |(s, n), r| (s + r, n + 1));
        (n > 0).then(|| Self {
            position,
            range_m: sum / n as f64,
            samples: n,
        })
    }
}

/// How an offset estimation ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The linear solve of the LS estimator (always one step).
    LinearSolve,
    /// The step fell below the tolerance.
    SmallStep,
    /// The gradient fell below the tolerance.
    SmallGradient,
    /// The cost stopped decreasing by more than the relative tolerance.
    SmallCostChange,
    /// The iteration limit was reached first.
    MaxIterations,
}

/// An estimated anchor offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OffsetEstimate {
    /// delta, metres: the true anchor is at a_hat - delta.
    pub delta: Vec2,
    /// Final value of the eq. CovGDoP7 cost, m^4.
    pub cost: f64,
    /// Iterations (1 for LS).
    pub iterations: u32,
    /// How the solver ended.
    pub termination: Termination,
}

impl OffsetEstimate {
    /// True unless the iteration limit cut the solver short.
    pub fn converged(&self) -> bool {
        self.termination != Termination::MaxIterations
    }

    /// The corrected anchor position a_hat - delta.
    pub fn corrected(&self, anchor_estimate: Vec2) -> Vec2 {
        anchor_estimate - self.delta
    }
}

/// Why an offset could not be estimated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OffsetError {
    /// Fewer than 3 observations.
    #[error("{got} positions given, at least 3 are needed to estimate an anchor offset")]
    TooFewObservations { got: usize },
    /// A non-finite position or range, or a negative range.
    #[error("observation {index} is not usable (position ({x}, {y}), range {range_m})")]
    BadObservation {
        index: usize,
        x: f64,
        y: f64,
        range_m: f64,
    },
    /// The anchor estimate is not finite.
    #[error("the anchor estimate ({x}, {y}) is not finite")]
    BadAnchor { x: f64, y: f64 },
    /// The positions all lie on one line through the anchor: the offset across it is not
    /// observable.
    #[error("positions are collinear with the anchor: offset not observable")]
    Degenerate,
}

/// Options of [`estimate_offset_lm`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmOptions {
    /// Largest number of iterations.
    pub max_iterations: u32,
    /// Stop when the step is shorter than this, metres.
    pub step_tolerance_m: f64,
    /// Stop when the gradient's largest component is below this.
    pub gradient_tolerance: f64,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub cost_tolerance: f64,
    /// Initial damping.
    pub initial_lambda: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            step_tolerance_m: 1e-9,
            gradient_tolerance: 1e-12,
            cost_tolerance: 1e-12,
            initial_lambda: 1e-3,
        }
    }
}

fn check(anchor: Vec2, obs: &[OffsetObservation]) -> Result<(), OffsetError> {
    if !is_finite(&anchor) {
        return Err(OffsetError::BadAnchor {
            x: anchor.x,
            y: anchor.y,
        });
    }
    if obs.len() < 3 {
        return Err(OffsetError::TooFewObservations { got: obs.len() });
    }
    for (index, o) in obs.iter().enumerate() {
        if !is_finite(&o.position) || !o.range_m.is_finite() || o.range_m < 0.0 {
            return Err(OffsetError::BadObservation {
                index,
                x: o.position.x,
                y: o.position.y,
                range_m: o.range_m,
            });
        }
    }
    Ok(())
}

#[inline]
fn cost(anchor: Vec2, obs: &[OffsetObservation], delta: Vec2) -> f64 {
    obs.iter()
        .map(|o| {
            let r = (o.position - anchor + delta).norm_squared() - o.range_m * o.range_m;
            r * r
        })
        .sum()
}

/// det / (trace/2)^2 of a symmetric 2x2.
fn conditioning(m: &Matrix2<f64>) -> f64 {
    let t = m.trace();
    if t <= 0.0 {
        0.0
    } else {
        m.determinant() / (0.25 * t * t)
    }
}

const MIN_CONDITIONING: f64 = 1e-10;

/// Linearised least squares: 2 (p_j - a_hat) . delta = rho_j^2 - |p_j - a_hat|^2.
pub fn estimate_offset_ls(
    anchor_estimate: Vec2,
    obs: &[OffsetObservation],
) -> Result<OffsetEstimate, OffsetError> {
    check(anchor_estimate, obs)?;
    let mut h = Matrix2::<f64>::zeros();
    let mut g = Vector2::<f64>::zeros();
    for o in obs {
        let d = o.position - anchor_estimate;
        let row = d * 2.0;
        let rhs = o.range_m * o.range_m - d.norm_squared();
        h += row * row.transpose();
        g += row * rhs;
    }
    if conditioning(&h) < MIN_CONDITIONING {
        return Err(OffsetError::Degenerate);
    }
    let delta = h.try_inverse().ok_or(OffsetError::Degenerate)? * g;
    Ok(OffsetEstimate {
        delta,
        cost: cost(anchor_estimate, obs, delta),
        iterations: 1,
        termination: Termination::LinearSolve,
    })
}

/// Levenberg-Marquardt on the eq. CovGDoP7 cost, from delta = 0 (the drop estimate).
pub fn estimate_offset_lm(
    anchor_estimate: Vec2,
    obs: &[OffsetObservation],
    opts: &LmOptions,
) -> Result<OffsetEstimate, OffsetError> {
    check(anchor_estimate, obs)?;
    let normal = |delta: Vec2| -> (Matrix2<f64>, Vector2<f64>) {
        let mut h = Matrix2::zeros();
        let mut g = Vector2::zeros();
        for o in obs {
            let d = o.position - anchor_estimate + delta;
            let r = d.norm_squared() - o.range_m * o.range_m;
            let j = d * 2.0;
            h += j * j.transpose();
            g += j * r;
        }
        (h, g)
    };
    let mut delta = Vec2::zeros();
    let mut f = cost(anchor_estimate, obs, delta);
    let mut lambda = opts.initial_lambda;
    let mut iterations = 0;
    let mut termination = Termination::MaxIterations;
    let (mut h, mut g) = normal(delta);
    if conditioning(&h) < MIN_CONDITIONING {
        return Err(OffsetError::Degenerate);
    }
    while iterations < opts.max_iterations {
        iterations += 1;
        if g.amax() < opts.gradient_tolerance {
            termination = Termination::SmallGradient;
            break;
        }
        let mut damped = h;
        damped[(0, 0)] *= 1.0 + lambda;
        damped[(1, 1)] *= 1.0 + lambda;
        let Some(inv) = damped.try_inverse() else {
            return Err(OffsetError::Degenerate);
        };
        let step = -(inv * g);
        let trial = delta + step;
        let ft = cost(anchor_estimate, obs, trial);
        if ft <= f {
            let drop = f - ft;
            delta = trial;
            let small_change = drop <= opts.cost_tolerance * f;
            f = ft;
            lambda = (lambda / 3.0).max(1e-15);
            (h, g) = normal(delta);
            if step.norm() < opts.step_tolerance_m {
                termination = Termination::SmallStep;
                break;
            }
            if small_change {
                termination = Termination::SmallCostChange;
                break;
            }
        } else {
            lambda *= 4.0;
            if step.norm() < opts.step_tolerance_m {
                termination = Termination::SmallStep;
                break;
            }
        }
    }
    Ok(OffsetEstimate {
        delta,
        cost: f,
        iterations,
        termination,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    fn observe(truth: Vec2, ps: &[Vec2]) -> Vec<OffsetObservation> {
        ps.iter()
            .map(|p| OffsetObservation {
                position: *p,
                range_m: (p - truth).norm(),
                samples: 10,
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_offset() {
        let truth = v2(20.0, 8.0);
        let delta = v2(0.12, -0.07);
        let est = truth + delta;
        let ps = [v2(14.0, 2.0), v2(16.0, 2.5), v2(18.0, 2.4)];
        let obs = observe(truth, &ps);
        let lm = estimate_offset_lm(est, &obs, &LmOptions::default()).unwrap();
        assert!(lm.converged());
        assert!((lm.delta - delta).norm() < 1e-9, "{:?}", lm.delta);
        assert!((lm.corrected(est) - truth).norm() < 1e-9);
        let ls = estimate_offset_ls(est, &obs).unwrap();
        // The linearisation drops |delta|^2: an error of order |delta|^2 / (2 |p - a|).
        assert!((ls.delta - delta).norm() < 5e-3, "{:?}", ls.delta);
        assert!((ls.delta - delta).norm() > 1e-6);
    }

    #[test]
    fn large_offset_converges() {
        let truth = v2(0.0, 0.0);
        let delta = v2(2.0, 1.5);
        let ps = [v2(5.0, 0.0), v2(0.0, 6.0), v2(-4.0, -3.0), v2(3.0, 3.0)];
        let lm =
            estimate_offset_lm(truth + delta, &observe(truth, &ps), &LmOptions::default()).unwrap();
        assert!((lm.delta - delta).norm() < 1e-8);
    }

    #[test]
    fn errors() {
        let a = v2(0.0, 0.0);
        let obs = observe(a, &[v2(1.0, 0.0), v2(0.0, 1.0)]);
        assert_eq!(
            estimate_offset_ls(a, &obs),
            Err(OffsetError::TooFewObservations { got: 2 })
        );
        let line = observe(a, &[v2(1.0, 0.0), v2(2.0, 0.0), v2(3.0, 0.0)]);
        assert_eq!(estimate_offset_ls(a, &line), Err(OffsetError::Degenerate));
        assert_eq!(
            estimate_offset_lm(a, &line, &LmOptions::default()),
            Err(OffsetError::Degenerate)
        );
        let mut bad = observe(a, &[v2(1.0, 0.0), v2(0.0, 1.0), v2(1.0, 1.0)]);
        bad[2].range_m = f64::NAN;
        assert!(matches!(
            estimate_offset_lm(a, &bad, &LmOptions::default()),
            Err(OffsetError::BadObservation { index: 2, .. })
        ));
        assert!(matches!(
            estimate_offset_ls(v2(f64::NAN, 0.0), &line),
            Err(OffsetError::BadAnchor { .. })
        ));
        assert!(OffsetObservation::from_ranges(a, &[f64::NAN]).is_none());
        let o = OffsetObservation::from_ranges(a, &[1.0, 2.0, f64::NAN, 3.0]).unwrap();
        assert_eq!((o.range_m, o.samples), (2.0, 3));
    }
}
