//! Fuzzed checkpoint readers: a saved encoder (`encoder.json` + `encoder.safetensors`) and a
//! whole flat-policy checkpoint (`config.json`, `policy.safetensors`, `encoder/`).
//!
//! A checkpoint is a cache entry the evaluation loads back, possibly damaged, cut short or
//! written by another build. Loading must then fail with an error naming the file and the
//! key or tensor, never panic, hang, build a network of the size a corrupt config asks for
//! (the weight files bound it), or accept non-finite weights. Each case mutates one file of a
//! real checkpoint saved here (JSON keys deleted, duplicated, retyped, set to 2^63 or NaN;
//! safetensors headers with other shapes, offsets, dtypes or lengths; NaN in the data; files
//! deleted, emptied or cut) with `sim::fuzzing`, and an accepted checkpoint must act.
//! `FUZZ_CASES=100000` runs 50× the default cases; `FUZZ_ONLY=<case>` one case.

use std::path::Path;

use agent_core::candle_core::{Device, Module};
use agent_core::candle_nn::VarMap;
use agent_core::testing::{bev_task, tiny_encoder};
use agent_core::{
    agent_rng, load_flat_policy, Activation, Featuriser, FlatPolicy, HeadFn, LearnedPolicy, Mlp,
    Normaliser, Observation, ParamBuilder,
};
use serde::{Deserialize, Serialize};
use sim::fuzzing::{self, cases, scratch_dir, Files, Verdict};

#[global_allocator]
static ALLOC: fuzzing::TrackingAlloc = fuzzing::TrackingAlloc;

/// The config of the test planner: an MLP head on the encoder's features.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct HeadConfig {
    hidden: Vec<usize>,
    lr: f64,
    steps: usize,
}

fn head(cfg: &HeadConfig, pb: &ParamBuilder, fdim: usize) -> anyhow::Result<HeadFn> {
    let mlp = Mlp::new(&pb.pp("actor"), fdim, &cfg.hidden, 2, Activation::Relu)?;
    Ok(Box::new(move |f| mlp.forward(f)?.tanh()))
}

fn featuriser() -> Featuriser {
    let n = Normaliser {
        mean: vec![0.5, -0.1],
        std: vec![0.3, 1.2],
    };
    Featuriser::new(&tiny_encoder(), n, 3).expect("the tiny encoder builds")
}

/// A saved checkpoint of the test planner in `dir`.
fn save_policy(dir: &Path) -> HeadConfig {
    let cfg = HeadConfig {
        hidden: vec![16, 16],
        lr: 1e-4,
        steps: 10,
    };
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(5), &Device::Cpu);
    let f = featuriser();
    let h = head(&cfg, &pb, f.feature_dim()).unwrap();
    let p = FlatPolicy::new("test", f, vm, h, serde_json::to_value(&cfg).unwrap());
    p.save(dir).unwrap();
    cfg
}

/// Observations of the tiny encoder's raster task.
fn observations() -> Vec<Observation> {
    let task = bev_task();
    let (probe, _) = task.probe(9, 3);
    task.observations(&probe, 3)
}

/// Where a checkpoint error may point: a key (by the line of `config.json`), a tensor, a
/// variable, a JSON position, the normaliser, the encoder config, or the file itself.
const LOCATORS: &[&str] = &[
    "line ",
    "tensor",
    "variable ",
    "normaliser",
    "encoder config",
    "reading ",
    "loading ",
    "building ",
    "parsing ",
];

/// The full error chain of `e` must name one of `files` (the checkpoint's files, by path)
/// and where in it.
fn check_error(e: &anyhow::Error, files: &[String]) -> Result<Verdict, String> {
    let msg = format!("{e:#}");
    if std::env::var("FUZZ_VERBOSE").is_ok_and(|v| v == "2") {
        eprintln!("    rejected: {}", msg.replace('\n', " "));
    }
    match files.iter().find(|f| msg.contains(f.as_str())) {
        Some(f) => fuzzing::named_error(&msg, f, LOCATORS),
        None => Err(format!(
            "the error names none of the checkpoint's files: {msg}"
        )),
    }
}

const ENCODER_FILES: &[&str] = &["encoder.json", "encoder.safetensors"];

#[test]
fn fuzz_saved_encoders() {
    let seed_dir = scratch_dir("agent-encoder-seed");
    featuriser().save(&seed_dir).unwrap();
    let seed = Files::read(&seed_dir, ENCODER_FILES);
    let obs = observations();
    fuzzing::run_on_folder(
        "checkpoint-encoder",
        cases(2000),
        &seed,
        scratch_dir("agent-encoder"),
        move |work, files| {
            match Featuriser::load(work) {
                Ok(f) => {
                    // Accepted: it encodes (the values may be anything finite weights give).
                    f.encode_observations(&obs)
                        .map_err(|e| format!("an accepted encoder does not encode: {e}"))?;
                    Ok(Verdict::Accepted)
                }
                Err(e) => check_error(&e, files),
            }
        },
    );
}

const POLICY_FILES: &[&str] = &[
    "config.json",
    "policy.safetensors",
    "encoder/encoder.json",
    "encoder/encoder.safetensors",
];

#[test]
fn fuzz_policy_checkpoints() {
    let seed_dir = scratch_dir("agent-policy-seed");
    save_policy(&seed_dir);
    let seed = Files::read(&seed_dir, POLICY_FILES);
    assert!(seed.0.iter().all(|(_, c)| c.is_some()), "the seed is whole");
    let obs = observations();
    fuzzing::run_on_folder(
        "checkpoint-policy",
        cases(2000),
        &seed,
        scratch_dir("agent-policy"),
        move |work, files| match load_flat_policy::<HeadConfig>("test", work, head) {
            Ok(mut p) => {
                let a = p
                    .act_batch(&obs)
                    .map_err(|e| format!("an accepted policy does not act: {e}"))?;
                if a.len() != obs.len() {
                    return Err(format!(
                        "{} actions for {} observations",
                        a.len(),
                        obs.len()
                    ));
                }
                Ok(Verdict::Accepted)
            }
            Err(e) => check_error(&e, files),
        },
    );
}

// ---- Regressions: one test per bug the fuzzers found ---------------------------------------

/// A checkpoint folder for a regression test: the seed with one file replaced.
fn checkpoint_with(name: &str, file: &str, content: &[u8]) -> fuzzing::ScratchDir {
    let dir = scratch_dir(name);
    save_policy(&dir);
    std::fs::write(dir.join(file), content).unwrap();
    dir
}

/// `"hidden": [4294967296, 16]` in `config.json` built a 32 × 2^32 layer (a 512 GB
/// allocation, an abort) before the weights were even read.
#[test]
fn regression_huge_layers_in_a_config_are_refused_before_allocating() {
    let dir = scratch_dir("agent-regression-hidden");
    save_policy(&dir);
    let cfg = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let cfg = cfg.replacen("16,", "4294967296,", 1);
    std::fs::write(dir.join("config.json"), cfg).unwrap();
    let e = format!(
        "{:#}",
        load_flat_policy::<HeadConfig>("test", &dir, head)
            .err()
            .unwrap()
    );
    assert!(
        e.contains("config.json") && e.contains("policy.safetensors") && e.contains("actor.l0"),
        "{e}"
    );
    // The same for the encoder: `feature = 2^20` (within the width limit, 50 M values).
    let dir = scratch_dir("agent-regression-feature");
    featuriser().save(&dir).unwrap();
    let text = std::fs::read_to_string(dir.join("encoder.json")).unwrap();
    let text = text.replacen("\"feature\": 32", "\"feature\": 1048576", 1);
    assert!(text.contains("1048576"));
    std::fs::write(dir.join("encoder.json"), text).unwrap();
    let e = format!("{:#}", Featuriser::load(&dir).err().unwrap());
    assert!(e.contains("encoder.json") && e.contains("variable"), "{e}");
}

/// An encoder config is read before any weight and sizes everything: `"patch": 2^63` made
/// `patch · 2^levels` wrap to 0 (a division by zero in the token layout), `"size": 2^20` sized
/// the layout's token table (2.7 · 10^11 bytes), a width of 0 made a layer whose
/// initialisation panicked, `"channels": 2^62` overflowed the stem's input width.
#[test]
fn regression_encoder_shapes_are_checked() {
    for (from, to, key) in [
        ("\"patch\": 4", "\"patch\": 9223372036854775808", "patch"),
        ("\"size\": 16", "\"size\": 1048576", "size"),
        ("\"widths\": [", "\"widths\": [0, ", "widths"),
        (
            "\"channels\": 3",
            "\"channels\": 4611686018427387904",
            "channels",
        ),
    ] {
        let dir = scratch_dir("agent-regression-shapes");
        featuriser().save(&dir).unwrap();
        let text = std::fs::read_to_string(dir.join("encoder.json")).unwrap();
        let text = text.replace(char::is_whitespace, "");
        let from = from.replace(' ', "");
        assert!(text.contains(&from), "{from} in {text}");
        std::fs::write(
            dir.join("encoder.json"),
            text.replacen(&from, &to.replace(' ', ""), 1),
        )
        .unwrap();
        let e = format!("{:#}", Featuriser::load(&dir).err().unwrap());
        assert!(
            e.contains("encoder.json") && e.contains(&format!("encoder config: {key}")),
            "{e}"
        );
    }
}

/// A normaliser with fewer stds than means left dimensions unnormalised (`zip` stopped
/// early); a NaN or zero std made every feature NaN or infinite.
#[test]
fn regression_normaliser_is_checked() {
    for (std, needle) in [
        ("[0.3]", "1 stds"),
        ("[0.3, 0.0]", "std[1]"),
        ("[0.3, -1.0]", "std[1]"),
    ] {
        let dir = scratch_dir("agent-regression-normaliser");
        featuriser().save(&dir).unwrap();
        let text = std::fs::read_to_string(dir.join("encoder.json")).unwrap();
        let text = text.replace(char::is_whitespace, "");
        let text = text.replacen("\"std\":[0.3,1.2]", &format!("\"std\":{std}"), 1);
        std::fs::write(dir.join("encoder.json"), text).unwrap();
        let e = format!("{:#}", Featuriser::load(&dir).err().unwrap());
        assert!(
            e.contains("encoder.json: normaliser") && e.contains(needle),
            "{e}"
        );
    }
}

/// A NaN in the weights (a flipped bit) loaded silently: every action was NaN.
#[test]
fn regression_non_finite_weights_are_refused() {
    let dir = scratch_dir("agent-regression-nan");
    save_policy(&dir);
    let mut bytes = std::fs::read(dir.join("policy.safetensors")).unwrap();
    let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let at = 8 + header + 8;
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let dir = checkpoint_with("agent-regression-nan2", "policy.safetensors", &bytes);
    let e = format!(
        "{:#}",
        load_flat_policy::<HeadConfig>("test", &dir, head)
            .err()
            .unwrap()
    );
    assert!(
        e.contains("policy.safetensors") && e.contains("tensor 'actor.") && e.contains("NaN"),
        "{e}"
    );
}

/// serde_json's "invalid type: string \"x\", expected usize at line 3 column 13" named no
/// key; the error now quotes the line.
#[test]
fn regression_config_errors_quote_the_key() {
    let dir = scratch_dir("agent-regression-key");
    save_policy(&dir);
    let cfg = std::fs::read_to_string(dir.join("config.json")).unwrap();
    std::fs::write(
        dir.join("config.json"),
        cfg.replace("\"steps\": 10", "\"steps\": \"x\""),
    )
    .unwrap();
    let e = format!(
        "{:#}",
        load_flat_policy::<HeadConfig>("test", &dir, head)
            .err()
            .unwrap()
    );
    assert!(
        e.contains("config.json") && e.contains("\"steps\": \"x\""),
        "{e}"
    );
}

/// `"hidden": [16, 0]` made a layer of 0 inputs whose U(±1/√0) initialisation panicked in
/// `rand` ("NonFinite") instead of failing: when loading a checkpoint and when training.
#[test]
fn regression_zero_width_layers_are_errors() {
    let dir = scratch_dir("agent-regression-zero");
    save_policy(&dir);
    let cfg = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let cfg = cfg
        .replace(char::is_whitespace, "")
        .replace("[16,16]", "[16,0]");
    std::fs::write(dir.join("config.json"), cfg).unwrap();
    let e = format!(
        "{:#}",
        load_flat_policy::<HeadConfig>("test", &dir, head)
            .err()
            .unwrap()
    );
    assert!(
        e.contains("config.json") && e.contains("layer actor.l1"),
        "{e}"
    );
    let vm = VarMap::new();
    let pb = ParamBuilder::new(&vm, agent_rng(1), &Device::Cpu);
    assert!(Mlp::new(&pb, 8, &[0], 2, Activation::Relu).is_err());
    assert!(pb
        .get(&[2], "x", agent_core::Init::Uniform(f32::INFINITY))
        .is_err());
    assert!(pb.get(&[2], "y", agent_core::Init::Uniform(-1.0)).is_err());
}
