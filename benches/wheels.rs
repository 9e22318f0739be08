//! Wheel-condition sweep (`cargo bench --bench wheels`, #17): `railwim::wheel_campaign`
//! (as `railwim wheel-campaign` runs it) over the demo's flat wagon
//! (`fixtures/trains/flat-wagon.toml`, Sgns wheelsets as the flat map's reference wagon)
//! on the wheel-condition site (nine points, 10 kHz behind 1.5 kHz) with the Table 6
//! noise: a fresh flat of each length on axle 11 left (0 mm: round), at each speed,
//! loaded (60 t payloads) and empty, on the shipped flat map (built on the first run into
//! `target/wheels-bench/`). Per pass it prints whether the flat was found on the map, its
//! length and uncertainty, the flat wheel's peak against the truth through the chain, and
//! the defect-free wheels given a flat or a wheel alarm.
//!
//! `RAILWIM_BENCH_FLATS_MM`, `RAILWIM_BENCH_SPEEDS`, `RAILWIM_BENCH_PAYLOADS_T` and
//! `RAILWIM_BENCH_SEEDS` (comma-separated) set the grid; defaults 0,20,30,40,60,80,100 ×
//! 10,20,30 × 60,0 × 1,2.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use railwim::estimate::basis::{BasisBank, BasisParams};
use railwim::estimate::flat_map::{FlatMap, FlatMapSpec};
use railwim::layout::Layout;
use railwim::model::vehicle::TrainSpec;
use railwim::station::alarms::AlarmConfig;
use railwim::wheel_campaign::{run, WarningLevels, WheelCampaignSpec};

fn root(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn list<T: std::str::FromStr>(name: &str, default: &str) -> Vec<T> {
    std::env::var(name)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .map(|v| v.trim().parse().unwrap_or_else(|_| panic!("{name}: {v}")))
        .collect()
}

/// The bank and map, kept between runs.
fn station(layout: &Layout) -> BasisBank {
    let dir = root("target/wheels-bench");
    std::fs::create_dir_all(&dir).expect("bench directory");
    let params = BasisParams {
        speed_min: 5.0,
        speed_max: 40.0,
        speeds: 36,
        ..BasisParams::default()
    };
    let bank_path = dir.join("basis.bank");
    let bank = match BasisBank::load(&bank_path) {
        Ok(b) if b.check(&params, &layout.positions()).is_ok() => b,
        _ => {
            let b = BasisBank::build(&params, &layout.positions(), &|_| {}).expect("bank");
            b.save(&bank_path).expect("bank saved");
            b
        }
    };
    let spec = FlatMapSpec::default();
    let map_path = dir.join("flat.map");
    let map = FlatMap::load(&map_path, &spec, &params.track, &params.mesh).unwrap_or_else(|_| {
        let t = Instant::now();
        let m = FlatMap::build(&spec, &params.track, &params.mesh).expect("flat map");
        println!("flat map built in {:.1} s", t.elapsed().as_secs_f64());
        m.save(&map_path).expect("map saved");
        m
    });
    bank.flats.set(Arc::new(map));
    bank
}

fn main() {
    let layout = Layout::load(&root("fixtures/layouts/wheel-condition.toml")).expect("layout");
    let bank = station(&layout);
    let train = TrainSpec::load(&root("fixtures/trains/flat-wagon.toml")).expect("train");
    let spec = WheelCampaignSpec {
        flats_mm: list("RAILWIM_BENCH_FLATS_MM", "0,20,30,40,60,80,100"),
        speeds: list("RAILWIM_BENCH_SPEEDS", "10,20,30"),
        payloads_t: list("RAILWIM_BENCH_PAYLOADS_T", "60,0"),
        seeds: list("RAILWIM_BENCH_SEEDS", "1,2"),
        noise: true,
        rate: 10_000.0,
        cutoff: 1500.0,
        vehicle: 2,
        forces: Default::default(),
    };
    let a = AlarmConfig::default();
    let levels = WarningLevels {
        impact_kn: a.wheel_impact_warning_kn,
        dynamic_ratio: a.dynamic_ratio_warning,
        flat_mm: a.flat_length_warning_mm,
    };
    println!("| flat | speed | load | seed | found | length | peak against truth | round wheels with a flat / an alarm | estimate |");
    println!("|---|---|---|---|---|---|---|---|---|");
    run(&bank, &layout, &train, &spec, &levels, &mut |p| {
        let (found, length) = match (p.length_mm, p.length_u_mm) {
            (Some(l), Some(u)) => ("yes", format!("{l:.1} ± {u:.1} mm")),
            _ => ("no", String::new()),
        };
        println!(
            "| {} mm | {} m/s | {} t | {} | {found} | {length} | {:.1} against {:.1} kN ({:+.1} %) | {} / {} of {} | {:.0} ms |",
            p.flat_mm,
            p.speed_mps,
            p.payload_t,
            p.seed,
            p.peak_kn,
            p.true_peak_kn,
            100.0 * (p.peak_kn / p.true_peak_kn - 1.0),
            p.round_with_flat,
            p.round_with_alarm,
            p.round_wheels,
            p.estimate_ms
        );
    })
    .expect("the sweep");
}
