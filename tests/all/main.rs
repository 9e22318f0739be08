//! The single integration-test binary: one module per area, shared helpers in `common`.

mod alarms;
mod axles;
mod basis;
mod calibrate;
mod campaign;
mod cli;
mod common;
mod dynamics;
mod estimate;
mod faults;
mod measurement;
mod properties;
mod recording;
mod scale;
mod service;
mod simulate;
mod statics;
mod station;
mod structure;
mod tread;
mod wheel_force;
