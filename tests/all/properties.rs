//! Property tests of every parser that takes input from outside: the strain-batch and
//! axle-message decoders, the pass assembler behind them, the MCAP reader, the time and
//! listing parameters, and the configuration overrides. For any input: no panic, and a
//! refusal that names what it refuses.
//!
//! CI runs each property on `PROPTEST_CASES` inputs (256 by default, a few seconds); a
//! longer fuzz-style run is
//! `PROPTEST_CASES=200000 cargo test --release --test all properties::`.

use proptest::prelude::*;
use railwim::io::recording::{read_pass_from_bytes, write_pass_to, WriteOptions};
use railwim::layout::LayoutSection;
use railwim::pass::{Direction, Side, TrainMessage};
use railwim::service::bus::{decode_strain, decode_train, PayloadError};
use railwim::service::config::StationConfig;
use railwim::station::passes::{PassAssembler, PassSection};
use zenoh::bytes::Encoding;

use crate::common::fixture;

fn json() -> Encoding {
    Encoding::APPLICATION_JSON
}

/// Numbers as an amplifier or a hostile peer may send them, in JSON.
fn number() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<f64>().prop_map(|v| if v.is_finite() {
            format!("{v:?}")
        } else {
            "1e999".into()
        }),
        any::<u64>().prop_map(|v| v.to_string()),
        any::<i64>().prop_map(|v| v.to_string()),
        Just("null".to_string()),
        Just("\"1.5\"".to_string()),
        Just("-0".to_string()),
        Just("1e-400".to_string()),
    ]
}

/// A strain batch of fields that may be missing, of the wrong type or out of range.
fn batch() -> impl Strategy<Value = String> {
    (
        number(),
        number(),
        prop::collection::vec(number(), 0..40),
        any::<bool>(),
    )
        .prop_map(|(rate, start, samples, point)| {
            let point = if point { r#""point": "m1","# } else { "" };
            format!(
                r#"{{{point} "sample_rate_hz": {rate}, "start_ns": {start}, "samples": [{}]}}"#,
                samples.join(",")
            )
        })
}

/// An axle message with any numbers in it.
fn train() -> impl Strategy<Value = String> {
    (
        number(),
        number(),
        number(),
        prop::collection::vec(number(), 0..8),
        prop::option::of(prop::collection::vec(number(), 0..8)),
    )
        .prop_map(|(speed, reference, first, distances, times)| {
            let times = times.map_or(String::new(), |t| {
                format!(r#", "axle_times_ns": [{}]"#, t.join(","))
            });
            format!(
                r#"{{"train_id": "t", "speed_mps": {speed}, "direction": "up",
                   "reference_position_m": {reference}, "first_axle_time_ns": {first},
                   "axle_distances_m": [{}]{times}}}"#,
                distances.join(",")
            )
        })
}

fn named(e: &PayloadError) -> bool {
    !e.to_string().trim().is_empty()
}

const NOW: u64 = 1_797_000_000_000_000_000;

proptest! {
    #[test]
    fn any_bytes_on_a_strain_key_are_decoded_or_refused_by_name(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
        if let Err(e) = decode_strain(&json(), &bytes, "demo", "m1", Side::Left) {
            prop_assert!(named(&e));
        }
    }

    #[test]
    fn any_strain_batch_reaches_the_assembler_without_a_panic(text in batch()) {
        match decode_strain(&json(), text.as_bytes(), "demo", "m1", Side::Left) {
            Err(e) => prop_assert!(named(&e), "{text}"),
            Ok(b) => {
                let mut asm = PassAssembler::new("demo", &LayoutSection::default(), &PassSection::default(), 60.0, 60.0);
                if let Err(e) = asm.push_strain("m1", Side::Left, b.start_ns, b.sample_rate_hz, &b.samples, NOW) {
                    prop_assert!(!e.to_string().is_empty());
                }
                asm.poll(NOW);
            }
        }
    }

    #[test]
    fn any_bytes_on_the_train_key_are_decoded_or_refused_by_name(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
        if let Err(e) = decode_train(&json(), &bytes, "demo") {
            prop_assert!(named(&e));
        }
    }

    #[test]
    fn any_axle_message_reaches_the_assembler_without_a_panic(text in train()) {
        match decode_train(&json(), text.as_bytes(), "demo") {
            Err(e) => prop_assert!(named(&e), "{text}"),
            Ok(msg) => {
                let mut asm = PassAssembler::new("demo", &LayoutSection::default(), &PassSection::default(), 60.0, 60.0);
                if let Err(e) = asm.push_train(msg, NOW) {
                    prop_assert!(!e.to_string().is_empty());
                }
                asm.poll(NOW);
                asm.flush();
            }
        }
    }

    #[test]
    fn a_damaged_recording_is_read_or_refused_by_name(
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in prop::option::of(any::<prop::sample::Index>()),
    ) {
        let mut bytes = recording().to_vec();
        for (at, v) in edits {
            let k = at.index(bytes.len());
            bytes[k] = v;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        if let Err(e) = read_pass_from_bytes(&bytes) {
            prop_assert!(!e.to_string().is_empty());
        }
    }

    #[test]
    fn any_bytes_are_read_as_a_recording_or_refused_by_name(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        let mut b = b"\x89MCAP0\r\n".to_vec();
        b.extend(bytes);
        if let Err(e) = read_pass_from_bytes(&b) {
            prop_assert!(!e.to_string().is_empty());
        }
    }

    #[test]
    fn any_time_text_parses_or_is_refused_by_name(text in "\\PC{0,40}", rfc in "[0-9]{4}-[0-9]{2}-[0-9]{2}[T ][0-9]{2}:[0-9]{2}:[0-9]{2}(\\.[0-9]{1,12})?(Z|z|[+-][0-9]{2}:[0-9]{2})?") {
        for t in [&text, &rfc] {
            if let Err(e) = railwim::service::params::parse_time(t) {
                prop_assert!(!e.is_empty());
            }
        }
    }

    #[test]
    fn any_listing_parameters_parse_or_are_refused_by_name(
        pairs in prop::collection::vec(("(since|until|limit|lmit|x)", "\\PC{0,24}"), 0..5)
    ) {
        let pairs: Vec<(String, String)> = pairs;
        match railwim::service::params::listing(&pairs, &["since", "until", "limit"], 100) {
            Ok(l) => prop_assert!((1..=1000).contains(&l.limit)),
            Err(e) => prop_assert!(
                pairs.iter().any(|(k, _)| e.contains(&format!("`{k}`"))) || e.contains("`until`"),
                "{e}"
            ),
        }
    }

    #[test]
    fn any_environment_override_is_taken_or_refused_naming_the_variable(
        keys in prop::collection::vec("[A-Za-z_]{0,12}", 1..4),
        value in "\\PC{0,24}",
    ) {
        let var = format!("RAILWIM__{}", keys.join("__"));
        let env = vec![(var.clone(), value.clone())];
        if let Err(e) = StationConfig::load_files::<&str>(&[], env) {
            let e = e.to_string();
            let key = keys.last().map(|k| k.to_ascii_lowercase()).unwrap_or_default();
            prop_assert!(e.contains(&var) || e.contains(&key) || e.contains("station configuration"), "{var}={value}: {e}");
        }
    }
}

/// Any axle message that decodes: every number anything a float or an integer can be.
fn decoded_train() -> impl Strategy<Value = TrainMessage> {
    let speed = prop_oneof![any::<f64>(), 0.0..200.0, Just(1e6)];
    let t = prop_oneof![
        any::<u64>(),
        (NOW - 700_000_000_000)..(NOW + 70_000_000_000)
    ];
    (
        speed.clone(),
        -1e3..1e3f64,
        t.clone(),
        prop::collection::vec(prop_oneof![any::<f64>(), 0.0..400.0], 0..12),
        prop::option::of(prop::collection::vec(t, 0..12)),
        prop::option::of(prop::collection::vec(speed, 0..12)),
        any::<bool>(),
    )
        .prop_map(
            |(speed, reference, first, distances, times, speeds, up)| TrainMessage {
                train_id: "t".into(),
                speed_mps: speed,
                direction: if up { Direction::Up } else { Direction::Down },
                reference_position_m: reference,
                first_axle_time_ns: first,
                axle_distances_m: distances,
                axle_times_ns: times,
                axle_speeds_mps: speeds,
                vehicles: None,
                detectors: None,
            },
        )
}

proptest! {
    #[test]
    fn any_decoded_input_drives_the_assembler_without_a_panic(
        trains in prop::collection::vec(decoded_train(), 0..3),
        batches in prop::collection::vec((
            prop_oneof![Just(1000.0), Just(999.0), any::<f64>()],
            (NOW - 200_000_000_000)..(NOW + 80_000_000_000),
            prop::collection::vec(prop_oneof![any::<f64>(), -100.0..100.0], 0..3000),
        ), 0..6),
    ) {
        let mut asm = PassAssembler::new("demo", &LayoutSection::default(), &PassSection::default(), 60.0, 60.0);
        for t in trains {
            if let Err(e) = asm.push_train(t, NOW) {
                prop_assert!(!e.to_string().is_empty());
            }
        }
        for (rate, start, samples) in batches {
            if let Err(e) = asm.push_strain("m1", Side::Left, start, rate, &samples, NOW) {
                prop_assert!(!e.to_string().is_empty());
            }
        }
        asm.poll(NOW + 80_000_000_000);
        asm.flush();
    }
}

/// A small station recording to damage.
fn recording() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| {
        let mut pass =
            railwim::io::recording::read_pass(&fixture("passes/benchmark.mcap")).unwrap();
        for c in &mut pass.channels {
            c.samples.truncate(300);
        }
        let opts = WriteOptions {
            batch_samples: 100,
            compression: false,
        };
        write_pass_to(std::io::Cursor::new(Vec::new()), &pass, &opts)
            .unwrap()
            .into_inner()
    })
}
