//! The embedded towns: they build, their routes plan and are connected, their structure has
//! the properties the simulator relies on, and the spec builder reports bad input clearly.

use glam::Vec2;
use sim::map::spec::build_town;
use sim::map::town::{is_training_town, load_embedded, parse_routes, TownError, EMBEDDED_TOWNS};
use sim::map::{JunctionControl, LaneGraph, LaneId, Town};

fn towns() -> Vec<(&'static str, Town)> {
    EMBEDDED_TOWNS
        .iter()
        .map(|&n| (n, load_embedded(n).unwrap_or_else(|e| panic!("{n}: {e}"))))
        .collect()
}

fn connected(g: &LaneGraph, a: LaneId, b: LaneId) -> bool {
    let l = g.lane(a);
    l.successors.contains(&b) || l.left_neighbour == Some(b) || l.right_neighbour == Some(b)
}

#[test]
fn every_route_plans_connected_and_in_range() {
    for (name, town) in towns() {
        assert!(
            town.routes.len() >= 20,
            "{name}: {} routes",
            town.routes.len()
        );
        for (i, r) in town.routes.iter().enumerate() {
            let route = town
                .plan(i)
                .unwrap_or_else(|e| panic!("{name} route {}: {e}", r.name));
            let len = route.length();
            assert!(
                (300.0..=1500.0).contains(&len),
                "{name} route {}: {len} m",
                r.name
            );
            for w in route.steps.windows(2) {
                assert!(
                    connected(&town.graph, w[0].lane, w[1].lane),
                    "{name} route {}: {} -> {} not connected",
                    r.name,
                    town.graph.lane(w[0].lane).name,
                    town.graph.lane(w[1].lane).name
                );
            }
        }
        // The fixed routes include turns at junctions and lane changes.
        let plans: Vec<_> = (0..town.routes.len())
            .map(|i| town.plan(i).unwrap())
            .collect();
        let turns = plans.iter().any(|p| {
            p.steps.iter().any(|s| {
                let l = town.graph.lane(s.lane);
                l.junction.is_some() && l.speed_limit < 25.0 / 3.6 + 1e-3
            })
        });
        assert!(turns, "{name}: no route turns at a junction");
        if name != "hamlet" {
            let changes = plans.iter().any(|p| {
                p.steps
                    .windows(2)
                    .any(|w| !town.graph.lane(w[0].lane).successors.contains(&w[1].lane))
            });
            assert!(changes, "{name}: no route changes lanes");
        }
    }
}

#[test]
fn lanes_and_connectors_are_linked() {
    for (name, town) in towns() {
        let g = &town.graph;
        for l in &g.lanes {
            // The embedded towns have no dead-end roads.
            assert!(
                !l.successors.is_empty(),
                "{name}: lane {} is a dead end",
                l.name
            );
            assert!(
                !l.predecessors.is_empty(),
                "{name}: lane {} is never entered",
                l.name
            );
        }
        for j in &g.junctions {
            assert!(
                !j.connectors.is_empty(),
                "{name}: junction {} is empty",
                j.name
            );
            assert!(j.polygon.len() >= 3);
            for &c in &j.connectors {
                let l = g.lane(c);
                assert_eq!(
                    l.junction.map(|x| &g.junctions[x as usize].name),
                    Some(&j.name)
                );
                assert_eq!(l.predecessors.len(), 1, "{name}: {}", l.name);
                assert_eq!(l.successors.len(), 1, "{name}: {}", l.name);
            }
        }
        if g.junctions
            .iter()
            .any(|j| j.control == JunctionControl::TrafficLight)
        {
            assert!(!g.light_groups.is_empty(), "{name}");
            assert!(!g.stop_lines.is_empty(), "{name}");
        }
        // Crossing connectors of one junction conflict with each other.
        for j in &g.junctions {
            for (k, &a) in j.connectors.iter().enumerate() {
                for &b in &j.connectors[k + 1..] {
                    let (la, lb) = (g.lane(a), g.lane(b));
                    if la.predecessors == lb.predecessors {
                        continue;
                    }
                    if cross(la.centre.points(), lb.centre.points()) {
                        assert!(
                            la.conflicts.contains(&b),
                            "{name}: {} x {}",
                            la.name,
                            lb.name
                        );
                        assert!(lb.conflicts.contains(&a));
                    }
                }
            }
        }
    }
}

fn cross(a: &[Vec2], b: &[Vec2]) -> bool {
    a.windows(2).any(|wa| {
        b.windows(2)
            .any(|wb| sim::geom::segments_intersect(wa[0], wa[1], wb[0], wb[1]))
    })
}

#[test]
fn town_characters() {
    let hamlet = load_embedded("hamlet").unwrap();
    assert!(!hamlet.graph.stop_signs.is_empty());
    assert!(!hamlet.graph.light_groups.is_empty());
    let downtown = load_embedded("downtown").unwrap();
    assert!(downtown
        .graph
        .junctions
        .iter()
        .any(|j| j.control == JunctionControl::Roundabout));
    assert!(downtown.graph.light_groups.len() >= 8);
    let gridtown = load_embedded("gridtown").unwrap();
    assert!(gridtown.graph.light_groups.len() >= 6);
    assert!(is_training_town("downtown") && !is_training_town("gridtown"));
    assert_eq!(EMBEDDED_TOWNS[4], "gridtown");
    let e = load_embedded("atlantis").unwrap_err();
    assert!(matches!(e, TownError::Unknown { .. }));
    assert!(e.to_string().contains("hamlet, downtown"), "{e}");
}

#[test]
fn drivable_on_lanes_not_beyond_roads() {
    for (name, town) in towns() {
        let g = &town.graph;
        for l in &g.lanes {
            for p in l.centre.resample(2.0) {
                assert!(g.is_drivable(p), "{name}: {} at {p}", l.name);
            }
        }
        // 20 m beyond the outer edge of a long lane's middle, away from everything else.
        let mut checked = 0;
        for (id, l) in g.lanes.iter().enumerate() {
            if l.junction.is_some() || l.length() < 60.0 {
                continue;
            }
            let pose = l.centre.pose_at(l.length() / 2.0);
            let p = pose.pos - pose.left() * (l.width / 2.0 + 20.0);
            // Only where no other lane comes near (open space, not the next street).
            if g.lanes_within(p, 25.0)
                .iter()
                .all(|h| h.lane == id as LaneId)
            {
                assert!(!g.is_drivable(p), "{name}: {p} beyond {}", l.name);
                checked += 1;
            }
        }
        assert!(checked > 0, "{name}: no open space next to a road");
    }
}

#[test]
fn bad_specs_name_file_and_item() {
    let good = "name = \"x\"\n[[node]]\nid = \"a\"\nx = 0.0\ny = 0.0\n[[node]]\nid = \"b\"\nx = 100.0\ny = 0.0\n[[road]]\nid = \"r\"\nfrom = \"a\"\nto = \"b\"\n";
    assert!(build_town(good, "good.toml").is_ok());
    let truncated = &good[..good.len() - 5];
    let e = build_town(truncated, "trunc.toml").unwrap_err().to_string();
    assert!(e.starts_with("trunc.toml:13:"), "{e}");
    let e = build_town(
        &good.replace("to = \"b\"", "to = \"b\"\nlanes = 2"),
        "key.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("key.toml:") && e.contains("lanes"), "{e}");
    let e = build_town(&good.replace("to = \"b\"", "to = \"q\""), "ref.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ref.toml") && e.contains("road 'r'") && e.contains("'q'"),
        "{e}"
    );
    let e = build_town(&format!("{good}lanes_forward = 0\n"), "zero.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("zero.toml: road 'r'") && e.contains("zero"),
        "{e}"
    );
    let e = parse_routes(
        "[[route]]\nname = \"a\"\nstart = [0.0, 0.0]\n",
        "r.routes.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("r.routes.toml") && e.contains("start_yaw_deg"),
        "{e}"
    );
}

#[test]
fn straight_two_lane_road_geometry() {
    let src = "name = \"s\"\n[[node]]\nid = \"a\"\nx = 0.0\ny = 10.0\n[[node]]\nid = \"b\"\nx = 0.0\ny = 210.0\n[[road]]\nid = \"r\"\nfrom = \"a\"\nto = \"b\"\nlanes_forward = 2\nlanes_backward = 0\nlane_width = 3.5\n";
    let g = build_town(src, "s.toml").unwrap();
    // Northbound: right of the reference line is +x.
    let f0 = g.lanes.iter().find(|l| l.name == "r:f0").unwrap();
    let f1 = g.lanes.iter().find(|l| l.name == "r:f1").unwrap();
    assert!(f0.centre.points().iter().all(|p| (p.x - 5.25).abs() < 1e-4));
    assert!(f1.centre.points().iter().all(|p| (p.x - 1.75).abs() < 1e-4));
    use sim::map::BoundaryKind::*;
    assert_eq!((f0.right_boundary, f0.left_boundary), (Solid, Broken));
    assert_eq!((f1.right_boundary, f1.left_boundary), (Broken, Solid));
}

/// Prints candidate evaluation routes for a town (`TOWN=downtown cargo test --release -p sim
/// --test suite generate_routes -- --ignored --nocapture`); the routes files were made with it.
#[test]
#[ignore]
fn generate_routes() {
    let name = std::env::var("TOWN").unwrap_or_else(|_| "hamlet".into());
    let (spec, _) = sim::map::town::embedded_sources(&name).unwrap();
    let g = build_town(spec, &name).unwrap();
    let cands: Vec<LaneId> = (0..g.lanes.len() as LaneId)
        .filter(|&l| g.lane(l).junction.is_none() && g.lane(l).length() > 30.0)
        .collect();
    let mut seed: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let (mut out, mut changes, mut tries) = (Vec::new(), 0, 0);
    let mut used_starts = std::collections::BTreeSet::new();
    while out.len() < 24 && tries < 100_000 {
        tries += 1;
        let a = cands[(next() % cands.len() as u64) as usize];
        let b = cands[(next() % cands.len() as u64) as usize];
        if a == b || used_starts.contains(&a) {
            continue;
        }
        let (la, lb) = (g.lane(a), g.lane(b));
        let start = la.centre.pose_at(la.length() * 0.3);
        let end = lb.centre.point_at(lb.length() * 0.6);
        let Ok(r) = g.plan_route(start.pos, start.yaw, end) else {
            continue;
        };
        if !(350.0..=1400.0).contains(&r.length()) {
            continue;
        }
        let turns = r
            .steps
            .iter()
            .filter(|s| g.lane(s.lane).junction.is_some() && g.lane(s.lane).speed_limit < 7.0)
            .count();
        let lc = r
            .steps
            .windows(2)
            .filter(|w| !g.lane(w[0].lane).successors.contains(&w[1].lane))
            .count();
        if turns == 0 {
            continue;
        }
        // Keep a share of lane-change routes where the town has multi-lane roads.
        if lc == 0
            && changes < 8
            && out.len() >= 16
            && g.lanes.iter().any(|l| l.left_neighbour.is_some())
        {
            continue;
        }
        changes += usize::from(lc > 0);
        used_starts.insert(a);
        out.push(format!(
            "[[route]]\nname = \"{name}_{:02}\"\n# {:.0} m, {} turns, {} lane changes, {} -> {}\nstart = [{:.2}, {:.2}]\nstart_yaw_deg = {:.1}\nend = [{:.2}, {:.2}]\n",
            out.len(),
            r.length(),
            turns,
            lc,
            la.name,
            lb.name,
            start.pos.x,
            start.pos.y,
            start.yaw.to_degrees(),
            end.x,
            end.y
        ));
    }
    println!("# Evaluation routes of {name}: generated by `generate_routes` in sim/tests/towns.rs\n# (deterministic random lane pairs, 350-1400 m, at least one turn).\n");
    println!("{}", out.join("\n"));
}

/// Prints each town's size and contents (`cargo test --release -p sim --test suite town_stats
/// -- --ignored --nocapture`).
#[test]
#[ignore]
fn town_stats() {
    for (name, town) in towns() {
        let g = &town.graph;
        let lens: Vec<f32> = (0..town.routes.len())
            .map(|i| town.plan(i).unwrap().length())
            .collect();
        let (lo, hi) = g.bounds;
        println!(
            "{name}: bounds ({:.0}, {:.0})-({:.0}, {:.0}) = {:.0} x {:.0} m, {} lanes ({} connectors), {:.0} m of road lanes, {} junctions ({} roundabout), {} light groups, {} stop lines, {} stop signs, {} walk paths, {} routes {:.0}-{:.0} m",
            lo.x, lo.y, hi.x, hi.y, hi.x - lo.x, hi.y - lo.y,
            g.lanes.len(),
            g.lanes.iter().filter(|l| l.junction.is_some()).count(),
            g.total_lane_length(),
            g.junctions.len(),
            g.junctions.iter().filter(|j| j.control == JunctionControl::Roundabout).count(),
            g.light_groups.len(),
            g.stop_lines.len(),
            g.stop_signs.len(),
            g.walk_paths.len(),
            lens.len(),
            lens.iter().cloned().fold(f32::INFINITY, f32::min),
            lens.iter().cloned().fold(0.0, f32::max),
        );
    }
}
