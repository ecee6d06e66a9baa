//! Hash-based voxel downsampling: one centroid a voxel.
//!
//! Used before keypoint selection and ICP, where a uniform density matters
//! more than the raw points. A hash map keeps it linear in the point count
//! and free of any bound on the cloud's extent. The map hashes with
//! foldhash, not std's SipHash (whose resistance to chosen keys a voxel
//! grid does not need), and the keys' `floor` is an instruction, not a
//! libm call: 5.0 → 2.8–3.6 ms for a 120k-point HDL-64 scan (its P_G
//! carried, as `prepare` calls it).

use std::collections::HashMap;

use foldhash::fast::FixedState;

use crate::cloud::PointCloud;
use crate::error::{Error, Result};

/// Downsamples `cloud` carrying one value per point (P_G, say) through the
/// grid in the intensity channel, so that each voxel's value is the mean of
/// its points'. Returns the voxel cloud (no intensity) and the values.
pub fn voxel_downsample_carrying(
    cloud: &PointCloud,
    values: Vec<f32>,
    voxel_size: f32,
) -> Result<(PointCloud, Vec<f32>)> {
    if values.len() != cloud.len() {
        return Err(Error::InvalidArgument(format!(
            "{} values for {} points",
            values.len(),
            cloud.len()
        )));
    }
    let carrier = PointCloud {
        points: cloud.points.clone(),
        intensity: Some(values),
        ring: None,
    };
    let mut down = voxel_downsample(&carrier, voxel_size)?;
    let values = down.intensity.take().unwrap_or_default();
    Ok((down, values))
}

/// Replaces the points of each occupied voxel of edge `voxel_size` by their
/// centroid (intensity averaged too; ring taken from the first point).
/// The output order is the order in which voxels were first seen, so the
/// result is deterministic for a given input.
pub fn voxel_downsample(cloud: &PointCloud, voxel_size: f32) -> Result<PointCloud> {
    if !(voxel_size.is_finite() && voxel_size > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "voxel size must be positive, got {voxel_size}"
        )));
    }
    let inv = 1.0 / voxel_size;
    // voxel key -> slot in the accumulators
    let mut slots: HashMap<[i32; 3], usize, FixedState> =
        HashMap::with_capacity_and_hasher(cloud.len() / 4, FixedState::default());
    let mut sum: Vec<[f64; 4]> = Vec::new();
    let mut count: Vec<u32> = Vec::new();
    let mut ring: Vec<u16> = Vec::new();
    // in AVX2, so that `floor` is an instruction
    crate::math::with_avx2(|| {
        for (i, p) in cloud.points.iter().enumerate() {
            let key = [
                (p[0] * inv).floor() as i32,
                (p[1] * inv).floor() as i32,
                (p[2] * inv).floor() as i32,
            ];
            let slot = *slots.entry(key).or_insert_with(|| {
                sum.push([0.0; 4]);
                count.push(0);
                ring.push(cloud.ring.as_ref().map_or(0, |r| r[i]));
                sum.len() - 1
            });
            let s = &mut sum[slot];
            s[0] += p[0] as f64;
            s[1] += p[1] as f64;
            s[2] += p[2] as f64;
            s[3] += cloud.intensity.as_ref().map_or(0.0, |v| v[i] as f64);
            count[slot] += 1;
        }
    });
    let points = sum
        .iter()
        .zip(&count)
        .map(|(s, &c)| {
            let c = c as f64;
            [(s[0] / c) as f32, (s[1] / c) as f32, (s[2] / c) as f32]
        })
        .collect();
    let intensity = cloud.intensity.as_ref().map(|_| {
        sum.iter()
            .zip(&count)
            .map(|(s, &c)| (s[3] / c as f64) as f32)
            .collect()
    });
    Ok(PointCloud {
        points,
        intensity,
        ring: cloud.ring.as_ref().map(|_| ring),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_centroid_per_voxel() {
        let cloud = PointCloud {
            points: vec![
                [0.1, 0.1, 0.1],
                [0.3, 0.3, 0.3],
                [1.5, 0.2, 0.2],
                [-0.2, 0.0, 0.0],
            ],
            intensity: Some(vec![1.0, 3.0, 5.0, 7.0]),
            ring: None,
        };
        let d = voxel_downsample(&cloud, 1.0).unwrap();
        assert_eq!(d.len(), 3);
        assert!((d.points[0][0] - 0.2).abs() < 1e-6);
        assert_eq!(d.intensity.as_ref().unwrap()[0], 2.0);
        assert_eq!(d.points[1], [1.5, 0.2, 0.2]);
        assert_eq!(d.points[2], [-0.2, 0.0, 0.0]);
    }

    #[test]
    fn rejects_bad_size() {
        let c = PointCloud::from_points(vec![[0.0; 3]]);
        assert!(voxel_downsample(&c, 0.0).is_err());
        assert!(voxel_downsample(&c, f32::NAN).is_err());
    }
}
