//! The state the service's tasks and HTTP handlers share: the configuration, the store,
//! the metrics, each channel's status, the tracked gain drift, the outputs' health; and
//! the station clock.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::watch;
use zenoh::Session;

use super::bus::Keys;
use super::config::StationConfig;
use super::error::ServiceError;
use crate::estimate::basis::BasisBank;
use crate::io::store::{Store, StoreError};
use crate::pass::Side;
use crate::station::drift::Sensitivities;
use crate::station::events::Metrics;
use crate::station::result::{BasisStatus, ChannelStatus, StatusMessage, ZenohStatus};

/// File name of the store under the data directory.
pub const STORE_FILE: &str = "railwim.sqlite";
/// Directory of the pass recordings under the data directory.
pub const RECORDINGS_DIR: &str = "recordings";

/// A channel with nothing newer than this is silent, s.
const SILENT_S: f64 = 2.0;

/// One strain channel the station subscribes to.
pub(super) struct ChannelInfo {
    pub key: String,
    pub point: String,
    pub side: Side,
}

/// Whether the station's outputs work: the last failure of each (`store`, `recording`,
/// `publish`), cleared when it next succeeds, and the results waiting for the store.
#[derive(Debug, Clone, Default)]
pub struct Outputs {
    pub failing: BTreeMap<&'static str, String>,
    pub waiting_results: usize,
}

impl Outputs {
    /// Every problem, in words; empty when all is well.
    pub fn problems(&self) -> Vec<String> {
        let mut out: Vec<String> = self
            .failing
            .iter()
            .map(|(what, e)| format!("{what} failing: {e}"))
            .collect();
        if self.waiting_results > 0 {
            out.push(format!(
                "{} result(s) waiting for the store, not yet published",
                self.waiting_results
            ));
        }
        out
    }
}

/// State the tasks and the HTTP handlers share.
pub struct Shared {
    pub config: StationConfig,
    pub keys: Keys,
    pub metrics: Metrics,
    pub store: Mutex<Store>,
    pub recordings: PathBuf,
    pub started: Instant,
    pub session: Session,
    pub basis: BasisStatus,
    pub demo: bool,
    pub(super) channels: Vec<ChannelInfo>,
    pub(super) channel_status: Mutex<Vec<ChannelStatus>>,
    pub(super) open_passes: Mutex<usize>,
    /// Each channel's sensitivity followed on reference vehicles (1 when never seen).
    pub drift: Mutex<Sensitivities>,
    pub outputs: Mutex<Outputs>,
}

impl Shared {
    /// Opens the store and the recordings directory under `data_dir` and the state
    /// around them: the tracked drift as stored, each channel's status as never seen;
    /// events are counted in `metrics`.
    pub(super) fn open(
        config: StationConfig,
        data_dir: &Path,
        bank: &BasisBank,
        bank_source: &str,
        session: Session,
        demo: bool,
        metrics: Metrics,
    ) -> Result<Shared, ServiceError> {
        let started = Instant::now();
        let recordings = data_dir.join(RECORDINGS_DIR);
        std::fs::create_dir_all(&recordings).map_err(|source| ServiceError::DataDir {
            path: recordings.display().to_string(),
            source,
        })?;
        let store = Store::open(&data_dir.join(STORE_FILE))?;
        let mut tracked = Sensitivities::new();
        for (point, side, s, _) in store.drift()? {
            let side = if side == "left" {
                Side::Left
            } else {
                Side::Right
            };
            tracked.insert((point, side), s);
        }
        let (lo, hi) = bank.speed_range();
        let basis = BasisStatus {
            hash: format!("{:016x}", bank.hash),
            speed_min_mps: lo,
            speed_max_mps: hi,
            speeds: bank.speeds.len(),
            points: bank.points.len(),
            source: bank_source.to_string(),
        };
        let channels: Vec<ChannelInfo> = config
            .channels()
            .into_iter()
            .map(|(key, point, side)| ChannelInfo { key, point, side })
            .collect();
        let channel_status = channels
            .iter()
            .map(|c| ChannelStatus {
                key: c.key.clone(),
                point: c.point.clone(),
                side: c.side,
                last_sample_ns: None,
                last_received_ns: None,
                rate_hz: 0.0,
                health: "never".into(),
                samples_total: 0,
            })
            .collect();
        Ok(Shared {
            keys: Keys::new(&config.station.id),
            metrics,
            store: Mutex::new(store),
            recordings,
            started,
            session,
            basis,
            demo,
            channels,
            channel_status: Mutex::new(channel_status),
            open_passes: Mutex::new(0),
            drift: Mutex::new(tracked),
            outputs: Mutex::new(Outputs::default()),
            config,
        })
    }

    /// Output `what` worked (`Ok`) or failed (the error): kept for `/health`.
    pub(super) fn output(&self, what: &'static str, outcome: Result<(), String>) {
        let mut o = self.outputs.lock().unwrap_or_else(|e| e.into_inner());
        match outcome {
            Ok(()) => o.failing.remove(what),
            Err(e) => o.failing.insert(what, e),
        };
    }

    /// The outputs' health now.
    pub fn outputs(&self) -> Outputs {
        self.outputs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Runs `f` on the store on a blocking thread.
    pub async fn with_store<T: Send + 'static>(
        self: &Arc<Self>,
        f: impl FnOnce(&mut Store) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        let me = self.clone();
        tokio::task::spawn_blocking(move || {
            let mut store = me.store.lock().unwrap_or_else(|e| e.into_inner());
            f(&mut store)
        })
        .await
        .unwrap_or_else(|e| Err(StoreError::Task(e.to_string())))
    }

    /// The station status now.
    pub async fn status(self: &Arc<Self>) -> StatusMessage {
        let info = self.session.info();
        let zid = info.zid().await.to_string();
        let peers = info.peers_zid().await.map(|z| z.to_string()).collect();
        let routers = info.routers_zid().await.map(|z| z.to_string()).collect();
        let (passes_total, alarms_total) = self.with_store(|s| s.counts()).await.unwrap_or((0, 0));
        let z = &self.config.zenoh;
        StatusMessage {
            station: self.config.station.id.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            time_ns: now_ns(),
            zenoh: ZenohStatus {
                zid,
                mode: z.mode.clone(),
                listen: z.listen.clone(),
                connect: z.connect.clone(),
                peers,
                routers,
            },
            channels: {
                let now = now_ns();
                let mut list = self
                    .channel_status
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .clone();
                for c in &mut list {
                    c.health = match c.last_received_ns {
                        None => "never".into(),
                        Some(t) if (now as f64 - t as f64) * 1e-9 > SILENT_S => "silent".into(),
                        Some(_) => "ok".into(),
                    };
                }
                list
            },
            basis: self.basis.clone(),
            passes_total,
            alarms_total,
            open_passes: *self.open_passes.lock().unwrap_or_else(|e| e.into_inner()),
            demo: self.demo,
        }
    }
}

/// Station clock, ns since the Unix epoch.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Resolves once the stop flag is set (or its sender is gone).
pub(super) async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}
