//! `railwim serve`: the station daemon on its configuration (the embedded default
//! unless `--config`), with `--demo` traffic when no amplifiers are attached.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, ValueEnum};

use crate::estimate::basis::{BankFileError, BasisBank};
use crate::service::config::StationConfig;
use crate::service::{self, Resources};
use crate::station::events::Metrics;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Human,
    Json,
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Station configuration (TOML); default: the embedded config/station.toml. Repeat
    /// it to lay files over each other, e.g. the fragment `railwim calibrate` wrote last.
    #[arg(long)]
    config: Vec<PathBuf>,
    /// Run the built-in traffic generator: simulated trains on the station's own keys.
    #[arg(long)]
    demo: bool,
    /// A basis bank file to use; it is refused when it does not match the configuration.
    /// Default: `<data.dir>/basis.bank`, rebuilt when missing or out of date.
    #[arg(long)]
    bank: Option<PathBuf>,
    /// Log format on stderr.
    #[arg(long, value_enum, default_value_t = LogFormat::Human)]
    log_format: LogFormat,
}

/// Installs the tracing subscriber (RUST_LOG filters; default `info`).
pub(crate) fn init_logging(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn,zenoh_transport=warn"));
    // Colour only on a terminal: a log file or journal gets plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Human => b.try_init(),
        LogFormat::Json => b.json().try_init(),
    };
}

/// The station's bank: `explicit` must match; the default file is rebuilt if it does not.
pub fn station_bank(
    config: &StationConfig,
    data_dir: &Path,
    explicit: Option<&Path>,
) -> Result<(BasisBank, String)> {
    let points = config.layout()?.positions();
    let params = &config.basis;
    if let Some(path) = explicit {
        let bank = BasisBank::load(path)?;
        bank.check(params, &points)
            .with_context(|| format!("basis bank {}", path.display()))?;
        return Ok((bank, path.display().to_string()));
    }
    let path = data_dir.join("basis.bank");
    match BasisBank::load(&path) {
        Ok(bank) => match bank.check(params, &points) {
            Ok(()) => return Ok((bank, path.display().to_string())),
            Err(e) => tracing::warn!(bank = %path.display(), "{e}; rebuilding it"),
        },
        Err(BankFileError::Io { .. }) => {
            tracing::info!(bank = %path.display(), "no basis bank yet; building it")
        }
        Err(e) => tracing::warn!("{e}; rebuilding it"),
    }
    let started = std::time::Instant::now();
    let bank = BasisBank::build(params, &points, &|_| {})?;
    tracing::info!(
        speeds = bank.speeds.len(),
        points = points.len(),
        seconds = started.elapsed().as_secs_f64(),
        "basis bank built"
    );
    bank.save(&path)?;
    Ok((bank, format!("{} (built at start)", path.display())))
}

/// A wheel-condition site's flat map, from the data directory when it matches the
/// configuration, else built and kept there; set in `bank`.
pub fn station_flat_map(config: &StationConfig, data_dir: &Path, bank: &BasisBank) -> Result<()> {
    if !config.wheel_forces.enabled {
        return Ok(());
    }
    let path = data_dir.join("flat.map");
    let map = flat_map_at(
        &path,
        &config.flat_map,
        &config.basis,
        OtherSettings::Rebuild,
    )?;
    bank.flats.set(std::sync::Arc::new(map));
    Ok(())
}

/// What to do with a whole map at the path that was built for other settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OtherSettings {
    /// Build the map asked for over it: the station's own data, or a campaign's.
    Rebuild,
    /// Refuse, and keep it: a file the user named, perhaps a station's.
    Keep,
}

/// The flat map at `path` when it matches `spec` on the bank's track, else built and
/// written there (said on the log and on stderr: a build takes some 20 s). A map of other
/// settings there, of a later railwim's map version, or a file that is no flat map at all
/// (not JSON, or without a map's spec and cells), is rebuilt or kept as `other` says; a
/// damaged map, or one of an older version (of no use to this railwim or a later one), is
/// rebuilt. Anything but a regular file is refused.
pub fn flat_map_at(
    path: &Path,
    spec: &crate::estimate::flat_map::FlatMapSpec,
    basis: &crate::estimate::basis::BasisParams,
    other: OtherSettings,
) -> Result<crate::estimate::flat_map::FlatMap> {
    use crate::estimate::flat_map::{FlatMap, MAP_VERSION};
    use crate::estimate::EstimateError;
    if path.is_dir() {
        bail!("the flat map {} is a directory", path.display());
    }
    let why = match FlatMap::load(path, spec, &basis.track, &basis.mesh) {
        Ok(map) => return Ok(map),
        Err(e @ EstimateError::FlatMapOfOtherSettings { .. }) if other == OtherSettings::Keep => {
            bail!(
                "{e}. It is kept: give another path, or remove it to build one for these settings"
            )
        }
        Err(e @ EstimateError::FlatMapOfAnotherVersion { version, .. })
            if version > u64::from(MAP_VERSION) && other == OtherSettings::Keep =>
        {
            bail!("{e}. It is kept: give another path, or remove it to build one for this railwim")
        }
        // A file named by mistake (a recording, the bank) is never built over; nor is
        // anything but a regular file, wherever it is.
        Err(e @ EstimateError::NotAFlatMap { .. })
            if other == OtherSettings::Keep || !path.is_file() =>
        {
            bail!("{e}. It is kept: give another path, or remove it to build a map there")
        }
        Err(e) if path.exists() => {
            tracing::warn!("{e}; rebuilding it");
            format!("{e}; rebuilding it")
        }
        Err(_) => {
            tracing::info!(map = %path.display(), "no flat map yet; building it");
            format!("no flat map at {} yet; building it", path.display())
        }
    };
    // The command line's tools log nowhere: they say it on stderr.
    if !tracing::dispatcher::has_been_set() {
        eprintln!("note: {why} (some 20 s on 2 cores)");
    }
    // Where it will be written is tried before the build, not after it.
    crate::file::check_writable(path)
        .with_context(|| format!("cannot write the flat map at {}", path.display()))?;
    let started = std::time::Instant::now();
    let map = FlatMap::build(spec, &basis.track, &basis.mesh)?;
    tracing::info!(
        cells = spec.lengths_mm.len() * spec.speeds.len() * spec.static_loads_kn.len(),
        seconds = started.elapsed().as_secs_f64(),
        "flat map built"
    );
    map.save(path)?;
    Ok(map)
}

/// Keeps the station's resident memory from creeping up over a long run: glibc raises its
/// mmap threshold each time a large block is freed, after which the per-pass windows
/// (tens of MB at 10 kHz) come from the heap arenas and stay resident once freed. A fixed
/// threshold keeps them mmapped, returned to the system when freed, and two arenas keep
/// the worker threads from holding one each.
///
/// The blocks under the threshold (a wheel's columns and fits at 10 kHz, tens to
/// hundreds of kB) are made and freed by the thousand in a pass. With glibc's default pad
/// of 128 kB each arena hands its freed top back to the system as soon as it is free, and
/// the next block faults its pages in afresh; at a wheel-condition site that took some
/// 60 ms of a pass. A 64 MiB pad keeps that much of the main arena's top for the next
/// block; the worker threads' arena, whose heaps are 64 MiB each, then keeps every heap it
/// has grown (glibc frees one only when the pad fits in what lies free below it). So the
/// resident memory follows the largest pass's working set, not the pad, and stops there:
/// flat at 526–529 MiB from the 13th to the 30th minute of the soak (README).
fn bound_the_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before any thread
    // starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 * 1024);
        libc::mallopt(libc::M_ARENA_MAX, 2);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

pub fn run(a: ServeArgs) -> Result<()> {
    bound_the_heap();
    init_logging(a.log_format);
    let config = StationConfig::load_files(&a.config, std::env::vars())?;
    let data_dir = PathBuf::from(&config.data.dir);
    std::fs::create_dir_all(&data_dir)
        .with_context(|| format!("data directory {} (data.dir)", data_dir.display()))?;
    let (bank, bank_source) = station_bank(&config, &data_dir, a.bank.as_deref())?;
    station_flat_map(&config, &data_dir, &bank)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let session = crate::service::bus::open(&config.zenoh)
            .await
            .with_context(|| format!("zenoh session on {:?}", config.zenoh.listen))?;
        let http = tokio::net::TcpListener::bind(&config.http.bind)
            .await
            .with_context(|| format!("cannot listen on http.bind = {}", config.http.bind))?;
        tracing::info!(http = %config.http.bind, "HTTP listening");
        if let Ok(addr) = http.local_addr() {
            tracing::info!("the station's pages: http://{addr}/ui");
        }
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let demo = a.demo.then(|| {
            tokio::spawn(crate::service::demo::run(
                session.clone(),
                config.clone(),
                stop_rx.clone(),
            ))
        });
        let resources = Resources {
            config,
            bank: Arc::new(bank),
            bank_source,
            session,
            http,
            data_dir,
            demo: a.demo,
            metrics: Some(Metrics::new()),
        };
        let shutdown = async move {
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
            shutdown_signal().await;
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
            let _ = stop_tx.send(true);
            if let Some(d) = demo {
                let _ = d.await;
            }
        };
        service::run(resources, shutdown)
            .await
            .map_err(|e| anyhow!(e))
    })
}

/// SIGINT or SIGTERM.
async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = match signal(SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
                return;
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

#[cfg(test)]
mod tests {
    use super::{flat_map_at, OtherSettings};
    use crate::estimate::basis::BasisParams;
    use crate::estimate::flat_map::{FlatMapSpec, MAP_VERSION};

    /// A map file rewritten as of `version`: its hash another (the version is hashed), and a
    /// later one's spec with a field this railwim does not know.
    fn set_version(path: &std::path::Path, version: u64) {
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
        v["version"] = version.into();
        v["hash"] = 1.into();
        if version > u64::from(MAP_VERSION) {
            v["spec"]["wheel_gauges"] = 2.into();
        }
        std::fs::write(path, serde_json::to_vec(&v).unwrap()).unwrap();
    }

    #[test]
    fn a_named_map_of_an_older_version_is_rebuilt_and_one_of_a_later_version_is_kept() {
        let spec = FlatMapSpec {
            lengths_mm: vec![40.0, 100.0],
            speeds: vec![20.0],
            static_loads_kn: vec![95.0],
            ..FlatMapSpec::default()
        };
        let basis = BasisParams::default();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.map");
        let built = flat_map_at(&path, &spec, &basis, OtherSettings::Keep).unwrap();
        assert_eq!(built.version, MAP_VERSION);
        // An older map is of no use to any railwim that would read the path: rebuilt.
        set_version(&path, u64::from(MAP_VERSION) - 1);
        let again = flat_map_at(&path, &spec, &basis, OtherSettings::Keep).unwrap();
        assert_eq!(again, built);
        let on_disk =
            crate::estimate::flat_map::FlatMap::load(&path, &spec, &basis.track, &basis.mesh);
        assert_eq!(on_disk.unwrap(), built);
        // A later railwim's map, named by the user, is kept; the station's own is rebuilt.
        for later in [u64::from(MAP_VERSION) + 1, 1 << 40] {
            set_version(&path, later);
            let before = std::fs::read(&path).unwrap();
            let e = flat_map_at(&path, &spec, &basis, OtherSettings::Keep).unwrap_err();
            let e = format!("{e:#}");
            assert!(
                e.contains(&format!("map version {later}")) && e.contains("kept"),
                "{e}"
            );
            assert_eq!(std::fs::read(&path).unwrap(), before);
        }
        let rebuilt = flat_map_at(&path, &spec, &basis, OtherSettings::Rebuild).unwrap();
        assert_eq!(rebuilt, built);
    }

    #[test]
    fn a_file_that_is_no_flat_map_is_never_built_over_where_the_user_named_it() {
        let spec = FlatMapSpec {
            lengths_mm: vec![40.0],
            speeds: vec![20.0],
            static_loads_kn: vec![95.0],
            ..FlatMapSpec::default()
        };
        let basis = BasisParams::default();
        let dir = tempfile::tempdir().unwrap();
        // A recording or a bank named by mistake, another JSON file, a truncated map.
        let (mcap, json, empty) = (
            dir.path().join("pass.mcap"),
            dir.path().join("report.json"),
            dir.path().join("empty.json"),
        );
        std::fs::write(&mcap, b"\x89MCAP0\r\n....").unwrap();
        std::fs::write(&json, br#"{"axles": [1, 2]}"#).unwrap();
        std::fs::write(&empty, b"{\"version\": 4, \"spec\": {").unwrap();
        for path in [&mcap, &json, &empty] {
            let before = std::fs::read(path).unwrap();
            let e = flat_map_at(path, &spec, &basis, OtherSettings::Keep).unwrap_err();
            let e = format!("{e:#}");
            assert!(e.contains("is not a flat map") && e.contains("kept"), "{e}");
            assert_eq!(std::fs::read(path).unwrap(), before, "{}", path.display());
        }
        // The station's own path is its own: built over.
        let map = flat_map_at(&json, &spec, &basis, OtherSettings::Rebuild).unwrap();
        assert_eq!(map.version, MAP_VERSION);
        // Anything but a regular file is refused at once, in either case: a device that
        // never ends, a pipe that would hang.
        let zero = dir.path().join("zero");
        std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
        let fifo = dir.path().join("fifo");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        let mut special = vec![zero];
        if made.is_ok_and(|s| s.success()) {
            special.push(fifo);
        }
        for path in &special {
            for other in [OtherSettings::Keep, OtherSettings::Rebuild] {
                let e = flat_map_at(path, &spec, &basis, other).unwrap_err();
                let e = format!("{e:#}");
                assert!(e.contains("not a regular file"), "{e}");
            }
        }
    }
}
