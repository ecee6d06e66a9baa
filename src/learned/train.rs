//! `placemap train`: the encoder and head, trained on KITTI-layout
//! sequences with LCDNet's losses and the weighting under test.
//!
//! A step takes `batch` pairs. Each pair is an anchor scan and a positive
//! within 4 m, the positive turned and moved at random (yaw ±180°, roll and
//! pitch ±3°, x and y ±1.5 m, z ±0.25 m), so that the ground-truth pose of
//! the pair is known exactly. Both scans are encoded and the plan between
//! their features is solved (log-domain Sinkhorn, differentiable). The pose
//! loss solves Kabsch on the plan weighted as inference can weight it
//! (`uniform`: as it is, LCDNet; `ground` and `nfc`: (1 − P_G)(1 − P_G));
//! the correspondence loss reads the plan weighted by W (for `nfc` also
//! exp(−D) and the overlap mask, both from the ground-truth pose, and only
//! over overlapping rows), so the ground truth shapes which matches are
//! taught, never the pose being judged. Negatives for the triplet are the
//! batch's other scans more than 10 m away (or from another sequence), the
//! hardest one counting. Everything random is seeded; a run resumes from
//! its last checkpoint.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use nalgebra::{UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::groups::{CHANNELS, lay_out, neighbours};
use super::loss::{PairBatch, registration_losses, triplet_loss};
use super::net::{ModelConfig, Net};
use super::{ModelMeta, load_net, model_files};
use crate::dataset::Dataset;
use crate::error::{Error, Result};
use crate::features::{PointTree, farthest_point_sampling};
use crate::ground::{GroundConfig, GroundProbability};
use crate::pose::Pose;
use crate::report::progress_bar;
use crate::rng::Rng;
use crate::uot::Weighting;
use crate::uot::{Iterations, UnbalancedSinkhorn, cosine_cost};
use crate::voxel::voxel_downsample_carrying;

/// Every knob of a training run (stored in the model's metadata).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    /// KITTI-layout sequence folders.
    pub datasets: Vec<PathBuf>,
    pub weighting: Weighting,
    pub seed: u64,
    pub steps: usize,
    /// Pairs a step.
    pub batch: usize,
    /// Keypoints a training scan gets.
    pub keypoints: usize,
    /// Every `stride`-th scan of each sequence is used.
    pub stride: usize,
    /// Adam's learning rate, decayed by a cosine to `lr · lr_final`.
    pub lr: f64,
    pub lr_final: f64,
    pub positive_radius: f64,
    pub negative_radius: f64,
    /// Overlap: a keypoint within this of the other cloud, aligned (m).
    pub overlap: f32,
    /// Augmentation bounds: yaw (degrees, ±), roll and pitch (±), x and y
    /// (m, ±), z (m, ±).
    pub yaw_deg: f32,
    pub tilt_deg: f32,
    pub shift_xy: f32,
    pub shift_z: f32,
    pub checkpoint_every: usize,
    /// Where it trains: `cpu` (burn's flex backend), or `wgpu` in a build
    /// with that cargo feature.
    pub device: String,
    /// Stop (with a checkpoint) after this many minutes, whatever the step.
    pub minutes: Option<f64>,
    /// Stop (with a checkpoint) at this step; the schedule still spans
    /// `steps`, so `--resume` goes on exactly as if never stopped.
    pub stop_at: Option<usize>,
    pub model: ModelConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            datasets: Vec::new(),
            weighting: Weighting::Nfc,
            seed: 1,
            steps: 3000,
            batch: 8,
            keypoints: 256,
            stride: 1,
            lr: 1e-3,
            lr_final: 0.1,
            positive_radius: 4.0,
            negative_radius: 10.0,
            overlap: 0.5,
            yaw_deg: 180.0,
            tilt_deg: 3.0,
            shift_xy: 1.5,
            shift_z: 0.25,
            checkpoint_every: 250,
            device: "cpu".into(),
            minutes: None,
            stop_at: None,
            model: ModelConfig::default(),
        }
    }
}

/// One training scan, prepared once: the voxel cloud, its P_G, the
/// keypoints and their neighbour sets.
struct Scan {
    sequence: usize,
    pose: Pose,
    points: Vec<[f32; 3]>,
    ground_prob: Vec<f32>,
    keypoints: Vec<usize>,
    neighbours: Vec<u32>,
    tree: PointTree,
    /// Scans (by position in the set) within the positive radius.
    positives: Vec<usize>,
}

/// Losses of one step, as numbers.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct StepLosses {
    pub step: usize,
    pub pose: f32,
    pub aux: f32,
    pub triplet: f32,
    pub total: f32,
}

/// What a run ends with.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub out: PathBuf,
    pub steps: usize,
    pub scans: usize,
    pub prepare_s: f64,
    pub train_s: f64,
    pub steps_per_s: f64,
    pub last: StepLosses,
    pub stopped_early: bool,
}

/// The device a training run asks for by name.
pub fn training_device(name: &str) -> Result<Device> {
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        // the adapter the transport solver acquires, or why there is none
        // (burn alone would panic at the first kernel)
        #[cfg(feature = "wgpu")]
        "wgpu" | "gpu" => crate::uot::wgpu_adapter()
            .map(|_| Device::wgpu(Default::default()))
            .map_err(|why| Error::Unavailable(format!("device wgpu: {why}"))),
        other => Err(Error::InvalidArgument(format!(
            "device {other:?}: this build trains on cpu{} (burn 0.22's cuda backend \
             cannot build offline)",
            if cfg!(feature = "wgpu") {
                " or wgpu"
            } else {
                " (build with --features wgpu for a GPU)"
            }
        ))),
    }
}

/// Reads and prepares every `stride`-th scan of each sequence.
fn prepare(cfg: &TrainConfig, progress: bool) -> Result<Vec<Scan>> {
    let mut scans = Vec::new();
    for (sequence, dir) in cfg.datasets.iter().enumerate() {
        let ds = Dataset::open(dir, None)?;
        if ds.trajectory.is_none() {
            return Err(Error::InvalidArgument(format!(
                "{}: no poses to train on",
                dir.display()
            )));
        }
        let picks: Vec<usize> = (0..ds.len()).step_by(cfg.stride.max(1)).collect();
        let bar = progress_bar(picks.len() as u64, progress);
        bar.set_message(format!("preparing {}", dir.display()));
        // P_G is sequential (its thresholds adapt along a sequence)
        let mut ground = GroundProbability::new(GroundConfig::default())?;
        for k in picks {
            let frame = ds.load(k)?;
            let Some(pose) = frame.pose else { continue };
            let pg = ground.estimate(&frame.cloud);
            let (down, pg) = voxel_downsample_carrying(&frame.cloud, pg, cfg.model.voxel)?;
            if down.len() < cfg.keypoints {
                continue;
            }
            let tree = PointTree::new(&down.points)
                .ok_or_else(|| Error::InvalidArgument("an empty scan".into()))?;
            let keypoints = farthest_point_sampling(&down.points, cfg.keypoints);
            let nb = neighbours(&down.points, &tree, &keypoints, cfg.model.k);
            scans.push(Scan {
                sequence,
                pose,
                points: down.points,
                ground_prob: pg,
                keypoints,
                neighbours: nb,
                tree,
                positives: Vec::new(),
            });
            bar.inc(1);
        }
        bar.finish_and_clear();
    }
    let pos: Vec<Vector3<f64>> = scans.iter().map(|s| s.pose.translation()).collect();
    let seq: Vec<usize> = scans.iter().map(|s| s.sequence).collect();
    let lists: Vec<Vec<usize>> = (0..scans.len())
        .into_par_iter()
        .map(|i| {
            (0..scans.len())
                .filter(|&j| {
                    j != i && seq[j] == seq[i] && (pos[i] - pos[j]).norm() <= cfg.positive_radius
                })
                .collect()
        })
        .collect();
    for (s, l) in scans.iter_mut().zip(lists) {
        s.positives = l;
    }
    Ok(scans)
}

/// A random rigid motion within the augmentation bounds.
fn augmentation(cfg: &TrainConfig, rng: &mut Rng) -> Pose {
    let rad = |d: f32| d.to_radians();
    let yaw = rng.range(-rad(cfg.yaw_deg), rad(cfg.yaw_deg)) as f64;
    let roll = rng.range(-rad(cfg.tilt_deg), rad(cfg.tilt_deg)) as f64;
    let pitch = rng.range(-rad(cfg.tilt_deg), rad(cfg.tilt_deg)) as f64;
    let t = Vector3::new(
        rng.range(-cfg.shift_xy, cfg.shift_xy) as f64,
        rng.range(-cfg.shift_xy, cfg.shift_xy) as f64,
        rng.range(-cfg.shift_z, cfg.shift_z) as f64,
    );
    Pose::from_parts(t, UnitQuaternion::from_euler_angles(roll, pitch, yaw))
}

/// One pair's share of a step, on the CPU.
struct Built {
    /// The encoder inputs of anchor and positive.
    ga: Vec<f32>,
    gb: Vec<f32>,
    /// Anchor keypoints, the (augmented) positive's, and T_gt a.
    a: Vec<[f32; 3]>,
    b: Vec<[f32; 3]>,
    a_gt: Vec<[f32; 3]>,
    /// Pose-plan weights, correspondence-loss weights (N × N), rows counted.
    w: Vec<f32>,
    w_aux: Vec<f32>,
    rows: Vec<f32>,
}

/// The tensors of one step, built on the CPU.
struct StepInput {
    groups: Tensor<3>,
    pairs: PairBatch,
    negative: Tensor<2>,
}

fn step_input(
    cfg: &TrainConfig,
    scans: &[Scan],
    anchors: &[usize],
    rng: &mut Rng,
    device: &Device,
) -> StepInput {
    let (b, n, k) = (anchors.len(), cfg.keypoints, cfg.model.k);
    let picks: Vec<(usize, usize, Pose)> = anchors
        .iter()
        .map(|&i| {
            let p = &scans[i].positives;
            let j = p[(rng.next_u64() % p.len() as u64) as usize];
            (i, j, augmentation(cfg, rng))
        })
        .collect();
    let built: Vec<_> = picks
        .par_iter()
        .map(|&(i, j, aug)| {
            let (sa, sb) = (&scans[i], &scans[j]);
            let moved: Vec<[f32; 3]> = sb.points.iter().map(|&p| aug.transform_point(p)).collect();
            let ga = lay_out(
                &sa.points,
                &sa.ground_prob,
                &sa.keypoints,
                &sa.neighbours,
                k,
            );
            let gb = lay_out(&moved, &sb.ground_prob, &sb.keypoints, &sb.neighbours, k);
            // anchor frame → positive's frame → augmented
            let rel = sb.pose.inverse() * sa.pose;
            let gt = aug * rel;
            let a: Vec<[f32; 3]> = sa.keypoints.iter().map(|&q| sa.points[q]).collect();
            let bk: Vec<[f32; 3]> = sb.keypoints.iter().map(|&q| moved[q]).collect();
            let a_gt: Vec<[f32; 3]> = a.iter().map(|&p| gt.transform_point(p)).collect();
            let overlap: Vec<f32> = a
                .iter()
                .map(|&p| {
                    let (_, d2) = sb.tree.nearest(&rel.transform_point(p));
                    (d2 <= cfg.overlap * cfg.overlap) as u8 as f32
                })
                .collect();
            let mut w = vec![1.0f32; n * n];
            let mut rows = vec![1.0f32; n];
            if cfg.weighting != Weighting::Uniform {
                let pa: Vec<f32> = sa.keypoints.iter().map(|&q| sa.ground_prob[q]).collect();
                let pb: Vec<f32> = sb.keypoints.iter().map(|&q| sb.ground_prob[q]).collect();
                for r in 0..n {
                    for c in 0..n {
                        w[r * n + c] = (1.0 - pa[r]) * (1.0 - pb[c]);
                    }
                }
            }
            let mut w_aux = w.clone();
            if cfg.weighting == Weighting::Nfc {
                for r in 0..n {
                    for c in 0..n {
                        let (p, q) = (a_gt[r], bk[c]);
                        let d =
                            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
                                .sqrt();
                        w_aux[r * n + c] *= (-d).exp() * overlap[r];
                    }
                }
                rows = overlap;
            }
            Built {
                ga,
                gb,
                a,
                b: bk,
                a_gt,
                w,
                w_aux,
                rows,
            }
        })
        .collect();
    let mut groups = Vec::with_capacity(2 * b * n * k * CHANNELS);
    for part in [0, 1] {
        for x in &built {
            groups.extend_from_slice(if part == 0 { &x.ga } else { &x.gb });
        }
    }
    let flat = |f: &dyn Fn(&Built) -> Vec<f32>| built.iter().flat_map(f).collect::<Vec<f32>>();
    let pts = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let t3 = |v: Vec<f32>, s: [usize; 3]| Tensor::<3>::from_data(TensorData::new(v, s), device);
    let pairs = PairBatch {
        a: t3(flat(&|x| pts(&x.a)), [b, n, 3]),
        b: t3(flat(&|x| pts(&x.b)), [b, n, 3]),
        a_gt: t3(flat(&|x| pts(&x.a_gt)), [b, n, 3]),
        w_pose: t3(flat(&|x| x.w.clone()), [b, n, n]),
        w_aux: t3(flat(&|x| x.w_aux.clone()), [b, n, n]),
        rows: t3(flat(&|x| x.rows.clone()), [b, n, 1]),
    };
    // negatives among (positives ‖ anchors): another sequence, or far
    let members: Vec<usize> = picks
        .iter()
        .map(|p| p.1)
        .chain(picks.iter().map(|p| p.0))
        .collect();
    let mut neg = vec![0.0f32; b * 2 * b];
    for (r, &(i, _, _)) in picks.iter().enumerate() {
        for (c, &m) in members.iter().enumerate() {
            let far = scans[m].sequence != scans[i].sequence
                || (scans[m].pose.translation() - scans[i].pose.translation()).norm()
                    > cfg.negative_radius;
            neg[r * 2 * b + c] = far as u8 as f32;
        }
    }
    StepInput {
        groups: t3(groups, [2 * b * n, k, CHANNELS]),
        pairs,
        negative: Tensor::<2>::from_data(TensorData::new(neg, [b, 2 * b]), device),
    }
}

/// The state a checkpoint keeps.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct History {
    losses: Vec<StepLosses>,
}

fn git_revision() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn optimizer_file(out: &Path) -> PathBuf {
    let (w, _) = model_files(out);
    w.with_extension("optim.bpk")
}

/// Writes the model files (and the optimizer's state, for resuming).
fn checkpoint(
    out: &Path,
    net: &Net,
    optim: &ModuleOptimizer,
    cfg: &TrainConfig,
    history: &History,
    step: usize,
) -> Result<()> {
    let (weights, meta_path) = model_files(out);
    if let Some(dir) = weights.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let bytes = net
        .valid()
        .into_record()
        .into_bytes()
        .map_err(|e| Error::Model(format!("encoding the weights: {e:?}")))?;
    write_atomic(&weights, &bytes)?;
    let state = optim
        .into_bytes()
        .map_err(|e| Error::Model(format!("encoding the optimizer: {e:?}")))?;
    write_atomic(&optimizer_file(out), &state)?;
    let last = history.losses.last().copied().unwrap_or_default();
    let window = &history.losses[history.losses.len().saturating_sub(100)..];
    let mean =
        |f: fn(&StepLosses) -> f32| window.iter().map(f).sum::<f32>() / window.len().max(1) as f32;
    let meta = ModelMeta {
        config: cfg.model.clone(),
        training: serde_json::to_value(cfg).unwrap_or_default(),
        step,
        git_revision: git_revision(),
        metrics: serde_json::json!({
            "last": last,
            "mean_of_last_100": {
                "pose": mean(|l| l.pose),
                "aux": mean(|l| l.aux),
                "triplet": mean(|l| l.triplet),
                "total": mean(|l| l.total),
            },
            "history": history,
        }),
    };
    let text = serde_json::to_vec_pretty(&meta).map_err(|e| Error::Model(e.to_string()))?;
    write_atomic(&meta_path, &text)
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Trains into `out` (`NAME` → `NAME.bpk`, `NAME.json`); with `resume`,
/// goes on from the checkpoint there.
pub fn train(cfg: &TrainConfig, out: &Path, resume: bool, progress: bool) -> Result<TrainReport> {
    if cfg.datasets.is_empty() {
        return Err(Error::InvalidArgument("no datasets to train on".into()));
    }
    if cfg.batch < 2 || cfg.keypoints < 8 || cfg.steps == 0 {
        return Err(Error::InvalidArgument(
            "training needs a batch of at least 2, 8 keypoints and 1 step".into(),
        ));
    }
    let device = training_device(&cfg.device)?.autodiff();
    device.seed(cfg.seed);
    let t = Instant::now();
    let scans = prepare(cfg, progress)?;
    let prepare_s = t.elapsed().as_secs_f64();
    let usable: Vec<usize> = (0..scans.len())
        .filter(|&i| !scans[i].positives.is_empty())
        .collect();
    if usable.len() < cfg.batch {
        return Err(Error::InvalidArgument(format!(
            "{} scans with a positive within {} m; a batch needs {}",
            usable.len(),
            cfg.positive_radius,
            cfg.batch
        )));
    }
    let (mut net, mut optim, mut history, start) = if resume {
        let (w, m) = model_files(out);
        let meta: ModelMeta =
            serde_json::from_slice(&std::fs::read(&m).map_err(|e| Error::io(&m, e))?)
                .map_err(|e| Error::Model(format!("{}: {e}", m.display())))?;
        if meta.config != cfg.model {
            return Err(Error::Model(format!(
                "{}: the checkpoint's network is not this configuration's",
                m.display()
            )));
        }
        let net = load_net(
            &meta.config,
            std::fs::read(&w).map_err(|e| Error::io(&w, e))?,
            &device,
        )?;
        let o = optimizer_file(out);
        let state = std::fs::read(&o).map_err(|e| Error::io(&o, e))?;
        let optim = AdamConfig::new()
            .init()
            .from_bytes(Bytes::from_bytes_vec(state))
            .map_err(|e| Error::Model(format!("{}: {e:?}", o.display())))?;
        let history: History = serde_json::from_value(meta.metrics["history"].clone())
            .unwrap_or(History { losses: Vec::new() });
        (net, optim, history, meta.step)
    } else {
        (
            Net::new(&cfg.model, &device),
            AdamConfig::new().init(),
            History { losses: Vec::new() },
            0,
        )
    };
    let solver = UnbalancedSinkhorn {
        lambda: cfg.model.lambda,
        rho: cfg.model.rho,
        iterations: Iterations::Fixed(cfg.model.sinkhorn_iterations),
    };
    let n = cfg.keypoints;
    let log_uniform = |shape: [usize; 3]| Tensor::<3>::full(shape, -(n as f32).ln(), &device);
    let bar = progress_bar((cfg.steps - start.min(cfg.steps)) as u64, progress);
    let t = Instant::now();
    let mut ema: Option<StepLosses> = None;
    let mut step = start;
    let mut stopped_early = false;
    while step < cfg.steps {
        // the sampling of a step depends on the seed and the step only, so
        // a resumed run draws what the uninterrupted one would have
        let mut rng = Rng::new(cfg.seed ^ (step as u64).wrapping_mul(0x9E37_79B9));
        let anchors: Vec<usize> = (0..cfg.batch)
            .map(|_| usable[(rng.next_u64() % usable.len() as u64) as usize])
            .collect();
        let input = step_input(cfg, &scans, &anchors, &mut rng, &device);
        let b = cfg.batch;
        let local = net
            .local(input.groups)
            .reshape([2 * b, n, cfg.model.local_dim]);
        let fa = local.clone().slice([0..b, 0..n, 0..cfg.model.local_dim]);
        let fb = local
            .clone()
            .slice([b..2 * b, 0..n, 0..cfg.model.local_dim]);
        let global = net.global(local);
        let ga = global.clone().slice([0..b, 0..cfg.model.global_dim]);
        let gp = global.slice([b..2 * b, 0..cfg.model.global_dim]);
        let (plan, _) = solver.solve_tensors(
            cosine_cost(fa, fb),
            log_uniform([b, n, 1]),
            log_uniform([b, 1, n]),
        );
        let (pose, aux) = registration_losses(plan, &input.pairs)?;
        let triplet = triplet_loss(ga, gp, input.negative);
        let losses = super::loss::Losses { pose, aux, triplet };
        let total = losses.total();
        let scalar = |t: &Tensor<1>| t.clone().into_scalar::<f32>();
        let now = StepLosses {
            step: step + 1,
            pose: scalar(&losses.pose),
            aux: scalar(&losses.aux),
            triplet: scalar(&losses.triplet),
            total: scalar(&total),
        };
        if !now.total.is_finite() {
            return Err(Error::Model(format!(
                "step {}: the loss is not finite",
                step + 1
            )));
        }
        let grads = GradientsParams::from_grads(total.backward(), &net);
        let progress_frac = step as f64 / cfg.steps as f64;
        let lr = cfg.lr
            * (cfg.lr_final
                + (1.0 - cfg.lr_final)
                    * 0.5
                    * (1.0 + (std::f64::consts::PI * progress_frac).cos()));
        net = optim.step(lr, net, grads);
        step += 1;
        history.losses.push(now);
        let e = ema.get_or_insert(now);
        let mix = |a: f32, b: f32| 0.95 * a + 0.05 * b;
        *e = StepLosses {
            step: now.step,
            pose: mix(e.pose, now.pose),
            aux: mix(e.aux, now.aux),
            triplet: mix(e.triplet, now.triplet),
            total: mix(e.total, now.total),
        };
        bar.set_message(format!(
            "pose {:.3} aux {:.3} triplet {:.3} total {:.3}",
            e.pose, e.aux, e.triplet, e.total
        ));
        bar.inc(1);
        let out_of_time = cfg
            .minutes
            .is_some_and(|m| t.elapsed().as_secs_f64() > m * 60.0)
            || cfg.stop_at.is_some_and(|s| step >= s);
        if step % cfg.checkpoint_every.max(1) == 0 || step == cfg.steps || out_of_time {
            checkpoint(out, &net, &optim, cfg, &history, step)?;
            tracing::info!(
                step,
                pose = e.pose,
                aux = e.aux,
                triplet = e.triplet,
                "checkpoint"
            );
        }
        if out_of_time && step < cfg.steps {
            stopped_early = true;
            break;
        }
    }
    bar.finish_and_clear();
    let train_s = t.elapsed().as_secs_f64();
    let done = step - start.min(step);
    render_history(out, &history)?;
    Ok(TrainReport {
        out: out.to_path_buf(),
        steps: step,
        scans: scans.len(),
        prepare_s,
        train_s,
        steps_per_s: done as f64 / train_s.max(1e-9),
        last: history.losses.last().copied().unwrap_or_default(),
        stopped_early,
    })
}

/// The loss curve, `NAME.png`: each loss smoothed over 50 steps.
fn render_history(out: &Path, history: &History) -> Result<()> {
    let (w, _) = model_files(out);
    let smooth = |f: fn(&StepLosses) -> f32| -> Vec<(f64, f64)> {
        let l = &history.losses;
        (0..l.len())
            .step_by((l.len() / 400).max(1))
            .map(|i| {
                let lo = i.saturating_sub(49);
                let m = l[lo..=i].iter().map(f).sum::<f32>() / (i + 1 - lo) as f32;
                (l[i].step as f64, m as f64)
            })
            .collect()
    };
    let (pose, aux, trip, total) = (
        smooth(|l| l.pose),
        smooth(|l| l.aux * super::loss::AUX_WEIGHT),
        smooth(|l| l.triplet),
        smooth(|l| l.total),
    );
    crate::render::render_loss_curves(
        &w.with_extension("png"),
        "training losses (50-step means)",
        &[
            ("total", &total),
            ("pose", &pose),
            ("0.05 · aux", &aux),
            ("triplet", &trip),
        ],
    )
}
