//! The compact keyframe encoding (record version 4, from schema 7): a
//! simulated HDL-64 keyframe in 58 KiB on disk where version 3 took 477
//! (`placemap bench encoding`; a real KITTI one in 68 KiB, where it took
//! 486; 60 and 69 at zstd level 3, before [`LEVEL`] was 9).
//!
//! Version 3 was `postcard(KeyframeRecord)`: every feature, coordinate,
//! normal and P_G an f32, so a keyframe of 1024 keypoints and some 10 000
//! ICP points was half a megabyte, 470 GB at a city's million keyframes.
//! Each array is now held at a resolution finer than what reads it can
//! tell apart, then zstd'd (the figures behind each choice are in
//! `docs/benchmarks.md`, "A city on one replica"):
//!
//! - **features**: each row on a grid of its own, [`FEATURE_LEVELS`] steps
//!   either side of zero up to the row's largest magnitude, its scale an
//!   f16. The rows are centred and unit-normalised, and the cost
//!   `1 − cos` over 58 values moves by less than what separates a match
//!   from the next candidate: at 3 steps (7 levels, 14 KB for 1024 × 58
//!   on simulated keyframes) registration through the store kept every
//!   pair and its errors within 0.001° and 0.5 mm of the 15 steps first
//!   kept (24 KB); one affine byte grid per keyframe took 35, per-row
//!   bytes 36.
//! - **the ICP cloud**: [`POINT_STEP`] integers, sorted along a Z-order
//!   curve of 0.5 m cells, each point stored as its difference from the
//!   one before, zigzag varints: neighbours on the curve are neighbours
//!   in space, so the differences are a byte or two where a 16-bit
//!   coordinate is always two (30 KB for 9 700 points; 5 mm steps took
//!   35, planar 16-bit integers 5.4 bytes a point). ICP matches against a k-d tree, so the
//!   order of its target is free.
//! - **normals**: octahedral, 128 levels in a byte for each of two
//!   coordinates (within 1.9°; point-to-plane ICP weighs residuals by
//!   them), in the cloud's order, each as its difference from the one
//!   before (13 KB for 9 700 real points, 10 KB for 9 300 simulated;
//!   256 levels took 16 and 12; the real codes themselves, 18).
//! - **keypoints**: they are cloud points (farthest-point samples of the
//!   same voxels), so each is its index in the sorted cloud; a keypoint
//!   that is not one (a record made elsewhere) sends the whole set as
//!   points of their own.
//! - **P_G**: a byte (NFC's weight is `1 − P_G`: steps of 0.004).
//! - **the descriptors**, zstd'd apart from the bulk so that they can be
//!   read alone: RING's spectra at f16's precision (5.6 KB; f32, 7.6), what a
//!   query re-ranks its best candidates by (the index holds its own
//!   code); Scan Context and learned descriptors as they were, f32.
//!
//! Decoding gives back the same [`KeyframeRecord`], its values on those
//! grids: everything after the store sees f32 as before. The coarser
//! features, normals and spectra changed no decoding (a feature's step is
//! its row's stored scale, a normal's code any byte, a spectrum an f32),
//! so records written with the finer grids first kept decode as they
//! were, beside the new ones, under the same version.

use half::f16;
use serde::{Deserialize, Serialize};

use super::records::KeyframeRecord;
use crate::descriptor::{RingDescriptor, ScanContextDescriptor};
use crate::error::{Error, Result};

/// zstd's level. 3 (its default) was within 2 % of 19 on the first compact
/// records; on these (the cloud as Z-order deltas, 7-level features) the
/// levels part: `placemap bench encoding --levels 3,6,9,12,15,19` on the
/// 16 real KITTI 00 scans put 9 at 2.2 % under 3 (69 250 bytes against
/// 70 779; 3.5 % on simulated HDL-64 keyframes) for 3 ms more of the
/// encode, which ingest pays once a keyframe, and 15's optimal parsing at
/// 8.4 % under for 23 ms more, about a tenth of a keyframe's ingest (the
/// same command ingests its 16 in 2.4 s). Decoding
/// costs the same at every level, and any level's frames decode.
pub const LEVEL: i32 = 9;

/// Steps either side of zero a feature takes (7 levels, 3 bits; 15 in the
/// first compact records, which decode by their own scales all the same;
/// what it costs the registration is measured on the benchmarks page, "A
/// city on one replica").
pub const FEATURE_LEVELS: f32 = 3.0;

/// The grid of the cloud and the keypoints (m): 1 cm, a fiftieth of the
/// 0.5 m voxels whose centroids they are (a real pair relocalized against
/// its target so stored moved 0.4 mm and 0.0006°).
pub const POINT_STEP: f32 = 0.01;

/// The Z-order curve's cell (m).
const CELL: f32 = 0.5;

/// A version 4 keyframe, as postcard writes it after the version.
#[derive(Serialize, Deserialize)]
struct Compact {
    id: u64,
    map: u64,
    session: u64,
    pose: [f64; 12],
    time: f64,
    dim: u32,
    /// zstd(postcard(Descriptors)).
    #[serde(with = "serde_bytes")]
    descriptors: Vec<u8>,
    /// zstd(postcard(Bulk)).
    #[serde(with = "serde_bytes")]
    bulk: Vec<u8>,
}

/// A keyframe's global descriptors, their own zstd section, so that a
/// query can read them without the bulk ([`descriptors`]).
#[derive(Serialize, Deserialize)]
pub struct Descriptors {
    pub descriptor: ScanContextDescriptor,
    pub global: Vec<f32>,
    pub ring: Option<RingDescriptor>,
}

#[derive(Serialize, Deserialize)]
struct Bulk {
    /// The cloud in Z order ([`Points`]).
    cloud: Points,
    /// Two bytes a point ([`octahedral`]), in the cloud's stored order,
    /// each the difference from the point before ([`normal_deltas`]).
    #[serde(with = "serde_bytes")]
    normals: Vec<u8>,
    keypoints: Keypoints,
    features: Rows,
    /// A byte a keypoint: round(255 · P_G).
    #[serde(with = "serde_bytes")]
    ground_prob: Vec<u8>,
}

/// Points on the [`POINT_STEP`] grid, each the zigzag varint difference of
/// its three integers from the point before.
#[derive(Serialize, Deserialize)]
struct Points {
    count: u32,
    #[serde(with = "serde_bytes")]
    deltas: Vec<u8>,
}

#[derive(Serialize, Deserialize)]
enum Keypoints {
    /// Varint indices into the stored cloud.
    InCloud(#[serde(with = "serde_bytes")] Vec<u8>),
    /// Points of their own, in their order.
    Own(Points),
}

/// Rows of `dim` values, each row's values `q · scale` with `|q| ≤`
/// [`FEATURE_LEVELS`].
#[derive(Serialize, Deserialize)]
struct Rows {
    /// f16 bits, a row each.
    scales: Vec<u16>,
    /// i8 codes, row-major.
    #[serde(with = "serde_bytes")]
    codes: Vec<u8>,
}

fn bad(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Store(format!("a damaged compact keyframe ({what}): {e}"))
}

fn zstd_of(value: &impl Serialize, level: i32, what: &str) -> Result<Vec<u8>> {
    let raw = postcard::to_stdvec(value).map_err(|e| bad(what, e))?;
    zstd::bulk::compress(&raw, level).map_err(|e| Error::Internal(format!("zstd ({what}): {e}")))
}

fn unzstd<T: serde::de::DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T> {
    // the decoded size is in zstd's frame header; a damaged one is refused
    // rather than trusted with an allocation
    let size = zstd::zstd_safe::get_frame_content_size(bytes)
        .ok()
        .flatten()
        .filter(|&n| n <= MAX_SECTION)
        .ok_or_else(|| bad(what, "no plausible size in its frame"))?;
    let raw = zstd::bulk::decompress(bytes, size as usize).map_err(|e| bad(what, e))?;
    postcard::from_bytes(&raw).map_err(|e| bad(what, e))
}

/// The largest section decoded (a keyframe of 64 MiB's scan is far less).
const MAX_SECTION: u64 = 256 << 20;

fn push_varint(out: &mut Vec<u8>, mut v: u32) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// The varint at `at`, and where the next one starts.
fn read_varint(bytes: &[u8], mut at: usize) -> Result<(u32, usize)> {
    let mut v = 0u32;
    for shift in (0..35).step_by(7) {
        let b = *bytes
            .get(at)
            .ok_or_else(|| bad("varints", "they end inside one"))?;
        at += 1;
        v |= u32::from(b & 0x7f).checked_shl(shift).unwrap_or(0);
        if b & 0x80 == 0 {
            return Ok((v, at));
        }
    }
    Err(bad("varints", "one longer than 5 bytes"))
}

fn zigzag(v: i32) -> u32 {
    ((v << 1) ^ (v >> 31)) as u32
}

fn unzigzag(u: u32) -> i32 {
    ((u >> 1) as i32) ^ -((u & 1) as i32)
}

/// A coordinate on the [`POINT_STEP`] grid (±10 000 km fit an i32; what
/// does not, or is not finite, is clamped: a keyframe's points lie within
/// its sensor's range).
fn grid(v: f32) -> i32 {
    let q = (f64::from(v) / f64::from(POINT_STEP)).round();
    if q.is_nan() {
        0
    } else {
        q.clamp(f64::from(i32::MIN / 2), f64::from(i32::MAX / 2)) as i32
    }
}

/// 21 bits of `v`, spread to every third bit.
fn spread(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | x << 32) & 0x1f00000000ffff;
    x = (x | x << 16) & 0x1f0000ff0000ff;
    x = (x | x << 8) & 0x100f00f00f00f00f;
    x = (x | x << 4) & 0x10c30c30c30c30c3;
    (x | x << 2) & 0x1249249249249249
}

/// A point's place on the Z-order curve of [`CELL`] cells.
fn z_order(q: [i32; 3]) -> u64 {
    let per_cell = (CELL / POINT_STEP).round() as i64;
    let cell =
        |v: i32| (i64::from(v).div_euclid(per_cell) + (1 << 20)).clamp(0, (1 << 21) - 1) as u64;
    spread(cell(q[0])) | spread(cell(q[1])) << 1 | spread(cell(q[2])) << 2
}

impl Points {
    fn of(grid_points: impl Iterator<Item = [i32; 3]>) -> Points {
        let mut deltas = Vec::new();
        let (mut last, mut count) = ([0i32; 3], 0u32);
        for q in grid_points {
            for k in 0..3 {
                push_varint(&mut deltas, zigzag(q[k].wrapping_sub(last[k])));
            }
            last = q;
            count += 1;
        }
        Points { count, deltas }
    }

    fn points(&self) -> Result<Vec<[f32; 3]>> {
        // every point is at least three bytes: a count past that is damage
        if self.count as usize > self.deltas.len() / 3 {
            return Err(bad("points", "more points than bytes"));
        }
        let mut out = Vec::with_capacity(self.count as usize);
        let (mut q, mut at) = ([0i32; 3], 0);
        for _ in 0..self.count {
            for v in &mut q {
                let (u, next) = read_varint(&self.deltas, at)?;
                *v = v.wrapping_add(unzigzag(u));
                at = next;
            }
            out.push(q.map(|v| (f64::from(v) * f64::from(POINT_STEP)) as f32));
        }
        if at != self.deltas.len() {
            return Err(bad("points", "bytes past the last point"));
        }
        Ok(out)
    }
}

impl Rows {
    fn of(values: &[f32], dim: usize) -> Rows {
        let dim = dim.max(1);
        let mut scales = Vec::with_capacity(values.len() / dim);
        let mut codes = Vec::with_capacity(values.len());
        for row in values.chunks(dim) {
            let far = row
                .iter()
                .fold(0f32, |m, v| if v.is_finite() { m.max(v.abs()) } else { m });
            // the scale is rounded to f16 first, and the codes made
            // against the rounded one, so that decoding meets them
            let scale = f16::from_f32(far / FEATURE_LEVELS);
            let s = scale.to_f32();
            scales.push(scale.to_bits());
            codes.extend(row.iter().map(|v| {
                let q = if s > 0.0 && v.is_finite() {
                    (v / s).round()
                } else {
                    0.0
                };
                q.clamp(-FEATURE_LEVELS, FEATURE_LEVELS) as i8 as u8
            }));
        }
        Rows { scales, codes }
    }

    fn values(&self, dim: usize) -> Result<Vec<f32>> {
        if self.codes.len() != self.scales.len() * dim {
            return Err(bad("features", "codes and scales disagree"));
        }
        Ok(self
            .codes
            .chunks(dim.max(1))
            .zip(&self.scales)
            .flat_map(|(row, &s)| {
                let s = f16::from_bits(s).to_f32();
                row.iter().map(move |&q| f32::from(q as i8) * s)
            })
            .collect())
    }
}

/// A unit normal in two bytes: projected onto the octahedron |x|+|y|+|z|
/// = 1, its lower half folded over the upper, the two coordinates left in
/// [−1, 1] a byte each, at 128 levels. Unlike two angles it spends its
/// codes evenly over the sphere.
pub fn octahedral(n: [f32; 3]) -> [u8; 2] {
    let l1 = n[0].abs() + n[1].abs() + n[2].abs();
    if !(l1 > 0.0 && l1.is_finite()) {
        return [128, 128];
    }
    let (mut u, mut v) = (n[0] / l1, n[1] / l1);
    if n[2] < 0.0 {
        (u, v) = ((1.0 - v.abs()).copysign(u), (1.0 - u.abs()).copysign(v));
    }
    // 128 levels a coordinate, written as the even bytes (2q / 255 is
    // q / 127.5: decoding needs no change, and older codes, every byte,
    // still decode): the deltas then take half the alphabet
    let byte = |c: f32| (2.0 * ((c * 0.5 + 0.5) * 127.5).round()).clamp(0.0, 255.0) as u8;
    [byte(u), byte(v)]
}

/// The unit normal of [`octahedral`]'s two bytes.
pub fn from_octahedral(q: [u8; 2]) -> [f32; 3] {
    let c = |b: u8| f32::from(b) / 255.0 * 2.0 - 1.0;
    let (mut u, mut v) = (c(q[0]), c(q[1]));
    let z = 1.0 - u.abs() - v.abs();
    if z < 0.0 {
        (u, v) = ((1.0 - v.abs()).copysign(u), (1.0 - u.abs()).copysign(v));
    }
    let norm = (u * u + v * v + z * z).sqrt();
    [u / norm, v / norm, z / norm]
}

/// Octahedral codes as each one's difference from the one before
/// (wrapping bytes): neighbours on the curve lie on one surface, so the
/// differences are mostly near zero, where the codes themselves are not.
fn normal_deltas(codes: impl Iterator<Item = [u8; 2]>) -> Vec<u8> {
    let mut last = [0u8; 2];
    let mut out = Vec::new();
    for q in codes {
        out.push(q[0].wrapping_sub(last[0]));
        out.push(q[1].wrapping_sub(last[1]));
        last = q;
    }
    out
}

/// The normals of [`normal_deltas`]' bytes.
fn normals_of(deltas: &[u8]) -> Vec<[f32; 3]> {
    let mut last = [0u8; 2];
    deltas
        .chunks_exact(2)
        .map(|d| {
            last = [last[0].wrapping_add(d[0]), last[1].wrapping_add(d[1])];
            from_octahedral(last)
        })
        .collect()
}

/// The cloud's stored order (Z order, ties by position then by index, so
/// that one cloud always encodes to the same bytes), with its grid points.
fn stored_order(cloud: &[[f32; 3]]) -> (Vec<usize>, Vec<[i32; 3]>) {
    let grid_points: Vec<[i32; 3]> = cloud.iter().map(|p| p.map(grid)).collect();
    // each key made once: `sort_by_key` made two a comparison, and the Z
    // order's bit spreading in them was 44 % of `bench scale`'s writing
    // (made keyframes are mirrored clouds, out of order as ingest's voxel
    // clouds are). The index makes every key distinct, so an unstable sort
    // gives the one order
    let mut keyed: Vec<(u64, [i32; 3], usize)> = grid_points
        .iter()
        .enumerate()
        .map(|(i, &q)| (z_order(q), q, i))
        .collect();
    keyed.sort_unstable();
    let order = keyed.into_iter().map(|(_, _, i)| i).collect();
    (order, grid_points)
}

/// Each keypoint as its index in the stored cloud, if every one is a
/// cloud point.
fn keypoints_in_cloud(
    keypoints: &[[f32; 3]],
    cloud: &[[f32; 3]],
    order: &[usize],
) -> Option<Vec<u8>> {
    let bits = |p: &[f32; 3]| p.map(f32::to_bits);
    let mut at = std::collections::HashMap::with_capacity_and_hasher(
        cloud.len(),
        foldhash::fast::FixedState::default(),
    );
    for (stored, &i) in order.iter().enumerate() {
        at.entry(bits(&cloud[i])).or_insert(stored as u32);
    }
    let mut out = Vec::with_capacity(keypoints.len() * 2);
    for k in keypoints {
        push_varint(&mut out, *at.get(&bits(k))?);
    }
    Some(out)
}

/// `v` rounded to f16's precision, kept an f32: its 13 low mantissa bits
/// zero, which zstd then all but drops. RING's exact spectra are what a
/// query re-ranks its best 20 by (the index ranks by its own code), and a
/// relative 5e-4 moves their correlations by under 1e-3; read as f32, so
/// records written before decode as they did.
fn half_precision(v: f32) -> f32 {
    f16::from_f32(v).to_f32()
}

/// A keyframe in the compact encoding, after its version.
pub fn encode(kf: &KeyframeRecord) -> Result<Vec<u8>> {
    encode_at(kf, LEVEL)
}

/// [`encode`] at another zstd level (`bench encoding --levels`).
pub fn encode_at(kf: &KeyframeRecord, level: i32) -> Result<Vec<u8>> {
    let descriptors = Descriptors {
        descriptor: kf.descriptor.clone(),
        global: kf.global.clone(),
        ring: kf.ring.as_ref().map(|r| RingDescriptor {
            angular: r.angular.iter().copied().map(half_precision).collect(),
            key: r.key.iter().copied().map(half_precision).collect(),
            bev: r.bev.clone(),
        }),
    };
    let (order, grid_points) = stored_order(&kf.cloud);
    let normal = |i: usize| kf.normals.get(i).copied().unwrap_or([0.0; 3]);
    if kf.normals.len() != kf.cloud.len() {
        return Err(Error::InvalidArgument(format!(
            "keyframe {}: {} normals for {} points",
            kf.id,
            kf.normals.len(),
            kf.cloud.len()
        )));
    }
    let dim = kf.dim as usize;
    if (dim == 0 && !kf.features.is_empty()) || (dim > 0 && !kf.features.len().is_multiple_of(dim))
    {
        // what decoding would refuse is refused before it is acknowledged
        return Err(Error::InvalidArgument(format!(
            "keyframe {}: {} features are not rows of {dim}",
            kf.id,
            kf.features.len()
        )));
    }
    let keypoints = match keypoints_in_cloud(&kf.keypoints, &kf.cloud, &order) {
        Some(indices) => Keypoints::InCloud(indices),
        None => Keypoints::Own(Points::of(kf.keypoints.iter().map(|p| p.map(grid)))),
    };
    let bulk = Bulk {
        cloud: Points::of(order.iter().map(|&i| grid_points[i])),
        normals: normal_deltas(order.iter().map(|&i| octahedral(normal(i)))),
        keypoints,
        features: Rows::of(&kf.features, kf.dim as usize),
        ground_prob: kf
            .ground_prob
            .iter()
            .map(|p| (p.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect(),
    };
    let compact = Compact {
        id: kf.id,
        map: kf.map,
        session: kf.session,
        pose: kf.pose,
        time: kf.time,
        dim: kf.dim,
        descriptors: zstd_of(&descriptors, level, "descriptors")?,
        bulk: zstd_of(&bulk, level, "bulk")?,
    };
    postcard::to_stdvec(&compact).map_err(|e| bad("record", e))
}

/// Where a keyframe's compact bytes go: each part of it zstd'd alone, in
/// bytes (for `bench encoding`; together they come to a little more than
/// [`encode`]'s one frame).
pub fn breakdown(kf: &KeyframeRecord) -> Result<Vec<(&'static str, usize)>> {
    let bytes = encode(kf)?;
    let c: Compact = postcard::from_bytes(&bytes).map_err(|e| bad("record", e))?;
    let b: Bulk = unzstd(&c.bulk, "bulk")?;
    fn alone(value: &impl Serialize, what: &str) -> Result<usize> {
        Ok(zstd_of(value, LEVEL, what)?.len())
    }
    Ok(vec![
        ("descriptors", c.descriptors.len()),
        ("cloud", alone(&b.cloud, "cloud")?),
        ("normals", alone(&b.normals, "normals")?),
        ("keypoints", alone(&b.keypoints, "keypoints")?),
        ("features", alone(&b.features, "features")?),
        ("p_g", alone(&b.ground_prob, "p_g")?),
        ("total", bytes.len()),
    ])
}

/// The global descriptors from [`encode`]'s bytes, the bulk left
/// compressed: on the real KITTI keyframes of `bench encoding`, 5.7 KB
/// of zstd of a keyframe's 69 KiB.
pub fn descriptors(bytes: &[u8]) -> Result<Descriptors> {
    let c: Compact = postcard::from_bytes(bytes).map_err(|e| bad("record", e))?;
    unzstd(&c.descriptors, "descriptors")
}

/// A keyframe from [`encode`]'s bytes.
pub fn decode(bytes: &[u8]) -> Result<KeyframeRecord> {
    let c: Compact = postcard::from_bytes(bytes).map_err(|e| bad("record", e))?;
    let d: Descriptors = unzstd(&c.descriptors, "descriptors")?;
    let b: Bulk = unzstd(&c.bulk, "bulk")?;
    let cloud = b.cloud.points()?;
    if b.normals.len() != 2 * cloud.len() {
        return Err(bad("normals", "not two bytes a point"));
    }
    let keypoints = match &b.keypoints {
        Keypoints::Own(points) => points.points()?,
        Keypoints::InCloud(indices) => {
            let mut out = Vec::with_capacity(indices.len() / 2);
            let mut at = 0;
            while at < indices.len() {
                let (i, next) = read_varint(indices, at)?;
                at = next;
                out.push(
                    *cloud
                        .get(i as usize)
                        .ok_or_else(|| bad("keypoints", "an index past the cloud"))?,
                );
            }
            out
        }
    };
    Ok(KeyframeRecord {
        id: c.id,
        map: c.map,
        session: c.session,
        pose: c.pose,
        time: c.time,
        descriptor: d.descriptor,
        keypoints,
        features: b.features.values(c.dim as usize)?,
        dim: c.dim,
        ground_prob: b
            .ground_prob
            .iter()
            .map(|&q| f32::from(q) / 255.0)
            .collect(),
        normals: normals_of(&b.normals),
        cloud,
        global: d.global,
        ring: d.ring,
        index_code: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn normals_come_back_within_two_degrees() {
        let mut rng = Rng::new(4);
        let mut worst = 1f32;
        for _ in 0..20_000 {
            let v = [
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
            ];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            if n < 1e-3 {
                continue;
            }
            let u = [v[0] / n, v[1] / n, v[2] / n];
            let w = from_octahedral(octahedral(u));
            worst = worst.min(u[0] * w[0] + u[1] * w[1] + u[2] * w[2]);
        }
        // cos 1.9° (128 levels a coordinate; at 256 the worst was 1.2°)
        assert!(worst > 0.99945, "worst cosine {worst}");
        for axis in [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]] {
            let w = from_octahedral(octahedral(axis));
            let dot: f32 = axis.iter().zip(w).map(|(a, b)| a * b).sum();
            assert!(dot > 0.9999, "{axis:?} → {w:?}");
        }
    }

    fn keyframe(rng: &mut Rng, points: usize, keys: usize, dim: usize) -> KeyframeRecord {
        let cloud: Vec<[f32; 3]> = (0..points)
            .map(|_| {
                [
                    rng.range(-80.0, 80.0),
                    rng.range(-80.0, 80.0),
                    rng.range(-3.0, 10.0),
                ]
            })
            .collect();
        let normals = (0..points)
            .map(|_| {
                let v = [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), 1.0f32];
                let n = (v[0] * v[0] + v[1] * v[1] + 1.0).sqrt();
                v.map(|c| c / n)
            })
            .collect();
        // keypoints as the pipeline draws them: cloud points
        let keypoints = (0..keys).map(|k| cloud[(k * 7) % points]).collect();
        let features = (0..keys * dim).map(|_| rng.range(-0.5, 0.5)).collect();
        KeyframeRecord {
            id: 1,
            map: 2,
            session: 3,
            pose: [0.5; 12],
            time: 0.5,
            descriptor: Default::default(),
            keypoints,
            features,
            dim: dim as u32,
            ground_prob: (0..keys).map(|k| k as f32 / keys as f32).collect(),
            cloud,
            normals,
            global: vec![0.25; 4],
            ring: None,
            index_code: None,
        }
    }

    /// The sections as they were declared before their byte vectors were
    /// read as bytes (`serde_bytes`): every stored compact keyframe was
    /// written so.
    mod before {
        use serde::{Deserialize, Serialize};

        #[derive(Serialize, Deserialize)]
        pub struct Compact {
            pub id: u64,
            pub map: u64,
            pub session: u64,
            pub pose: [f64; 12],
            pub time: f64,
            pub dim: u32,
            pub descriptors: Vec<u8>,
            pub bulk: Vec<u8>,
        }
        #[derive(Serialize, Deserialize)]
        pub struct Bulk {
            pub cloud: Points,
            pub normals: Vec<u8>,
            pub keypoints: Keypoints,
            pub features: Rows,
            pub ground_prob: Vec<u8>,
        }
        #[derive(Serialize, Deserialize)]
        pub struct Points {
            pub count: u32,
            pub deltas: Vec<u8>,
        }
        #[derive(Serialize, Deserialize)]
        pub enum Keypoints {
            InCloud(Vec<u8>),
            Own(Points),
        }
        #[derive(Serialize, Deserialize)]
        pub struct Rows {
            pub scales: Vec<u16>,
            pub codes: Vec<u8>,
        }
        #[derive(Serialize, Deserialize)]
        pub struct Ring {
            pub angular: Vec<f32>,
            pub key: Vec<f32>,
            pub bev: Vec<u8>,
        }
        #[derive(Serialize, Deserialize)]
        pub struct IndexCode {
            pub key: Vec<f32>,
            pub bytes: Vec<u8>,
        }
    }

    #[test]
    fn byte_vectors_read_as_bytes_keep_the_bytes_written_before() {
        use crate::descriptor::{GlobalDescriptor, Ring};
        let mut rng = Rng::new(12);
        let mut kf = keyframe(&mut rng, 3000, 128, 33);
        let cloud = crate::cloud::PointCloud::from_points(kf.cloud.clone());
        kf.ring = Some(Ring::default().describe(&cloud, None));
        let now = encode(&kf).unwrap();
        // the record, and the bulk inside it, read by the old declarations
        // and written again by them: the same bytes
        let old: before::Compact = postcard::from_bytes(&now).unwrap();
        assert_eq!(postcard::to_allocvec(&old).unwrap(), now);
        let raw = zstd::stream::decode_all(&old.bulk[..]).unwrap();
        let bulk: before::Bulk = postcard::from_bytes(&raw).unwrap();
        assert!(matches!(bulk.keypoints, before::Keypoints::InCloud(_)));
        assert_eq!(postcard::to_allocvec(&bulk).unwrap(), raw);
        let own = Keypoints::Own(Points {
            count: 2,
            deltas: vec![1, 2, 3, 200],
        });
        let old_own: before::Keypoints =
            postcard::from_bytes(&postcard::to_allocvec(&own).unwrap()).unwrap();
        let before::Keypoints::Own(p) = &old_own else {
            panic!("another variant")
        };
        assert_eq!((p.count, &p.deltas[..]), (2, &[1u8, 2, 3, 200][..]));
        // a RING and an index code as the old declarations wrote them,
        // read by today's
        let r = kf.ring.as_ref().unwrap();
        let old_ring = before::Ring {
            angular: r.angular.clone(),
            key: r.key.clone(),
            bev: r.bev.clone(),
        };
        let back: RingDescriptor =
            postcard::from_bytes(&postcard::to_allocvec(&old_ring).unwrap()).unwrap();
        assert_eq!(&back, r);
        assert_eq!(
            postcard::to_allocvec(&back).unwrap(),
            postcard::to_allocvec(&old_ring).unwrap()
        );
        let code = before::IndexCode {
            key: vec![0.5; 30],
            bytes: (0..1500).map(|i| (i * 7) as u8).collect(),
        };
        let written = postcard::to_allocvec(&code).unwrap();
        let read: crate::store::IndexCode = postcard::from_bytes(&written).unwrap();
        assert_eq!((read.key, read.bytes), (code.key, code.bytes));
        // and the whole keyframe decodes as it did
        assert_eq!(
            decode(&now).unwrap(),
            decode(&postcard::to_allocvec(&old).unwrap()).unwrap()
        );
    }

    #[test]
    fn a_keyframe_comes_back_on_its_grids() {
        let mut rng = Rng::new(9);
        let kf = keyframe(&mut rng, 3000, 256, 58);
        let back = decode(&encode(&kf).unwrap()).unwrap();
        assert_eq!(
            (
                back.id,
                back.map,
                back.session,
                back.dim,
                back.pose,
                back.time
            ),
            (1, 2, 3, 58, kf.pose, kf.time)
        );
        assert_eq!(back.global, kf.global);
        // the cloud comes back reordered: match each point to its original
        // through the normals' order-free twin, the nearest grid point
        let key = |p: &[f32; 3]| p.map(grid);
        let mut original = std::collections::HashMap::new();
        for (p, n) in kf.cloud.iter().zip(&kf.normals) {
            original.insert(key(p), (*p, *n));
        }
        assert_eq!(back.cloud.len(), kf.cloud.len());
        for (p, n) in back.cloud.iter().zip(&back.normals) {
            let (q, m) = original[&key(p)];
            for k in 0..3 {
                assert!(
                    (p[k] - q[k]).abs() <= 0.5 * POINT_STEP + 1e-4,
                    "{p:?} {q:?}"
                );
            }
            let dot: f32 = n.iter().zip(m).map(|(a, b)| a * b).sum();
            assert!(dot > 0.99945);
        }
        // keypoints keep their order, each on the grid of its original,
        // and stay cloud points
        assert!(back.keypoints.iter().all(|k| back.cloud.contains(k)));
        for (a, b) in kf.keypoints.iter().zip(&back.keypoints) {
            assert_eq!(key(a), key(b));
        }
        for (row, back_row) in kf.features.chunks(58).zip(back.features.chunks(58)) {
            let far = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (a, b) in row.iter().zip(back_row) {
                assert!((a - b).abs() <= 0.52 * far / FEATURE_LEVELS + 1e-6);
            }
        }
        for (a, b) in kf.ground_prob.iter().zip(&back.ground_prob) {
            assert!((a - b).abs() <= 0.5 / 255.0 + 1e-6);
        }
    }

    #[test]
    fn every_zstd_level_gives_back_the_same_keyframe() {
        use crate::descriptor::{GlobalDescriptor, Ring};
        let mut rng = Rng::new(21);
        let mut kf = keyframe(&mut rng, 3000, 256, 58);
        let cloud = crate::cloud::PointCloud::from_points(kf.cloud.clone());
        kf.ring = Some(Ring::default().describe(&cloud, None));
        // the level is the encoder's alone: each decodes to the same
        // values, to the bit (version 3's bytes hold every f32 whole)
        let exact =
            |bytes: &[u8]| crate::store::keyframe_value_at(&decode(bytes).unwrap(), 6).unwrap();
        let at_level = encode(&kf).unwrap();
        let sizes: Vec<usize> = [1, 3, 19]
            .into_iter()
            .map(|level| {
                let bytes = encode_at(&kf, level).unwrap();
                assert_eq!(exact(&bytes), exact(&at_level), "level {level}");
                bytes.len()
            })
            .collect();
        // and the levels do differ: 19 is the smallest
        assert!(sizes[2] < sizes[0], "{sizes:?}");
    }

    #[test]
    fn the_descriptors_read_alone_are_the_keyframes() {
        use crate::descriptor::{GlobalDescriptor, Ring};
        let mut rng = Rng::new(4);
        let mut kf = keyframe(&mut rng, 2000, 64, 8);
        let cloud = crate::cloud::PointCloud::from_points(kf.cloud.clone());
        kf.ring = Some(Ring::default().describe(&cloud, None));
        kf.descriptor.ring_key = vec![0.5; 20];
        // a compact value, and an old one a re-encoding has not reached
        for schema in [crate::store::COMPACT_SCHEMA, 6] {
            let value = crate::store::keyframe_value_at(&kf, schema).unwrap();
            let d = crate::store::decode_descriptors(&value).unwrap();
            // the whole keyframe decoded holds the same RING: f16's
            // precision in the compact one (within 5e-4 of each value's
            // size), the f32 itself in the old
            let whole = crate::store::decode_keyframe(&value).unwrap();
            assert_eq!(d.ring, whole.ring, "schema {schema}");
            let (a, b) = (d.ring.as_ref().unwrap(), kf.ring.as_ref().unwrap());
            assert_eq!(a.bev, b.bev);
            for (x, y) in a
                .angular
                .iter()
                .chain(&a.key)
                .zip(b.angular.iter().chain(&b.key))
            {
                assert!(
                    (x - y).abs() <= y.abs() / 1024.0 + 1e-7,
                    "schema {schema}: {x} for {y}"
                );
            }
            if schema < crate::store::COMPACT_SCHEMA {
                assert_eq!(d.ring, kf.ring);
            }
            assert_eq!(
                (d.descriptor, d.global),
                (kf.descriptor.clone(), kf.global.clone())
            );
        }
        assert!(crate::store::decode_descriptors(&[0; 4]).is_err());
    }

    #[test]
    fn keypoints_off_the_cloud_and_odd_arrays_survive() {
        let mut rng = Rng::new(5);
        let mut kf = keyframe(&mut rng, 50, 10, 3);
        kf.keypoints[3] = [1000.0, -2000.0, 0.001];
        let back = decode(&encode(&kf).unwrap()).unwrap();
        assert_eq!(back.keypoints[3], [1000.0, -2000.0, 0.0]);
        // a constant row, a zero row, an empty keyframe
        kf.features[..3].copy_from_slice(&[0.25; 3]);
        kf.features[3..6].copy_from_slice(&[0.0; 3]);
        let back = decode(&encode(&kf).unwrap()).unwrap();
        assert!(back.features[..3].iter().all(|v| (v - 0.25).abs() < 1e-3));
        assert_eq!(back.features[3..6], [0.0; 3]);
        let empty = KeyframeRecord {
            keypoints: vec![],
            features: vec![],
            ground_prob: vec![],
            cloud: vec![],
            normals: vec![],
            ..kf.clone()
        };
        let back = decode(&encode(&empty).unwrap()).unwrap();
        assert!(back.cloud.is_empty() && back.keypoints.is_empty());
        // normals that do not match the cloud are refused, not guessed
        let mut odd = kf.clone();
        odd.normals.pop();
        assert!(encode(&odd).is_err());
        let mut ragged = kf;
        ragged.features.pop();
        assert!(encode(&ragged).is_err());
    }

    #[test]
    fn varints_and_zigzag_round_trip() {
        let mut out = Vec::new();
        let values = [0u32, 1, 127, 128, 300, 1 << 21, u32::MAX];
        values.iter().for_each(|&v| push_varint(&mut out, v));
        let mut at = 0;
        for &v in &values {
            let (got, next) = read_varint(&out, at).unwrap();
            assert_eq!(got, v);
            at = next;
        }
        assert!(read_varint(&out, at).is_err());
        for v in [0, 1, -1, 12345, -12345, i32::MAX / 2, i32::MIN / 2] {
            assert_eq!(unzigzag(zigzag(v)), v);
        }
        // the curve keeps a cell's points together
        let per_cell = (CELL / POINT_STEP).round() as i32;
        let last = per_cell - 1;
        assert_eq!(z_order([0, 0, 0]), z_order([last, last, last]));
        assert_ne!(z_order([0, 0, 0]), z_order([per_cell, 0, 0]));
        assert_ne!(z_order([0, 0, 0]), z_order([-1, 0, 0]));
    }

    #[test]
    fn the_stored_order_is_by_cell_then_position_then_index() {
        // points in several cells, some in one cell, some on one grid
        // point (twins, which only their index tells apart)
        let mut rng = Rng::new(9);
        let mut cloud: Vec<[f32; 3]> = (0..3000)
            .map(|_| {
                [
                    rng.range(-3.0, 3.0),
                    rng.range(-3.0, 3.0),
                    rng.range(-1.0, 1.0),
                ]
            })
            .collect();
        cloud.extend_from_within(100..400);
        let (order, grid_points) = stored_order(&cloud);
        let mut seen = order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..cloud.len()).collect::<Vec<_>>());
        let key = |i: usize| (z_order(grid_points[i]), grid_points[i], i);
        for w in order.windows(2) {
            assert!(
                key(w[0]) < key(w[1]),
                "{:?} before {:?}",
                key(w[0]),
                key(w[1])
            );
        }
        // a twin comes right after its original
        let at = |i: usize| order.iter().position(|&j| j == i).unwrap();
        assert_eq!(at(3000), at(100) + 1);
    }

    #[test]
    fn damaged_bytes_are_an_error_not_a_panic() {
        let mut rng = Rng::new(3);
        let kf = keyframe(&mut rng, 40, 8, 4);
        let bytes = encode(&kf).unwrap();
        for cut in [1, bytes.len() / 2, bytes.len() - 1] {
            assert!(decode(&bytes[..cut]).is_err());
        }
        for at in (0..bytes.len()).step_by(7) {
            let mut flipped = bytes.clone();
            flipped[at] ^= 0xff;
            let _ = decode(&flipped);
        }
    }
}
