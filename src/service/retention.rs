//! Retention of the pass recordings (the `[data]` section's limits): the sweep that
//! deletes the oldest recordings, hourly and after each new one.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use tokio::sync::watch;

use super::shared::stopped;
use super::shared::Shared;
use crate::station::events::Event;

/// The retention sweep, hourly (and after each recording).
pub(super) async fn run(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let mut tick = tokio::time::interval(Duration::from_secs(3600));
    loop {
        tokio::select! {
            _ = tick.tick() => expire(&shared).await,
            _ = stopped(&mut stop) => return,
        }
    }
}

/// Deletes recordings older than `data.retention_days` and, beyond
/// `data.max_recording_bytes`, the oldest; the store forgets them.
pub(super) async fn expire(shared: &Arc<Shared>) {
    let dir = shared.recordings.clone();
    let (days, max_bytes) = (
        shared.config.data.retention_days,
        shared.config.data.max_recording_bytes,
    );
    let deleted = tokio::task::spawn_blocking(move || expired_recordings(&dir, days, max_bytes))
        .await
        .unwrap_or_default();
    if deleted.is_empty() {
        return;
    }
    let bytes = deleted.iter().map(|(_, b)| b).sum();
    Event::RecordingsExpired {
        files: deleted.len(),
        bytes,
    }
    .emit(&shared.metrics);
    let ids: Vec<String> = deleted.into_iter().map(|(id, _)| id).collect();
    let _ = shared
        .with_store(move |s| {
            for id in &ids {
                s.set_recording(id, None)?;
                s.expire_wheel_forces(id)?;
            }
            Ok(())
        })
        .await;
}

/// Applies the retention rule to `dir`; returns the pass ids and sizes deleted.
pub fn expired_recordings(dir: &Path, days: f64, max_bytes: u64) -> Vec<(String, u64)> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<(SystemTime, u64, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
        .filter_map(|e| {
            let md = e.metadata().ok()?;
            // A recording's plot counts with it.
            let plot = std::fs::metadata(e.path().with_extension("svg")).map_or(0, |m| m.len());
            Some((md.modified().ok()?, md.len() + plot, e.path()))
        })
        .collect();
    files.sort();
    let now = SystemTime::now();
    let mut total: u64 = files.iter().map(|f| f.1).sum();
    let mut out = Vec::new();
    for (modified, len, path) in files {
        let age_days = now
            .duration_since(modified)
            .map_or(0.0, |d| d.as_secs_f64() / 86_400.0);
        let too_old = days > 0.0 && age_days > days;
        let too_big = max_bytes > 0 && total > max_bytes;
        if !(too_old || too_big) {
            continue;
        }
        if std::fs::remove_file(&path).is_ok() {
            // Its plot goes with it (it may never have been drawn).
            let _ = std::fs::remove_file(path.with_extension("svg"));
            total -= len;
            let id = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            out.push((id, len));
        }
    }
    out
}
