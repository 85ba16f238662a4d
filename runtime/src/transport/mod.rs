//! Transports: the same topology behind one pair of traits, so that the benchmark compares
//! like with like.
//!
//! - world → all agents: one frame per step ([`WorldPort::publish_frame`] /
//!   [`AgentPort::recv_frame`]);
//! - agent → world: one command per step;
//! - agent ↔ agent: each agent publishes its distribution of step k, and at step k+1 reads
//!   its neighbours' distributions of step k. iceoryx2 lets the reader pull it from the
//!   publisher's own shared memory; the copying transports push it to every robot that can
//!   become a neighbour within one step (the `peers` argument).
//!
//! Implementations: [`ipc`] (iceoryx2, zero-copy, the default), [`uds`] (Unix datagram
//! sockets + bincode, the copying baseline), [`threads`] (all nodes as threads in one
//! process over crossbeam channels: no isolation, the lower bound), [`zenoh`] (Zenoh over
//! TCP: across machines; behind the `zenoh` cargo feature).

pub mod cmd_table;
pub mod config;
pub mod doorbell;
pub mod ipc;
pub mod threads;
pub mod uds;
#[cfg(feature = "zenoh")]
pub mod zenoh;

pub use config::TransportConfig;

use crate::msg::{Command, DistMsg, FrameHeader};
use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;
use std::time::{Duration, Instant};

/// Which transport a run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    Iceoryx2,
    Uds,
    Threads,
    /// Across machines; the transport exists only in a build with the `zenoh` feature.
    Zenoh,
}

/// The one-line error of `--transport zenoh` in a build without the `zenoh` feature.
pub const NO_ZENOH: &str =
    "this murmur was built without the `zenoh` feature; rebuild with `--features zenoh`";

impl TransportKind {
    pub const ALL: [TransportKind; 4] = [
        TransportKind::Iceoryx2,
        TransportKind::Uds,
        TransportKind::Threads,
        TransportKind::Zenoh,
    ];
    pub fn name(&self) -> &'static str {
        match self {
            TransportKind::Iceoryx2 => "iceoryx2",
            TransportKind::Uds => "uds",
            TransportKind::Threads => "threads",
            TransportKind::Zenoh => "zenoh",
        }
    }
}

impl fmt::Display for TransportKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TransportKind {
    type Err = crate::error::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| crate::error::UnknownName {
                what: "transport",
                got: s.to_string(),
                known: "iceoryx2, uds, threads, zenoh".into(),
            })
    }
}

/// The world's end of a transport.
pub trait WorldPort {
    /// Send one frame; `fill` writes the payload words in place (into shared memory for
    /// iceoryx2).
    fn publish_frame(
        &mut self,
        header: &FrameHeader,
        words: usize,
        fill: &mut dyn FnMut(&mut [u32]),
    ) -> Result<(), crate::Error>;
    /// A command that has arrived, if any (non-blocking).
    fn try_recv_command(&mut self) -> Result<Option<Command>, crate::Error>;
    /// Block until a command may have arrived or `timeout` passed. `pending` is how many
    /// commands the world still waits for: a transport may sleep until all of them are in
    /// (iceoryx2's doorbell does) rather than wake for each.
    fn wait_command(&mut self, pending: usize, timeout: Duration) -> Result<(), crate::Error>;
    /// Append the robots whose agent process is known to have died. The world asks only
    /// when a step is late. Transports that cannot tell report none (the step timeout
    /// catches those agents).
    fn dead_agents(&mut self, _out: &mut Vec<u32>) -> Result<(), crate::Error> {
        Ok(())
    }
    /// Recording only: robot `robot`'s distribution of step `step` (None: its newest), if
    /// it is there. Agents exchange distributions among themselves; iceoryx2 lets the world
    /// read each agent's blackboard (opened on first use), the push transports deliver them
    /// to the world too once [`Self::want_dists`] was called. Never called by a run that
    /// does not record.
    fn read_dist(
        &mut self,
        _robot: u32,
        _step: Option<u64>,
    ) -> Result<Option<DistMsg>, crate::Error> {
        Ok(None)
    }
    /// Recording only, before the first frame: make the agents' distributions visible to
    /// [`Self::read_dist`].
    fn want_dists(&mut self) -> Result<(), crate::Error> {
        Ok(())
    }
}

/// An agent's end of a transport.
pub trait AgentPort {
    /// Wait up to `timeout` for a frame newer than the last one seen and hand it to `f` in
    /// place. Returns false on timeout.
    fn recv_frame(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(&FrameHeader, &[u32]),
    ) -> Result<bool, crate::Error>;
    /// Publish this agent's distribution. Push transports deliver it to `peers` (robots
    /// that may be neighbours next step); iceoryx2 ignores `peers`, readers pull.
    fn publish_dist(&mut self, msg: &DistMsg, peers: &[u32]) -> Result<(), crate::Error>;
    /// Robot `peer`'s distribution of step `step`, if it is there.
    fn read_dist(&mut self, peer: u32, step: u64) -> Result<Option<DistMsg>, crate::Error>;
    /// Robot `peer`'s newest distribution, whatever its step (real-time mode).
    fn read_latest_dist(&mut self, peer: u32) -> Result<Option<DistMsg>, crate::Error>;
    fn send_command(&mut self, cmd: &Command) -> Result<(), crate::Error>;
    /// Off the critical path (after the command is sent): get ready to read these peers'
    /// distributions next step. iceoryx2 opens their readers now, so that opening one
    /// (≈ 1 ms) does not land inside a decision.
    fn prepare_peers(&mut self, _peers: &[u32]) -> Result<(), crate::Error> {
        Ok(())
    }
}

/// Wait strategy of the side that waits for the other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wait {
    /// Sleep on the wake-up event/socket/channel at once.
    Block,
    /// Poll for this long first, then block. Worth it only while every process has a core.
    SpinThenBlock(Duration),
}

impl Wait {
    /// Spin for 50 µs when the world and all agents fit on the machine's cores, else block.
    pub fn auto(processes: usize) -> Wait {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if processes <= cores {
            Wait::SpinThenBlock(Duration::from_micros(50))
        } else {
            Wait::Block
        }
    }
}

/// A copying transport's frame: `fill` writes the `words` payload words into `buf` (resized;
/// what it held is overwritten), and the header is stamped after the fill, as iceoryx2 stamps
/// its sample.
pub(crate) fn fill_frame(
    header: &FrameHeader,
    words: usize,
    fill: &mut dyn FnMut(&mut [u32]),
    buf: &mut Vec<u32>,
) -> FrameHeader {
    buf.resize(words, 0);
    fill(buf);
    FrameHeader {
        stamp_ns: crate::clock::monotonic_ns(),
        ..*header
    }
}

/// The timing of an agent's receive loop: poll while it spins ([`Wait::SpinThenBlock`]),
/// then sleep, at most until the deadline.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RecvClock {
    deadline: Instant,
    spin_until: Instant,
}

/// What a receive loop does next (see [`RecvClock::next`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Next {
    /// Look again at once (spinning).
    Poll,
    /// Sleep on the transport's wake-up for at most this long.
    Sleep(Duration),
    /// The deadline has passed.
    TimedOut,
}

impl RecvClock {
    pub(crate) fn start(timeout: Duration, wait: Wait) -> Self {
        let now = Instant::now();
        let spin = match wait {
            Wait::SpinThenBlock(d) => d.min(timeout),
            Wait::Block => Duration::ZERO,
        };
        Self {
            deadline: now + timeout,
            spin_until: now + spin,
        }
    }

    pub(crate) fn next(&self) -> Next {
        let now = Instant::now();
        if now >= self.deadline {
            Next::TimedOut
        } else if now < self.spin_until {
            Next::Poll
        } else {
            Next::Sleep(self.deadline - now)
        }
    }
}

/// Received distributions of the push transports, two deep (by step parity), per peer.
#[derive(Default)]
pub(crate) struct DistCache {
    slots: HashMap<u32, ([Option<DistMsg>; 2], u64)>,
    /// Frames seen; an entry remembers the frame count when it was last written.
    frames: u64,
}

impl DistCache {
    pub(crate) fn insert(&mut self, m: DistMsg) {
        let e = self.slots.entry(m.robot).or_default();
        e.0[(m.step % 2) as usize] = Some(m);
        e.1 = self.frames;
    }

    pub(crate) fn latest(&self, peer: u32) -> Option<DistMsg> {
        self.slots
            .get(&peer)?
            .0
            .iter()
            .flatten()
            .max_by_key(|m| m.step)
            .copied()
    }

    pub(crate) fn get(&self, peer: u32, step: u64) -> Option<DistMsg> {
        self.slots.get(&peer)?.0[(step % 2) as usize].filter(|m| m.step == step)
    }

    /// Called once per frame: forget peers not heard from for a while (bounded memory).
    pub(crate) fn prune(&mut self) {
        self.frames += 1;
        if self.slots.len() > 256 {
            let now = self.frames;
            self.slots.retain(|_, (_, seen)| *seen + 64 >= now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_receive_loop_spins_then_sleeps_until_its_deadline() {
        let long = Duration::from_secs(60);
        assert!(matches!(RecvClock::start(long, Wait::Block).next(), Next::Sleep(d) if d <= long));
        let spin = Wait::SpinThenBlock(Duration::from_secs(30));
        assert_eq!(RecvClock::start(long, spin).next(), Next::Poll);
        let c = RecvClock::start(Duration::from_millis(500), spin);
        assert_eq!(c.next(), Next::Poll, "spinning is cut to the timeout");
        std::thread::sleep(Duration::from_millis(501));
        assert_eq!(c.next(), Next::TimedOut);
        assert_eq!(
            RecvClock::start(Duration::ZERO, Wait::Block).next(),
            Next::TimedOut
        );
    }
}
