//! The basis bank of paper section 4.2: elementary functions from a single fictitious
//! load moving over the track model, precomputed on a grid of speeds.
//!
//! The elementary function depends on speed (Rayleigh damping lowers and delays the peak
//! as the speed rises), so the bank holds one simulation per grid speed, stored as strain
//! against the load's position relative to each measure point, x_f − x_m. At estimate
//! time it is interpolated to each axle's speed and position, so no simulation runs on
//! the hot path. The parameters the bank was built with are hashed, so that a station can
//! tell a bank that does not match its configuration.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::chain::ChainCache;
use crate::model::integrator::{run, Kinematics, RunRequest};
use crate::model::track::{Mesh, MeshParams, Track, TrackParams};
use crate::model::vehicle::{FictitiousLoad, Train};
use crate::model::ModelError;
use crate::pass::Side;

#[derive(Debug, Error)]
pub enum BasisError {
    #[error("basis parameter `{field}` = {value} is invalid: {why}")]
    Invalid {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error("simulating the fictitious load at {speed} m/s: {source}")]
    Model {
        speed: f64,
        #[source]
        source: ModelError,
    },
    #[error("speed {speed} m/s is outside the basis bank ({min} to {max} m/s)")]
    SpeedOutOfRange { speed: f64, min: f64, max: f64 },
}

/// Everything a bank depends on (the station's tuning parameters among them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BasisParams {
    /// Track model; its sleeper mass, stiffness and damping (m_t, K_t, C_t) are tuning
    /// parameters (Table 9).
    pub track: TrackParams,
    /// The fictitious load (Table 8); K_f, C_f and m_wf are tuning parameters.
    pub fictitious: FictitiousLoad,
    pub mesh: MeshParams,
    /// Lowest and highest speed of the grid, m/s.
    pub speed_min: f64,
    pub speed_max: f64,
    /// Number of grid speeds (uniform).
    pub speeds: usize,
    /// Position step of the stored functions, m.
    pub spacing: f64,
    /// Extent stored before and after each measure point, m.
    pub before: f64,
    pub after: f64,
    /// Largest integration step, s, and largest travel per step, m.
    pub dt_max: f64,
    pub max_step_travel: f64,
}

impl Default for BasisParams {
    fn default() -> Self {
        BasisParams {
            track: TrackParams::default(),
            fictitious: FictitiousLoad::default(),
            mesh: MeshParams::default(),
            speed_min: 1.0,
            speed_max: 60.0,
            speeds: 60,
            spacing: 0.005,
            before: 6.0,
            after: 6.0,
            // The basis is built once, so it affords a finer step than a pass: 0.1 ms
            // keeps the time-discretisation error of the peak near 0.002 %.
            dt_max: 1e-4,
            max_step_travel: 0.01,
        }
    }
}

impl BasisParams {
    fn validate(&self) -> Result<(), BasisError> {
        if let Some((field, value)) = crate::model::first_non_positive(&[
            ("speed_min", self.speed_min),
            ("spacing", self.spacing),
            ("before", self.before),
            ("after", self.after),
            ("dt_max", self.dt_max),
            ("max_step_travel", self.max_step_travel),
        ]) {
            return Err(BasisError::Invalid {
                field,
                value,
                why: crate::model::NOT_POSITIVE,
            });
        }
        if !(self.speed_max.is_finite() && self.speed_max >= self.speed_min) {
            return Err(BasisError::Invalid {
                field: "speed_max",
                value: self.speed_max,
                why: "must be finite and at least speed_min",
            });
        }
        if self.speeds < 2 && self.speed_max > self.speed_min {
            return Err(BasisError::Invalid {
                field: "speeds",
                value: self.speeds as f64,
                why: "a speed range needs at least two grid speeds",
            });
        }
        if self.speeds == 0 {
            return Err(BasisError::Invalid {
                field: "speeds",
                value: 0.0,
                why: "at least one grid speed is needed",
            });
        }
        Ok(())
    }

    /// The grid speeds.
    pub fn speed_grid(&self) -> Vec<f64> {
        if self.speeds <= 1 {
            return vec![self.speed_min];
        }
        let step = (self.speed_max - self.speed_min) / (self.speeds - 1) as f64;
        (0..self.speeds)
            .map(|k| self.speed_min + k as f64 * step)
            .collect()
    }
}

/// Elementary functions: strain at each measure point under the fictitious load N_f,
/// against the load's position relative to the point, for every grid speed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BasisBank {
    pub params: BasisParams,
    /// Measure point positions, m.
    pub points: Vec<f64>,
    pub speeds: Vec<f64>,
    /// Number of stored positions per function: x_f − x_m = −before + k·spacing.
    pub len: usize,
    /// Strain in µε under N_f, indexed `[(speed·points + point)·len + k]`.
    pub strain: Vec<f64>,
    /// FNV-1a hash of the parameters and points.
    pub hash: u64,
    /// The functions as the measurement chain delivers them, made as passes need them.
    #[serde(skip)]
    pub chain: ChainCache,
    /// The track's answers to force pulses, made as wheel-force fits need them.
    #[serde(skip)]
    pub pulses: super::pulse::PulseCache,
    /// The flat map of a wheel-condition site, built or loaded beside the bank
    /// ([`super::flat_map`]); the wheel-force fit measures flats with it.
    #[serde(skip)]
    pub flats: super::flat_map::FlatMapSlot,
}

/// Distance run before the first stored position, so that the start-up transient has
/// died away (m).
const LEAD: f64 = 8.0;

/// Track modelled beyond the load's run at either end, m.
const TRACK_MARGIN: f64 = 10.0;

/// The track the bank's functions are simulated on: the parameters' track, meshed for
/// `points`, over the load's run and 10 m either side (beyond that the rail's response
/// is below 1e-5 of the peak, and the shorter model builds the bank ~2.5× faster).
fn track_model(params: &BasisParams, points: &[f64]) -> Result<Track, ModelError> {
    let p_min = points.iter().cloned().fold(f64::INFINITY, f64::min);
    let p_max = points.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let (start, end) = (p_min - params.before - LEAD, p_max + params.after);
    let track_params = params
        .track
        .spanning(start - TRACK_MARGIN, end + TRACK_MARGIN);
    let mesh = Mesh::build(&track_params, &params.mesh, points)?;
    Ok(Track::assemble(&track_params, mesh)?)
}

impl BasisBank {
    /// The track model the bank was simulated on.
    pub fn track_model(&self) -> Result<Track, ModelError> {
        track_model(&self.params, &self.points)
    }

    /// Simulates the fictitious load once per grid speed.
    pub fn build(
        params: &BasisParams,
        points: &[f64],
        progress: &(dyn Fn(f64) + Sync),
    ) -> Result<BasisBank, BasisError> {
        params.validate()?;
        Self::build_on(params, points, params.speed_grid(), progress)
    }

    /// Simulates the fictitious load at `speeds` only: consecutive speeds of the
    /// parameters' grid (uniformly spaced, as [`PointBasis`] interpolates), e.g. the few
    /// grid speeds around a calibration pass. Its `hash` is that of the full bank.
    pub fn build_on(
        params: &BasisParams,
        points: &[f64],
        speeds: Vec<f64>,
        progress: &(dyn Fn(f64) + Sync),
    ) -> Result<BasisBank, BasisError> {
        params.validate()?;
        if speeds.is_empty() || speeds.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(BasisError::Invalid {
                field: "speeds",
                value: speeds.first().copied().unwrap_or(0.0),
                why: "a bank needs at least one positive speed",
            });
        }
        let len = ((params.before + params.after) / params.spacing).round() as usize + 1;
        let p_min = points.iter().cloned().fold(f64::INFINITY, f64::min);
        let p_max = points.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let start = p_min - params.before - LEAD;
        let end = p_max + params.after;
        let model = |speed: f64, e: ModelError| BasisError::Model { speed, source: e };
        let track = track_model(params, points).map_err(|e| model(params.speed_min, e))?;
        let train = Train::fictitious(&params.fictitious);
        // The speeds are independent runs: one task each, results in speed order.
        use rayon::prelude::*;
        let done = std::sync::Mutex::new(0usize);
        let per_speed: Vec<Result<Vec<f64>, BasisError>> = speeds
            .par_iter()
            .map(|&v| {
                // Samples every `spacing` of travel: the load sits at start + k·spacing.
                let req = RunRequest {
                    track: &track,
                    vehicles: train.half_vehicles(Side::Left),
                    axles: &train.axles,
                    kinematics: Kinematics {
                        first_axle: start,
                        speed: v,
                        accel: 0.0,
                    },
                    duration: (end - start) / v,
                    output_rate: v / params.spacing,
                    dt_max: params.dt_max,
                    max_step_travel: params.max_step_travel,
                    points,
                    record_contact: false,
                    side: crate::pass::Side::Left,
                };
                let out = run(&req, &mut |_| {}).map_err(|e| model(v, e))?;
                let mut strain = Vec::with_capacity(points.len() * len);
                for (pi, &p) in points.iter().enumerate() {
                    let series = &out.strain[pi];
                    for k in 0..len {
                        // Load position for stored sample k, as a fractional sample index.
                        let x = p - params.before + k as f64 * params.spacing;
                        let f = (x - start) / params.spacing;
                        strain.push(1e6 * lerp_at(series, f));
                    }
                }
                // Counted and reported under one lock, so the fraction only rises.
                if let Ok(mut n) = done.lock() {
                    *n += 1;
                    progress(*n as f64 / speeds.len() as f64);
                }
                Ok(strain)
            })
            .collect();
        let mut strain = Vec::with_capacity(speeds.len() * points.len() * len);
        for s in per_speed {
            strain.extend(s?);
        }
        Ok(BasisBank {
            params: params.clone(),
            points: points.to_vec(),
            speeds,
            len,
            strain,
            hash: parameter_hash(params, points),
            chain: ChainCache::default(),
            pulses: Default::default(),
            flats: Default::default(),
        })
    }

    /// A bank from its stored functions (`strain[(speed·points + point)·len + k]`, µε
    /// under N_f at −before + k·spacing past the point), hashed as [`BasisBank::build_on`].
    pub fn from_parts(
        params: BasisParams,
        points: Vec<f64>,
        speeds: Vec<f64>,
        len: usize,
        strain: Vec<f64>,
    ) -> BasisBank {
        let hash = parameter_hash(&params, &points);
        BasisBank {
            params,
            points,
            speeds,
            len,
            strain,
            hash,
            chain: ChainCache::default(),
            pulses: Default::default(),
            flats: Default::default(),
        }
    }

    fn function(&self, speed_index: usize, point: usize) -> &[f64] {
        let o = (speed_index * self.points.len() + point) * self.len;
        &self.strain[o..o + self.len]
    }

    /// Lowest and highest speed of the bank, m/s.
    pub fn speed_range(&self) -> (f64, f64) {
        (self.speeds[0], self.speeds[self.speeds.len() - 1])
    }

    /// Strain (µε under N_f) at measure point `point` when the load is at `rel` metres
    /// past it, travelling at `speed`: linear in speed between grid speeds, linear in
    /// position between stored samples, zero outside the stored extent.
    pub fn eval(&self, point: usize, speed: f64, rel: f64) -> Result<f64, BasisError> {
        let (lo, hi) = (self.speeds[0], self.speeds[self.speeds.len() - 1]);
        if !(speed >= lo - 1e-9 && speed <= hi + 1e-9) {
            return Err(BasisError::SpeedOutOfRange {
                speed,
                min: lo,
                max: hi,
            });
        }
        Ok(self.at_point(point).eval(speed, rel))
    }

    /// The functions of one measure point, ready for many evaluations.
    pub fn at_point(&self, point: usize) -> PointBasis<'_> {
        let ns = self.speeds.len();
        let (lo, hi) = self.speed_range();
        PointBasis {
            functions: (0..ns).map(|si| self.function(si, point)).collect(),
            before: self.params.before,
            inv_spacing: 1.0 / self.params.spacing,
            last: (self.len - 1) as f64,
            lo,
            per_speed: if ns > 1 {
                (ns - 1) as f64 / (hi - lo)
            } else {
                0.0
            },
        }
    }
}

/// The functions of one measure point (see [`BasisBank::at_point`]); evaluation is the
/// interpolation of [`BasisBank::eval`] with the constants hoisted.
pub struct PointBasis<'a> {
    functions: Vec<&'a [f64]>,
    before: f64,
    inv_spacing: f64,
    last: f64,
    lo: f64,
    per_speed: f64,
}

impl PointBasis<'_> {
    /// Strain (µε under N_f) at `rel` metres past the point at `speed` (clamped to the
    /// bank's range).
    #[inline]
    pub fn eval(&self, speed: f64, rel: f64) -> f64 {
        let f = (rel + self.before) * self.inv_spacing;
        if f.is_nan() || f < 0.0 || f > self.last {
            return 0.0;
        }
        let ns = self.functions.len();
        let k = f as usize;
        let wk = f - k as f64;
        let lerp = |x: &[f64]| match (x.get(k), x.get(k + 1)) {
            (Some(a), Some(b)) => a + wk * (b - a),
            (Some(a), None) => *a,
            _ => 0.0,
        };
        if ns == 1 {
            return lerp(self.functions[0]);
        }
        let s = ((speed - self.lo) * self.per_speed).clamp(0.0, (ns - 1) as f64);
        let i = (s as usize).min(ns - 2);
        let w = s - i as f64;
        let (a, b) = (lerp(self.functions[i]), lerp(self.functions[i + 1]));
        a + w * (b - a)
    }
}

impl PointBasis<'_> {
    /// Fills `out[k]` with the strain at `rel0 + k·drel` metres past the point at one
    /// constant `speed`: the speed interpolation is done once, and the stored functions
    /// are blended sample by sample.
    pub fn fill_constant_speed(&self, speed: f64, rel0: f64, drel: f64, out: &mut [f64]) {
        let ns = self.functions.len();
        let (a, b, w) = if ns == 1 {
            (self.functions[0], self.functions[0], 0.0)
        } else {
            let s = ((speed - self.lo) * self.per_speed).clamp(0.0, (ns - 1) as f64);
            let i = (s as usize).min(ns - 2);
            (self.functions[i], self.functions[i + 1], s - i as f64)
        };
        let n = a.len().min(b.len());
        if n < 2 {
            out.iter_mut().for_each(|v| *v = 0.0);
            return;
        }
        let f0 = (rel0 + self.before) * self.inv_spacing;
        let df = drel * self.inv_spacing;
        let last = (n - 1) as f64;
        // A running index: its rounding drift over a segment (~10³ steps) is ~10⁻¹³.
        let mut f = f0 - df;
        for v in out.iter_mut() {
            f += df;
            *v = if f >= 0.0 && f < last {
                // 0 ≤ f < n − 1: the signed conversion is exact and cheaper than the
                // unsigned one; two-element windows need one bounds check each.
                let j = f as i64 as usize;
                let wk = f - j as f64;
                let (pa, pb) = (&a[j..j + 2], &b[j..j + 2]);
                let va = pa[0] + wk * (pa[1] - pa[0]);
                let vb = pb[0] + wk * (pb[1] - pb[0]);
                va + w * (vb - va)
            } else if f == last {
                a[n - 1] + w * (b[n - 1] - a[n - 1])
            } else {
                0.0
            };
        }
    }
}

/// Linear interpolation of `x` at fractional index `f` (zero outside).
fn lerp_at(x: &[f64], f: f64) -> f64 {
    if x.is_empty() || f.is_nan() || f < 0.0 || f > (x.len() - 1) as f64 {
        return 0.0;
    }
    let i = (f.floor() as usize).min(x.len().saturating_sub(2));
    let w = f - i as f64;
    if i + 1 >= x.len() {
        return x[i];
    }
    (1.0 - w) * x[i] + w * x[i + 1]
}

/// FNV-1a over the canonical JSON of the parameters and the points.
pub fn parameter_hash(params: &BasisParams, points: &[f64]) -> u64 {
    let text = serde_json::to_string(&(params, points)).unwrap_or_default();
    fnv1a(text.as_bytes())
}

/// Errors reading, writing or matching a stored bank.
#[derive(Debug, Error)]
pub enum BankFileError {
    #[error("cannot {action} basis bank {path}: {source}")]
    Io {
        action: &'static str,
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not a railwim basis bank (bad magic or version)")]
    NotABank { path: String },
    #[error("basis bank {path} is corrupt: {why}")]
    Corrupt { path: String, why: String },
    #[error(
        "basis bank does not match the configuration: `{parameter}` is {bank} in the bank \
         but {config} in the configuration; rebuild it with `railwim basis build`"
    )]
    Mismatch {
        parameter: String,
        bank: String,
        config: String,
    },
}

/// File magic and version of the bank format: the magic, a little-endian u64 header
/// length, the JSON header, the strain values as little-endian f64, then a little-endian
/// u64 FNV-1a checksum of everything before it. The parameter hash names what the bank
/// was built for; the checksum says the file still holds what was written (a flipped
/// byte or a zeroed block is refused, and the station rebuilds its bank).
const MAGIC: &[u8; 8] = b"RWBASIS2";

/// FNV-1a, 64 bit, over `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[derive(Serialize, Deserialize)]
struct BankHeader {
    params: BasisParams,
    points: Vec<f64>,
    speeds: Vec<f64>,
    len: usize,
    hash: u64,
}

impl BasisBank {
    /// Writes the bank whole ([`crate::file::write_whole`]).
    pub fn save(&self, path: &std::path::Path) -> Result<(), BankFileError> {
        let io = |action, source| BankFileError::Io {
            action,
            path: path.display().to_string(),
            source,
        };
        let header = serde_json::to_vec(&BankHeader {
            params: self.params.clone(),
            points: self.points.clone(),
            speeds: self.speeds.clone(),
            len: self.len,
            hash: self.hash,
        })
        .map_err(|e| io("encode", std::io::Error::other(e)))?;
        let mut bytes = Vec::with_capacity(24 + header.len() + 8 * self.strain.len());
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
        bytes.extend_from_slice(&header);
        for v in &self.strain {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let sum = fnv1a(&bytes);
        bytes.extend_from_slice(&sum.to_le_bytes());
        crate::file::write_whole(path, &bytes).map_err(|e| io("write", e))?;
        crate::file::remove_stale(path);
        Ok(())
    }

    /// Reads a bank written by [`BasisBank::save`], checking its checksum, structure and
    /// parameter hash.
    pub fn load(path: &std::path::Path) -> Result<BasisBank, BankFileError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| BankFileError::Io {
            action: "read",
            path: p.clone(),
            source,
        })?;
        let corrupt = |why: String| BankFileError::Corrupt {
            path: p.clone(),
            why,
        };
        if bytes.len() < 24 || &bytes[..8] != MAGIC {
            return Err(BankFileError::NotABank { path: p.clone() });
        }
        let (bytes, sum) = bytes.split_at(bytes.len() - 8);
        let mut s = [0u8; 8];
        s.copy_from_slice(sum);
        if u64::from_le_bytes(s) != fnv1a(bytes) {
            return Err(corrupt(
                "its checksum does not match its contents (a damaged file)".into(),
            ));
        }
        let mut n = [0u8; 8];
        n.copy_from_slice(&bytes[8..16]);
        let hlen = u64::from_le_bytes(n);
        let body = 16u64
            .checked_add(hlen)
            .filter(|&e| e <= bytes.len() as u64)
            .ok_or_else(|| corrupt(format!("header length {hlen} exceeds the file")))?
            as usize;
        let h: BankHeader = serde_json::from_slice(&bytes[16..body])
            .map_err(|e| corrupt(format!("header: {e}")))?;
        let count = h
            .speeds
            .len()
            .checked_mul(h.points.len())
            .and_then(|c| c.checked_mul(h.len))
            .ok_or_else(|| corrupt("sizes overflow".into()))?;
        if (bytes.len() - body) != 8 * count {
            return Err(corrupt(format!(
                "{} bytes of strain data, expected {} ({} speeds × {} points × {} samples)",
                bytes.len() - body,
                8 * count,
                h.speeds.len(),
                h.points.len(),
                h.len
            )));
        }
        if h.hash != parameter_hash(&h.params, &h.points) {
            return Err(corrupt(
                "the parameter hash does not match the header".into(),
            ));
        }
        if h.speeds != h.params.speed_grid() {
            return Err(corrupt(
                "the speeds do not match the parameters' grid".into(),
            ));
        }
        let strain = bytes[body..]
            .chunks_exact(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b)
            })
            .collect::<Vec<f64>>();
        if let Some(k) = strain.iter().position(|v| !v.is_finite()) {
            return Err(corrupt(format!("strain value {k} is not finite")));
        }
        Ok(BasisBank {
            params: h.params,
            points: h.points,
            speeds: h.speeds,
            len: h.len,
            strain,
            hash: h.hash,
            chain: ChainCache::default(),
            pulses: Default::default(),
            flats: Default::default(),
        })
    }

    /// Checks that the bank was built for `params` and `points`; on a mismatch names the
    /// first parameter that differs.
    pub fn check(&self, params: &BasisParams, points: &[f64]) -> Result<(), BankFileError> {
        if self.hash == parameter_hash(params, points) {
            return Ok(());
        }
        if self.points != points {
            return Err(BankFileError::Mismatch {
                parameter: "measure point positions".into(),
                bank: format!("{:?}", self.points),
                config: format!("{points:?}"),
            });
        }
        let (a, b) = (
            serde_json::to_value(&self.params).unwrap_or_default(),
            serde_json::to_value(params).unwrap_or_default(),
        );
        let (parameter, bank, config) = first_difference("", &a, &b)
            .unwrap_or_else(|| ("parameters".into(), "?".into(), "?".into()));
        Err(BankFileError::Mismatch {
            parameter,
            bank,
            config,
        })
    }
}

/// The first differing leaf of two JSON values, as (dotted path, left, right).
fn first_difference(
    path: &str,
    a: &serde_json::Value,
    b: &serde_json::Value,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, va) in x {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                match y.get(k) {
                    Some(vb) => {
                        if let Some(d) = first_difference(&p, va, vb) {
                            return Some(d);
                        }
                    }
                    None => return Some((p, va.to_string(), "absent".into())),
                }
            }
            None
        }
        _ if a != b => Some((path.to_string(), a.to_string(), b.to_string())),
        _ => None,
    }
}
