use murmur_world::action::{self, ActionDist};
use murmur_world::{Observation, Vec2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The random stream of one robot's policy.
pub type PolicyRng = ChaCha8Rng;

/// Robot `id`'s policy stream for a run seeded with `seed`: the same in every process.
pub fn policy_rng(seed: u64, id: u32) -> PolicyRng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d75_726d_7572_0000);
    rng.set_stream(id as u64);
    rng
}

/// What a policy decides for one robot at one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// The action distribution A_i sent to the neighbours (rule-based policies: one-hot on
    /// the action nearest their acceleration).
    pub dist: ActionDist,
    /// The commanded acceleration, |a| ≤ a_max.
    pub accel: Vec2,
}

impl Decision {
    /// The decision of a rule-based controller: its acceleration, reported to the
    /// neighbours as a one-hot distribution on the nearest of the 130 actions.
    pub fn from_accel(accel: Vec2, obs: &Observation) -> Self {
        Decision {
            dist: action::one_hot(action::nearest(accel, obs.v, obs.target_v)),
            accel,
        }
    }
}

/// A per-robot controller. Each robot owns its instance (state such as a previous plan
/// stays with the robot, exactly as it would in its own process).
pub trait Policy: Send {
    fn name(&self) -> &'static str;

    /// Decide from the local observation and the neighbours' last distributions
    /// (`neighbor_dists[k]` belongs to `obs.neighbors[k]`).
    fn act(
        &mut self,
        obs: &Observation,
        neighbor_dists: &[ActionDist],
        rng: &mut PolicyRng,
    ) -> Decision;

    /// Decisions of this robot's policy a safety filter replaced so far ([`crate::shield`]);
    /// 0 for a policy without one.
    fn interventions(&self) -> u64 {
        0
    }
}

/// A rule-based controller: an acceleration from the observation alone. Each one is a
/// [`Policy`] that ignores the neighbours' distributions and the rng and reports its
/// acceleration as a one-hot distribution ([`Decision::from_accel`]).
pub trait RuleBased: Send {
    const NAME: &'static str;
    fn accelerate(&mut self, obs: &Observation) -> Vec2;
}

impl<T: RuleBased> Policy for T {
    fn name(&self) -> &'static str {
        T::NAME
    }

    fn act(
        &mut self,
        obs: &Observation,
        _neighbor_dists: &[ActionDist],
        _rng: &mut PolicyRng,
    ) -> Decision {
        Decision::from_accel(self.accelerate(obs), obs)
    }
}

/// The decision function shared by the simulator and the agent node: runs the policy and
/// enforces the contract on its output (finite acceleration within a_max, a finite
/// distribution).
pub fn decide(
    policy: &mut dyn Policy,
    obs: &Observation,
    neighbor_dists: &[ActionDist],
    rng: &mut PolicyRng,
    a_max: f32,
) -> Decision {
    debug_assert_eq!(neighbor_dists.len(), obs.neighbors.len());
    let mut d = policy.act(obs, neighbor_dists, rng);
    d.accel = if d.accel.is_finite() {
        d.accel.clamp_length_max(a_max)
    } else {
        Vec2::ZERO
    };
    if d.dist.iter().any(|p| !p.is_finite()) {
        d.dist = action::uniform();
    }
    d
}
