//! Formats and storage: the pass recording format (MCAP, [`recording`]), CSV export
//! ([`csv`]), the station's durable store (SQLite, [`store`]), and the error-surface
//! plots of the simulation campaign (SVG and PNG, [`plot`]).

pub mod csv;
pub mod plot;
pub mod recording;
pub mod store;
