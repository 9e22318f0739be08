//! The ingest task: decodes the queued Zenoh samples (strain batches, axle messages)
//! into the pass assembler, counts and logs every verdict, keeps each channel's status,
//! and hands closed passes on to the weigh task.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use zenoh::sample::Sample;

use super::bus::{self, PayloadError};
use super::shared::{now_ns, Shared};
use crate::station::events::{Event, Metrics, RejectReason};
use crate::station::ingest::{BatchReport, Verdict};
use crate::station::passes::{AssembledPass, AssemblyError, PassAssembler};

/// Ingest's housekeeping period: wait deadlines, channel status.
const TICK: Duration = Duration::from_millis(50);

/// A queued input, as the Zenoh callbacks received it.
pub(super) enum Input {
    Strain { channel: usize, sample: Sample },
    Train(Sample),
}

/// A closed pass and when it was found complete, where its latency starts.
pub(super) type Closed = (AssembledPass, Instant);

/// The ingest task's state: the assembler and each channel's sample rate over the last
/// second.
struct Ingest {
    shared: Arc<Shared>,
    asm: PassAssembler,
    /// Times beyond this lead over the station clock are refused: a replay at full speed
    /// runs at most one pass ahead; a clock glitch must not restart a channel's history.
    max_ahead_ns: u64,
    window_start: Instant,
    window_counts: Vec<u64>,
}

/// Decodes inputs into the assembler and hands closed passes to `weigh`; on the end of
/// the inputs (shutdown), closes what is in progress as it stands.
pub(super) async fn run(
    shared: Arc<Shared>,
    asm: PassAssembler,
    mut rx: mpsc::Receiver<Input>,
    tx: mpsc::Sender<Closed>,
) {
    let max_ahead_ns = ((shared.config.station.max_pass_s + 60.0) * 1e9) as u64;
    let n = shared.channels.len();
    let mut ing = Ingest {
        shared,
        asm,
        max_ahead_ns,
        window_start: Instant::now(),
        window_counts: vec![0; n],
    };
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            msg = rx.recv() => match msg {
                Some(Input::Strain { channel, sample }) => ing.strain(channel, &sample),
                Some(Input::Train(sample)) => ing.train(&sample),
                None => break,
            },
            _ = tick.tick() => ing.rates(),
        }
        if !ing.poll(&tx).await {
            return;
        }
    }
    let m = &ing.shared.metrics;
    for p in ing.asm.flush() {
        if !hand_on(m, &tx, p, Instant::now()).await {
            return;
        }
    }
}

impl Ingest {
    /// One strain batch of channel `channel`.
    fn strain(&mut self, channel: usize, sample: &Sample) {
        let (shared, m) = (&self.shared, &self.shared.metrics);
        let c = &shared.channels[channel];
        let station = &shared.config.station.id;
        let bytes = sample.payload().to_bytes();
        let b = match bus::decode_strain(sample.encoding(), &bytes, station, &c.point, c.side) {
            Err(e) => return reject(m, &c.key, &e),
            Ok(b) => b,
        };
        if b.start_ns > now_ns().saturating_add(self.max_ahead_ns) {
            return Event::MessageRejected {
                key: &c.key,
                reason: RejectReason::Clock,
                detail:
                    "start_ns is ahead of the station clock by more than station.max_pass_s + 60 s",
            }
            .emit(m);
        }
        let report =
            match self
                .asm
                .push_strain(&c.point, c.side, b.start_ns, b.sample_rate_hz, &b.samples)
            {
                Err(e) => {
                    return Event::MessageRejected {
                        key: &c.key,
                        reason: RejectReason::Mismatch,
                        detail: &e.to_string(),
                    }
                    .emit(m)
                }
                Ok(report) => report,
            };
        let taken = taken(m, &c.key, &report, b.samples.len());
        if taken > 0 {
            Event::BatchAccepted {
                key: &c.key,
                samples: taken,
            }
            .emit(m);
            self.window_counts[channel] += taken as u64;
            let mut st = shared
                .channel_status
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            st[channel].samples_total += taken as u64;
            st[channel].last_sample_ns = self.asm.channel_end(channel);
        }
    }

    /// One axle message.
    fn train(&mut self, sample: &Sample) {
        let (shared, m) = (&self.shared, &self.shared.metrics);
        let key = shared.keys.train();
        let bytes = sample.payload().to_bytes();
        let train = match bus::decode_train(sample.encoding(), &bytes, &shared.config.station.id) {
            Err(e) => return reject(m, &key, &e),
            Ok(train) => train,
        };
        if train.first_axle_time_ns > now_ns().saturating_add(self.max_ahead_ns) {
            return Event::MessageRejected {
                key: &key,
                reason: RejectReason::Clock,
                detail: "first_axle_time_ns is ahead of the station clock by more than station.max_pass_s + 60 s",
            }
            .emit(m);
        }
        let (id, axles) = (train.train_id.clone(), train.axle_count());
        match self.asm.push_train(train) {
            Ok(_) => Event::TrainAccepted {
                train_id: &id,
                axles,
            }
            .emit(m),
            Err(e) => {
                let reason = match e {
                    AssemblyError::AbsurdSpeed(_) => RejectReason::AbsurdSpeed,
                    _ => RejectReason::BadTrain,
                };
                Event::MessageRejected {
                    key: &key,
                    reason,
                    detail: &e.to_string(),
                }
                .emit(m);
            }
        }
    }

    /// Each channel's sample rate over the last second, into its status.
    fn rates(&mut self) {
        let elapsed = self.window_start.elapsed().as_secs_f64();
        if elapsed < 1.0 {
            return;
        }
        let mut st = self
            .shared
            .channel_status
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        for (s, c) in st.iter_mut().zip(self.window_counts.iter_mut()) {
            s.rate_hz = *c as f64 / elapsed;
            *c = 0;
        }
        self.window_start = Instant::now();
    }

    /// The passes opened and closed since the last poll; false when `weigh` is gone.
    async fn poll(&mut self, tx: &mpsc::Sender<Closed>) -> bool {
        let m = &self.shared.metrics;
        for (id, trigger) in self.asm.take_opened() {
            Event::PassOpened {
                pass_id: &id,
                trigger: trigger.as_str(),
            }
            .emit(m);
        }
        let polled = Instant::now();
        for p in self.asm.poll(now_ns()) {
            if !hand_on(m, tx, p, polled).await {
                return false;
            }
        }
        let open = self.asm.open_passes();
        *self
            .shared
            .open_passes
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = open;
        m.set("railwim_open_passes", open as f64);
        true
    }
}

/// The samples of a batch the channel took, its verdict logged and counted.
fn taken(m: &Metrics, key: &str, report: &BatchReport, len: usize) -> usize {
    if report.non_finite > 0 {
        Event::NonFiniteSamples {
            key,
            count: report.non_finite,
        }
        .emit(m);
    }
    match &report.verdict {
        Verdict::Accepted => len,
        Verdict::Gap { missing } => {
            Event::Gap {
                key,
                missing: *missing,
            }
            .emit(m);
            len
        }
        Verdict::Overlap { kept } => {
            Event::Overlap { key, kept: *kept }.emit(m);
            *kept
        }
        Verdict::Duplicate => {
            Event::Duplicate { key }.emit(m);
            0
        }
        Verdict::Late => {
            Event::Late { key }.emit(m);
            0
        }
        Verdict::Rejected { reason } => {
            let r = if reason.starts_with("older") {
                RejectReason::Stale
            } else {
                RejectReason::Grid
            };
            Event::MessageRejected {
                key,
                reason: r,
                detail: reason,
            }
            .emit(m);
            0
        }
    }
}

/// Hands a closed pass to `weigh`; `complete` is when it was found complete (before
/// its assembly), where its latency starts.
async fn hand_on(
    m: &Metrics,
    tx: &mpsc::Sender<Closed>,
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

/// A payload refused, counted under its reason.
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
