//! Pose files with their times: TUM (times inside), or KITTI with a
//! times file beside it or given.

use std::path::Path;

use crate::error::{Error, Result};
use crate::pose::Trajectory;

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
