//! `results/<preset>/timings.json`: where a leaderboard run's wall time went, per stage (data,
//! encoder and features, training, evaluation per planner and table) and per training run,
//! with the CPU model and thread count it ran on. Training runs and evaluation jobs run side by
//! side (`benchmark::workers`): their own times overlap, and the stages `training (together)`
//! and `evaluation (together)` are the wall times. Written by every run; never compared by
//! tests (timings are not results).

use std::time::Instant;

use serde::Serialize;

/// The wall times of one run.
#[derive(Debug, Serialize)]
pub struct Timings {
    /// The CPU model (`/proc/cpuinfo`'s `model name`, or "unknown").
    pub cpu: String,
    /// Worker threads (rayon's pool).
    pub threads: usize,
    /// Stages in the order they ran: (name, seconds).
    pub stages: Vec<(String, f64)>,
    /// Training runs and shared stages, each on one worker: (name, seconds).
    pub runs: Vec<(String, f64)>,
    /// The whole run [s].
    pub total_s: f64,
    #[serde(skip)]
    start: Option<Instant>,
}

impl Timings {
    /// Starts the clock.
    pub fn start() -> Self {
        Self {
            cpu: cpu_model(),
            threads: rayon::current_num_threads(),
            stages: Vec::new(),
            runs: Vec::new(),
            total_s: 0.0,
            start: Some(Instant::now()),
        }
    }

    /// Records stage `name` as lasting from `since` until now.
    pub fn stage(&mut self, name: &str, since: Instant) {
        self.stages
            .push((name.to_string(), since.elapsed().as_secs_f64()));
    }

    /// Adds `seconds` to stage `name` (created at the end if new).
    pub fn add(&mut self, name: &str, seconds: f64) {
        match self.stages.iter_mut().find(|(n, _)| n == name) {
            Some((_, s)) => *s += seconds,
            None => self.stages.push((name.to_string(), seconds)),
        }
    }

    /// Records training run (or stage) `name`.
    pub fn run(&mut self, name: &str, seconds: f64) {
        self.runs.push((name.to_string(), seconds));
    }

    /// The JSON text, with the total set to now.
    pub fn finish_json(&mut self) -> serde_json::Result<String> {
        if let Some(t) = self.start {
            self.total_s = t.elapsed().as_secs_f64();
        }
        Ok(serde_json::to_string_pretty(self)? + "\n")
    }
}

/// The CPU model of this machine.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}
