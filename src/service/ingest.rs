//! Ingest: a session opened on a map, keyframes added to it (each through
//! the front half, then stored durably), and its completion, which puts
//! them in the map's index.
//!
//! Both transports drive the same steps. REST takes one a request
//! ([`MapService::start_session`], [`MapService::add_keyframe_scan`],
//! [`MapService::complete_session`]); a gRPC stream is an [`Upload`],
//! run by [`crate::server::App::upload`], which adds only what is the
//! server's (permits, how many keyframes prepare at once) and no longer
//! lives in the transport. The order rule lives here: a keyframe's id is taken when it arrives, in stream
//! order, however long it then takes to prepare, so that tracks and
//! listings go in id order and an upload's 3rd scan never lands after
//! its 4th.

use std::sync::Arc;
use std::time::Instant;

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::store::{Frame, KeyframeMeta, SessionRecord};

use super::scan::{Need, ScanBytes};
use super::{KeyframeAdded, MapService, UploadSummary};

/// An id for a keyframe, taken before its work starts (see the module
/// doc).
#[derive(Debug)]
pub struct KeyframeSlot(u64);

impl KeyframeSlot {
    pub fn id(&self) -> u64 {
        self.0
    }
}

impl MapService {
    pub fn start_session(&self, map: &str, source: &str) -> Result<SessionRecord> {
        self.start_session_in(map, source, Frame::Map)
    }

    /// A new session whose poses come in `frame`: the map's, or the
    /// drive's own odometry (anchored when it completes).
    pub fn start_session_in(&self, map: &str, source: &str, frame: Frame) -> Result<SessionRecord> {
        let id = self.entry(map)?.record.id;
        let n = self.store.sessions(id)?.len();
        if n >= self.max_sessions {
            return Err(Error::Exhausted(format!(
                "map {map:?} has {n} sessions, the most allowed (service.max_sessions)"
            )));
        }
        self.store.create_session(id, source, frame)
    }

    /// The next keyframe id, in the order asked for.
    pub fn reserve_keyframe(&self) -> Result<KeyframeSlot> {
        Ok(KeyframeSlot(self.store.next_id()?))
    }

    /// Adds a scan with its LiDAR pose in the map frame to an open session;
    /// returns the keyframe id once it is durable.
    pub fn add_keyframe(
        &self,
        map: &str,
        session: u64,
        cloud: &PointCloud,
        pose: Pose,
        time: f64,
    ) -> Result<KeyframeAdded> {
        let slot = self.reserve_keyframe()?;
        self.add_keyframe_in(slot, map, session, cloud, pose, time)
    }

    /// As [`MapService::add_keyframe`], from a scan's bytes (REST's
    /// keyframe call).
    pub fn add_keyframe_scan(
        &self,
        map: &str,
        session: u64,
        scan: &ScanBytes,
        pose: Pose,
        time: f64,
    ) -> Result<KeyframeAdded> {
        let slot = self.reserve_keyframe()?;
        self.add_scan_in(slot, map, session, scan, pose, time)
    }

    /// A scan's bytes read, then added under `slot`.
    fn add_scan_in(
        &self,
        slot: KeyframeSlot,
        map: &str,
        session: u64,
        scan: &ScanBytes,
        pose: Pose,
        time: f64,
    ) -> Result<KeyframeAdded> {
        let cloud = self.read_scan(scan.format, &scan.bytes)?;
        self.add_keyframe_in(slot, map, session, &cloud, pose, time)
    }

    /// As [`MapService::add_keyframe`], under an id reserved in stream order.
    pub fn add_keyframe_in(
        &self,
        slot: KeyframeSlot,
        map: &str,
        session: u64,
        cloud: &PointCloud,
        pose: Pose,
        time: f64,
    ) -> Result<KeyframeAdded> {
        let setup = self.setup(map)?;
        let sensor = crate::sensor::SensorPreset::named(setup.sensor()).ok();
        let described = self.describe(&setup, self.check(cloud)?, Need::Keyframe, sensor)?;
        let (Some(descriptor), Some(prepared)) = (described.handcrafted, described.prepared) else {
            return Err(Error::Internal("a keyframe described in part".into()));
        };
        let meta = KeyframeMeta {
            id: slot.0,
            map: setup.map_id(),
            session,
            pose,
            time,
        };
        let global = described.learned.unwrap_or_default();
        let mut kf = prepared.to_keyframe(meta, descriptor.stored(), global);
        kf.index_code = setup.index_code(&kf);
        let (_, digest) = self.store.add_keyframe(&kf)?;
        Ok(KeyframeAdded { id: kf.id, digest })
    }

    /// Completes a session: its keyframes enter the map's index. The
    /// session is marked in the store's transaction (a racing add either
    /// lands before it, counted and indexed, or is refused); the inserts
    /// hold the map's own lock briefly.
    ///
    /// An odometry session's increments are checked first (a broken pose
    /// file is refused, naming the keyframe); it is then left `pending`
    /// for the anchoring worker, which indexes it once anchored.
    pub fn complete_session(&self, map: &str, session: u64) -> Result<SessionRecord> {
        let entry = self.entry(map)?;
        let before = self.store.session(entry.record.id, session)?;
        super::anchor::check_upload(self.store.as_ref(), entry.record.id, &before, &self.anchor)?;
        let s = self.store.complete_session(entry.record.id, session)?;
        if s.indexable() {
            entry.index_session(self.store.as_ref(), session)?;
        } else {
            self.anchor_bell.ring();
        }
        Ok(s)
    }

    /// Opens an upload stream: a new session on `map`.
    pub fn start_upload(self: &Arc<Self>, map: &str, source: &str) -> Result<Upload> {
        self.start_upload_in(map, source, Frame::Map)
    }

    /// As [`MapService::start_upload`], its poses in `frame`.
    pub fn start_upload_in(
        self: &Arc<Self>,
        map: &str,
        source: &str,
        frame: Frame,
    ) -> Result<Upload> {
        let session = self.start_session_in(map, source, frame)?;
        Ok(Upload {
            service: self.clone(),
            map: map.to_string(),
            session: session.id,
            ids: Vec::new(),
            started: Instant::now(),
        })
    }
}

/// One upload stream: its session, and the keyframe ids it took, in
/// stream order. Dropped unfinished, its session stays incomplete and is
/// never indexed.
pub struct Upload {
    service: Arc<MapService>,
    map: String,
    session: u64,
    ids: Vec<u64>,
    started: Instant,
}

impl Upload {
    /// The stream's next keyframe under `slot`, an id reserved when the
    /// keyframe arrived ([`MapService::reserve_keyframe`], a database round
    /// trip: off the async runtime).
    pub fn keyframe(&mut self, slot: KeyframeSlot) -> UploadKeyframe {
        self.ids.push(slot.id());
        UploadKeyframe {
            service: self.service.clone(),
            map: self.map.clone(),
            session: self.session,
            n: self.ids.len() - 1,
            slot,
        }
    }

    /// The end of the stream, every keyframe durable: the session
    /// completes.
    pub fn finish(self) -> Result<UploadSummary> {
        let done = self.service.complete_session(&self.map, self.session)?;
        Ok(UploadSummary {
            map: self.map,
            session: done.into(),
            keyframes: self.ids,
            seconds: self.started.elapsed().as_secs_f64(),
        })
    }
}

/// The `n`th keyframe of an upload, its id taken.
pub struct UploadKeyframe {
    service: Arc<MapService>,
    map: String,
    session: u64,
    n: usize,
    slot: KeyframeSlot,
}

impl UploadKeyframe {
    /// Reads, prepares and stores the keyframe; a fault of the request is
    /// named by its place in the stream.
    pub fn add(self, scan: &ScanBytes, pose: Pose, time: f64) -> Result<KeyframeAdded> {
        (self.service)
            .add_scan_in(self.slot, &self.map, self.session, scan, pose, time)
            .map_err(|e| match e {
                e @ (Error::InvalidArgument(_)
                | Error::Malformed { .. }
                | Error::Unsupported { .. }) => {
                    Error::InvalidArgument(format!("keyframe {}: {e}", self.n))
                }
                e => e,
            })
    }
}
