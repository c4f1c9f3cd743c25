//! `--set PATH=VALUE`: one config entry changed from the command line, for any config that
//! round-trips through TOML (train's and pretrain's).

use anyhow::{Context, Result};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// `config` with `PATH=VALUE` applied: VALUE parses as TOML (a bare word is a string), PATH
/// names a table entry; the result must still deserialize as a `T`.
pub fn apply<T: Serialize + DeserializeOwned>(config: &T, assignment: &str) -> Result<T> {
    let (path, value) = assignment
        .split_once('=')
        .with_context(|| format!("--set `{assignment}`: expected PATH=VALUE"))?;
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.trim().to_string()));
    let mut root = toml::Value::try_from(config)?;
    let keys: Vec<&str> = path.trim().split('.').collect();
    let (last, parents) = keys.split_last().context("--set: empty path")?;
    let mut table = &mut root;
    for k in parents {
        table = table
            .get_mut(*k)
            .filter(|t| t.is_table())
            .with_context(|| format!("--set `{path}`: the config has no table `{k}`"))?;
    }
    table
        .as_table_mut()
        .with_context(|| format!("--set `{path}`: not a table entry"))?
        .insert((*last).to_string(), value);
    root.try_into()
        .with_context(|| format!("--set `{assignment}` does not give a valid config"))
}
