//! Write a copy of an actor weights file with another obstacle margin
//! ([`FeatureScales::lidar_margin`]: the policy reads every LiDAR hit this much closer, so it
//! keeps that much more clearance than it learned to keep):
//!
//! ```text
//! cargo run -p murmur-policies --release --example set_lidar_margin -- IN.safetensors OUT.safetensors 0.06
//! ```
//!
//! The tensors (and their checksum) are those of IN; only the metadata field `lidar_margin`
//! changes, so `murmur eval --policies m6=OUT.safetensors` compares the same network at two
//! margins. OUT may not be IN. To train with a margin instead, set `lidar_margin` in the train
//! config.
//!
//! [`FeatureScales::lidar_margin`]: murmur_policies::nn::FeatureScales::lidar_margin

use murmur_policies::nn::io::{load_actor, save_actor};
use murmur_world::limits::same_file;
use std::path::PathBuf;

fn main() {
    if let Err(e) = run() {
        eprintln!("set_lidar_margin: {e}");
        std::process::exit(2);
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [input, out, margin] = args.as_slice() else {
        return Err("usage: set_lidar_margin IN.safetensors OUT.safetensors METRES".into());
    };
    let (input, out) = (PathBuf::from(input), PathBuf::from(out));
    let margin: f32 = margin
        .parse()
        .map_err(|_| format!("margin `{margin}` is not a number (metres)"))?;
    if same_file(&input, &out) {
        return Err(format!(
            "{}: the output may not be the input",
            out.display()
        ));
    }
    let a = load_actor(&input).map_err(|e| e.to_string())?;
    let mut scales = a.scales;
    scales.lidar_margin = margin;
    scales
        .validate()
        .map_err(|e| format!("{}: {e}", input.display()))?;
    let mut meta = a.metadata.clone();
    meta.remove("checksum");
    save_actor(&out, &a.net, &a.params, &scales, &meta).map_err(|e| e.to_string())?;
    println!(
        "{}: {} with lidar_margin {margin} m",
        out.display(),
        input.display()
    );
    Ok(())
}
