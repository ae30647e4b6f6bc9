//! Progress of the long stages: bars on a terminal, plain lines in a log.
//!
//! On a terminal every stage draws an `indicatif` bar. Those bars hide when stderr is a file
//! or a pipe (a Slurm job, CI, `2>log`), which left a 12-minute encoder pre-training without a
//! single line. [`ProgressMode::Lines`] keeps the bars' state (position, rate, ETA, all from
//! indicatif) but prints it as one line per stage every [`LINE_INTERVAL`] and at every tenth of
//! the stage, plus a line when it ends, so a log shows where a run is and how long is left.
//!
//! A training run's bar goes through phases (OPAL: the skill model, then the high level), each
//! counting its own updates from zero, and names the phase in its message. The rate and the
//! ETA of a line are those of the current phase, measured from the first time the reporter saw
//! its message; the elapsed time is the stage's. (Measured from the stage's start, the
//! high level of OPAL's first default run read 13.9 updates/s when it ran at ~90, with an ETA
//! of 19 min for 2 min of work: the skill stage's 4 minutes counted as the high level's.)

use std::io::Write;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Seconds between two progress lines of a running stage (at most; a tenth of the stage done
/// prints one sooner).
pub const LINE_INTERVAL: Duration = Duration::from_secs(30);

/// The least time between two lines of a stage, and before its first: a stage shorter than
/// this prints nothing (the run's own log lines cover it).
pub const LINE_MIN_GAP: Duration = Duration::from_secs(5);

/// How often the line reporter looks at its stages.
const POLL: Duration = Duration::from_millis(250);

/// How progress is shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProgressMode {
    /// Bars redrawn in place (stderr is a terminal).
    Bars,
    /// One line at intervals (stderr is a file or a pipe).
    Lines,
    /// Nothing (`--quiet`).
    Off,
}

impl ProgressMode {
    /// Bars on a terminal, lines elsewhere, nothing when `quiet`.
    pub fn detect(quiet: bool) -> Self {
        use std::io::IsTerminal;
        if quiet {
            ProgressMode::Off
        } else if std::io::stderr().is_terminal() {
            ProgressMode::Bars
        } else {
            ProgressMode::Lines
        }
    }
}

/// A stage watched by the line reporter.
struct Watched {
    bar: ProgressBar,
    unit: String,
    started: Instant,
    /// The bar's message when last looked at (a new one starts a new phase).
    message: String,
    /// Position and time at which the current phase was first seen: its rate's origin.
    phase_origin: (u64, Instant),
    last_line: Instant,
    last_tenth: u64,
    /// Whether a running line was printed (only then is the end printed too).
    reported: bool,
}

/// The stages the line reporter prints, and whether it should stop.
#[derive(Default)]
struct Watch {
    stages: Vec<Watched>,
    stop: bool,
}

/// The watch list, also after a panic elsewhere (the list stays consistent: every change is
/// one push or one `retain_mut`).
fn lock(watch: &Mutex<Watch>) -> MutexGuard<'_, Watch> {
    watch
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// One line on stderr; a closed stderr (a log pipe gone) loses the line, not the run.
fn line(text: String) {
    let _ = writeln!(std::io::stderr(), "{text}");
}

/// The background thread of [`ProgressMode::Lines`].
struct LineReporter {
    watch: Arc<(Mutex<Watch>, Condvar)>,
    thread: Option<JoinHandle<()>>,
}

impl LineReporter {
    fn start() -> Self {
        let watch = Arc::new((Mutex::new(Watch::default()), Condvar::new()));
        let shared = Arc::clone(&watch);
        let thread = std::thread::spawn(move || {
            let (list, wake) = &*shared;
            let mut w = lock(list);
            loop {
                report(&mut w.stages, Instant::now());
                if w.stop {
                    return;
                }
                w = wake
                    .wait_timeout(w, POLL)
                    .unwrap_or_else(|poisoned| poisoned.into_inner())
                    .0;
            }
        });
        Self {
            watch,
            thread: Some(thread),
        }
    }

    fn watch(&self, bar: ProgressBar, unit: &str) {
        let now = Instant::now();
        lock(&self.watch.0).stages.push(Watched {
            message: bar.message(),
            phase_origin: (0, now),
            bar,
            unit: unit.to_string(),
            started: now,
            last_line: now,
            last_tenth: 0,
            reported: false,
        });
    }

    /// Prints what is due now (before another line, so that the log stays in order).
    fn flush(&self) {
        report(&mut lock(&self.watch.0).stages, Instant::now());
    }
}

impl Drop for LineReporter {
    fn drop(&mut self) {
        lock(&self.watch.0).stop = true;
        self.watch.1.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Prints the lines that are due and forgets finished stages.
fn report(stages: &mut Vec<Watched>, now: Instant) {
    stages.retain_mut(|s| {
        if s.bar.is_finished() {
            if s.reported {
                line(finished_line(s, now));
            }
            return false;
        }
        let (pos, len) = (s.bar.position(), s.bar.length().unwrap_or(0));
        let message = s.bar.message();
        if message != s.message {
            s.message = message;
            s.phase_origin = (pos, now);
        }
        let tenth = (pos * 10).checked_div(len).unwrap_or(0);
        let since = now.duration_since(s.last_line);
        if since >= LINE_INTERVAL || (tenth > s.last_tenth && since >= LINE_MIN_GAP) {
            s.last_tenth = tenth;
            s.last_line = now;
            s.reported = true;
            line(running_line(s, now));
        }
        true
    });
}

/// ` unit` or nothing.
fn unit(s: &Watched) -> String {
    if s.unit.is_empty() {
        String::new()
    } else {
        format!(" {}", s.unit)
    }
}

fn running_line(s: &Watched, now: Instant) -> String {
    let (pos, len) = (s.bar.position(), s.bar.length().unwrap_or(0));
    let elapsed = now.duration_since(s.started).as_secs_f64();
    let (origin_pos, origin_time) = s.phase_origin;
    let phase_elapsed = now.duration_since(origin_time).as_secs_f64();
    let rate = if phase_elapsed > 0.0 {
        pos.saturating_sub(origin_pos) as f64 / phase_elapsed
    } else {
        0.0
    };
    let share = if len > 0 {
        format!(" ({:.0} %)", 100.0 * pos as f64 / len as f64)
    } else {
        String::new()
    };
    let eta = if rate > 0.0 && len > pos {
        format!(", eta {}", clock((len - pos) as f64 / rate))
    } else {
        String::new()
    };
    let per = if s.unit.is_empty() { "units" } else { &s.unit };
    format!(
        "{}: {pos}/{len}{}{share}, {}, {rate:.1} {per}/s{eta}",
        s.bar.message(),
        unit(s),
        clock(elapsed),
    )
}

fn finished_line(s: &Watched, now: Instant) -> String {
    let elapsed = now.duration_since(s.started).as_secs_f64();
    format!(
        "{}: done, {}{} in {}",
        s.bar.message(),
        s.bar.position(),
        unit(s),
        clock(elapsed)
    )
}

/// `1 h 02 min`, `3 min 05 s` or `12 s`.
fn clock(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match (s / 3600, s % 3600 / 60, s % 60) {
        (0, 0, s) => format!("{s} s"),
        (0, m, s) => format!("{m} min {s:02} s"),
        (h, m, _) => format!("{h} h {m:02} min"),
    }
}

/// The progress display of a run: an overall bar over all units and one per stage, or their
/// lines in a log.
pub struct Bars {
    multi: MultiProgress,
    overall: ProgressBar,
    lines: Option<LineReporter>,
}

impl Bars {
    /// A display in `mode` for a run of `units` units (the overall bar; not shown as lines).
    pub fn new(mode: ProgressMode, units: u64) -> Self {
        let multi = MultiProgress::with_draw_target(if mode == ProgressMode::Bars {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        });
        let overall = multi.add(ProgressBar::new(units));
        overall.set_style(
            ProgressStyle::with_template(
                "overall [{bar:30}] {pos}/{len} units, {elapsed} (eta {eta})",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        let lines = (mode == ProgressMode::Lines).then(LineReporter::start);
        Self {
            multi,
            overall,
            lines,
        }
    }

    /// The bar over all units.
    pub fn overall(&self) -> &ProgressBar {
        &self.overall
    }

    /// A bar for one stage of `len` `unit`s, labelled `msg`; in a log, its lines.
    pub fn stage(&self, msg: String, len: u64, unit: &str) -> ProgressBar {
        let b = self.multi.add(ProgressBar::new(len));
        b.set_style(
            ProgressStyle::with_template(&format!(
                "{{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit} ({{per_sec}}, eta {{eta}})"
            ))
            .expect("a valid template")
            .progress_chars("=> "),
        );
        b.set_message(msg);
        if let Some(lines) = &self.lines {
            lines.watch(b.clone(), unit);
        }
        b
    }

    /// Prints a line above the bars (or alone, without them).
    pub fn log(&self, text: String) {
        if let Some(lines) = &self.lines {
            lines.flush();
        }
        if self.multi.is_hidden() {
            line(text);
        } else {
            self.multi.println(text).ok();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn watched(len: u64, pos: u64, started: Instant) -> Watched {
        let bar = ProgressBar::hidden();
        bar.set_length(len);
        bar.set_position(pos);
        bar.set_message("train bc seed 1");
        Watched {
            message: bar.message(),
            phase_origin: (0, started),
            bar,
            unit: "updates".into(),
            started,
            last_line: started,
            last_tenth: 0,
            reported: false,
        }
    }

    #[test]
    fn a_line_names_the_stage_its_progress_rate_and_eta() {
        let t0 = Instant::now();
        let s = watched(1000, 250, t0);
        let line = running_line(&s, t0 + Duration::from_secs(50));
        assert_eq!(
            line,
            "train bc seed 1: 250/1000 updates (25 %), 50 s, 5.0 updates/s, eta 2 min 30 s"
        );
        s.bar.set_position(1000);
        let line = finished_line(&s, t0 + Duration::from_secs(3725));
        assert_eq!(line, "train bc seed 1: done, 1000 updates in 1 h 02 min");
    }

    #[test]
    fn lines_are_due_every_tenth_and_every_interval_and_finished_stages_go() {
        let t0 = Instant::now();
        let mut stages = vec![watched(100, 5, t0)];
        // Nothing due: under a tenth, under the interval.
        report(&mut stages, t0 + Duration::from_secs(1));
        assert_eq!(stages[0].last_line, t0);
        // A tenth done, but too soon after the start: not yet.
        stages[0].bar.set_position(12);
        report(&mut stages, t0 + Duration::from_secs(2));
        assert_eq!(stages[0].last_line, t0);
        // The same tenth, past the least gap: due.
        let t1 = t0 + LINE_MIN_GAP;
        report(&mut stages, t1);
        assert_eq!((stages[0].last_line, stages[0].last_tenth), (t1, 1));
        // The interval passed without a new tenth: due.
        let t2 = t1 + LINE_INTERVAL;
        report(&mut stages, t2);
        assert_eq!(stages[0].last_line, t2);
        assert!(stages[0].reported);
        // Finished: forgotten (its end printed, since it reported).
        stages[0].bar.finish();
        report(&mut stages, t2 + Duration::from_secs(1));
        assert!(stages.is_empty());
    }

    /// A new phase (a new message, its own count from 0) is timed from when it was first
    /// seen, not from the stage's start; the elapsed time stays the stage's.
    #[test]
    fn the_rate_and_eta_are_the_current_phase_s() {
        let t0 = Instant::now();
        let mut stages = vec![watched(3000, 3000, t0)];
        stages[0].bar.set_message("train opal seed 0 (skills)");
        report(&mut stages, t0 + Duration::from_secs(1));
        // 240 s later the high level begins and reports its first 1000 of 20000 updates.
        let t1 = t0 + Duration::from_secs(240);
        stages[0].bar.set_message("train opal seed 0 (high)");
        stages[0].bar.set_length(20000);
        stages[0].bar.set_position(1000);
        report(&mut stages, t1);
        stages[0].bar.set_position(2000);
        let line = running_line(&stages[0], t1 + Duration::from_secs(10));
        assert_eq!(
            line,
            "train opal seed 0 (high): 2000/20000 updates (10 %), 4 min 10 s, 100.0 updates/s, eta 3 min 00 s"
        );
    }

    #[test]
    fn a_stage_without_a_unit_reads_without_one() {
        let t0 = Instant::now();
        let mut s = watched(4, 1, t0);
        s.unit.clear();
        let line = running_line(&s, t0 + Duration::from_secs(10));
        assert_eq!(
            line,
            "train bc seed 1: 1/4 (25 %), 10 s, 0.1 units/s, eta 30 s"
        );
    }
}
