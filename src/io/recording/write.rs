//! Writing a pass recording: [`write_pass`] (atomically, to a file), [`write_pass_with_result`]
//! (a station recording, with `/result`) and [`write_pass_to`] (any seekable sink), with the
//! layout options ([`WriteOptions`]) and the checks that refuse what the format cannot carry.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use schemars::JsonSchema;
use serde::Serialize;

use super::payload::{
    pass_header, strain_batches, train_payload, truth_payload, ChannelFitPayload,
};
use super::schema::MessageSchema;
use super::{
    strain_topic, RecordingError, DEFAULT_BATCH_SAMPLES, MESSAGE_ENCODING, PASS_TOPIC,
    RESULT_SCHEMA_NAME, RESULT_TOPIC, SCHEMA_ENCODING, STRAIN_UNIT, TRAIN_TOPIC, TRUTH_TOPIC,
    WHEEL_FORCES_SCHEMA_NAME, WHEEL_FORCES_TOPIC,
};
use crate::pass::{PassRecording, StrainChannel};

/// The station's result of a pass as the `/result` topic holds it: its JSON, the JSON
/// Schema of its type, and when it was made (the message's log time); with the fit of
/// each channel for the `/fit/<point>/<side>` topics.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultMessage {
    json: Vec<u8>,
    schema: Vec<u8>,
    time_ns: u64,
    fits: Vec<ChannelFitPayload>,
    /// Every wheel's force history for `/wheel_forces`: its JSON and schema.
    wheel_forces: Option<(Vec<u8>, Vec<u8>)>,
}

impl ResultMessage {
    /// The result `r`, made at `time_ns` (ns since the Unix epoch).
    pub fn new<R: Serialize + JsonSchema>(r: &R, time_ns: u64) -> Result<Self, RecordingError> {
        Ok(ResultMessage {
            json: encode(RESULT_TOPIC, r)?,
            schema: serde_json::to_vec(&schemars::schema_for!(R)).map_err(|source| {
                RecordingError::Encode {
                    topic: RESULT_TOPIC.to_string(),
                    source,
                }
            })?,
            time_ns,
            fits: Vec::new(),
            wheel_forces: None,
        })
    }

    /// With every wheel's force history `forces`, one `/wheel_forces` message at the
    /// result's time.
    pub fn with_wheel_forces<F: Serialize + JsonSchema>(
        mut self,
        forces: &F,
    ) -> Result<Self, RecordingError> {
        let json = encode(WHEEL_FORCES_TOPIC, forces)?;
        let schema = serde_json::to_vec(&schemars::schema_for!(F)).map_err(|source| {
            RecordingError::Encode {
                topic: WHEEL_FORCES_TOPIC.to_string(),
                source,
            }
        })?;
        self.wheel_forces = Some((json, schema));
        Ok(self)
    }

    /// With each channel's fit, one `/fit/<point>/<side>` message each, logged at its
    /// first row's time.
    pub fn with_fits(mut self, fits: Vec<ChannelFitPayload>) -> Self {
        self.fits = fits;
        self
    }
}

/// How [`write_pass`] lays out a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteOptions {
    /// Samples per strain message (the last batch of a channel may be shorter). Must be ≥ 1.
    pub batch_samples: usize,
    /// Compress MCAP chunks with zstd.
    pub compression: bool,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            batch_samples: DEFAULT_BATCH_SAMPLES,
            compression: true,
        }
    }
}

/// Write a pass to `path` as an MCAP file.
///
/// The file is written whole ([`crate::file`]): to a temporary of its own beside it
/// (`….partial`), synced, and renamed onto `path` (or its link's target), so `path` either
/// does not change or holds a complete recording.
pub fn write_pass(
    path: &Path,
    pass: &PassRecording,
    opts: &WriteOptions,
) -> Result<(), RecordingError> {
    write_pass_with_result(path, pass, opts, None)
}

/// As [`write_pass`], with the station's result of the pass on the `/result` topic.
pub fn write_pass_with_result(
    path: &Path,
    pass: &PassRecording,
    opts: &WriteOptions,
    result: Option<&ResultMessage>,
) -> Result<(), RecordingError> {
    validate_for_writing(pass, opts)?;
    let io_err = |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    };
    let target = crate::file::target(path).map_err(io_err)?;
    let (partial, file) = crate::file::create_beside(&target).map_err(io_err)?;
    let result = write_file((&partial, file), &target, pass, opts, result);
    if result.is_err() {
        // Best effort: the error being reported is the one that matters.
        let _ = std::fs::remove_file(&partial);
    }
    result
}

/// Writes the recording into the temporary `partial` (its path and the file, new), then
/// renames it onto `path`.
fn write_file(
    (partial, file): (&Path, File),
    path: &Path,
    pass: &PassRecording,
    opts: &WriteOptions,
    result: Option<&ResultMessage>,
) -> Result<(), RecordingError> {
    let io_err = |p: &Path| {
        let p = p.to_path_buf();
        move |source| RecordingError::Io { path: p, source }
    };
    let sink = write_mcap(
        BufWriter::new(file),
        pass,
        opts,
        result,
        &partial.display().to_string(),
    )?;
    let file = sink.into_inner().map_err(|e| RecordingError::Io {
        path: partial.to_path_buf(),
        source: e.into_error(),
    })?;
    file.sync_all().map_err(io_err(partial))?;
    drop(file);
    crate::file::replace(partial, path).map_err(io_err(path))
}

/// Write a pass as MCAP to any seekable sink, and hand the sink back.
///
/// `&mut W` works too, e.g. `write_pass_to(&mut cursor, ...)`.
pub fn write_pass_to<W: Write + Seek>(
    sink: W,
    pass: &PassRecording,
    opts: &WriteOptions,
) -> Result<W, RecordingError> {
    validate_for_writing(pass, opts)?;
    write_mcap(sink, pass, opts, None, "<sink>")
}

/// Which message goes next: header, train, truth, a strain batch (index into the batches)
/// or a channel's fit (index into the result's fits).
enum Slot {
    Header,
    Train,
    Truth,
    Strain(usize),
    Fit(usize),
}

fn write_mcap<W: Write + Seek>(
    sink: W,
    pass: &PassRecording,
    opts: &WriteOptions,
    result: Option<&ResultMessage>,
    file: &str,
) -> Result<W, RecordingError> {
    let mcap_err = |source| RecordingError::Mcap {
        file: file.to_string(),
        source,
    };
    let compression = if opts.compression {
        Some(mcap::Compression::Zstd)
    } else {
        None
    };
    let mut w = mcap::WriteOptions::new()
        .compression(compression)
        .compression_threads(0)
        .library(format!(
            "railwim/{} {}",
            env!("CARGO_PKG_VERSION"),
            mcap::LIBRARY_IDENTIFIER
        ))
        .create(sink)
        .map_err(mcap_err)?;

    let header = pass_header(pass);
    let train = train_payload(pass);
    let truth = truth_payload(pass);
    let batches = strain_batches(pass, opts.batch_samples);

    let add_schema = |w: &mut mcap::Writer<W>, s: MessageSchema| {
        w.add_schema(s.name(), SCHEMA_ENCODING, s.text().as_bytes())
    };
    let pass_schema = add_schema(&mut w, MessageSchema::PassHeader).map_err(mcap_err)?;
    let train_schema = add_schema(&mut w, MessageSchema::Train).map_err(mcap_err)?;
    let strain_schema = add_schema(&mut w, MessageSchema::StrainBatch).map_err(mcap_err)?;

    let no_meta = BTreeMap::new();
    let pass_chan = w
        .add_channel(pass_schema, PASS_TOPIC, MESSAGE_ENCODING, &no_meta)
        .map_err(mcap_err)?;
    let train_chan = w
        .add_channel(train_schema, TRAIN_TOPIC, MESSAGE_ENCODING, &no_meta)
        .map_err(mcap_err)?;
    let truth_chan = match &truth {
        Some(_) => {
            let schema = add_schema(&mut w, MessageSchema::Truth).map_err(mcap_err)?;
            Some(
                w.add_channel(schema, TRUTH_TOPIC, MESSAGE_ENCODING, &no_meta)
                    .map_err(mcap_err)?,
            )
        }
        None => None,
    };
    let mut strain_chans: HashMap<String, u16> = HashMap::new();
    for (hc, ch) in header.channels.iter().zip(&pass.channels) {
        let metadata = channel_metadata(ch);
        let id = w
            .add_channel(strain_schema, &hc.topic, MESSAGE_ENCODING, &metadata)
            .map_err(mcap_err)?;
        strain_chans.insert(hc.topic.clone(), id);
    }
    let fits = result.map_or(&[][..], |r| &r.fits[..]);
    let mut fit_chans: Vec<u16> = Vec::with_capacity(fits.len());
    if !fits.is_empty() {
        let schema = add_schema(&mut w, MessageSchema::ChannelFit).map_err(mcap_err)?;
        for f in fits {
            let id = w
                .add_channel(schema, &f.topic(), MESSAGE_ENCODING, &no_meta)
                .map_err(mcap_err)?;
            fit_chans.push(id);
        }
    }

    // Messages in log-time order; the header first, at the earliest time in the file.
    let mut slots: Vec<(u64, Slot)> = Vec::with_capacity(batches.len() + 3);
    slots.push((train.train.first_axle_time_ns, Slot::Train));
    if let Some(t) = &truth {
        slots.push((t.truth.t0_ns, Slot::Truth));
    }
    slots.extend(
        batches
            .iter()
            .enumerate()
            .map(|(i, b)| (b.start_ns, Slot::Strain(i))),
    );
    slots.extend(
        fits.iter()
            .enumerate()
            .map(|(i, f)| (f.start_ns, Slot::Fit(i))),
    );
    slots.sort_by_key(|(t, _)| *t);
    let first_time = slots.first().map_or(0, |(t, _)| *t);
    slots.insert(0, (first_time, Slot::Header));

    for (log_time, slot) in slots {
        let (channel_id, sequence, data) = match slot {
            Slot::Header => (pass_chan, 0, encode(PASS_TOPIC, &header)?),
            Slot::Train => (train_chan, 0, encode(TRAIN_TOPIC, &train)?),
            Slot::Truth => match (truth_chan, &truth) {
                (Some(id), Some(t)) => (id, 0, encode(TRUTH_TOPIC, t)?),
                _ => continue,
            },
            Slot::Strain(i) => {
                let b = &batches[i];
                let topic = strain_topic(&b.point, b.side);
                let Some(&id) = strain_chans.get(&topic) else {
                    continue;
                };
                let data = encode(&topic, b)?;
                let seq = u32::try_from(b.seq).unwrap_or(u32::MAX);
                (id, seq, data)
            }
            Slot::Fit(i) => (fit_chans[i], 0, encode(&fits[i].topic(), &fits[i])?),
        };
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence,
                log_time,
                publish_time: log_time,
            },
            &data,
        )
        .map_err(mcap_err)?;
    }
    if let Some(r) = result {
        let mut singles = vec![(RESULT_SCHEMA_NAME, &r.schema, RESULT_TOPIC, &r.json)];
        if let Some((json, schema)) = &r.wheel_forces {
            singles.push((WHEEL_FORCES_SCHEMA_NAME, schema, WHEEL_FORCES_TOPIC, json));
        }
        // The station's messages of the pass, one each, at the time the pass closed.
        for (name, schema, topic, json) in singles {
            let schema = w
                .add_schema(name, SCHEMA_ENCODING, schema)
                .map_err(mcap_err)?;
            let chan = w
                .add_channel(schema, topic, MESSAGE_ENCODING, &no_meta)
                .map_err(mcap_err)?;
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: chan,
                    sequence: 0,
                    log_time: r.time_ns,
                    publish_time: r.time_ns,
                },
                json,
            )
            .map_err(mcap_err)?;
        }
    }
    w.finish().map_err(mcap_err)?;
    Ok(w.into_inner())
}

fn channel_metadata(ch: &StrainChannel) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("point".to_string(), ch.point.clone()),
        ("side".to_string(), ch.side.to_string()),
        ("position_m".to_string(), ch.position_m.to_string()),
        ("sample_rate_hz".to_string(), ch.sample_rate_hz.to_string()),
        ("unit".to_string(), STRAIN_UNIT.to_string()),
    ])
}

fn encode<T: Serialize>(topic: &str, value: &T) -> Result<Vec<u8>, RecordingError> {
    serde_json::to_vec(value).map_err(|source| RecordingError::Encode {
        topic: topic.to_string(),
        source,
    })
}

/// Refuse what the format cannot carry faithfully: non-finite numbers (JSON has no NaN),
/// point names that would break the topic, duplicate channels, a zero batch size.
fn validate_for_writing(pass: &PassRecording, opts: &WriteOptions) -> Result<(), RecordingError> {
    if opts.batch_samples == 0 {
        return Err(RecordingError::InvalidOptions {
            reason: "batch_samples must be at least 1".to_string(),
        });
    }
    let invalid = |topic: &str, field: String, reason: String| RecordingError::InvalidPass {
        topic: topic.to_string(),
        field,
        reason,
    };
    let finite = |topic: &str, field: &dyn Fn() -> String, v: f64| {
        if v.is_finite() {
            Ok(())
        } else {
            Err(invalid(
                topic,
                field(),
                format!("is {v}; only finite numbers can be recorded"),
            ))
        }
    };

    let mut seen = HashSet::new();
    for ch in &pass.channels {
        let topic = strain_topic(&ch.point, ch.side);
        if ch.point.is_empty()
            || !ch
                .point
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
        {
            return Err(invalid(
                &topic,
                "point".to_string(),
                format!(
                    "{:?} is not a valid measure point name (use ASCII letters, digits, '_', '-', '.')",
                    ch.point
                ),
            ));
        }
        if !seen.insert((ch.point.as_str(), ch.side)) {
            return Err(invalid(
                &topic,
                "point".to_string(),
                "more than one channel for this measure point and side".to_string(),
            ));
        }
        if !(ch.sample_rate_hz.is_finite() && ch.sample_rate_hz > 0.0) {
            return Err(invalid(
                &topic,
                "sample_rate_hz".to_string(),
                format!("is {}; must be finite and positive", ch.sample_rate_hz),
            ));
        }
        finite(&topic, &|| "position_m".to_string(), ch.position_m)?;
        // NaN marks a missing sample (written as null and counted in the header).
        for (i, &s) in ch.samples.iter().enumerate() {
            if !s.is_nan() {
                finite(&topic, &|| format!("samples[{i}]"), s)?;
            }
        }
    }

    let t = &pass.train;
    finite(TRAIN_TOPIC, &|| "speed_mps".to_string(), t.speed_mps)?;
    finite(
        TRAIN_TOPIC,
        &|| "reference_position_m".to_string(),
        t.reference_position_m,
    )?;
    for (i, &d) in t.axle_distances_m.iter().enumerate() {
        finite(TRAIN_TOPIC, &|| format!("axle_distances_m[{i}]"), d)?;
    }
    for (i, &v) in t.axle_speeds_mps.iter().flatten().enumerate() {
        finite(TRAIN_TOPIC, &|| format!("axle_speeds_mps[{i}]"), v)?;
    }

    if let Some(truth) = &pass.truth {
        finite(TRUTH_TOPIC, &|| "speed_mps".to_string(), truth.speed_mps)?;
        finite(
            TRUTH_TOPIC,
            &|| "acceleration_mps2".to_string(),
            truth.acceleration_mps2,
        )?;
        for (i, a) in truth.axles.iter().enumerate() {
            finite(TRUTH_TOPIC, &|| format!("axles[{i}].left_n"), a.left_n)?;
            finite(TRUTH_TOPIC, &|| format!("axles[{i}].right_n"), a.right_n)?;
            finite(
                TRUTH_TOPIC,
                &|| format!("axles[{i}].initial_position_m"),
                a.initial_position_m,
            )?;
        }
    }
    Ok(())
}
