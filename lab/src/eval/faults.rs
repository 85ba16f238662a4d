//! `murmur eval --suite faults`: success rate, order and minimum distance against the rate of
//! lost control cycles and against added latency, per policy, on `paper-grid` (30 robots, 30
//! obstacles). One in-process episode per (policy, fault level, seed), episodes in parallel;
//! the faults are the seeded model of `murmur_world::faults`, the same one lock-step agents
//! apply.

use super::{
    parse_policy_list, run_episodes, Fault, FaultsSummary, Point, DROPS, FAULTS_HEADER,
    FAULT_POLICIES, LATENCIES,
};
use super::{Evaluated, Evaluation, Progress};
use crate::error::{fail, Context, Result};
use crate::figure::{self as plot, Line, LinePanel};
use crate::{RunReport, RunSpec};
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

pub(super) fn run(
    args: &Evaluation,
    seeds: u64,
    steps: Option<u64>,
    progress: &dyn Progress,
) -> Result<Evaluated> {
    if args.curves.is_some() {
        fail!("--curves is only for --suite ablation");
    }
    let list = args.policies.as_deref().unwrap_or(FAULT_POLICIES);
    let policies = parse_policy_list(list, "paper-grid")?;
    let (robots, obstacles) = if args.quick { (10, 10) } else { (30, 30) };
    let levels = |v: &'static [f32]| if args.quick { &v[..2] } else { v };
    let mut jobs = Vec::new();
    for (k, p) in policies.iter().enumerate() {
        for (fault, values) in [(Fault::Drop, &DROPS[..]), (Fault::Latency, &LATENCIES[..])] {
            for &level in levels(values) {
                for seed in args.first_seed..args.first_seed + seeds {
                    let mut a = RunSpec::new("paper-grid").seed(seed).policy(&p.spec).sized(
                        Some(robots),
                        Some(obstacles),
                        steps,
                    );
                    match fault {
                        Fault::Drop => a.faults.drop = Some(level),
                        Fault::Latency => a.faults.latency_ms = Some(level),
                    }
                    jobs.push((k, fault, level, a));
                }
            }
        }
    }
    let episode_steps = jobs[0].3.resolve()?.scenario.steps;
    let plan = format!(
        "suite faults — {} episodes ({} policies × {} fault levels × {seeds} seeds \
         from {}), paper-grid {robots}×{obstacles}, {episode_steps} steps",
        jobs.len(),
        policies.len(),
        levels(&DROPS).len() + levels(&LATENCIES).len(),
        args.first_seed
    );
    progress.start("eval faults", "episodes", &plan, jobs.len() as u64);
    let start = Instant::now();
    let labelled: Vec<(String, RunSpec)> = jobs
        .iter()
        .map(|(k, _, _, a)| (policies[*k].label.clone(), a.clone()))
        .collect();
    // Every episode costs about the same: in job order.
    let reports = run_episodes(&labelled, &vec![0.0; jobs.len()], &|| progress.tick())?;
    progress.finish();
    let wall_s = start.elapsed().as_secs_f64();

    let mut csv = format!("{FAULTS_HEADER}\n");
    for ((_, fault, level, _), r) in jobs.iter().zip(&reports) {
        let _ = writeln!(
            csv,
            "{},{},{level},{},{},{},{},{},{}",
            r.policy,
            fault.name(),
            r.seed,
            r.success_rate,
            r.order,
            r.tracking,
            r.min_distance.map(|d| d.to_string()).unwrap_or_default(),
            r.collisions
        );
    }
    let mut points: Vec<Point> = Vec::new();
    for p in &policies {
        for (fault, values) in [(Fault::Drop, &DROPS[..]), (Fault::Latency, &LATENCIES[..])] {
            for &level in levels(values) {
                let rs: Vec<&RunReport> = jobs
                    .iter()
                    .zip(&reports)
                    .filter(|((_, f, l, _), r)| *f == fault && *l == level && r.policy == p.label)
                    .map(|(_, r)| r)
                    .collect();
                let mean = |f: &dyn Fn(&RunReport) -> f64| {
                    rs.iter().map(|r| f(r)).sum::<f64>() / rs.len().max(1) as f64
                };
                points.push(Point {
                    policy: p.label.clone(),
                    fault,
                    level,
                    episodes: rs.len(),
                    success_rate: mean(&|r| r.success_rate),
                    order: mean(&|r| r.order),
                    tracking: mean(&|r| r.tracking),
                    min_distance: mean(&|r| r.min_distance.unwrap_or(f64::NAN)),
                });
            }
        }
    }
    let out_dir = &args.out;
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("--out: creating {}", out_dir.display()))?;
    let write = |name: &str, text: &str| {
        let p = out_dir.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
    };
    write("faults.csv", &csv)?;
    let mut files = vec!["faults.csv".to_string()];
    for (fault, file, x_label) in [
        (
            Fault::Drop,
            "faults-drop.png",
            "probability that a control cycle is lost",
        ),
        (
            Fault::Latency,
            "faults-latency.png",
            "added command latency (ms)",
        ),
    ] {
        plot_fault(&out_dir.join(file), x_label, fault, &points)?;
        files.push(file.into());
    }
    files.extend(["summary.md".to_string(), "summary.json".into()]);
    let summary = FaultsSummary {
        suite: "faults",
        scenario: "paper-grid",
        robots,
        obstacles,
        steps: episode_steps,
        seeds,
        first_seed: args.first_seed,
        episodes: reports.len(),
        wall_s,
        out: out_dir.display().to_string(),
        files,
        points,
    };
    let md = markdown(&summary);
    write("summary.md", &md)?;
    let json = serde_json::to_string(&summary)?;
    write("summary.json", &json)?;
    Ok(Evaluated {
        json,
        markdown: md,
        files: summary.files,
        out: args.out.clone(),
    })
}

fn plot_fault(path: &Path, x_label: &str, fault: Fault, points: &[Point]) -> Result<()> {
    let mut labels: Vec<&str> = Vec::new();
    for p in points {
        if !labels.contains(&p.policy.as_str()) {
            labels.push(&p.policy);
        }
    }
    type Metric = fn(&Point) -> f64;
    let panel = |title: &'static str, y_label: &'static str, f: Metric| LinePanel {
        title,
        y_label,
        log_y: false,
        lines: labels
            .iter()
            .map(|l| Line {
                label: l.to_string(),
                band: Vec::new(),
                points: points
                    .iter()
                    .filter(|p| p.fault == fault && p.policy == *l)
                    .map(|p| (p.level as f64, f(p)))
                    .collect(),
            })
            .collect(),
    };
    plot::line_panels(
        path,
        x_label,
        &[
            panel("success rate Φs", "Φs", |p| p.success_rate),
            panel("order Φo", "Φo", |p| p.order),
            panel("minimum distance between robots", "m", |p| p.min_distance),
        ],
    )
}

fn markdown(s: &FaultsSummary) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# murmur eval — suite `faults`\n");
    let _ = writeln!(
        md,
        "Scenario `{}` with {} robots and {} obstacles, {} steps, seeds {}..={} per level, {} \
         episodes in {:.0} s. Faults are seeded per robot (`murmur_world::faults`): `drop` is \
         the probability that a robot's control cycle is lost (it holds its last command); \
         `latency` is added command latency in ms (a decision sees the state that much \
         older, in whole 100 ms steps). Means over seeds.\n",
        s.scenario,
        s.robots,
        s.obstacles,
        s.steps,
        s.first_seed,
        s.first_seed + s.seeds - 1,
        s.episodes,
        s.wall_s
    );
    for fault in [Fault::Drop, Fault::Latency] {
        let _ = writeln!(md, "## {}\n", fault.name());
        let _ = writeln!(
            md,
            "| policy | {} | Φs | Φo | Φt (m) | min distance (m) |",
            fault.name()
        );
        let _ = writeln!(md, "|---|---:|---:|---:|---:|---:|");
        for p in s.points.iter().filter(|p| p.fault == fault) {
            let _ = writeln!(
                md,
                "| {} | {} | {:.3} | {:.3} | {:.2} | {:.3} |",
                p.policy, p.level, p.success_rate, p.order, p.tracking, p.min_distance
            );
        }
        let _ = writeln!(md);
    }
    md
}
