//! The one transform between the planner's map frame and the autopilot's local NED frame.
//!
//! The map frame is right-handed in the plane (x, y metres, heights up from the anchors'
//! plane); the autopilot's LOCAL_NED frame is x north, y east, z down. Everything crossing the
//! MAVLink boundary goes through [`NedFromMap`], written once, so a frame mistake reads wrong
//! on the page (`ned_from_map` applied to a map point gives a NED point).

use crate::math::geometry::Vec2;
use nalgebra::Matrix2;

/// Map frame to local NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedFromMap {
    /// Heading of the map x axis, degrees clockwise from north (90: x points east).
    pub map_x_heading_deg: f64,
    /// The map origin in local NED, metres.
    pub origin_north_m: f64,
    /// The map origin in local NED, metres.
    pub origin_east_m: f64,
    /// The anchors' plane in local NED (down, metres): height 0 in the map.
    pub plane_down_m: f64,
}

impl NedFromMap {
    /// The horizontal part as a matrix R with ned_ne = origin + R * map_xy.
    fn rotation(&self) -> Matrix2<f64> {
        let (s, c) = self.map_x_heading_deg.to_radians().sin_cos();
        // Unit map x is (north, east) = (cos h, sin h); map y is 90 deg counter-clockwise of
        // x, i.e. heading h - 90: (sin h, -cos h).
        Matrix2::new(c, s, s, -c)
    }

    /// A map point at `height_m` above the anchors' plane, in local NED [north, east, down].
    pub fn point(&self, p: Vec2, height_m: f64) -> [f64; 3] {
        let ne = self.rotation() * p;
        [
            self.origin_north_m + ne.x,
            self.origin_east_m + ne.y,
            self.plane_down_m - height_m,
        ]
    }

    /// The inverse: a local NED point to (map point, height above the plane).
    pub fn inverse_point(&self, ned: [f64; 3]) -> (Vec2, f64) {
        // R is its own inverse (a reflection composed with a rotation, R R = I).
        let r = self.rotation();
        let map = r * Vec2::new(ned[0] - self.origin_north_m, ned[1] - self.origin_east_m);
        (map, self.plane_down_m - ned[2])
    }

    /// A horizontal vector in local NED (north, east), e.g. a velocity, in the map frame.
    pub fn map_vector(&self, ne: Vec2) -> Vec2 {
        self.rotation().transpose() * ne
    }

    /// A horizontal covariance in the map frame, expressed in NED (north, east).
    pub fn covariance(&self, map_cov: &Matrix2<f64>) -> Matrix2<f64> {
        let r = self.rotation();
        r * map_cov * r.transpose()
    }

    /// A yaw in the map frame (radians, counter-clockwise from map x) as a NED yaw (radians,
    /// clockwise from north).
    pub fn yaw(&self, map_yaw: f64) -> f64 {
        let y = self.map_x_heading_deg.to_radians() - map_yaw;
        y.sin().atan2(y.cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(h: f64) -> NedFromMap {
        NedFromMap {
            map_x_heading_deg: h,
            origin_north_m: 10.0,
            origin_east_m: -5.0,
            plane_down_m: 0.5,
        }
    }

    #[test]
    fn east_north_map_goes_to_ned() {
        // x east, y north (heading 90): map (1, 2) is 2 m north and 1 m east of the origin.
        let p = t(90.0).point(Vec2::new(1.0, 2.0), 1.5);
        assert!((p[0] - 12.0).abs() < 1e-12);
        assert!((p[1] - -4.0).abs() < 1e-12);
        assert!((p[2] - -1.0).abs() < 1e-12);
        // x north (heading 0): map y points west.
        let q = t(0.0).point(Vec2::new(1.0, 2.0), 0.0);
        assert!((q[0] - 11.0).abs() < 1e-12);
        assert!((q[1] - -7.0).abs() < 1e-12);
    }

    #[test]
    fn a_ned_velocity_in_the_map_frame() {
        // x east (heading 90): moving north is map +y, moving east map +x.
        let v = t(90.0).map_vector(Vec2::new(1.0, 0.0));
        assert!((v - Vec2::new(0.0, 1.0)).norm() < 1e-12, "{v:?}");
        for h in [0.0, 37.0, 200.0] {
            let tr = t(h);
            let m = Vec2::new(0.7, -1.3);
            let ned = tr.point(m, 0.0);
            let o = tr.point(Vec2::zeros(), 0.0);
            let back = tr.map_vector(Vec2::new(ned[0] - o[0], ned[1] - o[1]));
            assert!((back - m).norm() < 1e-12, "heading {h}: {back:?}");
        }
    }

    #[test]
    fn inverse_and_covariance() {
        for h in [0.0, 37.0, 90.0, 200.0] {
            let tr = t(h);
            let p = Vec2::new(3.0, -4.0);
            let (back, z) = tr.inverse_point(tr.point(p, 2.0));
            assert!((back - p).norm() < 1e-9 && (z - 2.0).abs() < 1e-12);
            let c = Matrix2::new(0.04, 0.01, 0.01, 0.09);
            let n = tr.covariance(&c);
            // Trace and determinant are frame invariants.
            assert!((n.trace() - c.trace()).abs() < 1e-12);
            assert!((n.determinant() - c.determinant()).abs() < 1e-12);
        }
        // The map x axis along north-east is NED yaw 45 deg.
        assert!((t(45.0).yaw(0.0) - 45f64.to_radians()).abs() < 1e-12);
    }
}
