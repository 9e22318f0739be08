//! The station's durable result store: an embedded SQLite database in WAL mode with
//! numbered migrations, holding every pass, its axles and wheels, and its alarms.
//!
//! A pass is written in one transaction with `synchronous = FULL`, so a result the
//! station has published (it publishes only after the commit) survives a crash or a
//! power cut. The store is also the station's outbox: a row is marked published once
//! it went out, so a crash between the commit and the publication is made good at the
//! next start; a recording is named in the row only once its file is in place (until
//! then the row holds it as pending); and the pass numbers handed out are reserved
//! here, so that an id is never used twice. The full result is kept as JSON beside the columns the queries use, so
//! that `GET /passes/{id}` returns exactly what was published. The store knows a pass
//! by its row ([`PassRow`]: the columns, the axles' loads, the alarms and the result's
//! JSON); the service makes the row from its result.

use std::path::Path;

use rusqlite::{params, Connection, OptionalExtension};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::estimate::AxleEstimate;
use crate::pass::{Direction, Side};

#[derive(Debug, Error)]
pub enum StoreError {
    #[error("store {path}: {source}")]
    Open {
        path: String,
        source: rusqlite::Error,
    },
    #[error("store {path}: schema version {found} is newer than this railwim knows ({known})")]
    TooNew {
        path: String,
        found: i64,
        known: i64,
    },
    #[error("store: {0}")]
    Sql(#[from] rusqlite::Error),
    #[error("store: the task using it failed: {0}")]
    Task(String),
    #[error("store: stored result of pass {pass_id} is not valid JSON: {source}")]
    Corrupt {
        pass_id: String,
        source: serde_json::Error,
    },
}

/// The migrations, in order; the database's `user_version` counts those applied.
const MIGRATIONS: &[&str] = &[
    // 1: passes, axles, alarms.
    "CREATE TABLE passes (
        seq INTEGER PRIMARY KEY,
        id TEXT NOT NULL UNIQUE,
        station TEXT NOT NULL,
        train_id TEXT,
        status TEXT NOT NULL,
        trigger TEXT NOT NULL,
        time_ns INTEGER NOT NULL,
        closed_ns INTEGER NOT NULL,
        speed_mps REAL,
        axle_count INTEGER,
        train_mass_t REAL,
        alarm_count INTEGER NOT NULL,
        recording TEXT,
        result TEXT NOT NULL
    );
    CREATE INDEX passes_time ON passes(time_ns);
    CREATE TABLE axles (
        pass_seq INTEGER NOT NULL REFERENCES passes(seq) ON DELETE CASCADE,
        axle INTEGER NOT NULL,
        vehicle INTEGER,
        bogie INTEGER,
        speed_mps REAL NOT NULL,
        wheel_load_n REAL NOT NULL,
        wheel_load_u_n REAL NOT NULL,
        axle_mass_t REAL NOT NULL,
        left_n REAL NOT NULL,
        right_n REAL NOT NULL,
        PRIMARY KEY (pass_seq, axle)
    );
    CREATE TABLE alarms (
        id INTEGER PRIMARY KEY,
        pass_seq INTEGER NOT NULL REFERENCES passes(seq) ON DELETE CASCADE,
        time_ns INTEGER NOT NULL,
        kind TEXT NOT NULL,
        alarm TEXT NOT NULL
    );
    CREATE INDEX alarms_time ON alarms(time_ns);",
    // 2: the channels' sensitivities followed on reference vehicles.
    "CREATE TABLE drift (
        point TEXT NOT NULL,
        side TEXT NOT NULL,
        sensitivity REAL NOT NULL,
        observations INTEGER NOT NULL,
        updated_ns INTEGER NOT NULL,
        PRIMARY KEY (point, side)
    );",
    // 3: the outbox (published), recordings not yet in place, reserved pass numbers.
    "ALTER TABLE passes ADD COLUMN published INTEGER NOT NULL DEFAULT 1;
    ALTER TABLE passes ADD COLUMN pending_recording TEXT;
    CREATE INDEX passes_unfinished ON passes(seq)
        WHERE published = 0 OR pending_recording IS NOT NULL;
    CREATE TABLE pass_numbers (
        station TEXT PRIMARY KEY,
        reserved INTEGER NOT NULL
    );",
    // 4: the direction of travel ('up' or 'down'; NULL without an axle message).
    "ALTER TABLE passes ADD COLUMN direction TEXT;",
    // 5: every wheel's force history at a wheel-condition site (JSON, served on request).
    "CREATE TABLE wheel_forces (
        pass_seq INTEGER PRIMARY KEY REFERENCES passes(seq) ON DELETE CASCADE,
        forces TEXT NOT NULL
    );",
];

/// One line of `GET /passes`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PassSummary {
    pub pass_id: String,
    pub train_id: Option<String>,
    /// From the axle message, when one came.
    #[serde(default)]
    pub direction: Option<Direction>,
    pub status: String,
    pub trigger: String,
    /// First axle at the detector (or the window start), ns since the Unix epoch.
    pub time_ns: u64,
    pub closed_ns: u64,
    pub speed_mps: Option<f64>,
    pub axle_count: Option<usize>,
    pub train_mass_t: Option<f64>,
    pub alarm_count: usize,
    pub recording: Option<String>,
}

/// A pass as the store keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct PassRow {
    /// The columns of `GET /passes`.
    pub summary: PassSummary,
    pub station: String,
    /// Every axle's loads, when the pass was weighed.
    pub axles: Vec<AxleEstimate>,
    /// Each alarm as (kind, JSON).
    pub alarms: Vec<(String, String)>,
    /// The full result as JSON, with a `recording` field the store keeps in step with
    /// the summary's.
    pub result: String,
    /// Every wheel's force history as JSON, at a wheel-condition site.
    pub wheel_forces: Option<String>,
}

/// A stored alarm, as raised on a pass.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredAlarm<A> {
    pub pass_id: String,
    pub train_id: Option<String>,
    pub time_ns: u64,
    pub alarm: A,
}

/// The result store.
pub struct Store {
    conn: Connection,
}

impl Store {
    /// Opens (creating if needed) the database at `path` and migrates it.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        let shown = path.display().to_string();
        let open_err = |source| StoreError::Open {
            path: shown.clone(),
            source,
        };
        let conn = Connection::open(path).map_err(open_err)?;
        conn.pragma_update(None, "journal_mode", "WAL")
            .map_err(open_err)?;
        conn.pragma_update(None, "synchronous", "FULL")
            .map_err(open_err)?;
        conn.pragma_update(None, "foreign_keys", true)
            .map_err(open_err)?;
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(open_err)?;
        let version: i64 = conn
            .pragma_query_value(None, "user_version", |r| r.get(0))
            .map_err(open_err)?;
        let known = MIGRATIONS.len() as i64;
        if version > known {
            return Err(StoreError::TooNew {
                path: shown,
                found: version,
                known,
            });
        }
        for (k, sql) in MIGRATIONS.iter().enumerate().skip(version as usize) {
            let tx = conn.unchecked_transaction().map_err(open_err)?;
            tx.execute_batch(sql).map_err(open_err)?;
            tx.pragma_update(None, "user_version", (k + 1) as i64)
                .map_err(open_err)?;
            tx.commit().map_err(open_err)?;
        }
        Ok(Store { conn })
    }

    /// The number the next pass id takes: past the highest stored and past every number
    /// reserved.
    pub fn next_pass_number(&self, station: &str) -> Result<u64, StoreError> {
        let reserved: Option<i64> = self
            .conn
            .query_row(
                "SELECT reserved FROM pass_numbers WHERE station = ?1",
                [station],
                |r| r.get(0),
            )
            .optional()?;
        Ok(self
            .stored_pass_number(station)?
            .max(reserved.map_or(1, |n| n as u64)))
    }

    /// Reserves the pass numbers below `upto`: the next start continues from there.
    pub fn reserve_pass_numbers(&self, station: &str, upto: u64) -> Result<(), StoreError> {
        self.conn.execute(
            "INSERT INTO pass_numbers (station, reserved) VALUES (?1, ?2)
             ON CONFLICT(station) DO UPDATE SET reserved = max(reserved, ?2)",
            params![station, clamp_i64(upto)],
        )?;
        Ok(())
    }

    /// One past the highest pass number stored.
    fn stored_pass_number(&self, station: &str) -> Result<u64, StoreError> {
        let prefix = format!("{station}-");
        let mut stmt = self
            .conn
            .prepare("SELECT id FROM passes WHERE id LIKE ?1 || '%'")?;
        let ids = stmt.query_map([&prefix], |r| r.get::<_, String>(0))?;
        let mut next = 1;
        for id in ids {
            if let Some(n) = id?
                .strip_prefix(&prefix)
                .and_then(|n| n.parse::<u64>().ok())
            {
                next = next.max(n + 1);
            }
        }
        Ok(next)
    }

    /// Stores a pass with its axles and alarms, in one durable transaction, as not yet
    /// published and with its recording (`summary.recording`) pending until
    /// [`Store::recording_written`].
    pub fn insert_pass(&mut self, r: &PassRow) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        let p = &r.summary;
        tx.execute(
            "INSERT INTO passes (id, station, train_id, status, trigger, time_ns, closed_ns,
                speed_mps, axle_count, train_mass_t, alarm_count, pending_recording, result,
                published, direction)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, 0, ?14)",
            params![
                p.pass_id,
                r.station,
                p.train_id,
                p.status,
                p.trigger,
                clamp_i64(p.time_ns),
                clamp_i64(p.closed_ns),
                p.speed_mps,
                p.axle_count.map(|n| n as i64),
                p.train_mass_t,
                r.alarms.len() as i64,
                p.recording,
                r.result,
                p.direction.map(Direction::as_str),
            ],
        )?;
        let seq = tx.last_insert_rowid();
        {
            let mut stmt = tx.prepare(
                "INSERT INTO axles (pass_seq, axle, vehicle, bogie, speed_mps, wheel_load_n,
                    wheel_load_u_n, axle_mass_t, left_n, right_n)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
            )?;
            for a in &r.axles {
                stmt.execute(params![
                    seq,
                    a.axle as i64,
                    a.vehicle.map(|v| v as i64),
                    a.bogie.map(|v| v as i64),
                    a.speed_mps,
                    a.wheel_load_n,
                    a.wheel_load_u_n,
                    a.axle_mass_t,
                    a.left_n,
                    a.right_n,
                ])?;
            }
        }
        {
            let mut stmt = tx.prepare(
                "INSERT INTO alarms (pass_seq, time_ns, kind, alarm) VALUES (?1, ?2, ?3, ?4)",
            )?;
            for (kind, json) in &r.alarms {
                stmt.execute(params![seq, clamp_i64(p.closed_ns), kind, json])?;
            }
        }
        if let Some(forces) = &r.wheel_forces {
            tx.execute(
                "INSERT INTO wheel_forces (pass_seq, forces) VALUES (?1, ?2)",
                params![seq, forces],
            )?;
        }
        tx.commit()?;
        Ok(())
    }

    /// Forgets pass `pass_id`'s force histories (expired with its recording; the
    /// indicators stay in the result).
    pub fn expire_wheel_forces(&self, pass_id: &str) -> Result<(), StoreError> {
        self.conn.execute(
            "DELETE FROM wheel_forces WHERE pass_seq = (SELECT seq FROM passes WHERE id = ?1)",
            [pass_id],
        )?;
        Ok(())
    }

    /// Every wheel's force history of pass `pass_id` as stored (JSON), if it has them.
    pub fn wheel_forces(&self, pass_id: &str) -> Result<Option<String>, StoreError> {
        Ok(self
            .conn
            .query_row(
                "SELECT w.forces FROM wheel_forces w JOIN passes p ON p.seq = w.pass_seq
                 WHERE p.id = ?1",
                [pass_id],
                |r| r.get(0),
            )
            .optional()?)
    }

    /// Whether pass `pass_id` is stored.
    pub fn has_pass(&self, pass_id: &str) -> Result<bool, StoreError> {
        Ok(self
            .conn
            .query_row("SELECT 1 FROM passes WHERE id = ?1", [pass_id], |_| Ok(()))
            .optional()?
            .is_some())
    }

    /// Marks a pass as published.
    pub fn mark_published(&self, pass_id: &str) -> Result<(), StoreError> {
        self.conn
            .execute("UPDATE passes SET published = 1 WHERE id = ?1", [pass_id])?;
        Ok(())
    }

    /// The passes stored but not yet published, oldest first: (id, result JSON).
    pub fn unpublished(&self) -> Result<Vec<(String, String)>, StoreError> {
        let mut stmt = self
            .conn
            .prepare("SELECT id, result FROM passes WHERE published = 0 ORDER BY seq")?;
        let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// The recordings stored passes wait for: (id, file).
    pub fn pending_recordings(&self) -> Result<Vec<(String, String)>, StoreError> {
        let mut stmt = self.conn.prepare(
            "SELECT id, pending_recording FROM passes
             WHERE pending_recording IS NOT NULL ORDER BY seq",
        )?;
        let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// The recording of a pass is in place: the row now names it.
    pub fn recording_written(&self, pass_id: &str, file: &str) -> Result<(), StoreError> {
        self.conn.execute(
            "UPDATE passes SET recording = ?2, pending_recording = NULL WHERE id = ?1",
            params![pass_id, file],
        )?;
        Ok(())
    }

    /// Records (or, with `None`, forgets) the recording file of a pass.
    pub fn set_recording(&self, pass_id: &str, file: Option<&str>) -> Result<(), StoreError> {
        let current: Option<String> = self
            .conn
            .query_row("SELECT result FROM passes WHERE id = ?1", [pass_id], |r| {
                r.get(0)
            })
            .optional()?;
        let Some(current) = current else {
            return Ok(());
        };
        let mut result: serde_json::Value =
            serde_json::from_str(&current).map_err(|source| StoreError::Corrupt {
                pass_id: pass_id.into(),
                source,
            })?;
        if let Some(fields) = result.as_object_mut() {
            fields.insert("recording".into(), file.into());
        }
        self.conn.execute(
            "UPDATE passes SET recording = ?2, pending_recording = NULL, result = ?3
             WHERE id = ?1",
            params![
                pass_id,
                file,
                serde_json::to_string(&result).expect("a pass result serialises")
            ],
        )?;
        Ok(())
    }

    /// The full result of a pass.
    pub fn pass<R: DeserializeOwned>(&self, pass_id: &str) -> Result<Option<R>, StoreError> {
        let json: Option<String> = self
            .conn
            .query_row("SELECT result FROM passes WHERE id = ?1", [pass_id], |r| {
                r.get(0)
            })
            .optional()?;
        json.map(|j| {
            serde_json::from_str(&j).map_err(|source| StoreError::Corrupt {
                pass_id: pass_id.into(),
                source,
            })
        })
        .transpose()
    }

    /// Passes with `since_ns ≤ time < until_ns`, newest first, at most `limit`.
    pub fn passes(
        &self,
        since_ns: Option<u64>,
        until_ns: Option<u64>,
        limit: usize,
    ) -> Result<Vec<PassSummary>, StoreError> {
        let mut stmt = self.conn.prepare(
            "SELECT id, train_id, status, trigger, time_ns, closed_ns, speed_mps, axle_count,
                    train_mass_t, alarm_count, recording, direction
             FROM passes WHERE time_ns >= ?1 AND time_ns < ?2
             ORDER BY time_ns DESC, seq DESC LIMIT ?3",
        )?;
        let rows = stmt.query_map(
            params![
                since_ns.map_or(i64::MIN, clamp_i64),
                until_ns.map_or(i64::MAX, clamp_i64),
                limit.min(i64::MAX as usize) as i64
            ],
            |r| {
                Ok(PassSummary {
                    pass_id: r.get(0)?,
                    train_id: r.get(1)?,
                    status: r.get(2)?,
                    trigger: r.get(3)?,
                    time_ns: r.get::<_, i64>(4)? as u64,
                    closed_ns: r.get::<_, i64>(5)? as u64,
                    speed_mps: r.get(6)?,
                    axle_count: r.get::<_, Option<i64>>(7)?.map(|v| v as usize),
                    train_mass_t: r.get(8)?,
                    alarm_count: r.get::<_, i64>(9)? as usize,
                    recording: r.get(10)?,
                    direction: r
                        .get::<_, Option<String>>(11)?
                        .and_then(|d| Direction::parse(&d)),
                })
            },
        )?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Alarms raised at or after `since_ns`, newest first, at most `limit`.
    pub fn alarms<A: DeserializeOwned>(
        &self,
        since_ns: Option<u64>,
        limit: usize,
    ) -> Result<Vec<StoredAlarm<A>>, StoreError> {
        let mut stmt = self.conn.prepare(
            "SELECT p.id, p.train_id, a.time_ns, a.alarm FROM alarms a
             JOIN passes p ON p.seq = a.pass_seq
             WHERE a.time_ns >= ?1 ORDER BY a.time_ns DESC, a.id DESC LIMIT ?2",
        )?;
        let rows = stmt.query_map(
            params![
                since_ns.map_or(i64::MIN, clamp_i64),
                limit.min(i64::MAX as usize) as i64
            ],
            |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, Option<String>>(1)?,
                    r.get::<_, i64>(2)? as u64,
                    r.get::<_, String>(3)?,
                ))
            },
        )?;
        let mut out = Vec::new();
        for row in rows {
            let (pass_id, train_id, time_ns, json) = row?;
            let alarm = serde_json::from_str(&json).map_err(|source| StoreError::Corrupt {
                pass_id: pass_id.clone(),
                source,
            })?;
            out.push(StoredAlarm {
                pass_id,
                train_id,
                time_ns,
                alarm,
            });
        }
        Ok(out)
    }

    /// Numbers of stored passes and alarms.
    pub fn counts(&self) -> Result<(u64, u64), StoreError> {
        let passes: i64 = self
            .conn
            .query_row("SELECT COUNT(*) FROM passes", [], |r| r.get(0))?;
        let alarms: i64 = self
            .conn
            .query_row("SELECT COUNT(*) FROM alarms", [], |r| r.get(0))?;
        Ok((passes as u64, alarms as u64))
    }

    /// Every channel's tracked sensitivity: (point, side, sensitivity, observations).
    pub fn drift(&self) -> Result<Vec<(String, String, f64, u64)>, StoreError> {
        let mut stmt = self.conn.prepare(
            "SELECT point, side, sensitivity, observations FROM drift ORDER BY point, side",
        )?;
        let rows = stmt.query_map([], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get::<_, i64>(3)? as u64))
        })?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// Stores the channels' new sensitivities, (point, side, sensitivity), in one
    /// transaction, counting the observation.
    pub fn save_drift(
        &mut self,
        updates: &[(String, Side, f64)],
        time_ns: u64,
    ) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        for (point, side, sensitivity) in updates {
            tx.execute(
                "INSERT INTO drift (point, side, sensitivity, observations, updated_ns)
                 VALUES (?1, ?2, ?3, 1, ?4)
                 ON CONFLICT(point, side) DO UPDATE SET sensitivity = ?3,
                   observations = observations + 1, updated_ns = ?4",
                rusqlite::params![point, side.as_str(), sensitivity, clamp_i64(time_ns)],
            )?;
        }
        tx.commit()?;
        Ok(())
    }

    /// The recording files the store refers to, with their pass ids.
    pub fn recordings(&self) -> Result<Vec<(String, String)>, StoreError> {
        let mut stmt = self
            .conn
            .prepare("SELECT id, recording FROM passes WHERE recording IS NOT NULL")?;
        let rows = stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }
}

fn clamp_i64(v: u64) -> i64 {
    v.min(i64::MAX as u64) as i64
}
