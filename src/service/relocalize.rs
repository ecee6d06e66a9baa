//! Relocalization: a scan's pose in the map frame, as the batcher runs it.
//! Each request of a batch is staged on its own, in parallel: the front
//! half ([`super::scan`]), retrieval, and its candidates read from the
//! store. Then the staged requests that share a solver
//! ([`RelocalizerConfig::solver_key`]) share one UOT call, and each gets
//! its pose in the map frame.
//!
//! A batch may mix maps: a learned map's features and a handcrafted map's
//! differ in dimension, and maps may differ in λ, ρ or keypoints, so a
//! batch is solved a group at a time; a group that fails answers each of
//! its requests with its error, kind kept, and the other groups go on.
//!
//! [`RelocalizerConfig::solver_key`]: crate::relocalize::RelocalizerConfig::solver_key

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use crate::cloud::PointCloud;
use crate::descriptor::CoarsePose;
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::relocalize::{Alignment, PreparedScan, RelocalizeJob, Relocalizer, SolverKey, Timings};
use crate::sensor::SensorPreset;

use super::scan::{Need, ScanBytes};
use super::views::{Alternative, Candidate, Relocalized, SensorSeen, TimingsMs};
use super::{Logged, MapService};

/// The prior radius (m) when a prior names none.
pub const PRIOR_RADIUS: f64 = 25.0;

/// Where a vehicle thinks it is: narrows the candidates to keyframes
/// within `radius` and seeds each candidate's search.
#[derive(Debug, Clone, Copy)]
pub struct Prior {
    /// The LiDAR pose in the map frame.
    pub pose: Pose,
    /// Metres, positive ([`PRIOR_RADIUS`] when None).
    pub radius: Option<f64>,
}

impl Prior {
    fn radius(&self) -> Result<f64> {
        match self.radius.unwrap_or(PRIOR_RADIUS) {
            r if r.is_finite() && r > 0.0 => Ok(r),
            r => Err(Error::InvalidArgument(format!(
                "prior radius {r}: a positive number of metres"
            ))),
        }
    }
}

/// One relocalization: a transport hands it on with the scan's bytes
/// unread (`Relocalization<ScanBytes>`), and the batcher queues it with
/// the cloud read ([`Relocalization::read`]).
pub struct Relocalization<S = PointCloud> {
    pub map: String,
    pub cloud: S,
    /// Candidates registered ([`super::DEFAULT_K`] when None).
    pub k: Option<usize>,
    pub prior: Option<Prior>,
    /// The sensor that saw the scan; None lets the scan tell.
    pub sensor: Option<SensorPreset>,
}

impl Relocalization<ScanBytes> {
    /// The request with its scan read (under a permit: a body may be
    /// 64 MiB).
    pub fn read(self, service: &MapService) -> Result<Relocalization> {
        let cloud = service.read_scan(self.cloud.format, &self.cloud.bytes)?;
        Ok(Relocalization {
            map: self.map,
            cloud,
            k: self.k,
            prior: self.prior,
            sensor: self.sensor,
        })
    }
}

/// A request's share of its group's solve: its alignments and timings.
type Solved = Result<(Vec<Alignment>, Timings)>;

/// A request of a batch, retrieved and prepared, waiting for its plans.
struct Staged {
    t0: Instant,
    tm: TimingsMs,
    k: usize,
    candidates: Vec<Candidate>,
    prepared: Vec<PreparedScan>,
    query: PreparedScan,
    hints: Vec<Option<CoarsePose>>,
    reloc: Arc<Relocalizer>,
    solver_key: Arc<SolverKey>,
    seen: SensorSeen,
}

impl MapService {
    /// The scan's pose in the map frame: the top-k candidates registered
    /// in one batch, the most confident first.
    pub fn relocalize(
        &self,
        map: &str,
        cloud: &PointCloud,
        k: Option<usize>,
    ) -> Result<Relocalized> {
        let req = Relocalization {
            map: map.to_string(),
            cloud: cloud.clone(),
            k,
            prior: None,
            sensor: None,
        };
        self.relocalize_batch(vec![req])
            .pop()
            .unwrap_or_else(|| Err(Error::Internal("an empty batch answer".into())))
    }

    /// Several relocalizations at once, answers in request order (see the
    /// module doc).
    pub fn relocalize_batch(&self, requests: Vec<Relocalization>) -> Vec<Result<Relocalized>> {
        let batch = requests.len();
        let staged: Vec<Result<Staged>> = requests.par_iter().map(|r| self.stage(r)).collect();
        // groups by solver, in the order they first appear
        let mut groups: Vec<Vec<usize>> = Vec::new();
        let mut group_of: HashMap<&SolverKey, usize> = HashMap::new();
        for (i, s) in staged.iter().enumerate() {
            if let Ok(s) = s {
                let g = *group_of.entry(&s.solver_key).or_insert_with(|| {
                    groups.push(Vec::new());
                    groups.len() - 1
                });
                groups[g].push(i);
            }
        }
        let mut solved: Vec<Option<Solved>> = (0..batch).map(|_| None).collect();
        // each request shares its UOT call with its group only
        let mut shared = vec![1; batch];
        for members in &groups {
            members.iter().for_each(|&i| shared[i] = members.len());
            let ok: Vec<&Staged> = members
                .iter()
                .filter_map(|&i| staged[i].as_ref().ok())
                .collect();
            let refs: Vec<Vec<&PreparedScan>> =
                ok.iter().map(|s| s.prepared.iter().collect()).collect();
            let jobs: Vec<RelocalizeJob<'_>> = ok
                .iter()
                .zip(&refs)
                .map(|(s, cands)| RelocalizeJob {
                    query: &s.query,
                    candidates: cands,
                    hints: &s.hints,
                })
                .collect();
            match ok[0].reloc.relocalize_many(&jobs) {
                Ok(answers) => {
                    for (&i, a) in members.iter().zip(answers) {
                        solved[i] = Some(Ok(a));
                    }
                }
                Err(e) => {
                    for &i in members {
                        solved[i] = Some(Err(e.replicate()));
                    }
                }
            }
        }
        staged
            .into_iter()
            .zip(solved)
            .zip(&requests)
            .zip(shared)
            .map(|(((s, solved), req), shared)| {
                let s = s?;
                let (k, t0) = (s.k, s.t0);
                let out = solved
                    .unwrap_or_else(|| Err(Error::Internal("a request left unsolved".into())))
                    .and_then(|(answers, timings)| s.answer(answers, timings, shared));
                let logged = match &out {
                    Ok(r) => Logged {
                        best: Some((r.keyframe, r.confidence)),
                        pose: Some(r.pose),
                    },
                    Err(_) => Logged::default(),
                };
                self.log(&req.map, "relocalize", k, logged, t0);
                out
            })
            .collect()
    }

    /// Retrieval, loading and preparation for one request of a batch.
    fn stage(&self, r: &Relocalization) -> Result<Staged> {
        let t0 = Instant::now();
        let mut tm = TimingsMs::default();
        let k = Self::k_of(r.k)?;
        let near = r
            .prior
            .as_ref()
            .map(|p| Ok::<_, Error>((p.pose.0.translation.vector, p.radius()?)))
            .transpose()?;
        let cloud = self.check(&r.cloud)?;
        let setup = self.setup(&r.map)?;
        let mut described = self.describe(&setup, cloud, Need::Registration, r.sensor)?;
        let (Some(key), Some(query)) = (described.key(&setup), described.prepared.take()) else {
            return Err(Error::Internal("a relocalization described in part".into()));
        };
        tm.prepare_ms = described.prepare_ms;
        let t = Instant::now();
        let candidates = setup.retrieve(key, k, near)?;
        tm.retrieval_ms =
            described.ground_ms + described.describe_ms + t.elapsed().as_secs_f64() * 1e3;
        if candidates.is_empty() {
            return Err(Error::NotFound(match near {
                None => format!("map {:?} has no indexed keyframes", r.map),
                Some((_, radius)) => format!(
                    "map {:?} has no indexed keyframes within {radius} m of the prior",
                    r.map
                ),
            }));
        }
        // the candidates read and decoded side by side, as the query's
        // exact descriptors were (5 one after another were 12–14 ms)
        let t = Instant::now();
        let ids: Vec<u64> = candidates.iter().map(|c| c.keyframe).collect();
        let load = |id| PreparedScan::from_keyframe(&self.store.keyframe(setup.map_id(), id)?);
        let prepared = crate::index::read_side_by_side(&ids, &load)?;
        tm.load_ms = t.elapsed().as_secs_f64() * 1e3;
        // each candidate's search starts from the prior seen from it, or
        // else from the descriptor's coarse pose
        let hints = candidates
            .iter()
            .map(|c| match r.prior.as_ref() {
                Some(p) => {
                    let rel = Pose::from_kitti(&c.pose).inverse() * p.pose;
                    let (_, _, yaw) = rel.0.rotation.euler_angles();
                    let t = rel.translation();
                    Some(CoarsePose {
                        yaw: yaw as f32,
                        x: Some(t.x as f32),
                        y: Some(t.y as f32),
                        agreement: 0.0,
                    })
                }
                None => c.coarse_pose,
            })
            .collect();
        Ok(Staged {
            t0,
            tm,
            k,
            candidates,
            prepared,
            query,
            hints,
            reloc: setup.reloc.clone(),
            solver_key: setup.solver_key.clone(),
            seen: described.seen,
        })
    }
}

impl Staged {
    /// The answer in the map frame: the most confident alignment, then
    /// the others.
    fn answer(
        self,
        answers: Vec<Alignment>,
        timings: Timings,
        shared: usize,
    ) -> Result<Relocalized> {
        let Staged {
            t0,
            mut tm,
            candidates,
            seen,
            ..
        } = self;
        let Timings {
            uot_ms,
            pose_ms,
            icp_ms,
            ..
        } = timings;
        (tm.uot_ms, tm.pose_ms, tm.icp_ms) = (uot_ms, pose_ms, icp_ms);
        tm.batch_size = shared;
        // query → keyframe, then keyframe → map
        let in_map = |a: &Alignment| {
            let kf_pose = Pose::from_kitti(&candidates[a.candidate].pose);
            (kf_pose * a.pose).to_kitti()
        };
        let best = answers
            .first()
            .ok_or_else(|| Error::Internal("no candidate could be registered".into()))?;
        tm.total_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(Relocalized {
            pose: in_map(best),
            confidence: best.confidence,
            keyframe: candidates[best.candidate].keyframe,
            alternatives: answers[1..]
                .iter()
                .map(|a| Alternative {
                    keyframe: candidates[a.candidate].keyframe,
                    pose: in_map(a),
                    confidence: a.confidence,
                })
                .collect(),
            timings_ms: tm,
            sensor: seen,
        })
    }
}
