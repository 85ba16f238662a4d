//! `murmur train`: decentralized PPO (PPO-AA by default) on the in-process simulator, or
//! one of the credit-assignment ablations (`algorithm = "mappo" | "ippo" | "qmix"`).

use anyhow::{anyhow, bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use murmur_policies::ppo::{train, TrainConfig};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Training configuration (TOML; every field optional, paper defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output directory: policy.safetensors, critic.safetensors, curve.csv, curve.png, checkpoints/.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from a checkpoint directory (out/checkpoints/batch-NNNNNN).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Stop after this many episodes in all (overrides the config).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Seed (overrides the config).
    #[arg(long)]
    pub seed: Option<u64>,
}

pub fn run(args: TrainArgs) -> Result<()> {
    // A resumed run continues with its checkpoint's config unless --config gives another
    // (a new phase of a curriculum).
    let mut cfg = match (&args.config, &args.resume) {
        (Some(p), _) => TrainConfig::load(p).map_err(|e| anyhow!(e))?,
        (None, Some(ckpt)) => {
            let p = ckpt.join("config.toml");
            if !p.is_file() {
                bail!(
                    "--resume {}: the checkpoint has no config.toml (written before checkpoints \
                     carried their config); give the run's config with --config",
                    ckpt.display()
                );
            }
            TrainConfig::load(&p).map_err(|e| anyhow!(e))?
        }
        (None, None) => TrainConfig::default(),
    };
    if let Some(e) = args.episodes {
        if e == 0 || e > 100_000_000 {
            bail!("--episodes must be in 1..=100000000, got {e}");
        }
        cfg.episodes = e;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    let bar = ProgressBar::new(cfg.episodes).with_style(
        ProgressStyle::with_template(
            "{spinner} train {pos}/{len} episodes [{elapsed_precise}] {wide_bar} {eta} {msg}",
        )
        .expect("static template"),
    );
    let summary = train(&cfg, &args.out, args.resume.as_deref(), &|p| {
        bar.set_position(p.episodes);
        bar.set_message(format!(
            "reward {:.4} success {:.2} order {:.2} tracking {:.2} m",
            p.mean_reward, p.success_rate, p.order, p.tracking
        ));
        tracing::info!(
            batch = p.batch,
            episodes = p.episodes,
            world_steps = p.world_steps,
            reward = p.mean_reward,
            success = p.success_rate,
            order = p.order,
            tracking = p.tracking,
            steps_per_hour = p.world_steps_per_hour,
            teacher_kl = p.update.teacher_kl,
            demo_agreement = p.update.demo_agreement,
            "batch"
        );
    })
    .map_err(|e| anyhow!(e))?;
    bar.finish_and_clear();
    println!(
        "murmur train: {} ({} reward): {} episodes, {} world-steps in {:.0} s ({:.2} M world-steps/h)",
        cfg.algorithm.name(),
        match cfg.reward {
            murmur_policies::ppo::RewardMode::Local => "local",
            murmur_policies::ppo::RewardMode::Global => "global",
        },
        summary.episodes,
        summary.world_steps,
        summary.wall_secs,
        summary.world_steps_per_hour / 1e6
    );
    let busy = (summary.rollout_secs + summary.update_secs).max(1e-9);
    println!(
        "  time      {:.0} k robot-steps/s; rollout {:.0} %, update {:.0} % ({:.0} / {:.0} s)",
        summary.robot_steps_per_s / 1e3,
        100.0 * summary.rollout_secs / busy,
        100.0 * summary.update_secs / busy,
        summary.rollout_secs,
        summary.update_secs
    );
    println!("  weights   {}", summary.weights.display());
    println!("  critic    {}", summary.critic.display());
    println!("  curve     {}", summary.curve.display());
    let png = args.out.join("curve.png");
    let label = murmur::figure::Curve::load("train", &summary.curve)?;
    murmur::figure::learning_curves(&png, &[label])?;
    println!("  plot      {}", png.display());
    if let Some(c) = &summary.last_checkpoint {
        println!(
            "  resume    murmur train --out {} --resume {}",
            args.out.display(),
            c.display()
        );
    }
    Ok(())
}
