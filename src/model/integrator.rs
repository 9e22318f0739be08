//! Time integration of the coupled track–train system along one rail.
//!
//! Scheme: BDF2 on M·ü + C·u̇ + K·u = f. It is second order and L-stable. L-stability
//! matters here: the Rayleigh term β_r·K (Eq. 2) makes the high rail modes overdamped
//! with poles near −β_r·ω², up to 10⁸ s⁻¹ on a fine mesh. Trapezoidal Newmark rings on
//! such modes (amplification → −1), and generalised-α amplified them in our probes
//! (see `docs/model.md`). BDF2 damps them in one step and keeps the slow pole −1/β_r
//! (the speed-dependent lag of the strain peak) accurate.
//!
//! Structure per step (dt constant, so the effective matrices are constant):
//! - the rail's effective matrix B = K + c·C + c²·M (c = 3/(2dt)) is banded and factored
//!   once per run;
//! - each vehicle's D = K_v + c·C_v + c²·M_v is factored once (nalgebra, small blocks);
//! - the moving wheels couple the two through the contact springs of Eqs. 6–9 (one
//!   rank-one term per wheel, which moves). They are eliminated exactly by a Schur
//!   complement on the contact forces P: (I + HᵀB⁻¹G + S·Y)·P = b, where the entries of
//!   B⁻¹ come from cached columns near the wheels. This system has one row per wheel.
//! - Loss of contact is a unilateral constraint: wheels whose force would be tensile are
//!   set free (P = 0) and the step is solved again.
//!
//! The contact damping uses the total time derivative of the mean rail displacement under
//! the moving segment, ḟ = gᵀu̇ + V·(∂g/∂x)ᵀu.

use nalgebra::{Cholesky, DMatrix, DVector, Dyn};

use super::banded::{BandCholesky, FullBand, SymBand};
use super::contact::ContactSystem;
use super::statics::static_equilibrium;
use super::track::{hermite, SparseVec, Track};
use super::tread::Tread;
use super::vehicle::{Axle, HalfVehicle};
use super::ModelError;
use crate::pass::Side;

/// Longitudinal motion of the train: first-axle position x(t) = x₀ + V₀t + ½at².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kinematics {
    /// Position of the first axle at t = 0, m.
    pub first_axle: f64,
    /// Speed at t = 0, m/s.
    pub speed: f64,
    /// Constant acceleration, m/s².
    pub accel: f64,
}

impl Kinematics {
    pub fn travel(&self, t: f64) -> f64 {
        self.speed * t + 0.5 * self.accel * t * t
    }

    pub fn speed_at(&self, t: f64) -> f64 {
        self.speed + self.accel * t
    }

    /// Time at which the train has travelled `distance` (negative: before t = 0, on the
    /// same kinematics), or None if it never gets there (it stops first, or never moves).
    pub fn time_to_travel(&self, distance: f64) -> Option<f64> {
        let disc = self.speed * self.speed + 2.0 * self.accel * distance;
        if disc < 0.0 {
            return None;
        }
        // 2d / (v + √(v² + 2ad)): the stable root, valid for any acceleration.
        let den = self.speed + disc.sqrt();
        (den > 0.0).then(|| 2.0 * distance / den)
    }
}

/// What to integrate and what to record.
pub struct RunRequest<'a> {
    pub track: &'a Track,
    pub vehicles: &'a [HalfVehicle],
    pub axles: &'a [Axle],
    pub kinematics: Kinematics,
    /// Simulated time, s.
    pub duration: f64,
    /// Output sample rate, Hz.
    pub output_rate: f64,
    /// Largest integration step, s (the step divides the output period exactly).
    pub dt_max: f64,
    /// Largest distance the train may travel in one step, m.
    pub max_step_travel: f64,
    /// Rail-foot strain is recorded at these track positions.
    pub points: &'a [f64],
    /// Also record every wheel's contact force, its lift and its suspension force.
    pub record_contact: bool,
    /// The rail: which side of the train's wheels run on it (their treads differ).
    pub side: Side,
}

/// What a run produced.
#[derive(Debug, Clone)]
pub struct RunOutput {
    /// Rail-foot strain (dimensionless) per point, per output sample from t = 0.
    pub strain: Vec<Vec<f64>>,
    /// Contact force per wheel (train order) per output sample (N), when requested: at
    /// t = 0 the static one, after it the mean over the output period centred on the
    /// sample (the last sample's over the half the run covers): a box prefilter before
    /// the sampling.
    pub contact: Vec<Vec<f64>>,
    /// Vertical displacement of each wheelset from the start, per output sample (m, up),
    /// when the contact forces are requested.
    pub wheel_lift: Vec<Vec<f64>>,
    /// The force of each wheelset's own vehicle on it (gravity and suspension, N, up), per
    /// output sample, when the contact forces are requested: in flight, its mass times
    /// its acceleration.
    pub wheel_spring: Vec<Vec<f64>>,
    /// Contact forces in the initial static equilibrium, N.
    pub static_contact: Vec<f64>,
    /// Integration step used, s.
    pub dt: f64,
    /// The step the tread defects ask for ([`STEPS_PER_DEFECT`]), s, where they set `dt`.
    pub defect_step: Option<f64>,
    pub steps: usize,
}

/// Limits that keep absurd settings from exhausting memory or time.
const MAX_SAMPLES: usize = 100_000_000;
const MAX_STEPS: usize = 1_000_000_000;

/// Radius of the cached columns of B⁻¹ and of the wheel-to-wheel coupling in one step.
/// The effective matrix's Green's function decays like e^(−λx) with λ ≈ 1.7–1.9 m⁻¹
/// for dt ≤ 0.5 ms (measured: 6·10⁻⁸ of its peak at 9 m, 2·10⁻¹⁶ at 20 m). Truncating a
/// column leaves a step in u at its edge, and the strain functional's 2 mm stencil
/// amplifies a step by 1/h²: at 12 m that showed as 0.05 µε spikes in the gauge signal;
/// at 20 m the step is about 10⁻¹⁹ m and invisible.
const INFLUENCE_RADIUS: f64 = 20.0;

/// The part of the rail that is stepped: DOFs `lo..hi`, with the Cholesky factor of the
/// effective matrix restricted to them. Outside, the rail is clamped at rest, a
/// consistent homogeneous Dirichlet condition, so the windowed scheme stays stable.
/// With `MARGIN` = 40 m the gauge strain agrees with a full-track run to 1.3·10⁻⁴ µε
/// (7·10⁻⁷ of the peak; measured on the benchmark train at 15 m/s).
struct RailWindow {
    lo: usize,
    hi: usize,
    factor: BandCholesky,
}

impl RailWindow {
    /// Margin kept between the wheels and the window edges, m.
    const MARGIN: f64 = 40.0;
    /// Extra length given to a new window so that it moves only now and then, m.
    const SLACK: f64 = 20.0;

    fn covers(&self, nodes: &[f64], xmin: f64, xmax: f64) -> bool {
        let n_nodes = nodes.len();
        let at_start = self.lo == 0;
        let at_end = self.hi >= 2 * n_nodes;
        (at_start || nodes[self.lo / 2] <= xmin - Self::MARGIN)
            && (at_end || nodes[(self.hi / 2).min(n_nodes - 1)] >= xmax + Self::MARGIN)
    }

    fn around(
        b_eff: &SymBand,
        nodes: &[f64],
        xmin: f64,
        xmax: f64,
    ) -> Result<RailWindow, ModelError> {
        let pad = Self::MARGIN + Self::SLACK;
        let lo = 2 * nodes.partition_point(|&p| p < xmin - pad);
        let hi = (2 * nodes.partition_point(|&p| p <= xmax + pad)).min(b_eff.n());
        let factor = b_eff
            .sub(lo, hi)
            .cholesky()
            .map_err(|e| ModelError::Numeric(format!("rail effective matrix: {e}")))?;
        Ok(RailWindow { lo, hi, factor })
    }
}

/// Cached columns of the window's B⁻¹, indexed by global DOF, each kept only within
/// `INFLUENCE_RADIUS` of its DOF as (first global row, values).
struct ColumnCache {
    cols: Vec<Option<(usize, Vec<f64>)>>,
    scratch: Vec<f64>,
}

impl ColumnCache {
    fn new(n: usize) -> ColumnCache {
        ColumnCache {
            cols: vec![None; n],
            scratch: vec![0.0; n],
        }
    }

    fn clear(&mut self) {
        self.cols.iter_mut().for_each(|c| *c = None);
    }

    fn ensure(&mut self, j: usize, win: &RailWindow, track: &Track) {
        if self.cols[j].is_some() {
            return;
        }
        let nodes = &track.mesh.nodes;
        let x = nodes[j / 2];
        let lo = (2 * nodes.partition_point(|&p| p < x - INFLUENCE_RADIUS)).max(win.lo);
        let hi = (2 * nodes.partition_point(|&p| p <= x + INFLUENCE_RADIUS)).min(win.hi);
        let (llo, lhi, lj) = (lo - win.lo, hi - win.lo, j - win.lo);
        let b = &mut self.scratch;
        b[llo..lhi].iter_mut().for_each(|v| *v = 0.0);
        b[lj] = 1.0;
        win.factor.solve_window(b, lj, llo, lhi);
        self.cols[j] = Some((lo, b[llo..lhi].to_vec()));
    }

    fn col(&self, j: usize) -> (usize, &[f64]) {
        match &self.cols[j] {
            Some((lo, c)) => (*lo, c.as_slice()),
            None => (0, &[]),
        }
    }

    /// Drops columns of DOFs behind position `x` (no wheel will come back to them).
    fn evict_behind(&mut self, track: &Track, x: f64) {
        let end = 2 * track.mesh.nodes.partition_point(|&p| p < x);
        for c in &mut self.cols[..end] {
            *c = None;
        }
    }
}

struct VehicleStep {
    chol: Cholesky<f64, Dyn>,
    /// D⁻¹·E: response of every DOF to a unit upward force on each wheel.
    g: DMatrix<f64>,
    /// Eᵀ·D⁻¹·E.
    y: DMatrix<f64>,
}

/// Integrates one rail's pass from the static equilibrium.
pub fn run(req: &RunRequest, progress: &mut dyn FnMut(f64)) -> Result<RunOutput, ModelError> {
    let track = req.track;
    let n = track.n_dofs();
    if let Some((field, value)) = crate::model::first_non_positive(&[
        ("duration", req.duration),
        ("output_rate", req.output_rate),
        ("dt_max", req.dt_max),
        ("max_step_travel", req.max_step_travel),
    ]) {
        return Err(ModelError::Setting {
            field,
            value,
            why: crate::model::NOT_POSITIVE,
        });
    }
    let period = 1.0 / req.output_rate;
    let kin = req.kinematics;
    let top_speed = kin.speed.max(kin.speed_at(req.duration)).max(1e-9);
    let by_defects = defect_step(req, top_speed);
    let by_settings = req.dt_max.min(req.max_step_travel / top_speed);
    let dt_cap = by_settings.min(by_defects);
    let substeps = (period / dt_cap - 1e-9).ceil().max(1.0) as usize;
    let dt = period / substeps as f64;
    let samples_f = (req.duration * req.output_rate).floor() + 1.0;
    let steps_f = (samples_f - 1.0) * substeps as f64;
    if samples_f > MAX_SAMPLES as f64 || steps_f > MAX_STEPS as f64 {
        return Err(ModelError::Setting {
            field: "duration",
            value: req.duration,
            why: "the run would need more than 10⁸ output samples or 10⁹ integration steps",
        });
    }
    let samples = samples_f as usize;
    let steps = (samples - 1) * substeps;
    let t_end = (samples - 1) as f64 * period;
    if kin.speed_at(t_end) <= 0.0 || kin.speed <= 0.0 {
        return Err(ModelError::Setting {
            field: "speed",
            value: kin.speed_at(t_end),
            why: "the train must keep moving forward during the run",
        });
    }

    // Wheels: (vehicle, local DOF, axle), in train order.
    let mut wheels = Vec::new();
    for (vi, v) in req.vehicles.iter().enumerate() {
        for (&d, &a) in v.wheel_dofs.iter().zip(&v.axles) {
            wheels.push((vi, d, a));
        }
    }
    let nw = wheels.len();
    // The treads of the wheels on this rail; round ones take no part in the contact gap.
    let treads: Vec<Option<&Tread>> = wheels
        .iter()
        .map(|&(_, _, a)| Some(req.axles[a].tread(req.side)).filter(|t| !t.is_round()))
        .collect();
    let x0: Vec<f64> = req
        .axles
        .iter()
        .map(|a| kin.first_axle - a.behind_first)
        .collect();
    let strain_fns: Vec<SparseVec> = req
        .points
        .iter()
        .map(|&p| track.strain_functional(p))
        .collect::<Result<_, _>>()?;

    // Static equilibrium and the convected initial velocity of the rail.
    let st = static_equilibrium(track, req.vehicles, req.axles, &x0)?;
    let mut u = st.track.clone();
    let mut v = convected_velocity(track, &u, kin.speed);
    let mut q: Vec<DVector<f64>> = st.vehicles.clone();
    let mut qd: Vec<DVector<f64>> = q.iter().map(|x| DVector::zeros(x.len())).collect();
    let mut u_prev: Vec<f64> = u.iter().zip(&v).map(|(a, b)| a - dt * b).collect();
    let mut v_prev = v.clone();
    let mut q_prev = q.clone();
    let mut qd_prev = qd.clone();

    // Constant effective matrices.
    let c1 = 1.5 / dt;
    let b_eff = track
        .stiffness
        .combine(1.0, &track.damping, c1)
        .combine(1.0, &track.mass, c1 * c1);
    let nodes = &track.mesh.nodes;
    let x0_min = x0.iter().cloned().fold(f64::INFINITY, f64::min);
    let x0_max = x0.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let span = |travel: f64| (x0_min + travel, x0_max + travel);
    let (xmin, xmax) = span(0.0);
    let mut win = RailWindow::around(&b_eff, nodes, xmin, xmax)?;
    clamp_outside(
        &mut [&mut u, &mut v, &mut u_prev, &mut v_prev],
        win.lo,
        win.hi,
    );
    let mut vsteps = Vec::with_capacity(req.vehicles.len());
    for veh in req.vehicles {
        let d = &veh.stiffness + &veh.damping * c1 + &veh.mass * (c1 * c1);
        let chol = Cholesky::new(d).ok_or_else(|| {
            ModelError::Numeric(format!(
                "vehicle {}: effective matrix not positive definite",
                veh.id
            ))
        })?;
        let nv = veh.n_dofs();
        let mut e = DMatrix::zeros(nv, veh.wheel_dofs.len());
        for (k, &w) in veh.wheel_dofs.iter().enumerate() {
            e[(w, k)] = 1.0;
        }
        let g = chol.solve(&e);
        let y = e.transpose() * &g;
        vsteps.push(VehicleStep { chol, g, y });
    }
    // Wheels are numbered vehicle by vehicle: the first wheel of each vehicle.
    let first_wheel: Vec<usize> = req
        .vehicles
        .iter()
        .scan(0, |acc, veh| {
            let f = *acc;
            *acc += veh.wheel_dofs.len();
            Some(f)
        })
        .collect();
    // Index of each wheel within its vehicle.
    let local: Vec<usize> = wheels
        .iter()
        .enumerate()
        .map(|(k, &(vi, _, _))| k - first_wheel[vi])
        .collect();

    let mut cache = ColumnCache::new(n);
    let mass_full = FullBand::from_sym(&track.mass);
    let damping_full = FullBand::from_sym(&track.damping);
    let per_wheel = || {
        if req.record_contact {
            vec![Vec::with_capacity(samples); nw]
        } else {
            Vec::new()
        }
    };
    let mut out = RunOutput {
        strain: vec![Vec::with_capacity(samples); req.points.len()],
        contact: per_wheel(),
        wheel_lift: per_wheel(),
        wheel_spring: per_wheel(),
        static_contact: st.contact_forces.clone(),
        dt,
        defect_step: (by_defects < by_settings).then_some(by_defects),
        steps,
    };
    for (s, f) in out.strain.iter_mut().zip(&strain_fns) {
        s.push(f.dot(&u));
    }
    if req.record_contact {
        for (k, &(_, _, a)) in wheels.iter().enumerate() {
            out.contact[k].push(st.contact_forces[a]);
        }
        record_wheels(&mut out, req.vehicles, &wheels, (&q, &qd), &st.vehicles);
    }
    // A at t = 0 is the static force (the statics take the round wheels').
    let mut means = req.record_contact.then(|| {
        PeriodMeans::new(
            period,
            wheels.iter().map(|w| st.contact_forces[w.2]).collect(),
        )
    });

    let mut vhat = vec![0.0; n];
    let mut work = vec![0.0; n];
    let mut z = vec![0.0; n];
    let mut active = vec![true; nw];
    let mut patches: Vec<(SparseVec, SparseVec)> = vec![Default::default(); nw];
    let mut h: Vec<SparseVec> = vec![SparseVec::default(); nw];
    let mut xw = vec![0.0; nw];
    let mut zg: Vec<(usize, Vec<f64>)> = vec![(0, Vec::new()); nw];
    // Wheels interact within INFLUENCE_RADIUS through the rail and within their vehicle;
    // their spacing is fixed, so the band of the contact system is known up front.
    let bw = (0..nw)
        .flat_map(|i| (0..nw).map(move |j| (i, j)))
        .filter(|&(i, j)| {
            wheels[i].0 == wheels[j].0
                || (x0[wheels[i].2] - x0[wheels[j].2]).abs() <= INFLUENCE_RADIUS
        })
        .map(|(i, j)| i.abs_diff(j))
        .max()
        .unwrap_or(0);
    let mut w_mat = ContactSystem::new(nw, bw);
    let mut p = vec![0.0; nw];
    let mut rhs0 = DVector::<f64>::zeros(nw);
    let mut s_w = vec![0.0; nw];
    let mut y0 = vec![0.0; nw];
    let mut q0: Vec<DVector<f64>> = q.clone();
    let report_every = (steps / 200).max(1);

    for step in 1..=steps {
        let t = step as f64 * dt;
        let travel = kin.travel(t);
        let speed = kin.speed_at(t);

        // History terms: u̇ = c1·u + v̂, ü = c1·u̇ + â.
        let (xmin, xmax) = span(travel);
        if !win.covers(nodes, xmin, xmax) {
            win = RailWindow::around(&b_eff, nodes, xmin, xmax)?;
            clamp_outside(
                &mut [&mut u, &mut v, &mut u_prev, &mut v_prev],
                win.lo,
                win.hi,
            );
            cache.clear();
        }
        let (lo, hi) = (win.lo, win.hi);
        let (wlo, whi) = (lo.saturating_sub(3), (hi + 3).min(n));
        for i in wlo..whi {
            vhat[i] = (-4.0 * u[i] + u_prev[i]) / (2.0 * dt);
            let ahat = (-4.0 * v[i] + v_prev[i]) / (2.0 * dt);
            work[i] = c1 * vhat[i] + ahat;
        }
        // r_t = −M·(c1·v̂ + â) − C·v̂
        FullBand::neg_mul2(&mass_full, &work, &damping_full, &vhat, &mut z, lo..hi);
        win.factor.solve_in_place(&mut z[lo..hi]);

        // Vehicles.
        let mut vhat_v: Vec<DVector<f64>> = Vec::with_capacity(req.vehicles.len());
        for (vi, veh) in req.vehicles.iter().enumerate() {
            let vh = (&q[vi] * -4.0 + &q_prev[vi]) / (2.0 * dt);
            let ah = (&qd[vi] * -4.0 + &qd_prev[vi]) / (2.0 * dt);
            let mut r = &veh.load - &veh.damping * &vh - &veh.mass * (&vh * c1 + ah);
            vsteps[vi].chol.solve_mut(&mut r);
            q0[vi] = r;
            vhat_v.push(vh);
        }

        // Contact patches, their DOF columns of B⁻¹, and the wheel-force system.
        for (k, &(vi, d, a)) in wheels.iter().enumerate() {
            let x = x0[a] + travel;
            xw[k] = x;
            let c = &req.axles[a].contact;
            let (g, dg) = &mut patches[k];
            track
                .patch_into(x, c.segment, g, dg)
                .map_err(|_| ModelError::OffTrack {
                    axle: a + 1,
                    position: x,
                    time: t,
                })?;
            s_w[k] = c.stiffness + c.damping * c1;
            // h = s·g + C_c·V·∂g/∂x
            let hk = &mut h[k];
            hk.idx.clear();
            hk.val.clear();
            hk.idx.extend_from_slice(&g.idx);
            hk.val.extend(g.val.iter().map(|v| v * s_w[k]));
            for (&i, &dv) in dg.idx.iter().zip(&dg.val) {
                hk.push(i, c.damping * speed * dv);
            }
            for &j in &g.idx {
                cache.ensure(j, &win, track);
            }
            y0[k] = q0[vi][d];
            rhs0[k] = hk.dot(&z) - s_w[k] * y0[k] + c.damping * (g.dot(&vhat) - vhat_v[vi][d]);
            // Eq. 8 with r = R − Δ(θ): the tread's depth opens the gap, and its rate (dΔ/ds·V)
            // the damper's.
            rhs0[k] -= tread_terms(c, treads[k], travel, speed);
        }
        // Z_v = B⁻¹g_v (dense over the columns' window), then W = HᵀZ (+ S·Y within a
        // vehicle).
        for (vj, (g, _)) in patches.iter().enumerate() {
            let (zlo, zv) = &mut zg[vj];
            let (mut a, mut b) = (usize::MAX, 0);
            for &j in &g.idx {
                let (clo, col) = cache.col(j);
                a = a.min(clo);
                b = b.max(clo + col.len());
            }
            *zlo = a;
            zv.clear();
            zv.resize(b.saturating_sub(a), 0.0);
            for (&j, &gj) in g.idx.iter().zip(&g.val) {
                let (clo, col) = cache.col(j);
                for (zi, ci) in zv[clo - a..clo - a + col.len()].iter_mut().zip(col) {
                    *zi += gj * ci;
                }
            }
        }
        w_mat.clear();
        for wi in 0..nw {
            for vj in w_mat.row_range(wi) {
                let (zlo, zv) = &zg[vj];
                let mut acc = 0.0;
                if (xw[wi] - xw[vj]).abs() <= INFLUENCE_RADIUS {
                    for (&i, &hi) in h[wi].idx.iter().zip(&h[wi].val) {
                        if let Some(z) = i.checked_sub(*zlo).and_then(|r| zv.get(r)) {
                            acc += hi * z;
                        }
                    }
                }
                if wheels[wi].0 == wheels[vj].0 {
                    acc += s_w[wi] * vsteps[wheels[wi].0].y[(local[wi], local[vj])];
                }
                w_mat.set(wi, vj, acc);
            }
        }
        // Active-set loop for the unilateral contact.
        let mut settled = false;
        for _ in 0..=nw {
            w_mat
                .solve(&active, rhs0.as_slice(), &mut p)
                .ok_or_else(|| {
                    ModelError::Numeric(format!("singular contact system at t = {t} s"))
                })?;
            let mut changed = false;
            for wi in 0..nw {
                let lin = rhs0[wi] - w_mat.row_dot(wi, &p);
                if active[wi] && p[wi] < 0.0 {
                    active[wi] = false;
                    changed = true;
                } else if !active[wi] && lin > 0.0 {
                    active[wi] = true;
                    changed = true;
                }
            }
            if !changed {
                settled = true;
                break;
            }
        }
        if !settled {
            return Err(ModelError::Numeric(format!(
                "the wheel contact set did not settle at t = {t} s"
            )));
        }

        // New state: u = z − Σ P_v·B⁻¹g_v, q = q0 + D⁻¹E·P.
        u_prev[lo..hi].copy_from_slice(&u[lo..hi]);
        v_prev[lo..hi].copy_from_slice(&v[lo..hi]);
        u[lo..hi].copy_from_slice(&z[lo..hi]);
        for (k, (zlo, zv)) in zg.iter().enumerate() {
            if p[k] != 0.0 {
                for (ui, zi) in u[*zlo..*zlo + zv.len()].iter_mut().zip(zv) {
                    *ui -= p[k] * zi;
                }
            }
        }
        for i in lo..hi {
            v[i] = c1 * u[i] + vhat[i];
        }
        for (vi, _) in req.vehicles.iter().enumerate() {
            let (first, count) = (first_wheel[vi], req.vehicles[vi].wheel_dofs.len());
            let pv = DVector::from_column_slice(&p[first..first + count]);
            let qn = &q0[vi] + &vsteps[vi].g * pv;
            let qdn = &qn * c1 + &vhat_v[vi];
            q_prev[vi] = std::mem::replace(&mut q[vi], qn);
            qd_prev[vi] = std::mem::replace(&mut qd[vi], qdn);
        }
        if let Some(means) = means.as_mut() {
            let at: Vec<WheelAt> = wheels
                .iter()
                .enumerate()
                .map(|(k, &(vi, d, a))| WheelAt {
                    patch: &patches[k],
                    contact: &req.axles[a].contact,
                    tread: treads[k],
                    y: (q[vi][d], qd[vi][d]),
                })
                .collect();
            means.step((t, dt), &kin, (&u, &v), &at, &mut out.contact);
        }
        if step % substeps == 0 {
            for (s, f) in out.strain.iter_mut().zip(&strain_fns) {
                s.push(f.dot(&u));
            }
            if req.record_contact {
                record_wheels(&mut out, req.vehicles, &wheels, (&q, &qd), &st.vehicles);
            }
        }
        if step % 64 == 0 {
            let last = xw.iter().cloned().fold(f64::INFINITY, f64::min);
            cache.evict_behind(track, last - 1.0);
        }
        if step % report_every == 0 {
            progress(step as f64 / steps as f64);
        }
        if !p.iter().all(|f| f.is_finite()) {
            return Err(ModelError::Numeric(format!(
                "solution diverged at t = {t} s"
            )));
        }
    }
    if let Some(means) = means.filter(|_| steps > 0) {
        means.finish(&mut out.contact);
    }
    progress(1.0);
    Ok(out)
}

/// Integration steps over the shortest defect on the treads of a run's wheels.
pub const STEPS_PER_DEFECT: f64 = 20.0;

/// The largest step that resolves the run's tread defects: [`STEPS_PER_DEFECT`] steps over
/// the shortest (a flat's length, a harmonic's wavelength) at `top_speed`, and as many
/// over the contact's own period 2π·√(m/K_c) of a defective wheel, which rings when it
/// lands. Infinite when every wheel is round.
fn defect_step(req: &RunRequest, top_speed: f64) -> f64 {
    let mut step = f64::INFINITY;
    for veh in req.vehicles {
        for (&d, &a) in veh.wheel_dofs.iter().zip(&veh.axles) {
            let axle = &req.axles[a];
            let Some(feature) = axle.tread(req.side).shortest_feature() else {
                continue;
            };
            let period = std::f64::consts::TAU * (veh.mass[(d, d)] / axle.contact.stiffness).sqrt();
            step = step
                .min(feature / top_speed / STEPS_PER_DEFECT)
                .min(period / STEPS_PER_DEFECT);
        }
    }
    step
}

/// Appends each wheel's lift (from its static position) and the force of its vehicle on
/// it ([`vehicle_force`]).
fn record_wheels(
    out: &mut RunOutput,
    vehicles: &[HalfVehicle],
    wheels: &[(usize, usize, usize)],
    (q, qd): (&[DVector<f64>], &[DVector<f64>]),
    q_static: &[DVector<f64>],
) {
    for (k, &(vi, d, _)) in wheels.iter().enumerate() {
        out.wheel_lift[k].push(q[vi][d] - q_static[vi][d]);
        out.wheel_spring[k].push(vehicle_force(&vehicles[vi], d, (&q[vi], &qd[vi])));
    }
}

/// The force of a vehicle on its wheelset at DOF `d` (gravity and suspension:
/// f − K·q − C·q̇ there, N, up).
fn vehicle_force(veh: &HalfVehicle, d: usize, (q, qd): (&DVector<f64>, &DVector<f64>)) -> f64 {
    veh.load[d] - veh.stiffness.row(d).dot(&q.transpose()) - veh.damping.row(d).dot(&qd.transpose())
}

/// The tread's share of the contact force, K_c·Δ + C_c·V·dΔ/ds, at travel `s` and speed
/// `speed` (0 for a round wheel).
fn tread_terms(
    c: &super::vehicle::ContactParams,
    tread: Option<&Tread>,
    s: f64,
    speed: f64,
) -> f64 {
    tread.map_or(0.0, |tr| {
        let (depth, rate) = tr.depth(s);
        c.stiffness * depth + c.damping * speed * rate
    })
}

/// Points a step at which a defective wheel's force is taken for its period's mean (even,
/// as [`PeriodMeans::step`] needs).
const MEAN_POINTS: usize = 16;

/// Each wheel's contact force as its mean over the output period centred on each sample.
///
/// A flat's landing makes the force a ramp that drops by the contact damper's share
/// (C_c·V·Δ′, Eq. 9 with r = R − Δ) where the flat's trailing edge passes: a jump within
/// one output period. A sample at 10 kHz falls anywhere on the ramp's last period: one
/// pass's landings through a 1.5 kHz chain scattered over 77–90 kN (an empty wagon's 60
/// mm flat at 25 m/s), where the force sampled at 80 kHz gives 84–87 kN. A period's mean
/// (a box prefilter before the sampling) weighs the ramp and the drop by how much of the
/// period each holds.
///
/// Between two step ends the force is P(t) = max(0, A(t) − K_c·Δ(s) − C_c·V·Δ′(s)), with
/// A = K_c·(f − y_w) + C_c·(ḟ − ẏ_w) the rail's and the wheel's own motion (Eq. 9; the
/// integrator's contact at a step end is exactly A less the tread's terms), taken linear
/// between the ends, and the tread's depth Δ at the travel s exact at [`MEAN_POINTS`]
/// points a step.
struct PeriodMeans {
    /// Seconds per output period.
    period: f64,
    /// Each wheel's A at the last step end, N.
    a_last: Vec<f64>,
    /// The open period's index (sample 0 is the static force: its period is not kept).
    open: usize,
    /// Each wheel's ∫P dt so far over the open period, N·s.
    sums: Vec<f64>,
    /// ... and over the next (a step is no longer than a period: it reaches no further).
    next: Vec<f64>,
}

/// A wheel at a step end, as its contact force's period mean takes it.
struct WheelAt<'a> {
    /// Its patch on the rail, g and ∂g/∂x ([`Track::patch_into`]).
    patch: &'a (SparseVec, SparseVec),
    contact: &'a super::vehicle::ContactParams,
    tread: Option<&'a Tread>,
    /// Its wheelset's displacement and velocity, m and m/s.
    y: (f64, f64),
}

impl PeriodMeans {
    /// Periods of `period` s, for wheels whose A at t = 0 is `a_start`.
    fn new(period: f64, a_start: Vec<f64>) -> PeriodMeans {
        let nw = a_start.len();
        PeriodMeans {
            period,
            a_last: a_start,
            open: 1,
            sums: vec![0.0; nw],
            next: vec![0.0; nw],
        }
    }

    /// The step from `t − dt` to `t` (the train at `kin`) with the rail at `(u, u̇)` and
    /// the wheels `wheels`; pushes onto `out` each period's means as it closes.
    fn step(
        &mut self,
        (t, dt): (f64, f64),
        kin: &Kinematics,
        (u, v): (&[f64], &[f64]),
        wheels: &[WheelAt],
        out: &mut [Vec<f64>],
    ) {
        let speed = kin.speed_at(t);
        for (k, w) in wheels.iter().enumerate() {
            let (g, dg) = w.patch;
            let a_now = w.contact.stiffness * (g.dot(u) - w.y.0)
                + w.contact.damping * (g.dot(v) + speed * dg.dot(u) - w.y.1);
            let a0 = std::mem::replace(&mut self.a_last[k], a_now);
            // P at the midpoints of the step's parts: an even number of them, so that
            // none falls on a period's edge (a round wheel's P is linear but where it
            // leaves the rail: two).
            let parts = if w.tread.is_some() { MEAN_POINTS } else { 2 };
            let h = dt / parts as f64;
            for m in 0..parts {
                let frac = (m as f64 + 0.5) / parts as f64;
                let tm = t - dt + frac * dt;
                let tread = tread_terms(w.contact, w.tread, kin.travel(tm), kin.speed_at(tm));
                self.add(k, tm, h * (a0 + (a_now - a0) * frac - tread).max(0.0));
            }
        }
        if t >= (self.open as f64 + 0.5) * self.period {
            self.close(out, self.period);
        }
    }

    /// Adds wheel `k`'s impulse `ph` (N·s) about `tm` to its period: the sample's nearest
    /// `tm`, the open one or the next (before the first's, sample 0's: the static force).
    fn add(&mut self, k: usize, tm: f64, ph: f64) {
        let j = (tm / self.period).round() as usize;
        debug_assert!(j <= self.open + 1, "a step reaches past the next period");
        match j {
            j if j < self.open => {}
            j if j == self.open => self.sums[k] += ph,
            _ => self.next[k] += ph,
        }
    }

    /// Pushes the open period's means (over `covered` s of it) and opens the next.
    fn close(&mut self, out: &mut [Vec<f64>], covered: f64) {
        for (o, s) in out.iter_mut().zip(self.sums.iter_mut()) {
            o.push(*s / covered);
        }
        std::mem::swap(&mut self.sums, &mut self.next);
        self.next.iter_mut().for_each(|s| *s = 0.0);
        self.open += 1;
    }

    /// Pushes the last period, half of which the run covers.
    fn finish(mut self, out: &mut [Vec<f64>]) {
        let half = 0.5 * self.period;
        self.close(out, half);
    }
}

/// Sets every vector to zero outside `lo..hi` (the clamped far field).
fn clamp_outside(vs: &mut [&mut Vec<f64>], lo: usize, hi: usize) {
    for v in vs.iter_mut() {
        v[..lo].iter_mut().for_each(|x| *x = 0.0);
        v[hi..].iter_mut().for_each(|x| *x = 0.0);
    }
}

/// Rail velocity of a load pattern translating at `speed`: u̇ = −V·∂u/∂x, i.e.
/// v̇ = −V·θ and θ̇ = −V·v″ (the nodal curvature averaged over the adjacent elements).
pub fn convected_velocity(track: &Track, u: &[f64], speed: f64) -> Vec<f64> {
    let nodes = &track.mesh.nodes;
    let nn = nodes.len();
    let mut curv = vec![0.0; nn];
    let mut count = vec![0.0; nn];
    for e in 0..nn - 1 {
        let h = nodes[e + 1] - nodes[e];
        for (node, xi) in [(e, 0.0), (e + 1, 1.0)] {
            let (_, _, dd) = hermite(h, xi);
            curv[node] += (0..4).map(|k| dd[k] * u[2 * e + k]).sum::<f64>();
            count[node] += 1.0;
        }
    }
    let mut v = vec![0.0; 2 * nn];
    for i in 0..nn {
        v[2 * i] = -speed * u[2 * i + 1];
        v[2 * i + 1] = -speed * curv[i] / count[i];
    }
    v
}
