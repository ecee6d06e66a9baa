//! `placemap eval place-recognition`: LCDNet's two protocols on a sequence.
//!
//! Ground truth: frame i revisits when some frame j < i − 50 lies within
//! 4 m; queries start at frame 100. Protocol 1 takes, for each query, the
//! single best candidate the index returns among frames j < i − 50 (the
//! database grows as the sequence plays, as it would on a vehicle).
//! Protocol 2 scores every pair (i, j < i − 50) and labels it by distance.

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::metrics::{
    PrPoint, Query1, average_precision, curve_ap, max_f1, protocol1_curve, thin_curve,
};
use crate::dataset::Dataset;
use std::sync::Arc;

use crate::descriptor::sector::SectorSearch;
use crate::descriptor::{
    DescriptorKind, GlobalDescriptor, GroundMode, RING_KEY, Ring, RingConfig, SC_KEY, ScanContext,
    ScanContextConfig,
};
use crate::error::{Error, Result};
use crate::ground::{GroundConfig, GroundProbability};
use crate::index::{PlaceIndex, QueryOptions};
use crate::learned::{LearnedModel, NetVlad};
use crate::pose::revisit_frames;
use crate::report::progress_bar;
use crate::sensor::SensorPreset;
use crate::sensor::view::{AzimuthMask, view};
use crate::stats::percentile;

/// What to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct PlaceRecognitionConfig {
    /// Which handcrafted descriptor (a model's NetVLAD goes through
    /// [`evaluate_learned`]).
    pub descriptor: DescriptorKind,
    pub scan_context: ScanContextConfig,
    pub ring: RingConfig,
    #[serde(skip)]
    pub ground: GroundConfig,
    /// Key-space candidates re-ranked per query.
    pub candidates: usize,
    /// Protocol 1 over every database frame instead of the index's candidates.
    pub brute_force: bool,
    /// Top candidates re-ranked by the verified distance (RING's, with its
    /// coarse translation), as the server ranks a query's; in Protocol 2,
    /// each query's best pairs by distance are verified and ranked before
    /// the rest. 0: the descriptor's distance alone.
    pub verify: usize,
    pub revisit_radius: f64,
    pub min_gap: usize,
    pub first_query: usize,
    /// Skip Protocol 2 (all pairs), which is quadratic in the frames.
    pub skip_protocol2: bool,
    /// Each query as this sensor would have seen it, searched over the
    /// azimuths it saw as the server searches (the database keeps the
    /// whole scans). Protocol 2 is skipped then: it ranks every pair by
    /// the whole descriptor.
    pub query_sensor: Option<SensorPreset>,
}

impl Default for PlaceRecognitionConfig {
    fn default() -> Self {
        PlaceRecognitionConfig {
            descriptor: DescriptorKind::ScanContext,
            scan_context: ScanContextConfig::default(),
            ring: RingConfig::default(),
            ground: GroundConfig::default(),
            candidates: 10,
            brute_force: false,
            verify: 0,
            revisit_radius: 4.0,
            min_gap: 50,
            first_query: 100,
            skip_protocol2: false,
            query_sensor: None,
        }
    }
}

/// The results (the JSON of `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct PlaceRecognitionReport {
    pub dataset: String,
    /// `scan-context`, `ring`, or `learned (MODEL)`.
    pub descriptor: String,
    pub ground: GroundMode,
    pub frames: usize,
    pub queries: usize,
    pub queries_with_loop: usize,
    pub protocol1_ap: f64,
    pub protocol2_ap: Option<f64>,
    pub max_f1: f64,
    pub recall_at_1: f64,
    pub recall_at_5: f64,
    pub pairs: usize,
    pub ground_ms: f64,
    pub descriptor_ms: f64,
    pub query_ms_p50: f64,
    pub query_ms_p99: f64,
    pub config: PlaceRecognitionConfig,
    pub protocol1_curve: Vec<PrPoint>,
    pub protocol2_curve: Vec<PrPoint>,
}

/// Runs both protocols on `ds` with the configured handcrafted descriptor.
pub fn evaluate(
    ds: &Dataset,
    cfg: &PlaceRecognitionConfig,
    progress: bool,
) -> Result<PlaceRecognitionReport> {
    match cfg.descriptor {
        DescriptorKind::ScanContext => {
            let sc = ScanContext::new(cfg.scan_context.clone());
            let need_ground = cfg.scan_context.ground != GroundMode::Keep;
            evaluate_with::<_, SC_KEY>(ds, cfg, sc, need_ground, "scan-context", progress)
        }
        DescriptorKind::Ring => {
            if cfg.ring.frequencies != RING_KEY {
                return Err(Error::InvalidArgument(format!(
                    "RING with {} frequencies: the index is built for {RING_KEY}",
                    cfg.ring.frequencies
                )));
            }
            let ring = Ring::new(cfg.ring.clone());
            evaluate_with::<_, RING_KEY>(ds, cfg, ring, true, "ring", progress)
        }
    }
}

/// Runs both protocols on `ds` with a learned model's NetVLAD descriptor.
/// Its keys are the descriptors themselves, so every query ranks the
/// whole database (a k-d tree does not pay at 256 dimensions).
pub fn evaluate_learned(
    ds: &Dataset,
    cfg: &PlaceRecognitionConfig,
    model: Arc<LearnedModel>,
    progress: bool,
) -> Result<PlaceRecognitionReport> {
    if model.config().global_dim != LEARNED_KEY {
        return Err(Error::InvalidArgument(format!(
            "{}: a {}-d descriptor; the index takes {LEARNED_KEY}",
            model.source,
            model.config().global_dim
        )));
    }
    let name = format!("learned ({})", model.source);
    let cfg = PlaceRecognitionConfig {
        brute_force: true,
        ..cfg.clone()
    };
    evaluate_with::<_, LEARNED_KEY>(ds, &cfg, NetVlad(model), true, &name, progress)
}

/// What Protocol 2 adds to the distance of a pair it did not verify, to
/// rank it after every verified one (a RING distance is at most 1, and its
/// verification adds at most 0.02 × the grid's 113 m diagonal reach).
const UNVERIFIED: f32 = 10.0;

/// The learned descriptor's length.
const LEARNED_KEY: usize = 256;

fn evaluate_with<G: GlobalDescriptor + SectorSearch + Clone, const K: usize>(
    ds: &Dataset,
    cfg: &PlaceRecognitionConfig,
    sc: G,
    need_ground: bool,
    descriptor: &str,
    progress: bool,
) -> Result<PlaceRecognitionReport> {
    let traj = ds.trajectory.as_ref().ok_or_else(|| {
        Error::InvalidArgument(format!(
            "{}: no poses, so no ground truth",
            ds.dir.display()
        ))
    })?;
    let n = ds.len();
    if n <= cfg.first_query {
        return Err(Error::InvalidArgument(format!(
            "{} frames: the protocol queries from frame {}",
            n, cfg.first_query
        )));
    }
    let positions: Vec<_> = ds
        .scans
        .iter()
        .map(|(i, _)| traj.poses[*i].translation())
        .collect();
    let mut ground = GroundProbability::new(cfg.ground.clone())?;

    // 1. Describe every frame (P_G first when the descriptor uses it; P_G is
    //    sequential because its thresholds adapt along the sequence).
    let bar = progress_bar(n as u64, progress);
    bar.set_message("describing");
    let (mut ground_s, mut desc_s) = (0.0, 0.0);
    let mut descs: Vec<G::Descriptor> = Vec::with_capacity(n);
    // the queries' own, as their sensor saw them
    let mut views: Vec<(G::Descriptor, AzimuthMask)> = Vec::new();
    let mut query_ground = cfg
        .query_sensor
        .map(|s| GroundProbability::new(GroundConfig::preset(s)))
        .transpose()?;
    for k in 0..n {
        let frame = ds.load(k)?;
        let t = Instant::now();
        let pg = need_ground.then(|| ground.estimate(&frame.cloud));
        ground_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        descs.push(sc.describe(&frame.cloud, pg.as_deref()));
        desc_s += t.elapsed().as_secs_f64();
        if let (Some(s), Some(g)) = (cfg.query_sensor, query_ground.as_mut()) {
            let seen = view(&frame.cloud, s);
            let pg = need_ground.then(|| g.estimate(&seen));
            views.push((sc.describe(&seen, pg.as_deref()), AzimuthMask::of(&seen)));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    // 2. Ground truth.
    let revisits: std::collections::HashSet<usize> =
        revisit_frames(&positions, cfg.revisit_radius, cfg.min_gap)
            .into_iter()
            .collect();
    let near = |i: usize, j: usize| (positions[i] - positions[j]).norm() <= cfg.revisit_radius;

    // 3. Protocol 1 and recall@k, with the database growing as frames play.
    let mut index: PlaceIndex<G, K> = PlaceIndex::new(sc.clone());
    let mut queries = Vec::new();
    let (mut hit1, mut hit5, mut with_loop) = (0usize, 0usize, 0usize);
    let mut query_ms = Vec::new();
    let mut inserted = 0usize;
    for i in cfg.first_query..n {
        while inserted + cfg.min_gap < i {
            index.insert(inserted as u64, descs[inserted].clone())?;
            inserted += 1;
        }
        let opts = QueryOptions {
            k: 5,
            candidates: cfg.candidates,
            exclude: None,
        };
        // a lossy code's exact descriptors, as the server reads them from
        // its store
        let fetch = |id: u64| {
            descs
                .get(id as usize)
                .cloned()
                .ok_or_else(|| Error::Internal(format!("frame {id} is not in the evaluation")))
        };
        let t = Instant::now();
        let top = match views.get(i) {
            Some((q, mask)) if !mask.is_full() => {
                G::sector_search(&index, q, (*mask, 5), None, cfg.brute_force, &fetch)?
            }
            Some((q, _)) => index.query_verified(q, opts, cfg.brute_force, cfg.verify, &fetch)?,
            None => index.query_verified(&descs[i], opts, cfg.brute_force, cfg.verify, &fetch)?,
        };
        query_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let Some(best) = top.first() else { continue };
        let has_loop = revisits.contains(&i);
        if has_loop {
            with_loop += 1;
            hit1 += near(i, best.id as usize) as usize;
            hit5 += top.iter().any(|c| near(i, c.id as usize)) as usize;
        }
        queries.push(Query1 {
            score: -best.distance,
            has_loop,
            correct: near(i, best.id as usize),
        });
    }
    let curve1 = protocol1_curve(&queries);

    // 4. Protocol 2: every pair.
    let (protocol2_ap, curve2, pairs) = if cfg.skip_protocol2 || cfg.query_sensor.is_some() {
        (None, Vec::new(), 0)
    } else {
        let bar = progress_bar((n - cfg.first_query) as u64, progress);
        let rows: Vec<(Vec<f32>, Vec<bool>)> = (cfg.first_query..n)
            .into_par_iter()
            .map(|i| {
                let js = 0..i.saturating_sub(cfg.min_gap);
                let found: Vec<(f32, Option<f32>)> = js
                    .clone()
                    .map(|j| sc.distance(&descs[i], &descs[j]))
                    .collect();
                let mut scores: Vec<f32> = found.iter().map(|f| -f.0).collect();
                if cfg.verify > 0 {
                    // as the server ranks: the query's best `verify` pairs
                    // verified by their coarse pose, every other pair after
                    // them (a score it could not confirm)
                    let mut order: Vec<usize> = (0..found.len()).collect();
                    order.sort_by(|&a, &b| found[a].0.total_cmp(&found[b].0));
                    scores.iter_mut().for_each(|v| *v -= UNVERIFIED);
                    for &j in order.iter().take(cfg.verify) {
                        let (d, yaw) = found[j];
                        let coarse = yaw.map(|y| sc.coarse_pose(&descs[i], &descs[j], y));
                        scores[j] = -sc.verified_distance(d, coarse.as_ref());
                    }
                }
                let labels = js.map(|j| near(i, j)).collect();
                bar.inc(1);
                (scores, labels)
            })
            .collect();
        bar.finish_and_clear();
        let scores: Vec<f32> = rows.iter().flat_map(|r| r.0.iter().copied()).collect();
        let labels: Vec<bool> = rows.iter().flat_map(|r| r.1.iter().copied()).collect();
        let (ap, curve) = average_precision(&scores, &labels, 2000);
        (Some(ap), curve, scores.len())
    };
    query_ms.sort_by(f64::total_cmp);
    let frac = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    Ok(PlaceRecognitionReport {
        dataset: ds.dir.display().to_string(),
        descriptor: descriptor.to_string(),
        ground: cfg.scan_context.ground,
        frames: n,
        queries: queries.len(),
        queries_with_loop: with_loop,
        protocol1_ap: curve_ap(&curve1),
        protocol2_ap,
        max_f1: max_f1(&curve1),
        recall_at_1: frac(hit1, with_loop),
        recall_at_5: frac(hit5, with_loop),
        pairs,
        ground_ms: ground_s * 1e3 / n as f64,
        descriptor_ms: desc_s * 1e3 / n as f64,
        query_ms_p50: percentile(&query_ms, 0.5),
        query_ms_p99: percentile(&query_ms, 0.99),
        config: cfg.clone(),
        protocol1_curve: thin_curve(curve1, 2000),
        protocol2_curve: curve2,
    })
}
