//! Keyframe payloads a replica read from the database, kept by recency
//! within a byte budget (`store.cache_mib`).
//!
//! A relocalization reads its k candidates' payloads (their features and
//! ICP clouds: 484 KB on average over the 1630 simulated HDL-64 keyframes
//! of `bench load`'s map); a fleet driving
//! the same roads asks for the same few again and again, and each miss is
//! a round trip carrying half a megabyte.
//! Payloads change once at most: a keyframe is immutable, save that
//! schema 3's re-encoding rewrites an old payload compactly (the same
//! keyframe in other bytes; the replica that re-encodes forgets its
//! copies, and another's old copy still decodes to that keyframe). A map's
//! deletion evicts its own. While the database is away, what is cached
//! still serves.

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// (map, keyframe) → its stored bytes.
pub struct PayloadCache {
    inner: Mutex<Inner>,
    capacity: u64,
    hits: AtomicU64,
    misses: AtomicU64,
}

struct Inner {
    lru: lru::LruCache<(u64, u64), Arc<Vec<u8>>>,
    bytes: u64,
}

impl PayloadCache {
    pub fn new(capacity_bytes: u64) -> PayloadCache {
        PayloadCache {
            inner: Mutex::new(Inner {
                lru: lru::LruCache::unbounded(),
                bytes: 0,
            }),
            capacity: capacity_bytes,
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn get(&self, map: u64, id: u64) -> Option<Arc<Vec<u8>>> {
        let found = self.lock().lru.get(&(map, id)).cloned();
        let counter = if found.is_some() {
            &self.hits
        } else {
            &self.misses
        };
        counter.fetch_add(1, Ordering::Relaxed);
        found
    }

    /// Keeps `bytes`, dropping the least recently used past the budget; a
    /// payload larger than the whole budget is not kept.
    pub fn put(&self, map: u64, id: u64, bytes: Arc<Vec<u8>>) {
        let size = bytes.len() as u64;
        if size > self.capacity {
            return;
        }
        let mut inner = self.lock();
        if let Some(old) = inner.lru.put((map, id), bytes) {
            inner.bytes -= old.len() as u64;
        }
        inner.bytes += size;
        while inner.bytes > self.capacity {
            match inner.lru.pop_lru() {
                Some((_, v)) => inner.bytes -= v.len() as u64,
                None => break,
            }
        }
    }

    /// Forgets one payload (re-encoded: its bytes are new).
    pub fn forget(&self, map: u64, id: u64) {
        let mut inner = self.lock();
        if let Some(v) = inner.lru.pop(&(map, id)) {
            inner.bytes -= v.len() as u64;
        }
    }

    /// Forgets a deleted map's payloads.
    pub fn evict_map(&self, map: u64) {
        let mut inner = self.lock();
        let gone: Vec<(u64, u64)> = inner
            .lru
            .iter()
            .filter(|(k, _)| k.0 == map)
            .map(|(k, _)| *k)
            .collect();
        for k in gone {
            if let Some(v) = inner.lru.pop(&k) {
                inner.bytes -= v.len() as u64;
            }
        }
    }

    /// (bytes held, capacity, hits, misses).
    pub fn stats(&self) -> (u64, u64, u64, u64) {
        (
            self.lock().bytes,
            self.capacity,
            self.hits.load(Ordering::Relaxed),
            self.misses.load(Ordering::Relaxed),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cache_stays_within_its_budget_and_drops_the_least_recent() {
        let c = PayloadCache::new(250);
        c.put(1, 1, Arc::new(vec![0; 100]));
        c.put(1, 2, Arc::new(vec![0; 100]));
        assert!(c.get(1, 1).is_some()); // 1 is now the most recent
        c.put(2, 3, Arc::new(vec![0; 100]));
        assert!(c.get(1, 2).is_none(), "the least recent goes first");
        assert!(c.get(1, 1).is_some() && c.get(2, 3).is_some());
        assert_eq!(c.stats().0, 200);
        c.put(9, 9, Arc::new(vec![0; 251]));
        assert!(c.get(9, 9).is_none(), "larger than the budget: not kept");
        c.forget(2, 3);
        assert!(c.get(2, 3).is_none());
        assert_eq!(c.stats().0, 100);
        c.put(2, 3, Arc::new(vec![0; 100]));
        c.evict_map(1);
        assert!(c.get(1, 1).is_none());
        assert_eq!(c.stats().0, 100);
        let (_, cap, hits, misses) = c.stats();
        assert_eq!((cap, hits, misses), (250, 3, 4));
    }
}
