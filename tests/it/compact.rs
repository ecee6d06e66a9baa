//! The compact keyframe encoding (record version 4, store schema 7): an
//! old store opens, migrates, and answers as it did.
//!
//! `tests/fixtures/store_v6` was written by the build before the change
//! (`make_the_schema_6_fixture`, below, at commit "fixture: a schema 6
//! store"), so the bytes it holds are the previous encoding as it really
//! was, not as this build thinks it was.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::common;
use placemap::descriptor::DescriptorKind;
use placemap::service::MapService;

fn fixture_v6() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_v6")
}

/// The fixture's maps: (name, descriptor, keyframe frames of sim KITTI 00).
const MAPS: [(&str, DescriptorKind, [usize; 3]); 2] = [
    ("ring", DescriptorKind::Ring, [0, 8, 16]),
    ("sc", DescriptorKind::ScanContext, [0, 8, 16]),
];

/// Scans asked of each map, between its keyframes.
const QUERIES: [usize; 2] = [4, 12];

/// What a store answers for the fixture's queries: each map's query top-3
/// (ids, scores) and relocalization (keyframe, pose, confidence).
fn answers(svc: &MapService, drive: &common::Drive) -> Value {
    let mut out = serde_json::Map::new();
    for (map, _, _) in MAPS {
        let mut rows = Vec::new();
        for q in QUERIES {
            let (_, cloud) = drive.scan(q);
            let found = svc.query(map, &cloud, Some(3)).unwrap();
            let r = svc.relocalize(map, &cloud, Some(3)).unwrap();
            rows.push(json!({
                "frame": q,
                "top": found.iter().map(|c| c.keyframe).collect::<Vec<_>>(),
                "scores": found.iter().map(|c| c.score).collect::<Vec<_>>(),
                "keyframe": r.keyframe,
                "pose": r.pose,
                "confidence": r.confidence,
            }));
        }
        out.insert(map.to_string(), Value::Array(rows));
    }
    Value::Object(out)
}

/// Writes `tests/fixtures/store_v6` afresh: `cargo test --test it
/// compact:: -- --ignored make_the_schema_6_fixture`. Only a build that
/// writes schema 6 may run it: the fixture is what that build stored.
#[test]
#[ignore]
fn make_the_schema_6_fixture() {
    assert_eq!(placemap::store::schema_version(), 6, "not a schema 6 build");
    let drive = common::Drive::new().expect("../shared/data");
    let path = fixture_v6();
    let _ = std::fs::remove_dir_all(&path);
    let svc = MapService::open(&path).unwrap();
    build_maps(&svc, drive);
    let a = answers(&svc, drive);
    drop(svc);
    std::fs::write(
        path.join("answers.json"),
        serde_json::to_string_pretty(&a).unwrap(),
    )
    .unwrap();
}

fn payload_files(store: &Path) -> Vec<(PathBuf, u64)> {
    let mut out = Vec::new();
    for map in std::fs::read_dir(placemap::store::payloads_dir(store)).unwrap() {
        for f in std::fs::read_dir(map.unwrap().path()).unwrap() {
            let f = f.unwrap();
            out.push((f.path(), f.metadata().unwrap().len()));
        }
    }
    out.sort();
    out
}

/// The answers of a migrated store against the fixture's: the same
/// places in the same order, poses within 3 cm and 0.15°, confidences
/// within 0.03, scores within 0.01.
fn assert_answers_hold(before: &Value, after: &Value) {
    for (map, _, _) in MAPS {
        for (b, a) in before[map]
            .as_array()
            .unwrap()
            .iter()
            .zip(after[map].as_array().unwrap())
        {
            let what = format!("map {map}, frame {}", b["frame"]);
            assert_eq!(b["top"], a["top"], "{what}");
            assert_eq!(b["keyframe"], a["keyframe"], "{what}");
            let num = |v: &Value| -> Vec<f64> {
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            };
            for (x, y) in num(&b["scores"]).iter().zip(num(&a["scores"])) {
                assert!((x - y).abs() < 0.01, "{what}: score {x} → {y}");
            }
            let (pb, pa) = (num(&b["pose"]), num(&a["pose"]));
            let truth = placemap::Pose::from_kitti(&pb.clone().try_into().unwrap());
            let (dr, dt) = common::pose_error(&pa, &truth);
            assert!(dt < 0.03 && dr < 0.15, "{what}: moved {dt} m, {dr}°");
            let (cb, ca) = (
                b["confidence"].as_f64().unwrap(),
                a["confidence"].as_f64().unwrap(),
            );
            assert!((cb - ca).abs() < 0.03, "{what}: confidence {cb} → {ca}");
        }
    }
}

#[test]
fn a_schema_6_store_migrates_compactly_and_answers_as_it_did() {
    let Some(drive) = common::Drive::new() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    common::copy_dir(&fixture_v6(), dir.path());
    let before: Value =
        serde_json::from_slice(&std::fs::read(fixture_v6().join("answers.json")).unwrap()).unwrap();
    let old = payload_files(dir.path());
    for (path, _) in &old {
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(placemap::store::keyframe_version(&bytes).unwrap(), 3);
    }
    let svc = MapService::open(dir.path()).unwrap();
    // every payload re-encoded in place, at a fraction of its size
    let new = payload_files(dir.path());
    assert_eq!(
        old.iter().map(|f| &f.0).collect::<Vec<_>>(),
        new.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for ((path, was), (_, now)) in old.iter().zip(&new) {
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(placemap::store::keyframe_version(&bytes).unwrap(), 4);
        eprintln!("{}: {was} → {now} bytes", path.display());
        assert!(now * 6 < *was, "{}: {was} → {now} bytes", path.display());
    }
    // listings' digests moved with the bytes
    for (map, _, _) in MAPS {
        let sessions = svc.sessions(map).unwrap();
        for s in sessions {
            let page = svc
                .session_keyframes(map, s.id, &Default::default(), true)
                .unwrap();
            assert_eq!(page.items.len(), 3);
            assert!(page.items.iter().all(|k| k.verified == Some(true)));
        }
    }
    let after = answers(&svc, drive);
    assert_answers_hold(&before, &after);
    drop(svc);
    // a second start finds nothing to do and changes nothing
    let sizes = payload_files(dir.path());
    let svc = common::reopen(|| MapService::open(dir.path()));
    assert_eq!(payload_files(dir.path()), sizes);
    assert_answers_hold(&before, &answers(&svc, drive));
}

/// Builds the fixture's maps on a service.
fn build_maps(svc: &MapService, drive: &common::Drive) {
    for (map, kind, frames) in MAPS {
        svc.create_map_with(map, Some("hdl64"), Some(kind)).unwrap();
        let s = svc.start_session(map, "fixture").unwrap();
        for i in frames {
            let (pose, cloud) = drive.scan(i);
            svc.add_keyframe(map, s.id, &cloud, pose, i as f64 * 0.1)
                .unwrap();
        }
        svc.complete_session(map, s.id).unwrap();
    }
}

/// On PostgreSQL: a database at schema 2 (its payloads in version 3, its
/// placed records naming their digests), one batch of it re-encoded before
/// a crash, opens, finishes the re-encoding from its cursor, and answers as
/// it did.
#[test]
fn a_postgres_store_at_schema_2_reencodes_from_its_cursor_and_answers_as_it_did() {
    use placemap::store::postgres::{PgStore, StoreConfig};
    use placemap::store::records::{PlacedRecord, Record};
    let Some(drive) = common::Drive::new() else {
        return;
    };
    let Some(cluster) = common::postgres::shared() else {
        return;
    };
    let url = cluster.create_database();
    let config = StoreConfig {
        url: Some(url.clone()),
        ..Default::default()
    };
    let svc = MapService::open_store(
        std::sync::Arc::new(PgStore::open(&config).unwrap()),
        &Default::default(),
    )
    .unwrap();
    build_maps(&svc, drive);
    let before = answers(&svc, drive);
    drop(svc);

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let client = rt.block_on(async {
        let (client, conn) = tokio_postgres::connect(&url, tokio_postgres::NoTls)
            .await
            .unwrap();
        tokio::spawn(conn);
        client
    });
    let sql = |q: &str, p: &[&(dyn tokio_postgres::types::ToSql + Sync)]| {
        rt.block_on(client.query(q, p)).unwrap()
    };
    // a payload's bytes replaced, and its placed record's digest with them
    let put = |m: i64, i: i64, bytes: &Vec<u8>| {
        let d = placemap::digest::digest(bytes);
        sql(
            "UPDATE payloads SET bytes = $3, digest = $4 WHERE map = $1 AND id = $2",
            &[&m, &i, bytes, &d],
        );
        let placed: Vec<u8> = sql(
            "SELECT placed FROM keyframes WHERE map = $1 AND id = $2",
            &[&m, &i],
        )[0]
        .get(0);
        let mut p = PlacedRecord::decode(&placed).unwrap();
        p.digest = Some(d.clone());
        sql(
            "UPDATE keyframes SET placed = $3 WHERE map = $1 AND id = $2",
            &[&m, &i, &p.encode().unwrap()],
        );
        d
    };
    // back to schema 2: every payload in version 3, each placed record's
    // digest the old bytes'
    let rows = sql("SELECT map, id, bytes FROM payloads ORDER BY map, id", &[]);
    let mut keys = Vec::new();
    for row in &rows {
        let (m, i, bytes): (i64, i64, Vec<u8>) = (row.get(0), row.get(1), row.get(2));
        assert_eq!(placemap::store::keyframe_version(&bytes).unwrap(), 4);
        let kf = placemap::store::decode_keyframe(&bytes).unwrap();
        let old = placemap::store::keyframe_value_at(&kf, 6).unwrap();
        assert_eq!(placemap::store::keyframe_version(&old).unwrap(), 3);
        put(m, i, &old);
        keys.push((m, i, old.len()));
    }
    assert_eq!(keys.len(), 6);
    rt.block_on(
        client.batch_execute("DELETE FROM placemap_schema WHERE version = 3; DROP TABLE reencode;"),
    )
    .unwrap();
    // a first replica applied step 3 and committed one batch, the first
    // keyframe, before it was killed: its payload compact, its digest
    // moved, the cursor on it
    let (m0, i0, _) = keys[0];
    let bytes: Vec<u8> = sql(
        "SELECT bytes FROM payloads WHERE map = $1 AND id = $2",
        &[&m0, &i0],
    )[0]
    .get(0);
    let fresh = placemap::store::reencoded(&bytes).unwrap().unwrap();
    rt.block_on(client.batch_execute(include_str!(
        "../../migrations/postgres/0003_compact_keyframes.sql"
    )))
    .unwrap();
    sql(
        "INSERT INTO placemap_schema (version, name) VALUES (3, 'compact_keyframes')",
        &[],
    );
    let fresh_digest = put(m0, i0, &fresh);
    sql("UPDATE reencode SET map = $1, id = $2", &[&m0, &i0]);

    // the next start re-encodes the other five, and only them
    let store = PgStore::open(&config).unwrap();
    assert_eq!(store.reencode().unwrap(), 0, "done at start-up");
    let done: bool = sql("SELECT done FROM reencode", &[])[0].get(0);
    assert!(done);
    for (k, &(m, i, was)) in keys.iter().enumerate() {
        let row = &sql(
            "SELECT p.bytes, p.digest, k.placed FROM payloads p JOIN keyframes k \
             USING (map, id) WHERE map = $1 AND id = $2",
            &[&m, &i],
        )[0];
        let (bytes, d, placed): (Vec<u8>, String, Vec<u8>) = (row.get(0), row.get(1), row.get(2));
        assert_eq!(placemap::store::keyframe_version(&bytes).unwrap(), 4);
        assert!(bytes.len() * 5 < was, "{was} → {} bytes", bytes.len());
        assert_eq!(d, placemap::digest::digest(&bytes));
        assert_eq!(
            PlacedRecord::decode(&placed).unwrap().digest,
            Some(d.clone())
        );
        if k == 0 {
            assert_eq!(d, fresh_digest, "the committed batch is not redone");
        }
    }
    let svc = MapService::open_store(std::sync::Arc::new(store), &Default::default()).unwrap();
    for (map, _, _) in MAPS {
        for s in svc.sessions(map).unwrap() {
            let page = svc
                .session_keyframes(map, s.id, &Default::default(), true)
                .unwrap();
            assert!(page.items.iter().all(|k| k.verified == Some(true)));
        }
    }
    assert_answers_hold(&before, &answers(&svc, drive));
}
