//! murmur-policies: decision-making, and nothing else.
//!
//! [`Policy`] is implemented by every controller; [`decide`] is the one function that turns
//! (observation, neighbours' last action distributions, rng) into (new distribution,
//! acceleration). The in-process simulator loop and the agent processes both call it, which
//! is what makes a lock-step multi-process run reproduce an in-process run bit for bit.

pub mod olfati_saber;
mod policy;

pub use olfati_saber::OlfatiSaber;
pub use policy::{
    decide, make, policy_rng, Decision, Policy, PolicyRng, DEFAULT_POLICY, POLICY_NAMES,
};
pub mod rollout;
pub use rollout::Rollout;
