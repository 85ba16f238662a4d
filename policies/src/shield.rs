//! A safety filter around any policy: `<policy>+shield` (beyond the paper).
//!
//! The shield keeps a robot able to stop before it touches anything it can see. A state is
//! safe when braking at full `a_max` from the velocity an acceleration leads to keeps the
//! robot clear of
//! - every obstacle point its LiDAR reports: sector k's reading d_k bounds every obstacle
//!   point in that wedge from below, so the straight braking path of length L keeps
//!   `d_k − L·cos⁺ ≥ r + margin`, cos⁺ being the largest cosine between the path and a
//!   direction inside the wedge — sound for the whole wedge, not just its centre ray;
//! - every robot it knows the velocity of (its neighbours and the robots of other flocks
//!   within LiDAR range), assuming that robot also brakes at `a_max` from its present
//!   velocity (both robots are shielded in a shielded swarm): the closest approach of the
//!   two piecewise-linear paths stays `≥ 2r + margin`.
//!
//! The robot sees far enough for this with the default parameters: two robots at v_max
//! head-on need 1.04 m to stop (0.72 m of braking paths plus the contact distance), within
//! d_in = 1.2 m for its flock and the 2.15 m LiDAR range for the others; a world with a shorter
//! range or faster robots weakens the guarantee accordingly.
//!
//! Each step the policy decides first. If its acceleration is safe the decision is passed
//! through untouched (a shielded policy in open space is bit-identical to the policy). If
//! not, the unsafe actions are removed from its distribution and the robot takes the most
//! probable safe action (what a learned policy ranks next); when the policy put no mass on
//! any safe action (a rule-based controller's one-hot), the safe action nearest its command;
//! when no action is safe, the one that keeps clear of the obstacles and closest to clear of
//! the robots (obstacles do not move, the robots' clearance rests on what they do), else the
//! one that violates the obstacles' clearance least — braking to a stop is one of the
//! candidates. The distribution sent to the neighbours is the filtered one, so they read the
//! intent the robot acts on. The shield uses only the robot's own observation; it is as
//! decentralized as the policy, and `murmur run` equals a lock-step launch bit for bit.
//!
//! This is the shape of the safety layers that run under learned controllers on real robots
//! (shielding, Alshiekh et al. 2018; braking-distance safety filters / discrete control
//! barrier functions); it does not make the policy itself better, it makes its failures
//! stops instead of contacts, and the runs report both.

use crate::policy::{Decision, Policy, PolicyRng};
use murmur_world::action::{self, ActionDist, N_ACTIONS};
use murmur_world::lidar::N_SECTORS;
use murmur_world::observation::Neighbor;
use murmur_world::{Observation, Vec2, WorldParams};

/// The suffix that wraps a policy name in the shield (`ppo-aa+shield`).
pub const SHIELD_SUFFIX: &str = "+shield";

/// The policy a shielded name wraps (`ppo-aa+shield` → `ppo-aa`); `None` for a plain name.
pub fn inner_name(name: &str) -> Option<&str> {
    name.strip_suffix(SHIELD_SUFFIX)
}

/// Clearance kept beyond contact (m): covers the f32 rounding of positions and readings.
pub const SHIELD_MARGIN: f32 = 0.02;

/// The clearances (m) a safety check keeps beyond contact: to the obstacles it sees and to the
/// robots it knows the velocity of. The run-time shield keeps [`SHIELD_MARGIN`] to both;
/// training labels may ask for more, and for a different berth to each.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Clearance {
    pub obstacles: f32,
    pub robots: f32,
}

impl Clearance {
    /// The run-time shield's: [`SHIELD_MARGIN`] to everything.
    pub const SHIELD: Clearance = Clearance::uniform(SHIELD_MARGIN);

    /// The same clearance to the obstacles and the robots.
    pub const fn uniform(margin: f32) -> Self {
        Clearance {
            obstacles: margin,
            robots: margin,
        }
    }
}

/// The shield's model of the robot: the world's dynamics and contact rules.
#[derive(Clone, Copy, Debug)]
struct Model {
    dt: f32,
    a_max: f32,
    v_max: f32,
    radius: f32,
    /// LiDAR range: a reading at the cap is free space.
    d_o_max: f32,
    margin: Clearance,
    /// cos and sin of half a LiDAR sector.
    half_cos: f32,
    half_sin: f32,
}

impl Model {
    fn new(params: &WorldParams) -> Self {
        let half = std::f32::consts::PI / N_SECTORS as f32;
        Model {
            dt: params.physics.dt,
            a_max: params.physics.a_max,
            v_max: params.physics.v_max,
            radius: params.physics.radius,
            d_o_max: params.open.d_o_max,
            margin: Clearance::SHIELD,
            half_cos: half.cos(),
            half_sin: half.sin(),
        }
    }

    /// The velocity after one step of `a` from `v` (the world's semi-implicit Euler).
    fn next_velocity(&self, v: Vec2, a: Vec2) -> Vec2 {
        (v + a.clamp_length_max(self.a_max) * self.dt).clamp_length_max(self.v_max)
    }

    /// The braking acceleration: to a stop as fast as `a_max` allows.
    fn brake(&self, v: Vec2) -> Vec2 {
        (-v / self.dt).clamp_length_max(self.a_max)
    }

    /// How far a robot moving at `speed` for this step and braking at `a_max` afterwards
    /// travels in all (straight; the world's integration, step by step).
    fn path_length(&self, speed: f32) -> f32 {
        let dv = self.a_max * self.dt;
        // Steps with positive speed after this one: speed − n·dv > 0 for n = 1..=m.
        let m = ((speed / dv).ceil() as i64 - 1).max(0) as f32;
        self.dt * (speed * (1.0 + m) - dv * m * (m + 1.0) * 0.5)
    }

    /// The least slack over the LiDAR wedges when this step's velocity is `v1`.
    fn obstacle_slack(&self, lidar: &[f32; N_SECTORS], v1: Vec2) -> f32 {
        let speed = v1.length();
        let len = self.path_length(speed);
        let dir = if speed > 0.0 { v1 / speed } else { Vec2::ZERO };
        let keep = self.radius + self.margin.obstacles;
        let mut slack = f32::INFINITY;
        for (k, &d) in lidar.iter().enumerate() {
            if d >= self.d_o_max {
                continue;
            }
            // LiDAR sector k is centred on azimuth kπ/16, the discrete actions' direction k.
            let u = action::direction(k);
            // cos of the smallest angle between `dir` and a direction inside wedge k.
            let (c, s) = (dir.dot(u), dir.perp_dot(u).abs());
            let cos_in = if speed == 0.0 {
                0.0
            } else if c >= self.half_cos {
                1.0
            } else {
                c * self.half_cos + s * self.half_sin
            };
            slack = slack.min(d - keep - len * cos_in.max(0.0));
        }
        slack
    }

    /// The closest approach to a robot at `rel_p` moving at `v_j` (both braking at `a_max`
    /// after this step), less the contact distance, when this step's velocity is `v1`.
    fn robot_slack(&self, rel_p: Vec2, v_j: Vec2, v1: Vec2) -> f32 {
        let dv = self.a_max * self.dt;
        let keep = 2.0 * self.radius + self.margin.robots;
        let (mut p, mut vi, mut vj) = (rel_p, v1, v_j);
        let mut closest = p.length();
        // At most enough steps to stop the faster of the two.
        let steps = (vi.length().max(vj.length()) / dv).ceil() as usize + 1;
        for _ in 0..steps {
            let d = (vj - vi) * self.dt;
            // Closest point of the segment p → p + d to the origin.
            let t = if d.length_squared() > 0.0 {
                (-p.dot(d) / d.length_squared()).clamp(0.0, 1.0)
            } else {
                0.0
            };
            closest = closest.min((p + d * t).length());
            p += d;
            vi = shrink(vi, dv);
            vj = shrink(vj, dv);
        }
        closest - keep
    }

    /// What some action of this step could come too close to, by bounds alone: whether a
    /// wedge reads closer than the longest braking path this step can start, and the robots
    /// closer than both robots' braking paths (1 mm of rounding to spare). Sound: the robots
    /// left out have slack ≥ 0 for every action, and with no wedge near every action's
    /// obstacle slack is ≥ 0 too.
    fn near<'a>(&self, obs: &'a Observation) -> Near<'a> {
        let reach = self.reach(obs);
        let wall = self.radius + self.margin.obstacles + reach;
        Near {
            wedge: obs.lidar.iter().any(|&d| d < self.d_o_max && d < wall),
            robots: obs
                .neighbors
                .iter()
                .chain(&obs.others)
                .filter(|n| !self.out_of_reach(obs, reach, n))
                .collect(),
        }
    }

    /// The longest braking path any action of this step can start, with 1 mm of rounding to
    /// spare.
    fn reach(&self, obs: &Observation) -> f32 {
        const SPARE: f32 = 1e-3;
        let speed = (obs.v.length() + self.a_max * self.dt).min(self.v_max);
        self.path_length(speed) + SPARE
    }

    /// Whether robot `n` is further than both braking paths and the clearance: no action can
    /// make it unsafe.
    fn out_of_reach(&self, obs: &Observation, reach: f32, n: &Neighbor) -> bool {
        let other = self.path_length((obs.v + n.rel_v).length());
        n.rel_p.length() >= 2.0 * self.radius + self.margin.robots + reach + other
    }

    /// The slack of acceleration `a` for the robot observing `obs`.
    fn slack(&self, obs: &Observation, a: Vec2) -> Slack {
        self.slack_among(obs, obs.neighbors.iter().chain(&obs.others), a)
    }

    /// [`Model::slack`] with only `robots` counted.
    fn slack_among<'a>(
        &self,
        obs: &Observation,
        robots: impl Iterator<Item = &'a Neighbor>,
        a: Vec2,
    ) -> Slack {
        let v1 = self.next_velocity(obs.v, a);
        Slack {
            obstacles: self.obstacle_slack(&obs.lidar, v1),
            robots: robots.fold(f32::INFINITY, |s, n| {
                s.min(self.robot_slack(n.rel_p, obs.v + n.rel_v, v1))
            }),
        }
    }

    /// Every action's slack (`accel[k]`: action k's acceleration) with only `robots` counted.
    fn slacks(
        &self,
        obs: &Observation,
        robots: &[&Neighbor],
        accel: &[Vec2; N_ACTIONS],
    ) -> [Slack; N_ACTIONS] {
        std::array::from_fn(|k| self.slack_among(obs, robots.iter().copied(), accel[k]))
    }
}

/// What a robot's actions of this step could come too close to ([`Model::near`]).
struct Near<'a> {
    /// Some LiDAR wedge is within reach.
    wedge: bool,
    /// The robots within reach (the others cannot make any action unsafe).
    robots: Vec<&'a Neighbor>,
}

impl Near<'_> {
    /// Nothing is: every action is safe.
    fn is_clear(&self) -> bool {
        !self.wedge && self.robots.is_empty()
    }
}

/// How much clearance an acceleration keeps (m; negative: short of it).
#[derive(Clone, Copy, Debug)]
struct Slack {
    /// To the obstacles the LiDAR sees (certain: they do not move).
    obstacles: f32,
    /// To the robots, under the assumption that they brake too.
    robots: f32,
}

impl Slack {
    fn safe(self) -> bool {
        self.obstacles >= 0.0 && self.robots >= 0.0
    }

    /// When nothing is safe: obstacles first (their clearance is certain, the robots'
    /// rests on what the robots do), then the most clearance to the robots.
    fn rank(self) -> (bool, f32) {
        if self.obstacles >= 0.0 {
            (true, self.robots)
        } else {
            (false, self.obstacles)
        }
    }

    fn better(self, other: Slack) -> bool {
        let (a, b) = (self.rank(), other.rank());
        (a.0 && !b.0) || (a.0 == b.0 && a.1 > b.1)
    }
}

/// `v` shortened by `dv`, not past zero (one braking step).
fn shrink(v: Vec2, dv: f32) -> Vec2 {
    let s = v.length();
    if s <= dv {
        Vec2::ZERO
    } else {
        v * ((s - dv) / s)
    }
}

/// A set of actions (bit k: action k), 130 bits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ActionSet([u64; 3]);

impl ActionSet {
    /// Every action.
    pub const ALL: ActionSet = {
        let tail = (1u64 << (N_ACTIONS - 128)) - 1;
        ActionSet([u64::MAX, u64::MAX, tail])
    };

    pub fn insert(&mut self, k: usize) {
        self.0[k / 64] |= 1 << (k % 64);
    }

    pub fn contains(self, k: usize) -> bool {
        self.0[k / 64] >> (k % 64) & 1 == 1
    }

    pub fn is_empty(self) -> bool {
        self.0 == [0; 3]
    }

    pub fn len(self) -> usize {
        self.0.iter().map(|w| w.count_ones() as usize).sum()
    }
}

/// The shield's check on its own, for training (`shield_coef`): which actions a robot can
/// take and still stop clear of everything it sees, by `margin` beyond contact.
#[derive(Clone, Copy, Debug)]
pub struct SafetyCheck {
    model: Model,
}

/// How far (m) the robot-clearance of the least bad actions may fall short of the best one's
/// and still count among them (when no action is safe).
const LEAST_BAD_SPREAD: f32 = 0.01;

impl SafetyCheck {
    /// The shield's check with its own clearance ([`Clearance::SHIELD`]) or a wider one:
    /// training labels can ask for more room than the run-time filter needs.
    pub fn new(params: &WorldParams, margin: Clearance) -> Self {
        SafetyCheck {
            model: Model {
                margin,
                ..Model::new(params)
            },
        }
    }

    /// The safe actions of the robot observing `obs` ([`ActionSet::ALL`] when nothing is
    /// near; a stopped robot's commands take no effect, so all of them are safe). When no
    /// action is safe, the least bad ones, ranked as the shield ranks them (clear of the
    /// obstacles first, then the most clearance to the robots, within 1 cm): never empty.
    pub fn safe_actions(&self, obs: &Observation) -> ActionSet {
        let m = &self.model;
        if obs.stopped {
            return ActionSet::ALL;
        }
        // The robots out of reach cannot make an action unsafe, nor decide which is least
        // bad (their slack is ≥ 0); leaving them out spares most of the work in a dense flock.
        let near = m.near(obs);
        if near.is_clear() {
            return ActionSet::ALL;
        }
        least_bad(&m.slacks(obs, &near.robots, &actions(obs)))
    }
}

/// Every action's acceleration for the robot observing `obs`.
fn actions(obs: &Observation) -> [Vec2; N_ACTIONS] {
    std::array::from_fn(|k| action::decode(k, obs.v, obs.target_v))
}

/// The safe actions among `slack`'s, or when none is safe the least bad ones (see
/// [`SafetyCheck::safe_actions`]).
fn least_bad(slack: &[Slack; N_ACTIONS]) -> ActionSet {
    let mut set = ActionSet::default();
    for (k, s) in slack.iter().enumerate() {
        if s.safe() {
            set.insert(k);
        }
    }
    if set.is_empty() {
        let best = slack
            .iter()
            .fold(slack[0], |b, &s| if s.better(b) { s } else { b });
        let (clear, value) = best.rank();
        for (k, s) in slack.iter().enumerate() {
            let (c, v) = s.rank();
            if c == clear && v >= value - LEAST_BAD_SPREAD {
                set.insert(k);
            }
        }
    }
    set
}

/// A policy under the shield.
pub struct Shielded {
    inner: Box<dyn Policy>,
    model: Model,
    /// Decisions replaced so far.
    replaced: u64,
}

impl Shielded {
    pub fn new(inner: Box<dyn Policy>, params: &WorldParams) -> Self {
        Shielded {
            inner,
            model: Model::new(params),
            replaced: 0,
        }
    }
}

impl Policy for Shielded {
    fn name(&self) -> &'static str {
        self.inner.name()
    }

    fn act(
        &mut self,
        obs: &Observation,
        neighbor_dists: &[ActionDist],
        rng: &mut PolicyRng,
    ) -> Decision {
        let d = self.inner.act(obs, neighbor_dists, rng);
        if obs.stopped || !d.accel.is_finite() || self.model.slack(obs, d.accel).safe() {
            return d;
        }
        self.replaced += 1;
        filter(&self.model, obs, d)
    }

    fn interventions(&self) -> u64 {
        self.replaced
    }
}

/// The decision that replaces an unsafe one (see the module's documentation). The robots out
/// of reach are left out of its 130 checks: they change no action's safety nor the ranking
/// of the unsafe ones (both read the nearest robot's slack, and theirs is ≥ 0).
fn filter(m: &Model, obs: &Observation, d: Decision) -> Decision {
    filter_among(m, obs, &m.near(obs).robots, d)
}

/// [`filter`] with only `robots` counted.
fn filter_among(m: &Model, obs: &Observation, robots: &[&Neighbor], d: Decision) -> Decision {
    let accel = actions(obs);
    let slack = m.slacks(obs, robots, &accel);
    let safe = |k: usize| slack[k].safe();
    let mut dist = d.dist;
    for (k, p) in dist.iter_mut().enumerate() {
        if !safe(k) {
            *p = 0.0;
        }
    }
    let mass: f32 = dist.iter().sum();
    if mass > 0.0 && mass.is_finite() {
        dist.iter_mut().for_each(|p| *p /= mass);
        // The most probable safe action (ties to the lower index, as argmax elsewhere).
        let k = crate::learned::argmax(&dist);
        return Decision {
            dist,
            accel: accel[k],
        };
    }
    let chosen = match (0..N_ACTIONS).filter(|&k| safe(k)).min_by(|&x, &y| {
        let (dx, dy) = (
            accel[x].distance_squared(d.accel),
            accel[y].distance_squared(d.accel),
        );
        dx.total_cmp(&dy)
    }) {
        Some(k) => accel[k],
        None => {
            // Nothing is safe: the least violation, braking to a stop included.
            let stop = m.brake(obs.v);
            let best = (0..N_ACTIONS).fold(0, |b, k| if slack[k].better(slack[b]) { k } else { b });
            if m.slack_among(obs, robots.iter().copied(), stop)
                .better(slack[best])
            {
                stop
            } else {
                accel[best]
            }
        }
    };
    Decision {
        dist: action::one_hot(action::nearest(chosen, obs.v, obs.target_v)),
        accel: chosen,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::observation::Neighbor;

    /// A policy that always commands the same acceleration.
    struct Push(Vec2);
    impl crate::RuleBased for Push {
        const NAME: &'static str = "push";
        fn accelerate(&mut self, _: &Observation) -> Vec2 {
            self.0
        }
    }

    fn obs(v: Vec2) -> Observation {
        Observation {
            v,
            target_v: v,
            lidar: [WorldParams::default().open.d_o_max; N_SECTORS],
            ..Default::default()
        }
    }

    fn shielded(a: Vec2) -> Shielded {
        Shielded::new(Box::new(Push(a)), &WorldParams::default())
    }

    fn decide(p: &mut Shielded, o: &Observation) -> Decision {
        p.act(o, &[], &mut crate::policy_rng(1, 0))
    }

    #[test]
    fn path_length_is_the_worlds_braking_integration() {
        let m = Model::new(&WorldParams::default());
        for speed in [0.0f32, 0.05, 0.1, 0.35, 0.8] {
            // Step the world's integration by hand: this step at `speed`, then full braking.
            let (mut v, mut x) = (Vec2::new(speed, 0.0), speed * m.dt);
            for _ in 0..100 {
                v = m.next_velocity(v, m.brake(v));
                x += v.x * m.dt;
            }
            assert!((m.path_length(speed) - x).abs() < 1e-5, "{speed}: {x}");
        }
    }

    #[test]
    fn open_space_passes_the_decision_through() {
        let a = Vec2::new(0.5, 0.2);
        let o = obs(Vec2::new(0.8, 0.0));
        let mut raw = Push(a);
        let want = Policy::act(&mut raw, &o, &[], &mut crate::policy_rng(1, 0));
        assert_eq!(decide(&mut shielded(a), &o), want);
    }

    #[test]
    fn a_wall_ahead_turns_a_push_into_braking() {
        // Full speed towards a wall 0.4 m ahead: stopping takes 0.08 + 0.28 m > 0.4 − 0.17.
        let mut o = obs(Vec2::new(0.8, 0.0));
        for k in [31, 0, 1] {
            o.lidar[k] = 0.4;
        }
        let mut p = shielded(Vec2::new(0.5, 0.0));
        let d = decide(&mut p, &o);
        assert!(d.accel.x < -0.4, "{:?}", d.accel);
        assert_eq!(p.interventions(), 1);
        assert_eq!(d.dist.iter().filter(|&&q| q > 0.0).count(), 1);
        // Far enough away, the same push is left alone.
        for k in [31, 0, 1] {
            o.lidar[k] = 1.5;
        }
        assert_eq!(decide(&mut p, &o).accel, Vec2::new(0.5, 0.0));
        assert_eq!(p.interventions(), 1);
    }

    #[test]
    fn a_learned_distribution_keeps_its_safe_mass() {
        // A distribution that prefers pushing on (+x), second choice sideways (+y).
        struct Prefer;
        impl Policy for Prefer {
            fn name(&self) -> &'static str {
                "prefer"
            }
            fn act(&mut self, o: &Observation, _: &[ActionDist], _: &mut PolicyRng) -> Decision {
                let (push, side) = (3 * action::N_DIRECTIONS, 3 * action::N_DIRECTIONS + 8);
                let mut dist = [0.0; N_ACTIONS];
                dist[push] = 0.7;
                dist[side] = 0.3;
                Decision {
                    dist,
                    accel: action::decode(push, o.v, o.target_v),
                }
            }
        }
        // At 0.1 m/s, 0.185 m from a wall: pushing on needs 0.02 m to stop, 0.015 m are left;
        // the sideways push closes in on the wall by 0.012 m.
        let mut o = obs(Vec2::new(0.1, 0.0));
        for k in [31, 0, 1] {
            o.lidar[k] = 0.185;
        }
        let mut p = Shielded::new(Box::new(Prefer), &WorldParams::default());
        let d = decide(&mut p, &o);
        let side = 3 * action::N_DIRECTIONS + 8;
        assert_eq!(d.accel, action::decode(side, o.v, o.target_v));
        assert_eq!(d.dist[side], 1.0);
    }

    /// At rest 0.172 m from a wall on the left, a robot 0.45 m to the right closing at 1 m/s:
    /// no action keeps clear of the robot, and backing away from it means the wall.
    fn cornered() -> Observation {
        let mut o = obs(Vec2::ZERO);
        for k in [15, 16, 17] {
            o.lidar[k] = 0.172;
        }
        o.others.push(Neighbor {
            id: 1,
            rel_p: Vec2::new(0.45, 0.0),
            rel_v: Vec2::new(-1.0, 0.0),
        });
        o
    }

    #[test]
    fn cornered_between_a_wall_and_a_robot_it_keeps_off_the_wall() {
        let o = cornered();
        let m = Model::new(&WorldParams::default());
        let left = Vec2::new(-0.5, 0.0);
        let s = m.slack(&o, left);
        assert!(s.robots < 0.0 && s.obstacles < 0.0, "{s:?}");
        let d = decide(&mut shielded(left), &o);
        let s = m.slack(&o, d.accel);
        assert!(s.obstacles >= 0.0 && s.robots < 0.0, "{:?}: {s:?}", d.accel);
    }

    #[test]
    fn two_robots_head_on_are_kept_apart() {
        // Another robot 0.6 m ahead closing at 1.2 m/s: pushing on cannot stay clear of it.
        let mut o = obs(Vec2::new(0.6, 0.0));
        o.others.push(Neighbor {
            id: 1,
            rel_p: Vec2::new(0.6, 0.0),
            rel_v: Vec2::new(-1.2, 0.0),
        });
        let m = Model::new(&WorldParams::default());
        let push = m.slack(&o, Vec2::new(0.5, 0.0));
        assert!(push.robots < 0.0 && push.obstacles == f32::INFINITY);
        let d = decide(&mut shielded(Vec2::new(0.5, 0.0)), &o);
        assert!(m.slack(&o, d.accel).better(push));
        // Side by side at the same velocity nothing closes in: no intervention.
        o.others[0] = Neighbor {
            id: 1,
            rel_p: Vec2::new(0.0, 0.4),
            rel_v: Vec2::ZERO,
        };
        assert_eq!(
            decide(&mut shielded(Vec2::new(0.5, 0.0)), &o).accel,
            Vec2::new(0.5, 0.0)
        );
    }

    #[test]
    fn the_robots_clearance_is_kept_apart_from_the_obstacles() {
        // A neighbour 0.36 m to the side at the same velocity, nothing else near: steering at
        // it can break a wide robot clearance, never a wide obstacle clearance.
        let mut o = obs(Vec2::new(0.8, 0.0));
        o.neighbors.push(Neighbor {
            id: 1,
            rel_p: Vec2::new(0.0, 0.36),
            rel_v: Vec2::ZERO,
        });
        let safe = |c| SafetyCheck::new(&WorldParams::default(), c).safe_actions(&o);
        let narrow = safe(Clearance::SHIELD);
        let wide_robots = safe(Clearance {
            obstacles: SHIELD_MARGIN,
            robots: 0.1,
        });
        assert!(
            wide_robots.len() < narrow.len(),
            "{} vs {}",
            wide_robots.len(),
            narrow.len()
        );
        assert!((0..N_ACTIONS).all(|k| !wide_robots.contains(k) || narrow.contains(k)));
        let wide_obstacles = safe(Clearance {
            obstacles: 0.3,
            robots: SHIELD_MARGIN,
        });
        assert_eq!(wide_obstacles, narrow);
    }

    #[test]
    fn an_action_set_holds_all_130_actions() {
        assert_eq!(ActionSet::ALL.len(), N_ACTIONS);
        assert!((0..N_ACTIONS).all(|k| ActionSet::ALL.contains(k)));
        let mut s = ActionSet::default();
        assert!(s.is_empty());
        for k in [0, 63, 64, 127, 128, 129] {
            s.insert(k);
        }
        assert_eq!(s.len(), 6);
        assert!(s.contains(129) && s.contains(64) && !s.contains(1));
    }

    #[test]
    fn the_safe_set_leaves_out_what_the_shield_replaces() {
        let check = SafetyCheck::new(&WorldParams::default(), Clearance::SHIELD);
        assert_eq!(
            check.safe_actions(&obs(Vec2::new(0.8, 0.0))),
            ActionSet::ALL
        );
        // Full speed 0.5 m ahead of a wall: pushing on needs 0.36 m to stop, 0.33 m are left.
        let mut o = obs(Vec2::new(0.8, 0.0));
        for k in [31, 0, 1] {
            o.lidar[k] = 0.5;
        }
        let set = check.safe_actions(&o);
        let m = Model::new(&WorldParams::default());
        for k in 0..N_ACTIONS {
            let a = action::decode(k, o.v, o.target_v);
            assert_eq!(set.contains(k), m.slack(&o, a).safe(), "action {k}");
        }
        assert!(
            !set.contains(3 * action::N_DIRECTIONS),
            "full push on is unsafe"
        );
        assert!(set.contains(action::ACTION_BRAKE), "braking is safe");
        // A wider margin asks for more room: fewer actions, all of them safe at the narrow one.
        let wide = |c| SafetyCheck::new(&WorldParams::default(), c).safe_actions(&o);
        let wide_obstacles = wide(Clearance {
            obstacles: 0.1,
            robots: SHIELD_MARGIN,
        });
        assert!(
            wide_obstacles.len() < set.len(),
            "{} vs {}",
            wide_obstacles.len(),
            set.len()
        );
        assert!((0..N_ACTIONS).all(|k| !wide_obstacles.contains(k) || set.contains(k)));
        assert_eq!(wide(Clearance::uniform(0.1)), wide_obstacles);
        // Only a wall is near: the robots' clearance changes nothing.
        let wide_robots = wide(Clearance {
            obstacles: SHIELD_MARGIN,
            robots: 0.3,
        });
        assert_eq!(wide_robots, set);
    }

    #[test]
    fn with_nothing_safe_the_label_is_the_least_bad_actions() {
        let o = cornered();
        let m = Model::new(&WorldParams::default());
        let slack = |k: usize| m.slack(&o, action::decode(k, o.v, o.target_v));
        assert!((0..N_ACTIONS).all(|k| !slack(k).safe()));
        let set = SafetyCheck::new(&WorldParams::default(), Clearance::SHIELD).safe_actions(&o);
        assert!(!set.is_empty() && set.len() < N_ACTIONS);
        let best = (0..N_ACTIONS)
            .map(&slack)
            .filter(|s| s.obstacles >= 0.0)
            .map(|s| s.robots)
            .fold(f32::MIN, f32::max);
        for k in (0..N_ACTIONS).filter(|&k| set.contains(k)) {
            let s = slack(k);
            assert!(s.obstacles >= 0.0 && s.robots >= best - 0.01, "{k}: {s:?}");
        }
    }

    /// A random observation: some LiDAR wedges, up to 3 robots of other flocks near and far
    /// at any relative speed, up to 5 flockmates at a little relative speed.
    fn random_obs(rng: &mut rand_chacha::ChaCha8Rng, m: &Model) -> Observation {
        use rand::{RngExt, SeedableRng};
        let mut v = || Vec2::new(rng.random_range(-0.9..0.9), rng.random_range(-0.9..0.9));
        let mut o = obs(v().clamp_length_max(m.v_max));
        o.target_v = v();
        let mut rng2 = rand_chacha::ChaCha8Rng::seed_from_u64(rng.random());
        for d in o.lidar.iter_mut() {
            if rng2.random::<f32>() < 0.1 {
                *d = rng2.random_range(0.15..m.d_o_max);
            }
        }
        for id in 0..rng2.random_range(0..4) {
            o.others.push(Neighbor {
                id,
                rel_p: Vec2::new(rng2.random_range(-2.0..2.0), rng2.random_range(-2.0..2.0)),
                rel_v: Vec2::new(rng2.random_range(-1.5..1.5), rng2.random_range(-1.5..1.5)),
            });
        }
        for id in 0..rng2.random_range(0..6) {
            o.neighbors.push(Neighbor {
                id: 10 + id,
                rel_p: Vec2::new(rng2.random_range(-1.2..1.2), rng2.random_range(-1.2..1.2)),
                rel_v: Vec2::new(rng2.random_range(-0.3..0.3), rng2.random_range(-0.3..0.3)),
            });
        }
        o
    }

    fn all_robots(o: &Observation) -> Vec<&Neighbor> {
        o.neighbors.iter().chain(&o.others).collect()
    }

    #[test]
    fn what_is_not_near_cannot_make_an_action_unsafe_and_the_label_is_the_whole_check() {
        use rand::SeedableRng;
        let params = WorldParams::default();
        let m = Model::new(&params);
        let check = SafetyCheck::new(&params, Clearance::SHIELD);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut near, mut left_out) = (0, 0);
        for _ in 0..4000 {
            let o = random_obs(&mut rng, &m);
            let all = m.slacks(&o, &all_robots(&o), &actions(&o));
            let n = m.near(&o);
            left_out += all_robots(&o).len() - n.robots.len();
            // The robots left out have slack ≥ 0 for every action; with no wedge near, so
            // has every action's obstacle slack.
            let far: Vec<&Neighbor> = all_robots(&o)
                .into_iter()
                .filter(|r| !n.robots.iter().any(|q| std::ptr::eq(*q, *r)))
                .collect();
            for (k, a) in actions(&o).into_iter().enumerate() {
                assert!(
                    m.slack_among(&o, far.iter().copied(), a).robots >= 0.0,
                    "{o:?} {k}"
                );
                assert!(n.wedge || all[k].obstacles >= 0.0, "{o:?} action {k}");
            }
            // The label leaves them out and is still the whole check's.
            let brute = if o.stopped || n.is_clear() {
                ActionSet::ALL
            } else {
                least_bad(&all)
            };
            assert_eq!(check.safe_actions(&o), brute, "{o:?}");
            if !n.is_clear() {
                near += 1;
            }
        }
        // Both branches are exercised, and robots are left out.
        assert!(near > 400 && near < 3600, "{near} of 4000 near");
        assert!(left_out > 1000, "{left_out} robots left out");
    }

    #[test]
    fn the_filter_leaving_out_the_robots_out_of_reach_decides_as_the_whole_check() {
        use rand::{RngExt, SeedableRng};
        let m = Model::new(&WorldParams::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut replaced = 0;
        for _ in 0..3000 {
            let o = random_obs(&mut rng, &m);
            // A learned distribution (mass on some actions, none on others) or a one-hot.
            let mut dist = [0.0f32; N_ACTIONS];
            let k = rng.random_range(0..N_ACTIONS);
            if rng.random::<bool>() {
                for p in dist.iter_mut() {
                    if rng.random::<f32>() < 0.3 {
                        *p = rng.random::<f32>();
                    }
                }
                let mass: f32 = dist.iter().sum();
                dist.iter_mut().for_each(|p| *p /= mass.max(1e-6));
            } else {
                dist[k] = 1.0;
            }
            let d = Decision {
                dist,
                accel: action::decode(k, o.v, o.target_v),
            };
            if m.slack(&o, d.accel).safe() {
                continue; // the filter only sees unsafe decisions
            }
            replaced += 1;
            let whole = filter_among(&m, &o, &all_robots(&o), d.clone());
            let got = filter(&m, &o, d);
            assert_eq!(got.accel, whole.accel, "{o:?}");
            assert_eq!(got.dist, whole.dist, "{o:?}");
        }
        assert!(replaced > 300, "{replaced} unsafe decisions");
    }
}
