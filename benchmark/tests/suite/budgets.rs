//! The plateau rule of `benchmark::budgets` on curves whose answer is known.

use benchmark::budgets::{markdown, plateau_step};
use benchmark::curves::{History, Metrics};

#[test]
fn a_curve_that_flattens_has_its_plateau_where_it_flattens() {
    // Halves every 100 steps until step 500, then flat: 1000 updates, windows of 200 (two
    // log steps). At 500 the window before, (300, 500], still holds 0.0625: the first step
    // whose window before is as flat as the one after is 600.
    let value = |k: usize| 0.5f64.powi(k.min(5) as i32);
    let points: Vec<(usize, f64)> = (1..=10).map(|k| (100 * k, value(k))).collect();
    assert_eq!(plateau_step(&points, 1000), Some(600));
    // An improvement of less than 1 % counts as flat.
    let mut p = points.clone();
    p[7].1 *= 0.99;
    assert_eq!(plateau_step(&p, 1000), Some(600));
    // More than 1 % in the next window moves it on.
    p[7].1 = points[7].1 * 0.9;
    assert_eq!(plateau_step(&p, 1000), Some(800));
    // One noisy low point does not pass for a plateau where the trend still falls: the
    // windows' means decide.
    let mut q: Vec<(usize, f64)> = (1..=20).map(|k| (50 * k, 1.0 / k as f64)).collect();
    q[5].1 = 0.01;
    assert_eq!(plateau_step(&q, 1000), None);
    // A phase that starts where an earlier one ended (IRIS's value after its low level and
    // proposal): the same curve shifted by 3,000 steps has its plateau shifted too.
    let shifted: Vec<(usize, f64)> = points.iter().map(|&(s, v)| (s + 3000, v)).collect();
    assert_eq!(benchmark::budgets::phase_updates(&shifted), 1000);
    assert_eq!(plateau_step(&shifted, 1000), Some(3600));
}

#[test]
fn a_curve_still_falling_in_its_last_fifth_has_no_plateau() {
    let points: Vec<(usize, f64)> = (1..=10).map(|k| (100 * k, 1.0 / k as f64)).collect();
    assert_eq!(plateau_step(&points, 1000), None);
    // Negative losses (a Gaussian NLL): relative to |v|.
    let nll: Vec<(usize, f64)> = (1..=10)
        .map(|k| (100 * k, if k <= 3 { -10.0 * k as f64 } else { -30.0 }))
        .collect();
    assert_eq!(plateau_step(&nll, 1000), Some(400));
}

#[test]
fn the_table_names_each_objective_and_the_seeds_that_still_improve() {
    let run = |seed: u64, falling: bool| History {
        agent: "bc".into(),
        seed,
        points: (1..=10)
            .map(|k| {
                let v = if falling || k < 3 {
                    1.0 / k as f64
                } else {
                    1.0 / 3.0
                };
                let m = Metrics::from([
                    ("loss".to_string(), v),
                    ("val_loss".to_string(), v),
                    ("val_action_mse_steer".to_string(), v),
                ]);
                (100 * k, m)
            })
            .collect(),
    };
    let md = markdown(&[run(0, false), run(1, true)]);
    assert!(
        md.contains("| bc | `val_loss` | 1000 | s0: 400, s1: still improving | still improving |"),
        "{md}"
    );
    assert!(
        !md.contains("val_action_mse_steer"),
        "a diagnostic is no objective:\n{md}"
    );
}
