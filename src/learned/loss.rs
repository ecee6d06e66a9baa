//! LCDNet's losses, with NFC's weighted plan, differentiable end to end.
//!
//! - pose: mean |T̂ a − T_gt a| over keypoints, T̂ from a weighted Kabsch
//!   on the plan's matches;
//! - correspondence (auxiliary): mean ‖â_i − T_gt a_i‖ over the rows the
//!   weights keep, â_i = Σ_j C′_ij b_j / Σ_j C′_ij, C′ = W ∘ C;
//! - triplet on the global descriptors, the hardest negative in the batch.
//!
//! Kabsch needs the rotation that best aligns two weighted point sets.
//! burn has no differentiable SVD, so it is Horn's closed form: the unit
//! quaternion is the top eigenvector of a symmetric 4 × 4 matrix N built
//! linearly from the cross-covariance. The eigenvector is found on the CPU
//! without gradient (nalgebra), then reached again inside the graph by
//! power iteration from itself on (N − λ_min I)^64, which changes nothing
//! forward and gives the eigenvector's derivative backward, damped only by
//! (gap ratio)^64. It never divides by an eigenvalue difference, which is
//! what makes the textbook SVD backward blow up on near-degenerate plans.

use burn::tensor::activation::relu;
use burn::tensor::{Tensor, TensorData};
use nalgebra::{Matrix4, SymmetricEigen};

use crate::error::{Error, Result};

/// Triplet margin (LCDNet's 0.5).
pub const MARGIN: f32 = 0.5;
/// Weight of the auxiliary correspondence loss in the total.
pub const AUX_WEIGHT: f32 = 0.05;

/// One batch's losses, each a scalar tensor.
pub struct Losses {
    pub pose: Tensor<1>,
    pub aux: Tensor<1>,
    pub triplet: Tensor<1>,
}

impl Losses {
    pub fn total(&self) -> Tensor<1> {
        self.pose.clone() + self.aux.clone().mul_scalar(AUX_WEIGHT) + self.triplet.clone()
    }
}

/// Column `i` of a [B, C] tensor, as [B, 1].
fn col(x: &Tensor<2>, i: usize) -> Tensor<2> {
    let b = x.dims()[0];
    x.clone().slice([0..b, i..i + 1])
}

/// The rotation and translation of the weighted Kabsch fit b ≈ R a + t, per
/// batch: `a`, `b` [B, N, 3], `w` [B, N, 1] (non-negative). The same fit as
/// [`crate::registration::weighted_kabsch`], on tensors and differentiable
/// (Horn's quaternion form), for training; inference uses that one.
pub fn differentiable_kabsch(
    a: Tensor<3>,
    b: Tensor<3>,
    w: Tensor<3>,
) -> Result<(Tensor<3>, Tensor<3>)> {
    let [bsz, _, _] = a.dims();
    let wn = w.clone() / w.sum_dim(1).clamp_min(1e-12);
    let ca = (a.clone() * wn.clone()).sum_dim(1); // [B, 1, 3]
    let cb = (b.clone() * wn.clone()).sum_dim(1);
    let h = (a - ca.clone())
        .swap_dims(1, 2)
        .matmul((b - cb.clone()) * wn) // [B, 3, 3], H_rc = Σ w a_r b_c
        .reshape([bsz, 9]);
    let s = |r: usize, c: usize| col(&h, 3 * r + c);
    let (sxx, sxy, sxz) = (s(0, 0), s(0, 1), s(0, 2));
    let (syx, syy, syz) = (s(1, 0), s(1, 1), s(1, 2));
    let (szx, szy, szz) = (s(2, 0), s(2, 1), s(2, 2));
    let n01 = syz.clone() - szy.clone();
    let n02 = szx.clone() - sxz.clone();
    let n03 = sxy.clone() - syx.clone();
    let n12 = sxy + syx;
    let n13 = szx + sxz;
    let n23 = syz + szy;
    let n00 = sxx.clone() + syy.clone() + szz.clone();
    let n11 = sxx.clone() - syy.clone() - szz.clone();
    let n22 = syy.clone() - sxx.clone() - szz.clone();
    let n33 = szz - sxx - syy;
    let n = Tensor::cat(
        vec![
            n00,
            n01.clone(),
            n02.clone(),
            n03.clone(),
            n01,
            n11,
            n12.clone(),
            n13.clone(),
            n02,
            n12,
            n22,
            n23.clone(),
            n03,
            n13,
            n23,
            n33,
        ],
        1,
    )
    .reshape([bsz, 4, 4]);
    // the top eigenvector and the smallest eigenvalue, without gradient
    let values = n
        .clone()
        .detach()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| Error::Model(format!("reading Horn's matrix: {e:?}")))?;
    let (mut q0, mut shift) = (Vec::with_capacity(bsz * 4), Vec::with_capacity(bsz * 16));
    for m in values.chunks(16) {
        let m = Matrix4::from_iterator(m.iter().map(|&v| v as f64));
        let e = SymmetricEigen::new(m);
        let (mut top, mut low) = (0, 0);
        for i in 1..4 {
            if e.eigenvalues[i] > e.eigenvalues[top] {
                top = i;
            }
            if e.eigenvalues[i] < e.eigenvalues[low] {
                low = i;
            }
        }
        q0.extend(e.eigenvectors.column(top).iter().map(|&v| v as f32));
        let l = e.eigenvalues[low] as f32;
        for r in 0..4 {
            for c in 0..4 {
                shift.push(if r == c { l } else { 0.0 });
            }
        }
    }
    let dev = (&h.device(), h.dtype());
    let q0 = Tensor::<3>::from_data(TensorData::new(q0, [bsz, 4, 1]), dev);
    let shift = Tensor::<3>::from_data(TensorData::new(shift, [bsz, 4, 4]), dev);
    let frob = |m: Tensor<3>| {
        let f = m
            .clone()
            .powi_scalar(2)
            .sum_dim(2)
            .sum_dim(1)
            .sqrt()
            .clamp_min(1e-20);
        m / f
    };
    let mut p = frob(n - shift);
    for _ in 0..6 {
        p = frob(p.clone().matmul(p));
    }
    let q = p.matmul(q0); // [B, 4, 1]
    let q = (q.clone() / q.powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-20)).reshape([bsz, 4]);
    let (qw, qx, qy, qz) = (col(&q, 0), col(&q, 1), col(&q, 2), col(&q, 3));
    let two = |x: Tensor<2>| x.mul_scalar(2.0);
    let one_minus = |x: Tensor<2>| x.mul_scalar(-2.0).add_scalar(1.0);
    let sq = |x: &Tensor<2>| x.clone() * x.clone();
    let r = Tensor::cat(
        vec![
            one_minus(sq(&qy) + sq(&qz)),
            two(qx.clone() * qy.clone() - qw.clone() * qz.clone()),
            two(qx.clone() * qz.clone() + qw.clone() * qy.clone()),
            two(qx.clone() * qy.clone() + qw.clone() * qz.clone()),
            one_minus(sq(&qx) + sq(&qz)),
            two(qy.clone() * qz.clone() - qw.clone() * qx.clone()),
            two(qx.clone() * qz.clone() - qw.clone() * qy.clone()),
            two(qy.clone() * qz.clone() + qw.clone() * qx.clone()),
            one_minus(sq(&qx) + sq(&qy)),
        ],
        1,
    )
    .reshape([bsz, 3, 3]);
    let t = cb.swap_dims(1, 2) - r.clone().matmul(ca.swap_dims(1, 2)); // [B, 3, 1]
    Ok((r, t))
}

/// Applies per-batch (R, t) to points [B, N, 3].
pub fn transform(points: Tensor<3>, r: Tensor<3>, t: Tensor<3>) -> Tensor<3> {
    points.matmul(r.swap_dims(1, 2)) + t.swap_dims(1, 2)
}

/// What one batch of pairs gives the losses.
pub struct PairBatch {
    /// Anchor keypoints a [B, N, 3] and positive keypoints b [B, M, 3].
    pub a: Tensor<3>,
    pub b: Tensor<3>,
    /// T_gt a [B, N, 3].
    pub a_gt: Tensor<3>,
    /// The weights of the plan the pose is solved from [B, N, M]: what
    /// inference has too (ones for LCDNet's uniform, (1 − P_G)(1 − P_G)
    /// otherwise), so the pose loss never sees the ground truth.
    pub w_pose: Tensor<3>,
    /// W of the correspondence loss [B, N, M]: for NFC also exp(−D_ij) and
    /// the overlap mask, both from the ground-truth pose.
    pub w_aux: Tensor<3>,
    /// Rows the correspondence loss counts [B, N, 1] (0 or 1).
    pub rows: Tensor<3>,
}

/// Pose and correspondence losses from the plans C [B, N, M].
pub fn registration_losses(plan: Tensor<3>, batch: &PairBatch) -> Result<(Tensor<1>, Tensor<1>)> {
    // each keypoint's match under weights w, and its weight Σ_j C′_ij
    let matches = |w: &Tensor<3>| {
        let cw = plan.clone() * w.clone();
        let mass = cw.clone().sum_dim(2); // [B, N, 1]
        (
            cw.matmul(batch.b.clone()) / mass.clone().clamp_min(1e-12),
            mass,
        )
    };
    let (matched, mass) = matches(&batch.w_pose);
    let (r, t) = differentiable_kabsch(batch.a.clone(), matched, mass)?;
    let moved = transform(batch.a.clone(), r, t);
    let pose = (moved - batch.a_gt.clone()).abs().sum_dim(2).mean();
    let (matched, _) = matches(&batch.w_aux);
    let err = (matched - batch.a_gt.clone())
        .powi_scalar(2)
        .sum_dim(2)
        .add_scalar(1e-12)
        .sqrt();
    let counted = batch.rows.clone().sum().clamp_min(1.0);
    let aux = (err * batch.rows.clone()).sum() / counted;
    Ok((pose, aux))
}

/// Triplet loss with the hardest negative: `anchors` and `positives`
/// [B, G] unit rows; `negative` [B, 2B] says which of (positives ‖
/// anchors) may be anchor b's negative (1) or not (0).
pub fn triplet_loss(anchors: Tensor<2>, positives: Tensor<2>, negative: Tensor<2>) -> Tensor<1> {
    let dist = |x: Tensor<2>, y: Tensor<2>| {
        // unit rows: ‖x − y‖ = √(2 − 2 x·y)
        x.matmul(y.swap_dims(0, 1))
            .mul_scalar(-2.0)
            .add_scalar(2.0)
            .clamp_min(1e-8)
            .sqrt()
    };
    let pool = Tensor::cat(vec![positives.clone(), anchors.clone()], 0);
    let d_ap = (anchors.clone() - positives)
        .powi_scalar(2)
        .sum_dim(1)
        .add_scalar(1e-8)
        .sqrt(); // [B, 1]
    let d_all = dist(anchors, pool); // [B, 2B]
    // rule out what may not be a negative by pushing it past any distance
    let d_an = (d_all + (negative.clone().neg().add_scalar(1.0)).mul_scalar(10.0)).min_dim(1);
    let has = negative.max_dim(1); // [B, 1]
    let l = relu(d_ap - d_an + MARGIN) * has.clone();
    l.sum() / has.sum().clamp_min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn t3(v: Vec<f32>, shape: [usize; 3], d: &Device) -> Tensor<3> {
        Tensor::from_data(TensorData::new(v, shape), d)
    }

    /// The closed form recovers a known rotation, and its gradient is finite.
    #[test]
    fn kabsch_recovers_a_rotation_and_differentiates() {
        let dev = Device::flex().autodiff();
        let pose = crate::pose::Pose::from_parts(
            nalgebra::Vector3::new(1.0, -2.0, 0.5),
            nalgebra::UnitQuaternion::from_euler_angles(0.05, -0.03, 2.0),
        );
        let a: Vec<[f32; 3]> = (0..40)
            .map(|i| {
                let f = i as f32;
                [
                    (f * 1.3).sin() * 5.0,
                    (f * 0.7).cos() * 4.0,
                    (f * 0.31).sin(),
                ]
            })
            .collect();
        let b: Vec<[f32; 3]> = a.iter().map(|&p| pose.transform_point(p)).collect();
        let flat = |p: &[[f32; 3]]| p.iter().flatten().copied().collect::<Vec<f32>>();
        let ta = t3(flat(&a), [1, 40, 3], &dev);
        let tb = t3(flat(&b), [1, 40, 3], &dev).require_grad();
        let w = t3(vec![1.0; 40], [1, 40, 1], &dev);
        let (r, t) = differentiable_kabsch(ta.clone(), tb.clone(), w).unwrap();
        let moved = transform(ta, r, t);
        let err = (moved - tb.clone()).abs().max().into_scalar::<f32>();
        assert!(err < 1e-3, "residual {err}");
        let (r2, t2) = differentiable_kabsch(
            t3(flat(&a), [1, 40, 3], &dev),
            tb.clone(),
            t3(vec![1.0; 40], [1, 40, 1], &dev),
        )
        .unwrap();
        let loss = (r2.sum() + t2.sum()).sum();
        let g = loss.backward();
        let grad = tb
            .grad(&g)
            .unwrap()
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        assert!(grad.iter().all(|v| v.is_finite()));
        // against central differences of the same scalar, in f64 on the CPU
        let scalar = |b: &[[f32; 3]]| -> f64 {
            let w = vec![1.0f32; b.len()];
            let p = crate::registration::weighted_kabsch(&a, b, &w).unwrap();
            let m = p.0.to_homogeneous();
            (0..3).map(|r| (0..4).map(|c| m[(r, c)]).sum::<f64>()).sum()
        };
        let mut b_noisy = b.clone();
        for (i, p) in b_noisy.iter_mut().enumerate() {
            p[0] += ((i * 7) % 5) as f32 * 0.05;
        }
        let tb2 = t3(flat(&b_noisy), [1, 40, 3], &dev).require_grad();
        let (r3, t3_) = differentiable_kabsch(
            t3(flat(&a), [1, 40, 3], &dev),
            tb2.clone(),
            t3(vec![1.0; 40], [1, 40, 1], &dev),
        )
        .unwrap();
        let g = (r3.sum() + t3_.sum()).sum().backward();
        let grad = tb2
            .grad(&g)
            .unwrap()
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        let mut worst = 0.0f64;
        for k in [0usize, 5, 17, 40, 77, 119] {
            let (i, c) = (k / 3, k % 3);
            let h = 1e-2f32;
            let (mut up, mut down) = (b_noisy.clone(), b_noisy.clone());
            up[i][c] += h;
            down[i][c] -= h;
            let numeric = (scalar(&up) - scalar(&down)) / (2.0 * h as f64);
            worst = worst.max((numeric - grad[k] as f64).abs());
        }
        assert!(worst < 2e-3, "gradient off by {worst}");
    }
}
