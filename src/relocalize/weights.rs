//! Steps 3–5 of the paper's Fig. 2 for one query–candidate plan: the NFC
//! weights, each keypoint's match, a weighted Kabsch pose, and the EM
//! rounds that re-estimate the geometric term from it.
//!
//! C′ = W ∘ C, W_ij = P_ij (1 − P_G(a_i)) (1 − P_G(b_j)), with
//! P_ij = exp(−‖T a_i − b_j‖² / σ²) once a pose T is known (1 before).
//! Keypoint i's match is â_i = Σ_j C′_ij b_j / Σ_j C′_ij, with weight
//! w_i = Σ_j C′_ij; Kabsch on (a_i, â_i, w_i) gives T, and T the next
//! round's P (σ shrinking). The starts are the plan's own pose (the
//! paper's), consensus seeds over its strongest entries, and the global
//! descriptor's coarse pose; the clouds pick among the results.

use rayon::prelude::*;

use super::{PreparedScan, RelocalizerConfig, Weighting};
use crate::descriptor::CoarsePose;
use crate::pose::Pose;
use crate::registration::{consensus_seeds, weighted_kabsch, weighted_kabsch_upright};

/// Inlier distance (m) for telling pose hypotheses apart, and how many of
/// ICP's source points judge them.
pub(super) const VERIFY_DISTANCE: f32 = 1.0;
pub(super) const VERIFY_POINTS: usize = 1000;

/// A keypoint's strongest plan entries that consensus may draw.
const SEED_MATCHES: usize = 3;

/// Plan entries kept: at least this share of their row's largest, and at
/// most [`PLAN_ROW_CAP`] a row.
const PLAN_KEEP: f32 = 1e-4;
const PLAN_ROW_CAP: usize = 64;

/// A plan kept sparse: each query keypoint's entries of at least
/// [`PLAN_KEEP`] of its row's largest, at most [`PLAN_ROW_CAP`] of them.
/// At λ = 0.01 a row's mass sits on a handful of entries, so the weighting
/// and EM rounds read some 10 entries a row instead of M.
pub struct SparsePlan {
    start: Vec<usize>,
    entries: Vec<(u32, f32)>,
}

impl SparsePlan {
    /// One plan row's kept entries (of its first `m`, the real ones).
    pub fn keep(row: &[f32], m: usize) -> Vec<(u32, f32)> {
        let row = &row[..m];
        // the maximum in lanes (vectorises), then one sparse sweep
        let mut lanes = [0.0f32; 8];
        for c in row.chunks_exact(8) {
            for l in 0..8 {
                lanes[l] = if c[l] > lanes[l] { c[l] } else { lanes[l] };
            }
        }
        let top = row[row.len() / 8 * 8..]
            .iter()
            .chain(&lanes)
            .fold(0.0f32, |a, &b| if b > a { b } else { a });
        let keep = (top * PLAN_KEEP).max(f32::MIN_POSITIVE);
        let mut kept: Vec<(u32, f32)> = Vec::new();
        for (j, &v) in row.iter().enumerate() {
            if v >= keep {
                kept.push((j as u32, v));
            }
        }
        if kept.len() > PLAN_ROW_CAP {
            kept.select_nth_unstable_by(PLAN_ROW_CAP - 1, |a, b| b.1.total_cmp(&a.1));
            kept.truncate(PLAN_ROW_CAP);
        }
        kept
    }

    pub fn from_rows(rows: impl IntoIterator<Item = Vec<(u32, f32)>>) -> SparsePlan {
        let mut start = vec![0];
        let mut entries = Vec::new();
        for r in rows {
            entries.extend(r);
            start.push(entries.len());
        }
        SparsePlan { start, entries }
    }

    fn row(&self, i: usize) -> &[(u32, f32)] {
        &self.entries[self.start[i]..self.start[i + 1]]
    }
}

/// Each query keypoint's match â_i and weight w_i under some weights.
#[derive(Clone)]
pub struct Matches {
    pub weights: Vec<f32>,
    pub points: Vec<[f32; 3]>,
}

/// The NFC weights of one query–candidate plan (see the module doc).
pub struct CorrespondenceWeights<'a> {
    query: &'a PreparedScan,
    cand: &'a PreparedScan,
    plan: &'a SparsePlan,
    weighting: Weighting,
}

impl<'a> CorrespondenceWeights<'a> {
    pub fn new(
        query: &'a PreparedScan,
        cand: &'a PreparedScan,
        plan: &'a SparsePlan,
        weighting: Weighting,
    ) -> Self {
        CorrespondenceWeights {
            query,
            cand,
            plan,
            weighting,
        }
    }

    /// (1 − P_G(a_i)) (1 − P_G(b_j)); 1 for LCDNet's uniform weighting.
    fn ground(&self, i: usize, j: usize) -> f32 {
        match self.weighting {
            Weighting::Uniform => 1.0,
            _ => (1.0 - self.query.ground_prob[i]) * (1.0 - self.cand.ground_prob[j]),
        }
    }

    /// Step 4 under W: every keypoint's match and weight, the geometric
    /// term P from `geometry` (a pose and σ) when given (the E step).
    pub fn matches(&self, geometry: Option<(&Pose, f32)>) -> Matches {
        let (query, cand) = (self.query, self.cand);
        // each keypoint's match is independent: rows in parallel
        let (weights, points): (Vec<f32>, Vec<[f32; 3]>) = (0..query.keypoints.len())
            .into_par_iter()
            .map(|i| {
                let ta = geometry.map(|(t, _)| t.transform_point(query.keypoints[i]));
                let (mut w, mut acc) = (0.0f32, [0.0f32; 3]);
                for &(j, cij) in self.plan.row(i) {
                    let j = j as usize;
                    let mut cij = cij * self.ground(i, j);
                    if let (Some(p), Some((_, sigma))) = (ta, geometry) {
                        let q = cand.keypoints[j];
                        let d2 =
                            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                        // far matches would make denormals, whose every later
                        // multiply-add costs a hundred cycles: under load, this
                        // loop was a quarter of a serving process's samples.
                        // Below e⁻⁸⁰ (or a normal float) an entry is no weight
                        let e = -d2 / (sigma * sigma);
                        cij = if e < -80.0 {
                            0.0
                        } else {
                            cij * crate::math::fast_exp(e)
                        };
                    }
                    if cij >= f32::MIN_POSITIVE {
                        w += cij;
                        let q = cand.keypoints[j];
                        acc = [
                            acc[0] + cij * q[0],
                            acc[1] + cij * q[1],
                            acc[2] + cij * q[2],
                        ];
                    }
                }
                let matched = if w > 0.0 {
                    [acc[0] / w, acc[1] / w, acc[2] / w]
                } else {
                    [0.0; 3]
                };
                (w, matched)
            })
            .unzip();
        Matches { weights, points }
    }

    /// Each keypoint's strongest entries under the ground weights, as
    /// consensus draws them: (a_i, b_j, W_ij C_ij).
    fn strongest(&self) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<f32>) {
        let (mut sa, mut sb, mut sw) = (Vec::new(), Vec::new(), Vec::new());
        let mut row: Vec<(usize, f32)> = Vec::new();
        for i in 0..self.query.keypoints.len() {
            row.clear();
            row.extend(
                self.plan
                    .row(i)
                    .iter()
                    .map(|&(j, v)| (j as usize, v * self.ground(i, j as usize)))
                    .filter(|e| e.1 > 0.0),
            );
            row.sort_by(|x, y| y.1.total_cmp(&x.1));
            for &(j, v) in row.iter().take(SEED_MATCHES) {
                sa.push(self.query.keypoints[i]);
                sb.push(self.cand.keypoints[j]);
                sw.push(v);
            }
        }
        (sa, sb, sw)
    }

    /// The share of the weight on keypoints whose match lies within 1 m
    /// of where `pose` takes them.
    fn support(&self, pose: &Pose, m: &Matches) -> f64 {
        let total = m.weights.iter().map(|&w| w as f64).sum::<f64>().max(1e-12);
        (0..self.query.keypoints.len())
            .filter(|&i| {
                let p = pose.transform_point(self.query.keypoints[i]);
                let q = m.points[i];
                (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) < 1.0
            })
            .map(|i| m.weights[i] as f64)
            .sum::<f64>()
            / total
    }
}

/// A candidate's UOT pose: the pose, its support, and the share of ICP's
/// `source` it puts within [`VERIFY_DISTANCE`] of the candidate's cloud.
pub struct Hypothesis {
    pub pose: Pose,
    pub support: f64,
    pub verified: f64,
}

/// Weighted Kabsch on the keypoints and their matches (upright: x, y, z
/// and yaw, roll and pitch left to ICP).
fn kabsch(c: &RelocalizerConfig, query: &PreparedScan, m: &Matches) -> Option<Pose> {
    if c.upright {
        weighted_kabsch_upright(&query.keypoints, &m.points, &m.weights)
    } else {
        weighted_kabsch(&query.keypoints, &m.points, &m.weights)
    }
}

/// Steps 3–5 for one candidate: from each start, EM rounds of weights →
/// matches → Kabsch; the clouds themselves (the share of `source` within
/// 1 m) pick the result, since EM pulls the matches to its own pose and
/// its support cannot judge.
pub fn uot_pose(
    c: &RelocalizerConfig,
    w: &CorrespondenceWeights<'_>,
    hint: Option<CoarsePose>,
    source: &[[f32; 3]],
) -> Hypothesis {
    let first = w.matches(None);
    let Some(plan_pose) = kabsch(c, w.query, &first) else {
        return Hypothesis {
            pose: Pose::identity(),
            support: 0.0,
            verified: 0.0,
        };
    };
    let mut best: Option<Hypothesis> = None;
    for start in starts(c, w, plan_pose, &first, hint) {
        let (mut pose, mut m) = (start, first.clone());
        if c.weighting == Weighting::Nfc {
            let mut sigma = c.sigma;
            for _ in 0..c.em_rounds {
                let next = w.matches(Some((&pose, sigma)));
                match kabsch(c, w.query, &next) {
                    Some(p) => (pose, m) = (p, next),
                    None => break,
                }
                sigma *= c.sigma_decay;
            }
        }
        let support = w.support(&pose, &m);
        let verified = w.cand.icp.score(source, &pose, VERIFY_DISTANCE).0;
        if best.as_ref().is_none_or(|b| verified > b.verified) {
            best = Some(Hypothesis {
                pose,
                support,
                verified,
            });
        }
    }
    best.unwrap_or(Hypothesis {
        pose: plan_pose,
        support: 0.0,
        verified: 0.0,
    })
}

/// The starts for EM: the plan's own pose (the paper's), consensus seeds
/// from the plan's strongest entries (NFC), and, with a hint (the global
/// descriptor's coarse pose, or a prior), the hint's yaw with its x/y, or
/// with the plan's centroids where it has none.
fn starts(
    c: &RelocalizerConfig,
    w: &CorrespondenceWeights<'_>,
    plan_pose: Pose,
    first: &Matches,
    hint: Option<CoarsePose>,
) -> Vec<Pose> {
    let query = w.query;
    let mut starts = vec![plan_pose];
    if c.weighting == Weighting::Nfc && c.seeds > 0 {
        let (sa, sb, sw) = w.strongest();
        let n = query.keypoints.len() as u64;
        let seeds = consensus_seeds(&sa, &sb, &sw, c.seed_trials, 1.0, c.seeds, n);
        starts.extend(seeds.into_iter().map(|(p, _)| p));
    }
    if let Some(CoarsePose { yaw, x, y, .. }) = hint {
        let total: f32 = first.weights.iter().sum::<f32>().max(1e-12);
        let centroid = |pts: &[[f32; 3]]| {
            let mut c = [0.0f32; 3];
            for (p, w) in pts.iter().zip(&first.weights) {
                (0..3).for_each(|k| c[k] += p[k] * w / total);
            }
            c
        };
        let (ca, cb) = (centroid(&query.keypoints), centroid(&first.points));
        let rot = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw as f64);
        let ra = rot * nalgebra::Vector3::new(ca[0] as f64, ca[1] as f64, ca[2] as f64);
        let mut t = nalgebra::Vector3::new(cb[0] as f64, cb[1] as f64, cb[2] as f64) - ra;
        if let (Some(x), Some(y)) = (x, y) {
            // the plane's x/y from the hint; height from the centroids
            (t.x, t.y) = (x as f64, y as f64);
        }
        starts.push(Pose::from_parts(t, rot));
    }
    starts
}
