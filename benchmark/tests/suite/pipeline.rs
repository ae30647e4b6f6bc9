//! The leaderboard pipeline end to end, through the binary, on the `smoke` preset.
//!
//! One uninterrupted smoke run (shared by the tests through a `OnceLock`) must equal the
//! committed `results/smoke/runs.jsonl` byte for byte; runs killed during collection, training
//! (when an agent is registered) and evaluation must resume to the same rows; shards merged must
//! equal the single run; damaged dataset files must each give their own error; presets with
//! unknown keys and bad `--shard` values must be refused. Regenerate the committed rows with
//! `cargo run --release -p benchmark -- --preset smoke` from the repository root.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

const BIN: &str = env!("CARGO_BIN_EXE_benchmark");

/// A fresh scratch folder for `name`, under cargo's folder for integration-test files
/// (`target/tmp`): each run clears what the last one left (whole caches and outputs, ~1 GB in
/// all) instead of piling them up in the system's temporary folder.
fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("pipeline-{name}"));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn bench(args: &[&str], kill: Option<&str>) -> Output {
    let mut c = Command::new(BIN);
    c.args(args).arg("--quiet").env_remove("BENCHMARK_KILL_AT");
    if let Some(k) = kill {
        c.env("BENCHMARK_KILL_AT", k);
    }
    c.output().expect("the benchmark binary runs")
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "the run failed: {err}");
    err
}

fn failed(o: &Output) -> String {
    assert!(!o.status.success(), "the run should have failed");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn smoke(cache: &Path, out: &Path, extra: &[&str], kill: Option<&str>) -> Output {
    let (c, o) = (cache.to_str().unwrap(), out.to_str().unwrap());
    let mut args = vec!["--preset", "smoke", "--cache-dir", c, "--out", o];
    args.extend_from_slice(extra);
    bench(&args, kill)
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The one uninterrupted smoke run: (cache, results).
fn reference() -> &'static (PathBuf, PathBuf) {
    static R: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    R.get_or_init(|| {
        let d = tmp("reference");
        let (cache, out) = (d.join("cache"), d.join("out"));
        ok(&smoke(&cache, &out, &[], None));
        (cache, out)
    })
}

#[test]
fn smoke_equals_the_committed_rows_and_writes_every_output() {
    let (_, out) = reference();
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/smoke/runs.jsonl");
    let ours = read(&out.join("runs.jsonl"));
    assert!(
        ours == read(&committed),
        "runs.jsonl differs from the committed results/smoke/runs.jsonl; if the change is intended, \
         regenerate it with `cargo run --release -p benchmark -- --preset smoke` from the repository root"
    );
    // Expert rows: 3 seeds × 2 tables × 2 routes, and no timings or paths in them.
    assert!(ours.lines().count() >= 12);
    assert!(!ours.contains("/tmp") && !ours.contains("secs"));
    let md = read(&out.join("leaderboard.md"));
    for s in [
        "Table I",
        "Table II",
        "| Expert |",
        "78.7 ± 1.1",
        "85.5 ± 2.6",
        "What differs from CARLA",
        "## Statistics: IQM and probability of improvement",
        "| Expert | ",
        "**Table II, P(row > column)**",
        "**Rank stability, Table I.** Orderings that hold",
    ] {
        assert!(md.contains(s), "leaderboard.md lacks '{s}'");
    }
    // The statistics: every policy in both tables, the intervals around the points.
    let stats: benchmark::stats::Stats =
        serde_json::from_str(&read(&out.join("stats.json"))).expect("stats.json parses");
    assert_eq!(stats.method.resamples, benchmark::stats::RESAMPLES);
    assert_eq!(stats.tables.len(), 2);
    // (A transfer row is in Table II only.)
    let smoke_preset = benchmark::preset::Preset::named("smoke").unwrap();
    let transfer_rows = benchmark::agents::AGENTS
        .iter()
        .filter(|(a, _)| {
            benchmark::roles::agent_needs(&smoke_preset, a)
                .unwrap()
                .transfer
        })
        .count();
    for (i, t) in stats.tables.iter().enumerate() {
        let in_table = 1 + benchmark::agents::AGENTS.len() - if i == 0 { transfer_rows } else { 0 };
        assert_eq!(t.planners.len(), in_table, "{}", t.table);
        for p in &t.planners {
            assert!(p.iqm.lo <= p.iqm.point && p.iqm.point <= p.iqm.hi, "{p:?}");
            assert_eq!(p.episodes, 6, "2 routes × 3 seeds");
        }
    }
    let png = std::fs::read(out.join("stats.png")).expect("stats.png");
    assert!(png.starts_with(b"\x89PNG"));
    // Learning curves of every registered agent and of the shared encoder (the smoke preset
    // trains on its features), read back from the CSV beside each chart.
    let runs = benchmark::curves::read_dir(out).expect("curves/*.csv parse");
    let names: Vec<&str> = benchmark::agents::AGENTS
        .iter()
        .map(|(n, _)| *n)
        .chain(["encoder"])
        .collect();
    for name in &names {
        let png = std::fs::read(out.join(format!("curves/{name}.png")))
            .unwrap_or_else(|e| panic!("curves/{name}.png: {e}"));
        assert!(png.starts_with(b"\x89PNG"));
        let run = runs
            .iter()
            .find(|h| h.agent == *name)
            .expect("a run per agent");
        assert!(
            !run.points.is_empty() && !run.points[0].1.is_empty(),
            "{name}"
        );
    }
    assert_eq!(
        runs.len(),
        names.len(),
        "one training seed per agent in smoke"
    );
    // The skill analysis: the same numbers as the committed run (it is seeded and runs its
    // t-SNE on one thread), for as many windows as the smoke skill data hold.
    let skills = read(&out.join("skills.json"));
    let committed_skills =
        read(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/smoke/skills.json"));
    assert_eq!(
        skills, committed_skills,
        "skills.json differs from results/smoke/skills.json"
    );
    let report: serde_json::Value = serde_json::from_str(&skills).unwrap();
    assert!(report["windows"].as_u64().unwrap() >= 100);
    assert_eq!(report["hsovp"]["kl_per_dim"].as_array().unwrap().len(), 8);
    let png = std::fs::read(out.join("skills.png")).expect("skills.png");
    assert!(png.starts_with(b"\x89PNG"));
    let csv = read(&out.join("runs.csv"));
    assert!(csv.starts_with("policy,town,route,route_name,weather,seed,episode_seed,"));
    assert_eq!(csv.lines().count(), ours.lines().count() + 1);
    let cfg =
        benchmark::preset::Preset::parse(&read(&out.join("config.toml")), "config.toml").unwrap();
    assert_eq!(cfg, benchmark::preset::Preset::named("smoke").unwrap());
    assert!(!read(&out.join("revision.txt")).trim().is_empty());
}

#[test]
fn killed_runs_resume_to_the_same_rows() {
    let (_, reference_out) = reference();
    let d = tmp("kill");
    let (cache, out) = (d.join("cache"), d.join("out"));
    // Killed after the first dataset chunk.
    let o = smoke(&cache, &out, &[], Some("collect:1"));
    assert_eq!(
        o.status.code(),
        Some(137),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A partial file of a killed writer beside the finished chunk is never read as data.
    let data = cache.join("data");
    let chunk = std::fs::read_dir(&data)
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .path();
    let bytes = std::fs::read(&chunk).unwrap();
    let stale = data.join("hamlet-0001-0000000000000000.drvsimds.partial-4000000000");
    std::fs::write(&stale, &bytes[..bytes.len() / 2]).unwrap();
    if !benchmark::agents::AGENTS.is_empty() {
        let o = smoke(&cache, &out, &[], Some("train:1"));
        assert_eq!(
            o.status.code(),
            Some(137),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
    } else {
        sim::skip::skip("the kill-during-training case", "no agent is registered");
    }
    // Killed after the first, then the second, evaluation job.
    let o = smoke(&cache, &out, &[], Some("eval:1"));
    assert_eq!(
        o.status.code(),
        Some(137),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = smoke(&cache, &out, &[], Some("eval:2"));
    assert_eq!(
        o.status.code(),
        Some(137),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let err = ok(&smoke(&cache, &out, &[], None));
    assert!(err.contains("computed 0 chunk(s)"), "{err}");
    assert!(!stale.exists(), "the stale partial file is cleaned up");
    assert_eq!(
        read(&out.join("runs.jsonl")),
        read(&reference_out.join("runs.jsonl"))
    );
    // The last run only evaluated what the killed ones had not finished (1, then 2 more).
    let jobs = benchmark::leaderboard::job_list(
        &benchmark::preset::Preset::named("smoke").unwrap(),
        &benchmark::agents::agent_names(),
    )
    .len();
    assert!(
        err.contains(&format!("{} evaluation job(s)", jobs - 3)),
        "{err}"
    );
}

#[test]
fn shards_merge_to_the_single_run() {
    let (cache, reference_out) = reference();
    let d = tmp("shard");
    let parts: Vec<PathBuf> = (1..=2).map(|i| d.join(format!("part{i}"))).collect();
    for (i, p) in parts.iter().enumerate() {
        ok(&smoke(
            cache,
            p,
            &["--shard", &format!("{}/2", i + 1)],
            None,
        ));
        assert!(
            !p.join("leaderboard.md").exists(),
            "a shard writes rows, not tables"
        );
    }
    let merged = d.join("merged");
    let (p1, p2, m) = (
        parts[0].to_str().unwrap(),
        parts[1].to_str().unwrap(),
        merged.to_str().unwrap(),
    );
    ok(&bench(&["merge", p1, p2, "--into", m], None));
    assert_eq!(
        read(&merged.join("runs.jsonl")),
        read(&reference_out.join("runs.jsonl"))
    );
    assert_eq!(
        read(&merged.join("leaderboard.md")),
        read(&reference_out.join("leaderboard.md"))
    );
    assert_eq!(
        read(&merged.join("runs.csv")),
        read(&reference_out.join("runs.csv"))
    );
    assert_eq!(
        read(&merged.join("stats.json")),
        read(&reference_out.join("stats.json"))
    );
    assert!(
        std::fs::read(merged.join("stats.png")).unwrap()
            == std::fs::read(reference_out.join("stats.png")).unwrap(),
        "the merged stats.png differs from the single run's"
    );
    // The learning curves the shards drew, joined: those of the single run.
    for e in std::fs::read_dir(reference_out.join("curves")).unwrap() {
        let name = e.unwrap().file_name();
        assert!(
            std::fs::read(merged.join("curves").join(&name)).ok()
                == std::fs::read(reference_out.join("curves").join(&name)).ok(),
            "merged curves/{} differs from the single run's",
            name.to_string_lossy()
        );
    }
    let e = failed(&bench(&["merge", p1, p1, p2, "--into", m], None));
    assert!(e.contains("duplicate row"), "{e}");
    let e = failed(&bench(&["merge", p1, "--into", m], None));
    assert!(e.contains("missing"), "{e}");
    for bad in ["3/2", "0/2", "2", "a/b"] {
        let e = failed(&smoke(cache, &d.join("x"), &["--shard", bad], None));
        assert!(e.contains("--shard"), "{bad}: {e}");
    }
    let e = failed(&smoke(cache, &d.join("x"), &["--shard", "3/2"], None));
    assert!(e.contains("1..=2"), "{e}");
}

#[test]
fn damaged_dataset_files_get_their_own_errors() {
    let (cache, _) = reference();
    type Damage = fn(&mut Vec<u8>);
    let cases: [(&str, Damage, &str); 3] = [
        (
            "corrupt",
            |b| {
                let m = b.len() / 2;
                b[m] ^= 0x40
            },
            "corrupt: checksum",
        ),
        ("truncated", |b| b.truncate(b.len() * 2 / 3), "truncated"),
        (
            "version",
            |b| b[8..12].copy_from_slice(&(sim::dataset::FORMAT_VERSION + 1).to_le_bytes()),
            "format version",
        ),
    ];
    for (name, damage, expect) in cases {
        let d = tmp(&format!("damaged-{name}"));
        let data = d.join("cache/data");
        std::fs::create_dir_all(&data).unwrap();
        let mut victim = None;
        for e in std::fs::read_dir(cache.join("data")).unwrap().flatten() {
            let target = data.join(e.file_name());
            std::fs::copy(e.path(), &target).unwrap();
            if e.file_name().to_string_lossy().starts_with("hamlet-0000") {
                victim = Some(target);
            }
        }
        let victim = victim.expect("the first hamlet chunk");
        let mut bytes = std::fs::read(&victim).unwrap();
        damage(&mut bytes);
        std::fs::write(&victim, bytes).unwrap();
        let e = failed(&smoke(&d.join("cache"), &d.join("out"), &[], None));
        assert!(e.contains(expect), "{name}: {e}");
        assert!(
            e.contains(&victim.file_name().unwrap().to_string_lossy().to_string()),
            "{name}: the file is named: {e}"
        );
        assert!(e.contains("delete the file"), "{name}: {e}");
    }
}

#[test]
fn bad_presets_are_refused() {
    let d = tmp("preset");
    let text = include_str!("../../presets/smoke.toml").replace("[eval]", "[eval]\nseedz = 3");
    let f = d.join("mine.toml");
    std::fs::write(&f, text).unwrap();
    let e = failed(&bench(
        &[
            "--preset-file",
            f.to_str().unwrap(),
            "--cache-dir",
            d.to_str().unwrap(),
        ],
        None,
    ));
    assert!(e.contains("seedz") && e.contains("mine.toml"), "{e}");
    let e = failed(&bench(&["--preset", "nope"], None));
    assert!(
        e.contains("unknown preset 'nope'") && e.contains("smoke"),
        "{e}"
    );
}

#[test]
fn export_writes_arrays_python_can_read() {
    let (cache, _) = reference();
    let d = tmp("export");
    let (c, o) = (cache.to_str().unwrap(), d.join("arrays"));
    ok(&bench(
        &[
            "export",
            "--preset",
            "smoke",
            "--size",
            "64",
            "--out",
            o.to_str().unwrap(),
            "--cache-dir",
            c,
        ],
        None,
    ));
    for town in ["hamlet", "downtown"] {
        let bytes = std::fs::read(o.join(format!("{town}.safetensors"))).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let shape = |n: &str| st.tensor(n).unwrap().shape().to_vec();
        let starts = st.tensor("episode_starts").unwrap();
        let starts: Vec<i64> = starts
            .data()
            .chunks(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let (e, n) = (starts.len() - 1, *starts.last().unwrap() as usize);
        assert_eq!(e, 4, "{town}: the smoke preset's 4 episodes");
        assert_eq!(shape("bev"), vec![n + e, 15, 64, 64]);
        assert_eq!(shape("measurements"), vec![n + e, 6]);
        assert_eq!(shape("actions"), vec![n, 2]);
        assert_eq!(shape("rewards"), vec![n]);
        assert_eq!(shape("terminals"), vec![n]);
        assert_eq!(shape("timeouts"), vec![n]);
        assert_eq!(shape("state_starts"), vec![e + 1]);
    }
    let e = failed(&bench(
        &[
            "export",
            "--preset",
            "smoke",
            "--size",
            "100",
            "--out",
            "x",
            "--cache-dir",
            c,
        ],
        None,
    ));
    assert!(e.contains("64 or 192"), "{e}");
    // The arrays are ~95 MB; the other folders are small and kept for inspection.
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn the_readme_shows_the_python_that_ci_runs() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let readme = read(&root.join("README.md"));
    let snippet = read(&root.join("benchmark/python/read_export.py"));
    assert!(
        readme.contains(&snippet),
        "README.md must quote benchmark/python/read_export.py verbatim"
    );
    assert!(read(&root.join(".ci/run")).contains("benchmark/python/read_export.py"));
}

#[test]
fn perf_train_times_the_preset_s_own_step_and_planners() {
    // The smoke preset's data from the shared reference cache (collected there already).
    let (cache, _) = reference();
    let o = bench(
        &[
            "perf",
            "train",
            "--preset",
            "smoke",
            "--cache-dir",
            cache.to_str().unwrap(),
            "--pretrain-steps",
            "2",
            "--steps",
            "2",
            "--updates",
            "4",
            "--json",
        ],
        None,
    );
    ok(&o);
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
    assert_eq!(r["preset"], "smoke");
    // The smoke preset's encoder reads the speed only (measurement_inputs = [4, 5]).
    assert_eq!(
        r["pretrain_config"]["encoder"]["measurement_inputs"],
        serde_json::json!([4, 5]),
        "the pre-training measured is the preset's"
    );
    let p = &r["pretrain"];
    assert_eq!(p["steps"], 2);
    assert!(p["step_ms"].as_f64().unwrap() > 0.0, "{p}");
    assert!(r["encoder_micro"]["step_ms"].as_f64().unwrap() > 0.0);
    let ups = r["updates_per_sec"].as_object().unwrap();
    for agent in [
        "bc",
        "marwil",
        "cql",
        "iql",
        "iris_value",
        "opal_skills",
        "hsovp_skills",
    ] {
        assert!(ups[agent].as_f64().unwrap() > 0.0, "{agent}: {ups:?}");
    }
}

#[test]
fn the_revision_is_dirty_for_changed_code_but_not_for_changed_results() {
    // Outside the project's checkout, removed by its guard even when an assertion fails.
    let dir = sim::fuzzing::scratch_dir("revision");
    let git = |args: &[&str]| {
        let o = Command::new("git")
            .current_dir(&dir)
            .args(["-c", "user.name=t", "-c", "user.email=t@t"])
            .args(args)
            .output()
            .expect("git runs");
        assert!(o.status.success(), "git {args:?}: {}", failed(&o));
    };
    std::fs::create_dir_all(dir.join("results/default")).unwrap();
    std::fs::create_dir_all(dir.join("src")).unwrap();
    std::fs::write(dir.join("results/default/run.log"), "old").unwrap();
    std::fs::write(dir.join("src/lib.rs"), "// code").unwrap();
    git(&["init", "-q"]);
    git(&["add", "."]);
    git(&["commit", "-qm", "first"]);
    let clean = benchmark::leaderboard::git_revision_in(&dir);
    assert_eq!(clean.len(), 40, "{clean}");
    // The log redirected into results/ before the run starts leaves it clean, also when the
    // run is started from a subfolder.
    std::fs::write(dir.join("results/default/run.log"), "new").unwrap();
    assert_eq!(benchmark::leaderboard::git_revision_in(&dir), clean);
    assert_eq!(
        benchmark::leaderboard::git_revision_in(&dir.join("src")),
        clean
    );
    std::fs::write(dir.join("src/lib.rs"), "// changed").unwrap();
    assert_eq!(
        benchmark::leaderboard::git_revision_in(&dir),
        format!("{clean}-dirty")
    );
}

/// The seeds of the episodes of a BEV source.
fn episode_seeds(src: Option<&benchmark::datasource::DatasetSource>) -> Vec<u64> {
    src.map(|s| {
        (0..s.num_episodes())
            .map(|e| s.episode(e).meta.seed)
            .collect()
    })
    .unwrap_or_default()
}

#[test]
fn held_out_episodes_never_reach_a_training_source() {
    use benchmark::preset::Role;
    let (cache, _) = reference();
    let preset = benchmark::preset::Preset::named("smoke").unwrap();
    let share = preset.training.validation_share;
    assert!(share > 0.0, "the smoke preset holds episodes out");
    let cache = benchmark::cache::Cache::new(cache, true);
    let data = benchmark::leaderboard::collect_data(
        &preset,
        &cache,
        None,
        benchmark::progress::ProgressMode::Off,
    )
    .unwrap();
    for role in [Role::Train, Role::Skills, Role::Transfer] {
        let train = benchmark::roles::role_bev(&preset, &data, role);
        let held = benchmark::roles::role_validation_bev(&preset, &data, role);
        let (train, held) = (episode_seeds(train.as_ref()), episode_seeds(held.as_ref()));
        assert!(!held.is_empty(), "{role:?}: no episode held out");
        assert!(
            held.iter().all(|s| !train.contains(s)),
            "{role:?}: held-out episodes {held:?} in the training source {train:?}"
        );
        let mut all: Vec<u64> = data
            .iter()
            .filter(|d| d.role == role)
            .flat_map(|d| d.dataset.episodes.iter().map(|e| e.meta.seed))
            .collect();
        let mut both = [train.clone(), held.clone()].concat();
        all.sort_unstable();
        both.sort_unstable();
        assert_eq!(both, all, "{role:?}: the two parts are the whole data");
        for d in data.iter().filter(|d| d.role == role) {
            let n = d.dataset.episodes.len();
            let count = d.held_out.iter().filter(|&&h| h).count();
            assert_eq!(
                count,
                benchmark::split::held_out_count(n, share),
                "{}",
                d.label()
            );
            assert!(d
                .chunk_keys
                .iter()
                .any(|k| k.starts_with("validation-share:")));
        }
    }
    // What the planners train on (the frozen encoder's features of the training towns) has
    // exactly the training part's transitions.
    let src = benchmark::leaderboard::preset_training_source(
        &preset,
        &cache,
        benchmark::progress::ProgressMode::Off,
    )
    .unwrap();
    let steps: usize = data
        .iter()
        .filter(|d| d.role == Role::Train)
        .map(|d| d.training_part().transitions())
        .sum();
    assert_eq!(
        src.len(),
        steps,
        "the training source holds held-out transitions"
    );
}

#[test]
fn every_learner_logs_held_out_losses_and_the_budget_table_lists_them() {
    let (_, out) = reference();
    let runs = benchmark::curves::read_dir(out).unwrap();
    assert!(!runs.is_empty());
    for h in &runs {
        let names: Vec<&String> = h.points.iter().flat_map(|(_, m)| m.keys()).collect();
        assert!(
            names.iter().any(|n| benchmark::budgets::is_objective(n)),
            "{} seed {}: no held-out objective among {names:?}",
            h.agent,
            h.seed
        );
    }
    let md = read(&out.join(benchmark::budgets::FILE));
    for h in &runs {
        assert!(
            md.contains(&format!("| {} | `val_", h.agent)),
            "{} has no row in budgets.md:\n{md}",
            h.agent
        );
    }
}
