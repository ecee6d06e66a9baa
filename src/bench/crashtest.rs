//! `placemap crashtest`: the server binary is killed with SIGKILL at random
//! moments while several clients stream keyframes into it, and at start-up
//! (index rebuild, migrations); after every kill it is restarted and the
//! store checked against what the clients were told (qdrant's crasher,
//! sled's crash tests); `--migration-kills` aims kills inside an older
//! store's compact re-encoding. The invariants:
//!
//! - every acknowledged keyframe is there, byte-identical (its digest);
//! - no phantom keyframes (each stored one was sent) and no duplicates;
//! - a session acknowledged complete is complete; one never asked to
//!   complete is not;
//! - the index equals the store: a keyframe is indexed exactly when its
//!   session is indexable (complete, and in the map frame or anchored),
//!   and the map's index holds all of those;
//! - anchoring (two sessions in five are odometry sessions; a restart
//!   runs what a kill left owed at once, so kills land mid-run): an anchored session's keyframes all have
//!   their optimized pose beside their uploaded one, never part of them;
//!   after the last clean start every owed session is anchored again
//!   (none left pending or running, none failed);
//! - everything present at the first start (a fixture) stays as it was.
//!
//! With `--store postgres://…` the killed server is one replica over that
//! database, and a second replica runs beside it all along, never killed:
//! after each restart its index must equal the store's too (it follows
//! through the change feed, within 3 s).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;

use super::load::{Spawned, serve_command, spawn};
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::server::http1::{Send, request};

/// What to crash, and how often.
pub struct CrashConfig {
    /// The `placemap` binary to run as the server.
    pub exe: PathBuf,
    /// The store (made fresh, or a copy of `from`).
    pub data: PathBuf,
    pub from: Option<PathBuf>,
    /// A PostgreSQL URL: the store is that database (its `crash` map is
    /// dropped at the first start), with a replica beside the one killed.
    pub store: Option<String>,
    pub kills: usize,
    /// Of the kills, how many to aim at the compact re-encoding (schema
    /// 7's step) of an older `from` store: each start killed once the step
    /// has begun, until one gets through it.
    pub migration_kills: usize,
    pub clients: usize,
    pub seed: u64,
    /// Scans the clients send (KITTI `.bin` bytes), round robin.
    pub scans: Vec<Vec<u8>>,
}

#[derive(Debug, Default, Clone, Serialize)]
pub struct CrashReport {
    pub kills: usize,
    /// Of those, while starting (rebuild or migration).
    pub kills_at_startup: usize,
    /// Of those, while re-encoding the keyframes compactly.
    pub kills_migrating: usize,
    /// Keyframes present at the first clean start (a fixture's), each
    /// verified against its digest then and at every later check.
    pub baseline_keyframes: usize,
    pub acknowledged_keyframes: usize,
    /// Stored though the kill came before the answer: allowed, counted.
    pub durable_unacknowledged: usize,
    pub sessions: usize,
    pub sessions_completed: usize,
    /// Odometry sessions at the end, anchored and unanchored.
    pub anchored: usize,
    pub unanchored: usize,
    pub checks: usize,
    pub violations: Vec<String>,
    pub restart_ms_max: f64,
    pub seconds: f64,
}

/// What the clients were told, and what they sent.
#[derive(Default)]
struct Ledger {
    /// (session, id) → digest, once acknowledged.
    acked: HashMap<u64, (u64, String)>,
    /// Times sent (each keyframe's time is unique: it names it).
    sent_times: HashSet<u64>,
    /// Sessions the server said it created; and which it said completed,
    /// and which a client asked to complete (answer or not).
    sessions: HashSet<u64>,
    completed: HashSet<u64>,
    asked_complete: HashSet<u64>,
    /// Sessions created in their own odometry frame.
    odometry: HashSet<u64>,
    /// Keyframe id → digest at the first start (the fixture's).
    baseline: BTreeMap<u64, String>,
}

impl Ledger {
    /// Writes the clients were told of: keyframes acknowledged and
    /// sessions acknowledged complete.
    fn written(&self) -> usize {
        self.acked.len() + self.completed.len()
    }

    /// Odometry sessions acknowledged complete: each one owes anchoring.
    fn odometry_completed(&self) -> usize {
        self.completed.intersection(&self.odometry).count()
    }
}

const MAP: &str = "crash";

fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    ct: Option<&str>,
    body: &[u8],
) -> Result<crate::server::http1::Http> {
    request(
        addr,
        method,
        path,
        Send {
            content_type: ct,
            body,
            ..Default::default()
        },
    )
}

/// Every keyframe of every session of every map: (map, session, id, time,
/// digest, indexed), with each session's completeness and each map's
/// indexed count.
struct Snapshot {
    keyframes: Vec<(String, u64, u64, f64, String, bool)>,
    sessions: Vec<(String, u64, bool, u64)>,
    indexed: HashMap<String, u64>,
    /// Odometry sessions: id → (anchor state, keyframes with both poses,
    /// keyframes with only the uploaded one).
    anchors: HashMap<u64, (String, u64, u64)>,
}

impl Snapshot {
    /// Whether a session's keyframes belong in the index.
    fn indexable(&self, session: u64) -> bool {
        let complete = self.sessions.iter().any(|s| s.1 == session && s.2);
        complete && self.anchors.get(&session).is_none_or(|a| a.0 == "anchored")
    }

    /// Odometry sessions still owed a run.
    fn owed(&self) -> usize {
        let complete: HashSet<u64> = self.sessions.iter().filter(|s| s.2).map(|s| s.1).collect();
        self.anchors
            .iter()
            .filter(|(id, a)| complete.contains(id) && (a.0 == "pending" || a.0 == "running"))
            .count()
    }
}

/// Marks a listed digest that is not the one written with the bytes.
const DIGEST_MISMATCH: &str = " (not the digest written with it)";

fn pages(addr: SocketAddr, path: &str, field: &str) -> Result<Vec<serde_json::Value>> {
    let mut out = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let sep = if path.contains('?') { '&' } else { '?' };
        let url = match &cursor {
            None => format!("{path}{sep}limit=1000"),
            Some(c) => format!("{path}{sep}limit=1000&cursor={c}"),
        };
        let r = http(addr, "GET", &url, None, b"")?;
        if r.status != 200 {
            return Err(Error::Unavailable(format!("GET {url}: {}", r.status)));
        }
        let v = r.json()?;
        out.extend(v[field].as_array().cloned().unwrap_or_default());
        match v["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => return Ok(out),
        }
    }
}

impl Snapshot {
    /// The keyframes of `map`'s indexable sessions: what its index must
    /// hold.
    fn complete_keyframes(&self, map: &str) -> u64 {
        let complete: HashSet<u64> = self
            .sessions
            .iter()
            .filter(|s| s.0 == map && self.indexable(s.1))
            .map(|s| s.1)
            .collect();
        self.keyframes
            .iter()
            .filter(|k| k.0 == map && complete.contains(&k.1))
            .count() as u64
    }
}

/// Each map's indexed keyframes, as a server lists them.
fn indexed(addr: SocketAddr) -> Result<HashMap<String, u64>> {
    Ok(pages(addr, "/v1/maps", "maps")?
        .iter()
        .map(|m| {
            (
                m["name"].as_str().unwrap_or_default().to_string(),
                m["indexed_keyframes"].as_u64().unwrap_or(0),
            )
        })
        .collect())
}

/// A session as listed: (map, id, complete, keyframes, anchor state).
type SessionState = (String, u64, bool, u64, String);

/// Each map's sessions as listed.
fn session_states(addr: SocketAddr, maps: &[String]) -> Result<Vec<SessionState>> {
    let mut out = Vec::new();
    for name in maps {
        for s in pages(addr, &format!("/v1/maps/{name}/sessions"), "sessions")? {
            out.push((
                name.clone(),
                s["id"].as_u64().unwrap_or(0),
                s["complete"].as_bool().unwrap_or(false),
                s["keyframes"].as_u64().unwrap_or(0),
                s["anchor"]["state"]
                    .as_str()
                    .unwrap_or_default()
                    .to_string(),
            ));
        }
    }
    Ok(out)
}

/// A snapshot that no anchoring run ended in the middle of: its sessions
/// are listed before their keyframes, so a run that ends between the two
/// (a restart's owed run, or the replica beside) shows keyframes indexed
/// under a session still `running`. Such a snapshot is taken again, as is
/// one whose sessions' states or maps' indexed counts changed while it
/// was taken.
fn snapshot(addr: SocketAddr) -> Result<Snapshot> {
    let mut tries = 0;
    loop {
        let snap = snapshot_once(addr)?;
        let mut maps: Vec<String> = snap.indexed.keys().cloned().collect();
        maps.sort();
        let mut before = session_states(addr, &maps)?;
        let mut during: Vec<SessionState> = snap
            .sessions
            .iter()
            .map(|(m, id, complete, n)| {
                let state = snap
                    .anchors
                    .get(id)
                    .map(|a| a.0.clone())
                    .unwrap_or_default();
                (m.clone(), *id, *complete, *n, state)
            })
            .collect();
        before.sort();
        during.sort();
        // the maps' indexed counts are read first, so a run that ended
        // before the sessions were listed shows them anchored over a
        // count from before (seen under load: "indexes 0 keyframes; its
        // complete sessions hold 3"); they are read again too
        let counts = indexed(addr)?;
        tries += 1;
        if (before == during && counts == snap.indexed) || tries >= 20 {
            return Ok(snap);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn snapshot_once(addr: SocketAddr) -> Result<Snapshot> {
    let mut snap = Snapshot {
        keyframes: Vec::new(),
        sessions: Vec::new(),
        indexed: indexed(addr)?,
        anchors: HashMap::new(),
    };
    for name in snap.indexed.keys() {
        for s in pages(addr, &format!("/v1/maps/{name}/sessions"), "sessions")? {
            let id = s["id"].as_u64().unwrap_or(0);
            let complete = s["complete"].as_bool().unwrap_or(false);
            snap.sessions.push((
                name.clone(),
                id,
                complete,
                s["keyframes"].as_u64().unwrap_or(0),
            ));
            if let Some(state) = s["anchor"]["state"].as_str() {
                snap.anchors.insert(id, (state.to_string(), 0, 0));
            }
            // verify: each digest hashed from the bytes as they are now,
            // not the one stored beside them
            let path = format!("/v1/maps/{name}/sessions/{id}/keyframes?verify=true");
            let anchor = s["anchor"]["state"].as_str().map(str::to_string);
            for k in pages(addr, &path, "keyframes")? {
                if let Some(state) = &anchor {
                    let a = snap.anchors.entry(id).or_insert((state.clone(), 0, 0));
                    match (k["pose"].is_array(), k["odometry_pose"].is_array()) {
                        (true, true) => a.1 += 1,
                        _ => a.2 += 1,
                    }
                }
                let mut digest = k["digest"].as_str().unwrap_or_default().to_string();
                if k["verified"].as_bool() != Some(true) {
                    digest.push_str(DIGEST_MISMATCH);
                }
                snap.keyframes.push((
                    name.clone(),
                    id,
                    k["id"].as_u64().unwrap_or(0),
                    k["time"].as_f64().unwrap_or(-1.0),
                    digest,
                    k["indexed"].as_bool().unwrap_or(false),
                ));
            }
        }
    }
    Ok(snap)
}

/// The invariants, against the ledger; violations are described.
fn check(snap: &Snapshot, ledger: &Ledger, report: &mut CrashReport) {
    report.checks += 1;
    let mut bad = |m: String| {
        if report.violations.len() < 50 {
            report.violations.push(m);
        }
    };
    let stored: HashMap<u64, &(String, u64, u64, f64, String, bool)> =
        snap.keyframes.iter().map(|k| (k.2, k)).collect();
    for (id, (session, digest)) in &ledger.acked {
        match stored.get(id) {
            None => bad(format!(
                "acknowledged keyframe {id} (session {session}) is gone"
            )),
            Some(k) if &k.4 != digest => {
                bad(format!("keyframe {id} changed: {} → {}", digest, k.4))
            }
            Some(k) if k.1 != *session => bad(format!("keyframe {id} moved to session {}", k.1)),
            _ => {}
        }
    }
    for (id, digest) in &ledger.baseline {
        if digest.ends_with(DIGEST_MISMATCH) {
            bad(format!("keyframe {id} of the first start{digest}"));
        }
        match stored.get(id) {
            Some(k) if &k.4 == digest => {}
            _ => bad(format!(
                "keyframe {id} of the first start is gone or changed"
            )),
        }
    }
    let mut times = HashSet::new();
    let complete: HashMap<u64, bool> = snap.sessions.iter().map(|s| (s.1, s.2)).collect();
    let mut per_session: HashMap<u64, u64> = HashMap::new();
    for (map, session, id, time, _, indexed) in &snap.keyframes {
        *per_session.entry(*session).or_default() += 1;
        if map == MAP {
            let t = *time as u64;
            if !ledger.sent_times.contains(&t) {
                bad(format!("phantom keyframe {id}: time {time} was never sent"));
            }
            if !times.insert(t) {
                bad(format!("duplicate keyframe {id}: time {time} stored twice"));
            }
        }
        let want = snap.indexable(*session);
        if *indexed != want {
            bad(format!(
                "keyframe {id}: indexed {indexed} but its session {session} is {}indexable (complete {:?}, anchor {:?})",
                if want { "" } else { "not " },
                complete.get(session),
                snap.anchors.get(session).map(|a| &a.0)
            ));
        }
    }
    for (id, (state, both, one)) in &snap.anchors {
        if state == "anchored" && *one > 0 {
            bad(format!(
                "session {id} is anchored, and {one} of its keyframes have no optimized pose"
            ));
        }
        if state != "anchored" && *both > 0 {
            bad(format!(
                "session {id} is {state}, and {both} of its keyframes have a map-frame pose"
            ));
        }
        if state == "failed" {
            bad(format!("session {id}'s anchoring failed"));
        }
    }
    for (map, id, is_complete, count) in &snap.sessions {
        if ledger.completed.contains(id) && !is_complete {
            bad(format!(
                "session {id} was acknowledged complete, and is not"
            ));
        }
        if map == MAP && *is_complete && !ledger.asked_complete.contains(id) {
            bad(format!("session {id} is complete, and no client asked"));
        }
        let listed = per_session.get(id).copied().unwrap_or(0);
        if listed != *count {
            bad(format!(
                "session {id} counts {count} keyframes and lists {listed}"
            ));
        }
    }
    for (map, n) in &snap.indexed {
        let want = snap.complete_keyframes(map);
        if *n != want {
            bad(format!(
                "map {map} indexes {n} keyframes; its complete sessions hold {want}"
            ));
        }
    }
}

fn rest_addr(s: &Spawned) -> Result<SocketAddr> {
    s.rest
        .parse()
        .map_err(|_| Error::Unavailable(format!("REST address {:?}", s.rest)))
}

/// The replica beside the killed one must index what the store says its
/// indexable sessions hold (as the restarted replica lists them, its
/// snapshot checked against the ledger) within a few seconds: it follows
/// the change feed. The store is listed again each try, since an
/// anchoring may finish on either replica meanwhile.
fn check_beside(addr: SocketAddr, main: SocketAddr, report: &mut CrashReport) -> Result<()> {
    let t = Instant::now();
    loop {
        let store = snapshot(main)?;
        let want: HashMap<&String, u64> = store
            .indexed
            .keys()
            .map(|m| (m, store.complete_keyframes(m)))
            .collect();
        let seen = indexed(addr)?;
        let differs: Vec<String> = want
            .iter()
            .filter(|(m, n)| seen.get(m.as_str()) != Some(n))
            .map(|(m, n)| format!("{m}: {:?} of {n}", seen.get(m.as_str())))
            .collect();
        if differs.is_empty() {
            return Ok(());
        }
        if t.elapsed() > Duration::from_secs(6) {
            report.violations.push(format!(
                "the replica beside indexes otherwise than the store after 6 s: {}",
                differs.join(", ")
            ));
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn kill(s: &mut Spawned) {
    let _ = s.child.kill(); // SIGKILL on Unix
    let _ = s.child.wait();
}

fn lock(l: &Mutex<Ledger>) -> std::sync::MutexGuard<'_, Ledger> {
    l.lock().unwrap_or_else(|e| e.into_inner())
}

/// One client: sessions of a few keyframes each, completed or abandoned.
fn client(
    addr: SocketAddr,
    ledger: Arc<Mutex<Ledger>>,
    scans: Arc<Vec<Vec<u8>>>,
    mut rng: Rng,
    next_time: Arc<std::sync::atomic::AtomicU64>,
    stop: Arc<AtomicBool>,
) {
    while !stop.load(Ordering::Relaxed) {
        // two sessions in five come in their own odometry frame; a restart anchors what a kill left owed at once,
        // so the kills at start-up land mid-anchoring too
        let odometry = rng.range(0.0, 1.0) < 0.4;
        let body: &[u8] = if odometry {
            br#"{"frame": "odometry"}"#
        } else {
            b""
        };
        let ct = odometry.then_some("application/json");
        let Ok(r) = http(addr, "POST", &format!("/v1/maps/{MAP}/sessions"), ct, body) else {
            return;
        };
        let Some(session) = r.json().ok().and_then(|v| v["session"].as_u64()) else {
            return;
        };
        {
            let mut l = lock(&ledger);
            l.sessions.insert(session);
            if odometry {
                l.odometry.insert(session);
            }
        }
        let n = if odometry {
            2 + (rng.range(0.0, 2.0) as usize)
        } else {
            1 + (rng.range(0.0, 4.0) as usize)
        };
        for k in 0..n {
            let t = next_time.fetch_add(1, Ordering::Relaxed);
            let scan = &scans[(t as usize) % scans.len()];
            // an odometry session's increments stay within the limits
            let x = if odometry { k as u64 } else { t };
            let pose = format!("1,0,0,{x},0,1,0,0,0,0,1,0");
            let path = format!("/v1/maps/{MAP}/sessions/{session}/keyframes?pose={pose}&time={t}");
            lock(&ledger).sent_times.insert(t);
            let Ok(r) = http(addr, "POST", &path, Some("application/octet-stream"), scan) else {
                return;
            };
            let Ok(v) = r.json() else { return };
            if r.status != 201 {
                return;
            }
            let (Some(id), Some(d)) = (v["keyframe"].as_u64(), v["digest"].as_str()) else {
                return;
            };
            lock(&ledger).acked.insert(id, (session, d.to_string()));
        }
        // most sessions complete; some are abandoned, as a dead job's are
        if rng.range(0.0, 1.0) < 0.7 {
            lock(&ledger).asked_complete.insert(session);
            let path = format!("/v1/maps/{MAP}/sessions/{session}/complete");
            match http(addr, "POST", &path, None, b"") {
                Ok(r) if r.status == 200 => {
                    lock(&ledger).completed.insert(session);
                }
                _ => return,
            }
        }
    }
}

/// Runs the harness; the report lists every violation found.
pub fn run(c: &CrashConfig) -> Result<CrashReport> {
    let t0 = Instant::now();
    let _ = std::fs::remove_dir_all(&c.data);
    if let Some(from) = &c.from {
        copy_dir(from, &c.data)?;
    }
    std::fs::create_dir_all(&c.data).map_err(|e| Error::io(&c.data, e))?;
    let mut rng = Rng::new(c.seed);
    let mut report = CrashReport::default();
    let ledger = Arc::new(Mutex::new(Ledger::default()));
    let scans = Arc::new(c.scans.clone());
    let next_time = Arc::new(std::sync::atomic::AtomicU64::new(1));
    let mut env: Vec<(String, String)> = vec![("RUST_LOG".into(), "error".into())];
    if let Some(url) = &c.store {
        env.push(("PLACEMAP_STORE".into(), url.clone()));
    }
    // the replica beside: its own (unused) folder, the same database
    let beside_dir = c.data.join("beside");
    let mut beside = match &c.store {
        Some(_) => {
            let mut s = spawn(&c.exe, &beside_dir, &env)?;
            let addr = rest_addr(&s)?;
            let gone = http(addr, "DELETE", &format!("/v1/maps/{MAP}"), None, b"")?;
            if gone.status != 204 && gone.status != 404 {
                kill(&mut s);
                return Err(Error::Unavailable(format!(
                    "dropping the earlier {MAP} map: {}",
                    gone.status
                )));
            }
            Some((s, addr))
        }
        None => None,
    };
    let mut first = true;
    let mut aimed = c.migration_kills;
    while report.kills < c.kills {
        if aimed > 0 && c.from.is_some() {
            let killed = kill_while_reencoding(c, &env, &mut rng)?;
            if killed {
                report.kills += 1;
                report.kills_at_startup += 1;
                report.kills_migrating += 1;
                aimed -= 1;
                first = false;
                continue;
            }
            // it got through the step: nothing left to aim at
            aimed = 0;
        }
        // a kill during start-up (migrations at the first, index rebuilds
        // later) one time in four, and always first
        if first || rng.range(0.0, 1.0) < 0.25 {
            let mut child = serve_command(&c.exe, &c.data)
                .envs(env.iter().map(|(k, v)| (k, v)))
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .map_err(|e| Error::Unavailable(format!("starting the server: {e}")))?;
            std::thread::sleep(Duration::from_millis(rng.range(0.0, 60.0) as u64));
            let _ = child.kill();
            let _ = child.wait();
            report.kills += 1;
            report.kills_at_startup += 1;
            first = false;
            continue;
        }
        let t = Instant::now();
        let mut server = spawn(&c.exe, &c.data, &env)?;
        report.restart_ms_max = report.restart_ms_max.max(t.elapsed().as_secs_f64() * 1e3);
        let addr = rest_addr(&server)?;
        let snap = snapshot(addr)?;
        if let Some((_, b)) = &beside {
            check_beside(*b, addr, &mut report)?;
        }
        {
            let mut l = lock(&ledger);
            if l.baseline.is_empty() {
                l.baseline = snap
                    .keyframes
                    .iter()
                    .filter(|k| k.0 != MAP)
                    .map(|k| (k.2, k.4.clone()))
                    .collect();
                report.baseline_keyframes = l.baseline.len();
            }
            check(&snap, &l, &mut report);
        }
        let made = http(
            addr,
            "POST",
            "/v1/maps",
            Some("application/json"),
            br#"{"name": "crash"}"#,
        )?;
        if made.status != 201 && made.status != 409 {
            return Err(Error::Unavailable(format!(
                "creating the map: {}",
                made.status
            )));
        }
        let stop = Arc::new(AtomicBool::new(false));
        let workers: Vec<_> = (0..c.clients)
            .map(|w| {
                let (l, s, n, st) = (
                    ledger.clone(),
                    scans.clone(),
                    next_time.clone(),
                    stop.clone(),
                );
                let r = Rng::new(c.seed ^ ((report.kills as u64) << 8) ^ w as u64);
                std::thread::spawn(move || client(addr, l, s, r, n, st))
            })
            .collect();
        let (upload, written) = (Instant::now(), lock(&ledger).written());
        let aim = written + 1 + rng.range(0.0, 8.0) as usize;
        // from the middle of the run on, until an odometry session has
        // completed, its completion too: a session of 2–3 keyframes and a
        // completion seldom fit in 1–8 writes shared by three clients, and
        // a run once ended with nothing to anchor (10 sessions complete,
        // none of them odometry)
        let anchoring = report.kills >= c.kills / 2 && lock(&ledger).odometry_completed() == 0;
        await_writes(&ledger, aim, anchoring, &workers);
        // then a random moment within about one write's time, so the kill
        // lands inside a request as often as between two
        let per_write = upload.elapsed() / (lock(&ledger).written() - written).max(1) as u32;
        std::thread::sleep(per_write.mul_f32(rng.range(0.0, 1.0)));
        kill(&mut server);
        stop.store(true, Ordering::Relaxed);
        for w in workers {
            let _ = w.join();
        }
        report.kills += 1;
    }
    // the last word: a clean start, the owed anchoring done again, the
    // invariants, a clean stop
    let mut server = spawn(&c.exe, &c.data, &env)?;
    let addr = rest_addr(&server)?;
    let t = Instant::now();
    let mut snap = snapshot(addr)?;
    while snap.owed() > 0 && t.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(250));
        snap = snapshot(addr)?;
    }
    if snap.owed() > 0 {
        report.violations.push(format!(
            "{} odometry sessions still wait to be anchored 120 s after the last start",
            snap.owed()
        ));
    }
    report.anchored = snap.anchors.values().filter(|a| a.0 == "anchored").count();
    report.unanchored = snap
        .anchors
        .values()
        .filter(|a| a.0 == "unanchored")
        .count();
    if let Some((_, b)) = &beside {
        check_beside(*b, addr, &mut report)?;
    }
    let l = lock(&ledger);
    check(&snap, &l, &mut report);
    kill(&mut server);
    if let Some((s, _)) = &mut beside {
        kill(s);
    }
    let acked: HashSet<u64> = l.acked.keys().copied().collect();
    report.acknowledged_keyframes = acked.len();
    report.durable_unacknowledged = snap
        .keyframes
        .iter()
        .filter(|k| k.0 == MAP && !acked.contains(&k.2))
        .count();
    report.sessions = l.sessions.len();
    report.sessions_completed = l.completed.len();
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

/// Waits until the clients have been told of `aim` writes in all (and,
/// with `anchoring`, of an odometry session's completion), or they have
/// all stopped, or a minute has passed.
///
/// The kill comes after so many answers rather than after a random time.
/// Landing CI once ran this beside the GPU tests, which took both cores:
/// 150–1500 ms gave three clients 18 keyframes in 14 uploads, too few to
/// test, where the same seed wrote plenty on an idle machine. Counting
/// answers makes a slow machine's run longer, not emptier.
fn await_writes(
    ledger: &Mutex<Ledger>,
    aim: usize,
    anchoring: bool,
    workers: &[std::thread::JoinHandle<()>],
) {
    let t = Instant::now();
    let short = |l: &Ledger| l.written() < aim || (anchoring && l.odometry_completed() == 0);
    while short(&lock(ledger))
        && !workers.iter().all(|w| w.is_finished())
        && t.elapsed() < Duration::from_secs(60)
    {
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// One start of an older store, killed a random 0–300 ms after its
/// compact re-encoding began (the step logs its start and its progress);
/// false, unkilled but stopped, when the start got through the step
/// (or had none to run) before the kill.
fn kill_while_reencoding(c: &CrashConfig, env: &[(String, String)], rng: &mut Rng) -> Result<bool> {
    use std::io::BufRead;
    let mut child = serve_command(&c.exe, &c.data)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| Error::Unavailable(format!("starting the server: {e}")))?;
    // the step's start on stderr; ready (its addresses on stdout) or an
    // exit before it means there was nothing to kill
    let (tx, rx) = std::sync::mpsc::channel::<bool>();
    let stderr = child.stderr.take();
    let stdout = child.stdout.take();
    let said = tx.clone();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr?).lines() {
            let line = line.ok()?;
            if line.contains("keyframes in the compact encoding") {
                let _ = said.send(true);
            }
        }
        Some(())
    });
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout?).lines() {
            if line.ok()?.starts_with("placemap gRPC on ") {
                let _ = tx.send(false);
            }
        }
        let _ = tx.send(false);
        Some(())
    });
    let migrating = rx.recv_timeout(Duration::from_secs(60)).unwrap_or(false);
    if migrating {
        std::thread::sleep(Duration::from_millis(rng.range(0.0, 300.0) as u64));
    }
    // a start that got through is stopped here too: the loop starts its own
    let _ = child.kill();
    let _ = child.wait();
    Ok(migrating)
}

fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).map_err(|e| Error::io(to, e))?;
    for e in std::fs::read_dir(from).map_err(|e| Error::io(from, e))? {
        let e = e.map_err(|e| Error::io(from, e))?;
        let dest = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &dest)?;
        } else {
            std::fs::copy(e.path(), &dest).map_err(|err| Error::io(&dest, err))?;
        }
    }
    Ok(())
}

/// `placemap crashtest`: the harness, run from the command line.
pub fn command(config: CrashConfig, json: bool) -> Result<()> {
    let r = run(&config)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
    } else {
        println!(
            "{} kills ({} at start-up), {} checks: {} keyframes acknowledged, {} more durable unacknowledged, {} sessions ({} completed; odometry sessions at the end: {} anchored, {} unanchored); longest restart {:.0} ms; {:.0} s",
            r.kills,
            r.kills_at_startup,
            r.checks,
            r.acknowledged_keyframes,
            r.durable_unacknowledged,
            r.sessions,
            r.sessions_completed,
            r.anchored,
            r.unanchored,
            r.restart_ms_max,
            r.seconds
        );
        for v in &r.violations {
            println!("VIOLATION: {v}");
        }
    }
    if r.violations.is_empty() {
        Ok(())
    } else {
        Err(Error::Store(format!(
            "{} invariant violations",
            r.violations.len()
        )))
    }
}

/// The crash harness's scans: the first four of a folder, every 4th point
/// (light enough that a debug build ingests several a second).
pub fn crashtest_scans(dir: &Path) -> Result<Vec<Vec<u8>>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "bin"))
        .collect();
    files.sort();
    files
        .iter()
        .take(4)
        .map(|f| {
            let c = crate::io::read_cloud(f)?;
            Ok(crate::io::kitti_bin_bytes(&c.select(|i| i % 4 == 0)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The checker itself: a clean snapshot passes, and each kind of
    /// damage is named.
    #[test]
    fn the_invariants_catch_each_kind_of_damage() {
        let kf = |session, id, time: f64, digest: &str, indexed| {
            (
                MAP.to_string(),
                session,
                id,
                time,
                digest.to_string(),
                indexed,
            )
        };
        let good = Snapshot {
            keyframes: vec![
                kf(1, 10, 1.0, "a", true),
                kf(2, 11, 2.0, "b", false),
                kf(3, 13, 3.0, "d", false),
            ],
            sessions: vec![
                (MAP.into(), 1, true, 1),
                (MAP.into(), 2, false, 1),
                (MAP.into(), 3, true, 1),
            ],
            indexed: HashMap::from([(MAP.to_string(), 1)]),
            // session 3: an odometry session, complete, not yet anchored
            anchors: HashMap::from([(3, ("pending".to_string(), 0, 1))]),
        };
        let mut ledger = Ledger::default();
        ledger.acked.insert(10, (1, "a".into()));
        ledger.acked.insert(11, (2, "b".into()));
        ledger.acked.insert(13, (3, "d".into()));
        ledger.sent_times.extend([1, 2, 3]);
        ledger.completed.extend([1, 3]);
        ledger.asked_complete.extend([1, 3]);
        let run = |snap: &Snapshot, ledger: &Ledger| {
            let mut r = CrashReport::default();
            check(snap, ledger, &mut r);
            r.violations
        };
        assert!(run(&good, &ledger).is_empty(), "{:?}", run(&good, &ledger));
        let damaged = |f: &dyn Fn(&mut Snapshot)| {
            let mut s = Snapshot {
                keyframes: good.keyframes.clone(),
                sessions: good.sessions.clone(),
                indexed: good.indexed.clone(),
                anchors: good.anchors.clone(),
            };
            f(&mut s);
            run(&s, &ledger).join("; ")
        };
        assert!(damaged(&|s| s.keyframes.truncate(1)).contains("is gone"));
        assert!(damaged(&|s| s.keyframes[0].4 = "x".into()).contains("changed"));
        assert!(damaged(&|s| s.keyframes.push(kf(2, 12, 9.0, "c", false))).contains("phantom"));
        assert!(damaged(&|s| s.keyframes.push(kf(2, 12, 2.0, "c", false))).contains("duplicate"));
        assert!(damaged(&|s| s.sessions[0].2 = false).contains("acknowledged complete"));
        assert!(damaged(&|s| s.sessions[1].2 = true).contains("no client asked"));
        assert!(damaged(&|s| s.keyframes[1].5 = true).contains("indexed true"));
        assert!(damaged(&|s| s.sessions[0].3 = 5).contains("counts 5"));
        // an odometry session indexed before it is anchored
        assert!(damaged(&|s| s.keyframes[2].5 = true).contains("not indexable"));
        // anchored with some keyframes still at their uploaded poses only
        assert!(
            damaged(&|s| {
                s.anchors.insert(3, ("anchored".into(), 0, 1));
                s.keyframes[2].5 = true;
                s.indexed.insert(MAP.into(), 2);
            })
            .contains("have no optimized pose")
        );
        assert!(
            damaged(&|s| {
                s.anchors.insert(3, ("failed".into(), 0, 1));
            })
            .contains("failed")
        );
        assert_eq!(good.owed(), 1);
        assert!(
            damaged(&|s| {
                s.indexed.insert(MAP.into(), 2);
            })
            .contains("indexes 2")
        );
    }
}
