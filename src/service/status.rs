//! The status publisher: the station status on `wim/<station>/status` every
//! `station.status_period_s`.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;

use super::bus;
use super::shared::stopped;
use super::shared::Shared;

/// Publishes the status every `station.status_period_s`.
pub(super) async fn run(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let period = Duration::from_secs_f64(shared.config.station.status_period_s);
    let mut tick = tokio::time::interval(period);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stopped(&mut stop) => return,
        }
        shared.metrics.set(
            "railwim_uptime_seconds",
            shared.started.elapsed().as_secs_f64(),
        );
        let status = shared.status().await;
        let _ = bus::put_json(
            &shared.session,
            &shared.keys.status(),
            "railwim.Status",
            &status,
        )
        .await;
    }
}
