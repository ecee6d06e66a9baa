//! A map's tracks for a bird's-eye plot: every session's keyframe
//! positions, thinned evenly to a budget of points, from one pass over the
//! small placed records (never the scans). Keyframe ids follow each
//! session's stream order, so a track drawn in id order is the drive.

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;

use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::store::{AnchorState, SessionRecord, Store};

/// A session's path for a bird's-eye plot: its keyframes' positions in
/// the map frame, in id order, thinned evenly when there are many.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Track {
    pub session: u64,
    pub complete: bool,
    /// Keyframes the session holds (before thinning).
    pub keyframes: usize,
    /// `[id, x, y, yaw]` a keyframe: metres and radians, map frame. Empty
    /// for an odometry session not anchored (yet): its poses are not in
    /// the map frame.
    pub points: Vec<[f64; 4]>,
    /// `map` or `odometry`.
    pub frame: crate::store::Frame,
    /// An anchored odometry session's uploaded track, moved by its
    /// `map_from_session` so that it lies beside the optimized one (the
    /// drift shows as the gap): `[id, x, y, yaw]`, thinned the same way.
    pub odometry: Vec<[f64; 4]>,
    /// Its kept loop closures, `[x1, y1, x2, y2]` from the session's
    /// keyframe to the one it closed on, every `stride`-th.
    pub closures: Vec<[f64; 4]>,
}

/// A map's tracks and their extent, for the dashboard.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MapTracks {
    pub map: String,
    pub tracks: Vec<Track>,
    /// `[min x, min y, max x, max y]` over every keyframe (not only those drawn).
    pub bounds: Option<[f64; 4]>,
    /// Every how many keyframes a track keeps (1: all), besides its last.
    pub stride: usize,
    /// Set when later sessions were left out to keep within `max_points`.
    pub truncated: bool,
}

/// Points a track of `n` keeps at `stride`: every stride-th, and the last.
fn thinned_len(n: usize, stride: usize) -> usize {
    if n == 0 {
        0
    } else {
        n.div_ceil(stride) + usize::from(!(n - 1).is_multiple_of(stride))
    }
}

/// Every `stride`-th point and the last, so that a thinned path still
/// reaches its end.
fn thin(points: Vec<[f64; 4]>, stride: usize) -> Vec<[f64; 4]> {
    let last = points.len().checked_sub(1);
    points
        .into_iter()
        .enumerate()
        .filter(|(i, _)| i % stride == 0 || Some(*i) == last)
        .map(|(_, p)| p)
        .collect()
}

/// The most points a tracks answer carries unless asked otherwise.
pub const TRACK_POINTS: usize = 5000;
/// The most it ever carries.
pub const MAX_TRACK_POINTS: usize = 100_000;

/// Every session's keyframe positions, at most `max_points` in all:
/// one pass over the small placed records, never the scans.
pub fn tracks(
    store: &dyn Store,
    map_id: u64,
    map: &str,
    max_points: Option<usize>,
) -> Result<MapTracks> {
    let max_points = max_points.unwrap_or(TRACK_POINTS);
    if max_points == 0 || max_points > MAX_TRACK_POINTS {
        return Err(Error::InvalidArgument(format!(
            "max_points = {max_points}: 1 to {MAX_TRACK_POINTS}"
        )));
    }
    let sessions = store.sessions(map_id)?;
    // sessions whose poses are in the map frame (an odometry session's,
    // once anchored), and each anchored one's session → map transform
    let in_map: std::collections::HashSet<u64> = sessions
        .iter()
        .filter(|s| {
            s.anchor
                .as_ref()
                .is_none_or(|a| a.state == AnchorState::Anchored)
        })
        .map(|s| s.id)
        .collect();
    let moved: HashMap<u64, Pose> = sessions
        .iter()
        .filter_map(|s| {
            let a = s.anchor.as_ref()?;
            (a.state == AnchorState::Anchored).then_some(())?;
            Some((s.id, Pose::from_kitti(&a.map_from_session?)))
        })
        .collect();
    let mut by_session: BTreeMap<u64, Vec<[f64; 4]>> = BTreeMap::new();
    let mut odometry: BTreeMap<u64, Vec<[f64; 4]>> = BTreeMap::new();
    let mut at: HashMap<u64, (f64, f64)> = HashMap::new();
    let mut bounds: Option<[f64; 4]> = None;
    let point = |id: u64, p: &Pose| [id as f64, p.translation().x, p.translation().y, p.yaw()];
    for placed in store.placed(map_id)? {
        if !in_map.contains(&placed.session) {
            continue;
        }
        let pose = Pose::from_kitti(&placed.pose);
        let t = pose.translation();
        let b = bounds.get_or_insert([t.x, t.y, t.x, t.y]);
        *b = [b[0].min(t.x), b[1].min(t.y), b[2].max(t.x), b[3].max(t.y)];
        at.insert(placed.id, (t.x, t.y));
        by_session
            .entry(placed.session)
            .or_default()
            .push(point(placed.id, &pose));
        if let (Some(m), Some(o)) = (moved.get(&placed.session), placed.odometry) {
            let raw = *m * Pose::from_kitti(&o);
            odometry
                .entry(placed.session)
                .or_default()
                .push(point(placed.id, &raw));
        }
    }
    let mut all: Vec<(SessionRecord, Vec<[f64; 4]>)> = sessions
        .into_iter()
        .map(|session| {
            let mut points = by_session.remove(&session.id).unwrap_or_default();
            points.sort_by(|a, b| a[0].total_cmp(&b[0]));
            (session, points)
        })
        .collect();
    // one stride for all, so that every session keeps its share: the
    // least that fits, counting the ends each track keeps
    let total: usize = all.iter().map(|(_, p)| p.len()).sum();
    let longest = all.iter().map(|(_, p)| p.len()).max().unwrap_or(1);
    let drawn =
        |stride: usize| -> usize { all.iter().map(|(_, p)| thinned_len(p.len(), stride)).sum() };
    let mut stride = total.div_ceil(max_points).max(1);
    while stride < longest && drawn(stride) > max_points {
        stride += 1;
    }
    let mut tracks = Vec::new();
    let mut budget = max_points;
    let mut truncated = false;
    for (session, points) in all.drain(..) {
        let n = thinned_len(points.len(), stride);
        if n > budget {
            // more sessions than the budget has room for
            truncated = true;
            break;
        }
        budget -= n;
        let mut raw = odometry.remove(&session.id).unwrap_or_default();
        raw.sort_by(|a, b| a[0].total_cmp(&b[0]));
        let closures = if moved.contains_key(&session.id) {
            let kept: Vec<[f64; 4]> = (store.loop_closures(map_id, session.id)?.0.iter())
                .filter(|c| c.kept)
                .filter_map(|c| {
                    let (a, b) = (at.get(&c.from)?, at.get(&c.to)?);
                    Some([a.0, a.1, b.0, b.1])
                })
                .collect();
            kept.into_iter().step_by(stride).collect()
        } else {
            Vec::new()
        };
        tracks.push(Track {
            session: session.id,
            complete: session.complete,
            keyframes: session.keyframes as usize,
            points: thin(points, stride),
            frame: session.frame(),
            odometry: thin(raw, stride),
            closures,
        });
    }
    Ok(MapTracks {
        map: map.to_string(),
        tracks,
        bounds,
        stride,
        truncated,
    })
}
