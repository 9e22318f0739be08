//! What the station observes, as one type: every [`Event`] is logged through `tracing`
//! and counted in the station's [`Metrics`], which `/metrics` renders in the Prometheus
//! text format.
//!
//! The registry is per station (not a process-global recorder), so that several
//! stations in one process, as in the tests, count on their own. Every update wakes
//! whoever waits on a counter ([`Metrics::wait_for`]), so that an observer waits on the
//! events themselves rather than polling.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use thiserror::Error;
use tokio::sync::Notify;

/// Why an input message was rejected (the `reason` label of
/// `railwim_messages_rejected_total`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum RejectReason {
    /// The payload's Zenoh encoding is not `application/json`.
    Encoding,
    /// The payload is not the documented JSON.
    Malformed,
    /// The payload contradicts its key (another point, side or station).
    Mismatch,
    /// Sample rate or time grid other than the channel's.
    Grid,
    /// Older than the channel's history.
    Stale,
    /// An axle message the station cannot use (no axles, inconsistent arrays).
    BadTrain,
    /// An axle message whose speed is impossible at a WIM site.
    AbsurdSpeed,
    /// The station's input queue was full.
    Overflow,
    /// A time further ahead of the station clock than `station.max_clock_lead_s`, or
    /// older than the history the station keeps.
    Clock,
    /// A strain batch longer than a batch may be (`MAX_BATCH_S`).
    Oversized,
    /// An axle message for a window another train's pass already holds.
    Conflict,
}

impl RejectReason {
    pub fn as_str(self) -> &'static str {
        match self {
            RejectReason::Encoding => "encoding",
            RejectReason::Malformed => "malformed",
            RejectReason::Mismatch => "mismatch",
            RejectReason::Grid => "grid",
            RejectReason::Stale => "stale",
            RejectReason::BadTrain => "bad-train",
            RejectReason::AbsurdSpeed => "absurd-speed",
            RejectReason::Overflow => "overflow",
            RejectReason::Clock => "clock",
            RejectReason::Oversized => "oversized",
            RejectReason::Conflict => "conflict",
        }
    }
}

/// One observable thing that happened in the station.
#[derive(Debug)]
pub enum Event<'a> {
    /// A strain batch was taken into a channel's history.
    BatchAccepted { key: &'a str, samples: usize },
    /// A strain or axle message was rejected.
    MessageRejected {
        key: &'a str,
        reason: RejectReason,
        detail: &'a str,
    },
    /// Samples that were NaN or infinite, kept as missing.
    NonFiniteSamples { key: &'a str, count: usize },
    /// A batch started after the channel's end: `missing` samples are missing.
    Gap { key: &'a str, missing: u64 },
    /// A batch that overlaps held samples; `kept` new samples past the history.
    Overlap { key: &'a str, kept: usize },
    /// A batch identical to held samples.
    Duplicate { key: &'a str },
    /// A batch that filled samples missing from a gap.
    Late { key: &'a str },
    /// An axle message was taken.
    TrainAccepted { train_id: &'a str, axles: usize },
    /// An axle message that pass `pass_id` already has (a resend): dropped.
    TrainDuplicate { train_id: &'a str, pass_id: &'a str },
    /// A pass opened, on an axle message or a strain trigger.
    PassOpened {
        pass_id: &'a str,
        trigger: &'static str,
    },
    /// A pass closed; `flags` counts its assembly flags.
    PassClosed { pass_id: &'a str, flags: usize },
    /// A pass was weighed and its result published.
    PassPublished {
        pass_id: &'a str,
        status: &'a str,
        estimate_s: f64,
        latency_s: f64,
    },
    /// A pass could not be weighed (it is stored and published as not weighed).
    PassNotWeighed { pass_id: &'a str, reason: &'a str },
    /// An alarm was raised.
    AlarmRaised {
        pass_id: &'a str,
        kind: &'a str,
        detail: &'a str,
    },
    /// A pass recording was written.
    RecordingWritten { pass_id: &'a str, bytes: u64 },
    /// Something the station could not do with data it already holds (store, record or
    /// publish); the data is kept where it can be.
    OutputFailed {
        what: &'static str,
        pass_id: &'a str,
        error: &'a str,
    },
    /// Recordings deleted by the retention rule.
    RecordingsExpired { files: usize, bytes: u64 },
    /// A channel's tracked sensitivity moved on a reference vehicle.
    GainDrift {
        pass_id: &'a str,
        point: &'a str,
        side: &'a str,
        observed: f64,
        before: f64,
        after: f64,
    },
}

impl Event<'_> {
    /// Logs the event and counts it.
    pub fn emit(&self, m: &Metrics) {
        use tracing::{debug, info, warn};
        match *self {
            Event::BatchAccepted { key, samples } => {
                m.add(
                    "railwim_samples_in_total",
                    &[("channel", key)],
                    samples as u64,
                );
                m.add("railwim_batches_in_total", &[("channel", key)], 1);
            }
            Event::MessageRejected {
                key,
                reason,
                detail,
            } => {
                warn!(key, reason = reason.as_str(), detail, "message rejected");
                m.add(
                    "railwim_messages_rejected_total",
                    &[("reason", reason.as_str())],
                    1,
                );
            }
            Event::NonFiniteSamples { key, count } => {
                warn!(key, count, "non-finite samples kept as missing");
                m.add(
                    "railwim_samples_non_finite_total",
                    &[("channel", key)],
                    count as u64,
                );
            }
            Event::Gap { key, missing } => {
                warn!(key, missing, "gap in a channel");
                m.add(
                    "railwim_samples_missing_total",
                    &[("channel", key)],
                    missing,
                );
            }
            Event::Overlap { key, kept } => {
                warn!(key, kept, "overlapping batch: held samples kept");
                m.add("railwim_batches_irregular_total", &[("kind", "overlap")], 1);
            }
            Event::Duplicate { key } => {
                debug!(key, "duplicate batch");
                m.add(
                    "railwim_batches_irregular_total",
                    &[("kind", "duplicate")],
                    1,
                );
            }
            Event::Late { key } => {
                debug!(key, "late batch filled a gap");
                m.add("railwim_batches_irregular_total", &[("kind", "late")], 1);
            }
            Event::TrainAccepted { train_id, axles } => {
                info!(train_id, axles, "axle message");
                m.add("railwim_trains_in_total", &[], 1);
            }
            Event::TrainDuplicate { train_id, pass_id } => {
                info!(train_id, pass_id, "axle message again: already taken");
                m.add("railwim_trains_duplicate_total", &[], 1);
            }
            Event::PassOpened { pass_id, trigger } => {
                info!(pass_id, trigger, "pass opened");
                m.add("railwim_passes_opened_total", &[("trigger", trigger)], 1);
            }
            Event::PassClosed { pass_id, flags } => {
                info!(pass_id, flags, "pass closed");
            }
            Event::PassPublished {
                pass_id,
                status,
                estimate_s,
                latency_s,
            } => {
                info!(
                    pass_id,
                    status,
                    estimate_ms = estimate_s * 1e3,
                    latency_ms = latency_s * 1e3,
                    "pass published"
                );
                m.add("railwim_passes_total", &[("status", status)], 1);
                m.observe("railwim_estimate_seconds", estimate_s);
                m.observe("railwim_pass_latency_seconds", latency_s);
            }
            Event::PassNotWeighed { pass_id, reason } => {
                warn!(pass_id, reason, "pass not weighed");
            }
            Event::AlarmRaised {
                pass_id,
                kind,
                detail,
            } => {
                warn!(pass_id, kind, detail, "alarm");
                m.add("railwim_alarms_total", &[("kind", kind)], 1);
            }
            Event::RecordingWritten { pass_id, bytes } => {
                info!(pass_id, bytes, "recording written");
                m.add("railwim_recordings_written_total", &[], 1);
                m.add("railwim_recording_bytes_total", &[], bytes);
            }
            Event::OutputFailed {
                what,
                pass_id,
                error,
            } => {
                tracing::error!(what, pass_id, error, "output failed");
                m.add("railwim_output_failures_total", &[("what", what)], 1);
            }
            Event::RecordingsExpired { files, bytes } => {
                info!(files, bytes, "recordings expired");
                m.add("railwim_recordings_expired_total", &[], files as u64);
            }
            Event::GainDrift {
                pass_id,
                point,
                side,
                observed,
                before,
                after,
            } => {
                info!(
                    pass_id,
                    point, side, observed, before, after, "channel sensitivity followed"
                );
                let channel = format!("{point}/{side}");
                m.add("railwim_drift_updates_total", &[("channel", &channel)], 1);
            }
        }
    }
}

/// Help text of every metric, in the order `/metrics` lists them.
const HELP: &[(&str, &str, &str)] = &[
    ("railwim_samples_in_total", "counter", "Strain samples taken in, by channel."),
    ("railwim_batches_in_total", "counter", "Strain batches taken in, by channel."),
    ("railwim_messages_rejected_total", "counter", "Input messages rejected, by reason."),
    ("railwim_samples_non_finite_total", "counter", "NaN or infinite samples, kept as missing, by channel."),
    ("railwim_samples_missing_total", "counter", "Samples missing from gaps, by channel."),
    ("railwim_batches_irregular_total", "counter", "Overlapping, duplicated or late batches."),
    ("railwim_input_dropped_total", "counter", "Input messages dropped because the station's queue was full."),
    ("railwim_trains_in_total", "counter", "Axle messages taken in."),
    ("railwim_passes_opened_total", "counter", "Passes opened, by trigger."),
    ("railwim_passes_total", "counter", "Passes published, by status."),
    ("railwim_alarms_total", "counter", "Alarms raised, by kind."),
    ("railwim_recordings_written_total", "counter", "Pass recordings written."),
    ("railwim_recording_bytes_total", "counter", "Bytes of pass recordings written."),
    ("railwim_recordings_expired_total", "counter", "Recordings deleted by retention."),
    ("railwim_output_failures_total", "counter", "Failures to store, record or publish, by output."),
    ("railwim_drift_updates_total", "counter", "Channel sensitivities followed on reference vehicles, by channel."),
    ("railwim_estimate_seconds", "histogram", "Time to weigh a pass."),
    ("railwim_pass_latency_seconds", "histogram", "From a pass's window end (its last axle the close margin past the last measure point) on the station clock to its result published."),
    ("railwim_open_passes", "gauge", "Passes waiting for samples."),
    ("railwim_uptime_seconds", "gauge", "Seconds since the station started."),
];

/// Histogram bucket bounds, s.
const BUCKETS: [f64; 12] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5,
];

#[derive(Default, Clone)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

type Labels = Vec<(&'static str, String)>;

#[derive(Default)]
struct Registry {
    counters: BTreeMap<(&'static str, Labels), u64>,
    gauges: BTreeMap<&'static str, f64>,
    histograms: BTreeMap<&'static str, Histogram>,
}

/// The station's counters, gauges and histograms: a shared handle (clones count in the
/// same registry).
#[derive(Default, Clone)]
pub struct Metrics {
    inner: Arc<Shared>,
}

#[derive(Default)]
struct Shared {
    registry: Mutex<Registry>,
    /// Woken on every update, for [`Metrics::wait_for`].
    changed: Notify,
}

/// A counter that did not reach its value within the wait's bound.
#[derive(Debug, Clone, Error)]
#[error("{name}{labels:?} is {got} after {timeout:?}, short of the {at_least} waited for")]
pub struct WaitTimeout {
    pub name: String,
    pub labels: Vec<(String, String)>,
    pub at_least: u64,
    pub got: u64,
    pub timeout: Duration,
}

impl Metrics {
    pub fn new() -> Metrics {
        Metrics::default()
    }

    fn registry(&self) -> std::sync::MutexGuard<'_, Registry> {
        // A panic elsewhere must not take the counters with it.
        self.inner
            .registry
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// Wakes the waiters after an update (the registry's lock is released by then).
    fn changed(&self) {
        self.inner.changed.notify_waiters();
    }

    /// Adds `by` to a counter.
    pub fn add(&self, name: &'static str, labels: &[(&'static str, &str)], by: u64) {
        let labels: Labels = labels.iter().map(|(k, v)| (*k, v.to_string())).collect();
        *self.registry().counters.entry((name, labels)).or_default() += by;
        self.changed();
    }

    /// Sets a gauge.
    pub fn set(&self, name: &'static str, value: f64) {
        self.registry().gauges.insert(name, value);
        self.changed();
    }

    /// Records an observation in a histogram.
    pub fn observe(&self, name: &'static str, value: f64) {
        let mut r = self.registry();
        let h = r.histograms.entry(name).or_default();
        for (c, b) in h.counts.iter_mut().zip(BUCKETS) {
            if value <= b {
                *c += 1;
            }
        }
        h.count += 1;
        h.sum += value;
        drop(r);
        self.changed();
    }

    /// A counter's value summed over the labels that match `labels`.
    pub fn counter(&self, name: &str, labels: &[(&str, &str)]) -> u64 {
        self.registry()
            .counters
            .iter()
            .filter(|((n, l), _)| {
                *n == name
                    && labels
                        .iter()
                        .all(|(k, v)| l.iter().any(|(lk, lv)| lk == k && lv == v))
            })
            .map(|(_, v)| *v)
            .sum()
    }

    /// Waits until a counter (summed over the labels that match `labels`, as in
    /// [`Metrics::counter`]) reaches `at_least`, and gives its value then; re-checked on
    /// every update of the registry, never polled. Past `timeout`, the counter as it is.
    pub async fn wait_for(
        &self,
        name: &str,
        labels: &[(&str, &str)],
        at_least: u64,
        timeout: Duration,
    ) -> Result<u64, WaitTimeout> {
        let reached = async {
            loop {
                // Registered before the check, so that no update falls between the two.
                let notified = self.inner.changed.notified();
                tokio::pin!(notified);
                notified.as_mut().enable();
                let v = self.counter(name, labels);
                if v >= at_least {
                    return v;
                }
                notified.await;
            }
        };
        tokio::time::timeout(timeout, reached)
            .await
            .map_err(|_| WaitTimeout {
                name: name.to_string(),
                labels: labels
                    .iter()
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect(),
                at_least,
                got: self.counter(name, labels),
                timeout,
            })
    }

    /// Every counter, named with its labels as the exposition writes them
    /// (`name{key="value"}`), in name order.
    pub fn counters(&self) -> Vec<(String, u64)> {
        self.registry()
            .counters
            .iter()
            .map(|((name, labels), v)| {
                let labels: Vec<String> =
                    labels.iter().map(|(k, v)| format!("{k}=\"{v}\"")).collect();
                let name = if labels.is_empty() {
                    name.to_string()
                } else {
                    format!("{name}{{{}}}", labels.join(","))
                };
                (name, *v)
            })
            .collect()
    }

    /// The Prometheus text exposition (format 0.0.4).
    pub fn render(&self) -> String {
        let r = self.registry();
        let mut out = String::new();
        for &(name, kind, help) in HELP {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
            match kind {
                "counter" => {
                    let mut any = false;
                    for ((n, labels), v) in &r.counters {
                        if *n == name {
                            any = true;
                            let _ = writeln!(out, "{name}{} {v}", label_text(labels));
                        }
                    }
                    if !any {
                        let _ = writeln!(out, "{name} 0");
                    }
                }
                "gauge" => {
                    let v = r.gauges.get(name).copied().unwrap_or(0.0);
                    let _ = writeln!(out, "{name} {v}");
                }
                _ => {
                    let h = r.histograms.get(name).cloned().unwrap_or_default();
                    for (c, b) in h.counts.iter().zip(BUCKETS) {
                        let le = format!("{b}");
                        let _ = writeln!(out, "{name}_bucket{{le=\"{le}\"}} {c}");
                    }
                    let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {}", h.count);
                    let _ = writeln!(out, "{name}_sum {}\n{name}_count {}", h.sum, h.count);
                }
            }
        }
        out
    }
}

fn label_text(labels: &Labels) -> String {
    let parts: Vec<String> = labels
        .iter()
        .map(|(k, v)| format!("{k}=\"{}\"", escape(v)))
        .collect();
    if parts.is_empty() {
        String::new()
    } else {
        format!("{{{}}}", parts.join(","))
    }
}

fn escape(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_histograms_and_gauges_render_as_prometheus_text() {
        let m = Metrics::new();
        Event::MessageRejected {
            key: "wim/x/train",
            reason: RejectReason::Malformed,
            detail: "eof",
        }
        .emit(&m);
        Event::BatchAccepted {
            key: "a\"b",
            samples: 100,
        }
        .emit(&m);
        m.observe("railwim_estimate_seconds", 0.003);
        m.set("railwim_open_passes", 2.0);
        let text = m.render();
        assert!(text.contains("railwim_messages_rejected_total{reason=\"malformed\"} 1"));
        assert!(text.contains("railwim_samples_in_total{channel=\"a\\\"b\"} 100"));
        assert!(text.contains("railwim_estimate_seconds_bucket{le=\"0.0025\"} 0"));
        assert!(text.contains("railwim_estimate_seconds_bucket{le=\"0.005\"} 1"));
        assert!(text.contains("railwim_estimate_seconds_count 1"));
        assert!(text.contains("railwim_open_passes 2"));
        assert!(text.contains("railwim_alarms_total 0"));
        assert_eq!(
            m.counter(
                "railwim_messages_rejected_total",
                &[("reason", "malformed")]
            ),
            1
        );
        assert_eq!(m.counter("railwim_messages_rejected_total", &[]), 1);
    }

    #[tokio::test]
    async fn a_wait_for_a_counter_ends_on_the_update_that_reaches_it_or_at_its_bound() {
        let m = Metrics::new();
        let writer = m.clone();
        let waiter = tokio::spawn({
            let m = m.clone();
            async move {
                m.wait_for(
                    "railwim_passes_total",
                    &[("status", "weighed")],
                    2,
                    Duration::from_secs(30),
                )
                .await
            }
        });
        // Counted in the shared registry, from another handle: other labels do not count.
        writer.add("railwim_passes_total", &[("status", "flagged")], 1);
        writer.add("railwim_passes_total", &[("status", "weighed")], 1);
        writer.add("railwim_passes_total", &[("status", "weighed")], 1);
        assert_eq!(waiter.await.unwrap().unwrap(), 2);
        // Already reached: at once.
        assert_eq!(
            m.wait_for("railwim_passes_total", &[], 3, Duration::ZERO)
                .await
                .unwrap(),
            3
        );
        // Never reached: an error at the bound, with the value it got to.
        let e = m
            .wait_for(
                "railwim_passes_total",
                &[("status", "weighed")],
                5,
                Duration::from_millis(50),
            )
            .await
            .unwrap_err();
        assert_eq!((e.at_least, e.got), (5, 2));
        assert!(e.to_string().contains("railwim_passes_total"), "{e}");
    }
}
