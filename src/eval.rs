//! `murmur eval`: the paper's evaluation (§V) — every policy on a grid of scenarios and
//! seeds, one in-process episode per (policy, cell, seed), episodes in parallel.
//!
//! Each episode is one single-threaded [`murmur_policies::Rollout`] (through
//! [`run_episode`]); rayon only distributes whole episodes, so every number except the
//! timing columns is independent of the thread count.

use crate::plot::{self, BarPanel, Curve, Line, LinePanel};
use crate::run::{progress_bar, run_episode, RunReport, ScenarioArgs};
use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use murmur_policies::{make, POLICY_NAMES};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// paper (robots {10,30,50} × obstacles {10,30,50} on paper-grid), crossing (two flocks
    /// of 100), course (the real-world course), ablation (paper grid, learned policies, and
    /// learning curves from --curves), faults (paper-grid 30×30 against lost cycles and
    /// added latency), encounter (2–4 flocks of random sizes, headings and speeds meet; a new
    /// layout per seed).
    #[arg(long, default_value = "paper")]
    pub suite: String,
    /// Seeds per cell (default 10 for paper and ablation, 5 for faults, 3 for crossing and
    /// course, 20 for encounter, 2 with --quick).
    #[arg(long)]
    pub seeds: Option<u64>,
    /// The first episode seed; a cell runs seeds first..first+K. Training uses the `train`
    /// scenario, so these episodes are never ones it saw.
    #[arg(long, default_value_t = 1000)]
    pub first_seed: u64,
    /// Comma-separated policies: names, paths to .safetensors weights, or LABEL=PATH
    /// (e.g. mine=runs/x/policy.safetensors). Default: every built-in policy (ablation: ppo-aa
    /// and ppo).
    #[arg(long)]
    pub policies: Option<String>,
    /// Episode length in control steps (default: the scenario's; 60 with --quick).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Output directory.
    #[arg(long, default_value = "eval-out")]
    pub out: PathBuf,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// CI-sized: 60 steps and 2 seeds unless --steps/--seeds say otherwise.
    #[arg(long)]
    pub quick: bool,
    /// Ablation: training curves (curve.csv from murmur train), comma-separated, plotted in curves.png.
    #[arg(long)]
    pub curves: Option<String>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Suite {
    Paper,
    Crossing,
    Course,
    Ablation,
    Faults,
    Encounter,
}

const SUITES: &str = "paper, crossing, course, ablation, faults, encounter";
const GRID: [usize; 3] = [10, 30, 50];

impl Suite {
    fn parse(s: &str) -> Result<Self> {
        Ok(match s {
            "paper" => Suite::Paper,
            "crossing" => Suite::Crossing,
            "course" => Suite::Course,
            "ablation" => Suite::Ablation,
            "faults" => Suite::Faults,
            "encounter" => Suite::Encounter,
            other => bail!("--suite: unknown suite `{other}` (known: {SUITES})"),
        })
    }

    fn name(self) -> &'static str {
        match self {
            Suite::Paper => "paper",
            Suite::Crossing => "crossing",
            Suite::Course => "course",
            Suite::Ablation => "ablation",
            Suite::Faults => "faults",
            Suite::Encounter => "encounter",
        }
    }

    fn scenario(self) -> &'static str {
        match self {
            Suite::Paper | Suite::Ablation | Suite::Faults => "paper-grid",
            Suite::Crossing => "crossing",
            Suite::Course => "course",
            Suite::Encounter => "encounter",
        }
    }

    /// (robots per flock, random obstacles) of every cell; `None` keeps the scenario's.
    fn cells(self) -> Vec<(Option<usize>, Option<usize>)> {
        match self {
            Suite::Paper | Suite::Ablation => GRID
                .iter()
                .flat_map(|&r| GRID.iter().map(move |&o| (Some(r), Some(o))))
                .collect(),
            Suite::Crossing | Suite::Course | Suite::Faults | Suite::Encounter => {
                vec![(None, None)]
            }
        }
    }

    fn default_seeds(self) -> u64 {
        match self {
            Suite::Paper | Suite::Ablation => 10,
            Suite::Crossing | Suite::Course => 3,
            Suite::Faults => 5,
            Suite::Encounter => 20,
        }
    }

    fn default_policies(self) -> String {
        match self {
            Suite::Ablation => "ppo-aa,ppo".into(),
            _ => POLICY_NAMES.join(","),
        }
    }
}

/// A policy under evaluation: the name it is reported under and what [`make`] builds.
#[derive(Clone, Debug)]
pub(crate) struct PolicySpec {
    pub label: String,
    pub spec: String,
}

/// The label of a weights or curve path: its file stem, or the run directory for
/// `…/policy.safetensors` and `…/curve.csv`.
fn weights_label(path: &str) -> String {
    let p = Path::new(path);
    let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or(path);
    match p
        .parent()
        .and_then(|d| d.file_name())
        .and_then(|d| d.to_str())
    {
        Some(dir) if stem == "policy" || stem == "curve" => dir.to_string(),
        _ => stem.to_string(),
    }
}

fn parse_policies(list: &str, suite: Suite) -> Result<Vec<PolicySpec>> {
    parse_policy_list(list, suite.scenario())
}

/// `--policies` of an evaluation on `scenario`: labels and specs, each checked to build.
pub(crate) fn parse_policy_list(list: &str, scenario: &str) -> Result<Vec<PolicySpec>> {
    let params = *ScenarioArgs::new(scenario, None, None, 1, Some(1), "")
        .scenario()?
        .build(1)?
        .params();
    let mut out: Vec<PolicySpec> = Vec::new();
    for item in list.split(',').map(str::trim) {
        if item.is_empty() {
            bail!("--policies: empty entry in `{list}`");
        }
        let (label, spec) = match item.split_once('=') {
            Some((l, p)) if !l.trim().is_empty() => (l.trim().to_string(), p.trim().to_string()),
            Some(_) => bail!("--policies: `{item}` has no label before `=`"),
            None if item.ends_with(".safetensors") => (weights_label(item), item.to_string()),
            None => (item.to_string(), item.to_string()),
        };
        make(&spec, &params).map_err(|e| anyhow!("--policies: {e}"))?;
        if out.iter().any(|p| p.label == label) {
            bail!("--policies: `{label}` is listed twice");
        }
        out.push(PolicySpec { label, spec });
    }
    Ok(out)
}

/// One episode to run.
struct Job {
    policy: usize,
    args: ScenarioArgs,
}

/// Columns of `episodes.csv`; `decide_us_per_robot` is the only timing column.
pub const EPISODES_HEADER: &str = "policy,robots,obstacles,seed,steps,success_rate,order,\
tracking,final_order,final_tracking,collisions,obstacle_collisions,robot_collisions,\
min_distance,clusters,control_effort,decide_us_per_robot,trajectory_hash";

fn csv_row(r: &RunReport) -> String {
    let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        r.policy,
        r.robots,
        r.obstacles,
        r.seed,
        r.steps,
        r.success_rate,
        r.order,
        r.tracking,
        r.final_order,
        r.final_tracking,
        r.collisions,
        r.obstacle_collisions,
        r.robot_collisions,
        opt(r.min_distance),
        r.clusters,
        r.control_effort,
        opt(r.decide_us_per_robot),
        r.trajectory_hash
    )
}

/// Mean and sample standard deviation (0 for a single value).
#[derive(Serialize, Clone, Copy, Debug)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
}

impl Stat {
    fn of(v: impl Iterator<Item = f64>) -> Self {
        let v: Vec<f64> = v.collect();
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = if v.len() > 1 {
            v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        Stat {
            mean,
            std: var.sqrt(),
        }
    }

    fn pm(&self, digits: usize) -> String {
        format!("{:.d$} ± {:.d$}", self.mean, self.std, d = digits)
    }
}

/// Φo, Φt, Φs and the rest over the seeds of one (policy, cell), or of a policy overall.
#[derive(Serialize, Debug)]
pub struct CellSummary {
    pub policy: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robots: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub obstacles: Option<usize>,
    pub episodes: usize,
    pub order: Stat,
    pub tracking: Stat,
    pub success_rate: Stat,
    pub collisions: Stat,
    pub decide_us_per_robot: Stat,
}

impl CellSummary {
    /// `Φo | Φt | Φs | collisions | decide` of a summary.md table row.
    fn metric_columns(&self) -> String {
        format!(
            "{} | {} | {} | {} | {:.1}",
            self.order.pm(3),
            self.tracking.pm(2),
            self.success_rate.pm(3),
            self.collisions.pm(1),
            self.decide_us_per_robot.mean
        )
    }

    fn of(policy: &str, cell: Option<(usize, usize)>, rs: &[&RunReport]) -> Self {
        let s = |f: fn(&RunReport) -> f64| Stat::of(rs.iter().map(|r| f(r)));
        CellSummary {
            policy: policy.to_string(),
            robots: cell.map(|c| c.0),
            obstacles: cell.map(|c| c.1),
            episodes: rs.len(),
            order: s(|r| r.order),
            tracking: s(|r| r.tracking),
            success_rate: s(|r| r.success_rate),
            collisions: s(|r| r.collisions as f64),
            decide_us_per_robot: s(|r| r.decide_us_per_robot.unwrap_or(f64::NAN)),
        }
    }
}

/// What `--json` prints (and `summary.json` holds).
#[derive(Serialize, Debug)]
pub struct EvalSummary {
    pub suite: String,
    pub scenario: String,
    pub steps: u64,
    pub seeds: u64,
    pub first_seed: u64,
    pub episodes: usize,
    pub threads: usize,
    pub wall_s: f64,
    pub estimated_s: f64,
    pub out: String,
    pub files: Vec<String>,
    pub cells: Vec<CellSummary>,
    pub policies: Vec<CellSummary>,
}

/// Seconds of one robot-step of each policy on the suite's largest cell, from a 3-step run.
fn calibrate(suite: Suite, policies: &[PolicySpec], steps: Option<u64>) -> Result<Vec<f64>> {
    let &(robots, obstacles) = suite.cells().last().expect("every suite has a cell");
    let steps = Some(steps.unwrap_or(3).min(3));
    policies
        .iter()
        .map(|p| {
            let a = ScenarioArgs::new(suite.scenario(), robots, obstacles, 0, steps, &p.spec);
            let r = run_episode(&a, &|| {})?;
            Ok(r.wall_s / (r.steps.max(1) * r.robots as u64) as f64)
        })
        .collect()
}

pub fn run(args: EvalArgs) -> Result<()> {
    let suite = Suite::parse(&args.suite)?;
    let seeds = match args.seeds {
        Some(0) => bail!("--seeds must be at least 1, got 0"),
        Some(k) if k > 100_000 => bail!("--seeds must be at most 100000, got {k}"),
        Some(k) => k,
        None if args.quick => 2,
        None => suite.default_seeds(),
    };
    if args.first_seed.checked_add(seeds).is_none() {
        bail!(
            "--first-seed {} + --seeds {seeds} overflows",
            args.first_seed
        );
    }
    let steps = args.steps.or(args.quick.then_some(60));
    if steps == Some(0) {
        bail!("--steps must be at least 1, got 0");
    }
    if suite == Suite::Faults {
        return crate::eval_faults::run(&args, seeds, steps);
    }
    if args.curves.is_some() && suite != Suite::Ablation {
        bail!("--curves is only for --suite ablation");
    }
    let curves = match &args.curves {
        Some(list) => list
            .split(',')
            .map(|p| Curve::load(&weights_label(p.trim()), Path::new(p.trim())))
            .collect::<Result<Vec<_>>>()
            .context("--curves")?,
        None => Vec::new(),
    };
    let list = args
        .policies
        .clone()
        .unwrap_or_else(|| suite.default_policies());
    let policies = parse_policies(&list, suite)?;
    let cells = suite.cells();
    let jobs: Vec<Job> = policies
        .iter()
        .enumerate()
        .flat_map(|(k, p)| {
            cells.iter().flat_map(move |&(r, o)| {
                (args.first_seed..args.first_seed + seeds).map(move |seed| Job {
                    policy: k,
                    args: ScenarioArgs::new(suite.scenario(), r, o, seed, steps, &p.spec),
                })
            })
        })
        .collect();
    // Fail on a bad scenario override (e.g. --steps out of range) before any work.
    let episode_steps = jobs[0].args.scenario()?.steps;

    let cost = calibrate(suite, &policies, steps)?;
    let threads = rayon::current_num_threads();
    let robots_of = |j: &Job| -> Result<usize> { Ok(j.args.scenario()?.robots()) };
    let job_cost: Vec<f64> = jobs
        .iter()
        .map(|j| Ok(cost[j.policy] * (robots_of(j)? as u64 * episode_steps) as f64))
        .collect::<Result<_>>()?;
    let estimated_s = job_cost.iter().sum::<f64>() / threads as f64;
    eprintln!(
        "murmur eval: suite {} — {} episodes ({} policies × {} cells × {seeds} seeds from {}), \
         {episode_steps} steps; estimated {} on {threads} threads",
        suite.name(),
        jobs.len(),
        policies.len(),
        cells.len(),
        args.first_seed,
        duration(estimated_s)
    );

    // Longest episodes first, so the last ones to finish are short; results keep job order.
    let mut order: Vec<usize> = (0..jobs.len()).collect();
    order.sort_by(|&a, &b| job_cost[b].total_cmp(&job_cost[a]));
    let bar = progress_bar("eval", "episodes", jobs.len() as u64);
    let start = Instant::now();
    let mut done: Vec<(usize, RunReport)> = order
        .par_iter()
        .map(|&k| {
            let j = &jobs[k];
            let mut r = run_episode(&j.args, &|| {})?;
            r.policy = policies[j.policy].label.clone();
            bar.inc(1);
            Ok((k, r))
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();
    let wall_s = start.elapsed().as_secs_f64();
    done.sort_by_key(|(k, _)| *k);
    let reports: Vec<RunReport> = done.into_iter().map(|(_, r)| r).collect();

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
    let md = markdown(&out);
    write(&args.out, "summary.md", &md)?;
    let json = serde_json::to_string(&out)?;
    write(&args.out, "summary.json", &json)?;
    if args.json {
        println!("{json}");
    } else {
        print!("{md}");
        println!("\nwrote {} in {}", out.files.join(", "), out.out);
    }
    Ok(())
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

/// Per (policy, cell) in policy order then cell order, and per policy over all cells.
fn summarize(labels: &[String], reports: &[RunReport]) -> (Vec<CellSummary>, Vec<CellSummary>) {
    let mut cells = Vec::new();
    let mut overall = Vec::new();
    for l in labels {
        let mine: Vec<&RunReport> = reports.iter().filter(|r| &r.policy == l).collect();
        let mut by_cell: BTreeMap<(usize, usize), Vec<&RunReport>> = BTreeMap::new();
        for r in &mine {
            by_cell.entry((r.robots, r.obstacles)).or_default().push(r);
        }
        for (cell, rs) in by_cell {
            cells.push(CellSummary::of(l, Some(cell), &rs));
        }
        overall.push(CellSummary::of(l, None, &mine));
    }
    (cells, overall)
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
