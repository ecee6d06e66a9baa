//! The network: a PointNet-style local encoder and a NetVLAD global head.
//!
//! Local: each keypoint's k neighbours, as [`super::groups`] lays them out
//! (coordinates in the keypoint's upright local frame, P_G, height), go
//! through one shared MLP and a max-pool: a D-dimensional feature that a
//! turn of the sensor does not change. Global: NetVLAD (Arandjelović et
//! al.) over a scan's local features, K clusters → K·D, projected to G and
//! context-gated, as LCDNet's head. Both outputs are L2-normalised: the
//! plan's cost is a cosine, and the triplet loss a distance on the sphere.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::activation::{relu, sigmoid, softmax};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::groups::CHANNELS;

/// The network's shape and what it was trained for; stored with its
/// weights, so that a model file says how to run it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Neighbours a keypoint's feature sees.
    pub k: usize,
    /// Hidden widths of the shared MLP.
    pub hidden: Vec<usize>,
    /// Local feature length D.
    pub local_dim: usize,
    /// NetVLAD clusters K.
    pub clusters: usize,
    /// Global descriptor length G.
    pub global_dim: usize,
    /// Keypoints a scan gets at inference (training may use fewer).
    pub keypoints: usize,
    /// Voxel of the cloud the keypoints and neighbours come from (m).
    pub voxel: f32,
    /// The UOT parameters the features were trained under.
    pub lambda: f64,
    pub rho: f64,
    pub sinkhorn_iterations: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            k: 24,
            hidden: vec![32, 64],
            local_dim: 64,
            clusters: 32,
            global_dim: 256,
            keypoints: 512,
            voxel: 0.5,
            lambda: 0.05,
            rho: 1.0,
            sinkhorn_iterations: 5,
        }
    }
}

/// The weights.
#[derive(Module, Debug)]
pub struct Net {
    /// The shared MLP, CHANNELS → hidden… → D.
    pub mlp: Vec<Linear>,
    /// Soft assignment of a feature to the K clusters.
    pub assign: Linear,
    /// The K cluster centres, K × D.
    pub centres: Param<Tensor<2>>,
    /// K·D → G.
    pub project: Linear,
    /// Context gating, G → G.
    pub gate: Linear,
}

/// Row-wise L2 normalisation over the last dimension.
pub fn l2_normalize<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let n = x
        .clone()
        .powi_scalar(2)
        .sum_dim(D - 1)
        .sqrt()
        .clamp_min(1e-8);
    x / n
}

impl Net {
    pub fn new(c: &ModelConfig, device: &Device) -> Net {
        let mut widths = vec![CHANNELS];
        widths.extend(&c.hidden);
        widths.push(c.local_dim);
        let mlp = widths
            .windows(2)
            .map(|w| LinearConfig::new(w[0], w[1]).init(device))
            .collect();
        let centres = Initializer::Uniform {
            min: -1.0 / (c.local_dim as f64).sqrt(),
            max: 1.0 / (c.local_dim as f64).sqrt(),
        }
        .init([c.clusters, c.local_dim], device);
        Net {
            mlp,
            assign: LinearConfig::new(c.local_dim, c.clusters).init(device),
            centres,
            project: LinearConfig::new(c.clusters * c.local_dim, c.global_dim).init(device),
            gate: LinearConfig::new(c.global_dim, c.global_dim).init(device),
        }
    }

    /// Local features: `groups` [S, k, CHANNELS] → [S, D], unit rows.
    pub fn local(&self, groups: Tensor<3>) -> Tensor<2> {
        let last = self.mlp.len() - 1;
        let mut x = groups;
        for (i, l) in self.mlp.iter().enumerate() {
            x = l.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        // max over the neighbours: the feature of the set, in any order
        let x: Tensor<2> = x.max_dim(1).squeeze_dim(1);
        l2_normalize(x)
    }

    /// Global descriptors: a batch of scans' local features [B, N, D] →
    /// [B, G], unit rows.
    pub fn global(&self, features: Tensor<3>) -> Tensor<2> {
        let [b, _, d] = features.dims();
        let k = self.centres.dims()[0];
        // soft assignment [B, N, K]; NetVLAD's residuals Σ_i a_ik (x_i − c_k)
        let a = softmax(self.assign.forward(features.clone()), 2);
        let at = a.clone().swap_dims(1, 2); // [B, K, N]
        let mass = at.clone().sum_dim(2); // [B, K, 1]
        let c: Tensor<3> = self.centres.val().unsqueeze_dim(0); // [1, K, D]
        let v = at.matmul(features) - mass * c; // [B, K, D]
        // intra-normalisation, then the whole vector
        let v = l2_normalize(v).reshape([b, k * d]);
        let y = self.project.forward(l2_normalize(v));
        // context gating: y ⊙ σ(W y + b)
        let y = y.clone() * sigmoid(self.gate.forward(y));
        l2_normalize(y)
    }
}
