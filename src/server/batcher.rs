//! The relocalization batcher: concurrent `Relocalize` requests, from
//! either transport, wait a short window and then run as one batch, so
//! their candidates share one UOT call (the solver is fastest on big
//! batches) and the CPU stays on one batch at a time instead of thrashing
//! between many.
//!
//! Workers are plain threads that run each batch inside the configured
//! rayon pool, off the async runtime: health checks never wait behind UOT.
//! A batch that panics is caught: its requests are answered 500 /
//! INTERNAL and the worker goes on (two panics once left relocalization
//! answering UNAVAILABLE while `/readyz` said ready). Should a worker
//! stop all the same, `/readyz` counts the live ones.

use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::sync::oneshot;

use super::metrics::Metrics;
use crate::error::{Error, Result};
use crate::service::{MapService, Relocalization, Relocalized};

/// Batching knobs (`[batch]` in the config file).
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BatchConfig {
    /// How long the first request of a batch waits for company (ms).
    pub window_ms: f64,
    /// Requests a batch takes at most.
    pub max_batch: usize,
    /// Requests that may wait; more are refused (RESOURCE_EXHAUSTED / 429).
    pub queue: usize,
    /// Batches in flight at once; while one computes, the next gathers.
    pub workers: usize,
    /// Threads of the compute pool (0: one a core).
    pub threads: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig {
            window_ms: 2.0,
            max_batch: 8,
            queue: 256,
            workers: 2,
            threads: 0,
        }
    }
}

struct Job {
    request: Relocalization,
    queued: Instant,
    reply: oneshot::Sender<Result<Relocalized>>,
}

/// The handle transports call.
pub struct Batcher {
    tx: SyncSender<Job>,
}

/// What a worker runs a batch with: the service's
/// [`MapService::relocalize_batch`], or a stand-in in the tests.
pub type Solve = dyn Fn(Vec<Relocalization>) -> Vec<Result<Relocalized>> + Send + Sync;

/// Counts a worker alive from its start to its end, however it ends.
struct Alive(Arc<Metrics>);

impl Alive {
    fn new(metrics: Arc<Metrics>) -> Alive {
        metrics.worker(true);
        Alive(metrics)
    }
}

impl Drop for Alive {
    fn drop(&mut self) {
        self.0.worker(false);
    }
}

impl Batcher {
    /// Starts the workers over `service`.
    pub fn start(
        service: Arc<MapService>,
        config: &BatchConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Batcher> {
        let solve: Arc<Solve> = Arc::new(move |r| service.relocalize_batch(r));
        Batcher::start_with(solve, config, metrics)
    }

    /// Starts the workers over `solve`.
    pub fn start_with(
        solve: Arc<Solve>,
        config: &BatchConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Batcher> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Job>(config.queue.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let pool = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(config.threads)
                .thread_name(|i| format!("placemap-compute-{i}"))
                .build()
                .map_err(|e| Error::Internal(format!("compute pool: {e}")))?,
        );
        let window = Duration::from_secs_f64(config.window_ms.max(0.0) / 1e3);
        let max = config.max_batch.max(1);
        for w in 0..config.workers.max(1) {
            let (rx, solve, pool, metrics) =
                (rx.clone(), solve.clone(), pool.clone(), metrics.clone());
            let alive = Alive::new(metrics.clone());
            std::thread::Builder::new()
                .name(format!("placemap-batcher-{w}"))
                .spawn(move || {
                    let _alive = alive;
                    worker(&rx, &*solve, &pool, &metrics, window, max)
                })
                .map_err(|e| Error::Internal(format!("batcher thread: {e}")))?;
        }
        Ok(Batcher { tx })
    }

    /// Queues one request and waits for its answer.
    pub async fn relocalize(&self, request: Relocalization) -> Result<Relocalized> {
        let (reply, answer) = oneshot::channel();
        let job = Job {
            request,
            queued: Instant::now(),
            reply,
        };
        self.tx.try_send(job).map_err(|e| match e {
            TrySendError::Full(_) => {
                Error::Exhausted("the relocalization queue is full; retry with backoff".into())
            }
            TrySendError::Disconnected(_) => Error::Unavailable("the batcher has stopped".into()),
        })?;
        answer
            .await
            .map_err(|_| Error::Internal("the batcher dropped the request".into()))?
    }
}

/// Gathers a batch (the first job, then whatever arrives within the
/// window, up to `max`), runs it, answers, and loops until the channel closes.
fn worker(
    rx: &Mutex<Receiver<Job>>,
    solve: &Solve,
    pool: &rayon::ThreadPool,
    metrics: &Metrics,
    window: Duration,
    max: usize,
) {
    loop {
        let mut jobs = Vec::with_capacity(max);
        {
            // one worker gathers at a time; the others compute meanwhile
            let rx = rx.lock().unwrap_or_else(|e| e.into_inner());
            let Ok(first) = rx.recv() else { return };
            jobs.push(first);
            let until = Instant::now() + window;
            while jobs.len() < max {
                let left = until.saturating_duration_since(Instant::now());
                match rx.recv_timeout(left) {
                    Ok(j) => jobs.push(j),
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            }
        }
        // a caller that gave up (deadline, disconnect) costs nothing more
        jobs.retain(|j| !j.reply.is_closed());
        if jobs.is_empty() {
            continue;
        }
        let started = Instant::now();
        let waits: Vec<f64> = jobs
            .iter()
            .map(|j| started.duration_since(j.queued).as_secs_f64() * 1e3)
            .collect();
        let (requests, replies): (Vec<_>, Vec<_>) =
            jobs.into_iter().map(|j| (j.request, j.reply)).unzip();
        metrics.observe_batch(requests.len());
        tracing::debug!(batch = requests.len(), "relocalization batch");
        let n = requests.len();
        let run = std::panic::AssertUnwindSafe(|| pool.install(|| solve(requests)));
        let answers = std::panic::catch_unwind(run).unwrap_or_else(|panic| {
            let why = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            tracing::error!(batch = n, panic = %why, "a relocalization batch panicked");
            metrics.batch_panicked();
            (0..n)
                .map(|_| {
                    Err(Error::Internal(format!(
                        "the relocalization batch failed: {why}"
                    )))
                })
                .collect()
        });
        for ((answer, reply), wait) in answers.into_iter().zip(replies).zip(waits) {
            let answer = answer.map(|mut r| {
                r.timings_ms.queue_ms = wait;
                r.timings_ms.total_ms += wait;
                r
            });
            let _ = reply.send(answer);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(map: &str) -> Relocalization {
        Relocalization {
            map: map.into(),
            cloud: crate::cloud::PointCloud::from_points(vec![[1.0, 0.0, 0.0]]),
            k: None,
            prior: None,
            sensor: None,
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_panicking_batch_leaves_the_workers_alive() {
        let metrics = Arc::new(Metrics::default());
        let solve: Arc<Solve> = Arc::new(|requests: Vec<Relocalization>| {
            if requests.iter().any(|r| r.map == "panic") {
                panic!("a stand-in fault");
            }
            requests
                .iter()
                .map(|r| Err(Error::NotFound(r.map.clone())))
                .collect()
        });
        let config = BatchConfig {
            workers: 2,
            window_ms: 0.0,
            max_batch: 1,
            ..Default::default()
        };
        let batcher = Batcher::start_with(solve, &config, metrics.clone()).unwrap();
        assert_eq!(metrics.workers(), 2);
        // more panics than workers: each is answered, none kills a worker
        for _ in 0..5 {
            let e = batcher.relocalize(request("panic")).await.unwrap_err();
            assert!(matches!(e, Error::Internal(_)), "{e:?}");
            assert!(e.to_string().contains("a stand-in fault"), "{e}");
        }
        let e = batcher.relocalize(request("fine")).await.unwrap_err();
        assert!(matches!(e, Error::NotFound(ref m) if m == "fine"), "{e:?}");
        assert_eq!(metrics.workers(), 2);
        assert_eq!(metrics.batch_panics(), 5);
    }
}
