//! KITTI velodyne `.bin`: packed little-endian float32 x, y, z, reflectance.

use std::path::Path;

use super::{AXES, first_non_finite};
use crate::cloud::PointCloud;
use crate::error::{Error, Result};

const FORMAT: &str = "KITTI .bin";
const RECORD: usize = 16;

/// Reads a KITTI scan. Errors on an empty file, a length that is not a
/// multiple of 16 bytes, and any NaN or infinite value.
pub fn read_kitti_bin(path: &Path) -> Result<PointCloud> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_kitti_bin_bytes(path, &bytes, usize::MAX)
}

/// Decodes KITTI bytes already in memory (an upload body, say); `path` only
/// labels errors.
pub fn read_kitti_bin_bytes(path: &Path, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    if bytes.is_empty() {
        return Err(Error::malformed(path, FORMAT, "the file is empty"));
    }
    if !bytes.len().is_multiple_of(RECORD) {
        return Err(Error::malformed(
            path,
            FORMAT,
            format!(
                "length {} bytes is not a multiple of 16 (4 float32 a point); {} trailing bytes after point {}",
                bytes.len(),
                bytes.len() % RECORD,
                bytes.len() / RECORD
            ),
        ));
    }
    let n = bytes.len() / RECORD;
    if n > max_points {
        return Err(super::too_many_points(n, max_points));
    }
    let mut points = Vec::with_capacity(n);
    let mut intensity = Vec::with_capacity(n);
    for rec in bytes.chunks_exact(RECORD) {
        let f = |k: usize| {
            f32::from_le_bytes([rec[4 * k], rec[4 * k + 1], rec[4 * k + 2], rec[4 * k + 3]])
        };
        points.push([f(0), f(1), f(2)]);
        intensity.push(f(3));
    }
    if let Some((i, axis)) = first_non_finite(&points) {
        return Err(Error::malformed(
            path,
            FORMAT,
            format!(
                "point {i} (byte offset {}) has a non-finite {} ({})",
                i * RECORD + 4 * axis,
                AXES[axis],
                points[i][axis]
            ),
        ));
    }
    if let Some(i) = intensity.iter().position(|v| !v.is_finite()) {
        return Err(Error::malformed(
            path,
            FORMAT,
            format!(
                "point {i} (byte offset {}) has a non-finite reflectance ({})",
                i * RECORD + 12,
                intensity[i]
            ),
        ));
    }
    Ok(PointCloud {
        points,
        intensity: Some(intensity),
        ring: None,
    })
}

/// Writes a KITTI scan; a cloud without intensity gets reflectance 0. The
/// bytes go to a temporary file renamed into place, so a reader (or a crash)
/// never sees half a scan.
pub fn write_kitti_bin(path: &Path, cloud: &PointCloud) -> Result<()> {
    let out = kitti_bin_bytes(cloud);
    let tmp = path.with_extension("bin.partial");
    std::fs::write(&tmp, out).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// A cloud as KITTI `.bin` bytes (what a client sends as a scan body).
pub fn kitti_bin_bytes(cloud: &PointCloud) -> Vec<u8> {
    let mut out = Vec::with_capacity(cloud.len() * RECORD);
    for (i, p) in cloud.points.iter().enumerate() {
        let r = cloud.intensity.as_ref().map_or(0.0, |v| v[i]);
        for v in [p[0], p[1], p[2], r] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}
