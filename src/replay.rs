//! Recordings on the CLI side: the metadata of a run that records (`--record FILE`), and
//! `murmur replay FILE --verify | --stats`.
//!
//! `--verify` rebuilds every robot's observation from the recorded frame exactly as an agent
//! does (the frame's words viewed with `FrameLayout`, neighbours within d_in, the same
//! `Observation::build`), re-runs its decision (the recording's policy, one `Decider` per
//! robot, seeded as the run was) with the *recorded* distributions of its neighbours at the
//! previous step (none at step 0, or for a neighbour with none recorded), and checks that
//! the recorded acceleration and distribution are the same bits. `--stats` gives the latency
//! percentiles per stage from the recorded command stamps.

use crate::run::ScenarioArgs;
use anyhow::{anyhow, bail, Context, Result};
use clap::{ArgGroup, Args};
use murmur_policies::Decider;
use murmur_runtime::latency::{LatencyReport, StepLatency};
use murmur_runtime::record::{Ending, Meta, Recorder, RecordingReader, ScenarioMeta};
use murmur_world::action::ActionDist;
use murmur_world::observation::{neighbors_into, others_into, others_range, STATUS_FAILED};
use murmur_world::{FaultySensing, Observation, World};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Open a recording of a run of `a` on `world` (before its first step).
pub fn recorder(
    path: &Path,
    a: &ScenarioArgs,
    mode: &str,
    transport: &str,
    world: &World,
    planned_steps: u64,
    rates: Option<(f64, f64)>,
) -> Result<Recorder> {
    let mut meta = Meta::new(
        env!("CARGO_PKG_VERSION"),
        mode,
        transport,
        a.config_hash()?,
        world.len(),
        world.num_flocks(),
        planned_steps,
        ScenarioMeta {
            scenario: a.scenario.clone(),
            robots: a.robots,
            obstacles: a.obstacles,
            seed: a.seed,
            steps: a.steps,
            policy: a.policy.clone(),
            faults: a.fault_values(),
        },
    );
    if let Some((rate, control)) = rates {
        meta.rate_hz = Some(rate);
        meta.control_hz = Some(control);
    }
    Recorder::create(path, &meta).map_err(|e| anyhow!(e))
}

/// The scenario flags a recording was made with.
pub fn scenario_args(meta: &Meta) -> Result<ScenarioArgs> {
    let s = &meta.scenario;
    let mut a = ScenarioArgs::new(
        &s.scenario,
        s.robots,
        s.obstacles,
        s.seed,
        s.steps,
        &s.policy,
    );
    a.set_fault_values(&s.faults)?;
    Ok(a)
}

/// Open a recording and check that its scenario can still be built as it was recorded.
pub fn open(file: &Path) -> Result<(RecordingReader, ScenarioArgs, murmur_world::Scenario)> {
    let reader = RecordingReader::open(file).map_err(|e| anyhow!(e))?;
    let name = reader.name().to_string();
    let args = scenario_args(reader.meta()).with_context(|| format!("recording {name}"))?;
    let scenario = args
        .scenario()
        .with_context(|| format!("recording {name}: its scenario"))?;
    let hash = args.config_hash()?;
    if hash != reader.meta().config_hash {
        bail!(
            "recording {name}: scenario `{}` is not what it was at recording time (config hash {hash:08x}, recorded {:08x})",
            args.scenario,
            reader.meta().config_hash
        );
    }
    if scenario.robots() != reader.meta().robots {
        bail!(
            "recording {name}: {} robots recorded, the scenario builds {}",
            reader.meta().robots,
            scenario.robots()
        );
    }
    Ok((reader, args, scenario))
}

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
    if args.verify {
        verify(&args.file, args.json)
    } else {
        stats(&args.file, args.json)
    }
}

/// The recording's description and how it ends, shared by both reports.
#[derive(Serialize, Debug)]
struct About {
    file: String,
    mode: String,
    transport: String,
    robots: usize,
    scenario: String,
    seed: u64,
    policy: String,
    planned_steps: u64,
    /// complete, unfinished, truncated or corrupt.
    ending: String,
    /// Steps read (complete ones).
    steps: u64,
    last_step: Option<u64>,
    ending_message: String,
    #[serde(skip)]
    ending_summary: String,
}

fn about(r: &RecordingReader) -> About {
    let m = r.meta();
    About {
        file: r.name().to_string(),
        mode: m.mode.clone(),
        transport: m.transport.clone(),
        robots: m.robots,
        scenario: m.scenario.scenario.clone(),
        seed: m.scenario.seed,
        policy: m.scenario.policy.clone(),
        planned_steps: m.planned_steps,
        ending: r.ending().map_or("unread".into(), |e| e.to_string()),
        steps: r.steps(),
        last_step: r.last_step(),
        ending_message: r.ending_message(),
        ending_summary: r.ending_summary(),
    }
}

fn print_about(a: &About) {
    println!(
        "replay {}: {}, {} robots, scenario {} seed {}, policy {}",
        a.file,
        how(&a.mode, &a.transport),
        a.robots,
        a.scenario,
        a.seed,
        a.policy
    );
}

/// "in-process run", "lockstep over uds", ...
pub fn how(mode: &str, transport: &str) -> String {
    if mode == "run" {
        "in-process run".into()
    } else {
        format!("{mode} over {transport}")
    }
}

/// After the report: a cut-short recording is a warning, a corrupt one an error.
fn check_ending(r: &RecordingReader) -> Result<()> {
    match r.ending() {
        Some(Ending::Complete) => Ok(()),
        Some(Ending::Corrupt { .. }) => Err(anyhow!(r.ending_message())),
        _ => {
            eprintln!("murmur: warning: {}", r.ending_message());
            Ok(())
        }
    }
}

/// A robot left out of the check from some step on.
#[derive(Serialize, Debug, Clone)]
struct Skipped {
    robot: u32,
    step: u64,
    reason: &'static str,
}

#[derive(Serialize, Debug, Clone)]
struct Mismatch {
    robot: u32,
    step: u64,
    what: String,
}

#[derive(Serialize, Debug)]
struct VerifyReport {
    #[serde(flatten)]
    about: About,
    steps_checked: u64,
    decisions_checked: u64,
    mismatches: u64,
    first_mismatch: Option<Mismatch>,
    skipped: Vec<Skipped>,
    ok: bool,
}

fn bits(v: &[f32]) -> impl Iterator<Item = u32> + '_ {
    v.iter().map(|x| x.to_bits())
}

fn verify(file: &Path, json: bool) -> Result<()> {
    let (mut reader, args, scenario) = open(file)?;
    let name = reader.name().to_string();
    let meta = reader.meta().clone();
    if meta.mode == "realtime" {
        bail!(
            "recording {name}: a real-time recording: each agent decided on its own clock from the newest frame and \
             distributions, which cannot be re-run exactly; `murmur replay --stats` reads it"
        );
    }
    let params = scenario.params;
    let n = meta.robots;
    // The run's seeded faults, re-created as the agents applied them; and each robot's last
    // decision (a lost cycle repeats it).
    let mut sensing: Option<Vec<FaultySensing>> = scenario.faults.any().then(|| {
        (0..n as u32)
            .map(|i| {
                FaultySensing::new(
                    &scenario.faults,
                    args.seed,
                    i,
                    params.physics.dt,
                    params.open.d_o_max,
                )
            })
            .collect()
    });
    let mut deciders: Vec<Decider> = (0..n as u32)
        .map(|i| Decider::new(&args.policy, &params, args.seed, i))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow!("recording {name}: policy `{}`: {e}", args.policy))?;
    // The distributions recorded at the previous step, by robot.
    let mut prev: Vec<Option<ActionDist>> = vec![None; n];
    let mut next: Vec<Option<ActionDist>> = vec![None; n];
    let mut skipped_from: Vec<Option<u64>> = vec![None; n];
    let mut skipped = Vec::new();
    let mut obs = Observation::default();
    let (mut nbrs, mut others) = (Vec::new(), Vec::new());
    let (mut steps_checked, mut decisions, mut mismatches) = (0u64, 0u64, 0u64);
    let mut first: Option<Mismatch> = None;
    let mut expect_step = 0u64;
    while let Some(s) = reader.next_step() {
        let k = s.header.step;
        if k != expect_step {
            bail!(
                "recording {name}: step {k} follows step {}",
                expect_step.wrapping_sub(1)
            );
        }
        expect_step += 1;
        if s.header.n_robots as usize != n || s.header.config_hash != meta.config_hash {
            bail!(
                "recording {name}: step {k}'s frame is of another run ({} robots, config {:08x})",
                s.header.n_robots,
                s.header.config_hash
            );
        }
        let view = s.view();
        let mut cmd = vec![None; n];
        for c in &s.commands {
            cmd[c.msg.robot as usize] = Some(c.msg);
        }
        next.iter_mut().for_each(|d| *d = None);
        for d in &s.dists {
            next[d.msg.robot as usize] = Some(d.msg.probs);
        }
        for i in 0..n {
            if skipped_from[i].is_some() {
                continue;
            }
            let reason = if view.status[i] & STATUS_FAILED != 0 {
                Some("marked failed")
            } else if cmd[i].is_none() {
                Some("no command")
            } else {
                None
            };
            if let Some(reason) = reason {
                skipped_from[i] = Some(k);
                skipped.push(Skipped {
                    robot: i as u32,
                    step: k,
                    reason,
                });
                continue;
            }
            let c = cmd[i].expect("checked");
            neighbors_into(&view, None, i, params.open.d_in, &mut nbrs);
            others_into(&view, i, others_range(&params), &mut others);
            obs.build(&view, i, &nbrs, &others);
            let lost = match sensing.as_mut().map(|f| f[i].next(&obs)) {
                Some(Some(seen)) => {
                    obs.clone_from(seen);
                    false
                }
                Some(None) => true,
                None => false,
            };
            // The recorded distributions of the previous step (none at step 0, none of a
            // robot without one recorded: the decider's rule).
            let d = if lost {
                deciders[i].hold().clone()
            } else {
                deciders[i].decide(&obs, |j| prev[j as usize])
            };
            decisions += 1;
            let a: [f32; 2] = d.accel.into();
            let what = if !bits(&a).eq(bits(&c.accel)) {
                Some(format!(
                    "acceleration recorded ({}, {}), re-run ({}, {})",
                    c.accel[0], c.accel[1], a[0], a[1]
                ))
            } else {
                match &next[i] {
                    None => Some("no distribution recorded".to_string()),
                    Some(p) if !bits(p).eq(bits(&d.dist)) => {
                        let at = (0..p.len())
                            .find(|&j| p[j].to_bits() != d.dist[j].to_bits())
                            .expect("differs");
                        Some(format!(
                            "distribution differs at action {at}: recorded {}, re-run {}",
                            p[at], d.dist[at]
                        ))
                    }
                    Some(_) => None,
                }
            };
            if let Some(what) = what {
                mismatches += 1;
                first.get_or_insert(Mismatch {
                    robot: i as u32,
                    step: k,
                    what,
                });
            }
        }
        std::mem::swap(&mut prev, &mut next);
        steps_checked += 1;
    }
    let report = VerifyReport {
        about: about(&reader),
        steps_checked,
        decisions_checked: decisions,
        mismatches,
        first_mismatch: first.clone(),
        skipped,
        ok: mismatches == 0,
    };
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_verify(&report);
    }
    if let Some(m) = first {
        bail!(
            "recording {name}: {mismatches} decision(s) differ from the re-run; first: robot {} at step {}: {}",
            m.robot,
            m.step,
            m.what
        );
    }
    check_ending(&reader)?;
    if steps_checked == 0 {
        bail!("recording {name}: no complete step to check");
    }
    Ok(())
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

#[derive(Serialize, Debug)]
struct StatsReport {
    #[serde(flatten)]
    about: About,
    commands: u64,
    distributions: u64,
    /// Simulated time of the last frame (s).
    sim_time_s: f64,
    /// First frame sent → last command taken (s); none without transport stamps.
    wall_s: Option<f64>,
    file_bytes: u64,
    bytes_per_step: f64,
    /// Per stage, from the recorded command stamps (every step, no warm-up left out).
    latency_us: Option<LatencyReport>,
    note: Option<String>,
}

fn stats(file: &Path, json: bool) -> Result<()> {
    let mut reader = RecordingReader::open(file).map_err(|e| anyhow!(e))?;
    let name = reader.name().to_string();
    let mode = reader.meta().mode.clone();
    let mut lat = StepLatency::default();
    let (mut commands, mut dists, mut stamped) = (0u64, 0u64, 0u64);
    let (mut sim_time, mut first_ns, mut last_ns) = (0.0, None, 0u64);
    while let Some(s) = reader.next_step() {
        commands += s.commands.len() as u64;
        dists += s.dists.len() as u64;
        sim_time = s.header.sim_time;
        let mut last_in = None;
        for c in &s.commands {
            let m = &c.msg;
            if m.recv_ns == 0 || m.sent_ns == 0 {
                continue; // in-process: no transport
            }
            stamped += 1;
            lat.to_agent.record_span(m.frame_stamp_ns, m.recv_ns);
            lat.decide.record_span(m.recv_ns, m.decided_ns);
            lat.to_world.record_span(m.sent_ns, c.log_time);
            last_in = Some(last_in.map_or(c.log_time, |t: u64| t.max(c.log_time)));
        }
        if let Some(t) = last_in {
            first_ns.get_or_insert(s.header.stamp_ns);
            last_ns = last_ns.max(t);
            if mode == "lockstep" {
                lat.step.record_span(s.header.stamp_ns, t);
            }
        }
    }
    let file_bytes = std::fs::metadata(file)
        .with_context(|| format!("recording {name}"))?
        .len();
    let steps = reader.steps();
    let note = match mode.as_str() {
        _ if stamped > 0 && mode == "realtime" => Some(
            "real time: agents decide on their own clocks from the newest frame (`to_agent` is that frame's age), \
             so there is no lock-step round trip (`step` is empty)"
                .to_string(),
        ),
        _ if stamped > 0 => None,
        "run" => Some(
            "in-process run: no transport, so no stamps to time (`murmur run` reports its decision time)"
                .to_string(),
        ),
        _ => Some("no command carries transport stamps".to_string()),
    };
    let report = StatsReport {
        about: about(&reader),
        commands,
        distributions: dists,
        sim_time_s: sim_time,
        wall_s: first_ns.map(|f| last_ns.saturating_sub(f) as f64 / 1e9),
        file_bytes,
        bytes_per_step: if steps > 0 {
            file_bytes as f64 / steps as f64
        } else {
            0.0
        },
        latency_us: (stamped > 0).then(|| lat.report()),
        note,
    };
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_stats(&report);
    }
    check_ending(&reader)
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
