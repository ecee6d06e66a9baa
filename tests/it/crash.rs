//! The crash harness, short: the server binary killed with SIGKILL 20
//! times (during uploads, and during start-up, the first time while it
//! migrates a schema-1 store), restarted, and checked each time. The full
//! run is `placemap crashtest --kills 100` (see the README).

use crate::common;

use std::path::PathBuf;

#[test]
fn kills_lose_nothing_acknowledged() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let kills = std::env::var("PLACEMAP_CRASH_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let dir = tempfile::tempdir().unwrap();
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/store_v1");
    let config = placemap::bench::crashtest::CrashConfig {
        exe: PathBuf::from(env!("CARGO_BIN_EXE_placemap")),
        data: dir.path().join("store"),
        from: Some(fixture),
        store: None,
        kills,
        clients: 3,
        seed: 7,
        scans: placemap::bench::crashtest::crashtest_scans(&data.join("kitti/00/velodyne"))
            .unwrap(),
    };
    let r = placemap::bench::crashtest::run(&config).unwrap();
    eprintln!("{r:?}");
    assert!(r.violations.is_empty(), "{:#?}", r.violations);
    assert_eq!(r.kills, kills);
    assert!(r.kills_at_startup >= 1);
    assert!(
        r.acknowledged_keyframes > kills,
        "too little was written to test: {r:?}"
    );
    assert!(r.sessions_completed > 0, "{r:?}");
    assert_eq!(r.checks, r.kills - r.kills_at_startup + 1);
}

/// The same against PostgreSQL: a replica killed during uploads and while
/// it starts (the first time while it migrates the empty database), a
/// second replica beside it whose index must equal the store after each
/// restart.
#[test]
fn kills_of_a_replica_lose_nothing_acknowledged() {
    let (Some(data), Some(url)) = (common::shared_data(), common::postgres::database()) else {
        return;
    };
    let kills = std::env::var("PLACEMAP_CRASH_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let dir = tempfile::tempdir().unwrap();
    let config = placemap::bench::crashtest::CrashConfig {
        exe: PathBuf::from(env!("CARGO_BIN_EXE_placemap")),
        data: dir.path().join("store"),
        from: None,
        store: Some(url),
        kills,
        clients: 3,
        seed: 11,
        scans: placemap::bench::crashtest::crashtest_scans(&data.join("kitti/00/velodyne"))
            .unwrap(),
    };
    let r = placemap::bench::crashtest::run(&config).unwrap();
    eprintln!("{r:?}");
    assert!(r.violations.is_empty(), "{:#?}", r.violations);
    assert_eq!(r.kills, kills);
    assert!(r.kills_at_startup >= 1);
    assert!(
        r.acknowledged_keyframes > kills,
        "too little was written to test: {r:?}"
    );
    assert!(r.sessions_completed > 0, "{r:?}");
}
