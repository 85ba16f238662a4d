//! `murmur run`: one scenario, in-process; the scenario flags every command shares.

use anyhow::{bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use murmur::recording::view::LIVE_DEFAULT_ADDR;
use murmur::recording::ViewMode;
use murmur::{Cancel, FaultOverrides, RunOptions, RunReport, RunSpec};
use murmur_policies::DEFAULT_POLICY;

/// Scenario selection shared by every command that builds a world.
#[derive(Args, Clone, Debug)]
pub struct ScenarioArgs {
    /// Built-in scenario (train, paper-grid, crossing, course, encounter) or a path to a TOML file.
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
    /// Fault: probability that a robot's control cycle is lost (sets faults.drop).
    #[arg(long)]
    pub drop: Option<f32>,
    /// Fault: mean length of a burst of lost cycles (faults.drop_burst; 1 = independent).
    #[arg(long)]
    pub drop_burst: Option<f32>,
    /// Fault: added command latency in ms (faults.command_latency_ms).
    #[arg(long)]
    pub latency_ms: Option<f32>,
    /// Fault: uniform command jitter in ms (faults.command_jitter_ms).
    #[arg(long)]
    pub jitter_ms: Option<f32>,
    /// Fault: σ of the position noise in m (faults.position_noise).
    #[arg(long)]
    pub position_noise: Option<f32>,
    /// Fault: σ of the LiDAR noise in m (faults.lidar_noise).
    #[arg(long)]
    pub lidar_noise: Option<f32>,
}

impl ScenarioArgs {
    /// The run these flags describe.
    pub fn spec(&self) -> RunSpec {
        RunSpec {
            scenario: self.scenario.clone(),
            robots: self.robots,
            obstacles: self.obstacles,
            seed: self.seed,
            steps: self.steps,
            policy: self.policy.clone(),
            faults: FaultOverrides {
                drop: self.drop,
                drop_burst: self.drop_burst,
                latency_ms: self.latency_ms,
                jitter_ms: self.jitter_ms,
                position_noise: self.position_noise,
                lidar_noise: self.lidar_noise,
            },
        }
    }
}

#[derive(Args, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Print one JSON object on stdout instead of the summary.
    #[arg(long)]
    pub json: bool,
    /// Record every step (frame, commands, distributions) to this MCAP file.
    #[arg(long, value_name = "FILE")]
    pub record: Option<std::path::PathBuf>,
    #[command(flatten)]
    pub view: ViewArgs,
}

/// The view flags of `run` and the swarm commands.
#[derive(Args, Clone, Debug)]
pub struct ViewArgs {
    /// The view channels a recording gets: `scene` (robots, obstacles, targets, poses and
    /// frames in Foxglove's schemas, which Foxglove and Rerun draw) or `none` (murmur's own
    /// channels only).
    #[arg(long, value_name = "VIEW", default_value = "scene")]
    pub record_view: ViewMode,
    /// Also draw robot ROBOT's LiDAR rays in the view (one line per sector, to its reading):
    /// in the recording's scene channel and the live view.
    #[arg(long, value_name = "ROBOT")]
    pub view_lidar: Option<usize>,
    /// Serve the live view over the Foxglove WebSocket protocol on HOST:PORT (default
    /// 127.0.0.1:8765): in Foxglove, Open connection, Foxglove WebSocket, ws://HOST:PORT.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = LIVE_DEFAULT_ADDR)]
    pub live: Option<String>,
}

impl ViewArgs {
    /// No view channels, no live view (the benchmarks' runs).
    pub fn none() -> Self {
        ViewArgs {
            record_view: ViewMode::None,
            view_lidar: None,
            live: None,
        }
    }
}

/// A progress bar on stderr counting `unit`s (hidden when stderr is not a terminal).
pub fn progress_bar(what: &str, unit: &str, len: u64) -> ProgressBar {
    ProgressBar::new(len).with_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {what} {{pos}}/{{len}} {unit} [{{elapsed_precise}}] {{wide_bar}} {{eta}}"
        ))
        .expect("static template"),
    )
}

/// A progress bar on stderr counting control steps.
pub fn step_bar(what: &str, steps: u64) -> ProgressBar {
    progress_bar(what, "steps", steps)
}

/// `--json`: one object on stdout; otherwise the readable summary.
pub fn print(r: &RunReport, json: bool) -> Result<()> {
    let bad = r.non_finite();
    if !bad.is_empty() {
        bail!(
            "scenario {}: the run's {} came out as no finite number (trajectory {}); the \
             scenario's values are too large or too small to simulate",
            r.scenario,
            bad.join(", "),
            r.trajectory_hash
        );
    }
    if json {
        println!("{}", serde_json::to_string(r)?);
    } else {
        print_summary(r);
    }
    Ok(())
}

/// Print a run's report; a run a signal ended early is then an [`murmur::Error::Interrupted`]
/// (exit status 1, after its report).
pub fn print_ended(report: &RunReport, json: bool) -> Result<()> {
    print(report, json)?;
    if report.interrupted {
        return Err(murmur::Error::Interrupted(format!(
            "the run ended early at step {} (summary above)",
            report.steps
        ))
        .into());
    }
    Ok(())
}

pub fn run(args: RunArgs) -> Result<()> {
    // SIGINT, SIGTERM, SIGQUIT and SIGHUP end the run at the next step boundary, with its
    // report and a recording that ends there (as `launch` does).
    let cancel = Cancel::on_signals();
    let spec = args.scenario.spec();
    let bar = step_bar("run", spec.resolve()?.scenario.steps);
    let progress = |k: u64, _: u64| bar.set_position(k);
    let opts = RunOptions {
        record: args.record.clone(),
        record_view: args.view.record_view,
        view_lidar: args.view.view_lidar,
        live: args.view.live.clone(),
        progress: Some(&progress),
        cancel,
    };
    let report = murmur::run_in_process(&spec, &opts)?;
    bar.finish_and_clear();
    print_ended(&report, args.json)
}

fn print_summary(r: &RunReport) {
    let how = match (&r.transport, &r.mode) {
        (Some(t), Some(m)) => format!("murmur launch ({t}, {m})"),
        _ => "murmur run".to_string(),
    };
    println!(
        "{how}: {} — {} robots, {} obstacles, {} steps, seed {}, policy {}",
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
    println!(
        "  collisions        {} ({} with obstacles, {} robot-robot)",
        r.collisions, r.obstacle_collisions, r.robot_collisions
    );
    match r.min_distance {
        Some(d) => println!("  min distance      {d:.3} m"),
        None => println!("  min distance      - (no two robots came within sensing range)"),
    }
    println!("  clusters          {}", r.clusters);
    println!("  control effort    {:.3} m/s²", r.control_effort);
    if let Some(d) = r.decide_us_per_robot {
        println!("  decide            {d:.2} µs per robot");
    }
    if let Some(lat) = &r.latency_us {
        println!(
            "  latency (µs)  {}",
            columns(&["p50", "p90", "p99", "p99.9", "max"].map(String::from))
        );
        for stage in ["to_agent", "decide", "to_world", "step"] {
            let s = &lat[stage];
            let row = ["p50", "p90", "p99", "p999", "max"].map(|k| number(&s[k]));
            println!("    {stage:<12}{}", columns(&row));
        }
    }
    if let Some(rt) = &r.realtime {
        println!(
            "  real time         {} ticks at {} Hz, {} deadline misses, {} commands, {} failsafe robot-ticks",
            rt["ticks"], rt["rate_hz"], rt["deadline_misses"], rt["commands"], rt["failsafe_robot_ticks"]
        );
        println!(
            "    (µs)        {}",
            columns(&["p50", "p99", "max"].map(String::from))
        );
        for (k, label) in [
            ("tick_jitter_us", "tick jitter"),
            ("tick_work_us", "tick work"),
            ("command_age_us", "command age"),
            ("to_world_us", "to world"),
            ("command_interval_us", "cmd interval"),
        ] {
            let row = ["p50", "p99", "max"].map(|q| number(&rt[k][q]));
            println!("    {label:<12}{}", columns(&row));
        }
    }
    if let Some(f) = r
        .failed_robots
        .as_ref()
        .and_then(|f| f.as_array())
        .filter(|f| !f.is_empty())
    {
        let list: Vec<String> = f
            .iter()
            .map(|x| {
                let mut s = format!(
                    "robot {} at step {} ({} after {:.0} ms",
                    x["robot"],
                    x["step"],
                    x["detected_by"].as_str().unwrap_or("?"),
                    x["detected_ms"].as_f64().unwrap_or(f64::NAN)
                );
                match x["rejoined_step"].as_u64() {
                    Some(k) => {
                        s += &format!(
                            "; rejoined at step {k}, {:.0} ms later)",
                            x["rejoin_ms"].as_f64().unwrap_or(f64::NAN)
                        )
                    }
                    None => s += "; braked to the end)",
                }
                s
            })
            .collect();
        println!(
            "  failed            {}",
            list.join("\n                    ")
        );
    }
    if let Some(r) = r
        .restarts
        .as_ref()
        .and_then(|r| r.as_array())
        .filter(|r| !r.is_empty())
    {
        let list: Vec<String> = r
            .iter()
            .map(|x| {
                format!(
                    "robot {} at {:.2} s",
                    x["robot"],
                    x["after_s"].as_f64().unwrap_or(f64::NAN)
                )
            })
            .collect();
        println!("  restarted         {}", list.join(", "));
    }
    if r.interrupted {
        println!(
            "  interrupted       ended early at step {} (a signal, or q in --top)",
            r.steps
        );
    }
    if let Some(s) = r.startup_s {
        println!("  startup           {s:.3} s");
    }
    println!("  wall time         {:.3} s", r.wall_s);
    println!("  trajectory hash   {}", r.trajectory_hash);
}

/// A latency number as the tables print it (one decimal; `-` where the report has none).
fn number(v: &serde_json::Value) -> String {
    v.as_f64().map_or_else(|| "-".into(), |x| format!("{x:.1}"))
}

/// Right-aligned columns, 9 wide, and never run together: a wider value keeps one space.
fn columns(cells: &[String]) -> String {
    cells.iter().map(|c| format!(" {c:>9}")).collect()
}
