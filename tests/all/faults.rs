//! The fault matrix of #12 on the real binary: `railwim serve` started as a child
//! process on a temporary data directory and free loopback ports, fed over Zenoh by this
//! process as the amplifiers and the wheel detector would, then killed, restarted,
//! starved of disk, or sent hostile input. Each case asserts that no pass is lost,
//! duplicated or wrong: in the store (over HTTP), on the bus, and on disk. The waits are
//! on the station's own log lines (JSON on stderr), each bounded by [`WAIT`].
//!
//! The disk cases mount a small tmpfs, which needs root; elsewhere they are skipped with
//! a message.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

use railwim::estimate::basis::{parameter_hash, BasisBank};
use railwim::io::recording::{read_pass, read_pass_from_bytes};
use railwim::pass::PassRecording;
use railwim::service::bus;
use railwim::service::replay::{
    pass_results, replay, wait_for_result, ReplayOptions, ReplayReport,
};
use railwim::service::{now_ns, RECORDINGS_DIR};
use railwim::station::result::{PassResult, PassStatus};
use serde_json::{json, Value};
use tokio::sync::mpsc;
use zenoh::Session;

use crate::common::{client_of, fixture, free_port, http_get};
use crate::estimate::bank_10_40;

/// The bound of every wait: a failure, never a hang.
const WAIT: Duration = Duration::from_secs(60);

/// The embedded default station's two points, cut from the test bank (its functions
/// at those positions; its hash that of a bank built for them).
fn two_point_bank() -> &'static BasisBank {
    static BANK: OnceLock<BasisBank> = OnceLock::new();
    BANK.get_or_init(|| {
        let full = bank_10_40();
        let keep: Vec<usize> = [60.3, 65.1]
            .iter()
            .map(|x| {
                full.points
                    .iter()
                    .position(|p| (p - x).abs() < 1e-9)
                    .unwrap()
            })
            .collect();
        let mut strain = Vec::new();
        for s in 0..full.speeds.len() {
            for &p in &keep {
                let at = (s * full.points.len() + p) * full.len;
                strain.extend_from_slice(&full.strain[at..at + full.len]);
            }
        }
        let points = vec![60.3, 65.1];
        BasisBank {
            hash: parameter_hash(&full.params, &points),
            points,
            strain,
            ..full.clone()
        }
    })
}

fn fixture_pass(name: &str) -> PassRecording {
    read_pass(&fixture(&format!("passes/{name}.mcap"))).expect("fixture pass")
}

/// A `railwim serve` process.
struct Station {
    child: Child,
    lines: mpsc::UnboundedReceiver<String>,
    http: std::net::SocketAddr,
    endpoint: String,
    data: PathBuf,
}

impl Station {
    /// Starts the station on `data` (its bank saved there first) and waits until it runs.
    async fn start(data: &Path) -> Station {
        let bank = data.join("basis.bank");
        if !bank.exists() {
            two_point_bank().save(&bank).unwrap();
        }
        Station::spawn(data, &[]).await.expect("the station starts")
    }

    /// Spawns `railwim serve` with `extra` arguments and waits until it runs; its exit
    /// status and all it said if it ends first.
    async fn spawn(data: &Path, extra: &[&str]) -> Result<Station, (ExitStatus, String)> {
        let mut s = Station::launch(data, extra);
        match s.log("station running").await {
            Ok(_) => Ok(s),
            Err(said) => Err((s.child.wait().unwrap(), said)),
        }
    }

    /// Spawns `railwim serve` with `extra` arguments, on fresh loopback ports.
    fn launch(data: &Path, extra: &[&str]) -> Station {
        let (zport, hport) = (free_port(), free_port());
        let endpoint = format!("tcp/127.0.0.1:{zport}");
        let config = data.with_extension(format!("{zport}.toml"));
        std::fs::write(
            &config,
            format!(
                "[station]\nmax_pass_s = 60.0\nstatus_period_s = 0.5\n\
                 [zenoh]\nlisten = [\"{endpoint}\"]\n\
                 [http]\nbind = \"127.0.0.1:{hport}\"\n\
                 [data]\ndir = {:?}\n\
                 [passes]\nmessage_wait_s = 1.5\n\
                 [basis]\nspeed_min = 10.0\nspeed_max = 40.0\nspeeds = 31\n",
                data.display().to_string()
            ),
        )
        .unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_railwim"))
            .arg("serve")
            .arg("--config")
            .arg(&config)
            .args(["--log-format", "json"])
            .args(extra)
            .env("RUST_LOG", "info,zenoh=warn,zenoh_transport=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("railwim serve");
        let (tx, lines) = mpsc::unbounded_channel();
        let stderr = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        Station {
            child,
            lines,
            http: format!("127.0.0.1:{hport}").parse().unwrap(),
            endpoint,
            data: data.to_path_buf(),
        }
    }

    /// Waits for a log line holding `needle`; `Err` with all it said if the station
    /// ends first.
    async fn log(&mut self, needle: &str) -> Result<String, String> {
        let mut said = String::new();
        let deadline = tokio::time::Instant::now() + WAIT;
        loop {
            match tokio::time::timeout_at(deadline, self.lines.recv()).await {
                Ok(Some(line)) if line.contains(needle) => return Ok(line),
                Ok(Some(line)) => {
                    said.push_str(&line);
                    said.push('\n');
                }
                Ok(None) => return Err(said),
                Err(_) => panic!("no log line with {needle:?} within {WAIT:?}; it said:\n{said}"),
            }
        }
    }

    async fn expect_log(&mut self, needle: &str) -> Value {
        let line = self
            .log(needle)
            .await
            .unwrap_or_else(|said| panic!("the station ended before {needle:?}:\n{said}"));
        serde_json::from_str(&line).unwrap_or(Value::Null)
    }

    /// SIGTERM, and the exit status once the station has stopped.
    async fn terminate(mut self) -> ExitStatus {
        let pid = self.child.id().to_string();
        assert!(Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success());
        // Its stderr closes when it exits.
        while tokio::time::timeout(WAIT, self.lines.recv())
            .await
            .expect("the station stops within its bound")
            .is_some()
        {}
        self.child.wait().unwrap()
    }

    /// SIGKILL, at once.
    fn kill9(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    async fn get_json(&self, path: &str) -> (u16, Value) {
        let (code, body) = http_get(self.http, path).await;
        let v = serde_json::from_slice(&body).unwrap_or(Value::Null);
        (code, v)
    }

    /// Every stored pass, newest first.
    async fn passes(&self) -> Vec<Value> {
        let (code, v) = self.get_json("/passes?limit=1000").await;
        assert_eq!(code, 200, "{v}");
        v.as_array().cloned().unwrap_or_default()
    }

    async fn client(&self) -> Session {
        client_of(&self.endpoint).await
    }

    fn recordings(&self) -> PathBuf {
        self.data.join(RECORDINGS_DIR)
    }
}

impl Drop for Station {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Replays `pass` at full speed, after `clock` (where the channels' time stands), and
/// returns what went out; `clock` moves to its end.
async fn send(client: &Session, pass: &PassRecording, clock: &mut u64) -> ReplayReport {
    let opts = ReplayOptions {
        start_ns: Some(now_ns().max(*clock + 500_000_000)),
        ..ReplayOptions::default()
    };
    let report = replay(client, pass, &opts).await.expect("replay");
    *clock = report.end_ns;
    report
}

/// Publishes `body` on `key` as JSON of schema `schema`.
async fn put(client: &Session, key: &str, schema: &str, body: &Value) {
    client
        .put(key, body.to_string())
        .encoding(bus::json_encoding(schema))
        .await
        .unwrap();
}

/// Sends `pass` and waits for its result on the bus.
async fn weigh(client: &Session, pass: &PassRecording, clock: &mut u64) -> PassResult {
    let results = pass_results(client, "demo").await.unwrap();
    let report = send(client, pass, clock).await;
    wait_for_result(&results, |r| report.is_result(r, true), WAIT)
        .await
        .expect("the station publishes the pass")
}

/// No `.partial` file is left in the recordings directory.
fn no_partial_files(dir: &Path) {
    let partial: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".partial"))
        .map(|e| e.file_name())
        .collect();
    assert!(partial.is_empty(), "left behind: {partial:?}");
}

/// The pass numbers of the stored passes: each once.
fn numbers(passes: &[Value]) -> Vec<u64> {
    let mut n: Vec<u64> = passes
        .iter()
        .map(|p| {
            let id = p["pass_id"].as_str().unwrap();
            id.rsplit('-').next().unwrap().parse().unwrap()
        })
        .collect();
    n.sort();
    let before = n.len();
    n.dedup();
    assert_eq!(n.len(), before, "a pass id used twice: {passes:?}");
    n
}

#[tokio::test(flavor = "multi_thread")]
async fn a_resent_axle_message_and_a_second_train_in_its_window_weigh_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut st = Station::start(dir.path()).await;
    let client = st.client().await;
    let results = pass_results(&client, "demo").await.unwrap();
    let mut clock = 0;
    let report = send(&client, &fixture_pass("benchmark"), &mut clock).await;
    // The detector's retry, and another train id for the same window.
    let mut body = serde_json::to_value(&report.train).unwrap();
    put(&client, "wim/demo/train", "railwim.Train", &body).await;
    body["train_id"] = json!("a second train");
    put(&client, "wim/demo/train", "railwim.Train", &body).await;
    st.expect_log("axle message again").await;
    let conflict = st.expect_log("\"reason\":\"conflict\"").await;
    assert!(
        conflict.to_string().contains("a second train"),
        "{conflict}"
    );
    let r = wait_for_result(&results, |r| report.is_result(r, true), WAIT)
        .await
        .expect("the pass");
    assert_eq!(r.status, PassStatus::Weighed);
    let passes = st.passes().await;
    assert_eq!(passes.len(), 1, "{passes:?}");
    let (_, metrics) = http_get(st.http, "/metrics").await;
    let metrics = String::from_utf8(metrics).unwrap();
    assert!(
        metrics
            .lines()
            .any(|l| l.starts_with("railwim_passes_opened_total") && l.ends_with(" 1")),
        "{metrics}"
    );
    assert!(
        results.try_recv().unwrap().is_none(),
        "a second result went out"
    );
}

/// The first `share` of a pass's samples: a train cut off mid-pass.
fn cut(pass: &PassRecording, share: f64) -> PassRecording {
    let mut p = pass.clone();
    for c in &mut p.channels {
        let n = (c.samples.len() as f64 * share) as usize;
        c.samples.truncate(n);
    }
    p
}

/// Every message of a recording valid under the schema embedded in it; the number of
/// `null` samples.
fn valid_under_its_schemas(bytes: &[u8]) -> usize {
    let mut nulls = 0;
    for m in mcap::MessageStream::new(bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().expect("a schema");
        let schema: Value = serde_json::from_slice(&schema.data).unwrap();
        let msg: Value = serde_json::from_slice(&m.data).unwrap();
        if let Some(Value::Array(s)) = msg.get("samples") {
            nulls += s.iter().filter(|v| v.is_null()).count();
        }
        crate::recording::validate(&schema, &schema, &msg, &m.channel.topic)
            .unwrap_or_else(|e| panic!("{e}"));
    }
    nulls
}

/// A station with a train cut off mid-pass sent to it: the station, its client, the
/// open pass's id and the channels' clock.
async fn mid_pass(dir: &Path) -> (Station, Session, String, u64) {
    let mut st = Station::start(dir).await;
    let client = st.client().await;
    let mut clock = 0;
    send(&client, &cut(&fixture_pass("benchmark"), 0.6), &mut clock).await;
    let opened = st.expect_log("pass opened").await;
    let id = opened["fields"]["pass_id"].as_str().unwrap().to_string();
    (st, client, id, clock)
}

#[tokio::test(flavor = "multi_thread")]
async fn sigterm_mid_pass_stores_and_records_the_partial_pass_valid_under_its_schema() {
    let dir = tempfile::tempdir().unwrap();
    let (st, _client, id, _) = mid_pass(dir.path()).await;
    let data = st.data.clone();
    let recordings = st.recordings();
    assert!(st.terminate().await.success());
    let store = railwim::io::store::Store::open(&data.join(railwim::service::STORE_FILE)).unwrap();
    let r: PassResult = store
        .pass(&id)
        .unwrap()
        .expect("the partial pass is stored");
    assert!(
        r.assembly_flags
            .iter()
            .any(|f| matches!(f, railwim::station::passes::PassFlag::Shutdown)),
        "{:?}",
        r.assembly_flags
    );
    let file = r.recording.expect("recorded");
    let bytes = std::fs::read(recordings.join(&file)).unwrap();
    let nulls = valid_under_its_schemas(&bytes);
    assert!(nulls > 1000, "the cut pass misses samples: {nulls} null");
    no_partial_files(&recordings);
}

#[tokio::test(flavor = "multi_thread")]
async fn kill_9_mid_pass_then_restart_never_reuses_its_pass_id() {
    let dir = tempfile::tempdir().unwrap();
    let (st, client, killed, mut clock) = mid_pass(dir.path()).await;
    st.kill9();
    drop(client);
    let mut st = Station::start(dir.path()).await;
    let client = st.client().await;
    let r = weigh(&client, &fixture_pass("benchmark"), &mut clock).await;
    assert_eq!(r.status, PassStatus::Weighed);
    assert_ne!(r.pass_id, killed);
    let passes = st.passes().await;
    assert_eq!(passes.len(), 1, "only the whole pass is stored: {passes:?}");
    st.expect_log("recording written").await;
    no_partial_files(&st.recordings());
}

#[tokio::test(flavor = "multi_thread")]
async fn kill_9_just_after_a_result_leaves_no_dangling_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mut clock = 0;
    let mut ids = Vec::new();
    for _ in 0..3 {
        let st = Station::start(dir.path()).await;
        let client = st.client().await;
        let r = weigh(&client, &fixture_pass("benchmark"), &mut clock).await;
        st.kill9();
        ids.push(r.pass_id);
    }
    let st = Station::start(dir.path()).await;
    no_partial_files(&st.recordings());
    let passes = st.passes().await;
    assert_eq!(numbers(&passes).len(), 3, "{passes:?}");
    for id in &ids {
        let (code, r) = st.get_json(&format!("/passes/{id}")).await;
        assert_eq!(code, 200, "{id}: {r}");
        // A recording named is there to download; else the pass says it has none.
        let (code, body) = http_get(st.http, &format!("/passes/{id}/recording")).await;
        match r["recording"].as_str() {
            Some(_) => {
                assert_eq!(code, 200, "{id}: {}", String::from_utf8_lossy(&body));
                read_pass_from_bytes(&body).unwrap();
            }
            None => assert_eq!(code, 404),
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn an_oversized_batch_does_not_blind_its_channel() {
    let dir = tempfile::tempdir().unwrap();
    let mut st = Station::start(dir.path()).await;
    let client = st.client().await;
    // 1,000,000 samples, under the 2^20 limit: 1000 s at 1 kHz.
    let big =
        json!({ "sample_rate_hz": 1000.0, "start_ns": now_ns(), "samples": vec![0.0; 1_000_000] });
    put(
        &client,
        "wim/demo/strain/m1/left",
        "railwim.StrainBatch",
        &big,
    )
    .await;
    st.expect_log("\"reason\":\"oversized\"").await;
    let mut clock = 0;
    let r = weigh(&client, &fixture_pass("benchmark"), &mut clock).await;
    assert_eq!(r.status, PassStatus::Weighed, "{:?}", r.assembly_flags);
    assert!(r.assembly_flags.is_empty(), "{:?}", r.assembly_flags);
}

#[tokio::test(flavor = "multi_thread")]
async fn an_axle_message_timed_in_1970_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut st = Station::start(dir.path()).await;
    let client = st.client().await;
    let mut train = serde_json::to_value(&fixture_pass("benchmark").train).unwrap();
    train["first_axle_time_ns"] = json!(1_000_000_000u64);
    train.as_object_mut().unwrap().remove("axle_times_ns");
    put(&client, "wim/demo/train", "railwim.Train", &train).await;
    st.expect_log("\"reason\":\"clock\"").await;
    let mut clock = 0;
    let r = weigh(&client, &fixture_pass("benchmark"), &mut clock).await;
    assert_eq!(r.status, PassStatus::Weighed);
    let passes = st.passes().await;
    assert_eq!(passes.len(), 1, "{passes:?}");
    assert!(passes[0]["time_ns"].as_u64().unwrap() > 1_700_000_000_000_000_000);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_corrupt_bank_is_refused_or_rebuilt_never_loaded() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("given.bank");
    two_point_bank().save(&path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.len() / 2;
    bytes[at..at + 4].iter_mut().for_each(|b| *b ^= 0x5a);
    std::fs::write(&path, &bytes).unwrap();
    // Given explicitly: refused, naming the file, and the station does not start.
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let given = path.display().to_string();
    let Err((status, said)) = Station::spawn(&data, &["--bank", &given]).await else {
        panic!("the station started on a corrupt bank");
    };
    assert!(!status.success());
    assert!(said.contains("checksum") && said.contains(&given), "{said}");
    // As the station's own bank: named corrupt, and rebuilt (not waited for).
    std::fs::write(data.join("basis.bank"), &bytes).unwrap();
    let mut st = Station::launch(&data, &[]);
    let line = st.expect_log("rebuilding it").await;
    assert!(line.to_string().contains("checksum"), "{line}");
}

/// A tmpfs mounted on a fresh directory, unmounted when dropped.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    /// A tmpfs of `size` (e.g. `8m`); None, with a message, where mounting is not
    /// allowed (not root).
    fn mount(size: &str) -> Option<Tmpfs> {
        let dir = tempfile::tempdir().unwrap();
        let mounted = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !mounted {
            eprintln!("skipped: cannot mount a tmpfs here (the disk cases need root)");
            return None;
        }
        Some(Tmpfs { dir })
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount")
            .arg("-l")
            .arg(self.dir.path())
            .status();
    }
}

/// Fills the file system of `path` to the last byte.
fn fill(path: &Path) {
    use std::io::Write;
    let mut f = std::fs::File::create(path).unwrap();
    let block = vec![0x55u8; 4096];
    while f.write_all(&block).and_then(|()| f.sync_all()).is_ok() {}
    for _ in 0..4096 {
        if f.write_all(&block[..1])
            .and_then(|()| f.sync_all())
            .is_err()
        {
            break;
        }
    }
}

/// A station on `<fs>/data` that has weighed and recorded one pass and is healthy:
/// the station, its client, the pass sent, the channels' clock and the first result.
async fn healthy_on(fs: &Tmpfs) -> (Station, Session, PassRecording, u64, PassResult) {
    let data = fs.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let mut st = Station::start(&data).await;
    let client = st.client().await;
    let pass = fixture_pass("benchmark");
    let mut clock = 0;
    let first = weigh(&client, &pass, &mut clock).await;
    st.expect_log("recording written").await;
    let (code, h) = st.get_json("/health").await;
    assert_eq!(code, 200, "{h}");
    (st, client, pass, clock, first)
}

/// The disk fills: the next pass waits unpublished while `/health` is degraded, and goes
/// out once, with a new id, when the disk takes writes again; after a restart the ids go
/// on past it.
#[tokio::test(flavor = "multi_thread")]
async fn a_full_disk_holds_results_until_the_store_takes_them() {
    let Some(fs) = Tmpfs::mount("8m") else {
        return;
    };
    let (mut st, client, pass, mut clock, a) = healthy_on(&fs).await;
    let data = st.data.clone();
    let filler = fs.path().join("filler");
    fill(&filler);
    let results = pass_results(&client, "demo").await.unwrap();
    let report = send(&client, &pass, &mut clock).await;
    let failed = st.expect_log("output failed").await;
    assert_eq!(failed["fields"]["what"], "store", "{failed}");
    let (code, h) = st.get_json("/health").await;
    assert_eq!((code, h["status"].as_str()), (503, Some("degraded")), "{h}");
    assert!(h["problems"].to_string().contains("waiting"), "{h}");
    assert!(
        results.try_recv().unwrap().is_none(),
        "published before it was stored"
    );
    std::fs::remove_file(&filler).unwrap();
    let b = wait_for_result(&results, |r| report.is_result(r, true), WAIT)
        .await
        .expect("the waiting result goes out once the store takes it");
    assert_ne!(a.pass_id, b.pass_id);
    st.expect_log("recording written").await;
    let (code, h) = st.get_json("/health").await;
    assert_eq!(code, 200, "{h}");
    assert!(results.try_recv().unwrap().is_none(), "published twice");
    assert!(st.terminate().await.success());
    let st = Station::start(&data).await;
    let client = st.client().await;
    let c = weigh(&client, &pass, &mut clock).await;
    let n = numbers(&st.passes().await);
    assert_eq!(n.len(), 3, "{n:?}");
    assert_eq!(
        n.last().copied(),
        c.pass_id.rsplit('-').next().and_then(|x| x.parse().ok())
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn read_only_recordings_degrade_the_health_and_a_read_only_store_stops_the_start() {
    let Some(fs) = Tmpfs::mount("8m") else {
        return;
    };
    let (mut st, client, pass, mut clock, _) = healthy_on(&fs).await;
    let data = st.data.clone();
    // The recordings go read-only (a bind mount over them): the pass is still stored
    // and published, without a recording, and /health says why.
    let recordings = st.recordings();
    let ro = ReadOnly::mount(&recordings);
    let b = weigh(&client, &pass, &mut clock).await;
    let failed = st.expect_log("output failed").await;
    assert_eq!(failed["fields"]["what"], "recording", "{failed}");
    let (code, h) = st.get_json("/health").await;
    assert_eq!(code, 503, "{h}");
    assert!(
        h["problems"].to_string().contains("recording failing"),
        "{h}"
    );
    let (code, stored) = st.get_json(&format!("/passes/{}", b.pass_id)).await;
    assert_eq!(
        (code, &stored["recording"]),
        (200, &Value::Null),
        "{stored}"
    );
    drop(ro);
    weigh(&client, &pass, &mut clock).await;
    st.expect_log("recording written").await;
    let (code, h) = st.get_json("/health").await;
    assert_eq!(code, 200, "{h}");
    assert!(st.terminate().await.success());
    // The whole data directory read-only: the station does not start, and says where.
    let _ro = ReadOnly::mount(&data);
    let Err((status, said)) = Station::spawn(&data, &[]).await else {
        panic!("the station started on a read-only store");
    };
    assert!(!status.success());
    assert!(
        said.contains("railwim.sqlite") || said.contains(&data.display().to_string()),
        "{said}"
    );
}

/// A read-only bind mount of a directory over itself, undone when dropped.
struct ReadOnly(PathBuf);

impl ReadOnly {
    fn mount(dir: &Path) -> ReadOnly {
        let ok = Command::new("mount")
            .arg("--bind")
            .arg(dir)
            .arg(dir)
            .status()
            .unwrap()
            .success();
        assert!(ok, "mount --bind");
        let ok = Command::new("mount")
            .args(["-o", "remount,ro,bind"])
            .arg(dir)
            .status()
            .unwrap()
            .success();
        assert!(ok, "remount read-only");
        ReadOnly(dir.to_path_buf())
    }
}

impl Drop for ReadOnly {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_peer_that_leaves_and_returns_is_weighed_again() {
    let dir = tempfile::tempdir().unwrap();
    let st = Station::start(dir.path()).await;
    let pass = fixture_pass("benchmark");
    let mut clock = 0;
    let first = st.client().await;
    let a = weigh(&first, &pass, &mut clock).await;
    first.close().await.unwrap();
    let again = st.client().await;
    let b = weigh(&again, &pass, &mut clock).await;
    assert_eq!(
        (a.status, b.status),
        (PassStatus::Weighed, PassStatus::Weighed)
    );
    assert_eq!(numbers(&st.passes().await).len(), 2);
}
