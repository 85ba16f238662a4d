//! `murmur world`, `murmur agent` and `murmur launch`: the swarm runtime's processes.

use crate::run::{step_bar, RunReport, ScenarioArgs};
use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, ValueEnum};
use murmur_agents::{run_agent, AgentOptions};
use murmur_runtime::floor;
use murmur_runtime::realtime::{run_realtime, RealtimeOptions};
use murmur_runtime::record::{NoRecord, Recorder, StepSink};
use murmur_runtime::supervise::{self, Supervisor};
use murmur_runtime::transport::{ipc, threads, uds};
use murmur_runtime::world_node::{run_lockstep, LockstepOptions, LockstepReport};
use murmur_runtime::{AgentPort, TransportKind, Wait, WorldPort};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// The world waits for every command of a step before it integrates (deterministic).
    Lockstep,
    /// Hardware-in-the-loop stand-in: the world runs at --rate-hz on its own clock, agents
    /// decide at --control-hz on theirs, the world holds the last command and brakes a
    /// robot whose command is older than --max-command-age control periods.
    Realtime,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum WaitArg {
    /// Spin briefly before sleeping when every process has its own core, else sleep at once.
    Auto,
    /// Always sleep on the wake-up event at once.
    Block,
    /// Spin 50 µs before sleeping.
    Spin,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum WakeArg {
    /// iceoryx2 transport: sleep on the run's futex doorbell (one wake-up for all agents per
    /// frame, one for the world per step).
    Futex,
    /// iceoryx2 transport: sleep on iceoryx2's own events (a datagram per listener).
    Event,
}

/// Flags common to the swarm commands.
#[derive(Args, Clone, Debug)]
pub struct SwarmArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Transport between the world and the agents.
    #[arg(long, default_value = "iceoryx2", value_parser = parse_transport)]
    pub transport: TransportKind,
    /// How waiting sides wait.
    #[arg(long, value_enum, default_value_t = WaitArg::Auto)]
    pub wait: WaitArg,
    /// What iceoryx2 processes sleep on while they wait (other transports ignore it).
    #[arg(long, value_enum, default_value_t = WakeArg::Futex)]
    pub wake: WakeArg,
    /// Leave the first K steps out of the latency percentiles (connection set-up).
    #[arg(long, default_value_t = 0)]
    pub latency_warmup: u64,
    #[arg(long, value_enum, default_value_t = Mode::Lockstep)]
    pub mode: Mode,
    /// Real-time mode: world integration and frame rate (motion capture: 120 Hz).
    #[arg(long, default_value_t = 120.0)]
    pub rate_hz: f64,
    /// Real-time mode: agents' decision rate (the paper's drones: 10 Hz).
    #[arg(long, default_value_t = 10.0)]
    pub control_hz: f64,
    /// Real-time mode: a held command older than this many control periods means braking.
    #[arg(long, default_value_t = 3.0)]
    pub max_command_age: f64,
    /// Lock-step: an agent silent this long (s) in one step is marked failed; its robot brakes
    /// and the run goes on.
    #[arg(long, default_value_t = 5.0)]
    pub agent_timeout: f64,
    /// Record every step (frame, commands, distributions) to this MCAP file; the world
    /// process writes it.
    #[arg(long, value_name = "FILE")]
    pub record: Option<std::path::PathBuf>,
}

impl SwarmArgs {
    fn check(&self) -> Result<()> {
        check_transport_built(self.transport)?;
        seconds("--agent-timeout", self.agent_timeout)?;
        if self.mode == Mode::Realtime {
            self.check_realtime()?;
        }
        Ok(())
    }

    fn check_realtime(&self) -> Result<()> {
        if !(self.rate_hz.is_finite() && (1.0..=2000.0).contains(&self.rate_hz)) {
            bail!("--rate-hz must be in 1..=2000, got {}", self.rate_hz);
        }
        if !(self.control_hz.is_finite()
            && self.control_hz > 0.0
            && self.control_hz <= self.rate_hz)
        {
            bail!(
                "--control-hz must be > 0 and ≤ --rate-hz ({}), got {}",
                self.rate_hz,
                self.control_hz
            );
        }
        if !(self.max_command_age.is_finite()
            && self.max_command_age > 0.0
            && self.max_command_age <= 1000.0)
        {
            bail!(
                "--max-command-age must be in (0, 1000] control periods, got {}",
                self.max_command_age
            );
        }
        Ok(())
    }

    fn control_period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.control_hz)
    }

    /// A flag value's name as clap spells it.
    pub fn name_of<T: ValueEnum>(v: &T) -> String {
        v.to_possible_value()
            .expect("no skipped variants")
            .get_name()
            .to_string()
    }

    /// The flags to hand to the world and agent processes of this run.
    fn child_args(&self, run: &str) -> Vec<String> {
        let mut v = self.scenario.to_args();
        v.extend(
            [
                "--transport",
                self.transport.name(),
                "--run",
                run,
                "--wait",
                &Self::name_of(&self.wait),
                "--wake",
                &Self::name_of(&self.wake),
                "--latency-warmup",
                &self.latency_warmup.to_string(),
                "--mode",
                &Self::name_of(&self.mode),
                "--rate-hz",
                &self.rate_hz.to_string(),
                "--control-hz",
                &self.control_hz.to_string(),
                "--max-command-age",
                &self.max_command_age.to_string(),
                "--agent-timeout",
                &self.agent_timeout.to_string(),
            ]
            .map(String::from),
        );
        v
    }
}

fn parse_transport(s: &str) -> Result<TransportKind, String> {
    s.parse()
}

impl SwarmArgs {
    fn wait(&self, processes: usize) -> Wait {
        match self.wait {
            WaitArg::Auto => Wait::auto(processes),
            WaitArg::Block => Wait::Block,
            WaitArg::Spin => Wait::SpinThenBlock(Duration::from_micros(50)),
        }
    }

    fn wake(&self) -> ipc::Wake {
        match self.wake {
            WakeArg::Futex => ipc::Wake::Futex,
            WakeArg::Event => ipc::Wake::Event,
        }
    }
}

#[derive(Args, Debug)]
pub struct WorldArgs {
    #[command(flatten)]
    pub swarm: SwarmArgs,
    /// Run id: names the shared-memory services; agents join with the same id.
    #[arg(long)]
    pub run: String,
    /// Wait this long for every agent to connect (s).
    #[arg(long, default_value_t = 30.0)]
    pub startup_timeout: f64,
    #[arg(long)]
    pub json: bool,
    /// Measure the latency floor instead: this many bare fan-out/fan-in rounds (benchmark).
    #[arg(long, hide = true)]
    pub floor: Option<u64>,
    /// --transport zenoh: where agents reach this world, e.g. `tcp/0.0.0.0:7447`.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Option<String>,
}

#[derive(Args, Debug)]
pub struct AgentArgs {
    #[command(flatten)]
    pub swarm: SwarmArgs,
    /// Run id of the world to join.
    #[arg(long)]
    pub run: String,
    /// This agent's robot id (0-based).
    #[arg(long)]
    pub id: u32,
    /// Give up if no frame comes for this long (s).
    #[arg(long, default_value_t = 30.0)]
    pub frame_timeout: f64,
    /// Reply to frames at once without deciding (the benchmark's latency floor).
    #[arg(long, hide = true)]
    pub floor: bool,
    /// Fault injection: crash (abort, no clean-up) on receiving this step's frame.
    #[arg(long, hide = true)]
    pub fault_exit_at_step: Option<u64>,
    /// --transport zenoh: the world's endpoint, e.g. `tcp/192.168.1.10:7447`.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Option<String>,
}

#[derive(Args, Debug)]
pub struct LaunchArgs {
    #[command(flatten)]
    pub swarm: SwarmArgs,
    /// Fault injection: these agents (comma-separated ids) crash at --kill-at-step.
    #[arg(long, value_delimiter = ',')]
    pub kill_agents: Vec<u32>,
    /// Fault injection: the step at which the --kill-agents crash.
    #[arg(long, default_value_t = 0)]
    pub kill_at_step: u64,
    /// Restart an agent that dies, at most this many times per robot (0: never); the
    /// restarted agent rejoins and drives its robot again.
    #[arg(long, default_value_t = 3)]
    pub restarts: u32,
    /// First restart delay (s); it doubles with every restart of the same robot, up to 2 s.
    #[arg(long, default_value_t = 0.1)]
    pub restart_backoff: f64,
    /// Run id (default: a fresh one).
    #[arg(long)]
    pub run: Option<String>,
    #[arg(long)]
    pub json: bool,
    /// Measure the latency floor instead: this many bare fan-out/fan-in rounds, printed as
    /// JSON (what `murmur bench latency` runs beside each iceoryx2 entry).
    #[arg(long, hide = true)]
    pub floor: Option<u64>,
}

fn check_run_id(run: &str) -> Result<()> {
    if run.is_empty()
        || run.len() > 64
        || !run.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
    {
        bail!("--run `{run}`: use 1 to 64 letters, digits or '-'");
    }
    Ok(())
}

/// A zenoh endpoint of this build: `tcp/HOST:PORT`.
#[cfg_attr(not(feature = "zenoh"), allow(dead_code))]
fn endpoint(flag: &str, value: Option<&str>) -> Result<String> {
    let Some(v) = value else {
        bail!("--transport zenoh needs {flag} tcp/ADDR:PORT");
    };
    let ok = v.strip_prefix("tcp/").and_then(|hp| {
        let (host, port) = hp.rsplit_once(':')?;
        let port: u16 = port.parse().ok()?;
        (!host.is_empty() && port != 0 && !host.contains('/')).then_some(())
    });
    if ok.is_none() {
        bail!("{flag} `{v}`: expected tcp/ADDR:PORT (e.g. tcp/192.168.1.10:7447)");
    }
    Ok(v.to_string())
}

/// `--transport zenoh` in a build without the feature: one line, before anything starts.
fn check_transport_built(t: TransportKind) -> Result<()> {
    if t == TransportKind::Zenoh && !cfg!(feature = "zenoh") {
        bail!("{}", murmur_runtime::transport::NO_ZENOH);
    }
    Ok(())
}

fn seconds(flag: &str, s: f64) -> Result<Duration> {
    if !(s.is_finite() && s > 0.0 && s <= 86_400.0) {
        bail!("{flag} must be a number of seconds in (0, 86400], got {s}");
    }
    Ok(Duration::from_secs_f64(s))
}

fn lockstep_options(a: &SwarmArgs, steps: u64, startup: Duration) -> Result<LockstepOptions> {
    Ok(LockstepOptions {
        steps,
        config_hash: a.scenario.config_hash()?,
        startup_timeout: startup,
        step_timeout: Duration::from_secs_f64(a.agent_timeout),
        tolerate_failures: true,
        warmup_steps: a.latency_warmup,
        probe_after: Duration::from_millis(50),
    })
}

fn report(
    a: &SwarmArgs,
    scenario: &murmur_world::Scenario,
    world: &murmur_world::World,
    ls: &LockstepReport,
) -> RunReport {
    let mut r = RunReport::from_world(scenario, &a.scenario, world, ls.wall);
    r.transport = Some(a.transport.to_string());
    r.mode = Some("lockstep".into());
    r.startup_s = Some(ls.startup.as_secs_f64());
    r.latency_us = Some(serde_json::to_value(ls.latency.report()).expect("plain numbers"));
    r.failed_robots = Some(serde_json::to_value(&ls.failed).expect("plain numbers"));
    r.interrupted = ls.interrupted;
    r
}

fn agent_options(a: &SwarmArgs, id: u32, frame_timeout: Duration) -> Result<AgentOptions> {
    let s = a.scenario.scenario()?;
    let n = s.robots();
    if id as usize >= n {
        bail!("--id {id}: the run has {n} robots (ids 0..{})", n - 1);
    }
    // Fail here, with the flag's name, rather than inside the first decision.
    murmur_policies::make(&a.scenario.policy, &s.params).map_err(|e| anyhow!("--policy: {e}"))?;
    Ok(AgentOptions {
        id,
        n_robots: n,
        config_hash: a.scenario.config_hash()?,
        params: s.params,
        policy: a.scenario.policy.clone(),
        seed: a.scenario.seed,
        frame_timeout,
        push_peers: a.transport != TransportKind::Iceoryx2,
        realtime_period: (a.mode == Mode::Realtime).then(|| a.control_period()),
        fault_exit_at_step: None,
        faults: s.faults.clone(),
    })
}

/// `murmur world`: the world process.
pub fn world(args: WorldArgs) -> Result<()> {
    check_run_id(&args.run)?;
    supervise::raise_fd_limit();
    // SIGINT/SIGTERM end the run at the next step boundary, with its report.
    supervise::catch_interrupts();
    let a = &args.swarm;
    a.check()?;
    let scenario = a.scenario.scenario()?;
    let mut world = scenario.build(a.scenario.seed)?;
    murmur_policies::make(&a.scenario.policy, world.params())
        .map_err(|e| anyhow!("--policy: {e}"))?;
    let n = world.len();
    let layout = murmur_runtime::msg::FrameLayout::new(n, world.num_flocks());
    let wait = a.wait(n + 1);
    let mut port: Box<dyn WorldPort> = match a.transport {
        TransportKind::Iceoryx2 => Box::new(
            ipc::IpcWorld::new(&args.run, n, layout.words(), wait, a.wake())
                .map_err(|e| anyhow!(e))?,
        ),
        TransportKind::Uds => {
            let mut w = uds::UdsWorld::new(&args.run, n, wait).map_err(|e| anyhow!(e))?;
            w.drop_frames_when_full(a.mode == Mode::Realtime);
            Box::new(w)
        }
        TransportKind::Threads => bail!("--transport threads runs inside `murmur launch` only"),
        TransportKind::Zenoh => zenoh_world(&args, n, wait)?,
    };
    let startup = seconds("--startup-timeout", args.startup_timeout)?;
    if let Some(rounds) = args.floor {
        let (stage, wall) = floor::floor_world(
            port.as_mut(),
            n,
            layout.words(),
            rounds,
            a.latency_warmup,
            startup,
        )
        .map_err(|e| anyhow!(e))?;
        println!(
            "{}",
            serde_json::json!({
                "floor_us": stage.percentiles(),
                "steps": rounds + a.latency_warmup,
                "wall_s": wall.as_secs_f64(),
            })
        );
        return Ok(());
    }
    if a.mode == Mode::Realtime {
        let r = world_realtime(a, &scenario, port.as_mut(), startup)?;
        return r.print(args.json);
    }
    let opts = lockstep_options(a, scenario.steps, startup)?;
    let mut rec = recorder(a, &world, "lockstep", scenario.steps, port.as_mut())?;
    let bar = step_bar("world", scenario.steps);
    let s = sink(&mut rec);
    let ls = run_lockstep(&mut world, port.as_mut(), &opts, s, &mut |_| bar.inc(1))
        .map_err(|e| anyhow!(e))?;
    bar.finish_and_clear();
    finish(rec)?;
    report(a, &scenario, &world, &ls).print(args.json)
}

/// The world of a real-time run: integration at --rate-hz for the scenario's steps worth
/// of control periods.
fn world_realtime(
    a: &SwarmArgs,
    scenario: &murmur_world::Scenario,
    port: &mut dyn WorldPort,
    startup: Duration,
) -> Result<RunReport> {
    a.check_realtime()?;
    let mut s = scenario.clone();
    s.params.physics.dt = (1.0 / a.rate_hz) as f32;
    let mut world = s.build(a.scenario.seed)?;
    let ticks = (scenario.steps as f64 * a.rate_hz / a.control_hz).round() as u64;
    let opts = RealtimeOptions {
        ticks,
        rate_hz: a.rate_hz,
        max_command_age: a.control_period().mul_f64(a.max_command_age),
        config_hash: a.scenario.config_hash()?,
        startup_timeout: startup,
    };
    let mut rec = recorder(a, &world, "realtime", ticks, port)?;
    let bar = step_bar("world (real time)", ticks);
    let s = sink(&mut rec);
    let rt =
        run_realtime(&mut world, port, &opts, s, &mut |_| bar.inc(1)).map_err(|e| anyhow!(e))?;
    bar.finish_and_clear();
    finish(rec)?;
    let mut r = RunReport::from_world(
        scenario,
        &a.scenario,
        &world,
        Duration::from_secs_f64(rt.wall_s),
    );
    r.transport = Some(a.transport.to_string());
    r.mode = Some("realtime".into());
    r.startup_s = Some(rt.startup_s);
    r.interrupted = rt.interrupted;
    r.realtime = Some(serde_json::to_value(&rt).expect("plain numbers"));
    Ok(r)
}

/// The recording of a world run with `--record`, opened before the first frame; the port
/// is told to let the world see the agents' distributions.
fn recorder(
    a: &SwarmArgs,
    world: &murmur_world::World,
    mode: &str,
    steps: u64,
    port: &mut dyn WorldPort,
) -> Result<Option<Recorder>> {
    let Some(path) = &a.record else {
        return Ok(None);
    };
    let rates = (mode == "realtime").then_some((a.rate_hz, a.control_hz));
    let t = a.transport.name();
    let rec = crate::replay::recorder(path, &a.scenario, mode, t, world, steps, rates)?;
    port.want_dists().map_err(|e| anyhow!(e))?;
    Ok(Some(rec))
}

fn sink(rec: &mut Option<Recorder>) -> &mut dyn StepSink {
    match rec {
        Some(r) => r,
        // A unit struct: leaking it allocates nothing.
        None => Box::leak(Box::new(NoRecord)),
    }
}

fn finish(rec: Option<Recorder>) -> Result<()> {
    if let Some(r) = rec {
        r.finish().map_err(|e| anyhow!(e))?;
    }
    Ok(())
}

/// `murmur agent`: one robot's process.
pub fn agent(args: AgentArgs) -> Result<()> {
    check_run_id(&args.run)?;
    supervise::raise_fd_limit();
    let a = &args.swarm;
    a.check()?;
    if a.record.is_some() {
        bail!("--record belongs to `murmur world` or `murmur launch` (the world writes the recording)");
    }
    let mut opts = agent_options(a, args.id, seconds("--frame-timeout", args.frame_timeout)?)?;
    opts.fault_exit_at_step = args.fault_exit_at_step;
    let wait = a.wait(opts.n_robots + 1);
    let mut port: Box<dyn AgentPort> = match a.transport {
        TransportKind::Iceoryx2 => Box::new(
            ipc::IpcAgent::new(&args.run, args.id, opts.n_robots, wait, a.wake())
                .map_err(|e| anyhow!(e))?,
        ),
        TransportKind::Uds => {
            Box::new(uds::UdsAgent::new(&args.run, args.id, wait).map_err(|e| anyhow!(e))?)
        }
        TransportKind::Threads => bail!("--transport threads runs inside `murmur launch` only"),
        TransportKind::Zenoh => zenoh_agent(&args, opts.frame_timeout, wait)?,
    };
    if args.floor {
        return floor::floor_agent(port.as_mut(), args.id, opts.frame_timeout)
            .map_err(|e| anyhow!(e));
    }
    run_agent(port.as_mut(), &opts).map_err(|e| anyhow!(e))?;
    Ok(())
}

#[cfg(feature = "zenoh")]
fn zenoh_world(args: &WorldArgs, n: usize, wait: Wait) -> Result<Box<dyn WorldPort>> {
    use murmur_runtime::transport::zenoh::ZenohWorld;
    let listen = endpoint("--listen", args.listen.as_deref())?;
    let realtime = args.swarm.mode == Mode::Realtime;
    Ok(Box::new(
        ZenohWorld::new(&args.run, &listen, n, wait, realtime).map_err(|e| anyhow!(e))?,
    ))
}

#[cfg(not(feature = "zenoh"))]
fn zenoh_world(_: &WorldArgs, _: usize, _: Wait) -> Result<Box<dyn WorldPort>> {
    bail!("{}", murmur_runtime::transport::NO_ZENOH)
}

#[cfg(feature = "zenoh")]
fn zenoh_agent(args: &AgentArgs, timeout: Duration, wait: Wait) -> Result<Box<dyn AgentPort>> {
    use murmur_runtime::transport::zenoh::ZenohAgent;
    let connect = endpoint("--connect", args.connect.as_deref())?;
    Ok(Box::new(
        ZenohAgent::new(&args.run, args.id, &connect, timeout, wait).map_err(|e| anyhow!(e))?,
    ))
}

#[cfg(not(feature = "zenoh"))]
fn zenoh_agent(_: &AgentArgs, _: Duration, _: Wait) -> Result<Box<dyn AgentPort>> {
    bail!("{}", murmur_runtime::transport::NO_ZENOH)
}

/// A loopback endpoint with a port that was free a moment ago (the world of a zenoh launch).
fn free_loopback_endpoint() -> Result<String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("cannot find a free TCP port")?;
    let port = l
        .local_addr()
        .context("cannot find a free TCP port")?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

fn fresh_run_id() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{:x}-{:x}", std::process::id(), (t as u64) & 0xff_ffff_ffff)
}

/// Removes a run's shared memory and sockets when dropped (also on error paths).
struct RunFiles(String);

impl Drop for RunFiles {
    fn drop(&mut self) {
        ipc::cleanup(&self.0);
        uds::cleanup(&self.0);
    }
}

/// `murmur launch`: the world and one process per robot, supervised.
pub fn launch(args: LaunchArgs) -> Result<()> {
    args.swarm.check()?;
    if let Some(rounds) = args.floor {
        if args.swarm.transport == TransportKind::Threads {
            bail!("--floor measures processes: use --transport iceoryx2 or uds");
        }
        print!(
            "{}",
            launch_processes(&args.swarm, args.run.clone(), Some(rounds))?
        );
        return Ok(());
    }
    if !(args.restart_backoff.is_finite() && (0.0..=60.0).contains(&args.restart_backoff)) {
        bail!(
            "--restart-backoff must be in [0, 60] s, got {}",
            args.restart_backoff
        );
    }
    let faults = Faults {
        kills: args
            .kill_agents
            .iter()
            .map(|&robot| KillAt {
                robot,
                step: args.kill_at_step,
                restart: Comeback::AsAnyDeadAgent,
            })
            .collect(),
        restarts: args.restarts,
        backoff: Duration::from_secs_f64(args.restart_backoff),
    };
    let report = launch_report_with(&args.swarm, args.run.clone(), &faults)?;
    report.print(args.json)?;
    if report.interrupted {
        bail!(
            "interrupted: the run ended early at step {} (summary above)",
            report.steps
        );
    }
    Ok(())
}

/// Agents to crash on purpose, and when (fault injection for tests and demos), and how
/// dead agents are restarted.
#[derive(Clone, Debug)]
pub struct Faults {
    pub kills: Vec<KillAt>,
    /// Restarts allowed per robot.
    pub restarts: u32,
    /// First restart delay; doubles per restart of the same robot, capped at 2 s.
    pub backoff: Duration,
}

/// Robot `robot`'s agent crashes on the first frame at or after `step`.
#[derive(Clone, Copy, Debug)]
pub struct KillAt {
    pub robot: u32,
    pub step: u64,
    pub restart: Comeback,
}

/// When a killed agent comes back.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Comeback {
    /// As any dead agent (`restarts`, `backoff`).
    AsAnyDeadAgent,
    /// Once, this long after its crash (a scenario's `restart_after_s`).
    After(Duration),
    /// Never (a scenario kill without `restart_after_s`).
    Never,
}

impl Default for Faults {
    fn default() -> Self {
        Faults {
            kills: Vec::new(),
            restarts: 3,
            backoff: Duration::from_millis(100),
        }
    }
}

/// An agent `launch` restarted.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Restart {
    pub robot: u32,
    /// When it was started again (s since launch).
    pub after_s: f64,
    /// How its predecessor ended.
    pub status: String,
}

/// Launch a run and return its report.
pub fn launch_report(a: &SwarmArgs, run: Option<String>) -> Result<RunReport> {
    launch_report_with(a, run, &Faults::default())
}

fn launch_report_with(a: &SwarmArgs, run: Option<String>, faults: &Faults) -> Result<RunReport> {
    check_transport_built(a.transport)?;
    let scenario = a.scenario.scenario()?;
    murmur_policies::make(&a.scenario.policy, &scenario.params)
        .map_err(|e| anyhow!("--policy: {e}"))?;
    if let Some(p) = &a.record {
        // Fail here, in one line, rather than in the world process after the agents started.
        std::fs::File::create(p)
            .with_context(|| format!("--record {}: cannot create", p.display()))?;
    }
    if let Some(bad) = faults
        .kills
        .iter()
        .find(|k| k.robot as usize >= scenario.robots())
    {
        bail!(
            "--kill-agents: robot {} does not exist (the run has {} robots)",
            bad.robot,
            scenario.robots()
        );
    }
    // The scenario's [[faults.kill]] entries, in frame steps of this mode.
    let mut faults = faults.clone();
    let frame_dt = match a.mode {
        Mode::Lockstep => scenario.params.physics.dt as f64,
        Mode::Realtime => 1.0 / a.rate_hz,
    };
    faults
        .kills
        .extend(scenario.faults.kill.iter().map(|k| KillAt {
            robot: k.robot,
            step: (k.at_s as f64 / frame_dt).round() as u64,
            restart: match k.restart_after_s {
                Some(d) => Comeback::After(Duration::from_secs_f64(d as f64)),
                None => Comeback::Never,
            },
        }));
    if a.transport == TransportKind::Threads {
        if !faults.kills.is_empty() {
            bail!(
                "--transport threads cannot kill agents (--kill-agents, [[faults.kill]]): they are threads \
                 of this process; use --transport iceoryx2 or uds"
            );
        }
        return launch_threads(a, &scenario);
    }
    let (out, restarts) = launch_processes_with(a, run, None, &faults)?;
    let mut r: RunReport = serde_json::from_str(out.trim())
        .with_context(|| format!("unreadable world report: {}", out.trim()))?;
    r.restarts = Some(serde_json::to_value(&restarts).expect("plain values"));
    Ok(r)
}

/// Start the world (`--json`, or `--floor ROUNDS`) and one agent process per robot, supervise
/// them to the end, clean up the run, and return what the world printed.
pub fn launch_processes(a: &SwarmArgs, run: Option<String>, floor: Option<u64>) -> Result<String> {
    launch_processes_with(a, run, floor, &Faults::default()).map(|(out, _)| out)
}

fn launch_processes_with(
    a: &SwarmArgs,
    run: Option<String>,
    floor: Option<u64>,
    faults: &Faults,
) -> Result<(String, Vec<Restart>)> {
    let run = run.unwrap_or_else(fresh_run_id);
    check_run_id(&run)?;
    supervise::raise_fd_limit();
    let scenario = a.scenario.scenario()?;
    let n = scenario.robots();
    if a.transport == TransportKind::Iceoryx2 && n > ipc::MAX_AGENTS {
        bail!(
            "--robots: {n} robots exceed the iceoryx2 transport's limit of {} agents",
            ipc::MAX_AGENTS
        );
    }
    let stale = ipc::cleanup_stale_runs();
    if !stale.is_empty() {
        tracing::info!(runs = ?stale, "removed the shared memory and sockets of dead runs");
    }
    let _files = RunFiles(run.clone());
    supervise::catch_interrupts();
    let exe = std::env::current_exe().context("cannot find the murmur executable")?;
    let child_args = a.child_args(&run);
    // Zenoh: the world listens on loopback, the agents connect to it.
    let zenoh_at = match a.transport {
        TransportKind::Zenoh => Some(free_loopback_endpoint()?),
        _ => None,
    };
    let common = |cmd: &mut Command| {
        cmd.args(&child_args);
    };
    let mut sup = Supervisor::default();
    let mut w = Command::new(&exe);
    w.arg("world").arg("--json");
    if let Some(path) = &a.record {
        w.arg("--record")
            .arg(std::path::absolute(path).unwrap_or(path.clone()));
    }
    if let Some(rounds) = floor {
        w.args(["--floor", &rounds.to_string()]);
    }
    if let Some(at) = &zenoh_at {
        w.args(["--listen", at]);
    }
    common(&mut w);
    w.stdout(Stdio::piped()).stdin(Stdio::null());
    let world_stdout = sup
        .spawn("world", w)
        .map_err(|e| anyhow!(e))?
        .stdout
        .take()
        .expect("piped");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut { world_stdout }, &mut s).map(|_| s)
    });
    let agent = |i: usize, first: bool| {
        let mut c = Command::new(&exe);
        c.arg("agent").args(["--id", &i.to_string()]);
        if floor.is_some() {
            c.arg("--floor");
        }
        if let Some(at) = &zenoh_at {
            c.args(["--connect", at]);
        }
        if let Some(k) = faults.kills.iter().find(|k| first && k.robot as usize == i) {
            c.args(["--fault-exit-at-step", &k.step.to_string()]);
        }
        common(&mut c);
        c.stdout(Stdio::null()).stdin(Stdio::null());
        c
    };
    for i in 0..n {
        sup.spawn(&format!("agent {i}"), agent(i, true))
            .map_err(|e| anyhow!(e))?;
    }
    tracing::info!(run = %run, robots = n, transport = %a.transport, "launched");
    let started = Instant::now();
    // Dead agents wait here for their restart time.
    let mut due: Vec<(Instant, usize, String)> = Vec::new();
    let mut restarts_left = vec![if floor.is_some() { 0 } else { faults.restarts }; n];
    let mut backoff = vec![faults.backoff; n];
    let mut planned_done = vec![false; faults.kills.len()];
    let mut restarts = Vec::new();
    // On SIGINT/SIGTERM the world is asked to stop at its next step boundary; it then
    // sends the agents away and prints its report. If it does not, it is killed.
    let mut stopping: Option<Instant> = None;
    let grace = Duration::from_secs_f64(a.agent_timeout + 5.0);
    let world_status = loop {
        if supervise::interrupted() && stopping.is_none() {
            tracing::warn!("interrupted: asking the world to stop at the next step");
            sup.terminate("world");
            stopping = Some(Instant::now());
            due.clear();
        }
        if stopping.is_some_and(|t| t.elapsed() > grace) {
            sup.kill_all();
            bail!(
                "interrupted: the world did not stop within {:.0} s; run {run} killed, {} processes reaped",
                grace.as_secs_f64(),
                n + 1
            );
        }
        let now = Instant::now();
        if let Some(k) = due.iter().position(|(t, _, _)| *t <= now) {
            let (_, i, status) = due.swap_remove(k);
            tracing::warn!(robot = i, "restarting agent");
            sup.spawn(&format!("agent {i}"), agent(i, false))
                .map_err(|e| anyhow!(e))?;
            restarts.push(Restart {
                robot: i as u32,
                after_s: started.elapsed().as_secs_f64(),
                status,
            });
        }
        match sup.poll_exited().map_err(|e| anyhow!(e))? {
            Some((name, status)) if name == "world" => break status,
            // An agent that dies is the world's to handle (it marks the robot failed, brakes
            // it and goes on); the launcher restarts it with backoff.
            Some((name, status)) if !status.success() => {
                tracing::warn!(%name, %status, "agent exited");
                let i: Option<usize> = name.strip_prefix("agent ").and_then(|s| s.parse().ok());
                // A scenario kill says when (or whether) its agent comes back, once.
                let planned = i
                    .and_then(|i| {
                        faults.kills.iter().position(|k| {
                            k.robot as usize == i && k.restart != Comeback::AsAnyDeadAgent
                        })
                    })
                    .filter(|&k| !std::mem::replace(&mut planned_done[k], true))
                    .map_or(Comeback::AsAnyDeadAgent, |k| faults.kills[k].restart);
                match (i, planned) {
                    (Some(i), Comeback::After(after)) if stopping.is_none() => {
                        due.push((Instant::now() + after, i, status.to_string()));
                    }
                    (Some(_), Comeback::Never) => {}
                    (Some(i), Comeback::AsAnyDeadAgent)
                        if restarts_left[i] > 0 && stopping.is_none() =>
                    {
                        restarts_left[i] -= 1;
                        due.push((Instant::now() + backoff[i], i, status.to_string()));
                        backoff[i] = (backoff[i] * 2).min(Duration::from_secs(2));
                    }
                    _ => {}
                }
            }
            Some(_) => {}
            None => std::thread::sleep(Duration::from_millis(2)),
        }
    };
    // The agents leave on the world's shutdown frame; give them a moment, then reap.
    sup.finish(Duration::from_secs(2));
    let out = reader
        .join()
        .map_err(|_| anyhow!("world output reader panicked"))??;
    if !world_status.success() {
        bail!(
            "the world process failed ({world_status}) after {:.1} s",
            started.elapsed().as_secs_f64()
        );
    }
    Ok((out, restarts))
}

/// All nodes as threads of this process.
fn launch_threads(a: &SwarmArgs, scenario: &murmur_world::Scenario) -> Result<RunReport> {
    let mut world = scenario.build(a.scenario.seed)?;
    let n = world.len();
    let (mut wport, agents) = threads::wire(n);
    let opts = lockstep_options(a, scenario.steps, Duration::from_secs(30))?;
    let mut rec = match a.mode {
        Mode::Lockstep => recorder(a, &world, "lockstep", scenario.steps, &mut wport)?,
        Mode::Realtime => None, // world_realtime opens its own
    };
    let handles: Vec<_> = agents
        .into_iter()
        .enumerate()
        .map(|(i, mut port)| {
            let o = agent_options(a, i as u32, Duration::from_secs(30));
            std::thread::Builder::new()
                .name(format!("agent-{i}"))
                .spawn(move || -> Result<(), String> {
                    let o = o.map_err(|e| e.to_string())?;
                    run_agent(&mut port, &o).map(|_| ())
                })
                .map_err(|e| anyhow!("cannot start agent thread {i}: {e}"))
        })
        .collect::<Result<_>>()?;
    if a.mode == Mode::Realtime {
        let r = world_realtime(a, scenario, &mut wport, Duration::from_secs(30));
        drop(wport);
        for (i, h) in handles.into_iter().enumerate() {
            h.join()
                .map_err(|_| anyhow!("agent thread {i} panicked"))?
                .map_err(|e| anyhow!("agent {i}: {e}"))?;
        }
        return r;
    }
    let bar = step_bar("launch", scenario.steps);
    let s = sink(&mut rec);
    let ls = run_lockstep(&mut world, &mut wport, &opts, s, &mut |_| bar.inc(1));
    bar.finish_and_clear();
    drop(wport);
    for (i, h) in handles.into_iter().enumerate() {
        h.join()
            .map_err(|_| anyhow!("agent thread {i} panicked"))?
            .map_err(|e| anyhow!("agent {i}: {e}"))?;
    }
    finish(rec)?;
    let ls = ls.map_err(|e| anyhow!(e))?;
    Ok(report(a, scenario, &world, &ls))
}
