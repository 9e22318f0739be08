//! The station service end to end, in-process: real Zenoh sessions on loopback (peer
//! mode, explicit endpoints, no scouting), a real SQLite store and recordings in a
//! temporary directory, real HTTP on loopback.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use railwim::estimate::basis::BasisBank;
use railwim::estimate::detector::DetectorFault;
use railwim::estimate::{estimate, AxleSource, Flag};
use railwim::io::recording::{read_pass, read_pass_from_bytes, read_result};
use railwim::io::store::Store;
use railwim::pass::{PassRecording, Side};
use railwim::service::bus::{self, json_encoding};
use railwim::service::config::StationConfig;
use railwim::service::replay::{
    pass_results, replay, wait_for_result, ReplayOptions, ReplayReport,
};
use railwim::service::{self, Resources, STORE_FILE};
use railwim::station::alarms::{Alarm, SensorFault};
use railwim::station::events::Metrics;
use railwim::station::passes::{PassFlag, Trigger};
use railwim::station::result::{PassResult, PassStatus};
use serde_json::Value;
use tokio::sync::oneshot;
use zenoh::pubsub::Publisher;
use zenoh::Session;

use crate::common::{client_of, fixture, free_port, http_get, http_get_with_head};
use crate::estimate::bank_10_40;

fn bank() -> Arc<BasisBank> {
    static BANK: OnceLock<Arc<BasisBank>> = OnceLock::new();
    BANK.get_or_init(|| Arc::new(bank_10_40().clone())).clone()
}

/// The bound of every wait in these tests: generous, so that a slow machine passes, and
/// a failure, never a hang.
const WAIT: Duration = Duration::from_secs(30);

/// The test bank cut to its grid speeds within `lo..=hi`, m/s: a bank built over that
/// narrower range (the grid is uniform, so the functions of the speeds kept are the
/// same).
fn bank_between(lo: f64, hi: f64) -> Arc<BasisBank> {
    let full = bank();
    let keep: Vec<usize> = (0..full.speeds.len())
        .filter(|&i| full.speeds[i] >= lo - 1e-9 && full.speeds[i] <= hi + 1e-9)
        .collect();
    let (a, b) = (keep[0], keep[keep.len() - 1] + 1);
    let per_speed = full.points.len() * full.len;
    Arc::new(BasisBank {
        speeds: full.speeds[a..b].to_vec(),
        strain: full.strain[a * per_speed..b * per_speed].to_vec(),
        ..(*full).clone()
    })
}

/// The station's configuration for the tests: the embedded default, with short waits.
fn test_config() -> StationConfig {
    let mut c = StationConfig::default();
    c.passes.message_wait_s = 1.5;
    c.station.status_period_s = 0.5;
    c.station.max_pass_s = 60.0;
    c
}

/// A station running in-process.
struct Station {
    http: SocketAddr,
    endpoint: String,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), service::ServiceError>>,
    /// The station's own registry: every event, as it is counted.
    metrics: Metrics,
}

impl Station {
    async fn start(config: StationConfig, data: &Path) -> Station {
        Station::start_with(config, data, bank(), "test bank 10–40 m/s").await
    }

    async fn start_with(
        mut config: StationConfig,
        data: &Path,
        bank: Arc<BasisBank>,
        bank_source: &str,
    ) -> Station {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        config.zenoh.listen = vec![endpoint.clone()];
        config.zenoh.connect = Vec::new();
        config.zenoh.multicast_scouting = false;
        let session = bus::open(&config.zenoh).await.expect("station session");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let http = listener.local_addr().unwrap();
        let (tx, rx) = oneshot::channel::<()>();
        let metrics = Metrics::new();
        let resources = Resources {
            config,
            bank,
            bank_source: bank_source.into(),
            session,
            http: listener,
            data_dir: data.to_path_buf(),
            demo: false,
            metrics: Some(metrics.clone()),
        };
        let task = tokio::spawn(service::run(resources, async {
            let _ = rx.await;
        }));
        Station {
            http,
            endpoint,
            stop: Some(tx),
            task,
            metrics,
        }
    }

    /// A client session connected to the station.
    async fn client(&self) -> Session {
        client_of(&self.endpoint).await
    }

    async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        tokio::time::timeout(Duration::from_secs(20), self.task)
            .await
            .expect("the station stops within its bound")
            .expect("the station task")
            .expect("the station ends cleanly");
    }

    async fn get(&self, path: &str) -> (u16, Vec<u8>) {
        http_get(self.http, path).await
    }

    async fn get_json(&self, path: &str) -> (u16, Value) {
        let (code, body) = self.get(path).await;
        let v = serde_json::from_slice(&body)
            .unwrap_or_else(|e| panic!("{path}: {e}: {}", String::from_utf8_lossy(&body)));
        (code, v)
    }

    /// The recording of a pass, once written (it is written after the result goes out):
    /// fetched again only when the station has written a recording since the last try.
    async fn recording(&self, id: &str) -> Vec<u8> {
        let deadline = tokio::time::Instant::now() + WAIT;
        loop {
            // Counted before the fetch, so that a recording written meanwhile wakes the wait.
            let written = self
                .metrics
                .counter("railwim_recordings_written_total", &[]);
            let (code, body) = self.get(&format!("/passes/{id}/recording")).await;
            if code == 200 {
                return body;
            }
            assert_eq!(code, 404, "{}", String::from_utf8_lossy(&body));
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            if let Err(e) = self
                .metrics
                .wait_for("railwim_recordings_written_total", &[], written + 1, left)
                .await
            {
                panic!("no recording of {id}: {e}");
            }
        }
    }

    /// A counter in `/metrics`, summed over the series whose labels contain `label`.
    async fn metric(&self, name: &str, label: &str) -> f64 {
        let (_, body) = self.get("/metrics").await;
        let text = String::from_utf8(body).unwrap();
        text.lines()
            .filter(|l| !l.starts_with('#'))
            .filter(|l| {
                l.split([' ', '{']).next() == Some(name) && (label.is_empty() || l.contains(label))
            })
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    }

    /// Waits on the station's events until a counter, summed over the series with
    /// `labels`, reaches `at_least`; its value then. Past [`WAIT`], a test failure.
    async fn wait_metric(&self, name: &str, labels: &[(&str, &str)], at_least: u64) -> u64 {
        self.metrics
            .wait_for(name, labels, at_least, WAIT)
            .await
            .unwrap_or_else(|e| panic!("{e}"))
    }
}

/// Waits (within [`WAIT`]) until the publisher has a matching subscriber, on Zenoh's
/// matching events (a listener reports the current status when declared).
async fn wait_matching(p: &Publisher<'_>) {
    let listener = p.matching_listener().await.expect("a matching listener");
    let matched = async {
        while let Ok(s) = listener.recv_async().await {
            if s.matching() {
                return true;
            }
        }
        false
    };
    let key = p.key_expr().to_string();
    match tokio::time::timeout(WAIT, matched).await {
        Ok(true) => {}
        Ok(false) => panic!("{key}: the matching listener closed"),
        Err(_) => panic!("{key}: no matching subscriber within {WAIT:?}"),
    }
}

fn fixture_pass(name: &str) -> PassRecording {
    read_pass(&fixture(&format!("passes/{name}.mcap"))).expect("fixture pass")
}

/// Replays `pass` into the station (as fast as possible) and waits for its result.
/// `clock` is where the channels' time stands: the pass goes after it (at least now),
/// since a replay at full speed runs ahead of the station's clock.
async fn replay_and_wait(
    client: &Session,
    pass: &PassRecording,
    mut opts: ReplayOptions,
    clock: &mut u64,
) -> (PassResult, ReplayReport) {
    let results = pass_results(client, "demo").await.unwrap();
    opts.start_ns = Some(service::now_ns().max(*clock + 500_000_000));
    let report = replay(client, pass, &opts).await.expect("replay");
    *clock = report.end_ns;
    let sent = opts.send_train;
    let r = wait_for_result(
        &results,
        |r| report.is_result(r, sent),
        Duration::from_secs(30),
    )
    .await
    .expect("the station publishes the pass");
    (r, report)
}

#[tokio::test(flavor = "multi_thread")]
async fn a_replayed_pass_is_weighed_published_stored_served_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let config = test_config();
    let station = Station::start(config.clone(), dir.path()).await;
    let client = station.client().await;
    let pass = fixture_pass("benchmark");
    let mut clock = 0;

    // 1–2. Replay; the pass message carries the loads `railwim estimate` gives the file.
    let (r, _) = replay_and_wait(&client, &pass, ReplayOptions::default(), &mut clock).await;
    if r.status != PassStatus::Weighed {
        let rec = read_pass_from_bytes(&station.recording(&r.pass_id).await).unwrap();
        for c in &rec.channels {
            let nan: Vec<usize> = (0..c.samples.len())
                .filter(|&k| c.samples[k].is_nan())
                .collect();
            eprintln!(
                "{} {} {} {} {} nan {:?}..{:?} peers {:?}",
                c.point,
                c.side,
                c.start_ns,
                c.samples.len(),
                r.window_start_ns,
                nan.first(),
                nan.last(),
                station.get_json("/status").await.1["zenoh"]["peers"]
            );
        }
    }
    assert_eq!(r.status, PassStatus::Weighed, "{:?}", r.assembly_flags);
    assert_eq!(r.trigger, Trigger::AxleMessage);
    let got = r.estimate.as_ref().expect("loads");
    let want = estimate(&bank(), &pass, &config.estimator).unwrap();
    assert_eq!(got.axles.len(), want.axles.len());
    let mut worst = 0.0_f64;
    for (g, w) in got.axles.iter().zip(&want.axles) {
        worst = worst.max((g.wheel_load_n - w.wheel_load_n).abs() / w.wheel_load_n);
    }
    println!(
        "station vs offline estimate: worst axle {:.2e} relative",
        worst
    );
    // The station's window ends 2 m past the last point (the file runs to 2.4 m): the
    // fits see the same samples but for the last few tens of ms.
    assert!(
        worst < 1e-3,
        "station and offline estimates differ by {worst}"
    );

    // 3. Over HTTP, identical to what was published.
    let id = r.pass_id.clone();
    let (code, list) = station.get_json("/passes?limit=10").await;
    assert_eq!(code, 200);
    assert!(list
        .as_array()
        .unwrap()
        .iter()
        .any(|p| p["pass_id"] == id.as_str()));
    let (code, served) = station.get_json(&format!("/passes/{id}")).await;
    assert_eq!(code, 200);
    assert_eq!(served, serde_json::to_value(&r).unwrap());

    // 4. The recording reads back with the samples the station received.
    let bytes = station.recording(&id).await;
    let rec = read_pass_from_bytes(&bytes).expect("an MCAP pass recording");
    assert_eq!(rec.channels.len(), 4);
    for c in &rec.channels {
        let orig = pass.channel(&c.point, c.side).unwrap();
        assert!(
            c.samples.len() + 50 >= orig.samples.len() && c.samples.len() <= orig.samples.len()
        );
        // The station holds its samples as f32: the recording has each one so rounded
        // (and a replay of it gives the station the same input again).
        for (k, (a, b)) in c.samples.iter().zip(&orig.samples).enumerate() {
            assert_eq!(
                a.to_bits(),
                (*b as f32 as f64).to_bits(),
                "{}/{} sample {k}",
                c.point,
                c.side
            );
        }
    }
    assert_eq!(rec.train.axle_distances_m, pass.train.axle_distances_m);

    // Errors: unknown id 404, bad parameters 400, each with a reason.
    let (code, e) = station.get_json("/passes/demo-999").await;
    assert_eq!(
        (code, e["error"].as_str().unwrap()),
        (404, "no pass demo-999")
    );
    let (code, e) = station.get_json("/passes?since=last-tuesday").await;
    assert_eq!(code, 400);
    assert!(e["error"].as_str().unwrap().contains("since"), "{e}");
    let (code, _) = station.get_json("/passes?limit=5000").await;
    assert_eq!(code, 400);
    let (code, _) = station.get_json("/alarms?colour=red").await;
    assert_eq!(code, 400);
    // A route of one pass takes no parameters: a misspelt option is not taken for one.
    let (code, e) = station
        .get_json(&format!("/passes/{id}?wheel_forces=true"))
        .await;
    assert_eq!(code, 400, "{e}");
    assert!(e["error"].as_str().unwrap().contains("wheel_forces"), "{e}");
    let (code, _) = station.get_json("/passes/demo-999/recording").await;
    assert_eq!(code, 404);

    // The queryable answers other clients on the Zenoh network.
    let replies = client
        .get(format!("wim/demo/passes/{id}"))
        .timeout(Duration::from_secs(5))
        .await
        .unwrap();
    let reply = replies.recv_async().await.expect("a reply");
    let sample = reply.result().expect("a result");
    let answered: PassResult = serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
    assert_eq!(answered, r);

    // Time filters: the pass's first axle time is inside [since, until).
    let t = r.first_axle_time_ns.unwrap();
    let count = |v: Value| v.as_array().unwrap().len();
    let (_, v) = station
        .get_json(&format!("/passes?since={t}&until={}", t + 1))
        .await;
    assert_eq!(count(v), 1);
    let (_, v) = station.get_json(&format!("/passes?since={}", t + 1)).await;
    assert_eq!(count(v), 0);
    let (_, v) = station.get_json("/passes?until=2000-01-01T00:00:00Z").await;
    assert_eq!(count(v), 0);

    // The periodic status on Zenoh.
    let statuses = client.declare_subscriber("wim/demo/status").await.unwrap();
    let s = tokio::time::timeout(Duration::from_secs(10), statuses.recv_async())
        .await
        .expect("a status within its period")
        .unwrap();
    let st: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
    assert_eq!(st["station"], "demo");
    assert_eq!(st["passes_total"], 1);

    // Status and health.
    let (code, status) = station.get_json("/status").await;
    assert_eq!(code, 200);
    assert_eq!(status["passes_total"], 1);
    assert_eq!(status["channels"].as_array().unwrap().len(), 4);
    assert!(
        status["channels"][0]["samples_total"].as_u64().unwrap() > 3000,
        "{status}"
    );
    let (code, health) = station.get_json("/health").await;
    assert_eq!((code, health["status"].as_str()), (200, Some("ok")));
    let (code, doc) = station.get_json("/openapi.json").await;
    assert_eq!((code, doc["openapi"].as_str()), (200, Some("3.1.0")));
    // Counted once the result is out: waited for, then read as `/metrics` renders it.
    station
        .wait_metric("railwim_passes_total", &[("status", "weighed")], 1)
        .await;
    assert_eq!(station.metric("railwim_passes_total", "weighed").await, 1.0);

    // Restart on the same data directory: the pass is still there, in the store and
    // over HTTP, and pass ids continue.
    let _ = tokio::time::timeout(Duration::from_secs(2), client.close()).await;
    station.stop().await;
    {
        let store = Store::open(&dir.path().join(STORE_FILE)).unwrap();
        assert_eq!(store.pass(&id).unwrap().as_ref(), Some(&r));
        // Numbers are reserved a hundred at a time: the next start goes on past them.
        assert_eq!(store.next_pass_number("demo").unwrap(), 101);
    }
    let recorded: PassResult =
        read_result(&dir.path().join("recordings").join(format!("{id}.mcap")))
            .unwrap()
            .expect("the recording carries the result");
    assert_eq!(recorded, r);
    let station = Station::start(config, dir.path()).await;
    let (code, served) = station.get_json(&format!("/passes/{id}")).await;
    assert_eq!(code, 200);
    assert_eq!(served, serde_json::to_value(&r).unwrap());
    station.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn problem_wagons_raise_imbalance_and_overload_alarms() {
    let dir = tempfile::tempdir().unwrap();
    let station = Station::start(test_config(), dir.path()).await;
    let client = station.client().await;
    let alarms = client.declare_subscriber("wim/demo/alarm").await.unwrap();
    let mut clock = 0;

    let (r, _) = replay_and_wait(
        &client,
        &fixture_pass("unbalanced-wagon"),
        ReplayOptions::default(),
        &mut clock,
    )
    .await;
    if r.status != PassStatus::Weighed {
        let (_, m) = station.get("/metrics").await;
        for l in String::from_utf8(m).unwrap().lines() {
            if !l.starts_with('#') && !l.ends_with(" 0") && !l.contains("bucket") {
                eprintln!("{l}");
            }
        }
        eprintln!(
            "{:?} {} {}",
            r.first_axle_time_ns, r.window_start_ns, r.window_end_ns
        );
    }
    let imbalance: Vec<&Alarm> = r
        .alarms
        .iter()
        .filter(|a| {
            matches!(
                a,
                Alarm::WheelImbalance {
                    vehicle: Some(2),
                    ..
                }
            )
        })
        .collect();
    assert_eq!(
        imbalance.len(),
        4,
        "every axle of the wagon: {:?}",
        r.alarms
    );
    assert!(!r
        .alarms
        .iter()
        .any(|a| matches!(a, Alarm::AxleOverload { .. })));
    let (r2, _) = replay_and_wait(
        &client,
        &fixture_pass("overloaded-wagon"),
        ReplayOptions::default(),
        &mut clock,
    )
    .await;
    let overload: Vec<&Alarm> = r2
        .alarms
        .iter()
        .filter(
            |a| matches!(a, Alarm::AxleOverload { vehicle: Some(2), mass_t, .. } if *mass_t > 25.0),
        )
        .collect();
    assert_eq!(overload.len(), 4, "{:?}", r2.alarms);
    // One message per alarm on wim/<station>/alarm.
    let mut kinds = Vec::new();
    while kinds.len() < 8 {
        let s = tokio::time::timeout(Duration::from_secs(10), alarms.recv_async())
            .await
            .expect("alarm messages")
            .unwrap();
        let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
        kinds.push(v["alarm"].as_str().unwrap().to_string());
    }
    kinds.sort();
    assert_eq!(kinds.iter().filter(|k| *k == "wheel-imbalance").count(), 4);
    assert_eq!(kinds.iter().filter(|k| *k == "axle-overload").count(), 4);
    let (code, list) = station.get_json("/alarms").await;
    assert_eq!(code, 200);
    assert_eq!(list.as_array().unwrap().len(), 8);
    assert_eq!(
        station
            .metric("railwim_alarms_total", "axle-overload")
            .await,
        4.0
    );
    the_pages_show_the_passes_and_their_alarms(&station, &client, &r, &r2, &mut clock).await;
    let _ = tokio::time::timeout(Duration::from_secs(2), client.close()).await;
    station.stop().await;
}

/// A page of the UI: 200, HTML under the Content-Security-Policy, and its text.
async fn page(station: &Station, path: &str) -> String {
    let (code, head, body) = http_get_with_head(station.http, path).await;
    let text = String::from_utf8(body).expect("UTF-8");
    assert_eq!(code, 200, "{path}: {text}");
    assert!(head.contains("content-type: text/html"), "{path}: {head}");
    assert!(
        head.contains("content-security-policy: default-src 'none'; script-src 'self'"),
        "{path}: {head}"
    );
    assert!(!text.contains("<script>"), "{path}: no inline script");
    text
}

/// The station, passes, pass and alarms pages of a station that weighed the unbalanced
/// (`r`) and the overloaded (`r2`) wagon: their numbers and alarms in the pages, unknown
/// passes 404, and a train id with markup in it shown as text.
async fn the_pages_show_the_passes_and_their_alarms(
    station: &Station,
    client: &Session,
    r: &PassResult,
    r2: &PassResult,
    clock: &mut u64,
) {
    let home = page(station, "/ui").await;
    assert!(
        home.contains("Station demo") && home.contains("m1 left"),
        "{home}"
    );
    assert!(home.contains("railwim_alarms_total"), "the counters");
    let list = page(station, "/ui/passes").await;
    for p in [r, r2] {
        assert!(list.contains(&format!("href=\"/ui/passes/{}\"", p.pass_id)));
        // Each pass's direction, from its axle message.
        assert_eq!(p.direction, Some(railwim::pass::Direction::Up));
    }
    assert_eq!(list.matches("<td>up</td>").count(), 2, "{list}");
    let only = page(station, "/ui/passes?alarms=1&since=").await;
    assert!(only.contains(&r2.pass_id) && only.contains("checked"));
    let one = page(station, &format!("/ui/passes/{}", r2.pass_id)).await;
    let est = r2.estimate.as_ref().unwrap();
    for a in &est.axles {
        let left = format!("{:.1} ± {:.1}", a.left_n / 1000.0, a.left_u_n / 1000.0);
        assert!(one.contains(&left), "axle {} left {left}", a.axle);
    }
    assert_eq!(
        one.matches("data-alarmed=\"true\"").count(),
        8,
        "4 axles, 2 wheels"
    );
    assert_eq!(one.matches("<li class=\"alarm axle-overload\">").count(), 4);
    assert!(
        one.contains("overloaded") && one.contains(&format!("/passes/{}/recording", r2.pass_id))
    );
    // The pass drawn, beside its recording.
    station.recording(&r2.pass_id).await;
    let (code, head, svg) =
        http_get_with_head(station.http, &format!("/passes/{}/plot.svg", r2.pass_id)).await;
    let svg = String::from_utf8(svg).unwrap();
    assert_eq!(code, 200, "{svg}");
    assert!(head.contains("content-type: image/svg+xml"), "{head}");
    assert_eq!(svg.matches("data-alarmed=\"true\"").count(), 8);
    let channels = r2.estimate.as_ref().unwrap().fit.offsets_ue.len() * 2;
    assert_eq!(svg.matches("<polyline").count(), 3 * channels);
    assert!(one.contains(&format!("src=\"/passes/{}/plot.svg\"", r2.pass_id)));
    let (code, _) = station.get("/passes/demo-999999/plot.svg").await;
    assert_eq!(code, 404);
    assert!(one.contains(&format!(
        "data-fact=\"acceleration\">{:+.3} m/s²",
        est.acceleration_mps2
    )));
    assert!(one.contains("href=\"/foxglove-layout.json\""));
    assert!(one.contains("data-fact=\"direction\">up<"));
    the_recording_opens_in_foxglove(station, r2).await;
    let alarms = page(station, "/ui/alarms").await;
    assert_eq!(alarms.matches("wheel loads unbalanced").count(), 4);
    assert_eq!(alarms.matches(") overloaded: ").count(), 4);
    let (code, _) = station.get("/ui/passes/demo-999999").await;
    assert_eq!(code, 404);
    in_a_browser(station, r2).await;
    // Markup in a train id is text on every page that shows it.
    let mut evil = fixture_pass("unbalanced-wagon");
    evil.train.train_id = "<script>alert(1)</script>".into();
    let (r3, _) = replay_and_wait(client, &evil, ReplayOptions::default(), clock).await;
    for path in [
        "/ui/passes".to_string(),
        format!("/ui/passes/{}", r3.pass_id),
        "/ui/alarms".into(),
    ] {
        let text = page(station, &path).await;
        assert!(
            text.contains("&lt;script&gt;alert(1)&lt;/script&gt;"),
            "{path}"
        );
    }
    // A train running down the track: its direction on the passes and pass pages.
    use railwim::model::simulate::{simulate, SimulationSpec};
    let wagon =
        railwim::model::train_file::TrainSpec::load(&fixture("trains/unbalanced-wagon.toml"));
    let spec = SimulationSpec {
        station: "demo".into(),
        speed: 12.0,
        cutoff: Some(20.0),
        direction: railwim::pass::Direction::Down,
        ..SimulationSpec::default()
    };
    let down = simulate(
        &wagon.unwrap(),
        &crate::common::layout("two-point"),
        &spec,
        &|_| {},
    )
    .expect("a pass running down");
    let (r4, _) = replay_and_wait(client, &down.recording, ReplayOptions::default(), clock).await;
    assert_eq!(r4.direction, Some(railwim::pass::Direction::Down));
    let one = page(station, &format!("/ui/passes/{}", r4.pass_id)).await;
    assert!(one.contains("data-fact=\"direction\">down<"), "{one}");
    let list = page(station, "/ui/passes").await;
    assert_eq!(list.matches("<td>down</td>").count(), 1, "{list}");
}

/// A station recording of a weighed pass opens in Foxglove with the station's layout: one
/// `/fit` message per channel, valid under its embedded schema, at the time of its first
/// row and within the channel's samples, `residual = measured − fitted`; and every path of
/// the served layout names a topic of the recording and an array in its message.
async fn the_recording_opens_in_foxglove(station: &Station, r: &PassResult) {
    let bytes = station.recording(&r.pass_id).await;
    let raw = read_pass_from_bytes(&bytes).expect("read_pass ignores the fits");
    let mut first: BTreeMap<String, Value> = BTreeMap::new();
    let mut fits = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.clone();
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        if topic.starts_with("/fit/") {
            let embedded = m.channel.schema.as_ref().unwrap();
            assert_eq!(embedded.name, "railwim.ChannelFit");
            let schema: Value = serde_json::from_slice(&embedded.data).unwrap();
            crate::recording::validate(&schema, &schema, &v, &topic)
                .unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(m.log_time, v["start_ns"].as_u64().unwrap(), "{topic}");
            assert_fit_within_its_channel(&raw, &v);
            fits += 1;
        }
        assert!(
            first.insert(topic.clone(), v).is_none() || !topic.starts_with("/fit/"),
            "{topic}: one message per channel"
        );
    }
    assert_eq!(fits, raw.channels.len(), "a fit for every channel");
    let mut without = std::io::Cursor::new(Vec::new());
    railwim::io::recording::write_pass_to(&mut without, &raw, &Default::default()).unwrap();
    println!(
        "recording {} bytes; the raw pass alone {} bytes",
        bytes.len(),
        without.get_ref().len()
    );
    for c in &raw.channels {
        assert!(first.contains_key(&format!("/fit/{}/{}", c.point, c.side)));
    }

    let (code, layout) = station.get_json("/foxglove-layout.json").await;
    assert_eq!(code, 200);
    let panels = layout["configById"].as_object().unwrap();
    let points: std::collections::BTreeSet<&str> =
        raw.channels.iter().map(|c| c.point.as_str()).collect();
    for p in &points {
        assert!(panels.contains_key(&format!("Plot!fit-{p}")), "{p}");
    }
    let mut paths = 0;
    for (id, panel) in panels {
        let plotted = panel["paths"].as_array().into_iter().flatten();
        for path in plotted.map(|s| &s["value"]).chain(panel.get("topicPath")) {
            let path = path.as_str().unwrap();
            // `topic`, `topic.a.b` or `"topic".a.b`, with `[:]` for an array's elements.
            let (topic, field) = match path.strip_prefix('"') {
                Some(rest) => rest.split_once("\".").map(|(t, f)| (t, Some(f))).unwrap(),
                None => path
                    .split_once('.')
                    .map_or((path, None), |(t, f)| (t, Some(f))),
            };
            let message = first
                .get(topic)
                .unwrap_or_else(|| panic!("{id}: {path}: no topic {topic}"));
            if let Some(field) = field {
                let field = field.strip_suffix("[:]").unwrap_or(field);
                let value = field.split('.').fold(message, |v, f| &v[f]);
                let n = value.as_array().map_or(0, |a| a.len());
                assert!(n > 0, "{id}: {path}: not a non-empty array");
            }
            paths += 1;
        }
    }
    assert_eq!(
        paths,
        6 * points.len() + 2,
        "4 plotted and 2 residuals per point, the table and the raw result"
    );
}

/// The fit's rows lie within its channel's samples, and its residual is measured − fitted.
fn assert_fit_within_its_channel(raw: &PassRecording, fit: &Value) {
    let c = raw
        .channels
        .iter()
        .find(|c| c.point == fit["point"] && c.side.to_string() == fit["side"])
        .expect("the fit's channel");
    let rows = |k: &str| -> Vec<f64> {
        let a = fit[k].as_array().unwrap();
        a.iter().map(|x| x.as_f64().unwrap()).collect()
    };
    let (measured, fitted, residual) = (rows("measured"), rows("fitted"), rows("residual"));
    assert!(measured.len() > 10 && fitted.len() == measured.len());
    assert_eq!(residual.len(), measured.len());
    for k in 0..measured.len() {
        let scale = measured[k].abs().max(fitted[k].abs()).max(1.0);
        // Each rounded to 0.001 µε, then to an f32.
        let err = (residual[k] - (measured[k] - fitted[k])).abs();
        assert!(err <= 1.5e-3 + 1e-6 * scale, "row {k}: {err}");
    }
    let start = fit["start_ns"].as_u64().unwrap() as f64;
    let span = measured.len() as f64 * 1e9 / fit["rate_hz"].as_f64().unwrap();
    let end_ns = c.start_ns as f64 + c.samples.len() as f64 * 1e9 / c.sample_rate_hz;
    assert!(
        start >= c.start_ns as f64 && start + span <= end_ns + 1e6,
        "{} {}: rows {start}..{} outside the samples {}..{end_ns}",
        c.point,
        c.side,
        start + span,
        c.start_ns
    );
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let share = rms(&residual) / rms(&measured);
    println!(
        "{} {}: {} rows, residual {:.2} % of the strain (rms)",
        c.point,
        c.side,
        measured.len(),
        100.0 * share
    );
    // The noise of the fixture and the model's error: 4.3–4.6 % on these passes.
    assert!(
        share < 0.1,
        "{} {}: the fit does not follow",
        c.point,
        c.side
    );
}

/// Publishes raw bytes with an encoding on a key.
async fn put(client: &Session, key: &str, encoding: zenoh::bytes::Encoding, body: &str) {
    client
        .put(key, body.to_string())
        .encoding(encoding)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_input_is_rejected_or_flagged_counted_and_never_loses_a_pass() {
    let dir = tempfile::tempdir().unwrap();
    let station = Station::start(test_config(), dir.path()).await;
    let client = station.client().await;
    let json = || json_encoding("railwim.StrainBatch");
    let key = "wim/demo/strain/m1/left";
    // Make sure the station hears this client before the bad messages go out.
    // Both keys: the station's subscribers may become known to the client one by one.
    for k in [key, "wim/demo/train"] {
        let p = client.declare_publisher(k).await.unwrap();
        wait_matching(&p).await;
    }
    let t0 = service::now_ns() / 1_000_000 * 1_000_000;
    let mut clock = t0 + 1_000_000_000;
    let batch = |start: u64, samples: &str| {
        format!(r#"{{"sample_rate_hz": 1000.0, "start_ns": {start}, "samples": [{samples}]}}"#)
    };
    let ten = "1,2,3,4,5,6,7,8,9,10";
    // Malformed payloads and wrong encodings.
    put(&client, key, json(), "{\"samples\": [1, 2").await;
    put(
        &client,
        key,
        zenoh::bytes::Encoding::TEXT_PLAIN,
        &batch(t0, ten),
    )
    .await;
    put(
        &client,
        "wim/demo/train",
        json_encoding("railwim.Train"),
        "[]",
    )
    .await;
    // A batch on another point's key.
    put(
        &client,
        key,
        json(),
        &format!(
            r#"{{"point": "m2", "sample_rate_hz": 1000.0, "start_ns": {t0}, "samples": [1]}}"#
        ),
    )
    .await;
    // NaN (null) samples, then an infinite one (out of JSON's range).
    put(
        &client,
        key,
        json(),
        &batch(t0, "1,null,3,null,5,6,7,8,9,10"),
    )
    .await;
    put(&client, key, json(), &batch(t0 + 10_000_000, "1e999,2")).await;
    // In order, out of order, duplicated, overlapping, and a gap.
    put(&client, key, json(), &batch(t0 + 10_000_000, ten)).await;
    put(&client, key, json(), &batch(t0 + 30_000_000, ten)).await; // gap of 10
    put(&client, key, json(), &batch(t0 + 20_000_000, ten)).await; // late: fills it
    put(&client, key, json(), &batch(t0 + 20_000_000, ten)).await; // duplicate
    put(&client, key, json(), &batch(t0 + 35_000_000, ten)).await; // overlap, 5 new
    put(&client, key, json(), &batch(t0 + 40_500_000, ten)).await; // off the sample grid
                                                                   // Times far ahead of the station clock (a clock glitch, u64::MAX).
    put(&client, key, json(), &batch(t0 + 86_400_000_000_000, ten)).await;
    put(
        &client,
        "wim/demo/train",
        json_encoding("railwim.Train"),
        &serde_json::to_string(&{
            let mut t = fixture_pass("benchmark").train;
            t.first_axle_time_ns = u64::MAX;
            t.axle_times_ns = None;
            t
        })
        .unwrap(),
    )
    .await;
    // An absurd speed.
    let mut slow = fixture_pass("benchmark").train;
    slow.speed_mps = 1e-4;
    slow.axle_speeds_mps = None;
    slow.axle_times_ns = None;
    slow.first_axle_time_ns = t0;
    put(
        &client,
        "wim/demo/train",
        json_encoding("railwim.Train"),
        &serde_json::to_string(&slow).unwrap(),
    )
    .await;

    // Each counter, waited for on the station's events, is what the messages above count.
    /// A counter, its labels and its expected count.
    type Counted = (&'static str, &'static [(&'static str, &'static str)], u64);
    let counted: [Counted; 11] = [
        (
            "railwim_messages_rejected_total",
            &[("reason", "malformed")],
            3,
        ),
        (
            "railwim_messages_rejected_total",
            &[("reason", "encoding")],
            1,
        ),
        (
            "railwim_messages_rejected_total",
            &[("reason", "mismatch")],
            1,
        ),
        ("railwim_messages_rejected_total", &[("reason", "grid")], 1),
        (
            "railwim_messages_rejected_total",
            &[("reason", "absurd-speed")],
            1,
        ),
        ("railwim_messages_rejected_total", &[("reason", "clock")], 2),
        ("railwim_samples_non_finite_total", &[], 2),
        ("railwim_samples_missing_total", &[], 10),
        ("railwim_batches_irregular_total", &[("kind", "late")], 1),
        (
            "railwim_batches_irregular_total",
            &[("kind", "duplicate")],
            1,
        ),
        ("railwim_batches_irregular_total", &[("kind", "overlap")], 1),
    ];
    for (name, labels, want) in counted {
        assert_eq!(
            station.wait_metric(name, labels, want).await,
            want,
            "{name} {labels:?}"
        );
    }

    // An axle message with no train in the signal: kept, not weighed.
    let mut ghost = fixture_pass("benchmark").train;
    ghost.train_id = "ghost".into();
    let shift = service::now_ns() as i128 - ghost.first_axle_time_ns as i128;
    ghost.first_axle_time_ns = (ghost.first_axle_time_ns as i128 + shift) as u64;
    ghost.axle_times_ns = ghost
        .axle_times_ns
        .map(|v| v.into_iter().map(|t| (t as i128 + shift) as u64).collect());
    let results = pass_results(&client, "demo").await.unwrap();
    put(
        &client,
        "wim/demo/train",
        json_encoding("railwim.Train"),
        &serde_json::to_string(&ghost).unwrap(),
    )
    .await;
    let r = wait_for_result(
        &results,
        |r| r.train_id.as_deref() == Some("ghost"),
        Duration::from_secs(30),
    )
    .await
    .expect("the ghost train's pass is kept");
    assert_eq!(r.status, PassStatus::NotWeighed);
    assert!(r.estimate.is_none());
    assert!(
        r.assembly_flags
            .iter()
            .any(|f| matches!(f, PassFlag::NoTrainInSignal { .. })),
        "{:?}",
        r.assembly_flags
    );

    // A train with no axle message: opened by the strain trigger, weighed on the axles
    // in its strain, flagged, kept.
    let pass = fixture_pass("unbalanced-wagon");
    let (r, _) = replay_and_wait(
        &client,
        &pass,
        ReplayOptions {
            send_train: false,
            ..ReplayOptions::default()
        },
        &mut clock,
    )
    .await;
    assert_eq!(r.trigger, Trigger::Strain);
    assert_eq!(
        r.status,
        PassStatus::Flagged,
        "{:?} {:?}",
        r.not_weighed,
        r.alarms
    );
    assert!(r.assembly_flags.contains(&PassFlag::NoAxleMessage));
    let est = r.estimate.as_ref().expect("weighed from the strain");
    assert_eq!(est.axle_source, AxleSource::Strain);
    assert!(est
        .flags
        .iter()
        .any(|f| matches!(f, Flag::AxlesFromStrain { .. })));
    let truth = pass.truth.as_ref().unwrap();
    assert_eq!(est.axles.len(), truth.axles.len());
    let worst = est
        .axles
        .iter()
        .zip(&truth.axles)
        .map(|(a, t)| (a.wheel_load_n / t.mean_wheel_load_n() - 1.0).abs())
        .fold(0.0, f64::max);
    println!(
        "no message: weighed from the strain, e_max {:.3} %",
        100.0 * worst
    );
    assert!(worst < 0.01, "e_max {:.3} %", 100.0 * worst);
    let bytes = station.recording(&r.pass_id).await;
    assert_eq!(read_pass_from_bytes(&bytes).unwrap().channels.len(), 4);
    let (code, served) = station.get_json(&format!("/passes/{}", r.pass_id)).await;
    assert_eq!(code, 200);
    assert_eq!(served["estimate"]["axle_source"], "strain");
    let (code, page) = station.get(&format!("/ui/passes/{}", r.pass_id)).await;
    assert_eq!(code, 200);
    let page = String::from_utf8(page).unwrap();
    assert!(
        page.contains("data-fact=\"axle-source\">the strain alone<"),
        "{page}"
    );

    // A message that misses an axle: the detector-fault alarm names it, and the pass is
    // weighed on the strain's twelve axles.
    let mut pass = fixture_pass("benchmark");
    pass.train.train_id = "missing-axle".into();
    pass.train.axle_distances_m.remove(6);
    if let Some(v) = &mut pass.train.axle_speeds_mps {
        v.remove(6);
    }
    if let Some(t) = &mut pass.train.axle_times_ns {
        t.remove(6);
    }
    let (r, _) = replay_and_wait(&client, &pass, ReplayOptions::default(), &mut clock).await;
    let est = r.estimate.as_ref().expect("weighed on the strain's axles");
    assert_eq!(est.axles.len(), 12);
    assert_eq!(est.axle_source, AxleSource::Strain);
    assert!(
        r.alarms.iter().any(|a| matches!(
            a,
            Alarm::DetectorFault {
                fault: DetectorFault::MissingAxle { axle: 7, .. }
            }
        )),
        "{:?}",
        r.alarms
    );
    assert!(
        station
            .wait_metric("railwim_alarms_total", &[("kind", "detector-fault")], 1)
            .await
            >= 1
    );

    // Another train's message, as long but its vehicles the other way round: weighed on
    // the strain, alarmed, and not named after the other train.
    let mut pass = fixture_pass("benchmark");
    pass.train.train_id = "another-train".into();
    let length = *pass.train.axle_distances_m.last().unwrap();
    let reversed: Vec<f64> = pass
        .train
        .axle_distances_m
        .iter()
        .rev()
        .map(|d| length - d)
        .collect();
    pass.train.axle_distances_m = reversed;
    let (v, t0) = (pass.train.speed_mps, pass.train.first_axle_time_ns);
    if let Some(t) = &mut pass.train.axle_times_ns {
        for (t, d) in t.iter_mut().zip(&pass.train.axle_distances_m) {
            *t = t0 + (d / v * 1e9) as u64;
        }
    }
    let (r, _) = replay_and_wait(&client, &pass, ReplayOptions::default(), &mut clock).await;
    let est = r
        .estimate
        .as_ref()
        .unwrap_or_else(|| panic!("{:?}", r.not_weighed));
    assert_eq!((est.axles.len(), est.axle_source), (12, AxleSource::Strain));
    assert!(
        r.alarms.iter().any(|a| matches!(
            a,
            Alarm::DetectorFault {
                fault: DetectorFault::OtherTrain { .. }
            }
        )),
        "{:?}",
        r.alarms
    );
    assert_eq!(r.train_id, None, "named after the other train's message");

    // One channel falls silent half-way through a pass: flagged as a sensor fault, the
    // other measure point still weighs it, and the pass is not reported as good.
    let mut pass = fixture_pass("benchmark");
    for c in &mut pass.channels {
        if c.point == "m2" && c.side == Side::Right {
            let half = c.samples.len() / 2;
            c.samples.truncate(half);
        }
    }
    let (r, _) = replay_and_wait(&client, &pass, ReplayOptions::default(), &mut clock).await;
    if r.status != PassStatus::Flagged {
        let rec = read_pass_from_bytes(&station.recording(&r.pass_id).await).unwrap();
        for c in &rec.channels {
            eprintln!("{} {} {} {}", c.point, c.side, c.start_ns, c.samples.len());
        }
    }
    assert_eq!(
        r.status,
        PassStatus::Flagged,
        "{:?} {:?} {:?}",
        r.not_weighed,
        r.assembly_flags,
        r.alarms
    );
    assert_eq!(r.excluded_points, vec!["m2".to_string()]);
    assert!(r.alarms.iter().any(|a| matches!(a, Alarm::SensorFault { point, side: Side::Right, fault: SensorFault::Missing { .. } } if point == "m2")), "{:?}", r.alarms);
    let est = r.estimate.as_ref().expect("weighed on m1");
    assert_eq!(est.axles.len(), 12);

    // After all that the station still weighs a good pass as good.
    let (r, _) = replay_and_wait(
        &client,
        &fixture_pass("benchmark"),
        ReplayOptions::default(),
        &mut clock,
    )
    .await;
    assert_eq!(
        r.status,
        PassStatus::Weighed,
        "{:?} {:?}",
        r.assembly_flags,
        r.alarms
    );
    let _ = tokio::time::timeout(Duration::from_secs(2), client.close()).await;
    station.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_pass_the_estimator_cannot_weigh_is_still_stored_published_once_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let pass = fixture_pass("benchmark");
    let speed = pass.train.speed_mps;
    // A bank over speeds the train does not run at: the estimator refuses the pass.
    let (lo, hi) = if speed < 30.0 {
        (35.0, 40.0)
    } else {
        (10.0, 15.0)
    };
    assert!(speed < lo - 2.0 || speed > hi + 2.0, "{speed} m/s");
    let bank = bank_between(lo, hi);
    let (blo, bhi) = bank.speed_range();
    assert!(
        (blo - lo).abs() < 1e-6 && (bhi - hi).abs() < 1e-6,
        "{blo}..{bhi}"
    );
    let source = format!("test bank cut to {lo}–{hi} m/s");
    let station = Station::start_with(test_config(), dir.path(), bank, &source).await;
    let client = station.client().await;
    let results = pass_results(&client, "demo").await.unwrap();

    let opts = ReplayOptions {
        start_ns: Some(service::now_ns()),
        ..ReplayOptions::default()
    };
    let report = replay(&client, &pass, &opts).await.expect("replay");
    let r = wait_for_result(&results, |r| report.is_result(r, true), WAIT)
        .await
        .expect("the station publishes the pass it cannot weigh");
    assert_eq!(r.status, PassStatus::NotWeighed, "{:?}", r.not_weighed);
    assert!(r.estimate.is_none());
    assert_eq!(r.trigger, Trigger::AxleMessage);
    let why = r
        .not_weighed
        .as_deref()
        .expect("the reason it is not weighed");
    // SpeedOutsideBank: the axle's speed, then the bank's range.
    assert!(
        why.contains(&format!(
            " m/s, outside the basis bank ({blo} to {bhi} m/s)"
        )),
        "{why}"
    );
    let id = r.pass_id.clone();

    // Recorded, with the result, after it went out.
    let bytes = station.recording(&id).await;
    assert_eq!(read_pass_from_bytes(&bytes).unwrap().channels.len(), 4);
    let recorded: PassResult =
        read_result(&dir.path().join("recordings").join(format!("{id}.mcap")))
            .unwrap()
            .expect("the recording carries the result");
    assert_eq!(recorded, r);
    // Stored, and served as published.
    let (code, served) = station.get_json(&format!("/passes/{id}")).await;
    assert_eq!(code, 200);
    assert_eq!(served, serde_json::to_value(&r).unwrap());
    assert_eq!(served["status"], "not-weighed");
    assert_eq!(served["not_weighed"].as_str(), Some(why));
    // Counted as a pass published not weighed, and as no other.
    assert_eq!(
        station
            .wait_metric("railwim_passes_total", &[("status", "not-weighed")], 1)
            .await,
        1
    );
    assert_eq!(station.metrics.counter("railwim_passes_total", &[]), 1);
    assert_eq!(
        station
            .metrics
            .counter("railwim_output_failures_total", &[]),
        0
    );
    assert_eq!(
        station
            .metric("railwim_passes_total", "status=\"not-weighed\"")
            .await,
        1.0
    );

    // Published once: a later pass's result comes after any repeat of this one (one
    // publisher, one subscriber, in order), so what arrives before it is all there is.
    let mut marker = pass.clone();
    marker.train.train_id = "marker".into();
    let opts = ReplayOptions {
        start_ns: Some(service::now_ns().max(report.end_ns + 500_000_000)),
        ..ReplayOptions::default()
    };
    let marker_report = replay(&client, &marker, &opts).await.expect("replay");
    let repeats = std::cell::Cell::new(0);
    let m = wait_for_result(
        &results,
        |x| {
            repeats.set(repeats.get() + usize::from(x.pass_id == id));
            marker_report.is_result(x, true)
        },
        WAIT,
    )
    .await
    .expect("the next pass's result");
    assert_ne!(m.pass_id, id);
    assert_eq!(repeats.get(), 0, "{id} published more than once");
    let _ = tokio::time::timeout(Duration::from_secs(2), client.close()).await;
    station.stop().await;
    let store = Store::open(&dir.path().join(STORE_FILE)).unwrap();
    assert_eq!(store.pass(&id).unwrap().as_ref(), Some(&r));
}

#[test]
fn the_store_is_the_outbox_and_reserves_the_pass_numbers() {
    use railwim::io::store::{PassRow, PassSummary};
    let dir = tempfile::tempdir().unwrap();
    let mut store = Store::open(&dir.path().join(STORE_FILE)).unwrap();
    let row = |id: &str| PassRow {
        summary: PassSummary {
            pass_id: id.into(),
            train_id: None,
            // The direction is kept as the axle message gave it (none for demo-8).
            direction: (id == "demo-7").then_some(railwim::pass::Direction::Down),
            status: "not-weighed".into(),
            trigger: "strain".into(),
            time_ns: 1,
            closed_ns: 2,
            speed_mps: None,
            axle_count: None,
            train_mass_t: None,
            alarm_count: 0,
            recording: Some(format!("{id}.mcap")),
        },
        station: "demo".into(),
        axles: Vec::new(),
        alarms: Vec::new(),
        result: format!(r#"{{"pass_id": "{id}", "recording": "{id}.mcap"}}"#),
        // The force histories of a wheel-condition site, kept beside the result.
        wheel_forces: (id == "demo-7").then(|| r#"[{"axle": 1}]"#.into()),
    };
    store.insert_pass(&row("demo-7")).unwrap();
    store.insert_pass(&row("demo-8")).unwrap();
    assert_eq!(
        store.wheel_forces("demo-7").unwrap().as_deref(),
        Some(r#"[{"axle": 1}]"#)
    );
    assert_eq!(store.wheel_forces("demo-8").unwrap(), None);
    // Expired with the recording.
    store.expire_wheel_forces("demo-7").unwrap();
    assert_eq!(store.wheel_forces("demo-7").unwrap(), None);

    // Committed, not yet published, the recordings pending (not named in the list).
    let ids = |v: Vec<(String, String)>| v.into_iter().map(|(id, _)| id).collect::<Vec<_>>();
    assert_eq!(ids(store.unpublished().unwrap()), ["demo-7", "demo-8"]);
    assert_eq!(
        ids(store.pending_recordings().unwrap()),
        ["demo-7", "demo-8"]
    );
    assert!(store
        .passes(None, None, 10)
        .unwrap()
        .iter()
        .all(|p| p.recording.is_none()));
    store.mark_published("demo-7").unwrap();
    store.recording_written("demo-7", "demo-7.mcap").unwrap();
    store.set_recording("demo-8", None).unwrap();
    assert_eq!(ids(store.unpublished().unwrap()), ["demo-8"]);
    assert!(store.pending_recordings().unwrap().is_empty());
    let listed = store.passes(None, None, 10).unwrap();
    let named: Vec<_> = listed.iter().map(|p| p.recording.clone()).collect();
    assert!(
        named.contains(&Some("demo-7.mcap".into())) && named.contains(&None),
        "{named:?}"
    );
    let directions: Vec<_> = listed.iter().map(|p| (&*p.pass_id, p.direction)).collect();
    assert_eq!(
        directions,
        [
            ("demo-8", None),
            ("demo-7", Some(railwim::pass::Direction::Down))
        ]
    );
    // Numbers: past the stored ones, and past every reservation, which never shrinks.
    assert_eq!(store.next_pass_number("demo").unwrap(), 9);
    store.reserve_pass_numbers("demo", 120).unwrap();
    store.reserve_pass_numbers("demo", 50).unwrap();
    assert_eq!(store.next_pass_number("demo").unwrap(), 120);
    assert_eq!(store.next_pass_number("other").unwrap(), 1);
}

#[test]
fn the_committed_foxglove_layout_is_the_generated_one() {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("docs/foxglove")
        .join(railwim::io::recording::foxglove::LAYOUT_FILE);
    let committed = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (run `cargo run -- schemas`)", path.display()));
    let layout = railwim::service::schemas::default_foxglove_layout();
    assert_eq!(
        committed,
        railwim::service::schemas::file_text(&layout),
        "{} is out of date: run `cargo run -- schemas`",
        path.display()
    );
}

#[test]
fn the_documented_schemas_are_the_generated_ones() {
    for (name, schema) in railwim::service::schemas::all() {
        let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("docs/schemas")
            .join(name);
        let committed = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{}: {e} (run `cargo run -- schemas`)", path.display()));
        assert_eq!(
            committed,
            railwim::service::schemas::file_text(&schema),
            "{} is out of date: run `cargo run -- schemas`",
            path.display()
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_pass_in_progress_at_shutdown_is_stored_flagged() {
    let dir = tempfile::tempdir().unwrap();
    let config = test_config();
    let station = Station::start(config.clone(), dir.path()).await;
    let client = station.client().await;
    // The train's last axles never reach the points before the station stops.
    let mut pass = fixture_pass("benchmark");
    for c in &mut pass.channels {
        let keep = c.samples.len() * 7 / 10;
        c.samples.truncate(keep);
    }
    let report = replay(&client, &pass, &ReplayOptions::default())
        .await
        .unwrap();
    // Everything published has been taken in before the stop.
    let sent = report.samples as u64;
    assert_eq!(
        station
            .wait_metric("railwim_samples_in_total", &[], sent)
            .await,
        sent
    );
    let _ = tokio::time::timeout(Duration::from_secs(2), client.close()).await;
    station.stop().await;
    let store = Store::open(&dir.path().join(STORE_FILE)).unwrap();
    let list = store.passes(None, None, 10).unwrap();
    assert_eq!(list.len(), 1, "the pass in progress is kept");
    let r: PassResult = store.pass(&list[0].pass_id).unwrap().unwrap();
    assert!(
        r.assembly_flags.contains(&PassFlag::Shutdown),
        "{:?}",
        r.assembly_flags
    );
    assert_ne!(r.status, PassStatus::Weighed);
    let rec = read_pass(&dir.path().join("recordings").join(r.recording.unwrap())).unwrap();
    assert_eq!(rec.channels.len(), 4);
}

#[test]
fn retention_deletes_the_oldest_recordings_beyond_the_size_limit() {
    let dir = tempfile::tempdir().unwrap();
    for k in 1..=4 {
        std::fs::write(dir.path().join(format!("demo-{k}.mcap")), vec![0u8; 1000]).unwrap();
        // Distinct modification times, oldest first.
        let f = std::fs::File::options()
            .write(true)
            .open(dir.path().join(format!("demo-{k}.mcap")))
            .unwrap();
        f.set_modified(std::time::SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000 + k))
            .unwrap();
    }
    std::fs::write(dir.path().join("notes.txt"), "kept").unwrap();
    // Plots count with their recordings and go with them: 5000 bytes against 2500.
    for k in [1, 3] {
        std::fs::write(dir.path().join(format!("demo-{k}.svg")), vec![b' '; 500]).unwrap();
    }
    let gone = service::expired_recordings(dir.path(), 0.0, 2500);
    assert_eq!(
        gone,
        [("demo-1".to_string(), 1500), ("demo-2".to_string(), 1000)]
    );
    assert!(!dir.path().join("demo-1.svg").exists());
    assert!(dir.path().join("demo-3.mcap").exists() && dir.path().join("demo-3.svg").exists());
    assert!(dir.path().join("notes.txt").exists());
    // By age: files from 2027 are more than a day old only in the future, so nothing goes;
    // a retention of a day removes a file dated in 1970.
    assert!(service::expired_recordings(dir.path(), 1.0, 0).is_empty());
    let old = dir.path().join("demo-0.mcap");
    std::fs::write(&old, b"x").unwrap();
    std::fs::File::options()
        .write(true)
        .open(&old)
        .unwrap()
        .set_modified(std::time::SystemTime::UNIX_EPOCH + Duration::from_secs(86_400))
        .unwrap();
    let gone = service::expired_recordings(dir.path(), 1.0, 0);
    assert_eq!(gone, vec![("demo-0".to_string(), 1)]);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_reference_locomotive_in_traffic_follows_a_drifting_gain_and_raises_the_alarm() {
    use railwim::estimate::calibrate::KnownAxle;
    use railwim::station::drift::ReferenceVehicle;
    let dir = tempfile::tempdir().unwrap();
    let pass = fixture_pass("unbalanced-wagon");
    let truth = pass.truth.clone().expect("simulated");
    let mut config = test_config();
    config.drift.references = vec![ReferenceVehicle {
        class: "BoBo".into(),
        axle_spacings_m: vec![2.6, 7.8, 2.6],
        axles: truth.axles[..4]
            .iter()
            .map(|a| KnownAxle {
                left_kn: a.left_n / 1e3,
                right_kn: a.right_n / 1e3,
            })
            .collect(),
    }];
    config.drift.alarm_limit = 0.003;
    // The chain of m1's left channel reads 3 % high.
    config.layout.points[0].left.gain = 1.03;
    let station = Station::start(config.clone(), dir.path()).await;
    let client = station.client().await;
    let mut clock = 0;
    let mut results = Vec::new();
    for _ in 0..2 {
        let (r, _) = replay_and_wait(&client, &pass, ReplayOptions::default(), &mut clock).await;
        results.push(r);
    }
    let (r1, r2) = (&results[0], &results[1]);
    assert_eq!(r1.references.len(), 1, "{:?}", r1.references);
    assert_eq!(
        (r1.references[0].class.as_str(), r1.references[0].first_axle),
        ("BoBo", 1)
    );
    assert_eq!(r1.drift.len(), 4, "{:?}", r1.drift);
    for u in &r1.drift {
        println!("{u:?}");
        if (u.point.as_str(), u.side) == ("m1", Side::Left) {
            assert!((u.observed - 1.03).abs() < 0.01, "{u:?}");
            assert!((u.after - 1.002).abs() < 1e-12, "bounded step: {u:?}");
        } else {
            assert!((u.observed - 1.0).abs() < 0.01, "{u:?}");
            assert!((u.after - 1.0).abs() <= 0.001 + 1e-12, "{u:?}");
        }
    }
    assert!(!r1
        .alarms
        .iter()
        .any(|a| matches!(a, Alarm::GainDrift { .. })));
    let m1l = r2
        .drift
        .iter()
        .find(|u| (u.point.as_str(), u.side) == ("m1", Side::Left))
        .expect("m1 left followed again");
    assert!((m1l.before - 1.002).abs() < 1e-12, "{m1l:?}");
    assert!((m1l.after - 1.002 * 1.002).abs() < 1e-9, "{m1l:?}");
    assert!(
        r2.alarms.iter().any(
            |a| matches!(a, Alarm::GainDrift { point, side: Side::Left, .. } if point == "m1")
        ),
        "{:?}",
        r2.alarms
    );
    assert_eq!(
        station
            .metric("railwim_drift_updates_total", "channel=\"m1/left\"")
            .await,
        2.0
    );
    station.stop().await;
    // Kept across restarts.
    let store = Store::open(&dir.path().join(STORE_FILE)).unwrap();
    let kept = store.drift().unwrap();
    let row = kept.iter().find(|r| r.0 == "m1" && r.1 == "left").unwrap();
    assert!(
        (row.2 - 1.002 * 1.002).abs() < 1e-9 && row.3 == 2,
        "{row:?}"
    );
}

/// Headless Chromium (`RAILWIM_BROWSER`, else `chromium` on the PATH) run with `args`:
/// its standard output and its log; None (the check skipped) when there is no browser and
/// `RAILWIM_REQUIRE_BROWSER` is not set, as it is in CI.
fn chromium(args: &[String]) -> Option<(String, String)> {
    let browser = std::env::var("RAILWIM_BROWSER").unwrap_or_else(|_| "chromium".into());
    let profile = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(&browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=4000",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(args)
        .output();
    match out {
        Ok(o) => {
            assert!(
                o.status.success(),
                "{browser}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            Some((
                String::from_utf8_lossy(&o.stdout).into_owned(),
                String::from_utf8_lossy(&o.stderr).into_owned(),
            ))
        }
        Err(e) if std::env::var_os("RAILWIM_REQUIRE_BROWSER").is_some() => {
            panic!("{browser}: {e} (CI installs Debian's chromium)")
        }
        Err(e) => {
            eprintln!("SKIPPED the browser check: {browser}: {e} (install Debian's chromium)");
            None
        }
    }
}

/// The station, passes and pass pages in headless Chromium: rendered with no console
/// message (no script error, no blocked resource), the script live, the train diagram in
/// the DOM with the alarmed wheels marked; screenshots under the tests' output folder.
async fn in_a_browser(station: &Station, overloaded: &PassResult) {
    let shots = Path::new(env!("CARGO_TARGET_TMPDIR")).join("ui-screenshots");
    std::fs::create_dir_all(&shots).unwrap();
    let base = format!("http://{}", station.http);
    let pages = [
        ("station", "/ui".to_string()),
        ("passes", "/ui/passes".to_string()),
        ("pass", format!("/ui/passes/{}", overloaded.pass_id)),
    ];
    for (name, path) in pages {
        let url = format!("{base}{path}");
        // Chromium blocks: off the runtime's threads, which serve its requests.
        let args = vec!["--dump-dom".to_string(), url.clone()];
        let Some((dom, log)) = tokio::task::spawn_blocking(move || chromium(&args))
            .await
            .unwrap()
        else {
            return;
        };
        let console: Vec<&str> = log.lines().filter(|l| l.contains(":CONSOLE")).collect();
        assert!(console.is_empty(), "{url}: {console:#?}");
        assert!(
            dom.contains("data-script=\"on\""),
            "{url}: the script did not run: {dom}"
        );
        if name != "pass" {
            assert!(
                dom.contains("data-live=\"on\""),
                "{url}: no poll answered: {dom}"
            );
        }
        if name == "pass" {
            assert!(dom.contains("class=\"train\""), "{dom}");
            assert_eq!(dom.matches("data-alarmed=\"true\"").count(), 8, "{dom}");
        }
        let file = shots.join(format!("{name}.png"));
        let args = vec![
            format!("--screenshot={}", file.display()),
            "--window-size=1280,1100".to_string(),
            url.clone(),
        ];
        tokio::task::spawn_blocking(move || chromium(&args))
            .await
            .unwrap();
        let png = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        assert_eq!(&png[1..4], b"PNG", "{}", file.display());
    }
}

/// The wheel-condition site of `config/wheel-condition.toml` (nine points, 10 kHz behind
/// 1.5 kHz, wheel forces on), with the tests' short waits.
fn wheel_condition_config() -> StationConfig {
    let text = std::fs::read_to_string(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/wheel-condition.toml"),
    )
    .unwrap();
    let mut c = StationConfig::from_layers(&[(&text, "config/wheel-condition.toml")], [])
        .expect("the wheel-condition configuration");
    let t = test_config();
    (c.passes, c.station) = (t.passes, t.station);
    c
}

/// A station asked for wheel condition on a chain that cannot show an impact refuses to
/// start, naming the key; the shipped wheel-condition site is accepted.
#[test]
fn wheel_condition_on_a_weighing_chain_is_refused_by_name() {
    let e = StationConfig::from_layers(&[("[wheel_forces]\nenabled = true\n", "site.toml")], [])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("wheel_forces.enabled")
            && e.contains("cannot be assessed on a 1000 Hz chain behind a 20 Hz low-pass"),
        "{e}"
    );
    let c = wheel_condition_config();
    assert_eq!(c.layout.points.len(), 9);
    assert_eq!(
        (c.layout.sample_rate_hz, c.estimator.cutoff_hz),
        (10_000.0, Some(1500.0))
    );
    let e = StationConfig::from_layers(
        &[("[alarms]\ndynamic_ratio_alarm = 1.5\n", "site.toml")],
        [],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("alarms.dynamic_ratio_alarm"), "{e}");
}

/// The demo's flat wagon (a 60 mm flat on axle 11 left, 98 kN static, 16 m/s) over the
/// wheel-condition site with the Table 6 noise: the station fits every wheel's force,
/// finds the flat wheel's impacts once a turn, raises its wheel alarm over Zenoh, stores
/// and serves it, records the force histories, and the recording replays to the same
/// wheel condition.
#[tokio::test(flavor = "multi_thread")]
async fn a_flat_wheel_raises_its_alarm_over_zenoh_and_http_and_replays_to_the_same_result() {
    use railwim::model::simulate::{simulate, SimulationSpec};
    use railwim::model::vehicle::TrainSpec;
    let mut config = wheel_condition_config();
    // On the flat map this flat peaks at about 2.0 × static, on the shipped warning: this
    // site warns at 1.5, so that the test does not hang on the last percent.
    config.alarms.dynamic_ratio_warning = 1.5;
    let train = TrainSpec::load(&fixture("trains/flat-wagon.toml")).unwrap();
    let spec = SimulationSpec {
        speed: 16.0,
        rate: config.layout.sample_rate_hz,
        cutoff: config.estimator.cutoff_hz,
        noise: Some(Default::default()),
        seed: 1,
        ..SimulationSpec::default()
    };
    let layout = config.layout().unwrap();
    let mut pass = simulate(&train, &layout, &spec, &|_| {}).unwrap().recording;
    pass.station = "demo".into();
    let dir = tempfile::tempdir().unwrap();
    // The station's bank with the site's flat map (of the test's grid).
    let bank = bank_10_40().clone();
    bank.flats.set(crate::wheel_force::flat_map());
    let station =
        Station::start_with(config, dir.path(), Arc::new(bank), "test bank, flat map").await;
    let client = station.client().await;
    let alarms = client.declare_subscriber("wim/demo/alarm").await.unwrap();
    let mut clock = 0;
    let (r, _) = replay_and_wait(&client, &pass, ReplayOptions::default(), &mut clock).await;
    let wc = r.wheel_condition.as_ref().expect("a wheel condition");
    assert_eq!(wc.wheels.len(), 2 * r.estimate.as_ref().unwrap().axle_count);
    // A flat's strike is no fault of the weighing: its loads are the station's result.
    assert_eq!(r.status, PassStatus::Weighed, "{:?}", r.alarms);
    let flat = wc
        .wheels
        .iter()
        .find(|w| w.axle == 11 && w.side == Side::Left)
        .unwrap();
    println!(
        "flat wheel: peak {:.1} kN, ratio {:.3}, impacts {:?}, repeat {:?}, flat {:?}",
        flat.peak_kn, flat.dynamic_ratio, flat.impacts, flat.repeat_m, flat.flat
    );
    let measured = flat.flat.expect("the flat measured on the map");
    assert!((measured.length_mm - 60.0).abs() < 5.0, "{measured:?}");
    let repeat = flat.repeat_m.expect("the impacts repeat once a turn");
    assert!(
        (repeat - std::f64::consts::TAU * 0.46).abs() < 0.05,
        "{repeat}"
    );
    for w in wc
        .wheels
        .iter()
        .filter(|w| !(w.axle == 11 && w.side == Side::Left))
    {
        assert!(w.impacts.is_empty() && w.dynamic_ratio < 1.2, "{w:?}");
    }
    let wheel_alarms: Vec<&Alarm> = r
        .alarms
        .iter()
        .filter(|a| {
            matches!(
                a.kind(),
                "wheel-impact" | "wheel-dynamic-ratio" | "wheel-flat"
            )
        })
        .collect();
    // At the shipped flat levels (40 mm warning, 60 mm alarm), by the length measured.
    let (flat_level, flat_limit) = if measured.length_mm >= 60.0 {
        (railwim::station::alarms::Level::Alarm, 60.0)
    } else {
        (railwim::station::alarms::Level::Warning, 40.0)
    };
    assert!(
        matches!(
            wheel_alarms[..],
            [Alarm::WheelDynamicRatio {
                axle: 11,
                side: Side::Left,
                vehicle: Some(3),
                level: railwim::station::alarms::Level::Warning,
                ..
            }, Alarm::WheelFlat {
                axle: 11,
                side: Side::Left,
                vehicle: Some(3),
                level,
                limit_mm,
                ..
            }] if *level == flat_level && *limit_mm == flat_limit
        ),
        "{wheel_alarms:?}"
    );
    // Over Zenoh, once.
    let mut heard = Vec::new();
    while heard.len() < r.alarms.len() {
        let s = tokio::time::timeout(WAIT, alarms.recv_async())
            .await
            .expect("alarm messages")
            .unwrap();
        let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
        heard.push(v);
    }
    let flats: Vec<&Value> = heard
        .iter()
        .filter(|v| v["alarm"] == "wheel-flat")
        .collect();
    assert_eq!(flats.len(), 1, "{heard:?}");
    assert_eq!(
        (&flats[0]["axle"], &flats[0]["side"], &flats[0]["length_mm"]),
        (
            &Value::from(11),
            &Value::from("left"),
            &Value::from(measured.length_mm)
        )
    );
    let wheel: Vec<&Value> = heard
        .iter()
        .filter(|v| v["alarm"] == "wheel-dynamic-ratio")
        .collect();
    assert_eq!(wheel.len(), 1, "{heard:?}");
    assert_eq!(
        (&wheel[0]["axle"], &wheel[0]["side"], &wheel[0]["level"]),
        (
            &Value::from(11),
            &Value::from("left"),
            &Value::from("warning")
        )
    );
    // Stored and served: the alarm, the result's indicators, the histories, the count.
    let (_, list) = station.get_json("/alarms").await;
    assert!(list
        .as_array()
        .unwrap()
        .iter()
        .any(|a| a["alarm"] == "wheel-dynamic-ratio" && a["pass_id"] == r.pass_id.as_str()));
    let (code, served) = station.get_json(&format!("/passes/{}", r.pass_id)).await;
    assert_eq!(code, 200);
    assert_eq!(served["wheel_condition"], serde_json::to_value(wc).unwrap());
    // The pass page shows every wheel, the flat one marked, with its flat's length.
    let (code, page) = station.get(&format!("/ui/passes/{}", r.pass_id)).await;
    assert_eq!(code, 200);
    let page = String::from_utf8(page).unwrap();
    let wheels = &page[page.find("<h2>Wheel condition</h2>").expect("the section")..];
    let wheels = &wheels[..wheels.find("</table>").unwrap()];
    assert_eq!(wheels.matches("<tr>").count(), 1 + wc.wheels.len());
    assert_eq!(
        wheels.matches("<span class=\"alarm\">").count(),
        1,
        "{wheels}"
    );
    let row = &wheels[wheels.find("<span class=\"alarm\">").unwrap()..];
    let row = &row[..row.find("</tr>").unwrap()];
    assert!(row.contains(" 11</td><td>left</td>"), "{row}");
    assert!(
        row.contains(&format!("<td>{:.0} ± ", measured.length_mm)),
        "{row}"
    );
    let (code, forces) = station
        .get_json(&format!("/passes/{}/wheel-forces", r.pass_id))
        .await;
    assert_eq!(code, 200);
    let forces = forces.as_array().unwrap();
    assert_eq!(forces.len(), wc.wheels.len());
    assert!(forces
        .iter()
        .all(|f| f["forces_n"].as_array().is_some_and(|q| q.len() > 100)));
    assert_eq!(
        station
            .metric("railwim_alarms_total", "wheel-dynamic-ratio")
            .await,
        1.0
    );
    assert_eq!(
        station.metric("railwim_alarms_total", "wheel-flat").await,
        1.0
    );
    // The recording holds the histories, and replays to the same wheel condition.
    let bytes = station.recording(&r.pass_id).await;
    let topics = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap().channel.topic.clone())
        .collect::<std::collections::BTreeSet<_>>();
    assert!(topics.contains("/wheel_forces"), "{topics:?}");
    let again = read_pass_from_bytes(&bytes).unwrap();
    let (r2, _) = replay_and_wait(&client, &again, ReplayOptions::default(), &mut clock).await;
    assert_eq!(r2.wheel_condition, r.wheel_condition);
    let _ = tokio::time::timeout(Duration::from_secs(2), client.close()).await;
    station.stop().await;
}
