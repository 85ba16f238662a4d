//! One episode of experience as every trainer stores it: per sample (step t, robot i) the
//! observation's features, the neighbours' published distributions (the attention keys),
//! the action, its log-probability and the reward. PPO's value estimates and advantages
//! (`crate::ppo`) and QMIX's replay buffer (`crate::qmix`) both read it.

use crate::nn::{Batch, N_NBR, N_OWN};
use crate::shield::ActionSet;
use murmur_world::{Metrics, N_ACTIONS};

/// One episode's transitions, sample s = t · n + i for step t and robot i.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Episode {
    pub robots: usize,
    pub steps: usize,
    /// Samples × [`N_OWN`].
    pub own: Vec<f32>,
    /// Neighbour rows × [`N_NBR`], packed.
    pub nbr: Vec<f32>,
    /// Per neighbour row: the key-table row holding A_j.
    pub key_rows: Vec<u32>,
    /// Samples + 1 offsets into the neighbour rows.
    pub offsets: Vec<u32>,
    /// Key table, (t · n + j) × 130: robot j's distribution published at step t - 1 (uniform
    /// for t = 0), i.e. what its neighbours read at step t.
    pub dists: Vec<f32>,
    pub actions: Vec<u8>,
    /// log π_old(a|o) at sampling time.
    pub logp: Vec<f32>,
    pub rewards: Vec<f32>,
    /// The robot was not stopped (its command took effect).
    pub active: Vec<bool>,
    /// The observation after the last step (n samples, for bootstrapping; keys: the
    /// distributions of the last step).
    pub last: Batch<f32>,
    /// Critic values V(o) in return units, samples; then V of `last`.
    pub values: Vec<f32>,
    pub last_values: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
    pub metrics: Metrics,
    /// Mean over robots and steps of r_i.
    pub mean_local_reward: f64,
    /// Mean over steps of exp(-H).
    pub mean_global_reward: f64,
    /// Mean of the reward the robots learned from.
    pub mean_reward: f64,
    /// β of the KL to the teacher for this episode's samples (PPO with a `teacher`; 0: none).
    pub teacher_coef: f32,
    /// Which of the run's teachers pulls this episode's samples (an index into the run's list).
    pub teacher: u8,
    /// Per sample the demonstrator's action in the robot's place (empty: no demonstrator):
    /// the nearest action, and its acceleration with the robot's velocity and target
    /// velocity (which decode the actions), for a smoothed target.
    pub demo: Vec<u8>,
    pub demo_accel: Vec<[f32; 6]>,
    /// β_d of the demonstrator's cross-entropy for this episode's samples (0: none).
    pub demo_coef: f32,
    /// Per sample the actions the shield's check finds safe (empty: not checked;
    /// [`ActionSet::ALL`] where nothing is near).
    pub safe: Vec<ActionSet>,
    /// β_s of the safety term −log Σ_{k safe} π_k for this episode's samples (0: none).
    pub shield_coef: f32,
}

impl Episode {
    pub fn samples(&self) -> usize {
        self.actions.len()
    }

    /// The neighbour rows of sample s.
    pub fn nbr_range(&self, s: usize) -> std::ops::Range<usize> {
        self.offsets[s] as usize..self.offsets[s + 1] as usize
    }

    /// Append samples `range` to `batch` (keys gathered from the table if `keys`).
    pub fn push_samples(&self, range: std::ops::Range<usize>, keys: bool, batch: &mut Batch<f32>) {
        for s in range {
            let r = self.nbr_range(s);
            for m in r {
                let key = keys.then(|| {
                    let row = self.key_rows[m] as usize;
                    &self.dists[row * N_ACTIONS..(row + 1) * N_ACTIONS]
                });
                batch.push_neighbor(&self.nbr[m * N_NBR..(m + 1) * N_NBR], key);
            }
            batch.end_sample(&self.own[s * N_OWN..(s + 1) * N_OWN]);
        }
    }

    /// Every robot's observation at step t (t = `steps`: the one after the last step) into
    /// `batch`, with keys if asked.
    pub fn push_frame(&self, t: usize, keys: bool, batch: &mut Batch<f32>) {
        if t == self.steps {
            batch.append(&self.last, keys);
        } else {
            let n = self.robots;
            self.push_samples(t * n..(t + 1) * n, keys, batch);
        }
    }

    /// Every robot's own features at step t (t = `steps`: after the last step), the global
    /// state a centralized critic or the QMIX mixer reads.
    pub fn state_rows(&self, t: usize) -> &[f32] {
        if t == self.steps {
            &self.last.own
        } else {
            &self.own[t * self.robots * N_OWN..(t + 1) * self.robots * N_OWN]
        }
    }

    /// The robot of sample s.
    pub fn robot_of(&self, s: usize) -> u32 {
        (s % self.robots) as u32
    }
}
