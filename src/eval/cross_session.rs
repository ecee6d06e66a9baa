//! `placemap eval cross-session`: the product path, as a vehicle meets it.
//!
//! One session (a KITTI-layout folder) becomes a map through the same
//! [`MapService`] the server runs, in a throwaway store: every keyframe is
//! described, prepared and indexed. Then every scan of another session
//! that lies within `near` of a map keyframe is relocalized with no prior,
//! exactly as `POST /v1/maps/{map}/relocalize` would, and queried for its
//! top-k. The two sessions must share a frame: simulated sessions of one
//! world do (`simulate --trajectory A --trajectory B`), and so do two
//! frame ranges of one sequence (KITTI 08's later frames drive its earlier
//! streets the other way).

use serde::Serialize;

use crate::dataset::Dataset;
use crate::descriptor::DescriptorKind;
use crate::error::Result;
use crate::math::wrap_deg;
use crate::pose::Pose;
use crate::report::progress_bar;
use crate::sensor::SensorPreset;
use crate::sensor::view::view;

/// What to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct CrossSessionConfig {
    /// The map's descriptor (the service's default when none).
    pub descriptor: Option<DescriptorKind>,
    /// Candidates a relocalization registers.
    pub k: usize,
    /// Only queries whose heading differs from the nearest keyframe's by
    /// more than 90°.
    pub reverse_only: bool,
    /// A query counts when a map keyframe lies within this (m).
    pub near: f64,
    /// A retrieved candidate is right within this of the query (m).
    pub recall_radius: f64,
    /// Success: within (degrees, metres); accurate: within (degrees, metres).
    pub success: (f64, f64),
    pub accurate: (f64, f64),
    /// A server model (`placemap train`'s OUT, or `default`).
    pub model: Option<String>,
    /// Each query as this sensor would have seen it
    /// ([`crate::sensor::view::view`]): its field of view, every n-th beam.
    /// The server is not told; it infers the sensor from the scan.
    pub query_sensor: Option<SensorPreset>,
    /// At most this many queries, evenly spread over those that qualify.
    pub max_queries: Option<usize>,
}

impl Default for CrossSessionConfig {
    fn default() -> Self {
        CrossSessionConfig {
            descriptor: None,
            k: 5,
            reverse_only: false,
            near: 5.0,
            recall_radius: 10.0,
            success: (5.0, 2.0),
            accurate: (1.0, 0.3),
            model: None,
            query_sensor: None,
            max_queries: None,
        }
    }
}

/// One query's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    Accurate,
    Success,
    Failed,
}

/// One query, for the plot and `--details`.
#[derive(Debug, Clone, Serialize)]
pub struct QueryResult {
    pub frame: usize,
    /// Its true position (map frame).
    pub x: f64,
    pub y: f64,
    pub outcome: Outcome,
    pub rotation_error_deg: f64,
    pub translation_error_m: f64,
    pub confidence: f64,
    /// The best candidate's distance to the query's true position (m).
    pub best_candidate_m: f64,
    pub ms: f64,
    /// The sensor the server inferred, and the view's width (degrees).
    pub sensor: Option<String>,
    pub horizontal_fov_deg: f32,
}

/// The results (the JSON of `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct CrossSessionReport {
    pub map: String,
    pub queries_dir: String,
    pub descriptor: String,
    pub map_keyframes: usize,
    /// Queries evaluated (within `near` of the map, reverse if asked).
    pub queries: usize,
    pub recall_at_1: f64,
    pub recall_at_5: f64,
    pub success_rate: f64,
    pub accurate_rate: f64,
    pub ms_per_query: f64,
    /// The most confident failed answer's confidence (0 with none): a
    /// wrong answer should not come back sure of itself.
    pub max_failed_confidence: f64,
    /// The least confident relocalized answer's confidence.
    pub min_success_confidence: f64,
    /// How often the server inferred each sensor.
    pub inferred_sensors: std::collections::BTreeMap<String, usize>,
    /// Building the map: keyframes a second, through the service.
    pub map_keyframes_per_s: f64,
    pub config: CrossSessionConfig,
    /// The map's track (x, y), for the plot.
    #[serde(skip)]
    pub track: Vec<(f64, f64)>,
    pub results: Vec<QueryResult>,
}

/// Builds the map from `map` and relocalizes the queries of `queries`.
pub fn evaluate(
    map: &Dataset,
    queries: &Dataset,
    cfg: &CrossSessionConfig,
    progress: bool,
) -> Result<CrossSessionReport> {
    let (map_poses, query_poses) = (super::truth(map)?, super::truth(queries)?);
    let (_store, service) = super::throwaway_service(cfg.model.clone())?;
    let made = service.create_map_with("eval", Some("hdl64"), cfg.descriptor)?;
    let t = std::time::Instant::now();
    super::upload_session(
        &service,
        "eval",
        map,
        &map_poses,
        crate::store::Frame::Map,
        ("mapping", progress),
    )?;
    let map_keyframes_per_s = map.len() as f64 / t.elapsed().as_secs_f64().max(1e-9);

    // the queries that have a keyframe near them (and, if asked, face the
    // other way from the nearest)
    let picked: Vec<usize> = (0..queries.len())
        .filter(|&q| {
            let p = query_poses[q].translation();
            let nearest = map_poses
                .iter()
                .map(|m| ((m.translation() - p).norm(), m))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            nearest.is_some_and(|(d, m)| {
                d <= cfg.near
                    && (!cfg.reverse_only
                        || wrap_deg((query_poses[q].yaw() - m.yaw()).to_degrees()).abs() > 90.0)
            })
        })
        .collect();
    let picked: Vec<usize> = match cfg.max_queries {
        Some(m) if m < picked.len() => (0..m).map(|i| picked[i * picked.len() / m]).collect(),
        _ => picked,
    };
    let bar = progress_bar(picked.len() as u64, progress);
    bar.set_message("relocalizing");
    let mut results = Vec::with_capacity(picked.len());
    let (mut hit1, mut hit5) = (0usize, 0usize);
    for &q in &picked {
        let frame = queries.load(q)?;
        let cloud = match cfg.query_sensor {
            Some(s) => view(&frame.cloud, s),
            None => frame.cloud,
        };
        let truth = query_poses[q];
        let at = truth.translation();
        let t = std::time::Instant::now();
        let answer = service.relocalize("eval", &cloud, Some(cfg.k));
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let found = service.query("eval", &cloud, Some(cfg.k.max(5)))?;
        let dist =
            |c: &crate::service::Candidate| (Pose::from_kitti(&c.pose).translation() - at).norm();
        let best_candidate_m = found.first().map_or(f64::INFINITY, dist);
        hit1 += (best_candidate_m <= cfg.recall_radius) as usize;
        hit5 += found.iter().take(5).any(|c| dist(c) <= cfg.recall_radius) as usize;
        let (rot, trans, confidence) = match &answer {
            Ok(r) => {
                let err = truth.inverse() * Pose::from_kitti(&r.pose);
                (
                    err.rotation_angle_deg(),
                    err.translation().norm(),
                    r.confidence,
                )
            }
            Err(_) => (180.0, f64::INFINITY, 0.0),
        };
        let within = |(deg, m): (f64, f64)| rot <= deg && trans <= m;
        let outcome = if within(cfg.accurate) {
            Outcome::Accurate
        } else if within(cfg.success) {
            Outcome::Success
        } else {
            Outcome::Failed
        };
        results.push(QueryResult {
            frame: queries.scans[q].0,
            x: at.x,
            y: at.y,
            outcome,
            rotation_error_deg: rot,
            translation_error_m: trans,
            confidence,
            best_candidate_m,
            ms,
            sensor: answer
                .as_ref()
                .ok()
                .map(|r| r.sensor.sensor.name().to_string()),
            horizontal_fov_deg: answer.as_ref().map_or(0.0, |r| r.sensor.horizontal_fov_deg),
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    let n = results.len();
    let frac = |a: usize| if n == 0 { 0.0 } else { a as f64 / n as f64 };
    let count = |o: &[Outcome]| results.iter().filter(|r| o.contains(&r.outcome)).count();
    Ok(CrossSessionReport {
        map: map.dir.display().to_string(),
        queries_dir: queries.dir.display().to_string(),
        descriptor: made.params.descriptor.kind().name().to_string(),
        map_keyframes: map.len(),
        queries: n,
        recall_at_1: frac(hit1),
        recall_at_5: frac(hit5),
        success_rate: frac(count(&[Outcome::Accurate, Outcome::Success])),
        accurate_rate: frac(count(&[Outcome::Accurate])),
        ms_per_query: results.iter().map(|r| r.ms).sum::<f64>() / n.max(1) as f64,
        max_failed_confidence: results
            .iter()
            .filter(|r| r.outcome == Outcome::Failed)
            .map(|r| r.confidence)
            .fold(0.0, f64::max),
        min_success_confidence: results
            .iter()
            .filter(|r| r.outcome != Outcome::Failed)
            .map(|r| r.confidence)
            .fold(1.0, f64::min),
        inferred_sensors: results.iter().filter_map(|r| r.sensor.clone()).fold(
            Default::default(),
            |mut m, s| {
                *m.entry(s).or_default() += 1;
                m
            },
        ),
        map_keyframes_per_s,
        config: cfg.clone(),
        track: map_poses
            .iter()
            .map(|p| (p.translation().x, p.translation().y))
            .collect(),
        results,
    })
}
