//! The learned policy's neural networks, hand-written on `matrixmultiply`.
//!
//! - [`real`]: the scalar trait (`f32` for training/inference, `f64` for gradient checks) and
//!   the three matrix products.
//! - Layers, forward and backward side by side: [`linear`], [`relu`], [`softmax`]
//!   (log-softmax and the attention's segment softmax), [`attention`] (the action-attention
//!   block of §IV-C), [`mlp`].
//! - [`net`]: the actor (PPO-AA / PPO) and the critic (local, or centralized through the
//!   [`set`] encoder of the global state), batched over packed samples.
//! - [`mixer`]: QMIX's monotonic mixing network for any number of robots.
//! - [`infer`]: the allocation-free single-robot forward path the agents use.
//! - [`features`]: observation → network inputs (layout `murmur-v1`).
//! - [`adam`]: the optimiser; [`param`]: flat parameter storage; [`io`]: safetensors files.
//!
//! Every layer and the whole actor/critic are checked against central finite differences in
//! f64 (the `tests` modules).

pub mod adam;
pub mod attention;
pub mod features;
pub mod infer;
pub mod io;
pub mod linear;
pub mod mixer;
pub mod mlp;
pub mod net;
pub mod param;
pub mod real;
pub mod relu;
pub mod set;
pub mod softmax;
#[cfg(test)]
pub(crate) mod testutil;

pub use adam::{Adam, AdamConfig};
pub use attention::Pooling;
pub use features::{FeatureScales, N_NBR, N_OWN, OBS_LAYOUT};
pub use infer::{ActorInference, InferScratch, PackedStore};
pub use io::{
    load_actor, load_actor_bytes, load_critic, save_actor, save_critic, LoadedActor, LoadedCritic,
};
pub use mixer::{MixerCache, MixerConfig, MixerNet};
pub use net::{
    ActorCache, ActorConfig, ActorNet, Batch, CriticCache, CriticConfig, CriticNet, Variant,
};
pub use real::Real;
