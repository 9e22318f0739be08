//! Pass assembly: from continuous channel histories and speed/axle messages to complete
//! passes, each one a [`PassRecording`] ready for the estimator and the recorder.
//!
//! A pass opens on its axle message or on a strain trigger, whichever comes first: a
//! calibrated sample more than `trigger_ue` from the channel's slowly tracked baseline,
//! outside any open or just closed pass. Its window keeps `pre_trigger_s` of history
//! before the first axle's detector passage (or the trigger) and, with an axle message,
//! runs until the last axle is `close_margin_m` past the last measure point it reaches
//! (from the message's axle trajectories, either direction). A pass with a message
//! closes as soon as every channel holds samples to the end of its window or, when a
//! channel falls silent, once the station clock is `message_wait_s` past the window's
//! end; then it is kept and flagged with the channels that fell short, never dropped.
//! A strain-triggered pass whose message never comes ends 1 s after the strain last left
//! the trigger band, and is kept and flagged when `message_wait_s` has passed since.
//! Each channel is calibrated (µε = gain · (raw − zero)) and its zero is taken again
//! from the quiet stretch before the first axle reaches the detector (thermal drift).

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::ingest::{BatchReport, ChannelBuffer, Verdict};
use crate::estimate::trajectory::{trajectories, Timing};
use crate::layout::LayoutSection;
use crate::pass::{Direction, PassRecording, Side, StrainChannel, TrainMessage};

/// The `[passes]` section: how a pass opens and closes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PassSection {
    /// Samples kept before a pass opens, s.
    pub pre_trigger_s: f64,
    /// A pass closes when its last axle is this far past the last measure point, m.
    pub close_margin_m: f64,
    /// A strain-triggered pass waits this long for its axle message, s, and is then kept
    /// and flagged.
    pub message_wait_s: f64,
    /// Strain above this (µε, after zeroing) opens a pass without an axle message.
    pub trigger_ue: f64,
}

impl Default for PassSection {
    fn default() -> Self {
        PassSection {
            pre_trigger_s: 2.0,
            close_margin_m: 2.0,
            message_wait_s: 10.0,
            trigger_ue: 20.0,
        }
    }
}

/// What opened a pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Trigger {
    /// The speed/axle message came first.
    AxleMessage,
    /// The strain rose over `passes.trigger_ue` before any axle message.
    Strain,
}

impl Trigger {
    pub fn as_str(self) -> &'static str {
        match self {
            Trigger::AxleMessage => "axle-message",
            Trigger::Strain => "strain",
        }
    }
}

/// Why an assembled pass must be looked at.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(tag = "flag", rename_all = "kebab-case")]
pub enum PassFlag {
    /// The channel is missing samples in the window (silent, or a gap).
    MissingSamples {
        point: String,
        side: Side,
        missing: usize,
    },
    /// The strain showed a train but no axle message came within the wait.
    NoAxleMessage,
    /// An axle message came but no channel's strain left the trigger band in its window.
    NoTrainInSignal { peak_ue: f64, trigger_ue: f64 },
    /// The station shut down before the pass was complete.
    Shutdown,
}

impl std::fmt::Display for PassFlag {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PassFlag::MissingSamples {
                point,
                side,
                missing,
            } => write!(f, "{point} {side} is missing {missing} samples"),
            PassFlag::NoAxleMessage => f.write_str("no axle message came"),
            PassFlag::NoTrainInSignal {
                peak_ue,
                trigger_ue,
            } => write!(
                f,
                "no train in the strain: peak {peak_ue:.1} µε, trigger {trigger_ue:.1} µε"
            ),
            PassFlag::Shutdown => f.write_str("the station shut down during the pass"),
        }
    }
}

/// A closed pass.
#[derive(Debug, Clone)]
pub struct AssembledPass {
    /// The channels of the window; with no axle message, `train` is a placeholder with
    /// no axles (its `first_axle_time_ns` the trigger time).
    pub recording: PassRecording,
    /// The same window as received, before each channel's gain and zero: what the pass
    /// recording holds, so that replaying it gives the station the same input.
    pub raw: PassRecording,
    pub flags: Vec<PassFlag>,
    pub trigger: Trigger,
    /// Whether an axle message came.
    pub has_train: bool,
    /// The window, ns since the Unix epoch.
    pub window_start_ns: u64,
    pub window_end_ns: u64,
    /// End of the quiet stretch (first axle at the detector, or the trigger), ns.
    pub quiet_end_ns: u64,
}

struct Channel {
    point: String,
    position: f64,
    side: Side,
    gain: f64,
    zero: f64,
    buffer: ChannelBuffer,
    /// Slowly tracked calibrated baseline for the strain trigger, µε.
    baseline: Option<f64>,
    /// Since when every sample has been inside the trigger band, ns: the trigger is
    /// armed once this is [`ARM_NS`] old, so the tail of a train or a settling
    /// amplifier does not open a pass.
    quiet_since_ns: Option<u64>,
    /// Since when every sample has been outside the band, ns.
    out_since_ns: Option<u64>,
}

/// One channel's window of a closing pass.
enum Cut {
    /// The channel holds no sample of it: flagged as missing all.
    Absent(PassFlag),
    /// Its samples, zeroed on the quiet stretch and scaled, and as received; samples
    /// missing within it flagged; the largest |scaled| value.
    Taken {
        channel: StrainChannel,
        raw: StrainChannel,
        missing: Option<PassFlag>,
        peak: f64,
    },
}

impl Channel {
    /// Its samples over `(start, end, quiet end)` ns of a pass planned over `span`
    /// (start, end) ns, at `rate` Hz.
    fn cut(
        &self,
        (start_ns, end_ns, quiet_end_ns): (u64, u64, u64),
        span: (u64, u64),
        rate: f64,
    ) -> Cut {
        let b = &self.buffer;
        let (Some(k0), Some(k1), Some(kq)) = (
            b.index_at(start_ns),
            b.index_at(end_ns),
            b.index_at(quiet_end_ns),
        ) else {
            return Cut::Absent(PassFlag::MissingSamples {
                point: self.point.clone(),
                side: self.side,
                missing: (span.1.saturating_sub(start_ns) as f64 / (1e9 / rate)) as usize,
            });
        };
        // Samples the history no longer (or never) held at the common start are
        // missing, as are NaN inside the window.
        let planned = k0.max(0) as u64;
        let k0 = planned.max(b.first_index());
        let lost = (k0 - planned) as usize;
        let k1 = k1.max(0) as u64;
        let raw = b.window(k0, k1 + 1);
        let missing = lost + raw.iter().filter(|v| v.is_nan()).count();
        let quiet: Vec<f64> = raw
            [..((kq.max(0) as u64).saturating_sub(k0) as usize).min(raw.len())]
            .iter()
            .copied()
            .filter(|v| !v.is_nan())
            .collect();
        let zero = if quiet.is_empty() {
            self.zero
        } else {
            quiet.iter().sum::<f64>() / quiet.len() as f64
        };
        let samples: Vec<f64> = raw.iter().map(|v| self.gain * (v - zero)).collect();
        let peak = samples
            .iter()
            .filter(|v| !v.is_nan())
            .fold(0.0_f64, |m, v| m.max(v.abs()));
        let channel = StrainChannel {
            point: self.point.clone(),
            position_m: self.position,
            side: self.side,
            sample_rate_hz: rate,
            start_ns: b.time_ns(k0).unwrap_or(span.0),
            samples,
        };
        Cut::Taken {
            raw: StrainChannel {
                point: self.point.clone(),
                samples: raw,
                ..channel
            },
            channel,
            missing: (missing > 0).then(|| PassFlag::MissingSamples {
                point: self.point.clone(),
                side: self.side,
                missing,
            }),
            peak,
        }
    }
}

struct OpenPass {
    id: String,
    train: Option<TrainMessage>,
    /// Content hash of the axle message, once one came.
    train_hash: Option<u64>,
    trigger: Trigger,
    start_ns: u64,
    /// Time of the first axle's detector passage (or the trigger): the quiet stretch
    /// ends here.
    quiet_end_ns: u64,
    end_ns: u64,
    /// Strain-triggered: the last time a channel was outside the trigger band.
    last_active_ns: u64,
}

/// A closed pass with an axle message, remembered so that a resent message is known.
struct ClosedTrain {
    id: String,
    train_id: String,
    hash: u64,
    /// First axle at the detector, and the window's end, ns.
    first_ns: u64,
    end_ns: u64,
}

/// The longest batch a channel takes, s: an amplifier sends batches of milliseconds; a
/// longer one would be taken as that much signal in one go.
pub const MAX_BATCH_S: f64 = 10.0;
/// The highest speed an axle message may give, m/s (540 km/h, beyond any train in
/// service at a weighing site).
pub const MAX_SPEED_MPS: f64 = 150.0;

/// How long a strain-triggered pass runs on after the strain last left the band, ns.
const TRIGGER_HOLD_NS: u64 = 1_000_000_000;
/// Time constant of the trigger baseline, s.
const BASELINE_TAU_S: f64 = 10.0;
/// Quiet time that arms a channel's trigger, ns.
const ARM_NS: u64 = 500_000_000;
/// Time out of band after which a channel's baseline starts again, ns.
const BASELINE_RESET_NS: u64 = 30_000_000_000;

/// The pass assembler of one station.
pub struct PassAssembler {
    station: String,
    rate: f64,
    pre_ns: u64,
    margin_m: f64,
    wait_ns: u64,
    /// Longest pass the history holds, ns.
    max_pass_ns: u64,
    /// How far input times may run ahead of the station clock, ns.
    lead_ns: u64,
    /// How far back the history reaches, ns: older input cannot be used.
    history_ns: u64,
    trigger_ue: f64,
    detector: f64,
    points: Vec<f64>,
    channels: Vec<Channel>,
    open: Vec<OpenPass>,
    /// Closed passes with an axle message, newest last, within the history.
    closed: std::collections::VecDeque<ClosedTrain>,
    next_id: u64,
    /// No trigger before this time: the end of the last closed pass, ns.
    quiet_after_ns: u64,
    opened: Vec<(String, Trigger)>,
}

/// An error in a message the assembler cannot use; the caller logs and counts it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AssemblyError {
    #[error("no channel {point}/{side} at this station")]
    UnknownChannel { point: String, side: Side },
    #[error("axle message: {0}")]
    Message(String),
    #[error("axle message: {0}: an absurd speed")]
    AbsurdSpeed(String),
    /// A time outside what the station clock allows.
    #[error("{0}")]
    Clock(String),
    #[error(
        "a batch of {samples} samples at {rate_hz} Hz spans {seconds:.1} s, more than the \
         {MAX_BATCH_S} s a batch may hold"
    )]
    BatchTooLong {
        samples: usize,
        rate_hz: f64,
        seconds: f64,
    },
    /// An axle message for a window another train's pass already holds.
    #[error(
        "axle message of train {train_id:?} overlaps pass {pass_id} of train {other:?}: two \
         trains cannot pass the measure points at once; the first message is kept"
    )]
    Conflict {
        train_id: String,
        pass_id: String,
        other: String,
    },
}

/// What became of an axle message the assembler took.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TrainTaken {
    /// It opened pass `0`.
    Opened(String),
    /// It joined the strain-triggered pass `0` it explains.
    Joined(String),
    /// The same message again (a resend): pass `0` already has it; nothing changes.
    Duplicate(String),
}

impl TrainTaken {
    /// The pass the message belongs to.
    pub fn pass_id(&self) -> &str {
        match self {
            TrainTaken::Opened(id) | TrainTaken::Joined(id) | TrainTaken::Duplicate(id) => id,
        }
    }
}

impl PassAssembler {
    /// An assembler for the channels of station `station` laid out as `layout`, its
    /// passes opened and closed as `p` says; `max_pass_s` bounds the history kept, and
    /// input times may run `max_lead_s` ahead of the station clock.
    pub fn new(
        station: &str,
        layout: &LayoutSection,
        p: &PassSection,
        max_pass_s: f64,
        max_lead_s: f64,
    ) -> PassAssembler {
        let rate = layout.sample_rate_hz;
        let history_s = p.pre_trigger_s + max_pass_s + p.message_wait_s;
        let capacity = (history_s * rate).ceil() as usize;
        let mut channels = Vec::new();
        for point in &layout.points {
            for side in Side::BOTH {
                let cal = point.calibration(side);
                channels.push(Channel {
                    point: point.id.clone(),
                    position: point.position,
                    side,
                    gain: cal.gain,
                    zero: cal.zero,
                    buffer: ChannelBuffer::new(rate, capacity),
                    baseline: None,
                    quiet_since_ns: None,
                    out_since_ns: None,
                });
            }
        }
        PassAssembler {
            station: station.to_string(),
            rate,
            pre_ns: (p.pre_trigger_s * 1e9) as u64,
            margin_m: p.close_margin_m,
            wait_ns: (p.message_wait_s * 1e9) as u64,
            max_pass_ns: (max_pass_s * 1e9) as u64,
            lead_ns: (max_lead_s * 1e9) as u64,
            history_ns: (history_s * 1e9) as u64,
            trigger_ue: p.trigger_ue,
            detector: layout.detector_position,
            points: layout.points.iter().map(|p| p.position).collect(),
            channels,
            open: Vec::new(),
            closed: std::collections::VecDeque::new(),
            next_id: 1,
            quiet_after_ns: 0,
            opened: Vec::new(),
        }
    }

    /// Pass ids continue from `n` (`<station>-<n>`), e.g. after the store's last pass.
    pub fn set_next_number(&mut self, n: u64) {
        self.next_id = n.max(1);
    }

    /// The number the next pass id takes.
    pub fn next_number(&self) -> u64 {
        self.next_id
    }

    fn new_id(&mut self) -> String {
        let id = format!("{}-{}", self.station, self.next_id);
        self.next_id += 1;
        id
    }

    /// The passes opened since the last call, with what opened them.
    pub fn take_opened(&mut self) -> Vec<(String, Trigger)> {
        std::mem::take(&mut self.opened)
    }

    /// Stores a strain batch of channel `point`/`side`, and opens a pass when its strain
    /// leaves the trigger band outside any pass. The batch must lie within the history
    /// behind the station clock `now_ns` and at most the lead ahead of it.
    pub fn push_strain(
        &mut self,
        point: &str,
        side: Side,
        start_ns: u64,
        rate: f64,
        samples: &[f64],
        now_ns: u64,
    ) -> Result<BatchReport, AssemblyError> {
        let seconds = samples.len() as f64 / rate;
        // (NaN, from a rate of 0 or NaN, is refused too.)
        if seconds.is_nan() || seconds > MAX_BATCH_S {
            return Err(AssemblyError::BatchTooLong {
                samples: samples.len(),
                rate_hz: rate,
                seconds,
            });
        }
        let end_ns = start_ns.saturating_add((seconds * 1e9) as u64);
        self.check_clock("the batch", start_ns, end_ns, now_ns)?;
        let ci = self
            .channels
            .iter()
            .position(|c| c.point == point && c.side == side)
            .ok_or_else(|| AssemblyError::UnknownChannel {
                point: point.into(),
                side,
            })?;
        let report = self.channels[ci].buffer.push(start_ns, rate, samples);
        // The trigger watches the samples appended at the newest end.
        let fresh = match report.verdict {
            Verdict::Accepted | Verdict::Gap { .. } => samples,
            Verdict::Overlap { kept } => &samples[samples.len() - kept..],
            _ => &[][..],
        };
        if !fresh.is_empty() {
            let first_k = samples.len() - fresh.len();
            self.watch(ci, start_ns, first_k, fresh);
        }
        Ok(report)
    }

    /// The strain trigger on new samples of channel `ci`; `first_k` is the index of the
    /// first of them in a batch starting at `start_ns`.
    fn watch(&mut self, ci: usize, start_ns: u64, first_k: usize, fresh: &[f64]) {
        let dt_ns = 1e9 / self.rate;
        let alpha = (1.0 / (self.rate * BASELINE_TAU_S)).min(1.0);
        let band = self.trigger_ue;
        let max_pass = self.max_pass_ns;
        {
            // The baseline starts at the mean of the first batch.
            let c = &mut self.channels[ci];
            if c.baseline.is_none() {
                let finite: Vec<f64> = fresh.iter().copied().filter(|v| v.is_finite()).collect();
                if !finite.is_empty() {
                    let mean = finite.iter().sum::<f64>() / finite.len() as f64;
                    c.baseline = Some(c.gain * (mean - c.zero));
                }
            }
        }
        for (j, &raw) in fresh.iter().enumerate() {
            if !raw.is_finite() {
                continue;
            }
            let t = start_ns + ((first_k + j) as f64 * dt_ns).round() as u64;
            let c = &mut self.channels[ci];
            let v = c.gain * (raw - c.zero);
            let base = *c.baseline.get_or_insert(v);
            let dev = (v - base).abs();
            if dev < 0.5 * band {
                c.baseline = Some(base + alpha * (v - base));
            }
            if dev <= band {
                c.quiet_since_ns.get_or_insert(t);
                c.out_since_ns = None;
                continue;
            }
            // Out of band for longer than any train keeps a channel out (its strain
            // returns between bogies): an offset step, not a train. Start again from here.
            let out = *c.out_since_ns.get_or_insert(t);
            if t.saturating_sub(out) > BASELINE_RESET_NS {
                c.baseline = Some(v);
                c.out_since_ns = None;
                c.quiet_since_ns = Some(t);
                continue;
            }
            let armed = c
                .quiet_since_ns
                .take()
                .is_some_and(|q| t.saturating_sub(q) >= ARM_NS);
            if let Some(p) = self.open.iter_mut().find(|p| {
                t.saturating_add(self.pre_ns) >= p.start_ns && t <= p.end_ns.max(p.last_active_ns)
            }) {
                // A strain pass grows with its strain, up to the longest pass.
                if p.train.is_none() && t.saturating_sub(p.start_ns) < max_pass {
                    p.last_active_ns = p.last_active_ns.max(t);
                    p.end_ns = p.end_ns.max(t.saturating_add(TRIGGER_HOLD_NS));
                }
                continue;
            }
            if !armed || t < self.quiet_after_ns {
                continue;
            }
            let id = self.new_id();
            self.opened.push((id.clone(), Trigger::Strain));
            self.open.push(OpenPass {
                id,
                train: None,
                train_hash: None,
                trigger: Trigger::Strain,
                start_ns: t.saturating_sub(self.pre_ns),
                quiet_end_ns: t,
                end_ns: t.saturating_add(TRIGGER_HOLD_NS),
                last_active_ns: t,
            });
        }
    }

    /// Refuses input spanning `from_ns..to_ns` that ends more than the lead ahead of the
    /// station clock, or ends before the history the station keeps.
    fn check_clock(
        &self,
        what: &str,
        from_ns: u64,
        to_ns: u64,
        now_ns: u64,
    ) -> Result<(), AssemblyError> {
        let s = |ns: u64| ns as f64 * 1e-9;
        if to_ns > now_ns.saturating_add(self.lead_ns) {
            return Err(AssemblyError::Clock(format!(
                "{what} runs to {:.1} s ahead of the station clock, more than \
                 station.max_clock_lead_s = {}",
                s(to_ns - now_ns),
                s(self.lead_ns)
            )));
        }
        if to_ns.saturating_add(self.history_ns) < now_ns {
            return Err(AssemblyError::Clock(format!(
                "{what} starts {:.1} s before the station clock, older than the {:.0} s of \
                 history the station keeps",
                s(now_ns.saturating_sub(from_ns)),
                s(self.history_ns)
            )));
        }
        Ok(())
    }

    /// Takes an axle message at station clock `now_ns`: a resend of a message already
    /// taken changes nothing; one for a window another train's pass holds is refused;
    /// else it joins the strain-triggered pass it explains, or opens a pass.
    pub fn push_train(
        &mut self,
        msg: TrainMessage,
        now_ns: u64,
    ) -> Result<TrainTaken, AssemblyError> {
        let first = msg.first_axle_time_ns;
        self.check_clock("the first axle's time", first, first, now_ns)?;
        let speeds =
            std::iter::once(msg.speed_mps).chain(msg.axle_speeds_mps.iter().flatten().copied());
        if let Some(v) = speeds.into_iter().find(|v| v.abs() > MAX_SPEED_MPS) {
            return Err(AssemblyError::AbsurdSpeed(format!(
                "{v} m/s is beyond the {MAX_SPEED_MPS} m/s of any train"
            )));
        }
        let traj = trajectories(&msg, Timing::PerAxle)
            .map_err(|e| AssemblyError::Message(e.to_string()))?;
        let last = traj
            .last()
            .ok_or_else(|| AssemblyError::Message("no axles".into()))?;
        // The last axle `margin` past the last point it reaches, from the first axle's
        // detector time.
        let t_end = self
            .points
            .iter()
            .filter_map(|&x| last.time_past(x, self.margin_m))
            .fold(f64::NEG_INFINITY, f64::max);
        if t_end == f64::NEG_INFINITY {
            return Err(AssemblyError::Message(
                "the last axle stops before the measure points".into(),
            ));
        }
        let max_s = self.max_pass_ns as f64 * 1e-9;
        if !(t_end.is_finite() && t_end > 0.0 && t_end <= max_s) {
            return Err(AssemblyError::AbsurdSpeed(format!(
                "the train would take {t_end:.1} s to pass, more than station.max_pass_s = {max_s}"
            )));
        }
        let end = first.saturating_add((t_end * 1e9) as u64);
        let hash = message_hash(&msg);
        self.forget_closed(now_ns);
        if let Some(known) = self.known_train(&msg, hash, first, end) {
            return known;
        }
        // The window keeps the pre-trigger, but not the previous train.
        let start = first
            .saturating_sub(self.pre_ns)
            .max(self.previous_end(first));
        // A strain-triggered pass whose trigger lies in this train's window is this train.
        if let Some(p) = self.open.iter_mut().find(|p| {
            p.train.is_none() && p.quiet_end_ns + self.pre_ns >= start && p.quiet_end_ns <= end
        }) {
            p.start_ns = p.start_ns.min(start);
            p.quiet_end_ns = p.quiet_end_ns.min(first);
            p.end_ns = end;
            p.train = Some(msg);
            p.train_hash = Some(hash);
            return Ok(TrainTaken::Joined(p.id.clone()));
        }
        let id = self.new_id();
        self.opened.push((id.clone(), Trigger::AxleMessage));
        self.open.push(OpenPass {
            id: id.clone(),
            train: Some(msg),
            train_hash: Some(hash),
            trigger: Trigger::AxleMessage,
            start_ns: start,
            quiet_end_ns: first,
            end_ns: end,
            last_active_ns: first,
        });
        Ok(TrainTaken::Opened(id))
    }

    /// The message again (same content: a resend), or another train in a window a pass
    /// already holds (open, or closed within the history).
    fn known_train(
        &self,
        msg: &TrainMessage,
        hash: u64,
        first: u64,
        end: u64,
    ) -> Option<Result<TrainTaken, AssemblyError>> {
        let open = self.open.iter().filter_map(|p| {
            let t = p.train.as_ref()?;
            Some((&p.id, &t.train_id, p.train_hash?, p.quiet_end_ns, p.end_ns))
        });
        let closed = self
            .closed
            .iter()
            .map(|c| (&c.id, &c.train_id, c.hash, c.first_ns, c.end_ns));
        for (id, train_id, h, f, e) in open.chain(closed) {
            if h == hash {
                return Some(Ok(TrainTaken::Duplicate(id.clone())));
            }
            if first < e && f < end {
                return Some(Err(AssemblyError::Conflict {
                    train_id: msg.train_id.clone(),
                    pass_id: id.clone(),
                    other: train_id.clone(),
                }));
            }
        }
        None
    }

    /// The latest end of a pass (open with a message, or closed) before `first`, ns.
    fn previous_end(&self, first: u64) -> u64 {
        let open = self
            .open
            .iter()
            .filter(|p| p.train.is_some())
            .map(|p| p.end_ns);
        let closed = self.closed.iter().map(|c| c.end_ns);
        open.chain(closed)
            .chain([self.quiet_after_ns])
            .filter(|&e| e <= first)
            .max()
            .unwrap_or(0)
    }

    /// Forgets the closed passes older than the history.
    fn forget_closed(&mut self, now_ns: u64) {
        while self
            .closed
            .front()
            .is_some_and(|c| c.end_ns.saturating_add(self.history_ns) < now_ns)
        {
            self.closed.pop_front();
        }
    }

    /// Closes every pass whose window is complete, or whose wait has run out at `now_ns`.
    pub fn poll(&mut self, now_ns: u64) -> Vec<AssembledPass> {
        // Holes before every open window (or, with none open, before the pre-trigger)
        // are missing for good as far as any pass is concerned.
        let keep_from = self
            .open
            .iter()
            .map(|p| p.start_ns)
            .min()
            .unwrap_or(now_ns.saturating_sub(self.pre_ns));
        for c in &mut self.channels {
            if let Some(k) = c.buffer.index_at(keep_from) {
                c.buffer.settle_before(k.max(0) as u64);
            }
        }
        let mut done = Vec::new();
        let mut k = 0;
        let period = (1e9 / self.rate).ceil() as u64;
        while k < self.open.len() {
            let p = &self.open[k];
            // Complete once every channel holds every sample to the window's end (its
            // history, without a hole, reaches one sample period past it).
            let complete = p.train.is_some()
                && self.channels.iter().all(|c| {
                    c.buffer
                        .filled_end_time_ns()
                        .is_some_and(|t| t >= p.end_ns.saturating_add(period))
                });
            if complete || now_ns >= p.end_ns.saturating_add(self.wait_ns) {
                let p = self.open.remove(k);
                done.push(self.assemble(p, None));
            } else {
                k += 1;
            }
        }
        done
    }

    /// Closes every open pass as it stands (at shutdown), flagged.
    pub fn flush(&mut self) -> Vec<AssembledPass> {
        let open = std::mem::take(&mut self.open);
        open.into_iter()
            .map(|p| self.assemble(p, Some(PassFlag::Shutdown)))
            .collect()
    }

    fn assemble(&mut self, p: OpenPass, extra: Option<PassFlag>) -> AssembledPass {
        self.quiet_after_ns = self.quiet_after_ns.max(p.end_ns);
        if let (Some(t), Some(hash)) = (&p.train, p.train_hash) {
            self.closed.push_back(ClosedTrain {
                id: p.id.clone(),
                train_id: t.train_id.clone(),
                hash,
                first_ns: p.quiet_end_ns,
                end_ns: p.end_ns,
            });
        }
        let mut flags: Vec<PassFlag> = extra.into_iter().collect();
        let mut channels = Vec::new();
        let mut raw_channels = Vec::new();
        let mut peak = 0.0_f64;
        let window = (self.window_start(&p), self.window_end(&p), p.quiet_end_ns);
        let (start_ns, end_ns) = (window.0, window.1);
        // Each channel's window, a channel a task on both cores; taken in the channels'
        // order.
        let cuts: Vec<Cut> = {
            use rayon::prelude::*;
            let (rate, planned) = (self.rate, (p.start_ns, p.end_ns));
            self.channels
                .par_iter()
                .map(|c| c.cut(window, planned, rate))
                .collect()
        };
        for cut in cuts {
            match cut {
                Cut::Absent(flag) => flags.push(flag),
                Cut::Taken {
                    channel,
                    raw,
                    missing,
                    peak: of_channel,
                } => {
                    flags.extend(missing);
                    peak = peak.max(of_channel);
                    channels.push(channel);
                    raw_channels.push(raw);
                }
            }
        }
        let has_train = p.train.is_some();
        if !has_train {
            flags.push(PassFlag::NoAxleMessage);
        } else if !channels.is_empty() && peak <= self.trigger_ue {
            flags.push(PassFlag::NoTrainInSignal {
                peak_ue: peak,
                trigger_ue: self.trigger_ue,
            });
        }
        let train = p.train.unwrap_or_else(|| TrainMessage {
            train_id: String::new(),
            speed_mps: 0.0,
            direction: Direction::Up,
            reference_position_m: self.detector,
            first_axle_time_ns: p.quiet_end_ns,
            axle_distances_m: Vec::new(),
            axle_times_ns: None,
            axle_speeds_mps: None,
            vehicles: None,
            detectors: None,
        });
        let recording = PassRecording {
            station: self.station.clone(),
            pass_id: p.id,
            channels,
            train,
            truth: None,
        };
        // Not `..recording.clone()`: that copies the scaled channels only to drop them.
        let raw = PassRecording {
            station: recording.station.clone(),
            pass_id: recording.pass_id.clone(),
            channels: raw_channels,
            train: recording.train.clone(),
            truth: None,
        };
        AssembledPass {
            raw,
            recording,
            flags,
            trigger: p.trigger,
            has_train,
            window_start_ns: start_ns,
            window_end_ns: end_ns,
            quiet_end_ns: p.quiet_end_ns,
        }
    }

    /// Where the window of `p` ends: at its planned end, or, for a strain-triggered pass
    /// closed while every stream had stopped before that end (a replayed pass, amplifiers
    /// switched off), at the last sample any of them sent: the samples never sent are not
    /// missing from a channel, there were none. A channel that stopped before the others
    /// still misses its samples to their end.
    fn window_end(&self, p: &OpenPass) -> u64 {
        if p.train.is_some() {
            return p.end_ns;
        }
        let period = (1e9 / self.rate).ceil() as u64;
        let latest = self
            .channels
            .iter()
            .filter_map(|c| c.buffer.filled_end_time_ns())
            .max();
        match latest {
            Some(e) if e < p.end_ns && e > p.start_ns.saturating_add(period) => e - period,
            _ => p.end_ns,
        }
    }

    /// Where the window of `p` starts on every channel: at its planned start, or later
    /// where a channel's history begins or a gap before the pass ends, if that is before
    /// the quiet stretch ends (only what is missing after that is a fault). One start
    /// for all channels, so that the two rails of a point stay aligned.
    fn window_start(&self, p: &OpenPass) -> u64 {
        let mut start = p.start_ns;
        for c in &self.channels {
            let b = &c.buffer;
            let (Some(k0), Some(kq), Some(k1)) = (
                b.index_at(p.start_ns),
                b.index_at(p.quiet_end_ns),
                b.index_at(p.end_ns),
            ) else {
                continue;
            };
            let k0 = (k0.max(0) as u64).max(b.first_index());
            // Within the history: a channel silent since before the pass is missing
            // samples (and flagged), not a reason to cut the others' quiet stretch.
            let kq = (kq.max(0) as u64).min(k1.max(0) as u64).min(b.end());
            let k = (k0..kq)
                .rev()
                .find(|&k| b.sample(k).is_nan())
                .map_or(k0, |k| k + 1);
            if let Some(t) = b.time_ns(k) {
                start = start.max(t.min(p.quiet_end_ns));
            }
        }
        start
    }

    /// Passes still waiting for samples.
    pub fn open_passes(&self) -> usize {
        self.open.len()
    }

    /// Time just past the newest sample of channel `k` (in configuration order: each
    /// point's left, then right).
    pub fn channel_end(&self, k: usize) -> Option<u64> {
        self.channels.get(k).and_then(|c| c.buffer.end_time_ns())
    }
}

/// Content hash of an axle message: a resend has the same.
fn message_hash(msg: &TrainMessage) -> u64 {
    crate::estimate::basis::fnv1a(&serde_json::to_vec(msg).unwrap_or_default())
}
