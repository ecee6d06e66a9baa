//! PCD v0.7 (PCL's format): ascii, binary and binary_compressed, via `pcd-rs`.
//!
//! Points whose x, y or z is NaN are dropped on read: that is PCL's marker for
//! "no return" in organized clouds, not corruption. Infinite values are
//! corruption and are refused.

use std::path::Path;

use pcd_rs::{DataKind, DynReader, DynRecord, Field, Schema, ValueKind, WriterInit};

use super::AXES;
use crate::cloud::PointCloud;
use crate::error::{Error, Result};

const FORMAT: &str = "PCD";

/// The PCD `DATA` encodings.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum PcdData {
    Ascii,
    #[default]
    Binary,
    BinaryCompressed,
}

fn first_scalar(f: &Field) -> Option<f64> {
    match f {
        Field::I8(v) => v.first().map(|&x| x as f64),
        Field::I16(v) => v.first().map(|&x| x as f64),
        Field::I32(v) => v.first().map(|&x| x as f64),
        Field::I64(v) => v.first().map(|&x| x as f64),
        Field::U8(v) => v.first().map(|&x| x as f64),
        Field::U16(v) => v.first().map(|&x| x as f64),
        Field::U32(v) => v.first().map(|&x| x as f64),
        Field::U64(v) => v.first().map(|&x| x as f64),
        Field::F32(v) => v.first().map(|&x| x as f64),
        Field::F64(v) => v.first().copied(),
    }
}

/// Reads a PCD file of any of the three encodings.
pub fn read_pcd(path: &Path) -> Result<PointCloud> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_pcd_bytes(path, &bytes, usize::MAX)
}

/// Reads PCD bytes (a request body); `name` stands in for the path in errors.
///
/// The header is checked here first, since `pcd-rs` trusts it: a COUNT of
/// 0 made it slice out of bounds (found by `fuzz/` target `pcd`), and a
/// binary_compressed header's sizes are allocated as given, so 30 bytes
/// could ask for 4 GiB. Its parser runs behind `catch_unwind` all the same.
/// A header that claims more than `max_points` points, or data that
/// would decompress past [`DECODED_BYTES_A_POINT`] a permitted point, is
/// refused before anything is allocated.
pub fn read_pcd_bytes(name: &Path, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    check_header(name, bytes, max_points)?;
    let run = std::panic::AssertUnwindSafe(|| read_pcd_from(name, DynReader::from_bytes(bytes)));
    std::panic::catch_unwind(run).unwrap_or_else(|_| {
        Err(Error::malformed(
            name,
            FORMAT,
            "the PCD parser failed on this file (an inconsistent header or data)",
        ))
    })
}

/// LZF expands at most about 100 times; a header claiming more is lying.
const MAX_LZF_RATIO: usize = 110;

/// What `binary_compressed` data may decompress to, a permitted point:
/// x, y, z, intensity, ring, time and a dozen more 4-byte fields. An
/// Ouster PCD's records are 48 bytes; the 2 M points of the default limit
/// may decompress to 128 MiB, not the 7 GiB a 64 MiB body could claim.
pub const DECODED_BYTES_A_POINT: usize = 64;

/// What `pcd-rs` would otherwise take on trust: every COUNT and SIZE is
/// positive, WIDTH × HEIGHT = POINTS, and the data can hold POINTS records
/// (binary), or its sizes agree with them and with each other (compressed).
fn check_header(name: &Path, bytes: &[u8], max_points: usize) -> Result<()> {
    let bad = |detail: String| Error::malformed(name, FORMAT, detail);
    let mut at = 0usize;
    let value = |key: &str, line: &str| -> Option<Vec<String>> {
        let mut words = line.split_ascii_whitespace();
        (words.next()? == key).then(|| words.map(String::from).collect())
    };
    let (mut sizes, mut counts) = (Vec::new(), Vec::new());
    let (mut width, mut height, mut points) = (None, None, None);
    let mut data = None;
    while at < bytes.len() {
        let end = bytes[at..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |e| at + e);
        let line = String::from_utf8_lossy(&bytes[at..end]).to_string();
        at = end + 1;
        let line = line.trim();
        let num = |v: Vec<String>, key: &str| -> Result<Vec<usize>> {
            v.iter()
                .map(|w| w.parse::<usize>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| bad(format!("{key}: {v:?} are not counts")))
        };
        if let Some(v) = value("SIZE", line) {
            sizes = num(v, "SIZE")?;
        } else if let Some(v) = value("COUNT", line) {
            counts = num(v, "COUNT")?;
        } else if let Some(v) = value("WIDTH", line) {
            width = num(v, "WIDTH")?.first().copied();
        } else if let Some(v) = value("HEIGHT", line) {
            height = num(v, "HEIGHT")?.first().copied();
        } else if let Some(v) = value("POINTS", line) {
            points = num(v, "POINTS")?.first().copied();
        } else if let Some(v) = value("DATA", line) {
            data = v.first().cloned();
            break;
        }
    }
    let Some(data) = data else {
        // pcd-rs says what is missing better than a guess here
        return Ok(());
    };
    if sizes.contains(&0) || counts.contains(&0) {
        return Err(bad(format!(
            "SIZE {sizes:?} and COUNT {counts:?} must be positive"
        )));
    }
    if counts.is_empty() {
        counts = vec![1; sizes.len()];
    }
    let record: usize = sizes.iter().zip(&counts).map(|(s, c)| s * c).sum();
    let n = match (width, height, points) {
        (Some(w), Some(h), Some(p)) if w.checked_mul(h) == Some(p) => p,
        (Some(w), Some(h), None) => w.saturating_mul(h),
        _ => {
            return Err(bad(format!(
                "WIDTH {width:?} × HEIGHT {height:?} must equal POINTS {points:?}"
            )));
        }
    };
    if n > max_points {
        return Err(super::too_many_points(n, max_points));
    }
    let body = &bytes[at.min(bytes.len())..];
    let want = n
        .checked_mul(record)
        .ok_or_else(|| bad(format!("{n} points of {record} bytes overflow")))?;
    match data.as_str() {
        "binary" if body.len() < want => Err(bad(format!(
            "{n} points of {record} bytes need {want} bytes of data, the file has {}",
            body.len()
        ))),
        "binary_compressed" => {
            let word = |i: usize| -> Option<usize> {
                let b: [u8; 4] = body.get(i..i + 4)?.try_into().ok()?;
                Some(u32::from_le_bytes(b) as usize)
            };
            let (Some(packed), Some(unpacked)) = (word(0), word(4)) else {
                return Err(bad("binary_compressed data without its two sizes".into()));
            };
            if packed > body.len() - 8 {
                Err(bad(format!(
                    "{packed} compressed bytes said, {} there",
                    body.len() - 8
                )))
            } else if unpacked != want {
                Err(bad(format!(
                    "{unpacked} bytes uncompressed said, {n} points of {record} bytes are {want}"
                )))
            } else if unpacked > max_points.saturating_mul(DECODED_BYTES_A_POINT) {
                Err(Error::InvalidArgument(format!(
                    "binary_compressed data of {unpacked} bytes: at most {} for {max_points} \
                     points (service.max_points)",
                    max_points.saturating_mul(DECODED_BYTES_A_POINT)
                )))
            } else if unpacked > packed.saturating_mul(MAX_LZF_RATIO) + 4096 {
                Err(bad(format!(
                    "{packed} compressed bytes cannot hold {unpacked}"
                )))
            } else {
                Ok(())
            }
        }
        // ascii: each point takes at least a byte a field
        "ascii" if n > body.len() => Err(bad(format!(
            "{n} points cannot fit in {} bytes of text",
            body.len()
        ))),
        _ => Ok(()),
    }
}

fn read_pcd_from<R: std::io::BufRead>(
    path: &Path,
    reader: pcd_rs::Result<DynReader<R>>,
) -> Result<PointCloud> {
    let bad = |detail: String| Error::malformed(path, FORMAT, detail);
    let reader = reader.map_err(|e| match e {
        pcd_rs::Error::IoError(io) => Error::io(path, io),
        other => bad(format!("header: {other}")),
    })?;
    let meta = reader.meta().clone();
    let find = |names: &[&str]| {
        meta.field_defs
            .iter()
            .position(|f| names.contains(&f.name.as_str()) && f.count == 1)
    };
    let xyz = [find(&["x"]), find(&["y"]), find(&["z"])];
    let [Some(ix), Some(iy), Some(iz)] = xyz else {
        return Err(bad("fields x, y and z (count 1) are required".into()));
    };
    let ii = find(&["intensity", "reflectance", "reflectivity", "i"]);
    let ir = find(&["ring", "laser_id"]);
    let n = meta.num_points as usize;
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n),
        intensity: ii.map(|_| Vec::with_capacity(n)),
        ring: ir.map(|_| Vec::with_capacity(n)),
    };
    let mut seen = 0usize;
    for rec in reader {
        let DynRecord(fields) =
            rec.map_err(|e| bad(format!("point {seen} of {n} (data {:?}): {e}", meta.data)))?;
        let get = |k: usize| fields.get(k).and_then(first_scalar);
        let (Some(x), Some(y), Some(z)) = (get(ix), get(iy), get(iz)) else {
            return Err(bad(format!("point {seen}: missing coordinate")));
        };
        let p = [x as f32, y as f32, z as f32];
        seen += 1;
        if p.iter().any(|v| v.is_nan()) {
            continue;
        }
        if let Some(axis) = p.iter().position(|v| v.is_infinite()) {
            return Err(bad(format!(
                "point {} has an infinite {}",
                seen - 1,
                AXES[axis]
            )));
        }
        cloud.points.push(p);
        if let (Some(k), Some(v)) = (ii, cloud.intensity.as_mut()) {
            v.push(get(k).unwrap_or(0.0) as f32);
        }
        if let (Some(k), Some(v)) = (ir, cloud.ring.as_mut()) {
            v.push(get(k).unwrap_or(0.0) as u16);
        }
    }
    if seen != n {
        return Err(bad(format!("header says {n} points, data holds {seen}")));
    }
    Ok(cloud)
}

/// Writes x, y, z, the cloud's intensity and ring, then `extra` float fields
/// (for example `ground_prob`), one value a point in cloud order.
pub fn write_pcd(
    path: &Path,
    cloud: &PointCloud,
    extra: &[(&str, &[f32])],
    data: PcdData,
) -> Result<()> {
    let n = cloud.len();
    if let Some((name, v)) = extra.iter().find(|(_, v)| v.len() != n) {
        return Err(Error::InvalidArgument(format!(
            "extra field {name} has {} values for {n} points",
            v.len()
        )));
    }
    let mut schema: Vec<(&str, ValueKind, u64)> = vec![
        ("x", ValueKind::F32, 1),
        ("y", ValueKind::F32, 1),
        ("z", ValueKind::F32, 1),
    ];
    if cloud.intensity.is_some() {
        schema.push(("intensity", ValueKind::F32, 1));
    }
    if cloud.ring.is_some() {
        schema.push(("ring", ValueKind::U16, 1));
    }
    schema.extend(extra.iter().map(|(name, _)| (*name, ValueKind::F32, 1)));
    let data_kind = match data {
        PcdData::Ascii => DataKind::Ascii,
        PcdData::Binary => DataKind::Binary,
        PcdData::BinaryCompressed => DataKind::BinaryCompressed,
    };
    let wrap = |e: pcd_rs::Error| match e {
        pcd_rs::Error::IoError(io) => Error::io(path, io),
        other => Error::malformed(path, FORMAT, format!("writing: {other}")),
    };
    let mut writer = WriterInit {
        width: n as u64,
        height: 1,
        viewpoint: Default::default(),
        data_kind,
        schema: Some(schema.into_iter().collect::<Schema>()),
        version: None,
    }
    .create::<DynRecord, _>(path)
    .map_err(wrap)?;
    for (i, p) in cloud.points.iter().enumerate() {
        let mut rec = vec![
            Field::F32(vec![p[0]]),
            Field::F32(vec![p[1]]),
            Field::F32(vec![p[2]]),
        ];
        if let Some(v) = &cloud.intensity {
            rec.push(Field::F32(vec![v[i]]));
        }
        if let Some(v) = &cloud.ring {
            rec.push(Field::U16(vec![v[i]]));
        }
        rec.extend(extra.iter().map(|(_, v)| Field::F32(vec![v[i]])));
        writer.push(&DynRecord(rec)).map_err(wrap)?;
    }
    writer.finish().map_err(wrap)
}
