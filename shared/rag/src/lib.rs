//! # hybridnav-rag — the retrieval store
//!
//! Owns the persistent memory of the Pi side: the situations the robot asked
//! about, the advice it got, the measured outcome of each advice, and the
//! deadlock episodes, in one SQLite file (through `rusqlite`, SQLite bundled)
//! shared by `prompt-builder` (writes situations, retrieves) and
//! `feedback-evaluator` (writes advice and outcomes).
//!
//! * **Durability**: WAL journal, `synchronous = FULL`: a write that returned
//!   `Ok` is on disk and survives a crash or `kill -9` of either process.
//! * **Retrieval**: the k situations nearest to a new trigger by the
//!   [feature vector](features) among those with the same situation and policy,
//!   with their latest advice and whether it worked. Writers that retrieve keep
//!   an in-memory index of the vectors (loaded at open), so a query scans
//!   memory, not SQLite: see the `retrieval` benchmark for 10k/100k rows.
//! * **Retention**: at most `max_situations` situations; when exceeded by 1 %
//!   the oldest are deleted (their advice, outcomes and deadlock rows with them).
//! * **Failure**: every write returns an error instead of panicking; a locked
//!   database waits `busy_timeout_ms` and then fails; a database at its size
//!   cap (`max_db_bytes`) or on a full disk fails with SQLite's "full"; callers
//!   count and log, and retrieval keeps working.
//!
//! ## Schema (version 2, `PRAGMA user_version`)
//!
//! ```sql
//! situations(id PK, created_ms, boot_id, trigger_id, situation, policy, state, features BLOB, summary TEXT)
//! advice(id PK, situation_id → situations, advice_id, trigger_id, round, source, answer TEXT, created_ms)
//! outcomes(advice_row PK → advice, reward_before, reward_after, refused, effective, created_ms)
//! horizons(advice_row PK → advice, good, score, end_kind, progress_mm, min_distance_mm, created_ms)
//! deadlocks(id PK, situation_id → situations, states BLOB, actions BLOB, resolved, created_ms)
//! ```
//!
//! `horizons` (version 2) holds the label of each advice: what followed its
//! trigger over the firmware's horizon (`hybridnav_firmware::horizon`). A
//! version-1 file is migrated on open (the table is added; nothing else changes).
//!
//! **Which examples are shown.** An advice's verdict is its horizon label when
//! there is one, else the older reward comparison of its outcome. Retrieval
//! returns, among the nearest situations, those whose answer is verified good
//! first, then unmeasured ones, then failures — a small model copies what it
//! sees, so what worked comes first.
//!
//! `features` is [`FEATURE_DIM`] little-endian f32; `situation`, `policy`,
//! `source` are the protocol's enum indices (`source` 4: an imported labelled
//! example, [`Store::import_labelled`]).

pub mod features;

pub use features::{FEATURE_DIM, Features, distance2, features, summary};

use hybridnav_protocol::{Advice, Horizon, Outcome, Policy, Situation, Trigger, TriggerContext};
use rusqlite::{Connection, OptionalExtension, params};
use std::collections::HashMap;
use std::path::Path;
use std::time::Duration;

/// Why a store operation failed.
#[derive(Debug, thiserror::Error)]
pub enum RagError {
    /// SQLite refused (locked, disk full, I/O, corrupt file…).
    #[error("sqlite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    /// The file was written by an unknown schema version.
    #[error("unknown store schema version {0}")]
    Schema(i64),
    /// The directory of the store could not be created.
    #[error("cannot create {path}: {source}")]
    Dir {
        /// The directory.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
}

impl RagError {
    /// Whether the error is a lock held too long by another process.
    pub fn is_busy(&self) -> bool {
        matches!(self, RagError::Sqlite(rusqlite::Error::SqliteFailure(e, _))
            if matches!(e.code, rusqlite::ErrorCode::DatabaseBusy | rusqlite::ErrorCode::DatabaseLocked))
    }

    /// Whether the disk is full.
    pub fn is_disk_full(&self) -> bool {
        matches!(self, RagError::Sqlite(rusqlite::Error::SqliteFailure(e, _)) if e.code == rusqlite::ErrorCode::DiskFull)
    }
}

/// How to open a store.
#[derive(Debug, Clone, Copy)]
pub struct StoreOptions {
    /// Situations kept.
    pub max_situations: u64,
    /// Lock wait.
    pub busy_timeout: Duration,
    /// Keep an in-memory retrieval index (the process that retrieves).
    pub index: bool,
    /// Cap of the database file in bytes (`max_page_count`); writes beyond it
    /// fail with SQLite's "database or disk is full".
    pub max_db_bytes: u64,
}

impl StoreOptions {
    /// The options of the `[rag]` config section; `index` for the process that
    /// retrieves.
    pub fn from_config(cfg: &hybridnav_config::RagConfig, index: bool) -> Self {
        Self {
            max_situations: cfg.max_situations,
            busy_timeout: Duration::from_millis(cfg.busy_timeout_ms),
            index,
            max_db_bytes: cfg.max_db_mb << 20,
        }
    }
}

impl Default for StoreOptions {
    fn default() -> Self {
        Self { max_situations: 100_000, busy_timeout: Duration::from_millis(200), index: true, max_db_bytes: 512 << 20 }
    }
}

/// One retrieved past situation.
#[derive(Debug, Clone, PartialEq)]
pub struct Retrieved {
    /// Row id.
    pub situation_id: i64,
    /// Squared feature distance to the query.
    pub distance: f32,
    /// Its summary.
    pub summary: String,
    /// The answer it got (as the model wrote it, or the fallback's equivalent).
    pub answer: String,
    /// `llm`, `fallback` or `correction`.
    pub source: String,
    /// Whether that answer worked (its horizon label, else its outcome's
    /// reward comparison); `None` when nothing was measured.
    pub effective: Option<bool>,
}

/// Row counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    /// Situations.
    pub situations: u64,
    /// Advice.
    pub advice: u64,
    /// Outcomes.
    pub outcomes: u64,
    /// Horizon labels.
    pub horizons: u64,
    /// Deadlock episodes.
    pub deadlocks: u64,
}

/// The store.
pub struct Store {
    conn: Connection,
    opts: StoreOptions,
    index: HashMap<(u8, u8), Vec<(i64, Features)>>,
    rows: u64,
}

/// Schema versions live in `PRAGMA user_version`, migrated in [`Store::open`]
/// by hand: `rusqlite_migration` does the same, but its newest release
/// (2.9.0) is built on rusqlite 0.43 and this workspace on 0.44 — two
/// `libsqlite3-sys` cannot link into one binary.
const SCHEMA_VERSION: i64 = 2;

/// `advice.source` of an imported labelled example (beyond the protocol's
/// `AdviceSource` indices 0–3).
const SOURCE_ORACLE: u8 = 4;
/// `advice.source` of the fallback (the protocol's index).
const SOURCE_FALLBACK: u8 = 1;

/// Version 1 → 2: the horizon labels.
const MIGRATE_2: &str = "
CREATE TABLE IF NOT EXISTS horizons (
    advice_row INTEGER PRIMARY KEY REFERENCES advice(id) ON DELETE CASCADE,
    good INTEGER NOT NULL,
    score REAL NOT NULL,
    end_kind INTEGER NOT NULL,
    progress_mm INTEGER NOT NULL,
    min_distance_mm INTEGER NOT NULL,
    created_ms INTEGER NOT NULL
);
";

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS situations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    created_ms INTEGER NOT NULL,
    boot_id INTEGER NOT NULL,
    trigger_id INTEGER NOT NULL,
    situation INTEGER NOT NULL,
    policy INTEGER NOT NULL,
    state INTEGER NOT NULL,
    features BLOB NOT NULL,
    summary TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS situations_by_trigger ON situations(trigger_id, id);
CREATE TABLE IF NOT EXISTS advice (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    situation_id INTEGER REFERENCES situations(id) ON DELETE CASCADE,
    advice_id INTEGER NOT NULL,
    trigger_id INTEGER NOT NULL,
    round INTEGER NOT NULL,
    source INTEGER NOT NULL,
    answer TEXT NOT NULL,
    created_ms INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS advice_by_situation ON advice(situation_id, id);
CREATE INDEX IF NOT EXISTS advice_by_advice_id ON advice(advice_id, id);
CREATE TABLE IF NOT EXISTS outcomes (
    advice_row INTEGER PRIMARY KEY REFERENCES advice(id) ON DELETE CASCADE,
    reward_before REAL NOT NULL,
    reward_after REAL NOT NULL,
    refused INTEGER NOT NULL,
    effective INTEGER NOT NULL,
    created_ms INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS deadlocks (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    situation_id INTEGER REFERENCES situations(id) ON DELETE CASCADE,
    states BLOB NOT NULL,
    actions BLOB NOT NULL,
    resolved INTEGER,
    created_ms INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS deadlocks_by_situation ON deadlocks(situation_id);
";

/// How far apart, milliseconds, an advice and a situation of the same
/// trigger id may have been stored to belong together: an advice comes within
/// its deadline (≤ 1 s) of the trigger, and trigger ids repeat across MCU
/// boots, so a situation (or an orphan advice) further away belongs to
/// another trigger. Every link between the two ([`Store::insert_advice`],
/// [`Store::insert_situation`], the lazy link at outcome and horizon time)
/// keeps to it.
pub const ORPHAN_LINK_WINDOW_MS: i64 = 10_000;

/// The situation an advice of `trigger_id` stored at `advice_ms` belongs to:
/// the latest of that trigger id stored within [`ORPHAN_LINK_WINDOW_MS`] of it.
fn situation_of(conn: &Connection, trigger_id: u32, advice_ms: i64) -> Result<Option<i64>, RagError> {
    Ok(conn
        .query_row(
            "SELECT id FROM situations WHERE trigger_id = ?1 AND created_ms BETWEEN ?2 AND ?3
             ORDER BY id DESC LIMIT 1",
            params![
                trigger_id,
                advice_ms.saturating_sub(ORPHAN_LINK_WINDOW_MS),
                advice_ms.saturating_add(ORPHAN_LINK_WINDOW_MS)
            ],
            |r| r.get(0),
        )
        .optional()?)
}

fn features_blob(f: &Features) -> Vec<u8> {
    f.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn blob_features(b: &[u8]) -> Option<Features> {
    if b.len() != 4 * FEATURE_DIM {
        return None;
    }
    let mut f = [0f32; FEATURE_DIM];
    for (x, c) in f.iter_mut().zip(b.chunks_exact(4)) {
        *x = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
    Some(f)
}

fn key(situation: Situation, policy: Policy) -> (u8, u8) {
    (situation as u8, policy as u8)
}

impl Store {
    /// Opens (creating if needed) the store at `path`.
    pub fn open(path: &Path, opts: StoreOptions) -> Result<Store, RagError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| RagError::Dir { path: dir.display().to_string(), source })?;
        }
        let conn = Connection::open(path)?;
        conn.busy_timeout(opts.busy_timeout)?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        let page: u64 = conn.pragma_query_value(None, "page_size", |r| r.get::<_, i64>(0))?.max(512) as u64;
        conn.pragma_update(None, "max_page_count", (opts.max_db_bytes / page).max(16) as i64)?;
        let version: i64 = conn.pragma_query_value(None, "user_version", |r| r.get(0))?;
        match version {
            0 => {
                conn.execute_batch(SCHEMA)?;
                conn.execute_batch(MIGRATE_2)?;
                conn.pragma_update(None, "user_version", SCHEMA_VERSION)?;
            }
            1 => {
                conn.execute_batch(MIGRATE_2)?;
                conn.pragma_update(None, "user_version", SCHEMA_VERSION)?;
            }
            SCHEMA_VERSION => {}
            v => return Err(RagError::Schema(v)),
        }
        let mut store = Store { conn, opts, index: HashMap::new(), rows: 0 };
        store.rows = store.count("situations")?;
        if opts.index {
            store.load_index()?;
        }
        Ok(store)
    }

    /// The durability settings the connection runs with: (`journal_mode`,
    /// `synchronous`), e.g. `("wal", 2)` for WAL with `FULL`.
    pub fn durability(&self) -> Result<(String, i64), RagError> {
        let mode: String = self.conn.pragma_query_value(None, "journal_mode", |r| r.get(0))?;
        let sync: i64 = self.conn.pragma_query_value(None, "synchronous", |r| r.get(0))?;
        Ok((mode, sync))
    }

    fn load_index(&mut self) -> Result<(), RagError> {
        let mut stmt = self.conn.prepare("SELECT id, situation, policy, features FROM situations ORDER BY id")?;
        let mut rows = stmt.query([])?;
        let mut index: HashMap<(u8, u8), Vec<(i64, Features)>> = HashMap::new();
        while let Some(r) = rows.next()? {
            let id: i64 = r.get(0)?;
            let s: u8 = r.get(1)?;
            let p: u8 = r.get(2)?;
            let b: Vec<u8> = r.get(3)?;
            // A row with a malformed vector is skipped for retrieval, not fatal.
            if let Some(f) = blob_features(&b) {
                index.entry((s, p)).or_default().push((id, f));
            }
        }
        self.index = index;
        Ok(())
    }

    fn count(&self, table: &str) -> Result<u64, RagError> {
        let n: i64 = self.conn.query_row(&format!("SELECT count(*) FROM {table}"), [], |r| r.get(0))?;
        Ok(n as u64)
    }

    /// Row counts of every table.
    pub fn counts(&self) -> Result<Counts, RagError> {
        Ok(Counts {
            situations: self.count("situations")?,
            advice: self.count("advice")?,
            outcomes: self.count("outcomes")?,
            horizons: self.count("horizons")?,
            deadlocks: self.count("deadlocks")?,
        })
    }

    /// Records a trigger (and a deadlock episode for DeadlockResolution);
    /// returns the situation's row id. The prompt builder stores a situation
    /// after it has published the prompt, so the advice — and even its outcome
    /// — can be stored first: advice of this trigger id stored without a
    /// situation in the last [`ORPHAN_LINK_WINDOW_MS`] is linked to it here
    /// (and a deadlock episode takes the outcome that came before it), so
    /// every order of the three writes ends in the same rows.
    pub fn insert_situation(&mut self, t: &Trigger, boot_id: u32, now_ms: i64) -> Result<i64, RagError> {
        let f = features(t);
        let tx = self.conn.transaction()?;
        tx.execute(
            "INSERT INTO situations (created_ms, boot_id, trigger_id, situation, policy, state, features, summary)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            params![now_ms, boot_id, t.id, t.situation() as u8, t.policy as u8, t.state, features_blob(&f), summary(t)],
        )?;
        let id = tx.last_insert_rowid();
        if let TriggerContext::DeadlockResolution { recent_states, recent_actions, .. } = &t.context {
            let actions: Vec<u8> = recent_actions.iter().map(|a| *a as u8).collect();
            tx.execute(
                "INSERT INTO deadlocks (situation_id, states, actions, resolved, created_ms) VALUES (?1, ?2, ?3, NULL, ?4)",
                params![id, recent_states.as_slice(), actions, now_ms],
            )?;
        }
        let linked = tx.execute(
            "UPDATE advice SET situation_id = ?1 WHERE situation_id IS NULL AND trigger_id = ?2 AND created_ms >= ?3",
            params![id, t.id, now_ms.saturating_sub(ORPHAN_LINK_WINDOW_MS)],
        )?;
        if linked > 0 {
            // The label an outcome or horizon would have set, had the situation been there.
            tx.execute(
                "UPDATE deadlocks SET resolved = COALESCE(
                    (SELECT h.good FROM horizons h JOIN advice a ON a.id = h.advice_row
                     WHERE a.situation_id = ?1 ORDER BY h.created_ms DESC LIMIT 1),
                    (SELECT o.effective FROM outcomes o JOIN advice a ON a.id = o.advice_row
                     WHERE a.situation_id = ?1 ORDER BY o.created_ms DESC LIMIT 1))
                 WHERE situation_id = ?1",
                params![id],
            )?;
        }
        tx.commit()?;
        self.rows += 1;
        if self.opts.index {
            self.index.entry(key(t.situation(), t.policy)).or_default().push((id, f));
        }
        self.enforce_retention()?;
        Ok(id)
    }

    /// Records many triggers, each with an answer, in one transaction (seeding a
    /// store, benchmarks); returns how many were stored.
    pub fn import(&mut self, rows: &[(Trigger, String)], now_ms: i64) -> Result<usize, RagError> {
        self.import_rows(rows.iter().map(|(t, a)| (t, a.as_str(), SOURCE_FALLBACK, None)), now_ms)
    }

    /// Records labelled examples — a trigger, the answer that worked best for it
    /// (e.g. the simulator oracle's on training maps), and whether it is good —
    /// in one transaction; they are retrieved like the robot's own experience,
    /// with source `oracle`. Returns how many were stored.
    pub fn import_labelled(&mut self, rows: &[(Trigger, String, bool)], now_ms: i64) -> Result<usize, RagError> {
        self.import_rows(rows.iter().map(|(t, a, good)| (t, a.as_str(), SOURCE_ORACLE, Some(*good))), now_ms)
    }

    /// One transaction of (trigger, answer, advice source, horizon label) rows.
    fn import_rows<'r>(
        &mut self,
        rows: impl Iterator<Item = (&'r Trigger, &'r str, u8, Option<bool>)>,
        now_ms: i64,
    ) -> Result<usize, RagError> {
        let tx = self.conn.transaction()?;
        let mut ids = Vec::new();
        {
            let mut sit = tx.prepare(
                "INSERT INTO situations (created_ms, boot_id, trigger_id, situation, policy, state, features, summary)
                 VALUES (?1, 0, ?2, ?3, ?4, ?5, ?6, ?7)",
            )?;
            let mut adv = tx.prepare(
                "INSERT INTO advice (situation_id, advice_id, trigger_id, round, source, answer, created_ms)
                 VALUES (?1, ?2, ?2, 0, ?3, ?4, ?5)",
            )?;
            let mut hz = tx.prepare(
                "INSERT INTO horizons (advice_row, good, score, end_kind, progress_mm, min_distance_mm, created_ms)
                 VALUES (?1, ?2, 0, 0, 0, 0, ?3)",
            )?;
            for (t, answer, source, label) in rows {
                let f = features(t);
                sit.execute(params![
                    now_ms,
                    t.id,
                    t.situation() as u8,
                    t.policy as u8,
                    t.state,
                    features_blob(&f),
                    summary(t)
                ])?;
                let id = tx.last_insert_rowid();
                adv.execute(params![id, t.id, source, answer, now_ms])?;
                if let Some(good) = label {
                    hz.execute(params![tx.last_insert_rowid(), good, now_ms])?;
                }
                ids.push((id, key(t.situation(), t.policy), f));
            }
        }
        tx.commit()?;
        self.rows += ids.len() as u64;
        if self.opts.index {
            for (id, k, f) in &ids {
                self.index.entry(*k).or_default().push((*id, *f));
            }
        }
        self.enforce_retention()?;
        Ok(ids.len())
    }

    fn enforce_retention(&mut self) -> Result<(), RagError> {
        let max = self.opts.max_situations;
        if self.rows <= max + max / 100 {
            return Ok(());
        }
        let max_id: i64 = self.conn.query_row("SELECT max(id) FROM situations", [], |r| r.get(0))?;
        let cutoff: i64 = self.conn.query_row(
            "SELECT id FROM situations WHERE id <= ?1 ORDER BY id DESC LIMIT 1 OFFSET ?2",
            params![max_id, max as i64],
            |r| r.get(0),
        )?;
        self.conn.execute("DELETE FROM situations WHERE id <= ?1", params![cutoff])?;
        self.rows = self.count("situations")?;
        for v in self.index.values_mut() {
            v.retain(|(id, _)| *id > cutoff);
        }
        Ok(())
    }

    /// Records an advice under the latest situation of its trigger id; returns its
    /// row id. `answer` is the text the model (or fallback) produced.
    pub fn insert_advice(&mut self, a: &Advice, answer: &str, now_ms: i64) -> Result<i64, RagError> {
        let situation_id = situation_of(&self.conn, a.trigger_id, now_ms)?;
        self.conn.execute(
            "INSERT INTO advice (situation_id, advice_id, trigger_id, round, source, answer, created_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![situation_id, a.advice_id, a.trigger_id, a.round, a.source as u8, answer, now_ms],
        )?;
        Ok(self.conn.last_insert_rowid())
    }

    /// The latest advice row of `advice_id` and its situation. An advice stored
    /// before its trigger's situation (the evaluator writes each advice as it
    /// arrives, possibly before the prompt builder has written the situation)
    /// is linked to it here, so it is retrieved like any other.
    fn advice_row(&mut self, advice_id: u32) -> Result<Option<(i64, Option<i64>)>, RagError> {
        let row: Option<(i64, Option<i64>, u32, i64)> = self
            .conn
            .query_row(
                "SELECT id, situation_id, trigger_id, created_ms FROM advice WHERE advice_id = ?1
                 ORDER BY id DESC LIMIT 1",
                params![advice_id],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
            )
            .optional()?;
        let Some((id, situation_id, trigger_id, advice_ms)) = row else { return Ok(None) };
        if situation_id.is_some() {
            return Ok(Some((id, situation_id)));
        }
        let situation_id = situation_of(&self.conn, trigger_id, advice_ms)?;
        if let Some(sid) = situation_id {
            self.conn.execute("UPDATE advice SET situation_id = ?1 WHERE id = ?2", params![sid, id])?;
        }
        Ok(Some((id, situation_id)))
    }

    /// Records the outcome of an advice (by advice id, its latest row); returns
    /// whether it was effective (`reward_after > reward_before` and not refused),
    /// or `None` when the advice is unknown.
    pub fn insert_outcome(&mut self, o: &Outcome, now_ms: i64) -> Result<Option<bool>, RagError> {
        let Some((advice_row, situation_id)) = self.advice_row(o.advice_id)? else { return Ok(None) };
        let effective = o.reward_after > o.reward_before && !o.refused;
        let tx = self.conn.transaction()?;
        tx.execute(
            "INSERT OR REPLACE INTO outcomes (advice_row, reward_before, reward_after, refused, effective, created_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![advice_row, o.reward_before, o.reward_after, o.refused, effective, now_ms],
        )?;
        if let Some(sid) = situation_id {
            tx.execute("UPDATE deadlocks SET resolved = ?1 WHERE situation_id = ?2", params![effective, sid])?;
        }
        tx.commit()?;
        Ok(Some(effective))
    }

    /// Records the horizon label of an advice (by advice id, its latest row);
    /// returns `false` when the advice is unknown. A label also resolves (or
    /// not) the deadlock episode of its situation.
    pub fn insert_horizon(&mut self, h: &Horizon, good: bool, now_ms: i64) -> Result<bool, RagError> {
        let Some((advice_row, situation_id)) = self.advice_row(h.advice_id)? else { return Ok(false) };
        let tx = self.conn.transaction()?;
        tx.execute(
            "INSERT OR REPLACE INTO horizons (advice_row, good, score, end_kind, progress_mm, min_distance_mm, created_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                advice_row,
                good,
                f64::from(hybridnav_firmware::horizon::score(h)),
                h.end as u8,
                h.progress_mm,
                h.min_distance_mm,
                now_ms
            ],
        )?;
        if let Some(sid) = situation_id {
            tx.execute("UPDATE deadlocks SET resolved = ?1 WHERE situation_id = ?2", params![good, sid])?;
        }
        tx.commit()?;
        Ok(true)
    }

    /// The `k` past situations nearest to `t` (same situation and policy) that
    /// got an answer: verified good ones first, then unmeasured, then failures
    /// (see the crate docs).
    pub fn retrieve(&self, t: &Trigger, k: usize) -> Result<Vec<Retrieved>, RagError> {
        if k == 0 {
            return Ok(Vec::new());
        }
        let q = features(t);
        let Some(rows) = self.index.get(&key(t.situation(), t.policy)) else { return Ok(Vec::new()) };
        // Keep the 4k nearest (k is small: a sorted insert beats sorting all rows).
        let want = 4 * k;
        let mut best: Vec<(f32, i64)> = Vec::with_capacity(want + 1);
        for (id, f) in rows {
            let d = distance2(&q, f);
            if best.len() == want && d >= best[want - 1].0 {
                continue;
            }
            let at = best.partition_point(|(bd, bid)| (*bd, -*bid) < (d, -*id));
            best.insert(at, (d, *id));
            best.truncate(want);
        }
        // Per situation, the advice that was measured (a horizon first, then an
        // outcome), the latest otherwise.
        let mut stmt = self.conn.prepare_cached(
            "SELECT s.summary, a.answer, a.source, coalesce(h.good, o.effective)
             FROM advice a JOIN situations s ON s.id = a.situation_id
             LEFT JOIN horizons h ON h.advice_row = a.id
             LEFT JOIN outcomes o ON o.advice_row = a.id
             WHERE a.situation_id = ?1 ORDER BY (h.good IS NULL), (o.effective IS NULL), a.id DESC LIMIT 1",
        )?;
        let (mut good, mut unknown, mut bad) = (Vec::new(), Vec::new(), Vec::new());
        for (d, id) in best {
            let row: Option<(String, String, u8, Option<bool>)> =
                stmt.query_row(params![id], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))).optional()?;
            if let Some((summary, answer, source, effective)) = row {
                let source = match source {
                    0 => "llm",
                    2 => "correction",
                    3 => "rules",
                    SOURCE_ORACLE => "oracle",
                    _ => "fallback",
                }
                .to_string();
                let r = Retrieved { situation_id: id, distance: d, summary, answer, source, effective };
                match effective {
                    Some(true) => good.push(r),
                    None => unknown.push(r),
                    Some(false) => bad.push(r),
                }
            }
            if good.len() >= k {
                break;
            }
        }
        good.extend(unknown);
        good.extend(bad);
        good.truncate(k);
        Ok(good)
    }

    /// Deadlock episodes recorded and how many an advice resolved.
    pub fn deadlock_stats(&self) -> Result<(u64, u64), RagError> {
        let (n, r): (i64, i64) =
            self.conn.query_row("SELECT count(*), coalesce(sum(resolved = 1), 0) FROM deadlocks", [], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })?;
        Ok((n as u64, r as u64))
    }
}

#[cfg(test)]
mod tests;
