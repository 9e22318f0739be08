//! The single integration-test binary: one module per area, shared helpers in `common`.

mod common;
mod dynamics;
mod recording;
mod statics;
