//! Episode metrics: the paper's flocking order Φ_o, tracking distance Φ_t and success rate
//! Φ_s, plus minimum inter-robot distance, collision count, clusters and control effort.
//!
//! Definitions (paper §V-B):
//! - Φ_o(t) = mean over robots i of the mean over j ∈ N_i of cos∠(v_i, v_j). We average it
//!   over every (robot, step) pair of robots that never collided in the episode and had at
//!   least one neighbour with both speeds non-zero at that step.
//! - Φ_t(t) = mean over robots of |p_i - p_c|, averaged the same way over never-collided
//!   robots and all steps.
//! - Φ_s = |V_s| / |V|, V_s the robots that never touched an obstacle or another robot.
//! - When every robot collided (V_s empty), Φ_o and Φ_t are taken over all robots instead:
//!   the paper leaves them undefined there, and 0 would read as perfect tracking.
//!
//! The `final_*` values are Φ_o and Φ_t at the last step only.

use glam::Vec2;
use serde::Serialize;

/// Per-robot running sums.
#[derive(Clone, Copy, Debug, Default)]
struct RobotSums {
    order_sum: f64,
    order_n: u64,
    tracking_sum: f64,
    tracking_n: u64,
    collided: bool,
    last_order: Option<f32>,
    last_tracking: f32,
}

/// The episode summary.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Metrics {
    pub robots: usize,
    pub steps: u64,
    /// Φ_s
    pub success_rate: f64,
    /// Φ_o over never-collided robots and all steps.
    pub order: f64,
    /// Φ_t (m) over never-collided robots and all steps.
    pub tracking: f64,
    /// Φ_o at the last step (never-collided robots).
    pub final_order: f64,
    /// Φ_t at the last step (never-collided robots).
    pub final_tracking: f64,
    /// Contact onsets: robot–obstacle events plus robot–robot pair events.
    pub collisions: u64,
    /// Robot–obstacle contact onsets (part of `collisions`).
    pub obstacle_collisions: u64,
    /// Robot–robot pair contact onsets (part of `collisions`).
    pub robot_collisions: u64,
    /// Smallest centre-to-centre distance between any two robots seen in the episode
    /// (pairs closer than the sensing radius; None if no two robots ever came that close).
    pub min_distance: Option<f64>,
    /// Connected components of the neighbour graph at the last step (filled in by the world,
    /// which holds the graph).
    pub clusters: usize,
    /// Mean |a_i| (m/s²) over robots and steps.
    pub control_effort: f64,
}

/// Accumulates the metrics step by step.
#[derive(Clone, Debug, Default)]
pub struct MetricsAccumulator {
    robots: Vec<RobotSums>,
    steps: u64,
    obstacle_collisions: u64,
    robot_collisions: u64,
    min_distance: f32,
    effort_sum: f64,
    effort_n: u64,
}

/// cos∠(a, b), or None if either is (nearly) zero.
#[inline]
fn cosine(a: Vec2, b: Vec2) -> Option<f32> {
    let d = a.length() * b.length();
    (d > 1e-9).then(|| a.dot(b) / d)
}

impl MetricsAccumulator {
    pub fn new(robots: usize) -> Self {
        Self {
            robots: vec![RobotSums::default(); robots],
            min_distance: f32::INFINITY,
            ..Default::default()
        }
    }

    /// Record robot i's state at one step. `neighbor_v` are its neighbours' velocities.
    pub fn robot(
        &mut self,
        i: usize,
        p: Vec2,
        v: Vec2,
        target_p: Vec2,
        neighbor_v: impl Iterator<Item = Vec2>,
    ) {
        let r = &mut self.robots[i];
        let (mut s, mut n) = (0.0f32, 0u32);
        for vj in neighbor_v {
            if let Some(c) = cosine(v, vj) {
                s += c;
                n += 1;
            }
        }
        r.last_order = (n > 0).then(|| s / n as f32);
        if let Some(o) = r.last_order {
            r.order_sum += o as f64;
            r.order_n += 1;
        }
        r.last_tracking = (p - target_p).length();
        r.tracking_sum += r.last_tracking as f64;
        r.tracking_n += 1;
    }

    pub fn collided(&mut self, i: usize) {
        self.robots[i].collided = true;
    }

    /// Contact onsets of one step: robot–obstacle events and robot–robot pair events.
    pub fn collision_events(&mut self, obstacle: u64, robot: u64) {
        self.obstacle_collisions += obstacle;
        self.robot_collisions += robot;
    }

    pub fn pair_distance(&mut self, d: f32) {
        self.min_distance = self.min_distance.min(d);
    }

    pub fn control(&mut self, a: Vec2) {
        self.effort_sum += a.length() as f64;
        self.effort_n += 1;
    }

    pub fn end_step(&mut self) {
        self.steps += 1;
    }

    pub fn finish(&self) -> Metrics {
        let n = self.robots.len();
        let mut safe: Vec<&RobotSums> = self.robots.iter().filter(|r| !r.collided).collect();
        let success_rate = if n > 0 {
            safe.len() as f64 / n as f64
        } else {
            0.0
        };
        // No robot without a collision: order and tracking of all of them (see the module).
        if safe.is_empty() {
            safe = self.robots.iter().collect();
        }
        let ratio = |s: f64, k: u64| if k > 0 { s / k as f64 } else { 0.0 };
        let order = ratio(
            safe.iter().map(|r| r.order_sum).sum(),
            safe.iter().map(|r| r.order_n).sum(),
        );
        let tracking = ratio(
            safe.iter().map(|r| r.tracking_sum).sum(),
            safe.iter().map(|r| r.tracking_n).sum(),
        );
        let last: Vec<f32> = safe.iter().filter_map(|r| r.last_order).collect();
        let final_order = ratio(last.iter().map(|&o| o as f64).sum(), last.len() as u64);
        let final_tracking = ratio(
            safe.iter().map(|r| r.last_tracking as f64).sum(),
            safe.len() as u64,
        );
        Metrics {
            robots: n,
            steps: self.steps,
            success_rate,
            order,
            tracking,
            final_order,
            final_tracking,
            collisions: self.obstacle_collisions + self.robot_collisions,
            obstacle_collisions: self.obstacle_collisions,
            robot_collisions: self.robot_collisions,
            min_distance: self
                .min_distance
                .is_finite()
                .then_some(self.min_distance as f64),
            clusters: 0,
            control_effort: ratio(self.effort_sum, self.effort_n),
        }
    }
}

/// Number of connected components of a graph given as adjacency lists in CSR form
/// (`offsets[i]..offsets[i+1]` indexes `ids`).
pub fn count_clusters(offsets: &[u32], ids: &[u32]) -> usize {
    let n = offsets.len().saturating_sub(1);
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            parent[x as usize] = parent[parent[x as usize] as usize];
            x = parent[x as usize];
        }
        x
    }
    let mut components = n;
    for i in 0..n {
        for &j in &ids[offsets[i] as usize..offsets[i + 1] as usize] {
            let (a, b) = (find(&mut parent, i as u32), find(&mut parent, j));
            if a != b {
                parent[a as usize] = b;
                components -= 1;
            }
        }
    }
    components
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_flock_has_order_one_and_collided_robots_are_excluded() {
        let mut m = MetricsAccumulator::new(3);
        let v = Vec2::new(0.2, 0.0);
        for _ in 0..4 {
            m.robot(0, Vec2::ZERO, v, Vec2::ZERO, [v].into_iter());
            m.robot(1, Vec2::new(1.0, 0.0), v, Vec2::ZERO, [v].into_iter());
            // Robot 2 flies against the flock, but it collides, so it does not count.
            m.robot(2, Vec2::new(5.0, 0.0), -v, Vec2::ZERO, [v].into_iter());
            m.end_step();
        }
        m.collided(2);
        m.collision_events(1, 0);
        let r = m.finish();
        assert_eq!(r.order, 1.0);
        assert!((r.tracking - 0.5).abs() < 1e-9);
        assert!((r.success_rate - 2.0 / 3.0).abs() < 1e-9);
        assert_eq!(r.collisions, 1);
        assert_eq!(r.steps, 4);
        assert_eq!(r.min_distance, None);
    }

    #[test]
    fn when_every_robot_collided_order_and_tracking_are_over_all_of_them() {
        let mut m = MetricsAccumulator::new(2);
        let v = Vec2::new(0.2, 0.0);
        for _ in 0..3 {
            m.robot(0, Vec2::new(3.0, 0.0), v, Vec2::ZERO, [v].into_iter());
            m.robot(1, Vec2::new(0.0, 4.0), v, Vec2::ZERO, [-v].into_iter());
            m.end_step();
        }
        m.collided(0);
        m.collided(1);
        let r = m.finish();
        assert_eq!(r.success_rate, 0.0);
        // Not 0 m (which would read as perfect): the mean distance of both robots.
        assert!((r.tracking - 3.5).abs() < 1e-6, "{}", r.tracking);
        assert!((r.final_tracking - 3.5).abs() < 1e-6);
        assert_eq!(r.order, 0.0); // one aligned neighbour (+1), one opposed (-1)
    }

    #[test]
    fn opposite_velocities_give_order_minus_one() {
        let mut m = MetricsAccumulator::new(2);
        m.robot(0, Vec2::ZERO, Vec2::X, Vec2::ZERO, [-Vec2::X].into_iter());
        m.robot(1, Vec2::ZERO, -Vec2::X, Vec2::ZERO, [Vec2::X].into_iter());
        m.end_step();
        assert_eq!(m.finish().order, -1.0);
    }

    #[test]
    fn clusters_by_union_find() {
        // 0-1, 2-3, 4 alone.
        let offsets = [0, 1, 2, 3, 4, 4];
        let ids = [1, 0, 3, 2];
        assert_eq!(count_clusters(&offsets, &ids), 3);
        assert_eq!(count_clusters(&[0], &[]), 0);
    }
}
