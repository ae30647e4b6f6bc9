//! Computes the code version that keys the pipeline's cache (see `benchmark::cache`).
//!
//! Every cached result (a dataset chunk, a trained policy, an evaluation job) is a function of
//! its inputs *and of the code that made it*. Rather than trusting people to bump a version
//! constant, the build digests the sources that can change a result — `sim`, `maps`, every
//! crate under `agents/`, this crate's `src/` and the lock file — into `CODE_VERSION`. Any
//! edit there (a comment included: over-invalidation is safe, staleness is not) gives new
//! cache keys, so a result from older code is never reused. Tests, examples and docs are
//! left out: they cannot change a result.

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
    // FNV-1a 64 over (relative path, length, bytes) of every file, in path order.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |b: &[u8]| {
        for &x in b {
            h ^= x as u64;
            h = h.wrapping_mul(0x100_0000_01b3);
        }
    };
    for p in &all {
        let rel = p.strip_prefix(&root).unwrap_or(p);
        let bytes = std::fs::read(p).unwrap_or_default();
        feed(rel.to_string_lossy().replace('\\', "/").as_bytes());
        feed(&(bytes.len() as u64).to_le_bytes());
        feed(&bytes);
    }
    println!("cargo:rustc-env=BENCHMARK_CODE_VERSION={h:016x}");
    println!("cargo:rustc-env=BENCHMARK_CODE_FILES={}", all.len());
}
