//! The ingest task: decodes the queued Zenoh samples (strain batches, axle messages)
//! into the pass assembler, counts and logs every verdict, keeps each channel's status,
//! and hands closed passes on to the weigh task.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use zenoh::sample::Sample;

use super::bus::{self, PayloadError};
use super::recovery::RESERVE;
use super::shared::{now_ns, Shared};
use crate::station::events::{Event, Metrics, RejectReason};
use crate::station::ingest::{BatchReport, Verdict};
use crate::station::passes::{AssembledPass, AssemblyError, PassAssembler, TrainTaken};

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
    /// Pass numbers below this are reserved in the store.
    reserved: u64,
    window_start: Instant,
    window_counts: Vec<u64>,
}

/// Decodes inputs into the assembler and hands closed passes to `weigh`; on the end of
/// the inputs (shutdown), closes what is in progress as it stands.
pub(super) async fn run(
    shared: Arc<Shared>,
    (asm, reserved): (PassAssembler, u64),
    mut rx: mpsc::Receiver<Input>,
    tx: mpsc::Sender<Closed>,
) {
    let n = shared.channels.len();
    let mut ing = Ingest {
        shared,
        asm,
        reserved,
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
        let now = now_ns();
        let report = match self.asm.push_strain(
            &c.point,
            c.side,
            b.start_ns,
            b.sample_rate_hz,
            &b.samples,
            now,
        ) {
            Err(e) => return refuse(m, &c.key, &e),
            Ok(report) => report,
        };
        let taken = taken(m, &c.key, &report, b.samples.len());
        shared
            .channel_status
            .lock()
            .unwrap_or_else(|e| e.into_inner())[channel]
            .last_received_ns = Some(now);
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
        let (id, axles) = (train.train_id.clone(), train.axle_count());
        match self.asm.push_train(train, now_ns()) {
            Ok(TrainTaken::Duplicate(pass_id)) => Event::TrainDuplicate {
                train_id: &id,
                pass_id: &pass_id,
            }
            .emit(m),
            Ok(_) => Event::TrainAccepted {
                train_id: &id,
                axles,
            }
            .emit(m),
            Err(e) => refuse(m, &key, &e),
        }
    }

    /// Reserves further pass numbers in the store when few reserved are left, so that a
    /// restart never hands out an id this run used.
    async fn reserve(&mut self) {
        let next = self.asm.next_number();
        if next + RESERVE / 10 < self.reserved {
            return;
        }
        let (station, upto) = (self.shared.config.station.id.clone(), next + RESERVE);
        match self
            .shared
            .with_store(move |s| s.reserve_pass_numbers(&station, upto))
            .await
        {
            Ok(()) => self.reserved = upto,
            Err(e) => Event::OutputFailed {
                what: "store",
                pass_id: "",
                error: &e.to_string(),
            }
            .emit(&self.shared.metrics),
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
        let opened = self.asm.take_opened();
        for (id, trigger) in &opened {
            Event::PassOpened {
                pass_id: id,
                trigger: trigger.as_str(),
            }
            .emit(&self.shared.metrics);
        }
        if !opened.is_empty() {
            self.reserve().await;
        }
        let m = &self.shared.metrics;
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
        Verdict::Accepted | Verdict::Late { .. } => {}
        Verdict::Gap { missing } => Event::Gap {
            key,
            missing: *missing,
        }
        .emit(m),
        Verdict::Overlap { kept } => Event::Overlap { key, kept: *kept }.emit(m),
        Verdict::Duplicate => Event::Duplicate { key }.emit(m),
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
            .emit(m)
        }
    }
    if let Verdict::Late { .. } = report.verdict {
        Event::Late { key }.emit(m);
    }
    report.taken(len)
}

/// Input the assembler refused, counted under its reason.
fn refuse(m: &Metrics, key: &str, e: &AssemblyError) {
    let reason = match e {
        AssemblyError::AbsurdSpeed(_) => RejectReason::AbsurdSpeed,
        AssemblyError::Clock(_) => RejectReason::Clock,
        AssemblyError::BatchTooLong { .. } => RejectReason::Oversized,
        AssemblyError::Conflict { .. } => RejectReason::Conflict,
        AssemblyError::UnknownChannel { .. } => RejectReason::Mismatch,
        AssemblyError::Message(_) => RejectReason::BadTrain,
    };
    Event::MessageRejected {
        key,
        reason,
        detail: &e.to_string(),
    }
    .emit(m);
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
