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
    let a = answers(&svc, drive);
    drop(svc);
    std::fs::write(
        path.join("answers.json"),
        serde_json::to_string_pretty(&a).unwrap(),
    )
    .unwrap();
}
