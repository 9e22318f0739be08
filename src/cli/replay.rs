//! `railwim replay`: publish a pass recording on a station's Zenoh keys as its
//! amplifiers would, then print the station's result of it.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;

use crate::io::recording::read_pass;
use crate::service::bus::ZenohSection;
use crate::service::replay::{pass_results, replay, wait_for_result, ReplayOptions};

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The pass recording (MCAP).
    pass: PathBuf,
    /// Zenoh endpoint of the station (or of a router it is connected to).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: String,
    /// Pace: a multiple of real time (1.0), or `max` for as fast as possible.
    #[arg(long, default_value = "1.0")]
    speed: String,
    /// Station id of the keys (default: the recording's).
    #[arg(long)]
    station: Option<String>,
    /// Keep the recorded times instead of moving the pass to now.
    #[arg(long)]
    keep_times: bool,
    /// Samples per strain batch.
    #[arg(long, default_value_t = 100)]
    batch_samples: usize,
    /// Leave out the axle message (a train the wheel detector missed).
    #[arg(long)]
    no_train: bool,
    /// Seconds to wait for the station's result (0: do not wait).
    #[arg(long, default_value_t = 30.0)]
    wait: f64,
}

pub fn run(a: ReplayArgs) -> Result<()> {
    let speed = match a.speed.as_str() {
        "max" => None,
        s => match s.parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 => Some(v),
            _ => bail!("--speed {s:?}: expected a positive multiple of real time or `max`"),
        },
    };
    if a.batch_samples == 0 {
        bail!("--batch-samples must be at least 1");
    }
    if !(a.wait.is_finite() && a.wait >= 0.0) {
        bail!("--wait {}: expected seconds ≥ 0", a.wait);
    }
    let pass = read_pass(&a.pass)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let z = ZenohSection {
            mode: "peer".into(),
            listen: Vec::new(),
            connect: vec![a.connect.clone()],
            multicast_scouting: false,
        };
        let session = crate::service::bus::open(&z)
            .await
            .with_context(|| format!("cannot connect to {}", a.connect))?;
        let station = a.station.clone().unwrap_or_else(|| pass.station.clone());
        let results = pass_results(&session, &station).await?;
        let opts = ReplayOptions {
            station: a.station.clone(),
            speed,
            batch_samples: a.batch_samples,
            keep_times: a.keep_times,
            send_train: !a.no_train,
            ..ReplayOptions::default()
        };
        let report = replay(&session, &pass, &opts)
            .await
            .with_context(|| format!("replaying {}", a.pass.display()))?;
        let train = if a.no_train {
            format!("no axle message (train {} left out)", report.train.train_id)
        } else {
            format!("the axle message of train {}", report.train.train_id)
        };
        eprintln!(
            "published {} batches ({} samples) and {train} on wim/{station}/ in {:.2} s",
            report.batches, report.samples, report.seconds
        );
        let outcome = if a.wait > 0.0 {
            let wanted = |r: &crate::station::result::PassResult| report.is_result(r, !a.no_train);
            match wait_for_result(&results, wanted, Duration::from_secs_f64(a.wait)).await {
                Some(r) => {
                    println!("{}", serde_json::to_string_pretty(&r)?);
                    Ok(())
                }
                None => Err(anyhow!(
                    "no result for the replayed pass on wim/{station}/pass within {} s",
                    a.wait
                )),
            }
        } else {
            Ok(())
        };
        drop(results);
        let _ = tokio::time::timeout(Duration::from_secs(2), session.close()).await;
        outcome
    })
}
