//! The simulator: robots, contacts, sensing, energies and metrics, stepped in lock-step.
//!
//! One [`World::step`] takes every robot's commanded acceleration for step k and produces
//! state k+1: it integrates (semi-implicit Euler with |a| and |v| clamps), moves the targets,
//! senses (neighbours, LiDAR sectors, nearest obstacle), detects contact onsets (a robot that
//! touches an obstacle stops for t_c; robot–robot contact marks both collided), evaluates the
//! GRF energies and rewards, and updates the metrics and the trajectory hash.

use crate::energy::{self, Energies};
use crate::error::{invalid, Invalid};
use crate::grid::Grid;
use crate::hash::TrajectoryHash;
use crate::lidar::{self, NearestObstacle, N_SECTORS};
use crate::metrics::{count_clusters, Metrics, MetricsAccumulator};
use crate::observation::{
    others_range, Observation, StateView, TargetState, STATUS_COLLIDED, STATUS_STOPPED,
};
use crate::obstacle::{Arena, StaticScene};
use crate::params::WorldParams;
use crate::target::Target;
use glam::Vec2;
use rayon::prelude::*;

/// A robot's initial state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotInit {
    pub p: Vec2,
    pub v: Vec2,
    pub flock: u16,
}

/// Largest robot count a world accepts (memory and message layouts are sized for it).
pub const MAX_ROBOTS: usize = 65_536;

/// Below this many robots the LiDAR pass runs on one thread (rayon's fork/join costs more
/// than it saves for small swarms).
const PARALLEL_MIN_ROBOTS: usize = 32;

pub struct World {
    params: WorldParams,
    scene: StaticScene,
    arena: Option<Arena>,
    targets: Vec<Target>,
    step: u64,
    time: f32,
    // Robot state, structure of arrays.
    p: Vec<Vec2>,
    v: Vec<Vec2>,
    a: Vec<Vec2>,
    flock: Vec<u16>,
    stop_left: Vec<u32>,
    status: Vec<u8>,
    in_obstacle_contact: Vec<bool>,
    // Sensing of the current state.
    target_now: Vec<TargetState>,
    grid: Grid,
    nbr_offsets: Vec<u32>,
    nbr_ids: Vec<u32>,
    mover_offsets: Vec<u32>,
    movers: Vec<(Vec2, Vec2)>,
    /// Ids of the movers of each robot (at `mover_offsets`), ascending.
    other_ids: Vec<u32>,
    contacts: Vec<(u32, u32)>,
    prev_contacts: Vec<(u32, u32)>,
    lidar: Vec<[f32; N_SECTORS]>,
    nearest: Vec<Option<NearestObstacle>>,
    // Rewards and bookkeeping.
    unary: Vec<f32>,
    pair_sums: Vec<(f32, usize)>,
    energies: Energies,
    metrics: MetricsAccumulator,
    hash: TrajectoryHash,
    parallel: bool,
}

impl World {
    /// Build a world; robots are given in id order. Senses the initial state.
    pub fn new(
        params: WorldParams,
        scene: StaticScene,
        arena: Option<Arena>,
        targets: Vec<Target>,
        robots: &[RobotInit],
    ) -> Result<Self, Invalid> {
        params.validate()?;
        if robots.len() > MAX_ROBOTS {
            return Err(invalid!(
                "{} robots exceed the limit of {MAX_ROBOTS}",
                robots.len()
            ));
        }
        if let Some(r) = robots.iter().find(|r| r.flock as usize >= targets.len()) {
            return Err(invalid!(
                "robot of flock {} but only {} targets",
                r.flock,
                targets.len()
            ));
        }
        let n = robots.len();
        let mut w = World {
            params,
            scene,
            arena,
            targets,
            step: 0,
            time: 0.0,
            p: robots.iter().map(|r| r.p).collect(),
            v: robots
                .iter()
                .map(|r| r.v.clamp_length_max(params.physics.v_max))
                .collect(),
            a: vec![Vec2::ZERO; n],
            flock: robots.iter().map(|r| r.flock).collect(),
            stop_left: vec![0; n],
            status: vec![0; n],
            in_obstacle_contact: vec![false; n],
            target_now: Vec::new(),
            grid: Grid::default(),
            nbr_offsets: Vec::new(),
            nbr_ids: Vec::new(),
            mover_offsets: Vec::new(),
            movers: Vec::new(),
            other_ids: Vec::new(),
            contacts: Vec::new(),
            prev_contacts: Vec::new(),
            lidar: vec![[0.0; N_SECTORS]; n],
            nearest: vec![None; n],
            unary: vec![0.0; n],
            pair_sums: vec![(0.0, 0); n],
            energies: Energies::default(),
            metrics: MetricsAccumulator::new(n),
            hash: TrajectoryHash::default(),
            parallel: n >= PARALLEL_MIN_ROBOTS,
        };
        w.sense();
        Ok(w)
    }

    /// Force the LiDAR pass onto one thread (`false`) or onto rayon's pool (`true`). The
    /// result is bit-identical either way.
    pub fn set_parallel(&mut self, parallel: bool) {
        self.parallel = parallel;
    }

    pub fn len(&self) -> usize {
        self.p.len()
    }
    pub fn is_empty(&self) -> bool {
        self.p.is_empty()
    }
    pub fn params(&self) -> &WorldParams {
        &self.params
    }
    pub fn scene(&self) -> &StaticScene {
        &self.scene
    }
    pub fn arena(&self) -> Option<&Arena> {
        self.arena.as_ref()
    }
    pub fn step_index(&self) -> u64 {
        self.step
    }
    pub fn time(&self) -> f32 {
        self.time
    }
    pub fn positions(&self) -> &[Vec2] {
        &self.p
    }
    pub fn velocities(&self) -> &[Vec2] {
        &self.v
    }
    pub fn flocks(&self) -> &[u16] {
        &self.flock
    }
    pub fn num_flocks(&self) -> usize {
        self.targets.len()
    }
    /// Target (p_c, v_c) of each flock now.
    pub fn targets(&self) -> &[TargetState] {
        &self.target_now
    }
    /// How each flock's target moves (p_c(t), v_c(t)), as drawn for this world: what a
    /// bridge that replaces the world needs to put the targets into its frames.
    pub fn target_motions(&self) -> &[Target] {
        &self.targets
    }
    pub fn lidar(&self) -> &[[f32; N_SECTORS]] {
        &self.lidar
    }
    pub fn nearest_obstacle(&self, i: usize) -> Option<&NearestObstacle> {
        self.nearest[i].as_ref()
    }
    /// Robot i is stopped after touching an obstacle.
    pub fn is_stopped(&self, i: usize) -> bool {
        self.status[i] & STATUS_STOPPED != 0
    }
    /// Mark robot i's controller as gone (the swarm runtime does this; it stays set).
    pub fn mark_failed(&mut self, i: usize) {
        self.status[i] |= crate::observation::STATUS_FAILED;
    }
    /// Robot `i`'s agent is back (restarted): clear its failed mark.
    pub fn clear_failed(&mut self, i: usize) {
        self.status[i] &= !crate::observation::STATUS_FAILED;
    }

    /// `STATUS_*` bits of every robot.
    pub fn status(&self) -> &[u8] {
        &self.status
    }
    /// The accelerations applied in the last step (after clamping; zero while stopped).
    pub fn applied_accelerations(&self) -> &[Vec2] {
        &self.a
    }
    /// Neighbour ids of robot i (same flock, within d_in), ascending.
    pub fn neighbors(&self, i: usize) -> &[u32] {
        &self.nbr_ids[self.nbr_offsets[i] as usize..self.nbr_offsets[i + 1] as usize]
    }
    /// Robots of other flocks robot i sees (within [`others_range`]), ascending.
    pub fn others(&self, i: usize) -> &[u32] {
        &self.other_ids[self.mover_offsets[i] as usize..self.mover_offsets[i + 1] as usize]
    }
    /// Robot–robot pairs `(i, j)`, `i < j`, in contact (closer than 2r) in the current state.
    pub fn robot_contacts(&self) -> &[(u32, u32)] {
        &self.contacts
    }

    /// Whether each robot touches an obstacle in the current state.
    pub fn obstacle_contacts(&self) -> &[bool] {
        &self.in_obstacle_contact
    }

    pub fn energies(&self) -> &Energies {
        &self.energies
    }
    /// The episode metrics so far (clusters: of the current neighbour graph).
    pub fn metrics(&self) -> Metrics {
        let mut m = self.metrics.finish();
        m.clusters = count_clusters(&self.nbr_offsets, &self.nbr_ids);
        m
    }
    pub fn trajectory_hash(&self) -> TrajectoryHash {
        self.hash
    }

    pub fn view(&self) -> StateView<'_> {
        StateView {
            p: &self.p,
            v: &self.v,
            flock: &self.flock,
            status: &self.status,
            lidar: &self.lidar,
            targets: &self.target_now,
        }
    }

    /// Robot i's observation of the current state.
    pub fn observe(&self, i: usize, out: &mut Observation) {
        out.build(&self.view(), i, self.neighbors(i), self.others(i));
    }

    /// Apply one acceleration per robot (id order) and advance to the next state.
    pub fn step(&mut self, accelerations: &[Vec2]) {
        assert_eq!(
            accelerations.len(),
            self.len(),
            "one acceleration per robot"
        );
        let ph = self.params.physics;
        for i in 0..self.len() {
            if self.stop_left[i] > 0 {
                self.stop_left[i] -= 1;
                self.a[i] = Vec2::ZERO;
                self.v[i] = Vec2::ZERO;
                continue;
            }
            let a = accelerations[i];
            let a = if a.is_finite() {
                a.clamp_length_max(ph.a_max)
            } else {
                Vec2::ZERO
            };
            self.a[i] = a;
            self.v[i] = (self.v[i] + a * ph.dt).clamp_length_max(ph.v_max);
            self.p[i] += self.v[i] * ph.dt;
        }
        self.step += 1;
        self.time = self.step as f32 * ph.dt;
        self.sense();
    }

    /// Everything that follows from the current positions and velocities.
    fn sense(&mut self) {
        let n = self.len();
        let ph = self.params.physics;
        let op = self.params.open;
        let r = ph.radius;
        self.target_now.clear();
        self.target_now.extend(self.targets.iter().map(|t| {
            let (p, v) = t.at(self.time);
            TargetState { p, v }
        }));

        // One grid query per robot classifies the robots around it: neighbours (same flock,
        // within d_in), movers (other flocks, within LiDAR range of their surface) and
        // contacts (closer than 2r).
        let mover_range = others_range(&self.params);
        let query = if self.targets.len() > 1 {
            op.d_in.max(mover_range)
        } else {
            op.d_in
        }
        .max(2.0 * r);
        self.grid.build(&self.p, query);
        self.nbr_offsets.clear();
        self.nbr_ids.clear();
        self.mover_offsets.clear();
        self.movers.clear();
        self.other_ids.clear();
        std::mem::swap(&mut self.contacts, &mut self.prev_contacts);
        self.contacts.clear();
        self.nbr_offsets.push(0);
        self.mover_offsets.push(0);
        let (d_in2, mover2, contact2) = (op.d_in * op.d_in, mover_range * mover_range, 4.0 * r * r);
        let mut min_d2 = f32::INFINITY;
        for i in 0..n {
            let (start, other_start) = (self.nbr_ids.len(), self.other_ids.len());
            let pi = self.p[i];
            let grid = &self.grid;
            grid.for_each_within(&self.p, pi, query, |j| {
                if j == i {
                    return;
                }
                let d2 = pi.distance_squared(self.p[j]);
                if j > i {
                    min_d2 = min_d2.min(d2);
                    if d2 < contact2 {
                        self.contacts.push((i as u32, j as u32));
                    }
                }
                if self.flock[j] == self.flock[i] {
                    if d2 <= d_in2 {
                        self.nbr_ids.push(j as u32);
                    }
                } else if d2 <= mover2 {
                    self.movers.push((self.p[j], self.v[j]));
                    self.other_ids.push(j as u32);
                }
            });
            self.nbr_ids[start..].sort_unstable();
            self.other_ids[other_start..].sort_unstable();
            self.nbr_offsets.push(self.nbr_ids.len() as u32);
            self.mover_offsets.push(self.movers.len() as u32);
        }
        if min_d2.is_finite() {
            self.metrics.pair_distance(min_d2.sqrt());
        }

        // LiDAR: the expensive, independent per-robot part.
        let scene = &self.scene;
        let (p, movers, mo) = (&self.p, &self.movers, &self.mover_offsets);
        let scan_one = |i: usize| {
            let m = &movers[mo[i] as usize..mo[i + 1] as usize];
            lidar::scan(p[i], scene, m, r, op.d_o_max)
        };
        let write =
            |(i, (l, nn)): (usize, (&mut [f32; N_SECTORS], &mut Option<NearestObstacle>))| {
                let s = scan_one(i);
                *l = s.sectors;
                *nn = s.nearest;
            };
        if self.parallel {
            self.lidar
                .par_iter_mut()
                .zip(self.nearest.par_iter_mut())
                .enumerate()
                .for_each(write);
        } else {
            self.lidar
                .iter_mut()
                .zip(self.nearest.iter_mut())
                .enumerate()
                .for_each(write);
        }

        // Contact onsets. A robot touching an obstacle (nearest point closer than its radius)
        // stops for t_c; robot–robot contact marks both collided.
        let (mut obstacle_events, mut robot_events) = (0u64, 0u64);
        for i in 0..n {
            let touching = self.nearest[i].is_some_and(|o| o.dist < r);
            if touching && !self.in_obstacle_contact[i] {
                obstacle_events += 1;
                self.metrics.collided(i);
                self.status[i] |= STATUS_COLLIDED;
                self.stop_left[i] = ph.stop_steps();
                self.v[i] = Vec2::ZERO;
            }
            self.in_obstacle_contact[i] = touching;
        }
        self.contacts.sort_unstable();
        for &(i, j) in &self.contacts {
            if self.prev_contacts.binary_search(&(i, j)).is_err() {
                robot_events += 1;
            }
            self.metrics.collided(i as usize);
            self.metrics.collided(j as usize);
            self.status[i as usize] |= STATUS_COLLIDED;
            self.status[j as usize] |= STATUS_COLLIDED;
        }
        self.metrics.collision_events(obstacle_events, robot_events);
        for i in 0..n {
            self.status[i] = (self.status[i] & !STATUS_STOPPED)
                | if self.stop_left[i] > 0 {
                    STATUS_STOPPED
                } else {
                    0
                };
        }

        // Energies and rewards of the (post-contact) state with the applied accelerations.
        let (g, p, v) = (&self.params.grf, &self.p, &self.v);
        for i in 0..n {
            let f = self.flock[i] as usize;
            self.unary[i] = energy::unary(
                p[i],
                v[i],
                self.a[i],
                (self.target_now[f].p, self.target_now[f].v),
                self.nearest[i].as_ref(),
                g,
                &op,
            )
            .total();
            let nb = &self.nbr_ids[self.nbr_offsets[i] as usize..self.nbr_offsets[i + 1] as usize];
            self.pair_sums[i] = energy::pairwise_sum(
                p[i],
                v[i],
                nb.iter().map(|&j| (p[j as usize], v[j as usize])),
                g,
                &op,
            );
        }
        energy::combine(&self.unary, &self.pair_sums, &mut self.energies);

        // Metrics (over the states after each step, not the initial one) and hash (every
        // state, the initial one included).
        for i in 0..n {
            self.hash.state(p[i], v[i]);
        }
        if self.step > 0 {
            for i in 0..n {
                let nb =
                    &self.nbr_ids[self.nbr_offsets[i] as usize..self.nbr_offsets[i + 1] as usize];
                let f = self.flock[i] as usize;
                self.metrics.robot(
                    i,
                    p[i],
                    v[i],
                    self.target_now[f].p,
                    nb.iter().map(|&j| v[j as usize]),
                );
                self.metrics.control(self.a[i]);
            }
            self.metrics.end_step();
        }
    }
}
