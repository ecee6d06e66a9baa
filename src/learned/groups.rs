//! What the local encoder sees of a keypoint: its k nearest points, laid
//! out in the keypoint's own upright frame (on the CPU, with kiddo).
//!
//! The frame is what makes the features turn with the sensor for free: z
//! stays gravity's, and x is the major axis of the neighbours' horizontal
//! spread, its sign fixed by their third moment along it. A vehicle that
//! comes back the other way sees the same neighbourhood in the same frame,
//! so reverse loops need no learning beyond small roll and pitch, which
//! the augmentation covers. Neighbour sets are kept as indices: a rigid
//! motion leaves them as they are, so an augmented copy of a scan only
//! re-lays its groups out.

use rayon::prelude::*;

use crate::features::PointTree;

/// Channels per neighbour: x, y, z in the local frame (m / [`SCALE`]), the
/// neighbour's P_G, and the keypoint's height in the sensor frame
/// (m / [`HEIGHT_SCALE`]).
pub const CHANNELS: usize = 5;
const SCALE: f32 = 2.0;
const HEIGHT_SCALE: f32 = 4.0;

/// Each keypoint's `k` nearest points (itself first), as indices; fewer
/// points than `k` repeat the nearest.
pub fn neighbours(
    points: &[[f32; 3]],
    tree: &PointTree,
    keypoints: &[usize],
    k: usize,
) -> Vec<u32> {
    keypoints
        .par_iter()
        .flat_map_iter(|&p| {
            let found = tree.within(&points[p], f32::INFINITY, k);
            let first = found.first().map_or(p as u32, |f| f.0 as u32);
            (0..k).map(move |i| found.get(i).map_or(first, |f| f.0 as u32))
        })
        .collect()
}

/// The encoder's input for `keypoints`, row-major [N, k, CHANNELS]:
/// `nbrs` from [`neighbours`], `points` in any rigid pose of the scan they
/// were found in.
pub fn lay_out(
    points: &[[f32; 3]],
    ground_prob: &[f32],
    keypoints: &[usize],
    nbrs: &[u32],
    k: usize,
) -> Vec<f32> {
    keypoints
        .par_iter()
        .enumerate()
        .flat_map_iter(|(row, &p)| {
            let c = points[p];
            let group = &nbrs[row * k..(row + 1) * k];
            let d: Vec<[f32; 3]> = group
                .iter()
                .map(|&j| {
                    let q = points[j as usize];
                    [q[0] - c[0], q[1] - c[1], q[2] - c[2]]
                })
                .collect();
            let (ex, ey) = upright_axis(&d);
            let height = c[2] / HEIGHT_SCALE;
            group
                .iter()
                .zip(d)
                .flat_map(move |(&j, v)| {
                    let x = v[0] * ex + v[1] * ey;
                    let y = -v[0] * ey + v[1] * ex;
                    [
                        x / SCALE,
                        y / SCALE,
                        v[2] / SCALE,
                        ground_prob.get(j as usize).copied().unwrap_or(0.0),
                        height,
                    ]
                })
                .collect::<Vec<f32>>()
        })
        .collect()
}

/// The unit horizontal axis of the offsets' largest spread, signed so that
/// their third moment along it is not negative; (1, 0) when they have none.
fn upright_axis(d: &[[f32; 3]]) -> (f32, f32) {
    let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
    for v in d {
        sxx += v[0] * v[0];
        sxy += v[0] * v[1];
        syy += v[1] * v[1];
    }
    if sxx + syy < 1e-12 {
        return (1.0, 0.0);
    }
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (mut ex, mut ey) = (theta.cos(), theta.sin());
    let m3: f32 = d.iter().map(|v| (v[0] * ex + v[1] * ey).powi(3)).sum();
    if m3 < 0.0 {
        (ex, ey) = (-ex, -ey);
    }
    (ex, ey)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::Pose;

    /// Turning the scan about z (and moving it) leaves the layout as it was.
    #[test]
    fn the_layout_does_not_turn_with_the_scan() {
        let mut rng = crate::rng::Rng::new(7);
        let mut rnd = || rng.range(-1.0, 1.0);
        let pts: Vec<[f32; 3]> = (0..400)
            .map(|_| [rnd() * 10.0, rnd() * 6.0 + rnd() * rnd() * 3.0, rnd()])
            .collect();
        let pg: Vec<f32> = (0..pts.len()).map(|i| (i % 7) as f32 / 7.0).collect();
        let keys = [3usize, 50, 200, 399];
        let tree = PointTree::new(&pts).unwrap();
        let nb = neighbours(&pts, &tree, &keys, 16);
        let a = lay_out(&pts, &pg, &keys, &nb, 16);
        let t = Pose::from_parts(
            nalgebra::Vector3::new(4.0, -2.0, 0.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 2.5),
        );
        let moved: Vec<[f32; 3]> = pts.iter().map(|&p| t.transform_point(p)).collect();
        let b = lay_out(&moved, &pg, &keys, &nb, 16);
        assert_eq!(a.len(), keys.len() * 16 * CHANNELS);
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-4, "moved by {worst}");
    }
}
