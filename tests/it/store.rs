//! The sled store's own: durable when acknowledged through a kill, old
//! schemas migrate while newer ones are refused, payload files. What both
//! backends promise is in `conformance.rs`.

use std::path::{Path, PathBuf};

use placemap::cloud::PointCloud;
use placemap::descriptor::{GlobalDescriptor, ScanContext};
use placemap::error::Error;
use placemap::store::{Frame, KeyframeRecord, QueryLogEntry, SledStore, Store, schema_version};

/// A small keyframe made by the project's own code.
pub fn keyframe(store: &dyn Store, map: u64, session: u64, k: u64) -> KeyframeRecord {
    let points: Vec<[f32; 3]> = (0..400)
        .map(|i| {
            let a = i as f32 * 0.05 + k as f32;
            [
                a.cos() * (5.0 + i as f32 * 0.1),
                a.sin() * 8.0,
                (i % 7) as f32 * 0.3,
            ]
        })
        .collect();
    let cloud = PointCloud {
        points: points.clone(),
        intensity: None,
        ring: None,
    };
    KeyframeRecord {
        id: store.next_id().unwrap(),
        map,
        session,
        pose: [
            1.0, 0.0, 0.0, k as f64, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        time: k as f64 * 0.1,
        descriptor: ScanContext::default().describe(&cloud, None),
        keypoints: points[..8].to_vec(),
        features: (0..8 * 4).map(|v| v as f32).collect(),
        dim: 4,
        ground_prob: vec![0.25; 8],
        cloud: points[..50].to_vec(),
        normals: vec![[0.0, 0.0, 1.0]; 50],
        global: vec![0.5; 4],
        ring: None,
        index_code: None,
    }
}

fn fixture_v1() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_v1")
}

/// The cap is sled's own knob; the paging of both is in `conformance.rs`.
#[test]
fn the_query_log_is_bounded_and_pages_newest_first() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = SledStore::open(dir.path()).unwrap();
    store.query_log_cap = 5;
    crate::conformance::log_queries(&store, 8);
    let page = store.queries(None, 3).unwrap();
    assert_eq!(
        page.iter().map(|q| q.time).collect::<Vec<_>>(),
        [7.0, 6.0, 5.0]
    );
    let next = store.queries(Some(page[2].seq), 10).unwrap();
    // only the newest 5 are kept
    assert_eq!(next.iter().map(|q| q.time).collect::<Vec<_>>(), [4.0, 3.0]);
}

/// The service opens its sled store again once the rebuild has read it
/// (to let go of sled's cached pages): the handle it gets back must be the
/// same store, its records, its query log's count and cap and its disk
/// reserve, and stay so for the next open.
#[test]
fn a_reopened_store_keeps_its_records_its_log_and_its_reserve() {
    let dir = tempfile::tempdir().unwrap();
    let mut store = SledStore::open(dir.path()).unwrap();
    store.query_log_cap = 5;
    store.space.set_min_free(3 << 20);
    let map = store.create_map("m", "hdl64", "{}").unwrap();
    let s = store.create_session(map.id, "s", Frame::Map).unwrap();
    let kf = keyframe(&store, map.id, s.id, 1);
    let (_, digest) = store.add_keyframe(&kf).unwrap();
    crate::conformance::log_queries(&store, 4);
    let stored = store.keyframe(map.id, kf.id).unwrap();

    let store = store.reopened().unwrap();
    assert_eq!(store.maps().unwrap(), std::slice::from_ref(&map));
    assert_eq!(
        store.placed(map.id).unwrap(),
        [kf.placed(Some(digest.clone()))]
    );
    let read = store.keyframe(map.id, kf.id).unwrap();
    assert_eq!((read.features, read.cloud), (stored.features, stored.cloud));
    assert_eq!(store.space.state().min_free_bytes, 3 << 20);
    // the log's count came across: 4 more make 8, of which the cap keeps
    // 5 (a count started again at 0 would keep all 8)
    crate::conformance::log_queries(&store, 4);
    assert_eq!(store.queries(None, 100).unwrap().len(), 5);
    // and it writes: a keyframe after the reopen is there at the next open
    let kf2 = keyframe(&store, map.id, s.id, 2);
    store.add_keyframe(&kf2).unwrap();
    drop(store);
    let again = common::reopen(|| SledStore::open(dir.path()));
    assert_eq!(
        again.session_keyframes(map.id, s.id).unwrap(),
        [kf.id, kf2.id]
    );
    assert_eq!(again.queries(None, 100).unwrap().len(), 5);
}

#[test]
fn a_store_from_a_newer_build_is_refused_untouched() {
    let dir = tempfile::tempdir().unwrap();
    {
        let db = sled::open(dir.path()).unwrap();
        db.open_tree("meta")
            .unwrap()
            .insert(b"schema_version", &99u32.to_be_bytes())
            .unwrap();
        db.flush().unwrap();
    }
    match SledStore::open(dir.path()) {
        Err(Error::SchemaTooNew {
            found, supported, ..
        }) => {
            assert_eq!((found, supported), (99, schema_version()));
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a newer store was opened"),
    }
    let db = sled::open(dir.path()).unwrap();
    let v = db
        .open_tree("meta")
        .unwrap()
        .get(b"schema_version")
        .unwrap();
    assert_eq!(v.as_deref(), Some(&99u32.to_be_bytes()[..]));
}

#[test]
fn a_schema_1_store_migrates_and_keeps_its_data() {
    // the committed fixture was written by this code at schema 1 (see
    // `make_the_schema_1_fixture`); work on a copy, so it stays as it was
    let dir = tempfile::tempdir().unwrap();
    common::copy_dir(&fixture_v1(), dir.path());
    // the digests and keyframes as schema 1 stored them, before any
    // migration
    let (before, old_kfs): (Vec<String>, Vec<_>) = {
        let old = SledStore::open_at_version(dir.path(), 1).unwrap();
        let m = old.map("fixture").unwrap();
        let ids: Vec<u64> = old.keyframes(m.id).map(|k| k.unwrap().id).collect();
        ids.iter()
            .map(|&id| {
                (
                    old.keyframe_digest(m.id, id).unwrap(),
                    old.keyframe(m.id, id).unwrap(),
                )
            })
            .unzip()
    };
    // migration 4 moved each payload to a file, byte for byte (a copy
    // taken as far as schema 6, before the re-encoding)
    {
        let six = tempfile::tempdir().unwrap();
        common::copy_dir(&fixture_v1(), six.path());
        let store = SledStore::open_at_version(six.path(), 6).unwrap();
        let m = store.map("fixture").unwrap();
        let at_six: Vec<String> = store
            .keyframes(m.id)
            .map(|k| store.keyframe_digest(m.id, k.unwrap().id).unwrap())
            .collect();
        assert_eq!(before, at_six);
    }
    let store = common::reopen(|| SledStore::open(dir.path()));
    assert_eq!(store.version().unwrap(), schema_version());
    let map = store.map("fixture").unwrap();
    let sessions = store.sessions(map.id).unwrap();
    assert_eq!(sessions.len(), 1);
    assert!(sessions[0].complete);
    let kfs: Vec<u64> = store.keyframes(map.id).map(|k| k.unwrap().id).collect();
    assert_eq!(kfs.len(), 3);
    // migration 2 built the session index from the stored keyframes
    assert_eq!(
        store.session_keyframes(map.id, sessions[0].id).unwrap(),
        kfs
    );
    // migration 3 placed every stored keyframe for the index rebuild, and
    // 3 or 6 wrote beside it the digest of its stored bytes
    let placed: Vec<_> = store.placed_iter(map.id).map(|p| p.unwrap()).collect();
    let full: Vec<_> = store
        .keyframes(map.id)
        .map(|k| {
            let k = k.unwrap();
            let d = store.keyframe_digest(map.id, k.id).unwrap();
            k.placed(Some(d))
        })
        .collect();
    assert_eq!(placed, full);
    // and migration 7 re-encoded each compactly: the same keyframe, on
    // the encoding's grids
    for (&id, old) in kfs.iter().zip(&old_kfs) {
        let file = placemap::store::payloads_dir(dir.path())
            .join(format!("{:016x}", map.id))
            .join(format!("{id:016x}"));
        let bytes = std::fs::read(&file).unwrap();
        assert_eq!(placemap::store::keyframe_version(&bytes).unwrap(), 4);
        let new = store.keyframe(map.id, id).unwrap();
        assert_eq!(
            (new.id, new.session, new.pose, new.time, new.dim),
            (old.id, old.session, old.pose, old.time, old.dim)
        );
        assert_eq!(
            (new.keypoints.len(), new.features.len(), new.cloud.len()),
            (old.keypoints.len(), old.features.len(), old.cloud.len())
        );
        assert_eq!(new.descriptor, old.descriptor);
    }
    // and new keyframes go into both
    let s = store
        .create_session(map.id, "after the migration", Frame::Map)
        .unwrap();
    let kf = keyframe(&store, map.id, s.id, 7);
    let (_, digest) = store.add_keyframe(&kf).unwrap();
    assert_eq!(store.session_keyframes(map.id, s.id).unwrap(), [kf.id]);
    assert_eq!(
        store.placed_iter(map.id).last().unwrap().unwrap(),
        kf.placed(Some(digest))
    );
}

/// Writes `tests/fixtures/store_v1` afresh: `cargo test --test it store:: --
/// --ignored make_the_schema_1_fixture`. Run it only when schema 1's code
/// changes (it should not).
#[test]
#[ignore]
fn make_the_schema_1_fixture() {
    let path = fixture_v1();
    let _ = std::fs::remove_dir_all(&path);
    let store = SledStore::open_at_version(&path, 1).unwrap();
    assert_eq!(store.version().unwrap(), 1);
    let map = store.create_map("fixture", "hdl64", "").unwrap();
    let s = store.create_session(map.id, "fixture", Frame::Map).unwrap();
    for k in 0..3 {
        store
            .add_keyframe(&keyframe(&store, map.id, s.id, k))
            .unwrap();
    }
    store.complete_session(map.id, s.id).unwrap();
    assert!(store.session_keyframes(map.id, s.id).unwrap().is_empty());
}

/// The writer side of `acknowledged_keyframes_survive_a_kill`: run only as
/// that test's child (it needs PLACEMAP_STORE_CHILD).
#[test]
#[ignore]
fn child_writes_keyframes_until_killed() {
    let Some(dir) = std::env::var_os("PLACEMAP_STORE_CHILD") else {
        return;
    };
    use std::io::Write;
    let store = SledStore::open(Path::new(&dir)).unwrap();
    let map = store.create_map("crash", "hdl64", "").unwrap();
    let s = store.create_session(map.id, "child", Frame::Map).unwrap();
    let mut out = std::io::stdout().lock();
    for k in 0.. {
        let kf = keyframe(&store, map.id, s.id, k);
        store.add_keyframe(&kf).unwrap();
        // acknowledged: add_keyframe has returned, so it is flushed
        writeln!(out, "ack {}", kf.id).unwrap();
        out.flush().unwrap();
    }
}

#[test]
fn acknowledged_keyframes_survive_a_kill() {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "store::child_writes_keyframes_until_killed",
            "--ignored",
            "--nocapture",
        ])
        .env("PLACEMAP_STORE_CHILD", dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut acked = Vec::new();
    let lines = BufReader::new(child.stdout.take().unwrap()).lines();
    for line in lines {
        let line = line.unwrap();
        if let Some(id) = line.strip_prefix("ack ") {
            acked.push(id.parse::<u64>().unwrap());
            if acked.len() == 25 {
                break;
            }
        }
    }
    // SIGKILL: no destructors, no final flush
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(acked.len(), 25, "the child stopped early");
    let store = SledStore::open(dir.path()).unwrap();
    let map = store.map("crash").unwrap();
    let stored: std::collections::HashSet<u64> =
        store.keyframes(map.id).map(|k| k.unwrap().id).collect();
    for id in &acked {
        assert!(stored.contains(id), "acknowledged keyframe {id} was lost");
    }
    // the session is there and says it did not finish
    let s = &store.sessions(map.id).unwrap()[0];
    assert!(!s.complete);
    assert!(s.keyframes >= 25);
}

use crate::common;

#[test]
fn a_stored_keyframe_relocalizes_as_the_scan_it_came_from() {
    use placemap::ground::{GroundConfig, GroundProbability};
    use placemap::io::read_kitti_bin;
    use placemap::pose::Pose;
    use placemap::relocalize::{PreparedScan, Relocalizer, RelocalizerConfig};
    use placemap::store::records::KeyframeMeta;
    let Some(data) = common::shared_data() else {
        return;
    };
    let reloc = Relocalizer::new(RelocalizerConfig::default());
    let mut g = GroundProbability::new(GroundConfig::default()).unwrap();
    let target = read_kitti_bin(&data.join("kitti/00/velodyne/000094.bin")).unwrap();
    let query = read_kitti_bin(&data.join("kitti/00/velodyne/000095.bin")).unwrap();
    let tb = reloc.prepare(&target, &mut g).unwrap();
    let qa = reloc.prepare(&query, &mut g).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (map, kf_id) = {
        let store = SledStore::open(dir.path()).unwrap();
        let map = store.create_map("real", "hdl64", "").unwrap();
        let s = store
            .create_session(map.id, "kitti 00", Frame::Map)
            .unwrap();
        let meta = KeyframeMeta {
            id: store.next_id().unwrap(),
            map: map.id,
            session: s.id,
            pose: Pose::identity(),
            time: 9.4,
        };
        let sc = ScanContext::default();
        let kf = tb.to_keyframe(meta, (sc.describe(&target, None), None), Vec::new());
        store.add_keyframe(&kf).unwrap();
        (map.id, kf.id)
    };
    let store = common::reopen(|| SledStore::open(dir.path()));
    let back = PreparedScan::from_keyframe(&store.keyframe(map, kf_id).unwrap()).unwrap();
    let (direct, _) = reloc.relocalize(&qa, &[&tb]).unwrap();
    let (stored, _) = reloc.relocalize(&qa, &[&back]).unwrap();
    // the same answer, within what the compact encoding's grids move it
    // (1 cm points, features at 7 levels, octahedral normals)
    let (dr, dt) = common::pose_error(&stored[0].pose.to_kitti(), &direct[0].pose);
    let dc = (direct[0].confidence - stored[0].confidence).abs();
    eprintln!("stored against direct: {dt:.4} m, {dr:.4}°, confidence {dc:.4}");
    // (measured: 0.7 mm, 0.0009°, 0.0001; 0.4 mm and 0.0006° with the
    // first grids, 5-bit features and 256-level normals)
    assert!(dt < 0.01 && dr < 0.05, "{dt} m, {dr}°");
    assert!(dc < 0.01, "confidence moved {dc}");
    assert!(stored[0].confidence > 0.5);
}

#[test]
fn query_log_entries_of_version_1_still_read() {
    use placemap::store::Record;
    // what a version-1 build wrote: the same fields, no pose
    #[derive(serde::Serialize)]
    struct V1 {
        seq: u64,
        time: f64,
        map: String,
        kind: String,
        k: u32,
        best: Option<(u64, f64)>,
        ms: f64,
    }
    let v1 = V1 {
        seq: 3,
        time: 1.5,
        map: "m".into(),
        kind: "relocalize".into(),
        k: 5,
        best: Some((9, 0.8)),
        ms: 120.0,
    };
    let bytes = postcard::to_stdvec(&(1u16, &v1)).unwrap();
    let e = QueryLogEntry::decode(&bytes).unwrap();
    assert_eq!((e.seq, e.k, e.best, e.pose), (3, 5, Some((9, 0.8)), None));
    // and version 2 round-trips with its pose
    let with_pose = QueryLogEntry {
        pose: Some([1.0, 0.0, 0.0, 2.0, 0.0, 1.0, 0.0, 3.0, 0.0, 0.0, 1.0, 4.0]),
        ..e
    };
    assert_eq!(
        QueryLogEntry::decode(&with_pose.encode().unwrap()).unwrap(),
        with_pose
    );
    let bytes = postcard::to_stdvec(&(7u16, &v1)).unwrap();
    assert!(QueryLogEntry::decode(&bytes).is_err());
}

/// Schema 4 keeps payloads in files: a missing one is an error that names
/// it, and a payload no record names (a crash between the file and the
/// record) is swept at the next open.
#[test]
fn payload_files_are_named_by_records_and_orphans_are_swept() {
    let dir = tempfile::tempdir().unwrap();
    let (map, ids) = {
        let store = SledStore::open(dir.path()).unwrap();
        let m = store.create_map("m", "hdl64", "").unwrap();
        let s = store.create_session(m.id, "t", Frame::Map).unwrap();
        let mut ids = Vec::new();
        for k in 0..3 {
            let kf = keyframe(&store, m.id, s.id, k);
            store.add_keyframe(&kf).unwrap();
            // back as the compact encoding keeps it, to the bit
            let kept =
                placemap::store::decode_keyframe(&placemap::store::keyframe_value(&kf).unwrap())
                    .unwrap();
            assert_eq!(store.keyframe(m.id, kf.id).unwrap(), kept);
            ids.push(kf.id);
        }
        // a completed session cannot take more, and leaves no file behind
        store.complete_session(m.id, s.id).unwrap();
        let late = keyframe(&store, m.id, s.id, 9);
        assert!(store.add_keyframe(&late).is_err());
        (m.id, ids)
    };
    let files = placemap::store::payloads_dir(dir.path()).join(format!("{map:016x}"));
    assert_eq!(std::fs::read_dir(&files).unwrap().count(), 3);
    std::fs::write(files.join(format!("{:016x}", 999_999)), b"orphan").unwrap();
    std::fs::write(files.join("00000000000003e7.tmp"), b"half").unwrap();
    std::fs::remove_file(files.join(format!("{:016x}", ids[2]))).unwrap();
    let store = common::reopen(|| SledStore::open(dir.path()));
    assert_eq!(std::fs::read_dir(&files).unwrap().count(), 2);
    assert!(store.keyframe(map, ids[0]).is_ok());
    let e = store.keyframe(map, ids[2]).unwrap_err().to_string();
    assert!(e.contains("payload file is missing"), "{e}");
    // deleting the map takes its files
    store.delete_map("m").unwrap();
    assert!(!files.exists());
}

#[test]
fn maps_from_before_ring_keep_scan_context_and_answer() {
    use placemap::descriptor::DescriptorKind;
    use placemap::service::{DescriptorParams, MapService};
    let dir = tempfile::tempdir().unwrap();
    common::copy_dir(&fixture_v1(), dir.path());
    {
        // a map as schema 4 stored it: Scan Context's table, no `kind`
        let old = SledStore::open_at_version(dir.path(), 4).unwrap();
        let params = "voxel = 0.5\nkeypoints = 1024\nupright_context = true\n\n\
                      [descriptor]\nrings = 20\nsectors = 60\nmax_range = 80.0\n\
                      sensor_height = 1.73\nsearch_radius = 3\nfull_search = false\n\
                      ground = \"weight\"\n";
        old.create_map("tabled", "hdl64", params).unwrap();
    }
    let svc = common::reopen(|| MapService::open(dir.path()));
    for name in ["fixture", "tabled"] {
        let m = svc.map(name).unwrap();
        assert_eq!(
            m.params.descriptor.kind(),
            DescriptorKind::ScanContext,
            "{name}"
        );
    }
    // migration 5 wrote the kind into the stored parameters
    drop(svc);
    let store = common::reopen(|| SledStore::open(dir.path()));
    let stored = store.map("tabled").unwrap().params;
    assert!(stored.contains("kind = \"scan-context\""), "{stored}");
    assert!(store.map("fixture").unwrap().params.is_empty());
    drop(store);
    // the fixture's map still answers a query, by Scan Context
    let svc = common::reopen(|| MapService::open(dir.path()));
    let m = svc.map("fixture").unwrap();
    assert_eq!(m.indexed_keyframes, 3);
    assert!(matches!(
        m.params.descriptor,
        DescriptorParams::ScanContext(_)
    ));
    let probe = keyframe(
        &SledStore::open(tempfile::tempdir().unwrap().path()).unwrap(),
        1,
        1,
        1,
    );
    let cloud = PointCloud::from_points(probe.cloud.clone());
    let found = svc.query("fixture", &cloud, Some(2)).unwrap();
    assert_eq!(found.len(), 2);
    assert!(
        found
            .iter()
            .all(|c| c.coarse_pose.is_some_and(|p| p.x.is_none()))
    );
    // and a new map beside it gets the default, RING
    let made = svc.create_map("new", "hdl64").unwrap();
    assert_eq!(made.params.descriptor.kind(), DescriptorKind::Ring);
}
