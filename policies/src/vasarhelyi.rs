//! Vásárhelyi et al. (2018), "Optimized flocking of autonomous drones in confined
//! environments" (Science Robotics 3:eaat3536), after `reference/baselines.md` §2 and the
//! authors' robotsim (`algo_spp_evol.c`, `interactions.c`, `math_utils.c`).
//!
//! Desired velocity, then a first-order velocity tracker:
//! ```text
//! D(r, a, p)  = 0 if r ≤ 0;  r·p if 0 < r·p < a/p;  sqrt(2ar − a²/p²) otherwise   (braking curve)
//! v_rep       = Σ_{j: r_ij < r0_rep} p_rep (r0_rep − r_ij) (p_i − p_j)/r_ij
//! v_frict     = Σ_j C_frict (v_ij − v_ij^max) (v_j − v_i)/v_ij    if v_ij > v_ij^max,
//!               v_ij = |v_j − v_i|,  v_ij^max = max(v_frict, D(r_ij − r0_frict, a_frict, p_frict))
//! v_shill     = Σ_s (|v_s − v_i| − v_is^max) (v_s − v_i)/|v_s − v_i|  if |v_s − v_i| > v_is^max,
//!               v_is^max = D(r_is − r0_shill, a_shill, p_shill),  v_s = v_shill · n̂_s
//! v_nav       = v_c + min(k_p |e|, v_nav,max) e/|e|,   e = p_c − p_i   (replaces v_flock)
//! ṽ           = v_nav + v_rep + v_frict + v_shill;   v_d = ṽ/|ṽ| · min(|ṽ|, v_max)
//! a           = clip((v_d − v_i)/τ, a_max)
//! ```
//! Parameters are the **scaled** column of baselines.md (λ = d_r/25 in length, μ = 0.4/6 in
//! velocity), with these choices:
//! - `p_rep = 0.5 s⁻¹` and `r0_rep = 1.2 m` (scaled: 0.22 and 1.0), as the caveat of
//!   baselines.md suggests for our large robots (2r/d_r = 0.3). With the scaled values the
//!   target term squeezes the flock into contact: on paper-grid seeds 1–3 robot–robot contacts
//!   appeared with 10 robots and on every 30-robot run (success 0.13–0.27); with 0.5 / 1.2 none
//!   with 10 robots and far fewer with 30. 1.2 m is also d_in, so every sensed neighbour
//!   repels. (p_rep = 1 removes robot–robot contacts entirely but pushes more robots into
//!   obstacles.)
//! - Shill agents: one per obstacle, at its closest LiDAR hit (see [`crate::local_model`]),
//!   moving at `v_shill` away from the obstacle (along minus the sector direction). The
//!   distance on the braking curve is measured from the obstacle surface to the robot
//!   *surface*, `r_is = d_k − r`, and `r0_shill = 0.05 m`: the scaled column's "r + 0.05 m from
//!   the obstacle surface" to the robot centre, with r counted once.
//! - There is no arena wall term of its own: arena walls are LiDAR hits like any obstacle.
//! - The robotsim per-term saturation of the repulsion (`V_Rep`) is not applied; the final
//!   speed cap v_max bounds the sum.

use crate::local_model::{lidar_walls, Wall};
use crate::policy::RuleBased;
use murmur_world::{Observation, Vec2, WorldParams};

/// Below this norm a vector has no direction (m or m/s).
const EPS: f32 = 1e-6;

/// The law's parameters; defaults are the scaled column of baselines.md §2 (see the module
/// docs for the two deviations).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VasarhelyiParams {
    /// Repulsion range r0_rep (m). Scaled: 1.0 (= d_r), raised to 1.2 (= d_in; module docs).
    pub r0_rep: f32,
    /// Repulsion gain p_rep (1/s). Scaled: 0.22, raised to 0.5 (module docs).
    pub p_rep: f32,
    /// Friction (alignment) offset r0_frict (m). Scaled: 3.41.
    pub r0_frict: f32,
    /// Friction coefficient C_frict. 0.05.
    pub c_frict: f32,
    /// Velocity slack of friction v_frict (m/s). Scaled: 0.042.
    pub v_frict: f32,
    /// Friction braking-curve gain p_frict (1/s). Scaled: 5.3.
    pub p_frict: f32,
    /// Friction braking-curve deceleration a_frict (m/s²). Scaled: 0.46.
    pub a_frict: f32,
    /// Shill offset r0_shill (m), from the obstacle surface to the robot surface. 0.05.
    pub r0_shill: f32,
    /// Shill agent speed v_shill (m/s). Scaled: 0.91.
    pub v_shill: f32,
    /// Shill braking-curve gain p_shill (1/s). Scaled: 5.9.
    pub p_shill: f32,
    /// Shill braking-curve deceleration a_shill (m/s²). Scaled: 0.34.
    pub a_shill: f32,
    /// Velocity tracking time constant τ (s). Scaled: 0.6.
    pub tau: f32,
    /// Navigation gain k_p (1/s). 0.5.
    pub k_nav: f32,
    /// Navigation speed bound v_nav,max (m/s). 0.4.
    pub v_nav_max: f32,
}

impl Default for VasarhelyiParams {
    fn default() -> Self {
        Self {
            r0_rep: 1.2,
            p_rep: 0.5,
            r0_frict: 3.41,
            c_frict: 0.05,
            v_frict: 0.042,
            p_frict: 5.3,
            a_frict: 0.46,
            r0_shill: 0.05,
            v_shill: 0.91,
            p_shill: 5.9,
            a_shill: 0.34,
            tau: 0.6,
            k_nav: 0.5,
            v_nav_max: 0.4,
        }
    }
}

/// The braking curve D(r, a, p): the largest velocity difference that can still be braked
/// away within distance r with deceleration a (linear gain p near zero).
#[inline]
pub fn braking_curve(r: f32, a: f32, p: f32) -> f32 {
    if r <= 0.0 {
        0.0
    } else if r * p < a / p {
        r * p
    } else {
        (2.0 * a * r - a * a / (p * p)).max(0.0).sqrt()
    }
}

/// `(|w| − limit) · w/|w|` when |w| exceeds `limit`, else zero: the excess of a velocity
/// difference over what the braking curve allows.
#[inline]
fn excess(w: Vec2, limit: f32) -> Vec2 {
    let n = w.length();
    if n > limit && n > EPS {
        w * ((n - limit) / n)
    } else {
        Vec2::ZERO
    }
}

/// The controller of one robot.
#[derive(Clone, Debug)]
pub struct Vasarhelyi {
    pub p: VasarhelyiParams,
    radius: f32,
    a_max: f32,
    v_max: f32,
    d_o_max: f32,
    walls: Vec<Wall>,
}

impl Vasarhelyi {
    pub fn new(world: &WorldParams) -> Self {
        Self::with_params(VasarhelyiParams::default(), world)
    }

    pub fn with_params(p: VasarhelyiParams, world: &WorldParams) -> Self {
        Self {
            p,
            radius: world.physics.radius,
            a_max: world.physics.a_max,
            v_max: world.physics.v_max,
            d_o_max: world.open.d_o_max,
            walls: Vec::new(),
        }
    }

    /// v_rep + v_frict over the neighbours.
    fn neighbour_terms(&self, obs: &Observation) -> (Vec2, Vec2) {
        let p = &self.p;
        let (mut rep, mut frict) = (Vec2::ZERO, Vec2::ZERO);
        for nb in &obs.neighbors {
            let r = nb.rel_p.length();
            if r < p.r0_rep && r > EPS {
                rep += -nb.rel_p * (p.p_rep * (p.r0_rep - r) / r);
            }
            let limit = p
                .v_frict
                .max(braking_curve(r - p.r0_frict, p.a_frict, p.p_frict));
            frict += p.c_frict * excess(nb.rel_v, limit);
        }
        (rep, frict)
    }

    /// v_shill over the walls of the current scan.
    fn shill_term(&self, v: Vec2) -> Vec2 {
        let p = &self.p;
        self.walls
            .iter()
            .map(|w| {
                let v_s = -w.normal * p.v_shill;
                let r_is = w.dist - self.radius;
                excess(
                    v_s - v,
                    braking_curve(r_is - p.r0_shill, p.a_shill, p.p_shill),
                )
            })
            .sum()
    }

    /// v_nav = v_c + min(k_p |e|, v_nav,max) e/|e|.
    fn nav_term(&self, obs: &Observation) -> Vec2 {
        let e = obs.target_p - obs.p;
        let n = e.length();
        let pull = if n > EPS {
            e * ((self.p.k_nav * n).min(self.p.v_nav_max) / n)
        } else {
            Vec2::ZERO
        };
        obs.target_v + pull
    }

    /// The desired velocity v_d, |v_d| ≤ v_max.
    pub fn desired_velocity(&mut self, obs: &Observation) -> Vec2 {
        lidar_walls(&obs.lidar, self.d_o_max, &mut self.walls);
        let (rep, frict) = self.neighbour_terms(obs);
        let v = self.nav_term(obs) + rep + frict + self.shill_term(obs.v);
        v.clamp_length_max(self.v_max)
    }

    /// The commanded acceleration a = clip((v_d − v)/τ, a_max).
    pub fn acceleration(&mut self, obs: &Observation) -> Vec2 {
        let v_d = self.desired_velocity(obs);
        ((v_d - obs.v) / self.p.tau).clamp_length_max(self.a_max)
    }
}

impl RuleBased for Vasarhelyi {
    const NAME: &'static str = "vasarhelyi";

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

    fn vas() -> Vasarhelyi {
        Vasarhelyi::new(&WorldParams::default())
    }

    fn nb(rel_p: Vec2, rel_v: Vec2) -> Neighbor {
        Neighbor {
            id: 1,
            rel_p,
            rel_v,
        }
    }

    #[test]
    fn braking_curve_by_hand() {
        assert_eq!(braking_curve(-0.1, 1.0, 2.0), 0.0);
        // Linear part: r·p = 0.2 < a/p = 0.5.
        assert!((braking_curve(0.1, 1.0, 2.0) - 0.2).abs() < 1e-6);
        // Square-root part: sqrt(2·1·1 − 1/4).
        assert!((braking_curve(1.0, 1.0, 2.0) - 1.75f32.sqrt()).abs() < 1e-6);
        // Continuous at the switch r = a/p².
        let r = 0.25;
        assert!(
            (braking_curve(r - 1e-4, 1.0, 2.0) - braking_curve(r + 1e-4, 1.0, 2.0)).abs() < 1e-3
        );
    }

    #[test]
    fn on_the_target_at_its_velocity_does_nothing() {
        let mut o = obs();
        o.p = Vec2::new(2.0, 1.0);
        o.target_p = o.p;
        o.v = Vec2::new(0.3, 0.0);
        o.target_v = o.v;
        assert!(vas().acceleration(&o).length() < 1e-6);
    }

    #[test]
    fn two_close_robots_push_apart_along_their_line() {
        let mut o = obs();
        o.neighbors = vec![nb(Vec2::new(0.3, 0.4), Vec2::ZERO)]; // r = 0.5 m
        let a = vas().acceleration(&o);
        // v_rep = 0.5·(1.2 − 0.5)·(−0.6, −0.8) = (−0.21, −0.28); a = v_rep/τ.
        let want = Vec2::new(-0.21, -0.28) / 0.6;
        assert!((a - want).length() < 1e-5, "{a} vs {want}");
        // Beyond r0_rep there is no repulsion.
        o.neighbors[0].rel_p = Vec2::new(1.25, 0.0);
        assert!(vas().acceleration(&o).length() < 1e-6);
    }

    #[test]
    fn friction_aligns_with_a_faster_neighbour() {
        let mut o = obs();
        // Beyond r0_rep (no repulsion), well inside r0_frict.
        o.neighbors = vec![nb(Vec2::new(0.0, 1.25), Vec2::new(0.3, 0.0))];
        let a = vas().acceleration(&o);
        // r − r0_frict < 0, so v^max = v_frict: v_frict = 0.05 (0.3 − 0.042) x̂.
        let want = 0.05 * (0.3 - 0.042) / 0.6;
        assert!((a.x - want).abs() < 1e-6 && a.y.abs() < 1e-6, "{a}");
    }

    #[test]
    fn a_wall_straight_ahead_brakes() {
        let mut o = obs();
        o.v = Vec2::new(0.3, 0.0);
        o.target_v = o.v;
        o.lidar[0] = 0.3;
        let a = vas().acceleration(&o);
        // v_is^max = D(0.3 − 0.15 − 0.05) = sqrt(2·0.34·0.1 − 0.34²/5.9²) ≈ 0.254;
        // v_shill = (1.21 − 0.254)(−x̂); ṽ = 0.3 − 0.956 < 0: brake at full a_max.
        let v_max = braking_curve(0.1, 0.34, 5.9);
        assert!((v_max - (0.068f32 - (0.34f32 / 5.9).powi(2)).sqrt()).abs() < 1e-6);
        assert!((a - Vec2::new(-1.0, 0.0)).length() < 1e-5, "{a}");
        // The same wall 1.9 m ahead: the curve allows D(1.7) = sqrt(2·0.34·1.7 − 0.34²/5.9²)
        // ≈ 1.074 < |v_s − v| = 1.21, so only the small excess brakes.
        o.lidar[0] = 1.9;
        let limit = (2.0 * 0.34 * 1.7f32 - (0.34f32 / 5.9).powi(2)).sqrt();
        let a = vas().acceleration(&o);
        let want = -(1.21 - limit) / 0.6;
        assert!(
            (a.x - want).abs() < 1e-5 && a.y.abs() < 1e-6,
            "{a} vs {want}"
        );
    }

    #[test]
    fn a_wall_to_the_side_pushes_mostly_sideways() {
        let mut o = obs();
        o.v = Vec2::new(0.3, 0.0);
        o.target_v = o.v;
        o.lidar[8] = 0.25; // +y
        let a = vas().acceleration(&o);
        assert!(a.y < -0.1, "{a}");
        // v_s − v = (−0.3, −0.91): the shill also brakes a little along x (it is a
        // velocity-matching term), but much less than it pushes away.
        assert!(a.x <= 0.0 && a.x.abs() < a.y.abs(), "{a}");
    }

    #[test]
    fn never_nan_on_degenerate_input() {
        let mut o = obs();
        o.neighbors = vec![nb(Vec2::ZERO, Vec2::ZERO)];
        o.lidar = [0.0; N_SECTORS];
        let a = vas().acceleration(&o);
        assert!(a.is_finite() && a.length() <= 1.0 + 1e-6, "{a}");
    }

    #[test]
    fn smoke_episode_on_the_paper_grid() {
        crate::local_model::smoke_episode("vasarhelyi");
    }
}
