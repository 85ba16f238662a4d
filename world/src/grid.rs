//! Uniform spatial grid for fixed-radius neighbour queries in O(N).
//!
//! Rebuilt every step by a counting sort of the robots into cells whose side is at least the
//! query radius, so a query looks at the 3×3 block of cells around a point. The cell count is
//! bounded by a multiple of N (the side grows if the robots are spread far apart), so memory
//! and build time stay O(N) whatever the positions.

use glam::Vec2;

#[derive(Clone, Debug, Default)]
pub struct Grid {
    origin: Vec2,
    cell: f32,
    nx: usize,
    ny: usize,
    /// `starts[c]..starts[c + 1]` indexes `items` for cell `c`.
    starts: Vec<u32>,
    items: Vec<u32>,
    cell_of: Vec<u32>,
}

impl Grid {
    /// Index `points` for queries of radius up to `radius`.
    pub fn build(&mut self, points: &[Vec2], radius: f32) {
        let n = points.len();
        self.items.clear();
        self.cell_of.clear();
        self.starts.clear();
        if n == 0 {
            self.nx = 0;
            self.ny = 0;
            return;
        }
        let mut min = Vec2::splat(f32::INFINITY);
        let mut max = Vec2::splat(f32::NEG_INFINITY);
        for &p in points {
            min = min.min(p);
            max = max.max(p);
        }
        let extent = (max - min).max(Vec2::splat(1e-3));
        let mut cell = radius.max(1e-3);
        let max_cells = (4 * n).max(16) as f32;
        let cells = |c: f32| ((extent.x / c).floor() + 1.0) * ((extent.y / c).floor() + 1.0);
        if cells(cell) > max_cells {
            cell = (extent.x * extent.y / max_cells).sqrt().max(cell);
            while cells(cell) > max_cells {
                cell *= 1.25;
            }
        }
        self.origin = min;
        self.cell = cell;
        self.nx = (extent.x / cell).floor() as usize + 1;
        self.ny = (extent.y / cell).floor() as usize + 1;
        let ncells = self.nx * self.ny;
        self.starts.resize(ncells + 1, 0);
        self.cell_of.reserve(n);
        for &p in points {
            let c = self.cell_index(p);
            self.cell_of.push(c as u32);
            self.starts[c + 1] += 1;
        }
        for c in 0..ncells {
            self.starts[c + 1] += self.starts[c];
        }
        self.items.resize(n, 0);
        let mut fill = self.starts.clone();
        for (i, &c) in self.cell_of.iter().enumerate() {
            let slot = &mut fill[c as usize];
            self.items[*slot as usize] = i as u32;
            *slot += 1;
        }
    }

    #[inline]
    fn coords(&self, p: Vec2) -> (usize, usize) {
        let q = (p - self.origin) / self.cell;
        (
            (q.x.max(0.0) as usize).min(self.nx - 1),
            (q.y.max(0.0) as usize).min(self.ny - 1),
        )
    }

    #[inline]
    fn cell_index(&self, p: Vec2) -> usize {
        let (x, y) = self.coords(p);
        y * self.nx + x
    }

    /// Call `f(j)` for every indexed point `j` with |points[j] - p| ≤ radius (radius must not
    /// exceed the build radius). Order is by cell, then by index within a cell; callers that
    /// need a canonical order sort the result.
    #[inline]
    pub fn for_each_within(&self, points: &[Vec2], p: Vec2, radius: f32, mut f: impl FnMut(usize)) {
        if self.nx == 0 {
            return;
        }
        let (cx, cy) = self.coords(p);
        let r2 = radius * radius;
        for y in cy.saturating_sub(1)..=(cy + 1).min(self.ny - 1) {
            let row = y * self.nx;
            let (x0, x1) = (cx.saturating_sub(1), (cx + 1).min(self.nx - 1));
            let (s, e) = (
                self.starts[row + x0] as usize,
                self.starts[row + x1 + 1] as usize,
            );
            for &j in &self.items[s..e] {
                if points[j as usize].distance_squared(p) <= r2 {
                    f(j as usize);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut grid = Grid::default();
        for trial in 0..40 {
            let n = rng.random_range(1..300);
            // Alternate dense clusters and sparse, far-apart layouts (the latter force the
            // cell-count bound to enlarge cells).
            let spread = if trial % 2 == 0 { 10.0 } else { 5000.0 };
            let pts: Vec<Vec2> = (0..n)
                .map(|_| {
                    Vec2::new(
                        rng.random_range(-spread..spread),
                        rng.random_range(-spread..spread),
                    )
                })
                .collect();
            let radius = rng.random_range(0.3..3.0);
            grid.build(&pts, radius);
            for (i, &p) in pts.iter().enumerate() {
                let mut got = Vec::new();
                grid.for_each_within(&pts, p, radius, |j| got.push(j));
                got.sort_unstable();
                let want: Vec<usize> = (0..n)
                    .filter(|&j| pts[j].distance_squared(p) <= radius * radius)
                    .collect();
                assert_eq!(got, want, "trial {trial} point {i}");
            }
        }
    }

    #[test]
    fn empty_and_single() {
        let mut grid = Grid::default();
        grid.build(&[], 1.0);
        grid.for_each_within(&[], Vec2::ZERO, 1.0, |_| panic!("no points"));
        let pts = [Vec2::new(1.0, 1.0)];
        grid.build(&pts, 1.0);
        let mut hits = 0;
        grid.for_each_within(&pts, Vec2::new(1.5, 1.0), 1.0, |_| hits += 1);
        assert_eq!(hits, 1);
    }
}
