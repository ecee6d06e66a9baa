//! Learned local features and global descriptor, trained with the NFC
//! losses (`placemap train`), in place of FPFH and Scan Context.
//!
//! - [`groups`]: each keypoint's neighbours, in its upright local frame;
//! - [`net`]: the shared-MLP encoder and the NetVLAD head;
//! - [`loss`]: LCDNet's pose, correspondence and triplet losses, through
//!   the log-domain Sinkhorn and a differentiable Kabsch;
//! - [`train`]: data, augmentation, the loop, checkpoints.
//!
//! A model is two files: `NAME.bpk` (burn's record of the weights) and
//! `NAME.json` ([`ModelMeta`]: the network's shape, how and on what it was
//! trained, its metrics). `default` names the model shipped in `models/`,
//! compiled into the binary so that a fresh clone can use it anywhere.

pub mod groups;
pub mod loss;
pub mod net;
pub mod train;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::module::Module;
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::descriptor::code::VectorCode;
use crate::descriptor::{DescriptorMetric, GlobalDescriptor};
use crate::error::{Error, Result};
use crate::features::{LocalFeatures, PointTree, farthest_point_sampling};
use crate::voxel::voxel_downsample_carrying;

pub use net::{ModelConfig, Net};

/// Everything a model file says besides its weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelMeta {
    pub config: ModelConfig,
    /// How it was trained (the whole training configuration).
    pub training: serde_json::Value,
    /// Steps taken so far.
    pub step: usize,
    /// The git revision of the code that trained it, when known.
    pub git_revision: Option<String>,
    /// The last losses and any evaluation, free-form.
    pub metrics: serde_json::Value,
}

/// The model shipped in the repository (`models/default.*`).
const DEFAULT_WEIGHTS: &[u8] = include_bytes!("../../models/default.bpk");
const DEFAULT_META: &str = include_str!("../../models/default.json");

/// A trained model, ready for inference on the CPU.
#[derive(Debug)]
pub struct LearnedModel {
    pub meta: ModelMeta,
    /// Where it came from (a path, or `default`).
    pub source: String,
    /// The digest of its weights file: what a map made with it records.
    pub digest: String,
    net: Net,
}

/// The two files of a model called `path` (with or without `.bpk`).
pub fn model_files(path: &Path) -> (PathBuf, PathBuf) {
    let stem = if path.extension().is_some_and(|e| e == "bpk" || e == "json") {
        path.with_extension("")
    } else {
        path.to_path_buf()
    };
    let with = |ext: &str| {
        let mut s = stem.clone().into_os_string();
        s.push(ext);
        PathBuf::from(s)
    };
    (with(".bpk"), with(".json"))
}

impl LearnedModel {
    /// `default`, or the model at `path` (`NAME`, `NAME.bpk`).
    pub fn load(path: &str) -> Result<Arc<LearnedModel>> {
        if path == "default" {
            return Self::from_parts(DEFAULT_META, DEFAULT_WEIGHTS.to_vec(), "default")
                .map(Arc::new);
        }
        let (weights, meta) = model_files(Path::new(path));
        let m = std::fs::read_to_string(&meta).map_err(|e| Error::io(&meta, e))?;
        let w = std::fs::read(&weights).map_err(|e| Error::io(&weights, e))?;
        Self::from_parts(&m, w, path).map(Arc::new)
    }

    fn from_parts(meta: &str, weights: Vec<u8>, source: &str) -> Result<LearnedModel> {
        let meta: ModelMeta = serde_json::from_str(meta)
            .map_err(|e| Error::Model(format!("{source}: its metadata: {e}")))?;
        let digest = crate::digest::digest(&weights);
        let net = load_net(&meta.config, weights, &Device::flex())
            .map_err(|e| Error::Model(format!("{source}: {e}")))?;
        Ok(LearnedModel {
            meta,
            source: source.to_string(),
            digest,
            net,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.meta.config
    }

    /// Local features of `keypoints` (indices into the voxel cloud
    /// `points`, whose P_G is `ground_prob`): row-major N × D, unit rows.
    pub fn local_features(
        &self,
        points: &[[f32; 3]],
        ground_prob: &[f32],
        keypoints: &[usize],
        tree: &PointTree,
    ) -> Result<Vec<f32>> {
        let k = self.config().k;
        let nbrs = groups::neighbours(points, tree, keypoints, k);
        let input = groups::lay_out(points, ground_prob, keypoints, &nbrs, k);
        let x = Tensor::<3>::from_data(
            TensorData::new(input, [keypoints.len(), k, groups::CHANNELS]),
            &Device::flex(),
        );
        to_vec(self.net.local(x))
    }

    /// The global descriptor of a scan's local features (N × D).
    pub fn global_from_features(&self, features: &[f32]) -> Result<Vec<f32>> {
        let d = self.config().local_dim;
        let n = features.len() / d.max(1);
        if n == 0 || n * d != features.len() {
            return Err(Error::InvalidArgument(format!(
                "{} feature values are not rows of {d}",
                features.len()
            )));
        }
        let x = Tensor::<3>::from_data(
            TensorData::new(features.to_vec(), [1, n, d]),
            &Device::flex(),
        );
        to_vec(self.net.global(x))
    }

    /// Keypoints and features of a whole scan, the way the relocalizer
    /// prepares one (voxel, P_G per voxel, farthest-point sampling).
    fn describe_cloud(&self, cloud: &PointCloud, ground_prob: Option<&[f32]>) -> Result<Vec<f32>> {
        let pg = ground_prob.map_or_else(|| vec![0.0; cloud.len()], <[f32]>::to_vec);
        let (down, pg) = voxel_downsample_carrying(cloud, pg, self.config().voxel)?;
        let tree = PointTree::new(&down.points)
            .ok_or_else(|| Error::InvalidArgument("cannot describe an empty scan".into()))?;
        let keys = farthest_point_sampling(&down.points, self.config().keypoints);
        self.local_features(&down.points, &pg, &keys, &tree)
    }
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| Error::Internal(format!("reading a result back: {e:?}")))
}

/// A network of shape `config` with the weights in `bytes` (burnpack).
pub fn load_net(config: &ModelConfig, bytes: Vec<u8>, device: &Device) -> Result<Net> {
    let record = burn::store::ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| Error::Model(format!("its weights: {e:?}")))?;
    Net::new(config, device)
        .try_load_record(record)
        .map_err(|e| Error::Model(format!("its weights do not fit its shape: {e:?}")))
}

impl LocalFeatures for LearnedModel {
    fn dim(&self) -> usize {
        self.config().local_dim
    }

    fn compute(
        &self,
        points: &[[f32; 3]],
        ground_prob: Option<&[f32]>,
        keypoints: &[usize],
    ) -> Vec<f32> {
        let zeros;
        let pg = match ground_prob {
            Some(p) => p,
            None => {
                zeros = vec![0.0; points.len()];
                &zeros
            }
        };
        PointTree::new(points)
            .and_then(|tree| self.local_features(points, pg, keypoints, &tree).ok())
            .unwrap_or_else(|| vec![0.0; keypoints.len() * self.dim()])
    }
}

/// The distance of two unit descriptors in [0, 1] (0: identical): half
/// the chord's square, (1 − cos) / 2. What every index of learned
/// descriptors ranks by.
pub fn descriptor_distance(q: &[f32], c: &[f32]) -> f32 {
    let dot: f32 = q.iter().zip(c).map(|(a, b)| a * b).sum();
    ((1.0 - dot) / 2.0).clamp(0.0, 1.0)
}

/// A scan's learned global descriptor (unit length).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnedDescriptor(pub Vec<f32>);

/// The learned global descriptor, as a [`GlobalDescriptor`].
#[derive(Debug, Clone)]
pub struct NetVlad(pub Arc<LearnedModel>);

/// No sector form: a partial view ranks its whole descriptor.
impl crate::descriptor::sector::SectorSearch for NetVlad {}

/// [`LearnedMetric`]'s, through it.
impl DescriptorMetric for NetVlad {
    type Descriptor = LearnedDescriptor;
    type Code = VectorCode;

    fn code(&self, d: LearnedDescriptor) -> VectorCode {
        LearnedMetric.code(d)
    }

    fn exact<'a>(&self, code: &'a VectorCode) -> Option<&'a LearnedDescriptor> {
        LearnedMetric.exact(code)
    }

    fn code_distance(&self, q: &LearnedDescriptor, c: &VectorCode) -> (f32, Option<f32>) {
        LearnedMetric.code_distance(q, c)
    }

    fn rescored(&self) -> usize {
        LearnedMetric.rescored()
    }

    fn key<'a>(&self, d: &'a LearnedDescriptor) -> &'a [f32] {
        LearnedMetric.key(d)
    }

    fn distance(&self, q: &LearnedDescriptor, c: &LearnedDescriptor) -> (f32, Option<f32>) {
        LearnedMetric.distance(q, c)
    }
}

/// How many of the best by the i8 code a learned query ranks again by
/// the exact descriptor, as [`crate::descriptor::ring::RESCORED`].
pub const LEARNED_RESCORED: usize = 20;

/// How learned descriptors compare, without the model that makes them:
/// what a learned map's place index ranks by. It keeps each keyframe's
/// descriptor as a [`VectorCode`] (260 bytes, where the f32 descriptor
/// and its copy as the key took 2 KB), ranks every one by it, and ranks
/// the best [`LEARNED_RESCORED`] again by the exact descriptor.
#[derive(Debug, Clone, Copy, Default)]
pub struct LearnedMetric;

impl DescriptorMetric for LearnedMetric {
    type Descriptor = LearnedDescriptor;
    type Code = VectorCode;

    fn code(&self, d: LearnedDescriptor) -> VectorCode {
        VectorCode::of(&d.0)
    }

    fn exact<'a>(&self, _code: &'a VectorCode) -> Option<&'a LearnedDescriptor> {
        None
    }

    /// [`descriptor_distance`] by the code's dot product.
    fn code_distance(&self, q: &LearnedDescriptor, c: &VectorCode) -> (f32, Option<f32>) {
        (((1.0 - c.dot(&q.0)) / 2.0).clamp(0.0, 1.0), None)
    }

    fn rescored(&self) -> usize {
        LEARNED_RESCORED
    }

    /// The descriptor itself: its index has no tree, and keeps no key.
    fn key<'a>(&self, d: &'a LearnedDescriptor) -> &'a [f32] {
        &d.0
    }

    /// [`descriptor_distance`]; no yaw.
    fn distance(&self, q: &LearnedDescriptor, c: &LearnedDescriptor) -> (f32, Option<f32>) {
        (descriptor_distance(&q.0, &c.0), None)
    }
}

impl GlobalDescriptor for NetVlad {
    fn describe(&self, cloud: &PointCloud, ground_prob: Option<&[f32]>) -> LearnedDescriptor {
        let g = self
            .0
            .describe_cloud(cloud, ground_prob)
            .and_then(|f| self.0.global_from_features(&f));
        LearnedDescriptor(g.unwrap_or_else(|_| vec![0.0; self.0.config().global_dim]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::Pose;

    /// The shipped model loads; its features are unit rows that do not
    /// change when the scan turns and moves; so is its descriptor.
    #[test]
    fn the_default_model_is_unit_and_turns_with_the_scan() {
        let m = LearnedModel::load("default").unwrap();
        assert_eq!(m.config().global_dim, 256);
        let mut rng = crate::rng::Rng::new(3);
        let mut rnd = || rng.range(-1.0, 1.0);
        // a street: a road, two façades, some posts
        let mut pts = Vec::new();
        for _ in 0..6000 {
            let x = rnd() * 40.0;
            match (rnd() * 3.0) as i32 {
                0 | -1 => pts.push([x, rnd() * 6.0, -1.73 + rnd() * 0.02]),
                1 => pts.push([x, 7.0 + rnd() * 0.1, rnd() * 4.0]),
                _ => pts.push([x, -8.0 + rnd() * 0.1, rnd() * 5.0]),
            }
        }
        for k in 0..8 {
            for _ in 0..60 {
                pts.push([k as f32 * 9.0 - 30.0 + rnd() * 0.1, 4.0, rnd() * 3.0]);
            }
        }
        let cloud = PointCloud::from_points(pts.clone());
        let t = Pose::from_parts(
            nalgebra::Vector3::new(3.0, -1.0, 0.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 2.2),
        );
        let moved = PointCloud::from_points(pts.iter().map(|&p| t.transform_point(p)).collect());
        let keys: Vec<usize> = (0..pts.len()).step_by(97).collect();
        let fa = m.compute(&cloud.points, None, &keys);
        let fb = m.compute(&moved.points, None, &keys);
        for row in fa.chunks(m.dim()) {
            let n: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-4, "a feature of norm {n}");
        }
        let worst = fa
            .iter()
            .zip(&fb)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-3, "features moved by {worst}");
        let (ga, gb) = (
            LearnedDescriptor(m.global_from_features(&fa).unwrap()),
            LearnedDescriptor(m.global_from_features(&fb).unwrap()),
        );
        assert_eq!(ga.0.len(), 256);
        let d = NetVlad(m.clone());
        assert!(d.distance(&ga, &gb).0 < 1e-5, "{:?}", d.distance(&ga, &gb));
        // the whole scan, voxel grid and all: near, not equal (the grid
        // does not turn with the scan)
        let (da, db) = (d.describe(&cloud, None), d.describe(&moved, None));
        assert!(d.distance(&da, &db).0 < 0.05, "{:?}", d.distance(&da, &db));
    }

    #[test]
    fn a_missing_or_broken_model_says_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("none");
        let e = LearnedModel::load(p.to_str().unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.json"), "{e}");
        std::fs::write(dir.path().join("m.json"), DEFAULT_META).unwrap();
        std::fs::write(dir.path().join("m.bpk"), &DEFAULT_WEIGHTS[..100]).unwrap();
        let e = LearnedModel::load(dir.path().join("m.bpk").to_str().unwrap()).unwrap_err();
        assert!(matches!(e, Error::Model(_)), "{e}");
    }
}
