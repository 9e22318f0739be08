//! The station's pure, synchronous logic, from samples in to a result out: the ingest of
//! each strain channel ([`ingest`]), pass assembly from channel histories and axle
//! messages ([`passes`]), channel health ([`health`]), weighing one closed pass
//! ([`weigh`]), what turns an estimate into operator information ([`alarms`]), the
//! channels' gain drift followed on reference vehicles ([`drift`]), the result types
//! ([`result`]) and every observable event, logged and counted ([`events`]).
//!
//! Nothing here does I/O or waits: the daemon (`src/service/`) feeds it and takes
//! its results to the store and the bus. Each component takes its own configuration
//! section (`[passes]`, `[alarms]`, `[drift]`), not the whole station configuration.

pub mod alarms;
pub mod drift;
pub mod events;
pub mod health;
pub mod ingest;
pub mod passes;
pub mod result;
pub mod weigh;
pub mod wheels;
