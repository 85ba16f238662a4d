//! The Gibbs-random-field energies of the paper (§IV-A), the global reward exp(-H) and the
//! credit-assigned local rewards r_i (§IV-B).

use crate::lidar::NearestObstacle;
use crate::params::{GrfParams, OpenParams};
use glam::Vec2;

/// Guard for 1/|p|² when two points coincide.
const MIN_DIST2: f32 = 1e-8;

/// Morse position-alignment energy ψ_ij,p(d) = c_p1 [1 - exp(-c_p2 (d - d_r))]² - c_p1.
#[inline]
pub fn morse(d: f32, d_r: f32, c_p1: f32, c_p2: f32) -> f32 {
    let e = 1.0 - (-c_p2 * (d - d_r)).exp();
    c_p1 * e * e - c_p1
}

/// Velocity-alignment energy ψ_ij,v = c_v max(0, -v_jiᵀ p_ji / |p_ji|²).
#[inline]
pub fn velocity_alignment(rel_p: Vec2, rel_v: Vec2, c_v: f32) -> f32 {
    c_v * (-rel_v.dot(rel_p) / rel_p.length_squared().max(MIN_DIST2)).max(0.0)
}

/// Pairwise energy ψ_ij = ψ_ij,p + ψ_ij,v for relative position p_j - p_i and velocity
/// v_j - v_i. Symmetric in i and j.
#[inline]
pub fn pairwise(rel_p: Vec2, rel_v: Vec2, g: &GrfParams, o: &OpenParams) -> f32 {
    morse(rel_p.length(), o.d_r, g.c_p1, g.c_p2) + velocity_alignment(rel_p, rel_v, g.c_v)
}

/// The five unary terms of ψ_i.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Unary {
    /// Motion smoothness c_k |v_i - v_c|².
    pub smoothness: f32,
    /// Control c_c |a_i|².
    pub control: f32,
    /// Tracking c_t1 (|p_i - p_c| - c_t2).
    pub tracking: f32,
    /// Obstacle c_o1 {1 - exp[-c_o2 min(0, d_oi - d_or)]}².
    pub obstacle: f32,
    /// Collision aversion c_b max(0, -v_oiᵀ p_oi / |p_oi|²).
    pub aversion: f32,
}

impl Unary {
    pub fn total(&self) -> f32 {
        self.smoothness + self.control + self.tracking + self.obstacle + self.aversion
    }
}

/// Unary energy ψ_i of a robot at (p, v) that applied `a`, with its flock's target and the
/// nearest obstacle point within LiDAR range (none: the obstacle terms are zero).
pub fn unary(
    p: Vec2,
    v: Vec2,
    a: Vec2,
    target: (Vec2, Vec2),
    nearest: Option<&NearestObstacle>,
    g: &GrfParams,
    o: &OpenParams,
) -> Unary {
    let (pc, vc) = target;
    let (obstacle, aversion) = match nearest {
        Some(n) => {
            let m = 1.0 - (-g.c_o2 * (n.dist - o.d_or).min(0.0)).exp();
            let rel_v = n.vel - v; // v_oi = v_o - v_i
            let brake = (-rel_v.dot(n.rel_p) / n.rel_p.length_squared().max(MIN_DIST2)).max(0.0);
            (g.c_o1 * m * m, o.c_b * brake)
        }
        None => (0.0, 0.0),
    };
    Unary {
        smoothness: g.c_k * (v - vc).length_squared(),
        control: g.c_c * a.length_squared(),
        tracking: g.c_t1 * ((p - pc).length() - g.c_t2),
        obstacle,
        aversion,
    }
}

/// The energies of one swarm state and the rewards derived from them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Energies {
    /// H_u = Σ_i ψ_i
    pub unary: f32,
    /// H_p = |V|/|E| Σ_{(i,j)∈E} ψ_ij over ordered pairs (0 without edges).
    pub pairwise: f32,
    /// Ĥ_p = Σ_i (1/|N_i|) Σ_{j∈N_i} ψ_ij (robots without neighbours add 0).
    pub pairwise_decoupled: f32,
    /// exp(-H) with H = H_u + H_p.
    pub global_reward: f32,
    /// r_i = exp[-ψ_i - (1/|N_i|) Σ_j ψ_ij].
    pub local_rewards: Vec<f32>,
}

/// Pairwise sums of one robot: Σ_j ψ_ij and |N_i|.
pub fn pairwise_sum(
    i_p: Vec2,
    i_v: Vec2,
    nbrs: impl Iterator<Item = (Vec2, Vec2)>,
    g: &GrfParams,
    o: &OpenParams,
) -> (f32, usize) {
    let mut s = 0.0;
    let mut n = 0;
    for (pj, vj) in nbrs {
        s += pairwise(pj - i_p, vj - i_v, g, o);
        n += 1;
    }
    (s, n)
}

/// Combine per-robot unary energies and pairwise sums into the global and local quantities.
/// `pair_sums[i] = (Σ_{j∈N_i} ψ_ij, |N_i|)`.
pub fn combine(unary_i: &[f32], pair_sums: &[(f32, usize)], out: &mut Energies) {
    let n = unary_i.len();
    let h_u: f32 = unary_i.iter().sum();
    let edges: usize = pair_sums.iter().map(|&(_, k)| k).sum();
    let pair_total: f32 = pair_sums.iter().map(|&(s, _)| s).sum();
    let h_p = if edges > 0 {
        n as f32 / edges as f32 * pair_total
    } else {
        0.0
    };
    out.local_rewards.clear();
    let mut h_hat = 0.0;
    for (u, &(s, k)) in unary_i.iter().zip(pair_sums) {
        let mean = if k > 0 { s / k as f32 } else { 0.0 };
        h_hat += mean;
        out.local_rewards.push((-(u + mean)).exp());
    }
    out.unary = h_u;
    out.pairwise = h_p;
    out.pairwise_decoupled = h_hat;
    out.global_reward = (-(h_u + h_p)).exp();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's coefficients (the defaults).
    const G: GrfParams = GrfParams::PAPER;

    fn o() -> OpenParams {
        OpenParams::default()
    }

    #[test]
    fn morse_property_1_minimum_at_d_r() {
        let (d_r, c1, c2) = (1.0, G.c_p1, G.c_p2);
        let m = morse(d_r, d_r, c1, c2);
        for k in 1..2000 {
            let d = k as f32 * 0.002;
            if (d - d_r).abs() > 1e-3 {
                assert!(morse(d, d_r, c1, c2) > m, "d = {d}");
            }
        }
    }

    #[test]
    fn morse_property_2_minimum_value_is_minus_c_p1() {
        assert_eq!(morse(1.0, 1.0, G.c_p1, G.c_p2), -G.c_p1);
        assert_eq!(morse(2.5, 2.5, 0.7, 3.0), -0.7);
    }

    #[test]
    fn morse_property_3_closer_costs_more_than_farther() {
        let d_r = 1.0;
        for k in 1..100 {
            let eps = k as f32 * 0.0099;
            assert!(
                morse(d_r - eps, d_r, G.c_p1, G.c_p2) > morse(d_r + eps, d_r, G.c_p1, G.c_p2),
                "eps = {eps}"
            );
        }
    }

    #[test]
    fn velocity_alignment_only_penalises_approach() {
        let p = Vec2::new(1.0, 0.0);
        assert_eq!(velocity_alignment(p, Vec2::new(0.5, 0.0), 1.0), 0.0); // separating
        assert_eq!(velocity_alignment(p, Vec2::new(0.0, 0.5), 1.0), 0.0); // circling
        assert!((velocity_alignment(p, Vec2::new(-0.5, 0.0), 1.0) - 0.5).abs() < 1e-7);
        assert_eq!(velocity_alignment(Vec2::ZERO, Vec2::X, 1.0), 0.0); // coincident: finite
    }

    /// A triangular α-lattice patch (every neighbour at d_r, d_in = 1.2 d_r).
    fn lattice(rows: usize, cols: usize, d: f32) -> Vec<Vec2> {
        let mut pts = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                let x = c as f32 * d + if r % 2 == 1 { d * 0.5 } else { 0.0 };
                pts.push(Vec2::new(x, r as f32 * d * 3f32.sqrt() / 2.0));
            }
        }
        pts
    }

    fn pair_sums(pts: &[Vec2], vel: &[Vec2], d_in: f32) -> Vec<(f32, usize)> {
        (0..pts.len())
            .map(|i| {
                let nb = (0..pts.len())
                    .filter(|&j| j != i && pts[i].distance(pts[j]) <= d_in)
                    .map(|j| (pts[j], vel[j]));
                pairwise_sum(pts[i], vel[i], nb, &G, &o())
            })
            .collect()
    }

    #[test]
    fn proposition_1_shared_minimum_on_an_alpha_lattice() {
        let o = o();
        let pts = lattice(4, 5, o.d_r);
        let n = pts.len() as f32;
        let vel = vec![Vec2::new(0.3, 0.1); pts.len()];
        let mut e = Energies::default();
        combine(
            &vec![0.0; pts.len()],
            &pair_sums(&pts, &vel, o.d_in),
            &mut e,
        );
        let min = -n * G.c_p1;
        assert!(
            (e.pairwise - min).abs() < 1e-5,
            "H_p {} vs {}",
            e.pairwise,
            min
        );
        assert!(
            (e.pairwise_decoupled - min).abs() < 1e-5,
            "Ĥ_p {} vs {}",
            e.pairwise_decoupled,
            min
        );
        // Any perturbation of the lattice raises both energies above the common minimum.
        let mut rng_state = 12345u32;
        for trial in 0..50 {
            let mut q = pts.clone();
            for p in q.iter_mut() {
                rng_state = rng_state.wrapping_mul(1664525).wrapping_add(1013904223);
                let a = rng_state as f32 / u32::MAX as f32 * std::f32::consts::TAU;
                *p += 0.05 * Vec2::new(a.cos(), a.sin());
            }
            // Approaching velocities also raise ψ_v.
            let mut v2 = vel.clone();
            if trial % 2 == 1 {
                v2[0] += Vec2::new(0.2, 0.0);
            }
            let mut e2 = Energies::default();
            combine(&vec![0.0; q.len()], &pair_sums(&q, &v2, o.d_in), &mut e2);
            assert!(e2.pairwise > min, "trial {trial}: H_p {}", e2.pairwise);
            assert!(
                e2.pairwise_decoupled > min,
                "trial {trial}: Ĥ_p {}",
                e2.pairwise_decoupled
            );
        }
    }

    #[test]
    fn local_reward_by_hand_for_three_robots() {
        // Robots 0 and 1 are 1 m apart and neighbours; robot 2 is 1.1 m from robot 1 and
        // 2.1 m from robot 0 (only 1's neighbour). d_r = 1, d_in = 1.2.
        let o = o();
        let p = [
            Vec2::new(0.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(2.1, 0.0),
        ];
        let v = [
            Vec2::new(0.1, 0.0),
            Vec2::new(0.0, 0.0),
            Vec2::new(-0.1, 0.0),
        ];
        let a = [Vec2::new(0.5, 0.0), Vec2::ZERO, Vec2::new(0.0, 0.2)];
        let target = (Vec2::new(1.0, 1.0), Vec2::new(0.1, 0.0));
        // By hand:
        // ψ_01: d = 1 → morse = -0.03; p_10 = (1,0), v_10 = (-0.1,0): -v·p/|p|² = 0.1 → ψ_v = 1e-4.
        let psi01 = -0.03 + 0.001 * 0.1;
        // ψ_12: d = 1.1 → morse = 0.03 (1 - e^{-0.15})² - 0.03; p_21=(1.1,0), v_21=(-0.1,0):
        //        0.11/1.21 → ψ_v = 0.001 · 0.0909.
        let m = 1.0 - (-1.5f32 * 0.1).exp();
        let psi12 = 0.03 * m * m - 0.03 + 0.001 * (0.11 / 1.21);
        // Unary (no obstacles):
        //  ψ_0 = 0.02·|(0,0)|² + 1e-5·0.25 + 0.005(√2 - 3)
        //  ψ_1 = 0.02·0.01 + 0 + 0.005(1 - 3)
        //  ψ_2 = 0.02·0.04 + 1e-5·0.04 + 0.005(√(1.21+1) - 3)
        let u0 = 0.0 + 1e-5 * 0.25 + 0.005 * (2f32.sqrt() - 3.0);
        let u1 = 0.02 * 0.01 + 0.005 * (1.0 - 3.0);
        let u2 = 0.02 * 0.04 + 1e-5 * 0.04 + 0.005 * ((1.21f32 + 1.0).sqrt() - 3.0);
        let want = [
            (-(u0 + psi01)).exp(),
            (-(u1 + (psi01 + psi12) / 2.0)).exp(),
            (-(u2 + psi12)).exp(),
        ];
        let un: Vec<f32> = (0..3)
            .map(|i| unary(p[i], v[i], a[i], target, None, &G, &o).total())
            .collect();
        let sums = pair_sums(&p, &v, o.d_in);
        assert_eq!(sums.iter().map(|s| s.1).collect::<Vec<_>>(), vec![1, 2, 1]);
        let mut e = Energies::default();
        combine(&un, &sums, &mut e);
        for i in 0..3 {
            assert!(
                (e.local_rewards[i] - want[i]).abs() < 1e-6,
                "r_{i}: {} vs {}",
                e.local_rewards[i],
                want[i]
            );
        }
        // Global: H_p = |V|/|E| Σ ordered pairs = 3/4 · 2(ψ01 + ψ12).
        let h = u0 + u1 + u2 + 0.75 * 2.0 * (psi01 + psi12);
        assert!((e.global_reward - (-h).exp()).abs() < 1e-6);
    }

    #[test]
    fn obstacle_terms() {
        let o = o();
        let far = NearestObstacle {
            rel_p: Vec2::new(0.6, 0.0),
            vel: Vec2::ZERO,
            dist: 0.6,
        };
        let u = unary(
            Vec2::ZERO,
            Vec2::ZERO,
            Vec2::ZERO,
            (Vec2::ZERO, Vec2::ZERO),
            Some(&far),
            &G,
            &o,
        );
        assert_eq!(u.obstacle, 0.0); // beyond d_or
        assert_eq!(u.aversion, 0.0); // not approaching
        let near = NearestObstacle {
            rel_p: Vec2::new(0.25, 0.0),
            vel: Vec2::ZERO,
            dist: 0.25,
        };
        let u = unary(
            Vec2::ZERO,
            Vec2::new(0.5, 0.0),
            Vec2::ZERO,
            (Vec2::ZERO, Vec2::ZERO),
            Some(&near),
            &G,
            &o,
        );
        let m = 1.0 - (2.0f32 * 0.25).exp();
        assert!((u.obstacle - 0.03 * m * m).abs() < 1e-7);
        // v_oi = -0.5 x̂, p_oi = 0.25 x̂: -v·p/|p|² = 0.125/0.0625 = 2.
        assert!((u.aversion - 0.01 * 2.0).abs() < 1e-7);
    }
}
