//! Fuzzed readers of the simulator: SUMO networks, town specs, routes files and dataset chunks.
//!
//! Every reader of outside input must refuse a broken file with an error that names the file
//! and the element, key or position that is wrong, and must never panic, hang, size a buffer
//! from a corrupt length field, or accept a value (NaN, a negative width, a coordinate of
//! 1e30) that would poison the simulation later. Each test below mutates real inputs (the
//! hand-written test nets, CARLA's towns when `../shared/maps/carla` exists, the embedded
//! towns, a dataset chunk recorded here) with `sim::fuzzing`'s seeded, structure-aware
//! mutator, thousands of times, and checks on every case:
//!
//! * no panic, no case over the time budget, no single allocation over 256 MB;
//! * a refusal names the file and says where (element, key, line or byte);
//! * an accepted input is usable: its lane graph has finite geometry within the limits and
//!   an episode on it runs; its routes are finite; its episodes render.
//!
//! `FUZZ_CASES=100000` runs 50× the default number of cases; `FUZZ_ONLY=<case>` one case.
//! The focused regression tests at the end pin each bug the fuzzers found.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use sim::bev::{Bev, BevConfig, BevRenderer};
use sim::dataset::record::{infraction_bits, EpisodeRecorder};
use sim::dataset::{Dataset, EpisodeMeta, Step};
use sim::fuzzing::{self, cases, named_error, scratch_dir, Mutator, Verdict, XmlMap};
use sim::map::sumo::{load_net, parse_net};
use sim::map::town::{embedded_sources, load_embedded, parse_routes};
use sim::map::{build_town, LaneGraph};
use sim::pilot::RouteFollower;
use sim::weather::Weather;
use sim::{Env, Scenario};

#[global_allocator]
static ALLOC: fuzzing::TrackingAlloc = fuzzing::TrackingAlloc;

/// The hand-written test net of `sumo.rs`.
const TINY: &str = include_str!("../data/tiny_tl.net.xml");
const TINY_NAME: &str = "tiny_tl.net.xml";

/// A second seed with what TINY lacks: an all-way stop, a roundabout node, a split internal
/// lane, a crossing, a walking area, a type with permissions, an internal junction.
const STOPS: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20">
    <type id="res" speed="8.33" width="3.00" disallow="pedestrian"/>
    <edge id="a" from="A" to="C" type="res">
        <lane id="a_0" index="0" allow="pedestrian" width="2.00" shape="0.00,-4.50 50.00,-4.50"/>
        <lane id="a_1" index="1" shape="0.00,-1.50 50.00,-1.50"/>
        <lane id="a_2" index="2" shape="0.00,1.50 50.00,1.50"/>
    </edge>
    <edge id="b" from="C" to="B"><lane id="b_0" index="0" speed="10" shape="60.00,-1.50 100.00,-1.50"/></edge>
    <edge id="c" from="C" to="D"><lane id="c_0" index="0" speed="10" shape="55.00,5.00 55.00,40.00"/></edge>
    <edge id=":C_0" function="internal">
        <lane id=":C_0_0" index="0" speed="5" shape="50.00,-1.50 50.00,-1.50"/>
    </edge>
    <edge id=":C_1" function="internal">
        <lane id=":C_1_0" index="0" speed="4" shape="50.00,1.50 53.00,2.00 55.00,5.00"/>
    </edge>
    <edge id=":C_c0" function="crossing" crossingEdges="b">
        <lane id=":C_c0_0" index="0" allow="pedestrian" width="4.00" shape="61.00,-5.00 61.00,5.00"/>
    </edge>
    <edge id=":C_w0" function="walkingarea">
        <lane id=":C_w0_0" index="0" allow="pedestrian" width="2.00" shape="50.00,-6.00 52.00,-6.00 52.00,-4.00"/>
    </edge>
    <junction id="C" type="allway_stop" incLanes="a_1 a_2" intLanes=":C_0_0 :C_1_0" shape="50.00,-5.00 60.00,-5.00 60.00,5.00 50.00,5.00"/>
    <junction id="A" type="dead_end" incLanes="" intLanes=""/>
    <junction id=":C_j" type="internal" incLanes="" intLanes=":C_0_0"/>
    <roundabout nodes="C" edges="a b"/>
    <connection from="a" to="b" fromLane="1" toLane="0" via=":C_0_0" state="w"/>
    <connection from="a" to="c" fromLane="2" toLane="0" via=":C_1_0" state="m"/>
    <connection from=":C_0" to="b" fromLane="0" toLane="0" state="M"/>
</net>
"#;
const STOPS_NAME: &str = "stops.net.xml";

/// Where a SUMO error may point: an XML position or one of the importer's element names.
const XML_LOCATORS: &[&str] = &[
    "line ",
    "element <",
    "lane '",
    "edge '",
    "type '",
    "junction '",
    "connection ",
    "tlLogic '",
    "phase ",
    "light group '",
    "walk path ",
    "stop sign ",
    "has no lanes",
    "cannot read",
];

/// Where a spec or routes error may point: a TOML position or an item.
const TOML_LOCATORS: &[&str] = &[
    "node '",
    "road '",
    "route '",
    "defaults",
    "town '",
    "lane '",
    "light group '",
    "junction '",
    "walk path ",
    "stop sign ",
    "has no lanes",
];

/// Applies 1–3 structure-aware or text mutations to an XML seed.
fn mutate_xml(m: &mut Mutator, seed: &str, seed_map: &XmlMap) -> String {
    let mut cur = m.xml(seed, seed_map);
    for _ in 1..m.count(3) {
        let map = XmlMap::new(&cur);
        cur = m.xml(&cur, &map);
    }
    cur
}

/// The property every accepted lane graph must have: finite geometry inside the limits, valid
/// references, answering queries, and a short episode on it running with finite poses.
fn check_graph(g: &LaneGraph, drive: bool) -> Result<(), String> {
    let bad = |what: String| Err(format!("accepted a graph with {what}"));
    for l in &g.lanes {
        if !l
            .centre
            .points()
            .iter()
            .all(|p| p.is_finite() && p.abs().max_element() <= sim::map::MAX_COORDINATE)
        {
            return bad(format!("lane '{}' outside the coordinate limits", l.name));
        }
        if !(l.width.is_finite() && l.width > 0.5 && l.width < 20.0) {
            return bad(format!("lane '{}' of width {}", l.name, l.width));
        }
        if !(l.speed_limit.is_finite()
            && l.speed_limit > 0.0
            && l.speed_limit <= sim::map::MAX_SPEED_LIMIT)
        {
            return bad(format!("lane '{}' of speed {}", l.name, l.speed_limit));
        }
        if !(l.length().is_finite() && l.length() > 0.0) {
            return bad(format!("lane '{}' of length {}", l.name, l.length()));
        }
    }
    for j in &g.junctions {
        if !j.polygon.iter().all(|p| p.is_finite()) {
            return bad(format!("junction '{}' with a non-finite polygon", j.name));
        }
    }
    for (i, w) in g.walk_paths.iter().enumerate() {
        if !(w.width.is_finite() && w.width > 0.0 && w.line.length().is_finite()) {
            return bad(format!("walk path {i} of width {}", w.width));
        }
    }
    for lg in &g.light_groups {
        if !lg.offset.is_finite() || lg.phases.iter().any(|p| !p.duration.is_finite()) {
            return bad(format!("light group '{}' with non-finite timing", lg.name));
        }
    }
    if !(g.bounds.0.is_finite() && g.bounds.1.is_finite()) {
        return bad("non-finite bounds".into());
    }
    // Queries answer (and do not hang) everywhere, signals at any time.
    for l in g.lanes.iter().take(50) {
        let p = l.centre.points()[0];
        g.nearest_lane(p, 5.0);
        g.is_drivable(p);
        g.lanes_within(p, 10.0);
    }
    for (gi, lg) in g.light_groups.iter().enumerate() {
        for t in [0.0, 1e4, 3e7] {
            for link in 0..lg.phases[0].states.len() {
                g.signal_state(
                    sim::map::SignalLink {
                        group: gi as u32,
                        link,
                    },
                    t,
                );
            }
        }
    }
    if drive {
        drive_on(g)?;
    }
    Ok(())
}

/// A 20-step episode with a few vehicles and walkers on the first lane that has a successor.
fn drive_on(g: &LaneGraph) -> Result<(), String> {
    let Some((a, l)) = g
        .lanes
        .iter()
        .enumerate()
        .find(|(_, l)| !l.successors.is_empty())
    else {
        return Ok(());
    };
    let b = l.successors[0];
    let Ok(route) = g.plan_between(a as u32, 0.0, b, g.lane(b).length() * 0.5) else {
        return Ok(());
    };
    let graph = Arc::new(g.clone());
    let mut env = Env::new(graph, Scenario::new(route, Weather::WetNoon, 3, 3, 11));
    let f = RouteFollower::default();
    for _ in 0..20 {
        let a = f.drive(&env);
        let r = env.step(a);
        if !(r.ego.pose.pos.is_finite() && r.ego.pose.yaw.is_finite()) {
            return Err(format!("the ego's pose became {:?}", r.ego.pose));
        }
        if r.termination.is_some() {
            break;
        }
    }
    Ok(())
}

/// Reads `input` as a SUMO net named `name`: from text, or (every fourth case, and whenever
/// it is not UTF-8) from a file, so that `load_net` names the path.
fn check_net(input: &[u8], name: &str, drive: bool, via_file: bool) -> Result<Verdict, String> {
    let (res, file) = match std::str::from_utf8(input) {
        Ok(text) if !via_file => (parse_net(text, name), name.to_string()),
        _ => {
            let dir = scratch_dir("sumo");
            let path = dir.join(name);
            std::fs::write(&path, input).map_err(|e| e.to_string())?;
            (load_net(&path), path.display().to_string())
        }
    };
    match res {
        Ok(g) => check_graph(&g, drive).map(|_| Verdict::Accepted),
        Err(e) => named_error(&e.to_string(), &file, XML_LOCATORS),
    }
}

fn fuzz_net(target: &str, seed: &'static str, name: &'static str, n: usize, drive: bool) {
    assert!(parse_net(seed, name).is_ok(), "the seed {name} must import");
    let map = XmlMap::new(seed);
    fuzzing::run(
        target,
        n,
        |m, i| {
            if m.chance(0.15) {
                let mut b = seed.as_bytes().to_vec();
                for _ in 0..m.count(4) {
                    b = m.bytes(&b);
                }
                return b;
            }
            let _ = i;
            mutate_xml(m, seed, &map).into_bytes()
        },
        move |input| {
            // Every fourth case through a file (`load_net`), decided by the input itself so
            // that a case replays alike.
            let via_file = input.len() % 4 == 0;
            check_net(input, name, drive, via_file)
        },
    );
}

#[test]
fn fuzz_sumo_test_nets() {
    fuzz_net("sumo-tiny", TINY, TINY_NAME, cases(1200), true);
    fuzz_net("sumo-stops", STOPS, STOPS_NAME, cases(800), true);
}

/// CARLA's towns as seeds, when `../shared/maps/carla` exists (never copied into the project).
fn carla_dir() -> Option<PathBuf> {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::iter::once(manifest.join("../../shared/maps/carla"))
        .chain(manifest.ancestors().map(|a| a.join("shared/maps/carla")))
        .find(|d| d.is_dir())
}

#[test]
fn fuzz_sumo_carla_towns() {
    let Some(dir) = carla_dir() else {
        sim::skip::skip(
            "the CARLA town fuzz cases",
            "../shared/maps/carla was not found next to the project",
        );
        return;
    };
    let mut towns: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("the CARLA folder reads")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".net.xml"))
        .collect();
    towns.sort();
    for path in towns {
        let name: &'static str = Box::leak(
            path.file_name()
                .expect("a file name")
                .to_string_lossy()
                .into_owned()
                .into_boxed_str(),
        );
        let text: &'static str = Box::leak(
            std::fs::read_to_string(&path)
                .expect("a CARLA town reads")
                .into_boxed_str(),
        );
        fuzz_net(&format!("sumo-{name}"), text, name, cases(25), false);
    }
}

// ---- Town specs and routes -------------------------------------------------------------------

/// The embedded towns as seeds, the small ones more often (a build costs 1–20 ms).
const SPEC_SEEDS: &[(&str, usize)] = &[
    ("hamlet", 1200),
    ("ringroad", 400),
    ("downtown", 200),
    ("boulevard", 100),
    ("gridtown", 100),
];

fn mutate_toml(m: &mut Mutator, seed: &str) -> Vec<u8> {
    if m.chance(0.1) {
        let mut b = seed.as_bytes().to_vec();
        for _ in 0..m.count(3) {
            b = m.bytes(&b);
        }
        return b;
    }
    let mut cur = m.toml(seed);
    for _ in 1..m.count(3) {
        cur = m.toml(&cur);
    }
    cur.into_bytes()
}

#[test]
fn fuzz_town_specs() {
    for &(town, n) in SPEC_SEEDS {
        let (spec, _) = embedded_sources(town).expect("an embedded town");
        let name: &'static str = Box::leak(format!("maps/{town}.toml").into_boxed_str());
        fuzzing::run(
            &format!("spec-{town}"),
            cases(n),
            |m, _| mutate_toml(m, spec),
            move |input| {
                let text = String::from_utf8_lossy(input);
                match build_town(&text, name) {
                    Ok(g) => check_graph(&g, true).map(|_| Verdict::Accepted),
                    Err(e) => {
                        let msg = e.to_string();
                        // A TOML error has `file:line:column:`; the others name an item.
                        if msg.starts_with(&format!("{name}:"))
                            && msg[name.len() + 1..]
                                .split(':')
                                .next()
                                .is_some_and(|l| l.parse::<usize>().is_ok_and(|l| l > 0))
                        {
                            return Ok(Verdict::Rejected);
                        }
                        named_error(&msg, name, TOML_LOCATORS)
                    }
                }
            },
        );
    }
}

#[test]
fn fuzz_routes_files() {
    let (_, routes) = embedded_sources("downtown").expect("downtown");
    let name = "maps/downtown.routes.toml";
    fuzzing::run(
        "routes",
        cases(2000),
        |m, _| mutate_toml(m, routes),
        move |input| {
            let text = String::from_utf8_lossy(input);
            match parse_routes(&text, name) {
                Ok(rs) => {
                    for r in &rs {
                        if !(r.start.is_finite() && r.end.is_finite() && r.start_yaw.is_finite()) {
                            return Err(format!("accepted route '{}' with {r:?}", r.name));
                        }
                        if r.start.abs().max_element() > sim::map::MAX_COORDINATE
                            || r.end.abs().max_element() > sim::map::MAX_COORDINATE
                        {
                            return Err(format!("accepted route '{}' far off any map", r.name));
                        }
                    }
                    Ok(Verdict::Accepted)
                }
                Err(e) => {
                    let msg = e.to_string();
                    let line = msg
                        .strip_prefix(&format!("{name}:"))
                        .and_then(|r| r.split(':').next())
                        .is_some_and(|l| l.parse::<usize>().is_ok_and(|l| l > 0));
                    if line {
                        Ok(Verdict::Rejected)
                    } else {
                        named_error(&msg, name, TOML_LOCATORS)
                    }
                }
            }
        },
    );
}

// ---- Dataset chunks ------------------------------------------------------------------------

/// A real chunk: two short episodes of downtown with traffic, as the collection records them.
fn recorded_chunk() -> (Arc<LaneGraph>, Dataset) {
    let town = load_embedded("downtown").expect("downtown");
    let graph = Arc::new(town.graph.clone());
    let mut episodes = Vec::new();
    for (route, steps) in [(3usize, 25usize), (7, 12)] {
        let mut env = Env::new(
            graph.clone(),
            Scenario::new(town.plan(route).unwrap(), Weather::WetNoon, 30, 20, 5),
        );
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
                    reward: 0.5,
                    terminal: r.termination.is_some(),
                    timeout: false,
                    infractions: infraction_bits(&r.events),
                },
            );
        }
        let meta = EpisodeMeta {
            town: "downtown".into(),
            route: route.to_string(),
            weather: "WetNoon".into(),
            seed: 5,
            termination: "step_limit".into(),
        };
        episodes.push(rec.finish(&env, meta));
    }
    (
        graph,
        Dataset {
            config: "{\"fuzz\":1}".into(),
            episodes,
        },
    )
}

/// A structural mutation of the decoded dataset (re-encoded with a valid checksum).
fn mutate_dataset(m: &mut Mutator, ds: &Dataset) -> Vec<u8> {
    let mut d = ds.clone();
    let e = m.below(d.episodes.len());
    let ep = &mut d.episodes[e];
    let bad = m.pick(&[
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        3.4e38,
        -1e30,
        1e7,
    ]);
    let k = m.below(ep.states.len());
    match m.below(12) {
        0 => {
            ep.states.pop();
            m.note(format!("episode {e}: drop the last state"));
        }
        1 => {
            ep.steps.pop();
            m.note(format!("episode {e}: drop the last step"));
        }
        2 => {
            let n = m.below(2);
            ep.route.truncate(n);
            m.note(format!("episode {e}: route cut to {n} points"));
        }
        3 => {
            let i = m.below(ep.route.len());
            ep.route[i].x = bad;
            m.note(format!("episode {e}: route point {i} x = {bad}"));
        }
        4 => {
            ep.states[k].ego.pos.y = bad;
            m.note(format!("episode {e}: state {k} ego y = {bad}"));
        }
        5 => {
            ep.states[k].ego.yaw = bad;
            m.note(format!("episode {e}: state {k} ego yaw = {bad}"));
        }
        6 => {
            ep.states[k].velocity.x = bad;
            m.note(format!("episode {e}: state {k} velocity = {bad}"));
        }
        7 => {
            ep.states[k].control.steer = bad;
            m.note(format!("episode {e}: state {k} steer = {bad}"));
        }
        8 => {
            let v = m.pick(&[u32::MAX, ep.route.len() as u32, 1 << 31]);
            ep.states[k].route_index = v;
            m.note(format!("episode {e}: state {k} route index = {v}"));
        }
        9 => match ep.states[k].snapshot.vehicles.first_mut() {
            Some(b) => {
                b.half_length = bad;
                m.note(format!(
                    "episode {e}: state {k} vehicle 0 half length = {bad}"
                ));
            }
            None => {
                ep.states[k].snapshot.stop_sign = Some([glam::Vec2::splat(bad); 4]);
                m.note(format!("episode {e}: state {k} stop sign at {bad}"));
            }
        },
        10 => {
            let s = m.below(ep.steps.len());
            if m.chance(0.5) {
                ep.steps[s].label.accel = bad;
            } else {
                ep.steps[s].reward = bad;
            }
            m.note(format!("episode {e}: step {s} label or reward = {bad}"));
        }
        _ => {
            let s = m.below(ep.steps.len());
            let w = m.below(ep.states[k].snapshot.walkers.len().max(1));
            if let Some(b) = ep.states[k].snapshot.walkers.get_mut(w) {
                b.pose.pos.x = bad;
            }
            ep.steps[s].executed.steer = bad;
            m.note(format!(
                "episode {e}: state {k} walker {w} x and step {s} executed = {bad}"
            ));
        }
    }
    d.to_bytes()
}

/// The property every accepted dataset must have: episodes consistent, values finite, and
/// every episode's first and last state rendering.
fn check_dataset(ds: &Dataset, renderer: &Mutex<(BevRenderer, Bev)>) -> Result<(), String> {
    for (e, ep) in ds.episodes.iter().enumerate() {
        let bad = |what: String| Err(format!("accepted episode {e} with {what}"));
        if ep.states.len() != ep.steps.len() + 1 {
            return bad(format!(
                "{} states for {} steps",
                ep.states.len(),
                ep.steps.len()
            ));
        }
        if ep.route.len() < 2 || !ep.route.iter().all(|p| p.is_finite()) {
            return bad(format!("a route of {} points", ep.route.len()));
        }
        for (k, s) in ep.states.iter().enumerate() {
            let finite = s.ego.pos.is_finite()
                && s.ego.yaw.is_finite()
                && s.velocity.is_finite()
                && [s.control.throttle, s.control.brake, s.control.steer]
                    .iter()
                    .all(|x| x.is_finite())
                && s.snapshot
                    .vehicles
                    .iter()
                    .chain(&s.snapshot.walkers)
                    .all(|b| {
                        b.pose.pos.is_finite()
                            && b.pose.yaw.is_finite()
                            && b.half_length.is_finite()
                            && b.half_width.is_finite()
                    })
                && s.snapshot
                    .lights
                    .iter()
                    .all(|l| l.a.is_finite() && l.b.is_finite())
                && s.snapshot
                    .stop_sign
                    .is_none_or(|z| z.iter().all(|p| p.is_finite()));
            if !finite {
                return bad(format!("a non-finite value in state {k}"));
            }
            if s.route_index as usize >= ep.route.len() {
                return bad(format!("route index {} in state {k}", s.route_index));
            }
        }
        for (k, s) in ep.steps.iter().enumerate() {
            let v = [
                s.label.steer,
                s.label.accel,
                s.executed.steer,
                s.executed.accel,
                s.reward,
            ];
            if !v.iter().all(|x| x.is_finite()) {
                return bad(format!("a non-finite value in step {k}: {v:?}"));
            }
        }
        let mut guard = renderer.lock().unwrap_or_else(|p| p.into_inner());
        let (r, bev) = &mut *guard;
        ep.observation(0, r, bev);
        ep.observation(ep.states.len() - 1, r, bev);
    }
    Ok(())
}

/// Where a dataset error may point.
const DATASET_LOCATORS: &[&str] = &[
    "magic",
    "version",
    "end marker",
    "checksum",
    "header",
    "at byte",
    "cannot read",
];

#[test]
fn fuzz_dataset_chunks() {
    let (graph, ds) = recorded_chunk();
    let seed = ds.to_bytes();
    let fields = fuzzing::dataset_fields(&seed);
    assert_eq!(Dataset::from_bytes(&seed, "seed").unwrap(), ds);
    let name = "cache/data/downtown-0000-fuzz.drvsimds";
    let renderer = Mutex::new((
        BevRenderer::new(&graph, BevConfig::new(64)),
        Bev::new(BevConfig::new(64)),
    ));
    let body = seed[..seed.len() - 16].to_vec();
    fuzzing::run(
        "dataset",
        cases(2000),
        |m, _| match m.below(10) {
            // Raw damage: the checksum or the framing must catch it.
            0 | 1 => {
                let mut b = seed.clone();
                for _ in 0..m.count(3) {
                    b = m.bytes(&b);
                }
                b
            }
            // Damage behind a valid checksum: the parser itself must hold.
            2..=4 => {
                let mut b = body.clone();
                for _ in 0..m.count(3) {
                    b = m.bytes(&b);
                }
                fuzzing::reseal_dataset(&b)
            }
            // A corrupt length or count field behind a valid checksum.
            5..=7 => {
                let (at, what) = m.pick(&fields);
                let mut b = body.clone();
                let v = m.pick(&[0u32, 1, 2, 0x7fff_ffff, 0xffff_ffff, 0x8000_0000, 1 << 20]);
                let v = if m.chance(0.3) {
                    u32::from_le_bytes(b[at..at + 4].try_into().unwrap()).wrapping_add(1)
                } else {
                    v
                };
                if what == "stop-sign flag" {
                    b[at] = v as u8;
                } else {
                    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
                }
                m.note(format!("{what} at byte {at} = {v}"));
                fuzzing::reseal_dataset(&b)
            }
            // A well-formed file of inconsistent or non-finite content.
            _ => mutate_dataset(m, &ds),
        },
        move |input| match Dataset::from_bytes(input, name) {
            Ok(d) => check_dataset(&d, &renderer).map(|_| Verdict::Accepted),
            Err(e) => named_error(&e.to_string(), name, DATASET_LOCATORS),
        },
    );
}

// ---- Regressions: one test per bug the fuzzers found ---------------------------------------

fn sumo_error(xml: &str) -> String {
    parse_net(xml, TINY_NAME)
        .expect_err("the net must be refused")
        .to_string()
}

/// A lane 100 km out used to size the spatial index's grid from the map's extent (10 m
/// cells: 10^14 cells for a coordinate of 1e9, an abort); far coordinates are now an error
/// and a large map gets coarser cells.
#[test]
fn regression_far_coordinates_do_not_size_the_index() {
    let far = TINY.replace("60.00,1.75 120.00,1.75", "60.00,1.75 1e9,1.75");
    let e = sumo_error(&far);
    assert!(
        e.contains(TINY_NAME) && e.contains("lane 'out_1'") && e.contains("100000"),
        "{e}"
    );
    // 90 km of lane: accepted, with a grid of at most 2^20 cells, and queries still exact.
    let wide = TINY.replace("60.00,1.75 120.00,1.75", "60.00,1.75 90000.00,90000.00");
    let g = parse_net(&wide, TINY_NAME).unwrap();
    let out1 = g.lanes.iter().position(|l| l.name == "out_1").unwrap() as u32;
    let lane = g.lane(out1);
    let mid = lane.centre.point_at(lane.length() / 2.0);
    let hit = g
        .nearest_lane(mid + glam::Vec2::new(0.0, 0.5), 5.0)
        .unwrap();
    assert_eq!(hit.lane, out1);
    assert!(g.is_drivable(mid));
    assert!(!g.is_drivable(mid + glam::Vec2::new(30.0, -30.0)));
}

/// `index="4294967296"` used to size the edge's lane table (a 64 GB allocation).
#[test]
fn regression_huge_lane_index_is_refused() {
    let e = sumo_error(&TINY.replace(r#"id="in_2" index="2""#, r#"id="in_2" index="4294967296""#));
    assert!(
        e.contains("lane 'in_2'") && e.contains("'index'") && e.contains("4294967296"),
        "{e}"
    );
}

/// Two lanes of one edge with the same index: the second silently took the first's place.
#[test]
fn regression_duplicate_lane_index_is_refused() {
    let e = sumo_error(&TINY.replace(r#"id="in_2" index="2""#, r#"id="in_2" index="1""#));
    assert!(
        e.contains("lane 'in_2'") && e.contains("index 1") && e.contains("'in_1'"),
        "{e}"
    );
}

/// A speed of 3.4e38 m/s (finite) was accepted as a speed limit.
#[test]
fn regression_absurd_speed_limit_is_refused() {
    let e = sumo_error(&TINY.replacen(r#"speed="11.11""#, r#"speed="3.4e38""#, 1));
    assert!(
        e.contains("lane 'out_0'") && e.contains("speed limit"),
        "{e}"
    );
}

/// A sidewalk 10 km wide, or with a shape that is not a list of points, became (or silently
/// failed to become) a walk path.
#[test]
fn regression_walk_lanes_are_checked() {
    let e = sumo_error(&TINY.replace(
        r#"width="2.00" shape="0.00,-4.50"#,
        r#"width="1e4" shape="0.00,-4.50"#,
    ));
    assert!(e.contains("lane 'in_0'") && e.contains("walk path"), "{e}");
    let e = sumo_error(&TINY.replace(
        r#"shape="0.00,-4.50 50.00,-4.50""#,
        r#"shape="0.00,-4.50 x,-4.50""#,
    ));
    assert!(e.contains("lane 'in_0'") && e.contains("'shape'"), "{e}");
}

/// Phase durations whose sum overflows made an infinite cycle.
#[test]
fn regression_infinite_light_cycle_is_refused() {
    let xml = TINY
        .replace(r#"duration="30""#, r#"duration="3e38""#)
        .replace(r#"duration="27""#, r#"duration="3e38""#);
    let e = sumo_error(&xml);
    assert!(e.contains("light group 'C'") && e.contains("cycle"), "{e}");
}

/// A file that is not UTF-8 was "cannot read the file", with no position.
#[test]
fn regression_non_utf8_net_names_the_position() {
    let mut bytes = TINY.as_bytes().to_vec();
    let at = TINY.find("<edge id=\"in\"").unwrap();
    bytes[at + 3] = 0xff;
    let dir = scratch_dir("utf8");
    let path = dir.join("bad.net.xml");
    std::fs::write(&path, bytes).unwrap();
    let e = load_net(&path).unwrap_err().to_string();
    let line = TINY[..at].matches('\n').count() + 1;
    assert!(
        e.contains(&path.display().to_string())
            && e.contains(&format!("line {line}"))
            && e.contains("UTF-8"),
        "{e}"
    );
}

const STRAIGHT: &str = r#"
name = "straight"
[[node]]
id = "a"
x = 0.0
y = 0.0
[[node]]
id = "b"
x = 100.0
y = 0.0
[[road]]
id = "r"
from = "a"
to = "b"
via = [[50.0, 0.0]]
"#;

/// A node at x = 3.4e38 (finite) made the builder sample a road of 3.4e38 m every 5 m
/// (`usize::MAX` points); via points and arc centres likewise.
#[test]
fn regression_far_spec_coordinates_are_refused() {
    let e = build_town(&STRAIGHT.replace("x = 100.0", "x = 3.4e38"), "s.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("s.toml") && e.contains("node 'b'"), "{e}");
    let e = build_town(
        &STRAIGHT.replace("[[50.0, 0.0]]", "[[50.0, 1e30]]"),
        "s.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("road 'r'") && e.contains("via point"), "{e}");
    let arc = STRAIGHT.replace("via = [[50.0, 0.0]]", "arc_center = [50.0, 1e30]");
    let e = build_town(&arc, "s.toml").unwrap_err().to_string();
    assert!(e.contains("road 'r'") && e.contains("arc_center"), "{e}");
}

/// `toml` fills `[f32; 2]` from the first two elements of a longer array and drops the
/// rest: `via = [[50, 0, 7]]` and `start = [1, 2, 3]` were read without a word.
#[test]
fn regression_points_of_three_numbers_are_refused() {
    let e = build_town(
        &STRAIGHT.replace("[[50.0, 0.0]]", "[[50.0, 0.0, 7.0]]"),
        "s.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("s.toml") && e.contains("via") && e.contains("2 numbers"),
        "{e}"
    );
    let routes =
        "[[route]]\nname = \"r\"\nstart = [1.0, 2.0, 3.0]\nstart_yaw_deg = 0.0\nend = [5.0, 6.0]\n";
    let e = parse_routes(routes, "r.routes.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("r.routes.toml") && e.contains("start") && e.contains("2 numbers"),
        "{e}"
    );
    let far = routes.replace("[1.0, 2.0, 3.0]", "[1.0, 3.4e38]");
    let e = parse_routes(&far, "r.routes.toml").unwrap_err().to_string();
    assert!(e.contains("route 'r'") && e.contains("100000"), "{e}");
}

/// A dataset episode of one route point, or of states and steps that disagree, or with a
/// route index past its route, passed the reader and then panicked (`route_polyline`'s
/// `expect`) or indexed out of bounds when rendered; NaN poses, actions and rewards went
/// through to training; a stop-sign flag of 2 was read as "none" and the rest of the file
/// misread; unparsable metadata was reported as a truncation.
#[test]
fn regression_inconsistent_dataset_episodes_are_refused() {
    let (_, ds) = recorded_chunk();
    let refuse = |d: &Dataset, needles: &[&str]| {
        let e = Dataset::from_bytes(&d.to_bytes(), "chunk.drvsimds")
            .expect_err("the chunk must be refused")
            .to_string();
        assert!(e.contains("chunk.drvsimds"), "{e}");
        for n in needles {
            assert!(e.contains(n), "'{e}' does not mention '{n}'");
        }
    };
    let mut d = ds.clone();
    d.episodes[1].route.truncate(1);
    refuse(&d, &["episode 1", "route"]);
    let mut d = ds.clone();
    d.episodes[0].steps.pop();
    refuse(&d, &["episode 0", "states for"]);
    let mut d = ds.clone();
    d.episodes[0].states[3].route_index = u32::MAX;
    refuse(&d, &["episode 0, state 3, route index"]);
    let mut d = ds.clone();
    d.episodes[1].states[2].ego.yaw = f32::NAN;
    refuse(&d, &["episode 1, state 2, ego, heading", "NaN"]);
    let mut d = ds.clone();
    d.episodes[0].steps[4].reward = f32::INFINITY;
    refuse(&d, &["episode 0, step 4, reward"]);
    // A flag byte of 2 behind a valid checksum.
    let bytes = ds.to_bytes();
    let (flag, _) = fuzzing::dataset_fields(&bytes)
        .into_iter()
        .find(|(_, w)| *w == "stop-sign flag")
        .unwrap();
    let mut body = bytes[..bytes.len() - 16].to_vec();
    body[flag] = 2;
    let e = Dataset::from_bytes(&fuzzing::reseal_dataset(&body), "chunk.drvsimds")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("state 0, stop-sign flag") && e.contains("neither"),
        "{e}"
    );
    // Metadata that is not JSON.
    let mut body = bytes[..bytes.len() - 16].to_vec();
    let meta = body.windows(7).position(|w| w == b"{\"town\"").unwrap();
    body[meta] = b'[';
    let e = Dataset::from_bytes(&fuzzing::reseal_dataset(&body), "chunk.drvsimds")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("episode 0, metadata") && e.contains("JSON"),
        "{e}"
    );
    // Bytes after the last episode.
    let mut body = bytes[..bytes.len() - 16].to_vec();
    body.extend_from_slice(&[0; 5]);
    let e = Dataset::from_bytes(&fuzzing::reseal_dataset(&body), "chunk.drvsimds")
        .unwrap_err()
        .to_string();
    assert!(e.contains("5 unread bytes"), "{e}");
}
