//! Plain CSV/JSON export of a pass, for spreadsheets and quick plots.
//!
//! This module owns the export layout (see `docs/formats.md`, "CSV export"): a directory
//! with `strain.csv` (one row per sample instant, one column per channel), `axles.csv`
//! (one row per axle) and `train.json` (the `/train` message). It is a one-way export:
//! the MCAP recording ([`crate::io::recording`]) is the format that is read back.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::io::recording::train_payload;
use crate::pass::{PassRecording, StrainChannel};

/// Errors of the CSV export.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CsvError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The channels cannot share one `time_s` column.
    #[error("strain.csv: channel {channel}: {reason}")]
    NoCommonTimeBase { channel: String, reason: String },
    #[error("train.json: {0}")]
    Json(#[from] serde_json::Error),
}

/// Write `strain.csv`, `axles.csv` and `train.json` into `dir` (created if missing).
///
/// `strain.csv`: `time_s` (seconds relative to the first channel's first sample), then one
/// column per channel named `<point>_<side>`, in channel order. All channels must share the
/// sample rate and start on the same sample grid (within 1 % of a sample period); a channel
/// that starts later or ends earlier has empty cells there. Numbers are written with Rust's
/// shortest round-trip formatting.
///
/// `axles.csv`: `axle` (0-based, running order), `distance_behind_first_m`, and when the pass
/// has ground truth: `vehicle`, `left_n`, `right_n`, `mean_n`, `initial_position_m`.
///
/// `train.json`: the `/train` message, pretty-printed.
pub fn write_csv(dir: &Path, pass: &PassRecording) -> Result<(), CsvError> {
    std::fs::create_dir_all(dir).map_err(|source| CsvError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let strain = strain_table(&pass.channels)?;
    write_file(&dir.join("strain.csv"), |w| strain.write(w))?;
    write_file(&dir.join("axles.csv"), |w| write_axles(w, pass))?;
    let mut json = serde_json::to_string_pretty(&train_payload(pass))?;
    json.push('\n');
    write_file(&dir.join("train.json"), |w| w.write_all(json.as_bytes()))
}

fn write_file(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<(), CsvError> {
    let io = |source| CsvError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut w = BufWriter::new(File::create(path).map_err(io)?);
    body(&mut w).map_err(io)?;
    w.flush().map_err(io)
}

/// The channels placed on one sample grid: row `r` is at `r / rate` seconds after the first
/// channel's start (`r` may be negative for channels that start earlier).
struct StrainTable<'a> {
    channels: &'a [StrainChannel],
    rate: f64,
    /// Row of each channel's first sample.
    first_rows: Vec<i64>,
    rows: std::ops::Range<i64>,
}

fn strain_table(channels: &[StrainChannel]) -> Result<StrainTable<'_>, CsvError> {
    let Some(first) = channels.first() else {
        return Ok(StrainTable {
            channels,
            rate: 1.0,
            first_rows: Vec::new(),
            rows: 0..0,
        });
    };
    let rate = first.sample_rate_hz;
    let bad = |c: &StrainChannel, reason: String| CsvError::NoCommonTimeBase {
        channel: column_name(c),
        reason,
    };
    if !(rate.is_finite() && rate > 0.0) {
        return Err(bad(first, format!("sample rate {rate} Hz is not positive")));
    }
    let period_ns = 1e9 / rate;
    let mut first_rows = Vec::with_capacity(channels.len());
    let (mut lo, mut hi) = (0i64, 0i64);
    for c in channels {
        if c.sample_rate_hz.to_bits() != rate.to_bits() {
            return Err(bad(
                c,
                format!(
                    "sample rate {} Hz differs from the first channel's {rate} Hz",
                    c.sample_rate_hz
                ),
            ));
        }
        let offset = (i128::from(c.start_ns) - i128::from(first.start_ns)) as f64 / period_ns;
        let row = offset.round();
        if (offset - row).abs() > 0.01 || row.abs() > 1e15 {
            return Err(bad(
                c,
                format!("starts {offset} samples after the first channel, not on its sample grid"),
            ));
        }
        let row = row as i64;
        first_rows.push(row);
        lo = lo.min(row);
        hi = hi.max(row.saturating_add(i64::try_from(c.samples.len()).unwrap_or(i64::MAX)));
    }
    Ok(StrainTable {
        channels,
        rate,
        first_rows,
        rows: lo..hi,
    })
}

impl StrainTable<'_> {
    fn write(&self, w: &mut impl Write) -> std::io::Result<()> {
        w.write_all(b"time_s")?;
        for c in self.channels {
            write!(w, ",{}", quote(&column_name(c)))?;
        }
        w.write_all(b"\n")?;
        for r in self.rows.clone() {
            write!(w, "{}", r as f64 / self.rate)?;
            for (c, &first_row) in self.channels.iter().zip(&self.first_rows) {
                w.write_all(b",")?;
                let sample = usize::try_from(r - first_row)
                    .ok()
                    .and_then(|k| c.samples.get(k));
                if let Some(v) = sample {
                    write!(w, "{v}")?;
                }
            }
            w.write_all(b"\n")?;
        }
        Ok(())
    }
}

fn write_axles(w: &mut impl Write, pass: &PassRecording) -> std::io::Result<()> {
    let distances = &pass.train.axle_distances_m;
    match &pass.truth {
        None => {
            w.write_all(b"axle,distance_behind_first_m\n")?;
            for (i, d) in distances.iter().enumerate() {
                writeln!(w, "{i},{d}")?;
            }
        }
        Some(truth) => {
            w.write_all(
                b"axle,distance_behind_first_m,vehicle,left_n,right_n,mean_n,initial_position_m\n",
            )?;
            for i in 0..distances.len().max(truth.axles.len()) {
                write!(w, "{i},")?;
                if let Some(d) = distances.get(i) {
                    write!(w, "{d}")?;
                }
                match truth.axles.get(i) {
                    Some(a) => writeln!(
                        w,
                        ",{},{},{},{},{}",
                        a.vehicle,
                        a.left_n,
                        a.right_n,
                        a.mean_wheel_load_n(),
                        a.initial_position_m
                    )?,
                    None => w.write_all(b",,,,,\n")?,
                }
            }
        }
    }
    Ok(())
}

fn column_name(c: &StrainChannel) -> String {
    format!("{}_{}", c.point, c.side)
}

/// RFC 4180 quoting, only where needed.
fn quote(cell: &str) -> String {
    if cell.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", cell.replace('"', "\"\""))
    } else {
        cell.to_string()
    }
}
