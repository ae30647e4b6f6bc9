//! `export`: a preset's data as rendered arrays in safetensors files, for Python (numpy,
//! PyTorch, JAX) users.
//!
//! One file per data town, `<town>.safetensors` (`<town>-skills.safetensors` and
//! `<town>-transfer.safetensors` for the other roles' data), holding every episode of the town:
//!
//! | tensor | dtype | shape | what |
//! |---|---|---|---|
//! | `bev` | u8 | (S, 15, H, W) | every state's BEV (Roach's layout), T + 1 per episode |
//! | `measurements` | f32 | (S, 6) | every state's measurement vector |
//! | `actions` | f32 | (N, 2) | the expert's clean action (the label), `[steer, accel]` |
//! | `executed_actions` | f32 | (N, 2) | the action executed (noise injected) |
//! | `rewards` | f32 | (N,) | Roach's reward of the step |
//! | `terminals` | u8 | (N,) | 1 where the step ended the episode in a failure |
//! | `timeouts` | u8 | (N,) | 1 where the episode was cut after the step |
//! | `episode_starts` | i64 | (E + 1,) | first step of each episode, then N |
//! | `state_starts` | i64 | (E + 1,) | first state of each episode, then S (= episode_starts + e) |
//! | `held_out` | u8 | (E,) | 1 for the episodes the leaderboard's learners hold out for validation (`crate::split`) |
//!
//! Step t of episode e has state `state_starts[e] + t` before it and that + 1 after it, so the
//! next observation is always the real one (no copy at episode ends). The file's metadata
//! holds the data config (`config`) and the BEV size. States are stored once (T + 1 per
//! episode) rather than as (obs, next_obs) pairs, which would double the file. The rasters are
//! rendered from the recorded snapshots, bit-identical to what the environment showed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use safetensors::tensor::{Dtype, TensorView};
use sim::bev::{BevConfig, CHANNELS};

use crate::cache::Cache;
use crate::datasource::{DatasetSource, MEASUREMENT_DIM};
use crate::leaderboard::{collect_data, TownData};
use crate::preset::Preset;

/// One exported file.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Exported {
    /// The file.
    pub path: PathBuf,
    /// Town.
    pub town: String,
    /// Episodes.
    pub episodes: usize,
    /// Steps (transitions).
    pub steps: usize,
    /// Bytes on disk.
    pub bytes: u64,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn i64_bytes(v: &[i64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes one town's arrays.
pub fn export_town(td: &TownData, size: usize, out: &Path) -> Result<Exported> {
    let src = DatasetSource::new(
        vec![(td.graph.clone(), td.dataset.clone())],
        BevConfig::new(size),
    );
    let mut states = Vec::new();
    let (mut actions, mut executed, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
    let (mut terminals, mut timeouts) = (Vec::new(), Vec::new());
    let (mut ep_starts, mut st_starts) = (vec![0i64], vec![0i64]);
    for e in 0..src.num_episodes() {
        let ep = src.episode(e);
        states.extend((0..ep.states.len()).map(|k| (e, k)));
        for s in &ep.steps {
            actions.extend_from_slice(&s.label.to_array());
            executed.extend_from_slice(&s.executed.to_array());
            rewards.push(s.reward);
            terminals.push(u8::from(s.terminal));
            timeouts.push(u8::from(s.timeout));
        }
        ep_starts.push(ep_starts.last().unwrap() + ep.steps.len() as i64);
        st_starts.push(st_starts.last().unwrap() + ep.states.len() as i64);
    }
    let rendered = src.render_states(&states);
    let (n, s) = (rewards.len(), states.len());
    let e = src.num_episodes();
    let m = f32_bytes(&rendered.measurements);
    let a = f32_bytes(&actions);
    let x = f32_bytes(&executed);
    let r = f32_bytes(&rewards);
    let es = i64_bytes(&ep_starts);
    let ss = i64_bytes(&st_starts);
    let held_out: Vec<u8> = td.held_out.iter().map(|&h| u8::from(h)).collect();
    let views = vec![
        (
            "bev",
            TensorView::new(Dtype::U8, vec![s, CHANNELS, size, size], &rendered.bev)?,
        ),
        (
            "measurements",
            TensorView::new(Dtype::F32, vec![s, MEASUREMENT_DIM], &m)?,
        ),
        ("actions", TensorView::new(Dtype::F32, vec![n, 2], &a)?),
        (
            "executed_actions",
            TensorView::new(Dtype::F32, vec![n, 2], &x)?,
        ),
        ("rewards", TensorView::new(Dtype::F32, vec![n], &r)?),
        (
            "terminals",
            TensorView::new(Dtype::U8, vec![n], &terminals)?,
        ),
        ("timeouts", TensorView::new(Dtype::U8, vec![n], &timeouts)?),
        (
            "episode_starts",
            TensorView::new(Dtype::I64, vec![e + 1], &es)?,
        ),
        (
            "state_starts",
            TensorView::new(Dtype::I64, vec![e + 1], &ss)?,
        ),
        ("held_out", TensorView::new(Dtype::U8, vec![e], &held_out)?),
    ];
    let mut meta = HashMap::new();
    meta.insert("config".to_string(), td.dataset.config.clone());
    meta.insert("town".to_string(), td.town.clone());
    meta.insert("bev_size".to_string(), size.to_string());
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    // A town's skills or transfer data beside its training data: `<town>-<role>`.
    let stem = match td.role {
        crate::preset::Role::Train => td.town.clone(),
        role => format!("{}-{}", td.town, format!("{role:?}").to_lowercase()),
    };
    meta.insert("role".to_string(), format!("{:?}", td.role).to_lowercase());
    let path = out.join(format!("{stem}.safetensors"));
    safetensors::serialize_to_file(views, Some(meta), &path)
        .with_context(|| format!("writing {}", path.display()))?;
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    Ok(Exported {
        path,
        town: td.town.clone(),
        episodes: e,
        steps: n,
        bytes,
    })
}

/// Collects (or reuses) the preset's data and writes every town's arrays at `size` px.
pub fn export(
    preset: &Preset,
    size: usize,
    out: &Path,
    cache: &Cache,
    progress: crate::progress::ProgressMode,
) -> Result<Vec<Exported>> {
    anyhow::ensure!(
        size == 64 || size == 192,
        "--size must be 64 or 192 (got {size})"
    );
    let data = collect_data(preset, cache, None, progress)?;
    data.iter().map(|td| export_town(td, size, out)).collect()
}
