//! A KITTI-odometry-layout dataset: scans on disk, poses in the LiDAR frame.
//!
//! Accepts a sequence folder (`velodyne/*.bin` with `poses.txt` or a sibling
//! `../poses/NN.txt`, `calib.txt`, `times.txt`), which is what `simulate`
//! writes, or a KITTI root with a sequence number. A folder of `.pcd` or
//! `.ply` scans with a `poses.txt` (TUM or KITTI) works too, as other
//! tools write them: see `number_scans` for how their files meet their
//! poses. Scans load lazily: a sequence is gigabytes, and evaluation
//! streams it.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::io::read_cloud;
use crate::pose::{Pose, Trajectory, read_calib_tr};

/// A dataset's odometry poses beside its `poses.txt` (what `simulate
/// --odometry-drift` writes): a drive's own dead reckoning, in its own
/// frame, one pose a frame.
pub const ODOMETRY_FILE: &str = "odometry.txt";

/// One scan with its ground-truth pose.
#[derive(Debug, Clone)]
pub struct Frame {
    /// The frame number (the scan's file name).
    pub index: usize,
    pub pose: Option<Pose>,
    pub time: Option<f64>,
    pub cloud: PointCloud,
}

/// A sequence of scans and, when known, their LiDAR-frame poses.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The sequence folder.
    pub dir: PathBuf,
    /// (frame number, scan file), sorted by frame number.
    pub scans: Vec<(usize, PathBuf)>,
    /// LiDAR-frame poses indexed by frame number, when a pose file exists.
    pub trajectory: Option<Trajectory>,
    /// The velodyne → cam0 calibration that was applied, if any.
    pub calib: Option<Matrix4<f64>>,
}

impl Dataset {
    /// Opens `dir` as a sequence folder, or `dir/sequences/NN` (or `dir/NN`)
    /// when `seq` is given.
    pub fn open(dir: &Path, seq: Option<&str>) -> Result<Dataset> {
        let seq_dir = match seq {
            None => dir.to_path_buf(),
            Some(s) => [dir.join("sequences").join(s), dir.join(s)]
                .into_iter()
                .find(|p| p.is_dir())
                .ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "{}: neither sequences/{s} nor {s} is a folder",
                        dir.display()
                    ))
                })?,
        };
        // the KITTI layout keeps scans in velodyne/; a bare folder of scans
        // with a poses.txt (as the Ouster samples come) works too
        let velo = if seq_dir.join("velodyne").is_dir() {
            seq_dir.join("velodyne")
        } else {
            seq_dir.clone()
        };
        let files = scan_files_in(&velo)?;
        let name = seq_dir
            .file_name()
            .and_then(|s| s.to_str())
            .unwrap_or_default()
            .to_string();
        let pose_file = [
            seq_dir.join("poses.txt"),
            seq_dir.join("..").join("poses").join(format!("{name}.txt")),
            seq_dir
                .join("../..")
                .join("poses")
                .join(format!("{name}.txt")),
        ]
        .into_iter()
        .find(|p| p.is_file());
        let calib_file = seq_dir.join("calib.txt");
        let calib = if calib_file.is_file() {
            Some(read_calib_tr(&calib_file)?)
        } else {
            None
        };
        let mut trajectory = match &pose_file {
            None => None,
            Some(p) => {
                let cam = Trajectory::read(p, None)?;
                Some(match &calib {
                    Some(tr) => cam.camera_to_lidar(tr)?,
                    None => {
                        tracing::warn!(
                            "{}: no calib.txt, taking the poses as LiDAR-frame poses",
                            seq_dir.display()
                        );
                        cam
                    }
                })
            }
        };
        let times_file = seq_dir.join("times.txt");
        if let (Some(traj), true) = (trajectory.as_mut(), times_file.is_file()) {
            traj.times = Some(read_times(&times_file)?);
        }
        let scans = number_scans(files, trajectory.as_ref(), pose_file.as_deref())?;
        if let (Some(traj), Some((last, path))) = (&trajectory, scans.last())
            && *last >= traj.len()
        {
            return Err(Error::malformed(
                path,
                "KITTI dataset",
                format!(
                    "frame {last} has no pose: {} holds {} poses",
                    pose_file.as_deref().unwrap_or(Path::new("?")).display(),
                    traj.len()
                ),
            ));
        }
        Ok(Dataset {
            dir: seq_dir,
            scans,
            trajectory,
            calib,
        })
    }

    /// The same dataset with its poses read from `path` (KITTI or TUM, in
    /// the LiDAR frame, one a frame) instead of `poses.txt`: a drive's
    /// odometry, say ([`ODOMETRY_FILE`]). Its times stay.
    pub fn with_poses(mut self, path: &Path) -> Result<Dataset> {
        let mut poses = Trajectory::read(path, None)?;
        let frames = self.scans.last().map_or(0, |(i, _)| i + 1);
        if poses.len() < frames {
            return Err(Error::malformed(
                path,
                "pose file",
                format!("{} poses for {frames} frames", poses.len()),
            ));
        }
        if poses.times.is_none() {
            poses.times = self.trajectory.as_ref().and_then(|t| t.times.clone());
        }
        self.trajectory = Some(poses);
        Ok(self)
    }

    /// Number of scans on disk.
    pub fn len(&self) -> usize {
        self.scans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    /// The LiDAR-frame pose of frame number `index`.
    pub fn pose(&self, index: usize) -> Option<Pose> {
        self.trajectory.as_ref()?.poses.get(index).copied()
    }

    /// Loads the `k`-th scan on disk (not frame number `k`).
    pub fn load(&self, k: usize) -> Result<Frame> {
        let (index, path) = self.scans.get(k).ok_or_else(|| {
            Error::InvalidArgument(format!("scan {k} of {} does not exist", self.len()))
        })?;
        Ok(Frame {
            index: *index,
            pose: self.pose(*index),
            time: self.trajectory.as_ref().map(|t| t.time(*index)),
            cloud: read_cloud(path)?,
        })
    }

    /// Every scan in frame order, read as the iterator advances.
    pub fn frames(&self) -> impl Iterator<Item = Result<Frame>> + '_ {
        (0..self.len()).map(|k| self.load(k))
    }
}

/// The scans of a folder: its `.bin` files (the KITTI layout), or else
/// its `.pcd` and `.ply` files, sorted by name.
fn scan_files_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut by_ext: [Vec<PathBuf>; 2] = [Vec::new(), Vec::new()];
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("bin") => by_ext[0].push(path),
            Some("pcd") | Some("ply") => by_ext[1].push(path),
            _ => {}
        }
    }
    let [bins, others] = by_ext;
    let mut files = if bins.is_empty() { others } else { bins };
    files.sort();
    Ok(files)
}

/// Gives every scan file its frame number, the index of its pose.
///
/// KITTI `.bin` files are named by frame number. PCD and PLY folders come
/// from many tools, so their files match the poses by stem when the stems
/// are frame numbers, or stamps within a millisecond of a pose's time (a
/// TUM file); else by order, when there are as many scans as poses.
fn number_scans(
    files: Vec<PathBuf>,
    trajectory: Option<&Trajectory>,
    pose_file: Option<&Path>,
) -> Result<Vec<(usize, PathBuf)>> {
    let stem = |p: &Path| {
        p.file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("")
            .to_string()
    };
    let kitti = files
        .iter()
        .any(|p| p.extension().and_then(|e| e.to_str()) == Some("bin"));
    let numbers: Option<Vec<usize>> = files.iter().map(|p| stem(p).parse().ok()).collect();
    if kitti {
        let Some(numbers) = numbers else {
            let bad = files.iter().find(|p| stem(p).parse::<usize>().is_err());
            return Err(Error::malformed(
                bad.map_or(Path::new("?"), |p| p.as_path()),
                "KITTI dataset",
                "scan file name is not a frame number",
            ));
        };
        let mut scans: Vec<(usize, PathBuf)> = numbers.into_iter().zip(files).collect();
        scans.sort();
        return Ok(scans);
    }
    let Some(traj) = trajectory else {
        return Ok(files.into_iter().enumerate().collect());
    };
    let mut scans: Vec<(usize, PathBuf)> = match numbers {
        Some(n) if n.iter().all(|&i| i < traj.len()) => n.into_iter().zip(files).collect(),
        _ => {
            let by_time = traj.times.as_ref().and_then(|times| {
                files
                    .iter()
                    .map(|p| {
                        let t: f64 = stem(p).parse().ok()?;
                        let (i, d) = times
                            .iter()
                            .map(|x| (x - t).abs())
                            .enumerate()
                            .min_by(|a, b| a.1.total_cmp(&b.1))?;
                        (d <= 1e-3).then_some(i)
                    })
                    .collect::<Option<Vec<usize>>>()
            });
            match by_time {
                Some(idx) => idx.into_iter().zip(files).collect(),
                None if files.len() == traj.len() => files.into_iter().enumerate().collect(),
                None => {
                    return Err(Error::InvalidArgument(format!(
                        "{} scans and {} poses in {}: the file stems are neither frame numbers nor pose times, and the counts differ, so the scans cannot be matched to poses",
                        files.len(),
                        traj.len(),
                        pose_file.map_or("?".into(), |p| p.display().to_string())
                    )));
                }
            }
        }
    };
    scans.sort();
    Ok(scans)
}

/// One time (seconds) a line, as KITTI's `times.txt`.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            l.trim().parse::<f64>().map_err(|_| {
                Error::malformed(
                    path,
                    "KITTI times",
                    format!("line {}: {l:?} is not a number", i + 1),
                )
            })
        })
        .collect()
}

/// Writes one time a line, as KITTI's `times.txt`.
pub fn write_times(path: &Path, times: &[f64]) -> Result<()> {
    let s: String = times.iter().map(|t| format!("{t:.6e}\n")).collect();
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}
