//! The pages, rendered from the station's status, its store and its metrics: every
//! value from outside goes through [`escape`].

use std::collections::BTreeSet;
use std::fmt::Write;

use super::html::{escape, num, page, table, time, Nav};
use crate::estimate::AxleSource;
use crate::io::plot::pass::train_diagram;
use crate::io::store::{PassSummary, StoredAlarm};
use crate::pass::{Direction, Side};
use crate::station::alarms::Alarm;
use crate::station::result::{PassResult, StatusMessage};
use crate::station::wheels::WheelConditionReport;

/// The station page: identity, Zenoh, the basis bank, the channels and the counters.
pub fn station(status: &StatusMessage, counters: &[(String, u64)]) -> String {
    let mut body = String::new();
    let _ = writeln!(
        body,
        "<h1>Station {}</h1>\n<dl class=\"facts\">\
         <dt>Version</dt><dd>{}</dd>\
         <dt>Up</dt><dd data-status=\"uptime\">{}</dd>\
         <dt>Station clock</dt><dd data-status=\"time\">{}</dd>\
         <dt>Passes</dt><dd data-status=\"passes\">{}</dd>\
         <dt>Alarms</dt><dd data-status=\"alarms\">{}</dd>\
         <dt>Open passes</dt><dd data-status=\"open\">{}</dd>\
         <dt>Demo traffic</dt><dd>{}</dd></dl>",
        escape(&status.station),
        escape(&status.version),
        uptime(status.uptime_s),
        time(status.time_ns),
        status.passes_total,
        status.alarms_total,
        status.open_passes,
        if status.demo { "on" } else { "off" },
    );
    let z = &status.zenoh;
    let list = |v: &[String]| {
        if v.is_empty() {
            "none".to_string()
        } else {
            v.iter().map(|s| escape(s)).collect::<Vec<_>>().join(", ")
        }
    };
    let _ = writeln!(
        body,
        "<h2>Zenoh</h2>\n<dl class=\"facts\"><dt>Session</dt><dd>{} ({})</dd>\
         <dt>Listening</dt><dd>{}</dd><dt>Connecting to</dt><dd>{}</dd>\
         <dt>Peers</dt><dd data-status=\"peers\">{}</dd>\
         <dt>Routers</dt><dd data-status=\"routers\">{}</dd></dl>",
        escape(&z.zid),
        escape(&z.mode),
        list(&z.listen),
        list(&z.connect),
        list(&z.peers),
        list(&z.routers),
    );
    let b = &status.basis;
    let _ = writeln!(
        body,
        "<h2>Basis bank</h2>\n<p>{} speeds from {:.1} to {:.1} m/s × {} points, hash \
         <code>{}</code>, from {}.</p>",
        b.speeds,
        b.speed_min_mps,
        b.speed_max_mps,
        b.points,
        escape(&b.hash),
        escape(&b.source),
    );
    let rows: Vec<Vec<String>> = status
        .channels
        .iter()
        .map(|c| {
            vec![
                format!(
                    "<span title=\"{}\">{} {}</span>",
                    escape(&c.key),
                    escape(&c.point),
                    c.side
                ),
                format!(
                    "<span class=\"health {h}\" data-channel=\"{k}\">{h}</span>",
                    h = escape(&c.health),
                    k = escape(&c.key)
                ),
                c.last_sample_ns.map(time).unwrap_or_else(|| "–".into()),
                format!("{:.0}", c.rate_hz),
                c.samples_total.to_string(),
            ]
        })
        .collect();
    body.push_str("<h2>Channels</h2>\n");
    body.push_str(&table(
        "channels",
        &["Channel", "Health", "Last sample", "Rate (Hz)", "Samples"],
        &rows,
    ));
    let rows: Vec<Vec<String>> = counters
        .iter()
        .map(|(n, v)| vec![format!("<code>{}</code>", escape(n)), v.to_string()])
        .collect();
    body.push_str("\n<h2>Counters</h2>\n");
    body.push_str(&table("counters", &["Counter", "Value"], &rows));
    page(&status.station, "Station", Nav::Station, "status", &body)
}

/// A pass's direction of travel, "–" without an axle message.
fn direction(d: Option<Direction>) -> &'static str {
    d.map_or("–", Direction::as_str)
}

fn uptime(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!(
        "{}d {:02}:{:02}:{:02}",
        s / 86400,
        s / 3600 % 24,
        s / 60 % 60,
        s % 60
    )
}

/// The passes page: the recent passes, newest first, filtered as `filter` says.
pub fn passes(station: &str, passes: &[PassSummary], filter: &str) -> String {
    let rows: Vec<Vec<String>> = passes
        .iter()
        .map(|p| {
            let id = escape(&p.pass_id);
            vec![
                format!("<a href=\"/ui/passes/{id}\">{id}</a>"),
                time(p.time_ns),
                escape(p.train_id.as_deref().unwrap_or("–")),
                direction(p.direction).into(),
                num(p.speed_mps.map(|v| v * 3.6), 1),
                p.axle_count.map(|n| n.to_string()).unwrap_or("–".into()),
                num(p.train_mass_t, 1),
                format!(
                    "<span class=\"status {s}\">{s}</span>",
                    s = escape(&p.status)
                ),
                if p.alarm_count > 0 {
                    format!("<span class=\"alarm-count\">{}</span>", p.alarm_count)
                } else {
                    "0".into()
                },
            ]
        })
        .collect();
    let newest = passes
        .first()
        .map(|p| escape(&p.pass_id))
        .unwrap_or_default();
    let body = format!(
        "<h1>Passes</h1>\n{filter}\n<div id=\"passes\" data-newest=\"{newest}\">{}</div>\n{}",
        table(
            "passes",
            &[
                "Pass",
                "Time (UTC)",
                "Train",
                "Direction",
                "Speed (km/h)",
                "Axles",
                "Gross (t)",
                "Status",
                "Alarms"
            ],
            &rows
        ),
        if passes.is_empty() {
            "<p class=\"empty\">No pass yet.</p>"
        } else {
            ""
        }
    );
    page(station, "Passes", Nav::Passes, "passes", &body)
}

/// The passes page's filter form, holding the query it was sent with.
pub fn passes_filter(q: &[(String, String)], alarms_only: bool) -> String {
    let value = |name: &str| {
        q.iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| escape(v))
            .unwrap_or_default()
    };
    format!(
        "<form class=\"filter\" method=\"get\" action=\"/ui/passes\">\
         <label>From (RFC 3339, UTC)<input name=\"since\" value=\"{}\" \
         placeholder=\"2026-12-18T00:00:00Z\"></label>\
         <label>Before<input name=\"until\" value=\"{}\"></label>\
         <label>At most<input name=\"limit\" value=\"{}\" size=\"5\"></label>\
         <label>With alarms only<input type=\"checkbox\" name=\"alarms\" value=\"1\"{}></label>\
         <button type=\"submit\">Show</button></form>",
        value("since"),
        value("until"),
        value("limit"),
        if alarms_only { " checked" } else { "" }
    )
}

/// The alarms page: the alarms, newest first, each linking to its pass.
pub fn alarms(station: &str, alarms: &[StoredAlarm<Alarm>]) -> String {
    let rows: Vec<Vec<String>> = alarms
        .iter()
        .map(|a| {
            let id = escape(&a.pass_id);
            vec![
                time(a.time_ns),
                format!("<a href=\"/ui/passes/{id}\">{id}</a>"),
                escape(a.train_id.as_deref().unwrap_or("–")),
                format!(
                    "<span class=\"alarm {}\">{}</span>",
                    a.alarm.kind(),
                    escape(&a.alarm.to_string())
                ),
            ]
        })
        .collect();
    let newest = alarms
        .first()
        .map(|a| escape(&a.pass_id))
        .unwrap_or_default();
    let body = format!(
        "<h1>Alarms</h1>\n<div id=\"alarms\" data-newest=\"{newest}\">{}</div>\n{}",
        table("alarms", &["Time (UTC)", "Pass", "Train", "Alarm"], &rows),
        if alarms.is_empty() {
            "<p class=\"empty\">No alarm.</p>"
        } else {
            ""
        }
    );
    page(station, "Alarms", Nav::Alarms, "alarms", &body)
}

/// One pass: its facts, the train diagram, the vehicles, the flags and alarms in words.
pub fn pass(r: &PassResult, axle_limit_t: f64) -> String {
    let id = escape(&r.pass_id);
    let mut body = format!("<h1>Pass {id}</h1>\n");
    let est = r.estimate.as_ref();
    let _ = writeln!(
        body,
        "<dl class=\"facts\"><dt>Train</dt><dd>{}</dd><dt>Time (UTC)</dt><dd>{}</dd>\
         <dt>Direction</dt><dd data-fact=\"direction\">{}</dd>\
         <dt>Status</dt><dd><span class=\"status {s}\">{s}</span></dd>\
         <dt>Opened by</dt><dd>{}</dd><dt>Speed</dt><dd>{}</dd>\
         <dt>Acceleration</dt><dd data-fact=\"acceleration\">{}</dd><dt>Axles</dt><dd>{}</dd>\
         <dt>Axles from</dt><dd data-fact=\"axle-source\">{}</dd>\
         <dt>Gross</dt><dd>{}</dd><dt>Recording</dt><dd>{}</dd></dl>",
        escape(r.train_id.as_deref().unwrap_or("–")),
        time(r.first_axle_time_ns.unwrap_or(r.window_start_ns)),
        direction(r.direction),
        r.trigger.as_str(),
        est.map(|e| format!("{:.1} km/h ({:.2} m/s)", e.speed_mps * 3.6, e.speed_mps))
            .unwrap_or("–".into()),
        est.map(|e| format!("{:+.3} m/s²", e.acceleration_mps2))
            .unwrap_or("–".into()),
        est.map(|e| e.axle_count.to_string()).unwrap_or("–".into()),
        est.map(|e| match e.axle_source {
            AxleSource::Message => "the wheel detector's message",
            AxleSource::Strain => "the strain alone",
        })
        .unwrap_or("–"),
        est.map(|e| format!("{:.2} t", e.train_mass_t))
            .unwrap_or("–".into()),
        match &r.recording {
            Some(_) => format!(
                "<a href=\"/passes/{id}/recording\" download>MCAP</a> (opens in Foxglove \
                 with the <a href=\"/foxglove-layout.json\" download>station's layout</a>)"
            ),
            None => "none (expired or not written)".into(),
        },
        s = r.status.as_str(),
    );
    if let Some(reason) = &r.not_weighed {
        let _ = writeln!(
            body,
            "<p class=\"not-weighed\">Not weighed: {}</p>",
            escape(reason)
        );
    }
    let words: Vec<String> = r
        .alarms
        .iter()
        .map(|a| {
            format!(
                "<li class=\"alarm {}\">{}</li>",
                a.kind(),
                escape(&a.to_string())
            )
        })
        .chain(
            r.assembly_flags
                .iter()
                .map(|f| format!("<li class=\"flag\">{}</li>", escape(&f.to_string()))),
        )
        .chain(r.excluded_points.iter().map(|p| {
            format!(
                "<li class=\"flag\">point {} left out of the fit (a faulty channel)</li>",
                escape(p)
            )
        }))
        .collect();
    body.push_str("<h2>Alarms and flags</h2>\n");
    if words.is_empty() {
        body.push_str("<p class=\"empty\">None.</p>\n");
    } else {
        let _ = writeln!(body, "<ul class=\"alarms\">{}</ul>", words.join(""));
    }
    if let Some(e) = est {
        body.push_str("<h2>Wheel loads</h2>\n");
        let alarmed: BTreeSet<usize> = r.alarms.iter().filter_map(Alarm::axle).collect();
        body.push_str(&train_diagram(e, &alarmed, axle_limit_t).svg());
        let _ = writeln!(
            body,
            "<p><a href=\"/passes/{id}/plot.svg\">The pass drawn</a> (SVG, for reports): the \
             diagram and every channel's strain against the fitted model.</p>\n\
             <h2>Signals</h2>\n<img class=\"plot\" src=\"/passes/{id}/plot.svg\" \
             alt=\"Every channel's measured strain, the fitted model and the residual\">"
        );
        body.push_str(&axle_table(e));
        body.push_str(&vehicle_table(e));
        if let Some(wc) = &r.wheel_condition {
            body.push_str(&wheel_condition(wc, &r.alarms));
        }
        let f = &e.fit;
        let _ = writeln!(
            body,
            "<h2>Fit</h2>\n<p>Residual {:.3} µε RMS ({:.2} % of the signal), condition number \
             {:.1}, {} samples for {} unknowns; method {}, cut-off {}.</p>",
            f.residual_rms_ue,
            100.0 * f.relative_residual,
            f.condition_number,
            f.samples,
            f.unknowns,
            e.method,
            e.cutoff_hz
                .map(|c| format!("{c:.1} Hz"))
                .unwrap_or("none".into()),
        );
    }
    page(
        &r.station,
        &format!("Pass {}", r.pass_id),
        Nav::Passes,
        "",
        &body,
    )
}

fn axle_table(e: &crate::estimate::PassEstimate) -> String {
    let rows: Vec<Vec<String>> = e
        .axles
        .iter()
        .map(|a| {
            vec![
                a.axle.to_string(),
                a.vehicle.map(|v| v.to_string()).unwrap_or("–".into()),
                format!("{:.2}", a.distance_m),
                format!("{:.1} ± {:.1}", a.left_n / 1000.0, a.left_u_n / 1000.0),
                format!("{:.1} ± {:.1}", a.right_n / 1000.0, a.right_u_n / 1000.0),
                format!("{:.2}", a.axle_mass_t),
                format!("{:.1}", a.speed_mps * 3.6),
            ]
        })
        .collect();
    table(
        "axles",
        &[
            "Axle",
            "Vehicle",
            "From the first (m)",
            "Left (kN)",
            "Right (kN)",
            "Axle (t)",
            "Speed (km/h)",
        ],
        &rows,
    )
}

/// The wheels' condition at a wheel-condition site: what limits the pass's figures, then
/// each wheel's indicators, the wheels with an alarm marked.
fn wheel_condition(wc: &WheelConditionReport, alarms: &[Alarm]) -> String {
    let alarmed: BTreeSet<(usize, Side)> = alarms.iter().filter_map(Alarm::wheel).collect();
    let mut out = format!(
        "<h2>Wheel condition</h2>\n<p>Watched over {:.2} m of track.</p>\n",
        wc.zone_m
    );
    if !wc.flags.is_empty() {
        let items: Vec<String> = wc
            .flags
            .iter()
            .map(|f| format!("<li class=\"flag\">{}</li>", escape(&f.to_string())))
            .collect();
        let _ = writeln!(out, "<ul class=\"alarms\">{}</ul>", items.join(""));
    }
    let opt = |v: Option<String>| v.unwrap_or_else(|| "–".into());
    let rows: Vec<Vec<String>> = wc
        .wheels
        .iter()
        .map(|w| {
            let mark = if alarmed.contains(&(w.axle, w.side)) {
                "<span class=\"alarm\">alarm</span> "
            } else {
                ""
            };
            let flat = w.flat.map(|f| match f.beyond_map {
                true => format!("≥ {:.0}", f.length_mm),
                false => format!("{:.0} ± {:.0}", f.length_mm, f.length_u_mm),
            });
            let line = w
                .out_of_round
                .map(|o| format!("order {}, {:.2} kN", o.order, o.amplitude_n / 1e3));
            let flags: Vec<String> = w.flags.iter().map(|f| escape(&f.to_string())).collect();
            vec![
                format!("{mark}{}", w.axle),
                w.side.as_str().to_string(),
                opt(w.vehicle.map(|v| v.to_string())),
                format!("{:.1}", w.static_kn),
                format!("{:.1}", w.peak_kn),
                format!("{:.2}", w.dynamic_ratio),
                format!("{:.1}", w.dynamic_rms_kn),
                w.impacts.len().to_string(),
                opt(w.repeat_m.map(|r| format!("{r:.2}"))),
                opt(flat),
                opt(line),
                flags.join("; "),
            ]
        })
        .collect();
    out.push_str(&table(
        "wheels",
        &[
            "Axle",
            "Side",
            "Vehicle",
            "Static (kN)",
            "Peak (kN)",
            "Dynamic ratio",
            "Dynamic RMS (kN)",
            "Impacts",
            "Repeat (m)",
            "Flat (mm)",
            "Out of round",
            "Flags",
        ],
        &rows,
    ));
    out
}

fn vehicle_table(e: &crate::estimate::PassEstimate) -> String {
    if e.vehicles.is_empty() {
        return String::new();
    }
    let rows: Vec<Vec<String>> = e
        .vehicles
        .iter()
        .map(|v| {
            vec![
                v.vehicle.to_string(),
                v.class
                    .as_deref()
                    .map_or_else(|| "—".into(), |c| escape(c).to_string()),
                format!("{}–{}", v.first_axle, v.first_axle + v.axles - 1),
                format!("{:.2}", v.mass_t),
                format!("{:.1}", v.left_kn),
                format!("{:.1}", v.right_kn),
                v.bogie_loads_kn
                    .iter()
                    .map(|b| format!("{b:.1}"))
                    .collect::<Vec<_>>()
                    .join(" / "),
            ]
        })
        .collect();
    format!(
        "<h2>Vehicles</h2>\n{}",
        table(
            "vehicles",
            &[
                "Vehicle",
                "Class",
                "Axles",
                "Mass (t)",
                "Left (kN)",
                "Right (kN)",
                "Bogies (kN)"
            ],
            &rows
        )
    )
}

/// The answer for an unknown pass.
pub fn not_found(station: &str, what: &str) -> String {
    page(
        station,
        "Not found",
        Nav::Passes,
        "",
        &format!("<h1>Not found</h1>\n<p>{}</p>", escape(what)),
    )
}
