//! The paper's evaluation (§V) as a library: the suites (which scenario, cells, seeds and
//! policies), the episodes run in parallel, their statistics, and [`evaluate`], which runs a
//! whole [`Evaluation`] and writes its CSV, summaries and figures; [`study`] is the
//! credit-assignment study over training runs.
//!
//! Each episode is one single-threaded in-process run ([`crate::run_in_process`]); rayon only
//! distributes whole episodes, so every number except the timing columns is independent of
//! the thread count.

use crate::error::{fail, Error, Result, Setting};
use crate::report::RunReport;
use crate::spec::RunSpec;
use murmur_policies::{make, POLICY_NAMES};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

mod faults;
mod run;
pub mod study;

pub use crate::progress::Progress;
pub use run::evaluate;

/// One evaluation, as `murmur eval` takes it (see its `--help` for each setting).
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub suite: Suite,
    /// Seeds per cell (default: the suite's; 2 with `quick`).
    pub seeds: Option<u64>,
    /// A cell runs seeds `first_seed..first_seed + seeds`.
    pub first_seed: u64,
    /// Comma-separated policies (names, weights paths, LABEL=PATH); default the suite's.
    pub policies: Option<String>,
    /// Episode length (default: the scenario's; 60 with `quick`).
    pub steps: Option<u64>,
    /// Where the CSV, summaries and figures go.
    pub out: PathBuf,
    /// CI-sized: 60 steps and 2 seeds unless `steps`/`seeds` say otherwise.
    pub quick: bool,
    /// Ablation: training curves (`curve.csv` files), comma-separated.
    pub curves: Option<String>,
    /// Ablation: the credit-assignment study's runs (`LABEL=DIR[,DIR...];...`, see [`study`]).
    pub runs: Option<String>,
}

impl Evaluation {
    /// `suite` with its defaults, written to `out`.
    pub fn new(suite: Suite, out: impl Into<PathBuf>) -> Self {
        Evaluation {
            suite,
            seeds: None,
            first_seed: 1000,
            policies: None,
            steps: None,
            out: out.into(),
            quick: false,
            curves: None,
            runs: None,
        }
    }
}

/// What [`evaluate`] wrote.
#[derive(Clone, Debug)]
pub struct Evaluated {
    /// `summary.json` (what `--json` prints).
    pub json: String,
    /// `summary.md`.
    pub markdown: String,
    /// The files written, relative to `out`.
    pub files: Vec<String>,
    pub out: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Suite {
    Paper,
    Crossing,
    Course,
    Ablation,
    Faults,
    Encounter,
}

pub const SUITES: &str = "paper, crossing, course, ablation, faults, encounter";
pub const GRID: [usize; 3] = [10, 30, 50];

impl Suite {
    pub fn parse(s: &str) -> Result<Self> {
        Ok(match s {
            "paper" => Suite::Paper,
            "crossing" => Suite::Crossing,
            "course" => Suite::Course,
            "ablation" => Suite::Ablation,
            "faults" => Suite::Faults,
            "encounter" => Suite::Encounter,
            other => {
                return Err(Error::setting(
                    Setting::Suite,
                    format!("unknown suite `{other}` (known: {SUITES})"),
                ))
            }
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Suite::Paper => "paper",
            Suite::Crossing => "crossing",
            Suite::Course => "course",
            Suite::Ablation => "ablation",
            Suite::Faults => "faults",
            Suite::Encounter => "encounter",
        }
    }

    pub fn scenario(self) -> &'static str {
        match self {
            Suite::Paper | Suite::Ablation | Suite::Faults => "paper-grid",
            Suite::Crossing => "crossing",
            Suite::Course => "course",
            Suite::Encounter => "encounter",
        }
    }

    /// (robots per flock, random obstacles) of every cell; `None` keeps the scenario's.
    pub fn cells(self) -> Vec<(Option<usize>, Option<usize>)> {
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

    pub fn default_seeds(self) -> u64 {
        match self {
            Suite::Paper | Suite::Ablation => 10,
            Suite::Crossing | Suite::Course => 3,
            Suite::Faults => 5,
            Suite::Encounter => 20,
        }
    }

    pub fn default_policies(self) -> String {
        match self {
            Suite::Ablation => "ppo-aa,ppo".into(),
            _ => POLICY_NAMES.join(","),
        }
    }
}

/// A policy under evaluation: the name it is reported under and what [`make`] builds.
#[derive(Clone, Debug)]
pub struct PolicySpec {
    pub label: String,
    pub spec: String,
}

/// The label of a weights or curve path: its file stem, or the run directory for
/// `…/policy.safetensors` and `…/curve.csv`.
pub fn weights_label(path: &str) -> String {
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

/// The label of an unlabelled `--policies` entry: a weights path's [`weights_label`] with the
/// rest of the name after it (`runs/x/policy.safetensors@mean+shield` → `x@mean+shield`), any
/// other name itself.
fn policy_label(item: &str) -> String {
    match item.find(".safetensors") {
        Some(end) => {
            let (path, rest) = item.split_at(end + ".safetensors".len());
            format!("{}{rest}", weights_label(path))
        }
        None => item.to_string(),
    }
}

/// `--policies` of an evaluation on `scenario`: labels and specs, each checked to build.
pub fn parse_policy_list(list: &str, scenario: &str) -> Result<Vec<PolicySpec>> {
    let params = *RunSpec::new(scenario)
        .steps(1)
        .resolve()?
        .scenario
        .build(1)?
        .params();
    let mut out: Vec<PolicySpec> = Vec::new();
    for item in list.split(',').map(str::trim) {
        if item.is_empty() {
            fail!("--policies: empty entry in `{list}`");
        }
        let (label, spec) = match item.split_once('=') {
            Some((l, p)) if !l.trim().is_empty() => (l.trim().to_string(), p.trim().to_string()),
            Some(_) => fail!("--policies: `{item}` has no label before `=`"),
            None => (policy_label(item), item.to_string()),
        };
        make(&spec, &params).map_err(|e| Error::bad(Setting::Policies, e))?;
        if out.iter().any(|p| p.label == label) {
            fail!("--policies: `{label}` is listed twice");
        }
        out.push(PolicySpec { label, spec });
    }
    Ok(out)
}

/// Columns of `episodes.csv`; `decide_us_per_robot` is the only timing column.
pub const EPISODES_HEADER: &str = "policy,robots,obstacles,seed,steps,success_rate,order,\
tracking,final_order,final_tracking,collisions,obstacle_collisions,robot_collisions,\
min_distance,clusters,control_effort,decide_us_per_robot,trajectory_hash";

pub fn csv_row(r: &RunReport) -> String {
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
    pub fn of(v: impl Iterator<Item = f64>) -> Self {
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

    pub fn pm(&self, digits: usize) -> String {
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
    pub fn metric_columns(&self) -> String {
        format!(
            "{} | {} | {} | {} | {:.1}",
            self.order.pm(3),
            self.tracking.pm(2),
            self.success_rate.pm(3),
            self.collisions.pm(1),
            self.decide_us_per_robot.mean
        )
    }

    pub fn of(policy: &str, cell: Option<(usize, usize)>, rs: &[&RunReport]) -> Self {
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
pub fn calibrate(suite: Suite, policies: &[PolicySpec], steps: Option<u64>) -> Result<Vec<f64>> {
    let &(robots, obstacles) = suite.cells().last().expect("every suite has a cell");
    let steps = Some(steps.unwrap_or(3).min(3));
    policies
        .iter()
        .map(|p| {
            let spec = suite.spec(robots, obstacles, 0, steps, &p.spec);
            let r = crate::run_in_process(&spec, &Default::default())?;
            Ok(r.wall_s / (r.steps.max(1) * r.robots as u64) as f64)
        })
        .collect()
}

/// Per (policy, cell) in policy order then cell order, and per policy over all cells.
pub fn summarize(labels: &[String], reports: &[RunReport]) -> (Vec<CellSummary>, Vec<CellSummary>) {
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

impl Suite {
    /// The run of one episode of this suite.
    pub fn spec(
        self,
        robots: Option<usize>,
        obstacles: Option<usize>,
        seed: u64,
        steps: Option<u64>,
        policy: &str,
    ) -> RunSpec {
        RunSpec::new(self.scenario())
            .seed(seed)
            .policy(policy)
            .sized(robots, obstacles, steps)
    }
}

/// Run every episode, in parallel, in the order `cost` says (most expensive first, so the
/// last to finish are short); the reports come back in `specs` order, each labelled.
pub fn run_episodes(
    specs: &[(String, RunSpec)],
    cost: &[f64],
    done: &(dyn Fn() + Sync),
) -> Result<Vec<RunReport>> {
    let mut order: Vec<usize> = (0..specs.len()).collect();
    order.sort_by(|&a, &b| cost[b].total_cmp(&cost[a]));
    let mut out: Vec<(usize, RunReport)> = order
        .par_iter()
        .map(|&k| {
            let (label, spec) = &specs[k];
            let mut r = crate::run_in_process(spec, &Default::default())?;
            r.policy = label.clone();
            done();
            Ok((k, r))
        })
        .collect::<Result<_>>()?;
    out.sort_by_key(|(k, _)| *k);
    Ok(out.into_iter().map(|(_, r)| r).collect())
}

// --suite faults

/// Probability that a robot's control cycle is lost (independent losses).
pub const DROPS: [f32; 5] = [0.0, 0.1, 0.2, 0.3, 0.5];
/// Added command latency (ms); the control period is 100 ms.
pub const LATENCIES: [f32; 5] = [0.0, 100.0, 200.0, 300.0, 500.0];
pub const FAULT_POLICIES: &str = "ppo-aa,olfati-saber,vasarhelyi,cfdc,hpfc";

/// The columns of `faults.csv`.
pub const FAULTS_HEADER: &str =
    "policy,fault,level,seed,success_rate,order,tracking,min_distance,collisions";

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Fault {
    Drop,
    Latency,
}

impl Fault {
    pub fn name(self) -> &'static str {
        match self {
            Fault::Drop => "drop",
            Fault::Latency => "latency",
        }
    }
}

/// Mean over seeds of one (policy, fault, level).
#[derive(Clone, Debug, Serialize)]
pub struct Point {
    pub policy: String,
    pub fault: Fault,
    pub level: f32,
    pub episodes: usize,
    pub success_rate: f64,
    pub order: f64,
    pub tracking: f64,
    /// Mean over episodes of the smallest distance between two robots (m).
    pub min_distance: f64,
}

#[derive(Serialize)]
pub struct FaultsSummary {
    pub suite: &'static str,
    pub scenario: &'static str,
    pub robots: usize,
    pub obstacles: usize,
    pub steps: u64,
    pub seeds: u64,
    pub first_seed: u64,
    pub episodes: usize,
    pub wall_s: f64,
    pub out: String,
    pub files: Vec<String>,
    pub points: Vec<Point>,
}

#[cfg(test)]
mod tests {
    use super::policy_label;

    #[test]
    fn an_unlabelled_entry_is_labelled_by_its_run_and_keeps_its_suffixes() {
        assert_eq!(
            policy_label("ppo-aa@mean:0.15+shield"),
            "ppo-aa@mean:0.15+shield"
        );
        assert_eq!(policy_label("runs/x/policy.safetensors"), "x");
        assert_eq!(policy_label("runs/x/policy.safetensors@sample"), "x@sample");
        assert_eq!(policy_label("w/mine.safetensors+shield"), "mine+shield");
    }
}
