//! The code's structure as README and `src/lib.rs` describe it: each module imports only
//! the layers below its own, and the README's repository-layout table names the tree.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The layer of each top-level module (`src/lib.rs`), bottom first.
const LAYERS: [(&str, u8); 12] = [
    ("pass", 1),
    ("file", 1),
    ("layout", 1),
    ("config", 1),
    ("model", 2),
    ("estimate", 3),
    ("station", 4),
    ("campaign", 4),
    ("wheel_campaign", 4),
    ("io", 5),
    ("service", 6),
    ("cli", 7),
];

/// Imports refused although the layers would allow them: the formats and storage of
/// `io` know nothing of the station's logic (the service makes their rows).
const REFUSED: [(&str, &str); 3] = [
    ("io", "station"),
    ("io", "campaign"),
    ("io", "wheel_campaign"),
];

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The top-level module a file under `src/` belongs to (None for lib.rs and main.rs).
fn module_of(file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src()).unwrap();
    let first = rel
        .components()
        .next()?
        .as_os_str()
        .to_string_lossy()
        .to_string();
    let name = first.strip_suffix(".rs").unwrap_or(&first).to_string();
    (name != "lib" && name != "main").then_some(name)
}

/// Every `crate::<module>` a file names, outside comments.
fn crate_imports(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let after = &rest[i + "crate::".len()..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                out.push(name);
            }
            rest = after;
        }
    }
    out
}

#[test]
fn no_module_imports_a_layer_above_its_own() {
    let layer: BTreeMap<&str, u8> = LAYERS.into_iter().collect();
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    files.sort();
    let mut wrong = Vec::new();
    for f in &files {
        let Some(module) = module_of(f) else { continue };
        let own = *layer
            .get(module.as_str())
            .unwrap_or_else(|| panic!("{}: module `{module}` has no layer", f.display()));
        let text = std::fs::read_to_string(f).unwrap();
        for used in crate_imports(&text) {
            let Some(&theirs) = layer.get(used.as_str()) else {
                continue;
            };
            if theirs > own || REFUSED.contains(&(module.as_str(), used.as_str())) {
                wrong.push(format!("{} imports crate::{used}", f.display()));
            }
        }
    }
    assert!(files.len() > 50, "only {} files found", files.len());
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn the_readme_layout_table_names_every_module_of_the_tree() {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let rows: BTreeMap<String, String> = readme
        .lines()
        .filter_map(|l| l.strip_prefix("| `src/"))
        .filter_map(|l| {
            let (path, rest) = l.split_once('`')?;
            Some((format!("src/{path}"), rest.to_string()))
        })
        .collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for path in rows.keys() {
        assert!(
            root.join(path).exists(),
            "README names {path}, which is not in the tree"
        );
    }
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    let mut missing = Vec::new();
    for f in files {
        let rel = f.strip_prefix(root).unwrap().to_string_lossy().to_string();
        if ["src/lib.rs", "src/main.rs"].contains(&rel.as_str()) {
            continue;
        }
        if rows.contains_key(&rel) {
            continue;
        }
        // A file of a folder row: named in backticks in that row (a folder of its own as
        // `name/`); a folder's mod.rs is the folder itself.
        let parts: Vec<&str> = rel.split('/').collect();
        let folder = format!("{}/{}/", parts[0], parts[1]);
        let Some(row) = rows.get(&folder) else {
            missing.push(rel);
            continue;
        };
        let stem = f.file_stem().unwrap().to_string_lossy().to_string();
        let named = if parts.len() == 3 {
            stem == "mod" || row.contains(&format!("`{stem}`"))
        } else {
            let sub = parts[2];
            row.contains(&format!("`{sub}/`"))
                && (stem == "mod" || row.contains(&format!("`{stem}`")))
        };
        if !named {
            missing.push(rel);
        }
    }
    assert!(
        missing.is_empty(),
        "not in README's layout table: {missing:?}"
    );
}
