//! murmur-runtime: the swarm runtime. Messages, transports, the world node, clocks and
//! latency measurement. It knows nothing of policies: agents plug their decision in through
//! the `agents` crate.

pub mod cancel;
pub mod clock;
pub mod fingerprint;
pub mod kind;
pub mod latency;
pub mod msg;
pub mod transport;

pub use cancel::Cancel;
pub use transport::{AgentPort, TransportKind, Wait, WorldPort};
pub mod floor;
pub mod realtime;
pub mod runs;
pub mod sink;
pub mod supervise;
pub mod world_node;
