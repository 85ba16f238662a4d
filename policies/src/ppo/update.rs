//! One PPO update: epochs × shuffled minibatches of the batch's samples, each minibatch's
//! gradient computed in a fixed number of shards in parallel and summed in shard order
//! (so the result does not depend on the thread count), clipped by global norm, then one
//! Adam step for the actor and one for the critic.
//!
//! The critic learns normalised returns (G - μ)/σ; μ and σ are exponential moving averages
//! of the batches' return mean and second moment ([`ValueNorm`], debiased), and every time
//! they move the critic's output layer is rescaled so that its outputs in return units are
//! unchanged (PopArt, van Hasselt et al. 2016, "preserving outputs precisely"). The local
//! rewards r_i ≈ exp(-ψ) are ≈ 1 with small variations, so returns are ≈ 1/(1-γ) = 100
//! with spreads of a few units: without normalisation the critic would spend its capacity on
//! the constant.

use super::critic::{ValueFn, ValueScratch};
use super::loss::{
    policy_loss, safety_loss, target_loss, value_loss, PolicyStats, PolicyTarget, Target,
    TargetStats,
};
use super::rollout::Episode;
use crate::nn::param::clip_global_norm;
use crate::nn::{ActorCache, ActorNet, Adam, Batch};
use crate::shield::ActionSet;
use murmur_world::{action, Vec2, N_ACTIONS};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Running return statistics (EMA with debiasing).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValueNorm {
    pub beta: f64,
    pub mean_acc: f64,
    pub sq_acc: f64,
    pub weight: f64,
}

/// Smallest σ the normaliser reports.
const MIN_STD: f64 = 1e-3;

impl ValueNorm {
    pub fn new(beta: f64) -> Self {
        Self {
            beta,
            mean_acc: 0.0,
            sq_acc: 0.0,
            weight: 0.0,
        }
    }

    /// (μ, σ); (0, 1) before the first update.
    pub fn stats(&self) -> (f64, f64) {
        if self.weight <= 0.0 {
            return (0.0, 1.0);
        }
        let mean = self.mean_acc / self.weight;
        let var = self.sq_acc / self.weight - mean * mean;
        (mean, var.max(MIN_STD * MIN_STD).sqrt())
    }

    /// Fold in one batch of returns.
    pub fn update(&mut self, returns: impl Iterator<Item = f32>) {
        let (mut n, mut s, mut s2) = (0.0f64, 0.0f64, 0.0f64);
        for r in returns {
            let r = r as f64;
            n += 1.0;
            s += r;
            s2 += r * r;
        }
        if n == 0.0 {
            return;
        }
        let b = self.beta;
        self.mean_acc = b * self.mean_acc + (1.0 - b) * s / n;
        self.sq_acc = b * self.sq_acc + (1.0 - b) * s2 / n;
        self.weight = b * self.weight + (1.0 - b);
    }
}

/// Hyper-parameters of one update (from the training config).
#[derive(Clone, Copy, Debug)]
pub struct UpdateParams {
    pub epochs: usize,
    pub minibatch: usize,
    pub shards: usize,
    pub clip: f64,
    pub entropy_coef: f64,
    pub value_coef: f64,
    pub max_grad_norm: f64,
    pub lr: f64,
    /// σ (m/s²) of the demonstrator's smoothed target (0: one-hot on its action).
    pub demo_sigma: f64,
}

/// Averages over the update's minibatches.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
    pub grad_norm_actor: f64,
    pub grad_norm_critic: f64,
    pub minibatches: u64,
    /// Mean KL(π_teacher ‖ π) over the pulled samples (0 without a teacher).
    pub teacher_kl: f64,
    /// Pulled samples per minibatch (mean).
    pub teacher_pulled: f64,
    /// Mean cross-entropy −Σ_k p_k log π_k to the demonstrator's target (one-hot: −log π(a_demo))
    /// over the demonstrated samples (0 without a demonstrator).
    pub demo_cross_entropy: f64,
    /// Share of the demonstrated samples whose most probable action is the demonstrator's.
    pub demo_agreement: f64,
    /// Demonstrated samples per minibatch (mean).
    pub demo_pulled: f64,
    /// Mean −log Σ_{k safe} π_k over the samples the shield labels (0 without `shield_coef`).
    pub shield_unsafe_logp: f64,
    /// Share of the shield-labelled samples whose most probable action is safe.
    pub shield_agreement: f64,
    /// Shield-labelled samples per minibatch (mean).
    pub shield_pulled: f64,
}

/// One shard's buffers, kept across minibatches.
#[derive(Default)]
struct Shard {
    batch: Batch<f32>,
    targets: Vec<PolicyTarget<f32>>,
    returns: Vec<f32>,
    actor_cache: ActorCache<f32>,
    critic: ValueScratch<f32>,
    /// Per sample its robot; per (episode, step) its state group (central critic).
    robots: Vec<u32>,
    groups: HashMap<(u32, usize), u32>,
    dlogp: Vec<f32>,
    /// Per sample β w of the teacher term and its teacher, one teacher's share of `pull`,
    /// and that teacher's outputs.
    pull: Vec<f32>,
    teacher_of: Vec<u8>,
    teacher_pull: Vec<f32>,
    teacher_cache: ActorCache<f32>,
    teacher_stats: TargetStats,
    /// Per sample β_d w of the demonstrator term and the demonstrator's action.
    demo_pull: Vec<f32>,
    demo: Vec<u8>,
    /// Per sample the target distribution (B × 130).
    demo_target: Vec<f32>,
    demo_stats: TargetStats,
    /// Per sample β_s w of the safety term and the shield's safe set.
    shield_pull: Vec<f32>,
    safe: Vec<ActionSet>,
    shield_stats: TargetStats,
    dv: Vec<f32>,
    g_actor: Vec<f32>,
    g_critic: Vec<f32>,
    stats: PolicyStats,
    value_loss: f64,
}

/// The sample reference (episode, sample).
pub type SampleRef = (u32, u32);

/// Everything a shard reads.
struct Ctx<'a> {
    episodes: &'a [Episode],
    actor: &'a ActorNet,
    actor_params: &'a [f32],
    teachers: &'a [Teacher<'a>],
    critic: &'a ValueFn,
    critic_params: &'a [f32],
    adv_norm: (f64, f64),
    value_norm: (f64, f64),
    up: UpdateParams,
    /// Active samples and all samples of the whole minibatch.
    n_active: f64,
    n_total: f64,
}

impl Shard {
    fn run(&mut self, idx: &[SampleRef], c: &Ctx) {
        let keys = c.actor.uses_keys();
        let central = c.critic.net.is_central();
        self.batch.clear();
        self.targets.clear();
        self.returns.clear();
        self.robots.clear();
        self.groups.clear();
        self.pull.clear();
        self.teacher_of.clear();
        self.demo_pull.clear();
        self.demo.clear();
        self.demo_target.clear();
        self.shield_pull.clear();
        self.safe.clear();
        for &(e, s) in idx {
            let ep = &c.episodes[e as usize];
            let s = s as usize;
            ep.push_samples(s..s + 1, keys, &mut self.batch);
            self.robots.push(ep.robot_of(s));
            if central {
                let t = s / ep.robots;
                let batch = &mut self.batch;
                let g = *self
                    .groups
                    .entry((e, t))
                    .or_insert_with(|| batch.push_state(ep.state_rows(t)));
                self.batch.state_of.push(g);
            }
            self.targets.push(PolicyTarget {
                action: ep.actions[s] as usize,
                old_logp: ep.logp[s],
                advantage: ((ep.advantages[s] as f64 - c.adv_norm.0) / c.adv_norm.1) as f32,
                weight: if ep.active[s] { 1.0 } else { 0.0 },
            });
            self.pull
                .push(if ep.active[s] { ep.teacher_coef } else { 0.0 });
            self.teacher_of.push(ep.teacher);
            let demo = ep.demo.get(s).copied();
            let pull = match demo {
                Some(_) if ep.active[s] => ep.demo_coef,
                _ => 0.0,
            };
            self.demo.push(demo.unwrap_or(0));
            self.demo_pull.push(pull);
            let mut p = [0.0f32; N_ACTIONS];
            if let (Some(a), true) = (demo, pull > 0.0) {
                match ep.demo_accel.get(s) {
                    Some(&[ax, ay, vx, vy, cx, cy]) if c.up.demo_sigma > 0.0 => {
                        action::soft_nearest(
                            Vec2::new(ax, ay),
                            Vec2::new(vx, vy),
                            Vec2::new(cx, cy),
                            c.up.demo_sigma as f32,
                            &mut p,
                        )
                    }
                    _ => p[a as usize] = 1.0,
                }
            }
            self.demo_target.extend_from_slice(&p);
            // Labelled where some action is unsafe and some is safe.
            let set = ep.safe.get(s).copied().unwrap_or(ActionSet::ALL);
            let labelled = ep.active[s] && set != ActionSet::ALL && !set.is_empty();
            self.shield_pull
                .push(if labelled { ep.shield_coef } else { 0.0 });
            self.safe.push(set);
            self.returns
                .push(((ep.returns[s] as f64 - c.value_norm.0) / c.value_norm.1) as f32);
        }
        self.g_actor.clear();
        self.g_actor.resize(c.actor.n_params(), 0.0);
        self.g_critic.clear();
        self.g_critic.resize(c.critic.n_params(), 0.0);
        c.actor
            .forward(c.actor_params, &self.batch, &mut self.actor_cache);
        self.stats = policy_loss(
            &self.actor_cache.logp,
            &self.targets,
            c.up.clip,
            c.up.entropy_coef,
            c.n_active,
            &mut self.dlogp,
        );
        self.teacher_stats = TargetStats::default();
        for (k, t) in c.teachers.iter().enumerate() {
            self.teacher_pull.clear();
            self.teacher_pull
                .extend(self.pull.iter().zip(&self.teacher_of).map(|(&b, &of)| {
                    if of as usize == k {
                        b
                    } else {
                        0.0
                    }
                }));
            if self.teacher_pull.iter().all(|&b| b == 0.0) {
                continue;
            }
            t.net
                .forward(t.params, &self.batch, &mut self.teacher_cache);
            self.teacher_stats.add(&target_loss(
                &self.actor_cache.logp,
                Target::LogProbs(&self.teacher_cache.logp),
                None,
                &self.teacher_pull,
                c.n_active,
                &mut self.dlogp,
            ));
        }
        self.demo_stats = TargetStats::default();
        if self.demo_pull.iter().any(|&b| b > 0.0) {
            self.demo_stats = target_loss(
                &self.actor_cache.logp,
                Target::Probs(&self.demo_target),
                Some(&self.demo),
                &self.demo_pull,
                c.n_active,
                &mut self.dlogp,
            );
        }
        self.shield_stats = TargetStats::default();
        if self.shield_pull.iter().any(|&b| b > 0.0) {
            self.shield_stats = safety_loss(
                &self.actor_cache.logp,
                &self.safe,
                &self.shield_pull,
                c.n_active,
                &mut self.dlogp,
            );
        }
        c.actor.backward(
            c.actor_params,
            &self.batch,
            &mut self.actor_cache,
            &self.dlogp,
            &mut self.g_actor,
        );
        let values = c
            .critic
            .forward(c.critic_params, &self.batch, &self.robots, &mut self.critic);
        self.value_loss = value_loss(values, &self.returns, c.n_total, &mut self.dv);
        let vc = c.up.value_coef as f32;
        self.dv.iter_mut().for_each(|d| *d *= vc);
        c.critic.backward(
            c.critic_params,
            &self.batch,
            &mut self.critic,
            &self.dv,
            &mut self.g_critic,
        );
    }
}

/// Fisher–Yates shuffle with `rng`.
fn shuffle<T>(v: &mut [T], rng: &mut ChaCha8Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.random_range(0..=i);
        v.swap(i, j);
    }
}

/// A fixed actor a policy is pulled towards (a `teacher` of the config or of a [[mix]] entry).
#[derive(Clone, Copy)]
pub struct Teacher<'a> {
    pub net: &'a ActorNet,
    pub params: &'a [f32],
}

/// The trainable state an update changes.
pub struct Learner<'a> {
    pub actor: &'a ActorNet,
    pub actor_params: &'a mut Vec<f32>,
    /// The run's teachers; an episode's `teacher` indexes them.
    pub teachers: Vec<Teacher<'a>>,
    pub actor_adam: &'a mut Adam,
    pub critic: &'a ValueFn,
    pub critic_params: &'a mut Vec<f32>,
    pub critic_adam: &'a mut Adam,
}

/// Run the PPO update on `episodes` (advantages and returns filled in). `shuffle_seed`
/// fixes the minibatch order.
pub fn update(
    l: Learner,
    episodes: &[Episode],
    value_norm: (f64, f64),
    up: &UpdateParams,
    shuffle_seed: u64,
) -> UpdateStats {
    let mut refs: Vec<SampleRef> = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        refs.extend((0..ep.samples() as u32).map(|s| (e as u32, s)));
    }
    // Advantage normalisation over the batch's active samples.
    let (mut n, mut s, mut s2) = (0.0f64, 0.0f64, 0.0f64);
    for ep in episodes {
        for (a, &act) in ep.advantages.iter().zip(&ep.active) {
            if act {
                let a = *a as f64;
                n += 1.0;
                s += a;
                s2 += a * a;
            }
        }
    }
    let adv_mean = if n > 0.0 { s / n } else { 0.0 };
    let adv_std = if n > 1.0 {
        (s2 / n - adv_mean * adv_mean).max(0.0).sqrt().max(1e-8)
    } else {
        1.0
    };
    let mut rng = ChaCha8Rng::seed_from_u64(shuffle_seed);
    let mut shards: Vec<Shard> = (0..up.shards).map(|_| Shard::default()).collect();
    let mut g_actor = vec![0.0f32; l.actor.n_params()];
    let mut g_critic = vec![0.0f32; l.critic.n_params()];
    let mut st = UpdateStats::default();
    let (mut teacher, mut demo, mut shield) = <(TargetStats, TargetStats, TargetStats)>::default();
    for _ in 0..up.epochs {
        shuffle(&mut refs, &mut rng);
        for mb in refs.chunks(up.minibatch) {
            let n_active = mb
                .iter()
                .filter(|&&(e, s)| episodes[e as usize].active[s as usize])
                .count() as f64;
            let per = mb.len().div_ceil(up.shards);
            let ctx = Ctx {
                episodes,
                actor: l.actor,
                actor_params: l.actor_params,
                teachers: &l.teachers,
                critic: l.critic,
                critic_params: l.critic_params,
                adv_norm: (adv_mean, adv_std),
                value_norm,
                up: *up,
                n_active,
                n_total: mb.len() as f64,
            };
            let used = mb.chunks(per).len();
            shards[..used]
                .par_iter_mut()
                .zip(mb.par_chunks(per))
                .for_each(|(sh, idx)| sh.run(idx, &ctx));
            g_actor.fill(0.0);
            g_critic.fill(0.0);
            let mut ps = PolicyStats::default();
            let mut ts = TargetStats::default();
            let mut ds = TargetStats::default();
            let mut ss = TargetStats::default();
            let mut vl = 0.0;
            for sh in &shards[..used] {
                for (a, &b) in g_actor.iter_mut().zip(&sh.g_actor) {
                    *a += b;
                }
                for (a, &b) in g_critic.iter_mut().zip(&sh.g_critic) {
                    *a += b;
                }
                ps.add(&sh.stats);
                ts.add(&sh.teacher_stats);
                ds.add(&sh.demo_stats);
                ss.add(&sh.shield_stats);
                vl += sh.value_loss;
            }
            let na = clip_global_norm(&mut g_actor, up.max_grad_norm);
            let nc = clip_global_norm(&mut g_critic, up.max_grad_norm);
            // A non-finite gradient would destroy the weights: skip that step.
            if na.is_finite() && nc.is_finite() {
                l.actor_adam.step(l.actor_params, &g_actor, up.lr);
                l.critic_adam.step(l.critic_params, &g_critic, up.lr);
            }
            st.policy_loss += ps.loss + ts.loss + ds.loss + ss.loss;
            demo.add(&ds);
            shield.add(&ss);
            st.value_loss += vl;
            teacher.add(&ts);
            let act = ps.active.max(1.0);
            st.entropy += ps.entropy / act;
            st.approx_kl += ps.approx_kl / act;
            st.clip_frac += ps.clipped / act;
            st.grad_norm_actor += na;
            st.grad_norm_critic += nc;
            st.minibatches += 1;
        }
    }
    let k = st.minibatches.max(1) as f64;
    st.policy_loss /= k;
    st.value_loss /= k;
    st.entropy /= k;
    st.approx_kl /= k;
    st.clip_frac /= k;
    st.grad_norm_actor /= k;
    st.grad_norm_critic /= k;
    st.teacher_kl = teacher.sum / teacher.pulled.max(1.0);
    st.teacher_pulled = teacher.pulled / k;
    st.demo_cross_entropy = demo.sum / demo.pulled.max(1.0);
    st.demo_agreement = demo.agree / demo.pulled.max(1.0);
    st.demo_pulled = demo.pulled / k;
    st.shield_unsafe_logp = shield.sum / shield.pulled.max(1.0);
    st.shield_agreement = shield.agree / shield.pulled.max(1.0);
    st.shield_pulled = shield.pulled / k;
    st
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_norm_tracks_mean_and_std() {
        let mut v = ValueNorm::new(0.9);
        assert_eq!(v.stats(), (0.0, 1.0));
        v.update([98.0f32, 102.0].into_iter());
        let (m, s) = v.stats();
        assert!(
            (m - 100.0).abs() < 1e-9 && (s - 2.0).abs() < 1e-6,
            "{m} {s}"
        );
    }
}
