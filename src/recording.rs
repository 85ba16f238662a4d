//! Recordings from the library side: opening one for a run (`--record FILE`), and replay:
//! [`verify`] and [`stats`].
//!
//! A recording embeds the scenario its run was built from, every override applied
//! (`Meta::resolved`), so it replays anywhere, even after the scenario file changed or from
//! another working directory. [`verify`] rebuilds every robot's observation from the recorded
//! frame exactly as an agent does (the frame's words viewed with `FrameLayout`, neighbours
//! within d_in, the same `Observation::build`), re-runs its decision (the recording's policy,
//! one `Decider` per robot, seeded as the run was) with the *recorded* distributions of its
//! neighbours at the previous step (none at step 0, or for a neighbour with none recorded),
//! and checks that the recorded acceleration and distribution are the same bits. [`stats`]
//! gives the latency percentiles per stage from the recorded command stamps.

use crate::error::{fail, Error, Result, Setting};
use crate::spec::{config_hash, Resolved};
use murmur_policies::Decider;
use murmur_runtime::latency::{LatencyReport, StepLatency};
pub use murmur_runtime::record::{
    Ending, Meta, Recorder, RecordingReader, RunMode, ScenarioMeta, Transport,
};
use murmur_world::action::ActionDist;
use murmur_world::observation::{neighbors_into, others_into, others_range, STATUS_FAILED};
use murmur_world::{FaultySensing, Observation, Scenario, World};
use serde::Serialize;
use std::path::Path;

/// Open a recording of `run` on `world` (before its first step).
pub fn create(
    path: &Path,
    run: &Resolved,
    mode: RunMode,
    transport: Transport,
    world: &World,
    planned_steps: u64,
    rates: Option<(f64, f64)>,
) -> Result<Recorder> {
    run.check_output(Setting::Record, path)?;
    let spec = &run.spec;
    let mut meta = Meta::new(
        env!("CARGO_PKG_VERSION"),
        mode,
        transport,
        run.config_hash(),
        world.len(),
        world.num_flocks(),
        planned_steps,
        ScenarioMeta {
            scenario: spec.scenario.clone(),
            robots: spec.robots,
            obstacles: spec.obstacles,
            seed: spec.seed,
            steps: spec.steps,
            policy: spec.policy.clone(),
            faults: spec.faults.values(),
        },
        Some(run.scenario.clone()),
    );
    if let Some((rate, control)) = rates {
        meta.rate_hz = Some(rate);
        meta.control_hz = Some(control);
    }
    Recorder::create(path, &meta).map_err(Error::Recording)
}

/// Open a recording and take the scenario it embeds, checked against its fingerprint.
pub fn open(file: &Path) -> Result<(RecordingReader, Scenario)> {
    let reader = RecordingReader::open(file).map_err(Error::Recording)?;
    let name = reader.name().to_string();
    let m = reader.meta();
    let Some(mut scenario) = m.resolved.clone() else {
        fail!("recording {name}: no scenario in its metadata");
    };
    scenario.source_name = format!("recording {name}");
    let hash = config_hash(&scenario, m.scenario.seed, &m.scenario.policy);
    if hash != m.config_hash {
        fail!(
            "recording {name}: its scenario does not match its fingerprint (config hash {hash:08x}, recorded {:08x})",
            m.config_hash
        );
    }
    if scenario.robots() != m.robots {
        fail!(
            "recording {name}: {} robots recorded, its scenario has {}",
            m.robots,
            scenario.robots()
        );
    }
    Ok((reader, scenario))
}

/// The recording's description and how it ends, shared by both reports.
#[derive(Serialize, Debug)]
pub struct About {
    pub file: String,
    pub mode: RunMode,
    pub transport: Transport,
    pub robots: usize,
    pub scenario: String,
    pub seed: u64,
    pub policy: String,
    pub planned_steps: u64,
    /// complete, unfinished, truncated or corrupt.
    pub ending: String,
    /// Steps read (complete ones).
    pub steps: u64,
    pub last_step: Option<u64>,
    pub ending_message: String,
    #[serde(skip)]
    pub ending_summary: String,
    #[serde(skip)]
    pub ended: Option<Ending>,
}

fn about(r: &RecordingReader) -> About {
    let m = r.meta();
    About {
        file: r.name().to_string(),
        mode: m.mode,
        transport: m.transport,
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
        ended: r.ending().cloned(),
    }
}

impl About {
    /// A corrupt recording is an error; one cut short a warning (`Some`).
    pub fn verdict(&self) -> Result<Option<String>> {
        match &self.ended {
            Some(Ending::Complete) => Ok(None),
            Some(Ending::Corrupt { .. }) => Err(Error::Recording(self.ending_message.clone())),
            _ => Ok(Some(self.ending_message.clone())),
        }
    }

    /// "in-process run", "lockstep over uds", ...
    pub fn how(&self) -> String {
        how(self.mode, self.transport)
    }
}

/// "in-process run", "lockstep over uds", ...
pub fn how(mode: RunMode, transport: Transport) -> String {
    if mode == RunMode::Run {
        "in-process run".into()
    } else {
        format!("{mode} over {transport}")
    }
}

/// A robot left out of the check from some step on.
#[derive(Serialize, Debug, Clone)]
pub struct Skipped {
    pub robot: u32,
    pub step: u64,
    pub reason: &'static str,
}

#[derive(Serialize, Debug, Clone)]
pub struct Mismatch {
    pub robot: u32,
    pub step: u64,
    pub what: String,
}

#[derive(Serialize, Debug)]
pub struct VerifyReport {
    #[serde(flatten)]
    pub about: About,
    pub steps_checked: u64,
    pub decisions_checked: u64,
    pub mismatches: u64,
    pub first_mismatch: Option<Mismatch>,
    pub skipped: Vec<Skipped>,
    pub ok: bool,
}

fn bits(v: &[f32]) -> impl Iterator<Item = u32> + '_ {
    v.iter().map(|x| x.to_bits())
}

/// Re-run every decision of the recording `file` (see the module's documentation).
pub fn verify(file: &Path) -> Result<VerifyReport> {
    let (mut reader, scenario) = open(file)?;
    let (seed, policy) = (
        reader.meta().scenario.seed,
        reader.meta().scenario.policy.clone(),
    );
    let name = reader.name().to_string();
    let meta = reader.meta().clone();
    if meta.mode == RunMode::Realtime {
        fail!(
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
                    seed,
                    i,
                    params.physics.dt,
                    params.open.d_o_max,
                )
            })
            .collect()
    });
    let mut deciders: Vec<Decider> = (0..n as u32)
        .map(|i| Decider::new(&policy, &params, seed, i))
        .collect::<Result<_, _>>()
        .map_err(|e| Error::Recording(format!("recording {name}: policy `{policy}`: {e}")))?;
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
            fail!(
                "recording {name}: step {k} follows step {}",
                expect_step.wrapping_sub(1)
            );
        }
        expect_step += 1;
        if s.header.n_robots as usize != n || s.header.config_hash != meta.config_hash {
            fail!(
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
        first_mismatch: first,
        skipped,
        ok: mismatches == 0,
    };
    Ok(report)
}

impl VerifyReport {
    /// The verdict: an error if a decision differs, the file is corrupt or no step could be
    /// checked; `Ok(Some(warning))` if the recording was cut short.
    pub fn verdict(&self) -> Result<Option<String>> {
        if let Some(m) = &self.first_mismatch {
            fail!(
                "recording {}: {} decision(s) differ from the re-run; first: robot {} at step {}: {}",
                self.about.file,
                self.mismatches,
                m.robot,
                m.step,
                m.what
            );
        }
        let warning = self.about.verdict()?;
        if self.steps_checked == 0 {
            fail!("recording {}: no complete step to check", self.about.file);
        }
        Ok(warning)
    }
}

#[derive(Serialize, Debug)]
pub struct StatsReport {
    #[serde(flatten)]
    pub about: About,
    pub commands: u64,
    pub distributions: u64,
    /// Simulated time of the last frame (s).
    pub sim_time_s: f64,
    /// First frame sent → last command taken (s); none without transport stamps.
    pub wall_s: Option<f64>,
    pub file_bytes: u64,
    pub bytes_per_step: f64,
    /// Per stage, from the recorded command stamps (every step, no warm-up left out).
    pub latency_us: Option<LatencyReport>,
    pub note: Option<String>,
}

/// Latency percentiles per stage from the recorded stamps; steps, robots, duration.
pub fn stats(file: &Path) -> Result<StatsReport> {
    let mut reader = RecordingReader::open(file).map_err(Error::Recording)?;
    let name = reader.name().to_string();
    let mode = reader.meta().mode;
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
            if mode == RunMode::Lockstep {
                lat.step.record_span(s.header.stamp_ns, t);
            }
        }
    }
    let file_bytes = std::fs::metadata(file)
        .map_err(Error::io(format!("recording {name}")))?
        .len();
    let steps = reader.steps();
    let note = match mode {
        _ if stamped > 0 && mode == RunMode::Realtime => Some(
            "real time: agents decide on their own clocks from the newest frame (`to_agent` is that frame's age), \
             so there is no lock-step round trip (`step` is empty)"
                .to_string(),
        ),
        _ if stamped > 0 => None,
        RunMode::Run => Some(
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
    Ok(report)
}

impl StatsReport {
    /// A corrupt recording is an error; one cut short a warning (`Some`).
    pub fn verdict(&self) -> Result<Option<String>> {
        self.about.verdict()
    }
}
