//! The solver on synthetic drives: a known truth, drifted odometry, and
//! closures made from the truth, one of them wrong.

use nalgebra::{UnitQuaternion, Vector3};

use super::*;
use crate::sim::drift::dead_reckoning;

/// A 600 m drive round a block (four 150 m sides), a keyframe every 5 m.
fn block() -> Vec<Pose> {
    let mut out = Vec::new();
    let mut at = Pose::identity();
    for k in 0..120 {
        out.push(at);
        let turn = if k % 30 == 29 {
            std::f64::consts::FRAC_PI_2
        } else {
            0.0
        };
        at = at
            * Pose::from_parts(
                Vector3::new(5.0, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, turn),
            );
    }
    out
}

/// The map frame: the truth moved somewhere else, as a second session of
/// a place would be.
fn in_map(truth: &[Pose]) -> (Pose, Vec<Pose>) {
    let map_from_truth = Pose::from_parts(
        Vector3::new(120.0, -40.0, 2.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7),
    );
    (
        map_from_truth,
        truth.iter().map(|p| map_from_truth * *p).collect(),
    )
}

fn inter(from: usize, truth_map: &[Pose], offset: Pose) -> Closure {
    // the map keyframe sits `offset` from the session keyframe
    let target = truth_map[from] * offset;
    Closure {
        from,
        target: Target::Map {
            keyframe: 1000 + from as u64,
            pose: target,
        },
        relative: offset.inverse(),
        confidence: 0.9,
    }
}

fn ate(a: &[Pose], b: &[Pose]) -> f64 {
    let sq: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (p.translation() - q.translation()).norm_squared())
        .sum();
    (sq / a.len() as f64).sqrt()
}

#[test]
fn closures_to_the_map_undo_the_drift_and_a_wrong_one_is_not_kept() {
    let truth = block();
    let odometry = dead_reckoning(&truth, 3.0, 1);
    let (_, truth_map) = in_map(&truth);
    let raw = ate(&odometry, &truth_map);
    let offset = Pose::from_parts(
        Vector3::new(1.5, -0.8, 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3),
    );
    let mut closures: Vec<Closure> = (0..truth.len())
        .step_by(3)
        .map(|k| inter(k, &truth_map, offset))
        .collect();
    // a look-alike street 60 m away
    let mut wrong = inter(50, &truth_map, offset);
    if let Target::Map { pose, .. } = &mut wrong.target {
        *pose = Pose::from_parts(Vector3::new(60.0, 0.0, 0.0), UnitQuaternion::identity()) * *pose;
    }
    closures.push(wrong);
    let solved = solve(&odometry, closures, false, &AnchorConfig::default()).unwrap();
    let Outcome::Anchored { poses, .. } = &solved.outcome else {
        panic!("{:?}", solved.outcome);
    };
    let after = ate(poses, &truth_map);
    assert!(raw > 5.0, "the drift should be metres: {raw}");
    assert!(after < 0.05, "ATE {after} m after, {raw} m before");
    let (kept_wrong, kept_right): (Vec<_>, Vec<_>) = solved
        .closures
        .iter()
        .partition(|(c, _)| c.from == 50 && closures_far(c, &truth_map));
    assert!(kept_wrong.iter().all(|(_, k)| !k));
    assert!(kept_right.iter().all(|(_, k)| *k));
}

fn closures_far(c: &Closure, truth_map: &[Pose]) -> bool {
    c.map_pose_of_from()
        .is_some_and(|p| (p.translation() - truth_map[c.from].translation()).norm() > 2.0)
}

#[test]
fn too_few_closures_leave_the_session_unanchored() {
    let truth = block();
    let odometry = dead_reckoning(&truth, 1.0, 2);
    let (_, truth_map) = in_map(&truth);
    let offset = Pose::identity();
    let closures: Vec<Closure> = [10, 40, 70, 100]
        .iter()
        .map(|&k| inter(k, &truth_map, offset))
        .collect();
    let solved = solve(&odometry, closures, false, &AnchorConfig::default()).unwrap();
    match solved.outcome {
        Outcome::Unanchored { reason } => assert!(reason.contains("fewer than the 5"), "{reason}"),
        o => panic!("{o:?}"),
    }
    assert!(solved.closures.iter().all(|(_, k)| !k));
}

#[test]
fn a_first_session_anchors_to_itself_and_closes_its_own_loop() {
    let truth = block();
    // the drive goes round the block twice: the second lap revisits
    let mut twice = truth.clone();
    let lap = *truth.last().unwrap()
        * Pose::from_parts(
            Vector3::new(5.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
    twice.extend(truth.iter().map(|p| lap * *p));
    let odometry = dead_reckoning(&twice, 2.0, 3);
    let n = truth.len();
    let closures: Vec<Closure> = (0..n)
        .step_by(2)
        .map(|k| Closure {
            from: n + k,
            target: Target::Session(k),
            relative: twice[k].inverse() * twice[n + k],
            confidence: 0.9,
        })
        .collect();
    let solved = solve(&odometry, closures, true, &AnchorConfig::default()).unwrap();
    let Outcome::Anchored { poses, .. } = &solved.outcome else {
        panic!("{:?}", solved.outcome);
    };
    // the truth in the frame of its first keyframe
    let expect: Vec<Pose> = twice.iter().map(|p| twice[0].inverse() * *p).collect();
    let (before, after) = (ate(&odometry, &expect), ate(poses, &expect));
    assert!(after < before / 5.0, "{before} → {after}");
    assert!(solved.closures.iter().all(|(_, k)| *k));
}

#[test]
fn an_increment_that_jumps_is_named() {
    let mut odometry = block();
    odometry[7] = Pose::from_parts(Vector3::new(500.0, 0.0, 0.0), UnitQuaternion::identity());
    let err = check_increments(&odometry, &AnchorConfig::default()).unwrap_err();
    assert!(err.to_string().contains("keyframe 7"), "{err}");
    assert!(check_increments(&block()[..29], &AnchorConfig::default()).is_ok());
}

#[test]
fn closures_to_random_places_do_not_anchor() {
    // a drive that is not in the map: every verified closure puts its
    // keyframe somewhere random on a 1 km campus, at a random heading
    let truth = block();
    let odometry = dead_reckoning(&truth, 1.0, 4);
    let mut rng = crate::rng::Rng::new(9);
    let closures: Vec<Closure> = (0..truth.len())
        .flat_map(|k| [k, k])
        .map(|k| Closure {
            from: k,
            target: Target::Map {
                keyframe: 5000 + k as u64,
                pose: Pose::from_parts(
                    Vector3::new(
                        rng.range(0.0, 1000.0) as f64,
                        rng.range(0.0, 1000.0) as f64,
                        0.0,
                    ),
                    UnitQuaternion::from_euler_angles(
                        0.0,
                        0.0,
                        rng.range(-std::f32::consts::PI, std::f32::consts::PI) as f64,
                    ),
                ),
            },
            relative: Pose::identity(),
            confidence: 0.3,
        })
        .collect();
    let solved = solve(&odometry, closures, false, &AnchorConfig::default()).unwrap();
    assert!(
        matches!(solved.outcome, Outcome::Unanchored { .. }),
        "{:?}",
        solved.outcome
    );
    assert!(solved.closures.iter().all(|(_, k)| !k));
}
