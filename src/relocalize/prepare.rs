//! Step 1 of the paper's Fig. 2: a scan's keypoints and local features,
//! its per-keypoint P_G, and ICP's target (the downsampled cloud and its
//! normals): what the map stores for every keyframe, and what a query is
//! matched with. FPFH (with the upright context) or a learned model's
//! features, on one neighbour structure.

use super::{PreparedScan, Relocalizer};
use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::features::{
    CONTEXT_DIM, LocalFeatures, NORMAL_NN, Neighbourhoods, PointTree, farthest_point_sampling,
    normals, upright_context,
};
use crate::ground::GroundProbability;
use crate::registration::IcpTarget;
use crate::voxel::voxel_downsample_carrying;

impl Relocalizer {
    /// Ground, keypoints, features and ICP target of a scan. `ground` is
    /// the stream's P_G estimator (its thresholds adapt).
    pub fn prepare(
        &self,
        cloud: &PointCloud,
        ground: &mut GroundProbability,
    ) -> Result<PreparedScan> {
        let pg = ground.estimate(cloud);
        self.prepare_with_ground(cloud, pg)
    }

    /// As [`Relocalizer::prepare`], with the scan's P_G already estimated
    /// (the server computes it once for retrieval and for the keypoints).
    pub fn prepare_with_ground(&self, cloud: &PointCloud, pg: Vec<f32>) -> Result<PreparedScan> {
        if pg.len() != cloud.len() {
            return Err(Error::InvalidArgument(format!(
                "{} P_G for {} points",
                pg.len(),
                cloud.len()
            )));
        }
        if cloud.len() < 100 {
            return Err(Error::InvalidArgument(format!(
                "a scan of {} points is too small to match",
                cloud.len()
            )));
        }
        let c = &self.config;
        // each voxel's P_G is the mean of its points'
        let (down, pg) = voxel_downsample_carrying(cloud, pg, c.voxel)?;
        let tree = PointTree::new(&down.points)
            .ok_or_else(|| Error::InvalidArgument("cannot index an empty scan".into()))?;
        // farthest-point sampling is one thread's sequential picks (5 ms
        // for 1024 of 9k voxels), and needs only the voxels: it runs beside
        // the neighbour search and the normals, which fill the other cores
        let ((nb, nrm), keys) = rayon::join(
            || {
                let nb = c.fpfh.neighbourhoods(&down.points, &tree);
                let nrm = normals(&down.points, &nb, c.fpfh.normal_radius, NORMAL_NN);
                (nb, nrm)
            },
            || farthest_point_sampling(&down.points, c.keypoints),
        );
        let (features, dim) = match &c.learned {
            Some(m) => (
                m.local_features(&down.points, &pg, &keys, &tree)?,
                m.config().local_dim,
            ),
            None => self.handcrafted(&down.points, &nb, &nrm, &keys),
        };
        Ok(PreparedScan {
            keypoints: keys.iter().map(|&k| down.points[k]).collect(),
            ground_prob: keys.iter().map(|&k| pg[k]).collect(),
            features,
            dim,
            icp: IcpTarget::from_parts(down.points, nrm, tree),
        })
    }

    /// FPFH (and the upright context), centred and unit rows.
    fn handcrafted(
        &self,
        points: &[[f32; 3]],
        nb: &Neighbourhoods,
        nrm: &[[f32; 3]],
        keys: &[usize],
    ) -> (Vec<f32>, usize) {
        let c = &self.config;
        let mut features = c.fpfh.compute_with(points, nb, nrm, keys);
        let mut dim = c.fpfh.dim();
        if c.upright_context {
            let r = c.fpfh.feature_radius;
            let ctx = upright_context(points, nrm, nb, keys, r, c.fpfh.max_nn);
            features = features
                .chunks(dim)
                .zip(ctx.chunks(CONTEXT_DIM))
                .flat_map(|(f, x)| f.iter().chain(x).copied())
                .collect();
            dim += CONTEXT_DIM;
        }
        // FPFH histograms are non-negative, so raw cosines all sit near 1 and
        // the plan comes out nearly uniform; centring on the scan's mean
        // histogram spreads them over [−1, 1]
        let rows = (features.len() / dim).max(1) as f32;
        let mean: Vec<f32> = (0..dim)
            .map(|b| features.iter().skip(b).step_by(dim).sum::<f32>() / rows)
            .collect();
        for row in features.chunks_mut(dim) {
            row.iter_mut().zip(&mean).for_each(|(v, m)| *v -= m);
            let n = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            row.iter_mut().for_each(|v| *v /= n);
        }
        (features, dim)
    }
}
