//! The world node in lock-step mode: publish frame k, wait for all N commands of step k,
//! integrate, repeat. As fast as the agents answer; deterministic; the same trajectory as the
//! in-process run with the same seed.

use crate::clock::monotonic_ns;
use crate::latency::StepLatency;
use crate::msg::{Command, FrameHeader, FrameLayout, MSG_VERSION};
use crate::record::StepSink;
use crate::transport::WorldPort;
use murmur_world::{Vec2, World};
use std::time::{Duration, Instant};

/// `Command::step` of the hello an agent sends once its ports exist.
pub const HELLO_STEP: u64 = u64::MAX;

#[derive(Clone, Copy, Debug)]
pub struct LockstepOptions {
    pub steps: u64,
    pub config_hash: u32,
    /// How long to wait for every agent's hello.
    pub startup_timeout: Duration,
    /// How long one step may wait for its commands.
    pub step_timeout: Duration,
    /// When a step's wait runs out: mark the silent robots failed, brake them and go on
    /// (true), or end the run with an error naming them (false).
    pub tolerate_failures: bool,
    /// Leave the first steps out of the latency histograms (connection set-up: agents open
    /// their neighbours' distribution readers during the first steps).
    pub warmup_steps: u64,
}

/// What a lock-step run measured.
#[derive(Debug, Default)]
pub struct LockstepReport {
    pub steps: u64,
    pub latency: StepLatency,
    /// Time from the first frame to the last integration.
    pub wall: Duration,
    /// Time until every agent had said hello.
    pub startup: Duration,
    /// Robots whose agent stopped answering, and the step it was noticed at.
    pub failed: Vec<FailedRobot>,
}

/// A robot whose agent stopped answering.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct FailedRobot {
    pub robot: u32,
    pub step: u64,
}

fn list_ids(ids: impl Iterator<Item = usize>) -> String {
    let ids: Vec<String> = ids.map(|i| i.to_string()).collect();
    if ids.len() > 20 {
        format!("{} … ({} in all)", ids[..20].join(", "), ids.len())
    } else {
        ids.join(", ")
    }
}

/// Wait until every one of `n` agents has sent its hello.
pub fn wait_for_agents(
    port: &mut dyn WorldPort,
    n: usize,
    timeout: Duration,
) -> Result<Duration, String> {
    let start = Instant::now();
    let mut seen = vec![false; n];
    let mut count = 0;
    while count < n {
        while let Some(c) = port.try_recv_command()? {
            let i = c.robot as usize;
            if c.step == HELLO_STEP && i < n && !seen[i] {
                seen[i] = true;
                count += 1;
            }
        }
        let elapsed = start.elapsed();
        if count < n {
            if elapsed >= timeout {
                return Err(format!(
                    "agents never came: no hello within {:.1} s from robot(s) {}",
                    timeout.as_secs_f64(),
                    list_ids((0..n).filter(|&i| !seen[i]))
                ));
            }
            port.wait_command((timeout - elapsed).min(Duration::from_millis(50)))?;
        }
    }
    Ok(start.elapsed())
}

/// The header of a frame of `world`'s current state.
pub fn header(world: &World, step: u64, config_hash: u32, shutdown: bool) -> FrameHeader {
    FrameHeader {
        version: MSG_VERSION,
        n_robots: world.len() as u32,
        n_flocks: world.num_flocks() as u32,
        config_hash,
        step,
        sim_time: world.time() as f64,
        stamp_ns: 0,
        shutdown: shutdown as u64,
    }
}

/// Run `opts.steps` lock-step steps of `world` with the agents behind `port`.
/// `sink` sees every step (a recording, or [`crate::record::NoRecord`]); `progress` is
/// called after every step.
pub fn run_lockstep(
    world: &mut World,
    port: &mut dyn WorldPort,
    opts: &LockstepOptions,
    sink: &mut dyn StepSink,
    progress: &mut dyn FnMut(u64),
) -> Result<LockstepReport, String> {
    let n = world.len();
    let layout = FrameLayout::new(n, world.num_flocks());
    let mut report = LockstepReport {
        startup: wait_for_agents(port, n, opts.startup_timeout)?,
        ..Default::default()
    };
    let mut got: Vec<Option<Command>> = vec![None; n];
    let mut failed = vec![false; n];
    let mut accels = vec![Vec2::ZERO; n];
    let start = Instant::now();
    let result = (|| {
        for k in 0..opts.steps {
            let step = world.step_index();
            let h = header(world, step, opts.config_hash, false);
            port.publish_frame(&h, layout.words(), &mut |words| {
                layout.write(&world.view(), words)
            })?;
            sink.frame(&h, &world.view())?;
            got.iter_mut().for_each(|g| *g = None);
            let expected = failed.iter().filter(|f| !**f).count();
            let mut count = 0;
            let deadline = Instant::now() + opts.step_timeout;
            let mut frame_stamp = 0;
            let mut last = 0;
            while count < expected {
                while let Some(c) = port.try_recv_command()? {
                    let now = monotonic_ns();
                    let i = c.robot as usize;
                    if c.step != step || i >= n || got[i].is_some() || failed[i] {
                        continue; // a hello, a stale or duplicate command, or a failed robot
                    }
                    if k >= opts.warmup_steps {
                        report
                            .latency
                            .to_agent
                            .record_span(c.frame_stamp_ns, c.recv_ns);
                        report.latency.decide.record_span(c.recv_ns, c.decided_ns);
                        report.latency.to_world.record_span(c.sent_ns, now);
                    }
                    frame_stamp = c.frame_stamp_ns;
                    last = now;
                    sink.command(&c, now);
                    got[i] = Some(c);
                    count += 1;
                }
                if count < expected {
                    let now = Instant::now();
                    if now >= deadline {
                        let missing: Vec<usize> =
                            (0..n).filter(|&i| !failed[i] && got[i].is_none()).collect();
                        if !opts.tolerate_failures {
                            return Err(format!(
                                "step {step}: no command within {:.1} s from robot(s) {}",
                                opts.step_timeout.as_secs_f64(),
                                list_ids(missing.into_iter())
                            ));
                        }
                        // The agent is gone: its robot brakes from now on, the run goes on.
                        for i in missing {
                            failed[i] = true;
                            world.mark_failed(i);
                            report.failed.push(FailedRobot {
                                robot: i as u32,
                                step,
                            });
                            tracing::warn!(
                                robot = i,
                                step,
                                "no command: robot marked failed and braked"
                            );
                        }
                        break;
                    }
                    port.wait_command(deadline - now)?;
                }
            }
            if k >= opts.warmup_steps && count > 0 {
                report.latency.step.record_span(frame_stamp, last);
            }
            sink.end_step(port)?;
            for (i, (a, c)) in accels.iter_mut().zip(&got).enumerate() {
                *a = match c {
                    Some(c) => Vec2::from(c.accel),
                    None => -world.velocities()[i], // failsafe braking, as a = -v
                };
            }
            world.step(&accels);
            report.steps = k + 1;
            progress(k + 1);
        }
        Ok(())
    })();
    report.wall = start.elapsed();
    // Tell the agents to go, whatever happened (best effort).
    let h = header(world, world.step_index(), opts.config_hash, true);
    let _ = port.publish_frame(&h, layout.words(), &mut |words| {
        layout.write(&world.view(), words)
    });
    result.map(|()| report)
}
