//! The view channels: a run as Foxglove's well-known schemas (protobuf, encoded with the
//! `foxglove` SDK's own types and descriptors), so Foxglove, Rerun and the ROS tools draw a
//! recording or a live run without a plugin.
//!
//! | topic | schema | one message per |
//! |---|---|---|
//! | [`TOPIC_SCENE`] | `foxglove.SceneUpdate` | step: one entity per robot (`robot/I`: a disc of the robot's radius in its flock's colour, an arrow for its velocity, a marker for its status: a red ball while stopped after a collision, a small red ball once it has collided, a black box once its controller failed), one per flock's target (`target/F`), the step and time (`clock`, whose metadata holds `step`, `sim_time` and `stamp_ns`), and optionally one robot's LiDAR rays (`lidar/I`) |
//! | [`TOPIC_OBSTACLES`] | `foxglove.SceneUpdate` | recording (with the first step; live: again every [`OBSTACLES_EVERY`] frames): the obstacles (`obstacle/K`: circles as cylinders, polygons as outlines) and the arena walls (`walls`) |
//! | [`topic_poses`] (`/murmur/view/poses/flockF`) | `foxglove.PosesInFrame` | step and flock: its robots' poses in id order (heading along the velocity) |
//! | [`TOPIC_TF`] | `foxglove.FrameTransforms` | step: the [`FRAME`] frame and, under it, each flock's target as frame `targetF` |
//!
//! Everything is in frame [`FRAME`] (metres, z up, the plane z = 0). The messages' own
//! timestamps are the frame's CLOCK_MONOTONIC stamp (they tie a view message to its
//! `/murmur/frame` message); the log times are wall-clock (see the crate's documentation).

use foxglove::messages::{
    line_primitive, ArrowPrimitive, Color, CubePrimitive, CylinderPrimitive, FrameTransform,
    FrameTransforms, KeyValuePair, LinePrimitive, Point3, Pose, PosesInFrame, Quaternion,
    SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, Vector3,
};
use foxglove::Encode;
use murmur_runtime::msg::FrameHeader;
use murmur_world::lidar::N_SECTORS;
use murmur_world::observation::{STATUS_COLLIDED, STATUS_FAILED, STATUS_STOPPED};
use murmur_world::obstacle::Boundary;
use murmur_world::{StateView, Vec2, World};
use std::fmt;
use std::str::FromStr;

/// The robots, their targets, the step (and optional LiDAR rays).
pub const TOPIC_SCENE: &str = "/murmur/view/scene";
/// The obstacles and walls.
pub const TOPIC_OBSTACLES: &str = "/murmur/view/obstacles";
/// The frames.
pub const TOPIC_TF: &str = "/murmur/view/tf";
/// The frame every view message is in.
pub const FRAME: &str = "world";
/// Live: the obstacles go out again every this many frames (a viewer that connects later
/// sees them too).
pub const OBSTACLES_EVERY: u64 = 20;

/// Flock `f`'s poses.
pub fn topic_poses(flock: usize) -> String {
    format!("/murmur/view/poses/flock{flock}")
}

/// The address the live view (`--live`) serves on when given without one.
pub const LIVE_DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// Which view channels a recording gets (`--record-view`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViewMode {
    /// murmur's own channels only.
    None,
    /// The view channels of this module.
    #[default]
    Scene,
}

impl ViewMode {
    pub const NAMES: [&'static str; 2] = ["none", "scene"];
}

impl fmt::Display for ViewMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ViewMode::None => "none",
            ViewMode::Scene => "scene",
        })
    }
}

impl FromStr for ViewMode {
    type Err = murmur_runtime::error::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(ViewMode::None),
            "scene" => Ok(ViewMode::Scene),
            _ => Err(murmur_runtime::error::UnknownName {
                what: "view",
                got: s.to_string(),
                known: Self::NAMES.join(", "),
            }),
        }
    }
}

/// What the view draws that does not change during a run: the obstacles, the walls, the
/// robots' radius and the LiDAR range, taken from the run's world.
#[derive(Clone, Debug)]
pub struct ViewScene {
    radius: f32,
    flocks: usize,
    d_o_max: f32,
    obstacles: Vec<Boundary>,
    walls: Vec<[Vec2; 2]>,
    /// Where the clock text stands.
    corner: Vec2,
    lidar: Option<usize>,
}

/// One step's view messages.
#[derive(Clone, Debug, PartialEq)]
pub struct StepView {
    pub scene: SceneUpdate,
    /// By flock.
    pub poses: Vec<PosesInFrame>,
    pub tf: FrameTransforms,
}

/// The colour of flock `f` (the same palette as `murmur render`'s).
pub fn flock_colour(f: usize) -> [u8; 3] {
    const C: [[u8; 3]; 8] = [
        [0, 114, 178],
        [213, 94, 0],
        [0, 158, 115],
        [204, 121, 167],
        [230, 159, 0],
        [86, 180, 233],
        [120, 120, 20],
        [60, 60, 60],
    ];
    C[f % C.len()]
}

fn rgb([r, g, b]: [u8; 3], a: f64) -> Color {
    Color {
        r: r as f64 / 255.0,
        g: g as f64 / 255.0,
        b: b as f64 / 255.0,
        a,
    }
}

fn grey(v: f64, a: f64) -> Color {
    Color {
        r: v,
        g: v,
        b: v,
        a,
    }
}

const RED: Color = Color {
    r: 0.85,
    g: 0.1,
    b: 0.1,
    a: 1.0,
};

/// A CLOCK_MONOTONIC stamp (ns) as a message timestamp.
pub fn timestamp(ns: u64) -> Timestamp {
    let sec = (ns / 1_000_000_000).min(u32::MAX as u64) as u32;
    Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

fn point(p: Vec2, z: f64) -> Point3 {
    Point3 {
        x: p.x as f64,
        y: p.y as f64,
        z,
    }
}

fn vector(p: Vec2, z: f64) -> Vector3 {
    Vector3 {
        x: p.x as f64,
        y: p.y as f64,
        z,
    }
}

const IDENTITY: Quaternion = Quaternion {
    x: 0.0,
    y: 0.0,
    z: 0.0,
    w: 1.0,
};

/// A rotation by `yaw` about z.
fn yaw(a: f64) -> Quaternion {
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: (a / 2.0).sin(),
        w: (a / 2.0).cos(),
    }
}

/// Heading along `v` (identity at rest or for a non-finite velocity).
fn heading(v: Vec2) -> Quaternion {
    if v.is_finite() && v.length_squared() > 1e-12 {
        yaw((v.y as f64).atan2(v.x as f64))
    } else {
        IDENTITY
    }
}

fn pose(p: Vec2, z: f64, orientation: Quaternion) -> Pose {
    Pose {
        position: Some(vector(p, z)),
        orientation: Some(orientation),
    }
}

fn entity(id: String, stamp: Timestamp) -> SceneEntity {
    SceneEntity {
        timestamp: Some(stamp),
        frame_id: FRAME.into(),
        id,
        ..Default::default()
    }
}

impl ViewScene {
    /// The view of `world`'s run.
    pub fn from_world(world: &World) -> Self {
        let scene = world.scene();
        let mut lo = Vec2::splat(f32::INFINITY);
        let mut grow = |p: Vec2| {
            if p.is_finite() {
                lo = lo.min(p);
            }
        };
        if let Some(a) = world.arena() {
            grow(a.min());
        }
        for p in world.positions() {
            grow(*p);
        }
        for o in &scene.obstacles {
            grow(o.aabb.min);
        }
        ViewScene {
            radius: world.params().physics.radius,
            flocks: world.num_flocks(),
            d_o_max: world.params().open.d_o_max,
            obstacles: scene.obstacles.iter().map(|o| o.boundary.clone()).collect(),
            walls: scene.walls.clone(),
            corner: if lo.is_finite() {
                lo - Vec2::splat(0.5)
            } else {
                Vec2::ZERO
            },
            lidar: None,
        }
    }

    /// Also draw robot `robot`'s LiDAR rays (one line per sector, to the reading).
    pub fn with_lidar(mut self, robot: Option<usize>) -> Self {
        self.lidar = robot;
        self
    }

    /// Flocks of the run (one poses channel each).
    pub fn flocks(&self) -> usize {
        self.flocks
    }

    /// Obstacles of the run.
    pub fn obstacle_count(&self) -> usize {
        self.obstacles.len()
    }

    /// The obstacles and walls, stamped `stamp_ns` (CLOCK_MONOTONIC).
    pub fn obstacles(&self, stamp_ns: u64) -> SceneUpdate {
        let stamp = timestamp(stamp_ns);
        let fill = grey(0.55, 0.8);
        let mut entities = Vec::with_capacity(self.obstacles.len() + 1);
        for (k, o) in self.obstacles.iter().enumerate() {
            let mut e = entity(format!("obstacle/{k}"), stamp);
            match o {
                Boundary::Circle { center, radius } => {
                    let d = 2.0 * *radius as f64;
                    e.cylinders.push(CylinderPrimitive {
                        pose: Some(pose(*center, 0.25, IDENTITY)),
                        size: Some(Vector3 { x: d, y: d, z: 0.5 }),
                        bottom_scale: 1.0,
                        top_scale: 1.0,
                        color: Some(fill),
                    });
                }
                Boundary::Polygon { vertices, .. } => {
                    e.lines.push(LinePrimitive {
                        r#type: line_primitive::Type::LineLoop as i32,
                        pose: Some(pose(Vec2::ZERO, 0.0, IDENTITY)),
                        thickness: 0.06,
                        scale_invariant: false,
                        points: vertices.iter().map(|v| point(*v, 0.0)).collect(),
                        color: Some(grey(0.35, 1.0)),
                        ..Default::default()
                    });
                }
            }
            entities.push(e);
        }
        if !self.walls.is_empty() {
            let mut e = entity("walls".into(), stamp);
            e.lines.push(LinePrimitive {
                r#type: line_primitive::Type::LineList as i32,
                pose: Some(pose(Vec2::ZERO, 0.0, IDENTITY)),
                thickness: 0.1,
                scale_invariant: false,
                points: self
                    .walls
                    .iter()
                    .flat_map(|[a, b]| [point(*a, 0.0), point(*b, 0.0)])
                    .collect(),
                color: Some(grey(0.3, 1.0)),
                ..Default::default()
            });
            entities.push(e);
        }
        SceneUpdate {
            deletions: Vec::new(),
            entities,
        }
    }

    /// The view of one frame.
    pub fn step(&self, header: &FrameHeader, v: &StateView) -> StepView {
        let stamp = timestamp(header.stamp_ns);
        let n = v.p.len();
        let r = self.radius as f64;
        let d = 2.0 * r;
        let mut entities = Vec::with_capacity(n + v.targets.len() + 2);
        let mut poses: Vec<PosesInFrame> = (0..v.targets.len())
            .map(|_| PosesInFrame {
                timestamp: Some(stamp),
                frame_id: FRAME.into(),
                poses: Vec::new(),
            })
            .collect();
        for i in 0..n {
            let (p, vel, f, status) = (v.p[i], v.v[i], v.flock[i] as usize, v.status[i]);
            let colour = flock_colour(f);
            let turn = heading(vel);
            let mut e = entity(format!("robot/{i}"), stamp);
            e.cylinders.push(CylinderPrimitive {
                pose: Some(pose(p, 0.05, IDENTITY)),
                size: Some(Vector3 { x: d, y: d, z: 0.1 }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: Some(rgb(colour, 1.0)),
            });
            let speed = vel.length() as f64;
            if speed.is_finite() && speed > 1e-3 {
                // One second of travel.
                e.arrows.push(ArrowPrimitive {
                    pose: Some(pose(p, 0.12, turn)),
                    shaft_length: speed,
                    shaft_diameter: 0.3 * r,
                    head_length: 0.6 * r,
                    head_diameter: 0.7 * r,
                    color: Some(rgb(colour.map(|c| c / 2), 1.0)),
                });
            }
            if status & STATUS_FAILED != 0 {
                e.cubes.push(CubePrimitive {
                    pose: Some(pose(p, 0.2, IDENTITY)),
                    size: Some(Vector3 { x: r, y: r, z: r }),
                    color: Some(grey(0.0, 1.0)),
                });
            } else if status & (STATUS_STOPPED | STATUS_COLLIDED) != 0 {
                let s = if status & STATUS_STOPPED != 0 {
                    1.2 * r
                } else {
                    0.6 * r
                };
                e.spheres.push(SpherePrimitive {
                    pose: Some(pose(p, 0.2, IDENTITY)),
                    size: Some(Vector3 { x: s, y: s, z: s }),
                    color: Some(RED),
                });
            }
            entities.push(e);
            if let Some(ps) = poses.get_mut(f) {
                ps.poses.push(pose(p, 0.0, turn));
            }
        }
        let mut tf = FrameTransforms {
            transforms: Vec::with_capacity(v.targets.len()),
        };
        for (f, t) in v.targets.iter().enumerate() {
            let colour = flock_colour(f);
            let mut e = entity(format!("target/{f}"), stamp);
            e.spheres.push(SpherePrimitive {
                pose: Some(pose(t.p, 0.05, IDENTITY)),
                size: Some(Vector3 {
                    x: 0.3,
                    y: 0.3,
                    z: 0.3,
                }),
                color: Some(rgb(colour, 0.5)),
            });
            let speed = t.v.length() as f64;
            if speed.is_finite() && speed > 1e-3 {
                e.arrows.push(ArrowPrimitive {
                    pose: Some(pose(t.p, 0.05, heading(t.v))),
                    shaft_length: speed,
                    shaft_diameter: 0.04,
                    head_length: 0.1,
                    head_diameter: 0.12,
                    color: Some(rgb(colour, 0.5)),
                });
            }
            entities.push(e);
            tf.transforms.push(FrameTransform {
                timestamp: Some(stamp),
                parent_frame_id: FRAME.into(),
                child_frame_id: format!("target{f}"),
                translation: Some(vector(t.p, 0.0)),
                rotation: Some(IDENTITY),
            });
        }
        if let Some(i) = self.lidar.filter(|&i| i < n) {
            let p = v.p[i];
            let mut e = entity(format!("lidar/{i}"), stamp);
            let mut points = Vec::with_capacity(2 * N_SECTORS);
            for (k, &dist) in v.lidar[i].iter().enumerate() {
                let a = k as f32 * std::f32::consts::TAU / N_SECTORS as f32;
                let reach = if dist.is_finite() {
                    dist.clamp(0.0, self.d_o_max)
                } else {
                    0.0
                };
                points.push(point(p, 0.02));
                points.push(point(p + reach * Vec2::new(a.cos(), a.sin()), 0.02));
            }
            e.lines.push(LinePrimitive {
                r#type: line_primitive::Type::LineList as i32,
                pose: Some(pose(Vec2::ZERO, 0.0, IDENTITY)),
                thickness: 0.02,
                scale_invariant: false,
                points,
                color: Some(Color {
                    r: 0.9,
                    g: 0.2,
                    b: 0.6,
                    a: 0.7,
                }),
                ..Default::default()
            });
            entities.push(e);
        }
        let mut clock = entity("clock".into(), stamp);
        clock.texts.push(TextPrimitive {
            pose: Some(pose(self.corner, 0.0, IDENTITY)),
            billboard: true,
            font_size: 14.0,
            scale_invariant: true,
            color: Some(grey(0.1, 1.0)),
            text: format!("step {}  t = {:.1} s", header.step, header.sim_time),
        });
        clock.metadata = vec![
            KeyValuePair {
                key: "step".into(),
                value: header.step.to_string(),
            },
            KeyValuePair {
                key: "sim_time".into(),
                value: header.sim_time.to_string(),
            },
            KeyValuePair {
                key: "stamp_ns".into(),
                value: header.stamp_ns.to_string(),
            },
        ];
        entities.push(clock);
        StepView {
            scene: SceneUpdate {
                deletions: Vec::new(),
                entities,
            },
            poses,
            tf,
        }
    }
}

/// `msg`'s protobuf bytes into `buf` (cleared first).
pub fn encode<T: Encode>(msg: &T, buf: &mut Vec<u8>) {
    buf.clear();
    if let Some(n) = msg.encoded_len() {
        buf.reserve(n);
    }
    // A Vec grows: encoding into it cannot run out of room.
    let _ = msg.encode(buf);
}

/// A schema of the view channels: (name, encoding, data).
pub fn schema<T: Encode>() -> (String, String, Vec<u8>) {
    let s = T::get_schema().expect("foxglove's well-known schemas have one");
    (s.name, s.encoding, s.data.into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn a_step_draws_every_robot_and_target_and_decodes_back() {
        let w = crate::testutil::world();
        let scene = ViewScene::from_world(&w).with_lidar(Some(1));
        let h = murmur_runtime::world_node::header(&w, 0, 1, false);
        let view = w.view();
        let s = scene.step(&h, &view);
        let mut buf = Vec::new();
        encode(&s.scene, &mut buf);
        let back = SceneUpdate::decode(&buf[..]).unwrap();
        assert_eq!(back, s.scene);
        let robots: Vec<_> = back
            .entities
            .iter()
            .filter(|e| e.id.starts_with("robot/"))
            .collect();
        assert_eq!(robots.len(), w.len());
        for (i, e) in robots.iter().enumerate() {
            assert_eq!(e.id, format!("robot/{i}"));
            let p = e.cylinders[0].pose.unwrap().position.unwrap();
            assert_eq!((p.x, p.y), (view.p[i].x as f64, view.p[i].y as f64));
        }
        assert!(back.entities.iter().any(|e| e.id == "lidar/1"));
        assert!(back.entities.iter().any(|e| e.id == "target/0"));
        assert_eq!(s.poses.len(), 1);
        assert_eq!(s.poses[0].poses.len(), w.len());
        assert_eq!(s.tf.transforms[0].child_frame_id, "target0");
        let o = scene.obstacles(0);
        assert_eq!(
            o.entities
                .iter()
                .filter(|e| e.id.starts_with("obstacle/"))
                .count(),
            w.scene().obstacles.len()
        );
        let (name, encoding, data) = schema::<SceneUpdate>();
        assert_eq!(
            (name.as_str(), encoding.as_str()),
            ("foxglove.SceneUpdate", "protobuf")
        );
        assert!(!data.is_empty());
    }

    #[test]
    fn view_modes_parse_and_print() {
        for m in [ViewMode::None, ViewMode::Scene] {
            assert_eq!(m.to_string().parse::<ViewMode>(), Ok(m));
        }
        assert!("bogus"
            .parse::<ViewMode>()
            .unwrap_err()
            .to_string()
            .contains("none, scene"));
    }
}
