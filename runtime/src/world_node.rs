//! The world node in lock-step mode: publish frame k, wait for all N commands of step k,
//! integrate, repeat. As fast as the agents answer; deterministic; the same trajectory as the
//! in-process run with the same seed.

use crate::cancel::Cancel;
use crate::clock::monotonic_ns;
use crate::latency::StepLatency;
use crate::msg::{Command, FrameHeader, FrameLayout, MSG_VERSION};
use crate::sink::StepSink;
use crate::transport::WorldPort;
use murmur_world::{Vec2, World};
use std::time::{Duration, Instant};

/// `Command::step` of the hello an agent sends once its ports exist.
pub const HELLO_STEP: u64 = u64::MAX;

/// The hello of robot `robot`'s agent. Its `recv_ns` carries the agent process's
/// incarnation (CLOCK_MONOTONIC at its first hello), so the world tells a restarted agent's
/// hello from a late one of the first agent.
pub fn hello(robot: u32) -> Command {
    static INCARNATION: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    Command {
        version: MSG_VERSION,
        robot,
        step: HELLO_STEP,
        recv_ns: *INCARNATION.get_or_init(monotonic_ns),
        ..Default::default()
    }
}

#[derive(Clone, Debug)]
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
    /// A step that has waited this long asks the transport which agents died (and again
    /// after every further such period), so a killed agent is noticed in about this time
    /// instead of `step_timeout`.
    pub probe_after: Duration,
    /// Ends the run at the next step boundary (with its report) once cancelled.
    pub cancel: Cancel,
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
    /// The run ended early on a signal (a cancelled token) (at a step boundary).
    pub interrupted: bool,
}

/// A robot whose agent stopped answering (and, if it came back, when).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct FailedRobot {
    pub robot: u32,
    /// The step whose command never came.
    pub step: u64,
    /// How it was noticed: the transport saw the agent's process gone (`dead`), or the
    /// step timeout ran out (`timeout`).
    pub detected_by: &'static str,
    /// Time from publishing that step's frame to noticing (ms).
    pub detected_ms: f64,
    /// The first step the restarted agent drove its robot again.
    pub rejoined_step: Option<u64>,
    /// Time from noticing the failure to the restarted agent's hello (ms).
    pub rejoin_ms: Option<f64>,
}

/// Which robots' agents are gone, and the record of every failure and rejoin.
struct Failures {
    failed: Vec<bool>,
    /// Index into `list` of a failed robot's open entry, and when it was noticed.
    open: Vec<Option<(usize, Instant)>>,
    /// Said hello while failed: drives again from the next step.
    rejoining: Vec<bool>,
    list: Vec<FailedRobot>,
}

impl Failures {
    fn new(n: usize) -> Self {
        Self {
            failed: vec![false; n],
            open: vec![None; n],
            rejoining: vec![false; n],
            list: Vec::new(),
        }
    }

    fn active(&self) -> usize {
        self.failed.iter().filter(|f| !**f).count()
    }

    /// Robot `i` gave no command at `step`: mark it failed (the world brakes it).
    fn fail(
        &mut self,
        world: &mut World,
        i: usize,
        step: u64,
        by: &'static str,
        published: Instant,
    ) {
        self.failed[i] = true;
        world.mark_failed(i);
        self.open[i] = Some((self.list.len(), Instant::now()));
        self.list.push(FailedRobot {
            robot: i as u32,
            step,
            detected_by: by,
            detected_ms: published.elapsed().as_secs_f64() * 1e3,
            rejoined_step: None,
            rejoin_ms: None,
        });
        tracing::warn!(
            robot = i,
            step,
            by,
            "no command: robot marked failed and braked"
        );
    }

    /// A hello from robot `i`: if it had failed, its restarted agent is back.
    fn hello(&mut self, i: usize) {
        if self.failed[i] && !self.rejoining[i] {
            self.rejoining[i] = true;
            if let Some((idx, at)) = self.open[i] {
                self.list[idx].rejoin_ms = Some(at.elapsed().as_secs_f64() * 1e3);
            }
        }
    }

    /// At the start of `step`: robots whose agents came back drive again.
    fn rejoin(&mut self, world: &mut World, step: u64) {
        for i in 0..self.failed.len() {
            if std::mem::take(&mut self.rejoining[i]) {
                self.failed[i] = false;
                world.clear_failed(i);
                if let Some((idx, _)) = self.open[i].take() {
                    self.list[idx].rejoined_step = Some(step);
                }
                tracing::info!(robot = i, step, "agent rejoined");
            }
        }
    }
}

pub(crate) fn list_ids(ids: impl Iterator<Item = usize>) -> String {
    let ids: Vec<String> = ids.map(|i| i.to_string()).collect();
    if ids.len() > 20 {
        format!("{} … ({} in all)", ids[..20].join(", "), ids.len())
    } else {
        ids.join(", ")
    }
}

/// Every agent has said hello.
#[derive(Clone, Debug, Default)]
pub struct Startup {
    pub took: Duration,
    /// Each agent's incarnation (see [`hello`]).
    pub incarnation: Vec<u64>,
}

/// Wait until every one of `n` agents has sent its hello.
pub fn wait_for_agents(
    port: &mut dyn WorldPort,
    n: usize,
    timeout: Duration,
    cancel: &Cancel,
) -> Result<Startup, crate::Error> {
    let start = Instant::now();
    let mut seen = vec![false; n];
    let mut incarnation = vec![0; n];
    let mut count = 0;
    while count < n {
        while let Some(c) = port.try_recv_command()? {
            let i = c.robot as usize;
            if c.step == HELLO_STEP && i < n && !seen[i] {
                seen[i] = true;
                incarnation[i] = c.recv_ns;
                count += 1;
            }
        }
        let elapsed = start.elapsed();
        if count < n {
            if cancel.is_cancelled() {
                return Err(crate::error::failed!(
                    "interrupted while waiting for robot(s) {}",
                    list_ids((0..n).filter(|&i| !seen[i]))
                ));
            }
            if elapsed >= timeout {
                return Err(crate::error::failed!(
                    "agents never came: no hello within {:.1} s from robot(s) {}",
                    timeout.as_secs_f64(),
                    list_ids((0..n).filter(|&i| !seen[i]))
                ));
            }
            port.wait_command(
                n - count,
                (timeout - elapsed).min(Duration::from_millis(50)),
            )?;
        }
    }
    let took = start.elapsed();
    tracing::info!(
        robots = n,
        startup_ms = took.as_secs_f64() * 1e3,
        "every agent said hello"
    );
    Ok(Startup { took, incarnation })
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
/// `sink` sees every step (a recording, or `()`); `progress` is
/// called after every step.
pub fn run_lockstep(
    world: &mut World,
    port: &mut dyn WorldPort,
    opts: &LockstepOptions,
    sink: &mut dyn StepSink,
    progress: &mut dyn FnMut(u64),
) -> Result<LockstepReport, crate::Error> {
    let n = world.len();
    let layout = FrameLayout::new(n, world.num_flocks());
    let Startup {
        took,
        mut incarnation,
    } = wait_for_agents(port, n, opts.startup_timeout, &opts.cancel)?;
    let mut report = LockstepReport {
        startup: took,
        ..Default::default()
    };
    let mut got: Vec<Option<Command>> = vec![None; n];
    let mut fl = Failures::new(n);
    let mut dead = Vec::new();
    // Agents seen dead after they had sent this step's command. The transport may report a
    // death once only (iceoryx2: the probe removes the dead node's resources, so it is not
    // listed again), so they are failed at the start of the next step instead of being
    // found by the step timeout.
    let mut died_after_command = vec![false; n];
    let mut accels = vec![Vec2::ZERO; n];
    let start = Instant::now();
    let result = (|| {
        for k in 0..opts.steps {
            if opts.cancel.is_cancelled() {
                report.interrupted = true;
                tracing::warn!(
                    step = k,
                    "interrupted: ending the run at this step boundary"
                );
                break;
            }
            let step = world.step_index();
            // Restarted agents that said hello during the last step drive their robots again.
            fl.rejoin(world, step);
            let h = header(world, step, opts.config_hash, false);
            port.publish_frame(&h, layout.words(), &mut |words| {
                layout.write(&world.view(), words)
            })?;
            let published = Instant::now();
            sink.frame(&h, &world.view())?;
            got.iter_mut().for_each(|g| *g = None);
            for (i, died) in died_after_command.iter_mut().enumerate() {
                if std::mem::take(died) && !fl.failed[i] {
                    fl.fail(world, i, step, "dead", published);
                }
            }
            let mut expected = fl.active();
            let mut count = 0;
            let deadline = published + opts.step_timeout;
            let mut next_probe = published + opts.probe_after;
            let mut frame_stamp = 0;
            let mut last = 0;
            while count < expected {
                while let Some(c) = port.try_recv_command()? {
                    let now = monotonic_ns();
                    let i = c.robot as usize;
                    if i >= n {
                        continue;
                    }
                    let restarted = c.step == HELLO_STEP && c.recv_ns != incarnation[i];
                    if restarted {
                        incarnation[i] = c.recv_ns;
                        died_after_command[i] = false;
                        // Before its first frame: a recording must see its distributions.
                        sink.restarted(port)?;
                        if !fl.failed[i] && got[i].is_none() {
                            // Restarted before anyone noticed its predecessor died: it never
                            // saw this step's frame, so no command will come for it.
                            fl.fail(world, i, step, "restart", published);
                            expected = fl.active();
                        }
                    }
                    if fl.failed[i] && (restarted || c.step != HELLO_STEP) {
                        // A failed robot's agent is alive (restarted, or only late): it
                        // drives again from the next step.
                        fl.hello(i);
                        continue;
                    }
                    if c.step != step || got[i].is_some() {
                        continue; // a hello, or a stale or duplicate command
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
                if count >= expected {
                    break;
                }
                let now = Instant::now();
                if now >= next_probe {
                    next_probe = now + opts.probe_after;
                    dead.clear();
                    port.dead_agents(&mut dead)?;
                    dead.sort_unstable();
                    dead.dedup();
                    for &i in &dead {
                        let i = i as usize;
                        if i < n && !fl.failed[i] {
                            match got[i] {
                                None => fl.fail(world, i, step, "dead", published),
                                Some(_) => died_after_command[i] = true,
                            }
                        }
                    }
                    expected = fl.active();
                    if count >= expected {
                        break;
                    }
                }
                if now >= deadline {
                    let missing: Vec<usize> = (0..n)
                        .filter(|&i| !fl.failed[i] && got[i].is_none())
                        .collect();
                    if !opts.tolerate_failures {
                        return Err(crate::error::failed!(
                            "step {step}: no command within {:.1} s from robot(s) {}",
                            opts.step_timeout.as_secs_f64(),
                            list_ids(missing.into_iter())
                        ));
                    }
                    // The agent is gone: its robot brakes from now on, the run goes on.
                    for i in missing {
                        fl.fail(world, i, step, "timeout", published);
                    }
                    break;
                }
                port.wait_command(expected - count, deadline.min(next_probe) - now)?;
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
    report.failed = fl.list;
    // Tell the agents to go, whatever happened (best effort).
    let h = header(world, world.step_index(), opts.config_hash, true);
    let _ = port.publish_frame(&h, layout.words(), &mut |words| {
        layout.write(&world.view(), words)
    });
    result.map(|()| report)
}
