//! The launcher: one world process and one agent process per robot (or, for `threads`, all
//! of them as threads of this process), supervised to the end of the run; dead agents are
//! restarted by a [`RestartPolicy`]; the run's shared memory and sockets are removed on every
//! exit path.

use crate::error::{fail, Context, Error, Result, Setting};
use crate::monitor::Monitor;
pub use crate::monitor::Restart;
use crate::node::{NodeSpec, Role};
use crate::report::RunReport;
use crate::spec::{Mode, Resolved, RunSpec};
use crate::swarm::{
    agent_options, check_policy, check_run_id, check_transport_built, world_lockstep,
    world_realtime, AgentNode, Driven, SwarmSpec, WorldNode,
};
use murmur_agents::run_agent;
use murmur_runtime::status::StatusBoard;
use murmur_runtime::supervise::{self, Supervisor};
use murmur_runtime::transport::{ipc, TransportConfig};
use murmur_runtime::{runs, Cancel, TransportKind};
use std::fmt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A child process of a launch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ChildId {
    World,
    Agent(u32),
}

impl fmt::Display for ChildId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ChildId::World => f.write_str("world"),
            ChildId::Agent(i) => write!(f, "agent {i}"),
        }
    }
}

/// How dead agents come back: at most `max_restarts` times per robot (0: never), the first
/// after `backoff`, doubling per restart of the same robot up to `max_backoff`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RestartPolicy {
    pub max_restarts: u32,
    pub backoff: Duration,
    pub max_backoff: Duration,
}

impl Default for RestartPolicy {
    fn default() -> Self {
        RestartPolicy {
            max_restarts: 3,
            backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(2),
        }
    }
}

impl RestartPolicy {
    /// Never restart.
    pub fn never() -> Self {
        RestartPolicy {
            max_restarts: 0,
            ..Default::default()
        }
    }
}

/// When a killed agent comes back.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Comeback {
    /// As any dead agent (the [`RestartPolicy`]).
    AsAnyDeadAgent,
    /// Once, this long after its crash (a scenario's `restart_after_s`).
    After(Duration),
    /// Never (a scenario kill without `restart_after_s`).
    Never,
}

/// Fault injection: robot `robot`'s agent crashes on the first frame at or after `step`.
#[derive(Clone, Copy, Debug)]
pub struct KillAt {
    pub robot: u32,
    pub step: u64,
    pub restart: Comeback,
}

/// Where a zenoh launch's children run and how they reach each other. Default (none): all
/// on this host, the world on a free loopback port. A wrapper is a command the child's own
/// command line is appended to (`ip netns exec A`, `ssh drone-3`); it must exec the child in
/// place (as `ip netns exec` does) so that the launcher's signals reach it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Placement {
    pub world_wrap: Vec<String>,
    /// The world's zenoh listen endpoint (`tcp/0.0.0.0:7447`).
    pub world_listen: String,
    /// Robot i's agent runs as `agents[i % agents.len()]`.
    pub agents: Vec<AgentPlace>,
}

/// One place agents run: a wrapper, the world's endpoint as seen from there, and where the
/// agents listen for each other (`--peer-listen`; None: their address toward the world).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AgentPlace {
    pub wrap: Vec<String>,
    pub connect: String,
    pub peer_listen: Option<String>,
}

/// A command that runs `exe` under `wrap` (nothing: `exe` itself), as a [`Placement`] does.
pub fn wrapped(wrap: &[String], exe: &std::path::Path) -> Command {
    match wrap.split_first() {
        Some((first, rest)) => {
            let mut c = Command::new(first);
            c.args(rest).arg(exe);
            c
        }
        None => Command::new(exe),
    }
}

/// A launch of a run through the swarm runtime.
#[derive(Clone, Debug)]
pub struct Launcher {
    spec: RunSpec,
    swarm: SwarmSpec,
    run: Option<String>,
    exe: Option<PathBuf>,
    placement: Option<Placement>,
    restart: RestartPolicy,
    kills: Vec<KillAt>,
    cancel: Cancel,
    monitor: Option<Monitor>,
}

impl Launcher {
    pub fn new(spec: RunSpec, swarm: SwarmSpec) -> Self {
        Launcher {
            spec,
            swarm,
            run: None,
            exe: None,
            placement: None,
            restart: RestartPolicy::default(),
            kills: Vec::new(),
            cancel: Cancel::new(),
            monitor: None,
        }
    }

    /// A launcher that ends its run at the next step boundary on SIGINT or SIGTERM (what a
    /// command line or a benchmark wants).
    pub fn on_signals(spec: RunSpec, swarm: SwarmSpec) -> Self {
        Launcher::new(spec, swarm).cancel(Cancel::on_signals())
    }

    /// The run id (default: a fresh one).
    pub fn run_id(mut self, run: impl Into<String>) -> Self {
        self.run = Some(run.into());
        self
    }

    /// The binary to start as world and agents (default: this process's own). It must call
    /// [`crate::node::serve_if_node`] first thing in `main`.
    pub fn exe(mut self, path: impl Into<PathBuf>) -> Self {
        self.exe = Some(path.into());
        self
    }

    /// Zenoh: run the children where `p` says (network namespaces, other hosts).
    pub fn placement(mut self, p: Placement) -> Self {
        self.placement = Some(p);
        self
    }

    pub fn restart_policy(mut self, p: RestartPolicy) -> Self {
        self.restart = p;
        self
    }

    /// Crash `robot`'s agent on purpose at `step` (it comes back by the restart policy).
    pub fn kill(mut self, robot: u32, step: u64) -> Self {
        self.kills.push(KillAt {
            robot,
            step,
            restart: Comeback::AsAnyDeadAgent,
        });
        self
    }

    /// End the run at its next step boundary (with its report) once `cancel` is cancelled.
    pub fn cancel(mut self, cancel: Cancel) -> Self {
        self.cancel = cancel;
        self
    }

    /// Show the run to `monitor` while it goes (a dashboard reads it on another thread):
    /// the world writes the run's status board, the launcher reports each restart, and the
    /// children's stderr goes to the monitor's log instead of this process's stderr.
    pub fn monitor(mut self, monitor: Monitor) -> Self {
        self.monitor = Some(monitor);
        self
    }

    /// Run it and return the world's report, with the restarts.
    pub fn run(&self) -> Result<RunReport> {
        self.swarm.check()?;
        let run = self.spec.resolve()?;
        self.swarm.check_steps(run.scenario.steps)?;
        check_policy(&run)?;
        self.swarm.check_view_lidar(run.robots())?;
        if let Some(p) = &self.swarm.record {
            // Fail here, in one line, rather than in the world process after the agents started.
            run.check_output(Setting::Record, p)?;
            std::fs::File::create(p)
                .with_context(|| format!("--record {}: cannot create", p.display()))?;
        }
        if let Some(bad) = self.kills.iter().find(|k| k.robot as usize >= run.robots()) {
            fail!(
                "--kill-agents: robot {} does not exist (the run has {} robots)",
                bad.robot,
                run.robots()
            );
        }
        // The scenario's [[faults.kill]] entries, in frame steps of this mode.
        let mut kills = self.kills.clone();
        let frame_dt = match self.swarm.mode {
            Mode::Lockstep => run.scenario.params.physics.dt as f64,
            Mode::Realtime => 1.0 / self.swarm.rate_hz,
        };
        kills.extend(run.scenario.faults.kill.iter().map(|k| KillAt {
            robot: k.robot,
            step: (k.at_s as f64 / frame_dt).round() as u64,
            restart: match k.restart_after_s {
                Some(d) => Comeback::After(Duration::from_secs_f64(d as f64)),
                None => Comeback::Never,
            },
        }));
        if self.swarm.transport == TransportKind::Threads {
            if !kills.is_empty() {
                fail!(
                    "--transport threads cannot kill agents (--kill-agents, [[faults.kill]]): they are threads \
                     of this process; use --transport iceoryx2 or uds"
                );
            }
            return self.run_threads(&run);
        }
        let (out, restarts) = self.processes(&run, None, &kills)?;
        let mut r: RunReport = serde_json::from_str(out.trim())
            .with_context(|| format!("unreadable world report: {}", out.trim()))?;
        r.restarts = Some(serde_json::to_value(&restarts).expect("plain values"));
        Ok(r)
    }

    /// The latency floor: `rounds` bare fan-out/fan-in rounds between the same processes,
    /// as the world prints them (JSON).
    pub fn floor(&self, rounds: u64) -> Result<String> {
        self.swarm.check()?;
        if self.swarm.transport == TransportKind::Threads {
            return Err(Error::setting(
                Setting::Floor,
                "measures processes: use --transport iceoryx2 or uds",
            ));
        }
        let run = self.spec.resolve()?;
        Ok(self.processes(&run, Some(rounds), &[])?.0)
    }

    /// Start the world and one agent process per robot, supervise them to the end, clean
    /// up the run, and return what the world printed.
    fn processes(
        &self,
        run: &Resolved,
        floor: Option<u64>,
        kills: &[KillAt],
    ) -> Result<(String, Vec<Restart>)> {
        check_transport_built(self.swarm.transport)?;
        let id = self.run.clone().unwrap_or_else(runs::fresh_run_id);
        check_run_id(&id)?;
        // Own the id before touching anything of it: a second launch of a live run's id ends
        // here, and what a dead owner left is ours to clear.
        let claim = runs::claim(&id)?;
        runs::take_over(&id, &claim, Duration::from_secs(3));
        supervise::raise_fd_limit();
        let n = run.robots();
        if self.swarm.transport == TransportKind::Iceoryx2 && n > ipc::MAX_AGENTS {
            fail!(
                "--robots: {n} robots exceed the iceoryx2 transport's limit of {} agents",
                ipc::MAX_AGENTS
            );
        }
        let stale = runs::cleanup_stale_runs();
        if !stale.is_empty() {
            tracing::info!(runs = ?stale, "removed the shared memory and sockets of dead runs");
        }
        let _files = runs::RunFiles(id.clone());
        // A monitored run: the status board the world writes (removed with the run's files),
        // and the children's stderr into the monitor's log.
        let monitor = self.monitor.as_ref().filter(|_| floor.is_none());
        let logs = match monitor {
            Some(m) => {
                let board = StatusBoard::create(&id, n)?;
                m.set_board(Arc::new(board));
                Some(log_to(m)?)
            }
            None => None,
        };
        let stderr = |c: &mut Command| {
            if let Some(w) = logs.as_ref().and_then(|l| l.writer.try_clone().ok()) {
                c.stderr(w);
            }
        };
        let exe = match &self.exe {
            Some(p) => p.clone(),
            None => {
                std::env::current_exe().context("cannot find the executable to start nodes with")?
            }
        };
        // Zenoh: the world listens on loopback, the agents connect to it (unless placed).
        let placement = match (self.swarm.transport, &self.placement) {
            (TransportKind::Zenoh, Some(p)) if !p.agents.is_empty() => p.clone(),
            (TransportKind::Zenoh, _) => {
                let at = free_loopback_endpoint()?;
                Placement {
                    world_listen: at.clone(),
                    agents: vec![AgentPlace {
                        connect: at,
                        ..Default::default()
                    }],
                    ..Default::default()
                }
            }
            (_, Some(_)) => fail!("a placement needs --transport zenoh"),
            (_, None) => Placement::default(),
        };
        let place = |i: u32| {
            placement
                .agents
                .get(i as usize % placement.agents.len().max(1))
        };
        let mut swarm = self.swarm.clone();
        if let Some(p) = &swarm.record {
            swarm.record = Some(std::path::absolute(p).unwrap_or(p.clone()));
        }
        let command = |role: Role, stdout: Stdio| {
            let node = NodeSpec {
                spec: self.spec.clone(),
                swarm: swarm.clone(),
                role,
            };
            let mut c = wrapped(&placement.world_wrap, &exe);
            c.args(node.args()).stdout(stdout).stdin(Stdio::null());
            stderr(&mut c);
            c
        };
        let mut agent_swarm = swarm.clone();
        agent_swarm.record = None;
        agent_swarm.live = None;
        agent_swarm.view_lidar = None;
        let agent = |i: u32, first: bool| {
            let node = NodeSpec {
                spec: self.spec.clone(),
                swarm: agent_swarm.clone(),
                role: Role::Agent(AgentNode {
                    run: id.clone(),
                    id: i,
                    frame_timeout: 30.0,
                    connect: place(i).map(|p| p.connect.clone()),
                    floor: floor.is_some(),
                    fault_exit_at_step: kills
                        .iter()
                        .find(|k| first && k.robot == i)
                        .map(|k| k.step),
                    peer_listen: place(i).and_then(|p| p.peer_listen.clone()),
                }),
            };
            let wrap = place(i).map_or(&[][..], |p| &p.wrap[..]);
            let mut c = wrapped(wrap, &exe);
            c.args(node.args())
                .stdout(Stdio::null())
                .stdin(Stdio::null());
            stderr(&mut c);
            c
        };
        let mut sup: Supervisor<ChildId> = Supervisor::default();
        let world = command(
            Role::World(WorldNode {
                run: id.clone(),
                startup_timeout: 30.0,
                listen: (self.swarm.transport == TransportKind::Zenoh)
                    .then(|| placement.world_listen.clone()),
                floor,
                status: monitor.is_some(),
            }),
            Stdio::piped(),
        );
        let world_stdout = sup
            .spawn(ChildId::World, world)?
            .stdout
            .take()
            .expect("piped");
        let reader = std::thread::spawn(move || {
            let mut s = String::new();
            std::io::Read::read_to_string(&mut { world_stdout }, &mut s).map(|_| s)
        });
        for i in 0..n as u32 {
            sup.spawn(ChildId::Agent(i), agent(i, true))?;
        }
        tracing::info!(run = %id, robots = n, transport = %self.swarm.transport, "launched");
        let started = Instant::now();
        // Dead agents wait here for their restart time.
        let mut due: Vec<(Instant, u32, String)> = Vec::new();
        let policy = self.restart;
        let mut restarts_left = vec![
            if floor.is_some() {
                0
            } else {
                policy.max_restarts
            };
            n
        ];
        let mut backoff = vec![policy.backoff; n];
        let mut planned_done = vec![false; kills.len()];
        let mut restarts = Vec::new();
        // On cancel the world is asked to stop at its next step boundary; it then sends the
        // agents away and prints its report. If it does not, it is killed.
        let mut stopping: Option<Instant> = None;
        let grace = Duration::from_secs_f64(self.swarm.agent_timeout + 5.0);
        let world_status = loop {
            if self.cancel.is_cancelled() && stopping.is_none() {
                tracing::warn!("interrupted: asking the world to stop at the next step");
                sup.terminate(&ChildId::World);
                stopping = Some(Instant::now());
                due.clear();
            }
            if stopping.is_some_and(|t| t.elapsed() > grace) {
                sup.kill_all();
                return Err(Error::Interrupted(format!(
                    "the world did not stop within {:.0} s; run {id} killed, {} processes reaped",
                    grace.as_secs_f64(),
                    n + 1
                )));
            }
            let now = Instant::now();
            if let Some(k) = due.iter().position(|(t, _, _)| *t <= now) {
                let (_, i, status) = due.swap_remove(k);
                tracing::warn!(robot = i, "restarting agent");
                sup.spawn(ChildId::Agent(i), agent(i, false))?;
                let r = Restart {
                    robot: i,
                    after_s: started.elapsed().as_secs_f64(),
                    status,
                };
                if let Some(m) = monitor {
                    m.restarted(r.clone());
                }
                restarts.push(r);
            }
            match sup.poll_exited()? {
                Some((ChildId::World, status)) => break status,
                // An agent that dies is the world's to handle (it marks the robot failed,
                // brakes it and goes on); the launcher restarts it by the policy.
                Some((ChildId::Agent(i), status)) if !status.success() => {
                    tracing::warn!(robot = i, %status, "agent exited");
                    let iu = i as usize;
                    // A scenario kill says when (or whether) its agent comes back, once.
                    let planned = kills
                        .iter()
                        .position(|k| k.robot == i && k.restart != Comeback::AsAnyDeadAgent)
                        .filter(|&k| !std::mem::replace(&mut planned_done[k], true))
                        .map_or(Comeback::AsAnyDeadAgent, |k| kills[k].restart);
                    match planned {
                        Comeback::After(after) if stopping.is_none() => {
                            due.push((Instant::now() + after, i, status.to_string()));
                        }
                        Comeback::AsAnyDeadAgent if restarts_left[iu] > 0 && stopping.is_none() => {
                            restarts_left[iu] -= 1;
                            due.push((Instant::now() + backoff[iu], i, status.to_string()));
                            backoff[iu] = (backoff[iu] * 2).min(policy.max_backoff);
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
        if let Some(l) = logs {
            l.finish();
        }
        let out = reader
            .join()
            .map_err(|_| Error::Other("world output reader panicked".into()))?
            .context("cannot read the world's report")?;
        if !world_status.success() && stopping.is_some() {
            // Stopped before its first step (while it opened the transport or waited for
            // the agents): there is no report, but the run was asked to end, not broken.
            return Err(Error::Interrupted(format!(
                "the run was stopped before its first step (the world exited with {world_status})"
            )));
        }
        if !world_status.success() {
            fail!(
                "the world process failed ({world_status}) after {:.1} s",
                started.elapsed().as_secs_f64()
            );
        }
        Ok((out, restarts))
    }

    /// All nodes as threads of this process.
    fn run_threads(&self, run: &Resolved) -> Result<RunReport> {
        let mut world = run.scenario.build(run.seed)?;
        let n = world.len();
        let (mut wport, agents) = TransportConfig::open_threads(n);
        let startup = Duration::from_secs(30);
        let handles: Vec<_> = agents
            .into_iter()
            .enumerate()
            .map(|(i, mut port)| {
                let o = agent_options(run, &self.swarm, i as u32, startup);
                std::thread::Builder::new()
                    .name(format!("agent-{i}"))
                    .spawn(move || -> Result<()> {
                        run_agent(&mut port, &o?)?;
                        Ok(())
                    })
                    .with_context(|| format!("cannot start agent thread {i}"))
            })
            .collect::<Result<_>>()?;
        let status = match &self.monitor {
            Some(m) => {
                let board = Arc::new(StatusBoard::anonymous(n)?);
                m.set_board(board.clone());
                Some(board)
            }
            None => None,
        };
        let d = Driven {
            startup,
            cancel: &self.cancel,
            status,
            progress: &mut |_, _| {},
        };
        let r = match self.swarm.mode {
            Mode::Realtime => world_realtime(run, &self.swarm, &mut wport, d),
            Mode::Lockstep => world_lockstep(run, &self.swarm, &mut world, &mut wport, d),
        };
        drop(wport);
        for (i, h) in handles.into_iter().enumerate() {
            h.join()
                .map_err(|_| Error::Other(format!("agent thread {i} panicked")))?
                .map_err(|e| e.context(format!("agent {i}")))?;
        }
        r
    }
}

/// The children's stderr of a monitored launch, line by line into the monitor's log.
struct ChildLogs {
    writer: std::io::PipeWriter,
    done: std::sync::mpsc::Receiver<()>,
}

fn log_to(m: &Monitor) -> Result<ChildLogs> {
    let (reader, writer) =
        std::io::pipe().context("cannot make a pipe for the children's stderr")?;
    let (tx, done) = std::sync::mpsc::channel();
    let m = m.clone();
    std::thread::Builder::new()
        .name("murmur-child-logs".into())
        .spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(reader).split(b'\n') {
                let Ok(line) = line else { break };
                m.log(String::from_utf8_lossy(&line).trim_end().to_string());
            }
            let _ = tx.send(());
        })
        .context("cannot start the children's log reader")?;
    Ok(ChildLogs { writer, done })
}

impl ChildLogs {
    /// Every child is reaped: close this end and let the reader take their last lines.
    fn finish(self) {
        drop(self.writer);
        let _ = self.done.recv_timeout(Duration::from_secs(1));
    }
}

/// A loopback endpoint with a port that was free a moment ago (the world of a zenoh launch).
///
/// The world process binds it later, so the port is chosen below the kernel's ephemeral range
/// (`/proc/sys/net/ipv4/ip_local_port_range`): a port from `bind(…:0)` is given back to that
/// range when the probe closes, and any outgoing connection (zenoh opens many) may take it as
/// its local port before the world binds it — concurrent zenoh launches did collide so. Below
/// the range only another explicit choice can take it. Falls back to the OS's pick.
fn free_loopback_endpoint() -> Result<String> {
    let low = ephemeral_low().unwrap_or(32768);
    if low > FIRST_PORT + 1000 {
        // A random start (RandomState's keys differ per process and per call), then probe in
        // turn.
        use std::hash::BuildHasher;
        let h = std::collections::hash_map::RandomState::new().build_hasher();
        let span = u64::from(low - FIRST_PORT);
        let start = std::hash::Hasher::finish(&h) % span;
        for k in 0..256u64 {
            let port = FIRST_PORT + ((start + k * 7919) % span) as u16;
            if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
                return Ok(format!("tcp/127.0.0.1:{port}"));
            }
        }
    }
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("cannot find a free TCP port")?;
    let port = l
        .local_addr()
        .context("cannot find a free TCP port")?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// The lowest port [`free_loopback_endpoint`] chooses below the ephemeral range.
const FIRST_PORT: u16 = 10_000;

/// The first port of the kernel's ephemeral range, if it says.
fn ephemeral_low() -> Option<u16> {
    std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_worlds_port_is_free_and_outside_the_ephemeral_range() {
        let at = super::free_loopback_endpoint().unwrap();
        let port: u16 = at.rsplit_once(':').unwrap().1.parse().unwrap();
        std::net::TcpListener::bind(("127.0.0.1", port)).expect("still free");
        if let Some(low) = super::ephemeral_low() {
            if low > super::FIRST_PORT + 1000 {
                assert!((super::FIRST_PORT..low).contains(&port), "{port} vs {low}");
            }
        }
    }
}
