//! Navigability and geodesic distance.
//!
//! [`NavGrid`] samples the scene on a fine grid ([`NAV_RES`] = 0.05 m): a nav cell is
//! navigable when the agent disk ([`Occupancy::agent_fits`]) centred on it overlaps no
//! blocked scene cell — the occupancy grid inflated by the agent radius.
//! [`DistanceField`] holds geodesic distances to one goal, from Dijkstra with 16
//! neighbours (the 8 king moves and 8 knight moves, the latter only when the two cells
//! they pass are navigable). The 16-neighbour metric overestimates straight-line distance
//! by at most ~2.7 % (8-neighbour Dijkstra: ~8 %).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Nav grid resolution in metres (half a scene cell).
pub const NAV_RES: f32 = 0.05;
/// Nav cells per map cell along each axis.
pub const SUB: usize = 2;

/// The map a [`NavGrid`] samples (the scene implements it): its size in map cells of
/// `SUB * NAV_RES` metres, and whether the agent's disk fits at a point.
pub trait Occupancy {
    /// Map cells along x and y.
    fn cells(&self) -> (usize, usize);
    /// The agent's disk centred on world point (x, y) overlaps no blocked cell.
    fn agent_fits(&self, x: f32, y: f32) -> bool;
}

#[derive(Clone, Debug, Default)]
pub struct NavGrid {
    pub nx: usize,
    pub ny: usize,
    pub navigable: Vec<bool>,
}

impl NavGrid {
    pub fn empty() -> Self {
        Self::default()
    }

    pub fn build(map: &impl Occupancy) -> NavGrid {
        let (cx, cy) = map.cells();
        let (nx, ny) = (cx * SUB, cy * SUB);
        let mut g = NavGrid {
            nx,
            ny,
            navigable: vec![false; nx * ny],
        };
        for b in 0..ny {
            for a in 0..nx {
                g.navigable[b * nx + a] = Self::cell_ok(map, a, b);
            }
        }
        g
    }

    fn cell_ok(map: &impl Occupancy, a: usize, b: usize) -> bool {
        let (x, y) = Self::centre_of(a, b);
        map.agent_fits(x, y)
    }

    /// Recomputes navigability around a changed rectangle of map cells
    /// `[x0, x1) x [y0, y1)`.
    pub fn update_region(&mut self, map: &impl Occupancy, [x0, y0, x1, y1]: [i32; 4]) {
        let pad = 2; // map cells: covers the agent radius
        let (cx, cy) = map.cells();
        let a0 = ((x0 - pad).max(0) as usize) * SUB;
        let a1 = (((x1 + pad).max(0) as usize).min(cx)) * SUB;
        let b0 = ((y0 - pad).max(0) as usize) * SUB;
        let b1 = (((y1 + pad).max(0) as usize).min(cy)) * SUB;
        for b in b0..b1 {
            for a in a0..a1 {
                self.navigable[b * self.nx + a] = Self::cell_ok(map, a, b);
            }
        }
    }

    #[inline]
    pub fn centre_of(a: usize, b: usize) -> (f32, f32) {
        ((a as f32 + 0.5) * NAV_RES, (b as f32 + 0.5) * NAV_RES)
    }

    /// Nav cell containing world point (x, y), if inside the grid.
    #[inline]
    pub fn cell_of(&self, x: f32, y: f32) -> Option<(usize, usize)> {
        if x < 0.0 || y < 0.0 {
            return None;
        }
        let a = (x / NAV_RES) as usize;
        let b = (y / NAV_RES) as usize;
        (a < self.nx && b < self.ny).then_some((a, b))
    }

    #[inline]
    pub fn is_navigable(&self, a: usize, b: usize) -> bool {
        a < self.nx && b < self.ny && self.navigable[b * self.nx + a]
    }

    pub fn count(&self) -> usize {
        self.navigable.iter().filter(|&&n| n).count()
    }

    /// True if all navigable cells form one 4-connected component (and there is one).
    pub fn is_connected(&self) -> bool {
        let Some(start) = self.navigable.iter().position(|&n| n) else {
            return false;
        };
        let mut seen = vec![false; self.navigable.len()];
        let mut stack = vec![start];
        seen[start] = true;
        let mut n = 0usize;
        while let Some(k) = stack.pop() {
            n += 1;
            let (a, b) = (k % self.nx, k / self.nx);
            let mut push = |kk: usize| {
                if self.navigable[kk] && !seen[kk] {
                    seen[kk] = true;
                    stack.push(kk);
                }
            };
            if a > 0 {
                push(k - 1);
            }
            if a + 1 < self.nx {
                push(k + 1);
            }
            if b > 0 {
                push(k - self.nx);
            }
            if b + 1 < self.ny {
                push(k + self.nx);
            }
        }
        n == self.count()
    }

    /// All navigable nav cells.
    pub fn navigable_cells(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.navigable
            .iter()
            .enumerate()
            .filter(|(_, &n)| n)
            .map(|(k, _)| (k % self.nx, k / self.nx))
    }
}

#[derive(Clone, Copy, PartialEq)]
struct HeapItem(f32, u32);
impl Eq for HeapItem {}
impl Ord for HeapItem {
    fn cmp(&self, o: &Self) -> Ordering {
        // Min-heap on distance.
        o.0.partial_cmp(&self.0)
            .unwrap_or(Ordering::Equal)
            .then(o.1.cmp(&self.1))
    }
}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Geodesic distance (metres) from every nav cell to one goal; `f32::INFINITY` where
/// unreachable or not navigable.
#[derive(Clone, Debug)]
pub struct DistanceField {
    pub nx: usize,
    pub ny: usize,
    pub dist: Vec<f32>,
    pub goal: (f32, f32),
}

const MOVES: [(i32, i32); 16] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
    (2, 1),
    (2, -1),
    (-2, 1),
    (-2, -1),
    (1, 2),
    (1, -2),
    (-1, 2),
    (-1, -2),
];

impl DistanceField {
    /// Dijkstra from the nav cell nearest to (gx, gy). Stops expanding past `max_dist`
    /// metres (use `f32::INFINITY` for the whole grid). Returns `None` if the goal is not
    /// on a navigable cell (or next to one).
    pub fn from_goal(nav: &NavGrid, gx: f32, gy: f32, max_dist: f32) -> Option<DistanceField> {
        let (a, b) = nearest_navigable(nav, gx, gy)?;
        let (nx, ny) = (nav.nx, nav.ny);
        let mut dist = vec![f32::INFINITY; nx * ny];
        let mut heap = BinaryHeap::new();
        let (cx, cy) = NavGrid::centre_of(a, b);
        let k0 = b * nx + a;
        dist[k0] = ((cx - gx).powi(2) + (cy - gy).powi(2)).sqrt();
        heap.push(HeapItem(dist[k0], k0 as u32));
        let step_len: [f32; 16] = core::array::from_fn(|i| {
            let (dx, dy) = MOVES[i];
            ((dx * dx + dy * dy) as f32).sqrt() * NAV_RES
        });
        while let Some(HeapItem(d, k)) = heap.pop() {
            let k = k as usize;
            if d > dist[k] {
                continue;
            }
            if d > max_dist {
                break;
            }
            let (a, b) = ((k % nx) as i32, (k / nx) as i32);
            for (m, &(dx, dy)) in MOVES.iter().enumerate() {
                let (na, nb) = (a + dx, b + dy);
                if na < 0 || nb < 0 || na >= nx as i32 || nb >= ny as i32 {
                    continue;
                }
                if !nav.navigable[nb as usize * nx + na as usize] {
                    continue;
                }
                // Diagonal and knight moves must not cut corners.
                if m >= 4 {
                    let (sx, sy) = (dx.signum(), dy.signum());
                    let c1 = nav.is_navigable((a + sx) as usize, b as usize);
                    let c2 = nav.is_navigable(a as usize, (b + sy) as usize);
                    let c3 = nav.is_navigable((a + sx) as usize, (b + sy) as usize);
                    let ok = if m < 8 {
                        c1 && c2
                    } else if dx.abs() == 2 {
                        c1 && c3 && nav.is_navigable((a + 2 * sx) as usize, b as usize)
                    } else {
                        c2 && c3 && nav.is_navigable(a as usize, (b + 2 * sy) as usize)
                    };
                    if !ok {
                        continue;
                    }
                }
                let nk = nb as usize * nx + na as usize;
                let nd = d + step_len[m];
                if nd < dist[nk] {
                    dist[nk] = nd;
                    heap.push(HeapItem(nd, nk as u32));
                }
            }
        }
        Some(DistanceField {
            nx,
            ny,
            dist,
            goal: (gx, gy),
        })
    }

    /// Geodesic distance from world point (x, y): the best neighbouring nav cell's
    /// distance plus the straight step to its centre. `INFINITY` if no reachable cell is
    /// within 0.15 m.
    pub fn at(&self, x: f32, y: f32) -> f32 {
        let a0 = (x / NAV_RES).floor() as i32;
        let b0 = (y / NAV_RES).floor() as i32;
        let mut best = f32::INFINITY;
        for db in -3..=3 {
            for da in -3..=3 {
                let (a, b) = (a0 + da, b0 + db);
                if a < 0 || b < 0 || a >= self.nx as i32 || b >= self.ny as i32 {
                    continue;
                }
                let d = self.dist[b as usize * self.nx + a as usize];
                if !d.is_finite() {
                    continue;
                }
                let (cx, cy) = NavGrid::centre_of(a as usize, b as usize);
                let v = d + ((cx - x).powi(2) + (cy - y).powi(2)).sqrt();
                best = best.min(v);
            }
        }
        best
    }

    /// The shortest path from (x, y) to the goal as world points (steepest descent over
    /// the 16-neighbourhood), for drawing and for oracle agents. Empty if unreachable.
    pub fn path_from(&self, x: f32, y: f32) -> Vec<(f32, f32)> {
        let mut out = Vec::new();
        let Some((mut a, mut b)) = nearest_finite(self, x, y) else {
            return out;
        };
        out.push((x, y));
        for _ in 0..(self.nx * self.ny) {
            let k = b * self.nx + a;
            let d = self.dist[k];
            out.push(NavGrid::centre_of(a, b));
            let mut best = (d, a, b);
            for &(dx, dy) in MOVES.iter() {
                let (na, nb) = (a as i32 + dx, b as i32 + dy);
                if na < 0 || nb < 0 || na >= self.nx as i32 || nb >= self.ny as i32 {
                    continue;
                }
                let nd = self.dist[nb as usize * self.nx + na as usize];
                if nd < best.0 {
                    best = (nd, na as usize, nb as usize);
                }
            }
            if best.1 == a && best.2 == b {
                break;
            }
            a = best.1;
            b = best.2;
        }
        out.push(self.goal);
        out
    }
}

fn nearest_navigable(nav: &NavGrid, x: f32, y: f32) -> Option<(usize, usize)> {
    let a0 = (x / NAV_RES).floor() as i32;
    let b0 = (y / NAV_RES).floor() as i32;
    let mut best: Option<(f32, usize, usize)> = None;
    for db in -2..=2 {
        for da in -2..=2 {
            let (a, b) = (a0 + da, b0 + db);
            if a < 0 || b < 0 || !nav.is_navigable(a as usize, b as usize) {
                continue;
            }
            let (cx, cy) = NavGrid::centre_of(a as usize, b as usize);
            let d = (cx - x).powi(2) + (cy - y).powi(2);
            if best.is_none_or(|(bd, _, _)| d < bd) {
                best = Some((d, a as usize, b as usize));
            }
        }
    }
    best.map(|(_, a, b)| (a, b))
}

fn nearest_finite(f: &DistanceField, x: f32, y: f32) -> Option<(usize, usize)> {
    let a0 = (x / NAV_RES).floor() as i32;
    let b0 = (y / NAV_RES).floor() as i32;
    let mut best: Option<(f32, usize, usize)> = None;
    for db in -3..=3 {
        for da in -3..=3 {
            let (a, b) = (a0 + da, b0 + db);
            if a < 0 || b < 0 || a >= f.nx as i32 || b >= f.ny as i32 {
                continue;
            }
            let d = f.dist[b as usize * f.nx + a as usize];
            if !d.is_finite() {
                continue;
            }
            let (cx, cy) = NavGrid::centre_of(a as usize, b as usize);
            let v = d + ((cx - x).powi(2) + (cy - y).powi(2)).sqrt();
            if best.is_none_or(|(bd, _, _)| v < bd) {
                best = Some((v, a as usize, b as usize));
            }
        }
    }
    best.map(|(_, a, b)| (a, b))
}
