//! The relocalizer: a query scan and candidate keyframes in, ranked 6-DoF
//! poses with a confidence out. No prior pose, any heading.
//!
//! The whole method, in the order of the paper's Fig. 2:
//!
//! 1. keypoints and local features (precomputed for map keyframes);
//! 2. the UOT plan C between query and every candidate, one batched call;
//! 3. NFC weights C′ = W ∘ C, W_ij = P_ij (1 − P_G(a_i)) (1 − P_G(b_j));
//! 4. each query keypoint's match â_i = Σ_j C′_ij b_j / Σ_j C′_ij, weight
//!    w_i = Σ_j C′_ij, and a weighted Kabsch pose;
//! 5. (NFC, EM style) P_ij = exp(−‖T a_i − b_j‖² / σ²) from that pose, σ
//!    shrinking, and back to 4, for a few rounds; started from the Kabsch
//!    pose and from consensus seeds over the plan's strongest entries, the
//!    clouds themselves picking the result (our step beyond the paper: on
//!    look-alike façades the blended matches slide the Kabsch pose along
//!    the street);
//! 6. point-to-plane ICP on the downsampled clouds, for the candidate the
//!    clouds agree with most;
//! 7. a confidence from ICP's fitness and residual.

use std::sync::Arc;
use std::time::Instant;

use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;
use serde::Serialize;

use crate::cloud::PointCloud;
use crate::descriptor::{CoarsePose, RingDescriptor, ScanContextDescriptor};
use crate::error::{Error, Result};
use crate::features::{
    CONTEXT_DIM, Fpfh, LocalFeatures, NORMAL_NN, Neighbourhoods, PointTree,
    farthest_point_sampling, normals, upright_context,
};
use crate::ground::{GroundConfig, GroundProbability};
use crate::learned::LearnedModel;
use crate::pose::Pose;
use crate::registration::{
    IcpConfig, IcpTarget, consensus_seeds, weighted_kabsch, weighted_kabsch_upright,
};
use crate::store::{KeyframeMeta, KeyframeRecord};
use crate::uot::{Engine, Iterations, NO_MASS, UnbalancedSinkhorn, cosine_cost};
use crate::voxel::voxel_downsample_carrying;

/// Which correspondence weights to use (the ablation of the paper).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Weighting {
    /// LCDNet: the plan as it is.
    Uniform,
    /// Ground probability only.
    Ground,
    /// Ground plus geometric consistency, re-estimated EM style.
    Nfc,
}

/// Every knob of the relocalizer.
#[derive(Debug, Clone)]
pub struct RelocalizerConfig {
    /// Voxel for keypoints, features and ICP (m).
    pub voxel: f32,
    pub keypoints: usize,
    pub fpfh: Fpfh,
    /// Append [`upright_context`] to FPFH (yaw-invariant, gravity-aware).
    pub upright_context: bool,
    pub uot: UnbalancedSinkhorn,
    pub weighting: Weighting,
    /// EM rounds after the first pose (NFC only).
    pub em_rounds: usize,
    /// Extra EM starts from consensus over the plan's strongest entries
    /// (NFC only; 0 = only the Kabsch pose, as the paper), and the pairs
    /// drawn to find them.
    pub seeds: usize,
    pub seed_trials: usize,
    /// σ of the first round (m), and its factor each round.
    pub sigma: f32,
    pub sigma_decay: f32,
    pub icp: IcpConfig,
    /// ICP's source: at most this many of the query's voxels, evenly
    /// strided through the scan. ICP's cost is linear in it, and past a few
    /// thousand points the pose no longer moves.
    pub icp_source: usize,
    /// How many candidates ICP refines, best-verified first.
    pub icp_candidates: usize,
    pub ground: GroundConfig,
    pub dtype: DType,
    /// Solve the UOT pose upright (x, y, z, yaw) and leave roll and pitch
    /// to ICP: a ground vehicle's relative pose is nearly upright.
    pub upright: bool,
    /// Learned local features in place of FPFH (`--model`).
    pub learned: Option<Arc<LearnedModel>>,
}

impl RelocalizerConfig {
    /// What the solving half of a relocalization (UOT, weights, EM,
    /// Kabsch, ICP) depends on, as a key: two requests may share one
    /// batched solve only if their keys are equal. Everything but the
    /// ground model, which only `prepare` uses, and with a learned model
    /// by its digest.
    pub fn solver_key(&self) -> String {
        format!(
            "{:?}|{}|{:?}|{}|{:?}|{:?}|{}|{}|{}|{}|{}|{:?}|{}|{}|{:?}|{}|{:?}",
            self.voxel,
            self.keypoints,
            self.fpfh,
            self.upright_context,
            self.uot,
            self.weighting,
            self.em_rounds,
            self.seeds,
            self.seed_trials,
            self.sigma,
            self.sigma_decay,
            self.icp,
            self.icp_source,
            self.icp_candidates,
            self.dtype,
            self.upright,
            self.learned.as_ref().map(|m| m.digest.as_str()),
        )
    }

    /// This configuration with `model`'s features, its keypoint count and
    /// the transport parameters it was trained under.
    pub fn with_model(self, model: Arc<LearnedModel>) -> RelocalizerConfig {
        let m = model.config();
        RelocalizerConfig {
            keypoints: m.keypoints,
            uot: UnbalancedSinkhorn {
                lambda: m.lambda,
                rho: m.rho,
                iterations: Iterations::Fixed(m.sinkhorn_iterations),
            },
            learned: Some(model),
            ..self
        }
    }
}

impl Default for RelocalizerConfig {
    fn default() -> Self {
        RelocalizerConfig {
            voxel: 0.5,
            keypoints: 1024,
            fpfh: Fpfh::default(),
            upright_context: true,
            uot: UnbalancedSinkhorn {
                lambda: 0.01,
                rho: 1.0,
                iterations: Iterations::Fixed(5),
            },
            weighting: Weighting::Nfc,
            em_rounds: 2,
            seeds: 3,
            seed_trials: 5000,
            sigma: 3.0,
            sigma_decay: 0.5,
            icp: IcpConfig::default(),
            icp_source: 2000,
            icp_candidates: 1,
            ground: GroundConfig::default(),
            dtype: DType::F32,
            upright: true,
            learned: None,
        }
    }
}

/// A scan ready for matching: what the map stores for every keyframe.
pub struct PreparedScan {
    pub keypoints: Vec<[f32; 3]>,
    /// Row-major keypoints × D, unit-normalised rows.
    pub features: Vec<f32>,
    pub dim: usize,
    /// P_G of each keypoint.
    pub ground_prob: Vec<f32>,
    /// The downsampled cloud, as ICP's target.
    pub icp: IcpTarget,
}

impl PreparedScan {
    /// The keyframe the store keeps of this scan, with its descriptors
    /// (`global`: the learned one, empty without a model).
    pub fn to_keyframe(
        &self,
        meta: KeyframeMeta,
        (descriptor, ring): (ScanContextDescriptor, Option<RingDescriptor>),
        global: Vec<f32>,
    ) -> KeyframeRecord {
        KeyframeRecord {
            id: meta.id,
            map: meta.map,
            session: meta.session,
            pose: meta.pose.to_kitti(),
            time: meta.time,
            descriptor,
            keypoints: self.keypoints.clone(),
            features: self.features.clone(),
            dim: self.dim as u32,
            ground_prob: self.ground_prob.clone(),
            cloud: self.icp.points.clone(),
            normals: self.icp.normals.clone(),
            global,
            ring,
        }
    }

    /// A stored keyframe, back to what the relocalizer matches against:
    /// its arrays checked against each other, and ICP's k-d tree rebuilt
    /// (it is not stored).
    pub fn from_keyframe(kf: &KeyframeRecord) -> Result<PreparedScan> {
        let n = kf.keypoints.len();
        let dim = kf.dim as usize;
        if kf.features.len() != n * dim
            || kf.ground_prob.len() != n
            || kf.normals.len() != kf.cloud.len()
        {
            return Err(Error::Store(format!(
                "keyframe {}: {} keypoints, {} features of {dim}, {} P_G, {} points, {} normals",
                kf.id,
                n,
                kf.features.len(),
                kf.ground_prob.len(),
                kf.cloud.len(),
                kf.normals.len()
            )));
        }
        let tree = PointTree::new(&kf.cloud)
            .ok_or_else(|| Error::Store(format!("keyframe {}: an empty cloud", kf.id)))?;
        Ok(PreparedScan {
            keypoints: kf.keypoints.clone(),
            features: kf.features.clone(),
            dim,
            ground_prob: kf.ground_prob.clone(),
            icp: IcpTarget::from_parts(kf.cloud.clone(), kf.normals.clone(), tree),
        })
    }
}

/// One candidate's answer: the query aligned to that keyframe (the service
/// turns the best into a [`crate::service::Relocalized`] in the map frame).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Alignment {
    /// Position of the candidate in the input.
    pub candidate: usize,
    /// Query frame → candidate frame.
    #[serde(serialize_with = "ser_pose")]
    pub pose: Pose,
    #[serde(serialize_with = "ser_pose")]
    pub uot_pose: Pose,
    pub fitness: f64,
    pub rmse: f64,
    /// The share of the plan's weight (Σ w_i) on keypoints whose match lies
    /// within 1 m after alignment: the weighted correspondences that agree,
    /// as a fraction in [0, 1].
    pub correspondences: f64,
    pub confidence: f64,
    /// Whether ICP refined this answer (the best-verified
    /// `icp_candidates` are; the rest keep their UOT pose).
    pub refined: bool,
}

fn ser_pose<S: serde::Serializer>(p: &Pose, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.collect_seq(p.to_kitti())
}

/// Where the time went (ms).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Timings {
    pub prepare_ms: f64,
    pub uot_ms: f64,
    pub pose_ms: f64,
    pub icp_ms: f64,
}

pub struct Relocalizer {
    pub config: RelocalizerConfig,
    /// Where the plans are computed (the fused CPU kernel by default).
    pub engine: Engine,
}

/// A plan kept sparse: each query keypoint's entries of at least
/// [`PLAN_KEEP`] of its row's largest, at most [`PLAN_ROW_CAP`] of them.
/// At λ = 0.01 a row's mass sits on a handful of entries, so the weighting
/// and EM rounds read some 10 entries a row instead of M.
struct SparsePlan {
    start: Vec<usize>,
    entries: Vec<(u32, f32)>,
}

const PLAN_KEEP: f32 = 1e-4;
const PLAN_ROW_CAP: usize = 64;

/// Inlier distance (m) for telling pose hypotheses apart, and how many of
/// ICP's source points judge them.
const VERIFY_DISTANCE: f32 = 1.0;
const VERIFY_POINTS: usize = 1000;

/// A keypoint's strongest plan entries that consensus may draw.
const SEED_MATCHES: usize = 3;

impl SparsePlan {
    /// One plan row's kept entries (of its first `m`, the real ones).
    fn keep(row: &[f32], m: usize) -> Vec<(u32, f32)> {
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

    fn from_rows(rows: impl Iterator<Item = Vec<(u32, f32)>>) -> SparsePlan {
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

impl Relocalizer {
    pub fn new(config: RelocalizerConfig) -> Relocalizer {
        Relocalizer {
            config,
            engine: Engine::Cpu,
        }
    }

    /// Ground, keypoints, features and ICP target of a scan. `ground` is
    /// the stream's P_G estimator (its thresholds adapt).
    pub fn prepare(
        &self,
        cloud: &PointCloud,
        ground: &mut GroundProbability,
    ) -> Result<PreparedScan> {
        let pg = ground.estimate(cloud);
        self.prepare_with_ground(cloud, pg)
    }

    /// As [`Relocalizer::prepare`], with the scan's P_G already estimated
    /// (the server computes it once for retrieval and for the keypoints).
    pub fn prepare_with_ground(&self, cloud: &PointCloud, pg: Vec<f32>) -> Result<PreparedScan> {
        if pg.len() != cloud.len() {
            return Err(Error::InvalidArgument(format!(
                "{} P_G for {} points",
                pg.len(),
                cloud.len()
            )));
        }
        if cloud.len() < 100 {
            return Err(Error::InvalidArgument(format!(
                "a scan of {} points is too small to match",
                cloud.len()
            )));
        }
        let c = &self.config;
        // each voxel's P_G is the mean of its points'
        let (down, pg) = voxel_downsample_carrying(cloud, pg, c.voxel)?;
        let tree = PointTree::new(&down.points)
            .ok_or_else(|| Error::InvalidArgument("cannot index an empty scan".into()))?;
        let nb = c.fpfh.neighbourhoods(&down.points, &tree);
        let nrm = normals(&down.points, &nb, c.fpfh.normal_radius, NORMAL_NN);
        let keys = farthest_point_sampling(&down.points, c.keypoints);
        let (features, dim) = match &c.learned {
            Some(m) => (
                m.local_features(&down.points, &pg, &keys, &tree)?,
                m.config().local_dim,
            ),
            None => self.handcrafted(&down.points, &nb, &nrm, &keys),
        };
        Ok(PreparedScan {
            keypoints: keys.iter().map(|&k| down.points[k]).collect(),
            ground_prob: keys.iter().map(|&k| pg[k]).collect(),
            features,
            dim,
            icp: IcpTarget::from_parts(down.points, nrm, tree),
        })
    }

    /// FPFH (and the upright context), centred and unit rows.
    fn handcrafted(
        &self,
        points: &[[f32; 3]],
        nb: &Neighbourhoods,
        nrm: &[[f32; 3]],
        keys: &[usize],
    ) -> (Vec<f32>, usize) {
        let c = &self.config;
        let mut features = c.fpfh.compute_with(points, nb, nrm, keys);
        let mut dim = c.fpfh.dim();
        if c.upright_context {
            let r = c.fpfh.feature_radius;
            let ctx = upright_context(points, nrm, nb, keys, r, c.fpfh.max_nn);
            features = features
                .chunks(dim)
                .zip(ctx.chunks(CONTEXT_DIM))
                .flat_map(|(f, x)| f.iter().chain(x).copied())
                .collect();
            dim += CONTEXT_DIM;
        }
        // FPFH histograms are non-negative, so raw cosines all sit near 1 and
        // the plan comes out nearly uniform; centring on the scan's mean
        // histogram spreads them over [−1, 1]
        let rows = (features.len() / dim).max(1) as f32;
        let mean: Vec<f32> = (0..dim)
            .map(|b| features.iter().skip(b).step_by(dim).sum::<f32>() / rows)
            .collect();
        for row in features.chunks_mut(dim) {
            row.iter_mut().zip(&mean).for_each(|(v, m)| *v -= m);
            let n = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            row.iter_mut().for_each(|v| *v /= n);
        }
        (features, dim)
    }

    /// The UOT plans between each job's query and each of its candidates,
    /// all in one solver call: a request's k candidates, and the batcher's
    /// concurrent requests, share one batch.
    fn plans(&self, jobs: &[(&PreparedScan, &[&PreparedScan])]) -> Result<Vec<Vec<SparsePlan>>> {
        let c = &self.config;
        let d = jobs.first().map_or(0, |j| j.0.dim);
        let pairs: Vec<(&PreparedScan, &PreparedScan)> = jobs
            .iter()
            .flat_map(|&(q, cands)| cands.iter().map(move |&c| (q, c)))
            .collect();
        if let Some((q, s)) = pairs.iter().find(|(q, s)| q.dim != d || s.dim != d) {
            return Err(Error::InvalidArgument(format!(
                "features of {}-d and {}-d in one batch of {d}-d",
                q.dim, s.dim
            )));
        }
        let rows_of = |s: &PreparedScan| s.keypoints.len();
        let n = pairs.iter().map(|p| rows_of(p.0)).max().unwrap_or(0);
        let m = pairs.iter().map(|p| rows_of(p.1)).max().unwrap_or(0);
        let b = pairs.len();
        let mut la = vec![NO_MASS as f32; b * n];
        let mut lb = vec![NO_MASS as f32; b * m];
        for (k, (q, s)) in pairs.iter().enumerate() {
            let (nk, mk) = (rows_of(q), rows_of(s));
            la[k * n..k * n + nk].fill(-(nk as f32).ln());
            lb[k * m..k * m + mk].fill(-(mk as f32).ln());
        }
        let fa: Vec<&[f32]> = pairs.iter().map(|p| p.0.features.as_slice()).collect();
        let fb: Vec<&[f32]> = pairs.iter().map(|p| p.1.features.as_slice()).collect();
        let size = |r: usize| rows_of(pairs[r / n].1);
        let mut rows: Vec<Vec<(u32, f32)>> = match &self.engine {
            Engine::Cpu => {
                let marg = (la.as_slice(), lb.as_slice());
                let keep = |r: usize, row: &[f32]| SparsePlan::keep(row, size(r));
                c.uot.solve_cpu_cosine(&fa, &fb, d, marg, keep)?
            }
            Engine::Tensor(device, dtype) => {
                let opts = (device, *dtype);
                let t = |v: Vec<f32>, shape: [usize; 3]| {
                    Tensor::<3>::from_data(TensorData::new(v, shape), opts)
                };
                let pack = |f: &[&[f32]], rows: usize| {
                    let mut out = vec![0.0f32; b * rows * d];
                    for (k, f) in f.iter().enumerate() {
                        out[k * rows * d..k * rows * d + f.len()].copy_from_slice(f);
                    }
                    out
                };
                let cost = cosine_cost(t(pack(&fa, n), [b, n, d]), t(pack(&fb, m), [b, m, d]));
                let (plan, _) = c
                    .uot
                    .solve_tensors(cost, t(la, [b, n, 1]), t(lb, [b, 1, m]));
                let dense = plan
                    .try_into_data()
                    .map_err(|e| Error::InvalidArgument(format!("reading the plan back: {e:?}")))?
                    .try_into_vec_as::<f32>()
                    .map_err(|e| Error::InvalidArgument(format!("reading the plan back: {e:?}")))?;
                dense
                    .par_chunks(m.max(1))
                    .enumerate()
                    .map(|(r, row)| SparsePlan::keep(row, size(r)))
                    .collect()
            }
        };
        let mut plans = Vec::with_capacity(jobs.len());
        let mut k = 0;
        for &(_, cands) in jobs {
            let mut job = Vec::with_capacity(cands.len());
            for _ in cands {
                let rest = rows.split_off(n.min(rows.len()));
                let real = rows_of(pairs[k].0);
                job.push(SparsePlan::from_rows(rows.into_iter().take(real)));
                rows = rest;
                k += 1;
            }
            plans.push(job);
        }
        Ok(plans)
    }

    /// Steps 3–5 for one candidate: weights, matches, Kabsch, EM rounds.
    fn uot_pose(
        &self,
        query: &PreparedScan,
        cand: &PreparedScan,
        plan: &SparsePlan,
        hint: Option<CoarsePose>,
        source: &[[f32; 3]],
    ) -> (Pose, f64, f64) {
        let c = &self.config;
        let n = query.keypoints.len();
        let ground_w = |i: usize, j: usize| match c.weighting {
            Weighting::Uniform => 1.0,
            _ => (1.0 - query.ground_prob[i]) * (1.0 - cand.ground_prob[j]),
        };
        let solve = |geo: Option<(&Pose, f32)>| -> Option<(Pose, Vec<f32>, Vec<[f32; 3]>)> {
            // each keypoint's match is independent: rows in parallel
            let (weights, matches): (Vec<f32>, Vec<[f32; 3]>) = (0..n)
                .into_par_iter()
                .map(|i| {
                    let ta = geo.map(|(t, _)| t.transform_point(query.keypoints[i]));
                    let (mut w, mut acc) = (0.0f32, [0.0f32; 3]);
                    for &(j, cij) in plan.row(i) {
                        let j = j as usize;
                        let mut cij = cij * ground_w(i, j);
                        if let (Some(p), Some((_, sigma))) = (ta, geo) {
                            let q = cand.keypoints[j];
                            let d2 = (p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2);
                            cij *= (-d2 / (sigma * sigma)).exp();
                        }
                        if cij > 0.0 {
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
            let pose = if c.upright {
                weighted_kabsch_upright(&query.keypoints, &matches, &weights)
            } else {
                weighted_kabsch(&query.keypoints, &matches, &weights)
            };
            pose.map(|t| (t, weights, matches))
        };
        let Some(first) = solve(None) else {
            return (Pose::identity(), 0.0, 0.0);
        };
        // starts for EM: the plan's own pose (the paper's), consensus seeds
        // from the plan's strongest entries (NFC), and, with a hint (the
        // global descriptor's coarse pose, or a prior), the hint's yaw with
        // its x/y, or with the plan's centroids where it has none
        let mut starts = vec![first.0];
        if c.weighting == Weighting::Nfc && c.seeds > 0 {
            // each keypoint's strongest entries, ground-weighted
            let (mut sa, mut sb, mut sw) = (Vec::new(), Vec::new(), Vec::new());
            let mut row: Vec<(usize, f32)> = Vec::new();
            for i in 0..n {
                row.clear();
                row.extend(
                    plan.row(i)
                        .iter()
                        .map(|&(j, v)| (j as usize, v * ground_w(i, j as usize)))
                        .filter(|e| e.1 > 0.0),
                );
                row.sort_by(|x, y| y.1.total_cmp(&x.1));
                for &(j, v) in row.iter().take(SEED_MATCHES) {
                    sa.push(query.keypoints[i]);
                    sb.push(cand.keypoints[j]);
                    sw.push(v);
                }
            }
            let seeds = consensus_seeds(&sa, &sb, &sw, c.seed_trials, 1.0, c.seeds, n as u64);
            starts.extend(seeds.into_iter().map(|(p, _)| p));
        }
        if let Some(CoarsePose { yaw, x, y, .. }) = hint {
            let total: f32 = first.1.iter().sum::<f32>().max(1e-12);
            let centroid = |pts: &[[f32; 3]]| {
                let mut c = [0.0f32; 3];
                for (p, w) in pts.iter().zip(&first.1) {
                    (0..3).for_each(|k| c[k] += p[k] * w / total);
                }
                c
            };
            let (ca, cb) = (centroid(&query.keypoints), centroid(&first.2));
            let rot = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw as f64);
            let ra = rot * nalgebra::Vector3::new(ca[0] as f64, ca[1] as f64, ca[2] as f64);
            let mut t = nalgebra::Vector3::new(cb[0] as f64, cb[1] as f64, cb[2] as f64) - ra;
            if let (Some(x), Some(y)) = (x, y) {
                // the plane's x/y from the hint; height from the centroids
                (t.x, t.y) = (x as f64, y as f64);
            }
            starts.push(Pose::from_parts(t, rot));
        }
        let support_of = |pose: &Pose, weights: &[f32], matches: &[[f32; 3]]| -> f64 {
            let total = weights.iter().map(|&w| w as f64).sum::<f64>().max(1e-12);
            (0..n)
                .filter(|&i| {
                    let p = pose.transform_point(query.keypoints[i]);
                    let q = matches[i];
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) < 1.0
                })
                .map(|i| weights[i] as f64)
                .sum::<f64>()
                / total
        };
        // hypotheses are told apart by the clouds themselves: the share of
        // ICP's source that lands within 1 m of the candidate's (the EM
        // support cannot judge, since EM pulls the matches to its own pose)
        let mut best: Option<(Pose, f64, f64)> = None;
        for start in starts {
            let (mut pose, mut weights, mut matches) = (start, first.1.clone(), first.2.clone());
            if c.weighting == Weighting::Nfc {
                let mut sigma = c.sigma;
                for _ in 0..c.em_rounds {
                    match solve(Some((&pose, sigma))) {
                        Some((p, w, mt)) => (pose, weights, matches) = (p, w, mt),
                        None => break,
                    }
                    sigma *= c.sigma_decay;
                }
            }
            let support = support_of(&pose, &weights, &matches);
            let verified = cand.icp.score(source, &pose, VERIFY_DISTANCE).0;
            if best.is_none_or(|b| verified > b.2) {
                best = Some((pose, support, verified));
            }
        }
        best.unwrap_or((first.0, 0.0, 0.0))
    }

    /// Registers a prepared query against prepared candidates: the answers,
    /// best first, and the time each stage took.
    pub fn relocalize(
        &self,
        query: &PreparedScan,
        candidates: &[&PreparedScan],
    ) -> Result<(Vec<Alignment>, Timings)> {
        self.relocalize_hinted(query, candidates, &[])
    }

    /// As [`Relocalizer::relocalize`], with an optional hint per candidate
    /// (query frame → candidate frame: a yaw, and x/y when known; the
    /// global descriptor's coarse pose gives one), tried as another
    /// starting pose.
    pub fn relocalize_hinted(
        &self,
        query: &PreparedScan,
        candidates: &[&PreparedScan],
        hints: &[Option<CoarsePose>],
    ) -> Result<(Vec<Alignment>, Timings)> {
        let job = RelocalizeJob {
            query,
            candidates,
            hints,
        };
        let mut out = self.relocalize_many(&[job])?;
        Ok(out.pop().unwrap_or_default())
    }

    /// Several queries at once (the server's batcher): every query's
    /// candidates go through one UOT call, then each query's poses and ICP
    /// run in parallel. Answers come back in job order; the UOT time is
    /// the shared call's.
    pub fn relocalize_many(
        &self,
        jobs: &[RelocalizeJob<'_>],
    ) -> Result<Vec<(Vec<Alignment>, Timings)>> {
        let t = Instant::now();
        let pairs: Vec<(&PreparedScan, &[&PreparedScan])> =
            jobs.iter().map(|j| (j.query, j.candidates)).collect();
        let plans = self.plans(&pairs)?;
        let uot_ms = t.elapsed().as_secs_f64() * 1e3;
        Ok(jobs
            .par_iter()
            .zip(plans)
            .map(|(job, plans)| {
                let (out, mut timings) = self.finish(job, &plans);
                timings.uot_ms = uot_ms;
                (out, timings)
            })
            .collect())
    }

    /// Steps 3–6 for one query whose plans are solved: poses, then ICP.
    fn finish(&self, job: &RelocalizeJob<'_>, plans: &[SparsePlan]) -> (Vec<Alignment>, Timings) {
        let RelocalizeJob {
            query,
            candidates,
            hints,
        } = *job;
        let mut timings = Timings::default();
        if candidates.is_empty() {
            return (Vec::new(), timings);
        }
        let all = query.icp.points.as_slice();
        let stride = all.len().div_ceil(self.config.icp_source.max(1)).max(1);
        let source: Vec<[f32; 3]> = all.iter().step_by(stride).copied().collect();
        let t = Instant::now();
        // candidates in parallel: consensus is sequential within one
        let verify: Vec<[f32; 3]> = source
            .iter()
            .step_by(source.len().div_ceil(VERIFY_POINTS).max(1))
            .copied()
            .collect();
        let hypotheses: Vec<(Pose, f64, f64)> = candidates
            .par_iter()
            .enumerate()
            .map(|(k, cand)| {
                let hint = hints.get(k).copied().flatten();
                self.uot_pose(query, cand, &plans[k], hint, &verify)
            })
            .collect();
        timings.pose_ms = t.elapsed().as_secs_f64() * 1e3;
        // ICP refines the candidates whose UOT pose the clouds agree with
        // most; the rest keep their UOT pose, scored the same way
        let mut order: Vec<usize> = (0..candidates.len()).collect();
        order.sort_by(|&a, &b| hypotheses[b].2.total_cmp(&hypotheses[a].2));
        let t = Instant::now();
        let inlier = self.config.icp.inlier_distance;
        let mut out = Vec::with_capacity(candidates.len());
        for (rank, &k) in order.iter().enumerate() {
            let (uot_pose, support, _) = hypotheses[k];
            let cand = candidates[k];
            let refined = rank < self.config.icp_candidates;
            let (pose, fitness, rmse) = if refined {
                let icp = cand.icp.align(&source, uot_pose, &self.config.icp);
                (icp.pose, icp.fitness, icp.rmse)
            } else {
                let (f, r) = cand.icp.score(&source, &uot_pose, inlier);
                (uot_pose, f, r)
            };
            out.push(Alignment {
                candidate: k,
                pose,
                uot_pose,
                fitness,
                rmse,
                correspondences: support,
                confidence: confidence(fitness, rmse, inlier as f64),
                refined,
            });
        }
        timings.icp_ms = t.elapsed().as_secs_f64() * 1e3;
        out.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
        (out, timings)
    }
}

/// One query of a [`Relocalizer::relocalize_many`] batch.
#[derive(Clone, Copy)]
pub struct RelocalizeJob<'a> {
    pub query: &'a PreparedScan,
    pub candidates: &'a [&'a PreparedScan],
    /// Per candidate, as [`Relocalizer::relocalize_hinted`] takes them.
    pub hints: &'a [Option<CoarsePose>],
}

/// Confidence in [0, 1]: ICP's inlier fraction, discounted by how tight the
/// inliers sit (a wrong alignment of two streets can overlap on the road,
/// but not with a small residual everywhere).
pub fn confidence(fitness: f64, rmse: f64, inlier: f64) -> f64 {
    if !rmse.is_finite() {
        return 0.0;
    }
    // squared: a right answer's residual is the voxel noise (about 0.4 of
    // the inlier distance on KITTI), which should cost it little
    let tight = 1.0 - (rmse / inlier).clamp(0.0, 1.0).powi(2);
    let f = ((fitness - 0.2) / 0.5).clamp(0.0, 1.0);
    (f * tight).clamp(0.0, 1.0)
}
