//! Base paths: a holonomic base driving among furniture footprints.
//!
//! A* on an occupancy grid of the floor (footprints grown by the base radius), the cells' path
//! shortened by line-of-sight checks, then laid out as poses every `step_m` with the heading
//! turning evenly from the start's to the goal's. Pure and deterministic. The caller checks the
//! whole body at each pose (the arm may stick out past the base).

use ordered_float::OrderedFloat;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

use crate::common::geometry::{Aabb, wrap_angle};

/// Grid cell size.
pub const CELL_M: f64 = 0.05;

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum BaseError {
    #[error("where I stand is too close to the furniture to drive off")]
    StartBlocked,
    #[error("there is no room for me to stand there")]
    GoalBlocked,
    #[error("there is no way between the furniture wide enough for me")]
    NoPath,
}

/// The floor as the base sees it.
#[derive(Debug, Clone)]
pub struct Floor {
    /// Footprints grown by the base radius: the base centre must stay out of them.
    grown: Vec<Aabb>,
    min: [f64; 2],
    nx: usize,
    ny: usize,
    free: Vec<bool>,
}

impl Floor {
    /// `obstacles` are boxes in the world (only their footprint counts); `bounds` limits where
    /// the base centre may go; `radius_m` is the base's.
    pub fn new(obstacles: &[Aabb], bounds: Aabb, radius_m: f64) -> Floor {
        let grown: Vec<Aabb> = obstacles
            .iter()
            .map(|b| Aabb {
                min: [b.min[0] - radius_m, b.min[1] - radius_m, b.min[2]],
                max: [b.max[0] + radius_m, b.max[1] + radius_m, b.max[2]],
            })
            .collect();
        let min = [bounds.min[0], bounds.min[1]];
        let nx = (((bounds.max[0] - min[0]) / CELL_M).ceil() as usize).max(1);
        let ny = (((bounds.max[1] - min[1]) / CELL_M).ceil() as usize).max(1);
        let mut floor = Floor {
            grown,
            min,
            nx,
            ny,
            free: Vec::new(),
        };
        floor.free = (0..nx * ny)
            .map(|i| floor.point_free(floor.centre(i % nx, i / nx)))
            .collect();
        floor
    }

    fn centre(&self, i: usize, j: usize) -> [f64; 2] {
        [
            self.min[0] + (i as f64 + 0.5) * CELL_M,
            self.min[1] + (j as f64 + 0.5) * CELL_M,
        ]
    }

    fn cell_of(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let i = ((p[0] - self.min[0]) / CELL_M).floor();
        let j = ((p[1] - self.min[1]) / CELL_M).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny)
            .then_some((i as usize, j as usize))
    }

    /// Whether the base centre may be at `p`.
    pub fn point_free(&self, p: [f64; 2]) -> bool {
        self.cell_in_bounds(p) && self.grown.iter().all(|b| !b.contains_xy(p, 0.0))
    }

    fn cell_in_bounds(&self, p: [f64; 2]) -> bool {
        p[0] >= self.min[0]
            && p[1] >= self.min[1]
            && p[0] <= self.min[0] + self.nx as f64 * CELL_M
            && p[1] <= self.min[1] + self.ny as f64 * CELL_M
    }

    /// Whether the straight drive from `a` to `b` stays free (checked every quarter cell).
    pub fn segment_free(&self, a: [f64; 2], b: [f64; 2]) -> bool {
        let d = (b[0] - a[0]).hypot(b[1] - a[1]);
        let n = (d / (CELL_M / 4.0)).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            self.point_free([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])])
        })
    }

    /// Positions from `start` to `goal`, at most `step_m` apart.
    pub fn route(
        &self,
        start: [f64; 2],
        goal: [f64; 2],
        step_m: f64,
    ) -> Result<Vec<[f64; 2]>, BaseError> {
        if !self.point_free(goal) {
            return Err(BaseError::GoalBlocked);
        }
        if !self.point_free(start) {
            // A reach may leave the base closer to furniture than the grown footprints allow
            // (they are conservative): back out straight to the nearest free cell first. The
            // caller's whole-body check judges that first stretch.
            let escape = self
                .nearest_free_cell(start, 0.3, false)
                .ok_or(BaseError::StartBlocked)?;
            let e = self.centre(escape.0, escape.1);
            let mut out = vec![start];
            let n = ((e[0] - start[0]).hypot(e[1] - start[1]) / step_m)
                .ceil()
                .max(1.0) as usize;
            for k in 1..=n {
                let t = k as f64 / n as f64;
                out.push([
                    start[0] + t * (e[0] - start[0]),
                    start[1] + t * (e[1] - start[1]),
                ]);
            }
            let rest = self.route(e, goal, step_m)?;
            out.extend(rest.into_iter().skip(1));
            return Ok(out);
        }
        let corners = if self.segment_free(start, goal) {
            vec![start, goal]
        } else {
            let cells = self.astar(start, goal).ok_or(BaseError::NoPath)?;
            let mut pts = vec![start];
            pts.extend(cells.iter().map(|&(i, j)| self.centre(i, j)));
            pts.push(goal);
            self.shorten(&pts)
        };
        let mut out = vec![start];
        for w in corners.windows(2) {
            let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            let n = (len / step_m).ceil().max(1.0) as usize;
            for k in 1..=n {
                let t = k as f64 / n as f64;
                out.push([
                    w[0][0] + t * (w[1][0] - w[0][0]),
                    w[0][1] + t * (w[1][1] - w[0][1]),
                ]);
            }
        }
        Ok(out)
    }

    /// How far `p` is from the nearest grown footprint (0 inside one).
    pub fn clearance(&self, p: [f64; 2]) -> f64 {
        self.grown
            .iter()
            .map(|b| b.distance_xy(p))
            .fold(f64::INFINITY, f64::min)
    }

    /// Cells from the start's free neighbourhood to the goal's, 8-connected.
    fn astar(&self, s: [f64; 2], g: [f64; 2]) -> Option<Vec<(usize, usize)>> {
        let entry = self.nearest_free_cell(s, 0.25, true)?;
        let exit = self.nearest_free_cell(g, 0.25, true)?;
        let idx = |(i, j): (usize, usize)| j * self.nx + i;
        let h = |c: (usize, usize)| {
            let p = self.centre(c.0, c.1);
            (p[0] - g[0]).hypot(p[1] - g[1])
        };
        let mut cost = vec![f64::INFINITY; self.nx * self.ny];
        let mut prev = vec![usize::MAX; self.nx * self.ny];
        let mut heap = BinaryHeap::new();
        cost[idx(entry)] = 0.0;
        heap.push(Reverse((OrderedFloat(h(entry)), idx(entry))));
        while let Some(Reverse((_, u))) = heap.pop() {
            if u == idx(exit) {
                break;
            }
            let (ui, uj) = (u % self.nx, u / self.nx);
            for (di, dj) in [
                (-1, 0),
                (1, 0),
                (0, -1),
                (0, 1),
                (-1, -1),
                (-1, 1),
                (1, -1),
                (1, 1),
            ] {
                let (vi, vj) = (ui as i64 + di, uj as i64 + dj);
                if vi < 0 || vj < 0 || vi >= self.nx as i64 || vj >= self.ny as i64 {
                    continue;
                }
                let v = (vi as usize, vj as usize);
                // Diagonal moves must not cut a blocked corner.
                if !self.free[idx(v)]
                    || (di != 0
                        && dj != 0
                        && (!self.free[idx((vi as usize, uj))]
                            || !self.free[idx((ui, vj as usize))]))
                {
                    continue;
                }
                let step = if di != 0 && dj != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                } * CELL_M;
                let c = cost[u] + step;
                if c < cost[idx(v)] {
                    cost[idx(v)] = c;
                    prev[idx(v)] = u;
                    heap.push(Reverse((OrderedFloat(c + h(v)), idx(v))));
                }
            }
        }
        if !cost[idx(exit)].is_finite() {
            return None;
        }
        let mut path = vec![idx(exit)];
        while *path.last()? != idx(entry) {
            path.push(prev[*path.last()?]);
        }
        path.reverse();
        Some(
            path.into_iter()
                .map(|u| (u % self.nx, u / self.nx))
                .collect(),
        )
    }

    /// The free cell nearest `p` within `within_m` (per axis), if `straight`, only one `p` can
    /// drive to in a straight line.
    fn nearest_free_cell(
        &self,
        p: [f64; 2],
        within_m: f64,
        straight: bool,
    ) -> Option<(usize, usize)> {
        let (ci, cj) = self.cell_of(p)?;
        let r = (within_m / CELL_M).ceil() as i64;
        let mut best: Option<(f64, (usize, usize))> = None;
        for di in -r..=r {
            for dj in -r..=r {
                let (i, j) = (ci as i64 + di, cj as i64 + dj);
                if i < 0 || j < 0 || i >= self.nx as i64 || j >= self.ny as i64 {
                    continue;
                }
                let c = (i as usize, j as usize);
                let q = self.centre(c.0, c.1);
                let d = (q[0] - p[0]).hypot(q[1] - p[1]);
                if self.free[c.1 * self.nx + c.0]
                    && best.is_none_or(|(bd, _)| d < bd)
                    && (!straight || self.segment_free(p, q))
                {
                    best = Some((d, c));
                }
            }
        }
        best.map(|(_, c)| c)
    }

    /// Drops corners the base can drive past in a straight line.
    fn shorten(&self, pts: &[[f64; 2]]) -> Vec<[f64; 2]> {
        let mut out = vec![pts[0]];
        let mut i = 0;
        while i + 1 < pts.len() {
            let mut j = pts.len() - 1;
            while j > i + 1 && !self.segment_free(pts[i], pts[j]) {
                j -= 1;
            }
            out.push(pts[j]);
            i = j;
        }
        out
    }
}

/// Where along a route the base turns from its start heading to its goal heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Turn {
    /// Evenly with distance, all the way.
    Along,
    /// On the spot at the route's `k`-th position (0: before driving; the last: on arrival).
    At(usize),
}

/// Poses `[x, y, yaw]` along `route`, turning as `turn` says; turns on the spot are laid out
/// at most `step_rad` apart.
pub fn headings(
    route: &[[f64; 2]],
    yaw0: f64,
    yaw1: f64,
    turn: Turn,
    step_rad: f64,
) -> Vec<[f64; 3]> {
    let delta = wrap_angle(yaw1 - yaw0);
    let mut out = Vec::with_capacity(route.len() + 8);
    match turn {
        Turn::Along => {
            let total: f64 = route
                .windows(2)
                .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
                .sum();
            if total == 0.0 {
                return headings(route, yaw0, yaw1, Turn::At(0), step_rad);
            }
            let mut done = 0.0;
            for (k, p) in route.iter().enumerate() {
                if k > 0 {
                    done += (p[0] - route[k - 1][0]).hypot(p[1] - route[k - 1][1]);
                }
                out.push([p[0], p[1], wrap_angle(yaw0 + delta * done / total)]);
            }
        }
        Turn::At(at) => {
            let at = at.min(route.len().saturating_sub(1));
            let n = (delta.abs() / step_rad).ceil() as usize;
            for (k, p) in route.iter().enumerate() {
                if k < at {
                    out.push([p[0], p[1], yaw0]);
                } else if k == at {
                    for s in 0..=n {
                        let t = if n == 0 { 1.0 } else { s as f64 / n as f64 };
                        out.push([p[0], p[1], wrap_angle(yaw0 + t * delta)]);
                    }
                } else {
                    out.push([p[0], p[1], yaw1]);
                }
            }
        }
    }
    if let Some(last) = out.last_mut() {
        last[2] = wrap_angle(yaw1);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn room() -> Aabb {
        Aabb {
            min: [0.0, 0.0, 0.0],
            max: [4.0, 4.0, 2.0],
        }
    }

    fn table(x0: f64, y0: f64, x1: f64, y1: f64) -> Aabb {
        Aabb {
            min: [x0, y0, 0.0],
            max: [x1, y1, 0.7],
        }
    }

    #[test]
    fn drives_straight_when_nothing_is_in_the_way() {
        let floor = Floor::new(&[], room(), 0.25);
        let r = floor.route([0.5, 0.5], [3.5, 0.5], 0.1).unwrap();
        assert_eq!(r.len(), 31);
        assert!(
            r.windows(2)
                .all(|w| (w[1][0] - w[0][0]).abs() <= 0.1 + 1e-9)
        );
        let p = headings(&r, 0.0, 1.0, Turn::Along, 0.05);
        assert_eq!(p.len(), 31);
        assert!((p[15][2] - 0.5).abs() < 1e-9 && (p[30][2] - 1.0).abs() < 1e-12);
        let p = headings(&r, 0.0, 1.0, Turn::At(30), 0.05);
        assert_eq!(p.len(), 30 + 21, "a turn on arrival in 0.05 rad steps");
        assert!(p[..30].iter().all(|q| q[2] == 0.0));
    }

    #[test]
    fn goes_around_a_table_and_never_touches_it() {
        // A wall of a table across the middle with a gap at the top.
        let t = table(1.8, 0.0, 2.2, 3.0);
        let floor = Floor::new(&[t], room(), 0.25);
        let p = floor.route([0.5, 0.5], [3.5, 0.5], 0.1).unwrap();
        let grown = table(1.55, -0.25, 2.45, 3.25);
        for w in p.windows(2) {
            assert!(
                (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) <= 0.1 + 1e-9,
                "steps at most 10 cm"
            );
            let mid = [(w[0][0] + w[1][0]) / 2.0, (w[0][1] + w[1][1]) / 2.0];
            assert!(!grown.contains_xy(mid, -1e-9), "{mid:?}");
        }
        assert!(
            p.iter().any(|q| q[1] > 3.2),
            "went round the end of the table"
        );
        let length: f64 = p
            .windows(2)
            .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
            .sum();
        assert!(
            length < 3.0 + 2.0 * 2.8,
            "shortened, not a staircase: {length}"
        );
    }

    #[test]
    fn reports_why_it_cannot() {
        let wall = table(1.8, 0.0, 2.2, 4.0);
        let floor = Floor::new(&[wall], room(), 0.25);
        assert_eq!(
            floor.route([0.5, 0.5], [3.5, 0.5], 0.1),
            Err(BaseError::NoPath)
        );
        assert_eq!(
            floor.route([2.0, 0.5], [3.5, 0.5], 0.1),
            Err(BaseError::StartBlocked),
            "deep inside"
        );
        // Just inside a grown footprint: it backs out to the nearest free cell first.
        let r = floor.route([1.6, 0.5], [0.5, 0.5], 0.1).unwrap();
        assert!(floor.point_free(r[1]) || floor.point_free(r[2]));
        assert_eq!(
            floor.route([0.5, 0.5], [2.0, 2.0], 0.1),
            Err(BaseError::GoalBlocked)
        );
        assert_eq!(floor.clearance([0.5, 0.5]), 1.05);
    }

    #[test]
    fn turns_on_the_spot() {
        let floor = Floor::new(&[], room(), 0.25);
        let r = floor.route([1.0, 1.0], [1.0, 1.0], 0.1).unwrap();
        let p = headings(&r, 0.0, 3.0, Turn::Along, 0.1);
        assert!(p.len() > 5);
        assert!(p.iter().all(|q| q[0] == 1.0 && q[1] == 1.0));
        assert!((p.last().unwrap()[2] - 3.0).abs() < 1e-12);
    }
}
