//! Point-cloud file formats: one module a format, one entry point for all.
//!
//! [`read_cloud`] and [`write_cloud`] pick the format from the extension.
//! Every reader either returns a whole, valid cloud or an error that names the
//! file and the problem: no panic and no partial result.

pub mod bag;
pub mod cdr;
mod kitti_bin;
mod las;
mod pcd;
mod ply;
pub mod ros;

use std::path::{Path, PathBuf};

pub use kitti_bin::{kitti_bin_bytes, read_kitti_bin, read_kitti_bin_bytes, write_kitti_bin};
pub use las::read_las;
pub use pcd::{PcdData, read_pcd, read_pcd_bytes, write_pcd};
pub use ply::{PlyEncoding, read_ply, read_ply_bytes, write_ply};

use crate::cloud::PointCloud;
use crate::error::{Error, Result};

/// The point formats placemap reads (and, but for LAS, writes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    KittiBin,
    Pcd,
    Ply,
    Las,
}

impl Format {
    /// The format a path's extension names.
    pub fn from_path(path: &Path) -> Result<Format> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        match ext.as_deref() {
            Some("bin") => Ok(Format::KittiBin),
            Some("pcd") => Ok(Format::Pcd),
            Some("ply") => Ok(Format::Ply),
            Some("las") => Ok(Format::Las),
            other => Err(Error::Unsupported {
                path: path.to_path_buf(),
                detail: format!(
                    "extension {:?} is none of .bin (KITTI), .pcd, .ply, .las",
                    other.unwrap_or("")
                ),
            }),
        }
    }
}

impl Format {
    /// The format a request names: a MIME type (REST's `Content-Type`) or a
    /// short name (gRPC's `Scan.format`); empty means KITTI `.bin`.
    pub fn from_media(kind: &str) -> Result<Format> {
        let kind = kind
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        match kind.as_str() {
            // curl's --data-binary sends form-urlencoded unless told: a scan
            // body is never a form, so take it for the default format
            ""
            | "application/octet-stream"
            | "application/x-kitti-bin"
            | "kitti-bin"
            | "bin"
            | "application/x-www-form-urlencoded" => Ok(Format::KittiBin),
            "application/x-pcd" | "application/vnd.pcd" | "pcd" => Ok(Format::Pcd),
            "application/x-ply" | "model/ply" | "ply" => Ok(Format::Ply),
            other => Err(Error::Unsupported {
                path: "request".into(),
                detail: format!(
                    "scan format {other:?}: application/octet-stream (KITTI .bin), \
                     application/x-pcd or application/x-ply"
                ),
            }),
        }
    }
}

/// Reads a scan sent over the wire, of at most `max_points` points. LAS is
/// for files only: its readers want to seek. An empty scan is refused
/// here, once for both transports.
///
/// The limit goes into the readers, which check it against what the
/// header claims before they allocate: checked after decoding, a 64 MiB
/// body could make an ascii PCD reserve room for 64 M points (1.1 GB)
/// and a `binary_compressed` one decompress to 7 GiB.
pub fn read_cloud_bytes(format: Format, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    let name = Path::new("request body");
    let cloud = match format {
        Format::KittiBin => read_kitti_bin_bytes(name, bytes, max_points)?,
        Format::Pcd => read_pcd_bytes(name, bytes, max_points)?,
        Format::Ply => read_ply_bytes(name, bytes, max_points)?,
        Format::Las => {
            return Err(Error::Unsupported {
                path: name.into(),
                detail: "LAS scans are read from files, not request bodies".into(),
            });
        }
    };
    if cloud.is_empty() {
        return Err(Error::InvalidArgument("the scan has no points".into()));
    }
    cloud.validate()?;
    Ok(cloud)
}

/// The error of a scan over the point limit, once for every reader.
pub(crate) fn too_many_points(n: usize, max_points: usize) -> Error {
    Error::InvalidArgument(format!(
        "a scan of {n} points: at most {max_points} (service.max_points)"
    ))
}

/// Options for writers that have several encodings.
#[derive(Debug, Clone, Copy, Default)]
pub struct WriteOptions {
    pub pcd: PcdData,
    pub ply: PlyEncoding,
}

/// Reads any supported point file, by extension.
pub fn read_cloud(path: &Path) -> Result<PointCloud> {
    match Format::from_path(path)? {
        Format::KittiBin => read_kitti_bin(path),
        Format::Pcd => read_pcd(path),
        Format::Ply => read_ply(path),
        Format::Las => read_las(path),
    }
}

/// Writes a cloud in the format its extension names.
pub fn write_cloud(path: &Path, cloud: &PointCloud, opts: WriteOptions) -> Result<()> {
    cloud.validate()?;
    match Format::from_path(path)? {
        Format::KittiBin => write_kitti_bin(path, cloud),
        Format::Pcd => write_pcd(path, cloud, &[], opts.pcd),
        Format::Ply => write_ply(path, cloud, opts.ply),
        Format::Las => Err(Error::Unsupported {
            path: path.to_path_buf(),
            detail: "LAS is read-only in placemap".into(),
        }),
    }
}

/// Scan files behind a path: the file itself, a folder of .bin, or a
/// dataset's `velodyne/`.
pub fn scan_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let dir = if path.join("velodyne").is_dir() {
        path.join("velodyne")
    } else {
        path.to_path_buf()
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| Error::io(&dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| Format::from_path(p).is_ok())
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no scans",
            path.display()
        )));
    }
    Ok(files)
}

/// Finds the first non-finite coordinate, for readers' error messages.
pub(crate) fn first_non_finite(points: &[[f32; 3]]) -> Option<(usize, usize)> {
    points
        .iter()
        .enumerate()
        .find_map(|(i, p)| p.iter().position(|v| !v.is_finite()).map(|axis| (i, axis)))
}

pub(crate) const AXES: [&str; 3] = ["x", "y", "z"];
