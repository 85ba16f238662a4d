//! `murmur describe`: what a world that is not murmur's needs to know about a run.
//!
//! A bridge that replaces `murmur world` (motion capture and real drones, or the Python
//! bridge kit in `bridge/`) must put into its frames what only murmur computes: the run's
//! `config_hash` (a fingerprint of the scenario flags the agents are started with), and, for
//! a simulated stand-in, the scenario's initial state — robots, flocks, each flock's target
//! motion, obstacles, world parameters. This prints all of it as one JSON object, together
//! with the step-0 frame exactly as `murmur world` would publish it (header and payload
//! bytes, written by the runtime's own [`FrameLayout::write`]; the stamp is 0), so a bridge
//! can check its encoder against murmur's byte for byte. `docs/protocol.md` describes every
//! field.

use crate::error::{Error, Setting};
use crate::spec::{Resolved, RunSpec};
use murmur_policies::Rollout;
use murmur_runtime::msg::{FrameLayout, MSG_VERSION};
use murmur_runtime::world_node::header;
use murmur_world::observation::{StateView, STATUS_FAILED};
use murmur_world::obstacle::Boundary;
use murmur_world::target::Target;
use murmur_world::{World, N_SECTORS};
use serde_json::{json, Value};

/// Version of `describe`'s JSON object; bump on an incompatible change.
pub const DESCRIBE_VERSION: u32 = 1;

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn target_json(t: &Target) -> Value {
    match t {
        Target::Line { start, velocity } => json!({
            "kind": "line",
            "start": [start.x, start.y],
            "velocity": [velocity.x, velocity.y],
        }),
        Target::Path {
            points,
            speed,
            closed,
            ..
        } => json!({
            "kind": "path",
            // A closed path's loop is explicit: its last point is its first.
            "points": points.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "speed": speed,
            "closed": closed,
        }),
    }
}

fn obstacle_json(b: &Boundary) -> Value {
    match b {
        Boundary::Circle { center, radius } => json!({
            "kind": "circle",
            "center": [center.x, center.y],
            "radius": radius,
        }),
        Boundary::Polygon { vertices, convex } => json!({
            "kind": "polygon",
            // Counter-clockwise, as the world's LiDAR uses them.
            "points": vertices.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "convex": convex,
        }),
    }
}

/// The JSON description of run `spec` (see the module docs): its initial state, or the
/// state after `advance` in-process control steps with its policy, with the robots of
/// `fail` marked failed.
pub fn describe(spec: &RunSpec, advance: u64, fail: &[u32]) -> Result<Value, Error> {
    let run = spec.resolve()?;
    let world = run.scenario.build(run.seed)?;
    // Fail here, naming the setting, as the agents would.
    murmur_policies::make(&run.policy, world.params())
        .map_err(|e| Error::bad(Setting::Policy, e))?;
    if advance == 0 {
        return describe_world(&run, &world, fail);
    }
    let mut r = Rollout::with_faults(world, &run.policy, run.seed, &run.scenario.faults)
        .map_err(|e| Error::bad(Setting::Policy, e))?;
    for _ in 0..advance {
        r.step();
    }
    describe_world(&run, r.world(), fail)
}

/// The JSON description of `world`'s current state in run `run`.
pub fn describe_world(run: &Resolved, world: &World, fail: &[u32]) -> Result<Value, Error> {
    let n = world.len();
    if let Some(bad) = fail.iter().find(|&&i| i as usize >= n) {
        return Err(Error::Other(format!(
            "robot {bad} does not exist (the run has {n} robots)"
        )));
    }
    let config_hash = run.config_hash();
    let mut status = world.status().to_vec();
    for &i in fail {
        status[i as usize] |= STATUS_FAILED;
    }
    let w = world.view();
    let view = StateView {
        status: &status,
        ..w
    };
    let layout = FrameLayout::new(n, world.num_flocks());
    let mut words = vec![0u32; layout.words()];
    layout.write(&view, &mut words);
    let h = header(world, world.step_index(), config_hash, false);
    let scene = world.scene();
    let v2 = |s: &[murmur_world::Vec2]| s.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>();
    Ok(json!({
        "describe_version": DESCRIBE_VERSION,
        "msg_version": MSG_VERSION,
        "scenario": run.spec.scenario,
        "seed": run.seed,
        "policy": run.policy,
        // Control steps of the run (real time: control periods).
        "steps": run.scenario.steps,
        // The run specification this describes (the library's form of the scenario flags).
        "spec": run.spec,
        "config_hash": config_hash,
        "config_hash_hex": format!("{config_hash:08x}"),
        "n_robots": n,
        "n_flocks": world.num_flocks(),
        "n_sectors": N_SECTORS,
        "params": world.params(),
        "arena": world.arena(),
        "obstacles": scene.obstacles.iter().map(|o| obstacle_json(&o.boundary)).collect::<Vec<_>>(),
        "walls": scene.walls.iter().map(|[a, b]| [[a.x, a.y], [b.x, b.y]]).collect::<Vec<_>>(),
        "targets": world.target_motions().iter().map(target_json).collect::<Vec<_>>(),
        "state": {
            "step": world.step_index(),
            "time": world.time(),
            "p": v2(world.positions()),
            "v": v2(world.velocities()),
            "flock": world.flocks(),
            "status": status,
            "lidar": world.lidar(),
            "targets": world.targets().iter().map(|t| [t.p.x, t.p.y, t.v.x, t.v.y]).collect::<Vec<_>>(),
        },
        "frame": {
            "header": {
                "version": h.version,
                "n_robots": h.n_robots,
                "n_flocks": h.n_flocks,
                "config_hash": h.config_hash,
                "step": h.step,
                "sim_time": h.sim_time,
                "stamp_ns": h.stamp_ns,
                "shutdown": h.shutdown,
            },
            "header_hex": hex(bytemuck::bytes_of(&h)),
            "words": layout.words(),
            "payload_hex": hex(bytemuck::cast_slice(&words)),
        },
    }))
}
