//! The dropped anchors' estimates over time, from the flight record's `anchors` rows (written
//! whenever the map changes): one small panel per dropped anchor with the track of its
//! estimates, the first one (the drop estimate), the last with its 95 % covariance ellipse, and
//! in SITL the true position; plus the figures the review's table shows.

use crate::math::geometry::Vec2;
use crate::record::{AnchorSource, Record};
use crate::tools::plot::{Svg, palette};
use std::fmt::Write as _;

/// Scale of a 2-D covariance ellipse holding 95 % (the chi-square 95 % quantile with 2 degrees
/// of freedom is 5.991).
const CHI2_95_2DOF: f64 = 5.991;

/// One dropped anchor's estimates over the flight.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorTrack {
    /// Short address.
    pub id: String,
    /// (time, position, covariance [xx, xy, yy] when logged) in record order.
    pub points: Vec<(f64, Vec2, Option<[f64; 3]>)>,
}

impl AnchorTrack {
    /// The last estimate.
    pub fn last(&self) -> (f64, Vec2, Option<[f64; 3]>) {
        *self.points.last().expect("a track has a point")
    }

    /// The last covariance's root trace (the 1-sigma radius), metres.
    pub fn sigma_m(&self) -> Option<f64> {
        self.points
            .iter()
            .rev()
            .find_map(|p| p.2)
            .map(|c| (c[0] + c[2]).max(0.0).sqrt())
    }
}

/// The tracks of every dropped anchor in the record, in first-logged order.
pub fn tracks<'a>(recs: impl IntoIterator<Item = &'a Record>) -> Vec<AnchorTrack> {
    let mut out: Vec<AnchorTrack> = Vec::new();
    for r in recs {
        let Record::Anchors { t, anchors } = r else {
            continue;
        };
        for a in anchors
            .iter()
            .filter(|a| a.source != AnchorSource::Surveyed)
        {
            let id = a.id.to_string();
            let p = Vec2::new(a.x, a.y);
            let k = match out.iter().position(|x| x.id == id) {
                Some(k) => k,
                None => {
                    out.push(AnchorTrack {
                        id,
                        points: Vec::new(),
                    });
                    out.len() - 1
                }
            };
            let tr = &mut out[k];
            if tr.points.last().is_none_or(|l| l.1 != p || l.2 != a.cov) {
                tr.points.push((*t, p, a.cov));
            }
        }
    }
    out
}

/// The ellipse `(p - c)' C^-1 (p - c) = k2` as a closed polyline in map coordinates.
fn ellipse(c: Vec2, cov: [f64; 3], k2: f64) -> Vec<Vec2> {
    let (a, b, d) = (cov[0], cov[1], cov[2]);
    // Eigen-decomposition of [[a, b], [b, d]].
    let mean = 0.5 * (a + d);
    let diff = (0.25 * (a - d).powi(2) + b * b).sqrt();
    let (l1, l2) = ((mean + diff).max(0.0), (mean - diff).max(0.0));
    let theta = 0.5 * (2.0 * b).atan2(a - d);
    let (r1, r2) = ((l1 * k2).sqrt(), (l2 * k2).sqrt());
    (0..=48)
        .map(|i| {
            let s = i as f64 / 48.0 * std::f64::consts::TAU;
            let (x, y) = (r1 * s.cos(), r2 * s.sin());
            c + Vec2::new(
                x * theta.cos() - y * theta.sin(),
                x * theta.sin() + y * theta.cos(),
            )
        })
        .collect()
}

/// Small multiples, one panel per track, `per_row` to a row of `width` pixels: each panel is
/// centred on the last estimate and scaled to hold the track, the ellipse and the truth.
pub fn panels(tracks: &[AnchorTrack], truth: &[(String, f64, f64)], width: f64) -> String {
    let per_row = 6usize;
    let cell = width / per_row as f64;
    let rows = tracks.len().div_ceil(per_row).max(1);
    let height = rows as f64 * (cell + 18.0) + 30.0;
    let mut svg = Svg::new(width, height);
    svg.text(
        width / 2.0,
        16.0,
        13.0,
        "middle",
        "Dropped anchors: estimates over time (blue, from the drop estimate o), last with its 95 % ellipse, true position (black square)",
    );
    for (k, tr) in tracks.iter().enumerate() {
        let (col, row) = (k % per_row, k / per_row);
        let (ox, oy) = (col as f64 * cell, 30.0 + row as f64 * (cell + 18.0));
        let (_, last, _) = tr.last();
        let cov = tr.points.iter().rev().find_map(|p| p.2);
        let ell = cov
            .map(|c| ellipse(last, c, CHI2_95_2DOF))
            .unwrap_or_default();
        let tru = truth
            .iter()
            .find(|t| t.0 == tr.id)
            .map(|t| Vec2::new(t.1, t.2));
        let span = tr
            .points
            .iter()
            .map(|p| p.1)
            .chain(ell.iter().copied())
            .chain(tru)
            .map(|p| (p - last).abs().max())
            .fold(0.02f64, f64::max)
            * 1.15;
        let half = cell / 2.0 - 8.0;
        let px = |p: Vec2| {
            (
                ox + cell / 2.0 + (p.x - last.x) / span * half,
                oy + cell / 2.0 - (p.y - last.y) / span * half,
            )
        };
        svg.rect(
            ox + 4.0,
            oy + 4.0,
            cell - 8.0,
            cell - 8.0,
            "#fafafa",
            Some("#ccc"),
        );
        let pts: Vec<(f64, f64)> = tr.points.iter().map(|p| px(p.1)).collect();
        svg.polyline(&pts, palette::BLUE, 1.0, None);
        let (fx, fy) = px(tr.points[0].1);
        svg.circle(fx, fy, 3.0, "none", palette::GREEN);
        let e: Vec<(f64, f64)> = ell.iter().map(|p| px(*p)).collect();
        svg.polyline(&e, palette::ORANGE, 1.2, None);
        let (lx, ly) = px(last);
        svg.circle(lx, ly, 2.5, palette::ORANGE, palette::BLACK);
        let mut label = format!("{} ±{:.0} cm", tr.id, span * 100.0);
        if let Some(t) = tru {
            let (tx, ty) = px(t);
            svg.rect(tx - 2.5, ty - 2.5, 5.0, 5.0, palette::BLACK, None);
            let _ = write!(label, ", err {:.1} cm", (last - t).norm() * 100.0);
        }
        svg.text(ox + cell / 2.0, oy + cell + 10.0, 10.0, "middle", &label);
    }
    svg.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::addr::ShortAddr;
    use crate::record::AnchorRow;

    fn row(id: u16, x: f64, y: f64, source: AnchorSource, cov: Option<[f64; 3]>) -> AnchorRow {
        AnchorRow {
            id: ShortAddr(id),
            x,
            y,
            source,
            cov,
        }
    }

    #[test]
    fn tracks_follow_the_dropped_anchors_and_skip_repeats() {
        let recs = vec![
            Record::Anchors {
                t: 1.0,
                anchors: vec![row(1, 0.0, 0.0, AnchorSource::Surveyed, None)],
            },
            Record::Anchors {
                t: 2.0,
                anchors: vec![
                    row(1, 0.0, 0.0, AnchorSource::Surveyed, None),
                    row(0x5001, 10.0, 1.0, AnchorSource::Dropped, None),
                ],
            },
            Record::Anchors {
                t: 3.0,
                anchors: vec![
                    row(
                        0x5001,
                        10.02,
                        1.0,
                        AnchorSource::Joint,
                        Some([4e-4, 0.0, 1e-4]),
                    ),
                    row(0x5002, 20.0, 1.0, AnchorSource::Dropped, None),
                ],
            },
            Record::Anchors {
                t: 4.0,
                anchors: vec![row(
                    0x5001,
                    10.02,
                    1.0,
                    AnchorSource::Joint,
                    Some([4e-4, 0.0, 1e-4]),
                )],
            },
        ];
        let t = tracks(&recs);
        assert_eq!(t.len(), 2);
        assert_eq!(t[0].id, "5001");
        assert_eq!(
            t[0].points.len(),
            2,
            "the repeat at t = 4 is not a new point"
        );
        assert_eq!(t[0].last().0, 3.0);
        assert!((t[0].sigma_m().unwrap() - 5e-4f64.sqrt()).abs() < 1e-12);
        assert_eq!(t[1].sigma_m(), None);
        let svg = panels(&t, &[("5001".into(), 10.0, 1.0)], 900.0);
        assert!(svg.contains("5001") && svg.contains("err 2.0 cm"), "{svg}");
    }

    #[test]
    fn the_ellipse_has_the_covariances_axes() {
        // sigma_x 0.2, sigma_y 0.1, no correlation: semi-axes sqrt(5.991) * (0.2, 0.1).
        let e = ellipse(Vec2::zeros(), [0.04, 0.0, 0.01], CHI2_95_2DOF);
        let xmax = e.iter().map(|p| p.x.abs()).fold(0.0, f64::max);
        let ymax = e.iter().map(|p| p.y.abs()).fold(0.0, f64::max);
        assert!((xmax - 0.2 * CHI2_95_2DOF.sqrt()).abs() < 1e-9, "{xmax}");
        assert!((ymax - 0.1 * CHI2_95_2DOF.sqrt()).abs() < 2e-3, "{ymax}");
        // Rotated 45 degrees by a positive correlation: the long axis along x = y.
        let e = ellipse(Vec2::zeros(), [0.025, 0.015, 0.025], 1.0);
        let far = e.iter().copied().fold(
            Vec2::zeros(),
            |a, p| if p.norm() > a.norm() { p } else { a },
        );
        assert!((far.x.abs() - far.y.abs()).abs() < 1e-3, "{far:?}");
        assert!((far.norm() - 0.2).abs() < 1e-3, "{}", far.norm());
    }
}
