//! A loop closure: one of the session's keyframes registered onto another
//! keyframe, a map keyframe (inter-session) or one of its own
//! (intra-session), with the relative pose and ICP's confidence.

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::descriptor::CoarsePose;
use crate::pose::Pose;

/// What a closure's keyframe was registered onto.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Target {
    /// A keyframe of the anchored map, fixed, at its map-frame pose.
    Map {
        keyframe: u64,
        #[serde(skip)]
        pose: Pose,
    },
    /// Another keyframe of the same session, by its place in the session.
    Session(usize),
}

/// One verified closure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Closure {
    /// The session keyframe, by its place in the session (0-based).
    pub from: usize,
    pub target: Target,
    /// `from`'s frame → the target's frame (ICP's answer).
    #[serde(skip)]
    pub relative: Pose,
    /// ICP's confidence, in [0, 1].
    pub confidence: f64,
}

impl Closure {
    pub fn is_inter(&self) -> bool {
        matches!(self.target, Target::Map { .. })
    }

    /// Where an inter-session closure puts its keyframe in the map frame.
    pub fn map_pose_of_from(&self) -> Option<Pose> {
        match self.target {
            Target::Map { pose, .. } => Some(pose * self.relative),
            Target::Session(_) => None,
        }
    }

    /// The closure's pose error against `poses` (the session's map-frame
    /// poses): metres and degrees between what it says and what they say.
    pub fn error(&self, poses: &[Pose]) -> (f64, f64) {
        let from = poses[self.from];
        let said = match self.target {
            Target::Map { pose, .. } => from.inverse() * pose * self.relative,
            Target::Session(to) => self.relative.inverse() * poses[to].inverse() * from,
        };
        // `said` is the identity when the closure and the poses agree
        (said.translation().norm(), said.rotation_angle_deg())
    }
}

/// Whether a closure agrees with `poses` within `metres` and `degrees`.
pub fn agrees(c: &Closure, poses: &[Pose], metres: f64, degrees: f64) -> bool {
    let (m, deg) = c.error(poses);
    m <= metres && deg <= degrees
}

/// ICP's starting pose from a descriptor's coarse pose (query frame →
/// candidate frame): its yaw, and its x, y when the descriptor has them
/// (RING does; Scan Context has the yaw alone).
pub fn initial(coarse: &CoarsePose) -> Pose {
    Pose::from_parts(
        Vector3::new(
            coarse.x.unwrap_or(0.0) as f64,
            coarse.y.unwrap_or(0.0) as f64,
            0.0,
        ),
        UnitQuaternion::from_euler_angles(0.0, 0.0, coarse.yaw as f64),
    )
}
