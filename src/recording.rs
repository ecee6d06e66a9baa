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
//! The bag is read twice: once for the poses (every pose topic message
//! must be known before the first scan can be interpolated), then once for
//! the scans, streamed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::io::bag::{Bag, BagInfo};
use crate::io::ros::{
    MessageType, PointCloud2, StampedPose, decode_odometry, decode_pose_stamped, decode_tf,
};
use crate::pose::{Pose, PoseAt, Trajectory};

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

/// Keeps a keyframe every `every` metres travelled. One rule for bags and
/// folders alike.
#[derive(Debug, Clone)]
pub struct Spacing {
    every: Option<f64>,
    last: Option<Vector3<f64>>,
    travelled: f64,
}

impl Spacing {
    pub fn new(every: Option<f64>) -> Result<Spacing> {
        if let Some(m) = every
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(Error::InvalidArgument(format!(
                "--every {m}: a distance in metres, 0 or more"
            )));
        }
        Ok(Spacing {
            every,
            last: None,
            travelled: 0.0,
        })
    }

    /// Whether the scan at `position` is kept. The distance is the path
    /// travelled through every scan, not the straight line to the last
    /// keyframe, so a loop back to the start still yields keyframes.
    pub fn keep(&mut self, position: Vector3<f64>) -> bool {
        let Some(every) = self.every else {
            return true;
        };
        let step = self.last.map_or(f64::INFINITY, |p| (position - p).norm());
        self.last = Some(position);
        self.travelled += step;
        if self.travelled >= every {
            self.travelled = 0.0;
            return true;
        }
        false
    }
}

/// A transform tree (`/tf` plus `/tf_static`): each child frame has one
/// parent, and each edge a time series of poses (or one static pose).
#[derive(Debug, Default)]
struct TfTree {
    edges: HashMap<String, Edge>,
}

#[derive(Debug)]
struct Edge {
    parent: String,
    track: Trajectory,
    fixed: Option<Pose>,
}

impl TfTree {
    fn add(&mut self, t: &StampedPose, fixed: bool) {
        let e = self
            .edges
            .entry(t.child_frame_id.clone())
            .or_insert_with(|| Edge {
                parent: t.header.frame_id.clone(),
                track: Trajectory {
                    poses: Vec::new(),
                    times: Some(Vec::new()),
                },
                fixed: None,
            });
        if fixed {
            e.fixed = Some(t.pose);
        } else if let Some(times) = e.track.times.as_mut() {
            times.push(t.header.seconds());
            e.track.poses.push(t.pose);
        }
    }

    fn sort(&mut self) {
        for e in self.edges.values_mut() {
            e.track = std::mem::take(&mut e.track).sorted_by_time();
        }
    }

    /// `frame`, its parent, its parent's parent, … up to its root.
    fn ancestors(&self, frame: &str) -> Vec<String> {
        let mut out = vec![frame.to_string()];
        while let Some(e) = self.edges.get(out.last().map_or("", |s| s.as_str())) {
            if out.contains(&e.parent) || out.len() > self.edges.len() {
                break; // a cycle: not a tree; the lookup fails below
            }
            out.push(e.parent.clone());
        }
        out
    }

    /// The pose of `child` in `parent`'s frame at time `t`.
    fn lookup(&self, parent: &str, child: &str, t: f64, max_gap: f64) -> Option<PoseAt> {
        let up_child = self.ancestors(child);
        let up_parent = self.ancestors(parent);
        let common = up_child.iter().find(|f| up_parent.contains(f))?;
        let chain = |from: &[String]| -> PoseAt {
            // the pose of from[0] in `common`'s frame
            let mut pose = Pose::identity();
            for f in from.iter().take_while(|f| *f != common) {
                let Some(e) = self.edges.get(f) else {
                    return PoseAt::Outside;
                };
                let step = match e.fixed {
                    Some(p) => p,
                    None => match e.track.at_time(t, max_gap) {
                        PoseAt::Found(p) => p,
                        other => return other,
                    },
                };
                pose = step * pose;
            }
            PoseAt::Found(pose)
        };
        Some(match (chain(&up_parent), chain(&up_child)) {
            (PoseAt::Found(p), PoseAt::Found(c)) => PoseAt::Found(p.inverse() * c),
            (PoseAt::Found(_), other) | (other, _) => other,
        })
    }
}

/// The poses a bag's scans are placed by.
enum Poses {
    /// The body's (or, for a file, the LiDAR's) pose by time.
    Track {
        track: Trajectory,
        /// The pose's child frame, when the messages say it.
        body: Option<String>,
        name: String,
    },
    /// `parent` → `child` through the transform tree.
    Tf {
        tree: TfTree,
        parent: String,
        child: String,
        topic: String,
    },
}

/// A bag opened for ingest: its scan topic chosen, its poses read.
pub struct Recording {
    bag: Bag,
    info: BagInfo,
    topic: String,
    poses: Poses,
    statics: TfTree,
    spec: RecordingSpec,
}

impl Recording {
    pub fn open(spec: RecordingSpec) -> Result<Recording> {
        let bag = Bag::open(&spec.bag)?.salvage(spec.salvage);
        let info = bag.info()?;
        let of_type = |t: MessageType| -> Vec<&str> {
            info.topics
                .iter()
                .filter(|x| MessageType::from_name(&x.kind) == Some(t))
                .map(|x| x.name.as_str())
                .collect()
        };
        let clouds = of_type(MessageType::PointCloud2);
        let topic = match &spec.topic {
            Some(t) => {
                let Some(found) = info.topics.iter().find(|x| &x.name == t) else {
                    return Err(Error::InvalidArgument(format!(
                        "{}: no topic {t}; the PointCloud2 topics are {clouds:?}",
                        spec.bag.display()
                    )));
                };
                if MessageType::from_name(&found.kind) != Some(MessageType::PointCloud2) {
                    return Err(Error::InvalidArgument(format!(
                        "{}: topic {t} holds {}, not sensor_msgs/msg/PointCloud2",
                        spec.bag.display(),
                        found.kind
                    )));
                }
                t.clone()
            }
            None => match clouds.as_slice() {
                [one] => one.to_string(),
                _ => {
                    return Err(Error::InvalidArgument(format!(
                        "{}: name the scans' topic with --topic; the PointCloud2 topics are {clouds:?}",
                        spec.bag.display()
                    )));
                }
            },
        };
        let has_static = info.topics.iter().any(|t| t.name == TF_STATIC);
        let pose_topic = match &spec.poses {
            PoseSource::File { .. } => None,
            PoseSource::Topic(t) => Some(t.clone()),
            PoseSource::Auto => {
                let mut c = of_type(MessageType::Odometry);
                c.extend(of_type(MessageType::PoseStamped));
                match c.as_slice() {
                    [one] => Some(one.to_string()),
                    _ => {
                        return Err(Error::InvalidArgument(format!(
                            "{}: give --poses FILE or --pose-topic; the Odometry and PoseStamped topics are {c:?}",
                            spec.bag.display()
                        )));
                    }
                }
            }
        };
        let mut statics = TfTree::default();
        let mut tree = TfTree::default();
        let mut track = Trajectory {
            poses: Vec::new(),
            times: Some(Vec::new()),
        };
        let mut body: Option<String> = None;
        let kind = match &pose_topic {
            Some(t) => {
                let Some(found) = info.topics.iter().find(|x| &x.name == t) else {
                    return Err(Error::InvalidArgument(format!(
                        "{}: no pose topic {t}",
                        spec.bag.display()
                    )));
                };
                match MessageType::from_name(&found.kind) {
                    Some(
                        k @ (MessageType::Odometry
                        | MessageType::PoseStamped
                        | MessageType::TfMessage),
                    ) => Some(k),
                    _ => {
                        return Err(Error::InvalidArgument(format!(
                            "{}: topic {t} holds {}: poses come from nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped or tf2_msgs/msg/TFMessage",
                            spec.bag.display(),
                            found.kind
                        )));
                    }
                }
            }
            None => None,
        };
        if kind == Some(MessageType::TfMessage) && spec.frames.is_none() {
            return Err(Error::InvalidArgument(
                "poses from a TFMessage topic need --frames PARENT:CHILD (e.g. map:base_link)"
                    .into(),
            ));
        }
        let mut wanted: Vec<&str> = pose_topic.iter().map(|s| s.as_str()).collect();
        if has_static {
            wanted.push(TF_STATIC);
        }
        if !wanted.is_empty() {
            bag.for_each(Some(&wanted), |m| {
                let bad = |e: String| bag.bad_message(m.topic, m.index, e);
                if m.topic == TF_STATIC {
                    for t in decode_tf(m.data).map_err(bad)? {
                        statics.add(&t, true);
                        tree.add(&t, true);
                    }
                    return Ok(true);
                }
                match kind {
                    Some(MessageType::TfMessage) => {
                        for t in decode_tf(m.data).map_err(bad)? {
                            tree.add(&t, false);
                        }
                    }
                    Some(k) => {
                        let p = if k == MessageType::Odometry {
                            decode_odometry(m.data)
                        } else {
                            decode_pose_stamped(m.data)
                        }
                        .map_err(bad)?;
                        if let Some((parent, child)) = &spec.frames {
                            let frames_differ = (!p.header.frame_id.is_empty() && &p.header.frame_id != parent)
                                || (!p.child_frame_id.is_empty() && &p.child_frame_id != child);
                            if frames_differ {
                                return Err(bad(format!(
                                    "the pose is of {:?} in {:?}, not of {child:?} in {parent:?} as --frames says",
                                    p.child_frame_id, p.header.frame_id
                                )));
                            }
                        }
                        if body.is_none() && !p.child_frame_id.is_empty() {
                            body = Some(p.child_frame_id.clone());
                        }
                        if let Some(t) = track.times.as_mut() {
                            t.push(p.header.seconds());
                            track.poses.push(p.pose);
                        }
                    }
                    None => {}
                }
                Ok(true)
            })?;
        }
        statics.sort();
        tree.sort();
        let poses = match (&spec.poses, kind, pose_topic) {
            (PoseSource::File { poses, times }, _, _) => Poses::Track {
                track: read_timed_poses(poses, times.as_deref())?.sorted_by_time(),
                body: None,
                name: poses.display().to_string(),
            },
            (_, Some(MessageType::TfMessage), Some(topic)) => {
                let (parent, child) = spec.frames.clone().unwrap_or_default();
                Poses::Tf {
                    tree,
                    parent,
                    child,
                    topic,
                }
            }
            (_, _, Some(topic)) => {
                if track.is_empty() {
                    return Err(Error::InvalidArgument(format!(
                        "{}: the pose topic {topic} has no messages",
                        spec.bag.display()
                    )));
                }
                Poses::Track {
                    track: track.sorted_by_time(),
                    body: body.or_else(|| spec.frames.as_ref().map(|f| f.1.clone())),
                    name: topic,
                }
            }
            (_, _, None) => return Err(Error::Internal("no pose source resolved".into())),
        };
        Ok(Recording {
            bag,
            info,
            topic,
            poses,
            statics,
            spec,
        })
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    pub fn path(&self) -> &Path {
        self.bag.path()
    }

    /// Messages on the scan topic (what a progress bar counts).
    pub fn scans(&self) -> u64 {
        self.info
            .topics
            .iter()
            .find(|t| t.name == self.topic)
            .map_or(0, |t| t.messages)
    }

    /// A short description of the pose source, for the session's `source`.
    pub fn pose_source(&self) -> String {
        match &self.poses {
            Poses::Track { name, .. } => name.clone(),
            Poses::Tf {
                parent,
                child,
                topic,
                ..
            } => format!("{topic} {parent}→{child}"),
        }
    }

    /// The LiDAR's pose in the body frame, for a cloud in `frame`.
    fn extrinsic(&self, frame: &str) -> std::result::Result<Pose, String> {
        if let Some(e) = self.spec.extrinsic {
            return Ok(e);
        }
        let body = match &self.poses {
            Poses::Track { body, .. } => body.as_deref(),
            Poses::Tf { child, .. } => Some(child.as_str()),
        };
        let Some(body) = body else {
            // a pose file or PoseStamped names no body: its poses are the LiDAR's
            return Ok(Pose::identity());
        };
        if frame.is_empty() || frame == body {
            return Ok(Pose::identity());
        }
        match self.statics.lookup(body, frame, 0.0, f64::INFINITY) {
            Some(PoseAt::Found(p)) => Ok(p),
            _ => Err(format!(
                "no static transform from {body:?} to the cloud's frame {frame:?} in {TF_STATIC}: give the LiDAR's pose in {body:?} with --extrinsic (12 numbers; 1 0 0 0 0 1 0 0 0 0 1 0 if they coincide)"
            )),
        }
    }

    /// The LiDAR's pose at `t`, or why there is none.
    fn pose_at(&self, t: f64) -> std::result::Result<PoseAt, String> {
        let max_gap = self.spec.max_gap;
        Ok(match &self.poses {
            Poses::Track { track, .. } => track.at_time(t, max_gap),
            Poses::Tf {
                tree,
                parent,
                child,
                ..
            } => tree.lookup(parent, child, t, max_gap).ok_or_else(|| {
                format!("the transform tree has no path from {parent:?} to {child:?}")
            })?,
        })
    }

    /// Reads every scan in order and hands `f` a [`Step`] for each, until
    /// `f` returns `false` or anything fails.
    pub fn for_each(&self, mut f: impl FnMut(Step) -> Result<bool>) -> Result<()> {
        let mut spacing = Spacing::new(self.spec.every)?;
        let mut extrinsics: HashMap<String, Pose> = HashMap::new();
        let topic = [self.topic.as_str()];
        self.bag.for_each(Some(&topic), |m| {
            let bad = |e: String| self.bag.bad_message(m.topic, m.index, e);
            let msg = PointCloud2::decode(m.data).map_err(bad)?;
            let stamp = if msg.header.stamp_ns != 0 {
                msg.header.seconds()
            } else {
                crate::io::ros::seconds(m.log_time as i64)
            };
            let body = match self.pose_at(stamp).map_err(bad)? {
                PoseAt::Found(p) => p,
                PoseAt::Outside => return f(Step::Skipped(Skip::NoPose)),
                PoseAt::Gap { from, to } => {
                    return Err(bad(format!(
                        "its stamp {stamp:.3} s falls in a gap of the poses ({}) from {from:.3} to {to:.3} s: {:.3} s, more than --max-gap {} s",
                        self.pose_source(),
                        to - from,
                        self.spec.max_gap
                    )));
                }
            };
            let extrinsic = match extrinsics.get(&msg.header.frame_id) {
                Some(e) => *e,
                None => {
                    let e = self.extrinsic(&msg.header.frame_id).map_err(bad)?;
                    extrinsics.insert(msg.header.frame_id.clone(), e);
                    e
                }
            };
            let pose = body * extrinsic;
            if !spacing.keep(pose.translation()) {
                return f(Step::Skipped(Skip::Spacing));
            }
            let cloud = msg.to_cloud().map_err(bad)?;
            if cloud.is_empty() {
                return f(Step::Skipped(Skip::Empty));
            }
            f(Step::Keyframe(Keyframe {
                cloud,
                pose,
                time: stamp,
                index: m.index,
            }))
        })
    }
}

/// A TUM file (times inside), or a KITTI file with a times file (given,
/// or `times.txt` beside it).
pub fn read_timed_poses(poses: &Path, times: Option<&Path>) -> Result<Trajectory> {
    let mut t = Trajectory::read(poses, None)?;
    if t.times.is_some() {
        return Ok(t);
    }
    let beside = poses.with_file_name("times.txt");
    let times = times
        .map(Path::to_path_buf)
        .or_else(|| beside.is_file().then_some(beside))
        .ok_or_else(|| {
            Error::InvalidArgument(format!(
                "{}: KITTI poses carry no times; give --times FILE (one time a line), or a TUM file",
                poses.display()
            ))
        })?;
    let v = crate::dataset::read_times(&times)?;
    if v.len() != t.len() {
        return Err(Error::malformed(
            &times,
            "KITTI times",
            format!(
                "{} times for {} poses in {}",
                v.len(),
                t.len(),
                poses.display()
            ),
        ));
    }
    t.times = Some(v);
    Ok(t)
}

/// The frames `simulate --mcap` names, as a robot's URDF would.
pub const MAP_FRAME: &str = "map";
pub const BODY_FRAME: &str = "base_link";
pub const LIDAR_FRAME: &str = "velodyne";

/// Where [`write_bag`] puts the LiDAR on the body: 1.73 m up, as on
/// KITTI's car, so that a reader which forgets the extrinsic is caught.
pub fn simulated_extrinsic() -> Pose {
    Pose::from_parts(
        Vector3::new(0.0, 0.0, 1.73),
        nalgebra::UnitQuaternion::identity(),
    )
}

/// What [`write_bag`] wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BagReport {
    pub path: PathBuf,
    pub scans: usize,
    pub bytes: u64,
}

/// One scan for [`write_bag`]: its stamp (s), the LiDAR's pose, the cloud.
pub type BagFrame = (f64, Pose, PointCloud);

/// Writes scans as a rosbag2 recording: `/points` (PointCloud2,
/// x y z intensity FLOAT32, frame `velodyne`), `/odom` (Odometry of
/// `base_link` in `map`, at each scan's stamp) and `/tf_static` (the
/// LiDAR on the body). Reading it back gives the scans bit for bit, and
/// their LiDAR poses to rounding (1e-15).
pub fn write_bag(
    path: &Path,
    compression: crate::io::bag::BagCompression,
    frames: impl IntoIterator<Item = Result<BagFrame>>,
) -> Result<BagReport> {
    use crate::io::bag::BagWriter;
    use crate::io::ros::{CloudLayout, Header, encode_odometry, encode_pointcloud2, encode_tf};
    let mut w = BagWriter::create(path, compression)?;
    let extrinsic = simulated_extrinsic();
    let mut scans = 0;
    for frame in frames {
        let (t, pose, cloud) = frame?;
        let ns = (t * 1e9).round().max(0.0) as i64;
        if scans == 0 {
            let tf = StampedPose {
                header: Header {
                    stamp_ns: ns,
                    frame_id: BODY_FRAME.into(),
                },
                child_frame_id: LIDAR_FRAME.into(),
                pose: extrinsic,
            };
            w.write(
                TF_STATIC,
                MessageType::TfMessage,
                ns as u64,
                &encode_tf(&[tf]),
            )?;
        }
        let odom = StampedPose {
            header: Header {
                stamp_ns: ns,
                frame_id: MAP_FRAME.into(),
            },
            child_frame_id: BODY_FRAME.into(),
            pose: pose * extrinsic.inverse(),
        };
        w.write(
            "/odom",
            MessageType::Odometry,
            ns as u64,
            &encode_odometry(&odom),
        )?;
        let intensity = cloud.intensity.as_deref();
        let points: Vec<[f64; 4]> = cloud
            .points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let v = intensity.map_or(0.0, |x| x[i]);
                [p[0] as f64, p[1] as f64, p[2] as f64, v as f64]
            })
            .collect();
        let header = Header {
            stamp_ns: ns,
            frame_id: LIDAR_FRAME.into(),
        };
        let msg = encode_pointcloud2(&header, &points, &CloudLayout::xyzi_f32());
        w.write("/points", MessageType::PointCloud2, ns as u64, &msg)?;
        scans += 1;
    }
    w.finish()?;
    let bytes = std::fs::metadata(path)
        .map_err(|e| Error::io(path, e))?
        .len();
    Ok(BagReport {
        path: path.to_path_buf(),
        scans,
        bytes,
    })
}

/// A dataset's frames for [`write_bag`], read as it writes.
pub fn dataset_frames(ds: &crate::dataset::Dataset) -> impl Iterator<Item = Result<BagFrame>> + '_ {
    ds.frames().map(|f| {
        let f = f?;
        let pose = f
            .pose
            .ok_or_else(|| Error::InvalidArgument(format!("frame {} has no pose", f.index)))?;
        Ok((f.time.unwrap_or(f.index as f64 * 0.1), pose, f.cloud))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn edge(parent: &str, child: &str, t: f64, x: f64, yaw: f64) -> StampedPose {
        StampedPose {
            header: crate::io::ros::Header {
                stamp_ns: (t * 1e9) as i64,
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            pose: Pose::from_parts(
                Vector3::new(x, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            ),
        }
    }

    #[test]
    fn tf_chains_compose_through_a_common_ancestor() {
        let mut tree = TfTree::default();
        // map → odom (static), odom → base (moving), base → lidar (static)
        tree.add(
            &edge("map", "odom", 0.0, 10.0, std::f64::consts::FRAC_PI_2),
            true,
        );
        tree.add(&edge("odom", "base", 1.0, 0.0, 0.0), false);
        tree.add(&edge("odom", "base", 2.0, 2.0, 0.0), false);
        tree.add(&edge("base", "lidar", 0.0, 0.5, 0.0), true);
        tree.sort();
        let PoseAt::Found(p) = tree.lookup("map", "lidar", 1.5, 1.0).unwrap() else {
            panic!()
        };
        // odom is map turned 90°: base at odom x = 1 and lidar 0.5 ahead of it
        assert!(
            (p.translation() - Vector3::new(10.0, 1.5, 0.0)).norm() < 1e-9,
            "{p:?}"
        );
        // and the other way round
        let PoseAt::Found(q) = tree.lookup("lidar", "map", 1.5, 1.0).unwrap() else {
            panic!()
        };
        assert!(((q * p).translation()).norm() < 1e-9);
        assert_eq!(tree.lookup("map", "lidar", 3.0, 1.0), Some(PoseAt::Outside));
        assert_eq!(tree.lookup("map", "nowhere", 1.5, 1.0), None);
    }

    #[test]
    fn spacing_counts_the_path_travelled() {
        let mut s = Spacing::new(Some(2.0)).unwrap();
        let kept: Vec<bool> = [0.0, 1.0, 2.0, 2.5, 3.0, 4.0, 4.0, 7.0]
            .iter()
            .map(|&x| s.keep(Vector3::new(x, 0.0, 0.0)))
            .collect();
        // 0 kept; 1; 2 (2 m: kept); 2.5; 3 (1 m); 4 (2 m: kept); 4 (0 m); 7 (3 m: kept)
        assert_eq!(kept, [true, false, true, false, false, true, false, true]);
        assert!(Spacing::new(Some(-1.0)).is_err());
    }
}
