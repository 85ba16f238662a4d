//! The learned policy (PPO-AA or PPO) behind the [`Policy`] trait.
//!
//! Each robot owns a [`LearnedPolicy`]; the weights are shared (`Arc`) and each instance has
//! its own scratch buffers, so deciding allocates nothing. The decision is
//! `Decision { dist: π(·|o_i, {A_j}), accel }`: the command `action::decode(k, v_i, v_c)` of
//! an action k drawn from π with the robot's rng ([`ActionSelection::Sample`], what training
//! does) or of the most probable one ([`ActionSelection::Greedy`], deterministic evaluation,
//! what the shipped names do), or the π-weighted mean of the commands around the most
//! probable one's ([`ActionSelection::Mean`]). A policy name chooses one with a suffix
//! ([`ActionSelection::split_name`]: `ppo-aa@sample`, `ppo-aa@mean:0.15`). Every selection
//! publishes the same π; only the robot's own command differs.

use crate::nn::{load_actor, ActorInference, ActorNet, FeatureScales, InferScratch, Variant};
use crate::policy::{Decision, Policy, PolicyRng};
use murmur_world::action::{self, ActionDist};
use murmur_world::{Observation, Vec2, N_ACTIONS};
use rand::RngExt;
use std::path::Path;
use std::sync::Arc;

/// How the action is chosen from the distribution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ActionSelection {
    /// Draw k ~ π with the robot's policy rng.
    Sample,
    /// k = argmax π (ties to the lowest index); the rng is not used.
    Greedy,
    /// a = Σ_j π_j a_j / Σ_j π_j over the actions j whose command a_j lies within `radius`
    /// (m/s²) of the most probable action's: a continuous command from the 130 discrete ones
    /// that does not average distinct modes (left of an obstacle and right of it) as long as
    /// `radius` is small; `f32::INFINITY` is the whole expectation. The rng is not used.
    Mean { radius: f32 },
}

/// What separates a learned policy's name from its [`ActionSelection`] (`ppo-aa@sample`).
pub const SELECTION_SEPARATOR: char = '@';

impl ActionSelection {
    /// The suffixes [`Self::parse`] takes, for messages.
    pub const FORMS: &'static str = "greedy, sample, mean (the whole expectation) or mean:R \
(the commands within R m/s² of the most probable one's, R > 0)";

    /// `greedy`, `sample`, `mean` or `mean:R`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "greedy" => Some(Self::Greedy),
            "sample" => Some(Self::Sample),
            "mean" => Some(Self::Mean {
                radius: f32::INFINITY,
            }),
            _ => {
                let r: f32 = s.strip_prefix("mean:")?.parse().ok()?;
                (r.is_finite() && r > 0.0).then_some(Self::Mean { radius: r })
            }
        }
    }

    /// A policy name and the selection its suffix asks for: `ppo-aa@mean:0.15` → (`ppo-aa`,
    /// `Some(Mean { radius: 0.15 })`); a name without [`SELECTION_SEPARATOR`] → (name, `None`).
    /// A weights path is never split (`runs/a@b/policy.safetensors` is a path); an unknown
    /// suffix is an error naming the forms.
    pub fn split_name(name: &str) -> Result<(&str, Option<Self>), crate::Error> {
        let split = name.rsplit_once(SELECTION_SEPARATOR);
        let Some((base, sel)) = split.filter(|_| !name.ends_with(".safetensors")) else {
            return Ok((name, None));
        };
        match Self::parse(sel) {
            Some(s) => Ok((base, Some(s))),
            None => Err(crate::Error::Invalid(format!(
                "policy `{}`: unknown action selection `{}` (known: {})",
                crate::error::short(name),
                crate::error::short(sel),
                Self::FORMS
            ))),
        }
    }

    /// The command of `dist` for a robot with velocity `v` whose flock moves at `v_c`.
    fn command(self, dist: &ActionDist, v: Vec2, v_c: Vec2, rng: &mut PolicyRng) -> Vec2 {
        match self {
            Self::Sample => action::decode(sample_index(dist, rng), v, v_c),
            Self::Greedy => action::decode(argmax(dist), v, v_c),
            Self::Mean { radius } => {
                let mode = action::decode(argmax(dist), v, v_c);
                let (mut sum, mut weight) = (Vec2::ZERO, 0.0f32);
                for (j, &p) in dist.iter().enumerate() {
                    let a = action::decode(j, v, v_c);
                    if (a - mode).length() <= radius {
                        sum += a * p;
                        weight += p;
                    }
                }
                // The mode itself is always in; its probability is > 0 unless π is all zeros.
                if weight > 0.0 {
                    sum / weight
                } else {
                    mode
                }
            }
        }
    }
}

/// Draw an index from `probs` with one uniform number from `rng` (inverse CDF; an index with
/// zero probability is never drawn).
pub fn sample_index(probs: &[f32], rng: &mut PolicyRng) -> usize {
    let u: f32 = rng.random();
    let total: f32 = probs.iter().sum();
    let target = u * total;
    let mut acc = 0.0f32;
    let mut last = 0;
    for (k, &p) in probs.iter().enumerate() {
        if p > 0.0 {
            acc += p;
            last = k;
            if target < acc {
                return k;
            }
        }
    }
    last
}

/// Index of the largest probability (or log-probability; the lowest such index on ties).
pub fn argmax<T: PartialOrd>(probs: &[T]) -> usize {
    let mut best = 0;
    for (k, p) in probs.iter().enumerate() {
        if *p > probs[best] {
            best = k;
        }
    }
    best
}

pub struct LearnedPolicy {
    net: Arc<ActorInference>,
    scratch: InferScratch,
    selection: ActionSelection,
    name: &'static str,
}

impl Clone for LearnedPolicy {
    /// Shares the weights, new scratch buffers.
    fn clone(&self) -> Self {
        Self::new(self.net.clone(), self.selection)
    }
}

impl LearnedPolicy {
    /// A policy on shared prepared weights.
    pub fn new(net: Arc<ActorInference>, selection: ActionSelection) -> Self {
        let name = net.config().variant.name();
        Self {
            scratch: net.scratch(),
            net,
            selection,
            name,
        }
    }

    /// Prepared weights from an actor weights file (see [`crate::nn::io`]); clear error for
    /// a missing, corrupt or mismatching file. Load once and share across robots with
    /// [`LearnedPolicy::new`].
    pub fn load_shared(path: &Path) -> Result<Arc<ActorInference>, crate::Error> {
        let l = load_actor(path)?;
        Ok(Arc::new(ActorInference::new(&l.net, &l.params, l.scales)))
    }

    /// One robot's policy from a weights file.
    pub fn load(path: &Path, selection: ActionSelection) -> Result<Self, crate::Error> {
        Ok(Self::new(Self::load_shared(path)?, selection))
    }

    /// From in-memory parameters (e.g. straight from the trainer).
    pub fn from_params(
        net: &ActorNet,
        params: &[f32],
        scales: FeatureScales,
        selection: ActionSelection,
    ) -> Self {
        Self::new(
            Arc::new(ActorInference::new(net, params, scales)),
            selection,
        )
    }

    pub fn variant(&self) -> Variant {
        self.net.config().variant
    }
    pub fn selection(&self) -> ActionSelection {
        self.selection
    }
    pub fn set_selection(&mut self, selection: ActionSelection) {
        self.selection = selection;
    }
    pub fn weights(&self) -> &Arc<ActorInference> {
        &self.net
    }

    /// π(·|o_i) only.
    pub fn distribution(&mut self, obs: &Observation, neighbor_dists: &[ActionDist]) -> ActionDist {
        let mut dist = [0.0; N_ACTIONS];
        self.net
            .forward(obs, neighbor_dists, &mut self.scratch, &mut dist);
        dist
    }
}

impl Policy for LearnedPolicy {
    fn name(&self) -> &'static str {
        self.name
    }

    fn act(
        &mut self,
        obs: &Observation,
        neighbor_dists: &[ActionDist],
        rng: &mut PolicyRng,
    ) -> Decision {
        let dist = self.distribution(obs, neighbor_dists);
        Decision {
            accel: self.selection.command(&dist, obs.v, obs.target_v, rng),
            dist,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{ActorConfig, Batch, N_NBR, N_OWN};
    use crate::policy::{decide, policy_rng};
    use crate::OneLine;
    use murmur_world::{Neighbor, Vec2, WorldParams, N_SECTORS};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::time::Instant;

    fn random_obs(n_nbr: usize, rng: &mut ChaCha8Rng) -> (Observation, Vec<ActionDist>) {
        let mut r2 = || Vec2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        let mut obs = Observation {
            p: r2() * 5.0,
            v: r2() * 0.5,
            target_p: r2() * 5.0,
            target_v: r2() * 0.4,
            ..Default::default()
        };
        for k in 0..N_SECTORS {
            obs.lidar[k] = if k % 3 == 0 {
                0.5 + k as f32 * 0.04
            } else {
                2.0
            };
        }
        obs.neighbors = (0..n_nbr)
            .map(|j| Neighbor {
                id: j as u32,
                rel_p: r2(),
                rel_v: r2() * 0.5,
            })
            .collect();
        let dists = (0..n_nbr)
            .map(|_| {
                let mut d = [0.0f32; N_ACTIONS];
                for v in d.iter_mut() {
                    *v = rng.random_range(0.0..1.0f32).powi(4);
                }
                let s: f32 = d.iter().sum();
                d.iter_mut().for_each(|v| *v /= s);
                d
            })
            .collect();
        (obs, dists)
    }

    /// Random (not initial) parameters so that attention weights and outputs vary.
    fn random_params(net: &ActorNet, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        net.init(seed)
            .iter()
            .map(|&v| v + rng.random_range(-0.15..0.15f32))
            .collect()
    }

    fn batch_of(scales: &FeatureScales, cases: &[(Observation, Vec<ActionDist>)]) -> Batch<f32> {
        let mut b = Batch::default();
        let (mut own, mut nb) = ([0.0; N_OWN], [0.0; N_NBR]);
        for (obs, dists) in cases {
            for (n, d) in obs.neighbors.iter().zip(dists) {
                scales.neighbor(n, &mut nb);
                b.push_neighbor(&nb, Some(d));
            }
            scales.own(obs, &mut own);
            b.end_sample(&own);
        }
        b
    }

    #[test]
    fn single_robot_path_agrees_with_the_batched_path() {
        for variant in [Variant::PpoAa, Variant::Ppo] {
            let net = ActorNet::new(&ActorConfig {
                variant,
                ..Default::default()
            })
            .unwrap();
            let params = random_params(&net, 3);
            let scales = FeatureScales::from_params(&WorldParams::default());
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let cases: Vec<_> = [0, 1, 3, 10, 0, 16, 7]
                .iter()
                .map(|&n| random_obs(n, &mut rng))
                .collect();
            let batch = batch_of(&scales, &cases);
            let mut cache = Default::default();
            net.forward(&params, &batch, &mut cache);
            let mut pol =
                LearnedPolicy::from_params(&net, &params, scales, ActionSelection::Greedy);
            let mut max_err = 0.0f32;
            let mut spread = 0.0f32;
            for (b, (obs, dists)) in cases.iter().enumerate() {
                let d = pol.distribution(obs, dists);
                let s: f32 = d.iter().sum();
                assert!((s - 1.0).abs() < 1e-5);
                let logp = &cache.logp[b * N_ACTIONS..(b + 1) * N_ACTIONS];
                for (&got, &lp) in d.iter().zip(logp) {
                    max_err = max_err.max((got - lp.exp()).abs());
                    spread = spread.max((got - 1.0 / N_ACTIONS as f32).abs());
                }
            }
            assert!(max_err < 1e-6, "{variant:?}: max |Δπ| = {max_err}");
            // The comparison means something: the distributions are far from uniform.
            assert!(spread > 1e-3, "{variant:?}: outputs are uniform");
        }
    }

    #[test]
    fn weights_on_another_store_decide_bit_for_bit_and_a_different_store_is_refused() {
        let net = ActorNet::new(&ActorConfig::default()).unwrap();
        let params = random_params(&net, 5);
        let scales = FeatureScales::from_params(&WorldParams::default());
        let own = ActorInference::new(&net, &params, scales);
        // Another owner of the same floats (what an agent maps from its run's segment).
        let copy: crate::nn::PackedStore = Arc::new(own.packed().to_vec());
        let moved = own.on_store(copy.clone()).unwrap();
        assert_eq!(moved.packed().as_ptr(), (*copy).as_ref().as_ptr());
        let mut a = LearnedPolicy::new(Arc::new(own.clone()), ActionSelection::Greedy);
        let mut b = LearnedPolicy::new(Arc::new(moved), ActionSelection::Greedy);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for n in [0, 3, 9] {
            let (obs, dists) = random_obs(n, &mut rng);
            let (da, db) = (a.distribution(&obs, &dists), b.distribution(&obs, &dists));
            assert!(da.iter().zip(&db).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
        let mut other = own.packed().to_vec();
        other[17] += 1e-3;
        let e = own.on_store(Arc::new(other)).unwrap_err().one_line();
        assert!(e.contains("differ"), "{e}");
        assert!(own.on_store(Arc::new(vec![0.0f32; 3])).is_err());
    }

    #[test]
    fn greedy_and_sampled_actions_decode_to_accelerations() {
        let net = ActorNet::new(&ActorConfig::default()).unwrap();
        let params = random_params(&net, 8);
        let scales = FeatureScales::from_params(&WorldParams::default());
        let mut pol = LearnedPolicy::from_params(&net, &params, scales, ActionSelection::Greedy);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (obs, dists) = random_obs(4, &mut rng);
        let mut prng = policy_rng(1, 0);
        let d = decide(&mut pol, &obs, &dists, &mut prng, 1.0);
        assert_eq!(
            d.accel,
            action::decode(argmax(&d.dist), obs.v, obs.target_v).clamp_length_max(1.0)
        );
        assert_eq!(pol.name(), "ppo-aa");
        // Sampling: same rng stream, same actions; frequencies follow π.
        pol.set_selection(ActionSelection::Sample);
        let mut counts = vec![0usize; N_ACTIONS];
        let mut r1 = policy_rng(2, 0);
        let mut r2 = policy_rng(2, 0);
        let trials = 20_000;
        for _ in 0..trials {
            let a = pol.act(&obs, &dists, &mut r1);
            let b = pol.act(&obs, &dists, &mut r2);
            assert_eq!(a, b);
            counts[action::nearest(a.accel, obs.v, obs.target_v)] += 1;
        }
        for (k, (&c, &p)) in counts.iter().zip(&d.dist).enumerate() {
            let f = c as f32 / trials as f32;
            assert!((f - p).abs() < 0.015, "action {k}: frequency {f} vs π {p}");
        }
    }

    #[test]
    fn mean_selection_averages_the_commands_around_the_mode_only() {
        use murmur_world::action::{direction, MAGNITUDES, N_DIRECTIONS};
        let (v, v_c) = (Vec2::new(0.1, 0.0), Vec2::new(0.3, 0.0));
        let idx = |m: usize, l: usize| m * N_DIRECTIONS + l;
        // Two modes: 0.5 m/s² along +x (with its neighbour direction) and along −x.
        let mut dist = [0.0f32; N_ACTIONS];
        dist[idx(3, 0)] = 0.4;
        dist[idx(3, 1)] = 0.2;
        dist[idx(3, N_DIRECTIONS / 2)] = 0.35;
        dist[action::ACTION_FOLLOW] = 0.05;
        let mut rng = policy_rng(1, 0);
        let mut cmd = |sel: ActionSelection| sel.command(&dist, v, v_c, &mut rng);
        let greedy = cmd(ActionSelection::Greedy);
        assert_eq!(greedy, Vec2::new(MAGNITUDES[3], 0.0));
        // A radius below the nearest other command is the greedy command.
        assert_eq!(cmd(ActionSelection::Mean { radius: 1e-3 }), greedy);
        // 0.15 m/s² takes the neighbour direction (0.098 away), not the other mode.
        let local = cmd(ActionSelection::Mean { radius: 0.15 });
        let want = (direction(0) * 0.4 + direction(1) * 0.2) * (MAGNITUDES[3] / 0.6);
        assert!((local - want).length() < 1e-6, "{local} vs {want}");
        // The whole expectation is pulled back by the opposite mode.
        let all = cmd(ActionSelection::Mean {
            radius: f32::INFINITY,
        });
        let expect: Vec2 = (0..N_ACTIONS)
            .map(|k| action::decode(k, v, v_c) * dist[k])
            .sum();
        assert!((all - expect).length() < 1e-6, "{all} vs {expect}");
        assert!(all.x < 0.2 && local.x > 0.45, "{all} {local}");
    }

    #[test]
    fn a_selection_suffix_is_split_from_a_name_and_a_bad_one_is_named() {
        fn split(n: &str) -> Result<(&str, Option<ActionSelection>), String> {
            ActionSelection::split_name(n).map_err(|e| e.one_line())
        }
        assert_eq!(split("ppo-aa"), Ok(("ppo-aa", None)));
        assert_eq!(
            split("ppo-aa@sample"),
            Ok(("ppo-aa", Some(ActionSelection::Sample)))
        );
        assert_eq!(
            split("ppo@mean:0.15"),
            Ok(("ppo", Some(ActionSelection::Mean { radius: 0.15 })))
        );
        assert_eq!(
            split("runs/x@y/policy.safetensors@mean"),
            Ok((
                "runs/x@y/policy.safetensors",
                Some(ActionSelection::Mean {
                    radius: f32::INFINITY
                })
            ))
        );
        // A path is never split, whatever its directories are called.
        assert_eq!(
            split("runs/a@b/policy.safetensors"),
            Ok(("runs/a@b/policy.safetensors", None))
        );
        for bad in [
            "mean:0", "mean:-1", "mean:inf", "mean:NaN", "mean:", "argmax", "",
        ] {
            let name = format!("ppo-aa@{bad}");
            let e = split(&name).unwrap_err();
            assert!(
                e.contains(&format!("`{bad}`")) && e.contains("mean:R"),
                "{e}"
            );
        }
    }

    #[test]
    fn sample_index_follows_the_cdf() {
        let mut rng = policy_rng(5, 1);
        let p = [0.0, 0.25, 0.0, 0.75];
        let mut c = [0usize; 4];
        for _ in 0..8000 {
            c[sample_index(&p, &mut rng)] += 1;
        }
        assert_eq!(c[0] + c[2], 0);
        assert!((c[3] as f32 / 8000.0 - 0.75).abs() < 0.03, "{c:?}");
        assert_eq!(argmax(&p), 3);
    }

    /// Counts this thread's heap allocations (the test binary's global allocator).
    mod alloc_count {
        use std::alloc::{GlobalAlloc, Layout, System};
        use std::cell::Cell;

        thread_local! {
            pub static ALLOCS: Cell<u64> = const { Cell::new(0) };
        }

        fn count() {
            let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        }

        pub struct Counting;

        // SAFETY: every call is forwarded to the system allocator unchanged.
        unsafe impl GlobalAlloc for Counting {
            unsafe fn alloc(&self, l: Layout) -> *mut u8 {
                count();
                unsafe { System.alloc(l) }
            }
            unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
                count();
                unsafe { System.alloc_zeroed(l) }
            }
            unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
                count();
                unsafe { System.realloc(p, l, n) }
            }
            unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
                unsafe { System.dealloc(p, l) }
            }
        }

        #[global_allocator]
        static GLOBAL: Counting = Counting;

        pub fn allocations() -> u64 {
            ALLOCS.with(|c| c.get())
        }
    }

    #[test]
    fn deciding_does_not_allocate() {
        for variant in [Variant::PpoAa, Variant::Ppo] {
            let net = ActorNet::new(&ActorConfig {
                variant,
                ..Default::default()
            })
            .unwrap();
            let params = random_params(&net, 4);
            let scales = FeatureScales::from_params(&WorldParams::default());
            let mut pol =
                LearnedPolicy::from_params(&net, &params, scales, ActionSelection::Sample);
            let mut rng = ChaCha8Rng::seed_from_u64(6);
            let cases: Vec<_> = [0, 3, 10, 25]
                .iter()
                .map(|&n| random_obs(n, &mut rng))
                .collect();
            let mut prng = policy_rng(3, 1);
            // The counter sees this thread's allocations.
            let probe = alloc_count::allocations();
            drop(std::hint::black_box(vec![0u8; 64]));
            assert!(alloc_count::allocations() > probe);
            let before = alloc_count::allocations();
            let mut sum = 0.0;
            let selections = [
                ActionSelection::Sample,
                ActionSelection::Greedy,
                ActionSelection::Mean { radius: 0.15 },
            ];
            for k in 0..60 {
                pol.set_selection(selections[k % selections.len()]);
                for (obs, r) in &cases {
                    let d = decide(&mut pol, obs, r, &mut prng, 1.0);
                    sum += d.accel.x;
                }
            }
            assert_eq!(
                alloc_count::allocations() - before,
                0,
                "{variant:?}: LearnedPolicy::act allocated"
            );
            // The whole step of an agent or a run: the Decider gathering the neighbours'
            // distributions too (its buffer grows in the first round, then never again).
            let mut decider = crate::step::Decider::with_policy(
                Box::new(LearnedPolicy::from_params(
                    &net,
                    &params,
                    scales,
                    ActionSelection::Sample,
                )),
                policy_rng(3, 2),
                1.0,
            );
            let mut round = |sum: &mut f32| {
                for (obs, r) in &cases {
                    let d = decider.decide(obs, |j| r.get(j as usize % r.len().max(1)).copied());
                    *sum += d.accel.x;
                }
            };
            round(&mut sum);
            let before = alloc_count::allocations();
            for _ in 0..50 {
                round(&mut sum);
            }
            assert_eq!(
                alloc_count::allocations() - before,
                0,
                "{variant:?}: Decider::decide allocated"
            );
            assert!(sum.is_finite());
        }
    }

    /// Inference timing (run with `--ignored --nocapture` in release).
    #[test]
    #[ignore]
    fn timing_single_robot_inference_10_neighbours() {
        let net = ActorNet::new(&ActorConfig::default()).unwrap();
        let params = random_params(&net, 1);
        let scales = FeatureScales::from_params(&WorldParams::default());
        let mut pol = LearnedPolicy::from_params(&net, &params, scales, ActionSelection::Sample);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (obs, dists) = random_obs(10, &mut rng);
        let mut prng = policy_rng(0, 0);
        let mut times = Vec::with_capacity(20_000);
        for _ in 0..20_000 {
            let t = Instant::now();
            std::hint::black_box(pol.act(&obs, &dists, &mut prng));
            times.push(t.elapsed().as_nanos() as u64);
        }
        times.sort_unstable();
        let pct = |q: f64| times[((times.len() - 1) as f64 * q) as usize] as f64 / 1000.0;
        println!(
            "single-robot inference, 10 neighbours: median {:.2} µs, p90 {:.2} µs, p99 {:.2} µs",
            pct(0.5),
            pct(0.9),
            pct(0.99)
        );
        assert!(pct(0.5) < 200.0);
    }
}
