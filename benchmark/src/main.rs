//! `benchmark`: the command line of the driving simulator and leaderboard.

use std::path::PathBuf;

use anyhow::{Context, Result};
use benchmark::{mapdraw, perf, perf_train, source};
use clap::{Parser, Subcommand};
use sim::map::town::EMBEDDED_TOWNS;

/// Deterministic 2D urban driving simulator and offline-RL leaderboard.
#[derive(Parser, Debug)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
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
    /// Measure throughput.
    Perf {
        #[command(subcommand)]
        what: PerfCommand,
    },
}

#[derive(Subcommand, Debug)]
enum PerfCommand {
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
    /// Training throughput: encoder images/s and updates/s per agent.
    Train(perf_train::PerfTrainArgs),
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => {
            anyhow::bail!("the leaderboard pipeline is not built yet; see `benchmark --help` for the commands that exist")
        }
        Some(Command::Towns) => towns(),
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
        }) => perf_train::run(&args),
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
