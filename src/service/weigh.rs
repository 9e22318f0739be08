//! The weigh task: each closed pass in turn is weighed (on a blocking thread), its
//! result committed to the store, then published with its alarms and marked published,
//! then its raw samples recorded with the result (the row names the recording once the
//! file is in place); the tracked gain drift is updated, logged and stored.
//!
//! Nothing goes out before it is stored. A result the store refuses (a full disk, a
//! read-only directory) waits, in order, and is committed again every few seconds and
//! before each new result; meanwhile `/health` is degraded. What still waits at the
//! shutdown bound is logged whole, so that it can be recovered from the log.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use super::bus;
use super::ingest::Closed;
use super::retention;
use super::shared::{now_ns, Shared};
use crate::estimate::basis::BasisBank;
use crate::estimate::wheel_force::WheelForceEstimate;
use crate::estimate::ChannelFit;
use crate::io::plot::pass::pass_figure;
use crate::io::recording::{
    write_pass_with_result, ChannelFitPayload, ResultMessage, WriteOptions,
};
use crate::io::store::{PassRow, PassSummary};
use crate::station::alarms::Alarm;
use crate::station::events::Event;
use crate::station::passes::AssembledPass;
use crate::station::result::{plot_file, recording_file, AlarmMessage, PassResult};
use crate::station::weigh::{self as station, unweighed, weigh_pass};

/// How often results waiting for the store are committed again.
const RETRY: Duration = Duration::from_secs(2);
/// Results that wait for the store at most; beyond, the oldest is logged and dropped.
const MAX_WAITING: usize = 256;
/// Waiting results that keep their raw samples for the recording; later ones are
/// recorded without (their raw passes can be large).
const MAX_WAITING_RAW: usize = 8;

/// A weighed pass on its way out.
struct Weighed {
    result: PassResult,
    /// Each channel's rows and fit, for the pass's plot (drawn with the recording, after
    /// the result is out).
    fits: Vec<ChannelFit>,
    /// Every wheel's force history, stored with the result and recorded with it.
    wheel_forces: Vec<WheelForceEstimate>,
    /// The raw pass, for its recording (`None` once dropped while waiting).
    pass: Option<Arc<AssembledPass>>,
    closed_at: Instant,
    estimate_s: f64,
}

/// Weighs, stores, publishes and records each closed pass in turn.
pub(super) async fn run(shared: Arc<Shared>, bank: Arc<BasisBank>, mut rx: mpsc::Receiver<Closed>) {
    prepare_wheel_forces(&shared, &bank).await;
    let mut waiting: VecDeque<Weighed> = VecDeque::new();
    let mut retry = tokio::time::interval(RETRY);
    retry.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            msg = rx.recv() => match msg {
                Some((p, closed_at)) => {
                    let w = weigh(&shared, &bank, Arc::new(p), closed_at).await;
                    wait(&shared, &mut waiting, w);
                }
                None => break,
            },
            _ = retry.tick(), if !waiting.is_empty() => {}
        }
        deliver(&shared, &mut waiting).await;
    }
    deliver(&shared, &mut waiting).await;
    for w in waiting {
        lost(
            &shared,
            &w.result,
            "the station stopped before the store took it",
        );
    }
}

/// At a wheel-condition site, the track's pulse answers for the site's chain, made before
/// the first pass needs them (a failure is logged; each pass then says its own).
async fn prepare_wheel_forces(shared: &Arc<Shared>, bank: &Arc<BasisBank>) {
    let c = &shared.config;
    if !c.wheel_forces.enabled {
        return;
    }
    let (bk, rate, cutoff, spec) = (
        bank.clone(),
        c.layout.sample_rate_hz,
        c.estimator.cutoff_hz,
        c.wheel_forces,
    );
    let made = tokio::task::spawn_blocking(move || {
        crate::estimate::wheel_force::prepare(&bk, rate, cutoff, &spec)
    })
    .await;
    if let Ok(Err(e)) = made {
        tracing::error!("the wheel forces' pulse answers: {e}");
    }
}

/// Queues a result behind those already waiting, within the bounds.
fn wait(shared: &Shared, waiting: &mut VecDeque<Weighed>, mut w: Weighed) {
    if waiting.len() >= MAX_WAITING_RAW && w.pass.take().is_some() {
        w.result.recording = None;
    }
    waiting.push_back(w);
    while waiting.len() > MAX_WAITING {
        if let Some(old) = waiting.pop_front() {
            lost(shared, &old.result, "too many results wait for the store");
        }
    }
    set_waiting(shared, waiting.len());
}

/// Commits the waiting results in order, publishing and recording each; stops at the
/// first the store refuses.
async fn deliver(shared: &Arc<Shared>, waiting: &mut VecDeque<Weighed>) {
    while let Some(w) = waiting.front() {
        if !store(shared, &w.result, &w.wheel_forces).await {
            break;
        }
        let w = waiting.pop_front().expect("the front");
        set_waiting(shared, waiting.len());
        publish(shared, &w.result).await;
        Event::PassPublished {
            pass_id: &w.result.pass_id,
            status: w.result.status.as_str(),
            estimate_s: w.estimate_s,
            latency_s: w.closed_at.elapsed().as_secs_f64(),
        }
        .emit(&shared.metrics);
        match w.pass {
            Some(p) if w.result.recording.is_some() => {
                record(shared, p, w.result, w.fits, w.wheel_forces).await
            }
            _ => {}
        }
        retention::expire(shared).await;
    }
}

fn set_waiting(shared: &Shared, n: usize) {
    shared
        .outputs
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .waiting_results = n;
    shared.metrics.set("railwim_results_waiting", n as f64);
}

/// A result given up: logged whole (so that it can be recovered) and counted.
fn lost(shared: &Shared, result: &PassResult, why: &str) {
    let json = serde_json::to_string(result).unwrap_or_default();
    tracing::error!(pass_id = %result.pass_id, result = %json, "result lost: {why}");
    shared.metrics.add("railwim_results_lost_total", &[], 1);
}

/// The result of one pass. Even a failure inside the estimator gives a result, so the
/// pass is still stored, published and recorded.
async fn weigh(
    shared: &Arc<Shared>,
    bank: &Arc<BasisBank>,
    p: Arc<AssembledPass>,
    closed_at: Instant,
) -> Weighed {
    let closed_ns = now_ns();
    let (sh, bk, held) = (shared.clone(), bank.clone(), p.clone());
    let tracked = shared.drift.lock().map(|d| d.clone()).unwrap_or_default();
    let weighed = tokio::task::spawn_blocking(move || {
        weigh_pass(&sh.config.weighing(), &bk, &held, closed_ns, &tracked)
    })
    .await;
    let station::Weighed {
        result,
        estimate_s,
        fits,
        wheel_forces,
    } = weighed.unwrap_or_else(|e| {
        let why = format!("the estimator failed: {e}");
        tracing::error!(pass_id = %p.recording.pass_id, "{why}");
        station::Weighed {
            result: unweighed(&shared.config.weighing(), &p, closed_ns, why),
            estimate_s: 0.0,
            fits: Vec::new(),
            wheel_forces: Vec::new(),
        }
    });
    if let Some(why) = &result.not_weighed {
        Event::PassNotWeighed {
            pass_id: &result.pass_id,
            reason: why,
        }
        .emit(&shared.metrics);
    }
    keep_drift(shared, &result).await;
    Weighed {
        result,
        fits,
        wheel_forces,
        pass: Some(p),
        closed_at,
        estimate_s,
    }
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

/// Commits the result to the store; false when the store refused it.
async fn store(shared: &Arc<Shared>, result: &PassResult, forces: &[WheelForceEstimate]) -> bool {
    let mut row = row(result);
    row.wheel_forces = (!forces.is_empty())
        .then(|| serde_json::to_string(forces).expect("wheel forces serialise"));
    match shared.with_store(move |s| s.insert_pass(&row)).await {
        Ok(()) => {
            shared.output("store", Ok(()));
            true
        }
        Err(e) => {
            output_failed(shared, "store", &result.pass_id, &e.to_string());
            false
        }
    }
}

/// The store's row of a result.
pub fn row(r: &PassResult) -> PassRow {
    let est = r.estimate.as_ref();
    PassRow {
        summary: PassSummary {
            pass_id: r.pass_id.clone(),
            train_id: r.train_id.clone(),
            direction: r.direction,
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
        wheel_forces: None,
    }
}

/// Publishes a stored result on `wim/<station>/pass` and each alarm on `…/alarm`, then
/// marks it published (a result not marked goes out again at the next start).
pub(super) async fn publish(shared: &Arc<Shared>, result: &PassResult) {
    let id = &result.pass_id;
    let (session, keys) = (&shared.session, &shared.keys);
    let mut sent = bus::put_json(session, &keys.pass(), "railwim.PassResult", result).await;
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
        let put = bus::put_json(session, &keys.alarm(), "railwim.Alarm", &msg).await;
        sent = sent.and(put);
    }
    if let Err(e) = sent {
        return output_failed(shared, "publish", id, &e.to_string());
    }
    shared.output("publish", Ok(()));
    let pid = id.clone();
    if let Err(e) = shared.with_store(move |s| s.mark_published(&pid)).await {
        output_failed(shared, "store", id, &e.to_string());
    }
}

/// Writes the raw pass with its result (whole: `crate::file`), then names the
/// file in the store; a recording that fails is cleared there.
async fn record(
    shared: &Arc<Shared>,
    p: Arc<AssembledPass>,
    result: PassResult,
    fits: Vec<ChannelFit>,
    wheel_forces: Vec<WheelForceEstimate>,
) {
    let id = result.pass_id.clone();
    let file = recording_file(&id);
    let path = shared.recordings.join(&file);
    let plot = shared.recordings.join(plot_file(&id));
    let limit = shared.config.alarms.axle_limit();
    // The plot first, then the recording: once the recording is served, so is its plot.
    let outputs = tokio::task::spawn_blocking(move || {
        let drawn = result.estimate.as_ref().map(|e| {
            let alarmed = result.alarms.iter().filter_map(Alarm::axle).collect();
            let svg = pass_figure(e, &fits, &alarmed, limit).svg();
            crate::file::write_whole(&plot, svg.as_bytes())
                .map_err(|e| format!("{}: {e}", plot.display()))
        });
        let origin = p.raw.train.first_axle_time_ns;
        let fit = |f| ChannelFitPayload::new(&result.station, &result.pass_id, origin, f);
        let written = ResultMessage::new(&result, result.closed_ns)
            .map(|m| m.with_fits(fits.iter().map(fit).collect()))
            .and_then(|m| match wheel_forces.is_empty() {
                true => Ok(m),
                false => m.with_wheel_forces(&wheel_forces),
            })
            .map_err(|e| e.to_string())
            .and_then(|message| {
                write_pass_with_result(&path, &p.raw, &WriteOptions::default(), Some(&message))
                    .map_err(|e| e.to_string())
            })
            .map(|()| std::fs::metadata(&path).map_or(0, |md| md.len()));
        (written, drawn)
    })
    .await;
    let (written, drawn) = outputs.unwrap_or_else(|e| (Err(e.to_string()), None));
    // Both outputs' health first (the recording's, then the plot's), so that whoever hears
    // of the recording finds the health as this pass left it.
    shared.output(
        "recording",
        written.as_ref().map(|_| ()).map_err(Clone::clone),
    );
    if let Some(d) = &drawn {
        shared.output("plot", d.clone());
    }
    let pid = id.clone();
    let named = match &written {
        Ok(_) => {
            shared
                .with_store(move |s| s.recording_written(&pid, &file))
                .await
        }
        Err(_) => {
            shared
                .with_store(move |s| s.set_recording(&pid, None))
                .await
        }
    };
    // Told of once the store says so: the recording's outcome, then the plot's.
    match &written {
        Ok(bytes) => Event::RecordingWritten {
            pass_id: &id,
            bytes: *bytes,
        }
        .emit(&shared.metrics),
        Err(e) => failure_event(shared, "recording", &id, e),
    }
    if let Some(Err(e)) = &drawn {
        failure_event(shared, "plot", &id, e);
    }
    if let Err(e) = named {
        output_failed(shared, "store", &id, &e.to_string());
    }
}

/// An output that failed: logged, counted, and kept for `/health`.
fn output_failed(shared: &Shared, what: &'static str, pass_id: &str, error: &str) {
    shared.output(what, Err(error.to_string()));
    failure_event(shared, what, pass_id, error);
}

/// A failed output logged and counted.
fn failure_event(shared: &Shared, what: &'static str, pass_id: &str, error: &str) {
    Event::OutputFailed {
        what,
        pass_id,
        error,
    }
    .emit(&shared.metrics);
}
