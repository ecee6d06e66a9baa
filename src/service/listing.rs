//! What dashboards and operators read: maps, sessions, keyframes (with
//! their digests, verified against the bytes on request), tracks, the
//! query log, and the store's health. Nothing here prepares a scan, so
//! none of it needs the map's model.

use crate::error::{Error, Result};
use crate::store::{AnchorState, LoopClosureRecord, PlacedRecord, SessionRecord, StoreHealth};

use super::entry::{read, read_index};
use super::places::MapIndex;
use super::tracks::{self, MapTracks};
use super::{
    KeyframeEntry, KeyframeSummary, LoopClosure, MapService, MapSummary, Page, Paging, QueryRecord,
    Session,
};

impl MapService {
    pub fn maps(&self) -> Vec<MapSummary> {
        let mut v: Vec<MapSummary> = read(&self.maps).values().map(|m| m.summary()).collect();
        v.sort_by(|a, b| a.name.cmp(&b.name));
        v
    }

    pub fn map(&self, name: &str) -> Result<MapSummary> {
        let entry = self.entry(name)?;
        Ok(entry.summary())
    }

    /// A page of maps by name, after `cursor` (a name).
    pub fn maps_page(&self, paging: &Paging) -> Result<Page<MapSummary>> {
        let limit = paging.limit()?;
        let after = paging.cursor.as_deref();
        let maps = self.maps();
        let rest = maps
            .into_iter()
            .filter(|m| after.is_none_or(|c| m.name.as_str() > c));
        Ok(Page::cut(rest, limit, |m| m.name.clone()))
    }

    /// A page of a map's sessions by id, after `cursor` (an id).
    pub fn sessions_page(&self, map: &str, paging: &Paging) -> Result<Page<Session>> {
        let (limit, after) = (paging.limit()?, paging.cursor_id()?);
        let sessions = self.store.sessions(self.entry(map)?.record.id)?;
        let rest = sessions
            .into_iter()
            .filter(|s| after.is_none_or(|a| s.id > a))
            .map(Session::from);
        Ok(Page::cut(rest, limit, |s| s.id.to_string()))
    }

    /// One keyframe, without its bulk arrays; its payload is read once.
    pub fn keyframe(&self, map: &str, id: u64) -> Result<KeyframeSummary> {
        self.keyframe_with(map, id, false)
    }

    /// As [`MapService::keyframe`]; with `verify`, its digest is hashed
    /// from the bytes as they are read now, and `verified` says whether
    /// they still have the digest written with them. Needs no model: it
    /// reads stored fields only.
    pub fn keyframe_with(&self, map: &str, id: u64, verify: bool) -> Result<KeyframeSummary> {
        let entry = self.entry(map)?;
        let map_id = entry.record.id;
        let placed = self.store.placed_one(map_id, id)?;
        let (kf, now) = if verify {
            let bytes = self.store.keyframe_bytes(map_id, id)?;
            let d = crate::digest::digest(&bytes);
            match crate::store::decode_keyframe(&bytes) {
                Ok(kf) => (kf, Some(d)),
                // damaged past decoding (the compact encoding's zstd
                // frames notice what f32s did not): what verify is asked
                // for, so the answer is `verified: false`, with what the
                // placed record knows and no arrays
                Err(e) if placed.digest.as_deref() != Some(d.as_str()) => {
                    tracing::warn!(map_id, id, error = %e, "a keyframe's payload does not decode");
                    (unreadable(map_id, &placed), Some(d))
                }
                Err(e) => return Err(e),
            }
        } else {
            (self.store.keyframe(map_id, id)?, None)
        };
        let (digest, verified) = self.digest_of(map_id, id, placed.digest, now)?;
        let pg = &kf.ground_prob;
        Ok(KeyframeSummary {
            id: kf.id,
            session: kf.session,
            pose: kf.pose,
            time: kf.time,
            keypoints: kf.keypoints.len(),
            cloud_points: kf.cloud.len(),
            feature_dim: kf.dim,
            ring_key: MapIndex::key_of(&entry.params, &kf),
            mean_ground_probability: pg.iter().map(|&v| v as f64).sum::<f64>()
                / pg.len().max(1) as f64,
            digest,
            verified,
            indexed: read_index(&entry.index).contains(id),
        })
    }

    /// The digest to show and, when `now` is the bytes' digest as read
    /// now, whether it is the one stored with them. A keyframe written
    /// before digests were stored (and not migrated: its payload was
    /// missing then) is hashed from its bytes.
    fn digest_of(
        &self,
        map_id: u64,
        id: u64,
        stored: Option<String>,
        now: Option<String>,
    ) -> Result<(String, Option<bool>)> {
        Ok(match (stored, now) {
            (Some(s), Some(n)) => {
                let same = s == n;
                (n, Some(same))
            }
            (Some(s), None) => (s, None),
            // nothing was written to compare against
            (None, Some(n)) => (n, None),
            (None, None) => (self.store.keyframe_digest(map_id, id)?, None),
        })
    }

    /// A page of a session's keyframes in their stream order, after
    /// `cursor` (an id): their times and stored digests from the small
    /// placed records, the payloads read only with `verify`.
    pub fn session_keyframes(
        &self,
        map: &str,
        session: u64,
        paging: &Paging,
        verify: bool,
    ) -> Result<Page<KeyframeEntry>> {
        let (limit, after) = (paging.limit()?, paging.cursor_id()?);
        let entry = self.entry(map)?;
        let map_id = entry.record.id;
        let s = self.store.session(map_id, session)?;
        let in_map_frame = s
            .anchor
            .as_ref()
            .is_none_or(|a| a.state == AnchorState::Anchored);
        let ids = self.store.session_keyframes(map_id, session)?;
        let rest = ids.into_iter().filter(|&id| after.is_none_or(|a| id > a));
        Page::cut(rest, limit, |id| id.to_string()).try_map(|id| {
            let kf = self.store.placed_one(map_id, id)?;
            let now = if verify {
                Some(self.store.keyframe_digest(map_id, id)?)
            } else {
                None
            };
            let (digest, verified) = self.digest_of(map_id, id, kf.digest, now)?;
            Ok(KeyframeEntry {
                id,
                time: kf.time,
                digest,
                verified,
                indexed: read_index(&entry.index).contains(id),
                pose: in_map_frame.then_some(kf.pose),
                odometry_pose: kf.odometry,
            })
        })
    }

    /// One session, with its frame and anchoring.
    pub fn session(&self, map: &str, session: u64) -> Result<SessionRecord> {
        self.store.session(self.entry(map)?.record.id, session)
    }

    /// A session's placed keyframes (poses, odometry poses, times), in
    /// order: what evaluation reads back after anchoring.
    pub fn session_placed(&self, map: &str, session: u64) -> Result<Vec<PlacedRecord>> {
        let id = self.entry(map)?.record.id;
        self.store.session(id, session)?;
        self.store.session_placed(id, session)
    }

    /// A page of the loop closures anchoring found, of one session or of
    /// every session of the map, ordered by (session, from, to), after
    /// `cursor` (`SESSION:FROM:TO` of the last item).
    pub fn loop_closures(
        &self,
        map: &str,
        session: Option<u64>,
        paging: &Paging,
    ) -> Result<Page<LoopClosure>> {
        let limit = paging.limit()?;
        let id = self.entry(map)?.record.id;
        let sessions: Vec<u64> = match session {
            Some(s) => vec![self.store.session(id, s)?.id],
            None => (self.store.sessions(id)?.into_iter())
                .filter(|s| s.anchor.is_some())
                .map(|s| s.id)
                .collect(),
        };
        let after = match paging.cursor.as_deref() {
            None => None,
            Some(c) => Some(parse_closure_cursor(c)?),
        };
        let mut all: Vec<(u64, LoopClosureRecord)> = Vec::new();
        for s in sessions {
            if after.is_some_and(|(a, _, _)| s < a) {
                continue;
            }
            let mut cs = self.store.loop_closures(id, s)?.0;
            cs.sort_by_key(|c| (c.from, c.to));
            all.extend(cs.into_iter().map(|c| (s, c)));
        }
        let rest = all
            .into_iter()
            .filter(|(s, c)| after.is_none_or(|a| (*s, c.from, c.to) > a));
        Ok(
            Page::cut(rest, limit, |(s, c)| format!("{s}:{}:{}", c.from, c.to))
                .map(|(_, c)| LoopClosure::from(c)),
        )
    }

    /// Every session's keyframe positions, at most `max_points` in all
    /// ([`TRACK_POINTS`] when none).
    pub fn tracks(&self, map: &str, max_points: Option<usize>) -> Result<MapTracks> {
        let id = self.entry(map)?.record.id;
        tracks::tracks(self.store.as_ref(), id, map, max_points)
    }

    /// The store's disk: free bytes, the reserve, and whether writes go
    /// (None for a database, whose disk is not ours to watch).
    pub fn space(&self) -> Option<crate::store::space::SpaceState> {
        self.store.space()
    }

    /// The store's backend, reachability, pool and cache.
    pub fn store_health(&self) -> StoreHealth {
        self.store.health()
    }

    /// Indexed keyframes over all maps, and maps.
    pub fn sizes(&self) -> (usize, usize) {
        let maps = read(&self.maps);
        let indexed = maps.values().map(|m| m.indexed()).sum();
        (indexed, maps.len())
    }

    pub fn sessions(&self, map: &str) -> Result<Vec<SessionRecord>> {
        self.store.sessions(self.entry(map)?.record.id)
    }

    /// The dashboard's query history, newest first, before cursor (a
    /// `seq`).
    pub fn queries(&self, paging: &Paging) -> Result<Page<QueryRecord>> {
        let (limit, before) = (paging.limit()?, paging.cursor_id()?);
        let items = self.store.queries(before, limit + 1)?;
        Ok(Page::cut(items, limit, |q| q.seq.to_string()).map(QueryRecord::from))
    }
}

/// A loop-closure listing's cursor: `SESSION:FROM:TO`.
fn parse_closure_cursor(c: &str) -> Result<(u64, u64, u64)> {
    let bad = || Error::InvalidArgument(format!("cursor {c:?}: not one this listing gave"));
    let mut parts = c.split(':').map(|p| p.parse::<u64>().map_err(|_| bad()));
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(a), Some(b), Some(d), None) => Ok((a?, b?, d?)),
        _ => Err(bad()),
    }
}

/// A keyframe whose payload does not decode, as far as its placed record
/// tells: its place and descriptors, no keypoints, features or cloud.
fn unreadable(map: u64, p: &PlacedRecord) -> crate::store::records::KeyframeRecord {
    crate::store::records::KeyframeRecord {
        id: p.id,
        map,
        session: p.session,
        pose: p.pose,
        time: p.time,
        descriptor: p.descriptor.clone(),
        keypoints: Vec::new(),
        features: Vec::new(),
        dim: 0,
        ground_prob: Vec::new(),
        cloud: Vec::new(),
        normals: Vec::new(),
        global: p.global.clone(),
        ring: p.ring.clone(),
        index_code: p.code.clone(),
    }
}
