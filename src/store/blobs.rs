//! Keyframe payloads (keypoints, features, P_G, the ICP cloud and
//! normals: about 540 KB each) as files beside sled. sled 0.34 keeps every
//! value it has written or read resident, whatever `cache_capacity` says
//! (measured: 600 values of 540 KB under a 64 MiB cache left 324 MB
//! resident; a 1514-keyframe ingest, 825 MB), so a server's memory grew
//! with every keyframe uploaded or matched. In files, caching is the
//! kernel's page cache, which gives memory back. sled keeps the small
//! records and, per keyframe, only its session.
//!
//! A payload is durable before any record names it: written under a
//! temporary name, fsynced, renamed, and its directory fsynced. A crash
//! between the file and the record leaves an orphan, which
//! [`Blobs::sweep`] removes at the next open.

use std::collections::HashSet;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub struct Blobs {
    root: PathBuf,
}

/// An I/O error, as a full disk when it is one.
fn io(path: &Path, e: std::io::Error) -> Error {
    if super::space::is_full(&e) {
        Error::StorageFull(format!("{}: {e}", path.display()))
    } else {
        Error::io(path, e)
    }
}

fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| io(dir, e))
}

impl Blobs {
    /// The folder `root` (made if missing).
    pub fn open(root: &Path) -> Result<Blobs> {
        fs::create_dir_all(root).map_err(|e| io(root, e))?;
        Ok(Blobs {
            root: root.to_path_buf(),
        })
    }

    fn dir(&self, map: u64) -> PathBuf {
        self.root.join(format!("{map:016x}"))
    }

    fn file(&self, map: u64, id: u64) -> PathBuf {
        self.dir(map).join(format!("{id:016x}"))
    }

    /// Writes a payload durably (replacing one of the same id).
    pub fn put(&self, map: u64, id: u64, bytes: &[u8]) -> Result<()> {
        let dir = self.dir(map);
        if !dir.is_dir() {
            fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
            sync_dir(&self.root)?;
        }
        let path = self.file(map, id);
        let tmp = path.with_extension("tmp");
        let write = || -> std::io::Result<()> {
            let mut f = File::create(&tmp)?;
            f.write_all(bytes)?;
            f.sync_all()
        };
        if let Err(e) = write() {
            let _ = fs::remove_file(&tmp);
            return Err(io(&tmp, e));
        }
        fs::rename(&tmp, &path).map_err(|e| io(&path, e))?;
        sync_dir(&dir)
    }

    /// A payload's bytes, or None if there is no such file.
    pub fn get(&self, map: u64, id: u64) -> Result<Option<Vec<u8>>> {
        let path = self.file(map, id);
        match fs::read(&path) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io(&path, e)),
        }
    }

    pub fn remove(&self, map: u64, id: u64) {
        let _ = fs::remove_file(self.file(map, id));
    }

    /// Every payload of a map (after the map's records are gone).
    pub fn remove_map(&self, map: u64) -> Result<()> {
        let dir = self.dir(map);
        match fs::remove_dir_all(&dir) {
            Ok(()) => sync_dir(&self.root),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io(&dir, e)),
        }
    }

    /// Removes what no record names: temporary files, payloads of ids not
    /// in `live` (map, keyframe), and folders of maps not in it. Returns
    /// how many files went.
    pub fn sweep(&self, live: &HashSet<(u64, u64)>) -> Result<usize> {
        let maps: HashSet<u64> = live.iter().map(|&(m, _)| m).collect();
        let mut removed = 0;
        let entries = fs::read_dir(&self.root).map_err(|e| io(&self.root, e))?;
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            let Ok(map) = u64::from_str_radix(&name, 16) else {
                continue;
            };
            if !maps.contains(&map) {
                if let Ok(files) = fs::read_dir(entry.path()) {
                    removed += files.count();
                }
                let _ = fs::remove_dir_all(entry.path());
                continue;
            }
            let Ok(files) = fs::read_dir(entry.path()) else {
                continue;
            };
            for file in files.flatten() {
                let fname = file.file_name().to_string_lossy().to_string();
                let keep =
                    u64::from_str_radix(&fname, 16).is_ok_and(|id| live.contains(&(map, id)));
                if !keep {
                    let _ = fs::remove_file(file.path());
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn put_get_replace_sweep_remove() {
        let dir = tempfile::tempdir().unwrap();
        let b = Blobs::open(&dir.path().join("payloads")).unwrap();
        assert_eq!(b.get(1, 2).unwrap(), None);
        b.put(1, 2, b"first").unwrap();
        b.put(1, 2, b"second").unwrap();
        b.put(1, 3, b"orphan").unwrap();
        b.put(9, 1, b"gone map").unwrap();
        assert_eq!(b.get(1, 2).unwrap().as_deref(), Some(&b"second"[..]));
        // a crash mid-write leaves a temporary file
        fs::write(b.file(1, 4).with_extension("tmp"), b"half").unwrap();
        let live: HashSet<(u64, u64)> = [(1, 2)].into();
        assert_eq!(b.sweep(&live).unwrap(), 3);
        assert_eq!(b.get(1, 2).unwrap().as_deref(), Some(&b"second"[..]));
        assert_eq!(b.get(1, 3).unwrap(), None);
        assert_eq!(b.get(9, 1).unwrap(), None);
        b.remove_map(1).unwrap();
        assert_eq!(b.get(1, 2).unwrap(), None);
        b.remove_map(1).unwrap();
    }
}
