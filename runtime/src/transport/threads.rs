//! All nodes as threads of one process over crossbeam channels: no isolation, no
//! serialisation, the lower bound. Same topology: one frame per agent per step (an `Arc`,
//! so nothing is copied), distributions pushed to the robots that may be neighbours next
//! step, commands to the world.

use super::{fill_frame, AgentPort, DistCache, WorldPort};
use crate::msg::{Command, DistMsg, FrameHeader};
use crossbeam::channel::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

type Frame = Arc<(FrameHeader, Vec<u32>)>;

pub struct ThreadsWorld {
    /// Each agent's frame queue; the world keeps a receiver too, to drop the oldest frame
    /// when a queue is full (real time: agents want the newest frames).
    frames: Vec<(Sender<Frame>, Receiver<Frame>)>,
    commands: Receiver<Command>,
    pending: Option<Command>,
    /// Recording: the agents send their distributions here too while `want_dists` is set.
    want_dists: Arc<AtomicBool>,
    dists: Receiver<DistMsg>,
    dist_cache: DistCache,
}

pub struct ThreadsAgent {
    frames: Receiver<Frame>,
    commands: Sender<Command>,
    inbox: Receiver<DistMsg>,
    peers: Arc<Vec<Sender<DistMsg>>>,
    cache: DistCache,
    last_step: Option<u64>,
    want_dists: Arc<AtomicBool>,
    world_dists: Sender<DistMsg>,
}

/// The world's end and every agent's end, wired together.
pub fn wire(n_robots: usize) -> (ThreadsWorld, Vec<ThreadsAgent>) {
    let (cmd_tx, cmd_rx) = channel::unbounded();
    let (inbox_tx, inbox_rx): (Vec<_>, Vec<_>) =
        (0..n_robots).map(|_| channel::unbounded()).unzip();
    let peers = Arc::new(inbox_tx);
    let want_dists = Arc::new(AtomicBool::new(false));
    let (world_dists, dists) = channel::unbounded();
    let mut frames = Vec::with_capacity(n_robots);
    let agents = inbox_rx
        .into_iter()
        .map(|inbox| {
            let (ftx, frx) = channel::bounded(4);
            frames.push((ftx, frx.clone()));
            ThreadsAgent {
                frames: frx,
                commands: cmd_tx.clone(),
                inbox,
                peers: Arc::clone(&peers),
                cache: DistCache::default(),
                last_step: None,
                want_dists: Arc::clone(&want_dists),
                world_dists: world_dists.clone(),
            }
        })
        .collect();
    (
        ThreadsWorld {
            frames,
            commands: cmd_rx,
            pending: None,
            want_dists,
            dists,
            dist_cache: DistCache::default(),
        },
        agents,
    )
}

const GONE: &str = "threads: the other side has gone";

impl WorldPort for ThreadsWorld {
    fn publish_frame(
        &mut self,
        header: &FrameHeader,
        words: usize,
        fill: &mut dyn FnMut(&mut [u32]),
    ) -> Result<(), crate::Error> {
        let mut buf = Vec::new();
        let h = fill_frame(header, words, fill, &mut buf);
        let frame = Arc::new((h, buf));
        for (tx, rx) in &self.frames {
            // Never block on a slow agent (real-time mode publishes faster than agents read):
            // drop its oldest frame instead. An agent that has ended is no error.
            if let Err(channel::TrySendError::Full(f)) = tx.try_send(Arc::clone(&frame)) {
                let _ = rx.try_recv();
                let _ = tx.try_send(f);
            }
        }
        Ok(())
    }

    fn try_recv_command(&mut self) -> Result<Option<Command>, crate::Error> {
        if let Some(c) = self.pending.take() {
            return Ok(Some(c));
        }
        match self.commands.try_recv() {
            Ok(c) => Ok(Some(c)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(crate::Error::Disconnected(GONE.into())),
        }
    }

    fn wait_command(&mut self, _pending: usize, timeout: Duration) -> Result<(), crate::Error> {
        if self.pending.is_some() {
            return Ok(());
        }
        match self.commands.recv_timeout(timeout) {
            Ok(c) => {
                self.pending = Some(c);
                Ok(())
            }
            Err(RecvTimeoutError::Timeout) => Ok(()),
            Err(RecvTimeoutError::Disconnected) => Err(crate::Error::Disconnected(GONE.into())),
        }
    }

    fn read_dist(
        &mut self,
        robot: u32,
        step: Option<u64>,
    ) -> Result<Option<DistMsg>, crate::Error> {
        while let Ok(d) = self.dists.try_recv() {
            self.dist_cache.insert(d);
        }
        Ok(match step {
            Some(k) => self.dist_cache.get(robot, k),
            None => self.dist_cache.latest(robot),
        })
    }

    fn want_dists(&mut self) -> Result<(), crate::Error> {
        self.want_dists.store(true, Ordering::Release);
        Ok(())
    }
}

impl ThreadsAgent {
    fn drain_inbox(&mut self) {
        while let Ok(d) = self.inbox.try_recv() {
            self.cache.insert(d);
        }
    }
}

impl AgentPort for ThreadsAgent {
    fn recv_frame(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&FrameHeader, &[u32]),
    ) -> Result<bool, crate::Error> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let mut frame = match self.frames.recv_timeout(left) {
                Ok(fr) => fr,
                Err(RecvTimeoutError::Timeout) => return Ok(false),
                Err(RecvTimeoutError::Disconnected) => {
                    // The world thread has finished and dropped its end: the run is over.
                    let h = FrameHeader {
                        shutdown: 1,
                        ..Default::default()
                    };
                    f(&h, &[]);
                    return Ok(true);
                }
            };
            // The newest frame only.
            while let Ok(newer) = self.frames.try_recv() {
                frame = newer;
            }
            let (h, words) = &*frame;
            if self.last_step.is_none_or(|s| h.step > s) || h.shutdown != 0 {
                self.last_step = Some(h.step);
                self.drain_inbox();
                self.cache.prune();
                f(h, words);
                return Ok(true);
            }
        }
    }

    fn publish_dist(&mut self, msg: &DistMsg, peers: &[u32]) -> Result<(), crate::Error> {
        for &p in peers {
            let _ = self.peers[p as usize].send(*msg);
        }
        if self.want_dists.load(Ordering::Acquire) {
            let _ = self.world_dists.send(*msg);
        }
        Ok(())
    }

    fn read_dist(&mut self, peer: u32, step: u64) -> Result<Option<DistMsg>, crate::Error> {
        self.drain_inbox();
        Ok(self.cache.get(peer, step))
    }

    fn read_latest_dist(&mut self, peer: u32) -> Result<Option<DistMsg>, crate::Error> {
        self.drain_inbox();
        Ok(self.cache.latest(peer))
    }

    fn send_command(&mut self, cmd: &Command) -> Result<(), crate::Error> {
        let mut c = *cmd;
        c.sent_ns = crate::clock::monotonic_ns();
        self.commands
            .send(c)
            .map_err(|_| crate::Error::Disconnected(GONE.into()))
    }
}
