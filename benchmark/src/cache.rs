//! The stage cache: every finished unit of work (a dataset chunk, a training run, an
//! evaluation job) is a file or folder under `cache/` (git-ignored), named by a hash of its
//! inputs and of the code version, written atomically and reused.
//!
//! **Keys.** A key is the FNV-1a 64 digest of the stage name, [`CODE_VERSION`] and the JSON of
//! everything the unit depends on (its part of the preset, the keys of the units it reads).
//! The code version is a digest of the sources that can change a result (`sim`, `maps`,
//! `agents`, `benchmark/src`, the lock file), computed by `benchmark/build.rs` at build time;
//! dataset chunks use [`DATA_CODE_VERSION`], the digest of what collection depends on only
//! (`sim`, `maps`, `collect.rs`, `preset.rs`, the manifests).
//! An explicit version constant would be cheaper to keep stable across harmless edits, but it
//! relies on someone remembering to bump it; a stale cached result that silently survives a
//! physics fix is the worse failure, so the build hashes the sources and any change there
//! starts from fresh keys (old entries are left on disk; delete `cache/` to reclaim space).
//!
//! **Atomicity.** A file is written to `NAME.partial-PID` and renamed onto its final name; a
//! folder is filled as `NAME.partial-PID/` and renamed. A rename within one file system is
//! atomic, so a run killed at any moment leaves either the whole entry or none under the final
//! name; leftover `.partial-*` entries are never read (and are cleaned up when seen).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Serialize;
use sim::rng::Digest;

/// The stage name of dataset chunks.
pub const DATA_STAGE: &str = "data";

/// The code version: a digest of the result-relevant sources, computed by `build.rs`.
pub const CODE_VERSION: &str = env!("BENCHMARK_CODE_VERSION");

/// The code version of the expert's datasets: a digest of the sources collection depends on
/// (`sim`, `maps`, `collect.rs`, `preset.rs`, the manifests), so an agent edit does not
/// re-collect them.
pub const DATA_CODE_VERSION: &str = env!("BENCHMARK_DATA_CODE_VERSION");

/// The key of a unit of `stage` with `inputs`: 16 hex digits. Data chunks are keyed with
/// [`DATA_CODE_VERSION`], every other stage with [`CODE_VERSION`].
pub fn key<T: Serialize>(stage: &str, inputs: &T) -> String {
    let json = serde_json::to_string(inputs).expect("cache inputs serialise");
    let version = if stage == DATA_STAGE {
        DATA_CODE_VERSION
    } else {
        CODE_VERSION
    };
    let mut d = Digest::default();
    d.bytes(stage.as_bytes());
    d.bytes(&[0]);
    d.bytes(version.as_bytes());
    d.bytes(&[0]);
    d.bytes(json.as_bytes());
    format!("{:016x}", d.0)
}

/// A cache folder (or none, with `--no-cache`: every lookup misses, results are still written
/// to a throw-away folder so that stages read them back the same way).
#[derive(Clone, Debug)]
pub struct Cache {
    root: PathBuf,
    enabled: bool,
}

impl Cache {
    /// The cache at `root`; `enabled = false` never reuses an entry.
    pub fn new(root: &Path, enabled: bool) -> Self {
        Self {
            root: root.to_path_buf(),
            enabled,
        }
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Whether entries are reused.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// The path of entry `name` of `stage` (`stage/name`).
    pub fn path(&self, stage: &str, name: &str) -> PathBuf {
        self.root.join(stage).join(name)
    }

    /// Whether a finished entry exists and may be reused.
    pub fn hit(&self, path: &Path) -> bool {
        self.enabled && path.exists()
    }
}

fn partial_name(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .expect("an entry has a name")
        .to_os_string();
    name.push(format!(".partial-{}", std::process::id()));
    path.with_file_name(name)
}

/// Writes `bytes` to `path` atomically (temporary file, then rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let tmp = partial_name(path);
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} into place", path.display()))?;
    Ok(())
}

/// Fills a folder atomically: `fill` writes into a temporary folder, which is then renamed to
/// `path` (replacing an old entry of the same name).
pub fn write_dir_atomic(path: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let tmp = partial_name(path);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).ok();
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    fill(&tmp)?;
    if path.exists() {
        std::fs::remove_dir_all(path)
            .with_context(|| format!("cannot replace {}", path.display()))?;
    }
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} into place", path.display()))?;
    Ok(())
}

/// Removes `.partial-*` leftovers of killed runs in `dir` (entries of live processes are
/// left alone: only those whose process id is not running).
pub fn clean_partials(dir: &Path) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.rsplit_once(".partial-").map(|(_, p)| p.to_string()) else {
            continue;
        };
        let alive = pid
            .parse::<u32>()
            .is_ok_and(|p| Path::new(&format!("/proc/{p}")).exists());
        if !alive {
            let p = e.path();
            if p.is_dir() {
                std::fs::remove_dir_all(&p).ok();
            } else {
                std::fs::remove_file(&p).ok();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_depend_on_stage_and_inputs() {
        assert_eq!(key("a", &1), key("a", &1));
        assert_ne!(key("a", &1), key("b", &1));
        assert_ne!(key("a", &1), key("a", &2));
        assert_eq!(key("a", &1).len(), 16);
    }

    #[test]
    fn atomic_writes_leave_only_whole_entries() {
        let dir = std::env::temp_dir().join(format!("bench-cache-test-{}", std::process::id()));
        let f = dir.join("x.json");
        write_atomic(&f, b"hello").unwrap();
        assert_eq!(std::fs::read(&f).unwrap(), b"hello");
        let d = dir.join("run");
        write_dir_atomic(&d, |tmp| Ok(std::fs::write(tmp.join("w"), b"1")?)).unwrap();
        assert!(d.join("w").exists());
        // A failing fill leaves nothing under the final name.
        let d2 = dir.join("run2");
        assert!(write_dir_atomic(&d2, |_| anyhow::bail!("killed")).is_err());
        assert!(!d2.exists());
        // A leftover of a dead process is cleaned.
        let stale = dir.join("y.json.partial-4000000000");
        std::fs::write(&stale, b"half").unwrap();
        clean_partials(&dir);
        assert!(!stale.exists());
        std::fs::remove_dir_all(&dir).ok();
    }
}
