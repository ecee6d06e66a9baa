//! From weighted correspondences to a pose: weighted Kabsch (SVD), and
//! point-to-plane ICP to refine it.

use nalgebra::{Matrix3, Matrix6, Rotation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

use crate::features::{NORMAL_NN, Neighbourhoods, PointTree, normals};
use crate::pose::Pose;

/// The rigid transform T minimising Σ w_i ‖T a_i − b_i‖² (Kabsch with the
/// reflection fix). `None` when the weights vanish or the points are
/// degenerate (all on a line).
pub fn weighted_kabsch(a: &[[f32; 3]], b: &[[f32; 3]], w: &[f32]) -> Option<Pose> {
    let total: f64 = w.iter().map(|&x| x.max(0.0) as f64).sum();
    if a.len() != b.len() || a.len() != w.len() || total <= 1e-12 {
        return None;
    }
    let v = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let (mut ca, mut cb) = (Vector3::zeros(), Vector3::zeros());
    for ((p, q), &wi) in a.iter().zip(b).zip(w) {
        let wi = wi.max(0.0) as f64;
        ca += v(p) * wi;
        cb += v(q) * wi;
    }
    ca /= total;
    cb /= total;
    let mut h = Matrix3::<f64>::zeros();
    for ((p, q), &wi) in a.iter().zip(b).zip(w) {
        h += (v(p) - ca) * (v(q) - cb).transpose() * wi.max(0.0) as f64;
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let sv = svd.singular_values;
    if sv[1] < 1e-9 * sv[0].max(1e-30) {
        return None;
    }
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let rot = Rotation3::from_matrix_unchecked(r);
    let t = cb - rot * ca;
    Some(Pose::from_parts(
        t,
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// The translation and yaw minimising Σ w_i ‖T a_i − b_i‖² with T upright
/// (rotation about z only): the closed-form 2-D Kabsch on x, y, and the
/// weighted mean offset in z. A ground vehicle's relative pose is nearly
/// upright, and without this prior a correspondence set dominated by
/// vertical walls can flip the solution over; ICP then refines roll and
/// pitch.
pub fn weighted_kabsch_upright(a: &[[f32; 3]], b: &[[f32; 3]], w: &[f32]) -> Option<Pose> {
    let total: f64 = w.iter().map(|&x| x.max(0.0) as f64).sum();
    if a.len() != b.len() || a.len() != w.len() || total <= 1e-12 {
        return None;
    }
    let (mut ca, mut cb) = ([0.0f64; 3], [0.0f64; 3]);
    for ((p, q), &wi) in a.iter().zip(b).zip(w) {
        let wi = wi.max(0.0) as f64;
        for k in 0..3 {
            ca[k] += p[k] as f64 * wi;
            cb[k] += q[k] as f64 * wi;
        }
    }
    ca.iter_mut().for_each(|v| *v /= total);
    cb.iter_mut().for_each(|v| *v /= total);
    let (mut sxx, mut sxy) = (0.0f64, 0.0f64);
    for ((p, q), &wi) in a.iter().zip(b).zip(w) {
        let wi = wi.max(0.0) as f64;
        let (ax, ay) = (p[0] as f64 - ca[0], p[1] as f64 - ca[1]);
        let (bx, by) = (q[0] as f64 - cb[0], q[1] as f64 - cb[1]);
        sxx += wi * (ax * bx + ay * by);
        sxy += wi * (ax * by - ay * bx);
    }
    if sxx == 0.0 && sxy == 0.0 {
        return None;
    }
    let yaw = sxy.atan2(sxx);
    let (s, c) = yaw.sin_cos();
    let t = Vector3::new(
        cb[0] - (c * ca[0] - s * ca[1]),
        cb[1] - (s * ca[0] + c * ca[1]),
        cb[2] - ca[2],
    );
    Some(Pose::from_parts(
        t,
        UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
    ))
}

/// Consensus scores every trial on one match in this many...
const PREEMPT: usize = 8;
/// ...and the best this many on all.
const RESCORE: usize = 64;

/// Upright pose hypotheses by consensus over weighted correspondences
/// a_k → b_k: pairs drawn by weight give (x, y, z, yaw) in closed form, and
/// each is scored by the weight of the correspondences it brings within
/// `inlier` m. Returns up to `keep` distinct hypotheses (2 m or 10° apart),
/// best first, with their inlier weight as a share of the total.
///
/// The plan's weighted mean match blends every place a feature resembles;
/// on a street of look-alike façades that pulls the Kabsch pose along the
/// street. The plan's strongest entries still hold a consistent core, and
/// consensus finds it: the seeds the EM rounds start from.
pub fn consensus_seeds(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    w: &[f32],
    trials: usize,
    inlier: f32,
    keep: usize,
    seed: u64,
) -> Vec<(Pose, f64)> {
    let n = a.len().min(b.len()).min(w.len());
    let mut cdf = Vec::with_capacity(n);
    let mut total = 0.0f64;
    for &wi in &w[..n] {
        total += wi.max(0.0) as f64;
        cdf.push(total);
    }
    if n < 2 || total <= 0.0 {
        return Vec::new();
    }
    let mut rng = crate::rng::Rng::new(seed);
    let mut draw = || {
        let x = rng.range(0.0, 1.0) as f64 * total;
        cdf.partition_point(|&c| c < x).min(n - 1)
    };
    let in2 = inlier * inlier;
    let score = |yaw: f32, t: [f32; 3], step: usize| -> f64 {
        let (s, c) = yaw.sin_cos();
        (0..n)
            .step_by(step)
            .filter(|&k| {
                let p = a[k];
                let q = [
                    c * p[0] - s * p[1] + t[0],
                    s * p[0] + c * p[1] + t[1],
                    p[2] + t[2],
                ];
                (q[0] - b[k][0]).powi(2) + (q[1] - b[k][1]).powi(2) + (q[2] - b[k][2]).powi(2) < in2
            })
            .map(|k| w[k].max(0.0) as f64)
            .sum()
    };
    let mut found: Vec<(f32, [f32; 3], f64)> = Vec::new();
    for _ in 0..trials {
        let (i, j) = (draw(), draw());
        let da = [a[j][0] - a[i][0], a[j][1] - a[i][1]];
        let db = [b[j][0] - b[i][0], b[j][1] - b[i][1]];
        let (la, lb) = (da[0].hypot(da[1]), db[0].hypot(db[1]));
        // a short base fixes the yaw badly; unequal lengths cannot be rigid
        if la < 2.0 || (la - lb).abs() > inlier {
            continue;
        }
        let yaw = crate::math::fast_atan2(db[1], db[0]) - crate::math::fast_atan2(da[1], da[0]);
        let (s, c) = yaw.sin_cos();
        let mid_a = [(a[i][0] + a[j][0]) / 2.0, (a[i][1] + a[j][1]) / 2.0];
        let mid_b = [(b[i][0] + b[j][0]) / 2.0, (b[i][1] + b[j][1]) / 2.0];
        let t = [
            mid_b[0] - (c * mid_a[0] - s * mid_a[1]),
            mid_b[1] - (s * mid_a[0] + c * mid_a[1]),
            (b[i][2] - a[i][2] + b[j][2] - a[j][2]) / 2.0,
        ];
        found.push((yaw, t, score(yaw, t, PREEMPT)));
    }
    // preemptive scoring: every trial against one match in PREEMPT, then
    // the best few against all
    found.sort_by(|x, y| y.2.total_cmp(&x.2));
    found.truncate(RESCORE);
    for h in &mut found {
        h.2 = score(h.0, h.1, 1);
    }
    found.sort_by(|x, y| y.2.total_cmp(&x.2));
    let mut out: Vec<(f32, [f32; 3], f64)> = Vec::new();
    for h in found {
        let distinct = out.iter().all(|o| {
            let dyaw = (h.0 - o.0 + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
                - std::f32::consts::PI;
            (h.1[0] - o.1[0]).hypot(h.1[1] - o.1[1]) > 2.0 || dyaw.abs() > 10f32.to_radians()
        });
        if distinct {
            out.push(h);
            if out.len() >= keep {
                break;
            }
        }
    }
    out.into_iter()
        .map(|(yaw, t, sc)| {
            let pose = Pose::from_parts(
                Vector3::new(t[0] as f64, t[1] as f64, t[2] as f64),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw as f64),
            );
            (pose, sc / total)
        })
        .collect()
}

/// Point-to-plane ICP settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpConfig {
    /// Correspondences farther than this (m) are ignored.
    pub max_distance: f32,
    pub max_iterations: usize,
    /// Stop when an update moves less than this (m, and rad).
    pub epsilon: f64,
    /// Inlier threshold for fitness and RMSE (m).
    pub inlier_distance: f32,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            max_distance: 1.5,
            max_iterations: 20,
            epsilon: 1e-5,
            inlier_distance: 0.5,
        }
    }
}

/// What ICP ended with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    pub pose: Pose,
    /// Fraction of source points within `inlier_distance` of the target.
    pub fitness: f64,
    /// RMSE of those inliers (m).
    pub rmse: f64,
    pub iterations: usize,
}

/// A target cloud prepared once (tree and normals) for many ICP runs.
pub struct IcpTarget {
    pub points: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    tree: PointTree,
}

impl IcpTarget {
    pub fn new(points: Vec<[f32; 3]>, normal_radius: f32) -> Option<IcpTarget> {
        let tree = PointTree::new(&points)?;
        let nb = Neighbourhoods::new(&points, &tree, normal_radius, NORMAL_NN);
        let normals = normals(&points, &nb, normal_radius, NORMAL_NN);
        Some(IcpTarget {
            points,
            normals,
            tree,
        })
    }

    /// From a tree and normals already built (for features, say).
    pub fn from_parts(points: Vec<[f32; 3]>, normals: Vec<[f32; 3]>, tree: PointTree) -> IcpTarget {
        IcpTarget {
            points,
            normals,
            tree,
        }
    }

    /// Fitness and inlier RMSE of `source` moved by `pose`.
    pub fn score(&self, source: &[[f32; 3]], pose: &Pose, inlier: f32) -> (f64, f64) {
        let (mut n, mut sq) = (0usize, 0.0f64);
        for p in source {
            let q = pose.transform_point(*p);
            let (_, d2) = self.tree.nearest(&q);
            if d2 <= inlier * inlier {
                n += 1;
                sq += d2 as f64;
            }
        }
        let fitness = n as f64 / source.len().max(1) as f64;
        (
            fitness,
            if n > 0 {
                (sq / n as f64).sqrt()
            } else {
                f64::INFINITY
            },
        )
    }

    /// Refines `initial` (source → target) by point-to-plane ICP.
    pub fn align(&self, source: &[[f32; 3]], initial: Pose, cfg: &IcpConfig) -> IcpResult {
        let mut pose = initial;
        let mut it = 0;
        let max2 = cfg.max_distance * cfg.max_distance;
        while it < cfg.max_iterations {
            it += 1;
            let k = 0.3 * cfg.max_distance as f64;
            let (ata, atb, used) = source
                .par_iter()
                .fold(
                    || (Matrix6::<f64>::zeros(), Vector6::<f64>::zeros(), 0usize),
                    |(mut ata, mut atb, mut used), p| {
                        let q = pose.transform_point(*p);
                        let (j, d2) = self.tree.nearest(&q);
                        if d2 <= max2 {
                            let (t, n) = (self.points[j], self.normals[j]);
                            let qv = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                            let nv = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
                            let r =
                                (qv - Vector3::new(t[0] as f64, t[1] as f64, t[2] as f64)).dot(&nv);
                            let c = qv.cross(&nv);
                            let row = Vector6::new(c.x, c.y, c.z, nv.x, nv.y, nv.z);
                            // a robust (Geman–McClure-like) weight keeps outliers quiet
                            let w = (k * k) / (k * k + r * r);
                            ata += row * row.transpose() * w;
                            atb -= row * r * w;
                            used += 1;
                        }
                        (ata, atb, used)
                    },
                )
                .reduce(
                    || (Matrix6::<f64>::zeros(), Vector6::<f64>::zeros(), 0usize),
                    |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2),
                );
            if used < 6 {
                break;
            }
            let Some(x) = ata.cholesky().map(|c| c.solve(&atb)) else {
                break;
            };
            let delta = Pose::from_parts(
                Vector3::new(x[3], x[4], x[5]),
                UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2])),
            );
            pose = delta * pose;
            if x.norm() < cfg.epsilon {
                break;
            }
        }
        let (fitness, rmse) = self.score(source, &pose, cfg.inlier_distance);
        IcpResult {
            pose,
            fitness,
            rmse,
            iterations: it,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        for i in 0..50 {
            for j in 0..50 {
                pts.push([-12.0 + i as f32 * 0.5, -12.0 + j as f32 * 0.5, -1.7]);
            }
        }
        for i in 0..50 {
            for k in 0..10 {
                pts.push([8.0, -12.0 + i as f32 * 0.5, -1.7 + k as f32 * 0.4]);
                pts.push([-12.0 + i as f32 * 0.5, 10.0, -1.7 + k as f32 * 0.4]);
                pts.push([
                    -6.0 + (i % 10) as f32 * 0.2,
                    -5.0 + (i / 10) as f32 * 0.2,
                    -1.7 + k as f32 * 0.3,
                ]);
            }
        }
        pts
    }

    #[test]
    fn kabsch_recovers_a_motion() {
        let truth = Pose::from_parts(
            Vector3::new(1.5, -2.0, 0.3),
            UnitQuaternion::from_euler_angles(0.02, -0.01, 2.5),
        );
        let a = cloud();
        let b: Vec<[f32; 3]> = a.iter().map(|p| truth.transform_point(*p)).collect();
        let w = vec![1.0; a.len()];
        let est = weighted_kabsch(&a, &b, &w).unwrap();
        assert!((est.translation() - truth.translation()).norm() < 1e-4);
        assert!(est.0.rotation.angle_to(&truth.0.rotation) < 1e-5);
        // weights: a few wild outliers with zero weight change nothing
        let mut b2 = b.clone();
        let mut w2 = w.clone();
        for k in 0..50 {
            b2[k * 7] = [100.0, 100.0, 100.0];
            w2[k * 7] = 0.0;
        }
        let est = weighted_kabsch(&a, &b2, &w2).unwrap();
        assert!((est.translation() - truth.translation()).norm() < 1e-4);
        assert!(weighted_kabsch(&a, &b, &vec![0.0; a.len()]).is_none());
        // upright: exact for a pure yaw motion
        let yaw_only = Pose::from_parts(
            Vector3::new(-3.0, 1.0, 0.2),
            UnitQuaternion::from_euler_angles(0.0, 0.0, -2.2),
        );
        let b3: Vec<[f32; 3]> = a.iter().map(|p| yaw_only.transform_point(*p)).collect();
        let est = weighted_kabsch_upright(&a, &b3, &w).unwrap();
        assert!((est.translation() - yaw_only.translation()).norm() < 1e-4);
        assert!(est.0.rotation.angle_to(&yaw_only.0.rotation) < 1e-5);
    }

    #[test]
    fn consensus_finds_the_motion_among_mostly_wrong_matches() {
        let truth = Pose::from_parts(
            Vector3::new(2.0, -1.0, 0.1),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 3.0),
        );
        let a = cloud();
        let mut rng = crate::rng::Rng::new(3);
        // one match in ten is right; the rest point at random places
        let b: Vec<[f32; 3]> = a
            .iter()
            .enumerate()
            .map(|(k, p)| {
                if k % 10 == 0 {
                    truth.transform_point(*p)
                } else {
                    a[(rng.range(0.0, 1.0) * a.len() as f32) as usize % a.len()]
                }
            })
            .collect();
        let w = vec![1.0f32; a.len()];
        let seeds = consensus_seeds(&a, &b, &w, 3000, 0.5, 3, 1);
        assert!(!seeds.is_empty() && seeds.len() <= 3);
        let (best, share) = seeds[0];
        assert!(
            (best.translation() - truth.translation()).norm() < 0.3,
            "{best:?}"
        );
        assert!(best.0.rotation.angle_to(&truth.0.rotation) < 0.02);
        assert!(share > 0.08 && share < 0.2, "{share}");
        // nothing to draw from: no seeds
        assert!(consensus_seeds(&a, &b, &vec![0.0; a.len()], 100, 0.5, 3, 1).is_empty());
    }

    #[test]
    fn icp_refines_a_rough_guess() {
        let truth = Pose::from_parts(
            Vector3::new(0.8, 0.4, 0.05),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.12),
        );
        let src = cloud();
        let dst: Vec<[f32; 3]> = src.iter().map(|p| truth.transform_point(*p)).collect();
        let target = IcpTarget::new(dst, 1.2).unwrap();
        let r = target.align(&src, Pose::identity(), &IcpConfig::default());
        assert!(
            (r.pose.translation() - truth.translation()).norm() < 0.02,
            "{:?}",
            r.pose.translation()
        );
        assert!(r.pose.0.rotation.angle_to(&truth.0.rotation) < 0.005);
        assert!(
            r.fitness > 0.95 && r.rmse < 0.05,
            "{} {}",
            r.fitness,
            r.rmse
        );
    }
}
