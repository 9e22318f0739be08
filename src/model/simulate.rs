//! A whole simulated pass: both rails integrated, the measurement chain applied, and the
//! result packed as a [`PassRecording`] with its ground truth.
//!
//! The model is planar, so each rail is simulated on its own with that side's wheel loads
//! (equal unless the train description gives a left/right share), and each channel gets
//! its own noise stream.

use serde::{Deserialize, Serialize};

use super::integrator::{run, Kinematics, RunOutput, RunRequest};
use super::measurement::{
    add_strain_noise, position_errors, Butterworth2, Disturbances, FilterStart, Uniform,
    STREAM_POSITIONS, STREAM_STRAIN_BASE,
};
use super::track::{Mesh, MeshParams, Track, TrackParams};
use super::vehicle::{Train, TrainSpec};
use super::ModelError;
use crate::layout::Layout;
use crate::pass::{
    AxleTruth, Direction, GroundTruth, PassRecording, Side, StrainChannel, TrainMessage,
    WheelForce, WheelForces,
};

/// 2026-01-01T00:00:00Z, the default time origin of simulated passes, ns.
pub const DEFAULT_T0_NS: u64 = 1_767_225_600_000_000_000;

/// How to simulate a pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimulationSpec {
    pub station: String,
    pub pass_id: String,
    pub track: TrackParams,
    pub mesh: MeshParams,
    /// Train speed at t = 0, m/s.
    pub speed: f64,
    /// Constant acceleration, m/s² (negative: braking).
    pub accel: f64,
    /// Position of the first axle at t = 0, m. Default: `lead` before the first point.
    pub first_axle: Option<f64>,
    /// Default distance from the first axle at t = 0 to the first measure point, m
    /// (the paper's benchmark: 60.3 − 52.15).
    pub lead: f64,
    /// The run ends when the last axle is this far past the last measure point, m.
    pub tail: f64,
    /// Output sample rate, Hz.
    pub rate: f64,
    /// Largest integration step, s.
    pub dt_max: f64,
    /// Largest distance travelled in one integration step, m.
    pub max_step_travel: f64,
    /// Butterworth cut-off f_n, Hz (Eq. 11); None: no filter.
    pub cutoff: Option<f64>,
    /// Table 6 disturbances (Eqs. 10, 12); None: none.
    pub noise: Option<Disturbances>,
    pub seed: u64,
    /// Time of t = 0, ns since the Unix epoch.
    pub t0_ns: u64,
    /// Integrate the two rails on two threads.
    pub parallel: bool,
    /// Direction of travel. A train running `down` is simulated as the mirror image of
    /// an `up` run about the track's centre (the track is symmetric under it: uniform
    /// sleepers, mesh refined at the mirrored points), and its recording is mapped back:
    /// positions mirrored, and each channel on the track's other rail, since a train
    /// running down has its left wheels on the track's right rail (track sides face
    /// increasing positions). Its `lead`, `tail` and `first_axle` are in the mirrored
    /// frame; the wheel detector must be on the high side of the points.
    #[serde(default = "up")]
    pub direction: Direction,
    /// Record every wheel's contact force in the ground truth. Default: when the train has
    /// tread defects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wheel_forces: Option<bool>,
}

fn up() -> Direction {
    Direction::Up
}

impl Default for SimulationSpec {
    fn default() -> Self {
        SimulationSpec {
            station: "sim".into(),
            pass_id: "sim-1".into(),
            track: TrackParams::default(),
            mesh: MeshParams::default(),
            speed: 10.0,
            accel: 0.0,
            first_axle: None,
            lead: 8.15,
            tail: 2.4,
            rate: 1000.0,
            dt_max: 5e-4,
            max_step_travel: 0.01,
            cutoff: None,
            noise: None,
            seed: 1,
            t0_ns: DEFAULT_T0_NS,
            parallel: true,
            direction: Direction::Up,
            wheel_forces: None,
        }
    }
}

/// A simulated pass.
#[derive(Debug, Clone)]
pub struct SimulatedPass {
    pub recording: PassRecording,
    /// Noise-free, unfiltered strain per channel (same order as the recording), µε.
    pub clean: Vec<Vec<f64>>,
    /// Raw integrator output per side (left, right).
    pub runs: Vec<RunOutput>,
    pub track: TrackParams,
    pub n_dofs: usize,
}

/// Simulates one pass of `train` over `layout`.
pub fn simulate(
    train_spec: &TrainSpec,
    layout: &Layout,
    spec: &SimulationSpec,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<SimulatedPass, ModelError> {
    simulate_clean(train_spec, layout, spec, progress)?.measure(spec.cutoff, spec.noise, spec.seed)
}

fn check_cutoff(spec: &SimulationSpec) -> Result<(), ModelError> {
    match spec.cutoff {
        Some(fc) if !(fc > 0.0 && fc < 0.5 * spec.rate) => Err(ModelError::Setting {
            field: "cutoff",
            value: fc,
            why: "must lie between 0 and half the sample rate",
        }),
        _ => Ok(()),
    }
}

/// The track's centre, about which a `down` run is mirrored, m.
fn mirror_centre(t: &TrackParams) -> f64 {
    t.start + 0.5 * (t.sleepers.saturating_sub(1)) as f64 * t.sleeper_spacing
}

/// `layout` mirrored about `centre` (the same points, ids and order).
fn mirror_layout(layout: &Layout, centre: f64) -> Layout {
    let mut m = layout.clone();
    m.detector_position = 2.0 * centre - layout.detector_position;
    for p in &mut m.points {
        p.position = 2.0 * centre - p.position;
    }
    m
}

/// Integrates both rails for one pass, without the measurement chain.
pub fn simulate_clean(
    train_spec: &TrainSpec,
    layout: &Layout,
    spec: &SimulationSpec,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<CleanPass, ModelError> {
    if let Some((field, value)) = crate::model::first_non_positive(&[
        ("speed", spec.speed),
        ("rate", spec.rate),
        ("dt_max", spec.dt_max),
    ]) {
        return Err(ModelError::Setting {
            field,
            value,
            why: crate::model::NOT_POSITIVE,
        });
    }
    if !spec.accel.is_finite() {
        return Err(ModelError::Setting {
            field: "accel",
            value: spec.accel,
            why: "must be finite",
        });
    }
    check_cutoff(spec)?;
    let mirrored;
    let layout = match spec.direction {
        Direction::Up => layout,
        Direction::Down => {
            mirrored = mirror_layout(layout, mirror_centre(&spec.track));
            &mirrored
        }
    };
    let train = Train::build(train_spec)?;
    let (p_first, p_last) = layout.extent();
    let x0 = spec.first_axle.unwrap_or(p_first - spec.lead);
    let span = train.axle_span();
    let kin = Kinematics {
        first_axle: x0,
        speed: spec.speed,
        accel: spec.accel,
    };
    let distance = (p_last + spec.tail) - (x0 - span);
    let duration = kin.time_to_travel(distance).ok_or(ModelError::Setting {
        field: "accel",
        value: spec.accel,
        why: "the train stops before its last axle has passed the measure points",
    })?;
    let travelled = kin.travel(duration);
    let track_params = spec.track.covering(x0 - span - 2.0, x0 + travelled + 2.4);
    let points = layout.positions();
    let mesh = Mesh::build(&track_params, &spec.mesh, &points)?;
    let track = Track::assemble(&track_params, mesh)?;
    let n_dofs = track.n_dofs();

    let has_defects = train
        .axles
        .iter()
        .any(|a| a.treads.iter().any(|t| !t.is_round()));
    let request = |side: Side| RunRequest {
        track: &track,
        vehicles: train.half_vehicles(side),
        axles: &train.axles,
        kinematics: kin,
        duration,
        output_rate: spec.rate,
        dt_max: spec.dt_max,
        max_step_travel: spec.max_step_travel,
        points: &points,
        record_contact: spec.wheel_forces.unwrap_or(has_defects),
        side,
    };
    // A symmetric train loads both rails alike: one run serves both.
    let symmetric = train
        .half_vehicles(Side::Left)
        .iter()
        .zip(train.half_vehicles(Side::Right))
        .all(|(l, r)| l.load == r.load)
        && train.axles.iter().all(|a| a.treads[0] == a.treads[1]);
    let runs: Vec<RunOutput> = if symmetric {
        let left = run(&request(Side::Left), &mut |f| progress(f))?;
        vec![left.clone(), left]
    } else if spec.parallel {
        let (left, right) = std::thread::scope(|s| {
            let l = s.spawn(|| run(&request(Side::Left), &mut |f| progress(f)));
            let r = run(&request(Side::Right), &mut |_| {});
            (l.join(), r)
        });
        let left = left.map_err(|_| ModelError::Numeric("left-rail run panicked".into()))??;
        vec![left, right?]
    } else {
        let left = run(&request(Side::Left), &mut |f| progress(0.5 * f))?;
        let right = run(&request(Side::Right), &mut |f| progress(0.5 + 0.5 * f))?;
        vec![left, right]
    };

    Ok(CleanPass {
        train_spec: train_spec.clone(),
        layout: layout.clone(),
        spec: spec.clone(),
        train,
        kinematics: kin,
        first_axle: x0,
        duration,
        runs,
        track: track_params,
        n_dofs,
    })
}

/// The physics of a pass before the measurement chain: both rails integrated. The
/// measurement chain (filter, noise, axle-position errors) is applied by
/// [`CleanPass::measure`], so that one integration serves many cut-offs and seeds.
#[derive(Debug, Clone)]
pub struct CleanPass {
    pub train_spec: TrainSpec,
    pub layout: Layout,
    pub spec: SimulationSpec,
    pub train: Train,
    pub kinematics: Kinematics,
    /// Position of the first axle at t = 0, m.
    pub first_axle: f64,
    pub duration: f64,
    /// Raw integrator output per side (left, right).
    pub runs: Vec<RunOutput>,
    pub track: TrackParams,
    pub n_dofs: usize,
}

impl CleanPass {
    /// Applies the measurement chain with this cut-off, these disturbances and this seed
    /// (the rest of the specification as simulated).
    pub fn measure(
        &self,
        cutoff: Option<f64>,
        noise: Option<Disturbances>,
        seed: u64,
    ) -> Result<SimulatedPass, ModelError> {
        let spec = SimulationSpec {
            cutoff,
            noise,
            seed,
            ..self.spec.clone()
        };
        measure(self, &spec)
    }
}

fn measure(c: &CleanPass, spec: &SimulationSpec) -> Result<SimulatedPass, ModelError> {
    let (layout, train, kin, x0, runs) = (&c.layout, &c.train, c.kinematics, c.first_axle, &c.runs);
    check_cutoff(spec)?;
    // Channels: every point, left then right, through the measurement chain.
    let filter = match spec.cutoff {
        Some(fc) => Some(
            Butterworth2::low_pass(fc, spec.rate).ok_or(ModelError::Setting {
                field: "cutoff",
                value: fc,
                why: "cannot design the filter",
            })?,
        ),
        None => None,
    };
    let mut channels = Vec::new();
    let mut clean = Vec::new();
    for (pi, p) in layout.points.iter().enumerate() {
        for (si, side) in Side::BOTH.into_iter().enumerate() {
            let micro: Vec<f64> = runs[si].strain[pi].iter().map(|e| e * 1e6).collect();
            let mut samples = match &filter {
                Some(f) => f.apply(&micro, FilterStart::SteadyState),
                None => micro.clone(),
            };
            if let Some(d) = &spec.noise {
                let mut rng = Uniform::new(spec.seed, STREAM_STRAIN_BASE + (2 * pi + si) as u64);
                let dm = Disturbances {
                    strain_mean: d.strain_mean * 1e6,
                    strain_amplitude: d.strain_amplitude * 1e6,
                    ..*d
                };
                add_strain_noise(&mut samples, &dm, &mut rng);
            }
            clean.push(micro);
            channels.push(StrainChannel {
                point: p.id.clone(),
                position_m: p.position,
                side,
                sample_rate_hz: spec.rate,
                start_ns: spec.t0_ns,
                samples,
            });
        }
    }

    // The speed/axle message, with Eq. (10) errors on the axle positions.
    let n_axles = train.axles.len();
    let errors = match &spec.noise {
        Some(d) => position_errors(n_axles, d, &mut Uniform::new(spec.seed, STREAM_POSITIONS)),
        None => vec![0.0; n_axles],
    };
    let measured: Vec<f64> = train
        .axles
        .iter()
        .zip(&errors)
        .map(|(a, e)| x0 - a.behind_first + e)
        .collect();
    let det = layout.detector_position;
    // Time at which each axle passes the detector (extrapolated backwards with the same
    // kinematics when it is already past at t = 0).
    let times: Vec<f64> = measured
        .iter()
        .map(|&x| kin.time_to_travel(det - x))
        .collect::<Option<_>>()
        .ok_or(ModelError::Setting {
            field: "accel",
            value: spec.accel,
            why: "an axle never reaches the wheel detector",
        })?;
    // Integer arithmetic: an f64 holds epoch nanoseconds only to 256 ns.
    let to_ns = |t: f64| (spec.t0_ns as i128 + (t * 1e9).round() as i128).max(0) as u64;
    let message = TrainMessage {
        train_id: spec.pass_id.clone(),
        // What the detector measures: the first axle's speed as it passes.
        speed_mps: kin.speed_at(times[0]),
        direction: Direction::Up,
        reference_position_m: det,
        first_axle_time_ns: to_ns(times[0]),
        axle_distances_m: measured.iter().map(|x| measured[0] - x).collect(),
        axle_times_ns: Some(times.iter().map(|&t| to_ns(t)).collect()),
        axle_speeds_mps: Some(times.iter().map(|&t| kin.speed_at(t)).collect()),
        vehicles: None,
        detectors: None,
    };

    let left = train.static_wheel_loads(Side::Left);
    let right = train.static_wheel_loads(Side::Right);
    let axles = train
        .axles
        .iter()
        .enumerate()
        .map(|(k, a)| AxleTruth {
            vehicle: a.vehicle,
            left_n: left[k],
            right_n: right[k],
            initial_position_m: x0 - a.behind_first,
            wheel_radius_m: Some(a.treads[0].radius),
            defects: a.defects.clone(),
        })
        .collect();
    let wheel_forces = (!runs[0].contact.is_empty()).then(|| WheelForces {
        sample_rate_hz: spec.rate,
        wheels: (0..n_axles)
            .flat_map(|k| Side::BOTH.map(|side| (k, side)))
            .map(|(k, side)| {
                let all = &runs[side as usize].contact[k];
                let near = near_points(c, x0 - train.axles[k].behind_first, all.len());
                WheelForce {
                    axle: k + 1,
                    side,
                    static_n: runs[side as usize].static_contact[k],
                    first_sample: near.start,
                    samples_n: all[near].to_vec(),
                }
            })
            .collect(),
    });
    let (mut channels, mut clean, mut message, mut axles): (_, _, _, Vec<AxleTruth>) =
        (channels, clean, message, axles);
    if spec.direction == Direction::Down {
        // Back from the mirrored up-run: positions mirrored, each channel on the track's
        // other rail (pairs stay left then right), the message running down.
        let c2 = 2.0 * mirror_centre(&spec.track);
        for ch in &mut channels {
            ch.position_m = c2 - ch.position_m;
            ch.side = ch.side.opposite();
        }
        for k in (0..channels.len()).step_by(2) {
            channels.swap(k, k + 1);
            clean.swap(k, k + 1);
        }
        message.direction = Direction::Down;
        message.reference_position_m = c2 - message.reference_position_m;
        for a in &mut axles {
            a.initial_position_m = c2 - a.initial_position_m;
        }
    }
    let model = serde_json::json!({
        "train": c.train_spec,
        "layout": layout,
        "simulation": spec,
        "track_used": c.track,
        "n_dofs": c.n_dofs,
        "dt": runs[0].dt,
        "steps": runs[0].steps,
        "duration_s": c.duration,
    });
    Ok(SimulatedPass {
        recording: PassRecording {
            station: spec.station.clone(),
            pass_id: spec.pass_id.clone(),
            channels,
            train: message,
            truth: Some(GroundTruth {
                axles,
                t0_ns: spec.t0_ns,
                speed_mps: spec.speed,
                acceleration_mps2: spec.accel,
                model,
                wheel_forces,
            }),
        },
        clean,
        runs: runs.clone(),
        track: c.track.clone(),
        n_dofs: c.n_dofs,
    })
}

/// How far either side of the measure points the truth keeps a wheel's contact force, m:
/// more than one circumference of a 0.625 m wheel, so that the force of every turn of
/// the wheel that can touch the points is there.
pub const WHEEL_FORCE_MARGIN_M: f64 = 4.0;

/// The output samples (of `len`) during which an axle that starts at `x0` is within
/// [`WHEEL_FORCE_MARGIN_M`] of the measure points.
fn near_points(c: &CleanPass, x0: f64, len: usize) -> std::ops::Range<usize> {
    let (first, last) = c.layout.extent();
    // Never reached: before the start if behind it (an accelerating train that was not
    // yet moving), past the end if ahead.
    let at = |x: f64| match c.kinematics.time_to_travel(x - x0) {
        Some(t) => t * c.spec.rate,
        None if x < x0 => 0.0,
        None => len as f64,
    };
    let lo = at(first - WHEEL_FORCE_MARGIN_M).ceil().max(0.0) as usize;
    let hi = (at(last + WHEEL_FORCE_MARGIN_M).floor() + 1.0).clamp(0.0, len as f64) as usize;
    lo.min(hi)..hi
}
