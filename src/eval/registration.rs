//! `placemap eval registration`: LCDNet's registration protocol, and real
//! scan pairs under known perturbations.
//!
//! Pairs: every ground-truth revisit (i ≥ 100, j ≤ i − 50, within 4 m), or
//! the pairs given. A pair succeeds with rotation error ≤ 5° and
//! translation error ≤ 2 m. Rotation error is reported both ways: the
//! geodesic angle, and yaw only (as LCDNet reports it).

use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::dataset::Dataset;
use crate::descriptor::{
    DescriptorMetric, GlobalDescriptor, GroundMode, ScanContext, ScanContextConfig,
};
use crate::error::{Error, Result};
use crate::ground::GroundProbability;
use crate::math::wrap_deg;
use crate::pose::Pose;
use crate::relocalize::{PreparedScan, Relocalizer, RelocalizerConfig, Weighting};
use crate::report::progress_bar;

/// A prepared target through the store's encoding and back.
fn as_stored(p: &PreparedScan, frame: usize) -> Result<PreparedScan> {
    let meta = crate::store::records::KeyframeMeta {
        id: frame as u64,
        map: 0,
        session: 0,
        pose: Pose::identity(),
        time: 0.0,
    };
    let kf = p.to_keyframe(meta, (Default::default(), None), Vec::new());
    let back = crate::store::decode_keyframe(&crate::store::keyframe_value(&kf)?)?;
    PreparedScan::from_keyframe(&back)
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct RegistrationConfig {
    pub relocalizer: RelocalizerConfig,
    /// Explicit (source, target) frame numbers; otherwise all revisit pairs.
    pub pairs: Option<Vec<(usize, usize)>>,
    /// Keep at most this many revisit pairs, evenly spread.
    pub max_pairs: Option<usize>,
    /// Turn and shift each source by the perturbation set.
    pub perturb: bool,
    /// Give the relocalizer Scan Context's yaw (ground dropped) as a hint.
    pub yaw_hint: bool,
    pub revisit_radius: f64,
    pub min_gap: usize,
    pub first_query: usize,
    /// Match against each target as the store gives it back (its record
    /// encoded and decoded: the compact encoding's grids), not as prepared.
    pub stored: bool,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        RegistrationConfig {
            relocalizer: RelocalizerConfig::default(),
            pairs: None,
            max_pairs: None,
            perturb: false,
            yaw_hint: false,
            revisit_radius: 4.0,
            min_gap: 50,
            first_query: 100,
            stored: false,
        }
    }
}

/// The perturbations of real pairs: yaw (degrees) and shift (m).
pub const PERTURBATIONS: [(f64, [f64; 2]); 4] = [
    (0.0, [0.0, 0.0]),
    (90.0, [3.0, -2.0]),
    (180.0, [-2.5, 1.5]),
    (-143.0, [1.0, 4.0]),
];

/// One registered pair.
#[derive(Debug, Clone, Serialize)]
pub struct PairResult {
    pub source: usize,
    pub target: usize,
    pub perturbation_yaw_deg: f64,
    pub success: bool,
    pub rotation_error_deg: f64,
    pub yaw_error_deg: f64,
    pub translation_error_m: f64,
    pub confidence: f64,
    pub ms: f64,
}

/// The results (the JSON of `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct RegistrationReport {
    pub dataset: String,
    pub weighting: Weighting,
    /// Consensus seeds for EM (0: the paper's single Kabsch start).
    pub seeds: usize,
    /// Whether the gravity-aware context stood beside FPFH.
    pub upright_context: bool,
    /// The targets as the store gives them back (`--stored`).
    pub stored: bool,
    pub pairs: usize,
    pub success_rate: f64,
    /// Mean geodesic rotation error over successful pairs (degrees).
    pub rme_deg: f64,
    /// Mean yaw error over successful pairs (degrees), LCDNet's RME.
    pub rme_yaw_deg: f64,
    /// Mean translation error over successful pairs (m).
    pub tme_m: f64,
    pub rme_all_deg: f64,
    pub tme_all_m: f64,
    pub max_rotation_error_deg: f64,
    pub max_translation_error_m: f64,
    /// Registration time a pair (the query's preparation included).
    pub ms_per_pair: f64,
    /// Success rate in confidence bins [0, 0.1), …, [0.9, 1]: (count, successes).
    pub reliability: Vec<(usize, usize)>,
    pub results: Vec<PairResult>,
}

/// The revisit pairs of a dataset, by scan position.
pub fn revisit_pairs(ds: &Dataset, cfg: &RegistrationConfig) -> Result<Vec<(usize, usize)>> {
    let traj = ds
        .trajectory
        .as_ref()
        .ok_or_else(|| Error::InvalidArgument("no poses".into()))?;
    let pos: Vec<_> = ds
        .scans
        .iter()
        .map(|(i, _)| traj.poses[*i].translation())
        .collect();
    let mut pairs = Vec::new();
    for i in cfg.first_query..pos.len() {
        for j in 0..=i.saturating_sub(cfg.min_gap) {
            if (pos[i] - pos[j]).norm() <= cfg.revisit_radius {
                pairs.push((i, j));
            }
        }
    }
    if let Some(max) = cfg.max_pairs
        && pairs.len() > max
    {
        let step = pairs.len() as f64 / max as f64;
        pairs = (0..max)
            .map(|k| pairs[(k as f64 * step) as usize])
            .collect();
    }
    Ok(pairs)
}

/// Runs the protocol for one weighting.
pub fn evaluate(
    ds: &Dataset,
    cfg: &RegistrationConfig,
    progress: bool,
) -> Result<RegistrationReport> {
    let traj = ds
        .trajectory
        .as_ref()
        .ok_or_else(|| Error::InvalidArgument(format!("{}: no poses", ds.dir.display())))?;
    let pairs = match &cfg.pairs {
        Some(p) => {
            let pos_of = |frame: usize| {
                ds.scans
                    .iter()
                    .position(|(i, _)| *i == frame)
                    .ok_or_else(|| {
                        Error::InvalidArgument(format!(
                            "{}: no scan for frame {frame}",
                            ds.dir.display()
                        ))
                    })
            };
            p.iter()
                .map(|&(a, b)| Ok((pos_of(a)?, pos_of(b)?)))
                .collect::<Result<Vec<_>>>()?
        }
        None => revisit_pairs(ds, cfg)?,
    };
    if pairs.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no pairs to register",
            ds.dir.display()
        )));
    }
    let reloc = Relocalizer::new(cfg.relocalizer.clone());
    let mut ground = GroundProbability::new(cfg.relocalizer.ground.clone())?;
    // targets are prepared once each, in frame order (P_G adapts along the sequence)
    let mut targets: Vec<usize> = pairs.iter().map(|p| p.1).collect();
    targets.sort_unstable();
    targets.dedup();
    let bar = progress_bar((targets.len() + pairs.len()) as u64, progress);
    let mut prepared: std::collections::HashMap<usize, PreparedScan> =
        std::collections::HashMap::new();
    let mut target_clouds = std::collections::HashMap::new();
    for &k in &targets {
        let f = ds.load(k)?;
        let mut p = reloc.prepare(&f.cloud, &mut ground)?;
        if cfg.stored {
            p = as_stored(&p, k)?;
        }
        prepared.insert(k, p);
        if cfg.yaw_hint {
            target_clouds.insert(k, f.cloud);
        }
        bar.inc(1);
    }
    let sc = ScanContext::new(ScanContextConfig {
        ground: GroundMode::Drop,
        ..Default::default()
    });
    let perturbations: &[(f64, [f64; 2])] = if cfg.perturb {
        &PERTURBATIONS
    } else {
        &PERTURBATIONS[..1]
    };
    let mut results = Vec::new();
    for &(i, j) in &pairs {
        let (fi, fj) = (ds.scans[i].0, ds.scans[j].0);
        let cloud = ds.load(i)?.cloud;
        let truth = traj.poses[fj].inverse() * traj.poses[fi];
        for &(yaw, shift) in perturbations {
            let delta = Pose::from_parts(
                Vector3::new(shift[0], shift[1], 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw.to_radians()),
            );
            let mut moved = cloud.clone();
            for p in &mut moved.points {
                *p = delta.transform_point(*p);
            }
            let gt = truth * delta.inverse();
            let t = Instant::now();
            let mut g = ground.clone();
            let q = reloc.prepare(&moved, &mut g)?;
            let hint = if cfg.yaw_hint {
                let target_cloud = &target_clouds[&j];
                let (pq, pt) = (
                    ground.estimate_frozen(&moved),
                    ground.estimate_frozen(target_cloud),
                );
                let (dq, dt) = (
                    sc.describe(&moved, Some(&pq)),
                    sc.describe(target_cloud, Some(&pt)),
                );
                sc.distance(&dq, &dt)
                    .1
                    .map(|yaw| sc.coarse_pose(&dq, &dt, yaw))
            } else {
                None
            };
            let (answers, _) = reloc.relocalize_hinted(&q, &[&prepared[&j]], &[hint])?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let Some(best) = answers.first() else {
                continue;
            };
            let err = gt.inverse() * best.pose;
            let rot = err.rotation_angle_deg();
            let yaw_err = wrap_deg((best.pose.yaw() - gt.yaw()).to_degrees()).abs();
            let te = (best.pose.translation() - gt.translation()).norm();
            results.push(PairResult {
                source: fi,
                target: fj,
                perturbation_yaw_deg: yaw,
                success: rot <= 5.0 && te <= 2.0,
                rotation_error_deg: rot,
                yaw_error_deg: yaw_err,
                translation_error_m: te,
                confidence: best.confidence,
                ms,
            });
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut report = summarise(ds, &cfg.relocalizer, results);
    report.stored = cfg.stored;
    Ok(report)
}

fn summarise(ds: &Dataset, rc: &RelocalizerConfig, results: Vec<PairResult>) -> RegistrationReport {
    let n = results.len().max(1) as f64;
    let ok: Vec<&PairResult> = results.iter().filter(|r| r.success).collect();
    let mean = |v: &[&PairResult], f: &dyn Fn(&PairResult) -> f64| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().map(|r| f(r)).sum::<f64>() / v.len() as f64
        }
    };
    let all: Vec<&PairResult> = results.iter().collect();
    let mut reliability = vec![(0usize, 0usize); 10];
    for r in &results {
        let b = ((r.confidence * 10.0) as usize).min(9);
        reliability[b].0 += 1;
        reliability[b].1 += r.success as usize;
    }
    RegistrationReport {
        dataset: ds.dir.display().to_string(),
        weighting: rc.weighting,
        seeds: if rc.weighting == Weighting::Nfc {
            rc.seeds
        } else {
            0
        },
        upright_context: rc.upright_context,
        stored: false,
        pairs: results.len(),
        success_rate: ok.len() as f64 / n,
        rme_deg: mean(&ok, &|r| r.rotation_error_deg),
        rme_yaw_deg: mean(&ok, &|r| r.yaw_error_deg),
        tme_m: mean(&ok, &|r| r.translation_error_m),
        rme_all_deg: mean(&all, &|r| r.rotation_error_deg),
        tme_all_m: mean(&all, &|r| r.translation_error_m),
        max_rotation_error_deg: results
            .iter()
            .map(|r| r.rotation_error_deg)
            .fold(0.0, f64::max),
        max_translation_error_m: results
            .iter()
            .map(|r| r.translation_error_m)
            .fold(0.0, f64::max),
        ms_per_pair: mean(&all, &|r| r.ms),
        reliability,
        results,
    }
}
