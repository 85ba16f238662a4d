//! murmur-world: the pure 2D flocking simulation.
//!
//! No processes, no IPC, no policies: robots as double integrators, parry2d obstacles,
//! neighbour search on a spatial grid, exact LiDAR sectors, the GRF energies and rewards of
//! "Learning Efficient Flocking Control based on Gibbs Random Fields", the paper's metrics,
//! and TOML scenarios. Everything here is deterministic given a seed.

// The simulator keeps robots as a structure of arrays; indexing several arrays by robot id
// reads better than zipped iterators.
#![allow(clippy::needless_range_loop)]

pub mod action;
pub mod energy;
pub mod error;
pub mod faults;
pub mod grid;
pub mod hash;
pub mod lidar;
pub mod limits;
pub mod metrics;
pub mod observation;
pub mod obstacle;
pub mod params;
pub mod scenario;
pub mod sim;
pub mod target;

pub use action::{ActionDist, N_ACTIONS};
pub use error::{one_line, Invalid, OneLine, OverrideError, ReadError, ScenarioError};
pub use faults::{FaultError, FaultSpec, FaultStream, FaultySensing};
pub use glam::Vec2;
pub use lidar::N_SECTORS;
pub use metrics::Metrics;
pub use observation::{Neighbor, Observation, StateView, TargetState};
pub use params::WorldParams;
pub use scenario::{Overrides, Scenario};
pub use sim::{RobotInit, World};
