//! `results/<preset>/timings.json`: where a leaderboard run's wall time went, per stage (data,
//! encoder and features, training, evaluation per planner and table) and per training run,
//! with the CPU model and thread count it ran on. Training runs and evaluation jobs run side by
//! side (`benchmark::workers`): their own times overlap, and the stages `training (together)`
//! and `evaluation (together)` are the wall times. It also holds the run's CPU time and its
//! projection onto an 8-core machine ([`Projection`]). Written by every run; never compared
//! by tests (timings are not results).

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
    /// CPU time of the whole run, user + system, all threads [s].
    pub cpu_s: f64,
    /// The same run projected onto a machine with more cores (see [`Projection`]).
    pub projection: Option<Projection>,
    #[serde(skip)]
    start: Option<Instant>,
}

/// A run's wall time projected onto `cores` cores from its measured parts: the training
/// stage as the longest-first schedule of the measured training runs, one per core; the
/// evaluation stage scaled by threads / cores (its jobs are independent); every other stage
/// as measured (the data are cached or collected once, the encoder's pre-training uses two
/// threads at most). A per-run time measured with others beside it on a loaded machine is
/// longer than alone, so the projection errs high.
#[derive(Debug, Serialize)]
pub struct Projection {
    /// Cores of the projected machine.
    pub cores: usize,
    /// Projected wall time [s].
    pub total_s: f64,
    /// Projected training stage [s].
    pub training_s: f64,
    /// Projected evaluation stage [s].
    pub evaluation_s: f64,
}

/// The cores [`Timings::finish_json`] projects onto.
pub const PROJECTED_CORES: usize = 8;

/// The stage names the projection reads.
pub const TRAINING_STAGE: &str = "training (together)";
/// See [`TRAINING_STAGE`].
pub const EVALUATION_STAGE: &str = "evaluation (together)";

/// The makespan of `times` on `workers` workers, longest first, each to the least loaded.
pub fn longest_first_makespan(times: &[f64], workers: usize) -> f64 {
    let mut sorted = times.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let mut load = vec![0f64; workers.max(1)];
    for t in sorted {
        let i = (0..load.len())
            .min_by(|&a, &b| load[a].total_cmp(&load[b]))
            .unwrap_or(0);
        load[i] += t;
    }
    load.into_iter().fold(0.0, f64::max)
}

/// The training runs' times of a `timings.json` (`train <agent> seed <s>` → seconds); empty
/// when the file is missing or unreadable.
pub fn previous_run_times(path: &std::path::Path) -> Vec<(String, f64)> {
    #[derive(serde::Deserialize)]
    struct Runs {
        runs: Vec<(String, f64)>,
    }
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str::<Runs>(&t).ok())
        .map(|r| r.runs)
        .unwrap_or_default()
}

/// CPU time of this process so far, user + system, all threads [s].
pub fn process_cpu_seconds() -> f64 {
    // SAFETY: getrusage writes into the struct it is given and reads nothing else.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return 0.0;
    }
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    secs(u.ru_utime) + secs(u.ru_stime)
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
            cpu_s: 0.0,
            projection: None,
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

    /// The JSON text, with the total and the CPU time set to now and the projection onto
    /// [`PROJECTED_CORES`] cores made.
    pub fn finish_json(&mut self) -> serde_json::Result<String> {
        if let Some(t) = self.start {
            self.total_s = t.elapsed().as_secs_f64();
        }
        self.cpu_s = process_cpu_seconds();
        self.projection = Some(self.project(PROJECTED_CORES));
        Ok(serde_json::to_string_pretty(self)? + "\n")
    }

    /// This run on `cores` cores (see [`Projection`]).
    pub fn project(&self, cores: usize) -> Projection {
        let stage = |name: &str| {
            self.stages
                .iter()
                .find(|(n, _)| n == name)
                .map_or(0.0, |s| s.1)
        };
        let runs: Vec<f64> = self
            .runs
            .iter()
            .filter(|(n, _)| n.starts_with("train "))
            .map(|r| r.1)
            .collect();
        let training_s = longest_first_makespan(&runs, cores);
        let evaluation_s = stage(EVALUATION_STAGE) * self.threads as f64 / cores.max(1) as f64;
        let measured = stage(TRAINING_STAGE) + stage(EVALUATION_STAGE);
        // The stages besides the two: the whole run less the two, which also counts the time
        // between stages (writing results, statistics, charts).
        let rest = (self.total_s - measured).max(0.0);
        Projection {
            cores,
            total_s: rest + training_s + evaluation_s,
            training_s,
            evaluation_s,
        }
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
