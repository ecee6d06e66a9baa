//! Prometheus metrics, in the text exposition format, without a client
//! crate: a few counters and fixed-bucket histograms are all `/metrics`
//! needs, and writing them is shorter than wiring a registry.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;

use crate::service::MapService;

/// Latency buckets (seconds): from a health check to a slow batch.
const LATENCY: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
const BATCH: [f64; 8] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];

#[derive(Clone)]
struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Histogram {
        Histogram {
            bounds,
            counts: vec![0; bounds.len()],
            sum: 0.0,
            count: 0,
        }
    }

    fn observe(&mut self, v: f64) {
        for (b, c) in self.bounds.iter().zip(&mut self.counts) {
            if v <= *b {
                *c += 1;
            }
        }
        self.sum += v;
        self.count += 1;
    }

    fn write(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (b, c) in self.bounds.iter().zip(&self.counts) {
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {c}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

#[derive(Default)]
struct Inner {
    /// (transport, operation, status) → requests.
    requests: BTreeMap<(&'static str, String, String), u64>,
    /// (transport, operation) → latency.
    latency: BTreeMap<(&'static str, String), Histogram>,
    batches: Option<Histogram>,
    keyframes_ingested: u64,
    /// Blocking work running under the `max_inflight` permits, and the
    /// most at once since start.
    inflight: usize,
    inflight_peak: usize,
    /// Relocalization batches that panicked (answered 500 / INTERNAL).
    batch_panics: u64,
    /// Batcher workers alive.
    workers: usize,
}

/// A gauge one up (`true`) or one down.
fn step(gauge: &mut usize, up: bool) {
    if up {
        *gauge += 1;
    } else {
        *gauge = gauge.saturating_sub(1);
    }
}

/// The server's counters, shared by both transports and the batcher.
#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
}

impl Metrics {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// One finished request.
    pub fn observe(&self, transport: &'static str, op: &str, status: &str, seconds: f64) {
        let mut m = self.lock();
        *m.requests
            .entry((transport, op.to_string(), status.to_string()))
            .or_default() += 1;
        m.latency
            .entry((transport, op.to_string()))
            .or_insert_with(|| Histogram::new(&LATENCY))
            .observe(seconds);
    }

    pub fn observe_batch(&self, size: usize) {
        self.lock()
            .batches
            .get_or_insert_with(|| Histogram::new(&BATCH))
            .observe(size as f64);
    }

    pub fn keyframe_ingested(&self) {
        self.lock().keyframes_ingested += 1;
    }

    /// Blocking work started (`true`) or ended under a permit.
    pub fn inflight(&self, started: bool) {
        let mut m = self.lock();
        step(&mut m.inflight, started);
        m.inflight_peak = m.inflight_peak.max(m.inflight);
    }

    pub fn batch_panicked(&self) {
        self.lock().batch_panics += 1;
    }

    pub fn batch_panics(&self) -> u64 {
        self.lock().batch_panics
    }

    /// A batcher worker started (`true`) or stopped.
    pub fn worker(&self, started: bool) {
        step(&mut self.lock().workers, started);
    }

    /// Batcher workers alive.
    pub fn workers(&self) -> usize {
        self.lock().workers
    }

    /// The exposition text, with the service's sizes read now.
    pub fn render(&self, service: &MapService) -> String {
        let m = self.lock();
        let mut out = String::new();
        out.push_str(
            "# HELP placemap_requests_total Requests by transport, operation and status.\n",
        );
        out.push_str("# TYPE placemap_requests_total counter\n");
        for ((t, op, status), n) in &m.requests {
            let _ = writeln!(
                out,
                "placemap_requests_total{{transport=\"{t}\",op=\"{op}\",status=\"{status}\"}} {n}"
            );
        }
        out.push_str("# HELP placemap_request_duration_seconds Request latency.\n");
        out.push_str("# TYPE placemap_request_duration_seconds histogram\n");
        for ((t, op), h) in &m.latency {
            h.write(
                &mut out,
                "placemap_request_duration_seconds",
                &format!("transport=\"{t}\",op=\"{op}\""),
            );
        }
        out.push_str(
            "# HELP placemap_relocalize_batch_size Requests a relocalization batch held.\n",
        );
        out.push_str("# TYPE placemap_relocalize_batch_size histogram\n");
        m.batches
            .clone()
            .unwrap_or_else(|| Histogram::new(&BATCH))
            .write(&mut out, "placemap_relocalize_batch_size", "");
        let (indexed, maps) = service.sizes();
        let one =
            |out: &mut String, name: &str, kind: &str, help: &str, v: &dyn std::fmt::Display| {
                let _ = writeln!(
                    out,
                    "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {v}"
                );
            };
        one(
            &mut out,
            "placemap_index_keyframes",
            "gauge",
            "Keyframes in the place indexes.",
            &indexed,
        );
        one(&mut out, "placemap_maps", "gauge", "Maps served.", &maps);
        one(
            &mut out,
            "placemap_keyframes_ingested_total",
            "counter",
            "Keyframes acknowledged since start.",
            &m.keyframes_ingested,
        );
        one(
            &mut out,
            "placemap_inflight",
            "gauge",
            "Blocking requests computing under the max_inflight permits.",
            &m.inflight,
        );
        one(
            &mut out,
            "placemap_inflight_peak",
            "gauge",
            "The most blocking requests computing at once since start.",
            &m.inflight_peak,
        );
        one(
            &mut out,
            "placemap_batch_panics_total",
            "counter",
            "Relocalization batches that panicked.",
            &m.batch_panics,
        );
        one(
            &mut out,
            "placemap_batcher_workers",
            "gauge",
            "Relocalization workers alive.",
            &m.workers,
        );
        one(
            &mut out,
            "placemap_index_rebuild_seconds",
            "gauge",
            "How long the start-up index rebuild took.",
            &(service.opened.0 / 1e3),
        );
        if let Some(space) = service.space() {
            one(
                &mut out,
                "placemap_store_free_bytes",
                "gauge",
                "Free bytes on the store's disk.",
                &space.free_bytes,
            );
            one(
                &mut out,
                "placemap_store_min_free_bytes",
                "gauge",
                "The reserve below which writes are refused.",
                &space.min_free_bytes,
            );
            one(
                &mut out,
                "placemap_store_writable",
                "gauge",
                "1 while writes are taken.",
                &u8::from(space.writable),
            );
        }
        let store = service.store_health();
        let (followed, lag_ms) = service.followed();
        let labelled = format!("backend=\"{}\"", store.backend);
        let _ = writeln!(
            out,
            "# HELP placemap_store_reachable 1 while the store answered its last call.\n\
             # TYPE placemap_store_reachable gauge\nplacemap_store_reachable{{{labelled}}} {}",
            u8::from(store.reachable)
        );
        if store.backend == "postgres" {
            for (name, kind, help, v) in [
                (
                    "placemap_store_pool_connections",
                    "gauge",
                    "Database connections open.",
                    store.pool_size as u64,
                ),
                (
                    "placemap_store_pool_available",
                    "gauge",
                    "Database connections idle.",
                    store.pool_available as u64,
                ),
                (
                    "placemap_store_pool_waiting",
                    "gauge",
                    "Calls waiting for a database connection.",
                    store.pool_waiting as u64,
                ),
                (
                    "placemap_store_cache_bytes",
                    "gauge",
                    "Keyframe payloads held in memory.",
                    store.cache_bytes,
                ),
                (
                    "placemap_store_cache_capacity_bytes",
                    "gauge",
                    "The payload cache's budget (store.cache_mib).",
                    store.cache_capacity_bytes,
                ),
                (
                    "placemap_store_cache_hits_total",
                    "counter",
                    "Payload reads the cache answered.",
                    store.cache_hits,
                ),
                (
                    "placemap_store_cache_misses_total",
                    "counter",
                    "Payload reads that went to the database.",
                    store.cache_misses,
                ),
                (
                    "placemap_change_seq",
                    "gauge",
                    "The last change of the shared store this replica applied.",
                    followed,
                ),
            ] {
                one(&mut out, name, kind, help, &v);
            }
            one(
                &mut out,
                "placemap_change_lag_seconds",
                "gauge",
                "From a change's commit to this replica applying it (the last one).",
                &(lag_ms as f64 / 1e3),
            );
        }
        out
    }
}
