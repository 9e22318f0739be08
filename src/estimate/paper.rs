//! The paper's estimator (section 4.3, Eqs. 16–30): unweighted least squares of the
//! measured strain on the unfiltered elementary functions, one speed for the whole train.
//! It stays in the product as the reference baseline; the station's default method
//! (filtered basis, offsets, sparse solver) builds on the same assembly.
//!
//! The measured strain at point k is approximated by Σᵢ αᵢ·ε_f(x_i(t) − x_mk) with
//! α_i = N̂_i / N_f (Eqs. 16, 19). The basis is indexed by the load's position relative to
//! the point, x_i(t) = x_ref + V·(t − t₁) − d_i, which is Eq. 15 with its sign corrected:
//! the shifted function is ε_f(t + t_ij). The least-squares problem is solved by QR, not
//! through the explicit inverse of Eq. 27.

use faer::prelude::*;
use faer::Mat;
use thiserror::Error;

use super::basis::{BasisBank, BasisError};
use crate::pass::{PassRecording, Side};

#[derive(Debug, Error)]
pub enum EstimateError {
    #[error("the pass has no {side} channel for measure point at {position} m")]
    MissingChannel { side: Side, position: f64 },
    #[error("channels of point at {position} m differ in start time, rate or length")]
    MisalignedChannels { position: f64 },
    #[error("sample {index} of channel {point}/{side} is not finite")]
    NonFinite {
        point: String,
        side: Side,
        index: usize,
    },
    #[error("the axle message has no axles")]
    NoAxles,
    #[error(transparent)]
    Basis(#[from] BasisError),
    #[error(
        "the least-squares problem is rank deficient: axle {axle} is not seen by any measure point"
    )]
    RankDeficient { axle: usize },
}

/// Result of the paper's method.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperEstimate {
    /// N̂ per axle (the mean of the left and right wheel loads), N.
    pub wheel_loads: Vec<f64>,
    /// RMS of the fit residual, µε.
    pub residual_rms: f64,
}

/// Estimates the mean wheel load of every axle from the left/right-averaged strain of
/// the bank's measure points (Eqs. 21–30).
pub fn estimate(bank: &BasisBank, pass: &PassRecording) -> Result<PaperEstimate, EstimateError> {
    let msg = &pass.train;
    let n_axles = msg.axle_count();
    if n_axles == 0 {
        return Err(EstimateError::NoAxles);
    }
    // Averaged channels, one per bank point (Eq. 4: the mean of left and right).
    let mut signals = Vec::new();
    for &pos in &bank.points {
        let find = |side: Side| {
            pass.channels
                .iter()
                .find(|c| c.side == side && (c.position_m - pos).abs() < 1e-3)
                .ok_or(EstimateError::MissingChannel {
                    side,
                    position: pos,
                })
        };
        let (l, r) = (find(Side::Left)?, find(Side::Right)?);
        if l.start_ns != r.start_ns
            || l.sample_rate_hz != r.sample_rate_hz
            || l.samples.len() != r.samples.len()
        {
            return Err(EstimateError::MisalignedChannels { position: pos });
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
        let avg: Vec<f64> = l
            .samples
            .iter()
            .zip(&r.samples)
            .map(|(a, b)| 0.5 * (a + b))
            .collect();
        signals.push((pos, l.start_ns, l.sample_rate_hz, avg));
    }
    let rows: usize = signals.iter().map(|s| s.3.len()).sum();
    let v = msg.speed_mps;
    let mut a = Mat::<f64>::zeros(rows, n_axles);
    let mut b = Mat::<f64>::zeros(rows, 1);
    let mut row = 0;
    for (pi, (pos, start_ns, rate, samples)) in signals.iter().enumerate() {
        // Time of sample 0 relative to the first axle's passage of the reference point.
        let t0 = (*start_ns as i128 - msg.first_axle_time_ns as i128) as f64 * 1e-9;
        for (k, &y) in samples.iter().enumerate() {
            let t = t0 + k as f64 / rate;
            for (i, d) in msg.axle_distances_m.iter().enumerate() {
                let x = msg.reference_position_m + v * t - d;
                a[(row, i)] = bank.eval(pi, v, x - pos)?;
            }
            b[(row, 0)] = y;
            row += 1;
        }
    }
    for i in 0..n_axles {
        if (0..rows).all(|r| a[(r, i)] == 0.0) {
            return Err(EstimateError::RankDeficient { axle: i + 1 });
        }
    }
    // α = argmin ‖Aα − b‖₂ (Eqs. 23, 27), by Householder QR.
    let alpha = a.qr().solve_lstsq(&b);
    let fitted = &a * &alpha;
    let residual_rms = ((0..rows)
        .map(|r| (fitted[(r, 0)] - b[(r, 0)]).powi(2))
        .sum::<f64>()
        / rows as f64)
        .sqrt();
    let nf = bank.params.fictitious.load;
    Ok(PaperEstimate {
        wheel_loads: (0..n_axles).map(|i| nf * alpha[(i, 0)]).collect(),
        residual_rms,
    })
}
