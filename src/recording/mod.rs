//! A ROS 2 recording as a mapping session: every scan of one PointCloud2
//! topic, with the LiDAR's pose in the map frame at the scan's stamp.
//!
//! Poses come from a TUM or KITTI file (with its times), or from a topic of
//! the same bag: `nav_msgs/msg/Odometry`, `geometry_msgs/msg/PoseStamped`,
//! or `tf2_msgs/msg/TFMessage` walked from frame A to frame B
//! (`--frames map:base_link`, through any chain of `/tf` and `/tf_static`
//! edges). The body frame's pose is composed with the static LiDAR
//! extrinsic, from `/tf_static` (body → the cloud's `frame_id`) or given.
//! Between two poses the pose is interpolated (slerp); a scan inside a gap
//! longer than `max_gap` is refused, since a pose guessed across seconds
//! of driving puts the keyframe in the wrong place, which is worse than
//! not ingesting. Scans before the first or after the last pose are
//! skipped and counted: recorders start the LiDAR before the odometry.
//!
//!
//! - [`bag`]: a bag opened for ingest (its poses read, its scans
//!   streamed), and the writer `simulate --mcap` uses, beside it;
//! - [`tf`]: the transform tree;
//! - [`poses`]: pose files with their times;
//! - [`spacing`]: which scans become keyframes (`--every`), for folders
//!   too.

pub mod bag;
pub mod poses;
pub mod spacing;
pub mod tf;

use std::path::PathBuf;

use crate::cloud::PointCloud;
use crate::pose::Pose;

pub use bag::{
    BODY_FRAME, BagFrame, BagReport, LIDAR_FRAME, MAP_FRAME, Recording, dataset_frames,
    simulated_extrinsic, write_bag,
};
pub use poses::read_timed_poses;
pub use spacing::Spacing;

/// The static transforms' topic, by ROS convention.
pub const TF_STATIC: &str = "/tf_static";

/// Where the poses come from.
#[derive(Debug, Clone)]
pub enum PoseSource {
    /// A TUM file, or a KITTI file with a times file (one time a line).
    File {
        poses: PathBuf,
        times: Option<PathBuf>,
    },
    /// An Odometry, PoseStamped or TFMessage topic of the bag.
    Topic(String),
    /// The bag's one Odometry or PoseStamped topic.
    Auto,
}

/// What to ingest from a bag.
#[derive(Debug, Clone)]
pub struct RecordingSpec {
    pub bag: PathBuf,
    /// The PointCloud2 topic; the bag's only one when `None`.
    pub topic: Option<String>,
    pub poses: PoseSource,
    /// Parent and child frame of the pose wanted (`map`, `base_link`):
    /// needed for TF, a check for Odometry.
    pub frames: Option<(String, String)>,
    /// The LiDAR's pose in the body frame, instead of `/tf_static`'s.
    pub extrinsic: Option<Pose>,
    /// Keep a keyframe every so many metres travelled (all scans if none).
    pub every: Option<f64>,
    /// The longest stretch between two poses to interpolate across (s).
    pub max_gap: f64,
    /// Read a bag cut short up to its last whole message.
    pub salvage: bool,
}

/// `--max-gap`'s default: odometry runs at 10 Hz or more, so half a second
/// is five missed messages.
pub const DEFAULT_MAX_GAP_S: f64 = 0.5;

/// One scan to keep, in the map frame's terms.
#[derive(Debug, Clone)]
pub struct Keyframe {
    pub cloud: PointCloud,
    /// The LiDAR's pose in the map frame.
    pub pose: Pose,
    /// The scan's stamp, in seconds.
    pub time: f64,
    /// The scan's index on its topic.
    pub index: u64,
}

/// Why a scan was not kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skip {
    /// Closer than `every` metres to the last keyframe.
    Spacing,
    /// Before the first or after the last pose.
    NoPose,
    /// Not one finite point.
    Empty,
}

/// One scan read: kept or skipped.
pub enum Step {
    Keyframe(Keyframe),
    Skipped(Skip),
}

/// Counts of the scans that were not kept, for the report.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Skipped {
    pub spacing: u64,
    pub no_pose: u64,
    pub empty: u64,
}

impl Skipped {
    pub fn add(&mut self, s: Skip) {
        match s {
            Skip::Spacing => self.spacing += 1,
            Skip::NoPose => self.no_pose += 1,
            Skip::Empty => self.empty += 1,
        }
    }
}
