//! A map's schema: what its keyframes were made with, stored with the map
//! (as TOML in its record) so that a later build with other defaults still
//! describes and prepares the map's queries as it did its keyframes.

use crate::descriptor::{DescriptorKind, RING_KEY, RingConfig, SC_KEY, ScanContextConfig};
use crate::error::{Error, Result};
use crate::ground::GroundConfig;
use crate::learned::LearnedModel;
use crate::relocalize::{Relocalizer, RelocalizerConfig, SolverKey};
use crate::sensor::SensorPreset;
use crate::store::MapRecord;

/// What a learned map retrieves candidates by.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    utoipa::ToSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Retrieval {
    /// The model's NetVLAD descriptor (the model in place of both).
    Netvlad,
    /// Scan Context's, with the model's local features for the pose.
    ScanContext,
    /// RING's, with the model's local features for the pose: the default,
    /// since the learned descriptor is far behind the handcrafted ones on
    /// `docs/benchmarks.md`'s tables (0.06 AP on sim 08's reverse loops), while its
    /// features register as well as FPFH.
    #[default]
    Ring,
}

impl Retrieval {
    /// The handcrafted descriptor this retrieval is, if it is one.
    pub fn handcrafted(self) -> Option<DescriptorKind> {
        match self {
            Retrieval::Netvlad => None,
            Retrieval::ScanContext => Some(DescriptorKind::ScanContext),
            Retrieval::Ring => Some(DescriptorKind::Ring),
        }
    }
}

/// A map's handcrafted global descriptor and its parameters, shown as
/// `params.descriptor` with its `kind`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum DescriptorParams {
    ScanContext(ScanContextConfig),
    Ring(RingConfig),
}

impl DescriptorParams {
    /// A kind's parameters as this build makes them for new maps.
    pub fn new(kind: DescriptorKind) -> DescriptorParams {
        match kind {
            DescriptorKind::ScanContext => {
                DescriptorParams::ScanContext(ScanContextConfig::for_maps())
            }
            DescriptorKind::Ring => DescriptorParams::Ring(RingConfig::default()),
        }
    }

    pub fn kind(&self) -> DescriptorKind {
        match self {
            DescriptorParams::ScanContext(_) => DescriptorKind::ScanContext,
            DescriptorParams::Ring(_) => DescriptorKind::Ring,
        }
    }
}

/// Maps stored before RING have a `[descriptor]` table without a `kind`
/// (migration 5 adds it): that is Scan Context's configuration.
impl<'de> serde::Deserialize<'de> for DescriptorParams {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error as _;
        #[derive(serde::Deserialize)]
        #[serde(tag = "kind", rename_all = "kebab-case")]
        enum Tagged {
            ScanContext(ScanContextConfig),
            Ring(RingConfig),
        }
        let value = toml::Value::deserialize(d)?;
        let tagged = value.as_table().is_some_and(|t| t.contains_key("kind"));
        if tagged {
            Ok(
                match value.try_into::<Tagged>().map_err(D::Error::custom)? {
                    Tagged::ScanContext(c) => DescriptorParams::ScanContext(c),
                    Tagged::Ring(c) => DescriptorParams::Ring(c),
                },
            )
        } else {
            value
                .try_into::<ScanContextConfig>()
                .map(DescriptorParams::ScanContext)
                .map_err(D::Error::custom)
        }
    }
}

/// The learned model a map's keyframes were made with: they can only be
/// matched with the same weights.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelRef {
    /// Where the server loaded it from (`default`, a path).
    pub source: String,
    /// The digest of its weights.
    pub digest: String,
}

/// What a map's keyframes were made with, stored with the map (as TOML in
/// its record), so that a later build with other defaults still describes
/// and prepares the map's queries as it did its keyframes.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapParams {
    /// The handcrafted global descriptor (`descriptor.kind`), which the
    /// place index holds unless a learned map retrieves by NetVLAD.
    pub descriptor: DescriptorParams,
    /// Voxel for keypoints, features and ICP (m).
    pub voxel: f32,
    pub keypoints: usize,
    pub upright_context: bool,
    /// Set when the keyframes carry a learned model's features and
    /// descriptor (FPFH and Scan Context otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelRef>,
    /// With a model: what candidates are retrieved by.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub retrieval: Option<Retrieval>,
}

impl Default for MapParams {
    fn default() -> Self {
        let r = RelocalizerConfig::default();
        MapParams {
            // what maps made before parameters were stored were made with;
            // new maps choose theirs in `create_map_with`
            descriptor: DescriptorParams::new(DescriptorKind::ScanContext),
            voxel: r.voxel,
            keypoints: r.keypoints,
            upright_context: r.upright_context,
            model: None,
            retrieval: None,
        }
    }
}

impl MapParams {
    /// Whether the place index holds learned descriptors.
    pub fn learned_retrieval(&self) -> bool {
        self.model.is_some() && self.retrieval.is_none_or(|r| r == Retrieval::Netvlad)
    }

    /// A map's stored parameters; maps made before they were stored get
    /// this build's, which are what made them.
    pub fn of(record: &MapRecord) -> Result<MapParams> {
        if record.params.trim().is_empty() {
            return Ok(MapParams::default());
        }
        let p: MapParams = toml::from_str(&record.params)
            .map_err(|e| Error::Store(format!("map {:?}: parameters: {e}", record.name)))?;
        match &p.descriptor {
            DescriptorParams::ScanContext(c) if c.rings != SC_KEY => Err(Error::Store(format!(
                "map {:?}: {} rings; the index is built for {SC_KEY}",
                record.name, c.rings
            ))),
            DescriptorParams::Ring(c) if c.frequencies != RING_KEY => Err(Error::Store(format!(
                "map {:?}: RING of {} frequencies; the index is built for {RING_KEY}",
                record.name, c.frequencies
            ))),
            _ => Ok(p),
        }
    }
}

/// A sensor by the name maps store (`SensorPreset::NAMES`).
pub fn sensor_named(name: &str) -> Result<SensorPreset> {
    SensorPreset::named(name)
}

impl MapParams {
    /// The relocalizer configuration that prepares this map's scans, on
    /// `base` (the server's): the sensor's ground model, the stored voxel
    /// and keypoints. A learned map's model is added by the caller, who
    /// holds it.
    pub fn relocalizer_config(
        &self,
        sensor: &str,
        base: &RelocalizerConfig,
    ) -> Result<RelocalizerConfig> {
        Ok(RelocalizerConfig {
            ground: GroundConfig::preset(sensor_named(sensor)?),
            voxel: self.voxel,
            keypoints: self.keypoints,
            upright_context: self.upright_context,
            ..base.clone()
        })
    }

    /// The relocalizer of a map of this schema: its sensor's ground model,
    /// its stored voxel and keypoints, and its model when this server runs
    /// it (`model`); why not, when the map was built with another one.
    pub fn solver(
        &self,
        record: &MapRecord,
        base: &RelocalizerConfig,
        model: Option<&std::sync::Arc<LearnedModel>>,
    ) -> std::result::Result<(std::sync::Arc<Relocalizer>, std::sync::Arc<SolverKey>), String> {
        let config = self
            .relocalizer_config(&record.sensor, base)
            .map_err(|e| e.to_string())?;
        let made = |config: RelocalizerConfig| {
            let key = std::sync::Arc::new(config.solver_key());
            (std::sync::Arc::new(Relocalizer::new(config)), key)
        };
        let Some(want) = &self.model else {
            return Ok(made(config));
        };
        match model.filter(|m| m.digest == want.digest) {
            Some(model) => Ok(made(RelocalizerConfig {
                keypoints: self.keypoints,
                ..config.with_model(model.clone())
            })),
            None => Err(format!(
                "map {:?} was built with the model {} ({}); this server runs {}",
                record.name,
                want.source,
                want.digest,
                model.map_or("none".to_string(), |m| format!(
                    "{} ({})",
                    m.source, m.digest
                ))
            )),
        }
    }
}
