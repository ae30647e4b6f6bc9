//! Presets: the whole leaderboard run (data, BEV size, training, evaluation) as one TOML file.
//!
//! The three presets live in `benchmark/presets/` and are compiled into the binary
//! ([`include_str!`]), so `benchmark --preset default` works from any folder; a custom file is
//! read with `--preset-file PATH`. `default.toml` documents every key. Parsing is strict: every
//! struct here is `deny_unknown_fields`, so a misspelt key is an error that names the key and
//! the file instead of a silently ignored setting; every number is range-checked (no NaN or
//! infinity anywhere, counts and amounts bounded, ordered ranges ordered), and the agent and
//! pre-training tables are parsed with the preset, so a bad value fails at once, naming its
//! key, not minutes into a run. The resolved preset is written beside the
//! results as `config.toml`, and its parts key the caches (see [`crate::cache`]).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sim::expert::NoiseConfig;
use sim::weather::Weather;

/// The compiled-in presets: (name, TOML text).
pub const PRESETS: &[(&str, &str)] = &[
    ("smoke", include_str!("../presets/smoke.toml")),
    ("default", include_str!("../presets/default.toml")),
    ("paper", include_str!("../presets/paper.toml")),
];

/// A whole leaderboard run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Preset {
    /// Name; results go to `results/<name>/`.
    pub name: String,
    /// One line for logs and the leaderboard.
    pub description: String,
    /// BEV side [px] for training and evaluation.
    pub bev_size: usize,
    /// The reward's speed cap v_max, which is also the scripted expert's top speed, in the
    /// data and in evaluation [m/s] (default Roach's 6; see `sim::reward`).
    #[serde(default = "default_max_speed")]
    pub max_speed: f32,
    /// Data collection.
    pub data: DataPreset,
    /// Training.
    pub training: TrainingPreset,
    /// Evaluation.
    pub eval: EvalPreset,
    /// Per-agent config tables, by agent name.
    #[serde(default)]
    pub agents: BTreeMap<String, toml::Table>,
}

/// Roach's v_max, the default of [`Preset::max_speed`].
fn default_max_speed() -> f32 {
    sim::reward::V_MAX
}

/// The largest [`Preset::max_speed`] [m/s] (above every lane limit of the towns).
pub const MAX_MAX_SPEED: f32 = 40.0;

/// How the expert data is collected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataPreset {
    /// Base of the data seeds (see `default.toml`).
    pub seed_base: u64,
    /// Step cap of a data episode.
    pub max_episode_steps: u32,
    /// Episodes per dataset file (the unit of caching).
    pub episodes_per_chunk: usize,
    /// Shortest random route [m].
    pub route_min_m: f32,
    /// Longest random route [m].
    pub route_max_m: f32,
    /// Expert action noise.
    pub noise: NoisePreset,
    /// The expert's perception range for hazards [m] (`sim::expert::ExpertConfig::
    /// perception_range`; absent: its own horizons).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expert_perception_m: Option<f32>,
    /// The towns driven.
    pub towns: Vec<DataTown>,
}

/// [`NoiseConfig`] in TOML form (the simulator's type has no serde on purpose: `sim` keeps
/// its config types plain).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoisePreset {
    /// Share of episodes with steer perturbations.
    pub steer_episode_share: f32,
    /// Share of episodes with longitudinal perturbations.
    pub accel_episode_share: f32,
    /// Mean time between windows [s].
    pub mean_interval_s: f32,
    /// Shortest window [s].
    pub window_min_s: f32,
    /// Longest window [s].
    pub window_max_s: f32,
    /// Steer peak range.
    #[serde(deserialize_with = "sim::map::spec::exact::pair")]
    pub steer_amplitude: (f32, f32),
    /// Accel peak range.
    #[serde(deserialize_with = "sim::map::spec::exact::pair")]
    pub accel_amplitude: (f32, f32),
    /// No window starts below this speed [m/s].
    pub min_speed: f32,
    /// Share of the starts from standstill that are delayed (absent: 0).
    #[serde(default)]
    pub start_delay_share: f32,
    /// Shortest and longest start delay [s] (absent: 0.5–2 s).
    #[serde(
        default = "default_start_delay_s",
        deserialize_with = "sim::map::spec::exact::pair"
    )]
    pub start_delay_s: (f32, f32),
}

fn default_start_delay_s() -> (f32, f32) {
    NoiseConfig::default().start_delay_s
}

impl NoisePreset {
    /// The simulator's noise config.
    pub fn config(&self) -> NoiseConfig {
        NoiseConfig {
            steer_episode_share: self.steer_episode_share,
            accel_episode_share: self.accel_episode_share,
            mean_interval_s: self.mean_interval_s,
            window_min_s: self.window_min_s,
            window_max_s: self.window_max_s,
            steer_amplitude: self.steer_amplitude,
            accel_amplitude: self.accel_amplitude,
            min_speed: self.min_speed,
            start_delay_share: self.start_delay_share,
            start_delay_s: self.start_delay_s,
        }
    }
}

/// The name suffix of a transfer row (its base agent's name + this).
pub const TRANSFER_SUFFIX: &str = "_tran";

/// The suffixes of the rows that read their base agent's table first (the transfer rows
/// and HsO-VP's ablations).
pub const ROW_SUFFIXES: [&str; 3] = [TRANSFER_SUFFIX, "_raw", "_wo_bc"];

/// What a town's data is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// The agents' training data (Tables I and II).
    Train,
    /// The test town's data for the transfer rows (OPAL Tran., HsO-VP Tran.).
    Transfer,
    /// The training towns driven with no background vehicles (walkers and lights as usual),
    /// for skill extraction (HsO-VP §V-A: the other vehicles' stochastic motion would blur the
    /// ego's skills). Its episodes draw their own seeds (see `collect`), not the `train`
    /// role's routes again.
    Skills,
}

/// One town of the data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataTown {
    /// Embedded town name.
    pub name: String,
    /// Weather set ("training", "test" or a list).
    pub weathers: String,
    /// Hours of driving (steps = hours · 36 000); exclusive with `episodes`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hours: Option<f64>,
    /// Number of episodes; exclusive with `hours`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<usize>,
    /// What the data is for.
    pub role: Role,
    /// Background vehicles (default: the town's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicles: Option<usize>,
    /// Walkers (default: the town's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walkers: Option<usize>,
}

impl DataTown {
    /// The weather set.
    pub fn weather_set(&self) -> Result<Vec<Weather>> {
        crate::eval::parse_weathers(&self.weathers)
    }
    /// (vehicles, walkers) with the town's defaults filled in.
    pub fn traffic(&self) -> (usize, usize) {
        let (v, w) = sim::map::town::default_traffic(&self.name);
        let v = if self.role == Role::Skills { 0 } else { v };
        (self.vehicles.unwrap_or(v), self.walkers.unwrap_or(w))
    }
}

/// Training settings shared by all agents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingPreset {
    /// Training runs (seeds) per agent: 1, or the number of evaluation seeds.
    pub seeds: usize,
    /// The planners' state input (default: frozen pre-trained features).
    #[serde(default)]
    pub state: StateInputKind,
    /// The shared encoder's pre-training ([`agent_core::PretrainConfig`] keys; only used with
    /// `state = "features"`).
    #[serde(default)]
    pub pretrain: toml::Table,
    /// Keys merged into every agent's table (the agent's own keys win).
    #[serde(default)]
    pub common: toml::Table,
    /// Share of each data town's episodes held out from every update, by episode seed
    /// ([`crate::split`]): what every learner scores at each log step (default 0.1; 0 holds
    /// none out).
    #[serde(default = "default_validation_share")]
    pub validation_share: f64,
}

fn default_validation_share() -> f64 {
    0.1
}

/// What the planners train on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateInputKind {
    /// One encoder pre-trained on the training data, frozen; every planner trains on its
    /// cached features (DESIGN §9, the `default` preset).
    #[default]
    Features,
    /// BEV rasters: every planner trains its own encoder end to end (the `paper` preset).
    Bev,
}

/// Evaluation settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalPreset {
    /// Evaluation seeds.
    pub seeds: usize,
    /// Threads of the evaluation, shared out to the jobs that run side by side (0: one per core).
    #[serde(default)]
    pub threads: usize,
    /// Table I: the training town.
    pub train_town: EvalTown,
    /// Table II: the unseen town.
    pub test_town: EvalTown,
}

/// One evaluation table's town.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalTown {
    /// Embedded town name.
    pub town: String,
    /// Weather set.
    pub weathers: String,
    /// The first N of the town's fixed routes.
    pub routes: usize,
    /// Step cap per episode (none: the route timeout).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<u32>,
    /// Background vehicles (default: the town's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicles: Option<usize>,
    /// Walkers (default: the town's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walkers: Option<usize>,
}

impl Preset {
    /// Parses preset text; `file` names it in errors (an unknown key names the key and file,
    /// a value out of its range names the key).
    pub fn parse(text: &str, file: &str) -> Result<Self> {
        let p: Preset = toml::from_str(text).map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
        // No setting anywhere (agent tables included) is meant to be NaN or infinite.
        let raw: toml::Table = toml::from_str(text).map_err(|e| anyhow::anyhow!("{file}: {e}"))?;
        if let Some(key) = non_finite(&toml::Value::Table(raw), "") {
            anyhow::bail!("{file}: invalid preset: {key} is not a finite number");
        }
        p.validate()
            .with_context(|| format!("{file}: invalid preset"))?;
        Ok(p)
    }

    /// A compiled-in preset by name.
    pub fn named(name: &str) -> Result<Self> {
        let (_, text) = PRESETS.iter().find(|(n, _)| *n == name).ok_or_else(|| {
            anyhow::anyhow!(
                "unknown preset '{name}'; the presets are: {} (or give --preset-file PATH)",
                PRESETS
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })?;
        Self::parse(text, &format!("benchmark/presets/{name}.toml"))
    }

    /// A preset file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read preset file {}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// The resolved preset as TOML (written as `config.toml`).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a preset serialises")
    }

    /// The table given to agent `name`: `[training.common]` overlaid with `[agents.<name>]`.
    ///
    /// A row of another agent's family, `<base>_tran`, `<base>_raw` or `<base>_wo_bc` (e.g.
    /// `opal_tran`, `hsovp_raw`), reads its base agent's table first, so the rows share one
    /// skill model unless the row's own table says otherwise.
    pub fn agent_table(&self, name: &str) -> toml::Table {
        let mut t = self.training.common.clone();
        let base = ROW_SUFFIXES.iter().find_map(|s| name.strip_suffix(s));
        for table in base.into_iter().chain([name]) {
            if let Some(own) = self.agents.get(table) {
                for (k, v) in own {
                    t.insert(k.clone(), v.clone());
                }
            }
        }
        t
    }

    /// Checks what serde cannot: ranges, names, exclusive keys, and that the agent and
    /// pre-training tables parse. Every number is bounded (see the `MAX_*` constants), so a
    /// value from a damaged or hand-edited file (1e300 hours, 2^60 vehicles, NaN shares) is
    /// an error naming its key rather than a run that hangs, allocates without bound or
    /// records NaN actions.
    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(
            (0.0..0.5).contains(&self.training.validation_share),
            "training.validation_share must be a share in [0, 0.5) (got {})",
            self.training.validation_share
        );
        anyhow::ensure!(
            (16..=MAX_BEV_SIZE).contains(&self.bev_size),
            "bev_size must be 16..={MAX_BEV_SIZE} px (got {})",
            self.bev_size
        );
        anyhow::ensure!(
            self.max_speed.is_finite() && self.max_speed >= 1.0 && self.max_speed <= MAX_MAX_SPEED,
            "max_speed must be 1..={MAX_MAX_SPEED} m/s (got {})",
            self.max_speed
        );
        let d = &self.data;
        anyhow::ensure!(
            (1..=crate::collect::SEEDS_PER_TOWN as usize).contains(&d.episodes_per_chunk),
            "data.episodes_per_chunk must be 1..={} (got {})",
            crate::collect::SEEDS_PER_TOWN,
            d.episodes_per_chunk
        );
        anyhow::ensure!(
            d.max_episode_steps >= 1,
            "data.max_episode_steps must be ≥ 1"
        );
        anyhow::ensure!(
            d.route_min_m > 0.0 && d.route_min_m < d.route_max_m && d.route_max_m <= MAX_ROUTE_M,
            "data.route_min_m and data.route_max_m must satisfy 0 < route_min_m < route_max_m ≤ {MAX_ROUTE_M} (got {} and {})",
            d.route_min_m,
            d.route_max_m
        );
        anyhow::ensure!(
            (1..=sim::rng::DATA_SEED_MAX).contains(&d.seed_base),
            "data.seed_base must be 1..={} (data seeds are 1..=DATA_SEED_MAX)",
            sim::rng::DATA_SEED_MAX
        );
        if let Some(r) = d.expert_perception_m {
            anyhow::ensure!(
                r.is_finite() && r > 0.0,
                "data.expert_perception_m must be a positive number of metres (got {r})"
            );
        }
        d.noise.validate().context("data.noise")?;
        let mut seen = Vec::new();
        for t in &d.towns {
            anyhow::ensure!(
                sim::map::town::EMBEDDED_TOWNS.contains(&t.name.as_str()),
                "data.towns: unknown town '{}'; the embedded towns are: {}",
                t.name,
                sim::map::town::EMBEDDED_TOWNS.join(", ")
            );
            anyhow::ensure!(
                !seen.contains(&(&t.name, t.role)),
                "data.towns: town '{}' twice with role {:?}",
                t.name,
                t.role
            );
            seen.push((&t.name, t.role));
            t.weather_set()
                .with_context(|| format!("data.towns '{}': weathers", t.name))?;
            match (t.hours, t.episodes) {
                (Some(h), None) => anyhow::ensure!(
                    h.is_finite() && h > 0.0,
                    "data.towns '{}': hours must be a positive number (got {h})",
                    t.name
                ),
                (None, Some(n)) => {
                    anyhow::ensure!(n > 0, "data.towns '{}': episodes must be positive", t.name)
                }
                _ => anyhow::bail!(
                    "data.towns '{}': give exactly one of `hours` or `episodes`",
                    t.name
                ),
            }
            check_traffic(t.vehicles, t.walkers)
                .with_context(|| format!("data.towns '{}'", t.name))?;
            // The last chunk this amount may need must have data seeds of its own.
            let last = crate::collect::min_chunks(d, t) - 1;
            crate::collect::ChunkConfig::new(d, t, last, self.max_speed).with_context(|| {
                format!(
                    "data.towns '{}': the amount asked for needs at least {} chunk(s) of {} episodes",
                    t.name,
                    last + 1,
                    d.episodes_per_chunk
                )
            })?;
        }
        anyhow::ensure!(
            d.towns.iter().any(|t| t.role == Role::Train),
            "data.towns: no town has role = \"train\""
        );
        anyhow::ensure!(
            d.towns
                .iter()
                .all(|t| t.role != Role::Skills || t.vehicles.unwrap_or(0) == 0),
            "data.towns: a town with role = \"skills\" is traffic-free (leave `vehicles` out or set it to 0)"
        );
        anyhow::ensure!(
            (1..=MAX_EVAL_SEEDS).contains(&self.eval.seeds),
            "eval.seeds must be 1..={MAX_EVAL_SEEDS} (got {})",
            self.eval.seeds
        );
        anyhow::ensure!(
            self.eval.threads <= MAX_THREADS,
            "eval.threads must be 0 (one per core) ..={MAX_THREADS} (got {})",
            self.eval.threads
        );
        anyhow::ensure!(
            self.training.seeds == 1 || self.training.seeds == self.eval.seeds,
            "training.seeds must be 1 or eval.seeds ({})",
            self.eval.seeds
        );
        for (key, e) in [
            ("eval.train_town", &self.eval.train_town),
            ("eval.test_town", &self.eval.test_town),
        ] {
            // The number of routes is all that is needed here: the routes file, not the town.
            let (_, routes) = sim::map::town::embedded_sources(&e.town).with_context(|| {
                format!(
                    "{key}: unknown town '{}'; the embedded towns are: {}",
                    e.town,
                    sim::map::town::EMBEDDED_TOWNS.join(", ")
                )
            })?;
            let n = sim::map::town::parse_routes(routes, &format!("maps/{}.routes.toml", e.town))?
                .len();
            anyhow::ensure!(
                e.routes >= 1 && e.routes <= n,
                "{key}: routes must be 1..={n} for '{}'",
                e.town
            );
            crate::eval::parse_weathers(&e.weathers).with_context(|| format!("{key}: weathers"))?;
            anyhow::ensure!(
                e.max_steps != Some(0),
                "{key}: max_steps must be ≥ 1 (leave it out for the route timeout)"
            );
            check_traffic(e.vehicles, e.walkers).with_context(|| key.to_string())?;
        }
        if self.training.state == StateInputKind::Features {
            let cfg: agent_core::PretrainConfig =
                agent_core::config_from_toml(&self.training.pretrain)
                    .context("training.pretrain")?;
            // The encoder reads this preset's BEVs: its patches and merges must tile them.
            let enc = agent_core::EncoderConfig {
                channels: sim::bev::CHANNELS,
                size: self.bev_size,
                ..cfg.encoder
            };
            agent_core::PatchLayout::for_config(&enc)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .context("training.pretrain.encoder")?;
        }
        for (name, make) in crate::agents::AGENTS {
            make(&self.agent_table(name))
                .with_context(|| format!("agents.{name} (with training.common merged in)"))?;
        }
        Ok(())
    }
}

/// The key (`agents.bc.lr`, `data.towns[0].hours`) of the first NaN or infinite float in `v`.
fn non_finite(v: &toml::Value, path: &str) -> Option<String> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => Some(format!("{path} = {f}")),
        toml::Value::Table(t) => t.iter().find_map(|(k, v)| {
            let p = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            non_finite(v, &p)
        }),
        toml::Value::Array(a) => a
            .iter()
            .enumerate()
            .find_map(|(i, v)| non_finite(v, &format!("{path}[{i}]"))),
        _ => None,
    }
}

/// The largest BEV side a preset may ask for [px] (the paper's is 192).
pub const MAX_BEV_SIZE: usize = 1024;
/// The most background vehicles or walkers a town may be given.
pub const MAX_TRAFFIC: usize = 1000;
/// The most evaluation seeds.
pub const MAX_EVAL_SEEDS: usize = 1000;
/// The most evaluation threads.
pub const MAX_THREADS: usize = 1024;
/// The longest random data route [m].
pub const MAX_ROUTE_M: f32 = 100_000.0;

fn check_traffic(vehicles: Option<usize>, walkers: Option<usize>) -> Result<()> {
    for (key, v) in [("vehicles", vehicles), ("walkers", walkers)] {
        if let Some(v) = v {
            anyhow::ensure!(
                v <= MAX_TRAFFIC,
                "{key} must be at most {MAX_TRAFFIC} (got {v})"
            );
        }
    }
    Ok(())
}

impl NoisePreset {
    /// Checks the ranges: shares in [0, 1], times and speeds finite and non-negative, the
    /// mean interval positive, every (min, max) pair ordered, amplitudes in [0, 2] (actions
    /// span [−1, 1]). A NaN here would be recorded in every noisy action.
    pub fn validate(&self) -> Result<()> {
        for (key, v) in [
            ("steer_episode_share", self.steer_episode_share),
            ("accel_episode_share", self.accel_episode_share),
            ("start_delay_share", self.start_delay_share),
        ] {
            anyhow::ensure!(
                (0.0..=1.0).contains(&v),
                "{key} must be a share in [0, 1] (got {v})"
            );
        }
        anyhow::ensure!(
            self.mean_interval_s.is_finite() && self.mean_interval_s > 0.0,
            "mean_interval_s must be a positive number of seconds (got {})",
            self.mean_interval_s
        );
        anyhow::ensure!(
            self.min_speed.is_finite() && self.min_speed >= 0.0,
            "min_speed must be a speed ≥ 0 (got {})",
            self.min_speed
        );
        for (key, (lo, hi), max) in [
            (
                "window_min_s, window_max_s",
                (self.window_min_s, self.window_max_s),
                None,
            ),
            ("start_delay_s", self.start_delay_s, None),
            ("steer_amplitude", self.steer_amplitude, Some(2.0)),
            ("accel_amplitude", self.accel_amplitude, Some(2.0)),
        ] {
            let ok = lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi;
            match max {
                Some(max) => anyhow::ensure!(
                    ok && hi <= max,
                    "{key} must be an ordered range in [0, {max}] (got {lo}, {hi})"
                ),
                None => anyhow::ensure!(
                    ok,
                    "{key} must be an ordered range of finite numbers ≥ 0 (got {lo}, {hi})"
                ),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compiled_presets_parse() {
        for (name, _) in PRESETS {
            let p = Preset::named(name).unwrap();
            assert_eq!(&p.name, name);
            // The resolved form parses back to the same preset.
            assert_eq!(Preset::parse(&p.to_toml(), "resolved").unwrap(), p);
        }
    }

    #[test]
    fn unknown_keys_are_rejected_with_key_and_file() {
        let text = include_str!("../presets/smoke.toml")
            .replace("[data.noise]", "[data.noise]\nsteer_share = 0.1");
        let e = format!("{:#}", Preset::parse(&text, "my.toml").unwrap_err());
        assert!(e.contains("my.toml") && e.contains("steer_share"), "{e}");
        let text = include_str!("../presets/smoke.toml")
            .replace("bev_size = 64", "bev_size = 64\nbev_sise = 3");
        let e = format!("{:#}", Preset::parse(&text, "other.toml").unwrap_err());
        assert!(e.contains("other.toml") && e.contains("bev_sise"), "{e}");
    }

    #[test]
    fn transfer_rows_read_their_base_table_and_skills_towns_are_traffic_free() {
        let mut p = Preset::named("smoke").unwrap();
        let mut base = toml::Table::new();
        base.insert("skill_steps".into(), toml::Value::Integer(7));
        base.insert("beta".into(), toml::Value::Float(0.5));
        p.agents.insert("opal".into(), base);
        let mut own = toml::Table::new();
        own.insert("beta".into(), toml::Value::Float(0.2));
        p.agents.insert("opal_tran".into(), own);
        let t = p.agent_table("opal_tran");
        assert_eq!(t["skill_steps"].as_integer(), Some(7));
        assert_eq!(t["beta"].as_float(), Some(0.2));
        assert_eq!(t["batch"].as_integer(), Some(64));
        assert!(!p.agent_table("opal").contains_key("lr"));
        let skills = p
            .data
            .towns
            .iter()
            .find(|t| t.role == Role::Skills)
            .unwrap();
        assert_eq!(skills.traffic().0, 0, "a skills town has no vehicles");
        let mut bad = p.clone();
        let i = bad
            .data
            .towns
            .iter()
            .position(|t| t.role == Role::Skills)
            .unwrap();
        bad.data.towns[i].vehicles = Some(3);
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("skills"), "{err}");
    }

    #[test]
    fn agent_tables_overlay_the_common_keys() {
        let mut p = Preset::named("smoke").unwrap();
        let mut own = toml::Table::new();
        own.insert("lr".into(), toml::Value::Float(3e-4));
        own.insert("expectile".into(), toml::Value::Float(0.7));
        p.agents.insert("iql".into(), own);
        let t = p.agent_table("iql");
        assert_eq!(t["lr"].as_float(), Some(3e-4));
        assert_eq!(t["batch"].as_integer(), Some(64));
        assert_eq!(t["expectile"].as_float(), Some(0.7));
        assert_eq!(p.agent_table("bc")["steps"].as_integer(), Some(20));
        assert!(!p.agent_table("bc").contains_key("lr"));
        // Every registered agent accepts the compiled presets' tables.
        for name in ["smoke", "default", "paper"] {
            let p = Preset::named(name).unwrap();
            for (agent, make) in crate::agents::AGENTS {
                make(&p.agent_table(agent))
                    .unwrap_or_else(|e| panic!("preset {name}, agent {agent}: {e:#}"));
            }
        }
    }
}
