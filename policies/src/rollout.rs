//! The in-process simulator loop: one world, one policy instance per robot, stepped in
//! lock-step. At step k every robot reads its neighbours' distributions of step k-1 (uniform
//! at the first step), exactly what an agent process reads from its neighbours' services.

use crate::policy::{decide, make, policy_rng, Decision, Policy, PolicyRng};
use murmur_world::action::{self, ActionDist};
use murmur_world::{Observation, Vec2, World};
use std::time::{Duration, Instant};

pub struct Rollout {
    world: World,
    policies: Vec<Box<dyn Policy>>,
    rngs: Vec<PolicyRng>,
    /// Distributions of the previous step, by robot id.
    dists: Vec<ActionDist>,
    next: Vec<ActionDist>,
    accels: Vec<Vec2>,
    obs: Observation,
    decide_time: Duration,
    decisions: u64,
}

impl Rollout {
    /// A rollout of `world` with policy `policy` on every robot; `seed` seeds the policies'
    /// random streams (one per robot).
    pub fn new(world: World, policy: &str, seed: u64) -> Result<Self, String> {
        let n = world.len();
        let policies = (0..n)
            .map(|_| make(policy, world.params()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            policies,
            rngs: (0..n as u32).map(|i| policy_rng(seed, i)).collect(),
            dists: vec![action::uniform(); n],
            next: vec![action::uniform(); n],
            accels: vec![Vec2::ZERO; n],
            obs: Observation::default(),
            decide_time: Duration::ZERO,
            decisions: 0,
            world,
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The distributions every robot published at the last step.
    pub fn distributions(&self) -> &[ActionDist] {
        &self.dists
    }

    /// The accelerations every robot commanded at the last step (before the world's
    /// clamping and contact stops).
    pub fn accelerations(&self) -> &[Vec2] {
        &self.accels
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
        let nd: Vec<&ActionDist> = self
            .obs
            .neighbors
            .iter()
            .map(|n| &self.dists[n.id as usize])
            .collect();
        let a_max = self.world.params().physics.a_max;
        decide(
            self.policies[i].as_mut(),
            &self.obs,
            &nd,
            &mut self.rngs[i],
            a_max,
        )
    }

    /// Decide for every robot and advance the world one step.
    pub fn step(&mut self) {
        let start = Instant::now();
        for i in 0..self.world.len() {
            let d = self.decide_one(i);
            self.next[i] = d.dist;
            self.accels[i] = d.accel;
        }
        self.decide_time += start.elapsed();
        self.decisions += self.world.len() as u64;
        std::mem::swap(&mut self.dists, &mut self.next);
        self.world.step(&self.accels);
    }
}
