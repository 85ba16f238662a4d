//! `murmur eval`: flags, a progress bar, and printing what [`murmur::eval::evaluate`] wrote.

use super::run::progress_bar;
use anyhow::Result;
use clap::Args;
use indicatif::ProgressBar;
use murmur::eval::{evaluate, Evaluation, Progress, Suite};
use std::path::PathBuf;
use std::sync::OnceLock;

/// `murmur eval`'s flags (shared by the suites of eval.rs and eval_faults.rs).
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
    /// Ablation, the credit-assignment study: LABEL=RUN_DIR[,RUN_DIR...] per variant,
    /// variants separated by `;` (run directories of `murmur train`, one per seed). Plots
    /// their learning curves (curves.png, curves.csv: mean ± std over seeds against
    /// world-steps), runs every final policy through the grid (as LABEL/DIRNAME) and adds
    /// the study and its statement against the paper to summary.md.
    #[arg(long)]
    pub runs: Option<String>,
}

/// The evaluation's progress as a bar on stderr, its plan as one line above it.
#[derive(Default)]
pub struct Bar(OnceLock<ProgressBar>);

impl Progress for Bar {
    fn start(&self, what: &str, unit: &str, plan: &str, total: u64) {
        if !plan.is_empty() {
            eprintln!("murmur {what}: {plan}");
        }
        let _ = self.0.set(progress_bar(what, unit, total));
    }
    fn message(&self, now: &str) {
        if let Some(b) = self.0.get() {
            b.set_message(now.to_string());
        }
    }
    fn tick(&self) {
        if let Some(b) = self.0.get() {
            b.inc(1);
        }
    }
    fn finish(&self) {
        if let Some(b) = self.0.get() {
            b.finish_and_clear();
        }
    }
}

pub fn run(args: EvalArgs) -> Result<()> {
    let e = Evaluation {
        suite: Suite::parse(&args.suite)?,
        seeds: args.seeds,
        first_seed: args.first_seed,
        policies: args.policies,
        steps: args.steps,
        out: args.out,
        quick: args.quick,
        curves: args.curves,
        runs: args.runs,
    };
    let done = evaluate(&e, &Bar::default())?;
    if args.json {
        println!("{}", done.json);
    } else {
        print!("{}", done.markdown);
        println!(
            "\nwrote {} in {}",
            done.files.join(", "),
            done.out.display()
        );
    }
    Ok(())
}
