//! `murmur world`, `murmur agent` and `murmur launch`: flags, and printing what the library's
//! nodes and launcher report.

use super::run::{print_ended, step_bar, ScenarioArgs, ViewArgs};
use anyhow::{bail, Result};
use clap::{Args, ValueEnum};
use murmur::swarm::{run_agent_node, run_world, AgentNode, WorldNode, WorldOutcome};
use murmur::{AgentClock, Cancel, Launcher, Mode, RestartPolicy, SwarmSpec, WaitMode, Wake};
use murmur_runtime::TransportKind;
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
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
pub enum AgentClockArg {
    /// Robot i decides at i/N of the control period (a few decisions at a time).
    Spread,
    /// Every agent decides at the same instant of the period (a burst of N decisions).
    Aligned,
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
    #[arg(long, default_value = "iceoryx2")]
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
    #[arg(long, value_enum, default_value_t = ModeArg::Lockstep)]
    pub mode: ModeArg,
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
    /// Raise the world's thread: SCHED_FIFO with memory locked where permitted, else the
    /// lowest nice level granted (a one-line warning says which). Agents stay at normal
    /// priority.
    #[arg(long)]
    pub rt: bool,
    /// Pin the world's thread to this CPU (0-based, of the CPUs murmur may use).
    #[arg(long, value_name = "CPU")]
    pub cpu: Option<usize>,
    /// Real-time mode: when in the control period the agents decide.
    #[arg(long, value_enum, default_value_t = AgentClockArg::Spread)]
    pub agent_clock: AgentClockArg,
    /// Real-time mode: the world sleeps until this many µs before each tick and spins the
    /// rest (0: sleep to the tick); spinning costs that share of one core.
    #[arg(long, value_name = "US", default_value_t = murmur::swarm::DEFAULT_TICK_SPIN_US)]
    pub tick_spin_us: u64,
    #[command(flatten)]
    pub view: ViewArgs,
}

impl SwarmArgs {
    /// How the swarm runs, as the library takes it.
    pub fn swarm(&self) -> SwarmSpec {
        SwarmSpec {
            transport: self.transport,
            mode: match self.mode {
                ModeArg::Lockstep => Mode::Lockstep,
                ModeArg::Realtime => Mode::Realtime,
            },
            wait: Self::wait_mode(self.wait),
            wake: Self::wake_of(self.wake),
            latency_warmup: self.latency_warmup,
            rate_hz: self.rate_hz,
            control_hz: self.control_hz,
            max_command_age: self.max_command_age,
            agent_timeout: self.agent_timeout,
            record: self.record.clone(),
            rt: self.rt,
            cpu: self.cpu,
            agent_clock: Self::clock_of(self.agent_clock),
            tick_spin_us: self.tick_spin_us,
            record_view: self.view.record_view,
            view_lidar: self.view.view_lidar,
            live: self.view.live.clone(),
        }
    }

    pub fn wait_mode(w: WaitArg) -> WaitMode {
        match w {
            WaitArg::Auto => WaitMode::Auto,
            WaitArg::Block => WaitMode::Block,
            WaitArg::Spin => WaitMode::Spin,
        }
    }

    pub fn wake_of(w: WakeArg) -> Wake {
        match w {
            WakeArg::Futex => Wake::Futex,
            WakeArg::Event => Wake::Event,
        }
    }

    pub fn clock_of(c: AgentClockArg) -> AgentClock {
        match c {
            AgentClockArg::Spread => AgentClock::Spread,
            AgentClockArg::Aligned => AgentClock::Aligned,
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
    /// --transport zenoh: where this agent listens for the other agents' direct links, e.g.
    /// `tcp/192.168.1.21:0` (port 0: a free one). Default: this host's address toward the
    /// world, a free port.
    #[arg(long, value_name = "ENDPOINT")]
    pub peer_listen: Option<String>,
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
    /// Show the run live on a terminal dashboard while it goes (steps/s, latency
    /// percentiles per stage, failed and restarted robots, the slowest agents); q or Ctrl-C
    /// ends the run. Needs stdout to be a terminal; the report is printed when it closes.
    #[arg(long)]
    pub top: bool,
    /// Measure the latency floor instead: this many bare fan-out/fan-in rounds, printed as
    /// JSON (what `murmur bench latency` runs beside each iceoryx2 entry).
    #[arg(long, hide = true)]
    pub floor: Option<u64>,
}

/// `murmur world`: the world process.
pub fn world(args: WorldArgs) -> Result<()> {
    // A world started by hand owns its run id as a launcher does (a launcher's world child
    // runs in node mode, under its launcher's claim). Agents of the run may already be up and
    // waiting for it, so nothing of the run is cleared here.
    murmur::swarm::check_run_id(&args.run)?;
    let _claim = murmur_runtime::runs::claim(&args.run).map_err(murmur::Error::from)?;
    let node = WorldNode {
        run: args.run.clone(),
        startup_timeout: args.startup_timeout,
        listen: args.listen.clone(),
        floor: args.floor,
        status: false,
    };
    // SIGINT, SIGTERM, SIGQUIT and SIGHUP end the run at the next step boundary, with its report.
    let cancel = Cancel::on_signals();
    let spec = args.swarm.scenario.spec();
    let mut bar = None;
    let mut progress = |k, total| {
        bar.get_or_insert_with(|| step_bar("world", total))
            .set_position(k)
    };
    let out = run_world(&spec, &args.swarm.swarm(), &node, &cancel, &mut progress)?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    match out {
        WorldOutcome::Run(r) => print_ended(&r, args.json),
        WorldOutcome::Floor(v) => {
            println!("{v}");
            Ok(())
        }
    }
}

/// `murmur agent`: one robot's process.
pub fn agent(args: AgentArgs) -> Result<()> {
    let node = AgentNode {
        run: args.run.clone(),
        id: args.id,
        frame_timeout: args.frame_timeout,
        connect: args.connect.clone(),
        peer_listen: args.peer_listen.clone(),
        floor: args.floor,
        fault_exit_at_step: args.fault_exit_at_step,
    };
    run_agent_node(&args.swarm.scenario.spec(), &args.swarm.swarm(), &node)?;
    Ok(())
}

/// The launcher of a swarm run with these flags; SIGINT, SIGTERM, SIGQUIT and SIGHUP end
/// it at a step boundary.
pub fn launcher(a: &SwarmArgs, run: Option<String>) -> Launcher {
    let l = Launcher::on_signals(a.scenario.spec(), a.swarm());
    match run {
        Some(r) => l.run_id(r),
        None => l,
    }
}

/// `murmur launch`: the world and one process per robot, supervised.
pub fn launch(args: LaunchArgs) -> Result<()> {
    if args.top {
        check_top(&args)?;
    }
    args.swarm.swarm().check()?;
    if let Some(rounds) = args.floor {
        print!("{}", launcher(&args.swarm, args.run.clone()).floor(rounds)?);
        return Ok(());
    }
    if !(args.restart_backoff.is_finite() && (0.0..=60.0).contains(&args.restart_backoff)) {
        bail!(
            "--restart-backoff must be in [0, 60] s, got {}",
            args.restart_backoff
        );
    }
    let mut l = launcher(&args.swarm, args.run.clone()).restart_policy(RestartPolicy {
        max_restarts: args.restarts,
        backoff: Duration::from_secs_f64(args.restart_backoff),
        ..Default::default()
    });
    for &robot in &args.kill_agents {
        l = l.kill(robot, args.kill_at_step);
    }
    if args.top {
        return launch_top(l, &args);
    }
    let report = l.run()?;
    print_ended(&report, args.json)
}

/// `--top` can draw here: this build has the dashboard and stdout is a terminal (checked
/// before anything starts: without one the run does not start at all).
fn check_top(args: &LaunchArgs) -> Result<()> {
    if !cfg!(feature = "top") {
        bail!("{NO_TOP}");
    }
    if args.floor.is_some() {
        bail!("--top shows a run; --floor measures none");
    }
    if !std::io::IsTerminal::is_terminal(&std::io::stdout()) {
        bail!("--top draws its dashboard on stdout, which is not a terminal here; run it in a terminal, or leave --top out");
    }
    Ok(())
}

/// The run with its dashboard on the terminal; the run's log lines are printed after the
/// dashboard closes, then the report.
#[cfg(feature = "top")]
fn launch_top(l: Launcher, args: &LaunchArgs) -> Result<()> {
    use super::logs;
    use murmur::top;
    let monitor = murmur::Monitor::new();
    let l = l.monitor(monitor.clone());
    let spec = args.swarm.scenario.spec();
    let title = format!(
        "murmur launch · {} · {} · {} · seed {} · policy {}",
        spec.scenario,
        args.swarm.transport,
        args.swarm.swarm().mode,
        spec.seed,
        spec.policy
    );
    logs::capture(Some(monitor.clone()));
    let dashboard = top::Dashboard::start(monitor.clone(), Cancel::on_signals(), title);
    let report = dashboard.and_then(|d| {
        let r = l.run();
        d.close()?;
        Ok(r)
    });
    logs::capture(None);
    let (lines, dropped) = monitor.take_logs();
    if dropped > 0 {
        eprintln!("murmur: ({dropped} earlier log lines of the run were not kept)");
    }
    for line in lines {
        eprintln!("{line}");
    }
    print_ended(&report??, args.json)
}

#[cfg(not(feature = "top"))]
fn launch_top(_: Launcher, _: &LaunchArgs) -> Result<()> {
    bail!("{NO_TOP}")
}

/// What a build without the dashboard says to `--top`.
const NO_TOP: &str =
    "--top: this murmur was built without the dashboard (cargo build --release --features top)";
