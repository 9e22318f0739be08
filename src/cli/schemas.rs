//! `railwim schemas`: write the JSON Schemas of the station's payloads and of the pass
//! recording's messages, its OpenAPI document, and the Foxglove layout for the embedded
//! default station (the copies in `docs/schemas/` and `docs/foxglove/` are made with it).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;

use crate::io::recording::foxglove::LAYOUT_FILE;
use crate::service::schemas;

#[derive(Debug, Args)]
pub struct SchemasArgs {
    /// Directory to write the schema files to.
    #[arg(long, default_value = "docs/schemas")]
    out: PathBuf,
    /// Directory to write the Foxglove layout to.
    #[arg(long, default_value = "docs/foxglove")]
    foxglove_out: PathBuf,
}

pub fn run(a: SchemasArgs) -> Result<()> {
    for (name, schema) in schemas::all() {
        write(&a.out, name, &schemas::file_text(&schema))?;
    }
    let layout = schemas::file_text(&schemas::default_foxglove_layout());
    write(&a.foxglove_out, LAYOUT_FILE, &layout)
}

fn write(dir: &Path, name: &str, text: &str) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let path = dir.join(name);
    std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}
