//! The pass figures. The train diagram: every axle at its distance from the first, its
//! left wheel's load as a bar above the rail line and its right wheel's below, each with
//! its standard uncertainty, the wheel-load limit (half the axle limit) drawn across, and
//! the wheels of alarmed axles marked. The channels: each channel's measured strain with
//! the fitted model over it, and the residual below on the same scale.

use std::collections::BTreeSet;

use super::figure::{Figure, Mark, Rgb, Shape, BLACK, WHITE};
use crate::estimate::{ChannelFit, PassEstimate};
use crate::model::vehicle::GRAVITY;

const WIDTH: f64 = 960.0;
/// Height of each rail's half of the diagram, px.
const HALF: f64 = 120.0;
const MARGIN: f64 = 48.0;
const WHEEL: Rgb = [111, 143, 184];
const ALARMED: Rgb = [179, 38, 30];
const MUTED: Rgb = [91, 100, 112];

/// The train diagram of `e`: the wheels of the `alarmed` axles (1-based) marked, the
/// limit from `axle_limit_t`. Each wheel's bar carries the class `wheel` (and `alarmed`),
/// `data-axle`, `data-side` and `data-alarmed`, and its load as a tooltip.
pub fn train_diagram(e: &PassEstimate, alarmed: &BTreeSet<usize>, axle_limit_t: f64) -> Figure {
    let limit_kn = axle_limit_t * GRAVITY / 2.0;
    let top = e
        .axles
        .iter()
        .flat_map(|a| [a.left_n + a.left_u_n, a.right_n + a.right_u_n])
        .fold(limit_kn * 1000.0, f64::max)
        / 1000.0
        * 1.1;
    let length = e
        .axles
        .iter()
        .map(|a| a.distance_m)
        .fold(0.0, f64::max)
        .max(1.0);
    let height = 2.0 * HALF + 2.0 * MARGIN;
    let mid = MARGIN + HALF;
    let x = |d: f64| MARGIN + d / length * (WIDTH - 2.0 * MARGIN);
    let y = |kn: f64| kn / top * HALF;
    let mut f = Figure::new(WIDTH, height);
    f.class = "train".into();
    f.label = format!("Wheel loads of {} axles", e.axles.len());
    let (x0, x1) = (MARGIN / 2.0, WIDTH - MARGIN / 2.0);
    f.shapes.push(Shape::rect(0.0, 0.0, WIDTH, height, WHITE));
    f.shapes.push(Shape::line(x0, mid, x1, mid, BLACK, 1.5));
    f.shapes.push(label(4.0, mid - HALF, "LEFT", -1, MUTED));
    f.shapes
        .push(label(4.0, mid + HALF - 14.0, "RIGHT", -1, MUTED));
    for sign in [-1.0, 1.0] {
        let ly = mid + sign * y(limit_kn);
        f.shapes.push(Shape::Line {
            x1: x0,
            y1: ly,
            x2: x1,
            y2: ly,
            stroke: ALARMED,
            width: 1.0,
            dash: Some(5.0),
        });
    }
    // Above the diagram, clear of the bars.
    f.shapes.push(label(
        x1,
        MARGIN / 2.0 - 10.0,
        &format!("LIMIT {limit_kn:.0} KN PER WHEEL ({axle_limit_t:.1} T PER AXLE)"),
        1,
        ALARMED,
    ));
    let bar = ((WIDTH - 2.0 * MARGIN) / (e.axles.len().max(1) as f64) * 0.5).clamp(2.0, 14.0);
    for a in &e.axles {
        let cx = x(a.distance_m);
        let mark = alarmed.contains(&a.axle);
        for (side, load, u, sign) in [
            ("left", a.left_n, a.left_u_n, -1.0),
            ("right", a.right_n, a.right_u_n, 1.0),
        ] {
            let (kn, ukn) = (load / 1000.0, u / 1000.0);
            let h = y(kn.max(0.0));
            f.shapes.push(Shape::Rect {
                x: cx - bar / 2.0,
                y: if sign < 0.0 { mid - h } else { mid },
                w: bar,
                h,
                fill: if mark { ALARMED } else { WHEEL },
                mark: Some(Box::new(Mark {
                    class: if mark { "wheel alarmed" } else { "wheel" }.into(),
                    data: vec![
                        ("axle".into(), a.axle.to_string()),
                        ("side".into(), side.into()),
                        ("alarmed".into(), mark.to_string()),
                    ],
                    title: format!("axle {} {side}: {kn:.1} ± {ukn:.1} kN", a.axle),
                })),
            });
            let (e0, e1) = (mid + sign * y(kn - ukn), mid + sign * y(kn + ukn));
            f.shapes.push(Shape::line(cx, e0, cx, e1, BLACK, 1.0));
        }
        f.shapes
            .push(label(cx, height - 16.0, &a.axle.to_string(), 0, MUTED));
    }
    f
}

fn label(x: f64, y: f64, text: &str, anchor: i8, fill: Rgb) -> Shape {
    Shape::Text {
        x,
        y,
        text: text.into(),
        scale: 1,
        anchor,
        vertical: false,
        fill,
    }
}

const CHANNEL_W: f64 = 470.0;
const CHANNEL_H: f64 = 130.0;
const MEASURED: Rgb = [150, 150, 150];
const FITTED: Rgb = [29, 79, 145];

/// The pass in one figure: the train diagram above the channels.
pub fn pass_figure(
    e: &PassEstimate,
    fits: &[ChannelFit],
    alarmed: &BTreeSet<usize>,
    axle_limit_t: f64,
) -> Figure {
    Figure::stack(vec![
        train_diagram(e, alarmed, axle_limit_t),
        channels(fits),
    ])
}

/// Every channel's rows against the fitted model, two channels (a point's left and right)
/// to a row; each panel's residual in a strip below it, on the panel's scale. The
/// measured rows are grey, the fit blue, the residual red; the figure is `WIDTH` wide.
pub fn channels(fits: &[ChannelFit]) -> Figure {
    let mut points: Vec<&str> = Vec::new();
    for f in fits {
        if !points.contains(&f.point.as_str()) {
            points.push(&f.point);
        }
    }
    let rows = points.len();
    let mut fig = Figure::new(WIDTH, rows as f64 * (CHANNEL_H + 24.0) + 28.0);
    fig.shapes.push(Shape::rect(0.0, 0.0, fig.w, fig.h, WHITE));
    fig.shapes.push(Shape::text(
        8.0,
        6.0,
        "STRAIN (UE): MEASURED (GREY), FITTED (BLUE), RESIDUAL (RED) AGAINST TIME",
        1,
        -1,
    ));
    for f in fits {
        let row = points.iter().position(|p| *p == f.point).unwrap_or(0);
        let col = usize::from(f.side == crate::pass::Side::Right);
        let x0 = 8.0 + col as f64 * (CHANNEL_W + 4.0);
        let y0 = 28.0 + row as f64 * (CHANNEL_H + 24.0);
        panel(&mut fig, f, x0, y0);
    }
    fig
}

/// One channel's panel at (x0, y0): 70 % of its height for the signal, the rest for the
/// residual.
fn panel(fig: &mut Figure, f: &ChannelFit, x0: f64, y0: f64) {
    let n = f.measured.len().min(f.fitted.len());
    let (lo, hi) = f.measured[..n]
        .iter()
        .chain(&f.fitted[..n])
        .fold((0.0f64, 0.0f64), |(a, b), v| (a.min(*v), b.max(*v)));
    let span = (hi - lo).max(1e-9);
    let (sh, rh) = (0.7 * CHANNEL_H, 0.3 * CHANNEL_H);
    let x = |k: usize| x0 + k as f64 / (n.max(2) - 1) as f64 * CHANNEL_W;
    let y = |v: f64| y0 + (hi - v) / span * sh;
    let ry = |v: f64| y0 + sh + rh / 2.0 - v / span * sh;
    fig.shapes.push(Shape::text(
        x0,
        y0 - 12.0,
        format!(
            "{} {}: {:.1} TO {:.1} UE, {:.1} S",
            f.point.to_uppercase(),
            f.side.as_str().to_uppercase(),
            lo,
            hi,
            n as f64 / f.rate_hz.max(1e-9)
        ),
        1,
        -1,
    ));
    fig.shapes.push(Shape::line(
        x0,
        ry(0.0),
        x0 + CHANNEL_W,
        ry(0.0),
        MUTED,
        0.5,
    ));
    let line = |values: &[f64], at: &dyn Fn(f64) -> f64, stroke: Rgb| Shape::Polyline {
        points: thin(values)
            .into_iter()
            .map(|(k, v)| (x(k), at(v)))
            .collect(),
        stroke,
        width: 1.0,
    };
    let residual: Vec<f64> = f.measured[..n]
        .iter()
        .zip(&f.fitted[..n])
        .map(|(m, p)| m - p)
        .collect();
    fig.shapes.push(line(&f.measured[..n], &y, MEASURED));
    fig.shapes.push(line(&f.fitted[..n], &y, FITTED));
    fig.shapes.push(line(&residual, &ry, ALARMED));
}

/// At most about 1000 points of a series: each stretch's first, lowest and highest, so
/// the peaks stay.
fn thin(values: &[f64]) -> Vec<(usize, f64)> {
    let step = values.len().div_ceil(333).max(1);
    if step <= 1 {
        return values.iter().copied().enumerate().collect();
    }
    let mut out = Vec::with_capacity(3 * values.len() / step + 3);
    for (c, chunk) in values.chunks(step).enumerate() {
        let base = c * step;
        let (imin, imax) = chunk.iter().enumerate().fold((0, 0), |(a, b), (k, v)| {
            (
                if *v < chunk[a] { k } else { a },
                if *v > chunk[b] { k } else { b },
            )
        });
        let mut picks = [0, imin, imax];
        picks.sort_unstable();
        for k in picks {
            if out.last().map(|(i, _)| *i) != Some(base + k) {
                out.push((base + k, chunk[k]));
            }
        }
    }
    out
}
