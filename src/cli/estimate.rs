//! `railwim estimate`: weigh a recorded pass offline and print a per-axle table (or JSON),
//! with the errors against the ground truth for a simulated pass (paper Table 10).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;

use crate::estimate::axles::coarse_kinematics;
use crate::estimate::basis::BasisBank;
use crate::estimate::detector::{weigh_checked_on, weigh_on_strain, Checked};
use crate::estimate::wheel_force::{self, WheelForceEstimate};
use crate::estimate::{estimate, AxleSource, EstimationConfig, Method, PassEstimate};
use crate::io::recording::read_pass;
use crate::pass::PassRecording;
use crate::station::wheels::{self, WheelConditionReport};

#[derive(Debug, Args)]
pub struct EstimateArgs {
    /// The pass recording (MCAP) to weigh.
    pass: PathBuf,
    /// Estimation configuration (TOML with `[estimator]` and `[basis]`, and optionally a
    /// station's `[[layout.points]]` gains; default: the embedded
    /// `config/estimator.toml`). Repeat it to lay files over each other, e.g. a
    /// calibration fragment from `railwim calibrate` last.
    #[arg(long)]
    config: Vec<PathBuf>,
    /// Method, overriding the configuration.
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// Measurement-chain cut-off f_n in Hz, overriding the configuration.
    #[arg(long)]
    cutoff: Option<f64>,
    /// A basis bank built by `railwim basis build`; without it, a bank covering the
    /// pass's speeds is built from the configuration's `[basis]`.
    #[arg(long)]
    bank: Option<PathBuf>,
    /// Print the result as JSON.
    #[arg(long)]
    json: bool,
    /// Also draw the pass (SVG): the train diagram, with the axles over the default line
    /// category's limit or with unbalanced wheels marked, and every channel's strain
    /// against the fitted model with the residual.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Weigh on the axles found in the strain alone, ignoring the axle message (as the
    /// station does for a pass without one; a recording without axles is always weighed so).
    #[arg(long, conflicts_with = "check_detector")]
    axles_from_strain: bool,
    /// Check the axle message against the strain as the station does: a missing or phantom
    /// axle, a wrong speed or another train's message is reported, and the pass weighed on
    /// the strain's axles.
    #[arg(long)]
    check_detector: bool,
    /// Also fit every wheel's dynamic force while it is over the points (a wheel-condition
    /// site: 5 kHz or more behind a chain of 500 Hz or more), and give each wheel's peak,
    /// dynamic ratio and force history, on the axles the pass is weighed on: as a station,
    /// the message is checked against the strain first (unless the configuration's
    /// `[estimator.detector]` is off). A pass weighed on a message unchecked whose weighing
    /// is flagged as a wrong message leaves it, and a wheel without load, are not assessed.
    #[arg(long)]
    wheel_forces: bool,
    /// With --wheel-forces: the flat map to measure flats on (`[flat_map]` of the
    /// configuration, on its track); built and written there when the file is missing, a
    /// map whose contents do not check, or of an older railwim's map version (about 20 s
    /// on 2 cores). A map built for other settings or by a later railwim, and any file
    /// that is no flat map (not JSON, or without a map's spec and cells), is kept and
    /// refused: give another path, or remove it.
    #[arg(long, requires = "wheel_forces")]
    flat_map: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum MethodArg {
    Paper,
    Default,
    Wlso,
}

/// The JSON output.
#[derive(Serialize)]
struct Output<'a> {
    station: &'a str,
    pass_id: &'a str,
    estimate: &'a PassEstimate,
    /// For a simulated pass: (N̂ − N)/N per axle.
    #[serde(skip_serializing_if = "Option::is_none")]
    truth_errors: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    e_max: Option<f64>,
    /// Wall time of the estimate, ms.
    estimate_ms: f64,
    /// Making the chain functions the pass needs (before the estimate), ms.
    prepare_ms: f64,
    /// How many chain functions the pass uses (made then, or already held).
    chain_functions: usize,
    /// With `--wheel-forces`: every wheel's force history and indicators.
    #[serde(skip_serializing_if = "Option::is_none")]
    wheel_forces: Option<&'a [WheelForceEstimate]>,
    /// ... and the wheel condition as a station reports it, with its flags (the zone
    /// shorter than a turn, an impact clipped, not assessed).
    #[serde(skip_serializing_if = "Option::is_none")]
    wheel_condition: Option<&'a WheelConditionReport>,
}

pub fn run(a: EstimateArgs) -> Result<()> {
    let mut config = super::estimation_configs(&a.config)?;
    if let Some(m) = a.method {
        config.estimator.method = match m {
            MethodArg::Paper => Method::Paper,
            MethodArg::Default => Method::Default,
            MethodArg::Wlso => Method::Wlso,
        };
    }
    if let Some(fc) = a.cutoff {
        config.estimator.cutoff_hz = Some(fc);
    }
    let mut pass = read_pass(&a.pass)?;
    if let Some(layout) = &config.layout {
        super::calibrate_channels(&mut pass, layout, &a.pass)?;
    }
    if config.estimator.cutoff_hz.is_none() && config.estimator.method != Method::Paper {
        if let Some(fc) = simulated_cutoff(&pass) {
            eprintln!(
                "note: {} was simulated with a {fc} Hz measurement-chain filter; \
                 pass --cutoff {fc} to model it",
                a.pass.display()
            );
        }
    }
    // The message checked against the strain: asked, or where the wheels' forces are
    // fitted (as a station fits them), unless the configuration turns the check off.
    let checking = a.check_detector || (a.wheel_forces && config.estimator.detector.enabled);
    let bank = match &a.bank {
        Some(p) => {
            let bank = BasisBank::load(p)?;
            if !a.config.is_empty() {
                bank.check(&config.basis, &bank.points)
                    .with_context(|| format!("basis bank {}", p.display()))?;
            }
            bank
        }
        None => build_bank(&config, &pass, a.axles_from_strain || checking)?,
    };
    let timed = weigh(&bank, &pass, &config, &a, checking)?;
    let (mut checked, prepared) = (timed.checked, timed.prepared);
    let (prepare_ms, estimate_ms) = (timed.prepare_ms, timed.estimate_ms);
    let (wheels, condition) = match a.wheel_forces {
        true => {
            let min = config.estimator.min_wheel_load_n;
            let (w, report) = wheels::assess(&pass, &mut checked, &config.wheel_forces, min);
            (w, Some(report))
        }
        false => (Vec::new(), None),
    };
    let Checked {
        estimate: est,
        fits,
        verified,
        ..
    } = checked;
    if let Some(path) = &a.plot {
        plot(&bank, &pass, &config, (&est, &fits), path)
            .with_context(|| format!("cannot draw {} into {}", a.pass.display(), path.display()))?;
    }
    let truth_errors = truth_errors(&pass, &est, &a.pass);
    let e_max = truth_errors
        .as_ref()
        .map(|e| e.iter().fold(0.0_f64, |m, v| m.max(v.abs())));
    if let Some(hint) = check_hint(&est, verified) {
        eprintln!("note: {}: {hint}", a.pass.display());
    }
    if a.json {
        let out = Output {
            station: &pass.station,
            pass_id: &pass.pass_id,
            estimate: &est,
            truth_errors,
            e_max,
            estimate_ms,
            prepare_ms,
            chain_functions: prepared,
            wheel_forces: a.wheel_forces.then_some(wheels.as_slice()),
            wheel_condition: condition.as_ref(),
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    print_table(
        &pass,
        &est,
        truth_errors.as_deref(),
        (estimate_ms, prepare_ms),
    );
    if let Some(e) = e_max {
        println!(
            "max |e| against the ground truth: {:.4} % (Eq. 33)",
            100.0 * e
        );
    }
    if let Some(report) = &condition {
        print_wheels(&wheels, report);
    }
    Ok(())
}

/// A pass weighed as asked, with the chain functions made for it and the times of both.
struct Timed {
    checked: Checked,
    prepared: usize,
    prepare_ms: f64,
    estimate_ms: f64,
}

/// Weighs the pass as `a` asks: on the strain's axles, on the message checked against them
/// (`checking`), or on the message as it is; with `--wheel-forces`, every wheel's force
/// history too. The chain functions and the wheel forces' pulse answers are made first,
/// as a station holds them, and timed apart.
fn weigh(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimationConfig,
    a: &EstimateArgs,
    checking: bool,
) -> Result<Timed> {
    let from_strain = a.axles_from_strain || pass.train.axle_distances_m.is_empty();
    let started = Instant::now();
    let prepared = match crate::estimate::fit::prepare(bank, pass, &config.estimator) {
        _ if from_strain => 0,
        Ok(n) => n,
        // A message the check will find wrong (a speed no train has) is no reason to stop.
        Err(_) if checking => 0,
        Err(e) => return Err(e).with_context(|| format!("cannot weigh {}", a.pass.display())),
    };
    if a.wheel_forces {
        prepare_wheel_forces(bank, pass, config, a)?;
    }
    let prepare_ms = started.elapsed().as_secs_f64() * 1e3;
    let started = Instant::now();
    let forces = a.wheel_forces.then_some(&config.wheel_forces);
    let weighed = if from_strain {
        weigh_on_strain(bank, pass, &config.estimator, forces)
    } else if checking || a.wheel_forces {
        let mut estimator = config.estimator.clone();
        estimator.detector.enabled = checking;
        weigh_checked_on(bank, pass, &estimator, forces)
    } else {
        estimate(bank, pass, &config.estimator).map(|estimate| Checked {
            estimate,
            fits: Vec::new(),
            train: pass.train.clone(),
            wheels: None,
            verified: false,
        })
    };
    let checked = weighed.with_context(|| format!("cannot weigh {}", a.pass.display()))?;
    Ok(Timed {
        checked,
        prepared,
        prepare_ms,
        estimate_ms: started.elapsed().as_secs_f64() * 1e3,
    })
}

/// For a simulated pass, (N̂ − N)/N of each axle against the ground truth; none, with a
/// warning, where the axles weighed are not the truth's (a message that lacks one or has
/// one more, or the strain's axles).
fn truth_errors(pass: &PassRecording, est: &PassEstimate, path: &Path) -> Option<Vec<f64>> {
    let t = pass.truth.as_ref()?;
    if t.axles.len() != est.axles.len() {
        let weighed = match est.axle_source {
            AxleSource::Strain => "the strain showed",
            AxleSource::Message => "the axle message has",
        };
        eprintln!(
            "warning: {}: the ground truth has {} axles, {weighed} {}; no errors against the truth",
            path.display(),
            t.axles.len(),
            est.axles.len()
        );
        return None;
    }
    let errors = est
        .axles
        .iter()
        .zip(&t.axles)
        .map(|(e, t)| (e.wheel_load_n - t.mean_wheel_load_n()) / t.mean_wheel_load_n());
    Some(errors.collect())
}

/// Where a pass weighed on its message as it is bears marks a wrong message leaves (a
/// poor fit, a loadless axle, an axle the strain puts elsewhere: not a stretch of misfit,
/// which a flat's strike also leaves), the advice to check it as a station does; nothing
/// where the axle list was checked against the strain or found in it.
fn check_hint(est: &PassEstimate, checked: bool) -> Option<&'static str> {
    use crate::estimate::Flag;
    let suspect = est.flags.iter().any(|f| {
        matches!(
            f,
            Flag::PoorFit { .. } | Flag::ImplausibleLoad { .. } | Flag::DetectorMismatch { .. }
        )
    });
    (suspect && !checked).then_some(
        "the weighing is flagged as a wrong axle message can leave it; pass \
         --check-detector to check the message against the strain and weigh on the \
         strain's axles where it disagrees",
    )
}

/// Each wheel's indicators, its flat and its out-of-round line, then what limits them.
fn print_wheels(wheels: &[WheelForceEstimate], report: &WheelConditionReport) {
    println!(
        "wheel  side   static kN  peak kN  ratio  dynamic RMS kN  impacts  repeat m  flat mm  \
         out of round"
    );
    for w in wheels {
        let flat = w.flat.map_or("-".into(), |f| {
            if f.beyond_map {
                format!(">= {:.0}", f.length_mm)
            } else {
                format!("{:.1} ± {:.1}", f.length_mm, f.length_u_mm)
            }
        });
        let line = w.out_of_round.map_or("-".into(), |o| {
            format!(
                "order {} ({:.3} m, {:.0} Hz) {:.2} ± {:.2} kN",
                o.order,
                o.wavelength_m,
                o.frequency_hz,
                o.amplitude_n / 1e3,
                o.amplitude_u_n / 1e3
            )
        });
        println!(
            "{:5}  {:5}  {:9.2}  {:7.2}  {:5.3}  {:14.2}  {:7}  {:8}  {flat:7}  {line}",
            w.axle,
            w.side.as_str(),
            w.static_n / 1e3,
            w.peak_n / 1e3,
            w.dynamic_ratio,
            w.dynamic_rms_n / 1e3,
            w.impacts.len(),
            w.repeat_m.map_or("-".into(), |r| format!("{r:.3}"))
        );
    }
    let flags = report
        .flags
        .iter()
        .cloned()
        .chain(report.wheels.iter().flat_map(|w| w.flags.iter().cloned()));
    for flag in flags {
        println!(
            "wheel-condition flag: {}",
            serde_json::to_string(&flag).unwrap_or_default()
        );
    }
}

/// What a station holds before a pass comes at a wheel-condition site: the flat map, and
/// the track's pulse answers for the pass's chain ([`wheel_force::prepare`]). Refused, as
/// [`wheel_force::assessable`] says, where the chain cannot show an impact.
fn prepare_wheel_forces(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimationConfig,
    a: &EstimateArgs,
) -> Result<()> {
    if let Some(path) = &a.flat_map {
        let keep = super::serve::OtherSettings::Keep;
        let map = super::serve::flat_map_at(path, &config.flat_map, &bank.params, keep)?;
        bank.flats.set(std::sync::Arc::new(map));
    }
    let cutoff = config.estimator.cutoff_hz;
    let rate = pass
        .channels
        .iter()
        .map(|c| c.sample_rate_hz)
        .fold(f64::INFINITY, f64::min);
    wheel_force::assessable(rate, cutoff)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{}: no wheel forces", a.pass.display()))?;
    wheel_force::prepare(bank, rate, cutoff, &config.wheel_forces)
        .with_context(|| format!("{}: the track's pulse answers", a.pass.display()))
}

/// The cut-off a simulated pass was made with, from its ground truth.
fn simulated_cutoff(pass: &PassRecording) -> Option<f64> {
    pass.truth
        .as_ref()?
        .model
        .get("simulation")?
        .get("cutoff")?
        .as_f64()
}

/// A bank over the pass's speeds: the message's, and with `strain` (or without axles in
/// the message) the strain's own, from its first and last axles' passages, 5 % wider.
fn build_bank(config: &EstimationConfig, pass: &PassRecording, strain: bool) -> Result<BasisBank> {
    let msg = &pass.train;
    let mut speeds = if msg.axle_distances_m.is_empty() {
        Vec::new()
    } else {
        msg.axle_speeds_mps
            .clone()
            .unwrap_or_else(|| vec![msg.speed_mps])
    };
    if strain {
        // The strain's speeds cover the pass; a message's that no train has is the
        // check's to report.
        speeds.retain(|v| v.is_finite() && *v > 0.0);
    }
    if strain || speeds.is_empty() {
        let k = coarse_kinematics(pass).context("cannot find the train's speed in the strain")?;
        speeds.extend([
            0.95 * k.front_mps.min(k.back_mps),
            1.05 * k.front_mps.max(k.back_mps),
        ]);
    }
    let (lo, hi) = speeds
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if !(lo.is_finite() && lo > 0.0) {
        bail!("the axle message's speed {lo} m/s is not a positive speed");
    }
    let mut points: Vec<f64> = pass.channels.iter().map(|c| c.position_m).collect();
    points.sort_by(f64::total_cmp);
    points.dedup();
    super::bank_covering(&config.basis, lo, hi, &points)
}

/// `ms`: the estimate's wall time and the chain functions' before it.
fn print_table(pass: &PassRecording, est: &PassEstimate, errors: Option<&[f64]>, ms: (f64, f64)) {
    println!(
        "pass {} at station {}: {} axles, {:.3} m/s, method {}, timing {:?}, cut-off {}",
        pass.pass_id,
        pass.station,
        est.axle_count,
        est.speed_mps,
        est.method,
        est.timing,
        est.cutoff_hz
            .map(|f| format!("{f} Hz"))
            .unwrap_or_else(|| "none".into())
    );
    if est.axle_source == AxleSource::Strain {
        println!("axles: found in the strain alone, not the axle message");
    }
    for f in &est.detector_faults {
        println!("wheel detector fault: {f}");
    }
    let truth = pass.truth.as_ref();
    print!("axle  dist m  v m/s  bogie veh   N̂ kN    ± u kN   left kN  right kN  axle kN  axle t");
    if truth.is_some() {
        print!("   true kN    error");
    }
    println!();
    for (k, a) in est.axles.iter().enumerate() {
        let opt = |v: Option<usize>| v.map(|v| v.to_string()).unwrap_or_else(|| "-".into());
        print!(
            "{:>4} {:>7.2} {:>6.2} {:>6} {:>3} {:>8.3} {:>9.3} {:>9.3} {:>9.3} {:>8.2} {:>7.3}",
            a.axle,
            a.distance_m,
            a.speed_mps,
            opt(a.bogie),
            opt(a.vehicle),
            a.wheel_load_n / 1e3,
            a.wheel_load_u_n / 1e3,
            a.left_n / 1e3,
            a.right_n / 1e3,
            a.axle_load_kn,
            a.axle_mass_t
        );
        if let (Some(t), Some(e)) = (truth, errors) {
            print!(
                " {:>9.3} {:>+8.4} %",
                t.axles[k].mean_wheel_load_n() / 1e3,
                100.0 * e[k]
            );
        }
        println!();
    }
    for v in &est.vehicles {
        println!(
            "vehicle {:>3}{}: axles {}–{}, {:.2} kN = {:.3} t (left {:.2} kN, right {:.2} kN), per bogie {:?} kN",
            v.vehicle,
            v.class.as_ref().map(|c| format!(" ({c})")).unwrap_or_default(),
            v.first_axle,
            v.first_axle + v.axles - 1,
            v.load_kn,
            v.mass_t,
            v.left_kn,
            v.right_kn,
            v.bogie_loads_kn
                .iter()
                .map(|b| (b * 100.0).round() / 100.0)
                .collect::<Vec<_>>()
        );
    }
    if est.vehicles.is_empty() {
        println!("vehicles: none recognised in the axle spacing");
    }
    println!(
        "train: {:.2} kN = {:.3} t",
        est.train_load_kn, est.train_mass_t
    );
    let f = &est.fit;
    println!(
        "fit: residual RMS {:.4} µε (relative {:.3e}), condition number {:.2}, {} samples, {} unknowns, estimated in {:.2} ms (chain functions made before it in {:.2} ms)",
        f.residual_rms_ue, f.relative_residual, f.condition_number, f.samples, f.unknowns, ms.0, ms.1
    );
    if !f.offsets_ue.is_empty() {
        println!(
            "offsets per point, µε: {:?}",
            f.offsets_ue
                .iter()
                .map(|o| (o * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>()
        );
    }
    if est.flags.is_empty() {
        println!("flags: none");
    } else {
        for flag in &est.flags {
            println!("FLAG: {}", serde_json::to_string(flag).unwrap_or_default());
        }
    }
}

/// Draws the pass into `path` (SVG), weighing it again with the channels' fits.
fn plot(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimationConfig,
    (est, fits): (&PassEstimate, &[crate::estimate::ChannelFit]),
    path: &std::path::Path,
) -> Result<()> {
    // The plain estimate keeps no fits (its clock is the estimator's alone): made here.
    let own;
    let (est, fits) = if fits.is_empty() {
        own = crate::estimate::estimate_with_fits(bank, pass, &config.estimator)?;
        (&own.0, &own.1[..])
    } else {
        (est, fits)
    };
    let alarms = crate::station::alarms::AlarmConfig::default();
    let alarmed = alarms
        .check(est, &[])
        .iter()
        .filter_map(crate::station::alarms::Alarm::axle)
        .collect();
    let figure = crate::io::plot::pass::pass_figure(est, fits, &alarmed, alarms.axle_limit());
    crate::file::write_whole(path, figure.svg().as_bytes())?;
    Ok(())
}
