//! Ranges to a horizontal position: bias correction, slant-to-plane projection, the best 4
//! anchors of the map, the WLS fix, and a residual test against long (non-line-of-sight)
//! outliers.
//!
//! Dropped anchors whose offset is not yet corrected count with their noise inflated by
//! F Xi F^T (the paper's eq. deltaRV), F the bearing from the anchor to the prior position and
//! Xi the drop covariance; once corrected they count as surveyed.

use crate::math::geometry::Vec2;
use crate::math::multilateration::{Fix, PositionError, RangeObs, RefineOptions, refine, wls};
use crate::math::pdop::{best_subset, pdop};
use crate::math::ranging::{RangeCalibration, project_slant_range};
use crate::nav::anchors::AnchorMap;

/// One range from the DWM1001: short address and measured slant range, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeSample {
    /// Anchor short address.
    pub id: u16,
    /// Measured slant range, metres (as reported, not bias-corrected).
    pub range_m: f64,
}

/// Fusion settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionSettings {
    /// Default ranging calibration for anchors without their own.
    pub calibration: RangeCalibration,
    /// Slant ranges up to this much shorter than the height difference are clamped to 0.
    pub height_tolerance_m: f64,
    /// Chi-square gate on the normalised range residuals (2 degrees of freedom with 4
    /// anchors); above it the worst anchor is dropped and another subset tried.
    pub residual_gate: f64,
    /// Range limit rho^m: longer ranges are ignored, metres.
    pub range_max_m: f64,
    /// Refine the WLS fix by Levenberg-Marquardt on the raw ranges. The squared-range WLS
    /// treats |s|^2 as a free intercept and so loses precision when the anchors lie to one
    /// side of the tag (a corridor); the refinement recovers the range-domain precision
    /// sigma * PDoP.
    pub refine: bool,
}

impl Default for FusionSettings {
    fn default() -> Self {
        Self {
            calibration: RangeCalibration::PAPER,
            height_tolerance_m: 0.3,
            // 99.9 % quantile of chi-square with 2 degrees of freedom.
            residual_gate: 13.8,
            range_max_m: 60.0,
            refine: true,
        }
    }
}

/// A fused fix.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedFix {
    /// Position and covariance Xi, map frame.
    pub fix: Fix,
    /// PDoP of the anchors used, at the fix.
    pub pdop: f64,
    /// Map indices of the anchors used.
    pub used: Vec<usize>,
    /// Map indices rejected by the residual test.
    pub rejected: Vec<usize>,
    /// Ranges that could not be used (unknown id, projection error, out of range).
    pub unusable: usize,
    /// Chi-square of the normalised residuals of the used ranges.
    pub chi2: f64,
}

/// Why no fix was made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// Fewer than 3 usable ranges.
    #[error("{usable} usable ranges ({unusable} unusable), at least 3 are needed")]
    TooFewRanges { usable: usize, unusable: usize },
    /// The ranges do not fit one position (a long non-line-of-sight range that could not be
    /// singled out).
    #[error("{ranges} ranges fail the residual test (chi-square {chi2:.1})")]
    Inconsistent { chi2: f64, ranges: usize },
    /// The estimator failed.
    #[error(transparent)]
    Position(#[from] PositionError),
}

/// A usable range: map index, horizontal range, sigma.
#[derive(Debug, Clone, Copy)]
struct Usable {
    index: usize,
    range_m: f64,
    sigma_m: f64,
}

/// Fuse one epoch of ranges. `altitude_m` is the tag's height above the anchors' plane,
/// `prior` the last position (for subset choice and the uncorrected-anchor inflation), and
/// `exclude` a map index to leave out (offset observations must not use the anchor they
/// observe).
pub fn fuse(
    map: &AnchorMap,
    ranges: &[RangeSample],
    altitude_m: f64,
    prior: Option<Vec2>,
    exclude: Option<usize>,
    settings: &FusionSettings,
) -> Result<FusedFix, FusionError> {
    let anchors = map.anchors();
    let mut usable: Vec<Usable> = Vec::with_capacity(ranges.len());
    let mut unusable = 0usize;
    for r in ranges {
        let Some(index) = map.index_of(r.id) else {
            unusable += 1;
            continue;
        };
        if Some(index) == exclude || usable.iter().any(|u| u.index == index) {
            continue;
        }
        let a = &anchors[index];
        let cal = a.calibration.unwrap_or(settings.calibration);
        let corrected = cal.correct(r.range_m);
        match project_slant_range(
            corrected,
            altitude_m - a.z,
            cal.corrected_sigma(),
            settings.height_tolerance_m,
        ) {
            Ok(h) if h.range_m <= settings.range_max_m => {
                let mut sigma = h.sigma_m;
                if let (Some(d), Some(p)) = (a.dropped.as_ref(), prior) {
                    if a.uncorrected() {
                        let f = (p - a.position)
                            .try_normalize(1e-9)
                            .unwrap_or(Vec2::new(1.0, 0.0));
                        let extra = (f.transpose() * d.covariance * f)[(0, 0)].max(0.0);
                        sigma = (sigma * sigma + extra).sqrt();
                    }
                }
                usable.push(Usable {
                    index,
                    range_m: h.range_m,
                    sigma_m: sigma,
                });
            }
            _ => unusable += 1,
        }
    }
    if usable.len() < 3 {
        return Err(FusionError::TooFewRanges {
            usable: usable.len(),
            unusable,
        });
    }
    let mut rejected = Vec::new();
    let (mut fix, mut used, mut chi2) = solve(
        anchors,
        &usable,
        prior,
        settings.refine,
        settings.residual_gate,
    )?;
    // Residual test: leave each used range out in turn, keep the subset that fits best, and
    // repeat while the fit fails the gate. The range-domain refinement leaves one degree of
    // freedom even with 3 ranges, so a tag that hears only 4 anchors (a DWM1001) can still
    // single out one long range. A fit that still fails the gate is refused, not returned:
    // a biased position would become the position of the next dropped anchor.
    let min_ranges = if settings.refine { 4 } else { 5 };
    while chi2 > settings.residual_gate && usable.len() >= min_ranges {
        let mut best: Option<(usize, Fix, Vec<usize>, f64)> = None;
        for &k in &used {
            let mut rest = usable.clone();
            rest.remove(k);
            if let Ok((f, u, c)) = solve(
                anchors,
                &rest,
                prior,
                settings.refine,
                settings.residual_gate,
            ) {
                if best.as_ref().is_none_or(|b| c < b.3) {
                    best = Some((k, f, u, c));
                }
            }
        }
        let Some((k, f, u, c)) = best else { break };
        rejected.push(usable[k].index);
        usable.remove(k);
        (fix, used, chi2) = (f, u, c);
    }
    if chi2 > settings.residual_gate && (settings.refine || used.len() > 3) {
        return Err(FusionError::Inconsistent {
            chi2,
            ranges: used.len(),
        });
    }
    let pts: Vec<Vec2> = used
        .iter()
        .map(|&k| anchors[usable[k].index].position)
        .collect();
    Ok(FusedFix {
        pdop: pdop(&pts, fix.position),
        used: used.iter().map(|&k| usable[k].index).collect(),
        fix,
        rejected,
        unusable,
        chi2,
    })
}

fn residual(anchors: &[crate::nav::anchors::Anchor], u: &Usable, s: Vec2) -> f64 {
    ((s - anchors[u.index].position).norm() - u.range_m) / u.sigma_m
}

/// WLS on the best 4 of the usable ranges (all of them if 3); indices into `usable`.
fn solve(
    anchors: &[crate::nav::anchors::Anchor],
    usable: &[Usable],
    prior: Option<Vec2>,
    refine_fix: bool,
    gate: f64,
) -> Result<(Fix, Vec<usize>, f64), FusionError> {
    let obs_of = |ks: &[usize]| -> Vec<RangeObs> {
        ks.iter()
            .map(|&k| RangeObs {
                anchor: anchors[usable[k].index].position,
                range_m: usable[k].range_m,
                sigma_m: usable[k].sigma_m,
            })
            .collect()
    };
    let all: Vec<usize> = (0..usable.len()).collect();
    let chosen: Vec<usize> = if usable.len() > 4 {
        // Subset chosen at the prior, or at a first fix from every range.
        let at = match prior {
            Some(p) => p,
            None => wls(&obs_of(&all))?.position,
        };
        let pts: Vec<Vec2> = usable.iter().map(|u| anchors[u.index].position).collect();
        match best_subset(&pts, at, f64::INFINITY) {
            Some(b) => b.indices.to_vec(),
            None => all,
        }
    } else {
        all
    };
    let obs = obs_of(&chosen);
    let chi2_at = |s: Vec2| -> f64 {
        chosen
            .iter()
            .map(|&k| residual(anchors, &usable[k], s).powi(2))
            .sum()
    };
    let mut fix = wls(&obs)?;
    if refine_fix {
        fix = refine(&obs, fix.position, RefineOptions::default())?.fix;
        // Ranges to nearly collinear anchors fit the position's mirror image across their
        // line about as well as the position (3 ranges always have two solutions), and the
        // WLS start can fall on either side; with believed anchor positions a few decimetres
        // off, the mirror can even fit better. A tracker stays on its branch: the solution
        // reached from the last position is kept while it passes the gate, and the WLS
        // start decides only when it does not (the first fix, or after the prior went stale).
        if let Some(p) = prior {
            if let Ok(r) = refine(&obs, p, RefineOptions::default()) {
                if chi2_at(r.fix.position) <= gate {
                    fix = r.fix;
                }
            }
        }
    }
    let chi2 = chi2_at(fix.position);
    Ok((fix, chosen, chi2))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    fn map() -> AnchorMap {
        AnchorMap::surveyed([
            (0x1001, v2(0.0, 0.0), 0.0),
            (0x1002, v2(10.0, 0.0), 0.0),
            (0x1003, v2(10.0, 10.0), 0.0),
            (0x1004, v2(0.0, 10.0), 0.0),
            (0x1005, v2(5.0, -4.0), 0.0),
        ])
    }

    fn slant(map: &AnchorMap, s: Vec2, alt: f64, cal: &RangeCalibration) -> Vec<RangeSample> {
        map.anchors()
            .iter()
            .map(|a| {
                let d = ((s - a.position).norm_squared() + (alt - a.z).powi(2)).sqrt();
                RangeSample {
                    id: a.id,
                    range_m: d + cal.bias_at(d),
                }
            })
            .collect()
    }

    #[test]
    fn noise_free_slant_ranges_give_the_position() {
        let m = map();
        let st = FusionSettings::default();
        let s = v2(3.0, 6.0);
        let f = fuse(
            &m,
            &slant(&m, s, 1.5, &st.calibration),
            1.5,
            None,
            None,
            &st,
        )
        .unwrap();
        assert!((f.fix.position - s).norm() < 1e-9, "{:?}", f.fix.position);
        assert_eq!(f.used.len(), 4);
        assert!(f.rejected.is_empty());
    }

    #[test]
    fn a_long_outlier_is_rejected() {
        let m = map();
        let st = FusionSettings::default();
        let s = v2(3.0, 6.0);
        let mut r = slant(&m, s, 1.5, &st.calibration);
        // Which four are used without the outlier?
        let clean = fuse(&m, &r, 1.5, Some(s), None, &st).unwrap();
        let victim = clean.used[0];
        r[victim].range_m += 2.0;
        let f = fuse(&m, &r, 1.5, Some(s), None, &st).unwrap();
        assert_eq!(f.rejected, vec![victim]);
        assert!((f.fix.position - s).norm() < 1e-6);
    }

    /// A SITL lawnmower flight (2026-12-12, t = 239.96 s): three of the tag's four anchors
    /// on one line (y ~ 18), the fourth 18 m off. The 4-range fit failed the gate (one of the
    /// three was 0.41 m from where the map had it); leaving the far one out left three nearly
    /// collinear ranges, which fit the mirror image of the position across their line, 10 m
    /// away, as well as the position itself. The fix flipped to the mirror every few epochs
    /// and the drone never reached its waypoint. These are that epoch's believed anchors,
    /// raw ranges and prior (the fix 0.15 s before).
    #[test]
    fn leaving_a_range_out_does_not_jump_to_the_mirror_image() {
        let mut m = AnchorMap::surveyed([]);
        // Believed positions and drop covariances (m^2) from the flight's state file.
        for (id, p, c) in [
            (0xD00D, v2(3.2458, 18.4262), [0.00238, -0.00011, 0.00046]),
            (0xD00C, v2(-4.8307, 18.2398), [0.00745, 0.00439, 0.00311]),
            (0xD00B, v2(14.0395, 17.8392), [0.00353, 0.0, 0.00101]),
            (0xD002, v2(9.5141, 5.9502), [0.00055, -0.00043, 0.00119]),
        ] {
            let cov = nalgebra::Matrix2::new(c[0], c[1], c[1], c[2]);
            m.add_dropped(id, 0.0, p, cov, 0.0);
        }
        let st = FusionSettings::default();
        let r: Vec<RangeSample> = [
            (0xD00D, 5.83),
            (0xD00C, 10.94),
            (0xD00B, 11.35),
            (0xD002, 18.96),
        ]
        .into_iter()
        .map(|(id, range_m)| RangeSample { id, range_m })
        .collect();
        let prior = v2(4.2275, 23.9668);
        let f = fuse(&m, &r, 1.5, Some(prior), None, &st).unwrap();
        assert!(
            (f.fix.position - prior).norm() < 1.0,
            "{:?} from the prior {prior:?}",
            f.fix.position
        );
    }

    #[test]
    fn unknown_ids_and_short_ranges_are_unusable() {
        let m = map();
        let st = FusionSettings::default();
        let r = [
            RangeSample {
                id: 0x1001,
                range_m: 0.2,
            },
            RangeSample {
                id: 0xBEEF,
                range_m: 5.0,
            },
            RangeSample {
                id: 0x1002,
                range_m: 7.0,
            },
        ];
        let e = fuse(&m, &r, 1.5, None, None, &st).unwrap_err();
        assert_eq!(
            e,
            FusionError::TooFewRanges {
                usable: 1,
                unusable: 2
            }
        );
    }
}
