//! One in-process run: the world and one [`murmur_policies::Decider`] per robot in this
//! thread, stepped in lock-step ([`Rollout`]).

use crate::error::{Error, Result, Setting};
use crate::recording::{self, Recorder, RunMode, Transport, ViewMode};
use crate::report::RunReport;
use crate::spec::RunSpec;
use murmur_policies::Rollout;
use murmur_runtime::clock::monotonic_ns;
use murmur_runtime::msg::{Command, DistMsg, MSG_VERSION};
use murmur_runtime::world_node::header;
use murmur_runtime::Cancel;
use std::path::PathBuf;
use std::time::Instant;

/// How to carry out an in-process run.
#[derive(Default)]
pub struct RunOptions<'a> {
    /// Record every step (frame, commands, distributions) to this MCAP file.
    pub record: Option<PathBuf>,
    /// The view channels the recording gets.
    pub record_view: ViewMode,
    /// Draw this robot's LiDAR rays in the view channels (recording and live view).
    pub view_lidar: Option<usize>,
    /// Serve the live view on this address (`HOST:PORT`, see [`recording::start_live`]).
    pub live: Option<String>,
    /// Called after every control step with (steps done, steps planned).
    pub progress: Option<&'a (dyn Fn(u64, u64) + Sync)>,
    /// Ends the run early, at a step boundary (the report says `interrupted`).
    pub cancel: Cancel,
}

/// Run `spec` in-process. Errors name the scenario file and field, or the setting.
pub fn run(spec: &RunSpec, opts: &RunOptions) -> Result<RunReport> {
    let run = spec.resolve()?;
    let scenario = &run.scenario;
    let world = scenario.build(run.seed)?;
    recording::check_view_lidar(
        opts.view_lidar,
        world.len(),
        opts.record.as_ref().map(|_| opts.record_view),
        opts.live.is_some(),
    )?;
    let mut rollout = Rollout::with_faults(world, &run.policy, run.seed, &scenario.faults)
        .map_err(|e| Error::bad(Setting::Policy, e))?;
    let mut rec = match &opts.record {
        Some(p) => Some(recording::create(
            p,
            &run,
            RunMode::Run,
            Transport::InProcess,
            rollout.world(),
            scenario.steps,
            None,
            opts.record_view,
            opts.view_lidar,
        )?),
        None => None,
    };
    let hash = run.config_hash();
    tracing::info!(scenario = %scenario.name, robots = scenario.robots(), seed = run.seed, "episode");
    let start = Instant::now();
    let mut interrupted = false;
    // The live view (if any) stops with the loop, before the recording is finished.
    let mut live = recording::start_live(opts.live.as_deref(), rollout.world(), opts.view_lidar)?;
    for k in 0..scenario.steps {
        if opts.cancel.is_cancelled() {
            interrupted = true;
            break;
        }
        if rec.is_some() || live.is_some() {
            let w = rollout.world();
            let h = header(w, w.step_index(), hash, false);
            if let Some(l) = live.as_mut() {
                l.frame(&h, &w.view());
            }
            if let Some(r) = rec.as_mut() {
                r.frame(&h, &w.view());
            }
        }
        rollout.step();
        if let Some(r) = rec.as_mut() {
            record_decisions(r, &rollout)?;
        }
        if let Some(p) = opts.progress {
            p(k + 1, scenario.steps);
        }
    }
    live.take();
    if let Some(r) = rec {
        r.finish()?;
    }
    let mut report = RunReport::from_world(&run, rollout.world(), start.elapsed());
    report.decide_us_per_robot = Some(rollout.mean_decide_time().as_secs_f64() * 1e6);
    if murmur_policies::shield::inner_name(&run.policy).is_some() {
        report.shield_interventions = Some(rollout.interventions());
    }
    report.interrupted = interrupted;
    Ok(report)
}

/// The commands and distributions of the step `rollout` has just made, as agents send them
/// (no transport, so no stamps).
fn record_decisions(r: &mut Recorder, rollout: &Rollout) -> Result<()> {
    let step = rollout.world().step_index() - 1;
    let now = monotonic_ns();
    let decided = rollout.accelerations().iter().zip(rollout.distributions());
    for (i, (a, d)) in decided.enumerate() {
        // A killed robot has no agent: no command, no distribution (as a launch records).
        let Some(d) = d else { continue };
        let (robot, version) = (i as u32, MSG_VERSION);
        let accel = (*a).into();
        let cmd = Command {
            version,
            robot,
            step,
            accel,
            ..Default::default()
        };
        r.command(&cmd, now);
        let dist = DistMsg {
            version,
            robot,
            step,
            stamp_ns: 0,
            probs: *d,
        };
        r.dist(&dist, now);
    }
    r.end_step().map_err(Error::Recording)
}
