//! Query: the top-k keyframes for a scan by the map's global descriptor,
//! with no registration. The scan goes through as much of the front half
//! as retrieval needs, the index is read under its lock, and the answer
//! is logged.

use std::time::Instant;

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::sensor::SensorPreset;

use super::scan::{Need, ms};
use super::views::{QueryAnswer, QueryTimingsMs};
use super::{Candidate, Logged, MapService};

impl MapService {
    /// The top-k keyframes for a scan ([`super::DEFAULT_K`] when none),
    /// its sensor inferred from the scan.
    pub fn query(&self, map: &str, cloud: &PointCloud, k: Option<usize>) -> Result<Vec<Candidate>> {
        Ok(self.query_seen(map, cloud, k, None)?.candidates)
    }

    /// As [`MapService::query`], by the sensor the request names (None:
    /// the scan tells), with what saw the scan and the stages' times.
    pub fn query_seen(
        &self,
        map: &str,
        cloud: &PointCloud,
        k: Option<usize>,
        sensor: Option<SensorPreset>,
    ) -> Result<QueryAnswer> {
        let t = Instant::now();
        let k = Self::k_of(k)?;
        let cloud = self.check(cloud)?;
        let setup = self.setup(map)?;
        let mut described = self.describe(&setup, cloud, Need::Retrieval, sensor)?;
        let key = described
            .key(&setup)
            .ok_or_else(|| Error::Internal("a query described without its key".into()))?;
        let searched = Instant::now();
        let (found, read_ms) = setup.retrieve_timed(key, k, None)?;
        let index_ms = ms(searched);
        let best = found.first().map(|c| (c.keyframe, c.score));
        self.log(map, "query", k, Logged { best, pose: None }, t);
        Ok(QueryAnswer {
            candidates: found,
            sensor: described.seen,
            timings_ms: QueryTimingsMs {
                ground_ms: described.ground_ms,
                describe_ms: described.describe_ms,
                index_ms,
                read_ms,
                total_ms: ms(t),
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;

    #[test]
    fn a_map_whose_index_is_held_does_not_hold_up_another() {
        let dir = tempfile::tempdir().unwrap();
        let svc = Arc::new(MapService::open(dir.path()).unwrap());
        svc.create_map("a", "hdl64").unwrap();
        svc.create_map("b", "hdl64").unwrap();
        let cloud = PointCloud::from_points(
            (0..2000)
                .map(|i| {
                    let a = i as f32 * 0.01;
                    [a.cos() * 8.0, a.sin() * 8.0, (i % 9) as f32 * 0.3]
                })
                .collect(),
        );
        // map a's index held for writing, as a completing session holds it
        let a = svc.entry("a").unwrap();
        let held = a.index.write();
        let (tx, rx) = std::sync::mpsc::channel();
        let (s, c) = (svc.clone(), cloud.clone());
        std::thread::spawn(move || {
            let _ = tx.send(s.query("b", &c, Some(1)));
        });
        // generous: the query is milliseconds; a global lock never answers
        let b = rx
            .recv_timeout(std::time::Duration::from_secs(30))
            .expect("a query on map b waited for map a's lock");
        assert!(b.unwrap().is_empty());
        drop(held);
    }
}
