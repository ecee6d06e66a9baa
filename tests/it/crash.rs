//! The crash harness, short: the server binary killed with SIGKILL 20
//! times (during uploads, and during start-up, the first time while it
//! migrates a schema-1 store), restarted, and checked each time. The full
//! run is `placemap crashtest --kills 100` (see the README).

use crate::common;

use std::path::PathBuf;

use placemap::bench::crashtest::{CrashConfig, CrashReport, crashtest_scans, run};

/// Runs the harness (`PLACEMAP_CRASH_KILLS` kills, 20 unless told) on a
/// sled store copied from `from`, or on the database `store`, and checks
/// what every run must hold.
fn crash(from: Option<PathBuf>, store: Option<String>, seed: u64) -> Option<CrashReport> {
    crash_with(from, store, seed, 0)
}

fn crash_with(
    from: Option<PathBuf>,
    store: Option<String>,
    seed: u64,
    migration_kills: usize,
) -> Option<CrashReport> {
    let data = common::shared_data()?;
    let kills = std::env::var("PLACEMAP_CRASH_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let dir = tempfile::tempdir().unwrap();
    let config = CrashConfig {
        exe: PathBuf::from(env!("CARGO_BIN_EXE_placemap")),
        data: dir.path().join("store"),
        from,
        store,
        kills,
        migration_kills,
        clients: 3,
        seed,
        scans: crashtest_scans(&data.join("kitti/00/velodyne")).unwrap(),
    };
    let r = run(&config).unwrap();
    eprintln!("{r:?}");
    assert!(r.violations.is_empty(), "{:#?}", r.violations);
    assert_eq!(r.kills, kills);
    assert!(r.kills_at_startup >= 1);
    assert!(
        r.acknowledged_keyframes > kills,
        "too little was written to test: {r:?}"
    );
    assert!(r.sessions_completed > 0, "{r:?}");
    // odometry sessions went through anchoring, kills and all
    assert!(r.anchored + r.unanchored > 0, "{r:?}");
    Some(r)
}

#[test]
fn kills_lose_nothing_acknowledged() {
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_v1");
    if let Some(r) = crash(Some(fixture), None, 7) {
        assert_eq!(r.checks, r.kills - r.kills_at_startup + 1);
    }
}

/// The same against PostgreSQL: a replica killed during uploads and while
/// it starts (the first time while it migrates the empty database), a
/// second replica beside it whose index must equal the store after each
/// restart.
#[test]
fn kills_of_a_replica_lose_nothing_acknowledged() {
    if let Some(url) = common::postgres::database() {
        crash(None, Some(url), 11);
    }
}

/// Kills during schema 7's compact re-encoding of a schema 6 store (record
/// version 3, as the build before wrote it): 120 keyframes, each start
/// killed 0–300 ms after the step begins, three times, then the usual
/// kills. Every old keyframe is there after, its digest the new bytes'.
/// (It had 240, and writing them was 84 of its 101 s in CI; the first
/// kill lands in the step either way.)
#[test]
fn kills_during_the_compact_reencoding_lose_nothing() {
    use placemap::service::MapService;
    use placemap::store::sled::SledStore;
    let Some(data) = common::shared_data() else {
        return;
    };
    let old = tempfile::tempdir().unwrap();
    let store = SledStore::open_at_version(old.path(), 6).unwrap();
    let svc = MapService::open_store(std::sync::Arc::new(store), &Default::default()).unwrap();
    let scans = crashtest_scans(&data.join("kitti/00/velodyne")).unwrap();
    svc.create_map("old", "hdl64").unwrap();
    let mut written = 0;
    for s in 0..2 {
        let session = svc.start_session("old", "before").unwrap();
        for k in 0..60 {
            let cloud = placemap::io::read_kitti_bin_bytes(
                std::path::Path::new("scan"),
                &scans[k % scans.len()],
                usize::MAX,
            )
            .unwrap();
            let mut v = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
            (v[3], v[7]) = (k as f64 * 2.0, s as f64 * 2.0);
            let pose = placemap::Pose::from_kitti(&v);
            svc.add_keyframe("old", session.id, &cloud, pose, (s * 60 + k) as f64)
                .unwrap();
            written += 1;
        }
        svc.complete_session("old", session.id).unwrap();
    }
    drop(svc);
    let r = crash_with(Some(old.path().to_path_buf()), None, 13, 3).unwrap();
    assert!(
        r.kills_migrating >= 1,
        "no kill landed in the re-encoding: {r:?}"
    );
    assert_eq!(r.baseline_keyframes, written, "{r:?}");
}
