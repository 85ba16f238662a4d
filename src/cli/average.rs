//! `murmur average --out FILE WEIGHTS...`: the parameter-wise mean of actors of one network
//! (a model soup of checkpoints fine-tuned from one parent), written as an actor file any
//! `--policy` takes.

use anyhow::{anyhow, bail, Result};
use clap::Args;
use murmur_policies::nn::io::save_actor;
use murmur_policies::soup::average_actors;
use murmur_world::limits::same_file;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct AverageArgs {
    /// Actor weights files (`.safetensors`) or shipped policy names, at least two, of one
    /// network and one observation scaling.
    #[arg(required = true, num_args = 2..)]
    pub weights: Vec<String>,
    /// The averaged actor to write (`.safetensors`; not one of the inputs).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

pub fn run(args: AverageArgs) -> Result<()> {
    if args.out.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        bail!(
            "--out {}: an actor file ends in .safetensors",
            args.out.display()
        );
    }
    let mut actors = Vec::with_capacity(args.weights.len());
    for name in &args.weights {
        // Only a `.safetensors` name is a file; the others are shipped policies.
        if name.ends_with(".safetensors") && same_file(&args.out, Path::new(name)) {
            bail!("--out {} is one of the inputs", args.out.display());
        }
        let actor = murmur_policies::learned_actor(name).map_err(|e| anyhow!(e))?;
        actors.push((name.clone(), actor));
    }
    let (net, params, scales, meta) = average_actors(&actors).map_err(|e| anyhow!(e))?;
    save_actor(&args.out, &net, &params, &scales, &meta).map_err(|e| anyhow!(e))?;
    eprintln!(
        "averaged {} actors ({} parameters) into {}",
        actors.len(),
        params.len(),
        args.out.display()
    );
    Ok(())
}
