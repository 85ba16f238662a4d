//! The local obstacle model shared by the Vásárhelyi, CFDC, HPFC and DMPC baselines.
//!
//! A baseline robot sees obstacles (static obstacles, arena walls and robots of other flocks
//! alike) only through its 32 LiDAR sectors, the observation limits of the learned policy
//! (`reference/baselines.md` §6). Sector `k` is centred on azimuth kπ/16 and reports `d_k`,
//! the distance from the robot centre to the nearest obstacle point inside that wedge, capped
//! at d_o,max; a reading below the cap is a hit at `p + d_k·(cos kπ/16, sin kπ/16)`.
//!
//! Every baseline specification sums over *obstacles* (one shill agent, one repulsion term or
//! one collision constraint per obstacle, at its closest point), while the LiDAR reports
//! *points*: a wall half a metre away lights up a dozen sectors. We therefore keep one hit per
//! obstacle, the closest one: the local minima of the cyclic range profile (a plateau of equal
//! minima counts once, at its middle sector). Each kept hit is a **local wall**: the line
//! through the hit point whose normal is the sector direction `n`. For a convex obstacle whose
//! closest point lies in sector `k`, `d_k` is exactly the distance to that closest point and
//! the wall is (up to the half-sector direction error of π/32) the supporting line there, which
//! separates the robot from the whole obstacle. A non-convex obstacle yields one wall per
//! local minimum.
//!
//! For a robot centre displaced by `x` from where it sensed, the clearance to a wall (robot
//! surface to wall) is `d_k − n·x − r`; see [`Wall::clearance`].

use murmur_world::action;
use murmur_world::{Vec2, N_SECTORS};

/// One obstacle as the robot sees it: a local wall through the closest hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wall {
    /// Unit sector direction, from the robot centre towards the obstacle.
    pub normal: Vec2,
    /// Distance from the robot centre to the hit point (m), < d_o,max.
    pub dist: f32,
}

impl Wall {
    /// The hit point relative to the robot centre.
    #[inline]
    pub fn point(&self) -> Vec2 {
        self.normal * self.dist
    }

    /// Gap between the surface of a robot of radius `radius`, displaced by `x` from where it
    /// sensed, and the wall (negative: the robot overlaps the wall).
    #[inline]
    pub fn clearance(&self, x: Vec2, radius: f32) -> f32 {
        self.dist - self.normal.dot(x) - radius
    }
}

/// Unit direction of LiDAR sector `k` (azimuth kπ/16, the same as the discrete actions).
#[inline]
pub fn sector_dir(k: usize) -> Vec2 {
    action::direction(k)
}

/// The local walls of a LiDAR scan, nearest first, written into `out` (reused buffer): one
/// per local minimum of the cyclic range profile among sectors closer than `d_o_max`.
pub fn lidar_walls(lidar: &[f32; N_SECTORS], d_o_max: f32, out: &mut Vec<Wall>) {
    out.clear();
    const N: usize = N_SECTORS;
    let hit = |k: usize| lidar[k] < d_o_max;
    for k in 0..N {
        let d = lidar[k];
        // A plateau of equal readings is considered once, from its first sector.
        if !hit(k) || lidar[(k + N - 1) % N] <= d {
            continue;
        }
        let mut len = 1;
        while len < N && lidar[(k + len) % N] == d {
            len += 1;
        }
        if len < N && lidar[(k + len) % N] > d {
            out.push(Wall {
                normal: sector_dir((k + (len - 1) / 2) % N),
                dist: d,
            });
        }
    }
    if out.is_empty() && hit(0) {
        // Every sector reads the same distance (the robot at the centre of a ring): there is
        // no closest point, so every sector is a wall.
        out.extend((0..N).map(|k| Wall {
            normal: sector_dir(k),
            dist: lidar[k],
        }));
    }
    out.sort_by(|a, b| a.dist.total_cmp(&b.dist));
}

/// Smoke episode shared by the baselines' tests: `paper-grid` with 6 robots and 4 obstacles
/// for 60 steps. Panics on a non-finite state or unsafe, scattered or lost flock; returns the
/// episode metrics.
#[cfg(test)]
pub(crate) fn smoke_episode(policy: &str) -> murmur_world::Metrics {
    use murmur_world::{Overrides, Scenario};
    let mut s = Scenario::load("paper-grid").expect("built-in scenario");
    s.apply(&Overrides {
        robots: Some(6),
        obstacles: Some(4),
        steps: Some(60),
    })
    .expect("valid overrides");
    let world = s.build(1).expect("scenario builds");
    let mut r = crate::Rollout::new(world, policy, 1).expect("known policy");
    for step in 0..60 {
        r.step();
        let w = r.world();
        assert!(
            w.positions().iter().all(|p| p.is_finite())
                && w.velocities().iter().all(|v| v.is_finite()),
            "{policy}: non-finite state at step {step}"
        );
    }
    let w = r.world();
    let m = w.metrics();
    // The flock starts on its target; after 6 s it must still be around it, ordered and safe.
    assert!(
        m.final_tracking < 2.0,
        "{policy}: final tracking {}",
        m.final_tracking
    );
    assert!(m.order > 0.7, "{policy}: order {}", m.order);
    assert_eq!(m.success_rate, 1.0, "{policy}: {m:?}");
    let p_c = w.targets()[0].p;
    let mean_x = w.positions().iter().map(|p| p.x).sum::<f32>() / w.len() as f32;
    assert!(
        (mean_x - p_c.x).abs() < 1.5,
        "{policy}: flock x {mean_x} vs target {}",
        p_c.x
    );
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Per-decision wall time of every baseline with 10 neighbours and a few obstacles in
    /// view. A measurement, not a test: run by hand with
    /// `cargo test -p murmur-policies --release -- --ignored --nocapture decision_time`.
    #[test]
    #[ignore]
    fn decision_time_with_10_neighbours() {
        use murmur_world::{Neighbor, Observation, WorldParams};
        let mut o = Observation {
            lidar: [2.0; N_SECTORS],
            v: Vec2::new(0.3, 0.05),
            target_p: Vec2::new(1.5, 0.5),
            target_v: Vec2::new(0.3, 0.0),
            ..Default::default()
        };
        o.neighbors = (0..10)
            .map(|k| {
                let dir = sector_dir((k * 32 / 10) % N_SECTORS);
                Neighbor {
                    id: k as u32,
                    rel_p: dir * (0.8 + 0.04 * k as f32),
                    rel_v: Vec2::new(0.02 * k as f32 - 0.1, 0.01),
                }
            })
            .collect();
        for (k, d) in [(2, 1.4), (3, 1.2), (4, 1.3), (20, 0.9), (21, 0.95)] {
            o.lidar[k] = d;
        }
        let params = WorldParams::default();
        let mut rng = crate::policy_rng(1, 0);
        for name in ["olfati-saber", "vasarhelyi", "cfdc", "hpfc", "dmpc"] {
            let mut p = crate::make(name, &params).unwrap();
            let u = murmur_world::action::uniform();
            let nd = vec![u; o.neighbors.len()];
            let reps = if name == "dmpc" { 200 } else { 20_000 };
            for _ in 0..reps / 10 {
                p.act(&o, &nd, &mut rng);
            }
            let t = std::time::Instant::now();
            for _ in 0..reps {
                std::hint::black_box(p.act(std::hint::black_box(&o), &nd, &mut rng));
            }
            let us = t.elapsed().as_secs_f64() * 1e6 / reps as f64;
            println!("{name:>12}: {us:9.1} µs per decision (10 neighbours, 2 obstacles)");
        }
    }

    fn scan(pairs: &[(usize, f32)]) -> [f32; N_SECTORS] {
        let mut l = [2.0; N_SECTORS];
        for &(k, d) in pairs {
            l[k] = d;
        }
        l
    }

    #[test]
    fn empty_scan_has_no_walls() {
        let mut w = Vec::new();
        lidar_walls(&[2.0; N_SECTORS], 2.0, &mut w);
        assert!(w.is_empty());
    }

    #[test]
    fn one_obstacle_is_one_wall_at_its_closest_sector() {
        // A disk ahead-left: sectors 3..=7 see it, closest in sector 5.
        let l = scan(&[(3, 1.2), (4, 0.9), (5, 0.8), (6, 0.85), (7, 1.3)]);
        let mut w = Vec::new();
        lidar_walls(&l, 2.0, &mut w);
        assert_eq!(w.len(), 1);
        assert_eq!(w[0].dist, 0.8);
        assert!((w[0].normal - sector_dir(5)).length() < 1e-6);
        // A robot centre 0.1 m towards it has 0.8 - 0.1 - 0.15 clearance.
        let c = w[0].clearance(sector_dir(5) * 0.1, 0.15);
        assert!((c - 0.55).abs() < 1e-6);
    }

    #[test]
    fn two_obstacles_are_two_walls_nearest_first_and_wrap_around() {
        // One obstacle straddles sector 0 (31, 0, 1), another behind (16).
        let l = scan(&[(31, 0.7), (0, 0.6), (1, 0.7), (16, 0.4)]);
        let mut w = Vec::new();
        lidar_walls(&l, 2.0, &mut w);
        assert_eq!(w.len(), 2);
        assert_eq!(w[0].dist, 0.4);
        assert!((w[0].normal - Vec2::new(-1.0, 0.0)).length() < 1e-6);
        assert_eq!(w[1].dist, 0.6);
        assert!((w[1].normal - Vec2::X).length() < 1e-6);
    }

    #[test]
    fn a_plateau_counts_once_at_its_middle() {
        let l = scan(&[(7, 1.0), (8, 0.5), (9, 0.5), (10, 0.5), (11, 1.0)]);
        let mut w = Vec::new();
        lidar_walls(&l, 2.0, &mut w);
        assert_eq!(w.len(), 1);
        assert!((w[0].normal - sector_dir(9)).length() < 1e-6);
        // A ring all around: every sector is a wall.
        lidar_walls(&[1.0; N_SECTORS], 2.0, &mut w);
        assert_eq!(w.len(), N_SECTORS);
    }
}
