//! Diagnostic: where does a 4.9 × 2.1 m box centred on a lane centre line, heading along it,
//! leave the drivable area? Prints the worst spots per town.
use sim::geom::box_corners;
use sim::map::town::{load_embedded, EMBEDDED_TOWNS};

fn main() {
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
