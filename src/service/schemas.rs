//! The JSON Schemas of every payload the station takes and gives (Zenoh and HTTP) and of
//! the messages of a pass recording (MCAP), generated from the types that serialise them,
//! so that `docs/schemas/` (written by `railwim schemas`) cannot drift from the code; a
//! test checks the committed copies.

use schemars::JsonSchema;
use serde_json::Value;

use super::bus::{StrainBatchIn, TrainIn};
pub use crate::io::recording::schema_file_text as file_text;
use crate::io::recording::MessageSchema;
use crate::io::store::PassSummary;
use crate::layout::LayoutSection;
use crate::station::result::{AlarmMessage, PassResult, StatusMessage};

fn schema<T: JsonSchema>() -> Value {
    serde_json::to_value(schemars::schema_for!(T)).expect("a schema serialises")
}

/// `(file name, schema)` of every payload, in the order `docs/interfaces.md` lists them,
/// then the OpenAPI document of the HTTP interface, then the message schemas a pass
/// recording embeds (`docs/formats.md`; the file text is the embedded text byte for byte).
pub fn all() -> Vec<(&'static str, Value)> {
    let mut all = vec![
        ("strain-batch.schema.json", schema::<StrainBatchIn>()),
        ("train.schema.json", schema::<TrainIn>()),
        ("pass-result.schema.json", schema::<PassResult>()),
        ("alarm.schema.json", schema::<AlarmMessage>()),
        ("status.schema.json", schema::<StatusMessage>()),
        ("pass-summary.schema.json", schema::<PassSummary>()),
        ("openapi.json", super::http::openapi_document()),
    ];
    all.extend(MessageSchema::ALL.map(|s| (s.file_name(), s.schema())));
    // The `/wheel_forces` message of a wheel-condition site's recordings (and the body of
    // `GET /passes/{id}/wheel-forces`).
    all.push((
        "recording-wheel-forces.schema.json",
        schema::<Vec<crate::estimate::wheel_force::WheelForceEstimate>>(),
    ));
    all
}

/// The Foxglove layout for the recordings of a station laid out as `layout`.
pub fn foxglove_layout(layout: &LayoutSection) -> Value {
    let points: Vec<&str> = layout.points.iter().map(|p| p.id.as_str()).collect();
    crate::io::recording::foxglove::layout(&points)
}

/// The Foxglove layout for the embedded default station: the copy committed as
/// `docs/foxglove/pass-layout.json`.
pub fn default_foxglove_layout() -> Value {
    let config = super::config::StationConfig::from_layers(&[], std::iter::empty())
        .expect("the embedded configuration is valid");
    foxglove_layout(&config.layout)
}
