//! CFDC — collision-free distributed control on a Gibbs random field (after Guo et al. 2023),
//! as specified in `reference/baselines.md` §3. **This is a reconstruction**: neither the
//! paper's text nor its code was available, so the controller is the implementable reading
//! that baselines.md gives (GRF-MAP by enumeration, after the MRF predictive flocking of
//! arXiv 2306.03505 and the potentials of arXiv 2403.08434).
//!
//! Each robot predicts its own state τ ahead under a constant acceleration `a` and its
//! neighbours at constant velocity, scores the prediction with a local Gibbs energy, and
//! applies the maximum a posteriori candidate, `a* = argmax exp(−H_i(a)) = argmin H_i(a)`:
//! ```text
//! p_i⁺ = p_i + v_i τ + ½ a τ²,   v_i⁺ = v_i + a τ,   p_j⁺ = p_j + v_j τ
//! H_i(a) = Σ_j [ψ_rep(d_ij⁺) + ψ_coh(d_ij⁺) + ψ_align(v_i⁺, v_j)] + Σ_o ψ_obs(δ_io⁺)
//!          + ψ_nav + ψ_smooth
//! ψ_rep(d)   = k_a (1 − sin(π d / (2 r_a)))          d < r_a;   +∞ if d < 2r + δ
//! ψ_coh(d)   = k_c ((min(d, d_in) − d_r) / d_in)²     d ≥ r_a
//! ψ_align    = k_al (1 − cos Δθ_ij)
//! ψ_obs(δ)   = k_o (1 − sin(π δ / (2 r_o)))          δ < r_o;   +∞ if δ < δ_min
//! ψ_nav      = k_p |p_i⁺ − (p_c + v_c τ)|² / d_in² + k_v |v_i⁺ − v_c|²
//! ψ_smooth   = k_s |a − a_i^prev|² / a_max²
//! A = {0} ∪ {ρ (cos θ, sin θ): ρ ∈ {⅓, ⅔, 1}·a_max, θ = 2πk/16}   (49 candidates)
//! ```
//! Modelling choices, all documented at the code:
//! - Obstacles are the local walls of [`crate::local_model`] (one per obstacle, through its
//!   closest LiDAR hit, normal = sector direction); `δ_io⁺ = d_k − n_k·(p_i⁺ − p_i) − r`.
//! - The "+∞" vetoes are kept as a separate violation measure: candidates are ranked by
//!   (total veto violation, H), so a candidate without violation always wins and, when every
//!   candidate is vetoed, the least-violating one is applied rather than an arbitrary one.
//! - Candidates with |v_i⁺| > v_max are rejected, unless they do not increase the speed
//!   (braking is always allowed, so the zero candidate is never rejected).
//! - ψ_coh saturates beyond d_in instead of dropping to zero, so the energy never rewards
//!   leaving a neighbour's sensing range. cos Δθ uses speeds regularised by
//!   `speed_eps` (`v·w / sqrt((|v|²+ε²)(|w|²+ε²))`) so a robot at rest is defined.
//! - ψ_obs continues linearly for δ < 0 (the sine would turn back at δ = −r_o).
//! - The optional mean-field refinement is not used: neighbours are predicted at constant
//!   velocity.
//!
//! The energy, with its analytic gradient and a smooth barrier form, is also the energy of
//! HPFC ([`crate::hpfc`]): [`GrfEnergy`] is that one implementation.

use crate::local_model::{lidar_walls, Wall};
use crate::policy::RuleBased;
use murmur_world::{Observation, Vec2, WorldParams};
use std::f32::consts::{FRAC_PI_2, TAU};

/// Below this length a vector has no direction.
const EPS: f32 = 1e-6;

/// Coefficients of the predictive GRF energy (baselines.md §3 defaults).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CfdcParams {
    /// Prediction horizon τ (s). 1.0.
    pub tau: f32,
    /// Repulsion range r_a (m). d_r (1.0).
    pub r_a: f32,
    /// Repulsion depth k_a. 10.
    pub k_a: f32,
    /// Cohesion weight k_c. 1.
    pub k_c: f32,
    /// Velocity alignment weight k_al. 1.
    pub k_al: f32,
    /// Obstacle range r_o (m). 1.0.
    pub r_o: f32,
    /// Obstacle depth k_o. 10.
    pub k_o: f32,
    /// Position tracking weight k_p. 1.
    pub k_p: f32,
    /// Velocity tracking weight k_v. 1.
    pub k_v: f32,
    /// Smoothness weight k_s. 0.2.
    pub k_s: f32,
    /// Robot–robot safety margin δ (m): veto below a gap of δ. 0.05.
    pub delta: f32,
    /// Robot–obstacle safety margin δ_min (m): veto below a gap of δ_min. 0.05 (= δ).
    pub delta_min: f32,
    /// Speed regulariser ε of the alignment cosine (m/s). 0.05.
    pub speed_eps: f32,
}

impl Default for CfdcParams {
    fn default() -> Self {
        Self {
            tau: 1.0,
            r_a: 1.0,
            k_a: 10.0,
            k_c: 1.0,
            k_al: 1.0,
            r_o: 1.0,
            k_o: 10.0,
            k_p: 1.0,
            k_v: 1.0,
            k_s: 0.2,
            delta: 0.05,
            delta_min: 0.05,
            speed_eps: 0.05,
        }
    }
}

impl CfdcParams {
    /// The defaults with r_a = d_r of the world.
    pub fn for_world(world: &WorldParams) -> Self {
        Self {
            r_a: world.open.d_r,
            ..Self::default()
        }
    }
}

/// The weights that may change with the collision risk (HPFC's risk levels); CFDC always
/// uses [`GrfEnergy::nominal`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Level {
    pub tau: f32,
    pub k_a: f32,
    pub k_o: f32,
}

/// How the collision terms (gap below δ / δ_min) enter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Hardness {
    /// CFDC: the "+∞" vetoes, reported as [`Eval::violation`] (metres of missing gap).
    Veto,
    /// HPFC: the smooth barrier ψ_b(c) = k_b (1/c − 1/c₀) for gaps c < c₀, continued
    /// linearly (same slope) below `floor`, with c the gap to the neighbour or wall.
    Barrier { k_b: f32, c0: f32, floor: f32 },
}

/// One evaluation of H_i(a).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Eval {
    /// The finite part of the energy.
    pub h: f32,
    /// ∇_a H (of the finite part).
    pub grad: Vec2,
    /// Veto violation (0 with [`Hardness::Barrier`]).
    pub violation: f32,
}

/// What robot i knows at one decision, in its own frame (origin at p_i).
#[derive(Clone, Copy, Debug)]
pub struct Local<'a> {
    pub obs: &'a Observation,
    pub walls: &'a [Wall],
    pub a_prev: Vec2,
}

/// The predictive GRF energy H_i of baselines.md §3, shared by CFDC and HPFC.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GrfEnergy {
    pub p: CfdcParams,
    pub radius: f32,
    pub d_r: f32,
    pub d_in: f32,
    pub a_max: f32,
    pub v_max: f32,
}

/// A scalar term and its derivative.
#[derive(Clone, Copy, Debug, Default)]
struct Term {
    value: f32,
    slope: f32,
}

/// k (1 − sin(π x / (2 range))) for x < range, continued linearly below 0; zero beyond.
#[inline]
fn sine_well(x: f32, k: f32, range: f32) -> Term {
    let w = FRAC_PI_2 / range;
    if x >= range {
        Term::default()
    } else if x >= 0.0 {
        Term {
            value: k * (1.0 - (w * x).sin()),
            slope: -k * w * (w * x).cos(),
        }
    } else {
        Term {
            value: k - k * w * x,
            slope: -k * w,
        }
    }
}

/// The collision part of a gap `c`: veto violation or barrier.
#[inline]
fn collision(c: f32, margin: f32, hard: Hardness) -> (Term, f32) {
    match hard {
        Hardness::Veto => (Term::default(), (margin - c).max(0.0)),
        Hardness::Barrier { k_b, c0, floor } => {
            if c >= c0 {
                (Term::default(), 0.0)
            } else if c >= floor {
                let t = Term {
                    value: k_b * (1.0 / c - 1.0 / c0),
                    slope: -k_b / (c * c),
                };
                (t, 0.0)
            } else {
                let slope = -k_b / (floor * floor);
                let t = Term {
                    value: k_b * (1.0 / floor - 1.0 / c0) + slope * (c - floor),
                    slope,
                };
                (t, 0.0)
            }
        }
    }
}

/// The regularised cosine c(v, w) = v·w / sqrt((|v|²+ε²)(|w|²+ε²)) and ∂c/∂v.
#[inline]
fn soft_cosine(v: Vec2, w: Vec2, eps: f32) -> (f32, Vec2) {
    let nv = v.length_squared() + eps * eps;
    let nw = w.length_squared() + eps * eps;
    let norm = (nv * nw).sqrt();
    let c = v.dot(w) / norm;
    (c, w / norm - v * (c / nv))
}

impl GrfEnergy {
    pub fn new(p: CfdcParams, world: &WorldParams) -> Self {
        Self {
            p,
            radius: world.physics.radius,
            d_r: world.open.d_r,
            d_in: world.open.d_in,
            a_max: world.physics.a_max,
            v_max: world.physics.v_max,
        }
    }

    /// The nominal weights (CFDC, HPFC's level 0).
    pub fn nominal(&self) -> Level {
        Level {
            tau: self.p.tau,
            k_a: self.p.k_a,
            k_o: self.p.k_o,
        }
    }

    /// Own displacement p_i⁺ − p_i after τ under acceleration a.
    #[inline]
    pub fn displacement(v: Vec2, a: Vec2, tau: f32) -> Vec2 {
        v * tau + a * (0.5 * tau * tau)
    }

    /// p_j⁺ − p_i⁺ for a neighbour at relative position/velocity (rel_p, rel_v).
    #[inline]
    pub fn predicted_offset(rel_p: Vec2, rel_v: Vec2, a: Vec2, tau: f32) -> Vec2 {
        rel_p + rel_v * tau - a * (0.5 * tau * tau)
    }

    /// H_i(a), its gradient and the veto violation.
    pub fn eval(&self, s: &Local, a: Vec2, lv: Level, hard: Hardness) -> Eval {
        let p = &self.p;
        let o = s.obs;
        let tau = lv.tau;
        let half_tt = 0.5 * tau * tau;
        let v_next = o.v + a * tau;
        let mut h = 0.0;
        let mut grad = Vec2::ZERO;
        let mut violation = 0.0;

        for nb in &o.neighbors {
            let r = Self::predicted_offset(nb.rel_p, nb.rel_v, a, tau);
            let d = r.length();
            // ∂d/∂a = −½τ² r/d.
            let dd_da = if d > EPS {
                r * (-half_tt / d)
            } else {
                Vec2::ZERO
            };
            let mut t = if d < p.r_a {
                sine_well(d, lv.k_a, p.r_a)
            } else {
                let dc = d.min(self.d_in) - self.d_r;
                Term {
                    value: p.k_c * (dc / self.d_in).powi(2),
                    slope: if d <= self.d_in {
                        2.0 * p.k_c * dc / (self.d_in * self.d_in)
                    } else {
                        0.0
                    },
                }
            };
            let (c, viol) = collision(d - 2.0 * self.radius, p.delta, hard);
            t.value += c.value;
            t.slope += c.slope;
            violation += viol;
            h += t.value;
            grad += dd_da * t.slope;

            let (cos, dcos_dv) = soft_cosine(v_next, o.v + nb.rel_v, p.speed_eps);
            h += p.k_al * (1.0 - cos);
            grad += dcos_dv * (-p.k_al * tau);
        }

        let disp = Self::displacement(o.v, a, tau);
        for w in s.walls {
            let delta = w.clearance(disp, self.radius);
            // ∂δ/∂a = −½τ² n.
            let dd_da = w.normal * -half_tt;
            let t = sine_well(delta, lv.k_o, p.r_o);
            let (c, viol) = collision(delta, p.delta_min, hard);
            violation += viol;
            h += t.value + c.value;
            grad += dd_da * (t.slope + c.slope);
        }

        // Tracking the moving target τ ahead.
        let e = (o.p - o.target_p) + disp - o.target_v * tau;
        let ev = v_next - o.target_v;
        let d_in2 = self.d_in * self.d_in;
        h += p.k_p * e.length_squared() / d_in2 + p.k_v * ev.length_squared();
        grad += e * (2.0 * p.k_p * half_tt / d_in2) + ev * (2.0 * p.k_v * tau);

        // Smoothness.
        let da = a - s.a_prev;
        let a2 = self.a_max * self.a_max;
        h += p.k_s * da.length_squared() / a2;
        grad += da * (2.0 * p.k_s / a2);

        Eval { h, grad, violation }
    }
}

/// Number of candidate accelerations: 1 + 3 magnitudes × 16 directions.
pub const N_CANDIDATES: usize = 49;

/// The 49 candidates for a_max: zero, then ⅓, ⅔, 1 × a_max in 16 directions.
pub fn candidates(a_max: f32) -> [Vec2; N_CANDIDATES] {
    std::array::from_fn(|i| {
        if i == 0 {
            Vec2::ZERO
        } else {
            let (ring, k) = ((i - 1) / 16, (i - 1) % 16);
            let rho = (ring + 1) as f32 / 3.0 * a_max;
            let th = TAU * k as f32 / 16.0;
            rho * Vec2::new(th.cos(), th.sin())
        }
    })
}

/// The CFDC controller of one robot.
#[derive(Clone, Debug)]
pub struct Cfdc {
    pub energy: GrfEnergy,
    d_o_max: f32,
    candidates: [Vec2; N_CANDIDATES],
    a_prev: Vec2,
    walls: Vec<Wall>,
}

impl Cfdc {
    pub fn new(world: &WorldParams) -> Self {
        Self::with_params(CfdcParams::for_world(world), world)
    }

    pub fn with_params(p: CfdcParams, world: &WorldParams) -> Self {
        Self {
            energy: GrfEnergy::new(p, world),
            d_o_max: world.open.d_o_max,
            candidates: candidates(world.physics.a_max),
            a_prev: Vec2::ZERO,
            walls: Vec::new(),
        }
    }

    /// The MAP candidate for `obs` (does not update the previous acceleration).
    pub fn select(&mut self, obs: &Observation) -> Vec2 {
        lidar_walls(&obs.lidar, self.d_o_max, &mut self.walls);
        let e = &self.energy;
        let lv = e.nominal();
        let s = Local {
            obs,
            walls: &self.walls,
            a_prev: self.a_prev,
        };
        let speed_cap = e.v_max.max(obs.v.length());
        let mut best = (f32::INFINITY, f32::INFINITY, Vec2::ZERO);
        for &a in &self.candidates {
            if (obs.v + a * lv.tau).length() > speed_cap {
                continue;
            }
            let ev = e.eval(&s, a, lv, Hardness::Veto);
            if (ev.violation, ev.h) < (best.0, best.1) {
                best = (ev.violation, ev.h, a);
            }
        }
        best.2
    }
}

impl RuleBased for Cfdc {
    const NAME: &'static str = "cfdc";

    fn accelerate(&mut self, obs: &Observation) -> Vec2 {
        let accel = if obs.stopped {
            Vec2::ZERO
        } else {
            self.select(obs)
        };
        self.a_prev = accel;
        accel
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::action;
    use murmur_world::{Neighbor, N_SECTORS};

    fn obs() -> Observation {
        Observation {
            lidar: [2.0; N_SECTORS],
            ..Default::default()
        }
    }

    fn cfdc() -> Cfdc {
        Cfdc::new(&WorldParams::default())
    }

    #[test]
    fn candidate_set_has_49_distinct_bounded_entries() {
        let c = candidates(1.0);
        assert_eq!(c[0], Vec2::ZERO);
        assert!((c[1] - Vec2::new(1.0 / 3.0, 0.0)).length() < 1e-6);
        assert!((c[48].length() - 1.0).abs() < 1e-6);
        for i in 0..N_CANDIDATES {
            assert!(c[i].length() <= 1.0 + 1e-6);
            for j in 0..i {
                assert!((c[i] - c[j]).length() > 1e-3, "{i} {j}");
            }
        }
    }

    #[test]
    fn on_the_target_at_its_velocity_picks_zero() {
        let mut o = obs();
        o.p = Vec2::new(1.0, 2.0);
        o.target_p = o.p;
        o.v = Vec2::new(0.3, 0.0);
        o.target_v = o.v;
        assert_eq!(cfdc().select(&o), Vec2::ZERO);
    }

    #[test]
    fn one_close_neighbour_by_hand() {
        // Both at rest, on the target, neighbour 0.5 m along +x. Along −x with magnitude ρ
        // (τ = 1): d⁺ = 0.5 + ρ/2, ψ_nav = (ρ/2)²/1.44 + ρ², ψ_smooth = 0.2ρ², ψ_align = 1
        // for every candidate (v_j = 0).
        //   ρ = 0:   ψ_rep = 10(1 − sin(π/4))     = 2.929                  H − 1 = 2.929
        //   ρ = ⅓:   ψ_rep = 10(1 − sin(π/3))     = 1.340, + 0.130 + 0.022 → 1.492
        //   ρ = ⅔:   ψ_rep = 10(1 − sin(5π/12))   = 0.341, + 0.521 + 0.089 → 0.951
        //   ρ = 1:   |v⁺| = 1 > v_max: rejected
        // Tilted directions only bring the neighbour closer, so a* = (−⅔, 0).
        let mut o = obs();
        o.neighbors = vec![Neighbor {
            id: 1,
            rel_p: Vec2::new(0.5, 0.0),
            rel_v: Vec2::ZERO,
        }];
        let mut c = cfdc();
        let a = c.select(&o);
        assert!((a - Vec2::new(-2.0 / 3.0, 0.0)).length() < 1e-6, "{a}");
        // And the energies agree with the table.
        let walls = [];
        let s = Local {
            obs: &o,
            walls: &walls,
            a_prev: Vec2::ZERO,
        };
        let e = c.energy;
        let h = |rho: f32| {
            e.eval(&s, Vec2::new(-rho, 0.0), e.nominal(), Hardness::Veto)
                .h
                - 1.0
        };
        assert!((h(0.0) - 2.929).abs() < 1e-3, "{}", h(0.0));
        assert!((h(1.0 / 3.0) - 1.492).abs() < 1e-3, "{}", h(1.0 / 3.0));
        assert!((h(2.0 / 3.0) - 0.951).abs() < 1e-3, "{}", h(2.0 / 3.0));
    }

    #[test]
    fn a_wall_straight_ahead_vetoes_driving_on() {
        // Moving at 0.35 m/s towards a wall 0.5 m ahead, target far ahead: coasting would
        // leave a gap of 0.5 − 0.35 − 0.15 = 0 < δ_min after τ, so it must brake.
        let mut o = obs();
        o.v = Vec2::new(0.35, 0.0);
        o.target_p = Vec2::new(5.0, 0.0);
        o.target_v = Vec2::new(0.3, 0.0);
        o.lidar[0] = 0.5;
        let mut c = cfdc();
        let a = c.select(&o);
        let gap = 0.5 - GrfEnergy::displacement(o.v, a, 1.0).x - 0.15;
        assert!(a.x < 0.0 && gap >= 0.05, "{a}, gap {gap}");
        // Without the wall it accelerates towards the target.
        o.lidar[0] = 2.0;
        assert!(c.select(&o).x > 0.0);
    }

    #[test]
    fn squeezed_between_two_escapes_sideways() {
        // Two robots 0.32 m away on either side along x (gap 0.02 < δ): moving along x
        // squeezes one of them, moving along y by ⅔ a_max opens both gaps to
        // sqrt(0.32² + (1/3)²) − 0.3 = 0.162 without violation.
        let mut o = obs();
        o.neighbors = [0.32f32, -0.32]
            .iter()
            .map(|&x| Neighbor {
                id: 1,
                rel_p: Vec2::new(x, 0.0),
                rel_v: Vec2::ZERO,
            })
            .collect();
        let a = cfdc().select(&o);
        assert!(
            a.x.abs() < 1e-6 && (a.y.abs() - 2.0 / 3.0).abs() < 1e-6,
            "{a}"
        );
    }

    #[test]
    fn boxed_in_picks_the_least_violating() {
        // Four robots 0.32 m away in ±x, ±y: every candidate within the speed bound (|a|τ ≤
        // v_max) violates a veto. Staying put costs 4 × 0.03 m; any move shortens some gap by
        // more than it opens others.
        let mut o = obs();
        o.neighbors = (0..4)
            .map(|k| Neighbor {
                id: k,
                rel_p: 0.32 * action::direction(8 * k as usize),
                rel_v: Vec2::ZERO,
            })
            .collect();
        let mut c = cfdc();
        let s = Local {
            obs: &o,
            walls: &[],
            a_prev: Vec2::ZERO,
        };
        let lv = c.energy.nominal();
        assert!(candidates(1.0)
            .iter()
            .filter(|a| a.length() * lv.tau <= 0.8)
            .all(|&a| c.energy.eval(&s, a, lv, Hardness::Veto).violation > 0.0));
        assert_eq!(c.select(&o), Vec2::ZERO);
    }

    #[test]
    fn barrier_gradient_matches_finite_differences() {
        let mut o = obs();
        o.p = Vec2::new(0.3, -0.2);
        o.v = Vec2::new(0.2, 0.1);
        o.target_v = Vec2::new(0.3, 0.0);
        o.neighbors = vec![
            Neighbor {
                id: 1,
                rel_p: Vec2::new(0.7, 0.2),
                rel_v: Vec2::new(-0.1, 0.05),
            },
            Neighbor {
                id: 2,
                rel_p: Vec2::new(-0.4, 0.9),
                rel_v: Vec2::new(0.2, -0.1),
            },
        ];
        o.lidar[4] = 1.1;
        o.lidar[20] = 0.8;
        let c = cfdc();
        let mut walls = Vec::new();
        lidar_walls(&o.lidar, 2.0, &mut walls);
        assert_eq!(walls.len(), 2);
        let s = Local {
            obs: &o,
            walls: &walls,
            a_prev: Vec2::new(0.1, 0.0),
        };
        let hard = Hardness::Barrier {
            k_b: 0.05,
            c0: 0.5,
            floor: 0.01,
        };
        let e = c.energy;
        for a in [
            Vec2::new(0.1, -0.3),
            Vec2::new(-0.5, 0.4),
            Vec2::new(0.8, 0.1),
        ] {
            let g = e.eval(&s, a, e.nominal(), hard).grad;
            let hx = 1e-3;
            let f = |d: Vec2| e.eval(&s, a + d, e.nominal(), hard).h;
            let num = Vec2::new(
                (f(Vec2::X * hx) - f(-Vec2::X * hx)) / (2.0 * hx),
                (f(Vec2::Y * hx) - f(-Vec2::Y * hx)) / (2.0 * hx),
            );
            assert!(
                (g - num).length() < 2e-2 * (1.0 + num.length()),
                "a {a}: {g} vs {num}"
            );
        }
    }

    #[test]
    fn smoke_episode_on_the_paper_grid() {
        crate::local_model::smoke_episode("cfdc");
    }
}
