//! What the service answers: the API's schema, apart from what the store
//! holds. A record may grow a field the API should not show (or the API
//! one the store does not keep) without the other changing; REST's
//! OpenAPI document and gRPC's messages are made from these.

use serde::Serialize;

use crate::descriptor::CoarsePose;
use crate::error::{Error, Result};
use crate::store::{
    AnchorRecord, AnchorState, Frame, LoopClosureRecord, QueryLogEntry, SessionRecord,
};

use super::params::MapParams;

/// A page unless a listing asks for another size.
pub const DEFAULT_PAGE: usize = 100;

/// Largest page a listing returns.
pub const MAX_PAGE: usize = 1000;

/// A place a query found: one keyframe of the map, a candidate for the
/// relocalizer.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Candidate {
    pub keyframe: u64,
    pub session: u64,
    /// The score the candidates are ranked by, lower is closer: the
    /// descriptor's distance in [0, 1] (RING: (1 − the best normalised
    /// correlation) / 2; Scan Context: 1 − the mean column cosine; NetVLAD:
    /// (1 − cos) / 2), plus for RING its verification (0.02 a metre of
    /// coarse translation), which can take it past 1.
    pub score: f64,
    /// The keyframe's LiDAR pose in the map frame (KITTI's 12 numbers).
    pub pose: [f64; 12],
    /// Where the query's sensor sits in the keyframe's frame, coarsely:
    /// the yaw (radians, query frame → keyframe frame), and x/y (m) where
    /// the descriptor gives them (RING; null for Scan Context). None for
    /// NetVLAD. The relocalizer starts from it.
    pub coarse_pose: Option<CoarsePose>,
}

/// A query's answer: the top-k places, what saw the scan, and where the
/// server's time went.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct QueryAnswer {
    pub candidates: Vec<Candidate>,
    /// What saw the scan: the sensor `?sensor=` named, or what the server
    /// inferred from the scan.
    pub sensor: SensorSeen,
    pub timings_ms: QueryTimingsMs,
}

/// A query's stages on the server, from the parsed scan to the answer.
/// Relocalize's `retrieval_ms` is these stages together. The index's
/// reads are apart because they are what a map too large for the page
/// cache pays: at a million keyframes the exact descriptors of a query's
/// best candidates mostly come from the disk.
#[derive(Debug, Clone, Serialize, Default, utoipa::ToSchema)]
pub struct QueryTimingsMs {
    /// P_G beside the sensor inference (they run side by side).
    pub ground_ms: f64,
    /// The global descriptor.
    pub describe_ms: f64,
    /// The index search: the key pass, the codes' ranking, the exact
    /// descriptors' re-rank and the verifications, the reads included.
    pub index_ms: f64,
    /// Of `index_ms`, reading the best candidates' exact descriptors
    /// from the store.
    pub read_ms: f64,
    pub total_ms: f64,
}

/// A relocalization answer: the query scan's pose in the map frame.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Relocalized {
    pub pose: [f64; 12],
    pub confidence: f64,
    pub keyframe: u64,
    /// The other candidates, best first, as (keyframe, pose, confidence).
    pub alternatives: Vec<Alternative>,
    pub timings_ms: TimingsMs,
    /// What saw the scan: the sensor the request named, or what the
    /// server inferred from the scan.
    pub sensor: SensorSeen,
}

/// What saw a query's scan, and how the server treated it.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct SensorSeen {
    /// The request's sensor, or the preset nearest to what the scan shows
    /// (`hdl64`, `os1-128`, `os1-32`, `vlp16`, `at128`): its ground model
    /// estimated P_G.
    pub sensor: crate::sensor::SensorPreset,
    /// True when the request named no sensor and the server inferred it.
    pub inferred: bool,
    /// Beams the scan shows (its ring field, or the order of its points;
    /// 0 when neither tells).
    pub beams: usize,
    /// Degrees of azimuth with returns, in 5° bins.
    pub horizontal_fov_deg: f32,
    /// The direction the view is centred on (degrees, from +x towards +y).
    pub azimuth_centre_deg: f32,
    /// The elevations its points lie between (degrees, top and bottom).
    pub vertical_fov_deg: [f32; 2],
    /// True when retrieval compared only the azimuths the scan saw (a
    /// view short of a full turn).
    pub partial: bool,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Alternative {
    pub keyframe: u64,
    pub pose: [f64; 12],
    pub confidence: f64,
}

#[derive(Debug, Clone, Serialize, Default, utoipa::ToSchema)]
pub struct TimingsMs {
    /// P_G, the global descriptor and the index search.
    pub retrieval_ms: f64,
    /// Reading the candidates' keyframes from the store.
    pub load_ms: f64,
    pub prepare_ms: f64,
    pub uot_ms: f64,
    pub pose_ms: f64,
    pub icp_ms: f64,
    /// Time spent waiting in the batcher before the batch ran.
    pub queue_ms: f64,
    /// Requests that shared this one's batched UOT call (1 alone): those of
    /// its batch with the same solver (map parameters and model).
    pub batch_size: usize,
    pub total_ms: f64,
}

/// A keyframe as listings and `GetKeyframe` show it (no bulk arrays).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct KeyframeSummary {
    pub id: u64,
    pub session: u64,
    pub pose: [f64; 12],
    pub time: f64,
    pub keypoints: usize,
    pub cloud_points: usize,
    pub feature_dim: u32,
    /// The global descriptor's invariant key, which the index searches by
    /// (Scan Context's ring key, or RING's per-frequency means).
    pub ring_key: Vec<f32>,
    pub mean_ground_probability: f64,
    /// A fingerprint of the stored bytes: the one written with them, or
    /// with `verify=true` the one of the bytes as they are read now.
    pub digest: String,
    /// With `verify=true`: whether the bytes read now still have the
    /// digest written with them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub verified: Option<bool>,
    /// In the place index (its session is complete).
    pub indexed: bool,
}

/// A keyframe just stored: its id, and its stored bytes' digest (what the
/// keyframe listings and `GetKeyframe` will say of it).
#[derive(Debug, Clone)]
pub struct KeyframeAdded {
    pub id: u64,
    pub digest: String,
}

/// An upload stream's end: its session, completed, and the keyframe ids
/// it took, in stream order.
#[derive(Debug, Clone)]
pub struct UploadSummary {
    pub map: String,
    pub session: Session,
    pub keyframes: Vec<u64>,
    pub seconds: f64,
}

/// A keyframe in a session listing.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct KeyframeEntry {
    pub id: u64,
    pub time: f64,
    /// As [`KeyframeSummary::digest`].
    pub digest: String,
    /// As [`KeyframeSummary::verified`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub verified: Option<bool>,
    pub indexed: bool,
    /// The map-frame pose, KITTI's 12 numbers: the optimized one for an
    /// anchored odometry session; null before it is anchored.
    pub pose: Option<[f64; 12]>,
    /// The pose as uploaded, for odometry sessions only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub odometry_pose: Option<[f64; 12]>,
}

/// A map and its size.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MapSummary {
    pub name: String,
    pub sensor: String,
    pub created: f64,
    pub indexed_keyframes: usize,
    /// What its keyframes are made with.
    #[schema(value_type = Object)]
    pub params: MapParams,
}

/// One upload into a map.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Session {
    pub id: u64,
    pub map: u64,
    /// Who sent it (a client name, a dataset path).
    pub source: String,
    /// Unix seconds at creation.
    pub created: f64,
    /// Keyframes acknowledged (durable).
    pub keyframes: u64,
    /// Set when the upload said it was done. Keyframes of an incomplete
    /// session are stored but not indexed.
    pub complete: bool,
    /// The frame its poses were uploaded in.
    pub frame: Frame,
    /// An odometry session's anchoring; null for a map-frame session.
    pub anchor: Option<Anchor>,
}

/// Where an odometry session's anchoring stands.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Anchor {
    pub state: AnchorState,
    /// Closures kept: to the map, to the session's own keyframes, and both.
    pub loop_closures: u32,
    pub inter_session: u32,
    pub intra_session: u32,
    /// The session frame in the map frame (KITTI's 12 numbers: the rigid
    /// fit of its odometry onto its optimized poses), once anchored.
    pub map_from_session: Option<[f64; 12]>,
    /// Why it is unanchored or failed.
    pub reason: Option<String>,
    /// The last run's duration.
    pub seconds: f64,
    /// Runs started.
    pub runs: u32,
}

impl From<AnchorRecord> for Anchor {
    fn from(a: AnchorRecord) -> Anchor {
        Anchor {
            state: a.state,
            loop_closures: a.inter_session + a.intra_session,
            inter_session: a.inter_session,
            intra_session: a.intra_session,
            map_from_session: a.map_from_session,
            reason: a.reason,
            seconds: a.seconds,
            runs: a.runs,
        }
    }
}

impl From<SessionRecord> for Session {
    fn from(s: SessionRecord) -> Session {
        Session {
            id: s.id,
            map: s.map,
            frame: s.frame(),
            source: s.source,
            created: s.created,
            keyframes: s.keyframes,
            complete: s.complete,
            anchor: s.anchor.map(Anchor::from),
        }
    }
}

/// One loop closure an anchoring found.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct LoopClosure {
    /// The session's keyframe, and the keyframe it was registered onto.
    pub from: u64,
    pub to: u64,
    /// `inter` (to the map) or `intra` (the session's own loop).
    pub kind: String,
    /// `from`'s frame → `to`'s frame, KITTI's 12 numbers.
    pub relative: [f64; 12],
    pub confidence: f64,
    /// Whether the consensus and the pose graph kept it.
    pub kept: bool,
}

impl From<LoopClosureRecord> for LoopClosure {
    fn from(c: LoopClosureRecord) -> LoopClosure {
        LoopClosure {
            from: c.from,
            to: c.to,
            kind: if c.inter_session { "inter" } else { "intra" }.into(),
            relative: c.relative,
            confidence: c.confidence,
            kept: c.kept,
        }
    }
}

/// One query, for the dashboard's history.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct QueryRecord {
    pub seq: u64,
    /// Unix seconds.
    pub time: f64,
    pub map: String,
    /// `query` or `relocalize`.
    pub kind: String,
    pub k: u32,
    /// The best keyframe and its score or confidence, if any.
    pub best: Option<(u64, f64)>,
    pub ms: f64,
    /// A relocalization's answer: the scan's pose in the map frame (KITTI's
    /// 12 numbers), for the dashboard to draw.
    pub pose: Option<[f64; 12]>,
}

impl From<QueryLogEntry> for QueryRecord {
    fn from(q: QueryLogEntry) -> QueryRecord {
        QueryRecord {
            seq: q.seq,
            time: q.time,
            map: q.map,
            kind: q.kind,
            k: q.k,
            best: q.best,
            ms: q.ms,
            pose: q.pose,
        }
    }
}

/// How much of a listing to return, and after what: every listing's
/// options, defaults here rather than in each transport.
#[derive(Debug, Clone, Default)]
pub struct Paging {
    /// Items a page (1 to [`MAX_PAGE`]; [`DEFAULT_PAGE`] when None).
    pub limit: Option<usize>,
    /// The previous page's `next_cursor`.
    pub cursor: Option<String>,
}

impl Paging {
    pub fn new(limit: Option<usize>, cursor: Option<&str>) -> Paging {
        Paging {
            limit,
            cursor: cursor.map(str::to_string),
        }
    }

    /// The page size, checked.
    pub fn limit(&self) -> Result<usize> {
        match self.limit.unwrap_or(DEFAULT_PAGE) {
            l @ 1..=MAX_PAGE => Ok(l),
            l => Err(Error::InvalidArgument(format!(
                "limit = {l}: 1 to {MAX_PAGE}"
            ))),
        }
    }

    /// The cursor as the number it is for id-keyed listings.
    pub fn cursor_id(&self) -> Result<Option<u64>> {
        self.cursor
            .as_deref()
            .map(|c| {
                c.parse::<u64>()
                    .map_err(|_| Error::InvalidArgument(format!("cursor {c:?}")))
            })
            .transpose()
    }
}

/// A page of a listing and the cursor of the next (none at the end).
#[derive(Debug, Clone, Serialize)]
pub struct Page<T> {
    pub items: Vec<T>,
    pub next_cursor: Option<String>,
}

impl<T> Page<T> {
    /// The one way a listing is cut: `after` holds the items past the
    /// cursor, in listing order; the page takes `limit` of them, and the
    /// next cursor is the last one's `key` when any are left.
    pub fn cut(
        after: impl IntoIterator<Item = T>,
        limit: usize,
        key: impl Fn(&T) -> String,
    ) -> Page<T> {
        let mut items: Vec<T> = after.into_iter().take(limit + 1).collect();
        let next_cursor = if items.len() > limit {
            items.truncate(limit);
            items.last().map(key)
        } else {
            None
        };
        Page { items, next_cursor }
    }

    pub fn map<U>(self, f: impl FnMut(T) -> U) -> Page<U> {
        Page {
            items: self.items.into_iter().map(f).collect(),
            next_cursor: self.next_cursor,
        }
    }

    /// The page with each item made by a fallible `f`.
    pub fn try_map<U>(self, f: impl FnMut(T) -> Result<U>) -> Result<Page<U>> {
        Ok(Page {
            items: self.items.into_iter().map(f).collect::<Result<_>>()?,
            next_cursor: self.next_cursor,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pages_cut_after_the_cursor_and_end_without_one() {
        let p = Page::cut(1..=5, 2, |i| i.to_string());
        assert_eq!((p.items, p.next_cursor.as_deref()), (vec![1, 2], Some("2")));
        let p = Page::cut(4..=5, 2, |i| i.to_string());
        assert_eq!((p.items, p.next_cursor), (vec![4, 5], None));
        assert!(Paging::new(Some(0), None).limit().is_err());
        assert!(Paging::new(Some(MAX_PAGE + 1), None).limit().is_err());
        assert_eq!(Paging::default().limit().unwrap(), DEFAULT_PAGE);
        assert!(Paging::new(None, Some("x")).cursor_id().is_err());
    }
}
