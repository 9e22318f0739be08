//! The track's answers to the force hats of a wheel's history, as the measurement chain
//! delivers them (#17): for each measure point of a bank, the strain under a hat of one
//! fictitious load N_f at every offset near it, from [`crate::model::impulse`], filtered
//! by the chain, at a pass's sample rate. Made once per (rate, cut-off, hat width) from
//! the bank's own track and kept in the bank.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::basis::BasisBank;
use super::EstimateError;
use crate::model::impulse::{pulse_response, Pulse};
use crate::model::measurement::FilterStart;

/// Offsets of the force from the point the table covers, either side, m.
pub const REACH_M: f64 = 3.0;
/// Step of the offsets, m.
pub const OFFSET_STEP_M: f64 = 0.01;
/// Length of each answer, s: the rail's slowest lag (β_r = 3 ms, Eq. 2) and the chain's
/// ringing are gone well within it.
pub const ANSWER_S: f64 = 0.025;

/// Each point's filtered answers.
#[derive(Debug)]
pub struct PulseTable {
    /// Samples from a hat's start to its peak (the hat's half-width in samples).
    pub lead: usize,
    /// Samples per answer.
    pub len: usize,
    /// µε under a hat of N_f, per bank point, `[offset · len + k]`, offsets
    /// −REACH_M + j · OFFSET_STEP_M.
    pub points: Vec<Vec<f64>>,
    offsets: usize,
}

impl PulseTable {
    /// The answer at bank point `point` to a hat whose force stands `offset` m from it
    /// (track coordinates: positive towards increasing position), sample `k` after the
    /// hat's start, linear between the tabulated offsets; 0 beyond the reach.
    pub fn at(&self, point: usize, offset: f64, k: usize) -> f64 {
        match self.answers(point, offset) {
            Some((a, b, w)) if k < self.len => (1.0 - w) * a[k] + w * b[k],
            _ => 0.0,
        }
    }

    /// The two tabulated answers at bank point `point` either side of `offset`, and the
    /// weight of the second: [`PulseTable::at`] for a whole answer. None beyond the reach.
    pub fn answers(&self, point: usize, offset: f64) -> Option<(&[f64], &[f64], f64)> {
        let f = (offset + REACH_M) / OFFSET_STEP_M;
        if f.is_nan() || f < 0.0 || f >= (self.offsets - 1) as f64 {
            return None;
        }
        let j = f.floor() as usize;
        let t = &self.points[point];
        Some((
            &t[j * self.len..(j + 1) * self.len],
            &t[(j + 1) * self.len..(j + 2) * self.len],
            f - j as f64,
        ))
    }
}

/// The tables made so far, by (rate, cut-off, hat half-width in samples). Clones start
/// empty; a cache never makes two banks differ.
#[derive(Debug, Default)]
pub struct PulseCache {
    tables: Mutex<HashMap<(u64, u64, usize), Arc<PulseTable>>>,
}

impl Clone for PulseCache {
    fn clone(&self) -> Self {
        PulseCache::default()
    }
}

impl PartialEq for PulseCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// The bank's answers at sample `rate` behind a chain of `cutoff` (None: unfiltered) to
/// hats of `lead` samples' half-width.
pub fn pulse_table(
    bank: &BasisBank,
    rate: f64,
    cutoff: Option<f64>,
    lead: usize,
) -> Result<Arc<PulseTable>, EstimateError> {
    let key = (rate.to_bits(), cutoff.unwrap_or(0.0).to_bits(), lead);
    if let Some(t) = bank
        .pulses
        .tables
        .lock()
        .ok()
        .and_then(|m| m.get(&key).cloned())
    {
        return Ok(t);
    }
    let table = Arc::new(make(bank, rate, cutoff, lead)?);
    if let Ok(mut m) = bank.pulses.tables.lock() {
        m.insert(key, table.clone());
    }
    Ok(table)
}

fn make(
    bank: &BasisBank,
    rate: f64,
    cutoff: Option<f64>,
    lead: usize,
) -> Result<PulseTable, EstimateError> {
    use rayon::prelude::*;
    let track = bank.track_model().map_err(EstimateError::Pulse)?;
    let n = (2.0 * REACH_M / OFFSET_STEP_M).round() as usize + 1;
    let offsets: Vec<f64> = (0..n)
        .map(|j| -REACH_M + j as f64 * OFFSET_STEP_M)
        .collect();
    let pulse = Pulse {
        half_width_s: lead as f64 / rate,
        rate,
        duration_s: ANSWER_S,
        dt_max: bank.params.dt_max.min(0.1 / rate),
        segment: bank.params.fictitious.segment,
    };
    let chain = super::wheel_force::chain_at(cutoff, rate)?;
    // The model's displacement is positive up; a wheel presses down.
    let scale = -1e6 * bank.params.fictitious.load;
    let points: Vec<Vec<f64>> = bank
        .points
        .par_iter()
        .map(|&p| {
            let r = pulse_response(&track, p, &offsets, &pulse).map_err(EstimateError::Pulse)?;
            debug_assert_eq!(r.len, (ANSWER_S * rate).ceil() as usize + 1);
            let mut out = Vec::with_capacity(r.strain.len());
            for j in 0..n {
                let mut y: Vec<f64> = r.at(j).iter().map(|v| v * scale).collect();
                if let Some(c) = &chain {
                    c.apply_in_place(&mut y, FilterStart::Zero);
                }
                out.extend(y);
            }
            Ok(out)
        })
        .collect::<Result<_, EstimateError>>()?;
    Ok(PulseTable {
        lead,
        len: (ANSWER_S * rate).ceil() as usize + 1,
        points,
        offsets: n,
    })
}
