//! murmur-policies: decision-making, and nothing else.
//!
//! [`Policy`] is implemented by every controller; [`Decider`] is one robot's decision step,
//! the one place that turns (observation, neighbours' last action distributions, rng) into
//! (new distribution, acceleration), with the one rule for a missing neighbour (uniform).
//! The in-process simulator loop, the agent processes and replay all decide through it,
//! which is what makes a lock-step multi-process run reproduce an in-process run bit for bit.

pub mod cfdc;
pub mod dmpc;
pub mod error;
pub mod experience;
pub mod hpfc;
pub mod local_model;
pub mod olfati_saber;
mod policy;
pub mod vasarhelyi;

pub use cfdc::Cfdc;
pub use dmpc::Dmpc;
pub use error::{one_line, Error, OneLine};
pub use hpfc::Hpfc;
pub use olfati_saber::OlfatiSaber;
pub use policy::{decide, policy_rng, Decision, Policy, PolicyRng, RuleBased};
mod registry;
pub use registry::{learned_actor, make, DEFAULT_POLICY, POLICY_NAMES};
pub use vasarhelyi::Vasarhelyi;
pub mod rollout;
pub mod shield;
pub mod soup;
pub use rollout::Rollout;
mod step;
pub use step::Decider;
pub mod learned;
pub mod nn;
pub mod ppo;
pub mod qmix;
#[cfg(test)]
mod scratch;
pub use learned::{ActionSelection, LearnedPolicy};
