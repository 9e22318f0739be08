//! The built-in traffic generator of `railwim serve --demo`: simulated trains from the
//! physical model, published in real time on the station's own Zenoh keys as the
//! amplifiers and the wheel detector would (strain batches on every channel, quiet
//! noise between trains, the axle message as the first axle passes the detector).
//!
//! The trains are the benchmark train at the paper's validation speed and three freight
//! trains with a problem wagon (one unbalanced left/right, one overloaded, one with a
//! 60 mm wheel flat), simulated once at start on a blocking thread, with the Table 6
//! disturbances and the station's measurement-chain cut-off.

use std::time::Duration;

use tokio::sync::watch;
use zenoh::Session;

use super::bus::{self, Keys, TrainIn};
use super::config::StationConfig;
use super::shared::now_ns;
use crate::model::measurement::{Disturbances, Uniform};
use crate::model::simulate::{simulate, SimulationSpec};
use crate::model::vehicle::TrainSpec;
use crate::pass::{PassRecording, Side};

/// The demo trains: (name, train TOML, speed m/s).
const TRAINS: [(&str, &str, f64); 4] = [
    (
        "benchmark",
        include_str!("../../fixtures/trains/benchmark.toml"),
        4.2778,
    ),
    (
        "unbalanced-wagon",
        include_str!("../../fixtures/trains/unbalanced-wagon.toml"),
        12.0,
    ),
    (
        "overloaded-wagon",
        include_str!("../../fixtures/trains/overloaded-wagon.toml"),
        20.0,
    ),
    (
        "flat-wagon",
        include_str!("../../fixtures/trains/flat-wagon.toml"),
        16.0,
    ),
];

/// Simulates the demo trains on the station's layout.
pub fn demo_passes(config: &StationConfig) -> Result<Vec<PassRecording>, String> {
    let layout = config.layout().map_err(|e| e.to_string())?;
    TRAINS
        .iter()
        .enumerate()
        .map(|(k, (name, toml, speed))| {
            let train = TrainSpec::from_toml_str(toml, name).map_err(|e| e.to_string())?;
            let spec = SimulationSpec {
                station: config.station.id.clone(),
                pass_id: format!("demo-{name}"),
                speed: *speed,
                rate: config.layout.sample_rate_hz,
                cutoff: config.estimator.cutoff_hz,
                noise: Some(Disturbances::default()),
                seed: config.demo.seed + k as u64,
                ..SimulationSpec::default()
            };
            simulate(&train, &layout, &spec, &|_| {})
                .map(|s| s.recording)
                .map_err(|e| format!("demo train {name}: {e}"))
        })
        .collect()
}

/// A pass moved in time so that its first sample is at `t0_ns`.
pub fn restamp(pass: &PassRecording, t0_ns: u64) -> PassRecording {
    let first = pass.channels.iter().map(|c| c.start_ns).min().unwrap_or(0);
    let shift = |t: u64| (t as i128 - first as i128 + t0_ns as i128).max(0) as u64;
    let mut p = pass.clone();
    for c in &mut p.channels {
        c.start_ns = shift(c.start_ns);
    }
    p.train.first_axle_time_ns = shift(p.train.first_axle_time_ns);
    if let Some(ts) = &mut p.train.axle_times_ns {
        for t in ts {
            *t = shift(*t);
        }
    }
    if let Some(truth) = &mut p.truth {
        truth.t0_ns = shift(truth.t0_ns);
    }
    p
}

/// Time just past the last sample of `pass`, ns.
pub fn pass_end_ns(pass: &PassRecording) -> u64 {
    pass.channels
        .iter()
        .map(|c| c.sample_time_ns(c.samples.len()))
        .max()
        .unwrap_or(0)
}

/// The `n` samples of channel `point`/`side` from `t_ns` at `rate` Hz, as an amplifier
/// would send them: quiet strain noise (Table 6), with the samples of the `playing`
/// pass wherever it has them.
pub fn batch(
    playing: Option<&PassRecording>,
    point: &str,
    side: Side,
    t_ns: u64,
    n: usize,
    rate: f64,
    rng: &mut Uniform,
) -> Vec<f64> {
    let noise = Disturbances::default();
    let mut samples: Vec<f64> = (0..n)
        .map(|_| rng.centred(noise.strain_mean, noise.strain_amplitude) * 1e6)
        .collect();
    if let Some(c) = playing.and_then(|p| p.channel(point, side)) {
        for (j, s) in samples.iter_mut().enumerate() {
            let tj = t_ns as f64 + j as f64 * 1e9 / rate;
            let idx = ((tj - c.start_ns as f64) * 1e-9 * rate).round();
            if idx >= 0.0 && (idx as usize) < c.samples.len() {
                *s = c.samples[idx as usize];
            }
        }
    }
    samples
}

/// Publishes demo traffic until `stop` is set.
pub async fn run(session: Session, config: StationConfig, mut stop: watch::Receiver<bool>) {
    let cfg = config.clone();
    let passes = match tokio::task::spawn_blocking(move || demo_passes(&cfg)).await {
        Ok(Ok(p)) => p,
        Ok(Err(e)) => {
            tracing::error!(error = %e, "demo traffic cannot start");
            return;
        }
        Err(_) => return,
    };
    let keys = Keys::new(&config.station.id);
    let rate = config.layout.sample_rate_hz;
    let n = config.demo.batch_samples.max(1);
    let batch_ns = (n as f64 * 1e9 / rate).round() as u64;
    let channel_keys = config.channels();
    let mut rng = Uniform::new(config.demo.seed, 99);
    let gap_ns = (config.demo.interval_s * 1e9) as u64;
    // The stream clock, on the sample grid of the batches.
    let mut t = now_ns() / batch_ns * batch_ns;
    let mut next_train_at = t + gap_ns.min(5_000_000_000);
    let mut playing: Option<(PassRecording, bool)> = None;
    let mut k = 0usize;
    let mut tick = tokio::time::interval(Duration::from_nanos(batch_ns));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    tracing::info!(trains = passes.len(), "demo traffic running");
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        if playing.is_none() && t >= next_train_at {
            let p = restamp(&passes[k % passes.len()], t);
            k += 1;
            playing = Some((p, false));
        }
        let end_t = t + batch_ns;
        let mut finished = false;
        if let Some((p, sent)) = &mut playing {
            if !*sent && p.train.first_axle_time_ns < end_t {
                *sent = true;
                let msg = TrainIn {
                    station: Some(config.station.id.clone()),
                    pass_id: None,
                    train: crate::pass::TrainMessage {
                        train_id: format!("demo-{k}"),
                        ..p.train.clone()
                    },
                };
                let _ = bus::put_json(&session, &keys.train(), "railwim.Train", &msg).await;
            }
            finished = pass_end_ns(p) <= end_t;
        }
        for (key, point, side) in &channel_keys {
            let samples = batch(
                playing.as_ref().map(|(p, _)| p),
                point,
                *side,
                t,
                n,
                rate,
                &mut rng,
            );
            let body = serde_json::json!({
                "station": config.station.id,
                "point": point,
                "side": side,
                "sample_rate_hz": rate,
                "start_ns": t,
                "samples": samples,
            });
            let _ = bus::put_json(&session, key, "railwim.StrainBatch", &body).await;
        }
        if finished {
            playing = None;
            next_train_at = end_t + gap_ns;
        }
        t = end_t;
    }
}
