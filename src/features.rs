//! Keypoints and their local features F, the inputs of the transport plan.
//!
//! Keypoints: voxel-downsample, then farthest-point sampling to N, so they
//! cover the scan evenly whatever its density. Features: FPFH (Rusu et al.,
//! 33-d), which needs no training, on normals from a radius search (kiddo).
//! A learned encoder will implement the same [`LocalFeatures`] trait.

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

/// Local features for chosen keypoints of a cloud.
pub trait LocalFeatures: Send + Sync {
    /// Feature length D.
    fn dim(&self) -> usize;
    /// Features of `keypoints` (indices into `points`), row-major N × D.
    fn compute(&self, points: &[[f32; 3]], keypoints: &[usize]) -> Vec<f32>;
}

/// Farthest-point sampling: `n` indices spread as evenly as the points
/// allow, starting from the point nearest the centroid (deterministic).
pub fn farthest_point_sampling(points: &[[f32; 3]], n: usize) -> Vec<usize> {
    if points.len() <= n {
        return (0..points.len()).collect();
    }
    let c = points.iter().fold([0.0f64; 3], |a, p| {
        [a[0] + p[0] as f64, a[1] + p[1] as f64, a[2] + p[2] as f64]
    });
    let c = [
        c[0] / points.len() as f64,
        c[1] / points.len() as f64,
        c[2] / points.len() as f64,
    ];
    let d2 = |p: &[f32; 3], q: &[f32; 3]| {
        (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
    };
    let first = (0..points.len())
        .min_by(|&a, &b| {
            let da: f64 = (0..3).map(|k| (points[a][k] as f64 - c[k]).powi(2)).sum();
            let db: f64 = (0..3).map(|k| (points[b][k] as f64 - c[k]).powi(2)).sum();
            da.total_cmp(&db)
        })
        .unwrap_or(0);
    let mut chosen = Vec::with_capacity(n);
    let mut dist = vec![f32::INFINITY; points.len()];
    let mut cur = first;
    for _ in 0..n {
        chosen.push(cur);
        let q = points[cur];
        let (best, _) = dist
            .par_iter_mut()
            .zip(points.par_iter())
            .enumerate()
            .map(|(i, (d, p))| {
                *d = d.min(d2(p, &q));
                (i, *d)
            })
            .reduce(
                || (0, f32::NEG_INFINITY),
                |a, b| {
                    if b.1 > a.1 || (b.1 == a.1 && b.0 < a.0) {
                        b
                    } else {
                        a
                    }
                },
            );
        cur = best;
    }
    chosen
}

/// A k-d tree over a cloud, for radius and k-NN searches.
pub struct PointTree {
    tree: ImmutableKdTree<f32, 3>,
}

impl PointTree {
    pub fn new(points: &[[f32; 3]]) -> Option<PointTree> {
        ImmutableKdTree::<f32, 3>::new_from_slice(points)
            .ok()
            .map(|tree| PointTree { tree })
    }

    /// Indices and squared distances of the points within `radius`, nearest
    /// first, at most `max`.
    pub fn within(&self, p: &[f32; 3], radius: f32, max: usize) -> Vec<(usize, f32)> {
        let Some(m) = NonZero::new(max) else {
            return Vec::new();
        };
        self.tree
            .query(p)
            .nearest_n::<SquaredEuclidean<f32>>(m)
            .within(radius * radius)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }

    /// The nearest point and its squared distance.
    pub fn nearest(&self, p: &[f32; 3]) -> (usize, f32) {
        let r = self
            .tree
            .query(p)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        (r.item as usize, r.distance)
    }
}

/// Unit normals by PCA over each point's neighbours within `radius`,
/// oriented towards the sensor at the origin. Points with too few
/// neighbours get (0, 0, 1).
pub fn normals(points: &[[f32; 3]], tree: &PointTree, radius: f32, max_nn: usize) -> Vec<[f32; 3]> {
    points
        .par_iter()
        .map(|p| {
            let nb = tree.within(p, radius, max_nn);
            if nb.len() < 3 {
                return [0.0, 0.0, 1.0];
            }
            let mut mean = Vector3::<f64>::zeros();
            for &(i, _) in &nb {
                let q = points[i];
                mean += Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            }
            mean /= nb.len() as f64;
            let mut cov = Matrix3::<f64>::zeros();
            for &(i, _) in &nb {
                let q = points[i];
                let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - mean;
                cov += d * d.transpose();
            }
            let eig = SymmetricEigen::new(cov);
            let k = eig.eigenvalues.imin();
            let mut n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
            if n.dot(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)) > 0.0 {
                n = -n;
            }
            [n.x as f32, n.y as f32, n.z as f32]
        })
        .collect()
}

/// Fast Point Feature Histograms (33-d), as Open3D computes them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fpfh {
    pub normal_radius: f32,
    pub feature_radius: f32,
    pub max_nn: usize,
}

impl Default for Fpfh {
    /// For clouds voxelised at 0.3–0.5 m.
    fn default() -> Self {
        Fpfh {
            normal_radius: 1.0,
            feature_radius: 2.5,
            max_nn: 64,
        }
    }
}

/// The pair features (θ, α, φ) of Open3D's `ComputePairFeatures`.
fn pair_features(p1: &[f32; 3], n1: &[f32; 3], p2: &[f32; 3], n2: &[f32; 3]) -> Option<[f32; 3]> {
    let mut dp = [p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]];
    let f4 = (dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]).sqrt();
    if f4 == 0.0 {
        return None;
    }
    let dot = |a: &[f32; 3], b: &[f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: &[f32; 3], b: &[f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let (a1, a2) = (dot(n1, &dp) / f4, dot(n2, &dp) / f4);
    let (n1c, n2c, f3) = if a1.abs().acos() > a2.abs().acos() {
        dp = [-dp[0], -dp[1], -dp[2]];
        (n2, n1, -a2)
    } else {
        (n1, n2, a1)
    };
    let mut v = cross(&dp, n1c);
    let vn = dot(&v, &v).sqrt();
    if vn == 0.0 {
        return None;
    }
    v = [v[0] / vn, v[1] / vn, v[2] / vn];
    let w = cross(n1c, &v);
    let f2 = dot(&v, n2c);
    let f1 = dot(&w, n2c).atan2(dot(n1c, n2c));
    Some([f1, f2, f3])
}

impl Fpfh {
    fn spfh(
        &self,
        points: &[[f32; 3]],
        normals: &[[f32; 3]],
        i: usize,
        nb: &[(usize, f32)],
    ) -> [f32; 33] {
        let mut h = [0.0f32; 33];
        let pairs: Vec<[f32; 3]> = nb
            .iter()
            .filter(|&&(j, _)| j != i)
            .filter_map(|&(j, _)| pair_features(&points[i], &normals[i], &points[j], &normals[j]))
            .collect();
        if pairs.is_empty() {
            return h;
        }
        let inc = 100.0 / pairs.len() as f32;
        let bin = |x: f32| (x.floor() as isize).clamp(0, 10) as usize;
        for f in pairs {
            h[bin(11.0 * (f[0] + std::f32::consts::PI) / std::f32::consts::TAU)] += inc;
            h[11 + bin(11.0 * (f[1] + 1.0) * 0.5)] += inc;
            h[22 + bin(11.0 * (f[2] + 1.0) * 0.5)] += inc;
        }
        h
    }

    /// FPFH of `keypoints` from the whole (downsampled) cloud, with the
    /// cloud's tree and normals already computed.
    pub fn compute_with(
        &self,
        points: &[[f32; 3]],
        tree: &PointTree,
        normals: &[[f32; 3]],
        keypoints: &[usize],
    ) -> Vec<f32> {
        // SPFH is needed for the keypoints and every neighbour of one
        let neighbourhoods: Vec<Vec<(usize, f32)>> = keypoints
            .par_iter()
            .map(|&k| tree.within(&points[k], self.feature_radius, self.max_nn))
            .collect();
        let mut need: Vec<usize> = neighbourhoods
            .iter()
            .flatten()
            .map(|&(j, _)| j)
            .chain(keypoints.iter().copied())
            .collect();
        need.sort_unstable();
        need.dedup();
        let spfh: std::collections::HashMap<usize, [f32; 33]> = need
            .par_iter()
            .map(|&j| {
                let nb = tree.within(&points[j], self.feature_radius, self.max_nn);
                (j, self.spfh(points, normals, j, &nb))
            })
            .collect();
        keypoints
            .par_iter()
            .zip(neighbourhoods.par_iter())
            .flat_map_iter(|(&k, nb)| {
                let mut f = [0.0f32; 33];
                let mut sum = [0.0f32; 3];
                for &(j, d2) in nb {
                    if j == k || d2 == 0.0 {
                        continue;
                    }
                    let s = &spfh[&j];
                    for b in 0..33 {
                        let v = s[b] / d2;
                        sum[b / 11] += v;
                        f[b] += v;
                    }
                }
                let own = &spfh[&k];
                for b in 0..33 {
                    let scale = if sum[b / 11] != 0.0 {
                        100.0 / sum[b / 11]
                    } else {
                        0.0
                    };
                    f[b] = f[b] * scale + own[b];
                }
                f.into_iter()
            })
            .collect()
    }
}

impl LocalFeatures for Fpfh {
    fn dim(&self) -> usize {
        33
    }

    fn compute(&self, points: &[[f32; 3]], keypoints: &[usize]) -> Vec<f32> {
        let Some(tree) = PointTree::new(points) else {
            return vec![0.0; keypoints.len() * 33];
        };
        let n = normals(points, &tree, self.normal_radius, 30);
        self.compute_with(points, &tree, &n, keypoints)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(yaw: f32, shift: [f32; 3]) -> Vec<[f32; 3]> {
        let (s, c) = yaw.sin_cos();
        let mut pts = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                let (x, y) = (-15.0 + i as f32 * 0.5, -15.0 + j as f32 * 0.5);
                pts.push([x, y, -1.7]);
            }
        }
        for i in 0..40 {
            for k in 0..12 {
                pts.push([6.0, -10.0 + i as f32 * 0.5, -1.7 + k as f32 * 0.5]);
                pts.push([-8.0 + i as f32 * 0.3, 9.0, -1.7 + k as f32 * 0.4]);
            }
        }
        // jitter (deterministic), so that no pair feature sits on a bin edge
        let j = |k: usize, a: u64| {
            0.02 * (crate::sim::noise::unit(crate::sim::noise::hash(&[k as u64, a])) - 0.5)
        };
        pts.iter()
            .enumerate()
            .map(|(k, p)| [p[0] + j(k, 0), p[1] + j(k, 1), p[2] + j(k, 2)])
            .map(|p| {
                [
                    c * p[0] - s * p[1] + shift[0],
                    s * p[0] + c * p[1] + shift[1],
                    p[2] + shift[2],
                ]
            })
            .collect()
    }

    #[test]
    fn fps_spreads_and_is_deterministic() {
        let pts = scene(0.0, [0.0; 3]);
        let a = farthest_point_sampling(&pts, 64);
        assert_eq!(a, farthest_point_sampling(&pts, 64));
        let mut s = a.clone();
        s.sort();
        s.dedup();
        assert_eq!(s.len(), 64);
        assert_eq!(farthest_point_sampling(&pts[..10], 64).len(), 10);
    }

    #[test]
    fn fpfh_is_invariant_to_rigid_motion() {
        let f = Fpfh {
            normal_radius: 1.2,
            feature_radius: 2.0,
            max_nn: 10_000,
        };
        let a = scene(0.0, [0.0; 3]);
        // rotate about the sensor only, so that normal orientation is kept
        let b = scene(1.1, [0.0, 0.0, 0.0]);
        let keys = [100usize, 2000, 3700, 3800, 4100];
        let (fa, fb) = (f.compute(&a, &keys), f.compute(&b, &keys));
        for k in 0..keys.len() {
            let (x, y) = (&fa[k * 33..(k + 1) * 33], &fb[k * 33..(k + 1) * 33]);
            let d: f32 =
                x.iter().zip(y).map(|(p, q)| (p - q).abs()).sum::<f32>() / x.iter().sum::<f32>();
            assert!(d < 0.05, "keypoint {k}: relative L1 {d}");
            // each of the three sub-histograms: 100 from the neighbours, 100 own
            let total: f32 = x.iter().sum();
            assert!(
                (total - 600.0).abs() < 0.1,
                "keypoint {k}: histogram mass {total}"
            );
        }
        // a wall point and a ground point differ
        let (g, w) = (&fa[0..33], &fa[3 * 33..4 * 33]);
        assert!(g.iter().zip(w).map(|(p, q)| (p - q).abs()).sum::<f32>() > 50.0);
    }
}
