//! gRPC (tonic, `proto/placemap.proto`), with `grpc.health.v1` and server
//! reflection beside it. Like REST, it only translates to the service.

use std::future::Future;
use std::sync::Arc;
use std::time::Instant;

use tonic::{Code, Request, Response, Status, Streaming};

use super::auth::{AuthConfig, Denied, grpc_access};
use super::{App, UploadItem};
use crate::descriptor::DescriptorKind;
use crate::error::{Error, Result};
use crate::io::Format;
use crate::pose::Pose;
use crate::sensor::SensorPreset;
use crate::service::{self, Paging, Prior, Relocalization, ScanBytes};
use crate::store::Frame;

/// The generated messages, server and client.
pub mod pb {
    tonic::include_proto!("placemap.v1");
    /// For server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("placemap_descriptor");
}

use pb::placemap_server::{Placemap, PlacemapServer};
use pb::upload_session_request::Item;

/// The status an error means on the wire, once for gRPC.
pub fn status_of(e: &Error) -> Status {
    let code = match e {
        Error::InvalidArgument(_) | Error::Malformed { .. } | Error::Unsupported { .. } => {
            Code::InvalidArgument
        }
        Error::NotFound(_) => Code::NotFound,
        Error::AlreadyExists(_) => Code::AlreadyExists,
        Error::Conflict(_) => Code::FailedPrecondition,
        Error::Exhausted(_) | Error::StorageFull(_) => Code::ResourceExhausted,
        Error::Unavailable(_) => Code::Unavailable,
        Error::DeadlineExceeded(_) => Code::DeadlineExceeded,
        Error::Io { .. }
        | Error::Store(_)
        | Error::Model(_)
        | Error::Internal(_)
        | Error::SchemaTooNew { .. } => Code::Internal,
    };
    Status::new(code, e.to_string())
}

/// tonic reports a message over the size limit as OUT_OF_RANGE; gRPC's
/// own convention, and our contract, is RESOURCE_EXHAUSTED.
fn size_status(s: Status) -> Status {
    if s.code() == Code::OutOfRange {
        Status::resource_exhausted(s.message().to_string())
    } else {
        s
    }
}

fn pose_of(p: Option<&pb::Pose>, what: &str) -> Result<Pose> {
    let p = p.ok_or_else(|| Error::InvalidArgument(format!("{what}: a pose is required")))?;
    Pose::from_numbers(&p.m, what)
}

fn pb_pose(m: [f64; 12]) -> pb::Pose {
    pb::Pose { m: m.to_vec() }
}

/// A scan message, unread: its bytes are parsed under a permit, off the
/// runtime ([`App::run`]).
fn scan_of(s: Option<pb::Scan>) -> Result<ScanBytes> {
    let s = s.ok_or_else(|| Error::InvalidArgument("a scan is required".into()))?;
    Ok(ScanBytes {
        format: Format::from_media(&s.format)?,
        bytes: s.data.into(),
    })
}

/// proto3 cannot tell an unset number from zero: zero is "the service's
/// default".
fn unset_if_zero<T: Default + PartialEq>(v: T) -> Option<T> {
    (v != T::default()).then_some(v)
}

/// A relocalization request as the transports hand it on: every check of
/// the wire message in one place (public for the protobuf fuzz target).
/// A radius of 0 is unset (the service's default); a negative or
/// non-finite one is refused by the service, as REST's is.
pub fn relocalize_request(r: pb::RelocalizeRequest) -> Result<Relocalization<ScanBytes>> {
    let cloud = scan_of(r.scan)?;
    let prior = match &r.prior {
        None => None,
        Some(p) => Some(Prior {
            pose: pose_of(p.pose.as_ref(), "prior")?,
            radius: unset_if_zero(p.radius),
        }),
    };
    Ok(Relocalization {
        map: r.map,
        cloud,
        k: unset_if_zero(r.k as usize),
        prior,
        sensor: sensor_of(&r.sensor)?,
    })
}

/// A request's sensor: empty is unset (the scan tells).
fn sensor_of(name: &str) -> Result<Option<SensorPreset>> {
    (!name.is_empty())
        .then(|| SensorPreset::named(name))
        .transpose()
}

/// A query's stages, both ways: the server sends them, the CLI and the
/// benchmarks read them back as the service's own.
impl From<&service::QueryTimingsMs> for pb::QueryTimings {
    fn from(t: &service::QueryTimingsMs) -> Self {
        pb::QueryTimings {
            ground_ms: t.ground_ms,
            describe_ms: t.describe_ms,
            index_ms: t.index_ms,
            read_ms: t.read_ms,
            total_ms: t.total_ms,
        }
    }
}

impl From<&pb::QueryTimings> for service::QueryTimingsMs {
    fn from(t: &pb::QueryTimings) -> Self {
        service::QueryTimingsMs {
            ground_ms: t.ground_ms,
            describe_ms: t.describe_ms,
            index_ms: t.index_ms,
            read_ms: t.read_ms,
            total_ms: t.total_ms,
        }
    }
}

fn pb_seen(s: service::SensorSeen) -> pb::SensorSeen {
    pb::SensorSeen {
        sensor: s.sensor.name().to_string(),
        inferred: s.inferred,
        beams: s.beams as u32,
        horizontal_fov_deg: s.horizontal_fov_deg,
        azimuth_centre_deg: s.azimuth_centre_deg,
        vertical_top_deg: s.vertical_fov_deg[0],
        vertical_bottom_deg: s.vertical_fov_deg[1],
        partial: s.partial,
    }
}

/// The `n`th keyframe of an upload stream, checked: its scan and pose.
pub fn keyframe_upload(kf: pb::KeyframeUpload, n: usize) -> Result<UploadItem> {
    let pose = pose_of(kf.pose.as_ref(), &format!("keyframe {n}"))?;
    let scan =
        scan_of(kf.scan).map_err(|e| Error::InvalidArgument(format!("keyframe {n}: {e}")))?;
    Ok((scan, pose, kf.time))
}

/// A query's scan, k and sensor, checked.
pub fn query_request(r: pb::QueryRequest) -> Result<QueryParts> {
    Ok((
        r.map,
        scan_of(r.scan)?,
        unset_if_zero(r.k as usize),
        sensor_of(&r.sensor)?,
    ))
}

/// A query's map, scan, k and sensor.
pub type QueryParts = (String, ScanBytes, Option<usize>, Option<SensorPreset>);

fn pb_map(m: service::MapSummary) -> pb::Map {
    pb::Map {
        name: m.name,
        sensor: m.sensor,
        created: m.created,
        indexed_keyframes: m.indexed_keyframes as u64,
        descriptor: m.params.descriptor.kind().name().to_string(),
    }
}

fn pb_session(map: &str, s: service::Session) -> pb::Session {
    let frame = match s.frame {
        Frame::Map => pb::Frame::Map,
        Frame::Odometry => pb::Frame::Odometry,
    };
    pb::Session {
        id: s.id,
        map: map.to_string(),
        source: s.source,
        created: s.created,
        keyframes: s.keyframes,
        complete: s.complete,
        frame: frame as i32,
        anchor: s.anchor.map(|a| pb::Anchor {
            state: a.state.name().to_string(),
            loop_closures: a.loop_closures,
            inter_session: a.inter_session,
            intra_session: a.intra_session,
            map_from_session: a.map_from_session.map(|m| pb::Pose { m: m.to_vec() }),
            reason: a.reason.unwrap_or_default(),
            seconds: a.seconds,
            runs: a.runs,
        }),
    }
}

/// A start message's frame, or INVALID_ARGUMENT naming the allowed ones.
fn frame_of(frame: i32) -> Result<Frame> {
    match pb::Frame::try_from(frame) {
        Ok(pb::Frame::Map) => Ok(Frame::Map),
        Ok(pb::Frame::Odometry) => Ok(Frame::Odometry),
        Err(_) => Err(Error::InvalidArgument(format!(
            "frame {frame}: one of FRAME_MAP (0), FRAME_ODOMETRY (1)"
        ))),
    }
}

fn paging(limit: u32, cursor: &str) -> Paging {
    Paging::new(
        unset_if_zero(limit as usize),
        (!cursor.is_empty()).then_some(cursor),
    )
}

pub struct GrpcService {
    app: Arc<App>,
}

impl GrpcService {
    /// Runs service work through [`App::run`] (a client's own
    /// `grpc-timeout` is enforced by tonic around it).
    async fn blocking<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> std::result::Result<T, Status> {
        self.app.run(f).await.map_err(Status::from)
    }

    /// Counts and times one call.
    async fn observed<T>(
        &self,
        op: &str,
        f: impl Future<Output = std::result::Result<T, Status>>,
    ) -> std::result::Result<Response<T>, Status> {
        let t = Instant::now();
        let out = f.await;
        let code = match &out {
            Ok(_) => "OK".to_string(),
            Err(s) => format!("{:?}", s.code()),
        };
        self.app
            .metrics
            .observe("grpc", op, &code, t.elapsed().as_secs_f64());
        out.map(Response::new)
    }
}

#[tonic::async_trait]
impl Placemap for GrpcService {
    async fn create_map(
        &self,
        r: Request<pb::CreateMapRequest>,
    ) -> std::result::Result<Response<pb::Map>, Status> {
        let r = r.into_inner();
        self.observed("CreateMap", async {
            let s = self.app.service.clone();
            let descriptor = match r.descriptor.as_str() {
                "" => None,
                d => Some(DescriptorKind::parse(d)?),
            };
            let sensor = unset_if_zero(r.sensor);
            Ok(pb_map(
                self.blocking(move || s.create_map_with(&r.name, sensor.as_deref(), descriptor))
                    .await?,
            ))
        })
        .await
    }

    async fn list_maps(
        &self,
        r: Request<pb::ListMapsRequest>,
    ) -> std::result::Result<Response<pb::ListMapsResponse>, Status> {
        let r = r.into_inner();
        self.observed("ListMaps", async {
            let page = self.app.service.maps_page(&paging(r.limit, &r.cursor))?;
            Ok(pb::ListMapsResponse {
                maps: page.items.into_iter().map(pb_map).collect(),
                next_cursor: page.next_cursor.unwrap_or_default(),
            })
        })
        .await
    }

    async fn get_map(
        &self,
        r: Request<pb::GetMapRequest>,
    ) -> std::result::Result<Response<pb::Map>, Status> {
        let r = r.into_inner();
        self.observed("GetMap", async {
            Ok(pb_map(self.app.service.map(&r.name)?))
        })
        .await
    }

    async fn delete_map(
        &self,
        r: Request<pb::DeleteMapRequest>,
    ) -> std::result::Result<Response<pb::DeleteMapResponse>, Status> {
        let r = r.into_inner();
        self.observed("DeleteMap", async {
            let s = self.app.service.clone();
            self.blocking(move || s.delete_map(&r.name)).await?;
            Ok(pb::DeleteMapResponse {})
        })
        .await
    }

    async fn upload_session(
        &self,
        r: Request<Streaming<pb::UploadSessionRequest>>,
    ) -> std::result::Result<Response<pb::UploadSummary>, Status> {
        let stream = r.into_inner();
        self.observed("UploadSession", self.upload(stream)).await
    }

    async fn list_sessions(
        &self,
        r: Request<pb::ListSessionsRequest>,
    ) -> std::result::Result<Response<pb::ListSessionsResponse>, Status> {
        let r = r.into_inner();
        self.observed("ListSessions", async {
            let s = self.app.service.clone();
            let map = r.map.clone();
            let page = self
                .blocking(move || s.sessions_page(&map, &paging(r.limit, &r.cursor)))
                .await?;
            Ok(pb::ListSessionsResponse {
                sessions: page
                    .items
                    .into_iter()
                    .map(|s| pb_session(&r.map, s))
                    .collect(),
                next_cursor: page.next_cursor.unwrap_or_default(),
            })
        })
        .await
    }

    async fn get_session(
        &self,
        r: Request<pb::GetSessionRequest>,
    ) -> std::result::Result<Response<pb::Session>, Status> {
        let r = r.into_inner();
        self.observed("GetSession", async {
            let s = self.app.service.clone();
            let map = r.map.clone();
            let found = self.blocking(move || s.session(&map, r.id)).await?;
            Ok(pb_session(&r.map, found.into()))
        })
        .await
    }

    async fn anchor_session(
        &self,
        r: Request<pb::AnchorSessionRequest>,
    ) -> std::result::Result<Response<pb::Session>, Status> {
        let r = r.into_inner();
        self.observed("AnchorSession", async {
            let s = self.app.service.clone();
            let map = r.map.clone();
            let queued = self.blocking(move || s.request_anchor(&map, r.id)).await?;
            Ok(pb_session(&r.map, queued.into()))
        })
        .await
    }

    async fn list_loop_closures(
        &self,
        r: Request<pb::ListLoopClosuresRequest>,
    ) -> std::result::Result<Response<pb::ListLoopClosuresResponse>, Status> {
        let r = r.into_inner();
        self.observed("ListLoopClosures", async {
            let s = self.app.service.clone();
            let session = (r.session != 0).then_some(r.session);
            let page = self
                .blocking(move || s.loop_closures(&r.map, session, &paging(r.limit, &r.cursor)))
                .await?;
            Ok(pb::ListLoopClosuresResponse {
                loop_closures: page
                    .items
                    .into_iter()
                    .map(|c| pb::LoopClosure {
                        from: c.from,
                        to: c.to,
                        kind: c.kind,
                        relative: Some(pb::Pose {
                            m: c.relative.to_vec(),
                        }),
                        confidence: c.confidence,
                        kept: c.kept,
                    })
                    .collect(),
                next_cursor: page.next_cursor.unwrap_or_default(),
            })
        })
        .await
    }

    async fn get_keyframe(
        &self,
        r: Request<pb::GetKeyframeRequest>,
    ) -> std::result::Result<Response<pb::Keyframe>, Status> {
        let r = r.into_inner();
        self.observed("GetKeyframe", async {
            let s = self.app.service.clone();
            let k = self
                .blocking(move || s.keyframe_with(&r.map, r.id, r.verify))
                .await?;
            Ok(pb::Keyframe {
                id: k.id,
                session: k.session,
                pose: Some(pb_pose(k.pose)),
                time: k.time,
                keypoints: k.keypoints as u64,
                cloud_points: k.cloud_points as u64,
                feature_dim: k.feature_dim,
                ring_key: k.ring_key,
                mean_ground_probability: k.mean_ground_probability,
                digest: k.digest,
                indexed: k.indexed,
                verified: k.verified,
            })
        })
        .await
    }

    async fn get_tracks(
        &self,
        r: Request<pb::GetTracksRequest>,
    ) -> std::result::Result<Response<pb::Tracks>, Status> {
        let r = r.into_inner();
        self.observed("GetTracks", async {
            let s = self.app.service.clone();
            let max = unset_if_zero(r.max_points as usize);
            let t = self.blocking(move || s.tracks(&r.map, max)).await?;
            Ok(pb::Tracks {
                map: t.map,
                tracks: t
                    .tracks
                    .into_iter()
                    .map(|tr| pb::Track {
                        session: tr.session,
                        complete: tr.complete,
                        keyframes: tr.keyframes as u64,
                        points: tr
                            .points
                            .into_iter()
                            .map(|[id, x, y, yaw]| pb::TrackPoint {
                                keyframe: id as u64,
                                x,
                                y,
                                yaw,
                            })
                            .collect(),
                    })
                    .collect(),
                bounds: t.bounds.map(|b| b.to_vec()).unwrap_or_default(),
                stride: t.stride as u64,
                truncated: t.truncated,
            })
        })
        .await
    }

    async fn query(
        &self,
        r: Request<pb::QueryRequest>,
    ) -> std::result::Result<Response<pb::QueryResponse>, Status> {
        let r = r.into_inner();
        self.observed("Query", async {
            let (map, scan, k, sensor) = query_request(r)?;
            let s = self.app.service.clone();
            let answer = self
                .blocking(move || {
                    let cloud = s.read_scan(scan.format, &scan.bytes)?;
                    s.query_seen(&map, &cloud, k, sensor)
                })
                .await?;
            Ok(pb::QueryResponse {
                timings: Some(pb::QueryTimings::from(&answer.timings_ms)),
                sensor: Some(pb_seen(answer.sensor)),
                candidates: answer
                    .candidates
                    .into_iter()
                    .map(|c| pb::Candidate {
                        keyframe: c.keyframe,
                        session: c.session,
                        score: c.score,
                        pose: Some(pb_pose(c.pose)),
                        coarse_pose: c.coarse_pose.map(|p| pb::CoarsePose {
                            yaw: p.yaw,
                            x: p.x,
                            y: p.y,
                            agreement: p.agreement,
                        }),
                    })
                    .collect(),
            })
        })
        .await
    }

    async fn relocalize(
        &self,
        r: Request<pb::RelocalizeRequest>,
    ) -> std::result::Result<Response<pb::RelocalizeResponse>, Status> {
        let r = r.into_inner();
        self.observed("Relocalize", async {
            let request = relocalize_request(r)?;
            let a = self.app.relocalize(request).await?;
            let t = &a.timings_ms;
            Ok(pb::RelocalizeResponse {
                sensor: Some(pb_seen(a.sensor.clone())),
                pose: Some(pb_pose(a.pose)),
                confidence: a.confidence,
                keyframe: a.keyframe,
                alternatives: a
                    .alternatives
                    .iter()
                    .map(|x| pb::Alternative {
                        keyframe: x.keyframe,
                        pose: Some(pb_pose(x.pose)),
                        confidence: x.confidence,
                    })
                    .collect(),
                timings: Some(pb::Timings {
                    retrieval_ms: t.retrieval_ms,
                    load_ms: t.load_ms,
                    prepare_ms: t.prepare_ms,
                    uot_ms: t.uot_ms,
                    pose_ms: t.pose_ms,
                    icp_ms: t.icp_ms,
                    total_ms: t.total_ms,
                    queue_ms: t.queue_ms,
                    batch_size: t.batch_size as u32,
                }),
            })
        })
        .await
    }
}

impl GrpcService {
    /// One upload stream: its first message starts it, the rest are its
    /// keyframes, translated here and driven by [`App::upload`].
    async fn upload(
        &self,
        mut stream: Streaming<pb::UploadSessionRequest>,
    ) -> std::result::Result<pb::UploadSummary, Status> {
        use futures_util::StreamExt;
        let first = stream
            .message()
            .await
            .map_err(size_status)?
            .ok_or_else(|| {
                Status::invalid_argument("an empty upload: send a start message first")
            })?;
        let Some(Item::Start(start)) = first.item else {
            return Err(Status::invalid_argument(
                "the first message of an upload must be `start`",
            ));
        };
        let keyframes = stream.enumerate().map(|(n, msg)| {
            let msg = msg.map_err(size_status)?;
            let Some(Item::Keyframe(kf)) = msg.item else {
                return Err(Status::invalid_argument(format!(
                    "message {}: only keyframes may follow the start",
                    n + 1
                )));
            };
            keyframe_upload(kf, n).map_err(Status::from)
        });
        let frame = frame_of(start.frame)?;
        let done = self
            .app
            .upload(start.map, start.source, frame, Box::pin(keyframes))
            .await?;
        Ok(pb::UploadSummary {
            session: Some(pb_session(&done.map, done.session)),
            keyframes: done.keyframes,
            seconds: done.seconds,
        })
    }
}

impl From<Error> for Status {
    fn from(e: Error) -> Status {
        status_of(&e)
    }
}

/// Serves gRPC on `listener` until `stop` resolves.
pub async fn serve(
    app: Arc<App>,
    listener: tokio::net::TcpListener,
    tls: Option<tonic::transport::ServerTlsConfig>,
    stop: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let limit = app.config.max_message_bytes;
    let app_auth = app.config.auth.clone();
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<PlacemapServer<GrpcService>>().await;
    // grpc.health.v1 follows /readyz: NOT_SERVING while no relocalization
    // worker is alive
    let watched = app.clone();
    tokio::spawn(async move {
        let mut serving = true;
        loop {
            tokio::time::sleep(std::time::Duration::from_secs(1)).await;
            let ready = watched.metrics.workers() > 0;
            if ready != serving {
                serving = ready;
                if ready {
                    health.set_serving::<PlacemapServer<GrpcService>>().await;
                } else {
                    tracing::error!("not ready: gRPC health says NOT_SERVING");
                    health
                        .set_not_serving::<PlacemapServer<GrpcService>>()
                        .await;
                }
            }
        }
    });
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| Error::Unavailable(format!("reflection: {e}")))?;
    let placemap = PlacemapServer::new(GrpcService { app })
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    // small answers must not wait out Nagle against a delayed ACK (40 ms)
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let auth = Arc::new(app_auth);
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder
            .tls_config(tls)
            .map_err(|e| Error::InvalidArgument(format!("gRPC TLS: {e}")))?;
    }
    builder
        .layer(tower::util::MapResponseLayer::new(
            resource_exhausted_for_size,
        ))
        .layer(tower::layer::layer_fn(move |inner| GrpcAuth {
            inner,
            auth: auth.clone(),
        }))
        .add_service(health_service)
        .add_service(reflection)
        .add_service(placemap)
        .serve_with_incoming_shutdown(incoming, stop)
        .await
        .map_err(|e| Error::Unavailable(format!("gRPC: {e}")))
}

/// tonic answers a unary request over the size limit with OUT_OF_RANGE in
/// the headers before any handler runs; say RESOURCE_EXHAUSTED (8) instead.
/// Nothing of ours returns OUT_OF_RANGE (11), so the rewrite is exact.
fn resource_exhausted_for_size<B>(mut res: http::Response<B>) -> http::Response<B> {
    if res.headers().get("grpc-status").is_some_and(|v| v == "11") {
        res.headers_mut()
            .insert("grpc-status", http::HeaderValue::from_static("8"));
    }
    res
}

/// API keys on gRPC: a method's path says what it needs (health and
/// reflection are open); a missing or unknown key is UNAUTHENTICATED, a
/// read key on a write PERMISSION_DENIED, answered before any decoding.
#[derive(Clone)]
struct GrpcAuth<S> {
    inner: S,
    auth: Arc<AuthConfig>,
}

impl<S, B, R> tower::Service<http::Request<B>> for GrpcAuth<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<R>> + Send,
    S::Future: Send + 'static,
    R: Default + Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<R>;
    type Error = S::Error;
    type Future = std::pin::Pin<
        Box<dyn Future<Output = std::result::Result<Self::Response, Self::Error>> + Send>,
    >;

    fn poll_ready(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::result::Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let need = grpc_access(req.uri().path());
        let header = req
            .headers()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        match self.auth.check(header, need) {
            Ok(()) => Box::pin(self.inner.call(req)),
            Err(denied) => {
                let status = match denied {
                    Denied::Unauthenticated => {
                        Status::unauthenticated("an API key is required: authorization: Bearer KEY")
                    }
                    Denied::Forbidden => Status::permission_denied("this key may only read"),
                };
                Box::pin(async move { Ok(status.into_http()) })
            }
        }
    }
}
