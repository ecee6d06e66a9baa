//! One map's state, as every operation shares it: its record and schema,
//! its relocalizer, and its place index behind its own lock.

use std::collections::HashSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;

use parking_lot::RwLock as IndexLock;

use crate::error::Result;
use crate::learned::LearnedModel;
use crate::relocalize::{Relocalizer, RelocalizerConfig, SolverKey};
use crate::store::{MapRecord, Store};

use super::places::{MapIndex, QueryKey};
use super::{Candidate, MapParams, MapSummary};

/// Placed records given their index codes in one transaction.
const KEEP_CODES_BATCH: usize = 512;

/// One map's state.
pub(super) struct MapEntry {
    pub(super) record: MapRecord,
    pub(super) params: MapParams,
    /// What prepares this map's scans and solves its plans, and its
    /// [`SolverKey`], made once; why not, when the map's model is not the
    /// one loaded.
    solver: std::result::Result<(Arc<Relocalizer>, Arc<SolverKey>), String>,
    /// Queries read it; a completing session writes it briefly. Read it
    /// through [`read_index`] only.
    pub(super) index: IndexLock<MapIndex>,
    /// Sessions completing on this map, one at a time.
    completing: Mutex<()>,
}

/// A map's parts that a request works with.
pub struct MapSetup {
    entry: Arc<MapEntry>,
    pub reloc: Arc<Relocalizer>,
    /// Requests with equal keys share a solve (shared: a request holds
    /// its map's key, not a copy).
    pub solver_key: Arc<SolverKey>,
    /// Where the exact descriptors behind the index's codes are read.
    store: Arc<dyn Store>,
}

impl MapSetup {
    /// `entry`'s parts, or why its relocalizer could not be made.
    pub(super) fn of(
        entry: Arc<MapEntry>,
        store: Arc<dyn Store>,
    ) -> std::result::Result<MapSetup, String> {
        let (reloc, solver_key) = entry.solver.clone()?;
        Ok(MapSetup {
            entry,
            reloc,
            solver_key,
            store,
        })
    }

    /// What the map's index will keep of a keyframe being added, for its
    /// placed record ([`MapIndex::code_of`]).
    pub fn index_code(&self, kf: &crate::store::KeyframeRecord) -> Option<crate::store::IndexCode> {
        read_index(&self.entry.index).code_of(kf)
    }

    /// A keyframe's exact descriptors, from the store (see
    /// [`crate::descriptor::code`]).
    pub fn descriptors(&self, id: u64) -> Result<crate::store::compact::Descriptors> {
        self.store.descriptors(self.map_id(), id)
    }

    pub fn map_id(&self) -> u64 {
        self.entry.record.id
    }

    pub fn params(&self) -> &MapParams {
        &self.entry.params
    }

    /// The sensor the map's keyframes come from, by its stored name.
    pub fn sensor(&self) -> &str {
        &self.entry.record.sensor
    }

    /// Whether the map looks places up by its model's descriptor.
    pub fn learned_retrieval(&self) -> bool {
        self.reloc.config.learned.is_some() && self.params().learned_retrieval()
    }

    /// The top `k` indexed keyframes for `key`, among those within
    /// `near`'s radius when there is one. The re-rank and verifications
    /// run in parallel under the index's read, which is recursive for that
    /// reason ([`read_index`]); describing the scan, which is long, stays
    /// out of it ([`MapIndex::describe`]).
    pub fn retrieve(
        &self,
        key: QueryKey,
        k: usize,
        near: Option<(nalgebra::Vector3<f64>, f64)>,
    ) -> Result<Vec<Candidate>> {
        Ok(self.retrieve_timed(key, k, near)?.0)
    }

    /// As [`MapSetup::retrieve`], with the milliseconds its reads of exact
    /// descriptors took: from the first's start to the last's end (a
    /// query reads them together, side by side:
    /// [`crate::index::read_side_by_side`]).
    pub fn retrieve_timed(
        &self,
        key: QueryKey,
        k: usize,
        near: Option<(nalgebra::Vector3<f64>, f64)>,
    ) -> Result<(Vec<Candidate>, f64)> {
        let t0 = Instant::now();
        let (first, last) = (AtomicU64::new(u64::MAX), AtomicU64::new(0));
        let fetch = |id| {
            first.fetch_min(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
            let d = self.descriptors(id);
            last.fetch_max(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
            d
        };
        let index = read_index(&self.entry.index);
        let found = index.query(key, (k, near), &fetch)?;
        let (first, last) = (first.into_inner(), last.into_inner());
        let read_ms = last.saturating_sub(first) as f64 / 1e6;
        let found = found
            .into_iter()
            .filter_map(|c| {
                let (session, pose) = index.placed(c.id)?;
                Some(Candidate {
                    keyframe: c.id,
                    session,
                    score: c.distance as f64,
                    pose: pose.to_kitti(),
                    coarse_pose: c.coarse,
                })
            })
            .collect();
        Ok((found, read_ms))
    }
}

/// A lock's guard, poisoned or not: a panic elsewhere poisons the lock, not
/// the data, so the server keeps serving.
pub(super) fn read<T>(l: &RwLock<T>) -> std::sync::RwLockReadGuard<'_, T> {
    l.read().unwrap_or_else(|e| e.into_inner())
}

pub(super) fn write<T>(l: &RwLock<T>) -> std::sync::RwLockWriteGuard<'_, T> {
    l.write().unwrap_or_else(|e| e.into_inner())
}

/// The index read, even while a writer waits, when another read holds it.
///
/// A thread that holds the read and waits for rayon work (a query's
/// re-rank and verifications run in parallel, see
/// [`crate::index::PlaceIndex::query_verified`]) steals other tasks
/// meanwhile, such as another request's read of the same index. With
/// std's lock that read queued behind a waiting writer (a session
/// completing), which waited for the first read: the server's relocalizations
/// hung past their deadlines (`server::a_short_mixed_load_has_no_errors`,
/// 16 of 16 clients, once in a full test run). A recursive read cannot
/// queue behind a writer while a read is held, so that cycle cannot form.
/// The rejected alternatives: the re-rank one candidate after another
/// under the lock (it gave a query's p50 −22 % at 10k keyframes, stop 33),
/// or the index's parts copied out of the lock for the parallel step.
/// What it costs: a writer waits for a moment with no reader, and a
/// write is a session's records pushed.
pub(super) fn read_index(l: &IndexLock<MapIndex>) -> parking_lot::RwLockReadGuard<'_, MapIndex> {
    l.read_recursive()
}

impl MapEntry {
    /// A map's state with an empty index, its relocalizer made on `base`
    /// with `model` (the server's, if it runs one).
    pub(super) fn new(
        record: MapRecord,
        base: &RelocalizerConfig,
        model: Option<&Arc<LearnedModel>>,
    ) -> Result<MapEntry> {
        let params = MapParams::of(&record)?;
        let solver = params.solver(&record, base, model);
        Ok(MapEntry {
            index: IndexLock::new(MapIndex::new(&params)),
            completing: Mutex::new(()),
            solver,
            params,
            record,
        })
    }

    /// As [`MapEntry::new`], its index rebuilt from its complete
    /// sessions' placed records.
    pub(super) fn load(
        store: &dyn Store,
        record: MapRecord,
        base: &RelocalizerConfig,
        model: Option<&Arc<LearnedModel>>,
    ) -> Result<MapEntry> {
        let complete: HashSet<u64> = (store.sessions(record.id)?.into_iter())
            .filter(|s| s.indexable())
            .map(|s| s.id)
            .collect();
        let entry = MapEntry::new(record, base, model)?;
        let mut made = Vec::new();
        {
            let mut index = entry.index.write();
            for kf in store.placed(entry.record.id)? {
                if complete.contains(&kf.session) {
                    let id = kf.id;
                    if let Some(code) = index.push(kf)? {
                        made.push((id, code));
                    }
                }
            }
            index.fit_keys();
        }
        entry.keep_codes(store, &made);
        Ok(entry)
    }

    /// Writes the index codes made for placed records written before they
    /// kept them (version 5 and older, see [`crate::store::IndexCode`]), a
    /// batch a transaction, so that the next start reads about 1.5 KB a RING
    /// keyframe where it read 10.6 KB. Not writing them loses nothing but
    /// that: a failure is logged, and the next start tries again.
    fn keep_codes(&self, store: &dyn Store, made: &[(u64, crate::store::IndexCode)]) {
        if made.is_empty() {
            return;
        }
        let t = std::time::Instant::now();
        for batch in made.chunks(KEEP_CODES_BATCH) {
            if let Err(e) = store.put_index_codes(self.record.id, batch) {
                tracing::warn!(map = %self.record.name, "keeping index codes: {e}");
                return;
            }
        }
        let ms = t.elapsed().as_secs_f64() * 1e3;
        tracing::info!(map = %self.record.name, keyframes = made.len(), ms, "index codes kept in the placed records");
    }

    /// Puts an indexable session's keyframes into the index (the caller
    /// knows it is: see [`crate::store::SessionRecord::indexable`]; those not
    /// there yet: the session may have been indexed by the other path, a
    /// replica's own completion or the change feed), one session at a
    /// time a map. The small placed records (pose, descriptor), never the
    /// full keyframes: a 1514-keyframe session once decoded 820 MB here at
    /// once, and the process kept it.
    pub(super) fn index_session(&self, store: &dyn Store, session: u64) -> Result<()> {
        let _one = self.completing.lock().unwrap_or_else(|e| e.into_inner());
        let placed = store.session_placed(self.record.id, session)?;
        {
            let mut index = self.index.write();
            for kf in placed {
                if !index.contains(kf.id) {
                    index.push(kf)?;
                }
            }
        }
        Ok(())
    }

    pub(super) fn indexed(&self) -> usize {
        read_index(&self.index).len()
    }

    pub(super) fn summary(&self) -> MapSummary {
        MapSummary {
            name: self.record.name.clone(),
            sensor: self.record.sensor.clone(),
            created: self.record.created,
            indexed_keyframes: self.indexed(),
            params: self.params.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// The lock the server once hung on (see [`read_index`]): a second
    /// read, while a first is held and a writer waits, goes through.
    #[test]
    fn an_index_read_does_not_queue_behind_a_waiting_writer() {
        let params = MapParams::default();
        let lock = Arc::new(IndexLock::new(MapIndex::new(&params)));
        let first = read_index(&lock);
        let l = lock.clone();
        let writer = std::thread::spawn(move || l.write().len());
        // long enough for the writer to park on the held read
        std::thread::sleep(Duration::from_millis(100));
        let (tx, rx) = std::sync::mpsc::channel();
        let l = lock.clone();
        std::thread::spawn(move || tx.send(read_index(&l).len()));
        let second = rx.recv_timeout(Duration::from_secs(10));
        assert_eq!(second, Ok(0), "the second read queued behind the writer");
        drop(first);
        assert_eq!(writer.join().unwrap(), 0);
    }
}
