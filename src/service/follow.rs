//! A replica following a shared store: every change another replica (or
//! this one) committed is applied to this replica's maps, so that a map
//! made, a session completed or a map deleted anywhere is served here
//! within about a second. Each step is idempotent: a change seen twice,
//! or one the start-up rebuild already saw, changes nothing.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::store::{Change, ChangeKind};

use super::MapService;
use super::entry::{read, write};

impl MapService {
    /// Over a shared store, a thread that keeps this replica's maps equal
    /// to the store: woken by the store's notifications, and polling the
    /// change feed every second all the same. It holds the service weakly
    /// and ends with it. None for a store with one writer (this one).
    pub fn follow(self: &Arc<Self>) -> Option<std::thread::JoinHandle<()>> {
        if !self.store.shared() {
            return None;
        }
        let weak = Arc::downgrade(self);
        let store = self.store.clone();
        std::thread::Builder::new()
            .name("placemap-follow".into())
            .spawn(move || {
                let mut backoff = std::time::Duration::from_millis(250);
                loop {
                    store.wait_for_change(std::time::Duration::from_secs(1));
                    let Some(service) = weak.upgrade() else {
                        return;
                    };
                    match service.catch_up() {
                        Ok(_) => backoff = std::time::Duration::from_millis(250),
                        Err(e) => {
                            tracing::warn!(error = %e, "following the store's changes");
                            drop(service);
                            std::thread::sleep(backoff);
                            backoff = (backoff * 2).min(std::time::Duration::from_secs(8));
                        }
                    }
                }
            })
            .ok()
    }

    /// Applies every change after the last one applied; returns how many.
    pub fn catch_up(&self) -> Result<usize> {
        use std::sync::atomic::Ordering;
        let mut applied = 0;
        loop {
            let after = self.followed.load(Ordering::Acquire);
            let changes = self.store.changes_after(after, 1000)?;
            let Some(last) = changes.last().map(|c| c.seq) else {
                return Ok(applied);
            };
            for change in &changes {
                self.apply(change)?;
                let lag = (crate::store::now() - change.at).max(0.0) * 1e3;
                self.change_lag_ms.store(lag as u64, Ordering::Relaxed);
            }
            applied += changes.len();
            self.followed.store(last, Ordering::Release);
        }
    }

    /// (the last change applied, its lag in ms) over a shared store.
    pub fn followed(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering;
        (
            self.followed.load(Ordering::Acquire),
            self.change_lag_ms.load(Ordering::Relaxed),
        )
    }

    /// One change from another replica (or our own, seen again: each step
    /// is idempotent). A map is known by its id as well as its name, so
    /// a map deleted and made again under its name is not confused with
    /// the old one.
    fn apply(&self, change: &Change) -> Result<()> {
        if !self.serves(&change.map_name) {
            return Ok(());
        }
        let known = read(&self.maps)
            .get(&change.map_name)
            .filter(|e| e.record.id == change.map)
            .cloned();
        match (change.kind, known) {
            (ChangeKind::MapDeleted, _) => {
                let mut maps = write(&self.maps);
                if maps
                    .get(&change.map_name)
                    .is_some_and(|e| e.record.id == change.map)
                {
                    maps.remove(&change.map_name);
                    tracing::info!(map = %change.map_name, "map deleted by another replica");
                }
                drop(maps);
                self.store.evict_map(change.map);
            }
            (
                ChangeKind::SessionCompleted(session) | ChangeKind::SessionAnchored(session),
                Some(entry),
            ) => {
                // a completed odometry session waits for its anchoring
                if self.store.session(change.map, session)?.indexable() {
                    entry.index_session(self.store.as_ref(), session)?;
                }
            }
            (
                ChangeKind::MapCreated
                | ChangeKind::SessionCompleted(_)
                | ChangeKind::SessionAnchored(_),
                None,
            ) => {
                let record = match self.store.map(&change.map_name) {
                    Ok(r) if r.id == change.map => r,
                    // gone again, or made again: a later change says so
                    Ok(_) | Err(Error::NotFound(_)) => return Ok(()),
                    Err(e) => return Err(e),
                };
                let entry = Arc::new(self.load(record)?);
                tracing::info!(map = %change.map_name, keyframes = entry.indexed(), "map loaded from the store");
                write(&self.maps).insert(change.map_name.clone(), entry);
            }
            (ChangeKind::MapCreated, Some(_)) => {}
        }
        Ok(())
    }
}
