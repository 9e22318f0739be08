//! Reading a pass recording with full verification: [`read_pass`] (a file),
//! [`read_pass_from_bytes`] (memory) and [`read_result`] (a station recording's `/result`).
//! Every rule of `docs/formats.md` that a reader checks is checked here, and every error
//! names the file, the topic and, where it applies, the field and `seq`.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Deserialize;

use super::payload::{HeaderChannel, PassHeader, StrainBatchIn, TrainPayload, TruthPayload};
use super::{
    strain_topic, RecordingError, FORMAT_VERSION, MESSAGE_ENCODING, PASS_TOPIC, RESULT_TOPIC,
    TRAIN_TOPIC, TRUTH_TOPIC, WHEEL_FORCES_TOPIC,
};
use crate::pass::{PassRecording, StrainChannel};

/// Bounds on the size of one MCAP record or decompressed chunk that the reader accepts: 64
/// times the file size, but at least 64 MiB and at most 1 GiB.
const MIN_RECORD_LENGTH_LIMIT: usize = 64 << 20;
const MAX_RECORD_LENGTH_LIMIT: usize = 1 << 30;

/// Name used in errors for data that did not come from a file.
const MEMORY_SOURCE: &str = "<memory>";

/// Read and verify a pass recording from a file.
pub fn read_pass(path: &Path) -> Result<PassRecording, RecordingError> {
    let bytes = std::fs::read(path).map_err(|source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_impl(&bytes, &path.display().to_string())
}

/// The station's result in a recording's `/result` topic, if it has one.
pub fn read_result<R: DeserializeOwned>(path: &Path) -> Result<Option<R>, RecordingError> {
    let Some((data, file)) = topic_payload(path, RESULT_TOPIC)? else {
        return Ok(None);
    };
    serde_json::from_slice(&data)
        .map(Some)
        .map_err(|source| RecordingError::MalformedJson {
            file,
            topic: RESULT_TOPIC.into(),
            source,
        })
}

/// The wheels' force histories in a station recording's `/wheel_forces` topic, as their
/// JSON text, if it has them.
pub fn read_wheel_forces(path: &Path) -> Result<Option<String>, RecordingError> {
    let Some((data, file)) = topic_payload(path, WHEEL_FORCES_TOPIC)? else {
        return Ok(None);
    };
    String::from_utf8(data)
        .map(Some)
        .map_err(|e| RecordingError::MalformedJson {
            file,
            topic: WHEEL_FORCES_TOPIC.into(),
            source: serde::de::Error::custom(e),
        })
}

/// The first message on `topic` in the recording at `path`, with the file's name.
fn topic_payload(path: &Path, topic: &str) -> Result<Option<(Vec<u8>, String)>, RecordingError> {
    let bytes = std::fs::read(path).map_err(|source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let file = path.display().to_string();
    let stream = mcap::MessageStream::new(&bytes).map_err(|source| RecordingError::Mcap {
        file: file.clone(),
        source,
    })?;
    for m in stream {
        let m = m.map_err(|source| RecordingError::Mcap {
            file: file.clone(),
            source,
        })?;
        if m.channel.topic == topic {
            return Ok(Some((m.data.to_vec(), file)));
        }
    }
    Ok(None)
}

/// Read and verify a pass recording held in memory (errors name the file `<memory>`).
pub fn read_pass_from_bytes(bytes: &[u8]) -> Result<PassRecording, RecordingError> {
    read_impl(bytes, MEMORY_SOURCE)
}

/// The raw payloads of the railwim topics of a file, before parsing.
#[derive(Default)]
struct RawTopics {
    header: Vec<Vec<u8>>,
    train: Vec<Vec<u8>>,
    truth: Vec<Vec<u8>>,
    /// Strain topics in order of first appearance, with their payloads.
    strain: Vec<(String, Vec<Vec<u8>>)>,
}

fn read_impl(bytes: &[u8], file: &str) -> Result<PassRecording, RecordingError> {
    let raw = collect_topics(bytes, file)?;
    let ctx = Ctx { file };

    // Header first: the version decides how to read everything else.
    let header_raw = single(&ctx, PASS_TOPIC, &raw.header)?
        .ok_or_else(|| RecordingError::MissingHeader { file: file.into() })?;
    let header = parse_header(&ctx, header_raw)?;

    let train_raw = single(&ctx, TRAIN_TOPIC, &raw.train)?
        .ok_or_else(|| RecordingError::MissingTrain { file: file.into() })?;
    let train: TrainPayload = ctx.parse(TRAIN_TOPIC, train_raw)?;
    ctx.check_pass_identity(TRAIN_TOPIC, &header, &train.station, &train.pass_id)?;

    let truth = match (single(&ctx, TRUTH_TOPIC, &raw.truth)?, header.has_truth) {
        (Some(data), true) => {
            let t: TruthPayload = ctx.parse(TRUTH_TOPIC, data)?;
            ctx.check_pass_identity(TRUTH_TOPIC, &header, &t.station, &t.pass_id)?;
            Some(t.truth)
        }
        (None, false) => None,
        (None, true) => return Err(RecordingError::MissingTruth { file: file.into() }),
        (Some(_), false) => {
            return Err(ctx.mismatch(
                PASS_TOPIC,
                "has_truth",
                "false",
                "true (the file has a /truth message)",
            ))
        }
    };

    let mut strain: HashMap<String, Vec<Vec<u8>>> = HashMap::new();
    let mut strain_order = Vec::new();
    for (topic, msgs) in raw.strain {
        strain_order.push(topic.clone());
        strain.insert(topic, msgs);
    }
    let mut channels = Vec::with_capacity(header.channels.len());
    for hc in &header.channels {
        let msgs = strain.remove(&hc.topic).unwrap_or_default();
        channels.push(assemble_channel(&ctx, &header, hc, &msgs)?);
    }
    if let Some(topic) = strain_order.into_iter().find(|t| strain.contains_key(t)) {
        return Err(RecordingError::UnlistedChannel {
            file: file.into(),
            topic,
        });
    }

    Ok(PassRecording {
        station: header.station,
        pass_id: header.pass_id,
        channels,
        train: train.train,
        truth,
    })
}

/// Scan the file once and sort the railwim topics' payloads out; other topics are ignored.
fn collect_topics(bytes: &[u8], file: &str) -> Result<RawTopics, RecordingError> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordingError::NotMcap { file: file.into() });
    }
    if bytes.len() < 2 * mcap::MAGIC.len() || !bytes.ends_with(mcap::MAGIC) {
        return Err(RecordingError::Truncated { file: file.into() });
    }
    let mcap_err = |source| RecordingError::Mcap {
        file: file.into(),
        source,
    };
    let mut raw = RawTopics::default();
    let mut strain_index: HashMap<String, usize> = HashMap::new();
    // Bound every allocation the MCAP reader makes from sizes written in the file, so that
    // a corrupt length is an error instead of an attempt to allocate terabytes.
    let limit = bytes
        .len()
        .saturating_mul(64)
        .clamp(MIN_RECORD_LENGTH_LIMIT, MAX_RECORD_LENGTH_LIMIT);
    let mut reader = mcap::sans_io::MessageReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(limit)
            .with_prevalidate_chunk_crcs(true)
            .with_check_finishes_after_end_magic(true),
    );
    let mut rest = bytes;
    while let Some(event) = reader.next_event() {
        let msg = match event.map_err(mcap_err)? {
            mcap::sans_io::MessageReadEvent::ReadRequest(n) => {
                let n = n.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
                continue;
            }
            mcap::sans_io::MessageReadEvent::Message(msg) => msg,
        };
        let topic = msg.channel.topic.as_str();
        let is_strain = topic.starts_with("/strain/");
        let bucket = match topic {
            PASS_TOPIC => &mut raw.header,
            TRAIN_TOPIC => &mut raw.train,
            TRUTH_TOPIC => &mut raw.truth,
            _ if is_strain => {
                let i = *strain_index.entry(topic.to_string()).or_insert_with(|| {
                    raw.strain.push((topic.to_string(), Vec::new()));
                    raw.strain.len() - 1
                });
                &mut raw.strain[i].1
            }
            _ => continue,
        };
        if msg.channel.message_encoding != MESSAGE_ENCODING {
            return Err(RecordingError::WrongEncoding {
                file: file.into(),
                topic: topic.to_string(),
                found: msg.channel.message_encoding.clone(),
            });
        }
        bucket.push(msg.data.into_owned());
    }
    Ok(raw)
}

/// The one message of a topic that must have at most one.
fn single<'a>(
    ctx: &Ctx<'_>,
    topic: &str,
    msgs: &'a [Vec<u8>],
) -> Result<Option<&'a [u8]>, RecordingError> {
    match msgs {
        [] => Ok(None),
        [one] => Ok(Some(one)),
        _ => Err(RecordingError::DuplicateMessage {
            file: ctx.file.into(),
            topic: topic.into(),
            count: msgs.len(),
        }),
    }
}

fn parse_header(ctx: &Ctx<'_>, data: &[u8]) -> Result<PassHeader, RecordingError> {
    // Check the version before the structure: another version may have other fields.
    let value: serde_json::Value = ctx.parse(PASS_TOPIC, data)?;
    let found = match value.get("format") {
        Some(serde_json::Value::String(s)) => s.clone(),
        Some(other) => other.to_string(),
        None => "(missing)".to_string(),
    };
    if found != FORMAT_VERSION {
        return Err(RecordingError::UnsupportedVersion {
            file: ctx.file.into(),
            found,
            expected: FORMAT_VERSION,
        });
    }
    let header: PassHeader = ctx.parse(PASS_TOPIC, data)?;

    let mut topics = HashSet::new();
    for (i, hc) in header.channels.iter().enumerate() {
        let expected = strain_topic(&hc.point, hc.side);
        if hc.topic != expected {
            return Err(ctx.mismatch(
                PASS_TOPIC,
                &format!("channels[{i}].topic"),
                &format!("{:?}", hc.topic),
                &format!("{expected:?} (from its point and side)"),
            ));
        }
        if !topics.insert(hc.topic.as_str()) {
            return Err(ctx.invalid(
                PASS_TOPIC,
                &format!("channels[{i}].topic"),
                format!("{} is listed twice", hc.topic),
            ));
        }
        if !(hc.sample_rate_hz.is_finite() && hc.sample_rate_hz > 0.0) {
            return Err(ctx.invalid(
                PASS_TOPIC,
                &format!("channels[{i}].sample_rate_hz"),
                format!("{} is not a positive sample rate", hc.sample_rate_hz),
            ));
        }
    }
    Ok(header)
}

/// Rebuild one channel from its batches, checking each against the header and the previous.
fn assemble_channel(
    ctx: &Ctx<'_>,
    header: &PassHeader,
    hc: &HeaderChannel,
    msgs: &[Vec<u8>],
) -> Result<StrainChannel, RecordingError> {
    let topic = hc.topic.as_str();
    let mut batches: Vec<StrainBatchIn> = msgs
        .iter()
        .map(|m| ctx.parse(topic, m))
        .collect::<Result<_, _>>()?;
    batches.sort_by_key(|b| b.seq);

    let rate = hc.sample_rate_hz;
    let period_ns = 1e9 / rate;
    let tolerance_ns = (0.5 * period_ns).max(1.0);
    let total: usize = batches.iter().map(|b| b.samples.len()).sum();
    let mut samples = Vec::with_capacity(total);
    // Start of the previous batch (the channel start before the first) and its length.
    // Differences are taken in exact integers: ns since the epoch exceed f64's 2^53.
    let mut prev_start_ns = hc.start_ns;
    let mut missing = 0u64;
    let mut prev_len = 0usize;
    for (i, b) in batches.iter().enumerate() {
        let want_seq = i as u64;
        if b.seq != want_seq {
            let detail = if b.seq < want_seq {
                format!("seq {} appears more than once", b.seq)
            } else {
                format!("seq {want_seq} is missing (next is {})", b.seq)
            };
            return Err(RecordingError::NonContiguous {
                file: ctx.file.into(),
                topic: topic.into(),
                seq: want_seq,
                detail,
            });
        }
        ctx.check_pass_identity(topic, header, &b.station, &b.pass_id)?;
        if b.point != hc.point {
            return Err(ctx.mismatch(
                topic,
                "point",
                &format!("{:?}", b.point),
                &format!("{:?}", hc.point),
            ));
        }
        if b.side != hc.side {
            return Err(ctx.mismatch(topic, "side", b.side.as_str(), hc.side.as_str()));
        }
        if b.position_m.to_bits() != hc.position_m.to_bits() {
            return Err(ctx.mismatch(
                topic,
                "position_m",
                &b.position_m.to_string(),
                &format!("{} (from the /pass header)", hc.position_m),
            ));
        }
        if b.sample_rate_hz.to_bits() != rate.to_bits() {
            return Err(RecordingError::SampleRateMismatch {
                file: ctx.file.into(),
                topic: topic.into(),
                seq: b.seq,
                found: b.sample_rate_hz,
                expected: rate,
            });
        }
        // Within half a sample (and at least 1 ns, for ns rounding) of where the previous
        // batch ends, or of the channel start for the first batch.
        let start_ns = b.start_ns;
        let diff_ns = (i128::from(start_ns) - i128::from(prev_start_ns)) as f64;
        let expected_diff_ns = prev_len as f64 * period_ns;
        if (diff_ns - expected_diff_ns).abs() > tolerance_ns {
            let detail = if i == 0 {
                format!(
                    "the first batch starts at {start_ns} ns, but the channel starts at {} ns",
                    hc.start_ns
                )
            } else {
                let gap = (diff_ns - expected_diff_ns) / period_ns;
                format!(
                    "batch starts at {start_ns} ns, but the previous batch (seq {}, {prev_len} samples from {prev_start_ns} ns) ends at {prev_start_ns} + {expected_diff_ns:.0} ns: a {} of {:.3} samples",
                    b.seq - 1,
                    if gap > 0.0 { "gap" } else { "overlap" },
                    gap.abs()
                )
            };
            return Err(RecordingError::NonContiguous {
                file: ctx.file.into(),
                topic: topic.into(),
                seq: b.seq,
                detail,
            });
        }
        for (k, s) in b.samples.iter().enumerate() {
            match s {
                Some(v) => samples.push(*v),
                None if missing < hc.missing_samples => {
                    missing += 1;
                    samples.push(f64::NAN);
                }
                None => {
                    return Err(RecordingError::NullSample {
                        file: ctx.file.into(),
                        topic: topic.into(),
                        seq: b.seq,
                        index: k,
                    })
                }
            }
        }
        prev_start_ns = start_ns;
        prev_len = b.samples.len();
    }
    if samples.len() as u64 != hc.sample_count {
        return Err(RecordingError::SampleCount {
            file: ctx.file.into(),
            topic: topic.into(),
            found: samples.len() as u64,
            expected: hc.sample_count,
        });
    }
    Ok(StrainChannel {
        point: hc.point.clone(),
        position_m: hc.position_m,
        side: hc.side,
        sample_rate_hz: rate,
        start_ns: hc.start_ns,
        samples,
    })
}

/// Reading context: the file name for errors.
struct Ctx<'a> {
    file: &'a str,
}

impl Ctx<'_> {
    fn parse<'de, T: Deserialize<'de>>(
        &self,
        topic: &str,
        data: &'de [u8],
    ) -> Result<T, RecordingError> {
        serde_json::from_slice(data).map_err(|source| RecordingError::MalformedJson {
            file: self.file.into(),
            topic: topic.into(),
            source,
        })
    }

    fn mismatch(&self, topic: &str, field: &str, found: &str, expected: &str) -> RecordingError {
        RecordingError::FieldMismatch {
            file: self.file.into(),
            topic: topic.into(),
            field: field.into(),
            found: found.into(),
            expected: expected.into(),
        }
    }

    fn invalid(&self, topic: &str, field: &str, reason: String) -> RecordingError {
        RecordingError::InvalidField {
            file: self.file.into(),
            topic: topic.into(),
            field: field.into(),
            reason,
        }
    }

    /// Every message carries station and pass id; they must match the header's.
    fn check_pass_identity(
        &self,
        topic: &str,
        header: &PassHeader,
        station: &str,
        pass_id: &str,
    ) -> Result<(), RecordingError> {
        if station != header.station {
            return Err(self.mismatch(
                topic,
                "station",
                &format!("{station:?}"),
                &format!("{:?} (from the /pass header)", header.station),
            ));
        }
        if pass_id != header.pass_id {
            return Err(self.mismatch(
                topic,
                "pass_id",
                &format!("{pass_id:?}"),
                &format!("{:?} (from the /pass header)", header.pass_id),
            ));
        }
        Ok(())
    }
}
