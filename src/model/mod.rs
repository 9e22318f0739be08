//! The physical model of paper section 3: the rail on discrete sleepers ([`track`]), the
//! train description file ([`train_file`]) and the multibody train built from it
//! ([`vehicle`]), their coupled static equilibrium ([`statics`]), the time integration
//! with moving wheel–rail contact ([`integrator`]) and the wheels' tread defects
//! ([`tread`]), the measurement chain
//! ([`measurement`]) and the whole simulated pass ([`simulate`]).

pub mod banded;
pub mod contact;
pub mod impulse;
pub mod integrator;
pub mod measurement;
pub mod simulate;
pub mod statics;
pub mod track;
pub mod train_file;
pub mod tread;
pub mod vehicle;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Track(#[from] track::TrackError),
    #[error(transparent)]
    Train(#[from] train_file::TrainError),
    #[error("setting `{field}` = {value} is invalid: {why}")]
    Setting {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error("axle {axle} reaches {position:.3} m at t = {time:.3} s, beyond the end of the track")]
    OffTrack {
        axle: usize,
        position: f64,
        time: f64,
    },
    #[error("numerical failure: {0}")]
    Numeric(String),
}

/// Reason given for a setting that must be a positive finite number.
pub(crate) const NOT_POSITIVE: &str = "must be a positive finite number";

/// The first of `fields` whose value is not a positive finite number.
pub(crate) fn first_non_positive(fields: &[(&'static str, f64)]) -> Option<(&'static str, f64)> {
    fields
        .iter()
        .copied()
        .find(|(_, v)| !(v.is_finite() && *v > 0.0))
}
