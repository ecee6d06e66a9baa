//! A ROS transform tree (`/tf` plus `/tf_static`): frames joined by
//! edges, each a time series of poses or one static pose, walked from one
//! frame to another through their common ancestor.

use std::collections::HashMap;

use crate::io::ros::StampedPose;
use crate::pose::{Pose, PoseAt, Trajectory};

/// A transform tree (`/tf` plus `/tf_static`): each child frame has one
/// parent, and each edge a time series of poses (or one static pose).
#[derive(Debug, Default)]
pub(super) struct TfTree {
    edges: HashMap<String, Edge>,
}

#[derive(Debug)]
struct Edge {
    parent: String,
    track: Trajectory,
    fixed: Option<Pose>,
}

impl TfTree {
    pub(super) fn add(&mut self, t: &StampedPose, fixed: bool) {
        let e = self
            .edges
            .entry(t.child_frame_id.clone())
            .or_insert_with(|| Edge {
                parent: t.header.frame_id.clone(),
                track: Trajectory {
                    poses: Vec::new(),
                    times: Some(Vec::new()),
                },
                fixed: None,
            });
        if fixed {
            e.fixed = Some(t.pose);
        } else if let Some(times) = e.track.times.as_mut() {
            times.push(t.header.seconds());
            e.track.poses.push(t.pose);
        }
    }

    pub(super) fn sort(&mut self) {
        for e in self.edges.values_mut() {
            e.track = std::mem::take(&mut e.track).sorted_by_time();
        }
    }

    /// `frame`, its parent, its parent's parent, … up to its root.
    fn ancestors(&self, frame: &str) -> Vec<String> {
        let mut out = vec![frame.to_string()];
        while let Some(e) = self.edges.get(out.last().map_or("", |s| s.as_str())) {
            if out.contains(&e.parent) || out.len() > self.edges.len() {
                break; // a cycle: not a tree; the lookup fails below
            }
            out.push(e.parent.clone());
        }
        out
    }

    /// The pose of `child` in `parent`'s frame at time `t`.
    pub(super) fn lookup(&self, parent: &str, child: &str, t: f64, max_gap: f64) -> Option<PoseAt> {
        let up_child = self.ancestors(child);
        let up_parent = self.ancestors(parent);
        let common = up_child.iter().find(|f| up_parent.contains(f))?;
        let chain = |from: &[String]| -> PoseAt {
            // the pose of from[0] in `common`'s frame
            let mut pose = Pose::identity();
            for f in from.iter().take_while(|f| *f != common) {
                let Some(e) = self.edges.get(f) else {
                    return PoseAt::Outside;
                };
                let step = match e.fixed {
                    Some(p) => p,
                    None => match e.track.at_time(t, max_gap) {
                        PoseAt::Found(p) => p,
                        other => return other,
                    },
                };
                pose = step * pose;
            }
            PoseAt::Found(pose)
        };
        Some(match (chain(&up_parent), chain(&up_child)) {
            (PoseAt::Found(p), PoseAt::Found(c)) => PoseAt::Found(p.inverse() * c),
            (PoseAt::Found(_), other) | (other, _) => other,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn edge(parent: &str, child: &str, t: f64, x: f64, yaw: f64) -> StampedPose {
        StampedPose {
            header: crate::io::ros::Header {
                stamp_ns: (t * 1e9) as i64,
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            pose: Pose::from_parts(
                Vector3::new(x, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            ),
        }
    }

    #[test]
    fn tf_chains_compose_through_a_common_ancestor() {
        let mut tree = TfTree::default();
        // map → odom (static), odom → base (moving), base → lidar (static)
        tree.add(
            &edge("map", "odom", 0.0, 10.0, std::f64::consts::FRAC_PI_2),
            true,
        );
        tree.add(&edge("odom", "base", 1.0, 0.0, 0.0), false);
        tree.add(&edge("odom", "base", 2.0, 2.0, 0.0), false);
        tree.add(&edge("base", "lidar", 0.0, 0.5, 0.0), true);
        tree.sort();
        let PoseAt::Found(p) = tree.lookup("map", "lidar", 1.5, 1.0).unwrap() else {
            panic!()
        };
        // odom is map turned 90°: base at odom x = 1 and lidar 0.5 ahead of it
        assert!(
            (p.translation() - Vector3::new(10.0, 1.5, 0.0)).norm() < 1e-9,
            "{p:?}"
        );
        // and the other way round
        let PoseAt::Found(q) = tree.lookup("lidar", "map", 1.5, 1.0).unwrap() else {
            panic!()
        };
        assert!(((q * p).translation()).norm() < 1e-9);
        assert_eq!(tree.lookup("map", "lidar", 3.0, 1.0), Some(PoseAt::Outside));
        assert_eq!(tree.lookup("map", "nowhere", 1.5, 1.0), None);
    }
}
