//! The station: its configuration ([`config`]), the ingest of each strain channel
//! ([`ingest`]), pass assembly from channel histories and axle messages ([`passes`]),
//! what turns weighed passes into operator information ([`alarms`]), the channels' gain
//! drift followed on reference vehicles ([`drift`]); the service loop follows with
//! `railwim serve`.

pub mod alarms;
pub mod config;
pub mod demo;
pub mod drift;
pub mod events;
pub mod health;
pub mod ingest;
pub mod passes;
pub mod result;
pub mod service;
