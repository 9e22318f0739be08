//! Wheel tread defects: flats and out-of-round (polygonal) wheels, as the depth of the
//! tread below its nominal circle at the wheel's rotation angle.
//!
//! Eqs. 8–9 take the wheel radius r_ij as a constant. A defect makes it a function of the
//! angle at the contact, r(θ) = R − Δ(θ), where the wheel, rolling without slip, has
//! turned θ = s/R after travelling s. Δ ≥ 0 is a depth into the wheel; it lowers the wheel
//! centre where the wheel follows the rail and opens the contact where it cannot. The
//! shapes:
//! - **fresh flat**: a chord of the circle of length L. At an angle θ from its middle the
//!   tread lies Δ(θ) = R − (R − d_L)/cos θ below the circle, for |θ| < α₀ = asin(L/2R),
//!   with d_L = R − √(R² − L²/4) the chord's sagitta (≈ L²/8R). A depth d other than the
//!   sagitta scales that profile by d/d_L.
//! - **rounded flat**: the worn dip Δ(x) = (d/2)·(1 + cos(2πx/L_r)) for |x| < L_r/2 of
//!   tread x = R·θ from its middle (d defaults to the sagitta of L, L_r to L).
//! - **polygon**: Δ(θ) = −Σ A_n·cos(nθ + φ_n) (the radius deviates by +Σ A_n·cos(nθ + φ_n)),
//!   orders n ≥ 1.
//!
//! Several defects on one wheel add. A flat of length or depth 0 and a harmonic of
//! amplitude 0 are no defect at all, so such a wheel is exactly round.

use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

pub use crate::pass::{Flat, FlatShape, Harmonic, WheelDefects};

/// Why a defect is invalid: the field (relative to the defect entry) and the reason.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectFault {
    pub field: String,
    pub why: String,
}

impl WheelDefects {
    /// Checks every field against a wheel of radius `radius` (m).
    pub fn check(&self, radius: f64) -> Result<(), DefectFault> {
        let fault = |field: String, why: String| Err(DefectFault { field, why });
        for (k, f) in self.flats.iter().enumerate() {
            let at = |name: &str| format!("flats[{k}].{name}");
            if !(f.length_m.is_finite() && f.length_m >= 0.0) {
                return fault(
                    at("length_m"),
                    format!("{} must be non-negative", f.length_m),
                );
            }
            if f.length_m >= 2.0 * radius {
                return fault(
                    at("length_m"),
                    format!(
                        "{} m is beyond the chord limit: a flat must be shorter than the \
                         wheel's diameter, 2R = {} m",
                        f.length_m,
                        2.0 * radius
                    ),
                );
            }
            if f.length_m > 0.0 && f.length_m < MIN_FLAT_M {
                return fault(
                    at("length_m"),
                    format!(
                        "{} m is below the model's resolution ({MIN_FLAT_M} m); give 0 for no flat",
                        f.length_m
                    ),
                );
            }
            if let Some(d) = f.depth_m {
                if !(d.is_finite() && d >= 0.0) {
                    return fault(at("depth_m"), format!("{d} must be non-negative"));
                }
            }
            let depth = f.depth_m.unwrap_or_else(|| sagitta(f.length_m, radius));
            if depth >= 0.1 * radius {
                return fault(
                    at("depth_m"),
                    format!("{depth} m is implausible on a wheel of radius {radius} m"),
                );
            }
            match (f.shape, f.rounded_length_m) {
                (FlatShape::Fresh, Some(_)) => {
                    return fault(
                        at("rounded_length_m"),
                        "is for `shape = \"rounded\"` only".into(),
                    )
                }
                (FlatShape::Rounded, Some(l)) if !(l.is_finite() && l > 0.0 && l < PI * radius) => {
                    return fault(
                        at("rounded_length_m"),
                        format!("{l} must be positive and shorter than half the tread"),
                    )
                }
                _ => {}
            }
            if !f.angle_deg.is_finite() {
                return fault(at("angle_deg"), format!("{} must be finite", f.angle_deg));
            }
        }
        for (k, h) in self.polygon.iter().enumerate() {
            let at = |name: &str| format!("polygon[{k}].{name}");
            if h.order == 0 {
                return fault(at("order"), "must be at least 1".into());
            }
            if !(h.amplitude_m.is_finite() && h.amplitude_m >= 0.0 && h.amplitude_m < 0.01 * radius)
            {
                return fault(
                    at("amplitude_m"),
                    format!(
                        "{} must be non-negative and under 1 % of the radius",
                        h.amplitude_m
                    ),
                );
            }
            if !h.phase_deg.is_finite() {
                return fault(at("phase_deg"), format!("{} must be finite", h.phase_deg));
            }
        }
        Ok(())
    }
}

/// The shortest flat the model takes, m (a shorter one's sagitta is below 10⁻⁹ m).
pub const MIN_FLAT_M: f64 = 1e-3;

/// One flat as the tread profile uses it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
enum Dip {
    /// Chord: R − d_L (the chord's distance from the centre), half-angle α₀, scale d/d_L.
    Chord {
        inner: f64,
        half_angle: f64,
        scale: f64,
    },
    /// Cosine dip: depth, half-length (m of tread).
    Cosine { depth: f64, half_length: f64 },
}

/// The tread of one wheel: its radius and defects, ready to evaluate at any travel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tread {
    /// Rolling radius R, m.
    pub radius: f64,
    /// Flats: their middle's angle at the start (rad, from the contact, in the rolling
    /// direction) and their profile.
    flats: Vec<(f64, Dip)>,
    /// Harmonics: (order, amplitude m, phase rad).
    harmonics: Vec<(f64, f64, f64)>,
}

/// The sagitta of a chord of length `l` on a circle of radius `r`.
pub fn sagitta(l: f64, r: f64) -> f64 {
    r - (r * r - 0.25 * l * l).sqrt()
}

impl Tread {
    /// A round wheel of radius `radius`.
    pub fn round(radius: f64) -> Tread {
        Tread {
            radius,
            flats: Vec::new(),
            harmonics: Vec::new(),
        }
    }

    /// A wheel of radius `radius` with `defects` (checked with [`WheelDefects::check`]);
    /// defects of zero size are left out.
    pub fn new(radius: f64, defects: &[&WheelDefects]) -> Tread {
        let mut t = Tread::round(radius);
        for d in defects {
            for f in &d.flats {
                let sag = sagitta(f.length_m, radius);
                let depth = f.depth_m.unwrap_or(sag);
                if f.length_m <= 0.0 || depth <= 0.0 {
                    continue;
                }
                let dip = match f.shape {
                    FlatShape::Fresh => Dip::Chord {
                        inner: radius - sag,
                        half_angle: (0.5 * f.length_m / radius).asin(),
                        scale: depth / sag,
                    },
                    FlatShape::Rounded => Dip::Cosine {
                        depth,
                        half_length: 0.5 * f.rounded_length_m.unwrap_or(f.length_m),
                    },
                };
                t.flats.push((f.angle_deg.to_radians(), dip));
            }
            for h in &d.polygon {
                if h.amplitude_m > 0.0 {
                    t.harmonics
                        .push((h.order as f64, h.amplitude_m, h.phase_deg.to_radians()));
                }
            }
        }
        t
    }

    /// Whether the wheel is round.
    pub fn is_round(&self) -> bool {
        self.flats.is_empty() && self.harmonics.is_empty()
    }

    /// The shortest stretch of tread over which a defect changes, m: a flat's length, a
    /// harmonic's wavelength 2πR/n. None for a round wheel.
    pub fn shortest_feature(&self) -> Option<f64> {
        let r = self.radius;
        let flats = self.flats.iter().map(|(_, d)| match *d {
            Dip::Chord { half_angle, .. } => 2.0 * r * half_angle,
            Dip::Cosine { half_length, .. } => 2.0 * half_length,
        });
        let harmonics = self.harmonics.iter().map(|&(n, _, _)| TAU * r / n);
        flats.chain(harmonics).min_by(f64::total_cmp)
    }

    /// Depth Δ of the tread below its circle at the contact (m) and its rate along the
    /// travel dΔ/ds, after the wheel has rolled `s` metres from the start of the run.
    pub fn depth(&self, s: f64) -> (f64, f64) {
        let r = self.radius;
        let theta = s / r;
        let (mut depth, mut slope) = (0.0, 0.0);
        for &(angle, dip) in &self.flats {
            // The contact's angle from the flat's middle, in (−π, π].
            let a = theta - angle;
            let a = a - TAU * (a / TAU).round();
            let (d, ds) = match dip {
                Dip::Chord {
                    inner,
                    half_angle,
                    scale,
                } if a.abs() < half_angle => {
                    let c = a.cos();
                    (
                        scale * (r - inner / c),
                        -scale * inner * a.sin() / (c * c) / r,
                    )
                }
                Dip::Cosine { depth, half_length } if (r * a).abs() < half_length => {
                    let k = PI / half_length;
                    let x = r * a;
                    (
                        0.5 * depth * (1.0 + (k * x).cos()),
                        -0.5 * depth * k * (k * x).sin(),
                    )
                }
                _ => (0.0, 0.0),
            };
            depth += d;
            slope += ds;
        }
        for &(n, amp, phase) in &self.harmonics {
            let arg = n * theta + phase;
            depth -= amp * arg.cos();
            slope += amp * n * arg.sin() / r;
        }
        (depth, slope)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pass::Side;

    fn flat(length_m: f64, shape: FlatShape) -> WheelDefects {
        WheelDefects {
            axle: 1,
            side: Side::Left,
            flats: vec![Flat {
                length_m,
                depth_m: None,
                shape,
                rounded_length_m: None,
                angle_deg: 90.0,
            }],
            polygon: Vec::new(),
        }
    }

    #[test]
    fn a_fresh_flat_is_the_chord_of_its_length() {
        let r = 0.46;
        let t = Tread::new(r, &[&flat(0.06, FlatShape::Fresh)]);
        let middle = 0.5 * PI * r;
        // The wiki figure: 60 mm on R = 0.46 m is 0.98 mm deep.
        let (d, slope) = t.depth(middle);
        assert!((d - sagitta(0.06, r)).abs() < 1e-15 && (d - 0.98e-3).abs() < 0.01e-3);
        assert!(slope.abs() < 1e-12);
        // The chord's edges: depth 0 at the half-angle; the tread is a straight line, so
        // the depth at the contact matches the chord's geometry at any angle inside.
        let a0 = (0.03f64 / r).asin();
        assert!(t.depth(middle + r * a0 * 0.999_999).0 < 1e-8);
        assert_eq!(t.depth(middle + r * a0 * 1.000_001).0, 0.0);
        let a: f64 = 0.5 * a0;
        let chord_distance = (r - sagitta(0.06, r)) / a.cos();
        assert!((t.depth(middle + r * a).0 - (r - chord_distance)).abs() < 1e-15);
        // The rate along the travel, against a central difference.
        let h = 1e-7;
        let s = middle + 0.01;
        let fd = (t.depth(s + h).0 - t.depth(s - h).0) / (2.0 * h);
        assert!((t.depth(s).1 - fd).abs() < 1e-6 * fd.abs());
        // Once around, the flat is back.
        assert!((t.depth(middle + TAU * r).0 - d).abs() < 1e-15);
        assert_eq!(t.shortest_feature(), Some(2.0 * r * a0));
    }

    #[test]
    fn a_rounded_flat_is_the_cosine_dip_and_zero_sized_defects_are_none() {
        let r = 0.46;
        let mut w = flat(0.06, FlatShape::Rounded);
        w.flats[0].rounded_length_m = Some(0.1);
        let t = Tread::new(r, &[&w]);
        let middle = 0.5 * PI * r;
        assert!((t.depth(middle).0 - sagitta(0.06, r)).abs() < 1e-15);
        assert!((t.depth(middle + 0.025).0 - 0.5 * sagitta(0.06, r)).abs() < 1e-12);
        assert_eq!(t.depth(middle + 0.051).0, 0.0);
        let h = 1e-7;
        let s = middle - 0.013;
        let fd = (t.depth(s + h).0 - t.depth(s - h).0) / (2.0 * h);
        assert!((t.depth(s).1 - fd).abs() < 1e-6 * fd.abs());

        let zero = WheelDefects {
            polygon: vec![Harmonic {
                order: 4,
                amplitude_m: 0.0,
                phase_deg: 10.0,
            }],
            ..flat(0.0, FlatShape::Fresh)
        };
        assert!(Tread::new(r, &[&zero]).is_round());
        assert_eq!(Tread::new(r, &[&zero]), Tread::round(r));
    }

    #[test]
    fn a_polygon_is_its_harmonics() {
        let r = 0.46;
        let w = WheelDefects {
            axle: 1,
            side: Side::Right,
            flats: Vec::new(),
            polygon: vec![Harmonic {
                order: 3,
                amplitude_m: 1e-4,
                phase_deg: 30.0,
            }],
        };
        let t = Tread::new(r, &[&w]);
        for s in [0.0, 0.1, 0.77, 2.5] {
            let arg = 3.0 * s / r + PI / 6.0;
            assert!((t.depth(s).0 + 1e-4 * arg.cos()).abs() < 1e-18);
            assert!((t.depth(s).1 - 3e-4 * arg.sin() / r).abs() < 1e-15);
        }
        assert!((t.shortest_feature().unwrap() - TAU * r / 3.0).abs() < 1e-15);
    }

    #[test]
    fn bad_defects_name_their_field() {
        let r = 0.46;
        let check = |w: &WheelDefects| w.check(r).unwrap_err().field;
        assert_eq!(check(&flat(1.0, FlatShape::Fresh)), "flats[0].length_m");
        assert_eq!(check(&flat(-0.01, FlatShape::Fresh)), "flats[0].length_m");
        let mut w = flat(0.05, FlatShape::Fresh);
        w.flats[0].depth_m = Some(-1e-3);
        assert_eq!(check(&w), "flats[0].depth_m");
        w.flats[0].depth_m = None;
        w.flats[0].rounded_length_m = Some(0.1);
        assert_eq!(check(&w), "flats[0].rounded_length_m");
        w.polygon.push(Harmonic {
            order: 0,
            amplitude_m: 1e-4,
            phase_deg: 0.0,
        });
        w.flats.clear();
        assert_eq!(check(&w), "polygon[0].order");
        assert!(flat(0.1, FlatShape::Fresh).check(r).is_ok());
    }
}
