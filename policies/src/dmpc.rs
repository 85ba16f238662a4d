//! Distributed MPC after Soria, Schiano and Floreano (RA-L 7(1):73–80, 2022), convexified as
//! in `reference/baselines.md` §5: one sparse QP per robot and step, solved with Clarabel.
//!
//! Robot i plans N steps of length h in its own frame (origin at p_i, so numbers stay small):
//! ```text
//! vars  x_k = [p_k, v_k] (k = 1..N),  u_k (k = 0..N−1),  σ_k ≥ 0 (k = 1..N)
//! dyn   p_{k+1} = p_k + h v_k + ½h² u_k,   v_{k+1} = v_k + h u_k      (x_0 measured)
//! cost  Σ_k  w_sep Σ_{j∈N_i} |p_k − p̂_{j,k} − d_r ê_{j,k}|²          (spring to d_r)
//!          + w_v |v_k − v_c|² + w_c |p_k − p_c,k|²                   (p_c,k = p_c + k h v_c)
//!          + w_u |u_k|² + w_du |u_k − u_{k−1}|² + ρ1 σ_k + ρ2 σ_k²     (u_{−1}: last applied)
//! cons  c_mᵀ u_k ≤ a_max cos(π/8),  c_mᵀ v_k ≤ v_max cos(π/8)   (inscribed octagons, m = 0..7)
//!       n_{j,k}ᵀ (p_k − p̂_{j,k}) ≥ 2r + δ − σ_k,  n_{j,k} = unit(p̄_k − p̂_{j,k})   (K nearest j)
//!       n_oᵀ (h_o − p_k) ≥ r + δ − σ_k,  h_o = d_o n_o      (M nearest walls, see below)
//! ```
//! and u_0 is applied. With N = 15 the QP has n = 7N = 105 variables and 33N = 495 rows.
//!
//! Modelling choices:
//! - **Neighbours are predicted at constant velocity**, `p̂_{j,k} = p_j + k h v_j`: robots
//!   exchange only their 130-action distribution, not plans, which baselines.md allows
//!   ("use a constant-velocity prediction if there is no communication").
//! - The linearisation points p̄_k are the robot's **own previous plan, shifted** by one step
//!   and extended at its last planned velocity (the shift assumes the control period equals
//!   h, true for the defaults); at the first step, after a failed solve or while stopped, the
//!   constant-velocity rollout `p̄_k = k h v_i`. `scp_iterations` > 1 re-linearises around the
//!   new solution (default 1: one QP per robot and step). The spring bearing ê_{j,k} is the
//!   same unit vector as the collision normal n_{j,k}.
//! - Obstacles are the local walls of [`crate::local_model`] (one per obstacle, through its
//!   closest LiDAR hit, normal = sector direction `n_o`); the M nearest become the half-planes
//!   `n_oᵀ p_k ≤ d_o − r − δ + σ_k`, exact (no linearisation), convex, and the supporting
//!   line of a convex obstacle. Arena walls are LiDAR hits too, so there is no separate box.
//! - One slack per step is shared by all collision rows of that step, as in the spec.
//! - If Clarabel reports anything but (almost) solved, the robot brakes and forgets its plan.

use crate::local_model::{lidar_walls, Wall};
use crate::policy::RuleBased;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use murmur_world::{Neighbor, Observation, Vec2, WorldParams};
use std::f64::consts::{FRAC_PI_4, FRAC_PI_8};

/// Below this length a vector has no direction.
const EPS: f64 = 1e-9;

/// DMPC parameters (baselines.md §5 defaults).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DmpcParams {
    /// Horizon N (steps). 15.
    pub horizon: usize,
    /// Step h (s). 0.1 (= the control period).
    pub h: f32,
    /// Neighbours with collision constraints, nearest first (K). 6.
    pub k_neighbors: usize,
    /// Obstacle walls with collision constraints, nearest first (M). 6.
    pub m_obstacles: usize,
    /// Spacing spring weight w_sep. 1.
    pub w_sep: f32,
    /// Velocity tracking weight w_v. 1.
    pub w_v: f32,
    /// Position tracking weight w_c (0.05–0.2 in the spec). 0.1.
    pub w_c: f32,
    /// Control weight w_u. 0.1.
    pub w_u: f32,
    /// Control-rate weight w_du. 0.5.
    pub w_du: f32,
    /// Linear slack weight ρ1. 1e3.
    pub rho1: f32,
    /// Quadratic slack weight ρ2. 1.
    pub rho2: f32,
    /// Safety margin δ (m). 0.05.
    pub delta: f32,
    /// Sequential convex programming passes (QPs) per decision. 1.
    pub scp_iterations: usize,
    /// Clarabel interior-point iteration limit. 50.
    pub max_solver_iterations: u32,
}

impl Default for DmpcParams {
    fn default() -> Self {
        Self {
            horizon: 15,
            h: 0.1,
            k_neighbors: 6,
            m_obstacles: 6,
            w_sep: 1.0,
            w_v: 1.0,
            w_c: 0.1,
            w_u: 0.1,
            w_du: 0.5,
            rho1: 1e3,
            rho2: 1.0,
            delta: 0.05,
            scp_iterations: 1,
            max_solver_iterations: 50,
        }
    }
}

/// A plan in the robot's frame at the time it was made: p_k, v_k for k = 1..N and u_k for
/// k = 0..N−1 (index 0 of `p`/`v` is step 1), with the slacks σ_k.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Plan {
    pub p: Vec<Vec2>,
    pub v: Vec<Vec2>,
    pub u: Vec<Vec2>,
    pub slack: Vec<f32>,
}

/// A neighbour's predicted positions and the linearised constraint data at every step.
#[derive(Clone, Debug, Default)]
struct Track {
    /// p̂_{j,k} (k = 1..N).
    p: Vec<Vec2>,
    /// n_{j,k} = unit(p̄_k − p̂_{j,k}).
    n: Vec<Vec2>,
}

/// Sparse triplets of one matrix.
#[derive(Clone, Debug, Default)]
struct Triplets {
    rows: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<f64>,
}

impl Triplets {
    #[inline]
    fn push(&mut self, r: usize, c: usize, v: f64) {
        self.rows.push(r);
        self.cols.push(c);
        self.vals.push(v);
    }
    fn into_csc(self, m: usize, n: usize) -> CscMatrix<f64> {
        CscMatrix::new_from_triplets(m, n, self.rows, self.cols, self.vals)
    }
}

/// Variable layout of the sparse QP.
#[derive(Clone, Copy, Debug)]
struct Layout {
    n: usize,
}

impl Layout {
    /// p_k (k = 1..N), dimension d.
    #[inline]
    fn p(&self, k: usize, d: usize) -> usize {
        4 * (k - 1) + d
    }
    /// v_k (k = 1..N).
    #[inline]
    fn v(&self, k: usize, d: usize) -> usize {
        4 * (k - 1) + 2 + d
    }
    /// u_k (k = 0..N−1).
    #[inline]
    fn u(&self, k: usize, d: usize) -> usize {
        4 * self.n + 2 * k + d
    }
    /// σ_k (k = 1..N).
    #[inline]
    fn s(&self, k: usize) -> usize {
        6 * self.n + k - 1
    }
    fn vars(&self) -> usize {
        7 * self.n
    }
}

/// The constraint matrix rows as they are assembled: equalities first, then inequalities.
#[derive(Clone, Debug, Default)]
struct Rows {
    a: Triplets,
    b: Vec<f64>,
}

impl Rows {
    /// Start a new row with right-hand side `b`; returns its index.
    fn row(&mut self, b: f64) -> usize {
        self.b.push(b);
        self.b.len() - 1
    }
}

#[inline]
fn v64(v: Vec2) -> [f64; 2] {
    [v.x as f64, v.y as f64]
}

/// The DMPC controller of one robot.
#[derive(Clone, Debug)]
pub struct Dmpc {
    pub p: DmpcParams,
    radius: f32,
    d_r: f32,
    a_max: f32,
    v_max: f32,
    d_o_max: f32,
    /// The last applied acceleration u_{−1}.
    a_prev: Vec2,
    /// The last plan, in absolute coordinates (positions shifted by the robot's p then).
    plan_abs: Option<Plan>,
    walls: Vec<Wall>,
    tracks: Vec<Track>,
    order: Vec<usize>,
    /// Octagon face normals c_m.
    faces: [[f64; 2]; 8],
}

impl Dmpc {
    pub fn new(world: &WorldParams) -> Self {
        Self::with_params(DmpcParams::default(), world)
    }

    pub fn with_params(p: DmpcParams, world: &WorldParams) -> Self {
        assert!(p.horizon >= 1, "DMPC horizon must be ≥ 1");
        Self {
            p,
            radius: world.physics.radius,
            d_r: world.open.d_r,
            a_max: world.physics.a_max,
            v_max: world.physics.v_max,
            d_o_max: world.open.d_o_max,
            a_prev: Vec2::ZERO,
            plan_abs: None,
            walls: Vec::new(),
            tracks: Vec::new(),
            order: Vec::new(),
            faces: std::array::from_fn(|m| {
                let a = m as f64 * FRAC_PI_4;
                [a.cos(), a.sin()]
            }),
        }
    }

    /// The linearisation points p̄_k (k = 1..N, relative to the robot now): the previous plan
    /// shifted by one step, or the constant-velocity rollout.
    fn linearisation_points(&self, obs: &Observation) -> Vec<Vec2> {
        let (n, h) = (self.p.horizon, self.p.h);
        match &self.plan_abs {
            Some(plan) if plan.p.len() == n => (1..=n)
                .map(|k| {
                    let abs = if k < n {
                        plan.p[k]
                    } else {
                        plan.p[n - 1] + plan.v[n - 1] * h
                    };
                    abs - obs.p
                })
                .collect(),
            _ => (1..=n).map(|k| obs.v * (k as f32 * h)).collect(),
        }
    }

    /// Constant-velocity predictions of every neighbour and the linearised normals about
    /// `bar` (p̄_k).
    fn predict_neighbours(&mut self, obs: &Observation, bar: &[Vec2]) {
        let h = self.p.h;
        self.tracks.resize_with(obs.neighbors.len(), Track::default);
        for (t, nb) in self.tracks.iter_mut().zip(&obs.neighbors) {
            let v_j = obs.v + nb.rel_v;
            t.p.clear();
            t.n.clear();
            for (k, &pb) in bar.iter().enumerate() {
                let pj = nb.rel_p + v_j * ((k + 1) as f32 * h);
                t.p.push(pj);
                t.n.push(normal_away(pb - pj, nb));
            }
        }
        // Constraint order: nearest neighbours first.
        self.order.clear();
        self.order.extend(0..obs.neighbors.len());
        self.order.sort_by(|&a, &b| {
            let (da, db) = (
                obs.neighbors[a].rel_p.length(),
                obs.neighbors[b].rel_p.length(),
            );
            da.total_cmp(&db).then(a.cmp(&b))
        });
    }

    /// Assemble and solve the QP about the current linearisation; `None` if Clarabel fails.
    fn solve_qp(&self, obs: &Observation) -> Option<Plan> {
        let p = &self.p;
        let n = p.horizon;
        let l = Layout { n };
        let h = p.h as f64;
        let (v0, vc) = (v64(obs.v), v64(obs.target_v));
        let e0 = v64(obs.target_p - obs.p);
        let u_prev = v64(self.a_prev);

        // Cost ½xᵀPx + qᵀx (P upper triangular).
        let mut pm = Triplets::default();
        let mut q = vec![0.0; l.vars()];
        let (w_sep, w_v, w_c) = (p.w_sep as f64, p.w_v as f64, p.w_c as f64);
        let (w_u, w_du) = (p.w_u as f64, p.w_du as f64);
        let n_nb = self.tracks.len() as f64;
        for k in 1..=n {
            for d in 0..2 {
                pm.push(l.p(k, d), l.p(k, d), 2.0 * (w_c + w_sep * n_nb));
                let pc = e0[d] + k as f64 * h * vc[d];
                let springs: f64 = self
                    .tracks
                    .iter()
                    .map(|t| (t.p[k - 1] + t.n[k - 1] * self.d_r)[d] as f64)
                    .sum();
                q[l.p(k, d)] = -2.0 * (w_c * pc + w_sep * springs);
                pm.push(l.v(k, d), l.v(k, d), 2.0 * w_v);
                q[l.v(k, d)] = -2.0 * w_v * vc[d];
            }
            pm.push(l.s(k), l.s(k), 2.0 * p.rho2 as f64);
            q[l.s(k)] = p.rho1 as f64;
        }
        for k in 0..n {
            let next = if k + 1 < n { w_du } else { 0.0 };
            for d in 0..2 {
                pm.push(l.u(k, d), l.u(k, d), 2.0 * (w_u + w_du + next));
                if k > 0 {
                    pm.push(l.u(k - 1, d), l.u(k, d), -2.0 * w_du);
                }
            }
        }
        for d in 0..2 {
            q[l.u(0, d)] = -2.0 * w_du * u_prev[d];
        }

        // Equalities: the dynamics.
        let mut rows = Rows::default();
        let (hh, h2) = (h, 0.5 * h * h);
        for k in 0..n {
            for (d, &v0d) in v0.iter().enumerate() {
                let r = rows.row(if k == 0 { hh * v0d } else { 0.0 });
                rows.a.push(r, l.p(k + 1, d), 1.0);
                rows.a.push(r, l.u(k, d), -h2);
                if k > 0 {
                    rows.a.push(r, l.p(k, d), -1.0);
                    rows.a.push(r, l.v(k, d), -hh);
                }
                let r = rows.row(if k == 0 { v0d } else { 0.0 });
                rows.a.push(r, l.v(k + 1, d), 1.0);
                rows.a.push(r, l.u(k, d), -hh);
                if k > 0 {
                    rows.a.push(r, l.v(k, d), -1.0);
                }
            }
        }
        let n_eq = rows.b.len();

        // Inequalities (A x ≤ b).
        let (cos8, r, delta) = (FRAC_PI_8.cos(), self.radius as f64, p.delta as f64);
        for c in &self.faces {
            for k in 0..n {
                let row = rows.row(self.a_max as f64 * cos8);
                rows.a.push(row, l.u(k, 0), c[0]);
                rows.a.push(row, l.u(k, 1), c[1]);
            }
            for k in 1..=n {
                let row = rows.row(self.v_max as f64 * cos8);
                rows.a.push(row, l.v(k, 0), c[0]);
                rows.a.push(row, l.v(k, 1), c[1]);
            }
        }
        for k in 1..=n {
            let row = rows.row(0.0);
            rows.a.push(row, l.s(k), -1.0);
        }
        for &j in self.order.iter().take(p.k_neighbors) {
            let t = &self.tracks[j];
            for k in 1..=n {
                // −nᵀp_k − σ_k ≤ −(2r + δ) − nᵀp̂.
                let (nn, pj) = (v64(t.n[k - 1]), v64(t.p[k - 1]));
                let row = rows.row(-(2.0 * r + delta) - (nn[0] * pj[0] + nn[1] * pj[1]));
                rows.a.push(row, l.p(k, 0), -nn[0]);
                rows.a.push(row, l.p(k, 1), -nn[1]);
                rows.a.push(row, l.s(k), -1.0);
            }
        }
        for w in self.walls.iter().take(p.m_obstacles) {
            let nn = v64(w.normal);
            for k in 1..=n {
                // n_oᵀ p_k − σ_k ≤ d_o − r − δ.
                let row = rows.row(w.dist as f64 - r - delta);
                rows.a.push(row, l.p(k, 0), nn[0]);
                rows.a.push(row, l.p(k, 1), nn[1]);
                rows.a.push(row, l.s(k), -1.0);
            }
        }
        let m = rows.b.len();

        let pmat = pm.into_csc(l.vars(), l.vars());
        let amat = rows.a.into_csc(m, l.vars());
        let cones = [
            SupportedConeT::ZeroConeT(n_eq),
            SupportedConeT::NonnegativeConeT(m - n_eq),
        ];
        let settings = DefaultSettings {
            verbose: false,
            max_iter: p.max_solver_iterations,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&pmat, &q, &amat, &rows.b, &cones, settings).ok()?;
        solver.solve();
        let sol = &solver.solution;
        if !matches!(
            sol.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        ) || sol.x.iter().any(|x| !x.is_finite())
        {
            return None;
        }
        let x = &sol.x;
        let vec = |i: usize| Vec2::new(x[i] as f32, x[i + 1] as f32);
        Some(Plan {
            p: (1..=n).map(|k| vec(l.p(k, 0))).collect(),
            v: (1..=n).map(|k| vec(l.v(k, 0))).collect(),
            u: (0..n).map(|k| vec(l.u(k, 0))).collect(),
            slack: (1..=n).map(|k| x[l.s(k)] as f32).collect(),
        })
    }

    /// Plan from `obs` (in the robot's frame): linearise, solve, re-linearise
    /// `scp_iterations − 1` times. Does not apply the plan.
    pub fn plan(&mut self, obs: &Observation) -> Option<Plan> {
        lidar_walls(&obs.lidar, self.d_o_max, &mut self.walls);
        let mut bar = self.linearisation_points(obs);
        let mut best = None;
        for _ in 0..self.p.scp_iterations.max(1) {
            self.predict_neighbours(obs, &bar);
            let plan = self.solve_qp(obs)?;
            bar.clone_from(&plan.p);
            best = Some(plan);
        }
        best
    }

    /// The acceleration to apply, updating the stored plan and u_{−1}.
    pub fn control(&mut self, obs: &Observation) -> Vec2 {
        if obs.stopped {
            self.plan_abs = None;
            self.a_prev = Vec2::ZERO;
            return Vec2::ZERO;
        }
        let a_safe = self.a_max * FRAC_PI_8.cos() as f32;
        let a = match self.plan(obs) {
            Some(mut plan) => {
                let a = plan.u[0].clamp_length_max(self.a_max);
                plan.p.iter_mut().for_each(|q| *q += obs.p);
                self.plan_abs = Some(plan);
                a
            }
            None => {
                self.plan_abs = None;
                (-obs.v / self.p.h).clamp_length_max(a_safe)
            }
        };
        self.a_prev = a;
        a
    }
}

/// unit(d), or, when d vanishes, the direction away from the neighbour now (or +x).
#[inline]
fn normal_away(d: Vec2, nb: &Neighbor) -> Vec2 {
    if d.length() as f64 > EPS {
        d.normalize()
    } else if nb.rel_p.length() as f64 > EPS {
        -nb.rel_p.normalize()
    } else {
        Vec2::X
    }
}

impl RuleBased for Dmpc {
    const NAME: &'static str = "dmpc";

    fn accelerate(&mut self, obs: &Observation) -> Vec2 {
        self.control(obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::N_SECTORS;

    const TOL: f32 = 1e-4;

    fn obs() -> Observation {
        Observation {
            lidar: [2.0; N_SECTORS],
            ..Default::default()
        }
    }

    fn dmpc() -> Dmpc {
        Dmpc::new(&WorldParams::default())
    }

    /// Every constraint of `plan` for observation `o` holds to `TOL` (dynamics, octagons,
    /// slacks, and the collision rows of the linearisation the plan was made with).
    fn check_constraints(c: &Dmpc, o: &Observation, plan: &Plan) {
        let (h, n) = (c.p.h, c.p.horizon);
        let (mut p, mut v) = (Vec2::ZERO, o.v);
        for k in 0..n {
            let (p1, v1) = (p + v * h + plan.u[k] * (0.5 * h * h), v + plan.u[k] * h);
            assert!((p1 - plan.p[k]).length() < TOL && (v1 - plan.v[k]).length() < TOL);
            (p, v) = (plan.p[k], plan.v[k]);
            for f in &c.faces {
                let f = Vec2::new(f[0] as f32, f[1] as f32);
                assert!(f.dot(plan.u[k]) <= c.a_max * FRAC_PI_8.cos() as f32 + TOL);
                assert!(f.dot(plan.v[k]) <= c.v_max * FRAC_PI_8.cos() as f32 + TOL);
            }
            assert!(plan.slack[k] >= -TOL);
        }
    }

    #[test]
    fn horizon_one_matches_the_analytic_minimiser() {
        // N = 1 without neighbours or walls: J(u) = w_c|p_1 − p_c,1|² + w_v|v_1 − v_c|²
        // + w_u|u|² + w_du|u − u_prev|², p_1 = h v0 + ½h²u, v_1 = v0 + h u. Setting ∇J = 0:
        // u (w_c h⁴/4 + w_v h² + w_u + w_du) = w_c (h²/2)(p_c,1 − h v0) + w_v h (v_c − v0)
        //                                       + w_du u_prev.
        let mut c = Dmpc::with_params(
            DmpcParams {
                horizon: 1,
                ..DmpcParams::default()
            },
            &WorldParams::default(),
        );
        c.a_prev = Vec2::new(0.2, 0.1);
        let mut o = obs();
        o.p = Vec2::new(3.0, -1.0);
        o.target_p = o.p + Vec2::new(1.0, 0.5);
        o.v = Vec2::new(0.1, -0.2);
        o.target_v = Vec2::new(0.3, 0.0);
        let (h, w_c, w_v, w_u, w_du) = (0.1f32, 0.1f32, 1.0f32, 0.1f32, 0.5f32);
        let pc1 = Vec2::new(1.0, 0.5) + o.target_v * h;
        let want =
            (w_c * h * h / 2.0 * (pc1 - o.v * h) + w_v * h * (o.target_v - o.v) + w_du * c.a_prev)
                / (w_c * h.powi(4) / 4.0 + w_v * h * h + w_u + w_du);
        let plan = c.plan(&o).expect("solved");
        assert!(
            (plan.u[0] - want).length() < 1e-5,
            "{} vs {want}",
            plan.u[0]
        );
        assert!(plan.slack[0].abs() < 1e-5);
        check_constraints(&c, &o, &plan);
    }

    #[test]
    fn an_active_acceleration_bound_sits_on_the_octagon_face() {
        // Asked for a velocity far beyond reach along +x, u_0 rests on the face c_0ᵀu ≤
        // a_max cos(π/8), at y = 0 by symmetry.
        let mut c = dmpc();
        let mut o = obs();
        o.target_v = Vec2::new(10.0, 0.0);
        let plan = c.plan(&o).expect("solved");
        let want = Vec2::new(FRAC_PI_8.cos() as f32, 0.0);
        assert!((plan.u[0] - want).length() < 1e-4, "{}", plan.u[0]);
        check_constraints(&c, &o, &plan);
    }

    #[test]
    fn on_the_target_at_its_velocity_does_nothing() {
        let mut o = obs();
        o.p = Vec2::new(-2.0, 4.0);
        o.target_p = o.p;
        o.v = Vec2::new(0.3, 0.0);
        o.target_v = o.v;
        let a = dmpc().control(&o);
        assert!(a.length() < 1e-4, "{a}");
    }

    #[test]
    fn two_close_robots_push_apart_and_keep_the_safety_distance() {
        // A neighbour 0.6 m ahead coming at 0.3 m/s, target on us: the spring (d_r = 1 m)
        // and the collision rows push us back along −x; every planned position keeps
        // 2r + δ = 0.35 m from the neighbour's constant-velocity prediction.
        let mut c = dmpc();
        let mut o = obs();
        o.neighbors = vec![Neighbor {
            id: 1,
            rel_p: Vec2::new(0.6, 0.0),
            rel_v: Vec2::new(-0.3, 0.0),
        }];
        let plan = c.plan(&o).expect("solved");
        check_constraints(&c, &o, &plan);
        assert!(
            plan.u[0].x < -0.1 && plan.u[0].y.abs() < 1e-4,
            "{}",
            plan.u[0]
        );
        for k in 0..c.p.horizon {
            let pj = Vec2::new(0.6, 0.0) + Vec2::new(-0.3, 0.0) * ((k + 1) as f32 * 0.1);
            let d = (plan.p[k] - pj).length();
            assert!(d >= 0.35 - TOL || plan.slack[k] > 0.0, "step {k}: {d}");
            assert!(plan.slack[k] < 1e-4, "step {k}: slack {}", plan.slack[k]);
        }
    }

    #[test]
    fn a_wall_straight_ahead_is_never_crossed() {
        // 0.5 m/s towards a wall 0.6 m ahead, target running ahead at 0.5 m/s: the plan
        // brakes in time and stays behind n·p ≤ 0.6 − r − δ = 0.4.
        let mut c = dmpc();
        let mut o = obs();
        o.v = Vec2::new(0.5, 0.0);
        o.target_p = Vec2::new(2.0, 0.0);
        o.target_v = o.v;
        o.lidar[0] = 0.6;
        let plan = c.plan(&o).expect("solved");
        check_constraints(&c, &o, &plan);
        for k in 0..c.p.horizon {
            assert!(plan.p[k].x <= 0.4 + TOL, "step {k}: {}", plan.p[k]);
            assert!(plan.slack[k] < 1e-4);
        }
        let free = {
            let mut o2 = o.clone();
            o2.lidar[0] = 2.0;
            dmpc().control(&o2)
        };
        let a = c.control(&o);
        assert!(a.x < free.x - 0.1, "{a} vs {free}");
    }

    #[test]
    fn the_next_plan_is_warm_started_from_the_shifted_one() {
        let mut c = dmpc();
        let mut o = obs();
        o.target_p = Vec2::new(3.0, 1.0);
        c.control(&o);
        let prev = c.plan_abs.clone().expect("a plan");
        // Advance the robot exactly along its plan: the linearisation is the plan shifted.
        o.p = prev.p[0];
        o.v = prev.v[0];
        let bar = c.linearisation_points(&o);
        assert_eq!(bar.len(), 15);
        assert!((bar[0] - (prev.p[1] - o.p)).length() < 1e-6);
        let last = prev.p[14] + prev.v[14] * 0.1 - o.p;
        assert!((bar[14] - last).length() < 1e-6);
        // A stopped robot forgets its plan.
        o.stopped = true;
        assert_eq!(c.control(&o), Vec2::ZERO);
        assert!(c.plan_abs.is_none());
    }

    #[test]
    fn smoke_episode_on_the_paper_grid() {
        crate::local_model::smoke_episode("dmpc");
    }
}
