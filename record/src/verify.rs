//! Replay's check of a recording ([`verify`]): every robot's observation is rebuilt from the
//! recorded frame exactly as an agent builds it (the frame's words viewed with `FrameLayout`,
//! neighbours within d_in, the same `Observation::build`), its decision re-run (the
//! recording's policy, one `murmur_policies::Decider` per robot, seeded as the run was) with
//! the *recorded* distributions of its neighbours at the previous step (none at step 0, or for
//! a neighbour with none recorded), and the recorded acceleration and distribution must be the
//! same bits. A recording embeds the scenario its run was built from (`Meta::resolved`), so it
//! replays anywhere, even after the scenario file changed or from another directory.

use crate::error::RecordError;
use crate::format::RunMode;
use crate::reader::{open, About};
use murmur_policies::Decider;
use murmur_world::action::ActionDist;
use murmur_world::observation::{neighbors_into, others_into, others_range, STATUS_FAILED};
use murmur_world::{FaultySensing, Observation};
use serde::Serialize;
use std::path::Path;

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
pub fn verify(file: &Path) -> Result<VerifyReport, RecordError> {
    let (mut reader, scenario) = open(file)?;
    let (seed, policy) = (
        reader.meta().scenario.seed,
        reader.meta().scenario.policy.clone(),
    );
    let name = reader.name().to_string();
    let meta = reader.meta().clone();
    if meta.mode == RunMode::Realtime {
        return Err(RecordError::Realtime { name });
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
        .map_err(|reason| RecordError::Policy {
            name: name.clone(),
            policy: policy.clone(),
            reason,
        })?;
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
            return Err(RecordError::StepOrder {
                name,
                step: k,
                previous: expect_step.wrapping_sub(1),
            });
        }
        expect_step += 1;
        if s.header.n_robots as usize != n || s.header.config_hash != meta.config_hash {
            return Err(RecordError::ForeignFrame {
                name,
                step: k,
                robots: s.header.n_robots,
                config_hash: s.header.config_hash,
            });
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
        about: About::of(&reader),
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
    pub fn verdict(&self) -> Result<Option<String>, RecordError> {
        if let Some(m) = &self.first_mismatch {
            return Err(RecordError::Mismatch {
                name: self.about.file.clone(),
                count: self.mismatches,
                robot: m.robot,
                step: m.step,
                what: m.what.clone(),
            });
        }
        let warning = self.about.verdict()?;
        if self.steps_checked == 0 {
            return Err(RecordError::NothingToCheck {
                name: self.about.file.clone(),
            });
        }
        Ok(warning)
    }
}
