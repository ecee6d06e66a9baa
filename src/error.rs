//! The one error type of placemap.
//!
//! Every fallible public function returns [`Error`]. Reader errors always name
//! the file and say what was wrong and where, because a user pointing the tool
//! at a thousand scans needs to know which one is broken and why.

use std::path::{Path, PathBuf};

/// Typed errors; transports map these once to status codes.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused a read or write.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file exists but its contents are not what its format requires.
    #[error("{}: malformed {format} file: {detail}", path.display())]
    Malformed {
        path: PathBuf,
        format: &'static str,
        detail: String,
    },
    /// A file whose format we do not handle (by extension or by header).
    #[error("{}: unsupported format: {detail}", path.display())]
    Unsupported { path: PathBuf, detail: String },
    /// A caller passed a value that cannot be used.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A map, session or keyframe that does not exist.
    #[error("not found: {0}")]
    NotFound(String),
    /// A name that is already taken.
    #[error("already exists: {0}")]
    AlreadyExists(String),
    /// The request does not fit the resource's state now (anchoring a
    /// map-frame session, or one whose run is in progress).
    #[error("conflict: {0}")]
    Conflict(String),
    /// A limit was hit: a queue, a quota or the disk.
    #[error("resource exhausted: {0}")]
    Exhausted(String),
    /// The store's disk is full (or within its reserve): writes are
    /// refused, reads go on.
    #[error("storage full: {0}")]
    StorageFull(String),
    /// The server cannot take the request now (shutting down, or a worker gone).
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The request's deadline passed before the work finished.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// The embedded store failed, or holds a record this build cannot read.
    #[error("store: {0}")]
    Store(String),
    /// A learned model that cannot be read, does not fit, or failed to train.
    #[error("model: {0}")]
    Model(String),
    /// Our own fault, not the request's: a thread or pool that could not
    /// start, a worker that panicked, a result that could not be read
    /// back, a value we could not serialize. Answered as 500 / INTERNAL.
    #[error("internal: {0}")]
    Internal(String),
    /// The store was written by a newer placemap; opening it could corrupt it.
    #[error(
        "the store at {store} has schema version {found}, newer than this build's {supported}: upgrade placemap"
    )]
    SchemaTooNew {
        /// A folder (sled) or a URL without its password (postgres).
        store: String,
        found: u32,
        supported: u32,
    },
}

/// Result alias used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// The same error again, kind and message kept: a batch that fails as
    /// one answers each of its requests with it. (`std::io::Error` is not
    /// `Clone`; its kind and message are.)
    pub fn replicate(&self) -> Error {
        match self {
            Error::Io { path, source } => Error::Io {
                path: path.clone(),
                source: std::io::Error::new(source.kind(), source.to_string()),
            },
            Error::Malformed {
                path,
                format,
                detail,
            } => Error::Malformed {
                path: path.clone(),
                format,
                detail: detail.clone(),
            },
            Error::Unsupported { path, detail } => Error::Unsupported {
                path: path.clone(),
                detail: detail.clone(),
            },
            Error::InvalidArgument(m) => Error::InvalidArgument(m.clone()),
            Error::NotFound(m) => Error::NotFound(m.clone()),
            Error::AlreadyExists(m) => Error::AlreadyExists(m.clone()),
            Error::Conflict(m) => Error::Conflict(m.clone()),
            Error::Exhausted(m) => Error::Exhausted(m.clone()),
            Error::StorageFull(m) => Error::StorageFull(m.clone()),
            Error::Unavailable(m) => Error::Unavailable(m.clone()),
            Error::DeadlineExceeded(m) => Error::DeadlineExceeded(m.clone()),
            Error::Store(m) => Error::Store(m.clone()),
            Error::Model(m) => Error::Model(m.clone()),
            Error::Internal(m) => Error::Internal(m.clone()),
            Error::SchemaTooNew {
                store,
                found,
                supported,
            } => Error::SchemaTooNew {
                store: store.clone(),
                found: *found,
                supported: *supported,
            },
        }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn malformed(path: &Path, format: &'static str, detail: impl Into<String>) -> Self {
        Error::Malformed {
            path: path.to_path_buf(),
            format,
            detail: detail.into(),
        }
    }
}
