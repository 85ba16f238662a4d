//! `murmur run`: one scenario, in-process.

use anyhow::{anyhow, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use murmur_policies::{Rollout, DEFAULT_POLICY};
use murmur_world::{Overrides, Scenario};
use serde::Serialize;
use std::time::Instant;

/// Scenario selection shared by every command that builds a world.
#[derive(Args, Clone, Debug)]
pub struct ScenarioArgs {
    /// Built-in scenario (train, paper-grid, crossing, course) or a path to a TOML file.
    #[arg(long, short, default_value = "paper-grid")]
    pub scenario: String,
    /// Robots per flock.
    #[arg(long)]
    pub robots: Option<usize>,
    /// Number of random obstacles.
    #[arg(long)]
    pub obstacles: Option<usize>,
    /// Seed of every random draw (obstacles, spawns, target, policies).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Episode length in control steps (default: the scenario's).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Policy of every robot.
    #[arg(long, default_value = DEFAULT_POLICY)]
    pub policy: String,
}

impl ScenarioArgs {
    /// The scenario with the overrides applied; errors name the file, field or flag.
    pub fn scenario(&self) -> Result<Scenario> {
        let mut s = Scenario::load(&self.scenario)?;
        s.apply(&Overrides {
            robots: self.robots,
            obstacles: self.obstacles,
            steps: self.steps,
        })
        .map_err(|e| anyhow!(e))?;
        Ok(s)
    }
}

#[derive(Args, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Print one JSON object on stdout instead of the summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct RunReport {
    scenario: String,
    robots: usize,
    obstacles: usize,
    steps: u64,
    seed: u64,
    policy: String,
    success_rate: f64,
    order: f64,
    tracking: f64,
    final_order: f64,
    final_tracking: f64,
    collisions: u64,
    min_distance: Option<f64>,
    clusters: usize,
    control_effort: f64,
    trajectory_hash: String,
    decide_us_per_robot: f64,
    wall_s: f64,
}

pub fn run(args: RunArgs) -> Result<()> {
    let a = &args.scenario;
    let scenario = a.scenario()?;
    let world = scenario.build(a.seed)?;
    let obstacles = world.scene().obstacles.len();
    let mut rollout =
        Rollout::new(world, &a.policy, a.seed).map_err(|e| anyhow!("--policy: {e}"))?;
    tracing::info!(scenario = %scenario.name, robots = scenario.robots(), obstacles, "run");

    let bar = ProgressBar::new(scenario.steps).with_style(
        ProgressStyle::with_template(
            "{spinner} run {pos}/{len} steps [{elapsed_precise}] {wide_bar} {eta}",
        )
        .expect("static template"),
    );
    let start = Instant::now();
    for _ in 0..scenario.steps {
        rollout.step();
        bar.inc(1);
    }
    bar.finish_and_clear();
    let wall = start.elapsed();

    let w = rollout.world();
    let m = w.metrics();
    let report = RunReport {
        scenario: scenario.name.clone(),
        robots: m.robots,
        obstacles,
        steps: m.steps,
        seed: a.seed,
        policy: a.policy.clone(),
        success_rate: m.success_rate,
        order: m.order,
        tracking: m.tracking,
        final_order: m.final_order,
        final_tracking: m.final_tracking,
        collisions: m.collisions,
        min_distance: m.min_distance,
        clusters: m.clusters,
        control_effort: m.control_effort,
        trajectory_hash: w.trajectory_hash().hex(),
        decide_us_per_robot: rollout.mean_decide_time().as_secs_f64() * 1e6,
        wall_s: wall.as_secs_f64(),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_summary(&report);
    }
    Ok(())
}

fn print_summary(r: &RunReport) {
    println!(
        "murmur run: {} — {} robots, {} obstacles, {} steps, seed {}, policy {}",
        r.scenario, r.robots, r.obstacles, r.steps, r.seed, r.policy
    );
    println!("  success rate Φs   {:.3}", r.success_rate);
    println!(
        "  order Φo          {:.3} (final {:.3})",
        r.order, r.final_order
    );
    println!(
        "  tracking Φt       {:.3} m (final {:.3} m)",
        r.tracking, r.final_tracking
    );
    println!("  collisions        {}", r.collisions);
    match r.min_distance {
        Some(d) => println!("  min distance      {d:.3} m"),
        None => println!("  min distance      - (no two robots came within sensing range)"),
    }
    println!("  clusters          {}", r.clusters);
    println!("  control effort    {:.3} m/s²", r.control_effort);
    println!(
        "  decide            {:.2} µs per robot",
        r.decide_us_per_robot
    );
    println!("  wall time         {:.3} s", r.wall_s);
    println!("  trajectory hash   {}", r.trajectory_hash);
}
