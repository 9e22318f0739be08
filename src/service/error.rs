//! How the daemon fails to start or to stop: the store, the data directory, the bus or
//! the HTTP server.

use thiserror::Error;

use super::bus;
use crate::io::store::StoreError;

#[derive(Debug, Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("data directory {path}: {source}")]
    DataDir {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Bus(#[from] bus::BusError),
    #[error("http: {0}")]
    Http(std::io::Error),
}
