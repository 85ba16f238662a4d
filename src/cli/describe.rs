//! `murmur describe`: what a world that is not murmur's needs to know about a run (see the
//! library's `murmur::describe`).

use crate::cli::run::ScenarioArgs;
use anyhow::{bail, Result};
use clap::Args;
use serde_json::Value;

#[derive(Args, Debug)]
pub struct DescribeArgs {
    /// The scenario flags, exactly as the agents of the run get them.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Describe the state after this many in-process control steps with the run's policy
    /// (default 0: the initial state, the first frame a world publishes).
    #[arg(long, default_value_t = 0)]
    pub advance: u64,
    /// Mark these robots failed (STATUS_FAILED) in the described state and frame, as the
    /// world marks a robot whose agent died (comma-separated ids).
    #[arg(long, value_delimiter = ',')]
    pub fail: Vec<u32>,
    /// Print the JSON object (otherwise a short summary).
    #[arg(long)]
    pub json: bool,
}

/// The scenario flags as given, to start every agent with (they give the same config hash).
fn agent_flags(a: &ScenarioArgs) -> Vec<String> {
    let mut v = vec![
        "--scenario".to_string(),
        a.scenario.clone(),
        "--seed".into(),
        a.seed.to_string(),
        "--policy".into(),
        a.policy.clone(),
    ];
    let mut opt = |flag: &str, x: Option<String>| {
        if let Some(x) = x {
            v.extend([flag.to_string(), x]);
        }
    };
    opt("--robots", a.robots.map(|x| x.to_string()));
    opt("--obstacles", a.obstacles.map(|x| x.to_string()));
    opt("--steps", a.steps.map(|x| x.to_string()));
    opt("--drop", a.drop.map(|x| x.to_string()));
    opt("--drop-burst", a.drop_burst.map(|x| x.to_string()));
    opt("--latency-ms", a.latency_ms.map(|x| x.to_string()));
    opt("--jitter-ms", a.jitter_ms.map(|x| x.to_string()));
    opt("--position-noise", a.position_noise.map(|x| x.to_string()));
    opt("--lidar-noise", a.lidar_noise.map(|x| x.to_string()));
    v
}

pub fn run(args: DescribeArgs) -> Result<()> {
    let spec = args.scenario.spec();
    let n = spec.resolve()?.robots();
    if let Some(bad) = args.fail.iter().find(|&&i| i as usize >= n) {
        bail!("--fail: robot {bad} does not exist (the run has {n} robots)");
    }
    let mut v = murmur::describe::describe(&spec, args.advance, &args.fail)?;
    v["agent_flags"] = agent_flags(&args.scenario).into();
    print(&v, args.json);
    Ok(())
}

fn print(v: &Value, json: bool) {
    if json {
        println!("{v}");
        return;
    }
    let flags: Vec<&str> = v["agent_flags"]
        .as_array()
        .map(|f| f.iter().filter_map(|s| s.as_str()).collect())
        .unwrap_or_default();
    println!(
        "{} — {} robots in {} flock(s), {} obstacles, config hash {} (agents: murmur agent {})",
        v["scenario"].as_str().unwrap_or("?"),
        v["n_robots"],
        v["n_flocks"],
        v["obstacles"].as_array().map_or(0, |o| o.len()),
        v["config_hash_hex"].as_str().unwrap_or("?"),
        flags.join(" ")
    );
    println!("  --json prints the state, targets, obstacles, parameters and the step-0 frame");
}
