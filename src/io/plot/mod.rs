//! Figures as SVG and PNG from one layout ([`figure`]): the campaign's error-surface
//! heatmaps ([`heatmap`]) and the pass figures ([`pass`]: the train diagram of wheel
//! loads, and each channel's strain against the fitted model).

pub mod figure;
pub mod heatmap;
pub mod pass;

use thiserror::Error;

pub use heatmap::{Heatmaps, Panel, Scale};

#[derive(Debug, Error)]
pub enum PlotError {
    #[error("cannot encode the PNG: {0}")]
    Png(String),
    #[error("a heatmap needs at least a 2 × 2 grid, got {0} × {1}")]
    Grid(usize, usize),
}
