//! The Zenoh transport: the swarm across machines (TCP), same topology as iceoryx2.
//!
//! Key expressions, all under the run id (the iceoryx2 service names, as zenoh keys):
//! - `murmur/{run}/frame`: the world's frame, [`FrameHeader`] bytes + the `[u32]` payload
//!   words. Agents keep only the newest (a ring of one).
//! - `murmur/{run}/cmd`: every agent's [`Command`] (hellos included), to the world.
//! - `murmur/{run}/agent/{j}/dist/{i}`: agent i's [`DistMsg`] pushed to robot j (one of i's
//!   `peers`, like uds); agent j subscribes `murmur/{run}/agent/{j}/dist/*`. The world, when it
//!   records, subscribes `murmur/{run}/agent/*/dist/world`, which agents put to only while
//!   somebody subscribes.
//! - `murmur/{run}/alive/{i}`: agent i's liveliness token; the world's liveliness subscriber
//!   sees it vanish when the agent's process or link dies (`dead_agents`).
//!
//! Topology: the world is a zenoh peer that listens (`--listen tcp/ADDR:PORT`); agents are
//! zenoh clients of it (`--connect`), so the world's session routes the distributions between
//! agents. That makes lock-step deterministic without waiting on anything: agent i puts its
//! distribution of step k before its command, both on its one link to the world; the world's
//! session forwards the distribution (to j's link) before it hands the command to the world
//! loop, which publishes frame k+1 on j's link only after every command of step k. All messages
//! are reliable, of one priority and `Block` congestion control, so each link is FIFO and j has
//! i's distribution of step k before frame k+1. It also means an agent needs to reach only
//! the world (one address, no ports of its own), and N links instead of N² at 128 robots.
//! No shared memory: every message is copied (through the kernel's TCP stack) like uds.

use super::{fill_frame, AgentPort, DistCache, Next, RecvClock, Wait, WorldPort};
use crate::msg::{Command, DistMsg, FrameHeader};
use std::collections::{HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Config, Session, Wait as _};

/// Zenoh's runtime threads per process unless `ZENOH_RUNTIME` says otherwise: one worker for
/// the network, one for everything else (128 agent processes share 2 cores).
const RUNTIME: &str = "(app: (worker_threads: 1, max_blocking_threads: 2), acc: (handover: app), \
                       rx: (worker_threads: 1, max_blocking_threads: 2), net: (handover: app), \
                       tx: (handover: app))";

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
    dead: HashSet<u32>,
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
        let alive = session
            .liveliness()
            .declare_subscriber(key(run_id, "alive/*"))
            .history(true)
            .with(FifoChannel::new(8 * n_robots + 256))
            .wait()
            .map_err(zerr("liveliness subscriber"))?;
        Ok(Self {
            session,
            run_id: run_id.to_string(),
            frame,
            frame_buf: Vec::new(),
            cmds,
            stash: VecDeque::new(),
            alive,
            dead: HashSet::new(),
            dist_sub: None,
            dists: DistCache::default(),
            wait,
        })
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

impl WorldPort for ZenohWorld {
    fn publish_frame(
        &mut self,
        header: &FrameHeader,
        words: usize,
        fill: &mut dyn FnMut(&mut [u32]),
    ) -> Result<(), crate::Error> {
        let h = fill_frame(header, words, fill, &mut self.frame_buf);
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
            if let Some(i) = robot_of(s.key_expr().as_str()) {
                match s.kind() {
                    SampleKind::Put => self.dead.remove(&i),
                    SampleKind::Delete => self.dead.insert(i),
                };
            }
        }
        out.extend(self.dead.iter().copied());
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

/// An agent's end.
pub struct ZenohAgent {
    session: Session,
    run_id: String,
    id: u32,
    frames: Subscriber<RingChannelHandler<Sample>>,
    dists: Subscriber<FifoChannelHandler<Sample>>,
    cmd: Publisher<'static>,
    to_world: Publisher<'static>,
    to_peers: HashMap<u32, Publisher<'static>>,
    _alive: LivelinessToken,
    cache: DistCache,
    last_step: Option<u64>,
    words: Vec<u32>,
    wait: Wait,
}

impl ZenohAgent {
    /// Join run `run_id` as robot `id` through the world at `connect` (`tcp/ADDR:PORT`),
    /// trying for up to `timeout`.
    pub fn new(
        run_id: &str,
        id: u32,
        connect: &str,
        timeout: Duration,
        wait: Wait,
    ) -> Result<Self, crate::Error> {
        limit_threads();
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
        let dists = session
            .declare_subscriber(key(run_id, &format!("agent/{id}/dist/*")))
            .with(FifoChannel::new(4096))
            .wait()
            .map_err(zerr("distribution subscriber"))?;
        let publisher = |k: String| {
            session
                .declare_publisher(k)
                .congestion_control(CongestionControl::Block)
                .express(EXPRESS)
                .wait()
                .map_err(zerr("publisher"))
        };
        let cmd = publisher(key(run_id, "cmd"))?;
        let to_world = publisher(key(run_id, &format!("agent/{id}/dist/world")))?;
        let alive = session
            .liveliness()
            .declare_token(key(run_id, &format!("alive/{id}")))
            .wait()
            .map_err(zerr("liveliness token"))?;
        Ok(Self {
            session,
            run_id: run_id.to_string(),
            id,
            frames,
            dists,
            cmd,
            to_world,
            to_peers: HashMap::new(),
            _alive: alive,
            cache: DistCache::default(),
            last_step: None,
            words: Vec::new(),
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
                .session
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

    fn read_dist(&mut self, peer: u32, step: u64) -> Result<Option<DistMsg>, crate::Error> {
        self.absorb()?;
        Ok(self.cache.get(peer, step))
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
