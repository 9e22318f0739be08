//! The station's HTTP interface (axum, JSON): health and status, passes and their
//! recordings, alarms, Prometheus metrics, and the OpenAPI 3.1 document that describes
//! it all at `/openapi.json` (its schemas generated from the same types the handlers
//! serialise).
//!
//! Bad query parameters get a 400 naming the parameter; unknown ids a 404; both with a
//! JSON body `{"error": "..."}`.

use std::sync::Arc;

use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use schemars::JsonSchema;
use serde::Serialize;
use serde_json::{json, Value};

use super::params::{listing, Listing};
use super::shared::Shared;
use crate::io::store::PassSummary;
use crate::station::result::{AlarmMessage, PassResult, StatusMessage};

/// An error answer.
#[derive(Debug, Serialize, JsonSchema)]
pub struct ApiError {
    #[serde(skip)]
    status: StatusCode,
    /// What was wrong.
    pub error: String,
}

impl ApiError {
    fn bad(msg: impl Into<String>) -> ApiError {
        ApiError {
            status: StatusCode::BAD_REQUEST,
            error: msg.into(),
        }
    }
    fn not_found(msg: impl Into<String>) -> ApiError {
        ApiError {
            status: StatusCode::NOT_FOUND,
            error: msg.into(),
        }
    }
    fn internal(msg: impl std::fmt::Display) -> ApiError {
        ApiError {
            status: StatusCode::INTERNAL_SERVER_ERROR,
            error: msg.to_string(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.status, Json(json!({ "error": self.error }))).into_response()
    }
}

/// `GET /health`: 200 with `ok`, or 503 with `degraded` and the problems, when the
/// store, the recordings or the publication fail or results wait for the store.
#[derive(Debug, Serialize, JsonSchema)]
pub struct Health {
    /// `ok` or `degraded`.
    pub status: String,
    pub station: String,
    pub uptime_s: f64,
    /// What is wrong, in words (empty when `ok`).
    pub problems: Vec<String>,
}

/// The handlers' view of the station.
type Station = State<Arc<Shared>>;

/// The station's routes.
pub fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/health", get(health))
        .route("/status", get(status))
        .route("/passes", get(passes))
        .route("/passes/{id}", get(pass))
        .route("/passes/{id}/recording", get(recording))
        .route("/passes/{id}/plot.svg", get(plot))
        .route("/passes/{id}/wheel-forces", get(wheel_forces))
        .route("/alarms", get(alarms))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .route("/foxglove-layout.json", get(foxglove_layout))
        .merge(super::ui::routes())
        .fallback(|| async { ApiError::not_found("no such resource") })
        .with_state(shared)
}

/// `GET /foxglove-layout.json`: the layout that opens this station's recordings in Foxglove.
async fn foxglove_layout(State(s): Station) -> Json<Value> {
    Json(super::schemas::foxglove_layout(&s.config.layout))
}

async fn health(State(s): Station) -> (StatusCode, Json<Health>) {
    let problems = s.outputs().problems();
    let (code, status) = if problems.is_empty() {
        (StatusCode::OK, "ok")
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "degraded")
    };
    let health = Health {
        status: status.into(),
        station: s.config.station.id.clone(),
        uptime_s: s.started.elapsed().as_secs_f64(),
        problems,
    };
    (code, Json(health))
}

async fn status(State(s): Station) -> Json<StatusMessage> {
    Json(s.status().await)
}

async fn passes(
    State(s): Station,
    Query(q): Query<Vec<(String, String)>>,
) -> Result<Json<Vec<PassSummary>>, ApiError> {
    let Listing {
        since,
        until,
        limit,
    } = listing(&q, &["since", "until", "limit"], 100).map_err(ApiError::bad)?;
    s.with_store(move |st| st.passes(since, until, limit))
        .await
        .map(Json)
        .map_err(ApiError::internal)
}

fn check_id(id: &str) -> Result<(), ApiError> {
    if id.is_empty()
        || !id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(ApiError::bad(format!(
            "pass id {id:?} is not letters, digits, '-' or '_'"
        )));
    }
    Ok(())
}

/// A route that takes no query parameters refuses one, as `/passes` refuses those it
/// does not know (a misspelt option must not pass for one taken).
fn no_query(q: &[(String, String)]) -> Result<(), ApiError> {
    match q.first() {
        Some((key, _)) => Err(ApiError::bad(format!(
            "query parameter {key:?} is unknown: this route takes none"
        ))),
        None => Ok(()),
    }
}

async fn pass(
    State(s): Station,
    Path(id): Path<String>,
    Query(q): Query<Vec<(String, String)>>,
) -> Result<Json<PassResult>, ApiError> {
    no_query(&q)?;
    check_id(&id)?;
    let key = id.clone();
    match s.with_store(move |st| st.pass(&key)).await {
        Ok(Some(r)) => Ok(Json(r)),
        Ok(None) => Err(ApiError::not_found(format!("no pass {id}"))),
        Err(e) => Err(ApiError::internal(e)),
    }
}

async fn recording(
    State(s): Station,
    Path(id): Path<String>,
    Query(q): Query<Vec<(String, String)>>,
) -> Result<Response, ApiError> {
    no_query(&q)?;
    check_id(&id)?;
    let key = id.clone();
    let r = match s.with_store(move |st| st.pass::<PassResult>(&key)).await {
        Ok(Some(r)) => r,
        Ok(None) => return Err(ApiError::not_found(format!("no pass {id}"))),
        Err(e) => return Err(ApiError::internal(e)),
    };
    let Some(file) = r.recording else {
        return Err(ApiError::not_found(format!(
            "pass {id} has no recording (it expired or could not be written)"
        )));
    };
    match tokio::fs::read(s.recordings.join(&file)).await {
        Ok(bytes) => Ok((
            [
                (header::CONTENT_TYPE, "application/x-mcap".to_string()),
                (
                    header::CONTENT_DISPOSITION,
                    format!("attachment; filename=\"{file}\""),
                ),
            ],
            bytes,
        )
            .into_response()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ApiError::not_found(format!(
            "pass {id}: recording {file} is not written yet or was deleted"
        ))),
        Err(e) => Err(ApiError::internal(e)),
    }
}

/// `GET /passes/{id}/wheel-forces`: every wheel's force history over the points, as
/// stored with the result at a wheel-condition site.
async fn wheel_forces(
    State(s): Station,
    Path(id): Path<String>,
    Query(q): Query<Vec<(String, String)>>,
) -> Result<Response, ApiError> {
    no_query(&q)?;
    check_id(&id)?;
    let key = id.clone();
    match s.with_store(move |st| st.wheel_forces(&key)).await {
        Ok(Some(json)) => Ok((
            [(header::CONTENT_TYPE, "application/json".to_string())],
            json,
        )
            .into_response()),
        Ok(None) => Err(ApiError::not_found(format!(
            "pass {id} has no wheel forces (no such pass, not a wheel-condition site, a fit that failed, or expired with its recording)"
        ))),
        Err(e) => Err(ApiError::internal(e)),
    }
}

/// `GET /passes/{id}/plot.svg`: the pass drawn when it was weighed (the train diagram and
/// every channel against its fit), kept beside its recording and expired with it.
async fn plot(
    State(s): Station,
    Path(id): Path<String>,
    Query(q): Query<Vec<(String, String)>>,
) -> Result<Response, ApiError> {
    no_query(&q)?;
    check_id(&id)?;
    let file = crate::station::result::plot_file(&id);
    match tokio::fs::read(s.recordings.join(&file)).await {
        Ok(bytes) => {
            let mut r = bytes.into_response();
            let h = r.headers_mut();
            h.insert(
                header::CONTENT_TYPE,
                header::HeaderValue::from_static("image/svg+xml"),
            );
            super::ui::secure(h);
            Ok(r)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ApiError::not_found(format!(
            "pass {id} has no plot (not weighed, not drawn yet, or expired)"
        ))),
        Err(e) => Err(ApiError::internal(e)),
    }
}

async fn alarms(
    State(s): Station,
    Query(q): Query<Vec<(String, String)>>,
) -> Result<Json<Vec<AlarmMessage>>, ApiError> {
    let Listing { since, limit, .. } =
        listing(&q, &["since", "limit"], 100).map_err(ApiError::bad)?;
    let station = s.config.station.id.clone();
    let stored = s
        .with_store(move |st| st.alarms(since, limit))
        .await
        .map_err(ApiError::internal)?;
    Ok(Json(
        stored
            .into_iter()
            .map(|a| AlarmMessage {
                station: station.clone(),
                pass_id: a.pass_id,
                train_id: a.train_id,
                time_ns: a.time_ns,
                alarm: a.alarm,
            })
            .collect(),
    ))
}

async fn metrics(State(s): Station) -> Response {
    s.metrics
        .set("railwim_uptime_seconds", s.started.elapsed().as_secs_f64());
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        s.metrics.render(),
    )
        .into_response()
}

async fn openapi() -> Json<serde_json::Value> {
    Json(openapi_document())
}

/// The OpenAPI 3.1 document of the HTTP interface.
pub fn openapi_document() -> serde_json::Value {
    let mut settings = schemars::generate::SchemaSettings::draft2020_12();
    settings.definitions_path = "#/components/schemas/".into();
    settings.meta_schema = None;
    let mut gen = settings.into_generator();
    let pass_result = gen.subschema_for::<PassResult>();
    let summaries = gen.subschema_for::<Vec<PassSummary>>();
    let alarms = gen.subschema_for::<Vec<AlarmMessage>>();
    let status = gen.subschema_for::<StatusMessage>();
    let health = gen.subschema_for::<Health>();
    let forces = gen.subschema_for::<Vec<crate::estimate::wheel_force::WheelForceEstimate>>();
    let error = gen.subschema_for::<ApiError>();
    let schemas = gen.take_definitions(true);
    let json_body = |schema: &schemars::Schema, what: &str| json!({ "description": what, "content": { "application/json": { "schema": schema } } });
    let bad = json_body(&error, "A query parameter is unknown, repeated or invalid.");
    let missing = json_body(&error, "No such pass.");
    let time_param = |name: &str, what: &str| {
        json!({
            "name": name, "in": "query", "required": false,
            "description": format!("{what}: ns since the Unix epoch, or an RFC 3339 time."),
            "schema": { "type": "string" }
        })
    };
    let limit = json!({
        "name": "limit", "in": "query", "required": false,
        "description": "At most this many, newest first (1 to 1000, default 100).",
        "schema": { "type": "integer", "minimum": 1, "maximum": 1000 }
    });
    let id = json!({
        "name": "id", "in": "path", "required": true,
        "description": "Pass id, `<station>-<n>`.", "schema": { "type": "string" }
    });
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "railwim station",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "A railway weigh-in-motion station: its status, the weighed passes, their raw recordings, alarms and metrics."
        },
        "paths": {
            "/health": { "get": { "summary": "Health: whether the station stores, records and publishes.", "responses": {
                "200": json_body(&health, "The station works."),
                "503": json_body(&health, "Degraded: an output fails, or results wait for the store.") } } },
            "/status": { "get": { "summary": "Uptime, Zenoh session, channels, basis bank, counts.", "responses": {
                "200": json_body(&status, "The station status.") } } },
            "/passes": { "get": {
                "summary": "Passes by the first axle's detector time, newest first.",
                "parameters": [time_param("since", "From this time on"), time_param("until", "Before this time"), limit],
                "responses": { "200": json_body(&summaries, "Pass summaries."), "400": bad } } },
            "/passes/{id}": { "get": {
                "summary": "The full result of one pass, as published on wim/<station>/pass.",
                "parameters": [id],
                "responses": { "200": json_body(&pass_result, "The pass."), "400": bad, "404": missing } } },
            "/passes/{id}/recording": { "get": {
                "summary": "The pass recording (MCAP, railwim.pass/1 with the /result topic).",
                "parameters": [id],
                "responses": {
                    "200": { "description": "The MCAP file.", "content": { "application/x-mcap": { "schema": { "type": "string", "contentMediaType": "application/x-mcap" } } } },
                    "400": bad, "404": json_body(&error, "No such pass, or its recording expired.") } } },
            "/passes/{id}/plot.svg": { "get": {
                "summary": "The pass drawn when it was weighed: the train diagram and every channel's strain against the fitted model (SVG).",
                "parameters": [id],
                "responses": {
                    "200": { "description": "The SVG.", "content": { "image/svg+xml": { "schema": { "type": "string" } } } },
                    "400": bad, "404": json_body(&error, "No such pass, or it has no plot (not weighed, or expired).") } } },
            "/passes/{id}/wheel-forces": { "get": {
                "summary": "Every wheel's force history over the points, at a wheel-condition site (the pass result carries each wheel's indicators).",
                "parameters": [id],
                "responses": { "200": json_body(&forces, "Each wheel's force history."), "400": bad,
                    "404": json_body(&error, "No such pass, or no wheel forces (not a wheel-condition site, a fit that failed, or expired with the recording).") } } },
            "/alarms": { "get": {
                "summary": "Alarms, newest first.",
                "parameters": [time_param("since", "From this time on"), limit],
                "responses": { "200": json_body(&alarms, "Alarms."), "400": bad } } },
            "/metrics": { "get": { "summary": "Prometheus metrics (text format 0.0.4).", "responses": {
                "200": { "description": "Counters, gauges and histograms.", "content": { "text/plain": { "schema": { "type": "string" } } } } } } },
            "/foxglove-layout.json": { "get": { "summary": "The Foxglove layout for this station's pass recordings: every channel's strain against the fit, the residuals, the axles and the result.", "responses": {
                "200": { "description": "A Foxglove layout (import it from Foxglove's layout menu).", "content": { "application/json": { "schema": { "type": "object" } } } } } } },
            "/openapi.json": { "get": { "summary": "This document.", "responses": {
                "200": { "description": "OpenAPI 3.1.", "content": { "application/json": { "schema": { "type": "object" } } } } } } }
        },
        "components": { "schemas": schemas }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_openapi_document_lists_every_route_and_resolves_its_schemas() {
        let doc = openapi_document();
        for path in [
            "/health",
            "/status",
            "/passes",
            "/passes/{id}",
            "/passes/{id}/recording",
            "/passes/{id}/plot.svg",
            "/passes/{id}/wheel-forces",
            "/alarms",
            "/metrics",
            "/openapi.json",
            "/foxglove-layout.json",
        ] {
            assert!(doc["paths"][path]["get"].is_object(), "{path}");
        }
        let text = doc.to_string();
        let schemas = doc["components"]["schemas"].as_object().unwrap();
        for r in text.split("\"#/components/schemas/").skip(1) {
            let name = &r[..r.find('"').unwrap()];
            assert!(schemas.contains_key(name), "unresolved {name}");
        }
        assert!(schemas.contains_key("PassResult"));
    }
}
