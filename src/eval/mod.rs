//! Evaluation: the paper's protocols, on any KITTI-layout sequence.
//!
//! - [`metrics`]: precision–recall, AP (both protocols), F1;
//! - [`place_recognition`]: the retrieval pipeline under LCDNet's protocols;
//! - [`registration`]: LCDNet's registration protocol;
//! - [`cross_session`]: the server's own path, one session's scans
//!   relocalized in a map made of another;
//! - [`anchoring`]: a drive in its own odometry frame anchored onto a map
//!   by the server's own code.

pub mod anchoring;
pub mod cross_session;
pub mod metrics;
pub mod place_recognition;
pub mod registration;

use crate::dataset::Dataset;
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::service::{MapService, ServiceConfig};

/// Each scan's true pose, in scan order (an error naming the folder when
/// it has no poses).
pub fn truth(ds: &Dataset) -> Result<Vec<Pose>> {
    let traj = ds.trajectory.as_ref().ok_or_else(|| {
        Error::InvalidArgument(format!(
            "{}: no poses, so no ground truth",
            ds.dir.display()
        ))
    })?;
    Ok(ds.scans.iter().map(|(i, _)| traj.poses[*i]).collect())
}

/// The service the server runs, over a throwaway store (removed with the
/// folder it comes with), with `model` if given and no disk reserve.
pub fn throwaway_service(model: Option<String>) -> Result<(tempfile::TempDir, MapService)> {
    let store = tempfile::Builder::new()
        .prefix("placemap-eval-")
        .tempdir()
        .map_err(|e| Error::io(&std::env::temp_dir(), e))?;
    let service = MapService::open_with(
        store.path(),
        &ServiceConfig {
            min_free_mib: 0,
            model,
            ..Default::default()
        },
    )?;
    Ok((store, service))
}

/// Uploads every scan of `ds` with its pose of `poses` (one a scan) into
/// `session` of the map `map`, in `frame`, and completes it: the keyframe
/// ids, in scan order. The progress bar says `what`.
pub fn upload_session(
    service: &MapService,
    map: &str,
    ds: &Dataset,
    poses: &[Pose],
    frame: crate::store::Frame,
    (what, progress): (&str, bool),
) -> Result<(u64, Vec<u64>)> {
    let session = service.start_session_in(map, &ds.dir.display().to_string(), frame)?;
    let bar = crate::report::progress_bar(ds.len() as u64, progress);
    bar.set_message(what.to_string());
    let mut ids = Vec::with_capacity(ds.len());
    for (k, &pose) in poses.iter().enumerate() {
        let frame = ds.load(k)?;
        let time = frame.time.unwrap_or(k as f64);
        ids.push(
            service
                .add_keyframe(map, session.id, &frame.cloud, pose, time)?
                .id,
        );
        bar.inc(1);
    }
    bar.finish_and_clear();
    service.complete_session(map, session.id)?;
    Ok((session.id, ids))
}
