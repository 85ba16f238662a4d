//! `murmur export RECORDING --out FILE.mcap`: the recording with the view channels added
//! (Foxglove's well-known schemas, see `murmur_record::view`), so Foxglove and Rerun draw it.

use anyhow::Result;
use clap::Args;
use murmur::recording;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// A recording written with `--record` (MCAP).
    pub file: PathBuf,
    /// The recording to write, with the view channels (MCAP).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Also draw robot ROBOT's LiDAR rays in the scene channel (one line per sector, to its
    /// reading).
    #[arg(long, value_name = "ROBOT")]
    pub view_lidar: Option<usize>,
}

pub fn run(args: ExportArgs) -> Result<()> {
    let e = recording::export(&args.file, &args.out, args.view_lidar)?;
    if let Some(recording::Ending::Corrupt { .. }) = e.ending {
        eprintln!(
            "murmur: warning: {} (exported the steps before it)",
            e.ending_message
        );
    }
    eprintln!(
        "exported {} ({} steps) with the view channels to {}",
        args.file.display(),
        e.steps,
        args.out.display()
    );
    Ok(())
}
