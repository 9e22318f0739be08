//! Tests of the pass recording format (`railwim::io::recording`) and the CSV export.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Cursor;

use railwim::io::csv::{write_csv, CsvError};
use railwim::io::recording::{
    read_pass, read_pass_from_bytes, strain_batches, write_pass, write_pass_to, MessageSchema,
    RecordingError, TrainPayload, WriteOptions, FORMAT_VERSION, STRAIN_UNIT,
};
use railwim::pass::{
    AxleTruth, Direction, Flat, FlatShape, GroundTruth, Harmonic, PassRecording, Side,
    StrainChannel, TrainMessage, WheelDefects, WheelForce, WheelForces,
};
use serde_json::{json, Value};

const T0: u64 = 1_767_225_600_123_456_789;

/// Deterministic generator of arbitrary finite f64 bit patterns and friendlier values.
struct Bits(u64);

impl Bits {
    fn next_u64(&mut self) -> u64 {
        // xorshift64*
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Any finite f64, all exponents equally likely, with some awkward special values.
    fn any_finite(&mut self) -> f64 {
        let r = self.next_u64();
        match r % 16 {
            0 => -0.0,
            1 => f64::MIN_POSITIVE / 3.0, // subnormal
            2 => f64::MAX,
            3 => 0.1 + 0.2,
            _ => {
                let v = f64::from_bits(self.next_u64());
                if v.is_finite() {
                    v
                } else {
                    1.0 / 3.0
                }
            }
        }
    }

    /// A strain-like value in µε with full mantissa noise.
    fn strain(&mut self) -> f64 {
        (self.next_u64() as f64 / u64::MAX as f64 - 0.5) * 300.0
    }
}

fn channel(
    point: &str,
    side: Side,
    position_m: f64,
    rate: f64,
    start: u64,
    n: usize,
    g: &mut Bits,
) -> StrainChannel {
    StrainChannel {
        point: point.to_string(),
        position_m,
        side,
        sample_rate_hz: rate,
        start_ns: start,
        samples: (0..n)
            .map(|k| {
                if k % 5 == 0 {
                    g.any_finite()
                } else {
                    g.strain()
                }
            })
            .collect(),
    }
}

fn synthetic_pass(with_truth: bool) -> PassRecording {
    let mut g = Bits(0x9E37_79B9_7F4A_7C15);
    let channels = vec![
        channel("m1", Side::Left, 10.0, 10_000.0, T0, 257, &mut g),
        channel("m1", Side::Right, 10.0, 10_000.0, T0, 101, &mut g),
        channel("m2", Side::Left, 10.6, 10_000.0, T0 + 300, 100, &mut g),
        channel("m2", Side::Right, 10.6, 4_096.0, T0 - 77, 99, &mut g),
        channel(
            "m3",
            Side::Left,
            0.1 + 0.2,
            3_333.333_333_333_333_5,
            T0,
            1,
            &mut g,
        ),
        channel("m3", Side::Right, -0.0, 10_000.0, T0, 0, &mut g),
    ];
    let train = TrainMessage {
        train_id: "ICE 1234/é".to_string(),
        speed_mps: 27.777_777_777_777_78,
        direction: Direction::Down,
        reference_position_m: -12.345_678_901_234_567,
        first_axle_time_ns: T0 + 1_000_000,
        axle_distances_m: vec![0.0, 2.5, 17.5, 20.0, 1.0 / 3.0],
        axle_times_ns: with_truth.then(|| vec![T0, T0 + 90_000, T0 + u64::from(u32::MAX)]),
        axle_speeds_mps: with_truth.then(|| vec![27.7, f64::MIN_POSITIVE / 3.0, -0.0]),
        vehicles: None,
        detectors: None,
    };
    let truth = with_truth.then(|| GroundTruth {
        axles: (0..5)
            .map(|i| AxleTruth {
                vehicle: i / 4,
                left_n: g.any_finite(),
                right_n: 85_000.0 + g.strain(),
                initial_position_m: -(i as f64) * 2.5 - 0.1,
                wheel_radius_m: (i != 1).then_some(0.46 - 1e-3 * i as f64),
                defects: if i == 2 {
                    vec![WheelDefects {
                        axle: 3,
                        side: Side::Right,
                        flats: vec![Flat {
                            length_m: 0.06,
                            depth_m: Some(g.any_finite().abs() * 1e-3),
                            shape: FlatShape::Rounded,
                            rounded_length_m: Some(0.1),
                            angle_deg: -0.0,
                        }],
                        polygon: vec![Harmonic {
                            order: 7,
                            amplitude_m: 3e-5,
                            phase_deg: 1.0 / 3.0,
                        }],
                    }]
                } else {
                    Vec::new()
                },
            })
            .collect(),
        wheel_forces: Some(WheelForces {
            sample_rate_hz: 10_000.0,
            wheels: (0..5)
                .flat_map(|i| Side::BOTH.map(|side| (i, side)))
                .map(|(i, side)| WheelForce {
                    axle: i + 1,
                    side,
                    static_n: 85_000.0 + g.strain(),
                    first_sample: 3 * i,
                    samples_n: (0..7).map(|_| g.any_finite()).collect(),
                })
                .collect(),
        }),
        t0_ns: T0 - 5_000_000_000,
        speed_mps: 27.8,
        acceleration_mps2: -0.0,
        model: json!({
            "track": { "EI_Nm2": 6.4e6, "sleeper_spacing_m": 0.6, "pads": [1.0e8, 2.5e-300, -0.0] },
            "big": u64::MAX,
            "neg": i64::MIN,
            "third": 1.0 / 3.0,
            "name": "UIC60 \"rail\" ✓",
            "nothing": null,
            "flag": true,
            "seed": 42
        }),
    });
    PassRecording {
        station: "st-01".to_string(),
        pass_id: "2026-01-01T00:00:00Z-0007".to_string(),
        channels,
        train,
        truth,
    }
}

/// Equality including the sign of zero and every bit of every float: serde_json's output is
/// the shortest round-trip form, which is unique per finite f64 bit pattern.
fn assert_bit_identical(a: &PassRecording, b: &PassRecording) {
    assert_eq!(a, b);
    for (ca, cb) in a.channels.iter().zip(&b.channels) {
        assert_eq!(ca.position_m.to_bits(), cb.position_m.to_bits());
        assert_eq!(ca.sample_rate_hz.to_bits(), cb.sample_rate_hz.to_bits());
        let bits = |c: &StrainChannel| c.samples.iter().map(|s| s.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(ca), bits(cb), "samples of {}/{}", ca.point, ca.side);
    }
    assert_eq!(
        serde_json::to_string(a).unwrap(),
        serde_json::to_string(b).unwrap()
    );
}

fn write_to_vec(pass: &PassRecording, opts: &WriteOptions) -> Vec<u8> {
    write_pass_to(Cursor::new(Vec::new()), pass, opts)
        .expect("write")
        .into_inner()
}

#[test]
fn round_trip_is_bit_identical_for_all_layouts() {
    for with_truth in [true, false] {
        let pass = synthetic_pass(with_truth);
        for batch_samples in [1, 7, 100, 256, 1000] {
            for compression in [true, false] {
                let opts = WriteOptions {
                    batch_samples,
                    compression,
                };
                let bytes = write_to_vec(&pass, &opts);
                let back = read_pass_from_bytes(&bytes).unwrap_or_else(|e| {
                    panic!("truth {with_truth}, batch {batch_samples}, zstd {compression}: {e}")
                });
                assert_bit_identical(&pass, &back);
            }
        }
    }
}

#[test]
fn round_trip_through_a_file_leaves_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pass.mcap");
    let pass = synthetic_pass(true);
    write_pass(&path, &pass, &WriteOptions::default()).unwrap();
    assert_bit_identical(&pass, &read_pass(&path).unwrap());
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names, vec!["pass.mcap".to_string()]);
}

#[test]
fn default_options_are_100_samples_zstd() {
    let opts = WriteOptions::default();
    assert_eq!(opts.batch_samples, 100);
    assert!(opts.compression);
}

#[test]
fn file_embeds_schemas_channel_metadata_and_header() {
    let pass = synthetic_pass(true);
    let bytes = write_to_vec(&pass, &WriteOptions::default());
    let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");

    let mut schemas: BTreeMap<String, String> = BTreeMap::new();
    for s in summary.schemas.values() {
        assert_eq!(s.encoding, "jsonschema");
        schemas.insert(s.name.clone(), String::from_utf8(s.data.to_vec()).unwrap());
    }
    // A raw pass has no fits: the `/fit` schema is only in a station recording.
    assert_eq!(schemas.len(), 4);
    for s in MessageSchema::ALL {
        if s != MessageSchema::ChannelFit {
            assert_eq!(schemas[s.name()], s.text(), "{}", s.name());
        }
    }
    assert!(!schemas.contains_key(MessageSchema::ChannelFit.name()));
    assert_eq!(MessageSchema::PassHeader.name(), "railwim.PassHeader");
    assert_eq!(MessageSchema::Train.name(), "railwim.Train");
    assert_eq!(MessageSchema::Truth.name(), "railwim.Truth");
    assert_eq!(MessageSchema::StrainBatch.name(), "railwim.StrainBatch");

    let mut topics: Vec<String> = summary.channels.values().map(|c| c.topic.clone()).collect();
    topics.sort();
    assert_eq!(
        topics,
        [
            "/pass",
            "/strain/m1/left",
            "/strain/m1/right",
            "/strain/m2/left",
            "/strain/m2/right",
            "/strain/m3/left",
            "/strain/m3/right",
            "/train",
            "/truth"
        ]
    );
    for c in summary.channels.values() {
        assert_eq!(c.message_encoding, "json");
        if c.topic == "/strain/m2/right" {
            assert_eq!(c.metadata["point"], "m2");
            assert_eq!(c.metadata["side"], "right");
            assert_eq!(c.metadata["position_m"], "10.6");
            assert_eq!(c.metadata["unit"], STRAIN_UNIT);
            assert_eq!(STRAIN_UNIT, "microstrain");
        }
    }

    // The header comes first and lists the channels in order; log times are monotonic.
    let msgs: Vec<_> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .collect();
    assert_eq!(msgs[0].channel.topic, "/pass");
    assert!(msgs.windows(2).all(|w| w[0].log_time <= w[1].log_time));
    let header: Value = serde_json::from_slice(&msgs[0].data).unwrap();
    assert_eq!(header["format"], FORMAT_VERSION);
    assert_eq!(header["format"], "railwim.pass/1");
    assert_eq!(header["has_truth"], true);
    let listed: Vec<&str> = header["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["topic"].as_str().unwrap())
        .collect();
    assert_eq!(listed[0], "/strain/m1/left");
    assert_eq!(listed[3], "/strain/m2/right");

    let train = msgs.iter().find(|m| m.channel.topic == "/train").unwrap();
    assert_eq!(train.log_time, pass.train.first_axle_time_ns);
    let strain = msgs
        .iter()
        .find(|m| m.channel.topic == "/strain/m2/left")
        .unwrap();
    assert_eq!(strain.log_time, T0 + 300);
    assert_eq!(strain.publish_time, T0 + 300);
}

#[test]
fn schemas_are_generated_json_and_documented_by_file() {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/formats.md"))
        .expect("docs/formats.md");
    let committed: Vec<&str> = railwim::service::schemas::all()
        .into_iter()
        .map(|(file, _)| file)
        .collect();
    for s in MessageSchema::ALL {
        let name = s.name();
        let v: Value = serde_json::from_str(s.text()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(v, s.schema(), "{name}");
        assert_eq!(s.text(), railwim::service::schemas::file_text(&v), "{name}");
        assert_eq!(v["type"], "object", "{name}");
        assert_eq!(v["title"], name);
        assert_eq!(v["$schema"], "https://json-schema.org/draft/2020-12/schema");
        // Committed under docs/schemas (the copies are checked by the service tests) and
        // linked from the format's specification.
        assert!(committed.contains(&s.file_name()), "{name}");
        assert!(
            doc.contains(&format!("(schemas/{})", s.file_name())),
            "docs/formats.md does not link {}",
            s.file_name()
        );
    }
}

/// A JSON Schema validator for the keywords `schemars` generates (a draft 2020-12 subset,
/// local `$ref`s only). Any other keyword panics, so it cannot pass by ignoring one.
pub fn validate(root: &Value, schema: &Value, v: &Value, at: &str) -> Result<(), String> {
    let obj = match schema {
        Value::Bool(true) => return Ok(()),
        Value::Bool(false) => return Err(format!("{at}: the false schema")),
        Value::Object(o) => o,
        other => panic!("{at}: not a schema: {other}"),
    };
    let fail = |what: String| Err(format!("{at}: {v} {what}"));
    for (key, s) in obj {
        match key.as_str() {
            "$schema" | "$defs" | "title" | "description" | "default" | "format" => {}
            "$ref" => {
                let r = s.as_str().unwrap();
                let name = r.strip_prefix("#/$defs/").expect("a local $ref");
                let def = root["$defs"]
                    .get(name)
                    .unwrap_or_else(|| panic!("{r} resolves"));
                validate(root, def, v, at)?;
            }
            "type" => {
                let types: Vec<&str> = match s {
                    Value::String(t) => vec![t.as_str()],
                    Value::Array(a) => a.iter().map(|t| t.as_str().unwrap()).collect(),
                    other => panic!("{at}: type {other}"),
                };
                if !types.iter().any(|t| has_type(v, t)) {
                    return fail(format!("is not of type {s}"));
                }
            }
            "properties" => {
                if let Value::Object(o) = v {
                    for (name, sub) in s.as_object().unwrap() {
                        if let Some(x) = o.get(name) {
                            validate(root, sub, x, &format!("{at}.{name}"))?;
                        }
                    }
                }
            }
            "additionalProperties" => {
                let known = obj.get("properties").and_then(Value::as_object);
                if let (Value::Object(o), Some(false)) = (v, s.as_bool()) {
                    if let Some(extra) =
                        o.keys().find(|k| known.is_none_or(|p| !p.contains_key(*k)))
                    {
                        return fail(format!("has the unknown property {extra:?}"));
                    }
                }
            }
            "required" => {
                if let Value::Object(o) = v {
                    for r in s.as_array().unwrap() {
                        if !o.contains_key(r.as_str().unwrap()) {
                            return fail(format!("lacks the required {r}"));
                        }
                    }
                }
            }
            "items" => {
                if let Value::Array(a) = v {
                    for (i, x) in a.iter().enumerate() {
                        validate(root, s, x, &format!("{at}[{i}]"))?;
                    }
                }
            }
            "enum" => {
                if !s.as_array().unwrap().contains(v) {
                    return fail(format!("is not one of {s}"));
                }
            }
            "const" => {
                if s != v {
                    return fail(format!("is not {s}"));
                }
            }
            "minimum" => {
                if v.as_f64().is_some_and(|x| x < s.as_f64().unwrap()) {
                    return fail(format!("is below {s}"));
                }
            }
            "exclusiveMinimum" => {
                if v.as_f64().is_some_and(|x| x <= s.as_f64().unwrap()) {
                    return fail(format!("is not above {s}"));
                }
            }
            "anyOf" | "oneOf" | "allOf" => {
                let subs = s.as_array().unwrap();
                let ok = subs
                    .iter()
                    .filter(|sub| validate(root, sub, v, at).is_ok())
                    .count();
                let good = match key.as_str() {
                    "anyOf" => ok >= 1,
                    "oneOf" => ok == 1,
                    _ => ok == subs.len(),
                };
                if !good {
                    return fail(format!("matches {ok} of the {} {key} schemas", subs.len()));
                }
            }
            other => panic!("{at}: the test's validator does not know the keyword {other:?}"),
        }
    }
    Ok(())
}

fn has_type(v: &Value, t: &str) -> bool {
    match t {
        "null" => v.is_null(),
        "boolean" => v.is_boolean(),
        "string" => v.is_string(),
        "array" => v.is_array(),
        "object" => v.is_object(),
        "number" => v.is_number(),
        "integer" => v.is_u64() || v.is_i64() || v.as_f64().is_some_and(|x| x.fract() == 0.0),
        other => panic!("unknown type {other:?}"),
    }
}

#[test]
fn every_message_of_a_file_with_missing_samples_is_valid_under_its_embedded_schema() {
    // A station recording marks missing samples as NaN in memory, `null` in the file.
    let mut pass = synthetic_pass(true);
    pass.channels[0].samples[0] = f64::NAN;
    pass.channels[0].samples[150] = f64::NAN;
    pass.channels[3].samples[98] = f64::NAN;
    let opts = WriteOptions {
        batch_samples: 50,
        compression: true,
    };
    let bytes = write_to_vec(&pass, &opts);
    let back = read_pass_from_bytes(&bytes).unwrap();
    assert!(back.channels[0].samples[150].is_nan() && back.channels[3].samples[98].is_nan());

    let mut per_schema: BTreeMap<&str, usize> = BTreeMap::new();
    let mut nulls = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.as_str();
        let embedded = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        assert_eq!(embedded.encoding, "jsonschema", "{topic}");
        let kind = MessageSchema::ALL
            .into_iter()
            .find(|s| s.name() == embedded.name)
            .unwrap_or_else(|| panic!("{topic}: unexpected schema {}", embedded.name));
        let text = std::str::from_utf8(&embedded.data).unwrap();
        assert_eq!(
            text,
            kind.text(),
            "{topic}: the embedded schema is the generated one"
        );
        let schema: Value = serde_json::from_str(text).unwrap();
        let msg: Value = serde_json::from_slice(&m.data).unwrap();
        if let Some(samples) = msg.get("samples") {
            nulls += samples
                .as_array()
                .unwrap()
                .iter()
                .filter(|s| s.is_null())
                .count();
        }
        validate(&schema, &schema, &msg, topic).unwrap_or_else(|e| panic!("{e}"));
        *per_schema.entry(kind.name()).or_default() += 1;
    }
    assert_eq!(nulls, 3, "the missing samples are in the file as null");
    assert_eq!(per_schema["railwim.PassHeader"], 1);
    assert_eq!(per_schema["railwim.Train"], 1);
    assert_eq!(per_schema["railwim.Truth"], 1);
    assert_eq!(
        per_schema["railwim.StrainBatch"],
        strain_batches(&pass, 50).len()
    );

    // Exactly what the writer puts in a samples array: a number, or null.
    let strain: Value = serde_json::from_str(MessageSchema::StrainBatch.text()).unwrap();
    let items = &strain["properties"]["samples"]["items"];
    assert_eq!(items["type"], json!(["number", "null"]), "{items}");
    assert!(validate(&strain, items, &Value::Null, "null sample").is_ok());

    // The validator is not vacuous: items of numbers only (the hand-written schema this
    // replaces) refuse the batch with a null, and broken batches are refused.
    let batch = strain_batches(&pass, 50)
        .into_iter()
        .find(|b| b.samples.iter().any(|s| s.is_nan()))
        .unwrap();
    let batch = serde_json::to_value(batch).unwrap();
    assert!(validate(&strain, &strain, &batch, "batch").is_ok());
    let mut numbers_only = strain.clone();
    numbers_only["properties"]["samples"]["items"] = json!({ "type": "number" });
    assert!(validate(&numbers_only, &numbers_only, &batch, "batch").is_err());
    type Edit = (&'static str, fn(&mut Value));
    let edits: [Edit; 5] = [
        ("a string sample", |b| b["samples"][1] = json!("1.5")),
        ("a zero rate", |b| b["sample_rate_hz"] = json!(0.0)),
        ("a negative seq", |b| b["seq"] = json!(-1)),
        ("no seq", |b| {
            b.as_object_mut().unwrap().remove("seq");
        }),
        ("an unknown side", |b| b["side"] = json!("middle")),
    ];
    for (what, edit) in edits {
        let mut bad = batch.clone();
        edit(&mut bad);
        assert!(validate(&strain, &strain, &bad, what).is_err(), "{what}");
    }
}

#[test]
fn strain_batches_cut_channels_and_match_the_file_payloads() {
    let pass = synthetic_pass(false);
    let batches = strain_batches(&pass, 100);
    let m1l: Vec<_> = batches
        .iter()
        .filter(|b| b.point == "m1" && b.side == Side::Left)
        .collect();
    assert_eq!(
        m1l.iter().map(|b| b.samples.len()).collect::<Vec<_>>(),
        [100, 100, 57]
    );
    assert_eq!(m1l.iter().map(|b| b.seq).collect::<Vec<_>>(), [0, 1, 2]);
    assert_eq!(m1l[1].start_ns, T0 + 10_000_000);
    assert_eq!(m1l[0].topic(), "/strain/m1/left");
    assert!(batches.windows(2).all(|w| w[0].start_ns <= w[1].start_ns));
    // Empty channels have no batches; batch size 0 is treated as 1.
    assert!(!batches
        .iter()
        .any(|b| b.point == "m3" && b.side == Side::Right));
    assert_eq!(strain_batches(&pass, 0).len(), 257 + 101 + 100 + 99 + 1);

    // The file's strain messages are exactly these payloads, as JSON.
    let bytes = write_to_vec(&pass, &WriteOptions::default());
    let file_msgs: Vec<Value> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic.starts_with("/strain/"))
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    let expected: Vec<Value> = batches
        .iter()
        .map(|b| serde_json::to_value(b).unwrap())
        .collect();
    assert_eq!(file_msgs, expected);
    let keys: Vec<&String> = expected[0].as_object().unwrap().keys().collect();
    let mut want = [
        "station",
        "pass_id",
        "point",
        "position_m",
        "side",
        "sample_rate_hz",
        "start_ns",
        "seq",
        "samples",
    ];
    want.sort();
    assert_eq!(keys, want);
}

#[test]
fn a_missing_sample_is_written_as_null_and_read_back_as_nan() {
    let mut pass = synthetic_pass(false);
    pass.channels[1].samples[3] = f64::NAN;
    pass.channels[1].samples[80] = f64::NAN;
    let bytes = write_pass_to(Cursor::new(Vec::new()), &pass, &WriteOptions::default())
        .unwrap()
        .into_inner();
    let back = read_pass_from_bytes(&bytes).unwrap();
    let (a, b) = (&pass.channels[1].samples, &back.channels[1].samples);
    assert_eq!(a.len(), b.len());
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
            "sample {k}"
        );
    }
    assert!(b[3].is_nan() && b[80].is_nan());
    assert!(back.channels[0].samples.iter().all(|v| v.is_finite()));
}

#[test]
fn writing_rejects_what_json_cannot_carry() {
    let mut pass = synthetic_pass(false);
    pass.channels[1].samples[3] = f64::INFINITY;
    let err = write_pass_to(Cursor::new(Vec::new()), &pass, &WriteOptions::default())
        .expect_err("infinite sample");
    assert!(
        matches!(&err, RecordingError::InvalidPass { topic, field, .. }
            if topic == "/strain/m1/right" && field == "samples[3]"),
        "{err}"
    );

    let mut pass = synthetic_pass(true);
    pass.train.speed_mps = f64::INFINITY;
    let err = write_to_vec_err(&pass);
    assert!(matches!(&err, RecordingError::InvalidPass { topic, .. } if topic == "/train"));

    let mut pass = synthetic_pass(false);
    pass.channels[2].point = "m1".to_string();
    pass.channels[2].side = Side::Left;
    let err = write_to_vec_err(&pass);
    assert!(err.to_string().contains("more than one channel"), "{err}");

    let mut pass = synthetic_pass(false);
    pass.channels[0].point = "m/1".to_string();
    assert!(matches!(
        write_to_vec_err(&pass),
        RecordingError::InvalidPass { .. }
    ));

    let opts = WriteOptions {
        batch_samples: 0,
        compression: false,
    };
    let err = write_pass_to(Cursor::new(Vec::new()), &synthetic_pass(false), &opts).unwrap_err();
    assert!(matches!(err, RecordingError::InvalidOptions { .. }));

    // A rejected pass leaves no file behind.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.mcap");
    let mut pass = synthetic_pass(false);
    pass.channels[0].samples[0] = f64::NEG_INFINITY;
    assert!(write_pass(&path, &pass, &WriteOptions::default()).is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

fn write_to_vec_err(pass: &PassRecording) -> RecordingError {
    write_pass_to(Cursor::new(Vec::new()), pass, &WriteOptions::default())
        .expect_err("write should fail")
}

// ----- crafted bad files -----------------------------------------------------------------

/// Copy an MCAP file message by message with the mcap crate, letting `edit` change or drop
/// (return `None`) each message's payload.
fn rewrite(bytes: &[u8], mut edit: impl FnMut(&str, &[u8]) -> Option<Vec<u8>>) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(Cursor::new(Vec::new()))
        .unwrap();
    for msg in mcap::MessageStream::new(bytes).unwrap() {
        let msg = msg.unwrap();
        let Some(data) = edit(&msg.channel.topic, &msg.data) else {
            continue;
        };
        w.write(&mcap::Message {
            channel: msg.channel.clone(),
            sequence: msg.sequence,
            log_time: msg.log_time,
            publish_time: msg.publish_time,
            data: Cow::Owned(data),
        })
        .unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

/// Rewrite with a JSON edit of the messages of `topic` whose `seq` is `seq` (or all, if None).
fn edit_json(
    bytes: &[u8],
    topic: &str,
    seq: Option<u64>,
    mut f: impl FnMut(&mut Value),
) -> Vec<u8> {
    rewrite(bytes, |t, data| {
        if t != topic {
            return Some(data.to_vec());
        }
        let mut v: Value = serde_json::from_slice(data).unwrap();
        if seq.is_none() || v["seq"].as_u64() == seq {
            f(&mut v);
        }
        Some(serde_json::to_vec(&v).unwrap())
    })
}

fn good_file() -> Vec<u8> {
    write_to_vec(
        &synthetic_pass(true),
        &WriteOptions {
            batch_samples: 50,
            compression: true,
        },
    )
}

#[test]
fn unedited_rewrite_still_reads() {
    // Guards the crafting helper: the rewritten copy of a good file is still good.
    let copy = rewrite(&good_file(), |_, d| Some(d.to_vec()));
    assert_bit_identical(&synthetic_pass(true), &read_pass_from_bytes(&copy).unwrap());
}

#[test]
fn rejects_a_non_mcap_file_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("not-a-pass.mcap");
    std::fs::write(&path, "time_s,m1_left\n0,1.5\n").unwrap();
    let err = read_pass(&path).unwrap_err();
    assert!(matches!(err, RecordingError::NotMcap { .. }), "{err:?}");
    assert!(err.to_string().contains("not-a-pass.mcap"), "{err}");

    assert!(matches!(
        read_pass_from_bytes(b""),
        Err(RecordingError::NotMcap { .. })
    ));
    let good = good_file();
    let err = read_pass_from_bytes(&good[..good.len() - 100]).unwrap_err();
    assert!(matches!(err, RecordingError::Truncated { .. }), "{err:?}");

    let missing = read_pass(&dir.path().join("nope.mcap")).unwrap_err();
    assert!(matches!(missing, RecordingError::Io { .. }), "{missing:?}");
}

#[test]
fn rejects_a_file_missing_train() {
    let bad = rewrite(&good_file(), |t, d| (t != "/train").then(|| d.to_vec()));
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(err, RecordingError::MissingTrain { .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("/train"), "{err}");
}

#[test]
fn rejects_a_file_missing_header_or_truth() {
    let bad = rewrite(&good_file(), |t, d| (t != "/pass").then(|| d.to_vec()));
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(err, RecordingError::MissingHeader { .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("/pass"), "{err}");

    let bad = rewrite(&good_file(), |t, d| (t != "/truth").then(|| d.to_vec()));
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(err, RecordingError::MissingTruth { .. }),
        "{err:?}"
    );
}

#[test]
fn rejects_an_unknown_format_version() {
    let bad = edit_json(&good_file(), "/pass", None, |v| {
        v["format"] = json!("railwim.pass/2");
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::UnsupportedVersion { found, .. } if found == "railwim.pass/2"),
        "{err:?}"
    );
}

#[test]
fn rejects_a_batch_with_a_gap() {
    // seq 2 of m1/left starts 10 samples late (1 ms at 10 kHz).
    let bad = edit_json(&good_file(), "/strain/m1/left", Some(2), |v| {
        v["start_ns"] = json!(v["start_ns"].as_u64().unwrap() + 1_000_000);
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::NonContiguous { topic, seq: 2, .. } if topic == "/strain/m1/left"),
        "{err:?}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("/strain/m1/left") && msg.contains("seq 2"),
        "{msg}"
    );
    assert!(msg.contains("gap of 10.000 samples"), "{msg}");

    // Less than half a sample off is tolerated (clock rounding).
    let ok = edit_json(&good_file(), "/strain/m1/left", Some(2), |v| {
        v["start_ns"] = json!(v["start_ns"].as_u64().unwrap() + 49_000);
    });
    assert!(read_pass_from_bytes(&ok).is_ok());
}

#[test]
fn rejects_a_missing_or_duplicated_batch() {
    let bad = rewrite(&good_file(), |t, d| {
        let v: Value = serde_json::from_slice(d).unwrap();
        (t != "/strain/m1/left" || v["seq"] != 1).then(|| d.to_vec())
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::NonContiguous { topic, seq: 1, .. } if topic == "/strain/m1/left"),
        "{err:?}"
    );

    // Drop the last batch: the sequence is fine, the header's sample count is not.
    let bad = rewrite(&good_file(), |t, d| {
        let v: Value = serde_json::from_slice(d).unwrap();
        (t != "/strain/m1/left" || v["seq"] != 5).then(|| d.to_vec())
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::SampleCount { topic, found: 250, expected: 257, .. }
            if topic == "/strain/m1/left"),
        "{err:?}"
    );

    let bad = edit_json(&good_file(), "/strain/m1/right", Some(1), |v| {
        v["seq"] = json!(0);
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(err.to_string().contains("more than once"), "{err}");
}

#[test]
fn rejects_malformed_json_naming_the_topic() {
    let bad = rewrite(&good_file(), |t, d| {
        if t == "/strain/m2/right" {
            Some(d[..d.len() / 2].to_vec())
        } else {
            Some(d.to_vec())
        }
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::MalformedJson { topic, .. } if topic == "/strain/m2/right"),
        "{err:?}"
    );
    assert!(err.to_string().contains("/strain/m2/right"), "{err}");

    let bad = edit_json(&good_file(), "/train", None, |v| {
        v["speed_mps"] = json!("fast");
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::MalformedJson { topic, .. } if topic == "/train"),
        "{err:?}"
    );
    assert!(err.to_string().contains("invalid type"), "{err}");
}

#[test]
fn rejects_a_null_sample() {
    let bad = edit_json(&good_file(), "/strain/m1/right", Some(1), |v| {
        v["samples"][7] = Value::Null;
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::NullSample { topic, seq: 1, index: 7, .. }
            if topic == "/strain/m1/right"),
        "{err:?}"
    );
    assert!(err.to_string().contains("null"), "{err}");
}

#[test]
fn rejects_a_mismatched_sample_rate_or_identity() {
    let bad = edit_json(&good_file(), "/strain/m2/left", Some(1), |v| {
        v["sample_rate_hz"] = json!(5000.0);
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::SampleRateMismatch { topic, seq: 1, .. } if topic == "/strain/m2/left"),
        "{err:?}"
    );

    let bad = edit_json(&good_file(), "/truth", None, |v| {
        v["pass_id"] = json!("another-pass");
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::FieldMismatch { topic, field, .. }
            if topic == "/truth" && field == "pass_id"),
        "{err:?}"
    );
}

#[test]
fn rejects_a_channel_not_in_the_header() {
    let bad = edit_json(&good_file(), "/pass", None, |v| {
        v["channels"].as_array_mut().unwrap().remove(1);
    });
    let err = read_pass_from_bytes(&bad).unwrap_err();
    assert!(
        matches!(&err, RecordingError::UnlistedChannel { topic, .. } if topic == "/strain/m1/right"),
        "{err:?}"
    );
}

#[test]
fn damaged_files_give_errors_not_panics() {
    // Many more flips (tens of thousands) pass too; this many keeps the test fast.
    const FLIPS: usize = 300;
    for compression in [false, true] {
        let good = write_to_vec(
            &synthetic_pass(true),
            &WriteOptions {
                batch_samples: 40,
                compression,
            },
        );
        let step = (good.len() / 150).max(1);
        for cut in (0..good.len()).step_by(step) {
            let r = read_pass_from_bytes(&good[..cut]);
            assert!(r.is_err(), "cut at {cut} of {} read fine", good.len());
        }
        // Flip bytes all over the file: any outcome but a panic is acceptable.
        let mut g = Bits(7);
        for _ in 0..FLIPS {
            let mut bad = good.clone();
            let i = (g.next_u64() % bad.len() as u64) as usize;
            bad[i] ^= 1 << (g.next_u64() % 8);
            let _ = read_pass_from_bytes(&bad);
        }
    }
}

// ----- CSV export ------------------------------------------------------------------------

fn csv_pass() -> PassRecording {
    let mut pass = synthetic_pass(true);
    let ch = |point: &str, side, start, samples: Vec<f64>| StrainChannel {
        point: point.to_string(),
        position_m: 1.0,
        side,
        sample_rate_hz: 10_000.0,
        start_ns: start,
        samples,
    };
    pass.channels = vec![
        ch("m1", Side::Left, T0, vec![1.5, -2.25, 3.0, 0.1 + 0.2]),
        ch("m1", Side::Right, T0, vec![7.0, 8.0]),
        // Starts two samples (200 µs) later and runs one sample past the others.
        ch("m2", Side::Left, T0 + 200_000, vec![-1.0, -0.5, 1e-7]),
    ];
    pass
}

#[test]
fn csv_export_writes_headers_rows_and_padding() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("export");
    let pass = csv_pass();
    write_csv(&out, &pass).unwrap();

    let strain = std::fs::read_to_string(out.join("strain.csv")).unwrap();
    let lines: Vec<&str> = strain.lines().collect();
    assert_eq!(
        lines,
        [
            "time_s,m1_left,m1_right,m2_left",
            "0,1.5,7,",
            "0.0001,-2.25,8,",
            "0.0002,3,,-1",
            "0.0003,0.30000000000000004,,-0.5",
            "0.0004,,,0.0000001",
        ]
    );

    let axles = std::fs::read_to_string(out.join("axles.csv")).unwrap();
    let lines: Vec<&str> = axles.lines().collect();
    assert_eq!(
        lines[0],
        "axle,distance_behind_first_m,vehicle,left_n,right_n,mean_n,initial_position_m"
    );
    assert_eq!(lines.len(), 1 + pass.train.axle_count());
    let truth = pass.truth.as_ref().unwrap();
    let a1 = &truth.axles[1];
    assert_eq!(
        lines[2],
        format!(
            "1,2.5,0,{},{},{},{}",
            a1.left_n,
            a1.right_n,
            a1.mean_wheel_load_n(),
            a1.initial_position_m
        )
    );

    let train: TrainPayload =
        serde_json::from_str(&std::fs::read_to_string(out.join("train.json")).unwrap()).unwrap();
    assert_eq!(train.train, pass.train);
    assert_eq!(train.station, pass.station);
}

#[test]
fn csv_export_without_truth_and_with_mixed_rates() {
    let dir = tempfile::tempdir().unwrap();
    let mut pass = csv_pass();
    pass.truth = None;
    write_csv(dir.path(), &pass).unwrap();
    let axles = std::fs::read_to_string(dir.path().join("axles.csv")).unwrap();
    assert_eq!(
        axles,
        "axle,distance_behind_first_m\n0,0\n1,2.5\n2,17.5\n3,20\n4,0.3333333333333333\n"
    );

    pass.channels[2].sample_rate_hz = 5_000.0;
    let err = write_csv(dir.path(), &pass).unwrap_err();
    assert!(
        matches!(&err, CsvError::NoCommonTimeBase { channel, .. } if channel == "m2_left"),
        "{err:?}"
    );
}
