//! The leaderboard's statistics against hand-computed values: the IQM, percentiles, the
//! probability of improvement with ties, and the stratified bootstrap (deterministic for a
//! seed, strata kept apart, intervals around the point); and the `stats.png` chart.

use benchmark::eval::EpisodeRow;
use benchmark::stats::{
    bootstrap_improvement, bootstrap_iqm, compute, iqm, markdown, pairwise_win_rate, percentile,
    probability_of_improvement, strata_of, Strata, TableInput, Verdict,
};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn iqm_drops_the_lowest_and_highest_quarter() {
    // n = 8: the two lowest and two highest go, the mean of 3, 4, 5, 6 stays.
    assert!(close(iqm(&[8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 4.0]), 4.5));
    // An outlier on each side does not move it.
    assert!(close(
        iqm(&[0.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 1000.0]),
        10.0
    ));
    // n = 6: ⌊6/4⌋ = 1 from each end, mean of 2, 3, 4, 5 (scipy's trim_mean(x, 0.25)).
    assert!(close(iqm(&[6.0, 5.0, 4.0, 3.0, 2.0, 1.0]), 3.5));
    // n = 4: sorted 1, 2, 3, 5 → mean of 2 and 3.
    assert!(close(iqm(&[5.0, 1.0, 3.0, 2.0]), 2.5));
    // n = 3: nothing is cut, the plain mean.
    assert!(close(iqm(&[1.0, 2.0, 6.0]), 3.0));
    assert!(iqm(&[]).is_nan());
}

#[test]
fn percentiles_interpolate_linearly_between_ranks() {
    let s = [1.0, 2.0, 3.0, 4.0];
    assert!(close(percentile(&s, 0.5), 2.5));
    assert!(close(percentile(&s, 0.025), 1.075));
    assert!(close(percentile(&s, 0.975), 3.925));
    assert!(close(percentile(&s, 0.0), 1.0));
    assert!(close(percentile(&s, 1.0), 4.0));
    assert!(close(percentile(&[7.0], 0.3), 7.0));
}

fn strata(v: &[&[f64]]) -> Strata {
    v.iter().enumerate().map(|(r, s)| (r, s.to_vec())).collect()
}

#[test]
fn probability_of_improvement_counts_ties_as_half() {
    // x = [1, 2, 3] against y = [2, 2]: 1 loses twice, 2 ties twice, 3 wins twice → 3/6.
    assert!(close(pairwise_win_rate(&[1.0, 2.0, 3.0], &[2.0, 2.0]), 0.5));
    // x = [3, 3] against y = [1, 3]: two wins and two ties of four pairs → 0.75.
    assert!(close(pairwise_win_rate(&[3.0, 3.0], &[1.0, 3.0]), 0.75));
    // Route 1: x = [0, 1], y = [1, 2]: one tie of four pairs → 0.125. Averaged over routes:
    // (0.75 + 0.125) / 2 = 0.4375, and the reverse order its complement.
    let x = strata(&[&[3.0, 3.0], &[0.0, 1.0]]);
    let y = strata(&[&[1.0, 3.0], &[1.0, 2.0]]);
    assert!(close(probability_of_improvement(&x, &y), 0.4375));
    assert!(close(probability_of_improvement(&y, &x), 0.5625));
    // Identical planners are a coin flip.
    assert!(close(probability_of_improvement(&x, &x), 0.5));
    // Only routes both have count: route 1 of x alone is left out.
    let y0 = vec![(0, vec![1.0, 3.0])];
    assert!(close(probability_of_improvement(&x, &y0), 0.75));
}

#[test]
fn the_bootstrap_is_deterministic_for_a_seed_and_brackets_the_point() {
    let s = strata(&[
        &[10.0, 35.0, 60.0],
        &[80.0, 40.0, 95.0],
        &[5.0, 0.0, 20.0],
        &[70.0, 75.0, 30.0],
    ]);
    let a = bootstrap_iqm(&s, 2000, 42);
    let b = bootstrap_iqm(&s, 2000, 42);
    assert_eq!(a.point.to_bits(), b.point.to_bits());
    assert_eq!(
        (a.lo.to_bits(), a.hi.to_bits()),
        (b.lo.to_bits(), b.hi.to_bits())
    );
    // Another seed, other resamples: with few of them, other interval ends (with many, the
    // ends of this 12-score case land on the same discrete values).
    let few = bootstrap_iqm(&s, 40, 42);
    assert!(
        (43..53).any(|k| bootstrap_iqm(&s, 40, k) != few),
        "the seed does not reach the resampling"
    );
    // The point is the IQM of all 12 scores: drop 0, 5, 10 and 75, 80, 95.
    assert!(close(
        a.point,
        (20.0 + 30.0 + 35.0 + 40.0 + 60.0 + 70.0) / 6.0
    ));
    assert!(a.lo < a.point && a.point < a.hi, "{a:?}");
    assert!(a.lo >= 0.0 && a.hi <= 95.0);
    let zeros: &[f64] = &[0.0; 3];
    let (p, q) = bootstrap_improvement(&s, &strata(&[zeros; 4]), 500, 7);
    assert!(p.lo <= p.point && p.point <= p.hi, "{p:?}");
    assert!(close(p.point + q.point, 1.0));
    assert!(
        close(p.lo + q.hi, 1.0) && close(p.hi + q.lo, 1.0),
        "{p:?} {q:?}"
    );
}

#[test]
fn the_bootstrap_resamples_within_each_route() {
    // Route 0 always scores 0, route 1 always 100. Resampling seeds within each route keeps
    // three of each in every resample, so the IQM of every resample is that of the data
    // (0, 0, 100, 100 after the cut: 50) and the interval has no width. Resampling all six
    // episodes together would not.
    let s = strata(&[&[0.0, 0.0, 0.0], &[100.0, 100.0, 100.0]]);
    let e = bootstrap_iqm(&s, 1000, 1);
    assert_eq!((e.point, e.lo, e.hi), (50.0, 50.0, 50.0));
    // Constant scores give a zero-width interval at the point.
    let k = bootstrap_iqm(&strata(&[&[7.0, 7.0], &[7.0]]), 100, 3);
    assert_eq!((k.point, k.lo, k.hi), (7.0, 7.0, 7.0));
    // x beats y on every pair of every route: P = 1 on every resample.
    let x = strata(&[&[50.0, 60.0], &[90.0, 91.0]]);
    let y = strata(&[&[10.0, 49.0], &[0.0, 89.0]]);
    let (p, q) = bootstrap_improvement(&x, &y, 1000, 5);
    assert_eq!((p.point, p.lo, p.hi), (1.0, 1.0, 1.0));
    assert_eq!((q.point, q.lo, q.hi), (0.0, 0.0, 0.0));
}

/// A row of `policy` on `route` and `seed` with driving score `ds`, from a committed row.
fn row(policy: &str, route: usize, seed: u64, ds: f64) -> EpisodeRow {
    let text = include_str!("../../../results/smoke/runs.jsonl");
    let mut r: EpisodeRow = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    r.policy = policy.into();
    r.town = "downtown".into();
    r.route = route;
    r.seed = seed;
    r.score.driving_score = ds;
    r
}

fn rows() -> Vec<EpisodeRow> {
    let mut rows = Vec::new();
    for route in 0..4 {
        for seed in 0..3u64 {
            let base = 10.0 * route as f64 + seed as f64;
            rows.push(row("a", route, seed, 60.0 + base));
            rows.push(row("b", route, seed, 20.0 + base));
            // c beats b on some seeds and loses on others.
            rows.push(row(
                "c",
                route,
                seed,
                20.0 + base + [-5.0, 5.0, 0.5][seed as usize],
            ));
        }
    }
    rows
}

#[test]
fn compute_ranks_pairs_and_stays_the_same_across_thread_counts() {
    let rows = rows();
    let tables = [TableInput {
        title: "Table I".into(),
        town: "downtown".into(),
    }];
    let policies: Vec<String> = ["a", "b", "c", "missing"].map(String::from).to_vec();
    let label = |id: &str| id.to_uppercase();
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| compute(&rows, &tables, &policies, &label, 500))
    };
    let s = run(1);
    assert_eq!(s, run(3), "the statistics depend on the thread count");
    let t = &s.tables[0];
    // A policy without rows is left out; three planners, six ordered pairs, three orderings.
    assert_eq!(t.planners.len(), 3);
    assert_eq!((t.planners[0].routes, t.planners[0].episodes), (4, 12));
    assert_eq!(t.improvement.len(), 6);
    assert_eq!(t.orderings.len(), 3);
    assert!(close(
        t.planners[0].iqm.point,
        iqm(&rows
            .iter()
            .filter(|r| r.policy == "a")
            .map(|r| r.score.driving_score)
            .collect::<Vec<_>>())
    ));
    let verdict = |x: &str, y: &str| {
        t.orderings
            .iter()
            .find(|o| o.x == x && o.y == y)
            .map(|o| (o.verdict, o.p.point))
    };
    assert_eq!(verdict("a", "b"), Some((Verdict::Holds, 1.0)));
    assert_eq!(verdict("a", "c"), Some((Verdict::Holds, 1.0)));
    // Per route c's scores (offsets −5, 6, 2.5) against b's (0, 1, 2): 6 of 9 pairs won, none
    // tied, P = 2/3 < 0.75: b ≈ c.
    let (v, p) = verdict("c", "b").expect("c first: P(c > b) ≥ ½");
    assert_eq!(v, Verdict::WithinNoise);
    assert!(close(p, 6.0 / 9.0), "{p}");
    assert_eq!(
        strata_of(&rows, "c", "downtown")[1].1,
        vec![25.0, 36.0, 32.5]
    );
    let md = markdown(&s, Some("stats.png"));
    assert!(md.contains("| A | 7"), "{md}");
    assert!(md.contains("Orderings that hold (P(X > Y) ≥ 0.75): A > B (1.00 [1.00, 1.00])"));
    assert!(
        md.contains("Within noise (P < 0.75, interval reaching 0.5): C ≈ B (0.67 ["),
        "{md}"
    );
    assert!(md.contains("(500 resamples;"), "{md}");
}

#[test]
fn the_stats_chart_is_a_png_with_text_and_the_same_bytes_every_time() {
    let rows = rows();
    let preset = benchmark::preset::Preset::named("smoke").unwrap();
    let tables = [TableInput {
        title: "Table I".into(),
        town: preset.eval.train_town.town.clone(),
    }];
    let policies: Vec<String> = ["a", "b", "c"].map(String::from).to_vec();
    let s = compute(
        &rows,
        &tables,
        &policies,
        &|id: &str| format!("planner {id}"),
        200,
    );
    let a = benchmark::leaderboard::stats_chart(&s).unwrap();
    assert_eq!(a, benchmark::leaderboard::stats_chart(&s).unwrap());
    let img = image::load_from_memory(&a).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (900, 360));
    // The planner names are drawn left of the axis (the embedded font works): dark pixels in
    // the label column, and the intervals' colours inside the plot.
    let dark = |x0: u32, x1: u32| {
        (x0..x1)
            .flat_map(|x| (40..320).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 100))
            .count()
    };
    assert!(dark(10, 95) > 20, "no label text drawn");
    let blue = img.pixels().filter(|p| p.0 == [0, 114, 178]).count();
    assert!(blue > 50, "no interval drawn");
}

#[test]
fn an_ordering_below_the_threshold_with_its_interval_above_a_half_leans() {
    // On 40 routes, d's seeds (1.5 each) beat two of b's three (0, 1, 2): P(d > b) = 2/3 on
    // the data, and the average over 120 resampled b seeds stays well above ½ (its standard
    // error is about 0.04).
    let mut rows = Vec::new();
    for route in 0..40 {
        for seed in 0..3u64 {
            rows.push(row("b", route, seed, seed as f64));
            rows.push(row("d", route, seed, 1.5));
        }
    }
    let tables = [TableInput {
        title: "Table I".into(),
        town: "downtown".into(),
    }];
    let policies: Vec<String> = ["b", "d"].map(String::from).to_vec();
    let s = compute(&rows, &tables, &policies, &|id: &str| id.into(), 1000);
    let o = &s.tables[0].orderings[0];
    assert_eq!((o.x.as_str(), o.y.as_str()), ("d", "b"));
    assert!(close(o.p.point, 2.0 / 3.0), "{o:?}");
    assert!(o.p.lo > 0.5 && o.p.hi < 0.8, "{o:?}");
    assert_eq!(o.verdict, Verdict::Leans);
    assert!(markdown(&s, None).contains("interval above 0.5): d ≳ b (0.67 ["));
}
