//! The leaderboard pipeline: collect (or reuse) expert data → train every registered agent →
//! evaluate each agent and the Expert on Table I and Table II over the evaluation seeds →
//! write `results/<preset>/`.
//!
//! **Jobs.** The unit of evaluation is a job (agent × evaluation seed × table); the job list
//! is in a fixed order (registry order with the Expert last, then seed, then table), and
//! `--shard I/N` keeps jobs `I−1, I−1+N, …` so that N machines split the list. A shard
//! collects the data (cached, so a shared cache folder collects once), trains only the
//! agents and seeds its jobs need, and writes its rows and job list to its own folder;
//! [`merge`] checks the parts against the full job list (no row twice, none missing) and
//! builds the tables. Rows are ordered by agent, table, seed and route, whatever the order
//! in which jobs ran, so a merged run equals a single one byte for byte. Within a run, the
//! training runs and then the evaluation jobs that are not cached run side by side, one per
//! core ([`crate::workers`]); neither depends on the thread count for its bits.
//!
//! **Caching and recovery.** Every dataset chunk, training run and evaluation job is a
//! [`crate::cache`] entry keyed by its inputs and the code version, written atomically; a
//! restarted run reuses each finished entry and redoes only unfinished ones, so a run killed
//! at any moment resumes to the same `runs.jsonl`. To test that, the binary honours
//! `BENCHMARK_KILL_AT=<stage>:<n>` (stage `collect`, `train` or `eval`): the process exits
//! abruptly (status 137, as a SIGKILL'd process) after the n-th unit of that stage that it
//! computed itself (reused entries do not count). A cached dataset chunk that is corrupt,
//! truncated or of another format version is an error naming the file and the reason, not
//! silently recollected: that is disk damage or a tool mismatch someone should see.
//!
//! **Policies.** Learned agents are evaluated through [`agent_core::SimPolicy`]: each episode
//! loads the trained checkpoint and acts on the observation the environment renders
//! (`Scenario::bev` at the preset's size), never on the privileged state. The Expert is the
//! demonstrator of the data with its noise off: the scripted expert with the preset's
//! `data.expert_perception_m` (the registry's `expert` when that is absent).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sim::dataset::Dataset;
use sim::map::LaneGraph;
use sim::BevConfig;

use crate::agents::AGENTS;
use crate::cache::{self, Cache};
use crate::charts;
use crate::collect::{self, ChunkConfig};
use crate::curves;
use crate::datasource::DatasetSource;
use crate::eval::{self, EpisodeRow, EvalConfig};
use crate::preset::{EvalTown, Preset, Role, StateInputKind};
use crate::progress::{Bars, ProgressMode};
use crate::skill_analysis;
use crate::stats::{self, Stats};
use crate::tables::{self, TableSpec};
use agent_core::{BatchSource, CachedFeatures, Featuriser, PretrainConfig};

/// The Expert's policy name (the data's demonstrator, noise off).
pub const EXPERT: &str = "expert";

/// A pipeline stage, for the kill hook.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Data collection (unit: a dataset chunk).
    Collect,
    /// Training (unit: a training run).
    Train,
    /// Evaluation (unit: a job).
    Eval,
}

/// `BENCHMARK_KILL_AT=<stage>:<n>`: exit abruptly after the n-th computed unit of a stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KillAt {
    /// The stage.
    pub stage: Stage,
    /// After this many computed units.
    pub after: usize,
}

impl std::str::FromStr for KillAt {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let (st, n) = s.split_once(':').with_context(|| {
            format!("BENCHMARK_KILL_AT='{s}': expected <collect|train|eval>:<n>")
        })?;
        let stage = match st {
            "collect" => Stage::Collect,
            "train" => Stage::Train,
            "eval" => Stage::Eval,
            _ => anyhow::bail!(
                "BENCHMARK_KILL_AT='{s}': unknown stage '{st}' (collect, train or eval)"
            ),
        };
        let after = n
            .parse()
            .with_context(|| format!("BENCHMARK_KILL_AT='{s}': '{n}' is not a count"))?;
        Ok(Self { stage, after })
    }
}

/// `--shard I/N`: the I-th (1-based) of N parts of the job list.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// I, 1-based.
    pub index: usize,
    /// N.
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let (i, n) = s
            .split_once('/')
            .with_context(|| format!("--shard '{s}': expected I/N, e.g. 1/4"))?;
        let index: usize = i
            .trim()
            .parse()
            .with_context(|| format!("--shard '{s}': I is not a number"))?;
        let count: usize = n
            .trim()
            .parse()
            .with_context(|| format!("--shard '{s}': N is not a number"))?;
        anyhow::ensure!(count >= 1, "--shard '{s}': N must be at least 1");
        anyhow::ensure!(
            index >= 1 && index <= count,
            "--shard '{s}': I must be in 1..={count} (shards are numbered from 1)"
        );
        Ok(Self { index, count })
    }
}

/// Which evaluation table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Table {
    /// Table I: the training town, training weathers.
    I,
    /// Table II: the unseen town, unseen weathers.
    II,
}

/// One evaluation job.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Job {
    /// Agent id (or [`EXPERT`]).
    pub agent: String,
    /// Evaluation seed index k (seed `EVAL_SEED_BASE + k`).
    pub seed: usize,
    /// Table.
    pub table: Table,
}

/// The full job list of a preset with `agents` registered, in its fixed order. A transfer
/// row (trained on the test town's data) is evaluated in Table II only.
pub fn job_list(preset: &Preset, agents: &[&str]) -> Vec<Job> {
    let mut jobs = Vec::new();
    for agent in agents.iter().copied().chain([EXPERT]) {
        let transfer =
            agent != EXPERT && crate::roles::agent_needs(preset, agent).is_ok_and(|n| n.transfer);
        let tables: &[Table] = if transfer {
            &[Table::II]
        } else {
            &[Table::I, Table::II]
        };
        for seed in 0..preset.eval.seeds {
            for &table in tables {
                jobs.push(Job {
                    agent: agent.to_string(),
                    seed,
                    table,
                });
            }
        }
    }
    jobs
}

/// The jobs of shard `s`.
pub fn shard_jobs(jobs: &[Job], s: Option<Shard>) -> Vec<Job> {
    match s {
        None => jobs.to_vec(),
        Some(s) => jobs
            .iter()
            .enumerate()
            .filter(|(i, _)| i % s.count == s.index - 1)
            .map(|(_, j)| j.clone())
            .collect(),
    }
}

/// What a run is asked to do.
#[derive(Clone, Debug)]
pub struct Options {
    /// The preset.
    pub preset: Preset,
    /// Output folder (`results/<preset>/`, or a shard's folder).
    pub out: PathBuf,
    /// The cache.
    pub cache: Cache,
    /// Only this part of the job list.
    pub shard: Option<Shard>,
    /// The kill hook (the binary sets it from `BENCHMARK_KILL_AT`).
    pub kill_at: Option<KillAt>,
    /// How the stages show their progress.
    pub progress: ProgressMode,
    /// Only these registered agents (`None`: all of them).
    pub agents: Option<Vec<String>>,
}

/// The registered agents `selection` names, in registry order (all of them for `None`); an
/// unknown name is an error that lists the registry.
pub fn selected_agents(selection: Option<&[String]>) -> Result<Vec<&'static str>> {
    let all: Vec<&'static str> = AGENTS.iter().map(|(n, _)| *n).collect();
    let Some(names) = selection else {
        return Ok(all);
    };
    for n in names {
        if !all.contains(&n.as_str()) {
            anyhow::bail!(
                "--agents: no agent named '{n}' (registered: {})",
                all.join(", ")
            );
        }
    }
    Ok(all
        .into_iter()
        .filter(|a| names.iter().any(|n| n == a))
        .collect())
}

/// What a part writes beside its rows, so [`merge`] can check completeness.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PartInfo {
    /// The shard (None: the whole run).
    pub shard: Option<Shard>,
    /// The full job list.
    pub jobs: Vec<Job>,
    /// Routes per table (I, II).
    pub routes: (usize, usize),
    /// The resolved preset, as TOML.
    pub preset: String,
}

/// Counts computed units and fires the kill hook.
struct Killer {
    at: Option<KillAt>,
    done: [usize; 3],
}

impl Killer {
    fn finished(&mut self, stage: Stage) {
        let i = stage as usize;
        self.done[i] += 1;
        if let Some(k) = self.at {
            if k.stage == stage && self.done[i] == k.after {
                eprintln!(
                    "BENCHMARK_KILL_AT: exiting abruptly after {} computed {stage:?} unit(s)",
                    k.after
                );
                std::process::exit(137);
            }
        }
    }
}

/// A town's collected data, cut to the preset's amount, with the keys of its chunks.
pub struct TownData {
    /// Town name.
    pub town: String,
    /// Its role.
    pub role: Role,
    /// Its lane graph.
    pub graph: Arc<LaneGraph>,
    /// All episodes (the chunks joined, cut to the amount).
    pub dataset: Dataset,
    /// Per episode of `dataset`, whether it is held out from training ([`crate::split`]).
    pub held_out: Vec<bool>,
    /// Cache keys of the chunks used and the episodes kept, and the held-out share when
    /// above zero (part of training keys).
    pub chunk_keys: Vec<String>,
}

impl TownData {
    /// The episodes training reads (all but the held-out ones).
    pub fn training_part(&self) -> Dataset {
        crate::split::part(&self.dataset, &self.held_out, false)
    }

    /// The held-out episodes (never read by an update).
    pub fn validation_part(&self) -> Dataset {
        crate::split::part(&self.dataset, &self.held_out, true)
    }

    /// The town's name, with its role when that is not `train` (e.g. `hamlet (skills)`).
    pub fn label(&self) -> String {
        match self.role {
            Role::Train => self.town.clone(),
            Role::Transfer => format!("{} (transfer)", self.town),
            Role::Skills => format!("{} (skills)", self.town),
        }
    }
}

/// Collects (or loads) every data town of the preset.
fn collect_all(
    preset: &Preset,
    cache: &Cache,
    killer: &mut Killer,
    bars: &Bars,
) -> Result<Vec<TownData>> {
    let data = &preset.data;
    let dir = cache.root().join(cache::DATA_STAGE);
    cache::clean_partials(&dir);
    let mut out = Vec::new();
    for town in &data.towns {
        let t0 = Instant::now();
        let graph = Arc::new(sim::map::town::load_embedded(&town.name)?.graph);
        let target = collect::step_target(town);
        let label = match town.role {
            Role::Train => town.name.clone(),
            Role::Transfer => format!("{} (transfer)", town.name),
            Role::Skills => format!("{} (skills)", town.name),
        };
        let bar = match target {
            Some(t) => bars.stage(format!("collect {label}"), t, "steps"),
            None => bars.stage(
                format!("collect {label}"),
                town.episodes.unwrap_or(0) as u64,
                "episodes",
            ),
        };
        let mut chunks: Vec<Dataset> = Vec::new();
        let mut keys = Vec::new();
        let (mut reused, mut made) = (0usize, 0usize);
        let mut made_steps = 0u64;
        let mut j = 0usize;
        loop {
            let cfg = ChunkConfig::new(data, town, j, preset.max_speed)?;
            let key = cache::key(cache::DATA_STAGE, &cfg);
            let path = cache.path(
                cache::DATA_STAGE,
                &format!("{}-{j:04}-{key}.drvsimds", town.name),
            );
            let ds = if cache.hit(&path) {
                reused += 1;
                Dataset::load_matching(&path, &cfg.json()).map_err(|e| {
                    anyhow::anyhow!("cached dataset chunk refused: {e}\n(delete the file to collect it again, or run with --no-cache)")
                })?
            } else {
                let tick = |steps: u64| {
                    if target.is_some() {
                        bar.inc(steps)
                    } else {
                        bar.inc(1)
                    }
                };
                let ds = collect::collect_chunk(&graph, &cfg, &tick)?;
                ds.save(&path)?;
                made += 1;
                made_steps += ds.transitions() as u64;
                killer.finished(Stage::Collect);
                ds
            };
            chunks.push(ds);
            keys.push(key);
            j += 1;
            bars.overall().inc(1);
            if j >= collect::min_chunks(data, town) {
                let mut cut = chunks.clone();
                if collect::cut_to_amount(town, &mut cut) {
                    chunks = cut;
                    break;
                }
                bars.overall().inc_length(1);
            }
        }
        keys.truncate(chunks.len());
        let kept = chunks.last().map(|c| c.episodes.len()).unwrap_or(0);
        keys.push(format!("last-chunk-episodes:{kept}"));
        let mut dataset = Dataset {
            config: String::new(),
            episodes: Vec::new(),
        };
        for c in chunks {
            dataset.episodes.extend(c.episodes);
        }
        dataset.config = serde_json::json!({ "town": town.name, "chunks": keys }).to_string();
        let share = preset.training.validation_share;
        let held_out = crate::split::held_out(&dataset, share);
        if share > 0.0 {
            keys.push(format!("validation-share:{share}"));
        }
        bar.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        bars.log(format!(
            "data {}: {} episodes ({} held out), {} steps ({:.2} h); {} chunk(s) reused, {} collected{}",
            label,
            dataset.episodes.len(),
            held_out.iter().filter(|&&h| h).count(),
            dataset.transitions(),
            dataset.transitions() as f64 / collect::STEPS_PER_HOUR,
            reused,
            made,
            if made > 0 {
                format!(
                    " ({made_steps} steps in {secs:.1} s, {:.0} steps/s)",
                    made_steps as f64 / secs
                )
            } else {
                String::new()
            }
        ));
        out.push(TownData {
            town: town.name.clone(),
            role: town.role,
            graph,
            dataset,
            held_out,
            chunk_keys: keys,
        });
    }
    Ok(out)
}

/// The data (and their keys) a preset collects, without training: also used by `export`.
pub fn collect_data(
    preset: &Preset,
    cache: &Cache,
    kill_at: Option<KillAt>,
    progress: ProgressMode,
) -> Result<Vec<TownData>> {
    let mut killer = Killer {
        at: kill_at,
        done: [0; 3],
    };
    let bars = Bars::new(progress, preset.data.towns.len() as u64);
    collect_all(preset, cache, &mut killer, &bars)
}

fn eval_town(preset: &Preset, table: Table) -> &EvalTown {
    match table {
        Table::I => &preset.eval.train_town,
        Table::II => &preset.eval.test_town,
    }
}

fn eval_config(preset: &Preset, agent: &str, table: Table, seed: usize) -> Result<EvalConfig> {
    let t = eval_town(preset, table);
    let mut cfg = EvalConfig::new(agent, &t.town, 1);
    cfg.seeds = vec![sim::rng::EVAL_SEED_BASE + seed as u64];
    cfg.weathers = eval::parse_weathers(&t.weathers)?;
    let (v, w) = sim::map::town::default_traffic(&t.town);
    cfg.vehicles = t.vehicles.unwrap_or(v);
    cfg.walkers = t.walkers.unwrap_or(w);
    cfg.max_steps = t.max_steps;
    cfg.max_speed = preset.max_speed;
    if agent != EXPERT {
        cfg.bev = Some(BevConfig::new(preset.bev_size));
    }
    Ok(cfg)
}

/// Forwards [`agent_core::LearnedPolicy`] through a box (so a loaded checkpoint fits
/// [`agent_core::SimPolicy`]).
struct Boxed(Box<dyn agent_core::LearnedPolicy>);

impl agent_core::LearnedPolicy for Boxed {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn reset(&mut self, seed: u64) {
        self.0.reset(seed)
    }
    fn act(&mut self, obs: &agent_core::Observation) -> Result<sim::Action> {
        self.0.act(obs)
    }
    fn act_batch(&mut self, obs: &[agent_core::Observation]) -> Result<Vec<sim::Action>> {
        self.0.act_batch(obs)
    }
    fn save(&self, dir: &Path) -> Result<()> {
        self.0.save(dir)
    }
    fn stateless(&self) -> bool {
        self.0.stateless()
    }
    fn status(&self) -> Option<String> {
        self.0.status()
    }
    fn lockstep(&self) -> bool {
        self.0.lockstep()
    }
    fn begin_episodes(&mut self, seeds: &[u64]) {
        self.0.begin_episodes(seeds)
    }
    fn act_episodes(
        &mut self,
        obs: &[agent_core::Observation],
        slots: &[usize],
    ) -> Result<Vec<sim::Action>> {
        self.0.act_episodes(obs, slots)
    }
}

/// The observation a learned agent gets: the env's rendered BEV and measurements.
fn observe(env: &sim::Env) -> agent_core::Observation {
    let o = env
        .observation()
        .expect("learned agents are evaluated with Scenario::bev set");
    agent_core::Observation {
        bev: o.bev.data().to_vec(),
        measurements: o.measurements.to_array().to_vec(),
    }
}

/// Sorts rows into the output order: agent (job-list order), table, seed, route.
fn sort_rows(rows: &mut [EpisodeRow], jobs: &[Job], preset: &Preset) {
    let agents: Vec<&str> = {
        let mut a: Vec<&str> = Vec::new();
        for j in jobs {
            if !a.contains(&j.agent.as_str()) {
                a.push(&j.agent);
            }
        }
        a
    };
    let table_of = |town: &str| {
        if town == preset.eval.train_town.town {
            0
        } else {
            1
        }
    };
    rows.sort_by_key(|r| {
        (
            agents
                .iter()
                .position(|a| *a == r.policy)
                .unwrap_or(usize::MAX),
            table_of(&r.town),
            r.seed,
            r.route,
        )
    });
}

/// The state-input part of every training key: the mode and, for features, the resolved
/// pre-training config.
fn state_input_json(preset: &Preset) -> Result<serde_json::Value> {
    Ok(match preset.training.state {
        StateInputKind::Bev => serde_json::json!({ "kind": "bev" }),
        StateInputKind::Features => {
            let cfg: PretrainConfig = agent_core::config_from_toml(&preset.training.pretrain)
                .context("preset [training.pretrain]")?;
            serde_json::json!({ "kind": "features", "pretrain": cfg })
        }
    })
}

/// The chunk keys of the training towns' data (part of every training key).
fn training_keys(data: &[TownData]) -> Vec<(&str, &Vec<String>)> {
    crate::roles::role_keys(data, Role::Train)
}

/// The BEV source over the training towns' episodes, at the preset's size.
fn training_bev(preset: &Preset, data: &[TownData]) -> DatasetSource {
    crate::roles::role_bev(preset, data, Role::Train).expect("presets have a train town")
}

/// The data identity of every training run and shared stage: the chunk keys of each role.
fn data_keys(data: &[TownData]) -> serde_json::Value {
    serde_json::json!({
        "train": crate::roles::role_keys(data, Role::Train),
        "skills": crate::roles::role_keys(data, Role::Skills),
        "transfer": crate::roles::role_keys(data, Role::Transfer),
    })
}

/// The cache key and folder of training run `s` of `agent`: its config, seed, BEV size, state
/// input and the training data's chunk keys.
fn train_run_key(
    preset: &Preset,
    cache: &Cache,
    agent: &str,
    s: usize,
    train_keys: &[(&str, &Vec<String>)],
    roles: &serde_json::Value,
    state_input: &serde_json::Value,
) -> Result<(String, PathBuf)> {
    let (_, factory) = AGENTS
        .iter()
        .find(|(n, _)| *n == agent)
        .with_context(|| format!("agent '{agent}' is not registered"))?;
    let algo = factory(&preset.agent_table(agent))
        .with_context(|| format!("configuring agent '{agent}'"))?;
    // The roles a row reads beyond the training towns are part of its key.
    let needs = algo.needs();
    let roles = serde_json::json!({
        "skills": needs.skills.then(|| &roles["skills"]),
        "transfer": needs.transfer.then(|| &roles["transfer"]),
    });
    let key = cache::key(
        "train",
        &serde_json::json!({
            "agent": agent, "config": algo.config_json(), "seed": s,
            "bev_size": preset.bev_size, "data": train_keys, "state": state_input,
            "roles": roles,
        }),
    );
    let dir = cache.path("train", &format!("{agent}-s{s}-{key}"));
    Ok((key, dir))
}

/// Training run `seed` of `agent` in `preset`, loaded from `cache` as a leaderboard run would
/// find it; if it is not there it is trained first (alone, with a line saying so), with the
/// data and the encoder collected, pre-trained or loaded on the way. For `render --agent` and
/// `eval --agent`. Returns the policy and its checkpoint folder.
pub fn trained_planner(
    preset: &Preset,
    cache: &Cache,
    agent: &str,
    seed: usize,
    progress: ProgressMode,
) -> Result<(Box<dyn agent_core::LearnedPolicy>, PathBuf)> {
    anyhow::ensure!(
        AGENTS.iter().any(|(n, _)| *n == agent),
        "no registered agent named '{agent}' (registered: {})",
        crate::agents::agent_names().join(", ")
    );
    anyhow::ensure!(
        seed < preset.training.seeds,
        "training seed {seed} does not exist: preset '{}' trains {} seed(s) (0..{})",
        preset.name,
        preset.training.seeds,
        preset.training.seeds
    );
    let data = collect_data(preset, cache, None, progress)?;
    let train_keys = training_keys(&data);
    let roles = data_keys(&data);
    let state_input = state_input_json(preset)?;
    let (_, dir) = train_run_key(
        preset,
        cache,
        agent,
        seed,
        &train_keys,
        &roles,
        &state_input,
    )?;
    let bars = Bars::new(progress, 1);
    if cache.hit(&dir) {
        bars.log(format!("{agent} seed {seed}: loaded {}", dir.display()));
    } else {
        bars.log(format!(
            "{agent} seed {seed} is not in the cache ({}): training it first",
            dir.display()
        ));
        let needs = crate::roles::agent_needs(preset, agent)?;
        let sources = build_sources(preset, &data, &train_keys, cache, &bars, needs)?;
        let stages = stages_for(preset, &data, cache, &state_input);
        train_together_with(
            preset,
            &sources,
            &stages,
            &[(agent, seed, dir.as_path())],
            &bars,
        )?;
    }
    let (_, factory) = AGENTS
        .iter()
        .find(|(n, _)| *n == agent)
        .expect("checked above");
    let policy = factory(&preset.agent_table(agent))?
        .load(&dir)
        .with_context(|| format!("loading {}", dir.display()))?;
    Ok((policy, dir))
}

/// Evaluates the checkpoint in `dir` of `agent` on `routes` with `cfg` (the scenario's `bev`
/// set): a policy that can act for many episodes at once (stateless, or keeping each one's
/// state in its slot) acts for all of them in lockstep (one batched pass per step), any
/// other gets a fresh copy per episode. The rows do not depend on `threads`.
#[allow(clippy::too_many_arguments)]
pub fn run_planner_grid(
    preset: &Preset,
    agent: &str,
    dir: &Path,
    graph: Arc<LaneGraph>,
    routes: &[eval::EvalRoute],
    cfg: &EvalConfig,
    threads: Option<usize>,
    bar: &indicatif::ProgressBar,
) -> Result<Vec<EpisodeRow>> {
    let (_, factory) = AGENTS
        .iter()
        .find(|(n, _)| *n == agent)
        .with_context(|| format!("agent '{agent}' is not registered"))?;
    let algo = factory(&preset.agent_table(agent))?;
    let load = || {
        algo.load(dir)
            .with_context(|| format!("loading {}", dir.display()))
    };
    let mut first = load()?;
    if first.lockstep() {
        // One instance acts for every episode, one batched pass per step.
        return eval::run_grid_lockstep(graph, routes, cfg, threads, bar, first.as_mut(), &observe);
    }
    // `Algorithm` is not `Sync`, so the checkpoints (one fresh copy per episode, as registry
    // policies are made fresh) are loaded here and handed out to the episode threads.
    let mut loaded = vec![first];
    for _ in 1..eval::grid(cfg, routes.len()).len() {
        loaded.push(load()?);
    }
    let pool = std::sync::Mutex::new(loaded);
    let make = || -> Result<Box<dyn sim::policy::Policy>> {
        let p = pool
            .lock()
            .expect("not poisoned")
            .pop()
            .context("one checkpoint per episode")?;
        Ok(planner_as_policy(p))
    };
    eval::run_grid_with(graph, routes, cfg, threads, bar, &make)
}

/// A loaded planner as a simulator policy that acts on the observation the environment
/// renders (the scenario must have `bev` set, at the preset's size).
pub fn planner_as_policy(
    policy: Box<dyn agent_core::LearnedPolicy>,
) -> Box<dyn sim::policy::Policy> {
    Box::new(agent_core::SimPolicy::new(Boxed(policy), observe))
}

/// The cache folder of the shared encoder (`state = "features"`; `None` for `"bev"`), keyed
/// by the data and its config.
fn encoder_dir(
    preset: &Preset,
    train_keys: &[(&str, &Vec<String>)],
    cache: &Cache,
) -> Result<Option<PathBuf>> {
    if preset.training.state == StateInputKind::Bev {
        return Ok(None);
    }
    let cfg: PretrainConfig = agent_core::config_from_toml(&preset.training.pretrain)
        .context("preset [training.pretrain]")?;
    let key = cache::key(
        "encoder",
        &serde_json::json!({
            "config": cfg, "bev_size": preset.bev_size, "data": train_keys,
        }),
    );
    Ok(Some(cache.path("train", &format!("encoder-{key}"))))
}

/// The learning curves of this run's training: every planner run it trained or reused and,
/// when some were, the shared encoder's pre-training. A cached run without a history (made
/// before histories were kept) is left out with a log line.
fn training_histories(
    trained: &[((String, usize), PathBuf, String)],
    encoder: Option<PathBuf>,
    bars: &Bars,
) -> Result<Vec<curves::History>> {
    let mut runs = Vec::new();
    let encoder = encoder
        .filter(|_| !trained.is_empty())
        .map(|d| ("encoder".to_string(), ENCODER_SEED, d));
    let planners = trained
        .iter()
        .map(|((agent, s), dir, _)| (agent.clone(), *s as u64, dir.clone()));
    for (agent, seed, dir) in planners.chain(encoder) {
        let path = dir.join(curves::HISTORY_FILE);
        if !path.exists() {
            bars.log(format!(
                "curves: {agent} seed {seed}: no {} in {} (left out)",
                curves::HISTORY_FILE,
                dir.display()
            ));
            continue;
        }
        runs.push(curves::History {
            agent,
            seed,
            points: curves::read_history(&path)?,
        });
    }
    Ok(runs)
}

/// What the planners train on: the BEV source itself (`state = "bev"`), or the features of
/// one encoder pre-trained on it, frozen and cached (`state = "features"`). The encoder is
/// a cached stage of its own, keyed by the data and its config.
fn training_source(
    preset: &Preset,
    bev: DatasetSource,
    held_out: Option<DatasetSource>,
    train_keys: &[(&str, &Vec<String>)],
    cache: &Cache,
    bars: &Bars,
) -> Result<TrainingSources> {
    if preset.training.state == StateInputKind::Bev {
        return Ok((
            Box::new(bev),
            held_out.map(|h| Box::new(h) as Box<dyn BatchSource>),
        ));
    }
    let cfg: PretrainConfig = agent_core::config_from_toml(&preset.training.pretrain)
        .context("preset [training.pretrain]")?;
    let dir = encoder_dir(preset, train_keys, cache)?.expect("state = features");
    let featuriser = if cache.hit(&dir) {
        bars.log(format!("encoder: reused {}", dir.display()));
        Featuriser::load(&dir).with_context(|| format!("loading {}", dir.display()))?
    } else {
        let bar = bars.stage("pre-train encoder".to_string(), cfg.steps as u64, "updates");
        let t0 = Instant::now();
        // The progress reports are the logged averages: kept as the learning curve.
        let mut history: Vec<(usize, curves::Metrics)> = Vec::new();
        let mut progress = |p: &agent_core::Progress| {
            bar.set_length(p.total as u64);
            bar.set_position(p.step as u64);
            history.push((p.step, p.metrics.clone()));
        };
        let (f, metrics) = agent_core::pretrain_featuriser_validated(
            &bev,
            held_out.as_ref().map(|h| h as &dyn BatchSource),
            &cfg,
            ENCODER_SEED,
            &mut progress,
        )
        .context("pre-training the shared encoder")?;
        cache::write_dir_atomic(&dir, |tmp| {
            f.save(tmp)?;
            std::fs::write(
                tmp.join("metrics.json"),
                serde_json::to_string_pretty(&metrics)?,
            )?;
            std::fs::write(
                tmp.join(curves::HISTORY_FILE),
                curves::history_jsonl(&history)?,
            )?;
            Ok(())
        })?;
        bar.finish_and_clear();
        bars.log(format!(
            "encoder: pre-trained in {:.1} s",
            t0.elapsed().as_secs_f64()
        ));
        f
    };
    let held_out = match held_out {
        Some(h) => Some(Box::new(encode_features(
            &h,
            featuriser.clone(),
            bars,
            " (held out)",
            "the held-out episodes",
        )?) as Box<dyn BatchSource>),
        None => None,
    };
    let cached = encode_features(&bev, featuriser, bars, "", "the dataset")?;
    Ok((Box::new(cached), held_out))
}

/// The training towns' source and its held-out episodes' (in the same state input).
type TrainingSources = (Box<dyn BatchSource>, Option<Box<dyn BatchSource>>);

/// `bev`'s states through the frozen `featuriser` (256 a pass), with a progress bar
/// "encode features{label}" and the line "features{label}: N states encoded in T s" after;
/// an error says it was encoding `what`.
pub(crate) fn encode_features(
    bev: &dyn agent_core::BatchSource,
    featuriser: Featuriser,
    bars: &Bars,
    label: &str,
    what: &str,
) -> Result<CachedFeatures> {
    let bar = bars.stage(format!("encode features{label}"), 1, "states");
    let t0 = Instant::now();
    let cached = CachedFeatures::build_with_progress(bev, featuriser, 256, &mut |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })
    .with_context(|| format!("encoding {what}"))?;
    bar.finish_and_clear();
    bars.log(format!(
        "features{label}: {} states encoded in {:.1} s",
        cached.len() + cached.episodes().len(),
        t0.elapsed().as_secs_f64()
    ));
    Ok(cached)
}

/// The planners' training source of `preset` (its training towns' data and, in the feature
/// mode, the shared encoder's features), collected, pre-trained or loaded from `cache` as a
/// leaderboard run would: what `perf seeds` trains on.
pub fn preset_training_source(
    preset: &Preset,
    cache: &Cache,
    progress: ProgressMode,
) -> Result<Box<dyn agent_core::BatchSource>> {
    let data = collect_data(preset, cache, None, progress)?;
    let train_keys = training_keys(&data);
    let bev = training_bev(preset, &data);
    let held_out = crate::roles::role_validation_bev(preset, &data, Role::Train);
    let bars = Bars::new(progress, 1);
    Ok(training_source(preset, bev, held_out, &train_keys, cache, &bars)?.0)
}

/// The sources of a run whose rows need `needs` (their union): the training source and,
/// where needed, the skills and transfer roles', encoded by the training source's frozen
/// encoder in the feature mode.
fn build_sources(
    preset: &Preset,
    data: &[TownData],
    train_keys: &[(&str, &Vec<String>)],
    cache: &Cache,
    bars: &Bars,
    needs: agent_core::DataNeeds,
) -> Result<crate::roles::Sources> {
    let held_out = crate::roles::role_validation_bev(preset, data, Role::Train);
    let (train, train_held_out) = training_source(
        preset,
        training_bev(preset, data),
        held_out,
        train_keys,
        cache,
        bars,
    )?;
    let featuriser = train.frozen_encoder().cloned();
    let role = |wanted: bool, role: Role, held: bool| -> Result<Option<Box<dyn BatchSource>>> {
        if !wanted {
            return Ok(None);
        }
        crate::roles::Sources::role_source(preset, data, role, held, featuriser.as_ref(), bars)
    };
    Ok(crate::roles::Sources {
        skills: role(needs.skills, Role::Skills, false)?,
        transfer: role(needs.transfer, Role::Transfer, false)?,
        validation: crate::roles::HeldOutSources {
            train: train_held_out,
            skills: role(needs.skills, Role::Skills, true)?,
            transfer: role(needs.transfer, Role::Transfer, true)?,
        },
        train,
    })
}

/// The shared-stage store of a run: stages keyed by the data of every role, the state input
/// and the BEV size.
fn stages_for(
    preset: &Preset,
    data: &[TownData],
    cache: &Cache,
    state_input: &serde_json::Value,
) -> crate::roles::CacheStages {
    crate::roles::CacheStages::new(
        cache,
        serde_json::json!({
            "data": data_keys(data), "state": state_input, "bev_size": preset.bev_size,
        }),
    )
}

/// Writes `skills.json` and `skills.png` into `out` ([`skill_analysis`]), from the cache when
/// the analysed runs are the cached ones; the skills role's features are built when the
/// training above did not build them.
#[allow(clippy::too_many_arguments)]
fn write_skill_analysis(
    preset: &Preset,
    data: &[TownData],
    train_keys: &[(&str, &Vec<String>)],
    cache: &Cache,
    out: &Path,
    trained: &[((String, usize), PathBuf, String)],
    sources: Option<&crate::roles::Sources>,
    stages: &crate::roles::CacheStages,
    agents: &[&str],
    bars: &Bars,
) -> Result<()> {
    let hsovp = skill_analysis::hsovp_row(agents).context("no HsO-VP row registered")?;
    let run_key = |agent: &str| -> Result<&str> {
        trained
            .iter()
            .find(|t| t.0 .0 == agent && t.0 .1 as u64 == skill_analysis::SEED)
            .map(|t| t.2.as_str())
            .with_context(|| format!("{agent} seed {} was not trained", skill_analysis::SEED))
    };
    let key = cache::key(
        "skills",
        &serde_json::json!({
            "opal": run_key("opal")?, "hsovp": run_key(hsovp)?,
            "windows": skill_analysis::SAMPLE_WINDOWS,
        }),
    );
    let dir = cache.path("analysis", &format!("skills-{key}"));
    if !cache.hit(&dir) {
        let t0 = Instant::now();
        bars.log("skill analysis: embedding, t-SNE and figure".to_string());
        let episodes = crate::roles::role_bev(preset, data, Role::Skills)
            .context("the preset has no towns with role = \"skills\"")?;
        let built;
        let skills: &dyn BatchSource = match sources.and_then(|s| s.skills.as_deref()) {
            Some(s) => s,
            None => {
                let needs = agent_core::DataNeeds {
                    skills: true,
                    transfer: false,
                };
                built = build_sources(preset, data, train_keys, cache, bars, needs)?;
                built
                    .skills
                    .as_deref()
                    .context("the skills role's source")?
            }
        };
        let inputs = skill_analysis::Inputs {
            skills,
            episodes: &episodes,
            stages,
            opal: preset.agent_table("opal"),
            hsovp: preset.agent_table(hsovp),
        };
        let (report, png) = skill_analysis::analyse(&inputs)?;
        cache::write_dir_atomic(&dir, |tmp| skill_analysis::write(tmp, &report, &png))?;
        bars.log(format!(
            "skill analysis: {} windows in {:.1} s",
            report.windows,
            t0.elapsed().as_secs_f64()
        ));
    }
    for file in ["skills.json", "skills.png"] {
        std::fs::copy(dir.join(file), out.join(file))
            .with_context(|| format!("copying {} into {}", file, out.display()))?;
    }
    Ok(())
}

/// Seed of the shared encoder's pre-training (one encoder per dataset, whatever the agent).
const ENCODER_SEED: u64 = 7;

/// Runs the pipeline; returns the rows written.
pub fn run(opts: &Options) -> Result<Vec<EpisodeRow>> {
    let t_start = Instant::now();
    let mut timings = crate::timings::Timings::start();
    // Taken before anything is written: the results folder may be tracked, and the rows
    // written into it would otherwise mark the revision they came from as dirty.
    let revision = git_revision();
    let preset = &opts.preset;
    let agents = selected_agents(opts.agents.as_deref())?;
    let jobs = job_list(preset, &agents);
    let mine = shard_jobs(&jobs, opts.shard);
    let mut killer = Killer {
        at: opts.kill_at,
        done: [0; 3],
    };
    // Training runs needed: (agent, training seed index).
    let mut trainings: Vec<(String, usize)> = Vec::new();
    for j in mine.iter().filter(|j| j.agent != EXPERT) {
        let s = if preset.training.seeds == 1 {
            0
        } else {
            j.seed
        };
        if !trainings.contains(&(j.agent.clone(), s)) {
            trainings.push((j.agent.clone(), s));
        }
    }
    let units = preset
        .data
        .towns
        .iter()
        .map(|t| collect::min_chunks(&preset.data, t))
        .sum::<usize>()
        + trainings.len()
        + mine.len();
    let bars = Bars::new(opts.progress, units as u64);
    bars.log(format!(
        "preset {}: {}; {} agent(s) registered{}, {} job(s){}",
        preset.name,
        preset.description,
        agents.len(),
        if agents.is_empty() {
            " (only the Expert row)".to_string()
        } else {
            format!(" ({})", agents.join(", "))
        },
        mine.len(),
        opts.shard
            .map(|s| format!(" of {} (shard {}/{})", jobs.len(), s.index, s.count))
            .unwrap_or_default()
    ));

    // 1. Data.
    let t_data = Instant::now();
    let data = collect_all(preset, &opts.cache, &mut killer, &bars)?;
    timings.stage("data", t_data);
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let labels: Vec<String> = data.iter().map(TownData::label).collect();
    let summary = collect::data_summary(
        labels
            .iter()
            .zip(&data)
            .map(|(l, d)| (l.as_str(), &d.dataset)),
    );
    cache::write_atomic(
        &opts.out.join("data.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    let train_keys = training_keys(&data);

    // 2. Training.
    let train_dir = opts.cache.root().join("train");
    cache::clean_partials(&train_dir);
    let roles = data_keys(&data);
    let state_input = state_input_json(preset)?;
    // Every run's key and folder first; the ones not cached are trained together below.
    let mut trained: Vec<((String, usize), PathBuf, String)> = Vec::new();
    let mut todo: Vec<usize> = Vec::new();
    for (agent, s) in &trainings {
        let (key, dir) = train_run_key(
            preset,
            &opts.cache,
            agent,
            *s,
            &train_keys,
            &roles,
            &state_input,
        )?;
        if opts.cache.hit(&dir) {
            bars.log(format!("train {agent} seed {s}: reused {}", dir.display()));
            bars.overall().inc(1);
        } else {
            todo.push(trained.len());
        }
        trained.push(((agent.clone(), *s), dir, key));
    }
    let stages = stages_for(preset, &data, &opts.cache, &state_input);
    let mut sources: Option<crate::roles::Sources> = None;
    if !todo.is_empty() {
        let mut needs = agent_core::DataNeeds::default();
        for &i in &todo {
            let n = crate::roles::agent_needs(preset, &trained[i].0 .0)?;
            needs.skills |= n.skills;
            needs.transfer |= n.transfer;
        }
        let t_sources = Instant::now();
        let built = sources.insert(build_sources(
            preset,
            &data,
            &train_keys,
            &opts.cache,
            &bars,
            needs,
        )?);
        timings.stage("encoder and features", t_sources);
        let mut runs: Vec<(&str, usize, &Path)> = todo
            .iter()
            .map(|&i| {
                let ((agent, s), dir, _) = &trained[i];
                (agent.as_str(), *s, dir.as_path())
            })
            .collect();
        // Longest first, by the times the last run into this folder measured (runs it did not
        // time first, in registry order), so no core idles at the end while one long run
        // finishes; every run's bits are its own whatever the order.
        let previous = crate::timings::previous_run_times(&opts.out.join("timings.json"));
        let took = |agent: &str, s: usize| {
            let name = format!("train {agent} seed {s}");
            previous
                .iter()
                .find(|(n, _)| *n == name)
                .map_or(f64::INFINITY, |r| r.1)
        };
        runs.sort_by(|a, b| took(b.0, b.1).total_cmp(&took(a.0, a.1)));
        let t0 = Instant::now();
        let times = train_together_with(preset, built, &stages, &runs, &bars)?;
        let sum: f64 = times.iter().sum();
        bars.log(format!(
            "trained {} run(s) together in {:.1} s (the runs' own times add up to {sum:.1} s)",
            runs.len(),
            t0.elapsed().as_secs_f64()
        ));
        timings.stage("training (together)", t0);
        for (&(agent, s, _), t) in runs.iter().zip(&times) {
            timings.run(&format!("train {agent} seed {s}"), *t);
        }
        for (stage, t) in stages.made() {
            timings.run(&format!("stage {stage} (inside its first run)"), t);
        }
        for _ in &runs {
            killer.finished(Stage::Train);
        }
    }
    let histories = training_histories(
        &trained,
        encoder_dir(preset, &train_keys, &opts.cache)?,
        &bars,
    )?;
    if opts.shard.is_none() && skill_analysis::wanted(&agents) {
        let t = Instant::now();
        write_skill_analysis(
            preset,
            &data,
            &train_keys,
            &opts.cache,
            &opts.out,
            &trained,
            sources.as_ref(),
            &stages,
            &agents,
            &bars,
        )
        .context("the skill analysis")?;
        timings.stage("skill analysis", t);
    }

    // 3. Evaluation.
    let eval_dir = opts.cache.root().join("eval");
    cache::clean_partials(&eval_dir);
    let towns = [
        sim::map::town::load_embedded(&preset.eval.train_town.town)?,
        sim::map::town::load_embedded(&preset.eval.test_town.town)?,
    ];
    let routes = [
        eval::town_routes(&towns[0], Some(preset.eval.train_town.routes))?,
        eval::town_routes(&towns[1], Some(preset.eval.test_town.routes))?,
    ];
    let graphs = [
        Arc::new(towns[0].graph.clone()),
        Arc::new(towns[1].graph.clone()),
    ];
    let threads = match preset.eval.threads {
        0 => rayon::current_num_threads(),
        n => n,
    };
    // Every job's config, checkpoint and cache file first; the cached ones are read here, the
    // others evaluated side by side below.
    struct EvalJob<'j> {
        job: &'j Job,
        cfg: EvalConfig,
        train_dir: Option<PathBuf>,
        path: PathBuf,
    }
    let mut specs = Vec::with_capacity(mine.len());
    for job in &mine {
        let cfg = eval_config(preset, &job.agent, job.table, job.seed)?;
        let (train_key, train_dir) = if job.agent == EXPERT {
            ("expert".to_string(), None)
        } else {
            let s = if preset.training.seeds == 1 {
                0
            } else {
                job.seed
            };
            let t = trained
                .iter()
                .find(|t| t.0 == (job.agent.clone(), s))
                .expect("trained above");
            (t.2.clone(), Some(t.1.clone()))
        };
        let key = cache::key(
            "eval",
            &serde_json::json!({
                "agent": job.agent, "train": train_key, "table": job.table,
                "town": eval_town(preset, job.table), "seed": job.seed, "bev_size": preset.bev_size,
                "expert_perception_m": preset.data.expert_perception_m,
                "max_speed": preset.max_speed,
            }),
        );
        let path = opts.cache.path(
            "eval",
            &format!("{}-{:?}-s{}-{key}.jsonl", job.agent, job.table, job.seed),
        );
        specs.push(EvalJob {
            job,
            cfg,
            train_dir,
            path,
        });
    }
    let mut job_rows: Vec<Option<Vec<EpisodeRow>>> = Vec::with_capacity(specs.len());
    for spec in &specs {
        job_rows.push(if opts.cache.hit(&spec.path) {
            bars.overall().inc(1);
            Some(eval::read_jsonl_file(&spec.path).context("a cached evaluation")?)
        } else {
            None
        });
    }
    let todo: Vec<usize> = (0..specs.len())
        .filter(|&i| job_rows[i].is_none())
        .collect();
    let shared_killer = std::sync::Mutex::new(&mut killer);
    let evaluate = |i: usize| -> Result<(Vec<EpisodeRow>, f64)> {
        let EvalJob {
            job,
            cfg,
            train_dir,
            path,
        } = &specs[todo[i]];
        let ti = job.table as usize;
        let t_job = Instant::now();
        let bar = bars.stage(
            format!("eval {} table {:?} seed {}", job.agent, job.table, job.seed),
            routes[ti].len() as u64,
            "episodes",
        );
        // The worker's own pool (see below) sets the episodes' threads.
        let pool_threads = Some(rayon::current_num_threads());
        let per_episode = |make: &eval::DynPolicyFactory<'_>| {
            eval::run_grid_with(
                graphs[ti].clone(),
                &routes[ti],
                cfg,
                pool_threads,
                &bar,
                make,
            )
        };
        let rows = match train_dir {
            None => {
                // The demonstrator of the data, noise off.
                let expert = sim::expert::ExpertConfig {
                    perception_range: preset.data.expert_perception_m,
                    ..sim::expert::ExpertConfig::default()
                };
                per_episode(&|| Ok(Box::new(sim::expert::Expert::new(expert))))?
            }
            Some(dir) => run_planner_grid(
                preset,
                &job.agent,
                dir,
                graphs[ti].clone(),
                &routes[ti],
                cfg,
                pool_threads,
                &bar,
            )?,
        };
        let mut buf = Vec::new();
        eval::write_jsonl(&rows, &mut buf)?;
        cache::write_atomic(path, &buf)?;
        bar.finish_and_clear();
        shared_killer
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .finished(Stage::Eval);
        bars.overall().inc(1);
        Ok((rows, t_job.elapsed().as_secs_f64()))
    };
    // Jobs side by side, one pool each (crate::workers): a lockstep job does not scale with
    // threads (1.68× on two), jobs do. Rows do not depend on the thread count.
    let t_eval = Instant::now();
    let (workers, per_worker) = crate::workers::split(threads, todo.len());
    let computed = crate::workers::run(todo.len(), workers, per_worker, &evaluate)?;
    if !todo.is_empty() {
        timings.stage("evaluation (together)", t_eval);
    }
    for (&i, (rows, secs)) in todo.iter().zip(computed) {
        let job = specs[i].job;
        timings.add(&format!("eval {} table {:?}", job.agent, job.table), secs);
        job_rows[i] = Some(rows);
    }
    let mut rows = Vec::new();
    for r in job_rows {
        rows.extend(r.expect("every job is cached or computed"));
    }
    bars.overall().finish_and_clear();
    sort_rows(&mut rows, &jobs, preset);
    let info = PartInfo {
        shard: opts.shard,
        jobs: jobs.clone(),
        routes: (routes[0].len(), routes[1].len()),
        preset: preset.to_toml(),
    };
    let stats_s = write_results(
        &opts.out,
        preset,
        &rows,
        &info,
        &revision,
        opts.shard.is_none(),
    )?;
    curves::write(&opts.out, &histories)?;
    crate::budgets::write(&opts.out, &histories)?;
    cache::write_atomic(
        &opts.out.join("timings.json"),
        timings.finish_json()?.as_bytes(),
    )?;
    if let Some(t) = stats_s {
        bars.log(format!(
            "statistics: {} bootstrap resamples per interval in {t:.2} s",
            stats::RESAMPLES
        ));
    }
    bars.log(format!(
        "wrote {} ({} rows) in {:.1} s; computed {} chunk(s), {} training run(s), {} evaluation job(s)",
        opts.out.display(),
        rows.len(),
        t_start.elapsed().as_secs_f64(),
        killer.done[0],
        killer.done[1],
        killer.done[2]
    ));
    Ok(rows)
}

/// The git revision of the working tree (`-dirty` when it has changes), or "unknown".
pub fn git_revision() -> String {
    git_revision_in(std::path::Path::new("."))
}

/// [`git_revision`] of the checkout that holds `dir`. Changes under the checkout's `results/`
/// do not make it dirty: the results are outputs, and the README's command redirects the run's
/// log into `results/<preset>/run.log` before the run starts.
pub fn git_revision_in(dir: &std::path::Path) -> String {
    let run = |args: &[&str]| {
        std::process::Command::new("git")
            .current_dir(dir)
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match run(&["rev-parse", "HEAD"]) {
        Some(rev) => {
            let dirty = run(&[
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                ":/",
                ":(top,exclude)results",
            ])
            .is_some_and(|s| !s.is_empty());
            format!("{rev}{}", if dirty { "-dirty" } else { "" })
        }
        None => "unknown".into(),
    }
}

/// Writes rows as CSV (fixed leading columns, then the rest in key order).
pub fn rows_csv(rows: &[EpisodeRow]) -> Result<String> {
    let lead = [
        "policy",
        "town",
        "route",
        "route_name",
        "weather",
        "seed",
        "episode_seed",
    ];
    let mut cols: Vec<String> = lead.iter().map(|s| s.to_string()).collect();
    let values: Vec<serde_json::Map<String, serde_json::Value>> = rows
        .iter()
        .map(|r| match serde_json::to_value(r) {
            Ok(serde_json::Value::Object(m)) => Ok(m),
            _ => anyhow::bail!("a row is not an object"),
        })
        .collect::<Result<_>>()?;
    if let Some(first) = values.first() {
        for k in first.keys() {
            if !cols.contains(k) {
                cols.push(k.clone());
            }
        }
    }
    let mut s = cols.join(",") + "\n";
    for v in &values {
        let cells: Vec<String> = cols
            .iter()
            .map(|c| match v.get(c) {
                Some(serde_json::Value::String(x)) => x.clone(),
                Some(x) => x.to_string(),
                None => String::new(),
            })
            .collect();
        s += &cells.join(",");
        s.push('\n');
    }
    Ok(s)
}

/// The policies of a job list, in its order (registry order, the Expert last).
fn job_policies(jobs: &[Job]) -> Vec<String> {
    let mut policies: Vec<String> = Vec::new();
    for j in jobs {
        if !policies.contains(&j.agent) {
            policies.push(j.agent.clone());
        }
    }
    policies
}

/// The statistics of a complete set of rows ([`crate::stats`]): Table I and Table II, every
/// policy of the job list, `resamples` bootstrap resamples per interval.
pub fn leaderboard_stats(
    preset: &Preset,
    rows: &[EpisodeRow],
    jobs: &[Job],
    resamples: usize,
) -> Stats {
    let tables = [
        stats::TableInput {
            title: "Table I".into(),
            town: preset.eval.train_town.town.clone(),
        },
        stats::TableInput {
            title: "Table II".into(),
            town: preset.eval.test_town.town.clone(),
        },
    ];
    let label = |id: &str| {
        tables::paper_row(id)
            .map(|r| r.1.to_string())
            .unwrap_or_else(|| id.to_string())
    };
    stats::compute(rows, &tables, &job_policies(jobs), &label, resamples)
}

/// The chart of `stats` (`stats.png`): per table, each planner's IQM and its interval.
pub fn stats_chart(stats: &Stats) -> Result<Vec<u8>> {
    let panels: Vec<charts::IntervalPanel> = stats
        .tables
        .iter()
        .map(|t| charts::IntervalPanel {
            title: format!("{} ({})", t.table, t.town),
            items: t
                .planners
                .iter()
                .map(|p| charts::Interval {
                    label: p.label.clone(),
                    point: p.iqm.point,
                    lo: p.iqm.lo,
                    hi: p.iqm.hi,
                })
                .collect(),
        })
        .collect();
    charts::intervals_png(
        &panels,
        (0.0, 102.0),
        "IQM driving score (%), 95 % stratified-bootstrap CI",
        (900, 360),
    )
}

/// The leaderboard markdown of a complete set of rows, with their statistics.
pub fn leaderboard_md(preset: &Preset, rows: &[EpisodeRow], jobs: &[Job], stats: &Stats) -> String {
    let policies = job_policies(jobs);
    let t1 = &preset.eval.train_town;
    let t2 = &preset.eval.test_town;
    let spec = |title: &str, t: &EvalTown, paper_table: usize, what: &str| TableSpec {
        title: title.into(),
        subtitle: format!(
            "{what}: `{}`, {} weathers, {} route(s){} × {} seed(s) (paper: CARLA {})",
            t.town,
            t.weathers,
            t.routes,
            t.max_steps
                .map(|m| format!(" capped at {m} steps"))
                .unwrap_or_default(),
            preset.eval.seeds,
            if paper_table == 0 { "Town03" } else { "Town05" }
        ),
        town: t.town.clone(),
        paper_table,
    };
    let spread = if preset.training.seeds > 1 {
        format!(
            "mean ± std over {} seeds, each a training run evaluated with its own evaluation seed, \
             so the ± covers training and evaluation",
            preset.training.seeds
        )
    } else {
        "mean ± std over evaluation seeds of one training run per planner, so the ± covers \
         evaluation only"
            .to_string()
    };
    let mut s = format!(
        "# Leaderboard: preset `{}`\n\n{}. BEV {} px. Metrics in % except the normalised reward; {spread}; \
         \"(paper)\" columns are HsO-VP's Tables I and II.\n\n",
        preset.name, preset.description, preset.bev_size
    );
    s += &tables::markdown_table(
        &spec("Table I", t1, 0, "training town, training weathers"),
        rows,
        &policies,
    );
    s.push('\n');
    s += &tables::markdown_table(
        &spec("Table II", t2, 1, "unseen town, unseen weathers"),
        rows,
        &policies,
    );
    s.push('\n');
    s += &stats::markdown(stats, Some("stats.png"));
    s.push('\n');
    s += tables::NOTE;
    s
}

/// Trains `runs` (agent, training seed, checkpoint folder) on `src`, several at once: the
/// planners' networks are small and their updates bound by per-operation overhead, so on a
/// CPU one run per core does more work per second than one run spread over all cores (BC:
/// 756 updates/s on one thread against 595 on two). Each of `rayon::current_num_threads()`
/// workers ([`crate::workers`]) owns a one-thread rayon pool and takes the next run from the list, so a run's
/// matmuls never split across cores: nested in one shared pool the runs wait on each other's
/// work (measured: BC beside CQL made 120 updates/s, a quarter of its rate alone). The bits of
/// each run do not depend on that (the training is thread-count independent, see
/// `agent_core::numerics`), which `tests/suite/seeds.rs` checks against a run alone.
/// Returns each run's wall time [s], in order; every checkpoint is written atomically as soon
/// as its run ends, so a killed batch keeps the runs that finished.
pub fn train_together(
    preset: &Preset,
    src: &dyn agent_core::BatchSource,
    runs: &[(&str, usize, &Path)],
    bars: &Bars,
) -> Result<Vec<f64>> {
    let stages = crate::roles::NoStages;
    let data = |agent: &str, needs: agent_core::DataNeeds| {
        anyhow::ensure!(
            needs == agent_core::DataNeeds::default(),
            "agent '{agent}' reads more than the training towns' data: train it with the leaderboard run"
        );
        Ok(agent_core::TrainingData {
            main: src,
            train: src,
            skills: None,
            stages: &stages,
            validation: agent_core::HeldOut::default(),
        })
    };
    train_runs(preset, runs, bars, &data)
}

/// What a training worker asks for: the data of `agent`, which needs `needs`.
pub type DataFor<'a> =
    dyn Fn(&str, agent_core::DataNeeds) -> Result<agent_core::TrainingData<'a>> + Sync + 'a;

/// [`train_together`] with every data role and the shared stages of `sources` and `stages`.
pub fn train_together_with(
    preset: &Preset,
    sources: &crate::roles::Sources,
    stages: &dyn agent_core::StageStore,
    runs: &[(&str, usize, &Path)],
    bars: &Bars,
) -> Result<Vec<f64>> {
    train_runs(preset, runs, bars, &|agent, needs| {
        sources.training_data(agent, needs, stages)
    })
}

/// The workers of [`train_together`] (see there), each run's data from `data`.
fn train_runs(
    preset: &Preset,
    runs: &[(&str, usize, &Path)],
    bars: &Bars,
    data: &DataFor<'_>,
) -> Result<Vec<f64>> {
    // One single-thread worker per core, whatever the number of runs: a run's matmuls never
    // split across cores (see [`train_together`]).
    crate::workers::run(runs.len(), rayon::current_num_threads(), 1, &|i| {
        let (agent, s, dir) = runs[i];
        train_one(preset, data, agent, s, dir, bars)
    })
}

/// One training run of [`train_together`]: trains, saves into `dir`, returns its wall time.
fn train_one(
    preset: &Preset,
    data: &DataFor<'_>,
    agent: &str,
    s: usize,
    dir: &Path,
    bars: &Bars,
) -> Result<f64> {
    let (_, factory) = AGENTS
        .iter()
        .find(|(n, _)| *n == agent)
        .with_context(|| format!("agent '{agent}' is not registered"))?;
    let algo = factory(&preset.agent_table(agent))
        .with_context(|| format!("configuring agent '{agent}'"))?;
    let bar = bars.stage(format!("train {agent} seed {s}"), 1, "updates");
    let t0 = Instant::now();
    let mut progress = |p: &agent_core::Progress| {
        bar.set_length(p.total as u64);
        bar.set_position(p.step as u64);
        bar.set_message(format!("train {agent} seed {s} ({})", p.phase));
    };
    let td = data(agent, algo.needs())?;
    let out = algo
        .train_on(&td, s as u64, &mut progress)
        .with_context(|| format!("training agent '{agent}' (seed {s})"))?;
    save_trained(dir, &out)?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    bars.log(format!("train {agent} seed {s}: {secs:.1} s"));
    bars.overall().inc(1);
    Ok(secs)
}

/// Writes a trained policy, its final metrics and its history into `dir` (atomically).
fn save_trained(dir: &Path, out: &agent_core::Trained) -> Result<()> {
    cache::write_dir_atomic(dir, |tmp| {
        out.policy.save(tmp)?;
        std::fs::write(
            tmp.join("metrics.json"),
            serde_json::to_string_pretty(&out.metrics)?,
        )?;
        std::fs::write(
            tmp.join(curves::HISTORY_FILE),
            curves::history_jsonl(&out.history)?,
        )?;
        Ok(())
    })
}

/// Writes the rows, CSV, config, revision and job list to `out`, and with `tables` the
/// statistics and `leaderboard.md`; returns the seconds the statistics took, if made.
fn write_results(
    out: &Path,
    preset: &Preset,
    rows: &[EpisodeRow],
    info: &PartInfo,
    revision: &str,
    tables: bool,
) -> Result<Option<f64>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut buf = Vec::new();
    eval::write_jsonl(rows, &mut buf)?;
    cache::write_atomic(&out.join("runs.jsonl"), &buf)?;
    cache::write_atomic(&out.join("runs.csv"), rows_csv(rows)?.as_bytes())?;
    cache::write_atomic(&out.join("config.toml"), preset.to_toml().as_bytes())?;
    cache::write_atomic(
        &out.join("revision.txt"),
        format!("{revision}\n").as_bytes(),
    )?;
    cache::write_atomic(
        &out.join("part.json"),
        serde_json::to_string_pretty(info)?.as_bytes(),
    )?;
    if tables {
        let t0 = Instant::now();
        let stats = leaderboard_stats(preset, rows, &info.jobs, stats::RESAMPLES);
        let seconds = t0.elapsed().as_secs_f64();
        cache::write_atomic(
            &out.join("stats.json"),
            (serde_json::to_string_pretty(&stats)? + "\n").as_bytes(),
        )?;
        cache::write_atomic(&out.join("stats.png"), &stats_chart(&stats)?)?;
        cache::write_atomic(
            &out.join("leaderboard.md"),
            leaderboard_md(preset, rows, &info.jobs, &stats).as_bytes(),
        )?;
        return Ok(Some(seconds));
    }
    Ok(None)
}

/// `merge DIR...`: joins the rows of shard folders, checks them against the job list (an error
/// on a duplicate or a missing row), and writes the full results to `out`.
pub fn merge(parts: &[PathBuf], out: &Path) -> Result<Vec<EpisodeRow>> {
    let revision = git_revision();
    let (merged, preset, rows) = read_parts(parts)?;
    write_results(out, &preset, &rows, &merged, &revision, true)?;
    // The parts' learning curves, one copy of each agent × seed (a run trained by two shards
    // is the same run).
    let mut runs = Vec::new();
    for dir in parts {
        runs.extend(curves::read_dir(dir).context("merge: learning curves")?);
    }
    curves::write(out, &runs)?;
    crate::budgets::write(out, &runs)?;
    Ok(rows)
}

/// What [`merge`] reads: the parts' job list and preset (checked to agree) and their rows,
/// checked against the job list (no row twice, none missing, none unexpected) and sorted.
/// Everything in a part folder is outside input: errors name the file, and the job list
/// and route counts must be those of the part's preset, so a damaged `part.json` cannot make
/// the expected-row list as long as it likes.
pub fn read_parts(parts: &[PathBuf]) -> Result<(PartInfo, Preset, Vec<EpisodeRow>)> {
    anyhow::ensure!(!parts.is_empty(), "merge: give at least one folder");
    let mut info: Option<PartInfo> = None;
    let mut rows: Vec<EpisodeRow> = Vec::new();
    // The part folder each row came from, for errors.
    let mut origins: Vec<&PathBuf> = Vec::new();
    for dir in parts {
        let p: PartInfo = serde_json::from_str(
            &std::fs::read_to_string(dir.join("part.json")).with_context(|| {
                format!(
                    "merge: reading {}/part.json (is {} a benchmark output folder?)",
                    dir.display(),
                    dir.display()
                )
            })?,
        )
        .with_context(|| format!("merge: {}/part.json", dir.display()))?;
        if let Some(first) = &info {
            anyhow::ensure!(
                first.jobs == p.jobs && first.preset == p.preset && first.routes == p.routes,
                "merge: {} was made by another preset or agent list than {}",
                dir.display(),
                parts[0].display()
            );
        }
        let part_rows = eval::read_jsonl_file(&dir.join("runs.jsonl")).context("merge")?;
        origins.extend(std::iter::repeat_n(dir, part_rows.len()));
        rows.extend(part_rows);
        info.get_or_insert(p);
    }
    let info = info.expect("at least one part");
    let part_json = format!("{}/part.json", parts[0].display());
    let preset = Preset::parse(&info.preset, &format!("the preset in {part_json}"))?;
    // The job list must be the preset's for the agents it names, in order.
    let mut agents: Vec<&str> = Vec::new();
    for j in &info.jobs {
        if j.agent != EXPERT && !agents.contains(&j.agent.as_str()) {
            agents.push(&j.agent);
        }
    }
    anyhow::ensure!(
        info.jobs == job_list(&preset, &agents),
        "merge: {part_json}: jobs: not the job list of its preset for agents {agents:?}"
    );
    let want = (preset.eval.train_town.routes, preset.eval.test_town.routes);
    anyhow::ensure!(
        info.routes == want,
        "merge: {part_json}: routes: {:?}, but its preset evaluates {want:?} routes per table",
        info.routes
    );
    // Expected rows: every job × route.
    let mut expected: Vec<(String, String, u64, usize)> = Vec::new();
    for j in &info.jobs {
        let t = eval_town(&preset, j.table);
        let n = if j.table == Table::I {
            info.routes.0
        } else {
            info.routes.1
        };
        for r in 0..n {
            expected.push((
                j.agent.clone(),
                t.town.clone(),
                sim::rng::EVAL_SEED_BASE + j.seed as u64,
                r,
            ));
        }
    }
    let expected_set: std::collections::HashSet<_> = expected.iter().cloned().collect();
    let mut seen: std::collections::HashSet<(String, String, u64, usize)> =
        std::collections::HashSet::new();
    for (r, dir) in rows.iter().zip(&origins) {
        let k = (r.policy.clone(), r.town.clone(), r.seed, r.route);
        anyhow::ensure!(
            expected_set.contains(&k),
            "merge: {}/runs.jsonl: unexpected row {k:?} (not in the job list)",
            dir.display()
        );
        anyhow::ensure!(
            !seen.contains(&k),
            "merge: {}/runs.jsonl: duplicate row {k:?} (a shard given twice?)",
            dir.display()
        );
        seen.insert(k);
    }
    let missing: Vec<_> = expected.iter().filter(|k| !seen.contains(k)).collect();
    anyhow::ensure!(
        missing.is_empty(),
        "merge: {} row(s) missing from {}, e.g. {:?} (a shard not given or not finished?)",
        missing.len(),
        parts
            .iter()
            .map(|d| format!("{}/runs.jsonl", d.display()))
            .collect::<Vec<_>>()
            .join(", "),
        missing[0]
    );
    sort_rows(&mut rows, &info.jobs, &preset);
    let merged = PartInfo {
        shard: None,
        ..info
    };
    Ok((merged, preset, rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agent_selection_keeps_registry_order_and_names_unknown_agents() {
        let all: Vec<&str> = AGENTS.iter().map(|(n, _)| *n).collect();
        assert_eq!(selected_agents(None).unwrap(), all);
        let picked = selected_agents(Some(&["iql".to_string(), "bc".to_string()])).unwrap();
        assert_eq!(picked, vec!["bc", "iql"]);
        let err = selected_agents(Some(&["nope".to_string()])).unwrap_err();
        assert!(err.to_string().contains("'nope'"), "{err}");
        assert!(err.to_string().contains("bc"), "{err}");
    }
}
