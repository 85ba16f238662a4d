//! Scenarios: TOML files (shipped in `scenarios/`, or any path) that describe an arena,
//! flocks with their spawn and target, obstacles (fixed and randomly drawn), parameter
//! overrides and the episode length. A seed makes every random draw reproducible.

use crate::error::{invalid, Invalid, OverrideError, ScenarioError};
use crate::faults::FaultError;
use crate::limits::{length, point, speed};
use crate::obstacle::{Arena, Obstacle, ObstacleSpec, StaticScene};
use crate::params::WorldParams;
use crate::sim::{RobotInit, World, MAX_ROBOTS};
use crate::target::{Target, TargetSpec};
use glam::Vec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f32::consts::TAU;
use std::path::Path;

/// The scenarios shipped with murmur, by name.
pub const BUILTIN: [(&str, &str); 5] = [
    ("train", include_str!("../../scenarios/train.toml")),
    (
        "paper-grid",
        include_str!("../../scenarios/paper-grid.toml"),
    ),
    ("crossing", include_str!("../../scenarios/crossing.toml")),
    ("course", include_str!("../../scenarios/course.toml")),
    ("encounter", include_str!("../../scenarios/encounter.toml")),
];

/// Upper bound on robots per flock and obstacles accepted from files and the command line.
pub const MAX_ROBOTS_PER_FLOCK: usize = 10_000;
pub const MAX_OBSTACLES: usize = 10_000;
pub const MAX_STEPS: u64 = 10_000_000;

/// How a flock's robots are placed at the start.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SpawnSpec {
    /// A jittered triangular lattice around `center` (the robots nearest the centre).
    Cluster {
        center: [f32; 2],
        spacing: f32,
        #[serde(default)]
        jitter: f32,
        #[serde(default)]
        speed_max: f32,
    },
    /// Uniformly at random in a box, at least `min_separation` apart and clear of obstacles.
    Uniform {
        min: [f32; 2],
        max: [f32; 2],
        min_separation: f32,
        #[serde(default)]
        speed_max: f32,
    },
}

/// A flock's target in a scenario file: a fixed motion, or a random straight line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum FlockTarget {
    Fixed(TargetSpec),
    Random(RandomLine),
}

/// p_c starts at `start` and moves in a random direction at a random speed ≤ `speed_max`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomLine {
    pub kind: RandomLineKind,
    pub start: [f32; 2],
    pub speed_max: f32,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RandomLineKind {
    RandomLine,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlockSpec {
    pub robots: usize,
    pub spawn: SpawnSpec,
    pub target: FlockTarget,
}

/// Randomly drawn obstacles: circles and convex polygons of a size range in a box.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomObstacles {
    pub count: usize,
    /// Draw the count itself uniformly from 0..=count (the training scenario); as many as
    /// fit of the drawn count are placed (no error where spawns leave too little room).
    #[serde(default)]
    pub random_count: bool,
    pub min: [f32; 2],
    pub max: [f32; 2],
    /// Circumradius range [lo, hi] (m).
    pub radius: [f32; 2],
    /// Fraction of obstacles that are convex polygons rather than circles.
    #[serde(default)]
    pub polygon_fraction: f32,
    /// Minimum free gap between obstacles, and between obstacles and cluster spawns (m).
    pub clearance: f32,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstaclesSpec {
    #[serde(default)]
    pub fixed: Vec<ObstacleSpec>,
    #[serde(default)]
    pub random: Option<RandomObstacles>,
}

/// Flocks that meet, drawn anew for every seed (the multi-flock training curriculum): a
/// number of flocks, each of a random size, heading and target speed, whose targets pass near
/// one meeting point (the origin) at the same instant. Head-on, crossing at any angle,
/// overtaking (a later flock copies an earlier one's heading at another speed) and a flock
/// meeting a stationary one all come out of these draws. [`Scenario::resolve`] turns it into
/// ordinary `[[flocks]]` (cluster spawns at rest, straight-line targets).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Encounter {
    /// `[lo, hi]` number of flocks.
    pub flocks: [usize; 2],
    /// `[lo, hi]` robots of each flock (each flock draws its own).
    pub robots: [usize; 2],
    /// `[lo, hi]` target speed of a moving flock (m/s).
    pub speed: [f32; 2],
    /// Probability that the first flock is stationary (its target stays at the meeting point).
    #[serde(default)]
    pub stationary: f32,
    /// Probability that a later flock takes an earlier one's heading (overtaking or being
    /// overtaken, as the speeds fall).
    #[serde(default)]
    pub overtake: f32,
    /// `[lo, hi]` time (s) at which the targets pass the meeting point.
    pub meet_after: [f32; 2],
    /// Each flock's line passes the meeting point at a lateral offset drawn from ±`offset` (m).
    #[serde(default)]
    pub offset: f32,
    /// Cluster spawn lattice spacing and jitter (m), as in `spawn = { kind = "cluster" }`.
    pub spacing: f32,
    #[serde(default)]
    pub jitter: f32,
    /// Free gap (m) kept between the spawn clusters of two flocks.
    pub gap: f32,
}

/// A whole scenario file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub steps: u64,
    #[serde(default)]
    pub arena: Option<Arena>,
    #[serde(default)]
    pub params: WorldParams,
    /// The flocks (may be empty where `encounter` draws them).
    #[serde(default)]
    pub flocks: Vec<FlockSpec>,
    /// Flocks drawn per seed instead of `flocks` (see [`Encounter`]).
    #[serde(default)]
    pub encounter: Option<Encounter>,
    #[serde(default)]
    pub obstacles: ObstaclesSpec,
    /// Seeded faults (none by default): see [`crate::faults`].
    #[serde(default)]
    pub faults: crate::faults::FaultSpec,
    #[serde(skip)]
    pub source_name: String,
}

/// Command-line overrides of a scenario.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Overrides {
    /// Robots in every flock.
    pub robots: Option<usize>,
    /// Number of random obstacles (fixes the count even where the file draws it).
    pub obstacles: Option<usize>,
    pub steps: Option<u64>,
}

/// Turn a TOML error into one line with file, line, column and the offending text.
fn toml_error(source_name: &str, text: &str, e: &toml::de::Error) -> ScenarioError {
    let message = match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let col = before.len() - before.rfind('\n').map_or(0, |k| k + 1) + 1;
            let line_text = text.lines().nth(line - 1).unwrap_or("").trim();
            // Echo at most 60 characters of the line (a line may be megabytes long).
            let line_text = match line_text.char_indices().nth(60) {
                Some((k, _)) => format!("{}…", &line_text[..k]),
                None => line_text.to_string(),
            };
            format!(
                "line {line}, column {col}: {} (at `{line_text}`)",
                e.message().trim()
            )
        }
        None => e.message().trim().to_string(),
    };
    ScenarioError::Syntax {
        source_name: source_name.to_string(),
        message: message.replace('\n', " "),
    }
}

impl Scenario {
    /// Names of the built-in scenarios.
    pub fn builtin_names() -> Vec<&'static str> {
        BUILTIN.iter().map(|(n, _)| *n).collect()
    }

    /// Parse scenario text; `source_name` is what errors call it.
    pub fn parse(source_name: &str, text: &str) -> Result<Self, ScenarioError> {
        let mut s: Scenario =
            toml::from_str(text).map_err(|e| toml_error(source_name, text, &e))?;
        s.source_name = source_name.to_string();
        s.validate()?;
        Ok(s)
    }

    /// A built-in scenario by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(&format!("scenario `{name}` (scenarios/{name}.toml)"), text);
        }
        let path = Path::new(name_or_path);
        if path.extension().is_some_and(|e| e == "toml") || path.exists() {
            let text = crate::limits::read_bounded_text(path, crate::limits::MAX_SCENARIO_BYTES)
                .map_err(|source| ScenarioError::Read {
                    source_name: name_or_path.to_string(),
                    source,
                })?;
            return Self::parse(name_or_path, &text);
        }
        Err(ScenarioError::Unknown {
            name: name_or_path.to_string(),
            builtin: Self::builtin_names().join(", "),
        })
    }

    /// Check every number and the `[faults]` table; the error names the file and the field.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        self.validate_values()
            .map_err(|source| ScenarioError::Invalid {
                source_name: self.source_name.clone(),
                source,
            })?;
        if self.encounter.is_none() {
            self.faults
                .validate(self.robots())
                .map_err(|source| ScenarioError::Faults {
                    source_name: self.source_name.clone(),
                    source,
                })?;
        }
        Ok(())
    }

    fn validate_values(&self) -> Result<(), Invalid> {
        self.params.validate().map_err(|e| format!("params.{e}"))?;
        if self.steps == 0 || self.steps > MAX_STEPS {
            return Err(invalid!(
                "steps must be in 1..={MAX_STEPS}, got {}",
                self.steps
            ));
        }
        if let Some(a) = &self.arena {
            a.validate()?;
        }
        if let Some(e) = &self.encounter {
            if !self.flocks.is_empty() {
                return Err("has both [[flocks]] and [encounter]; give one".into());
            }
            e.validate()?;
        } else if self.flocks.is_empty() {
            return Err("needs at least one [[flocks]] entry (or an [encounter])".into());
        }
        if self.flocks.len() > u16::MAX as usize {
            return Err("too many flocks".into());
        }
        for (k, f) in self.flocks.iter().enumerate() {
            let at = |field: &str| format!("flocks[{k}].{field}");
            if f.robots == 0 || f.robots > MAX_ROBOTS_PER_FLOCK {
                return Err(invalid!(
                    "{} must be in 1..={MAX_ROBOTS_PER_FLOCK}, got {}",
                    at("robots"),
                    f.robots
                ));
            }
            match &f.spawn {
                SpawnSpec::Cluster {
                    center,
                    spacing,
                    jitter,
                    speed_max,
                } => {
                    point(&at("spawn.center"), *center)?;
                    length(&at("spawn.spacing"), *spacing)?;
                    if *spacing <= 0.0 {
                        return Err(invalid!(
                            "{} must be > 0, got {spacing}",
                            at("spawn.spacing")
                        ));
                    }
                    length(&at("spawn.jitter"), *jitter)?;
                    speed(&at("spawn.speed_max"), *speed_max)?;
                }
                SpawnSpec::Uniform {
                    min,
                    max,
                    min_separation,
                    speed_max,
                } => {
                    let (a, b) = (
                        point(&at("spawn.min"), *min)?,
                        point(&at("spawn.max"), *max)?,
                    );
                    if b.x <= a.x || b.y <= a.y {
                        return Err(invalid!(
                            "{} must be below {}",
                            at("spawn.min"),
                            at("spawn.max")
                        ));
                    }
                    length(&at("spawn.min_separation"), *min_separation)?;
                    speed(&at("spawn.speed_max"), *speed_max)?;
                }
            }
            match &f.target {
                FlockTarget::Fixed(t) => {
                    Target::new(t).map_err(|e| format!("{}: {e}", at("target")))?;
                }
                FlockTarget::Random(r) => {
                    point(&at("target.start"), r.start)?;
                    speed(&at("target.speed_max"), r.speed_max)?;
                }
            }
        }
        let random = self.obstacles.random.as_ref().map_or(0, |r| r.count);
        if self.obstacles.fixed.len() + random > MAX_OBSTACLES {
            return Err(invalid!(
                "{} fixed and {random} random obstacles exceed the limit of {MAX_OBSTACLES}",
                self.obstacles.fixed.len()
            ));
        }
        for (k, o) in self.obstacles.fixed.iter().enumerate() {
            Obstacle::new(o.clone()).map_err(|e| format!("obstacles.fixed[{k}]: {e}"))?;
        }
        if let Some(r) = &self.obstacles.random {
            if r.count > MAX_OBSTACLES {
                return Err(invalid!(
                    "obstacles.random.count must be ≤ {MAX_OBSTACLES}, got {}",
                    r.count
                ));
            }
            let (a, b) = (
                point("obstacles.random.min", r.min)?,
                point("obstacles.random.max", r.max)?,
            );
            if b.x <= a.x || b.y <= a.y {
                return Err("obstacles.random.min must be below obstacles.random.max".into());
            }
            let [lo, hi] = r.radius;
            if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi >= lo) {
                return Err(invalid!(
                    "obstacles.random.radius must be [lo, hi] with 0 < lo ≤ hi, got {:?}",
                    r.radius
                ));
            }
            if !(0.0..=1.0).contains(&r.polygon_fraction) {
                return Err(invalid!(
                    "obstacles.random.polygon_fraction must be in [0, 1], got {}",
                    r.polygon_fraction
                ));
            }
            length("obstacles.random.radius", r.radius[1])?;
            length("obstacles.random.clearance", r.clearance)?;
        }
        Ok(())
    }

    /// Apply command-line overrides; errors name the flag.
    pub fn apply(&mut self, o: &Overrides) -> Result<(), OverrideError> {
        if let Some(n) = o.robots {
            if n == 0 || n > MAX_ROBOTS_PER_FLOCK {
                return Err(OverrideError::Robots {
                    got: n,
                    max: MAX_ROBOTS_PER_FLOCK,
                });
            }
            for f in &mut self.flocks {
                f.robots = n;
            }
            if let Some(e) = &mut self.encounter {
                e.robots = [n, n];
            }
        }
        if let Some(m) = o.obstacles {
            let most = MAX_OBSTACLES - self.obstacles.fixed.len();
            if m > most {
                return Err(OverrideError::Obstacles {
                    got: m,
                    most,
                    fixed: self.obstacles.fixed.len(),
                });
            }
            match &mut self.obstacles.random {
                Some(r) => {
                    r.count = m;
                    r.random_count = false;
                }
                None if m == 0 => {}
                None => {
                    return Err(OverrideError::NoRandomObstacles {
                        scenario: self.name.clone(),
                    })
                }
            }
        }
        if let Some(s) = o.steps {
            if s == 0 || s > MAX_STEPS {
                return Err(OverrideError::Steps {
                    got: s,
                    max: MAX_STEPS,
                });
            }
            self.steps = s;
        }
        let total = match &self.encounter {
            Some(e) => e.flocks[1] * e.robots[1],
            None => self.robots(),
        };
        if total > MAX_ROBOTS {
            return Err(OverrideError::TooManyRobots {
                total,
                max: MAX_ROBOTS,
            });
        }
        if self.encounter.is_none() {
            self.faults.validate(total)?;
        }
        Ok(())
    }

    /// Draw an `[encounter]`'s flocks for `seed` (a scenario without one is left as it is).
    /// Every run of the scenario resolves it before it counts robots or builds a world.
    pub fn resolve(&mut self, seed: u64) -> Result<(), FaultError> {
        let Some(e) = self.encounter.take() else {
            return Ok(());
        };
        self.flocks = e.draw(seed, self.params.physics.radius);
        self.faults.validate(self.robots())
    }

    /// Total number of robots.
    pub fn robots(&self) -> usize {
        self.flocks.iter().map(|f| f.robots).sum()
    }

    /// Draw the obstacles and robots for `seed` and build the world.
    pub fn build(&self, seed: u64) -> Result<World, ScenarioError> {
        self.build_inner(seed)
            .map_err(|source| ScenarioError::Invalid {
                source_name: self.source_name.clone(),
                source,
            })
    }

    fn build_inner(&self, seed: u64) -> Result<World, Invalid> {
        if self.encounter.is_some() {
            return Err(
                "its [encounter] is not resolved (Scenario::resolve) before building".into(),
            );
        }
        // Independent streams so that, e.g., more robots do not move the obstacles.
        let rng_for = |stream: u64| {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            r.set_stream(stream);
            r
        };
        let r = self.params.physics.radius;

        // Cluster spawns keep random obstacles away.
        let keep_clear: Vec<(Vec2, f32)> = self
            .flocks
            .iter()
            .filter_map(|f| match &f.spawn {
                SpawnSpec::Cluster {
                    center,
                    spacing,
                    jitter,
                    ..
                } => {
                    let ring = cluster_radius(f.robots, *spacing);
                    Some((Vec2::from(*center), ring + jitter + r))
                }
                SpawnSpec::Uniform { .. } => None,
            })
            .collect();

        let mut obstacles = Vec::new();
        for spec in &self.obstacles.fixed {
            obstacles.push(Obstacle::new(spec.clone())?);
        }
        if let Some(ro) = &self.obstacles.random {
            let mut rng = rng_for(1);
            let count = if ro.random_count {
                rng.random_range(0..=ro.count)
            } else {
                ro.count
            };
            let fixed = obstacles.len();
            // A fixed count that jams (the early draws leave no room for the last ones) is
            // drawn again from scratch on a fresh stream: layouts that fit on the first pass
            // are unchanged, and a dense box fails only when it jams every time.
            let mut restart = 0u64;
            loop {
                let drawn =
                    place_random_obstacles(ro, count, &mut rng, &mut obstacles, &keep_clear)?;
                // The count of `random_count` is "up to count": what fits is kept.
                if drawn == count || ro.random_count {
                    break;
                }
                // Far short of the count: the box is too small, not unlucky.
                if restart == OBSTACLE_RESTARTS || drawn * 10 < count * 9 {
                    return Err(invalid!(
                        "could not place {count} random obstacles without overlap in the box {:?}..{:?} \
                         (placed {drawn} in draw {}); lower --obstacles or widen obstacles.random",
                        ro.min,
                        ro.max,
                        restart + 1
                    ));
                }
                restart += 1;
                obstacles.truncate(fixed);
                rng = rng_for(OBSTACLE_RESTART_STREAM + restart);
            }
        }
        let scene = StaticScene::new(obstacles, self.arena.as_ref());

        let mut targets = Vec::new();
        let mut robots = Vec::new();
        for (k, f) in self.flocks.iter().enumerate() {
            let mut rng = rng_for(100 + k as u64);
            targets.push(match &f.target {
                FlockTarget::Fixed(t) => Target::new(t)?,
                FlockTarget::Random(rl) => {
                    let speed = rng.random_range(0.0..=rl.speed_max);
                    let a = rng.random_range(0.0..TAU);
                    Target::Line {
                        start: Vec2::from(rl.start),
                        velocity: speed * Vec2::new(a.cos(), a.sin()),
                    }
                }
            });
            let flock = k as u16;
            let speed = |rng: &mut ChaCha8Rng, max: f32| {
                let s = rng.random_range(0.0..=max);
                let a = rng.random_range(0.0..TAU);
                s * Vec2::new(a.cos(), a.sin())
            };
            match &f.spawn {
                SpawnSpec::Cluster {
                    center,
                    spacing,
                    jitter,
                    speed_max,
                } => {
                    for p in lattice_points(f.robots, *spacing) {
                        let j = if *jitter > 0.0 {
                            Vec2::new(
                                rng.random_range(-jitter..=*jitter),
                                rng.random_range(-jitter..=*jitter),
                            )
                        } else {
                            Vec2::ZERO
                        };
                        let v = speed(&mut rng, *speed_max);
                        robots.push(RobotInit {
                            p: Vec2::from(*center) + p + j,
                            v,
                            flock,
                        });
                    }
                }
                SpawnSpec::Uniform {
                    min,
                    max,
                    min_separation,
                    speed_max,
                } => {
                    let (lo, hi) = (Vec2::from(*min), Vec2::from(*max));
                    let mut attempts = 0usize;
                    let first = robots.len();
                    while robots.len() - first < f.robots {
                        attempts += 1;
                        if attempts > 5000 + 1000 * f.robots {
                            return Err(invalid!(
                                "could not place {} robots of flock {k} at least {min_separation} m apart \
                                 and clear of obstacles in {min:?}..{max:?}; lower --robots or --obstacles",
                                f.robots
                            ));
                        }
                        let p =
                            Vec2::new(rng.random_range(lo.x..=hi.x), rng.random_range(lo.y..=hi.y));
                        let sep2 = min_separation * min_separation;
                        if robots
                            .iter()
                            .any(|q: &RobotInit| q.p.distance_squared(p) < sep2)
                        {
                            continue;
                        }
                        if scene
                            .nearest_point(p)
                            .is_some_and(|(_, d)| d < r + 0.5 * min_separation)
                        {
                            continue;
                        }
                        let v = speed(&mut rng, *speed_max);
                        robots.push(RobotInit { p, v, flock });
                    }
                }
            }
        }
        if let Some((k, r)) = robots
            .iter()
            .enumerate()
            .find(|(_, r)| r.p.abs().max_element() > crate::limits::MAX_COORD)
        {
            return Err(invalid!(
                "robot {k} of flock {} would start at {} (beyond ±{} m); make its spawn smaller",
                r.flock,
                r.p,
                crate::limits::MAX_COORD
            ));
        }
        let world = World::new(self.params, scene, self.arena, targets, &robots)?;
        // A spawn that puts robots on each other or into an obstacle would make every one of
        // them collide at step 0: refuse it.
        if let Some(&(i, j)) = world.robot_contacts().first() {
            let (fi, fj) = (robots[i as usize].flock, robots[j as usize].flock);
            return Err(invalid!(
                "robots {i} (flock {fi}) and {j} (flock {fj}) start in contact (closer than \
                 2 × radius); move the flocks' spawns apart or give them more spacing"
            ));
        }
        if let Some(i) = world.obstacle_contacts().iter().position(|&c| c) {
            return Err(invalid!(
                "robot {i} (flock {}) starts inside or touching an obstacle, at {}; move its \
                 flock's spawn or the obstacle",
                robots[i].flock,
                robots[i].p
            ));
        }
        Ok(world)
    }
}

impl Encounter {
    fn validate(&self) -> Result<(), Invalid> {
        let range = |field: &str, [lo, hi]: [usize; 2], min: usize, max: usize| {
            if lo < min || hi < lo || hi > max {
                Err(invalid!(
                    "encounter.{field} must be [lo, hi] with {min} ≤ lo ≤ hi ≤ {max}, got [{lo}, {hi}]"
                ))
            } else {
                Ok(())
            }
        };
        range("flocks", self.flocks, 1, 64)?;
        range("robots", self.robots, 1, MAX_ROBOTS_PER_FLOCK)?;
        if self.flocks[1] * self.robots[1] > MAX_ROBOTS {
            return Err(invalid!(
                "encounter: up to {} robots in all exceed the limit of {MAX_ROBOTS}",
                self.flocks[1] * self.robots[1]
            ));
        }
        let [lo, hi] = self.speed;
        if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi >= lo && hi <= 100.0) {
            return Err(invalid!(
                "encounter.speed must be [lo, hi] with 0 ≤ lo ≤ hi ≤ 100 m/s, got {:?}",
                self.speed
            ));
        }
        let [lo, hi] = self.meet_after;
        if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi >= lo && hi <= 1e4) {
            return Err(invalid!(
                "encounter.meet_after must be [lo, hi] with 0 ≤ lo ≤ hi ≤ 10000 s, got {:?}",
                self.meet_after
            ));
        }
        for (field, p) in [("stationary", self.stationary), ("overtake", self.overtake)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(invalid!("encounter.{field} must be in [0, 1], got {p}"));
            }
        }
        for (field, v) in [
            ("offset", self.offset),
            ("jitter", self.jitter),
            ("gap", self.gap),
        ] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                return Err(invalid!("encounter.{field} must be in [0, 100] m, got {v}"));
            }
        }
        if !(self.spacing.is_finite() && self.spacing > 0.0 && self.spacing <= 100.0) {
            return Err(invalid!(
                "encounter.spacing must be in (0, 100] m, got {}",
                self.spacing
            ));
        }
        Ok(())
    }

    /// The flocks of `seed`: sizes, headings, speeds and lateral offsets drawn, each spawn
    /// cluster at rest where its target starts, `meet_after` before the meeting point; a
    /// cluster that would overlap another (or lie within `gap` of it) is moved back along
    /// its line, the faster flock first, until none does.
    fn draw(&self, seed: u64, robot_radius: f32) -> Vec<FlockSpec> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(7);
        let k = rng.random_range(self.flocks[0]..=self.flocks[1]);
        let t_meet = rng.random_range(self.meet_after[0]..=self.meet_after[1]);
        let stationary = rng.random::<f32>() < self.stationary;
        struct Drawn {
            n: usize,
            dir: Vec2,
            speed: f32,
            start: Vec2,
            reach: f32,
        }
        let mut flocks: Vec<Drawn> = Vec::with_capacity(k);
        for f in 0..k {
            let n = rng.random_range(self.robots[0]..=self.robots[1]);
            let copy = f > 0 && rng.random::<f32>() < self.overtake;
            let heading = rng.random_range(0.0..TAU);
            let dir = if copy {
                flocks[rng.random_range(0..f)].dir
            } else {
                Vec2::new(heading.cos(), heading.sin())
            };
            let speed = if stationary && f == 0 {
                0.0
            } else {
                rng.random_range(self.speed[0]..=self.speed[1])
            };
            let side = rng.random_range(-1.0..=1.0f32) * self.offset;
            let start = dir.perp() * side - dir * speed * t_meet;
            let reach = cluster_radius(n, self.spacing) + self.jitter + robot_radius;
            flocks.push(Drawn {
                n,
                dir,
                speed,
                start,
                reach,
            });
        }
        // Separate the spawn clusters: move the faster of an overlapping pair (the first on a
        // tie) back along its line, so a stationary flock stays at the meeting point while
        // the other comes later. Moving far enough back along a line parts any pair; the
        // loop is bounded all the same.
        for _ in 0..10_000 {
            let mut moved = false;
            for a in 0..k {
                for b in a + 1..k {
                    let need = flocks[a].reach + flocks[b].reach + self.gap;
                    let d = flocks[a].start.distance(flocks[b].start);
                    if d >= need {
                        continue;
                    }
                    let m = if flocks[a].speed >= flocks[b].speed {
                        a
                    } else {
                        b
                    };
                    let back = (need - d).max(0.05);
                    let dir = flocks[m].dir;
                    flocks[m].start -= dir * back;
                    moved = true;
                }
            }
            if !moved {
                break;
            }
        }
        flocks
            .iter()
            .map(|f| FlockSpec {
                robots: f.n,
                spawn: SpawnSpec::Cluster {
                    center: f.start.into(),
                    spacing: self.spacing,
                    jitter: self.jitter,
                    speed_max: 0.0,
                },
                target: FlockTarget::Fixed(TargetSpec::Line {
                    start: f.start.into(),
                    velocity: (f.dir * f.speed).into(),
                }),
            })
            .collect()
    }
}

/// How often a jammed fixed count of random obstacles (at least 90 % of it placed) is drawn
/// again ([`place_random_obstacles`]).
const OBSTACLE_RESTARTS: u64 = 16;
/// The first of the random streams of those new draws (well clear of the streams in use).
const OBSTACLE_RESTART_STREAM: u64 = 1 << 32;

/// Draw `count` random obstacles of `ro` with `rng`, each clear of those already in
/// `obstacles` (the fixed ones and the drawn ones) and of `keep_clear`, and push them onto
/// `obstacles`. Returns how many it placed: fewer than `count` when the attempts ran out (what
/// fits of them stays in `obstacles`); the error is a malformed obstacle.
fn place_random_obstacles(
    ro: &RandomObstacles,
    count: usize,
    rng: &mut ChaCha8Rng,
    obstacles: &mut Vec<Obstacle>,
    keep_clear: &[(Vec2, f32)],
) -> Result<usize, Invalid> {
    let (lo, hi) = (Vec2::from(ro.min), Vec2::from(ro.max));
    let mut placed: Vec<(Vec2, f32)> = obstacles
        .iter()
        .map(|o: &Obstacle| {
            let c = (o.aabb.min + o.aabb.max) * 0.5;
            (c, (o.aabb.max - c).length())
        })
        .collect();
    let mut attempts = 0usize;
    let mut drawn = 0usize;
    while drawn < count {
        attempts += 1;
        if attempts > 2000 + 500 * count {
            break;
        }
        let c = Vec2::new(rng.random_range(lo.x..=hi.x), rng.random_range(lo.y..=hi.y));
        let rad = rng.random_range(ro.radius[0]..=ro.radius[1]);
        let polygon = rng.random::<f32>() < ro.polygon_fraction;
        let sides = rng.random_range(3..=6usize);
        let phase = rng.random_range(0.0..TAU);
        let clear = |(q, qr): &(Vec2, f32)| c.distance(*q) >= rad + qr + ro.clearance;
        if !placed.iter().all(clear) || !keep_clear.iter().all(clear) {
            continue;
        }
        let spec = if polygon {
            ObstacleSpec::Polygon {
                points: (0..sides)
                    .map(|k| {
                        let a = phase + TAU * k as f32 / sides as f32;
                        [c.x + rad * a.cos(), c.y + rad * a.sin()]
                    })
                    .collect(),
            }
        } else {
            ObstacleSpec::Circle {
                center: c.into(),
                radius: rad,
            }
        };
        obstacles.push(Obstacle::new(spec)?);
        placed.push((c, rad));
        drawn += 1;
    }
    Ok(drawn)
}

/// The `n` points of a triangular lattice with spacing `d` nearest the origin, centred.
pub fn lattice_points(n: usize, d: f32) -> Vec<Vec2> {
    let h = d * 3f32.sqrt() / 2.0;
    let k = ((n as f32).sqrt().ceil() as i32) + 2;
    let mut pts: Vec<Vec2> = Vec::new();
    for row in -k..=k {
        for col in -k..=k {
            let x = col as f32 * d + if row.rem_euclid(2) == 1 { 0.5 * d } else { 0.0 };
            pts.push(Vec2::new(x, row as f32 * h));
        }
    }
    pts.sort_by(|a, b| {
        a.length_squared()
            .total_cmp(&b.length_squared())
            .then(a.x.total_cmp(&b.x))
            .then(a.y.total_cmp(&b.y))
    });
    pts.truncate(n);
    let c = pts.iter().copied().sum::<Vec2>() / n.max(1) as f32;
    pts.iter().map(|&p| p - c).collect()
}

/// Radius of the disk that holds `lattice_points(n, d)`.
fn cluster_radius(n: usize, d: f32) -> f32 {
    lattice_points(n, d)
        .iter()
        .map(|p| p.length())
        .fold(0.0, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::OneLine;

    #[test]
    fn every_builtin_parses_and_builds() {
        for name in Scenario::builtin_names() {
            let mut s = Scenario::load(name).unwrap();
            if name == "crossing" {
                s.apply(&Overrides {
                    robots: Some(10),
                    ..Default::default()
                })
                .unwrap();
            }
            s.resolve(1).unwrap();
            let w = s.build(1).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(w.len(), s.robots());
        }
    }

    #[test]
    fn encounters_draw_meeting_flocks_apart_at_the_start() {
        let base = Scenario::load("encounter").unwrap();
        let e = base.encounter.clone().unwrap();
        let r = base.params.physics.radius;
        let (mut stationary, mut overtaking, mut counts) = (0, 0, [0usize; 5]);
        for seed in 0..300 {
            let mut s = base.clone();
            s.resolve(seed).unwrap();
            assert!(s.encounter.is_none());
            let k = s.flocks.len();
            counts[k] += 1;
            assert!(
                (e.flocks[0]..=e.flocks[1]).contains(&k),
                "seed {seed}: {k} flocks"
            );
            let mut dirs = Vec::new();
            for f in &s.flocks {
                assert!((e.robots[0]..=e.robots[1]).contains(&f.robots));
                let FlockTarget::Fixed(TargetSpec::Line { start, velocity }) = f.target else {
                    panic!("seed {seed}: not a line target");
                };
                let (p0, v) = (Vec2::from(start), Vec2::from(velocity));
                let speed = v.length();
                if speed == 0.0 {
                    stationary += 1;
                    assert!(
                        p0.length() <= e.offset + 1e-3,
                        "seed {seed}: stationary at {p0}"
                    );
                    continue;
                }
                assert!(speed >= e.speed[0] - 1e-6 && speed <= e.speed[1] + 1e-6);
                // The line passes within `offset` of the meeting point, ahead of the start.
                let u = v / speed;
                assert!(
                    u.perp_dot(-p0).abs() <= e.offset + 1e-3,
                    "seed {seed}: line misses"
                );
                assert!(
                    u.dot(-p0) >= -1e-3,
                    "seed {seed}: starts past the meeting point"
                );
                if dirs.iter().any(|d: &Vec2| d.distance(u) < 1e-6) {
                    overtaking += 1;
                }
                dirs.push(u);
            }
            let w = s
                .build(seed)
                .unwrap_or_else(|err| panic!("seed {seed}: {err}"));
            assert_eq!(w.len(), s.robots());
            // Flocks start apart: robots of different flocks at least `gap` apart, minus the
            // jitter of both.
            let (p, fl) = (w.positions(), w.flocks());
            for i in 0..p.len() {
                for j in i + 1..p.len() {
                    if fl[i] != fl[j] {
                        let d = p[i].distance(p[j]);
                        let min = e.gap + 2.0 * r - 2.0 * e.jitter;
                        assert!(d >= min, "seed {seed}: {i} and {j} {d} m apart");
                    }
                }
            }
        }
        // Every shape of meeting comes up.
        assert!(
            counts[2] > 0 && counts[3] > 0 && counts[4] > 0,
            "{counts:?}"
        );
        assert!(
            stationary > 20 && overtaking > 20,
            "{stationary} {overtaking}"
        );
        // The same seed, the same encounter; another seed, another.
        let draw = |seed| {
            let mut s = base.clone();
            s.resolve(seed).unwrap();
            s.flocks
        };
        assert_eq!(draw(5), draw(5));
        assert_ne!(draw(5), draw(6));
    }

    #[test]
    fn encounter_errors_name_the_field() {
        let text = include_str!("../../scenarios/encounter.toml");
        let bad = |from: &str, to: &str| {
            let t = text.replace(from, to);
            assert_ne!(t, text, "{from}");
            Scenario::parse("e.toml", &t).unwrap_err().one_line()
        };
        assert!(bad("flocks = [2, 4]", "flocks = [3, 2]").contains("encounter.flocks"));
        assert!(bad("robots = [5, 60]", "robots = [0, 60]").contains("encounter.robots"));
        assert!(bad("speed = [0.05, 0.4]", "speed = [0.05, nan]").contains("encounter.speed"));
        assert!(bad("stationary = 0.2", "stationary = 1.5").contains("encounter.stationary"));
        assert!(bad("gap = 1.0", "gap = -1.0").contains("encounter.gap"));
        let both = format!(
            "{text}\n[[flocks]]\nrobots = 3\nspawn = {{ kind = \"cluster\", center = [0.0, 0.0], spacing = 1.0 }}\ntarget = {{ kind = \"line\", start = [0.0, 0.0], velocity = [0.1, 0.0] }}\n"
        );
        let e = Scenario::parse("e.toml", &both).unwrap_err().one_line();
        assert!(e.contains("both [[flocks]] and [encounter]"), "{e}");
        // `--robots` fixes every flock's size.
        let mut s = Scenario::parse("e.toml", text).unwrap();
        s.apply(&Overrides {
            robots: Some(7),
            ..Default::default()
        })
        .unwrap();
        s.resolve(3).unwrap();
        assert!(s.flocks.iter().all(|f| f.robots == 7));
        // An unresolved encounter cannot be built by mistake.
        let s = Scenario::parse("e.toml", text).unwrap();
        let err = s.build(1).err().expect("unresolved encounter builds");
        assert!(err.one_line().contains("not resolved"), "{err}");
    }

    #[test]
    fn same_seed_same_world_other_seed_other_obstacles() {
        let s = Scenario::load("paper-grid").unwrap();
        let a = s.build(5).unwrap();
        let b = s.build(5).unwrap();
        let c = s.build(6).unwrap();
        assert_eq!(a.positions(), b.positions());
        let centers = |w: &World| {
            w.scene()
                .obstacles
                .iter()
                .map(|o| o.aabb.min)
                .collect::<Vec<_>>()
        };
        assert_eq!(centers(&a), centers(&b));
        assert_ne!(centers(&a), centers(&c));
    }

    #[test]
    fn crossing_has_two_flocks_of_100_and_two_non_convex_obstacles() {
        let s = Scenario::load("crossing").unwrap();
        assert_eq!(s.flocks.len(), 2);
        assert!(s.flocks.iter().all(|f| f.robots == 100));
        let w = s.build(1).unwrap();
        assert_eq!(w.scene().obstacles.len(), 22);
        assert_eq!(
            w.scene()
                .obstacles
                .iter()
                .filter(|o| !o.is_convex())
                .count(),
            2
        );
    }

    #[test]
    fn course_is_seven_robots_on_a_closed_clockwise_rectangle_of_60_s() {
        let s = Scenario::load("course").unwrap();
        assert_eq!(s.robots(), 7);
        let w = s.build(1).unwrap();
        assert!(w.scene().obstacles.iter().any(|o| !o.is_convex()));
        let t = match &s.flocks[0].target {
            FlockTarget::Fixed(t) => Target::new(t).unwrap(),
            _ => panic!("course target must be fixed"),
        };
        let (p0, _) = t.at(0.0);
        let (p60, _) = t.at(60.0);
        assert!(p0.distance(p60) < 1e-3, "one lap in 60 s");
        // Clockwise: the signed area swept by the path is negative.
        let pts: Vec<Vec2> = (0..60).map(|k| t.at(k as f32).0).collect();
        let area: f32 = (0..pts.len())
            .map(|i| pts[i].perp_dot(pts[(i + 1) % pts.len()]))
            .sum();
        assert!(area < 0.0);
    }

    #[test]
    fn bad_input_names_the_field() {
        let e =
            Scenario::parse("x.toml", "name = \"a\"\nsteps = \"many\"\nflocks = []\n").unwrap_err();
        assert!(e.one_line().starts_with("x.toml: line 2"), "{e}");
        assert!(e.one_line().contains("steps"), "{e}");
        let text = BUILTIN[1].1;
        let nan = text.replacen("spacing = 1.0", "spacing = nan", 1);
        assert_ne!(nan, text);
        let e = Scenario::parse("y.toml", &nan).unwrap_err();
        assert!(e.one_line().contains("flocks[0].spawn.spacing"), "{e}");
        let unknown = text.replacen("steps = 500", "steps = 500\nstepz = 3", 1);
        let e = Scenario::parse("z.toml", &unknown).unwrap_err();
        assert!(
            e.one_line().contains("stepz") && !e.one_line().contains('\n'),
            "{e}"
        );
        let e = Scenario::load("no-such-scenario").unwrap_err();
        assert!(e.one_line().contains("unknown scenario"), "{e}");
    }

    #[test]
    fn overrides_are_checked() {
        let mut s = Scenario::load("paper-grid").unwrap();
        assert!(s
            .apply(&Overrides {
                robots: Some(0),
                ..Default::default()
            })
            .is_err());
        assert!(s
            .apply(&Overrides {
                robots: Some(100_000_000),
                ..Default::default()
            })
            .is_err());
        assert!(s
            .apply(&Overrides {
                steps: Some(0),
                ..Default::default()
            })
            .is_err());
        s.apply(&Overrides {
            robots: Some(12),
            obstacles: Some(7),
            steps: Some(9),
        })
        .unwrap();
        let w = s.build(3).unwrap();
        assert_eq!(w.len(), 12);
        assert_eq!(w.scene().obstacles.len(), 7);
        assert_eq!(s.steps, 9);
    }

    #[test]
    fn lattice_is_spaced() {
        let pts = lattice_points(30, 1.0);
        assert_eq!(pts.len(), 30);
        for i in 0..pts.len() {
            for j in i + 1..pts.len() {
                assert!(pts[i].distance(pts[j]) > 0.999);
            }
        }
    }
}

/// Hostile inputs: each a scenario that once panicked, hung or ran with non-finite metrics.
#[cfg(test)]
mod hostile {
    use super::*;
    use crate::error::OneLine;

    const PG: &str = include_str!("../../scenarios/paper-grid.toml");

    /// The error of `text` with `from` replaced by `to` (parse, apply and build).
    fn error_of(from: &str, to: &str) -> String {
        let t = PG.replace(from, to);
        assert_ne!(t, PG, "`{from}` not in paper-grid.toml");
        match Scenario::parse("x.toml", &t) {
            Err(e) => e.one_line(),
            Ok(s) => match s.build(1) {
                Err(e) => e.one_line(),
                Ok(_) => panic!("`{to}` was accepted"),
            },
        }
    }

    #[test]
    fn finite_but_absurd_sizes_are_refused_with_the_field() {
        let e = error_of("min = [-3.5, -5.5]", "min = [-3e38, -3e38]");
        assert!(
            e.contains("obstacles.random.min") && e.contains("10000"),
            "{e}"
        );
        let e = error_of("spacing = 1.0", "spacing = 3e38");
        assert!(e.contains("flocks[0].spawn.spacing"), "{e}");
        // Within the bounds field by field, but a lattice of 30 reaching beyond them.
        let t = PG
            .replace("spacing = 1.0", "spacing = 9000.0")
            .replace("count = 30", "count = 0");
        let e = Scenario::parse("x.toml", &t)
            .unwrap()
            .build(1)
            .err()
            .unwrap();
        assert!(e.one_line().contains("beyond ±10000 m"), "{e}");
        let e = error_of("velocity = [0.3, 0.0]", "velocity = [3e38, 0.0]");
        assert!(e.contains("target.velocity"), "{e}");
        let e = error_of("radius = [0.2, 0.5]", "radius = [0.2, 3e30]");
        assert!(e.contains("obstacles.random.radius"), "{e}");
        let course = include_str!("../../scenarios/course.toml");
        let t = course.replace("period = 60.0", "period = 1e-38");
        let e = Scenario::parse("c.toml", &t).unwrap_err().one_line();
        assert!(
            e.contains("target.period") && e.contains("[0, 100] m/s"),
            "{e}"
        );
    }

    #[test]
    fn spawns_on_each_other_or_in_an_obstacle_are_refused() {
        let e = error_of("spacing = 1.0", "spacing = 0.2");
        assert!(e.contains("start in contact"), "{e}");
        let t = format!(
            "{PG}\n[[obstacles.fixed]]\nkind = \"circle\"\ncenter = [-8.0, 0.0]\nradius = 0.5\n"
        );
        let e = Scenario::parse("x.toml", &t)
            .unwrap()
            .build(1)
            .err()
            .unwrap();
        assert!(
            e.one_line().contains("inside or touching an obstacle"),
            "{e}"
        );
        // Two flocks spawned on one spot.
        let crossing = include_str!("../../scenarios/crossing.toml");
        let t = crossing.replace("center = [9.0, 0.0]", "center = [-9.0, 0.0]");
        let e = Scenario::parse("x.toml", &t)
            .unwrap()
            .build(1)
            .err()
            .unwrap();
        assert!(e.one_line().contains("start in contact"), "{e}");
    }

    #[test]
    fn a_dense_box_that_jams_is_drawn_again_and_a_box_too_small_still_fails() {
        let mut s = Scenario::load("paper-grid").unwrap();
        s.apply(&Overrides {
            robots: Some(10),
            obstacles: Some(50),
            ..Default::default()
        })
        .unwrap();
        // Seed 2237's first draw jams at 49 of 50 (the paper suite's seeds from 2129 met it);
        // a new draw places all 50.
        for seed in [2237, 2009, 2236] {
            assert_eq!(
                s.build(seed).unwrap().scene().obstacles.len(),
                50,
                "seed {seed}"
            );
        }
        // Far short of the count (the box is too small): no new draws, the first one's error.
        s.apply(&Overrides {
            obstacles: Some(500),
            ..Default::default()
        })
        .unwrap();
        let e = s
            .build(1)
            .err()
            .expect("500 obstacles do not fit")
            .one_line();
        assert!(
            e.contains("could not place 500") && e.contains("draw 1"),
            "{e}"
        );
    }

    #[test]
    fn fixed_and_random_obstacles_count_against_one_limit() {
        let mut t = PG.to_string();
        for k in 0..MAX_OBSTACLES - 29 {
            t += &format!(
                "\n[[obstacles.fixed]]\nkind = \"circle\"\ncenter = [{k}.0, 40.0]\nradius = 0.1\n"
            );
        }
        let e = Scenario::parse("x.toml", &t).unwrap_err().one_line();
        assert!(e.contains("exceed the limit of 10000"), "{e}");
        let mut s = Scenario::parse("x.toml", &PG.replace("count = 30", "count = 0")).unwrap();
        s.obstacles.fixed = vec![
            ObstacleSpec::Circle {
                center: [0.0, 40.0],
                radius: 0.1
            };
            10
        ];
        let e = s
            .apply(&Overrides {
                obstacles: Some(MAX_OBSTACLES - 9),
                ..Default::default()
            })
            .unwrap_err();
        assert!(e.one_line().contains("0..=9990"), "{e}");
    }

    #[test]
    fn files_that_are_not_scenarios_are_refused_at_once() {
        let e = Scenario::load("/dev/zero").unwrap_err().one_line();
        assert!(e.contains("not a regular file"), "{e}");
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let fifo = dir.join("fifo.toml");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            let e = Scenario::load(fifo.to_str().unwrap())
                .unwrap_err()
                .one_line();
            assert!(e.contains("not a regular file"), "{e}");
        }
        let big = dir.join("big.toml");
        std::fs::write(
            &big,
            vec![b'#'; (crate::limits::MAX_SCENARIO_BYTES + 1) as usize],
        )
        .unwrap();
        let e = Scenario::load(big.to_str().unwrap())
            .unwrap_err()
            .one_line();
        assert!(e.contains("bytes"), "{e}");
        // A malformed line of a megabyte is echoed in 60 characters.
        let long = format!("name = {}\n", "x".repeat(1 << 20));
        let e = Scenario::parse("long.toml", &long).unwrap_err().one_line();
        assert!(
            e.len() < 400 && e.contains("line 1"),
            "{} bytes: {}",
            e.len(),
            &e[..200]
        );
    }
}
