//! What both stores promise, checked on each: one suite, run once on sled
//! and once on a real PostgreSQL (a throwaway cluster, see
//! `common/postgres.rs`), so the backends cannot drift apart. Each case is
//! a plain function of a [`Backend`]; `conformance!` makes a test of it
//! per backend (`conformance::sled::…`, `conformance::postgres::…`).

use std::sync::Arc;

use crate::common;
use crate::store::keyframe;

use placemap::error::Error;
use placemap::pose::Pose;
use placemap::service::{MapService, Paging, ServiceConfig};
use placemap::store::{
    AnchorRecord, AnchorState, Frame, KeyframeRecord, LoopClosureRecord, LoopClosures, PgStore,
    QueryLogEntry, SledStore, Store, StoreConfig,
};

/// One store to run a case on. sled lets one handle at a time open its
/// folder, so a case drops its handle before it asks for another.
pub enum Backend {
    Sled(tempfile::TempDir),
    Postgres(String),
}

impl Backend {
    pub fn sled() -> Option<Backend> {
        Some(Backend::Sled(tempfile::tempdir().unwrap()))
    }

    /// A fresh database on the shared cluster (None: skipped, outside CI).
    pub fn postgres() -> Option<Backend> {
        common::postgres::database().map(Backend::Postgres)
    }

    pub fn config(url: &str) -> StoreConfig {
        StoreConfig {
            url: Some(url.to_string()),
            ..Default::default()
        }
    }

    /// A new handle on the same store.
    pub fn store(&self) -> Arc<dyn Store> {
        match self {
            Backend::Sled(d) => {
                // sled lets go of its folder's lock when its flusher thread
                // ends, a moment after the last handle is dropped: a reopen
                // at once failed here once, under load
                let t = std::time::Instant::now();
                loop {
                    match SledStore::open(d.path()) {
                        Ok(s) => break Arc::new(s),
                        Err(e) if t.elapsed() > std::time::Duration::from_secs(5) => {
                            panic!("reopening the sled store: {e}")
                        }
                        Err(_) => std::thread::sleep(std::time::Duration::from_millis(20)),
                    }
                }
            }
            Backend::Postgres(url) => Arc::new(PgStore::open(&Backend::config(url)).unwrap()),
        }
    }

    /// A service over a new handle, its indexes rebuilt from the store.
    pub fn service(&self) -> MapService {
        self.service_with(&ServiceConfig::default())
    }

    pub fn service_with(&self, config: &ServiceConfig) -> MapService {
        MapService::open_store(self.store(), config).unwrap()
    }
}

macro_rules! conformance {
    ($($case:ident),* $(,)?) => {
        mod sled {
            $( #[test] fn $case() { super::$case(&super::Backend::sled().unwrap()) } )*
        }
        mod postgres {
            $( #[test] fn $case() {
                if let Some(b) = super::Backend::postgres() { super::$case(&b) }
            } )*
        }
    };
}

conformance!(
    maps_sessions_and_keyframes_survive_a_reopen,
    ingest_query_relocalize_and_restart,
    a_session_completing_while_keyframes_arrive_counts_every_one,
    listings_page_by_cursor_and_digests_verify,
    an_incomplete_session_is_never_indexed,
    the_query_log_pages_newest_first,
    service_maps_serves_only_the_maps_its_globs_match,
    an_anchoring_result_is_written_at_once_and_survives_a_reopen,
    an_odometry_session_is_anchored_onto_the_map_and_answers_in_it,
    placed_records_keep_index_codes_and_older_ones_are_given_theirs,
    scan_context_and_learned_maps_keep_codes_and_older_records_are_given_theirs,
);

/// A RING map's placed records keep the index's compact code, not the
/// RING (the payload keeps that); records written before codes get theirs
/// when a server first indexes them, and answer as before.
fn placed_records_keep_index_codes_and_older_ones_are_given_theirs(b: &Backend) {
    use placemap::descriptor::code::RingCode;
    let (map, new) = {
        let svc = b.service();
        svc.create_map("codes", "hdl64").unwrap();
        let s = svc.start_session("codes", "new").unwrap().id;
        let new: Vec<u64> = (1..=3)
            .map(|k| {
                let cloud = small_cloud(k);
                svc.add_keyframe("codes", s, &cloud, Pose::identity(), k as f64)
                    .unwrap()
                    .id
            })
            .collect();
        svc.complete_session("codes", s).unwrap();
        (svc.setup("codes").unwrap().map_id(), new)
    };
    // the same keyframes as an older build stored them: the placed record
    // with its RING and no code. The RING is the payload's, at f16's
    // precision (an older build's placed record kept the f32 it was made
    // from, so there the codes come out byte-equal)
    let mut held = std::collections::HashMap::new();
    let (old, digests) = {
        let store = b.store();
        let old = older_copies(&*store, map, &new);
        let mut digests = Vec::new();
        for p in store.placed(map).unwrap() {
            let fresh = new.contains(&p.id);
            assert_eq!(
                (p.code.is_some(), p.ring.is_none()),
                (fresh, fresh),
                "{}",
                p.id
            );
            if let Some(ring) = p.ring {
                held.insert(p.id, ring);
            }
            digests.push((p.id, p.digest));
        }
        (old, digests)
    };
    // a restart indexes the old ones from their RINGs and keeps their
    // codes; each scan answers with its keyframe and its twin, at 0
    {
        let svc = b.service();
        assert_eq!(svc.map("codes").unwrap().indexed_keyframes, 6);
        for (k, (n, o)) in new.iter().zip(&old).enumerate() {
            let found = svc
                .query("codes", &small_cloud(k as u64 + 1), Some(2))
                .unwrap();
            let mut ids: Vec<u64> = found.iter().map(|c| c.keyframe).collect();
            ids.sort();
            assert_eq!(ids, [*n, *o]);
            assert!(found.iter().all(|c| c.score < 1e-3), "{found:?}");
        }
    }
    let store = b.store();
    let placed: std::collections::HashMap<u64, _> = (store.placed(map).unwrap().into_iter())
        .map(|p| (p.id, p))
        .collect();
    let ring = placemap::descriptor::Ring::default();
    for (n, o) in new.iter().zip(&old) {
        let (n, o, held) = (&placed[n], &placed[o], &held[o]);
        assert!(o.ring.is_none() && o.code.is_some());
        let (oc, nc) = (o.code.as_ref().unwrap(), n.code.as_ref().unwrap());
        let made = RingCode::of(&ring, held);
        assert_eq!(
            (&oc.key, oc.bytes.as_slice()),
            (&held.key, made.bytes()),
            "the code made at start-up is the code of the RING the record held"
        );
        // the one made at ingest coded the same RING before its rounding
        let at_ingest = RingCode::from_bytes(&ring, &nc.bytes).unwrap();
        let (d, _) = at_ingest.distance(&ring, held);
        assert!(d < 1e-3, "the ingest code is {d} from the RING held");
        assert_eq!(nc.bytes.len(), oc.bytes.len());
    }
    let now: Vec<_> = digests
        .iter()
        .map(|(id, _)| (*id, placed[id].digest.clone()))
        .collect();
    assert_eq!(now, digests, "keeping the codes moved no digest");
}

/// Copies of keyframes `new` as an older build stored them, with no index
/// code, in a complete session of their own; their ids.
fn older_copies(store: &dyn Store, map: u64, new: &[u64]) -> Vec<u64> {
    let older = store.create_session(map, "old", Frame::Map).unwrap().id;
    let old = new
        .iter()
        .map(|&id| {
            let mut kf = store.keyframe(map, id).unwrap();
            (kf.id, kf.session, kf.index_code) = (store.next_id().unwrap(), older, None);
            store.add_keyframe(&kf).unwrap();
            kf.id
        })
        .collect();
    store.complete_session(map, older).unwrap();
    old
}

/// Scan Context and learned maps keep their descriptors' compact codes in
/// their placed records, as RING maps do, and nothing else of the
/// descriptors (the payload keeps them whole); records written before get
/// theirs when a server first indexes them. The payload keeps these
/// descriptors in f32, so the codes made at start-up are the ingest's,
/// byte for byte.
fn scan_context_and_learned_maps_keep_codes_and_older_records_are_given_theirs(b: &Backend) {
    use placemap::descriptor::DescriptorKind;
    let Some(drive) = common::Drive::new() else {
        return;
    };
    // three places of a real drive: Scan Context cannot tell the small
    // clouds' random points apart
    let clouds: Vec<_> = [0usize, 60, 120].map(|i| drive.scan(i).1).into();
    let model = ServiceConfig {
        model: Some("default".into()),
        retrieval: placemap::service::Retrieval::Netvlad,
        ..Default::default()
    };
    for (name, learned) in [("sc", false), ("learned", true)] {
        let service = || match learned {
            true => b.service_with(&model),
            false => b.service(),
        };
        let (map, new) = {
            let svc = service();
            match learned {
                true => svc.create_map(name, "hdl64"),
                false => {
                    svc.create_map_with(name, Some("hdl64"), Some(DescriptorKind::ScanContext))
                }
            }
            .unwrap();
            assert_eq!(svc.map(name).unwrap().params.learned_retrieval(), learned);
            let s = svc.start_session(name, "new").unwrap().id;
            let new: Vec<u64> = (clouds.iter().enumerate())
                .map(|(k, cloud)| {
                    (svc.add_keyframe(name, s, cloud, Pose::identity(), k as f64))
                        .unwrap()
                        .id
                })
                .collect();
            svc.complete_session(name, s).unwrap();
            (svc.setup(name).unwrap().map_id(), new)
        };
        let old = {
            let store = b.store();
            for p in store.placed(map).unwrap() {
                let c = p
                    .code
                    .as_ref()
                    .unwrap_or_else(|| panic!("{name} {}: no code", p.id));
                // i8 values and one f32 step: a quarter of the f32 descriptor
                let values = if learned { 256 } else { 20 * 60 };
                assert_eq!(c.bytes.len(), 4 + values, "{name}");
                assert_eq!(c.key.len(), if learned { 0 } else { 20 }, "{name}");
                assert!(p.descriptor.desc.is_empty() && p.global.is_empty() && p.ring.is_none());
            }
            let old = older_copies(&*store, map, &new);
            for p in store.placed(map).unwrap() {
                if old.contains(&p.id) {
                    assert!(p.code.is_none());
                    assert_eq!(p.descriptor.desc.is_empty(), learned, "{name}");
                    assert_eq!(p.global.is_empty(), !learned, "{name}");
                }
            }
            old
        };
        // a restart codes the old ones; each scan finds its keyframe and
        // its twin first, at 0, and they rank every other one after them
        {
            let svc = service();
            assert_eq!(svc.map(name).unwrap().indexed_keyframes, 6);
            for (k, (n, o)) in new.iter().zip(&old).enumerate() {
                let found = svc.query(name, &clouds[k], Some(6)).unwrap();
                assert_eq!(found.len(), 6, "{name}");
                let mut ids: Vec<u64> = found[..2].iter().map(|c| c.keyframe).collect();
                ids.sort();
                assert_eq!(ids, [*n, *o], "{name}: {found:?}");
                assert!(
                    found[..2].iter().all(|c| c.score < 1e-4),
                    "{name}: {found:?}"
                );
                assert!(found[1].score < found[2].score, "{name}: {found:?}");
            }
        }
        let placed: std::collections::HashMap<u64, _> = (b.store().placed(map).unwrap())
            .into_iter()
            .map(|p| (p.id, p))
            .collect();
        for (n, o) in new.iter().zip(&old) {
            let (n, o) = (&placed[n], &placed[o]);
            assert!(
                o.descriptor.desc.is_empty() && o.global.is_empty(),
                "{name}"
            );
            assert_eq!(
                o.code, n.code,
                "{name}: the code made at start-up is the ingest's"
            );
        }
    }
}

fn pose_error(a: &[f64; 12], b: &Pose) -> (f64, f64) {
    let e = b.inverse() * Pose::from_kitti(a);
    (e.rotation_angle_deg(), e.translation().norm())
}

/// A small cloud the whole pipeline takes (ground, a wall, a post), seeded.
fn small_cloud(seed: u64) -> placemap::PointCloud {
    let mut rng = placemap::rng::Rng::new(seed);
    let mut points = Vec::new();
    for _ in 0..6000 {
        let (x, y) = (rng.range(-20.0, 20.0), rng.range(-20.0, 20.0));
        points.push([x, y, -1.7]);
    }
    for _ in 0..3000 {
        let (x, z) = (rng.range(-15.0, 15.0), rng.range(-1.7, 2.3));
        points.push([x, 8.0 + x * 0.1, z]);
    }
    for _ in 0..1000 {
        let (a, z) = (rng.range(0.0, 6.3), rng.range(-1.7, 3.3));
        points.push([-6.0 + 0.3 * a.cos(), 3.0 + 0.3 * a.sin(), z]);
    }
    placemap::PointCloud::from_points(points)
}

fn maps_sessions_and_keyframes_survive_a_reopen(b: &Backend) {
    let (map_id, session_id, ids) = {
        let store = b.store();
        let map = store.create_map("kitti-00", "hdl64", "").unwrap();
        assert!(matches!(
            store.create_map("kitti-00", "hdl64", ""),
            Err(Error::AlreadyExists(_))
        ));
        assert!(matches!(
            store.create_map("a/b", "hdl64", ""),
            Err(Error::InvalidArgument(_))
        ));
        let s = store.create_session(map.id, "test", Frame::Map).unwrap();
        let mut ids = Vec::new();
        for k in 0..3 {
            let kf = keyframe(store.as_ref(), map.id, s.id, k);
            ids.push(kf.id);
            let (after, digest) = store.add_keyframe(&kf).unwrap();
            assert_eq!(after.keyframes, k + 1);
            // the digest it answers is the stored bytes' own
            assert_eq!(digest, store.keyframe_digest(map.id, kf.id).unwrap());
        }
        assert!(!store.session(map.id, s.id).unwrap().complete);
        store.complete_session(map.id, s.id).unwrap();
        // a complete session takes no more keyframes
        let late = keyframe(store.as_ref(), map.id, s.id, 9);
        assert!(matches!(
            store.add_keyframe(&late),
            Err(Error::InvalidArgument(_))
        ));
        // nor does a session that does not exist
        let stray = keyframe(store.as_ref(), map.id, 12345, 9);
        assert!(matches!(
            store.add_keyframe(&stray),
            Err(Error::NotFound(_))
        ));
        (map.id, s.id, ids)
    };
    // a fresh handle: everything acknowledged is there
    let store = b.store();
    let maps = store.maps().unwrap();
    assert_eq!(maps.len(), 1);
    assert_eq!(maps[0].name, "kitti-00");
    let s = store.session(map_id, session_id).unwrap();
    assert!(s.complete);
    assert_eq!(s.keyframes, 3);
    assert_eq!(store.session_keyframes(map_id, session_id).unwrap(), ids);
    let kfs: Vec<KeyframeRecord> = store
        .placed(map_id)
        .unwrap()
        .iter()
        .map(|p| store.keyframe(map_id, p.id).unwrap())
        .collect();
    assert_eq!(kfs.iter().map(|k| k.id).collect::<Vec<_>>(), ids);
    assert_eq!(kfs[1], store.keyframe(map_id, ids[1]).unwrap());
    assert_eq!(kfs[2].pose[3], 2.0);
    // deleting the map takes its sessions and keyframes with it
    store.delete_map("kitti-00").unwrap();
    assert!(matches!(store.map("kitti-00"), Err(Error::NotFound(_))));
    assert!(store.sessions(map_id).unwrap().is_empty());
    assert!(store.placed(map_id).unwrap().is_empty());
    assert!(matches!(
        store.keyframe(map_id, ids[0]),
        Err(Error::NotFound(_))
    ));
    assert!(matches!(
        store.delete_map("kitti-00"),
        Err(Error::NotFound(_))
    ));
}

fn ingest_query_relocalize_and_restart(b: &Backend) {
    // the binary's one drive: the same world (KITTI 00, HDL-64, seed 0)
    let Some(drive) = common::Drive::new() else {
        return;
    };
    let t = &drive.traj;
    let scan = |i: usize| drive.scan(i);
    let held_out = 62;
    let truth = drive.pose(held_out);
    let first_answer = {
        let svc = b.service();
        svc.create_map("sim-00", "hdl64").unwrap();
        assert!(matches!(
            svc.create_map("sim-00", "hdl64"),
            Err(Error::AlreadyExists(_))
        ));
        assert!(matches!(
            svc.create_map("other", "velodyne-9000"),
            Err(Error::InvalidArgument(_))
        ));
        let s = svc.start_session("sim-00", "test").unwrap();
        let mut ids = Vec::new();
        for i in (0..=120).step_by(10) {
            let (pose, cloud) = scan(i);
            ids.push(
                svc.add_keyframe("sim-00", s.id, &cloud, pose, t.time(i))
                    .unwrap()
                    .id,
            );
        }
        // nothing is indexed until the session completes
        assert_eq!(svc.map("sim-00").unwrap().indexed_keyframes, 0);
        let (_, q) = scan(held_out);
        assert!(matches!(
            svc.relocalize("sim-00", &q, Some(3)),
            Err(Error::NotFound(_))
        ));
        svc.complete_session("sim-00", s.id).unwrap();
        assert_eq!(svc.map("sim-00").unwrap().indexed_keyframes, ids.len());
        // bad k, unknown map
        assert!(matches!(
            svc.query("sim-00", &q, Some(0)),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            svc.query("sim-00", &q, Some(10_000)),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            svc.query("nope", &q, Some(3)),
            Err(Error::NotFound(_))
        ));
        // the held-out scan sits between keyframes 60 and 70
        let found = svc.query("sim-00", &q, Some(3)).unwrap();
        assert_eq!(found.len(), 3);
        assert!(
            found[..2]
                .iter()
                .any(|c| c.keyframe == ids[6] || c.keyframe == ids[7]),
            "{found:?}"
        );
        let r = svc.relocalize("sim-00", &q, Some(3)).unwrap();
        let (rot, te) = pose_error(&r.pose, &truth);
        assert!(rot < 1.0 && te < 0.3, "{rot}° {te} m: {r:?}");
        assert!(r.confidence > 0.5, "{r:?}");
        assert_eq!(r.alternatives.len(), 2);
        r
    };
    // a restart: the index comes back from the store, and so does the answer
    let svc = b.service();
    assert_eq!(svc.opened.1, 13);
    let maps = svc.maps();
    assert_eq!(maps.len(), 1);
    assert_eq!(maps[0].indexed_keyframes, 13);
    assert!(svc.sessions("sim-00").unwrap()[0].complete);
    let (_, q) = scan(held_out);
    let r = svc.relocalize("sim-00", &q, Some(3)).unwrap();
    assert_eq!(r.keyframe, first_answer.keyframe);
    let (rot, te) = pose_error(&r.pose, &truth);
    assert!(rot < 1.0 && te < 0.3, "after restart: {rot}° {te} m");
    svc.delete_map("sim-00").unwrap();
    assert!(svc.maps().is_empty());
    assert!(matches!(svc.map("sim-00"), Err(Error::NotFound(_))));
}

fn a_session_completing_while_keyframes_arrive_counts_every_one(b: &Backend) {
    let store = b.store();
    let map = store.create_map("m", "hdl64", "").unwrap();
    let record = |store: &dyn Store, session: u64| KeyframeRecord {
        id: store.next_id().unwrap(),
        map: map.id,
        session,
        pose: Pose::identity().to_kitti(),
        time: 0.0,
        descriptor: Default::default(),
        keypoints: vec![[0.0; 3]],
        features: vec![1.0],
        dim: 1,
        ground_prob: vec![0.0],
        cloud: vec![[0.0; 3]],
        normals: vec![[0.0, 0.0, 1.0]],
        global: Vec::new(),
        ring: None,
        index_code: None,
    };
    for trial in 0..30 {
        let s = store.create_session(map.id, "race", Frame::Map).unwrap();
        let adders: Vec<_> = (0..3)
            .map(|_| {
                let store = store.clone();
                let kf = (0..4)
                    .map(|_| record(store.as_ref(), s.id))
                    .collect::<Vec<_>>();
                std::thread::spawn(move || {
                    kf.iter()
                        .filter(|kf| store.add_keyframe(kf).is_ok())
                        .count() as u64
                })
            })
            .collect();
        std::thread::sleep(std::time::Duration::from_micros(200 * (trial % 5)));
        let completed = store.complete_session(map.id, s.id).unwrap();
        let acked: u64 = adders.into_iter().map(|t| t.join().unwrap()).sum();
        let now = store.session(map.id, s.id).unwrap();
        let listed = store.session_keyframes(map.id, s.id).unwrap().len() as u64;
        assert!(now.complete, "trial {trial}");
        assert_eq!(now.keyframes, acked, "trial {trial}: the count lost an add");
        assert_eq!(listed, acked, "trial {trial}");
        assert!(completed.keyframes <= acked, "trial {trial}");
        // a keyframe for a complete session is refused, not counted
        let late = store.add_keyframe(&record(store.as_ref(), s.id));
        assert!(matches!(late, Err(Error::InvalidArgument(_))), "{late:?}");
    }
}

fn listings_page_by_cursor_and_digests_verify(b: &Backend) {
    let svc = b.service();
    svc.create_map("m", "hdl64").unwrap();
    let mut sessions = Vec::new();
    let mut acked = Vec::new();
    for s in 0..3 {
        let session = svc.start_session("m", "test").unwrap();
        for k in 0..3 {
            let cloud = small_cloud(s * 10 + k);
            let pose = Pose::from_parts(
                nalgebra::Vector3::new(k as f64, s as f64, 0.0),
                nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1 * k as f64),
            );
            acked.push(
                svc.add_keyframe("m", session.id, &cloud, pose, k as f64)
                    .unwrap(),
            );
        }
        sessions.push(session.id);
    }
    let page = |cursor: Option<String>| Paging {
        cursor,
        limit: Some(2),
    };
    let first = svc.sessions_page("m", &page(None)).unwrap();
    assert_eq!(
        first.items.iter().map(|s| s.id).collect::<Vec<_>>(),
        sessions[..2]
    );
    let rest = svc
        .sessions_page("m", &page(first.next_cursor.clone()))
        .unwrap();
    assert_eq!(
        rest.items.iter().map(|s| s.id).collect::<Vec<_>>(),
        sessions[2..]
    );
    assert!(rest.next_cursor.is_none());
    let kfs = svc
        .session_keyframes("m", sessions[1], &page(None), true)
        .unwrap();
    assert_eq!(kfs.items.len(), 2);
    let more = svc
        .session_keyframes("m", sessions[1], &page(kfs.next_cursor.clone()), true)
        .unwrap();
    let listed: Vec<_> = kfs.items.iter().chain(&more.items).collect();
    for (entry, added) in listed.iter().zip(&acked[3..6]) {
        assert_eq!(entry.id, added.id);
        assert_eq!(entry.digest, added.digest, "the digest acknowledged");
        assert_eq!(
            entry.verified,
            Some(true),
            "re-hashed from the bytes read now"
        );
        assert!(!entry.indexed, "the session is not complete");
    }
    let one = svc.keyframe_with("m", acked[4].id, true).unwrap();
    assert_eq!(
        (one.digest.as_str(), one.verified),
        (acked[4].digest.as_str(), Some(true))
    );
    let maps = svc.maps_page(&page(None)).unwrap();
    assert_eq!(maps.items.len(), 1);
    assert!(matches!(
        svc.session_keyframes("m", 999_999, &page(None), false),
        Err(Error::NotFound(_))
    ));
}

fn an_incomplete_session_is_never_indexed(b: &Backend) {
    let (done, open) = {
        let svc = b.service();
        svc.create_map("m", "hdl64").unwrap();
        let add = |s: u64, k: u64| {
            svc.add_keyframe("m", s, &small_cloud(k), Pose::identity(), 0.0)
                .unwrap()
                .id
        };
        let done = svc.start_session("m", "done").unwrap().id;
        let open = svc.start_session("m", "broken upload").unwrap().id;
        let ids = [add(done, 1), add(open, 2), add(done, 3)];
        assert_eq!(svc.map("m").unwrap().indexed_keyframes, 0);
        let s = svc.complete_session("m", done).unwrap();
        assert_eq!((s.keyframes, s.complete), (2, true));
        assert_eq!(svc.map("m").unwrap().indexed_keyframes, 2);
        assert!(svc.keyframe("m", ids[0]).unwrap().indexed);
        assert!(!svc.keyframe("m", ids[1]).unwrap().indexed);
        (done, open)
    };
    // a restart (another replica, for postgres) rebuilds the same
    let svc = b.service();
    assert_eq!(svc.map("m").unwrap().indexed_keyframes, 2);
    let sessions = svc.sessions("m").unwrap();
    let state: Vec<(u64, bool, u64)> = sessions
        .iter()
        .map(|s| (s.id, s.complete, s.keyframes))
        .collect();
    assert_eq!(state, [(done, true, 2), (open, false, 1)]);
    svc.delete_map("m").unwrap();
    assert!(matches!(svc.map("m"), Err(Error::NotFound(_))));
    drop(svc);
    assert!(b.service().maps().is_empty());
}

/// Logs `n` queries whose times are 0, 1, ...
pub fn log_queries(store: &dyn Store, n: u64) {
    for i in 0..n {
        store
            .log_query(QueryLogEntry {
                seq: 0,
                time: i as f64,
                map: "m".into(),
                kind: "query".into(),
                k: 5,
                best: Some((i, 0.1)),
                ms: 1.0,
                pose: None,
            })
            .unwrap();
    }
}

fn the_query_log_pages_newest_first(b: &Backend) {
    let store = b.store();
    log_queries(store.as_ref(), 8);
    let page = store.queries(None, 3).unwrap();
    assert_eq!(
        page.iter().map(|q| q.time).collect::<Vec<_>>(),
        [7.0, 6.0, 5.0]
    );
    let next = store.queries(Some(page[2].seq), 3).unwrap();
    assert_eq!(
        next.iter().map(|q| q.time).collect::<Vec<_>>(),
        [4.0, 3.0, 2.0]
    );
    assert!(page[0].seq > page[2].seq && page[2].seq > next[0].seq);
}

fn service_maps_serves_only_the_maps_its_globs_match(b: &Backend) {
    {
        let svc = b.service();
        svc.create_map("eu-berlin", "hdl64").unwrap();
        svc.create_map("us-austin", "hdl64").unwrap();
    }
    let eu = b.service_with(&ServiceConfig {
        maps: vec!["eu-*".into()],
        ..Default::default()
    });
    let names: Vec<String> = eu.maps().into_iter().map(|m| m.name).collect();
    assert_eq!(names, ["eu-berlin"]);
    match eu.map("us-austin") {
        Err(Error::NotFound(why)) => assert!(why.contains("service.maps"), "{why}"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        eu.create_map("us-denver", "hdl64"),
        Err(Error::InvalidArgument(_))
    ));
    eu.create_map("eu-paris", "hdl64").unwrap();
}

fn an_anchoring_result_is_written_at_once_and_survives_a_reopen(b: &Backend) {
    let (map, odo, flat, ids) = {
        let store = b.store();
        let map = store.create_map("m", "hdl64", "").unwrap();
        let flat = store
            .create_session(map.id, "map frame", Frame::Map)
            .unwrap();
        assert!(flat.anchor.is_none());
        let odo = store
            .create_session(map.id, "drive", Frame::Odometry)
            .unwrap();
        assert_eq!(odo.frame(), Frame::Odometry);
        assert_eq!(odo.anchor.as_ref().unwrap().state, AnchorState::Pending);
        let mut ids = Vec::new();
        for k in 0..3 {
            let kf = keyframe(store.as_ref(), map.id, odo.id, k);
            ids.push(kf.id);
            store.add_keyframe(&kf).unwrap();
            // an odometry session's keyframe keeps its uploaded pose
            let placed = store.placed_one(map.id, kf.id).unwrap();
            assert_eq!(placed.odometry, Some(kf.pose));
        }
        let kf = keyframe(store.as_ref(), map.id, flat.id, 0);
        store.add_keyframe(&kf).unwrap();
        assert_eq!(store.placed_one(map.id, kf.id).unwrap().odometry, None);
        // a complete odometry session is not indexable until anchored
        let done = store.complete_session(map.id, odo.id).unwrap();
        assert!(done.complete && !done.indexable());
        // a map-frame session has no anchoring to set
        assert!(matches!(
            store.set_anchor(map.id, flat.id, &AnchorRecord::pending()),
            Err(Error::Conflict(_))
        ));
        assert!(matches!(
            store.set_anchor(map.id, 999_999, &AnchorRecord::pending()),
            Err(Error::NotFound(_))
        ));
        let running = AnchorRecord {
            state: AnchorState::Running,
            runs: 1,
            ..AnchorRecord::pending()
        };
        assert_eq!(
            store.set_anchor(map.id, odo.id, &running).unwrap().anchor,
            Some(running.clone())
        );
        (map.id, odo.id, flat.id, ids)
    };
    let store = b.store();
    assert_eq!(
        store.session(map, odo).unwrap().anchor.unwrap().state,
        AnchorState::Running
    );
    assert!(store.loop_closures(map, odo).unwrap().0.is_empty());
    let moved = |k: u64| -> [f64; 12] {
        [
            1.0,
            0.0,
            0.0,
            100.0 + k as f64,
            0.0,
            1.0,
            0.0,
            5.0,
            0.0,
            0.0,
            1.0,
            0.0,
        ]
    };
    let poses: Vec<(u64, [f64; 12])> = ids
        .iter()
        .enumerate()
        .map(|(k, &id)| (id, moved(k as u64)))
        .collect();
    let closures = LoopClosures(vec![LoopClosureRecord {
        from: ids[2],
        to: ids[0],
        inter_session: false,
        relative: moved(0),
        confidence: 0.8,
        kept: true,
    }]);
    let anchored = AnchorRecord {
        state: AnchorState::Anchored,
        inter_session: 0,
        intra_session: 1,
        map_from_session: Some(moved(0)),
        reason: None,
        seconds: 1.5,
        updated: 0.0,
        runs: 1,
    };
    // a pose of a keyframe of another session is refused, and nothing is written
    assert!(
        store
            .finish_anchor(
                map,
                odo,
                &anchored,
                &[(poses[0].0, moved(0)), (ids[0] + 10_000, moved(1))],
                &closures
            )
            .is_err()
    );
    assert_eq!(store.placed_one(map, ids[0]).unwrap().pose[3], 0.0);
    assert_eq!(
        store.session(map, odo).unwrap().anchor.unwrap().state,
        AnchorState::Running
    );
    let done = store
        .finish_anchor(map, odo, &anchored, &poses, &closures)
        .unwrap();
    assert!(done.indexable());
    drop(store);
    let store = b.store();
    let s = store.session(map, odo).unwrap();
    assert_eq!(s.anchor, Some(anchored));
    assert_eq!(store.loop_closures(map, odo).unwrap(), closures);
    for (k, &id) in ids.iter().enumerate() {
        let p = store.placed_one(map, id).unwrap();
        assert_eq!(p.pose, moved(k as u64));
        // the uploaded pose stays beside the optimized one
        assert_eq!(p.odometry.unwrap()[3], k as f64);
    }
    assert_eq!(store.session(map, flat).unwrap().anchor, None);
    // the closures go with their map
    store.delete_map("m").unwrap();
    assert!(store.loop_closures(map, odo).unwrap().0.is_empty());
}

/// A drive of simulated KITTI 00 in its own drifting frame, anchored onto
/// a map-frame session of the same streets by the service's own worker
/// step: its keyframes end where the truth is, and a scan between them
/// relocalizes in the map frame.
fn an_odometry_session_is_anchored_onto_the_map_and_answers_in_it(b: &Backend) {
    let Some(drive) = common::Drive::new() else {
        return;
    };
    let t = &drive.traj;
    let scan = |i: usize| drive.scan(i);
    let svc = b.service();
    svc.create_map("m", "hdl64").unwrap();
    let s = svc.start_session("m", "map").unwrap();
    for i in (0..=300).step_by(10) {
        let (pose, cloud) = scan(i);
        svc.add_keyframe("m", s.id, &cloud, pose, t.time(i))
            .unwrap();
    }
    svc.complete_session("m", s.id).unwrap();
    let indexed = svc.map("m").unwrap().indexed_keyframes;
    // the drive: between the map's keyframes, in its own frame (which
    // starts at the identity, some 80 m from the map's), drifting 2 %
    let frames: Vec<usize> = (105..=405).step_by(10).collect();
    let truth: Vec<Pose> = frames.iter().map(|&i| drive.pose(i)).collect();
    let odometry = placemap::sim::drift::dead_reckoning(&truth, 2.0, 7);
    let d = svc.start_session_in("m", "drive", Frame::Odometry).unwrap();
    for (k, &i) in frames.iter().enumerate() {
        let (_, cloud) = scan(i);
        svc.add_keyframe("m", d.id, &cloud, odometry[k], t.time(i))
            .unwrap();
    }
    let done = svc.complete_session("m", d.id).unwrap();
    assert_eq!(done.anchor.as_ref().unwrap().state, AnchorState::Pending);
    // not indexed before it is anchored
    assert_eq!(svc.map("m").unwrap().indexed_keyframes, indexed);
    let page = Paging::new(Some(1000), None);
    let listed = svc.session_keyframes("m", d.id, &page, false).unwrap();
    assert!(
        listed
            .items
            .iter()
            .all(|k| k.pose.is_none() && k.odometry_pose.is_some())
    );
    // a map-frame session has nothing to anchor; a pending one is queued
    assert!(matches!(
        svc.request_anchor("m", s.id),
        Err(Error::Conflict(_))
    ));
    assert!(svc.request_anchor("m", d.id).is_ok());
    assert_eq!(svc.anchor_owed().unwrap(), 1);
    let a = svc.session("m", d.id).unwrap().anchor.unwrap();
    assert_eq!(a.state, AnchorState::Anchored, "{a:?}");
    assert!(a.inter_session >= 5, "{a:?}");
    assert!(matches!(
        svc.request_anchor("m", d.id),
        Err(Error::Conflict(_))
    ));
    assert_eq!(
        svc.map("m").unwrap().indexed_keyframes,
        indexed + frames.len()
    );
    let listed = svc.session_keyframes("m", d.id, &page, false).unwrap();
    let worst = listed
        .items
        .iter()
        .zip(&truth)
        .map(|(k, t)| (Pose::from_kitti(&k.pose.unwrap()).translation() - t.translation()).norm())
        .fold(0.0, f64::max);
    assert!(
        worst < 0.5,
        "the anchored poses are up to {worst} m from the truth"
    );
    let raw = odometry
        .iter()
        .zip(&truth)
        .map(|(o, t)| (o.translation() - t.translation()).norm())
        .fold(0.0, f64::max);
    assert!(
        raw > 10.0,
        "the odometry should be far from the map frame: {raw}"
    );
    let closures = svc.loop_closures("m", Some(d.id), &page).unwrap();
    assert!(closures.items.iter().any(|c| c.kept && c.kind == "inter"));
    // the dashboard's tracks: the optimized track, the raw odometry
    // beside it, the kept closures
    let tracks = svc.tracks("m", None).unwrap();
    let drawn = tracks.tracks.iter().find(|t| t.session == d.id).unwrap();
    assert_eq!(drawn.points.len(), frames.len());
    assert_eq!(drawn.odometry.len(), frames.len());
    assert!(!drawn.closures.is_empty());
    // a one-keyframe session cannot be anchored, and says why
    let one = svc.start_session_in("m", "one", Frame::Odometry).unwrap();
    let (_, cloud) = scan(250);
    svc.add_keyframe("m", one.id, &cloud, Pose::identity(), 0.0)
        .unwrap();
    svc.complete_session("m", one.id).unwrap();
    svc.anchor_owed().unwrap();
    let a = svc.session("m", one.id).unwrap().anchor.unwrap();
    assert_eq!(a.state, AnchorState::Unanchored);
    // not in the map frame: listed, never drawn
    let tracks = svc.tracks("m", None).unwrap();
    let undrawn = tracks.tracks.iter().find(|t| t.session == one.id).unwrap();
    assert!(undrawn.points.is_empty() && undrawn.keyframes == 1);
    assert!(a.reason.unwrap().contains("1 keyframe"));
    // a jump in the odometry is refused at completion, naming the keyframe
    let jumpy = svc.start_session_in("m", "jumpy", Frame::Odometry).unwrap();
    for (k, x) in [0.0, 5.0, 80.0].iter().enumerate() {
        let (_, cloud) = scan(200 + 10 * k);
        let pose = Pose::from_parts(
            nalgebra::Vector3::new(*x, 0.0, 0.0),
            nalgebra::UnitQuaternion::identity(),
        );
        svc.add_keyframe("m", jumpy.id, &cloud, pose, k as f64)
            .unwrap();
    }
    let err = svc.complete_session("m", jumpy.id).unwrap_err();
    assert!(
        matches!(err, Error::InvalidArgument(_)) && err.to_string().contains("keyframe 2"),
        "{err}"
    );
    assert!(!svc.session("m", jumpy.id).unwrap().complete);
    // a restart rebuilds the index with the anchored session, not the others
    drop(svc);
    let svc = b.service();
    assert_eq!(
        svc.map("m").unwrap().indexed_keyframes,
        indexed + frames.len()
    );
    let (truth_q, q) = scan(300);
    let r = svc.relocalize("m", &q, Some(3)).unwrap();
    let (rot, te) = pose_error(&r.pose, &truth_q);
    assert!(rot < 1.0 && te < 0.3, "{rot}° {te} m");
}
