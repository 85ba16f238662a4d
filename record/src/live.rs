//! The live view (`--live ADDR`): the view channels of [`crate::view`] served over the Foxglove
//! WebSocket protocol (subprotocol `foxglove.sdk.v1`, the current name of
//! `foxglove.websocket.v1`) by the `foxglove` SDK's server, while the run goes. Open Foxglove, "Open connection", Foxglove WebSocket, `ws://ADDR`.
//!
//! Off the world's hot path: the world's step copies its frame into a spare buffer and offers
//! it to the view thread without waiting ([`LiveView::frame`]); a frame the thread is not ready
//! for is dropped (a viewer sees fewer frames, the run never waits). The thread builds and
//! logs the messages only while some viewer is subscribed; the server keeps a bounded backlog
//! per viewer and drops its oldest messages. Log times are wall-clock (Unix ns), the
//! messages' own stamps CLOCK_MONOTONIC, as in a recording.

use crate::format::HEADER_WORDS;
use crate::view::{self, ViewScene};
use crate::writer::clock_offset_now;
use foxglove::messages::{FrameTransforms, PosesInFrame, SceneUpdate};
use foxglove::{Channel, Context, WebSocketServer, WebSocketServerHandle};
use murmur_runtime::clock::monotonic_ns;
use murmur_runtime::msg::{Command, FrameHeader, FrameLayout};
use murmur_runtime::sink::StepSink;
use murmur_runtime::transport::WorldPort;
use murmur_world::StateView;
use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;

pub use crate::view::LIVE_DEFAULT_ADDR as DEFAULT_ADDR;

/// Messages a viewer's backlog holds before the oldest are dropped.
const BACKLOG: usize = 256;

/// The live view could not start.
#[derive(Debug, thiserror::Error)]
#[error("--live {addr}: {what}")]
pub struct LiveError {
    pub addr: String,
    pub what: String,
}

/// `HOST:PORT` as one socket address.
pub fn parse_addr(addr: &str) -> Result<SocketAddr, LiveError> {
    let err = |what: String| LiveError {
        addr: addr.to_string(),
        what,
    };
    let mut it = addr.to_socket_addrs().map_err(|e| {
        err(format!(
            "not an address to listen on ({e}); give HOST:PORT, e.g. {DEFAULT_ADDR}"
        ))
    })?;
    it.next()
        .ok_or_else(|| err("names no address to listen on".into()))
}

/// The view channels on a Foxglove context.
struct Channels {
    scene: Channel<SceneUpdate>,
    obstacles: Channel<SceneUpdate>,
    tf: Channel<FrameTransforms>,
    poses: Vec<Channel<PosesInFrame>>,
}

/// A live view server (see the module's documentation); it stops when dropped.
pub struct LiveView {
    addr: SocketAddr,
    frames: Option<SyncSender<Vec<u32>>>,
    free: Receiver<Vec<u32>>,
    thread: Option<JoinHandle<()>>,
    server: Option<WebSocketServerHandle>,
    dropped: u64,
    offered: u64,
}

impl LiveView {
    /// Serve the view of `scene` on `addr` (`HOST:PORT`; port 0: any free port, see
    /// [`Self::addr`]).
    pub fn start(addr: &str, scene: ViewScene) -> Result<Self, LiveError> {
        let at = parse_addr(addr)?;
        let ctx = Context::new();
        let channels = Channels {
            scene: ctx.channel_builder(view::TOPIC_SCENE).build(),
            obstacles: ctx.channel_builder(view::TOPIC_OBSTACLES).build(),
            tf: ctx.channel_builder(view::TOPIC_TF).build(),
            poses: (0..scene.flocks())
                .map(|f| ctx.channel_builder(view::topic_poses(f)).build())
                .collect(),
        };
        let server = WebSocketServer::new()
            .name(format!("murmur {}", env!("CARGO_PKG_VERSION")))
            .bind(at.ip().to_string(), at.port())
            .context(&ctx)
            .message_backlog_size(BACKLOG)
            .start_blocking()
            .map_err(|e| LiveError {
                addr: addr.to_string(),
                what: format!("cannot serve: {e}"),
            })?;
        let addr = SocketAddr::new(at.ip(), server.port());
        let (frames, queue) = sync_channel::<Vec<u32>>(1);
        let (give_back, free) = sync_channel::<Vec<u32>>(2);
        let thread = std::thread::Builder::new()
            .name("murmur-live".into())
            .spawn(move || serve(ctx, channels, scene, queue, give_back))
            .map_err(|e| LiveError {
                addr: addr.to_string(),
                what: format!("cannot start its thread: {e}"),
            })?;
        Ok(LiveView {
            addr,
            frames: Some(frames),
            free,
            thread: Some(thread),
            server: Some(server),
            dropped: 0,
            offered: 0,
        })
    }

    /// Where the server listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Frames offered so far, and how many of them the view thread was too busy to take.
    pub fn frames(&self) -> (u64, u64) {
        (self.offered, self.dropped)
    }

    /// Offer a frame to the viewers (never waits; see the module's documentation).
    pub fn frame(&mut self, header: &FrameHeader, state: &StateView) {
        let Some(frames) = &self.frames else { return };
        self.offered += 1;
        let layout = FrameLayout::new(header.n_robots as usize, header.n_flocks as usize);
        let mut words = self.free.try_recv().unwrap_or_default();
        words.resize(HEADER_WORDS + layout.words(), 0);
        let mut h = *header;
        if h.stamp_ns == 0 {
            h.stamp_ns = monotonic_ns();
        }
        bytemuck::cast_slice_mut::<u32, u8>(&mut words[..HEADER_WORDS])
            .copy_from_slice(bytemuck::bytes_of(&h));
        layout.write(state, &mut words[HEADER_WORDS..]);
        match frames.try_send(words) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped += 1;
            }
        }
    }
}

/// The view thread: each frame it takes, as messages on the channels (while anyone listens).
fn serve(
    _ctx: Arc<Context>,
    ch: Channels,
    scene: ViewScene,
    queue: Receiver<Vec<u32>>,
    give_back: SyncSender<Vec<u32>>,
) {
    let offset = clock_offset_now();
    for (n, words) in (0u64..).zip(queue) {
        let h: FrameHeader =
            bytemuck::pod_read_unaligned(bytemuck::cast_slice(&words[..HEADER_WORDS]));
        let layout = FrameLayout::new(h.n_robots as usize, h.n_flocks as usize);
        let wall = h.stamp_ns.saturating_add(offset);
        if let Ok(state) = layout.view(&words[HEADER_WORDS..]) {
            if ch.obstacles.has_sinks() && n.is_multiple_of(view::OBSTACLES_EVERY) {
                ch.obstacles
                    .log_with_time(&scene.obstacles(h.stamp_ns), wall);
            }
            let wanted =
                ch.scene.has_sinks() || ch.tf.has_sinks() || ch.poses.iter().any(|p| p.has_sinks());
            if wanted {
                let sv = scene.step(&h, &state);
                ch.scene.log_with_time(&sv.scene, wall);
                for (p, c) in sv.poses.iter().zip(&ch.poses) {
                    c.log_with_time(p, wall);
                }
                ch.tf.log_with_time(&sv.tf, wall);
            }
        }
        let _ = give_back.try_send(words);
    }
}

impl Drop for LiveView {
    fn drop(&mut self) {
        drop(self.frames.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if let Some(s) = self.server.take() {
            s.stop().wait_blocking();
        }
    }
}

/// A live view watches a world node's run: it takes the frames and nothing else.
impl StepSink for LiveView {
    fn frame(
        &mut self,
        header: &FrameHeader,
        view: &StateView,
    ) -> Result<(), murmur_runtime::Error> {
        LiveView::frame(self, header, view);
        Ok(())
    }
    fn command(&mut self, _: &Command, _: u64) {}
    fn end_step(&mut self, _: &mut dyn WorldPort) -> Result<(), murmur_runtime::Error> {
        Ok(())
    }
}
