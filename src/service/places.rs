//! One map's place index, on [`crate::index`]: Scan Context's ring keys
//! or RING's invariant keys, the nearest each re-ranked by its exact
//! distance and verified by its coarse pose; or a learned map's NetVLAD
//! descriptors, ranked exhaustively. Beside it, where each indexed
//! keyframe sits in the map, for priors and answers.

use std::collections::HashMap;

use crate::cloud::PointCloud;
use crate::descriptor::code::{RingCode, ScanContextCode, VectorCode};
use crate::descriptor::ring;
use crate::descriptor::sector::SectorSearch;
use crate::descriptor::{
    DescriptorMetric, GlobalDescriptor, RING_KEY, Ring, RingDescriptor, SC_KEY, ScanContext,
    ScanContextDescriptor,
};
use crate::error::{Error, Result};
use crate::index::{Fetch, Neighbour, PlaceIndex, QueryOptions};
use crate::learned::{LearnedDescriptor, LearnedMetric};
use crate::pose::Pose;
use crate::sensor::view::AzimuthMask;
use crate::store::compact::Descriptors;
use crate::store::{IndexCode, KeyframeRecord, PlacedRecord};

use super::params::{DescriptorParams, MapParams};

/// The learned global descriptor's length.
const LEARNED_KEY: usize = 256;

/// Scan Context's key candidates a wanted result (at least 10): its ring
/// keys separate places less than RING's do.
const SC_CANDIDATES_A_RESULT: usize = 2;

/// The descriptors a map's index holds.
enum Places {
    ScanContext(Box<PlaceIndex<ScanContext, SC_KEY>>),
    Ring(Box<PlaceIndex<Ring, RING_KEY>>),
    Learned(Box<PlaceIndex<LearnedMetric, LEARNED_KEY>>),
}

/// A scan's handcrafted descriptor, the kind its map indexes.
#[derive(Clone)]
pub enum Handcrafted {
    ScanContext(ScanContextDescriptor),
    Ring(RingDescriptor),
}

impl Handcrafted {
    /// As a keyframe stores it: a RING map's Scan Context stays empty.
    pub fn stored(self) -> (ScanContextDescriptor, Option<RingDescriptor>) {
        match self {
            Handcrafted::ScanContext(d) => (d, None),
            Handcrafted::Ring(r) => (ScanContextDescriptor::default(), Some(r)),
        }
    }
}

/// What a query is looked up by: described before the index's lock is
/// taken (see [`MapIndex::describe`]).
#[derive(Clone)]
pub enum QueryKey {
    Handcrafted(Handcrafted),
    /// A partial view's handcrafted descriptor and the azimuths it saw:
    /// compared over those alone ([`crate::descriptor::sector`]).
    Partial(Handcrafted, AzimuthMask),
    /// The learned descriptor of the scan's features.
    Learned(Vec<f32>),
}

/// One map's index and the map poses of its keyframes.
pub struct MapIndex {
    places: Places,
    /// Keyframe id → (session, map pose), for indexed keyframes.
    placed: HashMap<u64, (u64, Pose)>,
}

impl MapIndex {
    pub fn new(params: &MapParams) -> MapIndex {
        let places = if params.learned_retrieval() {
            Places::Learned(Box::new(PlaceIndex::exhaustive(LearnedMetric)))
        } else {
            match &params.descriptor {
                DescriptorParams::ScanContext(c) => {
                    Places::ScanContext(Box::new(PlaceIndex::new(ScanContext::new(c.clone()))))
                }
                DescriptorParams::Ring(c) => {
                    Places::Ring(Box::new(PlaceIndex::new(Ring::new(c.clone()))))
                }
            }
        };
        MapIndex {
            places,
            placed: HashMap::new(),
        }
    }

    /// A scan's handcrafted descriptor, as a map of `params` indexes it
    /// (a keyframe's when it is stored, a query's). Made with no lock held: describing runs on the compute pool (Scan
    /// Context bins in parallel), and rayon work under the index's read
    /// lock deadlocked the server. The thread waiting for its parallel
    /// parts steals other tasks meanwhile, such as another request's
    /// read of the same lock, which then queues behind a waiting writer
    /// (a session completing) that waits for the first read: every
    /// relocalization of that map hung for good. (The index's reads are
    /// recursive since the same cycle came back through the re-rank: see
    /// `entry::read_index`.)
    pub fn describe(params: &MapParams, cloud: &PointCloud, pg: &[f32]) -> Handcrafted {
        match &params.descriptor {
            DescriptorParams::ScanContext(c) => {
                Handcrafted::ScanContext(ScanContext::new(c.clone()).describe(cloud, Some(pg)))
            }
            DescriptorParams::Ring(c) => {
                Handcrafted::Ring(Ring::new(c.clone()).describe(cloud, Some(pg)))
            }
        }
    }

    pub fn len(&self) -> usize {
        match &self.places {
            Places::ScanContext(i) => i.len(),
            Places::Ring(i) => i.len(),
            Places::Learned(i) => i.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn contains(&self, id: u64) -> bool {
        self.placed.contains_key(&id)
    }

    /// Where an indexed keyframe sits: its session and map pose.
    pub fn placed(&self, id: u64) -> Option<(u64, Pose)> {
        self.placed.get(&id).copied()
    }

    /// Indexes a keyframe.
    /// One already indexed is skipped. A RING map's keyframe is indexed by
    /// the code its placed record keeps; one written before codes were
    /// kept is coded here, and the code comes back for the store to keep
    /// ([`crate::store::Store::put_index_codes`]).
    pub fn push(&mut self, kf: PlacedRecord) -> Result<Option<IndexCode>> {
        if self.contains(kf.id) {
            return Ok(None);
        }
        let (id, at) = (kf.id, (kf.session, kf.map_pose()));
        let bad = |what: &str| Error::Store(format!("keyframe {id}: {what}"));
        let made = match &mut self.places {
            Places::ScanContext(i) => {
                let sc = &i.descriptor;
                let (code, key, made) = match kf.code {
                    Some(c) => {
                        let code = ScanContextCode::from_bytes(sc, &c.bytes)
                            .ok_or_else(|| bad(&code_size(&c, "Scan Context")))?;
                        (code, c.key, None)
                    }
                    None if kf.descriptor.desc.len() == sc.config.rings * sc.config.sectors => {
                        let (code, kept) = sc_code(&kf.descriptor);
                        (code, kept.key.clone(), Some(kept))
                    }
                    None => {
                        return Err(bad("a keyframe of a Scan Context map has no Scan Context"));
                    }
                };
                i.push_code(id, &key, code)?;
                made
            }
            Places::Ring(i) => {
                let (code, key, made) = match (kf.code, kf.ring) {
                    (Some(c), _) => {
                        let code = RingCode::from_bytes(&i.descriptor, &c.bytes)
                            .ok_or_else(|| bad(&code_size(&c, "RING")))?;
                        (code, c.key, None)
                    }
                    (None, Some(ring)) => {
                        let (code, kept) = ring_code(&i.descriptor, &ring);
                        (code, ring.key, Some(kept))
                    }
                    (None, None) => return Err(bad("a keyframe of a RING map has no RING")),
                };
                i.push_code(id, &key, code)?;
                made
            }
            Places::Learned(i) => {
                let (code, made) = match kf.code {
                    Some(c) => {
                        let code = VectorCode::from_bytes(&c.bytes, LEARNED_KEY)
                            .ok_or_else(|| bad(&code_size(&c, "learned descriptor")))?;
                        (code, None)
                    }
                    None if kf.global.len() == LEARNED_KEY
                        && kf.global.iter().all(|x| x.is_finite()) =>
                    {
                        let (code, kept) = learned_code(&kf.global);
                        (code, Some(kept))
                    }
                    None => {
                        return Err(bad(&format!(
                            "a learned descriptor of {} values, not {LEARNED_KEY}",
                            kf.global.len()
                        )));
                    }
                };
                i.push_code(id, &[], code)?;
                made
            }
        };
        self.placed.insert(id, at);
        Ok(made)
    }

    /// What the index will keep of a keyframe being added, for its placed
    /// record: the compact code of the descriptor the map retrieves by.
    pub fn code_of(&self, kf: &KeyframeRecord) -> Option<IndexCode> {
        match (&self.places, &kf.ring) {
            (Places::Ring(i), Some(ring)) => Some(ring_code(&i.descriptor, ring).1),
            (Places::ScanContext(_), _) if !kf.descriptor.desc.is_empty() => {
                Some(sc_code(&kf.descriptor).1)
            }
            (Places::Learned(_), _) if kf.global.len() == LEARNED_KEY => {
                Some(learned_code(&kf.global).1)
            }
            _ => None,
        }
    }

    /// Fits the key codes to the keys held ([`PlaceIndex::fit_keys`]).
    pub fn fit_keys(&mut self) {
        match &mut self.places {
            Places::ScanContext(i) => i.fit_keys(),
            Places::Ring(i) => i.fit_keys(),
            Places::Learned(_) => {}
        }
    }

    /// The invariant key a keyframe's descriptor is indexed by (Scan
    /// Context's ring key, RING's per-frequency means).
    pub fn key_of(params: &MapParams, kf: &crate::store::KeyframeRecord) -> Vec<f32> {
        match &params.descriptor {
            DescriptorParams::ScanContext(c) => {
                ScanContext::new(c.clone()).key(&kf.descriptor).to_vec()
            }
            DescriptorParams::Ring(_) => (kf.ring.as_ref().map(|r| &r.key))
                .or(kf.index_code.as_ref().map(|c| &c.key))
                .cloned()
                .unwrap_or_default(),
        }
    }

    /// The `k` nearest by the verified distance, among the keyframes
    /// within `radius` of `near` when a prior gives them (searched
    /// exhaustively then: a radius leaves few). `fetch` reads a
    /// keyframe's exact descriptors (the store's), for the few its
    /// compact code ranks best.
    pub fn query(
        &self,
        key: QueryKey,
        (k, near): (usize, Option<(nalgebra::Vector3<f64>, f64)>),
        fetch: Fetch<'_, Descriptors>,
    ) -> Result<Vec<Neighbour>> {
        let far = near.map(|(at, radius)| {
            move |id: u64| {
                self.placed
                    .get(&id)
                    .is_none_or(|(_, q)| (q.0.translation.vector - at).norm() > radius)
            }
        });
        let exclude = far.as_ref().map(|f| f as &(dyn Fn(u64) -> bool + Sync));
        self.query_with(key, k, (exclude, exclude.is_some()), fetch)
    }

    /// As [`MapIndex::query`], leaving out the ids `exclude` says, through
    /// the key pass (a session's own keyframes near in time, for its loop
    /// closures: most of them are allowed, so a search of everything
    /// would be wasted).
    pub fn query_excluding(
        &self,
        key: QueryKey,
        k: usize,
        exclude: &(dyn Fn(u64) -> bool + Sync),
        fetch: Fetch<'_, Descriptors>,
    ) -> Result<Vec<Neighbour>> {
        self.query_with(key, k, (Some(exclude), false), fetch)
    }

    fn query_with(
        &self,
        key: QueryKey,
        k: usize,
        (exclude, brute_force): (Option<&(dyn Fn(u64) -> bool + Sync)>, bool),
        fetch: Fetch<'_, Descriptors>,
    ) -> Result<Vec<Neighbour>> {
        let sc = |id: u64| fetch(id).map(|d| d.descriptor);
        let ring = |id: u64| {
            fetch(id)?
                .ring
                .ok_or_else(|| Error::Store(format!("keyframe {id} of a RING map has no RING")))
        };
        match (&self.places, key) {
            (Places::ScanContext(i), QueryKey::Handcrafted(Handcrafted::ScanContext(d))) => {
                let wide = (k * SC_CANDIDATES_A_RESULT).max(10);
                verified(i, &d, (k, wide, k), (exclude, brute_force), &sc)
            }
            (Places::Ring(i), QueryKey::Handcrafted(Handcrafted::Ring(d))) => {
                let knobs = (k, ring::KEY_CANDIDATES, ring::VERIFIED);
                verified(i, &d, knobs, (exclude, brute_force), &ring)
            }
            (Places::ScanContext(i), QueryKey::Partial(Handcrafted::ScanContext(d), mask)) => {
                ScanContext::sector_search(i, &d, (mask, k), exclude, brute_force, &sc)
            }
            (Places::Ring(i), QueryKey::Partial(Handcrafted::Ring(d), mask)) => {
                Ring::sector_search(i, &d, (mask, k), exclude, brute_force, &ring)
            }
            (Places::Learned(i), QueryKey::Learned(q)) => {
                let learned = |id: u64| fetch(id).map(|d| LearnedDescriptor(d.global));
                verified(
                    i,
                    &LearnedDescriptor(q),
                    (k, k, k),
                    (exclude, true),
                    &learned,
                )
            }
            _ => Err(Error::Internal(
                "a query described for the other kind of index".into(),
            )),
        }
    }
}

/// A RING's compact code, made once: as the index keeps it, and as the
/// placed record keeps it (with the key it is searched by).
fn ring_code(ring: &Ring, d: &RingDescriptor) -> (RingCode, IndexCode) {
    let code = RingCode::of(ring, d);
    let kept = IndexCode {
        key: d.key.clone(),
        bytes: code.bytes().to_vec(),
    };
    (code, kept)
}

/// A Scan Context's code, made once: as the index keeps it, and as the
/// placed record keeps it, with its ring key.
fn sc_code(d: &ScanContextDescriptor) -> (ScanContextCode, IndexCode) {
    let code = ScanContextCode::of(d);
    let kept = IndexCode {
        key: d.ring_key.clone(),
        bytes: code.bytes().to_vec(),
    };
    (code, kept)
}

/// A learned descriptor's code, made once, as the index and the placed
/// record keep it: no key, its index searching none.
fn learned_code(global: &[f32]) -> (VectorCode, IndexCode) {
    let code = VectorCode::of(global);
    let kept = IndexCode {
        key: Vec::new(),
        bytes: code.bytes().to_vec(),
    };
    (code, kept)
}

/// Why a placed record's code is not this map's.
fn code_size(c: &IndexCode, of: &str) -> String {
    format!(
        "an index code of {} bytes, not this map's {of}'s",
        c.bytes.len()
    )
}

/// The top-k of a handcrafted index by the verified distance, with their
/// coarse poses: `candidates` from the key, re-ranked by the exact
/// distance, the best `verify` of those verified; or every allowed entry
/// ranked (`brute_force`: a prior's radius leaves few).
fn verified<G: DescriptorMetric, const K: usize>(
    index: &PlaceIndex<G, K>,
    query: &G::Descriptor,
    (k, candidates, verify): (usize, usize, usize),
    (exclude, brute_force): (Option<&(dyn Fn(u64) -> bool + Sync)>, bool),
    fetch: Fetch<'_, G::Descriptor>,
) -> Result<Vec<Neighbour>> {
    let opts = QueryOptions {
        k,
        candidates: candidates.max(k),
        exclude,
    };
    index.query_verified(query, opts, brute_force, verify.max(k), fetch)
}

impl QueryKey {
    /// What a stored keyframe is looked up by, as a map of `params`
    /// indexes it (`learned`: by its model's descriptor): the query key
    /// of a keyframe that closes a loop. A RING is read through `fetch`
    /// (the payload's) when the placed record keeps only its code.
    pub fn of_placed(
        params: &MapParams,
        learned: bool,
        kf: &PlacedRecord,
        fetch: Fetch<'_, Descriptors>,
    ) -> Result<QueryKey> {
        if learned {
            return Ok(QueryKey::Learned(match kf.global.is_empty() {
                true => fetch(kf.id)?.global,
                false => kf.global.clone(),
            }));
        }
        Ok(QueryKey::Handcrafted(match &params.descriptor {
            DescriptorParams::ScanContext(_) if kf.descriptor.desc.is_empty() => {
                Handcrafted::ScanContext(fetch(kf.id)?.descriptor)
            }
            DescriptorParams::ScanContext(_) => Handcrafted::ScanContext(kf.descriptor.clone()),
            DescriptorParams::Ring(_) => {
                let ring = match &kf.ring {
                    Some(r) => Some(r.clone()),
                    None => fetch(kf.id)?.ring,
                };
                Handcrafted::Ring(ring.ok_or_else(|| {
                    Error::Store(format!("keyframe {} of a RING map has no RING", kf.id))
                })?)
            }
        }))
    }
}
