//! The train diagram of a pass as inline SVG: every axle at its distance from the first,
//! its left wheel's load as a bar above the rail line and its right wheel's below, each
//! with its standard uncertainty, the line category's wheel-load limit (half the axle
//! limit) drawn across, and the wheels of alarmed axles marked.

use std::collections::BTreeSet;
use std::fmt::Write;

use crate::estimate::PassEstimate;
use crate::model::vehicle::GRAVITY;
use crate::station::alarms::Alarm;

const WIDTH: f64 = 960.0;
const HALF: f64 = 120.0;
const MARGIN: f64 = 48.0;

/// The axles (1-based) an alarm is about: overloads and wheel imbalances.
pub fn alarmed_axles(alarms: &[Alarm]) -> BTreeSet<usize> {
    alarms
        .iter()
        .filter_map(|a| match a {
            Alarm::AxleOverload { axle, .. } | Alarm::WheelImbalance { axle, .. } => Some(*axle),
            _ => None,
        })
        .collect()
}

/// The diagram of `e`, the alarmed wheels marked, the limit from `axle_limit_t`.
pub fn train_diagram(e: &PassEstimate, alarms: &[Alarm], axle_limit_t: f64) -> String {
    let alarmed = alarmed_axles(alarms);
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
    let mut svg = format!(
        "<svg class=\"train\" viewBox=\"0 0 {WIDTH} {height}\" role=\"img\" \
         aria-label=\"Wheel loads of {} axles\" xmlns=\"http://www.w3.org/2000/svg\">\n",
        e.axles.len()
    );
    let _ = writeln!(
        svg,
        "<line class=\"rail\" x1=\"{:.1}\" y1=\"{mid:.1}\" x2=\"{:.1}\" y2=\"{mid:.1}\"/>\n\
         <text class=\"label\" x=\"4\" y=\"{:.1}\">left</text>\
         <text class=\"label\" x=\"4\" y=\"{:.1}\">right</text>",
        MARGIN / 2.0,
        WIDTH - MARGIN / 2.0,
        mid - HALF + 12.0,
        mid + HALF - 4.0,
    );
    for sign in [-1.0, 1.0] {
        let ly = mid + sign * y(limit_kn);
        let _ = writeln!(
            svg,
            "<line class=\"limit\" x1=\"{:.1}\" y1=\"{ly:.1}\" x2=\"{:.1}\" y2=\"{ly:.1}\"/>",
            MARGIN / 2.0,
            WIDTH - MARGIN / 2.0
        );
    }
    let _ = writeln!(
        svg,
        "<text class=\"label limit-label\" x=\"{:.1}\" y=\"{:.1}\">limit {limit_kn:.0} kN per wheel \
         ({axle_limit_t:.1} t per axle)</text>",
        WIDTH - MARGIN / 2.0,
        mid - y(limit_kn) - 4.0,
    );
    let bar = (WIDTH - 2.0 * MARGIN) / (e.axles.len().max(1) as f64) * 0.5;
    let bar = bar.clamp(2.0, 14.0);
    for a in &e.axles {
        let cx = x(a.distance_m);
        let mark = alarmed.contains(&a.axle);
        let class = if mark { "wheel alarmed" } else { "wheel" };
        for (side, load, u, sign) in [
            ("left", a.left_n, a.left_u_n, -1.0),
            ("right", a.right_n, a.right_u_n, 1.0),
        ] {
            let (kn, ukn) = (load / 1000.0, u / 1000.0);
            let h = y(kn.max(0.0));
            let y0 = if sign < 0.0 { mid - h } else { mid };
            let _ = writeln!(
                svg,
                "<rect class=\"{class}\" data-axle=\"{}\" data-side=\"{side}\" data-alarmed=\"{mark}\" \
                 x=\"{:.1}\" y=\"{y0:.1}\" width=\"{bar:.1}\" height=\"{h:.1}\">\
                 <title>axle {} {side}: {kn:.1} ± {ukn:.1} kN</title></rect>",
                a.axle,
                cx - bar / 2.0,
                a.axle,
            );
            let (e0, e1) = (mid + sign * y(kn - ukn), mid + sign * y(kn + ukn));
            let _ = writeln!(
                svg,
                "<line class=\"whisker\" x1=\"{cx:.1}\" y1=\"{e0:.1}\" x2=\"{cx:.1}\" y2=\"{e1:.1}\"/>"
            );
        }
        let _ = writeln!(
            svg,
            "<text class=\"axle-number\" x=\"{cx:.1}\" y=\"{:.1}\">{}</text>",
            height - 8.0,
            a.axle
        );
    }
    svg.push_str("</svg>\n");
    svg
}
