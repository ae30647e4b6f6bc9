//! Fuzzed readers of the benchmark: presets, cached evaluation rows, part folders (`merge`),
//! the registered agents' checkpoints, and the dataset chunks the export reads.
//!
//! Everything the leaderboard reads back is outside input: a preset may be hand-edited, a
//! cache entry or a shard's folder damaged, cut, or written by another build. Each reader
//! must refuse a broken file with an error that names the file and the key, row, line or
//! tensor, and never panic, hang, allocate what a number in the file asks for, or let a NaN
//! reach the data. The tests mutate the real inputs (the compiled-in presets,
//! `results/smoke/{part.json,runs.jsonl}` as committed, checkpoints trained here, a chunk
//! collected here) with `sim::fuzzing`'s seeded structure-aware mutator, and check on every
//! case: no panic, no case over the time budget or allocating over 256 MB at once, a named
//! error, and that what is accepted works (a preset's jobs, chunk configs and agents; rows in
//! tables; a checkpoint acting; a chunk exported).
//!
//! **The export** (`benchmark::export`) is read back only by Python
//! (`benchmark/python/read_export.py`), so no Rust reader of it exists to fuzz; what it reads
//! in Rust are the dataset chunks of the cache and the preset, fuzzed here (and the chunk
//! format in depth in `sim/tests/suite/fuzz.rs`), with an accepted chunk exported.
//!
//! `FUZZ_CASES=100000` runs 50× the default cases; `FUZZ_ONLY=<case>` one case.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use benchmark::agents::AGENTS;
use benchmark::collect::{collect_chunk, ChunkConfig};
use benchmark::eval;
use benchmark::export::export_town;
use benchmark::leaderboard::{
    job_list, leaderboard_md, leaderboard_stats, read_parts, rows_csv, TownData,
};
use benchmark::preset::{Preset, Role, PRESETS};
use sim::dataset::Dataset;
use sim::fuzzing::{self, cases, named_error, scratch_dir, Files, Mutator, Verdict};

#[global_allocator]
static ALLOC: fuzzing::TrackingAlloc = fuzzing::TrackingAlloc;

/// The committed smoke results, read as seeds (never written).
fn smoke_results() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/smoke")
}

/// Where a preset error may point: a TOML position or a key.
const PRESET_LOCATORS: &[&str] = &[
    "line ",
    "bev_size",
    "max_speed",
    "data.",
    "eval.",
    "training.",
    "agents.",
    "name",
    "description",
    "missing field",
    "unknown field",
];

/// The property of an accepted preset: it round-trips through its resolved TOML, and what
/// the pipeline derives from it first (jobs, chunk configs, noise, agent configs) works.
fn check_preset(p: &Preset) -> Result<(), String> {
    fn finite(v: &toml::Value) -> bool {
        match v {
            toml::Value::Float(f) => f.is_finite(),
            toml::Value::Array(a) => a.iter().all(finite),
            toml::Value::Table(t) => t.values().all(finite),
            _ => true,
        }
    }
    let resolved: toml::Value = toml::from_str(&p.to_toml()).map_err(|e| e.to_string())?;
    if !finite(&resolved) {
        return Err("accepted a preset with a NaN or infinite setting".into());
    }
    let back = Preset::parse(&p.to_toml(), "resolved")
        .map_err(|e| format!("the resolved preset does not parse back: {e:#}"))?;
    if back != *p {
        return Err("the resolved preset parses back to another preset".into());
    }
    let agents: Vec<&str> = AGENTS.iter().map(|(n, _)| *n).collect();
    let jobs = job_list(p, &agents);
    // Two tables per agent and the Expert, one for a transfer row.
    let tables: usize = agents
        .iter()
        .map(|a| match benchmark::roles::agent_needs(p, a) {
            Ok(n) if n.transfer => 1,
            _ => 2,
        })
        .sum::<usize>()
        + 2;
    if jobs.len() != tables * p.eval.seeds {
        return Err(format!("{} jobs", jobs.len()));
    }
    for t in &p.data.towns {
        let n = benchmark::collect::min_chunks(&p.data, t);
        for chunk in [0, n - 1] {
            let cfg = ChunkConfig::new(&p.data, t, chunk, p.max_speed)
                .map_err(|e| format!("town '{}' chunk {chunk}: {e:#}", t.name))?;
            let _ = cfg.json();
        }
        let _ = benchmark::collect::step_target(t);
        let _ = p.data.noise.config();
    }
    for (name, make) in AGENTS {
        let a = make(&p.agent_table(name)).map_err(|e| format!("agent {name}: {e:#}"))?;
        let _ = a.config_json();
    }
    Ok(())
}

#[test]
fn fuzz_presets() {
    for &(name, text) in PRESETS {
        let file: &'static str = Box::leak(format!("presets/{name}.toml").into_boxed_str());
        fuzzing::run(
            &format!("preset-{name}"),
            cases(if name == "smoke" { 1000 } else { 500 }),
            |m, _| {
                let mut t = m.toml(text);
                for _ in 1..m.count(3) {
                    t = m.toml(&t);
                }
                t.into_bytes()
            },
            move |input| {
                let text = String::from_utf8_lossy(input);
                match Preset::parse(&text, file) {
                    Ok(p) => check_preset(&p).map(|_| Verdict::Accepted),
                    Err(e) => named_error(&format!("{e:#}"), file, PRESET_LOCATORS),
                }
            },
        );
    }
}

/// Where a rows error may point.
const ROWS_LOCATORS: &[&str] = &[
    "line ",
    "reading ",
    "part.json",
    "row ",
    "row(s)",
    "jobs",
    "routes",
    "preset",
];

/// Tables and CSV of accepted rows (what `merge` and the pipeline write from them).
fn check_rows(p: &Preset, rows: &[eval::EpisodeRow], jobs: &[benchmark::leaderboard::Job]) {
    // Few resamples: the statistics' code paths, not their precision, are under test here.
    let stats = leaderboard_stats(p, rows, jobs, 20);
    let _ = leaderboard_md(p, rows, jobs, &stats);
    let _ = rows_csv(rows);
}

#[test]
fn fuzz_cached_rows() {
    let seed = std::fs::read_to_string(smoke_results().join("runs.jsonl")).expect("smoke rows");
    let preset = Preset::named("smoke").unwrap();
    let agents: Vec<&str> = AGENTS.iter().map(|(n, _)| *n).collect();
    let jobs = job_list(&preset, &agents);
    let dir = scratch_dir("bench-rows");
    let path = dir.join("bc-I-s0-0123456789abcdef.jsonl");
    let file = path.display().to_string();
    fuzzing::run(
        "cached-rows",
        cases(2000),
        |m, _| {
            let mut t = m.jsonl(&seed);
            for _ in 1..m.count(3) {
                t = m.jsonl(&t);
            }
            t.into_bytes()
        },
        move |input| {
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            match eval::read_jsonl_file(&path) {
                Ok(rows) => {
                    check_rows(&preset, &rows, &jobs);
                    Ok(Verdict::Accepted)
                }
                Err(e) => named_error(&format!("{e:#}"), &file, ROWS_LOCATORS),
            }
        },
    );
}

#[test]
fn fuzz_merge_parts() {
    let seed = Files::read(&smoke_results(), &["part.json", "runs.jsonl"]);
    let part: serde_json::Value =
        serde_json::from_slice(seed.0[0].1.as_ref().expect("part.json")).unwrap();
    let dir = scratch_dir("bench-merge");
    let names: Vec<String> = ["part.json", "runs.jsonl"]
        .iter()
        .map(|n| dir.join(n).display().to_string())
        .collect();
    fuzzing::run(
        "merge",
        cases(2000),
        |m, _| {
            if m.chance(0.3) {
                // The preset inside part.json (TOML in a JSON string).
                let mut p = part.clone();
                let text = p["preset"].as_str().unwrap_or_default().to_string();
                p["preset"] = serde_json::Value::String(m.toml(&text));
                let mut f = seed.clone();
                f.0[0].1 = Some(serde_json::to_vec_pretty(&p).unwrap());
                return f.to_bytes();
            }
            let mut f = m.files(&seed);
            for _ in 1..m.count(2) {
                f = m.files(&f);
            }
            f.to_bytes()
        },
        move |input| {
            Files::from_bytes(input)
                .write_to(&dir)
                .map_err(|e| e.to_string())?;
            match read_parts(&[dir.to_path_buf()]) {
                Ok((info, preset, rows)) => {
                    check_rows(&preset, &rows, &info.jobs);
                    Ok(Verdict::Accepted)
                }
                Err(e) => {
                    let msg = format!("{e:#}");
                    match names.iter().find(|n| msg.contains(n.as_str())) {
                        Some(n) => named_error(&msg, n, ROWS_LOCATORS),
                        None => Err(format!("the error names neither file: {msg}")),
                    }
                }
            }
        },
    );
}

/// The values the command line and the environment hand to parsers: `--shard I/N`,
/// `BENCHMARK_KILL_AT=<stage>:<n>`, weather sets. An error must name the flag or variable;
/// an accepted shard must be in range.
#[test]
fn fuzz_command_line_values() {
    use benchmark::leaderboard::{KillAt, Shard};
    fuzzing::run(
        "cli-values",
        cases(2000),
        |m, _| {
            let seed = m.pick(&[
                "2/4",
                " 1 / 1",
                "collect:3",
                "eval:12",
                "training",
                "ClearNoon,WetSunset",
            ]);
            let mut t = m.text(seed);
            for _ in 1..m.count(2) {
                t = m.text(&t);
            }
            t.into_bytes()
        },
        |input| {
            let text = String::from_utf8_lossy(input);
            let mut accepted = false;
            match text.parse::<Shard>() {
                Ok(s) if s.index >= 1 && s.index <= s.count => accepted = true,
                Ok(s) => return Err(format!("accepted shard {s:?}")),
                Err(e) if e.to_string().contains("--shard") => {}
                Err(e) => return Err(format!("a shard error that names no flag: {e}")),
            }
            match text.parse::<KillAt>() {
                Ok(_) => accepted = true,
                Err(e) if e.to_string().contains("BENCHMARK_KILL_AT") => {}
                Err(e) => return Err(format!("a kill-hook error that names no variable: {e}")),
            }
            match eval::parse_weathers(&text) {
                Ok(w) if !w.is_empty() => accepted = true,
                Ok(_) => return Err("an empty weather set".into()),
                Err(e) if e.to_string().contains("weather") => {}
                Err(e) => return Err(format!("a weather error that says nothing: {e}")),
            }
            Ok(if accepted {
                Verdict::Accepted
            } else {
                Verdict::Rejected
            })
        },
    );
}

// ---- Agent checkpoints -----------------------------------------------------------------------

const CHECKPOINT_FILES: &[&str] = &[
    "config.json",
    "policy.safetensors",
    "encoder/encoder.json",
    "encoder/encoder.safetensors",
];

/// Where a checkpoint error may point.
const CHECKPOINT_LOCATORS: &[&str] = &[
    "line ",
    "tensor",
    "variable ",
    "layer ",
    "normaliser",
    "encoder config",
    "reading ",
    "loading ",
    "building ",
    "parsing ",
];

#[test]
fn fuzz_agent_checkpoints() {
    // Every registered agent, trained two updates on the raster task's cached features with
    // small heads, saved; then its checkpoint mutated and loaded as the evaluation does.
    let data = agent_core::testing::cached_bev_features(2, 3, 30, 5).expect("a tiny source");
    let task = agent_core::testing::bev_task();
    let (probe, _) = task.probe(5, 3);
    let obs = Arc::new(task.observations(&probe, 3));
    let table: toml::Table = toml::from_str("steps = 2\nbatch = 16\nhidden = [16, 16]\n").unwrap();
    for (name, make) in AGENTS {
        // A skill planner's own small sizes beside the shared ones.
        let mut table = table.clone();
        if name.starts_with("opal") {
            table.insert("skill_steps".into(), toml::Value::Integer(2));
            table.insert("gru_hidden".into(), toml::Value::Integer(8));
        }
        if *name == "iris" {
            table = toml::from_str(
                "steps = 2\nbatch = 16\nactor_steps = 2\ngoal_steps = 2\ngru_hidden = 8\ngoals = 3\ngoal_actions = 2\ngoal_hidden = [16, 16]\ncritic_hidden = [16, 16]\nsampler_hidden = [16, 16]\n",
            )
            .unwrap();
        }
        if name.starts_with("hsovp") {
            table = toml::from_str(
                "steps = 2\nbatch = 16\nbc_steps = 2\n[skill]\nsteps = 2\ngru_hidden = 8\nhidden = [16, 16]\n",
            )
            .unwrap();
        }
        let algo = make(&table).expect("the agent takes the small table");
        let trained = algo.train(&data, 1, &mut |_| {}).expect("two updates");
        let seed_dir = scratch_dir(&format!("bench-ckpt-seed-{name}"));
        trained.policy.save(&seed_dir).unwrap();
        // Every file the agent wrote (a hierarchical planner has other weight files).
        let mut files: Vec<String> = CHECKPOINT_FILES.iter().map(|f| f.to_string()).collect();
        if !seed_dir.join("policy.safetensors").exists() {
            files.retain(|f| f != "policy.safetensors");
            for e in std::fs::read_dir(&seed_dir).unwrap() {
                let n = e.unwrap().file_name().to_string_lossy().into_owned();
                if n.ends_with(".safetensors") {
                    files.push(n);
                }
            }
            files.sort();
        }
        let files: Vec<&str> = files.iter().map(String::as_str).collect();
        let seed = Files::read(&seed_dir, &files);
        assert!(
            seed.0.iter().all(|(_, c)| c.is_some()),
            "{name}: a whole checkpoint"
        );
        let obs = obs.clone();
        let table = table.clone();
        fuzzing::run_on_folder(
            &format!("checkpoint-{name}"),
            cases(2000),
            &seed,
            scratch_dir(&format!("bench-ckpt-{name}")),
            move |dir, files| {
                let algo = make(&table).map_err(|e| e.to_string())?;
                match algo.load(dir) {
                    Ok(mut p) => {
                        let a = p
                            .act_batch(&obs)
                            .map_err(|e| format!("an accepted checkpoint does not act: {e:#}"))?;
                        if a.len() != obs.len() {
                            return Err(format!(
                                "{} actions for {} observations",
                                a.len(),
                                obs.len()
                            ));
                        }
                        Ok(Verdict::Accepted)
                    }
                    Err(e) => {
                        let msg = format!("{e:#}");
                        match files.iter().find(|f| msg.contains(f.as_str())) {
                            Some(f) => named_error(&msg, f, CHECKPOINT_LOCATORS),
                            None => Err(format!("the error names no checkpoint file: {msg}")),
                        }
                    }
                }
            },
        );
    }
}

// ---- Dataset chunks, as the cache and the export read them ------------------------------------

#[test]
fn fuzz_cached_chunks_and_export() {
    // A real chunk of the smoke preset's hamlet data: two short noisy expert episodes.
    let preset = Preset::named("smoke").unwrap();
    let town = preset
        .data
        .towns
        .iter()
        .find(|t| t.role == Role::Train)
        .unwrap()
        .clone();
    let mut data = preset.data.clone();
    data.max_episode_steps = 20;
    data.episodes_per_chunk = 2;
    let cfg = ChunkConfig::new(&data, &town, 0, preset.max_speed).unwrap();
    let graph = Arc::new(sim::map::town::load_embedded(&town.name).unwrap().graph);
    let ds = collect_chunk(&graph, &cfg, &|_| {}).expect("a chunk");
    let seed = ds.to_bytes();
    let body = seed[..seed.len() - 16].to_vec();
    let fields = fuzzing::dataset_fields(&seed);
    let config = cfg.json();
    let dir = scratch_dir("bench-chunks");
    let path = dir.join(format!("data/{}-0000-0123456789abcdef.drvsimds", town.name));
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let file = path.display().to_string();
    let out = dir.join("export");
    let town_name = town.name.clone();
    fuzzing::run(
        "chunk-export",
        cases(2000),
        |m: &mut Mutator, _| match m.below(4) {
            0 => {
                let mut b = seed.clone();
                for _ in 0..m.count(3) {
                    b = m.bytes(&b);
                }
                b
            }
            1 => {
                let mut b = body.clone();
                for _ in 0..m.count(3) {
                    b = m.bytes(&b);
                }
                fuzzing::reseal_dataset(&b)
            }
            2 => {
                let (at, what) = m.pick(&fields);
                let mut b = body.clone();
                let v = m.pick(&[0u32, 1, 0x7fff_ffff, 0xffff_ffff, 1 << 20]);
                if what == "stop-sign flag" {
                    b[at] = v as u8;
                } else {
                    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
                }
                m.note(format!("{what} at byte {at} = {v}"));
                fuzzing::reseal_dataset(&b)
            }
            _ => {
                // Another config than the chunk's (a stale or foreign cache entry), sealed.
                let mut d = ds.clone();
                d.config = m.json(&d.config);
                d.to_bytes()
            }
        },
        move |input| {
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            match Dataset::load_matching(&path, &config) {
                Ok(dataset) => {
                    let td = TownData {
                        town: town_name.clone(),
                        role: Role::Train,
                        graph: graph.clone(),
                        held_out: vec![false; dataset.episodes.len()],
                        dataset,
                        chunk_keys: Vec::new(),
                    };
                    let x = export_town(&td, 64, &out)
                        .map_err(|e| format!("an accepted chunk does not export: {e:#}"))?;
                    if x.steps != td.dataset.transitions() {
                        return Err(format!(
                            "exported {} of {} steps",
                            x.steps,
                            td.dataset.transitions()
                        ));
                    }
                    Ok(Verdict::Accepted)
                }
                Err(e) => named_error(
                    &e.to_string(),
                    &file,
                    &[
                        "magic",
                        "header",
                        "version",
                        "end marker",
                        "checksum",
                        "at byte",
                        "configuration",
                    ],
                ),
            }
        },
    );
}

// ---- Regressions: one test per bug the fuzzers found -------------------------------------------

fn smoke_with(from: &str, to: &str) -> String {
    let text = PRESETS.iter().find(|(n, _)| *n == "smoke").unwrap().1;
    assert!(text.contains(from), "{from}");
    text.replacen(from, to, 1)
}

fn preset_error(text: &str) -> String {
    format!(
        "{:#}",
        Preset::parse(text, "my.toml").expect_err("the preset must be refused")
    )
}

/// Noise settings were not checked at all: NaN shares or amplitudes went into every noisy
/// executed action of the data (and the dataset reader now refuses NaN actions, so the
/// chunks collected could not even be read back), and `window_min_s > window_max_s` was
/// silently a fixed window.
#[test]
fn regression_noise_settings_are_checked() {
    for (from, to, key) in [
        (
            "steer_episode_share = 0.5",
            "steer_episode_share = nan",
            "steer_episode_share",
        ),
        (
            "accel_amplitude = [0.3, 0.7]",
            "accel_amplitude = [0.7, 0.3]",
            "accel_amplitude",
        ),
        (
            "window_max_s = 2.0",
            "window_max_s = 0.5",
            "window_min_s, window_max_s",
        ),
        (
            "mean_interval_s = 4.0",
            "mean_interval_s = -1.0",
            "mean_interval_s",
        ),
        ("min_speed = 0.0", "min_speed = inf", "min_speed"),
    ] {
        let e = preset_error(&smoke_with(from, to));
        assert!(
            e.contains("my.toml") && e.contains("data.noise") && e.contains(key),
            "{e}"
        );
    }
}

/// `steer_amplitude = [0.1, 0.3, 9.0]` read as (0.1, 0.3): `toml` drops the extra elements
/// of a tuple.
#[test]
fn regression_noise_ranges_of_three_numbers_are_refused() {
    let e = preset_error(&smoke_with(
        "steer_amplitude = [0.1, 0.3]",
        "steer_amplitude = [0.1, 0.3, 9.0]",
    ));
    assert!(
        e.contains("my.toml") && e.contains("steer_amplitude") && e.contains("2 numbers"),
        "{e}"
    );
}

/// Amounts and counts without an upper bound: `hours = 1e300` asked for u64::MAX steps (the
/// run collected until the data seeds ran out), 2^60 vehicles or evaluation seeds or threads
/// sized vectors and thread pools, a 2^40 px BEV its rasters; `episodes_per_chunk = 2^63`
/// overflowed the seed arithmetic.
#[test]
fn regression_amounts_are_bounded() {
    for (from, to, key) in [
        (
            "episodes = 4\nrole = \"train\"\n\n[[data.towns]]\nname = \"downtown\"",
            "hours = 1e300\nrole = \"train\"\n\n[[data.towns]]\nname = \"downtown\"",
            "data.towns 'hamlet'",
        ),
        (
            "episodes = 4",
            "episodes = 4\nvehicles = 1152921504606846976",
            "vehicles",
        ),
        ("seeds = 3", "seeds = 1152921504606846976", "eval.seeds"),
        (
            "threads = 0",
            "threads = 1152921504606846976",
            "eval.threads",
        ),
        ("bev_size = 64", "bev_size = 1099511627776", "bev_size"),
        (
            "episodes_per_chunk = 2",
            "episodes_per_chunk = 9223372036854775807",
            "data.episodes_per_chunk",
        ),
        ("max_steps = 150", "max_steps = 0", "max_steps"),
        (
            "expert_perception_m = 28.0",
            "expert_perception_m = nan",
            "expert_perception_m",
        ),
        ("route_max_m = 400.0", "route_max_m = inf", "route_max_m"),
    ] {
        let e = preset_error(&smoke_with(from, to));
        assert!(e.contains("my.toml") && e.contains(key), "{key}: {e}");
    }
}

/// Agent and pre-training tables were parsed only when the stage ran (minutes into a run,
/// after data collection), and their errors named neither the preset file nor the table;
/// `lr = nan` in an agent table trained NaN weights.
#[test]
fn regression_agent_tables_are_checked_with_the_preset() {
    let e = preset_error(&smoke_with(
        "[agents]",
        "[agents.iql]\nexpectile = \"high\"",
    ));
    assert!(
        e.contains("my.toml") && e.contains("agents.iql") && e.contains("expectile"),
        "{e}"
    );
    let e = preset_error(&smoke_with("[agents]", "[agents.bc]\nlr = nan"));
    assert!(
        e.contains("my.toml") && e.contains("agents.bc.lr = NaN"),
        "{e}"
    );
    let e = preset_error(&smoke_with(
        "steps = 20\n\n[training.pretrain.encoder]",
        "steps = \"x\"\n\n[training.pretrain.encoder]",
    ));
    assert!(
        e.contains("my.toml") && e.contains("training.pretrain"),
        "{e}"
    );
    // An encoder whose patches do not tile the preset's BEV (64 px, 4 px patches, 5 merges).
    let e = preset_error(&smoke_with(
        "measurement_inputs = [4, 5]",
        "measurement_inputs = [4, 5]\nwidths = [8, 8, 8, 8, 8, 8]",
    ));
    assert!(
        e.contains("my.toml") && e.contains("training.pretrain.encoder"),
        "{e}"
    );
}

/// A `part.json` whose `routes` said 2^60 made `merge` build a list of 2^60 expected rows; a
/// job list that was not its preset's was merged as is; row errors named no file.
#[test]
fn regression_part_files_are_checked_against_their_preset() {
    let dir = scratch_dir("bench-regression-part");
    let seed = Files::read(&smoke_results(), &["part.json", "runs.jsonl"]);
    let part = String::from_utf8(seed.0[0].1.clone().unwrap()).unwrap();
    let mut bad = seed.clone();
    let routes = part.replacen(
        "\"routes\": [\n    2,",
        "\"routes\": [\n    1152921504606846976,",
        1,
    );
    assert_ne!(routes, part);
    bad.0[0].1 = Some(routes.into_bytes());
    bad.write_to(&dir).unwrap();
    let e = format!("{:#}", read_parts(&[dir.to_path_buf()]).unwrap_err());
    assert!(e.contains("part.json") && e.contains("routes"), "{e}");
    let mut bad = seed.clone();
    bad.0[0].1 = Some(part.replacen("\"seed\": 2", "\"seed\": 7", 1).into_bytes());
    bad.write_to(&dir).unwrap();
    let e = format!("{:#}", read_parts(&[dir.to_path_buf()]).unwrap_err());
    assert!(e.contains("part.json") && e.contains("jobs"), "{e}");
    // A duplicated row names the runs file.
    let rows = String::from_utf8(seed.0[1].1.clone().unwrap()).unwrap();
    let first = rows.lines().next().unwrap();
    let mut bad = seed.clone();
    bad.0[1].1 = Some(format!("{first}\n{rows}").into_bytes());
    bad.write_to(&dir).unwrap();
    let e = format!("{:#}", read_parts(&[dir.to_path_buf()]).unwrap_err());
    assert!(
        e.contains("runs.jsonl") && e.contains("duplicate row"),
        "{e}"
    );
}

/// A row with a wrong value said "invalid type: string, expected u64 at line 1 column 63":
/// in a 600-character line that names no key; the error now quotes the text around it.
#[test]
fn regression_row_errors_quote_the_key() {
    let rows = std::fs::read_to_string(smoke_results().join("runs.jsonl")).unwrap();
    let bad = rows.replacen("\"seed\":1000001", "\"seed\":\"x\"", 1);
    let e = format!("{:#}", eval::read_jsonl(&bad).unwrap_err());
    assert!(
        e.contains("JSONL line 1") && e.contains("\"seed\":\"x\""),
        "{e}"
    );
}
