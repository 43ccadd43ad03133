//! The ranging model (the paper's eq. rangingnoise with the linear bias of Table StatProp),
//! per-anchor calibration, and the projection of the DWM1001's slant ranges to the plane.
//!
//! Model of one measured range, metres:
//!
//! ```text
//! measured = d + bias(d) + e,   bias(d) = a + b * d,   e ~ N(0, sigma^2)
//! ```
//!
//! where d is the true 3-D distance. The paper's Type A table (bias 0.06 / 0.10 / 0.18 m at
//! 1 / 3 / 7 m) is close to a = 0.04 m, b = 0.02. [`RangeCalibration::correct`] inverts the bias
//! so the estimators see unbiased ranges.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Linear bias and noise of one anchor's ranges (or of all, as a default).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RangeCalibration {
    /// Constant bias a, metres.
    pub bias_m: f64,
    /// Bias per metre of distance b, dimensionless.
    pub bias_per_m: f64,
    /// Standard deviation sigma of the range noise, metres.
    pub sigma_m: f64,
}

impl RangeCalibration {
    /// The paper's DWM1001 characterisation: bias 0.04 + 0.02 d, sigma 3 cm.
    pub const PAPER: RangeCalibration = RangeCalibration {
        bias_m: 0.04,
        bias_per_m: 0.02,
        sigma_m: 0.03,
    };

    /// No bias, noise `sigma_m`.
    pub fn unbiased(sigma_m: f64) -> Self {
        Self {
            bias_m: 0.0,
            bias_per_m: 0.0,
            sigma_m,
        }
    }

    /// Expected bias at true distance `d`, metres.
    pub fn bias_at(&self, d: f64) -> f64 {
        self.bias_m + self.bias_per_m * d
    }

    /// The bias-free distance for a measured range: (measured - a) / (1 + b).
    pub fn correct(&self, measured: f64) -> f64 {
        (measured - self.bias_m) / (1.0 + self.bias_per_m)
    }

    /// Standard deviation of a corrected range, metres (sigma / (1 + b)).
    pub fn corrected_sigma(&self) -> f64 {
        self.sigma_m / (1.0 + self.bias_per_m)
    }

    /// Draw one measured range for true distance `d` (never negative: the DWM1001 reports
    /// unsigned millimetres).
    pub fn sample<R: Rng + ?Sized>(&self, d: f64, rng: &mut R) -> f64 {
        let e: f64 = StandardNormal.sample(rng);
        (d + self.bias_at(d) + self.sigma_m * e).max(0.0)
    }
}

/// Why a slant range could not be projected to the plane.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProjectionError {
    /// The range or the height is NaN or infinite, or the range is negative.
    #[error("range {range_m} m or height {height_m} m is not a finite non-negative number")]
    NotFinite { range_m: f64, height_m: f64 },
    /// The measured range is shorter than the height difference by more than the tolerance:
    /// no point of the plane is at that distance.
    #[error(
        "range {range_m:.3} m is shorter than the height difference {height_m:.3} m (tolerance {tolerance_m:.3} m)"
    )]
    ShorterThanHeight {
        range_m: f64,
        height_m: f64,
        tolerance_m: f64,
    },
}

/// A slant range projected to the anchors' plane, with its standard deviation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HorizontalRange {
    /// Horizontal distance, metres.
    pub range_m: f64,
    /// Standard deviation of `range_m`, metres: sigma * slant / horizontal by first-order
    /// propagation, which grows without bound as the tag comes over the anchor.
    pub sigma_m: f64,
}

/// Project a slant range to the plane: horizontal = sqrt(slant^2 - h^2), where `height_m` is
/// the tag's height above the anchor (from the flight controller's altitude).
///
/// A slant range shorter than `h` is impossible without noise. Within `tolerance_m` of `h`
/// (noise when the tag is nearly over the anchor) the horizontal range is clamped to 0 and its
/// sigma is the slant sigma inflated to the tolerance scale; further below `h` the range is an
/// error (a wrong altitude, a wrong anchor height, or a bad range), which the caller must
/// treat as a rejected measurement.
pub fn project_slant_range(
    slant_m: f64,
    height_m: f64,
    sigma_slant_m: f64,
    tolerance_m: f64,
) -> Result<HorizontalRange, ProjectionError> {
    if !slant_m.is_finite() || !height_m.is_finite() || slant_m < 0.0 {
        return Err(ProjectionError::NotFinite {
            range_m: slant_m,
            height_m,
        });
    }
    let h = height_m.abs();
    if slant_m < h - tolerance_m {
        return Err(ProjectionError::ShorterThanHeight {
            range_m: slant_m,
            height_m: h,
            tolerance_m,
        });
    }
    let r2 = slant_m * slant_m - h * h;
    if r2 <= 0.0 {
        // The horizontal range is known only to within the noise scale sqrt(2 h sigma).
        let s = (2.0 * h * sigma_slant_m.max(tolerance_m))
            .sqrt()
            .max(sigma_slant_m);
        return Ok(HorizontalRange {
            range_m: 0.0,
            sigma_m: s,
        });
    }
    let r = r2.sqrt();
    // d r / d slant = slant / r; cap the inflation where first order breaks down.
    let gain = (slant_m / r).min(1e3);
    Ok(HorizontalRange {
        range_m: r,
        sigma_m: sigma_slant_m * gain,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn paper_bias_matches_table() {
        let c = RangeCalibration::PAPER;
        assert!((c.bias_at(1.0) - 0.06).abs() < 1e-12);
        assert!((c.bias_at(3.0) - 0.10).abs() < 1e-12);
        assert!((c.bias_at(7.0) - 0.18).abs() < 1e-12);
        assert!((c.correct(7.0 + 0.18) - 7.0).abs() < 1e-12);
    }

    #[test]
    fn sampling_has_the_model_moments() {
        let c = RangeCalibration::PAPER;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| c.sample(10.0, &mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        assert!((mean - 10.24).abs() < 3e-4, "{mean}");
        assert!((var.sqrt() - 0.03).abs() < 3e-4, "{}", var.sqrt());
    }

    #[test]
    fn projection() {
        let h = project_slant_range(5.0, 3.0, 0.03, 0.0).unwrap();
        assert_eq!(h.range_m, 4.0);
        assert!((h.sigma_m - 0.03 * 5.0 / 4.0).abs() < 1e-15);
        // Exactly over the anchor.
        let h = project_slant_range(3.0, 3.0, 0.03, 0.0).unwrap();
        assert_eq!(h.range_m, 0.0);
        // Slightly short, within tolerance: clamped.
        let h = project_slant_range(2.95, 3.0, 0.03, 0.1).unwrap();
        assert_eq!(h.range_m, 0.0);
        assert!(h.sigma_m > 0.03);
        // Too short: an error, naming both numbers.
        let e = project_slant_range(2.0, 3.0, 0.03, 0.1).unwrap_err();
        assert!(matches!(e, ProjectionError::ShorterThanHeight { .. }));
        assert!(e.to_string().contains("2.000") && e.to_string().contains("3.000"));
        assert!(project_slant_range(f64::NAN, 1.0, 0.03, 0.1).is_err());
        assert!(project_slant_range(-1.0, 1.0, 0.03, 0.1).is_err());
        // Negative height (tag below the anchor) projects the same.
        assert_eq!(
            project_slant_range(5.0, -3.0, 0.03, 0.0).unwrap().range_m,
            4.0
        );
    }
}
