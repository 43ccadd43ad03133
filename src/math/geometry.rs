//! Plane geometry in the map frame: x east, y north, metres.
//!
//! Everything the planner and the estimators need of the plane: points, polylines, resampling at
//! a spacing, arc length, the local perpendicular and distance to a segment. No I/O, no
//! allocation except where a new polyline is returned.

use nalgebra::Vector2;

/// A point or displacement in the map frame (x east, y north), metres.
pub type Vec2 = Vector2<f64>;

/// Shorthand constructor for a map-frame point.
#[inline]
pub fn v2(x: f64, y: f64) -> Vec2 {
    Vec2::new(x, y)
}

/// True when both coordinates are finite numbers.
#[inline]
pub fn is_finite(p: &Vec2) -> bool {
    p.x.is_finite() && p.y.is_finite()
}

/// Distance from `p` to the closed segment `a`-`b`, metres. A degenerate segment (a == b) is a
/// point.
pub fn distance_to_segment(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    (p - closest_point_on_segment(p, a, b)).norm()
}

/// The point of the closed segment `a`-`b` nearest to `p`.
pub fn closest_point_on_segment(p: Vec2, a: Vec2, b: Vec2) -> Vec2 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    if len2 == 0.0 {
        return a;
    }
    let t = ((p - a).dot(&ab) / len2).clamp(0.0, 1.0);
    a + ab * t
}

/// The left-hand unit normal of direction `d` (rotated +90 degrees, counter-clockwise), or
/// `None` for a zero direction.
pub fn left_normal(d: Vec2) -> Option<Vec2> {
    let n = d.norm();
    if n == 0.0 || !n.is_finite() {
        None
    } else {
        Some(v2(-d.y / n, d.x / n))
    }
}

/// Length of the polyline through `points` (0 for fewer than two), metres.
pub fn arc_length(points: &[Vec2]) -> f64 {
    points.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

/// An open polyline in the map frame: consecutive vertices joined by straight segments.
///
/// Invariant: at least one vertex, every coordinate finite.
#[derive(Debug, Clone, PartialEq)]
pub struct Polyline {
    points: Vec<Vec2>,
}

/// Why a polyline could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolylineError {
    /// No vertex at all.
    #[error("a path needs at least one point")]
    Empty,
    /// Vertex `index` has a NaN or infinite coordinate.
    #[error("path point {index} is not finite ({x}, {y})")]
    NotFinite { index: usize, x: f64, y: f64 },
}

impl Polyline {
    /// Build a polyline from its vertices (map frame, metres).
    pub fn new(points: Vec<Vec2>) -> Result<Self, PolylineError> {
        if points.is_empty() {
            return Err(PolylineError::Empty);
        }
        if let Some((index, p)) = points.iter().enumerate().find(|(_, p)| !is_finite(p)) {
            return Err(PolylineError::NotFinite {
                index,
                x: p.x,
                y: p.y,
            });
        }
        Ok(Self { points })
    }

    /// The vertices.
    pub fn points(&self) -> &[Vec2] {
        &self.points
    }

    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: a polyline has at least one vertex.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Total length, metres.
    pub fn length(&self) -> f64 {
        arc_length(&self.points)
    }

    /// Cumulative arc length at each vertex (first is 0), metres.
    pub fn cumulative_lengths(&self) -> Vec<f64> {
        let mut acc = 0.0;
        let mut out = Vec::with_capacity(self.points.len());
        out.push(0.0);
        for w in self.points.windows(2) {
            acc += (w[1] - w[0]).norm();
            out.push(acc);
        }
        out
    }

    /// The point at arc length `s` from the start, clamped to the ends.
    pub fn point_at(&self, s: f64) -> Vec2 {
        if s <= 0.0 {
            return self.points[0];
        }
        let mut acc = 0.0;
        for w in self.points.windows(2) {
            let seg = (w[1] - w[0]).norm();
            if acc + seg >= s && seg > 0.0 {
                return w[0] + (w[1] - w[0]) * ((s - acc) / seg);
            }
            acc += seg;
        }
        *self.points.last().expect("polyline is never empty")
    }

    /// Resample at a fixed arc-length spacing (metres, > 0): the first vertex, then one point
    /// every `spacing` metres along the path, then the last vertex (so the ends are kept and no
    /// two consecutive points are more than `spacing` apart). Corners between samples are cut;
    /// use `densify` to keep every vertex.
    pub fn resample(&self, spacing: f64) -> Polyline {
        assert!(spacing > 0.0 && spacing.is_finite(), "spacing must be > 0");
        let total = self.length();
        let mut out = Vec::with_capacity((total / spacing) as usize + 2);
        let mut s = 0.0;
        while s < total {
            out.push(self.point_at(s));
            s += spacing;
        }
        out.push(*self.points.last().expect("polyline is never empty"));
        if out.len() >= 2 && (out[out.len() - 1] - out[out.len() - 2]).norm() < 1e-9 {
            out.remove(out.len() - 2);
        }
        Polyline { points: out }
    }

    /// Insert points so that no segment is longer than `max_step` metres, keeping every vertex
    /// (corners are not cut).
    pub fn densify(&self, max_step: f64) -> Polyline {
        assert!(
            max_step > 0.0 && max_step.is_finite(),
            "max_step must be > 0"
        );
        let mut out = Vec::with_capacity(self.points.len());
        out.push(self.points[0]);
        for w in self.points.windows(2) {
            let d = w[1] - w[0];
            let n = (d.norm() / max_step).ceil().max(1.0) as usize;
            for k in 1..=n {
                out.push(w[0] + d * (k as f64 / n as f64));
            }
        }
        Polyline { points: out }
    }

    /// Unit left normal of the path at vertex `i`: of the bisector of the adjacent segments at
    /// an inner vertex, of the single segment at an end. `None` when the path has no length
    /// around `i`.
    pub fn perpendicular_at(&self, i: usize) -> Option<Vec2> {
        let n = self.points.len();
        if n < 2 || i >= n {
            return None;
        }
        let before = if i > 0 {
            (self.points[i] - self.points[i - 1]).try_normalize(0.0)
        } else {
            None
        };
        let after = if i + 1 < n {
            (self.points[i + 1] - self.points[i]).try_normalize(0.0)
        } else {
            None
        };
        let dir = match (before, after) {
            (Some(b), Some(a)) => {
                let s = a + b;
                if s.norm() < 1e-12 { a } else { s }
            }
            (Some(b), None) => b,
            (None, Some(a)) => a,
            (None, None) => return None,
        };
        left_normal(dir)
    }

    /// Distance from `p` to the polyline, metres.
    pub fn distance_to(&self, p: Vec2) -> f64 {
        if self.points.len() == 1 {
            return (p - self.points[0]).norm();
        }
        self.points
            .windows(2)
            .map(|w| distance_to_segment(p, w[0], w[1]))
            .fold(f64::INFINITY, f64::min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn length_and_point_at() {
        let p = Polyline::new(vec![v2(0.0, 0.0), v2(3.0, 0.0), v2(3.0, 4.0)]).unwrap();
        assert_eq!(p.length(), 7.0);
        assert_eq!(p.cumulative_lengths(), vec![0.0, 3.0, 7.0]);
        assert_eq!(p.point_at(1.5), v2(1.5, 0.0));
        assert_eq!(p.point_at(5.0), v2(3.0, 2.0));
        assert_eq!(p.point_at(-1.0), v2(0.0, 0.0));
        assert_eq!(p.point_at(99.0), v2(3.0, 4.0));
    }

    #[test]
    fn resample_keeps_ends_and_spacing() {
        let p = Polyline::new(vec![v2(0.0, 0.0), v2(10.0, 0.0)]).unwrap();
        let r = p.resample(3.0);
        let xs: Vec<f64> = r.points().iter().map(|q| q.x).collect();
        assert_eq!(xs, vec![0.0, 3.0, 6.0, 9.0, 10.0]);
        let r = p.resample(2.5);
        assert_eq!(r.len(), 5);
        assert_eq!(*r.points().last().unwrap(), v2(10.0, 0.0));
    }

    #[test]
    fn densify_keeps_corners() {
        let p = Polyline::new(vec![v2(0.0, 0.0), v2(1.0, 0.0), v2(1.0, 1.0)]).unwrap();
        let d = p.densify(0.4);
        assert!(d.points().contains(&v2(1.0, 0.0)));
        assert!(
            d.points()
                .windows(2)
                .all(|w| (w[1] - w[0]).norm() <= 0.4 + 1e-12)
        );
        assert_eq!(d.len(), 7);
    }

    #[test]
    fn perpendicular_is_left_normal() {
        let p = Polyline::new(vec![v2(0.0, 0.0), v2(1.0, 0.0), v2(1.0, 1.0)]).unwrap();
        assert_eq!(p.perpendicular_at(0).unwrap(), v2(0.0, 1.0));
        let mid = p.perpendicular_at(1).unwrap();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert!((mid - v2(-s, s)).norm() < 1e-12);
        assert_eq!(p.perpendicular_at(2).unwrap(), v2(-1.0, 0.0));
    }

    #[test]
    fn segment_distance() {
        let a = v2(0.0, 0.0);
        let b = v2(10.0, 0.0);
        assert_eq!(distance_to_segment(v2(5.0, 3.0), a, b), 3.0);
        assert_eq!(distance_to_segment(v2(-3.0, 4.0), a, b), 5.0);
        assert_eq!(distance_to_segment(v2(13.0, 4.0), a, b), 5.0);
        assert_eq!(distance_to_segment(v2(1.0, 1.0), a, a), 2f64.sqrt());
    }

    #[test]
    fn rejects_bad_input() {
        assert_eq!(Polyline::new(vec![]), Err(PolylineError::Empty));
        assert!(matches!(
            Polyline::new(vec![v2(0.0, 0.0), v2(f64::NAN, 1.0)]),
            Err(PolylineError::NotFinite { index: 1, .. })
        ));
    }
}
