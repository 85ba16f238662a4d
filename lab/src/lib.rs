//! murmur as a library: learned, decentralized multi-robot flocking, run in-process or as a
//! swarm of processes over shared memory.
//!
//! - [`RunSpec`]: what to run (scenario, overrides, seed, policy), without a command line;
//!   [`RunSpec::config_hash`] fingerprints the resolved run.
//! - [`run_in_process`]: one in-process run ([`RunOptions`]: recording, progress, a
//!   [`Cancel`] token).
//! - [`Launcher`]: the same run as a world process and one agent process per robot
//!   ([`SwarmSpec`]: transport, mode, timing), with a [`RestartPolicy`] for dead agents. The
//!   launcher re-executes a binary for its children: `murmur`, or an embedder's own, which
//!   calls [`node::serve_if_node`] first thing in `main`. A [`Monitor`] watches a launch
//!   while it runs (steps, latency, failed and restarted robots: `murmur launch --top`).
//! - [`eval`]: the paper's evaluation suites, their statistics and [`eval::evaluate`] (CSV,
//!   summaries, figures), the credit-assignment [`eval::study`]; [`bench`]: the latency and
//!   real-time benchmarks; [`figure`]: the plots and [`figure::render`]'s picture of a
//!   recording; [`recording`]: recordings, replay's verify and stats; `top` (feature `top`):
//!   the terminal dashboard over a [`Monitor`]. Long work reports to a [`Progress`].
//!
//! The `murmur` package re-exports this crate as `murmur` and adds the command line.
//!
//! A lock-step launch gives the in-process run's trajectory bit for bit (the same
//! `trajectory_hash`): both decide through `murmur_policies::Decider`.

pub mod bench;
pub mod describe;
pub mod episode;
pub mod error;
pub mod eval;
pub mod figure;
pub mod launch;
pub mod monitor;
pub mod netns;
pub mod node;
pub mod progress;
pub mod recording;
pub mod report;
pub mod spec;
pub mod swarm;
#[cfg(feature = "top")]
pub mod top;

pub use episode::{run as run_in_process, RunOptions};
pub use error::{Error, Setting};
pub use launch::{AgentPlace, ChildId, Launcher, Placement, RestartPolicy};
pub use monitor::Monitor;
pub use murmur_runtime::{Cancel, TransportKind};
pub use progress::Progress;
pub use report::RunReport;
pub use spec::Mode;
pub use spec::{FaultOverrides, RunSpec};
pub use swarm::{AgentClock, SwarmSpec, WaitMode, Wake};
