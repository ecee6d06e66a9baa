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
