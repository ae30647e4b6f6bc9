//! Learning curves: every training run's logged metrics, as `curves/<agent>.csv` and
//! `curves/<agent>.png` in the results folder.
//!
//! **Why.** A planner's row in the tables says how it drives, not why: CQL's over-estimated
//! Q values, a critic that diverges, an encoder whose hazard term never falls are visible only
//! in the training histories, and those live in the git-ignored cache beside the checkpoints
//! (`history.jsonl`: the metrics averaged over every `log_every` updates, as
//! `agent_core::fit` logs them). At report time this module turns them into what wandb or
//! TensorBoard would show: one small chart per metric (losses, Q / V estimates, the CQL gap,
//! the encoder's pre-training terms), one line per training seed, and the numbers as CSV.
//!
//! **Shards.** A shard writes the curves of the runs it trained; [`read_dir`] reads them back
//! so `merge` can join the parts' runs (one copy of each agent × seed) and draw them again.
//! Everything is ordered (agents by name, seeds, steps, metric names), so the files are the
//! same bytes on every run.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};

use crate::charts::{self, LinePanel, Series};

/// Logged metrics of one update step (ordered by name).
pub type Metrics = BTreeMap<String, f64>;

/// One training run's history.
#[derive(Clone, Debug, PartialEq)]
pub struct History {
    /// The agent (or `encoder` for the shared encoder's pre-training).
    pub agent: String,
    /// The training seed.
    pub seed: u64,
    /// (update step, metrics averaged over the updates since the previous entry), in order.
    pub points: Vec<(usize, Metrics)>,
}

/// The size of every curves chart.
pub const SIZE: (u32, u32) = (800, 500);

/// The file name of a training run's history in its cache folder.
pub const HISTORY_FILE: &str = agent_core::checkpoint::HISTORY_FILE;

/// Reads a `history.jsonl` (one `{"step": n, "metrics": {...}}` a line;
/// [`agent_core::checkpoint::read_history_file`]).
pub fn read_history(path: &Path) -> Result<Vec<(usize, Metrics)>> {
    agent_core::checkpoint::read_history_file(path)
}

/// Writes `points` as a `history.jsonl` ([`agent_core::checkpoint::history_jsonl`]).
pub fn history_jsonl(points: &[(usize, Metrics)]) -> Result<String> {
    Ok(agent_core::checkpoint::history_jsonl(points))
}

/// The metric names of `runs`, sorted.
fn metric_names(runs: &[&History]) -> Vec<String> {
    let mut names: Vec<String> = runs
        .iter()
        .flat_map(|h| h.points.iter().flat_map(|(_, m)| m.keys().cloned()))
        .collect();
    names.sort();
    names.dedup();
    names
}

/// The runs of one agent as CSV: `seed,step,<metric>...` (metrics sorted by name, an empty
/// cell where a run did not log one).
pub fn csv(runs: &[&History]) -> String {
    let names = metric_names(runs);
    let mut s = String::from("seed,step");
    for n in &names {
        s.push(',');
        s += n;
    }
    s.push('\n');
    for h in runs {
        for (step, m) in &h.points {
            s += &format!("{},{step}", h.seed);
            for n in &names {
                s.push(',');
                if let Some(v) = m.get(n) {
                    s += &v.to_string();
                }
            }
            s.push('\n');
        }
    }
    s
}

/// Parses [`csv`]'s output of `agent` back into runs; errors name `file` and the line.
pub fn parse_csv(agent: &str, text: &str, file: &str) -> Result<Vec<History>> {
    let mut lines = text.lines().enumerate();
    let header: Vec<&str> = lines
        .next()
        .map(|(_, l)| l.split(',').collect())
        .unwrap_or_default();
    anyhow::ensure!(
        header.len() >= 2 && header[0] == "seed" && header[1] == "step",
        "{file}: line 1: expected a header starting with 'seed,step'"
    );
    let mut runs: Vec<History> = Vec::new();
    for (i, line) in lines.filter(|(_, l)| !l.trim().is_empty()) {
        let cells: Vec<&str> = line.split(',').collect();
        anyhow::ensure!(
            cells.len() == header.len(),
            "{file}: line {}: {} cells, the header has {}",
            i + 1,
            cells.len(),
            header.len()
        );
        let seed: u64 = cells[0]
            .parse()
            .with_context(|| format!("{file}: line {}: seed '{}'", i + 1, cells[0]))?;
        let step: usize = cells[1]
            .parse()
            .with_context(|| format!("{file}: line {}: step '{}'", i + 1, cells[1]))?;
        let mut m = Metrics::new();
        for (name, cell) in header[2..].iter().zip(&cells[2..]) {
            if !cell.is_empty() {
                let v: f64 = cell
                    .parse()
                    .with_context(|| format!("{file}: line {}: {name} '{cell}'", i + 1))?;
                m.insert(name.to_string(), v);
            }
        }
        match runs.last_mut() {
            Some(h) if h.seed == seed => h.points.push((step, m)),
            _ => runs.push(History {
                agent: agent.to_string(),
                seed,
                points: vec![(step, m)],
            }),
        }
    }
    Ok(runs)
}

/// The prefix of a held-out metric (`agent_core::validation`): `val_x` is metric `x` on the
/// validation episodes.
pub const VALIDATION_PREFIX: &str = "val_";

/// The chart of one agent's runs: a panel per metric, a line per seed, and in the panel of
/// every training metric `x` that has a held-out counterpart `val_x` a second line per seed
/// for it ("seed k val"); a held-out metric with no training counterpart has a panel of its
/// own.
pub fn png(agent: &str, runs: &[&History]) -> Result<Vec<u8>> {
    let names = metric_names(runs);
    let has = |n: &str| names.iter().any(|m| m == n);
    let series = |n: &str, suffix: &str| -> Vec<Series> {
        runs.iter()
            .map(|h| Series {
                name: format!("seed {}{suffix}", h.seed),
                points: h
                    .points
                    .iter()
                    .filter_map(|(step, m)| m.get(n).map(|v| (*step as f64, *v)))
                    .collect(),
            })
            .collect()
    };
    let panels: Vec<LinePanel> = names
        .iter()
        .filter(|n| match n.strip_prefix(VALIDATION_PREFIX) {
            Some(train) => !has(train),
            None => true,
        })
        .map(|n| {
            let held_out = format!("{VALIDATION_PREFIX}{n}");
            let mut lines = series(n, "");
            if has(&held_out) {
                lines.extend(series(&held_out, " val"));
            }
            LinePanel {
                title: n.clone(),
                series: lines,
            }
        })
        .collect();
    let columns = match panels.len() {
        0..=4 => 2,
        5..=6 => 3,
        _ => 4,
    };
    charts::lines_png(
        &format!("{agent}: training metrics against updates"),
        &panels,
        columns,
        SIZE,
    )
}

/// Writes `curves/<agent>.csv` and `.png` under `out` for every agent of `runs` (one copy of
/// each agent × seed, the first given), in name and seed order.
pub fn write(out: &Path, runs: &[History]) -> Result<()> {
    let mut agents: Vec<&str> = runs.iter().map(|h| h.agent.as_str()).collect();
    agents.sort();
    agents.dedup();
    if agents.is_empty() {
        return Ok(());
    }
    let dir = out.join("curves");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for agent in agents {
        let mut of: Vec<&History> = Vec::new();
        for h in runs.iter().filter(|h| h.agent == agent) {
            if !of.iter().any(|o| o.seed == h.seed) {
                of.push(h);
            }
        }
        of.sort_by_key(|h| h.seed);
        crate::cache::write_atomic(&dir.join(format!("{agent}.csv")), csv(&of).as_bytes())?;
        crate::cache::write_atomic(&dir.join(format!("{agent}.png")), &png(agent, &of)?)?;
    }
    Ok(())
}

/// The runs in a results folder's `curves/*.csv` (none when it has no such folder).
pub fn read_dir(out: &Path) -> Result<Vec<History>> {
    let dir = out.join("curves");
    let Ok(rd) = std::fs::read_dir(&dir) else {
        return Ok(Vec::new());
    };
    let mut files: Vec<std::path::PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "csv"))
        .collect();
    files.sort();
    let mut runs = Vec::new();
    for f in files {
        let agent = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let text =
            std::fs::read_to_string(&f).with_context(|| format!("reading {}", f.display()))?;
        runs.extend(parse_csv(&agent, &text, &f.display().to_string())?);
    }
    Ok(runs)
}
