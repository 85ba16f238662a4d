//! The per-robot local observation o_i = {o_ii, {o_ij}, {A_j}, o_io} (paper §III-C).
//!
//! The action distributions A_j are not stored here: they arrive from the neighbours (in
//! process from the simulator's last step, in the swarm runtime from each neighbour's own
//! shared-memory service) and are handed to the policy beside the observation, in the same
//! order as [`Observation::neighbors`].
//!
//! [`Observation::build`] is the one place an observation is made from a swarm state, so the
//! in-process simulator and an agent process holding a received frame build the same bytes.

use crate::grid::Grid;
use crate::lidar::N_SECTORS;
use glam::Vec2;

/// The relative state o_ij of a neighbour j.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Neighbor {
    pub id: u32,
    /// p_j - p_i
    pub rel_p: Vec2,
    /// v_j - v_i
    pub rel_v: Vec2,
}

/// Everything robot i knows when it decides.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Observation {
    pub id: u32,
    pub flock: u16,
    /// o_ii: own position and velocity, and the flock's desired position and velocity.
    pub p: Vec2,
    pub v: Vec2,
    pub target_p: Vec2,
    pub target_v: Vec2,
    /// o_ij for every j in N_i (same flock, within d_in), ascending by id.
    pub neighbors: Vec<Neighbor>,
    /// o_io: LiDAR sector distances (see [`crate::lidar`]).
    pub lidar: [f32; N_SECTORS],
    /// Robots of other flocks within [`others_range`] (the moving obstacles the LiDAR sees),
    /// relative as in [`Observation::neighbors`], ascending by id. Beyond the paper, whose
    /// robots see other flocks only through o_io: a LiDAR scan says where an obstacle is
    /// but not whether it moves, and a robot of another flock closes in at up to 2 v_max.
    pub others: Vec<Neighbor>,
    /// The robot is stopped after a collision; its command is ignored this step.
    pub stopped: bool,
}

/// Status bit: the robot is stopped after touching an obstacle.
pub const STATUS_STOPPED: u8 = 1;
/// Status bit: the robot has collided at least once this episode.
pub const STATUS_COLLIDED: u8 = 2;
/// Status bit: the robot's controller is gone (set by the swarm runtime, never by the world).
pub const STATUS_FAILED: u8 = 4;

/// A flock's desired position p_c and velocity v_c.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TargetState {
    pub p: Vec2,
    pub v: Vec2,
}

/// Read-only view of a swarm state, as the simulator holds it or as a frame carries it
/// (the swarm runtime lays its frames out so that these slices borrow shared memory).
#[derive(Clone, Copy, Debug)]
pub struct StateView<'a> {
    pub p: &'a [Vec2],
    pub v: &'a [Vec2],
    pub flock: &'a [u16],
    /// `STATUS_*` bits per robot.
    pub status: &'a [u8],
    pub lidar: &'a [[f32; N_SECTORS]],
    /// Target of each flock, indexed by flock id.
    pub targets: &'a [TargetState],
}

/// How far a robot sees robots of other flocks: the LiDAR range d_o,max from its centre to
/// their surface (their centre within d_o,max + r). One definition for the simulator (which
/// also scans these robots as moving disks) and the agent processes.
#[inline]
pub fn others_range(params: &crate::WorldParams) -> f32 {
    params.open.d_o_max + params.physics.radius
}

/// Is j a robot of another flock seen by i? `range2` is [`others_range`] squared.
#[inline]
pub fn is_other(view: &StateView, i: usize, j: usize, range2: f32) -> bool {
    view.flock[i] != view.flock[j] && view.p[i].distance_squared(view.p[j]) <= range2
}

/// Is j a neighbour of i? The single definition of N_i: same flock, j ≠ i, |p_j - p_i| ≤ d_in.
#[inline]
pub fn is_neighbor(view: &StateView, i: usize, j: usize, d_in: f32) -> bool {
    i != j && view.flock[i] == view.flock[j] && view.p[i].distance_squared(view.p[j]) <= d_in * d_in
}

/// The neighbour ids of robot i, ascending, written into `out`. With a grid built on
/// `view.p` for a radius ≥ d_in the search is O(1) per robot; without, it scans every robot.
pub fn neighbors_into(
    view: &StateView,
    grid: Option<&Grid>,
    i: usize,
    d_in: f32,
    out: &mut Vec<u32>,
) {
    out.clear();
    match grid {
        Some(g) => {
            g.for_each_within(view.p, view.p[i], d_in, |j| {
                if is_neighbor(view, i, j, d_in) {
                    out.push(j as u32);
                }
            });
            out.sort_unstable();
        }
        None => out.extend(
            (0..view.p.len())
                .filter(|&j| is_neighbor(view, i, j, d_in))
                .map(|j| j as u32),
        ),
    }
}

/// The ids of the robots of other flocks robot i sees ([`is_other`] within `range`),
/// ascending, written into `out` (a scan of every robot).
pub fn others_into(view: &StateView, i: usize, range: f32, out: &mut Vec<u32>) {
    out.clear();
    out.extend(
        (0..view.p.len())
            .filter(|&j| is_other(view, i, j, range * range))
            .map(|j| j as u32),
    );
}

/// What robot i sees around it, as [`neighbors_and_near_into`] fills it.
#[derive(Clone, Debug, Default)]
pub struct Around {
    /// Neighbours within d_in (exactly [`neighbors_into`]'s), ascending.
    pub nbrs: Vec<u32>,
    /// Robots of its flock within `reach` ≥ d_in, ascending: whose distributions it may need
    /// next step.
    pub near: Vec<u32>,
    /// Robots of other flocks within [`others_range`] ([`is_other`]), ascending.
    pub others: Vec<u32>,
}

/// In one pass over the robots: robot i's neighbours within `d_in`, the robots of its flock
/// within `reach` ≥ `d_in` and the robots of other flocks within `others_range` into `out`.
/// An agent process needs all three at every step.
pub fn neighbors_and_near_into(
    view: &StateView,
    i: usize,
    d_in: f32,
    reach: f32,
    others_range: f32,
    out: &mut Around,
) {
    debug_assert!(reach >= d_in);
    let Around { nbrs, near, others } = out;
    nbrs.clear();
    near.clear();
    others.clear();
    let (pi, fi) = (view.p[i], view.flock[i]);
    let (din2, reach2, other2) = (d_in * d_in, reach * reach, others_range * others_range);
    for (j, (&pj, &fj)) in view.p.iter().zip(view.flock).enumerate() {
        if j == i {
            continue;
        }
        // The same arithmetic as `is_neighbor` and `is_other`, so the sets are bit-identical.
        let d2 = pi.distance_squared(pj);
        if fj != fi {
            if d2 <= other2 {
                others.push(j as u32);
            }
            continue;
        }
        if d2 <= reach2 {
            near.push(j as u32);
            if d2 <= din2 {
                nbrs.push(j as u32);
            }
        }
    }
}

impl Observation {
    /// Fill `self` for robot `i` with neighbour ids `neighbors` and ids of robots of other
    /// flocks `others` (both ascending), reusing the buffers.
    pub fn build(&mut self, view: &StateView, i: usize, neighbors: &[u32], others: &[u32]) {
        let (p, v) = (view.p[i], view.v[i]);
        let flock = view.flock[i];
        let TargetState { p: tp, v: tv } = view.targets[flock as usize];
        self.id = i as u32;
        self.flock = flock;
        self.p = p;
        self.v = v;
        self.target_p = tp;
        self.target_v = tv;
        self.lidar = view.lidar[i];
        self.stopped = view.status[i] & STATUS_STOPPED != 0;
        let rel = |&j: &u32| Neighbor {
            id: j,
            rel_p: view.p[j as usize] - p,
            rel_v: view.v[j as usize] - v,
        };
        self.neighbors.clear();
        self.neighbors.extend(neighbors.iter().map(rel));
        self.others.clear();
        self.others.extend(others.iter().map(rel));
    }
}

#[cfg(test)]
mod neighbor_tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn one_pass_neighbors_match_neighbors_into_and_is_neighbor() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for trial in 0..20 {
            let n = rng.random_range(1..200);
            let p: Vec<Vec2> = (0..n)
                .map(|_| Vec2::new(rng.random_range(-8.0..8.0), rng.random_range(-8.0..8.0)))
                .collect();
            let flock: Vec<u16> = (0..n).map(|_| rng.random_range(0..3)).collect();
            let (v, status) = (vec![Vec2::ZERO; n], vec![0u8; n]);
            let lidar = vec![[0.0; N_SECTORS]; n];
            let view = StateView {
                p: &p,
                v: &v,
                flock: &flock,
                status: &status,
                lidar: &lidar,
                targets: &[],
            };
            let (d_in, reach) = (1.5, 1.5 + rng.random_range(0.0..1.0));
            let range = rng.random_range(0.5..3.0);
            let (mut around, mut want) = (Around::default(), Vec::new());
            for i in 0..n {
                neighbors_and_near_into(&view, i, d_in, reach, range, &mut around);
                let Around { nbrs, near, others } = &around;
                neighbors_into(&view, None, i, d_in, &mut want);
                assert_eq!(*nbrs, want, "trial {trial} robot {i}");
                let want_others: Vec<u32> = (0..n)
                    .filter(|&j| is_other(&view, i, j, range * range))
                    .map(|j| j as u32)
                    .collect();
                assert_eq!(*others, want_others, "trial {trial} robot {i}");
                let want_near: Vec<u32> = (0..n)
                    .filter(|&j| is_neighbor(&view, i, j, reach))
                    .map(|j| j as u32)
                    .collect();
                assert_eq!(*near, want_near, "trial {trial} robot {i}");
            }
        }
    }
}
