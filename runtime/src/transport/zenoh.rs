//! The Zenoh transport: the swarm across machines (TCP), agents exchanging their
//! distributions peer to peer.
//!
//! Two zenoh sessions per agent:
//! - **to the world** (client of the world's peer session, `--connect`): frames, commands,
//!   liveliness, and the distributions the world records;
//! - **the mesh** (a peer session of its own, listening on `--peer-listen`): distributions,
//!   directly to the agents that may be its neighbours, never through the world.
//!
//! Key expressions, all under the run id (the iceoryx2 service names, as zenoh keys):
//! - `murmur/{run}/frame`: the world's frame, [`FrameHeader`] bytes + the `[u32]` payload
//!   words. Agents keep only the newest (a ring of one).
//! - `murmur/{run}/cmd`: every agent's [`Command`] (hellos included), to the world.
//! - `murmur/{run}/agent/{j}/dist/{i}` (mesh): agent i's [`DistMsg`] pushed to robot j (one of
//!   i's `peers`, like uds); agent j subscribes `murmur/{run}/agent/{j}/dist/*`. The world, when
//!   it records, subscribes `murmur/{run}/agent/*/dist/world` (world session), which agents put
//!   to only while somebody subscribes.
//! - `murmur/{run}/alive/{i}`: agent i's liveliness token; the world's liveliness subscriber
//!   sees it vanish when the agent's process or link dies (`dead_agents`).
//! - `murmur/{run}/peer/{i}/{start}/{endpoint}` (world session, liveliness): agent i's mesh
//!   endpoint and its process's start (ns since the Unix epoch): the roster.
//! - `murmur/{run}/mesh/{i}` (mesh, liveliness): declared after i's distribution subscriber;
//!   seeing it on the mesh means a direct link to i that already carries i's subscription.
//!
//! **Building the mesh.** Zenoh ≥ 1.9 peers do not relay for each other (a flat peer group
//! must be fully connected) and 1.10 gossips no loopback address, so agents connect
//! explicitly. Each agent announces its endpoint in the roster, waits until it has seen all
//! `n` robots there (a restarted agent whose roster stays short goes on with who is there
//! after its timeout), and opens its mesh session listening on its endpoint and connecting to
//! every robot that started before it (by `(start, id)`): of every pair exactly one side
//! connects — the later one, whatever the clocks say, since both compare the same two tokens.
//! It says hello only once the mesh token of every robot of its roster is in, so no
//! distribution of the first step is put before its reader's subscription is known. The mesh
//! is full (N·(N−1)/2 links): any robot can become any robot's neighbour during a run; the
//! per-link buffers are kept small for that (see [`mesh_config`]).
//!
//! **Lock-step ordering.** Agent i puts its distribution of step k on its mesh link to j and
//! then its command on its link to the world; the world publishes frame k+1 after every
//! command of step k. The two paths to j (i → j, i → world → j) are different links, so j may
//! hold frame k+1 before i's distribution of step k — but the distribution was sent before
//! the frame existed, on a reliable link, so it is on its way: `read_dist` waits for it
//! (bounded by the agent's timeout) unless frame k+1 marks i failed (then i may have died
//! before sending it; the caller's rule for a failed neighbour decides). A neighbour at step
//! k+1 was within `peer_reach` at step k, so i did push to j. Hence j decides on exactly the
//! distributions the in-process run uses, and lock-step stays bit-identical (tests/zenoh.rs).
//!
//! **Restarts.** A restarted agent meshes again (it started last, so it connects to everyone)
//! and says hello; the world marks it alive from the next frame on. Distributions of steps
//! before that frame were pushed before its subscription existed and are not waited for (the
//! step is a missing one, as on uds). Its subscription reaches a peer over their direct link
//! at the time it is declared, milliseconds before the hello has gone through the world and
//! back as a frame, so the peers push to it from its first step on.
//!
//! **Shared memory: not used.** zenoh 1.10's `shared-memory` feature was measured on one host
//! (N = 128, lock-step, 2 cores): step p50 122 / 147 ms with it against 88 / 98 ms without,
//! and a clean run left 20 `*.zenoh` segments in /dev/shm (zenoh removes orphans only when the
//! next shared-memory process starts). A message's cost here is its wake-ups, not its copy.
//! On one host, `--transport iceoryx2` is the shared-memory transport.

use super::{fill_frame, AgentPort, DistCache, Next, RecvClock, Wait, WorldPort};
use crate::msg::{Command, DistMsg, FrameHeader, FrameLayout};
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Config, Session, Wait as _};

/// Zenoh's runtime threads per process unless `ZENOH_RUNTIME` says otherwise: one worker
/// for everything (network, reception, transmission), since 2N processes share 2 cores. Against
/// a second worker for reception, lock-step step p50 / p99 at N = 64 (3 pairs of runs, 2-core
/// VM): 18.6 / 29.0, 16.8 / 26.2, 21.1 / 29.7 ms against 22.7 / 41.5, 21.8 / 39.0, 27.0 / 53.2;
/// no difference at N = 8, 32 and 128.
const RUNTIME: &str = "(app: (worker_threads: 1, max_blocking_threads: 2), acc: (handover: app), \
                       rx: (handover: app), net: (handover: app), tx: (handover: app))";

/// Not `express`: zenoh then batches what is queued for one link into one write, which
/// matters for the world's session relaying distributions (32 robots on 2 cores: step p50
/// ≈ 5 ms batched against ≈ 12 ms express).
const EXPRESS: bool = false;

fn zerr(what: &str) -> impl Fn(zenoh::Error) -> crate::Error + '_ {
    move |e| crate::Error::Zenoh {
        what: what.to_string(),
        detail: tidy(&e),
    }
}

/// A zenoh error without the source locations it carries (` at /…/file.rs:61.`).
fn tidy(e: &zenoh::Error) -> String {
    let mut s = e.to_string();
    while let Some(at) = s.find(" at /") {
        let Some(rs) = s[at..].find(".rs:") else {
            break;
        };
        let mut end = at + rs + 4;
        end += s[end..].bytes().take_while(u8::is_ascii_digit).count();
        if s[end..].starts_with('.') {
            end += 1;
        }
        s.replace_range(at..end, "");
    }
    s.trim().to_string()
}

fn key(run_id: &str, rest: &str) -> String {
    format!("murmur/{run_id}/{rest}")
}

/// Bound zenoh's threads (before the first session of the process).
fn limit_threads() {
    if std::env::var_os("ZENOH_RUNTIME").is_none() {
        // Before zenoh starts any thread; no other thread of this process reads the
        // environment.
        std::env::set_var("ZENOH_RUNTIME", RUNTIME);
    }
}

fn config(mode: &str, endpoints: (&str, &str), timeout: Duration) -> Result<Config, crate::Error> {
    let (listen, connect) = endpoints;
    let mut c = Config::default();
    let ms = timeout.as_millis().min(i64::MAX as u128) as i64;
    let sets: [(&str, String); 11] = [
        ("mode", format!("{mode:?}")),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        (
            "listen/endpoints",
            if listen.is_empty() {
                "[]".into()
            } else {
                format!("[{listen:?}]")
            },
        ),
        (
            "connect/endpoints",
            if connect.is_empty() {
                "[]".into()
            } else {
                format!("[{connect:?}]")
            },
        ),
        ("connect/timeout_ms", ms.to_string()),
        (
            "connect/retry",
            "{period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2}".into(),
        ),
        // 128 agents connect at once.
        ("transport/unicast/accept_pending", "4096".into()),
        ("transport/unicast/max_sessions", "4096".into()),
        // A peer that stops reading closes its link after 2 s instead of stalling the other
        // end (never a hang).
        (
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            "2000000".into(),
        ),
        ("adminspace/enabled", "false".into()),
    ];
    for (k, v) in sets {
        c.insert_json5(k, &v)
            .map_err(|e| format!("zenoh: config {k} = {v}: {e}"))?;
    }
    Ok(c)
}

/// A liveliness subscriber on `k` with the tokens already there (history), for `n` robots.
fn watch(
    s: &Session,
    k: String,
    n: usize,
    what: &str,
) -> Result<Subscriber<FifoChannelHandler<Sample>>, crate::Error> {
    s.liveliness()
        .declare_subscriber(k)
        .history(true)
        .with(FifoChannel::new(8 * n + 256))
        .wait()
        .map_err(zerr(what))
}

fn token(s: &Session, k: String, what: &str) -> Result<LivelinessToken, crate::Error> {
    s.liveliness().declare_token(k).wait().map_err(zerr(what))
}

fn robot_of(k: &str) -> Option<u32> {
    k.rsplit('/').next()?.parse().ok()
}

/// The world's end.
pub struct ZenohWorld {
    session: Session,
    run_id: String,
    frame: Publisher<'static>,
    frame_buf: Vec<u32>,
    cmds: Subscriber<FifoChannelHandler<Sample>>,
    stash: VecDeque<Command>,
    alive: Subscriber<FifoChannelHandler<Sample>>,
    /// Each robot whose liveliness token was seen: whether it is there now.
    alive_now: HashMap<u32, bool>,
    /// The shutdown frame went out.
    shut_down: bool,
    dist_sub: Option<Subscriber<FifoChannelHandler<Sample>>>,
    dists: DistCache,
    wait: Wait,
}

impl ZenohWorld {
    /// Listen on `listen` (`tcp/ADDR:PORT`) for run `run_id`'s agents. `realtime`: frames for
    /// an agent whose link is congested are dropped rather than waited for.
    pub fn new(
        run_id: &str,
        listen: &str,
        n_robots: usize,
        wait: Wait,
        realtime: bool,
    ) -> Result<Self, crate::Error> {
        limit_threads();
        let session = zenoh::open(config("peer", (listen, ""), Duration::ZERO)?)
            .wait()
            .map_err(|e| format!("zenoh: cannot listen on {listen}: {}", tidy(&e)))?;
        let frame = session
            .declare_publisher(key(run_id, "frame"))
            .congestion_control(if realtime {
                CongestionControl::Drop
            } else {
                CongestionControl::Block
            })
            .express(EXPRESS)
            .wait()
            .map_err(zerr("frame publisher"))?;
        let cmds = session
            .declare_subscriber(key(run_id, "cmd"))
            .with(FifoChannel::new(8 * n_robots + 256))
            .wait()
            .map_err(zerr("command subscriber"))?;
        let alive = watch(
            &session,
            key(run_id, "alive/*"),
            n_robots,
            "liveliness subscriber",
        )?;
        Ok(Self {
            session,
            run_id: run_id.to_string(),
            frame,
            frame_buf: Vec::new(),
            cmds,
            stash: VecDeque::new(),
            alive,
            alive_now: HashMap::new(),
            shut_down: false,
            dist_sub: None,
            dists: DistCache::default(),
            wait,
        })
    }

    fn note_liveliness(&mut self, s: &Sample) {
        if let Some(i) = robot_of(s.key_expr().as_str()) {
            self.alive_now.insert(i, s.kind() == SampleKind::Put);
        }
    }

    fn absorb_dists(&mut self) -> Result<(), crate::Error> {
        if let Some(sub) = &self.dist_sub {
            while let Some(s) = sub.try_recv().map_err(zerr("receive distribution"))? {
                if let Some(d) = decode::<DistMsg>(&s) {
                    self.dists.insert(d);
                }
            }
        }
        Ok(())
    }
}

fn decode<T: bytemuck::Pod>(s: &Sample) -> Option<T> {
    let b = s.payload().to_bytes();
    (b.len() == std::mem::size_of::<T>()).then(|| bytemuck::pod_read_unaligned(&b))
}

impl Drop for ZenohWorld {
    /// After the shutdown frame, give the agents a moment (up to 1 s) to leave before the
    /// session closes: a real-time agent sends until it reads that frame, and a command that
    /// reaches the session while it undeclares its subscriber is logged by zenoh as an error
    /// (`Received Data for unknown expr_id`). Their liveliness tokens vanish as they go.
    fn drop(&mut self) {
        if self.shut_down {
            let _ = self.dead_agents(&mut Vec::new());
            let deadline = Instant::now() + Duration::from_secs(1);
            while self.alive_now.values().any(|&a| a) {
                let left = deadline.saturating_duration_since(Instant::now());
                match self.alive.recv_timeout(left) {
                    Ok(Some(s)) => self.note_liveliness(&s),
                    _ => break,
                }
            }
        }
        if let Err(e) = self.session.close().wait() {
            tracing::debug!("zenoh: closing the world's session: {}", tidy(&e));
        }
    }
}

impl WorldPort for ZenohWorld {
    fn publish_frame(
        &mut self,
        header: &FrameHeader,
        words: usize,
        fill: &mut dyn FnMut(&mut [u32]),
    ) -> Result<(), crate::Error> {
        let h = fill_frame(header, words, fill, &mut self.frame_buf);
        self.shut_down |= h.shutdown != 0;
        let mut bytes = Vec::with_capacity(std::mem::size_of::<FrameHeader>() + 4 * words);
        bytes.extend_from_slice(bytemuck::bytes_of(&h));
        bytes.extend_from_slice(bytemuck::cast_slice(&self.frame_buf));
        self.frame.put(bytes).wait().map_err(zerr("publish frame"))
    }

    fn try_recv_command(&mut self) -> Result<Option<Command>, crate::Error> {
        if let Some(c) = self.stash.pop_front() {
            return Ok(Some(c));
        }
        while let Some(s) = self.cmds.try_recv().map_err(zerr("receive command"))? {
            if let Some(c) = decode::<Command>(&s) {
                return Ok(Some(c));
            }
        }
        Ok(None)
    }

    fn wait_command(&mut self, _pending: usize, timeout: Duration) -> Result<(), crate::Error> {
        if !self.stash.is_empty() {
            return Ok(());
        }
        if let Wait::SpinThenBlock(spin) = self.wait {
            let until = Instant::now() + spin.min(timeout);
            while Instant::now() < until {
                if let Some(s) = self.cmds.try_recv().map_err(zerr("receive command"))? {
                    self.stash.extend(decode::<Command>(&s));
                    return Ok(());
                }
                std::hint::spin_loop();
            }
        }
        if let Some(s) = self
            .cmds
            .recv_timeout(timeout)
            .map_err(zerr("wait commands"))?
        {
            self.stash.extend(decode::<Command>(&s));
        }
        Ok(())
    }

    /// Agents whose liveliness token vanished (process or link gone) and has not come back.
    fn dead_agents(&mut self, out: &mut Vec<u32>) -> Result<(), crate::Error> {
        while let Some(s) = self.alive.try_recv().map_err(zerr("liveliness"))? {
            self.note_liveliness(&s);
        }
        out.extend(self.alive_now.iter().filter(|(_, &a)| !a).map(|(&i, _)| i));
        Ok(())
    }

    fn read_dist(
        &mut self,
        robot: u32,
        step: Option<u64>,
    ) -> Result<Option<DistMsg>, crate::Error> {
        // An agent puts its distribution before its command on the same link: whatever came
        // with the step's commands is here once they are.
        self.absorb_dists()?;
        Ok(match step {
            Some(k) => self.dists.get(robot, k),
            None => self.dists.latest(robot),
        })
    }

    fn want_dists(&mut self) -> Result<(), crate::Error> {
        if self.dist_sub.is_none() {
            self.dist_sub = Some(
                self.session
                    .declare_subscriber(key(&self.run_id, "agent/*/dist/world"))
                    .with(FifoChannel::new(1 << 16))
                    .wait()
                    .map_err(zerr("distribution subscriber"))?,
            );
        }
        Ok(())
    }
}

/// One robot of the roster: where its mesh session listens and when its process started.
#[derive(Clone, Debug, PartialEq, Eq)]
struct Member {
    start: u64,
    endpoint: String,
}

/// `murmur/{run}/peer/{i}/{start}/{endpoint}` → (i, member).
fn parse_member(run_id: &str, k: &str) -> Option<(u32, Member)> {
    let rest = k.strip_prefix(&key(run_id, "peer/"))?;
    let mut parts = rest.splitn(3, '/');
    let id = parts.next()?.parse().ok()?;
    let start = parts.next()?.parse().ok()?;
    let endpoint = parts.next()?.to_string();
    Some((id, Member { start, endpoint }))
}

/// Apply a roster sample (a robot's token put or deleted) to `roster`; the robot it was
/// about, if any. A killed agent's token may linger beside its restart's: the newer process
/// wins, and a deletion removes a member only if it is the one deleted.
fn note_member(run_id: &str, s: &Sample, roster: &mut BTreeMap<u32, Member>) -> Option<u32> {
    let (i, m) = parse_member(run_id, s.key_expr().as_str())?;
    match s.kind() {
        SampleKind::Put if roster.get(&i).is_none_or(|o| o.start < m.start) => {
            roster.insert(i, m);
        }
        SampleKind::Delete if roster.get(&i) == Some(&m) => {
            roster.remove(&i);
        }
        _ => return None,
    }
    Some(i)
}

/// Peers to connect to: those that started before `me` (by `(start, id)`).
fn earlier_peers(me: (u64, u32), roster: &BTreeMap<u32, Member>) -> Vec<String> {
    roster
        .iter()
        .filter(|(&id, m)| (m.start, id) < me)
        .map(|(_, m)| m.endpoint.clone())
        .collect()
}

/// The address this host uses toward `world` (`tcp/HOST:PORT`): the interface other agents
/// most likely reach it on. No packet is sent (a UDP socket's connect only picks the route).
fn local_address_toward(world: &str) -> Result<std::net::IpAddr, crate::Error> {
    use std::net::{ToSocketAddrs, UdpSocket};
    let hp = world.strip_prefix("tcp/").unwrap_or(world);
    let io = |what: String| move |source| crate::Error::Io { what, source };
    let to = hp
        .to_socket_addrs()
        .map_err(io(format!("zenoh: resolve {world}")))?
        .next()
        .ok_or_else(|| crate::error::failed!("zenoh: {world} resolves to no address"))?;
    let any = if to.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" };
    let s = UdpSocket::bind(any).map_err(io("zenoh: local address".into()))?;
    s.connect(to)
        .map_err(io(format!("zenoh: no route to {world}")))?;
    Ok(s.local_addr()
        .map_err(io("zenoh: local address".into()))?
        .ip())
}

/// `listen` (`tcp/HOST:PORT`, default `tcp/<address toward the world>:0`), with a free port in
/// place of port 0 and the listener that holds it: kept until the mesh session binds the
/// port, so that no other agent starting meanwhile is given the same one (128 agents binding
/// port 0 and letting go did collide).
fn mesh_endpoint(
    listen: Option<&str>,
    world: &str,
) -> Result<(String, Option<std::net::TcpListener>), crate::Error> {
    let (host, port) = match listen {
        Some(l) => {
            let (h, p) = l
                .strip_prefix("tcp/")
                .and_then(|hp| hp.rsplit_once(':'))
                .ok_or_else(|| {
                    crate::error::failed!("zenoh: --peer-listen `{l}`: expected tcp/ADDR:PORT")
                })?;
            let port: u16 = p
                .parse()
                .map_err(|_| crate::error::failed!("zenoh: --peer-listen `{l}`: bad port `{p}`"))?;
            (h.trim_matches(['[', ']']).to_string(), port)
        }
        None => (local_address_toward(world)?.to_string(), 0),
    };
    let ip: std::net::IpAddr = host.parse().map_err(|_| {
        crate::error::failed!("zenoh: --peer-listen host `{host}`: expected an IP address")
    })?;
    let (port, held) = if port != 0 {
        (port, None)
    } else {
        let l = std::net::TcpListener::bind((ip, 0))
            .and_then(|l| Ok((l.local_addr()?.port(), l)))
            .map_err(|source| crate::Error::Io {
                what: format!("zenoh: no free port on {ip} for the agents' mesh"),
                source,
            })?;
        (l.0, Some(l.1))
    };
    Ok((format!("tcp/{}", std::net::SocketAddr::new(ip, port)), held))
}

/// The mesh session's configuration: a peer listening on `listen`, connecting to `connect`,
/// with small link buffers (an agent has a link to every other agent; a distribution is 544
/// bytes).
fn mesh_config(
    listen: &str,
    connect: &[String],
    timeout: Duration,
) -> Result<Config, crate::Error> {
    let mut c = config("peer", (listen, ""), timeout)?;
    let endpoints = serde_json::to_string(connect).expect("strings");
    let sets: [(&str, String); 6] = [
        ("connect/endpoints", endpoints),
        // In the background, retrying: an endpoint that does not answer (a killed agent's,
        // still in the roster) must not hold up the others; the wait for mesh tokens in
        // `ZenohAgent::new` says who is linked.
        ("connect/exit_on_failure", "false".into()),
        // Nor wait at open for those connects (zenoh's default start delay is 500 ms).
        ("scouting/delay", "0".into()),
        ("transport/link/tx/batch_size", "8192".into()),
        ("transport/link/rx/buffer_size", "16384".into()),
        (
            "transport/link/tx/queue/size",
            "{control: 1, real_time: 1, interactive_high: 1, interactive_low: 1, data_high: 1, \
             data: 4, data_low: 1, background: 1}"
                .into(),
        ),
    ];
    for (k, v) in sets {
        c.insert_json5(k, &v)
            .map_err(|e| format!("zenoh: config {k} = {v}: {e}"))?;
    }
    Ok(c)
}

/// An agent's end.
pub struct ZenohAgent {
    /// Client of the world's session: frames, commands, liveliness, recorded distributions.
    _session: Session,
    /// This agent's peer session: distributions to and from the other agents.
    mesh: Session,
    run_id: String,
    id: u32,
    frames: Subscriber<RingChannelHandler<Sample>>,
    dists: Subscriber<FifoChannelHandler<Sample>>,
    cmd: Publisher<'static>,
    to_world: Publisher<'static>,
    to_peers: HashMap<u32, Publisher<'static>>,
    _tokens: [LivelinessToken; 3],
    cache: DistCache,
    last_step: Option<u64>,
    words: Vec<u32>,
    /// Robots marked failed in the newest frame (their distribution is not waited for).
    failed: Vec<bool>,
    /// The first step of this agent's current run of frames that do not mark it failed (it
    /// said hello, or hello again after a restart, before the world published that frame).
    joined: Option<u64>,
    /// How long `read_dist` waits for a distribution that is on its way.
    dist_timeout: Duration,
    /// Distributions waited for in vain (logged once).
    late: u64,
    wait: Wait,
}

impl ZenohAgent {
    /// Join run `run_id` of `n` robots as robot `id` through the world at `connect`
    /// (`tcp/ADDR:PORT`), with its mesh listening on `peer_listen` (default: this host's
    /// address toward the world, a free port), trying for up to `timeout`.
    pub fn new(
        run_id: &str,
        id: u32,
        n: usize,
        connect: &str,
        peer_listen: Option<&str>,
        timeout: Duration,
        wait: Wait,
    ) -> Result<Self, crate::Error> {
        limit_threads();
        let (endpoint, held) = mesh_endpoint(peer_listen, connect)?;
        let session = zenoh::open(config("client", ("", connect), timeout)?)
            .wait()
            .map_err(|e| {
                format!(
                    "zenoh: robot {id}: cannot reach the world at {connect} within {:.1} s ({})",
                    timeout.as_secs_f64(),
                    tidy(&e)
                )
            })?;
        let frames = session
            .declare_subscriber(key(run_id, "frame"))
            .with(RingChannel::new(1))
            .wait()
            .map_err(zerr("frame subscriber"))?;
        let publisher = |s: &Session, k: String| {
            s.declare_publisher(k)
                .congestion_control(CongestionControl::Block)
                .express(EXPRESS)
                .wait()
                .map_err(zerr("publisher"))
        };
        let cmd = publisher(&session, key(run_id, "cmd"))?;
        let to_world = publisher(&session, key(run_id, &format!("agent/{id}/dist/world")))?;
        let alive = token(
            &session,
            key(run_id, &format!("alive/{id}")),
            "liveliness token",
        )?;

        // The roster: every agent's mesh endpoint, announced through the world.
        let start = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let roster_sub = watch(&session, key(run_id, "peer/**"), n, "roster subscriber")?;
        let member = format!("peer/{id}/{start}/{endpoint}");
        let announce = token(&session, key(run_id, &member), "roster token")?;
        let deadline = Instant::now() + timeout;
        let mut roster = BTreeMap::new();
        while roster.len() < n {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(s) = roster_sub.recv_timeout(left).map_err(zerr("roster"))? else {
                break;
            };
            note_member(run_id, &s, &mut roster);
        }
        roster.remove(&id);
        if roster.len() + 1 < n {
            tracing::warn!(
                robot = id,
                "zenoh: {} of the other {} robots announced themselves within {:.1} s; \
                 meshing with those",
                roster.len(),
                n - 1,
                timeout.as_secs_f64()
            );
        }

        // The mesh: listen, connect to the robots that started before this one.
        let earlier = earlier_peers((start, id), &roster);
        drop(held);
        let mesh = zenoh::open(mesh_config(&endpoint, &earlier, timeout)?)
            .wait()
            .map_err(|e| {
                format!(
                    "zenoh: robot {id}: cannot open its mesh on {endpoint} to {} earlier robot(s) \
                     within {:.1} s ({})",
                    earlier.len(),
                    timeout.as_secs_f64(),
                    tidy(&e)
                )
            })?;
        let dists = mesh
            .declare_subscriber(key(run_id, &format!("agent/{id}/dist/*")))
            .with(FifoChannel::new(4096))
            .wait()
            .map_err(zerr("distribution subscriber"))?;
        let linked = watch(&mesh, key(run_id, "mesh/*"), n, "mesh subscriber")?;
        // After the subscriber: a robot that sees this token knows the subscription.
        let mesh_token = token(&mesh, key(run_id, &format!("mesh/{id}")), "mesh token")?;
        // Wait for the mesh token of every robot of the roster; a member whose process is
        // gone (its roster token vanished: a killed agent's, seen before its restart's) is
        // not waited for, and its restart, which starts later, connects to this one.
        let mut linked_ids = HashSet::new();
        loop {
            while let Some(s) = roster_sub.try_recv().map_err(zerr("roster"))? {
                note_member(run_id, &s, &mut roster);
            }
            roster.remove(&id);
            let missing: Vec<u32> = roster
                .keys()
                .filter(|i| !linked_ids.contains(*i))
                .copied()
                .collect();
            if missing.is_empty() {
                break;
            }
            let left = deadline
                .saturating_duration_since(Instant::now())
                .min(Duration::from_millis(20));
            let Some(s) = linked.recv_timeout(left).map_err(zerr("mesh"))? else {
                if Instant::now() < deadline {
                    continue;
                }
                return Err(crate::error::failed!(
                    "zenoh: robot {id}: no direct link to robot(s) {missing:?} within {:.1} s \
                     (is their --peer-listen address reachable from here?)",
                    timeout.as_secs_f64()
                ));
            };
            if let Some(i) = robot_of(s.key_expr().as_str()) {
                if s.kind() == SampleKind::Put {
                    linked_ids.insert(i);
                } else {
                    linked_ids.remove(&i);
                }
            }
        }
        tracing::debug!(robot = id, peers = roster.len(), %endpoint, "zenoh mesh ready");
        Ok(Self {
            _session: session,
            mesh,
            run_id: run_id.to_string(),
            id,
            frames,
            dists,
            cmd,
            to_world,
            to_peers: HashMap::new(),
            _tokens: [alive, announce, mesh_token],
            cache: DistCache::default(),
            last_step: None,
            words: Vec::new(),
            failed: Vec::new(),
            joined: None,
            dist_timeout: timeout,
            late: 0,
            wait,
        })
    }

    fn absorb(&mut self) -> Result<(), crate::Error> {
        while let Some(s) = self
            .dists
            .try_recv()
            .map_err(zerr("receive distribution"))?
        {
            if let Some(d) = decode::<DistMsg>(&s) {
                self.cache.insert(d);
            }
        }
        Ok(())
    }

    fn peer(&mut self, p: u32) -> Result<&Publisher<'static>, crate::Error> {
        if !self.to_peers.contains_key(&p) {
            if self.to_peers.len() > 256 {
                self.to_peers.clear();
            }
            let k = key(&self.run_id, &format!("agent/{p}/dist/{}", self.id));
            let publisher = self
                .mesh
                .declare_publisher(k)
                .congestion_control(CongestionControl::Block)
                .express(EXPRESS)
                .wait()
                .map_err(zerr("distribution publisher"))?;
            self.to_peers.insert(p, publisher);
        }
        Ok(&self.to_peers[&p])
    }
}

impl Drop for ZenohAgent {
    /// Close the sessions before their subscribers are undeclared one by one: a subscriber
    /// undeclared while its peers still send (real time: they do not wait for anyone) gets
    /// their data for an expression id it has forgotten, which zenoh logs as an error
    /// (`Received Data for unknown expr_id`). A closed session takes no more data.
    fn drop(&mut self) {
        for s in [&self.mesh, &self._session] {
            if let Err(e) = s.close().wait() {
                tracing::debug!(robot = self.id, "zenoh: closing a session: {}", tidy(&e));
            }
        }
    }
}

impl AgentPort for ZenohAgent {
    fn recv_frame(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&FrameHeader, &[u32]),
    ) -> Result<bool, crate::Error> {
        let clock = RecvClock::start(timeout, self.wait);
        let hsize = std::mem::size_of::<FrameHeader>();
        loop {
            let sample = match clock.next() {
                Next::Poll => self.frames.try_recv().map_err(zerr("receive frame"))?,
                Next::Sleep(d) => self.frames.recv_timeout(d).map_err(zerr("receive frame"))?,
                // Past the deadline (at once for a zero timeout): what is there already.
                Next::TimedOut => match self.frames.try_recv().map_err(zerr("receive frame"))? {
                    Some(s) => Some(s),
                    None => return Ok(false),
                },
            };
            let Some(s) = sample else {
                continue;
            };
            let b = s.payload().to_bytes();
            if b.len() < hsize || !(b.len() - hsize).is_multiple_of(4) {
                return Err(crate::error::failed!(
                    "zenoh: bad frame of {} bytes",
                    b.len()
                ));
            }
            let h: FrameHeader = bytemuck::pod_read_unaligned(&b[..hsize]);
            if self.last_step.is_none_or(|s| h.step > s) || h.shutdown != 0 {
                self.last_step = Some(h.step);
                self.words.clear();
                self.words.extend(
                    b[hsize..]
                        .chunks_exact(4)
                        .map(|c| u32::from_ne_bytes(c.try_into().expect("4 bytes"))),
                );
                self.failed.clear();
                let layout = FrameLayout::new(h.n_robots as usize, h.n_flocks as usize);
                if let Ok(view) = layout.view(&self.words) {
                    let failed = murmur_world::observation::STATUS_FAILED;
                    self.failed
                        .extend(view.status.iter().map(|s| s & failed != 0));
                }
                match self.failed.get(self.id as usize) {
                    Some(false) => {
                        self.joined.get_or_insert(h.step);
                    }
                    _ => self.joined = None,
                }
                self.cache.prune();
                f(&h, &self.words);
                return Ok(true);
            }
        }
    }

    fn publish_dist(&mut self, msg: &DistMsg, peers: &[u32]) -> Result<(), crate::Error> {
        let bytes = bytemuck::bytes_of(msg);
        for &p in peers {
            self.peer(p)?
                .put(bytes.to_vec())
                .wait()
                .map_err(zerr("publish distribution"))?;
        }
        // Recording: only while the world subscribes.
        if self
            .to_world
            .matching_status()
            .wait()
            .map_err(zerr("matching status"))?
            .matching()
        {
            self.to_world
                .put(bytes.to_vec())
                .wait()
                .map_err(zerr("publish distribution"))?;
        }
        Ok(())
    }

    /// Lock-step: the distribution was sent before the frame that asks for it existed (see
    /// the module's ordering argument), so wait for it unless the frame marks its robot
    /// failed.
    fn read_dist(&mut self, peer: u32, step: u64) -> Result<Option<DistMsg>, crate::Error> {
        self.absorb()?;
        if let Some(d) = self.cache.get(peer, step) {
            return Ok(Some(d));
        }
        // Not waited for: a robot failed now (it may have died before sending), or a step
        // before this agent (re)joined (pushed before its subscription was known).
        let failed = self.failed.get(peer as usize).copied().unwrap_or(true);
        if failed || self.joined.is_none_or(|j| step < j) {
            return Ok(None);
        }
        let deadline = Instant::now() + self.dist_timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(s) = self
                .dists
                .recv_timeout(left)
                .map_err(zerr("wait distribution"))?
            else {
                self.late += 1;
                if self.late == 1 {
                    tracing::warn!(
                        robot = self.id,
                        peer,
                        step,
                        "zenoh: no distribution from robot {peer} of step {step} within {:.1} s",
                        self.dist_timeout.as_secs_f64()
                    );
                }
                return Ok(None);
            };
            if let Some(d) = decode::<DistMsg>(&s) {
                self.cache.insert(d);
                if let Some(d) = self.cache.get(peer, step) {
                    return Ok(Some(d));
                }
            }
        }
    }

    fn read_latest_dist(&mut self, peer: u32) -> Result<Option<DistMsg>, crate::Error> {
        self.absorb()?;
        Ok(self.cache.latest(peer))
    }

    fn send_command(&mut self, cmd: &Command) -> Result<(), crate::Error> {
        let mut c = *cmd;
        c.sent_ns = crate::clock::monotonic_ns();
        self.cmd
            .put(bytemuck::bytes_of(&c).to_vec())
            .wait()
            .map_err(zerr("send command"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn of_every_pair_of_robots_exactly_one_connects_to_the_other() {
        let ep = |i: u32| format!("tcp/10.0.0.{i}:7000");
        // Robots 0..4; 3 started first, 1 and 2 at the same instant (the id decides).
        let starts = [20u64, 10, 10, 5];
        let roster: BTreeMap<u32, Member> = (0..4)
            .map(|i| {
                let m = Member {
                    start: starts[i as usize],
                    endpoint: ep(i),
                };
                (i, m)
            })
            .collect();
        let mut links = HashSet::new();
        for (&i, m) in &roster {
            let mut others = roster.clone();
            others.remove(&i);
            for e in earlier_peers((m.start, i), &others) {
                let j = (0..4).find(|&j| ep(j) == e).expect("a roster endpoint");
                assert!(
                    links.insert((i.min(j), i.max(j))),
                    "{i} and {j} both connect"
                );
            }
        }
        assert_eq!(links.len(), 6, "every pair linked: {links:?}");
        assert_eq!(earlier_peers((5, 3), &roster), Vec::<String>::new());
    }

    #[test]
    fn a_roster_token_names_its_robot_start_and_endpoint() {
        let k = "murmur/r-1/peer/7/1700000000000000000/tcp/[::1]:40123";
        let (id, m) = parse_member("r-1", k).unwrap();
        assert_eq!(
            (id, m.start, m.endpoint.as_str()),
            (7, 1_700_000_000_000_000_000, "tcp/[::1]:40123")
        );
        assert_eq!(parse_member("r-2", k), None);
        assert_eq!(parse_member("r-1", "murmur/r-1/peer/x/1/tcp/a:1"), None);
    }

    #[test]
    fn a_mesh_endpoint_gets_a_free_port_for_port_zero() {
        let (e, held) = mesh_endpoint(Some("tcp/127.0.0.1:0"), "tcp/127.0.0.1:7447").unwrap();
        assert!(held.is_some());
        let port: u16 = e.rsplit_once(':').unwrap().1.parse().unwrap();
        assert!(e.starts_with("tcp/127.0.0.1:") && port != 0, "{e}");
        assert_eq!(
            mesh_endpoint(None, "tcp/127.0.0.1:7447").unwrap().0[..14],
            *"tcp/127.0.0.1:"
        );
        assert_eq!(
            mesh_endpoint(Some("tcp/127.0.0.1:9000"), "tcp/127.0.0.1:7447")
                .unwrap()
                .0,
            "tcp/127.0.0.1:9000"
        );
        let e = mesh_endpoint(Some("tcp/host:1"), "tcp/127.0.0.1:7447").unwrap_err();
        assert!(e.to_string().contains("expected an IP address"), "{e}");
    }
}
