//! LiDAR-like obstacle observation o_io (paper Fig. "perception" (b)).
//!
//! The full circle around a robot is split into [`N_SECTORS`] equal sectors; sector `k` is
//! centred on azimuth kπ/16 (the same directions as the discrete actions) and spans half a
//! sector to either side. Each sector reports the distance from the robot centre to the
//! nearest obstacle point inside that wedge, capped at `d_o,max`. The distance is exact, not
//! ray-sampled: for a convex primitive (a disk, a polygon edge) intersected with a convex
//! wedge, the nearest point is either the primitive's unconstrained nearest point, when it
//! lies in the wedge, or where one of the wedge's two boundary rays first meets the primitive.
//! Tests compare this with dense ray casting through parry2d.
//!
//! The same pass yields the nearest obstacle point overall and its velocity, which the GRF
//! obstacle and collision-aversion energies use (robots of another flock are moving disks).

use crate::obstacle::{closest_on_segment, Boundary, StaticScene};
use glam::Vec2;
use std::f32::consts::PI;
use std::sync::OnceLock;

/// Number of LiDAR sectors (l in the paper).
pub const N_SECTORS: usize = 32;
const DELTA: f32 = 2.0 * PI / N_SECTORS as f32;

/// Unit vectors of the sector boundaries: boundary `j` (between sector j-1 and j) lies at
/// azimuth (j - ½)·Δ.
fn boundary_dirs() -> &'static [Vec2; N_SECTORS] {
    static DIRS: OnceLock<[Vec2; N_SECTORS]> = OnceLock::new();
    DIRS.get_or_init(|| {
        std::array::from_fn(|j| {
            let a = (j as f32 - 0.5) * DELTA;
            Vec2::new(a.cos(), a.sin())
        })
    })
}

/// atan2 to about 1e-5 rad, without libm: only used as a first guess of the sector, which
/// [`sector_of`] then settles exactly against the boundary vectors.
#[inline]
fn approx_atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let (num, den) = if ax >= ay { (ay, ax) } else { (ax, ay) };
    let t = if den > 0.0 { num / den } else { 0.0 };
    let t2 = t * t;
    let mut a = t
        * (0.999_977_26
            + t2 * (-0.332_623_47
                + t2 * (0.193_543_46
                    + t2 * (-0.116_432_87 + t2 * (0.052_653_32 - t2 * 0.011_721_2)))));
    if ay > ax {
        a = 0.5 * PI - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 {
        -a
    } else {
        a
    }
}

/// Sector that contains the direction of `d` (must be non-zero). Membership is decided
/// exactly by the boundary vectors: d is in sector k iff it lies at or after boundary k and
/// strictly before boundary k+1, counter-clockwise. The same vectors cut the primitives, so
/// the sector of a nearest point and the boundary crossings always agree.
#[inline]
pub fn sector_of(d: Vec2) -> usize {
    let dirs = boundary_dirs();
    const MASK: usize = N_SECTORS - 1;
    // +N_SECTORS keeps the argument positive, so truncation is floor.
    let mut k = ((approx_atan2(d.y, d.x) + 0.5 * DELTA) / DELTA + N_SECTORS as f32) as usize & MASK;
    for _ in 0..4 {
        if dirs[k].perp_dot(d) < 0.0 {
            k = (k + MASK) & MASK;
        } else if d.perp_dot(dirs[(k + 1) & MASK]) <= 0.0 {
            k = (k + 1) & MASK;
        } else {
            break;
        }
    }
    k
}

/// The nearest obstacle point seen by one scan.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NearestObstacle {
    /// Obstacle point minus robot position.
    pub rel_p: Vec2,
    /// Velocity of that obstacle point (zero for static obstacles).
    pub vel: Vec2,
    /// |rel_p|.
    pub dist: f32,
}

/// One robot's scan: the sector distances and the nearest obstacle point within range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scan {
    pub sectors: [f32; N_SECTORS],
    pub nearest: Option<NearestObstacle>,
}

/// Accumulates primitives in robot-relative coordinates.
struct Scanner {
    range: f32,
    sectors: [f32; N_SECTORS],
    nearest: Option<NearestObstacle>,
}

impl Scanner {
    fn new(range: f32) -> Self {
        Self {
            range,
            sectors: [range; N_SECTORS],
            nearest: None,
        }
    }

    #[inline]
    fn offer(&mut self, sector: i32, d: f32) {
        let k = sector.rem_euclid(N_SECTORS as i32) as usize;
        if d < self.sectors[k] {
            self.sectors[k] = d;
        }
    }

    #[inline]
    fn offer_nearest(&mut self, rel_p: Vec2, dist: f32, vel: Vec2) {
        if dist < self.range && self.nearest.is_none_or(|n| dist < n.dist) {
            self.nearest = Some(NearestObstacle { rel_p, vel, dist });
        }
    }

    /// The robot centre is inside an obstacle: every sector sees it at distance 0.
    fn inside(&mut self, vel: Vec2) {
        self.sectors = [0.0; N_SECTORS];
        self.offer_nearest(Vec2::ZERO, 0.0, vel);
    }

    /// Visit every sector boundary crossed going counter-clockwise (by less than π) from
    /// direction `from` to direction `to`, with its unwrapped index and unit direction.
    #[inline]
    fn boundaries_between(ks: usize, ke: usize, mut f: impl FnMut(i32, Vec2)) {
        let dirs = boundary_dirs();
        let n = N_SECTORS as i32;
        let (ks, ke) = (ks as i32, ke as i32);
        let crossings = (ke - ks).rem_euclid(n);
        for j in ks + 1..=ks + crossings {
            f(j, dirs[j.rem_euclid(n) as usize]);
        }
    }

    /// Segment `[a, b]` (robot-relative) whose end points lie in sectors `ka` and `kb`.
    fn segment(&mut self, a: Vec2, ka: usize, b: Vec2, kb: usize, vel: Vec2) {
        let c = closest_on_segment(a, b, Vec2::ZERO);
        let dc = c.length();
        if dc >= self.range {
            return;
        }
        self.offer_nearest(c, dc, vel);
        if dc == 0.0 {
            // The centre lies on the segment: only the sectors towards its ends touch it.
            for e in [a, b] {
                if e != Vec2::ZERO {
                    self.offer(sector_of(e) as i32, 0.0);
                }
            }
            return;
        }
        let kc = if c == a {
            ka
        } else if c == b {
            kb
        } else {
            sector_of(c)
        };
        self.offer(kc as i32, dc);
        // Sweep counter-clockwise from one end to the other (the segment subtends < π).
        let (from, to) = if a.perp_dot(b) >= 0.0 {
            (ka, kb)
        } else {
            (kb, ka)
        };
        let e = b - a;
        Self::boundaries_between(from, to, |j, u| {
            let den = u.perp_dot(e);
            if den.abs() < 1e-12 {
                return;
            }
            let t = a.perp_dot(e) / den;
            if t > 0.0 && t < self.range {
                self.offer(j - 1, t);
                self.offer(j, t);
            }
        });
    }

    fn circle(&mut self, c: Vec2, radius: f32, vel: Vec2) {
        let dcen = c.length();
        let d = dcen - radius;
        if d >= self.range {
            return;
        }
        if d <= 0.0 {
            self.inside(vel);
            return;
        }
        let dir = c / dcen;
        self.offer_nearest(dir * d, d, vel);
        self.offer(sector_of(c) as i32, d);
        // Tangent directions: dir rotated by ± the half-angle asin(R/|c|).
        let (sin_h, cos_h) = (
            radius / dcen,
            (1.0 - (radius / dcen).powi(2)).max(0.0).sqrt(),
        );
        let from = Vec2::new(dir.x * cos_h + dir.y * sin_h, dir.y * cos_h - dir.x * sin_h);
        let to = Vec2::new(dir.x * cos_h - dir.y * sin_h, dir.y * cos_h + dir.x * sin_h);
        let c2r2 = dcen * dcen - radius * radius;
        Self::boundaries_between(sector_of(from), sector_of(to), |j, u| {
            let b = u.dot(c);
            let disc = b * b - c2r2;
            if b > 0.0 && disc >= 0.0 {
                let t = b - disc.sqrt();
                if t < self.range {
                    self.offer(j - 1, t);
                    self.offer(j, t);
                }
            }
        });
    }
}

/// Scan the static scene and the moving disks (robots of other flocks: centre, velocity)
/// from `origin`, with range `range`; `mover_radius` is their radius.
pub fn scan(
    origin: Vec2,
    scene: &StaticScene,
    movers: &[(Vec2, Vec2)],
    mover_radius: f32,
    range: f32,
) -> Scan {
    let mut s = Scanner::new(range);
    for o in &scene.obstacles {
        if o.aabb.distance(origin) >= range {
            continue;
        }
        match &o.boundary {
            Boundary::Circle { center, radius } => s.circle(*center - origin, *radius, Vec2::ZERO),
            Boundary::Polygon { vertices, .. } => {
                if o.contains(origin) {
                    s.inside(Vec2::ZERO);
                    continue;
                }
                // Only edges facing the robot can hold the nearest point of a wedge: a ray from
                // the centre enters the solid through one, and a local distance minimum on the
                // outline has the centre on its outer side. The outline is counter-clockwise, so
                // an edge faces the centre iff it runs clockwise as seen from there. Vertex
                // sectors are computed once and carried to the next edge.
                let n = vertices.len();
                let mut carried: Option<usize> = None;
                for i in 0..n {
                    let a = vertices[i] - origin;
                    let b = vertices[(i + 1) % n] - origin;
                    if a.perp_dot(b) >= 0.0 {
                        carried = None;
                        continue;
                    }
                    let ka = carried.unwrap_or_else(|| sector_of(a));
                    let kb = sector_of(b);
                    s.segment(a, ka, b, kb, Vec2::ZERO);
                    carried = Some(kb);
                }
            }
        }
    }
    for &[a, b] in &scene.walls {
        let (a, b) = (a - origin, b - origin);
        let k = |d: Vec2| if d == Vec2::ZERO { 0 } else { sector_of(d) };
        s.segment(a, k(a), b, k(b), Vec2::ZERO);
    }
    for &(c, v) in movers {
        s.circle(c - origin, mover_radius, v);
    }
    Scan {
        sectors: s.sectors,
        nearest: s.nearest,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::obstacle::{Arena, Obstacle, ObstacleSpec};
    use parry2d::math::Pose;
    use parry2d::query::{Ray, RayCast};
    use parry2d::shape::{Ball, Segment};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f32::consts::TAU;

    /// Minimum over `rays` rays per sector (plus both exact boundary rays) of the first hit.
    fn dense_ray_scan(
        origin: Vec2,
        scene: &StaticScene,
        movers: &[(Vec2, Vec2)],
        r: f32,
        range: f32,
        rays: usize,
    ) -> [f32; N_SECTORS] {
        let mut out = [range; N_SECTORS];
        for (k, slot) in out.iter_mut().enumerate() {
            for m in 0..=rays {
                let a = (k as f32 - 0.5) * DELTA + DELTA * m as f32 / rays as f32;
                let dir = Vec2::new(a.cos(), a.sin());
                let ray = Ray::new(origin, dir);
                let mut best = range;
                for o in &scene.obstacles {
                    if let Some(t) = o.cast_ray(origin, dir, range) {
                        best = best.min(t);
                    }
                }
                for &[p, q] in &scene.walls {
                    if let Some(t) = Segment::new(p, q).cast_ray(&Pose::IDENTITY, &ray, range, true)
                    {
                        best = best.min(t);
                    }
                }
                for &(c, _) in movers {
                    let ball = Ball::new(r);
                    if let Some(t) = ball.cast_ray(&Pose::from_translation(c), &ray, range, true) {
                        best = best.min(t);
                    }
                }
                *slot = slot.min(best);
            }
        }
        out
    }

    fn random_scene(rng: &mut ChaCha8Rng) -> (StaticScene, Vec<(Vec2, Vec2)>) {
        let mut obstacles = Vec::new();
        for _ in 0..rng.random_range(3..9) {
            let c = Vec2::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
            let spec = match rng.random_range(0..3) {
                0 => ObstacleSpec::Circle {
                    center: c.into(),
                    radius: rng.random_range(0.1..0.8),
                },
                1 => {
                    // Random convex polygon: sorted angles on a circle.
                    let n = rng.random_range(3..7);
                    let mut angles: Vec<f32> =
                        (0..n).map(|_| rng.random_range(0.0..2.0 * PI)).collect();
                    angles.sort_by(f32::total_cmp);
                    let rad = rng.random_range(0.2..0.9);
                    ObstacleSpec::Polygon {
                        points: angles
                            .iter()
                            .map(|a| [c.x + rad * a.cos(), c.y + rad * a.sin()])
                            .collect(),
                    }
                }
                _ => {
                    // A star-shaped non-convex polygon.
                    let n = rng.random_range(5..9);
                    ObstacleSpec::Polygon {
                        points: (0..n)
                            .map(|i| {
                                let a = 2.0 * PI * i as f32 / n as f32;
                                let rad = if i % 2 == 0 { 0.9 } else { 0.35 };
                                [c.x + rad * a.cos(), c.y + rad * a.sin()]
                            })
                            .collect(),
                    }
                }
            };
            if let Ok(o) = Obstacle::new(spec) {
                obstacles.push(o);
            }
        }
        let arena = Arena {
            min: [-4.0, -4.0],
            max: [4.0, 4.0],
            walls: true,
        };
        let movers = (0..rng.random_range(0..4))
            .map(|_| {
                (
                    Vec2::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)),
                    Vec2::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5)),
                )
            })
            .collect();
        (StaticScene::new(obstacles, Some(&arena)), movers)
    }

    #[test]
    fn wedge_distance_matches_dense_ray_casting() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let range = 2.0;
        let r = 0.15;
        let mut checked = 0;
        for _ in 0..30 {
            let (scene, movers) = random_scene(&mut rng);
            for _ in 0..4 {
                let origin = Vec2::new(rng.random_range(-3.8..3.8), rng.random_range(-3.8..3.8));
                if scene.obstacles.iter().any(|o| o.contains(origin))
                    || movers.iter().any(|(c, _)| c.distance(origin) <= r)
                {
                    continue;
                }
                let exact = scan(origin, &scene, &movers, r, range);
                let rays = dense_ray_scan(origin, &scene, &movers, r, range, 400);
                for k in 0..N_SECTORS {
                    // Rays only sample the wedge, so they can never see closer than exact.
                    assert!(
                        exact.sectors[k] <= rays[k] + 1e-4,
                        "sector {k} at {origin}: exact {} > rays {}",
                        exact.sectors[k],
                        rays[k]
                    );
                    assert!(
                        rays[k] - exact.sectors[k] < 0.02,
                        "sector {k} at {origin}: exact {} rays {}",
                        exact.sectors[k],
                        rays[k]
                    );
                }
                // The nearest point overall is the minimum over sectors and matches parry2d.
                let min_sector = exact.sectors.iter().copied().fold(range, f32::min);
                let mut truth = scene.nearest_point(origin).map_or(range, |(_, d)| d);
                for (c, _) in &movers {
                    truth = truth.min(c.distance(origin) - r);
                }
                let truth = truth.min(range);
                // parry2d projects onto convex polygons with GJK, accurate to about 1e-3.
                assert!(
                    (min_sector - truth).abs() < 2e-3,
                    "min {min_sector} truth {truth} at {origin}: {:?} movers {movers:?}",
                    scene.obstacles.iter().map(|o| &o.spec).collect::<Vec<_>>()
                );
                match exact.nearest {
                    Some(n) => assert_eq!(n.dist, min_sector),
                    None => assert!(truth >= range - 1e-6),
                }
                checked += 1;
            }
        }
        assert!(checked > 50, "only {checked} scans checked");
    }

    #[test]
    fn sector_of_agrees_with_atan2_away_from_boundaries() {
        for k in 0..3600 {
            let a = k as f32 * TAU / 3600.0 - PI;
            let want = (((a + 0.5 * DELTA) / DELTA).floor() as i32).rem_euclid(32) as usize;
            let off = ((a + 0.5 * DELTA) / DELTA).fract().abs();
            if off > 1e-4 && off < 1.0 - 1e-4 {
                assert_eq!(sector_of(Vec2::new(a.cos(), a.sin())), want, "angle {a}");
            }
        }
        assert!((approx_atan2(-1.0, -1.0) + 0.75 * PI).abs() < 1e-5);
    }

    #[test]
    fn empty_scene_reads_range_everywhere() {
        let s = scan(Vec2::ZERO, &StaticScene::default(), &[], 0.15, 2.0);
        assert!(s.sectors.iter().all(|&d| d == 2.0));
        assert!(s.nearest.is_none());
    }

    #[test]
    fn circle_straight_ahead_lands_in_sector_zero() {
        let scene = StaticScene::new(
            vec![Obstacle::new(ObstacleSpec::Circle {
                center: [1.0, 0.0],
                radius: 0.02,
            })
            .unwrap()],
            None,
        );
        let s = scan(Vec2::ZERO, &scene, &[], 0.15, 2.0);
        assert!((s.sectors[0] - 0.98).abs() < 1e-6);
        assert!(s.sectors[1..].iter().all(|&d| d == 2.0));
        // Moving disk of another flock: its velocity is reported.
        let s = scan(
            Vec2::ZERO,
            &StaticScene::default(),
            &[(Vec2::new(0.0, 1.0), Vec2::X)],
            0.15,
            2.0,
        );
        assert_eq!(sector_of(Vec2::Y), 8);
        assert!((s.sectors[8] - 0.85).abs() < 1e-6);
        assert_eq!(s.nearest.unwrap().vel, Vec2::X);
    }

    #[test]
    fn inside_an_obstacle_reads_zero() {
        let scene = StaticScene::new(
            vec![Obstacle::new(ObstacleSpec::Polygon {
                points: vec![[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]],
            })
            .unwrap()],
            None,
        );
        let s = scan(Vec2::ZERO, &scene, &[], 0.15, 2.0);
        assert!(s.sectors.iter().all(|&d| d == 0.0));
        assert_eq!(s.nearest.unwrap().dist, 0.0);
    }
}
