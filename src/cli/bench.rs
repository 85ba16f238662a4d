//! `murmur bench latency|realtime`: flags, a progress bar, and printing what
//! [`murmur::bench`] measured.

use super::eval::Bar;
use super::swarm::{AgentClockArg, SwarmArgs, WaitArg, WakeArg};
use anyhow::Result;
use clap::{Args, Subcommand};
use murmur::bench::{self, LatencyBench, RealtimeBench};
use murmur_runtime::TransportKind;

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

pub fn bench(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Latency(a) => {
            let b = LatencyBench {
                robots: a.robots,
                transports: a.transport,
                steps: a.steps,
                scenario: a.scenario,
                policy: a.policy,
                wait: SwarmArgs::wait_mode(a.wait),
                wakes: a.wake.into_iter().map(SwarmArgs::wake_of).collect(),
                warmup: a.warmup,
                netns: a.netns,
            };
            let results = bench::latency(&b, &Bar::default())?;
            if a.json {
                println!("{}", serde_json::json!({ "results": results }));
            } else {
                print!("{}", bench::latency_table(&b, &results));
            }
        }
        BenchCommand::Realtime(a) => {
            let b = RealtimeBench {
                robots: a.robots,
                steps: a.steps,
                obstacles: a.obstacles,
                scenario: a.scenario,
                policy: a.policy,
                seed: a.seed,
                transport: a.transport,
                rt: a.rt,
                agent_clocks: a.agent_clock.into_iter().map(SwarmArgs::clock_of).collect(),
                cpu: a.cpu,
                rate_hz: a.rate_hz,
                control_hz: a.control_hz,
            };
            let results = bench::realtime(&b, &Bar::default())?;
            if a.json {
                println!("{}", serde_json::json!({ "results": results }));
            } else {
                print!("{}", bench::realtime_table(&b, &results));
            }
        }
    }
    Ok(())
}
