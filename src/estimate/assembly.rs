//! Assembly of the least-squares problem (paper Eqs. 19–22): the measured signals per
//! measure point, and the columns of A as sparse segments.
//!
//! Column i of A, on the rows of point k, is the elementary function of axle i at that
//! point, ε_f(s_i(t) − x_mk) (Eq. 15, sign corrected: the load is s past the point when
//! it has run s beyond it), sampled at the channel's sample times. It is non-zero only
//! while the axle is within the bank's extent of the point, so each column is stored as
//! one segment per point: first sample index and values. Each axle's speed at each sample
//! selects the elementary function from the bank (a braking train is weighed against the
//! right function), and the default method passes every segment through the station's
//! measurement-chain filter (Eq. 11) with the filter's decaying tail kept (to 10⁻⁷ of its start).

use std::borrow::Cow;
use std::sync::OnceLock;

use super::basis::BasisBank;
use super::chain::{blend_at, Chain, Point};
use super::trajectory::AxleTrajectory;
use super::zero::RowSums;
use super::EstimateError;
use crate::pass::{PassRecording, Side};

/// The measured strain at one measure point, per rail and averaged (Eq. 4).
#[derive(Debug, Clone)]
pub struct PointSignal<'a> {
    pub point: String,
    pub position: f64,
    /// Index of the point in the basis bank.
    pub bank_point: usize,
    /// Time of sample 0, s after the first axle's passage of the detector (of block 0's
    /// centre after [`block_signals`]).
    pub start: f64,
    /// Rows per second: the sample rate, or the block rate after [`block_signals`].
    pub rate: f64,
    /// The channels' own sample rate, Hz (what the measurement chain filters at).
    pub sample_rate: f64,
    pub left: Cow<'a, [f64]>,
    pub right: Cow<'a, [f64]>,
    /// (left + right) / 2.
    pub mean: Vec<f64>,
    /// The rows' own sums, made once when a fit first needs them.
    sums: OnceLock<RowSums>,
}

impl PointSignal<'_> {
    pub fn len(&self) -> usize {
        self.mean.len()
    }

    pub fn is_empty(&self) -> bool {
        self.mean.is_empty()
    }

    /// Each rail's zero-term sums and the rails' products (the same for every fit).
    pub fn row_sums(&self) -> &RowSums {
        self.sums
            .get_or_init(|| RowSums::of(&self.left, &self.right))
    }

    pub fn rail(&self, rail: Rail) -> &[f64] {
        match rail {
            Rail::Mean => &self.mean,
            Rail::Left => &self.left,
            Rail::Right => &self.right,
        }
    }
}

/// Which signal a fit uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rail {
    /// Left and right averaged: the paper's N̂ (mean wheel load).
    Mean,
    Left,
    Right,
}

/// Every measure point of the pass (in track order), with its left and right channels.
/// Each point must be in the bank, both channels must share start, rate and length, and
/// every sample must be finite.
pub fn point_signals<'a>(
    bank: &BasisBank,
    pass: &'a PassRecording,
) -> Result<Vec<PointSignal<'a>>, EstimateError> {
    let mut points: Vec<(&str, f64)> = Vec::new();
    for c in &pass.channels {
        if !points.iter().any(|(id, _)| *id == c.point) {
            points.push((&c.point, c.position_m));
        }
    }
    points.sort_by(|a, b| a.1.total_cmp(&b.1));
    if points.is_empty() {
        return Err(EstimateError::NoChannels);
    }
    // The points are independent: one task each; the first failing point in track order
    // names the error.
    use rayon::prelude::*;
    let per_point: Vec<Result<PointSignal<'a>, EstimateError>> = points
        .into_par_iter()
        .map(|(id, position)| point_signal(bank, pass, id, position))
        .collect();
    per_point.into_iter().collect()
}

/// Point `id`'s signal: its two channels checked and averaged.
fn point_signal<'a>(
    bank: &BasisBank,
    pass: &'a PassRecording,
    id: &str,
    position: f64,
) -> Result<PointSignal<'a>, EstimateError> {
    let t_first = pass.train.first_axle_time_ns;
    let bank_point = bank
        .points
        .iter()
        .position(|p| (p - position).abs() < 1e-3)
        .ok_or_else(|| EstimateError::PointNotInBank {
            point: id.to_string(),
            position,
            bank: bank.points.clone(),
        })?;
    let find = |side: Side| {
        pass.channel(id, side).ok_or(EstimateError::MissingChannel {
            point: id.to_string(),
            side,
        })
    };
    let (l, r) = (find(Side::Left)?, find(Side::Right)?);
    if l.start_ns != r.start_ns
        || l.sample_rate_hz != r.sample_rate_hz
        || l.samples.len() != r.samples.len()
    {
        return Err(EstimateError::MisalignedChannels {
            point: id.to_string(),
        });
    }
    if !(l.sample_rate_hz.is_finite() && l.sample_rate_hz > 0.0) {
        return Err(EstimateError::AxleMessage {
            field: "sample_rate_hz",
            why: format!("channel {id} has rate {}", l.sample_rate_hz),
        });
    }
    for c in [l, r] {
        if let Some(index) = c.samples.iter().position(|v| !v.is_finite()) {
            return Err(EstimateError::NonFinite {
                point: c.point.clone(),
                side: c.side,
                index,
            });
        }
    }
    let mean = l
        .samples
        .iter()
        .zip(&r.samples)
        .map(|(a, b)| 0.5 * (a + b))
        .collect();
    Ok(PointSignal {
        point: id.to_string(),
        position,
        bank_point,
        start: (l.start_ns as i128 - t_first as i128) as f64 * 1e-9,
        rate: l.sample_rate_hz,
        sample_rate: l.sample_rate_hz,
        left: Cow::Borrowed(&l.samples),
        right: Cow::Borrowed(&r.samples),
        mean,
        sums: OnceLock::new(),
    })
}

/// One column of A on one point's rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Index of the first sample.
    pub first: usize,
    pub values: Vec<f64>,
}

impl Segment {
    pub fn end(&self) -> usize {
        self.first + self.values.len()
    }
}

/// Each column's first and second derivatives along its axle's travel, ∂col/∂x and
/// ∂²col/∂x², laid out as [`Columns::segments`]: what the position refinement moves the
/// columns with ([`Columns::shift_along`]) and finds the axles' shifts with.
#[derive(Debug, Clone)]
pub struct Slopes {
    pub first: Vec<Vec<Option<Segment>>>,
    pub second: Vec<Vec<Option<Segment>>>,
}

/// The sparse columns of A: `segments[point][axle]`.
#[derive(Debug, Clone)]
pub struct Columns {
    pub n_axles: usize,
    pub segments: Vec<Vec<Option<Segment>>>,
    /// Largest |i − j| of two axles whose columns overlap: the half-bandwidth of AᵀA.
    pub kd: usize,
    /// Each axle's speed as it passes the middle of the station, m/s.
    pub speeds: Vec<f64>,
}

/// Each axle's speed as it passes the middle of the station, checked against the bank.
pub fn axle_speeds(
    bank: &BasisBank,
    signals: &[PointSignal],
    trajectories: &[AxleTrajectory],
) -> Result<Vec<f64>, EstimateError> {
    let (v_lo, v_hi) = bank.speed_range();
    let mid = 0.5
        * (signals.first().map(|s| s.position).unwrap_or(0.0)
            + signals.last().map(|s| s.position).unwrap_or(0.0));
    let mut speeds = Vec::with_capacity(trajectories.len());
    for (i, tr) in trajectories.iter().enumerate() {
        let t = tr
            .time_past(mid, 0.0)
            .ok_or(EstimateError::AxleStops { axle: i + 1 })?;
        let v = tr.speed(t);
        if !(v >= v_lo - 1e-9 && v <= v_hi + 1e-9) {
            return Err(EstimateError::SpeedOutsideBank {
                axle: i + 1,
                speed: v,
                min: v_lo,
                max: v_hi,
            });
        }
        speeds.push(v);
    }
    Ok(speeds)
}

/// Builds the columns of A sample by sample for `signals` and the axles' trajectories,
/// from the unfiltered elementary functions: the paper's method fits every sample on
/// these; the station's fits block means of the filtered ones on [`block_columns`].
pub fn columns(
    bank: &BasisBank,
    signals: &[PointSignal],
    trajectories: &[AxleTrajectory],
) -> Result<Columns, EstimateError> {
    let (before, after) = (bank.params.before, bank.params.after);
    let speeds = axle_speeds(bank, signals, trajectories)?;
    let mut segments = Vec::with_capacity(signals.len());
    let mut kd = 0;
    for s in signals {
        let len = s.len();
        let basis = bank.at_point(s.bank_point);
        let dt = 1.0 / s.rate;
        let mut per_axle: Vec<Option<Segment>> = Vec::with_capacity(trajectories.len());
        for tr in trajectories {
            let t_in = tr.time_past(s.position, -before);
            let Some(t_in) = t_in else {
                per_axle.push(None);
                continue;
            };
            let t_out = tr.time_past(s.position, after).unwrap_or(f64::INFINITY);
            let k0 = ((t_in - s.start) * s.rate).ceil().max(0.0);
            let k1 = ((t_out - s.start) * s.rate).floor().min(len as f64 - 1.0);
            if k0 > k1 {
                per_axle.push(None);
                continue;
            }
            let (k0, k1) = (k0 as usize, k1 as usize);
            let mut values = vec![0.0; k1 - k0 + 1];
            // rel(τ) = offset + v·τ + ½·a·τ², speed(τ) = v + a·τ, τ = t − t_ref.
            let offset = tr.past(s.position, tr.t_ref);
            let tau0 = s.start + k0 as f64 * dt - tr.t_ref;
            if tr.a == 0.0 {
                basis.fill_constant_speed(tr.v, offset + tau0 * tr.v, tr.v * dt, &mut values);
            } else {
                for (k, v) in values.iter_mut().enumerate() {
                    let tau = tau0 + k as f64 * dt;
                    let speed = tr.v + tr.a * tau;
                    *v = basis.eval(speed, offset + tau * (tr.v + 0.5 * tr.a * tau));
                }
            }
            per_axle.push(Some(Segment { first: k0, values }));
        }
        kd = kd.max(half_bandwidth(&per_axle));
        segments.push(per_axle);
    }
    Ok(Columns {
        n_axles: trajectories.len(),
        segments,
        kd,
        speeds,
    })
}

impl Columns {
    /// Moves every axle `shifts[i]` metres along its travel to second order, column +=
    /// δ·∂col/∂x + δ²/2·∂²col/∂x², and its slope with it, ∂col/∂x += δ·∂²col/∂x² (the
    /// slopes of [`block_columns`]; the curvature stays). How far this follows a rebuilt
    /// column is [`SECOND_ORDER_REACH_M`]'s measure.
    pub fn shift_along(&mut self, slopes: &mut Slopes, shifts: &[f64]) {
        let per_point = self
            .segments
            .iter_mut()
            .zip(&mut slopes.first)
            .zip(&slopes.second);
        for ((point, first), second) in per_point {
            for (((col, g), c), d) in point.iter_mut().zip(first).zip(second).zip(shifts) {
                let (Some(col), Some(g), Some(c)) = (col, g, c) else {
                    continue;
                };
                let values = col.values.iter_mut().zip(&mut g.values).zip(&c.values);
                for ((v, s), k) in values {
                    *v += d * (*s + 0.5 * d * k);
                    *s += d * k;
                }
            }
        }
    }

    /// Replaces the columns and slopes of `axles` by those `rebuilt` on their new
    /// trajectories (see [`block_columns_of`]), and finds the half-bandwidth again.
    pub fn splice(&mut self, slopes: &mut Slopes, axles: &[usize], rebuilt: RebuiltAxles) {
        for (p, per_axle) in rebuilt.into_iter().enumerate() {
            for (&i, (col, g)) in axles.iter().zip(per_axle) {
                self.segments[p][i] = col;
                (slopes.first[p][i], slopes.second[p][i]) = g.unzip();
            }
        }
        self.kd = self
            .segments
            .iter()
            .map(|p| half_bandwidth(p))
            .max()
            .unwrap_or(0);
    }
}

/// How far an axle may move for [`Columns::shift_along`] to stand in for rebuilding its
/// column, m. On a Table 6 pass at 20 m/s behind a 20 Hz chain, moves of 0.5 to 10 mm
/// leave the shifted columns within 7·10⁻⁶ of their peak of the rebuilt ones (the
/// columns' own accuracy), against 7·10⁻⁴ to first order at 10 mm; at 20 mm, 1.1·10⁻⁴
/// (`the_second_order_shift_follows_rebuilt_columns`).
pub const SECOND_ORDER_REACH_M: f64 = 10e-3;

/// Some axles' columns and (slope, curvature) pairs, per point, in the order asked for.
pub type RebuiltAxles = Vec<Vec<(Option<Segment>, Option<(Segment, Segment)>)>>;

/// Largest |i − j| of two axles whose segments on one point overlap. Axles reach the
/// point in running order: the first later column that starts after this one ends closes
/// the search (the Gram matrix keeps to the band it finds).
fn half_bandwidth(per_axle: &[Option<Segment>]) -> usize {
    let mut kd = 0;
    for i in 0..per_axle.len() {
        let Some(a) = &per_axle[i] else { continue };
        for (j, b) in per_axle.iter().enumerate().skip(i + 1) {
            let Some(b) = b else { continue };
            if b.first >= a.end() {
                break;
            }
            if a.first < b.end() {
                kd = kd.max(j - i);
            }
        }
    }
    kd
}

/// Samples per block mean: `travel_m` of travel at `v_max` at the slowest `rate` (1, i.e.
/// every sample, when `travel_m` or `v_max` is not positive).
pub fn block_len(travel_m: f64, rate: f64, v_max: f64) -> usize {
    if travel_m > 0.0 && v_max > 0.0 {
        ((travel_m * rate / v_max).floor() as usize).max(1)
    } else {
        1
    }
}

/// Block means of `q` consecutive samples of every signal (an incomplete last block is
/// dropped). The columns of A are taken on the same blocks by [`block_columns`]: the
/// same linear map on both sides keeps the model exact, white noise stays white (its
/// variance divided by q), and every later step of the fit reads q times fewer rows.
pub fn block_signals(signals: Vec<PointSignal<'_>>, q: usize) -> Vec<PointSignal<'_>> {
    if q <= 1 {
        return signals;
    }
    use rayon::prelude::*;
    let inv = 1.0 / q as f64;
    let means = |x: &[f64]| -> Vec<f64> { x.chunks_exact(q).map(|c| sum(c) * inv).collect() };
    signals
        .into_par_iter()
        .map(|s| PointSignal {
            // Time of the first block's centre.
            start: s.start + 0.5 * (q - 1) as f64 / s.rate,
            rate: s.rate / q as f64,
            mean: means(&s.mean),
            left: Cow::Owned(means(&s.left)),
            right: Cow::Owned(means(&s.right)),
            point: s.point,
            position: s.position,
            bank_point: s.bank_point,
            sample_rate: s.sample_rate,
            sums: OnceLock::new(),
        })
        .collect()
}

/// The columns of A on the rows of `signals` (each row the mean over one block of
/// samples, [`block_signals`]), from the bank's chain functions ([`Chain`]): row b of axle
/// i at point k is the mean of the filtered elementary function over the axle's travel
/// during the block, ∫y/Δs, at the axle's speed at the block's centre. With `gradients`,
/// also each column's derivatives along the axle's travel, (y(s_e) − y(s_s))/Δs and
/// (y′(s_e) − y′(s_s))/Δs (the position refinement's). The cost grows with the rows, not
/// with the sample rate.
pub fn block_columns(
    bank: &BasisBank,
    signals: &[PointSignal],
    trajectories: &[AxleTrajectory],
    cutoff: Option<f64>,
    gradients: bool,
) -> Result<(Columns, Option<Slopes>), EstimateError> {
    let (cols, slopes) = assemble(bank, signals, trajectories, cutoff, gradients)?;
    Ok((cols, gradients.then_some(slopes)))
}

/// [`block_columns`] with their slopes and curvatures.
pub fn sloped_block_columns(
    bank: &BasisBank,
    signals: &[PointSignal],
    trajectories: &[AxleTrajectory],
    cutoff: Option<f64>,
) -> Result<(Columns, Slopes), EstimateError> {
    assemble(bank, signals, trajectories, cutoff, true)
}

/// The columns, and with `gradients` their slopes (else all None).
fn assemble(
    bank: &BasisBank,
    signals: &[PointSignal],
    trajectories: &[AxleTrajectory],
    cutoff: Option<f64>,
    gradients: bool,
) -> Result<(Columns, Slopes), EstimateError> {
    let speeds = axle_speeds(bank, signals, trajectories)?;
    let all: Vec<usize> = (0..trajectories.len()).collect();
    let per_point = columns_of(bank, signals, trajectories, cutoff, &all, gradients)?;
    let mut segments = Vec::with_capacity(signals.len());
    let mut slopes = Slopes {
        first: Vec::with_capacity(signals.len()),
        second: Vec::with_capacity(signals.len()),
    };
    for per_axle in per_point {
        let (c, g): (Vec<_>, Vec<_>) = per_axle.into_iter().unzip();
        let (first, second) = g.into_iter().map(Option::unzip).unzip();
        segments.push(c);
        slopes.first.push(first);
        slopes.second.push(second);
    }
    let kd = segments
        .iter()
        .map(|p| half_bandwidth(p))
        .max()
        .unwrap_or(0);
    let cols = Columns {
        n_axles: trajectories.len(),
        segments,
        kd,
        speeds,
    };
    Ok((cols, slopes))
}

/// The columns, slopes and curvatures of `axles` alone on their trajectories (the others'
/// are left as they are): for [`Columns::splice`].
pub fn block_columns_of(
    bank: &BasisBank,
    signals: &[PointSignal],
    trajectories: &[AxleTrajectory],
    cutoff: Option<f64>,
    axles: &[usize],
) -> Result<RebuiltAxles, EstimateError> {
    columns_of(bank, signals, trajectories, cutoff, axles, true)
}

/// `axles`' columns (with `gradients`, their slopes and curvatures) on every point. The
/// points are independent: one task each, results in point order.
fn columns_of(
    bank: &BasisBank,
    signals: &[PointSignal],
    trajectories: &[AxleTrajectory],
    cutoff: Option<f64>,
    axles: &[usize],
    gradients: bool,
) -> Result<RebuiltAxles, EstimateError> {
    use rayon::prelude::*;
    let before = bank.params.before;
    signals
        .par_iter()
        .map(|s| {
            let mut chain =
                Chain::new(bank, s.sample_rate, cutoff).ok_or(EstimateError::Setting {
                    field: "cutoff_hz",
                    value: cutoff.unwrap_or(0.0),
                    why: "must lie between 0 and half the sample rate",
                })?;
            Ok(axles
                .iter()
                .map(|&i| {
                    let tr = &trajectories[i];
                    let (c, g) = axle_column(tr, s, before, &mut chain, gradients).unzip();
                    (c, g.flatten())
                })
                .collect())
        })
        .collect()
}

/// Axle `tr`'s column (and slope and curvature) on the block rows of `s`: None when the
/// axle is not within the chain functions' reach of the point during the recording.
fn axle_column(
    tr: &AxleTrajectory,
    s: &PointSignal,
    before: f64,
    chain: &mut Chain,
    gradients: bool,
) -> Option<(Segment, Option<(Segment, Segment)>)> {
    let point = s.bank_point;
    let t_in = tr.time_past(s.position, -before)?;
    let (j, k, _) = chain.bracket(tr.speed(t_in));
    let reach = chain.entry(point, j).end().max(chain.entry(point, k).end());
    let t_out = tr.time_past(s.position, reach).unwrap_or(f64::INFINITY);
    let r = s.rate;
    // Block b covers start + (b ± ½)/r.
    let b0 = ((t_in - s.start) * r + 0.5).floor().max(0.0);
    let b1 = ((t_out - s.start) * r + 0.5)
        .floor()
        .min(s.len() as f64 - 1.0);
    // (NaN-safe: a NaN bound is no segment.)
    if b0.partial_cmp(&b1).is_none_or(|o| o.is_gt()) {
        return None;
    }
    let (b0, b1) = (b0 as usize, b1 as usize);
    let mut rows = ColumnRows::new(b0, b1 - b0 + 1, gradients);
    let inv_r = 1.0 / r;
    let edge = |b: usize| s.start + (b as f64 - 0.5) * inv_r;
    let speed_at = |b: usize| tr.speed(s.start + b as f64 * inv_r);
    // The block's samples are the midpoints of its q steps of h = v·Δt.
    let dt = 1.0 / s.sample_rate;
    let em = |v: f64| (v * dt) * (v * dt) / 24.0;
    let (mut jk, mut w) = {
        let (j, k, w) = chain.bracket(speed_at(b0));
        ((j, k), w)
    };
    let (mut lo, mut hi) = (chain.entry(point, jk.0), chain.entry(point, jk.1));
    if tr.a == 0.0 {
        // At a constant speed one pair of functions serves every row: the edges first,
        // then the rows from their differences.
        let rel: Vec<f64> = (b0..=b1 + 1)
            .map(|b| tr.past(s.position, edge(b)))
            .collect();
        let at: Vec<Point> = rel.iter().map(|&x| blend_at(&lo, &hi, w, x)).collect();
        let e = em(speed_at(b0));
        for k in 0..rel.len() - 1 {
            rows.push(&at[k], &at[k + 1], rel[k + 1] - rel[k], e);
        }
        return Some(rows.finish());
    }
    let mut rel_s = tr.past(s.position, edge(b0));
    let mut at_s = blend_at(&lo, &hi, w, rel_s);
    for b in b0..=b1 {
        let rel_e = tr.past(s.position, edge(b + 1));
        let speed = speed_at(b);
        let (j, k, wb) = chain.bracket(speed);
        w = wb;
        if (j, k) != jk {
            (jk, lo, hi) = ((j, k), chain.entry(point, j), chain.entry(point, k));
            at_s = blend_at(&lo, &hi, w, rel_s);
        }
        let at_e = blend_at(&lo, &hi, w, rel_e);
        rows.push(&at_s, &at_e, rel_e - rel_s, em(speed));
        (rel_s, at_s) = (rel_e, at_e);
    }
    Some(rows.finish())
}

/// A column's rows as they are made from the first, with their slopes and curvatures
/// when asked for.
struct ColumnRows {
    first: usize,
    values: Vec<f64>,
    gradients: Option<(Vec<f64>, Vec<f64>)>,
}

impl ColumnRows {
    fn new(first: usize, len: usize, gradients: bool) -> ColumnRows {
        ColumnRows {
            first,
            values: Vec::with_capacity(len),
            gradients: gradients.then(|| (Vec::with_capacity(len), Vec::with_capacity(len))),
        }
    }

    /// The row of the block whose edges, `d` metres of travel apart, have the function
    /// at `s` and `e`: the mean of its samples is the integral's, less (h²/24)·Δy′
    /// (Euler–Maclaurin; `em` = h²/24); its derivatives along the travel come from the
    /// function's values and slopes at the edges.
    #[inline]
    fn push(&mut self, s: &Point, e: &Point, d: f64, em: f64) {
        let (value, slope, curvature) = if d > 1e-12 {
            let inv_d = 1.0 / d;
            let mean = (e.integral - s.integral) - em * (e.slope - s.slope);
            (
                mean * inv_d,
                (e.value - s.value) * inv_d,
                (e.slope - s.slope) * inv_d,
            )
        } else {
            (e.value, 0.0, 0.0)
        };
        self.values.push(value);
        if let Some((g, c)) = &mut self.gradients {
            g.push(slope);
            c.push(curvature);
        }
    }

    /// The column's segment, with its slope and curvature segments.
    fn finish(self) -> (Segment, Option<(Segment, Segment)>) {
        let first = self.first;
        let at = |values| Segment { first, values };
        (at(self.values), self.gradients.map(|(g, c)| (at(g), at(c))))
    }
}

/// Dot product of two segments over their overlap.
pub fn overlap_dot(a: &Segment, b: &Segment) -> f64 {
    let lo = a.first.max(b.first);
    let hi = a.end().min(b.end());
    if lo >= hi {
        return 0.0;
    }
    dot(
        &a.values[lo - a.first..hi - a.first],
        &b.values[lo - b.first..hi - b.first],
    )
}

/// Dot product of a segment with a signal.
pub fn signal_dot(a: &Segment, y: &[f64]) -> f64 {
    dot(&a.values, &y[a.first..a.end()])
}

/// Rows `rows` cut at every `m`-th row: each knot interval j (rows j·m to (j + 1)·m, where
/// a force linear between knots j and j + 1 lies) with the rows of `rows` in it.
pub fn knot_intervals(
    rows: std::ops::Range<usize>,
    m: usize,
) -> impl Iterator<Item = (usize, std::ops::Range<usize>)> {
    let (lo, hi) = (rows.start, rows.end);
    (lo < hi)
        .then(|| lo / m..(hi - 1) / m + 1)
        .into_iter()
        .flatten()
        .map(move |j| (j, (j * m).max(lo)..((j + 1) * m).min(hi)))
}

/// ((1 − w)·x + w·z)·y, the blend of two answers against a signal, with four partial
/// sums as [`dot`].
#[inline]
pub fn blend_dot(x: &[f64], z: &[f64], w: f64, y: &[f64]) -> f64 {
    let n = x.len().min(z.len()).min(y.len());
    let (x, z, y) = (&x[..n], &z[..n], &y[..n]);
    let mut acc = [0.0; 4];
    let (xc, zc, yc) = (x.chunks_exact(4), z.chunks_exact(4), y.chunks_exact(4));
    let rest: f64 = (xc
        .remainder()
        .iter()
        .zip(zc.remainder())
        .zip(yc.remainder()))
    .map(|((x, z), y)| ((1.0 - w) * x + w * z) * y)
    .sum();
    for ((a, c), b) in xc.zip(zc).zip(yc) {
        for k in 0..4 {
            acc[k] += ((1.0 - w) * a[k] + w * c[k]) * b[k];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + rest
}

/// Σx with four partial sums.
#[inline]
pub fn sum(x: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let c = x.chunks_exact(4);
    let rest: f64 = c.remainder().iter().sum();
    for a in c {
        for k in 0..4 {
            acc[k] += a[k];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + rest
}

/// x·y with four partial sums, so that the compiler can use SIMD lanes.
#[inline]
pub fn dot(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    let (x, y) = (&x[..n], &y[..n]);
    let mut acc = [0.0; 4];
    let (xc, yc) = (x.chunks_exact(4), y.chunks_exact(4));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (a, b) in xc.zip(yc) {
        for k in 0..4 {
            acc[k] += a[k] * b[k];
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for (a, b) in xr.iter().zip(yr) {
        s += a * b;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::{blend_dot, dot, sum};

    #[test]
    fn the_partial_sums_agree_with_plain_sums_at_every_remainder() {
        // Lengths 0 to 9 cover every remainder of the four lanes, and a ragged operand.
        let x: Vec<f64> = (0..9).map(|i| (i as f64 * 0.7).sin() + 0.3).collect();
        let z: Vec<f64> = (0..9).map(|i| (i as f64 * 1.3).cos()).collect();
        let y: Vec<f64> = (0..10).map(|i| 1.0 / (i as f64 + 1.5)).collect();
        let w = 0.35;
        for n in 0..=9 {
            let (x, z) = (&x[..n], &z[..n]);
            let plain_dot: f64 = x.iter().zip(&y).map(|(a, b)| a * b).sum();
            let plain_blend: f64 = (x.iter().zip(z).zip(&y))
                .map(|((a, c), b)| ((1.0 - w) * a + w * c) * b)
                .sum();
            let plain_sum: f64 = x.iter().sum();
            for (got, want, what) in [
                (dot(x, &y), plain_dot, "dot"),
                (blend_dot(x, z, w, &y), plain_blend, "blend_dot"),
                (sum(x), plain_sum, "sum"),
            ] {
                assert!(
                    (got - want).abs() < 1e-14,
                    "{what}, {n} long: {got} against {want}"
                );
            }
        }
    }
}
