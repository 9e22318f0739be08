//! The flat map (#17): what a fresh wheel flat of a given length does to the contact
//! force, by speed and static wheel load, computed by the physical model on the
//! station's own track, like the basis bank.
//!
//! Each cell is one run of [`crate::model::simulate`]: the reference wagon
//! (`config/flat-map-wagon.toml`, loaded to the cell's static wheel load) rolls at the
//! cell's speed over the bank's track, a flat on its rear wheels (a different length on
//! each rail: the rails are integrated apart) landing mid-bay. The cell keeps the flat
//! wheel's contact force less its static load, ΔQ(t), around the landing's peak: the
//! unloading while the flat faces the rail, the strike, the ringing after. Between cells
//! the map interpolates linearly, the shapes aligned at their peaks, and a flat of
//! length 0 is no change at all. The map is hashed with everything it depends on (its
//! grid, the track, the mesh, the reference wagon), so that a station can tell a map that
//! does not match its configuration, and its contents are summed, so that a file damaged
//! or edited since (one that still parses) is told too.

use serde::{Deserialize, Serialize};

use super::basis::fnv1a;
use super::EstimateError;
use crate::layout::{Layout, MeasurePoint};
use crate::model::simulate::{simulate_clean, SimulationSpec};
use crate::model::track::{MeshParams, TrackParams};
use crate::model::tread::{Flat, FlatShape, WheelDefects};
use crate::model::vehicle::{Train, TrainSpec};
use crate::pass::Side;

/// The reference wagon: its wheelsets strike the rail in every cell.
pub const REFERENCE_WAGON: &str = include_str!("../../config/flat-map-wagon.toml");

/// Gravity, as the model's statics use it, m/s².
const G: f64 = 9.81;
/// The cells' form and what they hold (2: the contact force as each sample period's mean,
/// `model::integrator`; 3: the contents summed, [`FlatMap::contents`]; 4: the version kept
/// in the map, [`FlatMap::version`]). A map of an older one is rebuilt.
pub const MAP_VERSION: u32 = 4;
/// A file larger than this is no flat map, bytes (the shipped grid's is 11.5 MB).
pub const MAX_MAP_BYTES: u64 = 1 << 30;
/// A cell keeps this long after the peak, s: the landing's ringing has decayed within it.
pub const AFTER_S: f64 = 0.015;
/// ... and this long before the flat first faces the rail, s.
pub const LEAD_S: f64 = 0.002;

/// The bank's flat map, when one is set. A clone starts with the same map, and a map set
/// on one later is not set on the other; it never makes two banks differ.
#[derive(Debug, Default)]
pub struct FlatMapSlot(std::sync::Mutex<Option<std::sync::Arc<FlatMap>>>);

impl Clone for FlatMapSlot {
    fn clone(&self) -> Self {
        FlatMapSlot(std::sync::Mutex::new(self.get()))
    }
}

impl PartialEq for FlatMapSlot {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl FlatMapSlot {
    /// Sets the map (a map of another track is the caller's to refuse).
    pub fn set(&self, map: std::sync::Arc<FlatMap>) {
        if let Ok(mut m) = self.0.lock() {
            *m = Some(map);
        }
    }

    /// The map, if one is set.
    pub fn get(&self) -> Option<std::sync::Arc<FlatMap>> {
        self.0.lock().ok().and_then(|m| m.clone())
    }
}

/// The map's grid (`[flat_map]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlatMapSpec {
    /// Flat lengths, mm, increasing (a flat of 0 mm is no change).
    pub lengths_mm: Vec<f64>,
    /// Speeds, m/s, increasing.
    pub speeds: Vec<f64>,
    /// Static wheel loads, kN, increasing, from the empty reference wagon's up.
    pub static_loads_kn: Vec<f64>,
    /// The rate the contact force is kept at, Hz.
    pub rate_hz: f64,
}

impl Default for FlatMapSpec {
    fn default() -> Self {
        FlatMapSpec {
            lengths_mm: (1..=20).map(|k| 5.0 * k as f64).collect(),
            speeds: (0..=14).map(|k| 5.0 + 2.5 * k as f64).collect(),
            static_loads_kn: vec![20.0, 45.0, 70.0, 95.0, 120.0],
            rate_hz: 20_000.0,
        }
    }
}

impl FlatMapSpec {
    /// Checks the grid: `Err((field, why))`.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        let increasing = |v: &[f64], lo: f64| {
            !v.is_empty()
                && v.iter().all(|x| x.is_finite() && *x > lo)
                && v.windows(2).all(|w| w[1] > w[0])
        };
        if !increasing(&self.lengths_mm, 0.0) {
            return Err(("lengths_mm", "must be positive and increasing".into()));
        }
        if self.lengths_mm.last().is_some_and(|&l| l > 200.0) {
            return Err(("lengths_mm", "must stay within 200 mm".into()));
        }
        if !increasing(&self.speeds, 0.0) {
            return Err(("speeds", "must be positive and increasing".into()));
        }
        if !increasing(&self.static_loads_kn, 0.0) {
            return Err(("static_loads_kn", "must be positive and increasing".into()));
        }
        if !(self.rate_hz.is_finite() && (5_000.0..=100_000.0).contains(&self.rate_hz)) {
            return Err(("rate_hz", "must lie between 5 and 100 kHz".into()));
        }
        Ok(())
    }
}

/// One cell: ΔQ around the landing's peak.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Cell {
    /// Samples before the peak.
    before: usize,
    /// ΔQ, N, at the map's rate; the peak at `before`.
    dq: Vec<f64>,
}

/// The flat map: cells `[(length · speeds + speed) · loads + load]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlatMap {
    /// The [`MAP_VERSION`] it was built by (0: before version 4, which first kept it).
    #[serde(default)]
    pub version: u32,
    pub spec: FlatMapSpec,
    /// The static wheel load of each load of the grid, as the model gives it, N.
    pub statics_n: Vec<f64>,
    cells: Vec<Cell>,
    /// FNV-1a hash of everything the map depends on.
    pub hash: u64,
    /// FNV-1a sum of its static loads and cells, bit for bit (the JSON keeps every f64's
    /// bits: serde_json's `float_roundtrip`).
    #[serde(default)]
    pub contents: u64,
}

/// The FNV-1a sum of a map's static loads and cells, bit for bit.
fn contents_sum(statics_n: &[f64], cells: &[Cell]) -> u64 {
    let mut bytes: Vec<u8> = Vec::new();
    for v in statics_n {
        bytes.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    for c in cells {
        bytes.extend_from_slice(&(c.before as u64).to_le_bytes());
        bytes.extend_from_slice(&(c.dq.len() as u64).to_le_bytes());
        for v in &c.dq {
            bytes.extend_from_slice(&v.to_bits().to_le_bytes());
        }
    }
    fnv1a(&bytes)
}

/// ΔQ of one flat at one speed and load, interpolated from the map.
#[derive(Debug, Clone, PartialEq)]
pub struct ImpactShape {
    /// Samples per second.
    pub rate: f64,
    /// Samples before the peak.
    pub before: usize,
    /// ΔQ, N.
    pub dq: Vec<f64>,
    /// Whether the speed or the load lay outside the grid (the nearest edge was taken).
    pub outside: bool,
}

impl ImpactShape {
    /// ΔQ at `t` s from the peak, linear between samples, 0 outside.
    pub fn at(&self, t: f64) -> f64 {
        let f = self.before as f64 + t * self.rate;
        if f.is_nan() || f < 0.0 || f >= (self.dq.len() - 1) as f64 {
            return 0.0;
        }
        let k = f.floor() as usize;
        let w = f - k as f64;
        (1.0 - w) * self.dq[k] + w * self.dq[k + 1]
    }

    /// The mean of ΔQ over the `period` s centred `t` s from the peak: what a site's
    /// sample there records of it. Each of the map's samples is its force's mean over its
    /// own period (the model's record, `model::integrator`), so a longer period's mean is
    /// theirs weighted by how much of each it covers; 0 outside, as [`Self::at`]. Point
    /// samples at a 10 kHz site's rows read a strike of a millisecond by where they
    /// fall: the shipped map's 100 mm flat at 35 m/s and 20 kN, through the 1.5 kHz
    /// chain, peaks at ΔQ 106–122 kN over the rows' phases, its period means at 104–113
    /// kN (`benches/flat-sampling.py flat.map 100 35`). A period too short to span two
    /// distinct instants (0, or lost in rounding) is the instant's value, [`Self::at`].
    pub fn period_mean(&self, t: f64, period: f64) -> f64 {
        // In samples: sample k covers [k − ½, k + ½); the last is dropped, as
        // `Hatted::new` drops it.
        let c = self.before as f64 + t * self.rate;
        let half = 0.5 * period * self.rate;
        let (a, b) = (c - half, c + half);
        if b.is_nan() || b <= a {
            return self.at(t);
        }
        let n = self.dq.len().saturating_sub(1);
        if b <= -0.5 || a >= n as f64 - 0.5 {
            return 0.0;
        }
        let first = (a + 0.5).floor().max(0.0) as usize;
        let last = ((b + 0.5).ceil() as usize).min(n);
        let sum: f64 = (first..last)
            .map(|k| {
                let covered = (b.min(k as f64 + 0.5) - a.max(k as f64 - 0.5)).max(0.0);
                covered * self.dq[k]
            })
            .sum();
        sum / (b - a)
    }
}

/// What the map depends on, hashed.
pub fn map_hash(spec: &FlatMapSpec, track: &TrackParams, mesh: &MeshParams) -> u64 {
    let text = serde_json::to_string(&(
        spec,
        track,
        mesh,
        REFERENCE_WAGON,
        (MAP_VERSION, AFTER_S, LEAD_S),
    ))
    .expect("the map's parameters serialise");
    fnv1a(text.as_bytes())
}

/// The bracket of `x` in increasing `grid`: (lower index, weight of the upper), clamped,
/// and whether `x` lay outside.
fn bracket(grid: &[f64], x: f64) -> (usize, f64, bool) {
    let n = grid.len();
    if x.is_nan() {
        return (0, 0.0, true);
    }
    if n == 1 || x <= grid[0] {
        return (0, 0.0, n > 1 && x < grid[0] || n == 1 && x != grid[0]);
    }
    if x >= grid[n - 1] {
        return (n - 2, 1.0, x > grid[n - 1]);
    }
    let j = grid.partition_point(|&g| g <= x) - 1;
    (j, (x - grid[j]) / (grid[j + 1] - grid[j]), false)
}

impl FlatMap {
    /// Runs the model for every cell (two lengths a run, the runs on both cores).
    pub fn build(
        spec: &FlatMapSpec,
        track: &TrackParams,
        mesh: &MeshParams,
    ) -> Result<FlatMap, EstimateError> {
        use rayon::prelude::*;
        spec.check()
            .map_err(|(field, why)| EstimateError::FlatMap {
                why: format!("flat_map.{field}: {why}"),
            })?;
        let wagon = TrainSpec::from_toml_str(REFERENCE_WAGON, "config/flat-map-wagon.toml")
            .map_err(|e| EstimateError::FlatMap { why: e.to_string() })?;
        let (nl, nv, np) = (
            spec.lengths_mm.len(),
            spec.speeds.len(),
            spec.static_loads_kn.len(),
        );
        let statics_n = spec
            .static_loads_kn
            .iter()
            .map(|&p| loaded(&wagon, p * 1e3).map(|(_, s)| s))
            .collect::<Result<Vec<_>, _>>()?;
        // Runs: (pair of lengths, speed, load).
        let runs: Vec<(usize, usize, usize)> = (0..nl.div_ceil(2))
            .flat_map(|a| (0..nv).flat_map(move |v| (0..np).map(move |p| (a, v, p))))
            .collect();
        let out: Vec<[Option<Cell>; 2]> = runs
            .par_iter()
            .map(|&(a, v, p)| {
                let l = |k: usize| spec.lengths_mm.get(k).map(|mm| mm * 1e-3);
                let (la, lb) = (l(2 * a).expect("a length"), l(2 * a + 1));
                run_cell(&wagon, spec, track, mesh, [la, lb.unwrap_or(0.0)], v, p)
            })
            .collect::<Result<_, _>>()?;
        let mut cells = vec![None; nl * nv * np];
        for (&(a, v, p), pair) in runs.iter().zip(out) {
            for (side, cell) in pair.into_iter().enumerate() {
                let li = 2 * a + side;
                if li < nl {
                    cells[(li * nv + v) * np + p] = cell;
                }
            }
        }
        let cells: Vec<Cell> = cells
            .into_iter()
            .map(|c| c.expect("every cell was run"))
            .collect();
        Ok(FlatMap {
            version: MAP_VERSION,
            spec: spec.clone(),
            contents: contents_sum(&statics_n, &cells),
            statics_n,
            cells,
            hash: map_hash(spec, track, mesh),
        })
    }

    /// ΔQ of a flat `length_m` long at `speed` m/s under a static wheel load `static_n`.
    pub fn shape(&self, length_m: f64, speed: f64, static_n: f64) -> ImpactShape {
        let (nv, np) = (self.spec.speeds.len(), self.statics_n.len());
        // Lengths: a flat of 0 mm below the grid's first.
        let mut lengths = vec![0.0];
        lengths.extend(self.spec.lengths_mm.iter().map(|mm| mm * 1e-3));
        let (lj, lw, _) = bracket(&lengths, length_m.max(0.0));
        let (vj, vw, v_out) = bracket(&self.spec.speeds, speed);
        let (pj, pw, p_out) = bracket(&self.statics_n, static_n);
        let mut parts: Vec<(&Cell, f64)> = Vec::with_capacity(8);
        for (dl, wl) in [(0, 1.0 - lw), (1, lw)] {
            let li = lj + dl;
            if li == 0 || wl == 0.0 {
                continue;
            }
            for (dv, wv) in [(0, 1.0 - vw), (1, vw)] {
                for (dp, wp) in [(0, 1.0 - pw), (1, pw)] {
                    let w = wl * wv * wp;
                    if w > 0.0 {
                        let c = &self.cells
                            [((li - 1) * nv + (vj + dv).min(nv - 1)) * np + (pj + dp).min(np - 1)];
                        parts.push((c, w));
                    }
                }
            }
        }
        let before = parts.iter().map(|(c, _)| c.before).max().unwrap_or(0);
        let after = parts
            .iter()
            .map(|(c, _)| c.dq.len() - c.before)
            .max()
            .unwrap_or(1);
        let mut dq = vec![0.0; before + after];
        for (c, w) in parts {
            let shift = before - c.before;
            for (k, v) in c.dq.iter().enumerate() {
                dq[shift + k] += w * v;
            }
        }
        ImpactShape {
            rate: self.spec.rate_hz,
            before,
            dq,
            outside: v_out || p_out,
        }
    }

    /// The smallest flat of the grid, m: the map's resolution.
    pub fn shortest_m(&self) -> f64 {
        self.spec.lengths_mm.first().copied().unwrap_or(0.0) * 1e-3
    }

    /// The largest flat of the grid, m.
    pub fn longest_m(&self) -> f64 {
        self.spec.lengths_mm.last().copied().unwrap_or(0.0) * 1e-3
    }
}

/// The reference wagon loaded to a static wheel load of `static_n`, and the static wheel
/// load the model gives it.
fn loaded(wagon: &TrainSpec, static_n: f64) -> Result<(TrainSpec, f64), EstimateError> {
    let mut w = wagon.clone();
    let t = &w.vehicle_types[&w.vehicles[0].kind];
    let payload = 4.0 * (static_n - 0.5 * t.wheelset_mass * G) / G - t.body_mass;
    if payload < -1e-6 {
        return Err(EstimateError::FlatMap {
            why: format!(
                "flat_map.static_loads_kn: {} kN is below the empty reference wagon's {:.1} kN",
                static_n / 1e3,
                (0.25 * t.body_mass + 0.5 * t.wheelset_mass) * G / 1e3
            ),
        });
    }
    w.vehicles[0].payload = Some(crate::model::train_file::Payload {
        mass: payload.max(0.0),
        offset: 0.0,
        inertia: 0.0,
    });
    let train = Train::build(&w).map_err(|e| EstimateError::FlatMap { why: e.to_string() })?;
    let s = train.static_wheel_loads(Side::Left)[1];
    Ok((w, s))
}

/// One run: flats of `lengths` (left, right; 0: none) on the rear wheels, at speed index
/// `v` and load index `p`; the cells of the two rails.
fn run_cell(
    wagon: &TrainSpec,
    spec: &FlatMapSpec,
    track: &TrackParams,
    mesh: &MeshParams,
    lengths: [f64; 2],
    v: usize,
    p: usize,
) -> Result<[Option<Cell>; 2], EstimateError> {
    let speed = spec.speeds[v];
    let (mut w, _) = loaded(wagon, spec.static_loads_kn[p] * 1e3)?;
    let t = &w.vehicle_types[&w.vehicles[0].kind];
    let radius = t.wheel_radius;
    let wheelbase = t
        .axle_positions
        .as_ref()
        .map(|a| a[0] - a[a.len() - 1])
        .unwrap_or(0.0);
    for (side, &l) in [Side::Left, Side::Right].iter().zip(&lengths) {
        if l > 0.0 {
            w.vehicles[0].defects.push(WheelDefects {
                axle: 2,
                side: *side,
                flats: vec![Flat {
                    length_m: l,
                    depth_m: None,
                    shape: FlatShape::Fresh,
                    rounded_length_m: None,
                    angle_deg: 180.0,
                }],
                polygon: Vec::new(),
            });
        }
    }
    // The landing mid-bay, 20 m into the track; the flat's middle faces the rail half a
    // turn after the start.
    let bay = track.sleeper_spacing;
    let land = track.start + ((20.0 / bay).round() + 0.5) * bay;
    let longest = lengths[0].max(lengths[1]);
    let rear0 = land - 0.5 * longest - radius * std::f64::consts::PI;
    let layout = Layout {
        name: "flat-map".into(),
        description: String::new(),
        detector_position: rear0 - 1.0,
        points: vec![MeasurePoint {
            id: "land".into(),
            position: land,
        }],
        chain: None,
    };
    let sim = SimulationSpec {
        track: track.spanning(rear0 - wheelbase - 12.0, land + 12.0),
        mesh: mesh.clone(),
        speed,
        first_axle: Some(rear0 + wheelbase),
        tail: (AFTER_S + 0.005) * speed + 0.05,
        rate: spec.rate_hz,
        parallel: false,
        wheel_forces: Some(true),
        ..SimulationSpec::default()
    };
    let clean = simulate_clean(&w, &layout, &sim, &|_| {}).map_err(|e| EstimateError::FlatMap {
        why: format!("the model at {speed} m/s: {e}"),
    })?;
    let mut out = [None, None];
    for (k, side) in [Side::Left, Side::Right].into_iter().enumerate() {
        let l = lengths[k];
        let run = &clean.runs[side as usize];
        let (Some(samples), Some(&static_n)) = (run.contact.get(1), run.static_contact.get(1))
        else {
            return Err(EstimateError::FlatMap {
                why: "the model kept no contact force".into(),
            });
        };
        if l <= 0.0 {
            continue;
        }
        let (peak, _) = samples
            .iter()
            .enumerate()
            .fold(
                (0, f64::NEG_INFINITY),
                |a, (i, &q)| if q > a.1 { (i, q) } else { a },
            );
        let before = (((l / speed) + LEAD_S) * spec.rate_hz).ceil() as usize;
        let after = (AFTER_S * spec.rate_hz).ceil() as usize;
        let lo = peak.saturating_sub(before);
        let hi = (peak + after).min(samples.len());
        out[k] = Some(Cell {
            before: peak - lo,
            dq: samples[lo..hi].iter().map(|q| q - static_n).collect(),
        });
    }
    Ok(out)
}

impl FlatMap {
    /// Writes the map as JSON, whole ([`crate::file::write_whole`]: a link's target
    /// replaced, a temporary of its own beside it).
    pub fn save(&self, path: &std::path::Path) -> Result<(), EstimateError> {
        let fail = |what: &str, e: String| EstimateError::FlatMap {
            why: format!("{what} {}: {e}", path.display()),
        };
        let text = serde_json::to_vec(self).map_err(|e| fail("encoding", e.to_string()))?;
        crate::file::write_whole(path, &text).map_err(|e| fail("writing", e.to_string()))?;
        crate::file::remove_stale(path);
        Ok(())
    }

    /// Reads a map written by [`FlatMap::save`] and checks it against what it must have
    /// been built with.
    pub fn load(
        path: &std::path::Path,
        spec: &FlatMapSpec,
        track: &TrackParams,
        mesh: &MeshParams,
    ) -> Result<FlatMap, EstimateError> {
        let fail = |e: String| EstimateError::FlatMap {
            why: format!("{}: {e}", path.display()),
        };
        let not_a_map = |why: String| EstimateError::NotAFlatMap {
            path: path.display().to_string(),
            why,
        };
        // Only a regular file of a map's size is read: a pipe would hang, a device never end.
        let meta = std::fs::metadata(path).map_err(|e| fail(e.to_string()))?;
        if !meta.is_file() {
            return Err(not_a_map("it is not a regular file".into()));
        }
        if meta.len() > MAX_MAP_BYTES {
            return Err(not_a_map(format!(
                "{} bytes, more than a flat map's {MAX_MAP_BYTES}",
                meta.len()
            )));
        }
        let bytes = std::fs::read(path).map_err(|e| fail(e.to_string()))?;
        // What it is first, read alone: a flat map of any version has its spec and cells,
        // and another version's may not parse as this one's.
        #[derive(Deserialize)]
        struct Head {
            #[serde(default)]
            version: u64,
            spec: Option<serde::de::IgnoredAny>,
            cells: Option<serde::de::IgnoredAny>,
        }
        let v: Head = serde_json::from_slice(&bytes).map_err(|e| not_a_map(e.to_string()))?;
        if v.spec.is_none() || v.cells.is_none() {
            return Err(not_a_map("it has no `spec` and `cells`".into()));
        }
        if v.version != u64::from(MAP_VERSION) {
            return Err(EstimateError::FlatMapOfAnotherVersion {
                path: path.display().to_string(),
                version: v.version,
            });
        }
        let map: FlatMap = serde_json::from_slice(&bytes).map_err(|e| fail(e.to_string()))?;
        let (nl, nv, np) = (
            map.spec.lengths_mm.len(),
            map.spec.speeds.len(),
            map.spec.static_loads_kn.len(),
        );
        if map.cells.len() != nl * nv * np
            || map.statics_n.len() != np
            || map.cells.iter().any(|c| c.before >= c.dq.len())
            || map.cells.iter().flat_map(|c| &c.dq).any(|v| !v.is_finite())
            || map.statics_n.iter().any(|v| !v.is_finite())
            || map.statics_n.windows(2).any(|w| w[1] <= w[0])
        {
            return Err(fail(
                "its cells do not match its grid (a damaged file)".into(),
            ));
        }
        if map.hash != map_hash(spec, track, mesh) || &map.spec != spec {
            return Err(EstimateError::FlatMapOfOtherSettings {
                path: path.display().to_string(),
            });
        }
        if map.contents != contents_sum(&map.statics_n, &map.cells) {
            return Err(fail(
                "its contents do not match their sum (a file damaged or edited since it was built)"
                    .into(),
            ));
        }
        Ok(map)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> (FlatMapSpec, FlatMap) {
        let spec = FlatMapSpec {
            lengths_mm: vec![40.0, 100.0],
            speeds: vec![20.0],
            static_loads_kn: vec![95.0],
            ..FlatMapSpec::default()
        };
        let p = crate::estimate::basis::BasisParams::default();
        let map = FlatMap::build(&spec, &p.track, &p.mesh).unwrap();
        (spec, map)
    }

    #[test]
    fn a_long_flat_at_speed_leaves_the_rail_and_strikes_harder_than_a_short_one() {
        let (_, map) = small();
        assert!((map.statics_n[0] - 95e3).abs() < 1.0, "{:?}", map.statics_n);
        let peak = |s: &ImpactShape| s.dq.iter().cloned().fold(f64::MIN, f64::max);
        let low = |s: &ImpactShape| s.dq.iter().cloned().fold(f64::MAX, f64::min);
        let (short, long) = (map.shape(0.04, 20.0, 95e3), map.shape(0.1, 20.0, 95e3));
        // 100 mm at 20 m/s: the wheel flies (Q = 0, ΔQ = −static) before it lands.
        assert!((low(&long) + 95e3).abs() < 1.0, "{}", low(&long));
        assert!(low(&short) > -95e3 + 1e3 && low(&short) < 0.0);
        assert!(peak(&long) > 2.0 * peak(&short) && peak(&short) > 0.0);
        // The peak is where the map says, and before it the wheel unloads for about
        // L/V (the flat facing the rail) plus the lead.
        assert_eq!(long.dq[long.before], peak(&long));
        let lead = (0.1 / 20.0 + LEAD_S) * map.spec.rate_hz;
        assert!((long.before as f64 - lead).abs() <= 1.0, "{}", long.before);
    }

    #[test]
    fn a_period_s_mean_weighs_each_sample_by_the_share_of_its_own_period_it_covers() {
        // A lopsided strike at 20 kHz (a steep rise, a slow fall), its end samples not 0:
        // a mean taken the wrong way round in time, or over the wrong samples, differs.
        let dq: Vec<f64> = (0..41)
            .map(|k| {
                let x = k as f64 - 12.0;
                let w = if x < 0.0 { 3.0 } else { 9.0 };
                1e5 * (-(x / w).powi(2)).exp() + 500.0
            })
            .collect();
        let s = ImpactShape {
            rate: 20_000.0,
            before: 12,
            dq,
            outside: false,
        };
        let h = 1.0 / s.rate;
        let near = |x: f64, want: f64| (x - want).abs() < 1e-9 * 1e5;
        // Over its own period a sample's mean is the sample; over two, aligned on their
        // boundary, the two's mean; a quarter off, the shares ¼ and ¾; over half a
        // period within one sample, that sample; across a boundary, half of each.
        assert_eq!(s.period_mean(0.0, h), s.dq[12]);
        assert!(near(
            s.period_mean(0.5 * h, 2.0 * h),
            0.5 * (s.dq[12] + s.dq[13])
        ));
        assert!(near(
            s.period_mean(-0.25 * h, h),
            0.25 * s.dq[11] + 0.75 * s.dq[12]
        ));
        assert!(near(s.period_mean(3.0 * h + 0.1 * h, 0.5 * h), s.dq[15]));
        assert!(near(
            s.period_mean(3.5 * h, 0.5 * h),
            0.5 * (s.dq[15] + s.dq[16])
        ));
        // At the ends: a period reaching half a sample before the first holds the
        // first's half; the last sample is dropped (as the knots' hats drop it), and
        // there is nothing beyond either end.
        assert!(near(s.period_mean(-12.5 * h, h), 0.5 * s.dq[0]));
        assert!(near(s.period_mean(27.0 * h, h), s.dq[39]));
        assert!(near(s.period_mean(28.0 * h, h), 0.0));
        assert!(near(s.period_mean(-13.0 * h, h), 0.0));
        // The means over any row of 10 kHz periods hold the shape's impulse (but the
        // dropped last sample's).
        let impulse: f64 = s.dq[..40].iter().sum::<f64>() * h;
        for phase in [0.0, 0.3, 0.5, 0.77] {
            let held: f64 = (-10..20)
                .map(|j| s.period_mean((j as f64 + phase) * 2.0 * h, 2.0 * h) * 2.0 * h)
                .sum();
            assert!(
                (held - impulse).abs() < 1e-9 * impulse,
                "phase {phase}: {held}"
            );
        }
        // A period of nothing, or lost in rounding, is the instant's value.
        assert_eq!(s.period_mean(0.3 * h, 0.0), s.at(0.3 * h));
        assert_eq!(s.period_mean(0.3 * h, 1e-30), s.at(0.3 * h));
    }

    #[test]
    fn the_map_interpolates_between_its_cells_and_a_flat_of_nothing_is_no_change() {
        let (_, map) = small();
        let (a, b) = (map.shape(0.04, 20.0, 95e3), map.shape(0.1, 20.0, 95e3));
        let mid = map.shape(0.07, 20.0, 95e3);
        assert_eq!(mid.before, b.before);
        for t in [-0.004, -0.001, 0.0, 0.002, 0.01] {
            let want = 0.5 * (a.at(t) + b.at(t));
            assert!((mid.at(t) - want).abs() < 1e-6 * b.at(0.0), "at {t}");
        }
        let none = map.shape(0.0, 20.0, 95e3);
        assert!(none.dq.iter().all(|&q| q == 0.0));
        let half = map.shape(0.02, 20.0, 95e3);
        assert!((half.at(0.0) - 0.5 * a.at(0.0)).abs() < 1e-6 * a.at(0.0));
        // Outside the grid's speeds and loads: the nearest edge, flagged.
        assert!(!a.outside && map.shape(0.04, 25.0, 95e3).outside);
        assert_eq!(map.shape(0.04, 25.0, 95e3).dq, a.dq);
    }

    #[test]
    fn a_saved_map_loads_back_and_a_map_of_other_settings_is_refused() {
        let (spec, map) = small();
        let p = crate::estimate::basis::BasisParams::default();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.map");
        map.save(&path).unwrap();
        assert_eq!(FlatMap::load(&path, &spec, &p.track, &p.mesh).unwrap(), map);
        let other = FlatMapSpec {
            speeds: vec![25.0],
            ..spec.clone()
        };
        let e = FlatMap::load(&path, &other, &p.track, &p.mesh).unwrap_err();
        assert!(
            e.to_string()
                .contains("another grid, track, reference wagon or map version"),
            "{e}"
        );
        let mut track = p.track.clone();
        track.sleeper_spacing = 0.65;
        assert!(FlatMap::load(&path, &spec, &track, &p.mesh).is_err());
        std::fs::write(&path, b"{\"spec\": 1}").unwrap();
        assert!(FlatMap::load(&path, &spec, &p.track, &p.mesh).is_err());
        assert!(FlatMapSpec {
            lengths_mm: vec![40.0, 30.0],
            ..spec
        }
        .check()
        .is_err_and(|(field, _)| field == "lengths_mm"));
    }

    #[test]
    fn a_map_of_another_version_is_told_from_one_of_other_settings() {
        let (spec, map) = small();
        let p = crate::estimate::basis::BasisParams::default();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.map");
        let mut v = serde_json::to_value(&map).unwrap();
        assert_eq!(v["version"], MAP_VERSION);
        // Built before the version was kept (no field; its hash another, as MAP_VERSION is
        // hashed), and by a later railwim (its spec with a field this one does not know):
        // told by the version before the hash or the form.
        v["hash"] = 1.into();
        for (version, edit) in [
            (0, None),
            (u64::from(MAP_VERSION) + 1, Some(MAP_VERSION + 1)),
        ] {
            match edit {
                Some(n) => {
                    v["version"] = n.into();
                    v["spec"]["wheel_gauges"] = 2.into();
                }
                None => {
                    v.as_object_mut().unwrap().remove("version");
                }
            }
            std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
            let e = FlatMap::load(&path, &spec, &p.track, &p.mesh).unwrap_err();
            assert!(
                matches!(e, EstimateError::FlatMapOfAnotherVersion { version: n, .. } if n == version),
                "{e}"
            );
            assert!(e.to_string().contains(&format!("version {version}")), "{e}");
        }
    }

    #[test]
    fn a_map_edited_since_it_was_built_is_refused_though_it_parses_and_keeps_its_hash() {
        let (spec, map) = small();
        let p = crate::estimate::basis::BasisParams::default();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.map");
        let edited = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut v = serde_json::to_value(&map).unwrap();
            edit(&mut v);
            std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
            FlatMap::load(&path, &spec, &p.track, &p.mesh)
        };
        assert_eq!(edited(&|_| {}).unwrap(), map);
        // One sample of ΔQ halved; the cells swapped.
        let halved = edited(&|v| {
            let q = &mut v["cells"][0]["dq"][10];
            *q = (q.as_f64().unwrap() * 0.5).into();
        });
        let swapped = edited(&|v| v["cells"].as_array_mut().unwrap().swap(0, 1));
        for e in [halved.unwrap_err(), swapped.unwrap_err()] {
            assert!(e.to_string().contains("damaged or edited"), "{e}");
        }
        // A map without its sum is refused too.
        let e = edited(&|v| {
            v.as_object_mut().unwrap().remove("contents");
        })
        .unwrap_err();
        assert!(e.to_string().contains("damaged or edited"), "{e}");
    }
}
