//! Checkpoints: one safetensors file per [`VarMap`] plus the config as JSON beside them.
//!
//! A checkpoint directory holds `config.json` (the exact config the run used, so a reload
//! rebuilds the same networks) and `<part>.safetensors` for each named part (e.g. `actor`,
//! `critic`, `adam_actor`). Loading rebuilds the networks from the config first and then fills
//! their variables: candle's `VarMap::load` only fills variables that already exist and errors
//! on a missing name, so a checkpoint of another architecture is refused.

use std::path::Path;

use anyhow::{Context, Result};
use candle_nn::VarMap;
use serde::{de::DeserializeOwned, Serialize};

/// The config file name inside a checkpoint directory.
pub const CONFIG_FILE: &str = "config.json";

/// Writes `config` and each `(part, varmap)` into `dir` (created if missing).
pub fn save_checkpoint<C: Serialize>(
    dir: &Path,
    config: &C,
    parts: &[(&str, &VarMap)],
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let json = serde_json::to_string_pretty(config)?;
    std::fs::write(dir.join(CONFIG_FILE), json + "\n")
        .with_context(|| format!("writing config in {}", dir.display()))?;
    for (name, vm) in parts {
        let path = dir.join(format!("{name}.safetensors"));
        vm.save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Reads the config of the checkpoint in `dir`.
pub fn load_config<C: DeserializeOwned>(dir: &Path) -> Result<C> {
    let path = dir.join(CONFIG_FILE);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Fills each `(part, varmap)` from `dir`; the maps must already hold every variable (build
/// the networks from [`load_config`] first).
pub fn load_parts(dir: &Path, parts: &mut [(&str, &mut VarMap)]) -> Result<()> {
    for (name, vm) in parts.iter_mut() {
        let path = dir.join(format!("{name}.safetensors"));
        vm.load(&path)
            .with_context(|| format!("loading {}", path.display()))?;
    }
    Ok(())
}
