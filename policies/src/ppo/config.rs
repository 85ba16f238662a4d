//! The training configuration, loadable from TOML.
//!
//! Paper values (§V-A): γ 0.99, learning rate β 5e-4, c_e 0.001, n_b 5 episodes per batch,
//! minibatch n_m 256, 500 steps per episode, the `train` scenario with 30 robots, 50 000
//! episodes. What the paper leaves open, with our defaults:
//!
//! | field | default | why |
//! |-------|---------|-----|
//! | `epochs` (n_p) | 1 | a batch is 5 × 500 × 30 = 75 000 samples, ≈ 293 minibatches of 256 per epoch: one pass already takes many small steps, and more passes cost wall time linearly |
//! | `clip` ε | 0.2 | Schulman et al. 2017 |
//! | `gae_lambda` λ | 0.95 | Schulman et al. 2016 |
//! | `max_grad_norm` | 0.5 | per network, global norm; the common PPO default |
//! | `value_coef` | 0.5 | scales the critic gradient before its clipping |
//! | `adam` | β1 0.9, β2 0.999, ε 1e-5 | |
//! | `value_norm_beta` | 0.95 | return-normaliser EMA weight per batch (≈ last 20 batches) |
//! | `grad_shards` | 2 | minibatch split for 2 cores; results do not depend on the thread count |
//!
//! Beyond the paper (both off by default, so the defaults train the paper's setup):
//! - `collision_penalty` c: a robot's reward is r_i − c at every step it touches another robot
//!   and at the step it first touches an obstacle (`obstacle_penalty`, if given, for the
//!   latter; a step with both costs the larger). The paper's r_i averages the pair energy over
//!   a robot's neighbours, so one neighbour in contact among six costs it ≈ 2 % of its reward
//!   and robot–robot contact goes almost unpunished.
//! - `[[mix]]`: episodes drawn from several scenarios (each with robot and obstacle count
//!   ranges, a weight, and optionally its own `collision_penalty`, `obstacle_penalty`,
//!   `teacher_coef` and `demonstrator_coef`)
//!   instead of the single `scenario`; `mix_draw = "stratified"` takes the entries in turn
//!   instead of at random (every Σweight consecutive episodes hold each entry `weight` times),
//!   so a batch of Σweight episodes is always the whole mixture.
//! - `teacher` and `teacher_coef` β (kickstarting, Schmitt et al. 2018): the policy loss gains
//!   β · KL(π_teacher(·|o) ‖ π(·|o)) per active sample, the teacher an actor weights file or a
//!   shipped policy's name (`ppo-aa`), read on the same observation and keys. A `[[mix]]` entry's
//!   own `teacher_coef` overrides the config's, so a policy can be held to the shipped one on
//!   the single-flock episodes it already masters while it learns the meetings by itself, and
//!   its own `teacher` replaces the config's for its episodes (a run may have several teachers:
//!   each minibatch asks each teacher about its own samples only).
//! - `demonstrator` and `demonstrator_coef` β_d: any policy by name (`hpfc`, …) is asked, at
//!   every step of the collected episodes, what it would do in each robot's place; the policy
//!   loss gains β_d · (−log π(a_demo|o)) per active sample, a_demo the action nearest the
//!   demonstrator's acceleration (labels on the learner's own states, as DAgger's), or with
//!   `demonstrator_sigma` σ > 0 the cross-entropy to the actions weighted by how close their
//!   acceleration is to the demonstrator's. Per `[[mix]]` entry like `teacher_coef`, and an
//!   entry may name its own `demonstrator` (one episode kind labelled by an expert too slow for
//!   all of them, e.g. `dmpc` on the grid and `hpfc` on the meetings).
//! - `shield_coef` β_s: the safety filter of `<policy>+shield` ([`crate::shield`]) checks, at
//!   every step, which actions would still let the robot stop clear of everything it sees; the
//!   policy loss gains β_s · (−log Σ_{k safe} π(k|o)) on every active sample where some action
//!   is unsafe (and some is safe): the probability of choosing an unsafe action is pushed down,
//!   the safe actions keep their ratios. The shield only labels; the robots act on the policy's
//!   own samples. Per `[[mix]]` entry like `teacher_coef`; `shield_margin` (m, default the
//!   run-time shield's 0.02, also per entry) is the clearance the labels ask for, and
//!   `shield_robot_margin` (also per entry) a different one to the robots.
//! - `lidar_margin` (m): the trained policy reads every LiDAR hit this much closer (obstacle
//!   inflation, [`crate::nn::FeatureScales::lidar_margin`]); it is written into the weights,
//!   so the deployed policy reads its sectors as it was trained to.

use super::rollout::RewardMode;
use crate::nn::{ActorConfig, AdamConfig, CriticConfig};
use crate::qmix::QmixConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The training algorithm. Every one trains the same shared actor (the action-attention
/// network of `[actor]`) and deploys it the same way: greedy, decentralized, from local
/// observations. What differs is what it learns from (the credit assignment) and what its
/// critic sees.
///
/// | algorithm | reward | critic / learner |
/// |-----------|--------|------------------|
/// | `ppo` | `local` r_i (DTDE, the paper's) or `global` exp(-H) | one critic shared by all robots, V(o_i) of the local observation |
/// | `mappo` | `global` | one centralized critic V(s, o_i): the local observation and the global state through a set encoder (Yu et al. 2022, agent-specific global state) |
/// | `ippo` | `global` | independent per-robot critics V_k(o_i), k = i mod `ippo.critics`, each trained on its robot's samples only (Yu et al. 2022's IPPO without critic sharing) |
/// | `qmix` | `global` | the actor's logits are Q-values, mixed monotonically by a hypernetwork on the global state; off-policy TD from a replay buffer (Rashid et al. 2018; [`crate::qmix`]) |
///
/// `ppo` with `reward = "global"` and `ippo` differ exactly in critic sharing: one critic
/// learns from every robot's samples, against one critic per robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    Ppo,
    Mappo,
    Ippo,
    Qmix,
}

impl Algorithm {
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::Ppo => "ppo",
            Algorithm::Mappo => "mappo",
            Algorithm::Ippo => "ippo",
            Algorithm::Qmix => "qmix",
        }
    }
}

/// `ippo`'s critics.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IppoConfig {
    /// Independent critics; robot i uses critic i mod `critics`. 50 covers the paper grid's
    /// largest flock, so no two robots of one episode share a critic.
    pub critics: usize,
}

impl Default for IppoConfig {
    fn default() -> Self {
        Self { critics: 50 }
    }
}

impl IppoConfig {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// One entry of the episode mixture: episodes of `scenario` with robot and obstacle counts
/// drawn uniformly from the inclusive ranges, picked with probability ∝ `weight`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixEntry {
    pub scenario: String,
    #[serde(default = "one")]
    pub weight: u32,
    /// `[lo, hi]` robots per flock (None: the scenario's).
    #[serde(default)]
    pub robots: Option<[usize; 2]>,
    /// `[lo, hi]` random obstacles (None: the scenario's draw).
    #[serde(default)]
    pub obstacles: Option<[usize; 2]>,
    /// This entry's collision penalty (None: the config's `collision_penalty`), so contact
    /// can cost more in the episodes built to teach avoiding it (encounters, dense flocks)
    /// than in those that teach order (train, paper grid).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collision_penalty: Option<f64>,
    /// This entry's obstacle contact penalty (None: the config's `obstacle_penalty`, else
    /// this entry's collision penalty).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obstacle_penalty: Option<f64>,
    /// This entry's weight β of the KL to the teacher (None: the config's `teacher_coef`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_coef: Option<f64>,
    /// This entry's teacher (None: the config's `teacher`), so that one kind of episode can
    /// learn from another policy than the rest (the single-flock policy on the small flocks of
    /// the paper grid, a multi-flock one on the large).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<String>,
    /// This entry's weight β_d of the demonstrator's cross-entropy (None: the config's
    /// `demonstrator_coef`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demonstrator_coef: Option<f64>,
    /// This entry's demonstrator (None: the config's `demonstrator`), so that one kind of
    /// episode can learn from an expert too slow to ask on every episode (`dmpc` on the paper
    /// grid while `hpfc` labels the meetings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demonstrator: Option<String>,
    /// This entry's weight β_s of the safety term (None: the config's `shield_coef`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_coef: Option<f64>,
    /// The clearance (m) this entry's safety labels ask for (None: the config's
    /// `shield_margin`), so one kind of episode can ask for more room than another.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_margin: Option<f64>,
    /// The clearance (m) this entry's labels keep to the robots (None: the config's
    /// `shield_robot_margin`, else this entry's `shield_margin`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_robot_margin: Option<f64>,
    /// World parameters laid over the scenario's for this entry's episodes: a partial
    /// `[params]` table (`params = { grf = { c_t1 = 0.01 } }`: a stronger pull to the target in
    /// the reward), so a reward shaped for training needs no copy of the scenario file. Every
    /// entry must keep the observation scaling of the first (the policy has one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub params: Option<toml::Table>,
}

impl MixEntry {
    /// An entry of weight 1 drawing `scenario` as it is: its own robot and obstacle counts,
    /// the config's penalties and coefficients.
    pub fn of(scenario: impl Into<String>) -> Self {
        Self {
            scenario: scenario.into(),
            weight: 1,
            robots: None,
            obstacles: None,
            collision_penalty: None,
            obstacle_penalty: None,
            teacher_coef: None,
            teacher: None,
            demonstrator_coef: None,
            demonstrator: None,
            shield_coef: None,
            shield_margin: None,
            shield_robot_margin: None,
            params: None,
        }
    }

    /// The clearances this entry's safety labels ask for: `shield_margin` (the entry's, else
    /// the config's) to the obstacles, and to the robots unless a `shield_robot_margin` (the
    /// entry's, else the config's) says otherwise.
    pub fn shield_clearance(&self, config: &TrainConfig) -> crate::shield::Clearance {
        let margin = self.shield_margin.unwrap_or(config.shield_margin);
        let robots = self
            .shield_robot_margin
            .or(config.shield_robot_margin)
            .unwrap_or(margin);
        crate::shield::Clearance {
            obstacles: margin as f32,
            robots: robots as f32,
        }
    }
}

/// A pull of the policy loss towards another policy's choices, named by the config and by
/// each `[[mix]]` entry ([`TrainConfig::pull_of`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pull {
    Teacher,
    Demonstrator,
}

/// How an episode's `[[mix]]` entry is chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MixDraw {
    /// At random, with probability ∝ `weight` (from the episode's seed).
    #[default]
    Random,
    /// In turn: episode e takes slot e mod Σweight of the entries laid out weight by weight,
    /// so every Σweight consecutive episodes hold each entry exactly `weight` times;
    /// `episodes_per_batch` must be a multiple of Σweight, so every batch is the whole mixture
    /// (no update is driven by one kind of episode alone).
    Stratified,
}

fn one() -> u32 {
    1
}

/// The run-time shield's margin, as the config's default.
const SHIELD_MARGIN: f64 = crate::shield::SHIELD_MARGIN as f64;

fn is_shield_margin(v: &f64) -> bool {
    *v == SHIELD_MARGIN
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Seeds the initial weights, every episode's world and policy streams, and the
    /// minibatch order: the whole run is a function of the config.
    pub seed: u64,
    /// `ppo` (default), `mappo`, `ippo` or `qmix` ([`Algorithm`]).
    pub algorithm: Algorithm,
    /// Built-in scenario name or path to a scenario TOML.
    pub scenario: String,
    /// Override the scenario's robots per flock (None: the scenario's, 30 for `train`).
    pub robots: Option<usize>,
    /// Override the number of random obstacles (None: the scenario's draw, ≤ 50).
    pub obstacles: Option<usize>,
    /// Override the steps per episode (None: the scenario's, 500 for `train`).
    pub steps: Option<u64>,
    /// Training stops after this many episodes in all (the paper: 50 000).
    pub episodes: u64,
    /// n_b
    pub episodes_per_batch: usize,
    /// n_m
    pub minibatch: usize,
    /// n_p
    pub epochs: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// β
    pub lr: f64,
    pub clip: f64,
    /// c_e
    pub entropy_coef: f64,
    pub value_coef: f64,
    pub max_grad_norm: f64,
    pub adam: AdamConfig,
    pub value_norm_beta: f64,
    /// `local` (r_i, DTDE, the paper's) or `global` (exp(-H) for all, the ablation).
    pub reward: RewardMode,
    /// Subtracted from a robot's reward at each step it touches a robot, and at an obstacle
    /// contact onset unless `obstacle_penalty` says otherwise (0: the paper's reward).
    pub collision_penalty: f64,
    /// Subtracted at an obstacle contact onset instead of `collision_penalty` (None: that).
    /// An obstacle contact stops the robot for the contact stop time, and the robots behind
    /// it can run into it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub obstacle_penalty: Option<f64>,
    /// The actor whose distribution the policy is pulled towards (a `.safetensors` actor file
    /// or a shipped policy's name, [`crate::learned_actor`]); None: no teacher.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub teacher: Option<String>,
    /// β of β · KL(π_teacher ‖ π) in the policy loss, per active sample (a `[[mix]]` entry's
    /// `teacher_coef` overrides it; 0: no pull).
    #[serde(skip_serializing_if = "is_zero")]
    pub teacher_coef: f64,
    /// A policy by name ([`crate::POLICY_NAMES`] or an actor file) whose action in each robot's
    /// place the policy is taught to take; None: no demonstrator.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub demonstrator: Option<String>,
    /// β_d of β_d · (−log π(a_demo|o)) in the policy loss, per active sample (a `[[mix]]`
    /// entry's `demonstrator_coef` overrides it; 0: none).
    #[serde(skip_serializing_if = "is_zero")]
    pub demonstrator_coef: f64,
    /// σ (m/s²) of the demonstrator's target: the actions weighted by
    /// exp(−|a_k − a_demo|² / 2σ²), so that directions and magnitudes commanding nearly the
    /// demonstrator's acceleration share its mass (0: one-hot on the nearest action).
    #[serde(skip_serializing_if = "is_zero")]
    pub demonstrator_sigma: f64,
    /// β_s of β_s · (−log Σ_{k safe} π(k|o)) in the policy loss, on the active samples where
    /// the shield finds some action unsafe (a `[[mix]]` entry's `shield_coef` overrides it;
    /// 0: the shield is not asked).
    #[serde(skip_serializing_if = "is_zero")]
    pub shield_coef: f64,
    /// The clearance (m) beyond contact the shield's labels ask for (default the run-time
    /// shield's [`crate::shield::SHIELD_MARGIN`]); wider, they come earlier and more often.
    #[serde(skip_serializing_if = "is_shield_margin")]
    pub shield_margin: f64,
    /// The clearance (m) the labels keep to the robots, when it differs from `shield_margin`
    /// (None: the same), so the berth to the obstacles and to the robots can be set apart.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_robot_margin: Option<f64>,
    /// Obstacle margin (m) of the trained policy's features ([`FeatureScales::lidar_margin`]:
    /// every LiDAR hit read this much closer), written into its weights (0: none). A run may
    /// resume with another margin; a teacher reads the trainee's features, margin included.
    ///
    /// [`FeatureScales::lidar_margin`]: crate::nn::FeatureScales::lidar_margin
    #[serde(skip_serializing_if = "is_zero")]
    pub lidar_margin: f64,
    /// Episode mixture; empty: every episode is `scenario` with `robots`/`obstacles`.
    pub mix: Vec<MixEntry>,
    /// How an episode's mixture entry is chosen.
    pub mix_draw: MixDraw,
    pub actor: ActorConfig,
    /// The PPO family's critic (`mappo`: with `state_embed`).
    pub critic: CriticConfig,
    #[serde(skip_serializing_if = "IppoConfig::is_default")]
    pub ippo: IppoConfig,
    #[serde(skip_serializing_if = "QmixConfig::is_default")]
    pub qmix: QmixConfig,
    pub grad_shards: usize,
    /// Write a checkpoint every this many batches (and after the last).
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk (older ones are deleted).
    pub keep_checkpoints: usize,
    /// Worker threads (0: rayon's default pool). Results do not depend on it.
    pub threads: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            algorithm: Algorithm::Ppo,
            scenario: "train".into(),
            robots: None,
            obstacles: None,
            steps: None,
            episodes: 50_000,
            episodes_per_batch: 5,
            minibatch: 256,
            epochs: 1,
            gamma: 0.99,
            gae_lambda: 0.95,
            lr: 5e-4,
            clip: 0.2,
            entropy_coef: 0.001,
            value_coef: 0.5,
            max_grad_norm: 0.5,
            adam: AdamConfig::default(),
            value_norm_beta: 0.95,
            reward: RewardMode::Local,
            collision_penalty: 0.0,
            obstacle_penalty: None,
            teacher: None,
            teacher_coef: 0.0,
            demonstrator: None,
            demonstrator_coef: 0.0,
            demonstrator_sigma: 0.0,
            shield_coef: 0.0,
            shield_margin: SHIELD_MARGIN,
            shield_robot_margin: None,
            lidar_margin: 0.0,
            mix: Vec::new(),
            mix_draw: MixDraw::Random,
            actor: ActorConfig::default(),
            critic: CriticConfig::default(),
            ippo: IppoConfig::default(),
            qmix: QmixConfig::default(),
            grad_shards: 2,
            checkpoint_every: 20,
            keep_checkpoints: 3,
            threads: 0,
        }
    }
}

fn in_range(name: &str, v: f64, lo: f64, hi: f64, hi_open: bool) -> Result<(), crate::Error> {
    let ok = v.is_finite() && v >= lo && if hi_open { v < hi } else { v <= hi };
    if ok {
        Ok(())
    } else {
        let close = if hi_open { ")" } else { "]" };
        Err(crate::error::invalid!(
            "{name} must be in [{lo}, {hi}{close}, got {v}"
        ))
    }
}

fn at_least(name: &str, v: u64, lo: u64) -> Result<(), crate::Error> {
    if v >= lo {
        Ok(())
    } else {
        Err(crate::error::invalid!("{name} must be ≥ {lo}, got {v}"))
    }
}

impl TrainConfig {
    /// Check every field; the message names it.
    pub fn validate(&self) -> Result<(), crate::Error> {
        at_least("episodes", self.episodes, 1)?;
        at_least("episodes_per_batch", self.episodes_per_batch as u64, 1)?;
        at_least("minibatch", self.minibatch as u64, 1)?;
        at_least("epochs", self.epochs as u64, 1)?;
        at_least("checkpoint_every", self.checkpoint_every, 1)?;
        at_least("keep_checkpoints", self.keep_checkpoints as u64, 1)?;
        if !(1..=64).contains(&self.grad_shards) {
            return Err(crate::error::invalid!(
                "grad_shards must be in 1..=64, got {}",
                self.grad_shards
            ));
        }
        if self.threads > 1024 {
            return Err(crate::error::invalid!(
                "threads must be ≤ 1024, got {}",
                self.threads
            ));
        }
        in_range("gamma", self.gamma, 0.0, 1.0, true)?;
        in_range("gae_lambda", self.gae_lambda, 0.0, 1.0, false)?;
        in_range("lr", self.lr, 1e-12, 1.0, false)?;
        in_range("clip", self.clip, 1e-6, 10.0, false)?;
        in_range("entropy_coef", self.entropy_coef, 0.0, 100.0, false)?;
        in_range("value_coef", self.value_coef, 0.0, 100.0, false)?;
        in_range("max_grad_norm", self.max_grad_norm, 1e-9, 1e9, false)?;
        in_range("adam.beta1", self.adam.beta1, 0.0, 1.0, true)?;
        in_range("adam.beta2", self.adam.beta2, 0.0, 1.0, true)?;
        in_range("adam.eps", self.adam.eps, 1e-20, 1.0, false)?;
        in_range("value_norm_beta", self.value_norm_beta, 0.0, 1.0, true)?;
        in_range(
            "collision_penalty",
            self.collision_penalty,
            0.0,
            100.0,
            false,
        )?;
        if let Some(c) = self.obstacle_penalty {
            in_range("obstacle_penalty", c, 0.0, 100.0, false)?;
        }
        for (k, m) in self.mix.iter().enumerate() {
            if m.weight == 0 {
                return Err(crate::error::invalid!("mix[{k}].weight must be ≥ 1, got 0"));
            }
            for (field, r) in [("robots", m.robots), ("obstacles", m.obstacles)] {
                if let Some([lo, hi]) = r {
                    if lo > hi {
                        return Err(crate::error::invalid!(
                            "mix[{k}].{field}: [{lo}, {hi}] is empty"
                        ));
                    }
                }
            }
            if m.robots.is_some_and(|[lo, _]| lo == 0) {
                return Err(crate::error::invalid!("mix[{k}].robots must start at ≥ 1"));
            }
            for (field, c) in [
                ("collision_penalty", m.collision_penalty),
                ("obstacle_penalty", m.obstacle_penalty),
                ("teacher_coef", m.teacher_coef),
                ("demonstrator_coef", m.demonstrator_coef),
                ("shield_coef", m.shield_coef),
            ] {
                if let Some(c) = c {
                    in_range(&format!("mix[{k}].{field}"), c, 0.0, 100.0, false)?;
                }
            }
            for (field, margin) in [
                ("shield_margin", m.shield_margin),
                ("shield_robot_margin", m.shield_robot_margin),
            ] {
                if let Some(margin) = margin {
                    in_range(&format!("mix[{k}].{field}"), margin, 0.0, 1.0, false)?;
                }
            }
        }
        let total: u64 = self.mix.iter().map(|m| m.weight as u64).sum();
        if self.mix_draw == MixDraw::Stratified
            && total > 0
            && !(self.episodes_per_batch as u64).is_multiple_of(total)
        {
            return Err(crate::error::invalid!(
                "mix_draw = \"stratified\" needs episodes_per_batch a multiple of the [[mix]] \
                 weights' sum {total}, got {}: otherwise the batches take turns at parts of the \
                 mixture",
                self.episodes_per_batch
            ));
        }
        self.validate_teacher()?;
        self.actor.validate()?;
        self.critic.validate()?;
        self.validate_algorithm()
    }

    /// A pull needs its teacher (or demonstrator), a teacher needs a pull, and QMIX has no
    /// policy loss.
    fn validate_teacher(&self) -> Result<(), crate::Error> {
        in_range(
            "demonstrator_sigma",
            self.demonstrator_sigma,
            0.0,
            10.0,
            false,
        )?;
        in_range("shield_coef", self.shield_coef, 0.0, 100.0, false)?;
        in_range("shield_margin", self.shield_margin, 0.0, 1.0, false)?;
        if let Some(margin) = self.shield_robot_margin {
            in_range("shield_robot_margin", margin, 0.0, 1.0, false)?;
        }
        in_range("lidar_margin", self.lidar_margin, 0.0, 1.0, false)?;
        if self.algorithm == Algorithm::Qmix && self.uses_shield() {
            return Err(
                "shield_coef is for the PPO family's policy loss, not algorithm = \"qmix\"".into(),
            );
        }
        self.validate_demonstrators()?;
        in_range("teacher_coef", self.teacher_coef, 0.0, 100.0, false)?;
        self.check_named(Pull::Teacher)?;
        if !self.teachers().is_empty() && self.algorithm == Algorithm::Qmix {
            return Err(
                "teacher is for the PPO family's policy loss, not algorithm = \"qmix\"".into(),
            );
        }
        Ok(())
    }

    /// The teacher an entry's episodes are pulled towards and its β: the entry's own name and
    /// coefficient, else the config's (the name may be None, or β 0: not pulled).
    pub fn teacher_of<'a>(&'a self, m: &'a MixEntry) -> (Option<&'a str>, f64) {
        let (who, coef, _) = self.pull_of(Pull::Teacher, Some(m));
        (who, coef)
    }

    /// The teachers the run pulls towards, each once, in the order the episode kinds name them.
    pub fn teachers(&self) -> Vec<&str> {
        self.named(Pull::Teacher)
    }

    /// Every episode kind that asks a demonstrator names one (its own or the config's), every
    /// demonstrator named is asked by some episode kind, and QMIX asks none.
    fn validate_demonstrators(&self) -> Result<(), crate::Error> {
        in_range(
            "demonstrator_coef",
            self.demonstrator_coef,
            0.0,
            100.0,
            false,
        )?;
        self.check_named(Pull::Demonstrator)?;
        let used = self.uses_demonstrator();
        if self.demonstrator_sigma > 0.0 && !used {
            return Err("demonstrator_sigma is for a `demonstrator`'s target".into());
        }
        if used && self.algorithm == Algorithm::Qmix {
            return Err(
                "demonstrator is for the PPO family's policy loss, not algorithm = \"qmix\"".into(),
            );
        }
        Ok(())
    }

    /// The demonstrator an entry's episodes ask and its β_d: the entry's own name and
    /// coefficient, else the config's (the name may be None, or the coefficient 0: not asked).
    pub fn demonstrator_of<'a>(&'a self, m: &'a MixEntry) -> (Option<&'a str>, f64) {
        let (who, coef, _) = self.pull_of(Pull::Demonstrator, Some(m));
        (who, coef)
    }

    /// The demonstrators some episode kind asks (β_d > 0), each once, in the config's order.
    pub fn demonstrators(&self) -> Vec<&str> {
        self.named(Pull::Demonstrator)
    }

    /// Who pulls an episode kind's samples (`m`'s, None for a config without entries), with
    /// what coefficient, and whether the name is the entry's own.
    fn pull_of<'a>(&'a self, p: Pull, m: Option<&'a MixEntry>) -> (Option<&'a str>, f64, bool) {
        let (global, global_coef) = match p {
            Pull::Teacher => (self.teacher.as_deref(), self.teacher_coef),
            Pull::Demonstrator => (self.demonstrator.as_deref(), self.demonstrator_coef),
        };
        let Some(m) = m else {
            return (global, global_coef, false);
        };
        let (own, coef) = match p {
            Pull::Teacher => (m.teacher.as_deref(), m.teacher_coef),
            Pull::Demonstrator => (m.demonstrator.as_deref(), m.demonstrator_coef),
        };
        (own.or(global), coef.unwrap_or(global_coef), own.is_some())
    }

    /// Per episode kind (a [[mix]] entry's index, None for a config without entries):
    /// [`Self::pull_of`].
    fn kinds(&self, p: Pull) -> Vec<(Option<usize>, Option<&str>, f64, bool)> {
        if self.mix.is_empty() {
            let (who, coef, own) = self.pull_of(p, None);
            return vec![(None, who, coef, own)];
        }
        self.mix
            .iter()
            .enumerate()
            .map(|(k, m)| {
                let (who, coef, own) = self.pull_of(p, Some(m));
                (Some(k), who, coef, own)
            })
            .collect()
    }

    /// The names some episode kind is pulled by (coefficient > 0), each once, in the order
    /// the kinds name them.
    fn named(&self, p: Pull) -> Vec<&str> {
        let mut names: Vec<&str> = Vec::new();
        for (_, who, coef, _) in self.kinds(p) {
            if let Some(n) = who.filter(|_| coef > 0.0) {
                if !names.contains(&n) {
                    names.push(n);
                }
            }
        }
        names
    }

    /// Every episode kind pulled (coefficient > 0) names who pulls it (its own or the
    /// config's), and every name given pulls some episode kind.
    fn check_named(&self, p: Pull) -> Result<(), crate::Error> {
        let (name, what) = match p {
            Pull::Teacher => (
                "teacher",
                "an actor weights file or a shipped policy's name",
            ),
            Pull::Demonstrator => ("demonstrator", "a policy's name"),
        };
        let mut global_used = false;
        for (k, who, coef, own) in self.kinds(p) {
            let at = k.map(|k| format!("mix[{k}].")).unwrap_or_default();
            match (who, coef > 0.0) {
                (None, true) => {
                    return Err(crate::error::invalid!(
                        "{at}{name}_coef > 0 needs `{name}` ({what})"
                    ))
                }
                (Some(n), false) if own => {
                    return Err(crate::error::invalid!(
                        "{at}{name} = \"{n}\" is unused: set {at}{name}_coef > 0"
                    ))
                }
                (Some(_), true) => global_used |= !own,
                _ => {}
            }
        }
        if let (Some(n), false) = (self.pull_of(p, None).0, global_used) {
            return Err(crate::error::invalid!(
                "{name} = \"{n}\" is unused: set {name}_coef (or a [[mix]] entry's without its \
                 own {name}) > 0"
            ));
        }
        Ok(())
    }

    /// Whether any episode asks a demonstrator.
    pub fn uses_demonstrator(&self) -> bool {
        !self.demonstrators().is_empty()
    }

    /// The algorithm's own fields, and what it needs of the others.
    fn validate_algorithm(&self) -> Result<(), crate::Error> {
        let name = self.algorithm.name();
        if self.algorithm != Algorithm::Ppo && self.reward != RewardMode::Global {
            return Err(crate::error::invalid!(
                "algorithm = \"{name}\" learns from the team reward: set reward = \"global\" \
                 (the credit-assigned local reward is `ppo`'s)"
            ));
        }
        let central = self.algorithm == Algorithm::Mappo;
        match (central, self.critic.state_embed) {
            (true, None) => {
                return Err(
                    "algorithm = \"mappo\" needs critic.state_embed (the global-state encoder's \
                     width)"
                        .into(),
                )
            }
            (false, Some(_)) => {
                return Err(crate::error::invalid!(
                    "critic.state_embed is the centralized critic of algorithm = \"mappo\", \
                     not of \"{name}\""
                ))
            }
            _ => {}
        }
        if self.algorithm == Algorithm::Ippo
            && !(2..=crate::nn::io::MAX_COPIES).contains(&self.ippo.critics)
        {
            return Err(crate::error::invalid!(
                "ippo.critics must be in 2..={} (1 is algorithm = \"ppo\" with the global \
                 reward), got {}",
                crate::nn::io::MAX_COPIES,
                self.ippo.critics
            ));
        }
        if self.algorithm != Algorithm::Ippo && !self.ippo.is_default() {
            return Err(crate::error::invalid!(
                "[ippo] is for algorithm = \"ippo\", not \"{name}\""
            ));
        }
        if self.algorithm == Algorithm::Qmix {
            self.qmix.validate()?;
        } else if !self.qmix.is_default() {
            return Err(crate::error::invalid!(
                "[qmix] is for algorithm = \"qmix\", not \"{name}\""
            ));
        }
        Ok(())
    }

    /// Whether any episode asks the shield for labels (`shield_coef` > 0 here or in an entry).
    pub fn uses_shield(&self) -> bool {
        self.pulled(self.shield_coef, |m| m.shield_coef)
    }

    /// Whether a pull's coefficient is > 0 here (`global`) or in some [[mix]] entry (`entry`).
    fn pulled(&self, global: f64, entry: fn(&MixEntry) -> Option<f64>) -> bool {
        global > 0.0 || self.mix.iter().any(|m| entry(m).is_some_and(|c| c > 0.0))
    }

    /// Independent critics the PPO family trains (1: shared).
    pub fn critic_copies(&self) -> usize {
        match self.algorithm {
            Algorithm::Ippo => self.ippo.critics,
            _ => 1,
        }
    }

    /// Parse TOML text; `source_name` is what errors call it. Unknown fields are errors.
    pub fn from_toml(source_name: &str, text: &str) -> Result<Self, crate::Error> {
        let c: TrainConfig = toml::from_str(text).map_err(|e| {
            format!(
                "train config `{source_name}`: {}",
                e.to_string().trim().replace('\n', " ")
            )
        })?;
        c.validate()
            .map_err(|e| e.context(format!("train config `{source_name}`")))?;
        Ok(c)
    }

    /// Read and parse a TOML file.
    pub fn load(path: &Path) -> Result<Self, crate::Error> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            crate::Error::io(format!("train config `{}`: cannot read", path.display()), e)
        })?;
        Self::from_toml(&path.display().to_string(), &text)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a TrainConfig always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Variant;
    use crate::OneLine;

    #[test]
    fn defaults_are_the_papers_where_it_gives_them() {
        let c = TrainConfig::default();
        assert_eq!(
            (
                c.gamma,
                c.lr,
                c.entropy_coef,
                c.episodes_per_batch,
                c.minibatch
            ),
            (0.99, 5e-4, 0.001, 5, 256)
        );
        assert_eq!(c.scenario, "train");
        c.validate().unwrap();
    }

    #[test]
    fn toml_round_trip_and_errors_name_the_field() {
        let text = r#"
            seed = 7
            episodes = 100
            reward = "global"
            [actor]
            variant = "ppo"
            hidden = [64]
        "#;
        let c = TrainConfig::from_toml("t.toml", text).unwrap();
        assert_eq!(c.seed, 7);
        assert_eq!(c.reward, RewardMode::Global);
        assert_eq!(c.actor.variant, Variant::Ppo);
        assert_eq!(c.actor.hidden, vec![64]);
        assert_eq!(TrainConfig::from_toml("again", &c.to_toml()).unwrap(), c);
        let e = TrainConfig::from_toml("t.toml", "gamma = 1.5")
            .unwrap_err()
            .one_line();
        assert!(e.contains("t.toml") && e.contains("gamma"), "{e}");
        let e = TrainConfig::from_toml("t.toml", "epochz = 3")
            .unwrap_err()
            .one_line();
        assert!(e.contains("epochz"), "{e}");
        let e = TrainConfig::from_toml("t.toml", "[actor]\nnbr_embed = 0")
            .unwrap_err()
            .one_line();
        assert!(e.contains("actor.nbr_embed"), "{e}");
        let e = TrainConfig::load(Path::new("/nonexistent/x.toml"))
            .unwrap_err()
            .one_line();
        assert!(e.contains("cannot read"), "{e}");
    }

    #[test]
    fn each_algorithm_checks_what_it_needs() {
        let ok = |t: &str| TrainConfig::from_toml("a.toml", t).unwrap();
        let err = |t: &str| TrainConfig::from_toml("a.toml", t).unwrap_err();
        assert_eq!(ok("").algorithm, Algorithm::Ppo);
        let m = ok("algorithm = \"mappo\"\nreward = \"global\"\n[critic]\nstate_embed = 16");
        assert_eq!(
            (m.algorithm, m.critic.state_embed),
            (Algorithm::Mappo, Some(16))
        );
        assert_eq!(TrainConfig::from_toml("again", &m.to_toml()).unwrap(), m);
        let i = ok("algorithm = \"ippo\"\nreward = \"global\"");
        assert_eq!(i.critic_copies(), 50);
        let q = ok("algorithm = \"qmix\"\nreward = \"global\"\n[qmix]\nbuffer_episodes = 7");
        assert_eq!(q.qmix.buffer_episodes, 7);
        assert_eq!(TrainConfig::from_toml("again", &q.to_toml()).unwrap(), q);
        // A default run's config.toml names no [ippo] or [qmix] table.
        assert!(!ok("").to_toml().contains("qmix") && !ok("").to_toml().contains("ippo"));
        for (text, want) in [
            (
                "algorithm = \"mappo\"\n[critic]\nstate_embed = 16",
                "reward = \"global\"",
            ),
            (
                "algorithm = \"mappo\"\nreward = \"global\"",
                "critic.state_embed",
            ),
            ("[critic]\nstate_embed = 16", "critic.state_embed"),
            (
                "algorithm = \"ippo\"\nreward = \"global\"\n[ippo]\ncritics = 1",
                "ippo.critics",
            ),
            ("[ippo]\ncritics = 5", "[ippo]"),
            ("[qmix]\nbuffer_episodes = 5", "[qmix]"),
            (
                "algorithm = \"qmix\"\nreward = \"global\"\n[qmix]\nminibatch_steps = 0",
                "qmix.minibatch_steps",
            ),
            ("algorithm = \"sac\"", "algorithm"),
        ] {
            let e = err(text).one_line();
            assert!(e.contains(want), "{text}: {e}");
        }
    }
}
