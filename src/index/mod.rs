//! The place index: global descriptors of every keyframe, searchable while
//! uploads keep arriving.
//!
//! First stage: the keyframes nearest the query by their rotation-invariant
//! keys, found exactly by one pass over byte codes of every key
//! ([`keys`], which says why not the k-d tree that did it before). Second
//! stage: the full descriptor distance re-ranks them into the top-k
//! (RING's: its code's first, then the exact one's for the best few; see
//! below).
//!
//! Uploads arrive while queries run, so the index is incremental: a new
//! keyframe's key is coded as it arrives, and nothing is rebuilt.
//!
//! Learned descriptors (NetVLAD, 256-d) get the same index without keys
//! ([`PlaceIndex::exhaustive`]): their key would be the descriptor, so
//! every query ranks all.
//!
//! What an entry holds is its descriptor's [`DescriptorMetric::Code`], a
//! compact code ([`crate::descriptor::code`]: RING's an eighth of its
//! size, Scan Context's and NetVLAD's a quarter), because a city's
//! million descriptors would not fit a replica's memory. A lossy code
//! ranks first; the best [`DescriptorMetric::rescored`] are then ranked
//! by the exact distance, their descriptors read through a [`Fetch`]
//! (the store's copy in the server, the evaluation's own list), and the
//! coarse poses come from those exact descriptors.

use std::borrow::Cow;
use std::collections::HashMap;

use rayon::prelude::*;

use crate::descriptor::{CoarsePose, DescriptorMetric};
use crate::error::{Error, Result};

pub mod keys;

/// One retrieval result: a keyframe near the query in descriptor space
/// (the service makes it a [`crate::service::Candidate`] with its pose).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub id: u64,
    /// Full descriptor distance (lower is closer).
    pub distance: f32,
    /// Yaw turning the query's frame into the candidate's, when known.
    pub yaw: Option<f32>,
    /// The descriptor's coarse pose of the query in the candidate's frame,
    /// once [`PlaceIndex::query_verified`] has found it.
    pub coarse: Option<CoarsePose>,
}

/// Query knobs.
#[derive(Clone, Copy)]
pub struct QueryOptions<'a> {
    /// Results wanted.
    pub k: usize,
    /// Key-space candidates re-ranked by the full distance.
    pub candidates: usize,
    /// Ids to leave out (for example the query's own recent frames).
    pub exclude: Option<&'a (dyn Fn(u64) -> bool + Sync)>,
}

impl Neighbour {
    /// Nearest first, ties by id: every ranking's order.
    pub fn nearest_first(a: &Neighbour, b: &Neighbour) -> std::cmp::Ordering {
        a.distance.total_cmp(&b.distance).then(a.id.cmp(&b.id))
    }
}

impl Default for QueryOptions<'_> {
    fn default() -> Self {
        QueryOptions {
            k: 5,
            candidates: 10,
            exclude: None,
        }
    }
}

struct Entry<C> {
    id: u64,
    code: C,
}

/// Where a lossy code's exact descriptor is read from, by keyframe id.
pub type Fetch<'a, D> = &'a (dyn Fn(u64) -> Result<D> + Sync);

/// Threads at most that one query reads exact descriptors on.
pub const READERS: usize = 8;

/// `fetch` of each of `ids`, in their order, read side by side on up to
/// [`READERS`] threads of their own.
///
/// Why side by side: at a million keyframes the store (61 GB) is thrice
/// this machine's memory, and most of a query's 20 exact reads are payload
/// files the page cache does not hold, each a wait on the disk. At 100k
/// keyframes with the page cache dropped before each query, the 20 took
/// 5.5–5.8 ms at the p50 side by side, and the query 5–7 ms less than
/// one after another (`docs/benchmarks.md`); with the files cached, the
/// same. Why not on the compute pool: a rayon worker blocked on the store
/// would stall the relocalizations' batches that share it. A thread that
/// cannot be started leaves its share to this one.
///
/// `fetch` must not wait on the compute pool: the caller may be one of its
/// workers, blocked here until the reads are done, and a batch's requests
/// can block every worker at once (the store's reads and decodes use none;
/// kiddo builds a tree on the pool only past 262 144 points).
pub fn read_side_by_side<D: Send>(ids: &[u64], fetch: Fetch<'_, D>) -> Result<Vec<D>> {
    if ids.len() < 2 {
        return ids.iter().map(|&id| fetch(id)).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let take = || {
        let mut got = Vec::new();
        loop {
            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let Some(&id) = ids.get(i) else { break got };
            got.push((i, fetch(id)));
        }
    };
    let mut got: Vec<(usize, Result<D>)> = std::thread::scope(|s| {
        let readers: Vec<_> = (1..READERS.min(ids.len()))
            .filter_map(|_| {
                let reader = std::thread::Builder::new().name("placemap-read".into());
                reader.spawn_scoped(s, take).ok()
            })
            .collect();
        let mut got = take();
        // every reader joined before any answer: a panicked one left to
        // the scope's own join would panic this thread
        let joined: Vec<_> = readers.into_iter().map(|r| r.join()).collect();
        for r in joined {
            got.extend(r.map_err(|_| Error::Internal("a reader panicked".into()))?);
        }
        Ok::<_, Error>(got)
    })?;
    // every position was taken once: the asking thread takes until none
    // is left, and every reader that took one was joined
    got.sort_by_key(|g| g.0);
    got.into_iter().map(|g| g.1).collect()
}

/// An incremental two-stage index over descriptors with `K`-d keys.
pub struct PlaceIndex<G: DescriptorMetric, const K: usize> {
    pub descriptor: G,
    /// No keys: every query ranks every entry.
    exhaustive: bool,
    entries: Vec<Entry<G::Code>>,
    /// The entries' keys, by position (none when exhaustive).
    keys: keys::KeyScan<K>,
    by_id: HashMap<u64, usize>,
}

impl<G: DescriptorMetric, const K: usize> PlaceIndex<G, K> {
    pub fn new(descriptor: G) -> Self {
        PlaceIndex {
            descriptor,
            exhaustive: false,
            entries: Vec::new(),
            keys: keys::KeyScan::default(),
            by_id: HashMap::new(),
        }
    }

    /// An index without keys (see the module doc).
    pub fn exhaustive(descriptor: G) -> Self {
        PlaceIndex {
            exhaustive: true,
            ..PlaceIndex::new(descriptor)
        }
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn contains(&self, id: u64) -> bool {
        self.by_id.contains_key(&id)
    }

    /// An entry's code.
    pub fn get(&self, id: u64) -> Option<&G::Code> {
        self.by_id.get(&id).map(|&i| &self.entries[i].code)
    }

    /// The exact descriptors of `ids`, in their order: an entry's code
    /// where that is the descriptor, else `fetch`'s, the reads side by side
    /// ([`read_side_by_side`]).
    pub fn exact_many(
        &self,
        ids: &[u64],
        fetch: Fetch<'_, G::Descriptor>,
    ) -> Result<Vec<Cow<'_, G::Descriptor>>> {
        let held: Vec<Option<&G::Descriptor>> = ids
            .iter()
            .map(|&id| self.get(id).and_then(|c| self.descriptor.exact(c)))
            .collect();
        let wanted: Vec<u64> = (ids.iter().zip(&held))
            .filter(|(_, h)| h.is_none())
            .map(|(&id, _)| id)
            .collect();
        let mut read = read_side_by_side(&wanted, fetch)?.into_iter();
        held.into_iter()
            .map(|h| match h {
                Some(d) => Ok(Cow::Borrowed(d)),
                None => read
                    .next()
                    .map(Cow::Owned)
                    .ok_or_else(|| Error::Internal("a read descriptor went missing".into())),
            })
            .collect()
    }

    /// Ids in insertion order.
    pub fn ids(&self) -> impl Iterator<Item = u64> + '_ {
        self.entries.iter().map(|e| e.id)
    }

    /// Adds a keyframe's descriptor. Ids are unique.
    pub fn insert(&mut self, id: u64, descriptor: G::Descriptor) -> Result<()> {
        let key = match self.exhaustive {
            true => Vec::new(),
            false => self.descriptor.key(&descriptor).to_vec(),
        };
        let code = self.descriptor.code(descriptor);
        self.push_code(id, &key, code)
    }

    /// As [`PlaceIndex::insert`], from a code made before (the one a placed
    /// record keeps) and its descriptor's key. An exhaustive index
    /// searches no keys, so it takes none and keeps none (a learned
    /// descriptor's key is the descriptor: 1 KB a keyframe).
    pub fn push_code(&mut self, id: u64, key: &[f32], code: G::Code) -> Result<()> {
        if self.by_id.contains_key(&id) {
            return Err(Error::InvalidArgument(format!(
                "keyframe {id} is already indexed"
            )));
        }
        if !self.exhaustive {
            let key: [f32; K] = key.try_into().map_err(|_| {
                Error::InvalidArgument(format!(
                    "descriptor key has {} values, the index takes {K}",
                    key.len()
                ))
            })?;
            if key.iter().any(|v| !v.is_finite()) {
                return Err(Error::InvalidArgument(format!(
                    "keyframe {id}: non-finite key"
                )));
            }
            self.keys.push(key);
        }
        self.by_id.insert(id, self.entries.len());
        self.entries.push(Entry { id, code });
        Ok(())
    }

    /// Fits the key codes' grids to the keys held (see [`keys`]): once a
    /// start-up's keyframes are in, for codes nearer their keys, so that
    /// fewer are rescored.
    pub fn fit_keys(&mut self) {
        self.keys.fit();
    }

    /// First stage: the `n` allowed entries nearest in key space
    /// (entry positions, with squared key distance).
    fn key_candidates(
        &self,
        key: &[f32; K],
        n: usize,
        exclude: Option<&(dyn Fn(u64) -> bool + Sync)>,
    ) -> Vec<(usize, f32)> {
        self.keys.nearest(key, n, |pos| {
            exclude.is_none_or(|f| !f(self.entries[pos].id))
        })
    }

    fn rank(&self, query: &G::Descriptor, positions: Vec<usize>, k: usize) -> Vec<Neighbour> {
        self.scored(positions, k, |c| self.descriptor.code_distance(query, c))
    }

    /// The top `k` of `positions` by `score` (distance, yaw), ties by id:
    /// scored on the compute pool (a full view's 500 key candidates were
    /// a fifth of its query, one after another; a partial view's 4 096
    /// most of it).
    fn scored(
        &self,
        positions: Vec<usize>,
        k: usize,
        score: impl Fn(&G::Code) -> (f32, Option<f32>) + Sync,
    ) -> Vec<Neighbour> {
        let mut out: Vec<Neighbour> = positions
            .into_par_iter()
            .map(|p| {
                let e = &self.entries[p];
                let (distance, yaw) = score(&e.code);
                Neighbour {
                    id: e.id,
                    distance,
                    yaw,
                    coarse: None,
                }
            })
            .collect();
        out.sort_by(Neighbour::nearest_first);
        out.truncate(k);
        out
    }

    /// The top `k` allowed entries by a score of the caller's (a partial
    /// view's masked distance, [`crate::descriptor::sector`]): every
    /// allowed entry when `key` is None, else the `n` nearest by it.
    pub fn rank_by(
        &self,
        key: Option<&[f32]>,
        n: usize,
        exclude: Option<&(dyn Fn(u64) -> bool + Sync)>,
        k: usize,
        score: impl Fn(&G::Code) -> (f32, Option<f32>) + Sync,
    ) -> Vec<Neighbour> {
        let positions: Vec<usize> = match key.and_then(|q| <[f32; K]>::try_from(q).ok()) {
            Some(q) if !self.exhaustive => self
                .key_candidates(&q, n.max(k), exclude)
                .into_iter()
                .map(|(p, _)| p)
                .collect(),
            _ => (0..self.entries.len())
                .filter(|&p| exclude.is_none_or(|f| !f(self.entries[p].id)))
                .collect(),
        };
        self.scored(positions, k, score)
    }

    /// Two-stage search: key candidates re-ranked by the code's distance
    /// (the full distance, where the code is the descriptor).
    pub fn query(&self, query: &G::Descriptor, opts: QueryOptions<'_>) -> Vec<Neighbour> {
        if self.exhaustive {
            return self.query_brute_force(query, opts);
        }
        let Ok(key) = <[f32; K]>::try_from(self.descriptor.key(query)) else {
            return Vec::new();
        };
        let n = opts.candidates.max(opts.k);
        let cands = self.key_candidates(&key, n, opts.exclude);
        self.rank(query, cands.into_iter().map(|(p, _)| p).collect(), opts.k)
    }

    /// A candidate's coarse pose from its exact descriptor, at its yaw.
    fn coarse_pose(&self, query: &G::Descriptor, c: &mut Neighbour, d: &G::Descriptor) {
        if let Some(yaw) = c.yaw {
            c.coarse = Some(self.descriptor.coarse_pose(query, d, yaw));
        }
    }

    /// As [`PlaceIndex::query`] or, with `brute_force`, against every
    /// entry; a lossy code's best [`DescriptorMetric::rescored`] ranked
    /// again by the exact distance; then the best `verify` re-ranked by
    /// the descriptor's verified distance
    /// ([`DescriptorMetric::verified_distance`]), their coarse poses found
    /// on the way.
    pub fn query_verified(
        &self,
        query: &G::Descriptor,
        opts: QueryOptions<'_>,
        brute_force: bool,
        verify: usize,
        fetch: Fetch<'_, G::Descriptor>,
    ) -> Result<Vec<Neighbour>> {
        let k = opts.k;
        let wide = QueryOptions {
            k: k.max(verify).max(self.descriptor.rescored()),
            ..opts
        };
        let mut found = if brute_force {
            self.query_brute_force(query, wide)
        } else {
            self.query(query, wide)
        };
        // each exact descriptor read once: for the re-rank (a lossy code)
        // and for the coarse pose. The reads go side by side, off the
        // compute pool ([`read_side_by_side`]); the correlations run on
        // every core: the 5 verifications (two 160 × 160 phase
        // correlations each) were most of a query's p99 at 1M keyframes,
        // one after another (`bench ring`)
        let lossy = self.descriptor.rescored() > 0;
        if !lossy {
            found.truncate(k.max(verify));
        }
        let ids: Vec<u64> = found.iter().map(|c| c.id).collect();
        let mut exact = self
            .exact_many(&ids, fetch)?
            .into_iter()
            .zip(found)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|(d, mut c)| {
                if lossy {
                    (c.distance, c.yaw) = self.descriptor.distance(query, &d);
                }
                (c, d)
            })
            .collect::<Vec<_>>();
        exact.sort_by(|a, b| Neighbour::nearest_first(&a.0, &b.0));
        exact.truncate(k.max(verify));
        let mut found: Vec<Neighbour> = exact
            .into_par_iter()
            .map(|(mut c, d)| {
                self.coarse_pose(query, &mut c, &d);
                c.distance = self
                    .descriptor
                    .verified_distance(c.distance, c.coarse.as_ref());
                c
            })
            .collect();
        found.sort_by(Neighbour::nearest_first);
        found.truncate(k);
        Ok(found)
    }

    /// The code's distance against every allowed entry (slow): for a
    /// prior's radius, which leaves few, and for checking the two-stage
    /// search.
    pub fn query_brute_force(
        &self,
        query: &G::Descriptor,
        opts: QueryOptions<'_>,
    ) -> Vec<Neighbour> {
        let allowed = |p: &usize| opts.exclude.is_none_or(|f| !f(self.entries[*p].id));
        let positions = (0..self.entries.len()).filter(allowed).collect();
        self.rank(query, positions, opts.k)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::descriptor::{GlobalDescriptor, ScanContext, ScanContextDescriptor};
    use crate::rng::Rng;

    fn synthetic(rng: &mut Rng) -> ScanContextDescriptor {
        // a random street-like column profile, rolled by a random shift
        let sc = ScanContext::default();
        let mut pts = Vec::new();
        for _ in 0..400 {
            let r = rng.range(3.0, 70.0);
            let a = rng.range(0.0, std::f32::consts::TAU);
            pts.push([r * a.cos(), r * a.sin(), rng.range(-1.7, 8.0)]);
        }
        sc.describe(&crate::cloud::PointCloud::from_points(pts), None)
    }

    #[test]
    fn two_stages_and_brute_force_agree() {
        let mut rng = Rng::new(1);
        let mut idx: PlaceIndex<ScanContext, 20> = PlaceIndex::new(ScanContext::default());
        let descs: Vec<_> = (0..1500).map(|_| synthetic(&mut rng)).collect();
        for (i, d) in descs.iter().enumerate() {
            idx.insert(i as u64, d.clone()).unwrap();
        }
        assert!(idx.insert(3, descs[3].clone()).is_err());
        for q in [0usize, 700, 1499] {
            let opts = QueryOptions {
                k: 1,
                candidates: 10,
                exclude: None,
            };
            let fast = idx.query(&descs[q], opts);
            assert_eq!(fast[0].id, q as u64);
            assert!(fast[0].distance < 1e-5);
            let brute = idx.query_brute_force(&descs[q], opts);
            assert_eq!(brute[0].id, q as u64);
        }
        // excluding ids: the query itself and everything after 1000
        let ex = |id: u64| id >= 1000 || id == 700;
        let opts = QueryOptions {
            k: 5,
            candidates: 10,
            exclude: Some(&ex),
        };
        let r = idx.query(&descs[700], opts);
        assert_eq!(r.len(), 5);
        assert!(r.iter().all(|c| c.id < 1000 && c.id != 700));
        let all = QueryOptions {
            k: 2000,
            candidates: 2000,
            exclude: Some(&ex),
        };
        assert_eq!(idx.query(&descs[5], all).len(), 999);
    }

    #[test]
    fn key_candidates_equal_linear_key_search() {
        let mut rng = Rng::new(5);
        let mut idx: PlaceIndex<ScanContext, 20> = PlaceIndex::new(ScanContext::default());
        let mut keys = Vec::new();
        for i in 0..3000 {
            let d = synthetic(&mut rng);
            keys.push(<[f32; 20]>::try_from(d.ring_key.clone()).unwrap());
            idx.insert(i, d).unwrap();
        }
        idx.fit_keys();
        for _ in 0..20 {
            let q = synthetic(&mut rng);
            let key: [f32; 20] = q.ring_key.clone().try_into().unwrap();
            let found: Vec<usize> = idx
                .key_candidates(&key, 10, None)
                .iter()
                .map(|c| c.0)
                .collect();
            let mut all: Vec<(usize, f32)> = (0..idx.len())
                .map(|p| (p, keys::key_distance(&key, &keys[p])))
                .collect();
            all.sort_by(|a, b| a.1.total_cmp(&b.1));
            let linear: Vec<usize> = all[..10].iter().map(|c| c.0).collect();
            assert_eq!(found, linear);
        }
    }

    #[test]
    fn reads_side_by_side_come_back_in_order_and_fail_as_one() {
        use std::sync::{Condvar, Mutex};
        // every read waits until another is under way: reads one after
        // another would time out here
        let (inside, woke) = (Mutex::new(0usize), Condvar::new());
        let fetch = |id: u64| -> Result<u64> {
            let mut n = inside.lock().unwrap();
            *n += 1;
            woke.notify_all();
            let (n, wait) = woke
                .wait_timeout_while(n, std::time::Duration::from_secs(30), |n| *n < 2)
                .unwrap();
            drop(n);
            match wait.timed_out() {
                true => Err(Error::Internal("no other read was under way".into())),
                false if id == 13 => Err(Error::NotFound("keyframe 13".into())),
                false => Ok(id * 10),
            }
        };
        let ids: Vec<u64> = (0..40).rev().filter(|&i| i != 13).collect();
        let got = read_side_by_side(&ids, &fetch).unwrap();
        assert_eq!(got, ids.iter().map(|i| i * 10).collect::<Vec<_>>());
        let with_13: Vec<u64> = (0..20).collect();
        assert!(matches!(
            read_side_by_side(&with_13, &fetch),
            Err(Error::NotFound(_))
        ));
        // one read or none: on this thread
        assert_eq!(read_side_by_side(&[], &fetch).unwrap(), Vec::<u64>::new());
    }

    #[test]
    fn identical_keys_are_fine() {
        let mut idx: PlaceIndex<ScanContext, 20> = PlaceIndex::new(ScanContext::default());
        let d = ScanContext::default().describe(
            &crate::cloud::PointCloud::from_points(vec![[5.0, 0.0, 0.0]]),
            None,
        );
        for i in 0..2000 {
            idx.insert(i, d.clone()).unwrap();
        }
        idx.fit_keys();
        assert_eq!(idx.query(&d, QueryOptions::default()).len(), 5);
    }
}
