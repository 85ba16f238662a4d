//! The paper's hybrid action space (§III-C): 4 magnitudes × 32 directions plus two
//! continuous rules, 130 actions in all.

use glam::Vec2;
use std::f32::consts::PI;
use std::sync::OnceLock;

/// Number of discrete directions (azimuth lπ/16).
pub const N_DIRECTIONS: usize = 32;
/// Discrete magnitudes M (m/s²).
pub const MAGNITUDES: [f32; 4] = [0.05, 0.1, 0.2, 0.5];
/// Number of discrete actions, 4 × 32.
pub const N_DISCRETE: usize = MAGNITUDES.len() * N_DIRECTIONS;
/// Index of the braking rule a_s = -v_i.
pub const ACTION_BRAKE: usize = N_DISCRETE;
/// Index of the velocity-tracking rule a_f = v_c - v_i.
pub const ACTION_FOLLOW: usize = N_DISCRETE + 1;
/// Size of the whole action space.
pub const N_ACTIONS: usize = N_DISCRETE + 2;

/// A probability distribution over the 130 actions.
pub type ActionDist = [f32; N_ACTIONS];

/// Unit vector of discrete direction `l` (azimuth lπ/16).
#[inline]
pub fn direction(l: usize) -> Vec2 {
    static DIRS: OnceLock<[Vec2; N_DIRECTIONS]> = OnceLock::new();
    DIRS.get_or_init(|| {
        std::array::from_fn(|l| {
            let a = l as f32 * (PI / 16.0);
            Vec2::new(a.cos(), a.sin())
        })
    })[l]
}

/// The acceleration that action `index` commands for a robot with velocity `v` whose flock
/// should move at `v_c`. Panics on an index outside `0..N_ACTIONS` (a programming error).
#[inline]
pub fn decode(index: usize, v: Vec2, v_c: Vec2) -> Vec2 {
    match index {
        ACTION_BRAKE => -v,
        ACTION_FOLLOW => v_c - v,
        i if i < N_DISCRETE => MAGNITUDES[i / N_DIRECTIONS] * direction(i % N_DIRECTIONS),
        i => panic!("action index {i} outside 0..{N_ACTIONS}"),
    }
}

/// The action whose commanded acceleration is closest to `a` (ties to the lower index).
/// Rule-based policies report this as a one-hot distribution so that every policy
/// exchanges the same message with its neighbours.
pub fn nearest(a: Vec2, v: Vec2, v_c: Vec2) -> usize {
    let mut best = 0;
    let mut best_d = f32::INFINITY;
    for i in 0..N_ACTIONS {
        let d = (decode(i, v, v_c) - a).length_squared();
        if d < best_d {
            best_d = d;
            best = i;
        }
    }
    best
}

/// The actions weighted by how close their commanded acceleration is to `a`:
/// p_k ∝ exp(−|decode(k) − a|² / 2σ²) (σ in m/s²), into `out`. Neighbouring directions and
/// magnitudes are nearly the same command, so this is a demonstrator's acceleration as a
/// target distribution; as σ → 0 it becomes [`one_hot`] of [`nearest`].
pub fn soft_nearest(a: Vec2, v: Vec2, v_c: Vec2, sigma: f32, out: &mut ActionDist) {
    let inv = 1.0 / (2.0 * sigma * sigma);
    let d2: [f32; N_ACTIONS] = std::array::from_fn(|k| (decode(k, v, v_c) - a).length_squared());
    let min = d2.iter().copied().fold(f32::INFINITY, f32::min);
    let mut sum = 0.0;
    for (o, &d) in out.iter_mut().zip(&d2) {
        *o = (-(d - min) * inv).exp();
        sum += *o;
    }
    for o in out.iter_mut() {
        *o /= sum;
    }
}

/// A distribution with all mass on `index`.
pub fn one_hot(index: usize) -> ActionDist {
    let mut d = [0.0; N_ACTIONS];
    d[index] = 1.0;
    d
}

/// The uniform distribution, used as "no previous distribution" at the first step.
pub fn uniform() -> ActionDist {
    [1.0 / N_ACTIONS as f32; N_ACTIONS]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn soft_nearest_peaks_at_the_nearest_and_spreads_over_similar_commands() {
        let (v, vc) = (Vec2::new(0.1, 0.0), Vec2::new(0.2, 0.0));
        let a = 0.5 * direction(3) + Vec2::new(0.01, 0.0);
        let mut p = [0.0; N_ACTIONS];
        soft_nearest(a, v, vc, 0.05, &mut p);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let k = nearest(a, v, vc);
        assert_eq!(k, 3 + 3 * N_DIRECTIONS);
        assert!(p.iter().all(|&q| q <= p[k]));
        // The neighbouring directions at 0.5 m/s² share some mass, far ones none.
        assert!(
            p[k + 1] > 0.01 && p[k - 1] > 0.01,
            "{} {}",
            p[k + 1],
            p[k - 1]
        );
        assert!(p[3 * N_DIRECTIONS + 19] < 1e-6);
        // A tiny σ is the one-hot of the nearest action.
        soft_nearest(a, v, vc, 1e-4, &mut p);
        assert!((p[k] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn layout_is_130_actions() {
        assert_eq!(N_ACTIONS, 130);
        assert_eq!(decode(0, Vec2::ZERO, Vec2::ZERO), Vec2::new(0.05, 0.0));
        let a = decode(3 * 32 + 8, Vec2::ZERO, Vec2::ZERO); // 0.5 at azimuth π/2
        assert!((a - Vec2::new(0.0, 0.5)).length() < 1e-6);
        let v = Vec2::new(0.3, -0.1);
        let vc = Vec2::new(0.2, 0.2);
        assert_eq!(decode(ACTION_BRAKE, v, vc), -v);
        assert_eq!(decode(ACTION_FOLLOW, v, vc), vc - v);
    }

    #[test]
    fn nearest_inverts_decode() {
        let v = Vec2::new(0.1, 0.4);
        let vc = Vec2::new(-0.3, 0.0);
        for i in 0..N_ACTIONS {
            assert_eq!(nearest(decode(i, v, vc), v, vc), i, "action {i}");
        }
    }

    #[test]
    fn uniform_sums_to_one() {
        let s: f32 = uniform().iter().sum();
        assert!((s - 1.0).abs() < 1e-5);
    }
}
