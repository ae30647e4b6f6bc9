//! Learning curves: histories to CSV and back, the chart, and the errors of a damaged CSV.

use benchmark::curves::{csv, history_jsonl, parse_csv, png, read_history, History, Metrics};

fn metrics(pairs: &[(&str, f64)]) -> Metrics {
    pairs.iter().map(|(k, v)| (k.to_string(), *v)).collect()
}

fn runs() -> Vec<History> {
    vec![
        History {
            agent: "cql".into(),
            seed: 0,
            points: vec![
                (100, metrics(&[("qf_loss", 2.5), ("cql_diff", 4.0)])),
                (200, metrics(&[("qf_loss", 1.25), ("cql_diff", 3.0)])),
            ],
        },
        History {
            agent: "cql".into(),
            seed: 1,
            points: vec![
                (100, metrics(&[("qf_loss", 2.0)])),
                (200, metrics(&[("qf_loss", 0.1), ("cql_diff", -1e-7)])),
            ],
        },
    ]
}

#[test]
fn histories_go_to_csv_and_back() {
    let runs = runs();
    let refs: Vec<&History> = runs.iter().collect();
    let text = csv(&refs);
    // Metrics sorted by name; a metric a run did not log is an empty cell.
    assert_eq!(
        text,
        "seed,step,cql_diff,qf_loss\n0,100,4,2.5\n0,200,3,1.25\n1,100,,2\n1,200,-0.0000001,0.1\n"
    );
    assert_eq!(parse_csv("cql", &text, "cql.csv").unwrap(), runs);
}

#[test]
fn a_damaged_csv_names_the_file_and_line() {
    let e = parse_csv("x", "step,seed\n", "x.csv").unwrap_err();
    assert!(format!("{e:#}").contains("x.csv: line 1"), "{e:#}");
    let e = parse_csv("x", "seed,step,a\n0,1,2\n0,2\n", "x.csv").unwrap_err();
    assert!(format!("{e:#}").contains("x.csv: line 3"), "{e:#}");
    let e = parse_csv("x", "seed,step,a\n0,1,zz\n", "x.csv").unwrap_err();
    assert!(format!("{e:#}").contains("x.csv: line 2: a 'zz'"), "{e:#}");
}

#[test]
fn history_files_round_trip() {
    let runs = runs();
    let d = std::env::temp_dir().join(format!("bench-curves-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("history.jsonl");
    std::fs::write(&p, history_jsonl(&runs[0].points).unwrap()).unwrap();
    assert_eq!(read_history(&p).unwrap(), runs[0].points);
    std::fs::write(&p, "{\"step\": 1}\n").unwrap();
    let e = read_history(&p).unwrap_err();
    assert!(format!("{e:#}").contains("line 1"), "{e:#}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn the_curves_chart_is_a_small_png_with_a_line_per_seed() {
    let runs = runs();
    let refs: Vec<&History> = runs.iter().collect();
    let a = png("cql", &refs).unwrap();
    assert_eq!(a, png("cql", &refs).unwrap(), "the same bytes every time");
    let img = image::load_from_memory(&a).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), benchmark::curves::SIZE);
    // Seed 0's colour and seed 1's both appear (lines, markers and the legend).
    for c in [[0u8, 114, 178], [213, 94, 0]] {
        let n = img.pixels().filter(|p| p.0 == c).count();
        assert!(n > 30, "colour {c:?}: {n} pixels");
    }
}
