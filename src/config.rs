//! The one layered-TOML loader of every railwim configuration: embedded commented
//! defaults at the bottom, then files, each laid over the ones before, then environment
//! overrides, then deserialisation into the caller's type, whose `deny_unknown_fields`
//! names any unknown key.
//!
//! Layers merge table by table and key by key; an array or a value replaces what was
//! below it. So every key a file leaves out keeps the value the embedded default shows.
//!
//! An override is `RAILWIM__<SECTION>__<KEY>=<value>`, the path in upper case with `__`
//! between its parts, e.g. `RAILWIM__HTTP__BIND=0.0.0.0:8080` or
//! `RAILWIM__ESTIMATOR__CUTOFF_HZ=25`. The value is read as a TOML value (a number, a
//! boolean, a quoted string or an array) and falls back to a plain string.

use std::path::Path;

use serde::de::DeserializeOwned;
use thiserror::Error;

/// Prefix of the environment overrides.
pub const ENV_PREFIX: &str = "RAILWIM__";

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read {what} {path}: {source}")]
    Read {
        what: &'static str,
        path: String,
        source: std::io::Error,
    },
    #[error("{what} {origin}: {message}")]
    Parse {
        what: &'static str,
        origin: String,
        message: String,
    },
    #[error("environment variable {var}: {message}")]
    Env { var: String, message: String },
    #[error("{what}: `{key}` {message}")]
    Invalid {
        what: &'static str,
        key: String,
        message: String,
    },
}

/// A configuration being built, layer by layer.
#[derive(Debug, Clone)]
pub struct Layers {
    what: &'static str,
    table: toml::Table,
    /// The files laid so far (not the embedded defaults), for error messages.
    files: Vec<String>,
    /// The environment variables applied so far.
    applied: Vec<String>,
}

impl Layers {
    /// An empty configuration; `what` names it in errors ("station configuration").
    pub fn new(what: &'static str) -> Layers {
        Layers {
            what,
            table: toml::Table::new(),
            files: Vec::new(),
            applied: Vec::new(),
        }
    }

    /// Lays an embedded default (a file shipped in the binary) over what is there.
    pub fn embedded(mut self, text: &str, origin: &str) -> Result<Layers, ConfigError> {
        let t = self.parse(text, origin)?;
        merge(&mut self.table, t);
        Ok(self)
    }

    /// Lays a configuration text read from `origin` over what is there.
    pub fn text(mut self, text: &str, origin: &str) -> Result<Layers, ConfigError> {
        let t = self.parse(text, origin)?;
        merge(&mut self.table, t);
        self.files.push(origin.to_string());
        Ok(self)
    }

    /// Lays the files at `paths` in order, each over the ones before.
    pub fn files<P: AsRef<Path>>(mut self, paths: &[P]) -> Result<Layers, ConfigError> {
        for p in paths {
            let p = p.as_ref();
            let text = std::fs::read_to_string(p).map_err(|source| ConfigError::Read {
                what: self.what,
                path: p.display().to_string(),
                source,
            })?;
            self = self.text(&text, &p.display().to_string())?;
        }
        Ok(self)
    }

    /// Applies every `RAILWIM__…` variable of `env`; other variables are ignored.
    pub fn env(
        mut self,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Layers, ConfigError> {
        for (var, raw) in env {
            let Some(path) = var.strip_prefix(ENV_PREFIX) else {
                continue;
            };
            let keys: Vec<String> = path.split("__").map(|k| k.to_ascii_lowercase()).collect();
            if keys.iter().any(|k| k.is_empty()) {
                return Err(ConfigError::Env {
                    var,
                    message: "has an empty key".into(),
                });
            }
            set_path(&mut self.table, &keys, parse_value(&raw)).map_err(|message| {
                ConfigError::Env {
                    var: var.clone(),
                    message,
                }
            })?;
            self.applied.push(var);
        }
        Ok(self)
    }

    /// Where the configuration came from: its files and overrides.
    pub fn origin(&self) -> String {
        let files = if self.files.is_empty() {
            "(embedded default)".to_string()
        } else {
            self.files.join(" + ")
        };
        if self.applied.is_empty() {
            files
        } else {
            format!("{files} with {}", self.applied.join(", "))
        }
    }

    /// The merged configuration as `T`; an unknown key or a wrong type is named.
    pub fn build<T: DeserializeOwned>(self) -> Result<T, ConfigError> {
        let origin = self.origin();
        toml::Value::Table(self.table)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse {
                what: self.what,
                origin,
                message: e.to_string(),
            })
    }

    fn parse(&self, text: &str, origin: &str) -> Result<toml::Table, ConfigError> {
        toml::from_str(text).map_err(|e: toml::de::Error| ConfigError::Parse {
            what: self.what,
            origin: origin.to_string(),
            message: e.to_string(),
        })
    }
}

/// Overlays `over` on `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// An override's value: a TOML number, boolean, quoted string or array when it parses
/// as one, a plain string otherwise (so `0.0.0.0:8080` stays an address, not a time).
fn parse_value(raw: &str) -> toml::Value {
    let wrapped = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&wrapped).map(|mut t| t.remove("v")) {
        Ok(Some(
            v @ (toml::Value::Integer(_)
            | toml::Value::Float(_)
            | toml::Value::Boolean(_)
            | toml::Value::String(_)
            | toml::Value::Array(_)),
        )) => v,
        _ => toml::Value::String(raw.into()),
    }
}

/// Sets `keys` in `table`, creating intermediate tables.
fn set_path(table: &mut toml::Table, keys: &[String], value: toml::Value) -> Result<(), String> {
    let (last, parents) = keys.split_last().ok_or("names no key")?;
    let mut t = table;
    for (k, key) in parents.iter().enumerate() {
        let entry = t
            .entry(key.clone())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = entry
            .as_table_mut()
            .ok_or_else(|| format!("`{}` is not a table", keys[..=k].join(".")))?;
    }
    t.insert(last.clone(), value);
    Ok(())
}

/// Environment variables from pairs, for tests.
#[cfg(test)]
pub(crate) fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
    pairs
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        a: A,
        list: Vec<i64>,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct A {
        x: f64,
        y: String,
    }

    const BASE: &str = "list = [1, 2]\n[a]\nx = 1.0\ny = \"base\"\n";

    #[test]
    fn layers_merge_key_by_key_and_arrays_replace() {
        let d: Demo = Layers::new("test configuration")
            .embedded(BASE, "base")
            .unwrap()
            .text("list = [7]\n[a]\ny = \"file\"\n", "f.toml")
            .unwrap()
            .build()
            .unwrap();
        assert_eq!(
            d,
            Demo {
                a: A {
                    x: 1.0,
                    y: "file".into()
                },
                list: vec![7]
            }
        );
    }

    #[test]
    fn overrides_are_typed_and_fall_back_to_strings() {
        let d: Demo = Layers::new("test configuration")
            .embedded(BASE, "base")
            .unwrap()
            .env(env(&[
                ("RAILWIM__A__X", "2.5"),
                ("RAILWIM__A__Y", "0.0.0.0:80"),
                ("RAILWIM__LIST", "[3, 4, 5]"),
                ("HOME", "/root"),
            ]))
            .unwrap()
            .build()
            .unwrap();
        assert_eq!(d.a.x, 2.5);
        assert_eq!(d.a.y, "0.0.0.0:80");
        assert_eq!(d.list, vec![3, 4, 5]);
    }

    #[test]
    fn errors_name_the_origin_the_key_and_the_variable() {
        let e = Layers::new("test configuration")
            .embedded(BASE, "base")
            .unwrap()
            .text("[a]\nz = 1\n", "f.toml")
            .unwrap()
            .build::<Demo>()
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.toml") && e.contains('z'), "{e}");
        let e = Layers::new("test configuration")
            .embedded(BASE, "base")
            .unwrap()
            .env(env(&[("RAILWIM__A__X__DEEP", "1")]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("RAILWIM__A__X__DEEP"), "{e}");
        let e = Layers::new("test configuration")
            .env(env(&[("RAILWIM____X", "1")]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty key"), "{e}");
        let e = Layers::new("test configuration")
            .text("[a\n", "broken.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("broken.toml"), "{e}");
        let e = Layers::new("test configuration")
            .files(&["/nonexistent/x.toml"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/x.toml"), "{e}");
    }
}
