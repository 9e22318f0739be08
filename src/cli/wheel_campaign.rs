//! `railwim wheel-campaign`: the wheel-condition campaign (#17), a flat of each length ×
//! speed × wagon load with the Table 6 noise at a wheel-condition site, written as CSV
//! (every pass, every cell), a plot of the detection probability and a summary.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;

use crate::estimate::basis::BasisBank;
use crate::estimate::wheel_force;
use crate::estimate::EstimationConfig;
use crate::io::plot::{Heatmaps, Panel, Scale};
use crate::layout::Layout;
use crate::model::vehicle::TrainSpec;
use crate::station::alarms::AlarmConfig;
use crate::wheel_campaign::{run as run_campaign, WarningLevels, WheelCampaignSpec, WheelPass};

/// The demo's flat wagon, the default train.
const FLAT_WAGON: &str = include_str!("../../fixtures/trains/flat-wagon.toml");
/// The wheel-condition site, the default layout.
const SITE: &str = include_str!("../../fixtures/layouts/wheel-condition.toml");

#[derive(Debug, Args)]
pub struct WheelCampaignArgs {
    /// Directory for `passes.csv`, `cells.csv`, `detection.svg` and `.png`, `summary.json`
    /// (and the flat map).
    #[arg(long)]
    out: PathBuf,
    /// Train (TOML) with a flat on one wheel; default: the demo's flat wagon.
    #[arg(long)]
    train: Option<PathBuf>,
    /// The vehicle (0-based) whose first defect's flat is set to each length.
    #[arg(long, default_value_t = 2)]
    vehicle: usize,
    /// Layout (TOML); default: the wheel-condition site (nine points).
    #[arg(long)]
    layout: Option<PathBuf>,
    /// Flat lengths, mm (0: round), comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0,20,30,40,60,80,100"
    )]
    flats: Vec<f64>,
    /// Speeds, m/s.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "10,20,30"
    )]
    speeds: Vec<f64>,
    /// Each wagon's payload, t (loaded and empty).
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "60,0"
    )]
    payloads: Vec<f64>,
    /// Noise seeds: passes per cell.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    seeds: Vec<u64>,
    /// Without noise: one pass per cell, whose errors are the estimator's own.
    #[arg(long, conflicts_with = "seeds")]
    noise_free: bool,
    /// Sample rate and chain cut-off, Hz.
    #[arg(long, allow_negative_numbers = true, default_value_t = 10_000.0)]
    rate: f64,
    #[arg(long, allow_negative_numbers = true, default_value_t = 1500.0)]
    cutoff: f64,
    /// Estimation configuration (TOML; its `[basis]`, `[flat_map]` and `[wheel_forces]`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// A basis bank covering the layout's points and the speeds; built if absent.
    #[arg(long)]
    bank: Option<PathBuf>,
}

/// One cell: flat × speed × load over its seeds.
#[derive(Debug, Serialize)]
struct CellRow {
    flat_mm: f64,
    speed_mps: f64,
    payload_t: f64,
    passes: usize,
    detection_probability: f64,
    mean_length_error_mm: Option<f64>,
    worst_length_error_mm: Option<f64>,
    worst_peak_error_pct: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Summary {
    passes: usize,
    flats_found: usize,
    flats_tried: usize,
    found_within_10_mm: usize,
    found_within_5_mm: usize,
    worst_peak_error_pct_found: Option<f64>,
    round_wheels: usize,
    round_wheels_with_a_flat: usize,
    round_wheels_with_a_wheel_alarm: usize,
    round_wheels_out_of_round: usize,
    /// The defect-free wheels' largest dynamic ratio, and their peak the furthest from its
    /// truth through the chain, %.
    round_max_ratio: Option<f64>,
    round_worst_peak_error_pct: Option<f64>,
}

pub fn run(a: WheelCampaignArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("output directory {}", a.out.display()))?;
    let train = match &a.train {
        Some(p) => TrainSpec::load(p)?,
        None => TrainSpec::from_toml_str(FLAT_WAGON, "fixtures/trains/flat-wagon.toml")?,
    };
    let layout = match &a.layout {
        Some(p) => Layout::load(p)?,
        None => Layout::from_toml_str(SITE, "fixtures/layouts/wheel-condition.toml")?,
    };
    let config = match &a.config {
        Some(p) => EstimationConfig::load_files(&[p])?,
        None => EstimationConfig::load_files::<&Path>(&[])?,
    };
    check_args(&a)?;
    let bank = station_bank(&a, &config, &layout)?;
    let map = super::serve::flat_map_at(
        &a.out.join("flat.map"),
        &config.flat_map,
        &bank.params,
        super::serve::OtherSettings::Rebuild,
    )?;
    bank.flats.set(Arc::new(map));
    let spec = WheelCampaignSpec {
        flats_mm: a.flats.clone(),
        speeds: a.speeds.clone(),
        payloads_t: a.payloads.clone(),
        seeds: a.seeds.clone(),
        noise: !a.noise_free,
        rate: a.rate,
        cutoff: a.cutoff,
        vehicle: a.vehicle,
        forces: config.wheel_forces,
    };
    let alarms = AlarmConfig::default();
    let levels = WarningLevels {
        impact_kn: alarms.wheel_impact_warning_kn,
        dynamic_ratio: alarms.dynamic_ratio_warning,
        flat_mm: alarms.flat_length_warning_mm,
    };
    let passes = run_campaign(&bank, &layout, &train, &spec, &levels, &mut |p| {
        eprintln!(
            "{} mm, {} m/s, {} t, seed {}: {}",
            p.flat_mm,
            p.speed_mps,
            p.payload_t,
            p.seed,
            match p.length_mm {
                Some(l) => format!("{l:.1} mm found"),
                None => "no flat found".into(),
            }
        )
    })?;
    write_csv(&a.out.join("passes.csv"), &passes)?;
    let cells = cells(&spec, &passes);
    write_csv(&a.out.join("cells.csv"), &cells)?;
    write_plots(&a.out, &spec, &cells)?;
    let summary = summary(&passes);
    let path = a.out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

fn station_bank(
    a: &WheelCampaignArgs,
    config: &EstimationConfig,
    layout: &Layout,
) -> Result<BasisBank> {
    let points = layout.positions();
    if let Some(p) = &a.bank {
        let bank = BasisBank::load(p)?;
        bank.check(&config.basis, &points)
            .with_context(|| format!("basis bank {}", p.display()))?;
        return Ok(bank);
    }
    let lo = a.speeds.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = a.speeds.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    super::bank_covering(&config.basis, lo, hi, &points)
}

fn cells(spec: &WheelCampaignSpec, passes: &[WheelPass]) -> Vec<CellRow> {
    let mut out = Vec::new();
    for &mm in &spec.flats_mm {
        for &v in &spec.speeds {
            for &t in &spec.payloads_t {
                let here: Vec<&WheelPass> = passes
                    .iter()
                    .filter(|p| p.flat_mm == mm && p.speed_mps == v && p.payload_t == t)
                    .collect();
                let found: Vec<&&WheelPass> = here.iter().filter(|p| p.found).collect();
                let errors: Vec<f64> = found
                    .iter()
                    .filter_map(|p| p.length_mm.map(|l| l - mm))
                    .collect();
                let peaks: Vec<f64> = found
                    .iter()
                    .map(|p| 100.0 * (p.peak_kn / p.true_peak_kn - 1.0))
                    .collect();
                let worst =
                    |v: &[f64]| v.iter().cloned().max_by(|a, b| a.abs().total_cmp(&b.abs()));
                out.push(CellRow {
                    flat_mm: mm,
                    speed_mps: v,
                    payload_t: t,
                    passes: here.len(),
                    detection_probability: found.len() as f64 / here.len().max(1) as f64,
                    mean_length_error_mm: (!errors.is_empty())
                        .then(|| errors.iter().sum::<f64>() / errors.len() as f64),
                    worst_length_error_mm: worst(&errors),
                    worst_peak_error_pct: worst(&peaks),
                });
            }
        }
    }
    out
}

/// The sweep's lists and the site's chain, checked before any pass is run: each list
/// non-empty, its values of their kind and each given once (a value given twice would run
/// and count its cells twice), a payload a railway wagon carries, and a chain that shows
/// an impact ([`wheel_force::assessable`]).
fn check_args(a: &WheelCampaignArgs) -> Result<()> {
    for (name, v) in [
        ("--speeds", &a.speeds),
        ("--flats", &a.flats),
        ("--payloads", &a.payloads),
    ] {
        if v.is_empty() || v.iter().any(|x| !x.is_finite() || *x < 0.0) {
            bail!("{name}: every value must be a non-negative number");
        }
        if let Some(x) = given_twice(v) {
            bail!("{name}: {x} is given twice (its cells would be run and counted twice)");
        }
    }
    if a.speeds.contains(&0.0) {
        bail!("--speeds: a train at 0 m/s does not pass the points");
    }
    if let Some(t) = a.payloads.iter().find(|&&t| t > MAX_PAYLOAD_T) {
        bail!("--payloads: {t} t is beyond any wagon's (at most {MAX_PAYLOAD_T} t)");
    }
    if a.seeds.is_empty() {
        bail!("--seeds: give at least one seed");
    }
    if let Some(s) = given_twice(&a.seeds) {
        bail!("--seeds: {s} is given twice (it would draw the same noise twice)");
    }
    if !(a.rate.is_finite() && a.rate > 0.0) {
        bail!(
            "--rate: {} Hz is no sample rate (a positive number)",
            a.rate
        );
    }
    if !(a.cutoff.is_finite() && a.cutoff > 0.0 && a.cutoff < 0.5 * a.rate) {
        bail!(
            "--cutoff: {} Hz must be positive and below half the sample rate ({} Hz)",
            a.cutoff,
            0.5 * a.rate
        );
    }
    wheel_force::assessable(a.rate, Some(a.cutoff))
        .map_err(|why| anyhow::anyhow!("--rate {} --cutoff {}: {why}", a.rate, a.cutoff))
}

/// The first value of `v` that an earlier one repeats.
fn given_twice<T: PartialEq>(v: &[T]) -> Option<&T> {
    v.iter()
        .enumerate()
        .find_map(|(k, x)| v[..k].contains(x).then_some(x))
}

/// The heaviest payload a wagon is run with, t: four axles of 40 t (heavy haul's) less a
/// tare of about 20 t.
const MAX_PAYLOAD_T: f64 = 140.0;

/// The detection probability over speed × flat length, a panel per wagon load, as
/// `detection.svg` and `detection.png`, with the 90 % contour. A grid of one speed or one
/// length has no surface to draw: said, not written.
fn write_plots(out: &Path, spec: &WheelCampaignSpec, cells: &[CellRow]) -> Result<()> {
    if spec.speeds.len() < 2 || spec.flats_mm.len() < 2 {
        eprintln!("no detection plot: it takes two speeds and two flat lengths or more");
        return Ok(());
    }
    let panels = spec
        .payloads_t
        .iter()
        .map(|&t| Panel {
            title: if t > 0.0 {
                format!("LOADED, {t} T")
            } else {
                "EMPTY".into()
            },
            values: spec
                .speeds
                .iter()
                .flat_map(|&v| {
                    spec.flats_mm.iter().map(move |&mm| {
                        cells
                            .iter()
                            .find(|c| c.flat_mm == mm && c.speed_mps == v && c.payload_t == t)
                            .map_or(f64::NAN, |c| c.detection_probability)
                    })
                })
                .collect(),
        })
        .collect();
    let fig = Heatmaps {
        title: "FLATS DETECTED, TABLE 6 NOISE, 90 % CONTOUR".into(),
        xs: spec.speeds.clone(),
        ys: spec.flats_mm.clone(),
        x_label: "V (M/S)".into(),
        y_label: "FLAT (MM)".into(),
        bar_label: "P(FOUND)".into(),
        scale: Scale::Linear { lo: 0.0, hi: 1.0 },
        panels,
        contour: 0.9,
    };
    for (name, bytes) in [
        ("detection.svg", fig.svg()?.into_bytes()),
        ("detection.png", fig.png()?),
    ] {
        let path = out.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn summary(passes: &[WheelPass]) -> Summary {
    let flats: Vec<&WheelPass> = passes.iter().filter(|p| p.flat_mm > 0.0).collect();
    let found: Vec<&&WheelPass> = flats.iter().filter(|p| p.found).collect();
    let err = |p: &WheelPass| p.length_mm.map_or(f64::INFINITY, |l| (l - p.flat_mm).abs());
    Summary {
        passes: passes.len(),
        flats_found: found.len(),
        flats_tried: flats.len(),
        found_within_10_mm: found.iter().filter(|p| err(p) <= 10.0).count(),
        found_within_5_mm: found.iter().filter(|p| err(p) <= 5.0).count(),
        worst_peak_error_pct_found: found
            .iter()
            .map(|p| 100.0 * (p.peak_kn / p.true_peak_kn - 1.0))
            .max_by(|a, b| a.abs().total_cmp(&b.abs())),
        round_wheels: passes.iter().map(|p| p.round_wheels).sum(),
        round_wheels_with_a_flat: passes.iter().map(|p| p.round_with_flat).sum(),
        round_wheels_with_a_wheel_alarm: passes.iter().map(|p| p.round_with_alarm).sum(),
        round_wheels_out_of_round: passes.iter().map(|p| p.round_out_of_round).sum(),
        round_max_ratio: passes
            .iter()
            .map(|p| p.round_max_ratio)
            .filter(|r| r.is_finite())
            .max_by(f64::total_cmp),
        round_worst_peak_error_pct: passes
            .iter()
            .map(|p| p.round_worst_peak_pct)
            .filter(|e| e.is_finite())
            .max_by(|a, b| a.abs().total_cmp(&b.abs())),
    }
}

/// Rows as CSV, their fields as the header.
fn write_csv<T: Serialize>(path: &Path, rows: &[T]) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    let mut header = false;
    for r in rows {
        let v = serde_json::to_value(r)?;
        let obj = v.as_object().context("a row is an object")?;
        if !header {
            writeln!(f, "{}", obj.keys().cloned().collect::<Vec<_>>().join(","))?;
            header = true;
        }
        let cells: Vec<String> = obj
            .values()
            .map(|x| match x {
                serde_json::Value::Null => String::new(),
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            })
            .collect();
        writeln!(f, "{}", cells.join(","))?;
    }
    f.flush()
        .with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_detection_plot_has_a_panel_per_load_over_speed_and_length() {
        let spec = WheelCampaignSpec {
            flats_mm: vec![0.0, 30.0, 60.0],
            speeds: vec![10.0, 20.0],
            payloads_t: vec![60.0, 0.0],
            seeds: vec![1],
            noise: true,
            rate: 10_000.0,
            cutoff: 1500.0,
            vehicle: 2,
            forces: Default::default(),
        };
        let mut cells = Vec::new();
        for &flat_mm in &spec.flats_mm {
            for &speed_mps in &spec.speeds {
                for &payload_t in &spec.payloads_t {
                    cells.push(CellRow {
                        flat_mm,
                        speed_mps,
                        payload_t,
                        passes: 1,
                        detection_probability: if flat_mm > 0.0 { 1.0 } else { 0.0 },
                        mean_length_error_mm: None,
                        worst_length_error_mm: None,
                        worst_peak_error_pct: None,
                    });
                }
            }
        }
        let dir = tempfile::tempdir().unwrap();
        write_plots(dir.path(), &spec, &cells).unwrap();
        let svg = std::fs::read_to_string(dir.path().join("detection.svg")).unwrap();
        assert!(svg.contains("LOADED, 60 T") && svg.contains("EMPTY"));
        assert!(svg.contains("FLAT (MM)") && svg.contains("P(FOUND)"));
        // A cell per speed × length on each panel, and the bar.
        assert!(svg.matches("<rect").count() >= 1 + 2 * 6 + 100);
        assert!(dir.path().join("detection.png").exists());
    }
}
