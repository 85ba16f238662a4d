//! The iceoryx2 transport: zero-copy shared memory between processes.
//!
//! Services, all under the run's own prefix (`global.prefix`), so two runs never meet:
//! - `frame` (publish-subscribe, `[u32]` payload + [`FrameHeader`]): the world loans one sample
//!   per step, writes the frame into it in place, and sends it to every agent at once; buffer 1
//!   with safe overflow, so a slow or dead agent never blocks the world.
//! - `frame_ready` (event): wakes the agents that sleep on iceoryx2 events ([`Wake::Event`]);
//!   by default they sleep on the run's futex doorbell instead ([`super::doorbell`], rung
//!   by every publish too: one `FUTEX_WAKE` for all agents instead of a datagram each).
//! - `cmd` (publish-subscribe, [`Command`]): an agent publishes its hellos, and its commands
//!   too when its world made no command table; the world subscribes.
//! - the command table ([`super::cmd_table`], murmur's own shared memory): from its first
//!   frame on, an agent writes its commands into its robot's slot; the world takes a step's N
//!   commands with N loads instead of N `receive()`s that each scan every publisher.
//! - `cmd_ready` (event): wakes a world that sleeps on events; by default it sleeps on the
//!   doorbell until all the commands it waits for are in.
//! - `agent/{i}/dist/{g}` (blackboard, keys 0 and 1 = step parity, value [`DistMsg`]): agent i
//!   writes its distribution of step k under key k mod 2; a neighbour reads key (k-1) mod 2 at
//!   step k straight from i's shared memory, no event, no syscall. Lock-step makes this
//!   race-free: i cannot write step k+1 (the same key) before the world has every command of
//!   step k. `g` is the agent's generation: a restarted agent cannot write its predecessor's
//!   blackboard while neighbours keep it open (iceoryx2 0.10 does not release a dead writer's
//!   entries, eclipse-iceoryx/iceoryx2#2008), so it creates the next generation, and a reader
//!   whose peer has gone stale looks for a newer one.

use super::cmd_table::CommandTable;
use super::doorbell::Doorbells;
use super::{AgentPort, Next, RecvClock, Wait, WorldPort};
use crate::error::ipc;
use crate::msg::{Command, DistMsg, FrameHeader};
use crate::world_node::HELLO_STEP;
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::reader::{EntryHandle, Reader};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::writer::EntryHandleMut;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::blackboard::BlackboardCreateError;
use std::collections::HashMap;
use std::time::{Duration, Instant};

type Svc = ipc::Service;

/// Largest swarm this transport is configured for (service port limits).
pub const MAX_AGENTS: usize = 1024;
/// Readers of one agent's distribution (its neighbours, with room for churn).
const MAX_DIST_READERS: usize = 64;
/// Distribution readers an agent keeps open (least recently used are dropped).
const DIST_CACHE: usize = 48;
/// Generations of one robot's distribution service (restarts of its agent, plus one).
const MAX_GENERATIONS: u32 = 16;
/// A reader whose peer looks stale checks for a newer generation at most this often.
const GENERATION_PROBE: Duration = Duration::from_millis(200);

/// What a waiting iceoryx2 process sleeps on. Either side rings both, so each process may
/// choose for itself (`--wake`); the choice is for benchmarking the two.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Wake {
    /// The run's futex doorbell ([`super::doorbell`]): one wake-up for all agents per frame,
    /// one for the world per step.
    #[default]
    Futex,
    /// iceoryx2's own event service (a Unix datagram per listener and notification).
    Event,
}

fn dist_service(peer: u32, generation: u32) -> Result<ServiceName, crate::Error> {
    service_name(&format!("agent/{peer}/dist/{generation}"))
}

fn node(run_id: &str, name: &str) -> Result<Node<Svc>, crate::Error> {
    let cfg = crate::runs::iceoryx2_config(run_id)?;
    let name = NodeName::new(name).map_err(ipc("node name"))?;
    NodeBuilder::new()
        .name(&name)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(ipc("create node"))
}

fn service_name(s: &str) -> Result<ServiceName, crate::Error> {
    ServiceName::new(s).map_err(ipc("service name"))
}

/// The four services shared by world and agents, opened with identical settings.
struct Shared {
    frame: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u32], FrameHeader>,
    frame_ready: iceoryx2::service::port_factory::event::PortFactory<Svc>,
    cmd: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, Command, ()>,
    cmd_ready: iceoryx2::service::port_factory::event::PortFactory<Svc>,
}

fn check_size(n_robots: usize) -> Result<(), crate::Error> {
    if n_robots > MAX_AGENTS {
        return Err(crate::error::failed!(
            "{n_robots} robots exceed the iceoryx2 transport's limit of {MAX_AGENTS} agents"
        ));
    }
    Ok(())
}

impl Shared {
    fn open(node: &Node<Svc>, n_robots: usize) -> Result<Self, crate::Error> {
        check_size(n_robots)?;
        let ports = n_robots + 4;
        let frame = node
            .service_builder(&service_name("frame")?)
            .publish_subscribe::<[u32]>()
            .user_header::<FrameHeader>()
            .max_publishers(1)
            .max_subscribers(ports)
            .max_nodes(ports + 1)
            .history_size(0)
            .subscriber_max_buffer_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ipc("frame service"))?;
        let frame_ready = node
            .service_builder(&service_name("frame_ready")?)
            .event()
            .max_notifiers(2)
            .max_listeners(ports)
            .max_nodes(ports + 1)
            .open_or_create()
            .map_err(ipc("frame_ready service"))?;
        let cmd = node
            .service_builder(&service_name("cmd")?)
            .publish_subscribe::<Command>()
            .max_publishers(ports)
            .max_subscribers(2)
            .max_nodes(ports + 1)
            .history_size(0)
            .subscriber_max_buffer_size(4)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ipc("cmd service"))?;
        let cmd_ready = node
            .service_builder(&service_name("cmd_ready")?)
            .event()
            .max_notifiers(ports)
            .max_listeners(2)
            .max_nodes(ports + 1)
            .open_or_create()
            .map_err(ipc("cmd_ready service"))?;
        Ok(Self {
            frame,
            frame_ready,
            cmd,
            cmd_ready,
        })
    }
}

/// A listener on `event` if this process sleeps on iceoryx2 events.
fn listener(
    event: &iceoryx2::service::port_factory::event::PortFactory<Svc>,
    wake: Wake,
    what: &str,
) -> Result<Option<Listener<Svc>>, crate::Error> {
    match wake {
        Wake::Event => Ok(Some(event.listener_builder().create().map_err(ipc(what))?)),
        Wake::Futex => Ok(None),
    }
}

/// The world's end.
pub struct IpcWorld {
    run_id: String,
    _node: Node<Svc>,
    publisher: Publisher<Svc, [u32], FrameHeader>,
    notifier: Notifier<Svc>,
    subscriber: Subscriber<Svc, Command, ()>,
    /// Per robot its newest command, and the `seq` of the one taken last; where the next
    /// look starts.
    table: CommandTable,
    taken: Vec<u64>,
    cursor: usize,
    /// Only with [`Wake::Event`].
    listener: Option<Listener<Svc>>,
    bells: Doorbells,
    wait: Wait,
    /// Recording only: every agent's distribution blackboard, opened on first use (or the
    /// call count at which to try again after a failed open).
    dist_readers: HashMap<u32, Result<DistReader, u64>>,
    dist_calls: u64,
}

impl IpcWorld {
    pub fn new(
        run_id: &str,
        n_robots: usize,
        frame_words: usize,
        wait: Wait,
        wake: Wake,
    ) -> Result<Self, crate::Error> {
        let node = node(run_id, "world")?;
        let s = Shared::open(&node, n_robots)?;
        let publisher = s
            .frame
            .publisher_builder()
            .initial_max_slice_len(frame_words)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc("frame publisher"))?;
        let notifier = s
            .frame_ready
            .notifier_builder()
            .create()
            .map_err(ipc("frame notifier"))?;
        let subscriber = s
            .cmd
            .subscriber_builder()
            .create()
            .map_err(ipc("cmd subscriber"))?;
        let listener = listener(&s.cmd_ready, wake, "cmd listener")?;
        Ok(Self {
            run_id: run_id.to_string(),
            _node: node,
            publisher,
            notifier,
            subscriber,
            table: CommandTable::create(run_id, n_robots)?,
            taken: vec![0; n_robots],
            cursor: 0,
            listener,
            bells: Doorbells::open(run_id)?,
            wait,
            dist_readers: HashMap::new(),
            dist_calls: 0,
        })
    }
}

impl WorldPort for IpcWorld {
    fn publish_frame(
        &mut self,
        header: &FrameHeader,
        words: usize,
        fill: &mut dyn FnMut(&mut [u32]),
    ) -> Result<(), crate::Error> {
        let mut sample = self
            .publisher
            .loan_slice(words)
            .map_err(ipc("loan frame"))?;
        *sample.user_header_mut() = *header;
        fill(sample.payload_mut());
        sample.user_header_mut().stamp_ns = crate::clock::monotonic_ns();
        sample.send().map_err(ipc("send frame"))?;
        self.bells.ring_frame();
        // Agents sleeping on events (none by default: then this touches no socket).
        self.notifier.notify().map_err(ipc("notify frame"))?;
        Ok(())
    }

    fn try_recv_command(&mut self) -> Result<Option<Command>, crate::Error> {
        // The table first, going round from where the last look stopped: draining a step's
        // N commands is one pass over the N slots.
        let n = self.taken.len();
        for _ in 0..n {
            let i = self.cursor;
            self.cursor = (i + 1) % n;
            if let Some(c) = self.table.take(i, &mut self.taken[i]) {
                return Ok(Some(c));
            }
        }
        Ok(self
            .subscriber
            .receive()
            .map_err(ipc("receive command"))?
            .map(|s| *s))
    }

    fn wait_command(&mut self, pending: usize, timeout: Duration) -> Result<(), crate::Error> {
        let (table, taken, subscriber) = (&self.table, &self.taken, &self.subscriber);
        let mut ready = || -> Result<bool, crate::Error> {
            Ok(table.any_new(taken) || subscriber.has_samples().map_err(ipc("poll commands"))?)
        };
        if let Wait::SpinThenBlock(spin) = self.wait {
            let until = Instant::now() + spin.min(timeout);
            while Instant::now() < until {
                if ready()? {
                    return Ok(());
                }
                std::hint::spin_loop();
            }
        }
        let Some(listener) = &self.listener else {
            return self.bells.wait_cmds(pending, timeout, &mut ready);
        };
        match listener.timed_wait(|_| {}, timeout) {
            // A signal (SIGTERM to stop the run) is a wake-up like any other.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(ipc("wait commands")(e)),
        }
    }

    /// Dead agents from iceoryx2's node monitoring (a file-lock check: a killed process
    /// shows as dead at once). Their stale ports are removed on the way, so that a restarted
    /// agent can take its robot's services again.
    fn dead_agents(&mut self, out: &mut Vec<u32>) -> Result<(), crate::Error> {
        dead_agent_nodes(&self.run_id, out)
    }

    fn read_dist(
        &mut self,
        robot: u32,
        step: Option<u64>,
    ) -> Result<Option<DistMsg>, crate::Error> {
        self.read_dist_impl(robot, step)
    }
}

/// Append the ids of run `run_id`'s agents whose node is dead, and remove their stale
/// resources (best effort: another process may be cleaning them already).
pub fn dead_agent_nodes(run_id: &str, out: &mut Vec<u32>) -> Result<(), crate::Error> {
    let cfg = crate::runs::iceoryx2_config(run_id)?;
    Node::<Svc>::list(&cfg, |state| {
        if let NodeState::Dead(view) = state {
            let id = view
                .details()
                .as_ref()
                .and_then(|d| d.name().as_str().strip_prefix("agent-"))
                .and_then(|s| s.parse::<u32>().ok());
            if let Err(e) = view.try_remove_stale_resources() {
                tracing::warn!(node = ?id, error = ?e, "cannot remove a dead node's resources");
            }
            if let Some(id) = id {
                out.push(id);
            }
        }
        CallbackProgression::Continue
    })
    .map_err(ipc("list nodes"))?;
    Ok(())
}

impl IpcWorld {
    /// Recording: robot `robot`'s distribution of `step` (None: its newest), from its
    /// blackboard, following it to a newer generation when it restarts.
    fn read_dist_impl(
        &mut self,
        robot: u32,
        step: Option<u64>,
    ) -> Result<Option<DistMsg>, crate::Error> {
        self.dist_calls += 1;
        let calls = self.dist_calls;
        let entry = self.dist_readers.entry(robot).or_insert(Err(0));
        if matches!(entry, Err(retry) if *retry <= calls) {
            // A gone agent's service cannot be opened: try again after a while, not every step.
            *entry = open_newest_dist_reader(&self._node, robot, 0).map_err(|_| calls + 64);
        }
        let Ok(r) = entry else {
            return Ok(None);
        };
        let mut m = read_slots(&r.slots, step);
        if m.is_none() {
            probe_newer(&self._node, robot, r, step.is_none());
            m = read_slots(&r.slots, step);
        }
        Ok(m)
    }
}

/// The distribution of `step` (None: the newest) from a blackboard's two slots.
fn read_slots(slots: &[EntryHandle<Svc, u32, DistMsg>; 2], step: Option<u64>) -> Option<DistMsg> {
    match step {
        Some(k) => {
            let m = *slots[(k % 2) as usize].get();
            (m.step == k && m.version != 0).then_some(m)
        }
        None => {
            let (a, b) = (*slots[0].get(), *slots[1].get());
            let newest = if a.step >= b.step { a } else { b };
            (newest.version != 0).then_some(newest)
        }
    }
}

/// Open generation `generation` of agent `peer`'s distribution blackboard for reading.
fn open_dist_reader(
    node: &Node<Svc>,
    peer: u32,
    generation: u32,
) -> Result<DistReader, crate::Error> {
    let service = node
        .service_builder(&dist_service(peer, generation)?)
        .blackboard_opener::<u32>()
        .open()
        .map_err(ipc(&format!("open agent {peer}'s distribution")))?;
    let reader = service
        .reader_builder()
        .create()
        .map_err(ipc("distribution reader"))?;
    let slots = [
        reader
            .entry::<DistMsg>(&0)
            .map_err(ipc("distribution slot"))?,
        reader
            .entry::<DistMsg>(&1)
            .map_err(ipc("distribution slot"))?,
    ];
    Ok(DistReader {
        _service: service,
        _reader: reader,
        slots,
        generation,
        last_used: 0,
        probed: None,
    })
}

/// The newest generation of `peer`'s distribution from `from` on.
fn open_newest_dist_reader(
    node: &Node<Svc>,
    peer: u32,
    from: u32,
) -> Result<DistReader, crate::Error> {
    let mut best = open_dist_reader(node, peer, from)?;
    for g in from + 1..MAX_GENERATIONS {
        match open_dist_reader(node, peer, g) {
            Ok(r) => best = r,
            Err(_) => break,
        }
    }
    Ok(best)
}

/// `peer` looks stale (dead, or restarted under a newer generation): switch `r` to a newer
/// generation if there is one. Lock-step readers look at every stale read (one failed open
/// of a service that does not exist is cheap), so every reader of a restarted agent switches
/// at the same step; real-time readers (`rate_limited`) look at most every
/// [`GENERATION_PROBE`].
fn probe_newer(node: &Node<Svc>, peer: u32, r: &mut DistReader, rate_limited: bool) {
    if rate_limited && r.probed.is_some_and(|t| t.elapsed() < GENERATION_PROBE) {
        return;
    }
    r.probed = Some(Instant::now());
    if let Ok(mut newer) = open_newest_dist_reader(node, peer, r.generation + 1) {
        tracing::info!(peer, generation = newer.generation, "neighbour restarted");
        newer.last_used = r.last_used;
        *r = newer;
    }
}

/// One neighbour's distribution, opened once and kept while it stays useful.
struct DistReader {
    _service: iceoryx2::service::port_factory::blackboard::PortFactory<Svc, u32>,
    _reader: Reader<Svc, u32>,
    slots: [EntryHandle<Svc, u32, DistMsg>; 2],
    generation: u32,
    last_used: u64,
    /// When this reader last looked for a newer generation.
    probed: Option<Instant>,
}

/// An agent's end.
pub struct IpcAgent {
    run_id: String,
    node: Node<Svc>,
    subscriber: Subscriber<Svc, [u32], FrameHeader>,
    /// Only with [`Wake::Event`].
    listener: Option<Listener<Svc>>,
    bells: Doorbells,
    /// Hellos, and commands while there is no command table (dropped once there is one, so
    /// the world's subscriber has one connection fewer to look at).
    publisher: Option<Publisher<Svc, Command, ()>>,
    /// The world's command table, looked for once after the first frame (its world made it
    /// before that frame, so it is never an earlier run's).
    table: Option<CommandTable>,
    looked_for_table: bool,
    notifier: Notifier<Svc>,
    _dist_service: iceoryx2::service::port_factory::blackboard::PortFactory<Svc, u32>,
    dist_slots: [EntryHandleMut<Svc, u32, DistMsg>; 2],
    /// Open neighbour readers by robot id (at most [`DIST_CACHE`] at a time).
    readers: Vec<Option<DistReader>>,
    last_step: Option<u64>,
    uses: u64,
    wait: Wait,
}

impl IpcAgent {
    /// Join run `run_id` as robot `id`. A restarted agent (its predecessor was killed)
    /// finds that one's ports still registered: it removes the dead nodes' stale resources
    /// and tries once more.
    pub fn new(
        run_id: &str,
        id: u32,
        n_robots: usize,
        wait: Wait,
        wake: Wake,
    ) -> Result<Self, crate::Error> {
        match Self::open(run_id, id, n_robots, wait, wake) {
            Ok(a) => Ok(a),
            Err(first) => {
                let mut dead = Vec::new();
                dead_agent_nodes(run_id, &mut dead)?;
                if dead.is_empty() {
                    return Err(first);
                }
                tracing::info!(robot = id, dead = ?dead, "removed dead agents' ports, retrying");
                Self::open(run_id, id, n_robots, wait, wake)
            }
        }
    }

    fn open(
        run_id: &str,
        id: u32,
        n_robots: usize,
        wait: Wait,
        wake: Wake,
    ) -> Result<Self, crate::Error> {
        let node = node(run_id, &format!("agent-{id}"))?;
        let s = Shared::open(&node, n_robots)?;
        let subscriber = s
            .frame
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(ipc("frame subscriber"))?;
        let listener = listener(&s.frame_ready, wake, "frame listener")?;
        let publisher = s
            .cmd
            .publisher_builder()
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(ipc("cmd publisher"))?;
        let notifier = s
            .cmd_ready
            .notifier_builder()
            .create()
            .map_err(ipc("cmd notifier"))?;
        // A restarted agent finds its predecessor's generation still open by neighbours.
        let mut generation = 0;
        let dist_service = loop {
            match node
                .service_builder(&dist_service(id, generation)?)
                .blackboard_creator::<u32>()
                .max_readers(MAX_DIST_READERS)
                .max_nodes(MAX_DIST_READERS + 1)
                .add::<DistMsg>(0, DistMsg::default())
                .add::<DistMsg>(1, DistMsg::default())
                .create()
            {
                Ok(s) => break s,
                Err(BlackboardCreateError::AlreadyExists) if generation + 1 < MAX_GENERATIONS => {
                    generation += 1
                }
                Err(e) => return Err(ipc("distribution blackboard")(e)),
            }
        };
        let writer = dist_service
            .writer_builder()
            .create()
            .map_err(ipc("distribution writer"))?;
        let dist_slots = [
            writer
                .entry::<DistMsg>(&0)
                .map_err(ipc("distribution slot"))?,
            writer
                .entry::<DistMsg>(&1)
                .map_err(ipc("distribution slot"))?,
        ];
        Ok(Self {
            run_id: run_id.to_string(),
            node,
            subscriber,
            listener,
            bells: Doorbells::open(run_id)?,
            publisher: Some(publisher),
            table: None,
            looked_for_table: false,
            notifier,
            _dist_service: dist_service,
            dist_slots,
            readers: (0..n_robots).map(|_| None).collect(),
            last_step: None,
            uses: 0,
            wait,
        })
    }

    /// Peer's reader, opened if it is not cached (dropping the least recently used one if
    /// the cache is full), marked used.
    fn reader(&mut self, peer: u32) -> Result<&mut DistReader, crate::Error> {
        let i = peer as usize;
        if i >= self.readers.len() {
            return Err(crate::error::failed!("robot {peer} is not in this run"));
        }
        self.uses += 1;
        if self.readers[i].is_none() {
            // Opening is rare (≈ 1 ms each): counting the open ones then costs nothing.
            if self.readers.iter().flatten().count() >= DIST_CACHE {
                let oldest = self
                    .readers
                    .iter()
                    .enumerate()
                    .filter_map(|(k, r)| r.as_ref().map(|r| (k, r.last_used)))
                    .min_by_key(|&(_, used)| used)
                    .map(|(k, _)| k);
                if let Some(k) = oldest {
                    self.readers[k] = None;
                }
            }
            self.readers[i] = Some(open_newest_dist_reader(&self.node, peer, 0)?);
        }
        let r = self.readers[i].as_mut().expect("opened above");
        r.last_used = self.uses;
        Ok(r)
    }

    /// Peer's distribution of `step` (None: its newest), looking for a newer generation of
    /// its service when the one at hand is `stale` (real time: rate-limited).
    fn read(
        &mut self,
        peer: u32,
        step: Option<u64>,
        stale: impl Fn(&Option<DistMsg>) -> bool,
    ) -> Result<Option<DistMsg>, crate::Error> {
        // A peer whose service is gone (it exited or died) has no distribution to give.
        let Ok(r) = self.reader(peer) else {
            return Ok(None);
        };
        let m = read_slots(&r.slots, step);
        if !stale(&m) {
            return Ok(m);
        }
        let r = self.readers[peer as usize].as_mut().expect("opened above");
        probe_newer(&self.node, peer, r, step.is_none());
        Ok(read_slots(&r.slots, step))
    }

    /// The run this agent belongs to.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }
}

impl AgentPort for IpcAgent {
    fn recv_frame(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&FrameHeader, &[u32]),
    ) -> Result<bool, crate::Error> {
        let clock = RecvClock::start(timeout, self.wait);
        loop {
            while let Some(sample) = self.subscriber.receive().map_err(ipc("receive frame"))? {
                let h = *sample.user_header();
                if self.last_step.is_none_or(|s| h.step > s) || h.shutdown != 0 {
                    self.last_step = Some(h.step);
                    f(&h, sample.payload());
                    return Ok(true);
                }
            }
            let sleep = match clock.next() {
                Next::TimedOut => return Ok(false),
                Next::Poll => {
                    std::hint::spin_loop();
                    continue;
                }
                Next::Sleep(d) => d,
            };
            match &self.listener {
                None => {
                    let subscriber = &self.subscriber;
                    self.bells.wait_frame(sleep, &mut || {
                        subscriber.has_samples().map_err(ipc("poll frames"))
                    })?
                }
                Some(listener) => match listener.timed_wait(|_| {}, sleep) {
                    Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                    Err(e) => return Err(ipc("wait frame")(e)),
                },
            }
        }
    }

    fn publish_dist(&mut self, msg: &DistMsg, _peers: &[u32]) -> Result<(), crate::Error> {
        self.dist_slots[(msg.step % 2) as usize].update_with_copy(*msg);
        Ok(())
    }

    fn read_dist(&mut self, peer: u32, step: u64) -> Result<Option<DistMsg>, crate::Error> {
        self.read(peer, Some(step), |m| m.is_none())
    }

    fn read_latest_dist(&mut self, peer: u32) -> Result<Option<DistMsg>, crate::Error> {
        // Real time: a distribution older than 5 control periods of 10 Hz is stale.
        self.read(peer, None, |m| {
            m.is_none_or(|m| crate::clock::monotonic_ns().saturating_sub(m.stamp_ns) > 500_000_000)
        })
    }

    fn prepare_peers(&mut self, peers: &[u32]) -> Result<(), crate::Error> {
        // Best effort: a peer may be exiting (the run's last step) or not exist any more.
        for &p in peers.iter().take(DIST_CACHE) {
            if let Err(e) = self.reader(p) {
                tracing::debug!(peer = p, error = %e, "cannot open a neighbour's distribution yet");
            }
        }
        Ok(())
    }

    fn send_command(&mut self, cmd: &Command) -> Result<(), crate::Error> {
        if !self.looked_for_table && self.last_step.is_some() && cmd.step != HELLO_STEP {
            self.looked_for_table = true;
            self.table = CommandTable::open(&self.run_id, self.readers.len())?;
            if self.table.is_some() {
                self.publisher = None;
            }
        }
        let mut c = *cmd;
        c.sent_ns = crate::clock::monotonic_ns();
        match (&self.table, &self.publisher) {
            (Some(table), _) if (c.robot as usize) < table.robots() => table.write(&c),
            (_, Some(publisher)) => publisher
                .send_copy(c)
                .map(drop)
                .map_err(ipc("send command"))?,
            _ => {
                return Err(crate::error::failed!(
                    "robot {} is not in this run's command table",
                    c.robot
                ))
            }
        }
        self.bells.ring_cmd();
        // A world sleeping on events (none by default: then this touches no socket).
        self.notifier.notify().map_err(ipc("notify command"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world_node::hello;

    /// The world's next command, waiting up to 5 s for it.
    fn next_command(world: &mut IpcWorld) -> Command {
        let until = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(c) = world.try_recv_command().unwrap() {
                return c;
            }
            assert!(Instant::now() < until, "no command came");
            world.wait_command(1, Duration::from_millis(20)).unwrap();
        }
    }

    #[test]
    fn an_agent_says_hello_on_cmd_and_writes_its_commands_into_the_table_after_a_frame() {
        let run = format!("ipc-table-test-{}", std::process::id());
        crate::runs::cleanup(&run);
        let mut world = IpcWorld::new(&run, 2, 8, Wait::Block, Wake::Futex).unwrap();
        let mut agent = IpcAgent::new(&run, 1, 2, Wait::Block, Wake::Futex).unwrap();
        agent.send_command(&hello(1)).unwrap();
        assert_eq!(next_command(&mut world).step, HELLO_STEP);
        assert!(agent.table.is_none() && agent.publisher.is_some());
        world
            .publish_frame(&FrameHeader::default(), 8, &mut |w| w.fill(0))
            .unwrap();
        assert!(agent
            .recv_frame(Duration::from_secs(5), &mut |h, _| assert_eq!(h.step, 0))
            .unwrap());
        let cmd = Command {
            version: 1,
            robot: 1,
            step: 0,
            accel: [0.25, -0.5],
            ..Default::default()
        };
        agent.send_command(&cmd).unwrap();
        // From now on through the table, and the agent's cmd publisher is gone.
        assert!(agent.table.is_some() && agent.publisher.is_none());
        let got = next_command(&mut world);
        assert_eq!((got.robot, got.step, got.accel), (1, 0, [0.25, -0.5]));
        assert_ne!(world.taken[1], 0, "taken from the table");
        assert!(!world.subscriber.has_samples().unwrap());
        assert_eq!(world.try_recv_command().unwrap(), None, "taken once");
        drop((agent, world));
        crate::runs::cleanup(&run);
        assert!(!super::super::cmd_table::path(&run).exists());
    }
}
