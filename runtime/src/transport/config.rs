//! One builder for every transport: what a world or an agent needs to open its end.

use super::{ipc, threads, uds, AgentPort, TransportKind, Wait, WorldPort};
use std::time::Duration;

/// How the processes of a run talk: the transport, the run's id (which names its shared
/// memory, services and sockets), how the waiting side waits, and the transport's options.
#[derive(Clone, Debug)]
pub struct TransportConfig {
    pub kind: TransportKind,
    pub run: String,
    pub wait: Wait,
    /// iceoryx2: what a waiting process sleeps on (others ignore it).
    pub wake: ipc::Wake,
    /// Real-time mode: a copying transport drops a frame an agent has not read rather than
    /// queue it (agents want the newest).
    pub realtime: bool,
    /// zenoh: the world's endpoint (`tcp/ADDR:PORT`): where the world listens and the agents
    /// connect.
    pub endpoint: Option<String>,
    /// zenoh, agents: where this agent's mesh listens for the other agents (`tcp/IP:PORT`,
    /// port 0 for a free one); None: this host's address toward the world, a free port.
    pub peer_listen: Option<String>,
}

impl TransportConfig {
    /// The world's end, for `n` robots and frames of `words` payload words.
    pub fn open_world(&self, n: usize, words: usize) -> Result<Box<dyn WorldPort>, crate::Error> {
        Ok(match self.kind {
            TransportKind::Iceoryx2 => Box::new(ipc::IpcWorld::new(
                &self.run, n, words, self.wait, self.wake,
            )?),
            TransportKind::Uds => {
                let mut w = uds::UdsWorld::new(&self.run, n, self.wait)?;
                w.drop_frames_when_full(self.realtime);
                Box::new(w)
            }
            TransportKind::Threads => return Err(THREADS.into()),
            TransportKind::Zenoh => self.zenoh_world(n)?,
        })
    }

    /// Robot `id`'s agent end in a run of `n` robots; `timeout` bounds how long it tries to
    /// reach its world (zenoh).
    pub fn open_agent(
        &self,
        id: u32,
        n: usize,
        timeout: Duration,
    ) -> Result<Box<dyn AgentPort>, crate::Error> {
        Ok(match self.kind {
            TransportKind::Iceoryx2 => {
                Box::new(ipc::IpcAgent::new(&self.run, id, n, self.wait, self.wake)?)
            }
            TransportKind::Uds => Box::new(uds::UdsAgent::new(&self.run, id, self.wait)?),
            TransportKind::Threads => return Err(THREADS.into()),
            TransportKind::Zenoh => self.zenoh_agent(id, n, timeout)?,
        })
    }

    /// Every end of an in-process run (`threads`), wired together.
    pub fn open_threads(n: usize) -> (threads::ThreadsWorld, Vec<threads::ThreadsAgent>) {
        threads::wire(n)
    }

    #[cfg(feature = "zenoh")]
    fn endpoint(&self) -> Result<&str, crate::Error> {
        self.endpoint
            .as_deref()
            .ok_or_else(|| crate::Error::Config("zenoh: no endpoint".into()))
    }

    #[cfg(feature = "zenoh")]
    fn zenoh_world(&self, n: usize) -> Result<Box<dyn WorldPort>, crate::Error> {
        let w = super::zenoh::ZenohWorld::new(
            &self.run,
            self.endpoint()?,
            n,
            self.wait,
            self.realtime,
        )?;
        Ok(Box::new(w))
    }

    #[cfg(feature = "zenoh")]
    fn zenoh_agent(
        &self,
        id: u32,
        n: usize,
        timeout: Duration,
    ) -> Result<Box<dyn AgentPort>, crate::Error> {
        let a = super::zenoh::ZenohAgent::new(
            &self.run,
            id,
            n,
            self.endpoint()?,
            self.peer_listen.as_deref(),
            timeout,
            self.wait,
        )?;
        Ok(Box::new(a))
    }

    #[cfg(not(feature = "zenoh"))]
    fn zenoh_world(&self, _: usize) -> Result<Box<dyn WorldPort>, crate::Error> {
        Err(super::NO_ZENOH.into())
    }

    #[cfg(not(feature = "zenoh"))]
    fn zenoh_agent(
        &self,
        _: u32,
        _: usize,
        _: Duration,
    ) -> Result<Box<dyn AgentPort>, crate::Error> {
        Err(super::NO_ZENOH.into())
    }
}

const THREADS: &str = "--transport threads runs inside `murmur launch` only";
