//! Train a policy from the library, without the CLI:
//!
//! ```text
//! cargo run -p murmur-policies --release --example train -- OUT_DIR [CONFIG.toml] [--episodes N] [--resume CKPT_DIR]
//! ```
//!
//! Prints one line per batch on stdout. The run writes `OUT_DIR/curve.csv`,
//! `OUT_DIR/updates.csv`, `OUT_DIR/policy.safetensors` and checkpoints (see `ppo`).

use murmur_policies::ppo::{train, TrainConfig};
use std::path::PathBuf;

fn main() {
    let mut args = std::env::args().skip(1);
    let mut out = None;
    let mut config = TrainConfig::default();
    let mut episodes = None;
    let mut resume = None;
    while let Some(a) = args.next() {
        match a.as_str() {
            "--episodes" => episodes = args.next().and_then(|s| s.parse().ok()),
            "--resume" => resume = args.next().map(PathBuf::from),
            path if path.ends_with(".toml") => {
                config = TrainConfig::load(path.as_ref()).unwrap_or_else(|e| {
                    eprintln!("{e}");
                    std::process::exit(2)
                })
            }
            dir => out = Some(PathBuf::from(dir)),
        }
    }
    let Some(out) = out else {
        eprintln!("usage: train OUT_DIR [CONFIG.toml] [--episodes N] [--resume CKPT_DIR]");
        std::process::exit(2)
    };
    if let Some(n) = episodes {
        config.episodes = n;
    }
    let result = train(&config, &out, resume.as_deref(), &|p| {
        println!(
            "batch {:5} episodes {:6}/{} steps {:9} reward {:.5} success {:.3} order {:.3} \
             tracking {:.2} | pl {:+.4} vl {:.4} ent {:.3} kl {:.4} clip {:.3} | rollout {:.1}s update {:.1}s | {:.0} steps/h{}",
            p.batch,
            p.episodes,
            p.episodes_total,
            p.world_steps,
            p.mean_reward,
            p.success_rate,
            p.order,
            p.tracking,
            p.update.policy_loss,
            p.update.value_loss,
            p.update.entropy,
            p.update.approx_kl,
            p.update.clip_frac,
            p.rollout_secs,
            p.update_secs,
            p.world_steps_per_hour,
            p.checkpoint
                .as_ref()
                .map(|c| format!(" | checkpoint {}", c.display()))
                .unwrap_or_default()
        )
    });
    match result {
        Ok(s) => println!(
            "done: {} episodes, {} world steps, {:.0} s, {:.0} world-steps/h; weights {}",
            s.episodes,
            s.world_steps,
            s.wall_secs,
            s.world_steps_per_hour,
            s.weights.display()
        ),
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(1)
        }
    }
}
