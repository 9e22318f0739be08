//! Ingest of one strain channel: batches from the amplifier become one continuous,
//! bounded history of samples on the channel's own sample clock.
//!
//! Every batch is placed by its start time on the grid `k = (t − t_first)·rate`, so the
//! channel's samples are addressed by index, not by arrival order. What the network can
//! do to a stream is classified, never silently absorbed:
//! - a **duplicate** (every sample already held, same values) is dropped;
//! - an **overlap** keeps the samples already held and appends the rest;
//! - a batch **out of order** (entirely before the newest sample, into a hole) fills the
//!   hole it belongs to; one older than the history is rejected;
//! - a **gap** (a batch starting after the next expected sample) leaves missing samples
//!   as NaN and is reported with its length;
//! - **non-finite** samples are stored as NaN (missing) and counted;
//! - a batch at another **rate**, or off the sample grid by more than a quarter sample,
//!   is rejected.
//!
//! The history is a ring of `capacity` samples (the pre-trigger plus the longest pass
//! plus the message wait), allocated and filled when the channel is made, so that the
//! station's memory does not grow with the time it runs. Samples are kept as f32 (seven
//! significant digits, far below the noise of any strain gauge); a missing sample is a
//! NaN, and a sample not yet received (the hole a gap leaves, which a late batch may
//! still fill) is a NaN of its own, so that a pass waits for it.

use serde::Serialize;

/// What happened to one batch.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "verdict", rename_all = "kebab-case")]
pub enum Verdict {
    /// Appended in sequence.
    Accepted,
    /// Accepted after a gap of `missing` samples (held as not yet received).
    Gap { missing: u64 },
    /// Part of the batch was already held: `kept` new samples appended.
    Overlap { kept: usize },
    /// Filled `filled` samples of a hole behind the newest sample.
    Late { filled: usize },
    /// Every sample already held: dropped.
    Duplicate,
    /// Rejected: older than the history, at another rate, or off the sample grid.
    Rejected { reason: &'static str },
}

/// The verdict plus the count of non-finite samples the batch carried.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BatchReport {
    pub verdict: Verdict,
    pub non_finite: usize,
}

impl BatchReport {
    /// Samples of the batch the channel took.
    pub fn taken(&self, len: usize) -> usize {
        match self.verdict {
            Verdict::Accepted | Verdict::Gap { .. } => len,
            Verdict::Overlap { kept } => kept,
            Verdict::Late { filled } => filled,
            Verdict::Duplicate | Verdict::Rejected { .. } => 0,
        }
    }
}

/// A sample the amplifier sent as missing (or not finite).
const MISSING: u32 = 0x7fc0_0000;
/// A sample not yet received: a hole behind a gap.
const HOLE: u32 = 0x7fc0_0001;

/// One channel's recent history.
#[derive(Debug, Clone)]
pub struct ChannelBuffer {
    rate: f64,
    /// Time of sample index 0 (a history's length before the first batch), ns.
    origin_ns: Option<u64>,
    /// Index of the oldest sample held.
    first: u64,
    /// Samples held: indices `first..first + len`.
    len: usize,
    /// Sample `k` lives in `ring[k % ring.len()]`.
    ring: Vec<f32>,
    /// Every sample before this index has been received (none is a hole).
    filled_to: u64,
}

impl ChannelBuffer {
    /// A channel at `rate` Hz holding at most `capacity` samples, allocated now.
    pub fn new(rate: f64, capacity: usize) -> ChannelBuffer {
        ChannelBuffer {
            rate,
            origin_ns: None,
            first: 0,
            len: 0,
            ring: vec![f32::from_bits(HOLE); capacity.max(1)],
            filled_to: 0,
        }
    }

    pub fn rate(&self) -> f64 {
        self.rate
    }

    /// The most samples the history holds.
    pub fn capacity(&self) -> usize {
        self.ring.len()
    }

    /// Index of the oldest sample held.
    pub fn first_index(&self) -> u64 {
        self.first
    }

    /// Index one past the newest sample.
    pub fn end(&self) -> u64 {
        self.first + self.len as u64
    }

    /// Time of sample `k`, ns.
    pub fn time_ns(&self, k: u64) -> Option<u64> {
        let o = self.origin_ns?;
        Some(o.saturating_add((k as f64 * 1e9 / self.rate).round() as u64))
    }

    /// Time just past the newest sample, ns (None before the first batch).
    pub fn end_time_ns(&self) -> Option<u64> {
        self.time_ns(self.end())
    }

    /// Time just past the samples received without a hole, ns: a window ending before
    /// it has every sample it will get.
    pub fn filled_end_time_ns(&self) -> Option<u64> {
        self.time_ns(self.filled_to)
    }

    fn slot(&self, k: u64) -> usize {
        (k % self.ring.len() as u64) as usize
    }

    fn bits(&self, k: u64) -> u32 {
        self.ring[self.slot(k)].to_bits()
    }

    /// Appends one sample at index `end()`, dropping the oldest when full.
    fn append(&mut self, bits: u32) {
        let k = self.end();
        let s = self.slot(k);
        self.ring[s] = f32::from_bits(bits);
        if self.len == self.ring.len() {
            self.first += 1;
        } else {
            self.len += 1;
        }
    }

    /// Moves the oldest index back to `k`, the samples before the old one not yet
    /// received. The caller checks that the history holds them.
    fn extend_back(&mut self, k: u64) {
        for j in k..self.first {
            let s = self.slot(j);
            self.ring[s] = f32::from_bits(HOLE);
        }
        self.len += (self.first - k) as usize;
        self.first = k;
        self.filled_to = k;
    }

    /// Stops waiting for the holes before index `k`: no pass needs them (a batch lost
    /// for good must not hold up the passes after it).
    pub fn settle_before(&mut self, k: u64) {
        if k > self.filled_to {
            self.filled_to = k.min(self.end());
            self.advance_filled();
        }
    }

    /// Moves `filled_to` past every received sample.
    fn advance_filled(&mut self) {
        self.filled_to = self.filled_to.max(self.first);
        while self.filled_to < self.end() && self.bits(self.filled_to) != HOLE {
            self.filled_to += 1;
        }
    }

    /// Places a batch starting at `start_ns` at `rate` Hz.
    pub fn push(&mut self, start_ns: u64, rate: f64, batch: &[f64]) -> BatchReport {
        let non_finite = batch.iter().filter(|v| !v.is_finite()).count();
        let report = |verdict| BatchReport {
            verdict,
            non_finite,
        };
        if (rate - self.rate).abs() > 1e-9 * self.rate {
            return report(Verdict::Rejected {
                reason: "sample rate differs from the channel's",
            });
        }
        if batch.is_empty() {
            return report(Verdict::Duplicate);
        }
        // Index 0 lies a whole history before the first batch, so that the history can
        // reach back from it.
        let period_ns = 1e9 / self.rate;
        let back = (self.ring.len() as f64).min((start_ns as f64 / period_ns).floor());
        let origin = *self
            .origin_ns
            .get_or_insert(start_ns - ((back * period_ns).round() as u64).min(start_ns));
        // Position on the grid, in samples (may be negative for a batch before the origin).
        let pos = (start_ns as i128 - origin as i128) as f64 * 1e-9 * self.rate;
        let k = pos.round();
        if (pos - k).abs() > 0.25 {
            return report(Verdict::Rejected {
                reason: "start time is off the channel's sample grid",
            });
        }
        // Before the oldest sample: the history reaches back to it if it can still hold
        // everything from there (the first batch may have come early).
        let reach = self.end() as f64 - self.ring.len() as f64;
        if k < self.first as f64 && (k < reach || k < 0.0) {
            return report(Verdict::Rejected {
                reason: "older than the channel's history",
            });
        }
        if k < self.first as f64 {
            self.extend_back(k as u64);
        }
        let verdict = self.place(k as u64, batch);
        self.advance_filled();
        report(verdict)
    }

    /// Places a batch at index `k` (not before the history).
    fn place(&mut self, k: u64, batch: &[f64]) -> Verdict {
        let end = self.end();
        if self.len == 0 || k >= end {
            let missing = if self.len == 0 { 0 } else { k - end };
            if self.len == 0 || missing as usize >= self.ring.len() {
                // The first batch, or a gap that outruns the history: start it here.
                self.first = k;
                self.len = 0;
                self.filled_to = k;
            } else {
                (0..missing).for_each(|_| self.append(HOLE));
            }
            batch.iter().for_each(|&v| self.append(stored(v)));
            return if missing == 0 {
                Verdict::Accepted
            } else {
                Verdict::Gap { missing }
            };
        }
        // Starts inside the history: held samples win, holes are filled.
        let held = (end - k) as usize;
        let (mut filled, mut differs) = (0, false);
        for (j, &v) in batch.iter().take(held).enumerate() {
            let s = self.slot(k + j as u64);
            let new = stored(v);
            let old = self.ring[s].to_bits();
            if old == HOLE {
                self.ring[s] = f32::from_bits(new);
                filled += 1;
            } else if old != new {
                differs = true;
            }
        }
        if batch.len() > held {
            let kept = batch.len() - held;
            batch[held..].iter().for_each(|&v| self.append(stored(v)));
            Verdict::Overlap { kept }
        } else if filled > 0 {
            Verdict::Late { filled }
        } else if differs {
            Verdict::Overlap { kept: 0 }
        } else {
            Verdict::Duplicate
        }
    }

    /// Sample `k`, NaN where missing or outside the history.
    pub fn sample(&self, k: u64) -> f64 {
        if k < self.first || k >= self.end() {
            return f64::NAN;
        }
        self.ring[self.slot(k)] as f64
    }

    /// Samples `from..to` (indices), NaN where missing or outside the history.
    pub fn window(&self, from: u64, to: u64) -> Vec<f64> {
        (from..to).map(|k| self.sample(k)).collect()
    }

    /// Index of the sample at time `t_ns` (rounded), if the channel has an origin.
    pub fn index_at(&self, t_ns: u64) -> Option<i64> {
        let o = self.origin_ns?;
        Some(((t_ns as i128 - o as i128) as f64 * 1e-9 * self.rate).round() as i64)
    }
}

/// The bits a sample is held as: the f32 nearest, or [`MISSING`].
fn stored(v: f64) -> u32 {
    let f = v as f32;
    if f.is_finite() {
        f.to_bits()
    } else {
        MISSING
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T0: u64 = 1_767_225_600_000_000_000;
    /// Start time of sample k at 1 kHz.
    fn at(k: u64) -> u64 {
        T0 + k * 1_000_000
    }

    /// Samples `from..to`, counted from the sample at `at(0)`.
    fn window(c: &ChannelBuffer, from: u64, to: u64) -> Vec<f64> {
        let k0 = c.index_at(at(0)).unwrap() as u64;
        c.window(k0 + from, k0 + to)
    }

    fn ramp(from: u64, n: usize) -> Vec<f64> {
        (0..n).map(|i| (from + i as u64) as f64).collect()
    }

    #[test]
    fn in_order_batches_make_one_stream() {
        let mut c = ChannelBuffer::new(1000.0, 10_000);
        for b in 0..5 {
            let r = c.push(at(100 * b), 1000.0, &ramp(100 * b, 100));
            assert_eq!(r.verdict, Verdict::Accepted);
        }
        assert_eq!(c.end() - c.index_at(at(0)).unwrap() as u64, 500);
        assert_eq!(window(&c, 0, 500), ramp(0, 500));
        assert_eq!(c.end_time_ns(), Some(at(500)));
    }

    #[test]
    fn gaps_duplicates_overlaps_and_late_batches_are_classified() {
        let mut c = ChannelBuffer::new(1000.0, 10_000);
        assert_eq!(
            c.push(at(0), 1000.0, &ramp(0, 100)).verdict,
            Verdict::Accepted
        );
        // A gap of 50 samples.
        assert_eq!(
            c.push(at(150), 1000.0, &ramp(150, 100)).verdict,
            Verdict::Gap { missing: 50 }
        );
        assert!(window(&c, 100, 150).iter().all(|v| v.is_nan()));
        // The missing batch arrives late and fills the hole.
        assert_eq!(
            c.filled_end_time_ns(),
            Some(at(100)),
            "the hole is waited for"
        );
        assert_eq!(
            c.push(at(100), 1000.0, &ramp(100, 50)).verdict,
            Verdict::Late { filled: 50 }
        );
        assert_eq!(c.filled_end_time_ns(), Some(at(250)));
        assert_eq!(window(&c, 0, 250), ramp(0, 250));
        // A resend is a duplicate; an overlapping batch keeps its new tail.
        assert_eq!(
            c.push(at(100), 1000.0, &ramp(100, 50)).verdict,
            Verdict::Duplicate
        );
        assert_eq!(
            c.push(at(200), 1000.0, &ramp(200, 100)).verdict,
            Verdict::Overlap { kept: 50 }
        );
        assert_eq!(window(&c, 0, 300), ramp(0, 300));
        // Off the grid, another rate, older than the history.
        assert!(matches!(
            c.push(at(300) + 400_000, 1000.0, &[1.0]).verdict,
            Verdict::Rejected { .. }
        ));
        assert!(matches!(
            c.push(at(300), 2000.0, &[1.0]).verdict,
            Verdict::Rejected { .. }
        ));
        let mut small = ChannelBuffer::new(1000.0, 100);
        small.push(at(0), 1000.0, &ramp(0, 300));
        assert!(matches!(
            small.push(at(0), 1000.0, &ramp(0, 10)).verdict,
            Verdict::Rejected { reason } if reason.contains("older")
        ));
        assert_eq!(window(&small, 200, 300), ramp(200, 100));
    }

    #[test]
    fn non_finite_samples_are_held_as_missing_and_counted() {
        let mut c = ChannelBuffer::new(1000.0, 1000);
        let mut b = ramp(0, 10);
        b[3] = f64::NAN;
        b[7] = f64::INFINITY;
        let r = c.push(at(0), 1000.0, &b);
        assert_eq!(r.non_finite, 2);
        let w = window(&c, 0, 10);
        assert!(w[3].is_nan() && w[7].is_nan());
        assert_eq!(w[8], 8.0);
    }

    #[test]
    fn the_history_is_a_fixed_ring_that_reaches_back_from_an_early_first_batch() {
        let mut c = ChannelBuffer::new(1000.0, 1000);
        assert_eq!(c.capacity(), 1000);
        // The first batch comes 0.5 s ahead of the stream; the stream then fills the
        // hole it left, and the pass data ends up contiguous.
        assert_eq!(
            c.push(at(500), 1000.0, &ramp(500, 100)).verdict,
            Verdict::Accepted
        );
        assert_eq!(c.filled_end_time_ns(), Some(at(600)));
        let r = c.push(at(0), 1000.0, &ramp(0, 100));
        assert_eq!(r.verdict, Verdict::Late { filled: 100 });
        assert_eq!(c.filled_end_time_ns(), Some(at(100)), "waits for 100..500");
        for b in 1..5 {
            let r = c.push(at(100 * b), 1000.0, &ramp(100 * b, 100));
            assert_eq!(r.verdict, Verdict::Late { filled: 100 });
        }
        assert_eq!(c.filled_end_time_ns(), Some(at(600)));
        assert_eq!(window(&c, 0, 600), ramp(0, 600));
        // Ten times round the ring: the newest 1000 samples, nothing older.
        for b in 6..100 {
            c.push(at(100 * b), 1000.0, &ramp(100 * b, 100));
        }
        assert_eq!(c.capacity(), 1000);
        assert_eq!(window(&c, 9000, 10_000), ramp(9000, 1000));
        assert!(window(&c, 8990, 9000).iter().all(|v| v.is_nan()));
        assert!(matches!(
            c.push(at(8000), 1000.0, &ramp(8000, 10)).verdict,
            Verdict::Rejected { .. }
        ));
    }

    #[test]
    fn a_hole_no_pass_needs_is_no_longer_waited_for() {
        let mut c = ChannelBuffer::new(1000.0, 10_000);
        c.push(at(0), 1000.0, &ramp(0, 100));
        // The batch at 100..200 is lost for good.
        c.push(at(200), 1000.0, &ramp(200, 300));
        assert_eq!(c.filled_end_time_ns(), Some(at(100)));
        let k = c.index_at(at(250)).unwrap() as u64;
        c.settle_before(k);
        assert_eq!(c.filled_end_time_ns(), Some(at(500)));
        assert!(
            window(&c, 100, 200).iter().all(|v| v.is_nan()),
            "still missing"
        );
    }
}
