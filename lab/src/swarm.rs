//! The swarm runtime's nodes as a library: the world node and an agent node of a run, as a
//! [`RunSpec`] and a [`SwarmSpec`] describe them. [`crate::Launcher`] starts one world and
//! one agent per robot; [`crate::node`] is how a process it started serves as either.

use crate::error::{fail, Context, Error, Result, Setting};
use crate::recording;
use crate::report::RunReport;
use crate::spec::Mode;
use crate::spec::{Resolved, RunSpec};
use murmur_agents::{run_agent, AgentOptions};
use murmur_runtime::kind::RunMode;
use murmur_runtime::msg::FrameLayout;
use murmur_runtime::realtime::{run_realtime, RealtimeOptions};
use murmur_runtime::status::{StatusBoard, StatusWriter};
use murmur_runtime::transport::{ipc, TransportConfig};
use murmur_runtime::world_node::{run_lockstep, LockstepOptions, LockstepReport};
use murmur_runtime::{
    floor, runs, sched, supervise, AgentPort, Cancel, TransportKind, Wait, WorldPort,
};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// How waiting sides wait.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaitMode {
    /// Spin briefly before sleeping when every process has its own core, else sleep at once.
    #[default]
    Auto,
    /// Always sleep on the wake-up at once.
    Block,
    /// Spin 50 µs before sleeping.
    Spin,
}

/// What iceoryx2 processes sleep on while they wait (other transports ignore it).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wake {
    /// The run's futex doorbell (one wake-up for all agents per frame, one for the world per
    /// step).
    #[default]
    Futex,
    /// iceoryx2's own events (a datagram per listener).
    Event,
}

impl Wake {
    pub fn name(self) -> &'static str {
        match self {
            Wake::Futex => "futex",
            Wake::Event => "event",
        }
    }
}

/// Real time: when in the control period the agents decide.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AgentClock {
    /// Robot i decides at i/N of the period: the world takes a few commands per tick and the
    /// machine a few decisions at a time.
    #[default]
    Spread,
    /// Every agent decides at the same instant of the period (a burst of N decisions).
    Aligned,
}

impl AgentClock {
    pub fn name(self) -> &'static str {
        match self {
            AgentClock::Spread => "spread",
            AgentClock::Aligned => "aligned",
        }
    }
}

/// How a swarm run is carried out (its trajectory is the [`RunSpec`]'s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SwarmSpec {
    pub transport: TransportKind,
    pub mode: Mode,
    pub wait: WaitMode,
    pub wake: Wake,
    /// Leave the first K steps out of the latency percentiles (connection set-up).
    pub latency_warmup: u64,
    /// Real time: world integration and frame rate (Hz).
    pub rate_hz: f64,
    /// Real time: the agents' decision rate (Hz).
    pub control_hz: f64,
    /// Real time: a held command older than this many control periods means braking.
    pub max_command_age: f64,
    /// Lock-step: an agent silent this long (s) in one step is marked failed.
    pub agent_timeout: f64,
    /// Record every step to this MCAP file (the world writes it).
    pub record: Option<PathBuf>,
    /// Raise the world's thread: SCHED_FIFO with memory locked where permitted, else the
    /// lowest nice level granted ([`murmur_runtime::sched`]). Agents stay at normal priority.
    pub rt: bool,
    /// Pin the world's thread to this CPU (0-based, of the CPUs the process may use).
    pub cpu: Option<usize>,
    /// Real time: when in the control period the agents decide.
    pub agent_clock: AgentClock,
    /// Real time: the world sleeps until this many µs before each tick and spins the rest
    /// (0: it sleeps to the tick). Spinning costs that share of one core (1000 µs at 120 Hz:
    /// 12 %) and takes the wake-up's lateness out of the tick's start.
    pub tick_spin_us: u64,
    /// The view channels the recording gets.
    pub record_view: recording::ViewMode,
    /// Draw this robot's LiDAR rays in the view channels (recording and live view).
    pub view_lidar: Option<usize>,
    /// Serve the live view on this address (`HOST:PORT`; the world serves it).
    pub live: Option<String>,
}

impl Default for SwarmSpec {
    fn default() -> Self {
        SwarmSpec {
            transport: TransportKind::Iceoryx2,
            mode: Mode::Lockstep,
            wait: WaitMode::Auto,
            wake: Wake::Futex,
            latency_warmup: 0,
            rate_hz: 120.0,
            control_hz: 10.0,
            max_command_age: 3.0,
            agent_timeout: 5.0,
            record: None,
            rt: false,
            cpu: None,
            agent_clock: AgentClock::Spread,
            tick_spin_us: DEFAULT_TICK_SPIN_US,
            record_view: recording::ViewMode::Scene,
            view_lidar: None,
            live: None,
        }
    }
}

/// Real time: the world's default spin before each tick (µs), see [`SwarmSpec::tick_spin_us`].
pub const DEFAULT_TICK_SPIN_US: u64 = 1000;

/// Real time: the slowest decision rate (Hz) a run may ask for.
pub const MIN_CONTROL_HZ: f64 = 0.1;
/// Real time: the longest run (s of wall time).
pub const MAX_REALTIME_S: f64 = 86_400.0;

/// `s` seconds as a duration, if it is in (0, 86400].
pub fn seconds(setting: Setting, s: f64) -> Result<Duration> {
    if !(s.is_finite() && s > 0.0 && s <= 86_400.0) {
        fail!("{setting} must be a number of seconds in (0, 86400], got {s}");
    }
    Ok(Duration::from_secs_f64(s))
}

impl SwarmSpec {
    /// Lock-step over `transport`, everything else at its default.
    pub fn lockstep(transport: TransportKind) -> Self {
        SwarmSpec {
            transport,
            ..Default::default()
        }
    }

    /// Check the settings (before anything starts).
    pub fn check(&self) -> Result<()> {
        check_transport_built(self.transport)?;
        if let Some(cpu) = self.cpu {
            let usable = sched::usable_cpus().len();
            if cpu >= usable {
                fail!(
                    "--cpu {cpu}: murmur may use {usable} CPU(s) here (0..{})",
                    usable.saturating_sub(1)
                );
            }
        }
        recording::check_live(self.live.as_deref())?;
        seconds(Setting::AgentTimeout, self.agent_timeout)?;
        if self.mode == Mode::Realtime {
            self.check_realtime()?;
        }
        Ok(())
    }

    fn check_realtime(&self) -> Result<()> {
        if !(self.rate_hz.is_finite() && (1.0..=2000.0).contains(&self.rate_hz)) {
            fail!("--rate-hz must be in 1..=2000, got {}", self.rate_hz);
        }
        if !(self.control_hz.is_finite()
            && self.control_hz >= MIN_CONTROL_HZ
            && self.control_hz <= self.rate_hz)
        {
            fail!(
                "--control-hz must be in [{MIN_CONTROL_HZ}, --rate-hz ({})], got {}",
                self.rate_hz,
                self.control_hz
            );
        }
        if !(self.max_command_age.is_finite()
            && self.max_command_age > 0.0
            && self.max_command_age <= 1000.0)
        {
            fail!(
                "--max-command-age must be in (0, 1000] control periods, got {}",
                self.max_command_age
            );
        }
        let period_us = 1e6 / self.rate_hz;
        if self.tick_spin_us as f64 >= period_us {
            fail!(
                "--tick-spin-us must be less than the tick period ({period_us:.0} µs at \
                 --rate-hz {}), got {}",
                self.rate_hz,
                self.tick_spin_us
            );
        }
        Ok(())
    }

    /// Check that a run of `steps` steps fits this mode: in real time `steps` control periods
    /// take `steps / control_hz` seconds of wall time, at most [`MAX_REALTIME_S`].
    pub fn check_steps(&self, steps: u64) -> Result<()> {
        if self.mode == Mode::Realtime {
            let secs = steps as f64 / self.control_hz;
            if secs > MAX_REALTIME_S {
                fail!(
                    "--steps {steps} at --control-hz {} is {secs:.0} s of real time, more than \
                     the {MAX_REALTIME_S} s a real-time run may take",
                    self.control_hz
                );
            }
        }
        Ok(())
    }

    /// `--view-lidar` names one of the run's `robots` robots and a view that draws it.
    pub fn check_view_lidar(&self, robots: usize) -> Result<()> {
        recording::check_view_lidar(
            self.view_lidar,
            robots,
            self.record.as_ref().map(|_| self.record_view),
            self.live.is_some(),
        )
    }

    /// Real time: the number of world ticks of a run of `steps` control periods.
    pub fn ticks(&self, steps: u64) -> u64 {
        (steps as f64 * self.rate_hz / self.control_hz).round() as u64
    }

    /// Real time: the control periods `ticks` world ticks cover (what a report calls steps).
    pub fn periods(&self, ticks: u64) -> u64 {
        (ticks as f64 * self.control_hz / self.rate_hz).round() as u64
    }

    pub fn control_period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.control_hz)
    }

    /// The wait strategy of a run of `processes` processes.
    pub fn wait(&self, processes: usize) -> Wait {
        match self.wait {
            WaitMode::Auto => Wait::auto(processes),
            WaitMode::Block => Wait::Block,
            WaitMode::Spin => Wait::SpinThenBlock(Duration::from_micros(50)),
        }
    }

    /// The transport of run `run` with `processes` processes; `endpoint` for zenoh.
    pub fn transport_config(
        &self,
        run: &str,
        processes: usize,
        endpoint: Option<String>,
    ) -> TransportConfig {
        TransportConfig {
            kind: self.transport,
            run: run.to_string(),
            wait: self.wait(processes),
            wake: match self.wake {
                Wake::Futex => ipc::Wake::Futex,
                Wake::Event => ipc::Wake::Event,
            },
            realtime: self.mode == Mode::Realtime,
            endpoint,
            peer_listen: None,
        }
    }
}

/// `--transport zenoh` in a build without the feature: one line, before anything starts.
pub fn check_transport_built(t: TransportKind) -> Result<()> {
    if t == TransportKind::Zenoh && !cfg!(feature = "zenoh") {
        fail!("{}", murmur_runtime::transport::NO_ZENOH);
    }
    Ok(())
}

/// `run` as a run id, or the setting's error.
pub fn check_run_id(run: &str) -> Result<()> {
    if !runs::valid_run_id(run) {
        fail!("--run `{run}`: use 1 to 64 letters, digits or '-', starting with a letter or digit");
    }
    Ok(())
}

/// A zenoh endpoint: `tcp/HOST:PORT`.
pub fn endpoint(setting: Setting, value: Option<&str>) -> Result<String> {
    let Some(v) = value else {
        fail!("--transport zenoh needs {setting} tcp/ADDR:PORT");
    };
    let ok = v.strip_prefix("tcp/").and_then(|hp| {
        let (host, port) = hp.rsplit_once(':')?;
        let port: u16 = port.parse().ok()?;
        (!host.is_empty() && port != 0 && !host.contains('/')).then_some(())
    });
    if ok.is_none() {
        fail!("{setting} `{v}`: expected tcp/ADDR:PORT (e.g. tcp/192.168.1.10:7447)");
    }
    Ok(v.to_string())
}

/// The policy of a run, built once to fail early, with the setting's name.
pub(crate) fn check_policy(run: &Resolved) -> Result<()> {
    murmur_policies::make(&run.policy, &run.scenario.params)
        .map(|_| ())
        .map_err(|e| Error::bad(Setting::Policy, e))
}

/// The world node of a run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct WorldNode {
    /// Run id: names the shared-memory services; agents join with the same id.
    pub run: String,
    /// Wait this long for every agent to connect (s).
    pub startup_timeout: f64,
    /// zenoh: where agents reach this world (`tcp/0.0.0.0:7447`).
    pub listen: Option<String>,
    /// Measure the latency floor instead: this many bare fan-out/fan-in rounds.
    pub floor: Option<u64>,
    /// Write the run's status board (`murmur_runtime::status`), which the launcher made for
    /// its monitor (`launch --top`).
    #[serde(default)]
    pub status: bool,
}

/// What a world node did: a run's report, or (floor) the bare round trip's numbers.
#[derive(Debug)]
pub enum WorldOutcome {
    Run(Box<RunReport>),
    Floor(serde_json::Value),
}

/// Run the world node until the run ends (or `cancel` is cancelled: at a step boundary).
pub fn run_world(
    spec: &RunSpec,
    swarm: &SwarmSpec,
    node: &WorldNode,
    cancel: &Cancel,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<WorldOutcome> {
    check_run_id(&node.run)?;
    supervise::raise_fd_limit();
    swarm.check()?;
    let run = spec.resolve()?;
    let mut world = run.scenario.build(run.seed)?;
    check_policy(&run)?;
    let n = world.len();
    swarm.check_view_lidar(n)?;
    let layout = FrameLayout::new(n, world.num_flocks());
    let listen = match swarm.transport {
        TransportKind::Zenoh => Some(endpoint(Setting::Listen, node.listen.as_deref())?),
        _ => None,
    };
    // Before any file of the run exists; dropped after the port, so the run's last process
    // removes its files.
    let _member = join_run(&node.run)?;
    let cfg = swarm.transport_config(&node.run, n + 1, listen);
    let mut port = cfg.open_world(n, layout.words())?;
    let startup = seconds(Setting::StartupTimeout, node.startup_timeout)?;
    if let Some(rounds) = node.floor {
        let (stage, wall) = floor::floor_world(
            port.as_mut(),
            n,
            layout.words(),
            rounds,
            swarm.latency_warmup,
            startup,
        )?;
        return Ok(WorldOutcome::Floor(serde_json::json!({
            "floor_us": stage.percentiles(),
            "steps": rounds + swarm.latency_warmup,
            "wall_s": wall.as_secs_f64(),
        })));
    }
    // A launcher that shows the run (`--top`) made the status board; without it the run
    // goes on unwatched.
    let status = node
        .status
        .then(|| StatusBoard::open(&node.run, n))
        .and_then(|b| {
            b.map_err(|e| tracing::warn!("the run is not shown live: {e}"))
                .ok()
                .map(Arc::new)
        });
    let d = Driven {
        startup,
        cancel,
        status,
        progress,
    };
    let report = match swarm.mode {
        Mode::Realtime => world_realtime(&run, swarm, port.as_mut(), d)?,
        Mode::Lockstep => world_lockstep(&run, swarm, &mut world, port.as_mut(), d)?,
    };
    Ok(WorldOutcome::Run(Box::new(report)))
}

pub(crate) fn lockstep_options(
    run: &Resolved,
    swarm: &SwarmSpec,
    startup: Duration,
    cancel: &Cancel,
) -> LockstepOptions {
    LockstepOptions {
        steps: run.scenario.steps,
        config_hash: run.config_hash(),
        startup_timeout: startup,
        step_timeout: Duration::from_secs_f64(swarm.agent_timeout),
        tolerate_failures: true,
        warmup_steps: swarm.latency_warmup,
        probe_after: Duration::from_millis(50),
        cancel: cancel.clone(),
    }
}

/// What drives a world node's loop from outside: how long it waits for its agents, what
/// ends it early, the status board it writes (a monitor's) and its progress.
pub(crate) struct Driven<'a> {
    pub startup: Duration,
    pub cancel: &'a Cancel,
    pub status: Option<Arc<StatusBoard>>,
    pub progress: &'a mut dyn FnMut(u64, u64),
}

/// The writer of a monitor's status board, which also shows where the live view listens.
fn shown(
    board: Arc<StatusBoard>,
    live: Option<&recording::Live>,
    mode: RunMode,
    planned: u64,
) -> StatusWriter {
    if let Some(live) = live {
        board.set_live(live.addr());
    }
    StatusWriter::new(board, mode, planned)
}

/// A lock-step world on `port` (recording if the swarm spec says so).
pub(crate) fn world_lockstep(
    run: &Resolved,
    swarm: &SwarmSpec,
    world: &mut murmur_world::World,
    port: &mut dyn WorldPort,
    d: Driven,
) -> Result<RunReport> {
    let opts = lockstep_options(run, swarm, d.startup, d.cancel);
    let steps = run.scenario.steps;
    let mut rec = recorder(run, swarm, world, Mode::Lockstep, steps, port)?;
    // The live view's threads start before the world's thread is raised (they stay at
    // normal priority, as the recorder's writer thread does).
    let mut live = recording::start_live(swarm.live.as_deref(), world, swarm.view_lidar)?;
    let mut status = d
        .status
        .map(|b| shown(b, live.as_ref(), RunMode::Lockstep, steps));
    // After the recorder: its writer thread stays at normal priority.
    let thread = WorldThread::new(swarm)?;
    let progress = d.progress;
    let ls = {
        let mut watch = recording::Watch {
            rec: rec.as_mut(),
            live: live.as_mut(),
            status: status.as_mut(),
        };
        run_lockstep(world, port, &opts, &mut watch, &mut |k| progress(k, steps))
    }?;
    drop(status);
    let priority = thread.priority();
    drop(thread);
    // The live view stops with the run, before the recording is finished.
    live.take();
    finish(rec)?;
    let mut r = lockstep_report(run, swarm, world, &ls);
    r.world_priority = priority;
    Ok(r)
}

fn lockstep_report(
    run: &Resolved,
    swarm: &SwarmSpec,
    world: &murmur_world::World,
    ls: &LockstepReport,
) -> RunReport {
    let mut r = RunReport::from_world(run, world, ls.wall);
    r.transport = Some(swarm.transport);
    r.mode = Some(Mode::Lockstep);
    r.startup_s = Some(ls.startup.as_secs_f64());
    r.latency_us = Some(serde_json::to_value(ls.latency.report()).expect("plain numbers"));
    r.failed_robots = Some(serde_json::to_value(&ls.failed).expect("plain numbers"));
    r.interrupted = ls.interrupted;
    r
}

/// The world of a real-time run: integration at `rate_hz` for the scenario's steps worth of
/// control periods.
pub(crate) fn world_realtime(
    run: &Resolved,
    swarm: &SwarmSpec,
    port: &mut dyn WorldPort,
    d: Driven,
) -> Result<RunReport> {
    swarm.check_realtime()?;
    let mut s = run.scenario.clone();
    s.params.physics.dt = (1.0 / swarm.rate_hz) as f32;
    let mut world = s.build(run.seed)?;
    // The tick's LiDAR pass on the world's own thread: rayon's workers would run at normal
    // priority beside N agents, and a tick under `--rt` would wait for them (200 robots:
    // integration p99 1.8-3.0 ms against p50 0.33 ms with the pool). Bit-identical either way.
    world.set_parallel(false);
    swarm.check_steps(run.scenario.steps)?;
    let ticks = swarm.ticks(run.scenario.steps);
    let opts = RealtimeOptions {
        ticks,
        rate_hz: swarm.rate_hz,
        max_command_age: swarm.control_period().mul_f64(swarm.max_command_age),
        config_hash: run.config_hash(),
        startup_timeout: d.startup,
        spin: Duration::from_micros(swarm.tick_spin_us),
        cancel: d.cancel.clone(),
    };
    let mut rec = recorder(run, swarm, &world, Mode::Realtime, ticks, port)?;
    let mut live = recording::start_live(swarm.live.as_deref(), &world, swarm.view_lidar)?;
    let mut status = d
        .status
        .map(|b| shown(b, live.as_ref(), RunMode::Realtime, ticks));
    let thread = WorldThread::new(swarm)?;
    let progress = d.progress;
    let rt = {
        let mut watch = recording::Watch {
            rec: rec.as_mut(),
            live: live.as_mut(),
            status: status.as_mut(),
        };
        run_realtime(&mut world, port, &opts, &mut watch, &mut |k| {
            progress(k, ticks)
        })
    }?;
    drop(status);
    let priority = thread.priority();
    drop(thread);
    live.take();
    finish(rec)?;
    let mut r = RunReport::from_world(run, &world, Duration::from_secs_f64(rt.wall_s));
    r.world_priority = priority;
    // `--steps` counts control periods; the world's own steps are ticks (in `realtime`).
    r.steps = swarm.periods(r.steps);
    r.transport = Some(swarm.transport);
    r.mode = Some(Mode::Realtime);
    r.startup_s = Some(rt.startup_s);
    r.interrupted = rt.interrupted;
    r.realtime = Some(serde_json::to_value(&rt).expect("plain numbers"));
    Ok(r)
}

/// The world's thread as `--rt` and `--cpu` ask, for one run: dropping it puts the thread
/// back (a library caller's thread does not stay real-time or pinned).
struct WorldThread {
    raised: Option<sched::Raised>,
    _pinned: Option<sched::Pinned>,
}

impl WorldThread {
    fn new(swarm: &SwarmSpec) -> Result<Self> {
        let pinned = match swarm.cpu {
            Some(cpu) => Some(sched::pin(cpu)?),
            None => None,
        };
        let raised = swarm.rt.then(sched::raise);
        if let Some(r) = &raised {
            match &r.warning {
                Some(w) => tracing::warn!("{w}"),
                None => {
                    tracing::info!(priority = %r.priority, "--rt: the world's thread is raised")
                }
            }
        }
        Ok(WorldThread {
            raised,
            _pinned: pinned,
        })
    }

    fn priority(&self) -> Option<sched::Priority> {
        self.raised.as_ref().map(|r| r.priority)
    }
}

/// The recording of a world run, opened before the first frame; the port is told to let
/// the world see the agents' distributions.
fn recorder(
    run: &Resolved,
    swarm: &SwarmSpec,
    world: &murmur_world::World,
    mode: Mode,
    steps: u64,
    port: &mut dyn WorldPort,
) -> Result<Option<recording::Recorder>> {
    let Some(path) = &swarm.record else {
        return Ok(None);
    };
    let rates = (mode == Mode::Realtime).then_some((swarm.rate_hz, swarm.control_hz));
    let rec = recording::create(
        path,
        run,
        recording::RunMode::from(mode),
        swarm.transport.into(),
        world,
        steps,
        rates,
        swarm.record_view,
        swarm.view_lidar,
    )?;
    port.want_dists()?;
    Ok(Some(rec))
}

fn finish(rec: Option<recording::Recorder>) -> Result<()> {
    if let Some(r) = rec {
        r.finish()?;
    }
    Ok(())
}

/// An agent node of a run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AgentNode {
    /// Run id of the world to join.
    pub run: String,
    /// This agent's robot id (0-based).
    pub id: u32,
    /// Give up if no frame comes for this long (s).
    pub frame_timeout: f64,
    /// zenoh: the world's endpoint (`tcp/192.168.1.10:7447`).
    pub connect: Option<String>,
    /// zenoh: where this agent listens for the other agents' direct links (`tcp/IP:PORT`,
    /// port 0 for a free one); None: this host's address toward the world, a free port.
    #[serde(default)]
    pub peer_listen: Option<String>,
    /// Reply to frames at once without deciding (the latency floor).
    pub floor: bool,
    /// Fault injection: crash (abort, no clean-up) on receiving this step's frame.
    pub fault_exit_at_step: Option<u64>,
}

/// What robot `id`'s agent needs to know of a run.
pub(crate) fn agent_options(
    run: &Resolved,
    swarm: &SwarmSpec,
    id: u32,
    frame_timeout: Duration,
) -> Result<AgentOptions> {
    let n = run.robots();
    if id as usize >= n {
        fail!("--id {id}: the run has {n} robots (ids 0..{})", n - 1);
    }
    check_policy(run)?;
    Ok(AgentOptions {
        id,
        n_robots: n,
        config_hash: run.config_hash(),
        params: run.scenario.params,
        policy: run.policy.clone(),
        seed: run.seed,
        frame_timeout,
        push_peers: swarm.transport != TransportKind::Iceoryx2,
        realtime_period: (swarm.mode == Mode::Realtime).then(|| swarm.control_period()),
        clock_phase: match swarm.agent_clock {
            AgentClock::Spread => murmur_agents::spread_phase(id, n),
            AgentClock::Aligned => 0.0,
        },
        fault_exit_at_step: None,
        faults: run.scenario.faults.clone(),
        share_weights_in: None,
    })
}

/// This process's membership of run `run` ([`runs::RunMember`]).
fn join_run(run: &str) -> Result<runs::RunMember> {
    runs::join(run).with_context(|| format!("--run {run}: cannot join the run"))
}

/// Run one agent node until its world ends the run.
pub fn run_agent_node(spec: &RunSpec, swarm: &SwarmSpec, node: &AgentNode) -> Result<()> {
    check_run_id(&node.run)?;
    supervise::raise_fd_limit();
    swarm.check()?;
    if swarm.record.is_some() {
        fail!(
            "--record belongs to `murmur world` or `murmur launch` (the world writes the recording)"
        );
    }
    if swarm.live.is_some() {
        fail!("--live belongs to `murmur world` or `murmur launch` (the world serves the view)");
    }
    if swarm.view_lidar.is_some() {
        fail!(
            "--view-lidar belongs to `murmur world` or `murmur launch` (the world draws the view)"
        );
    }
    let run = spec.resolve()?;
    let frame_timeout = seconds(Setting::FrameTimeout, node.frame_timeout)?;
    let mut opts = agent_options(&run, swarm, node.id, frame_timeout)?;
    opts.fault_exit_at_step = node.fault_exit_at_step;
    // One copy of a learned policy's weights for every agent process of the run.
    opts.share_weights_in = Some(node.run.clone());
    let connect = match swarm.transport {
        TransportKind::Zenoh => Some(endpoint(Setting::Connect, node.connect.as_deref())?),
        _ => None,
    };
    let _member = join_run(&node.run)?;
    let mut cfg = swarm.transport_config(&node.run, opts.n_robots + 1, connect);
    cfg.peer_listen = node.peer_listen.clone();
    let mut port: Box<dyn AgentPort> = cfg.open_agent(node.id, opts.n_robots, frame_timeout)?;
    if node.floor {
        return Ok(floor::floor_agent(port.as_mut(), node.id, frame_timeout)?);
    }
    run_agent(port.as_mut(), &opts)?;
    Ok(())
}
