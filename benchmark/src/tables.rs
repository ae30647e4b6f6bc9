//! The leaderboard tables: the paper's Tables I and II, generated from per-route rows only.
//!
//! Each table is one evaluation town: per planner the driving score, success rate, route
//! completion, infraction score (all %) and normalised reward, as mean ± sample std over the
//! evaluation seeds ([`crate::eval::aggregate`]), beside the paper's numbers (HsO-VP, Tables
//! I and II, CARLA Town03 / Town05). Nothing is computed anywhere else: `merge` rebuilds the
//! same tables from the rows of the parts.

use crate::eval::{aggregate, EpisodeRow, Metrics};

/// One of the paper's numbers: mean and std for DS, SR, RC, IS, NR.
pub type PaperCell = [(f64, f64); 5];

/// A row of the paper's tables: (agent id, label, Table I, Table II).
pub type PaperRow = (
    &'static str,
    &'static str,
    Option<PaperCell>,
    Option<PaperCell>,
);

/// The paper's Tables I (train town Town03, train weathers) and II (new town Town05, new
/// weathers), transcribed from `hsovp.tex`.
pub const PAPER: &[PaperRow] = &[
    (
        "bc",
        "BC",
        Some([
            (65.7, 2.8),
            (44.2, 6.2),
            (78.3, 3.1),
            (73.3, 1.8),
            (0.40, 0.08),
        ]),
        Some([
            (68.8, 2.5),
            (48.3, 6.2),
            (80.0, 7.1),
            (74.7, 0.8),
            (0.35, 0.17),
        ]),
    ),
    (
        "marwil",
        "MARWIL",
        Some([
            (66.8, 2.3),
            (45.0, 7.1),
            (80.7, 1.2),
            (73.4, 1.2),
            (0.46, 0.01),
        ]),
        Some([
            (70.9, 6.7),
            (58.1, 9.5),
            (83.3, 2.4),
            (76.0, 6.6),
            (0.41, 0.13),
        ]),
    ),
    (
        "cql",
        "CQL",
        Some([
            (69.4, 3.6),
            (50.3, 8.5),
            (81.5, 3.5),
            (76.2, 3.0),
            (0.56, 0.06),
        ]),
        Some([
            (72.8, 1.6),
            (61.3, 6.2),
            (85.1, 3.1),
            (77.1, 3.0),
            (0.54, 0.01),
        ]),
    ),
    (
        "iql",
        "IQL",
        Some([
            (70.7, 4.4),
            (51.2, 6.6),
            (82.0, 2.0),
            (76.7, 5.0),
            (0.57, 0.05),
        ]),
        Some([
            (73.4, 3.8),
            (63.0, 4.1),
            (86.3, 3.1),
            (77.8, 4.8),
            (0.56, 0.03),
        ]),
    ),
    (
        "iris",
        "IRIS",
        Some([
            (72.8, 2.8),
            (54.0, 4.8),
            (85.1, 2.6),
            (78.3, 3.2),
            (0.60, 0.06),
        ]),
        Some([
            (76.4, 3.3),
            (65.8, 5.2),
            (91.1, 2.7),
            (79.4, 3.2),
            (0.61, 0.02),
        ]),
    ),
    (
        "opal",
        "OPAL",
        Some([
            (72.1, 2.4),
            (53.2, 5.5),
            (84.3, 4.1),
            (77.9, 2.4),
            (0.59, 0.08),
        ]),
        Some([
            (74.3, 3.4),
            (64.2, 6.5),
            (88.2, 4.4),
            (78.8, 2.8),
            (0.58, 0.04),
        ]),
    ),
    (
        "opal_tran",
        "OPAL Tran.",
        None,
        Some([
            (75.0, 2.2),
            (64.9, 4.5),
            (89.4, 3.3),
            (79.2, 3.4),
            (0.60, 0.05),
        ]),
    ),
    (
        "hsovp_raw",
        "HsO-VP Raw",
        Some([
            (68.3, 2.4),
            (47.3, 6.6),
            (81.5, 3.5),
            (74.9, 1.4),
            (0.51, 0.04),
        ]),
        Some([
            (75.7, 4.8),
            (60.8, 2.8),
            (83.3, 3.8),
            (77.8, 3.3),
            (0.55, 0.08),
        ]),
    ),
    (
        "hsovp_wo_bc",
        "HsO-VP w/o BC",
        Some([
            (74.1, 1.2),
            (57.8, 4.4),
            (83.3, 2.1),
            (80.2, 2.2),
            (0.62, 0.03),
        ]),
        Some([
            (80.1, 2.3),
            (70.7, 1.5),
            (90.5, 1.2),
            (81.6, 2.6),
            (0.63, 0.03),
        ]),
    ),
    (
        "hsovp",
        "HsO-VP",
        Some([
            (76.8, 1.4),
            (59.2, 4.5),
            (86.8, 3.3),
            (82.4, 1.4),
            (0.65, 0.03),
        ]),
        Some([
            (82.8, 1.8),
            (71.7, 2.5),
            (94.9, 2.8),
            (83.4, 2.9),
            (0.65, 0.05),
        ]),
    ),
    (
        "hsovp_tran",
        "HsO-VP Tran.",
        None,
        Some([
            (84.7, 1.4),
            (73.5, 2.4),
            (96.6, 2.2),
            (85.6, 2.8),
            (0.67, 0.04),
        ]),
    ),
    (
        "expert",
        "Expert",
        Some([
            (78.7, 1.1),
            (60.0, 2.0),
            (89.5, 5.4),
            (84.1, 1.2),
            (0.69, 0.03),
        ]),
        Some([
            (85.5, 2.6),
            (75.0, 4.1),
            (100.0, 0.0),
            (86.4, 3.9),
            (0.67, 0.02),
        ]),
    ),
];

/// The paper row of agent `id`, if the paper has one.
pub fn paper_row(id: &str) -> Option<&'static PaperRow> {
    PAPER.iter().find(|r| r.0 == id)
}

/// One table to build: its title, town, and which paper column it mirrors.
#[derive(Clone, Debug)]
pub struct TableSpec {
    /// "Table I" or "Table II".
    pub title: String,
    /// One line: town and weathers.
    pub subtitle: String,
    /// Town of the rows.
    pub town: String,
    /// 0: paper Table I, 1: paper Table II.
    pub paper_table: usize,
}

fn cells(m: &Metrics, s: &Metrics) -> [(f64, f64); 5] {
    [
        (m.driving_score, s.driving_score),
        (m.success_rate, s.success_rate),
        (m.route_completion, s.route_completion),
        (m.infraction_score, s.infraction_score),
        (m.normalized_reward, s.normalized_reward),
    ]
}

fn fmt(c: (f64, f64), k: usize) -> String {
    if k == 4 {
        format!("{:.2} ± {:.2}", c.0, c.1)
    } else {
        format!("{:.1} ± {:.1}", c.0, c.1)
    }
}

/// One markdown table: a line per planner of the paper (ours where we have rows, "—" where
/// not), then planners the paper does not have.
pub fn markdown_table(spec: &TableSpec, rows: &[EpisodeRow], policies: &[String]) -> String {
    let mut s = format!("## {}: {}\n\n", spec.title, spec.subtitle);
    s += "| Planner | Driving score ↑ | (paper) | Success rate ↑ | (paper) | Route compl. ↑ | (paper) | Infraction score ↑ | (paper) | Norm. reward ↑ | (paper) | seeds × routes |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    let mut order: Vec<(String, String, Option<PaperCell>)> = PAPER
        .iter()
        .filter_map(|r| {
            let paper = if spec.paper_table == 0 { r.2 } else { r.3 };
            // Rows the paper has for this table, or that we ran.
            // (a transfer row exists in Table II only).
            let ran = policies.iter().any(|p| p == r.0)
                && rows.iter().any(|x| x.policy == r.0 && x.town == spec.town);
            (paper.is_some() || ran).then(|| (r.0.to_string(), r.1.to_string(), paper))
        })
        .collect();
    for p in policies {
        if paper_row(p).is_none() {
            order.push((p.clone(), p.clone(), None));
        }
    }
    for (id, label, paper) in order {
        let ours: Vec<EpisodeRow> = rows
            .iter()
            .filter(|r| r.policy == id && r.town == spec.town)
            .cloned()
            .collect();
        let ours_cells = (!ours.is_empty()).then(|| {
            let a = aggregate(&ours);
            let routes = ours.len() / a.per_seed.len().max(1);
            (
                cells(&a.mean, &a.std),
                format!("{} × {}", a.per_seed.len(), routes),
            )
        });
        s += &format!("| {label} |");
        for k in 0..5 {
            let o = ours_cells
                .as_ref()
                .map(|c| fmt(c.0[k], k))
                .unwrap_or_else(|| "—".into());
            let p = paper.map(|c| fmt(c[k], k)).unwrap_or_else(|| "—".into());
            s += &format!(" {o} | {p} |");
        }
        s += &format!(
            " {} |\n",
            ours_cells.map(|c| c.1).unwrap_or_else(|| "not run".into())
        );
    }
    s
}

/// What differs from the paper's CARLA setting (written under the tables).
pub const NOTE: &str = "\
**What differs from CARLA.** These numbers come from this project's deterministic 2D simulator, \
not CARLA, so they are comparable with each other, not with the paper's column beside them. The towns \
are our own (`downtown` plays Town03, `gridtown` plays Town05), with our own fixed route sets; the \
BEV is privileged (Roach's 15-channel layout), so weather acts only through tyre friction and \
background drivers' behaviour, never visually; physics is a rapier2d single-track model, background \
traffic an IDM model, walkers follow sidewalks and crossings. Scoring follows CARLA leaderboard 1.0 \
(route completion, infraction penalties 0.50/0.60/0.65/0.70/0.80, outside-route-lanes share, \
success = completed without collision) and Roach's reward, as the paper. The Expert row is our scripted \
expert (the paper's is Roach's RL expert). Mean ± std is the sample std over evaluation seeds; with \
`training.seeds > 1` training seed k is evaluated with evaluation seed k. Empty cells (—) are planners \
not yet registered in `benchmark/src/agents.rs`.\n";
