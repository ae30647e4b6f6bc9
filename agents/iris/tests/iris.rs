//! IRIS on a synthetic goal task: a point that moves by 0.25·aₜ a step, one of four straight
//! primitives per episode, so that from a state exactly four goals are reachable in c steps
//! (p ± D, D = 2, along either axis), and a reward that pays for being to the right (r = pₓ). The
//! goal proposal's samples land near those four goals, the value prefers the right-hand goal,
//! the planner picks it among its proposals, and the goal-conditioned low level drives to
//! any of the four; the whole algorithm trains on cached frozen features and end to end on
//! rasters, reloads to the same actions, acts in lockstep as one policy per episode, and
//! refuses unknown config keys. Held-out episodes are scored by each of the three parts at
//! every log step without changing a trained bit, and the scores are what a hand computation
//! gives.
//! Run: `cargo test --release -p agent-iris`.

use agent_core::candle_core::{Device, Tensor};
use agent_core::data::{DataSpec, Episode, InMemoryDataset, StateKind};
use agent_core::rng::standard_normal;
use agent_core::testing::{bev_task, cached_bev_features};
use agent_core::validation::ValidationSet;
use agent_core::{
    agent_rng, fit, fit_windows, learner_digest, weight_digest, Algorithm, BatchSource,
    CachedFeatures, LearnedPolicy, Learner, Metrics, Observation, WindowLearner,
};
use agent_iris::{ActorLearner, GoalLearner, Iris, IrisConfig, Planner, ValueLearner};
use rand::Rng;

/// Goal horizon of the task.
const C: usize = 10;
/// Displacement per unit action and step.
const STEP: f32 = 0.25;
/// The primitives' actions: right, left, up, down.
const PRIMITIVES: [[f32; 2]; 4] = [[0.8, 0.0], [-0.8, 0.0], [0.0, 0.8], [0.0, -0.8]];

/// The feature of position p: [pₓ, p_y, pₓ/2, −p_y/2] (every entry a function of p, so that
/// a goal is predictable).
fn feature(p: [f32; 2]) -> [f32; 4] {
    [p[0], p[1], 0.5 * p[0], -0.5 * p[1]]
}

/// `episodes` episodes of `steps` steps from random starts, each with one primitive (plus
/// N(0, 0.05²) action noise); r = pₓ; every episode ends in a timeout.
fn goal_data(seed: u64, episodes: usize, steps: usize) -> InMemoryDataset {
    let mut rng = agent_rng(seed);
    let spec = DataSpec {
        state: StateKind::Features { dim: 4 },
        measurement_dim: 1,
    };
    let mut eps = Vec::new();
    for _ in 0..episodes {
        let k = rng.random_range(0..PRIMITIVES.len());
        let mut p = [standard_normal(&mut rng), standard_normal(&mut rng)];
        let mut e = Episode {
            timeout: true,
            ..Default::default()
        };
        for _ in 0..steps {
            e.obs.features.extend(feature(p));
            e.obs.measurements.push(0.0);
            let a = PRIMITIVES[k].map(|x| (x + 0.05 * standard_normal(&mut rng)).clamp(-1.0, 1.0));
            e.actions.extend(a);
            e.rewards.push(p[0]);
            p = [p[0] + STEP * a[0], p[1] + STEP * a[1]];
        }
        e.obs.features.extend(feature(p));
        e.obs.measurements.push(0.0);
        eps.push(e);
    }
    InMemoryDataset::new(spec, eps)
}

fn small() -> IrisConfig {
    IrisConfig {
        skill_len: C,
        goal_hidden: vec![64, 64],
        critic_hidden: vec![64, 64],
        sampler_hidden: vec![64, 64],
        goal_latent_dim: 2,
        gru_hidden: 32,
        gamma: 0.9,
        goals: 32,
        goal_actions: 8,
        goal_lr: 1e-3,
        actor_lr: 3e-3,
        goal_steps: 4000,
        actor_steps: 600,
        steps: 1500,
        log_every: 100,
        encoder: agent_core::testing::tiny_encoder(),
        ..Default::default()
    }
}

/// Held-out start positions.
fn starts(n: usize) -> Vec<[f32; 2]> {
    let mut rng = agent_rng(99);
    (0..n)
        .map(|_| [standard_normal(&mut rng), standard_normal(&mut rng)])
        .collect()
}

fn features_of(ps: &[[f32; 2]]) -> Tensor {
    let v: Vec<f32> = ps.iter().flat_map(|&p| feature(p)).collect();
    Tensor::from_vec(v, (ps.len(), 4), &Device::Cpu).unwrap()
}

/// The distance D from a state to each goal reachable in c steps.
const REACH: f32 = C as f32 * STEP * 0.8;

/// The four goals reachable from p in c steps.
fn reachable(p: [f32; 2]) -> Vec<[f32; 2]> {
    PRIMITIVES
        .iter()
        .map(|d| [p[0] + C as f32 * STEP * d[0], p[1] + C as f32 * STEP * d[1]])
        .collect()
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The proposal and value on the task's data, trained for the config's steps (none with
/// `train = false`).
fn planner(cfg: &IrisConfig, train: bool) -> Planner {
    let data = goal_data(1, 200, 30);
    let mut goals = GoalLearner::new(cfg, &data, 3).unwrap();
    let mut value = ValueLearner::new(cfg, &data, 3).unwrap();
    if train {
        let (gm, _) = fit_windows(
            &mut goals,
            &data,
            None,
            &mut agent_rng(4),
            cfg.goal_steps,
            64,
            C,
            cfg.log_every,
            "goals",
            &mut |_| {},
        )
        .unwrap();
        let (vm, _) = fit(
            &mut value,
            &data,
            None,
            &mut agent_rng(5),
            cfg.steps,
            64,
            cfg.log_every,
            "value",
            &mut |_| {},
        )
        .unwrap();
        eprintln!("goals: {gm:?}\nvalue: {vm:?}");
    }
    Planner::new(goals.nets().clone(), value.nets().clone(), cfg).unwrap()
}

/// (mean distance of the proposals to the nearest reachable goal, share of proposals within
/// D/4 of one) over held-out states.
fn proposal_error(planner: &Planner, cfg: &IrisConfig, ps: &[[f32; 2]]) -> (f32, f32) {
    let (goals, values) = planner.scored_goals(&features_of(ps)).unwrap();
    assert_eq!(values.dims2().unwrap(), (ps.len(), cfg.goals));
    let goals = goals.to_vec2::<f32>().unwrap();
    let (mut err, mut near) = (0.0, 0usize);
    for (i, &p) in ps.iter().enumerate() {
        let targets = reachable(p);
        for g in &goals[i * cfg.goals..(i + 1) * cfg.goals] {
            let d = targets
                .iter()
                .map(|&t| dist([g[0], g[1]], t))
                .fold(f32::INFINITY, f32::min);
            err += d;
            near += usize::from(d < 0.25 * REACH);
        }
    }
    let n = (ps.len() * cfg.goals) as f32;
    (err / n, near as f32 / n)
}

/// The proposal's goals land near reachable ones: over 20 held-out states, the mean distance
/// of the 32 proposals per state to the nearest of its four reachable goals is below D/4
/// (D = 2 is the distance from the state to each of them; measured 0.34) and over 60 % of the
/// proposals lie within D/4 of one (a cVAE with a 2-d latent also proposes some points
/// between neighbouring goals), where an untrained proposal is over 0.4·D away (measured
/// 0.54·D). The value then ranks the right-hand goal (pₓ + D) above the left-hand one (pₓ − D)
/// for every held-out state, and the planner picks the rightmost of its proposals.
#[test]
fn proposals_are_reachable_and_the_value_picks_the_rewarding_goal() {
    let cfg = small();
    let ps = starts(20);
    let (err0, _) = proposal_error(&planner(&cfg, false), &cfg, &ps);
    let planner = planner(&cfg, true);
    let (err, near) = proposal_error(&planner, &cfg, &ps);
    eprintln!("distance to the nearest reachable goal: untrained {err0:.3}, trained {err:.3} ({near:.2} within D/4)");
    assert!(
        err < 0.25 * REACH,
        "proposals {err} from the nearest reachable goal"
    );
    assert!(
        near > 0.6,
        "only {near} of the proposals near a reachable goal"
    );
    assert!(
        err0 > 0.4 * REACH,
        "an untrained proposal is {err0} from a reachable goal"
    );

    // Two constructed goals per state: right and left.
    let right: Vec<[f32; 2]> = ps.iter().map(|p| reachable(*p)[0]).collect();
    let left: Vec<[f32; 2]> = ps.iter().map(|p| reachable(*p)[1]).collect();
    let v = |gs: &[[f32; 2]]| planner.goal_values(&features_of(gs)).unwrap();
    let (vr, vl) = (v(&right), v(&left));
    for i in 0..ps.len() {
        assert!(
            vr[i] > vl[i],
            "state {:?}: V(right) {} ≤ V(left) {}",
            ps[i],
            vr[i],
            vl[i]
        );
    }
    // Among its own proposals the planner picks the one furthest to the right (V grows with
    // pₓ), to within D/10.
    let f = features_of(&ps);
    let chosen = planner.plan(&f).unwrap().to_vec2::<f32>().unwrap();
    let (goals, _) = planner.scored_goals(&f).unwrap();
    let goals = goals.to_vec2::<f32>().unwrap();
    for (i, (p, g)) in ps.iter().zip(&chosen).enumerate() {
        let rightmost = goals[i * cfg.goals..(i + 1) * cfg.goals]
            .iter()
            .map(|g| g[0])
            .fold(f32::NEG_INFINITY, f32::max);
        assert!(
            g[0] >= rightmost - 0.1 * REACH,
            "state {p:?}: the chosen goal {:?}, the rightmost proposal at x = {rightmost}",
            &g[..2]
        );
    }
}

/// The goal-conditioned low level, driven in the task's dynamics from held-out states for c
/// steps towards each of the four reachable goals, ends within 0.15 of the goal on average
/// (D = 2 if it stood still; measured 0.02); untrained, it does not.
#[test]
fn the_low_level_reaches_a_given_goal() {
    let cfg = small();
    let data = goal_data(2, 200, 30);
    let untrained = ActorLearner::new(&cfg, &data, 3).unwrap();
    let mut actor = ActorLearner::new(&cfg, &data, 3).unwrap();
    let (m, _) = fit_windows(
        &mut actor,
        &data,
        None,
        &mut agent_rng(6),
        cfg.actor_steps,
        64,
        C,
        cfg.log_every,
        "actor",
        &mut |_| {},
    )
    .unwrap();
    let miss = |learner: &ActorLearner| {
        let ps = starts(10);
        let mut total = 0.0;
        for k in 0..PRIMITIVES.len() {
            let goals: Vec<[f32; 2]> = ps.iter().map(|p| reachable(*p)[k]).collect();
            let g = features_of(&goals);
            let mut pos = ps.clone();
            let mut h = Tensor::zeros(
                (ps.len(), cfg.gru_hidden),
                agent_core::candle_core::DType::F32,
                &Device::Cpu,
            )
            .unwrap();
            for _ in 0..C {
                let (a, next) = learner.decoder().step(&features_of(&pos), &g, &h).unwrap();
                let a = a.clamp(-1.0f32, 1.0f32).unwrap().to_vec2::<f32>().unwrap();
                for (p, a) in pos.iter_mut().zip(&a) {
                    *p = [p[0] + STEP * a[0], p[1] + STEP * a[1]];
                }
                h = next;
            }
            total += pos
                .iter()
                .zip(&goals)
                .map(|(p, g)| dist(*p, *g))
                .sum::<f32>();
        }
        total / (ps.len() * PRIMITIVES.len()) as f32
    };
    let (before, after) = (miss(&untrained), miss(&actor));
    eprintln!(
        "distance to the goal after c steps: untrained {before:.3}, trained {after:.3}; {m:?}"
    );
    assert!(after < 0.15, "the low level ends {after} from its goal");
    assert!(
        before > 0.5,
        "an untrained low level reaches its goal: {before}"
    );
}

/// The tiny whole-algorithm config for raster and cached-feature data.
fn tiny() -> IrisConfig {
    IrisConfig {
        skill_len: 3,
        goal_hidden: vec![16, 16],
        critic_hidden: vec![16, 16],
        sampler_hidden: vec![16, 16],
        gru_hidden: 16,
        goals: 4,
        goal_actions: 3,
        goal_steps: 20,
        actor_steps: 20,
        steps: 20,
        log_every: 10,
        encoder: agent_core::testing::tiny_encoder(),
        ..Default::default()
    }
}

fn probe_observations(n: usize) -> Vec<Observation> {
    let task = bev_task();
    let (probe, _) = task.probe(5, n);
    task.observations(&probe, n)
}

/// On cached frozen features (the `default` preset) it trains (every phase's metrics logged,
/// the histories one after another), reloads to the same actions, and acting for several
/// episode slots at once equals one policy per episode across re-plans (c = 3).
#[test]
fn trains_on_features_reloads_and_acts_in_lockstep() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let alg = Iris { config: tiny() };
    let obs = probe_observations(8);
    let (a, b, _) = agent_core::testing::save_load_actions(&alg, &data, &obs, 4).unwrap();
    assert_eq!(a, b, "reloaded policy acts differently");
    assert!(a.iter().all(|x| x.steer.is_finite() && x.accel.is_finite()));
    let trained = alg.train(&data, 4, &mut |_| {}).unwrap();
    for key in [
        "actor_mse",
        "goal_recon",
        "goal_kl",
        "q_loss",
        "sampler_recon",
    ] {
        assert!(
            trained.metrics.contains_key(key),
            "{key}: {:?}",
            trained.metrics
        );
    }
    assert_eq!(trained.metrics["updates"], 60.0, "{:?}", trained.metrics);
    let steps: Vec<usize> = trained.history.iter().map(|(s, _)| *s).collect();
    assert_eq!(steps, [10, 20, 30, 40, 50, 60], "history steps");
    agent_core::testing::check_lockstep_matches_alone(&alg, &data, &obs, 4).unwrap();
    // The caption of render: the goal's number and the step in it (c = 3), no value for a
    // feature-wide goal.
    let mut policy = trained.policy;
    policy.reset(0);
    assert_eq!(policy.status(), None, "a status before the first step");
    for o in &obs[..4] {
        policy.act(o).unwrap();
    }
    assert_eq!(policy.status().as_deref(), Some("goal 2, step 1/3"));
}

/// The `paper` mode: on BEV rasters the low level trains its own encoder end to end, the
/// proposal and value train on its frozen features, and the saved policy reloads to the same
/// actions.
#[test]
fn trains_end_to_end_on_rasters_and_reloads() {
    let raw = bev_task().dataset(2, 3, 30);
    let alg = Iris { config: tiny() };
    let obs = probe_observations(4);
    let (a, b, _) = agent_core::testing::save_load_actions(&alg, &raw, &obs, 4).unwrap();
    assert_eq!(a, b, "reloaded policy acts differently");
}

/// Unknown keys are refused and bad values named; the registry entry accepts the schedule
/// keys of [training.common].
#[test]
fn unknown_config_keys_and_bad_values_are_refused() {
    agent_core::testing::check_config_keys(agent_iris::algorithm, "steps = 5\nbatch = 8").unwrap();
    let bad: toml::Table = toml::from_str("ensemble_lambda = 1.5").unwrap();
    let err = agent_iris::algorithm(&bad).err().expect("refused");
    assert!(format!("{err:#}").contains("ensemble_lambda"), "{err:#}");
    let data = goal_data(3, 2, 5);
    let alg = Iris { config: small() };
    let err = alg.train(&data, 0, &mut |_| {}).err().expect("too short");
    assert!(
        format!("{err:#}").contains("windows of 10 steps"),
        "{err:#}"
    );
}

/// Every file of a saved policy (weights, config, encoder), by path, sorted.
fn saved_files(policy: &dyn LearnedPolicy, name: &str) -> Vec<(String, Vec<u8>)> {
    fn walk(dir: &std::path::Path, root: &std::path::Path, out: &mut Vec<(String, Vec<u8>)>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, root, out);
            } else {
                let rel = path.strip_prefix(root).unwrap().display().to_string();
                out.push((rel, std::fs::read(&path).unwrap()));
            }
        }
    }
    let dir = std::env::temp_dir().join(format!("iris-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    policy.save(&dir).unwrap();
    let mut out = Vec::new();
    walk(&dir, &dir, &mut out);
    let _ = std::fs::remove_dir_all(&dir);
    out.sort();
    out
}

/// The held-out metrics every history entry of each phase of the tiny config carries (20
/// updates a phase, logged every 10: two entries each, actor, goals, value).
const PHASE_VAL_KEYS: [&[&str]; 3] = [
    &["val_actor_loss"],
    &["val_goal_recon", "val_goal_kl", "val_goal_loss"],
    &[
        "val_q_td_error",
        "val_q_mc_gap",
        "val_q_mc_loss",
        "val_sampler_recon",
        "val_sampler_kl",
        "val_sampler_loss",
    ],
];

/// Trains the tiny config on `data` from seed 4 without and with the held-out `held`: the
/// saved policies are the same bytes, they act alike, the training metrics of every log step
/// are the same, and each phase's log steps carry its part's held-out metrics.
fn check_validation_changes_nothing(data: &dyn BatchSource, held: &dyn BatchSource, name: &str) {
    let alg = Iris { config: tiny() };
    let plain = alg.train(data, 4, &mut |_| {}).unwrap();
    let mut phases = Vec::new();
    let validated = alg
        .train_with(data, Some(held), 4, &mut |p| phases.push(p.phase.clone()))
        .unwrap();
    assert_eq!(
        phases,
        ["actor", "actor", "goals", "goals", "value", "value"]
    );
    assert!(
        saved_files(plain.policy.as_ref(), &format!("{name}-plain"))
            == saved_files(validated.policy.as_ref(), &format!("{name}-validated")),
        "{name}: held-out data changed the trained weights"
    );
    let obs = probe_observations(4);
    let (mut a, mut b) = (plain.policy, validated.policy);
    assert_eq!(a.act_batch(&obs).unwrap(), b.act_batch(&obs).unwrap());

    let strip = |m: &Metrics| -> Metrics {
        m.iter()
            .filter(|(k, _)| !k.starts_with("val_"))
            .map(|(k, v)| (k.clone(), *v))
            .collect()
    };
    assert_eq!(plain.history.len(), 6, "{:?}", plain.history);
    assert_eq!(validated.history.len(), 6);
    for (i, ((s0, m0), (s1, m1))) in plain.history.iter().zip(&validated.history).enumerate() {
        assert_eq!(s0, s1, "{name}: history steps");
        assert_eq!(m0, &strip(m1), "{name}: training metrics at step {s0}");
        assert!(!m0.keys().any(|k| k.starts_with("val_")), "{m0:?}");
        let own = PHASE_VAL_KEYS[i / 2];
        for key in own {
            let v = m1.get(*key).copied();
            assert!(
                v.is_some_and(f64::is_finite),
                "{name}: {key} at step {s1}: {m1:?}"
            );
        }
        let val_keys = m1.keys().filter(|k| k.starts_with("val_")).count();
        assert_eq!(val_keys, own.len(), "{name}: step {s1}: {m1:?}");
    }
    for key in [
        "val_actor_loss",
        "val_goal_loss",
        "val_q_mc_loss",
        "validation_seconds",
    ] {
        assert!(
            validated.metrics.contains_key(key),
            "{name}: {key}: {:?}",
            validated.metrics
        );
    }
    assert!(
        !plain.metrics.keys().any(|k| k.contains("val")),
        "{:?}",
        plain.metrics
    );
    assert_eq!(plain.metrics["updates"], validated.metrics["updates"]);
}

/// Held-out episodes change no trained bit, on cached frozen features (`default`) and on
/// rasters with the low level's encoder trained end to end (`paper`; the held-out rasters
/// are then encoded by it for the proposal and the value), and every phase's log steps carry
/// its own part's held-out metrics.
#[test]
fn held_out_data_changes_no_weight_and_every_part_is_scored() {
    let data = cached_bev_features(1, 4, 30, 20).unwrap();
    let held_raw = bev_task().dataset(7, 2, 30);
    let held = CachedFeatures::build(&held_raw, data.featuriser().clone(), 128).unwrap();
    check_validation_changes_nothing(&data, &held, "features");
    let raw = bev_task().dataset(2, 3, 30);
    check_validation_changes_nothing(&raw, &held_raw, "rasters");
    // Held-out data of another kind than the training data is refused.
    let alg = Iris { config: tiny() };
    let err = alg
        .train_with(&data, Some(&held_raw), 4, &mut |_| {})
        .err()
        .expect("refused");
    assert!(format!("{err:#}").contains("held-out"), "{err:#}");
}

/// On a small held-out set of the goal task (3 episodes of 12 steps: 9 windows of c = 10, 36
/// transitions, all of them in the sample) the low level's `actor_loss` is the squared error,
/// by hand, of the actions it takes step by step (its acting path, from a zero hidden state
/// towards the window's last next state) against the label actions; the value's Monte-Carlo
/// gaps are Q₁ at the executed actions against the discounted returns summed by hand within
/// each episode; and every part's validation reads fixed draws (twice the same metrics) and
/// changes no weight.
#[test]
fn held_out_metrics_match_a_hand_computation() {
    let cfg = small();
    let data = goal_data(2, 20, 30);
    let held = goal_data(5, 3, 12);
    let set = ValidationSet::new(&held);
    let dev = Device::Cpu;

    // The low level.
    let mut actor = ActorLearner::new(&cfg, &data, 3).unwrap();
    fit_windows(
        &mut actor,
        &data,
        None,
        &mut agent_rng(6),
        50,
        64,
        C,
        25,
        "actor",
        &mut |_| {},
    )
    .unwrap();
    let m = actor.validate(&set).unwrap();
    let idx = set.window_indices(C);
    assert_eq!(idx, (0..9).collect::<Vec<_>>());
    let w = held.windows(&idx, C);
    let goal = Tensor::from_vec(w.next_obs.features.clone(), (w.len, 4), &dev).unwrap();
    let mut h = Tensor::zeros(
        (w.len, cfg.gru_hidden),
        agent_core::candle_core::DType::F32,
        &dev,
    )
    .unwrap();
    let mut sq = 0f64;
    for t in 0..C {
        let rows: Vec<f32> = (0..w.len)
            .flat_map(|j| w.obs.features[(j * C + t) * 4..(j * C + t + 1) * 4].to_vec())
            .collect();
        let f = Tensor::from_vec(rows, (w.len, 4), &dev).unwrap();
        let (a, next) = actor.decoder().step(&f, &goal, &h).unwrap();
        for (j, a) in a.to_vec2::<f32>().unwrap().iter().enumerate() {
            let label = &w.actions[(j * C + t) * 2..(j * C + t + 1) * 2];
            for (x, y) in a.iter().zip(label) {
                sq += ((x - y) as f64).powi(2);
            }
        }
        h = next;
    }
    let hand = sq / (w.len * C * 2) as f64;
    eprintln!("actor_loss {} (hand {hand})", m["actor_loss"]);
    assert!(
        (m["actor_loss"] - hand).abs() <= 1e-4 * hand.max(1e-3),
        "actor_loss {} against {hand} by hand",
        m["actor_loss"]
    );
    let before = weight_digest(actor.varmaps()[0].1).unwrap();
    assert_eq!(m, actor.validate(&set).unwrap());
    assert_eq!(before, weight_digest(actor.varmaps()[0].1).unwrap());

    // The proposal: fixed draws, no weight changed.
    let mut goals = GoalLearner::new(&cfg, &data, 3).unwrap();
    fit_windows(
        &mut goals,
        &data,
        None,
        &mut agent_rng(4),
        50,
        64,
        C,
        25,
        "goals",
        &mut |_| {},
    )
    .unwrap();
    let before = weight_digest(goals.varmaps()[0].1).unwrap();
    let m = goals.validate(&set).unwrap();
    assert_eq!(
        m,
        goals.validate(&set).unwrap(),
        "the proposal's draws are fixed"
    );
    assert_eq!(before, weight_digest(goals.varmaps()[0].1).unwrap());
    let elbo = m["goal_recon"] + cfg.goal_kl_weight * m["goal_kl"];
    assert!(
        (m["goal_loss"] - elbo).abs() <= 1e-5 * elbo.abs().max(1.0),
        "{m:?}"
    );

    // The value.
    let mut value = ValueLearner::new(&cfg, &data, 3).unwrap();
    fit(
        &mut value,
        &data,
        None,
        &mut agent_rng(5),
        50,
        64,
        25,
        "value",
        &mut |_| {},
    )
    .unwrap();
    let before = learner_digest(&value).unwrap();
    let m = value.validate(&set).unwrap();
    assert_eq!(
        m,
        value.validate(&set).unwrap(),
        "the value's draws are fixed"
    );
    assert_eq!(before, learner_digest(&value).unwrap());
    assert_eq!(set.indices(), (0..36).collect::<Vec<_>>().as_slice());
    let b = held.transitions(set.indices());
    let f = Tensor::from_vec(b.obs.features.clone(), (b.len, 4), &dev).unwrap();
    let a = Tensor::from_vec(b.executed.clone(), (b.len, 2), &dev).unwrap();
    let q1 = value.nets().critic().both(&f, &a).unwrap().0;
    let q1 = q1.to_vec1::<f32>().unwrap();
    let mut g = vec![0f64; 36];
    for ep in 0..3 {
        let mut acc = 0f64;
        for t in (0..12).rev() {
            acc = b.rewards[ep * 12 + t] as f64 + cfg.gamma * acc;
            g[ep * 12 + t] = acc;
        }
    }
    let gap = q1.iter().zip(&g).map(|(&q, g)| q as f64 - g).sum::<f64>() / 36.0;
    let abs = q1
        .iter()
        .zip(&g)
        .map(|(&q, g)| (q as f64 - g).abs())
        .sum::<f64>()
        / 36.0;
    eprintln!("value: {m:?}; by hand mc_gap {gap}, mc_loss {abs}");
    assert!(
        (m["q_mc_gap"] - gap).abs() < 1e-4 * abs.max(1.0),
        "{m:?} against {gap}"
    );
    assert!(
        (m["q_mc_loss"] - abs).abs() < 1e-4 * abs.max(1.0),
        "{m:?} against {abs}"
    );
    assert!(
        m["q_td_error"] >= 0.0 && m["sampler_loss"].is_finite(),
        "{m:?}"
    );
}
