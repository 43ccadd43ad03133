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
    /// When a range is left out, the subsets are compared by their chi-square plus the
    /// squared distance of their fix from the prior in units of this, metres: with 4 ranges
    /// a subset of 3 can absorb a long range by moving the fix, and the fix 0.1 s before
    /// tells that jump from the truth. 0.3 m against 0.2 m of flight per epoch at 2 m/s and
    /// 10 Hz: 1 m (the first value) let a debug-build SITL flight take a subset 1.2 m away.
    pub jump_sigma_m: f64,
    /// The fastest the vehicle flies, m/s: a fix farther from the last accepted one than it
    /// can have flown (plus `jump_floor_m`) is refused ([`plausible_step`]).
    pub max_speed_m_s: f64,
    /// Slack on that distance for the fixes' own noise, metres.
    pub jump_floor_m: f64,
    /// After this long without an accepted fix, seconds, the next fix from 4 ranges or more is
    /// taken whatever it is (shorter than the UWB-loss failsafe's 1 s, so refusals alone never
    /// trigger it).
    pub jump_window_s: f64,
    /// The same when only 3 ranges were usable, seconds. Three ranges fit the mirror image of the
    /// position across the anchors' line as well as the position: a far 3-range fix is the
    /// other branch more often than a real displacement, and taking it sends the vehicle the
    /// wrong way (a SITL flight did, 14 m off, when a newly released module took one of the
    /// tag's 4 slots and two doubtful anchors held two more). It waits for a fourth range or
    /// this long.
    pub jump_window_three_s: f64,
    /// A fix from only 3 usable ranges whose PDoP is above this is refused within
    /// `jump_window_three_s` of an accepted fix: three anchors nearly in line fit a position
    /// that the noise moves by metres (a SITL spiral flight sent one 1.18 m off, PDoP 16.3,
    /// when the tag reported 3 of its 4 ranges for one epoch). 4: a 3 cm range then moves the
    /// fix 0.12 m.
    pub three_range_pdop_max: f64,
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
            jump_sigma_m: 0.3,
            max_speed_m_s: 5.0,
            jump_floor_m: 0.5,
            jump_window_s: 0.5,
            jump_window_three_s: 5.0,
            three_range_pdop_max: 4.0,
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
    /// The used ranges as the fix took them: horizontal, bias-corrected, with the ranging
    /// calibration's sigma (before any map-uncertainty inflation), in `used` order.
    pub ranges: Vec<UsedRange>,
}

/// One range a fix used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UsedRange {
    /// Map index of the anchor.
    pub index: usize,
    /// Horizontal range, metres.
    pub range_m: f64,
    /// Sigma from the calibration and the projection, metres.
    pub sigma_m: f64,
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
    /// The fix is farther from the last one than the vehicle can have flown (three ranges,
    /// one of them long, fit a position metres away within the gate: three ranges leave one
    /// degree of freedom and cannot single the long one out).
    #[error(
        "the fix jumped {distance_m:.2} m in {dt_s:.2} s (at most {allowed_m:.2} m is flyable): refused"
    )]
    Jump {
        distance_m: f64,
        dt_s: f64,
        allowed_m: f64,
    },
    /// Only 3 usable ranges, and the fix is off where the last two fixes put the vehicle now:
    /// three ranges, one of them long (NLOS), fit the mirror image of the position across two
    /// of the anchors nearly as well, within the flyable distance (a SITL flight took one
    /// 1.05 m off when an NLOS burst met a dropout).
    #[error(
        "3 usable ranges and the fix {deviation_m:.2} m off the position the last two fixes predict (at most {allowed_m:.2} m): refused"
    )]
    OffPrediction { deviation_m: f64, allowed_m: f64 },
    /// Only 3 usable ranges, from anchors so nearly in line that the fix is noise
    /// (`three_range_pdop_max`), while an accepted fix is recent.
    #[error("3 usable ranges with PDoP {pdop:.1} (at most {max:.1} from 3): refused")]
    PoorGeometry { pdop: f64, max: f64 },
    /// The estimator failed.
    #[error(transparent)]
    Position(#[from] PositionError),
}

/// Whether a fix at `to` from `ranges` usable ranges (used or rejected by the residual test)
/// can follow the accepted fix at `from`, `dt_s` earlier: at most `max_speed_m_s * dt_s +
/// jump_floor_m` away. Past `jump_window_s` without an accepted fix any fix from 4 usable
/// ranges or more is taken, past `jump_window_three_s` one from only 3 (a refused truth must
/// not lock the estimate out for good). Within that window a fix from 3 usable ranges whose
/// PDoP (`pdop`) is above `three_range_pdop_max` is refused too, and so is one farther than
/// `jump_floor_m` from `predicted` (where the velocity of the last two accepted fixes puts
/// the vehicle now, when known).
pub fn plausible_step(
    settings: &FusionSettings,
    from: Vec2,
    to: Vec2,
    dt_s: f64,
    ranges: usize,
    pdop: f64,
    predicted: Option<Vec2>,
) -> Result<(), FusionError> {
    let window = if ranges >= 4 {
        settings.jump_window_s
    } else {
        settings.jump_window_three_s
    };
    if !(dt_s >= 0.0 && dt_s < window) {
        return Ok(());
    }
    if ranges < 4 && (pdop.is_nan() || pdop > settings.three_range_pdop_max) {
        return Err(FusionError::PoorGeometry {
            pdop,
            max: settings.three_range_pdop_max,
        });
    }
    if let Some(q) = predicted.filter(|_| ranges < 4) {
        let deviation_m = (to - q).norm();
        if deviation_m > settings.jump_floor_m {
            return Err(FusionError::OffPrediction {
                deviation_m,
                allowed_m: settings.jump_floor_m,
            });
        }
    }
    let allowed_m = settings.max_speed_m_s * dt_s + settings.jump_floor_m;
    let distance_m = (to - from).norm();
    if distance_m > allowed_m {
        return Err(FusionError::Jump {
            distance_m,
            dt_s,
            allowed_m,
        });
    }
    Ok(())
}

/// A usable range: map index, horizontal range, sigma.
#[derive(Debug, Clone, Copy)]
struct Usable {
    index: usize,
    range_m: f64,
    sigma_m: f64,
    /// `sigma_m` before the map-uncertainty inflation.
    raw_sigma_m: f64,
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
                        let c = d.position_covariance();
                        let extra = (f.transpose() * c * f)[(0, 0)].max(0.0);
                        sigma = (sigma * sigma + extra).sqrt();
                    }
                }
                usable.push(Usable {
                    index,
                    range_m: h.range_m,
                    sigma_m: sigma,
                    raw_sigma_m: h.sigma_m,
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
    // Residual test: leave each used range out in turn, keep the subset that fits best (with
    // its fix's jump from the prior counted, see `jump_sigma_m`), and
    // repeat while the fit fails the gate. The range-domain refinement leaves one degree of
    // freedom even with 3 ranges, so a tag that hears only 4 anchors (a DWM1001) can still
    // single out one long range. A fit that still fails the gate is refused, not returned:
    // a biased position would become the position of the next dropped anchor.
    let min_ranges = if settings.refine { 4 } else { 5 };
    while chi2 > settings.residual_gate && usable.len() >= min_ranges {
        // (left out, fix, used, chi-square, chi-square + jump from the prior)
        let mut best: Option<(usize, Fix, Vec<usize>, f64, f64)> = None;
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
                let jump = prior.map_or(0.0, |p| {
                    ((f.position - p).norm() / settings.jump_sigma_m.max(1e-3)).powi(2)
                });
                if best.as_ref().is_none_or(|b| c + jump < b.4) {
                    best = Some((k, f, u, c, c + jump));
                }
            }
        }
        let Some((k, f, u, c, _)) = best else { break };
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
        ranges: used
            .iter()
            .map(|&k| UsedRange {
                index: usable[k].index,
                range_m: usable[k].range_m,
                sigma_m: usable[k].raw_sigma_m,
            })
            .collect(),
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

    /// The four surveyed anchors of the SITL corridor (a 5 m square).
    fn nlos_square() -> AnchorMap {
        AnchorMap::surveyed([
            (0x1001, v2(0.0, 0.0), 0.0),
            (0x1002, v2(5.0, 0.0), 0.0),
            (0x1003, v2(5.0, 5.0), 0.0),
            (0x1004, v2(0.0, 5.0), 0.0),
        ])
    }

    /// A SITL flight with the nlos-burst fault (2026-12-15, t = 21.57 s): the tag inside the
    /// square of the four surveyed anchors, the range to 1003 1.6 m long. Leaving 1003 out fits
    /// within the gate, but so does leaving 1001 out with the fix moved 1.6 m: three ranges
    /// leave one degree of freedom, and the long range was absorbed. The fix 0.1 s before
    /// (the prior) tells them apart; the flight took the wrong one, a 1.65 m fix jump.
    #[test]
    fn a_long_range_is_not_absorbed_by_a_jump_away_from_the_prior() {
        let m = nlos_square();
        let st = FusionSettings::default();
        let r: Vec<RangeSample> = [
            (0x1003, 4.79),
            (0x1002, 3.62),
            (0x1004, 4.51),
            (0x1001, 4.75),
        ]
        .into_iter()
        .map(|(id, range_m)| RangeSample { id, range_m })
        .collect();
        let (prior, truth) = (v2(3.3957, 2.6581), v2(3.4309, 2.7040));
        let f = fuse(&m, &r, 1.5, Some(prior), None, &st).unwrap();
        assert_eq!(f.rejected, vec![2], "1003 (map index 2) is the long one");
        assert!(
            (f.fix.position - truth).norm() < 0.15,
            "{:?}, the truth {truth:?}",
            f.fix.position
        );
    }

    /// The same flight later (t = 20.50 s): one range lost, so three, and the one to 1003 long
    /// by 1.6 m. The three fit a position 3.3 m from the fix 0.12 s before within the gate;
    /// the step test refuses it, and takes a fix again once the refusals outlast its window.
    #[test]
    fn a_jump_no_vehicle_can_fly_is_refused() {
        let m = nlos_square();
        let st = FusionSettings::default();
        let r: Vec<RangeSample> = [(0x1002, 2.5), (0x1003, 5.52)]
            .into_iter()
            .map(|(id, range_m)| RangeSample { id, range_m })
            .collect();
        let mut m = m;
        m.add_dropped(
            0x5001,
            0.0,
            v2(4.0829, -3.2541),
            nalgebra::Matrix2::identity() * 1e-3,
            0.0,
        );
        let r: Vec<RangeSample> = r
            .into_iter()
            .chain([RangeSample {
                id: 0x5001,
                range_m: 4.75,
            }])
            .collect();
        let prior = v2(3.5739, 0.8371);
        let f = fuse(&m, &r, 1.5, Some(prior), None, &st).unwrap();
        let jump = (f.fix.position - prior).norm();
        assert!(jump > 3.0, "the three ranges fit {:?}", f.fix.position);
        let n = f.used.len();
        assert_eq!(n, 3);
        let e = plausible_step(&st, prior, f.fix.position, 0.12, n, 1.5, None).unwrap_err();
        assert!(matches!(e, FusionError::Jump { .. }), "{e}");
        assert!(e.to_string().contains("refused"), "{e}");
        // A flyable step passes; a far fix from 4 ranges after the short window, from 3 only
        // after the long one (3 ranges fit the mirror image too).
        assert!(plausible_step(&st, prior, prior + v2(0.5, 0.3), 0.12, n, 1.5, None).is_ok());
        assert!(plausible_step(&st, prior, f.fix.position, st.jump_window_s, 4, 1.5, None).is_ok());
        assert!(
            plausible_step(&st, prior, f.fix.position, st.jump_window_s, n, 1.5, None).is_err()
        );
        let late = st.jump_window_three_s;
        assert!(plausible_step(&st, prior, f.fix.position, late, n, 1.5, None).is_ok());
        // Three nearly collinear anchors: a flyable step is refused for its geometry while a
        // fix is recent, taken after the window; from 4 ranges PDoP is not judged here.
        let near = prior + v2(0.5, 0.3);
        let e = plausible_step(&st, prior, near, 0.12, 3, 16.3, None).unwrap_err();
        assert!(matches!(e, FusionError::PoorGeometry { .. }), "{e}");
        assert!(e.to_string().contains("PDoP 16.3"), "{e}");
        assert!(plausible_step(&st, prior, near, 0.12, 3, 3.9, None).is_ok());
        assert!(plausible_step(&st, prior, near, 0.12, 4, 16.3, None).is_ok());
        assert!(plausible_step(&st, prior, near, late, 3, 16.3, None).is_ok());
    }

    /// The SITL flight of 2026-12-21 (nlos-burst): flying +y at 2 m/s past (3.6, 0.4), a
    /// dropout and a range to 1003 lengthened by NLOS left 3 ranges that fit the mirror image
    /// across the line of 1001 and 1002, 0.80 m from the last fix (flyable in 0.12 s at 5 m/s)
    /// and 1.04 m from where the last two fixes put the vehicle.
    #[test]
    fn a_three_range_fix_off_the_predicted_position_is_refused() {
        let st = FusionSettings::default();
        let (before, last) = (v2(3.638, 0.192), v2(3.59, 0.37));
        let flipped = v2(3.604, -0.43);
        let predicted = last + (last - before) * (0.121 / 0.103);
        let e = plausible_step(&st, last, flipped, 0.121, 3, 1.27, Some(predicted)).unwrap_err();
        assert!(matches!(e, FusionError::OffPrediction { .. }), "{e}");
        assert!(e.to_string().contains("1.0"), "{e}");
        // Without the prediction it passes the flyable distance: the old gate let it in.
        assert!(plausible_step(&st, last, flipped, 0.121, 3, 1.27, None).is_ok());
        // The true position, and any fix from 4 ranges, are not judged on the prediction.
        let truth = v2(3.586, 0.623);
        assert!(plausible_step(&st, last, truth, 0.121, 3, 1.27, Some(predicted)).is_ok());
        assert!(plausible_step(&st, last, flipped, 0.121, 4, 1.27, Some(predicted)).is_ok());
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
