//! The basis bank: elementary functions of the fictitious load against direct simulation.

use railwim::estimate::basis::{parameter_hash, BankFileError, BasisBank, BasisParams};
use railwim::model::track::{Mesh, Track};

use crate::common::fictitious_strain;

/// One small bank shared by the tests (built once).
fn small_bank() -> &'static BasisBank {
    static BANK: std::sync::OnceLock<BasisBank> = std::sync::OnceLock::new();
    BANK.get_or_init(build_small_bank)
}

fn build_small_bank() -> BasisBank {
    let params = BasisParams {
        speed_min: 10.0,
        speed_max: 20.0,
        speeds: 3,
        before: 3.0,
        after: 3.0,
        dt_max: 5e-5,
        ..BasisParams::default()
    };
    BasisBank::build(&params, &[60.3, 65.1], &|_| {}).expect("bank")
}

/// Strain (µε) at `point` with the fictitious load at `point + rel`, simulated directly.
fn direct(params: &BasisParams, point: f64, speed: f64, rel: &[f64]) -> Vec<f64> {
    let tp = params.track.covering(40.0, 85.0);
    let track =
        Track::assemble(&tp, Mesh::build(&tp, &params.mesh, &[60.3, 65.1]).unwrap()).unwrap();
    let start = point - 3.0 - 8.0;
    let rate = 20_000.0;
    let strain = fictitious_strain(
        &track,
        point,
        start,
        speed,
        14.0 / speed,
        rate,
        params.dt_max,
    );
    rel.iter()
        .map(|r| {
            let t = (point + r - start) / speed;
            let f = t * rate;
            let i = f.floor() as usize;
            let w = f - i as f64;
            1e6 * ((1.0 - w) * strain[i] + w * strain[i + 1])
        })
        .collect()
}

#[test]
fn bank_reproduces_the_fictitious_load_at_grid_and_between_grid_speeds() {
    let bank = small_bank();
    assert_eq!(bank.speeds, vec![10.0, 15.0, 20.0]);
    let rel = [-1.0, -0.3, -0.05, 0.0, 0.02, 0.05, 0.3, 1.0];
    // At a grid speed the bank is the simulation itself (up to sampling).
    let want = direct(&bank.params, 60.3, 15.0, &rel);
    for (r, w) in rel.iter().zip(&want) {
        let got = bank.eval(0, 15.0, *r).unwrap();
        eprintln!(
            "grid speed, rel {r}: |bank - direct| {:.4} µε",
            (got - w).abs()
        );
        assert!((got - w).abs() < 0.008, "rel {r}: bank {got} vs direct {w}");
    }
    // Peak near the point, of the size the model gives for N_f = 65 kN at mid-bay.
    let peak = bank.eval(0, 15.0, 0.02).unwrap();
    assert!(peak > 140.0 && peak < 160.0, "{peak}");
    // Between grid speeds, linear interpolation is close to the direct simulation.
    let want = direct(&bank.params, 65.1, 12.5, &rel);
    for (r, w) in rel.iter().zip(&want) {
        let got = bank.eval(1, 12.5, *r).unwrap();
        eprintln!(
            "12.5 m/s, rel {r}: |bank - direct| {:.4} µε",
            (got - w).abs()
        );
        assert!(
            (got - w).abs() < 0.3,
            "rel {r}: bank {got} vs direct {w} at 12.5 m/s"
        );
    }
    // Outside the speed range: a clear error.
    assert!(bank.eval(0, 25.0, 0.0).is_err());
    // About 3 m from the point the function has died out to under 1 % of its peak (the
    // wake behind the load, from the Rayleigh and sleeper damping, is the larger side).
    for rel in [-2.9, 2.9] {
        let far = bank.eval(0, 15.0, rel).unwrap();
        eprintln!("rel {rel}: {:.5} of the peak", far.abs() / peak);
        assert!(far.abs() < 0.01 * peak, "rel {rel}: {far} µε");
    }
}

#[test]
fn hash_tracks_every_parameter_and_point() {
    let p = BasisParams::default();
    let h = parameter_hash(&p, &[60.3, 65.1]);
    assert_eq!(h, parameter_hash(&p.clone(), &[60.3, 65.1]));
    let mut q = p.clone();
    q.track.sleeper_stiffness *= 1.01;
    assert_ne!(h, parameter_hash(&q, &[60.3, 65.1]));
    let mut q = p.clone();
    q.fictitious.damping += 1.0;
    assert_ne!(h, parameter_hash(&q, &[60.3, 65.1]));
    assert_ne!(h, parameter_hash(&p, &[60.3, 65.7]));
}

#[test]
fn bank_file_round_trips_and_refuses_damage_and_other_parameters() {
    let bank = small_bank();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bank.rwb");
    bank.save(&path).unwrap();
    let back = BasisBank::load(&path).unwrap();
    assert_eq!(&back, bank);
    // Same parameters: accepted. A different tuning parameter: refused, naming it.
    back.check(&bank.params, &bank.points).unwrap();
    let mut other = bank.params.clone();
    other.track.sleeper_stiffness = 5.5e7;
    match back.check(&other, &bank.points) {
        Err(BankFileError::Mismatch { parameter, .. }) => {
            assert_eq!(parameter, "track.sleeper_stiffness")
        }
        r => panic!("expected a mismatch, got {r:?}"),
    }
    let err = back
        .check(&bank.params, &[60.3, 65.7])
        .unwrap_err()
        .to_string();
    assert!(err.contains("measure point positions"), "{err}");
    // Damage: a truncated file, a flipped header byte, something else entirely.
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.rwb");
    std::fs::write(&cut, &bytes[..bytes.len() - 8]).unwrap();
    assert!(matches!(
        BasisBank::load(&cut),
        Err(BankFileError::Corrupt { .. })
    ));
    let mut flipped = bytes.clone();
    let at = 16 + 20;
    flipped[at] ^= 0x01;
    let f = dir.path().join("flipped.rwb");
    std::fs::write(&f, &flipped).unwrap();
    assert!(BasisBank::load(&f).is_err());
    // In the strain values, which the parameter hash does not cover: four bytes flipped
    // (a sign and exponent bit each, still finite), and a block of zeros.
    let data = bytes.len() - 8 * bank.strain.len() - 8;
    let mut signs = bytes.clone();
    (0..4).for_each(|k| signs[data + 8 * k + 7] ^= 0x80);
    let mut zeroed = bytes.clone();
    zeroed[data + 64..data + 64 + 4096].fill(0);
    for damaged in [signs, zeroed] {
        std::fs::write(&f, &damaged).unwrap();
        match BasisBank::load(&f) {
            Err(BankFileError::Corrupt { why, .. }) => assert!(why.contains("checksum"), "{why}"),
            r => panic!("a damaged bank loaded: {:?}", r.map(|b| b.hash)),
        }
    }
    let other_file = dir.path().join("other.rwb");
    std::fs::write(&other_file, b"PAR1 not a bank").unwrap();
    assert!(matches!(
        BasisBank::load(&other_file),
        Err(BankFileError::NotABank { .. })
    ));
    assert!(matches!(
        BasisBank::load(&dir.path().join("missing.rwb")),
        Err(BankFileError::Io { .. })
    ));
}
