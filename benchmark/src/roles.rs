//! What the runner serves an agent beyond the training towns' data: the data roles of
//! [`agent_core::DataNeeds`] and the cache of shared training stages.
//!
//! - **Roles.** A preset's towns have a role ([`Role`]): `train` (every planner's data),
//!   `skills` (the training towns with no background vehicles, for skill extraction) and
//!   `transfer` (the test town's data for the transfer rows). In the feature mode every role
//!   is encoded by the one frozen encoder pre-trained on the `train` role, so a skill model
//!   trained on the `skills` features reads the same feature its high level and the policy
//!   read. A row that needs a role the preset lacks is an error that names the role.
//! - **Stages.** [`CacheStages`] keeps shared stages (a skill model several rows reuse) as
//!   cache entries keyed by the stage's own key and the identity of the data every stage
//!   reads (the chunk keys of each role, the state input, the BEV size), written atomically;
//!   rows that ask for the same stage at once wait for the first to make it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};

use crate::agents::AGENTS;
use crate::cache::{self, Cache};
use crate::leaderboard::TownData;
use crate::preset::{Preset, Role};
use agent_core::{BatchSource, DataNeeds, Featuriser, StageStore};

/// The data roles an agent reads ([`agent_core::Algorithm::needs`]) with its preset config.
pub fn agent_needs(preset: &Preset, agent: &str) -> Result<DataNeeds> {
    let (_, factory) = AGENTS
        .iter()
        .find(|(n, _)| *n == agent)
        .with_context(|| format!("agent '{agent}' is not registered"))?;
    Ok(factory(&preset.agent_table(agent))
        .with_context(|| format!("configuring agent '{agent}'"))?
        .needs())
}

/// The chunk keys of the towns of `role` (part of the training keys of the rows that read
/// them).
pub fn role_keys(data: &[TownData], role: Role) -> Vec<(&str, &Vec<String>)> {
    data.iter()
        .filter(|d| d.role == role)
        .map(|d| (d.town.as_str(), &d.chunk_keys))
        .collect()
}

/// The BEV source over the training episodes of the towns of `role` (the held-out ones
/// left out), at the preset's size (`None` when the preset has no such town).
pub fn role_bev(
    preset: &Preset,
    data: &[TownData],
    role: Role,
) -> Option<crate::datasource::DatasetSource> {
    role_part_bev(preset, data, role, false)
}

/// The BEV source over the held-out episodes of the towns of `role` (`None` when the preset
/// has no such town or holds none of its episodes out).
pub fn role_validation_bev(
    preset: &Preset,
    data: &[TownData],
    role: Role,
) -> Option<crate::datasource::DatasetSource> {
    role_part_bev(preset, data, role, true)
}

/// The BEV source over the towns of `role`, their training (`held = false`) or held-out
/// episodes; `None` when that part is empty.
fn role_part_bev(
    preset: &Preset,
    data: &[TownData],
    role: Role,
    held: bool,
) -> Option<crate::datasource::DatasetSource> {
    let parts: Vec<_> = data
        .iter()
        .filter(|d| d.role == role)
        .map(|d| {
            let part = if held {
                d.validation_part()
            } else {
                d.training_part()
            };
            (d.graph.clone(), part)
        })
        .filter(|(_, p)| !p.episodes.is_empty())
        .collect();
    (!parts.is_empty())
        .then(|| crate::datasource::DatasetSource::new(parts, sim::BevConfig::new(preset.bev_size)))
}

/// The sources of one run: the training towns' and, when some row needs them, the skills and
/// transfer roles'.
pub struct Sources {
    /// The training towns' data (features or rasters).
    pub train: Box<dyn BatchSource>,
    /// The traffic-free skill data.
    pub skills: Option<Box<dyn BatchSource>>,
    /// The test town's transfer data.
    pub transfer: Option<Box<dyn BatchSource>>,
    /// The held-out episodes of each of the three ([`crate::split`]), where there are some.
    pub validation: HeldOutSources,
}

/// The held-out episodes of each role's source, in the same state input.
#[derive(Default)]
pub struct HeldOutSources {
    /// The training towns' held-out episodes.
    pub train: Option<Box<dyn BatchSource>>,
    /// The skill data's.
    pub skills: Option<Box<dyn BatchSource>>,
    /// The transfer data's.
    pub transfer: Option<Box<dyn BatchSource>>,
}

impl Sources {
    /// Adds the `role` source when `wanted` and the preset has it: the rasters themselves, or
    /// their features through `featuriser` (the training source's frozen encoder); its
    /// training episodes, or with `held` its held-out ones.
    pub fn role_source(
        preset: &Preset,
        data: &[TownData],
        role: Role,
        held: bool,
        featuriser: Option<&Featuriser>,
        bars: &crate::progress::Bars,
    ) -> Result<Option<Box<dyn BatchSource>>> {
        let Some(bev) = role_part_bev(preset, data, role, held) else {
            return Ok(None);
        };
        let part = if held { ", held out" } else { "" };
        Ok(Some(match featuriser {
            None => Box::new(bev),
            Some(f) => Box::new(crate::leaderboard::encode_features(
                &bev,
                f.clone(),
                bars,
                &format!(" ({role:?} data{part})"),
                &format!("the {role:?} data{part}"),
            )?),
        }))
    }

    /// What `agent` trains on, with `stages`: an error names a role the preset lacks.
    pub fn training_data<'a>(
        &'a self,
        agent: &str,
        needs: DataNeeds,
        stages: &'a dyn StageStore,
    ) -> Result<agent_core::TrainingData<'a>> {
        let main = if needs.transfer {
            self.transfer.as_deref().with_context(|| {
                format!("agent '{agent}' trains on the test town's data: the preset needs a town with role = \"transfer\"")
            })?
        } else {
            self.train.as_ref()
        };
        let skills = if needs.skills {
            Some(self.skills.as_deref().with_context(|| {
                format!("agent '{agent}' extracts skills from traffic-free data: the preset needs towns with role = \"skills\"")
            })?)
        } else {
            None
        };
        let v = &self.validation;
        Ok(agent_core::TrainingData {
            main,
            train: self.train.as_ref(),
            skills,
            stages,
            validation: agent_core::HeldOut {
                main: if needs.transfer {
                    v.transfer.as_deref()
                } else {
                    v.train.as_deref()
                },
                train: v.train.as_deref(),
                skills: v.skills.as_deref().filter(|_| needs.skills),
            },
        })
    }
}

/// Shared stages as cache entries (see the module docs).
pub struct CacheStages {
    cache: Cache,
    context: serde_json::Value,
    locks: Mutex<HashMap<PathBuf, Arc<Mutex<()>>>>,
    made: Mutex<Vec<(String, f64)>>,
}

impl CacheStages {
    /// Stages in `cache`, their keys extended by `context` (what identifies the data).
    pub fn new(cache: &Cache, context: serde_json::Value) -> Self {
        Self {
            cache: cache.clone(),
            context,
            locks: Mutex::new(HashMap::new()),
            made: Mutex::new(Vec::new()),
        }
    }

    /// The stages this store made (folder name, seconds), in order.
    pub fn made(&self) -> Vec<(String, f64)> {
        self.made.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

impl StageStore for CacheStages {
    fn get_or_make(
        &self,
        name: &str,
        key: &serde_json::Value,
        make: &mut dyn FnMut(&Path) -> Result<()>,
    ) -> Result<PathBuf> {
        let digest = cache::key(
            "stage",
            &serde_json::json!({ "name": name, "key": key, "data": self.context }),
        );
        let dir = self.cache.path("train", &format!("{name}-{digest}"));
        let lock = self
            .locks
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(dir.clone())
            .or_default()
            .clone();
        let _held = lock.lock().unwrap_or_else(|e| e.into_inner());
        if self.cache.hit(&dir) {
            return Ok(dir);
        }
        let t0 = std::time::Instant::now();
        cache::write_dir_atomic(&dir, |tmp| make(tmp))
            .with_context(|| format!("making the shared stage {}", dir.display()))?;
        self.made.lock().unwrap_or_else(|e| e.into_inner()).push((
            dir.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            t0.elapsed().as_secs_f64(),
        ));
        Ok(dir)
    }
}

/// A stage store for runs that have none (flat planners trained outside a leaderboard run):
/// asking it for a stage is an error.
pub struct NoStages;

impl StageStore for NoStages {
    fn get_or_make(
        &self,
        name: &str,
        _key: &serde_json::Value,
        _make: &mut dyn FnMut(&Path) -> Result<()>,
    ) -> Result<PathBuf> {
        anyhow::bail!(
            "stage '{name}': this training has no stage cache (run it through the leaderboard)"
        )
    }
}
