//! Checkpoints: one safetensors file per [`VarMap`] plus the config as JSON beside them.
//!
//! A checkpoint directory holds `config.json` (the exact config the run used, so a reload
//! rebuilds the same networks) and `<part>.safetensors` for each named part (e.g. `actor`,
//! `critic`, `adam_actor`). Loading rebuilds the networks from the config first and then fills
//! their variables: candle's `VarMap::load` only fills variables that already exist and errors
//! on a missing name, so a checkpoint of another architecture is refused.
//!
//! Everything in a checkpoint directory is outside input (a cache entry may be damaged, cut
//! or written by another build), so loading is defensive: an error names the file and the key
//! or tensor; the networks are built with a budget of the values the weight file can hold,
//! so a config asking for a 2^40-wide layer fails before it allocates; and weights must be
//! finite. `agents/core/tests/suite/fuzz.rs` checks this on mutated checkpoints.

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
    read_json(&dir.join(CONFIG_FILE))
}

/// Reads and parses the JSON file `path`. An error names the file and, since serde's
/// messages give only a position ("invalid type: string, expected usize at line 5 column 12"),
/// ends with the text of that line, which names the key in the pretty-printed files a
/// checkpoint holds.
pub fn read_json<C: DeserializeOwned>(path: &Path) -> Result<C> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| {
        let line = text
            .lines()
            .nth(e.line().saturating_sub(1))
            .map(str::trim)
            .filter(|l| !l.is_empty() && e.line() > 0)
            .map(|l| {
                let short: String = l.chars().take(80).collect();
                format!(" (in `{short}`)")
            })
            .unwrap_or_default();
        anyhow::anyhow!("parsing {}: {e}{line}", path.display())
    })
}

/// How many `f32` values the weight file `path` can hold at most (its size / 4): the budget
/// for building the networks it is loaded into (see [`crate::ParamBuilder::with_budget`]).
pub fn weight_budget(path: &Path) -> Result<usize> {
    let len = std::fs::metadata(path)
        .with_context(|| format!("reading {}", path.display()))?
        .len();
    Ok(usize::try_from(len / 4).unwrap_or(usize::MAX))
}

/// Fills `vm` from the safetensors file `path` and checks that every value is finite (a
/// damaged file's NaN or infinity would otherwise reach every action and update).
pub fn load_varmap(vm: &mut VarMap, path: &Path) -> Result<()> {
    vm.load(path)
        .with_context(|| format!("loading {}", path.display()))?;
    let mut names: Vec<(String, candle_core::Tensor)> = vm
        .data()
        .lock()
        .expect("a varmap lock is never poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    names.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in names {
        let values = t
            .flatten_all()
            .and_then(|t| t.to_dtype(candle_core::DType::F32))
            .and_then(|t| t.to_vec1::<f32>())
            .with_context(|| format!("loading {}: tensor '{name}'", path.display()))?;
        if let Some(i) = values.iter().position(|x| !x.is_finite()) {
            anyhow::bail!(
                "loading {}: tensor '{name}' has a non-finite value ({} at index {i})",
                path.display(),
                values[i]
            );
        }
    }
    Ok(())
}

/// Fills each `(part, varmap)` from `dir`; the maps must already hold every variable (build
/// the networks from [`load_config`] first). Every value must be finite.
pub fn load_parts(dir: &Path, parts: &mut [(&str, &mut VarMap)]) -> Result<()> {
    for (name, vm) in parts.iter_mut() {
        load_varmap(vm, &dir.join(format!("{name}.safetensors")))?;
    }
    Ok(())
}

/// FNV-1a over the compact JSON text of `value`: a stable name for a config (stage folders).
pub fn json_digest(value: &serde_json::Value) -> u64 {
    let text = value.to_string();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The history file of a stage or run: one `{"step": …, "metrics": {…}}` line per logged
/// point (the format `benchmark`'s learning curves read).
pub const HISTORY_FILE: &str = "history.jsonl";

/// `history` as the text of a [`HISTORY_FILE`].
pub fn history_jsonl(history: &[(usize, crate::Metrics)]) -> String {
    let mut text = String::new();
    for (step, m) in history {
        text += &serde_json::json!({ "step": step, "metrics": m }).to_string();
        text.push('\n');
    }
    text
}

/// Writes `history` as [`HISTORY_FILE`] into `dir`.
pub fn write_history(dir: &Path, history: &[(usize, crate::Metrics)]) -> Result<()> {
    let path = dir.join(HISTORY_FILE);
    std::fs::write(&path, history_jsonl(history))
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads the [`HISTORY_FILE`] of `dir`.
pub fn read_history(dir: &Path) -> Result<Vec<(usize, crate::Metrics)>> {
    read_history_file(&dir.join(HISTORY_FILE))
}

/// Reads a history file at `path`; an error names the file and the line.
pub fn read_history_file(path: &Path) -> Result<Vec<(usize, crate::Metrics)>> {
    #[derive(serde::Deserialize)]
    struct Line {
        step: usize,
        metrics: crate::Metrics,
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let line: Line = serde_json::from_str(l)
                .with_context(|| format!("{}: line {}", path.display(), i + 1))?;
            Ok((line.step, line.metrics))
        })
        .collect()
}
