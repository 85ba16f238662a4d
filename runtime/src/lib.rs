//! murmur-runtime: the swarm runtime. Messages, transports, the world node, clocks and
//! latency measurement, a run's fingerprint (`config_hash`) and kind (mode, transport). It
//! knows nothing of policies: agents plug their decision in through the `agents` crate; nor of
//! recordings: the world node tells a [`sink::StepSink`] (the `murmur-record` crate's
//! `Recorder`, or a dashboard's [`status::StatusWriter`]) every step.

pub mod cancel;
pub mod clock;
pub mod error;
pub mod fingerprint;
pub mod kind;
pub mod latency;
pub mod msg;
pub mod transport;

pub use cancel::Cancel;
pub use error::Error;
pub use transport::{AgentPort, TransportKind, Wait, WorldPort};
pub mod floor;
pub mod realtime;
pub mod runs;
pub mod sched;
pub mod shared;
pub mod sink;
pub mod status;
pub mod supervise;
pub mod world_node;
