//! Anchoring an odometry session: the operation around [`crate::anchor`].
//!
//! A session uploaded in its own frame is stored like any other, but its
//! keyframes stay out of the index until it is anchored. Completing it
//! checks its increments and leaves it `pending`; the anchoring worker
//! ([`MapService::anchor_owed`], on a thread of its own in the server)
//! then takes each owed session in turn:
//!
//! 1. claim it ([`Store::claim_anchoring`]: over PostgreSQL exactly one
//!    replica runs a session, and a dead replica's claim is gone with its
//!    connection) and mark it `running`;
//! 2. find its loop closures ([`MapService::closures`]): each keyframe
//!    looked up in the map's index and in an index of the session itself,
//!    its candidates verified by ICP from the descriptor's coarse pose, or
//!    by the full relocalizer when ICP is not confident;
//! 3. solve ([`anchor::solve`]): consensus, pose graph, which closures
//!    are kept;
//! 4. write the optimized poses, the closures and the state in one store
//!    transaction ([`Store::finish_anchor`]), then index the keyframes.
//!
//! A crash anywhere leaves the session `pending` or `running` with its
//! uploaded poses, and the next start (or another replica) runs it again:
//! nothing is indexed before step 4 commits.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use rayon::prelude::*;

use crate::anchor::{self, AnchorConfig, Closure, Outcome, Target};
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::relocalize::PreparedScan;
use crate::store::{
    AnchorRecord, AnchorState, LoopClosureRecord, LoopClosures, PlacedRecord, SessionRecord, Store,
};

use super::entry::MapEntry;
use super::places::{MapIndex, QueryKey};
use super::{MapService, MapSetup};

/// What the anchoring worker has done, for `/metrics`.
#[derive(Default)]
pub struct AnchorStats {
    /// Sessions owed a run at the last look.
    pub queued: AtomicUsize,
    /// Closures found: [inter kept, inter rejected, intra kept, intra
    /// rejected].
    pub closures: [AtomicU64; 4],
    /// Every finished run's seconds, for the histogram.
    pub seconds: Mutex<Vec<f64>>,
    /// Where the last run's time went.
    pub last: Mutex<Option<StageSeconds>>,
}

/// Where an anchoring run's time went (s).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StageSeconds {
    /// Step 2: retrieval and verification of every keyframe's candidates.
    pub closures: f64,
    /// Step 3: consensus, pose graph, which closures are kept.
    pub solve: f64,
    /// Step 4: the store's transaction and the index.
    pub write: f64,
}

/// Wakes the anchoring worker.
#[derive(Default)]
pub struct Bell {
    rung: Mutex<u64>,
    bell: Condvar,
}

impl Bell {
    pub fn ring(&self) {
        *self.rung.lock().unwrap_or_else(|e| e.into_inner()) += 1;
        self.bell.notify_all();
    }

    /// Waits for a ring, or `timeout`.
    pub fn wait(&self, seen: &mut u64, timeout: Duration) {
        let g = self.rung.lock().unwrap_or_else(|e| e.into_inner());
        let (g, _) = self
            .bell
            .wait_timeout_while(g, timeout, |g| *g == *seen)
            .unwrap_or_else(|e| e.into_inner());
        *seen = *g;
    }
}

impl MapService {
    /// `POST …/sessions/{id}/anchor`: queues a session that is unanchored
    /// or failed for another run. 409 for a map-frame session, an
    /// incomplete one, one anchored already, or one being anchored.
    pub fn request_anchor(&self, map: &str, session: u64) -> Result<SessionRecord> {
        let entry = self.entry(map)?;
        let s = self.store.session(entry.record.id, session)?;
        let Some(anchor) = &s.anchor else {
            return Err(Error::Conflict(format!(
                "session {session} was uploaded in the map frame: there is nothing to anchor"
            )));
        };
        if !s.complete {
            return Err(Error::Conflict(format!(
                "session {session} is still uploading: it is anchored when it completes"
            )));
        }
        match anchor.state {
            AnchorState::Running => Err(Error::Conflict(format!(
                "session {session} is being anchored now"
            ))),
            AnchorState::Pending => Ok(s),
            AnchorState::Anchored => Err(Error::Conflict(format!(
                "session {session} is anchored already"
            ))),
            AnchorState::Unanchored | AnchorState::Failed => {
                let again = AnchorRecord {
                    state: AnchorState::Pending,
                    updated: crate::store::now(),
                    ..anchor.clone()
                };
                let s = self.store.set_anchor(entry.record.id, session, &again)?;
                self.anchor_bell.ring();
                Ok(s)
            }
        }
    }

    /// The anchoring worker: a thread that anchors every owed session,
    /// then waits for a ring (a completion, a request) or, over a shared
    /// store or after a failed look, a few seconds (another replica's
    /// completion, its claim gone with it, the store back). One process
    /// alone has nothing to find between rings, so it does not poll: it
    /// only wakes each minute to notice that the service is gone. It
    /// holds the service weakly and ends with it, as the follower does.
    /// At start it finds what a crash left `pending` or `running`.
    pub fn start_anchoring(self: &Arc<Self>) -> Result<std::thread::JoinHandle<()>> {
        let weak = Arc::downgrade(self);
        let bell = self.anchor_bell.clone();
        std::thread::Builder::new()
            .name("placemap-anchor".into())
            .spawn(move || {
                let mut seen = 0;
                loop {
                    let Some(service) = weak.upgrade() else {
                        return;
                    };
                    let mut poll = service.store.shared();
                    if let Err(e) = service.anchor_owed() {
                        tracing::warn!(error = %e, "anchoring: the owed sessions wait");
                        poll = true;
                    }
                    drop(service);
                    let wait = if poll { 3 } else { 60 };
                    bell.wait(&mut seen, Duration::from_secs(wait));
                }
            })
            .map_err(|e| Error::Internal(format!("the anchoring thread: {e}")))
    }

    /// Anchors every complete session that is owed a run (pending, or
    /// running from before a crash) on the maps served, one at a time;
    /// the sessions another process holds are left to it. Returns how
    /// many this call ran.
    pub fn anchor_owed(&self) -> Result<usize> {
        let entries: Vec<Arc<MapEntry>> =
            super::entry::read(&self.maps).values().cloned().collect();
        let mut owed = Vec::new();
        for entry in &entries {
            for s in self.store.sessions(entry.record.id)? {
                if s.complete && s.anchor.as_ref().is_some_and(|a| a.state.owed()) {
                    owed.push((entry.clone(), s.id));
                }
            }
        }
        self.anchor_stats
            .queued
            .store(owed.len(), Ordering::Relaxed);
        let mut ran = 0;
        for (entry, session) in owed {
            let Some(_claim) = self.store.claim_anchoring(session)? else {
                continue;
            };
            // read again under the claim: another process may have
            // finished it between the listing and the claim
            let s = self.store.session(entry.record.id, session)?;
            if !s.anchor.as_ref().is_some_and(|a| a.state.owed()) {
                continue;
            }
            self.anchor_session(&entry, s)?;
            ran += 1;
            let left = self.anchor_stats.queued.load(Ordering::Relaxed);
            self.anchor_stats
                .queued
                .store(left.saturating_sub(1), Ordering::Relaxed);
        }
        Ok(ran)
    }

    /// One run on a claimed session: a fault of ours ends it `failed`,
    /// with the reason, rather than leaving it owed for ever.
    fn anchor_session(&self, entry: &Arc<MapEntry>, s: SessionRecord) -> Result<()> {
        let (map, id) = (entry.record.id, s.id);
        let before = s.anchor.clone().unwrap_or_else(AnchorRecord::pending);
        let running = AnchorRecord {
            state: AnchorState::Running,
            runs: before.runs + 1,
            updated: crate::store::now(),
            ..before
        };
        self.store.set_anchor(map, id, &running)?;
        let t = Instant::now();
        tracing::info!(map = %entry.record.name, session = id, keyframes = s.keyframes, "anchoring");
        let result = self.run_anchoring(entry, id, &running, t);
        let seconds = t.elapsed().as_secs_f64();
        {
            let mut all = self
                .anchor_stats
                .seconds
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            all.push(seconds);
        }
        match result {
            Ok(done) => {
                let a = done.anchor.as_ref();
                tracing::info!(
                    map = %entry.record.name,
                    session = id,
                    state = ?a.map(|a| a.state),
                    inter = a.map_or(0, |a| a.inter_session),
                    intra = a.map_or(0, |a| a.intra_session),
                    seconds,
                    reason = a.and_then(|a| a.reason.as_deref()).unwrap_or(""),
                    "anchoring done"
                );
                Ok(())
            }
            // the store is away: the session stays running, and is run
            // again once it is back
            Err(e @ (Error::Unavailable(_) | Error::StorageFull(_))) => Err(e),
            Err(e) => {
                tracing::error!(map = %entry.record.name, session = id, error = %e, "anchoring failed");
                let failed = AnchorRecord {
                    state: AnchorState::Failed,
                    reason: Some(e.to_string()),
                    seconds,
                    updated: crate::store::now(),
                    ..running
                };
                self.store.set_anchor(map, id, &failed)?;
                Ok(())
            }
        }
    }

    /// Steps 2–4 of the module doc.
    fn run_anchoring(
        &self,
        entry: &Arc<MapEntry>,
        id: u64,
        running: &AnchorRecord,
        t: Instant,
    ) -> Result<SessionRecord> {
        let map = entry.record.id;
        let setup = MapSetup::of(entry.clone(), self.store.clone()).map_err(Error::Unavailable)?;
        let placed = self.store.session_placed(map, id)?;
        let odometry: Vec<Pose> = placed.iter().map(PlacedRecord::uploaded_pose).collect();
        let empty_map = entry.indexed() == 0;
        let mut stages = StageSeconds::default();
        let t_stage = Instant::now();
        let closures = if placed.len() < 2 {
            Vec::new()
        } else {
            self.closures(&setup, &placed, empty_map)?
        };
        stages.closures = t_stage.elapsed().as_secs_f64();
        let t_stage = Instant::now();
        let solved = anchor::solve(&odometry, closures, empty_map, &self.anchor)?;
        stages.solve = t_stage.elapsed().as_secs_f64();
        let t_stage = Instant::now();
        let records = closure_records(&solved.closures, &placed);
        self.count_closures(&records);
        let kept = |inter: bool| {
            records
                .iter()
                .filter(|c| c.kept && c.inter_session == inter)
                .count() as u32
        };
        let (state, poses, map_from_session, reason) = match &solved.outcome {
            Outcome::Anchored {
                poses,
                map_from_session,
            } => (
                AnchorState::Anchored,
                placed
                    .iter()
                    .zip(poses)
                    .map(|(p, q)| (p.id, q.to_kitti()))
                    .collect(),
                Some(map_from_session.to_kitti()),
                None,
            ),
            Outcome::Unanchored { reason } => (
                AnchorState::Unanchored,
                Vec::new(),
                None,
                Some(reason.clone()),
            ),
        };
        let result = AnchorRecord {
            state,
            inter_session: kept(true),
            intra_session: kept(false),
            map_from_session,
            reason,
            seconds: t.elapsed().as_secs_f64(),
            updated: crate::store::now(),
            ..running.clone()
        };
        let done = self
            .store
            .finish_anchor(map, id, &result, &poses, &LoopClosures(records))?;
        if done.indexable() {
            entry.index_session(self.store.as_ref(), id)?;
        }
        stages.write = t_stage.elapsed().as_secs_f64();
        tracing::info!(
            session = id,
            closures_s = stages.closures,
            solve_s = stages.solve,
            write_s = stages.write,
            "anchoring stages"
        );
        *self
            .anchor_stats
            .last
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some(stages);
        Ok(done)
    }

    /// Step 2: every keyframe's closures, the keyframes in parallel, each
    /// loading what it registers and dropping it after (a session's scans
    /// are never all held at once).
    fn closures(
        &self,
        setup: &MapSetup,
        placed: &[PlacedRecord],
        empty_map: bool,
    ) -> Result<Vec<Closure>> {
        let cfg = &self.anchor;
        let params = setup.params();
        let learned = params.learned_retrieval();
        let own = session_index(params, placed)?;
        let at: HashMap<u64, usize> = placed.iter().enumerate().map(|(k, p)| (p.id, k)).collect();
        let map = setup.map_id();
        let found: Vec<Vec<Closure>> = (0..placed.len())
            .into_par_iter()
            .map(|k| -> Result<Vec<Closure>> {
                let me = &placed[k];
                let mut out = Vec::new();
                let mut query: Option<PreparedScan> = None;
                let load = |id: u64| -> Result<PreparedScan> {
                    PreparedScan::from_keyframe(&self.store.keyframe(map, id)?)
                };
                let mut verify = |target_id: u64,
                                  coarse: Option<crate::descriptor::CoarsePose>,
                                  target: Target|
                 -> Result<()> {
                    if query.is_none() {
                        query = Some(load(me.id)?);
                    }
                    let Some(q) = query.as_ref() else {
                        return Ok(());
                    };
                    let cand = load(target_id)?;
                    if let Some((relative, confidence)) = verified(setup, cfg, q, &cand, coarse)? {
                        out.push(Closure {
                            from: k,
                            target,
                            relative,
                            confidence,
                        });
                    }
                    Ok(())
                };
                // made once: a RING map's reads the keyframe's payload
                let key = QueryKey::of_placed(params, learned, me, &|id| setup.descriptors(id))?;
                if !empty_map {
                    for c in setup.retrieve(key.clone(), cfg.candidates, None)? {
                        let target = Target::Map {
                            keyframe: c.keyframe,
                            pose: Pose::from_kitti(&c.pose),
                        };
                        verify(c.keyframe, c.coarse_pose, target)?;
                    }
                }
                // the session's own earlier keyframes, away from this one
                // in time
                let near_in_time = |id: u64| {
                    at.get(&id).is_none_or(|&j| {
                        j >= k || (placed[j].time - me.time).abs() < cfg.intra_gap_s
                    })
                };
                for c in own.query_excluding(key, 1, &near_in_time, &|id| setup.descriptors(id))? {
                    if let Some(&j) = at.get(&c.id) {
                        verify(c.id, c.coarse, Target::Session(j))?;
                    }
                }
                Ok(out)
            })
            .collect::<Result<_>>()?;
        Ok(found.into_iter().flatten().collect())
    }

    fn count_closures(&self, records: &[LoopClosureRecord]) {
        for c in records {
            let slot = match (c.inter_session, c.kept) {
                (true, true) => 0,
                (true, false) => 1,
                (false, true) => 2,
                (false, false) => 3,
            };
            self.anchor_stats.closures[slot].fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// A session's own keyframes in an index of the map's kind, at their
/// odometry poses.
fn session_index(params: &super::MapParams, placed: &[PlacedRecord]) -> Result<MapIndex> {
    let mut index = MapIndex::new(params);
    for p in placed {
        index.push(p.clone())?;
    }
    index.fit_keys();
    Ok(index)
}

/// A candidate verified: ICP from the coarse pose, and the full
/// relocalizer (its UOT, NFC and consensus seeds) when ICP alone is not
/// confident; the relative pose (query → candidate) and confidence, if
/// confident enough.
fn verified(
    setup: &MapSetup,
    cfg: &AnchorConfig,
    query: &PreparedScan,
    candidate: &PreparedScan,
    coarse: Option<crate::descriptor::CoarsePose>,
) -> Result<Option<(Pose, f64)>> {
    if let Some(c) = &coarse {
        let a = setup
            .reloc
            .refine_from(query, candidate, anchor::closures::initial(c));
        if a.confidence >= cfg.min_confidence {
            return Ok(Some((a.pose, a.confidence)));
        }
    }
    let (found, _) = setup
        .reloc
        .relocalize_hinted(query, &[candidate], &[coarse])?;
    Ok(found
        .first()
        .filter(|a| a.confidence >= cfg.min_confidence)
        .map(|a| (a.pose, a.confidence)))
}

/// The closures as the store keeps them, by keyframe id.
fn closure_records(
    closures: &[(Closure, bool)],
    placed: &[PlacedRecord],
) -> Vec<LoopClosureRecord> {
    closures
        .iter()
        .map(|(c, kept)| LoopClosureRecord {
            from: placed[c.from].id,
            to: match c.target {
                Target::Map { keyframe, .. } => keyframe,
                Target::Session(j) => placed[j].id,
            },
            inter_session: c.is_inter(),
            relative: c.relative.to_kitti(),
            confidence: c.confidence,
            kept: *kept,
        })
        .collect()
}

/// The increments of an odometry session checked at completion, so that a
/// broken pose file is refused while the uploader is still there.
pub(super) fn check_upload(
    store: &dyn Store,
    map: u64,
    s: &SessionRecord,
    cfg: &AnchorConfig,
) -> Result<()> {
    if s.anchor.is_none() || s.complete {
        return Ok(());
    }
    let odometry: Vec<Pose> = store
        .session_placed(map, s.id)?
        .iter()
        .map(PlacedRecord::uploaded_pose)
        .collect();
    anchor::check_increments(&odometry, cfg)
}
