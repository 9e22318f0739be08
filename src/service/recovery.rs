//! What a start makes good after a crash or a full disk, before the station takes any
//! input: recordings cut short (`*.partial`) are deleted; a recording whose pass the
//! store does not hold (written, then the commit failed) gives its result back to the
//! store; a pass whose recording was never put in place forgets it, one whose file is in
//! place names it; every stored result not yet published goes out; and the pass numbers
//! continue past every id the store, the reservations or the recordings have used.

use std::path::Path;
use std::sync::Arc;

use super::error::ServiceError;
use super::shared::Shared;
use super::weigh::{publish, row};
use crate::io::recording::{read_result, read_wheel_forces};
use crate::io::store::Store;
use crate::station::result::{recording_file, PassResult};

/// Pass numbers reserved at a time: a restart continues past them.
pub(super) const RESERVE: u64 = 100;

/// What recovery did, for the log.
#[derive(Debug, Default)]
struct Recovered {
    partial_deleted: usize,
    adopted: usize,
    recordings_forgotten: usize,
    republished: usize,
}

/// Makes good what an earlier run left; returns the next pass number (already reserved
/// up to `RESERVE` past it).
pub(super) async fn recover(shared: &Arc<Shared>) -> Result<u64, ServiceError> {
    let dir = shared.recordings.clone();
    let station = shared.config.station.id.clone();
    let (mut done, highest) = shared
        .with_store(move |s| Ok(files(s, &dir, &station)))
        .await?;
    let unpublished = shared.with_store(|s| s.unpublished()).await?;
    for (id, json) in unpublished {
        match serde_json::from_str::<PassResult>(&json) {
            Ok(r) => {
                publish(shared, &r).await;
                done.republished += 1;
            }
            Err(e) => tracing::error!(pass_id = %id, "stored result unreadable: {e}"),
        }
    }
    let station = shared.config.station.id.clone();
    let next = shared
        .with_store(move |s| {
            let next = s.next_pass_number(&station)?.max(highest + 1);
            s.reserve_pass_numbers(&station, next + RESERVE)?;
            Ok(next)
        })
        .await?;
    if done.partial_deleted + done.adopted + done.recordings_forgotten + done.republished > 0 {
        tracing::warn!(?done, next_pass = next, "recovered from an earlier run");
    }
    Ok(next)
}

/// The recordings directory against the store: partial files deleted, orphans
/// adopted, pending recordings settled. Returns the highest pass number of a file.
fn files(store: &mut Store, dir: &Path, station: &str) -> (Recovered, u64) {
    let mut done = Recovered::default();
    let mut highest = 0;
    let prefix = format!("{station}-");
    let entries = std::fs::read_dir(dir).into_iter().flatten().flatten();
    for e in entries {
        let path = e.path();
        let name = e.file_name().to_string_lossy().to_string();
        if name.ends_with(".partial") {
            match std::fs::remove_file(&path) {
                Ok(()) => done.partial_deleted += 1,
                Err(err) => tracing::warn!(file = %path.display(), "cannot delete: {err}"),
            }
            continue;
        }
        let Some(id) = name.strip_suffix(".mcap") else {
            continue;
        };
        if let Some(n) = id.strip_prefix(&prefix).and_then(|n| n.parse::<u64>().ok()) {
            highest = highest.max(n);
        }
        if store.has_pass(id).unwrap_or(true) {
            continue;
        }
        match adopt(store, &path, id) {
            Ok(()) => done.adopted += 1,
            Err(why) => tracing::warn!(file = %path.display(), "recording not adopted: {why}"),
        }
    }
    let pending = store.pending_recordings().unwrap_or_default();
    for (id, file) in pending {
        let settled = if dir.join(&file).is_file() {
            store.recording_written(&id, &file)
        } else {
            done.recordings_forgotten += 1;
            store.set_recording(&id, None)
        };
        if let Err(e) = settled {
            tracing::error!(pass_id = %id, "cannot settle its recording: {e}");
        }
    }
    (done, highest)
}

/// Stores the result a recording holds, for a pass the store lacks.
fn adopt(store: &mut Store, path: &Path, id: &str) -> Result<(), String> {
    let result: PassResult = read_result(path)
        .map_err(|e| e.to_string())?
        .ok_or("it holds no result")?;
    if result.pass_id != id {
        return Err(format!("it holds the result of pass {}", result.pass_id));
    }
    let mut row = row(&result);
    row.wheel_forces = read_wheel_forces(path).map_err(|e| e.to_string())?;
    store.insert_pass(&row).map_err(|e| e.to_string())?;
    store
        .recording_written(id, &recording_file(id))
        .map_err(|e| e.to_string())
}
