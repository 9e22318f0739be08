//! Input and output: the pass recording format (MCAP) and CSV export.

pub mod csv;
pub mod recording;
