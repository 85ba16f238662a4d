//! Static obstacles: circles, convex polygons, non-convex polygons (parry2d shapes) and the
//! arena walls.
//!
//! parry2d holds the solid shape of every obstacle (a non-convex polygon is triangulated by
//! ear clipping and merged into convex parts, so it stays exact); we use it for containment,
//! nearest-point projection and ray casting. The LiDAR ([`crate::lidar`]) works on the same
//! obstacles' primitive boundaries: a circle, or the polygon's edges.

use crate::error::{invalid, Invalid};
use glam::Vec2;
use parry2d::math::Pose;
use parry2d::query::Ray;
use parry2d::shape::{Ball, Compound, ConvexPolygon, SharedShape, TriMesh};
use serde::{Deserialize, Serialize};

/// The geometric description of one obstacle, as written in a scenario file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObstacleSpec {
    /// A disk (a cylinder seen from above).
    Circle { center: [f32; 2], radius: f32 },
    /// A simple polygon, convex or not, vertices in order (either winding).
    Polygon { points: Vec<[f32; 2]> },
}

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: Vec2,
    pub max: Vec2,
}

impl Aabb {
    pub fn from_points(points: &[Vec2]) -> Self {
        let mut min = Vec2::splat(f32::INFINITY);
        let mut max = Vec2::splat(f32::NEG_INFINITY);
        for &p in points {
            min = min.min(p);
            max = max.max(p);
        }
        Self { min, max }
    }

    /// Distance from `p` to the box (0 inside).
    #[inline]
    pub fn distance(&self, p: Vec2) -> f32 {
        let d = (self.min - p).max(p - self.max).max(Vec2::ZERO);
        d.length()
    }

    pub fn contains(&self, p: Vec2) -> bool {
        p.cmpge(self.min).all() && p.cmple(self.max).all()
    }
}

/// The boundary primitive the LiDAR and the energies work on.
#[derive(Clone, Debug)]
pub enum Boundary {
    Circle {
        center: Vec2,
        radius: f32,
    },
    /// Closed polygon outline as a vertex loop.
    Polygon {
        vertices: Vec<Vec2>,
        convex: bool,
    },
}

/// One static obstacle.
#[derive(Clone)]
pub struct Obstacle {
    pub spec: ObstacleSpec,
    pub boundary: Boundary,
    pub aabb: Aabb,
    /// The solid parry2d shape, placed by `pose`.
    pub shape: SharedShape,
    pub pose: Pose,
}

impl std::fmt::Debug for Obstacle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Obstacle")
            .field("spec", &self.spec)
            .finish()
    }
}

/// Twice the signed area of a vertex loop (positive if counter-clockwise).
fn signed_area2(v: &[Vec2]) -> f32 {
    let n = v.len();
    (0..n).map(|i| v[i].perp_dot(v[(i + 1) % n])).sum()
}

fn is_convex(v: &[Vec2]) -> bool {
    let n = v.len();
    let s = signed_area2(v).signum();
    (0..n).all(|i| {
        let a = v[i];
        let b = v[(i + 1) % n];
        let c = v[(i + 2) % n];
        (b - a).perp_dot(c - b) * s >= -1e-6
    })
}

fn segments_cross(a: Vec2, b: Vec2, c: Vec2, d: Vec2) -> bool {
    let o = |p: Vec2, q: Vec2, r: Vec2| (q - p).perp_dot(r - p);
    let (d1, d2, d3, d4) = (o(c, d, a), o(c, d, b), o(a, b, c), o(a, b, d));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

fn is_simple(v: &[Vec2]) -> bool {
    let n = v.len();
    for i in 0..n {
        for j in i + 1..n {
            if j == i + 1 || (i == 0 && j == n - 1) {
                continue;
            }
            if segments_cross(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]) {
                return false;
            }
        }
    }
    true
}

impl Obstacle {
    /// Build an obstacle from its description; the error says what is wrong with it.
    pub fn new(spec: ObstacleSpec) -> Result<Self, Invalid> {
        match &spec {
            ObstacleSpec::Circle { center, radius } => {
                let c = crate::limits::point("circle center", *center)?;
                crate::limits::length("circle radius", *radius)?;
                if *radius <= 0.0 {
                    return Err(invalid!("circle needs a radius > 0, got {radius}"));
                }
                let r = Vec2::splat(*radius);
                Ok(Self {
                    boundary: Boundary::Circle {
                        center: c,
                        radius: *radius,
                    },
                    aabb: Aabb {
                        min: c - r,
                        max: c + r,
                    },
                    shape: SharedShape::new(Ball::new(*radius)),
                    pose: Pose::from_translation(c),
                    spec,
                })
            }
            ObstacleSpec::Polygon { points } => {
                let mut v = points
                    .iter()
                    .map(|&p| crate::limits::point("polygon point", p))
                    .collect::<Result<Vec<Vec2>, Invalid>>()?;
                if v.len() < 3 {
                    return Err(invalid!("polygon needs at least 3 points, got {}", v.len()));
                }
                if !is_simple(&v) {
                    return Err("polygon edges cross each other (it must be simple)".into());
                }
                if signed_area2(&v).abs() < 1e-6 {
                    return Err("polygon has zero area".into());
                }
                if signed_area2(&v) < 0.0 {
                    v.reverse(); // counter-clockwise from here on
                }
                let convex = is_convex(&v);
                let shape = if convex {
                    let poly = ConvexPolygon::from_convex_polyline(v.clone())
                        .ok_or("convex polygon is degenerate")?;
                    // parry drops (nearly) collinear vertices; keep its outline so that the
                    // LiDAR boundary and the solid shape are the same polygon.
                    v = poly.points().to_vec();
                    SharedShape::new(poly)
                } else {
                    let mesh = TriMesh::from_polygon(v.clone())
                        .ok_or("non-convex polygon could not be triangulated")?;
                    let compound = Compound::decompose_trimesh(&mesh)
                        .ok_or("non-convex polygon could not be decomposed")?;
                    SharedShape::new(compound)
                };
                Ok(Self {
                    aabb: Aabb::from_points(&v),
                    boundary: Boundary::Polygon {
                        vertices: v,
                        convex,
                    },
                    shape,
                    pose: Pose::IDENTITY,
                    spec,
                })
            }
        }
    }

    /// Is `p` inside the solid obstacle?
    pub fn contains(&self, p: Vec2) -> bool {
        self.aabb.contains(p) && self.shape.contains_point(&self.pose, p)
    }

    /// Nearest point of the solid obstacle to `p` (`p` itself if inside) and its distance.
    pub fn nearest_point(&self, p: Vec2) -> (Vec2, f32) {
        let proj = self.shape.project_point(&self.pose, p, true);
        (proj.point, (proj.point - p).length())
    }

    /// First hit of a ray from `origin` along unit `dir` within `max_t` (parry2d, solid).
    pub fn cast_ray(&self, origin: Vec2, dir: Vec2, max_t: f32) -> Option<f32> {
        self.shape
            .cast_ray(&self.pose, &Ray::new(origin, dir), max_t, true)
    }

    pub fn is_convex(&self) -> bool {
        match &self.boundary {
            Boundary::Circle { .. } => true,
            Boundary::Polygon { convex, .. } => *convex,
        }
    }
}

/// The rectangular arena; with `walls` its sides are obstacles.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arena {
    pub min: [f32; 2],
    pub max: [f32; 2],
    #[serde(default)]
    pub walls: bool,
}

impl Arena {
    pub fn min(&self) -> Vec2 {
        Vec2::from(self.min)
    }
    pub fn max(&self) -> Vec2 {
        Vec2::from(self.max)
    }
    /// The four wall segments, counter-clockwise.
    pub fn wall_segments(&self) -> [[Vec2; 2]; 4] {
        let (a, c) = (self.min(), self.max());
        let b = Vec2::new(c.x, a.y);
        let d = Vec2::new(a.x, c.y);
        [[a, b], [b, c], [c, d], [d, a]]
    }
    pub fn validate(&self) -> Result<(), Invalid> {
        let a = crate::limits::point("arena.min", self.min)?;
        let c = crate::limits::point("arena.max", self.max)?;
        if c.x <= a.x || c.y <= a.y {
            return Err(invalid!(
                "arena needs finite min < max, got min {:?} max {:?}",
                self.min,
                self.max
            ));
        }
        Ok(())
    }
}

/// Everything static in the world: the obstacles and the (optional) walls.
#[derive(Clone, Debug, Default)]
pub struct StaticScene {
    pub obstacles: Vec<Obstacle>,
    /// Wall segments (empty if the arena has no walls).
    pub walls: Vec<[Vec2; 2]>,
}

impl StaticScene {
    pub fn new(obstacles: Vec<Obstacle>, arena: Option<&Arena>) -> Self {
        let walls = match arena {
            Some(a) if a.walls => a.wall_segments().to_vec(),
            _ => Vec::new(),
        };
        Self { obstacles, walls }
    }

    /// Distance from `p` to the nearest static obstacle or wall, and that point (exact; used
    /// by tests and by scenario generation, the simulator gets it from the LiDAR pass).
    pub fn nearest_point(&self, p: Vec2) -> Option<(Vec2, f32)> {
        let mut best: Option<(Vec2, f32)> = None;
        let mut consider = |q: Vec2, d: f32| {
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((q, d));
            }
        };
        for o in &self.obstacles {
            let (q, d) = o.nearest_point(p);
            consider(q, d);
        }
        for &[a, b] in &self.walls {
            let q = closest_on_segment(a, b, p);
            consider(q, (q - p).length());
        }
        best
    }
}

/// Closest point to `p` on segment `[a, b]`.
#[inline]
pub fn closest_on_segment(a: Vec2, b: Vec2, p: Vec2) -> Vec2 {
    let ab = b - a;
    let l2 = ab.length_squared();
    if l2 <= 0.0 {
        return a;
    }
    let t = ((p - a).dot(ab) / l2).clamp(0.0, 1.0);
    a + ab * t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::OneLine;

    fn u_shape() -> Obstacle {
        // A "U" opening upwards: non-convex.
        Obstacle::new(ObstacleSpec::Polygon {
            points: vec![
                [0.0, 0.0],
                [3.0, 0.0],
                [3.0, 3.0],
                [2.0, 3.0],
                [2.0, 1.0],
                [1.0, 1.0],
                [1.0, 3.0],
                [0.0, 3.0],
            ],
        })
        .unwrap()
    }

    #[test]
    fn non_convex_polygon_is_exact() {
        let u = u_shape();
        assert!(!u.is_convex());
        assert!(u.contains(Vec2::new(0.5, 2.5)));
        assert!(u.contains(Vec2::new(2.5, 0.5)));
        // Inside the notch of the U: not part of the obstacle.
        assert!(!u.contains(Vec2::new(1.5, 2.0)));
        let (q, d) = u.nearest_point(Vec2::new(1.5, 2.0));
        assert!((d - 0.5).abs() < 1e-5, "d = {d}, q = {q}");
        // A ray down the notch hits the notch floor at y = 1.
        let t = u
            .cast_ray(Vec2::new(1.5, 5.0), Vec2::new(0.0, -1.0), 10.0)
            .unwrap();
        assert!((t - 4.0).abs() < 1e-5, "t = {t}");
    }

    #[test]
    fn clockwise_input_is_accepted() {
        let o = Obstacle::new(ObstacleSpec::Polygon {
            points: vec![[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0]],
        })
        .unwrap();
        assert!(o.is_convex());
        assert!(o.contains(Vec2::new(0.5, 0.5)));
    }

    #[test]
    fn bad_polygons_are_rejected() {
        let bow_tie = ObstacleSpec::Polygon {
            points: vec![[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]],
        };
        assert!(Obstacle::new(bow_tie)
            .unwrap_err()
            .one_line()
            .contains("cross"));
        let two = ObstacleSpec::Polygon {
            points: vec![[0.0, 0.0], [1.0, 1.0]],
        };
        assert!(Obstacle::new(two).is_err());
        let nan = ObstacleSpec::Circle {
            center: [f32::NAN, 0.0],
            radius: 1.0,
        };
        assert!(Obstacle::new(nan).is_err());
    }
}
