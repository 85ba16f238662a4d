//! QMIX with action attention (Rashid et al. 2018; the paper's QMIX-AA ablation).
//!
//! - **Agent network**: the actor itself ([`ActorNet`], the action-attention structure over
//!   the 130 actions, parameters shared by all robots). Its logits z_i are the robot's
//!   utilities scaled by the temperature τ: Q_i(o_i, ·) = τ z_i. So the deployed policy
//!   (greedy: argmax π = argmax Q_i) and the distribution a robot publishes to its
//!   neighbours, π = softmax(z_i) = softmax(Q_i/τ), are those of the very weights file
//!   QMIX writes: `policy.safetensors` runs in `run`, `launch` and `eval` like any actor.
//!   τ (`temperature`, default 1) only sets how peaked the published keys are; QMIX's
//!   per-agent utilities have no fixed scale (the mixer's non-negative weights absorb any),
//!   so no value is more principled than another, and `updates.csv` records the keys'
//!   entropy (`key_entropy`, ln 130 = 4.87 is uniform).
//! - **Mixer**: [`MixerNet`], monotonic in every Q_i, hypernetworks on the global state (all
//!   robots' own features through a set encoder), defined for any number of robots.
//! - **Learning**: off-policy TD(0) on joint transitions (s_t, {o_i, a_i}, r_t, s_{t+1})
//!   sampled uniformly from a replay buffer of the last `buffer_episodes` episodes
//!   ([`Replay`]): y = r_t + γ Q_tot^−(s_{t+1}, {a*_i}), a*_i = argmax_a Q_i(o'_i, a) of the
//!   online network (Double Q, `double_q`) or of the target network, evaluated by the
//!   target agent network and target mixer (hard copies every `target_update` gradient
//!   steps); loss ½(Q_tot − y)² averaged over the minibatch; one Adam step for the agent
//!   network and one for the mixer per minibatch, gradients clipped by their joint global
//!   norm (`max_grad_norm`, pymarl's 10). The 500-step time limit is a truncation: the
//!   last step bootstraps from the observation after it, like PPO's GAE.
//! - **Reward**: the team reward, the mean over robots of what `reward = "global"` gives
//!   each (exp(-H), minus the collision penalty of the robots that touched), times
//!   `reward_scale` (default 0.01 = 1 − γ, so Q_tot is of the order of one step's reward
//!   rather than 1/(1 − γ) = 100 of them, and the mixer's outputs start near their targets).
//! - **Exploration**: ε-greedy per robot with its own policy rng, ε linear from
//!   `epsilon_start` to `epsilon_end` over the first `epsilon_anneal_steps` world-steps.
//! - **Budget**: a batch collects `episodes_per_batch` episodes like PPO, then takes
//!   round(`replay_ratio` · new steps / `minibatch_steps`) gradient steps of
//!   `minibatch_steps` joint transitions each (8 steps × 30 robots = 240 robot-samples,
//!   PPO's minibatch is 256), so every collected step is replayed `replay_ratio` times on
//!   average, as PPO's one epoch sees each sample once.
//!
//! A stopped robot's value still enters the mixer (its command had no effect, and the
//! mixer learns so from the state's `stopped` features). Resuming is bit for bit: the
//! checkpoint holds the target networks, the gradient-step count and the replay buffer.

pub mod replay;

pub use replay::Replay;

use crate::experience::Episode;
use crate::nn::param::global_norm;
use crate::nn::{ActorCache, ActorNet, Adam, Batch, MixerCache, MixerConfig, MixerNet, Real};
use murmur_world::N_ACTIONS;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// `[qmix]` of the training config (algorithm = "qmix").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QmixConfig {
    pub mixer: MixerConfig,
    /// Episodes the replay buffer holds (a 30-robot, 500-step episode is ≈ 13 MB).
    pub buffer_episodes: usize,
    /// Joint transitions per minibatch.
    pub minibatch_steps: usize,
    /// Gradient steps per batch = round(replay_ratio · new steps / minibatch_steps).
    pub replay_ratio: f64,
    /// Gradient steps between hard target-network updates.
    pub target_update: u64,
    pub epsilon_start: f64,
    pub epsilon_end: f64,
    /// World-steps over which ε falls linearly from start to end.
    pub epsilon_anneal_steps: u64,
    /// Pick a* with the online network, value it with the target network (van Hasselt).
    pub double_q: bool,
    /// τ: Q_i = τ · logits, published keys softmax(Q_i/τ).
    pub temperature: f64,
    /// The team reward is multiplied by this.
    pub reward_scale: f64,
    /// Joint global-norm clip of the agent network's and the mixer's gradients.
    pub max_grad_norm: f64,
}

impl Default for QmixConfig {
    fn default() -> Self {
        Self {
            mixer: MixerConfig::default(),
            buffer_episodes: 25,
            minibatch_steps: 8,
            replay_ratio: 1.0,
            target_update: 200,
            epsilon_start: 1.0,
            epsilon_end: 0.05,
            epsilon_anneal_steps: 100_000,
            double_q: true,
            temperature: 1.0,
            reward_scale: 0.01,
            max_grad_norm: 10.0,
        }
    }
}

impl QmixConfig {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    pub fn validate(&self) -> Result<(), crate::Error> {
        self.mixer.validate()?;
        let count = |name: &str, v: u64, lo: u64, hi: u64| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(crate::error::invalid!(
                    "qmix.{name} must be in {lo}..={hi}, got {v}"
                ))
            }
        };
        count("buffer_episodes", self.buffer_episodes as u64, 1, 100_000)?;
        count("minibatch_steps", self.minibatch_steps as u64, 1, 1 << 20)?;
        count("target_update", self.target_update, 1, u64::MAX)?;
        let real = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(crate::error::invalid!(
                    "qmix.{name} must be in [{lo}, {hi}], got {v}"
                ))
            }
        };
        real("replay_ratio", self.replay_ratio, 1e-6, 1e6)?;
        real("epsilon_start", self.epsilon_start, 0.0, 1.0)?;
        real("epsilon_end", self.epsilon_end, 0.0, 1.0)?;
        real("temperature", self.temperature, 1e-6, 1e6)?;
        real("reward_scale", self.reward_scale, 1e-9, 1e9)?;
        real("max_grad_norm", self.max_grad_norm, 1e-9, 1e9)
    }

    /// ε after `world_steps` world-steps.
    pub fn epsilon(&self, world_steps: u64) -> f32 {
        let f = if self.epsilon_anneal_steps == 0 {
            1.0
        } else {
            (world_steps as f64 / self.epsilon_anneal_steps as f64).min(1.0)
        };
        (self.epsilon_start + f * (self.epsilon_end - self.epsilon_start)) as f32
    }
}

/// QMIX's part of a training state (next to the online networks and their Adam states).
#[derive(Clone, Debug, PartialEq)]
pub struct QmixState {
    pub target_actor: Vec<f32>,
    pub target_mixer: Vec<f32>,
    /// Gradient steps taken over the run.
    pub grad_steps: u64,
    pub replay: Replay,
}

impl QmixState {
    /// Targets equal to the online networks, an empty buffer.
    pub fn new(actor: &[f32], mixer: &[f32], capacity: usize) -> Self {
        Self {
            target_actor: actor.to_vec(),
            target_mixer: mixer.to_vec(),
            grad_steps: 0,
            replay: Replay::new(capacity),
        }
    }
}

/// Columns of a QMIX run's `updates.csv`: td_loss, q_tot and target are means over the
/// batch's minibatches (in scaled reward units), epsilon the exploration rate the batch
/// was collected with, key_entropy the mean entropy of the published distributions.
pub const UPDATES_HEADER: &str = "batch,episodes,world_steps,mean_reward,success_rate,\
td_loss,q_tot,target,epsilon,key_entropy,grad_norm_q,grad_norm_mixer,updates,grad_steps,\
buffer_episodes,rollout_s,update_s,wall_s";

/// Means over one batch's gradient steps.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct QmixStats {
    pub td_loss: f64,
    pub q_tot: f64,
    pub target: f64,
    pub grad_norm_q: f64,
    pub grad_norm_mixer: f64,
    pub updates: u64,
}

/// The networks.
#[derive(Clone, Copy)]
pub struct Nets<'a> {
    pub actor: &'a ActorNet,
    pub mixer: &'a MixerNet,
}

/// A minibatch of joint transitions: every robot of transition k is a row of group k.
#[derive(Clone, Debug)]
pub struct Transitions<T> {
    /// Observations at t (keys if the actor reads them).
    pub now: Batch<T>,
    /// Observations at t + 1.
    pub next: Batch<T>,
    /// Groups + 1 offsets into the robots (rows of `now` and `next`).
    pub groups: Vec<u32>,
    /// Per row: the action taken at t.
    pub actions: Vec<usize>,
    /// Per group: the scaled team reward of step t.
    pub rewards: Vec<T>,
}

impl<T: Real> Default for Transitions<T> {
    fn default() -> Self {
        Self {
            now: Batch::default(),
            next: Batch::default(),
            groups: vec![0],
            actions: Vec::new(),
            rewards: Vec::new(),
        }
    }
}

impl Transitions<f32> {
    fn clear(&mut self) {
        self.now.clear();
        self.next.clear();
        self.groups.clear();
        self.groups.push(0);
        self.actions.clear();
        self.rewards.clear();
    }

    /// Add step t of `ep`.
    pub fn push(&mut self, ep: &Episode, t: usize, keys: bool, reward_scale: f64) {
        let n = ep.robots;
        ep.push_samples(t * n..(t + 1) * n, keys, &mut self.now);
        ep.push_frame(t + 1, keys, &mut self.next);
        self.groups.push(self.now.len() as u32);
        self.actions
            .extend(ep.actions[t * n..(t + 1) * n].iter().map(|&a| a as usize));
        let r: f64 = ep.rewards[t * n..(t + 1) * n]
            .iter()
            .map(|&r| r as f64)
            .sum::<f64>()
            / n as f64;
        self.rewards.push((r * reward_scale) as f32);
    }

    /// The same transitions in another scalar type.
    pub fn cast<U: Real>(&self) -> Transitions<U> {
        Transitions {
            now: self.now.cast(),
            next: self.next.cast(),
            groups: self.groups.clone(),
            actions: self.actions.clone(),
            rewards: crate::nn::real::cast(&self.rewards),
        }
    }
}

/// Buffers of [`targets`] and [`td_loss`].
#[derive(Clone, Debug, Default)]
pub struct QScratch<T> {
    a: ActorCache<T>,
    a_next: ActorCache<T>,
    a_next_target: ActorCache<T>,
    m: MixerCache<T>,
    m_target: MixerCache<T>,
    q: Vec<T>,
    q_next: Vec<T>,
    dq_tot: Vec<T>,
    dq: Vec<T>,
    dlogits: Vec<T>,
}

/// Index of the largest entry (the lowest on ties).
fn argmax<T: Real>(row: &[T]) -> usize {
    let mut best = 0;
    for (k, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = k;
        }
    }
    best
}

/// The TD targets y_k = r_k + γ Q_tot^−(s_{k,t+1}, {a*_i}) of every transition (no
/// gradient flows through them).
#[allow(clippy::too_many_arguments)]
pub fn targets<T: Real>(
    n: Nets,
    online_q: &[T],
    target_q: &[T],
    target_mixer: &[T],
    tr: &Transitions<T>,
    gamma: f64,
    temperature: f64,
    double_q: bool,
    s: &mut QScratch<T>,
) -> Vec<T> {
    let tau = T::from_f64(temperature);
    n.actor.forward(target_q, &tr.next, &mut s.a_next_target);
    let zt = s.a_next_target.head.output();
    if double_q {
        n.actor.forward(online_q, &tr.next, &mut s.a_next);
    }
    let pick = if double_q { s.a_next.head.output() } else { zt };
    s.q_next.clear();
    for (row_t, row_p) in zt.chunks_exact(N_ACTIONS).zip(pick.chunks_exact(N_ACTIONS)) {
        s.q_next.push(tau * row_t[argmax(row_p)]);
    }
    n.mixer.forward(
        target_mixer,
        &s.q_next,
        &tr.next.own,
        &tr.groups,
        &mut s.m_target,
    );
    let g = T::from_f64(gamma);
    tr.rewards
        .iter()
        .zip(&s.m_target.q_tot)
        .map(|(&r, &q)| r + g * q)
        .collect()
}

/// The TD loss Σ_k ½ (Q_tot,k − y_k)² / `norm` (norm: the transitions of the whole
/// minibatch, so that shards add up), its gradients accumulated into `g_q` (agent
/// network) and `g_mixer`. Returns (loss, Σ_k Q_tot,k).
#[allow(clippy::too_many_arguments)]
pub fn td_loss<T: Real>(
    n: Nets,
    q_params: &[T],
    mixer_params: &[T],
    tr: &Transitions<T>,
    y: &[T],
    temperature: f64,
    norm: f64,
    s: &mut QScratch<T>,
    g_q: &mut [T],
    g_mixer: &mut [T],
) -> (f64, f64) {
    let tau = T::from_f64(temperature);
    n.actor.forward(q_params, &tr.now, &mut s.a);
    let z = s.a.head.output();
    s.q.clear();
    s.q.extend(
        tr.actions
            .iter()
            .enumerate()
            .map(|(i, &a)| tau * z[i * N_ACTIONS + a]),
    );
    n.mixer
        .forward(mixer_params, &s.q, &tr.now.own, &tr.groups, &mut s.m);
    let inv = 1.0 / norm.max(1.0);
    let (mut loss, mut q_sum) = (0.0, 0.0);
    s.dq_tot.clear();
    for (&q, &t) in s.m.q_tot.iter().zip(y) {
        let e = (q - t).to_f64();
        loss += 0.5 * e * e * inv;
        q_sum += q.to_f64();
        s.dq_tot.push(T::from_f64(e * inv));
    }
    n.mixer.backward(
        mixer_params,
        &s.q,
        &tr.now.own,
        &tr.groups,
        &mut s.m,
        &s.dq_tot,
        g_mixer,
        &mut s.dq,
    );
    s.dlogits.clear();
    s.dlogits.resize(tr.now.len() * N_ACTIONS, T::ZERO);
    for (i, (&a, &d)) in tr.actions.iter().zip(&s.dq).enumerate() {
        s.dlogits[i * N_ACTIONS + a] = tau * d;
    }
    n.actor
        .backward_logits(q_params, &tr.now, &mut s.a, &s.dlogits, g_q);
    (loss, q_sum)
}

/// Mean entropy of the distributions the robots published (their keys), steps 1.. of every
/// episode.
pub fn key_entropy(episodes: &[Episode]) -> f64 {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for ep in episodes {
        for row in ep.dists.chunks_exact(N_ACTIONS).skip(ep.robots) {
            sum -= row
                .iter()
                .filter(|&&p| p > 0.0)
                .map(|&p| p as f64 * (p as f64).ln())
                .sum::<f64>();
            count += 1;
        }
    }
    sum / count.max(1) as f64
}

/// The mutable state one batch of QMIX updates changes.
pub struct QLearner<'a> {
    pub nets: Nets<'a>,
    pub actor_params: &'a mut Vec<f32>,
    pub actor_adam: &'a mut Adam,
    pub mixer_params: &'a mut Vec<f32>,
    pub mixer_adam: &'a mut Adam,
    pub state: &'a mut QmixState,
}

/// Fixed hyper-parameters of an update.
#[derive(Clone, Copy, Debug)]
pub struct UpdateParams<'a> {
    pub cfg: &'a QmixConfig,
    pub gamma: f64,
    pub lr: f64,
    pub shards: usize,
}

#[derive(Default)]
struct Shard {
    tr: Transitions<f32>,
    s: QScratch<f32>,
    g_q: Vec<f32>,
    g_mixer: Vec<f32>,
    loss: f64,
    q_sum: f64,
    y_sum: f64,
}

/// After the batch's episodes are in the buffer: round(replay_ratio · `new_steps` /
/// minibatch_steps) gradient steps (at least one) on transitions drawn with `seed`.
pub fn update(l: QLearner, up: UpdateParams, new_steps: usize, seed: u64) -> QmixStats {
    let cfg = up.cfg;
    let updates =
        ((cfg.replay_ratio * new_steps as f64 / cfg.minibatch_steps as f64).round() as u64).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut shards: Vec<Shard> = (0..up.shards).map(|_| Shard::default()).collect();
    let keys = l.nets.actor.uses_keys();
    let total = l.state.replay.transitions();
    let mut g_q = vec![0.0f32; l.actor_params.len()];
    let mut g_mixer = vec![0.0f32; l.mixer_params.len()];
    let mut st = QmixStats::default();
    for _ in 0..updates {
        let picks: Vec<(usize, usize)> = (0..cfg.minibatch_steps)
            .map(|_| l.state.replay.locate(rng.random_range(0..total)))
            .collect();
        let per = picks.len().div_ceil(up.shards);
        let used = picks.chunks(per).len();
        let replay = &l.state.replay;
        let (target_q, target_mixer) = (&l.state.target_actor, &l.state.target_mixer);
        let (qp, mp): (&[f32], &[f32]) = (l.actor_params, l.mixer_params);
        let norm = picks.len() as f64;
        shards[..used]
            .par_iter_mut()
            .zip(picks.par_chunks(per))
            .for_each(|(sh, idx)| {
                sh.tr.clear();
                for &(e, t) in idx {
                    sh.tr.push(&replay.episodes[e], t, keys, cfg.reward_scale);
                }
                let y = targets(
                    l.nets,
                    qp,
                    target_q,
                    target_mixer,
                    &sh.tr,
                    up.gamma,
                    cfg.temperature,
                    cfg.double_q,
                    &mut sh.s,
                );
                sh.y_sum = y.iter().map(|&v| v as f64).sum();
                sh.g_q.clear();
                sh.g_q.resize(qp.len(), 0.0);
                sh.g_mixer.clear();
                sh.g_mixer.resize(mp.len(), 0.0);
                (sh.loss, sh.q_sum) = td_loss(
                    l.nets,
                    qp,
                    mp,
                    &sh.tr,
                    &y,
                    cfg.temperature,
                    norm,
                    &mut sh.s,
                    &mut sh.g_q,
                    &mut sh.g_mixer,
                );
            });
        g_q.fill(0.0);
        g_mixer.fill(0.0);
        let (mut loss, mut q_sum, mut y_sum) = (0.0, 0.0, 0.0);
        for sh in &shards[..used] {
            for (a, &b) in g_q.iter_mut().zip(&sh.g_q) {
                *a += b;
            }
            for (a, &b) in g_mixer.iter_mut().zip(&sh.g_mixer) {
                *a += b;
            }
            loss += sh.loss;
            q_sum += sh.q_sum;
            y_sum += sh.y_sum;
        }
        // Joint clip: both gradients scaled by one factor.
        let (nq, nm) = (global_norm(&g_q), global_norm(&g_mixer));
        let joint = (nq * nq + nm * nm).sqrt();
        if joint.is_finite() {
            let scale = if joint > cfg.max_grad_norm {
                cfg.max_grad_norm / joint
            } else {
                1.0
            };
            if scale < 1.0 {
                let f = scale as f32;
                g_q.iter_mut()
                    .chain(g_mixer.iter_mut())
                    .for_each(|v| *v *= f);
            }
            l.actor_adam.step(l.actor_params, &g_q, up.lr);
            l.mixer_adam.step(l.mixer_params, &g_mixer, up.lr);
        }
        l.state.grad_steps += 1;
        if l.state.grad_steps.is_multiple_of(cfg.target_update) {
            l.state.target_actor.copy_from_slice(l.actor_params);
            l.state.target_mixer.copy_from_slice(l.mixer_params);
        }
        st.td_loss += loss;
        st.q_tot += q_sum / norm;
        st.target += y_sum / norm;
        st.grad_norm_q += nq;
        st.grad_norm_mixer += nm;
        st.updates += 1;
    }
    let k = st.updates.max(1) as f64;
    st.td_loss /= k;
    st.q_tot /= k;
    st.target /= k;
    st.grad_norm_q /= k;
    st.grad_norm_mixer /= k;
    st
}

#[cfg(test)]
mod tests;
