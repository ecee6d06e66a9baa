//! What both transports share: the open service, the batcher, the
//! metrics, and the permits that bound CPU-heavy work. Each operation a
//! transport serves is one call here or one call of the service; the
//! transports translate their messages and nothing more.

use std::sync::Arc;

use tokio::task::JoinSet;

use super::batcher::Batcher;
use super::config::ServerConfig;
use super::metrics::Metrics;
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::service::{MapService, Relocalization, Relocalized, ScanBytes, UploadSummary};

/// What both transports share.
pub struct App {
    pub service: Arc<MapService>,
    pub batcher: Batcher,
    pub metrics: Arc<Metrics>,
    pub config: ServerConfig,
    /// Permits for CPU-heavy work, `max_inflight` of them.
    inflight: Arc<tokio::sync::Semaphore>,
}

impl App {
    /// Opens the store (rebuilding the indexes) and starts the batcher.
    pub fn open(config: ServerConfig) -> Result<App> {
        let service = Arc::new(MapService::open_from(
            &config.store,
            &config.data,
            &config.service,
        )?);
        service.follow();
        service.start_anchoring()?;
        tracing::info!(
            store = %service.store_health().backend,
            keyframes = service.opened.1,
            rebuild_ms = service.opened.0,
            "store open"
        );
        let metrics = Arc::new(Metrics::default());
        let batcher = Batcher::start(service.clone(), &config.batch, metrics.clone())?;
        Ok(App {
            service,
            batcher,
            metrics,
            inflight: Arc::new(tokio::sync::Semaphore::new(config.max_inflight.max(1))),
            config,
        })
    }

    /// Runs service work off the async runtime, within the request
    /// deadline, if a permit is free (429 / RESOURCE_EXHAUSTED if not). The
    /// permit goes with the work, so a request that timed out still counts
    /// until its work ends. Every CPU- or disk-heavy step of a request goes
    /// through here or [`App::run_queued`]: parsing a scan body, reading
    /// the store, preparing a keyframe.
    pub async fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let permit = self.inflight.clone().try_acquire_owned().map_err(|_| {
            Error::Exhausted(format!(
                "{} requests are computing: retry with backoff",
                self.config.max_inflight
            ))
        })?;
        self.execute(permit, f).await
    }

    /// As [`App::run`], but waits (within the deadline) for a permit: an
    /// upload stream's keyframes, which push back on the stream instead of
    /// failing it. However many streams, at most `max_inflight` keyframes
    /// compute at once.
    pub async fn run_queued<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let permit = tokio::time::timeout(
            self.config.request_timeout(),
            self.inflight.clone().acquire_owned(),
        )
        .await
        .map_err(|_| {
            Error::Exhausted(format!(
                "waited {} ms for one of {} permits: retry with backoff",
                self.config.request_timeout_ms, self.config.max_inflight
            ))
        })?
        .map_err(|_| Error::Unavailable("the server is shutting down".into()))?;
        self.execute(permit, f).await
    }

    async fn execute<T: Send + 'static>(
        &self,
        permit: tokio::sync::OwnedSemaphorePermit,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let metrics = self.metrics.clone();
        metrics.inflight(true);
        let work = tokio::task::spawn_blocking(move || {
            let out = f();
            metrics.inflight(false);
            drop(permit);
            out
        });
        tokio::time::timeout(self.config.request_timeout(), work)
            .await
            .map_err(|_| Error::DeadlineExceeded("the request ran past its deadline".into()))?
            .map_err(|e| Error::Internal(format!("a request's worker failed: {e}")))?
    }

    /// A relocalization, for both transports: the scan read under a
    /// permit, then queued in the batcher, within the request deadline.
    pub async fn relocalize(&self, request: Relocalization<ScanBytes>) -> Result<Relocalized> {
        let s = self.service.clone();
        let request = self.run(move || request.read(&s)).await?;
        tokio::time::timeout(
            self.config.request_timeout(),
            self.batcher.relocalize(request),
        )
        .await
        .map_err(|_| Error::DeadlineExceeded("the request ran past its deadline".into()))?
    }

    /// An upload stream, for any transport: the session opened, then each
    /// keyframe its id taken in stream order and prepared, at most
    /// `upload_concurrency` at once and each under a permit; the stream's
    /// clean end completes the session. Every step queues for a permit
    /// rather than failing, so a mapping job's stream pushes back instead.
    /// Any error ends the upload and leaves the session incomplete (never
    /// indexed); a transport's own errors (`E`) pass through as they are.
    pub async fn upload<E: From<Error>>(
        self: &Arc<Self>,
        map: String,
        source: String,
        frame: crate::store::Frame,
        mut keyframes: impl futures_util::Stream<Item = std::result::Result<UploadItem, E>> + Unpin,
    ) -> std::result::Result<UploadSummary, E> {
        use futures_util::StreamExt;
        let s = self.service.clone();
        let mut upload = self
            .run_queued(move || s.start_upload_in(&map, &source, frame))
            .await?;
        let limit = self.config.upload_concurrency.max(1);
        let mut running: JoinSet<Result<()>> = JoinSet::new();
        let joined = |done: std::result::Result<Result<()>, tokio::task::JoinError>| {
            done.map_err(|e| Error::Internal(format!("an upload task failed: {e}")))
                .and_then(|r| r)
        };
        while let Some(item) = keyframes.next().await {
            let (scan, pose, time) = item?;
            while running.len() >= limit {
                if let Some(done) = running.join_next().await {
                    joined(done)?;
                }
            }
            // the id is taken here, in stream order; off the runtime, since
            // a database's id is a round trip (sled's comes from memory)
            let s = self.service.clone();
            let slot = tokio::task::spawn_blocking(move || s.reserve_keyframe())
                .await
                .map_err(|e| Error::Internal(format!("reserving a keyframe id: {e}")))??;
            let keyframe = upload.keyframe(slot);
            let app = self.clone();
            running.spawn(async move {
                app.run_queued(move || keyframe.add(&scan, pose, time))
                    .await?;
                app.metrics.keyframe_ingested();
                Ok(())
            });
        }
        while let Some(done) = running.join_next().await {
            joined(done)?;
        }
        // queued, not refused: the stream's keyframes are in, and a busy
        // server must not throw the upload away at its last step
        Ok(self.run_queued(move || upload.finish()).await?)
    }

    /// Whether the server can answer every kind of request: the store is
    /// open and its indexes built (both before it listens), and the
    /// relocalization workers are alive.
    pub fn ready(&self) -> Result<String> {
        let workers = self.metrics.workers();
        if workers == 0 {
            return Err(Error::Unavailable(
                "not ready: the relocalization workers have stopped".into(),
            ));
        }
        let (keyframes, maps) = self.service.sizes();
        // reads are still served on a full disk, so the server stays ready
        // and a replica whose database went away serves its loaded maps
        // from memory: leaving the load balancer would take those away too
        let store = self.service.store_health();
        let writes = if self.service.space().is_some_and(|s| !s.writable) {
            "; writes refused: the store's disk is full"
        } else if !store.reachable {
            "; writes refused: the database does not answer"
        } else {
            ""
        };
        let engine = &self.service.engine;
        let uot = match &engine.fallback {
            None => format!("; UOT on {}", engine.runs),
            Some(why) => format!(
                "; UOT on {}, the CPU fallback: {} was asked for ({why})",
                engine.runs, engine.asked
            ),
        };
        Ok(format!(
            "ready: {maps} maps, {keyframes} indexed keyframes, {workers} relocalization workers{uot}{writes}"
        ))
    }
}

/// One keyframe of an upload stream, as a transport read it: its scan,
/// its LiDAR pose in the map frame, and its time.
pub type UploadItem = (ScanBytes, Pose, f64);

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn work_beyond_max_inflight_is_refused_and_deadlines_hold() {
        let dir = tempfile::tempdir().unwrap();
        let config = ServerConfig {
            data: dir.path().to_path_buf(),
            max_inflight: 1,
            request_timeout_ms: 200,
            ..Default::default()
        };
        let app = Arc::new(App::open(config).unwrap());
        let (started_tx, started) = std::sync::mpsc::channel();
        let slow = {
            let app = app.clone();
            tokio::spawn(async move {
                app.run(move || {
                    let _ = started_tx.send(());
                    std::thread::sleep(Duration::from_millis(400));
                    Ok(1)
                })
                .await
            })
        };
        started.recv().unwrap();
        // the permit is taken: a second request is refused at once
        let refused = app.run(|| Ok(2)).await;
        assert!(matches!(refused, Err(Error::Exhausted(_))), "{refused:?}");
        // the first ran past its 200 ms deadline
        let late = slow.await.unwrap();
        assert!(matches!(late, Err(Error::DeadlineExceeded(_))), "{late:?}");
        // its permit comes back when its work ends (400 ms in)
        std::thread::sleep(Duration::from_millis(1000));
        assert_eq!(app.run(|| Ok(3)).await.unwrap(), 3);
    }
}
