//! Diagnostic: where does a 4.9 × 2.1 m box centred on a lane centre line, heading along it,
//! leave the drivable area? Prints the worst spots per town.
use sim::geom::box_corners;
use sim::map::town::{load_embedded, EMBEDDED_TOWNS};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() == 4 {
        let town = load_embedded(&args[1]).expect("town");
        let p = glam::Vec2::new(args[2].parse().unwrap(), args[3].parse().unwrap());
        for (i, w) in town.graph.walk_paths.iter().enumerate() {
            let pr = w.line.project(p);
            if pr.distance < 3.0 || i == 72 || i == 18 {
                let pts = w.line.points();
                println!(
                    "path {i} crossing={} width={} d={:.2} from {:?} to {:?} len {:.1}",
                    w.crossing,
                    w.width,
                    pr.distance,
                    pts[0],
                    pts[pts.len() - 1],
                    w.line.length()
                );
            }
        }
        return;
    }
    for name in EMBEDDED_TOWNS {
        let town = load_embedded(name).expect("town");
        let g = &town.graph;
        let mut bad = 0;
        for (li, l) in g.lanes.iter().enumerate() {
            let mut s = 0.0;
            while s <= l.length() {
                let pose = l.centre.pose_at(s);
                let c = box_corners(&pose, 2.45, 1.05);
                if let Some(p) = c.iter().find(|p| !g.is_drivable(**p)) {
                    if bad < 15 {
                        println!(
                            "{name}: lane {li} '{}' junction {:?} s={s:.1}/{:.1} corner ({:.1},{:.1})",
                            l.name, l.junction, l.length(), p.x, p.y
                        );
                    }
                    bad += 1;
                }
                s += 0.5;
            }
        }
        println!("{name}: {bad} off samples");
    }
}

/// Walk paths through a point (diagnostic): `layout_probe TOWN X Y`.
#[allow(dead_code)]
fn paths_at() {}
