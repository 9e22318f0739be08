//! `railwim calibrate`: commissioning on a known train. Fits the elementary model's
//! tuning parameters, the measurement chain's cut-off and every channel's gain on one or
//! more recorded passes of a train whose wheel loads are known, reports them with their
//! uncertainties and correlations, and writes a configuration fragment that `serve` and
//! `estimate` take after the station file (`--config station.toml --config calibrated.toml`).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;

use crate::estimate::calibrate::{
    calibrate, Calibration, CalibrationRecord, CalibrationSettings, KnownTrain, ReferencePass,
};
use crate::io::recording::read_pass;
use crate::service::config::StationConfig;

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Station configuration (TOML); repeat to lay files over each other. Default: the
    /// embedded config/station.toml.
    #[arg(long)]
    config: Vec<PathBuf>,
    /// A recorded pass of the reference train (MCAP); repeat for several passes, best at
    /// different speeds.
    #[arg(long = "pass", required = true)]
    passes: Vec<PathBuf>,
    /// The reference train's wheel loads (TOML): once for every pass, or once per pass
    /// in the same order.
    #[arg(long = "loads", required = true)]
    loads: Vec<PathBuf>,
    /// The configuration fragment to write.
    #[arg(long)]
    out: PathBuf,
    /// Most Levenberg–Marquardt iterations per round.
    #[arg(long, default_value_t = 30)]
    max_iterations: usize,
    /// Fit the support stiffness of the sleepers within this distance of a measure
    /// point, m (0: keep the track uniform).
    #[arg(long, default_value_t = 1.5)]
    local_sleepers: f64,
    /// Keep the configured cut-off rather than fitting it.
    #[arg(long)]
    keep_cutoff: bool,
}

pub fn run(a: CalibrateArgs) -> Result<()> {
    let config = StationConfig::load_files(&a.config, std::env::vars())?;
    if a.loads.len() != 1 && a.loads.len() != a.passes.len() {
        bail!(
            "--loads given {} times for {} passes: give it once, or once per pass",
            a.loads.len(),
            a.passes.len()
        );
    }
    let mut knowns = Vec::new();
    for p in &a.loads {
        let text = std::fs::read_to_string(p)
            .with_context(|| format!("cannot read known loads {}", p.display()))?;
        knowns.push(KnownTrain::from_toml_str(&text, &p.display().to_string())?);
    }
    let mut recordings = Vec::new();
    for p in &a.passes {
        let mut pass = read_pass(p)?;
        super::calibrate_channels(&mut pass, &config.layout, p)?;
        recordings.push(pass);
    }
    let passes: Vec<ReferencePass> = recordings
        .iter()
        .enumerate()
        .map(|(i, pass)| ReferencePass {
            name: a.passes[i].display().to_string(),
            pass,
            known: &knowns[if knowns.len() == 1 { 0 } else { i }],
        })
        .collect();
    let settings = CalibrationSettings {
        max_iterations: a.max_iterations,
        local_sleepers_m: a.local_sleepers,
        fit_cutoff: !a.keep_cutoff,
        ..CalibrationSettings::default()
    };
    let started = Instant::now();
    let cal = calibrate(&passes, &config.basis, &config.estimator, &settings, &|m| {
        eprintln!("{m}")
    })?;
    let wall = started.elapsed().as_secs_f64();
    let record = CalibrationRecord {
        at: now_rfc3339(),
        by: format!("railwim {} calibrate", env!("CARGO_PKG_VERSION")),
        passes: a.passes.iter().map(|p| p.display().to_string()).collect(),
        loads: a.loads.iter().map(|p| p.display().to_string()).collect(),
        iterations: cal.iterations,
        residual_rms_ue: cal.residual_rms_ue,
        parameters: cal.parameters.clone(),
        gains: cal.gains.clone(),
        reports: cal.passes.clone(),
    };
    let text = fragment(&config, &cal, &record)?;
    // The fragment must load over the station file as `serve` will load it.
    let mut layers: Vec<(String, String)> = Vec::new();
    for p in &a.config {
        layers.push((std::fs::read_to_string(p)?, p.display().to_string()));
    }
    layers.push((text.clone(), a.out.display().to_string()));
    let refs: Vec<(&str, &str)> = layers
        .iter()
        .map(|(t, o)| (t.as_str(), o.as_str()))
        .collect();
    StationConfig::from_layers(&refs, std::iter::empty())
        .context("the calibrated configuration does not load (a bug)")?;
    crate::file::write_whole(&a.out, text.as_bytes())
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    print!("{}", report(&cal, wall));
    println!(
        "wrote {}: run `railwim serve {} --config {}`",
        a.out.display(),
        a.config
            .iter()
            .map(|p| format!("--config {}", p.display()))
            .collect::<Vec<_>>()
            .join(" "),
        a.out.display()
    );
    Ok(())
}

/// The human report: parameters, gains, errors before and after, correlations.
fn report(cal: &Calibration, wall: f64) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "calibrated in {wall:.1} s, {} iterations; strain residual RMS {:.3} µε",
        cal.iterations, cal.residual_rms_ue
    );
    let _ = writeln!(
        s,
        "{:<55} {:>13} {:>13} {:>9} {:>6}",
        "parameter", "initial", "fitted", "u (%)", "data"
    );
    for p in &cal.parameters {
        let _ = writeln!(
            s,
            "{:<55} {:>13.5e} {:>13.5e} {:>9.3} {:>5.0}%{}",
            p.key,
            p.initial,
            p.value,
            100.0 * p.u / p.value.abs().max(f64::MIN_POSITIVE),
            100.0 * p.data_share,
            if p.prior { " (prior)" } else { "" }
        );
    }
    let _ = writeln!(s, "{:<12} {:>12} {:>9}", "channel", "sensitivity", "u (%)");
    for g in &cal.gains {
        let _ = writeln!(
            s,
            "{:<12} {:>12.5} {:>9.3}",
            format!("{}.{}", g.point, g.side),
            g.sensitivity,
            100.0 * g.u / g.sensitivity
        );
    }
    let _ = writeln!(
        s,
        "{:<40} {:>7} {:>14} {:>14} {:>12} {:>12}",
        "pass", "m/s", "max|e| before", "max|e| after", "rms before", "rms after"
    );
    for p in &cal.passes {
        let _ = writeln!(
            s,
            "{:<40} {:>7.2} {:>13.3}% {:>13.3}% {:>10.3}µε {:>10.3}µε",
            p.name,
            p.speed_mps,
            100.0 * p.max_error_before,
            100.0 * p.max_error_after,
            p.residual_rms_before_ue,
            p.residual_rms_after_ue
        );
    }
    // The strongest correlations.
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for a in 0..cal.names.len() {
        for b in a + 1..cal.names.len() {
            pairs.push((cal.correlation[a][b], a, b));
        }
    }
    pairs.sort_by(|x, y| y.0.abs().total_cmp(&x.0.abs()));
    let _ = writeln!(s, "strongest correlations:");
    for (c, a, b) in pairs.iter().take(6) {
        let _ = writeln!(s, "  {:+.3}  {} ~ {}", c, cal.names[*a], cal.names[*b]);
    }
    s
}

/// The configuration fragment: the fitted values in their own sections, and the record.
fn fragment(
    config: &StationConfig,
    cal: &Calibration,
    record: &CalibrationRecord,
) -> Result<String> {
    let mut t = toml::Table::new();
    let mut estimator = toml::Table::new();
    if let Some(fc) = cal.cutoff_hz {
        estimator.insert("cutoff_hz".into(), fc.into());
    }
    t.insert("estimator".into(), estimator.into());
    let tr = &cal.basis.track;
    let mut track = toml::Table::new();
    track.insert("sleeper_mass".into(), tr.sleeper_mass.into());
    track.insert("sleeper_stiffness".into(), tr.sleeper_stiffness.into());
    track.insert("sleeper_damping".into(), tr.sleeper_damping.into());
    track.insert(
        "weak_sleepers".into(),
        toml::Value::try_from(&tr.weak_sleepers).context("encoding weak_sleepers")?,
    );
    let f = &cal.basis.fictitious;
    let mut fict = toml::Table::new();
    fict.insert("stiffness".into(), f.stiffness.into());
    fict.insert("damping".into(), f.damping.into());
    fict.insert("wheelset_mass".into(), f.wheelset_mass.into());
    let mut basis = toml::Table::new();
    basis.insert("track".into(), track.into());
    basis.insert("fictitious".into(), fict.into());
    t.insert("basis".into(), basis.into());
    // The whole point list (an array replaces the one before), gains corrected.
    let mut points = config.layout.points.clone();
    for p in &mut points {
        for g in cal.gains.iter().filter(|g| g.point == p.id) {
            match g.side {
                crate::pass::Side::Left => p.left.gain /= g.sensitivity,
                crate::pass::Side::Right => p.right.gain /= g.sensitivity,
            }
        }
    }
    let mut layout = toml::Table::new();
    layout.insert(
        "points".into(),
        toml::Value::try_from(&points).context("encoding layout.points")?,
    );
    t.insert("layout".into(), layout.into());
    t.insert(
        "calibration".into(),
        toml::Value::try_from(record).context("encoding the calibration record")?,
    );
    let body = toml::to_string(&t).context("encoding the fragment")?;
    Ok(format!(
        "# Calibration fragment written by {} at {}.\n\
         # Reference passes: {}. Loads: {}.\n\
         # Lay it over the station file: railwim serve --config <station.toml> --config <this file>\n\
         # (or railwim estimate --config ... --config <this file>). The fitted values are in\n\
         # [estimator], [basis.*] and [[layout.points]]; [calibration] records how they were found.\n\n{body}",
        record.by,
        record.at,
        record.passes.join(", "),
        record.loads.join(", ")
    ))
}

/// The current time, RFC 3339 UTC to the second.
fn now_rfc3339() -> String {
    let now = time::OffsetDateTime::now_utc();
    now.replace_nanosecond(0)
        .unwrap_or(now)
        .format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_default()
}
