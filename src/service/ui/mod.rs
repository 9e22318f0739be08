//! The operator's web view, served beside the JSON interface on the same listener:
//! the station (`/ui`), the recent passes (`/ui/passes`), one pass (`/ui/passes/{id}`:
//! its train diagram, loads, vehicles, flags and alarms in words) and the alarms
//! (`/ui/alarms`). Pages are rendered on the server from the same status, store and
//! metrics the JSON routes read, so they work without the script; a little script keeps
//! them up to date by short polling of those routes. Every value from outside is escaped,
//! the assets are embedded in the binary, and every answer carries a
//! Content-Security-Policy that allows the station's own script and style only.

pub mod html;
mod pages;

use std::sync::Arc;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::Router;

use super::params::{listing, Listing};
use super::shared::Shared;
use crate::station::alarms::Alarm;
use crate::station::result::PassResult;

/// What the pages may load: their own script, style and images, and the JSON routes for
/// the script; nothing inline, nothing from elsewhere, no framing.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; \
     style-src 'self'; img-src 'self'; connect-src 'self'; base-uri 'none'; \
     form-action 'self'; frame-ancestors 'none'";

const STYLE: &str = include_str!("assets/style.css");
const SCRIPT: &str = include_str!("assets/app.js");

type Station = State<Arc<Shared>>;

/// The UI's routes, for [`super::http::router`] to merge.
pub fn routes() -> Router<Arc<Shared>> {
    Router::new()
        .route("/", get(|| async { Redirect::to("/ui") }))
        .route("/ui", get(station))
        .route("/ui/passes", get(passes))
        .route("/ui/passes/{id}", get(pass))
        .route("/ui/alarms", get(alarms))
        .route(
            "/ui/assets/style.css",
            get(|| async { asset("text/css", STYLE) }),
        )
        .route(
            "/ui/assets/app.js",
            get(|| async { asset("text/javascript", SCRIPT) }),
        )
}

/// An HTML answer with the security headers.
fn html(status: StatusCode, body: String) -> Response {
    let mut r = (status, body).into_response();
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/html; charset=utf-8"),
    );
    secure(h);
    r
}

/// The security headers of every UI answer and of the pass plots.
pub(super) fn secure(h: &mut axum::http::HeaderMap) {
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
}

fn asset(kind: &'static str, text: &'static str) -> Response {
    let mut r = text.into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(kind));
    h.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("max-age=300"),
    );
    secure(h);
    r
}

fn failure(s: &Shared, status: StatusCode, what: String) -> Response {
    html(status, pages::not_found(&s.config.station.id, &what))
}

async fn station(State(s): Station) -> Response {
    let status = s.status().await;
    html(
        StatusCode::OK,
        pages::station(&status, &s.metrics.counters()),
    )
}

async fn passes(State(s): Station, Query(q): Query<Vec<(String, String)>>) -> Response {
    // The form sends every field; an empty one is no filter.
    let alarms_only = q.iter().any(|(k, v)| k == "alarms" && v == "1");
    let q: Vec<(String, String)> = q
        .into_iter()
        .filter(|(k, v)| k != "alarms" && !v.is_empty())
        .collect();
    let form = pages::passes_filter(&q, alarms_only);
    let Listing {
        since,
        until,
        limit,
    } = match listing(&q, &["since", "until", "limit"], 100) {
        Ok(l) => l,
        Err(e) => return failure(&s, StatusCode::BAD_REQUEST, e),
    };
    match s.with_store(move |st| st.passes(since, until, limit)).await {
        Ok(mut list) => {
            if alarms_only {
                list.retain(|p| p.alarm_count > 0);
            }
            html(
                StatusCode::OK,
                pages::passes(&s.config.station.id, &list, &form),
            )
        }
        Err(e) => failure(&s, StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn pass(State(s): Station, Path(id): Path<String>) -> Response {
    let key = id.clone();
    let found = s.with_store(move |st| st.pass::<PassResult>(&key)).await;
    match found {
        Ok(Some(r)) => html(
            StatusCode::OK,
            pages::pass(&r, s.config.alarms.axle_limit()),
        ),
        Ok(None) => failure(&s, StatusCode::NOT_FOUND, format!("There is no pass {id}.")),
        Err(e) => failure(&s, StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn alarms(State(s): Station, Query(q): Query<Vec<(String, String)>>) -> Response {
    let Listing { since, limit, .. } = match listing(&q, &["since", "limit"], 100) {
        Ok(l) => l,
        Err(e) => return failure(&s, StatusCode::BAD_REQUEST, e),
    };
    match s
        .with_store(move |st| st.alarms::<Alarm>(since, limit))
        .await
    {
        Ok(list) => html(StatusCode::OK, pages::alarms(&s.config.station.id, &list)),
        Err(e) => failure(&s, StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}
