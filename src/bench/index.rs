//! `bench scan-context` and `bench ring`: a global descriptor's time a
//! scan and the place index's query time at growing sizes.

use std::path::Path;

use serde_json::json;

use crate::cloud::PointCloud;
use crate::descriptor::sector::SectorSearch;
use crate::descriptor::{GlobalDescriptor, ScanContext, ScanContextConfig, ScanContextDescriptor};
use crate::error::Result;
use crate::ground::{GroundConfig, GroundProbability};
use crate::index::{PlaceIndex, QueryOptions};
use crate::io::{read_cloud, scan_files};
use crate::report::print_json;
use crate::sensor::view::AzimuthMask;
use crate::sim::SensorPreset;
use crate::stats::percentile;

pub fn bench_scan_context(
    scans: &Path,
    sizes: &[usize],
    queries: usize,
    as_json: bool,
) -> Result<()> {
    use crate::rng::Rng;
    let sc = ScanContext::new(ScanContextConfig::for_maps());
    // synthetic keyframes: real descriptors at a random heading, perturbed
    // (`super::synth`), so that keys spread like a large map's
    let synth = |sc: &ScanContext, seeds: &[ScanContextDescriptor], rng: &mut Rng| {
        let base = &seeds[(rng.next_u64() % seeds.len() as u64) as usize];
        let shift = (rng.next_u64() % sc.config.sectors as u64) as usize;
        super::synth::scan_context_like(sc, base, (false, shift), rng)
    };
    let opts = QueryOptions {
        k: 5,
        candidates: 10,
        exclude: None,
    };
    bench_index::<_, { crate::descriptor::SC_KEY }>(
        "Scan Context",
        sc,
        (scans, sizes, queries),
        synth,
        (opts, 5),
        as_json,
    )
}

pub fn bench_ring(scans: &Path, sizes: &[usize], queries: usize, as_json: bool) -> Result<()> {
    use crate::descriptor::{Ring, RingDescriptor, ring};
    use crate::rng::Rng;
    let r = Ring::default();
    // synthetic keyframes: real spectra at a random heading, perturbed
    // (`super::synth`), so that keys spread like a large map's
    let synth = |r: &Ring, seeds: &[RingDescriptor], rng: &mut Rng| {
        let base = &seeds[(rng.next_u64() % seeds.len() as u64) as usize];
        let shift = (rng.next_u64() % r.config.angles as u64) as usize;
        super::synth::ring_like(r, base, (false, shift), rng)
    };
    let opts = QueryOptions {
        k: 5,
        candidates: ring::KEY_CANDIDATES,
        exclude: None,
    };
    bench_index::<_, { crate::descriptor::RING_KEY }>(
        "RING",
        r,
        (scans, sizes, queries),
        synth,
        (opts, ring::VERIFIED),
        as_json,
    )
}

/// Partial views a query is also timed as: the 120° ahead of a
/// forward-looking LiDAR, and a full turn but for a 60° gap (a scan
/// blocked to one side; `bench scale`'s slowest query is one).
const PARTIAL_VIEWS_DEG: [f32; 2] = [120.0, 300.0];

/// A global descriptor's time a real scan (P_G given, as the server has
/// it), then query time at each database size of synthetic keyframes,
/// as the server queries: key candidates, the exact re-rank, and the best
/// `verify` verified by their coarse pose; and the same queries as
/// partial views ([`PARTIAL_VIEWS_DEG`], centred ahead), searched over
/// the sector they saw as the server searches them.
pub fn bench_index<G: GlobalDescriptor + SectorSearch + Clone, const K: usize>(
    name: &str,
    descriptor: G,
    (scans, sizes, queries): (&Path, &[usize], usize),
    synth: impl Fn(&G, &[G::Descriptor], &mut crate::rng::Rng) -> G::Descriptor + Sync,
    (opts, verify): (QueryOptions<'_>, usize),
    as_json: bool,
) -> Result<()> {
    let clouds: Vec<PointCloud> = scan_files(scans)?
        .iter()
        .map(|f| read_cloud(f))
        .collect::<Result<_>>()?;
    let ground = GroundProbability::new(GroundConfig::preset(SensorPreset::Hdl64))?;
    let pgs: Vec<Vec<f32>> = clouds.iter().map(|c| ground.estimate_frozen(c)).collect();
    let mut desc_ms = Vec::new();
    let mut seeds = Vec::new();
    for _ in 0..5 {
        for (c, pg) in clouds.iter().zip(&pgs) {
            let t = std::time::Instant::now();
            let d = descriptor.describe(c, Some(pg));
            desc_ms.push(t.elapsed().as_secs_f64() * 1e3);
            seeds.push(d);
        }
    }
    desc_ms.sort_by(f64::total_cmp);
    let mut rng = crate::rng::Rng::new(42);
    let mut rows = Vec::new();
    // keyframe `id`'s descriptor, the same each time it is asked for: a
    // lossy code's exact descriptor is made again, as the server reads
    // it from its store, so that the process holds only the index
    let make = |id: u64| synth(&descriptor, &seeds, &mut crate::rng::Rng::new(id ^ 0x5eed));
    let fetched = std::sync::atomic::AtomicU64::new(0);
    let fetch = |id: u64| {
        let t = std::time::Instant::now();
        let d = make(id);
        let ns = t.elapsed().as_nanos() as u64;
        fetched.fetch_add(ns, std::sync::atomic::Ordering::Relaxed);
        Ok(d)
    };
    let own = || super::load::rss_mib(std::process::id()).unwrap_or(0.0);
    let mut index: PlaceIndex<G, K> = PlaceIndex::new(descriptor.clone());
    let empty = own();
    for &size in sizes {
        while index.len() < size {
            let id = index.len() as u64;
            index.insert(id, make(id))?;
        }
        let t = std::time::Instant::now();
        index.fit_keys();
        let rebuild_ms = t.elapsed().as_secs_f64() * 1e3;
        let held = (own() - empty) * (1 << 20) as f64 / size.max(1) as f64;
        let mut ms = Vec::new();
        let mut partial_ms = vec![Vec::new(); PARTIAL_VIEWS_DEG.len()];
        let masks = PARTIAL_VIEWS_DEG.map(|deg| {
            let half = deg.to_radians() / 2.0;
            AzimuthMask::sector(-half, half)
        });
        // the time to make the exact descriptors fetched is left out
        let timed = |run: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
            fetched.store(0, std::sync::atomic::Ordering::Relaxed);
            let t = std::time::Instant::now();
            run()?;
            let making = fetched.load(std::sync::atomic::Ordering::Relaxed) as f64 / 1e6;
            Ok(t.elapsed().as_secs_f64() * 1e3 - making)
        };
        for _ in 0..queries {
            let q = synth(&descriptor, &seeds, &mut rng);
            ms.push(timed(&mut || {
                std::hint::black_box(index.query_verified(&q, opts, false, verify, &fetch)?);
                Ok(())
            })?);
            for (&mask, times) in masks.iter().zip(&mut partial_ms) {
                times.push(timed(&mut || {
                    let found = G::sector_search(&index, &q, (mask, opts.k), None, false, &fetch)?;
                    std::hint::black_box(found);
                    Ok(())
                })?);
            }
        }
        ms.sort_by(f64::total_cmp);
        let pick = |q: f64| percentile(&ms, q);
        let partial: Vec<_> = PARTIAL_VIEWS_DEG
            .iter()
            .zip(&mut partial_ms)
            .map(|(deg, times)| {
                times.sort_by(f64::total_cmp);
                json!({"fov_deg": deg, "query_ms_p50": percentile(times, 0.5), "query_ms_p99": percentile(times, 0.99)})
            })
            .collect();
        rows.push(json!({"keyframes": size, "query_ms_p50": pick(0.5), "query_ms_p99": pick(0.99), "partial": partial, "rebuild_ms": rebuild_ms, "resident_bytes_per_keyframe": held}));
    }
    let pick = |q: f64| percentile(&desc_ms, q);
    let v = json!({"descriptor": name, "descriptor_ms_p50": pick(0.5), "descriptor_ms_p99": pick(0.99), "scans": clouds.len(), "key_candidates": opts.candidates, "verified": verify, "queries": rows});
    if as_json {
        print_json(&v);
        return Ok(());
    }
    println!(
        "{name} descriptor on {} real scans (P_G given): p50 {:.2} ms, p99 {:.2} ms",
        clouds.len(),
        pick(0.5),
        pick(0.99)
    );
    println!(
        "queries: {} key candidates re-ranked, the best {verify} verified",
        opts.candidates
    );
    if descriptor.rescored() > 0 {
        println!(
            "the best {} by the compact code ranked again exactly; the time to make their \
             exact descriptors (the server reads them from its store) is left out",
            descriptor.rescored()
        );
    }
    println!(
        "partial views (centred ahead, searched over the sector they saw): {}",
        PARTIAL_VIEWS_DEG.map(|d| format!("{d}°")).join(", ")
    );
    let views: String = PARTIAL_VIEWS_DEG
        .iter()
        .map(|d| format!(" {d}° p50 / p99 ms |"))
        .collect();
    println!(
        "| keyframes | query p50 ms | query p99 ms |{views} key fit ms | resident bytes a keyframe |"
    );
    println!(
        "|---|---|---|{}---|---|",
        "---|".repeat(PARTIAL_VIEWS_DEG.len())
    );
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0);
    for r in &rows {
        let partial: String = r["partial"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|p| {
                format!(
                    " {:.3} / {:.3} |",
                    num(&p["query_ms_p50"]),
                    num(&p["query_ms_p99"])
                )
            })
            .collect();
        println!(
            "| {} | {:.3} | {:.3} |{partial} {:.1} | {:.0} |",
            r["keyframes"],
            num(&r["query_ms_p50"]),
            num(&r["query_ms_p99"]),
            num(&r["rebuild_ms"]),
            num(&r["resident_bytes_per_keyframe"])
        );
    }
    Ok(())
}
