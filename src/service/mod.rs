//! The station service behind `railwim serve`, the daemon around the pure logic of
//! [`crate::station`]: strain batches and axle messages in over
//! Zenoh, pass assembly, weighing, and the results out (Zenoh, the store, the pass
//! recordings, HTTP).
//!
//! The stages, each a task: the Zenoh callbacks queue raw samples without blocking
//! (a full queue is counted, never waited on); **ingest** decodes them into the pass
//! assembler and hands closed passes on; **weigh** checks channel health, estimates,
//! raises alarms, commits the result to the store, publishes it and writes the
//! recording; beside them the status publisher, the `wim/<station>/passes/**`
//! queryable, the HTTP server and the retention sweep. Before any input, recovery makes
//! good what an earlier run left (partial recordings, results not yet published). [`run`] takes already-bound
//! resources (the Zenoh session, the HTTP listener) so that tests run a station
//! in-process, and shuts down on its `shutdown` future: the subscribers go first, the
//! passes in progress are closed and weighed, every result is stored and published,
//! then the rest stops, all within `station.shutdown_timeout_s`.

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use zenoh::pubsub::Subscriber;
use zenoh::Session;

pub mod bus;
pub mod config;
pub mod demo;
mod error;
pub mod http;
mod ingest;
pub mod params;
mod queries;
mod recovery;
pub mod replay;
pub mod retention;
pub mod schemas;
mod shared;
mod status;
pub mod ui;
mod weigh;

pub use error::ServiceError;
pub use retention::expired_recordings;
pub use shared::{now_ns, Shared, RECORDINGS_DIR, STORE_FILE};

use shared::stopped;

use crate::estimate::basis::BasisBank;
use crate::station::events::Metrics;
use crate::station::passes::PassAssembler;
use config::StationConfig;
use ingest::{Closed, Input};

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
    /// Where the station counts its events; a fresh registry when `None`. A caller that
    /// keeps a clone sees every event as it is counted (and can wait on it).
    pub metrics: Option<Metrics>,
}

/// Input queue length, messages: at 18 channels × 10 batches/s, 90 s of traffic.
const INPUT_QUEUE: usize = 16_384;
/// Closed passes waiting to be weighed.
const WEIGH_QUEUE: usize = 256;

/// The tasks of a running station.
struct Tasks {
    ingest: JoinHandle<()>,
    weigh: JoinHandle<()>,
    /// Status, queryable and retention: they run until the stop flag.
    background: Vec<JoinHandle<()>>,
    http: JoinHandle<std::io::Result<()>>,
}

/// Runs the station until `shutdown` resolves.
pub async fn run(
    res: Resources,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServiceError> {
    let shared = Arc::new(Shared::open(
        res.config,
        &res.data_dir,
        &res.bank,
        &res.bank_source,
        res.session.clone(),
        res.demo,
        res.metrics.unwrap_or_default(),
    )?);
    let c = &shared.config;
    let mut assembler = PassAssembler::new(
        &c.station.id,
        &c.layout,
        &c.passes,
        c.station.max_pass_s,
        c.station.max_clock_lead_s,
    );
    let next = recovery::recover(&shared).await?;
    assembler.set_next_number(next);
    let session = res.session;
    let (tx_in, rx_in) = mpsc::channel::<Input>(INPUT_QUEUE);
    let subscribers = subscribe(&shared, &session, tx_in).await?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let reserved = next + recovery::RESERVE;
    let tasks = spawn(
        &shared,
        res.bank,
        (assembler, reserved),
        rx_in,
        res.http,
        &stop_rx,
    );
    tracing::info!(
        station = %shared.config.station.id,
        zid = %session.zid(),
        "station running"
    );
    shutdown.await;
    tracing::info!("shutting down");
    let stopped = stop(&shared, subscribers, tasks, stop_tx).await;
    let _ = tokio::time::timeout(Duration::from_secs(2), session.close()).await;
    tracing::info!("station stopped");
    stopped
}

/// The inputs: Zenoh callbacks on every channel and the axle messages that only queue
/// (a full queue is counted, never waited on).
async fn subscribe(
    shared: &Arc<Shared>,
    session: &Session,
    tx_in: mpsc::Sender<Input>,
) -> Result<Vec<Subscriber<()>>, ServiceError> {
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
    let sh = shared.clone();
    let sub = session
        .declare_subscriber(shared.keys.train())
        .callback(move |sample| {
            if tx_in.try_send(Input::Train(sample)).is_err() {
                sh.metrics
                    .add("railwim_input_dropped_total", &[("input", "train")], 1);
            }
        })
        .await
        .map_err(bus::BusError::zenoh)?;
    subscribers.push(sub);
    Ok(subscribers)
}

/// Starts every task: ingest (with the assembler and the pass numbers reserved below
/// `reserved`), weigh, status, queryable, retention and HTTP.
fn spawn(
    shared: &Arc<Shared>,
    bank: Arc<BasisBank>,
    (assembler, reserved): (PassAssembler, u64),
    rx_in: mpsc::Receiver<Input>,
    listener: tokio::net::TcpListener,
    stop_rx: &watch::Receiver<bool>,
) -> Tasks {
    let (tx_closed, rx_closed) = mpsc::channel::<Closed>(WEIGH_QUEUE);
    let app = http::router(shared.clone());
    let mut stop = stop_rx.clone();
    Tasks {
        ingest: tokio::spawn(ingest::run(
            shared.clone(),
            (assembler, reserved),
            rx_in,
            tx_closed,
        )),
        weigh: tokio::spawn(weigh::run(shared.clone(), bank, rx_closed)),
        background: vec![
            tokio::spawn(status::run(shared.clone(), stop_rx.clone())),
            tokio::spawn(queries::run(shared.clone(), stop_rx.clone())),
            tokio::spawn(retention::run(shared.clone(), stop_rx.clone())),
        ],
        http: tokio::spawn(async move {
            axum::serve(listener, app)
                .with_graceful_shutdown(async move { stopped(&mut stop).await })
                .await
        }),
    }
}

/// The shutdown, within `station.shutdown_timeout_s`: the subscribers go first, so the
/// queue drains and ingest closes the passes in progress; every result is weighed,
/// stored and published; then the rest stops.
async fn stop(
    shared: &Shared,
    subscribers: Vec<Subscriber<()>>,
    tasks: Tasks,
    stop_tx: watch::Sender<bool>,
) -> Result<(), ServiceError> {
    let bound = Duration::from_secs_f64(shared.config.station.shutdown_timeout_s);
    let deadline = tokio::time::Instant::now() + bound;
    for s in subscribers {
        let _ = tokio::time::timeout_at(deadline, s.undeclare()).await;
    }
    if tokio::time::timeout_at(deadline, async {
        let _ = tasks.ingest.await;
        let _ = tasks.weigh.await;
    })
    .await
    .is_err()
    {
        tracing::error!("results still pending at the shutdown bound");
    }
    let _ = stop_tx.send(true);
    for t in tasks.background {
        let _ = tokio::time::timeout_at(deadline, t).await;
    }
    match tokio::time::timeout_at(deadline, tasks.http).await {
        Ok(Ok(Ok(()))) | Err(_) => Ok(()),
        Ok(Ok(Err(e))) => Err(ServiceError::Http(e)),
        Ok(Err(_)) => Ok(()),
    }
}
