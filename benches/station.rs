//! Station load bench (`cargo bench --bench station`): a real `railwim serve` process
//! with 9 measure points × 2 rails at 10 kHz, fed in real time over Zenoh on loopback by
//! this process as the amplifiers and the wheel detector would, with a simulated train
//! every few seconds. It prints:
//! - the station's CPU use (utime + stime of the `railwim serve` process over the run,
//!   from /proc), in cores;
//! - the samples it took in per second, and any input it dropped or rejected;
//! - per pass, the latency from the moment the last axle is the close margin past the
//!   last measure point (the window's end, which the amplifiers publish in the batch
//!   holding it) to the pass message arriving here, and the station's own latency (pass
//!   complete to result published, its `railwim_pass_latency_seconds`).
//!
//! - the station's resident memory (VmRSS) once the first pass is out and at the end,
//!   with its range in between, sampled every 5 s; and the counters at both times.
//!
//! `RAILWIM_BENCH_SECONDS` sets the streaming time (default 40 s), `RAILWIM_BENCH_RATE`
//! the sample rate (default 10000 Hz), `RAILWIM_BENCH_LAYOUT` the layout (default
//! `nine-point`; `two-point` with 1000 Hz is the paper's validation station) and
//! `RAILWIM_BENCH_TRAIN_EVERY_S` the time from one train's start to the next (default:
//! 3 s after the previous pass). `RAILWIM_BENCH_WHEELS=1` makes it a wheel-condition site
//! (#17): a 1.5 kHz chain, every wheel's force fitted on each pass, and the demo's flat
//! wagon as the train. The soak of #12 is
//! `RAILWIM_BENCH_SECONDS=600 RAILWIM_BENCH_TRAIN_EVERY_S=20 cargo bench --bench station`.
//! The station runs its default `max_pass_s` (600 s), so its history is the full size.

use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use railwim::model::measurement::{Disturbances, Uniform};
use railwim::model::simulate::{simulate, SimulationSpec};
use railwim::model::vehicle::TrainSpec;
use railwim::pass::PassRecording;
use railwim::service::bus;
use railwim::service::bus::ZenohSection;
use railwim::service::config::StationConfig;
use railwim::service::demo::{self, restamp};
use railwim::service::now_ns;
use railwim::station::result::PassResult;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn http_get(port: u16, path: &str) -> Option<String> {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    out.split_once("\r\n\r\n").map(|(_, b)| b.to_string())
}

/// utime + stime of a process, s.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields 14 and 15 of stat (utime, stime), counted after the ')' from field 3.
    (ticks(11) + ticks(12)) / 100.0
}

/// Resident memory of a process, MiB.
fn rss_mib(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// The counters a soak compares at its start and end.
fn counters(metrics: &str) -> String {
    [
        "railwim_samples_in_total",
        "railwim_input_dropped_total",
        "railwim_messages_rejected_total",
        "railwim_passes_total",
        "railwim_output_failures_total",
        "railwim_results_lost_total",
    ]
    .iter()
    .map(|n| {
        format!(
            "{}={}",
            n.trim_start_matches("railwim_"),
            metric(metrics, n)
        )
    })
    .collect::<Vec<_>>()
    .join(" ")
}

/// The `q` quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| l.split([' ', '{']).next() == Some(name))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

fn main() {
    let seconds: f64 = std::env::var("RAILWIM_BENCH_SECONDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(40.0);
    let rate: f64 = std::env::var("RAILWIM_BENCH_RATE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000.0);
    let dir = tempfile::tempdir().unwrap();
    let (zport, hport) = (free_port(), free_port());
    let endpoint = format!("tcp/127.0.0.1:{zport}");

    // The station: nine points at `rate`, a bank over 10–20 m/s (the bench's speeds).
    let layout_name = std::env::var("RAILWIM_BENCH_LAYOUT").unwrap_or_else(|_| "nine-point".into());
    let layout = railwim::layout::Layout::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(format!("fixtures/layouts/{layout_name}.toml")),
    )
    .unwrap();
    let mut config = StationConfig::default();
    config.station.id = "bench".into();
    config.zenoh.listen = vec![endpoint.clone()];
    config.http.bind = format!("127.0.0.1:{hport}");
    config.data.dir = dir.path().join("data").display().to_string();
    config.layout.sample_rate_hz = rate;
    config.layout.points = layout
        .points
        .iter()
        .map(|p| railwim::layout::PointConfig {
            id: p.id.clone(),
            position: p.position,
            left_key: None,
            right_key: None,
            left: Default::default(),
            right: Default::default(),
        })
        .collect();
    config.basis.speed_min = 10.0;
    config.basis.speed_max = 20.0;
    config.basis.speeds = 11;
    // A wheel-condition site: the wide-band chain, and every wheel's force on each pass.
    let wheels = std::env::var("RAILWIM_BENCH_WHEELS").is_ok_and(|v| v == "1");
    let cutoff = if wheels { 1500.0 } else { 20.0 };
    config.estimator.cutoff_hz = Some(cutoff);
    config.wheel_forces.enabled = wheels;
    let path = dir.path().join("station.toml");
    std::fs::write(&path, toml::to_string(&config).unwrap()).unwrap();
    let exe = env!("CARGO_BIN_EXE_railwim");
    let mut child = Command::new(exe)
        .args(["serve", "--config"])
        .arg(&path)
        .env("RUST_LOG", "warn")
        .stderr(Stdio::inherit())
        .spawn()
        .expect("railwim serve");
    let pid = child.id();
    let started = Instant::now();
    while http_get(hport, "/health").is_none() {
        assert!(
            started.elapsed() < Duration::from_secs(600),
            "the station did not start"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    eprintln!(
        "station up in {:.1} s (basis bank of 11 speeds × {} points built at start)",
        started.elapsed().as_secs_f64(),
        layout.points.len()
    );

    // The trains: the benchmark train at 15 m/s, simulated at `rate` with the Table 6
    // disturbances and a 20 Hz measurement chain; at a wheel-condition site, the demo's
    // flat wagon behind 1.5 kHz.
    let name = if wheels { "flat-wagon" } else { "benchmark" };
    let train = TrainSpec::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(format!("fixtures/trains/{name}.toml")),
    )
    .unwrap();
    let sim = simulate(
        &train,
        &layout,
        &SimulationSpec {
            station: "bench".into(),
            speed: 15.0,
            rate,
            cutoff: Some(cutoff),
            noise: Some(Disturbances::default()),
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .unwrap()
    .recording;

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let report = runtime.block_on(stream(&config, &endpoint, &sim, seconds, pid, hport));
    // Stop the station with SIGTERM, as systemd would.
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let _ = child.wait();
    println!("{report}");
}

async fn stream(
    config: &StationConfig,
    endpoint: &str,
    train: &PassRecording,
    seconds: f64,
    pid: u32,
    hport: u16,
) -> String {
    let session = bus::open(&ZenohSection {
        mode: "peer".into(),
        listen: Vec::new(),
        connect: vec![endpoint.to_string()],
        multicast_scouting: false,
    })
    .await
    .unwrap();
    // Results are timed on arrival, in the subscriber's callback.
    let arrived: std::sync::Arc<std::sync::Mutex<Vec<(PassResult, Instant)>>> = Default::default();
    let sink = arrived.clone();
    let _results = session
        .declare_subscriber("wim/bench/pass")
        .callback(move |s| {
            let at = Instant::now();
            if let Ok(r) = serde_json::from_slice::<PassResult>(&s.payload().to_bytes()) {
                sink.lock().unwrap().push((r, at));
            }
        })
        .await
        .unwrap();
    let rate = config.layout.sample_rate_hz;
    let batch = (rate / 10.0) as usize; // 100 ms batches
    let batch_ns = 100_000_000u64;
    let channels = config.channels();
    let mut publishers = Vec::new();
    for (key, _, _) in &channels {
        let p = session
            .declare_publisher(key.clone())
            .encoding(bus::json_encoding("railwim.StrainBatch"))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .await
            .unwrap();
        while !p.matching_status().await.unwrap().matching() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        publishers.push(p);
    }
    let mut rng = Uniform::new(5, 5);
    let mut t = now_ns() / batch_ns * batch_ns;
    let end = t + (seconds * 1e9) as u64;
    let mut playing: Option<(PassRecording, bool)> = None;
    let every_ns = std::env::var("RAILWIM_BENCH_TRAIN_EVERY_S")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .map(|s| (s * 1e9) as u64);
    let mut next_train = t + 3_000_000_000;
    // RSS samples after the first pass, and the counters then.
    let mut rss: Vec<f64> = Vec::new();
    let mut at_first_pass: Option<String> = None;
    let mut next_rss = Instant::now();
    // (sample time of a batch's end, wall time it was published)
    let mut published: Vec<(u64, Instant)> = Vec::new();
    let cpu0 = cpu_seconds(pid);
    let wall0 = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_nanos(batch_ns));
    let mut samples_sent = 0usize;
    let mut trains_sent = 0usize;
    while t < end {
        tick.tick().await;
        if playing.is_none() && t >= next_train {
            playing = Some((restamp(train, t), false));
            if let Some(every) = every_ns {
                next_train = t + every;
            }
        }
        if at_first_pass.is_none() && !arrived.lock().unwrap().is_empty() {
            at_first_pass = Some(counters(&http_get(hport, "/metrics").unwrap_or_default()));
        }
        if at_first_pass.is_some() && Instant::now() >= next_rss {
            rss.push(rss_mib(pid));
            next_rss = Instant::now() + Duration::from_secs(5);
        }
        let t_end = t + batch_ns;
        if let Some((p, sent)) = &mut playing {
            if !*sent && p.train.first_axle_time_ns < t_end {
                *sent = true;
                trains_sent += 1;
                let mut msg = serde_json::to_value(&p.train).unwrap();
                msg["train_id"] = format!("bench-{t}").into();
                bus::put_json(&session, "wim/bench/train", "railwim.Train", &msg)
                    .await
                    .unwrap();
            }
        }
        for ((_, point, side), publisher) in channels.iter().zip(&publishers) {
            let samples = demo::batch(
                playing.as_ref().map(|(p, _)| p),
                point,
                *side,
                t,
                batch,
                rate,
                &mut rng,
            );
            samples_sent += samples.len();
            let body = serde_json::json!({
                "sample_rate_hz": rate, "start_ns": t, "samples": samples,
            });
            publisher
                .put(serde_json::to_vec(&body).unwrap())
                .await
                .unwrap();
        }
        published.push((t_end, Instant::now()));
        if let Some((p, _)) = &playing {
            if demo::pass_end_ns(p) <= t_end {
                playing = None;
                if every_ns.is_none() {
                    next_train = t_end + 3_000_000_000;
                }
            }
        }
        t = t_end;
    }
    let wall = wall0.elapsed().as_secs_f64();
    let cpu = cpu_seconds(pid) - cpu0;
    // The last pass closes a few seconds after the stream ends at the latest.
    let expected = trains_sent;
    let deadline = Instant::now() + Duration::from_secs(15);
    while arrived.lock().unwrap().len() < expected && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let received = arrived.lock().unwrap().clone();
    let metrics = http_get(hport, "/metrics").unwrap_or_default();
    let rss_end = rss_mib(pid);
    let mut out = format!(
        "station load bench: {} points × 2 rails at {rate} Hz, {:.0} s streamed in 100 ms batches\n\
         samples published {:.0}/s; station took in {:.0} samples, dropped {:.0} messages, rejected {:.0}\n\
         station CPU (utime+stime of railwim serve): {:.2} s over {:.1} s = {:.3} cores\n\
         passes received: {}\n",
        config.layout.points.len(),
        seconds,
        samples_sent as f64 / wall,
        metric(&metrics, "railwim_samples_in_total"),
        metric(&metrics, "railwim_input_dropped_total"),
        metric(&metrics, "railwim_messages_rejected_total"),
        cpu,
        wall,
        cpu / wall,
        received.len()
    );
    let mut e2e = Vec::new();
    for (r, at) in &received {
        // The batch that held the window's end: its publication is when the last axle was
        // the close margin past the last measure point, to the amplifiers.
        let holder = published.iter().find(|(te, _)| *te > r.window_end_ns);
        let Some((_, sent)) = holder else { continue };
        let ms = at.duration_since(*sent).as_secs_f64() * 1e3;
        e2e.push(ms);
        let est = r.estimate.as_ref();
        if received.len() > 12 {
            continue;
        }
        out.push_str(&format!(
            "  {} {}: {} axles, {:.1} t, window end to pass message {:.1} ms\n",
            r.pass_id,
            r.status.as_str(),
            est.map_or(0, |e| e.axle_count),
            est.map_or(0.0, |e| e.train_mass_t),
            ms
        ));
    }
    e2e.sort_by(f64::total_cmp);
    let station_latency_ms = 1e3 * metric(&metrics, "railwim_pass_latency_seconds_sum")
        / metric(&metrics, "railwim_pass_latency_seconds_count").max(1.0);
    let estimate_ms = 1e3 * metric(&metrics, "railwim_estimate_seconds_sum")
        / metric(&metrics, "railwim_estimate_seconds_count").max(1.0);
    out.push_str(&format!(
        "latency from publishing the batch that holds the window end to the pass message, over {} passes: \
         p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms, max {:.1} ms\n  (an amplifier batching 100 ms adds up to one batch period before that)\n\
         station latency (pass complete → published), mean {:.1} ms; estimate mean {:.1} ms\n",
        e2e.len(),
        quantile(&e2e, 0.5),
        quantile(&e2e, 0.9),
        quantile(&e2e, 0.99),
        e2e.last().copied().unwrap_or(f64::NAN),
        station_latency_ms,
        estimate_ms
    ));
    let (lo, hi) = rss
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let series: Vec<String> = rss.iter().step_by(12).map(|v| format!("{v:.0}")).collect();
    out.push_str(&format!(
        "station RSS each minute, MiB: {}\n",
        series.join(" ")
    ));
    out.push_str(&format!(
        "station RSS: {:.0} MiB after the first pass, {:.0} MiB at the end ({:+.1} %), {:.0}–{:.0} MiB in between ({} samples)\n\
         counters after the first pass: {}\n\
         counters at the end:           {}\n",
        rss.first().copied().unwrap_or(f64::NAN),
        rss_end,
        100.0 * (rss_end / rss.first().copied().unwrap_or(f64::NAN) - 1.0),
        lo,
        hi,
        rss.len(),
        at_first_pass.unwrap_or_default(),
        counters(&metrics)
    ));
    let _ = tokio::time::timeout(Duration::from_secs(2), session.close()).await;
    out
}
