//! Average the weights of several actor checkpoints element-wise (uniform), to damp the
//! swings between neighbouring checkpoints of one training run:
//!
//! ```text
//! cargo run -p murmur-policies --release --example average_actors -- OUT.safetensors IN.safetensors...
//! ```
//!
//! Every input must be an actor of the same network (variant and sizes); the output keeps the
//! first input's metadata and feature scales, adds `averaged_from` (the number of inputs) and
//! gets its own checksum, so `murmur eval --policies name=OUT.safetensors` reads it like any
//! actor. The output may not be one of the inputs.
//!
//! Tried on phase 10 of the multi-flock training (`scripts/validate.py`, validation seeds):
//! the means of batches 1960+1980, 1940-2000 (4) and 1900-2040 (8) scored crossing success
//! 0.80, 0.78 and 0.71 against batch 1980's own 0.85, so neighbouring checkpoints' swings are
//! not noise around a better point between them.

use murmur_policies::nn::io::{load_actor, save_actor};
use murmur_world::limits::same_file;
use std::path::PathBuf;

fn main() {
    if let Err(e) = run() {
        eprintln!("average_actors: {e}");
        std::process::exit(2);
    }
}

fn run() -> Result<(), String> {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [out, inputs @ ..] = args.as_slice() else {
        return Err("usage: average_actors OUT.safetensors IN.safetensors...".into());
    };
    if inputs.is_empty() {
        return Err("usage: average_actors OUT.safetensors IN.safetensors...".into());
    }
    if let Some(p) = inputs.iter().find(|p| same_file(out, p)) {
        return Err(format!(
            "{}: the output may not be one of the inputs",
            p.display()
        ));
    }
    let first = load_actor(&inputs[0]).map_err(|e| e.to_string())?;
    let mut sum: Vec<f64> = first.params.iter().map(|&v| f64::from(v)).collect();
    for path in &inputs[1..] {
        let a = load_actor(path).map_err(|e| e.to_string())?;
        if a.net.cfg != first.net.cfg || a.params.len() != sum.len() {
            return Err(format!(
                "{}: its network ({:?}) differs from {}'s ({:?})",
                path.display(),
                a.net.cfg,
                inputs[0].display(),
                first.net.cfg
            ));
        }
        for (s, v) in sum.iter_mut().zip(&a.params) {
            *s += f64::from(*v);
        }
    }
    let k = inputs.len() as f64;
    let params: Vec<f32> = sum.iter().map(|s| (s / k) as f32).collect();
    let mut meta = first.metadata.clone();
    meta.remove("checksum");
    meta.insert("averaged_from".into(), inputs.len().to_string());
    save_actor(out, &first.net, &params, &first.scales, &meta).map_err(|e| e.to_string())?;
    println!("{}: mean of {} actors", out.display(), inputs.len());
    Ok(())
}
