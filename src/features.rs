//! Keypoints and their local features F, the inputs of the transport plan.
//!
//! Keypoints: voxel-downsample, then farthest-point sampling to N, so they
//! cover the scan evenly whatever its density. Features: FPFH (Rusu et al.,
//! 33-d), which needs no training, on normals from a radius search (kiddo).
//! The learned encoder ([`crate::learned`]) implements the same
//! [`LocalFeatures`] trait.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::math::fast_atan2;

/// Local features for chosen keypoints of a cloud.
pub trait LocalFeatures: Send + Sync {
    /// Feature length D.
    fn dim(&self) -> usize;
    /// Features of `keypoints` (indices into `points`), row-major N × D;
    /// `ground_prob` is each point's P_G, for features that use it.
    fn compute(
        &self,
        points: &[[f32; 3]],
        ground_prob: Option<&[f32]>,
        keypoints: &[usize],
    ) -> Vec<f32>;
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
    let first = (0..points.len())
        .min_by(|&a, &b| {
            let da: f64 = (0..3).map(|k| (points[a][k] as f64 - c[k]).powi(2)).sum();
            let db: f64 = (0..3).map(|k| (points[b][k] as f64 - c[k]).powi(2)).sum();
            da.total_cmp(&db)
        })
        .unwrap_or(0);
    // one thread over separate x, y, z arrays: the pass vectorises, and a
    // parallel pass per pick costs more in hand-offs than it saves
    let xs: Vec<f32> = points.iter().map(|p| p[0]).collect();
    let ys: Vec<f32> = points.iter().map(|p| p[1]).collect();
    let zs: Vec<f32> = points.iter().map(|p| p[2]).collect();
    let mut dist = vec![f32::INFINITY; points.len()];
    let mut chosen = Vec::with_capacity(n);
    let mut cur = first;
    for _ in 0..n {
        chosen.push(cur);
        cur = fps_step(&xs, &ys, &zs, &mut dist, points[cur]);
    }
    chosen
}

/// One pick of farthest-point sampling: lowers every distance to `q`, and
/// returns the first of the farthest points. Eight lanes each keep their
/// own farthest, so the update and the arg-max fuse into one vectorised
/// pass (8 ms for 1024 picks from 12k points, against 20 ms for two loops).
#[inline(never)]
fn fps_step(xs: &[f32], ys: &[f32], zs: &[f32], dist: &mut [f32], q: [f32; 3]) -> usize {
    const L: usize = 8;
    let body = xs.len() / L * L;
    let lower = |d: f32, x: f32, y: f32, z: f32| {
        let (dx, dy, dz) = (x - q[0], y - q[1], z - q[2]);
        d.min(dx * dx + dy * dy + dz * dz)
    };
    let mut best_d = [f32::NEG_INFINITY; L];
    let mut best_i = [0u32; L];
    let lanes = dist[..body]
        .chunks_exact_mut(L)
        .zip(xs.chunks_exact(L))
        .zip(ys.chunks_exact(L))
        .zip(zs.chunks_exact(L));
    for (c, (((dd, x), y), z)) in lanes.enumerate() {
        for l in 0..L {
            let d = lower(dd[l], x[l], y[l], z[l]);
            dd[l] = d;
            let better = d > best_d[l];
            best_d[l] = if better { d } else { best_d[l] };
            best_i[l] = if better {
                (c * L + l) as u32
            } else {
                best_i[l]
            };
        }
    }
    let mut best = (usize::MAX, f32::NEG_INFINITY);
    for i in body..xs.len() {
        dist[i] = lower(dist[i], xs[i], ys[i], zs[i]);
        if dist[i] > best.1 {
            best = (i, dist[i]);
        }
    }
    for l in 0..L {
        let (i, d) = (best_i[l] as usize, best_d[l]);
        if d > best.1 || (d == best.1 && i < best.0) {
            best = (i, d);
        }
    }
    best.0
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
        let Some(m) = std::num::NonZero::new(max) else {
            return Vec::new();
        };
        // kiddo's bounded k-NN beats an unsorted ball plus a partial sort
        // here (24 against 31 ms for a KITTI scan's FPFH balls)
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

/// Every point's neighbours within a radius, nearest first, at most `max`,
/// from one pass over the k-d tree. Normals and FPFH both read them (the
/// normals' smaller ball is a prefix of the list), so a scan is searched
/// once, not three times.
pub struct Neighbourhoods {
    start: Vec<usize>,
    items: Vec<(u32, f32)>,
    radius: f32,
    max: usize,
}

impl Neighbourhoods {
    pub fn new(points: &[[f32; 3]], tree: &PointTree, radius: f32, max: usize) -> Neighbourhoods {
        let lists: Vec<Vec<(usize, f32)>> = points
            .par_iter()
            .map(|p| tree.within(p, radius, max))
            .collect();
        let mut start = Vec::with_capacity(points.len() + 1);
        let mut items = Vec::with_capacity(lists.iter().map(Vec::len).sum());
        start.push(0);
        for l in lists {
            items.extend(l.into_iter().map(|(j, d2)| (j as u32, d2)));
            start.push(items.len());
        }
        Neighbourhoods {
            start,
            items,
            radius,
            max,
        }
    }

    /// Point `i`'s neighbours within `radius` (≤ the built radius), at most
    /// `max` (≤ the built cap): a prefix of its list.
    pub fn of(&self, i: usize, radius: f32, max: usize) -> &[(u32, f32)] {
        debug_assert!(radius <= self.radius && max <= self.max);
        let all = &self.items[self.start[i]..self.start[i + 1]];
        let r2 = radius * radius;
        let n = all.partition_point(|&(_, d2)| d2 <= r2).min(max);
        &all[..n]
    }
}

/// Unit normals by PCA over each point's neighbours within `radius` (at
/// most `max_nn`), oriented towards the sensor at the origin. Points with
/// too few neighbours get (0, 0, 1).
pub fn normals(
    points: &[[f32; 3]],
    nb: &Neighbourhoods,
    radius: f32,
    max_nn: usize,
) -> Vec<[f32; 3]> {
    points
        .par_iter()
        .enumerate()
        .map(|(pi, p)| {
            let nb = nb.of(pi, radius, max_nn);
            if nb.len() < 3 {
                return [0.0, 0.0, 1.0];
            }
            let mut mean = Vector3::<f64>::zeros();
            for &(i, _) in nb {
                let q = points[i as usize];
                mean += Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            }
            mean /= nb.len() as f64;
            let mut cov = Matrix3::<f64>::zeros();
            for &(i, _) in nb {
                let q = points[i as usize];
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

/// The pair features (θ, α, φ) of Open3D's `ComputePairFeatures`, with
/// selects for its branches so that a loop over pairs vectorises, and a
/// fourth value, 0 where Open3D gives no feature (coincident points, or
/// dp parallel to the normal), 1 otherwise. `dp` = p2 − p1.
#[inline(always)]
fn pair_features(n1: &[f32; 3], dp: [f32; 3], n2: [f32; 3]) -> [f32; 4] {
    let dot = |a: &[f32; 3], b: &[f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: &[f32; 3], b: &[f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let f4 = dot(&dp, &dp).sqrt();
    let (a1, a2) = (dot(n1, &dp) / f4, dot(&n2, &dp) / f4);
    // Open3D compares acos(|a1|) > acos(|a2|); acos falls, so this is the same
    let swap = a1.abs() < a2.abs();
    let pick = |x: f32, y: f32| if swap { y } else { x };
    let dp = [
        pick(dp[0], -dp[0]),
        pick(dp[1], -dp[1]),
        pick(dp[2], -dp[2]),
    ];
    let n1c = [pick(n1[0], n2[0]), pick(n1[1], n2[1]), pick(n1[2], n2[2])];
    let n2c = [pick(n2[0], n1[0]), pick(n2[1], n1[1]), pick(n2[2], n1[2])];
    let f3 = pick(a1, -a2);
    let v = cross(&dp, &n1c);
    let vn = dot(&v, &v).sqrt();
    let v = [v[0] / vn, v[1] / vn, v[2] / vn];
    let w = cross(&n1c, &v);
    let f2 = dot(&v, &n2c);
    let f1 = fast_atan2(dot(&w, &n2c), dot(&n1c, &n2c));
    let ok = if f4 > 0.0 && vn > 0.0 { 1.0 } else { 0.0 };
    [f1, f2, f3, ok]
}

/// Neighbours a normal is fitted to, at most.
pub const NORMAL_NN: usize = 30;

impl Fpfh {
    /// The neighbourhoods both the normals and the histograms need.
    pub fn neighbourhoods(&self, points: &[[f32; 3]], tree: &PointTree) -> Neighbourhoods {
        Neighbourhoods::new(
            points,
            tree,
            self.feature_radius.max(self.normal_radius),
            self.max_nn.max(NORMAL_NN),
        )
    }

    /// The simplified histogram of point `i` over its neighbours `nb`:
    /// Open3D's pair features, a chunk of neighbours at a time in lanes
    /// (gathered into arrays, computed with selects for Open3D's
    /// branches), then binned. The same values as one pair at a time,
    /// at a third of the time (a KITTI scan: 8955 histograms of 64 pairs).
    #[inline(always)]
    fn spfh(
        &self,
        points: &[[f32; 3]],
        normals: &[[f32; 3]],
        i: usize,
        nb: &[(u32, f32)],
    ) -> [f32; 33] {
        const CHUNK: usize = 64;
        let mut h = [0.0f32; 33];
        let mut count = 0usize;
        let (p1, n1) = (points[i], normals[i]);
        let mut d = [[0.0f32; CHUNK]; 3];
        let mut n2 = [[0.0f32; CHUNK]; 3];
        let mut f = [[0.0f32; CHUNK]; 3];
        let mut valid = [false; CHUNK];
        for chunk in nb.chunks(CHUNK) {
            let len = chunk.len();
            for (l, &(j, _)) in chunk.iter().enumerate() {
                let (p2, q) = (points[j as usize], normals[j as usize]);
                for c in 0..3 {
                    d[c][l] = p2[c] - p1[c];
                    n2[c][l] = q[c];
                }
                // the point itself is no pair
                valid[l] = j as usize != i;
            }
            for l in 0..len {
                let (dp, m2) = ([d[0][l], d[1][l], d[2][l]], [n2[0][l], n2[1][l], n2[2][l]]);
                let out = pair_features(&n1, dp, m2);
                f[0][l] = out[0];
                f[1][l] = out[1];
                f[2][l] = out[2];
                valid[l] &= out[3] > 0.0;
            }
            let bin = |x: f32| x.floor().clamp(0.0, 10.0) as usize;
            for l in 0..len {
                if !valid[l] {
                    continue;
                }
                count += 1;
                h[bin(11.0 * (f[0][l] + std::f32::consts::PI) / std::f32::consts::TAU)] += 1.0;
                h[11 + bin(11.0 * (f[1][l] + 1.0) * 0.5)] += 1.0;
                h[22 + bin(11.0 * (f[2][l] + 1.0) * 0.5)] += 1.0;
            }
        }
        if count > 0 {
            let inc = 100.0 / count as f32;
            h.iter_mut().for_each(|v| *v *= inc);
        }
        h
    }

    /// FPFH of `keypoints` from the whole (downsampled) cloud, with the
    /// cloud's tree and normals already computed.
    pub fn compute_with(
        &self,
        points: &[[f32; 3]],
        nb: &Neighbourhoods,
        normals: &[[f32; 3]],
        keypoints: &[usize],
    ) -> Vec<f32> {
        let ball = |i: usize| nb.of(i, self.feature_radius, self.max_nn);
        // SPFH is needed for the keypoints and every neighbour of one:
        // marked, not sorted and deduplicated (65k indices, 3 % of a
        // relocalization's time as a sort)
        let mut wanted = vec![false; points.len()];
        for &k in keypoints {
            wanted[k] = true;
            ball(k).iter().for_each(|&(j, _)| wanted[j as usize] = true);
        }
        let need: Vec<usize> = (0..points.len()).filter(|&j| wanted[j]).collect();
        // dense slots, not a hash map: the lookups below are the hot loop
        let mut slot = vec![u32::MAX; points.len()];
        need.iter()
            .enumerate()
            .for_each(|(s, &j)| slot[j] = s as u32);
        let spfh: Vec<[f32; 33]> = need
            .par_iter()
            .map(|&j| crate::math::with_avx2(|| self.spfh(points, normals, j, ball(j))))
            .collect();
        let spfh_of = |j: usize| &spfh[slot[j] as usize];
        keypoints
            .par_iter()
            .flat_map_iter(|&k| {
                let mut f = [0.0f32; 33];
                let mut sum = [0.0f32; 3];
                for &(j, d2) in ball(k) {
                    let j = j as usize;
                    if j == k || d2 == 0.0 {
                        continue;
                    }
                    let s = spfh_of(j);
                    for b in 0..33 {
                        let v = s[b] / d2;
                        sum[b / 11] += v;
                        f[b] += v;
                    }
                }
                let own = spfh_of(k);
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

/// Bins of [`upright_context`]: neighbour heights, neighbour normal
/// verticality, and the keypoint's own height.
pub const CONTEXT_DIM: usize = 10 + 5 + 10;

/// Gravity-aware context for keypoints, to stand beside FPFH.
///
/// FPFH is invariant to every rotation, so on flat walls and kerbs it is
/// the same histogram everywhere. A ground vehicle's scans share "up", so
/// what is invariant to yaw alone may be used: how the neighbours sit
/// above and below the keypoint (10 bins over ±radius), how upright their
/// normals are (5 bins of |n_z|), and the keypoint's height in the sensor
/// frame (10 soft bins over −2.5..7.5 m). Each block sums to 100, as each
/// FPFH block does.
pub fn upright_context(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    nb: &Neighbourhoods,
    keypoints: &[usize],
    radius: f32,
    max_nn: usize,
) -> Vec<f32> {
    keypoints
        .par_iter()
        .flat_map_iter(|&k| {
            let mut h = [0.0f32; CONTEXT_DIM];
            let ball = nb.of(k, radius, max_nn);
            let z0 = points[k][2];
            let mut count = 0.0f32;
            for &(j, _) in ball {
                let j = j as usize;
                if j == k {
                    continue;
                }
                count += 1.0;
                let dz = ((points[j][2] - z0) / radius * 0.5 + 0.5).clamp(0.0, 0.9999);
                h[(dz * 10.0) as usize] += 1.0;
                let v = normals[j][2].abs().clamp(0.0, 0.9999);
                h[10 + (v * 5.0) as usize] += 1.0;
            }
            if count > 0.0 {
                h[..15].iter_mut().for_each(|v| *v *= 100.0 / count);
            }
            let t = ((z0 + 2.5) / 10.0 * 9.0).clamp(0.0, 9.0);
            let lo = (t.floor() as usize).min(8);
            let frac = t - lo as f32;
            h[15 + lo] += 100.0 * (1.0 - frac);
            h[15 + lo + 1] += 100.0 * frac;
            h.into_iter()
        })
        .collect()
}

impl LocalFeatures for Fpfh {
    fn dim(&self) -> usize {
        33
    }

    fn compute(&self, points: &[[f32; 3]], _: Option<&[f32]>, keypoints: &[usize]) -> Vec<f32> {
        let Some(tree) = PointTree::new(points) else {
            return vec![0.0; keypoints.len() * 33];
        };
        let nb = self.neighbourhoods(points, &tree);
        let n = normals(points, &nb, self.normal_radius, NORMAL_NN);
        self.compute_with(points, &nb, &n, keypoints)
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
        let j =
            |k: usize, a: u64| 0.02 * (crate::rng::unit(crate::rng::hash(&[k as u64, a])) - 0.5);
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
        let (fa, fb) = (f.compute(&a, None, &keys), f.compute(&b, None, &keys));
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

    /// Open3D's `ComputePairFeatures` as it reads, one pair at a time with
    /// its branches: what the lanes must equal.
    fn reference_pair_features(
        p1: &[f32; 3],
        n1: &[f32; 3],
        p2: &[f32; 3],
        n2: &[f32; 3],
    ) -> Option<[f32; 3]> {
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
        // Open3D compares acos(|a1|) > acos(|a2|); acos falls, so this is the same
        let (n1c, n2c, f3) = if a1.abs() < a2.abs() {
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
        let f1 = fast_atan2(dot(&w, n2c), dot(n1c, n2c));
        Some([f1, f2, f3])
    }

    #[test]
    fn pair_features_in_lanes_equal_open3d_pair_by_pair() {
        let r = |k: u64| crate::rng::unit(crate::rng::hash(&[k])) * 2.0 - 1.0;
        let unit = |v: [f32; 3]| {
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            [v[0] / n, v[1] / n, v[2] / n]
        };
        let mut checked = 0;
        for k in 0..2000u64 {
            let p1 = [r(6 * k), r(6 * k + 1), r(6 * k + 2)];
            let n1 = unit([r(6 * k + 3), r(6 * k + 4), r(6 * k + 5)]);
            let q = k + 100_000;
            let n2 = unit([r(6 * q + 3), r(6 * q + 4), r(6 * q + 5)]);
            // every tenth pair coincides, and every tenth dp lies along n1
            let p2 = match k % 10 {
                0 => p1,
                1 => [p1[0] + n1[0], p1[1] + n1[1], p1[2] + n1[2]],
                _ => [r(6 * q), r(6 * q + 1), r(6 * q + 2)],
            };
            let dp = [p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]];
            let lanes = pair_features(&n1, dp, n2);
            match reference_pair_features(&p1, &n1, &p2, &n2) {
                Some(f) => {
                    assert_eq!(lanes[3], 1.0, "pair {k}");
                    assert_eq!(&lanes[..3], &f[..], "pair {k}");
                    checked += 1;
                }
                None => assert_eq!(lanes[3], 0.0, "pair {k}"),
            }
        }
        assert!(checked > 1500, "{checked}");
    }
}
