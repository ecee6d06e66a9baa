//! `placemap ingest`: a dataset folder, a folder of PCD/PLY scans, or a
//! ROS 2 bag, streamed to a running server as one session.

use std::path::{Path, PathBuf};

use crate::client::{IngestSource, Remote};
use crate::descriptor::DescriptorKind;
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::recording::{DEFAULT_MAX_GAP_S, PoseSource, RecordingSpec};

#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    /// A KITTI sequence folder (or a KITTI root with `--seq`), a folder of
    /// `.pcd` / `.ply` scans with a `poses.txt`, or a ROS 2 bag (`.mcap`).
    pub dataset: PathBuf,
    #[arg(long)]
    pub map: String,
    #[arg(long)]
    pub seq: Option<String>,
    /// Every K-th scan (folders).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Keep a keyframe every so many metres travelled.
    #[arg(long)]
    pub every: Option<f64>,
    /// The bag's PointCloud2 topic (its only one if not given).
    #[arg(long)]
    pub topic: Option<String>,
    /// The poses of the scans: for a folder, a KITTI or TUM file in the
    /// LiDAR frame, one pose a scan, instead of its `poses.txt` (a drive's
    /// odometry, say); for a bag, a TUM file, or a KITTI file with its
    /// times (`--times`, or `times.txt` beside it).
    #[arg(long, conflicts_with = "pose_topic")]
    pub poses: Option<PathBuf>,
    /// The frame of the poses: `map` (the default: already in the map
    /// frame) or `odometry` (the drive's own, which the server anchors
    /// into the map frame when the upload completes).
    #[arg(long, default_value = "map")]
    pub frame: String,
    /// Wait for an odometry session's anchoring and print its result
    /// (with --json, in the report's `anchor`).
    #[arg(long)]
    pub wait: bool,
    /// A KITTI pose file's times, one a line.
    #[arg(long, requires = "poses")]
    pub times: Option<PathBuf>,
    /// The bag's Odometry, PoseStamped or TFMessage topic (its only
    /// Odometry or PoseStamped topic if neither this nor --poses is given).
    #[arg(long)]
    pub pose_topic: Option<String>,
    /// PARENT:CHILD, the frames of the pose wanted (for a TFMessage topic;
    /// a check on an Odometry topic).
    #[arg(long, value_parser = parse_frames)]
    pub frames: Option<(String, String)>,
    /// The LiDAR's pose in the body frame, 12 numbers (row-major 3×4,
    /// spaced or comma-separated as `--prior`), instead of /tf_static's.
    #[arg(long, num_args = 1..=12, value_delimiter = ',', allow_negative_numbers = true)]
    pub extrinsic: Option<Vec<f64>>,
    /// The longest gap between two poses to interpolate across, in seconds.
    #[arg(long, default_value_t = DEFAULT_MAX_GAP_S)]
    pub max_gap: f64,
    /// Ingest a bag cut short (a recorder killed mid-write) up to its last
    /// whole message, instead of refusing it.
    #[arg(long)]
    pub salvage: bool,
    /// The map's sensor, if the map is created.
    #[arg(long, default_value = "hdl64")]
    pub sensor: String,
    /// The map's global descriptor, if the map is created (the
    /// server's default, ring, unless given).
    #[arg(long, value_enum)]
    pub descriptor: Option<DescriptorKind>,
    #[command(flatten)]
    pub server: super::ServerAddr,
    #[arg(long)]
    pub json: bool,
}

fn parse_frames(s: &str) -> std::result::Result<(String, String), String> {
    match s.split_once(':') {
        Some((a, b)) if !a.is_empty() && !b.is_empty() => Ok((a.into(), b.into())),
        _ => Err(format!("{s:?}: PARENT:CHILD, e.g. map:base_link")),
    }
}

/// Whether a path is a bag: by extension, or by the magic at its start.
pub fn is_bag(path: &Path) -> bool {
    if path.extension().and_then(|e| e.to_str()) == Some("mcap") {
        return true;
    }
    let mut magic = [0u8; 8];
    path.is_file()
        && std::fs::File::open(path)
            .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
            .is_ok()
        && magic == *mcap::MAGIC
}

impl IngestArgs {
    /// What to read, checked: bag-only flags on a folder are an error, not
    /// silently ignored.
    fn source(&self) -> Result<IngestSource> {
        if !is_bag(&self.dataset) {
            let bag_only = [
                ("--topic", self.topic.is_some()),
                ("--times", self.times.is_some()),
                ("--pose-topic", self.pose_topic.is_some()),
                ("--frames", self.frames.is_some()),
                ("--extrinsic", self.extrinsic.is_some()),
                ("--salvage", self.salvage),
            ];
            if let Some((flag, _)) = bag_only.iter().find(|(_, given)| *given) {
                return Err(Error::InvalidArgument(format!(
                    "{flag} is for a ROS 2 bag (.mcap); {} is a folder",
                    self.dataset.display()
                )));
            }
            return Ok(IngestSource::Dataset {
                path: self.dataset.clone(),
                seq: self.seq.clone(),
                stride: self.stride,
                every: self.every,
                poses: self.poses.clone(),
            });
        }
        if self.stride != 1 || self.seq.is_some() {
            return Err(Error::InvalidArgument(
                "--stride and --seq are for folders; a bag keeps keyframes by --every METRES"
                    .into(),
            ));
        }
        if !(self.max_gap.is_finite() && self.max_gap > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "--max-gap {}: seconds, more than 0",
                self.max_gap
            )));
        }
        let extrinsic = (self.extrinsic.as_deref())
            .map(|m| Pose::from_numbers(m, "--extrinsic"))
            .transpose()?;
        let poses = match (&self.poses, &self.pose_topic) {
            (Some(p), _) => PoseSource::File {
                poses: p.clone(),
                times: self.times.clone(),
            },
            (None, Some(t)) => PoseSource::Topic(t.clone()),
            (None, None) => PoseSource::Auto,
        };
        Ok(IngestSource::Recording(RecordingSpec {
            bag: self.dataset.clone(),
            topic: self.topic.clone(),
            poses,
            frames: self.frames.clone(),
            extrinsic,
            every: self.every,
            max_gap: self.max_gap,
            salvage: self.salvage,
        }))
    }
}

/// `placemap ingest`.
pub fn ingest(a: IngestArgs, tty: bool) -> Result<()> {
    let remote: Remote = a.server.remote();
    crate::client::ingest(crate::client::IngestArgs {
        source: a.source()?,
        map: &a.map,
        sensor: &a.sensor,
        descriptor: a.descriptor,
        remote: &remote,
        frame: crate::store::Frame::parse(&a.frame)?,
        wait: a.wait,
        progress: tty && !a.json,
        json: a.json,
    })
}
