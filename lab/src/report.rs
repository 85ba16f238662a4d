//! What a run reports, in-process or through the swarm runtime (the object `--json` prints).

use crate::spec::Mode;
use crate::spec::Resolved;
use murmur_runtime::TransportKind;
use murmur_world::World;
use serde::{Deserialize, Serialize};
use std::time::Duration;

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
    /// In-process runs of a shielded policy (`<name>+shield`): decisions the shield replaced.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub shield_interventions: Option<u64>,
    pub wall_s: f64,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub transport: Option<TransportKind>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub mode: Option<Mode>,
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
    /// Swarm runs ended early by a signal (at a step boundary).
    #[serde(skip_serializing_if = "std::ops::Not::not", default)]
    pub interrupted: bool,
    /// Swarm runs with `--rt`: the priority the world's thread got.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub world_priority: Option<murmur_runtime::sched::Priority>,
    /// `launch`: agents restarted after they died (`[{"robot":..,"after_s":..,"status":..}]`).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub restarts: Option<serde_json::Value>,
}

impl RunReport {
    /// The metrics that are not finite numbers, by name (a report never carries a NaN: JSON
    /// would print it as `null`). Validation refuses the scenarios that could give one; this
    /// is the last guard.
    pub fn non_finite(&self) -> Vec<&'static str> {
        [
            ("success_rate", self.success_rate),
            ("order", self.order),
            ("tracking", self.tracking),
            ("final_order", self.final_order),
            ("final_tracking", self.final_tracking),
            ("control_effort", self.control_effort),
            ("min_distance", self.min_distance.unwrap_or(0.0)),
        ]
        .into_iter()
        .filter(|(_, v)| !v.is_finite())
        .map(|(k, _)| k)
        .collect()
    }

    /// The metrics part, from a finished world.
    pub fn from_world(run: &Resolved, w: &World, wall: Duration) -> Self {
        let m = w.metrics();
        RunReport {
            scenario: run.scenario.name.clone(),
            robots: m.robots,
            obstacles: w.scene().obstacles.len(),
            steps: m.steps,
            seed: run.seed,
            policy: run.policy.clone(),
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
            shield_interventions: None,
            wall_s: wall.as_secs_f64(),
            transport: None,
            mode: None,
            startup_s: None,
            latency_us: None,
            realtime: None,
            failed_robots: None,
            interrupted: false,
            world_priority: None,
            restarts: None,
        }
    }
}

/// The readable summary `murmur run` and `murmur launch` print (`--json` prints the report
/// itself).
impl std::fmt::Display for RunReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        let how = match (&r.transport, &r.mode) {
            (Some(t), Some(m)) => format!("murmur launch ({t}, {m})"),
            _ => "murmur run".to_string(),
        };
        writeln!(
            f,
            "{how}: {} — {} robots, {} obstacles, {} steps, seed {}, policy {}",
            r.scenario, r.robots, r.obstacles, r.steps, r.seed, r.policy
        )?;
        writeln!(f, "  success rate Φs   {:.3}", r.success_rate)?;
        writeln!(
            f,
            "  order Φo          {:.3} (final {:.3})",
            r.order, r.final_order
        )?;
        writeln!(
            f,
            "  tracking Φt       {:.3} m (final {:.3} m)",
            r.tracking, r.final_tracking
        )?;
        writeln!(
            f,
            "  collisions        {} ({} with obstacles, {} robot-robot)",
            r.collisions, r.obstacle_collisions, r.robot_collisions
        )?;
        match r.min_distance {
            Some(d) => writeln!(f, "  min distance      {d:.3} m")?,
            None => writeln!(
                f,
                "  min distance      - (no two robots came within sensing range)"
            )?,
        }
        writeln!(f, "  clusters          {}", r.clusters)?;
        writeln!(f, "  control effort    {:.3} m/s²", r.control_effort)?;
        if let Some(d) = r.decide_us_per_robot {
            writeln!(f, "  decide            {d:.2} µs per robot")?;
        }
        if let Some(n) = r.shield_interventions {
            let decisions = (r.robots as u64 * r.steps).max(1);
            writeln!(
                f,
                "  shield            {n} decisions replaced ({:.2} % of them)",
                100.0 * n as f64 / decisions as f64
            )?;
        }
        if let Some(lat) = &r.latency_us {
            writeln!(
                f,
                "  latency (µs)  {}",
                columns(&["p50", "p90", "p99", "p99.9", "max"].map(String::from))
            )?;
            for stage in ["to_agent", "decide", "to_world", "step"] {
                let s = &lat[stage];
                let row = ["p50", "p90", "p99", "p999", "max"].map(|k| number(&s[k]));
                writeln!(f, "    {stage:<12}{}", columns(&row))?;
            }
        }
        if let Some(rt) = &r.realtime {
            writeln!(
            f,
            "  real time         {} ticks at {} Hz, {} deadline misses, {} commands, {} failsafe robot-ticks",
            rt["ticks"], rt["rate_hz"], rt["deadline_misses"], rt["commands"], rt["failsafe_robot_ticks"]
        )?;
            writeln!(
                f,
                "    (µs)        {}",
                columns(&["p50", "p99", "max"].map(String::from))
            )?;
            for (k, label) in [
                ("tick_jitter_us", "tick jitter"),
                ("tick_work_us", "tick work"),
                ("command_age_us", "command age"),
                ("to_world_us", "to world"),
                ("command_interval_us", "cmd interval"),
            ] {
                let row = ["p50", "p99", "max"].map(|q| number(&rt[k][q]));
                writeln!(f, "    {label:<12}{}", columns(&row))?;
            }
        }
        if let Some(failed) = r
            .failed_robots
            .as_ref()
            .and_then(|f| f.as_array())
            .filter(|f| !f.is_empty())
        {
            let list: Vec<String> = failed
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
            writeln!(
                f,
                "  failed            {}",
                list.join("\n                    ")
            )?;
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
            writeln!(f, "  restarted         {}", list.join(", "))?;
        }
        if r.interrupted {
            writeln!(
                f,
                "  interrupted       ended early at step {} (a signal, or q in --top)",
                r.steps
            )?;
        }
        if let Some(s) = r.startup_s {
            writeln!(f, "  startup           {s:.3} s")?;
        }
        writeln!(f, "  wall time         {:.3} s", r.wall_s)?;
        writeln!(f, "  trajectory hash   {}", r.trajectory_hash)
    }
}

/// A latency number as the tables print it (one decimal; `-` where the report has none).
fn number(v: &serde_json::Value) -> String {
    v.as_f64().map_or_else(|| "-".into(), |x| format!("{x:.1}"))
}

/// Right-aligned columns, 9 wide, and never run together: a wider value keeps one space.
fn columns(cells: &[String]) -> String {
    cells.iter().map(|c| format!(" {c:>9}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nan_metric_is_named() {
        let spec = crate::RunSpec::new("paper-grid").robots(3).steps(2);
        let run = spec.resolve().unwrap();
        let w = run.scenario.build(run.seed).unwrap();
        let mut r = RunReport::from_world(&run, &w, Duration::ZERO);
        assert!(r.non_finite().is_empty(), "{:?}", r.non_finite());
        r.tracking = f64::NAN;
        r.min_distance = Some(f64::INFINITY);
        assert_eq!(r.non_finite(), ["tracking", "min_distance"]);
    }
}
