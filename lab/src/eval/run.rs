//! [`evaluate`]: the paper's evaluation (§V) — every policy on a grid of scenarios and seeds,
//! one in-process episode per (policy, cell, seed), episodes in parallel; its CSV, summary
//! (Markdown and JSON) and figures written to the output directory.
//!
//! Each episode is one single-threaded [`murmur_policies::Rollout`] (through
//! [`run_episode`]); rayon only distributes whole episodes, so every number except the
//! timing columns is independent of the thread count.

use super::{
    calibrate, csv_row, parse_policy_list, run_episodes, summarize, weights_label, CellSummary,
    EvalSummary, Stat, Suite, EPISODES_HEADER,
};
use super::{study, Evaluated, Evaluation, Progress};
use crate::error::{fail, Context, Result};
use crate::figure::{self as plot, BarPanel, Curve, Line, LinePanel};
use crate::RunSpec;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

/// Run the evaluation `args` describes; `progress` hears of the plan and of every episode.
pub fn evaluate(args: &Evaluation, progress: &dyn Progress) -> Result<Evaluated> {
    let suite = args.suite;
    let seeds = match args.seeds {
        Some(0) => fail!("--seeds must be at least 1, got 0"),
        Some(k) if k > 100_000 => fail!("--seeds must be at most 100000, got {k}"),
        Some(k) => k,
        None if args.quick => 2,
        None => suite.default_seeds(),
    };
    if args.first_seed.checked_add(seeds).is_none() {
        fail!(
            "--first-seed {} + --seeds {seeds} overflows",
            args.first_seed
        );
    }
    let steps = args.steps.or(args.quick.then_some(60));
    if steps == Some(0) {
        fail!("--steps must be at least 1, got 0");
    }
    if args.runs.is_some() && suite != Suite::Ablation {
        fail!("--runs is only for --suite ablation");
    }
    if suite == Suite::Faults {
        return super::faults::run(args, seeds, steps, progress);
    }
    if args.curves.is_some() && suite != Suite::Ablation {
        fail!("--curves is only for --suite ablation");
    }
    if args.runs.is_some() && (args.policies.is_some() || args.curves.is_some()) {
        fail!("--runs names the policies and curves itself: drop --policies and --curves");
    }
    let study = args.runs.as_deref().map(study::parse_runs).transpose()?;
    let curves = match &args.curves {
        Some(list) => list
            .split(',')
            .map(|p| Curve::load(&weights_label(p.trim()), Path::new(p.trim())))
            .collect::<Result<Vec<_>>>()
            .context("--curves")?,
        None => Vec::new(),
    };
    let list = match &study {
        Some(variants) => study::policy_list(variants),
        None => args
            .policies
            .clone()
            .unwrap_or_else(|| suite.default_policies()),
    };
    let policies = parse_policy_list(&list, suite.scenario())?;
    let cells = suite.cells();
    let jobs: Vec<(usize, RunSpec)> = policies
        .iter()
        .enumerate()
        .flat_map(|(k, p)| {
            cells.iter().flat_map(move |&(r, o)| {
                (args.first_seed..args.first_seed + seeds)
                    .map(move |seed| (k, suite.spec(r, o, seed, steps, &p.spec)))
            })
        })
        .collect();
    // Fail on a bad scenario override (e.g. --steps out of range) before any work.
    let episode_steps = jobs[0].1.resolve()?.scenario.steps;

    let cost = calibrate(suite, &policies, steps)?;
    let threads = rayon::current_num_threads();
    let job_cost: Vec<f64> = jobs
        .iter()
        .map(|(k, s)| Ok(cost[*k] * (s.resolve()?.robots() as u64 * episode_steps) as f64))
        .collect::<Result<_>>()?;
    let estimated_s = job_cost.iter().sum::<f64>() / threads as f64;
    let plan = format!(
        "suite {} — {} episodes ({} policies × {} cells × {seeds} seeds from {}), \
         {episode_steps} steps; estimated {} on {threads} threads",
        suite.name(),
        jobs.len(),
        policies.len(),
        cells.len(),
        args.first_seed,
        duration(estimated_s)
    );
    progress.start("eval", "episodes", &plan, jobs.len() as u64);
    let start = Instant::now();
    let labelled: Vec<(String, RunSpec)> = jobs
        .iter()
        .map(|(k, s)| (policies[*k].label.clone(), s.clone()))
        .collect();
    let reports = run_episodes(&labelled, &job_cost, &|| progress.tick())?;
    progress.finish();
    let wall_s = start.elapsed().as_secs_f64();
    let labels: Vec<String> = policies.iter().map(|p| p.label.clone()).collect();
    let summary = summarize(&labels, &reports);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("--out: creating {}", args.out.display()))?;
    let mut files = vec!["episodes.csv".to_string(), "summary.md".into()];
    let mut csv = format!("{EPISODES_HEADER}\n");
    for r in &reports {
        csv.push_str(&csv_row(r));
        csv.push('\n');
    }
    write(&args.out, "episodes.csv", &csv)?;
    files.extend(plots(&args.out, &labels, &summary.0)?);
    if !curves.is_empty() {
        plot::learning_curves(&args.out.join("curves.png"), &curves)?;
        files.push("curves.png".into());
    }
    if let Some(variants) = &study {
        files.extend(study::write_curves(&args.out, variants)?);
    }
    files.push("summary.json".into());
    let out = EvalSummary {
        suite: suite.name().into(),
        scenario: suite.scenario().into(),
        steps: episode_steps,
        seeds,
        first_seed: args.first_seed,
        episodes: reports.len(),
        threads,
        wall_s,
        estimated_s,
        out: args.out.display().to_string(),
        files,
        cells: summary.0,
        policies: summary.1,
    };
    let mut md = markdown(&out);
    if let Some(variants) = &study {
        md.push_str(&study::markdown(variants, &reports));
    }
    write(&args.out, "summary.md", &md)?;
    let json = serde_json::to_string(&out)?;
    write(&args.out, "summary.json", &json)?;
    Ok(Evaluated {
        json,
        markdown: md,
        files: out.files,
        out: args.out.clone(),
    })
}

fn duration(s: f64) -> String {
    if s < 120.0 {
        format!("{s:.0} s")
    } else {
        format!("{:.1} min", s / 60.0)
    }
}

fn write(dir: &Path, name: &str, text: &str) -> Result<()> {
    let p = dir.join(name);
    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
}

fn markdown(s: &EvalSummary) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# murmur eval — suite `{}`\n", s.suite);
    let _ = writeln!(
        md,
        "Scenario `{}`, {} steps per episode, seeds {}..={} ({} per cell), {} episodes on {} \
         threads in {:.0} s.\n",
        s.scenario,
        s.steps,
        s.first_seed,
        s.first_seed + s.seeds - 1,
        s.seeds,
        s.episodes,
        s.threads,
        s.wall_s
    );
    let _ = writeln!(
        md,
        "Mean ± sample standard deviation over seeds. Φo: order (1 = aligned velocities); \
         Φt: tracking distance to the desired position (m, lower is better); Φs: success rate \
         (fraction of robots that never collided); collisions: contact onsets per episode; \
         decide: mean wall time of one robot's decision (µs; depends on the machine and its \
         load).\n"
    );
    let _ = writeln!(
        md,
        "| robots | obstacles | policy | Φo | Φt (m) | Φs | collisions | decide (µs/robot) |"
    );
    let _ = writeln!(md, "|---:|---:|---|---|---|---|---|---:|");
    let mut cells: Vec<&CellSummary> = s.cells.iter().collect();
    cells.sort_by_key(|c| (c.robots, c.obstacles));
    for c in cells {
        let (r, o) = (c.robots.unwrap_or(0), c.obstacles.unwrap_or(0));
        let _ = writeln!(md, "| {r} | {o} | {} | {} |", c.policy, c.metric_columns());
    }
    let _ = writeln!(md, "\nOver all cells:\n");
    let _ = writeln!(
        md,
        "| policy | episodes | Φo | Φt (m) | Φs | collisions | decide (µs/robot) |"
    );
    let _ = writeln!(md, "|---|---:|---|---|---|---|---:|");
    for c in &s.policies {
        let _ = writeln!(
            md,
            "| {} | {} | {} |",
            c.policy,
            c.episodes,
            c.metric_columns()
        );
    }
    md
}

/// metrics.png (Fig. "metrics": Φo, Φt, Φs per cell, grouped by policy) and, with more than
/// one robot count, computation.png (Fig. "computation": decision time per robot vs robots).
fn plots(out: &Path, labels: &[String], cells: &[CellSummary]) -> Result<Vec<String>> {
    let mut keys: Vec<(usize, usize)> = cells
        .iter()
        .map(|c| (c.robots.unwrap_or(0), c.obstacles.unwrap_or(0)))
        .collect();
    keys.sort();
    keys.dedup();
    let find = |l: &str, k: (usize, usize)| {
        cells
            .iter()
            .find(|c| c.policy == l && (c.robots, c.obstacles) == (Some(k.0), Some(k.1)))
    };
    let values = |f: fn(&CellSummary) -> Stat| -> Vec<Vec<(f64, f64)>> {
        keys.iter()
            .map(|&k| {
                labels
                    .iter()
                    .map(|l| find(l, k).map_or((f64::NAN, 0.0), |c| (f(c).mean, f(c).std)))
                    .collect()
            })
            .collect()
    };
    let groups: Vec<String> = keys.iter().map(|(r, o)| format!("{r} × {o}")).collect();
    plot::grouped_bars(
        &out.join("metrics.png"),
        "robots × obstacles",
        &groups,
        labels,
        &[
            BarPanel {
                title: "(a) order Φo",
                y_label: "Φo",
                values: values(|c| c.order),
            },
            BarPanel {
                title: "(b) tracking distance Φt",
                y_label: "Φt (m)",
                values: values(|c| c.tracking),
            },
            BarPanel {
                title: "(c) success rate Φs",
                y_label: "Φs",
                values: values(|c| c.success_rate),
            },
        ],
    )?;
    let mut files = vec!["metrics.png".to_string()];
    let mut robots: Vec<usize> = keys.iter().map(|k| k.0).collect();
    robots.dedup();
    if robots.len() > 1 {
        let lines = labels
            .iter()
            .map(|l| Line {
                label: l.clone(),
                band: Vec::new(),
                points: robots
                    .iter()
                    .map(|&n| {
                        let t = cells
                            .iter()
                            .filter(|c| &c.policy == l && c.robots == Some(n))
                            .map(|c| c.decide_us_per_robot.mean);
                        let v: Vec<f64> = t.collect();
                        (n as f64, v.iter().sum::<f64>() / v.len() as f64)
                    })
                    .collect(),
            })
            .collect();
        plot::line_panels(
            &out.join("computation.png"),
            "robots",
            &[LinePanel {
                title: "mean decision time per robot",
                y_label: "µs per robot-decision (log)",
                log_y: true,
                lines,
            }],
        )?;
        files.push("computation.png".into());
    }
    Ok(files)
}
