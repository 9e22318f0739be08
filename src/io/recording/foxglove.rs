//! The Foxglove layout that opens a station's pass recordings ready to read ([`layout`]):
//! per measure point, both rails' fitted strain against the fitted model; every channel's
//! residual; the axles of the result as a table; and the whole `/result`.
//!
//! Foxglove's Plot panel draws one number per message against time, so the strain batches
//! (100 samples a message) cannot be drawn as a curve over the pass. The layout plots the
//! station recording's `/fit/<point>/<side>` messages instead, one per channel holding the
//! whole pass, against their row index (the Plot panel's "Array index" x axis; row k is at
//! `start_ns + k · 10⁹ / rate_hz`). Those messages are logged at the pass's start, so they
//! are shown from the moment the file opens.
//!
//! The file is the layout JSON that Foxglove imports ("Import from file…" in the layout
//! menu): `configById` (each panel's settings), `layout` (the mosaic of panels),
//! `globalVariables`, `userNodes` and `playbackConfig`. It is made from the station's
//! measure points; the copy for the embedded default station is committed as
//! `docs/foxglove/pass-layout.json` (`railwim schemas` writes it; a test checks it).

use serde_json::{json, Value};

use super::{fit_topic, RESULT_TOPIC};
use crate::pass::Side;

/// File name of the committed layout, under `docs/foxglove/`.
pub const LAYOUT_FILE: &str = "pass-layout.json";

/// The layout for a station whose measure points are `points` (ids, in track order).
pub fn layout(points: &[&str]) -> Value {
    let mut config = serde_json::Map::new();
    let mut plots = Vec::new();
    for p in points {
        let id = format!("Plot!fit-{p}");
        let series: Vec<Value> = [Side::Left, Side::Right]
            .into_iter()
            .flat_map(|side| {
                let topic = fit_topic(p, side);
                [
                    series(&topic, "measured", &format!("{side} measured")),
                    series(&topic, "fitted", &format!("{side} fitted")),
                ]
            })
            .collect();
        config.insert(
            id.clone(),
            plot(&format!("{p}: strain and fit, µε (by row)"), series),
        );
        plots.push(id);
    }
    let residuals: Vec<Value> = points
        .iter()
        .flat_map(|p| [Side::Left, Side::Right].map(|side| (p, side)))
        .map(|(p, side)| series(&fit_topic(p, side), "residual", &format!("{p} {side}")))
        .collect();
    config.insert(
        "Plot!residual".into(),
        plot("Residual, µε (by row)", residuals),
    );
    plots.push("Plot!residual".into());
    config.insert(
        "Table!axles".into(),
        json!({
            "foxglovePanelTitle": "Axles",
            "topicPath": format!("{RESULT_TOPIC}.estimate.axles"),
        }),
    );
    config.insert(
        "RawMessages!result".into(),
        json!({
            "foxglovePanelTitle": "Result",
            "topicPath": RESULT_TOPIC,
            "diffEnabled": false,
            "diffMethod": "custom",
            "diffTopicPath": "",
            "showFullMessageForDiff": false,
            "expansion": "none",
        }),
    );
    let result = split(
        "column",
        json!("Table!axles"),
        json!("RawMessages!result"),
        60.0,
    );
    json!({
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "linkedGlobalVariables": [],
        "playbackConfig": { "speed": 1 },
        "layout": split("row", stack(&plots), result, 62.0),
    })
}

/// A Plot panel drawing `series` against their array index.
fn plot(title: &str, series: Vec<Value>) -> Value {
    json!({
        "foxglovePanelTitle": title,
        "paths": series,
        "xAxisVal": "index",
        "showXAxisLabels": true,
        "showYAxisLabels": true,
        "showLegend": true,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": false,
        "isSynced": false,
        "sidebarDimension": 240,
    })
}

/// One plotted series: every element of the array `field` of the message on `topic` (the
/// `[:]` slice, which the panel's index axis draws against the element's index).
fn series(topic: &str, field: &str, label: &str) -> Value {
    json!({
        "value": format!("{}[:]", message_path(topic, field)),
        "enabled": true,
        "timestampMethod": "receiveTime",
        "label": label,
    })
}

/// A message path `topic.field`; the topic is quoted when it holds characters that the
/// path syntax would read otherwise (a point named `m1.a`).
pub fn message_path(topic: &str, field: &str) -> String {
    let plain = topic
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '/' || c == '_');
    if plain {
        format!("{topic}.{field}")
    } else {
        format!("\"{topic}\".{field}")
    }
}

/// Panels stacked top to bottom in equal heights (a balanced mosaic of column splits).
fn stack(panels: &[String]) -> Value {
    match panels {
        [] => Value::Null,
        [one] => json!(one),
        _ => {
            let half = panels.len() / 2;
            let share = 100.0 * half as f64 / panels.len() as f64;
            split(
                "column",
                stack(&panels[..half]),
                stack(&panels[half..]),
                share,
            )
        }
    }
}

fn split(direction: &str, first: Value, second: Value, percent: f64) -> Value {
    json!({
        "direction": direction,
        "first": first,
        "second": second,
        "splitPercentage": percent,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every panel id the mosaic names, in order.
    fn leaves(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::String(s) => out.push(s.clone()),
            Value::Object(o) => {
                leaves(&o["first"], out);
                leaves(&o["second"], out);
            }
            other => panic!("not a mosaic node: {other}"),
        }
    }

    #[test]
    fn the_mosaic_shows_every_configured_panel_once() {
        for n in [1, 2, 3, 9] {
            let names: Vec<String> = (1..=n).map(|i| format!("m{i}")).collect();
            let points: Vec<&str> = names.iter().map(String::as_str).collect();
            let l = layout(&points);
            let mut shown = Vec::new();
            leaves(&l["layout"], &mut shown);
            let mut configured: Vec<String> = l["configById"]
                .as_object()
                .unwrap()
                .keys()
                .cloned()
                .collect();
            assert_eq!(shown.len(), n + 3, "{n} points");
            shown.sort();
            configured.sort();
            assert_eq!(shown, configured);
            let residuals = l["configById"]["Plot!residual"]["paths"]
                .as_array()
                .unwrap();
            assert_eq!(residuals.len(), 2 * n);
        }
    }

    #[test]
    fn a_topic_the_path_syntax_would_misread_is_quoted() {
        assert_eq!(
            message_path("/fit/m1/left", "fitted"),
            "/fit/m1/left.fitted"
        );
        assert_eq!(
            message_path("/fit/m1.a/left", "fitted"),
            "\"/fit/m1.a/left\".fitted"
        );
        assert_eq!(
            message_path("/fit/m-1/left", "fitted"),
            "\"/fit/m-1/left\".fitted"
        );
    }
}
