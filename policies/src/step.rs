//! One robot's decision step: (observation, neighbours' distributions of the previous step,
//! the robot's rng) → (new distribution, acceleration). The in-process [`crate::Rollout`],
//! the agent node (`murmur-agents`) and replay's verify all decide through [`Decider`], so
//! they agree bit for bit.
//!
//! The one rule for a neighbour whose distribution of the previous step is not there — the
//! first step, a neighbour that was failed (its agent dead or killed), a message that did not
//! arrive — is: it counts as the **uniform** distribution. A failed robot publishes nothing,
//! so this is also what a neighbour process sees of it; it is what keeps a lock-step launch
//! with a killed agent on `murmur run`'s trajectory (repeating the dead robot's last
//! distribution would need a distribution nobody sent).
//!
//! A lost control cycle (a seeded fault) is not a decision: the robot holds its last command
//! and republishes its last distribution ([`Decider::hold`]).

use crate::policy::{decide, Decision, Policy, PolicyRng};
use crate::registry::{make, make_with, WeightsHome};
use murmur_world::action::{self, ActionDist};
use murmur_world::{Observation, Vec2, WorldParams};
use std::convert::Infallible;

/// One robot's decision-maker: its policy instance, its random stream, its last decision.
pub struct Decider {
    policy: Box<dyn Policy>,
    rng: PolicyRng,
    a_max: f32,
    last: Decision,
    /// The neighbours' distributions of one decision (reused).
    dists: Vec<ActionDist>,
}

impl Decider {
    /// Robot `id`'s decider in a run seeded with `seed`, with policy `policy` (a name or a
    /// weights path, as [`make`] takes it).
    pub fn new(
        policy: &str,
        params: &WorldParams,
        seed: u64,
        id: u32,
    ) -> Result<Self, crate::Error> {
        Ok(Self::with_policy(
            make(policy, params)?,
            crate::policy::policy_rng(seed, id),
            params.physics.a_max,
        ))
    }

    /// [`Self::new`], a learned policy's weights kept in `home` (see
    /// [`crate::registry::make_with`]); the decisions are the same bit for bit.
    pub fn with_home(
        policy: &str,
        params: &WorldParams,
        seed: u64,
        id: u32,
        home: WeightsHome,
    ) -> Result<Self, crate::Error> {
        Ok(Self::with_policy(
            make_with(policy, params, Some(home))?,
            crate::policy::policy_rng(seed, id),
            params.physics.a_max,
        ))
    }

    /// A decider around a policy instance already built.
    pub fn with_policy(policy: Box<dyn Policy>, rng: PolicyRng, a_max: f32) -> Self {
        Self {
            policy,
            rng,
            a_max,
            last: Decision {
                dist: action::uniform(),
                accel: Vec2::ZERO,
            },
            dists: Vec::new(),
        }
    }

    /// Decide on `obs`. `prev(j)` is neighbour j's distribution of the previous step, or
    /// `None` when there is none (first step, failed neighbour, lost message): uniform.
    pub fn decide(
        &mut self,
        obs: &Observation,
        mut prev: impl FnMut(u32) -> Option<ActionDist>,
    ) -> Decision {
        match self.try_decide(obs, |j| Ok::<_, Infallible>(prev(j))) {
            Ok(d) => d,
            Err(never) => match never {},
        }
    }

    /// [`Self::decide`] where looking a distribution up can fail (a transport read).
    pub fn try_decide<E>(
        &mut self,
        obs: &Observation,
        mut prev: impl FnMut(u32) -> Result<Option<ActionDist>, E>,
    ) -> Result<Decision, E> {
        self.dists.clear();
        for nb in &obs.neighbors {
            // The one rule for a missing neighbour.
            self.dists
                .push(prev(nb.id)?.unwrap_or_else(action::uniform));
        }
        let d = decide(
            self.policy.as_mut(),
            obs,
            &self.dists,
            &mut self.rng,
            self.a_max,
        );
        self.last = d.clone();
        Ok(d)
    }

    /// A lost cycle: the last decision again (zero acceleration and uniform before the
    /// first). The policy and its rng are not touched.
    pub fn hold(&self) -> &Decision {
        &self.last
    }

    pub fn policy_name(&self) -> &'static str {
        self.policy.name()
    }

    /// Decisions a safety filter replaced so far ([`Policy::interventions`]).
    pub fn interventions(&self) -> u64 {
        self.policy.interventions()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::policy_rng;
    use murmur_world::observation::Neighbor;
    use std::sync::{Arc, Mutex};

    /// Remembers the distributions it was given; accelerates by the first one's mass on
    /// action 0 (so that a decision shows what it saw).
    struct Spy(Arc<Mutex<Vec<ActionDist>>>);

    impl Policy for Spy {
        fn name(&self) -> &'static str {
            "spy"
        }
        fn act(&mut self, _: &Observation, nd: &[ActionDist], _: &mut PolicyRng) -> Decision {
            *self.0.lock().unwrap() = nd.to_vec();
            Decision {
                dist: action::one_hot(0),
                accel: Vec2::new(nd.first().map_or(0.0, |d| d[0]), 0.0),
            }
        }
    }

    #[test]
    fn a_missing_neighbour_counts_as_uniform_and_a_lost_cycle_holds_the_last_decision() {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let mut d = Decider::with_policy(Box::new(Spy(seen.clone())), policy_rng(1, 0), 1.0);
        assert_eq!(d.hold().dist, action::uniform());
        assert_eq!(d.hold().accel, Vec2::ZERO);
        let obs = Observation {
            neighbors: [3, 7]
                .map(|id| Neighbor {
                    id,
                    rel_p: Vec2::X,
                    rel_v: Vec2::ZERO,
                })
                .to_vec(),
            ..Default::default()
        };
        let known = action::one_hot(5);
        let got = d.decide(&obs, |j| (j == 3).then_some(known));
        assert_eq!(*seen.lock().unwrap(), vec![known, action::uniform()]);
        assert_eq!(*d.hold(), got);
        // A failing look-up ends the decision and keeps the last one.
        let r: Result<Decision, &str> = d.try_decide(&obs, |_| Err("gone"));
        assert_eq!(r, Err("gone"));
        assert_eq!(*d.hold(), got);
    }
}
