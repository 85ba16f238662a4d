//! Collecting one training episode on the in-process simulator.
//!
//! The loop is the one [`crate::Rollout`] and the agents run: at step k every robot observes,
//! reads its neighbours' distributions of step k-1 (uniform at k = 0) as the attention keys
//! A_j, and the policy samples an action from π(·|o_i, {A_j}) with the robot's own policy
//! rng ([`crate::policy_rng`]). The only difference is that the 30 decisions of one step are
//! computed as one batch.
//!
//! Every sample is stored packed: own features, the real neighbours' features (no padding)
//! and, per neighbour, the row of the key table that holds A_j — the table keeps each
//! robot's distribution once per step instead of once per neighbour that reads it.
//!
//! After the episode the critic values every stored observation and the final one
//! (bootstrapping the 500-step time limit, which is a truncation, not a terminal state),
//! and [`Episode::gae`] computes the advantages.

use super::critic::{ValueFn, ValueScratch};
use crate::learned::{argmax, sample_index};
use crate::nn::{ActorCache, ActorNet, Batch, FeatureScales, N_NBR, N_OWN};
use crate::policy::{decide, policy_rng, Policy};
use crate::shield::SafetyCheck;

/// Xored into an episode's policy seed for its demonstrators' streams.
const DEMO_STREAM: u64 = 0x4445_4d4f_4e53_5452;
use murmur_world::action::{self, ActionDist};
use murmur_world::{Observation, Vec2, World, N_ACTIONS};
use rand::RngExt;

/// Which reward a robot learns from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardMode {
    /// The credit-assigned local reward r_i of eq. (local_reward), DTDE (the paper's).
    Local,
    /// The global reward exp(-H) for every robot (the ablation).
    Global,
}

/// How the robots choose their actions while an episode is collected. Either way a robot
/// publishes π(·|o_i, {A_j}) = softmax of the network's logits to its neighbours, as the
/// deployed policy does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Behaviour {
    /// k ~ π (PPO's on-policy sampling).
    Sample,
    /// ε-greedy on the logits read as Q-values (QMIX): with probability ε a uniformly random
    /// action, else argmax (ties to the lowest index). One uniform draw from the robot's
    /// policy rng decides, a second picks the random action.
    EpsGreedy(f32),
}

/// The reward a robot learns from: the mode and the contact penalties (see
/// [`super::TrainConfig::collision_penalty`] and [`super::TrainConfig::obstacle_penalty`]).
/// A step with both a robot contact and an obstacle contact onset costs the larger of the two.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardSpec {
    pub mode: RewardMode,
    /// At every step a robot touches another robot.
    pub collision_penalty: f32,
    /// At the step a robot first touches an obstacle.
    pub obstacle_penalty: f32,
}

impl From<RewardMode> for RewardSpec {
    fn from(mode: RewardMode) -> Self {
        RewardSpec {
            mode,
            collision_penalty: 0.0,
            obstacle_penalty: 0.0,
        }
    }
}

pub use crate::experience::Episode;

impl Episode {
    /// Critic values of every sample and of the final observation, in return units
    /// (V = mean + std · critic output).
    pub fn evaluate(
        &mut self,
        critic: &ValueFn,
        params: &[f32],
        norm: (f64, f64),
        scratch: &mut ValueScratch<f32>,
    ) {
        const CHUNK: usize = 512;
        let denorm = |v: f32| (norm.0 + norm.1 * v as f64) as f32;
        let central = critic.net.is_central();
        let mut batch = Batch::default();
        let mut robots = Vec::new();
        self.values.clear();
        let n = self.samples();
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK).min(n);
            batch.clear();
            self.push_samples(start..end, false, &mut batch);
            if central {
                let t0 = start / self.robots;
                for t in t0..=(end - 1) / self.robots {
                    batch.push_state(self.state_rows(t));
                }
                batch.state_of = (start..end)
                    .map(|s| (s / self.robots - t0) as u32)
                    .collect();
            }
            robots.clear();
            robots.extend((start..end).map(|s| self.robot_of(s)));
            let v = critic.forward(params, &batch, &robots, scratch);
            self.values.extend(v.iter().map(|&v| denorm(v)));
            start = end;
        }
        let mut last = self.last.clone();
        last.keys.clear();
        if central {
            let g = last.push_state(&self.last.own);
            last.state_of = vec![g; self.robots];
        }
        let robots: Vec<u32> = (0..self.robots as u32).collect();
        let v = critic.forward(params, &last, &robots, scratch);
        self.last_values = v.iter().map(|&v| denorm(v)).collect();
    }

    /// Generalised advantage estimation per robot (Schulman et al. 2016):
    /// δ_t = r_t + γ V(o_{t+1}) - V(o_t),  Â_t = δ_t + γλ Â_{t+1},  G_t = Â_t + V(o_t),
    /// with V(o_T) from the critic (the episode is cut by the time limit).
    pub fn gae(&mut self, gamma: f64, lambda: f64) {
        let (n, t_max) = (self.robots, self.steps);
        self.advantages = vec![0.0; n * t_max];
        self.returns = vec![0.0; n * t_max];
        for i in 0..n {
            let mut adv = 0.0f64;
            let mut next_v = self.last_values[i] as f64;
            for t in (0..t_max).rev() {
                let s = t * n + i;
                let v = self.values[s] as f64;
                let delta = self.rewards[s] as f64 + gamma * next_v - v;
                adv = delta + gamma * lambda * adv;
                self.advantages[s] = adv as f32;
                self.returns[s] = (adv + v) as f32;
                next_v = v;
            }
        }
    }
}

/// Run one episode of `world` with the actor `params`, sampling with policy streams seeded by
/// `policy_seed`. With a `demonstrator` (one policy per robot) every sample also records the
/// action the demonstrator would take in the robot's place ([`Episode::demo`]: the action
/// nearest its acceleration), on the states the learner visits (as DAgger labels them); it
/// does not change what happens. With a `safety` check every sample also records which
/// actions the shield finds safe in the robot's place ([`Episode::safe`]); it only watches too.
// Robot-indexed parallel arrays (rngs, kin, accels, prev) read better indexed by robot id.
#[allow(clippy::needless_range_loop, clippy::too_many_arguments)]
pub fn collect(
    mut world: World,
    steps: usize,
    actor: &ActorNet,
    params: &[f32],
    scales: &FeatureScales,
    reward: impl Into<RewardSpec>,
    behaviour: Behaviour,
    policy_seed: u64,
    mut demonstrator: Option<&mut [Box<dyn Policy>]>,
    safety: Option<&SafetyCheck>,
) -> Episode {
    let reward = reward.into();
    world.set_parallel(false);
    let n = world.len();
    assert!(n > 0, "an episode needs robots");
    let a_max = world.params().physics.a_max;
    let mut rngs: Vec<_> = (0..n as u32).map(|i| policy_rng(policy_seed, i)).collect();
    if let Some(d) = &demonstrator {
        assert_eq!(d.len(), n, "one demonstrator per robot");
    }
    // The demonstrators' own streams (rule-based ones ignore theirs).
    let mut demo_rngs: Vec<_> = match demonstrator {
        Some(_) => (0..n as u32)
            .map(|i| policy_rng(policy_seed ^ DEMO_STREAM, i))
            .collect(),
        None => Vec::new(),
    };
    let mut demo_keys: Vec<ActionDist> = Vec::new();
    let mut ep = Episode {
        robots: n,
        steps,
        offsets: vec![0],
        ..Default::default()
    };
    let samples = n * steps;
    ep.own.reserve(samples * N_OWN);
    ep.dists.reserve(samples * N_ACTIONS);
    ep.actions.reserve(samples);
    ep.logp.reserve(samples);
    ep.rewards.reserve(samples);
    ep.active.reserve(samples);
    let uniform = action::uniform();
    let mut prev: Vec<ActionDist> = vec![uniform; n];
    let mut obs = Observation::default();
    let mut batch = Batch::default();
    let mut cache = ActorCache::default();
    let mut own = [0.0f32; N_OWN];
    let mut feat = [0.0f32; N_NBR];
    let mut kin: Vec<(Vec2, Vec2)> = vec![(Vec2::ZERO, Vec2::ZERO); n];
    let mut accels = vec![Vec2::ZERO; n];
    let mut probs = [0.0f32; N_ACTIONS];
    let (mut local_sum, mut global_sum, mut reward_sum) = (0.0f64, 0.0f64, 0.0f64);
    let keys = actor.uses_keys();
    // Per robot: touching a robot now or an obstacle for the first time (penalised), and
    // whether it touched an obstacle after the previous step (for the onset).
    // The penalty each robot pays for this step's contacts.
    let mut hit = vec![0.0f32; n];
    let mut on_obstacle = vec![false; n];
    for t in 0..steps {
        batch.clear();
        for d in &prev {
            ep.dists.extend_from_slice(d);
        }
        for i in 0..n {
            world.observe(i, &mut obs);
            for nb in &obs.neighbors {
                scales.neighbor(nb, &mut feat);
                let j = nb.id as usize;
                batch.push_neighbor(&feat, keys.then_some(&prev[j][..]));
                ep.nbr.extend_from_slice(&feat);
                ep.key_rows.push((t * n + j) as u32);
            }
            scales.own(&obs, &mut own);
            batch.end_sample(&own);
            ep.own.extend_from_slice(&own);
            ep.offsets.push((ep.nbr.len() / N_NBR) as u32);
            ep.active.push(!obs.stopped);
            kin[i] = (obs.v, obs.target_v);
            if let Some(check) = safety {
                ep.safe.push(check.safe_actions(&obs));
            }
            if let Some(d) = demonstrator.as_deref_mut() {
                demo_keys.clear();
                demo_keys.extend(obs.neighbors.iter().map(|nb| prev[nb.id as usize]));
                let a = decide(&mut *d[i], &obs, &demo_keys, &mut demo_rngs[i], a_max).accel;
                ep.demo.push(action::nearest(a, obs.v, obs.target_v) as u8);
                let (v, vc) = (obs.v, obs.target_v);
                ep.demo_accel.push([a.x, a.y, v.x, v.y, vc.x, vc.y]);
            }
        }
        actor.forward(params, &batch, &mut cache);
        for i in 0..n {
            let lp = &cache.logp[i * N_ACTIONS..(i + 1) * N_ACTIONS];
            for (p, &l) in probs.iter_mut().zip(lp) {
                *p = l.exp();
            }
            let k = match behaviour {
                Behaviour::Sample => sample_index(&probs, &mut rngs[i]),
                Behaviour::EpsGreedy(eps) => {
                    if rngs[i].random::<f32>() < eps {
                        rngs[i].random_range(0..N_ACTIONS)
                    } else {
                        argmax(lp)
                    }
                }
            };
            ep.actions.push(k as u8);
            ep.logp.push(lp[k]);
            accels[i] = action::decode(k, kin[i].0, kin[i].1).clamp_length_max(a_max);
            prev[i] = probs;
        }
        world.step(&accels);
        if reward.collision_penalty > 0.0 || reward.obstacle_penalty > 0.0 {
            hit.fill(0.0);
            for (i, (&now, before)) in world
                .obstacle_contacts()
                .iter()
                .zip(on_obstacle.iter_mut())
                .enumerate()
            {
                if now && !*before {
                    hit[i] = reward.obstacle_penalty;
                }
                *before = now;
            }
            for &(i, j) in world.robot_contacts() {
                for k in [i as usize, j as usize] {
                    hit[k] = hit[k].max(reward.collision_penalty);
                }
            }
        }
        let e = world.energies();
        global_sum += e.global_reward as f64;
        for i in 0..n {
            let r_local = e.local_rewards[i];
            let r = match reward.mode {
                RewardMode::Local => r_local,
                RewardMode::Global => e.global_reward,
            } - hit[i];
            local_sum += r_local as f64;
            reward_sum += r as f64;
            ep.rewards.push(r);
        }
    }
    // The final observation, keys included (QMIX's targets read them; the critic does not).
    for i in 0..n {
        world.observe(i, &mut obs);
        for nb in &obs.neighbors {
            scales.neighbor(nb, &mut feat);
            ep.last
                .push_neighbor(&feat, Some(&prev[nb.id as usize][..]));
        }
        scales.own(&obs, &mut own);
        ep.last.end_sample(&own);
    }
    let count = samples.max(1) as f64;
    ep.mean_local_reward = local_sum / count;
    ep.mean_reward = reward_sum / count;
    ep.mean_global_reward = global_sum / steps.max(1) as f64;
    ep.metrics = world.metrics();
    ep
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{ActorConfig, CriticConfig};
    use murmur_world::{Overrides, Scenario, WorldParams};

    fn world(robots: usize, seed: u64) -> World {
        let mut s = Scenario::load("train").unwrap();
        s.apply(&Overrides {
            robots: Some(robots),
            obstacles: Some(5),
            steps: None,
        })
        .unwrap();
        s.build(seed).unwrap()
    }

    #[test]
    fn episode_is_deterministic_and_keys_are_previous_distributions() {
        let actor = ActorNet::new(&ActorConfig::default()).unwrap();
        let params = actor.init(1);
        let scales = FeatureScales::from_params(&WorldParams::default());
        let a = collect(
            world(6, 3),
            12,
            &actor,
            &params,
            &scales,
            RewardMode::Local,
            Behaviour::Sample,
            9,
            None,
            None,
        );
        let b = collect(
            world(6, 3),
            12,
            &actor,
            &params,
            &scales,
            RewardMode::Local,
            Behaviour::Sample,
            9,
            None,
            None,
        );
        assert_eq!(a.actions, b.actions);
        assert_eq!(a.rewards, b.rewards);
        assert_eq!(a.samples(), 72);
        assert_eq!(a.offsets.len(), 73);
        // Key rows of step t point at step t's table rows, which hold step t-1's decisions.
        let n = 6;
        for t in 0..12 {
            for i in 0..n {
                let s = t * n + i;
                for m in a.nbr_range(s) {
                    let row = a.key_rows[m] as usize;
                    assert_eq!(row / n, t);
                }
            }
        }
        let uni = action::uniform();
        assert_eq!(&a.dists[..N_ACTIONS], &uni[..]);
        // Row (1, i) is the distribution robot i sampled from at step 0.
        let lp0 = a.logp[0];
        assert!((a.dists[n * N_ACTIONS + a.actions[0] as usize].ln() - lp0).abs() < 1e-5);
        // A different policy seed samples differently.
        let c = collect(
            world(6, 3),
            12,
            &actor,
            &params,
            &scales,
            RewardMode::Local,
            Behaviour::Sample,
            10,
            None,
            None,
        );
        assert_ne!(a.actions, c.actions);
        // Global reward mode: every robot gets the same reward at a step.
        let g = collect(
            world(6, 3),
            12,
            &actor,
            &params,
            &scales,
            RewardMode::Global,
            Behaviour::Sample,
            9,
            None,
            None,
        );
        assert_eq!(g.actions, a.actions);
        assert!(g.rewards[..n].iter().all(|&r| r == g.rewards[0]));
        assert!((g.mean_local_reward - a.mean_local_reward).abs() < 1e-12);
    }

    #[test]
    fn a_demonstrator_labels_the_learners_states_without_changing_them() {
        let actor = ActorNet::new(&ActorConfig::default()).unwrap();
        let params = actor.init(4);
        let scales = FeatureScales::from_params(&WorldParams::default());
        let run = |demo: Option<&mut [Box<dyn Policy>]>| {
            collect(
                world(5, 2),
                10,
                &actor,
                &params,
                &scales,
                RewardMode::Local,
                Behaviour::Sample,
                3,
                demo,
                None,
            )
        };
        let plain = run(None);
        let w = world(5, 2);
        let mut demos: Vec<Box<dyn Policy>> = (0..5)
            .map(|_| crate::make("olfati-saber", w.params()).unwrap())
            .collect();
        let labelled = run(Some(&mut demos));
        assert!(plain.demo.is_empty());
        assert_eq!(
            labelled.actions, plain.actions,
            "the demonstrator only watches"
        );
        assert_eq!(labelled.rewards, plain.rewards);
        assert_eq!(labelled.demo.len(), labelled.samples());
        assert_eq!(labelled.demo_accel.len(), labelled.samples());
        // Step 0's labels are what the demonstrator decides from step 0's observations.
        let mut fresh = crate::make("olfati-saber", w.params()).unwrap();
        let mut obs = Observation::default();
        for i in 0..5 {
            w.observe(i, &mut obs);
            let keys = vec![action::uniform(); obs.neighbors.len()];
            let d = decide(&mut *fresh, &obs, &keys, &mut policy_rng(0, 0), 1e9);
            assert_eq!(
                labelled.demo[i] as usize,
                action::nearest(
                    d.accel.clamp_length_max(w.params().physics.a_max),
                    obs.v,
                    obs.target_v
                )
            );
        }
        assert!(labelled.demo.iter().any(|&a| a != labelled.demo[0]));
    }

    #[test]
    fn gae_by_hand() {
        // One robot, three steps, constant values.
        let mut ep = Episode {
            robots: 1,
            steps: 3,
            rewards: vec![1.0, 0.0, 2.0],
            values: vec![0.5, 0.5, 0.5],
            last_values: vec![1.0],
            ..Default::default()
        };
        let (g, l) = (0.9, 0.8);
        ep.gae(g, l);
        let d2 = 2.0 + g * 1.0 - 0.5;
        let d1 = 0.0 + g * 0.5 - 0.5;
        let d0 = 1.0 + g * 0.5 - 0.5;
        let a2 = d2;
        let a1 = d1 + g * l * a2;
        let a0 = d0 + g * l * a1;
        for (got, want) in ep.advantages.iter().zip([a0, a1, a2]) {
            assert!((*got as f64 - want).abs() < 1e-6);
        }
        assert!((ep.returns[0] as f64 - (a0 + 0.5)).abs() < 1e-6);
    }

    #[test]
    fn evaluate_values_every_sample() {
        let actor = ActorNet::new(&ActorConfig::default()).unwrap();
        let critic = ValueFn::new(&CriticConfig::default(), 1).unwrap();
        let scales = FeatureScales::from_params(&WorldParams::default());
        let mut ep = collect(
            world(5, 1),
            8,
            &actor,
            &actor.init(2),
            &scales,
            RewardMode::Local,
            Behaviour::Sample,
            1,
            None,
            None,
        );
        let cp = critic.init(3);
        let mut scratch = ValueScratch::default();
        ep.evaluate(&critic, &cp, (10.0, 2.0), &mut scratch);
        assert_eq!(ep.values.len(), 40);
        assert_eq!(ep.last_values.len(), 5);
        // Same as valuing sample by sample.
        let mut one = Batch::default();
        let mut cache = crate::nn::CriticCache::default();
        ep.push_samples(17..18, false, &mut one);
        critic.net.forward(&cp, &one, &mut cache);
        assert!((10.0 + 2.0 * cache.values()[0] - ep.values[17]).abs() < 1e-4);
        // A central critic values sample 17 (step 3, robot 2) with step 3's global state,
        // and the last observation with the state after the last step.
        let central = ValueFn::new(
            &CriticConfig {
                state_embed: Some(8),
                ..Default::default()
            },
            1,
        )
        .unwrap();
        let cp = central.init(4);
        ep.evaluate(&central, &cp, (10.0, 2.0), &mut scratch);
        one.push_state(ep.state_rows(3));
        one.state_of = vec![0];
        central.net.forward(&cp, &one, &mut cache);
        assert!((10.0 + 2.0 * cache.values()[0] - ep.values[17]).abs() < 1e-4);
        let mut last = ep.last.clone();
        last.push_state(ep.state_rows(8));
        last.state_of = vec![0; 5];
        central.net.forward(&cp, &last, &mut cache);
        for (a, &b) in cache.values().iter().zip(&ep.last_values) {
            assert!((10.0 + 2.0 * a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn eps_greedy_takes_the_argmax_and_explores_at_rate_eps() {
        let actor = ActorNet::new(&ActorConfig::default()).unwrap();
        let params = actor.init(2);
        let scales = FeatureScales::from_params(&WorldParams::default());
        let run = |eps: f32| {
            collect(
                world(5, 1),
                20,
                &actor,
                &params,
                &scales,
                RewardMode::Global,
                Behaviour::EpsGreedy(eps),
                3,
                None,
                None,
            )
        };
        let greedy = run(0.0);
        // ε = 0: every action is the most probable one of its (published) distribution.
        for (s, &a) in greedy.actions.iter().enumerate() {
            let n = greedy.robots;
            let (t, i) = (s / n, s % n);
            let row = ((t + 1) * n + i) * N_ACTIONS;
            if t + 1 < 20 {
                let d = &greedy.dists[row..row + N_ACTIONS];
                assert!(d.iter().all(|&x| x <= d[a as usize]), "sample {s}");
            }
        }
        // ε = 1: uniform actions, so many distinct ones.
        let random = run(1.0);
        let mut seen = [false; N_ACTIONS];
        random.actions.iter().for_each(|&a| seen[a as usize] = true);
        assert!(seen.iter().filter(|&&x| x).count() > 40);
        // The final observation carries the last step's distributions as keys.
        assert_eq!(greedy.last.keys.len(), greedy.last.neighbors() * N_ACTIONS);
    }
}
