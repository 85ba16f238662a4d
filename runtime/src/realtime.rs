//! Real-time mode, the hardware-in-the-loop stand-in: the world integrates and publishes at
//! the motion-capture rate (120 Hz by default) on its own clock, agents decide at 10 Hz on
//! theirs from the newest frame, and the world holds each robot's last command (zero-order
//! hold). A command older than `max_command_age` (default 3 control periods) means failsafe
//! braking (a = -v) for that robot, as a drone firmware would do when its link drops.
//! Not deterministic: the point is to measure timing as it happens.
//!
//! Start-up comes before the clock: the world waits for every agent's hello, publishes the
//! initial state (a frame of step 0) and waits for every robot's first command on it (each
//! agent's first decision, its caches warm). Only then does tick 0 start, so a punctual run
//! has no deadline miss and no braking robot at its start; both phases are reported
//! (`startup_s`, `first_commands_s`). A world that skips the ready frame (the Python bridge
//! does) still works: agents decide on whatever frame comes first.
//!
//! Nothing on the tick path allocates, writes a file or logs: an outage's log line is
//! written after the tick's work, in the slack before the next tick; a recording's chunk
//! goes to its writer thread.

use crate::clock::monotonic_ns;
use crate::latency::{Percentiles, Stage};
use crate::msg::FrameLayout;
use crate::sink::StepSink;
use crate::transport::WorldPort;
use crate::world_node::{header, wait_for_agents};
use murmur_world::{Vec2, World};
use serde::Serialize;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct RealtimeOptions {
    /// World ticks to run (integration and frame rate `rate_hz`).
    pub ticks: u64,
    pub rate_hz: f64,
    /// Commands older than this make the world brake the robot.
    pub max_command_age: Duration,
    pub config_hash: u32,
    pub startup_timeout: Duration,
    /// The world sleeps until this long before each tick and spins the rest (zero: sleeps to
    /// the tick). Less than one period.
    pub spin: Duration,
    /// Ends the run at the next tick once cancelled.
    pub cancel: crate::Cancel,
}

/// Timing of a real-time run.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RealtimeReport {
    pub ticks: u64,
    pub rate_hz: f64,
    /// Ticks that started later than one period after their schedule.
    pub deadline_misses: u64,
    /// |actual − scheduled| start of each tick (µs).
    pub tick_jitter_us: Percentiles,
    /// Work per tick: integrate, publish, drain commands (µs).
    pub tick_work_us: Percentiles,
    /// The tick's work by stage (µs).
    pub tick_stages_us: TickStages,
    /// Age of each robot's held command when a tick used it (µs).
    pub command_age_us: Percentiles,
    /// Command sent by the agent → received by the world (µs).
    pub to_world_us: Percentiles,
    /// Interval between consecutive commands of one robot (µs): the agents' 10 Hz clocks.
    pub command_interval_us: Percentiles,
    pub commands: u64,
    /// Robot-ticks spent braking because the held command was too old (or never came).
    pub failsafe_robot_ticks: u64,
    /// The most commands the world took in one tick (how bursty the agents' clocks are:
    /// spread clocks give about N · rate / control rate).
    pub max_commands_per_tick: u64,
    /// Hellos of every agent (s).
    pub startup_s: f64,
    /// After the hellos: the ready frame until every robot's first command (s).
    pub first_commands_s: f64,
    pub wall_s: f64,
    /// Robots whose held command went stale after they had driven (agent dead or late),
    /// and when commands came back.
    pub outages: Vec<Outage>,
    /// Ended early on SIGINT/SIGTERM (at a tick boundary).
    pub interrupted: bool,
}

/// Where a tick's work goes (µs).
#[derive(Clone, Debug, Default, Serialize)]
pub struct TickStages {
    /// Taking the commands that came and choosing each robot's acceleration.
    pub commands: Percentiles,
    /// Integrating the world one tick.
    pub integrate: Percentiles,
    /// Publishing the frame (and handing it to a recording).
    pub publish: Percentiles,
}

/// A robot braking on a stale command, from `from_s` (run time) to `to_s` (None: the end).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Outage {
    pub robot: u32,
    pub from_s: f64,
    pub to_s: Option<f64>,
}

/// Run the world on its own clock for `opts.ticks` ticks. `sink` sees every tick (a
/// recording, or `()`).
pub fn run_realtime(
    world: &mut World,
    port: &mut dyn WorldPort,
    opts: &RealtimeOptions,
    sink: &mut dyn StepSink,
    progress: &mut dyn FnMut(u64),
) -> Result<RealtimeReport, crate::Error> {
    let n = world.len();
    let layout = FrameLayout::new(n, world.num_flocks());
    let startup = wait_for_agents(port, n, opts.startup_timeout, &opts.cancel)?.took;
    let period = Duration::from_secs_f64(1.0 / opts.rate_hz);
    let max_age_ns = opts.max_command_age.as_nanos() as u64;
    // Held command and when it arrived, per robot (none yet: brake).
    let mut held: Vec<Option<(Vec2, u64)>> = vec![None; n];
    let mut last_sent: Vec<Option<u64>> = vec![None; n];
    let mut accels = vec![Vec2::ZERO; n];
    // Index into r.outages of a robot's open outage.
    let mut out_idx: Vec<Option<usize>> = vec![None; n];
    // Outage changes of the current tick, logged after its work: (robot, began).
    let mut events: Vec<(u32, bool)> = Vec::with_capacity(n);
    let (mut drain, mut integrate, mut publish) =
        (Stage::default(), Stage::default(), Stage::default());
    let (mut jitter, mut work, mut age, mut to_world, mut interval) = (
        Stage::default(),
        Stage::default(),
        Stage::default(),
        Stage::default(),
        Stage::default(),
    );
    let mut r = RealtimeReport {
        rate_hz: opts.rate_hz,
        startup_s: startup.as_secs_f64(),
        ..Default::default()
    };
    r.outages.reserve(n);
    // Ready: the initial state, and every robot's first command on it.
    let ready = Instant::now();
    let h = header(world, world.step_index(), opts.config_hash, false);
    port.publish_frame(&h, layout.words(), &mut |w| layout.write(&world.view(), w))?;
    let mut first_cmds = Vec::with_capacity(n);
    let mut have = 0;
    while have < n {
        while let Some(c) = port.try_recv_command()? {
            let i = c.robot as usize;
            if i >= n || c.step == crate::world_node::HELLO_STEP {
                continue;
            }
            let t = monotonic_ns();
            if held[i].is_none() {
                have += 1;
            }
            held[i] = Some((Vec2::from(c.accel), t));
            last_sent[i] = Some(c.sent_ns);
            first_cmds.push((c, t));
        }
        if have == n {
            break;
        }
        let waited = ready.elapsed();
        if opts.cancel.is_cancelled() {
            return Err(crate::error::failed!(
                "interrupted while waiting for the first command of robot(s) {}",
                crate::world_node::list_ids((0..n).filter(|&i| held[i].is_none()))
            ));
        }
        if waited >= opts.startup_timeout {
            return Err(crate::error::failed!(
                "no first command within {:.1} s of the ready frame from robot(s) {}",
                opts.startup_timeout.as_secs_f64(),
                crate::world_node::list_ids((0..n).filter(|&i| held[i].is_none()))
            ));
        }
        port.wait_command(
            n - have,
            (opts.startup_timeout - waited).min(Duration::from_millis(50)),
        )?;
    }
    r.first_commands_s = ready.elapsed().as_secs_f64();
    r.commands = first_cmds.len() as u64;
    tracing::info!(
        robots = n,
        first_commands_ms = r.first_commands_s * 1e3,
        "every robot has a command: the clock starts"
    );
    // The world stood still while they came: every first command is as fresh as the state
    // it was decided on, whose clock starts now.
    let start = Instant::now();
    let t0 = monotonic_ns();
    for (_, at) in held.iter_mut().flatten() {
        *at = t0;
    }
    let result = (|| {
        for tick in 0..opts.ticks {
            if opts.cancel.is_cancelled() {
                r.interrupted = true;
                tracing::warn!(tick, "interrupted: ending the run at this tick");
                break;
            }
            let scheduled = start + period * tick as u32;
            // Sleep to `spin` before the tick, then spin: a sleeping thread wakes up to ~1 ms
            // late (200 robots, 2-core VM, SCHED_FIFO: tick jitter p99 0.69-0.73 ms sleeping
            // to the tick, 0.13-0.18 ms with 300 µs of spin, ≤ 1 µs with 1 ms).
            let now = Instant::now();
            if now + opts.spin < scheduled {
                std::thread::sleep(scheduled - now - opts.spin);
            }
            while Instant::now() < scheduled {
                std::hint::spin_loop();
            }
            let began = Instant::now();
            let late = began.saturating_duration_since(scheduled);
            jitter.record_ns(late.as_nanos() as u64);
            if late > period {
                r.deadline_misses += 1;
            }
            // The ready phase's commands go in the first tick's record.
            for (c, t) in first_cmds.drain(..) {
                sink.command(&c, t);
            }
            // Commands that came since the last tick.
            let before = r.commands;
            while let Some(c) = port.try_recv_command()? {
                let i = c.robot as usize;
                if i >= n || c.step == crate::world_node::HELLO_STEP {
                    continue;
                }
                let t = monotonic_ns();
                to_world.record_span(c.sent_ns, t);
                if let Some(prev) = last_sent[i] {
                    interval.record_span(prev, c.sent_ns);
                }
                last_sent[i] = Some(c.sent_ns);
                sink.command(&c, t);
                held[i] = Some((Vec2::from(c.accel), t));
                r.commands += 1;
                if let Some(k) = out_idx[i].take() {
                    r.outages[k].to_s = Some(start.elapsed().as_secs_f64());
                    events.push((c.robot, false));
                }
            }
            r.max_commands_per_tick = r.max_commands_per_tick.max(r.commands - before);
            // Zero-order hold, or failsafe braking.
            let t = monotonic_ns();
            for i in 0..n {
                accels[i] = match held[i] {
                    Some((a, at)) if t.saturating_sub(at) <= max_age_ns => {
                        age.record_span(at, t);
                        a
                    }
                    stale => {
                        if stale.is_some() && out_idx[i].is_none() {
                            out_idx[i] = Some(r.outages.len());
                            r.outages.push(Outage {
                                robot: i as u32,
                                from_s: start.elapsed().as_secs_f64(),
                                to_s: None,
                            });
                            events.push((i as u32, true));
                        }
                        r.failsafe_robot_ticks += 1;
                        -world.velocities()[i]
                    }
                };
            }
            let drained = Instant::now();
            world.step(&accels);
            let stepped = Instant::now();
            let h = header(world, world.step_index(), opts.config_hash, false);
            port.publish_frame(&h, layout.words(), &mut |w| layout.write(&world.view(), w))?;
            sink.frame(&h, &world.view())?;
            sink.end_step(port)?;
            let done = Instant::now();
            work.record_ns((done - began).as_nanos() as u64);
            drain.record_ns((drained - began).as_nanos() as u64);
            integrate.record_ns((stepped - drained).as_nanos() as u64);
            publish.record_ns((done - stepped).as_nanos() as u64);
            r.ticks = tick + 1;
            // Off the tick's work: its log lines and the progress bar.
            for (robot, began) in events.drain(..) {
                if began {
                    tracing::warn!(robot, "stale command: failsafe braking");
                } else {
                    tracing::info!(robot, "commands are back");
                }
            }
            progress(tick + 1);
        }
        Ok(())
    })();
    r.wall_s = start.elapsed().as_secs_f64();
    let h = header(world, world.step_index() + 1, opts.config_hash, true);
    let _ = port.publish_frame(&h, layout.words(), &mut |w| layout.write(&world.view(), w));
    r.tick_jitter_us = jitter.percentiles();
    r.tick_work_us = work.percentiles();
    r.tick_stages_us = TickStages {
        commands: drain.percentiles(),
        integrate: integrate.percentiles(),
        publish: publish.percentiles(),
    };
    r.command_age_us = age.percentiles();
    r.to_world_us = to_world.percentiles();
    r.command_interval_us = interval.percentiles();
    result.map(|()| r)
}
