//! `placemap bench scale`: a map of up to a million keyframes, served as a
//! replica serves it, on sled or PostgreSQL.
//!
//! The map starts as a real one: a drive simulated along KITTI 00 (every
//! 3rd frame, 1514 keyframes) and uploaded through the server, so its
//! keyframes are what ingest makes. It then grows to each size asked for
//! with keyframes made from those ([`super::synth::keyframe_like`]):
//! descriptors perturbed, payloads jittered, each put in a tile of the
//! plane 4 km from every other (so none lies near a real query's place),
//! written straight into the store with the index code the map makes of
//! it, as ingest writes it. Rendering and preparing a million scans would
//! take days here; perturbing takes minutes.
//!
//! At each size the server is started on the store and measured: the
//! store's bytes and the replica's memory a keyframe, the start-up to
//! `/readyz`, then `Query` and `Relocalize` (one client) with real
//! simulated scans between the real keyframes, judged against their true
//! poses. Recall@1 at the real map's own size against each larger size is
//! what shows whether the made keyframes are easy to tell from the places
//! they were made from, and the share of them among the top-k candidates
//! at other places, against their share of the map, says how often they
//! compete with real places elsewhere.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rayon::prelude::*;
use serde::Serialize;

use crate::client::{Remote, connect, error_of};
use crate::descriptor::{Ring, ScanContext, ScanContextConfig};
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::service::{MapService, QueryTimingsMs, ServiceConfig};
use crate::store::{Frame, KeyframeMeta, KeyframeRecord, PgStore, SledStore, Store, StoreConfig};

use super::load::{self, Latency, LoadConfig};

/// The map's name in the store.
const MAP: &str = "bench";
/// A true place: within this distance of the query's true position (m),
/// about three keyframe spacings.
const PLACE_M: f64 = 10.0;
/// Candidates farther than this from the truth (m) are other places: the
/// real keyframes nearer are the same street a few keyframes on, which
/// look alike because they are alike, and no made keyframe can be one.
const ELSEWHERE_M: f64 = 50.0;
/// Made keyframes lie in tiles this far apart (m), the real drive in the
/// first: KITTI 00 spans under 700 m.
const TILE_M: f64 = 4_000.0;
/// Tiles a row.
const TILES_A_ROW: usize = 25;

pub struct ScaleConfig {
    /// The drive, queries, k and store (`store`: a PostgreSQL URL, else
    /// sled under `work`); the other fields of the load are not used.
    pub load: LoadConfig,
    /// The sizes to grow to, in turn.
    pub keyframes: Vec<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ScaleRow {
    pub keyframes: usize,
    /// Made from real ones (the rest are the real map).
    pub made: usize,
    /// The store's bytes (sled: its files; PostgreSQL: the database,
    /// `pg_database_size`, WAL apart) above the empty store's, a keyframe.
    pub disk_bytes_per_keyframe: f64,
    pub store_bytes: u64,
    /// VmRSS of the ready replica, 2 s after `/readyz`, and above an
    /// empty one's a keyframe.
    pub rss_mib: f64,
    pub resident_bytes_per_keyframe: f64,
    /// The same of its anonymous memory (RssAnon): VmRSS also counts the
    /// binary's code pages that loading and serving a map touch, a cost
    /// of the process, not of its keyframes (0.4–1.1 MiB at 1514
    /// keyframes: a quarter to three quarters of a KiB a keyframe there).
    pub anon_mib: f64,
    pub anon_bytes_per_keyframe: f64,
    /// Launch to `/readyz` answering 200 (s), and the index rebuild
    /// inside it as the server measured it (ms).
    pub ready_s: f64,
    pub rebuild_ms: Option<f64>,
    pub query: Latency,
    /// The same queries apart by what the server inferred of each: full
    /// turns, and partial views (retrieved over the azimuths they saw, a
    /// search of its own: every row's p99 was one of them). Absent where
    /// no query was of that kind.
    pub query_full: Option<Latency>,
    pub query_partial: Option<Latency>,
    /// The server's own Query stages (its answers' timings), each's p50
    /// over the queries: where a larger map's time goes.
    pub query_stages_p50: QueryTimingsMs,
    pub relocalize: Latency,
    /// Relocalizations within 5° and 2 m of the truth.
    pub relocalize_success: f64,
    /// Queries whose best candidate lies within [`PLACE_M`] of the truth.
    pub recall_at_1: f64,
    /// Of the top-k candidates at other places (farther than
    /// [`ELSEWHERE_M`] from the truth), the share that are made keyframes;
    /// and the made keyframes' share of the map. Made keyframes as hard
    /// to tell from the true place as real places elsewhere would take
    /// their share of the map.
    pub elsewhere_made_share: f64,
    pub made_share: f64,
    /// The replica's peak RSS by the end of the queries (MiB).
    pub peak_rss_mib: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ScaleReport {
    /// `sled` or `postgres`.
    pub store: &'static str,
    pub real_keyframes: usize,
    pub queries: usize,
    pub empty_rss_mib: f64,
    pub empty_anon_mib: f64,
    pub rows: Vec<ScaleRow>,
    /// Seconds spent writing the made keyframes, for each size.
    pub grow_seconds: Vec<f64>,
}

/// Where the store is, and how to open it.
struct Place<'a> {
    url: Option<&'a str>,
    data: PathBuf,
}

impl Place<'_> {
    fn open(&self) -> Result<Arc<dyn Store>> {
        Ok(match self.url {
            Some(url) => Arc::new(PgStore::open(&StoreConfig {
                url: Some(url.to_string()),
                ..Default::default()
            })?),
            None => Arc::new(SledStore::open(&self.data)?),
        })
    }

    fn env(&self) -> Vec<(String, String)> {
        self.url
            .map(|u| vec![("PLACEMAP_STORE".to_string(), u.to_string())])
            .unwrap_or_default()
    }

    /// The store's size in bytes (PostgreSQL's read over plain TCP: a
    /// benchmark's database is a local one). `reclaim`: VACUUM FULL first,
    /// for the empty store's size after an earlier run's map was dropped,
    /// whose rows would otherwise still fill the database's files (a
    /// second run on one database once measured 19.5 KB a keyframe, not
    /// 65.4).
    fn bytes(&self, rt: &tokio::runtime::Runtime, reclaim: bool) -> Result<u64> {
        let Some(url) = self.url else {
            return Ok(super::rebuild::walk_size(&self.data));
        };
        rt.block_on(async {
            let (client, conn) = tokio_postgres::connect(url, tokio_postgres::NoTls)
                .await
                .map_err(|e| Error::Unavailable(format!("the database: {e}")))?;
            tokio::spawn(conn);
            if reclaim {
                client
                    .batch_execute("VACUUM FULL")
                    .await
                    .map_err(|e| Error::Unavailable(format!("vacuuming the database: {e}")))?;
            }
            let row = client
                .query_one("SELECT pg_database_size(current_database())", &[])
                .await
                .map_err(|e| Error::Unavailable(format!("the database's size: {e}")))?;
            Ok(row.get::<_, i64>(0).max(0) as u64)
        })
    }
}

pub fn run(c: &ScaleConfig) -> Result<ScaleReport> {
    // each row as it is measured, one JSON line a row: a run to 1M takes
    // over an hour, and the report comes at its end; an earlier run's rows
    // go first, before any work, so that the two never mix
    let rows_file = c.load.work.join("scale-rows.jsonl");
    match std::fs::remove_file(&rows_file) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(Error::io(&rows_file, e)),
        _ => {}
    }
    let (map_ds, queries) = load::map_and_queries(&c.load)?;
    let place = Place {
        url: c.load.store.as_deref(),
        data: c.load.work.join("scale-store"),
    };
    let exe =
        std::env::current_exe().map_err(|e| Error::Unavailable(format!("this binary: {e}")))?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Error::Unavailable(format!("runtime: {e}")))?;
    let _ = std::fs::remove_dir_all(&place.data);
    // an empty replica (a database's earlier bench map dropped first)
    {
        let s = load::spawn(&exe, &place.data, &place.env())?;
        let gone = load::bare(&s.rest, "DELETE", &format!("/v1/maps/{MAP}")).map(|r| r.0);
        if !matches!(gone, Some(204) | Some(404)) {
            return Err(Error::Unavailable(format!(
                "dropping the store's earlier {MAP} map: {gone:?}"
            )));
        }
    }
    let empty_bytes = place.bytes(&rt, true)?;
    let empty_rss = {
        let s = load::spawn(&exe, &place.data, &place.env())?;
        ready(&s)?;
        std::thread::sleep(Duration::from_secs(2));
        Resident::of(s.child.id())
    };
    // the real map, through the server
    let real = {
        let s = load::spawn(&exe, &place.data, &place.env())?;
        load::upload_map(&rt, &s.grpc, &map_ds)?.keyframes
    };
    let mut sizes = vec![real];
    sizes.extend(c.keyframes.iter().copied().filter(|&n| n > real));
    let mut rows = Vec::new();
    let mut grow_seconds = Vec::new();
    let mut bases = Vec::new();
    let mut have = real;
    for &n in &sizes {
        if n > have {
            let t = Instant::now();
            grow(&place, &mut bases, have, n)?;
            grow_seconds.push(t.elapsed().as_secs_f64());
            eprintln!(
                "grew the map to {n} keyframes in {:.0} s",
                t.elapsed().as_secs_f64()
            );
            have = n;
        }
        let row = measure(
            &exe,
            &place,
            (&rt, &queries, c.load.k),
            (n, real),
            (empty_bytes, empty_rss),
        )?;
        eprintln!(
            "{n} keyframes: ready in {:.1} s, {:.1} MiB, Query p50 / p99 {:.1} / {:.1} ms (the index {:.1}, its reads {:.1}), Relocalize p50 / p99 {:.1} / {:.1} ms, recall@1 {:.3}",
            row.ready_s,
            row.rss_mib,
            row.query.p50_ms,
            row.query.p99_ms,
            row.query_stages_p50.index_ms,
            row.query_stages_p50.read_ms,
            row.relocalize.p50_ms,
            row.relocalize.p99_ms,
            row.recall_at_1
        );
        keep_row(&rows_file, &row)?;
        rows.push(row);
    }
    Ok(ScaleReport {
        store: if place.url.is_some() {
            "postgres"
        } else {
            "sled"
        },
        real_keyframes: real,
        queries: queries.len(),
        empty_rss_mib: empty_rss.rss_mib,
        empty_anon_mib: empty_rss.anon_mib,
        rows,
        grow_seconds,
    })
}

/// Appends `row` to `path` as one JSON line.
fn keep_row(path: &Path, row: &ScaleRow) -> Result<()> {
    use std::io::Write;
    let line = serde_json::to_string(row).map_err(|e| Error::Internal(format!("a row: {e}")))?;
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .and_then(|mut f| writeln!(f, "{line}"))
        .map_err(|e| Error::io(path, e))
}

/// Waits for the replica's `/readyz` to answer 200.
fn ready(s: &load::Spawned) -> Result<()> {
    let until = Instant::now() + Duration::from_secs(1800);
    while Instant::now() < until {
        if let Some((200, _)) = load::bare(&s.rest, "GET", "/readyz") {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Err(Error::Unavailable("the server never became ready".into()))
}

/// Adds made keyframes `from..to` (counting the real ones first) to the
/// map, in a session of their own, through the store, each with the index
/// code the map makes of it. The real keyframes they are made from are
/// read once into `bases`.
fn grow(place: &Place, bases: &mut Vec<KeyframeRecord>, from: usize, to: usize) -> Result<()> {
    let store = place.open()?;
    let service = MapService::open_store(store.clone(), &ServiceConfig::default())?;
    let setup = service.setup(MAP)?;
    let map = setup.map_id();
    if bases.is_empty() {
        let first = store
            .sessions(map)?
            .into_iter()
            .next()
            .ok_or_else(|| Error::Internal("the real map has no session".into()))?;
        *bases = store
            .session_keyframes(map, first.id)?
            .into_iter()
            .map(|id| store.keyframe(map, id))
            .collect::<Result<_>>()?;
    }
    let real = bases.len();
    let session = store.create_session(map, "bench scale: made from real keyframes", Frame::Map)?;
    let (ring, sc) = (
        Ring::default(),
        ScanContext::new(ScanContextConfig::for_maps()),
    );
    let bar = crate::report::progress_bar(
        (to - from) as u64,
        std::io::IsTerminal::is_terminal(&std::io::stderr()),
    );
    (from..to).into_par_iter().try_for_each(|i| {
        let made = i - real;
        let base = &bases[made % real];
        let tile = made / real + 1;
        let shift = Pose::from_parts(
            nalgebra::Vector3::new(
                TILE_M * (tile % TILES_A_ROW) as f64,
                TILE_M * (tile / TILES_A_ROW) as f64,
                0.0,
            ),
            nalgebra::UnitQuaternion::identity(),
        );
        let meta = KeyframeMeta {
            id: store.next_id()?,
            map,
            session: session.id,
            pose: shift * Pose::from_kitti(&base.pose),
            time: base.time,
        };
        let mut rng = crate::rng::Rng::new(crate::rng::hash(&[0x5ca1e, i as u64]));
        let mut kf = super::synth::keyframe_like(base, meta, (&ring, &sc), &mut rng);
        kf.index_code = setup.index_code(&kf);
        store.add_keyframe(&kf)?;
        bar.inc(1);
        Ok::<_, Error>(())
    })?;
    bar.finish_and_clear();
    store.complete_session(map, session.id)?;
    store.flush()
}

/// A replica's resident memory: VmRSS, and the anonymous part of it.
#[derive(Clone, Copy)]
struct Resident {
    rss_mib: f64,
    anon_mib: f64,
}

impl Resident {
    fn of(pid: u32) -> Resident {
        Resident {
            rss_mib: load::rss_mib(pid).unwrap_or(0.0),
            anon_mib: load::rss_anon_mib(pid).unwrap_or(0.0),
        }
    }
}

/// A replica started on the store, measured against the empty store's
/// bytes and an empty replica's RSS, then stopped.
fn measure(
    exe: &Path,
    place: &Place,
    (rt, queries, k): (&tokio::runtime::Runtime, &[(Vec<u8>, Pose)], u32),
    (n, real): (usize, usize),
    (empty_bytes, empty_rss): (u64, Resident),
) -> Result<ScaleRow> {
    let store_bytes = place.bytes(rt, false)?;
    let t = Instant::now();
    let s = load::spawn(exe, &place.data, &place.env())?;
    ready(&s)?;
    let ready_s = t.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_secs(2));
    let rss = Resident::of(s.child.id());
    let rebuild_ms = load::rebuild_ms(&s.rest);
    let (query, (query_full, query_partial), stages, hits, elsewhere, elsewhere_made, reloc) =
        rt.block_on(async {
            let mut client = connect(&Remote::new(s.grpc.clone())).await?;
            for (scan, _) in queries.iter().take(2) {
                client
                    .query(load::query_request(scan, k))
                    .await
                    .map_err(error_of)?;
            }
            let (mut ms, mut hits, mut elsewhere, mut elsewhere_made) = (Vec::new(), 0, 0, 0);
            let (mut partial, mut stages) = (Vec::new(), Vec::new());
            let t = Instant::now();
            for (scan, truth) in queries {
                let q = Instant::now();
                let r = client
                    .query(load::query_request(scan, k))
                    .await
                    .map_err(error_of)?
                    .into_inner();
                ms.push(q.elapsed().as_secs_f64() * 1e3);
                partial.push(r.sensor.as_ref().is_some_and(|v| v.partial));
                stages.extend(r.timings.as_ref().map(QueryTimingsMs::from));
                let away: Vec<f64> = r
                    .candidates
                    .iter()
                    .map(|c| {
                        c.pose
                            .as_ref()
                            .and_then(|p| <[f64; 12]>::try_from(p.m.as_slice()).ok())
                            .map_or(f64::INFINITY, |m| {
                                (Pose::from_kitti(&m).translation() - truth.translation()).norm()
                            })
                    })
                    .collect();
                hits += usize::from(away.first().is_some_and(|&d| d <= PLACE_M));
                for &d in away.iter().filter(|&&d| d > ELSEWHERE_M) {
                    elsewhere += 1;
                    elsewhere_made += usize::from(d > TILE_M / 2.0);
                }
            }
            let wall = t.elapsed().as_secs_f64();
            // a kind's rate over its own requests' time (one client, one
            // request at a time: what it spent is their sum)
            let of_kind = |want: bool| {
                let mut kind: Vec<f64> = (ms.iter().zip(&partial))
                    .filter(|&(_, &p)| p == want)
                    .map(|(&m, _)| m)
                    .collect();
                let spent = kind.iter().sum::<f64>() / 1e3;
                (!kind.is_empty()).then(|| load::latency(&mut kind, spent))
            };
            let (full, part) = (of_kind(false), of_kind(true));
            let query = load::latency(&mut ms, wall);
            let reloc =
                load::relocalize_load(&client, &s.rest, queries, 1, queries.len().max(2), k)
                    .await?;
            let stages = stages_p50(&stages);
            Ok::<_, Error>((
                query,
                (full, part),
                stages,
                hits,
                elsewhere,
                elsewhere_made,
                reloc,
            ))
        })?;
    let peak = load::peak_rss_mib(s.child.id()).unwrap_or(0.0);
    let a_keyframe = |mib: f64| mib.max(0.0) * (1 << 20) as f64 / n.max(1) as f64;
    Ok(ScaleRow {
        keyframes: n,
        made: n - real,
        disk_bytes_per_keyframe: store_bytes.saturating_sub(empty_bytes) as f64 / n.max(1) as f64,
        store_bytes,
        rss_mib: rss.rss_mib,
        resident_bytes_per_keyframe: a_keyframe(rss.rss_mib - empty_rss.rss_mib),
        anon_mib: rss.anon_mib,
        anon_bytes_per_keyframe: a_keyframe(rss.anon_mib - empty_rss.anon_mib),
        ready_s,
        rebuild_ms,
        query,
        query_full,
        query_partial,
        query_stages_p50: stages,
        relocalize: reloc.latency,
        relocalize_success: reloc.success_rate,
        recall_at_1: hits as f64 / queries.len().max(1) as f64,
        elsewhere_made_share: elsewhere_made as f64 / elsewhere.max(1) as f64,
        made_share: (n - real) as f64 / n.max(1) as f64,
        peak_rss_mib: peak,
    })
}

/// Each Query stage's p50 over the answers' timings.
fn stages_p50(t: &[QueryTimingsMs]) -> QueryTimingsMs {
    let p50 = |of: fn(&QueryTimingsMs) -> f64| {
        let mut v: Vec<f64> = t.iter().map(of).collect();
        v.sort_by(f64::total_cmp);
        crate::stats::percentile(&v, 0.5)
    };
    QueryTimingsMs {
        ground_ms: p50(|t| t.ground_ms),
        describe_ms: p50(|t| t.describe_ms),
        index_ms: p50(|t| t.index_ms),
        read_ms: p50(|t| t.read_ms),
        total_ms: p50(|t| t.total_ms),
    }
}

/// The report as a table.
pub fn print(r: &ScaleReport) {
    println!(
        "bench scale on {}: {} real keyframes (KITTI 00 simulated), the rest made from them; {} real queries between them; an empty replica holds {:.1} MiB ({:.1} anonymous)",
        r.store, r.real_keyframes, r.queries, r.empty_rss_mib, r.empty_anon_mib
    );
    println!(
        "| keyframes | disk bytes a keyframe | ready RSS MiB | resident bytes a keyframe (anonymous) | ready s | rebuild ms | Query p50 / p99 ms | Relocalize p50 / p99 ms | relocalized | recall@1 | made among top-k elsewhere (of the map) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for w in &r.rows {
        println!(
            "| {} | {:.0} | {:.1} | {:.0} ({:.0}) | {:.2} | {:.0} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} % | {:.3} | {:.1} % ({:.1} %) |",
            w.keyframes,
            w.disk_bytes_per_keyframe,
            w.rss_mib,
            w.resident_bytes_per_keyframe,
            w.anon_bytes_per_keyframe,
            w.ready_s,
            w.rebuild_ms.unwrap_or(f64::NAN),
            w.query.p50_ms,
            w.query.p99_ms,
            w.relocalize.p50_ms,
            w.relocalize.p99_ms,
            w.relocalize_success * 100.0,
            w.recall_at_1,
            w.elsewhere_made_share * 100.0,
            w.made_share * 100.0
        );
    }
    let view = |l: &Option<Latency>| match l {
        Some(l) => format!("{:.1} / {:.1} ms ({})", l.p50_ms, l.p99_ms, l.requests),
        None => "none".into(),
    };
    for w in &r.rows {
        let t = &w.query_stages_p50;
        println!(
            "{} keyframes, Query p50 / p99 by view: full turns {}; partial views {}; on the server, p50: P_G {:.1}, describe {:.1}, index {:.1} (its reads {:.1}), all {:.1} ms",
            w.keyframes,
            view(&w.query_full),
            view(&w.query_partial),
            t.ground_ms,
            t.describe_ms,
            t.index_ms,
            t.read_ms,
            t.total_ms
        );
    }
}
