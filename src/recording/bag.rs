//! A bag opened for ingest, and the bag writer beside it. The reader reads
//! the bag twice: once for the poses (every pose topic message must be
//! known before the first scan can be interpolated), then once for the
//! scans, streamed. The writer writes what the reader reads, so the
//! simulator's bags check both.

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

use super::tf::TfTree;
use super::{
    Keyframe, PoseSource, RecordingSpec, Skip, Spacing, Step, TF_STATIC, read_timed_poses,
};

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
