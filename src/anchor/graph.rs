//! Step 4: the pose graph, on `factrs` (SE(3) variables, Levenberg–
//! Marquardt, graduated non-convexity).
//!
//! - Variables: the session's keyframe poses in the map frame.
//! - Between factors from the odometry increments, their noise growing
//!   with the distance of each (drift is per metre).
//! - A unary factor per inter-session closure: the map keyframe is fixed,
//!   so the closure says where its session keyframe is.
//! - A between factor per intra-session closure.
//! - For the first session of a map, a prior holding its first keyframe
//!   at the map frame's origin (the graph has no other anchor).
//!
//! Every closure is under graduated non-convexity with a Geman–McClure
//! kernel (Yang et al. 2020): it starts convex, so a rough start does not
//! trap it, and ends redescending, so a wrong closure that slipped through
//! the consensus weighs nothing. factrs treats between factors of
//! consecutive keys, the odometry, as known inliers. A hand-written
//! Gauss–Newton was the alternative, and would have had neither.

use factrs::core::{BetweenResidual, GaussianNoise, Graph, PriorResidual, SE3, SO3, Values};
use factrs::optimizers::{GncGemanMcClure, GncParams, GraduatedNonConvexity, OptError};
use factrs::traits::Optimizer;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::error::{Error, Result};
use crate::pose::Pose;

use factrs::assign_symbols;

assign_symbols!(X: SE3);

/// A closure's noise: what ICP between two scans of one place is good to
/// (sigmas, radians and metres).
const CLOSURE_SIGMA: (f64, f64) = (0.005, 0.05);

/// What the graph is made of.
pub struct Factors<'a> {
    /// The uploaded poses, whose increments are the between factors.
    pub odometry: &'a [Pose],
    /// (keyframe, its map-frame pose by an inter-session closure).
    pub inter: Vec<(usize, Pose)>,
    /// (from, to, from's frame → to's frame).
    pub intra: Vec<(usize, usize, Pose)>,
    /// Hold this keyframe 0 pose (a map's first session).
    pub gauge: Option<Pose>,
}

fn to_se3(p: &Pose) -> SE3 {
    let q = p.0.rotation.quaternion();
    let t = p.translation();
    SE3::from_rot_trans(
        SO3::from_xyzw(q.i, q.j, q.k, q.w),
        factrs::linalg::Vector3::new(t.x, t.y, t.z),
    )
}

fn from_se3(p: &SE3) -> Pose {
    let r = p.rot();
    let t = p.xyz();
    Pose::from_parts(
        Vector3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(r.w(), r.x(), r.y(), r.z())),
    )
}

/// The odometry increment's noise (rotation, translation sigmas) for an
/// increment of `metres`: 2 cm and 0.1° at rest, 3 % and 0.01 °/m more
/// per metre.
fn odometry_noise(metres: f64) -> GaussianNoise<6> {
    GaussianNoise::from_split_sigma(0.002 + 2e-4 * metres, 0.02 + 0.03 * metres)
}

/// Optimizes the graph from `initial`: the map-frame poses, in order.
pub fn optimize(f: &Factors<'_>, initial: &[Pose]) -> Result<Vec<Pose>> {
    let n = f.odometry.len();
    if initial.len() != n {
        return Err(Error::Internal(format!(
            "a pose graph of {n} keyframes started from {} poses",
            initial.len()
        )));
    }
    let key = |k: usize| X(k as u32);
    let mut graph = Graph::new();
    for k in 1..n {
        let step = f.odometry[k - 1].inverse() * f.odometry[k];
        graph.add_factor(factrs::fac![
            BetweenResidual::new(to_se3(&step)),
            (key(k - 1), key(k)),
            odometry_noise(step.translation().norm())
        ]);
    }
    let closure = || GaussianNoise::<6>::from_split_sigma(CLOSURE_SIGMA.0, CLOSURE_SIGMA.1);
    for (k, pose) in &f.inter {
        graph.add_factor(factrs::fac![
            PriorResidual::new(to_se3(pose)),
            key(*k),
            closure()
        ]);
    }
    for (from, to, relative) in &f.intra {
        // to ∘ relative = from
        graph.add_factor(factrs::fac![
            BetweenResidual::new(to_se3(relative)),
            (key(*to), key(*from)),
            closure()
        ]);
    }
    if let Some(origin) = &f.gauge {
        graph.add_factor(factrs::fac![
            PriorResidual::new(to_se3(origin)),
            key(0),
            GaussianNoise::<6>::from_split_sigma(1e-4, 1e-3)
        ]);
    }
    let mut values = Values::new();
    for (k, p) in initial.iter().enumerate() {
        values.insert(key(k), to_se3(p));
    }
    let mut params: GncParams = GncParams::default();
    params.base.max_iterations = 60;
    params.inner.base.max_iterations = 8;
    params.inner.base.error_tol_relative = 1e-5;
    params.inner.base.error_tol_absolute = 1e-6;
    let mut opt: GraduatedNonConvexity<GncGemanMcClure> = GraduatedNonConvexity::new(params, graph);
    let solved = match opt.optimize(values) {
        Ok(v) | Err(OptError::MaxIterations(v)) => v,
        Err(e) => {
            return Err(Error::Internal(format!(
                "the pose graph of {n} keyframes did not solve: {e:?}"
            )));
        }
    };
    (0..n)
        .map(|k| {
            solved
                .get(key(k))
                .map(from_se3)
                .ok_or_else(|| Error::Internal(format!("the pose graph lost keyframe {k}")))
        })
        .collect()
}
