//! A live run's status board (what `murmur launch --top` draws): a small block of shared
//! memory the world node writes as it runs and a dashboard reads, in another process or
//! thread, without either ever waiting for the other.
//!
//! The world writes through a [`StatusWriter`], one more [`StepSink`]: per command it puts
//! three latency samples into fixed rings and updates the robot's smoothed round trip, per
//! step the step count; relaxed atomic stores into memory mapped once before the run, no
//! lock, no system call, no allocation. The reader does the work: [`StatusBoard::snapshot`]
//! copies the rings, computes percentiles of the latest [`RING`] samples of every stage,
//! picks the slowest agents and lists the failed robots. A reader that is slow, stops or never
//! comes changes nothing for the world; a snapshot taken while the world writes may mix
//! samples of neighbouring steps, which a dashboard does not mind.
//!
//! A launch makes the board as the file `/dev/shm/murmur-shared-<run>.status`
//! ([`StatusBoard::create`], before the world starts); its world process maps it
//! ([`StatusBoard::open`]); the run's clean-up removes it with its other shared segments
//! ([`crate::shared::remove_all`]). The threads transport's world is a thread of the
//! launcher, which uses an anonymous mapping ([`StatusBoard::anonymous`]).

use crate::clock::monotonic_ns;
use crate::error::{Error, Result};
use crate::kind::RunMode;
use crate::latency::Percentiles;
use crate::msg::{Command, FrameHeader};
use crate::sink::StepSink;
use crate::transport::WorldPort;
use murmur_world::observation::STATUS_FAILED;
use murmur_world::StateView;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering::*};
use std::sync::Arc;

/// Samples kept per stage: the percentiles are those of the latest `RING` samples.
pub const RING: usize = 2048;
/// The stages a board measures, as [`Stage`] numbers them.
pub const STAGES: usize = 4;
/// The most robots a board holds.
pub const MAX_ROBOTS: usize = 65_536;
const MAGIC: u64 = u64::from_le_bytes(*b"murmtop2");
/// The name of a run's board among its shared segments.
const SEGMENT: &str = "status";

/// The measured stages, in the order of [`Snapshot::stages`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Frame sent → the agent has it.
    ToAgent = 0,
    /// Frame in the agent's hands → its decision made.
    Decide = 1,
    /// Command sent → the world has it.
    ToWorld = 2,
    /// Lock-step: frame sent → the step's last command in (the step's round trip). Real
    /// time: the interval from one tick's frame to the next's.
    Cycle = 3,
}

impl Stage {
    pub const ALL: [Stage; STAGES] = [Stage::ToAgent, Stage::Decide, Stage::ToWorld, Stage::Cycle];

    /// The stage's name in a run's mode (`step` in lock-step, `tick` in real time).
    pub fn name(self, mode: RunMode) -> &'static str {
        match (self, mode) {
            (Stage::ToAgent, _) => "to_agent",
            (Stage::Decide, _) => "decide",
            (Stage::ToWorld, _) => "to_world",
            (Stage::Cycle, RunMode::Realtime) => "tick",
            (Stage::Cycle, _) => "step",
        }
    }
}

/// Where the run is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Phase {
    /// The world has not published its first frame (it waits for the agents).
    #[default]
    Starting,
    Running,
    /// The world's loop is over.
    Ended,
}

/// The fixed head of a board. Every field is written by the world only.
#[repr(C)]
struct Head {
    magic: AtomicU64,
    robots: AtomicU64,
    /// Steps (lock-step) or ticks (real time) the run plans.
    planned: AtomicU64,
    /// 0: not started, 1 lock-step, 2 real time.
    mode: AtomicU64,
    /// 0 starting, 1 running, 2 ended.
    phase: AtomicU64,
    /// Steps (ticks) done.
    steps: AtomicU64,
    /// CLOCK_MONOTONIC of the first frame.
    started_ns: AtomicU64,
    /// CLOCK_MONOTONIC of the last step's end.
    updated_ns: AtomicU64,
    commands: AtomicU64,
    /// Robots marked failed in the latest frame.
    failed: AtomicU64,
    /// Samples written per stage (ring position = written % RING).
    written: [AtomicU64; STAGES],
    /// Where the live view (`--live`) listens: the IP as an IPv6 address (IPv4 mapped), high
    /// and low half, then `1 << 16 | port` once written (0: no live view).
    live: [AtomicU64; 3],
}

/// Per robot: smoothed round trip and decision time (ns), its `STATUS_*` bits.
const ROBOT_WORDS: usize = 3;

fn size_for(robots: usize) -> usize {
    std::mem::size_of::<Head>() + 4 * (STAGES * RING + ROBOT_WORDS * robots)
}

/// A mapped status board (see the module's documentation); unmapped when dropped.
pub struct StatusBoard {
    /// Every access goes through atomics.
    map: crate::shared::Mapping,
    robots: usize,
}

impl std::fmt::Debug for StatusBoard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StatusBoard")
            .field("robots", &self.robots)
            .finish()
    }
}

impl StatusBoard {
    /// Make run `run`'s board for `robots` robots (replacing a stale one of the id).
    pub fn create(run: &str, robots: usize) -> Result<Self> {
        check_robots(robots)?;
        let what = format!("status board of {robots} robots");
        let map = crate::shared::Mapping::create_file(
            &crate::shared::path(run, SEGMENT),
            size_for(robots),
            &what,
        )?;
        let board = StatusBoard { map, robots };
        board.init();
        Ok(board)
    }

    /// Map run `run`'s board, which its launcher made for `robots` robots.
    pub fn open(run: &str, robots: usize) -> Result<Self> {
        check_robots(robots)?;
        let at = crate::shared::path(run, SEGMENT);
        let what = format!("status board of {robots} robots");
        let map =
            crate::shared::Mapping::open_file(&at, size_for(robots), &what)?.ok_or_else(|| {
                Error::io(
                    format!("{}: cannot open the {what}", at.display()),
                    std::io::Error::from_raw_os_error(libc::ENOENT),
                )
            })?;
        let board = StatusBoard { map, robots };
        let h = board.head();
        if h.magic.load(Acquire) != MAGIC || h.robots.load(Relaxed) != robots as u64 {
            return Err(Error::Protocol(format!("{}: not a {what}", at.display())));
        }
        Ok(board)
    }

    /// A board in this process's memory (a world that is a thread of the reader's process).
    pub fn anonymous(robots: usize) -> Result<Self> {
        check_robots(robots)?;
        let map = crate::shared::Mapping::new(None, size_for(robots), true)
            .map_err(|e| Error::io("the status board: cannot map it", e))?;
        let board = StatusBoard { map, robots };
        board.init();
        Ok(board)
    }

    fn init(&self) {
        let h = self.head();
        h.robots.store(self.robots as u64, Relaxed);
        h.magic.store(MAGIC, Release);
    }

    fn head(&self) -> &Head {
        // SAFETY: the mapping is page-aligned and starts with a Head; all-zero bytes are a
        // valid Head (atomics).
        unsafe { &*(self.map.as_ptr() as *const Head) }
    }

    fn words(&self) -> &[AtomicU32] {
        // SAFETY: after the head (whose size is a multiple of 8) come the rings' and the
        // robots' u32 words, `size_for` bytes in all; zero is a valid AtomicU32.
        unsafe {
            let at = (self.map.as_ptr() as *const u8).add(std::mem::size_of::<Head>());
            std::slice::from_raw_parts(
                at as *const AtomicU32,
                STAGES * RING + ROBOT_WORDS * self.robots,
            )
        }
    }

    fn ring(&self, stage: usize) -> &[AtomicU32] {
        &self.words()[stage * RING..(stage + 1) * RING]
    }

    fn robot(&self, i: usize) -> &[AtomicU32] {
        let at = STAGES * RING + ROBOT_WORDS * i;
        &self.words()[at..at + ROBOT_WORDS]
    }

    pub fn robots(&self) -> usize {
        self.robots
    }

    /// The run's live view listens on `addr` (the bound address: a requested port 0 is the
    /// port the system chose), for a dashboard to show.
    pub fn set_live(&self, addr: std::net::SocketAddr) {
        let ip = match addr.ip() {
            std::net::IpAddr::V4(v4) => v4.to_ipv6_mapped(),
            std::net::IpAddr::V6(v6) => v6,
        }
        .to_bits();
        let h = self.head();
        h.live[0].store((ip >> 64) as u64, Relaxed);
        h.live[1].store(ip as u64, Relaxed);
        h.live[2].store(1 << 16 | addr.port() as u64, Release);
    }

    fn live(&self) -> Option<std::net::SocketAddr> {
        let h = self.head();
        let port = h.live[2].load(Acquire);
        if port == 0 {
            return None;
        }
        let ip = (h.live[0].load(Relaxed) as u128) << 64 | h.live[1].load(Relaxed) as u128;
        let ip = std::net::Ipv6Addr::from_bits(ip).to_canonical();
        Some(std::net::SocketAddr::new(ip, port as u16))
    }

    /// What the board shows now, with the `slowest` agents by smoothed round trip.
    pub fn snapshot(&self, slowest: usize) -> Snapshot {
        let h = self.head();
        let mode = match h.mode.load(Acquire) {
            1 => RunMode::Lockstep,
            2 => RunMode::Realtime,
            _ => RunMode::Run,
        };
        let phase = match h.phase.load(Acquire) {
            1 => Phase::Running,
            2 => Phase::Ended,
            _ => Phase::Starting,
        };
        let started = h.started_ns.load(Relaxed);
        let running_s = match (phase, started) {
            (Phase::Starting, _) | (_, 0) => 0.0,
            (Phase::Ended, _) => h.updated_ns.load(Relaxed).saturating_sub(started) as f64 * 1e-9,
            _ => monotonic_ns().saturating_sub(started) as f64 * 1e-9,
        };
        let mut buf = Vec::with_capacity(RING);
        let stages = std::array::from_fn(|s| {
            let n = (h.written[s].load(Acquire) as usize).min(RING);
            buf.clear();
            buf.extend(self.ring(s)[..n].iter().map(|w| w.load(Relaxed)));
            percentiles(&mut buf)
        });
        let mut failed = Vec::new();
        let mut agents = Vec::with_capacity(self.robots);
        for i in 0..self.robots {
            let r = self.robot(i);
            let status = r[2].load(Relaxed);
            if status & STATUS_FAILED as u32 != 0 {
                failed.push(i as u32);
            }
            let reply = r[0].load(Relaxed);
            if reply > 0 {
                agents.push(AgentLatency {
                    robot: i as u32,
                    reply_us: reply as f64 / 1e3,
                    decide_us: r[1].load(Relaxed) as f64 / 1e3,
                    failed: status & STATUS_FAILED as u32 != 0,
                });
            }
        }
        agents.sort_by(|a, b| b.reply_us.total_cmp(&a.reply_us));
        agents.truncate(slowest);
        Snapshot {
            robots: self.robots,
            mode,
            phase,
            planned: h.planned.load(Relaxed),
            steps: h.steps.load(Acquire),
            running_s,
            commands: h.commands.load(Relaxed),
            stages,
            failed,
            slowest: agents,
            live: self.live(),
        }
    }
}

fn check_robots(robots: usize) -> Result<()> {
    if robots == 0 || robots > MAX_ROBOTS {
        return Err(Error::Config(format!(
            "a status board holds 1..={MAX_ROBOTS} robots, not {robots}"
        )));
    }
    Ok(())
}

/// p50/p90/p99/p99.9/max (µs) of nanosecond samples (sorted here).
fn percentiles(ns: &mut [u32]) -> Percentiles {
    if ns.is_empty() {
        return Percentiles::default();
    }
    ns.sort_unstable();
    let at = |q: f64| {
        let k = ((q * ns.len() as f64).ceil() as usize).clamp(1, ns.len()) - 1;
        ns[k] as f64 / 1e3
    };
    Percentiles {
        count: ns.len() as u64,
        p50: at(0.5),
        p90: at(0.9),
        p99: at(0.99),
        p999: at(0.999),
        max: *ns.last().expect("not empty") as f64 / 1e3,
    }
}

/// One agent's smoothed latencies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentLatency {
    pub robot: u32,
    /// Frame sent → its command at the world (µs, exponentially smoothed over ~16 commands).
    pub reply_us: f64,
    /// Its decision time (µs, smoothed alike).
    pub decide_us: f64,
    /// Its robot is marked failed now.
    pub failed: bool,
}

/// What a status board shows at one moment.
#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    pub robots: usize,
    /// Lock-step or real time; [`RunMode::Run`] before the world started.
    pub mode: RunMode,
    pub phase: Phase,
    /// Steps (lock-step) or ticks (real time) planned.
    pub planned: u64,
    /// Steps (ticks) done.
    pub steps: u64,
    /// Since the first frame (s).
    pub running_s: f64,
    /// Commands the world took.
    pub commands: u64,
    /// Percentiles of the latest samples per [`Stage`] (µs).
    pub stages: [Percentiles; STAGES],
    /// Robots marked failed (braking) now.
    pub failed: Vec<u32>,
    /// The slowest agents by smoothed round trip, slowest first.
    pub slowest: Vec<AgentLatency>,
    /// Where the run's live view listens, once it does.
    pub live: Option<std::net::SocketAddr>,
}

/// The world's side of a board: a [`StepSink`] that writes what it sees.
pub struct StatusWriter {
    board: Arc<StatusBoard>,
    /// The `STATUS_*` bits last written per robot.
    status: Vec<u8>,
    /// The current step's frame stamp and last command (lock-step's step span).
    frame_stamp: u64,
    last_command: u64,
    /// Real time: when the last tick ended.
    last_end: u64,
    realtime: bool,
}

impl StatusWriter {
    /// Write `board` for a run in `mode` of `planned` steps (lock-step) or ticks (real time).
    pub fn new(board: Arc<StatusBoard>, mode: RunMode, planned: u64) -> Self {
        let h = board.head();
        h.planned.store(planned, Relaxed);
        h.mode.store(
            match mode {
                RunMode::Realtime => 2,
                _ => 1,
            },
            Release,
        );
        StatusWriter {
            status: vec![0; board.robots],
            board,
            frame_stamp: 0,
            last_command: 0,
            last_end: 0,
            realtime: mode == RunMode::Realtime,
        }
    }

    fn sample(&self, stage: Stage, ns: u64) {
        let h = self.board.head();
        let s = stage as usize;
        let k = h.written[s].load(Relaxed);
        self.board.ring(s)[k as usize % RING].store(ns.min(u32::MAX as u64) as u32, Relaxed);
        h.written[s].store(k + 1, Release);
    }

    /// The run is over (also when the writer is dropped).
    pub fn end(&mut self) {
        let h = self.board.head();
        h.updated_ns.store(monotonic_ns(), Relaxed);
        h.phase.store(2, Release);
    }
}

impl Drop for StatusWriter {
    fn drop(&mut self) {
        self.end();
    }
}

/// `old` moved 1/16 of the way to `new` (the first sample taken as it is).
fn smooth(old: u32, new: u64) -> u32 {
    let new = new.min(u32::MAX as u64) as u32;
    if old == 0 {
        return new.max(1);
    }
    (old as i64 + (new as i64 - old as i64) / 16).max(1) as u32
}

impl StepSink for StatusWriter {
    fn frame(&mut self, _: &FrameHeader, view: &StateView) -> Result<()> {
        let h = self.board.head();
        if h.phase.load(Relaxed) == 0 {
            h.started_ns.store(monotonic_ns(), Relaxed);
            h.phase.store(1, Release);
        }
        let mut failed = 0;
        for (i, (&s, last)) in view.status.iter().zip(&mut self.status).enumerate() {
            failed += (s & STATUS_FAILED != 0) as u64;
            if s != *last {
                *last = s;
                self.board.robot(i)[2].store(s as u32, Relaxed);
            }
        }
        h.failed.store(failed, Relaxed);
        Ok(())
    }

    fn command(&mut self, c: &Command, received_ns: u64) {
        let i = c.robot as usize;
        if i >= self.board.robots {
            return;
        }
        self.sample(Stage::ToAgent, c.recv_ns.saturating_sub(c.frame_stamp_ns));
        self.sample(Stage::Decide, c.decided_ns.saturating_sub(c.recv_ns));
        self.sample(Stage::ToWorld, received_ns.saturating_sub(c.sent_ns));
        let r = self.board.robot(i);
        let reply = received_ns.saturating_sub(c.frame_stamp_ns);
        r[0].store(smooth(r[0].load(Relaxed), reply), Relaxed);
        r[1].store(
            smooth(r[1].load(Relaxed), c.decided_ns.saturating_sub(c.recv_ns)),
            Relaxed,
        );
        self.frame_stamp = c.frame_stamp_ns;
        self.last_command = received_ns;
        let h = self.board.head();
        h.commands.store(h.commands.load(Relaxed) + 1, Relaxed);
    }

    fn end_step(&mut self, _: &mut dyn WorldPort) -> Result<()> {
        let now = monotonic_ns();
        if self.realtime {
            if self.last_end != 0 {
                self.sample(Stage::Cycle, now - self.last_end);
            }
            self.last_end = now;
        } else if self.last_command != 0 {
            self.sample(
                Stage::Cycle,
                self.last_command.saturating_sub(self.frame_stamp),
            );
        }
        self.last_command = 0;
        let h = self.board.head();
        h.updated_ns.store(now, Relaxed);
        h.steps.store(h.steps.load(Relaxed) + 1, Release);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::MSG_VERSION;

    fn command(robot: u32, frame: u64, recv: u64, decided: u64, sent: u64) -> Command {
        Command {
            version: MSG_VERSION,
            robot,
            frame_stamp_ns: frame,
            recv_ns: recv,
            decided_ns: decided,
            sent_ns: sent,
            ..Default::default()
        }
    }

    #[test]
    fn a_reader_sees_what_the_world_wrote_through_the_file() {
        let run = format!("status-test-{}", std::process::id());
        let made = StatusBoard::create(&run, 3).unwrap();
        assert_eq!(made.snapshot(5).phase, Phase::Starting);
        let world = Arc::new(StatusBoard::open(&run, 3).unwrap());
        let world_board = world.clone();
        assert!(StatusBoard::open(&run, 4)
            .unwrap_err()
            .to_string()
            .contains("bytes"));
        let mut w = StatusWriter::new(world, RunMode::Lockstep, 10);
        let status = [0u8, STATUS_FAILED, 0];
        let p = [murmur_world::Vec2::ZERO; 3];
        let view = StateView {
            p: &p,
            v: &p,
            flock: &[0; 3],
            status: &status,
            lidar: &[[0.0; murmur_world::lidar::N_SECTORS]; 3],
            targets: &[],
        };
        let h = FrameHeader::default();
        // end_step is handed a port it does not use: the threads transport's.
        let (mut port, _agents) = crate::transport::TransportConfig::open_threads(3);
        for step in 0..4u64 {
            w.frame(&h, &view).unwrap();
            let t = 1_000_000 * (step + 1);
            // Robot 0 answers in 10 µs, robot 2 in 50 µs (its decision takes 30).
            w.command(&command(0, t, t + 2_000, t + 7_000, t + 8_000), t + 10_000);
            w.command(
                &command(2, t, t + 5_000, t + 35_000, t + 40_000),
                t + 50_000,
            );
            // A command of no robot of the board is left out.
            w.command(&command(9, t, t, t, t), t);
            w.end_step(&mut port).unwrap();
        }
        let s = made.snapshot(5);
        assert_eq!(s.phase, Phase::Running);
        assert_eq!(s.mode, RunMode::Lockstep);
        assert_eq!((s.planned, s.steps, s.commands), (10, 4, 8));
        assert_eq!(s.failed, vec![1]);
        let decide = s.stages[Stage::Decide as usize];
        assert_eq!(decide.count, 8);
        assert_eq!((decide.p50, decide.max), (5.0, 30.0));
        assert_eq!(s.stages[Stage::Cycle as usize].max, 50.0);
        let order: Vec<u32> = s.slowest.iter().map(|a| a.robot).collect();
        assert_eq!(order, vec![2, 0]);
        assert_eq!(
            (s.slowest[0].reply_us, s.slowest[0].decide_us),
            (50.0, 30.0)
        );
        assert_eq!(made.snapshot(1).slowest.len(), 1);
        // Where the live view listens, as the world bound it, IPv4 or IPv6.
        assert_eq!(s.live, None);
        for addr in ["127.0.0.1:40123", "[::1]:8765", "0.0.0.0:1"] {
            let addr: std::net::SocketAddr = addr.parse().unwrap();
            world_board.set_live(addr);
            assert_eq!(made.snapshot(0).live, Some(addr));
        }
        drop(w);
        assert_eq!(made.snapshot(5).phase, Phase::Ended);
        crate::shared::remove_all(&run);
        assert!(!crate::shared::path(&run, SEGMENT).exists());
    }

    #[test]
    fn the_rings_keep_the_latest_samples_and_an_anonymous_board_works_alike() {
        let board = Arc::new(StatusBoard::anonymous(1).unwrap());
        let w = StatusWriter::new(board.clone(), RunMode::Realtime, 5);
        for k in 0..(RING as u64 + 100) {
            w.sample(Stage::ToWorld, k * 1000);
        }
        let p = board.snapshot(0).stages[Stage::ToWorld as usize];
        assert_eq!(p.count, RING as u64);
        // The oldest 100 samples are gone: the minimum kept is 100 µs.
        assert_eq!(p.max, (RING as f64 + 99.0));
        assert!(p.p50 > 100.0 + RING as f64 / 2.0 - 2.0, "{p:?}");
        assert_eq!(board.snapshot(0).mode, RunMode::Realtime);
        assert_eq!(Stage::Cycle.name(RunMode::Realtime), "tick");
        assert!(StatusBoard::anonymous(0).is_err());
    }
}
