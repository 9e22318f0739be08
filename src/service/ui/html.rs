//! HTML text: escaping every value that comes from outside (train and station ids,
//! points, flags), number and time formatting, and the page frame with its navigation.

use std::fmt::Write;

/// The figures' escaping serves the pages too (the same five entities).
pub use crate::io::plot::figure::escape;

/// A time in ns since the Unix epoch as UTC, to the second (RFC 3339).
pub fn time(ns: u64) -> String {
    let t = time::OffsetDateTime::from_unix_timestamp_nanos(ns as i128)
        .ok()
        .and_then(|t| t.replace_nanosecond(0).ok());
    t.and_then(|t| {
        t.format(&time::format_description::well_known::Rfc3339)
            .ok()
    })
    .unwrap_or_else(|| format!("{ns} ns"))
}

/// `v` with `digits` decimals, or an en dash when absent or not finite.
pub fn num(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "–".into(),
    }
}

/// Which page of the navigation is open.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Nav {
    Station,
    Passes,
    Alarms,
}

/// A whole page: the station's name in the title, the navigation, `body`; `refresh`
/// tells the script what to keep up to date (`data-refresh` on the body).
pub fn page(station: &str, title: &str, nav: Nav, refresh: &str, body: &str) -> String {
    let mut out = String::with_capacity(body.len() + 1024);
    let link = |n: Nav, href: &str, text: &str| {
        let current = if n == nav {
            " aria-current=\"page\""
        } else {
            ""
        };
        format!("<a href=\"{href}\"{current}>{text}</a>")
    };
    let _ = writeln!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n\
         <title>{title} · {station}</title>\n\
         <link rel=\"stylesheet\" href=\"/ui/assets/style.css\">\n\
         <script src=\"/ui/assets/app.js\" defer></script>\n</head>\n\
         <body data-refresh=\"{refresh}\">\n<header><span class=\"brand\">railwim</span> \
         <span class=\"station\">{station}</span>\n<nav>{} {} {}</nav></header>\n<main>\n{body}\n</main>\n</body>\n</html>",
        link(Nav::Station, "/ui", "Station"),
        link(Nav::Passes, "/ui/passes", "Passes"),
        link(Nav::Alarms, "/ui/alarms", "Alarms"),
        title = escape(title),
        station = escape(station),
        refresh = escape(refresh),
    );
    out
}

/// A table: `head` cells as given (already HTML), each row's cells as given.
pub fn table(class: &str, head: &[&str], rows: &[Vec<String>]) -> String {
    let mut out = format!("<table class=\"{class}\"><thead><tr>");
    for h in head {
        let _ = write!(out, "<th>{h}</th>");
    }
    out.push_str("</tr></thead><tbody>");
    for r in rows {
        out.push_str("<tr>");
        for c in r {
            let _ = write!(out, "<td>{c}</td>");
        }
        out.push_str("</tr>");
    }
    out.push_str("</tbody></table>");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markup_in_a_value_comes_out_as_text() {
        assert_eq!(
            escape("<script>alert('x')</script> & \"y\""),
            "&lt;script&gt;alert(&#39;x&#39;)&lt;/script&gt; &amp; &quot;y&quot;"
        );
        let p = page("<b>st</b>", "t", Nav::Station, "status", "");
        assert!(p.contains("&lt;b&gt;st&lt;/b&gt;") && !p.contains("<b>st"));
    }

    #[test]
    fn times_are_utc_to_the_second() {
        assert_eq!(time(1_700_000_000_123_456_789), "2023-11-14T22:13:20Z");
    }
}
