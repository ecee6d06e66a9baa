//! A ROS 2 recording in MCAP (rosbag2's default storage since Iron), read
//! and written with the `mcap` crate.
//!
//! The file is memory-mapped and streamed front to back: chunks are
//! decompressed (zstd, lz4) one at a time, so a 50 GB drive does not need
//! 50 GB of memory. Every error names the file, and where a message is to
//! blame, its topic and its index on that topic; a file cut short is
//! reported after its last whole message, so the caller can say how far it
//! got.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::ros::MessageType;
use crate::error::{Error, Result};

/// An MCAP file, mapped.
pub struct Bag {
    path: PathBuf,
    map: memmap2::Mmap,
    salvage: bool,
}

/// One topic of a recording, as `placemap info` lists it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TopicInfo {
    pub name: String,
    /// The schema name (`sensor_msgs/msg/PointCloud2`).
    #[serde(rename = "type")]
    pub kind: String,
    pub messages: u64,
    /// The message encoding (`cdr` for ROS 2).
    pub encoding: String,
}

/// What a recording holds.
#[derive(Debug, Clone, Serialize)]
pub struct BagInfo {
    pub topics: Vec<TopicInfo>,
    /// The first and last message's log time, in seconds; `None` when the
    /// file holds no message.
    pub start: Option<f64>,
    pub end: Option<f64>,
    pub messages: u64,
    /// Whether the counts come from the file's summary section or from
    /// reading every message (a file written without one).
    pub from_summary: bool,
}

/// One message handed to [`Bag::for_each`].
pub struct BagMessage<'a> {
    pub topic: &'a str,
    /// The channel's schema name.
    pub kind: &'a str,
    /// Its index among the messages of its topic, from 0.
    pub index: u64,
    /// When the recorder logged it, in nanoseconds.
    pub log_time: u64,
    pub data: &'a [u8],
}

impl Bag {
    pub fn open(path: &Path) -> Result<Bag> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the map is read-only; a recording changed underneath us
        // while ingested gives wrong bytes (caught by the CDR and MCAP
        // checks), not undefined behaviour in our code, which never holds
        // references across a remap.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        if !map.starts_with(mcap::MAGIC) {
            return Err(Error::Unsupported {
                path: path.to_path_buf(),
                detail: "not an MCAP file (no MCAP magic at the start)".into(),
            });
        }
        Ok(Bag {
            path: path.to_path_buf(),
            map,
            salvage: false,
        })
    }

    /// Reads a file cut short (a recorder killed mid-write) up to its last
    /// whole message, with a warning, instead of refusing it.
    pub fn salvage(mut self, yes: bool) -> Bag {
        self.salvage = yes;
        self
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// An error about the file as a whole (its container).
    pub fn malformed(&self, detail: impl Into<String>) -> Error {
        Error::malformed(&self.path, "MCAP", detail)
    }

    /// An error about one message.
    pub fn bad_message(&self, topic: &str, index: u64, detail: impl std::fmt::Display) -> Error {
        self.malformed(format!("topic {topic}, message {index}: {detail}"))
    }

    /// Topics, counts and time range: from the summary when the file has
    /// one (instant), else by reading every message.
    pub fn info(&self) -> Result<BagInfo> {
        let summary = mcap::Summary::read(&self.map).ok().flatten();
        if let Some(s) = summary.as_ref()
            && let Some(stats) = &s.stats
        {
            let mut topics: Vec<TopicInfo> = s
                .channels
                .values()
                .map(|c| TopicInfo {
                    name: c.topic.clone(),
                    kind: c
                        .schema
                        .as_ref()
                        .map(|s| s.name.clone())
                        .unwrap_or_default(),
                    messages: stats
                        .channel_message_counts
                        .get(&c.id)
                        .copied()
                        .unwrap_or(0),
                    encoding: c.message_encoding.clone(),
                })
                .collect();
            topics.sort_by(|a, b| a.name.cmp(&b.name));
            let any = stats.message_count > 0;
            return Ok(BagInfo {
                topics,
                start: any.then(|| seconds(stats.message_start_time)),
                end: any.then(|| seconds(stats.message_end_time)),
                messages: stats.message_count,
                from_summary: true,
            });
        }
        let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
        let (mut start, mut end) = (u64::MAX, 0u64);
        let mut messages = 0;
        self.for_each(None, |m| {
            let t = topics
                .entry(m.topic.to_string())
                .or_insert_with(|| TopicInfo {
                    name: m.topic.to_string(),
                    kind: m.kind.to_string(),
                    messages: 0,
                    encoding: String::new(),
                });
            t.messages += 1;
            (start, end) = (start.min(m.log_time), end.max(m.log_time));
            messages += 1;
            Ok(true)
        })?;
        Ok(BagInfo {
            topics: topics.into_values().collect(),
            start: (messages > 0).then(|| seconds(start)),
            end: (messages > 0).then(|| seconds(end)),
            messages,
            from_summary: false,
        })
    }

    /// Calls `f` with every message on `topics` (all when `None`), in file
    /// order, until it returns `false` or fails.
    pub fn for_each(
        &self,
        topics: Option<&[&str]>,
        mut f: impl FnMut(BagMessage<'_>) -> Result<bool>,
    ) -> Result<()> {
        let mut stream = mcap::read::RawMessageStream::new(&self.map)
            .map_err(|e| self.malformed(e.to_string()))?;
        // per channel: wanted?, topic, schema name, messages seen
        let mut channels: HashMap<u16, Option<(String, String, u64)>> = HashMap::new();
        // the last message handed on, as (channel, index): named only if
        // the file then breaks, so no topic is copied per message
        let mut last: Option<(u16, u64)> = None;
        loop {
            let m = match stream.next() {
                None => return Ok(()),
                Some(Ok(m)) => m,
                Some(Err(e)) => {
                    let topic = |id| {
                        channels
                            .get(&id)
                            .and_then(|c| c.as_ref())
                            .map(|c| c.0.as_str())
                    };
                    let after = match last.and_then(|(id, i)| Some((topic(id)?, i))) {
                        Some((topic, i)) => format!("after message {i} of {topic}"),
                        None => "before its first message".into(),
                    };
                    if self.salvage && is_truncation(&e) {
                        tracing::warn!(
                            "{}: cut short {after} ({e}); reading what came before",
                            self.path.display()
                        );
                        return Ok(());
                    }
                    return Err(self.malformed(format!("{after}: {}", describe(&e))));
                }
            };
            let id = m.header.channel_id;
            let entry = channels.entry(id).or_insert_with(|| {
                let c = stream.get_channel(id)?;
                let wanted = topics.is_none_or(|t| t.contains(&c.topic.as_str()));
                wanted.then(|| {
                    let kind = c
                        .schema
                        .as_ref()
                        .map(|s| s.name.clone())
                        .unwrap_or_default();
                    (c.topic.clone(), kind, 0)
                })
            });
            let Some((topic, kind, count)) = entry.as_mut() else {
                continue;
            };
            let index = *count;
            *count += 1;
            let go_on = f(BagMessage {
                topic,
                kind,
                index,
                log_time: m.header.log_time,
                data: &m.data,
            })?;
            last = Some((id, index));
            if !go_on {
                return Ok(());
            }
        }
    }
}

/// Whether an error is a file that ends early (not one that is corrupt).
fn is_truncation(e: &mcap::McapError) -> bool {
    use mcap::McapError as E;
    matches!(e, E::UnexpectedEof | E::BadMagic | E::BadFooter)
}

/// The `mcap` crate's errors, said for someone holding the file.
fn describe(e: &mcap::McapError) -> String {
    if is_truncation(e) {
        format!(
            "the file is truncated or was never closed ({e}); if the recorder was killed, --salvage ingests the messages before the cut"
        )
    } else {
        e.to_string()
    }
}

fn seconds(ns: u64) -> f64 {
    ns as f64 / 1e9
}

/// How a written recording's chunks are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum BagCompression {
    #[default]
    Zstd,
    Lz4,
    None,
}

/// Writes a rosbag2-style MCAP: the `ros2` profile, `ros2msg` schemas and
/// CDR messages, chunked, with a summary (so `info` is instant and tools
/// like Foxglove and `ros2 bag info` can seek).
pub struct BagWriter {
    path: PathBuf,
    writer: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    channels: HashMap<String, u16>,
    sequence: u32,
}

impl BagWriter {
    pub fn create(path: &Path, compression: BagCompression) -> Result<BagWriter> {
        Self::create_chunked(path, compression, 768 * 1024)
    }

    /// As [`BagWriter::create`], with chunks of about `chunk_bytes`
    /// (rosbag2's default is 768 KiB: one or two scans a chunk).
    pub fn create_chunked(
        path: &Path,
        compression: BagCompression,
        chunk_bytes: u64,
    ) -> Result<BagWriter> {
        let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let compression = match compression {
            BagCompression::Zstd => Some(mcap::Compression::Zstd),
            BagCompression::Lz4 => Some(mcap::Compression::Lz4),
            BagCompression::None => None,
        };
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("placemap ", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(chunk_bytes))
            .create(std::io::BufWriter::new(file))
            .map_err(|e| Error::malformed(path, "MCAP", e.to_string()))?;
        Ok(BagWriter {
            path: path.to_path_buf(),
            writer,
            channels: HashMap::new(),
            sequence: 0,
        })
    }

    fn err(&self, e: mcap::McapError) -> Error {
        Error::malformed(&self.path, "MCAP", format!("writing: {e}"))
    }

    /// Writes one CDR message on `topic`, adding the channel on first use.
    pub fn write(
        &mut self,
        topic: &str,
        kind: MessageType,
        log_time_ns: u64,
        cdr: &[u8],
    ) -> Result<()> {
        let channel = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let schema = self
                    .writer
                    .add_schema(kind.name(), "ros2msg", kind.schema().as_bytes())
                    .map_err(|e| self.err(e))?;
                let mut meta = BTreeMap::new();
                meta.insert("offered_qos_profiles".to_string(), String::new());
                let c = self
                    .writer
                    .add_channel(schema, topic, "cdr", &meta)
                    .map_err(|e| self.err(e))?;
                self.channels.insert(topic.to_string(), c);
                c
            }
        };
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, cdr)
            .map_err(|e| self.err(e))
    }

    /// Writes the summary and footer; a bag not finished is truncated.
    pub fn finish(mut self) -> Result<()> {
        self.writer.finish().map_err(|e| self.err(e))?;
        let mut inner = self.writer.into_inner();
        std::io::Write::flush(&mut inner).map_err(|e| Error::io(&self.path, e))
    }
}
