//! Helpers shared by the integration tests.

use std::path::PathBuf;

use railwim::layout::Layout;
use railwim::model::integrator::{run, Kinematics, RunRequest};
use railwim::model::track::{Mesh, MeshParams, SparseVec, Track, TrackParams};
use railwim::model::vehicle::TrainSpec;
use railwim::model::vehicle::{FictitiousLoad, Train};
use railwim::pass::Side;

pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(rel)
}

pub fn benchmark_train() -> TrainSpec {
    TrainSpec::load(&fixture("trains/benchmark.toml")).expect("benchmark train")
}

pub fn layout(name: &str) -> Layout {
    Layout::load(&fixture(&format!("layouts/{name}.toml"))).expect("layout")
}

/// Static rail-foot strain (µε) at `at` under a load vector `load` (N per DOF).
pub fn static_strain(track: &Track, load: &SparseVec, at: f64) -> f64 {
    let mut u = vec![0.0; track.n_dofs()];
    load.axpy(1.0, &mut u);
    track
        .stiffness
        .cholesky()
        .expect("SPD")
        .solve_in_place(&mut u);
    track.strain_functional(at).expect("on track").dot(&u) * 1e6
}

/// A track and mesh refined at `points`.
pub fn track_with(params: &TrackParams, mesh: &MeshParams, points: &[f64]) -> Track {
    Track::assemble(params, Mesh::build(params, mesh, points).expect("mesh")).expect("track")
}

pub fn rel_err(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

/// Rail-foot strain (strain, not µε) at `point` under the Table 8 fictitious load starting
/// at `start` and running at `speed` for `duration`, sampled at `rate` with steps of at
/// most `dt_max` (the travel per step is not limited further).
pub fn fictitious_strain(
    track: &Track,
    point: f64,
    start: f64,
    speed: f64,
    duration: f64,
    rate: f64,
    dt_max: f64,
) -> Vec<f64> {
    let train = Train::fictitious(&FictitiousLoad::default());
    let req = RunRequest {
        track,
        vehicles: train.half_vehicles(Side::Left),
        axles: &train.axles,
        kinematics: Kinematics {
            first_axle: start,
            speed,
            accel: 0.0,
        },
        duration,
        output_rate: rate,
        dt_max,
        max_step_travel: 1.0,
        points: &[point],
        record_contact: false,
        side: railwim::pass::Side::Left,
    };
    run(&req, &mut |_| {}).expect("run").strain.swap_remove(0)
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// A plain HTTP/1.1 GET on loopback.
pub async fn http_get(addr: std::net::SocketAddr, path: &str) -> (u16, Vec<u8>) {
    let (code, _, body) = http_get_with_head(addr, path).await;
    (code, body)
}

/// A plain HTTP/1.1 GET on loopback: status, the header (lower case) and the body.
pub async fn http_get_with_head(addr: std::net::SocketAddr, path: &str) -> (u16, String, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    tokio::io::AsyncWriteExt::write_all(&mut s, req.as_bytes())
        .await
        .unwrap();
    let mut buf = Vec::new();
    tokio::io::AsyncReadExt::read_to_end(&mut s, &mut buf)
        .await
        .unwrap();
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a header");
    let head = String::from_utf8_lossy(&buf[..split]).to_ascii_lowercase();
    let code: u16 = head.split(' ').nth(1).unwrap().parse().unwrap();
    let mut body = buf[split + 4..].to_vec();
    if head.contains("transfer-encoding: chunked") {
        let mut out = Vec::new();
        let mut rest = &body[..];
        loop {
            let nl = rest.windows(2).position(|w| w == b"\r\n").unwrap();
            let n = usize::from_str_radix(std::str::from_utf8(&rest[..nl]).unwrap().trim(), 16)
                .unwrap();
            if n == 0 {
                break;
            }
            out.extend_from_slice(&rest[nl + 2..nl + 2 + n]);
            rest = &rest[nl + 4 + n..];
        }
        body = out;
    }
    (code, head, body)
}

/// A Zenoh peer session connected to `endpoint` only (no scouting, no listening).
pub async fn client_of(endpoint: &str) -> zenoh::Session {
    railwim::service::bus::open(&railwim::service::bus::ZenohSection {
        mode: "peer".into(),
        listen: Vec::new(),
        connect: vec![endpoint.to_string()],
        multicast_scouting: false,
    })
    .await
    .expect("client session")
}
