//! The network's input features: observation layout `murmur-v2`.
//!
//! From the per-robot [`Observation`] o_i = {o_ii, {o_ij}, {A_j}, o_io} (paper §III-C):
//!
//! Own features (o_ii, o_io and the nearest robots of other flocks), [`N_OWN`] = 59 numbers:
//!
//! | index  | feature                    | scale                                    |
//! |--------|----------------------------|------------------------------------------|
//! | 0, 1   | (p_i - p_c) / s_p          | s_p = 5 m ([`POS_SCALE`])                |
//! | 2, 3   | v_i / v_max                | v_max = physics.v_max (0.8 m/s)          |
//! | 4, 5   | v_c / v_max                |                                          |
//! | 6      | stopped (0 or 1)           | the robot is stopped after a collision   |
//! | 7..39  | 1 - d_k / d_o,max, k = 0..32 | d_o,max = open.d_o_max (2 m); 0 = nothing in range, 1 = touching |
//! | 39..59 | [`N_OTHERS`] = 4 slots of 5: (p_j - p_i) / d_o,max (2), (v_j - v_i) / v_max (2), 1 | the nearest robots of other flocks in [`Observation::others`], nearest first (ties: lower id); all 0 for an empty slot |
//!
//! Neighbour features (o_ij), [`N_NBR`] = 4 numbers per neighbour j:
//! (p_j - p_i) / d_in (2), (v_j - v_i) / v_max (2).
//!
//! Keys: A_j, the neighbour's 130-action distribution of the previous step, as is.
//!
//! Choices, each for a reason:
//! - Positions enter only as p_i - p_c and p_j - p_i, never absolutely, so the policy is
//!   translation invariant (a flock at (100, 100) behaves like one at the origin).
//! - The frame is not rotated: the action directions are absolute azimuths lπ/16.
//! - v_i - v_c (the continuous rule a_f) is not a separate feature: it is a linear
//!   combination of features 2–5 and the first layer is linear.
//! - s_p = 5 m: a third of the 15 m training arena, so initial offsets stay within ±2 while
//!   c_t2 = 3 m (the tracking energy's zero) maps to 0.6.
//! - LiDAR as proximity 1 - d/d_o,max rather than d/d_o,max, so that "no obstacle" is the
//!   zero input.
//! - The other-flock slots (beyond the paper, whose robots see another flock only in o_io):
//!   a LiDAR sector says where an obstacle is, not that it moves, and a robot of another
//!   flock closes in at up to 2 v_max. With one flock every slot is 0, so the features of
//!   `murmur-v1` are a prefix of these and a v1 network is the v2 network with zero weights
//!   on the slots ([`upgrade_v1_rows`]): it computes exactly the same function.
//!   Four slots: the nearest movers are the ones a decision can still avoid; the LiDAR
//!   covers the rest.
//!
//! The scales are stored in the weights file and used from there at inference, so a policy
//! always sees the features it was trained on. So is the obstacle margin
//! ([`FeatureScales::lidar_margin`], 0 unless set): the sectors 7..39 are computed from
//! d_k - margin for every hit d_k < d_o,max.

use murmur_world::{Neighbor, Observation, WorldParams, N_SECTORS};
use serde::{Deserialize, Serialize};

/// Name of this feature layout (weights files record it).
pub const OBS_LAYOUT: &str = "murmur-v2";
/// Human-readable description of the layout, written into the weights file's metadata.
pub const OBS_LAYOUT_DESCRIPTION: &str = "murmur-v2 own=[(p_i-p_c)/s_p x2, v_i/v_max x2, \
     v_c/v_max x2, stopped, 1-d_k/d_o_max x32, other-flock slots x4 nearest first \
     [(p_j-p_i)/d_o_max x2, (v_j-v_i)/v_max x2, 1]] nbr=[(p_j-p_i)/d_in x2, (v_j-v_i)/v_max x2] \
     key=A_j[130] (previous-step action distribution)";
/// The previous layout, without the other-flock slots; its weights files still load
/// ([`upgrade_v1_rows`]).
pub const OBS_LAYOUT_V1_DESCRIPTION: &str = "murmur-v1 own=[(p_i-p_c)/s_p x2, v_i/v_max x2, \
     v_c/v_max x2, stopped, 1-d_k/d_o_max x32] nbr=[(p_j-p_i)/d_in x2, (v_j-v_i)/v_max x2] \
     key=A_j[130] (previous-step action distribution)";
/// Slots for the nearest robots of other flocks.
pub const N_OTHERS: usize = 4;
/// Features per other-flock slot.
pub const N_OTHER: usize = 5;
/// Own feature count of `murmur-v1`: 2 + 2 + 2 + 1 + 32.
pub const N_OWN_V1: usize = 7 + N_SECTORS;
/// Own feature count: v1's and the other-flock slots.
pub const N_OWN: usize = N_OWN_V1 + N_OTHERS * N_OTHER;

/// A `murmur-v1` weight matrix `[rows, N_OWN_V1]` (row-major) of a layer that reads the own
/// features, as the `murmur-v2` matrix `[rows, N_OWN]` with zero weights on the other-flock
/// slots: the same function of the observation wherever those slots are 0.
pub fn upgrade_v1_rows(w: &[f32]) -> Vec<f32> {
    debug_assert_eq!(w.len() % N_OWN_V1, 0);
    let mut out = Vec::with_capacity(w.len() / N_OWN_V1 * N_OWN);
    for row in w.chunks_exact(N_OWN_V1) {
        out.extend_from_slice(row);
        out.extend(std::iter::repeat_n(0.0, N_OWN - N_OWN_V1));
    }
    out
}
/// Per-neighbour feature count.
pub const N_NBR: usize = 4;
/// Default position scale s_p (m).
pub const POS_SCALE: f32 = 5.0;

/// The scales of the features.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureScales {
    /// s_p (m), for p_i - p_c.
    pub pos: f32,
    /// d_in (m), for p_j - p_i.
    pub d_in: f32,
    /// v_max (m/s), for all velocities.
    pub v_max: f32,
    /// d_o,max (m), for the LiDAR sectors.
    pub d_o_max: f32,
    /// Obstacle margin m (m): the policy reads every LiDAR hit m closer than it is, so it keeps
    /// m more clearance than it learned to keep (obstacle inflation, as a costmap inflates
    /// obstacles). 0 (the default, and every file without the field): the sector as measured.
    #[serde(default)]
    pub lidar_margin: f32,
}

impl FeatureScales {
    /// The scales for a world with these parameters.
    pub fn from_params(p: &WorldParams) -> Self {
        Self {
            pos: POS_SCALE,
            d_in: p.open.d_in,
            v_max: p.physics.v_max,
            d_o_max: p.open.d_o_max,
            lidar_margin: 0.0,
        }
    }

    /// These scales without the obstacle margin: what the world's parameters fix. A teacher
    /// (which reads the trainee's features) and a resumed checkpoint must agree on this part;
    /// the margin may change between stages of a run.
    pub fn of_world(&self) -> Self {
        Self {
            lidar_margin: 0.0,
            ..*self
        }
    }

    /// Every scale finite and > 0, the margin in [0, d_o,max).
    pub fn validate(&self) -> Result<(), crate::Error> {
        for (name, v) in [
            ("scale_pos", self.pos),
            ("scale_d_in", self.d_in),
            ("scale_v_max", self.v_max),
            ("scale_d_o_max", self.d_o_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(crate::error::invalid!(
                    "{name} must be a finite number > 0, got {v}"
                ));
            }
        }
        let m = self.lidar_margin;
        if !(m.is_finite() && (0.0..self.d_o_max).contains(&m)) {
            return Err(crate::error::invalid!(
                "lidar_margin must be a finite number in [0, d_o_max = {}), got {m}",
                self.d_o_max
            ));
        }
        Ok(())
    }

    /// Own features of `obs` into `out` (length [`N_OWN`]).
    #[inline]
    pub fn own(&self, obs: &Observation, out: &mut [f32]) {
        let dp = (obs.p - obs.target_p) / self.pos;
        let v = obs.v / self.v_max;
        let vc = obs.target_v / self.v_max;
        out[0] = dp.x;
        out[1] = dp.y;
        out[2] = v.x;
        out[3] = v.y;
        out[4] = vc.x;
        out[5] = vc.y;
        out[6] = if obs.stopped { 1.0 } else { 0.0 };
        let inv = 1.0 / self.d_o_max;
        for (o, &d) in out[7..N_OWN_V1].iter_mut().zip(&obs.lidar) {
            // A hit (d < d_o,max) is read `lidar_margin` closer; nothing in range stays 0.
            let d = if d < self.d_o_max {
                d - self.lidar_margin
            } else {
                d
            };
            *o = 1.0 - (d * inv).clamp(0.0, 1.0);
        }
        // The nearest N_OTHERS of `obs.others` (ascending by id, so a stable insertion by
        // distance breaks ties by id), without allocating.
        let mut nearest: [(f32, usize); N_OTHERS] = [(f32::INFINITY, usize::MAX); N_OTHERS];
        for (k, o) in obs.others.iter().enumerate() {
            let d2 = o.rel_p.length_squared();
            if d2 < nearest[N_OTHERS - 1].0 {
                let mut s = N_OTHERS - 1;
                while s > 0 && d2 < nearest[s - 1].0 {
                    nearest[s] = nearest[s - 1];
                    s -= 1;
                }
                nearest[s] = (d2, k);
            }
        }
        let slots = &mut out[N_OWN_V1..N_OWN];
        slots.fill(0.0);
        let inv_v = 1.0 / self.v_max;
        for (slot, &(_, k)) in slots.chunks_exact_mut(N_OTHER).zip(&nearest) {
            let Some(o) = obs.others.get(k) else { break };
            let (p, v) = (o.rel_p * inv, o.rel_v * inv_v);
            slot.copy_from_slice(&[p.x, p.y, v.x, v.y, 1.0]);
        }
    }

    /// Features of one neighbour into `out` (length [`N_NBR`]).
    #[inline]
    pub fn neighbor(&self, n: &Neighbor, out: &mut [f32]) {
        let p = n.rel_p / self.d_in;
        let v = n.rel_v / self.v_max;
        out[0] = p.x;
        out[1] = p.y;
        out[2] = v.x;
        out[3] = v.y;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::Vec2;

    #[test]
    fn features_are_relative_and_scaled() {
        let s = FeatureScales::from_params(&WorldParams::default());
        let mut obs = Observation {
            p: Vec2::new(101.0, 100.0),
            v: Vec2::new(0.4, 0.0),
            target_p: Vec2::new(100.0, 100.0),
            target_v: Vec2::new(0.0, -0.8),
            lidar: [2.0; N_SECTORS],
            ..Default::default()
        };
        obs.lidar[5] = 0.5;
        let mut f = [0.0; N_OWN];
        s.own(&obs, &mut f);
        assert_eq!(&f[..7], &[0.2, 0.0, 0.5, 0.0, 0.0, -1.0, 0.0]);
        assert_eq!(f[7 + 5], 0.75);
        assert_eq!(f[7], 0.0);
        // Translation invariance.
        let mut moved = obs.clone();
        moved.p -= Vec2::splat(100.0);
        moved.target_p -= Vec2::splat(100.0);
        let mut g = [0.0; N_OWN];
        s.own(&moved, &mut g);
        assert_eq!(f, g);
        let n = Neighbor {
            id: 3,
            rel_p: Vec2::new(0.6, -1.2),
            rel_v: Vec2::new(0.8, 0.0),
        };
        let mut h = [0.0; N_NBR];
        s.neighbor(&n, &mut h);
        assert!((h[0] - 0.5).abs() < 1e-6 && (h[1] + 1.0).abs() < 1e-6);
        assert_eq!(&h[2..], &[1.0, 0.0]);
        // No other flock: every slot is 0.
        assert!(f[N_OWN_V1..].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn the_obstacle_margin_moves_every_hit_closer_and_leaves_empty_sectors_empty() {
        let s = FeatureScales::from_params(&WorldParams::default());
        let m = FeatureScales {
            lidar_margin: 0.1,
            ..s
        };
        let mut obs = Observation {
            lidar: [2.0; N_SECTORS],
            ..Default::default()
        };
        obs.lidar[3] = 1.0;
        obs.lidar[4] = 0.05; // closer than the margin: read as touching
        let (mut f, mut g) = ([0.0; N_OWN], [0.0; N_OWN]);
        s.own(&obs, &mut f);
        m.own(&obs, &mut g);
        assert_eq!(f[7 + 3], 0.5);
        assert!((g[7 + 3] - 0.55).abs() < 1e-6, "{}", g[7 + 3]);
        assert_eq!(g[7 + 4], 1.0);
        // Nothing in range (d = d_o,max) stays the zero input; other features are untouched.
        assert_eq!(g[7], 0.0);
        for k in (0..N_OWN).filter(|&k| k != 7 + 3 && k != 7 + 4) {
            assert_eq!(f[k], g[k], "feature {k}");
        }
        assert_eq!(m.of_world(), s);
        assert!(FeatureScales {
            lidar_margin: 2.0,
            ..s
        }
        .validate()
        .is_err());
        assert!(FeatureScales {
            lidar_margin: f32::NAN,
            ..s
        }
        .validate()
        .is_err());
    }

    #[test]
    fn other_flock_slots_hold_the_nearest_first() {
        let s = FeatureScales::from_params(&WorldParams::default());
        let other = |id, x: f32, y: f32| Neighbor {
            id,
            rel_p: Vec2::new(x, y),
            rel_v: Vec2::new(-0.8, 0.0),
        };
        let obs = Observation {
            // Ascending ids; distances 1.5, 0.5, 2.0, 0.5 (tie with id 3), 1.0, 1.8.
            others: vec![
                other(2, 1.5, 0.0),
                other(3, 0.0, 0.5),
                other(5, 2.0, 0.0),
                other(7, -0.5, 0.0),
                other(8, 0.0, -1.0),
                other(9, 1.8, 0.0),
            ],
            ..Default::default()
        };
        let mut f = [0.0; N_OWN];
        s.own(&obs, &mut f);
        fn slot(f: &[f32], k: usize) -> &[f32] {
            &f[N_OWN_V1 + k * N_OTHER..N_OWN_V1 + (k + 1) * N_OTHER]
        }
        assert_eq!(slot(&f, 0), &[0.0, 0.25, -1.0, 0.0, 1.0]); // id 3
        assert_eq!(slot(&f, 1), &[-0.25, 0.0, -1.0, 0.0, 1.0]); // id 7 (same distance, higher id)
        assert_eq!(slot(&f, 2), &[0.0, -0.5, -1.0, 0.0, 1.0]); // id 8
        assert_eq!(slot(&f, 3), &[0.75, 0.0, -1.0, 0.0, 1.0]); // id 2
                                                               // Fewer others than slots: the rest are 0.
        let two = Observation {
            others: obs.others[..2].to_vec(),
            ..Default::default()
        };
        s.own(&two, &mut f);
        assert_eq!(slot(&f, 0), &[0.0, 0.25, -1.0, 0.0, 1.0]);
        assert_eq!(slot(&f, 1), &[0.75, 0.0, -1.0, 0.0, 1.0]);
        assert!(f[N_OWN_V1 + 2 * N_OTHER..].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn v1_rows_gain_zero_weights_on_the_slots() {
        let w: Vec<f32> = (0..2 * N_OWN_V1).map(|k| k as f32).collect();
        let u = upgrade_v1_rows(&w);
        assert_eq!(u.len(), 2 * N_OWN);
        assert_eq!(&u[..N_OWN_V1], &w[..N_OWN_V1]);
        assert!(u[N_OWN_V1..N_OWN].iter().all(|&x| x == 0.0));
        assert_eq!(&u[N_OWN..N_OWN + N_OWN_V1], &w[N_OWN_V1..]);
    }
}
