//! The station service behind `railwim serve`: strain batches and axle messages in over
//! Zenoh, pass assembly, weighing, and the results out (Zenoh, the store, the pass
//! recordings, HTTP).
//!
//! The stages, each a task: the Zenoh callbacks queue raw samples without blocking
//! (a full queue is counted, never waited on); **ingest** decodes them into the pass
//! assembler and hands closed passes on; **weigh** checks channel health, estimates,
//! raises alarms, commits the result to the store, publishes it and writes the
//! recording; beside them the status publisher, the `wim/<station>/passes/**`
//! queryable, the HTTP server and the retention sweep. [`run`] takes already-bound
//! resources (the Zenoh session, the HTTP listener) so that tests run a station
//! in-process, and shuts down on its `shutdown` future: the subscribers go first, the
//! passes in progress are closed and weighed, every result is stored and published,
//! then the rest stops, all within `station.shutdown_timeout_s`.

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use thiserror::Error;
use tokio::sync::{mpsc, watch};
use zenoh::sample::Sample;
use zenoh::Session;

use super::config::StationConfig;
use super::drift::{self, DriftUpdate, Sensitivities};
use super::events::{Event, Metrics, RejectReason};
use super::health::channel_faults;
use super::passes::{AssembledPass, AssemblyError, PassAssembler, PassFlag};
use super::result::{
    AlarmMessage, BasisStatus, ChannelStatus, PassResult, PassStatus, StatusMessage, ZenohStatus,
};
use crate::estimate::basis::BasisBank;
use crate::estimate::estimate;
use crate::io::bus::{self, Keys, PayloadError};
use crate::io::recording::{write_pass_with_result, WriteOptions};
use crate::io::store::{Store, StoreError};
use crate::pass::Side;
use crate::station::alarms::Alarm;

#[derive(Debug, Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("data directory {path}: {source}")]
    DataDir {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Bus(#[from] bus::BusError),
    #[error("http: {0}")]
    Http(std::io::Error),
}

/// What a station runs on, bound and opened by the caller.
pub struct Resources {
    pub config: StationConfig,
    pub bank: Arc<BasisBank>,
    /// Where the bank came from (a path, or "built at start"), for the status.
    pub bank_source: String,
    pub session: Session,
    pub http: tokio::net::TcpListener,
    /// Store, recordings (`recordings/`) and bank live here.
    pub data_dir: PathBuf,
    /// Whether demo traffic runs on this station (for the status).
    pub demo: bool,
}

/// Input queue length, messages: at 18 channels × 10 batches/s, 90 s of traffic.
const INPUT_QUEUE: usize = 16_384;
/// Closed passes waiting to be weighed.
const WEIGH_QUEUE: usize = 256;
/// Ingest's housekeeping period: wait deadlines, channel status.
const TICK: Duration = Duration::from_millis(50);
/// A channel with nothing newer than this is silent, s.
const SILENT_S: f64 = 2.0;

/// File name of the store under the data directory.
pub const STORE_FILE: &str = "railwim.sqlite";
/// Directory of the pass recordings under the data directory.
pub const RECORDINGS_DIR: &str = "recordings";

enum Input {
    Strain { channel: usize, sample: Sample },
    Train(Sample),
}

struct ChannelInfo {
    key: String,
    point: String,
    side: Side,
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
    channels: Vec<ChannelInfo>,
    channel_status: Mutex<Vec<ChannelStatus>>,
    open_passes: Mutex<usize>,
    /// Each channel's sensitivity followed on reference vehicles (1 when never seen).
    pub drift: Mutex<Sensitivities>,
}

/// Station clock, ns since the Unix epoch.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Shared {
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
                    c.health = match c.last_sample_ns {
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

/// Runs the station until `shutdown` resolves.
pub async fn run(
    res: Resources,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServiceError> {
    let started = Instant::now();
    let config = res.config;
    let data_err = |path: &Path| {
        let path = path.display().to_string();
        move |source| ServiceError::DataDir { path, source }
    };
    let recordings = res.data_dir.join(RECORDINGS_DIR);
    std::fs::create_dir_all(&recordings).map_err(data_err(&recordings))?;
    let store = Store::open(&res.data_dir.join(STORE_FILE))?;
    let mut tracked = Sensitivities::new();
    for (point, side, s, _) in store.drift()? {
        let side = if side == "left" {
            Side::Left
        } else {
            Side::Right
        };
        tracked.insert((point, side), s);
    }
    let mut assembler = PassAssembler::new(&config, config.station.max_pass_s);
    assembler.set_next_number(store.next_pass_number(&config.station.id)?);
    let (lo, hi) = res.bank.speed_range();
    let basis = BasisStatus {
        hash: format!("{:016x}", res.bank.hash),
        speed_min_mps: lo,
        speed_max_mps: hi,
        speeds: res.bank.speeds.len(),
        points: res.bank.points.len(),
        source: res.bank_source.clone(),
    };
    let keys = Keys::new(&config.station.id);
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
            rate_hz: 0.0,
            health: "never".into(),
            samples_total: 0,
        })
        .collect();
    let shared = Arc::new(Shared {
        keys: keys.clone(),
        metrics: Metrics::new(),
        store: Mutex::new(store),
        recordings,
        started,
        session: res.session.clone(),
        basis,
        demo: res.demo,
        channels,
        channel_status: Mutex::new(channel_status),
        open_passes: Mutex::new(0),
        drift: Mutex::new(tracked),
        config,
    });
    let session = res.session;

    // Inputs: Zenoh callbacks that only queue.
    let (tx_in, rx_in) = mpsc::channel::<Input>(INPUT_QUEUE);
    let mut subscribers = Vec::new();
    for (ci, c) in shared.channels.iter().enumerate() {
        let tx = tx_in.clone();
        let sh = shared.clone();
        let sub = session
            .declare_subscriber(c.key.clone())
            .callback(move |sample| {
                if tx
                    .try_send(Input::Strain {
                        channel: ci,
                        sample,
                    })
                    .is_err()
                {
                    sh.metrics
                        .add("railwim_input_dropped_total", &[("input", "strain")], 1);
                }
            })
            .await
            .map_err(bus::BusError::zenoh)?;
        subscribers.push(sub);
    }
    {
        let tx = tx_in.clone();
        let sh = shared.clone();
        let sub = session
            .declare_subscriber(keys.train())
            .callback(move |sample| {
                if tx.try_send(Input::Train(sample)).is_err() {
                    sh.metrics
                        .add("railwim_input_dropped_total", &[("input", "train")], 1);
                }
            })
            .await
            .map_err(bus::BusError::zenoh)?;
        subscribers.push(sub);
    }
    drop(tx_in);

    let (stop_tx, stop_rx) = watch::channel(false);
    let (tx_closed, rx_closed) = mpsc::channel::<(AssembledPass, Instant)>(WEIGH_QUEUE);
    let ingest = tokio::spawn(ingest(shared.clone(), assembler, rx_in, tx_closed));
    let weigh = tokio::spawn(weigh(shared.clone(), res.bank.clone(), rx_closed));
    let status = tokio::spawn(publish_status(shared.clone(), stop_rx.clone()));
    let queryable = tokio::spawn(answer_queries(shared.clone(), stop_rx.clone()));
    let retention = tokio::spawn(sweep(shared.clone(), stop_rx.clone()));
    let http = {
        let app = crate::io::http::router(shared.clone());
        let mut stop = stop_rx.clone();
        let listener = res.http;
        tokio::spawn(async move {
            axum::serve(listener, app)
                .with_graceful_shutdown(async move { stopped(&mut stop).await })
                .await
        })
    };
    tracing::info!(
        station = %shared.config.station.id,
        zid = %session.zid(),
        "station running"
    );

    shutdown.await;
    tracing::info!("shutting down");
    let bound = Duration::from_secs_f64(shared.config.station.shutdown_timeout_s);
    let deadline = tokio::time::Instant::now() + bound;
    // Inputs first: without subscribers, the queue drains and ingest flushes.
    for s in subscribers {
        let _ = tokio::time::timeout_at(deadline, s.undeclare()).await;
    }
    if tokio::time::timeout_at(deadline, async {
        let _ = ingest.await;
        let _ = weigh.await;
    })
    .await
    .is_err()
    {
        tracing::error!("results still pending at the shutdown bound");
    }
    let _ = stop_tx.send(true);
    for t in [status, queryable, retention] {
        let _ = tokio::time::timeout_at(deadline, t).await;
    }
    match tokio::time::timeout_at(deadline, http).await {
        Ok(Ok(Ok(()))) | Err(_) => {}
        Ok(Ok(Err(e))) => return Err(ServiceError::Http(e)),
        Ok(Err(_)) => {}
    }
    let _ = tokio::time::timeout(Duration::from_secs(2), session.close()).await;
    tracing::info!("station stopped");
    Ok(())
}

/// Decodes inputs into the assembler and hands closed passes to `weigh`.
async fn ingest(
    shared: Arc<Shared>,
    mut asm: PassAssembler,
    mut rx: mpsc::Receiver<Input>,
    tx: mpsc::Sender<(AssembledPass, Instant)>,
) {
    let m = &shared.metrics;
    let station = shared.config.station.id.clone();
    // Times beyond this lead over the station clock are refused: a replay at full speed
    // runs at most one pass ahead; a clock glitch must not restart a channel's history.
    let max_ahead_ns = ((shared.config.station.max_pass_s + 60.0) * 1e9) as u64;
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let n = shared.channels.len();
    let mut window_start = Instant::now();
    let mut window_counts = vec![0u64; n];
    let mut rates = vec![0.0; n];
    loop {
        tokio::select! {
            msg = rx.recv() => match msg {
                Some(Input::Strain { channel, sample }) => {
                    let c = &shared.channels[channel];
                    let bytes = sample.payload().to_bytes();
                    match bus::decode_strain(sample.encoding(), &bytes, &station, &c.point, c.side) {
                        Err(e) => reject(m, &c.key, &e),
                        Ok(b) if b.start_ns > now_ns().saturating_add(max_ahead_ns) => {
                            Event::MessageRejected { key: &c.key, reason: RejectReason::Clock, detail: "start_ns is ahead of the station clock by more than station.max_pass_s + 60 s" }.emit(m);
                        }
                        Ok(b) => match asm.push_strain(&c.point, c.side, b.start_ns, b.sample_rate_hz, &b.samples) {
                            Err(e) => Event::MessageRejected { key: &c.key, reason: RejectReason::Mismatch, detail: &e.to_string() }.emit(m),
                            Ok(report) => {
                                use super::ingest::Verdict;
                                if report.non_finite > 0 {
                                    Event::NonFiniteSamples { key: &c.key, count: report.non_finite }.emit(m);
                                }
                                let taken = match report.verdict {
                                    Verdict::Accepted => b.samples.len(),
                                    Verdict::Gap { missing } => {
                                        Event::Gap { key: &c.key, missing }.emit(m);
                                        b.samples.len()
                                    }
                                    Verdict::Overlap { kept } => {
                                        Event::Overlap { key: &c.key, kept }.emit(m);
                                        kept
                                    }
                                    Verdict::Duplicate => {
                                        Event::Duplicate { key: &c.key }.emit(m);
                                        0
                                    }
                                    Verdict::Late => {
                                        Event::Late { key: &c.key }.emit(m);
                                        0
                                    }
                                    Verdict::Rejected { reason } => {
                                        let r = if reason.starts_with("older") { RejectReason::Stale } else { RejectReason::Grid };
                                        Event::MessageRejected { key: &c.key, reason: r, detail: reason }.emit(m);
                                        0
                                    }
                                };
                                if taken > 0 {
                                    Event::BatchAccepted { key: &c.key, samples: taken }.emit(m);
                                    window_counts[channel] += taken as u64;
                                    let mut st = shared.channel_status.lock().unwrap_or_else(|e| e.into_inner());
                                    st[channel].samples_total += taken as u64;
                                    st[channel].last_sample_ns = asm.channel_end(channel);
                                }
                            }
                        },
                    }
                }
                Some(Input::Train(sample)) => {
                    let key = shared.keys.train();
                    let bytes = sample.payload().to_bytes();
                    match bus::decode_train(sample.encoding(), &bytes, &station) {
                        Err(e) => reject(m, &key, &e),
                        Ok(train) if train.first_axle_time_ns > now_ns().saturating_add(max_ahead_ns) => {
                            Event::MessageRejected { key: &key, reason: RejectReason::Clock, detail: "first_axle_time_ns is ahead of the station clock by more than station.max_pass_s + 60 s" }.emit(m);
                        }
                        Ok(train) => {
                            let (id, axles) = (train.train_id.clone(), train.axle_count());
                            match asm.push_train(train) {
                                Ok(_) => Event::TrainAccepted { train_id: &id, axles }.emit(m),
                                Err(e) => {
                                    let reason = match e {
                                        AssemblyError::AbsurdSpeed(_) => RejectReason::AbsurdSpeed,
                                        _ => RejectReason::BadTrain,
                                    };
                                    Event::MessageRejected { key: &key, reason, detail: &e.to_string() }.emit(m);
                                }
                            }
                        }
                    }
                }
                None => break,
            },
            _ = tick.tick() => {
                let elapsed = window_start.elapsed().as_secs_f64();
                if elapsed >= 1.0 {
                    for (r, c) in rates.iter_mut().zip(window_counts.iter_mut()) {
                        *r = *c as f64 / elapsed;
                        *c = 0;
                    }
                    window_start = Instant::now();
                }
                let mut st = shared.channel_status.lock().unwrap_or_else(|e| e.into_inner());
                for (s, r) in st.iter_mut().zip(&rates) {
                    s.rate_hz = *r;
                }
            }
        }
        for (id, trigger) in asm.take_opened() {
            Event::PassOpened {
                pass_id: &id,
                trigger: trigger.as_str(),
            }
            .emit(m);
        }
        let polled = Instant::now();
        for p in asm.poll(now_ns()) {
            if !hand_on(m, &tx, p, polled).await {
                return;
            }
        }
        let open = asm.open_passes();
        *shared.open_passes.lock().unwrap_or_else(|e| e.into_inner()) = open;
        m.set("railwim_open_passes", open as f64);
    }
    // Inputs closed (shutdown): what is in progress is closed as it stands.
    for p in asm.flush() {
        if !hand_on(m, &tx, p, Instant::now()).await {
            return;
        }
    }
}

/// Hands a closed pass to `weigh`; `complete` is when it was found complete (before
/// its assembly), where its latency starts.
async fn hand_on(
    m: &Metrics,
    tx: &mpsc::Sender<(AssembledPass, Instant)>,
    p: AssembledPass,
    complete: Instant,
) -> bool {
    Event::PassClosed {
        pass_id: &p.recording.pass_id,
        flags: p.flags.len(),
    }
    .emit(m);
    tx.send((p, complete)).await.is_ok()
}

fn reject(m: &Metrics, key: &str, e: &PayloadError) {
    let reason = match e {
        PayloadError::Encoding(_) => RejectReason::Encoding,
        PayloadError::Malformed(_) => RejectReason::Malformed,
        PayloadError::Mismatch(_) => RejectReason::Mismatch,
    };
    Event::MessageRejected {
        key,
        reason,
        detail: &e.to_string(),
    }
    .emit(m);
}

/// Weighs one closed pass: channel health, the estimate on the healthy points, alarms.
pub fn weigh_pass(
    config: &StationConfig,
    bank: &BasisBank,
    p: &AssembledPass,
    closed_ns: u64,
    tracked: &Sensitivities,
) -> (PassResult, f64) {
    let faults = channel_faults(p, &config.alarms);
    let mut excluded: Vec<String> = faults.iter().map(|f| f.point.clone()).collect();
    excluded.sort();
    excluded.dedup();
    let healthy: Vec<f64> = config
        .layout
        .points
        .iter()
        .filter(|pt| !excluded.contains(&pt.id))
        .map(|pt| pt.position)
        .collect();
    let mut alarms: Vec<Alarm> = faults
        .iter()
        .map(|f| Alarm::SensorFault {
            point: f.point.clone(),
            side: f.side,
            fault: f.fault.clone(),
        })
        .collect();
    let started = Instant::now();
    let mut estimated: Option<crate::pass::PassRecording> = None;
    let no_signal = p
        .flags
        .iter()
        .any(|f| matches!(f, PassFlag::NoTrainInSignal { .. }));
    let (estimate, not_weighed) = if !p.has_train {
        (None, Some("no axle message came for this pass".to_string()))
    } else if no_signal {
        (
            None,
            Some("the axle message has no train in the strain signal".to_string()),
        )
    } else if healthy.is_empty() {
        (
            None,
            Some("every measure point has a faulty channel".to_string()),
        )
    } else {
        let mut rec = if excluded.is_empty() {
            std::borrow::Cow::Borrowed(&p.recording)
        } else {
            std::borrow::Cow::Owned(p.recording.at_points(&healthy))
        };
        if config.drift.enabled && config.drift.apply {
            drift::correct(rec.to_mut(), tracked);
        }
        match estimate(bank, &rec, &config.estimator) {
            Ok(e) => {
                // Kept for the drift step only where there are references to follow.
                if config.drift.enabled && !config.drift.references.is_empty() {
                    estimated = Some(rec.into_owned());
                }
                (Some(e), None)
            }
            Err(e) => (None, Some(e.to_string())),
        }
    };
    let estimate_s = started.elapsed().as_secs_f64();
    if let Some(e) = &estimate {
        alarms.extend(config.alarms.check(e, &[]));
    }
    // Reference vehicles: the channels' sensitivities followed on a clean fit.
    let mut references = Vec::new();
    let mut updates: Vec<DriftUpdate> = Vec::new();
    if let (Some(e), Some(rec)) = (&estimate, &estimated) {
        if config.drift.enabled && !config.drift.references.is_empty() {
            references = drift::recognise(&rec.train, &config.drift);
            if !references.is_empty() && e.flags.is_empty() {
                updates = drift::track(config, bank, rec, &references, tracked);
                for u in &updates {
                    if (u.after - 1.0).abs() > config.drift.alarm_limit {
                        alarms.push(Alarm::GainDrift {
                            point: u.point.clone(),
                            side: u.side,
                            sensitivity: u.after,
                            limit: config.drift.alarm_limit,
                        });
                    }
                }
            }
        }
    }
    let status = match &estimate {
        None => PassStatus::NotWeighed,
        Some(e) if e.flags.is_empty() && faults.is_empty() && p.flags.is_empty() => {
            PassStatus::Weighed
        }
        Some(_) => PassStatus::Flagged,
    };
    let result = PassResult {
        status,
        excluded_points: excluded,
        estimate,
        not_weighed,
        alarms,
        references,
        drift: updates,
        ..unweighed(config, p, closed_ns, String::new())
    };
    (result, estimate_s)
}

/// The result of a pass that could not be weighed at all.
fn unweighed(config: &StationConfig, p: &AssembledPass, closed_ns: u64, why: String) -> PassResult {
    PassResult {
        station: config.station.id.clone(),
        pass_id: p.recording.pass_id.clone(),
        train_id: p.has_train.then(|| p.recording.train.train_id.clone()),
        status: PassStatus::NotWeighed,
        trigger: p.trigger,
        first_axle_time_ns: p.has_train.then_some(p.recording.train.first_axle_time_ns),
        window_start_ns: p.window_start_ns,
        window_end_ns: p.window_end_ns,
        closed_ns,
        assembly_flags: p.flags.clone(),
        excluded_points: Vec::new(),
        estimate: None,
        not_weighed: Some(why),
        alarms: Vec::new(),
        references: Vec::new(),
        drift: Vec::new(),
        recording: Some(recording_file(&p.recording.pass_id)),
    }
}

/// File name of a pass's recording.
pub fn recording_file(pass_id: &str) -> String {
    format!("{pass_id}.mcap")
}

/// Weighs, stores, publishes and records each closed pass in turn.
async fn weigh(
    shared: Arc<Shared>,
    bank: Arc<BasisBank>,
    mut rx: mpsc::Receiver<(AssembledPass, Instant)>,
) {
    let m = &shared.metrics;
    while let Some((p, closed_at)) = rx.recv().await {
        let closed_ns = now_ns();
        let (sh, bk) = (shared.clone(), bank.clone());
        let p = Arc::new(p);
        let held = p.clone();
        let tracked = shared.drift.lock().map(|d| d.clone()).unwrap_or_default();
        let weighed = tokio::task::spawn_blocking(move || {
            weigh_pass(&sh.config, &bk, &held, closed_ns, &tracked)
        })
        .await;
        // Even a failure inside the estimator leaves the pass stored, published, recorded.
        let (result, estimate_s) = weighed.unwrap_or_else(|e| {
            let why = format!("the estimator failed: {e}");
            tracing::error!(pass_id = %p.recording.pass_id, "{why}");
            (unweighed(&shared.config, &p, closed_ns, why), 0.0)
        });
        let id = result.pass_id.clone();
        if let Some(why) = &result.not_weighed {
            Event::PassNotWeighed {
                pass_id: &id,
                reason: why,
            }
            .emit(m);
        }
        // The followed sensitivities: in memory for the next pass, logged, then stored.
        if !result.drift.is_empty() {
            if let Ok(mut d) = shared.drift.lock() {
                for u in &result.drift {
                    d.insert((u.point.clone(), u.side), u.after);
                }
            }
            for u in &result.drift {
                Event::GainDrift {
                    pass_id: &id,
                    point: &u.point,
                    side: u.side.as_str(),
                    observed: u.observed,
                    before: u.before,
                    after: u.after,
                }
                .emit(m);
            }
            let updates = result.drift.clone();
            let t = result.closed_ns;
            if let Err(e) = shared.with_store(move |s| s.save_drift(&updates, t)).await {
                Event::OutputFailed {
                    what: "store",
                    pass_id: &id,
                    error: &e.to_string(),
                }
                .emit(m);
            }
        }
        // Durable first: a published result is in the store.
        let stored = result.clone();
        if let Err(e) = shared.with_store(move |s| s.insert_pass(&stored)).await {
            Event::OutputFailed {
                what: "store",
                pass_id: &id,
                error: &e.to_string(),
            }
            .emit(m);
        }
        if let Err(e) = bus::put_json(
            &shared.session,
            &shared.keys.pass(),
            "railwim.PassResult",
            &result,
        )
        .await
        {
            Event::OutputFailed {
                what: "publish",
                pass_id: &id,
                error: &e.to_string(),
            }
            .emit(m);
        }
        for a in &result.alarms {
            let msg = AlarmMessage {
                station: result.station.clone(),
                pass_id: id.clone(),
                train_id: result.train_id.clone(),
                time_ns: result.closed_ns,
                alarm: a.clone(),
            };
            let detail = serde_json::to_string(a).unwrap_or_default();
            Event::AlarmRaised {
                pass_id: &id,
                kind: a.kind(),
                detail: &detail,
            }
            .emit(m);
            if let Err(e) =
                bus::put_json(&shared.session, &shared.keys.alarm(), "railwim.Alarm", &msg).await
            {
                Event::OutputFailed {
                    what: "publish",
                    pass_id: &id,
                    error: &e.to_string(),
                }
                .emit(m);
            }
        }
        Event::PassPublished {
            pass_id: &id,
            status: result.status.as_str(),
            estimate_s,
            latency_s: closed_at.elapsed().as_secs_f64(),
        }
        .emit(m);
        // The raw pass, with its result.
        let path = shared.recordings.join(recording_file(&id));
        let written = tokio::task::spawn_blocking(move || {
            write_pass_with_result(&path, &p.raw, &WriteOptions::default(), Some(&result))
                .map(|()| std::fs::metadata(&path).map_or(0, |md| md.len()))
        })
        .await;
        match written {
            Ok(Ok(bytes)) => Event::RecordingWritten {
                pass_id: &id,
                bytes,
            }
            .emit(m),
            Ok(Err(e)) => {
                Event::OutputFailed {
                    what: "recording",
                    pass_id: &id,
                    error: &e.to_string(),
                }
                .emit(m);
                let pid = id.clone();
                let _ = shared
                    .with_store(move |s| s.set_recording(&pid, None))
                    .await;
            }
            Err(_) => {}
        }
        expire(&shared).await;
    }
}

/// Resolves once the stop flag is set (or its sender is gone).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Publishes the status every `station.status_period_s`.
async fn publish_status(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let period = Duration::from_secs_f64(shared.config.station.status_period_s);
    let mut tick = tokio::time::interval(period);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stopped(&mut stop) => return,
        }
        shared.metrics.set(
            "railwim_uptime_seconds",
            shared.started.elapsed().as_secs_f64(),
        );
        let status = shared.status().await;
        let _ = bus::put_json(
            &shared.session,
            &shared.keys.status(),
            "railwim.Status",
            &status,
        )
        .await;
    }
}

/// Answers `wim/<station>/passes/**`: `…/passes/<id>` gives that pass; a wildcard gives
/// the recent passes (parameters `limit`, default 10, and `since`/`until` as ns since
/// the Unix epoch), each reply on `…/passes/<id>`.
async fn answer_queries(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let prefix = shared.keys.passes();
    let queryable = match shared
        .session
        .declare_queryable(format!("{prefix}/**"))
        .await
    {
        Ok(q) => q,
        Err(e) => {
            tracing::error!(error = %e, "cannot declare the passes queryable");
            return;
        }
    };
    loop {
        let query = tokio::select! {
            q = queryable.recv_async() => match q { Ok(q) => q, Err(_) => return },
            _ = stopped(&mut stop) => return,
        };
        let key = query.key_expr().as_str().to_string();
        let rest = key.strip_prefix(&format!("{prefix}/")).unwrap_or("");
        let params = query.parameters();
        let num = |k: &str| params.get(k).and_then(|v| v.parse::<u64>().ok());
        let results: Result<Vec<PassResult>, StoreError> =
            if !rest.is_empty() && !rest.contains('*') && !rest.contains('/') {
                let id = rest.to_string();
                shared
                    .with_store(move |s| Ok(s.pass(&id)?.into_iter().collect()))
                    .await
            } else {
                let (since, until) = (num("since"), num("until"));
                let limit = num("limit").unwrap_or(10).min(1000) as usize;
                shared
                    .with_store(move |s| {
                        let list = s.passes(since, until, limit)?;
                        let mut out = Vec::new();
                        for p in list {
                            if let Some(r) = s.pass(&p.pass_id)? {
                                out.push(r);
                            }
                        }
                        Ok(out)
                    })
                    .await
            };
        match results {
            Ok(list) => {
                for r in list {
                    let bytes = serde_json::to_vec(&r).unwrap_or_default();
                    let _ = query
                        .reply(format!("{prefix}/{}", r.pass_id), bytes)
                        .encoding(bus::json_encoding("railwim.PassResult"))
                        .await;
                }
            }
            Err(e) => {
                let _ = query.reply_err(e.to_string()).await;
            }
        }
    }
}

/// The retention sweep, hourly (and after each recording).
async fn sweep(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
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
async fn expire(shared: &Arc<Shared>) {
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
            Some((md.modified().ok()?, md.len(), e.path()))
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
