//! The command-line clients of a running server, over gRPC: `ingest`
//! streams a dataset as one session, `query` and `relocalize` send a scan.
//! They use the same generated client any other program would.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::json;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

use crate::dataset::Dataset;
use crate::error::{Error, Result};
use crate::io::Format;
use crate::pose::Pose;
use crate::recording::{Recording, RecordingSpec, Skip, Skipped, Spacing, Step};
use crate::sensor::SensorPreset;
use crate::server::grpc::pb;
use pb::placemap_client::PlacemapClient;

/// Where a server is, and how to talk to it.
#[derive(Debug, Clone)]
pub struct Remote {
    /// `HOST:PORT` or a URL.
    pub addr: String,
    pub max_message_bytes: usize,
    /// Sent as `authorization: Bearer KEY` on every call.
    pub api_key: Option<String>,
    /// TLS, trusting this PEM file's certificates (see [`connect`]).
    pub tls_ca: Option<std::path::PathBuf>,
    /// The name the certificate must carry, if not the address's host.
    pub tls_name: Option<String>,
}

impl Remote {
    pub fn new(addr: impl Into<String>) -> Remote {
        Remote {
            addr: addr.into(),
            max_message_bytes: 64 << 20,
            api_key: None,
            tls_ca: None,
            tls_name: None,
        }
    }
}

/// Adds the API key to every call.
#[derive(Clone)]
pub struct Bearer(Option<tonic::metadata::AsciiMetadataValue>);

impl tonic::service::Interceptor for Bearer {
    fn call(
        &mut self,
        mut r: tonic::Request<()>,
    ) -> std::result::Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            r.metadata_mut().insert("authorization", v.clone());
        }
        Ok(r)
    }
}

/// The generated client, with the key and the message limit.
pub type Client = PlacemapClient<InterceptedService<Channel, Bearer>>;

/// Connects to a server.
pub async fn connect(remote: &Remote) -> Result<Client> {
    let addr = &remote.addr;
    // a CA file means TLS, whatever the address says
    let tls = remote.tls_ca.is_some() || addr.starts_with("https://");
    let bare = addr
        .strip_prefix("https://")
        .or_else(|| addr.strip_prefix("http://"))
        .unwrap_or(addr);
    let url = format!("{}://{bare}", if tls { "https" } else { "http" });
    let bearer =
        match &remote.api_key {
            None => None,
            Some(k) => Some(format!("Bearer {k}").parse().map_err(|_| {
                Error::InvalidArgument("the API key is not printable ASCII".into())
            })?),
        };
    let mut endpoint = Endpoint::from_shared(url.clone())
        .map_err(|e| Error::InvalidArgument(format!("address {addr:?}: {e}")))?;
    if tls {
        crate::crypto::install_provider();
        let mut config = tonic::transport::ClientTlsConfig::new();
        config = match &remote.tls_ca {
            Some(ca) => config.ca_certificate(tonic::transport::Certificate::from_pem(
                std::fs::read(ca).map_err(|e| Error::io(ca, e))?,
            )),
            None => config.with_native_roots(),
        };
        if let Some(name) = &remote.tls_name {
            config = config.domain_name(name);
        }
        endpoint = endpoint
            .tls_config(config)
            .map_err(|e| Error::InvalidArgument(format!("TLS to {addr:?}: {e}")))?;
    }
    let channel = endpoint
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .map_err(|e| Error::Unavailable(format!("connecting to {url}: {e}")))?;
    Ok(PlacemapClient::with_interceptor(channel, Bearer(bearer))
        .max_decoding_message_size(remote.max_message_bytes)
        .max_encoding_message_size(remote.max_message_bytes))
}

/// A status as a typed error, so the CLI prints it like any other.
pub fn error_of(s: tonic::Status) -> Error {
    use tonic::Code;
    let m = s.message().to_string();
    match s.code() {
        Code::InvalidArgument | Code::OutOfRange => Error::InvalidArgument(m),
        Code::NotFound => Error::NotFound(m),
        Code::AlreadyExists => Error::AlreadyExists(m),
        Code::ResourceExhausted => Error::Exhausted(m),
        Code::DeadlineExceeded => Error::DeadlineExceeded(m),
        Code::Unauthenticated | Code::PermissionDenied => {
            Error::InvalidArgument(format!("{:?}: {m}", s.code()))
        }
        _ => Error::Unavailable(format!("{:?}: {m}", s.code())),
    }
}

/// A scan file as the wire carries it: its bytes and format, unparsed.
pub fn scan_file(path: &Path) -> Result<pb::Scan> {
    let format = match Format::from_path(path)? {
        Format::KittiBin => "kitti-bin",
        Format::Pcd => "pcd",
        Format::Ply => "ply",
        Format::Las => {
            // LAS travels as KITTI .bin: the server reads no LAS bodies
            let data = crate::io::kitti_bin_bytes(&crate::io::read_las(path)?);
            return Ok(pb::Scan {
                data,
                format: "kitti-bin".into(),
            });
        }
    };
    Ok(pb::Scan {
        data: std::fs::read(path).map_err(|e| Error::io(path, e))?,
        format: format.into(),
    })
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Error::Unavailable(format!("runtime: {e}")))
}

/// Where an ingest's keyframes come from.
#[derive(Debug, Clone)]
pub enum IngestSource {
    /// A KITTI-layout folder (or a KITTI root with `seq`), or a folder of
    /// `.pcd` / `.ply` scans with a `poses.txt`.
    Dataset {
        path: PathBuf,
        seq: Option<String>,
        /// Every K-th scan.
        stride: usize,
        /// A keyframe every so many metres travelled.
        every: Option<f64>,
        /// The scans' poses from this file instead of the folder's
        /// `poses.txt` (a drive's odometry, say).
        poses: Option<PathBuf>,
    },
    /// A ROS 2 bag (MCAP).
    Recording(RecordingSpec),
}

/// What `ingest` was asked to do.
pub struct IngestArgs<'a> {
    pub source: IngestSource,
    pub map: &'a str,
    pub sensor: &'a str,
    /// The map's descriptor if it is created (the server's default if none).
    pub descriptor: Option<crate::descriptor::DescriptorKind>,
    pub remote: &'a Remote,
    /// The frame the poses are in.
    pub frame: crate::store::Frame,
    /// After the upload, wait for an odometry session's anchoring and
    /// report it.
    pub wait: bool,
    pub progress: bool,
    pub json: bool,
}

/// What an upload did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct IngestReport {
    pub map: String,
    pub session: u64,
    pub keyframes: usize,
    pub complete: bool,
    pub seconds: f64,
    pub keyframes_per_second: f64,
    /// Scans read from the source (kept or not).
    pub scans: u64,
    /// Scans not sent, by reason.
    pub skipped: Skipped,
    /// `map` or `odometry`.
    pub frame: crate::store::Frame,
    /// An odometry session's anchoring, as the server last reported it
    /// (its end with `--wait`).
    pub anchor: Option<AnchorReport>,
}

/// An odometry session's anchoring, as `GetSession` reports it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AnchorReport {
    pub state: String,
    pub loop_closures: u32,
    pub inter_session: u32,
    pub intra_session: u32,
    pub map_from_session: Option<Vec<f64>>,
    pub reason: Option<String>,
    pub seconds: f64,
}

impl From<pb::Anchor> for AnchorReport {
    fn from(a: pb::Anchor) -> AnchorReport {
        AnchorReport {
            state: a.state,
            loop_closures: a.loop_closures,
            inter_session: a.inter_session,
            intra_session: a.intra_session,
            map_from_session: a.map_from_session.map(|p| p.m),
            reason: (!a.reason.is_empty()).then_some(a.reason),
            seconds: a.seconds,
        }
    }
}

/// `placemap ingest`: [`upload_dataset`], printed.
pub fn ingest(a: IngestArgs<'_>) -> Result<()> {
    let json_out = a.json;
    let r = runtime()?.block_on(upload_dataset(a))?;
    if json_out {
        println!("{}", serde_json::to_string(&r).unwrap_or_default());
    } else {
        let s = r.skipped;
        let skipped = if s.spacing + s.no_pose + s.empty > 0 {
            format!(
                "; of {} scans, skipped {} by --every, {} without a pose, {} empty",
                r.scans, s.spacing, s.no_pose, s.empty
            )
        } else {
            String::new()
        };
        println!(
            "session {} of map {:?}: {} keyframes in {:.1} s ({:.1}/s), complete: {}{skipped}",
            r.session, r.map, r.keyframes, r.seconds, r.keyframes_per_second, r.complete
        );
        if let Some(a) = &r.anchor {
            println!(
                "anchor: {} ({} loop closures kept: {} to the map, {} within the session; {:.1} s)",
                a.state, a.loop_closures, a.inter_session, a.intra_session, a.seconds
            );
            if let Some(why) = &a.reason {
                println!("  reason: {why}");
            }
            if let Some(m) = &a.map_from_session {
                let m: Vec<String> = m.iter().map(|x| format!("{x:.4}")).collect();
                println!("  map_from_session: {}", m.join(" "));
            }
        }
    }
    Ok(())
}

/// An ingest source, opened: its poses read, its scans not yet.
enum Opened {
    Dataset {
        ds: Box<Dataset>,
        stride: usize,
        /// Checked once here; each pass starts from a copy.
        spacing: Spacing,
    },
    Recording(Box<Recording>),
}

/// One keyframe as it goes on the wire.
struct Upload {
    scan: pb::Scan,
    pose: Pose,
    time: f64,
}

impl Opened {
    fn open(source: IngestSource) -> Result<Opened> {
        match source {
            IngestSource::Dataset {
                path,
                seq,
                stride,
                every,
                poses,
            } => {
                let mut ds = Dataset::open(&path, seq.as_deref())?;
                if let Some(p) = &poses {
                    ds = ds.with_poses(p)?;
                }
                if ds.trajectory.is_none() {
                    return Err(Error::InvalidArgument(format!(
                        "{}: no poses; ingest needs every scan's pose",
                        ds.dir.display()
                    )));
                }
                Ok(Opened::Dataset {
                    ds: Box::new(ds),
                    stride: stride.max(1),
                    spacing: Spacing::new(every)?,
                })
            }
            IngestSource::Recording(spec) => {
                Ok(Opened::Recording(Box::new(Recording::open(spec)?)))
            }
        }
    }

    /// Scans the progress bar counts.
    fn scans(&self) -> u64 {
        match self {
            Opened::Dataset { ds, stride, .. } => ds.len().div_ceil(*stride) as u64,
            Opened::Recording(r) => r.scans(),
        }
    }

    /// The session's `source`.
    fn label(&self) -> String {
        match self {
            Opened::Dataset { ds, .. } => format!("placemap ingest {}", ds.dir.display()),
            Opened::Recording(r) => format!(
                "placemap ingest {} {} (poses: {})",
                r.path().display(),
                r.topic(),
                r.pose_source()
            ),
        }
    }

    /// Hands `emit` every scan in order, kept or skipped, until it
    /// returns `false`.
    fn for_each(
        &self,
        mut emit: impl FnMut(std::result::Result<Upload, Skip>) -> bool,
    ) -> Result<()> {
        match self {
            Opened::Dataset {
                ds,
                stride,
                spacing,
            } => {
                let mut spacing = spacing.clone();
                for (frame, path) in ds.scans.iter().step_by(*stride) {
                    let pose = ds.pose(*frame).ok_or_else(|| {
                        Error::InvalidArgument(format!("frame {frame} has no pose"))
                    })?;
                    let step = if spacing.keep(pose.translation()) {
                        Ok(Upload {
                            scan: scan_file(path)?,
                            pose,
                            time: ds.trajectory.as_ref().map_or(0.0, |t| t.time(*frame)),
                        })
                    } else {
                        Err(Skip::Spacing)
                    };
                    if !emit(step) {
                        break;
                    }
                }
                Ok(())
            }
            Opened::Recording(r) => r.for_each(|step| {
                Ok(emit(match step {
                    Step::Keyframe(k) => Ok(Upload {
                        scan: pb::Scan {
                            data: crate::io::kitti_bin_bytes(&k.cloud),
                            format: "kitti-bin".into(),
                        },
                        pose: k.pose,
                        time: k.time,
                    }),
                    Step::Skipped(s) => Err(s),
                }))
            }),
        }
    }
}

/// Streams a dataset's or a recording's keyframes, with their poses, as
/// one session; creates the map when it does not exist.
///
/// A source that fails part-way (a truncated bag, a broken scan file)
/// cancels the call rather than ending the stream, so the server leaves
/// the session incomplete (never indexed) instead of completing it with
/// the keyframes that happened to come before the fault.
pub async fn upload_dataset(a: IngestArgs<'_>) -> Result<IngestReport> {
    let opened = Opened::open(a.source)?;
    let mut client = connect(a.remote).await?;
    match client
        .create_map(pb::CreateMapRequest {
            name: a.map.to_string(),
            sensor: a.sensor.to_string(),
            descriptor: a.descriptor.map_or("", |d| d.name()).to_string(),
        })
        .await
    {
        Ok(_) => {}
        Err(s) if s.code() == tonic::Code::AlreadyExists => {}
        Err(s) => return Err(error_of(s)),
    }
    let bar = crate::report::progress_bar(opened.scans(), a.progress);
    bar.set_message(format!("→ {}", a.map));
    // `None` on the channel is a failed read: the stream then never ends, so
    // the server cannot take it for a clean end and complete the session
    let (tx, rx) = tokio::sync::mpsc::channel::<Option<pb::UploadSessionRequest>>(8);
    let start = pb::UploadSessionRequest {
        item: Some(pb::upload_session_request::Item::Start(pb::SessionStart {
            map: a.map.to_string(),
            source: opened.label(),
            frame: match a.frame {
                crate::store::Frame::Map => pb::Frame::Map,
                crate::store::Frame::Odometry => pb::Frame::Odometry,
            } as i32,
        })),
    };
    let bar2 = bar.clone();
    // scans are read off the runtime while earlier ones are in flight
    let mut reader = tokio::task::spawn_blocking(move || {
        let _ = tx.blocking_send(Some(start));
        let (mut sent, mut scans, mut skipped) = (0usize, 0u64, Skipped::default());
        let read = opened.for_each(|step| {
            scans += 1;
            bar2.inc(1);
            let kf = match step {
                Ok(u) => u,
                Err(s) => {
                    skipped.add(s);
                    return true;
                }
            };
            let msg = pb::UploadSessionRequest {
                item: Some(pb::upload_session_request::Item::Keyframe(
                    pb::KeyframeUpload {
                        scan: Some(kf.scan),
                        pose: Some(pb::Pose {
                            m: kf.pose.to_kitti().to_vec(),
                        }),
                        time: kf.time,
                    },
                )),
            };
            if tx.blocking_send(Some(msg)).is_err() {
                return false; // the call failed; its status says why
            }
            sent += 1;
            true
        });
        if read.is_err() {
            let _ = tx.blocking_send(None);
        }
        read.map(|()| (sent, scans, skipped))
    });
    let t = Instant::now();
    use futures_util::StreamExt;
    let stream = tokio_stream::wrappers::ReceiverStream::new(rx).flat_map(|m| match m {
        Some(m) => futures_util::stream::iter(Some(m)).left_stream(),
        None => futures_util::stream::pending().right_stream(),
    });
    let mut asking = client.clone();
    let mut call = Box::pin(client.upload_session(stream));
    let mut early = None;
    let read = tokio::select! {
        r = &mut reader => r,
        s = &mut call => {
            early = Some(s);
            reader.await
        }
    }
    .map_err(|e| Error::Internal(format!("reader: {e}")))?;
    let (sent, scans, skipped) = match read {
        Ok(r) => r,
        Err(e) => {
            bar.abandon();
            drop(call); // resets the stream: the session stays incomplete
            return Err(e);
        }
    };
    let summary = match early {
        Some(s) => s,
        None => call.await,
    };
    bar.finish_and_clear();
    let summary = summary.map_err(error_of)?.into_inner();
    let secs = t.elapsed().as_secs_f64();
    let session = summary.session.unwrap_or_default();
    if sent != summary.keyframes.len() {
        return Err(Error::Unavailable(format!(
            "sent {sent} keyframes, {} acknowledged",
            summary.keyframes.len()
        )));
    }
    let mut anchor = session.anchor.clone();
    if a.wait && anchor.is_some() {
        // the anchoring runs in the background: ask until it has ended
        loop {
            let now = asking
                .get_session(pb::GetSessionRequest {
                    map: a.map.to_string(),
                    id: session.id,
                })
                .await
                .map_err(error_of)?
                .into_inner();
            anchor = now.anchor;
            if anchor
                .as_ref()
                .is_none_or(|x| x.state != "pending" && x.state != "running")
            {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        }
    }
    Ok(IngestReport {
        map: a.map.to_string(),
        session: session.id,
        keyframes: summary.keyframes.len(),
        complete: session.complete,
        seconds: secs,
        keyframes_per_second: summary.keyframes.len() as f64 / secs.max(1e-9),
        scans,
        skipped,
        frame: a.frame,
        anchor: anchor.map(AnchorReport::from),
    })
}

fn pose_line(p: Option<&pb::Pose>) -> String {
    p.map(|p| {
        p.m.iter()
            .map(|v| format!("{v:.6}"))
            .collect::<Vec<_>>()
            .join(" ")
    })
    .unwrap_or_default()
}

/// `placemap query`: the top-k candidates for a scan.
pub fn query(
    scan: &Path,
    map: &str,
    (k, sensor): (u32, Option<SensorPreset>),
    remote: &Remote,
    json_out: bool,
) -> Result<()> {
    let scan = scan_file(scan)?;
    let rt = runtime()?;
    rt.block_on(async {
        let mut client = connect(remote).await?;
        let t = Instant::now();
        let r = client
            .query(pb::QueryRequest {
                map: map.to_string(),
                scan: Some(scan),
                k,
                sensor: sensor.map(|s| s.name().to_string()).unwrap_or_default(),
            })
            .await
            .map_err(error_of)?
            .into_inner();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if json_out {
            let c: Vec<_> = r
                .candidates
                .iter()
                .map(|c| {
                    json!({"keyframe": c.keyframe, "session": c.session, "score": c.score,
                           "pose": c.pose.as_ref().map(|p| p.m.clone())})
                })
                .collect();
            println!(
                "{}",
                json!({ "candidates": c, "sensor": r.sensor.as_ref().map(seen_json), "ms": ms,
                        "timings_ms": r.timings.as_ref().map(crate::service::QueryTimingsMs::from) })
            );
        } else {
            println!(
                "{:>10} {:>8} {:>7}  pose (KITTI 12)",
                "keyframe", "session", "score"
            );
            for c in &r.candidates {
                println!(
                    "{:>10} {:>8} {:>7.4}  {}",
                    c.keyframe,
                    c.session,
                    c.score,
                    pose_line(c.pose.as_ref())
                );
            }
            println!("({ms:.1} ms; {})", seen_line(r.sensor.as_ref()));
        }
        Ok(())
    })
}

/// What the server says saw a scan, as `--json` prints it.
fn seen_json(s: &pb::SensorSeen) -> serde_json::Value {
    json!({
        "sensor": s.sensor, "inferred": s.inferred, "beams": s.beams,
        "horizontal_fov_deg": s.horizontal_fov_deg, "azimuth_centre_deg": s.azimuth_centre_deg,
        "vertical_fov_deg": [s.vertical_top_deg, s.vertical_bottom_deg], "partial": s.partial,
    })
}

/// The same, on one line.
fn seen_line(s: Option<&pb::SensorSeen>) -> String {
    s.map_or("sensor unknown".to_string(), |s| {
        format!(
            "sensor {} ({}; {} beams, {:.0}° wide{})",
            s.sensor,
            if s.inferred { "inferred" } else { "named" },
            s.beams,
            s.horizontal_fov_deg,
            if s.partial {
                ", compared over its sector"
            } else {
                ""
            }
        )
    })
}

/// `placemap relocalize`: the scan's pose in the map frame.
pub fn relocalize(
    scan: &Path,
    map: &str,
    (k, sensor): (u32, Option<SensorPreset>),
    prior: Option<(pb::Pose, f64)>,
    remote: &Remote,
    json_out: bool,
) -> Result<()> {
    let scan = scan_file(scan)?;
    let rt = runtime()?;
    rt.block_on(async {
        let mut client = connect(remote).await?;
        let t = Instant::now();
        let r = client
            .relocalize(pb::RelocalizeRequest {
                map: map.to_string(),
                scan: Some(scan),
                k,
                prior: prior.map(|(pose, radius)| pb::Prior {
                    pose: Some(pose),
                    radius,
                }),
                sensor: sensor.map(|s| s.name().to_string()).unwrap_or_default(),
            })
            .await
            .map_err(error_of)?
            .into_inner();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let tm = r.timings.unwrap_or_default();
        if json_out {
            let alts: Vec<_> = r
                .alternatives
                .iter()
                .map(|a| {
                    json!({"keyframe": a.keyframe, "confidence": a.confidence,
                           "pose": a.pose.as_ref().map(|p| p.m.clone())})
                })
                .collect();
            println!(
                "{}",
                json!({
                    "pose": r.pose.as_ref().map(|p| p.m.clone()),
                    "confidence": r.confidence,
                    "keyframe": r.keyframe,
                    "alternatives": alts,
                    "timings_ms": {
                        "retrieval_ms": tm.retrieval_ms, "load_ms": tm.load_ms,
                        "prepare_ms": tm.prepare_ms, "uot_ms": tm.uot_ms, "pose_ms": tm.pose_ms,
                        "icp_ms": tm.icp_ms, "queue_ms": tm.queue_ms, "total_ms": tm.total_ms,
                        "batch_size": tm.batch_size,
                    },
                    "sensor": r.sensor.as_ref().map(seen_json),
                    "ms": ms,
                })
            );
        } else {
            println!("pose        {}", pose_line(r.pose.as_ref()));
            println!("confidence  {:.3}", r.confidence);
            println!("keyframe    {}", r.keyframe);
            println!("seen by     {}", seen_line(r.sensor.as_ref()));
            for a in &r.alternatives {
                println!("  also      keyframe {} confidence {:.3}", a.keyframe, a.confidence);
            }
            println!(
                "server {:.1} ms (retrieval {:.1}, prepare {:.1}, UOT {:.1}, pose {:.1}, ICP {:.1}, queued {:.1}); round trip {ms:.1} ms",
                tm.total_ms, tm.retrieval_ms, tm.prepare_ms, tm.uot_ms, tm.pose_ms, tm.icp_ms, tm.queue_ms
            );
        }
        Ok(())
    })
}
