//! Embedding murmur: one run specification, run in-process and as a lock-step launch (a world
//! process and one agent process per robot over iceoryx2), through the library only. The
//! launch re-executes this very binary as its world and agents, which is why `main` starts
//! with `serve_if_node`. Both trajectory hashes are printed; they are equal, and equal to
//! `murmur run --scenario paper-grid --robots 8 --steps 100`.
//!
//! ```sh
//! cargo run --release --example embed
//! ```

use murmur::{Launcher, RunOptions, RunSpec, SwarmSpec, TransportKind};

/// paper-grid, 8 robots, 100 steps (seed 1, the default policy).
pub fn spec() -> RunSpec {
    RunSpec::new("paper-grid").robots(8).steps(100)
}

/// The in-process and the lock-step launch's trajectory hashes of [`spec`].
pub fn hashes() -> Result<(String, String), murmur::Error> {
    let spec = spec();
    let in_process = murmur::run_in_process(&spec, &RunOptions::default())?;
    let launch = Launcher::new(spec, SwarmSpec::lockstep(TransportKind::Iceoryx2)).run()?;
    Ok((in_process.trajectory_hash, launch.trajectory_hash))
}

fn main() {
    // When the launcher starts this binary as a world or an agent, serve that and exit.
    murmur::node::serve_if_node();
    match hashes() {
        Ok((run, launch)) => {
            println!("in-process  {run}");
            println!("lock-step   {launch}");
            if run != launch {
                eprintln!("embed: the launch left the in-process trajectory");
                std::process::exit(1);
            }
        }
        Err(e) => {
            eprintln!("embed: error: {}", murmur::error::one_line(&e));
            std::process::exit(2);
        }
    }
}
