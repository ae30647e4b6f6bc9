//! `perf train`: training throughput of the learning stack, for a preset (`--preset`, default
//! `default`).
//!
//! **`pretrain`**: the preset's own encoder pre-training step ([`agent_core::pretrain_step_profile`]:
//! the preset's encoder widths, measurement inputs, three heads and hazard targets, on batches
//! drawn and rendered from the preset's training data, collected or loaded from the cache
//! first), stage by stage: the two half-batches side by side (wall clock) and their sample
//! (render), targets, forward and backward summed over both (CPU time), the gradient sum, Adam.
//! It is the code of the real step cut into its stages, over `--pretrain-steps` timed steps (300: a 40-step window
//! read 25 % slower than 300). The leaderboard's pre-training is this step `steps` times.
//!
//! **`encoder_micro`**: the encoder's default shape (widths 32-64-64-64, one linear head) on
//! ready-made random rasters ([`agent_core::encoder_train_throughput`]): the kernel figure,
//! without data, targets or heads.
//!
//! **`updates_per_sec`**, per agent: the agent's own `update` with the preset's config of it
//! (`[agents.<name>]` with `[training.common]` merged: networks, losses, every optimiser and
//! target update) on batches of cached features of the preset encoder's width, batch sampling
//! included. `mlp_head_on_features` (a 256 → 256 → 256 → 2 tanh MLP with MSE + Adam) stays as
//! the cost floor of one actor update.
//!
//! `gru_step_ms` times one training step of a GRU layer (sequence 10, batch `--batch`,
//! 256 → 256; forward, MSE backward, Adam) with the fused recurrence (`agent_core::gru`), and
//! `gru_step_ms_composed` the same step with the recurrence written in candle's ops, so the
//! gain of the fused op stays visible.

use std::collections::BTreeMap;
use std::time::Instant;

use agent_core::candle_core::{Device, Module};
use agent_core::candle_nn::VarMap;
use agent_core::{
    agent_rng, encoder_train_throughput, rng, Activation, Adam, AdamConfig, EncoderConfig, Gru,
    Mlp, ParamBuilder, Throughput,
};
use anyhow::{Context, Result};
use serde::Serialize;

/// Arguments of `perf train` (the preset and cache folder are the global `--preset`,
/// `--preset-file` and `--cache-dir`).
#[derive(clap::Args, Debug, Clone)]
pub struct PerfTrainArgs {
    /// Batch size of the micro-benchmarks (the encoder micro-figure, the MLP floor, the GRU
    /// step); the planners and the pre-training use the preset's.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Timed steps of the preset's pre-training step (after 20 warm-up steps).
    #[arg(long, default_value_t = 300)]
    pub pretrain_steps: usize,
    /// Timed steps of the encoder micro-figure (after 5 warm-up steps).
    #[arg(long, default_value_t = 300)]
    pub steps: usize,
    /// Timed updates per planner (after 10 warm-up updates).
    #[arg(long, default_value_t = 200)]
    pub updates: usize,
    /// Seed of the random weights and inputs.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// What `perf train` reports.
#[derive(Serialize, Debug)]
pub struct PerfTrainReport {
    /// The preset measured.
    pub preset: String,
    /// The preset's pre-training step on its own data, stage by stage (None when the preset
    /// trains its planners end to end on rasters, `state = "bev"`).
    pub pretrain: Option<agent_core::PretrainProfile>,
    /// The pre-training config measured.
    pub pretrain_config: Option<agent_core::PretrainConfig>,
    /// The encoder micro-figure: the default shape on random rasters.
    pub encoder_micro: Throughput,
    /// The encoder config of the micro-figure.
    pub encoder_micro_config: EncoderConfig,
    /// Batch size of the micro-benchmarks.
    pub batch: usize,
    /// Threads candle's matmul uses (`RAYON_NUM_THREADS`, else the physical cores); the
    /// planners' updates run on one thread, as the leaderboard trains them.
    pub threads: usize,
    /// `CANDLE_NUM_THREADS` (candle's elementwise barrier pool).
    pub candle_num_threads: String,
    /// Width of the features the planners were timed on (the preset encoder's).
    pub feature_dim: usize,
    /// Updates per second, per agent with the preset's config, on one thread (plus the MLP
    /// floor).
    pub updates_per_sec: BTreeMap<String, f64>,
    /// One GRU training step (sequence [`GRU_SEQ`], batch `batch`, [`GRU_WIDTH`] →
    /// [`GRU_WIDTH`]; forward, MSE backward, Adam) with the fused recurrence [ms], on
    /// `threads` threads.
    pub gru_step_ms: f64,
    /// The same step with the recurrence in candle's composed ops [ms].
    pub gru_step_ms_composed: f64,
}

/// Sequence length of the GRU measurement.
pub const GRU_SEQ: usize = 10;
/// Input and hidden width of the GRU measurement.
pub const GRU_WIDTH: usize = 256;

/// Milliseconds per training step of one GRU layer on (batch, [`GRU_SEQ`], [`GRU_WIDTH`])
/// inputs against uniform targets (MSE of every hidden state, Adam), averaged over `steps`
/// timed steps after 5 warm-up steps; `fused = false` runs the composed candle ops.
pub fn gru_train_step_ms(batch: usize, steps: usize, seed: u64, fused: bool) -> Result<f64> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(seed), &dev);
    let gru = Gru::new(&pb, GRU_WIDTH, GRU_WIDTH)?;
    let mut adam = Adam::new(&vm, AdamConfig::default())?;
    let mut r = agent_rng(seed ^ 5);
    let x = rng::normal_tensor(&mut r, (batch, GRU_SEQ, GRU_WIDTH), &dev)?;
    let y = rng::uniform_tensor(&mut r, (batch, GRU_SEQ, GRU_WIDTH), -1.0, 1.0, &dev)?;
    let mut t0 = Instant::now();
    for i in 0..steps + 5 {
        if i == 5 {
            t0 = Instant::now();
        }
        let h = if fused {
            gru.seq(&x, None)?
        } else {
            gru.seq_composed(&x, None)?
        };
        let loss = agent_core::dist::mse(&h, &y)?;
        adam.backward_step(&loss, None)?;
    }
    Ok(t0.elapsed().as_secs_f64() * 1e3 / steps.max(1) as f64)
}

/// Updates per second of a 256 → 256 → 256 → 2 MLP on cached features (MSE, Adam).
pub fn mlp_head_updates_per_sec(batch: usize, steps: usize, seed: u64) -> Result<f64> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(seed), &dev);
    let mlp = Mlp::new(&pb, 256, &[256, 256], 2, Activation::Relu)?;
    let mut adam = Adam::new(&vm, AdamConfig::default())?;
    let mut r = agent_rng(seed ^ 2);
    let x = rng::normal_tensor(&mut r, (batch, 256), &dev)?;
    let y = rng::uniform_tensor(&mut r, (batch, 2), -1.0, 1.0, &dev)?;
    let mut t0 = Instant::now();
    for i in 0..steps + 10 {
        if i == 10 {
            t0 = Instant::now();
        }
        let loss = agent_core::dist::mse(&mlp.forward(&x)?.tanh()?, &y)?;
        adam.backward_step(&loss, None)?;
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64())
}

/// Updates per second of each flat agent, of OPAL's skill model and of IRIS's three parts,
/// each with `preset`'s config of it, on a synthetic feature set of width `dim`, on one
/// thread (the leaderboard trains every run on a one-thread pool, `benchmark::workers`).
pub fn agent_updates_per_sec(
    preset: &crate::preset::Preset,
    dim: usize,
    steps: usize,
    seed: u64,
) -> Result<BTreeMap<String, f64>> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| agent_updates_on_this_thread(preset, dim, steps, seed))
}

fn agent_updates_on_this_thread(
    preset: &crate::preset::Preset,
    dim: usize,
    steps: usize,
    seed: u64,
) -> Result<BTreeMap<String, f64>> {
    use agent_core::config_from_toml;
    let data = agent_core::testing::features_task(dim).dataset(seed, 8, 500);
    let table = |name: &str| preset.agent_table(name);
    let mut out: BTreeMap<String, f64> = BTreeMap::new();
    let mut time = |name: &str, batch: usize, learner: &mut dyn agent_core::Learner| {
        let mut r = agent_rng(seed ^ 3);
        let ups = agent_core::updates_per_sec(learner, &data, &mut r, batch, 10, steps)?;
        out.insert(name.to_string(), ups);
        anyhow::Ok(())
    };
    let bc: agent_bc::BcConfig = config_from_toml(&table("bc"))?;
    time(
        "bc",
        bc.batch,
        &mut agent_bc::BcLearner::new(&bc, &data, seed)?,
    )?;
    let marwil: agent_marwil::MarwilConfig = config_from_toml(&table("marwil"))?;
    let mut learner = agent_marwil::MarwilLearner::new(&marwil, &data, seed)?;
    time("marwil", marwil.batch, &mut learner)?;
    let cql: agent_cql::CqlConfig = config_from_toml(&table("cql"))?;
    time(
        "cql",
        cql.batch,
        &mut agent_cql::CqlLearner::new(&cql, &data, seed)?,
    )?;
    let iql: agent_iql::IqlConfig = config_from_toml(&table("iql"))?;
    time(
        "iql",
        iql.batch,
        &mut agent_iql::IqlLearner::new(&iql, &data, seed)?,
    )?;
    let iris: agent_iris::IrisConfig = config_from_toml(&table("iris"))?;
    let mut learner = agent_iris::ValueLearner::new(&iris, &data, seed)?;
    time("iris_value", iris.batch, &mut learner)?;
    // The skill models and IRIS's two recurrent parts on windows of their c.
    let mut windows =
        |name: &str, batch: usize, c: usize, learner: &mut dyn agent_core::WindowLearner| {
            let ups = agent_core::skills::window_updates_per_sec(
                learner,
                &data,
                &mut agent_rng(seed ^ 3),
                batch,
                c,
                5,
                steps / 4,
            )?;
            out.insert(name.to_string(), ups);
            anyhow::Ok(())
        };
    let opal: agent_opal::OpalConfig = config_from_toml(&table("opal"))?;
    let mut learner = agent_opal::SkillLearner::new(&opal, &data, seed)?;
    windows("opal_skills", opal.batch, opal.skill_len, &mut learner)?;
    let hsovp: agent_hsovp::HsoVpConfig = config_from_toml(&table("hsovp"))?;
    let mut learner = agent_hsovp::SkillLearner::new(&hsovp.skill, &data, seed)?;
    windows(
        "hsovp_skills",
        hsovp.skill.batch,
        hsovp.skill.skill_len,
        &mut learner,
    )?;
    let mut learner = agent_iris::ActorLearner::new(&iris, &data, seed)?;
    windows("iris_actor", iris.batch, iris.skill_len, &mut learner)?;
    let mut learner = agent_iris::GoalLearner::new(&iris, &data, seed)?;
    windows("iris_goals", iris.batch, iris.skill_len, &mut learner)?;
    Ok(out)
}

/// Runs the measurements for `preset`, its data collected or loaded from `cache`.
pub fn perf_train(
    args: &PerfTrainArgs,
    preset: &crate::preset::Preset,
    cache: &crate::cache::Cache,
    progress: crate::progress::ProgressMode,
) -> Result<PerfTrainReport> {
    // The micro-figure first, in a fresh process, as the command measured it before.
    let micro_config = EncoderConfig {
        size: preset.bev_size,
        ..Default::default()
    };
    let encoder_micro =
        encoder_train_throughput(&micro_config, args.batch, 5, args.steps, args.seed)?;
    let pretrain_config: Option<agent_core::PretrainConfig> = match preset.training.state {
        crate::preset::StateInputKind::Features => Some(
            agent_core::config_from_toml(&preset.training.pretrain)
                .context("preset [training.pretrain]")?,
        ),
        crate::preset::StateInputKind::Bev => None,
    };
    let pretrain = match &pretrain_config {
        Some(cfg) => {
            let data = crate::leaderboard::collect_data(preset, cache, None, progress)?;
            let source = crate::roles::role_bev(preset, &data, crate::preset::Role::Train)
                .ok_or_else(|| anyhow::anyhow!("preset '{}' has no training town", preset.name))?;
            Some(agent_core::pretrain_step_profile(
                &source,
                cfg,
                args.seed,
                20,
                args.pretrain_steps,
            )?)
        }
        None => None,
    };
    let feature_dim = pretrain_config
        .as_ref()
        .map_or(EncoderConfig::default().feature, |c| c.encoder.feature);
    let mut updates_per_sec = agent_updates_per_sec(preset, feature_dim, args.updates, args.seed)?;
    updates_per_sec.insert(
        "mlp_head_on_features".to_string(),
        mlp_head_updates_per_sec(args.batch, 300, args.seed)?,
    );
    let gru_step_ms = gru_train_step_ms(args.batch, 40, args.seed, true)?;
    let gru_step_ms_composed = gru_train_step_ms(args.batch, 20, args.seed, false)?;
    Ok(PerfTrainReport {
        preset: preset.name.clone(),
        pretrain,
        pretrain_config,
        encoder_micro,
        encoder_micro_config: micro_config,
        batch: args.batch,
        threads: agent_core::candle_core::utils::get_num_threads(),
        candle_num_threads: std::env::var("CANDLE_NUM_THREADS").unwrap_or_default(),
        feature_dim,
        updates_per_sec,
        gru_step_ms,
        gru_step_ms_composed,
    })
}

/// Runs `perf train` and prints the report (JSON with `json`). Sets `CANDLE_NUM_THREADS=1`
/// unless given (see `agent_core::rng::configure_cpu_threads`).
pub fn run(
    args: &PerfTrainArgs,
    preset: &crate::preset::Preset,
    cache: &crate::cache::Cache,
    progress: crate::progress::ProgressMode,
) -> Result<()> {
    rng::configure_cpu_threads();
    let r = perf_train(args, preset, cache, progress)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!("preset {}, {} threads", r.preset, r.threads);
    match &r.pretrain {
        Some(p) => println!(
            "pre-training step (the preset's encoder, heads and data): {:.1} ms at batch {} ({:.0} images/s): \
             indices {:.1}, the two half-batches side by side {:.1} (CPU time summed over them: sample {:.1}, targets {:.1}, \
             forward {:.1}, backward {:.1}), gradient sum {:.1}, adam {:.1}; {} parameters, {} steps timed",
            p.step_ms, p.batch, p.images_per_sec, p.indices_ms, p.halves_ms, p.sample_ms, p.targets_ms, p.forward_ms,
            p.backward_ms, p.grad_sum_ms, p.adam_ms, p.parameters, p.steps
        ),
        None => println!("pre-training: none (the preset trains its planners end to end on rasters)"),
    }
    let e = &r.encoder_micro;
    println!(
        "encoder micro-figure (default shape, random rasters, one linear head): {:.0} images/s at batch {} \
         ({:.1} ms a step: convert {:.1}, forward {:.1}, backward {:.1}, adam {:.1}; {} parameters)",
        e.images_per_sec, r.batch, e.step_ms, e.convert_ms, e.forward_ms, e.backward_ms, e.adam_ms, e.parameters
    );
    println!(
        "planner updates on one thread, {}-d features, the preset's configs:",
        r.feature_dim
    );
    for (k, v) in &r.updates_per_sec {
        println!("  {k}: {v:.0} updates/s");
    }
    println!(
        "gru step (seq {GRU_SEQ}, batch {}, {GRU_WIDTH} → {GRU_WIDTH}, forward + backward + Adam, {} threads): fused {:.1} ms, composed {:.1} ms",
        r.batch, r.threads, r.gru_step_ms, r.gru_step_ms_composed
    );
    Ok(())
}

/// `perf seeds`: what training seeds together saves.
#[derive(clap::Args, Debug)]
pub struct PerfSeedsArgs {
    /// The registered agent to train.
    #[arg(long, default_value = "bc")]
    pub agent: String,
    /// Training seeds (0, 1, ...).
    #[arg(long, default_value_t = 3)]
    pub seeds: usize,
    /// Updates per run (default: the preset's).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Seeds one after another against seeds together, on the preset's own training source.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SeedsReport {
    /// The agent.
    pub agent: String,
    /// Runs timed.
    pub seeds: usize,
    /// Updates per run.
    pub steps: usize,
    /// rayon threads.
    pub threads: usize,
    /// Wall time of the seeds one after another, each with every thread [s].
    pub one_after_another_s: f64,
    /// Wall time of the seeds trained together, one per thread [s].
    pub together_s: f64,
    /// Whether every run's weights were bit-identical both ways.
    pub identical: bool,
}

/// Runs `perf seeds` for `preset` with its data and encoder from `cache`.
pub fn seeds(
    preset: &crate::preset::Preset,
    cache: &crate::cache::Cache,
    progress: crate::progress::ProgressMode,
    args: &PerfSeedsArgs,
) -> anyhow::Result<SeedsReport> {
    use anyhow::Context;
    anyhow::ensure!(args.seeds >= 1, "--seeds must be at least 1");
    let mut preset = preset.clone();
    let agent = args.agent.as_str();
    crate::leaderboard::selected_agents(Some(std::slice::from_ref(&args.agent)))?;
    if let Some(n) = args.steps {
        anyhow::ensure!(n >= 1, "--steps must be at least 1");
        preset
            .agents
            .entry(agent.to_string())
            .or_default()
            .insert("steps".into(), toml::Value::Integer(n as i64));
    }
    let steps = preset
        .agent_table(agent)
        .get("steps")
        .and_then(|v| v.as_integer())
        .unwrap_or(0) as usize;
    let src = crate::leaderboard::preset_training_source(&preset, cache, progress)?;
    let root = std::env::temp_dir().join(format!("perf-seeds-{}", std::process::id()));
    let dirs = |tag: &str| -> Vec<std::path::PathBuf> {
        (0..args.seeds)
            .map(|s| root.join(format!("{tag}-{s}")))
            .collect()
    };
    let (alone, together) = (dirs("alone"), dirs("together"));
    let bars = crate::progress::Bars::new(progress, 1);
    let t0 = Instant::now();
    for (s, d) in alone.iter().enumerate() {
        crate::leaderboard::train_together(
            &preset,
            src.as_ref(),
            &[(agent, s, d.as_path())],
            &bars,
        )?;
    }
    let one_after_another_s = t0.elapsed().as_secs_f64();
    let runs: Vec<(&str, usize, &std::path::Path)> = together
        .iter()
        .enumerate()
        .map(|(s, d)| (agent, s, d.as_path()))
        .collect();
    let t1 = Instant::now();
    crate::leaderboard::train_together(&preset, src.as_ref(), &runs, &bars)?;
    let together_s = t1.elapsed().as_secs_f64();
    let weights = |d: &std::path::Path| -> anyhow::Result<Vec<Vec<u8>>> {
        let mut files: Vec<_> = std::fs::read_dir(d)
            .with_context(|| format!("reading {}", d.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
            .collect();
        files.sort();
        files
            .iter()
            .map(|p| std::fs::read(p).with_context(|| format!("reading {}", p.display())))
            .collect()
    };
    let mut identical = true;
    for (a, b) in alone.iter().zip(&together) {
        identical &= weights(a)? == weights(b)?;
    }
    let _ = std::fs::remove_dir_all(&root);
    Ok(SeedsReport {
        agent: agent.to_string(),
        seeds: args.seeds,
        steps,
        threads: rayon::current_num_threads(),
        one_after_another_s,
        together_s,
        identical,
    })
}

/// `perf seed-axis`: the two ways of training seeds together, on the planners' actor shape.
#[derive(clap::Args, Debug)]
pub struct PerfSeedAxisArgs {
    /// Seeds trained together.
    #[arg(long, default_value_t = 3)]
    pub seeds: usize,
    /// Batch size.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Timed updates per variant (after 10 warm-up updates).
    #[arg(long, default_value_t = 300)]
    pub steps: usize,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Seed-updates per second (one seed's network updated once = one) of a 256 → 256 → 256 → 2
/// tanh MLP with MSE and Adam, the planners' actor shape, three ways.
#[derive(Clone, Debug, Serialize)]
pub struct SeedAxisReport {
    /// Seeds.
    pub seeds: usize,
    /// Batch size.
    pub batch: usize,
    /// rayon threads.
    pub threads: usize,
    /// One network per seed, updated one after another (every thread for each).
    pub separate_one_after_another: f64,
    /// One network per seed, the seeds on rayon's threads at once (one per core).
    pub separate_together: f64,
    /// One network with a seed axis: every layer one batched matmul over all seeds (as
    /// `vmap` over seeds), one optimiser step for all.
    pub seed_axis: f64,
}

/// The per-seed MLP of `perf seed-axis` and its optimiser.
struct SeedNet {
    mlp: Mlp,
    adam: Adam,
    x: agent_core::candle_core::Tensor,
    y: agent_core::candle_core::Tensor,
}

impl SeedNet {
    fn new(batch: usize, seed: u64) -> Result<Self> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let pb = ParamBuilder::new(&vm, agent_rng(seed), &dev);
        let mlp = Mlp::new(&pb, 256, &[256, 256], 2, Activation::Relu)?;
        let adam = Adam::new(&vm, AdamConfig::default())?;
        let mut r = agent_rng(seed ^ 2);
        let x = rng::normal_tensor(&mut r, (batch, 256), &dev)?;
        let y = rng::uniform_tensor(&mut r, (batch, 2), -1.0, 1.0, &dev)?;
        Ok(Self { mlp, adam, x, y })
    }
    fn update(&mut self) -> Result<()> {
        let loss = agent_core::dist::mse(&self.mlp.forward(&self.x)?.tanh()?, &self.y)?;
        self.adam.backward_step(&loss, None)?;
        Ok(())
    }
}

/// Runs `perf seed-axis`.
pub fn seed_axis(args: &PerfSeedAxisArgs) -> Result<SeedAxisReport> {
    use agent_core::candle_core::{Tensor, Var};
    use agent_core::candle_nn::Optimizer;
    use rayon::prelude::*;
    anyhow::ensure!(args.seeds >= 1, "--seeds must be at least 1");
    let (s, b, steps) = (args.seeds, args.batch, args.steps);
    let rate = |run: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
        for _ in 0..10 {
            run()?;
        }
        let t0 = Instant::now();
        for _ in 0..steps {
            run()?;
        }
        Ok((steps * s) as f64 / t0.elapsed().as_secs_f64())
    };
    let mut nets = (0..s)
        .map(|k| SeedNet::new(b, k as u64 + 1))
        .collect::<Result<Vec<_>>>()?;
    let separate_one_after_another = rate(&mut || nets.iter_mut().try_for_each(SeedNet::update))?;
    let separate_together = rate(&mut || nets.par_iter_mut().try_for_each(SeedNet::update))?;

    // The seed axis: weights (S, in, out), inputs (S, B, in).
    let dev = Device::Cpu;
    let mut r = agent_rng(0x5eed);
    let widths = [256usize, 256, 256, 2];
    let mut vars = Vec::new();
    for w in widths.windows(2) {
        let scale = (1.0 / w[0] as f64).sqrt();
        let weight = (rng::normal_tensor(&mut r, (s, w[0], w[1]), &dev)? * scale)?;
        vars.push(Var::from_tensor(&weight)?);
        vars.push(Var::from_tensor(&Tensor::zeros(
            (s, 1, w[1]),
            agent_core::candle_core::DType::F32,
            &dev,
        )?)?);
    }
    let x = rng::normal_tensor(&mut r, (s, b, 256), &dev)?;
    let y = rng::uniform_tensor(&mut r, (s, b, 2), -1.0, 1.0, &dev)?;
    let mut opt = agent_core::candle_nn::AdamW::new(
        vars.clone(),
        agent_core::candle_nn::ParamsAdamW {
            lr: 1e-4,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let seed_axis = rate(&mut || {
        let mut h = x.clone();
        for (i, pair) in vars.chunks(2).enumerate() {
            h = h
                .matmul(pair[0].as_tensor())?
                .broadcast_add(pair[1].as_tensor())?;
            if i + 1 < vars.len() / 2 {
                h = h.relu()?;
            }
        }
        // Each seed's mean squared error, summed over seeds: the seeds' gradients stay apart.
        let loss = ((h.tanh()? - &y)?.sqr()?.mean_all()? * s as f64)?;
        opt.backward_step(&loss)?;
        Ok(())
    })?;
    Ok(SeedAxisReport {
        seeds: s,
        batch: b,
        threads: rayon::current_num_threads(),
        separate_one_after_another,
        separate_together,
        seed_axis,
    })
}
