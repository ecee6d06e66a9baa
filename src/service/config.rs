//! The service's configuration (`[service]` in the server's file).

use super::params::Retrieval;

/// The service's own limits (the transports add theirs).
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Points a scan may have.
    pub max_points: usize,
    /// Sessions a map may have.
    pub max_sessions: usize,
    /// sled's page cache (MiB); a database's payload cache is
    /// `store.cache_mib`.
    pub cache_mib: u64,
    /// Free disk (MiB) below which writes are refused (507 /
    /// RESOURCE_EXHAUSTED) so that the store never meets a full disk; 0
    /// turns the check off.
    pub min_free_mib: u64,
    /// A trained model (`placemap train`'s OUT, or `default`): maps
    /// created from now on use its features and descriptor. Maps made
    /// without one, or with another, keep what they were made with.
    pub model: Option<String>,
    /// With a model, what maps created from now on retrieve by: `ring`
    /// (the default) or `scan-context` (that descriptor's retrieval, the
    /// model's features for the pose), or `netvlad` (the model's own).
    #[schema(inline)]
    pub retrieval: Retrieval,
    /// Glob patterns of the maps this server serves (`eu-*`, `depot-?`):
    /// replica groups over one database can split maps by region, each
    /// holding only its own indexes. Empty serves every map.
    pub maps: Vec<String>,
    /// Where relocalizations' transport plans are computed: `cpu` (the
    /// fused kernel) or `wgpu` (a GPU, in builds with the `wgpu` feature;
    /// with no adapter the server runs on the CPU and `/readyz` says
    /// why). `flex` is burn's CPU backend, for comparison.
    pub engine: String,
    /// Anchoring of sessions uploaded in their own odometry frame.
    #[schema(inline)]
    pub anchor: crate::anchor::AnchorConfig,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            max_points: 2_000_000,
            max_sessions: 100_000,
            cache_mib: crate::store::DEFAULT_CACHE >> 20,
            min_free_mib: 512,
            model: None,
            retrieval: Retrieval::default(),
            maps: Vec::new(),
            engine: "cpu".to_string(),
            anchor: crate::anchor::AnchorConfig::default(),
        }
    }
}
