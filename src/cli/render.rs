//! `murmur render RECORDING --out FILE.png|svg`: one picture of a recorded run
//! ([`murmur::figure::render`]).

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// A recording written with `--record` (MCAP).
    pub file: PathBuf,
    /// The picture to write: `.png` or `.svg`.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Width of the picture in pixels.
    #[arg(long, default_value_t = 1400)]
    pub width: u32,
}

pub fn run(args: RenderArgs) -> Result<()> {
    let r = murmur::figure::render::render(&args.file, &args.out, args.width)?;
    if let Some(w) = &r.warning {
        eprintln!("murmur: warning: {w}");
    }
    eprintln!(
        "rendered {} ({} robots, {} steps) to {}",
        args.file.display(),
        r.robots,
        r.steps,
        args.out.display()
    );
    Ok(())
}
