//! `placemap eval anchoring`: a drive uploaded in its own odometry frame,
//! anchored by the server's own code, measured against the truth.
//!
//! Everything goes through the [`MapService`] the server runs, in a
//! throwaway store: the map's session (when one is given) is uploaded in
//! the map frame with its true poses, the drive with its odometry
//! (`odometry.txt`, as `simulate --odometry-drift` writes) as an odometry
//! session, then the anchoring worker's step runs once, in process.
//! Held-out scans of the same drive (`--queries`: other frames of it,
//! simulated in the same world) are relocalized afterwards, as a vehicle
//! would, against the map that now holds the anchored drive. (Holding
//! scans out of the upload itself would leave gaps in its odometry that
//! no real drive has.)

use serde::Serialize;

use crate::dataset::{Dataset, ODOMETRY_FILE};
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::report::progress_bar;
use crate::store::{AnchorState, Frame};

/// What to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct AnchoringConfig {
    /// A held-out scan relocalizes within (degrees, metres).
    pub accurate: (f64, f64),
    /// A kept closure is false when it puts its keyframe this far (m)
    /// from the truth.
    pub false_m: f64,
}

impl Default for AnchoringConfig {
    fn default() -> Self {
        AnchoringConfig {
            accurate: (1.0, 0.3),
            false_m: 2.0,
        }
    }
}

/// Trajectory errors (m, and the worst rotation in degrees).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Ate {
    pub rmse_m: f64,
    pub max_m: f64,
    pub max_rotation_deg: f64,
}

/// The results (the JSON of `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct AnchoringReport {
    pub map: Option<String>,
    pub dataset: String,
    pub map_keyframes: usize,
    pub session_keyframes: usize,
    pub state: AnchorState,
    pub reason: Option<String>,
    /// The raw odometry against the truth, after the best rigid alignment.
    pub before_aligned: Ate,
    /// The anchored poses against the truth in the map frame (with a map).
    pub after_map_frame: Option<Ate>,
    /// The anchored poses, after the best rigid alignment.
    pub after_aligned: Option<Ate>,
    pub closures_inter_kept: usize,
    pub closures_inter_rejected: usize,
    pub closures_intra_kept: usize,
    pub closures_intra_rejected: usize,
    /// Kept closures that put their keyframe more than `false_m` from
    /// its true place.
    pub closures_false_kept: usize,
    /// Verified closures that were false, kept or not (what the consensus
    /// and the graph had to turn away).
    pub closures_false_verified: usize,
    pub anchor_seconds: f64,
    pub keyframes_per_second: f64,
    /// Where the anchoring's time went.
    pub stages: Option<crate::service::anchor::StageSeconds>,
    /// Held-out scans, and the share relocalized within `accurate`.
    pub held_out: usize,
    pub held_out_accurate: f64,
    pub config: AnchoringConfig,
}

/// The errors of `poses` against `truth`, as they stand (`align` false)
/// or after the rigid transform that fits them best.
pub fn ate(poses: &[Pose], truth: &[Pose], align: bool) -> Ate {
    let fit = if align {
        crate::anchor::consensus::rigid_fit(poses, truth)
    } else {
        Pose::identity()
    };
    let (mut sq, mut max_m, mut max_deg) = (0.0, 0.0f64, 0.0f64);
    for (p, t) in poses.iter().zip(truth) {
        let e = t.inverse() * fit * *p;
        let d = (fit * *p).translation() - t.translation();
        sq += d.norm_squared();
        max_m = max_m.max(d.norm());
        max_deg = max_deg.max(e.rotation_angle_deg());
    }
    Ate {
        rmse_m: (sq / poses.len().max(1) as f64).sqrt(),
        max_m,
        max_rotation_deg: max_deg,
    }
}

/// Builds the map from `map` (if any), anchors `dataset`'s odometry onto
/// it, and measures.
pub fn evaluate(
    map: Option<&Dataset>,
    dataset: &Dataset,
    queries: Option<&Dataset>,
    cfg: &AnchoringConfig,
    progress: bool,
) -> Result<AnchoringReport> {
    let odometry_file = dataset.dir.join(ODOMETRY_FILE);
    let drive_truth = super::truth(dataset)?;
    let drive = dataset.clone().with_poses(&odometry_file)?;
    let (_store, service) = super::throwaway_service(None)?;
    service.create_map_with("eval", Some("hdl64"), None)?;
    let mut map_keyframes = 0;
    let mut map_truth = std::collections::HashMap::new();
    if let Some(m) = map {
        let poses = super::truth(m)?;
        let (_, ids) = super::upload_session(
            &service,
            "eval",
            m,
            &poses,
            Frame::Map,
            ("mapping", progress),
        )?;
        map_truth.extend(ids.into_iter().zip(poses));
        map_keyframes = m.len();
    }
    // the drive's own poses: its odometry file's
    let odometry = super::truth(&drive)?;
    let (id, uploaded) = super::upload_session(
        &service,
        "eval",
        &drive,
        &odometry,
        Frame::Odometry,
        ("uploading in the odometry frame", progress),
    )?;
    let t = std::time::Instant::now();
    service.anchor_owed()?;
    let anchor_seconds = t.elapsed().as_secs_f64();
    let anchor = service
        .session("eval", id)?
        .anchor
        .clone()
        .ok_or_else(|| Error::Internal("an odometry session without an anchor".into()))?;
    let placed = service.session_placed("eval", id)?;
    let optimized: Vec<Pose> = placed.iter().map(|p| p.map_pose()).collect();
    let anchored = anchor.state == AnchorState::Anchored;
    let truth_of_session: std::collections::HashMap<u64, Pose> = uploaded
        .iter()
        .copied()
        .zip(drive_truth.iter().copied())
        .collect();
    // closures, judged against the truth
    let closures = service.loop_closures(
        "eval",
        Some(id),
        &crate::service::Paging::new(Some(crate::service::MAX_PAGE), None),
    )?;
    let mut all = closures.items;
    let mut cursor = closures.next_cursor;
    while let Some(c) = cursor {
        let page = service.loop_closures(
            "eval",
            Some(id),
            &crate::service::Paging::new(Some(crate::service::MAX_PAGE), Some(&c)),
        )?;
        all.extend(page.items);
        cursor = page.next_cursor;
    }
    let count = |inter: bool, kept: bool| {
        all.iter()
            .filter(|c| (c.kind == "inter") == inter && c.kept == kept)
            .count()
    };
    let is_false = |c: &&crate::service::LoopClosure| {
        let to = map_truth.get(&c.to).or_else(|| truth_of_session.get(&c.to));
        let from = truth_of_session.get(&c.from);
        match (to, from) {
            (Some(to), Some(from)) => {
                ((*to * Pose::from_kitti(&c.relative)).translation() - from.translation()).norm()
                    > cfg.false_m
            }
            _ => true,
        }
    };
    let false_kept = all.iter().filter(|c| c.kept).filter(is_false).count();
    let false_verified = all.iter().filter(is_false).count();
    // the held-out scans, relocalized with no prior
    let (mut held_out, mut accurate) = (0usize, 0usize);
    if let (true, Some(q)) = (anchored, queries) {
        let q_truth = super::truth(q)?;
        let bar = progress_bar(q.len() as u64, progress);
        bar.set_message("relocalizing held-out scans");
        for (k, truth_k) in q_truth.iter().enumerate() {
            let frame = q.load(k)?;
            held_out += 1;
            if let Ok(r) = service.relocalize("eval", &frame.cloud, None) {
                let err = truth_k.inverse() * Pose::from_kitti(&r.pose);
                accurate += (err.rotation_angle_deg() <= cfg.accurate.0
                    && err.translation().norm() <= cfg.accurate.1)
                    as usize;
            }
            bar.inc(1);
        }
        bar.finish_and_clear();
    }
    Ok(AnchoringReport {
        map: map.map(|m| m.dir.display().to_string()),
        dataset: dataset.dir.display().to_string(),
        map_keyframes,
        session_keyframes: uploaded.len(),
        state: anchor.state,
        reason: anchor.reason,
        before_aligned: ate(&odometry, &drive_truth, true),
        after_map_frame: (anchored && map.is_some()).then(|| ate(&optimized, &drive_truth, false)),
        after_aligned: anchored.then(|| ate(&optimized, &drive_truth, true)),
        closures_inter_kept: count(true, true),
        closures_inter_rejected: count(true, false),
        closures_intra_kept: count(false, true),
        closures_intra_rejected: count(false, false),
        closures_false_kept: false_kept,
        closures_false_verified: false_verified,
        anchor_seconds,
        stages: *service
            .anchor_stats
            .last
            .lock()
            .unwrap_or_else(|e| e.into_inner()),
        keyframes_per_second: uploaded.len() as f64 / anchor_seconds.max(1e-9),
        held_out,
        held_out_accurate: accurate as f64 / held_out.max(1) as f64,
        config: cfg.clone(),
    })
}
