//! The point cloud: the first stage of the pipeline and the type every later
//! stage reads.
//!
//! One layout for every sensor and file format: xyz in f32 (the precision the
//! sensors deliver), plus optional per-point intensity and ring. Invariant:
//! every coordinate is finite. Readers enforce it, so no later stage has to
//! guard against NaN.

use crate::error::{Error, Result};

/// A LiDAR scan or map cloud in its own sensor frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// x, y, z in metres.
    pub points: Vec<[f32; 3]>,
    /// Reflectance or intensity, one per point, when the source has it.
    pub intensity: Option<Vec<f32>>,
    /// Laser (beam) index, one per point, when the source has it.
    pub ring: Option<Vec<u16>>,
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Bounds {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl PointCloud {
    /// A cloud of bare points.
    pub fn from_points(points: Vec<[f32; 3]>) -> Self {
        PointCloud {
            points,
            intensity: None,
            ring: None,
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Field names in file order, as `info` and the writers report them.
    pub fn fields(&self) -> Vec<&'static str> {
        let mut f = vec!["x", "y", "z"];
        if self.intensity.is_some() {
            f.push("intensity");
        }
        if self.ring.is_some() {
            f.push("ring");
        }
        f
    }

    /// The tight box around the points, or `None` for an empty cloud.
    pub fn bounds(&self) -> Option<Bounds> {
        let first = *self.points.first()?;
        let mut b = Bounds {
            min: first,
            max: first,
        };
        for p in &self.points {
            for (k, &v) in p.iter().enumerate() {
                b.min[k] = b.min[k].min(v);
                b.max[k] = b.max[k].max(v);
            }
        }
        Some(b)
    }

    /// Checks the invariants: finite coordinates and per-point fields as long
    /// as the points. Readers and network decoders call this before handing a
    /// cloud on.
    pub fn validate(&self) -> Result<()> {
        if let Some(i) = self
            .points
            .iter()
            .position(|p| !p.iter().all(|v| v.is_finite()))
        {
            return Err(Error::InvalidArgument(format!(
                "point {i} has a non-finite coordinate {:?}",
                self.points[i]
            )));
        }
        let n = self.points.len();
        if self.intensity.as_ref().is_some_and(|v| v.len() != n) {
            return Err(Error::InvalidArgument(
                "intensity length differs from point count".into(),
            ));
        }
        if self.ring.as_ref().is_some_and(|v| v.len() != n) {
            return Err(Error::InvalidArgument(
                "ring length differs from point count".into(),
            ));
        }
        Ok(())
    }

    /// Keeps the points whose index passes `keep`, with their fields.
    pub fn select(&self, keep: impl Fn(usize) -> bool) -> PointCloud {
        let idx: Vec<usize> = (0..self.len()).filter(|&i| keep(i)).collect();
        PointCloud {
            points: idx.iter().map(|&i| self.points[i]).collect(),
            intensity: self
                .intensity
                .as_ref()
                .map(|v| idx.iter().map(|&i| v[i]).collect()),
            ring: self
                .ring
                .as_ref()
                .map(|v| idx.iter().map(|&i| v[i]).collect()),
        }
    }
}
