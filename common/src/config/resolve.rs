//! Building a [`Config`]: defaults, the task preset, a TOML file and `--set` overrides,
//! merged as TOML values so that every unknown key and wrong type names its path.

use super::Config;
use crate::error::{CommonError, Result};

/// One `--set section.key=value` override, parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// Dotted path, e.g. `td3.batch_size`.
    pub key: String,
    /// The value as TOML (bare words that are not TOML are taken as strings).
    pub value: toml::Value,
}

impl std::str::FromStr for Override {
    type Err = CommonError;
    fn from_str(s: &str) -> Result<Self> {
        let (key, raw) = s.split_once('=').ok_or_else(|| {
            CommonError::Config(format!("`--set {s}`: expected section.key=value"))
        })?;
        let key = key.trim().to_string();
        let raw = raw.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(raw.to_string()));
        Ok(Self { key, value })
    }
}

impl Config {
    /// Builds the config of a run: defaults, the task's preset, an optional TOML file
    /// (sparse: only the keys it names), then the overrides; and validates it.
    pub fn resolve(
        task: Option<&str>,
        file: Option<&std::path::Path>,
        overrides: &[Override],
    ) -> Result<Self> {
        let mut cfg = Config::default();
        // The task can come from the command line, the file, or an override; the
        // preset must be applied before the file and overrides so they win over it.
        let file_table = match file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|e| {
                    CommonError::Config(format!("cannot read config file {}: {e}", path.display()))
                })?;
                Some(text.parse::<toml::Table>().map_err(|e| {
                    CommonError::Config(format!("config file {}: {e}", path.display()))
                })?)
            }
            None => None,
        };
        let task_name = overrides
            .iter()
            .rev()
            .find(|o| o.key == "train.task")
            .and_then(|o| o.value.as_str().map(str::to_string))
            .or_else(|| task.map(str::to_string))
            .or_else(|| {
                file_table
                    .as_ref()
                    .and_then(|t| t.get("train")?.get("task")?.as_str().map(str::to_string))
            })
            .unwrap_or_else(|| cfg.train.task.clone());
        cfg.train.task = task_name.clone();
        crate::tasks::apply_preset(&mut cfg, &task_name)?;

        let mut value = toml::Value::try_from(&cfg)
            .map_err(|e| CommonError::Config(format!("internal: cannot serialise config: {e}")))?;
        if let Some(t) = file_table {
            merge(&mut value, toml::Value::Table(t), "")?;
        }
        for o in overrides {
            set_path(&mut value, &o.key, o.value.clone())?;
        }
        let cfg = Self::from_value(value)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses a full or sparse TOML document (missing keys take defaults, not presets).
    pub fn from_toml_str(text: &str) -> Result<Self> {
        let value: toml::Value = text
            .parse::<toml::Table>()
            .map(toml::Value::Table)
            .map_err(|e| CommonError::Config(format!("{e}")))?;
        let cfg = Self::from_value(value)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// This config with `overrides` applied in order (no preset: the keys keep the values
    /// they have unless overridden), validated.
    pub fn with_overrides(&self, overrides: &[Override]) -> Result<Self> {
        let mut value = toml::Value::try_from(self)
            .map_err(|e| CommonError::Config(format!("internal: cannot serialise config: {e}")))?;
        for o in overrides {
            set_path(&mut value, &o.key, o.value.clone())?;
        }
        let cfg = Self::from_value(value)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as TOML, as written to `RUN_DIR/config.toml`.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("config always serialises")
    }

    fn from_value(value: toml::Value) -> Result<Self> {
        let text = toml::to_string(&value)
            .map_err(|e| CommonError::Config(format!("internal: cannot serialise config: {e}")))?;
        let de =
            toml::Deserializer::parse(&text).map_err(|e| CommonError::Config(format!("{e}")))?;
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let msg = inner.message().to_string();
            CommonError::Config(format!("`{path}`: {msg}"))
        })
    }
}

/// Merges `src` into `dst`, key by key; `path` names the table for error messages.
fn merge(dst: &mut toml::Value, src: toml::Value, path: &str) -> Result<()> {
    match (dst, src) {
        (toml::Value::Table(d), toml::Value::Table(s)) => {
            for (k, v) in s {
                let sub = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match d.get_mut(&k) {
                    Some(slot) if slot.is_table() => merge(slot, v, &sub)?,
                    Some(slot) => *slot = v,
                    None => return Err(unknown_key(&sub, d.keys())),
                }
            }
            Ok(())
        }
        (d, s) => {
            *d = s;
            Ok(())
        }
    }
}

/// Sets one dotted key; the key must exist (so typos are errors, not silent no-ops).
fn set_path(root: &mut toml::Value, key: &str, value: toml::Value) -> Result<()> {
    let mut node = root;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let so_far = parts[..=i].join(".");
        let table = node.as_table_mut().ok_or_else(|| {
            CommonError::Config(format!(
                "`{key}`: `{}` is a value, not a section",
                parts[..i].join(".")
            ))
        })?;
        if !table.contains_key(*part) {
            return Err(unknown_key(&so_far, table.keys()));
        }
        let slot = table.get_mut(*part).expect("checked above");
        if i + 1 == parts.len() {
            if slot.is_table() {
                return Err(CommonError::Config(format!(
                    "`{key}` is a section; set one of its keys, e.g. `{key}.{}`",
                    slot.as_table().and_then(|t| t.keys().next().cloned()).unwrap_or_default()
                )));
            }
            // TOML reads `1` as an integer; float fields accept it as a float.
            *slot = match (&*slot, value) {
                (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
                (_, v) => v,
            };
            return Ok(());
        }
        node = slot;
    }
    Ok(())
}

fn unknown_key<'a>(key: &str, known: impl Iterator<Item = &'a String>) -> CommonError {
    let known: Vec<&str> = known.map(String::as_str).collect();
    CommonError::Config(format!("unknown key `{key}`; allowed here: {}", known.join(", ")))
}
