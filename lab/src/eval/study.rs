//! The credit-assignment study (`murmur eval --suite ablation --runs ...`, paper §V-C):
//! training runs of several variants × seeds, their learning curves as one figure (mean
//! ± one standard deviation over seeds against world-steps), their final policies through
//! the paper grid, and a statement against the paper's claims.
//!
//! `--runs "LABEL=DIR[,DIR...];LABEL=DIR..."` names the run directories of `murmur train`
//! (each with `curve.csv`, `config.toml` and `policy.safetensors`); a variant's policies are
//! evaluated as `LABEL/DIRNAME`. A run's algorithm and reward are read from its
//! `config.toml`, so the claims know which variant is the paper's DTDE with local rewards
//! whatever the labels.

use super::Stat;
use crate::error::{fail, Context, Result};
use crate::figure::{Curve, Line, LinePanel};
use crate::RunReport;
use murmur_policies::ppo::{Algorithm, RewardMode, TrainConfig};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One training run.
pub struct Run {
    pub dir: PathBuf,
    /// The directory's name (the policy label's second part).
    pub name: String,
    pub curve: Curve,
    pub config: TrainConfig,
}

/// The runs of one variant (its seeds).
pub struct Variant {
    pub label: String,
    pub runs: Vec<Run>,
}

impl Variant {
    /// What the variant trains, from its first run's config.
    pub fn kind(&self) -> (Algorithm, RewardMode) {
        let c = &self.runs[0].config;
        (c.algorithm, c.reward)
    }

    fn describe(&self) -> String {
        match self.kind() {
            (Algorithm::Ppo, RewardMode::Local) => "DTDE, local rewards r_i (the paper's)".into(),
            (Algorithm::Ppo, RewardMode::Global) => "DTDE, global reward exp(-H)".into(),
            (Algorithm::Mappo, _) => "CTDE: MAPPO-AA (centralized critic)".into(),
            (Algorithm::Ippo, _) => "IPPO-AA (per-robot critics on local observations)".into(),
            (Algorithm::Qmix, _) => "CTDE: QMIX-AA (monotonic mixer)".into(),
        }
    }
}

/// Parse `--runs` and read every run.
pub fn parse_runs(spec: &str) -> Result<Vec<Variant>> {
    let mut out: Vec<Variant> = Vec::new();
    for part in spec.split(';').map(str::trim).filter(|p| !p.is_empty()) {
        let Some((label, dirs)) = part.split_once('=') else {
            fail!("--runs: `{part}` is not LABEL=DIR[,DIR...]");
        };
        let label = label.trim();
        if label.is_empty() || label.contains('/') {
            fail!("--runs: `{part}` needs a label without `/` before `=`");
        }
        if out.iter().any(|v| v.label == label) {
            fail!("--runs: `{label}` is listed twice");
        }
        let mut runs = Vec::new();
        for d in dirs.split(',').map(str::trim).filter(|d| !d.is_empty()) {
            let dir = PathBuf::from(d);
            let name = dir
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or(d)
                .to_string();
            if runs.iter().any(|r: &Run| r.name == name) {
                fail!("--runs: `{label}` has two runs named `{name}`");
            }
            let curve = Curve::load(&format!("{label}/{name}"), &dir.join("curve.csv"))
                .with_context(|| format!("--runs: `{label}`"))?;
            let config = TrainConfig::load(&dir.join("config.toml"))
                .with_context(|| format!("--runs: `{label}`"))?;
            let policy = dir.join("policy.safetensors");
            if !policy.exists() {
                fail!("--runs: `{label}`: {} does not exist", policy.display());
            }
            runs.push(Run {
                dir,
                name,
                curve,
                config,
            });
        }
        if runs.is_empty() {
            fail!("--runs: `{label}` names no run directory");
        }
        if let Some(r) = runs.iter().find(|r| {
            (r.config.algorithm, r.config.reward)
                != (runs[0].config.algorithm, runs[0].config.reward)
        }) {
            fail!(
                "--runs: `{label}` mixes algorithms or rewards ({} is not like {})",
                r.dir.display(),
                runs[0].dir.display()
            );
        }
        out.push(Variant {
            label: label.to_string(),
            runs,
        });
    }
    if out.is_empty() {
        fail!("--runs: no variant in `{spec}`");
    }
    Ok(out)
}

/// `--policies` of the study: every run's final policy as LABEL/DIRNAME.
pub fn policy_list(variants: &[Variant]) -> String {
    variants
        .iter()
        .flat_map(|v| {
            v.runs.iter().map(move |r| {
                format!(
                    "{}/{}={}",
                    v.label,
                    r.name,
                    r.dir.join("policy.safetensors").display()
                )
            })
        })
        .collect::<Vec<_>>()
        .join(",")
}

/// A column of the learning curves.
#[derive(Clone, Copy)]
struct Metric {
    title: &'static str,
    y_label: &'static str,
    csv: &'static str,
    of: fn(&Curve) -> &Vec<f64>,
}

const METRICS: [Metric; 5] = [
    Metric {
        title: "team reward exp(-H) (mean per step)",
        y_label: "exp(-H)",
        csv: "team_reward",
        of: |c| &c.global_reward,
    },
    Metric {
        title: "local reward r_i (mean over robots and steps)",
        y_label: "r_i",
        csv: "local_reward",
        of: |c| &c.mean_local_reward,
    },
    Metric {
        title: "success rate Φs",
        y_label: "Φs",
        csv: "success_rate",
        of: |c| &c.success_rate,
    },
    Metric {
        title: "order Φo",
        y_label: "Φo",
        csv: "order",
        of: |c| &c.order,
    },
    Metric {
        title: "tracking distance Φt",
        y_label: "Φt (m)",
        csv: "tracking",
        of: |c| &c.tracking,
    },
];

/// Points of the common world-step grid.
const GRID_POINTS: usize = 100;

/// A run's metric `y` as a trailing moving mean over 1/50 of its episodes.
fn smooth(c: &Curve, y: &[f64]) -> Vec<f64> {
    let w = (c.world_steps.len() / 50).max(1);
    crate::figure::smooth(&c.world_steps, y, w)
        .into_iter()
        .map(|p| p.1)
        .collect()
}

/// Mean and sample standard deviation (0 for one value).
fn mean_std(v: &[f64]) -> (f64, f64) {
    let s = Stat::of(v.iter().copied());
    (s.mean, s.std)
}

/// A variant's curve of one metric: world-step grid, mean and std over its runs. Each run
/// is smoothed by a trailing mean over 1/50 of its episodes, then read at the grid points
/// (its value at the last episode that ended at or before the point); the grid spans the
/// world-steps every run reached.
fn band(v: &Variant, m: Metric) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let end = v
        .runs
        .iter()
        .map(|r| *r.curve.world_steps.last().expect("a curve has rows"))
        .fold(f64::INFINITY, f64::min);
    let start = v
        .runs
        .iter()
        .map(|r| r.curve.world_steps[0])
        .fold(0.0f64, f64::max);
    let smoothed: Vec<Vec<f64>> = v
        .runs
        .iter()
        .map(|r| smooth(&r.curve, (m.of)(&r.curve)))
        .collect();
    let points = if end > start { GRID_POINTS } else { 1 };
    let (mut xs, mut means, mut stds) = (Vec::new(), Vec::new(), Vec::new());
    for g in 0..points {
        let x = if points == 1 {
            end
        } else {
            start + (end - start) * g as f64 / (points - 1) as f64
        };
        let at: Vec<f64> = v
            .runs
            .iter()
            .zip(&smoothed)
            .map(|(r, s)| {
                let k = r.curve.world_steps.partition_point(|&w| w <= x);
                s[k.max(1) - 1]
            })
            .collect();
        let (mu, sd) = mean_std(&at);
        xs.push(x);
        means.push(mu);
        stds.push(sd);
    }
    (xs, means, stds)
}

/// `curves.png` (one panel per metric, one line and band per variant) and `curves.csv`.
pub fn write_curves(out: &Path, variants: &[Variant]) -> Result<Vec<String>> {
    let mut csv = String::from("variant,metric,world_steps,seeds,mean,std\n");
    let panels: Vec<LinePanel> = METRICS
        .iter()
        .map(|&m| LinePanel {
            title: m.title,
            y_label: m.y_label,
            log_y: false,
            lines: variants
                .iter()
                .map(|v| {
                    let (x, mu, sd) = band(v, m);
                    for k in 0..x.len() {
                        let _ = writeln!(
                            csv,
                            "{},{},{},{},{:.6},{:.6}",
                            v.label,
                            m.csv,
                            x[k],
                            v.runs.len(),
                            mu[k],
                            sd[k]
                        );
                    }
                    Line {
                        label: format!("{} ({} seeds)", v.label, v.runs.len()),
                        points: x.iter().map(|&w| w / 1e3).zip(mu.iter().copied()).collect(),
                        band: mu.iter().zip(&sd).map(|(&a, &b)| (a - b, a + b)).collect(),
                    }
                })
                .collect(),
        })
        .collect();
    crate::figure::line_panels(
        &out.join("curves.png"),
        "thousand world-steps (each seed a trailing mean over 1/50 of its episodes; band: ±1 std over seeds)",
        &panels,
    )?;
    std::fs::write(out.join("curves.csv"), csv)
        .with_context(|| format!("writing {}", out.join("curves.csv").display()))?;
    Ok(vec!["curves.png".into(), "curves.csv".into()])
}

/// Per run: its budget and its curve's summaries.
struct RunStats {
    episodes: usize,
    world_steps: f64,
    wall_s: f64,
    /// Means over the last tenth of the run's world-steps, per metric.
    last: [f64; 5],
    /// Means over the whole run (area under the curve / budget), per metric.
    whole: [f64; 5],
    /// World-steps until the smoothed team reward first reached `threshold`.
    reached: Option<f64>,
}

fn run_stats(r: &Run, threshold: Option<f64>) -> RunStats {
    let c = &r.curve;
    let n = c.world_steps.len();
    let end = c.world_steps[n - 1];
    let cut = c
        .world_steps
        .partition_point(|&w| w <= 0.9 * end)
        .min(n - 1);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let last = METRICS.map(|m| mean(&(m.of)(c)[cut..]));
    let whole = METRICS.map(|m| mean((m.of)(c)));
    let reached = threshold.and_then(|t| {
        let s = smooth(c, &c.global_reward);
        s.iter().position(|&v| v >= t).map(|k| c.world_steps[k])
    });
    RunStats {
        episodes: n,
        world_steps: end,
        wall_s: *c.wall_s.last().expect("a curve has rows"),
        last,
        whole,
        reached,
    }
}

fn pm(v: &[f64], digits: usize) -> String {
    Stat::of(v.iter().copied()).pm(digits)
}

/// A comparison of `theirs` against the reference `ours` (higher is better for both):
/// reproduced when ours is higher by more than the sum of the two seed standard
/// deviations.
fn verdict(ours: &[f64], theirs: &[f64]) -> &'static str {
    let (a, sa) = mean_std(ours);
    let (b, sb) = mean_std(theirs);
    if a - b > sa + sb {
        "reproduced"
    } else if b - a > sa + sb {
        "not reproduced (reversed)"
    } else {
        "not reproduced (within the seed spread)"
    }
}

/// The study's sections of `summary.md`.
pub fn markdown(variants: &[Variant], reports: &[RunReport]) -> String {
    let mut md = String::new();
    let reference = variants
        .iter()
        .position(|v| v.kind() == (Algorithm::Ppo, RewardMode::Local));
    let pre: Vec<Vec<RunStats>> = variants
        .iter()
        .map(|v| v.runs.iter().map(|r| run_stats(r, None)).collect())
        .collect();
    // 90 % of the reference's final team reward: the data-efficiency threshold.
    let threshold = reference.map(|k| 0.9 * mean_std(&col(&pre[k], |s| s.last[0])).0);
    let stats: Vec<Vec<RunStats>> = variants
        .iter()
        .map(|v| v.runs.iter().map(|r| run_stats(r, threshold)).collect())
        .collect();
    let _ = writeln!(md, "\n## Credit-assignment study: training\n");
    let _ = writeln!(
        md,
        "Learning curves in `curves.png` / `curves.csv`. Budgets and final values: means over \
         the last tenth of each run's world-steps, then mean ± sample std over the seeds; \
         `whole run` is the mean over all of a run's episodes (the area under its curve \
         divided by the budget: higher means it learned sooner). Team reward exp(-H) is the \
         objective every variant is compared on (what `ppo` with local rewards optimises is \
         r_i).\n"
    );
    let _ = writeln!(
        md,
        "| variant | what | seeds | episodes | world-steps | wall per run (h) | s per batch | \
         team reward (final) | team reward (whole run) | r_i (final) | Φs (final) | Φo (final) | Φt m (final) |"
    );
    let _ = writeln!(
        md,
        "|---|---|---:|---:|---:|---:|---:|---|---|---|---|---|---|"
    );
    for (v, st) in variants.iter().zip(&stats) {
        let batches: Vec<f64> = v
            .runs
            .iter()
            .zip(st)
            .map(|(r, s)| s.wall_s / (s.episodes as f64 / r.config.episodes_per_batch as f64))
            .collect();
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {:.2} | {:.1} | {} | {} | {} | {} | {} | {} |",
            v.label,
            v.describe(),
            v.runs.len(),
            range(&col(st, |s| s.episodes as f64)),
            range(&col(st, |s| s.world_steps)),
            mean_std(&col(st, |s| s.wall_s / 3600.0)).0,
            mean_std(&batches).0,
            pm(&col(st, |s| s.last[0]), 4),
            pm(&col(st, |s| s.whole[0]), 4),
            pm(&col(st, |s| s.last[1]), 4),
            pm(&col(st, |s| s.last[2]), 3),
            pm(&col(st, |s| s.last[3]), 3),
            pm(&col(st, |s| s.last[4]), 2),
        );
    }
    let budgets: Vec<f64> = stats.iter().flatten().map(|s| s.world_steps).collect();
    if budgets.iter().any(|&b| b != budgets[0]) {
        let _ = writeln!(
            md,
            "\n**The budgets are not equal** (world-steps {} to {}): a run was stopped early \
             or trained with another episode length; compare with care.",
            budgets.iter().copied().fold(f64::INFINITY, f64::min),
            budgets.iter().copied().fold(0.0, f64::max)
        );
    }
    // The paper grid by variant: per training seed its mean over every cell and
    // evaluation seed, then mean ± std over the training seeds.
    let _ = writeln!(
        md,
        "\n## Credit-assignment study: final policies on the paper grid\n"
    );
    let _ = writeln!(
        md,
        "Each trained policy (greedy, decentralized) over every cell and evaluation seed of \
         the grid above; per variant the mean ± std over its training seeds of those means.\n"
    );
    let _ = writeln!(md, "| variant | Φo | Φt (m) | Φs | collisions |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    let grid: Vec<[Vec<f64>; 4]> = variants
        .iter()
        .map(|v| {
            let mut cols: [Vec<f64>; 4] = Default::default();
            for r in &v.runs {
                let label = format!("{}/{}", v.label, r.name);
                let mine: Vec<&RunReport> = reports.iter().filter(|x| x.policy == label).collect();
                let n = mine.len().max(1) as f64;
                let avg = |f: fn(&RunReport) -> f64| mine.iter().map(|x| f(x)).sum::<f64>() / n;
                cols[0].push(avg(|x| x.order));
                cols[1].push(avg(|x| x.tracking));
                cols[2].push(avg(|x| x.success_rate));
                cols[3].push(avg(|x| x.collisions as f64));
            }
            cols
        })
        .collect();
    for (v, g) in variants.iter().zip(&grid) {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} |",
            v.label,
            pm(&g[0], 3),
            pm(&g[1], 2),
            pm(&g[2], 3),
            pm(&g[3], 1)
        );
    }
    md.push_str(&claims(variants, &stats, &grid, reference, threshold));
    md
}

fn col(st: &[RunStats], f: fn(&RunStats) -> f64) -> Vec<f64> {
    st.iter().map(f).collect()
}

/// `a` or `a–b`.
fn range(v: &[f64]) -> String {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if lo == hi {
        format!("{lo:.0}")
    } else {
        format!("{lo:.0}–{hi:.0}")
    }
}

/// The point-by-point statement against §V-C.
fn claims(
    variants: &[Variant],
    stats: &[Vec<RunStats>],
    grid: &[[Vec<f64>; 4]],
    reference: Option<usize>,
    threshold: Option<f64>,
) -> String {
    let mut md = String::from("\n## Against the paper's claims (§V-C)\n\n");
    let Some(k) = reference else {
        md.push_str(
            "No variant is `ppo` with `reward = \"local\"` (the paper's DTDE with credit \
             assignment), so there is nothing to compare the claims against.\n",
        );
        return md;
    };
    let ours = &variants[k];
    let _ = writeln!(
        md,
        "Reference: `{}` (DTDE, local rewards). Rule: a claim is *reproduced* for a variant when \
         the reference is better by more than the sum of the two seed standard deviations; \
         *reversed* when the variant is better by that much; otherwise within the seed \
         spread. Seeds per variant: {}.\n",
        ours.label,
        variants
            .iter()
            .map(|v| format!("{} {}", v.label, v.runs.len()))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        md,
        "**1. \"CTDE frameworks (MAPPO, IPPO, QMIX) struggle to learn effective distributed \
         policies in our 30-robot training scenario.\"** Final team reward of training, and the \
         success rate Φs of the final policies on the paper grid:\n"
    );
    let _ = writeln!(
        md,
        "| variant | team reward (final) | vs {} | verdict | grid Φs | vs {} | verdict |",
        ours.label, ours.label
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|");
    let ours_final = col(&stats[k], |s| s.last[0]);
    for (j, v) in variants.iter().enumerate() {
        if j == k || v.kind().0 == Algorithm::Ppo {
            continue;
        }
        let theirs = col(&stats[j], |s| s.last[0]);
        let _ = writeln!(
            md,
            "| {} | {} | {:+.4} | {} | {} | {:+.3} | {} |",
            v.label,
            pm(&theirs, 4),
            mean_std(&theirs).0 - mean_std(&ours_final).0,
            verdict(&ours_final, &theirs),
            pm(&grid[j][2], 3),
            mean_std(&grid[j][2]).0 - mean_std(&grid[k][2]).0,
            verdict(&grid[k][2], &grid[j][2]),
        );
    }
    let _ = writeln!(
        md,
        "\n**2. \"The DTDE by credit assignment can further improve data efficiency.\"** Mean \
         team reward over the whole run (equal budgets: the area under the curve), and the \
         world-steps until the smoothed team reward first reached 90 % of {}'s final value \
         ({}):\n",
        ours.label,
        threshold.map_or("–".into(), |t| format!("{t:.4}"))
    );
    let _ = writeln!(
        md,
        "| variant | team reward (whole run) | verdict | world-steps to 90 % (per seed) |"
    );
    let _ = writeln!(md, "|---|---|---|---|");
    let ours_whole = col(&stats[k], |s| s.whole[0]);
    for (j, v) in variants.iter().enumerate() {
        let theirs = col(&stats[j], |s| s.whole[0]);
        let reached: Vec<String> = stats[j]
            .iter()
            .map(|s| s.reached.map_or("never".into(), |w| format!("{w:.0}")))
            .collect();
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            v.label,
            pm(&theirs, 4),
            if j == k {
                "(reference)"
            } else {
                verdict(&ours_whole, &theirs)
            },
            reached.join(", ")
        );
    }
    md
}
