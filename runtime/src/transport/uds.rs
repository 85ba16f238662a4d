//! The copying baseline: Unix datagram sockets and bincode, same topology as iceoryx2.
//!
//! Every node binds `<dir>/world.sock` or `<dir>/agent-<i>.sock`. The world encodes each frame
//! once and sends it to every agent (N kernel copies in, N out: the cost grows as N², which
//! is the point of the comparison). Agents push their distribution to every robot that can
//! be their neighbour at the next step, and send their command to the world.
//!
//! Sockets are non-blocking. Linux queues only `net.unix.max_dgram_qlen` (often 10)
//! datagrams per socket, so a sender that finds a queue full drains its own socket while it
//! retries: no two nodes can wait on each other forever.

use super::{fill_frame, AgentPort, DistCache, Next, RecvClock, Wait, WorldPort};
use crate::msg::{Command, DistMsg, FrameHeader};
use crate::runs::uds_dir as dir;
use bincode::{Decode, Encode};
use std::collections::VecDeque;
use std::io::ErrorKind;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Largest datagram we send or accept (a frame of 1024 robots is ≈ 150 KB).
const MAX_DATAGRAM: usize = 1 << 20;

#[derive(Encode, Decode)]
#[allow(clippy::large_enum_variant)] // decoded one at a time, never stored in bulk
enum Wire {
    Frame(FrameHeader, Vec<u32>),
    Dist(DistMsg),
    Cmd(Command),
    /// The world checking that an agent's socket is still bound (ignored by agents).
    Ping,
    /// World → agents, before the first frame of a run that records (and again when an
    /// agent rejoins): send your distributions to the world too.
    WantDists,
}

fn cfg() -> impl bincode::config::Config {
    bincode::config::standard().with_fixed_int_encoding()
}

fn agent_path(dir: &Path, id: u32) -> PathBuf {
    dir.join(format!("agent-{id}.sock"))
}

fn world_path(dir: &Path) -> PathBuf {
    dir.join("world.sock")
}

fn bind(path: &Path) -> Result<UnixDatagram, crate::Error> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)
            .map_err(|e| crate::Error::io(format!("uds: create {}", d.display()), e))?;
    }
    let _ = std::fs::remove_file(path);
    let s = UnixDatagram::bind(path)
        .map_err(|e| crate::Error::io(format!("uds: bind {}", path.display()), e))?;
    s.set_nonblocking(true)
        .map_err(|e| crate::Error::io("uds: non-blocking", e))?;
    set_buffers(&s);
    Ok(s)
}

/// Ask for 4 MiB socket buffers (capped by net.core.{r,w}mem_max).
fn set_buffers(s: &UnixDatagram) {
    use std::os::fd::AsRawFd;
    let size: libc::c_int = 4 << 20;
    for opt in [libc::SO_SNDBUF, libc::SO_RCVBUF] {
        // SAFETY: valid fd and a c_int option value of the right size.
        unsafe {
            libc::setsockopt(
                s.as_raw_fd(),
                libc::SOL_SOCKET,
                opt,
                &size as *const _ as *const libc::c_void,
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
    }
}

/// Wait until `s` is readable or `timeout` passes.
fn poll_readable(s: &UnixDatagram, timeout: Duration) {
    use std::os::fd::AsRawFd;
    let mut fd = libc::pollfd {
        fd: s.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
    // SAFETY: one valid pollfd.
    unsafe { libc::poll(&mut fd, 1, ms.max(if timeout.is_zero() { 0 } else { 1 })) };
}

/// A node's socket with its receive buffer.
struct Socket {
    sock: UnixDatagram,
    buf: Vec<u8>,
}

impl Socket {
    fn new(sock: UnixDatagram) -> Self {
        Self {
            sock,
            buf: vec![0; MAX_DATAGRAM],
        }
    }

    /// One datagram if there is one.
    fn try_recv(&mut self) -> Result<Option<Wire>, crate::Error> {
        match self.sock.recv(&mut self.buf) {
            Ok(n) => bincode::decode_from_slice(&self.buf[..n], cfg())
                .map(|(w, _)| Some(w))
                .map_err(|e| crate::Error::Protocol(format!("uds: bad datagram: {e}"))),
            Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
            Err(e) => Err(crate::Error::io("uds: recv", e)),
        }
    }

    /// Send, draining our own socket into `stash` while the peer's queue is full. Returns
    /// false if the socket file is there but nobody is bound to it any more (its process
    /// died).
    fn send(
        &mut self,
        bytes: &[u8],
        to: &Path,
        drop_if_full: bool,
        stash: &mut dyn FnMut(Wire),
    ) -> Result<bool, crate::Error> {
        let give_up = Instant::now() + Duration::from_secs(10);
        loop {
            match self.sock.send_to(bytes, to) {
                Ok(_) => return Ok(true),
                Err(e) if e.kind() == ErrorKind::WouldBlock && drop_if_full => return Ok(true),
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    while let Some(w) = self.try_recv()? {
                        stash(w);
                    }
                    if Instant::now() > give_up {
                        return Err(crate::error::failed!(
                            "uds: {} stayed full for 10 s",
                            to.display()
                        ));
                    }
                    std::thread::yield_now();
                }
                // Nobody bound there (yet, or any more): like a publisher without
                // subscribers, the datagram is lost. Hellos are repeated, and a missing
                // world shows up as the agent's frame timeout.
                Err(e) if e.kind() == ErrorKind::NotFound => return Ok(true),
                Err(e) if e.kind() == ErrorKind::ConnectionRefused => return Ok(false),
                Err(e) => {
                    return Err(crate::Error::io(
                        format!("uds: send to {}", to.display()),
                        e,
                    ))
                }
            }
        }
    }
}

/// The world's end.
pub struct UdsWorld {
    socket: Socket,
    agents: Vec<PathBuf>,
    commands: VecDeque<Command>,
    frame_buf: Vec<u32>,
    wait: Wait,
    drop_frames: bool,
    /// Recording: distributions the agents sent (`Some(announced)` once asked for).
    want_dists: Option<bool>,
    dists: DistCache,
}

impl UdsWorld {
    /// Real time: a frame for an agent whose queue is full is dropped rather than waited
    /// for. Linux queues only `net.unix.max_dgram_qlen` datagrams per socket (often 10), so
    /// at 120 Hz an agent reading at 10 Hz sees frames up to ~80 ms old: a limit of this
    /// transport, not of the runtime.
    pub fn drop_frames_when_full(&mut self, drop: bool) {
        self.drop_frames = drop;
    }

    pub fn new(run_id: &str, n_robots: usize, wait: Wait) -> Result<Self, crate::Error> {
        let d = dir(run_id);
        let socket = Socket::new(bind(&world_path(&d))?);
        let agents = (0..n_robots as u32).map(|i| agent_path(&d, i)).collect();
        Ok(Self {
            socket,
            agents,
            commands: VecDeque::new(),
            frame_buf: Vec::new(),
            wait,
            drop_frames: false,
            want_dists: None,
            dists: DistCache::default(),
        })
    }
}

impl WorldPort for UdsWorld {
    fn publish_frame(
        &mut self,
        header: &FrameHeader,
        words: usize,
        fill: &mut dyn FnMut(&mut [u32]),
    ) -> Result<(), crate::Error> {
        let h = fill_frame(header, words, fill, &mut self.frame_buf);
        let bytes =
            bincode::encode_to_vec(Wire::Frame(h, std::mem::take(&mut self.frame_buf)), cfg())
                .map_err(|e| format!("uds: encode frame: {e}"))?;
        let commands = &mut self.commands;
        let dists = &mut self.dists;
        let mut stash = |w: Wire| match w {
            Wire::Cmd(c) => commands.push_back(c),
            Wire::Dist(d) => dists.insert(d),
            _ => {}
        };
        if self.want_dists == Some(false) {
            let ask = bincode::encode_to_vec(Wire::WantDists, cfg())
                .map_err(|e| format!("uds: encode: {e}"))?;
            for path in &self.agents {
                self.socket.send(&ask, path, false, &mut stash)?;
            }
            self.want_dists = Some(true);
        }
        for path in &self.agents {
            self.socket
                .send(&bytes, path, self.drop_frames, &mut stash)?;
        }
        Ok(())
    }

    /// Agents whose socket refuses a ping: the file is there, the process is not.
    fn dead_agents(&mut self, out: &mut Vec<u32>) -> Result<(), crate::Error> {
        let ping = bincode::encode_to_vec(Wire::Ping, cfg())
            .map_err(|e| format!("uds: encode ping: {e}"))?;
        let commands = &mut self.commands;
        let mut stash = |w: Wire| {
            if let Wire::Cmd(c) = w {
                commands.push_back(c);
            }
        };
        for (i, path) in self.agents.iter().enumerate() {
            // A full queue means a live (if slow) agent: do not wait on it.
            if !self.socket.send(&ping, path, true, &mut stash)? {
                out.push(i as u32);
            }
        }
        Ok(())
    }

    fn try_recv_command(&mut self) -> Result<Option<Command>, crate::Error> {
        if let Some(c) = self.commands.pop_front() {
            return Ok(Some(c));
        }
        while let Some(w) = self.socket.try_recv()? {
            match w {
                Wire::Cmd(c) => return Ok(Some(c)),
                Wire::Dist(d) => self.dists.insert(d),
                _ => {}
            }
        }
        Ok(None)
    }

    fn wait_command(&mut self, _pending: usize, timeout: Duration) -> Result<(), crate::Error> {
        if !self.commands.is_empty() {
            return Ok(());
        }
        if let Wait::SpinThenBlock(spin) = self.wait {
            let until = Instant::now() + spin.min(timeout);
            while Instant::now() < until {
                if let Some(w) = self.socket.try_recv()? {
                    match w {
                        Wire::Cmd(c) => self.commands.push_back(c),
                        Wire::Dist(d) => self.dists.insert(d),
                        _ => {}
                    }
                    return Ok(());
                }
            }
        }
        poll_readable(&self.socket.sock, timeout);
        Ok(())
    }

    fn read_dist(
        &mut self,
        robot: u32,
        step: Option<u64>,
    ) -> Result<Option<DistMsg>, crate::Error> {
        // The agent sent its distribution before its command, on the same socket pair:
        // whatever came with the step's commands is here once they are.
        while let Some(w) = self.socket.try_recv()? {
            match w {
                Wire::Cmd(c) => self.commands.push_back(c),
                Wire::Dist(d) => self.dists.insert(d),
                _ => {}
            }
        }
        Ok(match step {
            Some(k) => self.dists.get(robot, k),
            None => self.dists.latest(robot),
        })
    }

    /// Announced with the next frame (again after a restart: the new agent must hear it).
    fn want_dists(&mut self) -> Result<(), crate::Error> {
        self.want_dists = Some(false);
        Ok(())
    }
}

/// An agent's end.
pub struct UdsAgent {
    socket: Socket,
    dir: PathBuf,
    world: PathBuf,
    cache: DistCache,
    pending_frame: Option<(FrameHeader, Vec<u32>)>,
    last_step: Option<u64>,
    wait: Wait,
    /// The world records: send distributions to it too.
    dists_to_world: bool,
}

impl UdsAgent {
    pub fn new(run_id: &str, id: u32, wait: Wait) -> Result<Self, crate::Error> {
        let d = dir(run_id);
        let socket = Socket::new(bind(&agent_path(&d, id))?);
        Ok(Self {
            socket,
            world: world_path(&d),
            dir: d,
            cache: DistCache::default(),
            pending_frame: None,
            last_step: None,
            wait,
            dists_to_world: false,
        })
    }

    fn absorb(&mut self, w: Wire) {
        match w {
            Wire::Frame(h, words) => self.pending_frame = Some((h, words)),
            Wire::Dist(d) => self.cache.insert(d),
            Wire::Cmd(_) | Wire::Ping => {}
            Wire::WantDists => self.dists_to_world = true,
        }
    }

    fn send(&mut self, bytes: &[u8], to: &Path) -> Result<(), crate::Error> {
        let mut stashed = Vec::new();
        let r = self.socket.send(bytes, to, false, &mut |w| stashed.push(w));
        for w in stashed {
            self.absorb(w);
        }
        r.map(|_| ())
    }
}

impl AgentPort for UdsAgent {
    fn recv_frame(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&FrameHeader, &[u32]),
    ) -> Result<bool, crate::Error> {
        let clock = RecvClock::start(timeout, self.wait);
        loop {
            while let Some(w) = self.socket.try_recv()? {
                self.absorb(w);
            }
            if let Some((h, words)) = self.pending_frame.take() {
                if self.last_step.is_none_or(|s| h.step > s) || h.shutdown != 0 {
                    self.last_step = Some(h.step);
                    self.cache.prune();
                    f(&h, &words);
                    return Ok(true);
                }
            }
            match clock.next() {
                Next::TimedOut => return Ok(false),
                Next::Poll => {}
                Next::Sleep(d) => poll_readable(&self.socket.sock, d),
            }
        }
    }

    fn publish_dist(&mut self, msg: &DistMsg, peers: &[u32]) -> Result<(), crate::Error> {
        let bytes = bincode::encode_to_vec(Wire::Dist(*msg), cfg())
            .map_err(|e| format!("uds: encode: {e}"))?;
        for &p in peers {
            let to = agent_path(&self.dir, p);
            self.send(&bytes, &to)?;
        }
        if self.dists_to_world {
            let to = self.world.clone();
            self.send(&bytes, &to)?;
        }
        Ok(())
    }

    fn read_dist(&mut self, peer: u32, step: u64) -> Result<Option<DistMsg>, crate::Error> {
        while let Some(w) = self.socket.try_recv()? {
            self.absorb(w);
        }
        Ok(self.cache.get(peer, step))
    }

    fn read_latest_dist(&mut self, peer: u32) -> Result<Option<DistMsg>, crate::Error> {
        while let Some(w) = self.socket.try_recv()? {
            self.absorb(w);
        }
        Ok(self.cache.latest(peer))
    }

    fn send_command(&mut self, cmd: &Command) -> Result<(), crate::Error> {
        let mut c = *cmd;
        c.sent_ns = crate::clock::monotonic_ns();
        let bytes =
            bincode::encode_to_vec(Wire::Cmd(c), cfg()).map_err(|e| format!("uds: encode: {e}"))?;
        let to = self.world.clone();
        self.send(&bytes, &to)
    }
}
