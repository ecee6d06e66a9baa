//! Which scans become keyframes: one every so many metres of path
//! travelled, for bags and folders alike (`--every`).

use nalgebra::Vector3;

use crate::error::{Error, Result};

/// Keeps a keyframe every `every` metres travelled. One rule for bags and
/// folders alike.
#[derive(Debug, Clone)]
pub struct Spacing {
    every: Option<f64>,
    last: Option<Vector3<f64>>,
    travelled: f64,
}

impl Spacing {
    pub fn new(every: Option<f64>) -> Result<Spacing> {
        if let Some(m) = every
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(Error::InvalidArgument(format!(
                "--every {m}: a distance in metres, 0 or more"
            )));
        }
        Ok(Spacing {
            every,
            last: None,
            travelled: 0.0,
        })
    }

    /// Whether the scan at `position` is kept. The distance is the path
    /// travelled through every scan, not the straight line to the last
    /// keyframe, so a loop back to the start still yields keyframes.
    pub fn keep(&mut self, position: Vector3<f64>) -> bool {
        let Some(every) = self.every else {
            return true;
        };
        let step = self.last.map_or(f64::INFINITY, |p| (position - p).norm());
        self.last = Some(position);
        self.travelled += step;
        if self.travelled >= every {
            self.travelled = 0.0;
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn spacing_counts_the_path_travelled() {
        let mut s = Spacing::new(Some(2.0)).unwrap();
        let kept: Vec<bool> = [0.0, 1.0, 2.0, 2.5, 3.0, 4.0, 4.0, 7.0]
            .iter()
            .map(|&x| s.keep(Vector3::new(x, 0.0, 0.0)))
            .collect();
        // 0 kept; 1; 2 (2 m: kept); 2.5; 3 (1 m); 4 (2 m: kept); 4 (0 m); 7 (3 m: kept)
        assert_eq!(kept, [true, false, true, false, false, true, false, true]);
        assert!(Spacing::new(Some(-1.0)).is_err());
    }
}
