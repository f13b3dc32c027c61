//! The town: a Manhattan grid of roads, blocks of buildings with persistent facades, and a route.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::hash::{hash3, unit};

/// Distance between road centre lines, metres.
pub const BLOCK_PITCH: f32 = 50.0;
/// Road width (kerb to kerb), metres.
pub const ROAD_WIDTH: f32 = 12.0;
/// Sidewalk width in front of the buildings, metres.
pub const SIDEWALK: f32 = 3.0;
/// Size of one cell of the building map, metres.
pub const CELL: f32 = 2.0;
/// Lots per block side (a block holds LOTS × LOTS buildings).
const LOTS: usize = 3;

/// What stands on a lot: its look is a function of the id only, so it is the same on every visit.
#[derive(Clone, Copy, Debug)]
pub struct Building {
    /// Height in metres.
    pub height: f32,
    /// Wall albedo, linear RGB.
    pub wall: [f32; 3],
    /// Window glass / frame colour.
    pub glass: [f32; 3],
    /// Horizontal window spacing, metres.
    pub win_dx: f32,
    /// Floor height, metres.
    pub win_dy: f32,
    /// Window width as a fraction of the spacing.
    pub win_fill: f32,
    /// Shop-front colour of the ground floor (awning).
    pub shop: [f32; 3],
    /// 0: plain; 1: painted stripes; 2: big mural disk; 3: billboard — landmarks that make places distinct.
    pub landmark: u8,
    /// Landmark colour.
    pub accent: [f32; 3],
}

/// The static part of the world: buildings on a grid and the route driven through it.
pub struct Town {
    /// Blocks per side.
    pub blocks: usize,
    /// Cells per side of the building map.
    pub cells: usize,
    /// Building id per cell (0 = open ground), row-major `y * cells + x`.
    pub map: Vec<u32>,
    /// Buildings by id (index 0 is unused).
    pub buildings: Vec<Building>,
    /// The route as a closed polyline of road-intersection points, metres.
    pub route: Vec<[f32; 2]>,
}

fn palette(h: u64) -> [f32; 3] {
    // Facade materials: brick, sandstone, render, concrete, painted; each with some jitter.
    const BASE: [[f32; 3]; 8] = [
        [0.55, 0.25, 0.18],
        [0.75, 0.65, 0.45],
        [0.85, 0.83, 0.78],
        [0.50, 0.50, 0.52],
        [0.35, 0.45, 0.60],
        [0.60, 0.70, 0.55],
        [0.80, 0.55, 0.35],
        [0.30, 0.28, 0.30],
    ];
    let b = BASE[(h % 8) as usize];
    let j = |k: u64| 0.85 + 0.3 * unit(hash3(h, k, 99));
    [b[0] * j(1), b[1] * j(2), b[2] * j(3)]
}

impl Town {
    /// Generates a town big enough for a route of about `route_len` metres.
    pub fn generate(seed: u64, route_len: f32) -> Self {
        let blocks = ((route_len / (1.4 * BLOCK_PITCH)).sqrt().ceil() as usize).max(4);
        let size = blocks as f32 * BLOCK_PITCH;
        let cells = (size / CELL).round() as usize;
        let mut map = vec![0u32; cells * cells];
        let mut buildings = vec![Building {
            height: 0.0,
            wall: [0.0; 3],
            glass: [0.0; 3],
            win_dx: 1.0,
            win_dy: 1.0,
            win_fill: 0.0,
            shop: [0.0; 3],
            landmark: 0,
            accent: [0.0; 3],
        }];
        let inner = ROAD_WIDTH / 2.0 + SIDEWALK;
        let lot = (BLOCK_PITCH - 2.0 * inner) / LOTS as f32;
        for by in 0..blocks {
            for bx in 0..blocks {
                for ly in 0..LOTS {
                    for lx in 0..LOTS {
                        let h = hash3(seed, (by * blocks + bx) as u64, (ly * LOTS + lx) as u64);
                        // About one lot in nine is open (a square or car park): it opens views deeper into the town.
                        if unit(hash3(h, 1, 0)) < 0.11 && !(lx == 1 && ly == 1) {
                            continue;
                        }
                        let id = buildings.len() as u32;
                        let tall = unit(hash3(h, 2, 0));
                        buildings.push(Building {
                            height: 6.0 + 26.0 * tall * tall,
                            wall: palette(hash3(h, 3, 0)),
                            glass: {
                                let g = 0.10 + 0.25 * unit(hash3(h, 4, 0));
                                [g, g * 1.05, g * 1.2]
                            },
                            win_dx: 1.8 + 2.2 * unit(hash3(h, 5, 0)),
                            win_dy: 2.8 + 1.0 * unit(hash3(h, 6, 0)),
                            win_fill: 0.35 + 0.4 * unit(hash3(h, 7, 0)),
                            shop: palette(hash3(h, 8, 0)),
                            landmark: match unit(hash3(h, 9, 0)) {
                                x if x < 0.08 => 1,
                                x if x < 0.14 => 2,
                                x if x < 0.20 => 3,
                                _ => 0,
                            },
                            accent: {
                                let a = hash3(h, 10, 0);
                                [unit(hash3(a, 1, 1)), unit(hash3(a, 2, 1)), unit(hash3(a, 3, 1))]
                            },
                        });
                        let x0 = bx as f32 * BLOCK_PITCH + inner + lx as f32 * lot;
                        let y0 = by as f32 * BLOCK_PITCH + inner + ly as f32 * lot;
                        let (cx0, cy0) = ((x0 / CELL).round() as usize, (y0 / CELL).round() as usize);
                        let (cx1, cy1) = (((x0 + lot) / CELL).round() as usize, ((y0 + lot) / CELL).round() as usize);
                        for cy in cy0..cy1.min(cells) {
                            for cx in cx0..cx1.min(cells) {
                                map[cy * cells + cx] = id;
                            }
                        }
                    }
                }
            }
        }
        let route = make_route(seed, blocks, route_len);
        Town { blocks, cells, map, buildings, route }
    }

    /// Building id at a world position (0 for open ground or outside the town).
    pub fn building_at(&self, x: f32, y: f32) -> u32 {
        if x < 0.0 || y < 0.0 {
            return 0;
        }
        let (cx, cy) = ((x / CELL) as usize, (y / CELL) as usize);
        if cx >= self.cells || cy >= self.cells {
            return 0;
        }
        self.map[cy * self.cells + cx]
    }

    /// Side length of the town, metres.
    pub fn size(&self) -> f32 {
        self.cells as f32 * CELL
    }
}

/// A closed random walk over road intersections, at least `len` metres long. It prefers roads it
/// has not driven yet, so it covers the town and crosses itself at intersections (places passed
/// with different headings), like a real route.
fn make_route(seed: u64, blocks: usize, len: f32) -> Vec<[f32; 2]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EE_D0F7_017E);
    let n = blocks as i32; // intersections 1..n-1 are inside the town (roads at k * pitch)
    let inside = |p: (i32, i32)| p.0 >= 1 && p.0 < n && p.1 >= 1 && p.1 < n;
    let start = (rng.random_range(1..n), rng.random_range(1..n));
    let mut used = std::collections::HashSet::new();
    let mut path = vec![start];
    let mut cur = start;
    let mut prev_dir = (0, 0);
    let mut total = 0.0;
    while total < len {
        let dirs = [(1, 0), (-1, 0), (0, 1), (0, -1)];
        let mut options: Vec<((i32, i32), f32)> = dirs
            .iter()
            .filter(|d| (d.0, d.1) != (-prev_dir.0, -prev_dir.1))
            .map(|d| (cur.0 + d.0, cur.1 + d.1, *d))
            .filter(|(x, y, _)| inside((*x, *y)))
            .map(|(x, y, d)| {
                let edge = (cur.min((x, y)), cur.max((x, y)));
                let fresh = if used.contains(&edge) { 1.0 } else { 6.0 };
                let straight = if d == prev_dir { 1.5 } else { 1.0 };
                (d, fresh * straight)
            })
            .collect();
        if options.is_empty() {
            options.push(((-prev_dir.0, -prev_dir.1), 1.0));
        }
        let sum: f32 = options.iter().map(|o| o.1).sum();
        let mut pick = rng.random::<f32>() * sum;
        let mut d = options[0].0;
        for (od, w) in &options {
            if pick < *w {
                d = *od;
                break;
            }
            pick -= w;
        }
        let next = (cur.0 + d.0, cur.1 + d.1);
        used.insert((cur.min(next), cur.max(next)));
        path.push(next);
        prev_dir = d;
        cur = next;
        total += BLOCK_PITCH;
    }
    // Close the loop along x then y.
    while cur != start {
        let d = if cur.0 != start.0 { ((start.0 - cur.0).signum(), 0) } else { (0, (start.1 - cur.1).signum()) };
        cur = (cur.0 + d.0, cur.1 + d.1);
        path.push(cur);
    }
    path.iter().map(|p| [p.0 as f32 * BLOCK_PITCH, p.1 as f32 * BLOCK_PITCH]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn route_is_closed_on_roads_and_long_enough() {
        let t = Town::generate(7, 800.0);
        let r = &t.route;
        assert_eq!(r.first(), r.last());
        let len: f32 = r.windows(2).map(|w| (w[1][0] - w[0][0]).abs() + (w[1][1] - w[0][1]).abs()).sum();
        assert!(len >= 800.0);
        for p in r {
            assert_eq!(t.building_at(p[0], p[1]), 0, "route point {p:?} inside a building");
        }
    }
}
