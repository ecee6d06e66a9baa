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
//!
//! Step 1 is [`prepare`]'s; step 2 is [`crate::uot`]'s (its padding,
//! masses and engines included); steps 3–5 are [`weights`]'
//! ([`weights::CorrespondenceWeights`]); 6 and 7 are here, in
//! [`Relocalizer::relocalize_many`], which reads in this order.

use std::sync::Arc;
use std::time::Instant;

use burn::tensor::DType;
use rayon::prelude::*;
use serde::Serialize;

mod prepare;
pub mod weights;

use crate::descriptor::{CoarsePose, RingDescriptor, ScanContextDescriptor};
use crate::error::{Error, Result};
use crate::features::{Fpfh, PointTree};
use crate::ground::GroundConfig;
use crate::learned::LearnedModel;
use crate::pose::Pose;
use crate::registration::{IcpConfig, IcpTarget};
use crate::store::{KeyframeMeta, KeyframeRecord};
use crate::uot::{Engine, Iterations, UnbalancedSinkhorn};
use weights::{CorrespondenceWeights, Hypothesis, SparsePlan, VERIFY_POINTS};

pub use crate::uot::Weighting;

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
    /// Where the plans are computed: the fused CPU kernel by default, or a
    /// device (`serve --engine wgpu`).
    pub engine: Engine,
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
    /// batched solve only if their keys are equal. Every field is named
    /// here, none behind `..`, so a new setting does not compile until it
    /// is keyed or said to be preparation's alone (as the ground model is).
    /// It replaced a `format!` over 17 fields, where a forgotten one would
    /// have let requests with different solvers share a batch.
    pub fn solver_key(&self) -> SolverKey {
        let RelocalizerConfig {
            voxel,
            keypoints,
            fpfh,
            upright_context,
            uot,
            engine,
            weighting,
            em_rounds,
            seeds,
            seed_trials,
            sigma,
            sigma_decay,
            icp,
            icp_source,
            icp_candidates,
            ground: _,
            dtype,
            upright,
            learned,
        } = self;
        let Fpfh {
            normal_radius,
            feature_radius,
            max_nn,
        } = *fpfh;
        let UnbalancedSinkhorn {
            lambda,
            rho,
            iterations,
        } = *uot;
        let iterations = match iterations {
            Iterations::Fixed(n) => (n, None),
            Iterations::Tolerance { tol, max } => (max, Some(Bits::from(tol))),
        };
        let IcpConfig {
            max_distance,
            max_iterations,
            epsilon,
            inlier_distance,
        } = *icp;
        SolverKey {
            voxel: (*voxel).into(),
            keypoints: *keypoints,
            fpfh: (normal_radius.into(), feature_radius.into(), max_nn),
            upright_context: *upright_context,
            uot: (lambda.into(), rho.into(), iterations),
            engine: engine.name(),
            weighting: *weighting,
            em: (*em_rounds, *seeds, *seed_trials),
            sigma: ((*sigma).into(), (*sigma_decay).into()),
            icp: (
                max_distance.into(),
                max_iterations,
                epsilon.into(),
                inlier_distance.into(),
            ),
            icp_points: (*icp_source, *icp_candidates),
            dtype: format!("{dtype:?}"),
            upright: *upright,
            model: learned.as_ref().map(|m| m.digest.clone()),
        }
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
            engine: Engine::Cpu,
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

/// A float by its bits, so that a key of floats can be `Eq` and `Hash`:
/// two settings are one solver only if they are the same number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Bits(u64);

impl From<f32> for Bits {
    fn from(v: f32) -> Bits {
        Bits(v.to_bits().into())
    }
}

impl From<f64> for Bits {
    fn from(v: f64) -> Bits {
        Bits(v.to_bits())
    }
}

/// [`RelocalizerConfig::solver_key`]: the settings a batched solve shares.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SolverKey {
    voxel: Bits,
    keypoints: usize,
    fpfh: (Bits, Bits, usize),
    upright_context: bool,
    uot: (Bits, Bits, (usize, Option<Bits>)),
    engine: &'static str,
    weighting: Weighting,
    em: (usize, usize, usize),
    sigma: (Bits, Bits),
    icp: (Bits, usize, Bits, Bits),
    icp_points: (usize, usize),
    /// burn's `DType` is neither `Hash` nor `Eq`; its name is both.
    dtype: String,
    upright: bool,
    /// A learned model by its digest.
    model: Option<String>,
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
            index_code: None,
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
}

impl Relocalizer {
    pub fn new(config: RelocalizerConfig) -> Relocalizer {
        Relocalizer { config }
    }

    /// Step 2: the UOT plans between each job's query and each of its
    /// candidates, all in one solver call (a request's k candidates, and
    /// the batcher's concurrent requests, share one batch), kept sparse.
    fn plans(&self, jobs: &[RelocalizeJob<'_>]) -> Result<Vec<Vec<SparsePlan>>> {
        let d = jobs.first().map_or(0, |j| j.query.dim);
        let pairs: Vec<(&PreparedScan, &PreparedScan)> = jobs
            .iter()
            .flat_map(|j| j.candidates.iter().map(move |&c| (j.query, c)))
            .collect();
        if let Some((q, s)) = pairs.iter().find(|(q, s)| q.dim != d || s.dim != d) {
            return Err(Error::InvalidArgument(format!(
                "features of {}-d and {}-d in one batch of {d}-d",
                q.dim, s.dim
            )));
        }
        let features: Vec<(&[f32], &[f32])> = pairs
            .iter()
            .map(|(q, s)| (q.features.as_slice(), s.features.as_slice()))
            .collect();
        let mut rows = self
            .config
            .uot
            .cosine_plans(&self.config.engine, &features, d, SparsePlan::keep)?
            .into_iter();
        Ok(jobs
            .iter()
            .map(|j| {
                j.candidates
                    .iter()
                    .map(|_| SparsePlan::from_rows(rows.next().unwrap_or_default()))
                    .collect()
            })
            .collect())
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

    /// Several queries at once (the server's batcher), as the paper's
    /// Fig. 2 reads: the scans are prepared (step 1, [`Relocalizer::prepare`];
    /// the map's keyframes were prepared when stored); every query's
    /// candidates go through one UOT call (2); then, each query in
    /// parallel, each candidate's NFC weights, EM and Kabsch (3–5), ICP
    /// (6) and the confidence (7). Answers come back in job order; the UOT
    /// time is the shared call's.
    pub fn relocalize_many(
        &self,
        jobs: &[RelocalizeJob<'_>],
    ) -> Result<Vec<(Vec<Alignment>, Timings)>> {
        let t = Instant::now();
        let plans = self.plans(jobs)?;
        let uot_ms = t.elapsed().as_secs_f64() * 1e3;
        Ok(jobs
            .par_iter()
            .zip(plans)
            .map(|(job, plans)| {
                let mut timings = Timings {
                    uot_ms,
                    ..Timings::default()
                };
                let source = icp_source(job.query, self.config.icp_source);
                let t = Instant::now();
                let hypotheses = self.poses(job, &plans, &source);
                timings.pose_ms = t.elapsed().as_secs_f64() * 1e3;
                let t = Instant::now();
                let out = self.refine(job, hypotheses, &source);
                timings.icp_ms = t.elapsed().as_secs_f64() * 1e3;
                (out, timings)
            })
            .collect())
    }

    /// Steps 3–5 for each candidate of one query, in parallel (consensus
    /// is sequential within one): its UOT pose, judged on a subset of
    /// ICP's source.
    fn poses(
        &self,
        job: &RelocalizeJob<'_>,
        plans: &[SparsePlan],
        source: &[[f32; 3]],
    ) -> Vec<Hypothesis> {
        let verify: Vec<[f32; 3]> = source
            .iter()
            .step_by(source.len().div_ceil(VERIFY_POINTS).max(1))
            .copied()
            .collect();
        job.candidates
            .par_iter()
            .zip(plans)
            .enumerate()
            .map(|(k, (cand, plan))| {
                let w = CorrespondenceWeights::new(job.query, cand, plan, self.config.weighting);
                let hint = job.hints.get(k).copied().flatten();
                weights::uot_pose(&self.config, &w, hint, &verify)
            })
            .collect()
    }

    /// Steps 6–7: ICP refines the candidates whose UOT pose the clouds
    /// agree with most (the rest keep their UOT pose, scored the same
    /// way), and each gets its confidence; the most confident first.
    fn refine(
        &self,
        job: &RelocalizeJob<'_>,
        hypotheses: Vec<Hypothesis>,
        source: &[[f32; 3]],
    ) -> Vec<Alignment> {
        let mut order: Vec<usize> = (0..hypotheses.len()).collect();
        order.sort_by(|&a, &b| hypotheses[b].verified.total_cmp(&hypotheses[a].verified));
        let inlier = self.config.icp.inlier_distance;
        let mut out = Vec::with_capacity(hypotheses.len());
        for (rank, &k) in order.iter().enumerate() {
            let Hypothesis {
                pose: uot_pose,
                support,
                ..
            } = hypotheses[k];
            let cand = job.candidates[k];
            let refined = rank < self.config.icp_candidates;
            let (pose, fitness, rmse) = if refined {
                let icp = cand.icp.align(source, uot_pose, &self.config.icp);
                (icp.pose, icp.fitness, icp.rmse)
            } else {
                let (f, r) = cand.icp.score(source, &uot_pose, inlier);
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
        out.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
        out
    }
    /// Steps 6–7 alone, for a pose already roughly known (a loop
    /// closure's candidate, seeded by the global descriptor's coarse pose):
    /// ICP of the query onto one keyframe from `initial` (query frame →
    /// keyframe frame), and its confidence. A fraction of a relocalization's
    /// cost, and enough where the descriptor has the heading.
    pub fn refine_from(
        &self,
        query: &PreparedScan,
        keyframe: &PreparedScan,
        initial: Pose,
    ) -> Alignment {
        let source = icp_source(query, self.config.icp_source);
        let icp = keyframe.icp.align(&source, initial, &self.config.icp);
        let inlier = self.config.icp.inlier_distance as f64;
        Alignment {
            candidate: 0,
            pose: icp.pose,
            uot_pose: initial,
            fitness: icp.fitness,
            rmse: icp.rmse,
            correspondences: 0.0,
            confidence: confidence(icp.fitness, icp.rmse, inlier),
            refined: true,
        }
    }
}

/// ICP's source: at most `max` of the query's voxels, evenly strided
/// through the scan.
fn icp_source(query: &PreparedScan, max: usize) -> Vec<[f32; 3]> {
    let all = query.icp.points.as_slice();
    let stride = all.len().div_ceil(max.max(1)).max(1);
    all.iter().step_by(stride).copied().collect()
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
