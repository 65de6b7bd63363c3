//! A 2D cost grid over the floor: clearance to the nearest solid, A* paths for the robot tour and
//! Dijkstra value fields for flow followers (reference section 6.2: 0.1 m cells, obstacles
//! inflated, cell cost res·(1 + strength·exp(−d²/(0.5·range)²))).

use super::world::Layout;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

pub struct Grid {
    pub origin: [f64; 2],
    pub res: f64,
    pub nx: usize,
    pub ny: usize,
    /// Clearance to the nearest solid at each cell centre, metres.
    pub clear: Vec<f32>,
}

#[derive(Copy, Clone, PartialEq)]
struct Node(f64, usize);
impl Eq for Node {}
impl Ord for Node {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.partial_cmp(&self.0)
            .unwrap_or(Ordering::Equal)
            .then(self.1.cmp(&o.1))
    }
}
impl PartialOrd for Node {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

const NEIGH: [(i64, i64, f64); 8] = [
    (1, 0, 1.0),
    (-1, 0, 1.0),
    (0, 1, 1.0),
    (0, -1, 1.0),
    (1, 1, std::f64::consts::SQRT_2),
    (1, -1, std::f64::consts::SQRT_2),
    (-1, 1, std::f64::consts::SQRT_2),
    (-1, -1, std::f64::consts::SQRT_2),
];

impl Grid {
    pub fn new(layout: &Layout, bounds: [f64; 4], res: f64) -> Grid {
        let origin = [bounds[0] - 1.0, bounds[1] - 1.0];
        let nx = ((bounds[2] - bounds[0] + 2.0) / res).ceil() as usize;
        let ny = ((bounds[3] - bounds[1] + 2.0) / res).ceil() as usize;
        let clear: Vec<f32> = (0..nx * ny)
            .map(|i| {
                let p = [
                    origin[0] + ((i % nx) as f64 + 0.5) * res,
                    origin[1] + ((i / nx) as f64 + 0.5) * res,
                ];
                layout.clearance(p).0 as f32
            })
            .collect();
        Grid {
            origin,
            res,
            nx,
            ny,
            clear,
        }
    }

    pub fn cell(&self, p: [f64; 2]) -> Option<usize> {
        let i = ((p[0] - self.origin[0]) / self.res).floor();
        let j = ((p[1] - self.origin[1]) / self.res).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny)
            .then(|| j as usize * self.nx + i as usize)
    }

    pub fn center(&self, c: usize) -> [f64; 2] {
        [
            self.origin[0] + ((c % self.nx) as f64 + 0.5) * self.res,
            self.origin[1] + ((c / self.nx) as f64 + 0.5) * self.res,
        ]
    }

    fn neighbours(&self, c: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let (x, y) = ((c % self.nx) as i64, (c / self.nx) as i64);
        NEIGH.iter().filter_map(move |&(dx, dy, w)| {
            let (a, b) = (x + dx, y + dy);
            (a >= 0 && b >= 0 && (a as usize) < self.nx && (b as usize) < self.ny)
                .then(|| (b as usize * self.nx + a as usize, w))
        })
    }

    /// Shortest path between two points for a disc of radius `radius`, preferring clearance.
    pub fn astar(&self, from: [f64; 2], to: [f64; 2], radius: f64) -> Option<Vec<[f64; 2]>> {
        let (s, g) = (self.cell(from)?, self.cell(to)?);
        let free = |c: usize| self.clear[c] as f64 > radius;
        if !free(g) {
            return None;
        }
        let gp = self.center(g);
        let h = |c: usize| {
            let p = self.center(c);
            ((p[0] - gp[0]).powi(2) + (p[1] - gp[1]).powi(2)).sqrt()
        };
        let mut cost = vec![f64::INFINITY; self.nx * self.ny];
        let mut prev = vec![usize::MAX; self.nx * self.ny];
        let mut open = BinaryHeap::new();
        cost[s] = 0.0;
        open.push(Node(h(s), s));
        while let Some(Node(_, c)) = open.pop() {
            if c == g {
                let mut path = vec![to];
                let mut k = prev[g];
                while k != usize::MAX && k != s {
                    path.push(self.center(k));
                    k = prev[k];
                }
                path.push(from);
                path.reverse();
                return Some(path);
            }
            for (n, w) in self.neighbours(c) {
                if !free(n) {
                    continue;
                }
                // Stay away from walls where there is room: up to 0.6 m of extra clearance pays.
                let penalty = 1.0 + 2.0 * (0.6 - (self.clear[n] as f64 - radius)).max(0.0);
                let nc = cost[c] + w * self.res * penalty;
                if nc < cost[n] {
                    cost[n] = nc;
                    prev[n] = c;
                    open.push(Node(nc + h(n), n));
                }
            }
        }
        None
    }

    /// Value-to-goal field for a walker of radius `radius` (infinite where unreachable).
    pub fn value_field(&self, goal: [f64; 2], radius: f64, range: f64, strength: f64) -> Vec<f32> {
        // Distances are kept in f64 while searching: comparing an f64 key with its f32-rounded
        // copy would drop nodes from the search.
        let mut v = vec![f64::INFINITY; self.nx * self.ny];
        let Some(g) = self.cell(goal) else {
            return vec![f32::INFINITY; v.len()];
        };
        let mut open = BinaryHeap::new();
        v[g] = 0.0;
        open.push(Node(0.0, g));
        while let Some(Node(d, c)) = open.pop() {
            if d > v[c] {
                continue;
            }
            for (n, w) in self.neighbours(c) {
                let cl = self.clear[n] as f64 - radius;
                if cl <= 0.0 {
                    continue;
                }
                let cost = self.res * (1.0 + strength * (-(cl * cl) / (0.5 * range).powi(2)).exp());
                let nd = d + w * cost;
                if nd < v[n] {
                    v[n] = nd;
                    open.push(Node(nd, n));
                }
            }
        }
        v.into_iter().map(|x| x as f32).collect()
    }

    /// Descent direction of a value field at `p` (unit vector), from the best neighbour cell.
    pub fn descent(&self, field: &[f32], p: [f64; 2]) -> Option<([f64; 2], f64)> {
        let c = self.cell(p)?;
        let here = field[c];
        let mut best = (here, c);
        for (n, _) in self.neighbours(c) {
            if field[n] < best.0 {
                best = (field[n], n);
            }
        }
        if !here.is_finite() {
            return None;
        }
        let q = self.center(best.1);
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let n = (dx * dx + dy * dy).sqrt().max(1e-9);
        Some(([dx / n, dy / n], here as f64))
    }
}
