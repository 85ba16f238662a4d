//! `murmur bench latency`: lock-step step latency per robot count and transport, with the
//! floor (a bare iceoryx2 fan-out/fan-in of the same processes and frame size, no policy)
//! measured in the same run.

use crate::run::ScenarioArgs;
use crate::swarm::{launch_processes, launch_report, Mode, SwarmArgs, WaitArg};
use anyhow::{anyhow, bail, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use murmur_runtime::TransportKind;
use serde::Serialize;
use serde_json::Value;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Step latency of lock-step runs against the bare transport floor.
    Latency(LatencyArgs),
}

#[derive(Args, Debug)]
pub struct LatencyArgs {
    /// Robot counts, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "8,32,64,128")]
    pub robots: Vec<usize>,
    /// Transports, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "iceoryx2,uds,threads", value_parser = parse_transport)]
    pub transport: Vec<TransportKind>,
    /// Lock-step steps per run (and floor rounds).
    #[arg(long, default_value_t = 300)]
    pub steps: u64,
    /// Scenario of the runs (its random obstacles stay as the file says).
    #[arg(long, default_value = "paper-grid")]
    pub scenario: String,
    #[arg(long, default_value = murmur_policies::DEFAULT_POLICY)]
    pub policy: String,
    #[arg(long, value_enum, default_value_t = WaitArg::Auto)]
    pub wait: WaitArg,
    /// Steps left out of the percentiles at the start of each run (connection set-up).
    #[arg(long, default_value_t = 10)]
    pub warmup: u64,
    #[arg(long)]
    pub json: bool,
}

fn parse_transport(s: &str) -> Result<TransportKind, String> {
    s.parse()
}

#[derive(Serialize, Clone)]
struct Pcts {
    p50: f64,
    p99: f64,
    max: f64,
}

#[derive(Serialize)]
struct Entry {
    transport: String,
    robots: usize,
    step_us: Pcts,
    #[serde(skip_serializing_if = "Option::is_none")]
    floor_us: Option<Pcts>,
    #[serde(skip_serializing_if = "Option::is_none")]
    step_over_floor: Option<f64>,
    trajectory_hash: String,
}

fn pcts(v: &Value) -> Result<Pcts> {
    let f = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| anyhow!("latency report lacks `{k}`: {v}"))
    };
    Ok(Pcts {
        p50: f("p50")?,
        p99: f("p99")?,
        max: f("max")?,
    })
}

pub fn bench(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Latency(a) => latency(a),
    }
}

fn latency(a: LatencyArgs) -> Result<()> {
    if a.robots.is_empty() || a.robots.iter().any(|&n| n == 0 || n > 1024) {
        bail!(
            "--robots: every count must be in 1..=1024, got {:?}",
            a.robots
        );
    }
    if a.steps == 0 || a.steps > 100_000 {
        bail!("--steps must be in 1..=100000, got {}", a.steps);
    }
    let runs = a.robots.len()
        * (a.transport.len() + a.transport.contains(&TransportKind::Iceoryx2) as usize);
    let bar = ProgressBar::new(runs as u64).with_style(
        ProgressStyle::with_template(
            "{spinner} bench latency {pos}/{len} runs [{elapsed_precise}] {msg}",
        )
        .expect("static template"),
    );
    let mut results = Vec::new();
    for &n in &a.robots {
        for &t in &a.transport {
            let swarm = SwarmArgs {
                scenario: ScenarioArgs::new(
                    &a.scenario,
                    Some(n),
                    None,
                    1,
                    Some(a.steps + a.warmup),
                    &a.policy,
                ),
                transport: t,
                wait: a.wait,
                latency_warmup: a.warmup,
                mode: Mode::Lockstep,
                rate_hz: 120.0,
                control_hz: 10.0,
                max_command_age: 3.0,
                agent_timeout: 5.0,
                record: None,
            };
            bar.set_message(format!("{t} N={n}"));
            let r = launch_report(&swarm, None)?;
            bar.inc(1);
            let step = pcts(
                &r.latency_us
                    .as_ref()
                    .ok_or_else(|| anyhow!("no latency in report"))?["step"],
            )?;
            let floor = if t == TransportKind::Iceoryx2 {
                bar.set_message(format!("floor N={n}"));
                let out = launch_processes(&swarm, None, Some(a.steps))?;
                bar.inc(1);
                let v: Value = serde_json::from_str(out.trim())
                    .map_err(|e| anyhow!("floor report: {e}: {out}"))?;
                Some(pcts(&v["floor_us"])?)
            } else {
                None
            };
            results.push(Entry {
                transport: t.to_string(),
                robots: n,
                step_over_floor: floor.as_ref().map(|f| step.p50 / f.p50),
                step_us: step,
                floor_us: floor,
                trajectory_hash: r.trajectory_hash,
            });
        }
    }
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::json!({ "results": results }));
        return Ok(());
    }
    println!(
        "murmur bench latency: lock-step step latency (µs), {} steps, wait {:?}",
        a.steps, a.wait
    );
    println!(
        "{:>6} {:<9} {:>9} {:>9} {:>9} {:>11} {:>11} {:>10} {:>12}",
        "robots",
        "transport",
        "p50",
        "p99",
        "max",
        "floor p50",
        "floor p99",
        "p50/floor",
        "vs iceoryx2"
    );
    for e in &results {
        let ice = results
            .iter()
            .find(|x| x.robots == e.robots && x.transport == "iceoryx2");
        let (fp50, fp99, ratio) = match &e.floor_us {
            Some(f) => (
                format!("{:.1}", f.p50),
                format!("{:.1}", f.p99),
                format!("{:.2}", e.step_over_floor.unwrap_or(f64::NAN)),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        let vs = ice.map_or("-".to_string(), |i| {
            format!("{:.2}×", e.step_us.p50 / i.step_us.p50)
        });
        println!(
            "{:>6} {:<9} {:>9.1} {:>9.1} {:>9.1} {:>11} {:>11} {:>10} {:>12}",
            e.robots,
            e.transport,
            e.step_us.p50,
            e.step_us.p99,
            e.step_us.max,
            fp50,
            fp99,
            ratio,
            vs
        );
    }
    Ok(())
}
