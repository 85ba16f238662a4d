//! HPFC — heuristic predictive flocking control (after Zhu, Zhang, Zhu, Hu 2024, arXiv
//! 2407.06812), as specified in `reference/baselines.md` §4. **This is a reconstruction**: only
//! the abstract was available (same GRF idea as CFDC, the control maximises the posterior at a
//! future instant, a gradient-based heuristic replaces the search, several collision-risk
//! levels); no code was found.
//!
//! The energy is CFDC's predictive GRF energy ([`crate::cfdc::GrfEnergy`], the one shared
//! implementation) in its smooth form: the "+∞" vetoes become the barrier
//! `ψ_b(c) = k_b (1/c − 1/c₀)` for gaps c < c₀. Instead of enumerating 49 candidates, each
//! robot descends the energy from its previous acceleration:
//! ```text
//! a⁰ = a_i^prev,   g = ∇_a H_i(a⁰)            (analytic: ∂p⁺/∂a = ½τ² I, ∂v⁺/∂a = τ I)
//! a  = Proj_{|a| ≤ a_max}(a⁰ − η g/|g| · min(|g| η₀, a_max)),  halving the step up to
//!      `backtracks` times until H decreases; `iterations` such steps
//! risk from the smallest gap c and time to collision (TTC):
//!   L0  c > 0.5 m            nominal weights, τ = 1 s
//!   L1  0.2 < c ≤ 0.5 m      k_a, k_o × 3, τ = 0.5 s
//!   L2  c ≤ 0.2 m or TTC < 1 s   emergency: a = a_max · unit(Σ repulsive directions)
//! ```
//! Modelling choices:
//! - Obstacles are the local walls of [`crate::local_model`] (one per obstacle, closest LiDAR
//!   hit, sector direction as normal); neighbours are predicted at constant velocity.
//! - The risk gap c is the smaller of the current gap and the gap predicted τ ahead under a⁰
//!   (an end-point prediction alone can jump over a close pass). TTC is at constant velocity:
//!   to contact (centre distance 2r) for a neighbour, to zero gap for a wall being approached.
//! - The emergency direction sums, over every neighbour and wall at risk (gap ≤ the L1 gap,
//!   or TTC below the bound), the unit direction away from it weighted by 1/gap. If these
//!   cancel (squeezed symmetrically) the robot brakes at a_max instead.
//! - The barrier: k_b = 0.05, c₀ = 0.5 m (the L1 gap), continued linearly below 0.01 m.
//! - There is no v_max rejection as in CFDC: the world clips the speed.

use crate::cfdc::{CfdcParams, GrfEnergy, Hardness, Level, Local};
use crate::local_model::{lidar_walls, Wall};
use crate::policy::RuleBased;
use murmur_world::{Observation, Vec2, WorldParams};

/// Below this length a vector has no direction.
const EPS: f32 = 1e-6;

/// HPFC's parameters; the energy's are CFDC's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HpfcParams {
    /// The predictive GRF energy (τ, k_a, k_o are the level-0 values).
    pub energy: CfdcParams,
    /// Barrier weight k_b. 0.05: 1.0 at a 5 cm gap, 0.1 at 0.5 m before the offset.
    pub k_b: f32,
    /// Barrier range c₀ (m). 0.5 (= the L1 gap).
    pub barrier_range: f32,
    /// Below this gap (m) the barrier continues linearly. 0.01.
    pub barrier_floor: f32,
    /// Step scale η. 1.
    pub eta: f32,
    /// Gradient-to-step gain η₀. 0.1.
    pub eta0: f32,
    /// Gradient steps per decision. 3.
    pub iterations: usize,
    /// Step halvings per gradient step before giving up. 3.
    pub backtracks: usize,
    /// Gap (m) at or below which level 1 applies. 0.5.
    pub l1_gap: f32,
    /// Gap (m) at or below which level 2 (emergency) applies. 0.2.
    pub l2_gap: f32,
    /// TTC (s) below which level 2 applies. 1.
    pub ttc_min: f32,
    /// Prediction horizon at level 1 (s). 0.5.
    pub l1_tau: f32,
    /// Factor on k_a and k_o at level 1. 3.
    pub l1_gain: f32,
}

impl HpfcParams {
    /// The defaults of baselines.md §4 for `world` (r_a = d_r).
    pub fn for_world(world: &WorldParams) -> Self {
        Self {
            energy: CfdcParams::for_world(world),
            k_b: 0.05,
            barrier_range: 0.5,
            barrier_floor: 0.01,
            eta: 1.0,
            eta0: 0.1,
            iterations: 3,
            backtracks: 3,
            l1_gap: 0.5,
            l2_gap: 0.2,
            ttc_min: 1.0,
            l1_tau: 0.5,
            l1_gain: 3.0,
        }
    }
}

/// The collision-risk level of one decision.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Risk {
    L0,
    L1,
    L2,
}

/// Gap and time to collision of one neighbour or wall.
#[derive(Clone, Copy, Debug)]
struct Threat {
    /// Unit direction away from it.
    away: Vec2,
    /// Current gap (m).
    gap_now: f32,
    /// min(current, predicted) gap (m).
    gap: f32,
    /// Time to collision at constant velocity (s), +∞ if not closing.
    ttc: f32,
}

/// Time until |r + w t| = dist for the smallest t ≥ 0 (0 if already closer), +∞ if never.
fn time_to_distance(r: Vec2, w: Vec2, dist: f32) -> f32 {
    let c = r.length_squared() - dist * dist;
    if c <= 0.0 {
        return 0.0;
    }
    let (a, b) = (w.length_squared(), r.dot(w));
    let disc = b * b - a * c;
    if b >= 0.0 || a < EPS * EPS || disc < 0.0 {
        f32::INFINITY
    } else {
        (-b - disc.sqrt()) / a
    }
}

/// The HPFC controller of one robot.
#[derive(Clone, Debug)]
pub struct Hpfc {
    pub p: HpfcParams,
    pub energy: GrfEnergy,
    d_o_max: f32,
    a_prev: Vec2,
    walls: Vec<Wall>,
    threats: Vec<Threat>,
}

impl Hpfc {
    pub fn new(world: &WorldParams) -> Self {
        Self::with_params(HpfcParams::for_world(world), world)
    }

    pub fn with_params(p: HpfcParams, world: &WorldParams) -> Self {
        Self {
            p,
            energy: GrfEnergy::new(p.energy, world),
            d_o_max: world.open.d_o_max,
            a_prev: Vec2::ZERO,
            walls: Vec::new(),
            threats: Vec::new(),
        }
    }

    fn hardness(&self) -> Hardness {
        Hardness::Barrier {
            k_b: self.p.k_b,
            c0: self.p.barrier_range,
            floor: self.p.barrier_floor,
        }
    }

    /// Gaps and TTCs of every neighbour and wall, predicted under `a0` over the nominal τ.
    fn assess(&mut self, obs: &Observation, a0: Vec2) {
        let r2 = 2.0 * self.energy.radius;
        let tau = self.p.energy.tau;
        self.threats.clear();
        for nb in &obs.neighbors {
            let d = nb.rel_p.length();
            let pred = GrfEnergy::predicted_offset(nb.rel_p, nb.rel_v, a0, tau).length();
            self.threats.push(Threat {
                away: if d > EPS { -nb.rel_p / d } else { Vec2::ZERO },
                gap_now: d - r2,
                gap: (d.min(pred)) - r2,
                ttc: time_to_distance(nb.rel_p, nb.rel_v, r2),
            });
        }
        let disp = GrfEnergy::displacement(obs.v, a0, tau);
        for w in &self.walls {
            let now = w.clearance(Vec2::ZERO, self.energy.radius);
            let closing = w.normal.dot(obs.v);
            self.threats.push(Threat {
                away: -w.normal,
                gap_now: now,
                gap: now.min(w.clearance(disp, self.energy.radius)),
                ttc: if closing > EPS {
                    now.max(0.0) / closing
                } else {
                    f32::INFINITY
                },
            });
        }
    }

    /// The risk level from the assessed threats.
    fn risk(&self) -> Risk {
        let gap = self
            .threats
            .iter()
            .map(|t| t.gap)
            .fold(f32::INFINITY, f32::min);
        let ttc = self
            .threats
            .iter()
            .map(|t| t.ttc)
            .fold(f32::INFINITY, f32::min);
        if gap <= self.p.l2_gap || ttc < self.p.ttc_min {
            Risk::L2
        } else if gap <= self.p.l1_gap {
            Risk::L1
        } else {
            Risk::L0
        }
    }

    /// Level 2: a_max along the 1/gap-weighted sum of directions away from every threat, or
    /// full braking if they cancel.
    fn emergency(&self, v: Vec2) -> Vec2 {
        let floor = self.p.barrier_floor;
        let away: Vec2 = self
            .threats
            .iter()
            .filter(|t| t.gap <= self.p.l1_gap || t.ttc < self.p.ttc_min)
            .map(|t| t.away / t.gap_now.max(floor))
            .sum();
        let a_max = self.energy.a_max;
        if away.length() > EPS {
            away.normalize() * a_max
        } else if v.length() > EPS {
            -v.normalize() * a_max
        } else {
            Vec2::ZERO
        }
    }

    /// The energy weights of level `risk` (L0 or L1).
    fn level(&self, risk: Risk) -> Level {
        let nominal = self.energy.nominal();
        match risk {
            Risk::L1 => Level {
                tau: self.p.l1_tau,
                k_a: nominal.k_a * self.p.l1_gain,
                k_o: nominal.k_o * self.p.l1_gain,
            },
            _ => nominal,
        }
    }

    /// Normalised gradient descent with backtracking from `a0`.
    fn descend(&self, s: &Local, a0: Vec2, lv: Level) -> Vec2 {
        let (hard, a_max) = (self.hardness(), self.energy.a_max);
        let mut a = a0.clamp_length_max(a_max);
        let mut cur = self.energy.eval(s, a, lv, hard);
        for _ in 0..self.p.iterations {
            let gn = cur.grad.length();
            if gn.is_nan() || gn <= EPS {
                break;
            }
            let dir = cur.grad / gn;
            let mut step = self.p.eta * (gn * self.p.eta0).min(a_max);
            let mut improved = false;
            for _ in 0..=self.p.backtracks {
                let cand = (a - dir * step).clamp_length_max(a_max);
                let ev = self.energy.eval(s, cand, lv, hard);
                if ev.h < cur.h {
                    (a, cur, improved) = (cand, ev, true);
                    break;
                }
                step *= 0.5;
            }
            if !improved {
                break;
            }
        }
        a
    }

    /// The decision for `obs` and the level it was taken at (does not update a_prev).
    pub fn control(&mut self, obs: &Observation) -> (Vec2, Risk) {
        lidar_walls(&obs.lidar, self.d_o_max, &mut self.walls);
        let a0 = self.a_prev;
        self.assess(obs, a0);
        let risk = self.risk();
        if risk == Risk::L2 {
            return (self.emergency(obs.v), risk);
        }
        let s = Local {
            obs,
            walls: &self.walls,
            a_prev: self.a_prev,
        };
        (self.descend(&s, a0, self.level(risk)), risk)
    }
}

impl RuleBased for Hpfc {
    const NAME: &'static str = "hpfc";

    fn accelerate(&mut self, obs: &Observation) -> Vec2 {
        let accel = if obs.stopped {
            Vec2::ZERO
        } else {
            self.control(obs).0
        };
        self.a_prev = accel;
        accel
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::{Neighbor, N_SECTORS};
    use std::f32::consts::PI;

    fn obs() -> Observation {
        Observation {
            lidar: [2.0; N_SECTORS],
            ..Default::default()
        }
    }

    fn hpfc() -> Hpfc {
        Hpfc::new(&WorldParams::default())
    }

    fn at_x(x: f32) -> Neighbor {
        Neighbor {
            id: 1,
            rel_p: Vec2::new(x, 0.0),
            rel_v: Vec2::ZERO,
        }
    }

    #[test]
    fn time_to_distance_by_hand() {
        // Closing at 1 m/s from 2 m to 0.5 m: 1.5 s.
        let t = time_to_distance(Vec2::new(2.0, 0.0), Vec2::new(-1.0, 0.0), 0.5);
        assert!((t - 1.5).abs() < 1e-6);
        assert_eq!(
            time_to_distance(Vec2::new(2.0, 0.0), Vec2::new(1.0, 0.0), 0.5),
            f32::INFINITY
        );
        // Passing 1 m abeam never comes within 0.5 m.
        let t = time_to_distance(Vec2::new(2.0, 1.0), Vec2::new(-1.0, 0.0), 0.5);
        assert_eq!(t, f32::INFINITY);
        assert_eq!(time_to_distance(Vec2::new(0.3, 0.0), Vec2::ZERO, 0.5), 0.0);
    }

    #[test]
    fn on_the_target_at_its_velocity_does_nothing() {
        let mut o = obs();
        o.p = Vec2::new(-3.0, 1.0);
        o.target_p = o.p;
        o.v = Vec2::new(0.3, 0.0);
        o.target_v = o.v;
        let (a, risk) = hpfc().control(&o);
        assert_eq!(risk, Risk::L0);
        assert!(a.length() < 1e-6, "{a}");
    }

    #[test]
    fn risk_levels_follow_the_gap() {
        let mut h = hpfc();
        let mut o = obs();
        o.neighbors = vec![at_x(0.9)]; // gap 0.6
        assert_eq!(h.control(&o).1, Risk::L0);
        o.neighbors = vec![at_x(0.75)]; // gap 0.45
        assert_eq!(h.control(&o).1, Risk::L1);
        o.neighbors = vec![at_x(0.45)]; // gap 0.15
        assert_eq!(h.control(&o).1, Risk::L2);
        // Gap 0.8 m now and 0.6 m after τ (it passes straight through us), but closing at
        // 2 m/s: TTC 0.4 s.
        o.neighbors = vec![Neighbor {
            id: 1,
            rel_p: Vec2::new(1.1, 0.0),
            rel_v: Vec2::new(-2.0, 0.0),
        }];
        assert_eq!(h.control(&o).1, Risk::L2);
    }

    #[test]
    fn emergency_pushes_straight_away_from_a_close_neighbour() {
        let mut o = obs();
        o.neighbors = vec![Neighbor {
            id: 1,
            rel_p: Vec2::new(0.3, 0.3), // |r| = 0.42, gap 0.12
            rel_v: Vec2::ZERO,
        }];
        let (a, risk) = hpfc().control(&o);
        assert_eq!(risk, Risk::L2);
        let want = -Vec2::new(1.0, 1.0).normalize();
        assert!((a - want).length() < 1e-6, "{a}");
    }

    #[test]
    fn level_one_first_step_by_hand() {
        // Neighbour 0.75 m along +x, all at rest on the target: L1 (τ = 0.5, k_a = 30).
        // At a = 0: d⁺ = 0.75, ∂d/∂a = −½τ² x̂ = −0.125 x̂;
        // ψ_rep' = −30 (π/2) cos(0.375 π), barrier' = −0.05/0.45²;
        // alignment, tracking and smoothness have zero gradient. One step of length
        // min(0.1 |g|, 1) against g.
        let mut p = HpfcParams::for_world(&WorldParams::default());
        p.iterations = 1;
        let mut h = Hpfc::with_params(p, &WorldParams::default());
        let mut o = obs();
        o.neighbors = vec![at_x(0.75)];
        let slope = -30.0 * (PI / 2.0) * (0.375 * PI).cos() - 0.05 / (0.45f32 * 0.45);
        let g = -0.125 * slope;
        let (a, risk) = h.control(&o);
        assert_eq!(risk, Risk::L1);
        assert!(
            (a - Vec2::new(-0.1 * g, 0.0)).length() < 1e-5,
            "{a} vs {}",
            -0.1 * g
        );
        // More iterations keep going the same way and lower the energy further.
        let (a3, _) = hpfc().control(&o);
        assert!(a3.x < a.x && a3.y.abs() < 1e-6, "{a3}");
    }

    #[test]
    fn a_wall_straight_ahead_brakes() {
        // 0.2 m/s towards a wall 0.6 m ahead: gap 0.45 now, 0.25 after τ when coasting,
        // TTC 2.25 s: L1, and the descent brakes.
        let mut o = obs();
        o.v = Vec2::new(0.2, 0.0);
        o.target_v = o.v;
        o.lidar[0] = 0.6;
        let mut h = hpfc();
        let (a, risk) = h.control(&o);
        assert_eq!(risk, Risk::L1);
        assert!(a.x < -0.1 && a.y.abs() < 1e-6, "{a}");
        // 0.45 m ahead the coasting gap after τ is 0.1 m: emergency, full braking away.
        o.lidar[0] = 0.45;
        let (a, risk) = h.control(&o);
        assert_eq!(risk, Risk::L2);
        assert!((a - Vec2::new(-1.0, 0.0)).length() < 1e-6, "{a}");
    }

    #[test]
    fn symmetric_squeeze_brakes() {
        let mut o = obs();
        o.v = Vec2::new(0.0, 0.2);
        o.neighbors = vec![at_x(0.4), at_x(-0.4)];
        let (a, risk) = hpfc().control(&o);
        assert_eq!(risk, Risk::L2);
        assert!((a - Vec2::new(0.0, -1.0)).length() < 1e-6, "{a}");
    }

    #[test]
    fn never_nan_on_degenerate_input() {
        let mut o = obs();
        o.neighbors = vec![at_x(0.0)];
        o.lidar = [0.0; N_SECTORS];
        let (a, _) = hpfc().control(&o);
        assert!(a.is_finite() && a.length() <= 1.0 + 1e-6, "{a}");
    }

    #[test]
    fn smoke_episode_on_the_paper_grid() {
        crate::local_model::smoke_episode("hpfc");
    }
}
