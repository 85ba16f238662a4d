//! The messages of the swarm runtime: fixed `#[repr(C)]` layouts, versioned, zero-copy
//! sendable over iceoryx2 and plain-old-data for the copying transports.
//!
//! - [`FrameHeader`] + payload words: world → every agent, once per step. The payload is one
//!   `[u32]` slice laid out by [`FrameLayout`] as structure of arrays (positions, velocities,
//!   LiDAR sectors, targets, flocks, status), so an agent's [`StateView`] borrows it in place.
//! - [`DistMsg`]: agent i → its neighbours, its 130-action distribution of one step.
//! - [`Command`]: agent i → world, its acceleration for one step plus latency stamps.

use bincode::{Decode, Encode};
use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;
use murmur_world::observation::TargetState;
use murmur_world::{StateView, Vec2, N_ACTIONS, N_SECTORS};

/// Layout version of every message; bump on any change.
pub const MSG_VERSION: u32 = 1;

/// Header of a state frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend, Pod, Zeroable, Encode, Decode)]
#[type_name("murmur.FrameHeader.v1")]
pub struct FrameHeader {
    pub version: u32,
    pub n_robots: u32,
    pub n_flocks: u32,
    /// Fingerprint of the run configuration (scenario parameters, policy, seed): an agent
    /// started with other settings refuses the frame instead of silently diverging.
    pub config_hash: u32,
    pub step: u64,
    pub sim_time: f64,
    /// CLOCK_MONOTONIC ns just before the frame was sent.
    pub stamp_ns: u64,
    /// Non-zero: the run is over, agents exit.
    pub shutdown: u64,
}

/// Word offsets of each array inside a frame payload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameLayout {
    pub n_robots: usize,
    pub n_flocks: usize,
}

impl FrameLayout {
    pub fn new(n_robots: usize, n_flocks: usize) -> Self {
        Self { n_robots, n_flocks }
    }
    fn p(&self) -> usize {
        0
    }
    fn v(&self) -> usize {
        2 * self.n_robots
    }
    fn lidar(&self) -> usize {
        4 * self.n_robots
    }
    fn targets(&self) -> usize {
        self.lidar() + N_SECTORS * self.n_robots
    }
    fn flock(&self) -> usize {
        self.targets() + 4 * self.n_flocks
    }
    fn status(&self) -> usize {
        self.flock() + self.n_robots.div_ceil(2)
    }
    /// Payload length in 32-bit words.
    pub fn words(&self) -> usize {
        self.status() + self.n_robots.div_ceil(4)
    }
    pub fn bytes(&self) -> usize {
        4 * self.words()
    }

    /// Write a swarm state into a payload of exactly `self.words()` words.
    pub fn write(&self, view: &StateView, words: &mut [u32]) {
        let n = self.n_robots;
        assert_eq!(words.len(), self.words(), "payload size");
        assert_eq!(view.p.len(), n);
        assert_eq!(view.targets.len(), self.n_flocks);
        let put = |words: &mut [u32], at: usize, src: &[u32]| {
            words[at..at + src.len()].copy_from_slice(src)
        };
        put(words, self.p(), bytemuck::cast_slice(view.p));
        put(words, self.v(), bytemuck::cast_slice(view.v));
        put(words, self.lidar(), bytemuck::cast_slice(view.lidar));
        put(words, self.targets(), bytemuck::cast_slice(view.targets));
        let flock: &mut [u16] = bytemuck::cast_slice_mut(&mut words[self.flock()..self.status()]);
        flock[..n].copy_from_slice(view.flock);
        flock[n..].fill(0);
        let status: &mut [u8] = bytemuck::cast_slice_mut(&mut words[self.status()..]);
        status[..n].copy_from_slice(view.status);
        status[n..].fill(0);
    }

    /// Borrow a swarm state from a payload (no copy).
    pub fn view<'a>(&self, words: &'a [u32]) -> Result<StateView<'a>, crate::Error> {
        if words.len() != self.words() {
            return Err(crate::Error::Protocol(format!(
                "frame payload has {} words, a frame of {} robots and {} flocks needs {}",
                words.len(),
                self.n_robots,
                self.n_flocks,
                self.words()
            )));
        }
        let n = self.n_robots;
        let flock: &[u16] = bytemuck::cast_slice(&words[self.flock()..self.status()]);
        let status: &[u8] = bytemuck::cast_slice(&words[self.status()..]);
        // A flock id indexes the targets: one out of range would panic whoever reads the
        // view (an observation of that robot), so the frame is refused here.
        if let Some(i) = flock[..n].iter().position(|&f| f as usize >= self.n_flocks) {
            return Err(crate::Error::Protocol(format!(
                "frame: robot {i} has flock id {}, the frame has {} flock(s)",
                flock[i], self.n_flocks
            )));
        }
        Ok(StateView {
            p: bytemuck::cast_slice::<u32, Vec2>(&words[self.p()..self.v()]),
            v: bytemuck::cast_slice::<u32, Vec2>(&words[self.v()..self.lidar()]),
            lidar: bytemuck::cast_slice::<u32, [f32; N_SECTORS]>(
                &words[self.lidar()..self.targets()],
            ),
            targets: bytemuck::cast_slice::<u32, TargetState>(&words[self.targets()..self.flock()]),
            flock: &flock[..n],
            status: &status[..n],
        })
    }
}

/// One robot's action distribution of one step.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend, Pod, Zeroable, Encode, Decode)]
#[type_name("murmur.DistMsg.v1")]
pub struct DistMsg {
    pub version: u32,
    pub robot: u32,
    pub step: u64,
    pub stamp_ns: u64,
    pub probs: [f32; N_ACTIONS],
}

impl Default for DistMsg {
    fn default() -> Self {
        Zeroable::zeroed()
    }
}

/// One robot's command for one step.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend, Pod, Zeroable, Encode, Decode)]
#[type_name("murmur.Command.v1")]
pub struct Command {
    pub version: u32,
    pub robot: u32,
    pub step: u64,
    pub accel: [f32; 2],
    /// The frame's `stamp_ns`, echoed.
    pub frame_stamp_ns: u64,
    /// When the agent had the frame.
    pub recv_ns: u64,
    /// When its decision was made.
    pub decided_ns: u64,
    /// Just before the command was sent.
    pub sent_ns: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_round_trips_through_words() {
        let p = vec![
            Vec2::new(1.0, 2.0),
            Vec2::new(-3.0, 4.5),
            Vec2::new(0.0, 1.0),
        ];
        let v = vec![Vec2::new(0.1, 0.2), Vec2::ZERO, Vec2::new(-0.3, 0.0)];
        let flock = vec![0u16, 1, 1];
        let status = vec![0u8, 1, 6];
        let lidar = vec![[2.0f32; N_SECTORS], [1.0; N_SECTORS], [0.5; N_SECTORS]];
        let targets = vec![
            TargetState {
                p: Vec2::new(5.0, 0.0),
                v: Vec2::X,
            },
            TargetState {
                p: Vec2::new(-5.0, 0.0),
                v: -Vec2::X,
            },
        ];
        let view = StateView {
            p: &p,
            v: &v,
            flock: &flock,
            status: &status,
            lidar: &lidar,
            targets: &targets,
        };
        let layout = FrameLayout::new(3, 2);
        let mut words = vec![0xdead_beef; layout.words()];
        layout.write(&view, &mut words);
        let back = layout.view(&words).unwrap();
        assert_eq!(back.p, &p[..]);
        assert_eq!(back.v, &v[..]);
        assert_eq!(back.flock, &flock[..]);
        assert_eq!(back.status, &status[..]);
        assert_eq!(back.lidar, &lidar[..]);
        assert_eq!(back.targets, &targets[..]);
        assert!(layout.view(&words[1..]).is_err());
    }

    #[test]
    fn a_frame_with_an_out_of_range_flock_id_is_refused() {
        let layout = FrameLayout::new(3, 2);
        let mut words = vec![0u32; layout.words()];
        flock_of(&mut words, &layout)[2] = 2;
        let e = layout.view(&words).unwrap_err().to_string();
        assert!(e.contains("robot 2 has flock id 2"), "{e}");
        flock_of(&mut words, &layout)[2] = 1;
        assert!(layout.view(&words).is_ok());
    }

    fn flock_of<'a>(words: &'a mut [u32], l: &FrameLayout) -> &'a mut [u16] {
        bytemuck::cast_slice_mut(&mut words[l.flock()..l.status()])
    }

    #[test]
    fn layouts_are_fixed() {
        assert_eq!(std::mem::size_of::<FrameHeader>(), 48);
        assert_eq!(std::mem::size_of::<Command>(), 56);
        assert_eq!(std::mem::size_of::<DistMsg>(), 544);
        // 128 robots, 1 flock: 36 words per robot plus 4 per flock plus packed ids/status.
        assert_eq!(FrameLayout::new(128, 1).words(), 128 * 36 + 4 + 64 + 32);
    }
}
