//! Poses and trajectories: SE(3) on nalgebra, KITTI and TUM files, and the
//! camera-to-LiDAR conversion KITTI needs.
//!
//! KITTI ground truth is the pose of the left camera (cam0) in cam0's frame
//! of frame 0. Everything placemap does happens in the LiDAR frame, so the
//! conversion `inv(Tr) · P · Tr` (Tr: velodyne → cam0) is applied once, where
//! poses enter.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

/// How far a 3×3 block may be from a rotation and still be taken as one
/// (KITTI's printed poses are within 1e-6).
const MAX_ROTATION_ERROR: f64 = 1e-3;

/// max |RᵀR − I| over the entries, or ∞ when det R ≤ 0.
fn rotation_error(r: &Matrix3<f64>) -> f64 {
    // NaN and ≤ 0 alike
    if r.determinant().partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return f64::INFINITY;
    }
    (r.transpose() * r - Matrix3::identity()).amax()
}

/// Orthonormal columns from R's by Gram–Schmidt, right-handed; the
/// identity when R is degenerate. Closed form: it cannot loop.
fn gram_schmidt(r: &Matrix3<f64>) -> Rotation3<f64> {
    // scaled first, so that squaring huge entries cannot overflow
    let big = r.amax();
    if !big.is_finite() || big <= 0.0 {
        return Rotation3::identity();
    }
    let r = r / big;
    let x = r.column(0).into_owned();
    let y = r.column(1).into_owned();
    let Some(x) = x.try_normalize(1e-12) else {
        return Rotation3::identity();
    };
    let Some(y) = (y - x * x.dot(&y)).try_normalize(1e-12) else {
        return Rotation3::identity();
    };
    let z = x.cross(&y);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
}

/// A rigid transform, mapping points of a local frame into a parent frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose(pub Isometry3<f64>);

impl Default for Pose {
    fn default() -> Self {
        Pose::identity()
    }
}

impl std::ops::Mul for Pose {
    type Output = Pose;
    fn mul(self, rhs: Pose) -> Pose {
        Pose(self.0 * rhs.0)
    }
}

impl Pose {
    pub fn identity() -> Pose {
        Pose(Isometry3::identity())
    }

    /// From a (nearly) rigid 4×4 matrix. The rotation block is projected onto
    /// SO(3), because KITTI's printed matrices are orthonormal only to 1e-6.
    /// A block far from a rotation is orthonormalised by Gram–Schmidt
    /// instead: nalgebra's projection loops forever on some (a zero block,
    /// huge entries; found by the `grpc_requests` fuzz target). Request
    /// paths refuse such blocks first ([`Pose::try_from_kitti`]).
    pub fn from_matrix(m: &Matrix4<f64>) -> Pose {
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let rot = if rotation_error(&r) <= MAX_ROTATION_ERROR {
            Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity())
        } else {
            gram_schmidt(&r)
        };
        let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        Pose(Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_rotation_matrix(&rot),
        ))
    }

    /// From KITTI's 12 numbers: row-major 3×4 `[R | t]`.
    pub fn from_kitti(v: &[f64; 12]) -> Pose {
        Pose::from_matrix(&kitti_matrix(v))
    }

    /// A pose from KITTI's 12 numbers (r11 r12 r13 t1 … r33 t3), checked
    /// as [`Pose::try_from_kitti`] checks them: the one reader of a pose
    /// that REST, gRPC and the CLI's flags all use. `what` names the pose
    /// in errors (`prior`, `--extrinsic`, `keyframe 3`).
    pub fn from_numbers(m: &[f64], what: &str) -> Result<Pose> {
        let m: &[f64; 12] = m.try_into().map_err(|_| {
            Error::InvalidArgument(format!(
                "{what} takes 12 numbers (r11,r12,r13,t1,…,r33,t3), got {}",
                m.len()
            ))
        })?;
        Pose::try_from_kitti(m).map_err(|e| match e {
            Error::InvalidArgument(why) => Error::InvalidArgument(format!("{what}: {why}")),
            e => e,
        })
    }

    /// As [`Pose::from_numbers`], from text: 12 numbers separated by
    /// commas, spaces or both.
    pub fn parse_numbers(text: &str, what: &str) -> Result<Pose> {
        Pose::from_numbers(&numbers(text, what)?, what)
    }

    /// As [`Pose::from_kitti`], for numbers from outside (a request, a
    /// file): finite, a rotation block within 1e-3 of a rotation, and a
    /// translation under 10 000 km.
    pub fn try_from_kitti(v: &[f64; 12]) -> Result<Pose> {
        if v.iter().any(|x| !x.is_finite()) {
            return Err(Error::InvalidArgument("pose: non-finite numbers".into()));
        }
        let m = kitti_matrix(v);
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let e = rotation_error(&r);
        if e > MAX_ROTATION_ERROR {
            return Err(Error::InvalidArgument(format!(
                "pose: the 3×3 block is not a rotation (|RᵀR − I| = {e:.3e}, det = {:.3}); \
                 send r11,r12,r13,t1,r21,r22,r23,t2,r31,r32,r33,t3",
                r.determinant()
            )));
        }
        if [v[3], v[7], v[11]].iter().any(|t| t.abs() > 1e10) {
            return Err(Error::InvalidArgument(
                "pose: a translation beyond 10 000 km".into(),
            ));
        }
        Ok(Pose::from_matrix(&m))
    }

    /// KITTI's 12 numbers, row-major 3×4 `[R | t]`.
    pub fn to_kitti(&self) -> [f64; 12] {
        let m = self.0.to_homogeneous();
        let mut out = [0.0; 12];
        for r in 0..3 {
            for c in 0..4 {
                out[4 * r + c] = m[(r, c)];
            }
        }
        out
    }

    pub fn from_parts(t: Vector3<f64>, q: UnitQuaternion<f64>) -> Pose {
        Pose(Isometry3::from_parts(Translation3::from(t), q))
    }

    pub fn translation(&self) -> Vector3<f64> {
        self.0.translation.vector
    }

    pub fn inverse(&self) -> Pose {
        Pose(self.0.inverse())
    }

    /// Yaw (rotation about z) in radians.
    pub fn yaw(&self) -> f64 {
        self.0.rotation.euler_angles().2
    }

    pub fn transform_point(&self, p: [f32; 3]) -> [f32; 3] {
        let q = self.0 * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        [q.x as f32, q.y as f32, q.z as f32]
    }

    /// Rotation angle of the relative rotation, in degrees.
    pub fn rotation_angle_deg(&self) -> f64 {
        self.0.rotation.angle().to_degrees()
    }
}

fn kitti_matrix(v: &[f64; 12]) -> Matrix4<f64> {
    Matrix4::new(
        v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11], 0.0, 0.0, 0.0,
        1.0,
    )
}

/// A sequence of poses with optional timestamps (seconds).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    pub poses: Vec<Pose>,
    pub times: Option<Vec<f64>>,
}

/// Pose file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PoseFormat {
    /// 12 floats a line, row-major 3×4.
    Kitti,
    /// `t tx ty tz qx qy qz qw`.
    Tum,
}

fn parse_floats(path: &Path, format: &'static str, lineno: usize, line: &str) -> Result<Vec<f64>> {
    line.split_whitespace()
        .enumerate()
        .map(|(k, tok)| {
            let v: f64 = tok.parse().map_err(|_| {
                Error::malformed(
                    path,
                    format,
                    format!("line {lineno}, value {}: {tok:?} is not a number", k + 1),
                )
            })?;
            if !v.is_finite() {
                return Err(Error::malformed(
                    path,
                    format,
                    format!("line {lineno}, value {}: {tok} is not finite", k + 1),
                ));
            }
            Ok(v)
        })
        .collect()
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Reads a pose file. The format is TUM when the first data line has 8
    /// values and KITTI when it has 12, unless `format` says.
    pub fn read(path: &Path, format: Option<PoseFormat>) -> Result<Trajectory> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let data: Vec<(usize, &str)> = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
            .collect();
        let Some(&(_, first)) = data.first() else {
            return Err(Error::malformed(path, "pose", "no poses in the file"));
        };
        let format = match format {
            Some(f) => f,
            None => match first.split_whitespace().count() {
                12 => PoseFormat::Kitti,
                8 => PoseFormat::Tum,
                n => {
                    return Err(Error::malformed(
                        path,
                        "pose",
                        format!("line 1 has {n} values: neither KITTI (12) nor TUM (8)"),
                    ));
                }
            },
        };
        let (name, width) = match format {
            PoseFormat::Kitti => ("KITTI pose", 12),
            PoseFormat::Tum => ("TUM pose", 8),
        };
        let mut traj = Trajectory {
            poses: Vec::with_capacity(data.len()),
            times: (format == PoseFormat::Tum).then(Vec::new),
        };
        for (lineno, line) in data {
            let v = parse_floats(path, name, lineno, line)?;
            if v.len() != width {
                return Err(Error::malformed(
                    path,
                    name,
                    format!("line {lineno} has {} values, expected {width}", v.len()),
                ));
            }
            match format {
                PoseFormat::Kitti => {
                    if let Ok(a) = <[f64; 12]>::try_from(v.as_slice()) {
                        traj.poses.push(Pose::from_kitti(&a));
                    }
                }
                PoseFormat::Tum => {
                    let q = nalgebra::Quaternion::new(v[7], v[4], v[5], v[6]);
                    if q.norm() < 1e-9 {
                        return Err(Error::malformed(
                            path,
                            name,
                            format!("line {lineno}: zero quaternion"),
                        ));
                    }
                    traj.poses.push(Pose::from_parts(
                        Vector3::new(v[1], v[2], v[3]),
                        UnitQuaternion::from_quaternion(q),
                    ));
                    if let Some(t) = traj.times.as_mut() {
                        t.push(v[0]);
                    }
                }
            }
        }
        Ok(traj)
    }

    /// Writes the poses in KITTI's 12-number format.
    pub fn write_kitti(&self, path: &Path) -> Result<()> {
        let mut s = String::with_capacity(self.poses.len() * 160);
        for p in &self.poses {
            let v = p.to_kitti();
            let line: Vec<String> = v.iter().map(|x| format!("{x:.9e}")).collect();
            s.push_str(&line.join(" "));
            s.push('\n');
        }
        std::fs::write(path, s).map_err(|e| Error::io(path, e))
    }

    /// Writes TUM lines; frames without times get their index × 0.1 s.
    pub fn write_tum(&self, path: &Path) -> Result<()> {
        let mut s = String::new();
        for (i, p) in self.poses.iter().enumerate() {
            let t = self.time(i);
            let v = p.translation();
            let q = p.0.rotation.quaternion();
            s.push_str(&format!(
                "{t:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
                v.x, v.y, v.z, q.i, q.j, q.k, q.w
            ));
        }
        std::fs::write(path, s).map_err(|e| Error::io(path, e))
    }

    /// The time of frame `i`: the file's, or KITTI's nominal 10 Hz.
    pub fn time(&self, i: usize) -> f64 {
        self.times
            .as_ref()
            .and_then(|t| t.get(i).copied())
            .unwrap_or(i as f64 * 0.1)
    }

    /// Converts camera-frame poses to LiDAR-frame poses: `inv(Tr) · P · Tr`.
    pub fn camera_to_lidar(&self, tr: &Matrix4<f64>) -> Result<Trajectory> {
        let inv = tr
            .try_inverse()
            .ok_or_else(|| Error::InvalidArgument("Tr is not invertible".into()))?;
        let poses = self
            .poses
            .iter()
            .map(|p| Pose::from_matrix(&(inv * p.0.to_homogeneous() * tr)))
            .collect();
        Ok(Trajectory {
            poses,
            times: self.times.clone(),
        })
    }

    /// The pose at time `t` (seconds), from the two poses around it:
    /// positions interpolated linearly, rotations by slerp. A pose within a
    /// microsecond of `t` is returned as it is, so a recording whose scans
    /// carry their poses' own stamps reads back the very poses written.
    ///
    /// Needs times in increasing order ([`Trajectory::sorted_by_time`]).
    /// Beyond either end there is nothing to interpolate: no
    /// extrapolation, however close.
    pub fn at_time(&self, t: f64, max_gap: f64) -> PoseAt {
        const SNAP: f64 = 1e-6;
        let Some(times) = self.times.as_deref() else {
            return PoseAt::Outside;
        };
        let n = times.len().min(self.poses.len());
        let after = times[..n].partition_point(|&x| x < t);
        if after < n && (times[after] - t).abs() <= SNAP {
            return PoseAt::Found(self.poses[after]);
        }
        if after > 0 && (t - times[after - 1]).abs() <= SNAP {
            return PoseAt::Found(self.poses[after - 1]);
        }
        if after == 0 || after == n {
            return PoseAt::Outside;
        }
        let (t0, t1) = (times[after - 1], times[after]);
        if t1 - t0 > max_gap {
            return PoseAt::Gap { from: t0, to: t1 };
        }
        let s = (t - t0) / (t1 - t0);
        let (a, b) = (&self.poses[after - 1].0, &self.poses[after].0);
        let translation = a.translation.vector.lerp(&b.translation.vector, s);
        // antipodal rotations have no unique slerp; 180° within one gap
        // is no real motion, so take the nearer pose's
        let rotation = a
            .rotation
            .try_slerp(&b.rotation, s, 1e-9)
            .unwrap_or(if s < 0.5 { a.rotation } else { b.rotation });
        PoseAt::Found(Pose::from_parts(translation, rotation))
    }

    /// The poses ordered by time (stable, so equal stamps keep file
    /// order); a trajectory without times is returned as it is.
    pub fn sorted_by_time(self) -> Trajectory {
        let Some(times) = self.times else {
            return self;
        };
        let mut pairs: Vec<(f64, Pose)> = times.into_iter().zip(self.poses).collect();
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (times, poses) = pairs.into_iter().unzip();
        Trajectory {
            poses,
            times: Some(times),
        }
    }

    /// Positions only, as the place-recognition ground truth uses them.
    pub fn positions(&self) -> Vec<Vector3<f64>> {
        self.poses.iter().map(|p| p.translation()).collect()
    }

    /// Path length in metres.
    pub fn length(&self) -> f64 {
        self.poses
            .windows(2)
            .map(|w| (w[1].translation() - w[0].translation()).norm())
            .sum()
    }
}

/// What [`Trajectory::at_time`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseAt {
    Found(Pose),
    /// Before the first pose or after the last.
    Outside,
    /// Between two poses further apart than the limit (seconds).
    Gap {
        from: f64,
        to: f64,
    },
}

/// Frames that revisit a place: frame `i` counts when some frame
/// `j < i − min_gap` lies within `radius` metres (LCDNet's rule is 4 m and
/// 50 frames). Returns the revisiting frame indices.
pub fn revisit_frames(positions: &[Vector3<f64>], radius: f64, min_gap: usize) -> Vec<usize> {
    let r2 = radius * radius;
    (0..positions.len())
        .filter(|&i| {
            i > min_gap
                && positions[..i - min_gap]
                    .iter()
                    .any(|p| (p - positions[i]).norm_squared() <= r2)
        })
        .collect()
}

/// The KITTI calibration: `Tr` (velodyne → cam0), from a `calib.txt` with a
/// `Tr:` line, or a file holding just the 12 numbers.
pub fn read_calib_tr(path: &Path) -> Result<Matrix4<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut bare = None;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if let Some(rest) = line
            .strip_prefix("Tr:")
            .or_else(|| line.strip_prefix("Tr_velo_to_cam:"))
        {
            return tr_from(path, i + 1, rest);
        }
        if bare.is_none() && !line.is_empty() && !line.contains(':') {
            bare = Some((i + 1, line));
        }
    }
    match bare {
        Some((lineno, line)) => tr_from(path, lineno, line),
        None => Err(Error::malformed(path, "KITTI calib", "no `Tr:` line")),
    }
}

fn tr_from(path: &Path, lineno: usize, s: &str) -> Result<Matrix4<f64>> {
    let v = parse_floats(path, "KITTI calib", lineno, s)?;
    let a: [f64; 12] = v.try_into().map_err(|v: Vec<f64>| {
        Error::malformed(
            path,
            "KITTI calib",
            format!("line {lineno}: Tr has {} values, expected 12", v.len()),
        )
    })?;
    Ok(kitti_matrix(&a))
}

/// Writes a KITTI `calib.txt` whose `Tr` is the identity, for data already in
/// the LiDAR frame (what `simulate` writes). P0–P3 are placeholders so that
/// KITTI tools that expect them still parse the file.
pub fn write_identity_calib(path: &Path) -> Result<()> {
    let id = "1 0 0 0 0 1 0 0 0 0 1 0";
    let s = format!("P0: {id}\nP1: {id}\nP2: {id}\nP3: {id}\nTr: {id}\n");
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}

/// The numbers of a pose written as text, separated by commas, spaces or
/// both, as they were written (a client passes them on unchanged).
pub fn numbers(text: &str, what: &str) -> Result<Vec<f64>> {
    text.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|v| !v.is_empty())
        .map(|v| v.parse::<f64>())
        .collect::<std::result::Result<Vec<f64>, _>>()
        .map_err(|_| {
            Error::InvalidArgument(format!(
                "{what} {text:?}: 12 numbers, comma- or space-separated"
            ))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Blocks that once hung nalgebra's projection (the `grpc_requests`
    /// fuzz target found it): a zero block, huge entries, a reflection. The
    /// request path refuses them; `from_kitti` still returns, at once.
    #[test]
    fn blocks_far_from_a_rotation_are_refused_and_never_hang() {
        let with = |r: [f64; 9]| {
            [
                r[0], r[1], r[2], 1.0, r[3], r[4], r[5], 2.0, r[6], r[7], r[8], 3.0,
            ]
        };
        let bad = [
            with([0.0; 9]),
            with([1e300, 0.0, 0.0, 0.0, 1e300, 0.0, 0.0, 0.0, 1e300]),
            with([-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
            with([2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0]),
            with([1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
        ];
        for v in bad {
            assert!(Pose::try_from_kitti(&v).is_err(), "{v:?}");
            let p = Pose::from_kitti(&v);
            let r = p.0.rotation.to_rotation_matrix().into_inner();
            assert!(rotation_error(&r) < 1e-9, "{v:?}");
        }
        let mut far = with([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        far[3] = 1e12;
        assert!(Pose::try_from_kitti(&far).is_err());
        let mut nan = with([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        nan[5] = f64::NAN;
        assert!(Pose::try_from_kitti(&nan).is_err());
        // KITTI's own precision passes, and comes back the same
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 1.3);
        let mut v = Pose::from_parts(Vector3::new(4.0, 5.0, 6.0), q).to_kitti();
        v[0] += 1e-6;
        let p = Pose::try_from_kitti(&v).unwrap();
        assert!((p.to_kitti()[0] - v[0]).abs() < 2e-6);
    }

    #[test]
    fn the_one_pose_parser_takes_commas_or_spaces_and_names_the_pose() {
        let m = Pose::parse_numbers("1,0,0,2, 0,1,0,3  0 0 1 4", "prior")
            .unwrap()
            .to_kitti();
        assert_eq!([m[3], m[7], m[11]], [2.0, 3.0, 4.0]);
        assert_eq!(numbers(" 1 ,2\t3 ", "x").unwrap(), [1.0, 2.0, 3.0]);
        let short = Pose::parse_numbers("1,0,0,2", "--extrinsic")
            .unwrap_err()
            .to_string();
        assert!(
            short.contains("--extrinsic takes 12 numbers") && short.contains("got 4"),
            "{short}"
        );
        let text = Pose::parse_numbers("1,0,x", "pose")
            .unwrap_err()
            .to_string();
        assert!(text.contains("pose \"1,0,x\""), "{text}");
        let zeros = Pose::from_numbers(&[0.0; 12], "keyframe 3")
            .unwrap_err()
            .to_string();
        assert!(
            zeros.starts_with("invalid argument: keyframe 3: pose: the 3×3 block"),
            "{zeros}"
        );
    }

    #[test]
    fn kitti_round_trip() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 1.3);
        let p = Pose::from_parts(Vector3::new(1.0, -2.0, 3.5), q);
        let back = Pose::from_kitti(&p.to_kitti());
        assert!((back.0.translation.vector - p.0.translation.vector).norm() < 1e-12);
        assert!(back.0.rotation.angle_to(&p.0.rotation) < 1e-9);
    }

    #[test]
    fn revisits_follow_the_rule() {
        // out 0..60 m along x, then back along x: frames on the way back revisit.
        let mut pos: Vec<Vector3<f64>> =
            (0..61).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        pos.extend((0..61).rev().map(|i| Vector3::new(i as f64, 0.5, 0.0)));
        let r = revisit_frames(&pos, 4.0, 50);
        // Frame 61 + k sits at x = 60 − k, and may only look at frames
        // j ≤ 10 + k (x = j). |60 − k − j| ≤ √(16 − 0.25) first holds at k = 24.
        assert_eq!(r, (85..=121).collect::<Vec<_>>());
    }

    #[test]
    fn poses_between_stamps_are_slerped_and_gaps_refused() {
        let a = Pose::from_parts(Vector3::new(0.0, 0.0, 0.0), UnitQuaternion::identity());
        let b = Pose::from_parts(
            Vector3::new(2.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 1.0),
        );
        let c = Pose::from_parts(Vector3::new(3.0, 0.0, 0.0), UnitQuaternion::identity());
        let t = Trajectory {
            poses: vec![b, a, c],
            times: Some(vec![10.1, 10.0, 12.0]),
        }
        .sorted_by_time();
        assert_eq!(t.times.as_deref(), Some(&[10.0, 10.1, 12.0][..]));
        let PoseAt::Found(m) = t.at_time(10.075, 0.5) else {
            panic!("no pose")
        };
        assert!((m.translation() - Vector3::new(1.5, 0.0, 0.0)).norm() < 1e-9);
        assert!((m.yaw() - 0.75).abs() < 1e-9, "{}", m.yaw());
        // a stamp on a pose gives that pose, bit for bit
        assert_eq!(t.at_time(10.1, 0.5), PoseAt::Found(b));
        assert_eq!(
            t.at_time(11.0, 0.5),
            PoseAt::Gap {
                from: 10.1,
                to: 12.0
            }
        );
        assert!(matches!(t.at_time(11.0, 2.0), PoseAt::Found(_)));
        assert_eq!(t.at_time(9.9, 0.5), PoseAt::Outside);
        assert_eq!(t.at_time(12.5, 0.5), PoseAt::Outside);
    }
}
