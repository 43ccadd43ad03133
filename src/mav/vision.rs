//! The vision position messages that carry the UWB fix to the autopilot's EKF, beside the
//! other message builders of [`crate::mav`]: VISION_POSITION_ESTIMATE (#102) or ODOMETRY
//! (#331), local NED, with the fix's covariance.

use mavlink::dialects::common::*;
use serde::{Deserialize, Serialize};

/// How the fused position reaches the autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VisionMessage {
    /// VISION_POSITION_ESTIMATE (#102).
    VisionPositionEstimate,
    /// ODOMETRY (#331).
    Odometry,
}

/// The upper triangle (21 entries, row-major) of a 6x6 pose covariance with x, y, z variances
/// and cross terms from `ned_cov` (north, east), `var_down`, and angles unknown.
pub fn pose_covariance(ned_cov: &nalgebra::Matrix2<f64>, var_down: f64) -> [f32; 21] {
    let mut c = [0f32; 21];
    c[0] = ned_cov[(0, 0)] as f32;
    c[1] = ned_cov[(0, 1)] as f32;
    c[6] = ned_cov[(1, 1)] as f32;
    c[11] = var_down as f32;
    // Roll, pitch, yaw not estimated: a large variance keeps any consumer from trusting them.
    c[15] = 1e3;
    c[18] = 1e3;
    c[20] = 1e3;
    c
}

/// The vision message of `kind` for a fix at `ned` (metres, local NED) at `usec` (the
/// core's clock, microseconds), with the pose covariance `cov` ([`pose_covariance`]) and the
/// estimator's reset counter. Attitude and velocities are unknown (NaN, as both autopilots
/// read "not estimated").
pub fn vision_message(
    kind: VisionMessage,
    usec: u64,
    ned: [f64; 3],
    cov: [f32; 21],
    reset_counter: u8,
) -> MavMessage {
    match kind {
        VisionMessage::VisionPositionEstimate => {
            MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
                usec,
                x: ned[0] as f32,
                y: ned[1] as f32,
                z: ned[2] as f32,
                roll: 0.0,
                pitch: 0.0,
                yaw: 0.0,
                covariance: cov,
                reset_counter,
            })
        }
        VisionMessage::Odometry => MavMessage::ODOMETRY(ODOMETRY_DATA {
            time_usec: usec,
            x: ned[0] as f32,
            y: ned[1] as f32,
            z: ned[2] as f32,
            q: [f32::NAN, 0.0, 0.0, 0.0],
            vx: f32::NAN,
            vy: f32::NAN,
            vz: f32::NAN,
            rollspeed: f32::NAN,
            pitchspeed: f32::NAN,
            yawspeed: f32::NAN,
            pose_covariance: cov,
            velocity_covariance: {
                let mut v = [0f32; 21];
                v[0] = f32::NAN;
                v
            },
            frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            reset_counter,
            estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
            quality: -1,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_messages_carry_the_fix_and_its_covariance() {
        let cov = pose_covariance(&nalgebra::Matrix2::new(0.01, 0.002, 0.002, 0.04), 100.0);
        assert_eq!(
            (cov[0], cov[1], cov[6], cov[11]),
            (0.01, 0.002, 0.04, 100.0)
        );
        let ned = [1.5, -2.0, -3.0];
        match vision_message(VisionMessage::VisionPositionEstimate, 7, ned, cov, 2) {
            MavMessage::VISION_POSITION_ESTIMATE(d) => {
                assert_eq!(
                    (d.usec, d.x, d.y, d.z, d.reset_counter),
                    (7, 1.5, -2.0, -3.0, 2)
                );
                assert_eq!(d.covariance, cov);
            }
            m => panic!("{m:?}"),
        }
        match vision_message(VisionMessage::Odometry, 7, ned, cov, 2) {
            MavMessage::ODOMETRY(d) => {
                assert_eq!((d.time_usec, d.x, d.y, d.z), (7, 1.5, -2.0, -3.0));
                assert_eq!(d.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
                assert!(d.q[0].is_nan() && d.vx.is_nan());
                assert_eq!(d.pose_covariance, cov);
            }
            m => panic!("{m:?}"),
        }
    }
}
