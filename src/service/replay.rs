//! Replay of a pass recording onto a station's Zenoh keys, as its amplifiers and wheel
//! detector would publish it: every channel's batches on
//! `wim/<station>/strain/<point>/<side>` and the axle message on `wim/<station>/train`
//! when the first axle passes the detector, in time order, paced at a multiple of real
//! time or as fast as possible. Times are moved to now (as live amplifiers would stamp
//! them) unless kept.

use std::time::{Duration, Instant};

use serde_json::json;
use zenoh::qos::CongestionControl;
use zenoh::Session;

use super::bus::{json_encoding, BusError, Keys};
use super::demo::restamp;
use super::shared::now_ns;
use crate::io::recording::strain_batches;
use crate::pass::PassRecording;
use crate::station::result::PassResult;

/// How to replay.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Station id of the keys (default: the recording's).
    pub station: Option<String>,
    /// Pace: 1.0 is real time; None publishes as fast as possible.
    pub speed: Option<f64>,
    /// Samples per strain batch.
    pub batch_samples: usize,
    /// Keep the recorded times instead of moving the pass to now.
    pub keep_times: bool,
    /// Move the pass to start here (ns since the Unix epoch) instead of now. At
    /// `speed: None` a pass's times run ahead of the clock, so a second replay started
    /// before the first pass's duration has passed would overlap it on the channels.
    pub start_ns: Option<u64>,
    /// How long to wait for the station to subscribe to every key.
    pub wait_station: Duration,
    /// Publish the axle message (off: a train the wheel detector missed).
    pub send_train: bool,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            station: None,
            speed: None,
            batch_samples: 100,
            keep_times: false,
            start_ns: None,
            wait_station: Duration::from_secs(10),
            send_train: true,
        }
    }
}

/// What a replay published.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayReport {
    pub batches: usize,
    pub samples: usize,
    /// The axle message as published (times moved).
    pub train: crate::pass::TrainMessage,
    /// The published samples' time span, ns since the Unix epoch.
    pub start_ns: u64,
    pub end_ns: u64,
    pub seconds: f64,
}

impl ReplayReport {
    /// Whether `r` is the station's result of this replay: the same train, or a pass
    /// named after no train over the replayed samples.
    pub fn is_result(&self, r: &PassResult, sent_train: bool) -> bool {
        // A pass without a train's name is ours where it overlaps the replay: one sent
        // without its message, or one whose message the strain showed to be another
        // train's.
        let unnamed_here = r.train_id.is_none()
            && r.window_start_ns < self.end_ns
            && r.window_end_ns > self.start_ns;
        unnamed_here || (sent_train && r.train_id.as_deref() == Some(self.train.train_id.as_str()))
    }
}

/// Publishes `pass` on the station's keys.
pub async fn replay(
    session: &Session,
    pass: &PassRecording,
    opts: &ReplayOptions,
) -> Result<ReplayReport, BusError> {
    let station = opts.station.clone().unwrap_or_else(|| pass.station.clone());
    let keys = Keys::new(&station);
    let pass = if opts.keep_times {
        pass.clone()
    } else {
        // On the Unix-epoch grid of the sample clock, as a station's amplifiers are.
        let t = opts.start_ns.unwrap_or_else(now_ns);
        let period = pass
            .channels
            .first()
            .map_or(1_000_000, |c| (1e9 / c.sample_rate_hz).round() as u64)
            .max(1);
        restamp(pass, (t + period / 2) / period * period)
    };
    let batches = strain_batches(&pass, opts.batch_samples.max(1));
    // A publisher per key, and the station subscribed to each before anything goes.
    let mut publishers = std::collections::BTreeMap::new();
    for b in &batches {
        let key = keys.strain(&b.point, b.side);
        if let std::collections::btree_map::Entry::Vacant(slot) = publishers.entry(key) {
            let p = session
                .declare_publisher(slot.key().clone())
                .encoding(json_encoding("railwim.StrainBatch"))
                .congestion_control(CongestionControl::Block)
                .await
                .map_err(BusError::zenoh)?;
            slot.insert(p);
        }
    }
    let train_pub = session
        .declare_publisher(keys.train())
        .encoding(json_encoding("railwim.Train"))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(BusError::zenoh)?;
    let waited = Instant::now();
    loop {
        let mut all = train_pub
            .matching_status()
            .await
            .map_err(BusError::zenoh)?
            .matching();
        for p in publishers.values() {
            all &= p
                .matching_status()
                .await
                .map_err(BusError::zenoh)?
                .matching();
        }
        if all {
            break;
        }
        if waited.elapsed() > opts.wait_station {
            return Err(BusError::Zenoh(format!(
                "no station subscribes to every key of wim/{station}/ within {:.0} s",
                opts.wait_station.as_secs_f64()
            )));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Events in time order: each batch when its last sample is taken, the axle message
    // when the first axle passes the detector.
    let mut events: Vec<(u64, Option<usize>)> = batches
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let end = b.start_ns + ((b.samples.len() as f64) * 1e9 / b.sample_rate_hz) as u64;
            (end, Some(i))
        })
        .collect();
    if opts.send_train {
        events.push((pass.train.first_axle_time_ns, None));
    }
    events.sort_by_key(|e| e.0);
    let t0 = events.first().map_or(0, |e| e.0);
    let span = (
        batches.iter().map(|b| b.start_ns).min().unwrap_or(0),
        events.last().map_or(0, |e| e.0),
    );
    let started = Instant::now();
    let mut samples = 0;
    for (t, what) in events {
        if let Some(speed) = opts.speed {
            let due = Duration::from_secs_f64((t - t0) as f64 * 1e-9 / speed);
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                tokio::time::sleep(wait).await;
            }
        }
        match what {
            Some(i) => {
                let b = &batches[i];
                samples += b.samples.len();
                let body = json!({
                    "station": station,
                    "pass_id": b.pass_id,
                    "point": b.point,
                    "position_m": b.position_m,
                    "side": b.side,
                    "sample_rate_hz": b.sample_rate_hz,
                    "start_ns": b.start_ns,
                    "seq": b.seq,
                    "samples": b.samples,
                });
                let key = keys.strain(&b.point, b.side);
                publishers[&key]
                    .put(serde_json::to_vec(&body).map_err(BusError::zenoh)?)
                    .await
                    .map_err(BusError::zenoh)?;
            }
            None => {
                let mut body = serde_json::to_value(&pass.train).map_err(BusError::zenoh)?;
                body["station"] = json!(station);
                train_pub
                    .put(serde_json::to_vec(&body).map_err(BusError::zenoh)?)
                    .await
                    .map_err(BusError::zenoh)?;
            }
        }
    }
    Ok(ReplayReport {
        batches: batches.len(),
        samples,
        train: pass.train.clone(),
        start_ns: span.0,
        end_ns: span.1,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Waits for a result on `wim/<station>/pass` that `wanted` accepts (subscribe with
/// [`pass_results`] before replaying).
pub async fn wait_for_result(
    results: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    wanted: impl Fn(&PassResult) -> bool,
    timeout: Duration,
) -> Option<PassResult> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let s = tokio::time::timeout_at(deadline, results.recv_async())
            .await
            .ok()?
            .ok()?;
        if let Ok(r) = serde_json::from_slice::<PassResult>(&s.payload().to_bytes()) {
            if wanted(&r) {
                return Some(r);
            }
        }
    }
}

/// A subscriber to the station's pass results.
pub async fn pass_results(
    session: &Session,
    station: &str,
) -> Result<
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    BusError,
> {
    session
        .declare_subscriber(Keys::new(station).pass())
        .await
        .map_err(BusError::zenoh)
}
