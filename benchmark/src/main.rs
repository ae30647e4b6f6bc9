//! `benchmark`: the command line of the driving simulator and leaderboard.

use std::path::PathBuf;

use anyhow::{Context, Result};
use benchmark::cache::Cache;
use benchmark::leaderboard::{self, KillAt, Shard};
use benchmark::preset::Preset;
use benchmark::progress::{Bars, ProgressMode};
use benchmark::{eval, export, mapdraw, perf, perf_train, policies, render, source};
use clap::{Parser, Subcommand};
use sim::map::town::EMBEDDED_TOWNS;

/// Deterministic 2D urban driving simulator and offline-RL leaderboard.
///
/// With no subcommand: the leaderboard of `--preset` (default `default`): collect or reuse the
/// expert data, train every registered agent, evaluate each and the Expert on Table I and
/// Table II, write `results/<preset>/`.
#[derive(Parser, Debug)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

/// The leaderboard's options (also taken by `export`).
#[derive(clap::Args, Debug, Clone)]
struct RunArgs {
    /// A compiled-in preset: smoke, default or paper.
    #[arg(long, global = true, conflicts_with = "preset_file")]
    preset: Option<String>,
    /// A preset TOML file (same keys as benchmark/presets/default.toml).
    #[arg(long, global = true)]
    preset_file: Option<PathBuf>,
    /// Cache folder (datasets, trained policies, evaluation jobs).
    #[arg(long, global = true, default_value = "cache")]
    cache_dir: PathBuf,
    /// Reuse nothing from the cache (results are still written to it).
    #[arg(long, global = true)]
    no_cache: bool,
    /// Run only the I-th of N parts of the job list (agent × seed × table), e.g. 2/4.
    #[arg(long)]
    shard: Option<String>,
    /// Output folder (default: results/<preset>/, or results/<preset>/shard-I-of-N/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Train and evaluate only these registered agents (comma-separated, e.g. bc,iql; the
    /// Expert row is always there). Default: every registered agent.
    #[arg(long, value_delimiter = ',')]
    agents: Option<Vec<String>>,
    /// No progress bars.
    #[arg(long, global = true)]
    quiet: bool,
}

impl RunArgs {
    fn preset(&self) -> Result<Preset> {
        match (&self.preset, &self.preset_file) {
            (_, Some(f)) => Preset::from_file(f),
            (Some(n), None) => Preset::named(n),
            (None, None) => Preset::named("default"),
        }
    }
    fn cache(&self) -> Cache {
        Cache::new(&self.cache_dir, !self.no_cache)
    }
    fn progress(&self) -> ProgressMode {
        ProgressMode::detect(self.quiet)
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write a preset's data (collected or reused) as rendered arrays in safetensors files,
    /// one per town (see the README for the Python that reads them).
    Export {
        /// BEV side [px]: 64 or 192.
        #[arg(long, default_value_t = 64)]
        size: usize,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Build the leaderboard from the output folders of `--shard` runs (errors on duplicate
    /// or missing rows).
    Merge {
        /// The shards' output folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Where to write the merged results (default: results/<preset>/).
        #[arg(long)]
        into: Option<PathBuf>,
    },
    /// List the embedded towns with their size, lanes, junctions, signals and routes.
    Towns,
    /// Draw a town or a SUMO network (lanes, boundaries, signals, stop signs, routes) to a PNG.
    Map {
        /// An embedded town.
        #[arg(long, conflicts_with = "net")]
        town: Option<String>,
        /// A SUMO .net.xml file.
        #[arg(long)]
        net: Option<PathBuf>,
        /// Output PNG file.
        #[arg(long)]
        out: PathBuf,
        /// Resolution [px/m] (reduced if the image would exceed 8000 px).
        #[arg(long, default_value_t = 2.0)]
        px_per_m: f32,
        /// Draw the town's evaluation routes.
        #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
        routes: bool,
        /// Time at which traffic lights are shown [s].
        #[arg(long, default_value_t = 0.0)]
        time: f32,
    },
    /// Render the BEV observation of an episode (the scripted expert drives, or with `--agent`
    /// a trained planner) to a PNG (last frame) or an animated GIF (every frame, 10 per
    /// second), in Roach's debug palette, each infraction marked and captioned.
    Render {
        /// An embedded town.
        #[arg(long, default_value = "downtown")]
        town: String,
        /// Route index in the town.
        #[arg(long, default_value_t = 0)]
        route: usize,
        /// Episode seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output file: .png (last frame) or .gif (the episode).
        #[arg(long)]
        out: PathBuf,
        /// A registered planner drives instead of the scripted expert: the preset's trained
        /// run, loaded from the cache (trained first if it is not there). Infractions get a
        /// marker and a caption, and their frames a PNG strip beside the output.
        #[arg(long)]
        agent: Option<String>,
        /// The planner's training seed (0 .. the preset's `training.seeds`).
        #[arg(long, default_value_t = 0)]
        train_seed: usize,
        /// BEV side [px]; the field of view is 38.4 m at any size (default 192; with
        /// `--agent`, the preset's size, which the planner was trained on).
        #[arg(long)]
        size: Option<usize>,
        /// Steps to drive (the episode may end earlier).
        #[arg(long, default_value_t = 300)]
        steps: u32,
        /// Upscaling factor of the picture (default: up to about 192 px).
        #[arg(long)]
        scale: Option<usize>,
        /// Background vehicles (default: the town's).
        #[arg(long)]
        vehicles: Option<usize>,
        /// Walkers (default: the town's).
        #[arg(long)]
        walkers: Option<usize>,
    },
    /// Evaluate a policy on a town's routes (or random routes of a SUMO network) over seeds,
    /// with the CARLA leaderboard 1.0 metrics and the normalised reward.
    Eval(EvalArgs),
    /// Measure throughput.
    Perf {
        #[command(subcommand)]
        what: PerfCommand,
    },
}

#[derive(clap::Args, Debug)]
struct EvalArgs {
    /// Policy to evaluate (see the registry in `benchmark::policies`).
    #[arg(long, required_unless_present = "agent", conflicts_with = "agent")]
    policy: Option<String>,
    /// A registered planner to evaluate instead: the preset's trained run (`--preset`),
    /// loaded from the cache, trained first if it is not there; it sees the preset's BEV.
    #[arg(long)]
    agent: Option<String>,
    /// The planner's training seed (0 .. the preset's `training.seeds`).
    #[arg(long, default_value_t = 0)]
    train_seed: usize,
    /// An embedded town.
    #[arg(long, conflicts_with = "net")]
    town: Option<String>,
    /// A SUMO .net.xml file (N random routes of 300–1500 m are drawn).
    #[arg(long)]
    net: Option<PathBuf>,
    /// Routes: the first N of the town's (default all), or N random ones (default 20).
    #[arg(long)]
    routes: Option<usize>,
    /// Number of evaluation seeds (1 000 001, 1 000 002, ..).
    #[arg(long, default_value_t = 3)]
    seeds: usize,
    /// Weather set: training, test or a comma-separated list of presets (default: test in
    /// the test town, training elsewhere).
    #[arg(long)]
    weathers: Option<String>,
    /// Run every route in every weather instead of cycling weathers over routes.
    #[arg(long)]
    cross_weathers: bool,
    /// Worker threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
    /// Write one JSON row per episode to this file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object (the report) on stdout instead of a table.
    #[arg(long)]
    json: bool,
    /// Background vehicles (default: the town's).
    #[arg(long)]
    vehicles: Option<usize>,
    /// Walkers (default: the town's).
    #[arg(long)]
    walkers: Option<usize>,
    /// Step limit per episode (default: none; the leaderboard timeout ends routes).
    #[arg(long)]
    max_steps: Option<u32>,
    /// The reward's speed cap v_max, also the scripted expert's top speed [m/s] (default:
    /// Roach's 6, as the presets).
    #[arg(long)]
    max_speed: Option<f32>,
}

#[derive(Subcommand, Debug)]
enum PerfCommand {
    /// BEV frames per second at 192 and 64 px, and environment steps per second with 64 px
    /// observations, one thread.
    Bev {
        /// Town to drive.
        #[arg(long, default_value = "downtown")]
        town: String,
        /// Background vehicles.
        #[arg(long, default_value_t = 50)]
        vehicles: usize,
        /// Walkers.
        #[arg(long, default_value_t = 30)]
        walkers: usize,
        /// Frames to time per size.
        #[arg(long, default_value_t = 5_000)]
        frames: u64,
        /// Environment steps to time, with and without observations.
        #[arg(long, default_value_t = 5_000)]
        steps: u64,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Simulation steps per second, one thread, no observations.
    Sim {
        /// Town to drive.
        #[arg(long, default_value = "downtown")]
        town: String,
        /// Background vehicles.
        #[arg(long, default_value_t = 50)]
        vehicles: usize,
        /// Walkers.
        #[arg(long, default_value_t = 30)]
        walkers: usize,
        /// Steps to time.
        #[arg(long, default_value_t = 20_000)]
        steps: u64,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Training throughput of a preset (`--preset`, default `default`): its encoder pre-training
    /// step on its own data stage by stage (data collected or loaded from the cache first), the
    /// encoder micro-figure, and updates/s per planner with the preset's configs.
    Train(perf_train::PerfTrainArgs),
    /// Training seeds one after another against together (one per core) on the preset's own
    /// training data (collected, pre-trained or loaded from the cache first), with a check
    /// that both give the same bits.
    Seeds(perf_train::PerfSeedsArgs),
    /// Seed-updates per second of the planners' actor MLP three ways: one network per seed
    /// one after another, one per seed on the cores at once, and one network with a seed axis
    /// (every layer one batched matmul over the seeds).
    SeedAxis(perf_train::PerfSeedAxisArgs),
    /// Dataset rendering: BEV frames/s of the preset's training data (collected or loaded
    /// from the cache first), as training batches render them.
    Data {
        /// Random transitions to render.
        #[arg(long, default_value_t = 20_000)]
        frames: usize,
        /// Transitions per batch.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
}

fn main() {
    // candle's elementwise ops on the calling thread, not its global spinning barrier pool:
    // that pool halved the encoder's step on 2 cores, and runs trained together (one per core)
    // contended for it (BC beside CQL made a quarter of its rate alone). Matmuls keep rayon.
    agent_core::rng::configure_cpu_threads();
    // Freed tensor memory is reused instead of faulted in again (agent_core::alloc).
    agent_core::alloc::keep_freed_memory();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run_leaderboard(a: &RunArgs) -> Result<()> {
    let preset = a.preset()?;
    let shard: Option<Shard> = a.shard.as_deref().map(str::parse).transpose()?;
    let kill_at: Option<KillAt> = match std::env::var("BENCHMARK_KILL_AT") {
        Ok(v) if !v.is_empty() => Some(v.parse()?),
        _ => None,
    };
    let out = a.out.clone().unwrap_or_else(|| {
        let base = PathBuf::from("results").join(&preset.name);
        match shard {
            Some(s) => base.join(format!("shard-{}-of-{}", s.index, s.count)),
            None => base,
        }
    });
    if let Err(why) = agent_core::numerics::check() {
        eprintln!("warning: {why}");
    }
    let opts = leaderboard::Options {
        preset,
        out,
        cache: a.cache(),
        shard,
        kill_at,
        progress: a.progress(),
        agents: a.agents.clone(),
    };
    leaderboard::run(&opts)?;
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => run_leaderboard(&cli.run),
        Some(Command::Export { size, out }) => {
            let preset = cli.run.preset()?;
            let t0 = std::time::Instant::now();
            let files = export::export(&preset, size, &out, &cli.run.cache(), cli.run.progress())?;
            for f in &files {
                eprintln!(
                    "wrote {} ({} episodes, {} steps, {:.1} MB)",
                    f.path.display(),
                    f.episodes,
                    f.steps,
                    f.bytes as f64 / 1e6
                );
            }
            eprintln!("export took {:.1} s", t0.elapsed().as_secs_f64());
            Ok(())
        }
        Some(Command::Merge { dirs, into }) => {
            let out = match into {
                Some(o) => o,
                None => {
                    let path = dirs[0].join("part.json");
                    let info: leaderboard::PartInfo = serde_json::from_str(
                        &std::fs::read_to_string(&path)
                            .with_context(|| format!("reading {}", path.display()))?,
                    )
                    .with_context(|| path.display().to_string())?;
                    let p =
                        Preset::parse(&info.preset, &format!("the preset in {}", path.display()))?;
                    PathBuf::from("results").join(p.name)
                }
            };
            let rows = leaderboard::merge(&dirs, &out)?;
            eprintln!(
                "merged {} rows from {} part(s) into {}",
                rows.len(),
                dirs.len(),
                out.display()
            );
            Ok(())
        }
        Some(Command::Towns) => towns(),
        Some(Command::Eval(args)) => run_eval(args, &cli.run),
        Some(Command::Map {
            town,
            net,
            out,
            px_per_m,
            routes,
            time,
        }) => {
            let t = source::town_from(town.as_deref(), net.as_deref())?;
            let planned: Vec<_> = if routes {
                (0..t.routes.len())
                    .map(|i| t.plan(i))
                    .collect::<Result<_, _>>()
                    .context("planning the town's routes")?
            } else {
                Vec::new()
            };
            let opt = mapdraw::DrawOptions {
                px_per_m: mapdraw::fit_resolution(&t.graph, px_per_m, 8000),
                time,
                ..Default::default()
            };
            let img = mapdraw::draw_map(&t.graph, &planned, &opt);
            img.save(&out)
                .with_context(|| format!("cannot write {}", out.display()))?;
            eprintln!(
                "wrote {} ({}×{} px, {:.2} px/m)",
                out.display(),
                img.width(),
                img.height(),
                opt.px_per_m
            );
            Ok(())
        }
        Some(Command::Render {
            town,
            route,
            seed,
            out,
            agent,
            train_seed,
            size,
            steps,
            scale,
            vehicles,
            walkers,
        }) => {
            let ext = out
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("")
                .to_ascii_lowercase();
            anyhow::ensure!(
                ext == "png" || ext == "gif",
                "--out must end in .png or .gif"
            );
            let t = source::embedded_town(&town)?;
            let (dv, dw) = sim::map::town::default_traffic(&town);
            let preset = cli.run.preset()?;
            let size = match (&agent, size) {
                (Some(a), Some(s)) if s != preset.bev_size => anyhow::bail!(
                    "--size {s}: planner '{a}' of preset '{}' reads {} px BEVs",
                    preset.name,
                    preset.bev_size
                ),
                (Some(_), _) => preset.bev_size,
                (None, s) => s.unwrap_or(192),
            };
            anyhow::ensure!(size >= 16, "--size must be at least 16 px");
            let opt = render::RenderOptions {
                route,
                seed,
                vehicles: vehicles.unwrap_or(dv),
                walkers: walkers.unwrap_or(dw),
                bev: sim::BevConfig::new(size),
                steps,
                max_speed: preset.max_speed,
            };
            let mut policy: Box<dyn sim::policy::Policy> = match &agent {
                None => Box::new(sim::expert::Expert::default()),
                Some(a) => {
                    let (p, dir) = leaderboard::trained_planner(
                        &preset,
                        &cli.run.cache(),
                        a,
                        train_seed,
                        cli.run.progress(),
                    )?;
                    eprintln!("{a} seed {train_seed} from {}", dir.display());
                    leaderboard::planner_as_policy(p)
                }
            };
            let ep = render::drive(&t, &opt, policy.as_mut())?;
            let scale = scale.unwrap_or((192 / size).max(1));
            let bev = opt.bev;
            let last = ep.frames.len() - 1;
            match ext.as_str() {
                "png" => render::annotated(&ep, last, bev, scale)?
                    .save(&out)
                    .with_context(|| format!("cannot write {}", out.display()))?,
                _ => render::write_annotated_gif(&out, &ep, bev, scale)?,
            }
            eprintln!(
                "wrote {} ({} frame(s) of {size} px ×{scale}, {town} route {route}, seed {seed}, {} vehicles, {} walkers, driven by {})",
                out.display(),
                if ext == "png" { 1 } else { ep.frames.len() },
                opt.vehicles,
                opt.walkers,
                agent.as_deref().unwrap_or("the expert")
            );
            for m in &ep.moments {
                eprintln!(
                    "  {:.1} s: {} at ({:.1}, {:.1})",
                    m.event.time,
                    render::kind_name(m.event.kind),
                    m.event.position[0],
                    m.event.position[1]
                );
            }
            let strip = out.with_extension("infractions.png");
            if let Some(n) = render::write_infraction_strip(&strip, &ep, bev, scale, 8)? {
                eprintln!("wrote {} ({n} infraction frame(s))", strip.display());
            }
            Ok(())
        }
        Some(Command::Perf {
            what:
                PerfCommand::Bev {
                    town,
                    vehicles,
                    walkers,
                    frames,
                    steps,
                    seed,
                    json,
                },
        }) => {
            let t = source::embedded_town(&town)?;
            let r = perf::bev_throughput(&town, &t, vehicles, walkers, frames, steps, seed)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: BEV {:.0} frames/s at 192 px, {:.0} frames/s at 64 px; env {:.0} steps/s with 64 px observations, {:.0} without ({} vehicles, {} walkers, one thread)",
                    r.town, r.frames_per_sec_192, r.frames_per_sec_64, r.env_steps_per_sec_64, r.env_steps_per_sec_off, r.vehicles, r.walkers
                );
            }
            Ok(())
        }
        Some(Command::Perf {
            what:
                PerfCommand::Sim {
                    town,
                    vehicles,
                    walkers,
                    steps,
                    seed,
                    json,
                },
        }) => {
            let t = source::embedded_town(&town)?;
            let r = perf::sim_throughput(&town, &t, vehicles, walkers, steps, seed)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: {:.0} steps/s ({} vehicles, {} walkers, {} steps in {:.2} s, {} episodes, one thread)",
                    r.town, r.steps_per_sec, r.vehicles, r.walkers, r.steps, r.seconds, r.episodes
                );
            }
            Ok(())
        }
        Some(Command::Perf {
            what: PerfCommand::Train(args),
        }) => perf_train::run(
            &args,
            &cli.run.preset()?,
            &cli.run.cache(),
            cli.run.progress(),
        ),
        Some(Command::Perf {
            what: PerfCommand::SeedAxis(args),
        }) => {
            let r = perf_train::seed_axis(&args)?;
            if args.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} seeds, batch {}, {} threads, seed-updates/s of the 256-256-256-2 actor: \
                     one network per seed one after another {:.0}, together (one per core) {:.0}, \
                     one network with a seed axis {:.0}",
                    r.seeds,
                    r.batch,
                    r.threads,
                    r.separate_one_after_another,
                    r.separate_together,
                    r.seed_axis
                );
            }
            Ok(())
        }
        Some(Command::Perf {
            what: PerfCommand::Seeds(args),
        }) => {
            let preset = cli.run.preset()?;
            let r = perf_train::seeds(&preset, &cli.run.cache(), cli.run.progress(), &args)?;
            if args.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} × {} seeds, {} updates each, preset {}, {} threads: one after another \
                     {:.1} s, together {:.1} s ({:.2}×); weights identical: {}",
                    r.agent,
                    r.seeds,
                    r.steps,
                    preset.name,
                    r.threads,
                    r.one_after_another_s,
                    r.together_s,
                    r.one_after_another_s / r.together_s.max(1e-9),
                    r.identical
                );
            }
            Ok(())
        }
        Some(Command::Perf {
            what:
                PerfCommand::Data {
                    frames,
                    batch,
                    json,
                },
        }) => {
            let preset = cli.run.preset()?;
            let data =
                leaderboard::collect_data(&preset, &cli.run.cache(), None, cli.run.progress())?;
            let r = perf::data_throughput(&preset, data, frames, batch)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "dataset rendering, preset {} ({} transitions, {} px): {:.0} frames/s \
                     (states only), {:.0} frames/s (states + next states), {} threads",
                    preset.name,
                    r.transitions,
                    r.bev_size,
                    r.frames_per_sec_states,
                    r.frames_per_sec_transitions,
                    r.threads
                );
            }
            Ok(())
        }
    }
}

fn towns() -> Result<()> {
    println!(
        "{:<10} {:>14} {:>6} {:>9} {:>8} {:>10} {:>10} {:>7}",
        "town", "size [m]", "lanes", "lane km", "junct.", "lights", "stop signs", "routes"
    );
    for name in EMBEDDED_TOWNS {
        let t = source::embedded_town(name)?;
        let g = &t.graph;
        let size = g.bounds.1 - g.bounds.0;
        println!(
            "{:<10} {:>14} {:>6} {:>9.1} {:>8} {:>10} {:>10} {:>7}",
            name,
            format!("{:.0} × {:.0}", size.x, size.y),
            g.lanes.iter().filter(|l| l.junction.is_none()).count(),
            g.total_lane_length() / 1000.0,
            g.junctions.len(),
            format!("{} ({} lines)", g.light_groups.len(), g.stop_lines.len()),
            g.stop_signs.len(),
            t.routes.len()
        );
    }
    Ok(())
}

fn run_eval(a: EvalArgs, run: &RunArgs) -> Result<()> {
    // A planner comes with its preset (its BEV size and v_max); a registry policy with none.
    let planner = match &a.agent {
        Some(agent) => {
            let preset = run.preset()?;
            let (_, dir) = leaderboard::trained_planner(
                &preset,
                &run.cache(),
                agent,
                a.train_seed,
                run.progress(),
            )?;
            Some((preset, agent.clone(), dir))
        }
        None => None,
    };
    let name = match (&a.policy, &planner) {
        (Some(p), _) => {
            policies::policy_factory(p)?;
            p.clone()
        }
        (None, Some((_, agent, _))) => agent.clone(),
        (None, None) => anyhow::bail!("give --policy or --agent"),
    };
    anyhow::ensure!(a.seeds >= 1, "--seeds must be at least 1");
    anyhow::ensure!(a.threads != Some(0), "--threads must be at least 1");
    let weathers = a
        .weathers
        .as_deref()
        .map(eval::parse_weathers)
        .transpose()?;
    let t = source::town_from(a.town.as_deref(), a.net.as_deref())?;
    let town_name = match (&a.town, &a.net) {
        (Some(n), _) => n.clone(),
        (None, Some(p)) => p
            .file_name()
            .and_then(|f| f.to_str())
            .map(|f| {
                f.trim_end_matches(".xml")
                    .trim_end_matches(".net")
                    .to_string()
            })
            .unwrap_or_else(|| t.graph.name.clone()),
        _ => unreachable!("town_from needs one of them"),
    };
    let mut cfg = eval::EvalConfig::new(&name, &town_name, a.seeds);
    if let Some((preset, _, _)) = &planner {
        cfg.bev = Some(sim::BevConfig::new(preset.bev_size));
        cfg.max_speed = preset.max_speed;
    }
    if let Some(w) = weathers {
        cfg.weathers = w;
    }
    if a.cross_weathers {
        cfg.pairing = eval::WeatherPairing::Cross;
    }
    cfg.vehicles = a.vehicles.unwrap_or(cfg.vehicles);
    cfg.walkers = a.walkers.unwrap_or(cfg.walkers);
    cfg.max_steps = a.max_steps;
    if let Some(v) = a.max_speed {
        anyhow::ensure!(
            v.is_finite() && (1.0..=benchmark::preset::MAX_MAX_SPEED).contains(&v),
            "--max-speed must be 1..={} m/s (got {v})",
            benchmark::preset::MAX_MAX_SPEED
        );
        cfg.max_speed = v;
    }
    let routes = if a.net.is_some() {
        eval::random_routes(&t.graph, a.routes.unwrap_or(20), cfg.seeds[0])?
    } else {
        eval::town_routes(&t, a.routes)?
    };
    let n = eval::grid(&cfg, routes.len()).len() as u64;
    let mode = if a.json {
        ProgressMode::Off
    } else {
        ProgressMode::detect(false)
    };
    let bars = Bars::new(mode, 1);
    let bar = bars.stage(format!("{} in {}", cfg.policy, cfg.town), n, "episodes");
    let rows = match &planner {
        None => eval::run_grid(source::shared_graph(&t), &routes, &cfg, a.threads, &bar)?,
        Some((preset, agent, dir)) => leaderboard::run_planner_grid(
            preset,
            agent,
            dir,
            source::shared_graph(&t),
            &routes,
            &cfg,
            a.threads,
            &bar,
        )?,
    };
    bar.finish_and_clear();
    if let Some(path) = &a.out {
        let f = std::fs::File::create(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        eval::write_jsonl(&rows, std::io::BufWriter::new(f))?;
    }
    let report = eval::Report::new(&cfg, routes.len(), &rows);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.table());
        if let Some(path) = &a.out {
            println!("rows written to {}", path.display());
        }
    }
    Ok(())
}
