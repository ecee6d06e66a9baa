//! The disk under the store. sled, once a write meets a full disk, wedges:
//! later writes and flushes block (seen on a 40 MiB tmpfs), and reads go
//! on only while nothing waits for it. So writes are refused *before* the
//! disk fills, while `min_free` bytes remain, with an error the transports
//! answer as 507 / RESOURCE_EXHAUSTED; and if a write meets ENOSPC all the
//! same (another process filled the disk), the store takes no more writes
//! until a restart. Reads never pass through here.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crate::error::{Error, Result};

/// What a disk check found, for metrics and the dashboard.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct SpaceState {
    pub free_bytes: u64,
    pub min_free_bytes: u64,
    /// False once free space fell below the reserve or a write met a full disk.
    pub writable: bool,
}

pub struct Space {
    path: PathBuf,
    min_free: AtomicU64,
    failed: AtomicBool,
}

/// Whether an OS error means the disk (or the quota) is full.
pub fn is_full(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    ) || matches!(e.raw_os_error(), Some(libc::ENOSPC) | Some(libc::EDQUOT))
}

impl Space {
    pub fn new(path: &Path, min_free: u64) -> Space {
        Space {
            path: path.to_path_buf(),
            min_free: AtomicU64::new(min_free),
            failed: AtomicBool::new(false),
        }
    }

    pub fn set_min_free(&self, bytes: u64) {
        self.min_free.store(bytes, Ordering::Relaxed);
    }

    /// Bytes an unprivileged writer may still use on the store's disk.
    pub fn free_bytes(&self) -> Result<u64> {
        let c = std::ffi::CString::new(self.path.as_os_str().as_encoded_bytes()).map_err(|_| {
            Error::InvalidArgument(format!("{}: a NUL in the path", self.path.display()))
        })?;
        // SAFETY: `c` is a valid C string and `s` a zeroed statvfs that the
        // call fills in; neither outlives this block.
        let s = unsafe {
            let mut s: libc::statvfs = std::mem::zeroed();
            if libc::statvfs(c.as_ptr(), &mut s) != 0 {
                return Err(Error::io(&self.path, std::io::Error::last_os_error()));
            }
            s
        };
        Ok((s.f_bavail as u64).saturating_mul(s.f_frsize as u64))
    }

    pub fn state(&self) -> SpaceState {
        let free = self.free_bytes().unwrap_or(0);
        let min = self.min_free.load(Ordering::Relaxed);
        SpaceState {
            free_bytes: free,
            min_free_bytes: min,
            writable: !self.failed.load(Ordering::Relaxed) && free >= min,
        }
    }

    /// Ok unless a write met a full disk: what a flush or a delete (which
    /// makes room) needs, below the reserve too.
    pub fn check_open(&self) -> Result<()> {
        if self.failed.load(Ordering::Relaxed) {
            return Err(Error::StorageFull(
                "a write met a full disk; this server takes no writes until it restarts with room"
                    .into(),
            ));
        }
        Ok(())
    }

    /// Ok if a write may go ahead: the store is open to writes and the
    /// disk has more than the reserve free.
    pub fn check(&self) -> Result<()> {
        self.check_open()?;
        let min = self.min_free.load(Ordering::Relaxed);
        if min == 0 {
            return Ok(());
        }
        let free = self.free_bytes()?;
        if free < min {
            return Err(Error::StorageFull(format!(
                "{} MiB free on the store's disk, under the {} MiB kept in reserve \
                 (service.min_free_mib): writes are refused, reads go on",
                free >> 20,
                min >> 20
            )));
        }
        Ok(())
    }

    /// Runs a write after [`Space::check`]; a full disk met on the way
    /// closes the store to writes.
    pub fn write<T>(&self, f: impl FnOnce() -> Result<T>) -> Result<T> {
        self.check()?;
        self.note(f())
    }

    /// Passes a write's result on; a full disk closes the store to writes.
    pub fn note<T>(&self, out: Result<T>) -> Result<T> {
        if let Err(Error::StorageFull(why)) = &out {
            tracing::error!(path = %self.path.display(), %why, "the disk filled during a write; writes are off until restart");
            self.failed.store(true, Ordering::Relaxed);
        }
        out
    }
}

/// sled's errors as ours: a full disk is [`Error::StorageFull`] (writes
/// refused, reads go on), anything else the store's fault.
impl From<sled::Error> for Error {
    fn from(e: sled::Error) -> Self {
        match e {
            sled::Error::Io(io) if is_full(&io) => Error::StorageFull(io.to_string()),
            e => Error::Store(e.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reserve_above_the_free_space_refuses_and_zero_allows() {
        let dir = tempfile::tempdir().unwrap();
        let space = Space::new(dir.path(), 0);
        let free = space.free_bytes().unwrap();
        assert!(free > 0);
        assert!(space.check().is_ok());
        space.set_min_free(free.saturating_mul(4).max(1 << 40));
        assert!(matches!(space.check(), Err(Error::StorageFull(_))));
        assert!(!space.state().writable);
        space.set_min_free(1);
        assert!(space.check().is_ok());
        // a write that met ENOSPC closes the store to writes for good
        let full = std::io::Error::from_raw_os_error(libc::ENOSPC);
        assert!(is_full(&full));
        let r: Result<()> = space.write(|| Err(Error::StorageFull("test".into())));
        assert!(r.is_err());
        assert!(matches!(space.check(), Err(Error::StorageFull(_))));
        assert!(!space.state().writable);
        // other errors do not
        let other = Space::new(dir.path(), 1);
        let _ = other.write(|| -> Result<()> { Err(Error::Store("x".into())) });
        assert!(other.check().is_ok());
    }
}
