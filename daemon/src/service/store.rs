//! The durable record store: one SQLite database (`rheod.sqlite`) in the data
//! directory, in WAL mode with `synchronous = FULL`, so that an entry whose
//! `append` returned is on the disk and survives a power cut or SIGKILL.
//!
//! Every report of the station loop (measurement, fault, phase change, bus
//! state, operator action, service start) is one row: a monotonically
//! increasing `id` (the SSE event id and the `id` of the stdout line), the
//! wall-clock time, the station, the kind, and the JSON line itself. The
//! store owns the schema, retention and the file's integrity; it knows
//! nothing of stations.
//!
//! **Integrity.** [`Store::open`] runs `PRAGMA quick_check` before anything
//! is written. A damaged file (the check fails, or SQLite answers
//! `SQLITE_CORRUPT` / `SQLITE_NOTADB`, at open or on any later write; a
//! reader's such error has the writer run the check, [`Store::check`]) is
//! never written again: it is moved aside with its `-wal` and `-shm` as
//! `rheod.sqlite.corrupt-<unix seconds>[-N]` and kept, and a fresh database
//! takes its place so that measuring goes on with every record kept. The
//! move is reported by [`Store::aside`]; the service shows it as a store
//! fault (`/readyz` 503, `rheod_store_fault 1`) until it is restarted.
//!
//! Every error names the database file and, where SQLite's own message
//! does not say it (`unable to open database file`, `attempt to write a
//! readonly database`), the reason: a missing directory, a permission, a
//! read-only file system.

use super::StoreConfig;
use rusqlite::{params, Connection, ErrorCode, OpenFlags};
use rustix::fs::Access;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The database file's name in the data directory.
pub const FILE_NAME: &str = "rheod.sqlite";

/// Entries committed in one transaction by [`Store::append_batch`], at most
/// (the caller splits longer runs).
pub const MAX_BATCH: usize = 512;

/// Why the store could not do what it was asked.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The data directory could not be created.
    #[error("data directory {path}: {source}")]
    Dir {
        /// The directory.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The file system is (nearly) full: nothing was written.
    #[error(
        "store full: {free_bytes} bytes free in the data directory, {min_free_bytes} required"
    )]
    Full {
        /// Free bytes left.
        free_bytes: u64,
        /// The configured floor.
        min_free_bytes: u64,
    },
    /// SQLite said no (a query on a reader connection).
    #[error("store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    /// SQLite refused an operation on the database file.
    #[error("store {path}: cannot {doing}: {reason}")]
    File {
        /// The database file.
        path: String,
        /// What was being done (`open`, `write`, `check`).
        doing: &'static str,
        /// SQLite's message and, where it can be found, why (a missing
        /// directory, a permission, a read-only file system).
        reason: String,
        /// SQLite's error.
        #[source]
        source: Box<rusqlite::Error>,
    },
    /// The database file is damaged (`PRAGMA quick_check` failed).
    #[error("store {path}: the database is damaged: {detail}")]
    Corrupt {
        /// The database file.
        path: String,
        /// The check's first findings.
        detail: String,
    },
    /// The store is out of use: its damaged file could not be moved aside
    /// (nothing is written until the service is restarted).
    #[error("store {path}: out of use: {reason}")]
    Unusable {
        /// The database file.
        path: String,
        /// Why (the failed move).
        reason: String,
    },
    /// A damaged database file could not be moved aside.
    #[error("store {path}: damaged, and cannot be moved aside to {aside}: {source}")]
    Aside {
        /// The damaged file.
        path: String,
        /// Where it was to go.
        aside: String,
        /// Why not.
        source: std::io::Error,
    },
}

fn sqlite_code(e: &rusqlite::Error) -> Option<ErrorCode> {
    match e {
        rusqlite::Error::SqliteFailure(f, _) => Some(f.code),
        _ => None,
    }
}

impl StoreError {
    fn sqlite(&self) -> Option<&rusqlite::Error> {
        match self {
            StoreError::Sqlite(e) => Some(e),
            StoreError::File { source, .. } => Some(source),
            _ => None,
        }
    }

    /// Whether this is the disk filling up (a fault to report and retry, not
    /// a reason to stop).
    pub fn is_full(&self) -> bool {
        matches!(self, StoreError::Full { .. })
            || self.sqlite().and_then(sqlite_code) == Some(ErrorCode::DiskFull)
    }

    /// Whether the database file is damaged (`SQLITE_CORRUPT`,
    /// `SQLITE_NOTADB`, or a failed integrity check): it must not be
    /// written again.
    pub fn is_corrupt(&self) -> bool {
        matches!(self, StoreError::Corrupt { .. })
            || matches!(
                self.sqlite().and_then(sqlite_code),
                Some(ErrorCode::DatabaseCorrupt | ErrorCode::NotADatabase)
            )
    }
}

/// The stored kinds that are measurements: a Marsh cycle, a helical
/// interval, a concentric interval.
pub const MEASUREMENT_KINDS: &[&str] = &["cycle", "interval", "concentric"];

/// A damaged database moved aside (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Aside {
    /// Where the damaged file now is (its `-wal` and `-shm`, if any, beside
    /// it with those suffixes).
    pub path: PathBuf,
    /// What was wrong with it.
    pub reason: String,
}

impl std::fmt::Display for Aside {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "database damaged ({}): kept as {}; records go to a fresh database",
            self.reason,
            self.path.display()
        )
    }
}

/// One stored report.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Entry {
    /// Row id, increasing.
    pub id: i64,
    /// Wall-clock time, seconds since the Unix epoch.
    pub unix_s: f64,
    /// Station name (`""` for the service's own entries).
    pub station: String,
    /// `cycle`, `interval`, `fault`, `phase`, `bus`, `control`, `ready`, `store`.
    pub kind: String,
    /// The report's JSON line.
    pub body: String,
}

/// A query of the store.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Query<'a> {
    /// Only these kinds (empty: all).
    pub kinds: &'a [&'a str],
    /// Only this station.
    pub station: Option<&'a str>,
    /// Only entries at or after this time (Unix seconds).
    pub since_unix_s: Option<f64>,
    /// Only entries with a larger id.
    pub after_id: Option<i64>,
    /// At most this many, the newest (returned oldest first).
    pub limit: usize,
}

/// One entry to commit: time (Unix seconds), station, kind, JSON line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NewEntry<'a> {
    /// Wall-clock time, seconds since the Unix epoch.
    pub unix_s: f64,
    /// Station name (`""` for the service's own entries).
    pub station: &'a str,
    /// The kind (see [`Entry::kind`]).
    pub kind: &'a str,
    /// The report's JSON line.
    pub body: &'a str,
}

/// The open store.
#[derive(Debug)]
pub struct Store {
    conn: Connection,
    dir: PathBuf,
    cfg: StoreConfig,
    /// Test hook: every commit takes this much longer (a slow disk).
    commit_delay: Duration,
    /// The damaged database moved aside, if one was.
    aside: Option<Aside>,
    /// Why the store is out of use (a damaged file that could not be
    /// moved aside), if it is.
    unusable: Option<String>,
    /// The free-space floor (`cfg.min_free_bytes`; tests change it while a
    /// writer thread owns the store).
    min_free_bytes: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS entries (
    id      INTEGER PRIMARY KEY AUTOINCREMENT,
    unix_s  REAL NOT NULL,
    station TEXT NOT NULL,
    kind    TEXT NOT NULL,
    body    TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS entries_by_kind ON entries (kind, station, id);
CREATE INDEX IF NOT EXISTS entries_by_time ON entries (unix_s);
CREATE TABLE IF NOT EXISTS fleet (
    key   TEXT PRIMARY KEY,
    value INTEGER NOT NULL
);
";

/// Path of the database in `dir`.
pub fn path_in(dir: &Path) -> PathBuf {
    dir.join(FILE_NAME)
}

/// `path` with `suffix` appended to its file name (`-wal`, `-shm`).
fn with_suffix(path: &Path, suffix: &str) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// Whether this process may `mode` (`Access::WRITE_OK`, …) `path`: `Err`
/// with the system's reason when not.
fn access(path: &Path, mode: Access) -> Result<(), std::io::Error> {
    rustix::fs::access(path, mode).map_err(Into::into)
}

/// SQLite's message for `e` and, for the errors whose message names no
/// cause, the cause as the file system tells it.
fn explain(path: &Path, e: &rusqlite::Error) -> String {
    let msg = match e {
        rusqlite::Error::SqliteFailure(_, Some(m)) => m.clone(),
        other => other.to_string(),
    };
    let dir = path.parent().unwrap_or(Path::new("."));
    let cause = match sqlite_code(e) {
        Some(ErrorCode::CannotOpen) => {
            if !dir.is_dir() {
                Some(format!("directory {} does not exist", dir.display()))
            } else if let Err(io) = access(dir, Access::WRITE_OK | Access::EXEC_OK) {
                Some(format!("directory {}: {io}", dir.display()))
            } else if path.is_dir() {
                Some(format!("{} is a directory", path.display()))
            } else if path.exists() {
                access(path, Access::READ_OK | Access::WRITE_OK)
                    .err()
                    .map(|io| format!("{}: {io}", path.display()))
            } else {
                None
            }
        }
        Some(ErrorCode::ReadOnly) => {
            if let Err(io) = access(path, Access::WRITE_OK) {
                Some(format!("{}: {io}", path.display()))
            } else if let Err(io) = access(dir, Access::WRITE_OK) {
                Some(format!(
                    "directory {} (SQLite writes its -wal and -shm there): {io}",
                    dir.display()
                ))
            } else {
                None
            }
        }
        _ => None,
    };
    match cause {
        Some(c) => format!("{msg} ({c})"),
        None => msg,
    }
}

fn file_error(path: &Path, doing: &'static str, source: rusqlite::Error) -> StoreError {
    StoreError::File {
        path: path.display().to_string(),
        doing,
        reason: explain(path, &source),
        source: Box::new(source),
    }
}

/// `PRAGMA quick_check` on `conn`: `Err` (corrupt) with its first findings.
fn quick_check(path: &Path, conn: &Connection) -> Result<(), StoreError> {
    let findings: Vec<String> = {
        let mut stmt = conn
            .prepare("PRAGMA quick_check(5)")
            .map_err(|e| file_error(path, "check", e))?;
        let rows = stmt
            .query_map([], |r| r.get::<_, String>(0))
            .map_err(|e| file_error(path, "check", e))?;
        rows.collect::<Result<_, _>>()
            .map_err(|e| file_error(path, "check", e))?
    };
    if findings != ["ok"] {
        return Err(StoreError::Corrupt {
            path: path.display().to_string(),
            detail: findings.join("; "),
        });
    }
    Ok(())
}

/// Open `path` and check it; create the schema. A damaged file gives an
/// error for which [`StoreError::is_corrupt`] holds, with nothing written
/// into it (no checkpoint of its WAL on close either).
fn open_checked(path: &Path) -> Result<Connection, StoreError> {
    let conn = Connection::open(path).map_err(|e| file_error(path, "open", e))?;
    // Until the check passes, closing must not copy the WAL into the file.
    conn.set_db_config(
        rusqlite::config::DbConfig::SQLITE_DBCONFIG_NO_CKPT_ON_CLOSE,
        true,
    )
    .map_err(|e| file_error(path, "open", e))?;
    conn.busy_timeout(Duration::from_secs(2))
        .map_err(|e| file_error(path, "open", e))?;
    quick_check(path, &conn)?;
    // WAL: readers (the HTTP thread) never block the writer; FULL: every
    // commit is fsynced, so a committed entry survives a power cut.
    conn.pragma_update(None, "journal_mode", "WAL")
        .map_err(|e| file_error(path, "open", e))?;
    conn.pragma_update(None, "synchronous", "FULL")
        .map_err(|e| file_error(path, "open", e))?;
    conn.execute_batch(SCHEMA)
        .map_err(|e| file_error(path, "write", e))?;
    conn.set_db_config(
        rusqlite::config::DbConfig::SQLITE_DBCONFIG_NO_CKPT_ON_CLOSE,
        false,
    )
    .map_err(|e| file_error(path, "open", e))?;
    Ok(conn)
}

/// Move the damaged database at `path` (with its `-wal` and `-shm`) aside
/// to the first free `…corrupt-<unix_s>[-N]`; returns where it went.
fn move_aside(path: &Path) -> Result<PathBuf, StoreError> {
    let unix_s = std::time::SystemTime::now()
        .duration_since(std::time::SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let base = with_suffix(path, &format!(".corrupt-{unix_s}"));
    let mut aside = base.clone();
    let mut n = 1;
    while aside.exists() || with_suffix(&aside, "-wal").exists() {
        n += 1;
        aside = with_suffix(&base, &format!("-{n}"));
    }
    for suffix in ["", "-wal", "-shm"] {
        let from = with_suffix(path, suffix);
        let to = with_suffix(&aside, suffix);
        match std::fs::rename(&from, &to) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && !suffix.is_empty() => {}
            Err(source) => {
                return Err(StoreError::Aside {
                    path: from.display().to_string(),
                    aside: to.display().to_string(),
                    source,
                })
            }
        }
    }
    Ok(aside)
}

impl Store {
    /// Open (or create) the store in `dir`, creating the directory. A
    /// damaged database is moved aside and a fresh one started (see
    /// [`Store::aside`] and the module docs).
    pub fn open(dir: &Path, cfg: &StoreConfig) -> Result<Store, StoreError> {
        std::fs::create_dir_all(dir).map_err(|source| StoreError::Dir {
            path: dir.display().to_string(),
            source,
        })?;
        let path = path_in(dir);
        let (conn, aside) = match open_checked(&path) {
            Ok(conn) => (conn, None),
            Err(e) if e.is_corrupt() => {
                let reason = e.to_string();
                let aside = move_aside(&path)?;
                tracing::error!(error = %reason, aside = %aside.display(), "store: damaged database moved aside; starting a fresh one");
                (
                    open_checked(&path)?,
                    Some(Aside {
                        path: aside,
                        reason,
                    }),
                )
            }
            Err(e) => return Err(e),
        };
        Ok(Store {
            conn,
            dir: dir.to_path_buf(),
            cfg: cfg.clone(),
            commit_delay: Duration::ZERO,
            aside,
            unusable: None,
            min_free_bytes: std::sync::Arc::new(cfg.min_free_bytes.into()),
        })
    }

    /// The store in `dir` opened without the integrity check (tests play a
    /// file damaged after the check).
    #[cfg(test)]
    pub(crate) fn open_unchecked(dir: &Path) -> Store {
        Store {
            conn: Connection::open(path_in(dir)).unwrap(),
            dir: dir.to_path_buf(),
            cfg: StoreConfig::default(),
            commit_delay: Duration::ZERO,
            aside: None,
            unusable: None,
            min_free_bytes: std::sync::Arc::new(0.into()),
        }
    }

    /// The path of the database file.
    pub fn path(&self) -> PathBuf {
        path_in(&self.dir)
    }

    /// The damaged database this store moved aside (at open or since), if
    /// any.
    pub fn aside(&self) -> Option<&Aside> {
        self.aside.as_ref()
    }

    /// Test hook (a slow disk): every later commit takes `delay` longer.
    pub fn set_commit_delay(&mut self, delay: Duration) {
        self.commit_delay = delay;
    }

    /// Check the file (`PRAGMA quick_check`): `Err` for which
    /// [`StoreError::is_corrupt`] holds when it is damaged.
    pub fn check(&self) -> Result<(), StoreError> {
        quick_check(&self.path(), &self.conn)
    }

    /// The file was found damaged (`why`): stop writing it, move it aside
    /// and start a fresh database in its place. Returns the move.
    pub fn quarantine(&mut self, why: &StoreError) -> Result<Aside, StoreError> {
        let path = self.path();
        // Close the damaged file without copying its WAL into it.
        let _ = self.conn.set_db_config(
            rusqlite::config::DbConfig::SQLITE_DBCONFIG_NO_CKPT_ON_CLOSE,
            true,
        );
        let old = std::mem::replace(
            &mut self.conn,
            Connection::open_in_memory().map_err(|e| file_error(&path, "open", e))?,
        );
        drop(old);
        // Until a fresh file is open, nothing may be written (the in-memory
        // stand-in would lose it).
        self.unusable = Some(format!("damaged ({why}), not yet moved aside"));
        let moved = match move_aside(&path) {
            Ok(p) => p,
            Err(e) => {
                self.unusable = Some(e.to_string());
                return Err(e);
            }
        };
        let aside = Aside {
            path: moved,
            reason: why.to_string(),
        };
        tracing::error!(error = %aside.reason, aside = %aside.path.display(), "store: damaged database moved aside; starting a fresh one");
        self.conn = open_checked(&path).inspect_err(|e| self.unusable = Some(e.to_string()))?;
        self.unusable = None;
        self.aside = Some(aside.clone());
        Ok(aside)
    }

    /// Commit one entry; returns its id. Refuses (without writing) when the
    /// file system has less than `min_free_bytes` free.
    pub fn append(
        &mut self,
        unix_s: f64,
        station: &str,
        kind: &str,
        body: &str,
    ) -> Result<i64, StoreError> {
        let ids = self.append_batch(&[NewEntry {
            unix_s,
            station,
            kind,
            body,
        }])?;
        ids.first()
            .copied()
            .ok_or_else(|| file_error(&self.path(), "write", rusqlite::Error::QueryReturnedNoRows))
    }

    /// Commit `entries` in one transaction (one fsync), in order; returns
    /// their ids. All or nothing: on an error none is stored. Refuses
    /// (without writing) when the file system has less than
    /// `min_free_bytes` free.
    pub fn append_batch(&mut self, entries: &[NewEntry<'_>]) -> Result<Vec<i64>, StoreError> {
        if let Some(reason) = &self.unusable {
            return Err(StoreError::Unusable {
                path: self.path().display().to_string(),
                reason: reason.clone(),
            });
        }
        let min_free_bytes = self
            .min_free_bytes
            .load(std::sync::atomic::Ordering::Relaxed);
        if let Some(free_bytes) = free_bytes(&self.dir) {
            if free_bytes < min_free_bytes {
                return Err(StoreError::Full {
                    free_bytes,
                    min_free_bytes,
                });
            }
        }
        if !self.commit_delay.is_zero() {
            std::thread::sleep(self.commit_delay);
        }
        let path = path_in(&self.dir);
        let tx = self
            .conn
            .transaction()
            .map_err(|e| file_error(&path, "write", e))?;
        let mut ids = Vec::with_capacity(entries.len());
        {
            let mut stmt = tx
                .prepare_cached(
                    "INSERT INTO entries (unix_s, station, kind, body) VALUES (?1, ?2, ?3, ?4)",
                )
                .map_err(|e| file_error(&path, "write", e))?;
            for e in entries {
                stmt.execute(params![e.unix_s, e.station, e.kind, e.body])
                    .map_err(|e| file_error(&path, "write", e))?;
                ids.push(tx.last_insert_rowid());
            }
        }
        tx.commit().map_err(|e| file_error(&path, "write", e))?;
        Ok(ids)
    }

    /// The free-space floor, to change while a writer thread owns the store
    /// (tests play a disk filling and emptying).
    #[cfg(test)]
    pub(crate) fn free_space_floor(&self) -> std::sync::Arc<std::sync::atomic::AtomicU64> {
        self.min_free_bytes.clone()
    }

    /// Delete entries older than the retention; returns how many.
    pub fn prune(&mut self, now_unix_s: f64) -> Result<usize, StoreError> {
        let cutoff = now_unix_s - self.cfg.retention_days * 86_400.0;
        let path = self.path();
        self.conn
            .execute("DELETE FROM entries WHERE unix_s < ?1", params![cutoff])
            .map_err(|e| file_error(&path, "write", e))
    }

    /// Entries matching `q`.
    pub fn query(&self, q: &Query<'_>) -> Result<Vec<Entry>, StoreError> {
        query(&self.conn, q)
    }
}

/// A read-only connection to the store in `dir` (the HTTP thread's).
pub fn open_reader(dir: &Path) -> Result<Connection, StoreError> {
    let path = path_in(dir);
    let conn = Connection::open_with_flags(
        &path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| file_error(&path, "open", e))?;
    conn.busy_timeout(Duration::from_secs(2))?;
    Ok(conn)
}

/// Entries matching `q` on any connection: the newest `limit`, in
/// increasing id order.
pub fn query(conn: &Connection, q: &Query<'_>) -> Result<Vec<Entry>, StoreError> {
    select(
        conn,
        &Page {
            kinds: q.kinds,
            station: q.station,
            since_unix_s: q.since_unix_s,
            after_id: q.after_id,
            before_id: None,
            limit: q.limit,
        },
        false,
    )
}

/// The fleet publisher's keys in the `fleet` table: the last entry id the
/// broker acknowledged, and the last Sparkplug `bdSeq` used.
pub mod fleet_key {
    /// Every entry up to this id has been acknowledged by the broker (QoS 1).
    pub const CURSOR: &str = "cursor";
    /// The `bdSeq` of the last connection (its NBIRTH and NDEATH).
    pub const BD_SEQ: &str = "bd_seq";
}

/// A read-write connection to the store in `dir` for the fleet publisher:
/// it reads entries and writes only its own `fleet` table. The file and
/// its schema must exist (the store writer makes them when it opens).
pub fn open_fleet(dir: &Path) -> Result<Connection, StoreError> {
    let path = path_in(dir);
    let conn = Connection::open_with_flags(
        &path,
        OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| file_error(&path, "open", e))?;
    // No busy wait: reads never wait in WAL mode, and a write of the cursor
    // that finds the writer committing gives way at once (SQLITE_BUSY) and
    // is tried again later (`fleet::save_cursor`), so the publisher never
    // queues behind the store writer.
    conn.busy_timeout(Duration::ZERO)?;
    // The cursor may lag a power cut by a commit: at worst a few records go
    // out again, marked historical, which a host drops by id.
    conn.pragma_update(None, "synchronous", "NORMAL")?;
    // The `fleet` table is the writer's schema (made at its open).
    Ok(conn)
}

/// The fleet table's `key`, if set.
pub fn fleet_value(conn: &Connection, key: &str) -> Result<Option<i64>, StoreError> {
    use rusqlite::OptionalExtension as _;
    Ok(conn
        .query_row("SELECT value FROM fleet WHERE key = ?", [key], |r| r.get(0))
        .optional()?)
}

/// Whether `e` is SQLite's "the database is locked" (another connection is
/// writing): worth trying again.
pub fn is_busy(e: &StoreError) -> bool {
    matches!(e, StoreError::Sqlite(rusqlite::Error::SqliteFailure(f, _))
        if matches!(f.code, ErrorCode::DatabaseBusy | ErrorCode::DatabaseLocked))
}

/// Set the fleet table's `key` to `value`.
pub fn set_fleet_value(conn: &Connection, key: &str, value: i64) -> Result<(), StoreError> {
    conn.execute(
        "INSERT INTO fleet (key, value) VALUES (?1, ?2) \
         ON CONFLICT(key) DO UPDATE SET value = excluded.value",
        params![key, value],
    )?;
    Ok(())
}

/// The largest entry id in the store (0 when empty).
pub fn last_id(conn: &Connection) -> Result<i64, StoreError> {
    Ok(conn.query_row("SELECT COALESCE(MAX(id), 0) FROM entries", [], |r| r.get(0))?)
}

/// One page of entries, walked by id (the `/measurements` cursors).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Page<'a> {
    /// Only these kinds (empty: all).
    pub kinds: &'a [&'a str],
    /// Only this station.
    pub station: Option<&'a str>,
    /// Only entries at or after this time (Unix seconds).
    pub since_unix_s: Option<f64>,
    /// Only ids above this; the page is then the *oldest* `limit` of them
    /// (walking forward).
    pub after_id: Option<i64>,
    /// Only ids below this; without `after_id` the page is the *newest*
    /// `limit` of them (walking back).
    pub before_id: Option<i64>,
    /// At most this many.
    pub limit: usize,
}

/// The entries of page `q`, always in increasing id order: with `after_id`
/// the first `limit` above it, otherwise the last `limit` below `before_id`
/// (or the newest). Ids never repeat and rows are never skipped, so walking
/// from one page's last (or first) id covers every matching entry once.
pub fn page(conn: &Connection, q: &Page<'_>) -> Result<Vec<Entry>, StoreError> {
    select(conn, q, q.after_id.is_some())
}

/// The entries matching `q`'s filters, the first `limit` by id (`forward`)
/// or the last `limit`, returned in increasing id order either way.
fn select(conn: &Connection, q: &Page<'_>, forward: bool) -> Result<Vec<Entry>, StoreError> {
    let mut sql = String::from("SELECT id, unix_s, station, kind, body FROM entries WHERE 1");
    let mut args: Vec<rusqlite::types::Value> = Vec::new();
    if !q.kinds.is_empty() {
        sql.push_str(" AND kind IN (");
        for (i, k) in q.kinds.iter().enumerate() {
            sql.push_str(if i == 0 { "?" } else { ", ?" });
            args.push((*k).to_string().into());
        }
        sql.push(')');
    }
    if let Some(s) = q.station {
        sql.push_str(" AND station = ?");
        args.push(s.to_string().into());
    }
    if let Some(t) = q.since_unix_s {
        sql.push_str(" AND unix_s >= ?");
        args.push(t.into());
    }
    if let Some(id) = q.after_id {
        sql.push_str(" AND id > ?");
        args.push(id.into());
    }
    if let Some(id) = q.before_id {
        sql.push_str(" AND id < ?");
        args.push(id.into());
    }
    sql.push_str(if forward {
        " ORDER BY id ASC LIMIT ?"
    } else {
        " ORDER BY id DESC LIMIT ?"
    });
    args.push(i64::try_from(q.limit).unwrap_or(i64::MAX).into());
    let mut stmt = conn.prepare(&sql)?;
    let rows = stmt.query_map(rusqlite::params_from_iter(args), |r| {
        Ok(Entry {
            id: r.get(0)?,
            unix_s: r.get(1)?,
            station: r.get(2)?,
            kind: r.get(3)?,
            body: r.get(4)?,
        })
    })?;
    let mut out = rows.collect::<Result<Vec<_>, _>>()?;
    if !forward {
        out.reverse();
    }
    Ok(out)
}

/// Free bytes for unprivileged users on the file system holding `dir`.
fn free_bytes(dir: &Path) -> Option<u64> {
    let st = rustix::fs::statvfs(dir).ok()?;
    Some(st.f_bavail.saturating_mul(st.f_frsize))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("rheod-store-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn entries_come_back_in_order_and_by_filter() {
        let dir = tmp("order");
        let mut s = Store::open(&dir, &StoreConfig::default()).unwrap();
        let a = s.append(100.0, "marsh-1", "cycle", "{\"a\":1}").unwrap();
        let b = s.append(101.0, "marsh-1", "phase", "{}").unwrap();
        let c = s
            .append(102.0, "helical-1", "interval", "{\"c\":3}")
            .unwrap();
        assert!(a < b && b < c);
        let m = s
            .query(&Query {
                kinds: &["cycle", "interval"],
                limit: 10,
                ..Query::default()
            })
            .unwrap();
        assert_eq!(m.iter().map(|e| e.id).collect::<Vec<_>>(), vec![a, c]);
        let m = s
            .query(&Query {
                station: Some("helical-1"),
                limit: 10,
                ..Query::default()
            })
            .unwrap();
        assert_eq!(m.len(), 1);
        let m = s
            .query(&Query {
                since_unix_s: Some(101.0),
                limit: 1,
                ..Query::default()
            })
            .unwrap();
        assert_eq!(m[0].id, c, "the newest within the limit");
        // Reopening keeps everything, and ids go on increasing.
        drop(s);
        let mut s = Store::open(&dir, &StoreConfig::default()).unwrap();
        assert!(s.append(103.0, "", "ready", "{}").unwrap() > c);
        let r = open_reader(&dir).unwrap();
        assert_eq!(
            query(
                &r,
                &Query {
                    limit: 100,
                    ..Query::default()
                }
            )
            .unwrap()
            .len(),
            4
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn pages_walk_every_entry_once_both_ways() {
        let dir = tmp("page");
        let mut s = Store::open(&dir, &StoreConfig::default()).unwrap();
        let mut want = Vec::new();
        for i in 0..23 {
            let kind = if i % 3 == 0 { "phase" } else { "cycle" };
            let id = s.append(100.0 + f64::from(i), "m", kind, "{}").unwrap();
            if kind == "cycle" {
                want.push(id);
            }
        }
        let r = open_reader(&dir).unwrap();
        let q = |after_id, before_id| Page {
            kinds: &["cycle"],
            after_id,
            before_id,
            limit: 4,
            ..Page::default()
        };
        // Forward from the start, each page from the last id of the one before.
        let (mut seen, mut after) = (Vec::new(), 0);
        loop {
            let p = page(&r, &q(Some(after), None)).unwrap();
            assert!(p.windows(2).all(|w| w[0].id < w[1].id), "{p:?}");
            seen.extend(p.iter().map(|e| e.id));
            match p.last() {
                Some(e) if p.len() == 4 => after = e.id,
                _ => break,
            }
        }
        assert_eq!(seen, want);
        // Back from the newest, each page from the first id of the one before.
        let (mut seen, mut before) = (Vec::new(), None);
        loop {
            let p = page(&r, &q(None, before)).unwrap();
            assert!(p.windows(2).all(|w| w[0].id < w[1].id), "{p:?}");
            seen.splice(0..0, p.iter().map(|e| e.id));
            match p.first() {
                Some(e) if p.len() == 4 => before = Some(e.id),
                _ => break,
            }
        }
        assert_eq!(seen, want);
        // Both bounds: the ids strictly between.
        let p = page(&r, &q(Some(want[2]), Some(want[5]))).unwrap();
        assert_eq!(p.iter().map(|e| e.id).collect::<Vec<_>>(), want[3..5]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn retention_deletes_old_entries_only() {
        let dir = tmp("prune");
        let cfg = StoreConfig {
            retention_days: 1.0,
            ..StoreConfig::default()
        };
        let mut s = Store::open(&dir, &cfg).unwrap();
        s.append(0.0, "m", "cycle", "{}").unwrap();
        s.append(86_400.0 * 2.0, "m", "cycle", "{}").unwrap();
        assert_eq!(s.prune(86_400.0 * 2.5).unwrap(), 1);
        assert_eq!(
            s.query(&Query {
                limit: 10,
                ..Query::default()
            })
            .unwrap()
            .len(),
            1
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_full_disk_is_an_error_that_says_so_and_writes_nothing() {
        let dir = tmp("full");
        let cfg = StoreConfig {
            min_free_bytes: u64::MAX,
            ..StoreConfig::default()
        };
        let mut s = Store::open(&dir, &cfg).unwrap();
        let e = s.append(1.0, "m", "cycle", "{}").unwrap_err();
        assert!(e.is_full(), "{e}");
        assert!(e.to_string().contains("store full"), "{e}");
        assert!(s
            .query(&Query {
                limit: 10,
                ..Query::default()
            })
            .unwrap()
            .is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A store of `n` entries in `dir`, closed; then 8 KB of garbage written
    /// into the middle of its file. Returns the damaged file's bytes.
    pub(crate) fn damaged_store(dir: &Path, n: usize) -> Vec<u8> {
        let mut s = Store::open(dir, &StoreConfig::default()).unwrap();
        let body = format!("{{\"pad\":\"{}\"}}", "x".repeat(200));
        let rows: Vec<NewEntry<'_>> = (0..n)
            .map(|i| NewEntry {
                unix_s: i as f64,
                station: "marsh-1",
                kind: "cycle",
                body: &body,
            })
            .collect();
        for chunk in rows.chunks(MAX_BATCH) {
            s.append_batch(chunk).unwrap();
        }
        drop(s);
        let path = path_in(dir);
        let mut bytes = std::fs::read(&path).unwrap();
        assert!(bytes.len() > 64 * 1024, "{} bytes", bytes.len());
        let mid = bytes.len() / 2 / 4096 * 4096;
        for (i, b) in bytes[mid..mid + 8192].iter_mut().enumerate() {
            *b = (i as u8).wrapping_mul(37) ^ 0xA5;
        }
        std::fs::write(&path, &bytes).unwrap();
        bytes
    }

    #[test]
    fn a_damaged_database_is_moved_aside_untouched_and_a_fresh_one_started() {
        let dir = tmp("corrupt");
        let damaged = damaged_store(&dir, 2000);
        let mut s = Store::open(&dir, &StoreConfig::default()).unwrap();
        let aside = s.aside().cloned().expect("the damage is found at open");
        assert!(
            aside.reason.contains("damaged") || aside.reason.contains("malformed"),
            "{aside:?}"
        );
        assert!(
            aside.reason.contains(FILE_NAME),
            "names the file: {aside:?}"
        );
        let name = aside
            .path
            .file_name()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        assert!(name.starts_with("rheod.sqlite.corrupt-"), "{name}");
        // The fresh database takes new entries; the damaged one gets none.
        assert!(s
            .query(&Query {
                limit: 10,
                ..Query::default()
            })
            .unwrap()
            .is_empty());
        s.append(1.0, "m", "cycle", "{}").unwrap();
        drop(s);
        assert_eq!(
            std::fs::read(&aside.path).unwrap(),
            damaged,
            "kept as it was"
        );
        assert!(
            !with_suffix(&aside.path, "-wal").exists() || {
                std::fs::metadata(with_suffix(&aside.path, "-wal"))
                    .unwrap()
                    .len()
                    == 0
            }
        );
        // A second damage goes beside the first, not over it.
        let mut s = Store::open(&dir, &StoreConfig::default()).unwrap();
        assert!(s.aside().is_none(), "the fresh database is sound");
        let why = StoreError::Corrupt {
            path: "test".into(),
            detail: "played".into(),
        };
        let second = s.quarantine(&why).unwrap();
        assert_ne!(second.path, aside.path);
        assert!(second.path.exists() && aside.path.exists());
        assert_eq!(std::fs::read(&aside.path).unwrap(), damaged);
        s.append(2.0, "m", "cycle", "{}").unwrap();
        assert_eq!(
            s.query(&Query {
                limit: 10,
                ..Query::default()
            })
            .unwrap()
            .len(),
            1
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn open_errors_name_the_file_and_the_reason() {
        // A data directory that is not there (the HTTP reader's open).
        let dir = tmp("missing");
        let e = open_reader(&dir).unwrap_err().to_string();
        assert!(e.contains(&path_in(&dir).display().to_string()), "{e}");
        assert!(e.contains("does not exist"), "{e}");
        // The database's name taken by a directory.
        std::fs::create_dir_all(path_in(&dir)).unwrap();
        let e = Store::open(&dir, &StoreConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains(&path_in(&dir).display().to_string()), "{e}");
        assert!(e.contains("is a directory"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
        // A directory without write permission (root may write anywhere).
        if !rustix::process::geteuid().is_root() {
            use std::os::unix::fs::PermissionsExt;
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o555)).unwrap();
            let e = Store::open(&dir, &StoreConfig::default())
                .unwrap_err()
                .to_string();
            std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
            assert!(e.contains("ermission denied"), "{e}");
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }

    #[test]
    fn a_batch_commits_in_order_or_not_at_all() {
        let dir = tmp("batch");
        let mut s = Store::open(&dir, &StoreConfig::default()).unwrap();
        let rows = [
            NewEntry {
                unix_s: 1.0,
                station: "m",
                kind: "phase",
                body: "{\"a\":1}",
            },
            NewEntry {
                unix_s: 2.0,
                station: "m",
                kind: "phase",
                body: "{\"a\":2}",
            },
        ];
        let ids = s.append_batch(&rows).unwrap();
        assert_eq!(ids.len(), 2);
        assert!(ids[0] < ids[1]);
        s.free_space_floor()
            .store(u64::MAX, std::sync::atomic::Ordering::Relaxed);
        assert!(s.append_batch(&rows).unwrap_err().is_full());
        let all = s
            .query(&Query {
                limit: 10,
                ..Query::default()
            })
            .unwrap();
        assert_eq!(
            all.iter().map(|e| e.body.as_str()).collect::<Vec<_>>(),
            ["{\"a\":1}", "{\"a\":2}"]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A store in `dir` whose file is damaged after the open's check: every
    /// page but the schema's overwritten. Returns it and the file's bytes.
    pub(crate) fn damaged_after_the_check(dir: &Path) -> (Store, Vec<u8>) {
        damaged_store(dir, 2000);
        let path = path_in(dir);
        let mut damaged = std::fs::read(&path).unwrap();
        for (i, b) in damaged[4096..].iter_mut().enumerate() {
            *b = (i as u8).wrapping_mul(37) ^ 0x5A;
        }
        std::fs::write(&path, &damaged).unwrap();
        (Store::open_unchecked(dir), damaged)
    }

    #[test]
    fn a_write_into_a_damaged_file_is_a_corruption_error() {
        let dir = tmp("corrupt-write");
        let (mut s, damaged) = damaged_after_the_check(&dir);
        let e = s
            .append(1e6, "marsh-1", "cycle", "{}")
            .expect_err("a write into the damaged pages fails");
        assert!(e.is_corrupt(), "{e}");
        assert!(e.to_string().contains(FILE_NAME), "{e}");
        let aside = s.quarantine(&e).unwrap();
        assert_eq!(
            std::fs::read(&aside.path).unwrap(),
            damaged,
            "kept untouched"
        );
        s.append(2.0, "m", "cycle", "{}").unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
