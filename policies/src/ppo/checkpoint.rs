//! Checkpoints: everything needed to continue a run bit-identically.
//!
//! A checkpoint is a directory:
//! - `actor.safetensors`, `critic.safetensors`: weights files as [`crate::nn::io`] writes them
//!   (the actor file is a usable policy on its own);
//! - `optim.safetensors`: the Adam moments, tensors `actor.m`, `actor.v`, `critic.m`,
//!   `critic.v` (flat, in parameter-layout order), stored binary so they round-trip exactly;
//! - `state.json`: counters, Adam step counts, the return normaliser, elapsed wall time;
//! - `curve.csv`, `updates.csv` (and `teacher.csv`, `demonstrator.csv` of a run with them): the learning
//!   curve up to this point (a resumed run starts its CSVs from these);
//! - `config.toml`: the config the run was trained with (a resume without `--config`
//!   continues with it).
//!
//! QMIX writes `mixer.safetensors` instead of `critic.safetensors` (its moments are the
//! `critic.*` tensors), and its own state besides: `target_actor.safetensors`,
//! `target_mixer.safetensors` (the target networks), `replay.bin` (the replay buffer,
//! [`crate::qmix::Replay`]) and the gradient-step count in `state.json`.
//!
//! It is written to `NAME.tmp` and renamed, so a checkpoint directory is always complete.

use super::config::Algorithm;
use super::critic::Critic;
use super::update::ValueNorm;
use super::{DEMONSTRATOR_CSV, SHIELD_CSV, TEACHER_CSV};
use crate::nn::io::{load_params, read_tensors, save_params, write_tensors, FileLayout, Meta};
use crate::nn::param::ParamLayout;
use crate::nn::{load_actor, save_actor};
use crate::nn::{ActorNet, Adam, AdamConfig, FeatureScales};
use crate::qmix::{QmixState, Replay};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Version of `state.json`.
const STATE_VERSION: u32 = 1;

/// The contents of `state.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Counters {
    pub version: u32,
    pub seed: u64,
    pub batches: u64,
    pub episodes: u64,
    pub world_steps: u64,
    pub wall_secs: f64,
    pub actor_adam_t: u64,
    pub critic_adam_t: u64,
    pub value_norm: ValueNorm,
    /// The algorithm (absent in checkpoints written before there were several: `ppo`).
    #[serde(default = "ppo")]
    pub algorithm: Algorithm,
    /// QMIX's gradient steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_steps: Option<u64>,
}

fn ppo() -> Algorithm {
    Algorithm::Ppo
}

/// The mutable state of a training run.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainState {
    pub actor_params: Vec<f32>,
    pub critic_params: Vec<f32>,
    pub actor_adam: Adam,
    pub critic_adam: Adam,
    pub value_norm: ValueNorm,
    pub seed: u64,
    pub batches: u64,
    pub episodes: u64,
    pub world_steps: u64,
    pub wall_secs: f64,
    pub algorithm: Algorithm,
    /// QMIX's target networks, gradient steps and replay buffer.
    pub qmix: Option<QmixState>,
}

/// Metadata naming the training progress, added to the weights files.
pub fn progress_meta(s: &TrainState) -> Meta {
    let mut m = Meta::new();
    m.insert("algorithm".into(), s.algorithm.name().into());
    m.insert("trained_batches".into(), s.batches.to_string());
    m.insert("trained_episodes".into(), s.episodes.to_string());
    m.insert("trained_world_steps".into(), s.world_steps.to_string());
    m.insert("train_seed".into(), s.seed.to_string());
    m
}

impl TrainState {
    /// Write the checkpoint into `dir` (replacing it if it exists), with the run directory
    /// `run`'s `curve.csv` and `updates.csv` as they are now and the run's `config`.
    pub fn save(
        &self,
        dir: &Path,
        actor: &ActorNet,
        critic: &Critic,
        scales: &FeatureScales,
        run: &Path,
        config: &super::TrainConfig,
    ) -> Result<(), crate::Error> {
        let name = dir
            .file_name()
            .ok_or_else(|| format!("checkpoint path `{}` has no name", dir.display()))?;
        let tmp = dir.with_file_name(format!("{}.tmp", name.to_string_lossy()));
        let err =
            |e: std::io::Error| crate::Error::io(format!("checkpoint `{}`", tmp.display()), e);
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(err)?;
        }
        std::fs::create_dir_all(&tmp).map_err(err)?;
        let meta = progress_meta(self);
        save_actor(
            &tmp.join("actor.safetensors"),
            actor,
            &self.actor_params,
            scales,
            &meta,
        )?;
        critic.save(
            &tmp.join(critic.file_name()),
            &self.critic_params,
            scales,
            &meta,
        )?;
        if let Some(q) = &self.qmix {
            save_params(
                &tmp.join("target_actor.safetensors"),
                "target-actor",
                &actor.layout,
                &q.target_actor,
                scales,
                &meta,
            )?;
            save_params(
                &tmp.join("target_mixer.safetensors"),
                "target-mixer",
                &critic.layout(),
                &q.target_mixer,
                scales,
                &meta,
            )?;
            q.replay.save(&tmp.join("replay.bin"))?;
        }
        let mut om = Meta::new();
        om.insert("format".into(), "murmur-optim-v1".into());
        write_tensors(
            &tmp.join("optim.safetensors"),
            &[
                (
                    "actor.m".into(),
                    vec![self.actor_adam.m.len()],
                    &self.actor_adam.m,
                ),
                (
                    "actor.v".into(),
                    vec![self.actor_adam.v.len()],
                    &self.actor_adam.v,
                ),
                (
                    "critic.m".into(),
                    vec![self.critic_adam.m.len()],
                    &self.critic_adam.m,
                ),
                (
                    "critic.v".into(),
                    vec![self.critic_adam.v.len()],
                    &self.critic_adam.v,
                ),
            ],
            &om,
        )?;
        let counters = Counters {
            version: STATE_VERSION,
            seed: self.seed,
            batches: self.batches,
            episodes: self.episodes,
            world_steps: self.world_steps,
            wall_secs: self.wall_secs,
            actor_adam_t: self.actor_adam.t,
            critic_adam_t: self.critic_adam.t,
            value_norm: self.value_norm,
            algorithm: self.algorithm,
            grad_steps: self.qmix.as_ref().map(|q| q.grad_steps),
        };
        let json = serde_json::to_string_pretty(&counters).expect("counters serialise");
        std::fs::write(tmp.join("state.json"), json).map_err(err)?;
        std::fs::write(tmp.join("config.toml"), config.to_toml()).map_err(err)?;
        for csv in ["curve.csv", "updates.csv"] {
            std::fs::copy(run.join(csv), tmp.join(csv)).map_err(err)?;
        }
        for csv in [TEACHER_CSV, DEMONSTRATOR_CSV, SHIELD_CSV] {
            if run.join(csv).exists() {
                std::fs::copy(run.join(csv), tmp.join(csv)).map_err(err)?;
            }
        }
        if dir.exists() {
            std::fs::remove_dir_all(dir).map_err(err)?;
        }
        std::fs::rename(&tmp, dir).map_err(err)
    }

    /// Read a checkpoint of `algorithm` for networks `actor` / `critic` (their shapes must
    /// match the checkpoint's) and feature scales `scales`.
    pub fn load(
        dir: &Path,
        algorithm: Algorithm,
        actor: &ActorNet,
        critic: &Critic,
        scales: &FeatureScales,
        adam: AdamConfig,
    ) -> Result<Self, crate::Error> {
        let err = |m: String| crate::Error::Invalid(format!("checkpoint `{}`: {m}", dir.display()));
        let state_path = dir.join("state.json");
        let text = std::fs::read_to_string(&state_path).map_err(|e| {
            crate::Error::io(
                format!("checkpoint `{}`: cannot read state.json", dir.display()),
                e,
            )
        })?;
        let c: Counters = serde_json::from_str(&text)
            .map_err(|e| err(format!("state.json is malformed: {e}")))?;
        if c.version != STATE_VERSION {
            return Err(err(format!(
                "state.json version {} (this build reads {STATE_VERSION})",
                c.version
            )));
        }
        if c.algorithm != algorithm {
            return Err(err(format!(
                "it was trained with algorithm = \"{}\" but the config says \"{}\"",
                c.algorithm.name(),
                algorithm.name()
            )));
        }
        let a = load_actor(&dir.join("actor.safetensors"))?;
        if a.net.cfg != actor.cfg {
            return Err(err(format!(
                "actor shape {:?} differs from the config's {:?}",
                a.net.cfg, actor.cfg
            )));
        }
        let (critic_params, critic_layout) = critic
            .load(&dir.join(critic.file_name()), scales)
            .map_err(|e| e.context(format!("checkpoint `{}`", dir.display())))?;
        if a.scales.of_world() != scales.of_world() {
            return Err(err(format!(
                "feature scales {:?} differ from this scenario's {:?}",
                a.scales, scales
            )));
        }
        let o = read_tensors(&dir.join("optim.safetensors"))?;
        // Moments as the checkpoint's layout stores them, brought to this build's (a
        // `murmur-v1` checkpoint gains zero moments for the other-flock slots).
        let moment =
            |name: &str, net: &ParamLayout, layout: FileLayout| -> Result<Vec<f32>, crate::Error> {
                match o.tensors.get(name) {
                    Some((_, d)) => layout
                        .upgrade(net, d)
                        .map_err(|e| err(format!("optim.safetensors: `{name}` has {e}"))),
                    None => Err(err(format!("optim.safetensors: `{name}` is missing"))),
                }
            };
        let (la, lc) = (&actor.layout, &critic.layout());
        let actor_adam = Adam {
            cfg: adam,
            m: moment("actor.m", la, a.file_layout)?,
            v: moment("actor.v", la, a.file_layout)?,
            t: c.actor_adam_t,
        };
        let critic_adam = Adam {
            cfg: adam,
            m: moment("critic.m", lc, critic_layout)?,
            v: moment("critic.v", lc, critic_layout)?,
            t: c.critic_adam_t,
        };
        let qmix = match critic {
            Critic::Mixer(_) => Some(QmixState {
                target_actor: load_params(
                    &dir.join("target_actor.safetensors"),
                    "target-actor",
                    la,
                )?
                .0,
                target_mixer: load_params(
                    &dir.join("target_mixer.safetensors"),
                    "target-mixer",
                    lc,
                )?
                .0,
                grad_steps: c
                    .grad_steps
                    .ok_or_else(|| err("state.json has no `grad_steps`".into()))?,
                replay: Replay::load(&dir.join("replay.bin"))?,
            }),
            Critic::Value(_) => None,
        };
        Ok(Self {
            actor_params: a.params,
            critic_params,
            actor_adam,
            critic_adam,
            value_norm: c.value_norm,
            seed: c.seed,
            batches: c.batches,
            episodes: c.episodes,
            world_steps: c.world_steps,
            wall_secs: c.wall_secs,
            algorithm,
            qmix,
        })
    }
}
