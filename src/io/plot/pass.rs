//! The pass figures. The train diagram: every axle at its distance from the first, its
//! left wheel's load as a bar above the rail line and its right wheel's below, each with
//! its standard uncertainty, the wheel-load limit (half the axle limit) drawn across, and
//! the wheels of alarmed axles marked.

use std::collections::BTreeSet;

use super::figure::{Figure, Mark, Rgb, Shape, BLACK, WHITE};
use crate::estimate::PassEstimate;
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
