//! `murmur replay FILE --verify | --stats`: the library's replay, printed.

use anyhow::Result;
use clap::{ArgGroup, Args};
use murmur::recording::{self, About, StatsReport, VerifyReport};
use std::path::PathBuf;

#[derive(Args, Debug)]
#[command(group(ArgGroup::new("what").required(true).args(["verify", "stats"])))]
pub struct ReplayArgs {
    /// A recording written with `--record` (MCAP).
    pub file: PathBuf,
    /// Re-run every robot's policy on the recorded frames and neighbour distributions and
    /// check every recorded action and distribution (a mismatch is an error).
    #[arg(long)]
    pub verify: bool,
    /// Latency percentiles per stage from the recorded stamps; steps, robots, duration.
    #[arg(long)]
    pub stats: bool,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: ReplayArgs) -> Result<()> {
    let warning = if args.verify {
        let r = recording::verify(&args.file)?;
        if args.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            print_verify(&r);
        }
        r.verdict()?
    } else {
        let r = recording::stats(&args.file)?;
        if args.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            print_stats(&r);
        }
        r.verdict()?
    };
    if let Some(w) = warning {
        eprintln!("murmur: warning: {w}");
    }
    Ok(())
}

fn print_about(a: &About) {
    println!(
        "replay {}: {}, {} robots, scenario {} seed {}, policy {}",
        a.file,
        a.how(),
        a.robots,
        a.scenario,
        a.seed,
        a.policy
    );
}

fn print_verify(r: &VerifyReport) {
    print_about(&r.about);
    let range = match (r.steps_checked, r.about.last_step) {
        (0, _) | (_, None) => String::new(),
        (n, Some(last)) => format!(" (steps {}..={last})", last + 1 - n),
    };
    println!(
        "  checked    {} steps{range}, {} decisions",
        r.steps_checked, r.decisions_checked
    );
    match &r.first_mismatch {
        None => println!(
            "  result     every recorded action and distribution is reproduced bit for bit"
        ),
        Some(m) => println!(
            "  result     {} MISMATCH(ES); first: robot {} at step {}: {}",
            r.mismatches, m.robot, m.step, m.what
        ),
    }
    if !r.skipped.is_empty() {
        let list: Vec<String> = r
            .skipped
            .iter()
            .map(|s| format!("robot {} from step {} ({})", s.robot, s.step, s.reason))
            .collect();
        println!("  skipped    {}", list.join(", "));
    }
    println!("  recording  {}", r.about.ending_summary);
}

fn print_stats(r: &StatsReport) {
    print_about(&r.about);
    println!(
        "  steps      {} ({} planned), {} commands, {} distributions",
        r.about.steps, r.about.planned_steps, r.commands, r.distributions
    );
    let wall = r
        .wall_s
        .map_or(String::new(), |w| format!(", wall {w:.3} s"));
    println!("  duration   sim {:.2} s{wall}", r.sim_time_s);
    println!(
        "  file       {} bytes ({:.0} per step)",
        r.file_bytes, r.bytes_per_step
    );
    if let Some(l) = &r.latency_us {
        println!("  latency (µs)    count      p50      p90      p99    p99.9      max");
        for (stage, p) in [
            ("to_agent", l.to_agent),
            ("decide", l.decide),
            ("to_world", l.to_world),
            ("step", l.step),
        ] {
            println!(
                "    {stage:<10}{:>9}{:>9.1}{:>9.1}{:>9.1}{:>9.1}{:>9.1}",
                p.count, p.p50, p.p90, p.p99, p.p999, p.max
            );
        }
    }
    if let Some(n) = &r.note {
        println!("  note       {n}");
    }
    println!("  recording  {}", r.about.ending_summary);
}
