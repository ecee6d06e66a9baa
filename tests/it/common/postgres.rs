//! A real, throwaway PostgreSQL for the tests: Debian's server binaries,
//! `initdb` on a temp dir, a free loopback port, and (when the tests run
//! as root, as CI does) an unprivileged user, since PostgreSQL refuses to
//! run as root. No mocks: the backend is tested against what production
//! runs.
//!
//! One shared cluster serves the whole test binary, a fresh database per
//! test; a test that stops the server (a database restart under load)
//! starts its own with [`Cluster::start`]. The postmaster gets SIGINT (a
//! fast shutdown) when the thread that started it dies, that is, when the
//! test binary exits, so no server outlives the run.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

pub struct Cluster {
    bin: PathBuf,
    pub dir: PathBuf,
    pub port: u16,
    /// (uid, gid) to run as, when we are root.
    user: Option<(u32, u32)>,
    postmaster: Mutex<Option<u32>>,
    _tmp: tempfile::TempDir,
}

/// The newest server binaries installed: Debian keeps them out of PATH.
fn bin_dir() -> Option<PathBuf> {
    let mut found: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let v: u32 = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").is_file().then_some((v, bin))
        })
        .collect();
    found.sort();
    found.pop().map(|(_, b)| b).or_else(|| {
        std::env::var_os("PATH")?
            .to_str()?
            .split(':')
            .map(PathBuf::from)
            .find(|d| d.join("initdb").is_file() && d.join("postgres").is_file())
    })
}

/// Who runs the server when we are root: the package's `postgres` user,
/// else `nobody`.
fn unprivileged() -> Option<(u32, u32)> {
    for name in ["postgres", "nobody"] {
        let c = std::ffi::CString::new(name).ok()?;
        // SAFETY: getpwnam returns a pointer into static storage or null
        let pw = unsafe { libc::getpwnam(c.as_ptr()) };
        if !pw.is_null() {
            // SAFETY: non-null, as checked
            let pw = unsafe { &*pw };
            return Some((pw.pw_uid, pw.pw_gid));
        }
    }
    None
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// A command that runs as `user` (dropping root) and, with `pdeathsig`,
/// is signalled when the thread that spawned it ends.
fn command(program: &Path, user: Option<(u32, u32)>, pdeathsig: bool) -> Command {
    use std::os::unix::process::CommandExt;
    let mut c = Command::new(program);
    // SAFETY: only async-signal-safe calls between fork and exec
    unsafe {
        c.pre_exec(move || {
            if let Some((uid, gid)) = user
                && (libc::setgroups(0, std::ptr::null()) != 0
                    || libc::setgid(gid) != 0
                    || libc::setuid(uid) != 0)
            {
                return Err(std::io::Error::last_os_error());
            }
            // after the credentials change, which clears it
            if pdeathsig && libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGINT) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    c
}

/// Why there is no cluster: a skip on a developer's machine, a failure
/// under CI.
fn unavailable(why: String) -> Option<Cluster> {
    if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
        panic!(
            "CI=true but no PostgreSQL can run here: {why} (.ci/run installs Debian's postgresql)"
        );
    }
    eprintln!("skipping: no PostgreSQL: {why}");
    None
}

/// Removes the folders of clusters from earlier runs that have shut down
/// (a shut-down server leaves no `postmaster.pid`): the shared cluster's
/// temp dir is never dropped, its binary exits first.
fn sweep_stale() {
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let old = e
            .metadata()
            .and_then(|m| m.modified())
            .is_ok_and(|t| t.elapsed().is_ok_and(|d| d > Duration::from_secs(60)));
        if name.to_string_lossy().starts_with("placemap-pg-")
            && old
            && !e.path().join("data/postmaster.pid").exists()
        {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

static SHARED: OnceLock<Option<Cluster>> = OnceLock::new();
static DATABASES: AtomicU32 = AtomicU32::new(0);

/// The binary's shared cluster, started on first use.
pub fn shared() -> Option<&'static Cluster> {
    SHARED.get_or_init(Cluster::start).as_ref()
}

/// A fresh, empty database on the shared cluster: its URL.
pub fn database() -> Option<String> {
    let c = shared()?;
    Some(c.create_database())
}

impl Cluster {
    /// `initdb` and a running server on a free port.
    pub fn start() -> Option<Cluster> {
        let Some(bin) = bin_dir() else {
            return unavailable("initdb not found (apt-get install postgresql)".into());
        };
        // SAFETY: reads our own ids
        let root = unsafe { libc::geteuid() } == 0;
        let user = if root {
            match unprivileged() {
                Some(u) => Some(u),
                None => return unavailable("running as root with no unprivileged user".into()),
            }
        } else {
            None
        };
        sweep_stale();
        let tmp = tempfile::Builder::new()
            .prefix("placemap-pg-")
            .tempdir()
            .expect("a temp dir");
        let dir = tmp.path().join("data");
        std::fs::create_dir(&dir).unwrap();
        if let Some((uid, gid)) = user {
            for d in [tmp.path(), dir.as_path()] {
                std::os::unix::fs::chown(d, Some(uid), Some(gid)).unwrap();
            }
        }
        let out = command(&bin.join("initdb"), user, false)
            .args(["-D"])
            .arg(&dir)
            .args(["-U", "placemap", "--auth=trust", "-E", "UTF8", "--no-sync"])
            .stdin(Stdio::null())
            .output()
            .expect("initdb runs");
        if !out.status.success() {
            return unavailable(format!(
                "initdb failed: {}",
                String::from_utf8_lossy(&out.stderr)
            ));
        }
        let c = Cluster {
            bin,
            dir,
            port: free_port(),
            user,
            postmaster: Mutex::new(None),
            _tmp: tmp,
        };
        c.resume();
        Some(c)
    }

    /// A streaming standby of this cluster (`pg_basebackup -R`), running:
    /// what `store.read_url` names in production.
    pub fn standby(&self) -> Cluster {
        let tmp = tempfile::Builder::new()
            .prefix("placemap-pg-")
            .tempdir()
            .expect("a temp dir");
        let dir = tmp.path().join("data");
        if let Some((uid, gid)) = self.user {
            std::os::unix::fs::chown(tmp.path(), Some(uid), Some(gid)).unwrap();
        }
        let out = command(&self.bin.join("pg_basebackup"), self.user, false)
            .arg("-D")
            .arg(&dir)
            .args([
                "-R",
                "-X",
                "stream",
                "-c",
                "fast",
                "-h",
                "127.0.0.1",
                "-U",
                "placemap",
            ])
            .args(["-p", &self.port.to_string()])
            .stdin(Stdio::null())
            .output()
            .expect("pg_basebackup runs");
        assert!(
            out.status.success(),
            "pg_basebackup: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let c = Cluster {
            bin: self.bin.clone(),
            dir,
            port: free_port(),
            user: self.user,
            postmaster: Mutex::new(None),
            _tmp: tmp,
        };
        c.resume();
        c
    }

    /// Starts the server (again), and waits until it takes connections.
    pub fn resume(&self) {
        let mut cmd = command(&self.bin.join("postgres"), self.user, true);
        cmd.arg("-D")
            .arg(&self.dir)
            .args(["-p", &self.port.to_string(), "-k"])
            .arg(&self.dir)
            .args([
                "-c",
                "listen_addresses=127.0.0.1",
                "-c",
                "max_connections=300",
                "-c",
                "shared_buffers=64MB",
                // a test cluster need not survive the machine's power loss;
                // commits still wait for the WAL write (synchronous_commit)
                "-c",
                "fsync=off",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        let (tx, rx) = std::sync::mpsc::channel();
        // the postmaster's parent-death signal follows this thread, which
        // lives as long as the postmaster does
        std::thread::spawn(move || {
            let mut child: Child = cmd.spawn().expect("postgres starts");
            let _ = tx.send(child.id());
            let _ = child.wait();
        });
        let pid = rx.recv().expect("the postmaster's pid");
        *self.postmaster.lock().unwrap() = Some(pid);
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(60) {
            if self.sql("postgres", "SELECT 1").is_ok() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("PostgreSQL did not take connections within 60 s");
    }

    /// A fast shutdown (SIGINT), waiting until the server is gone.
    pub fn pause(&self) {
        let Some(pid) = self.postmaster.lock().unwrap().take() else {
            return;
        };
        // SAFETY: signalling the server we started
        unsafe {
            libc::kill(pid as i32, libc::SIGINT);
        }
        let t = Instant::now();
        // SAFETY: signal 0 only asks whether the pid lives
        while unsafe { libc::kill(pid as i32, 0) } == 0 && t.elapsed() < Duration::from_secs(30) {
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Writes a file into the data folder, owned by the server's user
    /// (a TLS key must be, and 0600).
    pub fn put_file(&self, name: &str, bytes: &[u8]) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let path = self.dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        if let Some((uid, gid)) = self.user {
            std::os::unix::fs::chown(&path, Some(uid), Some(gid)).unwrap();
        }
        path
    }

    pub fn url(&self, db: &str) -> String {
        format!(
            "postgres://placemap@127.0.0.1:{}/{db}?sslmode=disable",
            self.port
        )
    }

    pub fn create_database(&self) -> String {
        let name = format!("t{}", DATABASES.fetch_add(1, Ordering::Relaxed));
        self.sql("postgres", &format!("CREATE DATABASE {name}"))
            .expect("CREATE DATABASE");
        self.url(&name)
    }

    /// Runs statements on database `db`; the rows' first columns as text.
    pub fn sql(&self, db: &str, statements: &str) -> Result<Vec<String>, String> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let (client, conn) = tokio_postgres::connect(&self.url(db), tokio_postgres::NoTls)
                .await
                .map_err(|e| e.to_string())?;
            let conn = tokio::spawn(conn);
            let rows = client
                .simple_query(statements)
                .await
                .map_err(|e| e.to_string())?;
            drop(client);
            let _ = conn.await;
            Ok(rows
                .into_iter()
                .filter_map(|m| match m {
                    tokio_postgres::SimpleQueryMessage::Row(r) => r.get(0).map(String::from),
                    _ => None,
                })
                .collect())
        })
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.pause();
    }
}
