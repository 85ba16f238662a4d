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
    /// Policy of every robot: a built-in name or a `.safetensors` path; a learned one may end
    /// in `@greedy` (its default), `@sample` or `@mean[:R]`, any one in `+shield`.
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

/// A progress bar on stderr counting `unit`s (hidden when stderr is not a terminal).
pub fn progress_bar(what: &str, unit: &str, len: u64) -> ProgressBar {
    ProgressBar::new(len).with_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {what} {{pos}}/{{len}} {unit} [{{elapsed_precise}}] {{wide_bar}} {{eta}} {{msg}}"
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
        print!("{r}");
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
