//! Server replicas over one PostgreSQL: what one replica writes, another
//! answers within 2 s; migrations race safely; a newer schema is refused;
//! the database restarted under load loses nothing acknowledged.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use crate::common::postgres::{Cluster, database};
use crate::common::server::{Server, kitti_bytes, pose_param};
use crate::common::{Drive, pose_error};
use crate::server::small_map;

use placemap::error::Error;
use placemap::store::{Frame, PgStore, Store, StoreConfig};

fn config(url: &str) -> StoreConfig {
    StoreConfig {
        url: Some(url.to_string()),
        ..Default::default()
    }
}

/// Polls `f` until it is true or 2 s pass (the issue's promise); returns
/// how long it took.
fn within_2s(what: &str, mut f: impl FnMut() -> bool) -> Duration {
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(2) {
        if f() {
            return t.elapsed();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("{what}: not within 2 s");
}

fn replica(url: &str, extra: &[(&str, &str)]) -> (Server, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let mut env = vec![("PLACEMAP_STORE", url)];
    env.extend_from_slice(extra);
    (Server::start(dir.path(), &env), dir)
}

#[test]
fn what_one_replica_writes_another_answers_within_2s() {
    let (Some(url), Some(drive)) = (database(), Drive::new()) else {
        return;
    };
    let (a, _da) = replica(&url, &[]);
    let (b, _db) = replica(&url, &[]);
    let (query, truth) = small_map(&a, drive, "shared");
    let path = "/v1/maps/shared/relocalize?k=3";
    let took = within_2s("B relocalizes A's map", || {
        b.post_scan(path, &query).status == 200
    });
    eprintln!("B answered {took:?} after A's session completed");
    let r = b.post_scan(path, &query).json().unwrap();
    let pose: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
    let (rot, te) = pose_error(&pose, &truth);
    assert!(rot < 1.0 && te < 0.3, "through B: {rot}° {te} m: {r}");
    let listed = b.http("GET", "/v1/maps/shared", None, b"").json().unwrap();
    assert_eq!(listed["indexed_keyframes"], 3, "{listed}");
    let found = b.post_scan("/v1/maps/shared/query?k=2", &query);
    assert_eq!(found.status, 200);
    // a session streamed over gRPC through B (its ids are reserved in
    // stream order, a database round trip each): A indexes it too
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let summary = rt.block_on(async {
        let mut client = b.grpc().await;
        let msgs = crate::server::upload_messages(drive, "shared", &[60, 70, 80]);
        client
            .upload_session(tokio_stream::iter(msgs))
            .await
            .unwrap()
            .into_inner()
    });
    assert_eq!(summary.keyframes.len(), 3, "{summary:?}");
    assert!(summary.keyframes.windows(2).all(|w| w[0] < w[1]));
    let indexed = |server: &Server| {
        server
            .http("GET", "/v1/maps/shared", None, b"")
            .json()
            .unwrap()["indexed_keyframes"]
            .as_u64()
            .unwrap()
    };
    within_2s("A indexes B's gRPC session", || indexed(&a) == 6);
    // a second session through B, then A sees it too
    let s = b
        .http("POST", "/v1/maps/shared/sessions", None, b"")
        .json()
        .unwrap()["session"]
        .as_u64()
        .unwrap();
    let (p, cloud) = drive.scan(40);
    let added = b.post_scan(
        &format!(
            "/v1/maps/shared/sessions/{s}/keyframes?pose={}&time=4",
            pose_param(&p)
        ),
        &kitti_bytes(&cloud),
    );
    assert_eq!(added.status, 201);
    assert_eq!(indexed(&a), 6, "an incomplete session is not indexed");
    let done = b.http(
        "POST",
        &format!("/v1/maps/shared/sessions/{s}/complete"),
        None,
        b"",
    );
    assert_eq!(done.status, 200);
    within_2s("A indexes B's session", || indexed(&a) == 7);
    assert!(a.metric("placemap_change_seq") >= 3.0);
    // deleted through B: A stops answering for it
    assert_eq!(b.http("DELETE", "/v1/maps/shared", None, b"").status, 204);
    within_2s("A forgets the map B deleted", || {
        a.post_scan(path, &query).status == 404
    });
    assert_eq!(a.http("GET", "/v1/maps/shared", None, b"").status, 404);
    // made again under its name through A, empty: B follows the new one
    let made = a.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "shared", "sensor": "hdl64"}"#,
    );
    assert_eq!(made.status, 201);
    within_2s("B sees the new map", || {
        b.http("GET", "/v1/maps/shared", None, b"").status == 200
    });
    assert_eq!(indexed(&b), 0);
    a.stop();
    b.stop();
}

#[test]
fn replicas_split_maps_by_glob() {
    let (Some(url), Some(drive)) = (database(), Drive::new()) else {
        return;
    };
    let (eu, _d1) = replica(&url, &[("PLACEMAP_MAPS", "eu-*")]);
    let (all, _d2) = replica(&url, &[]);
    let (query, _) = small_map(&all, drive, "us-austin");
    small_map(&all, drive, "eu-berlin");
    within_2s("the eu replica loads eu-berlin", || {
        eu.http("GET", "/v1/maps/eu-berlin", None, b"").status == 200
    });
    let us = eu.post_scan("/v1/maps/us-austin/relocalize", &query);
    assert_eq!(us.status, 404);
    assert!(String::from_utf8_lossy(&us.body).contains("service.maps"));
    let maps = eu.http("GET", "/v1/maps", None, b"").json().unwrap();
    assert_eq!(maps["maps"].as_array().unwrap().len(), 1, "{maps}");
}

#[test]
fn replicas_starting_together_migrate_an_empty_database_once() {
    for _ in 0..3 {
        let Some(url) = database() else { return };
        let barrier = Arc::new(std::sync::Barrier::new(4));
        let opened: Vec<_> = (0..4)
            .map(|_| {
                let (url, barrier) = (url.clone(), barrier.clone());
                std::thread::spawn(move || {
                    barrier.wait();
                    PgStore::open(&config(&url)).map(|s| s.maps().map(|m| m.len()))
                })
            })
            .collect();
        for o in opened {
            assert_eq!(o.join().unwrap().unwrap().unwrap(), 0);
        }
        let c = crate::common::postgres::shared().unwrap();
        let db = url.rsplit('/').next().unwrap().split('?').next().unwrap();
        let steps = c.sql(db, "SELECT count(*) FROM placemap_schema").unwrap();
        assert_eq!(
            steps,
            [placemap::store::postgres::MIGRATIONS.len().to_string()]
        );
    }
}

#[test]
fn a_database_of_a_newer_schema_is_refused() {
    let Some(url) = database() else { return };
    drop(PgStore::open(&config(&url)).unwrap());
    let c = crate::common::postgres::shared().unwrap();
    let db = url.rsplit('/').next().unwrap().split('?').next().unwrap();
    c.sql(
        db,
        "INSERT INTO placemap_schema (version, name) VALUES (99, 'future')",
    )
    .unwrap();
    match PgStore::open(&config(&url)) {
        Err(Error::SchemaTooNew {
            found, supported, ..
        }) => assert_eq!(
            (found, supported),
            (99, placemap::store::postgres::pg_schema_version())
        ),
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a newer schema was opened"),
    }
    let dir = tempfile::tempdir().unwrap();
    let said = crate::common::server::serve_refuses(dir.path(), &[("PLACEMAP_STORE", &url)]);
    assert!(said.contains("schema version 99"), "{said}");
    assert!(!said.contains("password"), "{said}");
}

#[test]
fn the_migrations_list_is_the_folder() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("migrations/postgres");
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".sql"))
        .collect();
    files.sort();
    let listed: Vec<String> = placemap::store::postgres::MIGRATIONS
        .iter()
        .map(|(v, name, _)| format!("{v:04}_{name}.sql"))
        .collect();
    assert_eq!(
        files, listed,
        "a migration file is missing from MIGRATIONS, or named otherwise"
    );
}

/// The database stopped (a fast shutdown) for a few seconds while clients
/// upload and relocalize, then started again: writes answer 503 while it
/// is down and relocalizations of the loaded map go on from memory; every
/// client recovers; every acknowledged keyframe is there after.
#[test]
fn the_database_restarted_under_load_loses_nothing_acknowledged() {
    let Some(drive) = Drive::new() else { return };
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let url = cluster.create_database();
    let (server, _d) = replica(&url, &[("PLACEMAP_REQUEST_TIMEOUT_MS", "10000")]);
    let (query, _) = small_map(&server, drive, "m");
    // the candidates' payloads are now cached
    let reloc = |s: &Server| s.post_scan("/v1/maps/m/relocalize?k=3", &query).status;
    assert_eq!(reloc(&server), 200);
    let scans: Vec<Vec<u8>> = [30, 50]
        .iter()
        .map(|&i| kitti_bytes(&drive.scan(i).1))
        .collect();
    let stop = Arc::new(AtomicBool::new(false));
    let unavailable = Arc::new(AtomicUsize::new(0));
    let server = Arc::new(server);
    let uploaders: Vec<_> = (0..2)
        .map(|c| {
            let (server, stop, unavailable, scans) = (
                server.clone(),
                stop.clone(),
                unavailable.clone(),
                scans.clone(),
            );
            std::thread::spawn(move || {
                let mut acked: Vec<(u64, String, Instant)> = Vec::new();
                let mut session = None;
                let mut n = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    let s = match session {
                        Some(s) => s,
                        None => {
                            let r = server.http("POST", "/v1/maps/m/sessions", None, b"");
                            if r.status != 201 {
                                assert_eq!(r.status, 503, "{}", String::from_utf8_lossy(&r.body));
                                unavailable.fetch_add(1, Ordering::Relaxed);
                                std::thread::sleep(Duration::from_millis(100));
                                continue;
                            }
                            let s = r.json().unwrap()["session"].as_u64().unwrap();
                            session = Some(s);
                            s
                        }
                    };
                    n += 1;
                    let pose = pose_param(&placemap::Pose::from_parts(
                        nalgebra::Vector3::new(c as f64, n as f64, 0.0),
                        nalgebra::UnitQuaternion::identity(),
                    ));
                    let r = server.post_scan(
                        &format!("/v1/maps/m/sessions/{s}/keyframes?pose={pose}&time={n}"),
                        &scans[c],
                    );
                    match r.status {
                        201 => {
                            let j = r.json().unwrap();
                            acked.push((
                                j["keyframe"].as_u64().unwrap(),
                                j["digest"].as_str().unwrap().to_string(),
                                Instant::now(),
                            ));
                        }
                        503 => {
                            unavailable.fetch_add(1, Ordering::Relaxed);
                            std::thread::sleep(Duration::from_millis(100));
                        }
                        other => panic!("{other}: {}", String::from_utf8_lossy(&r.body)),
                    }
                }
                (session, acked)
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(1500));
    cluster.pause();
    let t = Instant::now();
    let mut served_from_memory = 0;
    while t.elapsed() < Duration::from_secs(3) {
        if reloc(&server) == 200 {
            served_from_memory += 1;
        }
    }
    let ready = server.http("GET", "/readyz", None, b"");
    let said = String::from_utf8_lossy(&ready.body).into_owned();
    assert_eq!(
        server.metric("placemap_store_reachable{backend=\"postgres\"}"),
        0.0
    );
    cluster.resume();
    // every client recovers: the next writes go through
    let recovered = Instant::now();
    let resumed = recovered;
    let before = unavailable.load(Ordering::Relaxed);
    std::thread::sleep(Duration::from_secs(3));
    stop.store(true, Ordering::Relaxed);
    let results: Vec<_> = uploaders.into_iter().map(|u| u.join().unwrap()).collect();
    assert!(
        before > 0,
        "no write was refused while the database was down"
    );
    assert!(
        served_from_memory > 0,
        "no relocalization went on from memory"
    );
    assert!(said.contains("database does not answer"), "{said}");
    assert_eq!(reloc(&server), 200);
    // each client acknowledged writes after the restart, and all are there
    for (session, acked) in results {
        let s = session.expect("a session");
        assert!(
            acked.iter().any(|a| a.2 > resumed),
            "a client acknowledged nothing after the database came back"
        );
        let listed = server
            .http(
                "GET",
                &format!("/v1/maps/m/sessions/{s}/keyframes?verify=true&limit=1000"),
                None,
                b"",
            )
            .json()
            .unwrap();
        let listed: Vec<(u64, String, bool)> = listed["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|k| {
                (
                    k["id"].as_u64().unwrap(),
                    k["digest"].as_str().unwrap().to_string(),
                    k["verified"].as_bool().unwrap(),
                )
            })
            .collect();
        for (id, digest, _) in &acked {
            assert!(
                listed.iter().any(|(i, d, v)| i == id && d == digest && *v),
                "acknowledged keyframe {id} lost or changed"
            );
        }
        assert!(listed.len() >= acked.len());
    }
    eprintln!(
        "refused while down: {before}; relocalized from memory: {served_from_memory}; recovered within {:?}",
        recovered.elapsed()
    );
    Arc::try_unwrap(server).ok().unwrap().stop();
}

/// TLS to the database (rustls): with `sslmode=require` and the server's
/// CA in `store.ca_file` the store opens; a CA that did not sign the
/// server's certificate is refused, so the certificate is really checked.
#[test]
fn tls_to_the_database_checks_its_certificate() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let made = rcgen::generate_simple_self_signed(vec!["127.0.0.1".into()]).unwrap();
    cluster.put_file("server.crt", made.cert.pem().as_bytes());
    cluster.put_file("server.key", made.signing_key.serialize_pem().as_bytes());
    cluster
        .sql("postgres", "ALTER SYSTEM SET ssl = on")
        .unwrap();
    cluster.sql("postgres", "SELECT pg_reload_conf()").unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let url = cluster
        .create_database()
        .replace("sslmode=disable", "sslmode=require");
    let dir = tempfile::tempdir().unwrap();
    let ca = dir.path().join("ca.pem");
    std::fs::write(&ca, made.cert.pem()).unwrap();
    let with = |ca: &std::path::Path| StoreConfig {
        ca_file: Some(ca.to_path_buf()),
        startup_wait_s: 0,
        ..config(&url)
    };
    let store = PgStore::open(&with(&ca)).unwrap();
    assert!(store.maps().unwrap().is_empty());
    let ssl = cluster
        .sql(
            "postgres",
            "SELECT count(*) FROM pg_stat_ssl JOIN pg_stat_activity USING (pid) \
             WHERE ssl AND application_name = 'placemap'",
        )
        .unwrap();
    assert_ne!(ssl, ["0"], "no placemap connection used TLS");
    let other = rcgen::generate_simple_self_signed(vec!["127.0.0.1".into()]).unwrap();
    let wrong = dir.path().join("wrong.pem");
    std::fs::write(&wrong, other.cert.pem()).unwrap();
    match PgStore::open(&with(&wrong)) {
        Err(Error::Unavailable(why)) => eprintln!("refused as it should be: {why}"),
        Err(e) => panic!("refused, but as {e}"),
        Ok(_) => panic!("a server whose certificate no trusted CA signed was accepted"),
    }
}

/// `store.read_url`: lookups and payloads come from a streaming standby
/// (pg_basebackup); what it has not replayed yet (here, with its replay
/// paused, even the schema) comes from the primary, and so does everything
/// once the standby is down.
#[test]
fn reads_go_to_the_read_replica_and_fall_back_to_the_primary() {
    let Some(primary) = Cluster::start() else {
        return;
    };
    let url = primary.create_database();
    let standby = primary.standby();
    let db = url.rsplit('/').next().unwrap().split('?').next().unwrap();
    standby
        .sql("postgres", "SELECT pg_wal_replay_pause()")
        .unwrap();
    // no cache: every read below goes to a database
    let store = PgStore::open(&StoreConfig {
        read_url: Some(standby.url(db)),
        cache_mib: 0,
        ..config(&url)
    })
    .unwrap();
    let map = store.create_map("m", "hdl64", "").unwrap();
    let s = store.create_session(map.id, "test", Frame::Map).unwrap();
    let mut acked = Vec::new();
    for k in 0..3 {
        let kf = crate::store::keyframe(&store, map.id, s.id, k);
        let (_, digest) = store.add_keyframe(&kf).unwrap();
        acked.push((kf.id, digest));
    }
    let reads = |why: &str| {
        for (id, digest) in &acked {
            assert_eq!(
                &store.keyframe_digest(map.id, *id).unwrap(),
                digest,
                "{why}"
            );
            assert_eq!(
                store.placed_one(map.id, *id).unwrap().digest.as_ref(),
                Some(digest),
                "{why}"
            );
        }
        assert_eq!(store.queries(None, 5).unwrap().len(), 0, "{why}");
    };
    // the standby has not even the tables: the primary answers
    reads("the standby behind the schema");
    standby
        .sql("postgres", "SELECT pg_wal_replay_resume()")
        .unwrap();
    let t = Instant::now();
    while standby.sql(db, "SELECT count(*) FROM payloads") != Ok(vec!["3".to_string()]) {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the standby did not catch up"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // the primary down: the reads are the standby's alone
    primary.pause();
    reads("the primary down");
    primary.resume();
    // the standby down: the primary again
    standby.pause();
    reads("the standby down");
}

/// An odometry session uploaded through one replica is anchored by
/// exactly one of the two (their workers both see it owed; the advisory
/// lock lets one run it), and both index it after.
#[test]
fn an_odometry_session_is_anchored_once_and_indexed_by_every_replica() {
    let (Some(url), Some(drive)) = (database(), Drive::new()) else {
        return;
    };
    let (a, _da) = replica(&url, &[]);
    let (b, _db) = replica(&url, &[]);
    let json = Some("application/json");
    assert_eq!(
        a.http("POST", "/v1/maps", json, br#"{"name": "odo"}"#)
            .status,
        201
    );
    let frames: Vec<usize> = (0..60).step_by(10).collect();
    let truth: Vec<placemap::Pose> = frames.iter().map(|&i| drive.pose(i)).collect();
    let odometry = placemap::sim::drift::dead_reckoning(&truth, 2.0, 5);
    let s = a
        .http(
            "POST",
            "/v1/maps/odo/sessions",
            json,
            br#"{"frame": "odometry"}"#,
        )
        .json()
        .unwrap()["session"]
        .as_u64()
        .unwrap();
    for (k, &i) in frames.iter().enumerate() {
        let (_, cloud) = drive.scan(i);
        let path = format!(
            "/v1/maps/odo/sessions/{s}/keyframes?pose={}&time={k}",
            pose_param(&odometry[k])
        );
        assert_eq!(a.post_scan(&path, &kitti_bytes(&cloud)).status, 201);
    }
    let done = a.http(
        "POST",
        &format!("/v1/maps/odo/sessions/{s}/complete"),
        None,
        b"",
    );
    assert_eq!(done.status, 200);
    let t = Instant::now();
    let session = loop {
        let v = b
            .http("GET", &format!("/v1/maps/odo/sessions/{s}"), None, b"")
            .json()
            .unwrap();
        let state = v["anchor"]["state"].as_str().unwrap().to_string();
        if state != "pending" && state != "running" {
            break v;
        }
        assert!(t.elapsed() < Duration::from_secs(120), "{v}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(session["anchor"]["state"], "anchored", "{session}");
    // one run, by one replica: the other found it done under its claim
    assert_eq!(session["anchor"]["runs"], 1, "{session}");
    let indexed = |server: &Server| {
        server
            .http("GET", "/v1/maps/odo", None, b"")
            .json()
            .unwrap()["indexed_keyframes"]
            .as_u64()
            .unwrap()
    };
    within_2s("A indexes the anchored session", || indexed(&a) == 6);
    within_2s("B indexes the anchored session", || indexed(&b) == 6);
    a.stop();
    b.stop();
}
