//! `murmur bench latency`: lock-step step latency per robot count and transport, with the
//! floor (a bare iceoryx2 fan-out/fan-in of the same processes and frame size, no policy)
//! measured in the same run — once with each iceoryx2 wake-up (`--wake`): the futex doorbell
//! the runtime uses by default, and iceoryx2's own events (the stock iceoryx2 floor).

use super::run::ScenarioArgs;
use super::swarm::{launcher, ModeArg, SwarmArgs, WaitArg, WakeArg};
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
    /// iceoryx2 wake-ups to measure, comma separated: each gives an iceoryx2 entry with its
    /// own floor.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "futex,event")]
    pub wake: Vec<WakeArg>,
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
    transport: TransportKind,
    /// iceoryx2 only: what its processes sleep on (`futex` or `event`).
    #[serde(skip_serializing_if = "Option::is_none")]
    wake: Option<String>,
    robots: usize,
    step_us: Pcts,
    /// iceoryx2 only: the bare fan-out/fan-in with the same wake-ups.
    #[serde(skip_serializing_if = "Option::is_none")]
    floor_us: Option<Pcts>,
    #[serde(skip_serializing_if = "Option::is_none")]
    step_over_floor: Option<f64>,
    /// iceoryx2 only, when `event` was measured: step p50 over the stock iceoryx2 floor
    /// (iceoryx2's own events).
    #[serde(skip_serializing_if = "Option::is_none")]
    step_over_event_floor: Option<f64>,
    /// Processes only, when this run measured the threads transport and an iceoryx2 floor at
    /// this N: step p50 over (iceoryx2 floor p50 + threads step p50) — the transport's bare
    /// round trip plus the same decisions in one process, which is what the machine allows.
    #[serde(skip_serializing_if = "Option::is_none")]
    over_machine: Option<f64>,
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
    if a.wake.is_empty() {
        bail!("--wake: name at least one of futex, event");
    }
    // One (transport, wake) per entry; iceoryx2 once per wake-up.
    let mut kinds: Vec<(TransportKind, Option<WakeArg>)> = Vec::new();
    for &t in &a.transport {
        if t == TransportKind::Iceoryx2 {
            kinds.extend(a.wake.iter().map(|&w| (t, Some(w))));
        } else {
            kinds.push((t, None));
        }
    }
    let floors = kinds.iter().filter(|k| k.1.is_some()).count();
    let runs = a.robots.len() * (kinds.len() + floors);
    let bar = ProgressBar::new(runs as u64).with_style(
        ProgressStyle::with_template(
            "{spinner} bench latency {pos}/{len} runs [{elapsed_precise}] {msg}",
        )
        .expect("static template"),
    );
    let mut results: Vec<Entry> = Vec::new();
    for &n in &a.robots {
        let first = results.len();
        for &(t, wake) in &kinds {
            let swarm = SwarmArgs {
                scenario: ScenarioArgs {
                    scenario: a.scenario.clone(),
                    robots: Some(n),
                    obstacles: None,
                    seed: 1,
                    steps: Some(a.steps + a.warmup),
                    policy: a.policy.clone(),
                    drop: None,
                    drop_burst: None,
                    latency_ms: None,
                    jitter_ms: None,
                    position_noise: None,
                    lidar_noise: None,
                },
                transport: t,
                wait: a.wait,
                wake: wake.unwrap_or(WakeArg::Futex),
                latency_warmup: a.warmup,
                mode: ModeArg::Lockstep,
                rate_hz: 120.0,
                control_hz: 10.0,
                max_command_age: 3.0,
                agent_timeout: 5.0,
                record: None,
            };
            let label = match wake {
                Some(w) => format!("{t}/{}", SwarmArgs::name_of(&w)),
                None => t.to_string(),
            };
            bar.set_message(format!("{label} N={n}"));
            let r = launcher(&swarm, None).run()?;
            bar.inc(1);
            let step = pcts(
                &r.latency_us
                    .as_ref()
                    .ok_or_else(|| anyhow!("no latency in report"))?["step"],
            )?;
            let floor = if wake.is_some() {
                bar.set_message(format!("floor {label} N={n}"));
                let out = launcher(&swarm, None).floor(a.steps)?;
                bar.inc(1);
                let v: Value = serde_json::from_str(out.trim())
                    .map_err(|e| anyhow!("floor report: {e}: {out}"))?;
                Some(pcts(&v["floor_us"])?)
            } else {
                None
            };
            results.push(Entry {
                transport: t,
                wake: wake.map(|w| SwarmArgs::name_of(&w)),
                robots: n,
                step_over_floor: floor.as_ref().map(|f| step.p50 / f.p50),
                step_over_event_floor: None,
                over_machine: None,
                step_us: step,
                floor_us: floor,
                trajectory_hash: r.trajectory_hash,
            });
        }
        // Every iceoryx2 entry of this N against the stock iceoryx2 floor.
        let event_floor = results[first..]
            .iter()
            .find(|e| e.wake.as_deref() == Some("event"))
            .and_then(|e| e.floor_us.as_ref().map(|f| f.p50));
        if let Some(f) = event_floor {
            for e in results[first..].iter_mut().filter(|e| e.wake.is_some()) {
                e.step_over_event_floor = Some(e.step_us.p50 / f);
            }
        }
        // What the machine allows at this N: the (default wake-up's) floor plus the threads
        // transport's step, both measured in this run.
        let floor = results[first..]
            .iter()
            .find_map(|e| e.floor_us.as_ref().map(|f| f.p50));
        let threads = results[first..]
            .iter()
            .find(|e| e.transport == TransportKind::Threads)
            .map(|e| e.step_us.p50);
        if let (Some(f), Some(t)) = (floor, threads) {
            for e in results[first..]
                .iter_mut()
                .filter(|e| e.transport != TransportKind::Threads)
            {
                e.over_machine = Some(e.step_us.p50 / (f + t));
            }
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
        "{:>6} {:<15} {:>9} {:>9} {:>9} {:>11} {:>11} {:>10} {:>12} {:>12} {:>12}",
        "robots",
        "transport",
        "p50",
        "p99",
        "max",
        "floor p50",
        "floor p99",
        "p50/floor",
        "p50/evfloor",
        "vs iceoryx2",
        "over_machine"
    );
    for e in &results {
        // Against the first iceoryx2 entry of the same N (the default wake-up first).
        let ice = results
            .iter()
            .find(|x| x.robots == e.robots && x.transport == TransportKind::Iceoryx2);
        let label = match &e.wake {
            Some(w) => format!("{}/{w}", e.transport),
            None => e.transport.to_string(),
        };
        let evratio = e
            .step_over_event_floor
            .map_or("-".to_string(), |r| format!("{r:.2}"));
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
        let machine = e
            .over_machine
            .map_or("-".to_string(), |r| format!("{r:.2}"));
        println!(
            "{:>6} {:<15} {:>9.1} {:>9.1} {:>9.1} {:>11} {:>11} {:>10} {:>12} {:>12} {:>12}",
            e.robots,
            label,
            e.step_us.p50,
            e.step_us.p99,
            e.step_us.max,
            fp50,
            fp99,
            ratio,
            evratio,
            vs,
            machine
        );
    }
    Ok(())
}
