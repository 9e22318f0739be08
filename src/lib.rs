//! railwim: a railway weigh-in-motion station.
//!
//! The modules are layered in the order data flows through them; each imports only those
//! below it:
//! 1. [`pass`] (the pass: strain channels, the speed/axle message), [`layout`] (measure
//!    points, wheel detector, channels), [`config`] (the one layered-TOML loader) and
//!    [`file`] (writing a file whole);
//! 2. [`model`]: the physics of paper section 3 (rail on discrete sleepers, multibody
//!    train, wheel–rail contact, measurement chain), which produces synthetic passes;
//! 3. [`estimate`]: the estimator of section 4, from the basis bank to the loads, and
//!    the commissioning calibration;
//! 4. [`station`]: the station's pure, synchronous logic (ingest, pass assembly, health,
//!    weighing one pass, alarms, drift, results), and beside it [`campaign`], the
//!    simulation campaign of section 5.2, and [`wheel_campaign`], wheel condition's;
//! 5. [`io`]: formats and storage (the pass recording in MCAP, CSV, the SQLite store,
//!    plots);
//! 6. [`service`]: the daemon `railwim serve` (its configuration, tasks, Zenoh bus, HTTP,
//!    retention, and the demo and replay sources);
//! 7. [`cli`]: the subcommands.

pub mod campaign;
pub mod cli;
pub mod config;
pub mod estimate;
pub mod file;
pub mod io;
pub mod layout;
pub mod model;
pub mod pass;
pub mod service;
pub mod station;
pub mod wheel_campaign;
