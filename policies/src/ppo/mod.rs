//! The trainer: decentralised PPO (§IV-D) on the in-process simulator, and the
//! credit-assignment ablations (§V-C) beside it ([`Algorithm`]): `ppo` with the local or the
//! global reward, `mappo` (a centralized critic, [`critic`]), `ippo` (per-robot critics) and
//! `qmix` ([`crate::qmix`]). All train the same shared actor and write it in the same
//! weights format; below, what `ppo` does — the others differ where [`Algorithm`] says.
//!
//! - Parameter sharing: one actor and one critic for all robots; every robot is its own
//!   sample stream. DTDE: the critic values robot i's local observation only, and robot i
//!   learns from its credit-assigned local reward r_i (eq. local_reward,
//!   `World::energies().local_rewards` after each step), or — the ablation — from the global
//!   reward exp(-H) ([`RewardMode`]).
//! - A batch is n_b episodes (5) of the `train` scenario (30 robots, 500 steps), collected in
//!   parallel (each episode its own world, seed and thread). Then GAE ([`rollout`]), and the
//!   clipped-surrogate + entropy + value losses ([`loss`]) minimised by Adam over shuffled
//!   minibatches of 256 for n_p epochs ([`update`]).
//! - The run is a function of its [`TrainConfig`] (seeded); it writes checkpoints
//!   ([`checkpoint`]) and resumes from one bit-identically.
//!
//! Output directory `out`:
//!
//! | file | contents |
//! |------|----------|
//! | `config.toml` | the configuration of the run |
//! | `curve.csv` | one row per episode: [`CURVE_HEADER`] |
//! | `updates.csv` | one row per batch: [`UPDATES_HEADER`] |
//! | `teacher.csv` | with a `teacher`: one row per batch, [`TEACHER_HEADER`] |
//! | `demonstrator.csv` | with a `demonstrator`: one row per batch, [`DEMONSTRATOR_HEADER`] |
//! | `shield.csv` | with a `shield_coef`: one row per batch, [`SHIELD_HEADER`] |
//! | `policy.safetensors` | the actor (a [`crate::LearnedPolicy`] weights file), at every checkpoint and at the end |
//! | `critic.safetensors` | the critic (QMIX: `mixer.safetensors`, the mixing network) |
//! | `checkpoints/batch-NNNNNN/` | the last `keep_checkpoints` checkpoints, each with the `config.toml` it was trained with (what `--resume` without `--config` continues with) |
//!
//! Seeds: episode e (counted over the whole run) builds its world with
//! `mix(seed, 2e)` and seeds its robots' policy streams with `mix(seed, 2e + 1)`; batch k
//! shuffles with `mix(seed ^ SHUFFLE, k)` (QMIX: draws its transitions with
//! `mix(seed ^ REPLAY, k)`); the initial weights use `mix(seed, INIT_*)`.

pub mod checkpoint;
pub mod config;
pub mod critic;
pub mod loss;
pub mod rollout;
pub mod update;

pub use checkpoint::TrainState;
pub use config::{Algorithm, TrainConfig};
pub use critic::{Critic, ValueFn};
pub use rollout::{Behaviour, Episode, RewardMode};
pub use update::{UpdateStats, ValueNorm};

use crate::nn::{ActorNet, Adam, FeatureScales};
use crate::qmix::{self, QmixState};
use murmur_world::{Overrides, Scenario};
use rayon::prelude::*;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Columns of `curve.csv`. `mean_reward` is the mean over robots and steps of the reward the
/// robots learned from; `mean_local_reward` the mean of r_i and `global_reward` the mean of
/// exp(-H) (both whatever the reward mode, to compare ablations); `success_rate`, `order`,
/// `tracking` and `collisions` are the episode's Φ_s, Φ_o, Φ_t (m) and contact onsets;
/// `wall_s` the training wall time when the row was written.
pub const CURVE_HEADER: &str = "episode,batch,world_steps,mean_reward,mean_local_reward,\
global_reward,success_rate,order,tracking,collisions,wall_s";
/// Columns of `updates.csv` (averages over the batch's minibatches; value_mean/std are the
/// return normaliser's μ and σ after the batch).
pub const UPDATES_HEADER: &str = "batch,episodes,world_steps,mean_reward,success_rate,\
policy_loss,value_loss,entropy,approx_kl,clip_frac,grad_norm_actor,grad_norm_critic,\
value_mean,value_std,rollout_s,update_s,wall_s";

/// A run with a `teacher` also writes `teacher.csv`, one row per batch: [`TEACHER_HEADER`].
pub const TEACHER_CSV: &str = "teacher.csv";

/// `teacher_kl`: mean KL(π_teacher ‖ π) over the batch's pulled samples; `pulled_per_minibatch`:
/// their mean count per minibatch.
pub const TEACHER_HEADER: &str = "batch,teacher_kl,pulled_per_minibatch";

/// A run with a `demonstrator` also writes `demonstrator.csv`, one row per batch:
/// [`DEMONSTRATOR_HEADER`].
pub const DEMONSTRATOR_CSV: &str = "demonstrator.csv";

/// `cross_entropy`: mean cross-entropy to the demonstrator's target (one-hot: −log π(a_demo))
/// over the batch's demonstrated samples; `agreement`: the
/// share whose most probable action is the demonstrator's; `pulled_per_minibatch` as in
/// [`TEACHER_HEADER`].
pub const DEMONSTRATOR_HEADER: &str = "batch,cross_entropy,agreement,pulled_per_minibatch";

/// A run with a `shield_coef` also writes `shield.csv`, one row per batch: [`SHIELD_HEADER`].
pub const SHIELD_CSV: &str = "shield.csv";

/// `unsafe_logp`: mean −log Σ_{k safe} π_k over the batch's shield-labelled samples (those
/// where some action is unsafe: 0 when the policy puts no mass on unsafe actions);
/// `agreement`: the share whose most probable action is safe; `pulled_per_minibatch` as in
/// [`TEACHER_HEADER`].
pub const SHIELD_HEADER: &str = "batch,unsafe_logp,agreement,pulled_per_minibatch";

const SHUFFLE: u64 = 0x5348_5546_464c_4521;
const REPLAY: u64 = 0x5245_504c_4159_2121;
const INIT_ACTOR: u64 = u64::MAX;
const INIT_CRITIC: u64 = u64::MAX - 1;

/// SplitMix64 finaliser.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A well-mixed seed from a run seed and an index.
pub fn mix(seed: u64, k: u64) -> u64 {
    splitmix(seed ^ splitmix(k))
}

/// Reported after every batch.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainProgress {
    pub batch: u64,
    pub episodes: u64,
    pub episodes_total: u64,
    pub world_steps: u64,
    /// Means over the batch's episodes.
    pub mean_reward: f64,
    pub success_rate: f64,
    pub order: f64,
    pub tracking: f64,
    pub update: UpdateStats,
    pub rollout_secs: f64,
    pub update_secs: f64,
    /// Wall time of the whole run so far (resumed runs include the time before).
    pub wall_secs: f64,
    /// World steps per hour of this process so far.
    pub world_steps_per_hour: f64,
    /// The checkpoint written after this batch, if any.
    pub checkpoint: Option<PathBuf>,
}

/// What [`train`] returns.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    pub batches: u64,
    pub episodes: u64,
    pub world_steps: u64,
    pub wall_secs: f64,
    /// World steps per hour of this call.
    pub world_steps_per_hour: f64,
    /// Robot-steps (samples: robots × world steps) this call simulated, and per second.
    pub robot_steps: u64,
    pub robot_steps_per_s: f64,
    /// Seconds of this call in rollouts (simulation, the actor deciding for every robot, the
    /// critic's values and GAE) and in updates (forward, backward, Adam), summed over batches.
    pub rollout_secs: f64,
    pub update_secs: f64,
    /// `out/policy.safetensors`: the trained actor.
    pub weights: PathBuf,
    pub critic: PathBuf,
    pub curve: PathBuf,
    pub last_checkpoint: Option<PathBuf>,
    /// The last batch's means (None if the call trained nothing).
    pub last_mean_reward: Option<f64>,
    pub last_success_rate: Option<f64>,
}

/// Append-only CSV with a header.
struct Csv {
    path: PathBuf,
    w: BufWriter<File>,
}

impl Csv {
    /// Start `path` afresh with `header`, or continue from the snapshot `from`.
    fn open(path: PathBuf, header: &str, from: Option<&Path>) -> Result<Self, crate::Error> {
        let err = |e: std::io::Error| crate::Error::io(format!("`{}`", path.display()), e);
        match from {
            Some(src) => {
                if src != path {
                    std::fs::copy(src, &path)
                        .map_err(|e| crate::Error::io(format!("`{}`", src.display()), e))?;
                }
            }
            None => std::fs::write(&path, format!("{header}\n")).map_err(err)?,
        }
        let f = OpenOptions::new().append(true).open(&path).map_err(err)?;
        Ok(Self {
            w: BufWriter::new(f),
            path,
        })
    }

    fn row(&mut self, line: &str) -> Result<(), crate::Error> {
        writeln!(self.w, "{line}")
            .and_then(|_| self.w.flush())
            .map_err(|e| crate::Error::io(format!("`{}`", self.path.display()), e))
    }
}

/// Everything fixed for a run.
struct Setup {
    /// The episode mixture (one entry built from `config` when `config.mix` is empty).
    mix: Vec<(Scenario, config::MixEntry)>,
    scales: FeatureScales,
    actor: ActorNet,
    critic: Critic,
    /// The teachers ([`TrainConfig::teachers`]), loaded.
    teachers: Vec<crate::nn::LoadedActor>,
}

/// One training episode before it is collected.
struct EpisodeSpec {
    world: murmur_world::World,
    steps: usize,
    reward: rollout::RewardSpec,
    /// β of the KL to the teacher (0: not pulled).
    teacher_coef: f32,
    /// Which of the run's teachers (an index into [`TrainConfig::teachers`]; 0 when none).
    teacher: u8,
    /// β_d of the demonstrator's cross-entropy (0: no demonstrator asked).
    demo_coef: f32,
    /// The demonstrator asked (the entry's own or the config's; None when β_d is 0).
    demonstrator: Option<String>,
    /// β_s of the safety term (0: the shield is not asked).
    shield_coef: f32,
    /// The clearances the safety labels ask for ([`config::MixEntry::shield_clearance`]).
    shield_clearance: crate::shield::Clearance,
}

impl Setup {
    /// Episode `e` of a run as training draws it: [`Setup::episode`] with the run's seed for
    /// it (the rollout's own stream is `mix(config.seed, 2 * e + 1)`).
    fn episode_of_run(&self, config: &TrainConfig, e: u64) -> Result<EpisodeSpec, crate::Error> {
        self.episode(config, e, mix(config.seed, 2 * e))
    }

    /// The world of episode `e`, its step count, its reward and teacher pull: the mixture entry
    /// (drawn from `seed`, or episode `e`'s turn, as `config.mix_draw` says) and the robot and
    /// obstacle counts (drawn from `seed`); the world is built from `seed`.
    fn episode(
        &self,
        config: &TrainConfig,
        e: u64,
        seed: u64,
    ) -> Result<EpisodeSpec, crate::Error> {
        let total: u64 = self.mix.iter().map(|(_, m)| m.weight as u64).sum();
        let mut pick = match config.mix_draw {
            config::MixDraw::Random => mix(seed, 1) % total,
            config::MixDraw::Stratified => e % total,
        };
        let (base, entry) = self
            .mix
            .iter()
            .find(|(_, m)| {
                let hit = pick < m.weight as u64;
                pick = pick.wrapping_sub(m.weight as u64);
                hit
            })
            .expect("weights sum to total");
        let draw = |r: Option<[usize; 2]>, k: u64| {
            r.map(|[lo, hi]| lo + (mix(seed, k) % (hi - lo + 1) as u64) as usize)
        };
        let mut sc = base.clone();
        sc.apply(&Overrides {
            robots: draw(entry.robots, 2).or(config.robots),
            obstacles: draw(entry.obstacles, 3).or(config.obstacles),
            steps: config.steps,
        })
        .map_err(|e| {
            crate::Error::from(e).context(format!("train config: scenario `{}`", entry.scenario))
        })?;
        sc.resolve(seed).map_err(|e| {
            crate::Error::from(e).context(format!("train config: scenario `{}`", entry.scenario))
        })?;
        let world = sc.build(seed)?;
        let collision = entry.collision_penalty.unwrap_or(config.collision_penalty);
        let obstacle = entry
            .obstacle_penalty
            .or(config.obstacle_penalty)
            .unwrap_or(collision);
        let reward = rollout::RewardSpec {
            mode: config.reward,
            collision_penalty: collision as f32,
            obstacle_penalty: obstacle as f32,
        };
        let (demonstrator, demo_coef) = config.demonstrator_of(entry);
        let (teacher, teacher_coef) = config.teacher_of(entry);
        let teacher = teacher
            .filter(|_| teacher_coef > 0.0)
            .and_then(|t| config.teachers().iter().position(|&n| n == t))
            .unwrap_or(0) as u8;
        Ok(EpisodeSpec {
            world,
            steps: sc.steps as usize,
            reward,
            teacher_coef: teacher_coef as f32,
            teacher,
            demo_coef: demo_coef as f32,
            demonstrator: demonstrator.filter(|_| demo_coef > 0.0).map(str::to_owned),
            shield_coef: entry.shield_coef.unwrap_or(config.shield_coef) as f32,
            shield_clearance: entry.shield_clearance(config),
        })
    }
}

fn setup(config: &TrainConfig) -> Result<Setup, crate::Error> {
    config.validate()?;
    let entries = if config.mix.is_empty() {
        vec![config::MixEntry::of(config.scenario.clone())]
    } else {
        config.mix.clone()
    };
    let mut mixed = Vec::with_capacity(entries.len());
    for entry in entries {
        let mut sc = Scenario::load(&entry.scenario)?;
        if let Some(patch) = &entry.params {
            sc.params = sc.params.overlay(patch).map_err(|e| {
                crate::error::invalid!("train config: [[mix]] entry `{}`: {e}", entry.scenario)
            })?;
        }
        // Validate the overrides once, with the range ends.
        for (r, o) in [
            (entry.robots.map(|r| r[0]), entry.obstacles.map(|o| o[0])),
            (entry.robots.map(|r| r[1]), entry.obstacles.map(|o| o[1])),
        ] {
            sc.clone()
                .apply(&Overrides {
                    robots: r.or(config.robots),
                    obstacles: o.or(config.obstacles),
                    steps: config.steps,
                })
                .map_err(|e| {
                    crate::Error::from(e)
                        .context(format!("train config: scenario `{}`", entry.scenario))
                })?;
        }
        mixed.push((sc, entry));
    }
    let scenario = &mixed[0].0;
    let scales = FeatureScales {
        lidar_margin: config.lidar_margin as f32,
        ..FeatureScales::from_params(&scenario.params)
    };
    scales.validate().map_err(|e| e.context("train config"))?;
    if let Some((sc, e)) = mixed
        .iter()
        .find(|(sc, _)| FeatureScales::from_params(&sc.params) != scales.of_world())
    {
        return Err(crate::error::invalid!(
            "train config: scenario `{}` has other world parameters than `{}` ({} vs {}); \
             one policy needs one observation scaling",
            e.scenario,
            mixed[0].1.scenario,
            sc.name,
            scenario.name
        ));
    }
    let actor = ActorNet::new(&config.actor)?;
    let critic = Critic::new(config)?;
    let names = config.teachers();
    if names.len() > u8::MAX as usize {
        return Err(crate::error::invalid!(
            "train config: {} teachers (at most {})",
            names.len(),
            u8::MAX
        ));
    }
    let mut teachers = Vec::with_capacity(names.len());
    for name in names {
        let t = crate::learned_actor(name)
            .map_err(|e| e.context(format!("train config: teacher `{name}`")))?;
        if t.scales.of_world() != scales.of_world() {
            return Err(crate::error::invalid!(
                "train config: teacher `{name}` scales its observations for other world \
                 parameters than scenario `{}`",
                mixed[0].1.scenario
            ));
        }
        if t.net.uses_keys() && !actor.uses_keys() {
            return Err(crate::error::invalid!(
                "train config: teacher `{name}` reads its neighbours' distributions \
                 (action attention) but actor.variant = \"{}\" does not",
                config.actor.variant.name()
            ));
        }
        teachers.push(t);
    }
    for name in config.demonstrators() {
        crate::make(name, &scenario.params)
            .map_err(|e| e.context(format!("train config: demonstrator `{name}`")))?;
    }
    Ok(Setup {
        mix: mixed,
        scales,
        actor,
        critic,
        teachers,
    })
}

/// The initial state of a run.
pub fn initial_state(config: &TrainConfig, actor: &ActorNet, critic: &Critic) -> TrainState {
    let actor_params = actor.init(mix(config.seed, INIT_ACTOR));
    let critic_params = critic.init(mix(config.seed, INIT_CRITIC));
    let qmix = matches!(critic, Critic::Mixer(_))
        .then(|| QmixState::new(&actor_params, &critic_params, config.qmix.buffer_episodes));
    TrainState {
        actor_params,
        critic_params,
        actor_adam: Adam::new(actor.n_params(), config.adam),
        critic_adam: Adam::new(critic.n_params(), config.adam),
        value_norm: ValueNorm::new(config.value_norm_beta),
        seed: config.seed,
        batches: 0,
        episodes: 0,
        world_steps: 0,
        wall_secs: 0.0,
        algorithm: config.algorithm,
        qmix,
    }
}

/// Train a policy with `config`, writing into the directory `out` (created if needed).
/// With `resume`, continue from that checkpoint directory (its CSVs are copied into `out`
/// and continued). `progress` is called after every batch.
pub fn train(
    config: &TrainConfig,
    out: &Path,
    resume: Option<&Path>,
    progress: &dyn Fn(&TrainProgress),
) -> Result<TrainSummary, crate::Error> {
    let pool = if config.threads > 0 {
        Some(
            rayon::ThreadPoolBuilder::new()
                .num_threads(config.threads)
                .build()
                .map_err(|e| {
                    crate::Error::Invalid(format!("cannot start {} threads: {e}", config.threads))
                })?,
        )
    } else {
        None
    };
    // The parallel sections run on `pool` if the config asks for a thread count; the
    // progress callback is always called on this thread.
    let par = Par(pool.as_ref());
    train_inner(config, out, resume, progress, par)
}

/// Runs closures on an optional dedicated pool.
#[derive(Clone, Copy)]
struct Par<'a>(Option<&'a rayon::ThreadPool>);

impl Par<'_> {
    fn run<R: Send>(self, f: impl FnOnce() -> R + Send) -> R {
        match self.0 {
            Some(p) => p.install(f),
            None => f(),
        }
    }
}

fn train_inner(
    config: &TrainConfig,
    out: &Path,
    resume: Option<&Path>,
    progress: &dyn Fn(&TrainProgress),
    par: Par,
) -> Result<TrainSummary, crate::Error> {
    let s = setup(config)?;
    let io =
        |e: std::io::Error| crate::Error::io(format!("output directory `{}`", out.display()), e);
    if resume.is_none() && out.join("curve.csv").exists() {
        return Err(crate::error::invalid!(
            "output directory `{}` already holds a training run (curve.csv); continue it with \
             --resume {}/checkpoints/batch-NNNNNN or choose another --out",
            out.display(),
            out.display()
        ));
    }
    std::fs::create_dir_all(out.join("checkpoints")).map_err(io)?;
    let mut state = match resume {
        Some(dir) => {
            let mut st = TrainState::load(
                dir,
                config.algorithm,
                &s.actor,
                &s.critic,
                &s.scales,
                config.adam,
            )?;
            st.value_norm.beta = config.value_norm_beta;
            if let Some(q) = &st.qmix {
                if q.replay.capacity != config.qmix.buffer_episodes {
                    return Err(crate::error::invalid!(
                        "checkpoint `{}` has a replay buffer of {} episodes but the config \
                         says qmix.buffer_episodes = {}",
                        dir.display(),
                        q.replay.capacity,
                        config.qmix.buffer_episodes
                    ));
                }
            }
            if st.seed != config.seed {
                return Err(crate::error::invalid!(
                    "checkpoint `{}` was trained with seed {} but the config says {}",
                    dir.display(),
                    st.seed,
                    config.seed
                ));
            }
            st
        }
        None => initial_state(config, &s.actor, &s.critic),
    };
    std::fs::write(out.join("config.toml"), config.to_toml()).map_err(io)?;
    let curve_path = out.join("curve.csv");
    let updates_path = out.join("updates.csv");
    let snap = |name: &str| resume.map(|d| d.join(name));
    let mut curve = Csv::open(
        curve_path.clone(),
        CURVE_HEADER,
        snap("curve.csv").as_deref(),
    )?;
    let mut updates = Csv::open(
        updates_path.clone(),
        match config.algorithm {
            Algorithm::Qmix => qmix::UPDATES_HEADER,
            _ => UPDATES_HEADER,
        },
        snap("updates.csv").as_deref(),
    )?;
    // A run that gains a teacher or demonstrator on resume starts its CSV there.
    let extra_csv = |on: bool, name: &str, header: &str| -> Result<Option<Csv>, crate::Error> {
        on.then(|| {
            Csv::open(
                out.join(name),
                header,
                snap(name).filter(|p| p.exists()).as_deref(),
            )
        })
        .transpose()
    };
    let mut teacher_csv = extra_csv(!s.teachers.is_empty(), TEACHER_CSV, TEACHER_HEADER)?;
    let mut demo_csv = extra_csv(
        config.uses_demonstrator(),
        DEMONSTRATOR_CSV,
        DEMONSTRATOR_HEADER,
    )?;
    let mut shield_csv = extra_csv(config.uses_shield(), SHIELD_CSV, SHIELD_HEADER)?;
    let up = update::UpdateParams {
        epochs: config.epochs,
        minibatch: config.minibatch,
        shards: config.grad_shards,
        clip: config.clip,
        entropy_coef: config.entropy_coef,
        value_coef: config.value_coef,
        max_grad_norm: config.max_grad_norm,
        lr: config.lr,
        demo_sigma: config.demonstrator_sigma,
    };
    let start = Instant::now();
    let wall_before = state.wall_secs;
    let steps_before = state.world_steps;
    let mut last_checkpoint = None;
    let mut last = None;
    let (mut robot_steps, mut rollout_total, mut update_total) = (0u64, 0.0f64, 0.0f64);
    while state.episodes < config.episodes {
        let n_eps = (config.episodes - state.episodes).min(config.episodes_per_batch as u64);
        let t0 = Instant::now();
        let behaviour = match config.algorithm {
            Algorithm::Qmix => Behaviour::EpsGreedy(config.qmix.epsilon(state.world_steps)),
            _ => Behaviour::Sample,
        };
        let mut episodes: Vec<Episode> = par.run(|| {
            (0..n_eps)
                .into_par_iter()
                .map(|k| {
                    let e = state.episodes + k;
                    let spec = s.episode_of_run(config, e)?;
                    let mut demos = match &spec.demonstrator {
                        Some(name) => Some(
                            (0..spec.world.len())
                                .map(|_| crate::make(name, spec.world.params()))
                                .collect::<Result<Vec<_>, _>>()?,
                        ),
                        _ => None,
                    };
                    let safety = (spec.shield_coef > 0.0).then(|| {
                        crate::shield::SafetyCheck::new(spec.world.params(), spec.shield_clearance)
                    });
                    let mut ep = rollout::collect(
                        spec.world,
                        spec.steps,
                        &s.actor,
                        &state.actor_params,
                        &s.scales,
                        spec.reward,
                        behaviour,
                        mix(config.seed, 2 * e + 1),
                        demos.as_deref_mut(),
                        safety.as_ref(),
                    );
                    ep.teacher_coef = spec.teacher_coef;
                    ep.teacher = spec.teacher;
                    ep.demo_coef = spec.demo_coef;
                    ep.shield_coef = spec.shield_coef;
                    Ok(ep)
                })
                .collect::<Result<_, crate::Error>>()
        })?;
        // The learner: its stats and its columns of updates.csv (between success_rate and
        // rollout_s), and the seconds of its work that belong to the rollout (PPO's values).
        let (stats, columns, rollout_secs, t1) = match &s.critic {
            Critic::Value(critic) => {
                let norm = state.value_norm.stats();
                par.run(|| {
                    episodes.par_iter_mut().for_each(|ep| {
                        let mut scratch = critic::ValueScratch::default();
                        ep.evaluate(critic, &state.critic_params, norm, &mut scratch);
                        ep.gae(config.gamma, config.gae_lambda);
                    })
                });
                let rollout_secs = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                state
                    .value_norm
                    .update(episodes.iter().flat_map(|e| e.returns.iter().copied()));
                let new_norm = state.value_norm.stats();
                critic.popart_rescale(&mut state.critic_params, norm, new_norm);
                let shuffle_seed = mix(config.seed ^ SHUFFLE, state.batches);
                let learner = update::Learner {
                    actor: &s.actor,
                    actor_params: &mut state.actor_params,
                    teachers: s
                        .teachers
                        .iter()
                        .map(|t| update::Teacher {
                            net: &t.net,
                            params: &t.params,
                        })
                        .collect(),
                    actor_adam: &mut state.actor_adam,
                    critic,
                    critic_params: &mut state.critic_params,
                    critic_adam: &mut state.critic_adam,
                };
                let st =
                    par.run(|| update::update(learner, &episodes, new_norm, &up, shuffle_seed));
                let columns = format!(
                    "{:.6},{:.6},{:.4},{:.6},{:.4},{:.4},{:.4},{:.4},{:.4}",
                    st.policy_loss,
                    st.value_loss,
                    st.entropy,
                    st.approx_kl,
                    st.clip_frac,
                    st.grad_norm_actor,
                    st.grad_norm_critic,
                    new_norm.0,
                    new_norm.1,
                );
                (st, columns, rollout_secs, t1)
            }
            Critic::Mixer(mixer) => {
                let rollout_secs = t0.elapsed().as_secs_f64();
                let t1 = Instant::now();
                let q = state.qmix.as_mut().expect("a QMIX run has its state");
                for ep in &episodes {
                    q.replay.push(ep);
                }
                let new_steps = episodes.iter().map(|e| e.steps).sum();
                let learner = qmix::QLearner {
                    nets: qmix::Nets {
                        actor: &s.actor,
                        mixer,
                    },
                    actor_params: &mut state.actor_params,
                    actor_adam: &mut state.actor_adam,
                    mixer_params: &mut state.critic_params,
                    mixer_adam: &mut state.critic_adam,
                    state: q,
                };
                let qp = qmix::UpdateParams {
                    cfg: &config.qmix,
                    gamma: config.gamma,
                    lr: config.lr,
                    shards: config.grad_shards,
                };
                let seed = mix(config.seed ^ REPLAY, state.batches);
                let st = par.run(|| qmix::update(learner, qp, new_steps, seed));
                let q = state.qmix.as_ref().expect("a QMIX run has its state");
                let columns = format!(
                    "{:.6},{:.6},{:.6},{:.4},{:.4},{:.4},{:.4},{},{},{}",
                    st.td_loss,
                    st.q_tot,
                    st.target,
                    behaviour_epsilon(behaviour),
                    qmix::key_entropy(&episodes),
                    st.grad_norm_q,
                    st.grad_norm_mixer,
                    st.updates,
                    q.grad_steps,
                    q.replay.episodes.len(),
                );
                let stats = UpdateStats {
                    value_loss: st.td_loss,
                    grad_norm_actor: st.grad_norm_q,
                    grad_norm_critic: st.grad_norm_mixer,
                    minibatches: st.updates,
                    ..Default::default()
                };
                (stats, columns, rollout_secs, t1)
            }
        };
        let update_secs = t1.elapsed().as_secs_f64();
        rollout_total += rollout_secs;
        update_total += update_secs;
        robot_steps += episodes
            .iter()
            .map(|e| (e.robots * e.steps) as u64)
            .sum::<u64>();
        state.batches += 1;
        let wall = wall_before + start.elapsed().as_secs_f64();
        state.wall_secs = wall;
        for ep in &episodes {
            state.episodes += 1;
            state.world_steps += ep.steps as u64;
            let m = &ep.metrics;
            curve.row(&format!(
                "{},{},{},{:.6},{:.6},{:.6},{:.4},{:.4},{:.4},{},{:.1}",
                state.episodes,
                state.batches,
                state.world_steps,
                ep.mean_reward,
                ep.mean_local_reward,
                ep.mean_global_reward,
                m.success_rate,
                m.order,
                m.tracking,
                m.collisions,
                wall
            ))?;
        }
        let k = episodes.len() as f64;
        let mean = |f: &dyn Fn(&Episode) -> f64| episodes.iter().map(f).sum::<f64>() / k;
        let mean_reward = mean(&|e| e.mean_reward);
        let success_rate = mean(&|e| e.metrics.success_rate);
        updates.row(&format!(
            "{},{},{},{:.6},{:.4},{columns},{:.2},{:.2},{:.1}",
            state.batches,
            state.episodes,
            state.world_steps,
            mean_reward,
            success_rate,
            rollout_secs,
            update_secs,
            wall
        ))?;
        if let Some(t) = &mut teacher_csv {
            t.row(&format!(
                "{},{:.6},{:.1}",
                state.batches, stats.teacher_kl, stats.teacher_pulled
            ))?;
        }
        if let Some(d) = &mut demo_csv {
            d.row(&format!(
                "{},{:.6},{:.4},{:.1}",
                state.batches, stats.demo_cross_entropy, stats.demo_agreement, stats.demo_pulled
            ))?;
        }
        if let Some(d) = &mut shield_csv {
            d.row(&format!(
                "{},{:.6},{:.4},{:.1}",
                state.batches,
                stats.shield_unsafe_logp,
                stats.shield_agreement,
                stats.shield_pulled
            ))?;
        }
        let done = state.episodes >= config.episodes;
        let checkpoint = if done || state.batches % config.checkpoint_every == 0 {
            let dir = out
                .join("checkpoints")
                .join(format!("batch-{:06}", state.batches));
            state.save(&dir, &s.actor, &s.critic, &s.scales, out, config)?;
            save_final(out, &s, &state)?;
            prune_checkpoints(&out.join("checkpoints"), config.keep_checkpoints)?;
            last_checkpoint = Some(dir.clone());
            Some(dir)
        } else {
            None
        };
        let elapsed = start.elapsed().as_secs_f64().max(1e-9);
        progress(&TrainProgress {
            batch: state.batches,
            episodes: state.episodes,
            episodes_total: config.episodes,
            world_steps: state.world_steps,
            mean_reward,
            success_rate,
            order: mean(&|e| e.metrics.order),
            tracking: mean(&|e| e.metrics.tracking),
            update: stats,
            rollout_secs,
            update_secs,
            wall_secs: wall,
            world_steps_per_hour: (state.world_steps - steps_before) as f64 / elapsed * 3600.0,
            checkpoint,
        });
        last = Some((mean_reward, success_rate));
    }
    if last.is_none() {
        // Nothing left to train (a resumed run that was already complete): still leave the
        // weights in `out`.
        save_final(out, &s, &state)?;
    }
    let elapsed = start.elapsed().as_secs_f64().max(1e-9);
    Ok(TrainSummary {
        batches: state.batches,
        episodes: state.episodes,
        world_steps: state.world_steps,
        wall_secs: state.wall_secs,
        world_steps_per_hour: (state.world_steps - steps_before) as f64 / elapsed * 3600.0,
        robot_steps,
        robot_steps_per_s: robot_steps as f64 / elapsed,
        rollout_secs: rollout_total,
        update_secs: update_total,
        weights: out.join("policy.safetensors"),
        critic: out.join(s.critic.file_name()),
        curve: curve_path,
        last_checkpoint,
        last_mean_reward: last.map(|l| l.0),
        last_success_rate: last.map(|l| l.1),
    })
}

/// ε of a QMIX batch's behaviour (0 for PPO's sampling).
fn behaviour_epsilon(b: Behaviour) -> f32 {
    match b {
        Behaviour::EpsGreedy(e) => e,
        Behaviour::Sample => 0.0,
    }
}

/// `out/policy.safetensors` and `out/critic.safetensors` (QMIX: `mixer.safetensors`) from
/// the current state.
fn save_final(out: &Path, s: &Setup, state: &TrainState) -> Result<(), crate::Error> {
    let meta = checkpoint::progress_meta(state);
    crate::nn::save_actor(
        &out.join("policy.safetensors"),
        &s.actor,
        &state.actor_params,
        &s.scales,
        &meta,
    )?;
    s.critic.save(
        &out.join(s.critic.file_name()),
        &state.critic_params,
        &s.scales,
        &meta,
    )
}

/// Delete all but the newest `keep` `batch-*` checkpoint directories.
fn prune_checkpoints(dir: &Path, keep: usize) -> Result<(), crate::Error> {
    let err = |e: std::io::Error| crate::Error::io(format!("checkpoints `{}`", dir.display()), e);
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(err)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("batch-") && !n.ends_with(".tmp"))
        })
        .collect();
    names.sort();
    let n = names.len();
    for p in names.into_iter().take(n.saturating_sub(keep)) {
        std::fs::remove_dir_all(&p).map_err(err)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
