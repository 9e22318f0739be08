//! The measurement chain (`railwim::model::measurement`): the Butterworth low-pass against
//! scipy's published coefficients, its initial states, and the uniform random streams.

use railwim::model::measurement::{
    add_strain_noise, position_errors, Butterworth2, Disturbances, FilterStart, Uniform,
};

use crate::common::rel_err;

fn assert_rel(label: &str, got: f64, want: f64, tol: f64) {
    let e = if want == 0.0 {
        got.abs()
    } else {
        rel_err(got, want)
    };
    assert!(
        e <= tol,
        "{label}: got {got:.17e}, want {want:.17e} (relative error {e:.3e} > {tol:.0e})"
    );
}

/// |H(e^{jω})| of a biquad at normalised frequency `w` (fraction of Nyquist).
fn gain_at(f: &Butterworth2, w: f64) -> f64 {
    let om = std::f64::consts::PI * w;
    // Σ c_k e^{-jkω}
    let eval = |c: &[f64; 3]| {
        let re: f64 = (0..3).map(|k| c[k] * (k as f64 * om).cos()).sum();
        let im: f64 = (0..3).map(|k| -c[k] * (k as f64 * om).sin()).sum();
        (re * re + im * im).sqrt()
    };
    eval(&f.b) / eval(&f.a)
}

// The reference values are scipy's output as printed (17 significant digits).
#[test]
#[allow(clippy::excessive_precision)]
fn butterworth_matches_scipy_wn_0_2() {
    // scipy.signal.butter(2, 0.2)
    let f = Butterworth2::new(0.2).expect("valid Wn");
    let b = [
        0.067455273889071896,
        0.13491054777814379,
        0.067455273889071896,
    ];
    let a = [1.0, -1.1429805025399011, 0.41280159809618877];
    for (k, (got, want)) in f.b.iter().zip(&b).enumerate() {
        assert_rel(&format!("b[{k}]"), *got, *want, 1e-15);
    }
    for (k, (got, want)) in f.a.iter().zip(&a).enumerate() {
        assert_rel(&format!("a[{k}]"), *got, *want, 1e-15);
    }
}

#[test]
fn butterworth_step_response_matches_lfilter() {
    // scipy.signal.lfilter(b, a, np.ones(N)) with (b, a) = butter(2, 0.2)
    let f = Butterworth2::new(0.2).unwrap();
    let y = f.apply(&[1.0; 64], FilterStart::Zero);
    assert_eq!(y.len(), 64);
    let want = [
        0.0674552739,
        0.2794658845,
        0.5613995078,
        0.7961258234,
        0.9480307753,
    ];
    for (k, (&g, &w)) in y.iter().zip(&want).enumerate() {
        assert!((g - w).abs() < 1e-9, "y[{k}] = {g:.12}, want {w}");
    }
    // ... and settles on the DC gain.
    assert!((y[63] - 1.0).abs() < 1e-9, "y[63] = {}", y[63]);
}

#[test]
#[allow(clippy::excessive_precision)]
fn butterworth_low_pass_20_hz_at_10_khz() {
    // scipy.signal.butter(2, 20 / 5000)
    let f = Butterworth2::low_pass(20.0, 10_000.0).expect("valid cut-off");
    let b0 = 3.9130205399144341e-05;
    assert_rel("b[0]", f.b[0], b0, 1e-12);
    assert_rel("b[1]", f.b[1], 2.0 * b0, 1e-12);
    assert_rel("b[2]", f.b[2], b0, 1e-12);
    let a = [1.0, -1.9822289297925284, 0.98238545061412508];
    for (k, (got, want)) in f.a.iter().zip(&a).enumerate() {
        assert_rel(&format!("a[{k}]"), *got, *want, 1e-12);
    }
    // Same design as the normalised form.
    assert_eq!(Some(f), Butterworth2::new(0.004));
}

#[test]
fn butterworth_dc_gain_is_one_and_cutoff_is_minus_3_db() {
    for wn in [0.001, 0.004, 0.04, 0.2, 0.5, 0.9, 0.999] {
        let f = Butterworth2::new(wn).unwrap();
        let dc = f.b.iter().sum::<f64>() / f.a.iter().sum::<f64>();
        assert!((dc - 1.0).abs() < 1e-9, "Wn = {wn}: DC gain {dc}");
        assert!((gain_at(&f, 0.0) - 1.0).abs() < 1e-9);
        let g = gain_at(&f, wn);
        assert!(
            (g - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-9,
            "Wn = {wn}: gain at cut-off {g}"
        );
        // Monotone low-pass: attenuates above the cut-off.
        if wn < 0.5 {
            assert!(gain_at(&f, 2.0 * wn) < g);
        }
    }
}

#[test]
fn butterworth_steady_state_start_on_constant_input() {
    for (wn, c) in [(0.2, 7.5), (0.004, -123.25), (0.9, 1e-6)] {
        let f = Butterworth2::new(wn).unwrap();
        let y = f.apply(&[c; 500], FilterStart::SteadyState);
        for (k, &v) in y.iter().enumerate() {
            assert!(
                (v - c).abs() <= 1e-12 * c.abs(),
                "Wn = {wn}: y[{k}] = {v}, want {c}"
            );
        }
        // The zero start, in contrast, does not begin at the constant.
        let z = f.apply(&[c; 3], FilterStart::Zero);
        assert!((z[0] - c).abs() > 1e-3 * c.abs());
    }
    // Empty input is fine either way.
    let f = Butterworth2::new(0.2).unwrap();
    assert!(f.apply(&[], FilterStart::SteadyState).is_empty());
    assert!(f.apply(&[], FilterStart::Zero).is_empty());
}

#[test]
fn butterworth_is_linear_and_causal() {
    let f = Butterworth2::new(0.1).unwrap();
    let x: Vec<f64> = (0..200).map(|k| ((k * 37 % 101) as f64) - 50.0).collect();
    let y = f.apply(&x, FilterStart::Zero);
    // Causal: changing the tail does not change the head.
    let mut x2 = x.clone();
    for v in &mut x2[100..] {
        *v = 0.0;
    }
    let y2 = f.apply(&x2, FilterStart::Zero);
    assert_eq!(y[..100], y2[..100]);
    // Linear (zero state): f(3x) = 3 f(x).
    let x3: Vec<f64> = x.iter().map(|v| 3.0 * v).collect();
    let y3 = f.apply(&x3, FilterStart::Zero);
    for (a, b) in y.iter().zip(&y3) {
        assert!((3.0 * a - b).abs() <= 1e-12 * b.abs().max(1.0));
    }
}

#[test]
fn butterworth_rejects_invalid_cutoff() {
    for wn in [
        0.0,
        1.0,
        -0.2,
        1.5,
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ] {
        assert_eq!(Butterworth2::new(wn), None, "Wn = {wn}");
    }
    assert_eq!(Butterworth2::low_pass(500.0, 1000.0), None);
    assert_eq!(Butterworth2::low_pass(600.0, 1000.0), None);
    assert_eq!(Butterworth2::low_pass(20.0, 0.0), None);
    assert_eq!(Butterworth2::low_pass(20.0, -1000.0), None);
}

fn draws(seed: u64, stream: u64, n: usize) -> Vec<f64> {
    let mut u = Uniform::new(seed, stream);
    (0..n).map(|_| u.unit()).collect()
}

#[test]
fn uniform_streams_are_reproducible_and_independent() {
    let a = draws(42, 7, 1000);
    assert_eq!(a, draws(42, 7, 1000), "same seed and stream");
    let other_stream = draws(42, 8, 1000);
    let other_seed = draws(43, 7, 1000);
    assert_ne!(a, other_stream, "different stream");
    assert_ne!(a, other_seed, "different seed");
    // Not merely shifted copies: hardly any value in common.
    let common = a.iter().filter(|v| other_stream.contains(v)).count();
    assert!(common < 5, "{common} values shared between streams");
    assert!(a.iter().all(|&v| (0.0..1.0).contains(&v)));
}

#[test]
fn uniform_centred_range_and_mean() {
    let n = 100_000;
    for (mean, amp) in [(0.0, 1.0), (3.0, 2.0), (1e-6, 2.5e-5), (-40.0, 0.5)] {
        let mut u = Uniform::new(9, 3);
        let x: Vec<f64> = (0..n).map(|_| u.centred(mean, amp)).collect();
        let (lo, hi) = (mean - 0.5 * amp, mean + 0.5 * amp);
        let slack = 1e-12 * (mean.abs() + amp);
        for &v in &x {
            assert!(
                v >= lo - slack && v <= hi + slack,
                "{v} outside {mean} ± {amp}/2"
            );
        }
        let m = x.iter().sum::<f64>() / n as f64;
        let se = amp / 12f64.sqrt() / (n as f64).sqrt();
        assert!(
            (m - mean).abs() < 4.0 * se,
            "U[{mean}, {amp}/2]: sample mean {m}, {:.2} standard errors off",
            (m - mean) / se
        );
        // The spread is that of a uniform distribution, not a narrower one.
        let var = x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (n - 1) as f64;
        let want = amp * amp / 12.0;
        eprintln!(
            "U[{mean}, {amp}/2]: variance off by {:.2e}",
            rel_err(var, want)
        );
        assert!(rel_err(var, want) < 0.02, "variance {var}, want {want}");
    }
}

#[test]
fn noise_helpers_use_the_given_stream() {
    let d = Disturbances::default();
    let mut x = vec![10.0; 300];
    add_strain_noise(&mut x, &d, &mut Uniform::new(5, 1001));
    let mut u = Uniform::new(5, 1001);
    for (k, &v) in x.iter().enumerate() {
        let want = 10.0 + u.centred(d.strain_mean, d.strain_amplitude);
        assert_eq!(v, want, "sample {k}");
    }
    let e = position_errors(12, &d, &mut Uniform::new(5, 1));
    assert_eq!(e.len(), 12);
    for &v in &e {
        assert!(v >= d.position_mean - 0.5 * d.position_amplitude);
        assert!(v <= d.position_mean + 0.5 * d.position_amplitude);
    }
    assert_eq!(e, position_errors(12, &d, &mut Uniform::new(5, 1)));
}
