//! Computes the code version that keys the pipeline's cache (see `benchmark::cache`).
//!
//! Every cached result (a dataset chunk, a trained policy, an evaluation job) is a function of
//! its inputs *and of the code that made it*. Rather than trusting people to bump a version
//! constant, the build digests the sources that can change a result — `sim`, `maps`, every
//! crate under `agents/`, the patched dependencies in `vendor/`, this crate's `src/` and the
//! lock file — into `CODE_VERSION`. Any
//! edit there (a comment included: over-invalidation is safe, staleness is not) gives new
//! cache keys, so a result from older code is never reused. Tests, examples and docs are
//! left out: they cannot change a result.
//!
//! A second digest, `DATA_CODE_VERSION`, covers only what the expert's datasets depend on:
//! `sim`, `maps`, this crate's `collect.rs` and `preset.rs` (the collection code and the
//! preset types it reads) and the manifests. Editing an agent, the leaderboard or the tables
//! re-trains and re-evaluates as needed but does not re-collect the data.

use std::path::{Path, PathBuf};

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || name == "target" || name == "tests" || name == "examples" {
            continue;
        }
        if p.is_dir() {
            files(&p, out);
        } else if name.ends_with(".rs") || name.ends_with(".toml") || name.ends_with(".lock") {
            out.push(p);
        }
    }
}

/// FNV-1a 64 over (relative path, length, bytes) of every file, in path order.
fn digest(root: &Path, all: &[PathBuf]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |b: &[u8]| {
        for &x in b {
            h ^= x as u64;
            h = h.wrapping_mul(0x100_0000_01b3);
        }
    };
    for p in all {
        let rel = p.strip_prefix(root).unwrap_or(p);
        let bytes = std::fs::read(p).unwrap_or_default();
        feed(rel.to_string_lossy().replace('\\', "/").as_bytes());
        feed(&(bytes.len() as u64).to_le_bytes());
        feed(&bytes);
    }
    h
}

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let root = manifest
        .parent()
        .expect("benchmark lies in the workspace")
        .to_path_buf();
    let roots = [
        root.join("sim"),
        root.join("maps"),
        root.join("agents"),
        // Patched dependencies (the matmul blocking that fixes training's bits).
        root.join("vendor"),
        manifest.join("src"),
        manifest.join("Cargo.toml"),
        root.join("Cargo.lock"),
        root.join("Cargo.toml"),
    ];
    let mut all = Vec::new();
    for r in &roots {
        println!("cargo:rerun-if-changed={}", r.display());
        if r.is_dir() {
            files(r, &mut all);
        } else if r.exists() {
            all.push(r.clone());
        }
    }
    all.sort();
    // The data chunks' sources: the simulator, the maps, the collection code and the preset
    // types it reads, and the manifests.
    let src = manifest.join("src");
    let data_src = [src.join("collect.rs"), src.join("preset.rs")];
    let data: Vec<PathBuf> = all
        .iter()
        .filter(|p| {
            p.starts_with(root.join("sim"))
                || p.starts_with(root.join("maps"))
                || data_src.contains(p)
                || !p.starts_with(&src)
                    && !p.starts_with(root.join("agents"))
                    && !p.starts_with(root.join("vendor"))
        })
        .cloned()
        .collect();
    println!(
        "cargo:rustc-env=BENCHMARK_CODE_VERSION={:016x}",
        digest(&root, &all)
    );
    println!(
        "cargo:rustc-env=BENCHMARK_DATA_CODE_VERSION={:016x}",
        digest(&root, &data)
    );
    println!("cargo:rustc-env=BENCHMARK_CODE_FILES={}", all.len());
}
