//! Training seeds together: a run trained beside others (one per core, see
//! `leaderboard::train_together`) has the bits of the same run trained alone.

use std::path::{Path, PathBuf};

use benchmark::agents::agent_names;
use benchmark::leaderboard::train_together;
use benchmark::preset::Preset;
use benchmark::progress::{Bars, ProgressMode};

/// The checkpoint files that hold trained bits (weights; the metrics carry wall times).
fn weights(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    out.sort();
    out
}

#[test]
fn a_seed_trained_with_others_equals_the_seed_trained_alone() {
    let mut preset = Preset::named("smoke").unwrap();
    // A few dozen updates are enough for rounding to show if it depended on the company.
    preset
        .training
        .common
        .insert("steps".into(), toml::Value::Integer(40));
    let data = agent_core::testing::cached_bev_features(3, 6, 30, 20).unwrap();
    let root = std::env::temp_dir().join(format!("seeds-together-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let bars = Bars::new(ProgressMode::Off, 1);
    let dir =
        |tag: &str, agent: &str, s: usize| -> PathBuf { root.join(format!("{tag}-{agent}-{s}")) };
    // The flat planners (the hierarchical ones read more roles than one source).
    let agents: Vec<&str> = agent_names()
        .into_iter()
        .filter(|a| {
            benchmark::roles::agent_needs(&preset, a).unwrap() == agent_core::DataNeeds::default()
        })
        .collect();
    let mut together = Vec::new();
    for agent in &agents {
        for s in 0..3 {
            together.push((*agent, s, dir("together", agent, s)));
        }
    }
    let runs: Vec<(&str, usize, &Path)> = together
        .iter()
        .map(|(a, s, d)| (*a, *s, d.as_path()))
        .collect();
    let times = train_together(&preset, &data, &runs, &bars).unwrap();
    assert_eq!(times.len(), runs.len());
    for agent in &agents {
        let alone = dir("alone", agent, 1);
        train_together(&preset, &data, &[(*agent, 1, alone.as_path())], &bars).unwrap();
        let w = weights(&alone);
        assert!(!w.is_empty(), "{agent}: no weights written");
        assert_eq!(
            w,
            weights(&dir("together", agent, 1)),
            "{agent}: seed 1 trained beside seeds 0 and 2 differs from seed 1 alone"
        );
        assert_ne!(
            w,
            weights(&dir("together", agent, 0)),
            "{agent}: seeds 0 and 1 gave the same weights"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}
