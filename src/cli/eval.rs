//! `train`, `eval` and `register`: the paper's protocols and one pair's
//! registration.

use std::path::{Path, PathBuf};

use clap::Subcommand;
use serde_json::json;

use crate::dataset::Dataset;
use crate::descriptor::{DescriptorKind, GroundMode, ScanContextConfig};
use crate::error::{Error, Result};
use crate::eval::place_recognition::{PlaceRecognitionConfig, evaluate};
use crate::ground::{GroundConfig, GroundProbability};
use crate::io::read_cloud;
use crate::learned::train::TrainConfig;
use crate::relocalize::{Relocalizer, RelocalizerConfig, Weighting};
use crate::render::render_pr_curves;
use crate::sim::SensorPreset;

use crate::report::print_json;

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// LCDNet's place-recognition protocols (AP 1 and 2, max F1, recall@1/5).
    PlaceRecognition(PlaceRecognitionArgs),
    /// LCDNet's registration protocol (success, RME, TME), or real pairs
    /// under perturbation.
    Registration(RegistrationArgs),
    /// The product path: one session's keyframes indexed through the
    /// service, another's scans relocalized with no prior (recall@1/5,
    /// success, accuracy, ms a query).
    CrossSession(CrossSessionArgs),
    /// A drive uploaded in its own odometry frame (`odometry.txt`, as
    /// `simulate --odometry-drift` writes), anchored onto a map (or onto
    /// nothing, its first keyframe becoming the map frame) by the server's
    /// own code: ATE before and after, closures kept, rejected and false,
    /// seconds.
    Anchoring(AnchoringArgs),
}

#[derive(Debug, clap::Args)]
pub struct AnchoringArgs {
    /// The map's session, uploaded in the map frame with its poses.
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// The drive: a sequence folder with `odometry.txt` beside its
    /// `poses.txt` (the truth).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Held-out scans of the same drive (other frames of it, simulated in
    /// the same world, `poses.txt` their truth), relocalized once it is
    /// anchored.
    #[arg(long)]
    pub queries: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct CrossSessionArgs {
    /// The map's session: a sequence folder (as `simulate` writes).
    #[arg(long)]
    pub map: PathBuf,
    /// The queries' session, in the same frame.
    #[arg(long)]
    pub queries: PathBuf,
    /// The map's descriptor (the server's default, ring, unless given).
    #[arg(long, value_enum)]
    pub descriptor: Option<DescriptorKind>,
    /// Candidates each relocalization registers.
    #[arg(long, default_value_t = 5)]
    pub k: usize,
    /// Only queries whose heading differs from the nearest keyframe's by
    /// more than 90°.
    #[arg(long)]
    pub reverse_only: bool,
    /// A trained model (`placemap train`'s OUT, or `default`), as
    /// `serve --model` would run.
    #[arg(long)]
    pub model: Option<String>,
    /// Each query as this LiDAR would have seen it: its horizontal field
    /// of view (at128: the 120° ahead) and every n-th beam (os1-32, vlp16).
    /// The server is not told: it infers the sensor from the scan.
    #[arg(long, value_enum)]
    pub query_sensor: Option<SensorPreset>,
    /// At most this many queries, evenly spread over those that qualify.
    #[arg(long)]
    pub max_queries: Option<usize>,
    /// Draw the map's track and the queries coloured by outcome.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write every query's result too.
    #[arg(long)]
    pub details: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct RegistrationArgs {
    /// A sequence folder, or a KITTI root with --seq.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub seq: Option<String>,
    /// One or more of uniform, ground, nfc (comma-separated) for the ablation.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "nfc")]
    pub weighting: Vec<Weighting>,
    /// Explicit source:target frame pairs, e.g. 95:94,199:198.
    #[arg(long, value_delimiter = ',', value_parser = parse_pair)]
    pub pairs: Option<Vec<(usize, usize)>>,
    /// Turn each source by 0, 90, 180 and −143° and shift it a few metres.
    #[arg(long)]
    pub perturb: bool,
    /// Use Scan Context's yaw as a second starting pose.
    #[arg(long)]
    pub yaw_hint: bool,
    /// Match against each target as the store keeps it (encoded and
    /// decoded, as a relocalization reads a map keyframe), not as prepared.
    #[arg(long)]
    pub stored: bool,
    /// Consensus seeds for NFC's EM rounds, one or more (comma-separated)
    /// for the ablation; 0 starts EM from the Kabsch pose alone, as the paper.
    #[arg(long, value_delimiter = ',', default_value = "3")]
    pub seeds: Vec<usize>,
    /// FPFH alone, without the gravity-aware context beside it.
    #[arg(long)]
    pub no_context: bool,
    /// A trained model (`placemap train`'s OUT, or `default`): its local
    /// features in place of FPFH, with the keypoints and transport
    /// parameters it was trained for.
    #[arg(long)]
    pub model: Option<String>,
    /// Draw the reliability diagram (success share against confidence) of
    /// every variant to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// At most this many revisit pairs, evenly spread.
    #[arg(long)]
    pub max_pairs: Option<usize>,
    #[arg(long, default_value_t = 1024)]
    pub keypoints: usize,
    #[arg(long, value_enum, default_value = "hdl64")]
    pub sensor: SensorPreset,
    /// Write every pair's result too.
    #[arg(long)]
    pub details: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// KITTI-layout sequence folders (as `simulate` writes), comma-separated
    /// or repeated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub dataset: Vec<PathBuf>,
    /// Where the model goes: OUT.bpk, OUT.json, OUT.png.
    #[arg(long)]
    pub out: PathBuf,
    /// How the plan is weighted in the losses: uniform (LCDNet), ground, nfc.
    #[arg(long, value_enum, default_value = "nfc")]
    pub weighting: Weighting,
    #[arg(long, default_value_t = TrainConfig::default().seed)]
    pub seed: u64,
    #[arg(long, default_value_t = TrainConfig::default().steps)]
    pub steps: usize,
    /// Pairs a step.
    #[arg(long, default_value_t = TrainConfig::default().batch)]
    pub batch: usize,
    /// Keypoints a training scan gets.
    #[arg(long, default_value_t = TrainConfig::default().keypoints)]
    pub keypoints: usize,
    /// Use every K-th scan of each sequence.
    #[arg(long, default_value_t = TrainConfig::default().stride)]
    pub stride: usize,
    #[arg(long, default_value_t = TrainConfig::default().lr)]
    pub lr: f64,
    /// The cosine schedule's last learning rate, as a fraction of --lr.
    #[arg(long, default_value_t = TrainConfig::default().lr_final)]
    pub lr_final: f64,
    #[arg(long, default_value_t = TrainConfig::default().checkpoint_every)]
    pub checkpoint_every: usize,
    /// Stop with a checkpoint after this many minutes.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Stop with a checkpoint at this step (the schedule still spans
    /// --steps; --resume goes on from there).
    #[arg(long)]
    pub stop_at: Option<usize>,
    /// Go on from the checkpoint at OUT.
    #[arg(long)]
    pub resume: bool,
    /// Neighbours per keypoint.
    #[arg(long, default_value_t = TrainConfig::default().model.k)]
    pub k: usize,
    /// Local feature length D.
    #[arg(long, default_value_t = TrainConfig::default().model.local_dim)]
    pub local_dim: usize,
    /// NetVLAD clusters.
    #[arg(long, default_value_t = TrainConfig::default().model.clusters)]
    pub clusters: usize,
    /// Where it trains: cpu (burn's flex backend), or wgpu in a build with
    /// `--features wgpu`.
    #[arg(long, default_value_t = TrainConfig::default().device)]
    pub device: String,
    #[arg(long)]
    pub json: bool,
}

fn parse_pair(s: &str) -> std::result::Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("{s:?} is not SOURCE:TARGET"))?;
    Ok((
        a.parse().map_err(|_| format!("bad frame {a:?}"))?,
        b.parse().map_err(|_| format!("bad frame {b:?}"))?,
    ))
}

#[derive(Debug, clap::Args)]
pub struct PlaceRecognitionArgs {
    /// A sequence folder (as `simulate` writes), or a KITTI root with --seq.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub seq: Option<String>,
    /// The handcrafted global descriptor: ring (RING: yaw- and
    /// translation-invariant; the server's default, so that "the default"
    /// measures what the server runs) or scan-context.
    #[arg(long, value_enum, default_value = "ring")]
    pub descriptor: DescriptorKind,
    /// How Scan Context treats the ground: keep, drop (P_G > 0.5), weight (× (1 − P_G)).
    #[arg(long, value_enum, default_value = "keep")]
    pub ground: GroundMode,
    /// Key-space candidates re-ranked per query (Scan Context 10, RING 500
    /// unless given: what the server uses).
    #[arg(long)]
    pub candidates: Option<usize>,
    /// Protocol 1 against every database frame, not the index's candidates.
    #[arg(long)]
    pub brute_force: bool,
    /// Re-rank each query's best N by the verified distance (RING: with
    /// its coarse translation), as the server does: RING 5 unless given;
    /// 0 for the descriptor's distance alone. Protocol 2 then verifies
    /// each query's best N pairs and ranks them before its other pairs.
    #[arg(long)]
    pub verify: Option<usize>,
    /// Search all 60 column shifts, not ±3 around the sector-key alignment.
    #[arg(long)]
    pub full_search: bool,
    /// Skip Protocol 2 (all pairs).
    #[arg(long)]
    pub skip_protocol2: bool,
    /// A trained model (`placemap train`'s OUT, or `default`): its NetVLAD
    /// descriptor in place of Scan Context.
    #[arg(long)]
    pub model: Option<String>,
    /// A TOML file of ground parameters.
    #[arg(long)]
    pub ground_config: Option<PathBuf>,
    /// A TOML file of RING parameters (`RingConfig`; defaults for the rest).
    #[arg(long)]
    pub ring_config: Option<PathBuf>,
    /// Each query as this LiDAR would have seen it (at128: the 120°
    /// ahead; os1-32, vlp16: every n-th beam), searched over the azimuths
    /// it saw; the database keeps the whole scans. Skips Protocol 2.
    #[arg(long, value_enum)]
    pub query_sensor: Option<SensorPreset>,
    /// Plot both PR curves to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// How `register` matches: weighting, sensor, keypoints and an optional model.
type RegisterSetup = (
    Weighting,
    SensorPreset,
    usize,
    Option<std::sync::Arc<crate::learned::LearnedModel>>,
);

/// `placemap eval …`.
pub fn run(which: EvalCommand, tty: bool) -> Result<()> {
    match which {
        EvalCommand::PlaceRecognition(a) => eval_place_recognition(a, tty),
        EvalCommand::Registration(a) => eval_registration(a, tty),
        EvalCommand::CrossSession(a) => eval_cross_session(a, tty),
        EvalCommand::Anchoring(a) => eval_anchoring(a, tty),
    }
}

fn eval_anchoring(a: AnchoringArgs, progress: bool) -> Result<()> {
    use crate::eval::anchoring::{AnchoringConfig, evaluate};
    let map = a
        .map
        .as_deref()
        .map(|m| Dataset::open(m, None))
        .transpose()?;
    let ds = Dataset::open(&a.dataset, None)?;
    let queries = a
        .queries
        .as_deref()
        .map(|q| Dataset::open(q, None))
        .transpose()?;
    let cfg = AnchoringConfig::default();
    let r = evaluate(
        map.as_ref(),
        &ds,
        queries.as_ref(),
        &cfg,
        progress && !a.json,
    )?;
    if a.json {
        print_json(&json!(r));
        return Ok(());
    }
    let ate = |x: Option<crate::eval::anchoring::Ate>| {
        x.map_or("—".to_string(), |x| {
            format!(
                "{:.3} / {:.3} m, {:.2}°",
                x.rmse_m, x.max_m, x.max_rotation_deg
            )
        })
    };
    println!(
        "{} keyframes onto {} map keyframes: {:?}",
        r.session_keyframes, r.map_keyframes, r.state
    );
    if let Some(why) = &r.reason {
        println!("reason        {why}");
    }
    println!(
        "before        {} (rigidly aligned; RMSE / max, worst rotation)",
        ate(Some(r.before_aligned))
    );
    println!("after, map    {}", ate(r.after_map_frame));
    println!("after, fit    {}", ate(r.after_aligned));
    println!(
        "closures      inter {} kept, {} rejected; intra {} kept, {} rejected; {} kept are false ({} false verified)",
        r.closures_inter_kept,
        r.closures_inter_rejected,
        r.closures_intra_kept,
        r.closures_intra_rejected,
        r.closures_false_kept,
        r.closures_false_verified
    );
    println!(
        "anchoring     {:.1} s ({:.1} keyframes/s)",
        r.anchor_seconds, r.keyframes_per_second
    );
    if r.held_out > 0 {
        println!(
            "held out      {} scans, {:.1} % within 1° and 0.3 m",
            r.held_out,
            100.0 * r.held_out_accurate
        );
    }
    Ok(())
}

fn eval_cross_session(a: CrossSessionArgs, progress: bool) -> Result<()> {
    use crate::eval::cross_session::{CrossSessionConfig, Outcome, evaluate};
    let map = Dataset::open(&a.map, None)?;
    let queries = Dataset::open(&a.queries, None)?;
    let cfg = CrossSessionConfig {
        descriptor: a.descriptor,
        k: a.k,
        reverse_only: a.reverse_only,
        model: a.model.clone(),
        query_sensor: a.query_sensor,
        max_queries: a.max_queries,
        ..Default::default()
    };
    let mut r = evaluate(&map, &queries, &cfg, progress && !a.json)?;
    if let Some(png) = &a.plot {
        let pts: Vec<(f64, f64, usize)> = r
            .results
            .iter()
            .map(|q| {
                let class = match q.outcome {
                    Outcome::Accurate => 0,
                    Outcome::Success => 1,
                    Outcome::Failed => 2,
                };
                (q.x, q.y, class)
            })
            .collect();
        let title = format!(
            "{} map, {} queries: {:.1} % relocalized",
            r.descriptor,
            r.queries,
            100.0 * r.success_rate
        );
        crate::render::render_track_outcomes(
            png,
            &title,
            &r.track,
            &pts,
            ["accurate (1°, 0.3 m)", "success (5°, 2 m)", "failed"],
        )?;
    }
    if !a.details {
        r.results.clear();
    }
    if a.json {
        print_json(&json!(r));
        return Ok(());
    }
    println!(
        "| map | queries | seen by | descriptor | map keyframes | queries | R@1 | R@5 | success (5°, 2 m) | accurate (1°, 0.3 m) | ms a query | top failed confidence |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {} | {} | {} | {} | {} | {:.3} | {:.3} | {:.1} % | {:.1} % | {:.0} | {:.2} |",
        r.map,
        r.queries_dir,
        a.query_sensor.map_or("as simulated", |s| s.name()),
        r.descriptor,
        r.map_keyframes,
        r.queries,
        r.recall_at_1,
        r.recall_at_5,
        100.0 * r.success_rate,
        100.0 * r.accurate_rate,
        r.ms_per_query,
        r.max_failed_confidence
    );
    Ok(())
}

fn eval_place_recognition(a: PlaceRecognitionArgs, progress: bool) -> Result<()> {
    let ds = Dataset::open(&a.dataset, a.seq.as_deref())?;
    let cfg = PlaceRecognitionConfig {
        descriptor: a.descriptor,
        scan_context: ScanContextConfig {
            ground: a.ground,
            full_search: a.full_search,
            ..Default::default()
        },
        ground: super::data::ground_config(a.ground_config.as_deref(), SensorPreset::Hdl64)?,
        ring: match &a.ring_config {
            None => Default::default(),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
                toml::from_str(&text)
                    .map_err(|e| Error::InvalidArgument(format!("{}: {e}", p.display())))?
            }
        },
        candidates: a.candidates.unwrap_or(match a.descriptor {
            DescriptorKind::ScanContext => 10,
            DescriptorKind::Ring => crate::descriptor::ring::KEY_CANDIDATES,
        }),
        brute_force: a.brute_force,
        verify: a.verify.unwrap_or(match a.descriptor {
            DescriptorKind::ScanContext => 0,
            DescriptorKind::Ring => crate::descriptor::ring::VERIFIED,
        }),
        skip_protocol2: a.skip_protocol2,
        query_sensor: a.query_sensor,
        ..Default::default()
    };
    let r = match &a.model {
        Some(m) => {
            let model = crate::learned::LearnedModel::load(m)?;
            crate::eval::place_recognition::evaluate_learned(&ds, &cfg, model, progress)?
        }
        None => evaluate(&ds, &cfg, progress)?,
    };
    if let Some(png) = &a.plot {
        let c1: Vec<(f64, f64)> = r
            .protocol1_curve
            .iter()
            .map(|p| (p.recall, p.precision))
            .collect();
        let c2: Vec<(f64, f64)> = r
            .protocol2_curve
            .iter()
            .map(|p| (p.recall, p.precision))
            .collect();
        let seen = a
            .query_sensor
            .map_or(String::new(), |s| format!(", queries seen by {}", s.name()));
        let title = match (&a.model, a.descriptor) {
            (Some(_), _) | (None, DescriptorKind::Ring) => {
                format!("{} on {}{seen}", r.descriptor, ds.dir.display())
            }
            (None, DescriptorKind::ScanContext) => format!(
                "Scan Context ({:?} ground) on {}{seen}",
                r.ground,
                ds.dir.display()
            ),
        };
        render_pr_curves(png, &title, &[("protocol 1", &c1), ("protocol 2", &c2)])?;
    }
    if a.json {
        print_json(&json!(r));
        return Ok(());
    }
    let p2 = r
        .protocol2_ap
        .map_or("skipped".to_string(), |v| format!("{v:.3}"));
    println!(
        "| dataset | ground | frames | queries (with loop) | AP protocol 1 | AP protocol 2 | max F1 | R@1 | R@5 | query p50 / p99 ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {:?} | {} | {} ({}) | {:.3} | {} | {:.3} | {:.3} | {:.3} | {:.2} / {:.2} |",
        ds.dir.display(),
        r.ground,
        r.frames,
        r.queries,
        r.queries_with_loop,
        r.protocol1_ap,
        p2,
        r.max_f1,
        r.recall_at_1,
        r.recall_at_5,
        r.query_ms_p50,
        r.query_ms_p99
    );
    Ok(())
}

pub fn register(
    source: &Path,
    target: &Path,
    (weighting, sensor, keypoints, model): RegisterSetup,
    as_json: bool,
) -> Result<()> {
    let mut cfg = RelocalizerConfig {
        weighting,
        keypoints,
        ground: GroundConfig::preset(sensor),
        ..Default::default()
    };
    if let Some(m) = model {
        cfg = cfg.with_model(m);
    }
    let reloc = Relocalizer::new(cfg.clone());
    let t = std::time::Instant::now();
    let (a, b) = (read_cloud(source)?, read_cloud(target)?);
    let mut g = GroundProbability::new(cfg.ground.clone())?;
    let tb = reloc.prepare(&b, &mut g)?;
    let prep_target_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = std::time::Instant::now();
    let qa = reloc.prepare(&a, &mut g)?;
    let prep_ms = t.elapsed().as_secs_f64() * 1e3;
    let (answers, mut timings) = reloc.relocalize(&qa, &[&tb])?;
    timings.prepare_ms = prep_ms;
    let best = answers
        .first()
        .ok_or_else(|| Error::InvalidArgument("no answer".into()))?;
    let m = best.pose.to_kitti();
    if as_json {
        print_json(&json!({
            "transform": m,
            "confidence": best.confidence,
            "fitness": best.fitness,
            "rmse": best.rmse,
            "correspondences": best.correspondences,
            "uot_transform": best.uot_pose.to_kitti(),
            "timings_ms": timings,
            "target_prepare_ms": prep_target_ms,
        }));
    } else {
        let s: Vec<String> = m.iter().map(|v| format!("{v:.6}")).collect();
        println!("{}", s.join(" "));
        println!(
            "confidence {:.3} (fitness {:.3}, rmse {:.3} m); yaw {:.2}°, |t| {:.2} m; {:.0} ms (prepare {:.0}, UOT {:.0}, pose {:.0}, ICP {:.0})",
            best.confidence,
            best.fitness,
            best.rmse,
            best.pose.yaw().to_degrees(),
            best.pose.translation().norm(),
            timings.prepare_ms + timings.uot_ms + timings.pose_ms + timings.icp_ms,
            timings.prepare_ms,
            timings.uot_ms,
            timings.pose_ms,
            timings.icp_ms
        );
    }
    Ok(())
}

pub fn train(a: TrainArgs, progress: bool) -> Result<()> {
    use crate::learned::train::train;
    let d = TrainConfig::default();
    let cfg = TrainConfig {
        datasets: a.dataset,
        weighting: a.weighting,
        seed: a.seed,
        steps: a.steps,
        batch: a.batch,
        keypoints: a.keypoints,
        stride: a.stride,
        lr: a.lr,
        lr_final: a.lr_final,
        checkpoint_every: a.checkpoint_every,
        device: a.device,
        minutes: a.minutes,
        stop_at: a.stop_at,
        model: crate::learned::ModelConfig {
            k: a.k,
            local_dim: a.local_dim,
            clusters: a.clusters,
            ..d.model.clone()
        },
        ..d
    };
    let r = train(&cfg, &a.out, a.resume, progress)?;
    if a.json {
        print_json(&json!(r));
    } else {
        println!(
            "{} steps on {} scans in {:.1} min ({:.2} steps/s; preparing {:.1} min){}",
            r.steps,
            r.scans,
            r.train_s / 60.0,
            r.steps_per_s,
            r.prepare_s / 60.0,
            if r.stopped_early {
                ", stopped early (--minutes, --stop-at)"
            } else {
                ""
            }
        );
        println!(
            "last losses: pose {:.3}, aux {:.3}, triplet {:.3}, total {:.3}",
            r.last.pose, r.last.aux, r.last.triplet, r.last.total
        );
        let (w, m) = crate::learned::model_files(&r.out);
        println!("wrote {} and {}", w.display(), m.display());
    }
    Ok(())
}

fn eval_registration(a: RegistrationArgs, progress: bool) -> Result<()> {
    use crate::eval::registration::{RegistrationConfig, evaluate};
    let ds = Dataset::open(&a.dataset, a.seq.as_deref())?;
    let mut reports = Vec::new();
    // seeds only mean something to NFC: the other weightings run once
    let runs: Vec<(Weighting, usize)> = a
        .weighting
        .iter()
        .flat_map(|&w| {
            let seeds = if w == Weighting::Nfc {
                a.seeds.clone()
            } else {
                vec![0]
            };
            seeds.into_iter().map(move |s| (w, s))
        })
        .collect();
    let model = a
        .model
        .as_deref()
        .map(crate::learned::LearnedModel::load)
        .transpose()?;
    for (w, seeds) in runs {
        let mut relocalizer = RelocalizerConfig {
            weighting: w,
            keypoints: a.keypoints,
            seeds,
            upright_context: !a.no_context,
            ground: GroundConfig::preset(a.sensor),
            ..Default::default()
        };
        if let Some(m) = &model {
            relocalizer = relocalizer.with_model(m.clone());
        }
        let cfg = RegistrationConfig {
            relocalizer,
            pairs: a.pairs.clone(),
            max_pairs: a.max_pairs,
            perturb: a.perturb,
            yaw_hint: a.yaw_hint,
            stored: a.stored,
            ..Default::default()
        };
        let mut r = evaluate(&ds, &cfg, progress)?;
        if !a.details {
            r.results.clear();
        }
        reports.push(r);
    }
    if let Some(path) = &a.plot {
        let names: Vec<String> = reports
            .iter()
            .map(|r| match (r.weighting, r.seeds) {
                (Weighting::Nfc, 0) => "nfc, Kabsch start only".to_string(),
                (w, _) => format!("{w:?}").to_lowercase(),
            })
            .collect();
        let variants: Vec<(&str, &[(usize, usize)])> = names
            .iter()
            .zip(&reports)
            .map(|(n, r)| (n.as_str(), r.reliability.as_slice()))
            .collect();
        let title = format!("Reliability, {}", ds.dir.display());
        crate::render::render_reliability(path, &title, &variants)?;
    }
    if a.json {
        if reports.len() == 1 {
            print_json(&json!(reports[0]));
        } else {
            print_json(&json!(reports));
        }
        return Ok(());
    }
    println!(
        "| dataset | weighting | seeds | features | pairs | success | RME ° (geodesic / yaw) | TME m | RME ° all | TME m all | ms a pair |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &reports {
        println!(
            "| {} | {:?} | {} | {} | {} | {:.1} % | {:.2} / {:.2} | {:.3} | {:.2} | {:.3} | {:.0} |",
            ds.dir.display(),
            r.weighting,
            r.seeds,
            if r.upright_context {
                "FPFH + context"
            } else {
                "FPFH"
            },
            r.pairs,
            100.0 * r.success_rate,
            r.rme_deg,
            r.rme_yaw_deg,
            r.tme_m,
            r.rme_all_deg,
            r.tme_all_m,
            r.ms_per_pair
        );
    }
    Ok(())
}
