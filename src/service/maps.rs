//! Making and deleting maps. A map fixes, when it is made, what its
//! keyframes are made with (its sensor, descriptor and model: its
//! [`MapParams`]); later builds with other defaults still describe its
//! scans as it did.

use std::sync::Arc;

use crate::descriptor::DescriptorKind;
use crate::error::{Error, Result};

use super::entry::{MapEntry, write};
use super::params::{self, DescriptorParams, MapParams, ModelRef, Retrieval};
use super::{DEFAULT_DESCRIPTOR, DEFAULT_SENSOR, MapService, MapSummary};

impl MapService {
    /// A map with this build's default descriptor.
    pub fn create_map(&self, name: &str, sensor: &str) -> Result<MapSummary> {
        self.create_map_with(name, Some(sensor), None)
    }

    /// A map whose scans come from `sensor` ([`DEFAULT_SENSOR`] when none)
    /// and whose global descriptor is `descriptor` ([`DEFAULT_DESCRIPTOR`]
    /// when none). With a model, the map retrieves by `service.retrieval`;
    /// a handcrafted retrieval is the named descriptor when there is one.
    pub fn create_map_with(
        &self,
        name: &str,
        sensor: Option<&str>,
        descriptor: Option<DescriptorKind>,
    ) -> Result<MapSummary> {
        if !self.serves(name) {
            return Err(Error::InvalidArgument(self.not_served(name)));
        }
        let sensor = params::sensor_named(sensor.unwrap_or(DEFAULT_SENSOR))?.name();
        let mut params = MapParams::default();
        let mut kind = descriptor.unwrap_or(DEFAULT_DESCRIPTOR);
        if let Some(m) = &self.model {
            params.keypoints = m.config().keypoints;
            params.voxel = m.config().voxel;
            params.model = Some(ModelRef {
                source: m.source.clone(),
                digest: m.digest.clone(),
            });
            let retrieval = match (self.retrieval.handcrafted(), descriptor) {
                (None, _) => Retrieval::Netvlad,
                (Some(own), None) => {
                    kind = own;
                    self.retrieval
                }
                (Some(_), Some(DescriptorKind::Ring)) => Retrieval::Ring,
                (Some(_), Some(DescriptorKind::ScanContext)) => Retrieval::ScanContext,
            };
            params.retrieval = Some(retrieval);
        }
        params.descriptor = DescriptorParams::new(kind);
        let text = toml::to_string(&params)
            .map_err(|e| Error::Internal(format!("map parameters: {e}")))?;
        let record = self.store.create_map(name, sensor, &text)?;
        let entry = Arc::new(MapEntry::new(
            record,
            &self.reloc_config,
            self.model.as_ref(),
        )?);
        let summary = entry.summary();
        write(&self.maps).insert(name.to_string(), entry);
        Ok(summary)
    }

    pub fn delete_map(&self, name: &str) -> Result<()> {
        self.store.delete_map(name)?;
        write(&self.maps).remove(name);
        Ok(())
    }
}
