//! Olfati-Saber (2006), Algorithm 3: α-agents (neighbours), β-agents (obstacles) and a
//! γ-agent (the moving target), after `reference/baselines.md` §1.
//!
//! The σ-norm is not scale-free, so the law is evaluated in the paper's units: positions
//! and velocities are scaled by s = 7/d_r (the paper's lattice spacing d = 7), and the
//! resulting acceleration is divided by s. The closed loop is then the paper's, shrunk in
//! space with the same time constants.
//!
//! Obstacles are seen only through the LiDAR sectors (the same observation limits as the
//! learned policy): every sector closer than r' is a local wall through its hit point whose
//! normal is the sector direction.

use crate::policy::RuleBased;
use murmur_world::action;
use murmur_world::{Observation, Vec2, WorldParams};
use std::f32::consts::PI;

/// Parameters in the paper's units (d = 7).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OlfatiSaberParams {
    pub d: f32,
    pub r: f32,
    pub d_obs: f32,
    pub r_obs: f32,
    pub eps: f32,
    pub a: f32,
    pub b: f32,
    pub h_alpha: f32,
    pub h_beta: f32,
    pub c1_alpha: f32,
    pub c1_beta: f32,
    pub c1_gamma: f32,
    pub c2_alpha: f32,
    pub c2_beta: f32,
    pub c2_gamma: f32,
}

impl Default for OlfatiSaberParams {
    fn default() -> Self {
        let (c1a, c1b, c1g) = (1.0f32, 4.5f32, 1.2f32);
        Self {
            d: 7.0,
            r: 1.2 * 7.0,
            d_obs: 0.6 * 7.0,
            r_obs: 1.2 * 0.6 * 7.0,
            eps: 0.1,
            a: 5.0,
            b: 5.0,
            h_alpha: 0.2,
            h_beta: 0.9,
            c1_alpha: c1a,
            c1_beta: c1b,
            c1_gamma: c1g,
            c2_alpha: 2.0 * c1a.sqrt(),
            c2_beta: 2.0 * c1b.sqrt(),
            c2_gamma: 2.0 * c1g.sqrt(),
        }
    }
}

/// The controller; `scale` is s = 7/d_r.
#[derive(Clone, Debug)]
pub struct OlfatiSaber {
    pub p: OlfatiSaberParams,
    scale: f32,
    r_alpha: f32,
    d_alpha: f32,
    d_beta: f32,
}

/// σ1(s) = s / sqrt(1 + s²).
#[inline]
fn sigma1(s: f32) -> f32 {
    s / (1.0 + s * s).sqrt()
}

/// Vector σ1(z) = z / sqrt(1 + |z|²).
#[inline]
fn sigma1_vec(z: Vec2) -> Vec2 {
    z / (1.0 + z.length_squared()).sqrt()
}

/// Bump function ρ_h.
#[inline]
fn bump(s: f32, h: f32) -> f32 {
    if (0.0..h).contains(&s) {
        1.0
    } else if (h..=1.0).contains(&s) {
        0.5 * (1.0 + (PI * (s - h) / (1.0 - h)).cos())
    } else {
        0.0
    }
}

impl OlfatiSaber {
    pub fn new(world: &WorldParams) -> Self {
        Self::with_params(OlfatiSaberParams::default(), world.open.d_r)
    }

    pub fn with_params(p: OlfatiSaberParams, d_r: f32) -> Self {
        let mut s = Self {
            p,
            scale: p.d / d_r,
            r_alpha: 0.0,
            d_alpha: 0.0,
            d_beta: 0.0,
        };
        s.r_alpha = s.sigma_norm_s(p.r);
        s.d_alpha = s.sigma_norm_s(p.d);
        s.d_beta = s.sigma_norm_s(p.d_obs);
        s
    }

    /// σ-norm of a scalar length.
    #[inline]
    fn sigma_norm_s(&self, len: f32) -> f32 {
        ((1.0 + self.p.eps * len * len).sqrt() - 1.0) / self.p.eps
    }

    /// σ-norm ‖z‖σ.
    #[inline]
    fn sigma_norm(&self, z: Vec2) -> f32 {
        ((1.0 + self.p.eps * z.length_squared()).sqrt() - 1.0) / self.p.eps
    }

    /// σ_ε(z), the gradient of the σ-norm.
    #[inline]
    fn sigma_grad(&self, z: Vec2) -> Vec2 {
        z / (1.0 + self.p.eps * z.length_squared()).sqrt()
    }

    #[inline]
    fn phi(&self, s: f32) -> f32 {
        let (a, b) = (self.p.a, self.p.b);
        let c = (a - b).abs() / (4.0 * a * b).sqrt();
        0.5 * ((a + b) * sigma1(s + c) + (a - b))
    }

    #[inline]
    fn phi_alpha(&self, s: f32) -> f32 {
        bump(s / self.r_alpha, self.p.h_alpha) * self.phi(s - self.d_alpha)
    }

    #[inline]
    fn phi_beta(&self, s: f32) -> f32 {
        bump(s / self.d_beta, self.p.h_beta) * (sigma1(s - self.d_beta) - 1.0)
    }

    /// The control law in world units.
    pub fn acceleration(&self, obs: &Observation) -> Vec2 {
        let s = self.scale;
        let p = &self.p;
        let v = obs.v * s;
        let mut u = Vec2::ZERO;
        // α: neighbours within r.
        for nb in &obs.neighbors {
            let z = nb.rel_p * s;
            if z.length() >= p.r {
                continue;
            }
            let zs = self.sigma_norm(z);
            u += p.c1_alpha * self.phi_alpha(zs) * self.sigma_grad(z)
                + p.c2_alpha * bump(zs / self.r_alpha, p.h_alpha) * (nb.rel_v * s);
        }
        // β: each LiDAR sector closer than r' is a wall through its hit point.
        for (k, &dist) in obs.lidar.iter().enumerate() {
            let zl = dist * s;
            if zl >= p.r_obs {
                continue;
            }
            let n = action::direction(k); // sector k is centred on the action direction kπ/16
            let z = n * zl; // q̂ - q
            let p_hat = v - n * n.dot(v); // P v: the wall's tangential velocity
            let zs = self.sigma_norm(z);
            u += p.c1_beta * self.phi_beta(zs) * self.sigma_grad(z)
                + p.c2_beta * bump(zs / self.d_beta, p.h_beta) * (p_hat - v);
        }
        // γ: the moving target.
        u += -p.c1_gamma * sigma1_vec((obs.p - obs.target_p) * s)
            - p.c2_gamma * (v - obs.target_v * s);
        u / s
    }
}

impl RuleBased for OlfatiSaber {
    const NAME: &'static str = "olfati-saber";

    fn accelerate(&mut self, obs: &Observation) -> Vec2 {
        self.acceleration(obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::{Neighbor, N_SECTORS};

    fn obs() -> Observation {
        Observation {
            lidar: [2.0; N_SECTORS],
            ..Default::default()
        }
    }

    fn os() -> OlfatiSaber {
        OlfatiSaber::new(&WorldParams::default())
    }

    #[test]
    fn at_rest_on_the_target_does_nothing() {
        assert_eq!(os().acceleration(&obs()), Vec2::ZERO);
    }

    #[test]
    fn gamma_pulls_towards_a_moving_target() {
        let mut o = obs();
        o.target_p = Vec2::new(3.0, 0.0);
        o.target_v = Vec2::new(0.2, 0.0);
        let a = os().acceleration(&o);
        assert!(a.x > 0.0 && a.y.abs() < 1e-6);
        // By hand, scale 7: u = -1.2 σ1(-21)/7 - 2√1.2 (0 - 1.4)/7.
        let want = (1.2 * 21.0 / (1.0f32 + 441.0).sqrt() + 2.0 * 1.2f32.sqrt() * 1.4) / 7.0;
        assert!((a.x - want).abs() < 1e-5, "{} vs {want}", a.x);
    }

    #[test]
    fn alpha_is_zero_at_the_lattice_spacing_and_repels_when_closer() {
        let c = os();
        let mut o = obs();
        o.neighbors = vec![Neighbor {
            id: 1,
            rel_p: Vec2::new(1.0, 0.0),
            rel_v: Vec2::ZERO,
        }];
        assert!(c.acceleration(&o).length() < 1e-5, "{}", c.acceleration(&o));
        o.neighbors[0].rel_p = Vec2::new(0.5, 0.0);
        assert!(c.acceleration(&o).x < -0.1);
        o.neighbors[0].rel_p = Vec2::new(1.1, 0.0);
        assert!(c.acceleration(&o).x > 0.0);
        // Beyond r = 1.2 d_r a neighbour is ignored.
        o.neighbors[0].rel_p = Vec2::new(1.3, 0.0);
        assert_eq!(c.acceleration(&o), Vec2::ZERO);
    }

    #[test]
    fn alpha_matches_velocities() {
        let mut o = obs();
        o.neighbors = vec![Neighbor {
            id: 1,
            rel_p: Vec2::new(0.0, 1.0),
            rel_v: Vec2::new(0.3, 0.0),
        }];
        let a = os().acceleration(&o);
        // Position term is zero at spacing d; consensus term c2α a_ij (p_j - p_i), scaled back.
        let zs = os().sigma_norm(Vec2::new(0.0, 7.0));
        let aij = bump(zs / os().r_alpha, 0.2);
        assert!((a.x - 2.0 * aij * 0.3).abs() < 1e-5, "{a}");
    }

    #[test]
    fn beta_pushes_away_from_a_close_wall() {
        let mut o = obs();
        o.lidar[0] = 0.3; // a wall 0.3 m ahead along +x
        o.v = Vec2::new(0.2, 0.1);
        let a = os().acceleration(&o);
        assert!(a.x < -0.5, "{a}");
        // The tangential velocity is left alone by the wall (only the target's damping acts).
        let mut o2 = o.clone();
        o2.lidar[0] = 2.0;
        assert!((a.y - os().acceleration(&o2).y).abs() < 1e-5);
    }
}
