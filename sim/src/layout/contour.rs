//! The zero contour of a [`Field`] as polylines: marching squares, chaining and
//! Douglas–Peucker simplification.
//!
//! A node is inside when its value is negative. Each cell whose corners disagree emits one
//! segment (two at a saddle, split by the cell-centre mean) between points on its edges,
//! placed by linear interpolation, so the contour follows the true zero level to well under
//! a node spacing. Points are keyed by the grid edge they lie on, so neighbouring cells share
//! them exactly and the segments chain into closed loops (the field's border nodes are never
//! inside). Everything runs in the grid's scan order: the output is deterministic.

use std::collections::HashMap;

use glam::Vec2;

use super::field::Field;

/// Cell edges: bottom, right, top, left.
#[derive(Clone, Copy)]
enum Edge {
    B,
    R,
    T,
    L,
}

/// The segments of a cell by its inside-corner mask (bit 0 bottom-left, 1 bottom-right,
/// 2 top-right, 3 top-left) and, for the two saddles, whether the centre is inside.
fn cell_segments(mask: u8, centre_inside: bool) -> &'static [(Edge, Edge)] {
    use Edge::*;
    match mask {
        1 | 14 => &[(L, B)],
        2 | 13 => &[(B, R)],
        3 | 12 => &[(L, R)],
        4 | 11 => &[(R, T)],
        6 | 9 => &[(B, T)],
        7 | 8 => &[(L, T)],
        5 if centre_inside => &[(B, R), (T, L)],
        5 => &[(L, B), (R, T)],
        10 if centre_inside => &[(L, B), (R, T)],
        10 => &[(B, R), (T, L)],
        _ => &[],
    }
}

/// The contour loops of `field`, each closed (its last point equals its first), simplified
/// to within `tolerance` [m].
pub(crate) fn zero_contour(field: &Field, tolerance: f32) -> Vec<Vec<Vec2>> {
    let (cols, rows) = (field.cols, field.rows);
    let value = |i: usize, j: usize| field.values[j * cols + i];
    let mut points: Vec<Vec2> = Vec::new();
    let mut ids: HashMap<usize, u32> = HashMap::new();
    let mut links: Vec<[u32; 2]> = Vec::new();
    // A point on the edge between nodes (i0, j0) and (i1, j1), keyed by that grid edge.
    let mut point = |i0: usize, j0: usize, i1: usize, j1: usize, links: &mut Vec<[u32; 2]>| {
        let key = 2 * (j0 * cols + i0) + usize::from(j1 != j0);
        *ids.entry(key).or_insert_with(|| {
            let (f0, f1) = (value(i0, j0), value(i1, j1));
            let t = (f0 / (f0 - f1)).clamp(0.0, 1.0);
            points.push(field.node(i0, j0).lerp(field.node(i1, j1), t));
            links.push([u32::MAX; 2]);
            (points.len() - 1) as u32
        })
    };
    for j in 0..rows.saturating_sub(1) {
        for i in 0..cols.saturating_sub(1) {
            let f = [
                value(i, j),
                value(i + 1, j),
                value(i + 1, j + 1),
                value(i, j + 1),
            ];
            let mask = f
                .iter()
                .enumerate()
                .fold(0u8, |m, (k, v)| m | (u8::from(*v < 0.0) << k));
            let centre_inside = f.iter().sum::<f32>() < 0.0;
            for &(e0, e1) in cell_segments(mask, centre_inside) {
                let mut at = |e: Edge, links: &mut Vec<[u32; 2]>| match e {
                    Edge::B => point(i, j, i + 1, j, links),
                    Edge::R => point(i + 1, j, i + 1, j + 1, links),
                    Edge::T => point(i, j + 1, i + 1, j + 1, links),
                    Edge::L => point(i, j, i, j + 1, links),
                };
                let (a, b) = (at(e0, &mut links), at(e1, &mut links));
                link(&mut links, a, b);
                link(&mut links, b, a);
            }
        }
    }
    chains(&points, &links)
        .into_iter()
        .map(|c| simplify(&c, tolerance))
        .collect()
}

fn link(links: &mut [[u32; 2]], from: u32, to: u32) {
    let slot = &mut links[from as usize];
    if slot[0] == u32::MAX {
        slot[0] = to;
    } else {
        slot[1] = to;
    }
}

/// Walks the links into point sequences, loops closed by repeating their first point.
fn chains(points: &[Vec2], links: &[[u32; 2]]) -> Vec<Vec<Vec2>> {
    let mut seen = vec![false; points.len()];
    let mut out = Vec::new();
    for start in 0..points.len() {
        if seen[start] {
            continue;
        }
        let mut chain = vec![points[start]];
        seen[start] = true;
        let (mut prev, mut at) = (u32::MAX, start as u32);
        loop {
            let [a, b] = links[at as usize];
            let next = if a != prev { a } else { b };
            if next == u32::MAX {
                break;
            }
            chain.push(points[next as usize]);
            if seen[next as usize] {
                break;
            }
            seen[next as usize] = true;
            (prev, at) = (at, next);
        }
        if chain.len() >= 3 {
            out.push(chain);
        }
    }
    out
}

/// Douglas–Peucker: the fewest of `pts`' points (ends kept) within `tol` of the rest.
fn simplify(pts: &[Vec2], tol: f32) -> Vec<Vec2> {
    let mut keep = vec![false; pts.len()];
    keep[0] = true;
    keep[pts.len() - 1] = true;
    let mut stack = vec![(0, pts.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        let (mut worst, mut at) = (0.0, a);
        for (k, p) in pts.iter().enumerate().take(b).skip(a + 1) {
            let (q, _) = crate::geom::closest_on_segment(*p, pts[a], pts[b]);
            let d = p.distance(q);
            if d > worst {
                (worst, at) = (d, k);
            }
        }
        if worst > tol {
            keep[at] = true;
            stack.push((a, at));
            stack.push((at, b));
        }
    }
    pts.iter()
        .zip(keep)
        .filter_map(|(p, k)| k.then_some(*p))
        .collect()
}
