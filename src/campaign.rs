//! The simulation campaign of paper section 5.2 (Table 11, Figs. 20–21): the maximum
//! relative error e_max(V, f_n) (Eq. 33) over a grid of train speeds and measurement-chain
//! cut-offs, with the Table 6 disturbances, for several estimation methods and layouts.
//!
//! The physics does not depend on f_n, and a layout whose points are a subset of another's
//! needs no simulation of its own, so the campaign integrates the train once per speed
//! over the union of the layouts' points, then for every cut-off applies the measurement
//! chain (filter, strain noise, axle-position errors with a seed of its own per cell) and
//! weighs each layout's subset of the channels with each method (with `axles_from_strain`,
//! also without the message, on the axles its strain shows: axles found, missed and
//! phantom, gaps, speed and e_max). Speeds are shared out over worker threads.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use serde::Serialize;
use thiserror::Error;

use crate::estimate::axles::weigh_from_strain;
use crate::estimate::basis::BasisBank;
use crate::estimate::detector::match_in_order;
use crate::estimate::{estimate, EstimateError, EstimatorConfig, Method, PassEstimate};
use crate::layout::{Layout, MeasurePoint};
use crate::model::measurement::Disturbances;
use crate::model::simulate::{simulate_clean, SimulationSpec};
use crate::model::vehicle::TrainSpec;
use crate::model::ModelError;

#[derive(Debug, Error)]
pub enum CampaignError {
    #[error("campaign setting `{field}`: {why}")]
    Setting { field: &'static str, why: String },
    #[error("layouts `{a}` and `{b}` have different wheel detector positions ({pa} and {pb} m)")]
    Detector {
        a: String,
        b: String,
        pa: f64,
        pb: f64,
    },
    #[error("simulating at {speed} m/s: {source}")]
    Model {
        speed: f64,
        #[source]
        source: ModelError,
    },
    #[error(
        "weighing layout `{layout}` with method {method} at {speed} m/s, f_n {cutoff} Hz: {source}"
    )]
    Estimate {
        layout: String,
        method: Method,
        speed: f64,
        cutoff: f64,
        #[source]
        source: EstimateError,
    },
}

/// What to compute.
#[derive(Debug, Clone)]
pub struct CampaignSpec {
    pub train: TrainSpec,
    pub layouts: Vec<Layout>,
    pub speeds: Vec<f64>,
    pub cutoffs: Vec<f64>,
    pub methods: Vec<Method>,
    pub disturbances: Disturbances,
    pub seed: u64,
    /// Independent draws of the disturbances per cell; a cell's e_max is their mean.
    pub repeats: usize,
    /// Simulation settings other than speed, cut-off, noise and seed.
    pub simulation: SimulationSpec,
    /// Estimator settings other than the method and cut-off.
    pub estimator: EstimatorConfig,
    pub threads: usize,
    /// Also weigh every draw on the axles found in its strain alone ([`StrainCell`]).
    pub axles_from_strain: bool,
}

/// One cell of the grid for one layout and method.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Cell {
    pub layout: String,
    pub method: Method,
    pub speed_mps: f64,
    pub cutoff_hz: f64,
    /// Seed of the first draw (draw r uses `cell_seed(seed, i, j) + r`).
    pub seed: u64,
    /// Eq. 33, as a fraction (the mean over the cell's draws).
    pub e_max: f64,
    /// The largest e_max of the cell's draws.
    pub e_max_worst: f64,
    /// Mean |e| over the axles.
    pub e_mean: f64,
    /// Number of estimator flags raised.
    pub flags: usize,
    /// With `axles_from_strain`: the same draws weighed without the message.
    pub strain: Option<StrainCell>,
}

/// A cell's draws weighed on the axles found in their strain alone.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StrainCell {
    /// Axles in the draws' trains, and of them found, missed; phantoms found.
    pub axles: usize,
    pub found: usize,
    pub missed: usize,
    pub phantoms: usize,
    /// Draws whose axles were all found, and none more: the figures below are theirs.
    pub weighed: usize,
    /// Eq. 33 without the message: mean and worst over those draws.
    pub e_max: f64,
    pub e_max_worst: f64,
    /// Worst error of a gap between consecutive axles, m, and of the first axle's speed
    /// (relative), over those draws.
    pub gap_error_m: f64,
    pub speed_error: f64,
    /// Gaps between consecutive axles in those draws, and of them those within 1 cm.
    pub gaps: usize,
    pub gaps_within_1cm: usize,
}

impl StrainCell {
    /// Adds one draw: the true axles' arrivals at the reference (s after the message's
    /// time zero) and gaps, the estimate from the strain, the true first-axle speed.
    fn add(&mut self, truth: &DrawTruth, est: &PassEstimate, times: &[f64]) {
        let m = match_in_order(&truth.times, times, 0.4 / truth.speed);
        let (missed, phantoms) = (m.only_first.len(), m.only_second.len());
        self.axles += truth.times.len();
        self.found += times.len();
        self.missed += missed;
        self.phantoms += phantoms;
        if missed == 0 && phantoms == 0 {
            let e = est
                .axles
                .iter()
                .zip(&truth.loads)
                .map(|(a, n)| ((a.wheel_load_n - n) / n).abs())
                .fold(0.0, f64::max);
            self.weighed += 1;
            self.e_max += e;
            self.e_max_worst = self.e_max_worst.max(e);
            let gaps: Vec<f64> = est
                .axles
                .windows(2)
                .zip(truth.gaps.iter())
                .map(|(a, g)| (a[1].distance_m - a[0].distance_m - g).abs())
                .collect();
            self.gaps += gaps.len();
            self.gaps_within_1cm += gaps.iter().filter(|g| **g <= 0.01).count();
            let gap = gaps.iter().copied().fold(0.0, f64::max);
            self.gap_error_m = self.gap_error_m.max(gap);
            self.speed_error = self
                .speed_error
                .max((est.speed_mps / truth.speed - 1.0).abs());
        }
    }
}

impl StrainCell {
    /// The sums made means.
    fn finished(mut self) -> StrainCell {
        self.e_max /= self.weighed.max(1) as f64;
        self
    }
}

/// What a draw's train truly did: each axle's arrival at the station's middle (s after
/// the message's time zero), the gaps between consecutive axles (m), the mean wheel loads
/// (N), the first axle's speed there (m/s).
struct DrawTruth {
    times: Vec<f64>,
    gaps: Vec<f64>,
    loads: Vec<f64>,
    speed: f64,
}

impl DrawTruth {
    fn of(pass: &crate::pass::PassRecording, x_mid: f64) -> Option<DrawTruth> {
        let t = pass.truth.as_ref()?;
        let zero = (pass.train.first_axle_time_ns as i128 - t.t0_ns as i128) as f64 * 1e-9;
        let k = |x0: f64| crate::model::integrator::Kinematics {
            first_axle: x0,
            speed: t.speed_mps,
            accel: t.acceleration_mps2,
        };
        let times = t
            .axles
            .iter()
            .map(|a| {
                k(a.initial_position_m)
                    .time_to_travel(x_mid - a.initial_position_m)
                    .map_or(f64::NAN, |s| s - zero)
            })
            .collect::<Vec<f64>>();
        let first = *times.first()?;
        Some(DrawTruth {
            gaps: t
                .axles
                .windows(2)
                .map(|w| (w[0].initial_position_m - w[1].initial_position_m).abs())
                .collect(),
            loads: t.axles.iter().map(|a| a.mean_wheel_load_n()).collect(),
            speed: t.speed_mps + t.acceleration_mps2 * (first + zero),
            times,
        })
    }
}

/// All cells, in (layout, method, speed, cut-off) order.
#[derive(Debug, Clone)]
pub struct CampaignResult {
    pub cells: Vec<Cell>,
    pub speeds: Vec<f64>,
    pub cutoffs: Vec<f64>,
    pub layouts: Vec<String>,
    pub methods: Vec<Method>,
    /// CPU seconds spent in the simulations and in the estimates (summed over threads).
    pub simulate_s: f64,
    pub estimate_s: f64,
}

impl CampaignResult {
    /// e_max over the grid for one layout and method, `[i_speed * cutoffs + i_cutoff]`.
    pub fn surface(&self, layout: &str, method: Method) -> Vec<f64> {
        let mut out = vec![f64::NAN; self.speeds.len() * self.cutoffs.len()];
        for c in self
            .cells
            .iter()
            .filter(|c| c.layout == layout && c.method == method)
        {
            if let (Some(i), Some(j)) = (
                self.speeds.iter().position(|v| *v == c.speed_mps),
                self.cutoffs.iter().position(|f| *f == c.cutoff_hz),
            ) {
                out[i * self.cutoffs.len() + j] = c.e_max;
            }
        }
        out
    }
}

/// `n` values evenly spaced from `lo` to `hi` (Table 11's discretisation).
pub fn grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n <= 1 {
        return vec![lo];
    }
    (0..n)
        .map(|k| lo + (hi - lo) * k as f64 / (n - 1) as f64)
        .collect()
}

/// The seed of one cell: SplitMix64 of the campaign seed and the cell's grid indices.
pub fn cell_seed(seed: u64, i_speed: usize, i_cutoff: usize) -> u64 {
    let mut z =
        seed ^ ((i_speed as u64) << 32 | i_cutoff as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The union of the layouts' measure points (by position), as one layout to simulate.
pub fn union_layout(layouts: &[Layout]) -> Result<Layout, CampaignError> {
    let first = layouts.first().ok_or(CampaignError::Setting {
        field: "layouts",
        why: "at least one layout is needed".into(),
    })?;
    let mut points: Vec<MeasurePoint> = Vec::new();
    for l in layouts {
        if (l.detector_position - first.detector_position).abs() > 1e-9 {
            return Err(CampaignError::Detector {
                a: first.name.clone(),
                b: l.name.clone(),
                pa: first.detector_position,
                pb: l.detector_position,
            });
        }
        for p in &l.points {
            if !points
                .iter()
                .any(|q| (q.position - p.position).abs() < 1e-6)
            {
                points.push(MeasurePoint {
                    id: format!("x{}", points.len() + 1),
                    position: p.position,
                });
            }
        }
    }
    points.sort_by(|a, b| a.position.total_cmp(&b.position));
    for (k, p) in points.iter_mut().enumerate() {
        p.id = format!("x{}", k + 1);
    }
    Ok(Layout {
        name: layouts
            .iter()
            .map(|l| l.name.as_str())
            .collect::<Vec<_>>()
            .join("+"),
        description: "union of the campaign's layouts".into(),
        chain: None,
        detector_position: first.detector_position,
        points,
    })
}

/// Runs the campaign; `progress` receives the fraction of cells done.
pub fn run(
    spec: &CampaignSpec,
    bank: &BasisBank,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<CampaignResult, CampaignError> {
    if spec.speeds.is_empty() || spec.cutoffs.is_empty() || spec.methods.is_empty() {
        return Err(CampaignError::Setting {
            field: "grid",
            why: "speeds, cut-offs and methods must not be empty".into(),
        });
    }
    let rate = spec.simulation.rate;
    if let Some(f) = spec
        .cutoffs
        .iter()
        .find(|f| !(**f > 0.0 && **f < 0.5 * rate))
    {
        return Err(CampaignError::Setting {
            field: "cutoffs",
            why: format!("{f} Hz is not between 0 and half the sample rate ({rate} Hz)"),
        });
    }
    let union = union_layout(&spec.layouts)?;
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let total = spec.speeds.len() * spec.cutoffs.len();
    let results: Mutex<Vec<SpeedRow>> = Mutex::new(Vec::new());
    let failure: Mutex<Option<CampaignError>> = Mutex::new(None);
    let worker = || loop {
        let i = next.fetch_add(1, Ordering::Relaxed);
        if i >= spec.speeds.len() || failure.lock().map(|f| f.is_some()).unwrap_or(true) {
            return;
        }
        match speed_row(spec, &union, bank, i, &|| {
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(d as f64 / total as f64);
        }) {
            Ok(row) => {
                if let Ok(mut r) = results.lock() {
                    r.push(row);
                }
            }
            Err(e) => {
                if let Ok(mut f) = failure.lock() {
                    f.get_or_insert(e);
                }
                return;
            }
        }
    };
    std::thread::scope(|s| {
        for _ in 0..spec.threads.max(1) {
            s.spawn(worker);
        }
    });
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e);
    }
    let mut rows = results.into_inner().unwrap_or_default();
    rows.sort_by_key(|r| r.index);
    let simulate_s = rows.iter().map(|r| r.simulate_s).sum();
    let estimate_s = rows.iter().map(|r| r.estimate_s).sum();
    let mut cells: Vec<Cell> = rows.into_iter().flat_map(|r| r.cells).collect();
    let order = |c: &Cell| {
        (
            spec.layouts.iter().position(|l| l.name == c.layout),
            spec.methods.iter().position(|m| *m == c.method),
        )
    };
    cells.sort_by(|a, b| {
        order(a)
            .cmp(&order(b))
            .then(a.speed_mps.total_cmp(&b.speed_mps))
            .then(a.cutoff_hz.total_cmp(&b.cutoff_hz))
    });
    Ok(CampaignResult {
        cells,
        speeds: spec.speeds.clone(),
        cutoffs: spec.cutoffs.clone(),
        layouts: spec.layouts.iter().map(|l| l.name.clone()).collect(),
        methods: spec.methods.clone(),
        simulate_s,
        estimate_s,
    })
}

/// The cells of one grid speed, with the CPU time spent on them.
struct SpeedRow {
    index: usize,
    cells: Vec<Cell>,
    simulate_s: f64,
    estimate_s: f64,
}

/// Every cut-off, layout and method at speed `i`: one integration, many measurements.
/// Flags are counted over all of a cell's draws.
fn speed_row(
    spec: &CampaignSpec,
    union: &Layout,
    bank: &BasisBank,
    i: usize,
    tick: &dyn Fn(),
) -> Result<SpeedRow, CampaignError> {
    let speed = spec.speeds[i];
    let started = std::time::Instant::now();
    let sim = SimulationSpec {
        speed,
        parallel: false,
        ..spec.simulation.clone()
    };
    let clean = simulate_clean(&spec.train, union, &sim, &|_| {})
        .map_err(|source| CampaignError::Model { speed, source })?;
    let simulate_s = started.elapsed().as_secs_f64();
    let started = std::time::Instant::now();
    let mut cells = Vec::new();
    let repeats = spec.repeats.max(1);
    for (j, &cutoff) in spec.cutoffs.iter().enumerate() {
        let seed = cell_seed(spec.seed, i, j);
        // (sum of e_max, worst e_max, sum of e_mean, flags) per (layout, method).
        let mut acc = vec![(0.0, 0.0_f64, 0.0, 0); spec.layouts.len() * spec.methods.len()];
        let mut strain = vec![StrainCell::default(); spec.layouts.len() * spec.methods.len()];
        for r in 0..repeats {
            let pass = clean
                .measure(
                    Some(cutoff),
                    Some(spec.disturbances),
                    seed.wrapping_add(r as u64),
                )
                .map_err(|source| CampaignError::Model { speed, source })?
                .recording;
            let truth: Vec<f64> = pass
                .truth
                .as_ref()
                .map(|t| t.axles.iter().map(|a| a.mean_wheel_load_n()).collect())
                .unwrap_or_default();
            for (li, layout) in spec.layouts.iter().enumerate() {
                let sub = pass.at_points(&layout.positions());
                for (mi, &method) in spec.methods.iter().enumerate() {
                    let config = EstimatorConfig {
                        method,
                        cutoff_hz: Some(cutoff),
                        ..spec.estimator.clone()
                    };
                    let est = estimate(bank, &sub, &config).map_err(|source| {
                        CampaignError::Estimate {
                            layout: layout.name.clone(),
                            method,
                            speed,
                            cutoff,
                            source,
                        }
                    })?;
                    let errors: Vec<f64> = est
                        .axles
                        .iter()
                        .zip(&truth)
                        .map(|(a, n)| ((a.wheel_load_n - n) / n).abs())
                        .collect();
                    let e_max = errors.iter().cloned().fold(0.0, f64::max);
                    let a = &mut acc[li * spec.methods.len() + mi];
                    a.0 += e_max;
                    a.1 = a.1.max(e_max);
                    a.2 += errors.iter().sum::<f64>() / errors.len().max(1) as f64;
                    a.3 += est.flags.len();
                    if spec.axles_from_strain {
                        let cell = &mut strain[li * spec.methods.len() + mi];
                        match weigh_from_strain(bank, &sub, &config) {
                            Ok((est, _, found)) => {
                                let times: Vec<f64> =
                                    found.axles.iter().map(|a| a.time_s).collect();
                                if let Some(t) = DrawTruth::of(&sub, found.frame.x_ref) {
                                    cell.add(&t, &est, &times);
                                }
                            }
                            // No axle found, or none weighed (a speed the strain got wrong,
                            // outside the bank): every axle of the draw missed, the draw
                            // not weighed. Anything else is the campaign's own fault.
                            Err(
                                EstimateError::AxleDetection { .. }
                                | EstimateError::NoAxles
                                | EstimateError::SpeedOutsideBank { .. },
                            ) => {
                                let n = sub.truth.as_ref().map_or(0, |t| t.axles.len());
                                cell.axles += n;
                                cell.missed += n;
                            }
                            Err(source) => {
                                return Err(CampaignError::Estimate {
                                    layout: layout.name.clone(),
                                    method,
                                    speed,
                                    cutoff,
                                    source,
                                })
                            }
                        }
                    }
                }
            }
        }
        for (li, layout) in spec.layouts.iter().enumerate() {
            for (mi, &method) in spec.methods.iter().enumerate() {
                let a = acc[li * spec.methods.len() + mi];
                cells.push(Cell {
                    layout: layout.name.clone(),
                    method,
                    speed_mps: speed,
                    cutoff_hz: cutoff,
                    seed,
                    e_max: a.0 / repeats as f64,
                    e_max_worst: a.1,
                    e_mean: a.2 / repeats as f64,
                    flags: a.3,
                    strain: spec
                        .axles_from_strain
                        .then(|| strain[li * spec.methods.len() + mi].clone().finished()),
                });
            }
        }
        tick();
    }
    Ok(SpeedRow {
        index: i,
        cells,
        simulate_s,
        estimate_s: started.elapsed().as_secs_f64(),
    })
}
