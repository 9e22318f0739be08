//! The weigh task: each closed pass in turn is weighed (on a blocking thread), its
//! result committed to the store, then published with its alarms, then its raw samples
//! recorded with the result; the tracked gain drift is updated, logged and stored.

use std::sync::Arc;

use tokio::sync::mpsc;

use super::bus;
use super::ingest::Closed;
use super::retention;
use super::shared::{now_ns, Shared};
use crate::estimate::basis::BasisBank;
use crate::io::recording::{write_pass_with_result, ResultMessage, WriteOptions};
use crate::io::store::{PassRow, PassSummary};
use crate::station::events::Event;
use crate::station::passes::AssembledPass;
use crate::station::result::{recording_file, AlarmMessage, PassResult};
use crate::station::weigh::{unweighed, weigh_pass};

/// Weighs, stores, publishes and records each closed pass in turn.
pub(super) async fn run(shared: Arc<Shared>, bank: Arc<BasisBank>, mut rx: mpsc::Receiver<Closed>) {
    while let Some((p, closed_at)) = rx.recv().await {
        let p = Arc::new(p);
        let (result, estimate_s) = weigh(&shared, &bank, &p).await;
        let id = result.pass_id.clone();
        if let Some(why) = &result.not_weighed {
            Event::PassNotWeighed {
                pass_id: &id,
                reason: why,
            }
            .emit(&shared.metrics);
        }
        keep_drift(&shared, &result).await;
        // Durable first: a published result is in the store.
        store(&shared, &result).await;
        publish(&shared, &result).await;
        Event::PassPublished {
            pass_id: &id,
            status: result.status.as_str(),
            estimate_s,
            latency_s: closed_at.elapsed().as_secs_f64(),
        }
        .emit(&shared.metrics);
        record(&shared, p, result).await;
        retention::expire(&shared).await;
    }
}

/// The result of one pass and the estimator's wall time, s. Even a failure inside the
/// estimator gives a result, so the pass is still stored, published and recorded.
async fn weigh(
    shared: &Arc<Shared>,
    bank: &Arc<BasisBank>,
    p: &Arc<AssembledPass>,
) -> (PassResult, f64) {
    let closed_ns = now_ns();
    let (sh, bk, held) = (shared.clone(), bank.clone(), p.clone());
    let tracked = shared.drift.lock().map(|d| d.clone()).unwrap_or_default();
    let weighed = tokio::task::spawn_blocking(move || {
        weigh_pass(&sh.config.weighing(), &bk, &held, closed_ns, &tracked)
    })
    .await;
    weighed.unwrap_or_else(|e| {
        let why = format!("the estimator failed: {e}");
        tracing::error!(pass_id = %p.recording.pass_id, "{why}");
        (unweighed(&shared.config.weighing(), p, closed_ns, why), 0.0)
    })
}

/// The followed sensitivities: in memory for the next pass, logged, then stored.
async fn keep_drift(shared: &Arc<Shared>, result: &PassResult) {
    if result.drift.is_empty() {
        return;
    }
    let id = &result.pass_id;
    if let Ok(mut d) = shared.drift.lock() {
        for u in &result.drift {
            d.insert((u.point.clone(), u.side), u.after);
        }
    }
    for u in &result.drift {
        Event::GainDrift {
            pass_id: id,
            point: &u.point,
            side: u.side.as_str(),
            observed: u.observed,
            before: u.before,
            after: u.after,
        }
        .emit(&shared.metrics);
    }
    let updates: Vec<_> = result
        .drift
        .iter()
        .map(|u| (u.point.clone(), u.side, u.after))
        .collect();
    let t = result.closed_ns;
    if let Err(e) = shared.with_store(move |s| s.save_drift(&updates, t)).await {
        output_failed(shared, "store", id, &e.to_string());
    }
}

/// Commits the result to the store.
async fn store(shared: &Arc<Shared>, result: &PassResult) {
    let row = row(result);
    if let Err(e) = shared.with_store(move |s| s.insert_pass(&row)).await {
        output_failed(shared, "store", &result.pass_id, &e.to_string());
    }
}

/// The store's row of a result.
pub fn row(r: &PassResult) -> PassRow {
    let est = r.estimate.as_ref();
    PassRow {
        summary: PassSummary {
            pass_id: r.pass_id.clone(),
            train_id: r.train_id.clone(),
            status: r.status.as_str().into(),
            trigger: r.trigger.as_str().into(),
            time_ns: r.first_axle_time_ns.unwrap_or(r.window_start_ns),
            closed_ns: r.closed_ns,
            speed_mps: est.map(|e| e.speed_mps),
            axle_count: est.map(|e| e.axle_count),
            train_mass_t: est.map(|e| e.train_mass_t),
            alarm_count: r.alarms.len(),
            recording: r.recording.clone(),
        },
        station: r.station.clone(),
        axles: est.map(|e| e.axles.clone()).unwrap_or_default(),
        alarms: r
            .alarms
            .iter()
            .map(|a| {
                let json = serde_json::to_string(a).expect("an alarm serialises");
                (a.kind().to_string(), json)
            })
            .collect(),
        result: serde_json::to_string(r).expect("a pass result serialises"),
    }
}

/// Publishes the result on `wim/<station>/pass` and each alarm on `…/alarm`.
async fn publish(shared: &Arc<Shared>, result: &PassResult) {
    let id = &result.pass_id;
    let (session, keys) = (&shared.session, &shared.keys);
    if let Err(e) = bus::put_json(session, &keys.pass(), "railwim.PassResult", result).await {
        output_failed(shared, "publish", id, &e.to_string());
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
            pass_id: id,
            kind: a.kind(),
            detail: &detail,
        }
        .emit(&shared.metrics);
        if let Err(e) = bus::put_json(session, &keys.alarm(), "railwim.Alarm", &msg).await {
            output_failed(shared, "publish", id, &e.to_string());
        }
    }
}

/// Writes the raw pass with its result; a recording that fails is cleared in the store.
async fn record(shared: &Arc<Shared>, p: Arc<AssembledPass>, result: PassResult) {
    let id = result.pass_id.clone();
    let path = shared.recordings.join(recording_file(&id));
    let written = tokio::task::spawn_blocking(move || {
        let message = ResultMessage::new(&result, result.closed_ns)?;
        write_pass_with_result(&path, &p.raw, &WriteOptions::default(), Some(&message))
            .map(|()| std::fs::metadata(&path).map_or(0, |md| md.len()))
    })
    .await;
    match written {
        Ok(Ok(bytes)) => Event::RecordingWritten {
            pass_id: &id,
            bytes,
        }
        .emit(&shared.metrics),
        Ok(Err(e)) => {
            output_failed(shared, "recording", &id, &e.to_string());
            let pid = id.clone();
            let _ = shared
                .with_store(move |s| s.set_recording(&pid, None))
                .await;
        }
        Err(_) => {}
    }
}

/// An output that failed, logged and counted.
fn output_failed(shared: &Shared, what: &'static str, pass_id: &str, error: &str) {
    Event::OutputFailed {
        what,
        pass_id,
        error,
    }
    .emit(&shared.metrics);
}
