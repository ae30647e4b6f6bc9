//! Datasets: re-rendered observations equal the live ones bit for bit, files round-trip, and
//! corrupt, truncated and foreign files are refused with their own errors.

use std::sync::Arc;

use sim::bev::BevConfig;
use sim::dataset::record::{infraction_bits, EpisodeRecorder};
use sim::dataset::{Dataset, DatasetError, EpisodeMeta, Step, FORMAT_VERSION};
use sim::map::town::load_embedded;
use sim::pilot::RouteFollower;
use sim::weather::Weather;
use sim::{Env, Scenario};

/// A live observation: BEV bytes and measurements.
type LiveObservation = (Vec<u8>, [f32; 6]);

/// Drives `steps` steps of downtown route 3 with observations on; returns the dataset and the
/// live observations (BEV bytes, measurements) of every state.
fn record(steps: usize, size: usize) -> (Arc<sim::map::LaneGraph>, Dataset, Vec<LiveObservation>) {
    let town = load_embedded("downtown").unwrap();
    let graph = Arc::new(town.graph.clone());
    let mut sc = Scenario::new(town.plan(3).unwrap(), Weather::WetNoon, 30, 20, 5);
    sc.bev = Some(BevConfig::new(size));
    let mut env = Env::new(graph.clone(), sc);
    let live_of = |env: &Env| {
        let o = env.observation().expect("observations are on");
        (o.bev.data().to_vec(), o.measurements.to_array())
    };
    let mut live = vec![live_of(&env)];
    let mut rec = EpisodeRecorder::start(&env);
    let f = RouteFollower::default();
    for _ in 0..steps {
        let a = f.drive(&env);
        let r = env.step(a);
        rec.step(
            &env,
            Step {
                label: a,
                executed: a,
                reward: 0.0,
                terminal: r.termination.is_some(),
                timeout: false,
                infractions: infraction_bits(&r.events),
            },
        );
        live.push(live_of(&env));
        if r.termination.is_some() {
            break;
        }
    }
    let meta = EpisodeMeta {
        town: "downtown".into(),
        route: "3".into(),
        weather: "WetNoon".into(),
        seed: 5,
        termination: "step_limit".into(),
    };
    let ep = rec.finish(&env, meta);
    (
        graph,
        Dataset {
            config: "{\"test\":1}".into(),
            episodes: vec![ep],
        },
        live,
    )
}

#[test]
fn re_rendered_observations_equal_the_live_ones() {
    for size in [64, 192] {
        let (graph, ds, live) = record(120, size);
        let mut renderer = sim::dataset::renderer_for(&graph, BevConfig::new(size));
        let ep = &ds.episodes[0];
        assert_eq!(ep.states.len(), live.len());
        for (k, (bev, m)) in live.iter().enumerate() {
            let o = ep.render(k, &mut renderer);
            assert!(
                o.bev.data() == &bev[..],
                "size {size}: frame {k} differs from the live observation"
            );
            assert_eq!(o.measurements.to_array(), *m, "frame {k} measurements");
        }
    }
}

#[test]
fn files_round_trip_and_bad_files_get_their_own_errors() {
    let (_, ds, _) = record(40, 64);
    let dir = std::env::temp_dir().join(format!("sim-dataset-test-{}", std::process::id()));
    let path = dir.join("d.bin");
    ds.save(&path).unwrap();
    assert_eq!(Dataset::load(&path).unwrap(), ds);
    assert!(Dataset::load_matching(&path, "{\"test\":1}").is_ok());
    let e = Dataset::load_matching(&path, "{\"test\":2}").unwrap_err();
    assert!(matches!(e, DatasetError::ConfigMismatch { .. }), "{e}");

    let bytes = std::fs::read(&path).unwrap();
    // A corrupted byte in the middle.
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x40;
    let e = Dataset::from_bytes(&bad, "x").unwrap_err();
    assert!(matches!(e, DatasetError::Corrupt { .. }), "{e}");
    assert!(e.to_string().contains("corrupt"));
    // A truncated file.
    let e = Dataset::from_bytes(&bytes[..bytes.len() * 2 / 3], "x").unwrap_err();
    assert!(matches!(e, DatasetError::Truncated { .. }), "{e}");
    assert!(e.to_string().contains("truncated"));
    // Another format version.
    let mut other = bytes.clone();
    other[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
    let e = Dataset::from_bytes(&other, "x").unwrap_err();
    assert!(
        matches!(e, DatasetError::Version { found, .. } if found == FORMAT_VERSION + 1),
        "{e}"
    );
    // Not a dataset.
    let e = Dataset::from_bytes(b"hello world, this is not a dataset", "x").unwrap_err();
    assert!(matches!(e, DatasetError::NotADataset { .. }), "{e}");
    // No temporary file is left behind.
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left.len(), 1, "{left:?}");
    std::fs::remove_dir_all(&dir).ok();
}
