//! Prometheus metrics, through `prometheus-client` in the text exposition
//! format 0.0.4 (what `/metrics` has always served; the dashboard and
//! scrapers read it). The counters and histograms the server keeps live
//! in one registry; what the service and the store know (index sizes,
//! the disk, the database's pool) is read at each scrape into a second,
//! short-lived one, so no value is copied into a gauge ahead of time and
//! left to go stale. This replaced a hand-written renderer whose escaping
//! and histogram layout were ours to get right.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::encoding::prometheus_text;
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::{ConstGauge, Gauge};
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

use crate::service::MapService;

/// The `Content-Type` of what [`Metrics::render`] writes.
pub const CONTENT_TYPE: &str = prometheus_text::CONTENT_TYPE;

/// Latency buckets (seconds): from a health check to a slow batch.
const LATENCY: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
const BATCH: [f64; 8] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Request {
    transport: &'static str,
    op: String,
    status: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Operation {
    transport: &'static str,
    op: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Backend {
    backend: String,
}

/// The UOT engine asked for and the one running (`cpu`, `wgpu`).
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct EngineLabels {
    asked: String,
    runs: String,
}

fn latency() -> Histogram {
    Histogram::new(LATENCY)
}

/// The server's counters, shared by both transports and the batcher.
pub struct Metrics {
    registry: Registry,
    requests: Family<Request, Counter>,
    latency: Family<Operation, Histogram, fn() -> Histogram>,
    batches: Histogram,
    keyframes_ingested: Counter,
    /// Blocking work running under the `max_inflight` permits, and the
    /// most at once since start.
    inflight: Gauge,
    inflight_peak: Gauge,
    /// Relocalization batches that panicked (answered 500 / INTERNAL).
    batch_panics: Counter,
    /// Batcher workers alive.
    workers: Gauge,
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::default();
        let m = Metrics {
            requests: Family::default(),
            latency: Family::new_with_constructor(latency),
            batches: Histogram::new(BATCH),
            keyframes_ingested: Counter::default(),
            inflight: Gauge::default(),
            inflight_peak: Gauge::default(),
            batch_panics: Counter::default(),
            workers: Gauge::default(),
            registry: Registry::default(),
        };
        registry.register(
            "placemap_requests",
            "Requests by transport, operation and status",
            m.requests.clone(),
        );
        registry.register(
            "placemap_request_duration_seconds",
            "Request latency",
            m.latency.clone(),
        );
        registry.register(
            "placemap_relocalize_batch_size",
            "Requests a relocalization batch held",
            m.batches.clone(),
        );
        registry.register(
            "placemap_keyframes_ingested",
            "Keyframes acknowledged since start",
            m.keyframes_ingested.clone(),
        );
        registry.register(
            "placemap_inflight",
            "Blocking requests computing under the max_inflight permits",
            m.inflight.clone(),
        );
        registry.register(
            "placemap_inflight_peak",
            "The most blocking requests computing at once since start",
            m.inflight_peak.clone(),
        );
        registry.register(
            "placemap_batch_panics",
            "Relocalization batches that panicked",
            m.batch_panics.clone(),
        );
        registry.register(
            "placemap_batcher_workers",
            "Relocalization workers alive",
            m.workers.clone(),
        );
        Metrics { registry, ..m }
    }
}

impl Metrics {
    /// One finished request.
    pub fn observe(&self, transport: &'static str, op: &str, status: &str, seconds: f64) {
        let (op, status) = (op.to_string(), status.to_string());
        self.requests
            .get_or_create(&Request {
                transport,
                op: op.clone(),
                status,
            })
            .inc();
        self.latency
            .get_or_create(&Operation { transport, op })
            .observe(seconds);
    }

    pub fn observe_batch(&self, size: usize) {
        self.batches.observe(size as f64);
    }

    pub fn keyframe_ingested(&self) {
        self.keyframes_ingested.inc();
    }

    /// Blocking work started (`true`) or ended under a permit.
    pub fn inflight(&self, started: bool) {
        if started {
            let now = self.inflight.inc() + 1;
            (self.inflight_peak.inner()).fetch_max(now, std::sync::atomic::Ordering::Relaxed);
        } else {
            self.inflight.dec();
        }
    }

    pub fn batch_panicked(&self) {
        self.batch_panics.inc();
    }

    pub fn batch_panics(&self) -> u64 {
        self.batch_panics.get()
    }

    /// A batcher worker started (`true`) or stopped.
    pub fn worker(&self, started: bool) {
        if started {
            self.workers.inc();
        } else {
            self.workers.dec();
        }
    }

    /// Batcher workers alive.
    pub fn workers(&self) -> usize {
        self.workers.get().max(0) as usize
    }

    /// The exposition text: the server's own metrics, then the service's
    /// and the store's, read now.
    pub fn render(&self, service: &MapService) -> String {
        let mut out = String::new();
        let now = scrape(service);
        for registry in [&self.registry, &now] {
            if let Err(e) = prometheus_text::encode(&mut out, registry) {
                tracing::warn!(error = %e, "encoding /metrics");
            }
        }
        out
    }
}

/// What the service and its store say now, as metrics of one scrape.
fn scrape(service: &MapService) -> Registry {
    let mut r = Registry::default();
    let gauge = |r: &mut Registry, name: &str, help: &str, v: f64| {
        r.register(name, help, ConstGauge::new(v));
    };
    let count = |r: &mut Registry, name: &str, help: &str, v: u64| {
        r.register(name, help, ConstGauge::new(v));
    };
    let (indexed, maps) = service.sizes();
    count(
        &mut r,
        "placemap_index_keyframes",
        "Keyframes in the place indexes",
        indexed as u64,
    );
    count(&mut r, "placemap_maps", "Maps served", maps as u64);
    gauge(
        &mut r,
        "placemap_index_rebuild_seconds",
        "How long the start-up index rebuild took",
        service.opened.0 / 1e3,
    );
    if let Some(space) = service.space() {
        count(
            &mut r,
            "placemap_store_free_bytes",
            "Free bytes on the store's disk",
            space.free_bytes,
        );
        count(
            &mut r,
            "placemap_store_min_free_bytes",
            "The reserve below which writes are refused",
            space.min_free_bytes,
        );
        count(
            &mut r,
            "placemap_store_writable",
            "1 while writes are taken",
            space.writable.into(),
        );
    }
    let engine = Family::<EngineLabels, Gauge>::default();
    engine
        .get_or_create(&EngineLabels {
            asked: service.engine.asked.clone(),
            runs: service.engine.engine.name().to_string(),
        })
        .set(1);
    r.register(
        "placemap_uot_engine",
        "The UOT engine asked for and the one running; they differ on the CPU fallback",
        engine,
    );
    let store = service.store_health();
    let reachable = Family::<Backend, Gauge>::default();
    reachable
        .get_or_create(&Backend {
            backend: store.backend.to_string(),
        })
        .set(store.reachable.into());
    r.register(
        "placemap_store_reachable",
        "1 while the store answered its last call",
        reachable,
    );
    if store.backend == "postgres" {
        let (followed, lag_ms) = service.followed();
        for (name, help, v) in [
            (
                "placemap_store_pool_connections",
                "Database connections open",
                store.pool_size as u64,
            ),
            (
                "placemap_store_pool_available",
                "Database connections idle",
                store.pool_available as u64,
            ),
            (
                "placemap_store_pool_waiting",
                "Calls waiting for a database connection",
                store.pool_waiting as u64,
            ),
            (
                "placemap_store_cache_bytes",
                "Keyframe payloads held in memory",
                store.cache_bytes,
            ),
            (
                "placemap_store_cache_capacity_bytes",
                "The payload cache's budget (store.cache_mib)",
                store.cache_capacity_bytes,
            ),
            (
                "placemap_change_seq",
                "The last change of the shared store this replica applied",
                followed,
            ),
        ] {
            count(&mut r, name, help, v);
        }
        r.register(
            "placemap_store_cache_hits",
            "Payload reads the cache answered",
            ConstCounter::new(store.cache_hits),
        );
        r.register(
            "placemap_store_cache_misses",
            "Payload reads that went to the database",
            ConstCounter::new(store.cache_misses),
        );
        gauge(
            &mut r,
            "placemap_change_lag_seconds",
            "From a change's commit to this replica applying it (the last one)",
            lag_ms as f64 / 1e3,
        );
    }
    anchoring(&mut r, service);
    r
}

/// Anchoring's metrics: its queue, each run's seconds, the closures found.
fn anchoring(r: &mut Registry, service: &MapService) {
    use std::sync::atomic::Ordering;
    let stats = &service.anchor_stats;
    r.register(
        "placemap_anchor_queue",
        "Odometry sessions waiting to be anchored (at the worker's last look)",
        ConstGauge::new(stats.queued.load(Ordering::Relaxed) as u64),
    );
    // re-observed each scrape from every run's seconds (8 bytes a run):
    // the service keeps no Prometheus types
    let seconds = Histogram::new(ANCHOR_SECONDS);
    for s in stats
        .seconds
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
    {
        seconds.observe(*s);
    }
    r.register(
        "placemap_anchor_seconds",
        "How long each anchoring run took",
        seconds,
    );
    let closures = Family::<Closures, Counter>::default();
    for (slot, kind, kept) in [
        (0, "inter", "true"),
        (1, "inter", "false"),
        (2, "intra", "true"),
        (3, "intra", "false"),
    ] {
        closures
            .get_or_create(&Closures {
                kind: kind.into(),
                kept: kept.into(),
            })
            .inc_by(stats.closures[slot].load(Ordering::Relaxed));
    }
    r.register(
        "placemap_loop_closures",
        "Loop closures anchoring verified, by kind (inter-session or intra) and whether kept",
        closures,
    );
}

/// Anchoring runs' buckets (seconds): a short session to a city drive.
const ANCHOR_SECONDS: [f64; 10] = [0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 180.0, 600.0, 1800.0];

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Closures {
    kind: String,
    kept: String,
}
