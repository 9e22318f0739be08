//! Heatmaps over a campaign's grid: the error surfaces of paper Figs. 20–21 (each panel
//! one method's e_max(V, f_n) on a shared logarithmic colour scale, with the contour of
//! the accuracy zone, e_max = 10 %), and the wheel campaign's detection probability over
//! speed × flat length (a linear scale).

use super::figure::{Figure, Rgb, Shape, BLACK, WHITE};
use super::PlotError;

/// One panel: values on the grid, `values[i_x * ys.len() + i_y]`, as fractions.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub values: Vec<f64>,
}

/// A figure of side-by-side panels over the same grid (x across, y up).
#[derive(Debug, Clone)]
pub struct Heatmaps {
    pub title: String,
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    /// The axes' and the colour bar's labels.
    pub x_label: String,
    pub y_label: String,
    pub bar_label: String,
    pub scale: Scale,
    pub panels: Vec<Panel>,
    /// Level of the contour line (0.1: the paper's accuracy zone).
    pub contour: f64,
}

/// How values map to colours.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// log10 of the value in per cent, from 0.1 % to 100 % (an error surface).
    LogPercent,
    /// The value itself, from `lo` to `hi` (a probability: 0 to 1).
    Linear { lo: f64, hi: f64 },
}

impl Scale {
    /// Where `value` falls on the bar, 0 to 1.
    fn position(self, value: f64) -> f64 {
        let t = match self {
            Scale::LogPercent => {
                ((100.0 * value).max(1e-9).log10() - LOG_MIN) / (LOG_MAX - LOG_MIN)
            }
            Scale::Linear { lo, hi } => (value - lo) / (hi - lo),
        };
        t.clamp(0.0, 1.0)
    }

    /// The value at bar position `t`.
    fn value(self, t: f64) -> f64 {
        match self {
            Scale::LogPercent => 10f64.powf(LOG_MIN + t * (LOG_MAX - LOG_MIN)) / 100.0,
            Scale::Linear { lo, hi } => lo + t * (hi - lo),
        }
    }

    /// The bar's labels and their positions.
    fn labels(self) -> Vec<(String, f64)> {
        match self {
            Scale::LogPercent => [("0.1 %", -1.0), ("1 %", 0.0), ("10 %", 1.0), ("100 %", 2.0)]
                .map(|(s, l)| (s.to_string(), (l - LOG_MIN) / (LOG_MAX - LOG_MIN)))
                .to_vec(),
            Scale::Linear { lo, hi } => (0..=4)
                .map(|k| {
                    let t = k as f64 / 4.0;
                    (round_label(lo + t * (hi - lo)), t)
                })
                .collect(),
        }
    }
}

const PANEL: f64 = 400.0;
const LEFT: f64 = 80.0;
const TOP: f64 = 70.0;
const GAP: f64 = 90.0;
const BOTTOM: f64 = 70.0;
const BAR: f64 = 20.0;
const BAR_LABELS: f64 = 90.0;
/// Colour scale: log10 of e_max in per cent, from 0.1 % to 100 %.
const LOG_MIN: f64 = -1.0;
const LOG_MAX: f64 = 2.0;

/// Viridis, sampled at 9 stops.
const VIRIDIS: [Rgb; 9] = [
    [68, 1, 84],
    [71, 44, 122],
    [59, 81, 139],
    [44, 113, 142],
    [33, 144, 141],
    [39, 173, 129],
    [92, 200, 99],
    [170, 220, 50],
    [253, 231, 37],
];

fn colour(scale: Scale, value: f64) -> Rgb {
    if !value.is_finite() {
        return [200, 200, 200];
    }
    let t = scale.position(value) * (VIRIDIS.len() - 1) as f64;
    let i = (t as usize).min(VIRIDIS.len() - 2);
    let w = t - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    [0, 1, 2].map(|k| (a[k] as f64 + w * (b[k] as f64 - a[k] as f64)).round() as u8)
}

impl Heatmaps {
    fn size(&self) -> (f64, f64) {
        let n = self.panels.len() as f64;
        (
            LEFT + n * PANEL + (n - 1.0).max(0.0) * GAP + 40.0 + BAR + BAR_LABELS,
            TOP + PANEL + BOTTOM,
        )
    }

    fn shapes(&self) -> Result<Vec<Shape>, PlotError> {
        let (ns, nf) = (self.xs.len(), self.ys.len());
        if ns < 2 || nf < 2 {
            return Err(PlotError::Grid(ns, nf));
        }
        let (w, h) = self.size();
        let mut out = vec![Shape::Rect {
            x: 0.0,
            y: 0.0,
            w,
            h,
            fill: WHITE,
            mark: None,
        }];
        out.push(Shape::Text {
            x: w / 2.0,
            y: 18.0,
            text: self.title.clone(),
            scale: 2,
            anchor: 0,
            vertical: false,
            fill: BLACK,
        });
        let (cw, ch) = (PANEL / ns as f64, PANEL / nf as f64);
        for (p, panel) in self.panels.iter().enumerate() {
            let x0 = LEFT + p as f64 * (PANEL + GAP);
            out.push(Shape::Text {
                x: x0 + PANEL / 2.0,
                y: TOP - 22.0,
                text: panel.title.clone(),
                scale: 2,
                anchor: 0,
                vertical: false,
                fill: BLACK,
            });
            for i in 0..ns {
                for j in 0..nf {
                    out.push(Shape::Rect {
                        x: x0 + i as f64 * cw,
                        // y increases upwards.
                        y: TOP + PANEL - (j + 1) as f64 * ch,
                        w: cw,
                        h: ch,
                        fill: colour(self.scale, panel.values[i * nf + j]),
                        mark: None,
                    });
                }
            }
            // The contour through the cell centres (marching squares).
            let centre = |i: f64, j: f64| (x0 + (i + 0.5) * cw, TOP + PANEL - (j + 0.5) * ch);
            for (a, b) in contour_segments(&panel.values, ns, nf, self.contour) {
                let (x1, y1) = centre(a.0, a.1);
                let (x2, y2) = centre(b.0, b.1);
                out.push(Shape::Line {
                    x1,
                    y1,
                    x2,
                    y2,
                    stroke: WHITE,
                    width: 2.0,
                    dash: None,
                });
            }
            // Frame and axes.
            for (x1, y1, x2, y2) in [
                (x0, TOP, x0 + PANEL, TOP),
                (x0, TOP + PANEL, x0 + PANEL, TOP + PANEL),
                (x0, TOP, x0, TOP + PANEL),
                (x0 + PANEL, TOP, x0 + PANEL, TOP + PANEL),
            ] {
                out.push(Shape::Line {
                    x1,
                    y1,
                    x2,
                    y2,
                    stroke: BLACK,
                    width: 1.0,
                    dash: None,
                });
            }
            // Ticks at the centres of up to five cells evenly spaced in index, labelled
            // with their grid values (a grid need not be even).
            for (i, v) in ticks(&self.xs) {
                let x = x0 + (0.5 + i as f64) * cw;
                out.push(Shape::line(
                    x,
                    TOP + PANEL,
                    x,
                    TOP + PANEL + 5.0,
                    BLACK,
                    1.0,
                ));
                out.push(Shape::text(x, TOP + PANEL + 10.0, round_label(v), 2, 0));
            }
            for (j, v) in ticks(&self.ys) {
                let y = TOP + PANEL - (0.5 + j as f64) * ch;
                out.push(Shape::line(x0 - 5.0, y, x0, y, BLACK, 1.0));
                out.push(Shape::text(x0 - 8.0, y - 7.0, round_label(v), 2, 1));
            }
            out.push(Shape::text(
                x0 + PANEL / 2.0,
                TOP + PANEL + 36.0,
                self.x_label.clone(),
                2,
                0,
            ));
            out.push(Shape::Text {
                x: x0 - 62.0,
                y: TOP + PANEL / 2.0,
                text: self.y_label.clone(),
                scale: 2,
                anchor: 0,
                vertical: true,
                fill: BLACK,
            });
        }
        // Colour bar.
        let bx = LEFT + self.panels.len() as f64 * (PANEL + GAP) - GAP + 40.0;
        let steps = 100;
        for k in 0..steps {
            let t = k as f64 / steps as f64;
            out.push(Shape::Rect {
                x: bx,
                y: TOP + PANEL - (k + 1) as f64 * PANEL / steps as f64,
                w: BAR,
                h: PANEL / steps as f64 + 0.5,
                fill: colour(self.scale, self.scale.value(t)),
                mark: None,
            });
        }
        for (label, t) in self.scale.labels() {
            let y = TOP + PANEL - t * PANEL;
            out.push(Shape::line(bx + BAR, y, bx + BAR + 5.0, y, BLACK, 1.0));
            out.push(Shape::text(bx + BAR + 8.0, y - 7.0, label, 2, -1));
        }
        out.push(Shape::text(
            bx,
            TOP + PANEL + 20.0,
            self.bar_label.clone(),
            2,
            -1,
        ));
        Ok(out)
    }
}

impl Heatmaps {
    /// The figure, laid out.
    pub fn figure(&self) -> Result<Figure, PlotError> {
        let (w, h) = self.size();
        let mut f = Figure::new(w, h);
        f.shapes = self.shapes()?;
        Ok(f)
    }

    /// The figure as SVG.
    pub fn svg(&self) -> Result<String, PlotError> {
        Ok(self.figure()?.svg())
    }

    /// The figure as PNG (8-bit RGB).
    pub fn png(&self) -> Result<Vec<u8>, PlotError> {
        self.figure()?.png()
    }
}

/// Every index of a grid of up to eight values, else five evenly spaced, with their
/// values.
fn ticks(grid: &[f64]) -> Vec<(usize, f64)> {
    let n = grid.len();
    if n <= 8 {
        return grid.iter().copied().enumerate().collect();
    }
    let mut out: Vec<(usize, f64)> = (0..=4)
        .map(|k| (k * (n - 1) + 2) / 4)
        .map(|i| (i, grid[i]))
        .collect();
    out.dedup_by_key(|t| t.0);
    out
}

/// Short tick labels: integers when whole.
fn round_label(v: f64) -> String {
    if (v - v.round()).abs() < 1e-6 {
        format!("{}", v.round())
    } else {
        format!("{v:.1}")
    }
}

/// Marching squares on the grid of cell centres: segments (in fractional cell indices)
/// where `values` crosses `level`.
fn contour_segments(
    values: &[f64],
    ns: usize,
    nf: usize,
    level: f64,
) -> Vec<((f64, f64), (f64, f64))> {
    let v = |i: usize, j: usize| values[i * nf + j];
    let mut out = Vec::new();
    for i in 0..ns - 1 {
        for j in 0..nf - 1 {
            // Corners counter-clockwise: (i,j), (i+1,j), (i+1,j+1), (i,j+1).
            let c = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)];
            let vals = c.map(|(a, b)| v(a, b));
            if vals.iter().any(|x| !x.is_finite()) {
                continue;
            }
            let mut pts = Vec::new();
            for e in 0..4 {
                let (a, b) = (e, (e + 1) % 4);
                let (va, vb) = (vals[a], vals[b]);
                if (va > level) != (vb > level) {
                    let t = (level - va) / (vb - va);
                    let (pa, pb) = (c[a], c[b]);
                    pts.push((
                        pa.0 as f64 + t * (pb.0 as f64 - pa.0 as f64),
                        pa.1 as f64 + t * (pb.1 as f64 - pa.1 as f64),
                    ));
                }
            }
            match pts.len() {
                2 => out.push((pts[0], pts[1])),
                4 => {
                    out.push((pts[0], pts[1]));
                    out.push((pts[2], pts[3]));
                }
                _ => {}
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure() -> Heatmaps {
        let speeds: Vec<f64> = (0..5).map(|k| 10.0 + 7.5 * k as f64).collect();
        let cutoffs: Vec<f64> = (0..4).map(|k| 10.0 + 10.0 * k as f64).collect();
        // e_max grows with speed and falls with cut-off: the 10 % contour crosses.
        let values: Vec<f64> = speeds
            .iter()
            .flat_map(|v| cutoffs.iter().map(move |f| 0.01 * v / f * 4.0))
            .collect();
        Heatmaps {
            title: "test".into(),
            xs: speeds,
            ys: cutoffs,
            x_label: "V (M/S)".into(),
            y_label: "F_N (HZ)".into(),
            bar_label: "E_MAX".into(),
            scale: Scale::LogPercent,
            panels: vec![
                Panel {
                    title: "paper".into(),
                    values: values.clone(),
                },
                Panel {
                    title: "default".into(),
                    values: values.iter().map(|v| v / 10.0).collect(),
                },
            ],
            contour: 0.1,
        }
    }

    #[test]
    fn the_contour_lies_between_cells_on_either_side_of_the_level() {
        let f = figure();
        let segs = contour_segments(&f.panels[0].values, 5, 4, 0.1);
        assert!(!segs.is_empty());
        for (a, b) in segs {
            for p in [a, b] {
                // Value along the grid at the crossing, by bilinear interpolation of 0.04·v/f.
                let v = 10.0 + 7.5 * p.0;
                let fc = 10.0 + 10.0 * p.1;
                let value = 0.04 * v / fc;
                assert!((value - 0.1).abs() < 0.03, "{p:?}: {value}");
            }
        }
        // The second panel (10× lower) has no cell above 10 %: no contour.
        assert!(contour_segments(&f.panels[1].values, 5, 4, 0.1).is_empty());
    }

    #[test]
    fn an_uneven_grid_is_ticked_at_its_own_values_and_a_probability_on_a_linear_bar() {
        let flats = [0.0, 20.0, 30.0, 40.0, 60.0, 80.0, 100.0];
        assert_eq!(ticks(&flats).len(), 7);
        assert_eq!(ticks(&flats)[1], (1, 20.0));
        let speeds: Vec<f64> = (0..25).map(|k| 8.0 + k as f64).collect();
        assert_eq!(
            ticks(&speeds),
            [(0, 8.0), (6, 14.0), (12, 20.0), (18, 26.0), (24, 32.0)]
        );
        let uneven = [0.0, 1.0, 2.0, 3.0, 5.0, 8.0, 13.0, 21.0, 34.0, 55.0];
        assert_eq!(ticks(&uneven)[1], (2, 2.0));
        let p = Scale::Linear { lo: 0.0, hi: 1.0 };
        assert_eq!(p.position(0.5), 0.5);
        assert_eq!(p.position(2.0), 1.0);
        assert_eq!(p.value(0.25), 0.25);
        assert_eq!(p.labels()[4], ("1".to_string(), 1.0));
        // The log scale keeps the paper's: 10 % two thirds up the bar.
        assert!((Scale::LogPercent.position(0.1) - 2.0 / 3.0).abs() < 1e-12);
        let mut f = figure();
        (f.ys, f.scale, f.y_label) = (flats[..4].to_vec(), p, "FLAT (MM)".into());
        let svg = f.svg().unwrap();
        assert!(svg.contains("FLAT (MM)") && svg.contains(">30<"), "{svg}");
    }

    #[test]
    fn svg_and_png_are_written() {
        let f = figure();
        let svg = f.svg().unwrap();
        assert!(svg.starts_with("<svg"));
        assert_eq!(svg.matches("<rect").count(), 1 + 2 * 20 + 100);
        let png = f.png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        // Decodes to the figure's size.
        let decoder = png::Decoder::new(std::io::Cursor::new(&png));
        let reader = decoder.read_info().unwrap();
        let (w, h) = f.size();
        assert_eq!(reader.info().width, w.ceil() as u32);
        assert_eq!(reader.info().height, h.ceil() as u32);
    }

    #[test]
    fn a_grid_of_one_row_is_refused() {
        let mut f = figure();
        f.xs.truncate(1);
        assert!(matches!(f.svg(), Err(PlotError::Grid(1, 4))));
    }
}
