//! Anchoring: a session uploaded in its own drifting odometry frame, put
//! into the map frame by loop closures and a pose graph.
//!
//! A mapping drive's poses are its own dead reckoning: they start at the
//! identity and drift 0.5–3 % of the distance. The server already has what
//! LCDNet was built for, a place index that finds revisits at any heading
//! and a registration that verifies them, so it closes the loops itself:
//!
//! 1. **check** ([`check_increments`]): an increment that jumps further
//!    than a car drives between keyframes is a broken pose file, refused
//!    before anything is computed;
//! 2. **closures** (`service::anchor`, [`closures`]): each keyframe's
//!    candidates, from the map's anchored keyframes (inter-session) and
//!    from the session's own keyframes far from it in time (intra-session),
//!    each verified by ICP from the global descriptor's coarse pose
//!    ([`crate::relocalize::Relocalizer::refine_from`]), and by the full
//!    relocalizer where ICP alone is not confident;
//! 3. **consensus** ([`consensus`]): the inter-session closures that agree
//!    with each other once the odometry between them is allowed its drift,
//!    the largest such set first; fewer than `min_closures` leave the
//!    session unanchored. Intra-session closures must agree with a
//!    neighbour the same way;
//! 4. **pose graph** ([`graph`], on `factrs`): the keyframe poses, between
//!    factors from the odometry, unary factors from closures to the fixed
//!    map, between factors from the session's own loops, every closure
//!    under graduated non-convexity, so that a wrong one cannot bend the
//!    map;
//! 5. **result** ([`solve`]): each closure kept or not by its residual
//!    against the optimized poses, and `map_from_session`, the rigid fit of
//!    the odometry onto them.
//!
//! [`solve`] is steps 3–5 and reads in that order; the service runs 1 and
//! 2, because they need its index and its store.

pub mod closures;
pub mod consensus;
pub mod graph;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::pose::Pose;
pub use closures::{Closure, Target};

/// Every knob of anchoring (`[anchor]` in the server's configuration).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AnchorConfig {
    /// Session keyframes with mutually consistent closures to the map
    /// needed to anchor (two candidates of one keyframe count once).
    pub min_closures: usize,
    /// The longest step between two keyframes a session may have (m):
    /// more is a broken pose file, and the session is refused at
    /// completion.
    pub max_step_m: f64,
    /// The largest turn between two keyframes a session may have
    /// (degrees), refused the same way.
    pub max_step_deg: f64,
    /// A verified closure's least confidence (ICP's, in [0, 1]). Low on
    /// purpose: across sensors ICP's inlier share is small even when the
    /// pose is right (an OS1-128 scan on HDL-64 keyframes: 0.07–0.36, the
    /// pose within 5 cm), and the consensus, not the confidence, is what
    /// turns wrong closures away.
    pub min_confidence: f64,
    /// Intra-session candidates lie at least this far apart in time (s).
    pub intra_gap_s: f64,
    /// Map candidates verified a keyframe (the best by the descriptor).
    pub candidates: usize,
    /// The drift the consensus allows the odometry between two closures,
    /// as a share of the distance driven between them.
    pub drift: f64,
}

impl Default for AnchorConfig {
    fn default() -> Self {
        AnchorConfig {
            min_closures: 5,
            max_step_m: 20.0,
            max_step_deg: 45.0,
            min_confidence: 0.1,
            intra_gap_s: 30.0,
            candidates: 2,
            drift: 0.05,
        }
    }
}

/// Steps 1: the first increment that jumps too far, named by its
/// keyframe's place in the session (0-based), as an error.
pub fn check_increments(odometry: &[Pose], cfg: &AnchorConfig) -> Result<()> {
    for (k, w) in odometry.windows(2).enumerate() {
        let step = w[0].inverse() * w[1];
        let (m, deg) = (step.translation().norm(), step.rotation_angle_deg());
        if m > cfg.max_step_m || deg > cfg.max_step_deg {
            return Err(Error::InvalidArgument(format!(
                "keyframe {} of the session jumps {m:.1} m and {deg:.1}° from the one before; \
                 an odometry session's increments may be at most {} m and {}° \
                 (anchor.max_step_m, anchor.max_step_deg)",
                k + 1,
                cfg.max_step_m,
                cfg.max_step_deg
            )));
        }
    }
    Ok(())
}

/// How a session came out of [`solve`].
#[derive(Debug, Clone)]
pub enum Outcome {
    /// The optimized map-frame pose of every keyframe, in session order,
    /// and the session frame in the map frame (the rigid fit of the
    /// odometry onto them).
    Anchored {
        poses: Vec<Pose>,
        map_from_session: Pose,
    },
    Unanchored {
        reason: String,
    },
}

/// [`solve`]'s answer: the outcome, and every closure with whether it was
/// kept.
#[derive(Debug, Clone)]
pub struct Solved {
    pub outcome: Outcome,
    pub closures: Vec<(Closure, bool)>,
}

/// Steps 3–5 for one session: its odometry poses in upload order, the
/// verified closures, and whether the map holds nothing anchored yet (the
/// session then anchors to itself: the map frame becomes its first
/// keyframe's frame).
pub fn solve(
    odometry: &[Pose],
    closures: Vec<Closure>,
    empty_map: bool,
    cfg: &AnchorConfig,
) -> Result<Solved> {
    let unanchored = |reason: String, closures: Vec<Closure>| Solved {
        outcome: Outcome::Unanchored { reason },
        closures: closures.into_iter().map(|c| (c, false)).collect(),
    };
    if odometry.len() < 2 {
        return Ok(unanchored(
            format!(
                "a session of {} keyframe(s) has no odometry to anchor",
                odometry.len()
            ),
            closures,
        ));
    }
    let path = consensus::path_lengths(odometry);
    // 3: the closures that agree
    let inter = consensus::inter_session(odometry, &path, &closures, cfg);
    let evidence = consensus::keyframes_of(&closures, &inter);
    if !empty_map && evidence < cfg.min_closures {
        let found = closures.iter().filter(|c| c.is_inter()).count();
        return Ok(unanchored(
            format!(
                "{evidence} keyframes with mutually consistent loop closures to the map \
                 ({found} closures verified), fewer than the {} needed \
                 (anchor.min_closures): the session may not overlap the map, or overlap \
                 it too little; upload more of the drive or anchor it again once the map \
                 has grown",
                cfg.min_closures
            ),
            closures,
        ));
    }
    let intra = consensus::intra_session(odometry, &path, &closures, cfg);
    // 4: the graph, started from each keyframe's nearest agreeing closure
    let initial = consensus::initial_poses(odometry, &closures, &inter, empty_map);
    let factors = graph::Factors {
        odometry,
        inter: inter
            .iter()
            .filter_map(|&i| Some((closures[i].from, closures[i].map_pose_of_from()?)))
            .collect(),
        intra: intra
            .iter()
            .filter_map(|&i| match closures[i].target {
                Target::Session(to) => Some((closures[i].from, to, closures[i].relative)),
                Target::Map { .. } => None,
            })
            .collect(),
        gauge: empty_map.then(|| initial[0]),
    };
    let poses = graph::optimize(&factors, &initial)?;
    // 5: which closures the result agrees with
    let kept: Vec<bool> = closures
        .iter()
        .enumerate()
        .map(|(i, c)| {
            (inter.contains(&i) || intra.contains(&i)) && closures::agrees(c, &poses, 1.0, 3.0)
        })
        .collect();
    let kept_inter: Vec<usize> = (0..closures.len())
        .filter(|&i| kept[i] && closures[i].is_inter())
        .collect();
    let kept_evidence = consensus::keyframes_of(&closures, &kept_inter);
    if !empty_map && kept_evidence < cfg.min_closures {
        return Ok(unanchored(
            format!(
                "the pose graph kept closures to the map at {kept_evidence} of the {evidence} \
                 consistent keyframes, fewer than the {} needed (anchor.min_closures)",
                cfg.min_closures
            ),
            closures,
        ));
    }
    let map_from_session = consensus::rigid_fit(odometry, &poses);
    Ok(Solved {
        outcome: Outcome::Anchored {
            poses,
            map_from_session,
        },
        closures: closures.into_iter().zip(kept).collect(),
    })
}

#[cfg(test)]
mod tests;
