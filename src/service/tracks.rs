//! A map's tracks for a bird's-eye plot: every session's keyframe
//! positions, thinned evenly to a budget of points, from one pass over the
//! small placed records (never the scans). Keyframe ids follow each
//! session's stream order, so a track drawn in id order is the drive.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::store::{SessionRecord, Store};

/// A session's path for a bird's-eye plot: its keyframes' positions in
/// the map frame, in id order, thinned evenly when there are many.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Track {
    pub session: u64,
    pub complete: bool,
    /// Keyframes the session holds (before thinning).
    pub keyframes: usize,
    /// `[id, x, y, yaw]` a keyframe: metres and radians, map frame.
    pub points: Vec<[f64; 4]>,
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
    let mut by_session: BTreeMap<u64, Vec<[f64; 4]>> = BTreeMap::new();
    let mut bounds: Option<[f64; 4]> = None;
    for placed in store.placed(map_id)? {
        let pose = Pose::from_kitti(&placed.pose);
        let t = pose.translation();
        let b = bounds.get_or_insert([t.x, t.y, t.x, t.y]);
        *b = [b[0].min(t.x), b[1].min(t.y), b[2].max(t.x), b[3].max(t.y)];
        by_session.entry(placed.session).or_default().push([
            placed.id as f64,
            t.x,
            t.y,
            pose.yaw(),
        ]);
    }
    let mut all: Vec<(SessionRecord, Vec<[f64; 4]>)> = store
        .sessions(map_id)?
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
        tracks.push(Track {
            session: session.id,
            complete: session.complete,
            keyframes: points.len(),
            points: thin(points, stride),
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
