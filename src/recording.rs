//! Recordings from the library side: the `murmur-record` crate (format, writer, reader,
//! replay's [`verify()`] and [`stats()`]), re-exported, and [`create`], which opens a recording of
//! a resolved run (`--record FILE`).

use crate::error::{Result, Setting};
use crate::spec::Resolved;
pub use murmur_record::*;
use murmur_world::World;
use std::path::Path;

/// Open a recording of `run` on `world` (before its first step).
pub fn create(
    path: &Path,
    run: &Resolved,
    mode: RunMode,
    transport: Transport,
    world: &World,
    planned_steps: u64,
    rates: Option<(f64, f64)>,
) -> Result<Recorder> {
    run.check_output(Setting::Record, path)?;
    let spec = &run.spec;
    let mut meta = Meta::new(
        env!("CARGO_PKG_VERSION"),
        mode,
        transport,
        run.config_hash(),
        world.len(),
        world.num_flocks(),
        planned_steps,
        ScenarioMeta {
            scenario: spec.scenario.clone(),
            robots: spec.robots,
            obstacles: spec.obstacles,
            seed: spec.seed,
            steps: spec.steps,
            policy: spec.policy.clone(),
            faults: spec.faults.values(),
        },
        Some(run.scenario.clone()),
    );
    if let Some((rate, control)) = rates {
        meta.rate_hz = Some(rate);
        meta.control_hz = Some(control);
    }
    Ok(Recorder::create(path, &meta)?)
}
