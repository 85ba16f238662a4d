//! The in-process simulator loop: one world, one [`Decider`] per robot, stepped in
//! lock-step. At step k every robot reads its neighbours' distributions of step k-1 (none at
//! the first step, and none of a killed robot: uniform, the [`Decider`]'s rule), exactly what
//! an agent process reads from its neighbours' services.

use crate::policy::Decision;
use crate::step::Decider;
use murmur_world::action::ActionDist;
use murmur_world::{FaultSpec, FaultySensing, Observation, Vec2, World};
use std::time::{Duration, Instant};

/// The faults of a rollout (see `murmur_world::faults`): each robot's faulty sensing, and
/// which robots are killed.
struct Faulty {
    spec: FaultSpec,
    sensing: Vec<FaultySensing>,
    killed: Vec<bool>,
}

pub struct Rollout {
    world: World,
    policy: String,
    seed: u64,
    deciders: Vec<Decider>,
    /// Distributions of the previous step, by robot id (None: the robot published none).
    dists: Vec<Option<ActionDist>>,
    next: Vec<Option<ActionDist>>,
    accels: Vec<Vec2>,
    obs: Observation,
    decide_time: Duration,
    decisions: u64,
    faults: Option<Faulty>,
}

impl Rollout {
    /// A rollout of `world` with policy `policy` on every robot; `seed` seeds the policies'
    /// random streams (one per robot).
    pub fn new(world: World, policy: &str, seed: u64) -> Result<Self, crate::Error> {
        let n = world.len();
        let deciders = (0..n as u32)
            .map(|i| Decider::new(policy, world.params(), seed, i))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            policy: policy.to_string(),
            seed,
            deciders,
            dists: vec![None; n],
            next: vec![None; n],
            accels: vec![Vec2::ZERO; n],
            obs: Observation::default(),
            decide_time: Duration::ZERO,
            decisions: 0,
            faults: None,
            world,
        })
    }

    /// The same, with the seeded faults of `spec` (nothing changes if it has none).
    pub fn with_faults(
        world: World,
        policy: &str,
        seed: u64,
        spec: &FaultSpec,
    ) -> Result<Self, crate::Error> {
        let n = world.len();
        spec.validate(n)?;
        let dt = world.params().physics.dt;
        let d_o_max = world.params().open.d_o_max;
        let mut r = Self::new(world, policy, seed)?;
        if spec.any() {
            r.faults = Some(Faulty {
                spec: spec.clone(),
                sensing: (0..n as u32)
                    .map(|i| FaultySensing::new(spec, seed, i, dt, d_o_max))
                    .collect(),
                killed: vec![false; n],
            });
        }
        Ok(r)
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The distributions every robot published at the last step (None: a killed robot's).
    pub fn distributions(&self) -> &[Option<ActionDist>] {
        &self.dists
    }

    /// The accelerations every robot commanded at the last step (before the world's
    /// clamping and contact stops).
    pub fn accelerations(&self) -> &[Vec2] {
        &self.accels
    }

    /// Decisions a safety filter replaced so far, over every robot (`<name>+shield`).
    pub fn interventions(&self) -> u64 {
        self.deciders.iter().map(Decider::interventions).sum()
    }

    /// Mean wall time of one robot's decision so far.
    pub fn mean_decide_time(&self) -> Duration {
        if self.decisions == 0 {
            Duration::ZERO
        } else {
            self.decide_time / self.decisions as u32
        }
    }

    /// One robot's decision on the current state (what an agent process computes).
    pub fn decide_one(&mut self, i: usize) -> Decision {
        self.world.observe(i, &mut self.obs);
        self.decide_on_obs(i)
    }

    fn decide_on_obs(&mut self, i: usize) -> Decision {
        let prev = &self.dists;
        self.deciders[i].decide(&self.obs, |j| prev[j as usize])
    }

    /// Decide for every robot and advance the world one step.
    pub fn step(&mut self) {
        let start = Instant::now();
        for i in 0..self.world.len() {
            if self.faults.is_some() {
                self.faulty_decision(i);
                continue;
            }
            let d = self.decide_one(i);
            self.next[i] = Some(d.dist);
            self.accels[i] = d.accel;
        }
        self.decide_time += start.elapsed();
        self.decisions += self.world.len() as u64;
        std::mem::swap(&mut self.dists, &mut self.next);
        self.world.step(&self.accels);
    }

    /// Robot i's step under faults: killed (brakes, marked failed, publishes no
    /// distribution), lost cycle (holds its last command and distribution), or a decision on
    /// a delayed, noisy observation. A killed robot that comes back is a new agent process:
    /// a fresh decider and fresh faulty sensing, as `murmur launch` restarts it.
    fn faulty_decision(&mut self, i: usize) {
        let t = self.world.time();
        let f = self.faults.as_mut().expect("faulty");
        let killed = f.spec.killed(i, t);
        if killed != f.killed[i] {
            f.killed[i] = killed;
            if killed {
                self.world.mark_failed(i);
            } else {
                self.world.clear_failed(i);
                let p = self.world.params();
                f.sensing[i] =
                    FaultySensing::new(&f.spec, self.seed, i as u32, p.physics.dt, p.open.d_o_max);
                self.deciders[i] =
                    Decider::new(&self.policy, p, self.seed, i as u32).expect("built before");
            }
        }
        if killed {
            self.accels[i] = -self.world.velocities()[i];
            self.next[i] = None;
            return;
        }
        self.world.observe(i, &mut self.obs);
        let d = match f.sensing[i].next(&self.obs) {
            Some(seen) => {
                self.obs.clone_from(seen);
                self.decide_on_obs(i)
            }
            None => self.deciders[i].hold().clone(),
        };
        self.next[i] = Some(d.dist);
        self.accels[i] = d.accel;
    }
}
