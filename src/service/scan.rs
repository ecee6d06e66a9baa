//! The front half of every operation, once: a scan's bytes → its cloud,
//! checked → P_G → the map's handcrafted descriptor and, where the
//! operation needs them, the prepared scan (keypoints and features) and
//! the learned descriptor made from those features.
//!
//! Ingest, query and relocalization each used to assemble this by hand,
//! and retrieval held a fourth copy for learned maps, which prepared the
//! scan itself when its caller had not. What differs between the
//! operations is only *how much* of the front half they need ([`Need`]),
//! so that is the one thing they say, and a new step of the front half
//! (a sensor's own P_G, say) is added here once.

use std::time::Instant;

use bytes::Bytes;

use crate::cloud::PointCloud;
use crate::error::Result;
use crate::ground::{GroundConfig, GroundProbability};
use crate::io::{Format, read_cloud_bytes};
use crate::relocalize::PreparedScan;
use crate::sensor::SensorPreset;
use crate::sensor::view::{self, AzimuthMask};

use super::places::{Handcrafted, MapIndex, QueryKey};
use super::views::SensorSeen;
use super::{MapService, MapSetup};

/// A scan as it came over the wire: its format and bytes, unread. The
/// bytes (up to 64 MiB) are parsed off the async runtime, under a permit.
pub struct ScanBytes {
    pub format: Format,
    pub bytes: Bytes,
}

/// A scan checked against the service's limits: the only way into
/// [`MapService::describe`], so no operation can skip the check, and each
/// still checks where its errors have always come (a query checks the
/// scan before it looks the map up, an upload after).
#[derive(Clone, Copy)]
pub struct Checked<'a>(&'a PointCloud);

/// How much of the front half an operation needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// A query: what the map's index is looked up by, and no more (a
    /// learned map's key is made from features, so those too).
    Retrieval,
    /// A relocalization: the key and the prepared scan.
    Registration,
    /// A keyframe: everything the store keeps, the handcrafted descriptor
    /// even on a map that retrieves by the learned one.
    Keyframe,
}

/// A scan through the front half.
pub struct Described {
    /// The map's handcrafted descriptor (absent for a query on a map that
    /// retrieves by the learned one).
    pub handcrafted: Option<Handcrafted>,
    /// Keypoints, features, their P_G and ICP's target.
    pub prepared: Option<PreparedScan>,
    /// The learned global descriptor, when the map runs a model and the
    /// operation needs it.
    pub learned: Option<Vec<f32>>,
    /// What saw the scan, and the azimuths it saw.
    pub seen: SensorSeen,
    pub mask: AzimuthMask,
    /// Milliseconds spent on P_G, on the descriptors, and on preparing.
    pub ground_ms: f64,
    pub describe_ms: f64,
    pub prepare_ms: f64,
}

impl Described {
    /// What the map's index is looked up by: a partial view's azimuths
    /// with its handcrafted descriptor (a learned map ranks the whole
    /// descriptor).
    pub fn key(&mut self, setup: &MapSetup) -> Option<QueryKey> {
        if setup.learned_retrieval() {
            self.learned.take().map(QueryKey::Learned)
        } else if self.seen.partial {
            let mask = self.mask;
            self.handcrafted.take().map(|h| QueryKey::Partial(h, mask))
        } else {
            self.handcrafted.take().map(QueryKey::Handcrafted)
        }
    }
}

impl MapService {
    /// A scan's bytes read within `service.max_points`: the limit goes into
    /// the reader, which checks the header's claim before it allocates.
    pub fn read_scan(&self, format: Format, bytes: &[u8]) -> Result<PointCloud> {
        read_cloud_bytes(format, bytes, self.max_points)
    }

    /// The front half for `setup`'s map: what saw the scan, P_G once,
    /// then what `need` asks. `sensor` is the request's (a keyframe's is
    /// its map's); None lets the scan tell.
    pub fn describe(
        &self,
        setup: &MapSetup,
        cloud: Checked,
        need: Need,
        sensor: Option<SensorPreset>,
    ) -> Result<Described> {
        let Checked(cloud) = cloud;
        let reloc = &setup.reloc;
        let learned_key = setup.learned_retrieval();
        let t = Instant::now();
        // the map's own sensor saw the scan, as a fleet's scans come: its
        // P_G runs beside the sensor inference (2 ms a full sweep, on one
        // core) and is thrown away only when the scan proves another's,
        // or is not made when the request names another. Made after the
        // inference, a full view's query waited for both one after the
        // other
        let named_other = sensor.is_some_and(|s| s.name() != setup.sensor());
        let own_ground = || {
            GroundProbability::new(reloc.config.ground.clone()).map(|g| g.estimate_frozen(cloud))
        };
        let ((seen, mask), own) = match named_other {
            true => (sensor_seen(cloud, sensor), None),
            false => {
                let (seen, own) = rayon::join(|| sensor_seen(cloud, sensor), own_ground);
                (seen, Some(own))
            }
        };
        // another sensor's scan: its own ground model, and only the
        // elevations the map's sensor could have seen (its beams' and 2°
        // more). An AT128's beams up to +12.9° hit façades an HDL-64 (up
        // to +2°) never sees: they drew keypoints where the map has none,
        // and ICP counted them as misfit (a right answer came back at 0.26
        // of confidence; 0.60 with them left out). Not by range too: an
        // HDL-64's view ahead lost a reverse revisit to the π flip when
        // its points past 80 m were left out
        let other = seen.sensor.name() != setup.sensor();
        let within;
        let cloud = match SensorPreset::named(setup.sensor()) {
            Ok(map_sensor) if other => {
                let (top, bottom) = map_sensor.coverage().vertical_deg;
                let (top, bottom) = ((top + 2.0).to_radians(), (bottom - 2.0).to_radians());
                let seen_by_map = |p: &[f32; 3]| {
                    let el = p[2].atan2(p[0].hypot(p[1]));
                    (bottom..=top).contains(&el)
                };
                if cloud.points.iter().all(seen_by_map) {
                    cloud
                } else {
                    within = cloud.select(|i| seen_by_map(&cloud.points[i]));
                    &within
                }
            }
            _ => cloud,
        };
        let pg = match own {
            Some(own) if !other => own?,
            _ => GroundProbability::new(GroundConfig::preset(seen.sensor))?.estimate(cloud),
        };
        let ground_ms = ms(t);
        let t = Instant::now();
        let handcrafted = (need == Need::Keyframe || !learned_key)
            .then(|| MapIndex::describe(setup.params(), cloud, &pg));
        let mut describe_ms = ms(t);
        let t = Instant::now();
        let prepared = match need {
            Need::Retrieval if !learned_key => None,
            _ => Some(reloc.prepare_with_ground(cloud, pg)?),
        };
        let prepare_ms = ms(t);
        let t = Instant::now();
        let learned = match (&reloc.config.learned, &prepared) {
            (Some(m), Some(p)) if need == Need::Keyframe || learned_key => {
                Some(m.global_from_features(&p.features)?)
            }
            _ => None,
        };
        describe_ms += ms(t);
        Ok(Described {
            handcrafted,
            prepared,
            learned,
            seen,
            mask,
            ground_ms,
            describe_ms,
            prepare_ms,
        })
    }

    /// A scan within `service.max_points`, its points finite.
    pub fn check<'a>(&self, cloud: &'a PointCloud) -> Result<Checked<'a>> {
        if cloud.len() > self.max_points {
            return Err(crate::io::too_many_points(cloud.len(), self.max_points));
        }
        cloud.validate()?;
        Ok(Checked(cloud))
    }
}

/// What saw a scan: the named sensor, or the preset nearest to what the
/// scan shows; and the azimuths it saw.
pub fn sensor_seen(cloud: &PointCloud, named: Option<SensorPreset>) -> (SensorSeen, AzimuthMask) {
    let (mask, coverage) = view::seen(cloud);
    let seen = SensorSeen {
        sensor: named.unwrap_or_else(|| SensorPreset::nearest(&coverage)),
        inferred: named.is_none(),
        beams: coverage.beams,
        horizontal_fov_deg: coverage.horizontal_fov_deg,
        azimuth_centre_deg: mask.centre().to_degrees(),
        vertical_fov_deg: [coverage.vertical_deg.0, coverage.vertical_deg.1],
        partial: !mask.is_full(),
    };
    (seen, mask)
}

/// Milliseconds since `t`.
pub(super) fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
