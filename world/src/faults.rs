//! Seeded, reproducible faults: lost control cycles (random or in bursts), added latency and
//! jitter, sensor noise on positions and LiDAR, and agents killed at a time (the `[faults]`
//! table of a scenario).
//!
//! The discrete model, which the in-process simulator and lock-step agents apply alike (so a
//! faulty lock-step run still gives the in-process trajectory bit for bit):
//! - every robot has its own random stream, seeded by the run seed and its id, advanced by
//!   [`FaultStream::cycle`] once per control step and by [`FaultStream::perturb`] once per
//!   decision, in that order;
//! - a lost cycle (its frame or its command did not arrive) means the robot keeps its last
//!   command (the world's zero-order hold) and its neighbours keep seeing its last
//!   distribution;
//! - latency is the age of the state a decision sees: frame latency + command latency + a
//!   uniform jitter on each, rounded to whole control steps;
//! - noise is zero-mean Gaussian on the robot's own position, each neighbour's relative
//!   position and each LiDAR sector (clamped to `[0, d_o,max]`).
//!
//! Real-time runs apply drops and latency on the agents' own clocks instead (see the agents
//! crate); noise is the same.

use crate::observation::Observation;
use glam::Vec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// An agent killed at `at_s` seconds of simulated time and, optionally, restarted
/// `restart_after_s` later.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Kill {
    pub robot: u32,
    pub at_s: f32,
    #[serde(default)]
    pub restart_after_s: Option<f32>,
}

/// The `[faults]` table. Everything defaults to "no fault".
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FaultSpec {
    /// Probability that a robot's control cycle is lost (frame or command).
    pub drop: f32,
    /// Mean length of a burst of lost cycles (a Gilbert–Elliott chain); 1: independent.
    pub drop_burst: f32,
    pub frame_latency_ms: f32,
    pub frame_jitter_ms: f32,
    pub command_latency_ms: f32,
    pub command_jitter_ms: f32,
    /// σ (m) of the noise on positions.
    pub position_noise: f32,
    /// σ (m) of the noise on LiDAR sectors.
    pub lidar_noise: f32,
    pub kill: Vec<Kill>,
}

pub use crate::error::FaultError;

fn check(field: &str, v: f32, lo: f32, hi: f32) -> Result<(), FaultError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(FaultError::OutOfRange {
            field: field.to_string(),
            lo,
            hi,
            value: v,
        })
    }
}

impl FaultSpec {
    pub fn validate(&self, robots: usize) -> Result<(), FaultError> {
        check("drop", self.drop, 0.0, 0.99)?;
        if self.drop_burst != 0.0 {
            check("drop_burst", self.drop_burst, 1.0, 1e6)?;
        }
        for (f, v) in [
            ("frame_latency_ms", self.frame_latency_ms),
            ("frame_jitter_ms", self.frame_jitter_ms),
            ("command_latency_ms", self.command_latency_ms),
            ("command_jitter_ms", self.command_jitter_ms),
        ] {
            check(f, v, 0.0, 60_000.0)?;
        }
        check("position_noise", self.position_noise, 0.0, 100.0)?;
        check("lidar_noise", self.lidar_noise, 0.0, 100.0)?;
        for (k, kill) in self.kill.iter().enumerate() {
            if kill.robot as usize >= robots {
                return Err(FaultError::NoSuchRobot {
                    index: k,
                    robot: kill.robot,
                    robots,
                });
            }
            check(&format!("kill[{k}].at_s"), kill.at_s, 0.0, 1e7)?;
            if let Some(d) = kill.restart_after_s {
                check(&format!("kill[{k}].restart_after_s"), d, 0.0, 1e7)?;
            }
        }
        Ok(())
    }

    /// Does anything here change what the robots do?
    pub fn any(&self) -> bool {
        *self != FaultSpec::default()
    }

    /// Total added latency bounds (ms): (fixed, jitter).
    pub fn latency_ms(&self) -> (f32, f32) {
        (
            self.frame_latency_ms + self.command_latency_ms,
            self.frame_jitter_ms + self.command_jitter_ms,
        )
    }

    /// The longest delay in control steps of `dt` seconds.
    pub fn max_delay_steps(&self, dt: f32) -> usize {
        let (l, j) = self.latency_ms();
        ((l + j) / 1000.0 / dt).round() as usize
    }

    /// Is robot `robot`'s agent down at time `t` (s)?
    pub fn killed(&self, robot: usize, t: f32) -> bool {
        self.kill.iter().any(|k| {
            k.robot as usize == robot
                && t >= k.at_s
                && k.restart_after_s.is_none_or(|d| t < k.at_s + d)
        })
    }
}

/// What happens to one robot's control cycle.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Cycle {
    /// Lost: hold the last command, publish no new distribution.
    pub dropped: bool,
    /// The decision sees the state of this many steps ago.
    pub delay_steps: usize,
    /// The latency drawn for this cycle (ms); `delay_steps` is it in whole steps.
    pub delay_ms: f32,
}

/// One robot's fault stream.
#[derive(Clone, Debug)]
pub struct FaultStream {
    spec: FaultSpec,
    dt: f32,
    rng: ChaCha8Rng,
    /// Gilbert–Elliott: in the bad (losing) state.
    bad: bool,
}

impl FaultStream {
    pub fn new(spec: &FaultSpec, seed: u64, robot: u32, dt: f32) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6661_756c_7473_0000);
        rng.set_stream(robot as u64);
        Self {
            spec: spec.clone(),
            dt,
            rng,
            bad: false,
        }
    }

    /// The next control cycle (call once per step).
    pub fn cycle(&mut self) -> Cycle {
        let s = &self.spec;
        let dropped = if s.drop > 0.0 {
            // Stationary loss probability `drop`, mean burst `drop_burst`.
            let burst = s.drop_burst.max(1.0);
            let leave_bad = 1.0 / burst;
            let enter_bad = (s.drop / (1.0 - s.drop) * leave_bad).min(1.0);
            let u: f32 = self.rng.random();
            self.bad = if self.bad {
                u >= leave_bad
            } else {
                u < enter_bad
            };
            self.bad
        } else {
            false
        };
        let (l, j) = (
            s.frame_latency_ms + s.command_latency_ms,
            (s.frame_jitter_ms, s.command_jitter_ms),
        );
        let delay_ms = if l > 0.0 || j.0 > 0.0 || j.1 > 0.0 {
            l + j.0 * self.rng.random::<f32>() + j.1 * self.rng.random::<f32>()
        } else {
            0.0
        };
        Cycle {
            dropped,
            delay_steps: (delay_ms / 1000.0 / self.dt).round() as usize,
            delay_ms,
        }
    }

    fn gauss(&mut self) -> f32 {
        // Box–Muller.
        let u1: f32 = self.rng.random::<f32>().max(f32::MIN_POSITIVE);
        let u2: f32 = self.rng.random();
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }

    /// Add sensor noise to an observation (call once per decision).
    pub fn perturb(&mut self, obs: &mut Observation, d_o_max: f32) {
        let (sp, sl) = (self.spec.position_noise, self.spec.lidar_noise);
        if sp > 0.0 {
            obs.p += Vec2::new(self.gauss(), self.gauss()) * sp;
            for k in 0..obs.neighbors.len() {
                let e = Vec2::new(self.gauss(), self.gauss()) * sp;
                obs.neighbors[k].rel_p += e;
            }
            for k in 0..obs.others.len() {
                let e = Vec2::new(self.gauss(), self.gauss()) * sp;
                obs.others[k].rel_p += e;
            }
        }
        if sl > 0.0 {
            for k in 0..obs.lidar.len() {
                if obs.lidar[k] < d_o_max {
                    let e = self.gauss() * sl;
                    obs.lidar[k] = (obs.lidar[k] + e).clamp(0.0, d_o_max);
                }
            }
        }
    }
}

/// One robot's sensing under the discrete fault model, used alike by the in-process simulator,
/// lock-step agents and `murmur replay --verify`: feed it the true observation of every step,
/// get back the observation to decide on (delayed and noisy), or None for a lost cycle (hold the
/// last command and distribution).
#[derive(Clone, Debug)]
pub struct FaultySensing {
    stream: FaultStream,
    /// Recent true observations, newest first.
    history: std::collections::VecDeque<Observation>,
    depth: usize,
    seen: Observation,
    d_o_max: f32,
}

impl FaultySensing {
    pub fn new(spec: &FaultSpec, seed: u64, robot: u32, dt: f32, d_o_max: f32) -> Self {
        let depth = spec.max_delay_steps(dt) + 1;
        Self {
            stream: FaultStream::new(spec, seed, robot, dt),
            history: std::collections::VecDeque::with_capacity(depth),
            depth,
            seen: Observation::default(),
            d_o_max,
        }
    }

    /// This step's true observation in; the one to decide on out (None: the cycle is lost).
    pub fn next(&mut self, now: &Observation) -> Option<&Observation> {
        let cycle = self.stream.cycle();
        // Recycle the oldest observation's buffers for the newest.
        let mut slot = if self.history.len() == self.depth {
            self.history.pop_back().expect("full")
        } else {
            Observation::default()
        };
        slot.clone_from(now);
        self.history.push_front(slot);
        if cycle.dropped {
            return None;
        }
        let k = cycle.delay_steps.min(self.history.len() - 1);
        self.seen.clone_from(&self.history[k]);
        self.stream.perturb(&mut self.seen, self.d_o_max);
        Some(&self.seen)
    }

    /// Real time: this decision's cycle (lost, and its latency in ms), with the noise added to
    /// `obs` in place (the agent decides on the newest frame; latency holds its command back).
    pub fn next_realtime(&mut self, obs: &mut Observation) -> Cycle {
        let cycle = self.stream.cycle();
        if !cycle.dropped {
            self.stream.perturb(obs, self.d_o_max);
        }
        cycle
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(drop: f32, burst: f32) -> FaultSpec {
        FaultSpec {
            drop,
            drop_burst: burst,
            ..Default::default()
        }
    }

    fn drops(s: &FaultSpec, n: usize) -> Vec<bool> {
        let mut f = FaultStream::new(s, 7, 3, 0.1);
        (0..n).map(|_| f.cycle().dropped).collect()
    }

    #[test]
    fn drops_have_the_asked_rate_and_bursts() {
        for (p, b) in [(0.1f32, 1.0f32), (0.2, 5.0), (0.4, 10.0)] {
            let d = drops(&spec(p, b), 200_000);
            let rate = d.iter().filter(|&&x| x).count() as f32 / d.len() as f32;
            assert!((rate - p).abs() < 0.02, "p {p} b {b}: rate {rate}");
            let bursts = d.windows(2).filter(|w| w[1] && !w[0]).count().max(1);
            let mean = d.iter().filter(|&&x| x).count() as f32 / bursts as f32;
            // Independent drops at p have mean run 1/(1-p); bursts have mean b.
            let want = if b > 1.0 { b } else { 1.0 / (1.0 - p) };
            assert!(
                (mean - want).abs() < 0.1 * want,
                "p {p} b {b}: burst {mean}"
            );
        }
    }

    #[test]
    fn streams_are_reproducible_and_differ_between_robots() {
        let s = FaultSpec {
            drop: 0.3,
            frame_jitter_ms: 300.0,
            position_noise: 0.1,
            ..Default::default()
        };
        let run = |robot| {
            let mut f = FaultStream::new(&s, 1, robot, 0.1);
            (0..50).map(|_| f.cycle()).collect::<Vec<_>>()
        };
        assert_eq!(run(2), run(2));
        assert_ne!(run(2), run(3));
        assert!(run(2).iter().any(|c| c.delay_steps > 0));
        assert!(run(2).iter().all(|c| c.delay_steps <= 3));
    }

    #[test]
    fn latency_in_steps_and_noise() {
        let s = FaultSpec {
            frame_latency_ms: 100.0,
            command_latency_ms: 150.0,
            position_noise: 0.05,
            lidar_noise: 0.1,
            ..Default::default()
        };
        let mut f = FaultStream::new(&s, 1, 0, 0.1);
        // 250 ms at 10 Hz rounds to 3 steps (2.5 → 3).
        assert_eq!(f.cycle().delay_steps, 3);
        assert_eq!(s.max_delay_steps(0.1), 3);
        let mut obs = Observation {
            neighbors: vec![crate::observation::Neighbor {
                id: 1,
                rel_p: Vec2::new(1.0, 0.0),
                rel_v: Vec2::ZERO,
            }],
            lidar: [2.0; crate::N_SECTORS],
            ..Default::default()
        };
        obs.lidar[0] = 0.5;
        let before = obs.clone();
        f.perturb(&mut obs, 2.0);
        assert_ne!(obs.p, before.p);
        assert_ne!(obs.neighbors[0].rel_p, before.neighbors[0].rel_p);
        assert_ne!(obs.lidar[0], 0.5);
        // Free sectors stay free.
        assert_eq!(obs.lidar[1], 2.0);
        assert!(obs.lidar.iter().all(|&d| (0.0..=2.0).contains(&d)));
    }

    #[test]
    fn sensing_delays_by_whole_steps_and_holds_on_a_lost_cycle() {
        let s = FaultSpec {
            command_latency_ms: 200.0,
            ..Default::default()
        };
        let mut f = FaultySensing::new(&s, 1, 0, 0.1, 2.0);
        let obs = |k: usize| Observation {
            id: k as u32,
            ..Default::default()
        };
        // 200 ms at 10 Hz: two steps old, the oldest there is at first.
        let seen: Vec<u32> = (0..5).map(|k| f.next(&obs(k)).unwrap().id).collect();
        assert_eq!(seen, [0, 0, 0, 1, 2]);
        let lossy = FaultSpec {
            drop: 0.5,
            ..Default::default()
        };
        let mut f = FaultySensing::new(&lossy, 1, 0, 0.1, 2.0);
        let lost = (0..1000).filter(|&k| f.next(&obs(k)).is_none()).count();
        assert!((400..600).contains(&lost), "{lost}");
    }

    #[test]
    fn validation_names_the_field_and_kills_follow_the_clock() {
        assert!(spec(1.0, 1.0)
            .validate(4)
            .unwrap_err()
            .to_string()
            .contains("faults.drop"));
        assert!(spec(0.1, 0.5)
            .validate(4)
            .unwrap_err()
            .to_string()
            .contains("drop_burst"));
        let s = FaultSpec {
            kill: vec![Kill {
                robot: 2,
                at_s: 1.0,
                restart_after_s: Some(0.5),
            }],
            ..Default::default()
        };
        s.validate(4).unwrap();
        assert_eq!(s.validate(2).unwrap_err().field(), "kill[0].robot");
        assert!(s
            .validate(2)
            .unwrap_err()
            .to_string()
            .contains("faults.kill[0].robot"));
        assert!(!s.killed(2, 0.9) && s.killed(2, 1.0) && s.killed(2, 1.4) && !s.killed(2, 1.5));
        assert!(!s.killed(1, 1.2));
        assert!(s.any() && !FaultSpec::default().any());
    }
}
