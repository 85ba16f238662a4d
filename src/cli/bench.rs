//! `murmur bench latency`: lock-step step latency per robot count and transport, with each
//! process transport's floor (a bare fan-out/fan-in of the same processes and frame size over
//! the same transport, no policy) measured in the same run — iceoryx2 once with each wake-up
//! (`--wake`): the futex doorbell the runtime uses by default, and iceoryx2's own events (the
//! stock iceoryx2 floor).

use super::run::{ScenarioArgs, ViewArgs};
use super::swarm::{launcher, AgentClockArg, ModeArg, SwarmArgs, WaitArg, WakeArg};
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
    /// Punctuality of real-time runs (the hardware-in-the-loop stand-in) per robot count:
    /// deadline misses, tick jitter, command age after start-up, start-up time; with and
    /// without `--rt`, each against lock-step's success on the same seed.
    Realtime(RealtimeArgs),
}

#[derive(Args, Debug)]
pub struct RealtimeArgs {
    /// Robot counts, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "50,100,200")]
    pub robots: Vec<usize>,
    /// Control periods per run (at --control-hz).
    #[arg(long, default_value_t = 300)]
    pub steps: u64,
    /// Random obstacles of each run.
    #[arg(long, default_value_t = 30)]
    pub obstacles: usize,
    #[arg(long, default_value = "paper-grid")]
    pub scenario: String,
    #[arg(long, default_value = murmur_policies::DEFAULT_POLICY)]
    pub policy: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Transport between the world and the agents.
    #[arg(long, default_value = "iceoryx2")]
    pub transport: TransportKind,
    /// World priorities to measure, comma separated: `on` is `--rt`, `off` the default.
    #[arg(long, value_delimiter = ',', default_value = "on,off", value_parser = parse_on_off)]
    pub rt: Vec<bool>,
    /// Agent clocks to measure, comma separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "spread")]
    pub agent_clock: Vec<AgentClockArg>,
    /// Pin the world's thread to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    #[arg(long, default_value_t = 120.0)]
    pub rate_hz: f64,
    #[arg(long, default_value_t = 10.0)]
    pub control_hz: f64,
    #[arg(long)]
    pub json: bool,
}

fn parse_on_off(s: &str) -> Result<bool, String> {
    match s {
        "on" => Ok(true),
        "off" => Ok(false),
        _ => Err(format!("`{s}`: say on or off")),
    }
}

#[derive(Args, Debug)]
pub struct LatencyArgs {
    /// Robot counts, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "8,32,64,128")]
    pub robots: Vec<usize>,
    /// Transports, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "iceoryx2,uds,threads")]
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
    /// Also measure zenoh across three network namespaces on this machine (the world in one,
    /// the agents split over two, veth links, so every message crosses a network stack):
    /// entries `zenoh/netns`. Needs root (`ip netns`) and the `zenoh` feature.
    #[arg(long)]
    pub netns: bool,
    #[arg(long)]
    pub json: bool,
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
    /// Zenoh across network namespaces (`--netns`).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    netns: bool,
    robots: usize,
    step_us: Pcts,
    /// Processes only: the bare fan-out/fan-in of the same processes over the same
    /// transport (iceoryx2: with the same wake-ups), no policy.
    #[serde(skip_serializing_if = "Option::is_none")]
    floor_us: Option<Pcts>,
    #[serde(skip_serializing_if = "Option::is_none")]
    step_over_floor: Option<f64>,
    /// iceoryx2 only, when `event` was measured: step p50 over the stock iceoryx2 floor
    /// (iceoryx2's own events).
    #[serde(skip_serializing_if = "Option::is_none")]
    step_over_event_floor: Option<f64>,
    /// Processes only, when this run measured the threads transport at this N: step p50 over
    /// (this transport's floor p50 + threads step p50) — its bare round trip plus the same
    /// decisions in one process, which is what the machine allows.
    #[serde(skip_serializing_if = "Option::is_none")]
    over_machine: Option<f64>,
    trajectory_hash: String,
}

/// A benchmark run's scenario flags: `n` robots, no injected faults.
fn fault_free(
    scenario: &str,
    policy: &str,
    n: usize,
    obstacles: Option<usize>,
    seed: u64,
    steps: u64,
) -> ScenarioArgs {
    ScenarioArgs {
        scenario: scenario.to_string(),
        robots: Some(n),
        obstacles,
        seed,
        steps: Some(steps),
        policy: policy.to_string(),
        drop: None,
        drop_burst: None,
        latency_ms: None,
        jitter_ms: None,
        position_noise: None,
        lidar_noise: None,
    }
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
        BenchCommand::Realtime(a) => realtime(a),
    }
}

/// One real-time run of `bench realtime`.
#[derive(Serialize)]
struct RealtimeEntry {
    robots: usize,
    rt: bool,
    agent_clock: String,
    /// What `--rt` got (SCHED_FIFO or a nice level), when asked.
    #[serde(skip_serializing_if = "Option::is_none")]
    world_priority: Option<String>,
    ticks: u64,
    deadline_misses: u64,
    tick_jitter_us: Pcts,
    tick_work_us: Pcts,
    command_age_us: Pcts,
    /// Command age p99 in control periods.
    command_age_p99_periods: f64,
    max_commands_per_tick: u64,
    failsafe_robot_ticks: u64,
    /// Every agent's hello (s).
    startup_s: f64,
    /// The ready frame until every robot's first command (s).
    first_commands_s: f64,
    success_rate: f64,
    /// `murmur run` (= lock-step launch) on the same seed.
    lockstep_success_rate: f64,
}

fn realtime(a: RealtimeArgs) -> Result<()> {
    if a.robots.is_empty() || a.robots.iter().any(|&n| n == 0 || n > 1024) {
        bail!(
            "--robots: every count must be in 1..=1024, got {:?}",
            a.robots
        );
    }
    if a.rt.is_empty() || a.agent_clock.is_empty() {
        bail!("--rt and --agent-clock each need at least one value");
    }
    let scenario = |n: usize| {
        fault_free(
            &a.scenario,
            &a.policy,
            n,
            Some(a.obstacles),
            a.seed,
            a.steps,
        )
    };
    let runs = a.robots.len() * (1 + a.rt.len() * a.agent_clock.len());
    let bar = ProgressBar::new(runs as u64).with_style(
        ProgressStyle::with_template(
            "{spinner} bench realtime {pos}/{len} runs [{elapsed_precise}] {msg}",
        )
        .expect("static template"),
    );
    let mut results = Vec::new();
    for &n in &a.robots {
        bar.set_message(format!("lock-step N={n}"));
        let lockstep = murmur::run_in_process(
            &scenario(n).spec(),
            &murmur::RunOptions {
                record: None,
                progress: None,
                cancel: murmur::Cancel::on_signals(),
                ..Default::default()
            },
        )?;
        bar.inc(1);
        for &rt in &a.rt {
            for &clock in &a.agent_clock {
                let swarm = SwarmArgs {
                    scenario: scenario(n),
                    transport: a.transport,
                    wait: WaitArg::Auto,
                    wake: WakeArg::Futex,
                    latency_warmup: 0,
                    mode: ModeArg::Realtime,
                    rate_hz: a.rate_hz,
                    control_hz: a.control_hz,
                    max_command_age: 3.0,
                    agent_timeout: 5.0,
                    record: None,
                    rt,
                    cpu: a.cpu,
                    agent_clock: clock,
                    view: ViewArgs::none(),
                };
                swarm.swarm().check()?;
                let clock = SwarmArgs::name_of(&clock);
                bar.set_message(format!("N={n} rt={rt} clock={clock}"));
                let r = launcher(&swarm, None).run()?;
                bar.inc(1);
                let v = r
                    .realtime
                    .as_ref()
                    .ok_or_else(|| anyhow!("no real-time timing in the report"))?;
                let u = |k: &str| {
                    v[k].as_u64()
                        .ok_or_else(|| anyhow!("real-time report lacks `{k}`: {v}"))
                };
                let f = |k: &str| {
                    v[k].as_f64()
                        .ok_or_else(|| anyhow!("real-time report lacks `{k}`: {v}"))
                };
                let age = pcts(&v["command_age_us"])?;
                results.push(RealtimeEntry {
                    robots: n,
                    rt,
                    agent_clock: clock,
                    world_priority: r.world_priority.map(|p| p.to_string()),
                    ticks: u("ticks")?,
                    deadline_misses: u("deadline_misses")?,
                    tick_jitter_us: pcts(&v["tick_jitter_us"])?,
                    tick_work_us: pcts(&v["tick_work_us"])?,
                    command_age_p99_periods: age.p99 * 1e-6 * a.control_hz,
                    command_age_us: age,
                    max_commands_per_tick: u("max_commands_per_tick")?,
                    failsafe_robot_ticks: u("failsafe_robot_ticks")?,
                    startup_s: f("startup_s")?,
                    first_commands_s: f("first_commands_s")?,
                    success_rate: r.success_rate,
                    lockstep_success_rate: lockstep.success_rate,
                });
            }
        }
    }
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::json!({ "results": results }));
        return Ok(());
    }
    println!(
        "murmur bench realtime: {} control periods at {} Hz, world at {} Hz, {} ({})",
        a.steps, a.control_hz, a.rate_hz, a.transport, a.scenario
    );
    println!(
        "{:>6} {:>4} {:<8} {:>7} {:>11} {:>11} {:>11} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8}",
        "robots",
        "rt",
        "clock",
        "misses",
        "jitter p99",
        "jitter max",
        "work max",
        "age p99",
        "cmd/tick",
        "failsafe",
        "startup",
        "success",
        "lockstep"
    );
    for e in &results {
        println!(
            "{:>6} {:>4} {:<8} {:>7} {:>9.0}µs {:>9.0}µs {:>9.0}µs {:>8.2}T {:>9} {:>9} {:>8.2}s {:>8.3} {:>8.3}",
            e.robots,
            if e.rt { "on" } else { "off" },
            e.agent_clock,
            e.deadline_misses,
            e.tick_jitter_us.p99,
            e.tick_jitter_us.max,
            e.tick_work_us.max,
            e.command_age_p99_periods,
            e.max_commands_per_tick,
            e.failsafe_robot_ticks,
            e.startup_s + e.first_commands_s,
            e.success_rate,
            e.lockstep_success_rate
        );
    }
    if let Some(p) = results.iter().find_map(|e| e.world_priority.as_ref()) {
        println!("--rt: the world ran at {p}");
    }
    Ok(())
}

/// An entry's name: `iceoryx2/futex`, `zenoh/netns`, `uds`.
fn label(t: TransportKind, wake: Option<&str>, netns: bool) -> String {
    match (wake, netns) {
        (Some(w), _) => format!("{t}/{w}"),
        (None, true) => format!("{t}/netns"),
        (None, false) => t.to_string(),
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
    // One (transport, wake, netns) per entry; iceoryx2 once per wake-up.
    let mut kinds: Vec<(TransportKind, Option<WakeArg>, bool)> = Vec::new();
    for &t in &a.transport {
        if t == TransportKind::Iceoryx2 {
            kinds.extend(a.wake.iter().map(|&w| (t, Some(w), false)));
        } else {
            kinds.push((t, None, false));
        }
    }
    let testbed = if a.netns {
        kinds.push((TransportKind::Zenoh, None, true));
        let tb = murmur::netns::Testbed::new("b")
            .map_err(|e| anyhow!("--netns: cannot make the network namespaces: {e}"))?;
        Some(tb)
    } else {
        None
    };
    let mut port = 7447;
    let floors = kinds
        .iter()
        .filter(|k| k.0 != TransportKind::Threads)
        .count();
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
        for &(t, wake, netns) in &kinds {
            let swarm = SwarmArgs {
                scenario: fault_free(&a.scenario, &a.policy, n, None, 1, a.steps + a.warmup),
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
                rt: false,
                cpu: None,
                agent_clock: AgentClockArg::Spread,
                view: ViewArgs::none(),
            };
            let wake_name = wake.map(|w| SwarmArgs::name_of(&w));
            let label = label(t, wake_name.as_deref(), netns);
            // A fresh port per run: the last run's may still be in TIME_WAIT.
            let mut launcher = |swarm: &SwarmArgs| {
                let l = launcher(swarm, None);
                match (&testbed, netns) {
                    (Some(tb), true) => {
                        port += 1;
                        l.placement(tb.placement(port))
                    }
                    _ => l,
                }
            };
            bar.set_message(format!("{label} N={n}"));
            let r = launcher(&swarm).run()?;
            bar.inc(1);
            let step = pcts(
                &r.latency_us
                    .as_ref()
                    .ok_or_else(|| anyhow!("no latency in report"))?["step"],
            )?;
            let floor = if t != TransportKind::Threads {
                bar.set_message(format!("floor {label} N={n}"));
                let out = launcher(&swarm).floor(a.steps)?;
                bar.inc(1);
                let v: Value = serde_json::from_str(out.trim())
                    .map_err(|e| anyhow!("floor report: {e}: {out}"))?;
                Some(pcts(&v["floor_us"])?)
            } else {
                None
            };
            results.push(Entry {
                transport: t,
                wake: wake_name,
                netns,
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
        // What the machine allows at this N: each entry's own floor plus the threads
        // transport's step, both measured in this run.
        let threads = results[first..]
            .iter()
            .find(|e| e.transport == TransportKind::Threads)
            .map(|e| e.step_us.p50);
        if let Some(t) = threads {
            for e in results[first..].iter_mut() {
                if let Some(f) = &e.floor_us {
                    e.over_machine = Some(e.step_us.p50 / (f.p50 + t));
                }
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
        let label = label(e.transport, e.wake.as_deref(), e.netns);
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
