//! The runtime's benchmarks (`murmur bench`), as a library.
//!
//! - [`latency`]: lock-step step latency per robot count and transport, with each process
//!   transport's floor (a bare fan-out/fan-in of the same processes and frame size over the
//!   same transport, no policy) measured in the same run — iceoryx2 once per wake-up
//!   ([`Wake`]: the futex doorbell the runtime uses by default, and iceoryx2's own events, the
//!   stock iceoryx2 floor) — and, where this run measured the threads transport, each entry
//!   over what the machine allows (its floor plus the same decisions in one process).
//! - [`realtime`]: punctuality of real-time runs (the hardware-in-the-loop stand-in) per robot
//!   count: deadline misses, tick jitter, command age after start-up, start-up time, with and
//!   without `--rt`, each against lock-step's success on the same seed.
//!
//! Both return their entries; [`latency_table`] and [`realtime_table`] say them as text.

use crate::error::{err, fail, Context, Result};
use crate::launch::Launcher;
use crate::progress::Progress;
use crate::spec::{Mode, RunSpec};
use crate::swarm::{AgentClock, SwarmSpec, WaitMode, Wake};
use crate::{Cancel, RunOptions};
use murmur_runtime::TransportKind;
use serde::Serialize;
use serde_json::Value;
use std::fmt::Write as _;

/// `bench latency`'s settings.
#[derive(Clone, Debug)]
pub struct LatencyBench {
    pub robots: Vec<usize>,
    pub transports: Vec<TransportKind>,
    /// Lock-step steps per run (and floor rounds).
    pub steps: u64,
    pub scenario: String,
    pub policy: String,
    pub wait: WaitMode,
    /// iceoryx2 wake-ups to measure: each gives an iceoryx2 entry with its own floor.
    pub wakes: Vec<Wake>,
    /// Steps left out of the percentiles at the start of each run (connection set-up).
    pub warmup: u64,
    /// Also zenoh across three network namespaces on this machine (`zenoh/netns` entries;
    /// needs root and the `zenoh` feature).
    pub netns: bool,
}

/// `bench realtime`'s settings.
#[derive(Clone, Debug)]
pub struct RealtimeBench {
    pub robots: Vec<usize>,
    /// Control periods per run.
    pub steps: u64,
    pub obstacles: usize,
    pub scenario: String,
    pub policy: String,
    pub seed: u64,
    pub transport: TransportKind,
    /// World priorities to measure (`true` is `--rt`).
    pub rt: Vec<bool>,
    pub agent_clocks: Vec<AgentClock>,
    pub cpu: Option<usize>,
    pub rate_hz: f64,
    pub control_hz: f64,
}

#[derive(Serialize, Clone, Debug)]
pub struct Pcts {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

/// One (transport, robots) entry of [`latency`].
#[derive(Serialize, Clone, Debug)]
pub struct LatencyEntry {
    pub transport: TransportKind,
    /// iceoryx2 only: what its processes sleep on (`futex` or `event`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wake: Option<String>,
    /// Zenoh across network namespaces (`netns`).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub netns: bool,
    pub robots: usize,
    pub step_us: Pcts,
    /// Processes only: the bare fan-out/fan-in of the same processes over the same
    /// transport (iceoryx2: with the same wake-ups), no policy.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub floor_us: Option<Pcts>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub step_over_floor: Option<f64>,
    /// iceoryx2 only, when `event` was measured: step p50 over the stock iceoryx2 floor
    /// (iceoryx2's own events).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub step_over_event_floor: Option<f64>,
    /// Processes only, when this run measured the threads transport at this N: step p50 over
    /// (this transport's floor p50 + threads step p50) — its bare round trip plus the same
    /// decisions in one process, which is what the machine allows.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub over_machine: Option<f64>,
    pub trajectory_hash: String,
}

impl LatencyEntry {
    /// The entry's name: `iceoryx2/futex`, `zenoh/netns`, `uds`.
    pub fn label(&self) -> String {
        label(self.transport, self.wake.as_deref(), self.netns)
    }
}

/// One real-time run of [`realtime`].
#[derive(Serialize, Clone, Debug)]
pub struct RealtimeEntry {
    pub robots: usize,
    pub rt: bool,
    pub agent_clock: String,
    /// What `--rt` got (SCHED_FIFO or a nice level), when asked.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub world_priority: Option<String>,
    pub ticks: u64,
    pub deadline_misses: u64,
    pub tick_jitter_us: Pcts,
    pub tick_work_us: Pcts,
    pub command_age_us: Pcts,
    /// Command age p99 in control periods.
    pub command_age_p99_periods: f64,
    pub max_commands_per_tick: u64,
    pub failsafe_robot_ticks: u64,
    /// Every agent's hello (s).
    pub startup_s: f64,
    /// The ready frame until every robot's first command (s).
    pub first_commands_s: f64,
    pub success_rate: f64,
    /// `murmur run` (= lock-step launch) on the same seed.
    pub lockstep_success_rate: f64,
}

fn pcts(v: &Value) -> Result<Pcts> {
    let f = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| err!("latency report lacks `{k}`: {v}"))
    };
    Ok(Pcts {
        p50: f("p50")?,
        p99: f("p99")?,
        max: f("max")?,
    })
}

fn check_robots(robots: &[usize]) -> Result<()> {
    if robots.is_empty() || robots.iter().any(|&n| n == 0 || n > 1024) {
        fail!("--robots: every count must be in 1..=1024, got {robots:?}");
    }
    Ok(())
}

/// A launcher that ends at a step boundary on SIGINT, SIGTERM, SIGQUIT and SIGHUP.
/// Run [`RealtimeBench`]: per robot count a lock-step reference, then one real-time launch
/// per (`rt`, agent clock).
pub fn realtime(a: &RealtimeBench, progress: &dyn Progress) -> Result<Vec<RealtimeEntry>> {
    check_robots(&a.robots)?;
    if a.rt.is_empty() || a.agent_clocks.is_empty() {
        fail!("--rt and --agent-clock each need at least one value");
    }
    let spec = |n: usize| {
        RunSpec::new(&a.scenario)
            .seed(a.seed)
            .policy(&a.policy)
            .sized(Some(n), Some(a.obstacles), Some(a.steps))
    };
    let runs = a.robots.len() * (1 + a.rt.len() * a.agent_clocks.len());
    progress.start("bench realtime", "runs", "", runs as u64);
    let mut results = Vec::new();
    for &n in &a.robots {
        progress.message(&format!("lock-step N={n}"));
        let lockstep = crate::run_in_process(
            &spec(n),
            &RunOptions {
                cancel: Cancel::on_signals(),
                ..Default::default()
            },
        )?;
        progress.tick();
        for &rt in &a.rt {
            for &clock in &a.agent_clocks {
                let swarm = SwarmSpec {
                    transport: a.transport,
                    mode: Mode::Realtime,
                    rate_hz: a.rate_hz,
                    control_hz: a.control_hz,
                    rt,
                    cpu: a.cpu,
                    agent_clock: clock,
                    record_view: crate::recording::ViewMode::None,
                    ..SwarmSpec::default()
                };
                swarm.check()?;
                progress.message(&format!("N={n} rt={rt} clock={}", clock.name()));
                let r = Launcher::on_signals(spec(n), swarm).run()?;
                progress.tick();
                let v = r
                    .realtime
                    .as_ref()
                    .ok_or_else(|| err!("no real-time timing in the report"))?;
                let u = |k: &str| {
                    v[k].as_u64()
                        .ok_or_else(|| err!("real-time report lacks `{k}`: {v}"))
                };
                let f = |k: &str| {
                    v[k].as_f64()
                        .ok_or_else(|| err!("real-time report lacks `{k}`: {v}"))
                };
                let age = pcts(&v["command_age_us"])?;
                results.push(RealtimeEntry {
                    robots: n,
                    rt,
                    agent_clock: clock.name().into(),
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
    progress.finish();
    Ok(results)
}

/// [`realtime`]'s entries as a table.
pub fn realtime_table(a: &RealtimeBench, results: &[RealtimeEntry]) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "murmur bench realtime: {} control periods at {} Hz, world at {} Hz, {} ({})",
        a.steps, a.control_hz, a.rate_hz, a.transport, a.scenario
    );
    let _ = writeln!(
        t,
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
    for e in results {
        let _ = writeln!(
            t,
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
        let _ = writeln!(t, "--rt: the world ran at {p}");
    }
    t
}

/// An entry's name: `iceoryx2/futex`, `zenoh/netns`, `uds`.
fn label(t: TransportKind, wake: Option<&str>, netns: bool) -> String {
    match (wake, netns) {
        (Some(w), _) => format!("{t}/{w}"),
        (None, true) => format!("{t}/netns"),
        (None, false) => t.to_string(),
    }
}

/// Run [`LatencyBench`]: per robot count, every transport's lock-step run and (processes)
/// its floor.
pub fn latency(a: &LatencyBench, progress: &dyn Progress) -> Result<Vec<LatencyEntry>> {
    check_robots(&a.robots)?;
    if a.steps == 0 || a.steps > 100_000 {
        fail!("--steps must be in 1..=100000, got {}", a.steps);
    }
    if a.wakes.is_empty() {
        fail!("--wake: name at least one of futex, event");
    }
    // One (transport, wake, netns) per entry; iceoryx2 once per wake-up.
    let mut kinds: Vec<(TransportKind, Option<Wake>, bool)> = Vec::new();
    for &t in &a.transports {
        if t == TransportKind::Iceoryx2 {
            kinds.extend(a.wakes.iter().map(|&w| (t, Some(w), false)));
        } else {
            kinds.push((t, None, false));
        }
    }
    let testbed = if a.netns {
        kinds.push((TransportKind::Zenoh, None, true));
        let tb = crate::netns::Testbed::new("b")
            .map_err(|e| err!("--netns: cannot make the network namespaces: {e}"))?;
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
    progress.start("bench latency", "runs", "", runs as u64);
    let mut results: Vec<LatencyEntry> = Vec::new();
    for &n in &a.robots {
        let first = results.len();
        for &(t, wake, netns) in &kinds {
            let spec = RunSpec::new(&a.scenario).seed(1).policy(&a.policy).sized(
                Some(n),
                None,
                Some(a.steps + a.warmup),
            );
            let swarm = SwarmSpec {
                transport: t,
                wait: a.wait,
                wake: wake.unwrap_or(Wake::Futex),
                latency_warmup: a.warmup,
                record_view: crate::recording::ViewMode::None,
                ..SwarmSpec::default()
            };
            let wake_name = wake.map(|w| w.name().to_string());
            let label = label(t, wake_name.as_deref(), netns);
            // A fresh port per run: the last run's may still be in TIME_WAIT.
            let mut launcher = || {
                let l = Launcher::on_signals(spec.clone(), swarm.clone());
                match (&testbed, netns) {
                    (Some(tb), true) => {
                        port += 1;
                        l.placement(tb.placement(port))
                    }
                    _ => l,
                }
            };
            progress.message(&format!("{label} N={n}"));
            let r = launcher().run()?;
            progress.tick();
            let step = pcts(
                &r.latency_us
                    .as_ref()
                    .ok_or_else(|| err!("no latency in report"))?["step"],
            )?;
            let floor = if t != TransportKind::Threads {
                progress.message(&format!("floor {label} N={n}"));
                let out = launcher().floor(a.steps)?;
                progress.tick();
                let v: Value = serde_json::from_str(out.trim())
                    .with_context(|| format!("floor report `{}`", out.trim()))?;
                Some(pcts(&v["floor_us"])?)
            } else {
                None
            };
            results.push(LatencyEntry {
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
    progress.finish();
    Ok(results)
}

/// [`latency`]'s entries as a table, each against the first iceoryx2 entry of its N.
pub fn latency_table(a: &LatencyBench, results: &[LatencyEntry]) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "murmur bench latency: lock-step step latency (µs), {} steps, wait {:?}",
        a.steps, a.wait
    );
    let _ = writeln!(
        t,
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
    let opt = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{r:.2}"));
    for e in results {
        // Against the first iceoryx2 entry of the same N (the default wake-up first).
        let ice = results
            .iter()
            .find(|x| x.robots == e.robots && x.transport == TransportKind::Iceoryx2);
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
        let _ = writeln!(
            t,
            "{:>6} {:<15} {:>9.1} {:>9.1} {:>9.1} {:>11} {:>11} {:>10} {:>12} {:>12} {:>12}",
            e.robots,
            e.label(),
            e.step_us.p50,
            e.step_us.p99,
            e.step_us.max,
            fp50,
            fp99,
            ratio,
            opt(e.step_over_event_floor),
            vs,
            opt(e.over_machine)
        );
    }
    t
}
