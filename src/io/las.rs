//! LAS (read only), via the `las` crate.
//!
//! Coordinates are narrowed to f32 like every other cloud. That costs
//! nothing for sensor-frame scans, but survey files in UTM (6–7 digit
//! coordinates) lose centimetres: recentre those before converting.

use std::path::Path;

use super::{AXES, first_non_finite};
use crate::cloud::PointCloud;
use crate::error::{Error, Result};

const FORMAT: &str = "LAS";

/// Reads every point of a LAS file; intensity is scaled from u16 to [0, 1].
pub fn read_las(path: &Path) -> Result<PointCloud> {
    let bad = |detail: String| Error::malformed(path, FORMAT, detail);
    if let Err(e) = std::fs::metadata(path) {
        return Err(Error::io(path, e));
    }
    let mut reader = ::las::Reader::from_path(path).map_err(|e| bad(e.to_string()))?;
    let data = reader.read_all().map_err(|e| bad(e.to_string()))?;
    let mut points = Vec::with_capacity(data.len());
    let mut intensity = Vec::with_capacity(data.len());
    for (i, p) in data.points().enumerate() {
        let p = p.map_err(|e| bad(format!("point {i}: {e}")))?;
        points.push([p.x as f32, p.y as f32, p.z as f32]);
        intensity.push(p.intensity as f32 / u16::MAX as f32);
    }
    if let Some((i, axis)) = first_non_finite(&points) {
        return Err(bad(format!("point {i} has a non-finite {}", AXES[axis])));
    }
    Ok(PointCloud {
        points,
        intensity: Some(intensity),
        ring: None,
    })
}
