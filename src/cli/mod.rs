//! The CLI's commands: clap flags, printing, plots and progress bars over the library.

pub mod average;
pub mod bench;
pub mod describe;
pub mod eval;
pub mod export;
pub mod logs;
pub mod render;
pub mod replay;
pub mod run;
pub mod swarm;
pub mod train;
