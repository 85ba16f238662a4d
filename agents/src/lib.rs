//! murmur-agents: the per-robot agent node.
//!
//! Each step the agent takes the world's frame (in place, from shared memory for iceoryx2),
//! builds its own observation with the same [`Observation::build`] as the in-process
//! simulator, reads its neighbours' distributions of the previous step from their own
//! services, decides through the same [`Decider`] (one rule for a missing neighbour),
//! publishes its new distribution and sends its command. Given the same seed this reproduces
//! the in-process run bit for bit.

use murmur_policies::nn::PackedStore;
use murmur_policies::Decider;
use murmur_runtime::clock::monotonic_ns;
use murmur_runtime::msg::{Command, DistMsg, FrameLayout, MSG_VERSION};
use murmur_runtime::shared::{self, Segment};
use murmur_runtime::world_node::hello;
use murmur_runtime::AgentPort;
use murmur_world::observation::{neighbors_and_near_into, others_range, Around, STATUS_FAILED};
use murmur_world::{FaultSpec, FaultySensing, Observation, WorldParams};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What an agent node fails with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Runtime(#[from] murmur_runtime::Error),
    #[error(transparent)]
    Policy(#[from] murmur_policies::Error),
    /// The world's frames are of another run.
    #[error("{0}")]
    Mismatch(String),
    #[error(
        "robot {robot}: no frame from the world for {:.1} s (is `murmur world` running with the same --run?)",
        waited.as_secs_f64()
    )]
    NoFrame { robot: u32, waited: Duration },
    /// Robot `robot` got a frame it cannot use.
    #[error("robot {robot}")]
    Robot {
        robot: u32,
        #[source]
        source: Box<Error>,
    },
}

/// What an agent needs to know about its run.
#[derive(Clone, Debug)]
pub struct AgentOptions {
    pub id: u32,
    /// Robots in the run (must match the world's frames).
    pub n_robots: usize,
    /// Fingerprint of the run configuration (must match the world's frames).
    pub config_hash: u32,
    pub params: WorldParams,
    pub policy: String,
    pub seed: u64,
    /// Give up if no frame arrives for this long (no world, or the world died).
    pub frame_timeout: Duration,
    /// The transport delivers distributions by push (uds, threads): tell it the peers.
    pub push_peers: bool,
    /// Real-time mode: decide on this period on the agent's own clock from the newest frame
    /// and the neighbours' newest distributions. None: lock-step, one decision per frame.
    pub realtime_period: Option<Duration>,
    /// Real time: where in the control period this agent decides, as a fraction in [0, 1) of
    /// the period after the first frame it saw ([`spread_phase`] spreads a swarm's agents
    /// over the period; 0 for all aligns them).
    pub clock_phase: f64,
    /// Fault injection: crash (abort, no clean-up, like a SIGKILL) on the first frame of this
    /// step or later.
    pub fault_exit_at_step: Option<u64>,
    /// The scenario's seeded faults (lost cycles, latency, sensor noise), applied as the
    /// in-process simulator applies them (see `murmur_world::faults`); in real time, lost
    /// cycles send no command and latency holds the command back on the agent's clock.
    pub faults: FaultSpec,
    /// A learned policy's prepared weights in run `R`'s shared segment (one copy in memory
    /// for every agent process of the run, [`murmur_runtime::shared`]); None: this process's
    /// own copy (in-process swarms share theirs already).
    pub share_weights_in: Option<String>,
}

/// Packed weights as floats, mapped from a run's shared segment.
struct SharedFloats(Segment);

impl AsRef<[f32]> for SharedFloats {
    fn as_ref(&self) -> &[f32] {
        // A segment is page-aligned and was made from floats.
        bytemuck::cast_slice(self.0.bytes())
    }
}

/// Run `run`'s segment holding `packed` (made by the first agent to ask).
fn shared_weights(run: &str, packed: &[f32]) -> Result<PackedStore, murmur_runtime::Error> {
    let bytes: &[u8] = bytemuck::cast_slice(packed);
    let name = format!("weights-{:016x}", shared::content_hash(bytes));
    let seg = Segment::open_or_create(run, &name, bytes)?;
    tracing::debug!(
        run,
        segment = name,
        inode = seg.inode(),
        "weights mapped from the run's segment"
    );
    Ok(Arc::new(SharedFloats(seg)))
}

/// The agent's share of the faults.
struct AgentFaults {
    sensing: FaultySensing,
    /// Real time: commands held back by the latency, with when they are due.
    queue: VecDeque<(Instant, Command)>,
}

impl AgentFaults {
    fn new(opts: &AgentOptions) -> Option<Self> {
        let dt = match opts.realtime_period {
            Some(p) => p.as_secs_f32(),
            None => opts.params.physics.dt,
        };
        opts.faults.any().then(|| AgentFaults {
            sensing: FaultySensing::new(
                &opts.faults,
                opts.seed,
                opts.id,
                dt,
                opts.params.open.d_o_max,
            ),
            queue: VecDeque::new(),
        })
    }

    /// Send the held-back commands that are due.
    fn send_due(&mut self, port: &mut dyn AgentPort) -> Result<(), Error> {
        while self
            .queue
            .front()
            .is_some_and(|(due, _)| *due <= Instant::now())
        {
            let (_, c) = self.queue.pop_front().expect("front");
            port.send_command(&c)?;
        }
        Ok(())
    }
}

/// What an agent did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AgentSummary {
    pub steps: u64,
    /// Neighbour distributions that were not there when needed (uniform used instead; a
    /// neighbour failed at the last frame is not counted).
    /// Always 0 in a healthy lock-step run.
    pub missing_dists: u64,
}

/// How far robots that may be a robot's neighbours at the next step can be now: d_in +
/// 2·v_max·dt (+5 cm), since two robots close by at most 2·v_max·dt per step.
fn peer_reach(params: &WorldParams) -> f32 {
    params.open.d_in + 2.0 * params.physics.v_max * params.physics.dt + 0.05
}

/// Robot `id`'s clock phase when a swarm of `n` spreads its decisions evenly over the
/// control period (the world takes about n / (control periods per tick) commands per tick
/// instead of n at once).
pub fn spread_phase(id: u32, n: usize) -> f64 {
    id as f64 / n.max(1) as f64
}

/// An agent's real-time decision clock: slots at `epoch + (k + phase) · period`. A slot
/// missed by less than a period is taken at once; one missed by more is dropped (not made
/// up), so a late agent does not decide twice in a row.
#[derive(Clone, Copy, Debug)]
struct ControlClock {
    period: Duration,
    /// The slot of the last decision.
    last: Instant,
}

impl ControlClock {
    /// The clock of an agent whose first frame came at `epoch` (its first decision is then,
    /// its next at the first slot after).
    fn new(epoch: Instant, period: Duration, phase: f64) -> Self {
        let offset = period.mul_f64(phase.clamp(0.0, 1.0));
        // The slot before the first one after the epoch (phase 0: the epoch itself).
        let last = if offset.is_zero() {
            epoch
        } else {
            (epoch + offset).checked_sub(period).unwrap_or(epoch)
        };
        ControlClock { period, last }
    }

    /// When to decide next, given that it is `now`.
    fn next(&mut self, now: Instant) -> Instant {
        let mut due = self.last + self.period;
        if due + self.period < now {
            // More than a period late: the next slot after now.
            let behind = (now - due).as_nanos() / self.period.as_nanos().max(1);
            due += self.period * behind as u32;
            if due < now {
                due += self.period;
            }
        }
        self.last = due;
        due
    }
}

/// Run one agent until the world says the run is over.
pub fn run_agent(port: &mut dyn AgentPort, opts: &AgentOptions) -> Result<AgentSummary, Error> {
    let mut decider = match &opts.share_weights_in {
        Some(run) => Decider::with_home(&opts.policy, &opts.params, opts.seed, opts.id, &|p| {
            Ok(shared_weights(run, p)?)
        })?,
        None => Decider::new(&opts.policy, &opts.params, opts.seed, opts.id)?,
    };
    let i = opts.id as usize;
    let mut obs = Observation::default();
    let mut around = Around::default();
    let reach = peer_reach(&opts.params);
    let others_reach = others_range(&opts.params);
    let mut summary = AgentSummary::default();

    let hello = hello(opts.id);
    // Until the first frame comes, say hello every 50 ms: the world may not be listening yet
    // (messages sent before its subscriber exists are not kept).
    let mut first = true;
    let mut waited = Duration::ZERO;
    let mut clock: Option<ControlClock> = None;
    let mut last_frame = Instant::now();
    let mut faults = AgentFaults::new(opts);
    // Which robots the last two frames marked failed.
    let (mut failed_before, mut failed_now): (Vec<bool>, Vec<bool>) = (Vec::new(), Vec::new());
    loop {
        if let Some(clock) = clock.as_mut() {
            // The agent's own 10 Hz clock.
            let next_tick = clock.next(Instant::now());
            loop {
                if let Some(f) = faults.as_mut() {
                    f.send_due(port)?;
                }
                let now = Instant::now();
                if next_tick <= now {
                    break;
                }
                let due = faults
                    .as_ref()
                    .and_then(|f| f.queue.front().map(|(d, _)| *d))
                    .unwrap_or(next_tick)
                    .min(next_tick);
                std::thread::sleep(due.saturating_duration_since(now));
            }
        }
        let mut step = 0u64;
        let mut shutdown = false;
        let mut frame_stamp = 0u64;
        let mut recv_ns = 0u64;
        let mut bad: Option<Error> = None;
        if first {
            port.send_command(&hello)?;
        }
        // Real time: the newest frame at this slot, without waiting for one (agents waiting
        // for the world's next frame would all wake at once on it and decide in a burst).
        let timeout = if first {
            Duration::from_millis(50)
        } else if clock.is_some() {
            Duration::ZERO
        } else {
            opts.frame_timeout
        };
        let got = port.recv_frame(timeout, &mut |h, words| {
            recv_ns = monotonic_ns();
            if h.shutdown != 0 {
                shutdown = true;
                return;
            }
            if h.version != MSG_VERSION || h.config_hash != opts.config_hash || h.n_robots as usize != opts.n_robots {
                bad = Some(Error::Mismatch(format!(
                    "the world's frames do not match this agent (version {} vs {MSG_VERSION}, config {:08x} vs {:08x}, \
                     robots {} vs {}): start it with the world's scenario, seed and policy",
                    h.version, h.config_hash, opts.config_hash, h.n_robots, opts.n_robots
                )));
                return;
            }
            let layout = FrameLayout::new(h.n_robots as usize, h.n_flocks as usize);
            let view = match layout.view(words) {
                Ok(v) => v,
                Err(e) => {
                    bad = Some(Error::Runtime(e));
                    return;
                }
            };
            step = h.step;
            frame_stamp = h.stamp_ns;
            // Neighbours now, the robots that may be neighbours next step (whose
            // distributions to push, or whose readers to open) and the robots of other
            // flocks in sight, in one pass.
            let d_in = opts.params.open.d_in;
            neighbors_and_near_into(&view, i, d_in, reach, others_reach, &mut around);
            obs.build(&view, i, &around.nbrs, &around.others);
            std::mem::swap(&mut failed_before, &mut failed_now);
            failed_now.clear();
            failed_now.extend(view.status.iter().map(|s| s & STATUS_FAILED != 0));
        })?;
        if !got && first && waited < opts.frame_timeout {
            waited += timeout;
            continue;
        }
        if got {
            last_frame = Instant::now();
        } else if clock.is_some() && last_frame.elapsed() < opts.frame_timeout {
            // No new frame at this slot (the world's clock has not started yet, or the world
            // is late): the world holds our last command; decide at the next slot.
            continue;
        }
        if let (Some(period), true, true) = (opts.realtime_period, first, got) {
            // The epoch is when the world published this frame (CLOCK_MONOTONIC is the
            // host's), the same instant for every agent however late each woke up; a stamp
            // from another clock (or none) falls back to now.
            let now = Instant::now();
            let age = Duration::from_nanos(monotonic_ns().saturating_sub(frame_stamp));
            let epoch = if frame_stamp > 0 && age < opts.frame_timeout {
                now.checked_sub(age).unwrap_or(now)
            } else {
                now
            };
            clock = Some(ControlClock::new(epoch, period, opts.clock_phase));
        }
        first = false;
        if !got {
            return Err(Error::NoFrame {
                robot: opts.id,
                waited: opts.frame_timeout,
            });
        }
        if let Some(e) = bad {
            return Err(Error::Robot {
                robot: opts.id,
                source: Box::new(e),
            });
        }
        if shutdown {
            return Ok(summary);
        }
        // The first frame at or after the step (real-time agents do not see every frame).
        if opts.fault_exit_at_step.is_some_and(|k| step >= k) {
            std::process::abort();
        }
        // Faults: a lost cycle, or a decision on a delayed, noisy observation.
        let mut delay_ms = 0.0;
        if let Some(f) = faults.as_mut() {
            let dropped = if opts.realtime_period.is_some() {
                let cycle = f.sensing.next_realtime(&mut obs);
                delay_ms = cycle.delay_ms;
                cycle.dropped
            } else {
                match f.sensing.next(&obs) {
                    Some(seen) => {
                        obs.clone_from(seen);
                        false
                    }
                    None => true,
                }
            };
            if dropped {
                if opts.realtime_period.is_none() {
                    // Lock-step: the world holds our last command; neighbours see our last
                    // distribution (republished under this step).
                    let last = decider.hold();
                    let now = monotonic_ns();
                    port.publish_dist(
                        &DistMsg {
                            version: MSG_VERSION,
                            robot: opts.id,
                            step,
                            stamp_ns: now,
                            probs: last.dist,
                        },
                        if opts.push_peers { &around.near } else { &[] },
                    )?;
                    port.send_command(&Command {
                        version: MSG_VERSION,
                        robot: opts.id,
                        step,
                        accel: last.accel.into(),
                        frame_stamp_ns: frame_stamp,
                        recv_ns,
                        decided_ns: now,
                        sent_ns: 0,
                    })?;
                    port.prepare_peers(&around.near)?;
                }
                summary.steps += 1;
                continue;
            }
        }
        // Neighbours' distributions of the previous step (none before the first: uniform,
        // the decider's rule); in real time, their newest.
        let d = decider.try_decide(&obs, |nb| {
            // Lock-step: a robot that was failed at the last frame has no distribution of that
            // step (its restarted agent may have published one, late, that the world never
            // waited for): none, as the recording says.
            let was_failed = failed_before.get(nb as usize).copied().unwrap_or(false);
            let d = if opts.realtime_period.is_some() {
                port.read_latest_dist(nb)?
            } else if step == 0 || was_failed {
                return Ok(None);
            } else {
                port.read_dist(nb, step - 1)?
            };
            if d.is_none() && step > 0 && !was_failed {
                summary.missing_dists += 1;
            }
            Ok::<_, murmur_runtime::Error>(d.map(|m| m.probs))
        })?;
        let decided_ns = monotonic_ns();
        let msg = DistMsg {
            version: MSG_VERSION,
            robot: opts.id,
            // Lock-step: the frame's step. Real time: this agent's decision count, so that
            // the newest of its two slots is the one with the larger step.
            step: if opts.realtime_period.is_some() {
                summary.steps
            } else {
                step
            },
            stamp_ns: decided_ns,
            probs: d.dist,
        };
        port.publish_dist(&msg, if opts.push_peers { &around.near } else { &[] })?;
        let cmd = Command {
            version: MSG_VERSION,
            robot: opts.id,
            step,
            accel: d.accel.into(),
            frame_stamp_ns: frame_stamp,
            recv_ns,
            decided_ns,
            sent_ns: 0,
        };
        match faults.as_mut() {
            // Real time: the latency holds the command back on this agent's clock.
            Some(f) if opts.realtime_period.is_some() && delay_ms > 0.0 => {
                let due = Instant::now() + Duration::from_secs_f32(delay_ms / 1000.0);
                f.queue.push_back((due, cmd));
            }
            _ => port.send_command(&cmd)?,
        }
        port.prepare_peers(&around.near)?;
        summary.steps += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: Duration = Duration::from_millis(100);

    #[test]
    fn spread_clocks_decide_once_per_period_at_their_own_phase() {
        let epoch = Instant::now();
        for (id, n) in [(0, 4), (1, 4), (3, 4)] {
            let phase = spread_phase(id, n);
            let offset = T.mul_f64(phase);
            let mut c = ControlClock::new(epoch, T, phase);
            // On time: one slot per period, at the phase (the first within a period of the
            // first frame).
            let mut now = epoch;
            for k in 0..5u32 {
                let due = c.next(now);
                let want = if phase == 0.0 {
                    epoch + T * (k + 1)
                } else {
                    epoch + offset + T * k
                };
                assert_eq!(due, want, "robot {id}/{n}, slot {k}");
                now = due + Duration::from_millis(3);
            }
        }
    }

    #[test]
    fn agents_of_a_run_map_one_copy_of_the_weights() {
        let run = format!("agents-test-{}", std::process::id());
        let packed: Vec<f32> = (0..5000).map(|i| i as f32 * 0.25 - 7.0).collect();
        // Two agents of the run: the first makes the segment, the second maps the same file.
        let a = shared_weights(&run, &packed).unwrap();
        let b = shared_weights(&run, &packed).unwrap();
        assert_eq!((*a).as_ref(), &packed[..]);
        assert_eq!((*b).as_ref(), &packed[..]);
        let files: Vec<_> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .filter(|e| {
                e.file_name()
                    .to_string_lossy()
                    .starts_with(&shared::prefix(&run))
            })
            .map(|e| e.file_name())
            .collect();
        assert_eq!(files.len(), 1, "{files:?}");
        // The run's clean-up removes it.
        murmur_runtime::runs::cleanup(&run);
        assert!(!std::path::Path::new("/dev/shm").join(&files[0]).exists());
    }

    #[test]
    fn a_late_agent_takes_a_slot_at_once_but_never_makes_up_missed_ones() {
        let epoch = Instant::now();
        let mut c = ControlClock::new(epoch, T, 0.0);
        assert_eq!(c.next(epoch), epoch + T);
        // 40 ms late for the next slot: it is due already (taken at once).
        let due = c.next(epoch + T * 2 + Duration::from_millis(40));
        assert_eq!(due, epoch + T * 2);
        // 2.5 periods late: the slots missed are dropped, the next one after now is due.
        let now = epoch + T * 5 + Duration::from_millis(50);
        let due = c.next(now);
        assert_eq!(due, epoch + T * 6);
        assert!(due >= now);
        assert_eq!(c.next(due), epoch + T * 7);
    }
}
