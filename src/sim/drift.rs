//! Dead reckoning: what a drive's own odometry would have said.
//!
//! A real mapping drive arrives in the frame of its LiDAR or wheel
//! odometry, which starts at the identity and drifts. `simulate
//! --odometry-drift PCT` writes such poses beside the truth, so that
//! anchoring can be measured against it.
//!
//! The model is the one KITTI's odometry metric describes: per metre
//! driven, a heading (yaw) bias, a smaller tilt (pitch and roll) bias and
//! a scale error, plus a random walk on each. The yaw bias dominates, as it
//! does for LiDAR odometry: it turns a straight street into an arc. Its
//! size is set so that over a 400 m stretch (the middle of KITTI's
//! 100–800 m segments) the end drifts by about `pct` % of the distance,
//! with the scale error adding a third of that along the track.

use crate::pose::Pose;
use crate::rng::Rng;
use nalgebra::UnitQuaternion;

/// The segment length (m) the drift percentage is calibrated on.
const SEGMENT_M: f64 = 400.0;

/// Poses from the true poses' increments, each increment perturbed, the
/// first pose the identity. `pct` is the drift in percent of the distance
/// travelled; `seed` picks the biases' signs and the random walk.
pub fn dead_reckoning(truth: &[Pose], pct: f64, seed: u64) -> Vec<Pose> {
    let mut rng = Rng::new(seed ^ 0x0D0_D0D0);
    let mut sign = || if rng.chance(0.5) { 1.0 } else { -1.0 };
    let rate = pct / 100.0;
    // lateral error β L² / 2 over L: β L / 2 of the distance
    let yaw_bias = sign() * 2.0 * rate / SEGMENT_M;
    let (pitch_bias, roll_bias) = (sign() * yaw_bias.abs() / 4.0, sign() * yaw_bias.abs() / 8.0);
    let scale = 1.0 + sign() * rate / 3.0;
    let mut rng = Rng::new(seed ^ 0xD21F7);
    let mut out = Vec::with_capacity(truth.len());
    let mut at = Pose::identity();
    for (k, pose) in truth.iter().enumerate() {
        if k > 0 {
            let step = truth[k - 1].inverse() * *pose;
            let d = step.translation().norm();
            // a random walk of a tenth of the bias per √m, on each axis
            let mut walk =
                |bias: f64| bias * d + 0.1 * yaw_bias.abs() * d.sqrt() * rng.normal() as f64;
            let err = UnitQuaternion::from_euler_angles(
                walk(roll_bias),
                walk(pitch_bias),
                walk(yaw_bias),
            );
            let t = step.translation() * scale;
            let noisy = Pose::from_parts(t, step.0.rotation * err);
            at = at * noisy;
        }
        out.push(at);
    }
    out
}

/// The end-point drift of `odometry` against `truth` once both start at
/// the identity, as a share of the distance travelled.
pub fn end_drift(truth: &[Pose], odometry: &[Pose]) -> (f64, f64) {
    let (Some(t0), Some(tn), Some(on)) = (truth.first(), truth.last(), odometry.last()) else {
        return (0.0, 0.0);
    };
    let truth_end = t0.inverse() * *tn;
    let metres = (truth_end.translation() - on.translation()).norm();
    let length: f64 = truth
        .windows(2)
        .map(|w| (w[1].translation() - w[0].translation()).norm())
        .sum();
    (metres, metres / length.max(1e-9))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// A straight 1 km drive at 1 % drifts by metres, not centimetres or
    /// hundreds of metres, and starts at the identity.
    #[test]
    fn drift_is_about_the_asked_share() {
        let truth: Vec<Pose> = (0..1000)
            .map(|i| Pose::from_parts(Vector3::new(i as f64, 0.0, 0.0), UnitQuaternion::identity()))
            .collect();
        let odo = dead_reckoning(&truth, 1.0, 3);
        assert_eq!(odo[0], Pose::identity());
        let (m, share) = end_drift(&truth, &odo);
        assert!((0.004..0.06).contains(&share), "{m} m, {share}");
        let none = dead_reckoning(&truth, 0.0, 3);
        assert!(end_drift(&truth, &none).0 < 1e-6);
    }
}
