//! `murmur run`: one scenario, in-process.

use anyhow::{anyhow, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use murmur_policies::{Rollout, DEFAULT_POLICY};
use murmur_runtime::clock::monotonic_ns;
use murmur_runtime::msg::{Command, DistMsg, MSG_VERSION};
use murmur_runtime::record::Recorder;
use murmur_runtime::world_node::header;
use murmur_world::{FaultSpec, Overrides, Scenario, World};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::{Duration, Instant};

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

/// One fault flag: its name, its value among the flags, and the `[faults]` field it sets.
struct FaultFlag {
    /// `--name`; without the dashes, the key of [`ScenarioArgs::fault_values`].
    flag: &'static str,
    slot: fn(&ScenarioArgs) -> &Option<f32>,
    slot_mut: fn(&mut ScenarioArgs) -> &mut Option<f32>,
    field: fn(&mut FaultSpec) -> &mut f32,
    /// The `[faults]` field it sets, as [`murmur_world::FaultError::field`] names it.
    field_name: &'static str,
}

/// Every fault flag, the one list that the flags' forwarding, hashing, overriding and
/// validation messages go by.
const FAULT_FLAGS: [FaultFlag; 6] = [
    FaultFlag {
        flag: "--drop",
        slot: |a| &a.drop,
        slot_mut: |a| &mut a.drop,
        field: |f| &mut f.drop,
        field_name: "drop",
    },
    FaultFlag {
        flag: "--drop-burst",
        slot: |a| &a.drop_burst,
        slot_mut: |a| &mut a.drop_burst,
        field: |f| &mut f.drop_burst,
        field_name: "drop_burst",
    },
    FaultFlag {
        flag: "--latency-ms",
        slot: |a| &a.latency_ms,
        slot_mut: |a| &mut a.latency_ms,
        field: |f| &mut f.command_latency_ms,
        field_name: "command_latency_ms",
    },
    FaultFlag {
        flag: "--jitter-ms",
        slot: |a| &a.jitter_ms,
        slot_mut: |a| &mut a.jitter_ms,
        field: |f| &mut f.command_jitter_ms,
        field_name: "command_jitter_ms",
    },
    FaultFlag {
        flag: "--position-noise",
        slot: |a| &a.position_noise,
        slot_mut: |a| &mut a.position_noise,
        field: |f| &mut f.position_noise,
        field_name: "position_noise",
    },
    FaultFlag {
        flag: "--lidar-noise",
        slot: |a| &a.lidar_noise,
        slot_mut: |a| &mut a.lidar_noise,
        field: |f| &mut f.lidar_noise,
        field_name: "lidar_noise",
    },
];

impl ScenarioArgs {
    /// Flags for one run without faults.
    pub fn new(
        scenario: &str,
        robots: Option<usize>,
        obstacles: Option<usize>,
        seed: u64,
        steps: Option<u64>,
        policy: &str,
    ) -> Self {
        ScenarioArgs {
            scenario: scenario.into(),
            robots,
            obstacles,
            seed,
            steps,
            policy: policy.into(),
            drop: None,
            drop_burst: None,
            latency_ms: None,
            jitter_ms: None,
            position_noise: None,
            lidar_noise: None,
        }
    }

    /// Fingerprint of everything that determines a run's trajectory, so an agent started
    /// with other settings than its world refuses to run instead of silently diverging.
    pub fn config_hash(&self) -> Result<u32> {
        let text = Scenario::load(&self.scenario).map(|s| format!("{s:?}"))?;
        let key = format!(
            "{text}|{:?}|{:?}|{}|{:?}|{}|{:?}",
            self.robots,
            self.obstacles,
            self.seed,
            self.steps,
            self.policy,
            self.fault_flags()
        );
        // FNV-1a 32.
        Ok(key.bytes().fold(0x811c_9dc5u32, |h, b| {
            (h ^ b as u32).wrapping_mul(0x0100_0193)
        }))
    }

    /// The same flags, to hand to a child process.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = vec![
            "--scenario".into(),
            self.scenario.clone(),
            "--seed".into(),
            self.seed.to_string(),
        ];
        a.extend(["--policy".into(), self.policy.clone()]);
        for (flag, v) in [("--robots", self.robots), ("--obstacles", self.obstacles)] {
            if let Some(v) = v {
                a.extend([flag.into(), v.to_string()]);
            }
        }
        if let Some(s) = self.steps {
            a.extend(["--steps".into(), s.to_string()]);
        }
        for (flag, v) in self.fault_flags() {
            if let Some(v) = v {
                a.extend([flag.to_string(), v.to_string()]);
            }
        }
        a
    }

    /// The fault flags that are set, by name without dashes (`drop`, `drop-burst`, …).
    pub fn fault_values(&self) -> std::collections::BTreeMap<String, f32> {
        self.fault_flags()
            .iter()
            .filter_map(|(f, v)| v.map(|v| (f[2..].to_string(), v)))
            .collect()
    }

    /// Set the fault flags from [`Self::fault_values`]'s map (unknown names are errors).
    pub fn set_fault_values(&mut self, m: &std::collections::BTreeMap<String, f32>) -> Result<()> {
        for (k, &v) in m {
            let Some(flag) = FAULT_FLAGS.iter().find(|f| f.flag[2..] == *k) else {
                anyhow::bail!("unknown fault flag `{k}`");
            };
            *(flag.slot_mut)(self) = Some(v);
        }
        Ok(())
    }

    fn fault_flags(&self) -> [(&'static str, Option<f32>); 6] {
        FAULT_FLAGS.map(|f| (f.flag, *(f.slot)(self)))
    }

    /// The scenario with the overrides applied; errors name the file, field or flag.
    pub fn scenario(&self) -> Result<Scenario> {
        let mut s = Scenario::load(&self.scenario)?;
        s.apply(&Overrides {
            robots: self.robots,
            obstacles: self.obstacles,
            steps: self.steps,
        })
        .map_err(|e| anyhow!(e))?;
        s.resolve(self.seed)
            .map_err(|e| anyhow!("{}: {e}", self.scenario))?;
        for f in &FAULT_FLAGS {
            if let Some(v) = *(f.slot)(self) {
                *(f.field)(&mut s.faults) = v;
            }
        }
        let robots = s.robots();
        s.faults.validate(robots).map_err(|e| {
            // Name the flag where one set the field.
            let field = e.field();
            let flag = FAULT_FLAGS
                .iter()
                .find(|f| (f.slot)(self).is_some() && f.field_name == field)
                .map(|f| f.flag);
            match flag {
                Some(flag) => anyhow!("{flag}: {e}"),
                None => anyhow!("{}: {e}", self.scenario),
            }
        })?;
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
    /// Record every step (frame, commands, distributions) to this MCAP file.
    #[arg(long, value_name = "FILE")]
    pub record: Option<std::path::PathBuf>,
}

/// The result of a run, in-process or through the swarm runtime.
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct RunReport {
    pub scenario: String,
    pub robots: usize,
    pub obstacles: usize,
    pub steps: u64,
    pub seed: u64,
    pub policy: String,
    pub success_rate: f64,
    pub order: f64,
    pub tracking: f64,
    pub final_order: f64,
    pub final_tracking: f64,
    pub collisions: u64,
    #[serde(default)]
    pub obstacle_collisions: u64,
    #[serde(default)]
    pub robot_collisions: u64,
    pub min_distance: Option<f64>,
    pub clusters: usize,
    pub control_effort: f64,
    pub trajectory_hash: String,
    /// In-process runs: mean decision time per robot.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub decide_us_per_robot: Option<f64>,
    pub wall_s: f64,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub transport: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub mode: Option<String>,
    /// Swarm runs: time until every agent was connected.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub startup_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub latency_us: Option<serde_json::Value>,
    /// Swarm runs: robots whose agent stopped answering (`[{"robot":..,"step":..}]`).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub failed_robots: Option<serde_json::Value>,
    /// Real-time runs: tick jitter, deadline misses, command age, failsafe braking.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub realtime: Option<serde_json::Value>,
    /// Swarm runs ended early by SIGINT/SIGTERM (at a step boundary).
    #[serde(skip_serializing_if = "std::ops::Not::not", default)]
    pub interrupted: bool,
    /// `launch`: agents restarted after they died (`[{"robot":..,"after_s":..,"status":..}]`).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub restarts: Option<serde_json::Value>,
}

impl RunReport {
    /// The metrics part, from a finished world.
    pub fn from_world(scenario: &Scenario, args: &ScenarioArgs, w: &World, wall: Duration) -> Self {
        let m = w.metrics();
        RunReport {
            scenario: scenario.name.clone(),
            robots: m.robots,
            obstacles: w.scene().obstacles.len(),
            steps: m.steps,
            seed: args.seed,
            policy: args.policy.clone(),
            success_rate: m.success_rate,
            order: m.order,
            tracking: m.tracking,
            final_order: m.final_order,
            final_tracking: m.final_tracking,
            collisions: m.collisions,
            obstacle_collisions: m.obstacle_collisions,
            robot_collisions: m.robot_collisions,
            min_distance: m.min_distance,
            clusters: m.clusters,
            control_effort: m.control_effort,
            trajectory_hash: w.trajectory_hash().hex(),
            decide_us_per_robot: None,
            wall_s: wall.as_secs_f64(),
            transport: None,
            mode: None,
            startup_s: None,
            latency_us: None,
            realtime: None,
            failed_robots: None,
            interrupted: false,
            restarts: None,
        }
    }

    /// `--json`: one object on stdout; otherwise the readable summary.
    pub fn print(&self, json: bool) -> Result<()> {
        if json {
            println!("{}", serde_json::to_string(self)?);
        } else {
            print_summary(self);
        }
        Ok(())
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

/// One in-process episode of `a`, calling `on_step` after every control step. Errors name
/// the scenario file/field or the `--policy`.
pub fn run_episode(a: &ScenarioArgs, on_step: &dyn Fn()) -> Result<RunReport> {
    run_episode_recorded(a, None, on_step)
}

/// [`run_episode`], recording every step to `record` if given.
fn run_episode_recorded(
    a: &ScenarioArgs,
    record: Option<&Path>,
    on_step: &dyn Fn(),
) -> Result<RunReport> {
    let scenario = a.scenario()?;
    let world = scenario.build(a.seed)?;
    let mut rollout = Rollout::with_faults(world, &a.policy, a.seed, &scenario.faults)
        .map_err(|e| anyhow!("--policy: {e}"))?;
    let mut rec = match record {
        Some(p) => Some(crate::replay::recorder(
            p,
            a,
            "run",
            "in-process",
            rollout.world(),
            scenario.steps,
            None,
        )?),
        None => None,
    };
    let hash = if rec.is_some() { a.config_hash()? } else { 0 };
    tracing::info!(scenario = %scenario.name, robots = scenario.robots(), seed = a.seed, "episode");
    let start = Instant::now();
    for _ in 0..scenario.steps {
        if let Some(r) = rec.as_mut() {
            let w = rollout.world();
            r.frame(&header(w, w.step_index(), hash, false), &w.view());
        }
        rollout.step();
        if let Some(r) = rec.as_mut() {
            record_decisions(r, &rollout)?;
        }
        on_step();
    }
    if let Some(r) = rec {
        r.finish().map_err(|e| anyhow!(e))?;
    }
    let mut report = RunReport::from_world(&scenario, a, rollout.world(), start.elapsed());
    report.decide_us_per_robot = Some(rollout.mean_decide_time().as_secs_f64() * 1e6);
    Ok(report)
}

/// The commands and distributions of the step `rollout` has just made, as agents send them
/// (no transport, so no stamps).
fn record_decisions(r: &mut Recorder, rollout: &Rollout) -> Result<()> {
    let step = rollout.world().step_index() - 1;
    let now = monotonic_ns();
    let decided = rollout.accelerations().iter().zip(rollout.distributions());
    for (i, (a, d)) in decided.enumerate() {
        // A killed robot has no agent: no command, no distribution (as a launch records).
        let Some(d) = d else { continue };
        let robot = i as u32;
        let version = MSG_VERSION;
        let accel = (*a).into();
        r.command(
            &Command {
                version,
                robot,
                step,
                accel,
                ..Default::default()
            },
            now,
        );
        r.dist(
            &DistMsg {
                version,
                robot,
                step,
                stamp_ns: 0,
                probs: *d,
            },
            now,
        );
    }
    r.end_step().map_err(|e| anyhow!(e))
}

pub fn run(args: RunArgs) -> Result<()> {
    let a = &args.scenario;
    let bar = step_bar("run", a.scenario()?.steps);
    let report = run_episode_recorded(a, args.record.as_deref(), &|| bar.inc(1))?;
    bar.finish_and_clear();
    report.print(args.json)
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
        println!("  latency (µs)      p50      p90      p99    p99.9      max");
        for stage in ["to_agent", "decide", "to_world", "step"] {
            let s = &lat[stage];
            let f = |k: &str| s[k].as_f64().unwrap_or(f64::NAN);
            println!(
                "    {stage:<10} {:>9.1}{:>9.1}{:>9.1}{:>9.1}{:>9.1}",
                f("p50"),
                f("p90"),
                f("p99"),
                f("p999"),
                f("max")
            );
        }
    }
    if let Some(rt) = &r.realtime {
        let p = |k: &str, q: &str| rt[k][q].as_f64().unwrap_or(f64::NAN);
        println!(
            "  real time         {} ticks at {} Hz, {} deadline misses, {} commands, {} failsafe robot-ticks",
            rt["ticks"], rt["rate_hz"], rt["deadline_misses"], rt["commands"], rt["failsafe_robot_ticks"]
        );
        println!("    (µs)              p50      p99      max");
        for (k, label) in [
            ("tick_jitter_us", "tick jitter"),
            ("tick_work_us", "tick work"),
            ("command_age_us", "command age"),
            ("to_world_us", "to world"),
            ("command_interval_us", "cmd interval"),
        ] {
            println!(
                "    {label:<14}{:>9.1}{:>9.1}{:>9.1}",
                p(k, "p50"),
                p(k, "p99"),
                p(k, "max")
            );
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
            "  interrupted       ended early at step {} (SIGINT/SIGTERM)",
            r.steps
        );
    }
    if let Some(s) = r.startup_s {
        println!("  startup           {s:.3} s");
    }
    println!("  wall time         {:.3} s", r.wall_s);
    println!("  trajectory hash   {}", r.trajectory_hash);
}
