//! `railwim campaign`: the simulation campaign of paper section 5.2, written as CSV,
//! SVG and PNG heatmaps and a summary.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;

use crate::campaign::{grid, run as run_campaign, union_layout, CampaignResult, CampaignSpec};
use crate::estimate::basis::BasisBank;
use crate::estimate::Method;
use crate::io::plot::{Heatmaps, Panel, Scale};
use crate::layout::Layout;
use crate::model::measurement::Disturbances;
use crate::model::simulate::SimulationSpec;
use crate::model::vehicle::TrainSpec;

/// The paper's benchmark train, the default of the campaign.
const BENCHMARK_TRAIN: &str = include_str!("../../fixtures/trains/benchmark.toml");

#[derive(Debug, Args)]
pub struct CampaignArgs {
    /// Station layout (TOML); repeat for several layouts. Layouts share one simulation per
    /// speed over the union of their points (e.g. the 2-point layout is a subset of the
    /// 9-point one).
    #[arg(long = "layout", required = true)]
    layouts: Vec<PathBuf>,
    /// Train description (TOML); default: the paper's benchmark train.
    #[arg(long)]
    train: Option<PathBuf>,
    /// Speed grid MIN:MAX:COUNT, m/s (Table 11: 10:40:100).
    #[arg(long, default_value = "10:40:100")]
    speeds: String,
    /// Cut-off grid MIN:MAX:COUNT, Hz (Table 11: 10:40:100).
    #[arg(long, default_value = "10:40:100")]
    cutoffs: String,
    /// Campaign seed; every cell draws its disturbances from a seed of its own.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Independent draws of the disturbances per cell; each cell reports the mean e_max
    /// (and the worst in the CSV).
    #[arg(long, default_value_t = 1)]
    repeats: usize,
    /// Methods to compare, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "paper,default")]
    methods: Vec<String>,
    /// Turn the strain noise off (axle-position errors stay).
    #[arg(long)]
    no_strain_noise: bool,
    /// Estimation configuration (TOML with `[estimator]` and `[basis]`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// A basis bank covering the layouts' points and the speed grid; built if absent.
    #[arg(long)]
    bank: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Also weigh every draw on the axles found in its strain alone, as for a pass without
    /// an axle message: axles found, missed and phantom, gaps, speed and e_max per cell.
    #[arg(long)]
    axles_from_strain: bool,
    /// Constant acceleration of every simulated train, m/s² (negative: braking); the
    /// grid's speeds are the speeds at the start of each run.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    accel: f64,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Serialize)]
struct Summary {
    layout: String,
    method: String,
    cells: usize,
    mean_e_max: f64,
    min_e_max: f64,
    max_e_max: f64,
    /// The largest e_max of any single draw.
    worst_draw_e_max: f64,
    /// Share of the grid where e_max ≤ 10 % (the paper's accuracy zone).
    accuracy_zone: f64,
    flagged_cells: usize,
}

pub fn run(a: CampaignArgs) -> Result<()> {
    let started = Instant::now();
    let (v0, v1, nv) = super::parse_grid("--speeds", &a.speeds)?;
    let (f0, f1, nf) = super::parse_grid("--cutoffs", &a.cutoffs)?;
    let methods = a
        .methods
        .iter()
        .map(|m| match m.trim() {
            "paper" => Ok(Method::Paper),
            "default" => Ok(Method::Default),
            "wlso" => Ok(Method::Wlso),
            other => bail!("--methods: unknown method `{other}` (paper, default, wlso)"),
        })
        .collect::<Result<Vec<_>>>()?;
    let layouts = a
        .layouts
        .iter()
        .map(|p| Layout::load(p))
        .collect::<Result<Vec<_>, _>>()?;
    for (k, l) in layouts.iter().enumerate() {
        if layouts[..k].iter().any(|m| m.name == l.name) {
            bail!("--layout: two layouts are named `{}`", l.name);
        }
    }
    let train = match &a.train {
        Some(p) => TrainSpec::load(p)?,
        None => TrainSpec::from_toml_str(BENCHMARK_TRAIN, "built-in benchmark train")?,
    };
    let config = super::estimation_config(a.config.as_deref())?;
    let union = union_layout(&layouts)?;
    let simulation = SimulationSpec {
        accel: a.accel,
        ..SimulationSpec::default()
    };
    let (lo, hi) = speeds_on_site(&simulation, &train, &union, v0, v1)?;
    let bank = match &a.bank {
        Some(p) => BasisBank::load(p)?,
        None => super::bank_covering(&config.basis, lo, hi, &union.positions())?,
    };
    let mut disturbances = Disturbances::default();
    if a.no_strain_noise {
        disturbances.strain_mean = 0.0;
        disturbances.strain_amplitude = 0.0;
    }
    let threads = a.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let spec = CampaignSpec {
        train,
        layouts,
        speeds: grid(v0, v1, nv),
        cutoffs: grid(f0, f1, nf),
        methods,
        disturbances,
        seed: a.seed,
        repeats: a.repeats.max(1),
        simulation,
        estimator: config.estimator.clone(),
        threads,
        axles_from_strain: a.axles_from_strain,
    };
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create output directory {}", a.out.display()))?;
    let bar = super::progress_bar(&format!(
        "campaign {nv} × {nf} cells × {} layouts × {} methods on {threads} threads",
        spec.layouts.len(),
        spec.methods.len()
    ));
    let grid_started = Instant::now();
    let result = run_campaign(&spec, &bank, &|f| bar.set_position((f * 1000.0) as u64))?;
    bar.finish_and_clear();
    let grid_s = grid_started.elapsed().as_secs_f64();
    write_csv(&a.out.join("emax.csv"), &result)?;
    let mut summaries = Vec::new();
    for layout in &result.layouts {
        let panels: Vec<Panel> = result
            .methods
            .iter()
            .map(|&m| Panel {
                title: match m {
                    Method::Paper => "PAPER (UNFILTERED BASIS)".into(),
                    Method::Default => "DEFAULT (FILTERED BASIS)".into(),
                    Method::Wlso => "WLSO".into(),
                },
                values: result.surface(layout, m),
            })
            .collect();
        if nv >= 2 && nf >= 2 {
            let fig = Heatmaps {
                title: format!("E_MAX(V, F_N), LAYOUT {layout}, 10 % CONTOUR"),
                xs: result.speeds.clone(),
                ys: result.cutoffs.clone(),
                x_label: "V (M/S)".into(),
                y_label: "F_N (HZ)".into(),
                bar_label: "E_MAX".into(),
                scale: Scale::LogPercent,
                panels,
                contour: 0.1,
            };
            let svg = a.out.join(format!("{layout}.svg"));
            std::fs::write(&svg, fig.svg()?)
                .with_context(|| format!("cannot write {}", svg.display()))?;
            let png = a.out.join(format!("{layout}.png"));
            std::fs::write(&png, fig.png()?)
                .with_context(|| format!("cannot write {}", png.display()))?;
        }
        for &m in &result.methods {
            let cells: Vec<_> = result
                .cells
                .iter()
                .filter(|c| &c.layout == layout && c.method == m)
                .collect();
            let e: Vec<f64> = cells.iter().map(|c| c.e_max).collect();
            summaries.push(Summary {
                layout: layout.clone(),
                method: m.to_string(),
                cells: e.len(),
                mean_e_max: e.iter().sum::<f64>() / e.len().max(1) as f64,
                min_e_max: e.iter().cloned().fold(f64::INFINITY, f64::min),
                max_e_max: e.iter().cloned().fold(0.0, f64::max),
                worst_draw_e_max: cells.iter().map(|c| c.e_max_worst).fold(0.0, f64::max),
                accuracy_zone: e.iter().filter(|v| **v <= 0.1).count() as f64
                    / e.len().max(1) as f64,
                flagged_cells: cells.iter().filter(|c| c.flags > 0).count(),
            });
        }
    }
    let strain = strain_totals(&result, a.repeats.max(1));
    let total_s = started.elapsed().as_secs_f64();
    let report = serde_json::json!({
        "speeds": [v0, v1, nv],
        "cutoffs": [f0, f1, nf],
        "seed": a.seed,
        "repeats": a.repeats.max(1),
        "strain_noise": !a.no_strain_noise,
        "accel_mps2": a.accel,
        "train": spec.train.name,
        "threads": threads,
        "grid_wall_s": grid_s,
        "total_wall_s": total_s,
        "simulate_cpu_s": result.simulate_s,
        "estimate_cpu_s": result.estimate_s,
        "summary": summaries,
        "axles_from_strain": strain,
    });
    let summary_path = a.out.join("summary.json");
    std::fs::write(&summary_path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("cannot write {}", summary_path.display()))?;
    println!(
        "layout       method    mean e_max   min e_max   max e_max  worst draw   e_max ≤ 10 %   flagged"
    );
    for s in &summaries {
        println!(
            "{:<12} {:<8} {:>9.3} % {:>9.3} % {:>9.2} % {:>9.2} % {:>12.1} % {:>9}",
            s.layout,
            s.method,
            100.0 * s.mean_e_max,
            100.0 * s.min_e_max,
            100.0 * s.max_e_max,
            100.0 * s.worst_draw_e_max,
            100.0 * s.accuracy_zone,
            s.flagged_cells
        );
    }
    for t in &strain {
        println!(
            "{:<12} {:<8} from the strain: {} of {} axles found, {} missed, {} phantom; {} of {} draws weighed, \
             e_max mean {:.3} % (with the message {:.3} %), worst {:.3} %, worst cell ratio {:.2}; \
             gaps within 1 cm {} of {}, worst gap {:.1} mm, speed {:.3} %",
            t.layout, t.method, t.found - t.phantoms, t.axles, t.missed, t.phantoms, t.weighed, t.draws,
            100.0 * t.mean_e_max, 100.0 * t.mean_e_max_message, 100.0 * t.worst_e_max, t.worst_ratio,
            t.gaps_within_1cm, t.gaps, 1e3 * t.worst_gap_m, 100.0 * t.worst_speed_error
        );
    }
    println!(
        "{nv} × {nf} grid on {threads} threads: {grid_s:.1} s wall ({:.1} s simulating, {:.1} s estimating, CPU), {total_s:.1} s in all -> {}",
        result.simulate_s,
        result.estimate_s,
        a.out.display()
    );
    Ok(())
}

/// The slowest and fastest speeds of the grid's runs from `v0` to `v1` (the start speeds)
/// over the run, from the start to the last axle's tail past the points, m/s: the bank
/// must cover them. A braked run that falls under 1 m/s by its end is refused.
fn speeds_on_site(
    sim: &SimulationSpec,
    train: &TrainSpec,
    site: &Layout,
    v0: f64,
    v1: f64,
) -> Result<(f64, f64)> {
    let span = site.points.last().map_or(0.0, |p| p.position)
        - site.points.first().map_or(0.0, |p| p.position);
    if !sim.accel.is_finite() {
        bail!("--accel {}: must be a number of m/s²", sim.accel);
    }
    let run = sim.lead + span + train.length() + sim.tail;
    let after = |v: f64| v * v + 2.0 * sim.accel * run;
    if after(v0) <= 1.0 {
        bail!(
            "--accel {}: a train starting at {v0} m/s falls under 1 m/s within the {run:.0} m of its run",
            sim.accel
        );
    }
    let ends = [v0, v1, after(v0).sqrt(), after(v1).sqrt()];
    Ok((
        ends.iter().copied().fold(f64::INFINITY, f64::min),
        ends.iter().copied().fold(0.0, f64::max),
    ))
}

/// The strain-alone figures of one layout and method over the grid.
#[derive(Serialize)]
struct StrainTotals {
    layout: String,
    method: String,
    axles: usize,
    found: usize,
    missed: usize,
    phantoms: usize,
    draws: usize,
    weighed: usize,
    mean_e_max: f64,
    mean_e_max_message: f64,
    worst_e_max: f64,
    /// The largest ratio of a cell's e_max without the message to its e_max with it.
    worst_ratio: f64,
    worst_gap_m: f64,
    /// Gaps between consecutive axles in the weighed draws, and of them within 1 cm.
    gaps: usize,
    gaps_within_1cm: usize,
    worst_speed_error: f64,
}

fn strain_totals(r: &CampaignResult, repeats: usize) -> Vec<StrainTotals> {
    let mut out = Vec::new();
    for layout in &r.layouts {
        for &m in &r.methods {
            let cells: Vec<_> = r
                .cells
                .iter()
                .filter(|c| &c.layout == layout && c.method == m)
                .filter_map(|c| Some((c, c.strain.as_ref()?)))
                .collect();
            // The figures of the cells with a draw weighed (the others count as missed).
            let weighed: Vec<_> = cells.iter().filter(|(_, s)| s.weighed > 0).collect();
            if cells.is_empty() {
                continue;
            }
            let n = weighed.len().max(1) as f64;
            let sum = |f: &dyn Fn(&crate::campaign::StrainCell) -> usize| {
                cells.iter().map(|(_, s)| f(s)).sum::<usize>()
            };
            out.push(StrainTotals {
                layout: layout.clone(),
                method: m.to_string(),
                axles: sum(&|s| s.axles),
                found: sum(&|s| s.found),
                missed: sum(&|s| s.missed),
                phantoms: sum(&|s| s.phantoms),
                draws: repeats * cells.len(),
                weighed: sum(&|s| s.weighed),
                mean_e_max: weighed.iter().map(|(_, s)| s.e_max).sum::<f64>() / n,
                mean_e_max_message: weighed.iter().map(|(c, _)| c.e_max).sum::<f64>() / n,
                worst_e_max: weighed
                    .iter()
                    .map(|(_, s)| s.e_max_worst)
                    .fold(0.0, f64::max),
                worst_ratio: weighed
                    .iter()
                    .map(|(c, s)| s.e_max / c.e_max.max(f64::MIN_POSITIVE))
                    .fold(0.0, f64::max),
                worst_gap_m: weighed
                    .iter()
                    .map(|(_, s)| s.gap_error_m)
                    .fold(0.0, f64::max),
                gaps: sum(&|s| s.gaps),
                gaps_within_1cm: sum(&|s| s.gaps_within_1cm),
                worst_speed_error: weighed
                    .iter()
                    .map(|(_, s)| s.speed_error)
                    .fold(0.0, f64::max),
            });
        }
    }
    out
}

fn write_csv(path: &Path, r: &CampaignResult) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    let io = |e| anyhow::anyhow!("writing {}: {e}", path.display());
    let strain = r.cells.iter().any(|c| c.strain.is_some());
    writeln!(
        f,
        "layout,method,speed_mps,cutoff_hz,seed,e_max,e_mean,flags{}",
        if strain {
            ",strain_axles,strain_found,strain_missed,strain_phantoms,strain_weighed,strain_e_max,strain_e_max_worst,strain_gap_error_m,strain_speed_error,strain_gaps,strain_gaps_within_1cm"
        } else {
            ""
        }
    )
    .map_err(io)?;
    for c in &r.cells {
        let extra = c.strain.as_ref().map_or(String::new(), |s| {
            format!(
                ",{},{},{},{},{},{},{},{},{},{},{}",
                s.axles,
                s.found,
                s.missed,
                s.phantoms,
                s.weighed,
                s.e_max,
                s.e_max_worst,
                s.gap_error_m,
                s.speed_error,
                s.gaps,
                s.gaps_within_1cm
            )
        });
        writeln!(
            f,
            "{},{},{},{},{},{},{},{}{extra}",
            c.layout, c.method, c.speed_mps, c.cutoff_hz, c.seed, c.e_max, c.e_mean, c.flags
        )
        .map_err(io)?;
    }
    f.flush().map_err(io)?;
    Ok(())
}
