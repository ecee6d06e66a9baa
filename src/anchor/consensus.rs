//! Which closures agree, before any of them is trusted.
//!
//! A single closure says where its keyframe sits in the map. Two closures
//! agree when the odometry between their keyframes says the same as the
//! closures do, within the drift the odometry may have gathered over the
//! distance between them (the test of pairwise consistent measurement,
//! PCM). A global `map_from_session` shared by all closures would not do:
//! a session that drifted 3 % over 6 km is 180 m off at its end, so only
//! closures near each other along the drive can be compared tightly.
//!
//! The inter-session consensus is the largest set found greedily: the
//! closure that the most others support seeds it, then each closure, most
//! supported first, joins if it agrees with every member. Support is local
//! (closures of other keyframes within 150 m of driving that agree): a
//! pair a kilometre apart is allowed so much drift that agreeing says
//! little, and two candidates of one keyframe are one piece of evidence.
//! A first version counted every agreeing pair, and a drive from another
//! world gathered 11 "consistent" false closures out of 1313 (three short
//! of the default 5 after the graph); wrong closures (a look-alike
//! street, another world) rarely support each other locally.

use crate::pose::Pose;

use super::{AnchorConfig, Closure, Target};

/// The distance driven from the first keyframe to each (m).
pub fn path_lengths(odometry: &[Pose]) -> Vec<f64> {
    let mut at = 0.0;
    let mut out = Vec::with_capacity(odometry.len());
    for (k, p) in odometry.iter().enumerate() {
        if k > 0 {
            at += (p.translation() - odometry[k - 1].translation()).norm();
        }
        out.push(at);
    }
    out
}

/// The error allowed between two poses linked by `driven` metres of
/// odometry: a metre and two degrees for the registrations themselves,
/// and the drift on top (a heading error turns into a lateral error that
/// grows with the square of the distance).
fn tolerance(driven: f64, cfg: &AnchorConfig) -> (f64, f64) {
    let heading = cfg.drift * 4e-3 * driven; // rad: 1.1° per 100 m at 5 %
    (
        1.0 + cfg.drift * driven + heading * driven / 2.0,
        2.0 + heading.to_degrees(),
    )
}

/// Whether `delta` (what should be the identity) is within `tol`.
fn within(delta: &Pose, (m, deg): (f64, f64)) -> bool {
    delta.translation().norm() <= m && delta.rotation_angle_deg() <= deg
}

/// Whether two inter-session closures agree: the map-frame poses they give
/// their keyframes differ as the odometry between those keyframes does.
fn inter_agree(
    odometry: &[Pose],
    path: &[f64],
    a: &Closure,
    b: &Closure,
    cfg: &AnchorConfig,
) -> bool {
    let (Some(pa), Some(pb)) = (a.map_pose_of_from(), b.map_pose_of_from()) else {
        return false;
    };
    let by_odometry = odometry[a.from].inverse() * odometry[b.from];
    let by_closures = pa.inverse() * pb;
    let driven = (path[a.from] - path[b.from]).abs();
    within(
        &(by_odometry.inverse() * by_closures),
        tolerance(driven, cfg),
    )
}

/// How far apart along the drive two closures may be and still support
/// each other (m): farther, the drift allowed makes agreement cheap, so a
/// far pair may only not contradict.
const SUPPORT_M: f64 = 150.0;

/// Step 3: the indices of the largest set of mutually agreeing
/// inter-session closures (greedy; see the module doc). A closure's
/// support is the closures of *other* keyframes within [`SUPPORT_M`] of
/// driving that agree with it (two candidates of one keyframe are one
/// piece of evidence, and far pairs agree too easily to count); a member
/// left without support in the set is dropped. The set's size is then the
/// number of its distinct keyframes.
pub fn inter_session(
    odometry: &[Pose],
    path: &[f64],
    closures: &[Closure],
    cfg: &AnchorConfig,
) -> Vec<usize> {
    let inter: Vec<usize> = (0..closures.len())
        .filter(|&i| closures[i].is_inter())
        .collect();
    let agree = |i: usize, j: usize| inter_agree(odometry, path, &closures[i], &closures[j], cfg);
    let supports = |i: usize, j: usize| {
        closures[i].from != closures[j].from
            && (path[closures[i].from] - path[closures[j].from]).abs() <= SUPPORT_M
            && agree(i, j)
    };
    let mut degree: Vec<(usize, usize)> = inter
        .iter()
        .map(|&i| (inter.iter().filter(|&&j| supports(i, j)).count(), i))
        .collect();
    // most supported first; the more confident, then the earlier, on ties
    degree.sort_by(|a, b| {
        b.0.cmp(&a.0)
            .then(
                closures[b.1]
                    .confidence
                    .total_cmp(&closures[a.1].confidence),
            )
            .then(a.1.cmp(&b.1))
    });
    let mut kept: Vec<usize> = Vec::new();
    for &(d, i) in &degree {
        if d == 0 {
            break;
        }
        if kept.iter().all(|&k| agree(i, k)) {
            kept.push(i);
        }
    }
    // every member supported by another member
    loop {
        let before = kept.len();
        let snapshot = kept.clone();
        kept.retain(|&i| snapshot.iter().any(|&j| supports(i, j)));
        if kept.len() == before {
            break;
        }
    }
    kept.sort_unstable();
    kept
}

/// The distinct session keyframes among `closures[set]`: the evidence a
/// set of closures is.
pub fn keyframes_of(closures: &[Closure], set: &[usize]) -> usize {
    let mut from: Vec<usize> = set.iter().map(|&i| closures[i].from).collect();
    from.sort_unstable();
    from.dedup();
    from.len()
}

/// Whether two intra-session closures agree: going round the loop they
/// close together (odometry, one closure, odometry back, the other
/// closure undone) returns to the start.
fn intra_agree(
    odometry: &[Pose],
    path: &[f64],
    a: &Closure,
    b: &Closure,
    cfg: &AnchorConfig,
) -> bool {
    let (Target::Session(ta), Target::Session(tb)) = (a.target, b.target) else {
        return false;
    };
    let from = odometry[a.from].inverse() * odometry[b.from];
    let to = odometry[ta].inverse() * odometry[tb];
    let predicted = to.inverse() * a.relative * from;
    let driven = (path[a.from] - path[b.from]).abs() + (path[ta] - path[tb]).abs();
    within(&(predicted.inverse() * b.relative), tolerance(driven, cfg))
}

/// The intra-session closures that at least two others nearby (within
/// 200 m of driving at both ends) agree with: a revisit closes a run of
/// consecutive loops, a look-alike closes one.
pub fn intra_session(
    odometry: &[Pose],
    path: &[f64],
    closures: &[Closure],
    cfg: &AnchorConfig,
) -> Vec<usize> {
    let intra: Vec<usize> = (0..closures.len())
        .filter(|&i| !closures[i].is_inter())
        .collect();
    let near = |a: &Closure, b: &Closure| match (a.target, b.target) {
        (Target::Session(ta), Target::Session(tb)) => {
            (path[a.from] - path[b.from]).abs() < 200.0 && (path[ta] - path[tb]).abs() < 200.0
        }
        _ => false,
    };
    intra
        .iter()
        .copied()
        .filter(|&i| {
            let c = &closures[i];
            intra
                .iter()
                .filter(|&&j| {
                    j != i
                        && near(c, &closures[j])
                        && intra_agree(odometry, path, c, &closures[j], cfg)
                })
                .take(2)
                .count()
                >= 2
        })
        .collect()
}

/// The graph's starting poses: each keyframe's odometry pose moved by the
/// nearest (along the session) agreeing inter-session closure's
/// `map_from_session`, which is right locally however far the odometry
/// has drifted elsewhere. With no map (`empty_map`), the odometry itself
/// moved so that the first keyframe is the map frame.
pub fn initial_poses(
    odometry: &[Pose],
    closures: &[Closure],
    inter: &[usize],
    empty_map: bool,
) -> Vec<Pose> {
    let anchors: Vec<(usize, Pose)> = inter
        .iter()
        .filter_map(|&i| {
            let c = &closures[i];
            Some((c.from, c.map_pose_of_from()? * odometry[c.from].inverse()))
        })
        .collect();
    if empty_map || anchors.is_empty() {
        let to_first = odometry[0].inverse();
        return odometry.iter().map(|p| to_first * *p).collect();
    }
    odometry
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let nearest = anchors
                .iter()
                .min_by_key(|(from, _)| from.abs_diff(k))
                .map_or(Pose::identity(), |a| a.1);
            nearest * *p
        })
        .collect()
}

/// The rigid transform that best moves `odometry`'s positions onto
/// `poses`' (least squares, Kabsch): the session frame in the map frame,
/// as one transform, for what a user reads.
pub fn rigid_fit(odometry: &[Pose], poses: &[Pose]) -> Pose {
    // centred on the odometry's mean: f32 Kabsch on kilometres loses the
    // centimetres otherwise
    let n = odometry.len().max(1) as f64;
    let (co, cp) = odometry.iter().zip(poses).fold(
        (nalgebra::Vector3::zeros(), nalgebra::Vector3::zeros()),
        |(a, b), (o, p)| (a + o.translation() / n, b + p.translation() / n),
    );
    let a: Vec<[f32; 3]> = odometry
        .iter()
        .map(|p| (p.translation() - co).map(|x| x as f32).into())
        .collect();
    let b: Vec<[f32; 3]> = poses
        .iter()
        .map(|p| (p.translation() - cp).map(|x| x as f32).into())
        .collect();
    let w = vec![1.0f32; a.len()];
    let centred = match crate::registration::weighted_kabsch(&a, &b, &w) {
        // too few or collinear positions: the first keyframe says it
        Some(r) if odometry.len() >= 3 => r,
        _ => return poses[0] * odometry[0].inverse(),
    };
    let shift =
        |v: nalgebra::Vector3<f64>| Pose::from_parts(v, nalgebra::UnitQuaternion::identity());
    shift(cp) * centred * shift(-co)
}
