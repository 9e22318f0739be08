//! `railwim schemas`: write the JSON Schemas of the station's payloads and of the pass
//! recording's messages, and its OpenAPI document (the copies in `docs/schemas/` are made
//! with it).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

#[derive(Debug, Args)]
pub struct SchemasArgs {
    /// Directory to write the schema files to.
    #[arg(long, default_value = "docs/schemas")]
    out: PathBuf,
}

pub fn run(a: SchemasArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    for (name, schema) in crate::service::schemas::all() {
        let path = a.out.join(name);
        std::fs::write(&path, crate::service::schemas::file_text(&schema))
            .with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
